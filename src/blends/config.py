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
from pathlib import Path
from typing import Any

import yaml

DEG = math.pi / 180.0
G0 = 9.80665  # standard gravity, for mg and g units only
SQRT_HOUR = 60.0  # sqrt(3600 s)


class ConfigError(ValueError):
    """A configuration file or value that cannot be used."""


@dataclasses.dataclass(frozen=True)
class ImuErrorModel:
    """IMU errors: white noise densities and biases (random constant + Gauss-Markov) per axis."""

    gyro_arw_deg_rt_h: float = 0.5
    accel_vrw_m_s_rt_h: float = 0.2
    gyro_bias_constant_deg_h: float = 200.0
    gyro_bias_gm_sigma_deg_h: float = 20.0
    gyro_bias_gm_tau_s: float = 300.0
    accel_bias_constant_mg: float = 10.0
    accel_bias_gm_sigma_mg: float = 2.0
    accel_bias_gm_tau_s: float = 300.0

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
    # "reported": receiver variances times gnss_reported_scale**2; "fixed": the sigmas below.
    gnss_noise: str = "reported"
    gnss_reported_scale: float = 1.5
    gnss_sigma_horizontal_m: float = 1.5
    gnss_sigma_vertical_m: float = 3.0
    gnss_sigma_floor_m: float = 0.3
    gnss_latency_s: float = 0.0
    lever_arm_m: tuple[float, float, float] = (0.0, 0.0, 0.0)  # antenna in body FRD
    gating_probability: float = 0.9999  # chi-square gate on the 3-D innovation
    covariance_rate_hz: float = 50.0  # error-covariance propagation rate (<= IMU rate)
    record_interval_s: float = 0.2  # records while GNSS is absent, at this interval
    max_imu_gap_s: float = 0.05  # IMU intervals above this are reported
    static_duration_s: float = 2.0  # leading rest used for roll/pitch alignment
    initial_heading_deg: float | None = None  # known heading; None aligns in motion
    heading_alignment_window_s: float = 30.0
    initial_sigma_position_m: float = 3.0
    initial_sigma_velocity_m_s: float = 0.5
    initial_sigma_tilt_deg: float = 2.0
    initial_sigma_heading_deg: float = 10.0
    # Blocks are fed back into the nominal state once their sigma is below these.
    feedback_max_sigma_attitude_deg: float = 5.0
    feedback_bias_sigma_factor: float = 3.0  # times the prior bias sigma
    # The backward filter starts with no information: its covariance is this factor
    # times the forward initial covariance (the TFS is tested not to depend on it).
    backward_diffuse_scale: float = 1e6

    @property
    def gating_threshold(self) -> float:
        from scipy.stats import chi2

        return float(chi2.ppf(self.gating_probability, 3))


def _build(cls, data: dict[str, Any], path: str):
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs = {}
    for key, value in data.items():
        if key not in fields:
            raise ConfigError(
                f"{path}.{key}: unknown key; expected one of {', '.join(sorted(fields))}"
            )
        default = getattr(cls(), key)
        if dataclasses.is_dataclass(default):
            kwargs[key] = _build(type(default), value, f"{path}.{key}")
        elif isinstance(default, tuple):
            kwargs[key] = tuple(float(v) for v in value)
        else:
            kwargs[key] = value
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


@dataclasses.dataclass(frozen=True)
class BlendsConfig:
    """BLENDS learning: features, network, fusion output scaling, loss and training.

    Lengths of sequences are in record epochs; times in seconds; the correction scales
    are the SI size of one unit of the correction head's output, per error-state block
    (they also serve as the units in which the dx and sigma features are expressed).
    """

    feature_set: str = "paper"  # "paper": [dx_f, dx_b, P_f, P_b]; "context": plus context
    feature_log_sigma_max: float = 9.0  # |ln(sigma / block scale)| cap (diffuse P_b)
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
    epochs: int = 40
    batch_size: int = 1  # flights (sample realizations) per optimizer step
    learning_rate: float = 1e-3
    weight_decay: float = 1e-2
    warmup_fraction: float = 0.05  # of all optimizer steps, linear warm-up
    min_lr_fraction: float = 0.05  # cosine decays to this fraction of the peak rate
    grad_clip_norm: float = 1.0
    patience_epochs: int = 0  # stop after this many epochs without a better val loss; 0 off
    num_threads: int = 1  # torch threads (<= 2); 2 measured up to 4x slower on a busy 2-core box
    seed: int = 0

    def __post_init__(self):
        if self.feature_set not in ("paper", "context"):
            raise ConfigError(
                f"blends.feature_set: {self.feature_set!r}; expected 'paper' or 'context'"
            )
        if self.d_model % self.num_heads or self.d_model % 2:
            raise ConfigError("blends.d_model must be even and divisible by num_heads")
        if not 0 <= self.window_overlap < self.window_len // 2 + 1:
            raise ConfigError("blends.window_overlap must be in [0, window_len / 2]")
        if min(self.num_layers, self.num_heads, self.window_len, self.epochs) < 1:
            raise ConfigError("blends: num_layers, num_heads, window_len, epochs must be >= 1")
        if self.batch_size < 1 or self.num_threads < 1:
            raise ConfigError("blends: batch_size and num_threads must be >= 1")
        if not 0.0 < self.pe_min_period_s < self.pe_max_period_s:
            raise ConfigError("blends: need 0 < pe_min_period_s < pe_max_period_s")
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
