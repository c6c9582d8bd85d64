"""IMU noise from the flight itself, and turn-on bias priors widened by what the data show.

Nobody knows an airframe's in-flight noise: vibration adds to the sensor's own white
noise, often by far. The white-noise level of each axis is measured from the content
above the vehicle's motion band: the samples of up to ``MAX_WINDOWS`` windows of
``WINDOW_S`` spread over the log are high-pass filtered (zero phase, fourth-order
Butterworth at a tenth of the sampling rate, above a quadrotor's manoeuvres); the
residual power divided by the filter's white-noise power gain is the per-sample
variance. The median of the log's louder half of windows is taken (the motors-on part
of a log that starts or ends on the ground; a glitch in a few windows does not count),
the largest axis is taken (an isotropic model must not be optimistic on any axis) and
the per-sample sigma becomes a density, sigma * sqrt(dt).
Narrow-band rotor harmonics are counted as white noise of the same power: conservative,
since a vibration that oscillates integrates to less than white noise does.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from blends.config import DEG, G0, SQRT_HOUR, FilterConfig, ImuErrorModel
from blends.navigation.sensors import ImuData

WINDOW_S = 1.0
MAX_WINDOWS = 300
# Ratio between configured and estimated density beyond which the configuration is
# called out (issue 10: "disagrees by more than 3x").
DISAGREEMENT_RATIO = 3.0
# A turn-on bias estimate beyond this many prior sigmas widens the prior to it.
BIAS_PRIOR_SIGMAS = 3.0


@dataclasses.dataclass
class NoiseModelChoice:
    """The IMU error model the filters use, what the data gave and why."""

    used: ImuErrorModel
    configured: ImuErrorModel
    source: str  # "estimated" or "configured"
    gyro_arw_deg_rt_h: float  # estimated from the data
    accel_vrw_m_s_rt_h: float
    gyro_bias_deg_h: float | None  # turn-on bias magnitude seen at rest (largest axis)
    accel_bias_mg: float | None  # |specific force| - gravity at rest
    warnings: list[str]

    def summary(self) -> dict:
        """JSON-ready figures in human units (the ``noise`` part of the quality object)."""
        def finite(v):  # JSON has no NaN: a log too short to measure gives None
            return float(v) if np.isfinite(v) else None

        estimated = {"gyro_arw_deg_rt_h": finite(self.gyro_arw_deg_rt_h),
                     "accel_vrw_m_s_rt_h": finite(self.accel_vrw_m_s_rt_h)}
        if self.gyro_bias_deg_h is not None:
            estimated["gyro_turn_on_bias_deg_h"] = self.gyro_bias_deg_h
        if self.accel_bias_mg is not None:
            estimated["accel_bias_lower_bound_mg"] = self.accel_bias_mg
        return {"estimated": estimated, "configured": dataclasses.asdict(self.configured),
                "used": self.source, "used_model": dataclasses.asdict(self.used),
                "warnings": list(self.warnings)}


def _window_starts(n: int, width: int) -> np.ndarray:
    count = min(MAX_WINDOWS, n // width)
    if count < 1:
        return np.zeros(0, dtype=np.int64)
    return np.linspace(0, n - width, count).astype(np.int64)


def _highpass_response(n: int) -> np.ndarray:
    """Amplitude response on the rFFT grid of n samples of a 4th-order Butterworth
    high-pass at a tenth of the sample rate run forward and backward (zero phase: |H|^2).
    numpy's FFT instead of scipy.signal, whose import pulls in scipy.stats (a second of
    every command's start)."""
    f = np.fft.rfftfreq(n)
    out = np.zeros(f.size)
    out[1:] = 1.0 / (1.0 + (0.1 / f[1:]) ** 8)
    return out


