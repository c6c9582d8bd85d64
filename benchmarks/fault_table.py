"""Faults of real logs through ``blends filter``, over several simulated flights.

    python benchmarks/fault_table.py [--seeds 3] [--faults "imu drop 5 s,..."]

Per fault and seed: the exit code, the 3-D RMS error of the EKF and of the TFS over the
whole trajectory written against the truth, as a ratio to the fixes' own 3-D RMS error
in the same span (pass: at most 1.25 with exit 0; a refusal is exit 2 or 3), the resets
and the verdict's first reason. The flights are the simulator's 60 s figure-8 with its
default sensors (the faults of tests/test_cli_scenarios.py). Prints a Markdown table.
``--adaptive-gnss-noise`` runs with ``filter.adaptive_gnss_noise`` on.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
from pathlib import Path

from click.testing import CliRunner

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from test_cli_scenarios import error_ratio  # noqa: E402  (the tests' own yardstick)

from blends.cli import cli  # noqa: E402
from blends.data import faults  # noqa: E402
from blends.data.insane import write_insane  # noqa: E402
from blends.data.simulator import FlightPlan, simulate_flight  # noqa: E402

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
}


def run(name: str, seed: int, scratch: Path, config_args: tuple[str, ...] = ()) -> dict:
    flight = simulate_flight(FlightPlan("sc", seed, 60.0, ("figure8",)), None, seed)
    run_dir, out = scratch / f"{seed}-run", scratch / f"{seed}-out"
    write_insane(dataclasses.replace(FAULTS[name](flight), truth=None, rtk=None), run_dir)
    res = CliRunner().invoke(cli, ["filter", str(run_dir), "--out", str(out),
                                   "--methods", "ekf,tfs", *config_args])
    row = {"exit": res.exit_code}
    if (out / "summary.json").exists():
        q = json.loads((out / "summary.json").read_text())["quality"]
        row.update(ekf=error_ratio(flight, out), tfs=error_ratio(flight, out, "tfs"),
                   resets=len(q["resets"]),
                   reason="" if q["verdict"] == "ok" else q["verdict"][0])
    else:
        lines = [ln for ln in res.output.splitlines() if ln.strip()]
        row["reason"] = lines[-1] if lines else ""
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--faults", default=",".join(FAULTS))
    parser.add_argument("--adaptive-gnss-noise", action="store_true",
                        help="filter.adaptive_gnss_noise on")
    args = parser.parse_args()
    print("| fault | seed | exit | EKF / fixes RMS | TFS / fixes RMS | resets | reason |")
    print("|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        config_args = ()
        if args.adaptive_gnss_noise:
            config_file = Path(tmp) / "adaptive.json"
            config_file.write_text(json.dumps({"filter": {"adaptive_gnss_noise": True}}))
            config_args = ("--config", str(config_file))
        for name in args.faults.split(","):
            for seed in range(1, args.seeds + 1):
                r = run(name, seed, Path(tmp) / f"{len(name)}-{hash(name) & 0xffff}",
                        config_args)
                fig = (f"{r['ekf']:.2f} | {r['tfs']:.2f} | {r['resets']}" if "ekf" in r
                       else "- | - | -")
                print(f"| {name} | {seed} | {r['exit']} | {fig} | {r['reason'][:90]} |",
                      flush=True)


if __name__ == "__main__":
    main()
