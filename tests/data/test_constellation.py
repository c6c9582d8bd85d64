"""The satellite-geometry error model (``gnss.satellite_geometry``): least-squares fix
geometry, masking, reacquisition, reported accuracy = UERE x DOP, and default-off."""

import dataclasses

import numpy as np
import pytest

from blends.config import Config, ConfigError, SimGnssConfig, SimulatorConfig
from blends.data import constellation as cn
from blends.data.simulator import campaign_plans, simulate_flight

DEG = np.pi / 180.0


def _sky(n=9, seed=0):
    az, el = cn.draw_constellation(n, 10.0, np.random.default_rng(seed))
    return cn.line_of_sight(az, el), cn.elevation_weights(el)


def test_common_bias_goes_into_the_clock():
    los, w = _sky()
    g, _ = cn.fix_geometry(los, w, np.ones((1, los.shape[0]), dtype=bool))
    np.testing.assert_allclose(g[0] @ np.full(los.shape[0], 3.7), 0.0, atol=1e-12)
    # a bias on one satellite alone does move the fix
    assert np.linalg.norm(g[0][:, 0]) > 0.05


def test_masked_satellite_is_removed_exactly():
    los, w = _sky()
    beta = np.random.default_rng(1).normal(0.0, 1.0, los.shape[0])
    used = np.ones((1, los.shape[0]), dtype=bool)
    used[0, 2] = False
    g, _ = cn.fix_geometry(los, w, used)
    assert np.all(g[0][:, 2] == 0.0)
    keep = used[0]
    h = np.column_stack([-los, np.ones(los.shape[0])])[keep]
    sw = np.sqrt(w[keep])
    x = np.linalg.lstsq(h * sw[:, None], beta[keep] * sw, rcond=None)[0]
    np.testing.assert_allclose(g[0] @ beta, x[:3], atol=1e-12)
    beta[2] += 50.0  # a masked satellite's bias has no effect
    np.testing.assert_allclose(g[0] @ beta, x[:3], atol=1e-12)


def test_dop_of_a_hand_computed_sky_and_no_fix_with_three():
    # zenith plus three satellites on the horizon 120 deg apart, equal weights:
    # N-E block of H^T H = 3/2 I; D and clock: [[1, 1], [1, 4]], whose inverse has 4/3 first
    los = cn.line_of_sight(np.radians([0.0, 0.0, 120.0, 240.0]), np.radians([90.0, 0, 0, 0]))
    used = np.array([[True] * 4, [True, True, True, False]])
    _, dop = cn.fix_geometry(los, np.ones(4), used)
    np.testing.assert_allclose(dop[0], np.sqrt([2 / 3, 2 / 3, 4 / 3]), atol=1e-12)
    assert np.all(np.isnan(dop[1]))


def test_antenna_tilt_and_terrain_mask():
    los = cn.line_of_sight(np.radians([0.0, 180.0, 90.0]), np.radians([15.0, 15.0, 30.0]))
    roll = 20.0 * DEG  # heading north, banked right: the antenna's normal leans east
    c, s = np.cos(roll), np.sin(roll)
    dcm = np.array([[[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]]])
    el = cn.antenna_elevation(los, dcm)[0]
    np.testing.assert_allclose(el[:2], np.arcsin(np.sin(15.0 * DEG) * c), atol=1e-12)
    np.testing.assert_allclose(el[2], np.radians(30.0 + 20.0), atol=1e-12)  # east: higher
    west = cn.line_of_sight(np.radians([270.0]), np.radians([15.0]))
    np.testing.assert_allclose(cn.antenna_elevation(west, dcm)[0], -5.0 * DEG, atol=1e-12)
    # a 25 m high feature of radius 5 m, 20 m north of an antenna 5 m above the ground
    sky = cn.line_of_sight(np.radians([0.0, 0.0, 90.0]), np.radians([30.0, 60.0, 30.0]))
    ned = np.zeros((1, 3))
    blocked = cn.terrain_blocked(ned, np.array([5.0]), sky, np.array([[20.0, 0.0]]), 5.0, 25.0)
    assert blocked[0].tolist() == [True, False, False]  # 5 + 20 tan 30 = 16.5 m < 25 m


