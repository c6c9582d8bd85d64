"""All configuration, in human units, converted to SI once (the ``*_si`` properties).

Every section is a frozen dataclass whose field names carry their unit. A configuration
file (YAML or JSON) holds the same sections as nested mappings; unknown keys are refused
with the path of the key, so a typo never passes silently. :func:`to_dict` gives the
human-unit echo that every report prints.
"""

from __future__ import annotations

import dataclasses
import json
import math
import types
import typing
from pathlib import Path
from typing import Annotated, Any

import yaml

DEG = math.pi / 180.0
G0 = 9.80665  # standard gravity, for mg and g units only
SQRT_HOUR = 60.0  # sqrt(3600 s)


class ConfigError(ValueError):
    """A configuration file or value that cannot be used."""


# ----------------------------------------------------------------- per-field constraints
# A field declares its range in its annotation, e.g. ``x_s: Annotated[float, Gt(0)]``;
# values read from a file are checked against type and range with the key's path.


@dataclasses.dataclass(frozen=True)
class Range:
    """lo < value < hi (open ends) or lo <= value <= hi (closed ends); None: unbounded."""

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False

    def check(self, value) -> str | None:
        lo_ok = self.lo is None or (value > self.lo if self.lo_open else value >= self.lo)
        hi_ok = self.hi is None or (value < self.hi if self.hi_open else value <= self.hi)
        if lo_ok and hi_ok:
            return None
        parts = []
        if self.lo is not None:
            parts.append(f"{'>' if self.lo_open else '>='} {self.lo:g}")
        if self.hi is not None:
            parts.append(f"{'<' if self.hi_open else '<='} {self.hi:g}")
        return "a value " + " and ".join(parts)


@dataclasses.dataclass(frozen=True)
class OneOf:
    choices: tuple

    def check(self, value) -> str | None:
        return None if value in self.choices else "one of " + ", ".join(map(repr, self.choices))


def Gt(lo: float) -> Range:  # noqa: N802 (reads like a type in annotations)
    return Range(lo=lo, lo_open=True)


def Ge(lo: float) -> Range:  # noqa: N802
    return Range(lo=lo)


Positive = Annotated[float, Gt(0.0)]
NonNegative = Annotated[float, Ge(0.0)]
Probability = Annotated[float, Range(0.0, 1.0, lo_open=True, hi_open=True)]


def _is_number(value) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _check_value(value, hint, path: str):
    """``value`` converted to the annotated type (ints to floats, lists to tuples), or a
    ConfigError naming ``path``, what was found and what was expected."""
    constraints = ()
    if typing.get_origin(hint) is Annotated:
        hint, *constraints = typing.get_args(hint)
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        (hint,) = [a for a in args if a is not type(None)]
        origin, args = typing.get_origin(hint), typing.get_args(hint)
    if hint is float:
        if not _is_number(value) or not math.isfinite(value):
            raise ConfigError(f"{path}: expected a finite number, got {value!r}")
        value = float(value)
    elif hint is int:
        if not _is_number(value) or not math.isfinite(value) or value != int(value):
            raise ConfigError(f"{path}: expected a whole number, got {value!r}")
        value = int(value)
    elif hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path}: expected true or false, got {value!r}")
    elif hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path}: expected a string, got {value!r}")
    elif origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{path}: expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            args = (args[0],) * len(value)
        elif len(value) != len(args):
            raise ConfigError(f"{path}: expected {len(args)} values, got {len(value)} "
                              f"({list(value)!r})")
        value = tuple(_check_value(v, a, f"{path}[{i}]")
                      for i, (v, a) in enumerate(zip(value, args, strict=True)))
    for constraint in constraints:
        expected = constraint.check(value)
        if expected is not None:
            raise ConfigError(f"{path}: expected {expected}, got {value!r}")
    return value


@dataclasses.dataclass(frozen=True)
class ImuErrorModel:
    """IMU errors: white noise densities and biases (random constant + Gauss-Markov) per axis."""

    gyro_arw_deg_rt_h: Positive = 0.5
    accel_vrw_m_s_rt_h: Positive = 0.2
    gyro_bias_constant_deg_h: NonNegative = 200.0
    gyro_bias_gm_sigma_deg_h: NonNegative = 20.0
    gyro_bias_gm_tau_s: Positive = 300.0
    accel_bias_constant_mg: NonNegative = 10.0
    accel_bias_gm_sigma_mg: NonNegative = 2.0
    accel_bias_gm_tau_s: Positive = 300.0

    @property
    def gyro_arw_si(self) -> float:
        """rad/sqrt(s)"""
        return self.gyro_arw_deg_rt_h * DEG / SQRT_HOUR

    @property
    def accel_vrw_si(self) -> float:
        """m/s/sqrt(s)"""
        return self.accel_vrw_m_s_rt_h / SQRT_HOUR

    @property
    def gyro_bias_constant_si(self) -> float:
        return self.gyro_bias_constant_deg_h * DEG / 3600.0

    @property
    def gyro_bias_gm_sigma_si(self) -> float:
        return self.gyro_bias_gm_sigma_deg_h * DEG / 3600.0

    @property
    def accel_bias_constant_si(self) -> float:
        return self.accel_bias_constant_mg * 1e-3 * G0

    @property
    def accel_bias_gm_sigma_si(self) -> float:
        return self.accel_bias_gm_sigma_mg * 1e-3 * G0


