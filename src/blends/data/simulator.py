"""The built-in INSANE-like campaign simulator (DESIGN section 9).

Three layers:

* :func:`simulate_flight` turns a :class:`FlightPlan` into an in-memory
  :class:`~blends.data.flight.Flight` with the campaign's sensor models
  (:class:`~blends.config.SimulatorConfig`): a ~195 Hz MEMS IMU with biases and rotor
  vibration, a 5 Hz conventional GNSS with systematic errors, latency, lever arm and
  optimistic reported accuracy, an 8 Hz RTK receiver and ~100 Hz truth.
* :func:`consistent_flight` makes a flight whose errors follow exactly a filter's own
  noise model (for Monte Carlo consistency tests of the filters).
* :func:`simulate_campaign` writes the whole campaign as INSANE run folders plus
  ``campaign.json``.

Time inside is relative to the first IMU sample; the Flight carries absolute times
``plan.t_start + tau``. Truth attitude and velocity in a Flight are in the local-level NED
frame at the vehicle (the frame the filters estimate); the files hold the attitude
relative to the reference point's ENU frame, as INSANE defines it.
"""

from __future__ import annotations

import dataclasses
import errno
import json
import math
import os
from pathlib import Path

import numpy as np

from blends.config import DEG, G0, FilterConfig, ImuErrorModel, SimulatorConfig
from blends.data import constellation, sensors
from blends.data.flight import Flight, GroundTruth
from blends.data.trajectories import PATTERNS, Trajectory, build_trajectory
from blends.navigation import earth
from blends.navigation.rotation import dcm_to_quat, quat_to_dcm
from blends.navigation.sensors import ImuData, PositionFixes


@dataclasses.dataclass(frozen=True)
class FlightPlan:
    """What to fly: the name, zone, exact duration [s] and the patterns in order.

    ``t_start`` is the absolute IMU-clock time of the first IMU sample (0 for in-memory
    use, Unix seconds in the campaign).
    """

    name: str
    zone: int
    duration_s: float
    patterns: tuple[str, ...] = ("figure8",)
    split: str = "train"
    t_start: float = 0.0

    def __post_init__(self):
        pats = tuple(self.patterns.split("+")) if isinstance(self.patterns, str) else tuple(
            self.patterns)
        for p in pats:
            if p not in PATTERNS:
                raise ValueError(f"{self.name}: unknown pattern {p!r}; expected one of "
                                 f"{', '.join(PATTERNS)}")
        object.__setattr__(self, "patterns", pats)
        if not (self.duration_s > 0 and math.isfinite(self.duration_s)):
            raise ValueError(f"{self.name}: duration_s must be positive, got {self.duration_s}")


def _rng(rng) -> np.random.Generator:
    if rng is None:
        # Fresh OS entropy would make a run unrepeatable: a seed is always required.
        raise TypeError("rng: expected a numpy Generator or an integer seed, got None")
    return rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)


def reference(config: SimulatorConfig) -> tuple[float, float, float]:
    """The campaign's ENU reference (lat, lon in rad, h in m)."""
    c = config.campaign
    return (math.radians(c.ref_lat_deg), math.radians(c.ref_lon_deg), float(c.ref_alt_m))


def draw_gnss_offsets(config: SimulatorConfig, rng) -> dict[str, np.ndarray]:
    """The campaign-wide offset and one offset per zone, NED [m]: explicit values from the
    config where given, otherwise drawn (always drawn first, so explicit values do not
    change the other draws). Keys "campaign" (3,) and "zones" (n_zones, 3)."""
    rng = _rng(rng)
    g = config.gnss
    nz = len(config.campaign.zone_east_m)
    camp = sensors.random_constant(g.campaign_offset_sigma_m, rng)
    zones = np.array([sensors.random_constant(g.zone_offset_sigma_m, rng) for _ in range(nz)])
    if g.campaign_offset_m is not None:
        camp = np.array(g.campaign_offset_m, dtype=float)
    if g.zone_offsets_m is not None:
        given = np.array(g.zone_offsets_m, dtype=float).reshape(-1, 3)
        if given.shape[0] != nz:
            raise ValueError(f"simulator.gnss.zone_offsets_m: {given.shape[0]} zones given, "
                             f"the campaign has {nz}")
        zones = given
    out = {"campaign": camp, "zones": zones}
    if g.revealing_errors:  # drawn last: the default campaign's draws stay as they were
        out["multipath_sites"] = multipath_sites(config, rng)
    return out


def multipath_sites(config: SimulatorConfig, rng) -> np.ndarray:
    """(n_zones, n_sites, 2) terrain features (north, east about the reference, m) near
    which fixes suffer multipath: uniform within the zone radius of each zone centre."""
    rng = _rng(rng)
    c = config.campaign
    n = config.gnss.multipath_sites_per_zone
    r = config.trajectory.zone_radius_m * np.sqrt(rng.uniform(size=(len(c.zone_east_m), n)))
    phi = rng.uniform(0.0, 2.0 * np.pi, size=r.shape)
    centre = np.column_stack([c.zone_north_m, c.zone_east_m])[:, None, :]
    return centre + np.stack([r * np.cos(phi), r * np.sin(phi)], axis=-1)


