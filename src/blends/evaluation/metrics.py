"""Metrics against the ground truth: PRMSE, errors inside outages, NEES and PCI.

Definitions (DESIGN sections 10 and 11, seed paper eqs. for PRMSE and PCI)
--------------------------------------------------------------------------
Scoring window
    The truth is interpolated to the estimate epochs: position (and velocity) linearly,
    attitude by slerp. Only epochs inside the truth span are scored; epochs outside it,
    and epochs whose bracketing truth samples are more than ``max_truth_gap_s`` apart
    (RTK dropouts), are excluded and counted (``n_outside_truth``, ``n_truth_gap``).
Position error
    ``e = p_est - p_truth`` in local NED metres about ``flight.ref`` (the estimate's
    lat/lon/h mapped by :func:`blends.navigation.earth.geodetic_to_ned`).
PRMSE
    Per axis ``sqrt(mean(e_i^2))`` for i in N, E, D; horizontal ``h`` and 3D
    ``sqrt(mean(|e|^2))`` (seed paper eq. 1), so ``3d**2 == n**2 + e**2 + d**2`` exactly.
Outages
    Intervals ``(start, end)`` in absolute seconds on the IMU clock, half-open
    ``start <= t < end``: the epoch of the first fix after the outage is already corrected
    and would hide the error growth. Inside each outage the horizontal error norm
    ``|e_NE|`` is reported as its maximum (``max_horizontal_error_m``) and its final value
    at the last scored epoch before ``end`` (``final_horizontal_error_m``). These are
    errors against the truth, not drift from the outage start: a smoother's error at the
    start is already the GNSS bias it inherits.
NEES
    Error state ``dx = boxminus(x_true, x_est)`` (so ``true = boxplus(est, dx)``, the same
    frame as P), ``nees_k = dx_k^T P_k^-1 dx_k`` on the position (3 dof), the attitude
    (3 dof) and, where the truth has velocity, the navigation block dp, dv, psi (9 dof).
    The mean over N epochs is tested against the two-sided 95 % band of
    ``chi2(N * dof) / N``. That band assumes independent epochs; filter errors are
    correlated in time, so the band is optimistic (too narrow) and the fraction of epochs
    inside the single-epoch band ``chi2(dof)`` is reported beside it.
PCI
    ``100 (Tr P_ref - Tr P) / Tr P_ref`` per epoch, reference the forward EKF, at epochs
    the two trajectories share. Reported twice: on the position block (unit-consistent,
    m^2) and on the full 15-state trace (the paper's literal formula; it adds m^2,
    (m/s)^2, rad^2, ... so in practice it is dominated by the position and velocity terms).
Improvement
    ``100 (PRMSE_ref - PRMSE) / PRMSE_ref`` per axis; positive means better than the EKF.

Functions return floats with NaN for "not computable"; :func:`evaluate_methods` returns a
JSON-ready dict (NaN as None) for ``metrics.json``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Mapping, Sequence

import numpy as np

from blends.chisquare import chi2_ppf
from blends.data.flight import Flight, GroundTruth
from blends.navigation import earth
from blends.navigation import state as st
from blends.navigation.records import Trajectory
from blends.navigation.rotation import quat_from_rotvec, quat_multiply, quat_to_rotvec

AXES = ("n", "e", "d", "h", "3d")
METHOD_ORDER = ("ekf", "tfs", "rtss", "tfs+offset", "blends")
_METHOD_LABELS = {"ekf": "EKF", "tfs": "TFS", "rtss": "RTSS", "tfs+offset": "TFS+offset",
                  "blends": "BLENDS",
                  "truth": "Truth"}
DEFAULT_MAX_TRUTH_GAP_S = 0.5
NAV = slice(0, 9)  # dp, dv, psi: the navigation block of the error state
EPOCH_MATCH_TOL_S = 1e-4  # record epochs of two passes over one IMU log coincide to float noise
Interval = tuple[float, float]




def method_label(method: str) -> str:
    """Display name of a method key (``ekf`` -> ``EKF``; unknown keys as given)."""
    return _METHOD_LABELS.get(method.lower(), method)


def order_methods(methods: Iterable[str]) -> list[str]:
    """Methods in the paper's order (EKF, TFS, RTSS, BLENDS), others after, sorted."""
    methods = list(methods)
    known = [m for o in METHOD_ORDER for m in methods if m.lower() == o]
    return known + sorted(m for m in methods if m not in known)


