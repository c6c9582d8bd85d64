"""Simulator statistics: noise levels, Gauss-Markov behaviour, the GNSS error budget,
quadrotor attitude, oracle, determinism and the campaign plan."""

import dataclasses
import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from blends.config import Config, FilterConfig, SimulatorConfig
from blends.data import sensors
from blends.data.insane import load_campaign, load_insane
from blends.data.simulator import (
    FlightPlan,
    campaign_plans,
    consistent_flight,
    draw_gnss_offsets,
    simulate_campaign,
    simulate_flight,
)
from blends.navigation import earth
from blends.navigation.rotation import quat_to_dcm, so3_log

CFG = SimulatorConfig()


def _quiet_gnss(cfg=CFG, **kw):
    """The default config with GNSS noise (GM, white) made negligible."""
    g = dataclasses.replace(cfg.gnss, gm_sigma_m=(1e-6,) * 3, white_sigma_m=(1e-6,) * 3,
                            stamp_jitter_ms=0.0, **kw)
    return dataclasses.replace(cfg, gnss=g)


def _antenna_ned(flight, tau, lever):
    st = flight.meta["trajectory"].evaluate(tau)
    return earth.geodetic_to_ned(*st.point(lever), flight.ref), st


def _gnss_ned(flight):
    g = flight.gnss
    return earth.geodetic_to_ned(g.lat, g.lon, g.alt, flight.ref)


# ----------------------------------------------------------------------------- processes


def test_white_noise_rms_matches_density_on_irregular_times():
    rng = np.random.default_rng(0)
    t = np.cumsum(np.r_[0.0, rng.uniform(0.004, 0.0062, 200_000)])
    q = np.array([1e-3, 2e-3, 5e-4])
    n = sensors.white_from_density(t, q, rng)
    scaled = n * np.sqrt(sensors.sample_intervals(t))[:, None] / q
    np.testing.assert_allclose(np.sqrt(np.mean(scaled**2, axis=0)), 1.0, atol=0.01)
    # The trapezoid integral over T has variance q^2 T (what Qd = q^2 dt assumes).
    seg = 2000
    dt = np.diff(t)
    incr = 0.5 * (n[1:] + n[:-1]) * dt[:, None]
    m = incr.shape[0] // seg
    sums = incr[: m * seg].reshape(m, seg, 3).sum(axis=1)
    span = np.diff(t)[: m * seg].reshape(m, seg).sum(axis=1).mean()
    np.testing.assert_allclose(sums.std(axis=0) / (q * np.sqrt(span)), 1.0, atol=0.1)
    w = sensors.white(100_000, [0.25, 0.4, 1.0], rng)
    np.testing.assert_allclose(w.std(axis=0), [0.25, 0.4, 1.0], rtol=0.02)


@pytest.mark.parametrize("rate_hz", [1.0, 10.0, 200.0])
def test_gauss_markov_sigma_and_correlation_at_any_rate(rate_hz):
    sigma, tau = 0.7, 5.0
    rng = np.random.default_rng(int(rate_hz))
    t = np.arange(0.0, 10 * tau, 1.0 / rate_hz)
    x = sensors.gauss_markov(t, sigma, tau, rng, n_axes=400)
    assert x.std() == pytest.approx(sigma, rel=0.03)
    assert x[0].std() == pytest.approx(sigma, rel=0.1)  # stationary from the start
    lag = int(round(tau * rate_hz))
    rho = np.mean(x[:-lag] * x[lag:]) / np.mean(x**2)
    assert rho == pytest.approx(np.exp(-1.0), abs=0.04)


def test_gauss_markov_on_irregular_times_keeps_sigma():
    rng = np.random.default_rng(3)
    t = np.cumsum(rng.exponential(0.5, 2000))
    x = sensors.gauss_markov(t, 2.0, 3.0, rng, n_axes=300)
    assert x.std() == pytest.approx(2.0, rel=0.03)


# ----------------------------------------------------------------------------- IMU