def satellite_errors(ned: np.ndarray, height_above_ground: np.ndarray, dcm_nb: np.ndarray,
                     t: np.ndarray, sites: np.ndarray, config: SimulatorConfig,
                     rng: np.random.Generator) -> dict:
    """The least-squares fix error of a per-flight constellation's range biases at antenna
    positions ``ned`` (N, 3) with attitudes ``dcm_nb`` (N, 3, 3), over the satellites
    tracked at each epoch (``gnss.satellite_geometry``; :mod:`blends.data.constellation`).
    Keys: "error_ned" (N, 3, NaN where fewer than four are tracked or the PDOP exceeds
    ``gnss.pdop_mask``: no fix), "dop" (N, 3: N, E, D weighted DOPs), "hdop", "vdop",
    "tracked" (N, K), "range_bias" (N, K) [m], "azimuth", "elevation" (K,) [rad] and
    "nlos_bias" (K,) [m]."""
    g = config.gnss
    az, el = constellation.draw_constellation(g.satellites, g.elevation_mask_deg, rng)
    los = constellation.line_of_sight(az, el)
    iono = rng.normal(0.0, g.iono_vertical_sigma_m) * constellation.ionosphere_obliquity(el)
    orbit_clock = rng.normal(0.0, g.range_bias_sigma_m, g.satellites)
    multipath = sensors.gauss_markov(t, g.range_multipath_sigma_m / np.sin(el),
                                     g.range_multipath_tau_s, rng, g.satellites)
    beta = (orbit_clock + iono)[None, :] + multipath
    nlos = np.zeros(g.satellites)
    if g.nlos_probability > 0.0:  # drawn last: without NLOS the draws are as they were
        reflected = ((el < np.radians(g.nlos_elevation_deg))
                     & (rng.uniform(size=g.satellites) < g.nlos_probability))
        nlos = np.where(reflected, rng.exponential(g.nlos_bias_m, g.satellites), 0.0)
        beta = beta + nlos[None, :]
    visible = ((constellation.antenna_elevation(los, dcm_nb) > np.radians(g.antenna_mask_deg))
               & ~constellation.terrain_blocked(ned, height_above_ground, los, sites,
                                                g.terrain_feature_radius_m,
                                                g.terrain_feature_height_m))
    used = constellation.tracked(t, visible, g.reacquire_s)
    geometry, dop = constellation.fix_geometry(los, constellation.elevation_weights(el), used)
    error = np.einsum("nik,nk->ni", geometry, beta)
    error[~(np.linalg.norm(dop, axis=1) <= g.pdop_mask)] = np.nan  # the receiver's PDOP mask
    return {"error_ned": error, "dop": dop,
            "hdop": np.hypot(dop[:, 0], dop[:, 1]), "vdop": dop[:, 2], "tracked": used,
            "range_bias": beta, "azimuth": az, "elevation": el, "nlos_bias": nlos}


def revealed_errors(ne: np.ndarray, t: np.ndarray, sites: np.ndarray, config: SimulatorConfig,
                    rng: np.random.Generator, *, satellites: dict | None = None
                    ) -> tuple[np.ndarray, np.ndarray, dict]:
    """Errors a flight reveals at antenna positions ``ne`` (N, 2, north/east m about the
    reference): (error (N, 3) NED m, factor (N,) by which the reported accuracy rises,
    parts). See :class:`~blends.config.SimGnssConfig`. ``satellites``: the output of
    :func:`satellite_errors` (``gnss.satellite_geometry``), which then replaces the
    dilution model; parts then hold "reported_v_factor", the vertical accuracy's factor."""
    g = config.gnss
    if satellites is None:
        dilution = np.exp(sensors.gauss_markov(t, g.geometry_log_sigma, g.geometry_tau_s,
                                               rng, 1))
        bias = sensors.random_constant(g.geometry_bias_sigma_m, rng)
        geometry = dilution * bias[None, :]
    else:
        dilution = satellites["hdop"][:, None]
        geometry = satellites["error_ned"]
    mp = np.zeros((t.size, 3))
    fade = np.zeros(t.size)
    if sites.size:
        d = ne[:, None, :] - sites[None, :, :]
        dist = np.linalg.norm(d, axis=-1)
        nearest = np.argmin(dist, axis=1)
        dn = d[np.arange(t.size), nearest]
        r = dist[np.arange(t.size), nearest]
        fade = np.exp(-0.5 * (r / g.multipath_radius_m) ** 2)
        away = dn / np.maximum(r, 1e-6)[:, None]
        burst = sensors.gauss_markov(t, g.multipath_sigma_m, g.multipath_tau_s, rng)
        mp[:, :2] = fade[:, None] * g.multipath_push_m * away
        mp += fade[:, None] * burst
    h_level = max(float(np.hypot(*g.multipath_sigma_m[:2])), g.multipath_push_m)
    burst_factor = np.sqrt(1.0 + (fade * h_level / g.reported_h_min_m) ** 2)
    factor = dilution[:, 0] * burst_factor
    parts = {"geometry_ned": geometry, "multipath_ned": mp, "dilution": dilution[:, 0],
             "multipath_fade": fade, "reported_factor": factor}
    if satellites is not None:
        parts.update(reported_v_factor=satellites["vdop"] * burst_factor,
                     **{f"satellite_{k}": v for k, v in satellites.items() if k != "error_ned"})
    return geometry + mp, factor, parts


