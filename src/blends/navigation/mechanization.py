"""Strapdown mechanization in NED as stateless functions on plain arrays.

One step integrates the IMU between two sample nodes with signed ``dt``: a negative ``dt``
integrates the same samples backward in time (reverse-time mechanization) by the same
formulas, so forward and backward passes can never drift apart in their conventions.

Within a step the corrected angular rate and specific force are taken as linear in time
between the two nodes (the samples are instantaneous readings). The attitude increment
carries the two-sample coning term and the velocity increment the rotation/sculling term
of that linear model; gravity is evaluated at the mid-point height and position is
integrated with the trapezoidal velocity.

All functions here are numba-compiled (``cache=True``); with ``NUMBA_DISABLE_JIT=1`` the
same source runs as plain numpy, which is the twin the tests compare against.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from blends.navigation import earth

_A = earth.A
_E2 = earth.E2
_F = earth.F
_OMEGA = earth.OMEGA_IE
_GAMMA_E = earth.GAMMA_E
_K_SOM = (earth.B * earth.GAMMA_P - earth.A * earth.GAMMA_E) / (earth.A * earth.GAMMA_E)
_M = earth.OMEGA_IE**2 * earth.A**2 * earth.B / earth.GM


# --- scalar helpers (single vectors), twins of blends.navigation.rotation / earth ---------

@njit(cache=True)
def cross3(a, b):
    out = np.empty(3)
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]
    return out


@njit(cache=True)
def skew3(v):
    m = np.zeros((3, 3))
    m[0, 1] = -v[2]
    m[0, 2] = v[1]
    m[1, 0] = v[2]
    m[1, 2] = -v[0]
    m[2, 0] = -v[1]
    m[2, 1] = v[0]
    return m


@njit(cache=True)
def quat_mul(p, q):
    out = np.empty(4)
    out[0] = p[0] * q[0] - p[1] * q[1] - p[2] * q[2] - p[3] * q[3]
    out[1] = p[0] * q[1] + p[1] * q[0] + p[2] * q[3] - p[3] * q[2]
    out[2] = p[0] * q[2] - p[1] * q[3] + p[2] * q[0] + p[3] * q[1]
    out[3] = p[0] * q[3] + p[1] * q[2] - p[2] * q[1] + p[3] * q[0]
    return out


@njit(cache=True)
def quat_from_rotvec1(rv):
    theta = np.sqrt(rv[0] ** 2 + rv[1] ** 2 + rv[2] ** 2)
    out = np.empty(4)
    if theta < 1e-8:
        s = 0.5 - theta * theta / 48.0
    else:
        s = np.sin(0.5 * theta) / theta
    out[0] = np.cos(0.5 * theta)
    out[1] = s * rv[0]
    out[2] = s * rv[1]
    out[3] = s * rv[2]
    return out


@njit(cache=True)
def quat_to_dcm1(q):
    w, x, y, z = q[0], q[1], q[2], q[3]
    m = np.empty((3, 3))
    m[0, 0] = 1 - 2 * (y * y + z * z)
    m[0, 1] = 2 * (x * y - w * z)
    m[0, 2] = 2 * (x * z + w * y)
    m[1, 0] = 2 * (x * y + w * z)
    m[1, 1] = 1 - 2 * (x * x + z * z)
    m[1, 2] = 2 * (y * z - w * x)
    m[2, 0] = 2 * (x * z - w * y)
    m[2, 1] = 2 * (y * z + w * x)
    m[2, 2] = 1 - 2 * (x * x + y * y)
    return m


@njit(cache=True)
def radii1(lat):
    s2 = np.sin(lat) ** 2
    w = np.sqrt(1.0 - _E2 * s2)
    return _A * (1.0 - _E2) / w**3, _A / w


@njit(cache=True)
def gravity1(lat, h):
    s2 = np.sin(lat) ** 2
    g0 = _GAMMA_E * (1.0 + _K_SOM * s2) / np.sqrt(1.0 - _E2 * s2)
    return g0 * (1.0 - 2.0 / _A * (1.0 + _F + _M - 2.0 * _F * s2) * h + 3.0 / _A**2 * h * h)


@njit(cache=True)
def nav_rates(lat, h, v):
    """Earth rate and transport rate in NED at (lat, h) moving with v."""
    r_m, r_n = radii1(lat)
    w_ie = np.array([_OMEGA * np.cos(lat), 0.0, -_OMEGA * np.sin(lat)])
    w_en = np.array([v[1] / (r_n + h), -v[0] / (r_m + h), -v[1] * np.tan(lat) / (r_n + h)])
    return w_ie, w_en


# --- the strapdown step -------------------------------------------------------------------

@njit(cache=True)
def strapdown_step(x, gyro_a, gyro_b, accel_a, accel_b, dt):
    """Nominal state after integrating raw IMU readings from node a to node b.

    ``x`` is the 16-vector at node a; biases in ``x`` are removed from the readings; ``dt``
    is t_b - t_a and may be negative (backward integration). Returns a new array.
    """
    ba = x[10:13]
    bg = x[13:16]
    w0 = gyro_a - bg
    w1 = gyro_b - bg
    f0 = accel_a - ba
    f1 = accel_b - ba
    lat, lon, h = x[0], x[1], x[2]
    v = x[3:6].copy()

    # Body increments of the linear-in-time rate model, with coning and sculling.
    alpha = w1 - w0
    beta = f1 - f0
    dtheta = 0.5 * (w0 + w1) * dt + cross3(w0, w1) * (dt * dt / 12.0)
    dv_b = 0.5 * (f0 + f1) * dt + (
        cross3(w0, f0) * (dt * dt / 2.0)
        + cross3(w0, beta) * (dt * dt / 3.0)
        + cross3(alpha, f0) * (dt * dt / 6.0)
        + cross3(alpha, beta) * (dt * dt / 8.0)
    )

    w_ie, w_en = nav_rates(lat, h, v)
    w_in = w_ie + w_en
    r_nb = quat_to_dcm1(x[6:10])
    # Navigation-frame rotation over the step, to first order (|w_in dt| < 1e-6 rad).
    dv_n = r_nb @ dv_b - 0.5 * cross3(w_in * dt, r_nb @ dv_b)

    # Gravity and Coriolis at the mid-point keep the step symmetric in time.
    h_mid = h - 0.5 * v[2] * dt
    g = gravity1(lat, h_mid)
    v_mid = v + 0.5 * dv_n
    v_mid[2] += 0.5 * g * dt
    w_ie, w_en = nav_rates(lat, h_mid, v_mid)
    cor = cross3(2.0 * w_ie + w_en, v_mid)
    v_new = v + dv_n
    v_new[2] += g * dt
    v_new -= cor * dt

    h_new = h - 0.5 * (v[2] + v_new[2]) * dt
    h_mid = 0.5 * (h + h_new)
    r_m, r_n = radii1(lat)
    lat_new = lat + 0.5 * (v[0] + v_new[0]) * dt / (r_m + h_mid)
    lat_mid = 0.5 * (lat + lat_new)
    r_m, r_n = radii1(lat_mid)
    lon_new = lon + 0.5 * (v[1] + v_new[1]) * dt / ((r_n + h_mid) * np.cos(lat_mid))

    q = quat_mul(quat_mul(quat_from_rotvec1(-w_in * dt), x[6:10]), quat_from_rotvec1(dtheta))
    q /= np.sqrt(q[0] ** 2 + q[1] ** 2 + q[2] ** 2 + q[3] ** 2)

    out = x.copy()
    out[0] = lat_new
    out[1] = lon_new
    out[2] = h_new
    out[3:6] = v_new
    out[6:10] = q
    return out


@njit(cache=True)
def integrate(x0, t, gyro, accel):
    """States at every sample when integrating from ``x0`` at ``t[0]`` along ``t``.

    ``t`` may decrease (backward integration from the last sample, given reversed arrays).
    """
    n = t.size
    out = np.empty((n, x0.size))
    out[0] = x0
    for i in range(1, n):
        out[i] = strapdown_step(out[i - 1], gyro[i - 1], gyro[i], accel[i - 1], accel[i],
                                t[i] - t[i - 1])
    return out


def imu_from_trajectory(lat, lon, h, v_n, a_n, dcm_nb, w_nb_b):
    """Exact IMU readings (gyro, accel in FRD) of a trajectory; the inverse of mechanization.

    lat, lon [rad], h [m]; v_n NED velocity and a_n its time derivative (components in the
    moving local-level frame); dcm_nb R_nb; w_nb_b the body rate relative to the
    navigation frame, in body axes. Returns (gyro = w_ib_b, accel = f_ib_b), error free.
    """
    v_n = np.asarray(v_n, dtype=float)
    w_ie = earth.earth_rate_n(lat)
    w_en = earth.transport_rate_n(lat, h, v_n)
    dcm_bn = np.swapaxes(np.asarray(dcm_nb, dtype=float), -1, -2)
    gyro = np.asarray(w_nb_b, dtype=float) + np.einsum("...ij,...j->...i", dcm_bn, w_ie + w_en)
    f_n = np.asarray(a_n, dtype=float) + np.cross(2.0 * w_ie + w_en, v_n) - earth.gravity_n(lat, h)
    accel = np.einsum("...ij,...j->...i", dcm_bn, f_n)
    return gyro, accel
