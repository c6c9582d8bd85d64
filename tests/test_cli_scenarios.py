"""Every fault of a real log, through ``blends filter``: it navigates within 1.25x the GNSS
fixes' own error against the truth, or it refuses (exit 2 or 3) and says why. Never
exit 0 with a wrong result."""

import dataclasses
import json
import math
import shutil

import numpy as np
import pytest
from click.testing import CliRunner

from blends.cli import cli
from blends.data import faults, scenarios
from blends.data.insane import write_insane
from blends.data.simulator import FlightPlan, simulate_flight
from blends.evaluation.trajectory_io import read_trajectory_csv


@pytest.fixture(scope="module")
def base():
    return simulate_flight(FlightPlan("sc", 1, 60.0, ("figure8",)), None, 1)


def _log(flight):
    """What a logger writes: no truth, no RTK (the error is measured against the
    in-memory truth)."""
    return dataclasses.replace(flight, truth=None, rtk=None)


def error_ratio(flight, out, method="ekf"):
    """The method's 3-D RMS error over the whole trajectory written (every segment from its first
    sample: the post-processed output covers them all, navigated with the alignment
    chosen in hindsight), over the fixes' own RMS in the same span."""
    cols = read_trajectory_csv(out / f"{method}.csv")
    tr = flight.truth
    sel = cols["t"] <= tr.t[-1]
    p = np.column_stack([cols["p_n"], cols["p_e"], cols["p_d"]])[sel]
    p_true = np.column_stack([np.interp(cols["t"][sel], tr.t, tr.p_ned[:, j]) for j in range(3)])
    return float(np.sqrt(np.mean(np.sum((p - p_true) ** 2, axis=1)))) / faults.fixes_rms(
        flight, float(cols["t"][0]))


def _gnss_file_of_another_place(base, run, scratch):
    """The run with px4_gps.csv from a flight 15 deg of latitude away (its own ENU columns
    about its own reference, as a file of another run would have them)."""
    write_insane(_log(base), run)
    other = dataclasses.replace(_log(faults.gnss_elsewhere(base, 15.0)), name="other",
                                ref=(base.ref[0] + math.radians(15.0), *base.ref[1:]))
    write_insane(other, scratch)
    shutil.copy(scratch / "other_sensors" / "px4_gps.csv", run / "sc_sensors" / "px4_gps.csv")


