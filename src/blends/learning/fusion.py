"""BLENDS fusion (seed paper, DESIGN §8) in numpy float64: the inference path.

With D = diag(exp(s)):

    P~_f = D_f P_f D_f          I~_f = inv(P~_f) = D_f^-1 I_f D_f^-1
    I~_b = D_b^-1 I_b D_b^-1    (I_b from P_b by a safe path, see below)
    P~_s = inv(I~_f + I~_b)     dx_s = P~_s (I~_f dx_f + I~_b dx_b) + c

For diagonal D the two expressions of I~_f are the same matrix, so :func:`blends_fusion`
takes the information matrices computed once per sample and only rescales them by
exp(-s). With s = 0 and c = 0 it is the classical two-filter smoother of DESIGN §5.
Training differentiates the same fusion in torch (:mod:`blends.learning.fusion_torch`,
tested equal); the information matrices are data and come from here in both cases.

Every symmetric positive definite inverse goes through a Jacobi-scaled Cholesky
(``A = S B S`` with S = sqrt(diag A), B of unit diagonal), which keeps matrices whose
entries span 1e-10..1e12 (metres next to rad/s, or a diffuse P_b) accurate.
"""

from __future__ import annotations

import numpy as np

from blends.navigation.state import boxplus

EIG_FLOOR = 1e-12  # relative eigenvalue floor for the correlation matrix of a covariance


