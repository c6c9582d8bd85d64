"""Many flights at once: ``blends batch`` on every core, or on a Dask cluster.

Every run found under a root folder becomes one task; a task loads its flight and runs
:func:`blends.jobs.process_flight`, the same function ``blends filter`` and ``blends
smooth`` use, into ``OUT/<run>/``. Tasks go to an executor that hands back futures: a
local process pool (each worker warms the compiled kernels once, in its initializer) or a
``dask.distributed`` client (the same warm-up as a worker plugin). Results are gathered in
one place, in completion order, into one table (``batch.csv`` and ``batch.json``).

Resuming: a task's key hashes its inputs (path, size and modification time of every input
file), the configuration, the methods, the model's files and the package version. The key
is stored in the flight's ``summary.json`` once all its outputs are written; a flight whose
stored key matches and whose outputs exist is skipped. A flight that fails (a damaged file,
an internal error) is reported with its error and the others go on.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import io
import json
import os
import time
import traceback
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

from blends import __version__
from blends.config import Config, to_dict

SUMMARY = "summary.json"
TABLE_CSV = "batch.csv"
TABLE_JSON = "batch.json"


@dataclasses.dataclass(frozen=True)
class BatchTask:
    """One flight to process; plain data so it pickles to any worker."""

    name: str  # run folder relative to the root, also the output subfolder
    run_dir: str
    out_dir: str
    config: Config
    methods: tuple[str, ...]
    model_dir: str | None
    key: str


# ----------------------------------------------------------------------------- discovery


def discover_runs(root: str | os.PathLike) -> list[tuple[str, Path]]:
    """(name, run folder) of every run under ``root``: the root itself when it is a run,
    the flights of its campaign.json, or the run folders found at any depth (a folder that
    is a run is not searched further). Names are paths relative to ``root``."""
    from blends.data.insane import CAMPAIGN, IMU_SPEC, find_runs, load_campaign

    root = Path(root)
    if not root.is_dir():
        raise NotADirectoryError(f"{root}: not a folder")
    if (root / f"{root.name}_sensors").is_dir() or (root / IMU_SPEC.rel).is_file():
        return [(root.name, root)]
    if (root / CAMPAIGN).exists():
        return [(e.name, root / e.name) for e in load_campaign(root)]
    found: list[tuple[str, Path]] = []

    def walk(folder: Path) -> None:
        runs = find_runs(folder)
        found.extend((p.relative_to(root).as_posix(), p) for p in runs)
        taken = {p.name for p in runs}
        for child in sorted(folder.iterdir()):
            if child.is_dir() and not child.name.startswith(".") and child.name not in taken:
                walk(child)

    walk(root)
    return found


# ----------------------------------------------------------------------------- resuming


def _files_fingerprint(digest, folder: Path) -> None:
    """Sizes and modification times of a run folder's files (or of one .ulg log)."""
    files = [folder] if folder.is_file() else (p for p in folder.rglob("*") if p.is_file())
    for path in sorted(files):
        stat = path.stat()
        digest.update(f"{path.relative_to(folder).as_posix()}\0{stat.st_size}\0"
                      f"{stat.st_mtime_ns}\n".encode())


def model_fingerprint(model_dir: str | os.PathLike | None) -> str:
    """Hash of a checkpoint folder's file contents (weights and JSON are small)."""
    if model_dir is None:
        return "none"
    digest = hashlib.sha256()
    for path in sorted(p for p in Path(model_dir).rglob("*") if p.is_file()):
        digest.update(path.relative_to(model_dir).as_posix().encode() + b"\0")
        digest.update(path.read_bytes())
    return digest.hexdigest()


def task_key(run_dir: Path, config: Config, methods: Sequence[str], model_hash: str) -> str:
    """The resume key: inputs (sizes and mtimes), configuration, methods, model, version."""
    digest = hashlib.sha256()
    digest.update(f"blends {__version__}\n".encode())
    digest.update(json.dumps(to_dict(config), sort_keys=True, default=str).encode())
    digest.update(f"\nmethods {','.join(methods)}\nmodel {model_hash}\n".encode())
    _files_fingerprint(digest, run_dir.resolve())
    return digest.hexdigest()


def _output_names(methods: Sequence[str], model_dir) -> list[str]:
    names = ["ekf", "tfs", "rtss", "blends"] if model_dir else list(methods)
    return [f"{m}.csv" for m in names] + [SUMMARY]