REFUSE, NAVIGATE, EITHER = "refuse", "navigate", "either"
SCENARIOS = {
    # name: (fault, expected outcome, words the output must contain)
    "clean": (lambda f: f, NAVIGATE, ()),
    "imu drop 1 s": (lambda f: faults.imu_drop(f, 1.0, start_s=35.0), NAVIGATE, ()),
    # The second segment starts in the air and then hovers: aligned from its motion.
    "imu drop 5 s": (lambda f: faults.imu_drop(f, 5.0, start_s=35.0), NAVIGATE, ("segments",)),
    "imu drop 30 s": (lambda f: faults.imu_drop(f, 30.0, start_s=15.0), EITHER, ("segments",)),
    "accel in g": (lambda f: faults.accel_units(f, "g"), REFUSE, ("px4_imu.csv", "in g")),
    "accel in mg": (lambda f: faults.accel_units(f, "mg"), REFUSE, ("px4_imu.csv", "in mg")),
    "gyro in deg/s": (faults.gyro_units, REFUSE, ("px4_imu.csv", "deg/s")),
    "z flipped": (faults.flip_z, REFUSE, ("px4_imu.csv", "z axis looks flipped")),
    "IMU time in ns": (lambda f: faults.imu_time_units(f, "ns"), REFUSE, ("px4_imu.csv", "ns")),
    "IMU time in us": (lambda f: faults.imu_time_units(f, "us"), REFUSE, ("px4_imu.csv", "us")),
    "GNSS clock +1000 s": (lambda f: faults.gnss_clock_offset(f, 1000.0), REFUSE,
                           ("px4_gps.csv", "no overlap")),
    "GNSS clock +3 s": (lambda f: faults.gnss_clock_offset(f, 3.0), EITHER, ()),
    # Its spike fails the track check before navigation; the filter rejects the jump, and
    # the check passes without its outliers.
    "GNSS jump 50 m for 2 s": (lambda f: faults.gnss_jump(f, (0.0, 50.0, 0.0), 40.0, 2.0),
                               NAVIGATE, ("rejected as outliers",)),
    # Inside the window that aligns the heading (the vehicle leaves at 24 s): found in the
    # fixes' own track and withheld, it cannot decide the heading.
    "GNSS jump 20 m for 10 s at take-off": (
        lambda f: faults.gnss_jump(f, (20.0, 0.0, 0.0), 30.0, 10.0), NAVIGATE,
        ("GNSS jump", "off by 20", "withheld from the filters")),
    "GNSS of another place": (None, REFUSE, ("px4_gps.csv", "km from the run's reference",
                                             "ENU columns disagree")),
}


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_a_faulty_log_navigates_or_is_refused_with_a_reason(base, tmp_path, name):
    fault, expected, words = SCENARIOS[name]
    run = tmp_path / "run"
    if fault is None:
        _gnss_file_of_another_place(base, run, tmp_path / "other")
    else:
        write_insane(_log(fault(base)), run)
    out = tmp_path / "out"
    res = CliRunner().invoke(cli, ["filter", str(run), "--out", str(out), "--methods", "ekf"])
    assert isinstance(res.exception, SystemExit) or res.exception is None, res.exception
    assert "Traceback" not in res.output
    text = " ".join(res.output.split())
    for word in words:
        assert word in text, f"{name}: {word!r} not in\n{res.output}"
    if res.exit_code == 0:
        assert expected != REFUSE, f"{name}: expected a refusal\n{res.output}"
        ratio = error_ratio(base, out)
        assert ratio <= 1.25, f"{name}: exit 0 with {ratio:.2f}x the fixes' error"
        return
    assert expected != NAVIGATE, f"{name}: refused a clean flight:\n{res.output}"
    assert res.exit_code in (2, 3), res.output
    if res.exit_code == 2:
        assert not out.exists()
    else:  # outputs written, summary says why
        verdict = json.loads((out / "summary.json").read_text())["quality"]["verdict"]
        assert verdict != "ok" and "not trustworthy" in text.lower(), res.output


def test_a_heading_glitch_mid_flight_is_reset_with_attitude_realigned(tmp_path):
    """The gyro reports a 90 deg yaw the vehicle never made, past the alignment and its
    check: the fixes are rejected for the reset time, the reset re-aligns attitude, it is
    reported with its time and cause, and the filter navigates as well as the fixes allow
    afterwards."""
    sc = scenarios.heading_glitch(1, duration_s=140.0)
    run, out = tmp_path / "run", tmp_path / "out"
    write_insane(_log(sc.flight), run)
    config = tmp_path / "filter.json"
    config.write_text(json.dumps({"filter": {  # the consistent flight's sensors
        "gnss_noise": "fixed", "gnss_sigma_horizontal_m": sc.config.gnss_sigma_horizontal_m,
        "gnss_sigma_vertical_m": sc.config.gnss_sigma_vertical_m, "gnss_latency_s": 0.0}}))
    res = CliRunner().invoke(cli, ["filter", str(run), "--out", str(out), "--config",
                                   str(config)])
    assert res.exit_code in (0, 3) and "Traceback" not in res.output, res.output
    quality = json.loads((out / "summary.json").read_text())["quality"]
    t_glitch = sc.meta["glitch_s"]
    (reset,) = quality["resets"]
    assert t_glitch < reset["t"] < t_glitch + sc.config.divergence_reset_after_s + 10.0
    assert "attitude re-aligned" in reset["cause"]
    text = " ".join(res.output.split())
    assert f"filter reset at t = {reset['t']:.1f} s" in text and "attitude re-aligned" in text
    assert f"resets: {reset['t']:.1f} s" in text
    tr = sc.flight.truth
    for method in ("ekf", "tfs", "rtss"):
        cols = read_trajectory_csv(out / f"{method}.csv")
        t = cols["t"] - sc.flight.t0
        p = np.column_stack([cols["p_n"], cols["p_e"], cols["p_d"]])
        p_true = np.column_stack([np.interp(cols["t"], tr.t, tr.p_ned[:, j]) for j in range(3)])
        err = np.linalg.norm(p - p_true, axis=1)
        if method == "tfs":  # the backward filter, restarted past the glitch, covers it
            assert np.sqrt(np.mean(err**2)) < 1.25 * sc.fix_rms_m
            continue
        after = t >= reset["t"]
        assert np.sqrt(np.mean(err[after] ** 2)) < 1.25 * sc.fix_rms_m, method
        # The stretch of rejected fixes before the reset is written with a sigma that
        # covers its error, not as a confident track.
        sigma = np.linalg.norm(np.column_stack([cols["sigma_n"], cols["sigma_e"],
                                                cols["sigma_d"]]), axis=1)
        rejected = (t > reset["t"] - sc.config.divergence_reset_after_s) & (t < reset["t"])
        assert np.all(err[rejected] < 3.0 * sigma[rejected]), method


