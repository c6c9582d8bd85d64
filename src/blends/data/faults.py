"""Faults of real logs, applied to a Flight: for tests of the input checks and the verdict.

Each function returns a new Flight with one mistake a real log can carry (IMU drops, a
gyro glitch, a GNSS clock offset, wrong units, a flipped axis, IMU times in ns or us, a
GNSS track of another place) or one way a real sensor or log differs from the
simulator's (a log that starts in flight, a large gyro turn-on bias, vibration, jittered
IMU stamps, a receiver's cold start, dropped fixes, altitude steps); the ground truth
stays as it was, on the IMU clock, so a test can tell a result that navigates from one
that does not. Where the fault has a place in the
flight (an IMU drop), it is drawn from a generator unless given. ``meta["faults"]``
lists what was applied.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from blends.config import G0
from blends.data.flight import Flight, GroundTruth
from blends.navigation import earth
from blends.navigation.rotation import quat_to_dcm
from blends.navigation.sensors import ImuData, PositionFixes

ACCEL_UNITS = {"g": 1.0 / G0, "mg": 1000.0 / G0}
GYRO_UNITS = {"deg/s": 180.0 / math.pi}
TIME_UNITS = {"ms": 1e3, "us": 1e6, "ns": 1e9}


def _with(flight: Flight, description: str, **changes) -> Flight:
    meta = dict(flight.meta)
    meta["faults"] = [*flight.meta.get("faults", []), description]
    return dataclasses.replace(flight, meta=meta, **changes)


def _imu(flight: Flight, t=None, gyro=None, accel=None) -> ImuData:
    imu = flight.imu
    return ImuData(imu.t if t is None else t, imu.gyro if gyro is None else gyro,
                   imu.accel if accel is None else accel)


def imu_drop(flight: Flight, duration_s: float, rng: np.random.Generator | None = None,
             start_s: float | None = None, margin_s: float = 15.0) -> Flight:
    """IMU samples missing from ``start_s`` (seconds after the first sample, or a place
    drawn by ``rng`` at least ``margin_s`` from either end): the interval between the
    samples either side of the drop is at most ``duration_s`` and within one sample
    interval of it."""
    if duration_s <= 0:
        raise ValueError(f"duration_s: expected > 0, got {duration_s}")
    if start_s is None:
        if rng is None:
            raise TypeError("imu_drop: give start_s or a random generator")
        high = flight.duration_s - margin_s - duration_s
        if high <= margin_s:
            raise ValueError(f"flight of {flight.duration_s:.1f} s too short for a "
                             f"{duration_s} s drop {margin_s} s from its ends")
        start_s = float(rng.uniform(margin_s, high))
    t = flight.imu.t - flight.t0
    a = int(np.searchsorted(t, start_s))
    b = int(np.searchsorted(t, t[a] + duration_s, side="right")) - 1
    keep = np.ones(t.size, dtype=bool)
    keep[a + 1:b] = False
    imu = flight.imu
    return _with(flight, f"imu_drop {start_s:.3f}:{duration_s:g}",
                 imu=ImuData(imu.t[keep], imu.gyro[keep], imu.accel[keep]))


def gyro_glitch(flight: Flight, start_s: float, angle_deg: float, duration_s: float = 0.5,
                axis: int = 2) -> Flight:
    """The gyro reports a turn of ``angle_deg`` about body ``axis`` (default z: a heading
    jump in level flight) over ``duration_s`` from ``start_s`` (seconds after the first
    sample) that the vehicle never made: a glitch or a saturated burst of the sensor."""
    if duration_s <= 0:
        raise ValueError(f"duration_s: expected > 0, got {duration_s}")
    t = flight.imu.t - flight.t0
    inside = (t >= start_s) & (t < start_s + duration_s)
    gyro = flight.imu.gyro.copy()
    gyro[inside, axis] += math.radians(angle_deg) / duration_s
    return _with(flight, f"gyro_glitch {start_s:g}:{angle_deg:g}deg:{duration_s:g}s",
                 imu=_imu(flight, gyro=gyro))


def gnss_clock_offset(flight: Flight, offset_s: float) -> Flight:
    """GNSS stamps ``offset_s`` later than the IMU clock says they should be."""
    g = flight.gnss
    return _with(flight, f"gnss_clock_offset {offset_s:g}",
                 gnss=PositionFixes(g.t + offset_s, g.lat, g.lon, g.alt, g.var_ned, g.status))


def accel_units(flight: Flight, unit: str) -> Flight:
    """Specific force written in g or mg instead of m/s^2."""
    if unit not in ACCEL_UNITS:
        raise ValueError(f"unit: expected one of {', '.join(ACCEL_UNITS)}, got {unit!r}")
    return _with(flight, f"accel_units {unit}",
                 imu=_imu(flight, accel=flight.imu.accel * ACCEL_UNITS[unit]))


def gyro_units(flight: Flight, unit: str = "deg/s") -> Flight:
    """Angular rate written in deg/s instead of rad/s."""
    if unit not in GYRO_UNITS:
        raise ValueError(f"unit: expected one of {', '.join(GYRO_UNITS)}, got {unit!r}")
    return _with(flight, f"gyro_units {unit}",
                 imu=_imu(flight, gyro=flight.imu.gyro * GYRO_UNITS[unit]))


def flip_z(flight: Flight) -> Flight:
    """The IMU's z axis negated for both sensors (a left-handed frame)."""
    sign = np.array([1.0, 1.0, -1.0])
    return _with(flight, "flip_z", imu=_imu(flight, gyro=flight.imu.gyro * sign,
                                            accel=flight.imu.accel * sign))


