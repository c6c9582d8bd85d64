"""Error dynamics of the 15-state INS error model and their discretization.

Continuous model, with the package's error definitions (true = boxplus(estimate, dx)),
f_n = R_nb f_b and w_in = w_ie + w_en::

    dp' = dv + (small transport terms in dp)
    dv' = -[f_n x] psi - R_nb dba - [(2 w_ie + w_en) x] dv + [v x](2 dw_ie + dw_en) + dg
    psi' = -[w_in x] psi - R_nb dbg - dw_ie - dw_en
    dba' = -dba / tau_a + w_a,   dbg' = -dbg / tau_g + w_g

dw_ie and dw_en are the rate errors caused by the position and velocity errors; dg is
the vertical gravity gradient. Velocity and attitude are driven by the white noise of
the accelerometer (VRW) and gyro (ARW); the bias errors are first-order Gauss-Markov.

Discretization over an interval of signed length tau (negative for the backward
filter, which runs the same model inverted in time): with A = F tau,
Phi = I + A + A^2/2 + A^3/6, Qd = Qc|tau| + (A Qc + Qc A^T)|tau|/2 + A Qc A^T |tau|/3
(the Taylor expansion of the Van Loan integral), and the bias blocks exactly:
Phi_b = exp(-tau/T), Qd_b = sigma^2 |1 - exp(-2 tau/T)|.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from blends.navigation.mechanization import gravity1, nav_rates, radii1, skew3


@njit(cache=True)
def error_dynamics(x, dcm_nb, f_n):
    """F (15x15) at state x with the interval-averaged R_nb and specific force in n."""
    lat, h = x[0], x[2]
    v = x[3:6]
    r_m, r_n = radii1(lat)
    rm = r_m + h
    rn = r_n + h
    tan_l = np.tan(lat)
    cos_l = np.cos(lat)
    sin_l = np.sin(lat)
    om = 7.292115e-5
    w_ie, w_en = nav_rates(lat, h, v)

    # Rate errors per position error (columns dpN, dpE, dpD) and per velocity error.
    dwie_dp = np.zeros((3, 3))
    dwie_dp[0, 0] = -om * sin_l / rm
    dwie_dp[2, 0] = -om * cos_l / rm
    dwen_dp = np.zeros((3, 3))
    dwen_dp[2, 0] = -v[1] / (rn * cos_l * cos_l * rm)
    dwen_dp[0, 2] = v[1] / rn**2
    dwen_dp[1, 2] = -v[0] / rm**2
    dwen_dp[2, 2] = -v[1] * tan_l / rn**2
    dwen_dv = np.zeros((3, 3))
    dwen_dv[0, 1] = 1.0 / rn
    dwen_dv[1, 0] = -1.0 / rm
    dwen_dv[2, 1] = -tan_l / rn

    F = np.zeros((15, 15))
    # Position rows.
    F[0, 3] = 1.0
    F[1, 4] = 1.0
    F[2, 5] = 1.0
    F[0, 0] = -v[2] / rm
    F[0, 2] = v[0] / rm
    F[1, 0] = v[1] * tan_l / rm
    F[1, 1] = -v[2] / rn - v[0] * tan_l / rm
    F[1, 2] = v[1] / rn
    # Velocity rows.
    sv = skew3(v)
    F[3:6, 0:3] = sv @ (2.0 * dwie_dp + dwen_dp)
    F[5, 2] += 2.0 * gravity1(lat, h) / np.sqrt(r_m * r_n)
    F[3:6, 3:6] = -skew3(2.0 * w_ie + w_en) + sv @ dwen_dv
    F[3:6, 6:9] = -skew3(f_n)
    F[3:6, 9:12] = -dcm_nb
    # Attitude rows.
    F[6:9, 0:3] = -(dwie_dp + dwen_dp)
    F[6:9, 3:6] = -dwen_dv
    F[6:9, 6:9] = -skew3(w_ie + w_en)
    F[6:9, 12:15] = -dcm_nb
    return F


@njit(cache=True)
def discretize(F, tau, arw, vrw, sig_ba, tau_ba, sig_bg, tau_bg):
    """(Phi, Qd) over a signed interval tau for continuous F (bias decay set here)."""
    for i in range(9, 12):
        F[i, i] = -1.0 / tau_ba
    for i in range(12, 15):
        F[i, i] = -1.0 / tau_bg
    a = F * tau
    a2 = a @ a
    phi = np.eye(15) + a + a2 / 2.0 + a2 @ a / 6.0
    qc = np.zeros((15, 15))
    for i in range(3, 6):
        qc[i, i] = vrw * vrw
    for i in range(6, 9):
        qc[i, i] = arw * arw
    for i in range(9, 12):
        qc[i, i] = 2.0 * sig_ba * sig_ba / tau_ba
    for i in range(12, 15):
        qc[i, i] = 2.0 * sig_bg * sig_bg / tau_bg
    at = abs(tau)
    aq = a @ qc
    qd = qc * at + (aq + aq.T) * (at / 2.0) + aq @ a.T * (at / 3.0)
    e_a = np.exp(-tau / tau_ba)
    e_g = np.exp(-tau / tau_bg)
    q_a = sig_ba * sig_ba * abs(1.0 - np.exp(-2.0 * tau / tau_ba))
    q_g = sig_bg * sig_bg * abs(1.0 - np.exp(-2.0 * tau / tau_bg))
    for i in range(9, 12):
        phi[i, i] = e_a
        qd[i, i] = q_a
    for i in range(12, 15):
        phi[i, i] = e_g
        qd[i, i] = q_g
    return phi, 0.5 * (qd + qd.T)
