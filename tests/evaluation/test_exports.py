"""`blends export`: every format read back by its own library and checked against the CSVs."""

from __future__ import annotations

import datetime as dt
import json
import xml.etree.ElementTree as ET

import gpxpy
import numpy as np
import pytest
from click.testing import CliRunner
from evo.core import metrics as evo_metrics
from evo.tools.file_interface import read_tum_trajectory_file

from blends.cli import cli
from blends.evaluation import exports as EX
from blends.evaluation.trajectory_io import read_trajectory_csv, write_trajectory_csv
from blends.navigation import earth
from blends.navigation import state as st
from blends.navigation.records import Trajectory
from blends.navigation.rotation import dcm_to_quat, euler_to_dcm, quat_to_dcm

REF = (np.deg2rad(30.599929), np.deg2rad(34.867308), 526.594)
T0 = 1_634_567_890.25


def trajectory(method, t, p_ned, euler_deg):
    lat, lon, h = earth.ned_to_geodetic(p_ned, REF)
    x = np.zeros((t.size, st.NX))
    x[:, st.LAT], x[:, st.LON], x[:, st.H] = lat, lon, h
    x[:, st.QUAT] = dcm_to_quat(euler_to_dcm(*np.deg2rad(euler_deg).T))
    P = np.broadcast_to(np.eye(st.NE) * 0.25, (t.size, st.NE, st.NE)).copy()
    return Trajectory(method, t, x, P)


@pytest.fixture
def result_dir(tmp_path):
    """A filter-like result folder: ekf and tfs (the EKF shifted by a known offset)."""
    s = np.arange(0.0, 30.0, 0.2)
    p = np.stack([40 * np.cos(s / 8), 40 * np.sin(s / 8), -12 - 0.1 * s], -1)
    euler = np.stack([5 * np.sin(s), -8 * np.cos(s / 3), 170 * np.sin(s / 10)], -1)
    out = tmp_path / "result"
    write_trajectory_csv(out / "ekf.csv", trajectory("ekf", T0 + s, p, euler), REF)
    write_trajectory_csv(out / "tfs.csv",
                         trajectory("tfs", T0 + s, p + [3.0, -4.0, 0.0], euler), REF)
    (out / "summary.json").write_text("{}")
    (out / "notes.csv").write_text("a, b\n1, 2\n")  # not a trajectory: skipped
    return out


def body_x_in_enu(roll_deg, pitch_deg, yaw_deg):
    """The nose (FLU x) in ENU from heading and pitch, independent of any rotation code."""
    y, p = np.radians(yaw_deg), np.radians(pitch_deg)
    return np.stack([np.sin(y) * np.cos(p), np.cos(y) * np.cos(p), np.sin(p)], -1)


