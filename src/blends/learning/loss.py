"""The Bayesian-consistent loss (seed paper) with an optional Gaussian NLL, and NEES.

Per epoch, against the label error state d (only dp, dv, psi of d are used):

    Lp = ||d_p - dx_p||^2,   Lv = ||d_v - dx_v||^2,
    LR = ||Log(Exp(d_psi) Exp(psi_s)^T)||^2,   Lc = Tr(P~_s)  (all 15 states, as the paper)
    Lnll = 0.5 (e^T P9^-1 e + ln det P9),  e = [d_p - dx_p, d_v - dx_v, Log(...)],
           P9 the position/velocity/attitude block of P~_s (constant ln 2pi dropped)

    L = mean over epochs (and flights) of lp Lp + lv Lv + lr LR + lc Lc + lnll Lnll.

Training divides Lp, Lv, LR (and the trace, block by block) by the label variances
(:class:`LossScales`), so the terms are in comparable units. The NLL is scale-free in its
gradient: for errors e ~ N(0, C) its expectation over a scalar inflation a of P = a C is
minimal at a = 1, so it pulls P towards the actual error covariance and never inflates it
(tests/learning/test_blends_loss.py checks this); the trace term pulls P down only.

The trace term alone rewards shrinking both covariances; the NLL term ties P~_s to the
actual errors. NEES is reported so that consistency is measured, not assumed.
SO(3) maps are done with unit quaternions, with series near zero so that values and
gradients stay finite at a zero rotation.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from blends.config import BlendsConfig
from blends.navigation.rotation import quat_from_rotvec, quat_multiply, quat_to_rotvec
from blends.navigation.state import DP, DV, PSI

_SERIES = 1e-6  # squared angle [rad^2] below which series expansions are used


def quat_from_rotvec_t(rv: torch.Tensor) -> torch.Tensor:
    """Unit quaternion (w, x, y, z) of Exp(rv), stacked; smooth at rv = 0."""
    th2 = (rv * rv).sum(-1, keepdim=True)
    small = th2 < _SERIES
    th = torch.sqrt(torch.where(small, torch.ones_like(th2), th2))
    w = torch.where(small, 1.0 - th2 / 8.0 + th2 * th2 / 384.0, torch.cos(0.5 * th))
    k = torch.where(small, 0.5 - th2 / 48.0 + th2 * th2 / 3840.0, torch.sin(0.5 * th) / th)
    return torch.cat([w, k * rv], dim=-1)


def quat_multiply_t(p: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """Hamilton product p * q."""
    pw, px, py, pz = p.unbind(-1)
    qw, qx, qy, qz = q.unbind(-1)
    return torch.stack(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ],
        dim=-1,
    )


def _relative_quat(psi_a: torch.Tensor, psi_b: torch.Tensor) -> torch.Tensor:
    """Quaternion of Exp(psi_a) Exp(psi_b)^T, sign chosen with w >= 0 (shortest)."""
    qb = quat_from_rotvec_t(psi_b)
    qb_conj = torch.cat([qb[..., :1], -qb[..., 1:]], dim=-1)
    q = quat_multiply_t(quat_from_rotvec_t(psi_a), qb_conj)
    return torch.where(q[..., :1] < 0.0, -q, q)


def rotation_error_vec_t(psi_a: torch.Tensor, psi_b: torch.Tensor) -> torch.Tensor:
    """Log(Exp(psi_a) Exp(psi_b)^T) as a rotation vector, stacked."""
    q = _relative_quat(psi_a, psi_b)
    w, v = q[..., :1], q[..., 1:]
    n2 = (v * v).sum(-1, keepdim=True)
    small = n2 < _SERIES
    n = torch.sqrt(torch.where(small, torch.ones_like(n2), n2))
    w_safe = torch.where(small, w, torch.ones_like(w))
    # 2 atan(n / w) / n  ->  2/w (1 - n^2 / (3 w^2)) near zero.
    scale = torch.where(
        small,
        2.0 / w_safe * (1.0 - n2 / (3.0 * w_safe * w_safe)),
        2.0 * torch.atan2(n, w) / n,
    )
    return scale * v


def rotation_error_sq_t(psi_a: torch.Tensor, psi_b: torch.Tensor) -> torch.Tensor:
    """||Log(Exp(psi_a) Exp(psi_b)^T)||^2 (rad^2), stacked."""
    q = _relative_quat(psi_a, psi_b)
    w, v = q[..., 0], q[..., 1:]
    n2 = (v * v).sum(-1)
    small = n2 < _SERIES
    w_safe = torch.where(small, w, torch.ones_like(w))
    x2 = n2 / (w_safe * w_safe)
    n = torch.sqrt(torch.where(small, torch.ones_like(n2), n2))
    # (2 atan x)^2 = 4 (x^2 - 2 x^4 / 3 + ...), x = n / w: no square root at zero.
    return torch.where(small, 4.0 * (x2 - 2.0 * x2 * x2 / 3.0), (2.0 * torch.atan2(n, w)) ** 2)


def nav_error_t(d_label: torch.Tensor, dx_s: torch.Tensor) -> torch.Tensor:
    """(..., 9) navigation error label - estimate: dp, dv, and the rotation vector."""
    return torch.cat(
        [
            d_label[..., DP] - dx_s[..., DP],
            d_label[..., DV] - dx_s[..., DV],
            rotation_error_vec_t(d_label[..., PSI], dx_s[..., PSI]),
        ],
        dim=-1,
    )


def gaussian_nll_t(err: torch.Tensor, P: torch.Tensor) -> torch.Tensor:
    """0.5 (e^T P^-1 e + ln det P) per epoch, by a Jacobi-scaled Cholesky of P."""
    d = torch.sqrt(torch.diagonal(P, dim1=-2, dim2=-1))
    b = P / (d[..., :, None] * d[..., None, :])
    chol = torch.linalg.cholesky(0.5 * (b + b.transpose(-1, -2)))
    z = torch.linalg.solve_triangular(chol, (err / d)[..., None], upper=False)[..., 0]
    logdet = 2.0 * torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)).sum(-1)
    logdet = logdet + 2.0 * torch.log(d).sum(-1)
    return 0.5 * ((z * z).sum(-1) + logdet)


def loss_terms(d_label: torch.Tensor, dx_s: torch.Tensor, P_s: torch.Tensor | None) -> dict:
    """Per-epoch loss terms (each shaped like the leading dims of dx_s); without P_s only
    the three error terms."""
    lp = ((d_label[..., DP] - dx_s[..., DP]) ** 2).sum(-1)
    lv = ((d_label[..., DV] - dx_s[..., DV]) ** 2).sum(-1)
    lr = rotation_error_sq_t(d_label[..., PSI], dx_s[..., PSI])
    if P_s is None:
        return {"Lp": lp, "Lv": lv, "LR": lr}
    lc = torch.diagonal(P_s, dim1=-2, dim2=-1).sum(-1)
    nll = gaussian_nll_t(nav_error_t(d_label, dx_s), P_s[..., :9, :9])
    return {"Lp": lp, "Lv": lv, "LR": lr, "Lc": lc, "Lnll": nll}


@dataclasses.dataclass(frozen=True)
class LossScales:
    """Label variances per block [m^2, (m/s)^2, rad^2]: the mean square of the label
    error state (label minus the forward filter, i.e. the forward filter's error) over the
    training samples. Dividing each term by its block's scale puts position, velocity and
    attitude in one unit (1 = the forward filter's own error) so that the lambdas weigh
    what they say, whatever the sensors' error sizes; the trace term is normalized block
    by block the same way (bias blocks carry no label and are left out).
    """

    p: float = 1.0
    v: float = 1.0
    r: float = 1.0

    # Floors keep a label identical to the forward filter from dividing by zero.
    FLOORS = (1e-4, 1e-6, 1e-10)

    @classmethod
    def fit(cls, d_label: torch.Tensor) -> LossScales:
        t = loss_terms(d_label, torch.zeros_like(d_label), None)
        fl = cls.FLOORS
        return cls(*(max(float(t[k].mean()), f) for k, f in zip(("Lp", "Lv", "LR"), fl,
                                                                   strict=True)))

    def to_dict(self) -> dict:
        return {"p": self.p, "v": self.v, "r": self.r}


def bcl_loss(
    d_label: torch.Tensor, dx_s: torch.Tensor, P_s: torch.Tensor, config: BlendsConfig,
    scales: LossScales | None = None,
) -> tuple[torch.Tensor, dict]:
    """Total loss (mean over all leading dims) and the mean of each term (floats).

    Without ``scales`` the terms are in SI units, as the seed paper writes them.
    """
    terms = loss_terms(d_label, dx_s, P_s)
    if scales is not None:
        diag = torch.diagonal(P_s, dim1=-2, dim2=-1)
        terms = dict(terms, Lp=terms["Lp"] / scales.p, Lv=terms["Lv"] / scales.v,
                     LR=terms["LR"] / scales.r,
                     Lc=(diag[..., DP].sum(-1) / scales.p + diag[..., DV].sum(-1) / scales.v
                         + diag[..., PSI].sum(-1) / scales.r))
    total = (
        config.lambda_p * terms["Lp"]
        + config.lambda_v * terms["Lv"]
        + config.lambda_r * terms["LR"]
        + config.lambda_c * terms["Lc"]
    )
    if config.lambda_nll != 0.0:
        total = total + config.lambda_nll * terms["Lnll"]
    parts = {k: float(v.detach().mean()) for k, v in terms.items()}
    return total.mean(), parts


def rotation_error_vec(psi_a: np.ndarray, psi_b: np.ndarray) -> np.ndarray:
    """numpy Log(Exp(psi_a) Exp(psi_b)^T)."""
    qb = quat_from_rotvec(psi_b) * np.array([1.0, -1.0, -1.0, -1.0])
    return quat_to_rotvec(quat_multiply(quat_from_rotvec(psi_a), qb))


def nees(d_label: np.ndarray, dx_s: np.ndarray, P_s: np.ndarray) -> dict:
    """Per-epoch NEES of the position (3 dof) and of the 9 navigation states.

    Error = label - estimate (the label stands in for the truth). A consistent estimator
    gives means near 3 and 9.
    """
    e_p = d_label[..., DP] - dx_s[..., DP]
    e9 = np.concatenate(
        [e_p, d_label[..., DV] - dx_s[..., DV], rotation_error_vec(d_label[..., PSI],
                                                                     dx_s[..., PSI])],
        axis=-1,
    )

    def _quad(e, P):
        return np.einsum("...i,...i->...", e, np.linalg.solve(P, e[..., None])[..., 0])

    return {"position": _quad(e_p, P_s[..., :3, :3]), "nav9": _quad(e9, P_s[..., :9, :9])}
