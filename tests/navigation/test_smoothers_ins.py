"""TFS and RTSS on INS flights that follow the filter's own noise model."""

import numpy as np
import pytest
from motion import truth_states
from scipy.stats import chi2

from blends.config import FilterConfig
from blends.data.simulator import consistent_flight
from blends.navigation.filters import backward_filter, forward_filter
from blends.navigation.smoothers import rtss, tfs
from blends.navigation.state import boxminus, boxplus
from blends.pipeline import ekf_trajectory

# The consistent flights have no latency; their lever arm is the filter's own.
CONFIG = FilterConfig(gnss_noise="fixed", gnss_sigma_horizontal_m=0.5, gnss_sigma_vertical_m=1.0,
                      gnss_latency_s=0.0)
N_RUNS = 5
OUTAGE = (70.0, 80.0)
ENDS = 25.0  # seconds at each end excluded where a smoother lacks one of its two sides
SETTLED = 50.0  # take-off and heading convergence of the forward filter are over


@pytest.fixture(scope="module")
def runs():
    out = []
    for seed in range(N_RUNS):
        flight = consistent_flight(140.0, CONFIG, 200 + seed, motion="mixed")
        t0 = flight.t0
        fwd = forward_filter(flight.imu, flight.gnss, CONFIG,
                             outages=((t0 + OUTAGE[0], t0 + OUTAGE[1]),))
        bwd = backward_filter(flight.imu, fwd, CONFIG)
        traj = {"ekf": ekf_trajectory(fwd.records), "tfs": tfs(fwd.records, bwd),
                "rtss": rtss(fwd.records)}
        truth = truth_states(flight, fwd.records.t, with_biases=False)
        errors = {m: boxminus(truth, tr.x)[:, :9] for m, tr in traj.items()}
        out.append((flight, fwd, bwd, traj, errors))
    return out


def test_smoothed_covariances_are_no_larger_than_the_forward_ones(runs):
    for _, fwd, _, traj, _ in runs:
        for m in ("tfs", "rtss"):
            diff = fwd.records.P_post - traj[m].P
            assert np.linalg.eigvalsh(diff).min() > -1e-9 * np.abs(fwd.records.P_post).max()


def test_tfs_and_rtss_agree_away_from_the_ends(runs):
    for flight, fwd, _, traj, _ in runs:
        t = fwd.records.t - flight.t0
        inner = (t > SETTLED) & (t < t[-1] - ENDS)
        d = boxminus(traj["tfs"].x[inner], traj["rtss"].x[inner])[:, :3]
        sigma = np.sqrt(np.einsum("kii->ki", traj["rtss"].P[inner])[:, :3])
        # They differ only by linearization: RTSS keeps the forward filter's early
        # nominal (heading still converging), the TFS has a second, independent one.
        ratio = np.abs(d) / sigma
        assert np.sqrt(np.mean(ratio**2)) < 0.2
        assert ratio.max() < 1.0


def test_rtss_end_epoch_equals_the_forward_filter(runs):
    for _, fwd, _, traj, _ in runs:
        r = fwd.records
        np.testing.assert_allclose(traj["rtss"].x[-1], boxplus(r.x_post[-1], r.dx_post[-1]))
        np.testing.assert_array_equal(traj["rtss"].P[-1], r.P_post[-1])


def test_inside_the_outage_the_smoothers_beat_the_ekf(runs):
    for flight, fwd, _, _, errors in runs:
        t = fwd.records.t - flight.t0
        inside = (t >= OUTAGE[0]) & (t < OUTAGE[1])
        rms = {m: np.sqrt(np.mean(np.sum(e[inside, :3] ** 2, axis=1))) for m, e in errors.items()}
        assert rms["tfs"] < 0.5 * rms["ekf"]
        assert rms["rtss"] < 0.5 * rms["ekf"]


