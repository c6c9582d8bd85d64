#!/usr/bin/env python
"""Scaling of ``blends batch``: 1 and 2 local workers, and a Dask LocalCluster of 2.

    python benchmarks/bench_batch.py                          # 20 flights of 120 s
    python benchmarks/bench_batch.py --flights 40 --duration 300 --data runs/bench_batch
    python benchmarks/bench_batch.py --repeats 5

The campaign is ``--flights`` simulator ``consistent_flight`` runs ("mixed" motion,
200 Hz IMU, 5 Hz GNSS, truth) of ``--duration`` seconds each, written as INSANE folders
(reused from ``--data`` when present). Each configuration processes the whole campaign
into a fresh output folder with :func:`blends.batch.run_batch` (EKF, TFS, RTSS, metrics,
CSVs; no resume hits) and is timed end to end, worker start-up and kernel warm-up
included; the Dask cluster's own start-up is timed apart (a cluster is started once and
serves many batches). Numba threads, BLAS and OpenMP are held to one thread per worker.
Each configuration runs ``--repeats`` times, the pool's two alternated (a drift of the
machine's speed then hits both alike); the figures are medians, with the fastest run in
brackets: a batch of 20 short flights takes seconds, and single runs of it swung
between 80 % and 97 % efficiency on one quiet machine.

Figures: wall time, flights per hour per core, flight-hours processed per hour, and the
parallel efficiency T(1 worker) / (2 x T(2 workers)). The machine's load average is
printed before and after: on a shared machine, efficiency is depressed by the others.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import shutil  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402


def make_campaign(root: Path, n: int, duration: float) -> float:
    """n flights of ``duration`` s in ``root`` (reused when present); total flight seconds."""
    from blends.data.insane import write_insane
    from blends.data.simulator import consistent_flight

    root.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    made = 0
    for i in range(n):
        name = f"bb_{i:02d}"
        if not (root / name).exists():
            flight = consistent_flight(duration, seed=1000 + i, motion="mixed")
            write_insane(dataclasses.replace(flight, name=name), root / name)
            made += 1
    if made:
        print(f"simulated {made} flights in {time.perf_counter() - start:.0f} s", flush=True)
    return n * duration


def timed_batch(data: Path, out: Path, **kwargs) -> tuple[float, list[dict]]:
    from blends.batch import run_batch
    from blends.config import Config

    shutil.rmtree(out, ignore_errors=True)
    start = time.perf_counter()
    result = run_batch(data, out, Config(), **kwargs)
    wall = time.perf_counter() - start
    failed = [r for r in result.rows if r["status"] != "done"]
    if failed:
        raise SystemExit(f"{len(failed)} flights not processed: {failed[0].get('error')}")
    return wall, result.rows


def _median(values: list[float]) -> float:
    return sorted(values)[len(values) // 2]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--flights", type=int, default=20)
    p.add_argument("--duration", type=float, default=120.0, help="seconds per flight")
    p.add_argument("--data", type=Path, default=None, help="campaign folder (reused)")
    p.add_argument("--no-dask", action="store_true")
    p.add_argument("--repeats", type=int, default=3, help="runs per configuration")
    args = p.parse_args()
    data = args.data or Path(tempfile.mkdtemp(prefix="bench_batch_"))
    campaign = data / "campaign"
    flight_s = make_campaign(campaign, args.flights, args.duration)
    print(f"campaign: {args.flights} flights x {args.duration:.0f} s = "
          f"{flight_s / 3600:.2f} flight-hours; cpus {os.cpu_count()}; load before "
          f"{os.getloadavg()[0]:.2f} {os.getloadavg()[1]:.2f} (1, 5 min)", flush=True)
    results = {}

    def report(label: str, walls: list[float], workers: int, rows: list[dict]) -> None:
        wall = _median(walls)
        flight = _median([r["wall_s"] for r in rows])
        results[label] = {"wall_s": wall, "walls_s": walls, "workers": workers,
                          "median_flight_s": flight}
        print(f"{label:>22}: {wall:7.1f} s [{min(walls):.1f}]  "
              f"{args.flights / wall * 3600 / workers:7.0f} flights/h/core  "
              f"{flight_s / wall:6.1f} flight-hours/h  (median flight {flight:.2f} s in its "
              "worker)", flush=True)

    walls: dict[int, list[float]] = {1: [], 2: []}
    rows: dict[int, list[dict]] = {}
    for _ in range(args.repeats):
        for jobs in (1, 2):
            wall, rows[jobs] = timed_batch(campaign, data / f"out_pool{jobs}", jobs=jobs)
            walls[jobs].append(wall)
    for jobs in (1, 2):
        report(f"process pool, {jobs} worker{'s' if jobs > 1 else ''}", walls[jobs], jobs,
               rows[jobs])
    t1, t2 = results["process pool, 1 worker"]["wall_s"], results["process pool, 2 workers"][
        "wall_s"]
    efficiency = t1 / (2 * t2)
    print(f"parallel efficiency at 2 workers: {100 * efficiency:.0f} % (target >= 90 %)")
    if not args.no_dask:
        from distributed import LocalCluster

        start = time.perf_counter()
        with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                          dashboard_address=None) as cluster:
            print(f"Dask LocalCluster start-up: {time.perf_counter() - start:.1f} s")
            dask_walls = []
            for _ in range(args.repeats):
                wall, dask_rows = timed_batch(campaign, data / "out_dask", scheduler=cluster)
                dask_walls.append(wall)
        report("Dask LocalCluster, 2", dask_walls, 2, dask_rows)
        ratio = _median(dask_walls) / t2
        print(f"Dask cluster / process pool (2 workers): {ratio:.2f} "
              f"({100 * (ratio - 1):+.0f} %, target within 15 %)")
        results["dask_over_pool"] = ratio
    results["efficiency"] = efficiency
    print(f"load after {os.getloadavg()[0]:.2f} {os.getloadavg()[1]:.2f}")
    print("JSON " + json.dumps(results))


if __name__ == "__main__":
    main()
