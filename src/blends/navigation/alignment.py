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
from blends.navigation import earth, rotation
from blends.navigation.mechanization import integrate
from blends.navigation.sensors import ImuData, PositionFixes
from blends.navigation.state import make_state


class AlignmentError(ValueError):
    """The data do not allow an alignment; the message says what is missing."""


@dataclasses.dataclass
class Alignment:
    x0: np.ndarray  # nominal state at t0
    sigma0: np.ndarray  # (15,) initial error sigmas
    heading_source: str  # "given", "motion", "bank", "in_motion" or "none"
    heading_quality: float  # motion fit agreement 0..1, or the bank's likelihood margin
    static_accel_std: float  # m/s^2 over the rest window (NaN in motion)
    warnings: list[str]
    roll: float
    pitch: float
    gyro_rest: np.ndarray | None  # mean gyro over the rest window (None in motion)
    pad: tuple[float, float, float] | None  # antenna position at rest (lat, lon, h)
    lever_arm_m: tuple[float, float, float]
    t_leave: float | None  # when the GNSS first shows the vehicle off the pad
    t0: float = 0.0  # time of x0: start of the rest window or of the in-motion window
    method: str = "rest"  # "rest" (gravity at rest) or "in_motion" (GNSS-aided)
    window: tuple[float, float] = (0.0, 0.0)  # data the alignment used (absolute times)
    t_aligned: float = 0.0  # end of the data that chose the heading (the bank's window)
    # False when nothing settled the heading: no horizontal motion to align it with, or a
    # bank with no clear winner (the motion that would show it hidden by an outage, say).
    heading_resolved: bool = True
    heading_unresolved_why: str = ""  # what left it unresolved, for the verdict

    def with_heading(self, yaw: float, sigma: float, source: str) -> Alignment:
        """The same alignment with another initial heading (rad) and its sigma."""
        if self.gyro_rest is not None:
            x0, sigma0 = _initial_state(self.roll, self.pitch, yaw, self.gyro_rest, self.pad,
                                        self.lever_arm_m, self.sigma0)
        else:
            # In motion the fit's position and velocity do not depend on the heading.
            x0, sigma0 = self.x0.copy(), self.sigma0.copy()
            x0[6:10] = rotation.dcm_to_quat(rotation.euler_to_dcm(self.roll, self.pitch, yaw))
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
               n_consecutive: int = 5, t_rest_start: float = -np.inf):
    """When the GNSS first shows the vehicle off the pad for good, or None.

    Off the pad means ``n_consecutive`` fixes in a row farther than ``distance_m`` or
    four times the fixes' own horizontal sigma from the mean position at rest (the fixes
    inside [t_rest_start, t_rest_end]), so a noisy receiver does not fake a departure.
    """
    p_fix = earth.geodetic_to_ned(fixes.lat, fixes.lon, fixes.alt,
                                  (fixes.lat[0], fixes.lon[0], fixes.alt[0]))[:, :2]
    at_rest = (fixes.t >= t_rest_start) & (fixes.t <= t_rest_end)
    p_pad = (p_fix[at_rest].mean(axis=0) if np.any(at_rest)
             else p_fix[np.argmin(np.abs(fixes.t - t_rest_end))])
    away = (fixes.t > t_rest_end) & _away_from(fixes, p_fix, p_pad, distance_m)
    first = _first_run(away, n_consecutive)
    return float(fixes.t[first]) if first is not None else None


def departure_distance(fixes: PositionFixes, distance_m: float = 3.0) -> float:
    """Horizontal distance that counts as off the pad: ``distance_m`` or four times the
    fixes' own horizontal sigma, whichever is larger (a noisy receiver fakes no departure)."""
    sigma_h = np.sqrt(np.median(fixes.var_ned[:, 0] + fixes.var_ned[:, 1]))
    return float(max(distance_m, 4.0 * sigma_h))