def _jacobi(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(B, outer) with B = a * outer of unit diagonal, outer = 1 / (sigma_i sigma_j)."""
    inv_d = 1.0 / np.sqrt(np.diagonal(a, axis1=-2, axis2=-1))
    outer = inv_d[..., :, None] * inv_d[..., None, :]
    return a * outer, outer


# The stacked factorizations below keep the stack on the last axis, (n, n, K): every step is
# one vectorized operation over all K matrices. numpy's own per-matrix LAPACK calls were
# slower on 18000 matrices of 15 x 15 (its inv 3-4x; cholesky + inv + product 2x).


def _cholesky_t(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lower Cholesky factors of (n, n, K) stacked matrices and their squared pivots d
    (n, K); d <= 0 marks a matrix that is not positive definite (its factor is then
    meaningless)."""
    n = a.shape[0]
    chol = np.empty_like(a)  # its upper triangle is never written nor read
    d = np.empty(a.shape[1:])
    for j in range(n):
        row = chol[j, :j]
        d[j] = a[j, j] - np.einsum("mk,mk->k", row, row)
        chol[j, j] = np.sqrt(np.maximum(d[j], np.finfo(np.float64).tiny))
        if j + 1 < n:
            below = a[j + 1:, j] - np.einsum("imk,mk->ik", chol[j + 1:, :j], row)
            chol[j + 1:, j] = below / chol[j, j]
    return chol, d


def _tril_inverse_t(chol: np.ndarray) -> np.ndarray:
    """Inverses X of (n, n, K) stacked lower triangular L, by forward substitution."""
    n = chol.shape[0]
    x = np.zeros_like(chol)
    inv_diag = 1.0 / np.diagonal(chol, axis1=0, axis2=1).T  # (n, K)
    for r in range(n):
        # Row r of L X = I: L[r, r] X[r, j] + sum_{m < r} L[r, m] X[m, j] = delta_rj.
        x[r, r] = inv_diag[r]
        if r:
            x[r, :r] = -np.einsum("mk,mjk->jk", chol[r, :r], x[:r, :r]) * inv_diag[r]
    return x


def _gram_t(x: np.ndarray) -> np.ndarray:
    """X^T X of (n, n, K) stacked lower triangular X, exactly symmetric (the lower
    triangle is computed, the upper one copied from it)."""
    out = np.empty_like(x)
    for i in range(x.shape[0]):
        # (X^T X)[i, j] = sum_{m >= i} X[m, i] X[m, j] for j <= i (X[m, i] = 0 for m < i).
        out[i, :i + 1] = np.einsum("mk,mjk->jk", x[i:, i], x[i:, :i + 1])
        out[:i, i] = out[i, :i]
    return out


def _spd_inverse_and_pivots(b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """inv(B) of stacked (..., n, n) symmetric matrices through their Cholesky factors
    (the lower triangle is read), and the squared pivots (..., n): all > 0 when B is
    positive definite; the inverse of a matrix with a pivot <= 0 is meaningless."""
    shape, n = b.shape, b.shape[-1]
    bt = np.ascontiguousarray(np.moveaxis(b.reshape(-1, n, n), 0, -1))
    with np.errstate(divide="ignore", over="ignore", invalid="ignore"):
        chol, d = _cholesky_t(bt)
        inv = _gram_t(_tril_inverse_t(chol))
    return np.ascontiguousarray(np.moveaxis(inv, -1, 0)).reshape(shape), d.T.reshape(shape[:-1])


def spd_inverse(a: np.ndarray) -> np.ndarray:
    """Inverse of stacked symmetric positive definite matrices.

    Only the lower triangle is read. Raises ``numpy.linalg.LinAlgError`` if a matrix is
    not positive definite.
    """
    b, outer = _jacobi(np.asarray(a, dtype=np.float64))
    inv, d = _spd_inverse_and_pivots(b)
    if not np.all(d > 0.0):
        raise np.linalg.LinAlgError("matrix is not positive definite")
    return inv * outer


def information_from_covariance(P, eig_floor: float = EIG_FLOOR) -> np.ndarray:
    """Information matrices inv(P) of stacked covariances, float64, never exploding.

    P is first reduced to its correlation matrix R (P = S R S); R is inverted by
    Cholesky where that is well conditioned, otherwise by an eigendecomposition with the
    eigenvalues floored at ``eig_floor * max eigenvalue``. A diffuse P (sigma ~ 1e6)
    simply gives a tiny information; a numerically singular or slightly indefinite one
    gives a bounded information instead of a failure.
    """
    P = np.asarray(P, dtype=np.float64)
    P = 0.5 * (P + np.swapaxes(P, -1, -2))
    r, outer = _jacobi(P)
    n = r.shape[-1]
    flat = r.reshape(-1, n, n)
    inv, d = _spd_inverse_and_pivots(flat)
    # Pivots bound the smallest eigenvalue from above; well above the floor, Cholesky is exact.
    ok = np.all(d > 10.0 * eig_floor, axis=-1)
    if not ok.all():
        w, v = np.linalg.eigh(flat[~ok])
        w = np.maximum(w, eig_floor * w.max(axis=-1, keepdims=True))
        bad = (v / w[..., None, :]) @ np.swapaxes(v, -1, -2)
        inv[~ok] = 0.5 * (bad + np.swapaxes(bad, -1, -2))
    return inv.reshape(r.shape) * outer


def pad_states(a: np.ndarray, n: int) -> np.ndarray:
    """(..., m) zero-padded to (..., n)."""
    a = np.asarray(a, dtype=np.float64)
    if a.shape[-1] == n:
        return a
    pad = np.zeros(a.shape[:-1] + (n - a.shape[-1],))
    return np.concatenate([a, pad], axis=-1)


def blends_fusion(dx_f, I_f, dx_b, I_b, s_f, s_b, c, info_add=None, vec_add=None
                  ) -> tuple[np.ndarray, np.ndarray]:
    """BLENDS fusion from information matrices; returns (dx_s, P~_s), float64.

    Shapes (..., n) for dx_f, dx_b and (..., n, n) for I_f, I_b; s_f, s_b, c (..., m) with
    m <= n act on the first m states (the 15 navigation states; the GNSS error states
    past them are neither scaled nor corrected). ``info_add`` (..., n) and ``vec_add``
    (..., n): a diagonal information and an information vector added to the fused ones
    (the GNSS error's shared prior, or the learned offset in its place, see
    :func:`blends.learning.offset.gnss_error_terms`).
    """
    dx_f, dx_b = np.asarray(dx_f, dtype=np.float64), np.asarray(dx_b, dtype=np.float64)
    n = dx_f.shape[-1]
    s_f, s_b, c = (pad_states(a, n) for a in (s_f, s_b, c))
    e_f, e_b = np.exp(-s_f), np.exp(-s_b)
    it_f = I_f * (e_f[..., :, None] * e_f[..., None, :])
    it_b = I_b * (e_b[..., :, None] * e_b[..., None, :])
    info = it_f + it_b
    rhs = it_f @ dx_f[..., None] + it_b @ dx_b[..., None]
    if info_add is not None:
        diag = np.broadcast_to(np.asarray(info_add, dtype=np.float64), info.shape[:-1])
        idx = np.arange(n)
        info[..., idx, idx] += diag
        rhs = rhs + np.asarray(vec_add, dtype=np.float64)[..., None]
    P_s = spd_inverse(info)
    dx_s = (P_s @ rhs)[..., 0] + c
    return dx_s, P_s


def to_state(x_ref: np.ndarray, dx_s: np.ndarray) -> np.ndarray:
    """Smoothed nominal states ``boxplus(x_ref, dx_s)`` (numpy float64)."""
    return boxplus(np.asarray(x_ref, dtype=np.float64), np.asarray(dx_s, dtype=np.float64))