@dataclasses.dataclass(frozen=True)
class FilterConfig:
    """The forward and backward error-state filters."""

    imu: ImuErrorModel = dataclasses.field(default_factory=ImuErrorModel)
    # Bias error in the 15 states: "random_walk" (random constant kept, driven by the
    # Gauss-Markov density 2 sigma^2/tau) or "gauss_markov" (decays with tau).
    bias_error_model: Annotated[str, OneOf(("random_walk", "gauss_markov"))] = "random_walk"
    # "reported": receiver variances times gnss_reported_scale**2; "fixed": the sigmas below.
    gnss_noise: Annotated[str, OneOf(("reported", "fixed"))] = "reported"
    gnss_reported_scale: Positive = 1.5
    gnss_sigma_horizontal_m: Positive = 1.5
    gnss_sigma_vertical_m: Positive = 3.0
    gnss_sigma_floor_m: NonNegative = 0.3
    # Fixes that step away from the track and back by one offset (a multipath or wrong-
    # satellite jump, navigation/fix_jumps.py): "withhold" them from the filters (with a
    # warning), or "keep" them for the gate alone. RTK labels keep theirs: a float episode
    # is the receiver's own announced step.
    gnss_jumps: Annotated[str, OneOf(("withhold", "keep"))] = "withhold"
    # The fix error's slowly varying part (atmosphere, orbits, geometry) as 3 more states,
    # first-order Gauss-Markov with these steady-state sigmas per axis and correlation time;
    # "off" (the seed paper's protocol) treats the fix error as white. Defaults: a standard
    # single-frequency receiver, u-blox M8's 2.5 m CEP (GPS) as a per-axis sigma
    # (CEP / 1.177); vertical from the GPS SPS Performance Standard's 95 % figures
    # (15 m vertical vs 9 m horizontal: per-axis sigma ratio 2.08); 30 min, the correlation
    # time of the residual ionosphere, troposphere and ephemeris errors (Groves 2013, 9.3).
    gnss_error_state: Annotated[str, OneOf(("off", "gauss_markov"))] = "off"
    gnss_error_sigma_horizontal_m: Positive = 2.1
    gnss_error_sigma_vertical_m: Positive = 4.4
    gnss_error_tau_s: Positive = 1800.0
    # Defaults of the INSANE PX4 platform: EKF2_GPS_DELAY 110 ms, and the antenna 0.21 m
    # above the IMU as the dataset authors assume (insane-format.md 4.1, 2.8).
    gnss_latency_s: NonNegative = 0.11
    lever_arm_m: tuple[float, float, float] = (0.0, 0.0, -0.21)  # antenna in body FRD
    # ULog flights: the log's EKF2_GPS_POS_X/Y/Z and EKF2_GPS_DELAY replace the two values
    # above for that flight; false keeps the configured ones (data/runs.py).
    use_log_gnss_parameters: bool = True
    gating_probability: Probability = 0.9999  # chi-square gate on the 3-D innovation
    # Error-covariance propagation rate (<= IMU rate; the state runs at every sample). At
    # 10 Hz, or one interval per 5 Hz fix, the sigmas stay within 1 % of per-sample
    # propagation (tests/navigation/test_kernels.py) at a third less filter time than 50 Hz.
    covariance_rate_hz: Positive = 10.0
    record_interval_s: Positive = 0.2  # records while GNSS is absent, at this interval
    max_imu_gap_s: Positive = 0.05  # IMU intervals above this are reported
    # White-noise densities: "estimated" from the flight's high-frequency content (the
    # configured values are checked against it), or "configured" (forced).
    imu_noise: Annotated[str, OneOf(("estimated", "configured"))] = "estimated"
    static_duration_s: Positive = 2.0  # shortest rest window used for roll/pitch alignment
    rest_search_s: Positive = 180.0  # rest windows are searched this far into the log
    # Without rest: in-motion alignment (gyro-propagated attitude, specific force matched
    # to the GNSS track) over this window from the start of the log.
    motion_alignment_window_s: Positive = 20.0
    # Fixes rejected in a row for this long declare divergence and reset the filter from
    # the fixes (PX4 EKF2's GNSS reset timeout is 7 s); at most max_resets per pass.
    divergence_reset_after_s: Positive = 7.0
    max_resets: Annotated[int, Ge(0)] = 5
    nis_window_s: Positive = 10.0  # windowed normalized innovation squared, quality monitor
    # Fix variances raised by covariance matching of the innovations in the nis_window_s
    # windows whose NIS is above its 99 % chi-square band (never below the configured or
    # reported ones), and the forward pass run again with them.
    adaptive_gnss_noise: bool = False
    initial_heading_deg: float | None = None  # known heading; None aligns in motion
    heading_alignment_window_s: Positive = 30.0  # after the vehicle first leaves the pad
    # candidate headings of the filter bank (0: motion fit only)
    heading_bank: Annotated[int, Ge(0)] = 12
    initial_sigma_position_m: Positive = 3.0
    initial_sigma_velocity_m_s: Positive = 0.5
    initial_sigma_tilt_deg: Positive = 2.0
    initial_sigma_heading_deg: Positive = 10.0
    # The backward filter feeds attitude and biases back into its nominal state once
    # their sigma is below these (the forward filter always feeds everything back).
    backward_feedback_max_sigma_attitude_deg: Positive = 1.0
    backward_feedback_bias_sigma_factor: Positive = 1.0  # times the prior bias sigma
    # The backward filter starts with no information: its covariance is this factor
    # times the forward initial covariance (the TFS is tested not to depend on it).
    backward_diffuse_scale: Positive = 1e6
    # IMU gaps up to this long are bridged inside the filters; a longer gap splits the
    # flight into segments, each aligned and smoothed on its own.
    imu_bridge_max_s: Positive = 1.0

    @property
    def gnss_error_si(self) -> tuple[float, float, float, float] | None:
        """(sigma_n, sigma_e, sigma_d, tau) of the GNSS error states in SI; None when off."""
        if self.gnss_error_state == "off":
            return None
        h, v = self.gnss_error_sigma_horizontal_m, self.gnss_error_sigma_vertical_m
        return (h, h, v, self.gnss_error_tau_s)

    @property
    def gating_threshold(self) -> float:
        from blends.chisquare import chi2_ppf

        return float(chi2_ppf(self.gating_probability, 3))


