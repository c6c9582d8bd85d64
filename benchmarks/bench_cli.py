#!/usr/bin/env python
"""Whole-process speed of ``blends filter`` and ``blends smooth``, as a user runs them.

    python benchmarks/bench_cli.py                    # 30-minute and one-hour flights
    python benchmarks/bench_cli.py --durations 1800   # one flight only
    python benchmarks/bench_cli.py --data DIR         # keep the simulated runs in DIR

The flights are the simulator's ``consistent_flight`` ("mixed" motion, 200 Hz IMU, 5 Hz
GNSS, truth at every IMU sample) written as INSANE run folders, so each command reads
CSVs, runs the chain (and BLENDS for smooth: an untrained model of the default
architecture, which costs what a trained one does), evaluates against the truth and
writes ekf/tfs/rtss(/blends).csv and summary.json. Every command runs in a fresh
process on one core (``taskset -c 0`` where available; BLAS, OpenMP and numba threads 1):

* cold: an empty cache folder (XDG_CACHE_HOME), so the kernels compile (the
  ahead-of-time build, or numba's JIT with ``--kernels jit``);
* warm: the same cache afterwards, ``--repeats`` runs, median (min in brackets);
* split: one more warm run under cProfile, cumulative seconds of the stages (imports:
  every import statement; reading: ``load_insane``; checks: the input plausibility
  checks, ``require_plausible``; chain: ``run_classical`` /
  ``smooth_flight`` with numba dispatch and cache loading; metrics: ``evaluate_methods``;
  writing: ``write_trajectory_csvs`` and summary.json). The profiler adds overhead to
  Python-heavy stages, and an import made lazily inside a stage counts in both.

Real time = flight duration / wall time of the process.

It also times the reading floor of each flight: a process that starts Python, imports
numpy and pyarrow and parses the CSV files the command reads with arrow's reader on one
thread, and does nothing else. No implementation of a command that reads those files on
one core is faster, so it says how much of each target is left for the rest.

It also times the floor under every command: a process that imports the chain and loads
each compiled kernel once (``blends.batch.warm_worker``: the chain on 12 s at rest), so
what a flight's own reading, filtering and writing cost is the rest.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

THREADS = {v: "1" for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
                            "NUMBA_NUM_THREADS")}


def timing_env(extra: dict | None = None) -> dict:
    """The environment of a timed process: one thread each, and Python's bytecode cache
    on. An installed package has its .pyc files (pip compiles them); under
    PYTHONDONTWRITEBYTECODE an editable checkout would compile every module from source
    in every process instead, some 0.3-0.7 s that no user pays. The first, unmeasured
    run of a command writes them."""
    env = {**os.environ, **THREADS, **(extra or {})}
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    return env
TARGETS = {("filter", 1800.0): 1000.0, ("filter", 3600.0): 1500.0,
           ("smooth", 1800.0): 500.0, ("smooth", 3600.0): 500.0}

# Runs the CLI in this process under cProfile and prints the stage split as JSON.
PROFILED = r"""
import cProfile, json, pstats, sys, time
start = time.perf_counter()
profile = cProfile.Profile()
profile.enable()
from blends.cli import main
sys.argv = ["blends"] + json.loads(sys.argv[1])
try:
    main()
except SystemExit as exc:
    assert not exc.code, exc.code
profile.disable()
total = time.perf_counter() - start
stats = pstats.Stats(profile).stats
def cumulative(file_end, name):
    return sum(v[3] for (f, _, n), v in stats.items() if f.endswith(file_end) and n == name)
split = {
    "imports": cumulative("<frozen importlib._bootstrap>", "_find_and_load"),
    "reading": cumulative("insane.py", "load_insane"),
    "checks": cumulative("plausibility.py", "require_plausible"),
    "chain": cumulative("pipeline.py", "run_classical"),
    # a checkpoint loads as an ensemble (of one member or more)
    "blends": cumulative("ensemble.py", "predict") or cumulative("training.py", "predict"),
    "metrics": cumulative("metrics.py", "evaluate_methods"),
    "writing": cumulative("trajectory_io.py", "write_trajectory_csvs")
               + cumulative("trajectory_io.py", "atomic_open"),
    "total (profiled)": total,
}
print("SPLIT " + json.dumps(split))
"""


KERNELS = {"BLENDS_KERNELS": "auto"}  # set by --kernels


def _env(cache_dir: Path | None) -> dict:
    """One thread; the given cache folder, or (None) the package's own kernel caches."""
    env = timing_env(KERNELS)
    env.pop("NUMBA_CACHE_DIR", None)
    return env if cache_dir is None else {**env, "XDG_CACHE_HOME": str(cache_dir)}


