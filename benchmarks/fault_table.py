"""Faults of real logs, and sensors unlike the simulator's, through ``blends filter``.

    python benchmarks/fault_table.py [--seeds 3] [--faults "imu drop 5 s,..."] [--duration 60]

Per fault and seed: the exit code, the 3-D RMS error of the EKF and of the TFS over the
whole trajectory written against the truth, as a ratio to the 3-D RMS error of the
unfaulted fixes in the same span (pass: at most 1.25 with exit 0; a refusal is exit 2
or 3), the same errors in metres once the unfaulted fixes' mean error over the span is
taken off (a flight's fixes share a slowly varying offset that every method inherits
and that dominates the ratios; what remains is the navigation's own error), the resets,
the forward/backward separation (the largest fraction of the epochs with a fix, over the
three axes, where the two filters' positions differ by more than 3 sigma; about 0.3 % for
consistent filters) and the verdict's first reason. The flights are the simulator's
figure-8 of ``--duration`` seconds (default 60) with its default sensors (the faults of
tests/test_cli_scenarios.py and :mod:`blends.data.faults`), or, for the sensor kinds,
with one simulator setting changed (IMU and GNSS rates, IMU noise, turn-on biases,
speed, latency, receiver noise).
Prints a Markdown table.
``--adaptive-gnss-noise`` runs with ``filter.adaptive_gnss_noise`` on.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
from pathlib import Path

import numpy as np
from click.testing import CliRunner

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from test_cli_scenarios import error_ratio  # noqa: E402  (the tests' own yardstick)

from blends.cli import cli  # noqa: E402
from blends.config import SimulatorConfig  # noqa: E402
from blends.data import faults  # noqa: E402
from blends.data.insane import write_insane  # noqa: E402
from blends.data.simulator import FlightPlan, simulate_flight  # noqa: E402
from blends.evaluation.trajectory_io import read_trajectory_csv  # noqa: E402

FAULTS = {
    "clean": lambda f: f,
    "imu drop 1 s": lambda f: faults.imu_drop(f, 1.0, start_s=35.0),
    "imu drop 5 s": lambda f: faults.imu_drop(f, 5.0, start_s=35.0),
    "imu drop 5 s at 20 s": lambda f: faults.imu_drop(f, 5.0, start_s=20.0),
    "imu drop 30 s": lambda f: faults.imu_drop(f, 30.0, start_s=15.0),
    "gyro glitch 90 deg": lambda f: faults.gyro_glitch(f, 25.0, 90.0),
    "accel in g": lambda f: faults.accel_units(f, "g"),
    "gyro in deg/s": faults.gyro_units,
    "z flipped": faults.flip_z,
    "IMU time in us": lambda f: faults.imu_time_units(f, "us"),
    "GNSS clock +1000 s": lambda f: faults.gnss_clock_offset(f, 1000.0),
    "GNSS clock +3 s": lambda f: faults.gnss_clock_offset(f, 3.0),
    "GNSS clock +1 s": lambda f: faults.gnss_clock_offset(f, 1.0),
    "GNSS clock -1 s": lambda f: faults.gnss_clock_offset(f, -1.0),
    # GPS time against UTC: the leap seconds since 1980.
    "GNSS clock +18 s": lambda f: faults.gnss_clock_offset(f, 18.0),
    "GNSS clock -18 s": lambda f: faults.gnss_clock_offset(f, -18.0),
    # The way real sensors and logs differ from the simulator's defaults.
    "starts in flight + gyro bias 2900 deg/h + vibration 2 m/s^2": lambda f, rng: (
        faults.white_vibration(faults.gyro_bias(faults.cut_start(
            f, f.t0 + f.meta["events"]["liftoff"] + 15.0), 2900.0, rng), 2.0, 0.04, rng)),
    "gyro bias 2900 deg/h": lambda f, rng: faults.gyro_bias(f, 2900.0, rng),
    "IMU stamp jitter 2 ms": lambda f, rng: faults.imu_stamp_jitter(f, 2e-3, rng),
    "GNSS cold start 25 m (reported)": lambda f, rng: faults.gnss_cold_start(f, 25.0, rng),
    "GNSS cold start 25 m (unreported)": lambda f, rng: faults.gnss_cold_start(
        f, 25.0, rng, reported=False),
    "GNSS altitude steps +6/-9 m": lambda f: faults.gnss_altitude_steps(f, ((20.0, 6.0),
                                                                            (40.0, -9.0))),
    "40 % of fixes dropped": lambda f, rng: faults.drop_fixes(f, 0.4, rng),
}


def _sim(**groups) -> SimulatorConfig:
    base = SimulatorConfig()
    return dataclasses.replace(base, **{g: dataclasses.replace(getattr(base, g), **changes)
                                        for g, changes in groups.items()})


# Sensor kinds: one simulator setting changed, no fault.
KINDS = {
    "IMU 100 Hz": _sim(imu={"rate_min_hz": 98.0, "rate_max_hz": 100.0}),
    "IMU 400 Hz": _sim(imu={"rate_min_hz": 395.0, "rate_max_hz": 400.0}),
    "GNSS 1 Hz": _sim(gnss={"rate_hz": 1.0}),
    "GNSS 10 Hz": _sim(gnss={"rate_hz": 10.0}),
    "IMU noise x10": _sim(imu={"gyro_arw_deg_rt_h": 4.0, "accel_vrw_m_s_rt_h": 0.6}),
    "accelerometer bias 50 mg": _sim(imu={"accel_bias_constant_mg": 50.0}),
    "fast 10-15 m/s": _sim(trajectory={"speed_min_m_s": 10.0, "speed_max_m_s": 15.0,
                                        "lateral_accel_max_m_s2": 6.0}),
    "GNSS latency 0.3 s": _sim(gnss={"latency_s": 0.3}),
    "fast 10-15 m/s + GNSS latency 0.5 s": _sim(
        trajectory={"speed_min_m_s": 10.0, "speed_max_m_s": 15.0,
                    "lateral_accel_max_m_s2": 6.0}, gnss={"latency_s": 0.5}),
    "receiver noise 2 m": _sim(gnss={"white_sigma_m": (2.0, 2.0, 3.0)}),
}


def own_error_m(flight, out: Path, method: str) -> float:
    """3-D RMS error of the method over its whole output, less the fixes' mean error."""
    cols = read_trajectory_csv(out / f"{method}.csv")
    tr = flight.truth
    sel = cols["t"] <= tr.t[-1]
    p = np.column_stack([cols["p_n"], cols["p_e"], cols["p_d"]])[sel]
    p_true = np.column_stack([np.interp(cols["t"][sel], tr.t, tr.p_ned[:, j])
                              for j in range(3)])
    offset = faults.fixes_errors(flight, float(cols["t"][0])).mean(axis=0)
    return float(np.sqrt(np.mean(np.sum((p - p_true - offset) ** 2, axis=1))))


