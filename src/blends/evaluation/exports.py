"""Trajectory exports for other tools (DESIGN section 11): GPX, KML, GeoJSON, TUM, CSV.

The input is a result folder of ``blends filter``, ``smooth`` or ``evaluate`` (one flight):
every ``<method>.csv`` in it whose header is the trajectory contract
(:data:`~blends.evaluation.trajectory_io.HEADER`). Every export holds all its methods:

gpx      ``trajectories.gpx``: one track per method, WGS-84 lat/lon, elevation = ``alt``.
kml      ``trajectories.kml``: one LineString per method, altitude mode absolute.
geojson  ``trajectories.geojson``: a FeatureCollection, one LineString per method with
         positions ``[lon, lat, alt]`` (RFC 7946 order) and the times as a property.
tum      ``<method>.tum``: ``t x y z qx qy qz qw`` per line (space separated, as evo reads
         it); x, y, z = East, North, Up metres about the run's reference point (the CSV's
         p_e, p_n, -p_d) and q the Hamilton quaternion of R_enu_flu (body FLU -> ENU,
         the convention of INSANE's ground truth), so evo compares our trajectories with
         that truth or any other TUM file directly.
csv      ``trajectories.csv``: one combined long-format file, ``method`` as its first
         column followed by the contract's columns unchanged (the per-method CSVs are the
         contract; this is the one table to load into a spreadsheet or pandas).

Heights are the CSV's: metres above the WGS-84 ellipsoid. GPX and KML viewers take them
as above mean sea level, so a track sits off the terrain by the local geoid undulation.
Times go into GPX as UTC only where ``t`` is Unix time (INSANE logs); PX4 ULog runs stamp
time since boot, which is no calendar time, so their GPX points carry none.
Every file is written atomically.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from blends.evaluation.metrics import order_methods
from blends.evaluation.trajectory_io import (
    COLUMNS,
    GNSS_ERROR_COLUMNS,
    HEADER,
    TrajectoryCsvError,
    atomic_open,
    contract_columns,
    read_trajectory_csv,
)
from blends.navigation.rotation import dcm_to_quat, euler_to_dcm

FORMATS = ("gpx", "kml", "geojson", "tum", "csv")
# t above this (2000-01-01) is Unix time; below it, a clock since boot.
_UNIX_EPOCH_FLOOR_S = 946_684_800.0
# NED <-> ENU axes swap, and FLU <-> FRD body axes (both their own inverse).
_NED_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
_FLU_FRD = np.diag([1.0, -1.0, -1.0])
_POSE_COLUMNS = ("t", "lat", "lon", "alt", "p_n", "p_e", "p_d", "roll", "pitch", "yaw")


class ExportError(ValueError):
    """A result folder that cannot be exported; the message says what is missing."""


Columns = Mapping[str, np.ndarray]


# --------------------------------------------------------------------------- input


def _has_contract_header(path: Path) -> bool:
    try:
        with open(path, encoding="utf-8") as fh:
            first = fh.readline()
    except (OSError, UnicodeDecodeError):
        return False
    return contract_columns(first.rstrip("\n").split(",")) is not None


def find_trajectory_csvs(result_dir: str | os.PathLike) -> dict[str, Path]:
    """``{method: path}`` of the contract CSVs in ``result_dir`` (other CSVs are skipped)."""
    root = Path(result_dir)
    if not root.is_dir():
        raise ExportError(f"{root}: not a folder")
    found = {p.stem: p for p in root.glob("*.csv") if _has_contract_header(p)}
    if not found:
        holders = sorted(p.parent.name for p in root.glob("*/*.csv")
                         if _has_contract_header(p))
        hint = (f"; its subfolders {', '.join(dict.fromkeys(holders))} have some: export "
                "one of them" if holders else "")
        raise ExportError(f"{root}: no trajectory CSV with the header {HEADER!r}{hint}")
    return {m: found[m] for m in order_methods(found)}


def load_result(result_dir: str | os.PathLike,
                methods: Sequence[str] | None = None) -> dict[str, dict[str, np.ndarray]]:
    """The trajectory CSVs of a result folder as ``{method: columns}`` (file units)."""
    paths = find_trajectory_csvs(result_dir)
    if methods:
        missing = [m for m in methods if m not in paths]
        if missing:
            raise ExportError(f"{result_dir}: no {', '.join(f'{m}.csv' for m in missing)}; "
                              f"found {', '.join(paths)}")
        paths = {m: paths[m] for m in methods}
    out = {}
    for method, path in paths.items():
        try:
            cols = read_trajectory_csv(path)
        except TrajectoryCsvError as exc:
            raise ExportError(str(exc)) from exc
        if cols["t"].size == 0:
            raise ExportError(f"{path}: no rows below the header")
        bad = ~np.all(np.isfinite(np.column_stack([cols[c] for c in _POSE_COLUMNS])), axis=1)
        if np.any(bad):
            row = int(np.flatnonzero(bad)[0])
            raise ExportError(f"{path}:{row + 2}: non-finite position or attitude; a broken "
                              "trajectory is not exported")
        out[method] = cols
    return out


# --------------------------------------------------------------------------- frames


def enu_pose(cols: Columns) -> tuple[np.ndarray, np.ndarray]:
    """ENU position [m] (K, 3) and the quaternion (w, x, y, z) of R_enu_flu (K, 4)."""
    p_enu = np.column_stack([cols["p_e"], cols["p_n"], -cols["p_d"]])
    R_nb = euler_to_dcm(*(np.radians(cols[a]) for a in ("roll", "pitch", "yaw")))
    R_enu_flu = _NED_ENU @ R_nb @ _FLU_FRD
    return p_enu, dcm_to_quat(R_enu_flu)


# --------------------------------------------------------------------------- writers


def _times_utc(t: np.ndarray) -> list[_dt.datetime | None]:
    if t.size == 0 or t[0] < _UNIX_EPOCH_FLOOR_S:
        return [None] * t.size
    return [_dt.datetime.fromtimestamp(float(s), tz=_dt.UTC) for s in t]


def gpx_text(trajectories: Mapping[str, Columns]) -> str:
    import gpxpy.gpx

    gpx = gpxpy.gpx.GPX()
    gpx.creator = "blends export"
    for method, cols in trajectories.items():
        track = gpxpy.gpx.GPXTrack(name=method)
        segment = gpxpy.gpx.GPXTrackSegment()
        for lat, lon, alt, when in zip(cols["lat"], cols["lon"], cols["alt"],
                                       _times_utc(cols["t"]), strict=True):
            segment.points.append(gpxpy.gpx.GPXTrackPoint(
                float(lat), float(lon), elevation=float(alt), time=when))
        track.segments.append(segment)
        gpx.tracks.append(track)
    return gpx.to_xml()


def _kml_color(hex_rgb: str) -> str:
    """'#rrggbb' -> KML's 'aabbggrr' (opaque)."""
    r, g, b = hex_rgb[1:3], hex_rgb[3:5], hex_rgb[5:7]
    return f"ff{b}{g}{r}"


