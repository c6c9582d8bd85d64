"""Compiled per-epoch kernels of the TFS and the RTSS on the INS state (16 nominal, 15 error,
or 19 / 18 with the GNSS error tail; the dimension comes from the arrays).

:mod:`blends.navigation.smoothers` calls these when the state pair is the INS
``boxplus``/``boxminus`` of :mod:`blends.navigation.state`; its vectorized numpy code stays
the reference (any other state space, information-form backward records) and the tests
compare the two. Each kernel is one loop over the epochs with 15x15 Cholesky factors and
triangular solves in scalar loops: the same arithmetic as the numpy path (symmetrize,
Cholesky, forward and backward substitution, ``inv = L^-T L^-1``), without its stacked
(K, 15, 15) temporaries, so a one-hour flight costs tens of milliseconds and only the
output arrays in memory.

A matrix that is not finite and positive definite makes a kernel return its epoch and
stage; the caller then re-runs the numpy path, which raises the usual error naming the
epochs. With ``NUMBA_DISABLE_JIT=1`` the same source runs as plain Python (the twin).
"""

from __future__ import annotations

import numpy as np

from blends.kernels import kernel
from blends.navigation.engine import boxplus1, cho_solve_mat, cho_solve_vec, cholesky_lower
from blends.navigation.mechanization import radii1
from blends.navigation.state import NE, NE_GNSS_ERROR

_SMALL_ANGLE = 1e-8


@kernel
def boxminus1(x1, x2):
    """Twin of blends.navigation.state.boxminus for one pair of states (any additive tail)."""
    dx = np.empty(x2.size - 1)
    lat, h = x2[0], x2[2]
    r_m, r_n = radii1(lat)
    d = x1[1] - x2[1]
    dlon = np.arctan2(np.sin(d), np.cos(d))  # np.angle(np.exp(1j d))
    dx[0] = (x1[0] - lat) * (r_m + h)
    dx[1] = dlon * (r_n + h) * np.cos(lat)
    dx[2] = -(x1[2] - h)
    for j in range(3):
        dx[3 + j] = x1[3 + j] - x2[3 + j]
        dx[9 + j] = x1[10 + j] - x2[10 + j]
        dx[12 + j] = x1[13 + j] - x2[13 + j]
    # psi = log(q1 * conj(q2)), shortest rotation, as rotation.quat_to_rotvec.
    pw, px, py, pz = x1[6], x1[7], x1[8], x1[9]
    qw, qx, qy, qz = x2[6], -x2[7], -x2[8], -x2[9]
    w = pw * qw - px * qx - py * qy - pz * qz
    vx = pw * qx + px * qw + py * qz - pz * qy
    vy = pw * qy - px * qz + py * qw + pz * qx
    vz = pw * qz + px * qy - py * qx + pz * qw
    norm = np.sqrt(w * w + vx * vx + vy * vy + vz * vz)
    w, vx, vy, vz = w / norm, vx / norm, vy / norm, vz / norm
    if w < 0.0:
        w, vx, vy, vz = -w, -vx, -vy, -vz
    w = min(max(w, -1.0), 1.0)
    n = np.sqrt(vx * vx + vy * vy + vz * vz)
    if n < _SMALL_ANGLE:
        scale = 2.0 / w
    else:
        scale = 2.0 * np.arctan2(n, w) / n
    dx[6] = scale * vx
    dx[7] = scale * vy
    dx[8] = scale * vz
    for j in range(15, dx.size):
        dx[j] = x1[j + 1] - x2[j + 1]
    return dx