def _away_from(fixes: PositionFixes, p_fix: np.ndarray, p_pad: np.ndarray,
               distance_m: float) -> np.ndarray:
    """Fixes farther than :func:`departure_distance` from ``p_pad`` (horizontal NED, as
    ``p_fix``)."""
    return np.linalg.norm(p_fix - p_pad, axis=1) > departure_distance(fixes, distance_m)


def _first_run(flags: np.ndarray, n: int) -> int | None:
    """Index of the first of ``n`` consecutive True flags, or None."""
    run = np.convolve(flags.astype(int), np.ones(n, dtype=int), mode="valid")
    first = np.flatnonzero(run == n)
    return int(first[0]) if first.size else None


def horizontal_travel(fixes: PositionFixes, pad: tuple[float, float, float],
                      distance_m: float = 3.0, n_consecutive: int = 5) -> float:
    """Largest horizontal distance (m) of the fixes from ``pad`` (lat, lon, h), when they
    are away from it as :func:`leave_time` counts a departure (anywhere in the log,
    before the pad as after it); 0.0 when the fixes never leave it."""
    p_fix = earth.geodetic_to_ned(fixes.lat, fixes.lon, fixes.alt, pad)[:, :2]
    away = _away_from(fixes, p_fix, np.zeros(2), distance_m)
    if _first_run(away, n_consecutive) is None:
        return 0.0
    return float(np.max(np.linalg.norm(p_fix[away], axis=1)))


# Rest: per-axis standard deviations within this many times the sensor's own white noise
# (the configured densities, which describe the sensor, not the airframe's vibration).
REST_NOISE_FACTOR = 5.0
# ... and a mean rate within this many prior sigmas of the gyro bias, a specific force
# within this many prior sigmas of the accelerometer bias from local gravity.
REST_BIAS_SIGMAS = 5.0
# ... or below this rate: a consumer MEMS gyro's turn-on bias reaches ~1 deg/s even
# calibrated (the prior may be the part to widen), while a carried vehicle's rate varies
# and fails the noise test; only a perfectly steady slower turn would pass for rest.
REST_RATE_FLOOR = 1.0 * DEG


def find_rest(imu: ImuData, config: FilterConfig) -> tuple[int, int] | None:
    """First rest window [i0, i1] (sample indices) in the first ``rest_search_s``, or None.

    Sliding windows of ``static_duration_s``, a quarter window apart. A window is at rest
    when the accelerometer and gyro vary at their noise floor on every axis, the mean
    specific force is local gravity and the mean rate is explained by the gyro bias prior
    and the Earth rate. The first such window is the alignment's: a longer one reaches
    into the onset of the motion that follows (a take-off's first second passes these
    tests) and measurably biased the filter (mean NEES 20 against 15 on the
    filter_consistency flights).
    """
    n = int(np.searchsorted(imu.t, imu.t[0] + config.rest_search_s, side="right"))
    windows = _rest_windows(imu, config, 0, n)
    if windows is None:
        return None
    starts, n_w, at_rest = windows
    first = np.flatnonzero(at_rest)
    if first.size == 0:
        return None
    return int(starts[first[0]]), int(starts[first[0]] + n_w - 1)


def rest_end(imu: ImuData, config: FilterConfig, i0: int, t_max: float) -> float:
    """End time of the rest that starts with the window at sample ``i0``: the last sample of
    the run of consecutive rest windows (the tests of :func:`find_rest`) from there, looked
    for up to ``t_max``; the time of sample i0 when that window is not at rest."""
    n = int(np.searchsorted(imu.t, t_max, side="right"))
    windows = _rest_windows(imu, config, i0, n)
    if windows is None or not windows[2][0]:
        return float(imu.t[i0])
    starts, n_w, at_rest = windows
    moving = np.flatnonzero(~at_rest)
    last = (moving[0] - 1) if moving.size else at_rest.size - 1
    return float(imu.t[starts[last] + n_w - 1])


