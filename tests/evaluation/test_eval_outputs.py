"""Trajectory CSV, figures and the report, on small synthetic trajectories."""

from __future__ import annotations

import json
import math
import struct

import numpy as np
import pytest
from rich.console import Console

from blends.data.flight import Flight, GroundTruth
from blends.evaluation import metrics as M
from blends.evaluation import plots as PL
from blends.evaluation import report as R
from blends.evaluation import trajectory_io as TIO
from blends.navigation import earth
from blends.navigation import state as st
from blends.navigation.records import Trajectory
from blends.navigation.rotation import dcm_to_quat, euler_to_dcm
from blends.navigation.sensors import ImuData, PositionFixes

REF = (np.deg2rad(30.599929), np.deg2rad(34.867308), 526.594)
T0 = 1_634_567_890.123456789
EXACT_HEADER = ("t, lat, lon, alt, p_n, p_e, p_d, v_n, v_e, v_d, roll, pitch, yaw, "
                "sigma_n, sigma_e, sigma_d")


def make_trajectory(method, t, p_ned, euler_deg, sigma, v=None):
    lat, lon, h = earth.ned_to_geodetic(p_ned, REF)
    x = np.zeros((t.size, st.NX))
    x[:, st.LAT], x[:, st.LON], x[:, st.H] = lat, lon, h
    x[:, st.VEL] = 0.0 if v is None else v
    r, p, y = np.deg2rad(np.asarray(euler_deg, dtype=float)).T
    x[:, st.QUAT] = dcm_to_quat(euler_to_dcm(r, p, y))
    P = np.broadcast_to(np.eye(st.NE) * 1e-4, (t.size, st.NE, st.NE)).copy()
    P[:, 0, 0], P[:, 1, 1], P[:, 2, 2] = (np.asarray(sigma, dtype=float).T) ** 2
    return Trajectory(method, t, x, P)


def scene(offsets=None, duration=80.0):
    """A flight with truth and one trajectory per method, each off by a constant offset."""
    tt = T0 + np.arange(0.0, duration, 0.1)
    s = tt - T0
    p = np.stack([30 * np.cos(s / 10), 30 * np.sin(s / 10), -10 - 0.02 * s], -1)
    yaw = np.rad2deg(np.arctan2(np.cos(s / 10), -np.sin(s / 10)))
    euler = np.stack([np.zeros_like(s), np.zeros_like(s), yaw], -1)
    q = dcm_to_quat(euler_to_dcm(*np.deg2rad(euler).T))
    truth = GroundTruth(tt, p, q)
    flight = Flight("mars_test", ImuData(tt[:2], np.zeros((2, 3)), np.zeros((2, 3))),
                    PositionFixes(tt[:1], np.array([REF[0]]), np.array([REF[1]]),
                                  np.array([REF[2]]), np.ones((1, 3))), REF, truth=truth)
    offsets = offsets or {"ekf": [2.0, 1.0, 3.0], "tfs": [1.9, 1.1, 2.9],
                          "rtss": [1.95, 1.0, 2.8], "blends": [1.0, 0.5, 2.0]}
    scale = {"ekf": 1.0, "tfs": 0.6, "rtss": 0.6, "blends": 0.4}
    te = tt[::2]
    trs = {}
    for m, off in offsets.items():
        sig = np.tile([1.0, 1.2, 2.0], (te.size, 1)) * scale.get(m, 0.5)
        trs[m] = make_trajectory(m, te, p[::2] + off, euler[::2], sig)
    outages = [(T0 + 30.0, T0 + 40.0)]
    return flight, trs, outages


# --------------------------------------------------------------------------- CSV


def test_csv_header_is_exact(tmp_path):
    _, trs, _ = scene()
    path = TIO.write_trajectory_csv(tmp_path / "ekf.csv", trs["ekf"], REF)
    first = path.read_text().splitlines()[0]
    assert first == EXACT_HEADER == TIO.HEADER