def test_mean_nees_of_both_smoothers_in_the_chi_square_band(runs):
    lo, hi = chi2.ppf([0.025, 0.975], 9 * N_RUNS) / N_RUNS
    for m in ("tfs", "rtss"):
        means = []
        for flight, fwd, _, traj, errors in runs:
            t = fwd.records.t - flight.t0
            inner = (t > ENDS) & (t < t[-1] - ENDS)
            e = errors[m][inner]
            P = traj[m].P[inner][:, :9, :9]
            means.append(np.mean(np.einsum("ki,kij,kj->k", e, np.linalg.inv(P), e)))
        assert lo < np.mean(means) < hi, (m, means)


def test_tfs_does_not_depend_on_the_diffuse_scale(runs):
    flight, fwd, bwd, traj, _ = runs[0]
    wide = backward_filter(flight.imu, fwd, CONFIG,
                           diffuse_scale=100.0 * CONFIG.backward_diffuse_scale)
    other = tfs(fwd.records, wide)
    d = boxminus(other.x, traj["tfs"].x)[:, :3]
    # Measured 2e-6..5e-6 m: the 1/scale prior leak below, float64 conditioning above.
    assert np.abs(d).max() < 1e-5


def test_rts_residual_must_use_the_prior_nominal(runs):
    # Forming the residual against the posterior nominal at k+1 double-counts the update
    # there; it must show up as a clearly worse smoother on a closed-loop INS.
    _, fwd, _, traj, errors = runs[0]
    r = fwd.records
    naive = type(r)(**{**r.__dict__, "x_prior": r.x_post, "dx_prior": r.dx_post})
    bad = rtss(naive)
    d = boxminus(bad.x, traj["rtss"].x)[:, :3]
    assert np.sqrt(np.mean(d**2)) > 0.05


# Two more outages on the same flights, both sides of the first one and after the heading
# has settled: 15 outages in all, so the band is narrow enough that a smoother whose
# covariance is 2x too small fails at every epoch below, 2x too large at the outage end.
MORE_OUTAGES = ((52.0, 60.0), (98.0, 106.0))


@pytest.fixture(scope="module")
def outage_runs(runs):
    """(flight, forward records, {method: trajectory}, outages) per flight and outage set."""
    out = []
    for flight, fwd, _, traj, _ in runs:
        out.append((flight, fwd.records, traj, (OUTAGE,)))
        t0 = flight.t0
        more = forward_filter(flight.imu, flight.gnss, CONFIG,
                              outages=tuple((t0 + a, t0 + b) for a, b in MORE_OUTAGES))
        bwd = backward_filter(flight.imu, more, CONFIG)
        out.append((flight, more.records, {"tfs": tfs(more.records, bwd),
                                           "rtss": rtss(more.records)}, MORE_OUTAGES))
    return out


def _outage_end_epochs(records, t0, start, end):
    """Where a smoother's two sides meet an outage: the last fix before it, its first and
    last epochs, the first fix after it."""
    t = records.t - t0
    return {"last_before": np.flatnonzero(records.has_fix & (t < start))[-1],
            "first_inside": np.flatnonzero(t >= start)[0],
            "last_inside": np.flatnonzero(t < end)[-1],
            "first_after": np.flatnonzero(records.has_fix & (t >= end))[0]}


def test_smoothers_nees_next_to_the_outage_ends_in_the_chi_square_band(outage_runs):
    # Position NEES at the epochs on both sides of both ends of every outage, per epoch
    # kind, against the two-sided 98 % band of its mean.
    n = sum(len(outages) for *_, outages in outage_runs)
    lo, hi = chi2.ppf([0.01, 0.99], 3 * n) / n
    for m in ("tfs", "rtss"):
        at: dict[str, list[float]] = {}
        for flight, rec, traj, outages in outage_runs:
            truth = truth_states(flight, rec.t, with_biases=False)
            for start, end in outages:
                for key, k in _outage_end_epochs(rec, flight.t0, start, end).items():
                    e = boxminus(truth[k:k + 1], traj[m].x[k:k + 1])[0, :3]
                    at.setdefault(key, []).append(e @ np.linalg.solve(traj[m].P[k, :3, :3], e))
        for key, values in at.items():
            assert len(values) == n and lo < np.mean(values) < hi, (m, key, values)
