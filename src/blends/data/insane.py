"""INSANE run folders: loader, writer, campaign manifest.

The format is that of the INSANE dataset's official export scripts (Brommer et al., IJRR
2024); ``shared/reference/insane-format.md`` is the reference. A run is
``<run>/<run>_sensors/`` holding

    README.txt              ENU reference "[Latitude,Longitude,Altitude] = %f, %f, %f"
    time_info.yaml          t_total, t_begin, t_end, t_mag_gps, t_pximu_imugt
    px4_imu.csv             t, a_x, a_y, a_z, w_x, w_y, w_z        body FLU, IMU clock
    px4_gps.csv             t, lat, long, alt, p_x, p_y, p_z, cov_p_x, cov_p_y, cov_p_z,
                            (trailing comma in the header; p ENU, cov ENU variances)
    rtk_gps1.csv            16 columns, times on the GNSS clock (t_imu = t - t_pximu_imugt)
    ground_truth/ground_truth_80hz.csv, ground_truth_8hz.csv
                            t, p_x, p_y, p_z, q_w, q_x, q_y, q_z   ENU, q body FLU -> ENU
    ground_truth/px4_imu_data.csv            headerless copy of px4_imu.csv
    ground_truth/rtk_gps1_data_revised.csv   headerless t, lat, long, alt, v_x, v_y, v_z
                                             (IMU clock)

What the loader does to reach the package conventions (FRD body, NED, rad, SI):

* IMU (x, y, z)_FLU -> (x, -y, -z)_FRD for both accel and gyro.
* GNSS lat/long deg -> rad; ENU variances (cov_p_x, cov_p_y, cov_p_z) = (E, N, U) ->
  NED variances (N, E, D) = (cov_p_y, cov_p_x, cov_p_z). No-fix placeholder rows
  (any cov > 1e12, or lat == long == 0) are dropped and counted.
* RTK: from ``rtk_gps1.csv`` shifted by ``t_pximu_imugt``, or else from the revised file
  (already on the IMU clock, no variances: a nominal RTK-fixed variance is assumed and the
  report says so).
* Truth: ENU position -> NED about the README reference; q (FLU -> ENU) ->
  ``R_nb = M_enu2ned @ R_enu_flu @ diag(1, -1, -1)``, made sign-continuous. The truth
  attitude is relative to the ENU frame *at the reference point*, as the dataset defines it;
  the local-level frame at the vehicle ~1 km away differs by ~1.6e-4 rad.

Times are never sorted. Duplicate or backward time steps are an error by default
(``timestamp_policy="error"``) or dropped (``"drop"``: a row is kept only if its time is
later than every earlier row; order is kept). Gaps are reported, never an error.

Every problem with the files raises :class:`InsaneFormatError` naming the file, the line
(1-based, as in an editor), the column and what was expected.
"""

from __future__ import annotations

import codecs
import dataclasses
import json
import math
import mmap
import os
import re
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from blends.data.flight import Flight, GroundTruth
from blends.data.validation import (
    TIMESTAMP_POLICIES,
    InputFormatError,
    Table,
    check_policy,
    check_times,
    finite_number,
    flight_part,
    gaps,
    require_lat_lon,
    show,
)
from blends.navigation import earth
from blends.navigation.sensors import ImuData, PositionFixes

__all__ = [
    "InsaneFormatError",
    "CampaignEntry",
    "load_insane",
    "write_insane",  # noqa: F822 (resolved by __getattr__ below)
    "load_campaign",
    "find_runs",
    "TIMESTAMP_POLICIES",
    "NOFIX_COV_LIMIT",
    "RTK_REVISED_VAR_NED",
]

NOFIX_COV_LIMIT = 1e12  # no-fix rows carry cov = (UINT32_MAX / 1000)^2 = 1.84e13
# The revised RTK file has no variances; its rows are fixed or float. RTK-fixed floor
# (sigma 1.4 cm horizontal, 1.0 cm vertical), in NED.
RTK_REVISED_VAR_NED = (1.96e-4, 1.96e-4, 1.0e-4)

# Hamilton quaternions of M_enu2ned (pi about (1, 1, 0)/sqrt 2) and of diag(1, -1, -1)
# (pi about x): q_nb = Q_ENU2NED * q_enu_flu * Q_FLU2FRD.
_S = math.sqrt(0.5)
_Q_ENU2NED = np.array([0.0, _S, _S, 0.0])
_Q_FLU2FRD = np.array([0.0, 1.0, 0.0, 0.0])
_FLU_FRD = np.array([1.0, -1.0, -1.0])


# ----------------------------------------------------------------------------- errors


class InsaneFormatError(InputFormatError):
    """An INSANE file that cannot be read as the format prescribes.

    ``file`` is the path relative to the sensors folder, e.g. ``"px4_imu.csv"`` or
    ``"ground_truth/ground_truth_80hz.csv"``; the other attributes are those of
    :class:`~blends.data.validation.InputFormatError` (``line`` is a line of the file).
    """


# ----------------------------------------------------------------------------- CSV tables


