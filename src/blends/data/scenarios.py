"""Flights that begin and go on the way real logs do, for the navigation core's tests.

Each function takes a seed and returns a :class:`Scenario`: a flight built on
:func:`blends.data.simulator.consistent_flight` (errors that follow the filter's own
model, random pattern and heading), changed the way its name says, with the filter
configuration that matches its sensors and the RMS error of its fixes against the truth
(the yardstick of "navigates as well as the fixes allow"):

- :func:`carried_start`: carried and turned by hand for 10-16 s, then set on the pad;
- :func:`inflight_start`: the log starts in the air (a logger restarted in flight);
- :func:`vibration`: airframe vibration several times the configured noise;
- :func:`gnss_jumps`: the fixes jump 20 m for 5 s;
- :func:`takeoff_jump`: the fixes jump 10-30 m for 5-15 s while the heading is aligned;
- :func:`early_outage`: a 10 s outage right after alignment, the heading still loose;
- :func:`hidden_manoeuvre`: an outage soon after take-off hides the only horizontal motion;
- :func:`heading_glitch`: the gyro reports a 90 deg turn that never happened, mid-flight.

IMU drops, clock offsets and unit mistakes live in :mod:`blends.data.faults`.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from blends.config import DEG, FilterConfig
from blends.data import faults
from blends.data.flight import Flight, GroundTruth
from blends.data.simulator import consistent_flight
from blends.navigation import earth, rotation
from blends.navigation.mechanization import imu_from_trajectory
from blends.navigation.sensors import ImuData, PositionFixes

# The filter configuration the consistent flights' sensors match (fixed GNSS sigmas,
# no latency; the lever arm is the filter's default).
SCENARIO_CONFIG = FilterConfig(gnss_noise="fixed", gnss_sigma_horizontal_m=1.0,
                               gnss_sigma_vertical_m=2.0, gnss_latency_s=0.0)
_MOTIONS = ("circle", "figure8", "lawnmower", "waypoints")


@dataclasses.dataclass
class Scenario:
    name: str
    flight: Flight
    config: FilterConfig
    fix_rms_m: float  # 3-D RMS error of the fixes against the truth (nominal noise)
    outages: tuple[tuple[float, float], ...] = ()  # absolute times, for the filters
    meta: dict = dataclasses.field(default_factory=dict)


def _base(seed, duration_s: float, **kwargs) -> tuple[Flight, np.random.Generator]:
    rng = np.random.default_rng(seed)
    motion = "+".join(rng.permutation(_MOTIONS)[:2])
    flight = consistent_flight(duration_s, SCENARIO_CONFIG, rng, motion=motion,
                               initial_yaw_deg=float(rng.uniform(-180.0, 180.0)), **kwargs)
    return flight, rng


def _fix_rms(flight: Flight) -> float:
    return float(np.sqrt(np.mean(np.sum(flight.meta["gnss_error_ned"] ** 2, axis=1))))


def _set_down(tau: np.ndarray, length: float, settle_s: float = 1.5) -> np.ndarray:
    """1 until ``settle_s`` before ``length``, then down to 0 by a smootherstep: a signal
    times it has value, first and second derivatives zero at ``length``, where the
    carried part joins the flight's rest on the pad (continuous IMU readings)."""
    x = np.clip((tau - (length - settle_s)) / settle_s, 0.0, 1.0)
    return 1.0 - x**3 * (10.0 - 15.0 * x + 6.0 * x**2)


def _smooth_offsets(tau: np.ndarray, length: float, rng: np.random.Generator, scale: float,
                    freq_hz: tuple[float, float], n_terms: int = 3) -> np.ndarray:
    """A random sum of sines (and a constant) of about ``scale``, set down at ``length``."""
    freq = rng.uniform(*freq_hz, n_terms)
    phase = rng.uniform(0.0, 2.0 * np.pi, n_terms)
    amp = rng.normal(0.0, scale, n_terms)
    signal = np.sum(amp[:, None] * np.sin(2.0 * np.pi * freq[:, None] * tau + phase[:, None]),
                    axis=0) + rng.normal(0.0, scale)
    return signal * _set_down(tau, length)


