#!/usr/bin/env python
"""Speed and memory of the classical chain: forward filter, backward filter, TFS, RTSS.

    python benchmarks/bench_filters.py                  # the one-hour flight (a few minutes)
    python benchmarks/bench_filters.py --duration 600   # shorter flight, same report

The flight is the project's simulator's ``consistent_flight`` (200 Hz IMU, 5 Hz GNSS,
"mixed" circles / figure-eights / survey lines) with several GNSS outages. Every
measurement runs in a fresh worker process, on one core (BLAS, OpenMP and numba threads
set to 1):

* compiled: the numba kernels (cache warm), each stage repeated ``--repeats`` times;
  the figure is the median (min in brackets). The numpy references of the TFS
  (vectorized) and RTSS (vectorized gains, Python loop) run on the same records.
* numpy twin: the same source with NUMBA_DISABLE_JIT=1. Plain Python per IMU sample is
  about a thousand times slower, so it runs on the first ``--numpy-seconds`` of the
  flight; its per-sample (per-epoch) cost is extrapolated linearly to the whole flight.
  The forward filter's alignment (heading bank over the first seconds) is a fixed cost,
  so it is extrapolated as alignment + engine cost per sample x samples.
* memory: peak resident set (VmHWM from /proc, reset before each stage through
  /proc/self/clear_refs; ru_maxrss where that is unavailable) in a worker that holds the
  flight and every stage's output, as the pipeline does. "stage" is the peak growth
  during that stage over the memory held before it; "process" is the process peak.
* compile: first call of every stage in a fresh process with an empty cache folder
  (XDG_CACHE_HOME: the ahead-of-time build of blends.kernels, or numba's JIT compile with
  BLENDS_KERNELS=jit set by the caller) and again in a second fresh process on that cache
  (the cached load), each minus the warm call time.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # one core, before numpy is imported

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import resource  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

STAGES = ("forward", "backward", "tfs", "rtss")
HOUR_OUTAGES = ((600.0, 10.0), (1500.0, 30.0), (2400.0, 60.0), (3000.0, 120.0))


# ----------------------------------------------------------------------------- the flight



def bench_config(cov_rate):
    """The default filter, less the PX4 latency: consistent_flight's fixes have none."""
    from blends.config import FilterConfig

    config = FilterConfig(gnss_latency_s=0.0)
    return dataclasses.replace(config, covariance_rate_hz=cov_rate) if cov_rate else config

def outages_for(duration: float) -> list[tuple[float, float]]:
    """The hour's outages (START, DURATION after the first sample), scaled to the flight."""
    scale = min(1.0, duration / 3600.0)
    return [(s * scale, d * scale) for s, d in HOUR_OUTAGES]


def make_flight(duration: float, seed: int, path: Path) -> dict:
    from blends.data.simulator import consistent_flight

    start = time.perf_counter()
    fl = consistent_flight(duration, bench_config(None), seed=seed, motion="mixed")
    np.savez(path, t=fl.imu.t, gyro=fl.imu.gyro, accel=fl.imu.accel, gt=fl.gnss.t,
             lat=fl.gnss.lat, lon=fl.gnss.lon, alt=fl.gnss.alt, var=fl.gnss.var_ned,
             truth_t=fl.truth.t, truth_p=fl.truth.p_ned, ref=np.asarray(fl.ref))
    return {"imu_samples": int(fl.imu.t.size), "gnss_fixes": int(fl.gnss.t.size),
            "duration_s": float(fl.duration_s), "simulate_s": time.perf_counter() - start}


def load_flight(path: Path, seconds: float | None = None):
    from blends.navigation.sensors import ImuData, PositionFixes

    z = np.load(path)
    t = z["t"]
    end = t[0] + seconds if seconds else t[-1]
    s = t <= end
    g = z["gt"] <= end
    imu = ImuData(t[s].copy(), z["gyro"][s].copy(), z["accel"][s].copy())
    gnss = PositionFixes(z["gt"][g].copy(), z["lat"][g].copy(), z["lon"][g].copy(),
                         z["alt"][g].copy(), z["var"][g].copy())
    truth = (z["truth_t"], z["truth_p"], tuple(z["ref"]))
    return imu, gnss, truth