def _build(cls, data: dict[str, Any], path: str):
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    hints = typing.get_type_hints(cls, include_extras=True)
    kwargs = {}
    for key, value in data.items():
        if key not in fields:
            raise ConfigError(
                f"{path}.{key}: unknown key; expected one of {', '.join(sorted(fields))}"
            )
        default = getattr(cls(), key)
        if dataclasses.is_dataclass(default):
            kwargs[key] = _build(type(default), value, f"{path}.{key}")
        else:
            kwargs[key] = _check_value(value, hints[key], f"{path}.{key}")
    try:
        return cls(**kwargs)
    except TypeError as exc:
        raise ConfigError(f"{path}: {exc}") from exc


@dataclasses.dataclass(frozen=True)
class Config:
    """The whole configuration; sections are added by the modules that own them."""

    filter: FilterConfig = dataclasses.field(default_factory=FilterConfig)
    # A lambda: BlendsConfig is defined after this class (appended section).
    blends: BlendsConfig = dataclasses.field(default_factory=lambda: BlendsConfig())
    simulator: SimulatorConfig = dataclasses.field(default_factory=lambda: SimulatorConfig())
    experiment: ExperimentConfig = dataclasses.field(default_factory=lambda: ExperimentConfig())

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Config:
        return _build(cls, data, "config")

    @classmethod
    def from_file(cls, path: str | Path) -> Config:
        path = Path(path)
        try:
            text = path.read_text()
        except OSError as exc:
            raise ConfigError(f"{path}: cannot read configuration: {exc}") from exc
        try:
            data = json.loads(text) if path.suffix == ".json" else yaml.safe_load(text)
        except (json.JSONDecodeError, yaml.YAMLError) as exc:
            raise ConfigError(f"{path}: not valid {path.suffix or 'YAML'}: {exc}") from exc
        try:
            return cls.from_dict(data or {})
        except ConfigError as exc:
            raise ConfigError(f"{path}: {exc}") from exc


def to_dict(obj) -> dict[str, Any]:
    """Human-unit echo of any configuration section."""
    return dataclasses.asdict(obj)


# The per-flight context groups of the "flight" feature set, in feature order (their
# columns: blends.learning.features.CONTEXT_GROUPS, which config cannot import).
CONTEXT_GROUP_NAMES = ("innovation", "residual", "accuracy", "disagreement", "steps")


@dataclasses.dataclass(frozen=True)
class BlendsConfig:
    """BLENDS learning: features, network, fusion output scaling, loss and training.

    Lengths of sequences are in record epochs; times in seconds; the correction scales
    are the SI size of one unit of the correction head's output, per error-state block
    (they also serve as the units in which the dx and sigma features are expressed).

    The checkpoint kept is the one that beats the base (tfs+offset, or the TFS without
    ``offset_base``) on the validation flights' position: per zone, the log of its mean
    squared 3D position error relative to the base's, plus
    ``checkpoint_overconfidence_weight`` times the log of its position NEES above the
    larger of the base's and 3 (overconfidence only; none if P shrinks with the error),
    averaged over the zones. The base scores 0: if no epoch scores below it, the base is
    kept. With weight 1 and a base NEES of at least 3, a checkpoint whose position MSE is
    a times the base's (a < 1) and whose position covariance is b times it wins only if
    b > a^2: it may grow more confident, by less than it grew more accurate.
    """

    feature_set: str = "paper"  # "paper": [dx_f, dx_b, P_f, P_b]; "context": plus context;
    # "flight": plus the per-flight context groups below
    context_groups: tuple[str, ...] = ("innovation", "residual", "accuracy", "disagreement")
    # |ln(sigma / block scale)| cap: ~1000x the block unit; a diffuse P_b saturates here
    feature_log_sigma_max: float = 6.9
    feature_clip: float = 10.0  # normalized features clipped to +-this
    context_time_since_fix_max_s: float = 600.0
    context_gnss_sigma_max_m: float = 100.0  # also the value used where no fix was reported
    d_model: int = 64
    num_layers: int = 2
    num_heads: int = 4
    dim_feedforward: int = 128
    dropout: float = 0.1
    window_len: int = 512  # epochs per transformer window (about 100 s at 5 Hz)
    window_overlap: int = 128  # epochs shared by neighbouring windows, cosine-blended
    pe_min_period_s: float = 0.4  # time-based positional encoding, shortest period
    pe_max_period_s: float = 3600.0  # and longest period
    log_scale_max: float = 3.0  # s = m tanh(raw / m): D = exp(s) within [e^-m, e^m]
    correction_position_m: float = 1.0
    correction_velocity_m_s: float = 0.1
    correction_attitude_deg: float = 0.5
    correction_accel_bias_mg: float = 1.0
    correction_gyro_bias_deg_h: float = 10.0
    lambda_p: float = 1.0  # per m^2 of position error
    lambda_v: float = 1.0  # per (m/s)^2 of velocity error
    lambda_r: float = 1.0  # per rad^2 of attitude error
    lambda_c: float = 0.01  # trace of the smoothed covariance (paper's BCL)
    lambda_nll: float = 0.1  # Gaussian NLL on the 9 navigation states (consistency)
    epochs: int = 30
    batch_size: int = 4  # samples per optimizer step, dealt from different flights
    # 1e-3 with single-flight steps made the training loss jump (28 -> 337 -> 72 -> 453)
    learning_rate: float = 3e-4
    weight_decay: float = 1e-2
    warmup_fraction: float = 0.05  # of all optimizer steps, linear warm-up
    min_lr_fraction: float = 0.05  # cosine decays to this fraction of the peak rate
    grad_clip_norm: float = 1.0
    patience_epochs: int = 6  # stop after this many epochs without a better criterion; 0 off
    # Checkpoint criterion (learning/training.py checkpoint_score): per validation zone
    # ln(position MSE / the base's) + this x max(0, ln(NEES / max(the base's NEES, 3))),
    # averaged over zones; the base (tfs+offset) scores 0 and is kept unless beaten.
    checkpoint_overconfidence_weight: float = 1.0
    num_threads: int = 1  # torch threads (<= 2); 2 measured up to 4x slower on a busy 2-core box
    seed: int = 0
    # Ensemble and shrinkage (learning/ensemble.py): members differ in their seed only.
    ensemble_members: int = 3
    offset_base: bool = True  # the network learns the residual of tfs+offset
    # Network output used fully up to this quantile of the training features' mean squared
    # z-score, fading to none at twice it; the offset itself fades between 2x and 4x.
    shrink_feature_quantile: float = 0.99
    # ... and up to this quantile of the members' position spread on validation flights,
    # fading to none at twice it.
    shrink_spread_quantile: float = 0.95
    shrink_smoothing_s: float = 5.0  # half width of the moving mean of the weights

    def __post_init__(self):
        if self.feature_set not in ("paper", "context", "flight"):
            raise ConfigError(f"blends.feature_set: {self.feature_set!r}; expected 'paper', "
                              "'context' or 'flight'")
        object.__setattr__(self, "context_groups", tuple(str(g) for g in self.context_groups))
        bad = [g for g in self.context_groups if g not in CONTEXT_GROUP_NAMES]
        if bad:
            raise ConfigError(f"blends.context_groups: {bad[0]!r}; expected among "
                              f"{', '.join(CONTEXT_GROUP_NAMES)}")
        if self.d_model % self.num_heads or self.d_model % 2:
            raise ConfigError("blends.d_model must be even and divisible by num_heads")
        if not 0 <= self.window_overlap < self.window_len // 2 + 1:
            raise ConfigError("blends.window_overlap must be in [0, window_len / 2]")
        if min(self.num_layers, self.num_heads, self.window_len, self.epochs) < 1:
            raise ConfigError("blends: num_layers, num_heads, window_len, epochs must be >= 1")
        if self.batch_size < 1 or self.num_threads < 1 or self.ensemble_members < 1:
            raise ConfigError("blends: batch_size, num_threads, ensemble_members must be >= 1")
        for name in ("shrink_feature_quantile", "shrink_spread_quantile"):
            if not 0.0 < getattr(self, name) <= 1.0:
                raise ConfigError(f"blends.{name}: expected a quantile in (0, 1]")
        if not 0.0 < self.pe_min_period_s < self.pe_max_period_s:
            raise ConfigError("blends: need 0 < pe_min_period_s < pe_max_period_s")
        if not self.checkpoint_overconfidence_weight >= 0.0:
            raise ConfigError("blends.checkpoint_overconfidence_weight: expected >= 0")
        if self.log_scale_max <= 0.0 or self.feature_log_sigma_max <= 0.0:
            raise ConfigError("blends: log_scale_max and feature_log_sigma_max must be > 0")

    @property
    def correction_scale_si(self) -> tuple[float, ...]:
        """SI size of one unit of the correction head per error state (15 values)."""
        block = (
            self.correction_position_m,
            self.correction_velocity_m_s,
            self.correction_attitude_deg * DEG,
            self.correction_accel_bias_mg * 1e-3 * G0,
            self.correction_gyro_bias_deg_h * DEG / 3600.0,
        )
        return tuple(v for v in block for _ in range(3))


