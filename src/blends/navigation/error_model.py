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

With the optional GNSS position error states (indices 15-17, ``filter.gnss_error_state``)
the model is block diagonal: the navigation part above, and b' = -b/T + w with stationary
sigma s, Phi = exp(-|tau|/T), Qd = s^2 (1 - exp(-2|tau|/T)) in either direction of time
(:func:`gnss_error_block_into`). The kernels below take the dimension from their arrays
and write the 15-state part exactly as without the extra states.
"""

from __future__ import annotations

import numpy as np

from blends.kernels import kernel
from blends.navigation.mechanization import _A, _E2, _F, _GAMMA_E, _K_SOM, _M, _OMEGA


@kernel
def error_dynamics(x, dcm_nb, f_n):
    """F (15x15) at state x with the interval-averaged R_nb and specific force in n."""
    F = np.zeros((15, 15))
    error_dynamics_into(x, dcm_nb, f_n, F)
    return F


@kernel
def error_dynamics_into(x, dcm_nb, f_n, F):
    """Write the non-zero entries of F into ``F`` (its other entries are left untouched).

    Scalar form of the block expressions in the module docstring, so the compiled loop
    allocates nothing per covariance step. With ``dw_ie/dp``, ``dw_en/dp`` and
    ``dw_en/dv`` the rate errors per position and velocity error::

        F_vp = [v x](2 dw_ie/dp + dw_en/dp) (+ vertical gravity gradient)
        F_vv = -[(2 w_ie + w_en) x] + [v x] dw_en/dv,   F_vpsi = -[f_n x],   F_vba = -R_nb
        F_psip = -(dw_ie/dp + dw_en/dp),   F_psiv = -dw_en/dv,   F_psipsi = -[w_in x]
        F_psibg = -R_nb
    """
    lat, h = x[0], x[2]
    v0, v1, v2 = x[3], x[4], x[5]
    sin_l = np.sin(lat)
    cos_l = np.cos(lat)
    tan_l = np.tan(lat)
    w = np.sqrt(1.0 - _E2 * sin_l * sin_l)
    r_m = _A * (1.0 - _E2) / w**3
    r_n = _A / w
    rm = r_m + h
    rn = r_n + h
    om = 7.292115e-5
    wie0, wie2 = _OMEGA * cos_l, -_OMEGA * sin_l
    wen0, wen1, wen2 = v1 / rn, -v0 / rm, -v1 * tan_l / rn

    # Non-zero entries of dw_ie/dp (ie..), dw_en/dp (en..) and dw_en/dv (dv..).
    ie00 = -om * sin_l / rm
    ie20 = -om * cos_l / rm
    en20 = -v1 / (rn * cos_l * cos_l * rm)
    en02 = v1 / rn**2
    en12 = -v0 / rm**2
    en22 = -v1 * tan_l / rn**2
    dv01 = 1.0 / rn
    dv10 = -1.0 / rm
    dv21 = -tan_l / rn

    # Position rows.
    F[0, 3] = 1.0
    F[1, 4] = 1.0
    F[2, 5] = 1.0
    F[0, 0] = -v2 / rm
    F[0, 2] = v0 / rm
    F[1, 0] = v1 * tan_l / rm
    F[1, 1] = -v2 / rn - v0 * tan_l / rm
    F[1, 2] = v1 / rn
    # Velocity rows: [v x] B with B = 2 dw_ie/dp + dw_en/dp (non-zero B00, B20, B02..B22).
    b00 = 2.0 * ie00
    b20 = 2.0 * ie20 + en20
    b02, b12, b22 = en02, en12, en22
    F[3, 0] = v1 * b20
    F[3, 2] = -v2 * b12 + v1 * b22
    F[4, 0] = v2 * b00 - v0 * b20
    F[4, 2] = v2 * b02 - v0 * b22
    F[5, 0] = -v1 * b00
    F[5, 2] = -v1 * b02 + v0 * b12 + 2.0 * _gravity(sin_l, w, h) / np.sqrt(r_m * r_n)
    k0, k1, k2 = 2.0 * wie0 + wen0, wen1, 2.0 * wie2 + wen2
    F[3, 3] = -v2 * dv10
    F[3, 4] = k2 + v1 * dv21
    F[3, 5] = -k1
    F[4, 3] = -k2
    F[4, 4] = v2 * dv01 - v0 * dv21
    F[4, 5] = k0
    F[5, 3] = k1 + v0 * dv10
    F[5, 4] = -k0 - v1 * dv01
    f0, f1, f2 = f_n[0], f_n[1], f_n[2]
    F[3, 7] = f2
    F[3, 8] = -f1
    F[4, 6] = -f2
    F[4, 8] = f0
    F[5, 6] = f1
    F[5, 7] = -f0
    # Attitude rows.
    F[6, 0] = -ie00
    F[8, 0] = -(ie20 + en20)
    F[6, 2] = -en02
    F[7, 2] = -en12
    F[8, 2] = -en22
    F[6, 4] = -dv01
    F[7, 3] = -dv10
    F[8, 4] = -dv21
    wi0, wi1, wi2 = wie0 + wen0, wen1, wie2 + wen2
    F[6, 7] = wi2
    F[6, 8] = -wi1
    F[7, 6] = -wi2
    F[7, 8] = wi0
    F[8, 6] = wi1
    F[8, 7] = -wi0
    for r in range(3):
        for c in range(3):
            F[3 + r, 9 + c] = -dcm_nb[r, c]
            F[6 + r, 12 + c] = -dcm_nb[r, c]


@kernel
def _gravity(sin_l, w, h):
    """Normal gravity from sin(lat) and sqrt(1 - e^2 sin^2 lat) (twin of gravity1)."""
    s2 = sin_l * sin_l
    g0 = _GAMMA_E * (1.0 + _K_SOM * s2) / w
    return g0 * (1.0 - 2.0 / _A * (1.0 + _F + _M - 2.0 * _F * s2) * h + 3.0 / _A**2 * h * h)


@kernel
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
    q_a = sig_ba * sig_ba * abs(np.expm1(-2.0 * tau / tau_ba))
    q_g = sig_bg * sig_bg * abs(np.expm1(-2.0 * tau / tau_bg))
    for i in range(9, 12):
        phi[i, i] = e_a
        qd[i, i] = q_a
    for i in range(12, 15):
        phi[i, i] = e_g
        qd[i, i] = q_g
    return phi, 0.5 * (qd + qd.T)


# Structure of the 15-state model used by the compiled loop: F = [[T, C], [0, D]] with T
# the 9x9 navigation block, C (9x6) non-zero only in F_vba (rows 3-5, cols 9-11) and
# F_psibg (rows 6-8, cols 12-14), and D the diagonal bias decay. Phi keeps that form (its
# bias rows are diagonal), which is what the kernels below exploit: they skip the
# structural zeros and otherwise do the same arithmetic as the dense expressions.
NAV = 9
NE_NAV = 15  # the navigation error states; any further states are diagonal Gauss-Markov


@kernel
def _times_a(left, a, d_a, d_g, out):
    """out = left @ A for the nav rows, where A's bias rows are diagonal (d_a, d_g)."""
    for i in range(NAV):
        for j in range(15):
            out[i, j] = 0.0
        for m in range(NAV):
            c = left[i, m]
            if c != 0.0:
                for j in range(15):
                    out[i, j] += c * a[m, j]
        for j in range(NAV, 12):
            out[i, j] += left[i, j] * d_a
        for j in range(12, 15):
            out[i, j] += left[i, j] * d_g