@kernel
def _spd_inverse_from_chol(chol, linv, out, size):
    """inv(L L^T) = L^-T L^-1 into ``out`` (exactly symmetric); ``linv`` is scratch;
    ``size``: :func:`size_token` of n (loops of a compile-time length)."""
    n = len(size)
    for j in range(n):
        for i in range(n):
            linv[i, j] = 0.0
        linv[j, j] = 1.0 / chol[j, j]
        for i in range(j + 1, n):
            s = 0.0
            for m in range(j, i):
                s -= chol[i, m] * linv[m, j]
            linv[i, j] = s / chol[i, i]
    for i in range(n):
        for j in range(i, n):
            s = 0.0
            for m in range(j, n):
                s += linv[m, i] * linv[m, j]
            out[i, j] = s
            out[j, i] = s


@kernel
def _spd_inverse_scaled(a, out, pivots, work, scale, size):
    """inv(a) into ``out`` by the Cholesky factor of the Jacobi-scaled B = S sym(a) S
    (S = diag(a)^-1/2, so B has a unit diagonal and entries spanning 1e-10..1e12, metres
    beside rad/s or a diffuse P_b, stay accurate); ``pivots`` (n,): B's squared pivots,
    which bound its smallest eigenvalue from above. False, with pivots 0 and no inverse,
    when a is not finite and positive definite. ``work``: (4, n, n) scratch; ``size``:
    :func:`size_token` of n."""
    n = len(size)
    b, chol, linv, b_inv = work[0], work[1], work[2], work[3]
    for i in range(n):
        d = a[i, i]
        if not (d > 0.0 and np.isfinite(d)):
            for j in range(n):
                pivots[j] = 0.0
            return False
        scale[i] = 1.0 / np.sqrt(d)
    for i in range(n):
        for j in range(n):
            b[i, j] = a[i, j] * (scale[i] * scale[j])
    if not cholesky_lower(b, chol, size):
        for j in range(n):
            pivots[j] = 0.0
        return False
    for j in range(n):
        pivots[j] = chol[j, j] * chol[j, j]
    _spd_inverse_from_chol(chol, linv, b_inv, size)
    for i in range(n):  # S L^-T L^-1 S, exactly symmetric
        for j in range(n):
            out[i, j] = b_inv[i, j] * (scale[i] * scale[j])
    return True


# Inputs read-only ("r"): the callers pass broadcast views, which numpy makes read-only.
# Signatures for the 15 navigation states and the 18 with the GNSS error states.
@kernel(signatures=tuple(f"f8:3r, f8:3, f8:2, i8*{n} -> i8" for n in (NE, NE_GNSS_ERROR)))
def spd_inverse_stack(a, out, pivots, size):
    """inv(A_k) of stacked (K, n, n) symmetric matrices into ``out`` and their scaled
    squared pivots (K, n) (:func:`_spd_inverse_scaled`); returns how many were not
    positive definite (pivots 0, no inverse). ``size``: :func:`size_token` of n."""
    n = len(size)
    work = np.empty((4, n, n))
    scale = np.empty(n)
    failed = 0
    for k in range(a.shape[0]):
        if not _spd_inverse_scaled(a[k], out[k], pivots[k], work, scale, size):
            failed += 1
    return failed


@kernel(signatures=tuple(
    f"f8:2r, f8:3r, f8:2r, f8:3r, f8:3r, f8:3r, f8:3r, f8:2r, f8:2r, f8:3, f8:3, i8*{n} -> i8"
    for n in (NE, NE_GNSS_ERROR)))