# ----------------------------------------------------------------------------- IMU


def imu_errors(t: np.ndarray, model: ImuErrorModel, rng: np.random.Generator):
    """Bias and white-noise errors of the filter's IMU model at times t (relative).

    Returns (accel_error, gyro_error, accel_bias, gyro_bias), each (N, 3): biases are a
    random constant plus a Gauss-Markov process; the errors add white noise of the model's
    densities (per-sample sigma = density / sqrt(dt)).
    """
    ba = sensors.random_constant(model.accel_bias_constant_si, rng)
    bg = sensors.random_constant(model.gyro_bias_constant_si, rng)
    ba = ba + sensors.gauss_markov(t, model.accel_bias_gm_sigma_si, model.accel_bias_gm_tau_s,
                                   rng)
    bg = bg + sensors.gauss_markov(t, model.gyro_bias_gm_sigma_si, model.gyro_bias_gm_tau_s,
                                   rng)
    wa = sensors.white_from_density(t, model.accel_vrw_si, rng)
    wg = sensors.white_from_density(t, model.gyro_arw_si, rng)
    return ba + wa, bg + wg, ba, bg


def imu_times(duration: float, rate_hz: float, jitter_s: float, clip_s: float,
              rng: np.random.Generator) -> np.ndarray:
    """Sample instants over [0, duration]: regular at about ``rate_hz`` plus clipped
    Gaussian jitter (none on the two end samples, so the span is exact)."""
    n = int(round(duration * rate_hz)) + 1
    t = np.arange(n) * (duration / (n - 1))
    jit = np.clip(rng.normal(0.0, jitter_s, n), -clip_s, clip_s) if jitter_s > 0 else np.zeros(n)
    jit[0] = jit[-1] = 0.0
    return t + jit


def _vibration(t: np.ndarray, traj: Trajectory, config: SimulatorConfig,
               rng: np.random.Generator):
    """Rotor vibration (accel, gyro) at t, zero with the motors off."""
    c = config.imu
    on = sensors.smootherstep((t - traj.t_motors_on) / max(traj.t_liftoff - traj.t_motors_on,
                                                           1e-3))
    off = 1.0 - sensors.smootherstep((t - traj.t_touchdown)
                                     / max(traj.t_motors_off - traj.t_touchdown, 1e-3))
    env = on * off
    fly = sensors.smootherstep((t - traj.t_liftoff) / 1.0) * (
        1.0 - sensors.smootherstep((t - traj.t_touchdown) / 0.5))
    f_hover = c.rotor_hover_hz + c.rotor_hover_spread_hz * rng.standard_normal()
    thrust = np.sqrt(traj.specific_force_norm(t) / G0)
    drift = sensors.gauss_markov(t, c.rotor_drift_sigma_hz, c.rotor_drift_tau_s, rng, 1)[:, 0]
    freq = np.maximum(f_hover * (c.rotor_idle_ratio + (1.0 - c.rotor_idle_ratio) * fly) * thrust
                      + drift, 1.0)
    acc = sensors.rotor_vibration(t, env, freq, c.vib_accel_harmonic_rms_m_s2,
                                  c.vib_second_harmonic_ratio, rng)
    gyr = sensors.rotor_vibration(t, env, freq, c.vib_gyro_harmonic_rms_rad_s,
                                  c.vib_second_harmonic_ratio, rng)
    acc += env[:, None] * sensors.white(t.size, c.vib_accel_broadband_m_s2, rng)
    gyr += env[:, None] * sensors.white(t.size, c.vib_gyro_broadband_rad_s, rng)
    return acc, gyr, float(f_hover)


# ----------------------------------------------------------------------------- fixes