def _one_core() -> list[str]:
    return ["taskset", "-c", "0"] if shutil.which("taskset") else []


def run_command(args: list[str], cache_dir: Path | None) -> float:
    start = time.perf_counter()
    # What the installed ``blends`` script runs, with this interpreter.
    subprocess.run(_one_core() + [sys.executable, "-c", "from blends.cli import main; main()"]
                   + args, env=_env(cache_dir), check=True, capture_output=True)
    return time.perf_counter() - start


def profiled_split(args: list[str], cache_dir: Path | None) -> dict:
    res = subprocess.run(_one_core() + [sys.executable, "-c", PROFILED, json.dumps(args)],
                         env=_env(cache_dir), check=True, capture_output=True, text=True)
    line = next(x for x in res.stdout.splitlines() if x.startswith("SPLIT "))
    return json.loads(line[len("SPLIT "):])


FLOOR = "from blends.batch import warm_worker; warm_worker()"

# What no implementation of a command can avoid: start Python, import numpy and the CSV
# reader, and parse the CSV files the command reads (every one that load_insane reads, by
# its report) with arrow's reader on one thread, nothing checked or kept. Polars' reader
# took the same time on the IMU file here (0.34 s each, one thread).
READING_FLOOR = r"""
import json, sys
import numpy
import pyarrow as pa
from pyarrow import csv as pacsv
for path in json.loads(sys.argv[1]):
    with open(path, "rb") as fh:
        text = fh.read()
    header = text[:1].isalpha()  # else a headerless file: its first line is data
    options = pacsv.ReadOptions(use_threads=False, skip_rows=int(header),
                                autogenerate_column_names=True)
    pacsv.read_csv(pa.py_buffer(text), read_options=options)
"""


def files_read(run: Path) -> list[str]:
    """The CSV files ``load_insane`` reads for ``run``, by its load report."""
    from blends.data.insane import load_insane

    report = load_insane(run).meta["load_report"]
    return [str(Path(report["sensors_dir"]) / rel) for rel in report["files_read"]
            if rel.endswith(".csv")]


def reading_floor_seconds(run: Path, repeats: int) -> tuple[float, int]:
    """Median wall time of the :data:`READING_FLOOR` process for ``run``, and the bytes
    it parses."""
    paths = files_read(run)
    cmd = _one_core() + [sys.executable, "-c", READING_FLOOR, json.dumps(paths)]
    subprocess.run(cmd, env=_env(None), check=True, capture_output=True)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        subprocess.run(cmd, env=_env(None), check=True, capture_output=True)
        times.append(time.perf_counter() - start)
    return statistics.median(times), sum(Path(p).stat().st_size for p in paths)


def floor_seconds(repeats: int) -> float:
    """Median wall time of the floor process (package kernel cache, warm)."""
    subprocess.run(_one_core() + [sys.executable, "-c", FLOOR], env=_env(None), check=True,
                   capture_output=True)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        subprocess.run(_one_core() + [sys.executable, "-c", FLOOR], env=_env(None), check=True,
                       capture_output=True)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def make_run(duration: float, data: Path) -> Path:
    """An INSANE run folder of a consistent_flight of ``duration`` seconds (reused)."""
    import dataclasses

    from blends.data.insane import write_insane
    from blends.data.simulator import consistent_flight

    name = f"cli_{int(duration)}s"
    run = data / name
    if not run.exists():
        start = time.perf_counter()
        flight = consistent_flight(duration, seed=1, motion="mixed")
        write_insane(dataclasses.replace(flight, name=name), run)
        print(f"simulated {name} in {time.perf_counter() - start:.0f} s", flush=True)
    return run


