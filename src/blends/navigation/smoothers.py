"""Smoothers over filter records: two-filter fusion (TFS), Rauch-Tung-Striebel (RTSS), resampling.

Every function is generic over the state space: the nominal state and the error state are
whatever the arrays hold (16/15 for the INS, n/n for a plain linear model), and states are
only composed through the ``boxplus``/``boxminus`` pair passed in (default: the INS pair of
:mod:`blends.navigation.state`; ``numpy.add``/``numpy.subtract`` for a vector space).

Conventions (see :mod:`blends.navigation.records`): records are stored in increasing time for
both filters; the estimate at k is ``boxplus(x, dx)`` with covariance P of the error about the
nominal ``x``; ``forward.Phi[k]`` is the transition from record k-1 to k.

All linear algebra goes through Cholesky factors and triangular solves; nothing singular is
ever inverted (DESIGN section 5).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

from blends.navigation import state
from blends.navigation.engine import size_token
from blends.navigation.records import FilterRecords, Trajectory
from blends.navigation.rotation import (
    quat_from_rotvec,
    quat_multiply,
    quat_normalize,
    quat_to_rotvec,
)
from blends.navigation.smoother_kernels import rtss_kernel, tfs_kernel
from blends.navigation.state import boxplus as boxplus_ins

Boxplus = Callable[[np.ndarray, np.ndarray], np.ndarray]
Boxminus = Callable[[np.ndarray, np.ndarray], np.ndarray]

# Epoch times of the two filters must agree to this [s] (both come from the same IMU clock).
TIME_TOLERANCE = 1e-6


@dataclasses.dataclass
class InformationRecords:
    """A (backward) filter pass in information form, at the record epochs.

    records   FilterRecords with the covariance-form view: ``x_prior``/``x_post`` are the
              nominal states the information refers to; ``dx_*`` and ``P_*`` are the error
              mean and covariance where the information is invertible, NaN elsewhere.
    I_prior   (K, n, n) information matrix of the prior error about ``records.x_prior``
              (may be singular, exactly zero at the start of a backward pass).
    y_prior   (K, n)    information vector: ``I_prior @ dx_prior`` wherever that is defined.
    I_post, y_post      the same after the update at k.

    :func:`tfs` and :func:`two_filter_fusion` use ``I_prior``/``y_prior`` directly, so a
    singular information never needs a mean or a covariance.
    """

    records: FilterRecords
    I_prior: np.ndarray
    y_prior: np.ndarray
    I_post: np.ndarray
    y_post: np.ndarray

    @property
    def t(self) -> np.ndarray:
        return self.records.t

    @property
    def direction(self) -> int:
        return self.records.direction

    def __len__(self) -> int:
        return len(self.records)


# --------------------------------------------------------------------------------------------
# Batched SPD helpers (leading dimensions are epochs)


def _sym(a: np.ndarray) -> np.ndarray:
    return 0.5 * (a + np.swapaxes(a, -1, -2))


def spd_cholesky(a: np.ndarray, what: str = "matrix") -> np.ndarray:
    """Lower Cholesky factors of stacked SPD matrices (symmetrized first), or a ValueError
    naming the epochs where the matrix is not finite or not positive definite."""
    a = _sym(np.asarray(a, dtype=float))
    flat = a.reshape((-1,) + a.shape[-2:])
    finite = np.isfinite(flat).all(axis=(-1, -2))
    try:
        if not finite.all():  # LAPACK would return NaN factors without complaint
            raise np.linalg.LinAlgError
        return np.linalg.cholesky(a)
    except np.linalg.LinAlgError:
        bad = []
        for i, m in enumerate(flat):
            try:
                if not finite[i]:
                    raise np.linalg.LinAlgError
                np.linalg.cholesky(m)
            except np.linalg.LinAlgError:
                bad.append(i)
        raise ValueError(
            f"{what} is not positive definite at epoch(s) {bad[:10]}"
            f"{' ...' if len(bad) > 10 else ''} (of {len(flat)})"
        ) from None


def _tri_solve(chol: np.ndarray, b: np.ndarray, trans: bool = False) -> np.ndarray:
    """Solve L X = B (or L^T X = B) by substitution, vectorized over the stacked epochs.

    The same arithmetic as LAPACK's triangular solve, but one numpy call per row instead of
    one Python-level LAPACK call per epoch (SciPy's batched solve_triangular loops).
    """
    chol = np.asarray(chol, dtype=float)
    n = chol.shape[-1]
    shape = np.broadcast_shapes(chol.shape[:-2], b.shape[:-2]) + b.shape[-2:]
    x = np.zeros(shape)
    b = np.broadcast_to(b, shape)
    lt = np.swapaxes(chol, -1, -2) if trans else chol  # solve with U = L^T from the bottom
    rows = range(n - 1, -1, -1) if trans else range(n)
    for i in rows:
        if trans:
            acc = lt[..., i:i + 1, i + 1:] @ x[..., i + 1:, :]
        else:
            acc = lt[..., i:i + 1, :i] @ x[..., :i, :]
        x[..., i, :] = (b[..., i, :] - acc[..., 0, :]) / chol[..., i, i, None]
    return x


def _tri_inv(chol: np.ndarray) -> np.ndarray:
    """inv(L) of stacked lower-triangular factors."""
    return _tri_solve(chol, np.broadcast_to(np.eye(chol.shape[-1]), chol.shape))


def _spd_inverse_from_chol(chol: np.ndarray) -> np.ndarray:
    """inv(L L^T) = L^-T L^-1, symmetric by construction."""
    linv = _tri_inv(chol)
    return _sym(np.swapaxes(linv, -1, -2) @ linv)


def _cho_solve_vec(chol: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Solve (L L^T) x = b for stacked vectors b (..., n)."""
    return _cho_solve_mat(chol, np.asarray(b, dtype=float)[..., None])[..., 0]


def _cho_solve_mat(chol: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Solve (L L^T) X = B for stacked matrices B (..., n, m)."""
    return _tri_solve(chol, _tri_solve(chol, np.asarray(b, dtype=float)), trans=True)


def spd_inverse(a: np.ndarray, what: str = "matrix") -> np.ndarray:
    """Inverse of stacked symmetric positive definite matrices through Cholesky."""
    return _spd_inverse_from_chol(spd_cholesky(a, what))


# --------------------------------------------------------------------------------------------
# Two-filter fusion (DESIGN section 5)


def two_filter_fusion(
    x_ref: np.ndarray,
    dx_f: np.ndarray,
    P_f: np.ndarray,
    dx_b: np.ndarray | None = None,
    I_b: np.ndarray | None = None,
    P_b: np.ndarray | None = None,
    boxplus: Boxplus = state.boxplus,
    *,
    y_b: np.ndarray | None = None,
    prior: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fuse a forward and a backward estimate, both expressed as errors about ``x_ref``.

    Stacked over any leading (epoch) dimensions::

        I_f = inv(P_f)   I_s = I_f + I_b   P_s = inv(I_s)
        dx_s = P_s (I_f dx_f + I_b dx_b)   x_s = boxplus(x_ref, dx_s)

    ``prior = (i0, m0)``: a prior that both estimates include (diagonal information i0
    (n,), mean m0 (..., n) about x_ref) is counted once: I_s = I_f + I_b - diag(i0) and
    i0 * m0 is taken off the information vector (the generalized two-filter formula).

    The backward estimate is given by exactly one of
      * ``I_b`` (information, may be singular or exactly zero) with ``dx_b`` and/or ``y_b``
        (``y_b`` is an information vector added to ``I_b @ dx_b``; use it alone where the
        backward mean does not exist);
      * ``P_b`` (covariance, may be diffuse, e.g. 1e12 in some directions) with ``dx_b``;
        converted to information through its Cholesky factor, never a plain inverse.

    Returns ``(x_s, dx_s, P_s)``; ``P_s`` is the covariance of the error about ``x_s``'s
    reference ``x_ref`` (to first order, about ``x_s``).
    """
    dx_f = np.asarray(dx_f, dtype=float)
    P_f = np.asarray(P_f, dtype=float)
    if (I_b is None) == (P_b is None):
        raise ValueError("give exactly one of I_b (information) or P_b (covariance)")
    chol_f = spd_cholesky(P_f, "forward covariance P_f")
    I_f = _spd_inverse_from_chol(chol_f)
    info_vec = _cho_solve_vec(chol_f, dx_f)  # I_f dx_f without forming I_f @ dx_f

    if P_b is not None:
        if dx_b is None:
            raise ValueError("P_b needs dx_b (the backward error estimate about x_ref)")
        if y_b is not None:
            raise ValueError("y_b is an information vector: pass it with I_b, not with P_b")
        chol_b = spd_cholesky(P_b, "backward covariance P_b")
        I_b = _spd_inverse_from_chol(chol_b)
        info_vec = info_vec + _cho_solve_vec(chol_b, np.asarray(dx_b, dtype=float))
    else:
        I_b = _sym(np.asarray(I_b, dtype=float))
        if dx_b is None and y_b is None:
            raise ValueError("I_b needs dx_b and/or y_b")
        if dx_b is not None:
            info_vec = info_vec + (I_b @ np.asarray(dx_b, dtype=float)[..., None])[..., 0]
        if y_b is not None:
            info_vec = info_vec + np.asarray(y_b, dtype=float)

    I_s = I_f + I_b
    if prior is not None:
        i0, m0 = (np.asarray(a, dtype=float) for a in prior)
        I_s = I_s - np.diag(i0)
        info_vec = info_vec - i0 * m0
    chol_s = spd_cholesky(I_s, "fused information I_f + I_b")
    P_s = _spd_inverse_from_chol(chol_s)
    dx_s = _cho_solve_vec(chol_s, info_vec)
    x_s = boxplus(x_ref, dx_s)
    return x_s, dx_s, P_s


def _check_epochs(forward: FilterRecords, backward: FilterRecords | InformationRecords) -> None:
    if forward.direction != 1:
        raise ValueError(f"forward records have direction {forward.direction}, expected +1")
    if backward.direction != -1:
        raise ValueError(f"backward records have direction {backward.direction}, expected -1")
    tf, tb = np.asarray(forward.t), np.asarray(backward.t)
    if tf.shape != tb.shape:
        raise ValueError(
            f"forward and backward records differ in length ({tf.size} vs {tb.size} epochs)"
        )
    if tf.size and not np.allclose(tf, tb, rtol=0.0, atol=TIME_TOLERANCE):
        k = int(np.argmax(np.abs(tf - tb)))
        raise ValueError(
            f"forward and backward record epochs differ: at k={k} t_f={tf[k]!r} t_b={tb[k]!r}"
        )


def tfs(
    forward: FilterRecords,
    backward: FilterRecords | InformationRecords,
    boxplus: Boxplus = state.boxplus,
    boxminus: Boxminus = state.boxminus,
) -> Trajectory:
    """Two-filter smoother: forward posterior fused with the backward prior at every epoch.

    The backward prior at k has not seen measurement k, so no measurement counts twice.
    The reference is the forward posterior nominal ``x_ref = forward.x_post`` with
    ``dx_f = forward.dx_post`` (zero under full feedback), the point ``P_post`` is defined
    about. The backward estimate is ``dx_b = boxminus(x_prior_b, x_ref) + dx_prior_b``
    for covariance records; for :class:`InformationRecords` the information vector is moved
    to ``x_ref`` as ``y_b + I_b boxminus(x_prior_b, x_ref)`` (no backward mean needed).
    """
    _check_epochs(forward, backward)
    x_ref = np.asarray(forward.x_post, dtype=float)
    dx_f = np.asarray(forward.dx_post, dtype=float)
    if (not isinstance(backward, InformationRecords) and _ins_pair(boxplus, boxminus)
            and _ins_shapes(x_ref, forward.P_post)):
        # Compiled per-epoch fusion (no stacked temporaries); the numpy path below is its
        # reference and raises the usual errors if a matrix is not positive definite.
        result = _tfs_compiled(forward, backward, x_ref, dx_f)
        if result is not None:
            return result
    return _tfs_numpy(forward, backward, boxplus, boxminus)


def _prior_information(backward: FilterRecords | InformationRecords, n: int) -> np.ndarray:
    """(n,) diagonal information of the prior the backward records share with the forward
    ones (:attr:`FilterRecords.prior_information`), zeros when there is none."""
    records = backward.records if isinstance(backward, InformationRecords) else backward
    if records.prior_information is None:
        return np.zeros(n)
    return np.asarray(records.prior_information, dtype=float)


def _prior_terms(backward, x_ref: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray] | None:
    """(i0, m0) for :func:`two_filter_fusion`: the shared prior has zero mean on additive
    tail states, so its mean about x_ref is minus x_ref's tail (nominal index j + nx - n)."""
    i0 = _prior_information(backward, n)
    if not np.any(i0):
        return None
    m0 = np.zeros(x_ref.shape[:-1] + (n,))
    tail = np.flatnonzero(i0)
    m0[..., tail] = -x_ref[..., tail + x_ref.shape[-1] - n]
    return i0, m0


# A backward covariance that is not positive definite at an epoch is repaired by flooring
# its eigenvalues at this fraction of the largest (a diffuse P_b near the end of the
# backward pass spans ~1e12 in scale; float64 keeps ~1e-16 of it).
PSD_FLOOR_RELATIVE = 1e-13


def floor_covariance(P: np.ndarray) -> np.ndarray | None:
    """Nearest symmetric matrix with eigenvalues floored; None when P is not finite."""
    if not np.all(np.isfinite(P)):
        return None
    w, v = np.linalg.eigh(_sym(P))
    floor = max(float(np.max(np.abs(w))) * PSD_FLOOR_RELATIVE, np.finfo(float).tiny)
    return _sym((v * np.maximum(w, floor)) @ v.T)


def _tfs_compiled(forward, backward, x_ref, dx_f) -> Trajectory | None:
    """The compiled TFS; epochs whose backward covariance (or fused information) is not
    positive definite are repaired (P_b floored) or, when P_b is not finite, fused without
    the backward estimate, each with a warning. None when P_f itself is bad (the numpy
    path raises naming the epochs)."""
    args = [_f64(a) for a in (x_ref, dx_f, forward.P_post, backward.x_prior,
                              backward.dx_prior, backward.P_prior)]
    n_ep, n = x_ref.shape[0], forward.P_post.shape[-1]
    prior_info = _prior_information(backward, n)
    x_out = np.empty((n_ep, x_ref.shape[1]))
    P_out = np.empty((n_ep, n, n))
    warnings: list[str] = []
    start = 0
    copied = False
    floored: set[int] = set()
    while start < n_ep:
        status, k = tfs_kernel(*(a[start:] for a in args), prior_info, x_out[start:],
                               P_out[start:], size_token(n))
        end = n_ep if status == 0 else start + k
        if status == 0:
            break
        if status == 1:
            return None
        if not copied:  # repairs go to a copy: the records stay as the filter wrote them
            args[5] = args[5].copy()
            copied = True
        repaired = floor_covariance(args[5][end]) if end not in floored else None
        if repaired is not None and status == 2:
            args[5][end] = repaired
            floored.add(end)
            warnings.append(f"tfs: backward covariance not positive definite at epoch {end} "
                            f"(t = {forward.t[end]:.3f} s): eigenvalues floored")
        else:
            # Not finite, or the fusion itself is not PD: the forward estimate alone.
            x_out[end] = boxplus_ins(x_ref[end], dx_f[end])
            P_out[end] = forward.P_post[end]
            warnings.append(f"tfs: backward estimate unusable at epoch {end} "
                            f"(t = {forward.t[end]:.3f} s): forward estimate kept there")
            end += 1
        start = end
    meta = {"backward_form": "covariance"}
    if warnings:
        meta["warnings"] = warnings
    return Trajectory("tfs", np.array(forward.t, dtype=float), x_out, P_out, meta=meta)


def _f64(a) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64)


def _ins_pair(boxplus: Boxplus, boxminus: Boxminus) -> bool:
    return boxplus is state.boxplus and boxminus is state.boxminus


def _ins_shapes(x: np.ndarray, P: np.ndarray) -> bool:
    """The INS nominal/error pair (16/15), or it with the GNSS error tail (19/18)."""
    ne = x.shape[-1] - 1
    return (x.ndim == 2 and ne in (state.NE, state.NE_GNSS_ERROR)
            and np.shape(P)[1:] == (ne, ne))


def _tfs_numpy(forward, backward, boxplus, boxminus) -> Trajectory:
    """Vectorized numpy TFS: the reference of the compiled kernel, and every other case."""
    x_ref = np.asarray(forward.x_post, dtype=float)
    dx_f = np.asarray(forward.dx_post, dtype=float)
    prior = _prior_terms(backward, x_ref, dx_f.shape[-1])
    if isinstance(backward, InformationRecords):
        I_b = _sym(np.asarray(backward.I_prior, dtype=float))
        offset = boxminus(backward.records.x_prior, x_ref)
        y_b = np.asarray(backward.y_prior, dtype=float) + (I_b @ offset[..., None])[..., 0]
        x_s, _, P_s = two_filter_fusion(x_ref, dx_f, forward.P_post, I_b=I_b, y_b=y_b,
                                        boxplus=boxplus, prior=prior)
        kind = "information"
    else:
        # Add the carried error in the error space: a block the backward filter has not yet
        # fed back can be far outside the range where composing it by boxplus is linear.
        dx_b = boxminus(backward.x_prior, x_ref) + backward.dx_prior
        x_s, _, P_s = two_filter_fusion(x_ref, dx_f, forward.P_post, dx_b, P_b=backward.P_prior,
                                        boxplus=boxplus, prior=prior)
        kind = "covariance"
    return Trajectory("tfs", np.array(forward.t, dtype=float), x_s, P_s,
                      meta={"backward_form": kind})


# --------------------------------------------------------------------------------------------
# Rauch-Tung-Striebel smoother (DESIGN section 6)


def rtss_gains(forward: FilterRecords) -> np.ndarray:
    """Smoother gains G_k = P+_k Phi_{k+1}^T inv(P-_{k+1}) for k = 0..K-2, shape (K-1, n, n).

    ``forward.Phi[k+1]`` is the transition from record k to k+1. The gains depend only on
    the records, so they are computed for all epochs at once.
    """
    P_post = np.asarray(forward.P_post, dtype=float)
    chol = spd_cholesky(np.asarray(forward.P_prior, dtype=float)[1:], "forward prior covariance")
    # G^T = inv(P-_{k+1}) Phi_{k+1} P+_k
    gt = _cho_solve_mat(chol, np.asarray(forward.Phi, dtype=float)[1:] @ P_post[:-1])
    return np.swapaxes(gt, -1, -2)


def rtss(
    forward: FilterRecords,
    boxplus: Boxplus = state.boxplus,
    boxminus: Boxminus = state.boxminus,
) -> Trajectory:
    """RTS smoother on (closed-loop) forward records, k = K-2 .. 0.

    The residual at k+1 is formed against the PRIOR at k+1 in its own error coordinates,
    ``r = boxminus(x_s,{k+1}, x-_{k+1}) - dx-_{k+1}``: under feedback the update at k+1 moved
    the nominal between prior and posterior, and Phi/P- describe errors about the prior
    nominal. Then ``dx = dx+_k + G_k r``, ``x_s,k = boxplus(x+_k, dx)`` and
    ``P_s,k = P+_k + G_k (P_s,{k+1} - P-_{k+1}) G_k^T``. The last epoch is the forward
    posterior.
    """
    if forward.direction != 1:
        raise ValueError(f"rtss needs forward records (direction +1), got {forward.direction}")
    if len(forward) == 0:
        raise ValueError("rtss needs at least one record")

    if _ins_pair(boxplus, boxminus) and _ins_shapes(np.asarray(forward.x_post), forward.P_post):
        # Compiled recursion with the INS boxplus/boxminus; the numpy loop below is its
        # reference and raises the usual error if a prior covariance is not PD.
        n_ep, n = np.shape(forward.P_post)[:2]
        x_s, P_s = np.empty((n_ep, np.shape(forward.x_post)[1])), np.empty((n_ep, n, n))
        status, _ = rtss_kernel(*(_f64(getattr(forward, name)) for name in (
            "x_post", "dx_post", "x_prior", "dx_prior", "P_post", "P_prior", "Phi")),
            size_token(n), x_s, P_s)
        if status == 0:
            return Trajectory("rtss", np.array(forward.t, dtype=float), x_s, P_s)
    return _rtss_numpy(forward, boxplus, boxminus)


def _rtss_numpy(forward: FilterRecords, boxplus: Boxplus = state.boxplus,
                boxminus: Boxminus = state.boxminus) -> Trajectory:
    """RTSS with vectorized gains and a Python loop: the reference of the compiled kernel."""
    x_post = np.asarray(forward.x_post, dtype=float)
    dx_post = np.asarray(forward.dx_post, dtype=float)
    x_prior = np.asarray(forward.x_prior, dtype=float)
    dx_prior = np.asarray(forward.dx_prior, dtype=float)
    P_post = np.asarray(forward.P_post, dtype=float)
    P_prior = np.asarray(forward.P_prior, dtype=float)
    n_ep = len(forward)
    x_s = np.empty_like(x_post)
    P_s = np.empty_like(P_post)
    x_s[-1] = boxplus(x_post[-1], dx_post[-1])
    P_s[-1] = P_post[-1]
    if n_ep > 1:
        gains = rtss_gains(forward)
        for k in range(n_ep - 2, -1, -1):
            g = gains[k]
            r = boxminus(x_s[k + 1], x_prior[k + 1]) - dx_prior[k + 1]
            x_s[k] = boxplus(x_post[k], dx_post[k] + g @ r)
            p = P_post[k] + g @ (P_s[k + 1] - P_prior[k + 1]) @ g.T
            P_s[k] = 0.5 * (p + p.T)
    return Trajectory("rtss", np.array(forward.t, dtype=float), x_s, P_s)


# --------------------------------------------------------------------------------------------
# Resampling


def _resolve_layout(trajectory: Trajectory, layout: str) -> str:
    if layout == "auto":
        return "ins" if _ins_shapes(trajectory.x, trajectory.P) else "linear"
    if layout not in ("ins", "linear"):
        raise ValueError(f"layout must be 'auto', 'ins' or 'linear', got {layout!r}")
    return layout


def resample(trajectory: Trajectory, times: np.ndarray, layout: str = "auto") -> Trajectory:
    """Trajectory at ``times`` (inside its span), interpolated between neighbouring epochs.

    INS layout (16/15): lat/lon/h, velocity and biases linear (longitude through the
    shortest way), attitude by slerp; covariance linear elementwise, then symmetrized.
    Linear layout (any other shape, or ``layout="linear"``): every component linear.
    Times equal to a sample time return that sample exactly.
    """
    t = np.asarray(trajectory.t, dtype=float)
    times = np.asarray(times, dtype=float)
    if t.size == 0:
        raise ValueError("cannot resample an empty trajectory")
    if np.any(np.diff(t) <= 0.0):
        raise ValueError("trajectory times must be strictly increasing")
    if np.any(~np.isfinite(times)) or np.any(times < t[0]) or np.any(times > t[-1]):
        bad = times[~((times >= t[0]) & (times <= t[-1]))]
        raise ValueError(
            f"resample times outside the trajectory span [{t[0]!r}, {t[-1]!r}]: "
            f"{bad[:5].tolist()}{' ...' if bad.size > 5 else ''}"
        )
    layout = _resolve_layout(trajectory, layout)
    x = np.asarray(trajectory.x, dtype=float)
    P = np.asarray(trajectory.P, dtype=float)

    i0 = np.searchsorted(t, times, side="right") - 1
    i0 = np.clip(i0, 0, t.size - 1)
    i1 = np.minimum(i0 + 1, t.size - 1)
    span = t[i1] - t[i0]
    w = np.where(span > 0.0, (times - t[i0]) / np.where(span > 0.0, span, 1.0), 0.0)
    x0, x1 = x[i0], x[i1]
    wx = w[:, None]
    out = x0 + wx * (x1 - x0)
    if layout == "ins":
        dlon = np.angle(np.exp(1j * (x1[:, state.LON] - x0[:, state.LON])))
        out[:, state.LON] = np.angle(np.exp(1j * (x0[:, state.LON] + w * dlon)))
        q0, q1 = x0[:, state.QUAT], x1[:, state.QUAT]
        q0_conj = q0 * np.array([1.0, -1.0, -1.0, -1.0])
        rel = quat_to_rotvec(quat_multiply(q1, q0_conj))  # shortest rotation q0 -> q1
        out[:, state.QUAT] = quat_normalize(quat_multiply(quat_from_rotvec(wx * rel), q0))
    P_out = _sym(P[i0] + w[:, None, None] * (P[i1] - P[i0]))
    # Exact samples where a requested time hits an epoch (no round-off from the blend).
    exact = w == 0.0
    out[exact] = x0[exact]
    P_out[exact] = P[i0[exact]]
    meta = dict(trajectory.meta)
    meta["resampled_from"] = int(t.size)
    extra = {}
    for name in ("gnss_error", "gnss_error_sigma"):  # slowly varying: linear
        v = getattr(trajectory, name)
        if v is not None:
            v = np.asarray(v, dtype=float)
            extra[name] = np.where(exact[:, None], v[i0], v[i0] + wx * (v[i1] - v[i0]))
    return Trajectory(trajectory.method, times.copy(), out, P_out, meta=meta, **extra)