@dataclasses.dataclass(frozen=True)
class _Spec:
    rel: str  # path relative to the sensors folder
    columns: tuple[str, ...]  # official order; also the order of a headerless file
    alt_headers: tuple[tuple[str, ...], ...] = ()
    trailing_comma: bool = False  # the official header ends with ","

    def official_header(self) -> str:
        return ", ".join(self.columns) + ("," if self.trailing_comma else "")


_IMU_COLS = ("t", "a_x", "a_y", "a_z", "w_x", "w_y", "w_z")
_GT_COLS = ("t", "p_x", "p_y", "p_z", "q_w", "q_x", "q_y", "q_z")
_RTK_COLS = ("t", "t_gps", "lat", "long", "alt", "p_x", "p_y", "p_z", "v_x", "v_y", "v_z",
             "cov_p_x", "cov_p_y", "cov_p_z", "gps_fix_type", "rtk_status")
_RTK_REV_COLS = ("t", "lat", "long", "alt", "v_x", "v_y", "v_z")

IMU_SPEC = _Spec("px4_imu.csv", _IMU_COLS)
GPS_SPEC = _Spec("px4_gps.csv", ("t", "lat", "long", "alt", "p_x", "p_y", "p_z", "cov_p_x",
                                 "cov_p_y", "cov_p_z"), trailing_comma=True)
RTK_SPEC = _Spec("rtk_gps1.csv", _RTK_COLS)
# The export script's (never written) header string names ENU columns that were dropped.
RTK_REV_SPEC = _Spec("ground_truth/rtk_gps1_data_revised.csv", _RTK_REV_COLS,
                     alt_headers=(("t", "lat", "long", "alt", "x", "y", "z", "v_x", "v_y",
                                   "v_z"),))
GT80_SPEC = _Spec("ground_truth/ground_truth_80hz.csv", _GT_COLS)
GT8_SPEC = _Spec("ground_truth/ground_truth_8hz.csv", _GT_COLS)
IMU_COPY_SPEC = _Spec("ground_truth/px4_imu_data.csv", _IMU_COLS)
README = "README.txt"
TIME_INFO = "time_info.yaml"
CAMPAIGN = "campaign.json"
ULOG_SUFFIX = ".ulg"  # campaign entries and find_runs also take PX4 logs

_NUM = re.compile(rb"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?")
_NUM_STR = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?")
_NOT_NUMERIC_CHAR = re.compile(rb"[^0-9eE+\-., \t\n]")
_NONFINITE_WORDS = {b"nan", b"inf", b"infinity"}


@dataclasses.dataclass
class _Table(Table):
    """Parsed numeric CSV rows of one INSANE file."""

    spec: _Spec | None = None
    has_header: bool = True
    error_class = InsaneFormatError


def _read_bytes(path: Path, rel: str) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise InsaneFormatError(rel, f"expected this required file in {path.parent}, found "
                                "none", path=path) from None
    except OSError as err:
        raise InsaneFormatError(rel, f"expected a readable file, got {err.strerror or err}",
                                path=path) from None


def _table_bytes(path: Path, rel: str) -> bytes | mmap.mmap:
    """A CSV's bytes: the file mapped, not copied, when it is plain (no BOM, no leading
    whitespace, no carriage return, a newline at the end), as the writer makes them; else
    a copy the reader may edit. The mapping lives as long as the object (and its views)."""
    try:
        with open(path, "rb") as fh:
            mapped = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
    except ValueError:  # an empty file cannot be mapped
        return b""
    except OSError:  # missing (its message comes from there) or not mappable: read it
        return _read_bytes(path, rel)
    if (mapped[:1].isspace() or mapped[:len(codecs.BOM_UTF8)] == codecs.BOM_UTF8
            or mapped[-1:] != b"\n" or mapped.find(b"\r") >= 0):
        return mapped[:]
    return mapped


def _is_number(token: bytes) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def _check_header(spec: _Spec, path: Path, text: str) -> tuple[str, ...]:
    tokens = [tok.strip() for tok in text.split(",")]
    if len(tokens) > 1 and tokens[-1] == "":
        tokens.pop()  # px4_gps.csv's official trailing comma (tolerated on any file)
    candidates = (spec.columns, *spec.alt_headers)
    known = {name for cand in candidates for name in cand}
    official = spec.official_header()
    for i, tok in enumerate(tokens):
        if tok not in known:
            raise InsaneFormatError(spec.rel, f"expected a header like '{official}', got "
                                    f"{show(tok)}", line=1, column=i + 1, path=path)
        if tok in tokens[:i]:
            raise InsaneFormatError(spec.rel, f"expected each column once in the header, got "
                                    f"{show(tok)} twice", line=1, column=i + 1, path=path)
    for cand in candidates:
        if set(tokens) == set(cand):
            return tuple(tokens)  # columns are looked up by name, in the file's order
    missing = [name for name in spec.columns if name not in tokens]
    raise InsaneFormatError(spec.rel, f"expected a header like '{official}', missing "
                            f"{', '.join(missing)}", line=1, path=path)