def _is_current(task: BatchTask) -> dict | None:
    """The stored summary when the flight's outputs are complete and its key matches."""
    out = Path(task.out_dir)
    try:
        summary = json.loads((out / SUMMARY).read_text())
    except (OSError, ValueError):
        return None
    if summary.get("batch", {}).get("key") != task.key:
        return None
    if not all((out / n).is_file() for n in _output_names(task.methods, task.model_dir)):
        return None
    return summary


# ----------------------------------------------------------------------------- workers

_MODELS: dict[str, object] = {}  # per worker process: each checkpoint is loaded once


def warm_worker() -> None:
    """Load every compiled kernel once in this process (from the numba cache, or compile
    it): the classical chain and the CSV formatter on 12 s of a vehicle at rest."""
    import numpy as np

    from blends.config import FilterConfig
    from blends.data.flight import Flight
    from blends.evaluation.trajectory_io import _format_rows
    from blends.navigation.sensors import ImuData, PositionFixes
    from blends.pipeline import run_classical

    t = np.arange(0.0, 12.0, 0.01)
    accel = np.tile([0.0, 0.0, -9.81], (t.size, 1))  # FRD specific force at rest
    fix_t = t[::20]
    lat, lon, alt = np.radians(47.0), np.radians(8.0), 400.0
    fixes = PositionFixes(fix_t, np.full(fix_t.size, lat), np.full(fix_t.size, lon),
                          np.full(fix_t.size, alt), np.ones((fix_t.size, 3)))
    flight = Flight("warm-up", ImuData(t, np.zeros_like(accel), accel), fixes, (lat, lon, alt))
    run_classical(flight, FilterConfig(), [(6.0, 7.0)])
    _format_rows(np.array([0.0]), np.zeros((1, 15)))


# glibc mallopt parameters, and the sizes used: a flight's arrays are tens of MB.
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
_MMAP_THRESHOLD_BYTES = 64 << 20
_TRIM_THRESHOLD_BYTES = 256 << 20


def heap_for_large_arrays() -> bool:
    """Serve large arrays from the heap again in a Dask worker; True if glibc took it.

    Dask's nanny starts workers with MALLOC_TRIM_THRESHOLD_ set, and setting it turns off
    glibc's dynamic mmap threshold: every array above 128 kB is then mapped and unmapped
    afresh, page faults included, which makes a flight slower than in a process pool
    worker (docs/performance.md). Raising both thresholds restores the pool's behaviour.
    """
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("c")
    if not name:
        return False
    try:
        libc = ctypes.CDLL(name)
        return bool(libc.mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD_BYTES)
                    and libc.mallopt(_M_TRIM_THRESHOLD, _TRIM_THRESHOLD_BYTES))
    except (OSError, AttributeError):  # not glibc (macOS, musl): nothing to restore
        return False


def _exit_with_parent(parent: int, period_s: float = 1.0) -> None:
    """End this worker when the process that started it is gone (killed batch): orphaned
    workers would otherwise keep processing, even beside a resumed batch."""
    import threading

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(period_s)
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def _local_worker_init(parent: int) -> None:
    _exit_with_parent(parent)
    warm_worker()


def _model(model_dir: str | None, config: Config):
    """The worker's copy of a model, loaded and warmed up once (under numba's JIT, the
    BLENDS kernels compiled)."""
    if model_dir is None:
        return None
    if model_dir not in _MODELS:
        from blends.experiment import load_model, warm_up

        _MODELS[model_dir] = load_model(model_dir)
        warm_up(_MODELS[model_dir], config)
    return _MODELS[model_dir]


def run_task(task: BatchTask) -> dict:
    """Process one flight; never raises: a failure comes back as the row's error."""
    from blends.data.runs import load_run
    from blends.evaluation.trajectory_io import atomic_open
    from blends.jobs import process_flight

    start = time.perf_counter()
    row = {"flight": task.name, "run": task.run_dir, "out": task.out_dir,
           "worker": f"{os.uname().nodename}:{os.getpid()}"}
    try:
        load_start = time.perf_counter()
        flight = load_run(task.run_dir)
        read_s = time.perf_counter() - load_start
        # The worker's kernels were loaded once when it started (warm_worker), and its
        # model warmed up when it loaded the model.
        job = process_flight(flight, task.config, task.out_dir, (), task.methods,
                             model=_model(task.model_dir, task.config), warm_up=False)
        summary = dict(job.summary)
        summary["batch"] = {"key": task.key, "read_s": read_s,
                            "duration_s": flight.duration_s}
        # Written last: a flight interrupted before this line is redone on resume.
        with atomic_open(Path(task.out_dir) / SUMMARY, "w") as fh:
            json.dump(summary, fh, indent=2, default=float)
        row.update(status="done", **_summary_figures(summary))
    except Exception as exc:  # noqa: BLE001 - one flight's failure must not stop the batch
        row.update(status="failed", error=f"{type(exc).__name__}: {exc}",
                   traceback=traceback.format_exc())
    row["wall_s"] = time.perf_counter() - start
    return row


