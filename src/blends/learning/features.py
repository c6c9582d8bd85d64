"""Per-epoch input features u_k of the BLENDS network, and their normalization.

The paper's input is u_k = [dx_f, dx_b, vec(P_f), vec(P_b)]. Raw covariances span many
orders of magnitude (and P_b is diffuse near the end of a flight), so each term enters
as a bounded, scale-free re-expression of the same information:

* dx terms: ``asinh(dx / scale)`` per component, with ``scale`` the block's correction
  unit (``BlendsConfig.correction_scale_si``: m, m/s, rad, m/s^2, rad/s). Linear near
  zero, logarithmic for outliers (an unconverged backward heading, say), so the feature
  never explodes. They are not divided by sigma: the absolute size of dx carries the
  systematic offsets BLENDS is meant to learn, and sigma enters separately.
* covariance terms: per matrix, the 15 log standard deviations ``ln(sigma / scale)``
  clipped to +-``feature_log_sigma_max`` (a diffuse P_b saturates at the cap instead of
  growing without bound), then the 105 correlation coefficients of the strict upper
  triangle (row-major), clipped to [-1, 1]. Nothing is inverted here.

``feature_set = "context"`` appends 12 context features: v_n, v_e, v_d of x_ref [m/s],
roll, pitch [rad], sin and cos of yaw, gnss_available (0/1), ln(1 + time since the last
fix [s], capped), and ln of the reported GNSS NED sigma [m] (capped; the cap where no
fix was reported, i.e. "no fix" reads as "a useless fix").

``feature_set = "flight"`` appends, after those, per-flight context that tells this
flight's GNSS behaviour from the campaign's average (groups in :data:`CONTEXT_GROUPS`,
``BlendsConfig.context_groups`` selects them for ablations): windowed statistics of the
forward filter's whitened innovations, the GNSS-minus-inertial residual (the raw
innovation, m) averaged over 10 s, 60 s and the whole flight, the reported accuracy
against the flight's own median, the forward/backward position disagreement in units
of its sigma, and (group "steps", not in the default groups) the GNSS error's steps at
jumps of the reported accuracy, :func:`accuracy_step_level`.

Normalization (per-feature mean and std) is fitted on training samples only and saved
with the model; normalized features are clipped to +-``feature_clip`` so that a feature
that was constant in training cannot blow up on new data.
"""

from __future__ import annotations

import numpy as np

from blends.config import BlendsConfig
from blends.learning.dataset import BlendsSample
from blends.navigation.rotation import dcm_to_euler
from blends.navigation.state import ERROR_STATE_NAMES, NE, VEL, dcm_nb

FEATURE_SETS = ("paper", "context", "flight")
_IU = np.triu_indices(NE, 1)
N_CONTEXT = 12
_AX = ("n", "e", "d")
# Per-flight context groups of the "flight" feature set (each can be ablated).
CONTEXT_GROUPS = {
    # whitened forward innovation: windowed mean and RMS (filter consistency here and now)
    "innovation": [f"inno.{w}.{a}" for w in ("mean30", "rms30") for a in _AX],
    # GNSS-minus-inertial residual in metres: 10 s and 60 s windows and the whole flight
    "residual": [f"resid.{w}.{a}" for w in ("mean10", "mean60", "flight") for a in _AX],
    # reported accuracy against this flight's own median, and that median
    "accuracy": ["acc.rel_h", "acc.rel_v", "acc.flight_h", "acc.flight_v"],
    # forward/backward position disagreement in units of its sigma, and its 30 s RMS
    "disagreement": [f"fb.{a}" for a in _AX] + ["fb.rms30"],
    # the GNSS error's steps at jumps of the reported accuracy (satellite-set changes),
    # relative to the best-geometry stretch, in metres: here and over the whole flight
    "steps": [f"step.{a}" for a in _AX] + [f"step.flight.{a}" for a in _AX],
}
INNOVATION_WINDOW_S = 30.0
# A change of the receiver's satellite set shows in its reported accuracy (UERE x DOP):
# ln(epv / eph) (VDOP / HDOP, free of the UERE's slow wander) jumps by more than
# RATIO_JUMP, or ln eph by more than ACCURACY_JUMP (the wander moves it by less than 0.01
# per fix at 5 Hz).
RATIO_JUMP = 0.005
ACCURACY_JUMP = 0.04
STEP_WINDOW_S = 1.0  # the innovation's level on either side of a jump: its mean this long
STEP_MAX_GAP_S = 1.0  # no step across a longer gap between fixes (an outage drifts)
RESIDUAL_WINDOWS_S = (10.0, 60.0)
WHITENED_CAP = 10.0  # |innovation / sigma| and |disagreement / sigma| capped here


