"""The verdict: ok for a filter that matches its data, reasons when it does not."""

import dataclasses

import numpy as np
import pytest
from scipy.stats import chi2

from blends.config import FilterConfig
from blends.data.plausibility import Finding
from blends.data.simulator import consistent_flight
from blends.navigation.alignment import AlignmentError
from blends.navigation.sensors import PositionFixes
from blends.pipeline import run_classical
from blends.quality import assemble_quality, format_quality, rejection_limit

# The flight's fixes have exactly the variances they report.
CONFIG = FilterConfig(gnss_noise="reported", gnss_reported_scale=1.0, gnss_sigma_floor_m=0.0,
                      gnss_latency_s=0.0)


@pytest.fixture(scope="module")
def flight():
    return consistent_flight(60.0, CONFIG, 11, motion="figure8", gnss_sigma_m=(0.5, 0.5, 1.0))


@pytest.fixture(scope="module")
def result(flight):
    return run_classical(flight, CONFIG, methods=("ekf",))


def test_the_rejection_limit_is_the_gate_at_twice_the_sigma():
    assert rejection_limit(0.9999) == pytest.approx(chi2.sf(chi2.ppf(0.9999, 3) / 4, 3))
    assert 0.1 < rejection_limit(0.9999) < 0.2


def test_a_consistent_filter_gets_ok_and_an_overconfident_one_does_not(flight, result):
    good = assemble_quality(result)
    assert good["verdict"] == "ok", good["verdict"]
    assert 1.5 < good["nis"]["mean"] < 4.5
    assert good["fixes"]["used"] > 200 and good["segments"][0]["start"] == 0.0
    # The receiver claims 10x less noise than it has: innovations 10 sigma.
    g = flight.gnss
    claims = dataclasses.replace(flight, gnss=PositionFixes(g.t, g.lat, g.lon, g.alt,
                                                             g.var_ned / 100.0))
    try:
        bad = assemble_quality(run_classical(claims, CONFIG, methods=("ekf",)))
    except AlignmentError as exc:  # refused outright: also a correct answer
        assert "contradicted by the GNSS fixes" in str(exc)
        return
    assert bad["verdict"] != "ok"
    assert any("windows" in r for r in bad["verdict"])
    lines = format_quality(bad)
    assert lines[0] == "quality: NOT TRUSTWORTHY" and any("reason:" in x for x in lines)


def test_a_plausibility_finding_is_a_reason(result):
    finding = Finding("gnss_rtk", "log/px4_gps.csv", "the fixes lie far from RTK", False)
    q = assemble_quality(result, [finding])
    assert q["verdict"] == ["log/px4_gps.csv: the fixes lie far from RTK"]


def test_pessimistic_accuracies_are_explained_on_the_console(flight, result):
    good = format_quality(assemble_quality(result))
    assert not any("pessimistic" in x for x in good)
    # The receiver claims 5x the noise it has: the windows fall below the band.
    g = flight.gnss
    claims = dataclasses.replace(flight, gnss=PositionFixes(g.t, g.lat, g.lon, g.alt,
                                                             g.var_ned * 25.0))
    q = assemble_quality(run_classical(claims, CONFIG, methods=("ekf",)))
    assert q["nis"]["fraction_windows_below_band"] > 0.5
    assert q["nis"]["fraction_windows_above_band"] == 0.0
    lines = format_quality(q)
    assert any("% below the 99 % band" in x for x in lines)
    assert any("pessimistic" in x for x in lines)


def test_the_track_finding_of_a_large_turn_on_bias_goes_once_the_filter_estimates_it():
    from blends.data.plausibility import check_flight
    from blends.data.simulator import FlightPlan, simulate_flight
    from blends.navigation.sensors import ImuData

    f = simulate_flight(FlightPlan("p", 2, 50.0, ("figure8",)), None, 6)
    imu = f.imu  # about 2500 deg/h on every axis, as on a vibrating MEMS gyro, and 40 mg
    f = dataclasses.replace(f, imu=ImuData(imu.t, imu.gyro + np.radians([0.7, -0.6, 0.5]),
                                           imu.accel + np.array([0.4, -0.3, 0.2])))
    findings = check_flight(f)
    assert [x.check for x in findings] == ["gnss_track"]
    q = assemble_quality(run_classical(f, FilterConfig(), methods=("ekf",)), findings)
    assert q["verdict"] == "ok", q["verdict"]
    assert any("agrees with the IMU once the estimated biases" in w for w in q["warnings"])