def carried_start(seed, duration_s: float = 80.0) -> Scenario:
    """Carried and turned by hand (walked some metres, yawed by up to 180 deg, tilted by
    up to ~15 deg) for the first 10-16 s, then set on the pad, where the flight rests for
    5 s before it takes off. IMU and fixes of the carried part follow the same error
    model, biases continuous at the junction."""
    rng = np.random.default_rng(seed)
    t_carry = float(rng.uniform(10.0, 16.0))
    flight, rng = _base(rng, duration_s, t_start=t_carry)
    dt = float(np.median(np.diff(flight.imu.t)))
    tau = np.arange(int(np.floor(t_carry / dt))) * dt  # samples before the pad's first
    dense = np.arange(-2, tau.size + 3) * dt  # margins for the central differences
    pad_ned = flight.truth.p_ned[0]
    roll0, pitch0, yaw0 = rotation.dcm_to_euler(rotation.quat_to_dcm(flight.truth.q_nb[0]))
    walk, turn = (0.03, 0.12), (0.03, 0.2)  # Hz: a walk of some metres, turns by hand
    # Carried about 1 m above the pad with a walking bob (~1.8 Hz, centimetres).
    bob = (0.02 * np.sin(2.0 * np.pi * rng.uniform(1.5, 2.2) * dense) - 1.0) * _set_down(
        dense, t_carry)
    dp = np.column_stack([_smooth_offsets(dense, t_carry, rng, 3.0, walk),
                          _smooth_offsets(dense, t_carry, rng, 3.0, walk),
                          _smooth_offsets(dense, t_carry, rng, 0.2, walk) + bob])
    angles = np.column_stack([
        _smooth_offsets(dense, t_carry, rng, 6.0 * DEG, turn) + roll0,
        _smooth_offsets(dense, t_carry, rng, 6.0 * DEG, turn) + pitch0,
        _smooth_offsets(dense, t_carry, rng, 70.0 * DEG, turn) + yaw0,
    ])
    vel = np.gradient(dp, dt, axis=0)
    acc = np.gradient(vel, dt, axis=0)
    rates = np.gradient(angles, dt, axis=0)
    core = slice(2, 2 + tau.size)
    p, v, a, ang, rate = dp[core] + pad_ned, vel[core], acc[core], angles[core], rates[core]
    roll, pitch, yaw = ang.T
    # Body rates from the Euler angle rates (z-y-x sequence).
    w_nb_b = np.column_stack([
        rate[:, 0] - rate[:, 2] * np.sin(pitch),
        rate[:, 1] * np.cos(roll) + rate[:, 2] * np.sin(roll) * np.cos(pitch),
        -rate[:, 1] * np.sin(roll) + rate[:, 2] * np.cos(roll) * np.cos(pitch),
    ])
    dcm = rotation.euler_to_dcm(roll, pitch, yaw)
    lat, lon, h = earth.ned_to_geodetic(p, flight.ref)
    gyro, accel = imu_from_trajectory(lat, lon, h, v, a, dcm, w_nb_b)
    model = SCENARIO_CONFIG.imu
    bias = flight.meta["truth_imu_bias"]
    gyro = gyro + bias["gyro"][0] + rng.normal(0.0, model.gyro_arw_si / np.sqrt(dt), gyro.shape)
    accel = accel + bias["accel"][0] + rng.normal(0.0, model.accel_vrw_si / np.sqrt(dt),
                                                  accel.shape)
    imu = ImuData(np.r_[tau, flight.imu.t], np.vstack([gyro, flight.imu.gyro]),
                  np.vstack([accel, flight.imu.accel]))
    # Fixes at the flight's 5 Hz from the log's start, same noise as the flight's.
    period = float(np.median(np.diff(flight.gnss.t)))
    t_fix = np.arange(1, int(t_carry / period) + 1) * period
    t_fix = t_fix[t_fix < tau[-1]]
    sigma = np.sqrt(flight.gnss.var_ned[0])
    err = sigma * rng.standard_normal((t_fix.size, 3))
    lever = np.asarray(SCENARIO_CONFIG.lever_arm_m)
    ant = np.column_stack([np.interp(t_fix, tau, p[:, j]) for j in range(3)])
    dcm_fix = dcm[np.searchsorted(tau, t_fix)]
    ant = ant + np.einsum("kij,j->ki", dcm_fix, lever) + err
    f_lat, f_lon, f_h = earth.ned_to_geodetic(ant, flight.ref)
    gnss = PositionFixes(np.r_[t_fix, flight.gnss.t], np.r_[f_lat, flight.gnss.lat],
                         np.r_[f_lon, flight.gnss.lon], np.r_[f_h, flight.gnss.alt],
                         np.vstack([np.tile(sigma**2, (t_fix.size, 1)), flight.gnss.var_ned]))
    truth = GroundTruth(imu.t, np.vstack([p, flight.truth.p_ned]),
                        np.vstack([rotation.dcm_to_quat(dcm), flight.truth.q_nb]),
                        np.vstack([v, flight.truth.v_ned]))
    meta = dict(flight.meta)
    meta["gnss_error_ned"] = np.vstack([err, flight.meta["gnss_error_ned"]])
    meta["truth_imu_bias"] = {k: (np.r_[tau, bias["t"]] if k == "t" else
                                  np.vstack([np.tile(bias[k][0], (tau.size, 1)), bias[k]]))
                              for k in ("t", "accel", "gyro")}
    carried = dataclasses.replace(flight, imu=imu, gnss=gnss, truth=truth, meta=meta,
                                  name="carried_start")
    return Scenario("carried_start", carried, SCENARIO_CONFIG, _fix_rms(carried),
                    meta={"carried_s": t_carry})


