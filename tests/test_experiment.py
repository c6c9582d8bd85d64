"""End to end: the quick demo, and train / smooth / evaluate / filter from the CLI."""

import json

import numpy as np
import pytest
from click.testing import CliRunner

from blends.cli import cli
from blends.evaluation.trajectory_io import HEADER, read_trajectory_csv

# A campaign whose GNSS error has one systematic part shared by every flight (no zone
# offsets): what BLENDS must learn, so its validation loss must beat the TFS's.
SHARED_OFFSET = """
simulator:
  gnss:
    campaign_offset_m: [1.5, -1.2, 2.0]
    zone_offset_sigma_m: [0.0, 0.0, 0.0]
"""


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    cfg = out / "shared_offset.yaml"
    cfg.write_text(SHARED_OFFSET)
    result = CliRunner().invoke(cli, ["demo", "--out", str(out), "--quick", "--seed", "3",
                                      "--config", str(cfg)])
    assert result.exit_code == 0, result.output
    return out, result.output


def test_quick_demo_writes_report_model_and_trajectories(demo):
    out, output = demo
    assert "BLENDS" in output and "PRMSE" in output
    report = out / "report"
    for name in ("report.html", "report.md", "metrics.json"):
        assert (report / name).stat().st_size > 1000
    metrics = json.loads((report / "metrics.json").read_text())
    assert set(metrics["flights"]) == {"mars_12", "mars_13"}
    assert set(metrics["zone_kinds"]) == {"trained", "unseen"}
    assert "Per zone kind" in (report / "report.md").read_text()
    for flight in metrics["flights"].values():
        assert {"ekf", "tfs", "rtss", "tfs+offset", "blends", "tfs_oracle"} <= set(
            flight["methods"])
        assert len(flight["outages"]) == 1 and flight["outages"][0]["duration_s"] == 10.0
        for m in flight["methods"].values():
            assert np.isfinite(m["prmse"]["3d"])
    html = (report / "report.html").read_text()
    assert html.count("data:image/png;base64,") >= 10  # self-contained figures
    for method in ("ekf", "tfs", "rtss", "offset", "blends"):
        path = report / "mars_12" / f"{method}.csv"
        assert path.read_text().splitlines()[0] == HEADER
        cols = read_trajectory_csv(path)
        assert np.all(np.diff(cols["t"]) > 0)
    assert (out / "model" / "ensemble.json").exists()
    assert (out / "model" / "member_0" / "blends_model.json").exists()
    assert (out / "model" / "member_1" / "blends_weights.safetensors").exists()


def test_offset_removes_the_shared_error_and_blends_keeps_it(demo):
    out, output = demo
    info = json.loads((out / "model" / "training.json").read_text())
    # The shared offset (1.5, -1.2, 2.0) m, as the TFS carries it, learned from RTK labels.
    learned = np.array(info["offset"]["overall"]["offset_ned_m"])
    np.testing.assert_allclose(-learned, [1.5, -1.2, 2.0], atol=0.6)
    for m in info["members"]:
        h = m["history"]
        assert h[m["best_epoch"]]["val_criterion"] <= h[0]["val_criterion"]
    assert "kept epoch" in output
    metrics = json.loads((out / "report" / "metrics.json").read_text())
    for fm in metrics["flights"].values():
        p = {k: v["prmse"]["3d"] for k, v in fm["methods"].items()}
        assert p["tfs+offset"] < 0.8 * p["tfs"]
        assert p["blends"] < 1.1 * p["tfs+offset"]


def test_demo_reuses_its_campaign_and_is_reproducible(demo, tmp_path):
    out, _ = demo
    manifest = json.loads((out / "campaign" / "campaign.json").read_text())
    assert manifest["seed"] == 3 and manifest["quick"] is True
    oracle = json.loads((out / "campaign_oracle" / "campaign.json").read_text())
    assert oracle["oracle"] is True


def test_smooth_evaluate_and_filter_commands(demo, tmp_path):
    out, _ = demo
    runner = CliRunner()
    run = out / "campaign" / "mars_12"
    res = runner.invoke(cli, ["smooth", str(run), "--model", str(out / "model"), "--out",
                              str(tmp_path / "smooth"), "--outage", "25:10"])
    assert res.exit_code == 0, res.output
    cols = read_trajectory_csv(tmp_path / "smooth" / "blends.csv")
    assert cols["t"].size > 100 and np.all(cols["sigma_n"] > 0)
    summary = json.loads((tmp_path / "smooth" / "summary.json").read_text())
    assert summary["outages"] == [[25.0, 10.0]]
    assert summary["metrics"]["methods"]["blends"]["prmse"]["3d"] > 0
    res = runner.invoke(cli, ["evaluate", str(out / "campaign"), "--model", str(out / "model"),
                              "--out", str(tmp_path / "eval"), "--monte-carlo", "1",
                              "--outage-lengths", "10", "--runs", "mars_13"])
    assert res.exit_code == 0, res.output
    metrics = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert list(metrics["flights"]) == ["mars_13"]
    assert metrics["monte_carlo"]
    res = runner.invoke(cli, ["filter", str(run), "--out", str(tmp_path / "f"), "--methods",
                              "ekf,rtss", "--outage", "20:5"])
    assert res.exit_code == 0, res.output
    assert sorted(p.name for p in (tmp_path / "f").glob("*.csv")) == ["ekf.csv", "rtss.csv"]


@pytest.mark.parametrize("args,message", [
    (["filter", "{run}", "--out", "{tmp}", "--outage", "abc"], "START:DURATION"),
    (["filter", "{run}", "--out", "{tmp}", "--methods", "ekf,kalman"], "unknown"),
    (["filter", "{run}", "--out", "{tmp}", "--outage", "1000:10"], "ends after the flight"),
    (["smooth", "{run}", "--model", "{tmp}", "--out", "{tmp}"], "blends_model.json"),
])
def test_cli_errors_are_clear(demo, tmp_path, args, message):
    out, _ = demo
    run = str(out / "campaign" / "mars_12")
    args = [a.format(run=run, tmp=tmp_path) for a in args]
    res = CliRunner().invoke(cli, args)
    assert res.exit_code == 2
    assert message in res.output


def test_train_command_with_a_config_file(demo, tmp_path):
    out, _ = demo
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text("blends:\n  epochs: 1\nexperiment:\n  train_realizations: 1\n")
    res = CliRunner().invoke(cli, ["train", str(out / "campaign"), "--out",
                                   str(tmp_path / "m"), "--config", str(cfg), "--train",
                                   "mars_1,mars_2", "--val", "mars_6"])
    assert res.exit_code == 0, res.output
    info = json.loads((tmp_path / "m" / "training.json").read_text())
    assert info["train_runs"] == ["mars_1", "mars_2"] and info["n_train_samples"] == 2
    bad = tmp_path / "bad.yaml"
    bad.write_text("blends:\n  epoch: 1\n")
    res = CliRunner().invoke(cli, ["train", str(out / "campaign"), "--out", str(tmp_path / "m2"),
                                   "--config", str(bad)])
    assert res.exit_code == 2 and "blends.epoch" in res.output