def make_model(data: Path, run: Path) -> Path:
    """An untrained checkpoint of the default architecture, normalized on ``run``, with
    the training.json record of the (default) filter configuration that ``blends smooth``
    checks."""
    from blends.config import Config, to_dict
    from blends.data.insane import load_insane
    from blends.learning.checkpoint import save_checkpoint
    from blends.learning.features import FeatureNormalizer, compute_features, feature_names
    from blends.learning.network import BlendsModel
    from blends.learning.samples import build_sample
    from blends.pipeline import run_classical

    model_dir = data / "untrained_model"
    if not model_dir.exists():
        config = Config()
        sample = build_sample(run_classical(load_insane(run), config.filter, (),
                                            ("ekf", "tfs")))
        feats = compute_features(sample, config.blends)
        model = BlendsModel(config.blends, feature_names(config.blends.feature_set),
                            FeatureNormalizer.fit([feats], config.blends.feature_clip))
        save_checkpoint(model, model_dir)
    # Written every time: a kept model must match the current default filter configuration.
    (model_dir / "training.json").write_text(json.dumps({"filter": to_dict(Config().filter)},
                                                        indent=2))
    return model_dir


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--durations", default="1800,3600", help="flight lengths [s]")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--data", type=Path, default=None, help="folder for the simulated runs")
    p.add_argument("--commands", default="filter,smooth")
    p.add_argument("--no-cold", action="store_true",
                   help="skip the cold-cache figure (a compile takes minutes on a busy box)")
    p.add_argument("--kernels", default="auto", choices=("auto", "jit"),
                   help="BLENDS_KERNELS: the ahead-of-time kernels (auto) or numba's JIT")
    args = p.parse_args()
    KERNELS["BLENDS_KERNELS"] = args.kernels
    data = args.data or Path(tempfile.mkdtemp(prefix="bench_cli_"))
    data.mkdir(parents=True, exist_ok=True)
    durations = [float(d) for d in args.durations.split(",")]
    commands = args.commands.split(",")
    runs = {d: make_run(d, data) for d in durations}
    model = make_model(data, runs[durations[0]]) if "smooth" in commands else None
    print(f"load: {os.getloadavg()[0]:.2f} {os.getloadavg()[1]:.2f} (1, 5 min); "
          f"cpus {os.cpu_count()}; one core: {'taskset -c 0' if _one_core() else 'no'}; "
          f"kernels: {args.kernels}")
    floor = floor_seconds(args.repeats)
    print(f"floor (imports and loading every compiled kernel, no flight): {floor:.2f} s "
          "median", flush=True)
    reading = {}
    for duration in durations:
        secs, size = reading_floor_seconds(runs[duration], args.repeats)
        reading[duration] = secs
        budget = {c: duration / TARGETS[(c, duration)] for c in commands
                  if (c, duration) in TARGETS}
        left = ", ".join(f"{c} target {b:.2f} s leaves {b - secs:.2f} s"
                         for c, b in budget.items())
        print(f"reading floor on {duration / 60:.0f} min (start Python, import numpy and "
              f"pyarrow, parse {size / 1e6:.0f} MB of CSV on one thread): {secs:.2f} s "
              f"median; {left} for everything else", flush=True)
    results = []
    for command in commands:
        for duration in durations:
            out = data / f"out_{command}_{int(duration)}"
            cli_args = [command, str(runs[duration]), "--out", str(out)]
            if command == "smooth":
                cli_args += ["--model", str(model)]
            with tempfile.TemporaryDirectory(prefix="kernels_cold_") as cache:
                # --no-cold: the package's own cache (warm after any earlier run); the
                # first run only makes sure of that and is not shown.
                cache = None if args.no_cold else Path(cache)
                first = run_command(cli_args, cache)
                cold = None if args.no_cold else first
                warm = [run_command(cli_args, cache) for _ in range(args.repeats)]
                split = profiled_split(cli_args, cache)
            med = statistics.median(warm)
            target = TARGETS.get((command, duration))
            row = {"command": command, "duration_s": duration, "cold_s": cold,
                   "warm_median_s": med, "warm_min_s": min(warm),
                   "real_time_x": duration / med, "target_x": target, "split_s": split}
            results.append(row)
            verdict = "" if target is None else (
                f" target >= {target:.0f}x: {'met' if duration / med >= target else 'NOT met'}")
            cold_text = "not run" if cold is None else f"{cold:.2f} s"
            print(f"blends {command} on {duration / 60:.0f} min: cold {cold_text}, warm "
                  f"{med:.2f} s [{min(warm):.2f}] = {duration / med:.0f}x real time;{verdict}")
            print("  split (profiled, s): " + ", ".join(f"{k} {v:.2f}" for k, v in split.items()))
    print(f"load after: {os.getloadavg()[0]:.2f}")
    print("JSON " + json.dumps({"floor_s": floor, "reading_floor_s": reading,
                                "runs": results}))


if __name__ == "__main__":
    main()