def _summary_figures(summary: dict) -> dict:
    """Duration, verdict, PRMSE and stage times of one flight's summary.json."""
    metrics = summary.get("metrics") or {}
    prmse = {m: (v.get("prmse") or {}).get("3d")
             for m, v in (metrics.get("methods") or {}).items()}
    quality = summary.get("quality") or {}
    batch = summary.get("batch") or {}
    return {"duration_s": batch.get("duration_s", metrics.get("duration_s")),
            "verdict": quality.get("verdict"), "prmse_3d_m": prmse,
            "timings_s": summary.get("timings_s") or {}, "read_s": batch.get("read_s")}


# ----------------------------------------------------------------------------- executors


_THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
                     "NUMBA_NUM_THREADS")


class LocalExecutor:
    """A process pool of ``jobs`` workers, each warmed once by its initializer."""

    def __init__(self, jobs: int):
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        # One BLAS/OpenMP thread per worker: the workers already fill the cores. The
        # variables must be in the environment the workers are spawned with (they read
        # them when numpy loads), so they stay set until close().
        self._saved_env = {v: os.environ.get(v) for v in _THREAD_VARIABLES}
        for var in _THREAD_VARIABLES:
            os.environ.setdefault(var, "1")
        # spawn: a clean interpreter per worker, whatever threads the parent runs.
        self._pool = ProcessPoolExecutor(max_workers=jobs, initializer=_local_worker_init,
                                         initargs=(os.getpid(),),
                                         mp_context=multiprocessing.get_context("spawn"))
        self.workers = jobs

    def submit(self, fn, *args):
        return self._pool.submit(fn, *args)

    def as_completed(self, futures) -> Iterator:
        from concurrent.futures import as_completed

        return as_completed(futures)

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)
        for var, value in self._saved_env.items():
            if value is None:
                os.environ.pop(var, None)
            else:
                os.environ[var] = value


class DaskExecutor:
    """A ``dask.distributed`` client on an existing scheduler (an address such as
    ``tcp://host:8786``, or a Cluster object); every worker is warmed once by a plugin."""

    def __init__(self, scheduler):
        try:
            from distributed import Client, WorkerPlugin
        except ImportError as exc:
            raise ImportError("--scheduler needs dask.distributed: pip install "
                              "'blends[cluster]'") from exc

        class WarmKernels(WorkerPlugin):
            name = "blends-warm-kernels"

            def setup(self, worker):
                heap_for_large_arrays()
                warm_worker()

        self._client = Client(scheduler)
        self._client.register_plugin(WarmKernels())
        self.workers = len(self._client.scheduler_info(n_workers=-1)["workers"])

    def submit(self, fn, *args):
        return self._client.submit(fn, *args, pure=False)

    def as_completed(self, futures) -> Iterator:
        from distributed import as_completed

        return as_completed(futures)

    def close(self) -> None:
        self._client.close()


def make_executor(jobs: int | None = None, scheduler=None):
    if scheduler is not None:
        return DaskExecutor(scheduler)
    return LocalExecutor(jobs or os.cpu_count() or 1)


def map_unordered(fn: Callable, arg_tuples: Sequence[tuple], executor
                  ) -> Iterator[tuple[int, object]]:
    """(index, fn(*args)) for every args tuple, one task each, as the tasks finish."""
    futures = {executor.submit(fn, *args): i for i, args in enumerate(arg_tuples)}
    for future in executor.as_completed(list(futures)):
        yield futures[future], future.result()


def map_ordered(fn: Callable, arg_tuples: Sequence[tuple], *, jobs: int | None = None,
                scheduler=None) -> list:
    """[fn(*args) for args in arg_tuples] on the local pool or the cluster."""
    if not arg_tuples:
        return []
    executor = make_executor(jobs, scheduler)
    try:
        results: list = [None] * len(arg_tuples)
        for i, value in map_unordered(fn, arg_tuples, executor):
            results[i] = value
        return results
    finally:
        executor.close()


# ----------------------------------------------------------------------------- the batch