def test_a_gnss_clock_offset_the_innovations_hide_fails_on_the_two_filters_separation():
    """GPS time against UTC (18 s) on a gentle 60 s flight: the input check and the
    innovations pass it, the trajectory is about 3x worse than the fixes, and only the
    forward and backward filters, each consistent with its own past, disagree."""
    from blends.data import faults
    from blends.data.plausibility import check_flight
    from blends.data.simulator import FlightPlan, simulate_flight
    from blends.evaluation.metrics import position_ned

    clean = simulate_flight(FlightPlan("sc", 1, 60.0, ("figure8",)), None, 3)
    good = assemble_quality(run_classical(clean, FilterConfig(), methods=("ekf", "tfs")))
    assert good["verdict"] == "ok", good["verdict"]
    assert max(good["separation"][a]["fraction_outside"] for a in "ned") < 0.01
    late = faults.gnss_clock_offset(clean, 18.0)
    findings = check_flight(late)
    assert findings == []
    result = run_classical(late, FilterConfig(), methods=("ekf", "tfs"))
    tfs = result.trajectories["tfs"]
    p_true = np.column_stack([np.interp(tfs.t, clean.truth.t, clean.truth.p_ned[:, j])
                              for j in range(3)])
    error = np.sqrt(np.mean(np.sum((position_ned(tfs.x, clean.ref) - p_true) ** 2, axis=1)))
    assert error > 2.0 * faults.fixes_rms(clean, float(tfs.t[0]))  # a wrong answer
    q = assemble_quality(result, findings)
    assert q["verdict"] != "ok"
    assert not any("windows" in r for r in q["verdict"])  # the innovations pass it
    (reason,) = [r for r in q["verdict"] if "forward and backward filters disagree" in r]
    assert "clock offset" in reason and "where consistent filters give 0.3 %" in reason
    # The EKF alone has no backward filter to compare with: no separation, no reason.
    ekf_only = assemble_quality(run_classical(late, FilterConfig(), methods=("ekf",)))
    assert ekf_only["separation"] is None


def test_an_outage_leaves_the_separation_verdict_alone():
    """Inside a 60 s outage both filters coast, and their separation tests the inertial
    error model (39 % of the epochs beyond 3 sigma on this flight, whose heading the
    outage leaves unresolved, a reason of its own): the verdict counts the epochs with a
    fix only."""
    from blends.data.simulator import FlightPlan, simulate_flight
    from blends.evaluation.separation import forward_backward_separation, separation_summary

    f = simulate_flight(FlightPlan("sc", 2, 120.0, ("figure8",)), None, 4)
    result = run_classical(f, FilterConfig(), [(f.t0 + 30.0, f.t0 + 90.0)],
                           methods=("ekf", "tfs"))
    every = separation_summary(forward_backward_separation(result.forward.records,
                                                           result.backward, f.ref))
    assert max(every[a]["fraction_outside"] for a in "ned") > 0.2
    q = assemble_quality(result)
    assert q["verdict"] != "ok" and "heading was never resolved" in q["verdict"][0]
    assert not any("filters disagree" in r for r in q["verdict"]), q["verdict"]
    assert max(q["separation"][a]["fraction_outside"] for a in "ned") < 0.1
    assert q["separation"]["e"]["n_epochs"] < 0.6 * every["e"]["n_epochs"]


def test_the_separation_reason_names_the_worst_axis_and_needs_enough_epochs():
    from blends.quality import SEPARATION_MAX_FRACTION, SEPARATION_MIN_EPOCHS, _separation_reason

    def summary(fractions, n=SEPARATION_MIN_EPOCHS):
        return {a: {"n_epochs": n, "fraction_outside": f}
                for a, f in zip("ned", fractions, strict=True)}

    assert _separation_reason(summary((0.0, SEPARATION_MAX_FRACTION, 0.05))) is None
    reason = _separation_reason(summary((0.12, 0.31, 0.0)))
    assert "their E positions differ by more than 3 sigma at 31 % of the epochs" in reason
    assert _separation_reason(summary((0.5, 0.5, 0.5), n=SEPARATION_MIN_EPOCHS - 1)) is None
    assert _separation_reason(summary((None, None, None), n=0)) is None


def test_a_scan_of_clock_offsets_names_the_one_at_which_the_filters_agree(monkeypatch):
    """A 180 s flight whose GNSS stamps are 1 s late: the separation fails the verdict,
    and the filters run again on shifted fixes agree at +1.0 s, which the reason names
    with the latency to set. GNSS altitude steps, which no shift explains, get no offset.
    (The scan is narrowed to +-4 s here for speed.)"""
    from blends import quality
    from blends.data import faults
    from blends.data.simulator import FlightPlan, simulate_flight
    from blends.quality import clock_offset_advice, explain_separation

    monkeypatch.setattr(quality, "CLOCK_SCAN_S", 4.0)
    clean = simulate_flight(FlightPlan("sc", 1, 180.0, ("figure8",)), None, 1)
    config = FilterConfig()
    late = run_classical(faults.gnss_clock_offset(clean, 1.0), config, methods=("tfs",))
    q = assemble_quality(late)
    explain_separation(q, late, config)
    scan = q["gnss_clock_scan"]
    assert scan["offset_s"] == 1.0 and scan["fraction_outside"] < 0.01
    assert scan["fraction_outside_as_stamped"] > 0.2
    (reason,) = [r for r in q["verdict"] if "filters disagree" in r]
    assert reason.endswith("if the GNSS clock is off, set filter.gnss_latency_s to 1.11")
    assert "stamps are taken as +1.0 s late" in reason
    other = simulate_flight(FlightPlan("sc", 3, 180.0, ("figure8",)), None, 3)
    stepped = run_classical(faults.gnss_altitude_steps(other, ((20.0, 6.0), (40.0, -9.0))),
                            config, methods=("tfs",))
    q = assemble_quality(stepped)
    assert any("filters disagree" in r for r in q["verdict"])
    explain_separation(q, stepped, config)
    assert q["gnss_clock_scan"] is None
    # Stamps early by more than the configured latency: no latency can express it.
    early = {"offset_s": -1.0, "fraction_outside": 0.0, "fraction_outside_as_stamped": 0.5}
    assert clock_offset_advice(early, 0.11).endswith(
        "take that offset off the stamps of the GNSS file")
