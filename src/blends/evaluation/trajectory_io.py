"""Trajectory CSV output (DESIGN section 11) and its reader, with atomic writes.

One file per method, header exactly :data:`HEADER`, one row per trajectory epoch:

    t                 seconds on the IMU clock, written with ``repr`` (shortest text that
                      round-trips the float64 exactly; absolute Unix time for INSANE)
    lat, lon          degrees, 10 decimals (about 0.01 mm)
    alt               m above the WGS-84 ellipsoid
    p_n, p_e, p_d     local NED metres about the run's reference point
    v_n, v_e, v_d     NED velocity [m/s]
    roll, pitch, yaw  z-y-x Euler angles of R_nb in degrees, yaw in (-180, 180]
    sigma_n/e/d       sqrt of the position-covariance diagonal [m]

Fields are separated by ", " like the header. Non-finite values are written as ``nan``.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from blends.navigation import earth
from blends.navigation import state as st
from blends.navigation.records import Trajectory
from blends.navigation.rotation import dcm_to_euler, quat_to_dcm

HEADER = ("t, lat, lon, alt, p_n, p_e, p_d, v_n, v_e, v_d, roll, pitch, yaw, "
          "sigma_n, sigma_e, sigma_d")
COLUMNS = tuple(HEADER.split(", "))
# Formats of every column but t (t uses repr for exact round trip).
_FORMATS = ("%.10f", "%.10f", "%.4f", "%.4f", "%.4f", "%.4f", "%.5f", "%.5f", "%.5f",
            "%.6f", "%.6f", "%.6f", "%.6f", "%.6f", "%.6f")
_ROW_FORMAT = ", ".join(_FORMATS)
# Read once at import: os.umask can only be read by setting it, which is not thread safe.
_UMASK = os.umask(0o022)
os.umask(_UMASK)


class TrajectoryCsvError(ValueError):
    """A trajectory CSV that cannot be read; the message names file, line and column."""


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "w", **kwargs):
    """Open a temporary file beside ``path``; on success it replaces ``path`` atomically.

    On any exception the temporary file is removed and ``path`` is left as it was, so a
    reader never sees a partial file.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o666 & ~_UMASK)  # mkstemp makes 0600; outputs are for everyone
        with os.fdopen(fd, mode, **kwargs) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def trajectory_columns(trajectory: Trajectory, ref: Sequence[float]) -> dict[str, np.ndarray]:
    """The CSV columns of a trajectory in output units (degrees, metres)."""
    t = np.asarray(trajectory.t, dtype=np.float64)
    x = np.asarray(trajectory.x, dtype=np.float64)
    P = np.asarray(trajectory.P, dtype=np.float64)
    k = t.size
    if x.shape != (k, st.NX) or P.shape != (k, st.NE, st.NE):
        raise ValueError(f"trajectory {trajectory.method!r}: expected x ({k}, {st.NX}) and P "
                         f"({k}, {st.NE}, {st.NE}), got {x.shape} and {P.shape}")
    if not np.all(np.isfinite(t)) or (k > 1 and np.any(np.diff(t) <= 0)):
        raise ValueError(f"trajectory {trajectory.method!r}: times must be finite and increase")
    var = np.diagonal(P[:, st.DP, st.DP], axis1=1, axis2=2)
    if np.any(var < 0):
        row = int(np.argwhere(var < 0)[0, 0])
        raise ValueError(f"trajectory {trajectory.method!r}: negative position variance at "
                         f"epoch {row} (t={t[row]!r})")
    p = earth.geodetic_to_ned(x[:, st.LAT], x[:, st.LON], x[:, st.H], tuple(ref))
    roll, pitch, yaw = dcm_to_euler(quat_to_dcm(x[:, st.QUAT]))
    cols = [t, np.degrees(x[:, st.LAT]), np.degrees(x[:, st.LON]), x[:, st.H],
            p[:, 0], p[:, 1], p[:, 2], x[:, 3], x[:, 4], x[:, 5],
            np.degrees(roll), np.degrees(pitch), np.degrees(yaw), *np.sqrt(var).T]
    return dict(zip(COLUMNS, cols, strict=True))


