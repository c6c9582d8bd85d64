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