# --------------------------------------------------------------------------- simulator
# The built-in INSANE-like campaign (DESIGN section 9). Sources are named per field; the
# reference is shared/reference/insane-format.md ("fmt 4.2" = its section 4.2, and so on).
# Where no source gives a number, the value is an engineering choice for consumer MEMS and
# a u-blox M8 receiver, and says so.


def _floats(obj, name: str, n: int | None = None, optional: bool = False) -> None:
    value = getattr(obj, name)
    if value is None and optional:
        return
    try:
        value = tuple(float(v) for v in value)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"simulator.{name}: expected numbers, got {value!r}") from exc
    if n is not None and len(value) != n:
        raise ConfigError(f"simulator.{name}: expected {n} values, got {len(value)}")
    if not all(math.isfinite(v) for v in value):
        raise ConfigError(f"simulator.{name}: expected finite values, got {value!r}")
    object.__setattr__(obj, name, value)


@dataclasses.dataclass(frozen=True)
class SimTrajectoryConfig:
    """Quadrotor trajectories (DESIGN 9: 1-6 m/s, 5-40 m above ground).

    Positions are a degree-5 B-spline (C4) through a control polygon sampled from the
    primitives every ``control_interval_s``; yaw likewise; tilt follows the specific force.
    """

    static_s: float = 5.0  # rest on the ground, motors off, at the start (alignment)
    spinup_s: float = 1.0  # motors spin up on the ground before lift-off
    end_rest_s: float = 3.0  # on the ground after touchdown (spin-down included)
    spindown_s: float = 1.0
    control_interval_s: float = 0.5  # B-spline knot spacing
    speed_min_m_s: float = 1.0
    speed_max_m_s: float = 6.0
    altitude_min_m: float = 5.0  # above ground
    altitude_max_m: float = 40.0
    climb_speed_m_s: float = 1.5  # vertical; below PX4's 3 m/s default climb limit
    ramp_accel_m_s2: float = 1.5  # peak along-track acceleration of speed ramps
    lateral_accel_max_m_s2: float = 3.0  # speed capped by path curvature (tilt < ~17 deg)
    hover_s: float = 3.0  # hover after take-off and before the descent
    yaw_align_rate_deg_s: float = 30.0  # yaw re-orientation rate in hovers
    yaw_rotate_min_deg_s: float = 3.0  # "rotate" yaw mode: slow constant yaw rate
    yaw_rotate_max_deg_s: float = 12.0
    ground_tilt_deg: float = 1.0  # sigma of roll/pitch when resting on uneven ground
    zone_radius_m: float = 60.0  # patterns stay about this close to the zone centre
    altitude_change_probability: float = 0.5  # new altitude before a pattern

    def __post_init__(self):
        if not 0.0 < self.speed_min_m_s <= self.speed_max_m_s:
            raise ConfigError("simulator.trajectory: need 0 < speed_min_m_s <= speed_max_m_s")
        if not 0.0 < self.altitude_min_m <= self.altitude_max_m:
            raise ConfigError("simulator.trajectory: need 0 < altitude_min_m <= altitude_max_m")
        if self.static_s < 0.0 or self.control_interval_s <= 0.0:
            raise ConfigError("simulator.trajectory: static_s >= 0, control_interval_s > 0")
        for name in ("climb_speed_m_s", "ramp_accel_m_s2", "lateral_accel_max_m_s2",
                     "yaw_align_rate_deg_s", "zone_radius_m"):
            if getattr(self, name) <= 0.0:
                raise ConfigError(f"simulator.trajectory.{name}: expected > 0")


