"""The ``blends`` command line: a thin layer over the library.

Each command parses its options, calls one library function and reports; errors the user
can fix (bad files, bad options) are printed as one clear message with exit code 2.
"""

from __future__ import annotations

import sys

import click

from blends import __version__


class UserError(click.ClickException):
    exit_code = 2


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="blends")
def cli() -> None:
    """BLENDS: post-processing INS/GNSS navigation with EKF, TFS, RTSS and learned smoothing."""


def _load_config(path):
    from blends.config import Config, ConfigError

    try:
        return Config.from_file(path) if path else Config()
    except ConfigError as exc:
        raise UserError(str(exc)) from exc


def _check_model_base(model_dir, config):
    """A model runs only on the filter base it was trained on (15 states or the GNSS
    error states), whatever --any-filter-config says."""
    from blends.experiment import model_base_mismatch

    why = model_base_mismatch(model_dir, config.filter) if model_dir else None
    if why:
        raise UserError(why)


def _parse_outages(values):
    from blends.pipeline import parse_outage

    try:
        return [parse_outage(v) for v in values]
    except ValueError as exc:
        raise UserError(str(exc)) from exc


def _load_run(run_dir, policy="error"):
    """An INSANE run folder or a PX4 .ulg log; the loader's warnings go to the console."""
    from rich.console import Console
    from rich.markup import escape

    from blends.data.runs import InputFormatError, load_run

    try:
        flight = load_run(run_dir, timestamp_policy=policy)
    except (InputFormatError, FileNotFoundError, NotADirectoryError) as exc:
        raise UserError(str(exc)) from exc
    for warning in flight.meta.get("load_report", {}).get("warnings", []):
        Console(stderr=True).print(f"[yellow]warning:[/] {escape(warning)}", highlight=False)
    return flight


def _parse_methods(methods: str) -> list[str]:
    from blends.pipeline import CLASSICAL_METHODS

    wanted = [m.strip().lower() for m in methods.split(",") if m.strip()]
    bad = sorted(set(wanted) - set(CLASSICAL_METHODS))
    if bad or not wanted:
        raise UserError(f"--methods: unknown {bad or 'empty list'}; choose from "
                        f"{', '.join(CLASSICAL_METHODS)}")
    return wanted


def _user_errors():
    """The library's errors a user can fix (input, configuration, output folder)."""
    from blends.data.plausibility import PlausibilityError
    from blends.navigation.alignment import AlignmentError
    from blends.navigation.sensors import FlightDataError
    from blends.outputs import OutputError
    from blends.pipeline import SegmentError

    return (PlausibilityError, AlignmentError, SegmentError, OutputError, FlightDataError)


def _check_out(out_dir, *inputs, overwrite=True):
    from blends.outputs import OutputError, check_out_dir

    try:
        check_out_dir(out_dir, *inputs, overwrite=overwrite)
    except OutputError as exc:
        raise UserError(str(exc)) from exc


def _run_job(flight, *args, **kwargs):
    from blends.jobs import process_flight

    try:
        return process_flight(flight, *args, **kwargs)
    except _user_errors() as exc:
        raise UserError(str(exc)) from exc


def _verdict_exit(console, reasons: list[str], force: bool, shown: bool = False) -> None:
    """Exit 3 when a verdict failed (outputs are written), unless --force."""
    if not reasons:
        return
    for reason in [] if shown else reasons:
        console.print(f"not trustworthy: {reason}", markup=False)
    if force:
        console.print("[yellow]warning:[/] --force: exit status 0 although the verdict failed")
        return
    console.print("exit status 3: the outputs are written; summary.json says why "
                  "(--force exits 0)")
    sys.exit(3)


def _print_table(metrics, title="PRMSE [m] and improvement over the EKF"):
    from rich.console import Console

    from blends.evaluation.report import paper_table_rich

    Console(width=max(120, Console().width)).print(paper_table_rich(metrics, title=title))


def _print_outage_table(metrics):
    from rich.console import Console

    from blends.evaluation.report import outage_table, table_rich

    Console(width=max(120, Console().width)).print(
        table_rich(outage_table(metrics), "Inside the outages: PRMSE and horizontal error [m]"))


@cli.command("filter")
@click.argument("run_dir", type=click.Path(exists=True))
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False),
              help="Folder for ekf.csv, tfs.csv, rtss.csv and summary.json.")
