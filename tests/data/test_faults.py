"""Log faults applied to a Flight: each changes exactly what it says, seeded where random."""

import math

import numpy as np
import pytest

from blends.config import G0
from blends.data import faults
from blends.data.simulator import consistent_flight


@pytest.fixture(scope="module")
def flight():
    return consistent_flight(40.0, seed=2, motion="hover", imu_rate_hz=100.0)


def test_imu_drop_leaves_a_gap_of_the_asked_length(flight):
    dt = np.median(np.diff(flight.imu.t))
    for duration in (1.0, 5.0, 30.0):
        f = faults.imu_drop(flight, duration, start_s=4.0)
        gaps = np.diff(f.imu.t)
        i = int(np.argmax(gaps))
        assert duration - dt < gaps[i] <= duration + 1e-9
        assert f.imu.t[i] - f.t0 == pytest.approx(4.0, abs=dt)
        assert np.sort(gaps)[-2] < 2 * dt  # one gap only
        assert f.meta["faults"] == [f"imu_drop 4.000:{duration:g}"]
    assert flight.meta.get("faults") is None  # the original is untouched


def test_imu_drop_places_itself_from_the_generator(flight):
    a = faults.imu_drop(flight, 5.0, np.random.default_rng(7), margin_s=5.0)
    b = faults.imu_drop(flight, 5.0, np.random.default_rng(7), margin_s=5.0)
    c = faults.imu_drop(flight, 5.0, np.random.default_rng(8), margin_s=5.0)
    assert np.array_equal(a.imu.t, b.imu.t) and not np.array_equal(a.imu.t, c.imu.t)
    start = float(a.imu.t[np.argmax(np.diff(a.imu.t))] - a.t0)
    assert 5.0 - 0.01 <= start <= 40.0 - 5.0 - 5.0
    with pytest.raises(TypeError):
        faults.imu_drop(flight, 5.0)
    with pytest.raises(ValueError, match="too short"):
        faults.imu_drop(flight, 30.0, np.random.default_rng(0))


def test_unit_and_axis_faults_scale_what_they_name(flight):
    imu = flight.imu
    assert np.allclose(faults.accel_units(flight, "g").imu.accel * G0, imu.accel)
    assert np.allclose(faults.accel_units(flight, "mg").imu.accel * G0 / 1000.0, imu.accel)
    f = faults.gyro_units(flight)
    assert np.allclose(f.imu.gyro, np.degrees(imu.gyro)) and f.imu.accel is imu.accel
    f = faults.flip_z(flight)
    assert np.array_equal(f.imu.accel[:, :2], imu.accel[:, :2])
    assert np.array_equal(f.imu.accel[:, 2], -imu.accel[:, 2])
    assert np.array_equal(f.imu.gyro[:, 2], -imu.gyro[:, 2])
    assert np.allclose(faults.imu_time_units(flight, "ns").imu.t, imu.t * 1e9)
    assert np.allclose(faults.imu_time_units(flight, "us").imu.t, imu.t * 1e6)
    with pytest.raises(ValueError):
        faults.accel_units(flight, "ft/s^2")


def test_gnss_faults_move_the_fixes_and_keep_the_truth(flight):
    g = flight.gnss
    f = faults.gnss_clock_offset(flight, 3.0)
    assert np.allclose(f.gnss.t, g.t + 3.0) and np.array_equal(f.gnss.lat, g.lat)
    f = faults.gnss_elsewhere(flight, 15.0)
    assert np.allclose(f.gnss.lat - g.lat, math.radians(15.0))
    assert f.truth is flight.truth and f.imu is flight.imu
    with pytest.raises(ValueError, match="pole"):
        faults.gnss_elsewhere(flight, 80.0)


def test_a_log_cut_in_flight_loses_everything_before_the_cut(flight):
    t_cut = flight.t0 + 12.0
    f = faults.cut_start(flight, t_cut)
    assert f.imu.t[0] >= t_cut and f.gnss.t[0] >= t_cut and f.truth.t[0] >= t_cut
    assert f.rtk.t[0] >= t_cut and f.imu.t[-1] == flight.imu.t[-1]
    assert len(f.meta["gnss_error_ned"]) == len(f.gnss)
    assert f.meta["faults"] == ["cut_start 12"]


def test_sensor_faults_change_what_they_name(flight):
    rng = np.random.default_rng(0)
    f = faults.gyro_bias(flight, 2900.0, rng)
    bias = (f.imu.gyro - flight.imu.gyro)[0]
    assert np.allclose(f.imu.gyro - flight.imu.gyro, bias)
    assert np.linalg.norm(bias) == pytest.approx(math.radians(2900.0 / 3600.0))
    f = faults.white_vibration(flight, 2.0, 0.04, np.random.default_rng(1))
    rms = np.sqrt(np.mean(np.sum((f.imu.accel - flight.imu.accel) ** 2, axis=1)))
    assert rms == pytest.approx(2.0, rel=0.02)
    f = faults.imu_stamp_jitter(flight, 2e-3, np.random.default_rng(2))
    assert np.all(np.diff(f.imu.t) > 0)
    assert np.std(f.imu.t - flight.imu.t) == pytest.approx(2e-3, rel=0.1)


def test_receiver_faults_move_the_fixes_as_they_say(flight):
    from blends.navigation import earth

    def ned(fl):
        return earth.geodetic_to_ned(fl.gnss.lat, fl.gnss.lon, fl.gnss.alt, flight.ref)

    rng = np.random.default_rng(3)
    for reported in (True, False):
        f = faults.gnss_cold_start(flight, 25.0, rng, reported=reported)
        err = np.linalg.norm(ned(f) - ned(flight), axis=1)
        tau = flight.gnss.t - flight.gnss.t[0]
        assert err[0] == pytest.approx(25.0, rel=1e-6) and np.all(err[tau >= 40.0] < 1e-6)
        assert np.all(np.diff(err[tau < 40.0]) < 0)  # decaying
        extra = f.gnss.var_ned[0] - flight.gnss.var_ned[0]
        assert np.allclose(extra, 625.0 if reported else 0.0)
    f = faults.gnss_altitude_steps(flight, ((10.0, 6.0), (20.0, -9.0)))
    t = flight.gnss.t - flight.t0
    up = flight.gnss.alt
    assert np.allclose(f.gnss.alt[t < 10] - up[t < 10], 0.0, atol=1e-6)
    assert np.allclose(f.gnss.alt[(t >= 10) & (t < 20)] - up[(t >= 10) & (t < 20)], 6.0,
                       atol=1e-6)
    assert np.allclose(f.gnss.alt[t >= 20] - up[t >= 20], -3.0, atol=1e-6)
    f = faults.gnss_jump(flight, (3.0, -4.0, 0.0), 10.0, 5.0)
    moved = ned(f) - ned(flight)
    inside = (t >= 10.0) & (t < 15.0)
    assert inside.any()
    assert np.allclose(moved[inside], [3.0, -4.0, 0.0], atol=1e-6)
    assert np.allclose(moved[~inside], 0.0, atol=1e-6)
    assert np.array_equal(f.gnss.var_ned, flight.gnss.var_ned)
    f = faults.drop_fixes(flight, 0.4, np.random.default_rng(4))
    assert len(f.gnss) / len(flight.gnss) == pytest.approx(0.6, abs=0.08)
    with pytest.raises(ValueError, match="fraction"):
        faults.drop_fixes(flight, 1.0, rng)
