"""Smooth quadrotor trajectories built from flight primitives.

A flight is a sequence of segments (rest on the ground, vertical climbs and descents,
hovers with yaw turns, and horizontal paths: circles, figure-eights, lawnmower survey
lines, random smooth waypoints, straight transits). The segments give a control polygon
of position and yaw sampled every ``control_interval_s``; the trajectory is the degree-5
uniform B-spline of that polygon, so position and yaw are C4. A B-spline reproduces a
constant polygon exactly, so rests are exactly at rest.

Positions are curvilinear offsets (north, east, down) [m] about the take-off point:
``lat = lat_o + x_n / R_M(lat_o)``, ``lon = lon_o + x_e / (R_N(lat_o) cos lat_o)``,
``h = h_o - x_d``; velocity and acceleration in the local-level NED frame at the vehicle
follow analytically, so :func:`blends.navigation.mechanization.imu_from_trajectory` gives
exact readings.

Attitude is a quadrotor's: the body z axis (down) is opposite the specific force
``f_n = a_n + (2 w_ie + w_en) x v_n - g_n`` (tilt follows acceleration, thrust along -z),
the heading is commanded independently (facing the course, fixed, slowly rotating, or
facing a circle's centre). On the ground the vehicle rests with a small random tilt that
blends into the thrust attitude after lift-off. The body rate relative to the navigation
frame is the central difference of the attitude over +-1e-4 s (error ~1e-9 rad/s).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy.interpolate import BSpline

from blends.config import DEG, SimTrajectoryConfig
from blends.data.sensors import smootherstep
from blends.navigation import earth
from blends.navigation.mechanization import imu_from_trajectory
from blends.navigation.rotation import so3_exp, so3_log

PATTERNS = ("circle", "figure8", "lawnmower", "waypoints", "hover")
YAW_MODES = ("course", "fixed", "rotate", "centre")
_DEGREE = 5
_EPS_T = 1e-4  # central-difference step of the body rate [s]
_PATH_STEP_M = 0.1  # resolution of the dense primitive paths
_SMOOTHERSTEP_PEAK = 2.1875  # max of d/dx smootherstep = 140 / 64


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def _ramp_integral(x):
    """Integral of smootherstep from 0 to x (x in [0, 1]); equals 0.5 at x = 1."""
    x = np.clip(x, 0.0, 1.0)
    return x**5 * (7.0 - 14.0 * x + 10.0 * x**2 - 2.5 * x**3)


@dataclasses.dataclass(frozen=True)
class SpeedProfile:
    """Travel of length ``length`` at cruise ``speed`` with smootherstep ramps ``ramp_s``.

    The speed rises from 0 and falls back to 0 with three vanishing derivatives at both
    ends; the duration is ``length / speed + ramp_s`` (a shorter length lowers the speed).
    """

    length: float
    speed: float
    ramp_s: float

    @staticmethod
    def make(length: float, speed: float, accel: float) -> SpeedProfile:
        length = abs(float(length))
        ramp = _SMOOTHERSTEP_PEAK * speed / accel
        if length < speed * ramp:
            # No cruise phase: the peak speed that covers the length at the same accel.
            speed = math.sqrt(length * accel / _SMOOTHERSTEP_PEAK)
            ramp = _SMOOTHERSTEP_PEAK * speed / accel
        return SpeedProfile(length, speed, ramp)

    @property
    def duration(self) -> float:
        if self.length == 0.0:
            return 0.0
        return self.length / self.speed + self.ramp_s

    def distance(self, tau: np.ndarray) -> np.ndarray:
        tau = np.clip(np.asarray(tau, dtype=float), 0.0, self.duration)
        if self.length == 0.0:
            return np.zeros_like(tau)
        v, r, total = self.speed, self.ramp_s, self.duration
        up = v * r * _ramp_integral(tau / r)
        cruise = 0.5 * v * r + v * (tau - r)
        down = self.length - v * r * _ramp_integral((total - tau) / r)
        return np.where(tau < r, up, np.where(tau <= total - r, cruise, down))


@dataclasses.dataclass(frozen=True)
class DensePath:
    """A horizontal path as dense points (north, east) [m] from its start, by arc length."""

    s: np.ndarray  # (n,) cumulative arc length, s[0] = 0
    ne: np.ndarray  # (n, 2)
    heading: np.ndarray  # (n,) unwrapped tangent heading [rad], 0 north, pi/2 east
    centre: np.ndarray | None = None  # (2,) for circles: the centre, from the start

    @staticmethod
    def from_points(ne: np.ndarray, centre=None) -> DensePath:
        ne = np.asarray(ne, dtype=float)
        ne = ne - ne[0]
        d = np.diff(ne, axis=0)
        seg = np.hypot(d[:, 0], d[:, 1])
        keep = np.r_[True, seg > 1e-9]
        ne = ne[keep]
        d = np.diff(ne, axis=0)
        seg = np.hypot(d[:, 0], d[:, 1])
        s = np.r_[0.0, np.cumsum(seg)]
        hd = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
        heading = np.r_[hd[0], 0.5 * (hd[:-1] + hd[1:]), hd[-1]]
        return DensePath(s, ne, heading, None if centre is None else np.asarray(centre, float))

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def truncate(self, length: float) -> DensePath:
        if length >= self.length:
            return self
        n = int(np.searchsorted(self.s, length)) + 1
        end = self.at(np.array([length]))[0]
        ne = np.vstack([self.ne[: n - 1], end])
        return DensePath.from_points(ne, self.centre)

    def at(self, s: np.ndarray) -> np.ndarray:
        s = np.asarray(s, dtype=float)
        return np.column_stack([np.interp(s, self.s, self.ne[:, 0]),
                                np.interp(s, self.s, self.ne[:, 1])])

    def heading_at(self, s: np.ndarray) -> np.ndarray:
        return np.interp(s, self.s, self.heading)

    def max_curvature(self) -> float:
        if self.s.size < 3:
            return 0.0
        # Curvature over ~2 m windows: smooth enough to ignore the polyline's own corners.
        w = max(1, int(round(2.0 / max(np.median(np.diff(self.s)), 1e-6))))
        if self.s.size <= 2 * w:
            return 0.0
        dh = self.heading[2 * w:] - self.heading[:-2 * w]
        ds = self.s[2 * w:] - self.s[:-2 * w]
        return float(np.max(np.abs(dh) / ds))


# ----------------------------------------------------------------------------- primitives


def _rot(ne: np.ndarray, angle: float) -> np.ndarray:
    """Rotate (north, east) vectors by ``angle`` from north towards east."""
    c, s = math.cos(angle), math.sin(angle)
    return np.column_stack([c * ne[:, 0] - s * ne[:, 1], s * ne[:, 0] + c * ne[:, 1]])


def circle_path(length: float, radius: float, turn: int, heading0: float) -> DensePath:
    """Circle of ``radius`` entered with heading ``heading0``; turn +1 right, -1 left."""
    centre = radius * np.array([math.cos(heading0 + turn * np.pi / 2),
                                math.sin(heading0 + turn * np.pi / 2)])
    sweep = length / radius
    a = np.linspace(0.0, sweep, max(8, int(length / _PATH_STEP_M) + 2))
    start = -centre
    pts = centre + np.column_stack([start[0] * np.cos(turn * a) - start[1] * np.sin(turn * a),
                                    start[0] * np.sin(turn * a) + start[1] * np.cos(turn * a)])
    return DensePath.from_points(pts, centre)


def figure8_path(length: float, size: float, mirror: int, heading0: float) -> DensePath:
    """Lemniscate of Gerono x = a sin u, y = a/2 sin 2u (lobe radius a), started at the
    crossing with tangent ``heading0``; ``mirror`` = +-1 chooses the first lobe."""
    lap = 6.097 * size  # arc length of one lap of the Gerono lemniscate (numerical)
    n_laps = length / lap + 0.1
    u = np.linspace(0.0, 2.0 * np.pi * n_laps, max(16, int(n_laps * lap / _PATH_STEP_M) + 2))
    local = np.column_stack([size * np.sin(u), mirror * 0.5 * size * np.sin(2.0 * u)])
    pts = _rot(local, heading0 - mirror * np.pi / 4.0)
    return DensePath.from_points(pts).truncate(length)


def lawnmower_path(length: float, leg: float, spacing: float, side: int,
                   heading0: float) -> DensePath:
    """Survey lines of length ``leg`` joined by half circles (radius spacing / 2), the
    lines stepping to the ``side`` (+1 right, -1 left)."""
    r = 0.5 * spacing
    pts = [np.zeros((1, 2))]
    pos = np.zeros(2)
    head = 0.0
    turn = side
    covered = 0.0
    while covered < length + leg:
        s = np.linspace(0.0, leg, max(2, int(leg / _PATH_STEP_M) + 1))[1:]
        pts.append(pos + np.column_stack([np.cos(head) * s, np.sin(head) * s]))
        pos = pts[-1][-1]
        centre = pos + r * np.array([math.cos(head + turn * np.pi / 2),
                                     math.sin(head + turn * np.pi / 2)])
        a = np.linspace(0.0, np.pi, max(8, int(np.pi * r / _PATH_STEP_M) + 1))[1:]
        v = pos - centre
        pts.append(centre + np.column_stack([v[0] * np.cos(turn * a) - v[1] * np.sin(turn * a),
                                             v[0] * np.sin(turn * a) + v[1] * np.cos(turn * a)]))
        pos = pts[-1][-1]
        head += turn * np.pi
        turn = -turn
        covered += leg + np.pi * r
    pts = _rot(np.vstack(pts), heading0)
    return DensePath.from_points(pts).truncate(length)


def waypoint_path(length: float, start_ne: np.ndarray, centre_ne: np.ndarray, radius: float,
                  rng: np.random.Generator, turn_radius: float, min_leg: float = 20.0,
                  max_turn: float = 2.0 * np.pi / 3.0) -> DensePath:
    """Random waypoints in the disc (centre, radius), flown as straight legs joined by
    circular fillets of ``turn_radius`` (smaller where the legs are too short for it).

    Legs are at least ``min_leg`` long and turns at most ``max_turn``, so the path is
    smooth (continuous heading) without cusps.
    """
    wps = [np.asarray(start_ne, dtype=float)]
    total = 0.0
    while total < length + 2 * min_leg:
        for _ in range(500):
            rho = radius * math.sqrt(rng.uniform())
            phi = rng.uniform(0.0, 2.0 * np.pi)
            cand = np.asarray(centre_ne, dtype=float) + rho * np.array([math.cos(phi),
                                                                        math.sin(phi)])
            leg = cand - wps[-1]
            if np.linalg.norm(leg) < min_leg:
                continue
            if len(wps) >= 2:
                prev = wps[-1] - wps[-2]
                cosang = np.dot(prev, leg) / (np.linalg.norm(prev) * np.linalg.norm(leg))
                if math.acos(max(-1.0, min(1.0, cosang))) > max_turn:
                    continue
            break
        total += float(np.linalg.norm(cand - wps[-1]))
        wps.append(cand)
    wps = np.array(wps)
    legs = np.diff(wps, axis=0)
    lens = np.linalg.norm(legs, axis=1)
    units = legs / lens[:, None]
    pts = [wps[:1]]
    cursor = wps[0]
    for k in range(1, len(wps) - 1):
        u_in, u_out = units[k - 1], units[k]
        theta = math.acos(max(-1.0, min(1.0, float(np.dot(u_in, u_out)))))
        if theta < 1e-6:
            continue
        r = min(turn_radius, 0.45 * min(lens[k - 1], lens[k]) / math.tan(theta / 2))
        d = r * math.tan(theta / 2)
        t1 = wps[k] - d * u_in
        turn = 1.0 if u_in[0] * u_out[1] - u_in[1] * u_out[0] > 0 else -1.0
        centre = t1 + r * turn * np.array([-u_in[1], u_in[0]])
        n_line = max(2, int(np.linalg.norm(t1 - cursor) / _PATH_STEP_M) + 1)
        pts.append(cursor + np.linspace(0.0, 1.0, n_line)[1:, None] * (t1 - cursor))
        a = np.linspace(0.0, theta, max(4, int(theta * r / _PATH_STEP_M) + 2))[1:]
        v = t1 - centre
        pts.append(centre + np.column_stack([v[0] * np.cos(turn * a) - v[1] * np.sin(turn * a),
                                             v[0] * np.sin(turn * a) + v[1] * np.cos(turn * a)]))
        cursor = pts[-1][-1]
    n_line = max(2, int(np.linalg.norm(wps[-1] - cursor) / _PATH_STEP_M) + 1)
    pts.append(cursor + np.linspace(0.0, 1.0, n_line)[1:, None] * (wps[-1] - cursor))
    return DensePath.from_points(np.vstack(pts)).truncate(length)


# ----------------------------------------------------------------------------- segments


@dataclasses.dataclass
class _Segment:
    """A piece of the control polygon: offsets (n, 3) NED and yaw over local time."""

    kind: str
    t0: float
    duration: float
    p0: np.ndarray
    yaw0: float
    offset: object  # callable tau -> (n, 3)
    yaw: object  # callable tau -> (n,)


class _Builder:
    def __init__(self, cfg: SimTrajectoryConfig, yaw0: float):
        self.cfg = cfg
        self.segments: list[_Segment] = []
        self.t = 0.0
        self.p = np.zeros(3)
        self.yaw = float(yaw0)

    def _add(self, kind, duration, offset, yaw):
        seg = _Segment(kind, self.t, float(duration), self.p.copy(), self.yaw, offset, yaw)
        self.segments.append(seg)
        end = np.array([seg.duration])
        self.p = self.p + offset(end)[0]
        self.yaw = float(yaw(end)[0])
        self.t += seg.duration

    def hold(self, duration: float, yaw_to: float | None = None, kind: str = "hover"):
        if duration <= 0.0:
            return
        y0 = self.yaw
        dy = 0.0 if yaw_to is None else float(_wrap(yaw_to - y0))
        self._add(kind, duration, lambda tau: np.zeros((np.size(tau), 3)),
                  lambda tau: y0 + dy * smootherstep(np.asarray(tau) / duration))

    def yaw_turn_time(self, yaw_to: float) -> float:
        dy = abs(float(_wrap(yaw_to - self.yaw)))
        rate = self.cfg.yaw_align_rate_deg_s * DEG
        return max(1.0, _SMOOTHERSTEP_PEAK * dy / rate)

    def rotate(self, duration: float, rate: float):
        """Hover turning at constant yaw rate with smooth ramps."""
        ramp = min(2.0, 0.4 * duration)
        prof = SpeedProfile(abs(rate) * (duration - ramp), abs(rate), ramp)
        y0, sgn = self.yaw, math.copysign(1.0, rate)
        self._add("hover", duration, lambda tau: np.zeros((np.size(tau), 3)),
                  lambda tau: y0 + sgn * prof.distance(tau))

    def vertical(self, dz_down: float, kind: str):
        if dz_down == 0.0:
            return
        prof = SpeedProfile.make(dz_down, self.cfg.climb_speed_m_s, self.cfg.ramp_accel_m_s2)
        sgn = math.copysign(1.0, dz_down)
        y0 = self.yaw

        def off(tau):
            out = np.zeros((np.size(tau), 3))
            out[:, 2] = sgn * prof.distance(tau)
            return out

        self._add(kind, prof.duration, off, lambda tau: np.full(np.size(tau), y0))

    def vertical_time(self, dz: float) -> float:
        return SpeedProfile.make(dz, self.cfg.climb_speed_m_s, self.cfg.ramp_accel_m_s2).duration

    def path(self, path: DensePath, prof: SpeedProfile, yaw_mode: str, yaw_param: float,
             kind: str):
        """Follow ``path`` with ``prof``; the yaw at its start must already be set."""
        y0 = self.yaw
        if yaw_mode == "course" or yaw_mode == "centre":
            extra = yaw_param if yaw_mode == "course" else 0.0
            if yaw_mode == "centre":
                turn = math.copysign(1.0, path.heading[-1] - path.heading[0])
                extra = turn * np.pi / 2
            shift = y0 - (path.heading[0] + extra)

            def yaw(tau):
                return path.heading_at(prof.distance(tau)) + extra + shift
        elif yaw_mode == "rotate":
            def yaw(tau):
                return y0 + yaw_param * np.asarray(tau, dtype=float)
        else:
            def yaw(tau):
                return np.full(np.size(tau), y0)

        def off(tau):
            ne = path.at(prof.distance(tau))
            return np.column_stack([ne, np.zeros(ne.shape[0])])

        self._add(kind, prof.duration, off, yaw)


def path_start_yaw(path: DensePath, yaw_mode: str, yaw_param: float, current: float) -> float:
    if yaw_mode == "course":
        return float(path.heading[0] + yaw_param)
    if yaw_mode == "centre":
        turn = math.copysign(1.0, path.heading[-1] - path.heading[0])
        return float(path.heading[0] + turn * np.pi / 2)
    return current


# ----------------------------------------------------------------------------- trajectory


@dataclasses.dataclass(frozen=True)
class TrajectoryState:
    """Everything about the vehicle at times t (arrays with leading dimension N)."""

    t: np.ndarray
    lat: np.ndarray
    lon: np.ndarray
    h: np.ndarray
    v_n: np.ndarray  # local-level NED velocity
    a_n: np.ndarray  # its time derivative (components in the moving local-level frame)
    f_n: np.ndarray  # specific force in NED
    dcm_nb: np.ndarray  # R_nb, local-level
    w_nb_b: np.ndarray  # body rate relative to the navigation frame, body axes

    def imu(self) -> tuple[np.ndarray, np.ndarray]:
        """Error-free (gyro, accel) readings in FRD."""
        return imu_from_trajectory(self.lat, self.lon, self.h, self.v_n, self.a_n,
                                   self.dcm_nb, self.w_nb_b)

    def point(self, lever_b) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Geodetic position of the point at ``lever_b`` (body FRD) from the IMU."""
        d = np.einsum("nij,j->ni", self.dcm_nb, np.asarray(lever_b, dtype=float))
        r_m, r_n = earth.radii(self.lat)
        return (self.lat + d[:, 0] / (r_m + self.h),
                self.lon + d[:, 1] / ((r_n + self.h) * np.cos(self.lat)),
                self.h - d[:, 2])


