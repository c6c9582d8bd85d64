"""Initial alignment: roll and pitch from gravity at rest, heading in motion.

A quadrotor's heading is not its course, so heading is not taken from the GNSS track.
Instead the specific force, rotated by the gyro-integrated attitude in a frame with an
unknown heading offset, is integrated twice from rest and matched to the GNSS
displacement: the 2-D rotation that best maps one onto the other (a closed-form
Procrustes solution) is the heading at the start. A known heading can be given instead.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from blends.config import DEG, FilterConfig
from blends.data.flight import ImuData, PositionFixes
from blends.navigation import earth, rotation
from blends.navigation.mechanization import integrate
from blends.navigation.state import make_state


class AlignmentError(RuntimeError):
    """The data do not allow an alignment (no rest at the start, no fixes)."""


@dataclasses.dataclass
class Alignment:
    x0: np.ndarray  # nominal state at imu.t[0]
    sigma0: np.ndarray  # (15,) initial error sigmas
    heading_source: str  # "given", "motion", "bank" or "none"
    heading_quality: float  # 0..1, agreement of the motion fit
    static_accel_std: float  # m/s^2 over the leading rest window
    warnings: list[str]
    roll: float
    pitch: float
    gyro_rest: np.ndarray  # mean gyro over the rest window
    pad: tuple[float, float, float]  # antenna position at rest (lat, lon, h)
    lever_arm_m: tuple[float, float, float]
    t_leave: float | None  # when the GNSS first shows the vehicle off the pad

    def with_heading(self, yaw: float, sigma: float, source: str) -> Alignment:
        """The same alignment with another initial heading (rad) and its sigma."""
        x0, sigma0 = _initial_state(self.roll, self.pitch, yaw, self.gyro_rest, self.pad,
                                    self.lever_arm_m, self.sigma0)
        sigma0[8] = sigma
        return dataclasses.replace(self, x0=x0, sigma0=sigma0, heading_source=source)


def _initial_state(roll, pitch, yaw, gyro_rest, pad, lever_arm_m, sigma0):
    dcm = rotation.euler_to_dcm(roll, pitch, yaw)
    # The gyro turn-on bias is the rest-window mean less the Earth rate it also senses.
    bg = gyro_rest - dcm.T @ earth.earth_rate_n(pad[0])
    lat, lon, h = earth.ned_to_geodetic(-(dcm @ np.asarray(lever_arm_m)), pad)
    x0 = make_state(float(lat), float(lon), float(h), np.zeros(3), rotation.dcm_to_quat(dcm),
                    bg=bg)
    return x0, np.array(sigma0, dtype=float)


def leave_time(fixes: PositionFixes, t_rest_end: float, distance_m: float = 3.0,
               n_consecutive: int = 5):
    """When the GNSS first shows the vehicle off the pad for good, or None.

    Off the pad means ``n_consecutive`` fixes in a row farther than ``distance_m`` or
    four times the fixes' own horizontal sigma from the mean position at rest, so a
    noisy receiver does not fake a departure.
    """
    p_fix = earth.geodetic_to_ned(fixes.lat, fixes.lon, fixes.alt,
                                  (fixes.lat[0], fixes.lon[0], fixes.alt[0]))[:, :2]
    at_rest = fixes.t <= t_rest_end
    p_pad = p_fix[at_rest].mean(axis=0) if np.any(at_rest) else p_fix[0]
    sigma_h = np.sqrt(np.median(fixes.var_ned[:, 0] + fixes.var_ned[:, 1]))
    limit = max(distance_m, 4.0 * sigma_h)
    away = (fixes.t > t_rest_end) & (np.linalg.norm(p_fix - p_pad, axis=1) > limit)
    run = np.convolve(away.astype(int), np.ones(n_consecutive, dtype=int), mode="valid")
    first = np.flatnonzero(run == n_consecutive)
    return float(fixes.t[first[0]]) if first.size else None


def _level(accel_mean: np.ndarray) -> tuple[float, float]:
    fx, fy, fz = accel_mean
    return float(np.arctan2(-fy, -fz)), float(np.arctan2(fx, np.hypot(fy, fz)))


def _motion_heading(imu: ImuData, fixes: PositionFixes, roll: float, pitch: float,
                    bg: np.ndarray, t_rest_end: float, window_s: float, ref) -> tuple[float, float]:
    """Heading at imu.t[0] and a fit quality in [0, 1]; NaN heading without motion.

    The IMU is mechanized from the start with heading 0. From shortly before the vehicle
    first leaves the pad horizontally, over ``window_s``, it predicts a horizontal
    displacement u(tau); the GNSS gives positions p(tau). The model
    p = p0 + v0 tau + b tau^2 / 2 + Rz(yaw) u is linear in (cos yaw, sin yaw, p0, v0, b):
    v0 absorbs a slow drift at the window start, b the horizontal acceleration error of a
    residual tilt (accelerometer bias). Rz(yaw) is the heading offset of the whole
    gyro-propagated attitude, hence the heading at the start.
    """
    t_leave = leave_time(fixes, t_rest_end)
    if t_leave is None:
        return float("nan"), 0.0
    p_fix = earth.geodetic_to_ned(fixes.lat, fixes.lon, fixes.alt, ref)[:, :2]
    t_s = max(t_rest_end, t_leave - 3.0)
    x0 = make_state(ref[0], ref[1], ref[2], np.zeros(3),
                    rotation.dcm_to_quat(rotation.euler_to_dcm(roll, pitch, 0.0)), bg=bg)
    before = imu.t <= t_s
    x_s = integrate(x0, imu.t[before], imu.gyro[before], imu.accel[before])[-1]
    x_s[:3] = ref
    x_s[3:6] = 0.0
    window = (imu.t >= imu.t[before][-1]) & (imu.t <= t_s + window_s)
    t = imu.t[window]
    sel = (fixes.t > t_s) & (fixes.t <= t[-1])
    if t.size < 10 or np.count_nonzero(sel) < 10:
        return float("nan"), 0.0
    xs = integrate(x_s, t, imu.gyro[window], imu.accel[window])
    p_imu = earth.geodetic_to_ned(xs[:, 0], xs[:, 1], xs[:, 2], ref)[:, :2]
    tau = fixes.t[sel] - t_s
    u = np.column_stack([np.interp(fixes.t[sel], t, p_imu[:, j]) for j in range(2)])
    one, zero = np.ones_like(tau), np.zeros_like(tau)
    a = np.block([
        [u[:, :1], -u[:, 1:], one[:, None], zero[:, None], tau[:, None], zero[:, None],
         0.5 * tau[:, None] ** 2, zero[:, None]],
        [u[:, 1:], u[:, :1], zero[:, None], one[:, None], zero[:, None], tau[:, None],
         zero[:, None], 0.5 * tau[:, None] ** 2],
    ])
    sol = np.linalg.lstsq(a, np.r_[p_fix[sel, 0], p_fix[sel, 1]], rcond=None)[0]
    scale = float(np.hypot(sol[0], sol[1]))
    return float(np.arctan2(sol[1], sol[0])), float(np.clip(1.0 - abs(1.0 - scale), 0.0, 1.0))


def align(imu: ImuData, fixes: PositionFixes, config: FilterConfig) -> Alignment:
    """Initial nominal state and sigmas at the first IMU sample."""
    if len(fixes) == 0:
        raise AlignmentError("no GNSS fixes to align with")
    warnings: list[str] = []
    imu_model = config.imu
    rest = imu.t <= imu.t[0] + config.static_duration_s
    if np.count_nonzero(rest) < 10:
        raise AlignmentError(
            f"the leading rest window ({config.static_duration_s} s) holds fewer than 10 IMU "
            "samples; lower filter.static_duration_s or check the IMU times")
    accel_rest = imu.accel[rest]
    static_std = float(np.linalg.norm(accel_rest.std(axis=0)))
    if static_std > 0.5:
        warnings.append(f"the first {config.static_duration_s} s do not look static "
                        f"(accel std {static_std:.2f} m/s^2): roll/pitch alignment degraded")
    roll, pitch = _level(accel_rest.mean(axis=0))
    first = fixes.t <= max(fixes.t[0], imu.t[0] + config.static_duration_s)
    ref = (float(np.mean(fixes.lat[first])), float(np.mean(fixes.lon[first])),
           float(np.mean(fixes.alt[first])))
    gyro_mean = imu.gyro[rest].mean(axis=0)

    sigma_heading = config.initial_sigma_heading_deg * DEG
    if config.initial_heading_deg is not None:
        yaw, source, quality = config.initial_heading_deg * DEG, "given", 1.0
    else:
        yaw, quality = _motion_heading(imu, fixes, roll, pitch, gyro_mean,
                                       imu.t[0] + config.static_duration_s,
                                       config.heading_alignment_window_s, ref)
        source = "motion"
        if not np.isfinite(yaw):
            yaw, source, sigma_heading = 0.0, "none", np.pi / 2
            warnings.append("no horizontal motion in the alignment window: heading unknown")
        elif quality < 0.5:
            warnings.append(f"heading alignment fit is poor (quality {quality:.2f})")
    n_rest = np.count_nonzero(rest)
    dt = float(np.median(np.diff(imu.t)))
    sigma_bg_rest = np.hypot(imu_model.gyro_arw_si / np.sqrt(n_rest * dt),
                             imu_model.gyro_bias_gm_sigma_si)
    sigma_ba = np.hypot(imu_model.accel_bias_constant_si, imu_model.accel_bias_gm_sigma_si)
    sig_tilt = config.initial_sigma_tilt_deg * DEG
    sigma0 = np.r_[
        [config.initial_sigma_position_m] * 3,
        [config.initial_sigma_velocity_m_s] * 3,
        [sig_tilt, sig_tilt, sigma_heading],
        [sigma_ba] * 3,
        [sigma_bg_rest] * 3,
    ]
    x0, sigma0 = _initial_state(roll, pitch, yaw, gyro_mean, ref, config.lever_arm_m, sigma0)
    return Alignment(x0, sigma0, source, quality, static_std, warnings, roll, pitch, gyro_mean,
                     ref, tuple(config.lever_arm_m),
                     leave_time(fixes, imu.t[0] + config.static_duration_s))