def _faulty(name: str, flight, seed: int):
    fault = FAULTS.get(name, lambda f: f)
    code = fault.__code__
    if "rng" in code.co_varnames[:code.co_argcount]:  # a fault drawn at random
        return fault(flight, np.random.default_rng(seed))
    return fault(flight)


def _separation(summary: dict) -> float:
    """The largest fraction of epochs outside 3 sigma over the axes (NaN without one)."""
    sep = summary["quality"].get("separation") or {}
    fractions = [sep[a]["fraction_outside"] for a in "ned"
                 if a in sep and sep[a]["fraction_outside"] is not None]
    return max(fractions) if fractions else float("nan")


def run(name: str, seed: int, scratch: Path, config_args: tuple[str, ...] = (),
        duration_s: float = 60.0) -> dict:
    zone = (seed - 1) % 3 + 1  # the simulator's three zones, in turn
    flight = simulate_flight(FlightPlan("sc", zone, duration_s, ("figure8",)), KINDS.get(name),
                             seed)
    run_dir, out = scratch / f"{seed}-run", scratch / f"{seed}-out"
    write_insane(dataclasses.replace(_faulty(name, flight, seed), truth=None, rtk=None),
                 run_dir)
    res = CliRunner().invoke(cli, ["filter", str(run_dir), "--out", str(out),
                                   "--methods", "ekf,tfs", *config_args])
    row = {"exit": res.exit_code}
    if (out / "summary.json").exists():
        summary = json.loads((out / "summary.json").read_text())
        q = summary["quality"]
        row.update(ekf=error_ratio(flight, out), tfs=error_ratio(flight, out, "tfs"),
                   separation=_separation(summary),
                   ekf_m=own_error_m(flight, out, "ekf"), tfs_m=own_error_m(flight, out, "tfs"),
                   resets=len(q["resets"]),
                   reason="" if q["verdict"] == "ok" else q["verdict"][0])
    else:
        lines = [ln for ln in res.output.splitlines() if ln.strip()]
        row["reason"] = lines[-1] if lines else ""
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--duration", type=float, default=60.0, help="flight length [s]")
    parser.add_argument("--faults", default=",".join([*FAULTS, *KINDS]))
    parser.add_argument("--adaptive-gnss-noise", action="store_true",
                        help="filter.adaptive_gnss_noise on")
    args = parser.parse_args()
    print("| fault | seed | exit | EKF / fixes RMS | TFS / fixes RMS | EKF, offset off [m] | "
          "TFS, offset off [m] | resets | separation | reason |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        config_args = ()
        if args.adaptive_gnss_noise:
            config_file = Path(tmp) / "adaptive.json"
            config_file.write_text(json.dumps({"filter": {"adaptive_gnss_noise": True}}))
            config_args = ("--config", str(config_file))
        for name in args.faults.split(","):
            for seed in range(1, args.seeds + 1):
                r = run(name, seed, Path(tmp) / f"{len(name)}-{hash(name) & 0xffff}",
                        config_args, args.duration)
                fig = (f"{r['ekf']:.2f} | {r['tfs']:.2f} | {r['ekf_m']:.2f} | {r['tfs_m']:.2f} | "
                       f"{r['resets']} | {100 * r['separation']:.1f} %" if "ekf" in r
                       else "- | - | - | - | - | -")
                print(f"| {name} | {seed} | {r['exit']} | {fig} | {r['reason'][:90]} |",
                      flush=True)


if __name__ == "__main__":
    main()
