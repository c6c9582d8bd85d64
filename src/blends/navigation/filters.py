"""Forward and backward INS/GNSS error-state filters over a Flight's arrays.

Both filters share the engine (:mod:`blends.navigation.engine`), the models and the
record epochs: every usable GNSS fix, plus epochs at ``record_interval_s`` while no fix
arrives. The backward filter integrates the same IMU samples in reverse time from the
last epoch, where its nominal state is the forward estimate (a linearization point only)
and its covariance is diffuse (no information); its records are priors, taken before the
update with the fix at that epoch, so the two-filter smoother never counts a fix twice.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from blends.chisquare import chi2_ppf
from blends.config import DEG, FilterConfig
from blends.navigation import earth, gnss_error, rotation
from blends.navigation.alignment import (
    MOTION_MAX_HEADING_SIGMA,
    Alignment,
    AlignmentError,
    align,
    align_in_motion,
    departure_distance,
    find_rest,
    horizontal_travel,
    leave_time,
    rest_end,
)
from blends.navigation.engine import RECORD_FIELDS, run_records, timeline_into
from blends.navigation.fix_jumps import jumped_fixes
from blends.navigation.noise import (
    NoiseModelChoice,
    choose_noise_model,
    rest_bias_figures,
    widen_bias_priors,
)
from blends.navigation.records import FilterRecords
from blends.navigation.sensors import ImuData, PositionFixes
from blends.navigation.state import boxplus, dcm_nb


@dataclasses.dataclass(frozen=True)
class PreparedFixes:
    """Fixes as the filters use them: latency-corrected times, outages removed, variances."""

    t: np.ndarray
    lat: np.ndarray
    lon: np.ndarray
    alt: np.ndarray
    var_ned: np.ndarray
    n_withheld: int


def fix_variances(fixes: PositionFixes, config: FilterConfig) -> np.ndarray:
    if config.gnss_noise == "reported":
        var = fixes.var_ned * config.gnss_reported_scale**2
    elif config.gnss_noise == "fixed":
        var = np.tile([config.gnss_sigma_horizontal_m**2, config.gnss_sigma_horizontal_m**2,
                       config.gnss_sigma_vertical_m**2], (len(fixes), 1))
    else:
        raise ValueError(f"filter.gnss_noise: {config.gnss_noise!r}; expected 'reported' or "
                         "'fixed'")
    return np.maximum(var, config.gnss_sigma_floor_m**2)


def prepare_fixes(fixes: PositionFixes, config: FilterConfig,
                  outages: tuple[tuple[float, float], ...] = ()) -> PreparedFixes:
    """Shift fixes by the receiver latency and withhold those inside outages [start, end)."""
    t = fixes.t - config.gnss_latency_s
    keep = np.ones(t.size, dtype=bool)
    for start, end in outages:
        keep &= ~((t >= start) & (t < end))
    var = fix_variances(fixes, config)
    return PreparedFixes(t[keep], fixes.lat[keep], fixes.lon[keep], fixes.alt[keep], var[keep],
                         int(np.count_nonzero(~keep)))


def withhold_jumps(fixes: PreparedFixes) -> tuple[PreparedFixes, list[dict]]:
    """The fixes without those inside jumps (:mod:`blends.navigation.fix_jumps`, against
    the variances the filter uses), and the jumps: t and end (the first and last fix),
    fixes, offset_ned_m, fix_t (the times withheld)."""
    inside, found = jumped_fixes(fixes.t, fixes.lat, fixes.lon, fixes.alt, fixes.var_ned)
    if not found:
        return fixes, []
    jumps = [{"t": float(fixes.t[j.first]), "end": float(fixes.t[j.stop - 1]),
              "fixes": j.fixes, "offset_ned_m": [float(v) for v in j.offset_ned_m],
              "fix_t": fixes.t[j.first:j.stop].copy()} for j in found]
    keep = ~inside
    return PreparedFixes(fixes.t[keep], fixes.lat[keep], fixes.lon[keep], fixes.alt[keep],
                         fixes.var_ned[keep], fixes.n_withheld), jumps


def record_epochs(fix_t: np.ndarray, t_start: float, t_end: float,
                  interval: float) -> np.ndarray:
    """Fix times inside [t_start, t_end] plus evenly spaced epochs across longer gaps."""
    fix_t = fix_t[(fix_t >= t_start) & (fix_t <= t_end)]
    anchors = np.r_[t_start, fix_t, t_end]
    fill = []
    for a, b in zip(anchors[:-1], anchors[1:], strict=True):
        n = int(np.floor((b - a) / interval + 1e-9))
        if n >= 2:
            fill.append(a + interval * np.arange(1, n))
    epochs = np.unique(np.concatenate([fix_t, *fill])) if fill else np.unique(fix_t)
    return epochs


def build_timeline(imu: ImuData, epochs: np.ndarray, t_from: float, t_to: float):
    """IMU samples within [t_from, t_to] merged with the epochs (IMU linearly interpolated).

    Returns (t, gyro, accel, node_epoch) ordered from t_from to t_to (decreasing when
    t_to < t_from), node_epoch[i] = epoch index or -1. The nodes are t_from, t_to, the
    samples strictly between them and the epochs in [t_from, t_to] (one node per time).
    """
    lo, hi = min(t_from, t_to), max(t_from, t_to)
    s_lo = int(np.searchsorted(imu.t, lo, side="right"))
    s_hi = max(int(np.searchsorted(imu.t, hi, side="left")), s_lo)
    e_lo = int(np.searchsorted(epochs, lo, side="left"))
    e_hi = int(np.searchsorted(epochs, hi, side="right"))
    inner = epochs[e_lo:e_hi]
    inner = inner[(inner > lo) & (inner < hi)]
    at = np.minimum(np.searchsorted(imu.t, inner), imu.t.size - 1)
    n_nodes = 2 + (s_hi - s_lo) + int(np.count_nonzero(imu.t[at] != inner))
    t = np.empty(n_nodes)
    gyro = np.empty((n_nodes, 3))
    accel = np.empty((n_nodes, 3))
    node_epoch = np.empty(n_nodes, dtype=np.int64)
    c = np.ascontiguousarray
    written = timeline_into(c(imu.t, float), c(imu.gyro, float), c(imu.accel, float),
                            c(epochs, float),
                            float(lo), float(hi), s_lo, s_hi, e_lo, e_hi, bool(t_to < t_from),
                            t, gyro, accel, node_epoch)
    if written != n_nodes:
        raise AssertionError(f"timeline of {written} nodes, {n_nodes} expected")
    return t, gyro, accel, node_epoch


# A Gauss-Markov process with this time constant is a random walk over any flight.
_RANDOM_WALK_TAU_S = 1e12


def _noise_vector(config: FilterConfig) -> np.ndarray:
    """(ARW, VRW, sigma_ba, tau_ba, sigma_bg, tau_bg) of the bias-error model in SI.

    "gauss_markov": the bias error decays with tau; "random_walk": it keeps the random
    constant (no decay) and is driven by the Gauss-Markov part's short-term density
    2 sigma^2 / tau, so unresolved turn-on bias uncertainty is never forgotten.
    """
    m = config.imu
    biases = [(m.accel_bias_gm_sigma_si, m.accel_bias_gm_tau_s),
              (m.gyro_bias_gm_sigma_si, m.gyro_bias_gm_tau_s)]
    if config.bias_error_model == "random_walk":
        biases = [(s * np.sqrt(_RANDOM_WALK_TAU_S / tau), _RANDOM_WALK_TAU_S) for s, tau in biases]
    elif config.bias_error_model != "gauss_markov":
        raise ValueError(f"filter.bias_error_model: {config.bias_error_model!r}; expected "
                         "'random_walk' or 'gauss_markov'")
    (sig_a, tau_a), (sig_g, tau_g) = biases
    return np.array([m.gyro_arw_si, m.accel_vrw_si, sig_a, tau_a, sig_g, tau_g])


def feedback_sigmas(config: FilterConfig, direction: int, n_error: int = 15) -> np.ndarray:
    """Per-state sigma below which a block is fed back into the nominal state.

    The forward filter starts from an alignment whose nominal may be degrees off, so it
    feeds back everything at once (the usual closed loop). The backward filter starts
    on the forward estimate, a better nominal than its own early estimates, so it keeps
    attitude and biases in its error state until they are known to the configured level.
    The GNSS error states (n_error 18) are linear: always fed back.
    """
    if direction > 0:
        return np.full(n_error, np.inf)
    m = config.imu
    sig_ba = np.hypot(m.accel_bias_constant_si, m.accel_bias_gm_sigma_si)
    sig_bg = np.hypot(m.gyro_bias_constant_si, m.gyro_bias_gm_sigma_si)
    f = config.backward_feedback_bias_sigma_factor
    return np.r_[[np.inf] * 6, [config.backward_feedback_max_sigma_attitude_deg * DEG] * 3,
                 [f * sig_ba] * 3, [f * sig_bg] * 3, [np.inf] * (n_error - 15)]


def bridge_noise(imu: ImuData, t_nodes: np.ndarray, config: FilterConfig) -> np.ndarray:
    """(n, 2) extra gyro and accel variance densities for the timeline intervals inside IMU
    gaps (longer than ``max_imu_gap_s``), which the timeline bridges by interpolation.

    The interpolated reading misses the motion during the gap: modelled as an error
    constant over the gap with the sigma of the readings in the second on either side, it
    adds sigma^2 T^2 of angle (velocity) variance over a gap of length T, a white density
    of sigma^2 T spread over the gap.
    """
    extra = np.zeros((t_nodes.size, 2))
    dt = np.diff(imu.t)
    for i in np.flatnonzero(dt > config.max_imu_gap_s):
        t_a, t_b = imu.t[i], imu.t[i + 1]
        near = slice(int(np.searchsorted(imu.t, t_a - 1.0)),
                     int(np.searchsorted(imu.t, t_b + 1.0, side="right")))
        length = float(t_b - t_a)
        sig_g = float(np.max(np.std(imu.gyro[near], axis=0)))
        sig_a = float(np.max(np.std(imu.accel[near], axis=0)))
        # node i's interval ends at node i: inside the gap when it ends in (t_a, t_b]
        inside = (t_nodes > t_a) & (t_nodes <= t_b) if t_nodes[-1] >= t_nodes[0] else (
            (t_nodes >= t_a) & (t_nodes < t_b))
        extra[inside] += [sig_g**2 * length, sig_a**2 * length]
    return extra


def run_filter(imu: ImuData, fixes: PreparedFixes, epochs: np.ndarray, x0: np.ndarray,
               P0: np.ndarray, config: FilterConfig, t_from: float, t_to: float,
               dx0: np.ndarray | None = None, gate: float | None = None) -> FilterRecords:
    """One pass from ``t_from`` (state x0, covariance P0) to ``t_to`` over the epochs.

    ``gate`` overrides the configured chi-square threshold (np.inf: accept every fix).
    """
    return run_pass(imu, fixes, epochs, x0, P0, config, t_from, t_to, dx0, gate)[0]


def run_pass(imu: ImuData, fixes: PreparedFixes, epochs: np.ndarray, x0: np.ndarray,
             P0: np.ndarray, config: FilterConfig, t_from: float, t_to: float,
             dx0: np.ndarray | None = None, gate: float | None = None,
             reset_after_s: float = np.inf) -> tuple[FilterRecords, int]:
    """:func:`run_filter` that stops at the epoch where fixes have been rejected in a row for
    ``reset_after_s`` (see :func:`blends.navigation.engine.run_kernel`); returns the
    records (NaN past a stop) and that epoch, or -1.
    """
    t, gyro, accel, node_epoch = build_timeline(imu, epochs, t_from, t_to)
    n_error = np.shape(P0)[0]
    if n_error != 15 and n_error != gnss_error.error_dimension(config):
        raise ValueError(f"a {n_error}-state covariance with filter.gnss_error_state "
                         f"{config.gnss_error_state!r}")
    k = epochs.size
    fix_idx = np.searchsorted(epochs, fixes.t)
    valid = (fix_idx < k) & (epochs[np.minimum(fix_idx, k - 1)] == fixes.t)
    fix_ok = np.zeros(k, dtype=bool)
    fix_ok[fix_idx[valid]] = True
    cols = {}
    for name in ("lat", "lon", "alt"):
        arr = np.zeros(k)
        arr[fix_idx[valid]] = getattr(fixes, name)[valid]
        cols[name] = arr
    var = np.ones((k, 3))
    var[fix_idx[valid]] = fixes.var_ned[valid]
    out = run_records(t, gyro, accel, node_epoch, k, fix_ok, cols["lat"], cols["lon"],
                      cols["alt"], var, np.asarray(x0, dtype=float),
                      np.zeros(n_error) if dx0 is None else np.asarray(dx0, dtype=float),
                      np.asarray(P0, dtype=float), np.asarray(config.lever_arm_m, dtype=float),
                      _noise_vector(config), config.gating_threshold if gate is None else gate,
                      1.0 / config.covariance_rate_hz,
                      feedback_sigmas(config, 1 if t_to > t_from else -1, n_error),
                      bridge_noise(imu, t, config), float(reset_after_s),
                      gnss_error.kernel_parameters(config))
    arrays = dict(zip(RECORD_FIELDS, out[:-1], strict=True))
    return FilterRecords(t=epochs.copy(), has_fix=fix_ok, direction=1 if t_to > t_from else -1,
                         **arrays), int(out[-1])


def imu_gaps(imu: ImuData, limit_s: float) -> list[tuple[float, float]]:
    """(time, length) of every IMU interval longer than the limit (bridged, and reported)."""
    dt = np.diff(imu.t)
    idx = np.flatnonzero(dt > limit_s)
    return [(float(imu.t[i]), float(dt[i])) for i in idx]


def heading_sensitivity(records: FilterRecords, min_sigma: float) -> tuple[float, float | None]:
    """Largest horizontal position change per radian of heading error, and its epoch's time,
    over the epochs whose heading sigma exceeds ``min_sigma`` (rad); (0.0, None) if none.

    It is the regression of the horizontal position error on the heading error in the
    filter's own prior covariance, |P_h,psi| / P_psi,psi: small while fixes follow each
    other, as large as the motion (and drift) since the last fix across an outage. With
    an unresolved heading it says how far the inertial solution between the fixes can
    be off: a heading wrong by a radian moves it that far.
    """
    P = records.P_prior
    var_psi = P[:, 8, 8]
    loose = np.flatnonzero(np.isfinite(var_psi) & (var_psi > min_sigma**2))
    if loose.size == 0:
        return 0.0, None
    per_rad = np.hypot(P[loose, 0, 8], P[loose, 1, 8]) / var_psi[loose]
    worst = int(np.argmax(per_rad))
    return float(per_rad[worst]), float(records.t[loose[worst]])


def offered_fixes(records: FilterRecords) -> np.ndarray:
    """(K,) the epochs whose fix was offered to the filter (accepted or rejected)."""
    return records.has_fix & np.isfinite(records.innovation).all(axis=1)


def normalized_innovations(records: FilterRecords) -> np.ndarray:
    """NIS of every offered fix (accepted or rejected), NaN elsewhere."""
    nis = np.full(len(records), np.nan)
    used = offered_fixes(records)
    nu, S = records.innovation[used], records.S[used]
    nis[used] = np.einsum("ki,ki->k", nu, np.linalg.solve(S, nu[..., None])[..., 0])
    return nis


def windowed_nis(records: FilterRecords, t_from: float, window_s: float,
                 probability: float = 0.99) -> dict:
    """Mean NIS over consecutive windows after ``t_from`` against its chi-square band.

    With n fixes in a window, n times the mean NIS is chi-square with 3n degrees of
    freedom for a consistent filter; a window outside the two-sided ``probability`` band
    is too confident (above) or too cautious (below). Windows with fewer than 3 fixes
    are skipped (outages).
    """
    nis = normalized_innovations(records)
    ok = np.isfinite(nis) & (records.t > t_from)
    t, v = records.t[ok], nis[ok]
    out = {"window_s": float(window_s), "probability": probability, "windows": 0,
           "mean": float(np.mean(v) / 3.0) if v.size else None,
           "fraction_windows_outside_band": 0.0, "fraction_windows_above_band": 0.0,
           "max_window_mean": None}
    if v.size == 0:
        return out
    idx = np.floor((t - t[0]) / window_s).astype(np.int64)
    sums = np.bincount(idx, weights=v)
    counts = np.bincount(idx)
    keep = counts >= 3
    sums, counts = sums[keep], counts[keep]
    if counts.size == 0:
        return out
    lo = chi2_ppf(0.5 * (1.0 - probability), 3 * counts)
    hi = chi2_ppf(0.5 * (1.0 + probability), 3 * counts)
    out.update(windows=int(counts.size),
               fraction_windows_outside_band=float(np.mean((sums < lo) | (sums > hi))),
               fraction_windows_above_band=float(np.mean(sums > hi)),
               max_window_mean=float(np.max(sums / counts) / 3.0))
    return out


# Two-sided probability of the chi-square band a window's NIS is held to before the fix
# variances in it are raised (the quality object's band).
ADAPTIVE_NIS_PROBABILITY = 0.99
ADAPTIVE_MIN_FIXES = 3  # fewest accepted fixes in a window to match covariances over
ADAPTIVE_PASSES = 3  # forward passes with raised variances, at most
CHI2_1_MEDIAN = 0.454936  # median of the chi-square distribution with 1 degree of freedom


def adapted_fix_variances(records: FilterRecords, fixes: PreparedFixes, window_s: float,
                          t_from: float = -np.inf, skip: np.ndarray | None = None
                          ) -> tuple[np.ndarray, dict]:
    """Fix variances raised where the innovations are larger than the filter expects.

    The accepted fixes are grouped in consecutive windows of ``window_s``; when n times a
    window's mean NIS is above the upper edge of its two-sided chi-square band (3n degrees
    of freedom, ``ADAPTIVE_NIS_PROBABILITY``), the measurement noise is matched to the
    innovations (covariance matching, with medians for robustness to outliers): per axis,
    R_hat = median(nu^2) / CHI2_1_MEDIAN - median(S - R), and every fix's variance in the
    window is multiplied by max(1, R_hat / median(R)). A
    variance never drops below the configured or reported one. Epochs flagged in
    ``skip`` (a divergence before a reset: the filter is off, not the fixes) and those up
    to ``t_from`` (the alignment's: a heading still settling makes large innovations
    that the covariance accounts for only roughly) are left out.
    Returns the new variances (same order as ``fixes``) and the windows counted and raised.
    """
    var = fixes.var_ned.copy()
    summary = {"windows": 0, "windows_raised": 0}
    used = (records.has_fix & ~records.rejected & np.isfinite(records.innovation).all(axis=1)
            & (records.t > t_from))
    if skip is not None:
        used &= ~skip
    k = np.flatnonzero(used)
    if k.size == 0:
        return var, summary
    nis = normalized_innovations(records)[k]
    window = np.floor((records.t[k] - records.t[k[0]]) / window_s).astype(np.int64)
    fix_index = np.searchsorted(fixes.t, records.t[k])
    for w in np.unique(window):
        sel = window == w
        n = int(np.count_nonzero(sel))
        if n < ADAPTIVE_MIN_FIXES:
            continue
        summary["windows"] += 1
        if np.sum(nis[sel]) <= chi2_ppf(0.5 * (1.0 + ADAPTIVE_NIS_PROBABILITY), 3 * n):
            continue
        rows = fix_index[sel]
        r = var[rows]
        predicted = np.diagonal(records.S[k[sel]], axis1=1, axis2=2) - r  # H P- H^T
        # Medians, not means: a GNSS jump the gate let through is no receiver noise (the
        # median of nu^2 / sigma^2 is chi-square(1)'s, CHI2_1_MEDIAN, for Gaussian nu).
        r_hat = (np.median(records.innovation[k[sel]] ** 2, axis=0) / CHI2_1_MEDIAN
                 - np.median(predicted, axis=0))
        factor = np.maximum(1.0, r_hat / np.median(r, axis=0))
        var[rows] = r * factor
        summary["windows_raised"] += 1
    return var, summary


@dataclasses.dataclass
class ForwardResult:
    records: FilterRecords
    alignment: Alignment
    fixes: PreparedFixes
    epochs: np.ndarray
    imu_gaps: list[tuple[float, float]]
    seconds: float
    noise: NoiseModelChoice | None = None
    config: FilterConfig | None = None  # the configuration the pass ran with (noise used)
    resets: list[dict] = dataclasses.field(default_factory=list)  # t absolute, epoch, cause
    jumps: list[dict] = dataclasses.field(default_factory=list)  # withheld (withhold_jumps)
    divergence_unresolved: bool = False
    alignment_check: dict = dataclasses.field(default_factory=dict)
    warnings: list[str] = dataclasses.field(default_factory=list)
    diverged: np.ndarray | None = None  # (K,) epochs of the rejected stretches before resets
    t_first_imu: float | None = None  # the log's first IMU sample (quality times from it)
    # Horizontal distance the fixes travel while the heading stayed unknown (0: known, or
    # the vehicle never moved, when the heading does not matter to the position).
    heading_unknown_travel_m: float = 0.0
    # :func:`heading_sensitivity` while the heading sigma is above MOTION_MAX_HEADING_SIGMA
    # (m/rad, t absolute), and the distance per radian beyond which the heading matters.
    heading_sensitivity_m_rad: float = 0.0
    heading_sensitivity_t: float | None = None
    heading_sensitivity_limit_m: float = 0.0
    # windows, fixes_raised, max_sigma_factor of the adaptive GNSS noise (None: off)
    gnss_noise_adapted: dict | None = None

    @property
    def outliers(self) -> np.ndarray:
        """(K,) the epochs whose fix was rejected while the filter was consistent: outliers
        of the fixes (in the stretches before a reset the filter was the one off)."""
        rec = self.records
        return rec.rejected & ~self.diverged if self.diverged is not None else rec.rejected

    def quality(self, t_ref: float | None = None) -> dict:
        """JSON-ready verdict material (the ``quality`` object of summary.json).

        Times are seconds after ``t_ref`` (default: this pass's first IMU sample; a
        segment of a flight passes the flight's first sample). ``alignment.confidence`` is the
        fraction of fixes accepted (chi-square gate) in the check window that follows the
        alignment (``alignment.check_window``); 1.0 for a given heading with no fixes to
        check against.
        """
        t0 = t_ref if t_ref is not None else (
            float(self.records.t[0]) if self.t_first_imu is None else self.t_first_imu)
        a = self.alignment
        rec = self.records
        after = rec.t > a.t_aligned
        n_used = int(np.count_nonzero(rec.has_fix & ~rec.rejected))
        check = self.alignment_check
        nis = windowed_nis(rec, a.t_aligned, self.config.nis_window_s if self.config else 10.0)
        noise = (self.noise.summary() if self.noise is not None else
                 {"estimated": {}, "configured": {}, "used": "configured", "warnings": []})
        return {
            "alignment": {
                "method": a.method,
                "window": [float(a.window[0] - t0), float(a.window[1] - t0)],
                "confidence": float(check.get("accepted_fraction", 1.0)),
                "heading_source": a.heading_source,
                "heading_resolved": bool(a.heading_resolved),
                "heading_unresolved_why": a.heading_unresolved_why,
                "t_aligned": float(a.t_aligned - t0),
                "check_window": [float(w - t0) for w in check.get("window", (a.t_aligned,
                                                                               a.t_aligned))],
                "warnings": list(a.warnings),
            },
            "noise": noise,
            "fixes": {"used": n_used, "rejected": rec.n_rejected,
                      "rejected_after_alignment": int(np.count_nonzero(rec.rejected & after)),
                      "withheld_outages": int(self.fixes.n_withheld)},
            "resets": [{"t": float(r["t"] - t0), "cause": r["cause"]} for r in self.resets],
            "gnss_jumps": [{"t": j["t"] - t0, "end": j["end"] - t0, "fixes": j["fixes"],
                            "offset_ned_m": j["offset_ned_m"]} for j in self.jumps],
            "nis": nis,
            "imu_gaps_bridged": [{"t": float(t - t0), "length_s": float(d)}
                                 for t, d in self.imu_gaps],
            "divergence_unresolved": bool(self.divergence_unresolved),
            "gnss_noise_adapted": self.gnss_noise_adapted,
            "heading_unknown_travel_m": float(self.heading_unknown_travel_m),
            "heading_sensitivity": {
                "m_per_rad": float(self.heading_sensitivity_m_rad),
                "t": (None if self.heading_sensitivity_t is None
                      else float(self.heading_sensitivity_t - t0)),
                "limit_m_per_rad": float(self.heading_sensitivity_limit_m)},
            "warnings": list(self.warnings),
        }


# Negative log-likelihood lead of the best heading over the runner-up that counts as clear
# (a likelihood ratio of e^10).
BANK_MIN_MARGIN = 10.0
# The alignment is contradicted when fewer than this fraction of the fixes in the window
# that follows it pass the gate (with at least CHECK_MIN_FIXES fixes in it).
CHECK_MIN_ACCEPTED = 0.5
CHECK_MIN_FIXES = 10
CHECK_ALTERNATIVES = 3  # runner-up headings of the bank tried when the choice fails
OUTAGE_BREAK_S = 2.0  # a longer interval between fixes ends the check window


# The heading bank's and the alignment check's runs skip the vehicle's wait on the pad
# when the IMU shows it did not turn meanwhile; they then start this long before it leaves.
SHORT_RUN_LEAD_S = 10.0
SHORT_RUN_MAX_TURN_DEG = 3.0


def short_run_start(imu: ImuData, alignment: Alignment, config: FilterConfig) -> float:
    """Start of the heading bank's and the alignment check's runs: the alignment's time,
    or SHORT_RUN_LEAD_S before the IMU's rest ends (or the fixes show the vehicle leave,
    if sooner) when that rest lasted longer and the gyro, less its mean over the wait,
    integrates to under SHORT_RUN_MAX_TURN_DEG of turn from the alignment to that start.

    While the vehicle stands still its state is the alignment's and no heading is
    observable, so the candidates' runs differ only once it moves; a wait of minutes (a
    log that starts at power-on) would otherwise be filtered again for every candidate.
    The bank chooses among headings 360/n degrees apart, so a turn of a few degrees is
    well inside the sigma it gives the winner.
    """
    if alignment.method != "rest" or alignment.t_leave is None or alignment.gyro_rest is None:
        return alignment.t0
    i0 = int(np.searchsorted(imu.t, alignment.window[0]))
    still_until = min(float(alignment.t_leave), rest_end(imu, config, i0, alignment.t_leave))
    start = still_until - SHORT_RUN_LEAD_S
    if start <= alignment.t0 + SHORT_RUN_LEAD_S:  # a short wait: little to skip
        return alignment.t0
    # The turn about the mean rate of the whole wait: a 2 s window's bias estimate alone
    # would integrate to degrees over minutes.
    i0, i1 = (int(i) for i in np.searchsorted(imu.t, [alignment.t0, start]))
    i1 = min(i1, imu.t.size - 1)
    dt = np.diff(imu.t[i0:i1 + 1])[:, None]
    rate = imu.gyro[i0:i1]
    turn = np.cumsum((rate - np.sum(rate * dt, axis=0) / np.sum(dt)) * dt, axis=0)
    if turn.size and np.max(np.linalg.norm(turn, axis=1)) > np.radians(SHORT_RUN_MAX_TURN_DEG):
        return alignment.t0
    return start


def _negative_log_likelihood(records: FilterRecords) -> float:
    used = records.has_fix & np.isfinite(records.innovation).all(axis=1)
    nu, S = records.innovation[used], records.S[used]
    return float(np.sum(np.einsum("ki,kij,kj->k", nu, np.linalg.inv(S), nu))
                 + np.sum(np.linalg.slogdet(S)[1]))


def select_heading(imu: ImuData, fixes: PreparedFixes, epochs: np.ndarray,
                   alignment: Alignment, config: FilterConfig
                   ) -> tuple[Alignment, list[Alignment]]:
    """Initial heading from a bank of filters: the candidate whose fixes fit best, and the
    other candidates well away from it, best first.

    Candidates are the motion fit or the in-motion solution (if any) and ``heading_bank``
    evenly spaced headings, each run with gating off from the alignment (or from shortly
    before the vehicle leaves the pad: :func:`short_run_start`) to
    ``heading_alignment_window_s`` after it leaves; the one with the
    smallest innovation negative log-likelihood wins. Every motion a quadrotor flies makes
    the wrong headings disagree with the fixes sooner or later, including straight legs
    while the yaw rotates, where the closed-form fit has no information.
    ``alignment.t_aligned`` is set to the end of the window used.
    """
    n = config.heading_bank
    if n <= 0 or alignment.heading_source == "given" or alignment.t_leave is None:
        return alignment, []
    half_spacing = np.pi / n
    motion_yaw = rotation.dcm_to_euler(rotation.quat_to_dcm(alignment.x0[6:10]))[2]
    own = alignment.heading_source in ("motion", "in_motion")
    candidates = ([(float(motion_yaw), float(alignment.sigma0[8]), alignment.heading_source)]
                  if own else [])
    candidates += [(2.0 * np.pi * i / n, half_spacing, "bank") for i in range(n)]
    # A window that shows no clear winner (hover, straight flight) is doubled, twice.
    window_s = config.heading_alignment_window_s
    t_start = short_run_start(imu, alignment, config)
    for _ in range(3):
        t_end = min(float(epochs[-1]), alignment.t_leave + window_s)
        window = epochs[(epochs >= t_start) & (epochs <= t_end)]
        if window.size < 10:
            return alignment, []
        scores = []
        for yaw, sigma, _ in candidates:
            trial = alignment.with_heading(yaw, max(sigma, half_spacing), "bank")
            rec = run_filter(imu, fixes, window, *gnss_error.forward_prior(
                trial.x0, np.diag(trial.sigma0**2), config), config, t_start,
                float(window[-1]), gate=np.inf)
            scores.append(_negative_log_likelihood(rec))
        # The lead over the best candidate well away from the winner (its neighbours
        # bracket the same heading and score alike).
        yaws = np.array([c[0] for c in candidates])
        best = int(np.argmin(scores))
        far = np.abs(np.angle(np.exp(1j * (yaws - yaws[best])))) > np.pi / 4
        margin = float(np.min(np.asarray(scores)[far]) - scores[best])
        if margin > BANK_MIN_MARGIN or t_end >= float(epochs[-1]):
            break
        window_s *= 2.0
    yaw, sigma, source = candidates[best]
    out = alignment.with_heading(yaw, sigma, source)
    # The bank supersedes the closed-form fit, so its quality warning no longer applies.
    out.warnings = [w for w in out.warnings if not w.startswith("heading alignment fit")]
    out.heading_quality = margin
    # Without a clear winner the bank's best is a guess with the bank's spacing for sigma,
    # unless the fit or solve it confirms had resolved the heading on its own.
    out.heading_resolved = bool(margin > BANK_MIN_MARGIN or (
        source != "bank" and alignment.heading_resolved and sigma <= MOTION_MAX_HEADING_SIGMA))
    out.heading_unresolved_why = ""
    if not out.heading_resolved:
        out.heading_unresolved_why = (f"the heading bank found no clear winner (likelihood "
                                      f"margin {margin:.1f}, {BANK_MIN_MARGIN:g} needed)")
        out.warnings.append(f"{out.heading_unresolved_why}: heading not resolved")
    out.t_aligned = float(window[-1])
    others = [i for i in np.argsort(scores) if far[i]]
    alternatives = []
    for i in others[:CHECK_ALTERNATIVES]:
        alt = alignment.with_heading(candidates[i][0], half_spacing, "bank")
        alt.t_aligned = out.t_aligned
        alt.heading_resolved = out.heading_resolved
        alt.heading_unresolved_why = out.heading_unresolved_why
        alternatives.append(alt)
    return out, alternatives


def _check_departure_seen(alignment: Alignment, fixes: PositionFixes,
                          rest: np.ndarray | None, window_s: float) -> None:
    """Mark the heading unresolved when the vehicle left its rest ``rest`` (start, end
    times) unseen, during a gap of more than OUTAGE_BREAK_S in the fixes, and the fixes
    after the gap show no horizontal motion (farther than :func:`departure_distance`
    from the first of them) within ``window_s`` or up to the end of the heading's window.

    The heading then rests on where the fixes find the vehicle after the gap: the bank's
    candidates differ by where their linearized filters land after it (a heading tens of
    degrees off is outside their model); that says little about the heading.
    """
    if rest is None or not alignment.heading_resolved or alignment.heading_source == "given":
        return
    departure = leave_time(fixes, float(rest[1]), t_rest_start=float(rest[0]))
    if departure is None:
        return
    before = fixes.t[fixes.t < departure]
    unseen = float(departure - before[-1]) if before.size else 0.0
    # Motion the fixes show after the gap, within the heading's window, resolves it.
    after = (fixes.t >= departure) & (fixes.t <= max(alignment.t_aligned, departure
                                                     + window_s))
    p = earth.geodetic_to_ned(fixes.lat[after], fixes.lon[after], fixes.alt[after],
                              (fixes.lat[after][0], fixes.lon[after][0], fixes.alt[after][0]))
    moved = np.max(np.hypot(p[:, 0], p[:, 1])) > departure_distance(fixes)
    if unseen > OUTAGE_BREAK_S and not moved:
        alignment.heading_resolved = False
        alignment.heading_unresolved_why = (f"the vehicle left the pad unseen, during a "
                                            f"{unseen:.0f} s gap in the fixes")
        alignment.warnings.append(f"{alignment.heading_unresolved_why}: the heading chosen "
                                  "after it is not resolved")


def check_alignment(imu: ImuData, fixes: PreparedFixes, epochs: np.ndarray,
                    alignment: Alignment, config: FilterConfig) -> dict:
    """How well the fixes that follow the alignment agree with it.

    The filter runs with its gate from the alignment to ``heading_alignment_window_s``
    past ``alignment.t_aligned``; returns the fraction of the fixes in that check window
    that pass the gate, their number and the window.
    """
    t_a = alignment.t_aligned
    t_end = min(float(epochs[-1]), t_a + config.heading_alignment_window_s)
    t_start = short_run_start(imu, alignment, config)
    window = epochs[(epochs >= t_start) & (epochs <= t_end)]
    if window.size < 2:
        return {"accepted_fraction": 1.0, "fixes": 0, "window": (t_a, t_end)}
    rec = run_filter(imu, fixes, window, *gnss_error.forward_prior(
        alignment.x0, np.diag(alignment.sigma0**2), config), config, t_start,
        float(window[-1]))
    sel = rec.has_fix & (rec.t > t_a)
    # Only the fixes that follow without a break: after an outage a loose heading may
    # rightly leave the filter off for a while (the resets deal with that), which says
    # nothing about the heading chosen.
    t_fix = rec.t[sel]
    breaks = np.flatnonzero(np.diff(np.r_[t_a, t_fix]) > OUTAGE_BREAK_S)
    if breaks.size:
        sel &= rec.t < (t_fix[breaks[0]] if breaks[0] < t_fix.size else np.inf)
    n = int(np.count_nonzero(sel))
    frac = float(np.mean(~rec.rejected[sel])) if n else 1.0
    return {"accepted_fraction": frac, "fixes": n, "window": (t_a, t_end)}


def _choose_checked(imu, fixes, epochs, alignment, alternatives, config):
    """The first of the bank's choice and its runners-up that the following fixes accept."""
    tried = []
    for cand in [alignment, *alternatives]:
        check = check_alignment(imu, fixes, epochs, cand, config)
        tried.append((cand, check))
        if check["fixes"] < CHECK_MIN_FIXES or check["accepted_fraction"] >= CHECK_MIN_ACCEPTED:
            if cand is not alignment:
                cand.warnings.append(
                    f"the first heading choice was contradicted by the fixes that followed "
                    f"({tried[0][1]['accepted_fraction'] * 100:.0f} % accepted); a runner-up "
                    f"of the bank passed ({check['accepted_fraction'] * 100:.0f} %)")
            return cand, check
    first = tried[0][1]
    yaw = np.degrees(rotation.dcm_to_euler(rotation.quat_to_dcm(alignment.x0[6:10]))[2])
    raise AlignmentError(
        f"alignment ({alignment.method}, heading {yaw:.0f} deg from {alignment.heading_source}) "
        f"is contradicted by the GNSS fixes that follow it: only "
        f"{first['accepted_fraction'] * 100:.0f} % of {first['fixes']} fixes between "
        f"{first['window'][0] - imu.t[0]:.1f} s and {first['window'][1] - imu.t[0]:.1f} s "
        f"pass the gate, and no other heading of the bank does better than "
        f"{max(c[1]['accepted_fraction'] for c in tried) * 100:.0f} %; check the IMU axes "
        "and units, the lever arm and the GNSS time")