def feature_names(feature_set: str, context_groups=tuple(CONTEXT_GROUPS)) -> list[str]:
    """Names of the feature columns, in order (``context_groups``: "flight" set only)."""
    if feature_set not in FEATURE_SETS:
        raise ValueError(f"feature_set {feature_set!r}; expected one of {FEATURE_SETS}")
    names = [f"dx_f.{n}" for n in ERROR_STATE_NAMES] + [f"dx_b.{n}" for n in ERROR_STATE_NAMES]
    for which in ("P_f", "P_b"):
        names += [f"{which}.logsig.{n}" for n in ERROR_STATE_NAMES]
        names += [
            f"{which}.rho.{ERROR_STATE_NAMES[i]}.{ERROR_STATE_NAMES[j]}"
            for i, j in zip(*_IU, strict=True)
        ]
    if feature_set == "context":
        names += [
            "ctx.v_n", "ctx.v_e", "ctx.v_d", "ctx.roll", "ctx.pitch", "ctx.sin_yaw",
            "ctx.cos_yaw", "ctx.gnss_available", "ctx.log1p_time_since_fix",
            "ctx.log_gnss_sigma_n", "ctx.log_gnss_sigma_e", "ctx.log_gnss_sigma_d",
        ]
    if feature_set == "flight":
        names = feature_names("context")
        unknown = [g for g in context_groups if g not in CONTEXT_GROUPS]
        if unknown:
            raise ValueError(f"context group {unknown[0]!r}; expected among "
                             f"{', '.join(CONTEXT_GROUPS)}")
        for g in CONTEXT_GROUPS:  # canonical order whatever order was asked
            if g in context_groups:
                names += CONTEXT_GROUPS[g]
    return names


def n_features(feature_set: str, context_groups=tuple(CONTEXT_GROUPS)) -> int:
    return len(feature_names(feature_set, context_groups))


def window_mean(t: np.ndarray, x: np.ndarray, valid: np.ndarray, half_width_s: float
                ) -> np.ndarray:
    """Mean of x (K, m) over the valid epochs within +-half_width of each epoch; 0 where
    the window holds none. Cumulative sums: O(K) for irregular epochs."""
    xv = np.where(valid[:, None], x, 0.0)
    cs = np.vstack([np.zeros((1, x.shape[1])), np.cumsum(xv, axis=0)])
    cn = np.concatenate([[0], np.cumsum(valid)])
    lo = np.searchsorted(t, t - half_width_s, side="left")
    hi = np.searchsorted(t, t + half_width_s, side="right")
    n = (cn[hi] - cn[lo])[:, None]
    return np.where(n > 0, (cs[hi] - cs[lo]) / np.maximum(n, 1), 0.0)


def accuracy_step_level(t: np.ndarray, innovation: np.ndarray, used: np.ndarray,
                        sigma: np.ndarray) -> np.ndarray:
    """(K, 3) NED [m]: how far the GNSS error has stepped since the flight's best-geometry
    stretch, read from the fixes alone.

    A receiver's error steps when its satellite set changes, and so does its reported
    accuracy (:data:`RATIO_JUMP`, :data:`ACCURACY_JUMP`), while the inertial solution
    cannot jump. So at each such jump the forward innovation's jump (its mean over
    :data:`STEP_WINDOW_S` after minus before, within the stretches on either side)
    measures the change of the error. Their running sum is the error's level relative to
    the first stretch; it is given relative to its mean over the stretches of the flight's
    best (lowest) eph, itself the running sum of eph's jumps (so that its slow wander does
    not enter). No step is read across a gap in the fixes longer than the window (an
    outage: the inertial solution drifts). Epochs without a fix hold the last value.
    """
    k = t.size
    idx = np.flatnonzero(used & np.all(np.isfinite(sigma) & (sigma > 0), axis=1))
    if idx.size < 2:
        return np.zeros((k, 3))
    t_fix = t[idx]
    log_h, log_v = np.log(sigma[idx, 0]), np.log(sigma[idx, 2])
    jump_h = np.diff(log_h)
    change = ((np.abs(np.diff(log_v - log_h)) > RATIO_JUMP) | (np.abs(jump_h) > ACCURACY_JUMP))
    change &= np.diff(t_fix) <= STEP_MAX_GAP_S
    bounds = np.concatenate([[0], np.flatnonzero(change) + 1, [idx.size]])
    inno = innovation[idx]
    step = np.zeros((idx.size, 3))
    acc_step = np.zeros(idx.size)
    for a, b, c in zip(bounds[:-2], bounds[1:-1], bounds[2:], strict=True):
        # STEP_WINDOW_S either side of the jump, within the stretches it separates
        before = slice(max(np.searchsorted(t_fix, t_fix[b - 1] - STEP_WINDOW_S), a), b)
        after = slice(b, min(np.searchsorted(t_fix, t_fix[b] + STEP_WINDOW_S, side="right"), c))
        step[b] = inno[after].mean(axis=0) - inno[before].mean(axis=0)
        acc_step[b] = jump_h[b - 1]
    level = np.cumsum(step, axis=0)
    acc_level = np.cumsum(acc_step)
    best = acc_level <= acc_level.min() + 0.5 * ACCURACY_JUMP
    level -= level[best].mean(axis=0)
    at = np.clip(np.searchsorted(t_fix, t, side="right") - 1, 0, idx.size - 1)
    return level[at]


