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

With ``filter.gnss_error_state`` on, six columns follow (:data:`GNSS_ERROR_COLUMNS`): the
estimated GNSS position error gnss_error_n/e/d [m, NED] (fix = antenna + error) and its
sigma sigma_gnss_error_n/e/d [m].

Fields are separated by ", " like the header. Non-finite values are written as ``nan``.
"""

from __future__ import annotations

import contextlib
import math
import os
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from blends.kernels import kernel
from blends.navigation import earth
from blends.navigation import state as st
from blends.navigation.records import Trajectory
from blends.navigation.rotation import dcm_to_euler, quat_to_dcm

HEADER = ("t, lat, lon, alt, p_n, p_e, p_d, v_n, v_e, v_d, roll, pitch, yaw, "
          "sigma_n, sigma_e, sigma_d")
COLUMNS = tuple(HEADER.split(", "))
GNSS_ERROR_COLUMNS = ("gnss_error_n", "gnss_error_e", "gnss_error_d", "sigma_gnss_error_n",
                      "sigma_gnss_error_e", "sigma_gnss_error_d")
# Decimals of every column but t (t uses repr for exact round trip).
DECIMALS = (10, 10, 4, 4, 4, 4, 5, 5, 5, 6, 6, 6, 6, 6, 6)
GNSS_ERROR_DECIMALS = (4,) * len(GNSS_ERROR_COLUMNS)
_ROW_FORMAT = ", ".join(f"%.{d}f" for d in DECIMALS)
# Rows formatted at once: bounds the text buffers (about 200 bytes a row).
FORMAT_BLOCK = 50_000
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
    out = dict(zip(COLUMNS, cols, strict=True))
    if trajectory.gnss_error is not None:
        extra = [*np.asarray(trajectory.gnss_error, dtype=np.float64).T,
                 *np.asarray(trajectory.gnss_error_sigma, dtype=np.float64).T]
        out.update(zip(GNSS_ERROR_COLUMNS, extra, strict=True))
    return out


def _format_rows_python(t: np.ndarray, body: np.ndarray, decimals=DECIMALS) -> bytes:
    """Rows of (t, body) as text by Python's own formatting: the reference the compiled
    path reproduces, used for blocks that path cannot hold exactly."""
    row = "%r, " + ", ".join(f"%.{d}f" for d in decimals) + "\n"
    values = np.column_stack([t, body]).ravel().tolist()  # Python floats: %r is repr
    return ((row * t.size) % tuple(values)).encode("ascii")


# |x| * 10**decimals below this keeps the fractional bits the exact rounding needs.
_EXACT_LIMIT = 2.0 ** 52
_SPLIT = 134217729.0  # 2**27 + 1, Dekker's splitting constant
_MAX_FIELD = 32  # ", " + sign + 16 integer digits + "." + 10 decimals, rounded up


@kernel(signatures=("u1:2r, f8:2, i8:1, u1:1 -> i8",))
def _format_kernel(t_text, body, decimals, out):
    """Rows "t, v1, ..., v15\n" into ``out``; returns the byte count, or -1 when a value
    is too large to round exactly here (the caller then formats the block in Python).

    Each value is scaled to an integer count of 10**-decimals and rounded half to even on
    the exact binary product (Dekker's two-product; what Python's correctly rounded
    "%.Nf" does), then written digit by digit; the sign comes from the sign bit, so -0.0
    is "-0.0000" as in Python. ``t_text`` holds repr(t) per row, NUL padded.
    """
    n = body.shape[0]
    pos = 0
    digits = np.empty(20, dtype=np.uint8)
    nil, one, ten, zero = np.uint64(0), np.uint64(1), np.uint64(10), np.uint8(48)
    for i in range(n):
        for c in range(t_text.shape[1]):
            if t_text[i, c] == 0:
                break
            out[pos] = t_text[i, c]
            pos += 1
        for j in range(body.shape[1]):
            out[pos] = 44  # ","
            out[pos + 1] = 32
            pos += 2
            v = body[i, j]
            if np.isnan(v):
                out[pos:pos + 3] = np.array([110, 97, 110], dtype=np.uint8)  # nan
                pos += 3
                continue
            if math.copysign(1.0, v) < 0.0:
                out[pos] = 45  # "-"
                pos += 1
            if np.isinf(v):
                out[pos:pos + 3] = np.array([105, 110, 102], dtype=np.uint8)  # inf
                pos += 3
                continue
            d = decimals[j]
            scale = 10.0 ** d
            mag = abs(v)
            p = mag * scale
            if p >= _EXACT_LIMIT:
                return -1
            c1 = _SPLIT * mag
            a_hi = c1 - (c1 - mag)
            a_lo = mag - a_hi
            c2 = _SPLIT * scale
            b_hi = c2 - (c2 - scale)
            b_lo = scale - b_hi
            e = ((a_hi * b_hi - p) + a_hi * b_lo + a_lo * b_hi) + a_lo * b_lo
            k = math.floor(p)
            excess = (p - k - 0.5) + e  # exact sign: above, at or below the half
            units = np.uint64(k)  # unsigned with unsigned constants: division by 10 is cheap
            if excess > 0.0 or (excess == 0.0 and units & one):
                units += one
            nd = 0
            for _ in range(d):
                quotient = units // ten
                digits[nd] = np.uint8(units - ten * quotient) + zero
                units = quotient
                nd += 1
            digits[nd] = 46  # "."
            nd += 1
            while True:
                quotient = units // ten
                digits[nd] = np.uint8(units - ten * quotient) + zero
                units = quotient
                nd += 1
                if units == nil:
                    break
            for q in range(nd):
                out[pos + q] = digits[nd - 1 - q]
            pos += nd
        out[pos] = 10  # newline
        pos += 1
    return pos


def _format_rows(t: np.ndarray, body: np.ndarray, decimals=DECIMALS) -> bytes:
    """Rows exactly as :func:`_format_rows_python` writes them, at compiled speed."""
    t_text = np.array([repr(v) for v in t.tolist()], dtype=bytes)
    t_bytes = np.frombuffer(t_text.tobytes(), dtype=np.uint8).reshape(t.size, -1)
    out = np.empty(t.size * (t_bytes.shape[1] + _MAX_FIELD * body.shape[1] + 1), np.uint8)
    size = _format_kernel(t_bytes, np.ascontiguousarray(body, dtype=np.float64),
                          np.asarray(decimals, dtype=np.int64), out)
    if size < 0:
        return _format_rows_python(t, body, decimals)
    return out[:size].tobytes()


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
    names, decimals = COLUMNS, DECIMALS
    if trajectory.gnss_error is not None:
        names, decimals = COLUMNS + GNSS_ERROR_COLUMNS, DECIMALS + GNSS_ERROR_DECIMALS
    with atomic_open(path, "wb") as fh:
        fh.write((", ".join(names) + "\n").encode("ascii"))
        for part in parts:
            cols = trajectory_columns(part, ref)
            body = np.column_stack([cols[c] for c in names[1:]])
            for i in range(0, body.shape[0], FORMAT_BLOCK):
                fh.write(_format_rows(cols["t"][i:i + FORMAT_BLOCK], body[i:i + FORMAT_BLOCK],
                                      decimals))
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


def contract_columns(names: Sequence[str]) -> tuple[str, ...] | None:
    """The columns of a contract header (with or without the GNSS error columns), None
    for any other header."""
    names = tuple(n.strip() for n in names)
    return names if names in (COLUMNS, COLUMNS + GNSS_ERROR_COLUMNS) else None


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
    columns = contract_columns(names) or COLUMNS
    if tuple(names) != columns:
        for i, (got, want) in enumerate(zip(names, COLUMNS, strict=False), start=1):
            if got != want:
                raise TrajectoryCsvError(
                    f"{path}:1: column {i} of the header is {got!r}, expected {want!r}")
        raise TrajectoryCsvError(f"{path}:1: header has {len(names)} columns, expected "
                                 f"{len(COLUMNS)}: {HEADER!r}")
    while lines and not lines[-1].strip():  # tolerate trailing blank lines only
        lines.pop()
    data = np.empty((len(lines) - 1, len(columns)), dtype=np.float64)
    for n, line in enumerate(lines[1:], start=2):
        fields = line.split(",")
        if len(fields) != len(columns):
            raise TrajectoryCsvError(
                f"{path}:{n}: expected {len(columns)} columns, got {len(fields)}")
        for j, field in enumerate(fields):
            try:
                data[n - 2, j] = float(field)
            except ValueError:
                raise TrajectoryCsvError(
                    f"{path}:{n}: column {j + 1} ({columns[j]}): cannot parse {field.strip()!r}"
                    " as a number") from None
    return {c: data[:, j].copy() for j, c in enumerate(columns)}