def _geodetic_with_error(traj: Trajectory, tau: np.ndarray, lever_b, err_ned: np.ndarray,
                         ref) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Geodetic position of the body point ``lever_b`` at tau, plus an error in NED about
    ``ref`` [m]."""
    st = traj.evaluate(tau)
    lat, lon, h = st.point(lever_b)
    ned = earth.geodetic_to_ned(lat, lon, h, ref) + err_ned
    return earth.ned_to_geodetic(ned, ref)


def _epochs_on_gnss_clock(t_start: float, shift: float, rate_hz: float, first: float,
                          last: float) -> np.ndarray:
    """Relative IMU-clock times of receiver epochs that fall on whole multiples of the
    epoch period on the GNSS clock (t_gnss = t_imu + shift), within [first, last]."""
    period = 1.0 / rate_hz
    base = t_start + shift
    k0 = math.ceil((base + first) / period)
    k1 = math.floor((base + last) / period)
    k = np.arange(k0, k1 + 1, dtype=np.float64)
    return k * period - base


def _gnss(traj: Trajectory, t_start: float, shift: float, duration: float, offset: np.ndarray,
          config: SimulatorConfig, rng: np.random.Generator, oracle: bool, ref,
          sites: np.ndarray | None = None):
    g = config.gnss
    latency = 0.0 if oracle else g.latency_s
    tau_m = _epochs_on_gnss_clock(t_start, shift, g.rate_hz, 0.05, duration - latency - 0.01)
    jitter = rng.normal(0.0, g.stamp_jitter_ms * 1e-3, tau_m.size)
    stamp = tau_m + (0.0 if oracle else latency + jitter)
    keep = (stamp > 0.0) & (stamp < duration)
    tau_m, stamp = tau_m[keep], stamp[keep]
    gm = sensors.gauss_markov(tau_m, g.gm_sigma_m, g.gm_tau_s, rng)
    wn = sensors.white(tau_m.size, g.white_sigma_m, rng)
    err = wn if oracle else offset[None, :] + gm + wn
    factor, extra = np.ones(tau_m.size), {}
    if g.revealing_errors and not oracle:
        st = traj.evaluate(tau_m)
        ned = earth.geodetic_to_ned(*st.point(g.lever_arm_m), ref)
        sites = np.zeros((0, 2)) if sites is None else sites
        sats = None
        if g.satellite_geometry:
            # the ground is where the antenna rests before take-off
            ground_d = earth.geodetic_to_ned(*traj.evaluate(np.zeros(1)).point(g.lever_arm_m),
                                             ref)[0, 2]
            sats = satellite_errors(ned, ground_d - ned[:, 2], st.dcm_nb, tau_m, sites, config,
                                    rng)
        rev, factor, extra = revealed_errors(ned[:, :2], tau_m, sites, config, rng,
                                             satellites=sats)
        err = err + rev
        if sats is not None:  # too few satellites or too weak a geometry: no fix
            fix = np.all(np.isfinite(err), axis=1)
            tau_m, stamp, err, gm, wn = (a[fix] for a in (tau_m, stamp, err, gm, wn))
            factor = factor[fix]
            per_satellite = ("satellite_azimuth", "satellite_elevation", "satellite_nlos_bias")
            extra = {k: v if k in per_satellite else v[fix] for k, v in extra.items()}
    lat, lon, h = _geodetic_with_error(traj, tau_m, g.lever_arm_m, err, ref)
    level = rng.uniform(g.reported_h_min_m, g.reported_h_max_m)
    wander = sensors.gauss_markov(stamp, g.reported_wander, g.reported_wander_tau_s, rng, 1)
    # MAVLink h_acc/v_acc are in mm
    uere = level * np.exp(wander[:, 0])
    h_acc = np.round(uere * factor, 3)
    if "reported_v_factor" in extra:  # UERE x VDOP
        v_acc = np.round(uere * extra["reported_v_factor"], 3)
    else:
        v_acc = np.round(h_acc * g.reported_v_ratio, 3)
    var = np.column_stack([h_acc**2, h_acc**2, v_acc**2])
    return (PositionFixes(t_start + stamp, lat, lon, h, var),
            {"tau_measured": tau_m, "error_ned": err, "gm_ned": gm, "white_ned": wn, **extra})


def _rtk(traj: Trajectory, t_start: float, shift: float, duration: float,
         config: SimulatorConfig, rng: np.random.Generator, ref):
    r = config.rtk
    tau = _epochs_on_gnss_clock(t_start, shift, r.rate_hz, 0.0, duration)
    tau = tau[tau > 2 * 1e-4]
    status = sensors.markov_status(tau, r.mean_fixed_s, r.mean_float_s, rng)
    fixed = status == 1
    sig = np.where(fixed[:, None], [r.sigma_fixed_h_m, r.sigma_fixed_h_m, r.sigma_fixed_v_m],
                   [r.sigma_float_h_m, r.sigma_float_h_m, r.sigma_float_v_m])
    err = sig * rng.standard_normal((tau.size, 3))
    lat, lon, h = _geodetic_with_error(traj, tau, r.lever_arm_m, err, ref)
    return PositionFixes(t_start + tau, lat, lon, h, sig**2, status)


def _truth(traj: Trajectory, tau: np.ndarray, t_start: float, ref) -> GroundTruth:
    st = traj.evaluate(tau)
    p = earth.geodetic_to_ned(st.lat, st.lon, st.h, ref)
    return GroundTruth(t_start + tau, p, dcm_to_quat(st.dcm_nb), st.v_n)


def _start_point(config: SimulatorConfig, zone: int, rng: np.random.Generator):
    """Take-off point (geodetic) and the zone centre relative to it (north, east) [m]."""
    c = config.campaign
    ref = reference(config)
    if not 1 <= zone <= len(c.zone_east_m):
        raise ValueError(f"zone {zone} outside 1..{len(c.zone_east_m)}")
    i = zone - 1
    centre_enu = np.array([c.zone_east_m[i], c.zone_north_m[i], c.zone_ground_up_m[i]])
    rho = 0.3 * config.trajectory.zone_radius_m * math.sqrt(rng.uniform())
    phi = rng.uniform(0.0, 2.0 * np.pi)
    start_enu = centre_enu + np.array([rho * math.sin(phi), rho * math.cos(phi), 0.0])
    lat, lon, h = earth.enu_to_geodetic(start_enu, ref)
    rel = centre_enu[:2] - start_enu[:2]
    return (float(lat), float(lon), float(h)), (float(rel[1]), float(rel[0]))


# ----------------------------------------------------------------------------- flights


def simulate_flight(plan: FlightPlan, config: SimulatorConfig | None, rng, *,
                    oracle: bool = False, gnss_offset_ned_m=None,
                    t_pximu_imugt: float | None = None, multipath_sites_ne=None) -> Flight:
    """One campaign flight in memory.

    ``rng``: a Generator or a seed. ``gnss_offset_ned_m``: the flight's constant GNSS
    offset (campaign + its zone's) in NED [m]; by default drawn by
    :func:`draw_gnss_offsets` from ``rng``. ``oracle``: no systematic GNSS terms (offsets,
    Gauss-Markov) and no latency or stamp jitter; white noise and lever arm stay.
    ``t_pximu_imugt``: the GNSS-minus-IMU clock offset (drawn when None).
    ``multipath_sites_ne``: (n, 2) terrain features of the flight's zone (north, east m
    about the reference) for ``gnss.revealing_errors``; drawn when None.

    The Flight's meta holds what the files cannot: the simulator settings that matter
    for the filter (``gnss_latency_s``, ``gnss_lever_arm_m``), the drawn offsets, the
    true IMU biases at the IMU samples (``truth_imu_bias``), and the GNSS error parts.
    """
    config = SimulatorConfig() if config is None else config
    rng = _rng(rng)
    ref = reference(config)
    if gnss_offset_ned_m is None:
        offs = draw_gnss_offsets(config, rng)
        offset = offs["campaign"] + offs["zones"][plan.zone - 1]
        if multipath_sites_ne is None and "multipath_sites" in offs:
            multipath_sites_ne = offs["multipath_sites"][plan.zone - 1]
    else:
        offset = np.asarray(gnss_offset_ned_m, dtype=float).reshape(3)
    cc = config.campaign
    shift = (rng.uniform(cc.t_pximu_imugt_min_s, cc.t_pximu_imugt_max_s)
             if t_pximu_imugt is None else float(t_pximu_imugt))
    shift = float(f"{shift:.6f}")  # time_info.yaml holds 6 decimals
    t_mag_gps = float(f"{shift + rng.uniform(0.007, cc.t_mag_gps_extra_max_s):.6f}")

    origin, centre_ne = _start_point(config, plan.zone, rng)
    traj = build_trajectory(plan.duration_s, plan.patterns, config.trajectory, origin, rng,
                            zone_centre_ne=centre_ne)

    ic = config.imu
    rate = rng.uniform(ic.rate_min_hz, ic.rate_max_hz)
    tau = imu_times(plan.duration_s, rate, ic.jitter_ms * 1e-3, ic.jitter_clip_ms * 1e-3, rng)
    st = traj.evaluate(tau)
    gyro, accel = st.imu()
    acc_err, gyr_err, ba, bg = imu_errors(tau, ic.error_model(), rng)
    vib_a, vib_g, f_rotor = _vibration(tau, traj, config, rng)
    imu = ImuData(plan.t_start + tau, gyro + gyr_err + vib_g, accel + acc_err + vib_a)

    if config.gnss.revealing_errors and multipath_sites_ne is None:
        multipath_sites_ne = multipath_sites(config, rng)[plan.zone - 1]
    gnss, parts = _gnss(traj, plan.t_start, shift, plan.duration_s, offset, config, rng,
                        oracle, ref, None if multipath_sites_ne is None
                        else np.asarray(multipath_sites_ne, dtype=float).reshape(-1, 2))
    rtk = _rtk(traj, plan.t_start, shift, plan.duration_s, config, rng, ref)
    period = 1.0 / config.rtk.truth_rate_hz
    first = rtk.t[0] - plan.t_start
    tau_truth = first + period * np.arange(int(math.floor((plan.duration_s - first) / period))
                                           + 1)
    truth = _truth(traj, tau_truth, plan.t_start, ref)
    rtk = rtk.select(rtk.t <= truth.t[-1])  # truth spans every RTK epoch

    meta = {
        "split": plan.split,
        "t_pximu_imugt": shift,
        "t_mag_gps": t_mag_gps,
        "oracle": bool(oracle),
        "patterns": list(plan.patterns),
        "imu_rate_hz": float((tau.size - 1) / plan.duration_s),
        "rotor_hover_hz": f_rotor,
        "gnss_latency_s": 0.0 if oracle else config.gnss.latency_s,
        "gnss_lever_arm_m": list(config.gnss.lever_arm_m),
        "rtk_lever_arm_m": list(config.rtk.lever_arm_m),
        "gnss_offset_ned_m": [0.0, 0.0, 0.0] if oracle else offset.tolist(),
        "events": {"motors_on": traj.t_motors_on, "liftoff": traj.t_liftoff,
                   "touchdown": traj.t_touchdown, "motors_off": traj.t_motors_off},
        "segments": [list(s) for s in traj.segments],
        "truth_imu_bias": {"t": imu.t, "accel": ba, "gyro": bg},
        "gnss_error_parts": parts,
        "trajectory": traj,  # in memory only: the exact trajectory, relative time
    }
    return Flight(name=plan.name, imu=imu, gnss=gnss, ref=ref, rtk=rtk, truth=truth,
                  zone=plan.zone, source="simulator", meta=meta)


_MOTIONS = {"mixed": ("circle", "figure8", "lawnmower")}


def consistent_flight(duration_s: float, filter_config: FilterConfig | None = None,
                      seed=0, *, motion: str = "figure8", gnss_rate_hz: float = 5.0,
                      lever_arm_m=None, gnss_sigma_m=None, imu_rate_hz: float = 200.0,
                      static_s: float = 5.0, initial_yaw_deg: float | None = None,
                      speed_m_s: float | None = None, altitude_m: float | None = None,
                      zone: int = 1, t_start: float = 0.0,
                      config: SimulatorConfig | None = None) -> Flight:
    """A flight whose errors follow exactly ``filter_config``'s own noise model.

    IMU: regular samples at ``imu_rate_hz`` (no jitter, no vibration); readings are the
    exact ones of the trajectory plus biases (random constant with the configured sigma
    plus first-order Gauss-Markov, exact discretization) and white noise of the
    configured densities (per-sample sigma = density / sqrt(dt)). GNSS: regular stamps at
    ``gnss_rate_hz`` from 1/rate on, zero latency; each fix is the truth antenna position
    (IMU position + R_nb ``lever_arm_m``, default the filter's) plus white noise of sigma
    ``gnss_sigma_m`` (N, E, D; default the filter's fixed sigmas, horizontal, horizontal,
    vertical), and the reported variance is exactly that noise variance. A filter is
    thus consistent with this flight if it uses these variances as they are
    (``gnss_noise="fixed"`` with the same sigmas, or ``"reported"`` with
    ``gnss_reported_scale=1``; sigmas above ``gnss_sigma_floor_m`` in both cases). RTK:
    8 Hz, status fixed, 1.4/1.0 cm white noise. Truth at every IMU sample.

    ``motion``: one of "circle", "figure8", "lawnmower", "waypoints", "hover", "mixed",
    or "+"-joined names. The flight starts with ``static_s`` at rest, then takes off.
    ``seed``: an int or a Generator. True biases are in ``meta["truth_imu_bias"]``.
    """
    fc = FilterConfig() if filter_config is None else filter_config
    rng = _rng(seed)
    config = SimulatorConfig() if config is None else config
    patterns = _MOTIONS.get(motion, tuple(motion.split("+")))
    for p in patterns:
        if p not in PATTERNS:
            raise ValueError(f"motion: unknown {p!r}; expected one of "
                             f"{', '.join(PATTERNS + tuple(_MOTIONS))} or '+'-joined names")
    lever = np.asarray(fc.lever_arm_m if lever_arm_m is None else lever_arm_m, dtype=float)
    if gnss_sigma_m is None:
        sigma = np.array([fc.gnss_sigma_horizontal_m, fc.gnss_sigma_horizontal_m,
                          fc.gnss_sigma_vertical_m])
    else:
        sigma = np.broadcast_to(np.asarray(gnss_sigma_m, dtype=float), (3,)).copy()
    if np.any(sigma <= 0):
        raise ValueError("gnss_sigma_m: sigmas must be positive")
    ref = reference(config)
    tcfg = dataclasses.replace(config.trajectory, static_s=float(static_s))
    origin, centre_ne = _start_point(config, zone, rng)
    traj = build_trajectory(duration_s, patterns, tcfg, origin, rng, zone_centre_ne=centre_ne,
                            initial_yaw=None if initial_yaw_deg is None
                            else initial_yaw_deg * DEG,
                            speed_m_s=speed_m_s, altitude_m=altitude_m)
    tau = imu_times(duration_s, imu_rate_hz, 0.0, 0.0, rng)
    st = traj.evaluate(tau)
    gyro, accel = st.imu()
    acc_err, gyr_err, ba, bg = imu_errors(tau, fc.imu, rng)
    imu = ImuData(t_start + tau, gyro + gyr_err, accel + acc_err)

    tau_g = np.arange(1, int(math.floor(duration_s * gnss_rate_hz + 1e-9)) + 1) / gnss_rate_hz
    tau_g = tau_g[tau_g <= duration_s]
    err = sigma[None, :] * rng.standard_normal((tau_g.size, 3))
    lat, lon, h = _geodetic_with_error(traj, tau_g, lever, err, ref)
    gnss = PositionFixes(t_start + tau_g, lat, lon, h, np.tile(sigma**2, (tau_g.size, 1)))

    tau_r = np.arange(1, int(math.floor(duration_s * 8.0)) + 1) / 8.0
    tau_r = tau_r[tau_r <= duration_s]
    sig_r = np.array([0.014, 0.014, 0.010])
    lat_r, lon_r, h_r = _geodetic_with_error(
        traj, tau_r, (0.0, 0.0, 0.0), sig_r * rng.standard_normal((tau_r.size, 3)), ref)
    rtk = PositionFixes(t_start + tau_r, lat_r, lon_r, h_r, np.tile(sig_r**2, (tau_r.size, 1)),
                        np.ones(tau_r.size, dtype=np.int64))
    p = earth.geodetic_to_ned(st.lat, st.lon, st.h, ref)
    truth = GroundTruth(imu.t, p, dcm_to_quat(st.dcm_nb), st.v_n)
    meta = {
        "split": "train",
        "consistent": True,
        "patterns": list(patterns),
        "imu_rate_hz": float(imu_rate_hz),
        "gnss_latency_s": 0.0,
        "gnss_lever_arm_m": lever.tolist(),
        "gnss_sigma_m": sigma.tolist(),
        "events": {"motors_on": traj.t_motors_on, "liftoff": traj.t_liftoff,
                   "touchdown": traj.t_touchdown, "motors_off": traj.t_motors_off},
        "segments": [list(s) for s in traj.segments],
        "truth_imu_bias": {"t": imu.t, "accel": ba, "gyro": bg},
        "gnss_error_ned": err,
        "trajectory": traj,
    }
    return Flight(name=f"consistent_{motion}", imu=imu, gnss=gnss, ref=ref, rtk=rtk,
                  truth=truth, zone=zone, source="simulator:consistent", meta=meta)


# ----------------------------------------------------------------------------- campaign

CAMPAIGN_FILE = "campaign.json"


def _config_of(config) -> SimulatorConfig:
    if config is None:
        return SimulatorConfig()
    if isinstance(config, SimulatorConfig):
        return config
    sim = getattr(config, "simulator", None)
    if isinstance(sim, SimulatorConfig):
        return sim
    raise TypeError(f"config: expected a SimulatorConfig or a Config, got {type(config).__name__}")


def _seed_sequence(seed: int, *key: int) -> np.random.SeedSequence:
    return np.random.SeedSequence(int(seed), spawn_key=key)


def campaign_plans(config=None, *, seed: int | None = None, quick: bool = False,
                   flights=None) -> list[FlightPlan]:
    """The campaign's flight plans in table order (``quick``: the short campaign).

    ``flights``: names (a list, or a comma-separated string) selecting a subset of the
    table; a flight gets the same plan and data whatever subset is asked for. Start times
    are Unix seconds, one flight per ``flight_spacing_s`` with a random delay.
    """
    cfg = _config_of(config)
    cc = cfg.campaign
    seed = cfg.seed if seed is None else int(seed)
    rng = np.random.default_rng(_seed_sequence(seed, 0, 1))
    delays = rng.uniform(0.0, 0.25 * cc.flight_spacing_s, len(cc.flight_names))
    table = {name: i for i, name in enumerate(cc.flight_names)}
    if quick:
        chosen = list(cc.quick_flights)
        durations = dict(zip(cc.quick_flights, cc.quick_durations_s, strict=True))
    else:
        chosen = list(cc.flight_names)
        durations = dict(zip(cc.flight_names, cc.flight_durations_s, strict=True))
    if flights is not None:
        wanted = [f.strip() for f in flights.split(",")] if isinstance(flights, str) else list(
            flights)
        wanted = [w for w in wanted if w]
        unknown = [w for w in wanted if w not in chosen]
        if unknown or not wanted:
            raise ValueError(f"flights: unknown flight {unknown[0]!r}; expected names among "
                             f"{', '.join(chosen)}" if unknown else "flights: no names given")
        chosen = [c for c in chosen if c in set(wanted)]
    plans = []
    for name in chosen:
        i = table[name]
        plans.append(FlightPlan(
            name=name, zone=cc.flight_zones[i], duration_s=float(durations[name]),
            patterns=tuple(cc.flight_patterns[i].split("+")), split=cc.flight_splits[i],
            t_start=float(cc.start_unix_s + i * cc.flight_spacing_s + delays[i])))
    return plans


def _file_truth(flight: Flight) -> Flight:
    """The flight as the files hold it: truth attitude relative to the ENU (here NED)
    frame at the reference point, as INSANE defines it, instead of the local level. The
    velocity (not a file column; the writer derives the RTK velocity columns from it)
    stays in the local level, as a receiver reports it."""
    tr = flight.truth
    lat, lon, _ = earth.ned_to_geodetic(tr.p_ned, flight.ref)
    r_n0e = earth.dcm_ecef_to_ned(flight.ref[0], flight.ref[1])
    r_ne = earth.dcm_ecef_to_ned(lat, lon)
    dcm = r_n0e[None] @ np.swapaxes(r_ne, -1, -2) @ quat_to_dcm(tr.q_nb)
    truth = GroundTruth(tr.t, tr.p_ned, dcm_to_quat(dcm), tr.v_ned)
    return dataclasses.replace(flight, truth=truth)


def simulate_campaign(out_dir, config=None, seed: int | None = None, flights=None,
                      oracle: bool = False, quick: bool = False, progress=None,
                      overwrite: bool = False) -> dict:
    """Simulate the campaign and write it as INSANE run folders plus ``campaign.json``.

    ``config``: a SimulatorConfig or a Config (its ``simulator`` section); ``seed``
    overrides ``config.seed``; ``flights`` selects a subset by name (list or
    comma-separated); ``oracle`` drops the systematic GNSS terms and latency; ``quick``
    flies the short campaign. ``progress(done, total, name)`` is called before each
    flight (done = flights finished so far) and once at the end with done == total.
    Existing run folders are replaced only with ``overwrite``. The same seed and
    arguments give the same bytes. Returns the manifest written to campaign.json.
    """
    from blends.config import to_dict
    from blends.data.insane import write_insane

    cfg = _config_of(config)
    seed = cfg.seed if seed is None else int(seed)
    plans = campaign_plans(cfg, seed=seed, quick=quick, flights=flights)
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"{out}: exists and is not a folder")
    clash = [p.name for p in plans if (out / p.name).exists()]
    if clash and not overwrite:
        raise FileExistsError(errno.EEXIST, "run folder exists (overwrite=True replaces the run "
                              "folders)", str(out / clash[0]))
    offsets = draw_gnss_offsets(cfg, np.random.default_rng(_seed_sequence(seed, 0, 0)))
    table = {name: i for i, name in enumerate(cfg.campaign.flight_names)}
    out.mkdir(parents=True, exist_ok=True)
    entries = []
    for k, plan in enumerate(plans):
        if progress is not None:
            progress(k, len(plans), plan.name)
        rng = np.random.default_rng(_seed_sequence(seed, 1, table[plan.name]))
        offset = offsets["campaign"] + offsets["zones"][plan.zone - 1]
        sites = offsets["multipath_sites"][plan.zone - 1] if "multipath_sites" in offsets else None
        flight = simulate_flight(plan, cfg, rng, oracle=oracle, gnss_offset_ned_m=offset,
                                 multipath_sites_ne=sites)
        write_insane(_file_truth(flight), out / plan.name, overwrite=overwrite)
        entries.append({"name": plan.name, "zone": plan.zone, "split": plan.split,
                        "duration_s": round(flight.duration_s, 6)})
    zones = sorted({p.zone for p in plans})
    manifest = {
        "flights": entries,
        "seed": seed,
        "oracle": bool(oracle),
        "quick": bool(quick),
        "config": to_dict(dataclasses.replace(cfg, seed=seed)),
        "truth_gnss_offsets": {
            "frame": "NED about the campaign reference, metres; GNSS minus truth antenna",
            "applied": not oracle,
            "campaign_ned_m": [round(float(v), 6) for v in offsets["campaign"]],
            "zones_ned_m": {str(z): [round(float(v), 6) for v in offsets["zones"][z - 1]]
                            for z in zones},
            "total_ned_m": {str(z): [round(float(v), 6) for v in
                                     offsets["campaign"] + offsets["zones"][z - 1]]
                            for z in zones},
            **({"multipath_sites_ne_m": {str(z): np.round(offsets["multipath_sites"][z - 1],
                                                          3).tolist() for z in zones}}
               if "multipath_sites" in offsets else {}),
        },
    }
    text = json.dumps(manifest, indent=2) + "\n"
    tmp = out / (CAMPAIGN_FILE + ".tmp")
    tmp.write_text(text, encoding="ascii")
    os.replace(tmp, out / CAMPAIGN_FILE)
    if progress is not None:
        progress(len(plans), len(plans), "")
    return json.loads(text)


__all__ = ["FlightPlan", "simulate_flight", "consistent_flight", "simulate_campaign",
           "campaign_plans", "draw_gnss_offsets", "imu_errors", "imu_times", "reference",
           "multipath_sites", "revealed_errors", "satellite_errors",
           "CAMPAIGN_FILE"]