@click.option("--outage", "outages", multiple=True, metavar="START:DURATION",
              help="Withhold GNSS from START for DURATION seconds after the first IMU "
                   "sample; repeatable.")
@click.option("--methods", default="ekf,tfs,rtss", show_default=True,
              help="Comma-separated subset of ekf, tfs, rtss.")
@click.option("--config", "config_file", type=click.Path(exists=True, dir_okay=False),
              help="YAML or JSON configuration (human units).")
@click.option("--timestamps", type=click.Choice(["error", "drop"]), default="error",
              show_default=True, help="What to do with duplicate or backward timestamps.")
@click.option("--imu-rate", is_flag=True,
              help="Write the trajectories at the IMU sample times (default: record epochs).")
@click.option("--force", is_flag=True, help="Exit 0 even when the quality verdict fails.")
def filter_command(run_dir, out_dir, outages, methods, config_file, timestamps, imu_rate,
                   force):
    """Run the EKF and the classical smoothers on one run (INSANE folder or PX4 .ulg)."""
    from rich.console import Console

    from blends.pipeline import absolute_outages
    from blends.progress import StageProgress

    console = Console(stderr=True)
    config = _load_config(config_file)
    wanted = _parse_methods(methods)
    _check_out(out_dir, run_dir)
    flight = _load_run(run_dir, timestamps)
    try:
        intervals = absolute_outages(flight, _parse_outages(outages))
    except ValueError as exc:
        raise UserError(str(exc)) from exc
    with StageProgress(console, f"{flight.name}: loaded") as progress:
        job = _run_job(flight, config, out_dir, intervals, wanted, imu_rate=imu_rate,
                       progress=lambda msg: progress(f"{flight.name}: {msg}"))
    _report_job(console, job, force)


def _report_job(console, job, force):
    from blends.quality import format_quality, verdict_ok

    if job.metrics is not None:
        _print_table({"flights": {job.flight.name: job.metrics}})
        if job.metrics.get("outages"):
            _print_outage_table({"flights": {job.flight.name: job.metrics}})
    sep = job.summary["quality"]["separation"]
    if sep:
        console.print("forward/backward separation outside ±3σ: " + ", ".join(
            f"{a.upper()} {100 * sep[a]['fraction_outside']:.1f} %" for a in "ned"
            if sep[a]["fraction_outside"] is not None) + " of epochs (consistent: ~0.3 %)")
    for name, path in job.paths.items():
        console.print(f"{name:>6}: {path}  ({job.timings.get(name, 0.0):.2f} s)")
    if "warm_up_s" in job.timings:
        console.print(f"(kernels compiled or loaded first: {job.timings['warm_up_s']:.1f} "
                      "s, charged to no method)")
    quality = job.summary["quality"]
    for warning in quality["warnings"]:
        console.print(f"[yellow]warning:[/] {warning}")
    for line in format_quality(quality):
        console.print(line, markup=False)
    _verdict_exit(console, [] if verdict_ok(quality) else quality["verdict"], force, shown=True)


@cli.command("batch")
@click.argument("root", type=click.Path(exists=True, file_okay=False))
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False),
              help="Folder for OUT/<run>/ outputs and the batch.csv / batch.json table.")
@click.option("--jobs", type=click.IntRange(min=1), default=None,
              help="Worker processes (default: every core).")
@click.option("--scheduler", default=None, metavar="ADDRESS",
              help="Run on a Dask distributed cluster (tcp://host:8786) instead of a local "
                   "pool; needs pip install 'blends[cluster]'.")
@click.option("--methods", default="ekf,tfs,rtss", show_default=True,
              help="Comma-separated subset of ekf, tfs, rtss (ignored with --model).")
@click.option("--model", "model_dir", default=None,
              type=click.Path(exists=True, file_okay=False),
              help="BLENDS checkpoint: smooth every flight with it, as blends smooth does.")
@click.option("--config", "config_file", type=click.Path(exists=True, dir_okay=False),
              help="YAML or JSON configuration (human units).")
