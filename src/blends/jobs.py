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
from blends.data.plausibility import Finding, require_plausible
from blends.evaluation.trajectory_io import atomic_open, write_trajectory_csvs
from blends.navigation import gnss_error
from blends.navigation.records import Trajectory
from blends.outputs import output_set
from blends.pipeline import ClassicalResult, run_classical, warm_up_kernels
from blends.quality import assemble_quality, explain_separation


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
                   config: Config, metrics: dict | None,
                   findings: Sequence[Finding] = (), progress=None) -> dict:
    """The JSON-ready summary.json of one processed flight, with its ``quality``."""
    forward = classical.forward
    quality = assemble_quality(classical, list(findings), config.filter.gating_probability)
    explain_separation(quality, classical, config.filter, progress)
    summary = {"flight": flight.name,
               "outages": [[a - flight.t0, b - a] for a, b in classical.outages],
               "timings_s": timings,
               "rejected_fixes": forward.records.n_rejected,
               "alignment": {"heading_source": forward.alignment.heading_source,
                             "warnings": forward.alignment.warnings},
               "imu_gaps": forward.imu_gaps, "config": to_dict(config.filter),
               "quality": quality}
    estimated = gnss_error.summary(classical.trajectories)
    if estimated is not None:
        summary["gnss_error"] = estimated
    if metrics is not None:
        summary["metrics"] = metrics
    return summary


def process_flight(flight: Flight, config: Config, out_dir: str | Path,
                   outages: Sequence[tuple[float, float]] = (),
                   methods: Sequence[str] = ("ekf", "tfs", "rtss"), model=None,
                   imu_rate: bool = False, progress=None, warm_up: bool = True) -> JobResult:
    """Check the input, run the classical ``methods`` (and BLENDS with a ``model``), write
    the CSVs and summary.json into ``out_dir`` as one set (nothing is written when the
    input is refused or the run fails); ``outages`` are absolute (start, end) times.

    Raises PlausibilityError for input that cannot be navigated; the verdict of a result
    that was computed is ``summary["quality"]["verdict"]``. ``warm_up=False`` skips the
    warm-up (the kernels, BLENDS's with a model), for a process that has done it
    already (a batch worker, warmed once); the summary then has no ``warm_up_s``.
    """
    from blends.evaluation.metrics import evaluate_methods

    findings = require_plausible(flight)
    report = progress or (lambda _msg: None)
    warm_up_s = None
    if warm_up:
        report("warming up (compiled kernels)")
        if model is None:
            warm_up_s = warm_up_kernels(config.filter)
        else:
            from blends.experiment import warm_up as warm_up_blends

            warm_up_s = warm_up_blends(model, config)
    out = Path(out_dir)
    # The set is staged from the start, so an interruption at any point leaves the
    # previous set as it was and nothing else behind.
    with output_set(out) as stage:
        if model is None:
            classical = run_classical(flight, config.filter, outages, methods,
                                      progress=progress)
            trajectories, timings = dict(classical.trajectories), dict(classical.timings)
        else:
            from blends.experiment import smooth_flight

            smoothed = smooth_flight(flight, model, config, outages, progress=progress)
            classical, trajectories = smoothed.classical, smoothed.trajectories
            timings = smoothed.timings
        if warm_up_s is not None:  # compile or cache load, charged to no method
            timings["warm_up_s"] = warm_up_s
        trajectories.update(flight.peers)  # the source's own estimate (ULog: px4), beside ours
        metrics = None
        if flight.truth is not None:
            metrics = evaluate_methods(flight, trajectories, list(outages), timings=timings)
        summary = flight_summary(flight, classical, timings, config, metrics, findings,
                                 progress)
        staged = write_trajectory_csvs(stage, trajectories, flight.ref,
                                       flight.imu.t if imu_rate else None)
        with atomic_open(stage / "summary.json", "w") as fh:
            json.dump(summary, fh, indent=2, default=float)
    paths = {name: out / Path(path).name for name, path in staged.items()}
    return JobResult(flight, classical, trajectories, timings, metrics, summary, paths)