def test_csv_round_trip_of_values(tmp_path):
    t = T0 + np.array([0.0, 0.2, 0.4, 0.6])
    p = np.array([[10.0, -20.0, -5.0], [1000.25, 3.5, -40.0], [-3.0, 2.0, 1.0], [0, 0, 0]])
    euler = np.array([[10.0, -5.0, 170.0], [-30.0, 20.0, -179.5], [0.0, 0.0, 0.0],
                      [45.0, -60.0, 90.0]])
    sigma = np.array([[0.5, 0.6, 1.2], [2.0, 3.0, 4.0], [0.01, 0.02, 0.03], [1, 1, 1]])
    v = np.array([[1.0, -2.0, 0.5], [0, 0, 0], [3.25, 0.125, -1.0], [0.1, 0.2, 0.3]])
    tr = make_trajectory("tfs", t, p, euler, sigma, v)
    path = TIO.write_trajectory_csv(tmp_path / "tfs.csv", tr, REF)
    back = TIO.read_trajectory_csv(path)
    assert tuple(back) == TIO.COLUMNS
    np.testing.assert_array_equal(back["t"], t)  # exact: repr round-trips float64
    np.testing.assert_allclose(back["lat"], np.degrees(tr.x[:, 0]), atol=1e-10)
    np.testing.assert_allclose(back["lon"], np.degrees(tr.x[:, 1]), atol=1e-10)
    np.testing.assert_allclose(back["alt"], tr.x[:, 2], atol=1e-4)
    np.testing.assert_allclose(np.c_[back["p_n"], back["p_e"], back["p_d"]], p, atol=1e-4)
    np.testing.assert_allclose(np.c_[back["v_n"], back["v_e"], back["v_d"]], v, atol=1e-5)
    np.testing.assert_allclose(np.c_[back["roll"], back["pitch"], back["yaw"]], euler,
                               atol=1e-6)
    np.testing.assert_allclose(np.c_[back["sigma_n"], back["sigma_e"], back["sigma_d"]],
                               sigma, atol=1e-6)
    # The geodetic columns alone are enough for millimetres.
    p_geo = earth.geodetic_to_ned(np.deg2rad(back["lat"]), np.deg2rad(back["lon"]),
                                  back["alt"], REF)
    np.testing.assert_allclose(p_geo, p, atol=1e-3)


def test_csv_write_many_names_files_by_method(tmp_path):
    _, trs, _ = scene()
    paths = TIO.write_trajectory_csvs(tmp_path, trs, REF)
    assert sorted(p.name for p in paths.values()) == ["blends.csv", "ekf.csv", "rtss.csv",
                                                      "tfs.csv"]
    assert len(TIO.read_trajectory_csv(paths["ekf"])["t"]) == trs["ekf"].t.size


def test_atomic_write_leaves_no_partial_file(tmp_path, monkeypatch):
    _, trs, _ = scene()
    target = tmp_path / "ekf.csv"
    target.write_text("previous complete file\n")
    calls = {"n": 0}
    real = TIO._format_rows

    def failing(*args):
        calls["n"] += 1
        if calls["n"] == 3:
            raise RuntimeError("disk full")
        return real(*args)

    monkeypatch.setattr(TIO, "FORMAT_BLOCK", 4)  # several blocks: fail after two are written
    monkeypatch.setattr(TIO, "_format_rows", failing)
    with pytest.raises(RuntimeError, match="disk full"):
        TIO.write_trajectory_csv(target, trs["ekf"], REF)
    assert target.read_text() == "previous complete file\n"
    calls["n"] = 0
    with pytest.raises(RuntimeError):
        TIO.write_trajectory_csv(tmp_path / "new.csv", trs["ekf"], REF)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ekf.csv"]  # no temp, no new.csv


def test_csv_refuses_negative_variance(tmp_path):
    _, trs, _ = scene()
    tr = trs["ekf"]
    tr.P[7, 1, 1] = -1.0
    with pytest.raises(ValueError, match="negative position variance at epoch 7"):
        TIO.write_trajectory_csv(tmp_path / "x.csv", tr, REF)
    assert not (tmp_path / "x.csv").exists()


