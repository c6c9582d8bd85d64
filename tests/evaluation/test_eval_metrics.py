"""Metrics on synthetic trajectories with known errors."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp
from scipy.stats import chi2

from blends.data.flight import Flight, GroundTruth
from blends.evaluation import metrics as M
from blends.navigation import earth
from blends.navigation import state as st
from blends.navigation.records import Trajectory
from blends.navigation.rotation import quat_from_rotvec, quat_multiply
from blends.navigation.sensors import ImuData, PositionFixes

REF = (np.deg2rad(30.599929), np.deg2rad(34.867308), 526.594)
T0 = 1_634_567_890.25  # absolute Unix time, as INSANE gives it


def truth_motion(s):
    """Circle of 50 m radius, slow climb, yaw along the track, gentle roll/pitch."""
    w, r = 2 * np.pi / 60.0, 50.0
    p = np.stack([200 + r * np.cos(w * s), -100 + r * np.sin(w * s), -20 - 0.05 * s], -1)
    v = np.stack([-r * w * np.sin(w * s), r * w * np.cos(w * s), np.full_like(s, -0.05)], -1)
    yaw = np.arctan2(v[:, 1], v[:, 0])
    roll, pitch = 0.1 * np.sin(0.3 * s), 0.05 * np.cos(0.2 * s)
    z = np.zeros_like(s)
    q = quat_multiply(quat_from_rotvec(np.stack([z, z, yaw], -1)),
                      quat_multiply(quat_from_rotvec(np.stack([z, pitch, z], -1)),
                                    quat_from_rotvec(np.stack([roll, z, z], -1))))
    return p, v, q


def make_flight(duration=120.0, rate=10.0, with_velocity=True, drop=None):
    t = T0 + np.arange(0.0, duration + 1e-9, 1.0 / rate)
    if drop is not None:  # remove truth samples in (a, b) seconds after T0: an RTK dropout
        keep = ~((t > T0 + drop[0]) & (t < T0 + drop[1]))
        t = t[keep]
    p, v, q = truth_motion(t - T0)
    truth = GroundTruth(t, p, q, v if with_velocity else None)
    imu = ImuData(t[:2], np.zeros((2, 3)), np.zeros((2, 3)))
    gnss = PositionFixes(t[:1], np.array([REF[0]]), np.array([REF[1]]), np.array([REF[2]]),
                         np.ones((1, 3)))
    return Flight("synthetic_1", imu, gnss, REF, truth=truth, zone=3)


def make_trajectory(method, t, p_ned, v=None, q=None, P=None):
    lat, lon, h = earth.ned_to_geodetic(p_ned, REF)
    k = t.size
    x = np.zeros((k, st.NX))
    x[:, st.LAT], x[:, st.LON], x[:, st.H] = lat, lon, h
    x[:, st.VEL] = 0.0 if v is None else v
    x[:, st.QUAT] = [1.0, 0, 0, 0] if q is None else q
    if P is None:
        P = np.broadcast_to(np.eye(st.NE), (k, st.NE, st.NE)).copy()
    return Trajectory(method, t, x, P)


def offset_trajectory(method, t, offset):
    p, v, q = truth_motion(t - T0)
    return make_trajectory(method, t, p + offset, v, q)


# --------------------------------------------------------------------------- PRMSE


def test_constant_offset_gives_exact_prmse_per_axis_and_3d():
    flight = make_flight()
    t = T0 + np.arange(0.0, 120.0, 0.2)  # on truth samples: no interpolation error
    s = M.method_series(flight, offset_trajectory("ekf", t, [1.5, -2.0, 3.0]))
    np.testing.assert_allclose(s.e_ned, np.tile([1.5, -2.0, 3.0], (t.size, 1)), atol=1e-6)
    r = M.prmse(s.e_ned)
    assert r["n"] == pytest.approx(1.5, abs=1e-6)
    assert r["e"] == pytest.approx(2.0, abs=1e-6)
    assert r["d"] == pytest.approx(3.0, abs=1e-6)
    assert r["h"] == pytest.approx(2.5, abs=1e-6)
    assert r["3d"] == pytest.approx(math.sqrt(1.5**2 + 4 + 9), abs=1e-6)
    assert r["n_epochs"] == t.size


def test_prmse_3d_is_root_sum_of_axis_squares_for_random_errors():
    e = np.random.default_rng(1).normal(size=(500, 3)) * [1.0, 2.0, 0.5] + [0.3, -0.1, 0.2]
    r = M.prmse(e)
    assert r["3d"] == pytest.approx(math.sqrt(r["n"] ** 2 + r["e"] ** 2 + r["d"] ** 2), rel=1e-12)
    assert r["n"] == pytest.approx(math.sqrt(np.mean(e[:, 0] ** 2)), rel=1e-12)


def test_prmse_skips_nan_rows_and_empty_is_nan():
    e = np.array([[1.0, 0, 0], [np.nan, 5, 5], [1.0, 0, 0]])
    assert M.prmse(e)["n"] == 1.0 and M.prmse(e)["n_epochs"] == 2
    assert math.isnan(M.prmse(np.empty((0, 3)))["3d"])


def test_improvement_matches_seed_paper_table():
    ekf = {"n": 3.695, "e": 1.134, "d": 3.837, "3d": 5.289}
    blends = {"n": 2.509, "e": 0.757, "d": 3.746, "3d": 4.408}
    imp = M.improvement_pct(ekf, blends)
    assert round(imp["n"], 1) == 32.1 and round(imp["e"], 1) == 33.2  # paper rounds E to 33.3
    assert round(imp["3d"], 1) == 16.7
    assert math.isnan(imp["h"])  # absent axis is not invented
    assert M.improvement_pct({"n": 2.0}, {"n": 3.0})["n"] == pytest.approx(-50.0)


# --------------------------------------------------------------------------- truth window


def test_epochs_outside_truth_span_are_excluded_and_counted():
    flight = make_flight(duration=60.0)
    t = T0 + np.arange(-5.0, 63.0, 0.2)  # 5 s before and 3 s after the truth
    s = M.method_series(flight, offset_trajectory("ekf", t, [1.0, 0, 0]))
    outside = (t < T0) | (t > T0 + 60.0 + 1e-9)
    assert s.n_outside_truth == int(outside.sum()) > 0
    np.testing.assert_array_equal(s.scored, ~outside)
    assert np.all(np.isnan(s.e_ned[outside]))
    assert M.prmse(s.e_ned)["n"] == pytest.approx(1.0, abs=1e-6)


def test_truth_gap_is_not_bridged():
    flight = make_flight(duration=60.0, drop=(20.0, 23.0))
    t = T0 + np.arange(0.0, 60.0, 0.2) + 0.05
    s = M.method_series(flight, offset_trajectory("ekf", t, [0.0, 0, 0]))
    in_gap = (t > T0 + 20.0) & (t < T0 + 23.0)
    assert s.n_truth_gap == int(in_gap.sum()) > 0
    assert not np.any(s.scored[in_gap]) and np.all(s.scored[~in_gap])
    # Elsewhere linear interpolation of a 50 m circle at 10 Hz is good to r w^2 dt^2 / 8.
    assert np.nanmax(np.abs(s.e_ned)) < 50 * (2 * np.pi / 60) ** 2 * 0.01 / 8 * 1.01


def test_slerp_matches_scipy_and_position_is_linear():
    rng = np.random.default_rng(7)
    tt = np.arange(10.0)
    q = Rotation.from_rotvec(rng.normal(scale=0.8, size=(10, 3))).as_quat()  # x, y, z, w
    q_wxyz = np.roll(q, 1, axis=1)
    q_wxyz[3] *= -1.0  # a sign flip must not change the interpolated rotation
    p = rng.normal(size=(10, 3)) * 10
    truth = GroundTruth(tt, p, q_wxyz)
    t = np.sort(rng.uniform(0.0, 9.0, 200))
    got = M.interpolate_truth(truth, t, max_gap_s=2.0)
    want = Slerp(tt, Rotation.from_quat(q))(t)
    got_rot = Rotation.from_quat(np.roll(got.q_nb, -1, axis=1))
    assert np.max((got_rot * want.inv()).magnitude()) < 1e-10
    i = np.floor(t).astype(int)
    f = t - i
    np.testing.assert_allclose(got.p_ned, p[i] + f[:, None] * (p[i + 1] - p[i]), atol=1e-12)
    at_keys = M.interpolate_truth(truth, tt, max_gap_s=2.0)
    np.testing.assert_allclose(np.abs(np.sum(at_keys.q_nb * truth.q_nb, axis=1)), 1.0,
                               atol=1e-12)


# --------------------------------------------------------------------------- outages


def ramp_case():
    flight = make_flight(duration=100.0)
    t = T0 + np.arange(0.0, 100.0, 0.2)
    start, end = T0 + 40.0, T0 + 50.0
    err = np.zeros((t.size, 3))
    inside = (t >= start) & (t < end)
    dt = t[inside] - start
    err[inside] = np.stack([0.4 * dt, -0.3 * dt, 0.1 * dt], -1)
    p, v, q = truth_motion(t - T0)
    return flight, t, (start, end), inside, err, make_trajectory("ekf", t, p + err, v, q)


def test_outage_mask_is_half_open():
    t = np.array([0.0, 1.0, 2.0, 3.0])
    np.testing.assert_array_equal(M.outage_mask(t, [(1.0, 3.0)]), [False, True, True, False])
    np.testing.assert_array_equal(M.outage_mask(t, [(0.0, 1.0), (3.0, 4.0)]),
                                  [True, False, False, True])


def test_outage_prmse_and_drift_on_a_ramp():
    flight, t, (a, b), inside, err, tr = ramp_case()
    res = M.evaluate_methods(flight, {"ekf": tr}, outages=[(a, b)])
    m = res["methods"]["ekf"]
    o = m["outage"]["per_outage"][0]
    last = t[inside][-1]
    assert o["n_epochs"] == int(inside.sum()) == 50
    assert o["max_horizontal_error_m"] == pytest.approx(0.5 * (last - a), abs=1e-6)
    assert o["final_horizontal_error_m"] == pytest.approx(0.5 * (last - a), abs=1e-6)
    assert o["t_final"] == pytest.approx(last)
    assert o["final_3d_error_m"] == pytest.approx(math.sqrt(0.26) * (last - a), abs=1e-6)
    assert o["horizontal_error_at_start_m"] == pytest.approx(0.0, abs=1e-6)
    want = np.sqrt(np.mean(err[inside] ** 2, axis=0))
    assert o["prmse"]["n"] == pytest.approx(want[0], abs=1e-6)
    assert m["outage"]["prmse"]["3d"] == pytest.approx(np.sqrt(np.sum(want**2)), abs=1e-6)
    assert m["prmse"]["n"] == pytest.approx(np.sqrt(np.mean(err[:, 0] ** 2)), abs=1e-6)
    assert m["outage"]["max_horizontal_error_m"] == pytest.approx(o["max_horizontal_error_m"])


def test_outage_without_epochs_reports_none_in_json():
    flight, t, _, _, _, tr = ramp_case()
    res = M.evaluate_methods(flight, {"ekf": tr}, outages=[(T0 + 500.0, T0 + 510.0)])
    o = res["methods"]["ekf"]["outage"]["per_outage"][0]
    assert o["n_epochs"] == 0 and o["max_horizontal_error_m"] is None
    json.dumps(res, allow_nan=False)
    with pytest.raises(ValueError, match="end must be after start"):
        M.evaluate_methods(flight, {"ekf": tr}, outages=[(T0 + 5.0, T0 + 5.0)])


# --------------------------------------------------------------------------- NEES


def gaussian_case(scale=1.0, seed=3):
    """Errors drawn from the very covariance the trajectory reports."""
    flight = make_flight(duration=399.9)
    t = flight.truth.t
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(st.NE, st.NE))
    C = A @ A.T + st.NE * np.eye(st.NE)
    C /= np.sqrt(np.outer(np.diag(C), np.diag(C)))  # a correlation matrix
    sigma = np.r_[[2.0, 1.7, 3.0], [0.2] * 3, [1e-2] * 3, [3e-2] * 3, [1e-3] * 3]
    P = C * np.outer(sigma, sigma)
    dx = rng.multivariate_normal(np.zeros(st.NE), P, size=t.size) * scale
    p, v, q = truth_motion(t - T0)
    x_true = make_trajectory("truth", t, p, v, q).x
    x_est = st.boxplus(x_true, -dx)  # so that boxminus(x_true, x_est) == dx
    tr = Trajectory("ekf", t, x_est, np.broadcast_to(P, (t.size, st.NE, st.NE)).copy())
    return flight, tr


def test_nees_equals_dof_on_average_for_consistent_errors():
    flight, tr = gaussian_case()
    m = M.evaluate_methods(flight, {"ekf": tr})["methods"]["ekf"]["nees"]
    n = m["position"]["n_epochs"]
    assert n == tr.t.size
    for key, dof in (("position", 3), ("attitude", 3), ("nav9", 9)):
        assert m[key]["dof"] == dof
        assert m[key]["mean"] == pytest.approx(dof, rel=0.05)
        assert m[key]["consistent"] is True
        lo, hi = m[key]["band95"]
        assert (lo, hi) == pytest.approx(tuple(chi2.ppf([0.025, 0.975], n * dof) / n))
        assert m[key]["fraction_in_epoch_band"] == pytest.approx(0.95, abs=0.02)


def test_nees_scales_by_four_when_errors_double():
    flight, tr1 = gaussian_case(1.0)
    _, tr2 = gaussian_case(2.0)
    s1, s2 = M.method_series(flight, tr1), M.method_series(flight, tr2)
    np.testing.assert_allclose(s2.nees_position, 4 * s1.nees_position, rtol=1e-5)
    np.testing.assert_allclose(s2.nees_nav, 4 * s1.nees_nav, rtol=1e-5)
    stats = M.nees_statistics(s2.nees_position, 3)
    assert stats["mean"] == pytest.approx(12.0, rel=0.05) and stats["consistent"] is False


def test_nees_without_truth_velocity_has_no_nav9_and_bad_covariance_is_nan():
    flight = make_flight(with_velocity=False)
    t = T0 + np.arange(0.0, 10.0, 0.2)
    tr = offset_trajectory("ekf", t, [1.0, 2.0, 2.0])
    tr.P[3] = -np.eye(st.NE)  # not positive definite at one epoch
    s = M.method_series(flight, tr)
    assert s.nees_nav is None
    assert np.isnan(s.nees_position[3])
    np.testing.assert_allclose(np.delete(s.nees_position, 3), 9.0, rtol=1e-6)
    res = M.evaluate_methods(flight, {"ekf": tr})
    assert res["methods"]["ekf"]["nees"]["nav9"] is None
    assert res["methods"]["ekf"]["nees"]["position"]["n_not_pd"] == 1
    assert res["methods"]["ekf"]["nees"]["position"]["n_epochs"] == t.size - 1


def test_chi2_band_contains_dof():
    lo, hi = M.chi2_band(100, 3)
    assert lo < 3 < hi and hi - lo < 1.0
    assert math.isnan(M.chi2_band(0, 3)[0])


# --------------------------------------------------------------------------- PCI


def test_pci_value_and_sign_position_and_full():
    P_ref = np.diag(np.r_[[4.0] * 3, [1.0] * 12])[None]
    P_small = np.eye(15)[None]
    P_big = np.diag(np.r_[[8.0] * 3, [1.0] * 12])[None]
    assert M.pci(P_ref, P_small, "position")[0] == pytest.approx(75.0)
    assert M.pci(P_ref, P_small, "full")[0] == pytest.approx(100 * (24 - 15) / 24)
    assert M.pci(P_ref, P_big, "position")[0] == pytest.approx(-100.0)
    assert M.pci(P_ref, P_ref, "full")[0] == 0.0
    with pytest.raises(ValueError):
        M.pci(P_ref, P_ref, "velocity")


def test_pci_series_matches_epochs_and_summaries():
    flight = make_flight(duration=60.0)
    t = T0 + np.arange(0.0, 60.0, 0.2)
    ekf = offset_trajectory("ekf", t, [0, 0, 0])
    ekf.P[:] = np.diag(np.r_[[4.0] * 3, [1.0] * 12])
    tfs = offset_trajectory("tfs", t[::2], [0, 0, 0])  # every other epoch only
    tfs.P[:] = np.eye(15)
    tfs.P[tfs.t > T0 + 30] *= 2.0  # worse than half as good later
    odd = offset_trajectory("odd", t[:-1] + 0.1, [0, 0, 0])  # no shared epochs
    res = M.evaluate_methods(flight, {"ekf": ekf, "tfs": tfs, "odd": odd},
                             outages=[(T0 + 40.0, T0 + 50.0)])
    pci = res["methods"]["tfs"]["pci"]["position"]
    assert pci["n_epochs"] == tfs.t.size
    assert pci["max"] == pytest.approx(75.0) and pci["min"] == pytest.approx(50.0)
    assert pci["mean_outage"] == pytest.approx(50.0)
    assert res["methods"]["ekf"]["pci"]["position"]["mean"] == 0.0
    assert res["methods"]["odd"]["pci"]["position"]["n_epochs"] == 0
    assert res["same_epochs"] is False


def test_pci_series_equals_pci_of_the_matched_covariances():
    rng = np.random.default_rng(7)
    t = T0 + np.arange(0.0, 20.0, 0.2)
    ref = offset_trajectory("ekf", t, [0, 0, 0])
    other = offset_trajectory("tfs", np.r_[t[:50], t[50:] + 0.05], [0, 0, 0])  # 50 unmatched
    for tr in (ref, other):
        a = rng.normal(size=(tr.t.size, 15, 15))
        tr.P[:] = a @ np.swapaxes(a, 1, 2)
    ref.P[3] = 0.0  # a zero reference trace gives NaN, as pci does
    pos, full = M.pci_series(ref, other)
    idx = M.match_epochs(ref.t, other.t)
    m = idx >= 0
    assert np.count_nonzero(~m) == 50 and np.isnan(pos[~m]).all() and np.isnan(full[~m]).all()
    np.testing.assert_array_equal(pos[m], M.pci(ref.P[idx[m]], other.P[m], "position"))
    np.testing.assert_array_equal(full[m], M.pci(ref.P[idx[m]], other.P[m], "full"))
    assert np.isnan(pos[3]) and np.isfinite(pos[m][4:]).all()


def test_methods_sharing_epochs_are_scored_as_each_alone():
    flight = make_flight(duration=30.0)
    t = T0 + np.arange(0.0, 30.0, 0.2)
    trs = {"ekf": offset_trajectory("ekf", t, [1, 0, 0]),
           "tfs": offset_trajectory("tfs", t, [0, 2, 0]),
           "odd": offset_trajectory("odd", t[:-1] + 0.1, [0, 0, 3])}
    together = M.compute_series(flight, trs)
    for name, tr in trs.items():
        alone = M.method_series(flight, tr, trs["ekf"])
        for field, value in dataclasses.asdict(alone).items():
            if isinstance(value, np.ndarray):
                np.testing.assert_array_equal(getattr(together[name], field), value, field)
            else:
                assert getattr(together[name], field) == value, field


def test_no_reference_gives_no_pci_or_improvement():
    flight = make_flight(duration=30.0)
    t = T0 + np.arange(0.0, 30.0, 0.2)
    res = M.evaluate_methods(flight, {"tfs": offset_trajectory("tfs", t, [1, 0, 0])})
    assert res["reference"] is None
    assert res["methods"]["tfs"]["pci"] is None
    assert res["methods"]["tfs"]["improvement_pct"] is None


# --------------------------------------------------------------------------- the whole dict


def test_evaluate_methods_improvement_timings_and_json():
    flight = make_flight(duration=60.0)
    t = T0 + np.arange(0.0, 60.0, 0.2)
    trs = {"ekf": offset_trajectory("ekf", t, [2.0, 0, 0]),
           "blends": offset_trajectory("blends", t, [1.0, 0, 0])}
    res = M.evaluate_methods(flight, trs, outages=[(T0 + 10, T0 + 20)],
                             timings={"ekf": 1.25, "blends": {"inference": 0.5}})
    text = json.dumps(res, allow_nan=False)
    back = json.loads(text)
    assert set(back["methods"]) == {"ekf", "blends"}
    assert back["flight"] == "synthetic_1" and back["zone"] == 3
    assert back["outages"][0]["start_after_t0_s"] == pytest.approx(10.0)
    imp = back["methods"]["blends"]["improvement_pct"]
    assert imp["n"] == pytest.approx(50.0, abs=1e-4) and imp["3d"] == pytest.approx(50.0, abs=1e-4)
    assert back["methods"]["ekf"]["improvement_pct"]["3d"] == 0.0
    assert back["methods"]["ekf"]["timing_s"] == 1.25
    assert back["methods"]["blends"]["timing_s"] == {"inference": 0.5}
    assert back["same_epochs"] is True


def test_bad_shapes_and_missing_truth_are_refused():
    flight = make_flight(duration=10.0)
    t = T0 + np.arange(0.0, 10.0, 0.2)
    tr = offset_trajectory("ekf", t, [0, 0, 0])
    bad = Trajectory("ekf", t, tr.x[:, :10], tr.P)
    with pytest.raises(ValueError, match="expected x"):
        M.method_series(flight, bad)
    no_truth = Flight("x", flight.imu, flight.gnss, REF)
    with pytest.raises(ValueError, match="no ground truth"):
        M.method_series(no_truth, tr)
    with pytest.raises(ValueError, match="no ground truth"):
        M.evaluate_methods(no_truth, {"ekf": tr}, series=M.compute_series(flight, {"ekf": tr}))


def test_summaries_over_runs():
    flight = make_flight(duration=60.0)
    t = T0 + np.arange(0.0, 60.0, 0.2)
    runs = []
    for off in (1.0, 3.0):
        trs = {"ekf": offset_trajectory("ekf", t, [off, 0, 0]),
               "tfs": offset_trajectory("tfs", t, [off / 2, 0, 0])}
        runs.append(M.evaluate_methods(flight, trs, outages=[(T0 + 10, T0 + 20)]))
    mc = M.summarize_runs(runs)
    assert mc["n_runs"] == 2
    d = mc["methods"]["ekf"]["prmse_3d"]
    assert d["mean"] == pytest.approx(2.0, abs=1e-6)
    assert d["std"] == pytest.approx(math.sqrt(2.0), abs=1e-6)
    assert mc["methods"]["tfs"]["improvement_3d_pct"]["mean"] == pytest.approx(50.0, abs=1e-4)
    by_len = M.summarize_outage_lengths({30.0: runs[:1], 10.0: runs})
    assert list(by_len) == ["10", "30"] and by_len["30"]["n_runs"] == 1
    drift = M.outage_error_by_length({10.0: runs})
    assert drift[10.0]["ekf"] == pytest.approx([1.0, 3.0], abs=1e-6)
    json.dumps(M.to_jsonable(mc), allow_nan=False)
    assert M.describe([])["mean"] is None and M.describe([1.0])["std"] is None


def test_two_outages_rms_of_max_drift_and_mean_final():
    flight, t, (a, b), inside, err, tr = ramp_case()
    second = (T0 + 70.0, T0 + 75.0)  # no error growth here: drift 0
    res = M.evaluate_methods(flight, {"ekf": tr}, outages=[(a, b), second])
    o = res["methods"]["ekf"]["outage"]
    d1 = o["per_outage"][0]["max_horizontal_error_m"]
    assert o["per_outage"][1]["max_horizontal_error_m"] == pytest.approx(0.0, abs=1e-6)
    assert o["rms_max_horizontal_error_m"] == pytest.approx(d1 / math.sqrt(2), abs=1e-6)
    assert o["mean_final_horizontal_error_m"] == pytest.approx(d1 / 2, abs=1e-6)
    assert o["prmse"]["n_epochs"] == 50 + 25
