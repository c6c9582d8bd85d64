"""Reading an INSANE run: the C-speed CSV path against the strict per-value reader.

    python benchmarks/bench_reading.py [--minutes 60] [--repeat 3]

Simulates a flight of the given length with the project's ``consistent_flight`` (200 Hz
IMU, 5 Hz GNSS, 8 Hz RTK, truth at every IMU sample), writes it with ``write_insane``
under runs/bench_reading/, and times ``load_insane`` twice: as it runs (pyarrow's CSV
reader, the strict reader only on failure) and with the fast path switched off, which is
the per-value reader every load used before. Prints the best of ``--repeat`` for each.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from blends.data import insane
from blends.data.insane import load_insane, write_insane
from blends.data.simulator import consistent_flight


def best_of(repeat: int, fn) -> float:
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=60.0)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    root = Path("runs/bench_reading") / f"{args.minutes:g}min"
    run = root / "flight"
    if not run.exists():
        write_insane(consistent_flight(args.minutes * 60.0, seed=1, motion="mixed"), run)
    (sensors,) = run.glob("*_sensors")
    size = sum(p.stat().st_size for p in run.rglob("*.csv")) / 1e6
    fast = best_of(args.repeat, lambda: load_insane(run))
    fast_path = insane._fast_values
    insane._fast_values = lambda body, ncol: None
    try:
        strict = best_of(args.repeat, lambda: load_insane(run))
    finally:
        insane._fast_values = fast_path
    print(f"{args.minutes:g} min flight, {size:.0f} MB of CSV in {sensors}")
    print(f"  strict per-value reader : {strict:6.2f} s")
    print(f"  C-speed path (pyarrow)  : {fast:6.2f} s   ({strict / fast:.1f}x faster)")


if __name__ == "__main__":
    main()
