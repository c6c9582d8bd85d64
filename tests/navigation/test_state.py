"""boxplus/boxminus round trips and the rotation helpers against scipy."""

import numpy as np
from scipy.spatial.transform import Rotation

from blends.navigation import rotation
from blends.navigation.engine import boxplus1
from blends.navigation.state import NE, boxminus, boxplus, make_state


def _random_state(rng):
    q = rng.normal(size=4)
    return make_state(rng.uniform(-1.2, 1.2), rng.uniform(-3, 3), rng.uniform(-100, 3000),
                      rng.normal(size=3) * 5, q, rng.normal(size=3) * 0.1,
                      rng.normal(size=3) * 1e-3)


def test_round_trips():
    rng = np.random.default_rng(3)
    for _ in range(50):
        x = _random_state(rng)
        dx = np.r_[rng.normal(size=3) * 10, rng.normal(size=3), rng.normal(size=3) * 0.5,
                   rng.normal(size=6) * 1e-2]
        np.testing.assert_allclose(boxminus(boxplus(x, dx), x), dx, atol=1e-9)
        y = _random_state(rng)
        y[:3] = x[:3] + rng.normal(size=3) * [1e-5, 1e-5, 10]
        np.testing.assert_allclose(boxminus(boxplus(x, boxminus(y, x)), y), np.zeros(NE),
                                   atol=1e-8)
        np.testing.assert_allclose(boxplus1(x, dx), boxplus(x, dx), atol=1e-14)


def test_boxplus_attitude_is_left_multiplication():
    rng = np.random.default_rng(4)
    x = _random_state(rng)
    psi = np.array([0.1, -0.2, 0.3])
    dx = np.zeros(NE)
    dx[6:9] = psi
    r = rotation.quat_to_dcm(boxplus(x, dx)[6:10])
    np.testing.assert_allclose(r, rotation.so3_exp(psi) @ rotation.quat_to_dcm(x[6:10]),
                               atol=1e-14)


def test_position_error_is_ned_metres():
    x = make_state(0.5, 0.2, 100.0, np.zeros(3), [1, 0, 0, 0])
    dx = np.zeros(NE)
    dx[:3] = [3.0, -4.0, 2.0]
    y = boxplus(x, dx)
    assert y[2] == 98.0  # down is minus height
    assert y[0] > x[0] and y[1] < x[1]


def test_rotation_helpers_against_scipy():
    rng = np.random.default_rng(5)
    rv = rng.normal(size=(20, 3))
    rv[0] = [np.pi - 1e-9, 0, 0]
    rv[1] = [1e-12, 0, 0]
    ref = Rotation.from_rotvec(rv)
    np.testing.assert_allclose(rotation.so3_exp(rv), ref.as_matrix(), atol=1e-12)
    q = rotation.quat_from_rotvec(rv)
    np.testing.assert_allclose(np.abs(np.sum(q * ref.as_quat(scalar_first=True), axis=1)), 1.0,
                               atol=1e-12)
    np.testing.assert_allclose(rotation.so3_exp(rotation.so3_log(ref.as_matrix())),
                               ref.as_matrix(), atol=1e-9)
    roll, pitch, yaw = rng.uniform(-1, 1, (3, 10))
    dcm = rotation.euler_to_dcm(roll, pitch, yaw)
    np.testing.assert_allclose(dcm, Rotation.from_euler("ZYX", np.c_[yaw, pitch, roll]).as_matrix(),
                               atol=1e-14)
    back = rotation.dcm_to_euler(dcm)
    np.testing.assert_allclose(np.array(back), np.array([roll, pitch, yaw]), atol=1e-12)