@pytest.fixture(scope="module")
def flight():
    return simulate_flight(FlightPlan("mars_1", 1, 150.0, ("figure8", "circle")), CFG, 11)


def _imu_residual(f):
    """Measured minus exact readings minus true biases: white noise plus vibration."""
    tau = f.imu.t - f.imu.t[0]
    st = f.meta["trajectory"].evaluate(tau)
    gyro, accel = st.imu()
    b = f.meta["truth_imu_bias"]
    return tau, f.imu.gyro - gyro - b["gyro"], f.imu.accel - accel - b["accel"]


def test_imu_noise_levels_at_rest_and_in_flight(flight):
    tau, dg, da = _imu_residual(flight)
    ev = flight.meta["events"]
    model = CFG.imu.error_model()
    dt = np.mean(np.diff(tau))
    rest = tau < ev["motors_on"]
    # Motors off: only the sensor's white noise, at exactly its configured density.
    np.testing.assert_allclose(da[rest].std(axis=0), model.accel_vrw_si / np.sqrt(dt),
                               rtol=0.06)
    np.testing.assert_allclose(dg[rest].std(axis=0), model.gyro_arw_si / np.sqrt(dt),
                               rtol=0.06)
    # Flying: vibration on top, DESIGN 9's ~4e-2 m/s^2 and ~2e-3 rad/s per sample.
    fly = (tau > ev["liftoff"] + 2.0) & (tau < ev["touchdown"] - 1.0)
    acc = da[fly].std(axis=0)
    gyr = dg[fly].std(axis=0)
    assert np.all((acc > 0.025) & (acc < 0.05)), acc
    assert np.all((gyr > 1.5e-3) & (gyr < 2.5e-3)), gyr
    assert acc[2] > acc[0]  # rotor harmonics are strongest on the thrust axis
    assert 191.0 <= flight.meta["imu_rate_hz"] <= 199.0
    dts = np.diff(flight.imu.t)
    assert dts.std() > 1e-4  # timing jitter
    assert dts.min() > 0.0


def test_imu_biases_are_constant_plus_gauss_markov(flight):
    b = flight.meta["truth_imu_bias"]
    # Over 150 s with tau = 200 s, the bias wanders by about the GM sigma at most.
    model = CFG.imu.error_model()
    drift = b["accel"] - b["accel"][0]
    assert np.abs(drift).max() < 5 * model.accel_bias_gm_sigma_si
    assert np.abs(b["gyro"] - b["gyro"][0]).max() < 5 * model.gyro_bias_gm_sigma_si
    assert np.abs(b["gyro"] - b["gyro"][0]).max() > 0.0


def test_attitude_follows_the_measured_specific_force(flight):
    ev = flight.meta["events"]
    tau = flight.imu.t - flight.imu.t[0]
    fly = (tau > ev["liftoff"] + 2.0) & (tau < ev["touchdown"])
    a = flight.imu.accel[fly]
    # The measured specific force is along -z body (thrust) within noise and biases.
    ang = np.degrees(np.arctan2(np.hypot(a[:, 0], a[:, 1]), -a[:, 2]))
    assert np.median(ang) < 0.6
    assert np.percentile(ang, 99) < 2.0
    # ...while the vehicle really tilts (the body is not simply level).
    st = flight.meta["trajectory"].evaluate(tau[fly])
    tilt = np.degrees(np.arccos(np.clip(st.dcm_nb[:, 2, 2], -1, 1)))
    assert tilt.max() > 3.0


# ----------------------------------------------------------------------------- GNSS


def test_gnss_error_parts_add_up_exactly(flight):
    parts = flight.meta["gnss_error_parts"]
    ant, _ = _antenna_ned(flight, parts["tau_measured"], CFG.gnss.lever_arm_m)
    err = _gnss_ned(flight) - ant
    offset = np.array(flight.meta["gnss_offset_ned_m"])
    np.testing.assert_allclose(err, offset + parts["gm_ned"] + parts["white_ned"], atol=1e-6)
    lag = flight.gnss.t - flight.t0 - parts["tau_measured"]
    assert lag.mean() == pytest.approx(CFG.gnss.latency_s, abs=1e-3)


