"""The report as a reader meets it: order, folded configuration, units, the map page,
the forward/backward separation and the figures' legends."""

from __future__ import annotations

import re

import numpy as np
import pytest
from test_eval_outputs import REF, scene

from blends.config import Config, to_dict
from blends.evaluation import metrics as M
from blends.evaluation import plots as PL
from blends.evaluation import report as R
from blends.evaluation.map_page import (
    FlightTracks,
    flight_figure,
    truth_columns,
    write_map_page,
)
from blends.evaluation.separation import forward_backward_separation, separation_summary
from blends.evaluation.trajectory_io import trajectory_columns
from blends.navigation import state as st
from blends.navigation.records import FilterRecords


def test_results_and_figures_come_first_and_the_configuration_last_folded(tmp_path):
    flight, trs, outages = scene()
    fm = M.evaluate_methods(flight, trs, outages)
    fig = PL.plot_monte_carlo({"ekf": [1.0, 2.0]}, tmp_path / "mc.png")
    paths = R.write_report(tmp_path, {"flights": {"mars_test": fm}},
                           {"mars_test: Monte Carlo": fig}, to_dict(Config()),
                           timings={"evaluation_s": 12.5},
                           links={"Interactive map": "map.html"})
    page = paths["html"].read_text()
    order = [page.index(t) for t in ("PRMSE over the whole flight", "Inside the outages",
                                     "Figures: mars_test", "data:image/png",
                                     "Consistency (NEES)", "Stage timings", "Definitions",
                                     "<details>", "filter.imu.gyro_arw_deg_rt_h")]
    assert order == sorted(order)
    assert page.index("</details>") > page.index("simulator.campaign.ref_lat_deg")
    assert '<a href="map.html">Interactive map</a>' in page
    md = paths["md"].read_text()
    assert "<details>" in md and "[Interactive map](map.html)" in md
    assert "| evaluation_s | 12.500 |" in md
    assert "max horiz. error in outage [m]" in md and "drift" not in md.split("Definitions")[0]


@pytest.mark.parametrize("key, text, unit", [
    ("simulator.imu.vib_gyro_broadband_rad_s", "0.0008", "rad/s"),
    ("simulator.imu.vib_gyro_harmonic_rms_rad_s", "(0.0006, 0.0006, 0.0003)", "rad/s"),
    ("simulator.imu.jitter_ms", "0.3", "ms"),
    ("simulator.campaign.ref_lat_deg", "30.599929", "deg"),
    ("simulator.campaign.ref_lon_deg", "34.867308", "deg"),
    ("filter.gnss_latency_s", "0.11", "s"),
    ("filter.imu.gyro_arw_deg_rt_h", "0.5", "deg/√h"),
    ("filter.gating_probability", "0.9999", ""),
])
def test_configuration_units_and_full_precision(key, text, unit):
    rows = {r[0]: r[1:] for r in R.config_table(to_dict(Config())).rows}
    assert rows[key] == [text, unit]


def records(t, p_ned, P_pos):
    """FilterRecords with the given positions and position variances (prior = post)."""
    from blends.navigation import earth

    k = t.size
    x = np.zeros((k, st.NX))
    x[:, st.LAT], x[:, st.LON], x[:, st.H] = earth.ned_to_geodetic(p_ned, REF)
    x[:, 6] = 1.0
    P = np.broadcast_to(np.eye(st.NE) * 1e-4, (k, st.NE, st.NE)).copy()
    P[:, 0, 0], P[:, 1, 1], P[:, 2, 2] = np.asarray(P_pos, dtype=float).T
    z3, z15 = np.zeros((k, 3)), np.zeros((k, st.NE))
    return FilterRecords(t, x, z15, P, x.copy(), z15.copy(), P.copy(), P, P, z15, z3,
                         P[:, :3, :3], np.zeros(k, bool), np.zeros(k, bool))