def batch_command(root, out_dir, jobs, scheduler, methods, model_dir, config_file):
    """Process every run under ROOT on all cores (or a cluster); resumable."""
    from rich.console import Console

    from blends.batch import run_batch
    from blends.data.validation import InputFormatError

    console = Console(stderr=True)
    config = _load_config(config_file)
    _check_model_base(model_dir, config)
    wanted = _parse_methods(methods)
    try:
        with _batch_progress(console) as progress:
            result = run_batch(root, out_dir, config, wanted, model_dir, jobs=jobs,
                               scheduler=scheduler, progress=progress)
    except (InputFormatError, FileNotFoundError, NotADirectoryError, ImportError) as exc:
        raise UserError(str(exc)) from exc
    for row in result.rows:
        if row["status"] == "failed":
            console.print(f"[red]failed:[/] {row['flight']}: {row['error']}")
    console.print(f"{result.count('done')} processed, {result.count('skipped')} unchanged "
                  f"(skipped), {result.count('failed')} failed in {result.wall_s:.1f} s "
                  f"on {result.workers} worker(s); table: {result.paths['csv']}", soft_wrap=True)
    if result.count("failed"):
        sys.exit(1)
    if any(r.get("verdict") not in (None, "ok") for r in result.rows):
        sys.exit(3)


def _batch_progress(console):
    """A rich bar with ETA on a terminal; one plain line per flight otherwise (logs)."""
    import contextlib
    import time

    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    start = time.perf_counter()
    processed = {"n": 0}

    def line(row, done, total):
        processed["n"] += row["status"] != "skipped"
        elapsed = time.perf_counter() - start
        eta = elapsed / processed["n"] * (total - done) if processed["n"] else 0.0
        extra = f" in {row['wall_s']:.1f} s" if "wall_s" in row else ""
        extra += f": {row['error']}" if row["status"] == "failed" else ""
        console.print(f"[{done}/{total}] {row['flight']} {row['status']}{extra} "
                      f"(elapsed {elapsed:.0f} s, ETA {eta:.0f} s)", highlight=False,
                      soft_wrap=True)

    if not console.is_terminal:
        return contextlib.nullcontext(line)

    @contextlib.contextmanager
    def bar():
        with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                      TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(),
                      console=console) as progress:
            task = progress.add_task("flights", total=None)

            skipped = {"n": 0}

            def update(row, done, total):
                # Skipped flights take no time: leave them out of the bar and its ETA.
                skipped["n"] += row["status"] == "skipped"
                progress.update(task, total=total - skipped["n"],
                                completed=done - skipped["n"],
                                description=f"{row['flight']} {row['status']}")
                if row["status"] == "failed":
                    progress.console.print(f"[red]failed:[/] {row['flight']}: {row['error']}")
            yield update

    return bar()


@cli.command("simulate")
@click.argument("out_dir", type=click.Path(file_okay=False))
@click.option("--seed", type=int, default=None,
              help="Random seed (default: simulator.seed of the configuration).")
@click.option("--flights", default=None, metavar="NAMES",
              help="Comma-separated subset of the campaign's flight names (mars_1,...).")
@click.option("--quick", is_flag=True, help="The short campaign (7 flights of about a minute).")
@click.option("--oracle", is_flag=True,
              help="No systematic GNSS errors and no latency: the accuracy limit.")
@click.option("--config", "config_file", type=click.Path(exists=True, dir_okay=False),
              help="YAML or JSON configuration (human units); its 'simulator' section.")
@click.option("--overwrite", is_flag=True, help="Replace existing run folders in OUT_DIR.")
def simulate_command(out_dir, seed, flights, quick, oracle, config_file, overwrite):
    """Simulate the INSANE-like campaign into OUT_DIR (run folders and campaign.json)."""
    import time

    from rich.console import Console
    from rich.table import Table

    from blends.data.simulator import campaign_plans, simulate_campaign
    from blends.progress import StageProgress

    console = Console(stderr=True)
    config = _load_config(config_file)
    try:
        n = len(campaign_plans(config, seed=seed, quick=quick, flights=flights))
    except ValueError as exc:
        raise UserError(f"--{exc}" if str(exc).startswith("flights:") else str(exc)) from exc
    start = time.perf_counter()
    with StageProgress(console, f"simulating {n} flights") as stage:

        def progress(done, total, name):
            if name:
                stage(f"simulating {name} ({done + 1}/{total})")

        try:
            manifest = simulate_campaign(out_dir, config, seed=seed, flights=flights,
                                         oracle=oracle, quick=quick, progress=progress,
                                         overwrite=overwrite)
        except FileExistsError as exc:
            raise UserError(f"{exc.filename or exc} exists; use --overwrite to replace the run "
                            "folders") from exc
        except (NotADirectoryError, ValueError) as exc:
            raise UserError(str(exc)) from exc
    elapsed = time.perf_counter() - start
    out = Console()
    out.print(f"Simulated campaign in {out_dir} (seed {manifest['seed']}"
              f"{', oracle' if oracle else ''}{', quick' if quick else ''})")
    table = Table()
    for col, justify in (("flight", "left"), ("zone", "right"), ("split", "left"),
                         ("duration (s)", "right")):
        table.add_column(col, justify=justify)
    totals: dict[str, float] = {}
    for f in manifest["flights"]:
        table.add_row(f["name"], str(f["zone"]), f["split"], f"{f['duration_s']:.1f}")
        totals[f["split"]] = totals.get(f["split"], 0.0) + f["duration_s"]
    out.print(table)
    out.print("  ".join(f"{k}: {v / 60:.1f} min" for k, v in totals.items())
                  + f"  ({elapsed:.1f} s)")