def flight_context_features(sample: BlendsSample, config: BlendsConfig) -> np.ndarray:
    """(K, n) per-flight context of the "flight" feature set, groups as configured."""
    k = len(sample)
    groups = config.context_groups
    inno = sample.innovation if sample.innovation is not None else np.full((k, 3), np.nan)
    isig = (sample.innovation_sigma if sample.innovation_sigma is not None
            else np.full((k, 3), np.nan))
    used = np.all(np.isfinite(inno), axis=1) & np.all(np.isfinite(isig) & (isig > 0), axis=1)
    parts = []
    t = sample.t
    if "innovation" in groups:
        w = np.clip(np.where(used[:, None], inno / np.where(used[:, None], isig, 1.0), 0.0),
                    -WHITENED_CAP, WHITENED_CAP)
        h = 0.5 * INNOVATION_WINDOW_S
        parts += [window_mean(t, w, used, h), np.sqrt(window_mean(t, w * w, used, h))]
    if "residual" in groups:
        r = np.where(used[:, None], inno, 0.0)
        parts += [np.arcsinh(window_mean(t, r, used, 0.5 * w_s)) for w_s in RESIDUAL_WINDOWS_S]
        whole = r[used].mean(axis=0) if np.any(used) else np.zeros(3)
        parts.append(np.arcsinh(np.broadcast_to(whole, (k, 3))))
    if "accuracy" in groups:
        cap = config.context_gnss_sigma_max_m
        rep = np.isfinite(sample.gnss_sigma).all(axis=1)
        sig = np.clip(np.where(rep[:, None], sample.gnss_sigma, cap), 1e-3, cap)
        hv = np.log(np.column_stack([sig[:, 0], sig[:, 2]]))
        med = np.median(hv[rep], axis=0) if np.any(rep) else np.log([cap, cap])
        parts += [np.where(rep[:, None], hv - med, 0.0), np.broadcast_to(med, (k, 2))]
    if "disagreement" in groups:
        var = (np.diagonal(sample.P_f, axis1=1, axis2=2)[:, :3]
               + np.diagonal(sample.P_b, axis1=1, axis2=2)[:, :3])
        z = np.clip((sample.dx_b[:, :3] - sample.dx_f[:, :3]) / np.sqrt(var),
                    -WHITENED_CAP, WHITENED_CAP)
        every = np.ones(k, dtype=bool)
        rms = np.sqrt(window_mean(t, (z * z).sum(1, keepdims=True) / 3.0, every,
                                  0.5 * INNOVATION_WINDOW_S))
        parts += [z, rms]
    if "steps" in groups:
        level = accuracy_step_level(t, inno, used, sample.gnss_sigma)
        whole = level[used].mean(axis=0) if np.any(used) else np.zeros(3)
        parts += [np.arcsinh(level), np.arcsinh(np.broadcast_to(whole, (k, 3)))]
    return np.concatenate(parts, axis=1) if parts else np.zeros((k, 0))