@dataclasses.dataclass(frozen=True)
class Trajectory:
    """A B-spline flight: control polygon, map origin and flight events (relative time)."""

    origin: tuple[float, float, float]  # take-off point (lat, lon, h) [rad, rad, m]
    knot0: float
    dt_ctrl: float
    ctrl_ned: np.ndarray  # (n, 3) curvilinear NED offsets from the origin
    ctrl_yaw: np.ndarray  # (n,)
    tilt_takeoff: np.ndarray  # (3,) body rotation vector of the resting attitude
    tilt_landing: np.ndarray
    duration: float
    t_motors_on: float
    t_liftoff: float
    t_touchdown: float
    t_motors_off: float
    segments: tuple[tuple[str, float, float], ...]  # (kind, start, duration)

    def __post_init__(self):
        n = self.ctrl_ned.shape[0]
        knots = self.knot0 + self.dt_ctrl * np.arange(n + _DEGREE + 1)
        pos = BSpline(knots, self.ctrl_ned, _DEGREE, extrapolate=False)
        yaw = BSpline(knots, self.ctrl_yaw, _DEGREE, extrapolate=False)
        object.__setattr__(self, "_pos", (pos, pos.derivative(1), pos.derivative(2)))
        object.__setattr__(self, "_yaw", yaw)

    def _kinematics(self, t):
        p, dp, ddp = (f(t) for f in self._pos)
        lat_o, lon_o, h_o = self.origin
        r_mo, r_no = earth.radii(lat_o)
        lat = lat_o + p[:, 0] / r_mo
        lon = lon_o + p[:, 1] / (r_no * math.cos(lat_o))
        h = h_o - p[:, 2]
        dlat = dp[:, 0] / r_mo
        dh = -dp[:, 2]
        r_m, r_n = earth.radii(lat)
        s, c = np.sin(lat), np.cos(lat)
        w = np.sqrt(1.0 - earth.E2 * s**2)
        dr_m = 3.0 * earth.A * (1.0 - earth.E2) * earth.E2 * s * c / w**5
        dr_n = earth.A * earth.E2 * s * c / w**3
        k_n = (r_m + h) / r_mo
        dk_n = (dr_m * dlat + dh) / r_mo
        den = r_no * math.cos(lat_o)
        k_e = (r_n + h) * c / den
        dk_e = ((dr_n * dlat + dh) * c - (r_n + h) * s * dlat) / den
        v = np.column_stack([k_n * dp[:, 0], k_e * dp[:, 1], dp[:, 2]])
        a = np.column_stack([dk_n * dp[:, 0] + k_n * ddp[:, 0],
                             dk_e * dp[:, 1] + k_e * ddp[:, 1], ddp[:, 2]])
        w_ie = earth.earth_rate_n(lat)
        w_en = earth.transport_rate_n(lat, h, v)
        f = a + np.cross(2.0 * w_ie + w_en, v) - earth.gravity_n(lat, h)
        return lat, lon, h, v, a, f

    def _ground_weight(self, t):
        """1 resting on the ground (with its tilt), 0 flying; smooth in between."""
        after_lift = smootherstep((t - self.t_liftoff) / 1.5)
        before_td = smootherstep((t - self.t_touchdown) / 0.5)
        return 1.0 - after_lift, before_td

    def _attitude(self, t, f):
        yaw = self._yaw(t)
        z = -f / np.linalg.norm(f, axis=1, keepdims=True)
        xc = np.column_stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)])
        y = np.cross(z, xc)
        y /= np.linalg.norm(y, axis=1, keepdims=True)
        x = np.cross(y, z)
        dcm = np.stack([x, y, z], axis=-1)
        w_off, w_land = self._ground_weight(t)
        tilt = w_off[:, None] * self.tilt_takeoff + w_land[:, None] * self.tilt_landing
        return dcm @ so3_exp(tilt)

    def _check(self, t):
        t = np.atleast_1d(np.asarray(t, dtype=float))
        lo = self.knot0 + _DEGREE * self.dt_ctrl
        hi = self.knot0 + (self.ctrl_ned.shape[0]) * self.dt_ctrl
        if t.size and (t.min() < lo + 2 * _EPS_T or t.max() > hi - 2 * _EPS_T):
            raise ValueError(f"trajectory evaluated at t in [{t.min()}, {t.max()}], outside "
                             f"its span [{lo}, {hi}]")
        return t

    def evaluate(self, t) -> TrajectoryState:
        """The full state at relative times ``t`` [s] (0 = first IMU sample)."""
        t = self._check(t)
        lat, lon, h, v, a, f = self._kinematics(t)
        dcm = self._attitude(t, f)
        d_minus = self._attitude(t - _EPS_T, self._kinematics(t - _EPS_T)[5])
        d_plus = self._attitude(t + _EPS_T, self._kinematics(t + _EPS_T)[5])
        w_nb_b = so3_log(np.swapaxes(d_minus, -1, -2) @ d_plus) / (2.0 * _EPS_T)
        return TrajectoryState(t, lat, lon, h, v, a, f, dcm, w_nb_b)

    def flying(self, t) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        return (t > self.t_liftoff) & (t < self.t_touchdown)

    def specific_force_norm(self, t) -> np.ndarray:
        return np.linalg.norm(self._kinematics(self._check(t))[5], axis=1)


