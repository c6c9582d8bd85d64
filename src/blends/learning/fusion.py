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
entries span 1e-10..1e12 (metres next to rad/s, or a diffuse P_b) accurate; a compiled
kernel of the navigation core does it.
"""

from __future__ import annotations

import numpy as np

from blends.navigation.engine import size_token
from blends.navigation.smoother_kernels import fusion_stack, spd_inverse_stack
from blends.navigation.state import boxplus

EIG_FLOOR = 1e-12  # relative eigenvalue floor for the correlation matrix of a covariance


def _jacobi(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(B, outer) with B = a * outer of unit diagonal, outer = 1 / (sigma_i sigma_j)."""
    inv_d = 1.0 / np.sqrt(np.diagonal(a, axis1=-2, axis2=-1))
    outer = inv_d[..., :, None] * inv_d[..., None, :]
    return a * outer, outer


def _spd_inverse_and_pivots(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """inv(A) of stacked (..., n, n) symmetric matrices (Jacobi-scaled Cholesky, see
    :func:`~blends.navigation.smoother_kernels.spd_inverse_stack`) and the squared pivots
    (..., n) of the scaled matrices: all > 0 when A is positive definite, else 0 and the
    inverse meaningless. A compiled loop: numpy's operations vectorized over the stack
    took 2.5-4x longer on 18000 matrices of 15 x 15 (0.59 s against 0.15-0.24 s, before
    the kernel's loops got a compile-time length)."""
    shape, n = a.shape, a.shape[-1]
    flat = np.ascontiguousarray(np.asarray(a, dtype=np.float64).reshape(-1, n, n))
    inv = np.empty_like(flat)  # a failed matrix's is replaced or refused by the caller
    pivots = np.empty(flat.shape[:2])
    spd_inverse_stack(flat, inv, pivots, size_token(n))
    return inv.reshape(shape), pivots.reshape(shape[:-1])


def spd_inverse(a: np.ndarray) -> np.ndarray:
    """Inverse of stacked symmetric positive definite matrices. Raises
    ``numpy.linalg.LinAlgError`` if a matrix is not positive definite."""
    inv, d = _spd_inverse_and_pivots(a)
    if not np.all(d > 0.0):
        raise np.linalg.LinAlgError("matrix is not positive definite")
    return inv


def information_from_covariance(P, eig_floor: float = EIG_FLOOR) -> np.ndarray:
    """Information matrices inv(P) of stacked covariances, float64, never exploding.

    P is first reduced to its correlation matrix R (P = S R S); R is inverted by
    Cholesky where that is well conditioned, otherwise by an eigendecomposition with the
    eigenvalues floored at ``eig_floor * max eigenvalue``. A diffuse P (sigma ~ 1e6)
    simply gives a tiny information; a numerically singular or slightly indefinite one
    gives a bounded information instead of a failure.
    """
    P = np.asarray(P, dtype=np.float64)
    inv, d = _spd_inverse_and_pivots(P)  # reads sym(P)
    # Pivots bound the smallest eigenvalue from above; well above the floor, Cholesky is exact.
    ok = np.all(d > 10.0 * eig_floor, axis=-1)
    if not ok.all():
        bad = P[~ok]
        r, outer = _jacobi(0.5 * (bad + np.swapaxes(bad, -1, -2)))
        w, v = np.linalg.eigh(r)
        w = np.maximum(w, eig_floor * w.max(axis=-1, keepdims=True))
        floored = (v / w[..., None, :]) @ np.swapaxes(v, -1, -2)
        inv[~ok] = 0.5 * (floored + np.swapaxes(floored, -1, -2)) * outer
    return inv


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
    one = (np.asarray(a)[None] for a in (s_f, s_b, c))  # a single member
    dx_s, P_s = ensemble_fusion(dx_f, I_f, dx_b, I_b, *one, info_add, vec_add)
    return dx_s[0], P_s


def ensemble_fusion(dx_f, I_f, dx_b, I_b, s_f, s_b, c, info_add=None, vec_add=None
                    ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`blends_fusion` of M members' network outputs on one base: s_f, s_b, c
    (M, ..., m), the rest as there. Returns (dx_s (M, ..., n), the members' mean P~_s
    (..., n, n)), in one pass over the information matrices."""
    dx_f, dx_b, I_f, I_b = (np.asarray(a, dtype=np.float64) for a in (dx_f, dx_b, I_f, I_b))
    n = dx_f.shape[-1]
    s_f, s_b, c = (pad_states(a, n) for a in (s_f, s_b, c))
    members = max(a.shape[0] for a in (s_f, s_b, c))
    info_add = np.zeros(n) if info_add is None else np.asarray(info_add, dtype=np.float64)
    vec_add = np.zeros(n) if vec_add is None else np.asarray(vec_add, dtype=np.float64)
    batch = np.broadcast_shapes(*(a.shape[:-1] for a in (dx_f, dx_b, info_add, vec_add)),
                                *(a.shape[1:-1] for a in (s_f, s_b, c)),
                                *(a.shape[:-2] for a in (I_f, I_b)))
    shape = batch + (n,)

    def flat(x, *tail):  # the stack as (K, *tail), contiguous, broadcast first
        return np.ascontiguousarray(np.broadcast_to(x, batch + tail).reshape((-1,) + tail))

    def flat_members(x):  # (M, K, n)
        return np.ascontiguousarray(np.broadcast_to(x, (members,) + shape).reshape(members, -1, n))

    k = int(np.prod(batch))
    dx_s = np.empty((members, k, n))
    P_s = np.empty((k, n, n))
    failed = fusion_stack(flat(dx_f, n), flat(I_f, n, n), flat(dx_b, n), flat(I_b, n, n),
                          flat_members(np.exp(-s_f)), flat_members(np.exp(-s_b)),
                          flat_members(c), flat(info_add, n), flat(vec_add, n), dx_s, P_s,
                          size_token(n))
    if failed:
        raise np.linalg.LinAlgError(f"fused information not positive definite at {failed} "
                                    "epochs")
    return dx_s.reshape((members,) + shape), P_s.reshape(shape + (n,))


def to_state(x_ref: np.ndarray, dx_s: np.ndarray) -> np.ndarray:
    """Smoothed nominal states ``boxplus(x_ref, dx_s)`` (numpy float64)."""
    return boxplus(np.asarray(x_ref, dtype=np.float64), np.asarray(dx_s, dtype=np.float64))