def white_noise_sigma(t: np.ndarray, data: np.ndarray) -> float:
    """Per-sample white-noise sigma (largest axis) above the motion band of ``data`` (n, 3).

    NaN when the log is too short for one window.
    """
    dt = float(np.median(np.diff(t)))
    width = max(int(round(WINDOW_S / dt)), 32)
    starts = _window_starts(t.size, width)
    if starts.size == 0:
        return float("nan")
    windows = data[starts[:, None] + np.arange(width)[None, :]]  # (w, width, 3)
    # A linear trend per window keeps the FFT's wrap-around from looking like a step.
    ramp = np.linspace(-1.0, 1.0, width)[None, :, None]
    windows = windows - windows.mean(axis=1, keepdims=True)
    windows = windows - ramp * (np.sum(windows * ramp, axis=1, keepdims=True)
                                / np.sum(ramp**2))
    response = _highpass_response(width)
    residual = np.fft.irfft(np.fft.rfft(windows, axis=1) * response[None, :, None], n=width,
                            axis=1)
    power = np.mean(residual[:, width // 8: width - width // 8] ** 2, axis=1)  # (w, 3)
    gain = float(np.mean(response**2))  # white-noise power gain of the high-pass
    loud = np.sort(power, axis=0)[power.shape[0] // 2:]
    # The median of the louder half: a glitch (a burst of a few samples) is not noise,
    # and one window holding it would otherwise dominate the mean.
    return float(np.sqrt(np.max(np.median(loud, axis=0)) / gain))


def rest_bias_figures(gyro_rest_bias: np.ndarray | None, accel_rest_mean: np.ndarray | None,
                      local_gravity: float) -> tuple[float | None, float | None]:
    """(gyro turn-on bias [deg/h], accel bias lower bound [mg]) seen over a rest window."""
    if gyro_rest_bias is None or accel_rest_mean is None:
        return None, None
    gyro = float(np.max(np.abs(gyro_rest_bias)) / DEG * 3600.0)
    accel = float(abs(np.linalg.norm(accel_rest_mean) - local_gravity) / (1e-3 * G0))
    return gyro, accel


def choose_noise_model(imu: ImuData, config: FilterConfig, gyro_bias_deg_h: float | None = None,
                       accel_bias_mg: float | None = None) -> NoiseModelChoice:
    """The IMU error model to filter with: the data's white noise unless configured otherwise,
    and bias priors at least as wide as the turn-on bias seen at rest."""
    configured = config.imu
    dt = float(np.median(np.diff(imu.t)))
    arw = white_noise_sigma(imu.t, imu.gyro) * np.sqrt(dt) / DEG * SQRT_HOUR
    vrw = white_noise_sigma(imu.t, imu.accel) * np.sqrt(dt) * SQRT_HOUR
    warnings: list[str] = []
    for name, est, conf, unit in (("gyro_arw_deg_rt_h", arw, configured.gyro_arw_deg_rt_h,
                                   "deg/sqrt(h)"),
                                  ("accel_vrw_m_s_rt_h", vrw, configured.accel_vrw_m_s_rt_h,
                                   "m/s/sqrt(h)")):
        if np.isfinite(est) and est > 0 and not (1.0 / DISAGREEMENT_RATIO <= conf / est
                                     <= DISAGREEMENT_RATIO):
            warnings.append(f"filter.imu.{name} = {conf:g} {unit} disagrees with the "
                            f"{est:.3g} {unit} measured in this flight by more than "
                            f"{DISAGREEMENT_RATIO:g}x")
    source = config.imu_noise
    if source not in ("estimated", "configured"):
        raise ValueError(f"filter.imu_noise: {source!r}; expected 'estimated' or 'configured'")
    used = configured
    if source == "estimated":
        if np.isfinite(arw) and np.isfinite(vrw) and arw > 0 and vrw > 0:
            used = dataclasses.replace(used, gyro_arw_deg_rt_h=float(arw),
                                       accel_vrw_m_s_rt_h=float(vrw))
        else:
            source = "configured"
            warnings.append("the IMU noise cannot be measured in this log (too short, or "
                            "no high-frequency content): configured values used")
        used = widen_bias_priors(used, gyro_bias_deg_h, accel_bias_mg, warnings)
    return NoiseModelChoice(used, configured, source, float(arw), float(vrw), gyro_bias_deg_h,
                            accel_bias_mg, warnings)


def widen_bias_priors(model: ImuErrorModel, gyro_bias_deg_h: float | None,
                         accel_bias_mg: float | None, warnings: list[str]) -> ImuErrorModel:
    """Random-constant sigmas raised to the turn-on bias the data show, when they exceed
    the prior by more than ``BIAS_PRIOR_SIGMAS`` sigmas."""
    for seen, field, gm_field, unit, what in (
            (gyro_bias_deg_h, "gyro_bias_constant_deg_h", "gyro_bias_gm_sigma_deg_h", "deg/h",
             "gyro turn-on bias {:.0f} deg/h"),
            (accel_bias_mg, "accel_bias_constant_mg", "accel_bias_gm_sigma_mg", "mg",
             "accelerometer bias of at least {:.0f} mg")):
        sig = np.hypot(getattr(model, field), getattr(model, gm_field))
        if seen is not None and seen > BIAS_PRIOR_SIGMAS * sig:
            warnings.append(f"{what.format(seen)} is beyond {BIAS_PRIOR_SIGMAS:g} sigma of "
                            f"the prior ({sig:.0f} {unit}): prior widened to it")
            model = dataclasses.replace(model, **{field: float(seen)})
    return model