def _epoch_printer(console):
    """Losses as differences from epoch 0 (the untrained start, tfs+offset) on the same set:
    the two sets differ in flights and outage lengths, so only their changes compare."""
    start = {}

    def show(member, epoch, train_loss, val_loss):
        if epoch == 0:
            start[member] = (train_loss, val_loss)
            console.print(f"  member {member}  epoch   0  train loss {train_loss:.4f}  val score "
                          f"{val_loss:.4f}  (start: tfs+offset; below, change from these)")
            return
        t0, v0 = start.get(member, (0.0, 0.0))
        console.print(f"  member {member}  epoch {epoch:3d}  train {train_loss - t0:+.4f}  "
                      f"val {val_loss - v0:+.4f}")
    return show


@cli.command("train")
@click.argument("data_dir", type=click.Path(exists=True, file_okay=False))
@click.option("--out", "model_dir", required=True, type=click.Path(file_okay=False),
              help="Folder for the checkpoint (safetensors weights + JSON).")
@click.option("--train", "train_runs", default=None, metavar="RUNS",
              help="Comma-separated training run names (default: campaign.json 'train').")
@click.option("--val", "val_runs", default=None, metavar="RUNS",
              help="Comma-separated validation run names (default: campaign.json 'val').")
@click.option("--config", "config_file", type=click.Path(exists=True, dir_okay=False),
              help="YAML or JSON configuration (human units).")
@click.option("--overwrite", is_flag=True, help="Replace a checkpoint already in --out.")
@click.option("--jobs", type=click.IntRange(min=1), default=None,
              help="Build the training samples on this many worker processes.")
@click.option("--scheduler", default=None, metavar="ADDRESS",
              help="Build the training samples on a Dask distributed cluster.")
def train_command(data_dir, model_dir, train_runs, val_runs, config_file, overwrite, jobs,
                  scheduler):
    """Train BLENDS on INSANE run folders (outages inserted, filters cached)."""
    from rich.console import Console

    from blends.progress import StageProgress

    console = Console(stderr=True)
    config = _load_config(config_file)
    _check_out(model_dir, data_dir, overwrite=overwrite)
    # torch: only once the options are right
    from blends.experiment import train_campaign, training_lines

    split = lambda v: [r.strip() for r in v.split(",") if r.strip()] if v else None  # noqa: E731
    try:
        with StageProgress(console, "preparing") as progress:
            result, info = train_campaign(
                data_dir, model_dir, config, split(train_runs), split(val_runs),
                progress=progress, epoch_progress=_epoch_printer(console), jobs=jobs,
                scheduler=scheduler)
    except (ValueError, FileNotFoundError, ImportError, *_user_errors()) as exc:
        raise UserError(str(exc)) from exc
    for line in training_lines(info):
        console.print(line)
    console.print(f"samples {info['timings_s']['samples_s']:.1f} s, training "
                  f"{info['timings_s']['training_s']:.1f} s; model in {model_dir}")


@cli.command("smooth")
@click.argument("run_dir", type=click.Path(exists=True))
@click.option("--model", "model_dir", required=True, type=click.Path(exists=True,
                                                                     file_okay=False),
              help="BLENDS checkpoint folder (from blends train).")
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False),
              help="Folder for ekf.csv, tfs.csv, rtss.csv, blends.csv and summary.json.")
@click.option("--outage", "outages", multiple=True, metavar="START:DURATION",
              help="Withhold GNSS from START for DURATION seconds after the first IMU "
                   "sample; repeatable.")
@click.option("--config", "config_file", type=click.Path(exists=True, dir_okay=False),
              help="YAML or JSON configuration (human units).")