def fusion_stack(dx_f, I_f, dx_b, I_b, e_f, e_b, c, info_add, vec_add, dx_s, P_mean, size):
    """BLENDS's fusion per epoch k and member m (see blends.learning.fusion.ensemble_fusion),
    with E = diag(e[m, k]): I = E_f I_f E_f + E_b I_b E_b + diag(info_add), P_s = inv(I),
    dx_s[m, k] = P_s (E_f I_f E_f dx_f + E_b I_b E_b dx_b + vec_add) + c[m, k]; P_mean[k]
    is the members' mean P_s (with one member, P_s). The members share each epoch's
    reading of I_f, I_b, and only the mean P is stored. Returns how many epochs' I was not
    positive definite for some member (their outputs are not meaningful). ``size``:
    :func:`size_token` of n."""
    n = len(size)
    members = e_f.shape[0]
    info = np.empty((n, n))
    rhs = np.empty(n)
    work = np.empty((4, n, n))
    scale = np.empty(n)
    pivots = np.empty(n)
    P_s = np.empty((n, n))
    failed = 0
    for k in range(dx_f.shape[0]):
        acc = P_mean[k]
        bad = False
        for m in range(members):
            for i in range(n):
                r = vec_add[k, i]
                for j in range(n):
                    a_f = I_f[k, i, j] * (e_f[m, k, i] * e_f[m, k, j])
                    a_b = I_b[k, i, j] * (e_b[m, k, i] * e_b[m, k, j])
                    info[i, j] = a_f + a_b
                    r += a_f * dx_f[k, j] + a_b * dx_b[k, j]
                info[i, i] += info_add[k, i]
                rhs[i] = r
            if not _spd_inverse_scaled(info, P_s, pivots, work, scale, size):
                bad = True
                continue
            for i in range(n):
                v = c[m, k, i]
                for j in range(n):
                    v += P_s[i, j] * rhs[j]
                dx_s[m, k, i] = v
            for i in range(n):
                for j in range(n):
                    acc[i, j] = P_s[i, j] if m == 0 else acc[i, j] + P_s[i, j]
        if bad:
            failed += 1
        elif members > 1:
            for i in range(n):
                for j in range(n):
                    acc[i, j] /= members
    return failed


@kernel(signatures=tuple(  # the 15 navigation states, and 18 with the GNSS error states
    f"f8:2, f8:2, f8:3, f8:2, f8:2, f8:3, f8:1, f8:2, f8:3, i8*{n} -> (i8, i8)"
    for n in (NE, NE_GNSS_ERROR)))
def tfs_kernel(x_ref, dx_f, P_f, x_b, dx_b_carried, P_b, prior_info, x_s, P_s, size):
    """Two-filter fusion per epoch, covariance-form backward records (see smoothers.tfs).

    dx_b = boxminus(x_b, x_ref) + dx_b_carried; I_f = inv(P_f), I_b = inv(P_b) by their
    Cholesky factors; P_s = inv(I_f + I_b - I_0); dx_s = P_s (I_f dx_f + I_b dx_b - I_0 m_0);
    x_s = boxplus(x_ref, dx_s). I_0 = diag(prior_info) is the information of the
    zero-mean prior on tail states that both filters carry (m_0 = -x_ref's tail: the prior
    mean about x_ref); prior_info is zero on the navigation states. Writes x_s and P_s
    (allocated by the caller: see engine.run_records) up to the epoch that fails; returns
    (status, epoch) with status 0 (ok) or 1/2/3 when P_f / P_b / the fused information is
    not positive definite at ``epoch``. ``size``: :func:`size_token` of n.
    """
    n_ep = x_ref.shape[0]
    n = len(size)
    chol = np.zeros((n, n))
    linv = np.zeros((n, n))
    info_f = np.zeros((n, n))
    info_s = np.zeros((n, n))
    vec = np.empty(n)
    y = np.empty(n)
    dx_s = np.empty(n)
    for k in range(n_ep):
        if not cholesky_lower(P_f[k], chol, size):
            return 1, k
        _spd_inverse_from_chol(chol, linv, info_f, size)
        cho_solve_vec(chol, dx_f[k], vec)
        if not cholesky_lower(P_b[k], chol, size):
            return 2, k
        _spd_inverse_from_chol(chol, linv, info_s, size)
        d_b = boxminus1(x_b[k], x_ref[k])
        for j in range(n):
            d_b[j] += dx_b_carried[k, j]
        cho_solve_vec(chol, d_b, y)
        for j in range(n):
            vec[j] += y[j]
        for i in range(n):
            for j in range(n):
                info_s[i, j] += info_f[i, j]
        for j in range(15, n):  # the prior counted by both filters, removed once
            info_s[j, j] -= prior_info[j]
            vec[j] += prior_info[j] * x_ref[k, j + 1]
        if not cholesky_lower(info_s, chol, size):
            return 3, k
        _spd_inverse_from_chol(chol, linv, P_s[k], size)
        cho_solve_vec(chol, vec, dx_s)
        x_s[k] = boxplus1(x_ref[k], dx_s)
    return 0, -1


