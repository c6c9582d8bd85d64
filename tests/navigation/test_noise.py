"""IMU noise measured from the flight, and bias priors widened by the data."""

import dataclasses

import numpy as np

from blends.config import DEG
from blends.data import scenarios
from blends.data.simulator import consistent_flight
from blends.navigation.filters import forward_filter
from blends.navigation.noise import choose_noise_model
from blends.navigation.sensors import ImuData

CONFIG = scenarios.SCENARIO_CONFIG


def test_estimate_matches_the_noise_of_a_flight_that_follows_the_configuration():
    flight = consistent_flight(40.0, CONFIG, 4, motion="figure8")
    choice = choose_noise_model(flight.imu, CONFIG)
    assert choice.source == "estimated" and not choice.warnings
    # Within 10 %: the louder half of the windows reads a few per cent high.
    assert 1.0 <= choice.gyro_arw_deg_rt_h / CONFIG.imu.gyro_arw_deg_rt_h < 1.1
    assert 1.0 <= choice.accel_vrw_m_s_rt_h / CONFIG.imu.accel_vrw_m_s_rt_h < 1.1


def test_vibration_is_measured_and_a_wrong_configuration_called_out():
    sc = scenarios.vibration(8, duration_s=40.0)
    choice = choose_noise_model(sc.flight.imu, sc.config)
    factor = sc.meta["factor"]
    # Vibration while the motors run (most of the log) on top of the sensor noise.
    ratio = choice.accel_vrw_m_s_rt_h / CONFIG.imu.accel_vrw_m_s_rt_h
    assert 0.7 * factor < ratio < 1.5 * np.hypot(factor, 1.0)
    assert any("accel_vrw_m_s_rt_h" in w for w in choice.warnings)
    assert choice.used.accel_vrw_m_s_rt_h == choice.accel_vrw_m_s_rt_h
    forced = choose_noise_model(sc.flight.imu, dataclasses.replace(sc.config,
                                                                   imu_noise="configured"))
    assert forced.source == "configured" and forced.used == CONFIG.imu
    assert forced.warnings  # the disagreement is still reported


def test_large_gyro_turn_on_bias_widens_the_prior():
    flight = consistent_flight(60.0, CONFIG, 6, motion="circle")
    bias = np.array([2900.0, -1500.0, 800.0]) * DEG / 3600.0  # deg/h, as on a DJI/Xsens log
    imu = ImuData(flight.imu.t, flight.imu.gyro + bias, flight.imu.accel)
    config = dataclasses.replace(CONFIG, imu=dataclasses.replace(
        CONFIG.imu, gyro_bias_constant_deg_h=200.0))
    fwd = forward_filter(imu, flight.gnss, config)
    q = fwd.quality()
    true_bg = flight.meta["truth_imu_bias"]["gyro"][0] + bias
    largest = np.max(np.abs(true_bg)) / DEG * 3600.0  # the simulated residual bias added
    widened = q["noise"]["used_model"]["gyro_bias_constant_deg_h"]
    assert 0.95 * largest < widened < 1.05 * largest
    assert any("turn-on bias" in w for w in q["noise"]["warnings"])
    # At rest the bias is measured: the filter's estimate is the true one.
    np.testing.assert_allclose(fwd.records.x_post[0, 13:16], true_bg, atol=3e-4)

