"""tfs+offset: per-zone and overall means, honest spreads, leave-one-out, and the offset of
a flight recovered from labelled samples."""

import dataclasses

import numpy as np
import pytest

from blends.learning.dataset import synthetic_sample
from blends.learning.offset import SINGLE_FLIGHT_SIGMA_M, OffsetCorrector, flight_offset
from blends.learning.training import tfs_fusion

PER_FLIGHT = {"a1": (1, [1.0, 0.0, 2.0]), "a2": (1, [3.0, 0.0, 2.0]),
              "b1": (2, [-1.0, 1.0, 0.0]), "b2": (2, [-1.0, 3.0, 0.0]), "b3": (2, [-1.0, 2.0, 0.0])}


def test_zone_overall_and_leave_one_out():
    oc = OffsetCorrector.fit({k: (z, np.array(v)) for k, (z, v) in PER_FLIGHT.items()})
    c, var, trained = oc.correction(1)
    assert trained
    np.testing.assert_allclose(c, [2.0, 0.0, 2.0])
    # s^2 pooled over zones: ((2, 0, 0) + (0, 2, 0)) / 3 dof, times nu / (nu - 2) = 3
    np.testing.assert_allclose(var, np.array([2.0, 2.0, 0.0]) / 3 * 3 * 1.5)  # (1 + 1/n)
    c, var, trained = oc.correction(3)  # unseen: the mean of all flights, random effects
    assert not trained
    all_ = np.array([v for _, v in PER_FLIGHT.values()])
    np.testing.assert_allclose(c, all_.mean(0))  # (0.2, 1.2, 0.8)
    # Zone means (2, 0, 2) and (-1, 2, 0) of 2 and 3 flights: MSB = sum n_z (m_z - mean)^2
    # / (Z - 1) = (10.8, 4.8, 4.8), MSW = (2, 2, 0) / 3; n0 = (5 - 13/5) / 1 = 2.4, and the
    # mean's share of tau^2 13/25: V = (1 + 0.52) / 2.4 MSB + (1.2 - 1.52 / 2.4) MSW.
    w_b = 1.52 / 2.4
    # Student factors: none for MSB's 1 dof, 3 / (3 - 2) for MSW's 3.
    v = w_b * np.array([10.8, 4.8, 4.8]) + (1.2 - w_b) * np.array([2.0, 2.0, 0.0]) / 3 * 3
    np.testing.assert_allclose(var, v)
    assert np.all(var >= oc.correction(2)[1])
    # Leaving a1 out: zone 1 has one flight left; the pooled spread is zone 2's alone, of
    # 2 dof, so no t factor exists and the prior is its floor.
    c, var, _ = oc.correction(1, exclude="a1")
    np.testing.assert_allclose(c, [3.0, 0.0, 2.0])
    np.testing.assert_allclose(var, np.maximum([0.0, 1.0, 0.0],
                                               np.square(SINGLE_FLIGHT_SIGMA_M)) * 2)
    back = OffsetCorrector.from_dict(oc.to_dict())
    assert back.correction(2)[0].tolist() == oc.correction(2)[0].tolist()


def test_apply_adds_offset_and_variance_on_position_only():
    oc = OffsetCorrector.fit({k: (z, np.array(v)) for k, (z, v) in PER_FLIGHT.items()})
    s = synthetic_sample(np.random.default_rng(0), k=50, outage=None)
    dx, P = tfs_fusion(s)
    dx2, P2 = oc.apply(dx, P, zone=2)
    np.testing.assert_allclose(dx2[:, :3] - dx[:, :3], np.broadcast_to([-1.0, 2.0, 0.0], (50, 3)))
    np.testing.assert_array_equal(dx2[:, 3:], dx[:, 3:])
    d = np.diagonal(P2 - P, axis1=1, axis2=2)
    np.testing.assert_allclose(d[:, :3], np.broadcast_to(oc.correction(2)[1], (50, 3)))
    assert np.all(d[:, 3:] == 0.0)


def test_flight_offset_from_labels_uses_gnss_epochs():
    s = synthetic_sample(np.random.default_rng(1), k=200, outage=(10.0, 10.0))
    dx, _ = tfs_fusion(s)
    label = dx.copy()
    label[:, :3] += [0.5, -0.25, 1.0]
    label[~s.gnss_available, :3] += 50.0  # outage epochs must not count
    got = flight_offset([dataclasses.replace(s, d_label=label)], [dx])
    np.testing.assert_allclose(got, [0.5, -0.25, 1.0], atol=1e-12)
    with pytest.raises(ValueError, match="labelled"):
        flight_offset([s.__class__(**{**s.__dict__, "d_label": None})], [dx])


