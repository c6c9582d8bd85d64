"""The BLENDS fusion of :mod:`blends.learning.fusion`, differentiable, in float64 torch:
what training optimizes through. Inference runs the numpy one; the two are tested equal.
The information matrices are data (no gradient) and come from
:func:`blends.learning.fusion.information_from_covariance`.
"""

from __future__ import annotations

import numpy as np
import torch

from blends.learning.fusion import information_from_covariance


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


def blends_fusion(dx_f, I_f, dx_b, I_b, s_f, s_b, c, info_add=None, vec_add=None
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`blends.learning.fusion.blends_fusion` in torch, differentiable for training
    (same arguments, shapes and meaning); returns (dx_s, P~_s), float64 tensors."""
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
    I_b = torch.as_tensor(information_from_covariance(P_b))
    return blends_fusion(dx_f, it_f, dx_b, I_b, zeros, s_b, c)