def test_reacquisition_waits():
    t = np.arange(10) * 0.5
    vis = np.ones((10, 2), dtype=bool)
    vis[3:5, 0] = False  # lost at 1.5-2.0 s, visible again from 2.5 s
    used = cn.tracked(t, vis, 2.0)
    assert used[:, 1].all()
    assert used[:3, 0].all() and not used[3:8, 0].any() and used[8:, 0].all()  # from 4.0 s


SATELLITES = SimulatorConfig(gnss=SimGnssConfig(revealing_errors=True, satellite_geometry=True))


def test_reported_accuracy_is_uere_times_dop_and_the_error_steps():
    g = dataclasses.replace(SATELLITES.gnss, reported_wander=0.0, multipath_sites_per_zone=0,
                            antenna_mask_deg=12.0)
    cfg = dataclasses.replace(SATELLITES, gnss=g)
    plan = campaign_plans(cfg, quick=True, flights="mars_1")[0]
    f = simulate_flight(plan, cfg, 3)
    p = f.meta["gnss_error_parts"]
    uere = np.sqrt(f.gnss.var_ned[:, 0]) / p["satellite_hdop"]
    np.testing.assert_allclose(uere, uere[0], rtol=2e-3)
    assert g.reported_h_min_m <= uere[0] <= g.reported_h_max_m
    np.testing.assert_allclose(np.sqrt(f.gnss.var_ned[:, 2]) / p["satellite_vdop"], uere[0],
                               rtol=2e-3)
    # the tilted antenna loses satellites in turns: the tracked set changes
    tracked = p["satellite_tracked"]
    assert tracked.shape == (f.gnss.t.size, g.satellites)
    assert np.any(tracked[1:] != tracked[:-1])


def test_off_by_default_leaves_the_flight_unchanged():
    plan = campaign_plans(SimulatorConfig(), quick=True, flights="mars_2")[0]
    base = simulate_flight(plan, SimulatorConfig(), 5)
    other = SimulatorConfig(gnss=SimGnssConfig(satellites=6, reacquire_s=9.0, pdop_mask=2.0,
                                               terrain_feature_height_m=99.0))
    f = simulate_flight(plan, other, 5)
    for a, b in ((base.gnss.lat, f.gnss.lat), (base.gnss.var_ned, f.gnss.var_ned),
                 (base.imu.accel, f.imu.accel), (base.rtk.lat, f.rtk.lat)):
        np.testing.assert_array_equal(a, b)


def test_config_validation():
    with pytest.raises(ConfigError, match="sub-option of revealing_errors"):
        SimGnssConfig(satellite_geometry=True)
    with pytest.raises(ConfigError, match="satellites: expected at least 5"):
        SimGnssConfig(satellites=4)
    with pytest.raises(ConfigError, match="pdop_mask"):
        SimGnssConfig(pdop_mask=0.5)
    with pytest.raises(ConfigError, match="range_multipath_tau_s"):
        SimGnssConfig(range_multipath_tau_s=0.0)
    with pytest.raises(ConfigError, match="sub-option"):
        Config.from_dict({"simulator": {"gnss": {"satellite_geometry": True}}})


def test_nlos_biases_are_positive_and_only_at_low_elevation():
    from blends.data.simulator import satellite_errors

    t = np.arange(0.0, 10.0, 0.2)
    level = np.broadcast_to(np.eye(3), (t.size, 3, 3))
    args = (np.zeros((t.size, 3)), np.full(t.size, 10.0), level, t, np.zeros((0, 2)))
    g = dataclasses.replace(SATELLITES.gnss, nlos_probability=1.0, satellites=30)
    out = satellite_errors(*args, dataclasses.replace(SATELLITES, gnss=g),
                           np.random.default_rng(4))
    low = out["elevation"] < np.radians(g.nlos_elevation_deg)
    assert low.any() and (~low).any()
    assert np.all(out["nlos_bias"][low] > 0.0) and np.all(out["nlos_bias"][~low] == 0.0)
    assert out["tracked"].all()  # level antenna, no terrain: every satellite in the fix
    off = satellite_errors(*args, dataclasses.replace(
        SATELLITES, gnss=dataclasses.replace(g, nlos_probability=0.0)),
        np.random.default_rng(4))
    assert np.all(off["nlos_bias"] == 0.0)
    np.testing.assert_allclose(out["elevation"], off["elevation"])  # drawn before NLOS