def _bad_cell(body: bytes, names: tuple[str, ...], first_line: int, rel: str, path: Path,
              stop: int | None = None) -> InsaneFormatError | None:
    """Slow path: the first cell that is not a finite number, scanning in file order."""
    lines = body[:stop].split(b"\n") if stop is not None else body.split(b"\n")
    for li, line in enumerate(lines):
        for ci, cell in enumerate(line.split(b",")):
            c = cell.strip()
            if _NUM.fullmatch(c):
                if math.isfinite(float(c)):
                    continue
                what = "a finite number"
            elif c.lower().lstrip(b"+-") in _NONFINITE_WORDS:
                what = "a finite number"
            else:
                what = "a number"
            got = "an empty cell" if not c else show(c)
            column = names[ci] if ci < len(names) else ci + 1
            return InsaneFormatError(rel, f"expected {what}, got {got}", line=first_line + li,
                                     column=column, path=path)
    return None


def _fill_column(out: np.ndarray, chunks) -> None:
    """Copy a null-free float64 arrow column into ``out``, read from its buffers
    (Array.to_numpy would import pandas, a second's start-up)."""
    start = 0
    for c in chunks:
        out[start:start + len(c)] = np.frombuffer(c.buffers()[1], dtype=np.float64,
                                                  count=len(c), offset=c.offset * 8)
        start += len(c)


def _one_cpu() -> bool:
    """True when this process may run on one CPU only (taskset, a batch worker's
    affinity): then arrow's reader threads only take turns, about 20 % slower."""
    try:
        return len(os.sched_getaffinity(0)) <= 1
    except AttributeError:  # no affinity on this platform
        return (os.cpu_count() or 1) <= 1


def _fast_values(body, ncol: int) -> np.ndarray | None:
    """The normal case at C speed: ``body`` (bytes or a memoryview of them) as an
    (n, ncol) array of finite numbers, or None when anything is off, leaving the strict
    reader to find and name the problem."""
    import pyarrow as pa
    from pyarrow import csv as pacsv

    names = [str(k) for k in range(ncol)]
    try:
        table = pacsv.read_csv(
            pa.py_buffer(body),
            read_options=pacsv.ReadOptions(column_names=names, use_threads=not _one_cpu()),
            # Blank lines kept: one is a row of one column, so a failure, as it must be.
            parse_options=pacsv.ParseOptions(quote_char=False, escape_char=False,
                                             ignore_empty_lines=False),
            convert_options=pacsv.ConvertOptions(
                column_types={k: pa.float64() for k in names}, null_values=[],
                strings_can_be_null=False, quoted_strings_can_be_null=False))
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
        return None
    if any(c.null_count for c in table.columns):
        return None
    # Column-major: each column is filled and later read (Table.col) contiguously.
    values = np.empty((table.num_rows, ncol), order="F")
    for k, col in enumerate(table.columns):
        _fill_column(values[:, k], col.chunks)
    if not np.isfinite(values).all():
        return None
    return values