def test_csv_reader_errors_name_file_line_and_column(tmp_path):
    good = TIO.write_trajectory_csv(tmp_path / "g.csv", scene()[1]["ekf"], REF)
    lines = good.read_text().splitlines()

    def write(name, text):
        p = tmp_path / name
        p.write_text(text)
        return p

    bad_header = write("h.csv", lines[0].replace("lon", "long") + "\n" + lines[1] + "\n")
    with pytest.raises(TIO.TrajectoryCsvError, match=r"h\.csv:1: column 3 .*'long'.*'lon'"):
        TIO.read_trajectory_csv(bad_header)
    fields = lines[2].split(", ")
    fields[4] = "abc"
    bad_value = write("v.csv", "\n".join([lines[0], lines[1], ", ".join(fields)]) + "\n")
    with pytest.raises(TIO.TrajectoryCsvError, match=r"v\.csv:3: column 5 \(p_n\).*'abc'"):
        TIO.read_trajectory_csv(bad_value)
    short = write("s.csv", "\n".join([lines[0], lines[1], "1.0, 2.0"]) + "\n")
    with pytest.raises(TIO.TrajectoryCsvError, match=r"s\.csv:3: expected 16 columns, got 2"):
        TIO.read_trajectory_csv(short)
    with pytest.raises(TIO.TrajectoryCsvError, match="empty file"):
        TIO.read_trajectory_csv(write("e.csv", ""))
    with pytest.raises(TIO.TrajectoryCsvError, match="cannot read"):
        TIO.read_trajectory_csv(tmp_path / "absent.csv")
    compact = write("c.csv", "\n".join(line.replace(", ", ",") for line in lines) + "\n\n")
    assert TIO.read_trajectory_csv(compact)["t"].size == len(lines) - 1


# --------------------------------------------------------------------------- figures


def png_size(path):
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", data[16:24])


def test_every_plot_writes_a_png(tmp_path):
    flight, trs, outages = scene()
    series = M.compute_series(flight, trs)
    fm = M.evaluate_methods(flight, trs, outages, series=series)
    kw = {"t0": flight.t0, "outages": outages, "flight_name": flight.name}
    made = [
        PL.plot_trajectory(flight, trs, outages, tmp_path / "a.png"),
        PL.plot_trajectory(flight, {"ekf": trs["ekf"]}, [], tmp_path / "a2.png"),
        PL.plot_prmse_improvement(fm, tmp_path / "b.png"),
        PL.plot_prmse_improvement(fm, tmp_path / "b2.png", scope="outage"),
        PL.plot_pci(series, tmp_path / "c.png", **kw),
        PL.plot_position_errors(series, tmp_path / "d.png", **kw),
        PL.plot_position_errors(series, tmp_path / "d2.png", methods=["blends"], **kw),
        PL.plot_outage_error_vs_length({10.0: {"ekf": [1.0, 2.0], "blends": [0.5, 0.7]},
                                        30.0: {"ekf": [5.0, 7.0], "blends": [2.0]}},
                                       tmp_path / "e.png"),
        PL.plot_nees(series, tmp_path / "f.png", **kw),
        PL.plot_monte_carlo({"ekf": [3.0, 3.2, 2.9], "blends": [2.1, 2.0, 2.4]},
                            tmp_path / "g.png", flight_name=flight.name),
    ]
    for p in made:
        w, h = png_size(p)
        assert p.stat().st_size > 5000 and w > 400 and h > 300, p
    assert not list(tmp_path.glob(".*.tmp"))
    with pytest.raises(ValueError):
        PL.plot_prmse_improvement(fm, tmp_path / "x.png", scope="all")


def test_method_order_labels_and_colors():
    assert PL.ordered(["blends", "zeta", "ekf", "oracle", "rtss"]) == [
        "ekf", "rtss", "blends", "oracle", "zeta"]
    assert PL.label("rtss") == "RTSS" and PL.label("my_method") == "my_method"
    assert PL.color("ekf") != PL.color("blends")
    assert PL.color("zeta") == PL.color("zeta")


# --------------------------------------------------------------------------- report


def strict_json(text):
    def refuse(name):
        raise ValueError(f"non-standard JSON constant {name}")
    return json.loads(text, parse_constant=refuse)