@click.option("--imu-rate", is_flag=True,
              help="Write the trajectories at the IMU sample times (default: record epochs).")
@click.option("--force", is_flag=True, help="Exit 0 even when the quality verdict fails.")
@click.option("--any-filter-config", is_flag=True,
              help="Use the model although it was trained with another filter configuration.")
def smooth_command(run_dir, model_dir, out_dir, outages, config_file, imu_rate, force,
                   any_filter_config):
    """Smooth one run with BLENDS; writes blends.csv and offset.csv (tfs+offset) beside
    ekf/tfs/rtss.csv."""
    from rich.console import Console

    from blends.experiment import filter_config_mismatch, load_model
    from blends.learning.checkpoint import CheckpointError
    from blends.pipeline import absolute_outages
    from blends.progress import StageProgress

    console = Console(stderr=True)
    config = _load_config(config_file)
    _check_out(out_dir, run_dir)
    _check_model_base(model_dir, config)
    differing = filter_config_mismatch(model_dir, config.filter)
    if differing and not any_filter_config:
        raise UserError(f"{model_dir}: trained with another filter configuration "
                        f"({'; '.join(differing)}); smooth with the training configuration "
                        "or pass --any-filter-config")
    try:
        model = load_model(model_dir)
    except CheckpointError as exc:
        raise UserError(str(exc)) from exc
    if differing is None:
        if not any_filter_config:
            raise UserError(f"{model_dir}: no training.json records the filter configuration "
                            "the model was trained with; pass --any-filter-config to use it")
        differing = ["filter configuration of the training unknown"]
    for item in differing:
        console.print(f"warning: model trained with another filter setting: {item}",
                      markup=False)
    flight = _load_run(run_dir)
    try:
        intervals = absolute_outages(flight, _parse_outages(outages))
    except ValueError as exc:
        raise UserError(str(exc)) from exc
    with StageProgress(console, f"{flight.name}: loaded") as progress:
        job = _run_job(flight, config, out_dir, intervals, model=model, imu_rate=imu_rate,
                       progress=lambda msg: progress(f"{flight.name}: {msg}"))
    _report_job(console, job, force)


def _csv_floats(text, what):
    try:
        return [float(v) for v in text.split(",") if v.strip()]
    except ValueError as exc:
        raise UserError(f"{what}: expected comma-separated numbers, got {text!r}") from exc


@cli.command("evaluate")
@click.argument("data_dir", type=click.Path(exists=True, file_okay=False))
@click.option("--model", "model_dir", default=None, type=click.Path(exists=True,
                                                                    file_okay=False),
              help="BLENDS checkpoint; without it only EKF, TFS and RTSS are evaluated.")
@click.option("--out", "report_dir", required=True, type=click.Path(file_okay=False),
              help="Folder for report.html, report.md, map.html, metrics.json, figures and "
                   "the trajectories.")
@click.option("--runs", default=None, metavar="RUNS",
              help="Comma-separated run names (default: the campaign's test split, or all).")
@click.option("--monte-carlo", "monte_carlo", type=int, default=None,
              help="Random outage placements per flight and length (default from config).")
@click.option("--outage-lengths", default=None, metavar="S,S,...",
              help="Outage lengths in seconds for the Monte Carlo (default 10,30,60).")
@click.option("--oracle-data", default=None, type=click.Path(exists=True, file_okay=False),
              help="The oracle variant of the same campaign, shown as the accuracy bound.")
@click.option("--seed", type=int, default=None, help="Seed of the outage placements.")
@click.option("--config", "config_file", type=click.Path(exists=True, dir_okay=False),
              help="YAML or JSON configuration (human units).")
