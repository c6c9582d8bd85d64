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

from blends.config import FilterConfig
from blends.data.flight import Flight, ImuData, PositionFixes
from blends.navigation.filters import ForwardResult, backward_filter, forward_filter
from blends.navigation.records import FilterRecords, Trajectory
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


@dataclasses.dataclass
class ClassicalResult:
    flight: Flight
    outages: list[Interval]
    forward: ForwardResult
    backward: FilterRecords | None
    trajectories: dict[str, Trajectory]
    timings: dict[str, float]


def ekf_trajectory(forward: FilterRecords) -> Trajectory:
    return Trajectory("ekf", forward.t.copy(), boxplus(forward.x_post, forward.dx_post),
                      forward.P_post.copy(), meta={"rejected_fixes": forward.n_rejected})


def run_classical(flight: Flight, config: FilterConfig, outages: Sequence[Interval] = (),
                  methods: Sequence[str] = CLASSICAL_METHODS,
                  measurements: PositionFixes | None = None,
                  progress: Callable[[str], None] | None = None) -> ClassicalResult:
    """Run the requested methods; ``outages`` are absolute (start, end) times.

    ``measurements`` replaces the flight's GNSS fixes (the RTK labels of BLENDS use it).
    """
    unknown = set(methods) - set(CLASSICAL_METHODS)
    if unknown:
        raise ValueError(f"unknown method(s) {sorted(unknown)}; expected {CLASSICAL_METHODS}")
    fixes = flight.gnss if measurements is None else measurements
    report = progress or (lambda _msg: None)
    timings: dict[str, float] = {}
    report("forward filter")
    forward = forward_filter(flight.imu, fixes, config, tuple(outages))
    timings["ekf"] = forward.seconds
    trajectories = {"ekf": ekf_trajectory(forward.records)}
    backward = None
    if "tfs" in methods:
        report("backward filter")
        start = time.perf_counter()
        backward = backward_filter(flight.imu, forward, config)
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
    trajectories = {m: trajectories[m] for m in CLASSICAL_METHODS if m in methods}
    return ClassicalResult(flight, list(outages), forward, backward, trajectories, timings)


def warm_up_flight() -> Flight:
    """Four seconds at rest with a fix every 0.2 s: the smallest flight the whole chain
    runs on, to compile (or load from the cache) the numba kernels before timing."""
    t = np.arange(0.0, 4.0, 0.005)
    imu = ImuData(t, np.zeros((t.size, 3)), np.tile([0.0, 0.0, -9.80665], (t.size, 1)))
    tf = np.arange(0.1, 4.0, 0.2)
    n = tf.size
    ref = (0.5, 0.6, 100.0)
    fixes = PositionFixes(tf, np.full(n, ref[0]), np.full(n, ref[1]), np.full(n, ref[2]),
                          np.ones((n, 3)))
    return Flight("warm-up", imu, fixes, ref)


def warm_up_kernels(config: FilterConfig) -> float:
    """Run the classical chain once on :func:`warm_up_flight`; returns the seconds it took
    (the kernels' compile or cache load, reported apart from every method's time)."""
    start = time.perf_counter()
    run_classical(warm_up_flight(), config)
    return time.perf_counter() - start
