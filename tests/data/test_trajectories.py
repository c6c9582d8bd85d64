"""Trajectory primitives: exact IMU synthesis, rests, quadrotor attitude, envelopes."""

import dataclasses

import numpy as np
import pytest

from blends.config import SimTrajectoryConfig
from blends.data.trajectories import (
    SpeedProfile,
    build_trajectory,
    circle_path,
    figure8_path,
    lawnmower_path,
)
from blends.navigation import earth
from blends.navigation.mechanization import integrate
from blends.navigation.rotation import dcm_to_quat, quat_to_dcm, so3_log
from blends.navigation.state import make_state

ORIGIN = (np.radians(30.5957), np.radians(34.8583), 542.6)
CFG = SimTrajectoryConfig()


def _traj(patterns, duration=120.0, seed=0, **kw):
    return build_trajectory(duration, patterns, CFG, ORIGIN, np.random.default_rng(seed), **kw)


@pytest.mark.parametrize("patterns", [("figure8",), ("circle", "waypoints"),
                                      ("lawnmower", "hover", "circle")])
def test_error_free_imu_integrates_back_to_the_truth(patterns):
    traj = _traj(patterns)
    rng = np.random.default_rng(1)
    t = np.cumsum(np.r_[0.0, 1 / 195.0 + rng.uniform(-3e-4, 3e-4, 120 * 195 - 1)])
    t = t[t < traj.duration]
    st = traj.evaluate(t)
    gyro, accel = st.imu()
    x0 = make_state(st.lat[0], st.lon[0], st.h[0], st.v_n[0], dcm_to_quat(st.dcm_nb[0]))
    xs = integrate(x0, t, gyro, accel)
    ref = (st.lat[0], st.lon[0], st.h[0])
    err = (earth.geodetic_to_ned(xs[:, 0], xs[:, 1], xs[:, 2], ref)
           - earth.geodetic_to_ned(st.lat, st.lon, st.h, ref))
    assert np.max(np.linalg.norm(err, axis=1)) < 0.1
    att = so3_log(quat_to_dcm(xs[:, 6:10]) @ np.swapaxes(st.dcm_nb, -1, -2))
    assert np.max(np.linalg.norm(att, axis=1)) < 1e-4
    assert np.max(np.linalg.norm(xs[:, 3:6] - st.v_n, axis=1)) < 1e-2


def test_body_rate_is_the_derivative_of_the_attitude():
    traj = _traj(("figure8",), seed=4)
    t = np.linspace(10.0, 100.0, 2001)
    st = traj.evaluate(t)
    # Integrate the rate over 1 ms between neighbours of a finer grid: attitude matches.
    h = 1e-3
    a, b = traj.evaluate(t - h / 2), traj.evaluate(t + h / 2)
    rot = so3_log(np.swapaxes(a.dcm_nb, -1, -2) @ b.dcm_nb)
    np.testing.assert_allclose(rot / h, st.w_nb_b, atol=2e-6)


def test_flight_starts_and_ends_at_rest_and_has_exact_duration():
    traj = _traj(("circle", "figure8"), duration=100.0, seed=2)
    t = np.linspace(0.0, 100.0, 20001)
    st = traj.evaluate(t)
    rest = t <= CFG.static_s
    assert np.all(np.linalg.norm(st.v_n[rest], axis=1) < 1e-9)
    assert np.all(np.linalg.norm(st.w_nb_b[rest], axis=1) < 1e-9)
    assert np.ptp(st.h[rest]) < 1e-9
    assert traj.t_liftoff >= CFG.static_s
    end = t >= traj.t_touchdown + 2.0
    assert np.all(np.linalg.norm(st.v_n[end], axis=1) < 1e-9)
    assert abs(st.h[-1] - st.h[0]) < 1e-6  # landed at the take-off height
    assert abs(sum(s[2] for s in traj.segments) - 100.0) < 1e-9


@pytest.mark.parametrize("seed", range(4))
def test_speed_altitude_and_tilt_envelopes(seed):
    pats = [("circle",), ("figure8", "waypoints"), ("lawnmower",), ("waypoints", "circle")][seed]
    traj = _traj(pats, duration=150.0, seed=seed)
    t = np.linspace(0.0, 150.0, 15001)
    st = traj.evaluate(t)
    speed = np.linalg.norm(st.v_n[:, :2], axis=1)
    agl = st.h - st.h[0]
    assert speed.max() <= CFG.speed_max_m_s + 0.05
    assert speed.max() >= 0.5
    assert agl.max() <= CFG.altitude_max_m + 1e-6
    flying = (t > traj.t_liftoff + 15.0) & (t < traj.t_touchdown - 15.0)
    assert agl[flying].min() >= CFG.altitude_min_m - 0.2
    tilt = np.degrees(np.arccos(np.clip(st.dcm_nb[:, 2, 2], -1, 1)))
    assert tilt.max() < 25.0
    assert np.abs(st.w_nb_b).max() < 2.0


