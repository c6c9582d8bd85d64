"""blends batch: the same results as one flight at a time, failures isolated, resuming,
and the same work on a Dask LocalCluster."""

import dataclasses
import json
import os
import platform
import shutil
import subprocess
import sys

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import load_make_fixture

from blends import batch
from blends.cli import cli
from blends.config import Config
from blends.data.insane import load_insane, write_insane
from blends.jobs import process_flight

GOOD = ("fl_1", "fl_2", "fl_3")
OUTPUTS = ("ekf.csv", "tfs.csv", "rtss.csv")


def _stable(summary: dict) -> dict:
    """A summary without what legitimately differs between two runs: wall times."""
    out = {k: v for k, v in summary.items() if k not in ("timings_s", "batch")}
    for method in (out.get("metrics") or {}).get("methods", {}).values():
        method.pop("timing_s", None)
    if out.get("metrics"):
        out["metrics"].pop("timings_s", None)
    return out


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    """Three different 6 s flights and one with a damaged IMU file, processed once."""
    root = tmp_path_factory.mktemp("fleet")
    make = load_make_fixture()
    for i, name in enumerate((*GOOD, "bad")):
        flight = make.make_flight(np.random.default_rng(100 + i))
        write_insane(dataclasses.replace(flight, name=name), root / name)
    imu = root / "bad" / "bad_sensors" / "px4_imu.csv"
    lines = imu.read_text().splitlines()
    lines[5] = lines[5].replace(",", ",abc,", 1)
    imu.write_text("\n".join(lines) + "\n")
    out = tmp_path_factory.mktemp("fleet_out")
    result = batch.run_batch(root, out, Config(), jobs=2)
    return root, out, result


def test_batch_equals_each_flight_alone_and_a_failure_does_not_stop_the_others(
        campaign, tmp_path):
    root, out, result = campaign
    rows = {r["flight"]: r for r in result.rows}
    assert sorted(rows) == sorted((*GOOD, "bad"))
    assert rows["bad"]["status"] == "failed"
    assert "px4_imu.csv" in rows["bad"]["error"] and "line 6" in rows["bad"]["error"]
    for name in GOOD:
        assert rows[name]["status"] == "done", rows[name].get("traceback")
        alone = process_flight(load_insane(root / name), Config(), tmp_path / name)
        for csv_name in OUTPUTS:
            assert (out / name / csv_name).read_bytes() == (tmp_path / name / csv_name
                                                            ).read_bytes()
        summary = json.loads((out / name / "summary.json").read_text())
        assert _stable(summary) == _stable(json.loads(json.dumps(alone.summary, default=float)))
        assert rows[name]["prmse_3d_m"]["tfs"] == pytest.approx(
            alone.metrics["methods"]["tfs"]["prmse"]["3d"])
        assert rows[name]["duration_s"] == pytest.approx(alone.flight.duration_s)
    table = (out / "batch.csv").read_text().splitlines()
    assert table[0].startswith("flight,status,duration_s,verdict,")
    assert len(table) == 1 + 4
    assert len(json.loads((out / "batch.json").read_text())["flights"]) == 4


def test_a_worker_warms_its_model_once_and_not_for_every_flight(campaign, tmp_path,
                                                               monkeypatch):
    from blends import experiment

    calls = []
    monkeypatch.setattr(experiment, "load_model", lambda d: f"model of {d}")
    monkeypatch.setattr(experiment, "warm_up", lambda model, config: calls.append(model))
    monkeypatch.setattr(batch, "_MODELS", {})
    for _ in range(3):
        assert batch._model("m1", Config()) == "model of m1"
    batch._model("m2", Config())
    assert calls == ["model of m1", "model of m2"]

    class Smoothed(Exception):
        pass

    def smooth_flight(*args, **kwargs):
        raise Smoothed

    monkeypatch.setattr(experiment, "smooth_flight", smooth_flight)
    calls.clear()
    with pytest.raises(Smoothed):  # straight to the smoothing, no warm-up on the way
        process_flight(load_insane(campaign[0] / GOOD[0]), Config(), tmp_path / "out",
                       model="model of m1", warm_up=False)
    assert calls == []