def _outage_arg(flight, start, end):
    return f"{start - flight.t0:.3f}:{end - start:.3f}"


def _hidden_manoeuvre():
    sc = scenarios.hidden_manoeuvre(4)
    return sc.flight, sc.config, sc.outages[0]


def _default_simulator_early_outage():
    """A default-simulator flight (its own GNSS errors, the default filter configuration)
    that moves horizontally for a few seconds after take-off and then loses GNSS for 54 s,
    11 s after take-off: the heading bank has no clear winner when the outage starts."""
    flight = simulate_flight(FlightPlan("early", 1, 130.0, ("waypoints", "hover")), None, 7)
    rng = np.random.default_rng(1007)
    start = flight.t0 + flight.meta["events"]["liftoff"] + rng.uniform(10.0, 25.0)
    return flight, None, (start, start + rng.uniform(30.0, 60.0))


@pytest.mark.parametrize("make", [_hidden_manoeuvre, _default_simulator_early_outage])
def test_an_outage_while_the_heading_is_unresolved_navigates_or_is_refused(tmp_path, make):
    """The fixes never resolve the heading before an outage that hides the motion (the
    mars_36 class): the outputs hold within the fixes' error and the EKF's sigma, or the
    command exits 3 and says the heading was never resolved (console and summary.json)."""
    flight, config, (start, end) = make()
    run, out = tmp_path / "run", tmp_path / "out"
    write_insane(_log(flight), run)
    args = ["filter", str(run), "--out", str(out), "--outage", _outage_arg(flight, start, end)]
    if config is not None:
        config_file = tmp_path / "filter.json"
        config_file.write_text(json.dumps({"filter": {
            "gnss_noise": "fixed", "gnss_sigma_horizontal_m": config.gnss_sigma_horizontal_m,
            "gnss_sigma_vertical_m": config.gnss_sigma_vertical_m, "gnss_latency_s": 0.0}}))
        args += ["--config", str(config_file)]
    res = CliRunner().invoke(cli, args)
    assert isinstance(res.exception, SystemExit) or res.exception is None, res.exception
    quality = json.loads((out / "summary.json").read_text())["quality"]
    if res.exit_code == 0:
        assert error_ratio(flight, out, "tfs") <= 1.25, res.output
        cols = read_trajectory_csv(out / "ekf.csv")
        tr = flight.truth
        p = np.column_stack([cols["p_n"], cols["p_e"], cols["p_d"]])
        p_true = np.column_stack([np.interp(cols["t"], tr.t, tr.p_ned[:, j]) for j in range(3)])
        sigma = np.linalg.norm(np.column_stack([cols["sigma_n"], cols["sigma_e"],
                                                cols["sigma_d"]]), axis=1)
        assert np.mean(np.linalg.norm(p - p_true, axis=1) <= 3.0 * sigma) >= 0.95
        return
    assert res.exit_code == 3, res.output
    text = " ".join(res.output.split())
    assert "NOT TRUSTWORTHY" in text and "the heading was never resolved" in text, res.output
    assert any("the heading was never resolved" in r for r in quality["verdict"])
    assert quality["segments"][0]["alignment"]["heading_resolved"] is False