@dataclasses.dataclass(frozen=True)
class SimImuConfig:
    """PX4 IMU (TDK ICM-20689, fmt 2.1 and 5.1), body FRD.

    DESIGN 9 asks for, per sample at 200 Hz, gyro ~2e-3 rad/s and accel ~4e-2 m/s^2 in
    flight including vibration; these match the MaRS GPS-node tuning on this vehicle
    (gyro 0.0023, accel 0.039, fmt 5.1). Split: sensor white noise gyro 0.4 deg/sqrt(h)
    (1.6e-3 rad/s per sample at 200 Hz), accel 0.06 m/s/sqrt(h) (1.4e-2 m/s^2, ~100
    ug/sqrt(Hz), typical consumer MEMS); the rest is vibration, only with motors on
    (broadband plus rotor harmonics), giving ~2e-3 rad/s and 3.5-4e-2 m/s^2 in flight.
    Biases: the ICM-20689 datasheet values were not retrieved (fmt 5.1); turn-on residuals
    are an engineering choice of the order of the vehicle's PX4 calibration offsets
    (CAL_GYRO0_ZOFF 0.011 rad/s, CAL_ACC0_*OFF 0.03-0.13 m/s^2, fmt 5.1), a fraction of
    them left after calibration. The accel Gauss-Markov (3 mg, 200 s) has the random-walk
    density sqrt(2 s^2 / tau) = 3e-3 m/s^3/sqrt(Hz) of PX4's EKF2_ACC_B_NOISE 0.003 on
    this vehicle (fmt 5.1); the gyro drift 30 deg/h is a consumer-MEMS in-run instability
    (EKF2_GYR_B_NOISE is a deliberately loose tuning value, not used).
    """

    rate_min_hz: float = 191.0  # per-flight mean rate drawn in [min, max] (fmt 2.1, 6.1)
    rate_max_hz: float = 199.0
    jitter_ms: float = 0.3  # sigma of the sample-instant jitter (software stamps, fmt 2)
    jitter_clip_ms: float = 1.0
    gyro_arw_deg_rt_h: float = 0.4
    accel_vrw_m_s_rt_h: float = 0.06
    gyro_bias_constant_deg_h: float = 180.0  # 0.05 deg/s turn-on residual
    gyro_bias_gm_sigma_deg_h: float = 30.0
    gyro_bias_gm_tau_s: float = 200.0
    accel_bias_constant_mg: float = 5.0
    accel_bias_gm_sigma_mg: float = 3.0
    accel_bias_gm_tau_s: float = 200.0
    vib_accel_broadband_m_s2: float = 0.03  # per sample, white (aliased wide-band)
    vib_gyro_broadband_rad_s: float = 8e-4
    vib_accel_harmonic_rms_m_s2: tuple[float, float, float] = (0.01, 0.01, 0.02)  # FRD
    vib_gyro_harmonic_rms_rad_s: tuple[float, float, float] = (6e-4, 6e-4, 3e-4)
    vib_second_harmonic_ratio: float = 0.5  # blade-pass (2x rotor) relative amplitude
    rotor_hover_hz: float = 95.0  # rotor frequency at hover thrust (~5700 rpm)
    rotor_hover_spread_hz: float = 5.0  # per-flight sigma (payload, battery)
    rotor_drift_sigma_hz: float = 2.0  # Gauss-Markov wander of the rotor frequency
    rotor_drift_tau_s: float = 5.0
    rotor_idle_ratio: float = 0.6  # spinning on the ground, relative to hover

    def __post_init__(self):
        _floats(self, "vib_accel_harmonic_rms_m_s2", 3)
        _floats(self, "vib_gyro_harmonic_rms_rad_s", 3)
        if not 0.0 < self.rate_min_hz <= self.rate_max_hz:
            raise ConfigError("simulator.imu: need 0 < rate_min_hz <= rate_max_hz")
        if self.jitter_clip_ms * 2e-3 >= 1.0 / self.rate_max_hz:
            raise ConfigError("simulator.imu.jitter_clip_ms: must be below half the interval")

    def error_model(self) -> ImuErrorModel:
        """The white-noise and bias part as the filter's own model type."""
        return ImuErrorModel(
            gyro_arw_deg_rt_h=self.gyro_arw_deg_rt_h,
            accel_vrw_m_s_rt_h=self.accel_vrw_m_s_rt_h,
            gyro_bias_constant_deg_h=self.gyro_bias_constant_deg_h,
            gyro_bias_gm_sigma_deg_h=self.gyro_bias_gm_sigma_deg_h,
            gyro_bias_gm_tau_s=self.gyro_bias_gm_tau_s,
            accel_bias_constant_mg=self.accel_bias_constant_mg,
            accel_bias_gm_sigma_mg=self.accel_bias_gm_sigma_mg,
            accel_bias_gm_tau_s=self.accel_bias_gm_tau_s,
        )


