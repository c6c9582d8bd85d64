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


def _parse_outages(values):
    from blends.pipeline import parse_outage

    try:
        return [parse_outage(v) for v in values]
    except ValueError as exc:
        raise UserError(str(exc)) from exc


def _load_run(run_dir, policy="error"):
    from blends.data.insane import InsaneFormatError, load_insane

    try:
        return load_insane(run_dir, timestamp_policy=policy)
    except (InsaneFormatError, FileNotFoundError, NotADirectoryError) as exc:
        raise UserError(str(exc)) from exc


def _print_table(metrics, title="PRMSE [m] and improvement over the EKF"):
    from rich.console import Console

    from blends.evaluation.report import paper_table_rich

    Console(width=max(120, Console().width)).print(paper_table_rich(metrics, title=title))


@cli.command("filter")
@click.argument("run_dir", type=click.Path(exists=True, file_okay=False))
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
def filter_command(run_dir, out_dir, outages, methods, config_file, timestamps, imu_rate):
    """Run the EKF and the classical smoothers on one INSANE run folder."""
    import json
    from pathlib import Path

    from rich.console import Console

    from blends.config import to_dict
    from blends.evaluation.metrics import evaluate_methods
    from blends.evaluation.trajectory_io import atomic_open, write_trajectory_csvs
    from blends.pipeline import CLASSICAL_METHODS, absolute_outages, run_classical

    console = Console(stderr=True)
    config = _load_config(config_file)
    wanted = [m.strip().lower() for m in methods.split(",") if m.strip()]
    bad = sorted(set(wanted) - set(CLASSICAL_METHODS))
    if bad or not wanted:
        raise UserError(f"--methods: unknown {bad or 'empty list'}; choose from "
                        f"{', '.join(CLASSICAL_METHODS)}")
    flight = _load_run(run_dir, timestamps)
    try:
        intervals = absolute_outages(flight, _parse_outages(outages))
    except ValueError as exc:
        raise UserError(str(exc)) from exc
    with console.status("loading") as status:
        result = run_classical(flight, config.filter, intervals, wanted,
                               progress=lambda msg: status.update(f"{flight.name}: {msg}"))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = write_trajectory_csvs(out, result.trajectories, flight.ref,
                                  flight.imu.t if imu_rate else None)
    summary = {"flight": flight.name, "outages": [[a - flight.t0, b - a] for a, b in intervals],
               "timings_s": result.timings,
               "rejected_fixes": result.forward.records.n_rejected,
               "alignment": {"heading_source": result.forward.alignment.heading_source,
                             "warnings": result.forward.alignment.warnings},
               "imu_gaps": result.forward.imu_gaps, "config": to_dict(config.filter)}
    if flight.truth is not None:
        metrics = evaluate_methods(flight, result.trajectories, intervals,
                                   timings=result.timings)
        summary["metrics"] = metrics
        _print_table({"flights": {flight.name: metrics}})
    with atomic_open(out / "summary.json", "w") as fh:
        json.dump(summary, fh, indent=2, default=float)
    for name, path in paths.items():
        console.print(f"{name:>5}: {path}  ({result.timings.get(name, 0.0):.2f} s)")
    for warning in result.forward.alignment.warnings:
        console.print(f"[yellow]warning:[/] {warning}")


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
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
    from rich.table import Table

    from blends.data.simulator import campaign_plans, simulate_campaign

    console = Console(stderr=True)
    config = _load_config(config_file)
    try:
        n = len(campaign_plans(config, seed=seed, quick=quick, flights=flights))
    except ValueError as exc:
        raise UserError(f"--{exc}" if str(exc).startswith("flights:") else str(exc)) from exc
    start = time.perf_counter()
    with Progress(TextColumn("{task.description}"), BarColumn(),
                  TextColumn("{task.completed}/{task.total}"), TimeElapsedColumn(),
                  console=console, transient=True) as bar:
        task = bar.add_task("simulating", total=n)

        def progress(done, total, name):
            bar.update(task, completed=done,
                       description=f"simulating {name}" if name else "done")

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
            console.print(f"  member {member}  epoch   0  train loss {train_loss:.4f}  val loss "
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
def train_command(data_dir, model_dir, train_runs, val_runs, config_file):
    """Train BLENDS on INSANE run folders (outages inserted, filters cached)."""
    from rich.console import Console

    from blends.experiment import train_campaign, training_lines

    console = Console(stderr=True)
    config = _load_config(config_file)
    split = lambda v: [r.strip() for r in v.split(",") if r.strip()] if v else None  # noqa: E731
    try:
        with console.status("preparing") as status:
            result, info = train_campaign(
                data_dir, model_dir, config, split(train_runs), split(val_runs),
                progress=lambda msg: status.update(msg),
                epoch_progress=_epoch_printer(console))
    except (ValueError, FileNotFoundError) as exc:
        raise UserError(str(exc)) from exc
    for line in training_lines(info):
        console.print(line)
    console.print(f"samples {info['timings_s']['samples_s']:.1f} s, training "
                  f"{info['timings_s']['training_s']:.1f} s; model in {model_dir}")


@cli.command("smooth")
@click.argument("run_dir", type=click.Path(exists=True, file_okay=False))
@click.option("--model", "model_dir", required=True, type=click.Path(exists=True,
                                                                     file_okay=False))
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False))
@click.option("--outage", "outages", multiple=True, metavar="START:DURATION",
              help="Withhold GNSS from START for DURATION seconds after the first IMU "
                   "sample; repeatable.")