def kml_text(trajectories: Mapping[str, Columns]) -> str:
    import matplotlib.colors
    import simplekml

    from blends.evaluation.plots import color

    kml = simplekml.Kml(name="blends trajectories")
    for method, cols in trajectories.items():
        line = kml.newlinestring(name=method, coords=list(zip(
            cols["lon"].tolist(), cols["lat"].tolist(), cols["alt"].tolist(), strict=True)))
        line.altitudemode = simplekml.AltitudeMode.absolute
        line.style.linestyle.width = 3
        line.style.linestyle.color = _kml_color(matplotlib.colors.to_hex(color(method)))
        line.description = (f"{method}: {cols['t'].size} epochs, t {cols['t'][0]!r} to "
                            f"{cols['t'][-1]!r} s")
    return kml.kml()


def geojson_doc(trajectories: Mapping[str, Columns]) -> dict:
    features = []
    for method, cols in trajectories.items():
        coords = np.column_stack([cols["lon"], cols["lat"], cols["alt"]]).tolist()
        features.append({"type": "Feature",
                         "geometry": {"type": "LineString", "coordinates": coords},
                         "properties": {"method": method, "n_epochs": int(cols["t"].size),
                                        "t": cols["t"].tolist()}})
    return {"type": "FeatureCollection", "features": features}


def tum_text(cols: Columns) -> str:
    p, q = enu_pose(cols)
    lines = ["# t x y z qx qy qz qw: ENU metres about the run's reference, "
             "q = R_enu_flu (body FLU -> ENU, Hamilton)"]
    for t, (x, y, z), (w, qx, qy, qz) in zip(cols["t"], p, q, strict=True):
        lines.append(f"{float(t)!r} {x:.4f} {y:.4f} {z:.4f} {qx:.9f} {qy:.9f} {qz:.9f} "
                     f"{w:.9f}")
    return "\n".join(lines) + "\n"


COMBINED_HEADER = "method, " + HEADER


def combined_csv_lines(trajectories: Mapping[str, Columns], sources: Mapping[str, Path]):
    """The combined CSV: each method's rows copied verbatim behind a ``method`` column
    (with the GNSS error columns when every method has them, see trajectory_io)."""
    extended = all(tuple(cols) == COLUMNS + GNSS_ERROR_COLUMNS for cols in trajectories.values())
    yield COMBINED_HEADER + (", " + ", ".join(GNSS_ERROR_COLUMNS) if extended else "") + "\n"
    for method in trajectories:
        with open(sources[method], encoding="utf-8") as fh:
            next(fh)  # the header
            for line in fh:
                if line.strip():
                    row = line.rstrip()
                    if not extended:  # the contract columns only
                        row = ", ".join(row.split(", ")[:len(COLUMNS)])
                    yield f"{method}, {row}\n"


def export(result_dir: str | os.PathLike, fmt: str, out_dir: str | os.PathLike | None = None,
           methods: Sequence[str] | None = None) -> list[Path]:
    """Write the ``fmt`` export of a result folder into ``out_dir`` (default: the result
    folder itself); returns the paths written."""
    if fmt not in FORMATS:
        raise ExportError(f"format {fmt!r}: expected one of {', '.join(FORMATS)}")
    trajectories = load_result(result_dir, methods)
    out = Path(out_dir) if out_dir is not None else Path(result_dir)
    if fmt == "tum":
        paths = []
        for method, cols in trajectories.items():
            path = out / f"{method}.tum"
            with atomic_open(path, "w", encoding="utf-8", newline="\n") as fh:
                fh.write(tum_text(cols))
            paths.append(path)
        return paths
    path = out / f"trajectories.{fmt}"
    with atomic_open(path, "w", encoding="utf-8", newline="\n") as fh:
        if fmt == "gpx":
            fh.write(gpx_text(trajectories))
        elif fmt == "kml":
            fh.write(kml_text(trajectories))
        elif fmt == "geojson":
            json.dump(geojson_doc(trajectories), fh, allow_nan=False)
        else:
            fh.writelines(combined_csv_lines(trajectories, find_trajectory_csvs(result_dir)))
    return [path]