@dataclasses.dataclass(frozen=True)
class SimGnssConfig:
    """PX4 conventional GNSS (u-blox M8N class, fmt 2.2, 4, 5.2), errors in NED (N, E, D).

    Error against the truth antenna position = campaign offset + zone offset +
    Gauss-Markov + white, the fix reporting the position ``latency_s`` before its stamp.
    Campaign offset: the RTK base's survey-in datum, limited to 3.0 m accuracy in the
    flight-stack base config (fmt 2.4, 4.2): sigma (1.3, 1.3, 2.2) m is 2.9 m 3-D. Zone
    offset (receiver error differing between sites and sessions: satellite geometry,
    multipath near cliffs), Gauss-Markov and white noise are engineering choices giving a
    horizontal error of ~2.3 m RMS (mars_1: 1.86 m RMS, fmt 4.2) and ~3.5 m 3-D (the seed
    paper: GNSS 2-5 m). Reported accuracy: h_acc 0.8-1.5 m (mars_1 reported 0.77 m while
    its error was 1.86 m RMS; real-fix sigma 0.8-4 m, fmt 4.2), cov_x == cov_y as MAVROS
    writes it (fmt 2.2); v_acc about 1.7 h_acc. Latency 0.11 s = EKF2_GPS_DELAY on the
    vehicle (fmt 4.1). Lever arm: 0.21 m above the IMU as the dataset authors assume
    (fmt 2.8, 4.1), FRD (0, 0, -0.21).
    """

    rate_hz: float = 5.0  # GPS_RAW_INT at 5 Hz (fmt 2.2)
    latency_s: float = 0.11
    stamp_jitter_ms: float = 2.0  # sigma of the arrival-stamp jitter on the system clock
    lever_arm_m: tuple[float, float, float] = (0.0, 0.0, -0.21)
    campaign_offset_sigma_m: tuple[float, float, float] = (1.3, 1.3, 2.2)
    campaign_offset_m: tuple[float, float, float] | None = None  # explicit, else drawn
    zone_offset_sigma_m: tuple[float, float, float] = (0.7, 0.7, 1.0)
    # explicit per-zone offsets, flat (n1, e1, d1, n2, e2, d2, ...), else drawn
    zone_offsets_m: tuple[float, ...] | None = None
    gm_sigma_m: tuple[float, float, float] = (0.6, 0.6, 1.0)
    gm_tau_s: float = 180.0
    white_sigma_m: tuple[float, float, float] = (0.25, 0.25, 0.4)
    reported_h_min_m: float = 0.8  # per-flight level of h_acc, uniform in [min, max]
    reported_h_max_m: float = 1.5
    reported_v_ratio: float = 1.7  # v_acc / h_acc
    reported_wander: float = 0.1  # log-sigma of the slow wander of the reported accuracy
    reported_wander_tau_s: float = 60.0
    # Errors a flight reveals (default off: the seed paper's protocol). Satellite geometry:
    # a dilution factor exp(GM) scales a per-flight range-bias vector and the reported
    # accuracy alike; multipath: near terrain features (sites per zone), an error pushing
    # the fix away from the site plus a burst process, both fading with distance, and the
    # reported accuracy rising with them, as real receivers' do.
    revealing_errors: bool = False
    geometry_log_sigma: float = 0.4  # log-sigma of the dilution factor
    geometry_tau_s: float = 40.0
    geometry_bias_sigma_m: tuple[float, float, float] = (0.8, 0.8, 1.2)  # per flight
    multipath_sites_per_zone: int = 3
    multipath_radius_m: float = 20.0  # Gaussian fade of the multipath with distance
    multipath_push_m: float = 2.0  # horizontal push away from the site at the site
    multipath_sigma_m: tuple[float, float, float] = (1.0, 1.0, 1.5)  # burst process
    multipath_tau_s: float = 5.0
    # Satellite geometry (a sub-option of revealing_errors, default off): the geometry
    # part is the weighted least-squares fix of per-satellite range biases over the
    # satellites tracked at the moment (blends.data.constellation) instead of the
    # dilution model, and the reported accuracy is UERE x HDOP / VDOP of that set, the
    # UERE drawn per flight in [reported_h_min_m, reported_h_max_m]. Satellites are lost
    # below antenna_mask_deg above the tilted antenna's plane and behind the terrain
    # features (the multipath sites: cylinders of the radius and height below), and
    # re-enter the fix reacquire_s after they are visible again.
    satellite_geometry: bool = False
    satellites: int = 14  # above the elevation mask, fixed over a flight (GPS + GLONASS)
    elevation_mask_deg: float = 10.0
    antenna_mask_deg: float = 5.0
    reacquire_s: float = 2.0
    pdop_mask: float = 25.0  # no fix above this PDOP (u-blox's default navigation mask)
    range_bias_sigma_m: float = 0.8  # per satellite and flight: ephemeris and clock
    iono_vertical_sigma_m: float = 1.0  # per flight, mapped to the slant by obliquity
    range_multipath_sigma_m: float = 0.3  # per satellite at the zenith, / sin(elevation)
    range_multipath_tau_s: float = 20.0
    # Non-line-of-sight reception: a satellite below nlos_elevation_deg is received by a
    # reflection, with this probability per flight, its range longer by an exponential
    # bias of mean nlos_bias_m (positive: the reflected path is longer).
    nlos_probability: float = 0.3
    nlos_elevation_deg: float = 30.0
    nlos_bias_m: float = 3.0
    terrain_feature_radius_m: float = 8.0
    terrain_feature_height_m: float = 25.0  # above the ground

    def __post_init__(self):
        for name in ("lever_arm_m", "campaign_offset_sigma_m", "zone_offset_sigma_m",
                     "gm_sigma_m", "white_sigma_m", "geometry_bias_sigma_m",
                     "multipath_sigma_m"):
            _floats(self, name, 3)
        if min(self.geometry_tau_s, self.multipath_tau_s, self.multipath_radius_m) <= 0.0:
            raise ConfigError("simulator.gnss: geometry_tau_s, multipath_tau_s and "
                              "multipath_radius_m must be > 0")
        if self.multipath_sites_per_zone < 0:
            raise ConfigError("simulator.gnss.multipath_sites_per_zone: expected >= 0")
        _floats(self, "campaign_offset_m", 3, optional=True)
        _floats(self, "zone_offsets_m", None, optional=True)
        if self.zone_offsets_m is not None and len(self.zone_offsets_m) % 3:
            raise ConfigError("simulator.gnss.zone_offsets_m: expected 3 values per zone")
        if self.rate_hz <= 0.0 or self.gm_tau_s <= 0.0 or self.latency_s < 0.0:
            raise ConfigError("simulator.gnss: rate_hz > 0, gm_tau_s > 0, latency_s >= 0")
        if not 0.0 < self.reported_h_min_m <= self.reported_h_max_m:
            raise ConfigError("simulator.gnss: need 0 < reported_h_min_m <= reported_h_max_m")
        if self.satellite_geometry and not self.revealing_errors:
            raise ConfigError("simulator.gnss.satellite_geometry: a sub-option of "
                              "revealing_errors; set revealing_errors = true as well")
        if self.satellites < 5:
            raise ConfigError(f"simulator.gnss.satellites: expected at least 5 (a fix needs "
                              f"4), got {self.satellites}")
        if not 0.0 <= self.elevation_mask_deg < 90.0:
            raise ConfigError("simulator.gnss.elevation_mask_deg: expected 0 <= mask < 90")
        if not -90.0 < self.antenna_mask_deg < 90.0:
            raise ConfigError("simulator.gnss.antenna_mask_deg: expected -90 < mask < 90")
        if not 0.0 <= self.nlos_probability <= 1.0:
            raise ConfigError(f"simulator.gnss.nlos_probability: expected 0..1, got "
                              f"{self.nlos_probability}")
        if self.nlos_bias_m < 0.0:
            raise ConfigError("simulator.gnss.nlos_bias_m: expected >= 0")
        if not self.pdop_mask >= 1.0:
            raise ConfigError(f"simulator.gnss.pdop_mask: expected >= 1, got {self.pdop_mask}")
        if min(self.reacquire_s, self.range_bias_sigma_m, self.iono_vertical_sigma_m,
               self.range_multipath_sigma_m, self.terrain_feature_radius_m,
               self.terrain_feature_height_m) < 0.0 or self.range_multipath_tau_s <= 0.0:
            raise ConfigError("simulator.gnss: reacquire_s, range_bias_sigma_m, "
                              "iono_vertical_sigma_m, range_multipath_sigma_m, "
                              "terrain_feature_radius_m and terrain_feature_height_m must be "
                              ">= 0 and range_multipath_tau_s > 0")


