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

from blends.config import DEG, FilterConfig
from blends.data.flight import ImuData, PositionFixes
from blends.navigation import rotation
from blends.navigation.alignment import Alignment, align
from blends.navigation.engine import run_kernel
from blends.navigation.records import FilterRecords
from blends.navigation.state import boxplus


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
    t_to < t_from), node_epoch[i] = epoch index or -1.
    """
    lo, hi = min(t_from, t_to), max(t_from, t_to)
    sel = (imu.t > lo) & (imu.t < hi)
    t_all = np.r_[lo, imu.t[sel], hi, epochs[(epochs >= lo) & (epochs <= hi)]]
    t_nodes, inverse = np.unique(t_all, return_inverse=True)
    node_epoch = np.full(t_nodes.size, -1, dtype=np.int64)
    n_fixed = 2 + np.count_nonzero(sel)
    ep_idx = np.flatnonzero((epochs >= lo) & (epochs <= hi))
    node_epoch[inverse[n_fixed:]] = ep_idx
    gyro = np.column_stack([np.interp(t_nodes, imu.t, imu.gyro[:, j]) for j in range(3)])
    accel = np.column_stack([np.interp(t_nodes, imu.t, imu.accel[:, j]) for j in range(3)])
    if t_to < t_from:
        t_nodes, gyro, accel, node_epoch = (a[::-1].copy() for a in (t_nodes, gyro, accel,
                                                                     node_epoch))
    return t_nodes, gyro, accel, node_epoch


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


def feedback_sigmas(config: FilterConfig, direction: int) -> np.ndarray:
    """Per-state sigma below which a block is fed back into the nominal state.

    The forward filter starts from an alignment whose nominal may be degrees off, so it
    feeds back everything at once (the usual closed loop). The backward filter starts
    on the forward estimate, a better nominal than its own early estimates, so it keeps
    attitude and biases in its error state until they are known to the configured level.
    """
    if direction > 0:
        return np.full(15, np.inf)
    m = config.imu
    sig_ba = np.hypot(m.accel_bias_constant_si, m.accel_bias_gm_sigma_si)
    sig_bg = np.hypot(m.gyro_bias_constant_si, m.gyro_bias_gm_sigma_si)
    f = config.backward_feedback_bias_sigma_factor
    return np.r_[[np.inf] * 6, [config.backward_feedback_max_sigma_attitude_deg * DEG] * 3,
                 [f * sig_ba] * 3, [f * sig_bg] * 3]


def run_filter(imu: ImuData, fixes: PreparedFixes, epochs: np.ndarray, x0: np.ndarray,
               P0: np.ndarray, config: FilterConfig, t_from: float, t_to: float,
               dx0: np.ndarray | None = None, gate: float | None = None) -> FilterRecords:
    """One pass from ``t_from`` (state x0, covariance P0) to ``t_to`` over the epochs.

    ``gate`` overrides the configured chi-square threshold (np.inf: accept every fix).
    """
    t, gyro, accel, node_epoch = build_timeline(imu, epochs, t_from, t_to)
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
    out = run_kernel(t, gyro, accel, node_epoch, k, fix_ok, cols["lat"], cols["lon"],
                     cols["alt"], var, np.asarray(x0, dtype=float),
                     np.zeros(15) if dx0 is None else np.asarray(dx0, dtype=float),
                     np.asarray(P0, dtype=float), np.asarray(config.lever_arm_m, dtype=float),
                     _noise_vector(config), config.gating_threshold if gate is None else gate,
                     1.0 / config.covariance_rate_hz,
                     feedback_sigmas(config, 1 if t_to > t_from else -1))
    names = ("x_prior", "dx_prior", "P_prior", "x_post", "dx_post", "P_post", "Phi", "Qd",
             "correction", "innovation", "S", "rejected")
    arrays = dict(zip(names, out, strict=True))
    return FilterRecords(t=epochs.copy(), has_fix=fix_ok, direction=1 if t_to > t_from else -1,
                         **arrays)


@dataclasses.dataclass
class ForwardResult:
    records: FilterRecords
    alignment: Alignment
    fixes: PreparedFixes
    epochs: np.ndarray
    imu_gaps: list[tuple[float, float]]
    seconds: float

    def quality(self) -> dict:
        """What the filter knows of its own result (the ``quality`` of summary.json
        assembles it). ``alignment.window`` is [start, end] in IMU-clock seconds: the
        heading is settled once the vehicle has left the pad (or at the start)."""
        rec, al = self.records, self.alignment
        t_aligned = float(rec.t[0]) if al.t_leave is None else float(al.t_leave)
        late = rec.t > t_aligned
        used = rec.has_fix & ~rec.rejected
        return {
            "alignment": {"method": "static+motion", "window": [float(rec.t[0]), t_aligned],
                          "confidence": float(al.heading_quality),
                          "heading_source": al.heading_source},
            "noise": {"estimated": None, "configured": None, "used": "configured",
                      "warnings": []},
            "fixes": {"used": int(np.count_nonzero(used)), "rejected": rec.n_rejected,
                      "rejected_after_alignment": int(np.count_nonzero(rec.rejected & late))},
            "resets": [],
            "nis": {"window_s": None},
            "divergence_unresolved": False,
            "warnings": list(al.warnings),
        }


def imu_gaps(imu: ImuData, limit_s: float) -> list[tuple[float, float]]:
    """(time, length) of every IMU interval longer than the limit (reported, not bridged)."""
    dt = np.diff(imu.t)
    idx = np.flatnonzero(dt > limit_s)
    return [(float(imu.t[i]), float(dt[i])) for i in idx]


# Negative log-likelihood lead of the best heading over the runner-up that counts as clear
# (a likelihood ratio of e^10).
BANK_MIN_MARGIN = 10.0


def _negative_log_likelihood(records: FilterRecords) -> float:
    used = records.has_fix
    nu, S = records.innovation[used], records.S[used]
    return float(np.sum(np.einsum("ki,kij,kj->k", nu, np.linalg.inv(S), nu))
                 + np.sum(np.linalg.slogdet(S)[1]))


def select_heading(imu: ImuData, fixes: PreparedFixes, epochs: np.ndarray,
                   alignment: Alignment, config: FilterConfig) -> Alignment:
    """Initial heading from a bank of filters: the candidate whose fixes fit best.

    Candidates are the motion fit (if any) and ``heading_bank`` evenly spaced headings,
    each run with gating off from the start to ``heading_alignment_window_s`` after the
    vehicle leaves the pad; the one with the smallest innovation negative log-likelihood
    wins. Every motion a quadrotor flies makes the wrong headings disagree with the fixes
    sooner or later, including straight legs while the yaw rotates, where the
    closed-form fit has no information.
    """
    n = config.heading_bank
    if n <= 0 or alignment.heading_source == "given" or alignment.t_leave is None:
        return alignment
    half_spacing = np.pi / n
    motion_yaw = rotation.dcm_to_euler(rotation.quat_to_dcm(alignment.x0[6:10]))[2]
    candidates = ([(float(motion_yaw), config.initial_sigma_heading_deg * DEG, "motion")]
                  if alignment.heading_source == "motion" else [])
    candidates += [(2.0 * np.pi * i / n, half_spacing, "bank") for i in range(n)]
    # A window that shows no clear winner (hover, straight flight) is doubled, twice.
    window_s = config.heading_alignment_window_s
    for _ in range(3):
        t_end = min(float(epochs[-1]), alignment.t_leave + window_s)
        window = epochs[epochs <= t_end]
        if window.size < 10:
            return alignment
        scores = []
        for yaw, sigma, _ in candidates:
            trial = alignment.with_heading(yaw, max(sigma, half_spacing), "bank")
            rec = run_filter(imu, fixes, window, trial.x0, np.diag(trial.sigma0**2), config,
                             float(imu.t[0]), float(window[-1]), gate=np.inf)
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
    return out


def forward_filter(imu: ImuData, gnss: PositionFixes, config: FilterConfig,
                   outages: tuple[tuple[float, float], ...] = ()) -> ForwardResult:
    """Align and run the closed-loop forward EKF over the whole IMU span."""
    start = time.perf_counter()
    fixes = prepare_fixes(gnss, config, outages)
    alignment = align(imu, PositionFixes(fixes.t, fixes.lat, fixes.lon, fixes.alt,
                                         fixes.var_ned), config)
    epochs = record_epochs(fixes.t, imu.t[0], imu.t[-1], config.record_interval_s)
    alignment = select_heading(imu, fixes, epochs, alignment, config)
    P0 = np.diag(alignment.sigma0**2)
    records = run_filter(imu, fixes, epochs, alignment.x0, P0, config, imu.t[0], imu.t[-1])
    return ForwardResult(records, alignment, fixes, epochs, imu_gaps(imu, config.max_imu_gap_s),
                         time.perf_counter() - start)


def backward_filter(imu: ImuData, forward: ForwardResult, config: FilterConfig,
                    diffuse_scale: float | None = None) -> FilterRecords:
    """The backward filter at the forward filter's epochs, started with no information."""
    rec = forward.records
    scale = config.backward_diffuse_scale if diffuse_scale is None else diffuse_scale
    x_end = boxplus(rec.x_post[-1], rec.dx_post[-1])
    P0 = scale * np.diag(forward.alignment.sigma0**2)
    return run_filter(imu, forward.fixes, forward.epochs, x_end, P0, config,
                      float(forward.epochs[-1]), float(forward.epochs[0]))