def test_latency_and_lever_arm_are_exactly_as_configured():
    cfg = _quiet_gnss(lever_arm_m=(0.3, -0.2, -0.21))
    f = simulate_flight(FlightPlan("x", 2, 120.0, ("circle",)), cfg, 5)
    offset = np.array(f.meta["gnss_offset_ned_m"])
    tau = f.gnss.t - f.t0
    p = _gnss_ned(f)
    # Against the antenna at the stamp minus the latency: the offset and nothing else.
    ant, _ = _antenna_ned(f, tau - cfg.gnss.latency_s, cfg.gnss.lever_arm_m)
    np.testing.assert_allclose(p - ant, np.broadcast_to(offset, p.shape), atol=1e-4)
    # Against the IMU point: off by exactly R_nb l.
    imu_pt, st = _antenna_ned(f, tau - cfg.gnss.latency_s, (0.0, 0.0, 0.0))
    lever_n = np.einsum("nij,j->ni", st.dcm_nb, cfg.gnss.lever_arm_m)
    np.testing.assert_allclose(p - imu_pt - offset, lever_n, atol=1e-4)
    # Regressing the error at the stamp time on the antenna velocity (and acceleration,
    # the second-order term) recovers the latency: p(t - L) - p(t) = -L v + L^2 / 2 a.
    h = 1e-3
    ant_now = _antenna_ned(f, tau, cfg.gnss.lever_arm_m)[0]
    ant_p = _antenna_ned(f, tau + h, cfg.gnss.lever_arm_m)[0]
    ant_m = _antenna_ned(f, tau - h, cfg.gnss.lever_arm_m)[0]
    v = ((ant_p - ant_m) / (2 * h))[:, :2].ravel()
    a = ((ant_p - 2 * ant_now + ant_m) / h**2)[:, :2].ravel()
    e = (p - ant_now - offset)[:, :2].ravel()
    coef = np.linalg.lstsq(np.column_stack([v, a]), e, rcond=None)[0]
    assert -coef[0] == pytest.approx(cfg.gnss.latency_s, abs=1e-3)


def test_gnss_error_decomposes_into_offset_gauss_markov_and_white():
    # A short GM correlation time makes the within-flight mean a sharp offset estimate.
    g = dataclasses.replace(CFG.gnss, gm_tau_s=1.0)
    cfg = dataclasses.replace(CFG, gnss=g)
    f = simulate_flight(FlightPlan("x", 1, 300.0, ("waypoints", "lawnmower")), cfg, 8)
    tau = f.gnss.t - f.t0 - g.latency_s  # latency as configured
    ant, _ = _antenna_ned(f, tau, g.lever_arm_m)
    err = _gnss_ned(f) - ant
    offset = np.array(f.meta["gnss_offset_ned_m"])
    gm, wn = np.array(g.gm_sigma_m), np.array(g.white_sigma_m)
    # Three standard errors of a mean of GM (2 tau / T effective samples) plus white.
    n = err.shape[0]
    tol = 3.0 * (gm * np.sqrt(2.0 * g.gm_tau_s / 300.0) + wn / np.sqrt(n))
    assert np.all(np.abs(err.mean(axis=0) - offset) < tol)
    rem = err - offset
    # ~T / (2 tau) = 150 independent GM values: the sample std is good to ~6 %.
    np.testing.assert_allclose(rem.std(axis=0), np.hypot(gm, wn), rtol=0.18)
    # Lag-one correlation of GM + white: gm^2 exp(-dt/tau) / (gm^2 + white^2).
    dt = 1.0 / g.rate_hz
    rho = np.sum(rem[1:] * rem[:-1], axis=0) / np.sum(rem**2, axis=0)
    expect = gm**2 * np.exp(-dt / g.gm_tau_s) / (gm**2 + wn**2)
    np.testing.assert_allclose(rho, expect, atol=0.07)