@dataclasses.dataclass(frozen=True)
class SimRtkConfig:
    """RTK receiver 1 (u-blox C94-M8P, 8 Hz, fmt 2.4) and the ground-truth lanes (fmt 2.6).

    Fixed: sigma 1.4 cm horizontal, 1.0 cm vertical (the reported floor); float: ~12 cm
    (fmt 2.4, 4.2). Reported variances are these sigmas squared. The RTK fix is of the
    point ``lever_arm_m`` from the IMU (default the IMU point itself, as the dataset's
    truth is, so RTK-based labels need no antenna geometry).
    """

    rate_hz: float = 8.0
    sigma_fixed_h_m: float = 0.014
    sigma_fixed_v_m: float = 0.010
    sigma_float_h_m: float = 0.12
    sigma_float_v_m: float = 0.12
    mean_fixed_s: float = 90.0  # mean dwell in RTK-fixed (rtk_status 1)
    mean_float_s: float = 5.0  # mean dwell in float (rtk_status 0)
    lever_arm_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    truth_rate_hz: float = 100.0  # "ground_truth_80hz" is a ~100 Hz grid (fmt 2.6)

    def __post_init__(self):
        _floats(self, "lever_arm_m", 3)
        if min(self.rate_hz, self.truth_rate_hz, self.mean_fixed_s, self.mean_float_s) <= 0:
            raise ConfigError("simulator.rtk: rates and dwell times must be > 0")


_DEFAULT_FLIGHTS = tuple(f"mars_{i}" for i in range(1, 18))


