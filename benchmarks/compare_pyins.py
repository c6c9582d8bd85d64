#!/usr/bin/env python
"""The same flight through pyins's feedback filter and the BLENDS forward EKF, side by side.

    pip install python-ins==1.0.1        # the optional "bench" extra
    python benchmarks/compare_pyins.py                  # one hour (pyins takes minutes)
    python benchmarks/compare_pyins.py --duration 300   # quicker

Flight: the project's simulator's ``consistent_flight`` ("mixed" motion, 200 Hz IMU, 5 Hz
GNSS with isotropic 1.5 m white noise, several outages), whose errors follow the BLENDS
IMU error model exactly. Matched settings, on one core:

* IMU noise: the same ARW and VRW densities. Biases: both model a random constant plus
  a random walk (BLENDS's default ``bias_error_model``); pyins gets the initial bias
  sigmas of the BLENDS filter and the walk of the Gauss-Markov driving noise,
  sqrt(2 sigma^2 / tau), that BLENDS uses.
* GNSS: R = (1.5 m)^2 I in both (pyins supports only an isotropic position sigma); both
  see the same fixes, outages withheld.
* Initial state: both start from the BLENDS alignment (roll and pitch from the leading
  rest, position from the first fixes, zero velocity, gyro bias from the rest mean) with
  the heading given as the true heading plus a 3 degree error and the same initial
  sigmas. pyins gets the readings corrected by that initial bias estimate.
* Covariance: pyins at ``--pyins-step`` (its ``time_step``, default 0.1 s = 10 Hz, what
  it supports); BLENDS at its default rate and at the same 10 Hz.

Accuracy: position (3D RMS and inside the outages) and attitude (RMS of the rotation
angle between estimate and truth; heading alone) against the truth at the BLENDS record
epochs, pyins's trajectory interpolated there. Wall time: the filter call itself
(pyins's IMU-to-increment conversion and DataFrame set-up reported separately), from
one run of each.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # one core, before numpy is imported

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import resource  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from blends.config import DEG, FilterConfig  # noqa: E402
from blends.data.simulator import consistent_flight  # noqa: E402
from blends.navigation import earth, rotation  # noqa: E402
from blends.navigation.filters import forward_filter  # noqa: E402
from blends.navigation.state import boxplus  # noqa: E402

GNSS_SIGMA_M = 1.5
HEADING_ERROR_DEG = 3.0
HOUR_OUTAGES = ((600.0, 10.0), (1500.0, 30.0), (2400.0, 60.0), (3000.0, 120.0))


def outages_for(duration: float) -> list[tuple[float, float]]:
    scale = min(1.0, duration / 3600.0)
    return [(s * scale, d * scale) for s, d in HOUR_OUTAGES]


def truth_at(flight, t):
    """Truth position (NED about flight.ref) and R_nb at times t (attitude: nearest sample)."""
    tr = flight.truth
    p = np.column_stack([np.interp(t, tr.t, tr.p_ned[:, j]) for j in range(3)])
    idx = np.clip(np.searchsorted(tr.t, t), 0, tr.t.size - 1)
    prev = np.clip(idx - 1, 0, tr.t.size - 1)
    idx = np.where(np.abs(tr.t[prev] - t) < np.abs(tr.t[idx] - t), prev, idx)
    return p, rotation.quat_to_dcm(tr.q_nb[idx])


def errors(flight, t, lat, lon, alt, dcm_nb, outages) -> dict:
    p_true, dcm_true = truth_at(flight, t)
    p = earth.geodetic_to_ned(lat, lon, alt, flight.ref)
    e2 = ((p - p_true) ** 2).sum(axis=1)
    rel = dcm_nb @ np.swapaxes(dcm_true, 1, 2)
    ang = np.linalg.norm(rotation.so3_log(rel), axis=1)
    _, _, yaw = rotation.dcm_to_euler(dcm_nb)
    _, _, yaw_t = rotation.dcm_to_euler(dcm_true)
    dyaw = np.angle(np.exp(1j * (yaw - yaw_t)))
    inside = np.zeros(t.size, dtype=bool)
    for a, b in outages:
        inside |= (t >= a) & (t < b)
    after = t > t[0] + 60.0  # attitude once the heading has converged
    return {"pos_3d_rms_m": float(np.sqrt(e2.mean())),
            "pos_3d_outage_rms_m": float(np.sqrt(e2[inside].mean())) if inside.any()
            else float("nan"),
            "att_rms_deg": float(np.sqrt((ang[after] ** 2).mean()) / DEG),
            "heading_rms_deg": float(np.sqrt((dyaw[after] ** 2).mean()) / DEG)}


def run_blends(flight, config, outages):
    start = time.perf_counter()
    res = forward_filter(flight.imu, flight.gnss, config, outages)
    seconds = time.perf_counter() - start
    rec = res.records
    x = boxplus(rec.x_post, rec.dx_post)
    err = errors(flight, rec.t, x[:, 0], x[:, 1], x[:, 2], rotation.quat_to_dcm(x[:, 6:10]),
                 outages)
    return res, seconds, err


def run_pyins(flight, config, alignment, outages, time_step, epochs):
    import pandas as pd
    from pyins import filters, inertial_sensor, measurements, strapdown

    t_setup = time.perf_counter()
    imu = flight.imu
    x0, sigma0 = alignment.x0, alignment.sigma0
    # The BLENDS initial bias estimate, applied to the readings (pyins starts at zero).
    gyro = imu.gyro - x0[13:16]
    accel = imu.accel - x0[10:13]
    frame = pd.DataFrame(np.hstack([gyro, accel]), index=imu.t,
                         columns=["gyro_x", "gyro_y", "gyro_z", "accel_x", "accel_y",
                                  "accel_z"])
    increments = strapdown.compute_increments_from_imu(frame, "rate")
    roll, pitch, yaw = rotation.dcm_to_euler(rotation.quat_to_dcm(x0[6:10]))
    pva = pd.Series([np.degrees(x0[0]), np.degrees(x0[1]), x0[2], x0[3], x0[4], x0[5],
                     np.degrees(roll), np.degrees(pitch), np.degrees(yaw)],
                    index=["lat", "lon", "alt", "VN", "VE", "VD", "roll", "pitch", "heading"],
                    name=float(imu.t[0]))
    m = config.imu
    gyro_model = inertial_sensor.EstimationModel(
        bias_sd=sigma0[12:15], noise=m.gyro_arw_si,
        bias_walk=np.sqrt(2.0 * m.gyro_bias_gm_sigma_si**2 / m.gyro_bias_gm_tau_s))
    accel_model = inertial_sensor.EstimationModel(
        bias_sd=sigma0[9:12], noise=m.accel_vrw_si,
        bias_walk=np.sqrt(2.0 * m.accel_bias_gm_sigma_si**2 / m.accel_bias_gm_tau_s))
    g = flight.gnss
    keep = np.ones(g.t.size, dtype=bool)
    for a, b in outages:
        keep &= ~((g.t >= a) & (g.t < b))
    gnss = pd.DataFrame({"lat": np.degrees(g.lat[keep]), "lon": np.degrees(g.lon[keep]),
                         "alt": g.alt[keep]}, index=g.t[keep])
    position = measurements.Position(gnss, GNSS_SIGMA_M)
    setup_s = time.perf_counter() - t_setup

    start = time.perf_counter()
    result = filters.run_feedback_filter(
        pva, float(sigma0[0]), float(sigma0[3]), float(np.degrees(sigma0[6])),
        float(np.degrees(sigma0[8])), increments, gyro_model, accel_model,
        measurements=[position], time_step=time_step)
    seconds = time.perf_counter() - start

    traj = result.trajectory
    traj = traj[~traj.index.duplicated(keep="last")]
    tt = np.asarray(traj.index, dtype=float)
    lat = np.radians(np.interp(epochs, tt, traj["lat"].to_numpy()))
    lon = np.radians(np.interp(epochs, tt, traj["lon"].to_numpy()))
    alt = np.interp(epochs, tt, traj["alt"].to_numpy())
    idx = np.clip(np.searchsorted(tt, epochs), 0, tt.size - 1)
    dcm = rotation.euler_to_dcm(np.radians(traj["roll"].to_numpy()[idx]),
                                np.radians(traj["pitch"].to_numpy()[idx]),
                                np.radians(traj["heading"].to_numpy()[idx]))
    return seconds, setup_s, errors(flight, epochs, lat, lon, alt, dcm, outages)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--duration", type=float, default=3600.0, help="flight length [s]")
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--pyins-step", type=float, default=0.1,
                   help="pyins covariance time_step [s]")
    args = p.parse_args()
    try:
        import pyins
    except ImportError:
        raise SystemExit("pyins is not installed: pip install python-ins==1.0.1 (the 'bench' "
                         "extra)") from None

    base = FilterConfig()
    # consistent_flight's fixes have no latency (the default filter assumes PX4's 0.11 s).
    config = dataclasses.replace(base, gnss_noise="fixed", gnss_sigma_horizontal_m=GNSS_SIGMA_M,
                                 gnss_sigma_vertical_m=GNSS_SIGMA_M, gnss_latency_s=0.0)
    t0 = time.perf_counter()
    flight = consistent_flight(args.duration, config, seed=args.seed, motion="mixed",
                               gnss_sigma_m=GNSS_SIGMA_M)
    sim_s = time.perf_counter() - t0
    outages = [(flight.t0 + s, flight.t0 + s + d) for s, d in outages_for(args.duration)]
    yaw_true = rotation.dcm_to_euler(rotation.quat_to_dcm(flight.truth.q_nb[0]))[2]
    config = dataclasses.replace(config, initial_heading_deg=float(np.degrees(yaw_true))
                                 + HEADING_ERROR_DEG, initial_sigma_heading_deg=5.0)
    config10 = dataclasses.replace(config, covariance_rate_hz=1.0 / args.pyins_step)

    run_blends(flight, config, outages)  # compiled code loaded, not timed
    res, ours_s, ours_err = run_blends(flight, config, outages)
    _, ours10_s, ours10_err = run_blends(flight, config10, outages)
    rss_ours = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"running pyins {pyins.__version__} on {args.duration:.0f} s ...", flush=True)
    py_s, py_setup_s, py_err = run_pyins(flight, config, res.alignment, outages,
                                         args.pyins_step, res.records.t)
    rss_all = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024

    n = flight.imu.t.size
    dur = flight.duration_s
    print(f"flight: consistent_flight 'mixed', {dur:.0f} s, {n} IMU samples (200 Hz), "
          f"{len(flight.gnss)} GNSS fixes (5 Hz, sigma {GNSS_SIGMA_M} m), outages "
          + ", ".join(f"{s:g}:{d:g}" for s, d in outages_for(args.duration))
          + f" (simulated in {sim_s:.1f} s)")
    print(f"{'filter':<34}{'wall s':>9}{'x real':>9}{'us/sample':>11}{'pos 3D m':>10}"
          f"{'outage m':>10}{'att deg':>9}{'hdg deg':>9}")
    rows = ((f"BLENDS EKF (cov {config.covariance_rate_hz:g} Hz)", ours_s, ours_err),
            (f"BLENDS EKF (cov {config10.covariance_rate_hz:g} Hz)", ours10_s, ours10_err),
            (f"pyins feedback (cov {1 / args.pyins_step:g} Hz)", py_s, py_err))
    for name, s, e in rows:
        print(f"{name:<34}{s:>9.2f}{dur / s:>8.0f}x{s / n * 1e6:>11.2f}{e['pos_3d_rms_m']:>10.3f}"
              f"{e['pos_3d_outage_rms_m']:>10.3f}{e['att_rms_deg']:>9.3f}"
              f"{e['heading_rms_deg']:>9.3f}")
    print(f"pyins set-up (increments, DataFrames) {py_setup_s:.2f} s, not in its wall time")
    print(f"speed ratio (pyins / BLENDS, one run): {py_s / ours_s:.0f}x at the BLENDS default "
          f"rate, {py_s / ours10_s:.0f}x at equal covariance rate")
    worse = [k for k in ("pos_3d_rms_m", "pos_3d_outage_rms_m", "att_rms_deg")
             if ours_err[k] > py_err[k] * 1.05]
    print("accuracy: BLENDS " + ("no worse than pyins (within 5 %) on position, outage "
                                 "position and attitude" if not worse
                                 else "worse than pyins on " + ", ".join(worse)))
    print(f"peak RSS: {rss_ours:.0f} MiB after BLENDS, {rss_all:.0f} MiB after pyins "
          "(ru_maxrss, the simulator included)")
    print(f"BLENDS fixes rejected {res.records.n_rejected} of {int(res.records.has_fix.sum())}")


if __name__ == "__main__":
    main()
