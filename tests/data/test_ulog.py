"""PX4 ULog input: both GNSS field layouts, the IMU topic fallbacks, the onboard estimate,
log parameters, damaged logs, and the two shared SITL logs."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import FIXTURES

from blends.cli import cli
from blends.config import FilterConfig
from blends.data.runs import flight_filter_config, load_run
from blends.data.ulog import ULogFormatError, load_ulog
from blends.evaluation.trajectory_io import read_trajectory_csv

SHARED_ULOG = (Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "ulog").resolve()
SHARED_LOGS = ("sample_logging_tagged_and_default_params.ulg", "sample_px4_events.ulg")


def _make_ulog():
    spec = importlib.util.spec_from_file_location("make_ulog", FIXTURES / "make_ulog.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


MU = _make_ulog()


@pytest.fixture(scope="module")
def sim():
    return MU.simulated_flight(40.0, seed=3, name="sim")


@pytest.fixture(scope="module")
def logs(sim, tmp_path_factory):
    root = tmp_path_factory.mktemp("ulog")
    return {lay: MU.write_flight_ulog(sim, root / f"sim_{lay}.ulg", layout=lay)
            for lay in ("int", "deg")}


@pytest.mark.parametrize("layout", ["int", "deg"])
def test_both_layouts_read_as_the_simulated_flight(sim, logs, layout):
    f = load_run(logs[layout])
    rep = f.meta["load_report"]
    assert f.name == f"sim_{layout}" and f.source.startswith("ulog:")
    assert rep["gnss_source"] == {"int": "vehicle_gps_position", "deg": "sensor_gps"}[layout]
    # FRD as logged, float32 on disk; times in seconds since boot.
    np.testing.assert_allclose(f.imu.t, sim.imu.t, rtol=0, atol=1e-6)
    np.testing.assert_allclose(f.imu.gyro, sim.imu.gyro, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(f.imu.accel, sim.imu.accel, rtol=1e-6, atol=1e-6)
    # The 3 leading no-fix rows are dropped; 1e-7 deg is about 1 cm.
    assert rep["gnss_nofix_dropped"] == 3
    np.testing.assert_allclose(f.gnss.t, sim.gnss.t[3:], atol=1e-6)
    np.testing.assert_allclose(f.gnss.lat, sim.gnss.lat[3:], rtol=0, atol=2e-9)
    np.testing.assert_allclose(f.gnss.lon, sim.gnss.lon[3:], rtol=0, atol=2e-9)
    np.testing.assert_allclose(f.gnss.alt, sim.gnss.alt[3:], rtol=0, atol=1e-3)
    # eph is the per-axis horizontal sigma, epv the vertical one.
    np.testing.assert_allclose(f.gnss.var_ned, sim.gnss.var_ned[3:], rtol=1e-6)
    # The reference point is the first valid fix.
    assert f.ref == (f.gnss.lat[0], f.gnss.lon[0], f.gnss.alt[0])
    # Fix types 5/6 are the RTK labels: float (0) then fixed (1).
    n = len(sim.gnss)
    assert len(f.rtk) == n // 5 and set(f.rtk.status) == {0, 1}
    assert np.all(np.diff(f.rtk.status) >= 0) and np.count_nonzero(f.rtk.status) == n // 10
    assert f.meta["log_parameters"] == {"lever_arm_m": (0.0, 0.0, -0.21),
                                        "gnss_latency_s": 0.11}
    # Truth and the onboard estimate (truth + a wander of at most 0.3 m per axis).
    assert rep["truth_source"] == "vehicle_global_position_groundtruth"
    px4 = f.peers["px4"]
    truth_p = np.column_stack([np.interp(px4.t, f.truth.t, f.truth.p_ned[:, k])
                               for k in range(3)])
    from blends.evaluation.metrics import position_ned
    err = position_ned(px4.x, f.ref) - truth_p
    assert 0.05 < np.abs(err).max() < 0.35
    np.testing.assert_allclose(px4.P[:, 0, 0], 0.25, rtol=1e-6)
    np.testing.assert_allclose(px4.P[:, 2, 2], 0.64, rtol=1e-6)
    assert np.all(np.isnan(px4.P[:, 3:, 3:]))


@pytest.mark.parametrize("imu_topic", ["vehicle_imu", "raw"])
def test_imu_topic_fallbacks(sim, tmp_path, imu_topic):
    f = load_ulog(MU.write_flight_ulog(sim, tmp_path / "x.ulg", imu_topic=imu_topic,
                                       estimate=False, truth=False))
    assert f.meta["load_report"]["imu_source"] == {"vehicle_imu": "vehicle_imu",
                                                   "raw": "sensor_gyro"}[imu_topic]
    np.testing.assert_allclose(f.imu.t, sim.imu.t, atol=1e-6)
    np.testing.assert_allclose(f.imu.gyro, sim.imu.gyro, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(f.imu.accel, sim.imu.accel, rtol=1e-5, atol=1e-5)
    assert f.truth is None and f.peers == {}


def test_log_parameters_replace_the_configured_ones_unless_told_not_to(logs):
    f = load_run(logs["int"])
    cfg = FilterConfig(lever_arm_m=(0.1, 0.2, 0.3), gnss_latency_s=0.5)
    used = flight_filter_config(f, cfg)
    assert (used.lever_arm_m, used.gnss_latency_s) == ((0.0, 0.0, -0.21), 0.11)
    kept = FilterConfig(lever_arm_m=(0.1, 0.2, 0.3), use_log_gnss_parameters=False)
    assert flight_filter_config(f, kept) is kept


def test_the_chain_runs_with_the_log_parameters_but_not_for_caller_fixes(logs, monkeypatch):
    import dataclasses

    from blends import pipeline

    seen = []

    def forward_filter(imu, fixes, config, outages):
        seen.append((config.lever_arm_m, config.gnss_latency_s))
        raise RuntimeError("stop after the configuration")

    monkeypatch.setattr(pipeline, "forward_filter", forward_filter)
    f = load_run(logs["int"])
    f = dataclasses.replace(f, meta={**f.meta, "log_parameters": {
        "lever_arm_m": (0.1, -0.2, -0.3), "gnss_latency_s": 0.05}})
    for measurements in (None, f.gnss):
        with pytest.raises(RuntimeError, match="stop"):
            pipeline.run_classical(f, FilterConfig(), measurements=measurements)
    default = FilterConfig()
    assert seen == [((0.1, -0.2, -0.3), 0.05), (default.lever_arm_m, default.gnss_latency_s)]


def _cut(path: Path, out: Path, keep: int) -> Path:
    out.write_bytes(path.read_bytes()[:keep])
    return out


def test_truncated_log_drops_its_last_message_with_a_warning(logs, tmp_path):
    raw = logs["int"].read_bytes()
    f = load_ulog(_cut(logs["int"], tmp_path / "cut.ulg", len(raw) - 7))
    (warning,) = f.meta["load_report"]["warnings"]
    assert "cut.ulg" in warning and f"of {len(raw) - 7}" in warning and "dropped" in warning


@pytest.mark.parametrize("case", ["empty", "not a ulog", "header only", "no gnss topic",
                                  "no fix"])
def test_damaged_logs_raise_clear_errors(sim, logs, tmp_path, case):
    path = tmp_path / "bad.ulg"
    pattern = {"empty": r"expected a ULog file .* got an empty file",
               "not a ulog": r"expected a ULog file",
               "header only": r"expected IMU samples in topic sensor_combined .*truncated",
               "no gnss topic": r"expected GNSS fixes in topic vehicle_gps_position or "
                                r"sensor_gps, found none",
               "no fix": r"expected at least one valid GNSS fix .* \(fix types: \{'2': 200\}"}
    if case == "empty":
        path.write_bytes(b"")
    elif case == "not a ulog":
        path.write_bytes(b"t, a_x\n1, 2\n")
    elif case == "header only":
        _cut(logs["int"], path, 400)
    else:
        MU.write_flight_ulog(sim, path, estimate=False, truth=False,
                             gnss=case != "no gnss topic", fix_type=2)
    with pytest.raises(ULogFormatError, match=pattern[case]) as info:
        load_run(path)
    assert str(info.value).startswith("bad.ulg")
    res = CliRunner().invoke(cli, ["filter", str(path), "--out", str(tmp_path / "out")])
    assert res.exit_code == 2 and "Traceback" not in res.output
    assert not (tmp_path / "out").exists()


def test_time_checks_are_the_shared_ones(sim, tmp_path):
    def duplicate(topic, columns):
        if topic == "sensor_combined":
            columns["timestamp"][100] = columns["timestamp"][99]
        return columns

    path = MU.write_flight_ulog(sim, tmp_path / "dup.ulg", estimate=False, truth=False,
                                edit=duplicate)
    with pytest.raises(ULogFormatError) as info:
        load_ulog(path)
    err = info.value
    assert (err.file, err.unit, err.line, err.column) == ("dup.ulg", "sensor_combined message",
                                                          101, "t")
    assert "expected times to increase" in err.message and "a duplicate time" in err.message
    f = load_ulog(path, timestamp_policy="drop")
    assert len(f.imu) == len(sim.imu) - 1
    assert f.meta["load_report"]["timestamps"]["sensor_combined"]["dropped"] == 1


def test_bad_imu_values_name_topic_message_and_field(sim, tmp_path):
    def damage(topic, columns):
        if topic == "vehicle_imu":
            columns["delta_angle_dt"][7] = 0
        if topic == "sensor_combined":
            columns["accelerometer_m_s2"][41, 1] = np.nan
        return columns

    for imu_topic, where, pattern in (
            ("vehicle_imu", ("vehicle_imu message", 8, "delta_angle_dt"),
             r"expected a positive dt \[us\], got 0.0"),
            ("sensor_combined", ("sensor_combined message", 42, "accelerometer_m_s2[1]"),
             r"expected a finite number, got nan")):
        path = MU.write_flight_ulog(sim, tmp_path / f"{imu_topic}.ulg", imu_topic=imu_topic,
                                    estimate=False, truth=False, edit=damage)
        with pytest.raises(ULogFormatError, match=pattern) as info:
            load_ulog(path)
        assert (info.value.unit, info.value.line, info.value.column) == where


@pytest.mark.parametrize("name", SHARED_LOGS)
def test_shared_px4_logs_filter_like_an_insane_run(name, tmp_path):
    path = SHARED_ULOG / name
    if not path.is_file():
        pytest.skip(f"{path} absent")
    f = load_run(path)
    assert f.meta["load_report"]["imu_source"] == "sensor_combined"
    assert len(f.imu) > 1000 and len(f.gnss) >= 30 and "px4" in f.peers
    res = CliRunner().invoke(cli, ["filter", str(path), "--out", str(tmp_path)])
    # A log whose fixes cover a small part of the IMU span is navigated but flagged.
    assert res.exit_code in (0, 3), res.output
    for method in ("ekf", "tfs", "rtss", "px4"):
        cols = read_trajectory_csv(tmp_path / f"{method}.csv")
        assert np.all(np.isfinite(cols["lat"])) and cols["t"].size > 10
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["flight"] == path.stem and "config" in summary
    assert (summary["quality"]["verdict"] == "ok") == (res.exit_code == 0)
    # The shared logs' fixes hop within a few metres of the first one.
    cols = read_trajectory_csv(tmp_path / "tfs.csv")
    assert np.abs(np.column_stack([cols["p_n"], cols["p_e"], cols["p_d"]])).max() < 50.0


def test_ulog_flight_filters_like_the_same_flight_written_as_insane(sim, logs, tmp_path):
    import dataclasses

    from blends.data.insane import write_insane
    from blends.navigation import earth

    # The same fixes as the log holds (its leading no-fix rows left out).
    write_insane(dataclasses.replace(sim, gnss=sim.gnss.select(np.arange(len(sim.gnss)) >= 3),
                                     rtk=None), tmp_path / "sim")
    out = {}
    for kind, run in (("insane", tmp_path / "sim"), ("ulog", logs["int"])):
        res = CliRunner().invoke(cli, ["filter", str(run), "--out", str(tmp_path / kind)])
        assert res.exit_code == 0, res.output
        out[kind] = {m: read_trajectory_csv(tmp_path / kind / f"{m}.csv")
                     for m in ("ekf", "tfs", "rtss")}
    assert (tmp_path / "ulog" / "px4.csv").is_file()
    assert not (tmp_path / "insane" / "px4.csv").exists()
    for method, a in out["insane"].items():
        b = out["ulog"][method]
        np.testing.assert_allclose(b["t"], a["t"], rtol=0, atol=1e-5)
        ref = (np.radians(a["lat"][0]), np.radians(a["lon"][0]), a["alt"][0])
        pa = earth.geodetic_to_ned(np.radians(a["lat"]), np.radians(a["lon"]), a["alt"], ref)
        pb = earth.geodetic_to_ned(np.radians(b["lat"]), np.radians(b["lon"]), b["alt"], ref)
        # float32 IMU samples and 1 cm fixes in the log: millimetres apart (3.6 mm
        # measured), where a frame, unit or lever-arm slip would be decimetres or more.
        assert np.abs(pb - pa).max() < 0.01, method
        np.testing.assert_allclose(b["sigma_n"], a["sigma_n"], rtol=5e-3)


@pytest.mark.slow
def test_evaluate_on_a_ulog_campaign_shows_the_onboard_estimate(sim, logs, tmp_path):
    import shutil

    data = tmp_path / "campaign"
    data.mkdir()
    shutil.copy(logs["deg"], data / "flight_a.ulg")
    (data / "campaign.json").write_text(json.dumps({"flights": [
        {"name": "flight_a.ulg", "zone": 2, "split": "test", "duration_s": 40.0}]}))
    flight = load_run(data / "flight_a.ulg")
    assert (flight.zone, flight.meta["split"]) == (2, "test")
    config = tmp_path / "config.yaml"
    config.write_text("experiment:\n  outage_margin_s: 5.0\n")
    res = CliRunner().invoke(cli, ["evaluate", str(data), "--out", str(tmp_path / "report"),
                                   "--monte-carlo", "0", "--config", str(config)])
    assert res.exit_code == 0, res.output
    assert "px4" in res.output
    metrics = json.loads((tmp_path / "report" / "metrics.json").read_text())
    px4 = metrics["flights"]["flight_a"]["methods"]["px4"]
    assert 0.05 < px4["prmse"]["3d"] < 0.6  # the fixture's 0.3 m wander
    assert "px4" in (tmp_path / "report" / "report.md").read_text()