def absolute(imu, outages):
    t0 = float(imu.t[0])
    dur = float(imu.t[-1] - imu.t[0])
    return tuple((t0 + s, t0 + s + d) for s, d in outages if s + d <= dur)


# ----------------------------------------------------------------------------- memory


def _status_kb(field: str) -> int | None:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1])
    except OSError:
        pass
    return None


def _reset_peak() -> bool:
    try:
        Path("/proc/self/clear_refs").write_text("5")  # resets VmHWM (Linux >= 4.0)
        return True
    except OSError:
        return False


def _rss_mb() -> float:
    kb = _status_kb("VmRSS")
    return float("nan") if kb is None else kb / 1024.0


def _peak_mb() -> float:
    kb = _status_kb("VmHWM")
    if kb is None:
        kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return kb / 1024.0


# ----------------------------------------------------------------------------- workers


def _chain(imu, gnss, config, outages, timer=time.perf_counter):
    """Run the four stages; return their outputs and wall times (and the engine pass)."""
    from blends.navigation.filters import backward_filter, forward_filter, run_filter
    from blends.navigation.smoothers import rtss, tfs

    times = {}
    a = timer()
    fwd = forward_filter(imu, gnss, config, outages)
    times["forward"] = timer() - a
    a = timer()
    bwd = backward_filter(imu, fwd, config)
    times["backward"] = timer() - a
    a = timer()
    s_tfs = tfs(fwd.records, bwd)
    times["tfs"] = timer() - a
    a = timer()
    s_rtss = rtss(fwd.records)
    times["rtss"] = timer() - a
    # The forward filter's engine pass alone (the rest is alignment and preparation).
    P0 = np.diag(fwd.alignment.sigma0**2)
    a = timer()
    run_filter(imu, fwd.fixes, fwd.epochs, fwd.alignment.x0, P0, config, imu.t[0], imu.t[-1])
    times["forward_engine"] = timer() - a
    return (fwd, bwd, s_tfs, s_rtss), times


def _accuracy(outputs, truth, outages) -> dict:
    from blends.navigation import earth
    from blends.navigation.state import boxplus

    fwd, _, s_tfs, s_rtss = outputs
    t_truth, p_truth, ref = truth
    rec = fwd.records
    out = {}
    for name, x in (("ekf", boxplus(rec.x_post, rec.dx_post)), ("tfs", s_tfs.x),
                    ("rtss", s_rtss.x)):
        p = earth.geodetic_to_ned(x[:, 0], x[:, 1], x[:, 2], ref)
        pt = np.column_stack([np.interp(rec.t, t_truth, p_truth[:, j]) for j in range(3)])
        e2 = ((p - pt) ** 2).sum(axis=1)
        inside = np.zeros(rec.t.size, dtype=bool)
        for a, b in outages:
            inside |= (rec.t >= a) & (rec.t < b)
        out[name] = {"prmse_3d_m": float(np.sqrt(e2.mean())),
                     "prmse_3d_outage_m": float(np.sqrt(e2[inside].mean())) if inside.any()
                     else float("nan")}
    return out