# ----------------------------------------------------------------------------- builder


def _pattern_path(name: str, length: float, b: _Builder, centre_ne: np.ndarray,
                  rng: np.random.Generator, cfg: SimTrajectoryConfig, speed: float):
    """(path, speed) of a horizontal pattern of about ``length`` starting at b.p."""
    head = rng.uniform(-np.pi, np.pi)
    lat_max = cfg.lateral_accel_max_m_s2
    if name == "circle":
        # Fast flight needs a wider turn than the usual sizes (25 m at most).
        lo = max(8.0, speed**2 / lat_max)
        radius = rng.uniform(lo, max(25.0, lo))
        path = circle_path(length, radius, int(rng.choice([-1, 1])), head)
    elif name == "figure8":
        lo = max(10.0, speed**2 / lat_max)
        size = rng.uniform(lo, max(25.0, lo))
        path = figure8_path(length, size, int(rng.choice([-1, 1])), head)
    elif name == "lawnmower":
        leg = rng.uniform(30.0, 70.0)
        spacing = rng.uniform(min(max(8.0, 2 * speed**2 / lat_max), 24.0), 24.0)
        path = lawnmower_path(length, leg, spacing, int(rng.choice([-1, 1])), head)
    elif name == "waypoints":
        path = waypoint_path(length, b.p[:2], centre_ne, cfg.zone_radius_m, rng,
                             turn_radius=max(6.0, speed**2 / lat_max))
        path = DensePath.from_points(path.ne)  # offsets from the start
    else:
        raise ValueError(f"unknown pattern {name!r}; expected one of {', '.join(PATTERNS)}")
    kappa = path.max_curvature()
    if kappa > 0:
        speed = min(speed, math.sqrt(lat_max / kappa))
    return path, max(speed, 0.5)