def test_resume_skips_unchanged_flights_and_redoes_a_changed_one(campaign, tmp_path):
    root, out, _ = campaign
    shutil.rmtree(root / "bad")  # the failed flight would be retried on every resume
    before = {n: (out / n / "tfs.csv").stat().st_mtime_ns for n in GOOD}
    res = CliRunner().invoke(cli, ["batch", str(root), "--out", str(out), "--jobs", "1"])
    assert res.exit_code == 0, res.output
    assert "0 processed, 3 unchanged" in res.output
    assert {n: (out / n / "tfs.csv").stat().st_mtime_ns for n in GOOD} == before
    imu = root / "fl_2" / "fl_2_sensors" / "px4_imu.csv"
    os.utime(imu, ns=(imu.stat().st_atime_ns, imu.stat().st_mtime_ns + 10**9))
    result = batch.run_batch(root, out, Config(), jobs=1)
    status = {r["flight"]: r["status"] for r in result.rows}
    assert status == {"fl_1": "skipped", "fl_2": "done", "fl_3": "skipped"}
    assert (out / "fl_2" / "tfs.csv").stat().st_mtime_ns != before["fl_2"]
    # Another configuration or method set is another key: everything would be redone.
    run = root / "fl_1"
    key = batch.task_key(run, Config(), ("ekf", "tfs", "rtss"), "none")
    assert key != batch.task_key(run, Config(), ("ekf",), "none")
    other = Config.from_dict({"filter": {"gating_probability": 0.9}})
    assert key != batch.task_key(run, other, ("ekf", "tfs", "rtss"), "none")


def test_dask_local_cluster_gives_the_pool_results(campaign, tmp_path):
    distributed = pytest.importorskip("distributed")
    root, out, _ = campaign
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        result = batch.run_batch(root, tmp_path, Config(), scheduler=cluster)
    assert result.workers == 2
    done = {r["flight"] for r in result.rows if r["status"] == "done"}
    assert set(GOOD) <= done
    assert len({r["worker"] for r in result.rows if r["status"] == "done"}) >= 1
    for name in GOOD:
        for csv_name in OUTPUTS:
            assert (tmp_path / name / csv_name).read_bytes() == (out / name / csv_name
                                                                 ).read_bytes()


def test_discovery_finds_runs_at_any_depth(tmp_path):
    for rel in ("day1/a", "day1/b", "day2/site/c"):
        (tmp_path / rel / f"{rel.rsplit('/', 1)[-1]}_sensors").mkdir(parents=True)
    (tmp_path / ".hidden" / "x" / "x_sensors").mkdir(parents=True)
    names = [n for n, _ in batch.discover_runs(tmp_path)]
    assert names == ["day1/a", "day1/b", "day2/site/c"]
    assert [n for n, _ in batch.discover_runs(tmp_path / "day1" / "a")] == ["a"]


def test_training_samples_built_in_parallel_equal_the_serial_ones():
    from blends.experiment import campaign_samples

    make = load_make_fixture()
    flights = [dataclasses.replace(make.make_flight(np.random.default_rng(200 + i)),
                                   name=f"tr_{i}") for i in range(3)]
    config = Config.from_dict({"experiment": {"train_realizations": 2}})
    serial = campaign_samples(flights[:2], flights[2:], config, np.random.default_rng(5))
    parallel = campaign_samples(flights[:2], flights[2:], config, np.random.default_rng(5),
                                jobs=2)
    for got_flights, want_flights in zip(parallel, serial, strict=True):
        got = [s for samples in got_flights for s in samples]
        want = [s for samples in want_flights for s in samples]
        assert [s.name for s in got] == [s.name for s in want]
        assert len(got) == len(want) > 0
        for a, b in zip(got, want, strict=True):
            for field in dataclasses.fields(a):
                va, vb = getattr(a, field.name), getattr(b, field.name)
                if isinstance(va, np.ndarray):
                    np.testing.assert_array_equal(va, vb, err_msg=field.name)
                else:
                    assert va == vb, field.name


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="mallopt is glibc's")
def test_large_arrays_come_from_the_heap_again_under_dask_settings():
    """A process started as Dask's nanny starts workers (MALLOC_TRIM_THRESHOLD_ set) gets
    its mmap threshold raised, so freeing and reallocating a 1 MB array reuses the heap
    instead of mapping fresh pages (a minor page fault per page)."""
    code = (
        "import resource, numpy as np\n"
        "from blends.batch import heap_for_large_arrays\n"
        "import sys\n"
        "if sys.argv[1] == 'fix': assert heap_for_large_arrays()\n"
        "np.ones(1 << 17); before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt\n"
        "for _ in range(200): np.ones(1 << 17)\n"
        "print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)\n")
    env = {**os.environ, "MALLOC_TRIM_THRESHOLD_": "65536"}
    faults = {mode: int(subprocess.run([sys.executable, "-c", code, mode], env=env, check=True,
                                       capture_output=True, text=True).stdout)
              for mode in ("as_is", "fix")}
    # 200 arrays of 256 pages each: mapped afresh, every page faults once.
    assert faults["as_is"] > 200 * 100
    assert faults["fix"] < 200 * 10