def worker_compiled(args) -> dict:
    from blends.navigation.smoothers import _rtss_numpy, _tfs_numpy
    from blends.navigation.state import boxminus, boxplus

    config = bench_config(args.cov_rate)
    imu, gnss, truth = load_flight(Path(args.flight))
    outages = absolute(imu, args.outages)
    # Warm up on a short slice: cache loading and first-call dispatch are not the chain.
    w_imu, w_gnss, _ = load_flight(Path(args.flight), 60.0)
    _chain(w_imu, w_gnss, config, ())
    runs = []
    outputs = None
    for _ in range(args.repeats):
        outputs, times = _chain(imu, gnss, config, outages)
        runs.append(times)
    fwd, bwd, _, _ = outputs
    ref = {"tfs_numpy": [], "rtss_numpy": []}
    for _ in range(max(1, min(args.repeats, 3))):
        a = time.perf_counter()
        _tfs_numpy(fwd.records, bwd, boxplus, boxminus)
        ref["tfs_numpy"].append(time.perf_counter() - a)
        a = time.perf_counter()
        _rtss_numpy(fwd.records)
        ref["rtss_numpy"].append(time.perf_counter() - a)
    return {"runs": runs, "numpy_reference": ref, "epochs": len(fwd.records),
            "samples": int(imu.t.size), "duration_s": float(imu.t[-1] - imu.t[0]),
            "accuracy": _accuracy(outputs, truth, outages),
            "covariance_rate_hz": config.covariance_rate_hz}


def worker_memory(args) -> dict:
    from blends.navigation.filters import backward_filter, forward_filter
    from blends.navigation.smoothers import rtss, tfs

    config = bench_config(args.cov_rate)
    w_imu, w_gnss, _ = load_flight(Path(args.flight), 60.0)
    _chain(w_imu, w_gnss, config, ())  # compiled code and caches resident first
    del w_imu, w_gnss
    base = _rss_mb()
    imu, gnss, _ = load_flight(Path(args.flight))
    outages = absolute(imu, args.outages)
    flight_mb = _rss_mb() - base
    resettable = _reset_peak()
    held = {}
    stage_mb = {}
    steps = (("forward", lambda: forward_filter(imu, gnss, config, outages)),
             ("backward", lambda: backward_filter(imu, held["forward"], config)),
             ("tfs", lambda: tfs(held["forward"].records, held["backward"])),
             ("rtss", lambda: rtss(held["forward"].records)))
    for name, fn in steps:
        before = _rss_mb()
        if resettable:
            _reset_peak()
        held[name] = fn()
        stage_mb[name] = _peak_mb() - before
    return {"stage_peak_growth_mb": stage_mb, "flight_mb": flight_mb,
            "process_peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
            "held_after_chain_mb": _rss_mb(), "baseline_mb": base,
            "method": "VmHWM reset per stage" if resettable else "ru_maxrss"}


def worker_numpy(args) -> dict:
    """The NUMBA_DISABLE_JIT=1 twin on the first --numpy-seconds of the flight."""
    import numba


    assert numba.config.DISABLE_JIT, "run with NUMBA_DISABLE_JIT=1"
    config = bench_config(args.cov_rate)
    imu, gnss, _ = load_flight(Path(args.flight), args.numpy_seconds)
    runs = []
    for _ in range(args.numpy_repeats):
        outputs, times = _chain(imu, gnss, config, ())
        runs.append(times)
    return {"runs": runs, "epochs": len(outputs[0].records), "samples": int(imu.t.size),
            "duration_s": float(imu.t[-1] - imu.t[0])}


def worker_compile(args) -> dict:
    """First and second call of every stage in this (fresh) process."""

    config = bench_config(args.cov_rate)
    imu, gnss, _ = load_flight(Path(args.flight), 60.0)
    _, first = _chain(imu, gnss, config, ())
    _, second = _chain(imu, gnss, config, ())
    return {"first": first, "second": second}


WORKERS = {"compiled": worker_compiled, "memory": worker_memory, "numpy": worker_numpy,
           "compile": worker_compile}


def run_worker(kind: str, args, extra_env: dict | None = None) -> dict:
    env = dict(os.environ, **(extra_env or {}))
    cmd = [sys.executable, __file__, "--worker", kind, "--flight", args.flight,
           "--repeats", str(args.repeats), "--numpy-seconds", str(args.numpy_seconds),
           "--numpy-repeats", str(args.numpy_repeats),
           "--outages-json", json.dumps(args.outages)]
    if args.cov_rate:
        cmd += ["--cov-rate", str(args.cov_rate)]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"worker {kind} failed:\n{proc.stderr[-4000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


