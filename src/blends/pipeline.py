"""The classical chain on one flight: forward EKF, backward filter, TFS and RTSS.

Outages are withheld from both filters alike. Every stage is timed; the outputs are
:class:`~blends.navigation.records.Trajectory` objects at the record epochs plus the raw
records that BLENDS reads.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence

import numpy as np

from blends import kernels
from blends.config import FilterConfig
from blends.data.flight import Flight
from blends.data.runs import flight_filter_config
from blends.navigation import gnss_error
from blends.navigation.alignment import AlignmentError
from blends.navigation.filters import (
    ForwardResult,
    PreparedFixes,
    backward_filter,
    forward_filter,
    imu_gaps,
    prepare_fixes,
)
from blends.navigation.records import FilterRecords, Trajectory
from blends.navigation.sensors import ImuData, PositionFixes
from blends.navigation.smoothers import rtss, tfs
from blends.navigation.state import boxplus

CLASSICAL_METHODS = ("ekf", "tfs", "rtss")
Interval = tuple[float, float]


def parse_outage(text: str) -> tuple[float, float]:
    """'START:DURATION' (seconds after the first IMU sample) -> (start, duration)."""
    try:
        start_s, dur_s = text.split(":")
        start, duration = float(start_s), float(dur_s)
    except ValueError:
        raise ValueError(
            f"outage {text!r}: expected START:DURATION in seconds, e.g. 60:10") from None
    if not (np.isfinite(start) and np.isfinite(duration)) or start < 0 or duration <= 0:
        raise ValueError(f"outage {text!r}: START must be >= 0 and DURATION > 0")
    return start, duration


def absolute_outages(flight: Flight, outages: Sequence[tuple[float, float]]) -> list[Interval]:
    """(start, duration) relative to the first IMU sample -> absolute (start, end)."""
    out = []
    for start, duration in outages:
        if start + duration > flight.duration_s:
            raise ValueError(f"outage {start}:{duration} ends after the flight "
                             f"({flight.duration_s:.1f} s)")
        out.append((flight.t0 + start, flight.t0 + start + duration))
    return out


class SegmentError(ValueError):
    """No part of the flight could be aligned and filtered."""


@dataclasses.dataclass
class Segment:
    """A span of the IMU between gaps longer than ``filter.imu_bridge_max_s``."""

    start: float
    end: float
    forward: ForwardResult | None = None  # None: dropped
    dropped: str | None = None  # why


@dataclasses.dataclass
class ClassicalResult:
    """``forward`` and ``backward`` hold the records of all segments in time order (no
    transition across a segment boundary); ``segments`` each segment's own result."""

    flight: Flight
    outages: list[Interval]
    forward: ForwardResult
    backward: FilterRecords | None
    trajectories: dict[str, Trajectory]
    timings: dict[str, float]
    segments: list[Segment] = dataclasses.field(default_factory=list)
    warnings: list[str] = dataclasses.field(default_factory=list)


