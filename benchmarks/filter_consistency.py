"""Forward-filter figures: Monte Carlo consistency, mechanization drift, cost per sample.

    python benchmarks/filter_consistency.py [--runs 20]

Prints (1) the mean NEES of the 15 states, the normalized innovation squared and the
final bias z-scores over seeded flights that follow the filter's own noise model;
(2) the horizontal drift of error-free mechanization at rest for one hour at 30.6 deg
and along a synthesized 10-minute 3-D trajectory at 200 Hz; (3) the wall time of the
forward filter per IMU sample (median of repeats, compiled).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from scipy.stats import chi2

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "navigation"))

from motion import synthesize, truth_states  # noqa: E402  (test helpers: exact IMU, truth)

from blends.config import FilterConfig  # noqa: E402
from blends.data.simulator import consistent_flight  # noqa: E402
from blends.navigation import earth, rotation  # noqa: E402
from blends.navigation.filters import forward_filter  # noqa: E402
from blends.navigation.mechanization import imu_from_trajectory, integrate  # noqa: E402
from blends.navigation.state import boxminus, boxplus, make_state  # noqa: E402

CONFIG = FilterConfig(gnss_noise="fixed", gnss_sigma_horizontal_m=0.5, gnss_sigma_vertical_m=1.0,
                      gnss_latency_s=0.0)


def monte_carlo(runs: int) -> None:
    nees, nis, z = [], [], []
    for seed in range(runs):
        flight = consistent_flight(150.0, CONFIG, 1000 + seed, motion="mixed")
        t0 = flight.t0
        r = forward_filter(flight.imu, flight.gnss, CONFIG,
                           outages=((t0 + 80.0, t0 + 90.0),)).records
        e = boxminus(truth_states(flight, r.t), boxplus(r.x_post, r.dx_post))
        m = r.t > t0 + 30.0
        nees.append(np.mean(np.einsum("ki,kij,kj->k", e[m], np.linalg.inv(r.P_post[m]), e[m])))
        used = r.has_fix & ~r.rejected & m
        nis.append(np.mean(np.einsum("ki,kij,kj->k", r.innovation[used],
                                     np.linalg.inv(r.S[used]), r.innovation[used])) / 3.0)
        z.append(np.abs(e[-1, 9:]) / np.sqrt(np.diag(r.P_post[-1])[9:]))
    lo, hi = chi2.ppf([0.025, 0.975], 15 * runs) / runs
    z = np.concatenate(z)
    print(f"Monte Carlo, {runs} flights of 150 s (10 s outage), filter's own noise model:")
    print(f"  mean NEES (15 states) {np.mean(nees):.2f}  (95 % band for the mean "
          f"[{lo:.2f}, {hi:.2f}]; per flight {np.round(nees, 1).tolist()})")
    print(f"  RMS normalized innovation {np.sqrt(np.mean(nis)):.3f}")
    print(f"  final bias errors within 3 sigma: {np.mean(z < 3) * 100:.1f} % of "
          f"{z.size}; max {z.max():.2f} sigma")


def drift() -> None:
    lat, lon, h = np.radians(30.6), np.radians(34.87), 50.0
    dcm = rotation.euler_to_dcm(0.02, -0.03, 1.1)
    gyro, accel = imu_from_trajectory(lat, lon, h, np.zeros(3), np.zeros(3), dcm, np.zeros(3))
    n = 3600 * 200 + 1
    t = np.arange(n) / 200.0
    x0 = make_state(lat, lon, h, np.zeros(3), rotation.dcm_to_quat(dcm))
    xs = integrate(x0, t, np.tile(gyro, (n, 1)), np.tile(accel, (n, 1)))
    ned = earth.geodetic_to_ned(xs[-1, 0], xs[-1, 1], xs[-1, 2], (lat, lon, h))
    print(f"Static 1 h at 30.6 deg, error-free IMU: horizontal drift "
          f"{np.hypot(ned[0], ned[1]):.2e} m, vertical {abs(ned[2]):.2e} m")
    rng = np.random.default_rng(7)
    t = np.cumsum(np.r_[0.0, 0.005 + rng.uniform(-4e-4, 4e-4, 600 * 200)])
    x0, gyro, accel, (la, lo, hh, v_n, dcm) = synthesize(t)
    xs = integrate(x0, t, gyro, accel)
    err = earth.geodetic_to_ned(xs[-1, 0], xs[-1, 1], xs[-1, 2], (la[-1], lo[-1], hh[-1]))
    print(f"Synthesized 3-D trajectory, 10 min at ~200 Hz (jittered), error-free IMU: "
          f"position error {np.linalg.norm(err):.3f} m")


def cost_per_sample() -> None:
    flight = consistent_flight(300.0, CONFIG, 5, motion="mixed")
    forward_filter(flight.imu, flight.gnss, CONFIG)  # compile or load the cache
    times = []
    for _ in range(5):
        start = time.perf_counter()
        forward_filter(flight.imu, flight.gnss, CONFIG)
        times.append(time.perf_counter() - start)
    med = float(np.median(times))
    n = len(flight.imu)
    print(f"Forward filter (alignment with heading bank included), 300 s at 200 Hz: "
          f"median {med * 1e3:.1f} ms = {med / n * 1e6:.2f} us per IMU sample, "
          f"{flight.duration_s / med:.0f}x real time")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=20)
    args = parser.parse_args()
    monte_carlo(args.runs)
    drift()
    cost_per_sample()


if __name__ == "__main__":
    main()