def _navigate_back(imu: ImuData, alignment: Alignment, config: FilterConfig):
    """State and covariance at the first IMU sample when the alignment is later.

    Reverse-time mechanization and covariance propagation from the alignment back to the
    log's start, without fixes (they are the forward filter's, and a fix may count once).
    """
    t0 = float(imu.t[0])
    x0, P0 = gnss_error.forward_prior(alignment.x0, np.diag(alignment.sigma0**2), config)
    if alignment.t0 <= t0:
        return x0, P0
    empty = PreparedFixes(*(np.zeros(0) for _ in range(4)), np.zeros((0, 3)), 0)
    rec = run_filter(imu, empty, np.array([t0]), x0, P0, config, alignment.t0, t0)
    return boxplus(rec.x_prior[0], rec.dx_prior[0]), rec.P_prior[0]


# Covariance of the forward records in the stretch of rejected fixes before a reset is
# multiplied by this: those estimates are known to be off, so the smoothers lean on the
# backward filter there (sigma x100).
DIVERGED_COVARIANCE_SCALE = 1e4
_RESET_FIT_S = 3.0  # the reset's position and velocity: line fit to the last fixes


def _reset_state(imu, fixes, records, k, config):
    """Nominal state and covariance at epoch k from the fixes, and the reset's cause."""
    t_k = float(records.t[k])
    x_prior = boxplus(records.x_prior[k], records.dx_prior[k])
    P_prior = records.P_prior[k]
    ref = (float(x_prior[0]), float(x_prior[1]), float(x_prior[2]))
    recent = (fixes.t < t_k) & (fixes.t >= t_k - _RESET_FIT_S)
    if np.count_nonzero(recent) < 3:
        recent = (fixes.t < t_k) & (fixes.t >= t_k - config.divergence_reset_after_s)
    p = earth.geodetic_to_ned(fixes.lat[recent], fixes.lon[recent], fixes.alt[recent], ref)
    tau = fixes.t[recent] - t_k
    a = np.column_stack([np.ones_like(tau), tau])
    coef, *_ = np.linalg.lstsq(a, p, rcond=None)
    cov_ab = np.linalg.inv(a.T @ a)
    var_fix = np.median(fixes.var_ned[recent], axis=0)
    resid = p - a @ coef
    var_fit = np.maximum(var_fix, np.mean(resid**2, axis=0))
    x = x_prior.copy()
    P = np.zeros(P_prior.shape)
    P[9:15, 9:15] = P_prior[9:15, 9:15]
    P[6:9, 6:9] = P_prior[6:9, 6:9]
    why = f"fixes rejected for {config.divergence_reset_after_s:.0f} s"
    cause = f"{why}: position and velocity reset"
    try:
        realigned = align_in_motion(imu, PositionFixes(fixes.t, fixes.lat, fixes.lon,
                                                       fixes.alt, fixes.var_ned),
                                    config, t_start=t_k)
    except AlignmentError:
        realigned = None
    if realigned is not None:
        psi = rotation.so3_log(rotation.quat_to_dcm(realigned.x0[6:10]) @ dcm_nb(x_prior).T)
        sig = np.sqrt(np.diag(P_prior)[6:9] + realigned.sigma0[6:9] ** 2)
        if np.any(np.abs(psi) > 3.0 * sig):
            x[6:10] = realigned.x0[6:10]
            x[13:16] = realigned.x0[13:16]
            P[6:9, 6:9] = np.diag(realigned.sigma0[6:9] ** 2)
            P[12:15, 12:15] = np.diag(np.maximum(realigned.sigma0[12:15] ** 2,
                                                 np.diag(P_prior)[12:15]))
            off = np.degrees(np.linalg.norm(psi))
            cause = (f"{why}: attitude re-aligned in motion ({off:.1f} deg off), position "
                     "and velocity reset")
    lever = dcm_nb(x) @ np.asarray(config.lever_arm_m)
    if P.shape[0] > 15:
        # The fixes' line carries the GNSS error: the position is the line less the
        # estimated b, its error -(b error) plus the line's own.
        lever = lever + x[16:19]
        P_bb = P_prior[15:18, 15:18]
        P[15:18, 15:18] = P_bb
        P[0:3, 0:3] += P_bb
        P[0:3, 15:18] = -P_bb
        P[15:18, 0:3] = -P_bb
    lat, lon, h = earth.ned_to_geodetic(coef[0] - lever, ref)
    x[0], x[1], x[2] = float(lat), float(lon), float(h)
    x[3:6] = coef[1]
    P[0:3, 0:3] += np.diag(var_fit)
    # A line over the last seconds misses the acceleration: at least 1 m/s.
    P[3:6, 3:6] = np.diag(var_fit * cov_ab[1, 1] + 1.0)
    return x, P, cause


