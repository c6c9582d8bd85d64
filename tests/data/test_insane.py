"""INSANE loader and writer: frames, clocks, parsing rules, errors, round trips."""

from __future__ import annotations

import json
import math
import pickle
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import INSANE_FIXTURE, load_make_fixture

from blends.data import insane, insane_writer
from blends.data.flight import Flight, GroundTruth
from blends.data.insane import (
    InsaneFormatError,
    find_runs,
    load_campaign,
    load_insane,
    write_insane,
)
from blends.navigation import earth
from blends.navigation.rotation import dcm_to_euler, quat_to_dcm
from blends.navigation.sensors import ImuData, PositionFixes

RUN = INSANE_FIXTURE / "mars_fx"
SENSORS = RUN / "mars_fx_sensors"
M_ENU2NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
FLU2FRD = np.diag([1.0, -1.0, -1.0])
MF = load_make_fixture()


def read_csv(path: Path) -> tuple[list[str] | None, np.ndarray]:
    """An independent, minimal reader: (header names or None, float rows)."""
    lines = path.read_text().splitlines()
    first = lines[0].split(",")[0].strip()
    try:
        float(first)
        names = None
    except ValueError:
        names = [n.strip() for n in lines[0].split(",")]
        lines = lines[1:]
    return names, np.array([[float(v) for v in ln.split(",")] for ln in lines])


def col(path: Path, name: str) -> np.ndarray:
    names, data = read_csv(path)
    names = [n for n in names if n]
    return data[:, names.index(name)]


def rewrite_lines(path: Path, fn) -> None:
    lines = path.read_text().splitlines(keepends=True)
    path.write_text("".join(fn(lines)))


def sensors_of(run: Path) -> Path:
    return run / f"{run.name}_sensors"


@pytest.fixture(scope="module")
def flight() -> Flight:
    return load_insane(RUN)


# ----------------------------------------------------------------------------- the fixture


def test_fixture_loads_with_metadata(flight):
    assert flight.name == "mars_fx"
    assert flight.source == f"insane:{RUN.resolve()}"
    assert flight.zone == 3 and flight.meta["split"] == "test"
    assert len(flight.imu) == 1177
    assert len(flight.gnss) == 29  # 31 rows, 2 no-fix placeholders
    assert len(flight.rtk) == 47 and len(flight.truth) == 420
    assert flight.duration_s == pytest.approx(flight.imu.t[-1] - flight.imu.t[0])
    assert 1.633e9 < flight.t0 < 1.634e9
    assert flight.meta["t_pximu_imugt"] == 0.166213
    assert flight.meta["t_mag_gps"] == 0.359824
    lat, lon, alt = MF.REF_DEG
    assert flight.ref == (math.radians(lat), math.radians(lon), alt)
    rep = flight.meta["load_report"]
    json.dumps(rep)  # a plain dict
    assert rep["gnss_nofix_dropped"] == 2
    assert rep["absent_files"] == []
    assert rep["timestamp_problems"] == 0 and rep["timestamp_rows_dropped"] == 0
    assert rep["imu_gaps"]["count"] == 0 and rep["imu_gaps"]["limit_s"] == 0.05
    assert rep["rtk_source"] == "rtk_gps1.csv" and not rep["rtk_var_assumed"]
    assert rep["truth_source"] == "ground_truth/ground_truth_80hz.csv"
    assert rep["truth_quat_sign_flips"] == 1
    assert rep["gnss_enu_mismatch_max_m"] < 1e-6
    assert rep["rows"]["px4_gps.csv"] == 31


def test_sensors_folder_and_run_folder_load_the_same(flight):
    other = load_insane(SENSORS)
    assert other.name == flight.name and other.zone == flight.zone
    np.testing.assert_array_equal(other.imu.accel, flight.imu.accel)


def test_fixture_is_what_the_script_generates(tmp_path):
    MF.make_fixture(tmp_path)
    ours = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*") if p.is_file())
    committed = sorted(p.relative_to(INSANE_FIXTURE) for p in INSANE_FIXTURE.rglob("*")
                       if p.is_file())
    assert ours == committed
    for rel in ours:
        new, old = (tmp_path / rel).read_bytes(), (INSANE_FIXTURE / rel).read_bytes()
        if rel.suffix == ".csv":
            # Numbers, tolerant of the rounding of libm and BLAS, which differs by CPU:
            # the receiver's errors differed by up to 6e-9 m and m/s on an AMD EPYC.
            n_new, d_new = read_csv(tmp_path / rel)
            n_old, d_old = read_csv(INSANE_FIXTURE / rel)
            assert n_new == n_old
            np.testing.assert_allclose(d_new, d_old, rtol=1e-13, atol=1e-7, err_msg=str(rel))
        else:
            assert new == old, rel
    assert sum(p.stat().st_size for p in INSANE_FIXTURE.rglob("*") if p.is_file()) < 500_000


# ----------------------------------------------------------------------------- frames, clocks


def test_imu_flu_to_frd_and_columns_by_header(flight):
    names, data = read_csv(SENSORS / "px4_imu.csv")
    assert names == ["t", "a_x", "a_y", "a_z", "w_x", "w_y", "w_z"]
    np.testing.assert_array_equal(flight.imu.t, data[:, 0])
    np.testing.assert_array_equal(flight.imu.accel, data[:, 1:4] * [1, -1, -1])
    np.testing.assert_array_equal(flight.imu.gyro, data[:, 4:7] * [1, -1, -1])
    # FLU at rest: +g on z; FRD: -g on z (specific force points up = -down).
    assert np.mean(data[:, 3]) > 9.7 and np.mean(flight.imu.accel[:, 2]) < -9.7
    # Counter-clockwise yaw (seen from above) is +z in FLU and -z in FRD.
    assert np.mean(flight.imu.gyro[:, 2]) == pytest.approx(-math.radians(20.0), abs=1e-3)