def _yaw_mode(name: str, rng: np.random.Generator) -> str:
    if name == "circle":
        return str(rng.choice(["course", "centre", "fixed", "rotate"], p=[0.4, 0.3, 0.15, 0.15]))
    return str(rng.choice(["course", "fixed", "rotate"], p=[0.6, 0.2, 0.2]))


def build_trajectory(duration_s: float, patterns: tuple[str, ...], cfg: SimTrajectoryConfig,
                     origin: tuple[float, float, float], rng: np.random.Generator, *,
                     zone_centre_ne: tuple[float, float] = (0.0, 0.0),
                     initial_yaw: float | None = None, ground_tilt: bool = True,
                     speed_m_s: float | None = None,
                     altitude_m: float | None = None) -> Trajectory:
    """A flight of exactly ``duration_s`` [s] flying ``patterns`` in order.

    Layout: rest (``static_s``), motor spin-up, vertical take-off, hover, then per pattern
    an optional altitude change, a transit back towards the zone centre when beyond
    ``zone_radius_m``, a hover turning to the pattern's initial heading and the pattern;
    finally a hover, the descent, and the rest on the ground. The pattern durations share
    what the fixed parts leave (random weights); the last one absorbs the remainder so the
    total is exact. ``origin`` is the take-off point; ``zone_centre_ne`` the zone centre
    relative to it [m]. Raises ValueError when the duration is too short for the layout.
    """
    if not patterns:
        raise ValueError("patterns: expected at least one pattern")
    for p in patterns:
        if p not in PATTERNS:
            raise ValueError(f"unknown pattern {p!r}; expected one of {', '.join(PATTERNS)}")
    c = cfg
    yaw0 = rng.uniform(-np.pi, np.pi) if initial_yaw is None else float(initial_yaw)
    tilt_sigma = c.ground_tilt_deg * DEG if ground_tilt else 0.0
    tilt_off = np.r_[rng.normal(0.0, tilt_sigma, 2), 0.0]
    tilt_land = np.r_[rng.normal(0.0, tilt_sigma, 2), 0.0]
    centre = np.asarray(zone_centre_ne, dtype=float)
    b = _Builder(c, yaw0)

    # The B-spline reaches 3 knots back: spinning up at least that long keeps the whole
    # static_s (and the spin-up) exactly at rest.
    spinup = max(c.spinup_s, 0.5 * (_DEGREE + 1) * c.control_interval_s + 0.01)
    end_rest = max(c.end_rest_s, 0.5 * (_DEGREE + 1) * c.control_interval_s + 0.01)
    fixed = c.static_s + spinup + 2 * c.hover_s + end_rest
    if duration_s < fixed + 10.0:
        raise ValueError(f"duration_s {duration_s} is too short: the rests and hovers alone "
                         f"take {fixed} s")
    # Altitudes: the climbs and descents may use at most ~40 % of the free time.
    def vert(h):
        return b.vertical_time(h)
    h_cap = c.altitude_max_m
    while h_cap > c.altitude_min_m and 2 * vert(h_cap) > 0.4 * (duration_s - fixed):
        h_cap -= 0.5
    h_cap = max(h_cap, c.altitude_min_m)
    if altitude_m is not None:
        alts = [float(altitude_m)] * len(patterns)
    else:
        alts = [rng.uniform(c.altitude_min_m, h_cap)]
        for _ in patterns[1:]:
            if rng.uniform() < c.altitude_change_probability:
                alts.append(rng.uniform(c.altitude_min_m, h_cap))
            else:
                alts.append(alts[-1])
    steps = [abs(a1 - a0) for a0, a1 in zip(alts[:-1], alts[1:], strict=True)]
    vertical_total = vert(alts[0]) + sum(vert(d) for d in steps) + vert(alts[-1])
    free = duration_s - fixed - vertical_total
    if free < 5.0 * len(patterns):
        raise ValueError(f"duration_s {duration_s} is too short for {len(patterns)} patterns")
    weights = rng.uniform(0.7, 1.3, len(patterns))
    budgets = free * weights / weights.sum()
    speeds = [speed_m_s if speed_m_s is not None else rng.uniform(c.speed_min_m_s,
                                                                   c.speed_max_m_s)
              for _ in patterns]

    b.hold(c.static_s, kind="rest")
    b.hold(spinup, kind="spinup")
    t_motors_on = c.static_s
    t_liftoff = b.t
    b.vertical(-alts[0], "takeoff")
    b.hold(c.hover_s)
    end_fixed = c.hover_s + vert(alts[-1]) + end_rest
    for i, name in enumerate(patterns):
        if i > 0 and alts[i] != alts[i - 1]:
            b.vertical(-(alts[i] - alts[i - 1]), "climb")
        t_end = duration_s - end_fixed if i == len(patterns) - 1 else b.t + budgets[i]
        _fly_pattern(b, name, t_end, centre, rng, c, speeds[i])
    b.hold(c.hover_s)
    b.vertical(-b.p[2], "landing")  # back to the ground height of the take-off point
    t_touchdown = b.t
    b.hold(duration_s - b.t, kind="rest")
    if abs(b.t - duration_s) > 1e-6:
        raise AssertionError(f"flight layout {b.t} s != {duration_s} s")
    return _spline(b, origin, tilt_off, tilt_land, duration_s, t_motors_on, t_liftoff,
                   t_touchdown, c)


