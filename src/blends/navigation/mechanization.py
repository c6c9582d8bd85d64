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

from blends.kernels import kernel
from blends.navigation import earth

_A = earth.A
_E2 = earth.E2
_F = earth.F
_OMEGA = earth.OMEGA_IE
_GAMMA_E = earth.GAMMA_E
_K_SOM = (earth.B * earth.GAMMA_P - earth.A * earth.GAMMA_E) / (earth.A * earth.GAMMA_E)
_M = earth.OMEGA_IE**2 * earth.A**2 * earth.B / earth.GM


# --- scalar helpers (single vectors), twins of blends.navigation.rotation / earth ---------

@kernel
def cross3(a, b):
    out = np.empty(3)
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]
    return out


@kernel
def skew3(v):
    m = np.zeros((3, 3))
    m[0, 1] = -v[2]
    m[0, 2] = v[1]
    m[1, 0] = v[2]
    m[1, 2] = -v[0]
    m[2, 0] = -v[1]
    m[2, 1] = v[0]
    return m


@kernel
def quat_mul(p, q):
    out = np.empty(4)
    out[0] = p[0] * q[0] - p[1] * q[1] - p[2] * q[2] - p[3] * q[3]
    out[1] = p[0] * q[1] + p[1] * q[0] + p[2] * q[3] - p[3] * q[2]
    out[2] = p[0] * q[2] - p[1] * q[3] + p[2] * q[0] + p[3] * q[1]
    out[3] = p[0] * q[3] + p[1] * q[2] - p[2] * q[1] + p[3] * q[0]
    return out


@kernel(signatures=("f8:2 -> f8:2",))
def chain_midpoints(dq_half):
    """Attitude at the middle of each of a sequence of rotations, each given by its half
    (q_half): q_mid[b] = q_start[b] * q_half[b], q_start[b + 1] = q_mid[b] * q_half[b]."""
    out = np.empty((dq_half.shape[0], 4))
    q_start = np.array([1.0, 0.0, 0.0, 0.0])
    for b in range(dq_half.shape[0]):
        out[b] = quat_mul(q_start, dq_half[b])
        q_start = quat_mul(out[b], dq_half[b])
    return out


@kernel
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


@kernel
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


@kernel
def radii1(lat):
    s2 = np.sin(lat) ** 2
    w = np.sqrt(1.0 - _E2 * s2)
    return _A * (1.0 - _E2) / w**3, _A / w


@kernel
def gravity1(lat, h):
    s2 = np.sin(lat) ** 2
    g0 = _GAMMA_E * (1.0 + _K_SOM * s2) / np.sqrt(1.0 - _E2 * s2)
    return g0 * (1.0 - 2.0 / _A * (1.0 + _F + _M - 2.0 * _F * s2) * h + 3.0 / _A**2 * h * h)


@kernel
def nav_rates(lat, h, v):
    """Earth rate and transport rate in NED at (lat, h) moving with v."""
    r_m, r_n = radii1(lat)
    w_ie = np.array([_OMEGA * np.cos(lat), 0.0, -_OMEGA * np.sin(lat)])
    w_en = np.array([v[1] / (r_n + h), -v[0] / (r_m + h), -v[1] * np.tan(lat) / (r_n + h)])
    return w_ie, w_en


# --- the strapdown step -------------------------------------------------------------------