def imu_spans(imu: ImuData, max_gap_s: float) -> list[tuple[int, int]]:
    """Index ranges [i0, i1) of the IMU between intervals longer than ``max_gap_s``."""
    cuts = np.flatnonzero(np.diff(imu.t) > max_gap_s) + 1
    bounds = np.r_[0, cuts, imu.t.size]
    return [(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]


def _concat(items: Sequence, cls):
    """One dataclass of ``cls`` from several, its array fields concatenated in order."""
    first = items[0]
    values = {}
    for f in dataclasses.fields(cls):
        v = getattr(first, f.name)
        values[f.name] = (np.concatenate([getattr(i, f.name) for i in items])
                          if isinstance(v, np.ndarray) else v)
    return cls(**values)


def _concat_trajectories(parts: Sequence[Trajectory]) -> Trajectory:
    meta = dict(parts[0].meta)
    if "rejected_fixes" in meta:
        meta["rejected_fixes"] = sum(p.meta["rejected_fixes"] for p in parts)
    extra = {name: np.concatenate([getattr(p, name) for p in parts])
             for name in ("gnss_error", "gnss_error_sigma") if getattr(parts[0], name) is not None}
    return Trajectory(parts[0].method, np.concatenate([p.t for p in parts]),
                      np.concatenate([p.x for p in parts]), np.concatenate([p.P for p in parts]),
                      meta=meta, **extra)


def ekf_trajectory(forward: FilterRecords) -> Trajectory:
    return Trajectory("ekf", forward.t.copy(), boxplus(forward.x_post, forward.dx_post),
                      forward.P_post.copy(), meta={"rejected_fixes": forward.n_rejected})


def run_classical(flight: Flight, config: FilterConfig, outages: Sequence[Interval] = (),
                  methods: Sequence[str] = CLASSICAL_METHODS,
                  measurements: PositionFixes | None = None,
                  progress: Callable[[str], None] | None = None) -> ClassicalResult:
    """Run the requested methods; ``outages`` are absolute (start, end) times.

    ``measurements`` replaces the flight's GNSS fixes (the RTK labels of BLENDS use it).
    An IMU gap longer than ``config.imu_bridge_max_s`` splits the flight into segments,
    each aligned, filtered and smoothed on its own, with no smoothing across the gap; a
    segment that cannot be aligned is dropped with a warning. Raises SegmentError (or
    the alignment's error, for a flight in one piece) when nothing can be navigated.
    """
    unknown = set(methods) - set(CLASSICAL_METHODS)
    if unknown:
        raise ValueError(f"unknown method(s) {sorted(unknown)}; expected {CLASSICAL_METHODS}")
    if measurements is None:  # the caller's own fixes come with their own lever arm
        config = flight_filter_config(flight, config)
    fixes = flight.gnss if measurements is None else measurements
    prepared = prepare_fixes(fixes, config, tuple(outages))
    if not np.any((prepared.t >= flight.imu.t[0]) & (prepared.t <= flight.imu.t[-1])):
        raise SegmentError(f"{flight.name}: no GNSS fixes left inside the IMU span "
                           f"({prepared.n_withheld} withheld by the outages): nothing to align "
                           "or correct the inertial solution with")
    spans = imu_spans(flight.imu, config.imu_bridge_max_s)
    if len(spans) == 1:
        result = _run_segment(flight.imu, fixes, config, outages, methods, progress)
        segment = Segment(float(flight.imu.t[0]), float(flight.imu.t[-1]), result[0])
        return ClassicalResult(flight, list(outages), *result, segments=[segment])
    imu = flight.imu
    segments, results, warnings = [], [], []
    for n, (i0, i1) in enumerate(spans, 1):
        segment = Segment(float(imu.t[i0]), float(imu.t[i1 - 1]))
        segments.append(segment)
        where = f"IMU segment {n} of {len(spans)} ({segment.start - imu.t[0]:.1f} to " \
                f"{segment.end - imu.t[0]:.1f} s)"
        span = (fixes.t >= segment.start) & (fixes.t <= segment.end + config.gnss_latency_s)
        if i1 - i0 < 2 or not np.any(span):
            segment.dropped = "no GNSS fixes" if i1 - i0 >= 2 else "a single IMU sample"
        else:
            part = ImuData(imu.t[i0:i1], imu.gyro[i0:i1], imu.accel[i0:i1])
            try:
                result = _run_segment(part, fixes.select(span), config, outages, methods,
                                      progress and (lambda m, w=where: progress(f"{w}: {m}")))
            except AlignmentError as exc:
                segment.dropped = f"cannot be aligned: {exc}"
            else:
                segment.forward = result[0]
                results.append(result)
        if segment.dropped:
            warnings.append(f"{where}: dropped, {segment.dropped}")
    gaps = [f"{imu.t[i1] - imu.t[i1 - 1]:.2f} s at {imu.t[i1 - 1] - imu.t[0]:.1f} s"
            for _, i1 in spans[:-1]]
    warnings.insert(0, f"IMU gaps longer than filter.imu_bridge_max_s = "
                       f"{config.imu_bridge_max_s:g} s ({', '.join(gaps)}): the flight is "
                       f"navigated in {len(spans)} segments, each aligned and smoothed on its "
                       "own")
    if not results:
        raise SegmentError("no IMU segment could be navigated: " + "; ".join(warnings[1:]))
    forwards = [r[0] for r in results]
    forward = ForwardResult(
        _concat([f.records for f in forwards], FilterRecords), forwards[0].alignment,
        _concat([f.fixes for f in forwards], PreparedFixes),
        np.concatenate([f.epochs for f in forwards]), imu_gaps(imu, config.max_imu_gap_s),
        sum(f.seconds for f in forwards))
    backward = (_concat([r[1] for r in results], FilterRecords)
                if results[0][1] is not None else None)
    trajectories = {m: _concat_trajectories([r[2][m] for r in results]) for m in results[0][2]}
    timings = {k: sum(r[3].get(k, 0.0) for r in results) for k in results[0][3]}
    return ClassicalResult(flight, list(outages), forward, backward, trajectories, timings,
                           segments, warnings)


def _run_segment(imu: ImuData, fixes: PositionFixes, config: FilterConfig,
                 outages: Sequence[Interval], methods: Sequence[str],
                 progress: Callable[[str], None] | None):
    """(forward, backward records or None, trajectories, timings) of one IMU span."""
    report = progress or (lambda _msg: None)
    timings: dict[str, float] = {}
    report("forward filter")
    forward = forward_filter(imu, fixes, config, tuple(outages))
    timings["ekf"] = forward.seconds
    trajectories = {"ekf": ekf_trajectory(forward.records)}
    backward = None
    if "tfs" in methods:
        report("backward filter")
        start = time.perf_counter()
        backward = backward_filter(imu, forward, config)
        timings["backward"] = time.perf_counter() - start
        report("two-filter smoother")
        start = time.perf_counter()
        trajectories["tfs"] = tfs(forward.records, backward)
        timings["tfs"] = time.perf_counter() - start
    if "rtss" in methods:
        report("RTS smoother")
        start = time.perf_counter()
        trajectories["rtss"] = rtss(forward.records)
        timings["rtss"] = time.perf_counter() - start
    # With the GNSS error states, every output sees the navigation states and b apart.
    trajectories = {m: gnss_error.navigation_part(trajectories[m])
                    for m in CLASSICAL_METHODS if m in methods}
    return forward, backward, trajectories, timings


def warm_up_flight() -> Flight:
    """Four seconds at rest with a fix every 0.2 s: the smallest flight the whole chain
    runs on, to compile (or load from the cache) the kernels before timing."""
    t = np.arange(0.0, 4.0, 0.005)
    imu = ImuData(t, np.zeros((t.size, 3)), np.tile([0.0, 0.0, -9.80665], (t.size, 1)))
    tf = np.arange(0.1, 4.0, 0.2)
    n = tf.size
    ref = (0.5, 0.6, 100.0)
    fixes = PositionFixes(tf, np.full(n, ref[0]), np.full(n, ref[1]), np.full(n, ref[2]),
                          np.ones((n, 3)))
    return Flight("warm-up", imu, fixes, ref)


def warm_up_with(run: Callable[[Flight], object]) -> float:
    """Load the ahead-of-time kernels or, when numba's JIT serves them, ``run`` a chain on
    :func:`warm_up_flight`; returns the seconds it took (the kernels' compile or cache
    load, reported apart from every method's time). Loaded AOT kernels have no first-call
    cost left to take out of the methods' times."""
    start = time.perf_counter()
    if not kernels.aot_ready():
        run(warm_up_flight())
    return time.perf_counter() - start


def warm_up_kernels(config: FilterConfig) -> float:
    """:func:`warm_up_with` the classical chain."""
    return warm_up_with(lambda flight: run_classical(flight, config))