def _fly_pattern(b: _Builder, name: str, t_end: float, centre: np.ndarray,
                 rng: np.random.Generator, c: SimTrajectoryConfig, speed: float) -> None:
    """Append one pattern (with its transit and yaw alignment) ending exactly at t_end."""
    budget = t_end - b.t
    yaw_mode = _yaw_mode(name, rng)
    rate = math.copysign(rng.uniform(c.yaw_rotate_min_deg_s, c.yaw_rotate_max_deg_s) * DEG,
                         rng.uniform(-1, 1))
    if name == "hover":
        if yaw_mode == "rotate" and budget > 4.0:
            b.rotate(budget, rate)
        else:
            # A yaw change no faster than the alignment rate allows within the hover.
            most = min(np.pi, c.yaw_align_rate_deg_s * DEG * budget / _SMOOTHERSTEP_PEAK)
            b.hold(budget, yaw_to=b.yaw + rng.uniform(-most, most))
        return
    away = b.p[:2] - centre
    if np.linalg.norm(away) > c.zone_radius_m and budget > 30.0:
        # Back towards the centre first, facing the way.
        target = centre + rng.uniform(-0.3, 0.3, 2) * c.zone_radius_m
        d = target - b.p[:2]
        line = DensePath.from_points(np.linspace(0.0, 1.0, 200)[:, None] * d[None, :])
        prof = SpeedProfile.make(line.length, speed, c.ramp_accel_m_s2)
        turn = b.yaw_turn_time(line.heading[0])
        if turn + prof.duration < 0.5 * budget:
            b.hold(turn, yaw_to=line.heading[0])
            b.path(line, prof, "course", 0.0, "transit")
            budget = t_end - b.t
    offset = rng.normal(0.0, 20.0 * DEG) if yaw_mode == "course" else 0.0
    yaw_param = rate if yaw_mode == "rotate" else offset
    # Length from the budget: duration = length / v + ramp, less the yaw alignment (which
    # depends on the path's initial heading: retry with the alignment time found).
    turn = 4.0
    for _ in range(3):
        path, v = _pattern_path(name, max(speed * (budget - turn), 1.0), b, centre, rng, c,
                                speed)
        prof = SpeedProfile.make(path.length, v, c.ramp_accel_m_s2)
        target = path_start_yaw(path, yaw_mode, yaw_param, b.yaw)
        need = b.yaw_turn_time(target) if yaw_mode in ("course", "centre") else 1.0
        if need + prof.duration <= budget:
            break
        turn = need + 1.0
    # Shrink the path so alignment + path fill the budget exactly (speed kept).
    avail = budget - need
    if avail < 2.0:
        b.hold(budget, kind="hover")
        return
    length = v * (avail - prof.ramp_s)
    if length <= 1.0:
        b.hold(budget, kind="hover")
        return
    path = path.truncate(length) if length < path.length else path
    prof = SpeedProfile.make(path.length, v, c.ramp_accel_m_s2)
    b.hold(need, yaw_to=target if yaw_mode in ("course", "centre") else None)
    b.path(path, prof, yaw_mode, yaw_param, f"{name}:{yaw_mode}")
    b.hold(t_end - b.t)