def test_imu_columns_mapped_by_header_name(insane_run, flight):
    """A file with the gyro block first loads the same: columns are found by name."""
    path = sensors_of(insane_run) / "px4_imu.csv"
    names, data = read_csv(path)
    order = [0, 4, 5, 6, 1, 2, 3]
    text = ", ".join(names[i] for i in order) + "\n" + "".join(
        ",".join(map(repr, row[order].tolist())) + "\n" for row in data)
    path.write_text(text)
    other = load_insane(insane_run)
    np.testing.assert_array_equal(other.imu.accel, flight.imu.accel)
    np.testing.assert_array_equal(other.imu.gyro, flight.imu.gyro)


def test_gnss_degrees_to_radians_and_enu_variances_to_ned(insane_run):
    path = sensors_of(insane_run) / "px4_gps.csv"
    # Distinct E, N, U variances, so a swapped axis cannot pass.
    names, data = read_csv(path)
    data[:, 7], data[:, 8], data[:, 9] = 0.25, 4.0, 9.0  # cov_p_x (E), cov_p_y (N), cov_p_z (U)
    path.write_text("t, lat, long, alt, p_x, p_y, p_z, cov_p_x, cov_p_y, cov_p_z,\n" + "".join(
        ",".join(map(repr, row.tolist())) + "\n" for row in data))
    f = load_insane(insane_run)
    np.testing.assert_array_equal(f.gnss.var_ned, np.tile([4.0, 0.25, 9.0], (len(f.gnss), 1)))
    good = data[:, 1] != 0.0
    np.testing.assert_array_equal(f.gnss.t, data[good, 0])
    np.testing.assert_allclose(f.gnss.lat, np.radians(data[good, 1]), rtol=1e-15)
    np.testing.assert_allclose(f.gnss.lon, np.radians(data[good, 2]), rtol=1e-15)
    np.testing.assert_array_equal(f.gnss.alt, data[good, 3])
    # The file's ENU p_x/p_y/p_z equal the fixes in NED about the README reference, swapped.
    ned = earth.geodetic_to_ned(f.gnss.lat, f.gnss.lon, f.gnss.alt, f.ref)
    np.testing.assert_allclose(ned, data[good][:, [5, 4, 6]] * [1, 1, -1], atol=1e-6)
    assert np.all(ned[:, 0] < -400) and np.all(ned[:, 1] < -800)  # ~1 km south-west


def test_px4_gps_trailing_comma_header_is_read():
    first = (SENSORS / "px4_gps.csv").read_text().splitlines()[0]
    assert first == "t, lat, long, alt, p_x, p_y, p_z, cov_p_x, cov_p_y, cov_p_z,"
    assert first.count(",") == 10  # 11 header tokens, 10 data columns


def test_rtk_is_shifted_onto_the_imu_clock(flight):
    t_file = col(SENSORS / "rtk_gps1.csv", "t")
    shift = 0.166213
    np.testing.assert_array_equal(flight.rtk.t, t_file - shift)
    # The fixture's RTK epochs are exactly T0 + 0.05 + k/8 on the IMU clock.
    np.testing.assert_array_equal(flight.rtk.t, MF.T0 + 0.05 + 0.125 * np.arange(47))
    # The revised file (IMU clock) agrees for its fixed/float rows.
    _, rev = read_csv(SENSORS / "ground_truth" / "rtk_gps1_data_revised.csv")
    keep = flight.rtk.status >= 0
    np.testing.assert_array_equal(rev[:, 0], flight.rtk.t[keep])
    assert set(flight.rtk.status.tolist()) == {-1, 0, 1}
    np.testing.assert_array_equal(flight.rtk.status, col(SENSORS / "rtk_gps1.csv", "rtk_status"))
    assert flight.rtk.status.dtype == np.int64
    fixed = flight.rtk.status == 1
    np.testing.assert_allclose(flight.rtk.var_ned[fixed],
                               np.tile([1.96e-4, 1.96e-4, 1e-4], (int(fixed.sum()), 1)))


def test_rtk_falls_back_to_the_revised_file(insane_run, flight):
    (sensors_of(insane_run) / "rtk_gps1.csv").unlink()
    f = load_insane(insane_run)
    rep = f.meta["load_report"]
    assert rep["absent_files"] == ["rtk_gps1.csv"]
    assert rep["rtk_source"] == "ground_truth/rtk_gps1_data_revised.csv" and rep["rtk_var_assumed"]
    assert rep["headerless"] == ["ground_truth/rtk_gps1_data_revised.csv"]
    keep = flight.rtk.status >= 0
    assert len(f.rtk) == int(keep.sum())  # headerless: the first row is data, not a header
    np.testing.assert_array_equal(f.rtk.t, flight.rtk.t[keep])
    np.testing.assert_allclose(f.rtk.lat, flight.rtk.lat[keep], rtol=1e-15)
    assert f.rtk.status is None
    np.testing.assert_array_equal(f.rtk.var_ned[0], insane.RTK_REVISED_VAR_NED)


def test_truth_position_enu_to_ned_and_attitude_to_frd_ned(flight):
    names, data = read_csv(SENSORS / "ground_truth" / "ground_truth_80hz.csv")
    assert names == ["t", "p_x", "p_y", "p_z", "q_w", "q_x", "q_y", "q_z"]
    np.testing.assert_array_equal(flight.truth.t, data[:, 0])
    np.testing.assert_array_equal(flight.truth.p_ned, data[:, [2, 1, 3]] * [1, 1, -1])
    r_enu_flu = quat_to_dcm(data[:, 4:8])
    expected = M_ENU2NED @ r_enu_flu @ FLU2FRD
    np.testing.assert_allclose(quat_to_dcm(flight.truth.q_nb), expected, atol=1e-12)
    # Heading: ENU yaw psi (counter-clockwise from east) is NED yaw 90 deg - psi (up to
    # a second-order tilt coupling).
    _, _, yaw = dcm_to_euler(quat_to_dcm(flight.truth.q_nb))
    psi = MF.YAW0_DEG + MF.YAW_RATE_DEG_S * (flight.truth.t - MF.T0)
    err = np.angle(np.exp(1j * (yaw - np.radians(90.0 - psi))))
    assert np.max(np.abs(err)) < 3e-3


