"""Linear-Gaussian reference machinery: the oracle the smoothers are proven against.

Model, for record epochs k = 0..K-1::

    x_{k+1} = F_k x_k + w_k,   w_k ~ N(0, Q_k)      (F, Q: K-1 transitions)
    z_k     = H_k x_k + v_k,   v_k ~ N(0, R_k)      only where mask[k]

The filters here produce :class:`~blends.navigation.records.FilterRecords` in the same
conventions as the INS filters, with ``boxplus = numpy.add`` and ``boxminus =
numpy.subtract``: nominal and error states are both n-vectors. The records are
closed-loop style (the estimates live in ``x_prior``/``x_post``, ``dx_* = 0``).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.linalg as sla

from blends.navigation.records import FilterRecords, Trajectory
from blends.navigation.smoothers import InformationRecords, spd_cholesky


@dataclasses.dataclass
class LinearModel:
    """A time-varying linear-Gaussian model sampled at the record epochs.

    t (K,), F (K-1, n, n) transition k -> k+1, Q (K-1, n, n), H (K, m, n), R (K, m, m).
    """

    t: np.ndarray
    F: np.ndarray
    Q: np.ndarray
    H: np.ndarray
    R: np.ndarray

    def __post_init__(self) -> None:
        self.t = np.asarray(self.t, dtype=float)
        self.F = np.asarray(self.F, dtype=float)
        self.Q = np.asarray(self.Q, dtype=float)
        self.H = np.asarray(self.H, dtype=float)
        self.R = np.asarray(self.R, dtype=float)
        k, n, m = self.t.size, self.F.shape[-1], self.H.shape[-2]
        expected = {
            "F": (k - 1, n, n), "Q": (k - 1, n, n), "H": (k, m, n), "R": (k, m, m),
        }
        for name, shape in expected.items():
            if getattr(self, name).shape != shape:
                raise ValueError(f"LinearModel.{name} has shape {getattr(self, name).shape}, "
                                 f"expected {shape}")

    @property
    def n(self) -> int:
        return self.F.shape[-1]

    @property
    def m(self) -> int:
        return self.H.shape[-2]

    def __len__(self) -> int:
        return self.t.size


def discretize(a: np.ndarray, qc: np.ndarray, dt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact (Van Loan) discretization of dx/dt = A x + w, E[w w^T] = Qc delta(t).

    a (K, n, n), qc (K, n, n), dt (K,) -> F = expm(A dt), Q = int_0^dt e^{As} Qc e^{A^T s} ds.
    """
    a = np.asarray(a, dtype=float)
    qc = np.asarray(qc, dtype=float)
    dt = np.asarray(dt, dtype=float)
    n = a.shape[-1]
    big = np.zeros(a.shape[:-2] + (2 * n, 2 * n))
    big[..., :n, :n] = -a
    big[..., :n, n:] = qc
    big[..., n:, n:] = np.swapaxes(a, -1, -2)
    e = sla.expm(big * dt[..., None, None])
    f = np.swapaxes(e[..., n:, n:], -1, -2)
    q = f @ e[..., :n, n:]
    return f, 0.5 * (q + np.swapaxes(q, -1, -2))


def random_model(
    rng: np.random.Generator,
    n_epochs: int = 80,
    dt: float = 0.2,
    gap: tuple[int, int] | None = (30, 45),
) -> tuple[LinearModel, np.ndarray]:
    """A small INS-like model: 2-D position/velocity and an acceleration bias b (5 states).

    x = [p_n, v_n, p_e, v_e, b]; the bias drives the velocities along a time-varying
    heading (so F is time-varying and b becomes observable only through motion), a random
    walk on b, white acceleration noise, irregular intervals around ``dt``; z = positions.
    Returns the model and the measurement mask (False inside ``gap`` = [start, stop) and at
    a few random epochs).
    """
    dts = dt * rng.uniform(0.8, 1.2, n_epochs - 1)
    t = np.concatenate([[0.0], np.cumsum(dts)])
    heading = 0.3 * t[:-1] + rng.uniform(-np.pi, np.pi)
    a = np.zeros((n_epochs - 1, 5, 5))
    a[:, 0, 1] = 1.0
    a[:, 2, 3] = 1.0
    a[:, 1, 4] = -np.cos(heading)
    a[:, 3, 4] = -np.sin(heading)
    qc = np.zeros((n_epochs - 1, 5, 5))
    qc[:, 1, 1] = qc[:, 3, 3] = 0.05**2
    qc[:, 4, 4] = 0.01**2
    f, q = discretize(a, qc, dts)
    h = np.zeros((n_epochs, 2, 5))
    h[:, 0, 0] = h[:, 1, 2] = 1.0
    sig = rng.uniform(0.3, 0.6, (n_epochs, 2))
    r = np.zeros((n_epochs, 2, 2))
    r[:, 0, 0], r[:, 1, 1] = sig[:, 0] ** 2, sig[:, 1] ** 2
    mask = rng.uniform(size=n_epochs) > 0.1
    if gap is not None:
        mask[gap[0]:gap[1]] = False
    return LinearModel(t, f, q, h, r), mask