@kernel
def discretize_into(F, tau, arw, vrw, sig_ba, tau_ba, sig_bg, tau_bg, phi, qd, work):
    """(Phi, Qd) of :func:`discretize` written into ``phi`` and ``qd``, exploiting F's form.

    Reads only rows 0-8 of F (the bias rows are set from tau_ba, tau_bg). ``phi`` and
    ``qd`` must hold zeros wherever the structure has them (allocate them with zeros
    once and only pass them here). ``work`` is a (3, 9, 15) scratch array. Qd is computed
    on its upper triangle and mirrored, so it is exactly symmetric.
    """
    a = work[0]   # A = F tau, rows 0-8 (all 15 columns)
    a2 = work[1]  # A^2, rows 0-8
    a3 = work[2]  # A^3, rows 0-8
    for i in range(NAV):
        for j in range(15):
            a[i, j] = F[i, j] * tau
    d_a = (-1.0 / tau_ba) * tau
    d_g = (-1.0 / tau_bg) * tau
    # A^2 and A^3 (rows 0-8): the bias rows of A hold only their diagonal d.
    _times_a(a, a, d_a, d_g, a2)
    _times_a(a2, a, d_a, d_g, a3)
    for i in range(NAV):
        for j in range(15):
            phi[i, j] = a[i, j]
        phi[i, i] += 1.0  # (I + A) + A^2/2 + A^3/6, in the dense form's order
        for j in range(15):
            phi[i, j] = phi[i, j] + a2[i, j] / 2.0 + a3[i, j] / 6.0
    e_a = np.exp(-tau / tau_ba)
    e_g = np.exp(-tau / tau_bg)
    for i in range(NAV, 12):
        phi[i, i] = e_a
    for i in range(12, 15):
        phi[i, i] = e_g

    # Qd = Qc|tau| + (A Qc + Qc A^T)|tau|/2 + A Qc A^T|tau|/3 with Qc diagonal (zero for dp).
    at = abs(tau)
    q_v = vrw * vrw
    q_p = arw * arw
    q_ba = 2.0 * sig_ba * sig_ba / tau_ba
    q_bg = 2.0 * sig_bg * sig_bg / tau_bg
    qc = work[1, 0]  # a2 is no longer needed: its first row holds diag(Qc)
    for j in range(3):
        qc[j] = 0.0
    for j in range(3, 6):
        qc[j] = q_v
    for j in range(6, 9):
        qc[j] = q_p
    for j in range(NAV, 12):
        qc[j] = q_ba
    for j in range(12, 15):
        qc[j] = q_bg
    aq = work[2]  # A Qc, rows 0-8
    for i in range(NAV):
        for j in range(15):
            aq[i, j] = a[i, j] * qc[j]
    for i in range(NAV):
        for j in range(i, NAV):
            s = 0.0
            for m in range(3, 15):
                s += aq[i, m] * a[j, m]
            v = qc[i] * at if i == j else 0.0
            v = v + (aq[i, j] + aq[j, i]) * (at / 2.0) + s * (at / 3.0)
            qd[i, j] = v
            qd[j, i] = v
        # Navigation rows against bias columns: only A's diagonal in the bias rows.
        for j in range(NAV, 15):
            d = d_a if j < 12 else d_g
            v = aq[i, j] * (at / 2.0) + aq[i, j] * d * (at / 3.0)
            qd[i, j] = v
            qd[j, i] = v
    q_a = sig_ba * sig_ba * abs(np.expm1(-2.0 * tau / tau_ba))
    q_g = sig_bg * sig_bg * abs(np.expm1(-2.0 * tau / tau_bg))
    for i in range(NAV, 12):
        qd[i, i] = q_a
    for i in range(12, 15):
        qd[i, i] = q_g


