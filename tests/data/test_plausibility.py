"""Input plausibility: each log fault is named with its file; clean flights from any start
(on the pad, in flight) raise nothing."""

import dataclasses

import numpy as np
import pytest

from blends.data import faults
from blends.data.plausibility import (
    MAX_OUTLIER_FRACTION,
    PlausibilityError,
    check_flight,
    recheck_track,
    require_plausible,
    track_consistency,
)
from blends.data.simulator import FlightPlan, simulate_flight
from blends.navigation.sensors import ImuData

FILES = {"imu": "log/px4_imu.csv", "gnss": "log/px4_gps.csv"}


def _flight(seed, pattern, duration=50.0):
    f = simulate_flight(FlightPlan("p", 2, duration, (pattern,)), None, seed)
    return dataclasses.replace(f, files=FILES)


@pytest.fixture(scope="module")
def figure8():
    return _flight(6, "figure8")  # brisk enough for the track to show a clock offset


def _in_flight_start(flight, cut_s):
    """The log of a logger restarted ``cut_s`` after the real start: no rest at all."""
    keep = flight.imu.t >= flight.t0 + cut_s
    imu = ImuData(flight.imu.t[keep], flight.imu.gyro[keep], flight.imu.accel[keep])
    return dataclasses.replace(flight, imu=imu,
                               gnss=flight.gnss.select(flight.gnss.t >= flight.t0 + cut_s))


@pytest.mark.parametrize("seed, pattern", [(4, "lawnmower"), (5, "circle")])
def test_clean_flights_from_the_pad_or_in_flight_raise_nothing(figure8, seed, pattern):
    for flight in (figure8, _flight(seed, pattern)):
        for log in (flight, _in_flight_start(flight, 12.0)):
            assert check_flight(log) == []
            assert require_plausible(log) == []


@pytest.mark.parametrize("fault, check, words", [
    (lambda f: faults.accel_units(f, "g"), "accel_units", ("px4_imu.csv", "in g", "9.7")),
    (lambda f: faults.accel_units(f, "mg"), "accel_units", ("px4_imu.csv", "in mg")),
    (faults.gyro_units, "gyro_units", ("px4_imu.csv", "deg/s", "rad/s")),
    (faults.flip_z, "z_axis", ("px4_imu.csv", "-z")),
    (lambda f: faults.imu_time_units(f, "ns"), "imu_time_units", ("px4_imu.csv", "ns")),
    (lambda f: faults.imu_time_units(f, "us"), "imu_time_units", ("px4_imu.csv", "us")),
    (lambda f: faults.gnss_clock_offset(f, 1000.0), "time_overlap", ("px4_gps.csv", "overlap")),
    (lambda f: faults.gnss_elsewhere(f, 15.0), "gnss_place", ("px4_gps.csv", "km")),
])
def test_each_fault_is_refused_by_its_own_check(figure8, fault, check, words):
    with pytest.raises(PlausibilityError) as info:
        require_plausible(fault(figure8))
    assert check in [f.check for f in info.value.findings]
    for word in words:
        assert word in str(info.value)


def test_the_track_check_sees_a_gyro_scale_and_a_clock_offset(figure8):
    clean = track_consistency(figure8)[0]
    assert clean["n_independent"] > 5 and clean["chi2"] < 2.0
    assert track_consistency(faults.gyro_units(figure8))[0]["chi2"] > 10 * clean["chi2"]
    findings = check_flight(faults.gnss_clock_offset(figure8, 3.0))
    assert [f.check for f in findings] == ["gnss_track"] and not findings[0].fatal
    late = float(str(findings[0]).split("taken as ")[1].split(" s late")[0])
    assert late == pytest.approx(3.0, abs=0.75)
    # The lag search is symmetric: an early clock is found as early.
    results = track_consistency(faults.gnss_clock_offset(figure8, -3.0),
                                np.arange(-5.0, 5.01, 0.25))
    best = np.arange(-5.0, 5.01, 0.25)[int(np.nanargmin([r["chi2"] for r in results]))]
    assert best == pytest.approx(-3.0, abs=0.75)


def _with_biases(flight, gyro_deg_s, accel_mg):
    imu = flight.imu
    return dataclasses.replace(flight, imu=ImuData(
        imu.t, imu.gyro + np.radians(gyro_deg_s), imu.accel + np.asarray(accel_mg) * 9.80665e-3))


# A MEMS gyro's turn-on bias of about 2500 deg/h per axis and a 40 mg accelerometer bias.
GYRO_BIAS_DEG_S = np.array([0.7, -0.6, 0.5])
ACCEL_BIAS_MG = np.array([40.0, -30.0, 20.0])


