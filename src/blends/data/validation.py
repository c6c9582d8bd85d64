"""Checks every input format shares: the clear-error class, row tables, time order,
gaps, coordinates, and building a Flight part from checked rows.

A format's reader (INSANE CSVs in :mod:`blends.data.insane`, PX4 ULog topics in
:mod:`blends.data.ulog`) turns its rows into a :class:`Table` and leaves the checks to
the functions here, so a check written once serves every format and names the file, the
row (a CSV line or a ULog message), the column and what was expected in the same words.

Time policy: times are never sorted. A duplicate or backward step is an error
(``"error"``) or its row is dropped (``"drop"``: a row is kept only if it is later than
every earlier row; order is kept). Gaps are reported, never an error.
"""

from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path

import numpy as np

from blends.navigation.sensors import FlightDataError

__all__ = ["InputFormatError", "Table", "TIMESTAMP_POLICIES", "MAX_LISTED", "check_times",
           "gaps", "flight_part", "require_lat_lon", "finite_number", "show",
           "check_policy"]

TIMESTAMP_POLICIES = ("error", "drop")
MAX_LISTED = 20  # problems listed one by one in a load report, per file or topic


class InputFormatError(ValueError):
    """An input file that cannot be read as its format prescribes.

    Attributes: ``file`` (as named in messages: a path relative to the run, e.g.
    ``"px4_imu.csv"``, or a log's file name), ``line`` (1-based row: a line of a text
    file, a message of a ULog topic; or None), ``unit`` (what ``line`` counts: "line" or
    e.g. "sensor_combined message"), ``column`` (name, or 1-based index where there is no
    name; or None), ``message`` (what was expected and what was found) and ``path``
    (absolute path, or None).
    """

    def __init__(self, file: str, message: str, *, line: int | None = None,
                 column: str | int | None = None, path: str | os.PathLike | None = None,
                 unit: str = "line"):
        self.file = str(file)
        self.message = message
        self.line = None if line is None else int(line)
        self.column = column
        self.path = None if path is None else str(path)
        self.unit = unit
        super().__init__(self._text())

    def _text(self) -> str:
        where = [self.file]
        if self.line is not None:
            where.append(f"{self.unit} {self.line}")
        if self.column is not None:
            where.append(f"column {self.column}")
        return ", ".join(where) + ": " + self.message

    def __str__(self) -> str:
        return self._text()

    def __reduce__(self):
        # Picklable across processes (pytest-xdist, multiprocessing) despite keyword args.
        return (_rebuild_error, (type(self), self.file, self.message, self.line, self.column,
                                 self.path, self.unit))


def _rebuild_error(cls, file, message, line, column, path, unit="line"):
    return cls(file, message, line=line, column=column, path=path, unit=unit)


def show(cell: bytes | str, limit: int = 40) -> str:
    """A cell as quoted in messages: 'abc'."""
    text = cell.decode("utf-8", "replace") if isinstance(cell, bytes) else cell
    if len(text) > limit:
        text = text[:limit] + "..."
    return repr(text)


