"""One flight through the chain and onto disk: the library behind ``blends filter``,
``blends smooth`` and ``blends batch``.

A job loads nothing and parses no options: the caller hands it a Flight, the
configuration and absolute outage times, and gets back the trajectories, the figures
and the summary that was written beside the trajectory CSVs.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from pathlib import Path

from blends.config import Config, to_dict
from blends.data.flight import Flight
from blends.evaluation.separation import forward_backward_separation, separation_summary
from blends.evaluation.trajectory_io import atomic_open, write_trajectory_csvs
from blends.navigation.records import Trajectory
from blends.pipeline import ClassicalResult, run_classical, warm_up_kernels


@dataclasses.dataclass
class JobResult:
    flight: Flight
    classical: ClassicalResult
    trajectories: dict[str, Trajectory]
    timings: dict[str, float]
    metrics: dict | None
    summary: dict
    paths: dict[str, Path]


def flight_summary(flight: Flight, classical: ClassicalResult, timings: dict[str, float],
                   config: Config, metrics: dict | None) -> dict:
    """The JSON-ready summary.json of one processed flight."""
    forward = classical.forward
    summary = {"flight": flight.name,
               "outages": [[a - flight.t0, b - a] for a, b in classical.outages],
               "timings_s": timings,
               "rejected_fixes": forward.records.n_rejected,
               "alignment": {"heading_source": forward.alignment.heading_source,
                             "warnings": forward.alignment.warnings},
               "imu_gaps": forward.imu_gaps, "config": to_dict(config.filter)}
    if metrics is not None:
        summary["metrics"] = metrics
    return summary


def process_flight(flight: Flight, config: Config, out_dir: str | Path,
                   outages: Sequence[tuple[float, float]] = (),
                   methods: Sequence[str] = ("ekf", "tfs", "rtss"), model=None,
                   imu_rate: bool = False, progress=None) -> JobResult:
    """Run the classical ``methods`` (and BLENDS with a ``model``), write the CSVs and
    summary.json into ``out_dir``; ``outages`` are absolute (start, end) times."""
    from blends.evaluation.metrics import evaluate_methods

    report = progress or (lambda _msg: None)
    report("warming up (numba kernels)")
    if model is None:
        warm_up_s = warm_up_kernels(config.filter)
        classical = run_classical(flight, config.filter, outages, methods, progress=progress)
        trajectories, timings = dict(classical.trajectories), dict(classical.timings)
    else:
        from blends.experiment import smooth_flight, warm_up

        warm_up_s = warm_up(model, config)
        smoothed = smooth_flight(flight, model, config, outages, progress=progress)
        classical, trajectories = smoothed.classical, smoothed.trajectories
        timings = smoothed.timings
    timings["warm_up_s"] = warm_up_s  # compile or cache load, charged to no method
    metrics = None
    if flight.truth is not None:
        metrics = evaluate_methods(flight, trajectories, list(outages), timings=timings)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = write_trajectory_csvs(out, trajectories, flight.ref,
                                  flight.imu.t if imu_rate else None)
    summary = flight_summary(flight, classical, timings, config, metrics)
    if classical.backward is not None:  # the truth-free check of the two filters
        summary["separation"] = separation_summary(forward_backward_separation(
            classical.forward.records, classical.backward, flight.ref))
    with atomic_open(out / "summary.json", "w") as fh:
        json.dump(summary, fh, indent=2, default=float)
    return JobResult(flight, classical, trajectories, timings, metrics, summary, paths)
