"""Analytic smooth motion for navigation tests: exact IMU readings of a known trajectory."""

import numpy as np

from blends.navigation import earth, rotation
from blends.navigation.mechanization import imu_from_trajectory
from blends.navigation.state import make_state

LAT0 = np.radians(30.6)
LON0 = np.radians(34.87)


def deriv(fun, t, step=1e-3):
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


def synthesize(t):
    lat, lon, h, roll, pitch, yaw = _trajectory(t)
    v_n = _velocity(t)
    a_n = deriv(_velocity, t)
    dcm = rotation.euler_to_dcm(roll, pitch, yaw)
    eps = 1e-4
    d_plus = rotation.euler_to_dcm(*_trajectory(t + eps)[3:])
    d_minus = rotation.euler_to_dcm(*_trajectory(t - eps)[3:])
    w_nb_b = rotation.so3_log(np.swapaxes(d_minus, -1, -2) @ d_plus) / (2 * eps)
    gyro, accel = imu_from_trajectory(lat, lon, h, v_n, a_n, dcm, w_nb_b)
    x0 = make_state(lat[0], lon[0], h[0], v_n[0], rotation.dcm_to_quat(dcm[0]))
    return x0, gyro, accel, (lat, lon, h, v_n, dcm)


def truth_states(flight, t, with_biases=True):
    """Nominal 16-vectors of a simulated flight's truth at times t (biases from meta)."""
    tr = flight.truth
    p = np.column_stack([np.interp(t, tr.t, tr.p_ned[:, j]) for j in range(3)])
    x = np.zeros((t.size, 16))
    x[:, 0], x[:, 1], x[:, 2] = earth.ned_to_geodetic(p, flight.ref)
    x[:, 3:6] = np.column_stack([np.interp(t, tr.t, tr.v_ned[:, j]) for j in range(3)])
    x[:, 6:10] = tr.q_nb[np.clip(np.searchsorted(tr.t, t), 0, tr.t.size - 1)]
    if with_biases:
        bias = flight.meta["truth_imu_bias"]
        idx = np.clip(np.searchsorted(bias["t"], t), 0, bias["t"].size - 1)
        x[:, 10:13] = bias["accel"][idx]
        x[:, 13:16] = bias["gyro"][idx]
    return x


def fix_jacobian_fd(model, x, meas, n, step=1e-3):
    """Central-difference Jacobian (3, n) of a fix model's residual over the n error
    states; z = measured - predicted, so it is minus the prediction's derivative."""
    from blends.navigation.state import boxplus

    numeric = np.zeros((3, n))
    for j in range(n):
        dx = np.zeros(n)
        dx[j] = step
        zp, _ = model.residual(boxplus(x, dx), meas)
        zm, _ = model.residual(boxplus(x, -dx), meas)
        numeric[:, j] = -(zp - zm) / (2 * step)
    return numeric
