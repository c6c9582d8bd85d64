"""Damaged INSANE runs: the loader returns a valid Flight or raises InsaneFormatError naming
the damaged file, never anything else."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import INSANE_FIXTURE
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from blends.data.flight import Flight
from blends.data.insane import InsaneFormatError, load_insane

CSV_READ = ["px4_imu.csv", "px4_gps.csv", "rtk_gps1.csv", "ground_truth/ground_truth_80hz.csv"]
TEXT_READ = ["time_info.yaml", "README.txt", "campaign.json"]
# Present but not read while px4_imu.csv, rtk_gps1.csv and the 80 Hz truth are there.
UNREAD = ["ground_truth/ground_truth_8hz.csv", "ground_truth/rtk_gps1_data_revised.csv",
          "ground_truth/px4_imu_data.csv"]
GARBAGE = ["abc", "", " ", "nan", "NaN", "-nan", "inf", "-Infinity", "1e999", "1.2.3", "--1",
           "0x10", "1_0", "é", "\x00", "1e", "e5", "+", ".", "1,2", "\n", "9" * 40, "-0",
           "1e-320", "1e300", "95", "-1", "0", "2", "2021-13-45", "!!float abc", "[", "{",
           "1" * 5000]


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    """One scratch copy of the fixture campaign; each example damages a file and restores it."""
    dest = tmp_path_factory.mktemp("damaged") / "campaign"
    shutil.copytree(INSANE_FIXTURE, dest)
    return dest / "mars_fx"


def file_path(run: Path, rel: str) -> Path:
    return run.parent / rel if rel == "campaign.json" else run / "mars_fx_sensors" / rel


# ----------------------------------------------------------------------------- damage kinds


def split_lines(data: bytes) -> list[bytes]:
    return data.splitlines(keepends=True)


def truncate(data: bytes, frac: float) -> bytes:
    return data[: int(frac * len(data))]


def replace_cell(data: bytes, line_frac: float, cell_frac: float, garbage: str) -> bytes:
    lines = split_lines(data)
    i = int(line_frac * len(lines))
    body = lines[i].rstrip(b"\r\n")
    ending = lines[i][len(body):]
    # Cells are what lies between "," or ":" (so yaml values and README numbers count too).
    parts = body.replace(b":", b",").split(b",")
    j = int(cell_frac * len(parts))
    pieces, start = [], 0
    for k, part in enumerate(parts):
        pieces.append(garbage.encode("utf-8", "surrogatepass") if k == j else part)
        if k < len(parts) - 1:
            start += len(part)
            pieces.append(body[start:start + 1])  # the original separator
            start += 1
    lines[i] = b"".join(pieces) + ending
    return b"".join(lines)


def delete_line(data: bytes, frac: float) -> bytes:
    lines = split_lines(data)
    del lines[int(frac * len(lines))]
    return b"".join(lines)


def duplicate_line(data: bytes, frac: float) -> bytes:
    lines = split_lines(data)
    i = int(frac * len(lines))
    lines.insert(i, lines[i])
    return b"".join(lines)


def swap_lines(data: bytes, frac: float) -> bytes:
    lines = split_lines(data)
    i = min(int(frac * len(lines)), len(lines) - 2)
    lines[i], lines[i + 1] = lines[i + 1], lines[i]
    return b"".join(lines)


def drop_header(data: bytes) -> bytes:
    return b"".join(split_lines(data)[1:])


fracs = st.floats(0.0, 0.999)
damages = st.one_of(
    st.tuples(st.just("truncate"), fracs).map(lambda a: lambda d: truncate(d, a[1])),
    st.tuples(st.just("cell"), fracs, fracs, st.sampled_from(GARBAGE) | st.text(max_size=6))
    .map(lambda a: lambda d: replace_cell(d, a[1], a[2], a[3])),
    st.tuples(st.just("delete"), fracs).map(lambda a: lambda d: delete_line(d, a[1])),
    st.tuples(st.just("duplicate"), fracs).map(lambda a: lambda d: duplicate_line(d, a[1])),
    st.tuples(st.just("swap"), fracs).map(lambda a: lambda d: swap_lines(d, a[1])),
    st.just(lambda d: b""),
    st.just(drop_header),
)


def load_damaged(run: Path, rel: str, damage, policy: str):
    """Apply ``damage`` to one file, load, restore; return the Flight or the error."""
    path = file_path(run, rel)
    original = path.read_bytes()
    try:
        path.write_bytes(damage(original))
        try:
            return load_insane(run, timestamp_policy=policy)
        except InsaneFormatError as err:
            return err
    finally:
        path.write_bytes(original)


def check_outcome(outcome, rel: str) -> None:
    if isinstance(outcome, InsaneFormatError):
        assert rel not in UNREAD, f"an unread file broke the load: {outcome}"
        assert outcome.file == rel, str(outcome)
        assert str(outcome).startswith(rel)
        assert outcome.line is None or outcome.line >= 1
    else:
        assert isinstance(outcome, Flight)
        assert len(outcome.imu) >= 2 and len(outcome.gnss) >= 1
        assert np.all(np.diff(outcome.imu.t) > 0)


@settings(max_examples=250, derandomize=True, deadline=None, database=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(rel=st.sampled_from(CSV_READ + TEXT_READ + UNREAD), damage=damages,
       policy=st.sampled_from(["error", "drop"]))
def test_damaged_file_loads_or_raises_naming_it(work, rel, damage, policy):
    check_outcome(load_damaged(work, rel, damage, policy), rel)


# ----------------------------------------------------------------------------- fixed grid
# Each read CSV file with each damage, with the outcome the format dictates.


def nan_cell(data: bytes) -> bytes:
    return replace_cell(data, 0.5, 0.5, "nan")


GRID = {
    # damage: (function, outcome under "error", outcome under "drop")
    "empty": (lambda d: b"", "raise", "raise"),
    # A log cut by power loss: the partial last line is dropped with a warning.
    "truncated mid-line": (lambda d: d[:-5], "load", "load"),
    "nan cell": (nan_cell, "raise", "raise"),
    "garbage cell": (lambda d: replace_cell(d, 0.3, 0.9, "abc"), "raise", "raise"),
    "deleted data line": (lambda d: delete_line(d, 0.5), "load", "load"),
    "duplicated data line": (lambda d: duplicate_line(d, 0.5), "raise", "load"),
    "swapped data lines": (lambda d: swap_lines(d, 0.5), "raise", "load"),
    "no header": (drop_header, "load", "load"),
    "header only": (lambda d: split_lines(d)[0], "depends", "depends"),
}


@pytest.mark.parametrize("rel", CSV_READ)
@pytest.mark.parametrize("kind", sorted(GRID))
@pytest.mark.parametrize("policy", ["error", "drop"])
def test_each_csv_each_damage(work, rel, kind, policy):
    damage, on_error, on_drop = GRID[kind]
    expected = on_error if policy == "error" else on_drop
    outcome = load_damaged(work, rel, damage, policy)
    check_outcome(outcome, rel)
    if kind == "header only":
        # Without rows the IMU and GNSS are unusable; RTK and truth become absent.
        expected = "raise" if rel in ("px4_imu.csv", "px4_gps.csv") else "load"
    if expected == "raise":
        assert isinstance(outcome, InsaneFormatError), f"{kind} in {rel} loaded"
    else:
        assert isinstance(outcome, Flight), str(outcome)
    if kind == "duplicated data line" and policy == "drop":
        assert outcome.meta["load_report"]["timestamps"][rel]["dropped"] == 1


@pytest.mark.parametrize("rel", TEXT_READ)
@pytest.mark.parametrize("kind", ["empty", "garbage cell", "no header"])
def test_each_text_file_damage(work, rel, kind):
    damage = {"empty": lambda d: b"", "garbage cell": lambda d: replace_cell(d, 0.0, 0.0, "{"),
              "no header": drop_header}[kind]
    outcome = load_damaged(work, rel, damage, "error")
    check_outcome(outcome, rel)
    if kind == "empty":
        assert isinstance(outcome, InsaneFormatError)