def _rest_windows(imu: ImuData, config: FilterConfig, i0: int, n: int):
    """(window start indices, window length, at-rest flag per window) for the windows of
    ``static_duration_s`` a quarter window apart within samples [i0, n), or None when not
    even one fits."""
    dt = float(np.median(np.diff(imu.t)))
    m = config.imu
    n_w = int(round(config.static_duration_s / dt))
    if n_w < 10 or n - i0 < n_w:
        return None
    step = max(n_w // 4, 1)
    starts = np.arange(i0, n - n_w + 1, step)
    stats = []
    for data in (imu.accel[i0:n], imu.gyro[i0:n]):
        c1 = np.vstack([np.zeros(3), np.cumsum(data, axis=0)])
        centred = data - data[:n_w].mean(axis=0)  # conditioning of the sum of squares
        c2 = np.vstack([np.zeros(3), np.cumsum(centred**2, axis=0)])
        c1c = np.vstack([np.zeros(3), np.cumsum(centred, axis=0)])
        local = starts - i0
        mean = (c1[local + n_w] - c1[local]) / n_w
        mean_c = (c1c[local + n_w] - c1c[local]) / n_w
        var = (c2[local + n_w] - c2[local]) / n_w - mean_c**2
        stats.append((mean, np.sqrt(np.maximum(var, 0.0))))
    (f_mean, f_std), (w_mean, w_std) = stats
    g = float(earth.normal_gravity(0.0, 0.0))  # latitude unknown here: the equator's, lowest
    sig_ba = np.hypot(m.accel_bias_constant_si, m.accel_bias_gm_sigma_si)
    sig_bg = np.hypot(m.gyro_bias_constant_si, m.gyro_bias_gm_sigma_si)
    at_rest = (
        np.all(f_std <= REST_NOISE_FACTOR * m.accel_vrw_si / np.sqrt(dt), axis=1)
        & np.all(w_std <= REST_NOISE_FACTOR * m.gyro_arw_si / np.sqrt(dt), axis=1)
        # Normal gravity spans 9.78-9.83 m/s^2 from the equator to the poles.
        & (np.abs(np.linalg.norm(f_mean, axis=1) - g) <= REST_BIAS_SIGMAS * sig_ba + 0.06)
        & (np.max(np.abs(w_mean), axis=1)
           <= max(REST_BIAS_SIGMAS * sig_bg, REST_RATE_FLOOR) + earth.OMEGA_IE)
    )
    return starts, n_w, at_rest


def _level(accel_mean: np.ndarray) -> tuple[float, float]:
    fx, fy, fz = accel_mean
    return float(np.arctan2(-fy, -fz)), float(np.arctan2(fx, np.hypot(fy, fz)))


def _motion_heading(imu: ImuData, fixes: PositionFixes, roll: float, pitch: float,
                    bg: np.ndarray, t_rest_start: float, t_rest_end: float, window_s: float,
                    ref) -> tuple[float, float]:
    """Heading at t_rest_start and a fit quality in [0, 1]; NaN heading without motion.

    The IMU is mechanized from the rest window's start with heading 0. From shortly
    before the vehicle first leaves the pad horizontally, over ``window_s``, it predicts a
    horizontal displacement u(tau); the GNSS gives positions p(tau). The model
    p = p0 + v0 tau + b tau^2 / 2 + Rz(yaw) u is linear in (cos yaw, sin yaw, p0, v0, b):
    v0 absorbs a slow drift at the window start, b the horizontal acceleration error of a
    residual tilt (accelerometer bias). Rz(yaw) is the heading offset of the whole
    gyro-propagated attitude, hence the heading at the start.
    """
    t_leave = leave_time(fixes, t_rest_end, t_rest_start=t_rest_start)
    if t_leave is None:
        return float("nan"), 0.0
    p_fix = earth.geodetic_to_ned(fixes.lat, fixes.lon, fixes.alt, ref)[:, :2]
    t_s = max(t_rest_end, t_leave - 3.0)
    x0 = make_state(ref[0], ref[1], ref[2], np.zeros(3),
                    rotation.dcm_to_quat(rotation.euler_to_dcm(roll, pitch, 0.0)), bg=bg)
    before = (imu.t >= t_rest_start) & (imu.t <= t_s)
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


def align(imu: ImuData, fixes: PositionFixes, config: FilterConfig,
          rest: tuple[int, int] | None | str = "detect") -> Alignment:
    """Initial nominal state and sigmas: at the rest interval ``rest`` (sample indices, as
    :func:`find_rest` gives it; "detect" looks for it) when there is one, else in motion
    from the first fixes."""
    if len(fixes) == 0:
        raise AlignmentError("no GNSS fixes to align with")
    if isinstance(rest, str):
        rest = find_rest(imu, config)
    if rest is None:
        return align_in_motion(imu, fixes, config)
    at_rest = _align_at_rest(imu, fixes, config, rest)
    if at_rest.heading_source != "none":
        return at_rest
    # No motion after the rest window shows the heading; the motion before it may (a log
    # or an IMU segment that starts in the air and then hovers, a carried start).
    try:
        moving = align_in_motion(imu, fixes, config)
    except AlignmentError:
        return at_rest
    if moving.sigma0[8] > FALLBACK_MAX_HEADING_SIGMA:
        return at_rest
    # A gap in the fixes inside the fit's window may hide the motion (a manoeuvre inside
    # an outage, fixes withheld as a jump): the fit then takes the heading from where the
    # vehicle reappears, with a drift it does not model, and its sigma means nothing. The
    # motion after the gap may still show the heading: the fit is tried again from there.
    moving = _after_fix_gaps(imu, fixes, config, moving, at_rest.t0)
    if moving is None:
        return at_rest
    moving.warnings.append(
        f"no horizontal motion after the rest at {at_rest.t0 - imu.t[0]:.1f} s to find the "
        f"heading: aligned in motion from {moving.t0 - imu.t[0]:.1f} s instead")
    return moving


def _after_fix_gaps(imu: ImuData, fixes: PositionFixes, config: FilterConfig,
                    moving: Alignment, t_rest: float) -> Alignment | None:
    """``moving`` when its window holds no gap of more than FALLBACK_MAX_FIX_GAP_S between
    fixes; else the in-motion alignment from the first fix after the window's last such
    gap, when it starts before the rest at ``t_rest``, has no such gap itself and resolves
    the heading to FALLBACK_MAX_HEADING_SIGMA; else None."""
    for refit in (True, False):
        inside = fixes.t[(fixes.t >= moving.window[0]) & (fixes.t <= moving.window[1])]
        if inside.size < 2:
            return None
        gaps = np.flatnonzero(np.diff(inside) > FALLBACK_MAX_FIX_GAP_S)
        if not gaps.size:
            return moving
        if not refit:  # the fit after the gap holds a gap itself
            return None
        t_after = float(inside[gaps[-1] + 1])
        if t_after >= t_rest or moving.t0 >= t_after:
            return None
        try:
            moving = align_in_motion(imu, fixes, config, t_start=t_after)
        except AlignmentError:
            return None
        if moving.sigma0[8] > FALLBACK_MAX_HEADING_SIGMA:
            return None
    return None


def _align_at_rest(imu: ImuData, fixes: PositionFixes, config: FilterConfig,
                   rest_idx: tuple[int, int]) -> Alignment:
    warnings: list[str] = []
    imu_model = config.imu
    i0, i1 = rest_idx
    t_rest_start, t_rest_end = float(imu.t[i0]), float(imu.t[i1])
    rest = slice(i0, i1 + 1)
    accel_rest = imu.accel[rest]
    static_std = float(np.linalg.norm(accel_rest.std(axis=0)))
    roll, pitch = _level(accel_rest.mean(axis=0))
    at_pad = (fixes.t >= t_rest_start) & (fixes.t <= t_rest_end)
    if not np.any(at_pad):  # no fix inside the window: the nearest one
        at_pad = np.arange(len(fixes)) == np.argmin(np.abs(fixes.t - 0.5 * (t_rest_start
                                                                            + t_rest_end)))
    ref = (float(np.mean(fixes.lat[at_pad])), float(np.mean(fixes.lon[at_pad])),
           float(np.mean(fixes.alt[at_pad])))
    gyro_mean = imu.gyro[rest].mean(axis=0)

    sigma_heading = config.initial_sigma_heading_deg * DEG
    if config.initial_heading_deg is not None:
        yaw, source, quality = config.initial_heading_deg * DEG, "given", 1.0
    else:
        yaw, quality = _motion_heading(imu, fixes, roll, pitch, gyro_mean, t_rest_start,
                                       t_rest_end, config.heading_alignment_window_s, ref)
        source = "motion"
        if not np.isfinite(yaw):
            yaw, source, sigma_heading = 0.0, "none", np.pi / 2
            warnings.append("no horizontal motion in the alignment window: heading unknown")
        elif quality < 0.5:
            warnings.append(f"heading alignment fit is poor (quality {quality:.2f})")
    n_rest = i1 - i0 + 1
    dt = float(np.median(np.diff(imu.t)))
    sigma_bg_rest = np.hypot(imu_model.gyro_arw_si / np.sqrt(n_rest * dt),
                             imu_model.gyro_bias_gm_sigma_si)
    sigma_ba = np.hypot(imu_model.accel_bias_constant_si, imu_model.accel_bias_gm_sigma_si)
    sig_tilt = config.initial_sigma_tilt_deg * DEG
    # The pad is known only as well as the fixes it is averaged from: their accuracy (a
    # receiver's first fixes after a cold start claim tens of metres) and their spread
    # while the vehicle stood still. Their errors are correlated, so they do not average
    # out.
    pad = earth.geodetic_to_ned(fixes.lat[at_pad], fixes.lon[at_pad], fixes.alt[at_pad], ref)
    sigma_pad = np.maximum(np.sqrt(np.median(fixes.var_ned[at_pad], axis=0)), pad.std(axis=0))
    sigma0 = np.r_[
        np.maximum(config.initial_sigma_position_m, sigma_pad),
        [config.initial_sigma_velocity_m_s] * 3,
        [sig_tilt, sig_tilt, sigma_heading],
        [sigma_ba] * 3,
        [sigma_bg_rest] * 3,
    ]
    x0, sigma0 = _initial_state(roll, pitch, yaw, gyro_mean, ref, config.lever_arm_m, sigma0)
    return Alignment(x0, sigma0, source, quality, static_std, warnings, roll, pitch, gyro_mean,
                     ref, tuple(config.lever_arm_m),
                     leave_time(fixes, t_rest_end, t_rest_start=t_rest_start),
                     t0=t_rest_start, method="rest", window=(t_rest_start, t_rest_end),
                     t_aligned=t_rest_end, heading_resolved=source != "none",
                     heading_unresolved_why="" if source != "none" else
                     "no horizontal motion in the fixes to align it with")


# In-motion alignment: fewest fixes in the window, and the window is doubled (twice at
# most) while the heading's sigma is above this.
MOTION_MIN_FIXES = 10
MOTION_MAX_HEADING_SIGMA = 10.0 * DEG
# A heading from the motion before a rest window replaces an unknown one up to this
# sigma: a 2-sigma error of 40 deg keeps the small-angle error model within 10 %
# (1 - sin(x)/x), and the bank and the check that follow refine and verify it.
FALLBACK_MAX_HEADING_SIGMA = 20.0 * DEG
FALLBACK_MAX_FIX_GAP_S = 2.0  # ... from a window with no longer gap between its fixes
_GN_ITERATIONS = 6
_BIAS_STEP = 1e-4  # rad/s, finite-difference step of the gyro-bias Jacobian


def _body_track(t, gyro, accel, bg, ref):
    """R_{b0 b}(t) and the double integral u(t) of R_{b0 b} f_b from t[0] (attitude relative
    to the body at t[0], gyro less ``bg``; Earth and transport rates are compensated as in
    the strapdown, which over a window of seconds is far below the fit's resolution)."""
    x = make_state(ref[0], ref[1], ref[2], np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))
    xs = integrate(x, t, gyro - bg, accel)
    R = rotation.quat_to_dcm(xs[:, 6:10])
    f = np.einsum("kij,kj->ki", R, accel)
    dt = np.diff(t)[:, None]
    vel = np.vstack([np.zeros(3), np.cumsum(0.5 * (f[1:] + f[:-1]) * dt, axis=0)])
    pos = np.vstack([np.zeros(3), np.cumsum(0.5 * (vel[1:] + vel[:-1]) * dt, axis=0)])
    return R, pos