# ----------------------------------------------------------------------------- report


def _med(values) -> float:
    return float(np.median(values))


def report(info, compiled, numpy_twin, memory, compile_cold, compile_cached, args) -> str:
    dur = compiled["duration_s"]
    n = compiled["samples"]
    k = compiled["epochs"]
    lines = []
    w = lines.append
    w(f"BLENDS classical chain benchmark ({platform.python_version()}, numpy "
      f"{np.__version__}, {platform.machine()}, one core)")
    w(f"flight: consistent_flight 'mixed', {dur:.0f} s, {n} IMU samples (200 Hz), "
      f"{info['gnss_fixes']} GNSS fixes (5 Hz), {k} record epochs, outages "
      + ", ".join(f"{s:g}:{d:g}" for s, d in args.outages)
      + f"; covariance at {compiled['covariance_rate_hz']:g} Hz")
    w("")
    w(f"compiled (numba, cache warm), median [min] of {args.repeats} runs")
    w(f"  {'stage':<16}{'wall s':>16}{'x real time':>13}{'us/sample':>11}{'us/epoch':>10}")
    total_med = 0.0
    for stage in STAGES + ("forward_engine",):
        vals = [r[stage] for r in compiled["runs"]]
        med = _med(vals)
        if stage in STAGES:
            total_med += med
        label = "  (engine pass)" if stage == "forward_engine" else stage
        w(f"  {label:<16}{med:>9.3f} [{min(vals):.3f}]{dur / med:>12.0f}x"
          f"{med / n * 1e6:>11.3f}{med / k * 1e6:>10.1f}")
    w(f"  {'chain total':<16}{total_med:>9.3f}        {dur / total_med:>12.0f}x"
      f"{total_med / n * 1e6:>11.3f}")
    ref = compiled["numpy_reference"]
    for name, key, stage in (("TFS", "tfs_numpy", "tfs"), ("RTSS", "rtss_numpy", "rtss")):
        med = _med(ref[key])
        comp = _med([r[stage] for r in compiled["runs"]])
        w(f"  numpy reference {name:<5} (vectorized, same records): {med:.3f} s "
          f"({dur / med:.0f}x real time), compiled kernel {med / comp:.1f}x faster")
    w("")
    nt = numpy_twin
    nd, nn, nk = nt["duration_s"], nt["samples"], nt["epochs"]
    w(f"numpy twin (NUMBA_DISABLE_JIT=1) on the first {nd:.0f} s ({nn} samples, {nk} epochs), "
      f"median of {args.numpy_repeats}; extrapolated to {dur:.0f} s")
    w(f"  {'stage':<16}{'wall s':>9}{'us/sample':>11}{'extrap. s':>11}{'x real time':>13}"
      f"{'compiled speed-up':>19}")
    twin_total = 0.0
    for stage in STAGES + ("forward_engine",):
        med = _med([r[stage] for r in nt["runs"]])
        if stage == "forward":
            eng = _med([r["forward_engine"] for r in nt["runs"]])
            extrap = (med - eng) + eng / nn * n  # alignment is a fixed cost
        elif stage in ("tfs", "rtss"):
            extrap = med / nk * k
        else:
            extrap = med / nn * n
        if stage in STAGES:
            twin_total += extrap
        comp = _med([r[stage] for r in compiled["runs"]])
        label = "  (engine pass)" if stage == "forward_engine" else stage
        w(f"  {label:<16}{med:>9.2f}{med / nn * 1e6:>11.1f}{extrap:>11.0f}{dur / extrap:>12.1f}x"
          f"{extrap / comp:>18.0f}x")
    w(f"  {'chain total':<16}{'':>9}{'':>11}{twin_total:>11.0f}{dur / twin_total:>12.1f}x"
      f"{twin_total / total_med:>18.0f}x")
    w("")
    m = memory
    w(f"peak memory ({m['method']}; resident set, MiB)")
    w(f"  flight arrays {m['flight_mb']:.0f}; stage peak growth: "
      + ", ".join(f"{s} {m['stage_peak_growth_mb'][s]:.0f}" for s in STAGES))
    w(f"  held after the chain (flight, all records and trajectories, interpreter, compiled "
      f"code) {m['held_after_chain_mb']:.0f}; process peak {m['process_peak_mb']:.0f}")
    w("")
    w("compile (first call minus warm call, 60 s slice, fresh processes)")
    for label, c in (("cold, empty cache folder", compile_cold),
                     ("cached, second process", compile_cached)):
        parts = {s: c["first"][s] - c["second"][s] for s in STAGES}
        w(f"  {label:<28} total {sum(parts.values()):6.2f} s  ("
          + ", ".join(f"{s} {v:.2f}" for s, v in parts.items()) + ")")
    w("")
    acc = compiled["accuracy"]
    w("accuracy against the truth (3D PRMSE, whole flight / inside outages, m): "
      + "; ".join(f"{mth} {a['prmse_3d_m']:.3f} / {a['prmse_3d_outage_m']:.3f}"
                  for mth, a in acc.items()))
    fwd_x = dur / _med([r["forward"] for r in compiled["runs"]])
    w("")
    w(f"targets: forward >= 3000x real time: {fwd_x:.0f}x "
      f"{'met' if fwd_x >= 3000 else 'NOT met'}; chain >= 1000x: {dur / total_med:.0f}x "
      f"{'met' if dur / total_med >= 1000 else 'NOT met'}; peak memory < 1024 MiB: "
      f"{m['process_peak_mb']:.0f} MiB {'met' if m['process_peak_mb'] < 1024 else 'NOT met'}")
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--duration", type=float, default=3600.0, help="flight length [s]")
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--repeats", type=int, default=5, help="compiled runs per stage")
    p.add_argument("--numpy-seconds", type=float, default=60.0,
                   help="length of the slice the numpy twin runs on [s]")
    p.add_argument("--numpy-repeats", type=int, default=3)
    p.add_argument("--cov-rate", type=float, default=None,
                   help="covariance_rate_hz (default: the FilterConfig default)")
    p.add_argument("--json", type=Path, help="also write all measurements here")
    p.add_argument("--worker", choices=sorted(WORKERS), help=argparse.SUPPRESS)
    p.add_argument("--flight", help=argparse.SUPPRESS)
    p.add_argument("--outages-json", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.worker:
        args.outages = [tuple(o) for o in json.loads(args.outages_json)]
        print(json.dumps(WORKERS[args.worker](args)))
        return

    args.outages = outages_for(args.duration)
    with tempfile.TemporaryDirectory(prefix="bench_filters_") as tmp:
        args.flight = str(Path(tmp) / "flight.npz")
        print(f"simulating a {args.duration:.0f} s flight ...", file=sys.stderr)
        info = make_flight(args.duration, args.seed, Path(args.flight))
        print("compile: cold and cached ...", file=sys.stderr)
        cache = Path(tmp) / "kernel_cache"
        cache.mkdir()
        cold = run_worker("compile", args, {"XDG_CACHE_HOME": str(cache)})
        cached = run_worker("compile", args, {"XDG_CACHE_HOME": str(cache)})
        print("compiled timings ...", file=sys.stderr)
        compiled = run_worker("compiled", args)
        print("memory ...", file=sys.stderr)
        memory = run_worker("memory", args)
        print(f"numpy twin on {args.numpy_seconds:g} s ...", file=sys.stderr)
        twin = run_worker("numpy", args, {"NUMBA_DISABLE_JIT": "1"})
    text = report(info, compiled, twin, memory, cold, cached, args)
    print(text)
    if args.json:
        args.json.write_text(json.dumps({"flight": info, "compiled": compiled, "numpy": twin,
                                         "memory": memory, "compile_cold": cold,
                                         "compile_cached": cached}, indent=1))


if __name__ == "__main__":
    main()
