"""Differentiable BLENDS fusion (seed paper, DESIGN §8), float64 torch.

With D = diag(exp(s)):

    P~_f = D_f P_f D_f          I~_f = inv(P~_f) = D_f^-1 I_f D_f^-1
    I~_b = D_b^-1 I_b D_b^-1    (I_b from P_b by a safe path, see below)
    P~_s = inv(I~_f + I~_b)     dx_s = P~_s (I~_f dx_f + I~_b dx_b) + c

For diagonal D the two expressions of I~_f are the same matrix, so :func:`blends_fusion`
takes the information matrices computed once per sample (data, no gradient needed) and
only rescales them by exp(-s) per step; :func:`blends_fusion_cov` is the literal path
(Cholesky of D_f P_f D_f) and is tested equal. With s = 0 and c = 0 both are the classical
two-filter smoother of DESIGN §5.

Every symmetric positive definite inverse goes through a Jacobi-scaled Cholesky
(``A = S B S`` with S = sqrt(diag A), B of unit diagonal), which keeps matrices whose
entries span 1e-10..1e12 (metres next to rad/s, or a diffuse P_b) accurate.
"""

from __future__ import annotations

import numpy as np
import torch

from blends.navigation.state import boxplus

EIG_FLOOR = 1e-12  # relative eigenvalue floor for the correlation matrix of a covariance


def _as_t(x) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x.to(torch.float64)
    return torch.as_tensor(np.asarray(x, dtype=np.float64))


def spd_inverse(a: torch.Tensor) -> torch.Tensor:
    """Inverse of stacked symmetric positive definite matrices (differentiable).

    Only the lower triangle is read. Raises ``torch.linalg.LinAlgError`` if a matrix is
    not positive definite.
    """
    inv_d = torch.rsqrt(torch.diagonal(a, dim1=-2, dim2=-1))
    outer = inv_d[..., :, None] * inv_d[..., None, :]
    chol = torch.linalg.cholesky(a * outer)
    return torch.cholesky_inverse(chol) * outer


def information_from_covariance(P, eig_floor: float = EIG_FLOOR) -> torch.Tensor:
    """Information matrices inv(P) of stacked covariances, float64, never exploding.

    P is first reduced to its correlation matrix R (P = S R S); R is inverted by
    Cholesky where that is well conditioned, otherwise by an eigendecomposition with the
    eigenvalues floored at ``eig_floor * max eigenvalue``. A diffuse P (sigma ~ 1e6)
    simply gives a tiny information; a numerically singular or slightly indefinite one
    gives a bounded information instead of a failure.
    """
    P = _as_t(P)
    P = 0.5 * (P + P.transpose(-1, -2))
    inv_d = torch.rsqrt(torch.diagonal(P, dim1=-2, dim2=-1))
    outer = inv_d[..., :, None] * inv_d[..., None, :]
    r = P * outer
    n = r.shape[-1]
    flat = r.reshape(-1, n, n)
    chol, info = torch.linalg.cholesky_ex(flat)
    pivots = torch.diagonal(chol, dim1=-2, dim2=-1)
    # Pivots bound the smallest eigenvalue from above; well above the floor, Cholesky is exact.
    ok = (info == 0) & torch.all(pivots**2 > 10.0 * eig_floor, dim=-1)
    if bool(ok.all()):
        inv = torch.cholesky_inverse(chol)
    else:
        inv = torch.empty_like(flat)
        if bool(ok.any()):
            inv[ok] = torch.cholesky_inverse(chol[ok])
        w, v = torch.linalg.eigh(flat[~ok])
        w = torch.clamp(w, min=eig_floor * w.amax(dim=-1, keepdim=True))
        bad = (v / w[..., None, :]) @ v.transpose(-1, -2)
        inv[~ok] = 0.5 * (bad + bad.transpose(-1, -2))
    return inv.reshape(r.shape) * outer


def blends_fusion(dx_f, I_f, dx_b, I_b, s_f, s_b, c, info_add=None, vec_add=None
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    """BLENDS fusion from information matrices; returns (dx_s, P~_s), float64.

    Shapes (..., n) for dx_f, dx_b and (..., n, n) for I_f, I_b; s_f, s_b, c (..., m) with
    m <= n act on the first m states (the 15 navigation states; the GNSS error states
    past them are neither scaled nor corrected). ``info_add`` (..., n) and ``vec_add``
    (..., n): a diagonal information and an information vector added to the fused ones
    (the GNSS error's shared prior, or the learned offset in its place, see
    :func:`blends.learning.offset.gnss_error_terms`).
    """
    dx_f, I_f, dx_b, I_b = _as_t(dx_f), _as_t(I_f), _as_t(dx_b), _as_t(I_b)
    s_f, s_b, c = (_pad(_as_t(a), dx_f.shape[-1]) for a in (s_f, s_b, c))
    e_f = torch.exp(-s_f)
    e_b = torch.exp(-s_b)
    it_f = I_f * (e_f[..., :, None] * e_f[..., None, :])
    it_b = I_b * (e_b[..., :, None] * e_b[..., None, :])
    info = it_f + it_b
    rhs = (it_f @ dx_f[..., None] + it_b @ dx_b[..., None])
    if info_add is not None:
        info = info + torch.diag_embed(_as_t(info_add).expand(info.shape[:-1]))
        rhs = rhs + _as_t(vec_add)[..., None]
    P_s = spd_inverse(info)
    dx_s = (P_s @ rhs)[..., 0] + c
    return dx_s, P_s


def _pad(a: torch.Tensor, n: int) -> torch.Tensor:
    """(..., m) zero-padded to (..., n)."""
    if a.shape[-1] == n:
        return a
    return torch.cat([a, a.new_zeros(a.shape[:-1] + (n - a.shape[-1],))], dim=-1)


def blends_fusion_cov(dx_f, P_f, dx_b, P_b, s_f, s_b, c) -> tuple[torch.Tensor, torch.Tensor]:
    """The literal path: I~_f = inv(D_f P_f D_f) by Cholesky, I~_b = D_b^-1 I_b D_b^-1."""
    P_f, s_f, s_b = _as_t(P_f), _as_t(s_f), _as_t(s_b)
    d_f = torch.exp(s_f)
    it_f = spd_inverse(P_f * (d_f[..., :, None] * d_f[..., None, :]))
    zeros = torch.zeros_like(s_f)
    # it_f already carries D_f, so the scaled fusion runs with s_f = 0.
    return blends_fusion(dx_f, it_f, dx_b, information_from_covariance(P_b), zeros, s_b, c)


def to_state(x_ref: np.ndarray, dx_s: np.ndarray) -> np.ndarray:
    """Smoothed nominal states ``boxplus(x_ref, dx_s)`` (numpy float64)."""
    return boxplus(np.asarray(x_ref, dtype=np.float64), np.asarray(dx_s, dtype=np.float64))