def test_rtk_status_chain_dwell_times():
    t = np.arange(0.0, 20000.0, 0.125)
    st = sensors.markov_status(t, 90.0, 5.0, np.random.default_rng(2))
    assert np.mean(st == 1) == pytest.approx(90.0 / 95.0, abs=0.02)
    switches = np.count_nonzero(np.diff(st) != 0)
    assert switches / 2 == pytest.approx(20000.0 / 95.0, rel=0.2)


def test_campaign_and_zone_offsets_are_drawn_with_their_sigmas():
    camp, zones = [], []
    for seed in range(400):
        o = draw_gnss_offsets(CFG, seed)
        camp.append(o["campaign"])
        zones.append(o["zones"])
    np.testing.assert_allclose(np.std(camp, axis=0), CFG.gnss.campaign_offset_sigma_m,
                               rtol=0.12)
    np.testing.assert_allclose(np.std(np.vstack(zones), axis=0), CFG.gnss.zone_offset_sigma_m,
                               rtol=0.1)
    fixed = dataclasses.replace(CFG, gnss=dataclasses.replace(
        CFG.gnss, campaign_offset_m=(1.0, 2.0, 3.0), zone_offsets_m=(0.1,) * 9))
    o = draw_gnss_offsets(fixed, 0)
    np.testing.assert_array_equal(o["campaign"], [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(o["zones"], np.full((3, 3), 0.1))


def test_reported_accuracy_is_optimistic_and_horizontal_variances_equal(flight):
    var = flight.gnss.var_ned
    np.testing.assert_array_equal(var[:, 0], var[:, 1])  # cov_x == cov_y, as MAVROS
    h = np.sqrt(var[:, 0])
    assert 0.8 * 0.7 < h.mean() < 1.5 * 1.3
    np.testing.assert_allclose(np.sqrt(var[:, 2]) / h, CFG.gnss.reported_v_ratio, rtol=0.01)
    # Over flights with independent offsets, the actual error exceeds the reported one.
    ratios = []
    for seed in range(6):
        f = simulate_flight(FlightPlan("x", 1, 40.0, ("hover",)), CFG, 100 + seed)
        tau = f.gnss.t - f.t0 - CFG.gnss.latency_s
        ant, _ = _antenna_ned(f, tau, CFG.gnss.lever_arm_m)
        err = _gnss_ned(f) - ant
        ratios.append(np.mean(err[:, 0] ** 2 + err[:, 1] ** 2) / np.mean(2 * f.gnss.var_ned[:, 0]))
    assert np.mean(ratios) > 1.5


def test_oracle_has_no_systematic_part():
    f = simulate_flight(FlightPlan("x", 3, 200.0, ("circle", "waypoints")), CFG, 21,
                        oracle=True)
    tau = f.gnss.t - f.t0  # no latency in the oracle
    ant, st = _antenna_ned(f, tau, CFG.gnss.lever_arm_m)
    err = _gnss_ned(f) - ant
    wn = np.array(CFG.gnss.white_sigma_m)
    n = err.shape[0]
    assert np.all(np.abs(err.mean(axis=0)) < 4 * wn / np.sqrt(n))
    np.testing.assert_allclose(err.std(axis=0), wn, rtol=0.1)
    rho = np.sum(err[1:] * err[:-1], axis=0) / np.sum(err**2, axis=0)
    assert np.all(np.abs(rho) < 0.1)  # white: no Gauss-Markov
    v = st.v_n[:, :2].ravel()
    assert abs(np.dot(v, err[:, :2].ravel()) / np.dot(v, v)) < 0.01  # no latency
    assert f.meta["gnss_offset_ned_m"] == [0.0, 0.0, 0.0]


def test_rtk_and_truth_lanes(flight):
    r = flight.rtk
    assert np.median(np.diff(r.t)) == pytest.approx(0.125)
    assert np.mean(r.status == 1) > 0.8
    assert set(np.unique(r.status)) <= {0, 1}
    # RTK epochs sit on whole 1/8 s of the GNSS clock.
    t_gnss = r.t + flight.meta["t_pximu_imugt"]
    np.testing.assert_allclose((t_gnss * 8.0) % 1.0, 0.0, atol=1e-6)
    ant, _ = _antenna_ned(flight, r.t - flight.t0, CFG.rtk.lever_arm_m)
    err = earth.geodetic_to_ned(r.lat, r.lon, r.alt, flight.ref) - ant
    fixed = r.status == 1
    assert np.sqrt(np.mean(err[fixed, :2] ** 2)) == pytest.approx(0.014, rel=0.15)
    np.testing.assert_allclose(r.var_ned[fixed], np.tile([1.96e-4, 1.96e-4, 1e-4],
                                                         (fixed.sum(), 1)))
    # Float epochs (frequent with short fixed dwells): ~12 cm noise, reported as such.
    cfg = dataclasses.replace(CFG, rtk=dataclasses.replace(CFG.rtk, mean_fixed_s=8.0))
    f2 = simulate_flight(FlightPlan("x", 1, 90.0, ("circle",)), cfg, 2)
    r2 = f2.rtk
    flt = r2.status == 0
    assert 0.1 < flt.mean() < 0.7
    ant2, _ = _antenna_ned(f2, r2.t - f2.t0, CFG.rtk.lever_arm_m)
    err2 = earth.geodetic_to_ned(r2.lat, r2.lon, r2.alt, f2.ref) - ant2
    assert np.sqrt(np.mean(err2[flt, :2] ** 2)) == pytest.approx(0.12, rel=0.15)
    np.testing.assert_allclose(r2.var_ned[flt, 0], 0.12**2)
    tr = flight.truth
    assert np.median(np.diff(tr.t)) == pytest.approx(0.01)
    # Truth is the exact IMU pose, local-level attitude, with velocity.
    st = flight.meta["trajectory"].evaluate(tr.t[::50] - flight.t0)
    np.testing.assert_allclose(tr.v_ned[::50], st.v_n, atol=1e-9)
    rot = so3_log(quat_to_dcm(tr.q_nb[::50]) @ np.swapaxes(st.dcm_nb, -1, -2))
    assert np.abs(rot).max() < 1e-9


# ----------------------------------------------------------------------------- consistent


def test_consistent_flight_follows_the_filter_noise_model():
    fc = dataclasses.replace(FilterConfig(), lever_arm_m=(0.1, 0.0, -0.2))
    f = consistent_flight(120.0, fc, 4, motion="mixed", gnss_rate_hz=10.0)
    dt = np.diff(f.imu.t)
    np.testing.assert_allclose(dt, 0.005, atol=1e-12)
    tau = f.imu.t - f.t0
    st = f.meta["trajectory"].evaluate(tau)
    gyro, accel = st.imu()
    b = f.meta["truth_imu_bias"]
    na = (f.imu.accel - accel - b["accel"]) * np.sqrt(0.005) / fc.imu.accel_vrw_si
    ng = (f.imu.gyro - gyro - b["gyro"]) * np.sqrt(0.005) / fc.imu.gyro_arw_si
    np.testing.assert_allclose(np.sqrt(np.mean(na**2, axis=0)), 1.0, atol=0.03)
    np.testing.assert_allclose(np.sqrt(np.mean(ng**2, axis=0)), 1.0, atol=0.03)
    # GNSS: truth antenna plus white noise whose variance is the reported one.
    assert np.median(np.diff(f.gnss.t)) == pytest.approx(0.1)
    ant, _ = _antenna_ned(f, f.gnss.t - f.t0, fc.lever_arm_m)
    z = (_gnss_ned(f) - ant) / np.sqrt(f.gnss.var_ned)
    np.testing.assert_allclose(np.sqrt(np.mean(z**2, axis=0)), 1.0, atol=0.06)
    assert np.all(np.abs(z.mean(axis=0)) < 0.1)
    np.testing.assert_allclose(f.gnss.var_ned[0], [1.5**2, 1.5**2, 3.0**2])
    assert np.all(np.linalg.norm(f.truth.v_ned[tau <= 5.0], axis=1) == 0.0)
    assert f.meta["gnss_latency_s"] == 0.0


def test_consistent_flight_biases_match_the_model_over_many_seeds():
    fc = FilterConfig()
    ba = np.array([consistent_flight(40.0, fc, s, motion="hover").meta["truth_imu_bias"]
                   ["accel"][0] for s in range(60)])
    expect = np.hypot(fc.imu.accel_bias_constant_si, fc.imu.accel_bias_gm_sigma_si)
    assert ba.std() == pytest.approx(expect, rel=0.15)


# ----------------------------------------------------------------------------- campaign


def test_default_campaign_plan_matches_the_seed_paper():
    plans = campaign_plans()
    assert [p.name for p in plans] == [f"mars_{i}" for i in range(1, 18)]
    train = [p for p in plans if p.split in ("train", "val")]
    test = [p for p in plans if p.split == "test"]
    assert sum(p.duration_s for p in train) / 60 == pytest.approx(23.7, abs=0.5)
    # Three test flights from the trained zones and three from the unseen zone.
    assert sorted(p.zone == 3 for p in test) == [False] * 3 + [True] * 3
    assert {p.zone for p in train} == {1, 2}
    assert sorted(p.zone for p in plans if p.split == "val") == [1, 2]
    starts = [p.t_start for p in plans]
    assert np.all(np.diff(starts) > 0) and 1.633e9 < starts[0] < 1.634e9
    quick = campaign_plans(quick=True)
    assert [p.split for p in quick].count("train") == 4
    assert [p.split for p in quick].count("val") == 1
    assert [p.split for p in quick].count("test") == 2
    assert all(40.0 <= p.duration_s <= 70.0 for p in quick)


def test_unknown_flight_names_are_refused():
    with pytest.raises(ValueError, match="mars_99"):
        campaign_plans(flights="mars_1,mars_99")


def _digest(root: Path, names) -> str:
    h = hashlib.sha256()
    for name in names:
        for p in sorted((root / name).rglob("*")):
            if p.is_file():
                h.update(str(p.relative_to(root)).encode())
                h.update(p.read_bytes())
    return h.hexdigest()


def test_campaign_is_deterministic_and_loads(tmp_path):
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    calls = []
    man = simulate_campaign(a, seed=3, flights="mars_2,mars_13", quick=True,
                            progress=lambda *x: calls.append(x))
    simulate_campaign(b, seed=3, flights=["mars_13", "mars_2"], quick=True)
    simulate_campaign(c, seed=3, flights="mars_13", quick=True)
    assert _digest(a, ["mars_2", "mars_13"]) == _digest(b, ["mars_2", "mars_13"])
    assert (a / "campaign.json").read_bytes() == (b / "campaign.json").read_bytes()
    # A flight's data do not depend on which other flights are generated.
    assert _digest(a, ["mars_13"]) == _digest(c, ["mars_13"])
    assert calls[-1] == (2, 2, "")
    d = tmp_path / "d"
    simulate_campaign(d, seed=4, flights="mars_13", quick=True)
    assert _digest(d, ["mars_13"]) != _digest(c, ["mars_13"])

    doc = json.loads((a / "campaign.json").read_text())
    assert doc == man
    assert {"flights", "seed", "config", "oracle", "truth_gnss_offsets"} <= set(doc)
    assert doc["config"]["gnss"]["latency_s"] == CFG.gnss.latency_s
    entries = load_campaign(a)
    assert [(e.name, e.zone, e.split) for e in entries] == [("mars_2", 1, "train"),
                                                           ("mars_13", 3, "test")]
    f = load_insane(a / "mars_13")
    assert f.meta["split"] == "test"
    assert f.zone == 3 and f.duration_s == pytest.approx(65.0, abs=1e-6)
    assert 1.633e9 < f.t0 < 1.634e9
    assert f.meta["t_pximu_imugt"] != 0.0
    assert f.rtk is not None and f.truth is not None
    # Files: truth attitude is relative to the reference frame (INSANE's definition),
    # which differs from the local level at ~1 km by ~1.6e-4 rad.
    mem = simulate_flight(campaign_plans(flights="mars_13", quick=True, seed=3)[0], CFG,
                          np.random.default_rng(np.random.SeedSequence(3, spawn_key=(1, 12))),
                          gnss_offset_ned_m=np.array(doc["truth_gnss_offsets"]
                                                     ["total_ned_m"]["3"]))
    np.testing.assert_allclose(f.imu.accel, mem.imu.accel, atol=1e-12)
    np.testing.assert_allclose(f.gnss.lat, mem.gnss.lat, atol=1e-14)
    np.testing.assert_allclose(f.truth.p_ned, mem.truth.p_ned, atol=1e-6)
    rot = so3_log(quat_to_dcm(f.truth.q_nb) @ np.swapaxes(quat_to_dcm(mem.truth.q_nb), -1, -2))
    lat, lon, _ = earth.ned_to_geodetic(f.truth.p_ned, f.ref)
    # The NED frames at two points differ by (dlon cos lat, -dlat, -dlon sin lat).
    angle = np.hypot(lat - f.ref[0], lon - f.ref[1])
    np.testing.assert_allclose(np.linalg.norm(rot, axis=1), angle, rtol=1e-3)
    assert 1e-4 < angle.min()


def test_campaign_refuses_to_overwrite(tmp_path):
    simulate_campaign(tmp_path, flights="mars_1", quick=True)
    with pytest.raises(FileExistsError):
        simulate_campaign(tmp_path, flights="mars_1", quick=True)
    simulate_campaign(tmp_path, flights="mars_1", quick=True, overwrite=True)


def test_oracle_campaign_and_explicit_offsets_in_config(tmp_path):
    cfg = Config.from_dict({"simulator": {"gnss": {"campaign_offset_m": [1.0, -2.0, 0.5],
                                                   "zone_offsets_m": [0.0] * 9}}})
    man = simulate_campaign(tmp_path / "o", cfg, flights="mars_13", quick=True, oracle=True)
    assert man["oracle"] is True and man["truth_gnss_offsets"]["applied"] is False
    man = simulate_campaign(tmp_path / "n", cfg, flights="mars_13", quick=True)
    assert man["truth_gnss_offsets"]["total_ned_m"]["3"] == [1.0, -2.0, 0.5]
    f = load_insane(tmp_path / "n" / "mars_13")
    g = earth.geodetic_to_ned(f.gnss.lat, f.gnss.lon, f.gnss.alt, f.ref)
    t = f.gnss.t - CFG.gnss.latency_s
    p = np.column_stack([np.interp(t, f.truth.t, f.truth.p_ned[:, i]) for i in range(3)])
    p[:, 2] -= 0.21  # the antenna above the IMU (tilt neglected)
    ok = (t > f.truth.t[0]) & (t < f.truth.t[-1])
    np.testing.assert_allclose((g - p)[ok].mean(axis=0), [1.0, -2.0, 0.5], atol=0.6)


def test_cli_simulate(tmp_path):
    from click.testing import CliRunner

    from blends.cli import cli

    runner = CliRunner()
    res = runner.invoke(cli, ["simulate", str(tmp_path / "c"), "--quick", "--flights",
                              "mars_13", "--seed", "5"])
    assert res.exit_code == 0, res.output
    assert "mars_13" in res.output and "test" in res.output
    assert json.loads((tmp_path / "c" / "campaign.json").read_text())["seed"] == 5
    res = runner.invoke(cli, ["simulate", str(tmp_path / "c"), "--quick", "--flights",
                              "mars_13"])
    assert res.exit_code == 2 and "--overwrite" in res.output
    res = runner.invoke(cli, ["simulate", str(tmp_path / "d"), "--flights", "mars_1,nope"])
    assert res.exit_code == 2 and "nope" in res.output
    bad = tmp_path / "bad.yaml"
    bad.write_text("simulator:\n  gnss:\n    latncy_s: 1\n")
    res = runner.invoke(cli, ["simulate", str(tmp_path / "e"), "--config", str(bad)])
    assert res.exit_code == 2 and "latncy_s" in res.output