def covariance_features(P: np.ndarray, scale: np.ndarray, log_sigma_max: float) -> np.ndarray:
    """(K, 15 + 105): clipped ln(sigma/scale) and upper-triangle correlations of P."""
    var = np.diagonal(P, axis1=-2, axis2=-1)
    # The smallest positive double keeps log and division finite for a degenerate input.
    sigma = np.sqrt(np.maximum(var, np.finfo(np.float64).tiny))
    log_sig = np.clip(np.log(sigma / scale), -log_sigma_max, log_sigma_max)
    # Gathers along one flat axis (np.take): a fancy index of two axes took 2.5x longer.
    n = P.shape[-1]
    rho = np.take(P.reshape(P.shape[:-2] + (n * n,)), _IU[0] * n + _IU[1], axis=-1)
    rho /= np.take(sigma, _IU[0], axis=-1) * np.take(sigma, _IU[1], axis=-1)
    np.clip(rho, -1.0, 1.0, out=rho)  # +-inf to +-1
    rho[np.isnan(rho)] = 0.0
    return np.concatenate([log_sig, rho], axis=-1)


def context_features(sample: BlendsSample, config: BlendsConfig) -> np.ndarray:
    """(K, 12) context features, see the module docstring."""
    roll, pitch, yaw = dcm_to_euler(dcm_nb(sample.x_ref))
    since = np.minimum(sample.time_since_fix, config.context_time_since_fix_max_s)
    cap = config.context_gnss_sigma_max_m
    sig = np.where(np.isfinite(sample.gnss_sigma), sample.gnss_sigma, cap)
    sig = np.clip(sig, 1e-3, cap)
    return np.column_stack(
        [
            sample.x_ref[:, VEL],
            roll,
            pitch,
            np.sin(yaw),
            np.cos(yaw),
            sample.gnss_available.astype(np.float64),
            np.log1p(since),
            np.log(sig),
        ]
    )


def compute_features(sample: BlendsSample, config: BlendsConfig) -> np.ndarray:
    """Un-normalized features (K, F) float64 of one sample, F = n_features(feature_set)."""
    scale = np.asarray(config.correction_scale_si)
    # The navigation blocks only: with the GNSS error states the features (and so the
    # network) stay those of the 15 states; b enters through the position's P blocks.
    nav = slice(0, NE)
    parts = [
        np.arcsinh(sample.dx_f[:, nav] / scale),
        np.arcsinh(sample.dx_b[:, nav] / scale),
        covariance_features(sample.P_f[:, nav, nav], scale, config.feature_log_sigma_max),
        covariance_features(sample.P_b[:, nav, nav], scale, config.feature_log_sigma_max),
    ]
    if config.feature_set in ("context", "flight"):
        parts.append(context_features(sample, config))
    if config.feature_set == "flight":
        parts.append(flight_context_features(sample, config))
    out = np.concatenate(parts, axis=-1)
    if not np.all(np.isfinite(out)):
        raise ValueError(f"non-finite features in sample {sample.name!r}")
    return out


class FeatureNormalizer:
    """Per-feature affine normalization ``clip((u - mean) / std)``."""

    def __init__(self, mean: np.ndarray, std: np.ndarray, clip: float):
        self.mean = np.asarray(mean, dtype=np.float64)
        self.std = np.asarray(std, dtype=np.float64)
        self.clip = float(clip)
        if self.mean.shape != self.std.shape or self.mean.ndim != 1:
            raise ValueError("mean and std must be 1-D arrays of one length")
        if not (np.all(np.isfinite(self.mean)) and np.all(self.std > 0.0)):
            raise ValueError("normalization statistics must be finite with std > 0")

    @classmethod
    def fit(cls, features: list[np.ndarray], clip: float) -> FeatureNormalizer:
        """Statistics over all epochs of the given (training) feature arrays."""
        if not features:
            raise ValueError("cannot fit normalization on no samples")
        allf = np.concatenate(features, axis=0)
        mean = allf.mean(axis=0)
        std = allf.std(axis=0)
        # Constant features (dx_f == 0 in practice) are centred, not amplified.
        std = np.where(std > 1e-9 * np.maximum(1.0, np.abs(mean)), std, 1.0)
        return cls(mean, std, clip)

    @property
    def size(self) -> int:
        return self.mean.size

    def apply(self, features: np.ndarray) -> np.ndarray:
        if features.shape[-1] != self.size:
            raise ValueError(f"{features.shape[-1]} features, normalizer expects {self.size}")
        out = features - self.mean
        out /= self.std
        return np.clip(out, -self.clip, self.clip, out=out)