def _track_at(t_imu, R, u, lever, t_fix):
    """u + R l at the fix times (the antenna's displacement in the body-at-t0 frame)."""
    w = np.column_stack([np.interp(t_fix, t_imu, u[:, j]) for j in range(3)])
    rl = np.einsum("kij,j->ki", R, lever)
    return w + np.column_stack([np.interp(t_fix, t_imu, rl[:, j]) for j in range(3)])


def _solve_in_motion(imu, fixes, config, t_start, t_end, ref):
    """Gauss-Newton fit of (attitude, p0, v0, vertical accel error, gyro bias) at t_start.

    Model of the fix k at tau = t_k - t_start (NED about ``ref``):
    ``p_k = p0 + v0 tau + (g + b_d e_d) tau^2 / 2 + C (u_k + R_k l)``, where u_k is the
    doubly integrated specific force carried by the gyro-propagated attitude R_k (relative
    to the body at t_start), l the lever arm and C = R_nb(t_start): the optimization-based
    alignment. The gyro bias enters u and R; it is estimated with its prior as a
    pseudo-measurement. Gravity dominates the specific force, so the tilt starts from its
    mean and the heading from the best of a 30-degree grid (each refined without the
    bias first): one start never flips the solution, whatever the true heading.
    Returns (C, theta, covariance of theta, normalized residual RMS, number of fixes).
    """
    m = config.imu
    sel_imu = (imu.t >= t_start) & (imu.t <= t_end)
    t = imu.t[sel_imu]
    gyro, accel = imu.gyro[sel_imu], imu.accel[sel_imu]
    sel = (fixes.t > t_start) & (fixes.t <= t[-1])
    n_fix = int(np.count_nonzero(sel))
    if n_fix < MOTION_MIN_FIXES or t.size < 10:
        return None
    tau = fixes.t[sel] - t_start
    p = earth.geodetic_to_ned(fixes.lat[sel], fixes.lon[sel], fixes.alt[sel], ref)
    sigma = np.sqrt(fixes.var_ned[sel])  # (k, 3)
    g = float(earth.normal_gravity(ref[0], ref[2]))
    lever = np.asarray(config.lever_arm_m, dtype=float)
    sig_bg = np.hypot(m.gyro_bias_constant_si, m.gyro_bias_gm_sigma_si)

    def track(bg):
        R, u = _body_track(t, gyro, accel, bg, ref)
        return _track_at(t, R, u, lever, fixes.t[sel])

    def residual(C, theta, w):
        model = (theta[:3] + np.outer(tau, theta[3:6]) + np.outer(0.5 * tau**2,
                                                                   [0.0, 0.0, g + theta[6]])
                 + w @ C.T)
        return np.r_[((p - model) / sigma).reshape(-1), theta[7:10] / sig_bg]

    k = tau.size

    def jacobian(C, w, n_cols):
        J = np.zeros((3 * k + 3, n_cols))
        # d model / d psi for C -> Exp(psi) C is -[C w]x; residual = -(d model) / sigma.
        J[:3 * k, 0:3] = (rotation.skew(w @ C.T) / sigma[:, :, None]).reshape(-1, 3)
        for axis in range(3):
            rows_ax = slice(axis, 3 * k, 3)
            J[rows_ax, 3 + axis] = -1.0 / sigma[:, axis]
            J[rows_ax, 6 + axis] = -tau / sigma[:, axis]
        J[2:3 * k:3, 9] = -0.5 * tau**2 / sigma[:, 2]
        return J

    def gauss_newton_step(C, theta, J, r):
        delta = np.linalg.lstsq(J, -r, rcond=None)[0]
        theta = theta.copy()
        theta[:J.shape[1] - 3] += delta[3:]
        return rotation.so3_exp(delta[:3]) @ C, theta, delta

    # Multi-start without the gyro bias: tilt from the window's mean specific force in the
    # body-at-start frame (gravity dominates it), every heading of a coarse grid; the
    # problem is nearly linear once the heading is within a few tens of degrees.
    R0, u0 = _body_track(t, gyro, accel, np.zeros(3), ref)
    w = _track_at(t, R0, u0, lever, fixes.t[sel])
    f_mean = np.mean(np.einsum("kij,kj->ki", R0, accel), axis=0)
    roll0, pitch0 = _level(f_mean)
    best = None
    for yaw0 in np.arange(12) * (np.pi / 6):
        C = rotation.euler_to_dcm(roll0, pitch0, yaw0)
        theta = np.zeros(10)
        for _ in range(4):
            C, theta, _ = gauss_newton_step(C, theta, jacobian(C, w, 10), residual(C, theta, w))
        cost = float(np.sum(residual(C, theta, w) ** 2))
        if best is None or cost < best[0]:
            best = (cost, C, theta)
    _, C, theta = best

    for _ in range(_GN_ITERATIONS):
        w = track(theta[7:10])
        r = residual(C, theta, w)
        J = np.zeros((r.size, 13))
        J[:, :10] = jacobian(C, w, 10)
        J[3 * k:, 10:] = np.eye(3) / sig_bg
        for j in range(3):
            step = np.zeros(3)
            step[j] = _BIAS_STEP
            J[:3 * k, 10 + j] = (residual(C, theta, track(theta[7:10] + step))[:3 * k]
                                 - r[:3 * k]) / _BIAS_STEP
        C, theta, delta = gauss_newton_step(C, theta, J, r)
        if np.max(np.abs(delta[:3])) < 1e-6:
            break
    w = track(theta[7:10])
    r = residual(C, theta, w)
    dof = max(r.size - 13, 1)
    chi2_ratio = float(np.sum(r**2) / dof)
    cov = np.linalg.pinv(J.T @ J) * max(1.0, chi2_ratio)
    return C, theta, cov, float(np.sqrt(chi2_ratio)), n_fix


