"""Writing a Flight as an INSANE run folder, as the dataset's official export scripts do.

The format and its conventions are described in :mod:`blends.data.insane`; this module
inverts that loader (FRD -> FLU, NED -> ENU, q_nb -> q body FLU -> ENU) so that loading a
written run gives the flight back.
"""

from __future__ import annotations

import math
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from blends.data.flight import Flight, GroundTruth
from blends.data.insane import (
    _FLU_FRD,
    _IMU_COLS,
    _Q_ENU2NED,
    _Q_FLU2FRD,
    _RTK_COLS,
    GPS_SPEC,
    GT8_SPEC,
    GT80_SPEC,
    IMU_COPY_SPEC,
    IMU_SPEC,
    README,
    RTK_REV_SPEC,
    RTK_SPEC,
    TIME_INFO,
    _Spec,
)
from blends.navigation import earth
from blends.navigation.rotation import quat_multiply
from blends.navigation.sensors import PositionFixes

__all__ = ["write_insane"]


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