def test_within_flight_variance_adds_to_the_spread():
    rng = np.random.default_rng(2)
    res = {f"f{i}": (1, rng.normal([1.0, 2.0, 3.0], [0.5, 0.5, 1.0], (400, 3)) + i * 0.1)
           for i in range(4)}
    oc = OffsetCorrector.fit(res)
    means = np.array([r.mean(0) for _, r in res.values()])
    within = np.mean([r.var(0) for _, r in res.values()], axis=0)
    c, var, _ = oc.correction(1)
    np.testing.assert_allclose(c, means.mean(0))
    np.testing.assert_allclose(var, means.var(0, ddof=1) * 3 * 1.25 + within)  # nu = 3
    np.testing.assert_allclose(within, [0.25, 0.25, 1.0], rtol=0.2)
    back = OffsetCorrector.from_dict(oc.to_dict())
    np.testing.assert_allclose(back.correction(1)[1], var)


@pytest.mark.parametrize("zones, flights", [(2, 5), (3, 3), (2, 8)])
def test_predicted_offset_is_consistent_over_many_campaigns(zones, flights):
    """A new flight's offset deviation, divided by the predicted variance, has a mean NEES
    of 3 (3 axes) over many random campaigns of few flights: the sample spread of a few
    flights must not make the correction over-confident on average (1 / s^2 is biased).

    In an unseen zone the zones' own spread counts too. Where zone means lie apart as far
    as flights from them, taking the flights as exchangeable gave a mean NEES of 3.9-5.4;
    the random-effects variance gives 3.4-4.6 (with two or three zones their spread rests
    on one or two dof, for which no Student factor exists). Where zones are all alike it
    may fall below 3: a few zones cannot rule out a spread of zones."""
    rng = np.random.default_rng(3)
    sigma = np.array([0.8, 0.5, 1.5])
    trained, unseen, alike = [], [], []
    for _ in range(1500):
        zone_mean = sigma * rng.standard_normal((zones + 1, 3))
        per = {f"z{z}f{i}": (z, zone_mean[z] + sigma * rng.standard_normal(3))
               for z in range(zones) for i in range(flights)}
        oc = OffsetCorrector.fit(per)
        c, var, _ = oc.correction(0)
        trained.append(np.sum((zone_mean[0] + sigma * rng.standard_normal(3) - c) ** 2 / var))
        c, var, _ = oc.correction(zones)
        unseen.append(np.sum((zone_mean[zones] + sigma * rng.standard_normal(3) - c) ** 2
                             / var))
        same = {k: (z, v - zone_mean[z]) for k, (z, v) in per.items()}  # zones all alike
        c, var, _ = OffsetCorrector.fit(same).correction(zones)
        alike.append(np.sum((sigma * rng.standard_normal(3) - c) ** 2 / var))
    assert 2.7 < np.mean(trained) < 3.3
    assert 2.0 < np.mean(unseen) < 4.8
    assert 1.8 < np.mean(alike) < 3.3


def test_unseen_zone_without_separable_spreads_takes_flights_as_exchangeable():
    """One zone, or zones of one flight each: nothing tells a zone's spread from a
    flight's, and the unseen zone's variance is the flights' about their mean (t, 1 + 1/N)."""
    flights = {"a": [0.0, 1.0, 2.0], "b": [2.0, 1.0, 0.0], "c": [1.0, 4.0, 1.0],
               "d": [3.0, 2.0, 1.0]}
    a = np.array(list(flights.values()))
    expected = a.var(0, ddof=1) * 3 / 1 * 1.25
    one_zone = OffsetCorrector.fit({k: (1, np.array(v)) for k, v in flights.items()})
    singletons = OffsetCorrector.fit({k: (i, np.array(v))
                                      for i, (k, v) in enumerate(flights.items())})
    no_zone = OffsetCorrector.fit({k: (None, np.array(v)) for k, v in flights.items()})
    for oc in (one_zone, singletons, no_zone):
        c, var, trained = oc.correction(9)
        assert not trained
        np.testing.assert_allclose(c, a.mean(0))
        np.testing.assert_allclose(var, expected)