def align_in_motion(imu: ImuData, fixes: PositionFixes, config: FilterConfig,
                    t_start: float | None = None) -> Alignment:
    """GNSS-aided alignment in motion from the start of the log (no rest needed).

    Roll, pitch and heading at any heading (a multirotor's heading need not be its
    course), the velocity, position and gyro bias at the window's start, from the fit of
    :func:`_solve_in_motion`. The window doubles, twice at most, while the heading is not
    resolved to ``MOTION_MAX_HEADING_SIGMA``.
    """
    if t_start is None:
        t_start = float(max(imu.t[0], fixes.t[0] - 1.0))
    ref = (float(fixes.lat[0]), float(fixes.lon[0]), float(fixes.alt[0]))
    window_s = config.motion_alignment_window_s
    fit = None
    for _ in range(3):
        t_end = min(t_start + window_s, float(imu.t[-1]))
        fit = _solve_in_motion(imu, fixes, config, t_start, t_end, ref) or fit
        if fit is not None and np.sqrt(fit[2][2, 2]) <= MOTION_MAX_HEADING_SIGMA:
            break
        if t_end >= float(imu.t[-1]):
            break
        window_s *= 2.0
    if fit is None:
        raise AlignmentError(
            f"no rest in the first {config.rest_search_s:g} s of the IMU log and fewer than "
            f"{MOTION_MIN_FIXES} GNSS fixes in the {window_s:g} s from t = {t_start:.2f} s "
            "to align in motion; check that the IMU and GNSS logs cover the same time")
    C, theta, cov, rms, _ = fit
    warnings = []
    sig = np.sqrt(np.diag(cov))
    if sig[2] > MOTION_MAX_HEADING_SIGMA:
        warnings.append(f"in-motion alignment: heading resolved only to {sig[2] / DEG:.0f} "
                        "deg (little horizontal acceleration in the window)")
    roll, pitch, yaw = (float(a) for a in rotation.dcm_to_euler(C))
    if config.initial_heading_deg is not None:
        yaw = config.initial_heading_deg * DEG
        C = rotation.euler_to_dcm(roll, pitch, yaw)
        sig[2] = config.initial_sigma_heading_deg * DEG
    lat, lon, h = earth.ned_to_geodetic(theta[:3], ref)
    bg = theta[7:10]
    m = config.imu
    # The fit's formal sigmas, floored: the model leaves out the horizontal accelerometer
    # bias (it aliases into tilt) and the attitude's small Earth-rate terms.
    sig_tilt_floor = np.hypot(m.accel_bias_constant_si, m.accel_bias_gm_sigma_si) / 9.8
    # The fit's formal position sigma treats the fixes' errors as independent; they are
    # not (a receiver's error wanders for minutes), so the start is never known better
    # than the fix there claims.
    first = int(np.argmin(np.abs(fixes.t - t_start)))
    sigma0 = np.r_[
        np.maximum(sig[3:6], np.maximum(np.sqrt(fixes.var_ned[first]),
                                        config.gnss_sigma_floor_m)),
        # The fit's velocity is the least certain part (accelerometer bias, neglected
        # rates): never tighter than the configured initial sigma.
        np.maximum(sig[6:9], config.initial_sigma_velocity_m_s),
        np.maximum(sig[0:2], 2.0 * sig_tilt_floor), max(sig[2], 0.5 * DEG),
        [np.hypot(m.accel_bias_constant_si, m.accel_bias_gm_sigma_si)] * 3,
        np.maximum(sig[10:13], m.gyro_bias_gm_sigma_si),
    ]
    # The fitted vertical acceleration error is the down component of R_nb ba; its
    # smallest-norm accelerometer bias is along the body axis that points down.
    x0 = make_state(float(lat), float(lon), float(h), theta[3:6], rotation.dcm_to_quat(C),
                    ba=-theta[6] * C[2, :], bg=bg)
    source = "given" if config.initial_heading_deg is not None else "in_motion"
    # heading_quality: 1 / normalized residual RMS of the fit (1 when the fixes fit to
    # their own noise, lower when the model leaves more unexplained).
    return Alignment(x0, sigma0, source, float(np.clip(1.0 / rms, 0.0, 1.0)), float("nan"),
                     warnings, roll, pitch, None, None, tuple(config.lever_arm_m), t_start,
                     t0=t_start, method="in_motion", window=(t_start, t_end), t_aligned=t_end,
                     heading_resolved=bool(sig[2] <= FALLBACK_MAX_HEADING_SIGMA),
                     heading_unresolved_why="" if sig[2] <= FALLBACK_MAX_HEADING_SIGMA else
                     f"the in-motion alignment resolved it only to {sig[2] / DEG:.0f} deg")