def test_orientation_body_flu_to_enu_analytic_cases():
    # (roll, pitch, yaw) NED/FRD -> where the FLU axes point in ENU.
    cols = {"p_n": np.zeros(4), "p_e": np.zeros(4), "p_d": np.zeros(4),
            "roll": np.array([0.0, 0.0, 0.0, 20.0]), "pitch": np.array([0.0, 0.0, 10.0, 0.0]),
            "yaw": np.array([90.0, 0.0, 90.0, 0.0])}
    _, q = EX.enu_pose(cols)
    R = quat_to_dcm(q)
    # Heading east: FLU equals ENU (x east, y north = left, z up).
    np.testing.assert_allclose(R[0], np.eye(3), atol=1e-12)
    np.testing.assert_allclose(q[0], [1, 0, 0, 0], atol=1e-12)
    # Heading north: the nose is ENU y, the left wing points west.
    np.testing.assert_allclose(R[1][:, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(R[1][:, 1], [-1, 0, 0], atol=1e-12)
    # Nose 10 deg up while heading east.
    np.testing.assert_allclose(R[2][:, 0], [np.cos(np.radians(10)), 0, np.sin(np.radians(10))],
                               atol=1e-12)
    # Right wing down by 20 deg (NED roll +): the left wing (FLU y) rises.
    assert R[3][2, 1] == pytest.approx(np.sin(np.radians(20)))


def test_tum_read_by_evo_matches_the_csv(result_dir):
    paths = EX.export(result_dir, "tum")
    assert [p.name for p in paths] == ["ekf.tum", "tfs.tum"]
    cols = read_trajectory_csv(result_dir / "ekf.csv")
    traj = read_tum_trajectory_file(str(result_dir / "ekf.tum"))
    np.testing.assert_array_equal(traj.timestamps, cols["t"])  # exact, as in the CSV
    np.testing.assert_allclose(traj.positions_xyz,
                               np.column_stack([cols["p_e"], cols["p_n"], -cols["p_d"]]),
                               atol=1e-4)
    R = quat_to_dcm(traj.orientations_quat_wxyz)
    np.testing.assert_allclose(R[:, :, 0], body_x_in_enu(cols["roll"], cols["pitch"],
                                                         cols["yaw"]), atol=1e-6)
    # evo compares any two of them: APE of the TFS against the EKF is the known offset.
    ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    ape.process_data((traj, read_tum_trajectory_file(str(result_dir / "tfs.tum"))))
    assert ape.get_statistic(evo_metrics.StatisticsType.rmse) == pytest.approx(5.0, abs=1e-3)


def test_gpx_read_by_gpxpy_matches_the_csv(result_dir):
    (path,) = EX.export(result_dir, "gpx", result_dir / "out")
    gpx = gpxpy.parse(path.read_text())
    assert [t.name for t in gpx.tracks] == ["ekf", "tfs"]
    for track in gpx.tracks:
        cols = read_trajectory_csv(result_dir / f"{track.name}.csv")
        pts = track.segments[0].points
        np.testing.assert_allclose([p.latitude for p in pts], cols["lat"], atol=1e-9)
        np.testing.assert_allclose([p.longitude for p in pts], cols["lon"], atol=1e-9)
        np.testing.assert_allclose([p.elevation for p in pts], cols["alt"], atol=1e-4)
        assert pts[3].time == dt.datetime.fromtimestamp(cols["t"][3], tz=dt.UTC)


def test_gpx_has_no_calendar_time_for_a_clock_since_boot(tmp_path):
    s = np.arange(0.0, 5.0, 0.5)
    write_trajectory_csv(tmp_path / "px4.csv", trajectory(
        "px4", 12.5 + s, np.zeros((s.size, 3)), np.zeros((s.size, 3))), REF)
    (path,) = EX.export(tmp_path, "gpx")
    assert all(p.time is None for p in gpxpy.parse(path.read_text()).tracks[0].segments[0].points)


def test_kml_and_geojson_coordinates_match_the_csv(result_dir):
    (kml,) = EX.export(result_dir, "kml")
    ns = {"k": "http://www.opengis.net/kml/2.2"}
    marks = ET.parse(kml).getroot().findall(".//k:Placemark", ns)
    assert [m.find("k:name", ns).text for m in marks] == ["ekf", "tfs"]
    (geo,) = EX.export(result_dir, "geojson")
    doc = json.loads(geo.read_text())
    assert doc["type"] == "FeatureCollection"
    for mark, feature in zip(marks, doc["features"], strict=True):
        cols = read_trajectory_csv(result_dir / f"{feature['properties']['method']}.csv")
        want = np.column_stack([cols["lon"], cols["lat"], cols["alt"]])
        assert mark.find(".//k:altitudeMode", ns).text == "absolute"
        text = mark.find(".//k:coordinates", ns).text.split()
        np.testing.assert_allclose([[float(v) for v in c.split(",")] for c in text], want,
                                   atol=1e-9)
        assert feature["geometry"]["type"] == "LineString"
        np.testing.assert_allclose(feature["geometry"]["coordinates"], want, atol=1e-12)
        np.testing.assert_array_equal(feature["properties"]["t"], cols["t"])


def test_combined_csv_holds_every_row_verbatim(result_dir):
    (path,) = EX.export(result_dir, "csv", methods=["tfs"])
    lines = path.read_text().splitlines()
    assert lines[0] == EX.COMBINED_HEADER
    source = (result_dir / "tfs.csv").read_text().splitlines()[1:]
    assert lines[1:] == [f"tfs, {row}" for row in source]


def test_export_command_and_its_errors(result_dir, tmp_path):
    runner = CliRunner()
    res = runner.invoke(cli, ["export", str(result_dir), "--format", "geojson"])
    assert res.exit_code == 0 and "trajectories.geojson" in res.output
    res = runner.invoke(cli, ["export", str(result_dir.parent), "--format", "gpx"])
    assert res.exit_code == 2 and "subfolders result" in res.output
    assert "Traceback" not in res.output
    res = runner.invoke(cli, ["export", str(result_dir), "--format", "kml", "--methods", "rtss"])
    assert res.exit_code == 2 and "no rtss.csv" in res.output
    bad = tmp_path / "bad"
    bad.mkdir()
    text = (result_dir / "ekf.csv").read_text().splitlines()
    fields = text[3].split(", ")
    fields[1] = "nan"
    (bad / "ekf.csv").write_text("\n".join([*text[:3], ", ".join(fields), *text[4:]]) + "\n")
    res = runner.invoke(cli, ["export", str(bad), "--format", "tum"])
    assert res.exit_code == 2 and "ekf.csv:4" in res.output
    assert not (bad / "ekf.tum").exists()
