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


def _print_prmse(console, metrics):
    from blends.evaluation.report import paper_table_rich

    console.print(paper_table_rich({"flights": {metrics["flight"]: metrics}}))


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
def filter_command(run_dir, out_dir, outages, methods, config_file, timestamps):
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
    paths = write_trajectory_csvs(out, result.trajectories, flight.ref)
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
        _print_prmse(console, metrics)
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


def main() -> None:
    try:
        cli(standalone_mode=True)
    except KeyboardInterrupt:
        sys.exit(130)
