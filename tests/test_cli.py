"""The command line on the small INSANE fixture: help, version, filter, clear errors."""

import json
import os

import numpy as np
from click.testing import CliRunner
from conftest import INSANE_FIXTURE

from blends import __version__
from blends.cli import cli
from blends.evaluation.trajectory_io import HEADER, read_trajectory_csv


def test_help_and_version():
    runner = CliRunner()
    res = runner.invoke(cli, ["--help"])
    assert res.exit_code == 0
    for command in ("simulate", "filter", "train", "smooth", "evaluate", "demo"):
        assert command in res.output
    res = runner.invoke(cli, ["--version"])
    assert res.exit_code == 0 and __version__ in res.output


def test_filter_on_the_fixture_writes_parsable_csvs(tmp_path):
    run = INSANE_FIXTURE / "mars_fx"
    res = CliRunner().invoke(cli, ["filter", str(run), "--out", str(tmp_path), "--outage", "2:1"])
    assert res.exit_code == 0, res.output
    for method in ("ekf", "tfs", "rtss"):
        path = tmp_path / f"{method}.csv"
        assert path.read_text().splitlines()[0] == HEADER
        cols = read_trajectory_csv(path)
        assert cols["t"].size > 20
        assert np.all(np.isfinite(np.column_stack(list(cols.values()))))
        # The fixture rests on the ground: positions stay within metres of the pad.
        assert np.ptp(cols["p_n"]) < 10 and np.ptp(cols["p_e"]) < 10
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["outages"] == [[2.0, 1.0]]
    assert set(summary["metrics"]["methods"]) == {"ekf", "tfs", "rtss"}


def test_filter_reports_a_damaged_file_clearly(insane_run, tmp_path):
    imu = next(insane_run.rglob("px4_imu.csv"))
    lines = imu.read_text().splitlines()
    lines[5] = lines[5].replace(",", ",abc,", 1)
    imu.write_text("\n".join(lines) + "\n")
    out = tmp_path / "out"
    res = CliRunner().invoke(cli, ["filter", str(insane_run), "--out", str(out)])
    assert res.exit_code == 2
    assert "px4_imu.csv" in res.output and "line 6" in res.output
    assert not out.exists()  # nothing half-written


def test_filter_writes_at_imu_rate_on_request(tmp_path):
    run = INSANE_FIXTURE / "mars_fx"
    res = CliRunner().invoke(cli, ["filter", str(run), "--out", str(tmp_path), "--imu-rate",
                                   "--methods", "ekf"])
    assert res.exit_code == 0, res.output
    cols = read_trajectory_csv(tmp_path / "ekf.csv")
    dt = np.diff(cols["t"])
    assert 0.004 < np.median(dt) < 0.006  # ~196 Hz IMU, not the 5 Hz record epochs


def test_filter_shows_the_dropped_truncated_line_on_the_console(insane_run, tmp_path):
    imu = insane_run / "mars_fx_sensors" / "px4_imu.csv"
    data = imu.read_bytes()
    imu.write_bytes(data[:-6])  # power loss in the last row
    lines = data.count(b"\n")
    res = CliRunner().invoke(cli, ["filter", str(insane_run), "--out", str(tmp_path / "out"),
                                   "--methods", "ekf"])
    assert res.exit_code == 0, res.output
    assert f"warning: px4_imu.csv, line {lines}: the last line was cut off" in res.output


def test_filter_command_imports_neither_torch_nor_scipy_nor_numba(tmp_path):
    """The whole-process cost: blends filter must not pay for torch, scipy or (with the
    ahead-of-time kernels) numba, whose start-up imports scipy.linalg for its BLAS."""
    import subprocess
    import sys

    from blends import kernels

    heavy = ("torch", "scipy", "matplotlib", "numba")
    if kernels.aot_module() is None:  # no C compiler here: the JIT serves, as it may
        heavy = ("torch", "scipy.special", "scipy.stats", "matplotlib")
    code = ("import sys\n"
            "from blends.cli import cli\n"
            f"sys.argv = ['blends', 'filter', {str(INSANE_FIXTURE / 'mars_fx')!r}, '--out', "
            f"{str(tmp_path)!r}]\n"
            "try:\n    cli()\nexcept SystemExit as exc:\n    assert not exc.code, exc.code\n"
            f"print(sorted(m for m in {heavy!r} if m in sys.modules))\n")
    env = {k: v for k, v in os.environ.items() if k != "BLENDS_KERNELS"}
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=600, env=env)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip().splitlines()[-1] == "[]"
    assert (tmp_path / "summary.json").exists()  # the metrics (truth) path ran too


def test_smoothing_path_imports_no_plotting():
    """blends smooth (the experiment module's smoothing) must not pay for matplotlib or
    folium, which only the evaluation report draws with."""
    import subprocess
    import sys

    code = ("import sys\nfrom blends.experiment import smooth_flight, warm_up\n"
            "print(sorted(m for m in ('matplotlib', 'folium') if m in sys.modules))\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=600)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip().splitlines()[-1] == "[]"
