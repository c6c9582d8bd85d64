"""What a first-time user meets on the command line: help, progress in logs, the
headline outage placement, and the README's library example."""

from __future__ import annotations

import dataclasses
import io
import json
import re
from pathlib import Path

import click
import pytest
from click.testing import CliRunner
from conftest import INSANE_FIXTURE
from rich.console import Console

from blends import experiment
from blends.cli import cli
from blends.config import Config
from blends.data.insane import load_insane
from blends.progress import StageProgress

README = Path(__file__).resolve().parents[1] / "README.md"


def test_every_option_of_every_command_has_help():
    missing = [f"{name} {opt.opts[0]}" for name, cmd in cli.commands.items()
               for opt in cmd.params
               if isinstance(opt, click.Option) and not (opt.help or "").strip()]
    assert not missing


def test_progress_is_one_line_per_stage_when_not_a_terminal():
    buf = io.StringIO()
    console = Console(file=buf, force_terminal=False, width=100)
    with StageProgress(console, "loading") as progress:
        progress("forward filter")
        progress("forward filter")  # repeated: not printed twice
        progress("backward filter")
    lines = buf.getvalue().splitlines()
    assert [re.sub(r"^\[\s*[\d.]+ s\] ", "", x) for x in lines] == [
        "loading", "forward filter", "backward filter"]


def test_filter_logs_its_stages_and_the_in_outage_figures(tmp_path):
    res = CliRunner().invoke(cli, ["filter", str(INSANE_FIXTURE / "mars_fx"), "--out",
                                   str(tmp_path), "--outage", "2:1.5"])
    assert res.exit_code == 0, res.output
    for stage in ("forward filter", "backward filter", "two-filter smoother", "RTS smoother"):
        assert re.search(rf"\[\s*[\d.]+ s\] mars_fx: {stage}", res.output), stage
    assert "Inside the outages" in res.output and "outage end [m]" in res.output
    assert "forward/backward separation outside ±3σ: N" in res.output
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert 0.0 <= summary["quality"]["separation"]["e"]["fraction_outside"] <= 1.0
    assert summary["timings_s"]["warm_up_s"] > 0 and "charged to no method" in res.output


class _NoFigures:
    """Stands in for the plots module: the placement, not the pictures, is under test."""

    def __getattr__(self, name):
        return lambda *args, **kwargs: Path("missing.png")


def test_the_evaluation_outage_does_not_depend_on_the_monte_carlo_count(tmp_path,
                                                                        monkeypatch):
    # evaluate_flights imports the report modules when it runs: patch them where they live.
    # learning_report binds plots when it is imported: import it first, or it would keep
    # the stand-in for every later test of the session.
    import blends.evaluation
    import blends.evaluation.learning_report  # noqa: F401
    import blends.evaluation.map_page

    monkeypatch.setattr(blends.evaluation, "plots", _NoFigures())
    monkeypatch.setattr(blends.evaluation.map_page, "write_map_page", lambda *a, **k: None)
    base = load_insane(INSANE_FIXTURE / "mars_fx")
    flights = [base, dataclasses.replace(base, name="mars_fy")]
    config = Config()
    config = dataclasses.replace(config, experiment=dataclasses.replace(
        config.experiment, test_outage_s=1.0, outage_margin_s=1.0, outage_lengths_s=(1.0,)))
    placed = {}
    for n_mc in (0, 3):
        result = experiment.evaluate_flights(flights, None, config, tmp_path / f"mc{n_mc}",
                                             monte_carlo=n_mc)
        placed[n_mc] = {name: fm["outages"] for name, fm in result["flights"].items()}
        assert "evaluation_s" in result["timings_s"] and "warm_up_s" in result["timings_s"]
    assert placed[0] == placed[3]
    assert placed[0]["mars_fx"] != placed[0]["mars_fy"]  # each flight has its own stream


def readme_library_example() -> str:
    text = README.read_text()
    section = text[text.index("## Library"):]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


@pytest.fixture(scope="module")
def sim_root(tmp_path_factory):
    """A folder holding runs/sim/mars_12, the simulated flight the README names."""
    from blends.data.simulator import simulate_campaign

    root = tmp_path_factory.mktemp("readme")
    simulate_campaign(root / "runs" / "sim", Config(), quick=True, flights="mars_12")
    return root


def test_readme_library_example_runs_verbatim(sim_root, monkeypatch, capsys):
    code = readme_library_example()
    assert "runs/sim/mars_12" in code and "radians" in code.lower()
    monkeypatch.chdir(sim_root)
    exec(compile(code, "README.md", "exec"), {})
    out = capsys.readouterr().out
    assert re.search(r"TFS: \d+ epochs", out) and re.search(r"EKF: \d+ records", out)


def test_tum_export_matches_the_insane_ground_truth_convention(sim_root, tmp_path):
    """Our TUM file against the run's own ground truth (ENU, q body FLU -> ENU): a wrong
    frame or quaternion order would show as tens of degrees."""
    import numpy as np
    from evo.core import metrics as evo_metrics
    from evo.core import sync
    from evo.core.trajectory import PoseTrajectory3D
    from evo.tools.file_interface import read_tum_trajectory_file

    from blends.evaluation.exports import export
    from blends.evaluation.trajectory_io import write_trajectory_csvs
    from blends.pipeline import run_classical

    run = sim_root / "runs" / "sim" / "mars_12"
    flight = load_insane(run)
    result = run_classical(flight, Config().filter, methods=("ekf", "tfs"))
    write_trajectory_csvs(tmp_path, result.trajectories, flight.ref)
    export(tmp_path, "tum")
    gt = np.genfromtxt(run / "mars_12_sensors" / "ground_truth" / "ground_truth_8hz.csv",
                       delimiter=",", names=True)
    truth = PoseTrajectory3D(np.column_stack([gt["p_x"], gt["p_y"], gt["p_z"]]),
                             np.column_stack([gt["q_w"], gt["q_x"], gt["q_y"], gt["q_z"]]),
                             gt["t"])
    ref, est = sync.associate_trajectories(truth, read_tum_trajectory_file(
        str(tmp_path / "tfs.tum")), max_diff=0.01)
    rmse = {}
    for rel in (evo_metrics.PoseRelation.translation_part,
                evo_metrics.PoseRelation.rotation_angle_deg):
        ape = evo_metrics.APE(rel)
        ape.process_data((ref, est))
        rmse[rel] = ape.get_statistic(evo_metrics.StatisticsType.rmse)
    assert rmse[evo_metrics.PoseRelation.rotation_angle_deg] < 5.0
    assert rmse[evo_metrics.PoseRelation.translation_part] < 10.0  # the GNSS offset, metres


@pytest.mark.parametrize("needle", ["disk", "blends demo --quick"])
def test_readme_says_how_long_the_quick_demo_takes_and_how_much_disk(needle):
    assert needle in README.read_text()