@kernel
def strapdown_into(x, gyro, accel, i, dt, out):
    """Write into ``out`` the state after the step from sample i - 1 of the (N, 3) readings
    ``gyro`` and ``accel`` to sample i (see :func:`strapdown_step`).

    Scalar arithmetic only: the per-sample hot path allocates nothing, not even a view of
    a reading row (a view costs a reference count each way). ``out`` may be ``x`` itself
    (everything is read before anything is written).
    """
    lat, lon, h = x[0], x[1], x[2]
    v0, v1, v2 = x[3], x[4], x[5]
    qw, qx, qy, qz = x[6], x[7], x[8], x[9]
    ba0, ba1, ba2 = x[10], x[11], x[12]
    bg0, bg1, bg2 = x[13], x[14], x[15]
    j = i - 1
    w00, w01, w02 = gyro[j, 0] - bg0, gyro[j, 1] - bg1, gyro[j, 2] - bg2
    w10, w11, w12 = gyro[i, 0] - bg0, gyro[i, 1] - bg1, gyro[i, 2] - bg2
    f00, f01, f02 = accel[j, 0] - ba0, accel[j, 1] - ba1, accel[j, 2] - ba2
    f10, f11, f12 = accel[i, 0] - ba0, accel[i, 1] - ba1, accel[i, 2] - ba2

    # Body increments of the linear-in-time rate model, with coning and sculling.
    al0, al1, al2 = w10 - w00, w11 - w01, w12 - w02
    be0, be1, be2 = f10 - f00, f11 - f01, f12 - f02
    c12 = dt * dt / 12.0
    th0 = 0.5 * (w00 + w10) * dt + (w01 * w12 - w02 * w11) * c12
    th1 = 0.5 * (w01 + w11) * dt + (w02 * w10 - w00 * w12) * c12
    th2 = 0.5 * (w02 + w12) * dt + (w00 * w11 - w01 * w10) * c12
    c2, c3, c6, c8 = dt * dt / 2.0, dt * dt / 3.0, dt * dt / 6.0, dt * dt / 8.0
    db0 = 0.5 * (f00 + f10) * dt + (
        (w01 * f02 - w02 * f01) * c2 + (w01 * be2 - w02 * be1) * c3
        + (al1 * f02 - al2 * f01) * c6 + (al1 * be2 - al2 * be1) * c8)
    db1 = 0.5 * (f01 + f11) * dt + (
        (w02 * f00 - w00 * f02) * c2 + (w02 * be0 - w00 * be2) * c3
        + (al2 * f00 - al0 * f02) * c6 + (al2 * be0 - al0 * be2) * c8)
    db2 = 0.5 * (f02 + f12) * dt + (
        (w00 * f01 - w01 * f00) * c2 + (w00 * be1 - w01 * be0) * c3
        + (al0 * f01 - al1 * f00) * c6 + (al0 * be1 - al1 * be0) * c8)

    # Earth and transport rates at the start (sin/cos of lat shared by every term).
    sin_l, cos_l = np.sin(lat), np.cos(lat)
    tan_l = np.tan(lat)
    wrad = np.sqrt(1.0 - _E2 * sin_l * sin_l)
    r_m = _A * (1.0 - _E2) / wrad**3
    r_n = _A / wrad
    wie0, wie2 = _OMEGA * cos_l, -_OMEGA * sin_l
    wi0 = wie0 + v1 / (r_n + h)
    wi1 = -v0 / (r_m + h)
    wi2 = wie2 - v1 * tan_l / (r_n + h)

    # R_nb dv_b, then the navigation-frame rotation over the step, to first order
    # (|w_in dt| < 1e-6 rad).
    r00, r01, r02 = 1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qw * qz), 2 * (qx * qz + qw * qy)
    r10, r11, r12 = 2 * (qx * qy + qw * qz), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qw * qx)
    r20, r21, r22 = 2 * (qx * qz - qw * qy), 2 * (qy * qz + qw * qx), 1 - 2 * (qx * qx + qy * qy)
    u0 = r00 * db0 + r01 * db1 + r02 * db2
    u1 = r10 * db0 + r11 * db1 + r12 * db2
    u2 = r20 * db0 + r21 * db1 + r22 * db2
    a0, a1, a2 = wi0 * dt, wi1 * dt, wi2 * dt
    dvn0 = u0 - 0.5 * (a1 * u2 - a2 * u1)
    dvn1 = u1 - 0.5 * (a2 * u0 - a0 * u2)
    dvn2 = u2 - 0.5 * (a0 * u1 - a1 * u0)

    # Gravity and Coriolis at the mid-point keep the step symmetric in time.
    h_mid = h - 0.5 * v2 * dt
    g = _GAMMA_E * (1.0 + _K_SOM * sin_l * sin_l) / wrad * (
        1.0 - 2.0 / _A * (1.0 + _F + _M - 2.0 * _F * sin_l * sin_l) * h_mid
        + 3.0 / _A**2 * h_mid * h_mid)
    vm0 = v0 + 0.5 * dvn0
    vm1 = v1 + 0.5 * dvn1
    vm2 = v2 + 0.5 * dvn2 + 0.5 * g * dt
    wen0 = vm1 / (r_n + h_mid)
    wen1 = -vm0 / (r_m + h_mid)
    wen2 = -vm1 * tan_l / (r_n + h_mid)
    k0, k1, k2 = 2.0 * wie0 + wen0, wen1, 2.0 * wie2 + wen2
    vn0 = v0 + dvn0 - (k1 * vm2 - k2 * vm1) * dt
    vn1 = v1 + dvn1 - (k2 * vm0 - k0 * vm2) * dt
    vn2 = v2 + dvn2 + g * dt - (k0 * vm1 - k1 * vm0) * dt

    h_new = h - 0.5 * (v2 + vn2) * dt
    h_mid = 0.5 * (h + h_new)
    lat_new = lat + 0.5 * (v0 + vn0) * dt / (r_m + h_mid)
    lat_mid = 0.5 * (lat + lat_new)
    s_mid = np.sin(lat_mid)
    r_n_mid = _A / np.sqrt(1.0 - _E2 * s_mid * s_mid)
    lon_new = lon + 0.5 * (v1 + vn1) * dt / ((r_n_mid + h_mid) * np.cos(lat_mid))

    # q_new = Exp(-w_in dt) * q * Exp(dtheta), normalized.
    pw, px, py, pz = _quat_exp(-a0, -a1, -a2)
    ew, ex, ey, ez = _quat_exp(th0, th1, th2)
    tw = pw * qw - px * qx - py * qy - pz * qz
    tx = pw * qx + px * qw + py * qz - pz * qy
    ty = pw * qy - px * qz + py * qw + pz * qx
    tz = pw * qz + px * qy - py * qx + pz * qw
    nw = tw * ew - tx * ex - ty * ey - tz * ez
    nx = tw * ex + tx * ew + ty * ez - tz * ey
    ny = tw * ey - tx * ez + ty * ew + tz * ex
    nz = tw * ez + tx * ey - ty * ex + tz * ew
    norm = np.sqrt(nw * nw + nx * nx + ny * ny + nz * nz)

    for j in range(10, 16):
        out[j] = x[j]
    out[0] = lat_new
    out[1] = lon_new
    out[2] = h_new
    out[3] = vn0
    out[4] = vn1
    out[5] = vn2
    out[6] = nw / norm
    out[7] = nx / norm
    out[8] = ny / norm
    out[9] = nz / norm