@dataclasses.dataclass
class BatchResult:
    rows: list[dict]
    paths: dict[str, Path]
    workers: int
    wall_s: float

    def count(self, status: str) -> int:
        return sum(r["status"] == status for r in self.rows)


def plan_batch(root, out_dir, config: Config, methods: Sequence[str] = ("ekf", "tfs", "rtss"),
               model_dir=None) -> list[BatchTask]:
    """One task per run under ``root``, outputs in ``out_dir/<name>/``."""
    model_hash = model_fingerprint(model_dir)
    out = Path(out_dir)
    model = None if model_dir is None else str(Path(model_dir).resolve())
    return [BatchTask(name, str(run), str(out / name), config, tuple(methods), model,
                      task_key(run, config, methods, model_hash))
            for name, run in discover_runs(root)]


def run_batch(root, out_dir, config: Config, methods: Sequence[str] = ("ekf", "tfs", "rtss"),
              model_dir=None, *, jobs: int | None = None, scheduler=None,
              progress: Callable[[dict, int, int], None] | None = None) -> BatchResult:
    """Process every run under ``root`` (skipping current ones); write the table.

    ``progress(row, done, total)`` is called as each flight is skipped or finishes.
    """
    start = time.perf_counter()
    tasks = plan_batch(root, out_dir, config, methods, model_dir)
    if not tasks:
        raise FileNotFoundError(f"{root}: no INSANE run folders and no campaign.json")
    report = progress or (lambda _row, _done, _total: None)
    rows: list[dict | None] = [None] * len(tasks)
    todo = []
    for i, task in enumerate(tasks):
        summary = _is_current(task)
        if summary is None:
            todo.append(i)
            continue
        rows[i] = {"flight": task.name, "run": task.run_dir, "out": task.out_dir,
                   "status": "skipped", **_summary_figures(summary)}
        report(rows[i], sum(r is not None for r in rows), len(tasks))
    workers = 0
    if todo:
        executor = make_executor(jobs, scheduler)
        workers = executor.workers
        try:
            for j, row in map_unordered(run_task, [(tasks[i],) for i in todo], executor):
                rows[todo[j]] = row
                report(row, sum(r is not None for r in rows), len(tasks))
        finally:
            executor.close()
    result_rows = [r for r in rows if r is not None]
    paths = write_table(out_dir, result_rows)
    return BatchResult(result_rows, paths, workers, time.perf_counter() - start)


# ----------------------------------------------------------------------------- the table

_STAGES = ("ekf", "backward", "tfs", "rtss", "blends")


def table_rows(rows: Sequence[dict]) -> tuple[list[str], list[list]]:
    """Header and rows of the flat CSV table."""
    methods = sorted({m for r in rows for m in (r.get("prmse_3d_m") or {})},
                     key=lambda m: (m not in _STAGES, _STAGES.index(m) if m in _STAGES else 0,
                                    m))
    header = (["flight", "status", "duration_s", "verdict", "wall_s", "read_s"]
              + [f"prmse_3d_{m}_m" for m in methods] + [f"{s}_s" for s in _STAGES]
              + ["error", "out"])
    out = []
    for r in rows:
        verdict = r.get("verdict")
        out.append([r["flight"], r["status"], r.get("duration_s"),
                    verdict if isinstance(verdict, str) or verdict is None
                    else "; ".join(map(str, verdict)),
                    r.get("wall_s"), r.get("read_s")]
                   + [(r.get("prmse_3d_m") or {}).get(m) for m in methods]
                   + [(r.get("timings_s") or {}).get(s) for s in _STAGES]
                   + [r.get("error"), r["out"]])
    return header, out


def write_table(out_dir, rows: Sequence[dict]) -> dict[str, Path]:
    """``batch.csv`` and ``batch.json`` in ``out_dir``, written atomically."""
    from blends.evaluation.trajectory_io import atomic_open

    out = Path(out_dir)
    header, body = table_rows(rows)
    text = io.StringIO()
    writer = csv.writer(text, lineterminator="\n")
    writer.writerow(header)
    writer.writerows(["" if v is None else (f"{v:.6g}" if isinstance(v, float) else v)
                      for v in row] for row in body)
    paths = {"csv": out / TABLE_CSV, "json": out / TABLE_JSON}
    with atomic_open(paths["csv"], "w", newline="") as fh:
        fh.write(text.getvalue())
    with atomic_open(paths["json"], "w") as fh:
        json.dump({"flights": list(rows)}, fh, indent=2, default=float)
    return paths