@kernel
def gnss_error_block_into(tau, gnss_error, phi, qd):
    """The GNSS error block of (Phi, Qd) over a signed interval tau, at indices 15-17.

    gnss_error = (sigma_n, sigma_e, sigma_d, T). The stationary Gauss-Markov process is
    its own time reversal, so the backward filter runs the same decaying model; the
    entries coupling the block to the navigation states stay zero.
    """
    e = np.exp(-abs(tau) / gnss_error[3])
    q = -np.expm1(-2.0 * abs(tau) / gnss_error[3])
    for j in range(3):
        phi[NE_NAV + j, NE_NAV + j] = e
        qd[NE_NAV + j, NE_NAV + j] = gnss_error[j] * gnss_error[j] * q


@kernel
def compose_into(phi, phi_acc, out):
    """out = phi @ phi_acc for two transitions of the model's form (bias rows diagonal).

    Writes only the non-zeros of that form: ``out`` must hold zeros elsewhere.
    """
    for i in range(NAV):
        for j in range(15):
            out[i, j] = 0.0
        for m in range(NAV):
            c = phi[i, m]
            if c != 0.0:
                for j in range(15):
                    out[i, j] += c * phi_acc[m, j]
        for j in range(NAV, 15):
            out[i, j] += phi[i, j] * phi_acc[j, j]
    for i in range(NAV, phi.shape[0]):
        out[i, i] = phi[i, i] * phi_acc[i, i]


@kernel
def congruence_into(phi, P, Q, out, work):
    """out = phi P phi^T + Q (upper triangle, mirrored: exactly symmetric).

    ``phi`` has the model's form (rows past the navigation block diagonal, the navigation
    rows zero in the columns past the first 15); P and Q are symmetric; ``work`` is an
    (n, n) scratch array; ``out`` may be P or Q. The 15-state part is computed with the
    fixed sizes of the 15-state model (and so exactly as without further states).
    """
    n = P.shape[0]
    m_ = work  # phi @ P
    for i in range(NAV):
        for j in range(NE_NAV):
            m_[i, j] = 0.0
        for m in range(NE_NAV):
            c = phi[i, m]
            if c != 0.0:
                for j in range(NE_NAV):
                    m_[i, j] += c * P[m, j]
    for i in range(NAV, NE_NAV):
        c = phi[i, i]
        for j in range(NE_NAV):
            m_[i, j] = c * P[i, j]
    # Columns past the 15 (all read before ``out``, which may be P, is written).
    for i in range(n):
        for j in range(NE_NAV, n):
            if i < NAV:
                s = 0.0
                for m in range(NE_NAV):
                    s += phi[i, m] * P[m, j]
                m_[i, j] = s
            else:
                m_[i, j] = phi[i, i] * P[i, j]
    for i in range(NE_NAV):
        for j in range(max(i, NAV), NE_NAV):
            v = m_[i, j] * phi[j, j] + Q[i, j]
            out[i, j] = v
            out[j, i] = v
    for i in range(NAV):
        for j in range(i, NAV):
            s = 0.0
            for m in range(NE_NAV):
                s += m_[i, m] * phi[j, m]
            v = s + Q[i, j]
            out[i, j] = v
            out[j, i] = v
    for j in range(NE_NAV, n):
        for i in range(j + 1):
            v = m_[i, j] * phi[j, j] + Q[i, j]
            out[i, j] = v
            out[j, i] = v