@kernel
def _quat_exp(r0, r1, r2):
    """Scalar twin of quat_from_rotvec1."""
    theta = np.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
    if theta < 1e-8:
        s = 0.5 - theta * theta / 48.0
    else:
        s = np.sin(0.5 * theta) / theta
    return np.cos(0.5 * theta), s * r0, s * r1, s * r2


@kernel
def strapdown_step(x, gyro_a, gyro_b, accel_a, accel_b, dt):
    """Nominal state after integrating raw IMU readings from node a to node b.

    ``x`` is the 16-vector at node a; biases in ``x`` are removed from the readings; ``dt``
    is t_b - t_a and may be negative (backward integration). Returns a new array.
    """
    out = np.empty(16)
    gyro = np.empty((2, 3))
    accel = np.empty((2, 3))
    gyro[0], gyro[1], accel[0], accel[1] = gyro_a, gyro_b, accel_a, accel_b
    strapdown_into(x, gyro, accel, 1, dt, out)
    return out


@kernel(signatures=("f8:1, f8:1, f8:2, f8:2 -> f8:2",))
def integrate(x0, t, gyro, accel):
    """States at every sample when integrating from ``x0`` at ``t[0]`` along ``t``.

    ``t`` may decrease (backward integration from the last sample, given reversed arrays).
    """
    n = t.size
    out = np.empty((n, x0.size))
    out[0] = x0
    for i in range(1, n):
        strapdown_into(out[i - 1], gyro, accel, i, t[i] - t[i - 1], out[i])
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