def test_truth_quaternion_sign_continuity(flight):
    _, data = read_csv(SENSORS / "ground_truth" / "ground_truth_80hz.csv")
    q_file = data[:, 4:8]
    assert np.sum(np.einsum("ij,ij->i", q_file[1:], q_file[:-1]) < 0) == 1  # a flip in the file
    q = flight.truth.q_nb
    assert np.all(np.einsum("ij,ij->i", q[1:], q[:-1]) > 0)  # none after loading
    assert q[0, 0] >= 0


def test_imu_and_truth_frames_agree_on_gravity(flight):
    """The static specific force in FRD, rotated by R_nb, points up: (0, 0, -g) in NED."""
    r_nb = quat_to_dcm(flight.truth.q_nb)
    idx = np.searchsorted(flight.imu.t, flight.truth.t)
    f_n = np.einsum("nij,nj->ni", r_nb, flight.imu.accel[idx])
    # Tolerance covers the fixture's accel bias; a sign or axis error is off by ~g.
    np.testing.assert_allclose(f_n.mean(axis=0), [0.0, 0.0, -MF.GRAVITY], atol=0.1)


def test_truth_fallbacks(insane_run):
    gt = sensors_of(insane_run) / "ground_truth"
    (gt / "ground_truth_80hz.csv").unlink()
    f = load_insane(insane_run)
    assert f.meta["load_report"]["truth_source"] == "ground_truth/ground_truth_8hz.csv"
    assert "ground_truth/ground_truth_80hz.csv" in f.meta["load_report"]["absent_files"]
    assert 40 <= len(f.truth) <= 48
    shutil.rmtree(gt)
    f = load_insane(insane_run)
    assert f.truth is None and f.rtk is not None
    absent = f.meta["load_report"]["absent_files"]
    assert "ground_truth/ground_truth_8hz.csv" in absent
    (sensors_of(insane_run) / "rtk_gps1.csv").unlink()
    f = load_insane(insane_run)
    assert f.rtk is None and f.truth is None


def test_headerless_primary_file_keeps_its_first_row(insane_run, flight):
    rewrite_lines(sensors_of(insane_run) / "px4_imu.csv", lambda lines: lines[1:])
    f = load_insane(insane_run)
    assert len(f.imu) == len(flight.imu)
    np.testing.assert_array_equal(f.imu.accel, flight.imu.accel)
    assert f.meta["load_report"]["headerless"] == ["px4_imu.csv"]
    # The shipped headerless copy holds every sample, the first one included.
    _, copy = read_csv(SENSORS / "ground_truth" / "px4_imu_data.csv")
    np.testing.assert_array_equal(copy[:, 0], flight.imu.t)


def test_crlf_spaces_and_trailing_blank_lines_are_accepted(insane_run, flight):
    path = sensors_of(insane_run) / "px4_imu.csv"
    lines = path.read_text().splitlines()
    path.write_bytes(("\r\n".join([lines[0]] + [ln.replace(",", ", ") for ln in lines[1:]])
                      + "\r\n\r\n").encode())
    f = load_insane(insane_run)
    np.testing.assert_array_equal(f.imu.gyro, flight.imu.gyro)


def test_plain_files_are_mapped_and_the_others_read_alike_from_a_copy(insane_run, flight):
    import mmap

    path = sensors_of(insane_run) / "px4_imu.csv"
    plain = path.read_bytes()
    assert isinstance(insane._table_bytes(path, "px4_imu.csv"), mmap.mmap)
    for text in (b"\xef\xbb\xbf" + plain, plain.replace(b"\n", b"\r\n"), b"  " + plain,
                 plain + b"0.5,1"):  # BOM, CRLF, leading blanks, a cut-off last line
        path.write_bytes(text)
        assert isinstance(insane._table_bytes(path, "px4_imu.csv"), bytes)
        np.testing.assert_array_equal(load_insane(insane_run).imu.accel, flight.imu.accel)


@pytest.mark.parametrize("crlf", [False, True])
@pytest.mark.parametrize("cell", ["nan", "1.5x", ""])
def test_a_bad_cell_is_named_on_the_mapped_and_the_copied_path(insane_run, crlf, cell):
    path = sensors_of(insane_run) / "px4_imu.csv"
    lines = path.read_text().splitlines()
    fields = lines[39].split(",")
    fields[4] = cell
    lines[39] = ",".join(fields)
    path.write_bytes((("\r\n" if crlf else "\n").join(lines) + ("\r\n" if crlf else "\n"))
                     .encode())
    with pytest.raises(InsaneFormatError) as info:
        load_insane(insane_run)
    err = info.value
    assert (err.file, err.line, err.column) == ("px4_imu.csv", 40, lines[0].split(", ")[4])
    assert ("a finite number" if cell == "nan" else "a number") in err.message


def test_truth_quaternion_norm_has_the_bits_of_numpy_norm():
    rng = np.random.default_rng(3)
    q = rng.normal(size=(1000, 4)) * rng.uniform(1e-3, 1e3, (1000, 1))
    q[0] = [-0.0, 0.0, 1e-160, 1.0]
    table = insane._Table("t.csv", None, tuple(f"q_{a}" for a in "wxyz"), np.asfortranarray(q),
                          np.arange(1000), 2)
    np.testing.assert_array_equal(insane._quat_norm(table), np.linalg.norm(q, axis=1))


def test_reader_threads_only_with_more_than_one_cpu(monkeypatch):
    if not hasattr(insane.os, "sched_getaffinity"):
        pytest.skip("no CPU affinity on this platform")
    monkeypatch.setattr(insane.os, "sched_getaffinity", lambda pid: {0})
    assert insane._one_cpu()
    monkeypatch.setattr(insane.os, "sched_getaffinity", lambda pid: {0, 1})
    assert not insane._one_cpu()