def imu_time_units(flight: Flight, unit: str) -> Flight:
    """IMU stamps in ms, us or ns instead of seconds (the GNSS stays in seconds)."""
    if unit not in TIME_UNITS:
        raise ValueError(f"unit: expected one of {', '.join(TIME_UNITS)}, got {unit!r}")
    return _with(flight, f"imu_time_units {unit}",
                 imu=_imu(flight, t=flight.imu.t * TIME_UNITS[unit]))


def gnss_elsewhere(flight: Flight, dlat_deg: float = 15.0, dlon_deg: float = 0.0) -> Flight:
    """The GNSS track of the same motion at another place, shifted in latitude and
    longitude (a fixes file from another flight, or a wrong datum)."""
    g = flight.gnss
    lat = g.lat + math.radians(dlat_deg)
    if np.any(np.abs(lat) > math.pi / 2):
        raise ValueError(f"dlat_deg {dlat_deg}: moves the track beyond a pole")
    return _with(flight, f"gnss_elsewhere {dlat_deg:g},{dlon_deg:g}",
                 gnss=PositionFixes(g.t, lat, g.lon + math.radians(dlon_deg), g.alt, g.var_ned,
                                    g.status))


def cut_start(flight: Flight, t_cut: float) -> Flight:
    """The log of a logger started at ``t_cut`` (absolute): IMU, fixes, RTK and truth
    before it are gone (and the per-fix ``meta["gnss_error_ned"]`` with them)."""
    keep = flight.imu.t >= t_cut
    tr = flight.truth
    truth = tr if tr is None else GroundTruth(
        tr.t[tr.t >= t_cut], tr.p_ned[tr.t >= t_cut], tr.q_nb[tr.t >= t_cut],
        None if tr.v_ned is None else tr.v_ned[tr.t >= t_cut])
    fix_keep = flight.gnss.t >= t_cut
    changes = {}
    if "gnss_error_ned" in flight.meta:
        changes["meta"] = {**flight.meta,
                           "gnss_error_ned": flight.meta["gnss_error_ned"][fix_keep]}
    cut = dataclasses.replace(flight, **changes)
    return _with(cut, f"cut_start {t_cut - flight.t0:g}",
                 imu=ImuData(flight.imu.t[keep], flight.imu.gyro[keep], flight.imu.accel[keep]),
                 gnss=flight.gnss.select(fix_keep), truth=truth,
                 rtk=None if flight.rtk is None else flight.rtk.select(flight.rtk.t >= t_cut))


def gyro_bias(flight: Flight, bias_deg_h: float, rng: np.random.Generator) -> Flight:
    """A turn-on gyro bias of ``bias_deg_h`` in a random direction (low-cost MEMS gyros on
    vibrating airframes reach thousands of deg/h)."""
    d = rng.normal(size=3)
    bias = math.radians(bias_deg_h / 3600.0) * d / np.linalg.norm(d)
    return _with(flight, f"gyro_bias {bias_deg_h:g}deg/h",
                 imu=_imu(flight, gyro=flight.imu.gyro + bias))


def white_vibration(flight: Flight, accel_rms: float, gyro_rms: float,
                    rng: np.random.Generator) -> Flight:
    """White vibration of the given 3-D RMS on every sample [m/s^2, rad/s]."""
    shape = flight.imu.accel.shape
    return _with(flight, f"white_vibration {accel_rms:g}m/s2:{gyro_rms:g}rad/s",
                 imu=_imu(flight, accel=flight.imu.accel
                          + rng.normal(0.0, accel_rms / math.sqrt(3.0), shape),
                          gyro=flight.imu.gyro + rng.normal(0.0, gyro_rms / math.sqrt(3.0),
                                                            shape)))