@dataclasses.dataclass(frozen=True)
class SimCampaignConfig:
    """The campaign: ENU reference, flight zones, the flight table and the clocks.

    Reference: the dataset's "negev" ENU origin (fmt 4.3). Flights are ~1 km from it
    (mars_1 starts near ENU (-865, -463, 16), fmt 2.6); zones are a few hundred metres
    apart. Flight table: the seed paper's 23.7 min of training flights from zones 1 and 2
    (dataset section), with one validation flight per training zone so that the
    checkpoint is picked on both; and six test flights instead of the paper's two, three
    from the trained zones and three from the unseen zone 3, so that each zone kind has a
    mean and a spread. Patterns are "+"-joined primitive names (circle, figure8,
    lawnmower, waypoints, hover). Absolute times are Unix seconds around 2021-10-06 (the
    AMADEE-20 campaign, fmt 2).
    """

    ref_lat_deg: float = 30.599929
    ref_lon_deg: float = 34.867308
    ref_alt_m: float = 526.594
    zone_east_m: tuple[float, ...] = (-865.0, -610.0, -1160.0)  # zone centres, ENU
    zone_north_m: tuple[float, ...] = (-463.0, -720.0, -250.0)
    zone_ground_up_m: tuple[float, ...] = (16.0, 12.0, 21.0)  # IMU height at rest, ENU up
    flight_names: tuple[str, ...] = _DEFAULT_FLIGHTS
    flight_zones: tuple[int, ...] = (1, 1, 1, 1, 1, 1, 2, 2, 2, 2, 2, 2, 3, 1, 2, 3, 3)
    flight_splits: tuple[str, ...] = (("train",) * 5 + ("val",) + ("train",) * 4 + ("val",)
                                      + ("test",) * 6)
    flight_durations_s: tuple[float, ...] = (142.0, 118.0, 156.0, 104.0, 131.0, 127.0, 138.0,
                                             112.0, 149.0, 121.0, 124.0, 137.0, 151.0, 128.0,
                                             133.0, 146.0, 124.0)
    flight_patterns: tuple[str, ...] = (
        "circle", "figure8+hover", "lawnmower", "waypoints", "circle+figure8",
        "lawnmower+circle", "figure8", "waypoints+hover", "lawnmower+figure8",
        "circle+waypoints", "hover+circle", "figure8+waypoints", "lawnmower+circle",
        "waypoints+figure8", "circle+lawnmower", "figure8+circle", "waypoints+lawnmower")
    # quick campaign: 4 train + 1 val + 2 test flights of 45-65 s, same zones and patterns
    quick_flights: tuple[str, ...] = ("mars_1", "mars_2", "mars_6", "mars_7", "mars_8",
                                      "mars_12", "mars_13")
    quick_durations_s: tuple[float, ...] = (50.0, 45.0, 52.0, 55.0, 48.0, 60.0, 65.0)
    start_unix_s: float = 1633500000.0  # first flight's first IMU sample
    flight_spacing_s: float = 1800.0  # start-to-start, plus up to a quarter of it at random
    t_pximu_imugt_min_s: float = 0.05  # GNSS clock - IMU clock, drawn per run
    t_pximu_imugt_max_s: float = 0.25
    t_mag_gps_extra_max_s: float = 0.2  # t_mag_gps - t_pximu_imugt in (0.007, max] (fmt 6.1)

    def __post_init__(self):
        for name in ("zone_east_m", "zone_north_m", "zone_ground_up_m", "flight_zones",
                     "flight_durations_s", "quick_durations_s"):
            _floats(self, name)
        object.__setattr__(self, "flight_zones", tuple(int(z) for z in self.flight_zones))
        nz = len(self.zone_east_m)
        if len(self.zone_north_m) != nz or len(self.zone_ground_up_m) != nz:
            raise ConfigError("simulator.campaign: zone_east_m, zone_north_m and "
                              "zone_ground_up_m need one value per zone")
        n = len(self.flight_names)
        for name in ("flight_zones", "flight_splits", "flight_durations_s", "flight_patterns"):
            if len(getattr(self, name)) != n:
                raise ConfigError(f"simulator.campaign.{name}: expected {n} entries, one per "
                                  "flight name")
        if len(set(self.flight_names)) != n:
            raise ConfigError("simulator.campaign.flight_names: names must be unique")
        bad = [z for z in self.flight_zones if not 1 <= z <= nz]
        if bad:
            raise ConfigError(f"simulator.campaign.flight_zones: zone {bad[0]} outside 1..{nz}")
        bad = [s for s in self.flight_splits if s not in ("train", "val", "test")]
        if bad:
            raise ConfigError(f"simulator.campaign.flight_splits: {bad[0]!r}; expected "
                              "'train', 'val' or 'test'")
        if len(self.quick_flights) != len(self.quick_durations_s):
            raise ConfigError("simulator.campaign: quick_flights and quick_durations_s differ "
                              "in length")
        unknown = [q for q in self.quick_flights if q not in self.flight_names]
        if unknown:
            raise ConfigError(f"simulator.campaign.quick_flights: unknown flight {unknown[0]!r}")


@dataclasses.dataclass(frozen=True)
class SimulatorConfig:
    """Every parameter of the built-in campaign simulator, in human units."""

    seed: int = 2021
    trajectory: SimTrajectoryConfig = dataclasses.field(default_factory=SimTrajectoryConfig)
    imu: SimImuConfig = dataclasses.field(default_factory=SimImuConfig)
    gnss: SimGnssConfig = dataclasses.field(default_factory=SimGnssConfig)
    rtk: SimRtkConfig = dataclasses.field(default_factory=SimRtkConfig)
    campaign: SimCampaignConfig = dataclasses.field(default_factory=SimCampaignConfig)


# --------------------------------------------------------------------------- experiment


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
    """Training data, labels and the evaluation protocol (DESIGN sections 8 and 10)."""

    # "rtk_tfs": the seed paper's labels (TFS with the RTK fixes as measurements);
    # "truth": the ground-truth poses (simulation; velocity differentiated if absent).
    label_source: str = "rtk_tfs"
    rtk_lever_arm_m: tuple[float, float, float] = (0.0, 0.0, 0.0)  # RTK antenna, body FRD
    train_realizations: int = 4  # outage realizations per training flight (cached)
    train_outage_lengths_s: tuple[float, ...] = (10.0, 30.0, 60.0)
    outage_margin_s: float = 20.0  # outages stay this far from the ends of a flight
    test_outage_s: float = 10.0  # the seed paper's protocol: one outage per test flight
    # random outage placements per flight and length (six test flights: 8 keeps the demo
    # near its earlier run time with 3x the flights)
    monte_carlo: int = 8
    outage_lengths_s: tuple[float, ...] = (10.0, 30.0, 60.0)
    seed: int = 0

    def __post_init__(self):
        if self.label_source not in ("rtk_tfs", "truth"):
            raise ConfigError(f"experiment.label_source: {self.label_source!r}; expected "
                              "'rtk_tfs' or 'truth'")
        if self.train_realizations < 1 or self.monte_carlo < 0:
            raise ConfigError("experiment: train_realizations >= 1 and monte_carlo >= 0")
        if min(self.train_outage_lengths_s + self.outage_lengths_s + (self.test_outage_s,)) <= 0:
            raise ConfigError("experiment: outage lengths must be > 0 s")

