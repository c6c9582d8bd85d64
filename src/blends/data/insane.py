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
import os
import re
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from blends.data.flight import Flight, FlightDataError, GroundTruth, ImuData, PositionFixes
from blends.navigation import earth
from blends.navigation.rotation import quat_multiply

__all__ = [
    "InsaneFormatError",
    "CampaignEntry",
    "load_insane",
    "write_insane",
    "load_campaign",
    "find_runs",
    "TIMESTAMP_POLICIES",
    "NOFIX_COV_LIMIT",
    "RTK_REVISED_VAR_NED",
]

TIMESTAMP_POLICIES = ("error", "drop")
NOFIX_COV_LIMIT = 1e12  # no-fix rows carry cov = (UINT32_MAX / 1000)^2 = 1.84e13
# The revised RTK file has no variances; its rows are fixed or float. RTK-fixed floor
# (sigma 1.4 cm horizontal, 1.0 cm vertical), in NED.
RTK_REVISED_VAR_NED = (1.96e-4, 1.96e-4, 1.0e-4)
_MAX_LISTED = 20  # problems listed one by one in the report, per file

# Hamilton quaternions of M_enu2ned (pi about (1, 1, 0)/sqrt 2) and of diag(1, -1, -1)
# (pi about x): q_nb = Q_ENU2NED * q_enu_flu * Q_FLU2FRD.
_S = math.sqrt(0.5)
_Q_ENU2NED = np.array([0.0, _S, _S, 0.0])
_Q_FLU2FRD = np.array([0.0, 1.0, 0.0, 0.0])
_FLU_FRD = np.array([1.0, -1.0, -1.0])


# ----------------------------------------------------------------------------- errors


class InsaneFormatError(ValueError):
    """An INSANE file that cannot be read as the format prescribes.

    Attributes: ``file`` (path relative to the sensors folder, e.g. ``"px4_imu.csv"`` or
    ``"ground_truth/ground_truth_80hz.csv"``), ``line`` (1-based, or None), ``column``
    (name, or 1-based index where there is no name; or None), ``message`` (what was
    expected and what was found) and ``path`` (absolute path, or None).
    """

    def __init__(self, file: str, message: str, *, line: int | None = None,
                 column: str | int | None = None, path: str | os.PathLike | None = None):
        self.file = str(file)
        self.message = message
        self.line = None if line is None else int(line)
        self.column = column
        self.path = None if path is None else str(path)
        super().__init__(self._text())

    def _text(self) -> str:
        where = [self.file]
        if self.line is not None:
            where.append(f"line {self.line}")
        if self.column is not None:
            where.append(f"column {self.column}")
        return ", ".join(where) + ": " + self.message

    def __str__(self) -> str:
        return self._text()

    def __reduce__(self):
        # Picklable across processes (pytest-xdist, multiprocessing) despite keyword args.
        return (_rebuild_error, (self.file, self.message, self.line, self.column, self.path))


def _rebuild_error(file, message, line, column, path):
    return InsaneFormatError(file, message, line=line, column=column, path=path)


def _show(cell: bytes | str, limit: int = 40) -> str:
    """A cell as quoted in messages: 'abc'."""
    text = cell.decode("utf-8", "replace") if isinstance(cell, bytes) else cell
    if len(text) > limit:
        text = text[:limit] + "..."
    return repr(text)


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

_NUM = re.compile(rb"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?")
_NUM_STR = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?")
_NOT_NUMERIC_CHAR = re.compile(rb"[^0-9eE+\-., \t\n]")
_NONFINITE_WORDS = {b"nan", b"inf", b"infinity"}


@dataclasses.dataclass
class _Table:
    """Parsed numeric CSV rows, remembering each row's line in the file."""

    spec: _Spec
    path: Path
    names: tuple[str, ...]  # column names in file order
    data: np.ndarray  # (n, ncol) float64
    rows: np.ndarray  # (n,) original 0-based data-row index
    first_line: int  # file line of data row 0
    has_header: bool

    def __len__(self) -> int:
        return self.data.shape[0]

    def col(self, name: str) -> np.ndarray:
        return self.data[:, self.names.index(name)]

    def line(self, i: int) -> int:
        return self.first_line + int(self.rows[i])

    def take(self, mask: np.ndarray) -> _Table:
        return dataclasses.replace(self, data=self.data[mask], rows=self.rows[mask])

    def error(self, message: str, *, row: int | None = None,
              column: str | int | None = None) -> InsaneFormatError:
        return InsaneFormatError(self.spec.rel, message,
                                 line=None if row is None else self.line(row),
                                 column=column, path=self.path)

    def require(self, name: str, ok: np.ndarray, expected: str) -> None:
        """Raise at the first row where ``ok`` is false."""
        bad = np.flatnonzero(~ok)
        if bad.size:
            i = int(bad[0])
            raise self.error(f"expected {expected}, got {float(self.col(name)[i])!r}", row=i,
                             column=name)