def simulate(model: LinearModel, rng: np.random.Generator, x0: np.ndarray,
             P0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Draw a true state sequence (K, n) and measurements (K, m) from the model."""
    n_ep, n = len(model), model.n
    x = np.empty((n_ep, n))
    x[0] = rng.multivariate_normal(x0, P0)
    for k in range(n_ep - 1):
        x[k + 1] = model.F[k] @ x[k] + rng.multivariate_normal(np.zeros(n), model.Q[k])
    noise = np.stack([rng.multivariate_normal(np.zeros(model.m), r) for r in model.R])
    z = (model.H @ x[..., None])[..., 0] + noise
    return x, z


def _check_inputs(model: LinearModel, z: np.ndarray, mask: np.ndarray):
    z = np.asarray(z, dtype=float)
    mask = np.asarray(mask, dtype=bool)
    if z.shape != (len(model), model.m) or mask.shape != (len(model),):
        raise ValueError(f"z must be ({len(model)}, {model.m}) and mask ({len(model)},), got "
                         f"{z.shape} and {mask.shape}")
    # Values at epochs without a measurement are never read; zero them so NaN cannot leak.
    return np.where(mask[:, None], z, 0.0), mask


def _joseph_update(x, P, z, H, R):
    """Kalman update in Joseph form; returns x+, P+, innovation, S."""
    S = H @ P @ H.T + R
    cs = sla.cho_factor(S, lower=True)
    gain = sla.cho_solve(cs, H @ P).T
    innov = z - H @ x
    a = np.eye(P.shape[0]) - gain @ H
    P_new = a @ P @ a.T + gain @ R @ gain.T
    return x + gain @ innov, 0.5 * (P_new + P_new.T), innov, S


def _empty_records(n_ep: int, n: int, m: int, direction: int) -> dict:
    return dict(
        t=None,
        x_prior=np.zeros((n_ep, n)), dx_prior=np.zeros((n_ep, n)),
        P_prior=np.zeros((n_ep, n, n)),
        x_post=np.zeros((n_ep, n)), dx_post=np.zeros((n_ep, n)),
        P_post=np.zeros((n_ep, n, n)),
        Phi=np.tile(np.eye(n), (n_ep, 1, 1)), Qd=np.zeros((n_ep, n, n)),
        correction=np.zeros((n_ep, n)),
        innovation=np.full((n_ep, m), np.nan), S=np.full((n_ep, m, m), np.nan),
        has_fix=np.zeros(n_ep, bool), rejected=np.zeros(n_ep, bool), direction=direction,
    )


def _record_and_update(rec: dict, k: int, x, P, z, mask, model: LinearModel):
    """Store the prior at k, apply z_k if present (Joseph), store the posterior."""
    rec["x_prior"][k], rec["P_prior"][k] = x, P
    if mask[k]:
        x_new, P, innov, S = _joseph_update(x, P, z[k], model.H[k], model.R[k])
        rec["correction"][k] = x_new - x
        rec["innovation"][k], rec["S"][k] = innov, S
        x = x_new
    rec["x_post"][k], rec["P_post"][k] = x, P
    return x, P


def kalman_forward(model: LinearModel, z: np.ndarray, mask: np.ndarray, x0: np.ndarray,
                   P0: np.ndarray) -> FilterRecords:
    """Forward Kalman filter (Joseph update), prior (x0, P0) at epoch 0, records at every epoch.

    ``Phi[k] = F_{k-1}``, ``Qd[k] = Q_{k-1}`` (transition k-1 -> k), identity/zero at k = 0.
    """
    z, mask = _check_inputs(model, z, mask)
    n_ep, n = len(model), model.n
    rec = _empty_records(n_ep, n, model.m, +1)
    rec["t"] = model.t.copy()
    rec["Phi"][1:] = model.F
    rec["Qd"][1:] = model.Q
    rec["has_fix"] = mask.copy()
    x = np.asarray(x0, dtype=float).copy()
    P = np.asarray(P0, dtype=float).copy()
    for k in range(n_ep):
        if k > 0:
            x = model.F[k - 1] @ x
            P = model.F[k - 1] @ P @ model.F[k - 1].T + model.Q[k - 1]
            P = 0.5 * (P + P.T)
        x, P = _record_and_update(rec, k, x, P, z, mask, model)
    return FilterRecords(**rec)


def covariance_backward(model: LinearModel, z: np.ndarray, mask: np.ndarray, P_N: np.ndarray,
                        x_N: np.ndarray | None = None) -> FilterRecords:
    """Backward Kalman filter in covariance form from the prior (x_N, P_N) at the last epoch.

    Runs the inverted model ``x_k = F_k^-1 (x_{k+1} - w_k)``:
    ``P_k = F_k^-1 (P_{k+1} + Q_k) F_k^-T``. Records in increasing time, the prior at k taken
    before the update with z_k; ``Phi[k] = F_k^-1`` (k+1 -> k), identity at the last epoch.
    """
    z, mask = _check_inputs(model, z, mask)
    n_ep, n = len(model), model.n
    rec = _empty_records(n_ep, n, model.m, -1)
    rec["t"] = model.t.copy()
    f_inv = np.linalg.inv(model.F)
    rec["Phi"][:-1] = f_inv
    rec["Qd"][:-1] = f_inv @ model.Q @ np.swapaxes(f_inv, -1, -2)
    rec["has_fix"] = mask.copy()
    x = np.zeros(n) if x_N is None else np.asarray(x_N, dtype=float).copy()
    P = np.asarray(P_N, dtype=float).copy()
    for k in range(n_ep - 1, -1, -1):
        if k < n_ep - 1:
            x = f_inv[k] @ x
            P = rec["Phi"][k] @ (P + model.Q[k]) @ rec["Phi"][k].T
            P = 0.5 * (P + P.T)
        x, P = _record_and_update(rec, k, x, P, z, mask, model)
    return FilterRecords(**rec)


def _noise_factor(q: np.ndarray) -> np.ndarray:
    """G with G G^T = Q for stacked PSD Q (singular Q allowed): scaled eigenvectors."""
    lam, vec = np.linalg.eigh(0.5 * (q + np.swapaxes(q, -1, -2)))
    return vec * np.sqrt(np.clip(lam, 0.0, None))[..., None, :]


def _covariance_view(info: np.ndarray, y: np.ndarray, rcond: float = 1e-13):
    """Mean and covariance of an information pair where it is invertible, NaN elsewhere."""
    try:
        chol = np.linalg.cholesky(0.5 * (info + info.T))
    except np.linalg.LinAlgError:
        return None
    d = np.diag(chol)
    if d.min() ** 2 <= rcond * d.max() ** 2:
        return None
    P = sla.cho_solve((chol, True), np.eye(info.shape[0]))
    return sla.cho_solve((chol, True), y), 0.5 * (P + P.T)


def information_backward(model: LinearModel, z: np.ndarray, mask: np.ndarray,
                         I_N: np.ndarray | None = None,
                         y_N: np.ndarray | None = None) -> InformationRecords:
    """Backward information filter; by default NO prior information (I = 0) at the last epoch.

    Information prediction from k+1 to k through the inverted model without ever inverting
    the (possibly singular) information I: with Q_k = G G^T and M = 1 + G^T I G,
    ``I' = I - I G M^-1 G^T I``, ``y' = y - I G M^-1 G^T y``, then ``I_k = F^T I' F``,
    ``y_k = F^T y'`` (this is ``I_k = F^T (I^-1 + Q)^-1 F``). Update:
    ``I += H^T R^-1 H``, ``y += H^T R^-1 z``. The information refers to the nominal
    ``x = 0`` (so ``y = I x``); records' ``dx_*``/``P_*`` are NaN where I is singular.
    """
    z, mask = _check_inputs(model, z, mask)
    n_ep, n, m = len(model), model.n, model.m
    info = np.zeros((n, n)) if I_N is None else np.asarray(I_N, dtype=float).copy()
    y = np.zeros(n) if y_N is None else np.asarray(y_N, dtype=float).copy()
    out = {name: np.zeros((n_ep, n, n)) for name in ("I_prior", "I_post")}
    out.update({name: np.zeros((n_ep, n)) for name in ("y_prior", "y_post")})
    rec = _empty_records(n_ep, n, m, -1)
    rec["t"] = model.t.copy()
    f_inv = np.linalg.inv(model.F)
    rec["Phi"][:-1] = f_inv
    rec["Qd"][:-1] = f_inv @ model.Q @ np.swapaxes(f_inv, -1, -2)
    rec["has_fix"] = mask.copy()
    g_all = _noise_factor(model.Q)
    r_chol = np.linalg.cholesky(model.R)
    for k in range(n_ep - 1, -1, -1):
        if k < n_ep - 1:
            g = g_all[k]
            ig = info @ g
            mfac = sla.cho_factor(np.eye(g.shape[1]) + g.T @ ig, lower=True)
            j = sla.cho_solve(mfac, ig.T).T  # I G M^-1
            info_p = info - j @ ig.T
            y_p = y - j @ (g.T @ y)
            f = model.F[k]
            info = f.T @ info_p @ f
            info = 0.5 * (info + info.T)
            y = f.T @ y_p
        out["I_prior"][k], out["y_prior"][k] = info, y
        view_prior = _covariance_view(info, y)
        if mask[k]:
            # H^T R^-1 H through the whitened measurement matrix
            hw = sla.solve_triangular(r_chol[k], model.H[k], lower=True)
            zw = sla.solve_triangular(r_chol[k], z[k], lower=True)
            info = info + hw.T @ hw
            y = y + hw.T @ zw
            if view_prior is not None:
                xp, Pp = view_prior
                innov = z[k] - model.H[k] @ xp
                rec["innovation"][k] = innov
                rec["S"][k] = model.H[k] @ Pp @ model.H[k].T + model.R[k]
        out["I_post"][k], out["y_post"][k] = info, y
        view_post = _covariance_view(info, y)
        for tag, view in (("prior", view_prior), ("post", view_post)):
            if view is None:
                rec[f"dx_{tag}"][k] = np.nan
                rec[f"P_{tag}"][k] = np.nan
            else:
                rec[f"dx_{tag}"][k], rec[f"P_{tag}"][k] = view
        rec["correction"][k] = rec["dx_post"][k] - rec["dx_prior"][k] if mask[k] else 0.0
    return InformationRecords(FilterRecords(**rec), **out)


def batch_least_squares(model: LinearModel, z: np.ndarray, mask: np.ndarray, x0: np.ndarray,
                        P0: np.ndarray) -> Trajectory:
    """The whole problem as one weighted least squares over x_0..x_{K-1} (dense, small sizes).

    Whitened residuals: prior ``L0^-1 (x_0 - x0)``, dynamics ``Lq_k^-1 (x_{k+1} - F_k x_k)``
    (Q_k must be positive definite), measurements ``Lr_k^-1 (z_k - H_k x_k)`` where
    ``mask[k]``; L = lower Cholesky factors. Solved by QR of the stacked system (its
    conditioning, not the squared one of the normal equations); the marginal covariances
    are the diagonal blocks of ``inv(A^T A) = Rf^-1 Rf^-T``. Returns Trajectory("batch_ls").
    """
    z, mask = _check_inputs(model, z, mask)
    n_ep, n, m = len(model), model.n, model.m
    lq = spd_cholesky(model.Q, "process noise Q")
    lr = spd_cholesky(model.R, "measurement noise R")
    l0 = spd_cholesky(np.asarray(P0, dtype=float), "prior covariance P0")
    wf = sla.solve_triangular(lq, model.F, lower=True)  # Lq^-1 F_k
    wi = sla.solve_triangular(lq, np.broadcast_to(np.eye(n), lq.shape), lower=True)
    wh = sla.solve_triangular(lr, model.H, lower=True)
    wz = sla.solve_triangular(lr, z[..., None], lower=True)[..., 0]
    meas = np.flatnonzero(mask)

    rows = n + (n_ep - 1) * n + meas.size * m
    a = np.zeros((rows, n_ep, n))
    b = np.zeros(rows)
    a[:n, 0] = sla.solve_triangular(l0, np.eye(n), lower=True)
    b[:n] = sla.solve_triangular(l0, np.asarray(x0, dtype=float), lower=True)
    dyn = a[n:n + (n_ep - 1) * n].reshape(n_ep - 1, n, n_ep, n)
    ks = np.arange(n_ep - 1)
    dyn[ks, :, ks, :] = -wf
    dyn[ks, :, ks + 1, :] = wi
    mrows = a[n + (n_ep - 1) * n:].reshape(meas.size, m, n_ep, n)
    mrows[np.arange(meas.size), :, meas, :] = wh[meas]
    b[n + (n_ep - 1) * n:] = wz[meas].reshape(-1)

    qf, rf = np.linalg.qr(a.reshape(rows, n_ep * n))
    x = sla.solve_triangular(rf, qf.T @ b).reshape(n_ep, n)
    rinv = sla.solve_triangular(rf, np.eye(n_ep * n))
    cov = (rinv @ rinv.T).reshape(n_ep, n, n_ep, n)
    ar = np.arange(n_ep)
    P = cov[ar, :, ar, :]
    return Trajectory("batch_ls", model.t.copy(), x, 0.5 * (P + np.swapaxes(P, -1, -2)))