def _spline(b: _Builder, origin, tilt_off, tilt_land, duration, t_on, t_lift, t_td,
            c: SimTrajectoryConfig) -> Trajectory:
    dt = c.control_interval_s
    pad = _DEGREE + 2
    # Greville abscissae of the uniform degree-5 B-spline are the knot midpoints shifted by
    # (k+1)/2 knots; the control polygon is sampled there, padded with rest at both ends.
    n0 = int(math.ceil(duration / dt))
    xi = dt * np.arange(-pad, n0 + pad + 1)
    ned = np.empty((xi.size, 3))
    yaw = np.empty(xi.size)
    segs = b.segments
    starts = np.array([s.t0 for s in segs])
    idx = np.clip(np.searchsorted(starts, xi, side="right") - 1, 0, len(segs) - 1)
    for k, seg in enumerate(segs):
        m = idx == k
        if not np.any(m):
            continue
        tau = np.clip(xi[m] - seg.t0, 0.0, seg.duration)
        ned[m] = seg.p0 + seg.offset(tau)
        yaw[m] = seg.yaw(tau)
    # The unwrapped yaw is continuous across segments by construction: a jump would mean
    # a 2-pi slip, which the spline would turn into a spurious fast spin.
    if yaw.size > 1 and np.max(np.abs(np.diff(yaw))) > np.pi / 2:
        raise AssertionError("yaw control polygon jumps; segment yaw functions disagree")
    knot0 = xi[0] - 0.5 * (_DEGREE + 1) * dt
    return Trajectory(origin=tuple(float(v) for v in origin), knot0=float(knot0),
                      dt_ctrl=dt, ctrl_ned=ned, ctrl_yaw=yaw, tilt_takeoff=tilt_off,
                      tilt_landing=tilt_land, duration=float(duration),
                      t_motors_on=float(t_on), t_liftoff=float(t_lift),
                      t_touchdown=float(t_td), t_motors_off=float(t_td + c.spindown_s),
                      segments=tuple((s.kind, s.t0, s.duration) for s in segs))