@click.option("--config", "config_file", type=click.Path(exists=True, dir_okay=False))
@click.option("--imu-rate", is_flag=True,
              help="Write the trajectories at the IMU sample times (default: record epochs).")
def smooth_command(run_dir, model_dir, out_dir, outages, config_file, imu_rate):
    """Smooth one run with BLENDS; writes blends.csv and offset.csv (tfs+offset) beside
    ekf/tfs/rtss.csv."""
    from pathlib import Path

    from rich.console import Console

    from blends.evaluation.metrics import evaluate_methods
    from blends.evaluation.trajectory_io import write_trajectory_csvs
    from blends.experiment import load_model, smooth_flight
    from blends.learning.checkpoint import CheckpointError
    from blends.pipeline import absolute_outages

    console = Console(stderr=True)
    config = _load_config(config_file)
    try:
        model = load_model(model_dir)
    except CheckpointError as exc:
        raise UserError(str(exc)) from exc
    flight = _load_run(run_dir)
    try:
        intervals = absolute_outages(flight, _parse_outages(outages))
    except ValueError as exc:
        raise UserError(str(exc)) from exc
    with console.status(f"{flight.name}: smoothing"):
        smoothed = smooth_flight(flight, model, config, intervals)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = write_trajectory_csvs(out, smoothed.trajectories, flight.ref,
                                  flight.imu.t if imu_rate else None)
    if flight.truth is not None:
        metrics = evaluate_methods(flight, smoothed.trajectories, intervals,
                                   timings=smoothed.timings)
        _print_table({"flights": {flight.name: metrics}})
    for name, path in paths.items():
        console.print(f"{name:>6}: {path}  ({smoothed.timings.get(name, 0.0):.2f} s)")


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
@click.option("--out", "report_dir", required=True, type=click.Path(file_okay=False))
@click.option("--runs", default=None, metavar="RUNS",
              help="Comma-separated run names (default: the campaign's test split, or all).")
@click.option("--monte-carlo", "monte_carlo", type=int, default=None,
              help="Random outage placements per flight and length (default from config).")
@click.option("--outage-lengths", default=None, metavar="S,S,...",
              help="Outage lengths in seconds for the Monte Carlo (default 10,30,60).")
@click.option("--oracle-data", default=None, type=click.Path(exists=True, file_okay=False),
              help="The oracle variant of the same campaign, shown as the accuracy bound.")
@click.option("--seed", type=int, default=None, help="Seed of the outage placements.")
@click.option("--config", "config_file", type=click.Path(exists=True, dir_okay=False))
def evaluate_command(data_dir, model_dir, report_dir, runs, monte_carlo, outage_lengths,
                     oracle_data, seed, config_file):
    """Evaluate on flights with ground truth: paper protocol, Monte Carlo, report."""
    from rich.console import Console

    from blends.evaluation.learning_report import zone_kind_lines
    from blends.experiment import campaign_runs, evaluate_flights, load_flights, load_model
    from blends.learning.checkpoint import CheckpointError

    console = Console(stderr=True)
    config = _load_config(config_file)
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
    oracle = {}
    if oracle_data:
        oracle = {f.name: f for f in load_flights(campaign_runs(oracle_data), names)}
    with console.status("evaluating") as status:
        result = evaluate_flights(flights, model, config, report_dir, oracle_flights=oracle,
                                  monte_carlo=monte_carlo, outage_lengths=lengths, seed=seed,
                                  progress=lambda msg: status.update(msg))
    _print_table(result)
    for line in zone_kind_lines(result["zone_kinds"]):
        console.print(line)
    console.print(f"report: {report_dir}/report.html, {report_dir}/report.md, "
                  f"{report_dir}/metrics.json")


@cli.command("demo")
@click.option("--out", "out_dir", default="runs/demo", show_default=True,
              type=click.Path(file_okay=False))
@click.option("--seed", type=int, default=None, help="Simulator seed (default from config).")
@click.option("--quick", is_flag=True,
              help="Small campaign, few epochs and placements: about two minutes.")
@click.option("--config", "config_file", type=click.Path(exists=True, dir_okay=False))
def demo_command(out_dir, seed, quick, config_file):
    """The whole experiment on the built-in simulated campaign, with the report."""
    from rich.console import Console

    from blends.experiment import run_demo

    console = Console(stderr=True)
    config = _load_config(config_file)
    with console.status("demo") as status:
        result = run_demo(out_dir, config, seed=seed, quick=quick,
                          progress=lambda msg: status.update(msg),
                          epoch_progress=_epoch_printer(console))
    _print_table(result["metrics"])
    for line in result["summary_lines"]:
        console.print(line)


def main() -> None:
    try:
        cli(standalone_mode=True)
    except KeyboardInterrupt:
        sys.exit(130)
