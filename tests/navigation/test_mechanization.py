"""Strapdown mechanization: static drift, synthesized-trajectory round trip, reversibility."""

import numpy as np
import pytest

from blends.navigation import earth, rotation
from blends.navigation.mechanization import (
    imu_from_trajectory,
    integrate,
    quat_from_rotvec1,
    quat_mul,
    quat_to_dcm1,
    strapdown_step,
)
from blends.navigation.state import make_state

LAT0 = np.radians(30.6)
LON0 = np.radians(34.87)


def _deriv(fun, t, step=1e-3):
    """Fourth-order central difference of an array-valued function of time."""
    return (-fun(t + 2 * step) + 8 * fun(t + step) - 8 * fun(t - step) + fun(t - 2 * step)) / (
        12 * step
    )


def _horizontal(t):
    """North and east excursions [m] and their first time derivatives, analytic."""
    north = 80.0 * np.sin(0.02 * t) + 2.0 * t
    east = 60.0 * np.sin(0.035 * t + 0.3) - 1.0 * t
    d_north = 1.6 * np.cos(0.02 * t) + 2.0
    d_east = 2.1 * np.cos(0.035 * t + 0.3) - 1.0
    return north, east, d_north, d_east


def _trajectory(t):
    """A smooth 3-D flight: lat, lon, h and z-y-x Euler angles, all analytic in t."""
    r_m, r_n = earth.radii(LAT0)
    north, east, _, _ = _horizontal(t)
    lat = LAT0 + north / r_m
    lon = LON0 + east / (r_n * np.cos(LAT0))
    h = 500.0 + 20.0 * np.sin(0.05 * t)
    roll = 0.2 * np.sin(0.3 * t)
    pitch = 0.15 * np.sin(0.21 * t + 1.0)
    yaw = 0.4 * np.sin(0.05 * t) + 0.01 * t
    return lat, lon, h, roll, pitch, yaw


def _velocity(t):
    # Analytic rates: differencing lat itself would lose 7 digits to cancellation.
    lat, _, h, *_ = _trajectory(t)
    r_m0, r_n0 = earth.radii(LAT0)
    _, _, d_north, d_east = _horizontal(t)
    r_m, r_n = earth.radii(lat)
    dh = 1.0 * np.cos(0.05 * t)
    return np.stack([(r_m + h) * d_north / r_m0,
                     (r_n + h) * np.cos(lat) * d_east / (r_n0 * np.cos(LAT0)), -dh], -1)


def _synthesize(t):
    lat, lon, h, roll, pitch, yaw = _trajectory(t)
    v_n = _velocity(t)
    a_n = _deriv(_velocity, t)
    dcm = rotation.euler_to_dcm(roll, pitch, yaw)
    eps = 1e-4
    d_plus = rotation.euler_to_dcm(*_trajectory(t + eps)[3:])
    d_minus = rotation.euler_to_dcm(*_trajectory(t - eps)[3:])
    w_nb_b = rotation.so3_log(np.swapaxes(d_minus, -1, -2) @ d_plus) / (2 * eps)
    gyro, accel = imu_from_trajectory(lat, lon, h, v_n, a_n, dcm, w_nb_b)
    x0 = make_state(lat[0], lon[0], h[0], v_n[0], rotation.dcm_to_quat(dcm[0]))
    return x0, gyro, accel, (lat, lon, h, v_n, dcm)


def test_scalar_helpers_match_vectorized_rotation():
    rng = np.random.default_rng(1)
    rv = rng.normal(size=3)
    q = quat_from_rotvec1(rv)
    np.testing.assert_allclose(q, rotation.quat_from_rotvec(rv), atol=1e-15)
    np.testing.assert_allclose(quat_to_dcm1(q), rotation.so3_exp(rv), atol=1e-14)
    p = rotation.quat_from_rotvec(rng.normal(size=3))
    np.testing.assert_allclose(quat_mul(p, q), rotation.quat_multiply(p, q), atol=1e-15)


def test_static_one_hour_drift_is_tiny():
    lat, h = LAT0, 50.0
    dcm_nb = rotation.euler_to_dcm(0.02, -0.03, 1.1)
    gyro, accel = imu_from_trajectory(lat, LON0, h, np.zeros(3), np.zeros(3), dcm_nb, np.zeros(3))
    n = 3600 * 200 + 1
    t = np.arange(n) / 200.0
    x0 = make_state(lat, LON0, h, np.zeros(3), rotation.dcm_to_quat(dcm_nb))
    xs = integrate(x0, t, np.tile(gyro, (n, 1)), np.tile(accel, (n, 1)))
    ned = earth.geodetic_to_ned(xs[-1, 0], xs[-1, 1], xs[-1, 2], (lat, LON0, h))
    assert np.hypot(ned[0], ned[1]) < 1e-3
    assert abs(ned[2]) < 1e-2


def test_synthesized_trajectory_integrates_back():
    rng = np.random.default_rng(7)
    t = np.cumsum(np.r_[0.0, 0.005 + rng.uniform(-4e-4, 4e-4, 600 * 200)])
    x0, gyro, accel, (lat, lon, h, v_n, dcm) = _synthesize(t)
    xs = integrate(x0, t, gyro, accel)
    err = earth.geodetic_to_ned(xs[:, 0], xs[:, 1], xs[:, 2], (lat[-1], lon[-1], h[-1]))[-1]
    err -= earth.geodetic_to_ned(lat[-1], lon[-1], h[-1], (lat[-1], lon[-1], h[-1]))
    assert np.linalg.norm(err) < 0.1
    att = rotation.so3_log(rotation.quat_to_dcm(xs[-1, 6:10]) @ dcm[-1].T)
    assert np.linalg.norm(att) < 1e-5
    assert np.linalg.norm(xs[-1, 3:6] - v_n[-1]) < 1e-3


def test_forward_then_backward_returns_to_start():
    t = np.linspace(0.0, 60.0, 60 * 200 + 1)
    x0, gyro, accel, _ = _synthesize(t)
    x0[10:13] = [0.02, -0.01, 0.03]
    x0[13:16] = [1e-3, -2e-3, 5e-4]
    fwd = integrate(x0, t, gyro, accel)
    back = integrate(fwd[-1], t[::-1].copy(), gyro[::-1].copy(), accel[::-1].copy())
    ned = earth.geodetic_to_ned(back[-1, 0], back[-1, 1], back[-1, 2], tuple(x0[:3]))
    assert np.linalg.norm(ned) < 1e-3
    np.testing.assert_allclose(back[-1, 3:6], x0[3:6], atol=1e-4)
    np.testing.assert_allclose(np.abs(back[-1, 6:10] @ x0[6:10]), 1.0, atol=1e-12)


@pytest.mark.parametrize("dt", [0.005, -0.005])
def test_step_keeps_unit_quaternion_and_biases(dt):
    x = make_state(LAT0, LON0, 10.0, [1.0, 2.0, -0.5], [0.9, 0.1, -0.2, 0.3], [0.1] * 3, [0.01] * 3)
    y = strapdown_step(x, np.array([0.1, 0.2, 0.3]), np.array([0.12, 0.2, 0.28]),
                       np.array([0.0, 0.0, -9.8]), np.array([0.1, 0.0, -9.7]), dt)
    assert abs(np.linalg.norm(y[6:10]) - 1.0) < 1e-14
    np.testing.assert_array_equal(y[10:], x[10:])