def _add_vibration(flight: Flight, rng: np.random.Generator, factor: float,
                   only_motors_on: bool = True) -> Flight:
    """Broadband white vibration plus a rotor harmonic, ``factor`` times the configured
    per-sample white noise in total power, while the motors run."""
    model = SCENARIO_CONFIG.imu
    t = flight.imu.t
    dt = float(np.median(np.diff(t)))
    ev = flight.meta["events"]
    on = ((t - t[0] >= ev["motors_on"]) & (t - t[0] <= ev["motors_off"])) if only_motors_on \
        else np.ones(t.size, dtype=bool)
    f_rotor = rng.uniform(60.0, 95.0)
    out = {}
    for name, sigma in (("gyro", model.gyro_arw_si / np.sqrt(dt)),
                        ("accel", model.accel_vrw_si / np.sqrt(dt))):
        # Half the vibration power broadband, half in the rotor harmonic.
        amp = factor * sigma
        white = rng.normal(0.0, amp / np.sqrt(2.0), (t.size, 3))
        harmonic = amp * np.sin(2.0 * np.pi * f_rotor * t[:, None]
                                + rng.uniform(0, 2 * np.pi, 3))
        out[name] = getattr(flight.imu, name) + (white + harmonic) * on[:, None]
    return dataclasses.replace(flight, imu=ImuData(t, out["gyro"], out["accel"]))


def inflight_start(seed, duration_s: float = 60.0) -> Scenario:
    """The log starts in the air, 10-30 s into a flight's patterns (the take-off and the
    pad never seen), with the airframe vibrating as a flying vehicle does (8-12x the
    sensor noise; a hover without vibration would pass for rest), so no part of the log
    is at rest."""
    rng = np.random.default_rng(seed)
    cut = float(rng.uniform(10.0, 30.0))
    flight, rng = _base(rng, duration_s + cut + 15.0)
    flight = _add_vibration(flight, rng, float(rng.uniform(8.0, 12.0)))
    t_cut = flight.t0 + flight.meta["events"]["liftoff"] + cut
    cut_flight = dataclasses.replace(faults.cut_start(flight, t_cut), name="inflight_start")
    return Scenario("inflight_start", cut_flight, SCENARIO_CONFIG, _fix_rms(cut_flight),
                    meta={"cut_after_liftoff_s": cut})


def vibration(seed, duration_s: float = 70.0) -> Scenario:
    """Vibration 4-10x the configured white noise while the motors run (the configuration
    still states the sensor's own noise, as users configure it)."""
    flight, rng = _base(seed, duration_s)
    factor = float(rng.uniform(4.0, 10.0))
    flight = dataclasses.replace(_add_vibration(flight, rng, factor), name="vibration")
    return Scenario("vibration", flight, SCENARIO_CONFIG, _fix_rms(flight),
                    meta={"factor": factor})


def gnss_jumps(seed, duration_s: float = 80.0, jump_m: float = 20.0,
               jump_s: float = 5.0, earliest_s: float = 45.0) -> Scenario:
    """The fixes jump ``jump_m`` horizontally (random direction) for ``jump_s``, at a
    random time from ``earliest_s`` after take-off to 20 s before the end."""
    flight, rng = _base(seed, duration_s)
    liftoff = flight.t0 + flight.meta["events"]["liftoff"]
    start = liftoff + float(rng.uniform(earliest_s, duration_s - liftoff + flight.t0 - 20.0))
    direction = rng.uniform(0.0, 2.0 * np.pi)
    offset = jump_m * np.array([np.cos(direction), np.sin(direction), 0.0])
    inside = (flight.gnss.t >= start) & (flight.gnss.t < start + jump_s)
    jumped = dataclasses.replace(faults.gnss_jump(flight, offset, start - flight.t0, jump_s),
                                 name="gnss_jumps")
    return Scenario("gnss_jumps", jumped, SCENARIO_CONFIG, _fix_rms(flight),
                    meta={"jump": (start, start + jump_s), "n_jumped": int(inside.sum())})


