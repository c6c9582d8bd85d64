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
    heading_alignment_window_s: float = 60.0
    initial_sigma_position_m: float = 3.0
    initial_sigma_velocity_m_s: float = 0.5
    initial_sigma_tilt_deg: float = 2.0
    initial_sigma_heading_deg: float = 10.0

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