def _read_bytes(path: Path, rel: str) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise InsaneFormatError(rel, f"expected this required file in {path.parent}, found "
                                "none", path=path) from None
    except OSError as err:
        raise InsaneFormatError(rel, f"expected a readable file, got {err.strerror or err}",
                                path=path) from None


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
                                    f"{_show(tok)}", line=1, column=i + 1, path=path)
        if tok in tokens[:i]:
            raise InsaneFormatError(spec.rel, f"expected each column once in the header, got "
                                    f"{_show(tok)} twice", line=1, column=i + 1, path=path)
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
            got = "an empty cell" if not c else _show(c)
            column = names[ci] if ci < len(names) else ci + 1
            return InsaneFormatError(rel, f"expected {what}, got {got}", line=first_line + li,
                                     column=column, path=path)
    return None


def _read_table(root: Path, spec: _Spec) -> _Table:
    """Read a numeric CSV strictly: header or not, column counts, numbers, finiteness."""
    path = root / spec.rel
    raw = _read_bytes(path, spec.rel)
    if raw.startswith(codecs.BOM_UTF8):
        raw = raw[len(codecs.BOM_UTF8):]
    if not raw.strip():
        raise InsaneFormatError(spec.rel, f"expected '{spec.official_header()}' and data rows, "
                                "got an empty file", line=1, path=path)
    if not raw.endswith(b"\n"):
        # The writer ends every row with a newline; a missing one means a cut-off file.
        raise InsaneFormatError(spec.rel, "expected the last line to end with a newline, got "
                                "a truncated line", line=raw.count(b"\n") + 1, path=path)
    raw = raw.replace(b"\r\n", b"\n")
    end = raw.index(b"\n")
    first = raw[:end]
    if _is_number(first.split(b",", 1)[0].strip()):
        # Headerless (ground_truth/*_data*.csv): the first line is data and is kept.
        names, body, first_line, has_header = spec.columns, raw, 1, False
    else:
        names = _check_header(spec, path, first.decode("utf-8", "replace"))
        body, first_line, has_header = raw[end + 1:], 2, True
    # Blank lines at the very end are an editor artefact, not lost data.
    body = body.rstrip(b" \t\r\n")
    ncol = len(names)
    if not body:
        return _Table(spec, path, names, np.empty((0, ncol)), np.empty(0, np.int64),
                      first_line, has_header)
    body += b"\n"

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
        raise InsaneFormatError(spec.rel, f"expected {ncol} comma-separated values "
                                f"({', '.join(names)}), got {got}", line=first_line + i,
                                path=path)

    bad_char = _NOT_NUMERIC_CHAR.search(body)
    if bad_char is not None:
        stop = body.find(b"\n", bad_char.start())
        err = _bad_cell(body, names, first_line, spec.rel, path, stop)
        if err is not None:
            raise err
    tokens = body.replace(b"\n", b",").split(b",")
    tokens.pop()  # after the final newline
    try:
        values = np.fromiter(map(float, tokens), dtype=np.float64, count=len(tokens))
    except ValueError:
        err = _bad_cell(body, names, first_line, spec.rel, path)
        raise (err or InsaneFormatError(spec.rel, "expected numbers", path=path)) from None
    nonfinite = np.flatnonzero(~np.isfinite(values))
    if nonfinite.size:
        k = int(nonfinite[0])
        got = _show(tokens[k].strip())
        raise InsaneFormatError(spec.rel, f"expected a finite number, got {got}",
                                line=first_line + k // ncol, column=names[k % ncol], path=path)
    data = values.reshape(-1, ncol)
    return _Table(spec, path, names, data, np.arange(data.shape[0]), first_line, has_header)


def _read_logged(root: Path, spec: _Spec, report: dict) -> _Table:
    table = _read_table(root, spec)
    report["files_read"].append(spec.rel)
    report["rows"][spec.rel] = len(table)
    if not table.has_header:
        report["headerless"].append(spec.rel)
    return table


# ----------------------------------------------------------------------------- time checks


def _check_times(table: _Table, t: np.ndarray, policy: str, report: dict
                 ) -> tuple[_Table, np.ndarray]:
    """Find duplicate and backward time steps; raise or drop them (never reorder).

    ``t`` is the row times on the IMU clock; returns the kept table and its times.
    """
    n = t.size
    bad = np.zeros(n, dtype=bool)
    latest = np.maximum.accumulate(t) if n else t
    if n > 1:
        # A row is out of order if it is not later than every row before it.
        bad[1:] = t[1:] <= latest[:-1]
    idx = np.flatnonzero(bad)
    dt = np.diff(t)
    entry = {
        "rows": int(n),
        "duplicates": int(np.count_nonzero(dt == 0.0)),
        "backward_steps": int(np.count_nonzero(dt < 0.0)),
        "out_of_order_rows": int(idx.size),
        "dropped": 0,
        "problems": [
            {"line": table.line(int(i)),
             "kind": "duplicate" if t[i] == latest[i - 1] else "backward",
             "t": float(t[i]), "t_latest_before": float(latest[i - 1])}
            for i in idx[:_MAX_LISTED]
        ],
    }
    report["timestamps"][table.spec.rel] = entry
    report["timestamp_problems"] += int(idx.size)
    if idx.size == 0:
        return table, t
    if policy == "error":
        i = int(idx[0])  # rows before i increase strictly, so row i-1 is the one it fails
        kind = "a duplicate time" if t[i] == t[i - 1] else "a backward step"
        raise table.error(
            f"expected times to increase, got t={float(t[i])!r} after t={float(t[i - 1])!r} on "
            f"line {table.line(i - 1)} ({kind}; {idx.size} row(s) of this file are out of order"
            f" or duplicated; timestamp_policy='drop' drops them)", row=i, column="t")
    entry["dropped"] = int(idx.size)
    report["timestamp_rows_dropped"] += int(idx.size)
    return table.take(~bad), t[~bad]


def _gaps(table: _Table, t: np.ndarray, limit: float) -> dict:
    dt = np.diff(t)
    big = np.flatnonzero(dt > limit)
    return {
        "limit_s": float(limit),
        "count": int(big.size),
        "max_dt_s": float(dt.max()) if dt.size else 0.0,
        "gaps": [{"line": table.line(int(i) + 1), "t_before": float(t[i]),
                  "t_after": float(t[i + 1]), "dt_s": float(dt[i])} for i in big[:_MAX_LISTED]],
    }


def _flight_part(table: _Table, build):
    """Build a Flight container, reporting any residual model violation against the file."""
    try:
        return build()
    except FlightDataError as err:
        raise table.error(f"expected data the Flight model accepts: {err}") from None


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
                                    f"alt' (3 numbers), got {_show(line.strip(), 80)}",
                                    line=lineno, path=path)
        values = []
        for name, field in zip(("Latitude", "Longitude", "Altitude"), fields, strict=True):
            if not _NUM_STR.fullmatch(field) or not math.isfinite(float(field)):
                raise InsaneFormatError(README, f"expected a finite number, got {_show(field)}",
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


def _finite(value) -> float | None:
    """``value`` as a finite float if it is a JSON/YAML number (not a bool), else None."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    try:
        out = float(value)
    except OverflowError:
        return None
    return out if math.isfinite(out) else None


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
                                f"0.120000', got {_show(str(doc))}", path=path)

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
        value = _finite(doc[key])
        if value is None:
            raise InsaneFormatError(TIME_INFO, f"expected a finite number of seconds, got "
                                    f"{_show(str(doc[key]))}", line=line_of(key), column=key,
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
            raise fail(where, f"expected an object, got {_show(json.dumps(item))}")
        name = item.get("name")
        if (not isinstance(name, str) or not name or name in (".", "..")
                or "/" in name or "\\" in name):
            raise fail(f"{where}.name", f"expected a run folder name, got {_show(str(name))}")
        if name in seen:
            raise fail(f"{where}.name", f"expected each name once, got {name!r} twice")
        seen.add(name)
        zone = item.get("zone")
        if zone is not None and (isinstance(zone, bool) or not isinstance(zone, int)
                                 or zone < 0):
            raise fail(f"{where}.zone", f"expected a zone number (integer >= 0) or null, got "
                       f"{_show(json.dumps(zone))}")
        split = item.get("split")
        if split not in SPLITS:
            raise fail(f"{where}.split", f"expected one of {', '.join(map(repr, SPLITS))}, "
                       f"got {_show(json.dumps(split))}")
        dur = _finite(item.get("duration_s"))
        if dur is None or dur < 0:
            raise fail(f"{where}.duration_s", f"expected a duration >= 0 in seconds, got "
                       f"{_show(json.dumps(item.get('duration_s')))}")
        if check_runs and _sensors_dir_of(root / name) is None:
            raise fail(f"{where}.name", f"expected a run folder '{name}' beside {CAMPAIGN}")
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
    """Run folders in ``directory`` (``X/`` holding ``X_sensors/``, or a bare ``X_sensors/``),
    naturally sorted (mars_2 before mars_10). Hidden folders (writer temporaries) are skipped.
    """
    root = Path(directory)
    runs = []
    for child in root.iterdir():
        if not child.is_dir() or child.name.startswith("."):
            continue
        if (child / f"{child.name}_sensors").is_dir() or (
                child.name.endswith("_sensors") and (child / IMU_SPEC.rel).is_file()):
            runs.append(child)
    return sorted(runs, key=lambda p: _natural_key(p.name))


# ----------------------------------------------------------------------------- loader


def _valid_lat_lon(table: _Table) -> None:
    table.require("lat", np.abs(table.col("lat")) <= 90.0, "a latitude in [-90, 90] deg")
    table.require("long", np.abs(table.col("long")) <= 180.0, "a longitude in [-180, 180] deg")


def _nofix(table: _Table) -> np.ndarray:
    cov = np.column_stack([table.col(f"cov_p_{a}") for a in "xyz"])
    return np.any(cov > NOFIX_COV_LIMIT, axis=1) | ((table.col("lat") == 0.0)
                                                    & (table.col("long") == 0.0))


def _fixes(table: _Table, t: np.ndarray, var_ned: np.ndarray,
           status: np.ndarray | None) -> PositionFixes:
    return _flight_part(table, lambda: PositionFixes(
        t, np.radians(table.col("lat")), np.radians(table.col("long")), table.col("alt").copy(),
        var_ned, status))


def _enu_var_to_ned(table: _Table) -> np.ndarray:
    # ENU variances (E, N, U) -> NED (N, E, D): swap the horizontal pair.
    return np.column_stack([table.col("cov_p_y"), table.col("cov_p_x"), table.col("cov_p_z")])


def _load_gnss(root: Path, policy: str, max_fix_gap_s: float, ref: tuple, report: dict):
    table = _read_logged(root, GPS_SPEC, report)
    if len(table) == 0:
        raise table.error("expected at least one data row, got none")
    _valid_lat_lon(table)
    for axis in "xyz":
        table.require(f"cov_p_{axis}", table.col(f"cov_p_{axis}") > 0.0,
                      "a positive variance [m^2]")
    table, t = _check_times(table, table.col("t"), policy, report)
    nofix = _nofix(table)
    report["gnss_nofix_dropped"] = int(np.count_nonzero(nofix))
    table, t = table.take(~nofix), t[~nofix]
    if len(table) == 0:
        raise InsaneFormatError(GPS_SPEC.rel, "expected at least one usable fix, got only no-fix "
                                "placeholder rows (cov > 1e12 or lat == long == 0)",
                                path=table.path)
    report["gaps"][GPS_SPEC.rel] = _gaps(table, t, max_fix_gap_s)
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
    rel = table.spec.rel
    _valid_lat_lon(table)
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
        table, t = _check_times(table, table.col("t") - t_shift, policy, report)
        nofix = _nofix(table)
        report["rtk_nofix_dropped"] = int(np.count_nonzero(nofix))
        table, t = table.take(~nofix), t[~nofix]
        var = _enu_var_to_ned(table)
        status = table.col("rtk_status").astype(np.int64)
    else:
        table, t = _check_times(table, table.col("t").copy(), policy, report)
        var = np.tile(RTK_REVISED_VAR_NED, (len(table), 1))
        status = None
    if len(table) == 0:
        return None
    report["rtk_source"] = rel
    report["rtk_var_assumed"] = not raw
    report["gaps"][rel] = _gaps(table, t, max_fix_gap_s)
    return _fixes(table, t, var, status)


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
    q = np.column_stack([table.col(f"q_{a}") for a in "wxyz"])
    norm = np.linalg.norm(q, axis=1)
    bad = np.flatnonzero(np.abs(norm - 1.0) > 1e-3)
    if bad.size:
        i = int(bad[0])
        raise table.error(f"expected a unit quaternion (q_w, q_x, q_y, q_z), got norm "
                          f"{float(norm[i]):.6g}", row=i, column="q_w")
    table, t = _check_times(table, table.col("t").copy(), policy, report)
    report["truth_source"] = spec.rel
    report["gaps"][spec.rel] = _gaps(table, t, max_fix_gap_s)
    q = np.column_stack([table.col(f"q_{a}") for a in "wxyz"])
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q_nb = quat_multiply(quat_multiply(_Q_ENU2NED, q), _Q_FLU2FRD)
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
    return _flight_part(table, lambda: GroundTruth(t, p_ned, q_nb))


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
    if timestamp_policy not in TIMESTAMP_POLICIES:
        raise ValueError(f"timestamp_policy: expected one of {TIMESTAMP_POLICIES}, got "
                         f"{timestamp_policy!r}")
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
    imu_t, t_imu = _check_times(imu_t, imu_t.col("t").copy(), timestamp_policy, rep)
    if len(imu_t) < 2:
        raise imu_t.error(f"expected at least 2 IMU samples, got {len(imu_t)}")
    rep["imu_gaps"] = _gaps(imu_t, t_imu, max_gap_s)
    accel = np.column_stack([imu_t.col(f"a_{a}") for a in "xyz"]) * _FLU_FRD
    gyro = np.column_stack([imu_t.col(f"w_{a}") for a in "xyz"]) * _FLU_FRD
    imu = _flight_part(imu_t, lambda: ImuData(t_imu, gyro, accel))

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


# ----------------------------------------------------------------------------- writer


def _rows(data: np.ndarray) -> str:
    """dlmwrite(..., 'delimiter', ',', 'precision', 17): %.17g, ',' without spaces."""
    if data.shape[0] == 0:
        return ""
    fmt = ",".join(["%.17g"] * data.shape[1])
    return "\n".join(fmt % tuple(row) for row in data.tolist()) + "\n"


def _csv(spec: _Spec, data: np.ndarray, header: bool = True) -> str:
    return (spec.official_header() + "\n" if header else "") + _rows(data)


def _stats(n: int, t: np.ndarray) -> str:
    span = float(t[-1] - t[0]) if n > 1 else 0.0
    rate = (n - 1) / span if span > 0 else 0.0
    return f"\tMeasurements: {n} \n\tSensor rate: {rate:.2f}Hz \n"


def _decimate(t: np.ndarray, period: float) -> np.ndarray:
    """Indices of the first sample in each ``period`` bin (the 8 Hz truth lane)."""
    bins = np.floor((t - t[0]) / period)
    return np.flatnonzero(np.concatenate([[True], np.diff(bins) > 0]))


def _rtk_velocity_enu(r: PositionFixes, r_enu: np.ndarray, truth: GroundTruth | None
                      ) -> np.ndarray:
    """PositionFixes carry no velocity: the truth velocity where known (simulation), else
    the time derivative of the RTK track."""
    if (truth is not None and truth.v_ned is not None and len(truth) > 1
            and truth.t[0] <= r.t[0] and r.t[-1] <= truth.t[-1]):
        v_ned = np.column_stack([np.interp(r.t, truth.t, truth.v_ned[:, k]) for k in range(3)])
        return earth.ned_to_enu(v_ned)
    if len(r) > 1:
        return np.gradient(r_enu, r.t, axis=0)
    return np.zeros((len(r), 3))


def _render(flight: Flight, t_shift: float, t_mag_gps: float) -> dict[str, str]:
    ref_deg = (math.degrees(flight.ref[0]), math.degrees(flight.ref[1]), flight.ref[2])
    ref_txt = "{:f}, {:f}, {:f}".format(*ref_deg)  # MATLAB's %f
    # README holds 6 decimals; everything is written about exactly what the loader reads.
    ref_file_deg = tuple(float(v) for v in ref_txt.split(","))
    ref_file = (math.radians(ref_file_deg[0]), math.radians(ref_file_deg[1]), ref_file_deg[2])
    files: dict[str, str] = {}

    imu = flight.imu
    imu_rows = np.column_stack([imu.t, imu.accel * _FLU_FRD, imu.gyro * _FLU_FRD])
    files[IMU_SPEC.rel] = _csv(IMU_SPEC, imu_rows)

    def enu_of(fixes: PositionFixes) -> np.ndarray:
        return earth.geodetic_to_enu(fixes.lat, fixes.lon, fixes.alt, ref_file)

    def cov_enu(fixes: PositionFixes) -> np.ndarray:
        v = fixes.var_ned
        return np.column_stack([v[:, 1], v[:, 0], v[:, 2]])

    g = flight.gnss
    g_enu = enu_of(g)
    files[GPS_SPEC.rel] = _csv(GPS_SPEC, np.column_stack(
        [g.t, np.degrees(g.lat), np.degrees(g.lon), g.alt, g_enu, cov_enu(g)]))

    readme = ("Reference GPS coordinates for local ENU conversion\n"
              f"\t [Latitude,Longitude,Altitude] = {ref_txt}\n\nData Stream Information:\n"
              "PX4 IMU format: \n\tENU [" + ", ".join(_IMU_COLS) + "]\n"
              + _stats(len(imu), imu.t)
              + "PX4 GPS format:\n\t[" + GPS_SPEC.official_header() + "]\n"
              + _stats(len(g), g.t)
              + f"\tDistance: {float(np.sum(np.linalg.norm(np.diff(g_enu, axis=0), axis=1))):.2f}"
              "m\n")

    r = flight.rtk
    if r is not None and len(r):
        r_enu = enu_of(r)
        v_enu = _rtk_velocity_enu(r, r_enu, flight.truth)
        status = (np.zeros(len(r)) if r.status is None else r.status.astype(np.float64))
        t_gnss = r.t + t_shift
        files[RTK_SPEC.rel] = _csv(RTK_SPEC, np.column_stack(
            [t_gnss, t_gnss, np.degrees(r.lat), np.degrees(r.lon), r.alt, r_enu, v_enu,
             cov_enu(r), np.full(len(r), 3.0), status]))
        readme += "RTK GPS 1 format:\n\t[" + ", ".join(_RTK_COLS) + "]\n" + _stats(len(r), r.t)

    tr = flight.truth
    if tr is not None and len(tr):
        p_ned = tr.p_ned
        if ref_file != flight.ref:
            p_ned = earth.geodetic_to_ned(*earth.ned_to_geodetic(p_ned, flight.ref), ref_file)
        q_enu_flu = quat_multiply(quat_multiply(_Q_ENU2NED * [1, -1, -1, -1], tr.q_nb),
                                  _Q_FLU2FRD * [1, -1, -1, -1])
        # MATLAB rotm2quat returns q_w >= 0, hence the sign flips the loader must undo.
        q_enu_flu[q_enu_flu[:, 0] < 0.0] *= -1.0
        gt = np.column_stack([tr.t, earth.ned_to_enu(p_ned), q_enu_flu])
        files[GT80_SPEC.rel] = _csv(GT80_SPEC, gt)
        files[GT8_SPEC.rel] = _csv(GT8_SPEC, gt[_decimate(tr.t, 0.125)])
        files[IMU_COPY_SPEC.rel] = _csv(IMU_COPY_SPEC, imu_rows, header=False)
        if r is not None and len(r):
            keep = np.ones(len(r), bool) if r.status is None else r.status >= 0
            files[RTK_REV_SPEC.rel] = _csv(RTK_REV_SPEC, np.column_stack(
                [r.t, np.degrees(r.lat), np.degrees(r.lon), r.alt, v_enu])[keep], header=False)
        t_begin, t_end = float(tr.t[0]), float(tr.t[-1])
    else:
        t_begin, t_end = float(imu.t[0]), float(imu.t[-1])

    files[TIME_INFO] = ("# Time Info\n"
                        f"t_total: {t_end - t_begin:.3f} # in seconds\n"
                        f"t_begin: {t_begin:.23f} # in seconds\n"
                        f"t_end: {t_end:.23f} # in seconds\n\n"
                        "# Time Offsets\n"
                        f"t_mag_gps: {t_mag_gps:.6f} # in seconds\n"
                        f"t_pximu_imugt: {t_shift:.6f} # in seconds\n")
    files[README] = readme
    return files


def write_insane(flight: Flight, run_dir: str | os.PathLike, *,
                 t_pximu_imugt: float | None = None, t_mag_gps: float | None = None,
                 overwrite: bool = False) -> Path:
    """Write ``flight`` as ``<run_dir>/<flight.name>_sensors/`` in INSANE's format.

    Files as the official export writes them (README.txt, time_info.yaml, px4_imu.csv in
    FLU, px4_gps.csv with the trailing-comma header, rtk_gps1.csv on the GNSS clock
    ``t = t_imu + t_pximu_imugt``, and with truth the ground_truth/ files): headers with
    ", ", rows with "," and 17 significant digits. The offsets default to
    ``flight.meta["t_pximu_imugt"]`` / ``["t_mag_gps"]`` (0.0 without them) and are rounded
    to the 6 decimals time_info.yaml holds, so loading shifts RTK back exactly.

    Details a reader of the output should know: the README reference has 6 decimals, so
    positions are written about that rounded point (truth converted geodetically when it
    differs from ``flight.ref``); the RTK velocity columns are the truth velocity when the
    truth has one, else the time derivative of the RTK track; gps_fix_type is 3; an RTK
    track without status is written as float (0); the 8 Hz truth lane is the first truth
    sample in each 0.125 s bin; truth velocity itself is not written (INSANE has none),
    so it does not survive a round trip.

    The folder is built under a hidden temporary name beside its destination and renamed
    into place, so a failure leaves nothing behind. An existing sensors folder is replaced
    only with ``overwrite=True``. Returns the sensors folder.
    """
    name = flight.name
    if not name or name in (".", "..") or "/" in name or "\\" in name:
        raise ValueError(f"flight.name: expected a folder name, got {name!r}")
    off = flight.meta.get("t_pximu_imugt", 0.0) if t_pximu_imugt is None else t_pximu_imugt
    mag = flight.meta.get("t_mag_gps", 0.0) if t_mag_gps is None else t_mag_gps
    mag = 0.0 if mag is None else mag
    for arg, value in (("t_pximu_imugt", off), ("t_mag_gps", mag)):
        if not math.isfinite(float(value)):
            raise ValueError(f"{arg}: expected a finite number of seconds, got {value!r}")
    off = float(f"{float(off):.6f}")
    mag = float(f"{float(mag):.6f}")
    files = _render(flight, off, mag)  # everything in memory before the disk is touched

    run_dir = Path(run_dir)
    sensors_name = f"{name}_sensors"

    def fill(folder: Path) -> None:
        for rel, text in files.items():
            target = folder / rel
            target.parent.mkdir(parents=True, exist_ok=True)
            with open(target, "w", encoding="ascii", newline="\n") as fh:
                fh.write(text)

    if run_dir.exists():
        target = run_dir / sensors_name
        if target.exists() and not overwrite:
            raise FileExistsError(f"{target} exists (pass overwrite=True to replace it)")
        tmp = Path(tempfile.mkdtemp(prefix=f".{sensors_name}.", suffix=".tmp", dir=run_dir))
        try:
            fill(tmp)
            if target.exists():
                old = Path(tempfile.mkdtemp(prefix=f".{sensors_name}.", suffix=".old",
                                            dir=run_dir))
                os.rename(target, old / sensors_name)
                try:
                    os.rename(tmp, target)
                except BaseException:
                    os.rename(old / sensors_name, target)  # put the previous run back
                    shutil.rmtree(old, ignore_errors=True)
                    raise
                shutil.rmtree(old, ignore_errors=True)
            else:
                os.rename(tmp, target)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return target
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{run_dir.name}.", suffix=".tmp", dir=run_dir.parent))
    try:
        fill(tmp / sensors_name)
        os.rename(tmp, run_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return run_dir / sensors_name