# ----------------------------------------------------------------------------- timestamps


def duplicate_line(path: Path, line: int) -> None:
    rewrite_lines(path, lambda ls: ls[:line] + [ls[line - 1]] + ls[line:])


def test_duplicate_time_is_an_error_with_file_line_and_times(insane_run):
    path = sensors_of(insane_run) / "px4_imu.csv"
    duplicate_line(path, 57)
    t56 = float(path.read_text().splitlines()[56].split(",")[0])
    with pytest.raises(InsaneFormatError) as info:
        load_insane(insane_run)
    err = info.value
    assert (err.file, err.line, err.column) == ("px4_imu.csv", 58, "t")
    assert f"t={t56!r} after t={t56!r} on line 57" in err.message
    assert "duplicate" in err.message and "timestamp_policy='drop'" in err.message


def test_drop_policy_drops_reports_and_never_reorders(insane_run, flight):
    sensors = sensors_of(insane_run)
    duplicate_line(sensors / "px4_imu.csv", 57)
    # A backward step in px4_gps.csv: swap two data rows.
    rewrite_lines(sensors / "px4_gps.csv",
                  lambda ls: ls[:4] + [ls[5], ls[4]] + ls[6:])
    report: dict = {}
    f = load_insane(insane_run, timestamp_policy="drop", report=report)
    assert report is f.meta["load_report"]
    assert report["timestamp_rows_dropped"] == 2 and report["timestamp_problems"] == 2
    imu_rep = report["timestamps"]["px4_imu.csv"]
    assert imu_rep["duplicates"] == 1 and imu_rep["dropped"] == 1
    assert imu_rep["problems"][0]["line"] == 58 and imu_rep["problems"][0]["kind"] == "duplicate"
    np.testing.assert_array_equal(f.imu.t, flight.imu.t)
    gps_rep = report["timestamps"]["px4_gps.csv"]
    assert gps_rep["backward_steps"] == 1 and gps_rep["problems"][0]["line"] == 6
    # Row order kept: the earlier fix that now comes second is the one dropped.
    expected = np.delete(flight.gnss.t, 3)
    np.testing.assert_array_equal(f.gnss.t, expected)


def test_backward_step_in_rtk_is_reported_on_the_imu_clock(insane_run):
    rewrite_lines(sensors_of(insane_run) / "rtk_gps1.csv",
                  lambda ls: ls[:10] + [ls[11], ls[10]] + ls[12:])
    with pytest.raises(InsaneFormatError) as info:
        load_insane(insane_run)
    assert (info.value.file, info.value.line) == ("rtk_gps1.csv", 12)
    assert "backward step" in info.value.message


def test_imu_gaps_are_reported_not_errors(insane_run, flight):
    path = sensors_of(insane_run) / "px4_imu.csv"
    rewrite_lines(path, lambda ls: ls[:101] + ls[121:])  # 20 samples (~0.1 s) lost
    f = load_insane(insane_run)
    gaps = f.meta["load_report"]["imu_gaps"]
    assert gaps["count"] == 1
    assert gaps["gaps"][0]["line"] == 102
    assert gaps["gaps"][0]["t_before"] == flight.imu.t[99]
    assert gaps["gaps"][0]["t_after"] == flight.imu.t[120]
    assert gaps["max_dt_s"] == pytest.approx(flight.imu.t[120] - flight.imu.t[99])
    f = load_insane(insane_run, max_gap_s=0.2)
    assert f.meta["load_report"]["imu_gaps"]["count"] == 0


def test_bad_arguments():
    with pytest.raises(ValueError, match="timestamp_policy"):
        load_insane(RUN, timestamp_policy="sort")
    with pytest.raises(ValueError, match="max_gap_s"):
        load_insane(RUN, max_gap_s=0)
    with pytest.raises(FileNotFoundError):
        load_insane(RUN.parent / "no_such_run")


# ----------------------------------------------------------------------------- errors


def set_cell(path: Path, line: int, column: int, value: str) -> None:
    def edit(lines):
        cells = lines[line - 1].rstrip("\n").split(",")
        cells[column] = value
        lines[line - 1] = ",".join(cells) + "\n"
        return lines

    rewrite_lines(path, edit)


def test_error_text_reads_like_an_editor_location(insane_run):
    set_cell(sensors_of(insane_run) / "px4_imu.csv", 57, 2, "abc")
    with pytest.raises(InsaneFormatError) as info:
        load_insane(insane_run)
    assert str(info.value) == "px4_imu.csv, line 57, column a_y: expected a number, got 'abc'"
    assert isinstance(info.value, ValueError)
    again = pickle.loads(pickle.dumps(info.value))
    assert str(again) == str(info.value) and again.line == 57