# Innovations are back to normal where two fixes in a row have a NIS below this quantile.
_ONSET_NIS_PROBABILITY = 0.99


def _divergence_onset(records: FilterRecords, stop: int) -> int:
    """First epoch of the divergence that ends in a reset at ``stop``: after the last two
    fixes in a row whose NIS is normal (a divergence grows through fixes still accepted
    with large innovations before the gate rejects them all), 0 when there are none."""
    offered = np.flatnonzero(records.has_fix[:stop])
    normal = normalized_innovations(records)[offered] <= chi2_ppf(_ONSET_NIS_PROBABILITY, 3)
    pairs = np.flatnonzero(normal[1:] & normal[:-1])
    return int(offered[pairs[-1] + 1]) + 1 if pairs.size else 0


def _divergence_onset_backward(records: FilterRecords, stop: int) -> int:
    """:func:`_divergence_onset` of a backward pass (epochs processed from the end): the
    last epoch of the divergence that ends at ``stop``, counted from the end."""
    rev = dataclasses.replace(records, **{
        name: getattr(records, name)[::-1] for name in ("t", "has_fix", "innovation", "S")})
    return len(records) - 1 - _divergence_onset(rev, len(records) - 1 - stop)


def _splice_records(records: FilterRecords, new: FilterRecords, epochs: slice) -> None:
    """Overwrite the per-epoch arrays of ``records`` at ``epochs`` with those of ``new``
    (a pass restarted there)."""
    for field in dataclasses.fields(FilterRecords):
        value = getattr(records, field.name)
        if isinstance(value, np.ndarray) and value.shape[:1] == (len(records),):
            value[epochs] = getattr(new, field.name)[epochs]