def test_separation_is_forward_minus_backward_against_the_summed_sigma():
    t = 100.0 + np.arange(4.0)
    p_b = np.array([[5.0, -3.0, -20.0]] * 4)
    d = np.array([[1.0, 0.0, 0.0], [0.0, 7.0, 0.0], [0.0, 0.0, -2.0], [0.5, 0.5, 0.5]])
    forward = records(t, p_b + d, np.tile([1.0, 3.0, 1.0], (4, 1)))
    backward = records(t, p_b, np.tile([3.0, 1.0, 0.0], (4, 1)))  # sigma 2, 2, 1
    sep = forward_backward_separation(forward, backward, REF)
    np.testing.assert_allclose(sep.diff_ned, d, atol=1e-6)
    np.testing.assert_allclose(sep.sigma_ned, np.tile([2.0, 2.0, 1.0], (4, 1)))
    np.testing.assert_array_equal(sep.outside(3.0), np.abs(d) > [6.0, 6.0, 3.0])
    summary = separation_summary(sep)
    assert summary["e"]["fraction_outside"] == 0.25 and summary["n"]["fraction_outside"] == 0
    assert summary["e"]["max_normalized"] == pytest.approx(3.5)
    with pytest.raises(ValueError, match="same epochs"):
        forward_backward_separation(forward, records(t + 0.5, p_b, np.ones((4, 3))), REF)


def capture(monkeypatch):
    figs = []
    monkeypatch.setattr(PL, "_save", lambda fig, path: figs.append(fig) or path)
    return figs


def legend_texts(fig):
    return [t.get_text() for ax in fig.axes if ax.get_legend()
            for t in ax.get_legend().get_texts()]


def test_legends_list_only_drawn_lines_and_tfs_rtss_differ(monkeypatch, tmp_path):
    flight, trs, outages = scene()
    series = M.compute_series(flight, trs)
    series["tfs_oracle"] = M.method_series(flight, trs["tfs"])  # no reference: PCI all NaN
    figs = capture(monkeypatch)
    PL.plot_pci(series, tmp_path / "p.png", t0=flight.t0, outages=outages)
    texts = legend_texts(figs[0])
    assert "tfs_oracle" not in texts and {"TFS", "RTSS", "GNSS outage"} <= set(texts)
    tfs, rtss = PL.line_kw("tfs"), PL.line_kw("rtss")
    assert tfs["ls"] != rtss["ls"] and tfs["lw"] > rtss["lw"] and rtss["zorder"] > tfs["zorder"]
    # The outage shading is hatched grey, unlike any method's translucent error band.
    PL.plot_position_errors(series, tmp_path / "e.png", t0=flight.t0, outages=outages,
                            methods=["ekf"])
    ax = figs[1].axes[0]
    hatched = [p for p in ax.patches if p.get_hatch()]
    assert hatched and all(p.get_label() != "±3σ" for p in hatched)


def test_outage_error_plot_is_log_scaled_and_says_what_its_bars_are(monkeypatch, tmp_path):
    figs = capture(monkeypatch)
    PL.plot_outage_error_vs_length({10.0: {"ekf": [40.0, 90.0, 60.0], "tfs": [0.5, 0.7, 0.6]},
                                    60.0: {"ekf": [300.0], "tfs": [2.0]}}, tmp_path / "o.png")
    ax = figs[0].axes[0]
    assert ax.get_yscale() == "log"
    assert "median" in ax.get_title() and "10th-90th percentile" in ax.get_title()


def test_map_page_is_self_contained_and_holds_the_tracks(tmp_path):
    flight, trs, outages = scene()
    tracks = {m: trajectory_columns(tr, REF) for m, tr in trs.items()}
    path = write_map_page(tmp_path / "map.html",
                          [FlightTracks(flight.name, flight.t0, tracks, truth_columns(flight),
                                        outages)])
    page = path.read_text()
    assert not re.search(r"<script[^>]+src=", page) and "<link" not in page
    assert "Plotly.newPlot" in page and len(page) > 1_000_000  # plotly.js is inlined
    for name in ("Truth", "EKF", "TFS", "RTSS", "BLENDS", "GNSS outage (truth)"):
        assert f'"name":"{name}"' in page, name
    # The map panel's EKF trace is the CSV's east/north; the height panel its -p_d.
    fig = flight_figure(FlightTracks(flight.name, flight.t0, tracks))
    ekf = [tr for tr in fig.data if tr.name == "EKF"]
    np.testing.assert_allclose(ekf[0].x, tracks["ekf"]["p_e"])
    np.testing.assert_allclose(ekf[0].y, tracks["ekf"]["p_n"])
    np.testing.assert_allclose(ekf[1].y, -tracks["ekf"]["p_d"])
    np.testing.assert_allclose(ekf[1].x, tracks["ekf"]["t"] - flight.t0)
