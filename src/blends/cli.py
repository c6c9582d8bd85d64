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


def main() -> None:
    try:
        cli(standalone_mode=True)
    except KeyboardInterrupt:
        sys.exit(130)