def test_report_files_and_metrics_json(tmp_path):
    flight, trs, outages = scene()
    trs_oracle = dict(trs)
    trs_oracle["oracle"] = make_trajectory("oracle", trs["ekf"].t,
                                           M.position_ned(trs["ekf"].x, REF) - [1.99, 0.99, 2.99],
                                           np.zeros((trs["ekf"].t.size, 3)),
                                           np.ones((trs["ekf"].t.size, 3)))
    f1 = M.evaluate_methods(flight, trs_oracle, outages, timings={"ekf": 0.8})
    flight2, trs2, out2 = scene({"ekf": [1.0, 1.0, 1.0], "tfs": [0.5, 0.5, 0.5]}, duration=60.0)
    f2 = M.evaluate_methods(Flight("mars_other", flight2.imu, flight2.gnss, REF,
                                   truth=flight2.truth), trs2, out2)
    fig = PL.plot_monte_carlo({"ekf": [1.0, 2.0]}, tmp_path / "figs" / "mc.png")
    mc = M.summarize_runs([f1, f1])
    ol = M.summarize_outage_lengths({10.0: [f1], 30.0: [f1, f1]})
    paths = R.write_report(tmp_path, {"flights": {"mars_test": f1, "mars_other": f2}},
                           {"monte_carlo": fig, "lost": tmp_path / "nope.png"},
                           {"filter": {"gnss_latency_s": 0.1, "lever_arm_m": (0.1, 0, 0)}},
                           monte_carlo={"mars_test": mc}, outage_lengths=ol,
                           timings={"ekf_s": 0.8, "training": {"epoch": 1.5}},
                           feature_set="paper")
    assert set(paths) == {"json", "md", "html"} and all(p.is_file() for p in paths.values())
    doc = strict_json(paths["json"].read_text())
    assert set(doc["flights"]) == {"mars_test", "mars_other"}
    assert set(doc["flights"]["mars_test"]["methods"]) == {"ekf", "tfs", "rtss", "blends",
                                                           "oracle"}
    assert set(doc["flights"]["mars_other"]["methods"]) == {"ekf", "tfs"}
    assert doc["flights"]["mars_test"]["methods"]["ekf"]["timing_s"] == 0.8
    assert doc["feature_set"] == "paper" and doc["figures_missing"] == ["lost"]
    assert doc["figures"]["monte_carlo"] == "figs/mc.png"
    assert doc["config"]["filter"]["lever_arm_m"] == [0.1, 0, 0]
    assert doc["monte_carlo"]["mars_test"]["n_runs"] == 2
    prm = doc["flights"]["mars_test"]["methods"]["blends"]["prmse"]
    assert prm["3d"] == pytest.approx(math.sqrt(1 + 0.25 + 4), abs=1e-4)

    md = paths["md"].read_text()
    blends_3d = f"{prm['3d']:.3f}"
    row = next(line for line in md.splitlines() if line.startswith("|  | BLENDS |"))
    assert f"**{blends_3d}**" in row  # best among the methods ...
    oracle_row = next(line for line in md.splitlines() if line.startswith("|  | oracle |"))
    assert "**" not in oracle_row  # ... the better oracle is a bound, never marked
    for text in ("| Flight | Method | N [m] | E [m] | D [m] | 3D [m] |", "mars_other",
                 "paper", "Monte Carlo", "Outage length", "Stage timings", "training.epoch",
                 "filter.gnss_latency_s | 0.1 | s", "![monte_carlo](figs/mc.png)",
                 "Figure lost: file missing", "NEES"):
        assert text in md, text

    page = paths["html"].read_text()
    assert page.count("data:image/png;base64,") == 1
    assert "http://" not in page and "https://" not in page and "<link" not in page
    assert f"<b>{blends_3d}</b>" in page and "<style>" in page
    assert not list(tmp_path.glob(".*.tmp"))


def test_terminal_tables_mark_the_best():
    flight, trs, outages = scene()
    fm = M.evaluate_methods(flight, trs, outages)
    text = R.paper_table_text({"flights": {"mars_test": fm}})
    best = f"{fm['methods']['blends']['prmse']['3d']:.3f}*"
    blends_line = next(line for line in text.splitlines() if "BLENDS" in line)
    assert best in blends_line
    assert "*" not in next(line for line in text.splitlines() if " EKF " in line)
    console = Console(record=True, width=200)
    console.print(R.paper_table_rich({"flights": {"mars_test": fm}}))
    out = console.export_text()
    assert "3D [m]" in out and "BLENDS" in out and best[:-1] in out


def test_report_refuses_unknown_metrics_layout(tmp_path):
    with pytest.raises(ValueError, match="expected"):
        R.write_report(tmp_path, {"something": 1}, {}, {})
