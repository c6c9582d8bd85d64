#!/usr/bin/env python
"""Whole ``blends`` processes of two checkouts, alternated run by run (an A/B).

    python benchmarks/ab_cli.py RUN CHECKOUT_A CHECKOUT_B [--repeats 3] [-- smooth --model M]

Each checkout is a folder with its own ``.venv`` (``python3 -m venv
--system-site-packages .venv && .venv/bin/pip install --no-deps -e .``). The command
(default ``filter``) runs on RUN in a fresh process on one core (``taskset -c 0`` where
available, BLAS, OpenMP and numba threads 1, Python's bytecode cache on), first once per
checkout unmeasured (numba cache and .pyc files warm), then ``--repeats`` times
alternating A and B, so that a machine whose speed drifts affects both alike. Prints the
median wall and CPU (user + system) seconds of each.
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench_cli import _one_core, timing_env


def timed_run(checkout: Path, args: list[str]) -> tuple[float, float]:
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    subprocess.run(_one_core() + [str(checkout / ".venv" / "bin" / "python"), "-c",
                                  "from blends.cli import main; main()", *args],
                   env=timing_env(), check=True, capture_output=True)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("run", type=Path)
    p.add_argument("checkouts", type=Path, nargs=2)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("command", nargs="*", help="after --: the command and its options")
    args = p.parse_args()
    command = args.command or ["filter"]
    out = Path(tempfile.mkdtemp(prefix="ab_cli_"))
    times: dict[Path, list[tuple[float, float]]] = {c: [] for c in args.checkouts}
    for i in range(args.repeats + 1):
        for checkout in args.checkouts:
            shutil.rmtree(out / "o", ignore_errors=True)
            figures = timed_run(checkout, [command[0], str(args.run), "--out", str(out / "o"),
                                           *command[1:]])
            if i:  # the first round only warms the caches
                times[checkout].append(figures)
    shutil.rmtree(out, ignore_errors=True)
    print(f"{' '.join(command)} on {args.run}, {args.repeats} alternating runs each, load "
          f"{os.getloadavg()[0]:.2f}")
    for checkout, runs in times.items():
        print(f"  {checkout}: wall median {statistics.median(w for w, _ in runs):.2f} s, "
              f"cpu median {statistics.median(c for _, c in runs):.2f} s")


if __name__ == "__main__":
    sys.exit(main())