@click.option("--force", is_flag=True, help="Exit 0 even when a flight's verdict fails.")
def evaluate_command(data_dir, model_dir, report_dir, runs, monte_carlo, outage_lengths,
                     oracle_data, seed, config_file, force):
    """Evaluate on flights with ground truth: paper protocol, Monte Carlo, report."""
    from rich.console import Console

    from blends.data.plausibility import PlausibilityError, require_plausible
    from blends.evaluation.learning_report import zone_kind_lines
    from blends.experiment import campaign_runs, evaluate_flights, load_flights, load_model
    from blends.learning.checkpoint import CheckpointError
    from blends.outputs import output_set
    from blends.progress import StageProgress

    console = Console(stderr=True)
    config = _load_config(config_file)
    _check_out(report_dir, data_dir)
    _check_model_base(model_dir, config)
    try:
        model = load_model(model_dir) if model_dir else None
    except CheckpointError as exc:
        raise UserError(str(exc)) from exc
    campaign = campaign_runs(data_dir)
    names = ([r.strip() for r in runs.split(",") if r.strip()] if runs
             else campaign.splits["test"])
    if not names:
        raise UserError(f"{data_dir}: no test runs; name them with --runs")
    lengths = _csv_floats(outage_lengths, "--outage-lengths") if outage_lengths else None
    flights = [_load_run(campaign.root / n) for n in names]
    for f in flights:
        if f.truth is None:
            raise UserError(f"{f.name}: no ground truth to evaluate against")
        try:
            require_plausible(f)
        except PlausibilityError as exc:
            raise UserError(str(exc)) from exc
    oracle = {}
    if oracle_data:
        oracle = {f.name: f for f in load_flights(campaign_runs(oracle_data), names)}
    with StageProgress(console, "evaluating") as progress, output_set(report_dir) as stage:
        try:
            result = evaluate_flights(flights, model, config, stage, oracle_flights=oracle,
                                      monte_carlo=monte_carlo, outage_lengths=lengths,
                                      seed=seed, progress=progress)
        except _user_errors() as exc:
            raise UserError(str(exc)) from exc
    _print_table(result)
    for line in zone_kind_lines(result["zone_kinds"]):
        console.print(line)
    console.print(f"report: {report_dir}/report.html, {report_dir}/report.md, "
                  f"{report_dir}/metrics.json")
    from blends.quality import format_quality

    reasons = []
    for flight in flights:
        quality = result["quality"][flight.name]
        for line in [f"{flight.name} {x}" if i == 0 else x
                     for i, x in enumerate(format_quality(quality))]:
            console.print(line, markup=False)
    for name, quality in result["quality"].items():
        if quality["verdict"] != "ok":
            reasons += [f"{name}: {r}" for r in quality["verdict"]]
    _verdict_exit(console, reasons, force)


@cli.command("demo")
@click.option("--out", "out_dir", default="runs/demo", show_default=True,
              type=click.Path(file_okay=False),
              help="Folder for the campaign, its oracle twin, the model and the report.")
@click.option("--seed", type=int, default=None, help="Simulator seed (default from config).")
@click.option("--quick", is_flag=True,
              help="Small campaign, 8 epochs, 2 placements of 10 s outages: about 3 minutes "
                   "on a 2-core machine.")
@click.option("--config", "config_file", type=click.Path(exists=True, dir_okay=False),
              help="YAML or JSON configuration (human units).")
def demo_command(out_dir, seed, quick, config_file):
    """The whole experiment on the built-in simulated campaign, with the report."""
    from rich.console import Console

    from blends.experiment import run_demo
    from blends.progress import StageProgress

    console = Console(stderr=True)
    config = _load_config(config_file)
    with StageProgress(console, "demo") as progress:
        result = run_demo(out_dir, config, seed=seed, quick=quick, progress=progress,
                          epoch_progress=_epoch_printer(console))
    _print_table(result["metrics"])
    for line in result["summary_lines"]:
        console.print(line)


@cli.command("export")
@click.argument("result_dir", type=click.Path(exists=True, file_okay=False))
@click.option("--format", "fmt", required=True,
              type=click.Choice(["kml", "gpx", "geojson", "tum", "csv"]),
              help="gpx/kml: WGS-84 tracks; geojson: LineStrings; tum: one <method>.tum per "
                   "method (ENU, body FLU, for evo); csv: one combined file.")
@click.option("--out", "out_dir", default=None, type=click.Path(file_okay=False),
              help="Folder for the export (default: RESULT_DIR).")
@click.option("--methods", default=None, metavar="NAMES",
              help="Comma-separated methods to export (default: every trajectory CSV).")
def export_command(result_dir, fmt, out_dir, methods):
    """Export the trajectory CSVs of a result folder for mapping tools and evo."""
    from blends.evaluation.exports import ExportError, export

    wanted = [m.strip() for m in methods.split(",") if m.strip()] if methods else None
    try:
        paths = export(result_dir, fmt, out_dir, wanted)
    except ExportError as exc:
        raise UserError(str(exc)) from exc
    for path in paths:
        click.echo(str(path))


def main() -> None:
    from blends.outputs import raise_on_sigterm

    raise_on_sigterm()
    try:
        cli(standalone_mode=True)
    except KeyboardInterrupt:
        sys.exit(130)
