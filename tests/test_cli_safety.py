"""User errors end with exit 2 and a message, never a traceback; outputs are one set."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from click.testing import CliRunner
from conftest import INSANE_FIXTURE

from blends.cli import cli
from blends.data.insane import load_insane

RUN = INSANE_FIXTURE / "mars_fx"


def _refused(args, *needles):
    res = CliRunner().invoke(cli, args)
    assert res.exit_code == 2, res.output
    assert isinstance(res.exception, SystemExit), res.exception  # no exception escaped
    assert "Traceback" not in res.output
    for needle in needles:
        assert needle in res.output, res.output
    return res


@pytest.mark.parametrize("section, value, key", [
    ({"record_interval_s": 0}, "0", "filter.record_interval_s"),
    ({"imu": {"gyro_bias_gm_tau_s": 0}}, "0", "filter.imu.gyro_bias_gm_tau_s"),
    ({"imu": {"accel_vrw_m_s_rt_h": -0.1}}, "-0.1", "filter.imu.accel_vrw_m_s_rt_h"),
    ({"gating_probability": 1.5}, "1.5", "filter.gating_probability"),
    ({"lever_arm_m": [0.0, 0.1]}, "expected 3 values", "filter.lever_arm_m"),
    ({"static_duration_s": "two"}, "'two'", "filter.static_duration_s"),
    ({"bias_error_model": "brownian"}, "'random_walk'", "filter.bias_error_model"),
    ({"imu_bridge_max_s": 0}, "> 0", "filter.imu_bridge_max_s"),
])
def test_wrong_configuration_values_are_refused_with_the_key_path(tmp_path, section, value,
                                                                  key):
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({"filter": section}))
    out = tmp_path / "out"
    _refused(["filter", str(RUN), "--out", str(out), "--config", str(cfg)], key, value)
    assert not out.exists()


def test_an_outage_over_the_whole_flight_is_a_user_error(tmp_path):
    duration = load_insane(RUN).duration_s
    out = tmp_path / "out"
    _refused(["filter", str(RUN), "--out", str(out), "--outage", f"0:{duration}"],
             "no GNSS fixes")
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_an_alignment_failure_is_a_user_error(tmp_path, monkeypatch):
    from blends.navigation.alignment import AlignmentError

    def fail(*_args, **_kwargs):
        raise AlignmentError("no rest and no motion to align with")

    monkeypatch.setattr("blends.pipeline.forward_filter", fail)
    out = tmp_path / "out"
    _refused(["filter", str(RUN), "--out", str(out)], "no rest and no motion")
    assert list(tmp_path.iterdir()) == []  # no staging folder left either


def test_out_inside_the_run_or_holding_other_files_is_refused(tmp_path):
    run = tmp_path / "run"
    import shutil

    shutil.copytree(RUN, run)
    before = sorted(p.relative_to(run) for p in run.rglob("*"))
    _refused(["filter", str(run), "--out", str(run / "results")], "inside the input")
    assert sorted(p.relative_to(run) for p in run.rglob("*")) == before
    foreign = tmp_path / "photos"
    foreign.mkdir()
    (foreign / "holiday.jpg").write_text("x")
    _refused(["filter", str(run), "--out", str(foreign)], "holds other files", "holiday.jpg")


def test_train_refuses_to_overwrite_a_checkpoint(tmp_path):
    model = tmp_path / "model"
    model.mkdir()
    (model / "blends_model.json").write_text("{}")
    _refused(["train", str(INSANE_FIXTURE), "--out", str(model)], "--overwrite")
    assert (model / "blends_model.json").read_text() == "{}"


def test_training_that_fails_leaves_no_partial_checkpoint(tmp_path, monkeypatch):
    from blends.config import Config
    from blends.experiment import train_campaign

    def crash(*_args, out_dir, **_kwargs):
        (Path(out_dir) / "blends_weights.safetensors").write_bytes(b"half")
        raise RuntimeError("disk full")

    monkeypatch.setattr("blends.experiment.fit_offset", lambda _by_flight: None)
    monkeypatch.setattr("blends.experiment.train_ensemble", crash)
    monkeypatch.setattr("blends.experiment.flight_samples", lambda *a, **k: [])
    with pytest.raises(RuntimeError, match="disk full"):
        train_campaign(INSANE_FIXTURE, tmp_path / "model", Config(), ["mars_fx"], [])
    assert list(tmp_path.iterdir()) == []


def test_smooth_refuses_a_model_of_another_filter_configuration(tmp_path):
    from blends.config import FilterConfig, to_dict

    model = tmp_path / "model"
    model.mkdir()
    # The covariance rate is a precision setting: never a reason to refuse.
    trained = to_dict(FilterConfig(gnss_latency_s=0.2, lever_arm_m=(0.0, 0.0, 0.0),
                                   covariance_rate_hz=50.0))
    (model / "training.json").write_text(json.dumps({"filter": trained}))
    out = tmp_path / "out"
    res = _refused(["smooth", str(RUN), "--model", str(model), "--out", str(out)],
                   "filter.gnss_latency_s: trained 0.2, now 0.11", "filter.lever_arm_m",
                   "--any-filter-config")
    assert "covariance_rate_hz" not in res.output
    assert not out.exists()


def test_sigterm_mid_run_leaves_the_previous_set_and_no_temporary_files(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    old = {"summary.json": '{"old": true}', "ekf.csv": "old ekf\n"}
    for name, text in old.items():
        (out / name).write_text(text)
    code = "from blends.cli import main; main()"
    proc = subprocess.Popen([sys.executable, "-c", code, "filter", str(RUN), "--out", str(out)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 60.0
    staged = []
    while not staged and proc.poll() is None and time.monotonic() < deadline:
        staged = [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]
        time.sleep(0.01)
    assert staged, "the run never staged its outputs"
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 128 + signal.SIGTERM, err.decode()
    assert b"Traceback" not in err
    assert {p.name: p.read_text() for p in out.iterdir()} == old
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_a_second_run_replaces_the_whole_set(tmp_path):
    out = tmp_path / "out"
    res = CliRunner().invoke(cli, ["filter", str(RUN), "--out", str(out), "--methods",
                                   "ekf,rtss"])
    assert res.exit_code == 0, res.output
    assert {p.name for p in out.iterdir()} == {"ekf.csv", "rtss.csv", "summary.json"}
    res = CliRunner().invoke(cli, ["filter", str(RUN), "--out", str(out), "--methods", "ekf"])
    assert res.exit_code == 0, res.output
    # No rtss.csv of the first run left beside the second run's summary.
    assert {p.name for p in out.iterdir()} == {"ekf.csv", "summary.json"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    assert oct(os.stat(out).st_mode & 0o777) != oct(0o700)  # not mkdtemp's private mode


def test_a_failed_verdict_exits_3_with_outputs_and_force_makes_it_0(tmp_path):
    cfg = tmp_path / "c.json"  # a receiver believed 100x better than it is
    cfg.write_text(json.dumps({"filter": {"gnss_reported_scale": 0.01,
                                          "gnss_sigma_floor_m": 0.0}}))
    for extra, code in (([], 3), (["--force"], 0)):
        out = tmp_path / f"out{code}"
        res = CliRunner().invoke(cli, ["filter", str(RUN), "--out", str(out), "--methods", "ekf",
                                       "--config", str(cfg), *extra])
        assert res.exit_code == code, res.output
        assert "NOT TRUSTWORTHY" in res.output and "rejected" in res.output
        verdict = json.loads((out / "summary.json").read_text())["quality"]["verdict"]
        assert verdict != "ok" and any("rejected" in r for r in verdict)
        assert (out / "ekf.csv").exists()