def _run_with_resets(imu, fixes, epochs, x_start, P_start, config):
    """The forward pass, reset from the fixes whenever they are rejected for too long.

    A reset at epoch k starts a new pass there: the records from k on are the new pass's,
    ``Phi[k] = 0`` and ``Qd[k] = P-_k`` (no dynamic link across the jump: the RTSS does not
    smooth across it), and the forward covariances of the divergence before it (from its
    onset, :func:`_divergence_onset`) are scaled by ``DIVERGED_COVARIANCE_SCALE``.
    """
    t_end = float(imu.t[-1])
    records, stop = run_pass(imu, fixes, epochs, x_start, P_start, config, float(imu.t[0]),
                             t_end, reset_after_s=config.divergence_reset_after_s)
    resets: list[dict] = []
    diverged = np.zeros(len(records), dtype=bool)
    while stop >= 0:
        x, P, cause = _reset_state(imu, fixes, records, stop, config)
        resets.append({"t": float(records.t[stop]), "epoch": int(stop), "cause": cause})
        first_bad = _divergence_onset(records, stop)
        for name in ("P_prior", "P_post"):
            getattr(records, name)[first_bad:stop] *= DIVERGED_COVARIANCE_SCALE
        diverged[first_bad:stop + 1] = True
        budget = np.inf if len(resets) >= config.max_resets else config.divergence_reset_after_s
        new, stop = run_pass(imu, fixes, epochs, x, P, config, float(records.t[stop]), t_end,
                             reset_after_s=budget)
        k = resets[-1]["epoch"]
        _splice_records(records, new, slice(k, None))
        records.Phi[k] = 0.0
        records.Qd[k] = records.P_prior[k]
    return records, resets, diverged