def finite_number(value) -> float | None:
    """``value`` as a finite float if it is a JSON/YAML number (not a bool), else None."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    try:
        out = float(value)
    except OverflowError:
        return None
    return out if math.isfinite(out) else None


def check_policy(timestamp_policy: str) -> None:
    if timestamp_policy not in TIMESTAMP_POLICIES:
        raise ValueError(f"timestamp_policy: expected one of {TIMESTAMP_POLICIES}, got "
                         f"{timestamp_policy!r}")


@dataclasses.dataclass
class Table:
    """Numeric rows of one file or topic, remembering each row's place in the source.

    ``rows`` holds each row's original 0-based index, so a row keeps its line (or message
    number) after rows before it were dropped; ``first_line`` is the source row number of
    row 0 (2 under a CSV header, 1 for ULog messages).
    """

    file: str
    path: Path | None
    names: tuple[str, ...]  # column names in source order
    data: np.ndarray  # (n, ncol) float64
    rows: np.ndarray  # (n,) original 0-based row index
    first_line: int
    unit: str = "line"
    part: str = ""  # the part of the file the rows are (a ULog topic); "" for the whole

    @property
    def key(self) -> str:
        """Name of these rows in load reports: the part, else the file."""
        return self.part or self.file

    def __len__(self) -> int:
        return self.data.shape[0]

    def col(self, name: str) -> np.ndarray:
        return self.data[:, self.names.index(name)]

    def line(self, i: int) -> int:
        return self.first_line + int(self.rows[i])

    def take(self, mask: np.ndarray) -> Table:
        return dataclasses.replace(self, data=self.data[mask], rows=self.rows[mask])

    def error(self, message: str, *, row: int | None = None,
              column: str | int | None = None) -> InputFormatError:
        return self.error_class(self.file, message,
                                line=None if row is None else self.line(row),
                                column=column, path=self.path, unit=self.unit)

    error_class = InputFormatError

    def require(self, name: str, ok: np.ndarray, expected: str) -> None:
        """Raise at the first row where ``ok`` is false."""
        bad = np.flatnonzero(~ok)
        if bad.size:
            i = int(bad[0])
            raise self.error(f"expected {expected}, got {float(self.col(name)[i])!r}", row=i,
                             column=name)

    def require_finite(self) -> None:
        """Raise at the first non-finite value, in row then column order."""
        bad = np.argwhere(~np.isfinite(self.data))
        if bad.size:
            i, j = (int(v) for v in bad[0])
            raise self.error(f"expected a finite number, got {float(self.data[i, j])!r}",
                             row=i, column=self.names[j])


def check_times(table: Table, t: np.ndarray, policy: str, report: dict
                ) -> tuple[Table, np.ndarray]:
    """Find duplicate and backward time steps; raise or drop them (never reorder).

    ``t`` is the row times on the IMU clock; returns the kept table and its times. The
    per-file entry goes to ``report["timestamps"][table.key]`` and the totals to
    ``report["timestamp_problems"]`` and ``report["timestamp_rows_dropped"]``.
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
            for i in idx[:MAX_LISTED]
        ],
    }
    report["timestamps"][table.key] = entry
    report["timestamp_problems"] += int(idx.size)
    if idx.size == 0:
        return table, t
    if policy == "error":
        i = int(idx[0])  # rows before i increase strictly, so row i-1 is the one it fails
        kind = "a duplicate time" if t[i] == t[i - 1] else "a backward step"
        raise table.error(
            f"expected times to increase, got t={float(t[i])!r} after t={float(t[i - 1])!r} on "
            f"{table.unit} {table.line(i - 1)} ({kind}; {idx.size} row(s) of this file are out"
            f" of order or duplicated; timestamp_policy='drop' drops them)", row=i, column="t")
    entry["dropped"] = int(idx.size)
    report["timestamp_rows_dropped"] += int(idx.size)
    return table.take(~bad), t[~bad]


def gaps(table: Table, t: np.ndarray, limit: float) -> dict:
    """Time steps above ``limit`` seconds, the first few listed with their rows."""
    dt = np.diff(t)
    big = np.flatnonzero(dt > limit)
    return {
        "limit_s": float(limit),
        "count": int(big.size),
        "max_dt_s": float(dt.max()) if dt.size else 0.0,
        "gaps": [{"line": table.line(int(i) + 1), "t_before": float(t[i]),
                  "t_after": float(t[i + 1]), "dt_s": float(dt[i])} for i in big[:MAX_LISTED]],
    }


def flight_part(table: Table, build):
    """Build a Flight container, reporting any residual model violation against the file."""
    try:
        return build()
    except FlightDataError as err:
        raise table.error(f"expected data the Flight model accepts: {err}") from None


def require_lat_lon(table: Table, lat: str, lon: str) -> None:
    """Latitude and longitude columns in degrees."""
    table.require(lat, np.abs(table.col(lat)) <= 90.0, "a latitude in [-90, 90] deg")
    table.require(lon, np.abs(table.col(lon)) <= 180.0, "a longitude in [-180, 180] deg")