def _format_row(t: float, values: np.ndarray) -> str:
    return repr(float(t)) + ", " + _ROW_FORMAT % tuple(values)


# Epochs resampled per block when writing at given times: an hour at IMU rate would
# otherwise hold a (720000, 15, 15) covariance array (1.3 GB) at once.
RESAMPLE_BLOCK = 20_000


def write_trajectory_csv(path: str | os.PathLike, trajectory: Trajectory,
                         ref: Sequence[float], times: np.ndarray | None = None) -> Path:
    """Write one trajectory as CSV (see the module docstring); atomic. Returns the path.

    With ``times`` the trajectory is written resampled at those times (inside its span).
    """
    from blends.navigation.smoothers import resample

    if times is None:
        parts = iter([trajectory])
    else:
        times = np.asarray(times, dtype=np.float64)
        times = times[(times >= trajectory.t[0]) & (times <= trajectory.t[-1])]
        parts = (resample(trajectory, times[i:i + RESAMPLE_BLOCK])
                 for i in range(0, times.size, RESAMPLE_BLOCK))
    path = Path(path)
    with atomic_open(path, "w", newline="\n") as fh:
        fh.write(HEADER + "\n")
        for part in parts:
            cols = trajectory_columns(part, ref)
            body = np.column_stack([cols[c] for c in COLUMNS[1:]])
            for t, row in zip(cols["t"], body, strict=True):
                fh.write(_format_row(t, row) + "\n")
    return path


def write_trajectory_csvs(out_dir: str | os.PathLike, trajectories: Mapping[str, Trajectory],
                          ref: Sequence[float], times: np.ndarray | None = None
                          ) -> dict[str, Path]:
    """``<method>.csv`` (lower case; ``tfs+offset`` -> ``offset.csv``) for each trajectory
    in ``out_dir``."""
    out_dir = Path(out_dir)
    return {name: write_trajectory_csv(out_dir / f"{csv_stem(name)}.csv", tr, ref, times)
            for name, tr in trajectories.items()}


CSV_STEMS = {"tfs+offset": "offset"}  # DESIGN section 11


def csv_stem(method: str) -> str:
    return CSV_STEMS.get(method.lower(), method.lower())


def read_trajectory_csv(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Parse a trajectory CSV into ``{column: float64 array}`` in file units.

    Spaces around commas are optional. Raises :class:`TrajectoryCsvError` naming the file,
    line and column of the first problem.
    """
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise TrajectoryCsvError(f"{path}: cannot read: {exc}") from exc
    if not lines:
        raise TrajectoryCsvError(f"{path}:1: empty file, expected the header {HEADER!r}")
    names = [c.strip() for c in lines[0].split(",")]
    if tuple(names) != COLUMNS:
        for i, (got, want) in enumerate(zip(names, COLUMNS, strict=False), start=1):
            if got != want:
                raise TrajectoryCsvError(
                    f"{path}:1: column {i} of the header is {got!r}, expected {want!r}")
        raise TrajectoryCsvError(f"{path}:1: header has {len(names)} columns, expected "
                                 f"{len(COLUMNS)}: {HEADER!r}")
    while lines and not lines[-1].strip():  # tolerate trailing blank lines only
        lines.pop()
    data = np.empty((len(lines) - 1, len(COLUMNS)), dtype=np.float64)
    for n, line in enumerate(lines[1:], start=2):
        fields = line.split(",")
        if len(fields) != len(COLUMNS):
            raise TrajectoryCsvError(
                f"{path}:{n}: expected {len(COLUMNS)} columns, got {len(fields)}")
        for j, field in enumerate(fields):
            try:
                data[n - 2, j] = float(field)
            except ValueError:
                raise TrajectoryCsvError(
                    f"{path}:{n}: column {j + 1} ({COLUMNS[j]}): cannot parse {field.strip()!r}"
                    " as a number") from None
    return {c: data[:, j].copy() for j, c in enumerate(COLUMNS)}