def _divergence_unresolved(records: FilterRecords, config: FilterConfig, t_from: float) -> bool:
    """Fixes still rejected in a row for longer than the reset time once resets are spent,
    or at the end of the flight."""
    offered = np.flatnonzero(records.has_fix & (records.t > t_from))
    run_start = None
    for k in offered:
        if records.rejected[k]:
            run_start = records.t[k] if run_start is None else run_start
            if records.t[k] - run_start >= config.divergence_reset_after_s:
                return True
        else:
            run_start = None
    return False


def forward_filter(imu: ImuData, gnss: PositionFixes, config: FilterConfig,
                   outages: tuple[tuple[float, float], ...] = ()) -> ForwardResult:
    """Align and run the closed-loop forward EKF over the whole IMU span.

    Alignment at the first rest interval of the log (anywhere in its first
    ``rest_search_s``), else in motion; the heading chosen is checked against the fixes
    that follow. With the alignment later than the log's start, the state is navigated
    back to the start, so the whole log is filtered. The IMU white noise is the flight's
    own unless ``imu_noise: configured``. Raises :class:`AlignmentError` when the data
    allow no alignment the fixes accept.
    """
    start = time.perf_counter()
    fixes = prepare_fixes(gnss, config, outages)
    jumps: list[dict] = []
    if config.gnss_jumps == "withhold":
        fixes, jumps = withhold_jumps(fixes)
    if fixes.t.size == 0:
        raise AlignmentError("no GNSS fixes left to align with (outages cover them all?)")
    n_inside = int(np.count_nonzero((fixes.t >= imu.t[0]) & (fixes.t <= imu.t[-1])))
    if n_inside < CHECK_MIN_FIXES:
        raise AlignmentError(
            f"only {n_inside} GNSS fixes fall inside the IMU log's time span "
            f"[{imu.t[0]:.3f}, {imu.t[-1]:.3f}] s (fixes span [{fixes.t[0]:.3f}, "
            f"{fixes.t[-1]:.3f}] s): check that the IMU and GNSS logs cover the same time")
    fix_view = PositionFixes(fixes.t, fixes.lat, fixes.lon, fixes.alt, fixes.var_ned)
    rest = find_rest(imu, config)
    gyro_bias, accel_bias = (None, None)
    if rest is not None:
        window = slice(rest[0], rest[1] + 1)
        gyro_bias, accel_bias = rest_bias_figures(
            imu.gyro[window].mean(axis=0), imu.accel[window].mean(axis=0),
            float(earth.normal_gravity(fixes.lat[0], fixes.alt[0])))
    noise = choose_noise_model(imu, config, gyro_bias, accel_bias)
    cfg = dataclasses.replace(config, imu=noise.used)
    alignment = align(imu, fix_view, cfg, rest)
    if alignment.method == "in_motion" and cfg.imu_noise == "estimated":
        bg_deg_h = float(np.max(np.abs(alignment.x0[13:16])) / DEG * 3600.0)
        noise.gyro_bias_deg_h = bg_deg_h
        noise.used = widen_bias_priors(noise.used, bg_deg_h, None, noise.warnings)
        cfg = dataclasses.replace(config, imu=noise.used)
    epochs = record_epochs(fixes.t, imu.t[0], imu.t[-1], cfg.record_interval_s)
    alignment, alternatives = select_heading(imu, fixes, epochs, alignment, cfg)
    alignment, check = _choose_checked(imu, fixes, epochs, alignment, alternatives, cfg)
    _check_departure_seen(alignment, fix_view, None if rest is None else imu.t[list(rest)],
                          cfg.heading_alignment_window_s)
    x_start, P_start = _navigate_back(imu, alignment, cfg)
    records, resets, diverged = _run_with_resets(imu, fixes, epochs, x_start, P_start, cfg)
    warnings = list(noise.warnings)
    adapted = None
    if cfg.adaptive_gnss_noise:
        original = fixes.var_ned
        # The gate truncates the innovations matched, so one pass under-corrects: again
        # while a window is still above its band.
        for _ in range(ADAPTIVE_PASSES):
            var, step = adapted_fix_variances(records, fixes, cfg.nis_window_s,
                                              alignment.t_aligned, diverged)
            adapted = adapted or step
            if not step["windows_raised"]:
                break
            fixes = dataclasses.replace(fixes, var_ned=var)
            records, resets, diverged = _run_with_resets(imu, fixes, epochs, x_start,
                                                         P_start, cfg)
        raised = np.any(fixes.var_ned > original, axis=1)
        adapted = {"windows": adapted["windows"],
                   "fixes_raised": int(np.count_nonzero(raised)),
                   "max_sigma_factor": float(np.sqrt(np.max(fixes.var_ned / original)))}
        if adapted["fixes_raised"]:
            warnings.append(
                f"GNSS fix sigmas raised by covariance matching for {adapted['fixes_raised']} "
                f"of {fixes.t.size} fixes (windows of {cfg.nis_window_s:g} s, up to "
                f"{adapted['max_sigma_factor']:.1f}x): the fixes are noisier than reported")
    gaps = imu_gaps(imu, cfg.max_imu_gap_s)
    long_gaps = [g for g in gaps if g[1] > cfg.imu_bridge_max_s]
    if long_gaps:
        longest = max(g[1] for g in long_gaps)
        warnings.append(f"{len(long_gaps)} IMU gap(s) longer than filter.imu_bridge_max_s = "
                        f"{cfg.imu_bridge_max_s:g} s bridged (longest {longest:.1f} s)")
    for j in jumps:
        warnings.append(
            f"GNSS jump: the {j['fixes']} fixes from t = {j['t'] - imu.t[0]:.1f} to "
            f"{j['end'] - imu.t[0]:.1f} s were off by {np.linalg.norm(j['offset_ned_m']):.1f} m "
            "(the track steps away and back); withheld from the filters")
    for r in resets:
        warnings.append(f"filter reset at t = {r['t'] - imu.t[0]:.1f} s: {r['cause']}")
    travel = (horizontal_travel(fix_view, alignment.pad)
              if alignment.heading_source == "none" else 0.0)
    if travel:
        warnings.append(f"the heading stayed unknown while the fixes moved {travel:.0f} m "
                        "horizontally")
    if not alignment.heading_resolved:
        warnings.append(f"heading not resolved ({alignment.heading_unresolved_why}): the "
                        "heading of the attitude written is unreliable, whatever its sigma")
    sensitivity, t_sensitive = heading_sensitivity(records, MOTION_MAX_HEADING_SIGMA)
    unresolved = _divergence_unresolved(records, cfg, alignment.t_aligned)
    if unresolved:
        warnings.append("fixes are still rejected for longer than "
                        f"{cfg.divergence_reset_after_s:g} s in a row after "
                        f"{len(resets)} reset(s): divergence not resolved")
    return ForwardResult(records, alignment, fixes, epochs, gaps, time.perf_counter() - start,
                         noise=noise, config=cfg, resets=resets, jumps=jumps,
                         divergence_unresolved=unresolved, alignment_check=check,
                         warnings=warnings, diverged=diverged, t_first_imu=float(imu.t[0]),
                         heading_unknown_travel_m=travel,
                         heading_sensitivity_m_rad=sensitivity,
                         heading_sensitivity_t=t_sensitive,
                         heading_sensitivity_limit_m=departure_distance(fix_view),
                         gnss_noise_adapted=adapted)