CASES = {
    # name: (file, edit(sensors), expected (line, column), message pattern)
    "nan": ("px4_gps.csv", lambda s: set_cell(s / "px4_gps.csv", 4, 3, "nan"),
            (4, "alt"), r"expected a finite number, got 'nan'"),
    "inf": ("ground_truth/ground_truth_80hz.csv",
            lambda s: set_cell(s / "ground_truth/ground_truth_80hz.csv", 300, 5, "-inf"),
            (300, "q_x"), r"expected a finite number, got '-inf'"),
    "overflow": ("rtk_gps1.csv", lambda s: set_cell(s / "rtk_gps1.csv", 9, 4, "1e999"),
                 (9, "alt"), r"expected a finite number, got '1e999'"),
    "empty cell": ("px4_imu.csv", lambda s: set_cell(s / "px4_imu.csv", 1000, 6, ""),
                   (1000, "w_z"), r"expected a number, got an empty cell"),
    "two dots": ("px4_imu.csv", lambda s: set_cell(s / "px4_imu.csv", 3, 0, "1.2.3"),
                 (3, "t"), r"expected a number, got '1.2.3'"),
    "first bad cell wins": ("px4_imu.csv", lambda s: (
        set_cell(s / "px4_imu.csv", 30, 0, "1e5e5"), set_cell(s / "px4_imu.csv", 40, 1, "x")),
        (30, "t"), r"got '1e5e5'"),
    "columns": ("px4_imu.csv", lambda s: set_cell(s / "px4_imu.csv", 12, 3, "1,2"),
                (12, None), r"expected 7 comma-separated values \(t, a_x, .*\), got 8"),
    "blank line": ("px4_gps.csv", lambda s: rewrite_lines(
        s / "px4_gps.csv", lambda ls: ls[:5] + ["\n"] + ls[5:]), (6, None), r"got an empty line"),
    "header name": ("px4_imu.csv", lambda s: set_cell(s / "px4_imu.csv", 1, 2, " a_yy"),
                    (1, 3), r"expected a header like 't, a_x, a_y, a_z, w_x, w_y, w_z', got "
                    r"'a_yy'"),
    "header missing column": ("px4_gps.csv", lambda s: rewrite_lines(
        s / "px4_gps.csv", lambda ls: ["t, lat, long, alt, p_x, p_y, p_z, cov_p_x, cov_p_y,\n"]
        + ls[1:]), (1, None), r"missing cov_p_z"),
    "header duplicate": ("rtk_gps1.csv", lambda s: set_cell(s / "rtk_gps1.csv", 1, 1, " t"),
                         (1, 2), r"expected each column once"),
    "truncated header": ("px4_imu.csv", lambda s: (s / "px4_imu.csv").write_bytes(
        (s / "px4_imu.csv").read_bytes().split(b"\n")[0][:-3]), (1, None), r"truncated"),
    "empty file": ("ground_truth/ground_truth_80hz.csv",
                   lambda s: (s / "ground_truth/ground_truth_80hz.csv").write_bytes(b""),
                   (1, None), r"got an empty file"),
    "header only gps": ("px4_gps.csv", lambda s: rewrite_lines(
        s / "px4_gps.csv", lambda ls: ls[:1]), (None, None), r"at least one data row"),
    "one imu row": ("px4_imu.csv", lambda s: rewrite_lines(
        s / "px4_imu.csv", lambda ls: ls[:2]), (None, None), r"at least 2 IMU samples, got 1"),
    "only no-fix": ("px4_gps.csv", lambda s: rewrite_lines(
        s / "px4_gps.csv", lambda ls: [ls[0], ls[8]]), (None, None), r"no-fix"),
    "bad latitude": ("px4_gps.csv", lambda s: set_cell(s / "px4_gps.csv", 5, 1, "95.5"),
                     (5, "lat"), r"expected a latitude in \[-90, 90\] deg, got 95.5"),
    "zero variance": ("rtk_gps1.csv", lambda s: set_cell(s / "rtk_gps1.csv", 3, 13, "0"),
                      (3, "cov_p_z"), r"expected a positive variance"),
    "rtk status": ("rtk_gps1.csv", lambda s: set_cell(s / "rtk_gps1.csv", 3, 15, "2"),
                   (3, "rtk_status"), r"expected an RTK status"),
    "quaternion norm": ("ground_truth/ground_truth_80hz.csv",
                        lambda s: set_cell(s / "ground_truth/ground_truth_80hz.csv", 7, 4, "0.9"),
                        (7, "q_w"), r"expected a unit quaternion"),
    "missing imu": ("px4_imu.csv", lambda s: (s / "px4_imu.csv").unlink(), (None, None),
                    r"expected this required file"),
    "missing gps": ("px4_gps.csv", lambda s: (s / "px4_gps.csv").unlink(), (None, None),
                    r"expected this required file"),
    "missing readme": ("README.txt", lambda s: (s / "README.txt").unlink(), (None, None),
                       r"expected this required file"),
    "missing time info": ("time_info.yaml", lambda s: (s / "time_info.yaml").unlink(),
                          (None, None), r"expected this required file"),
    "readme no reference": ("README.txt", lambda s: rewrite_lines(
        s / "README.txt", lambda ls: ls[:1] + ls[2:]), (None, None),
        r"expected a line '\[Latitude,Longitude,Altitude\] = lat, lon, alt'"),
    "readme bad number": ("README.txt", lambda s: rewrite_lines(
        s / "README.txt", lambda ls: [ls[0], ls[1].replace("34.867308", "34.86x7308")]
        + ls[2:]), (2, "Longitude"), r"expected a finite number, got '34.86x7308'"),
    "readme two numbers": ("README.txt", lambda s: rewrite_lines(
        s / "README.txt", lambda ls: [ls[0], ls[1].replace(", 526.594000", "")] + ls[2:]),
        (2, None), r"\(3 numbers\)"),
    "time info key": ("time_info.yaml", lambda s: rewrite_lines(
        s / "time_info.yaml", lambda ls: [ln for ln in ls if "t_pximu_imugt" not in ln]),
        (None, "t_pximu_imugt"), r"expected a key 't_pximu_imugt'"),
    "time info value": ("time_info.yaml", lambda s: rewrite_lines(
        s / "time_info.yaml", lambda ls: [ln.replace("0.166213", "soon") for ln in ls]),
        (8, "t_pximu_imugt"), r"expected a finite number of seconds, got 'soon'"),
    "time info yaml": ("time_info.yaml", lambda s: rewrite_lines(
        s / "time_info.yaml", lambda ls: ls[:3] + ["t_end: [1, 2\n"] + ls[4:]), (7, None),
        r"expected YAML"),
    "time info not a mapping": ("time_info.yaml", lambda s: (s / "time_info.yaml").write_text(
        "just text\n"), (None, None), r"expected 'key: value' lines"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_errors_name_file_line_column_and_expectation(insane_run, case):
    rel, edit, (line, column), pattern = CASES[case]
    edit(sensors_of(insane_run))
    with pytest.raises(InsaneFormatError) as info:
        load_insane(insane_run)
    err = info.value
    assert (err.file, err.line, err.column) == (rel, line, column), str(err)
    assert re.search(pattern, err.message), err.message
    assert str(err).startswith(rel + (f", line {line}" if line else ""))
    assert err.path is not None and Path(err.path).name == Path(rel).name


@pytest.mark.parametrize("rel", ["px4_imu.csv", "px4_gps.csv", "rtk_gps1.csv"])
def test_truncated_last_line_is_dropped_with_a_warning(insane_run, rel):
    path = sensors_of(insane_run) / rel
    whole = load_insane(insane_run)
    lines = path.read_bytes().split(b"\n")[:-1]
    path.write_bytes(b"\n".join(lines)[:-4])  # power loss in the middle of the last row
    flight = load_insane(insane_run)
    warnings = flight.meta["load_report"]["warnings"]
    assert warnings == [f"{rel}, line {len(lines)}: the last line was cut off (no newline at "
                        "the end of the file); dropped it"]
    assert flight.meta["load_report"]["rows"][rel] == len(lines) - 2  # header, cut row
    part = {"px4_imu.csv": "imu", "px4_gps.csv": "gnss", "rtk_gps1.csv": "rtk"}[rel]
    np.testing.assert_array_equal(getattr(flight, part).t, getattr(whole, part).t[:-1])


def test_not_a_run_folder(tmp_path):
    (tmp_path / "nothing_here").mkdir()
    with pytest.raises(InsaneFormatError, match="expected a run folder"):
        load_insane(tmp_path / "nothing_here")


# ----------------------------------------------------------------------------- campaign


def test_load_campaign_and_find_runs(tmp_path):
    entries = load_campaign(INSANE_FIXTURE)
    assert entries == [insane.CampaignEntry("mars_fx", 3, "test", 5.999)]
    for name in ("mars_10", "mars_2", "mars_1"):
        (tmp_path / name / f"{name}_sensors").mkdir(parents=True)
    (tmp_path / "loose_sensors").mkdir()
    (tmp_path / "loose_sensors" / "px4_imu.csv").write_text("t\n")
    (tmp_path / ".mars_3.tmp").mkdir()  # writer temporaries are not runs
    (tmp_path / "notes").mkdir()
    assert [p.name for p in find_runs(tmp_path)] == ["loose_sensors", "mars_1", "mars_2",
                                                       "mars_10"]


def write_manifest(directory: Path, flights) -> None:
    (directory / "campaign.json").write_text(json.dumps({"flights": flights, "seed": 1}))


@pytest.mark.parametrize("flights, column, pattern", [
    ([{"name": "mars_fx", "zone": 3, "split": "tset", "duration_s": 1}], "flights[0].split",
     "expected one of 'train', 'val', 'test'"),
    ([{"name": "mars_fx", "zone": "3", "split": "test", "duration_s": 1}], "flights[0].zone",
     "expected a zone number"),
    ([{"name": "mars_fx", "zone": 3, "split": "test", "duration_s": -1}],
     "flights[0].duration_s", "expected a duration"),
    ([{"name": "mars_fx", "zone": 3, "split": "test"}], "flights[0].duration_s",
     "expected a duration"),
    ([{"name": "mars_fx", "zone": 1, "split": "train", "duration_s": 1}] * 2, "flights[1].name",
     "twice"),
    ([{"name": "../x", "zone": 1, "split": "train", "duration_s": 1}], "flights[0].name",
     "expected a run folder name"),
    ([{"name": "mars_99", "zone": 1, "split": "train", "duration_s": 1}], "flights[0].name",
     "expected a run folder 'mars_99' beside campaign.json"),
])
def test_campaign_validation(insane_run, flights, column, pattern):
    write_manifest(insane_run.parent, flights)
    with pytest.raises(InsaneFormatError) as info:
        load_campaign(insane_run.parent)
    assert info.value.file == "campaign.json" and info.value.column == column
    assert pattern in info.value.message


def test_campaign_json_syntax_error_and_zone_lookup(insane_run):
    (insane_run.parent / "campaign.json").write_text('{"flights": [\n  {"name": }\n]}')
    with pytest.raises(InsaneFormatError) as info:
        load_insane(insane_run)
    assert info.value.file == "campaign.json" and info.value.line == 2
    write_manifest(insane_run.parent, [{"name": "other", "zone": 1, "split": "train",
                                        "duration_s": 3.0}])
    f = load_insane(insane_run)
    assert f.zone is None and f.meta["split"] is None
    (insane_run.parent / "campaign.json").unlink()
    f = load_insane(insane_run)
    assert f.zone is None and f.meta["load_report"]["campaign"] is None


# ----------------------------------------------------------------------------- writer


def test_writer_output_follows_the_official_format(flight):
    lines = {p.relative_to(SENSORS).as_posix(): p.read_text().splitlines()
             for p in SENSORS.rglob("*") if p.is_file()}
    assert lines["px4_imu.csv"][0] == "t, a_x, a_y, a_z, w_x, w_y, w_z"
    assert lines["rtk_gps1.csv"][0] == ("t, t_gps, lat, long, alt, p_x, p_y, p_z, v_x, v_y, v_z,"
                                        " cov_p_x, cov_p_y, cov_p_z, gps_fix_type, rtk_status")
    for rel in ("ground_truth/ground_truth_80hz.csv", "ground_truth/ground_truth_8hz.csv"):
        assert lines[rel][0] == "t, p_x, p_y, p_z, q_w, q_x, q_y, q_z"
    for rel, ncol in (("ground_truth/px4_imu_data.csv", 7),
                      ("ground_truth/rtk_gps1_data_revised.csv", 7)):
        float(lines[rel][0].split(",")[0])  # headerless
        assert all(ln.count(",") == ncol - 1 for ln in lines[rel])
    for rel, text in lines.items():
        if rel.endswith(".csv"):
            assert all(" " not in ln for ln in text[1:]), rel  # "," without spaces in data
    # 17 significant digits: every value is the exact float64 it came from.
    t_tok = lines["px4_imu.csv"][1].split(",")[0]
    assert t_tok == format(flight.imu.t[0], ".17g") and float(t_tok) == flight.imu.t[0]
    assert lines["README.txt"][:2] == [
        "Reference GPS coordinates for local ENU conversion",
        "\t [Latitude,Longitude,Altitude] = 30.599929, 34.867308, 526.594000"]
    ti = lines["time_info.yaml"]
    assert ti[0] == "# Time Info" and ti[5] == "# Time Offsets"
    assert re.fullmatch(r"t_total: \d+\.\d{3} # in seconds", ti[1])
    assert re.fullmatch(r"t_begin: \d+\.\d{23} # in seconds", ti[2])
    assert ti[7] == "t_pximu_imugt: 0.166213 # in seconds"
    assert float(ti[2].split()[1]) == flight.truth.t[0]
    # RTK on the GNSS clock: t == t_gps == IMU time + t_pximu_imugt.
    rtk = read_csv(SENSORS / "rtk_gps1.csv")[1]
    np.testing.assert_array_equal(rtk[:, 0], rtk[:, 1])
    np.testing.assert_array_equal(rtk[:, 0], flight.rtk.t + 0.166213)
    np.testing.assert_array_equal(rtk[:, 14], 3.0)


def assert_same_flight(a: Flight, b: Flight, exact_ref: bool = True) -> None:
    assert a.name == b.name
    if exact_ref:
        assert a.ref == b.ref
    np.testing.assert_array_equal(a.imu.t, b.imu.t)
    np.testing.assert_array_equal(a.imu.accel, b.imu.accel)
    np.testing.assert_array_equal(a.imu.gyro, b.imu.gyro)
    for fa, fb in ((a.gnss, b.gnss), (a.rtk, b.rtk)):
        np.testing.assert_array_equal(fa.t, fb.t)
        pa = earth.geodetic_to_ned(fa.lat, fa.lon, fa.alt, a.ref)
        pb = earth.geodetic_to_ned(fb.lat, fb.lon, fb.alt, a.ref)
        np.testing.assert_allclose(pa, pb, atol=1e-4)  # sub-mm
        np.testing.assert_allclose(fa.lat, fb.lat, rtol=1e-14)
        np.testing.assert_array_equal(fa.var_ned, fb.var_ned)
        if fa.status is None:
            assert fb.status is None
        else:
            np.testing.assert_array_equal(fa.status, fb.status)
    np.testing.assert_array_equal(a.truth.t, b.truth.t)
    np.testing.assert_allclose(a.truth.p_ned, b.truth.p_ned, atol=1e-4)
    dots = np.abs(np.einsum("ij,ij->i", a.truth.q_nb, b.truth.q_nb))
    np.testing.assert_allclose(dots, 1.0, atol=1e-12)
    np.testing.assert_allclose(np.abs(a.truth.q_nb), np.abs(b.truth.q_nb), atol=1e-12)


def test_round_trip_of_a_generated_flight(tmp_path):
    original = MF.make_flight(np.random.default_rng(MF.SEED))
    sensors = write_insane(original, tmp_path / "run")
    assert sensors == tmp_path / "run" / "mars_fx_sensors"
    loaded = load_insane(tmp_path / "run")
    assert_same_flight(original, loaded)
    # RTK round trip through the GNSS clock is exact (the offset has 6 decimals).
    np.testing.assert_array_equal(loaded.rtk.t, original.rtk.t)
    assert loaded.meta["load_report"]["gnss_nofix_dropped"] == 0


def test_round_trip_of_a_loaded_flight_keeps_offsets(tmp_path, flight):
    write_insane(flight, tmp_path)  # an existing folder: the run goes inside it
    again = load_insane(tmp_path / "mars_fx_sensors")
    assert_same_flight(flight, again)
    assert again.meta["t_pximu_imugt"] == 0.166213 and again.meta["t_mag_gps"] == 0.359824


def test_writer_reexpresses_positions_about_the_rounded_reference(tmp_path):
    base = MF.make_flight(np.random.default_rng(MF.SEED))
    ref = (math.radians(30.5999294), math.radians(34.867308), 526.594)  # 7 decimals
    g = earth.ned_to_geodetic(base.truth.p_ned, base.ref)
    p_ned = earth.geodetic_to_ned(*g, ref)
    truth = GroundTruth(base.truth.t, p_ned, base.truth.q_nb)
    flight = Flight(base.name, base.imu, base.gnss, ref, base.rtk, truth, meta=base.meta)
    write_insane(flight, tmp_path / "run")
    loaded = load_insane(tmp_path / "run")
    assert loaded.ref[0] == math.radians(30.599929)
    # Same geodetic truth, expressed about the reference the README holds.
    g_back = earth.ned_to_geodetic(loaded.truth.p_ned, loaded.ref)
    np.testing.assert_allclose(earth.geodetic_to_ned(*g_back, ref), p_ned, atol=1e-6)


def test_writer_without_rtk_and_truth(tmp_path, flight):
    bare = Flight(flight.name, flight.imu, flight.gnss, flight.ref)
    sensors = write_insane(bare, tmp_path / "bare")
    assert sorted(p.name for p in sensors.iterdir()) == [
        "README.txt", "px4_gps.csv", "px4_imu.csv", "time_info.yaml"]
    f = load_insane(tmp_path / "bare")
    assert f.rtk is None and f.truth is None and f.meta["t_pximu_imugt"] == 0.0


def test_writer_is_atomic(tmp_path, flight, monkeypatch):
    calls = []
    real_open = open

    def failing_open(path, *args, **kwargs):
        calls.append(path)
        if len(calls) == 3:
            raise OSError("disk full")
        return real_open(path, *args, **kwargs)

    monkeypatch.setattr(insane_writer, "open", failing_open, raising=False)
    with pytest.raises(OSError, match="disk full"):
        write_insane(flight, tmp_path / "new_run")
    assert list(tmp_path.iterdir()) == []  # no run folder, no temporary
    (tmp_path / "existing").mkdir()
    calls.clear()
    with pytest.raises(OSError, match="disk full"):
        write_insane(flight, tmp_path / "existing")
    assert list((tmp_path / "existing").iterdir()) == []
    monkeypatch.undo()

    target = write_insane(flight, tmp_path / "existing")
    with pytest.raises(FileExistsError):
        write_insane(flight, tmp_path / "existing")
    (target / "marker").write_text("old")
    write_insane(flight, tmp_path / "existing", overwrite=True)
    assert not (target / "marker").exists()
    assert [p.name for p in (tmp_path / "existing").iterdir()] == ["mars_fx_sensors"]


def test_failed_overwrite_keeps_the_previous_run(tmp_path, flight, monkeypatch):
    target = write_insane(flight, tmp_path)
    (target / "marker").write_text("old")
    real_rename = insane.os.rename

    def rename(src, dst):
        if str(src).endswith(".tmp"):
            raise OSError("rename refused")
        return real_rename(src, dst)

    monkeypatch.setattr(insane.os, "rename", rename)
    with pytest.raises(OSError, match="rename refused"):
        write_insane(flight, tmp_path, overwrite=True)
    monkeypatch.undo()
    assert (target / "marker").read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["mars_fx_sensors"]


def test_writer_rtk_velocity_from_truth_velocity(tmp_path, flight):
    tr = flight.truth
    v_ned = np.tile([1.0, 2.0, -0.5], (len(tr), 1))
    rtk = flight.rtk.select((flight.rtk.t > tr.t[0]) & (flight.rtk.t < tr.t[-1]))
    moving = Flight(flight.name, flight.imu, flight.gnss, flight.ref, rtk,
                    GroundTruth(tr.t, tr.p_ned, tr.q_nb, v_ned), meta=flight.meta)
    sensors = write_insane(moving, tmp_path / "run")
    names, data = read_csv(sensors / "rtk_gps1.csv")
    v_enu = data[:, [names.index(n) for n in ("v_x", "v_y", "v_z")]]
    np.testing.assert_allclose(v_enu, np.tile([2.0, 1.0, 0.5], (len(rtk), 1)), atol=1e-12)


def test_writer_refuses_bad_names_and_offsets(tmp_path, flight):
    bad = Flight("a/b", flight.imu, flight.gnss, flight.ref)
    with pytest.raises(ValueError, match="flight.name"):
        write_insane(bad, tmp_path / "x")
    with pytest.raises(ValueError, match="t_pximu_imugt"):
        write_insane(flight, tmp_path / "x", t_pximu_imugt=float("nan"))
    assert not (tmp_path / "x").exists()


# ----------------------------------------------------------------------------- speed


def long_flight(seconds: float = 300.0) -> Flight:
    rng = np.random.default_rng(7)
    n = int(seconds * 200)
    t = 1633500000.0 + np.cumsum(np.full(n, 0.005) + rng.normal(0, 1e-4, n))
    imu = ImuData(t, rng.normal(0, 0.01, (n, 3)), rng.normal([0, 0, -9.8], 0.05, (n, 3)))
    ref = (math.radians(30.599929), math.radians(34.867308), 526.594)

    def fixes(rate, status=None):
        tf = t[0] + np.arange(0.0, seconds, 1.0 / rate)
        lat, lon, alt = earth.ned_to_geodetic(rng.normal(0, 500, (tf.size, 3)), ref)
        return PositionFixes(tf, lat, lon, alt, np.full((tf.size, 3), 0.5),
                             None if status is None else np.ones(tf.size, np.int64))

    tt = t[0] + np.arange(0.0, seconds, 1.0 / 80)
    q = rng.normal(size=(tt.size, 4))
    truth = GroundTruth(tt, rng.normal(0, 500, (tt.size, 3)),
                        q / np.linalg.norm(q, axis=1, keepdims=True))
    return Flight("long_run", imu, fixes(5), ref, fixes(8, status=1), truth,
                  meta={"t_pximu_imugt": 7.1e6})


def test_five_minute_run_round_trips(tmp_path):
    f = long_flight()
    write_insane(f, tmp_path / "long_run")
    loaded = load_insane(tmp_path / "long_run")
    assert len(loaded.imu) == 60000 and len(loaded.truth) == 24000
    np.testing.assert_array_equal(loaded.rtk.t, f.rtk.t)  # 82-day clock offset, still exact


def test_the_multiplied_out_frame_change_is_the_quaternion_product_bit_for_bit():
    """ENU/FLU truth quaternions to NED/FRD: the hand-expanded form against
    quat_multiply of the two frame rotations, and against scipy's rotations."""
    from scipy.spatial.transform import Rotation

    from blends.navigation.rotation import quat_multiply

    rng = np.random.default_rng(5)
    q = rng.normal(size=(2000, 4))
    q = np.asfortranarray(q / np.linalg.norm(q, axis=1)[:, None])
    got = insane._enu_flu_to_ned_frd(q)
    want = quat_multiply(quat_multiply(insane._Q_ENU2NED, q), insane._Q_FLU2FRD)
    np.testing.assert_array_equal(got, want)
    # R_ned_frd = R_ned_enu R_enu_flu R_flu_frd (scipy: scalar last)
    ned_enu = Rotation.from_matrix([[0, 1, 0], [1, 0, 0], [0, 0, -1]])
    flu_frd = Rotation.from_matrix(np.diag([1.0, -1.0, -1.0]))
    r = ned_enu * Rotation.from_quat(q[:, [1, 2, 3, 0]]) * flu_frd
    np.testing.assert_allclose(quat_to_dcm(got), r.as_matrix(), atol=1e-12)