# --------------------------------------------------------------------------- truth


def slerp(q0: np.ndarray, q1: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Spherical linear interpolation of unit quaternions (w, x, y, z), stacked.

    ``f = 0`` gives q0, ``f = 1`` gives q1 (up to sign); the shorter arc is taken.
    """
    q0 = np.asarray(q0, dtype=float)
    q1 = np.asarray(q1, dtype=float)
    f = np.asarray(f, dtype=float)
    conj0 = q0 * np.array([1.0, -1.0, -1.0, -1.0])
    rel = quat_multiply(conj0, q1)  # q0^-1 q1; quat_to_rotvec takes the shorter arc
    return quat_multiply(q0, quat_from_rotvec(f[..., None] * quat_to_rotvec(rel)))


@dataclasses.dataclass(frozen=True)
class TruthAtEpochs:
    """Truth interpolated to estimate epochs; rows with ``valid == False`` are NaN."""

    t: np.ndarray
    valid: np.ndarray
    p_ned: np.ndarray
    q_nb: np.ndarray
    v_ned: np.ndarray | None
    n_outside: int
    n_gap: int


def interpolate_truth(truth: GroundTruth, t: np.ndarray,
                      max_gap_s: float = DEFAULT_MAX_TRUTH_GAP_S) -> TruthAtEpochs:
    """Truth at times ``t``: position/velocity linear, attitude by slerp.

    Times outside ``[truth.t[0], truth.t[-1]]`` are invalid (``n_outside``), and so are
    times between two truth samples more than ``max_gap_s`` apart (``n_gap``), unless they
    fall exactly on a truth sample.
    """
    t = np.asarray(t, dtype=np.float64)
    tt = truth.t
    k = t.size
    p = np.full((k, 3), np.nan)
    q = np.full((k, 4), np.nan)
    v = None if truth.v_ned is None else np.full((k, 3), np.nan)
    inside = (t >= tt[0]) & (t <= tt[-1])
    if tt.size < 2:
        valid = t == tt[0]
        p[valid], q[valid] = truth.p_ned[0], truth.q_nb[0]
        if v is not None:
            v[valid] = truth.v_ned[0]
        return TruthAtEpochs(t, valid, p, q, v, int(np.count_nonzero(~inside)), 0)
    i = np.clip(np.searchsorted(tt, t, side="right") - 1, 0, tt.size - 2)
    span = tt[i + 1] - tt[i]
    f = np.clip((t - tt[i]) / span, 0.0, 1.0)
    on_sample = (t == tt[i]) | (t == tt[i + 1])
    gap = inside & (span > max_gap_s) & ~on_sample
    valid = inside & ~gap
    j = i[valid]
    fv = f[valid]
    p[valid] = truth.p_ned[j] + fv[:, None] * (truth.p_ned[j + 1] - truth.p_ned[j])
    q[valid] = slerp(truth.q_nb[j], truth.q_nb[j + 1], fv)
    if v is not None:
        v[valid] = truth.v_ned[j] + fv[:, None] * (truth.v_ned[j + 1] - truth.v_ned[j])
    return TruthAtEpochs(t, valid, p, q, v, int(np.count_nonzero(~inside)),
                         int(np.count_nonzero(gap)))


# --------------------------------------------------------------------------- basic figures


def position_ned(x: np.ndarray, ref: Sequence[float]) -> np.ndarray:
    """Local NED [m] about ``ref`` of stacked nominal states."""
    x = np.asarray(x, dtype=float)
    return earth.geodetic_to_ned(x[..., st.LAT], x[..., st.LON], x[..., st.H], tuple(ref))


def prmse(errors: np.ndarray) -> dict[str, float]:
    """PRMSE [m] per axis, horizontal and 3D of (K, 3) NED errors; rows with NaN skipped."""
    e = np.asarray(errors, dtype=float).reshape(-1, 3)
    e = e[np.all(np.isfinite(e), axis=1)]
    out: dict[str, float] = {"n_epochs": int(e.shape[0])}
    if e.shape[0] == 0:
        out.update({a: math.nan for a in AXES})
        return out
    ms = np.mean(e**2, axis=0)
    out.update(n=float(np.sqrt(ms[0])), e=float(np.sqrt(ms[1])), d=float(np.sqrt(ms[2])),
               h=float(np.sqrt(ms[0] + ms[1])), **{"3d": float(np.sqrt(ms.sum()))})
    return out


def improvement_pct(reference: Mapping[str, float], value: Mapping[str, float]) -> dict:
    """``100 (ref - value) / ref`` for every axis both have; NaN where ref is 0 or NaN."""
    out = {}
    for a in AXES:
        r, v = reference.get(a, math.nan), value.get(a, math.nan)
        ok = r is not None and v is not None and math.isfinite(r) and math.isfinite(v) and r > 0
        out[a] = 100.0 * (r - v) / r if ok else math.nan
    return out


def outage_mask(t: np.ndarray, outages: Iterable[Interval]) -> np.ndarray:
    """Epochs inside any outage, ``start <= t < end`` (absolute seconds)."""
    t = np.asarray(t, dtype=float)
    mask = np.zeros(t.shape, dtype=bool)
    for start, end in outages:
        mask |= (t >= start) & (t < end)
    return mask


def outage_errors(t: np.ndarray, errors: np.ndarray, start: float, end: float) -> dict:
    """PRMSE and the horizontal error (maximum, final) inside one outage ``[start, end)``."""
    t = np.asarray(t, dtype=float)
    e = np.asarray(errors, dtype=float)
    m = (t >= start) & (t < end) & np.all(np.isfinite(e), axis=1)
    out = {"start": float(start), "end": float(end), "prmse": prmse(e[m])}
    if not np.any(m):
        out.update(n_epochs=0, max_horizontal_error_m=math.nan, t_max_error=math.nan,
                   horizontal_error_at_start_m=math.nan, final_horizontal_error_m=math.nan,
                   final_3d_error_m=math.nan, t_final=math.nan)
        return out
    ti, ei = t[m], e[m]
    horiz = np.hypot(ei[:, 0], ei[:, 1])
    imax = int(np.argmax(horiz))
    out.update(n_epochs=int(ti.size), max_horizontal_error_m=float(horiz[imax]),
               t_max_error=float(ti[imax]), horizontal_error_at_start_m=float(horiz[0]),
               final_horizontal_error_m=float(horiz[-1]),
               final_3d_error_m=float(np.linalg.norm(ei[-1])), t_final=float(ti[-1]))
    return out


# --------------------------------------------------------------------------- NEES


def nees(errors: np.ndarray, covariances: np.ndarray) -> np.ndarray:
    """``e_k^T P_k^-1 e_k`` per epoch by Cholesky; NaN where e is NaN or P is not PD."""
    e = np.asarray(errors, dtype=float)
    P = np.asarray(covariances, dtype=float)
    P = 0.5 * (P + np.swapaxes(P, -1, -2))
    out = np.full(e.shape[0], np.nan)
    ok = np.all(np.isfinite(e), axis=1) & np.all(np.isfinite(P), axis=(1, 2))
    idx = np.flatnonzero(ok)
    if idx.size == 0:
        return out
    try:
        L = np.linalg.cholesky(P[idx])
        y = np.linalg.solve(L, e[idx][..., None])[..., 0]
        out[idx] = np.sum(y**2, axis=1)
    except np.linalg.LinAlgError:
        # One bad epoch must not void the rest: retry epoch by epoch.
        for k in idx:
            try:
                y = np.linalg.solve(np.linalg.cholesky(P[k]), e[k])
            except np.linalg.LinAlgError:
                continue
            out[k] = float(y @ y)
    return out


def chi2_band(n_epochs: int, dof: int, probability: float = 0.95) -> tuple[float, float]:
    """Two-sided band for the mean of ``n_epochs`` independent chi2(dof) values."""
    if n_epochs <= 0:
        return math.nan, math.nan
    a = (1.0 - probability) / 2.0
    lo, hi = chi2_ppf([a, 1.0 - a], n_epochs * dof) / n_epochs
    return float(lo), float(hi)


def nees_statistics(values: np.ndarray, dof: int, probability: float = 0.95) -> dict:
    """Mean NEES, its chi-square band, and the fraction of epochs in the per-epoch band."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    n = int(v.size)
    lo, hi = chi2_band(n, dof, probability)
    a = (1.0 - probability) / 2.0
    e_lo, e_hi = (float(x) for x in chi2_ppf([a, 1.0 - a], dof))
    if n == 0:
        return {"dof": dof, "n_epochs": 0, "mean": math.nan, "median": math.nan,
                "band95": [lo, hi], "consistent": None, "epoch_band95": [e_lo, e_hi],
                "fraction_in_epoch_band": math.nan}
    mean = float(np.mean(v))
    return {"dof": dof, "n_epochs": n, "mean": mean, "median": float(np.median(v)),
            "band95": [lo, hi], "consistent": bool(lo <= mean <= hi),
            "epoch_band95": [e_lo, e_hi],
            "fraction_in_epoch_band": float(np.mean((v >= e_lo) & (v <= e_hi)))}


# --------------------------------------------------------------------------- PCI


def covariance_trace(P: np.ndarray, block: str = "position") -> np.ndarray:
    """Trace of the position block (``"position"``) or of the full matrix (``"full"``)."""
    P = np.asarray(P, dtype=float)
    if block == "position":
        return np.trace(P[..., st.DP, st.DP], axis1=-2, axis2=-1)
    if block == "full":
        return np.trace(P, axis1=-2, axis2=-1)
    raise ValueError(f"block must be 'position' or 'full', not {block!r}")


def pci(P_ref: np.ndarray, P: np.ndarray, block: str = "position") -> np.ndarray:
    """Percent covariance improvement ``100 (Tr P_ref - Tr P) / Tr P_ref`` per epoch."""
    return _pci_of_traces(covariance_trace(P_ref, block), covariance_trace(P, block))


def _pci_of_traces(tr_ref: np.ndarray, tr: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(tr_ref > 0, 100.0 * (tr_ref - tr) / tr_ref, np.nan)


def match_epochs(t_ref: np.ndarray, t: np.ndarray, tol: float = EPOCH_MATCH_TOL_S) -> np.ndarray:
    """Index into ``t_ref`` of the epoch equal to each ``t`` within ``tol``, or -1."""
    t_ref = np.asarray(t_ref, dtype=float)
    t = np.asarray(t, dtype=float)
    if t_ref.size == 0:
        return np.full(t.shape, -1)
    i = np.clip(np.searchsorted(t_ref, t), 0, t_ref.size - 1)
    left = np.clip(i - 1, 0, t_ref.size - 1)
    best = np.where(np.abs(t_ref[left] - t) < np.abs(t_ref[i] - t), left, i)
    return np.where(np.abs(t_ref[best] - t) <= tol, best, -1)


def pci_series(reference: Trajectory, trajectory: Trajectory) -> tuple[np.ndarray, np.ndarray]:
    """PCI over the epochs of ``trajectory`` (NaN where the reference has no such epoch):
    (position block, full trace)."""
    idx = match_epochs(reference.t, trajectory.t)
    pos = np.full(trajectory.t.shape, np.nan)
    full = np.full(trajectory.t.shape, np.nan)
    m = idx >= 0
    # The traces of every epoch, then picked: not the (K, 15, 15) matrices of the picks.
    for out, block in ((pos, "position"), (full, "full")):
        out[m] = _pci_of_traces(covariance_trace(reference.P, block)[idx[m]],
                                covariance_trace(trajectory.P, block)[m])
    return pos, full


def _series_summary(values: np.ndarray, in_outage: np.ndarray) -> dict:
    v = np.asarray(values, dtype=float)
    f = np.isfinite(v)
    if not np.any(f):
        return {"n_epochs": 0, "mean": math.nan, "median": math.nan, "min": math.nan,
                "max": math.nan, "mean_outage": math.nan}
    fo = f & in_outage
    return {"n_epochs": int(np.count_nonzero(f)), "mean": float(np.mean(v[f])),
            "median": float(np.median(v[f])), "min": float(np.min(v[f])),
            "max": float(np.max(v[f])),
            "mean_outage": float(np.mean(v[fo])) if np.any(fo) else math.nan}


# --------------------------------------------------------------------------- per method


@dataclasses.dataclass
class MethodSeries:
    """Per-epoch figures of one method, aligned with ``t`` (NaN where not scored).

    p_ned (K, 3) estimate about the flight's ref; e_ned (K, 3) estimate - truth;
    sigma_ned (K, 3) sqrt of the position covariance diagonal; nees_* (K,);
    pci_* (K,) against the reference (NaN without a matching reference epoch).
    """

    method: str
    t: np.ndarray
    scored: np.ndarray
    p_ned: np.ndarray
    e_ned: np.ndarray
    sigma_ned: np.ndarray
    nees_position: np.ndarray
    nees_attitude: np.ndarray
    nees_nav: np.ndarray | None
    pci_position: np.ndarray
    pci_full: np.ndarray
    n_outside_truth: int
    n_truth_gap: int

    def to_dict(self) -> dict:
        return to_jsonable(dataclasses.asdict(self))


def _validate(name: str, tr: Trajectory) -> None:
    k = np.asarray(tr.t).size
    if np.shape(tr.x) != (k, st.NX) or np.shape(tr.P) != (k, st.NE, st.NE):
        raise ValueError(f"trajectory {name!r}: expected x ({k}, {st.NX}) and P ({k}, "
                         f"{st.NE}, {st.NE}), got {np.shape(tr.x)} and {np.shape(tr.P)}")
    if k > 1 and np.any(np.diff(tr.t) <= 0):
        raise ValueError(f"trajectory {name!r}: times must increase strictly")


def method_series(flight: Flight, trajectory: Trajectory, reference: Trajectory | None = None,
                  max_truth_gap_s: float = DEFAULT_MAX_TRUTH_GAP_S,
                  truth_at: dict[bytes, TruthAtEpochs] | None = None) -> MethodSeries:
    """All per-epoch figures of one trajectory against the flight's truth. ``truth_at``
    holds the truth interpolated at epoch sets already seen (keyed by their bytes), so
    that methods on the same epochs share one interpolation."""
    if flight.truth is None:
        raise ValueError(f"flight {flight.name!r} has no ground truth to evaluate against")
    _validate(trajectory.method, trajectory)
    t = np.asarray(trajectory.t, dtype=np.float64)
    x = np.asarray(trajectory.x, dtype=float)
    P = np.asarray(trajectory.P, dtype=float)
    truth = None if truth_at is None else truth_at.get(t.tobytes())
    if truth is None:
        truth = interpolate_truth(flight.truth, t, max_truth_gap_s)
        if truth_at is not None:
            truth_at[t.tobytes()] = truth
    valid = truth.valid & np.all(np.isfinite(x), axis=1)
    p_ned = position_ned(x, flight.ref)
    e_ned = np.full((t.size, 3), np.nan)
    e_ned[valid] = p_ned[valid] - truth.p_ned[valid]

    # The truth as a nominal state, so boxminus yields dx in the frame P refers to.
    dx = np.full((t.size, st.NE), np.nan)
    if np.any(valid):
        lat, lon, h = earth.ned_to_geodetic(truth.p_ned[valid], flight.ref)
        x_true = x[valid].copy()
        x_true[:, st.LAT], x_true[:, st.LON], x_true[:, st.H] = lat, lon, h
        x_true[:, st.QUAT] = truth.q_nb[valid]
        if truth.v_ned is not None:
            x_true[:, st.VEL] = truth.v_ned[valid]
        dx[valid] = st.boxminus(x_true, x[valid])
    nees_nav = None
    if truth.v_ned is not None:
        nees_nav = nees(dx[:, NAV], P[:, NAV, NAV])  # dp, dv, psi
    sigma = np.sqrt(np.clip(np.diagonal(P[:, st.DP, st.DP], axis1=1, axis2=2), 0.0, None))
    if reference is not None:
        _validate(reference.method, reference)
        pci_pos, pci_full = pci_series(reference, trajectory)
    else:
        pci_pos = pci_full = np.full(t.shape, np.nan)
    return MethodSeries(
        method=trajectory.method, t=t, scored=valid, p_ned=p_ned, e_ned=e_ned,
        sigma_ned=sigma, nees_position=nees(dx[:, st.DP], P[:, st.DP, st.DP]),
        nees_attitude=nees(dx[:, st.PSI], P[:, st.PSI, st.PSI]), nees_nav=nees_nav,
        pci_position=pci_pos, pci_full=pci_full,
        n_outside_truth=truth.n_outside, n_truth_gap=truth.n_gap,
    )


def compute_series(flight: Flight, trajectories: Mapping[str, Trajectory],
                   reference: str | None = "ekf",
                   max_truth_gap_s: float = DEFAULT_MAX_TRUTH_GAP_S) -> dict[str, MethodSeries]:
    """:func:`method_series` for every method (keys as given), PCI against ``reference``."""
    ref_tr = trajectories.get(reference) if reference is not None else None
    # Methods on the same epochs (the EKF's and its smoothers') share one interpolation.
    truth_at: dict[bytes, TruthAtEpochs] = {}
    return {name: method_series(flight, tr, ref_tr, max_truth_gap_s, truth_at)
            for name, tr in trajectories.items()}


def _summarize_method(s: MethodSeries, outages: Sequence[Interval]) -> dict:
    in_out = outage_mask(s.t, outages)
    per_outage = [outage_errors(s.t, s.e_ned, a, b) for a, b in outages]
    maxima = [o["max_horizontal_error_m"] for o in per_outage
              if math.isfinite(o["max_horizontal_error_m"])]
    finals = [o["final_horizontal_error_m"] for o in per_outage
              if math.isfinite(o["final_horizontal_error_m"])]
    def nees_stats(values, dof, where=s.scored):
        out = nees_statistics(np.where(where, values, np.nan), dof)
        # Scored epochs without a NEES: the covariance block was not positive definite.
        out["n_not_pd"] = int(np.count_nonzero(where & ~np.isfinite(values)))
        return out

    nees_block = {
        "position": nees_stats(s.nees_position, 3),
        "attitude": nees_stats(s.nees_attitude, 3),
        "nav9": None if s.nees_nav is None else nees_stats(s.nees_nav, 9),
        "position_outage": nees_stats(s.nees_position, 3, s.scored & in_out),
    }
    return {
        "n_epochs": int(s.t.size),
        "n_scored": int(np.count_nonzero(s.scored)),
        "n_outside_truth": s.n_outside_truth,
        "n_truth_gap": s.n_truth_gap,
        "prmse": prmse(s.e_ned),
        "outage": {
            "prmse": prmse(s.e_ned[in_out]),
            "max_horizontal_error_m": max(maxima) if maxima else math.nan,
            # RMS over outages of the maximum error in each (the KF-GINS protocol).
            "rms_max_horizontal_error_m": (float(np.sqrt(np.mean(np.square(maxima))))
                                           if maxima else math.nan),
            "mean_final_horizontal_error_m": float(np.mean(finals)) if finals else math.nan,
            "per_outage": per_outage,
        },
        "nees": nees_block,
        "pci": {"position": _series_summary(s.pci_position, in_out),
                "full": _series_summary(s.pci_full, in_out)},
    }


def evaluate_methods(flight: Flight, trajectories: Mapping[str, Trajectory],
                     outages: Sequence[Interval] = (), reference: str = "ekf",
                     timings: Mapping | None = None,
                     max_truth_gap_s: float = DEFAULT_MAX_TRUTH_GAP_S,
                     series: Mapping[str, MethodSeries] | None = None) -> dict:
    """Every figure of every method on one flight, JSON-ready (NaN as None).

    ``outages``: (start, end) in absolute seconds. ``timings``: wall times from the caller,
    either ``{method: seconds or {stage: seconds}}`` or stage names; copied verbatim to
    ``timings_s`` and, where a key is a method, to that method's ``timing_s``.
    ``series``: precomputed :func:`compute_series` output, to avoid recomputing it.
    """
    if flight.truth is None:
        raise ValueError(f"flight {flight.name!r} has no ground truth to evaluate against")
    outages = [(float(a), float(b)) for a, b in outages]
    for a, b in outages:
        if not b > a:
            raise ValueError(f"outage ({a!r}, {b!r}): end must be after start")
    if series is None:
        series = compute_series(flight, trajectories, reference, max_truth_gap_s)
    methods = {name: _summarize_method(s, outages) for name, s in series.items()}
    has_ref = reference in methods
    timings = dict(timings or {})
    for name, m in methods.items():
        ref = methods[reference] if has_ref else None
        m["improvement_pct"] = improvement_pct(ref["prmse"], m["prmse"]) if ref else None
        m["outage"]["improvement_pct"] = (
            improvement_pct(ref["outage"]["prmse"], m["outage"]["prmse"]) if ref else None)
        if not has_ref:
            m["pci"] = None
        m["timing_s"] = timings.get(name)
    epoch_sets = [np.asarray(s.t) for s in series.values()]
    same_epochs = all(e.size == epoch_sets[0].size and np.allclose(e, epoch_sets[0], rtol=0,
                                                                   atol=EPOCH_MATCH_TOL_S)
                      for e in epoch_sets)
    truth = flight.truth
    return to_jsonable({
        "flight": flight.name,
        "zone": flight.zone,
        "t0": flight.t0,
        "duration_s": flight.duration_s,
        "reference": reference if has_ref else None,
        "truth": {"n_samples": int(truth.t.size), "t_first": float(truth.t[0]),
                  "t_last": float(truth.t[-1]), "has_velocity": truth.v_ned is not None,
                  "max_gap_s": max_truth_gap_s},
        "same_epochs": bool(same_epochs),
        "outages": [{"start": a, "end": b, "start_after_t0_s": a - flight.t0,
                     "duration_s": b - a} for a, b in outages],
        "methods": methods,
        "timings_s": timings or None,
    })


# --------------------------------------------------------------------------- over runs

# Figure name -> path into one method's entry of an evaluate_methods result.
RUN_FIGURES = {
    "prmse_n": ("prmse", "n"), "prmse_e": ("prmse", "e"), "prmse_d": ("prmse", "d"),
    "prmse_3d": ("prmse", "3d"),
    "improvement_3d_pct": ("improvement_pct", "3d"),
    "outage_prmse_3d": ("outage", "prmse", "3d"),
    "outage_improvement_3d_pct": ("outage", "improvement_pct", "3d"),
    "outage_max_horizontal_error_m": ("outage", "max_horizontal_error_m"),
    "outage_final_horizontal_error_m": ("outage", "mean_final_horizontal_error_m"),
    "pci_position_mean": ("pci", "position", "mean"),
    "pci_full_mean": ("pci", "full", "mean"),
    "nees_position_mean": ("nees", "position", "mean"),
}


def _dig(d, path):
    for key in path:
        if not isinstance(d, Mapping) or d.get(key) is None:
            return None
        d = d[key]
    return d


def run_values(runs: Sequence[Mapping], figure: str) -> dict[str, list[float]]:
    """One figure (a key of :data:`RUN_FIGURES`) of every method over runs."""
    out: dict[str, list[float]] = {}
    for run in runs:
        for name, m in run["methods"].items():
            v = _dig(m, RUN_FIGURES[figure])
            if v is not None and math.isfinite(v):
                out.setdefault(name, []).append(float(v))
    return out


def describe(values: Sequence[float]) -> dict:
    """Mean, sample std (None below two values), min, max, n and the values."""
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=float)
    if v.size == 0:
        return {"n": 0, "mean": None, "std": None, "min": None, "max": None, "values": []}
    return {"n": int(v.size), "mean": float(v.mean()),
            "std": float(v.std(ddof=1)) if v.size > 1 else None,
            "min": float(v.min()), "max": float(v.max()), "values": v.tolist()}


def summarize_runs(runs: Sequence[Mapping]) -> dict:
    """Monte Carlo summary over :func:`evaluate_methods` results of one flight (e.g. one
    per outage placement): ``{"n_runs", "methods": {method: {figure: describe(...)}}}``."""
    methods: dict[str, dict] = {}
    for figure in RUN_FIGURES:
        for name, values in run_values(runs, figure).items():
            methods.setdefault(name, {})[figure] = describe(values)
    return {"n_runs": len(runs), "methods": methods}


def summarize_outage_lengths(runs_by_length: Mapping[float, Sequence[Mapping]]) -> dict:
    """:func:`summarize_runs` per outage length; keys are the lengths in seconds as text."""
    return {f"{float(length):g}": summarize_runs(runs)
            for length, runs in sorted(runs_by_length.items(), key=lambda kv: float(kv[0]))}


def outage_error_by_length(runs_by_length: Mapping[float, Sequence[Mapping]],
                    figure: str = "outage_max_horizontal_error_m") -> dict[float, dict]:
    """Input for :func:`blends.evaluation.plots.plot_outage_error_vs_length`."""
    return {float(length): run_values(runs, figure) for length, runs in runs_by_length.items()}


# --------------------------------------------------------------------------- JSON


def to_jsonable(obj):
    """Plain Python for json.dumps(allow_nan=False): numpy to lists/floats, NaN/inf to None."""
    if isinstance(obj, Mapping):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        f = float(obj)
        return f if math.isfinite(f) else None
    if obj is None or isinstance(obj, str):
        return obj
    if hasattr(obj, "__fspath__"):
        return str(obj)
    raise TypeError(f"cannot serialize {type(obj).__name__} to JSON")