def backward_filter(imu: ImuData, forward: ForwardResult, config: FilterConfig,
                    diffuse_scale: float | None = None) -> FilterRecords:
    """The backward filter at the forward filter's epochs, started with no information,
    on the fixes less those the forward filter rejected as outliers."""
    rec = forward.records
    if forward.config is not None:  # the noise model the forward pass used
        config = dataclasses.replace(config, imu=forward.config.imu)
    scale = config.backward_diffuse_scale if diffuse_scale is None else diffuse_scale
    x_end, P0 = gnss_error.backward_prior(boxplus(rec.x_post[-1], rec.dx_post[-1]),
                                          scale * np.diag(forward.alignment.sigma0**2), config)
    # Withheld: a GNSS jump near the end would pass the gate of a backward filter that
    # knows nothing yet.
    fx = forward.fixes
    keep = ~np.isin(fx.t, rec.t[forward.outliers])
    fixes = PreparedFixes(fx.t[keep], fx.lat[keep], fx.lon[keep], fx.alt[keep],
                          fx.var_ned[keep], fx.n_withheld)
    records = _backward_with_resets(imu, fixes, forward, x_end, P0, config)
    records.prior_information = gnss_error.prior_information(config)
    return records


def _backward_with_resets(imu, fixes, forward, x_end, P0, config) -> FilterRecords:
    """The backward pass, restarted where its fixes are rejected for the reset time.

    A fault in the IMU data (a gyro glitch) throws off every filter that integrates
    across it, the backward one too once it has passed it in reverse. The forward
    filter, reset and re-aligned after the fault, is good before it: the backward filter
    restarts there on the forward estimate, with the diffuse covariance of its start, and
    its covariances over the divergence before the restart are scaled by
    ``DIVERGED_COVARIANCE_SCALE`` (the TFS leans on the forward filter there).
    """
    epochs = forward.epochs
    t_start = float(epochs[0])
    fwd = forward.records
    records, stop = run_pass(imu, fixes, epochs, x_end, P0, config, float(epochs[-1]),
                             t_start, reset_after_s=config.divergence_reset_after_s)
    n_resets = 0
    while stop >= 0:
        onset = _divergence_onset_backward(records, stop)
        for name in ("P_prior", "P_post"):
            getattr(records, name)[stop + 1:onset + 1] *= DIVERGED_COVARIANCE_SCALE
        n_resets += 1
        budget = np.inf if n_resets >= config.max_resets else config.divergence_reset_after_s
        x, _ = gnss_error.backward_prior(boxplus(fwd.x_post[stop], fwd.dx_post[stop]), P0,
                                         config)
        new, stop_new = run_pass(imu, fixes, epochs, x, P0, config, float(epochs[stop]),
                                 t_start, reset_after_s=budget)
        _splice_records(records, new, slice(None, stop + 1))
        stop = stop_new
    return records