def takeoff_jump(seed, duration_s: float = 80.0) -> Scenario:
    """The fixes jump 10-30 m horizontally (random direction) for 5-15 s, from 3-25 s after
    take-off: inside the window that aligns the heading, where a jump decides the heading
    if the fixes are taken as they come (multipath off the ground or a nearby building, a
    receiver still settling)."""
    flight, rng = _base(seed, duration_s)
    start = flight.meta["events"]["liftoff"] + float(rng.uniform(3.0, 25.0))
    length = float(rng.uniform(5.0, 15.0))
    direction = rng.uniform(0.0, 2.0 * np.pi)
    offset = float(rng.uniform(10.0, 30.0)) * np.array([np.cos(direction), np.sin(direction),
                                                        0.0])
    rel = flight.gnss.t - flight.t0
    inside = (rel >= start) & (rel < start + length)
    jumped = dataclasses.replace(faults.gnss_jump(flight, offset, start, length),
                                 name="takeoff_jump")
    return Scenario("takeoff_jump", jumped, SCENARIO_CONFIG, _fix_rms(flight),
                    meta={"jump": (flight.t0 + start, flight.t0 + start + length),
                          "n_jumped": int(inside.sum()), "offset_m": offset})


def early_outage(seed, duration_s: float = 90.0, outage_s: float = 10.0) -> Scenario:
    """A ``outage_s`` outage 35-45 s after take-off: right after the heading was aligned
    from the first half minute of motion, while it is still loose."""
    flight, rng = _base(seed, duration_s)
    start = flight.t0 + flight.meta["events"]["liftoff"] + float(rng.uniform(35.0, 45.0))
    flight = dataclasses.replace(flight, name="early_outage")
    return Scenario("early_outage", flight, SCENARIO_CONFIG, _fix_rms(flight),
                    outages=((start, start + outage_s),))


# Segment kinds of the trajectory builder that move the vehicle vertically or not at all.
_STATIONARY_KINDS = ("rest", "spinup", "takeoff", "hover", "climb", "landing")


def hidden_manoeuvre(seed, duration_s: float = 110.0) -> Scenario:
    """Take-off and hover, one horizontal pattern, hover and landing, with an outage from
    10-25 s after take-off until 3 s after the pattern ends: the fixes never see the vehicle
    move before it, so nothing aligns the heading before the motion that depends on it
    (a real log's outage while the drone manoeuvres; 30-60 s long here)."""
    rng = np.random.default_rng(seed)
    pattern = str(rng.choice(_MOTIONS))
    flight = consistent_flight(duration_s, SCENARIO_CONFIG, rng, motion=f"hover+{pattern}+hover",
                               initial_yaw_deg=float(rng.uniform(-180.0, 180.0)))
    moving = [(start, start + length) for kind, start, length in flight.meta["segments"]
              if kind not in _STATIONARY_KINDS]
    liftoff = flight.meta["events"]["liftoff"]
    start = flight.t0 + liftoff + float(rng.uniform(10.0, 25.0))
    # The trajectory is a smoothing spline over the segments: 3 s covers its spread.
    end = flight.t0 + max(b for _, b in moving) + 3.0
    flight = dataclasses.replace(flight, name="hidden_manoeuvre")
    return Scenario("hidden_manoeuvre", flight, SCENARIO_CONFIG, _fix_rms(flight),
                    outages=((start, end),), meta={"pattern": pattern})


def heading_glitch(seed, duration_s: float = 170.0, angle_deg: float = 90.0,
                   after_liftoff_s: float = 100.0) -> Scenario:
    """The gyro reports a turn of ``angle_deg`` about the body z axis in half a second
    that the vehicle never made, ``after_liftoff_s`` after take-off (past the heading
    alignment and its check): the filter's heading is suddenly that far off."""
    flight, _ = _base(seed, duration_s)
    t_glitch = flight.meta["events"]["liftoff"] + after_liftoff_s
    flight = faults.gyro_glitch(flight, t_glitch, angle_deg)
    return Scenario("heading_glitch", flight, SCENARIO_CONFIG, _fix_rms(flight),
                    meta={"glitch_s": t_glitch, "angle_deg": angle_deg})


SCENARIOS = {f.__name__: f for f in (carried_start, inflight_start, vibration, gnss_jumps,
                                     takeoff_jump, early_outage, hidden_manoeuvre,
                                     heading_glitch)}