@kernel(signatures=tuple(  # the 15 navigation states, and 18 with the GNSS error states
    f"f8:2, f8:2, f8:2, f8:2, f8:3, f8:3, f8:3, i8*{n}, f8:2, f8:3 -> (i8, i8)"
    for n in (NE, NE_GNSS_ERROR)))
def rtss_kernel(x_post, dx_post, x_prior, dx_prior, P_post, P_prior, Phi, size, x_s, P_s):
    """Closed-loop RTS recursion, k = K-2 .. 0 (see smoothers.rtss for the equations).

    G_k^T = inv(P-_{k+1}) Phi_{k+1} P+_k by the Cholesky factor of P-_{k+1};
    r = boxminus(x_s,{k+1}, x-_{k+1}) - dx-_{k+1}; x_s,k = boxplus(x+_k, dx+_k + G_k r);
    P_s,k = sym(P+_k + G_k (P_s,{k+1} - P-_{k+1}) G_k^T), written into x_s and P_s
    (allocated by the caller). Returns (status, epoch): status 1 when P-_{k+1} is not
    positive definite, epoch = k (index into P_prior[1:], as the numpy path names it).
    ``size``: :func:`size_token` of the error state dimension (P_post.shape[1]).
    """
    n = len(size)
    n_ep = x_post.shape[0]
    x_s[n_ep - 1] = boxplus1(x_post[n_ep - 1], dx_post[n_ep - 1])
    P_s[n_ep - 1] = P_post[n_ep - 1]
    chol = np.zeros((n, n))
    b = np.zeros((n, n))
    gt = np.zeros((n, n))
    gd = np.zeros((n, n))
    dx = np.empty(n)
    for k in range(n_ep - 2, -1, -1):
        if not cholesky_lower(P_prior[k + 1], chol, size):
            return 1, k
        phi = Phi[k + 1]
        pp = P_post[k]
        for i in range(n):  # Phi_{k+1} P+_k, skipping Phi's structural zeros
            for j in range(n):
                b[i, j] = 0.0
            for m in range(n):
                c = phi[i, m]
                if c != 0.0:
                    for j in range(n):
                        b[i, j] += c * pp[m, j]
        cho_solve_mat(chol, b, gt)  # G^T
        r = boxminus1(x_s[k + 1], x_prior[k + 1])
        for j in range(n):
            r[j] -= dx_prior[k + 1, j]
        for i in range(n):
            s = 0.0
            for m in range(n):
                s += gt[m, i] * r[m]
            dx[i] = dx_post[k, i] + s
        x_s[k] = boxplus1(x_post[k], dx)
        # G (P_s,{k+1} - P-_{k+1}) G^T, symmetric by construction (upper, mirrored).
        ps1 = P_s[k + 1]
        pm1 = P_prior[k + 1]
        for i in range(n):
            for j in range(n):
                gd[i, j] = 0.0
            for m in range(n):
                g = gt[m, i]
                if g != 0.0:
                    for j in range(n):
                        gd[i, j] += g * (ps1[m, j] - pm1[m, j])
        out = P_s[k]
        for i in range(n):
            for j in range(i, n):
                s = 0.0
                for m in range(n):
                    s += gd[i, m] * gt[m, j]
                v = pp[i, j] + s
                w = pp[j, i] + s
                out[i, j] = 0.5 * (v + w)
                out[j, i] = out[i, j]
    return 0, -1