def imu_stamp_jitter(flight: Flight, sigma_s: float, rng: np.random.Generator) -> Flight:
    """IMU stamps with white jitter of ``sigma_s`` (software stamping on a busy autopilot),
    kept increasing."""
    t = flight.imu.t + rng.normal(0.0, sigma_s, flight.imu.t.size)
    t = np.maximum.accumulate(t) + np.arange(t.size) * 1e-9
    return _with(flight, f"imu_stamp_jitter {sigma_s:g}", imu=_imu(flight, t=t))


def _moved_fixes(flight: Flight, offset_ned: np.ndarray, var_ned: np.ndarray,
                 description: str) -> Flight:
    g = flight.gnss
    ned = earth.geodetic_to_ned(g.lat, g.lon, g.alt, flight.ref) + offset_ned
    lat, lon, alt = earth.ned_to_geodetic(ned, flight.ref)
    return _with(flight, description, gnss=PositionFixes(g.t, lat, lon, alt, var_ned, g.status))


def gnss_cold_start(flight: Flight, error_m: float, rng: np.random.Generator,
                    decay_s: float = 12.0, length_s: float = 40.0,
                    reported: bool = True) -> Flight:
    """A receiver's cold start: the first ``length_s`` of fixes off by ``error_m`` in a
    random direction, decaying with ``decay_s``; with ``reported`` the reported accuracy
    grows by the same amount (as receivers report it), else it stays as it was."""
    g = flight.gnss
    tau = g.t - g.t[0]
    amp = error_m * np.exp(-tau / decay_s) * (tau < length_s)
    d = rng.normal(size=3)
    offset = amp[:, None] * d / np.linalg.norm(d)
    var = g.var_ned + (amp[:, None] ** 2 if reported else 0.0)
    return _moved_fixes(flight, offset, var, f"gnss_cold_start {error_m:g}m:"
                        f"{'reported' if reported else 'unreported'}")


def gnss_altitude_steps(flight: Flight, steps: tuple[tuple[float, float], ...]) -> Flight:
    """The fixes' altitude steps by dh [m] at each (t [s after the first sample], dh) and
    stays there (a satellite set change), with the reported accuracy unchanged."""
    g = flight.gnss
    offset = np.zeros((len(g), 3))
    for t_s, dh in steps:
        offset[g.t - flight.t0 >= t_s, 2] -= dh  # NED: up is -D
    return _moved_fixes(flight, offset, g.var_ned,
                        "gnss_altitude_steps " + ",".join(f"{t:g}:{dh:+g}" for t, dh in steps))


def gnss_jump(flight: Flight, offset_ned_m, start_s: float, length_s: float) -> Flight:
    """The fixes off by ``offset_ned_m`` (NED m) from ``start_s`` after the first sample
    for ``length_s`` (a multipath or wrong-satellite jump), reported accuracy unchanged."""
    g = flight.gnss
    rel = g.t - flight.t0
    offset = np.zeros((len(g), 3))
    offset[(rel >= start_s) & (rel < start_s + length_s)] = np.asarray(offset_ned_m, float)
    return _moved_fixes(flight, offset, g.var_ned,
                        f"gnss_jump {np.linalg.norm(offset_ned_m):g}m:{start_s:g}s+{length_s:g}s")


def drop_fixes(flight: Flight, fraction: float, rng: np.random.Generator) -> Flight:
    """A ``fraction`` of the fixes missing at random (a lossy telemetry or logging link)."""
    if not 0.0 <= fraction < 1.0:
        raise ValueError(f"fraction: expected in [0, 1), got {fraction}")
    return _with(flight, f"drop_fixes {fraction:g}",
                 gnss=flight.gnss.select(rng.random(len(flight.gnss)) >= fraction))


def fixes_errors(flight: Flight, t_from: float) -> np.ndarray:
    """NED errors (N, 3) of the fixes from ``t_from`` (absolute) against the truth antenna
    position at the time they report."""
    g, tr = flight.gnss, flight.truth
    t = g.t - flight.meta["gnss_latency_s"]
    sel = (t >= t_from) & (t <= tr.t[-1])
    p = earth.geodetic_to_ned(g.lat[sel], g.lon[sel], g.alt[sel], flight.ref)
    p_true = np.column_stack([np.interp(t[sel], tr.t, tr.p_ned[:, j]) for j in range(3)])
    q = np.column_stack([np.interp(t[sel], tr.t, tr.q_nb[:, j]) for j in range(4)])
    q /= np.linalg.norm(q, axis=1)[:, None]
    p_true += quat_to_dcm(q) @ np.asarray(flight.meta["gnss_lever_arm_m"])
    return p - p_true


def fixes_rms(flight: Flight, t_from: float) -> float:
    """3-D RMS error of the fixes from ``t_from`` (absolute) against the truth antenna
    position at the time they report: the yardstick a faulty log's result is held to."""
    return float(np.sqrt(np.mean(np.sum(fixes_errors(flight, t_from) ** 2, axis=1))))