def test_a_track_that_agrees_once_the_biases_are_removed_loses_its_finding(figure8):
    biased = _with_biases(figure8, GYRO_BIAS_DEG_S, ACCEL_BIAS_MG)
    findings = check_flight(biased)
    assert [f.check for f in findings] == ["gnss_track"]  # the raw readings disagree
    bias = np.r_[ACCEL_BIAS_MG * 9.80665e-3, np.radians(GYRO_BIAS_DEG_S)]
    kept, notes = recheck_track(findings, biased, [(biased.t0, biased.imu.t[-1], bias)])
    assert kept == []
    assert len(notes) == 1 and "once the estimated biases" in notes[0]
    assert "2520 deg/h" in notes[0] and "40 mg" in notes[0]


def test_no_bias_explains_a_clock_offset(figure8):
    late = faults.gnss_clock_offset(_with_biases(figure8, GYRO_BIAS_DEG_S, ACCEL_BIAS_MG), 3.0)
    findings = check_flight(late)
    bias = np.r_[ACCEL_BIAS_MG * 9.80665e-3, np.radians(GYRO_BIAS_DEG_S)]
    kept, notes = recheck_track(findings, late, [(late.t0, late.imu.t[-1], bias)])
    assert [f.check for f in kept] == ["gnss_track"] and notes == []


def _jump_fixes(flight, start_s, length_s):
    rel = flight.gnss.t - flight.t0
    return (rel >= start_s) & (rel < start_s + length_s)


def test_a_short_gnss_jump_the_filter_rejected_loses_the_track_finding(figure8):
    jumped = faults.gnss_jump(figure8, (50.0, 0.0, 0.0), 30.0, 2.0)
    findings = check_flight(jumped)
    assert [f.check for f in findings] == ["gnss_track"]  # the jump's spike disagrees
    no_bias = [(jumped.t0, jumped.imu.t[-1], np.zeros(6))]
    outliers = _jump_fixes(jumped, 30.0, 2.0)
    kept, notes = recheck_track(findings, jumped, no_bias, outliers)
    assert kept == []
    t_out = jumped.gnss.t[outliers] - jumped.t0
    assert len(notes) == 1 and (f"the {np.count_nonzero(outliers)} fixes the filter rejected "
                                f"as outliers (between {t_out[0]:.1f} s and {t_out[-1]:.1f} s)"
                                in notes[0])
    # Without the filter's outliers (or with none), the finding stays.
    assert recheck_track(findings, jumped, no_bias)[0] == findings
    assert recheck_track(findings, jumped, no_bias, np.zeros_like(outliers))[0] == findings


def test_fixes_withheld_as_a_jump_are_left_out_however_many(figure8):
    """A jump found in the fixes' own track (both of its steps) is left out of the track
    comparison whatever its share of the fixes; so are outliers beside it, within their
    limit."""
    jumped = faults.gnss_jump(figure8, (20.0, 0.0, 0.0), 20.0, 15.0)
    findings = check_flight(jumped)
    assert [f.check for f in findings] == ["gnss_track"]
    no_bias = [(jumped.t0, jumped.imu.t[-1], np.zeros(6))]
    inside = _jump_fixes(jumped, 20.0, 15.0)
    assert inside.mean() > MAX_OUTLIER_FRACTION
    assert recheck_track(findings, jumped, no_bias, inside)[0] == findings  # as outliers: no
    kept, notes = recheck_track(findings, jumped, no_bias, None, inside)
    assert kept == [] and f"the {inside.sum()} fixes the filter withheld as GNSS jumps" in notes[0]
    assert "outliers" not in notes[0]  # not needed: not named


def test_no_few_outliers_explain_a_clock_offset(figure8):
    late = faults.gnss_clock_offset(figure8, 3.0)
    findings = check_flight(late)
    no_bias = [(late.t0, late.imu.t[-1], np.zeros(6))]
    rng = np.random.default_rng(4)
    few = rng.random(len(late.gnss)) < 0.04
    assert recheck_track(findings, late, no_bias, few)[0] == findings
    # Leaving out more than MAX_OUTLIER_FRACTION is not tried at all, even where it would
    # cut the disagreeing part out.
    many = _jump_fixes(late, 0.0, 40.0)
    assert recheck_track(findings, late, no_bias, many)[0] == findings


def test_a_clock_offset_on_a_gentle_flight_is_found_by_the_lag_that_fits_better():
    """On this figure-8 a 3 s GNSS clock offset passes the test at lag 0 (the turns are
    slow), but the fit at the offset is markedly better: a finding of its own."""
    flight = dataclasses.replace(
        simulate_flight(FlightPlan("p", 3, 60.0, ("figure8",)), None, 3), files=FILES)
    assert check_flight(flight) == []
    findings = check_flight(faults.gnss_clock_offset(flight, 3.0))
    assert [f.check for f in findings] == ["gnss_clock"] and not findings[0].fatal
    assert findings[0].value == pytest.approx(3.0, abs=0.5)
    assert "px4_gps.csv" in str(findings[0]) and "clock offset" in str(findings[0])