def test_thrust_axis_along_specific_force_in_flight():
    traj = _traj(("figure8", "lawnmower"), seed=5)
    t = np.linspace(0.0, 120.0, 6001)
    st = traj.evaluate(t)
    fly = (t > traj.t_liftoff + 1.5) & (t < traj.t_touchdown)
    z_n = st.dcm_nb[:, :, 2]
    f = -st.f_n
    ang = np.arctan2(np.linalg.norm(np.cross(z_n, f), axis=1), np.einsum("ij,ij->i", z_n, f))
    assert ang[fly].max() < 1e-9


def test_heading_is_not_the_course():
    # With the "rotate" and "fixed" modes present, heading and course differ a lot.
    diffs = []
    for seed in range(6):
        traj = _traj(("circle", "figure8"), seed=seed)
        t = np.linspace(30.0, 90.0, 601)
        st = traj.evaluate(t)
        moving = np.linalg.norm(st.v_n[:, :2], axis=1) > 1.0
        course = np.arctan2(st.v_n[:, 1], st.v_n[:, 0])
        yaw = np.arctan2(st.dcm_nb[:, 1, 0], st.dcm_nb[:, 0, 0])
        d = np.abs((yaw - course + np.pi) % (2 * np.pi) - np.pi)[moving]
        diffs.append(np.median(d) if d.size else 0.0)
    assert max(diffs) > np.radians(30.0)
    assert min(diffs) < np.radians(25.0)


def test_primitives_have_requested_lengths_and_shapes():
    c = circle_path(200.0, 15.0, 1, 0.3)
    assert abs(c.length - 200.0) < 0.1
    r = np.linalg.norm(c.ne - c.centre, axis=1)
    np.testing.assert_allclose(r, 15.0, atol=1e-9)
    f = figure8_path(300.0, 20.0, -1, 1.0)
    assert abs(f.length - 300.0) < 0.1
    assert abs(f.heading[0] - 1.0) < 0.02
    m = lawnmower_path(400.0, 50.0, 10.0, 1, 0.0)
    assert abs(m.length - 400.0) < 0.1
    assert np.ptp(m.ne[:, 0]) == pytest.approx(50.0 + 10.0, abs=0.5)


def test_speed_profile_is_exact():
    p = SpeedProfile.make(100.0, 4.0, 1.5)
    assert p.distance(np.array([p.duration]))[0] == pytest.approx(100.0)
    tau = np.linspace(0, p.duration, 10001)
    v = np.gradient(p.distance(tau), tau)
    assert v.max() == pytest.approx(4.0, rel=1e-3)
    assert np.gradient(v, tau).max() <= 1.5 * 1.01
    short = SpeedProfile.make(2.0, 6.0, 1.5)
    assert short.distance(np.array([short.duration]))[0] == pytest.approx(2.0)


def test_same_seed_same_trajectory():
    a, b = _traj(("waypoints",), seed=9), _traj(("waypoints",), seed=9)
    np.testing.assert_array_equal(a.ctrl_ned, b.ctrl_ned)
    np.testing.assert_array_equal(a.ctrl_yaw, b.ctrl_yaw)


def test_too_short_duration_is_refused():
    with pytest.raises(ValueError, match="too short"):
        _traj(("circle",), duration=15.0)


def test_fast_flight_gets_turns_wide_enough():
    """At 14-15 m/s with 6 m/s^2 of lateral acceleration a turn needs more than the usual
    25 m: the pattern grows instead of failing, and keeps the lateral limit."""
    cfg = dataclasses.replace(CFG, speed_min_m_s=14.0, speed_max_m_s=15.0,
                              lateral_accel_max_m_s2=6.0)
    for pattern in ("figure8", "circle"):
        traj = build_trajectory(60.0, (pattern,), cfg, ORIGIN, np.random.default_rng(1))
        st = traj.evaluate(np.arange(0.0, traj.duration, 0.05))
        horizontal = np.linalg.norm(st.a_n[:, :2], axis=1)
        assert np.isfinite(horizontal).all() and horizontal.max() < 1.5 * 6.0