def _strict_values(body: bytes, names: tuple[str, ...], first_line: int, rel: str,
                   path: Path) -> np.ndarray:
    """The per-value reader: raises at the first problem, naming line and column."""
    ncol = len(names)
    buf = np.frombuffer(body, dtype=np.uint8)
    newlines = np.flatnonzero(buf == 10)
    commas = np.flatnonzero(buf == 44)
    per_line = np.diff(np.searchsorted(commas, newlines), prepend=0)
    wrong = np.flatnonzero(per_line != ncol - 1)
    if wrong.size:
        i = int(wrong[0])
        start = 0 if i == 0 else int(newlines[i - 1]) + 1
        text = body[start:int(newlines[i])]
        got = "an empty line" if not text.strip() else f"{int(per_line[i]) + 1}"
        raise InsaneFormatError(rel, f"expected {ncol} comma-separated values "
                                f"({', '.join(names)}), got {got}", line=first_line + i,
                                path=path)

    bad_char = _NOT_NUMERIC_CHAR.search(body)
    if bad_char is not None:
        stop = body.find(b"\n", bad_char.start())
        err = _bad_cell(body, names, first_line, rel, path, stop)
        if err is not None:
            raise err
    tokens = body.replace(b"\n", b",").split(b",")
    tokens.pop()  # after the final newline
    try:
        values = np.fromiter(map(float, tokens), dtype=np.float64, count=len(tokens))
    except ValueError:
        err = _bad_cell(body, names, first_line, rel, path)
        raise (err or InsaneFormatError(rel, "expected numbers", path=path)) from None
    nonfinite = np.flatnonzero(~np.isfinite(values))
    if nonfinite.size:
        k = int(nonfinite[0])
        got = show(tokens[k].strip())
        raise InsaneFormatError(rel, f"expected a finite number, got {got}",
                                line=first_line + k // ncol, column=names[k % ncol], path=path)
    return values.reshape(-1, ncol)


def _read_table(root: Path, spec: _Spec, warnings: list[str] | None = None) -> _Table:
    """Read a numeric CSV strictly: header or not, column counts, numbers, finiteness.

    A last line without its newline was cut off (a log stopped by power loss): it is
    dropped and a warning naming the file and line is appended to ``warnings``.
    """
    path = root / spec.rel
    raw = _table_bytes(path, spec.rel)  # a mapping is plain: the edits below skip it
    if raw[:len(codecs.BOM_UTF8)] == codecs.BOM_UTF8:
        raw = raw[len(codecs.BOM_UTF8):]
    if not raw or (raw[:1].isspace() and raw.isspace()):
        raise InsaneFormatError(spec.rel, f"expected '{spec.official_header()}' and data rows, "
                                "got an empty file", line=1, path=path)
    if raw[-1:] != b"\n":
        # The writer ends every row with a newline; a missing one means a cut-off file.
        cut_line = raw.count(b"\n") + 1
        if cut_line == 1:
            raise InsaneFormatError(spec.rel, "expected the last line to end with a newline, "
                                    "got a truncated line", line=cut_line, path=path)
        raw = raw[:raw.rindex(b"\n") + 1]
        if warnings is not None:
            warnings.append(f"{spec.rel}, line {cut_line}: the last line was cut off (no "
                            "newline at the end of the file); dropped it")
    if not isinstance(raw, mmap.mmap) and raw.find(b"\r") >= 0:  # a mapping has none
        raw = raw.replace(b"\r\n", b"\n")
    end = raw.find(b"\n")
    first = raw[:end]
    if _is_number(first.split(b",", 1)[0].strip()):
        # Headerless (ground_truth/*_data*.csv): the first line is data and is kept.
        names, start, first_line, has_header = spec.columns, 0, 1, False
    else:
        names = _check_header(spec, path, first.decode("utf-8", "replace"))
        start, first_line, has_header = end + 1, 2, True
    # Blank lines at the very end are an editor artefact, not lost data. The body is
    # viewed, not copied: an hour's IMU file is 150 MB.
    stop = len(raw)
    while stop > start and raw[stop - 1] in b" \t\r\n":
        stop -= 1
    ncol = len(names)
    if stop == start:
        data = np.empty((0, ncol))
    else:
        view = memoryview(raw)[start:stop + 1]  # through the newline after the last row
        data = _fast_values(view, ncol) if raw[stop] == 10 else None
        if data is None:
            data = _strict_values(raw[start:stop] + b"\n", names, first_line, spec.rel, path)
    return _Table(spec.rel, path, names, data, np.arange(data.shape[0]), first_line,
                  spec=spec, has_header=has_header)


def _read_logged(root: Path, spec: _Spec, report: dict) -> _Table:
    table = _read_table(root, spec, report["warnings"])
    report["files_read"].append(spec.rel)
    report["rows"][spec.rel] = len(table)
    if not table.has_header:
        report["headerless"].append(spec.rel)
    return table


# ----------------------------------------------------------------------------- README, yaml


def _read_text(root: Path, rel: str) -> tuple[Path, str]:
    path = root / rel
    text = _read_bytes(path, rel).decode("utf-8", "replace")
    if not text.strip():
        raise InsaneFormatError(rel, "expected text, got an empty file", line=1, path=path)
    return path, text


_REF_LABEL = re.compile(r"\[\s*Latitude\s*,\s*Longitude\s*,\s*Altitude\s*\]\s*=", re.I)


def _read_reference(root: Path) -> tuple[float, float, float]:
    """The ENU reference (lat, lon deg; alt m) from README.txt."""
    path, text = _read_text(root, README)
    for lineno, line in enumerate(text.splitlines(), 1):
        m = _REF_LABEL.search(line)
        if m is None:
            continue
        fields = [f.strip() for f in line[m.end():].split(",")]
        if len(fields) != 3:
            raise InsaneFormatError(README, "expected '[Latitude,Longitude,Altitude] = lat, lon, "
                                    f"alt' (3 numbers), got {show(line.strip(), 80)}",
                                    line=lineno, path=path)
        values = []
        for name, field in zip(("Latitude", "Longitude", "Altitude"), fields, strict=True):
            if not _NUM_STR.fullmatch(field) or not math.isfinite(float(field)):
                raise InsaneFormatError(README, f"expected a finite number, got {show(field)}",
                                        line=lineno, column=name, path=path)
            values.append(float(field))
        lat, lon, alt = values
        if not -90.0 <= lat <= 90.0:
            raise InsaneFormatError(README, f"expected a latitude in [-90, 90] deg, got {lat!r}",
                                    line=lineno, column="Latitude", path=path)
        if not -180.0 <= lon <= 180.0:
            raise InsaneFormatError(README, f"expected a longitude in [-180, 180] deg, got "
                                    f"{lon!r}", line=lineno, column="Longitude", path=path)
        return lat, lon, alt
    raise InsaneFormatError(README, "expected a line '[Latitude,Longitude,Altitude] = lat, lon, "
                            "alt' giving the ENU reference, found none", path=path)


_TIME_KEYS_REQUIRED = ("t_pximu_imugt",)
_TIME_KEYS_OPTIONAL = ("t_mag_gps", "t_total", "t_begin", "t_end")


def _read_time_info(root: Path) -> dict[str, float]:
    path, text = _read_text(root, TIME_INFO)
    try:
        doc = yaml.safe_load(text)
    except Exception as err:  # PyYAML also raises ValueError etc. on bad scalars
        mark = getattr(err, "problem_mark", None)
        problem = getattr(err, "problem", None) or (str(err).splitlines() or [repr(err)])[0]
        raise InsaneFormatError(TIME_INFO, f"expected YAML 'key: value' lines, got a syntax "
                                f"error ({problem})", line=None if mark is None else mark.line + 1,
                                path=path) from None
    if not isinstance(doc, dict):
        raise InsaneFormatError(TIME_INFO, "expected 'key: value' lines such as 't_pximu_imugt: "
                                f"0.120000', got {show(str(doc))}", path=path)

    def line_of(key: str) -> int | None:
        for lineno, line in enumerate(text.splitlines(), 1):
            if re.match(rf"\s*{re.escape(key)}\s*:", line):
                return lineno
        return None

    out: dict[str, float] = {}
    for key in _TIME_KEYS_REQUIRED + _TIME_KEYS_OPTIONAL:
        if key not in doc:
            if key in _TIME_KEYS_REQUIRED:
                raise InsaneFormatError(TIME_INFO, f"expected a key '{key}' (seconds), found none",
                                        column=key, path=path)
            continue
        value = finite_number(doc[key])
        if value is None:
            raise InsaneFormatError(TIME_INFO, f"expected a finite number of seconds, got "
                                    f"{show(str(doc[key]))}", line=line_of(key), column=key,
                                    path=path)
        out[key] = value
    return out


# ----------------------------------------------------------------------------- campaign


@dataclasses.dataclass(frozen=True)
class CampaignEntry:
    """One flight of a campaign manifest (DESIGN.md section 11)."""

    name: str
    zone: int | None
    split: str  # "train" | "val" | "test"
    duration_s: float


SPLITS = ("train", "val", "test")


def load_campaign(directory: str | os.PathLike, *, check_runs: bool = True
                  ) -> list[CampaignEntry]:
    """Read and validate ``<directory>/campaign.json``; return its flights in file order.

    With ``check_runs`` every name must be a run folder beside the manifest.
    """
    root = Path(directory)
    path = root / CAMPAIGN
    text = _read_bytes(path, CAMPAIGN).decode("utf-8", "replace")
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as err:
        raise InsaneFormatError(CAMPAIGN, f"expected JSON, got a syntax error ({err.msg})",
                                line=err.lineno, column=err.colno, path=path) from None
    except (ValueError, RecursionError) as err:  # e.g. an integer of over 4300 digits
        raise InsaneFormatError(CAMPAIGN, f"expected JSON, got {err}", path=path) from None

    def fail(column: str, message: str) -> InsaneFormatError:
        return InsaneFormatError(CAMPAIGN, message, column=column, path=path)

    if not isinstance(doc, dict) or not isinstance(doc.get("flights"), list):
        raise fail("flights", "expected an object with a list 'flights'")
    entries: list[CampaignEntry] = []
    seen: set[str] = set()
    for i, item in enumerate(doc["flights"]):
        where = f"flights[{i}]"
        if not isinstance(item, dict):
            raise fail(where, f"expected an object, got {show(json.dumps(item))}")
        name = item.get("name")
        if (not isinstance(name, str) or not name or name in (".", "..")
                or "/" in name or "\\" in name):
            raise fail(f"{where}.name", f"expected a run folder name, got {show(str(name))}")
        if name in seen:
            raise fail(f"{where}.name", f"expected each name once, got {name!r} twice")
        seen.add(name)
        zone = item.get("zone")
        if zone is not None and (isinstance(zone, bool) or not isinstance(zone, int)
                                 or zone < 0):
            raise fail(f"{where}.zone", f"expected a zone number (integer >= 0) or null, got "
                       f"{show(json.dumps(zone))}")
        split = item.get("split")
        if split not in SPLITS:
            raise fail(f"{where}.split", f"expected one of {', '.join(map(repr, SPLITS))}, "
                       f"got {show(json.dumps(split))}")
        dur = finite_number(item.get("duration_s"))
        if dur is None or dur < 0:
            raise fail(f"{where}.duration_s", f"expected a duration >= 0 in seconds, got "
                       f"{show(json.dumps(item.get('duration_s')))}")
        if check_runs and _sensors_dir_of(root / name) is None and not (
                name.lower().endswith(ULOG_SUFFIX) and (root / name).is_file()):
            raise fail(f"{where}.name", f"expected a run folder '{name}' beside {CAMPAIGN} "
                       f"(or a {ULOG_SUFFIX} log of that name)")
        entries.append(CampaignEntry(name, zone, split, dur))
    return entries


def _natural_key(name: str) -> list:
    return [int(p) if p.isdigit() else p for p in re.split(r"(\d+)", name)]


def _sensors_dir_of(path: Path) -> Path | None:
    """The sensors folder of a run folder or of a sensors folder; None if neither."""
    if not path.is_dir():
        return None
    if (path / IMU_SPEC.rel).exists() or path.name.endswith("_sensors"):
        return path
    own = path / f"{path.name}_sensors"
    if own.is_dir():
        return own
    found = [p for p in path.glob("*_sensors") if p.is_dir()]
    return found[0] if len(found) == 1 else None


def find_runs(directory: str | os.PathLike) -> list[Path]:
    """Runs in ``directory``: folders (``X/`` holding ``X_sensors/``, or a bare
    ``X_sensors/``) and PX4 logs (``X.ulg``), naturally sorted (mars_2 before mars_10).
    Hidden entries (writer temporaries) are skipped.
    """
    root = Path(directory)
    runs = []
    for child in root.iterdir():
        if child.name.startswith("."):
            continue
        if child.suffix.lower() == ULOG_SUFFIX and child.is_file():
            runs.append(child)
            continue
        if not child.is_dir():
            continue
        if (child / f"{child.name}_sensors").is_dir() or (
                child.name.endswith("_sensors") and (child / IMU_SPEC.rel).is_file()):
            runs.append(child)
    return sorted(runs, key=lambda p: _natural_key(p.name))


# ----------------------------------------------------------------------------- loader


def _nofix(table: _Table) -> np.ndarray:
    cov = np.column_stack([table.col(f"cov_p_{a}") for a in "xyz"])
    return np.any(cov > NOFIX_COV_LIMIT, axis=1) | ((table.col("lat") == 0.0)
                                                    & (table.col("long") == 0.0))


def _fixes(table: _Table, t: np.ndarray, var_ned: np.ndarray,
           status: np.ndarray | None) -> PositionFixes:
    return flight_part(table, lambda: PositionFixes(
        t, np.radians(table.col("lat")), np.radians(table.col("long")), table.col("alt").copy(),
        var_ned, status))


def _enu_var_to_ned(table: _Table) -> np.ndarray:
    # ENU variances (E, N, U) -> NED (N, E, D): swap the horizontal pair.
    return np.column_stack([table.col("cov_p_y"), table.col("cov_p_x"), table.col("cov_p_z")])


def _load_gnss(root: Path, policy: str, max_fix_gap_s: float, ref: tuple, report: dict):
    table = _read_logged(root, GPS_SPEC, report)
    if len(table) == 0:
        raise table.error("expected at least one data row, got none")
    require_lat_lon(table, "lat", "long")
    for axis in "xyz":
        table.require(f"cov_p_{axis}", table.col(f"cov_p_{axis}") > 0.0,
                      "a positive variance [m^2]")
    table, t = check_times(table, table.col("t"), policy, report)
    nofix = _nofix(table)
    report["gnss_nofix_dropped"] = int(np.count_nonzero(nofix))
    table, t = table.take(~nofix), t[~nofix]
    if len(table) == 0:
        raise InsaneFormatError(GPS_SPEC.rel, "expected at least one usable fix, got only no-fix "
                                "placeholder rows (cov > 1e12 or lat == long == 0)",
                                path=table.path)
    report["gaps"][GPS_SPEC.rel] = gaps(table, t, max_fix_gap_s)
    # Diagnostic: the file's own ENU against a conversion about the README reference.
    enu = earth.geodetic_to_enu(np.radians(table.col("lat")), np.radians(table.col("long")),
                                table.col("alt"), ref)
    p_file = np.column_stack([table.col("p_x"), table.col("p_y"), table.col("p_z")])
    report["gnss_enu_mismatch_max_m"] = float(np.max(np.linalg.norm(enu - p_file, axis=1)))
    return _fixes(table, t.copy(), _enu_var_to_ned(table), None)


def _load_rtk(root: Path, policy: str, max_fix_gap_s: float, t_shift: float, report: dict):
    if (root / RTK_SPEC.rel).exists():
        table = _read_logged(root, RTK_SPEC, report)
        raw = True
    elif (root / RTK_REV_SPEC.rel).exists():
        report["absent_files"].append(RTK_SPEC.rel)
        table = _read_logged(root, RTK_REV_SPEC, report)
        raw = False
    else:
        report["absent_files"] += [RTK_SPEC.rel, RTK_REV_SPEC.rel]
        return None
    rel = table.file
    require_lat_lon(table, "lat", "long")
    if raw:
        for axis in "xyz":
            table.require(f"cov_p_{axis}", table.col(f"cov_p_{axis}") > 0.0,
                          "a positive variance [m^2]")
        table.require("rtk_status", np.isin(table.col("rtk_status"), (-1.0, 0.0, 1.0)),
                      "an RTK status -1 (none), 0 (float) or 1 (fixed)")
        fix = table.col("gps_fix_type")
        table.require("gps_fix_type", (fix == np.round(fix)) & (fix >= 0) & (fix <= 5),
                      "a fix type 0..5")
        # The raw file is stamped on the GNSS clock; the revised one is on the IMU clock.
        table, t = check_times(table, table.col("t") - t_shift, policy, report)
        nofix = _nofix(table)
        report["rtk_nofix_dropped"] = int(np.count_nonzero(nofix))
        table, t = table.take(~nofix), t[~nofix]
        var = _enu_var_to_ned(table)
        status = table.col("rtk_status").astype(np.int64)
    else:
        table, t = check_times(table, table.col("t").copy(), policy, report)
        var = np.tile(RTK_REVISED_VAR_NED, (len(table), 1))
        status = None
    if len(table) == 0:
        return None
    report["rtk_source"] = rel
    report["rtk_var_assumed"] = not raw
    report["gaps"][rel] = gaps(table, t, max_fix_gap_s)
    return _fixes(table, t, var, status)


def _quat_norm(table: _Table) -> np.ndarray:
    """The norm of each row's (q_w, q_x, q_y, q_z), summed in the order of
    np.linalg.norm(q, axis=1) (the same bits), from the columns without stacking them."""
    w, x, y, z = (table.col(f"q_{a}") for a in "wxyz")
    return np.sqrt(((w * w + x * x) + y * y) + z * z)


def _enu_flu_to_ned_frd(q: np.ndarray) -> np.ndarray:
    """_Q_ENU2NED * q * _Q_FLU2FRD for (N, 4) column-major q, multiplied out: the two
    frame rotations have two non-zero components between them, so each output component
    is two products of s = sqrt(1/2), the same as quat_multiply's (its other terms are
    exact zeros), at a fraction of the memory traffic."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    out = np.empty_like(q)
    out[:, 0] = -(_S * w + _S * z)
    out[:, 1] = -(_S * x + _S * y)
    out[:, 2] = -(_S * x) + _S * y
    out[:, 3] = -(_S * w) + _S * z
    return out


def _load_truth(root: Path, policy: str, max_fix_gap_s: float, report: dict):
    for spec in (GT80_SPEC, GT8_SPEC):
        if (root / spec.rel).exists():
            break
        report["absent_files"].append(spec.rel)
    else:
        return None
    table = _read_logged(root, spec, report)
    if len(table) == 0:
        return None  # header only: the run has no truth
    norm = _quat_norm(table)
    bad = np.flatnonzero(np.abs(norm - 1.0) > 1e-3)
    if bad.size:
        i = int(bad[0])
        raise table.error(f"expected a unit quaternion (q_w, q_x, q_y, q_z), got norm "
                          f"{float(norm[i]):.6g}", row=i, column="q_w")
    table, t = check_times(table, table.col("t").copy(), policy, report)
    report["truth_source"] = spec.rel
    report["gaps"][spec.rel] = gaps(table, t, max_fix_gap_s)
    # Column-major: the frame change reads the components as columns.
    q = np.empty((len(table), 4), order="F")
    for k, a in enumerate("wxyz"):
        q[:, k] = table.col(f"q_{a}")
    q /= _quat_norm(table)[:, None]
    q_nb = _enu_flu_to_ned_frd(q)
    # rotm2quat may flip the sign between rows; keep q continuous (same rotation),
    # starting in the q_w >= 0 hemisphere.
    if q_nb[0, 0] < 0.0:
        q_nb *= -1.0
    if len(q_nb) > 1:
        neg = np.einsum("ij,ij->i", q_nb[1:], q_nb[:-1]) < 0.0
        flip = np.concatenate([[False], np.cumsum(neg) % 2 == 1])
        q_nb[flip] *= -1.0
        report["truth_quat_sign_flips"] = int(np.count_nonzero(neg))
    p_ned = np.column_stack([table.col("p_y"), table.col("p_x"), -table.col("p_z")])
    return flight_part(table, lambda: GroundTruth(t, p_ned, q_nb))


def _campaign_entry(sensors: Path, name: str, report: dict) -> CampaignEntry | None:
    run_dir = sensors.parent if sensors.parent.name == name else None
    manifest_dir = run_dir.parent if run_dir is not None else sensors.parent
    if not (manifest_dir / CAMPAIGN).is_file():
        return None
    report["campaign"] = str((manifest_dir / CAMPAIGN).resolve())
    for entry in load_campaign(manifest_dir, check_runs=False):
        if entry.name == name:
            return entry
    return None


def _new_report(sensors: Path, policy: str, max_gap_s: float) -> dict[str, Any]:
    return {
        "sensors_dir": str(sensors),
        "timestamp_policy": policy,
        "files_read": [],
        "absent_files": [],
        "rows": {},
        "timestamps": {},
        "timestamp_problems": 0,
        "timestamp_rows_dropped": 0,
        "gaps": {},
        "imu_gaps": {"limit_s": float(max_gap_s), "count": 0, "max_dt_s": 0.0, "gaps": []},
        "gnss_nofix_dropped": 0,
        "rtk_nofix_dropped": 0,
        "gnss_enu_mismatch_max_m": None,
        "rtk_source": None,
        "rtk_var_assumed": False,
        "truth_source": None,
        "truth_quat_sign_flips": 0,
        "headerless": [],
        "campaign": None,
        "warnings": [],
    }


def load_insane(path: str | os.PathLike, timestamp_policy: str = "error", *,
                max_gap_s: float = 0.05, max_fix_gap_s: float = 1.0,
                report: dict | None = None) -> Flight:
    """Load an INSANE run as a :class:`Flight`.

    ``path`` is a run folder ``<run>/`` holding ``<run>_sensors/``, or the sensors folder.
    ``timestamp_policy``: "error" raises at the first duplicate or backward time step;
    "drop" drops those rows (kept rows keep their order) and reports them. A row is kept
    only if it is later than every earlier row, so one spurious far-future stamp drops all
    rows up to that time; the report's ``dropped`` count shows it.
    IMU gaps above ``max_gap_s`` and GNSS/RTK/truth gaps above ``max_fix_gap_s`` are
    reported. The load report (a plain, JSON-able dict) is ``flight.meta["load_report"]``;
    pass a dict as ``report`` to have it filled in place, which also works when the load
    raises. Keys: sensors_dir, timestamp_policy, files_read, absent_files (optional files
    not found), rows (data rows per file), timestamps (per file: duplicates,
    backward_steps, out_of_order_rows, dropped, problems), timestamp_problems and
    timestamp_rows_dropped (totals), imu_gaps, gaps (other files), gnss_nofix_dropped,
    rtk_nofix_dropped, gnss_enu_mismatch_max_m, rtk_source, rtk_var_assumed,
    truth_source, truth_quat_sign_flips, headerless (files read without a header),
    campaign (manifest path or None).

    Raises :class:`InsaneFormatError` for any problem with the files, FileNotFoundError if
    ``path`` does not exist, ValueError for a bad argument.
    """
    check_policy(timestamp_policy)
    for arg, value in (("max_gap_s", max_gap_s), ("max_fix_gap_s", max_fix_gap_s)):
        if not (isinstance(value, int | float) and value > 0 and math.isfinite(value)):
            raise ValueError(f"{arg}: expected a positive number of seconds, got {value!r}")
    given = Path(path)
    if not given.exists():
        raise FileNotFoundError(f"{given}: no such run folder")
    sensors = _sensors_dir_of(given)
    if sensors is None:
        raise InsaneFormatError(str(given), f"expected a run folder holding '{given.name}_sensors/'"
                                " or a sensors folder holding px4_imu.csv", path=given)
    name = sensors.name[: -len("_sensors")] if sensors.name.endswith("_sensors") else sensors.name
    rep = _new_report(sensors.resolve(), timestamp_policy, max_gap_s)
    if report is not None:
        report.clear()
        report.update(rep)
        rep = report

    lat0, lon0, h0 = _read_reference(sensors)
    ref = (math.radians(lat0), math.radians(lon0), float(h0))
    time_info = _read_time_info(sensors)
    t_shift = time_info["t_pximu_imugt"]

    imu_t = _read_logged(sensors, IMU_SPEC, rep)
    imu_t, t_imu = check_times(imu_t, imu_t.col("t").copy(), timestamp_policy, rep)
    if len(imu_t) < 2:
        raise imu_t.error(f"expected at least 2 IMU samples, got {len(imu_t)}")
    rep["imu_gaps"] = gaps(imu_t, t_imu, max_gap_s)
    accel = np.column_stack([imu_t.col(f"a_{a}") for a in "xyz"]) * _FLU_FRD
    gyro = np.column_stack([imu_t.col(f"w_{a}") for a in "xyz"]) * _FLU_FRD
    imu = flight_part(imu_t, lambda: ImuData(t_imu, gyro, accel))

    gnss = _load_gnss(sensors, timestamp_policy, max_fix_gap_s, ref, rep)
    rtk = _load_rtk(sensors, timestamp_policy, max_fix_gap_s, t_shift, rep)
    truth = _load_truth(sensors, timestamp_policy, max_fix_gap_s, rep)
    entry = _campaign_entry(sensors, name, rep)

    meta = {
        "load_report": rep,
        "time_info": time_info,
        "t_pximu_imugt": t_shift,
        "t_mag_gps": time_info.get("t_mag_gps"),
        "reference_deg": (lat0, lon0, h0),
        "split": None if entry is None else entry.split,
    }
    return Flight(name=name, imu=imu, gnss=gnss, ref=ref, rtk=rtk, truth=truth,
                  zone=None if entry is None else entry.zone,
                  source=f"insane:{given.resolve()}", meta=meta,
                  files={"imu": str(sensors / IMU_SPEC.rel), "gnss": str(sensors / GPS_SPEC.rel)})


def __getattr__(name: str):
    # write_insane lives in insane_writer (which imports this module's format tables);
    # resolved on first use so that both import orders work.
    if name == "write_insane":
        from blends.data.insane_writer import write_insane

        return write_insane
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
