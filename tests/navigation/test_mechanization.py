"""Strapdown mechanization: static drift, synthesized-trajectory round trip, reversibility."""

import numpy as np
import pytest
from motion import LAT0, LON0, synthesize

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
    x0, gyro, accel, (lat, lon, h, v_n, dcm) = synthesize(t)
    xs = integrate(x0, t, gyro, accel)
    err = earth.geodetic_to_ned(xs[:, 0], xs[:, 1], xs[:, 2], (lat[-1], lon[-1], h[-1]))[-1]
    err -= earth.geodetic_to_ned(lat[-1], lon[-1], h[-1], (lat[-1], lon[-1], h[-1]))
    assert np.linalg.norm(err) < 0.1
    att = rotation.so3_log(rotation.quat_to_dcm(xs[-1, 6:10]) @ dcm[-1].T)
    assert np.linalg.norm(att) < 1e-5
    assert np.linalg.norm(xs[-1, 3:6] - v_n[-1]) < 1e-3


def test_forward_then_backward_returns_to_start():
    t = np.linspace(0.0, 60.0, 60 * 200 + 1)
    x0, gyro, accel, _ = synthesize(t)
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
