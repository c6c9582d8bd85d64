"""The simulator's option for GNSS errors a flight reveals: off by default (the default
campaign's draws unchanged), and when on, reported accuracies that rise and fall with the
actual error, and multipath that pushes fixes away from the terrain feature."""

import dataclasses

import numpy as np

from blends.config import SimGnssConfig, SimulatorConfig
from blends.data.simulator import (
    campaign_plans,
    draw_gnss_offsets,
    revealed_errors,
    simulate_flight,
)

REVEALING = SimulatorConfig(gnss=SimGnssConfig(revealing_errors=True))


def test_off_by_default_and_drawn_after_the_offsets():
    base = draw_gnss_offsets(SimulatorConfig(), np.random.default_rng(1))
    on = draw_gnss_offsets(REVEALING, np.random.default_rng(1))
    assert "multipath_sites" not in base
    np.testing.assert_array_equal(base["campaign"], on["campaign"])
    np.testing.assert_array_equal(base["zones"], on["zones"])
    assert on["multipath_sites"].shape == (3, REVEALING.gnss.multipath_sites_per_zone, 2)


def test_multipath_pushes_away_and_reported_accuracy_follows():
    t = np.arange(0.0, 60.0, 0.2)
    site = np.array([[0.0, 0.0]])
    ne = np.column_stack([np.linspace(-120.0, 120.0, t.size), np.full(t.size, 5.0)])
    g = dataclasses.replace(REVEALING.gnss, geometry_log_sigma=1e-9,
                            geometry_bias_sigma_m=(0.0, 0.0, 0.0), multipath_sigma_m=(0, 0, 0))
    cfg = dataclasses.replace(REVEALING, gnss=g)
    err, factor, parts = revealed_errors(ne, t, site, cfg, np.random.default_rng(0))
    near = np.argmin(np.linalg.norm(ne, axis=1))
    away = ne[near] / np.linalg.norm(ne[near])
    assert np.dot(err[near, :2], away) > 0.9 * g.multipath_push_m * parts["multipath_fade"][near]
    assert np.all(np.abs(err[[0, -1]]) < 1e-3)  # far from the site: nothing
    assert factor[near] > 2.0 and abs(factor[0] - 1.0) < 1e-6


def test_reported_accuracy_tracks_the_actual_error_on_a_flight():
    plan = campaign_plans(REVEALING, quick=True, flights="mars_1")[0]
    f = simulate_flight(plan, REVEALING, 3)
    parts = f.meta["gnss_error_parts"]
    # The geometry error is the dilution times one per-flight vector: its size and the
    # reported accuracy rise and fall together.
    size = np.linalg.norm(parts["geometry_ned"], axis=1)
    np.testing.assert_allclose(size / parts["dilution"], size[0] / parts["dilution"][0])
    h_acc = np.sqrt(f.gnss.var_ned[:, 0])
    assert np.corrcoef(np.log(h_acc), np.log(parts["reported_factor"]))[0, 1] > 0.8
