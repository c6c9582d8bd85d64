"""PX4 ULog flights (``.ulg``) as a :class:`~blends.data.flight.Flight`, through pyulog.

Topics read (DESIGN.md section 11), instance 0 of each:

* IMU, in FRD as PX4 logs it: ``sensor_combined`` (``gyro_rad``, ``accelerometer_m_s2``;
  rows whose accelerometer is flagged invalid are dropped), else ``vehicle_imu`` (delta
  angle and velocity divided by their dt), else ``sensor_gyro`` with ``sensor_accel``
  interpolated to the gyro times.
* GNSS: ``vehicle_gps_position``, else ``sensor_gps``, in either layout PX4 has used:
  ``lat``/``lon`` in 1e-7 deg and ``alt``/``alt_ellipsoid`` in mm, or ``latitude_deg``/
  ``longitude_deg``/``altitude_msl_m``/``altitude_ellipsoid_m``. The ellipsoidal height is
  used where the log has it (the Flight model's height), else the MSL one. A fix is
  valid with ``fix_type`` >= 3 (3D), a position not (0, 0), and ``eph``, ``epv`` > 0;
  ``eph``/``epv`` are 1-sigma horizontal (per axis) and vertical. Fix types 5 and 6 (RTK
  float and fixed) are also the flight's RTK fixes, status 0 and 1.
* PX4's onboard estimate: ``vehicle_global_position``, else
  ``vehicle_global_position_groundtruth``, with ``vehicle_attitude`` and the
  ``vehicle_local_position`` velocity (else the track's derivative), as the peer
  trajectory ``px4`` in ``Flight.peers``: position sigmas from its ``eph``/``epv``, the
  rest of the covariance NaN (not reported), biases zero (not read).
* Ground truth (simulation only): ``vehicle_global_position_groundtruth`` with
  ``vehicle_attitude_groundtruth``, when its height agrees with the fixes' (old SITL logs
  leave it 0; then it is not used, with a warning).
* Parameters: ``EKF2_GPS_POS_X/Y/Z`` (antenna in body FRD, m) and ``EKF2_GPS_DELAY``
  (ms) go to ``flight.meta["log_parameters"]`` as ``lever_arm_m`` and ``gnss_latency_s``;
  :func:`blends.data.runs.flight_filter_config` applies them.

Times are the log's own timestamps in seconds (``timestamp_sample`` where logged, else
``timestamp``; microseconds since boot, as PX4 stamps them). The reference point is the
first valid fix unless ``reference_deg`` is given.

A log cut off in its last message (power loss) loses that message, with a warning; a log
that cannot be read, lacks a topic or has no valid fix raises :class:`ULogFormatError`
naming the file, the topic message and the field.
"""

from __future__ import annotations

import math
import os
import struct
from pathlib import Path
from typing import Any

import numpy as np

from blends.data.flight import Flight, GroundTruth
from blends.data.validation import (
    InputFormatError,
    Table,
    check_policy,
    check_times,
    flight_part,
    gaps,
    require_lat_lon,
)
from blends.navigation import earth
from blends.navigation import state as st
from blends.navigation.records import Trajectory
from blends.navigation.sensors import ImuData, PositionFixes

__all__ = ["ULogFormatError", "load_ulog", "ULOG_SUFFIX", "PEER_METHOD"]

ULOG_SUFFIX = ".ulg"
PEER_METHOD = "px4"
IMU_TOPICS = ("sensor_combined", "vehicle_imu", "sensor_gyro")
GNSS_TOPICS = ("vehicle_gps_position", "sensor_gps")
ESTIMATE_TOPICS = ("vehicle_global_position", "vehicle_global_position_groundtruth")
_TOPICS = (*IMU_TOPICS, "sensor_accel", *GNSS_TOPICS, *ESTIMATE_TOPICS, "vehicle_attitude",
           "vehicle_local_position", "vehicle_attitude_groundtruth")
_RELATIVE_INVALID = 2147483647  # sensor_combined: accelerometer_timestamp_relative unset
_MIN_3D_FIX = 3
_RTK_FIX_TYPES = {5: 0, 6: 1}  # fix_type -> RTK status (0 float, 1 fixed)
_TRUTH_HEIGHT_TOLERANCE_M = 50.0
_HEADER = b"ULog\x01\x12\x35"


class ULogFormatError(InputFormatError):
    """A ULog file that cannot be read as a flight: ``file`` is the log's name, ``line``
    counts messages of one topic (``unit`` "<topic> message"), ``column`` is the field."""


class _Topic(Table):
    error_class = ULogFormatError


def _scan_messages(raw: bytes) -> int | None:
    """Byte offset of a message cut off by the end of the file, or None if every message
    is whole. Stops quietly at corruption (pyulog reports that itself)."""
    pos, size = 16, len(raw)
    unpack = struct.Struct("<HB").unpack_from
    while pos + 3 <= size:
        msg_size, msg_type = unpack(raw, pos)
        if msg_type == 0 or msg_size == 0:
            return None
        if pos + 3 + msg_size > size:
            return pos
        pos += 3 + msg_size
    return None if pos == size else pos


class _Log:
    """The parsed log: its topics as :class:`Table` objects, with the file's name."""

    def __init__(self, path: Path, report: dict):
        self.path, self.name, self.report = path, path.name, report
        try:
            raw = path.read_bytes()
        except OSError as err:
            raise ULogFormatError(self.name, f"expected a readable file, got "
                                  f"{err.strerror or err}", path=path) from None
        if len(raw) < 16 or not raw.startswith(_HEADER):
            got = "an empty file" if not raw else f"{len(raw)} bytes without the ULog header"
            raise ULogFormatError(self.name, f"expected a ULog file (header 'ULog' 0x01 0x12 "
                                  f"0x35 and 16 bytes), got {got}", path=path)
        cut = _scan_messages(raw)
        if cut is not None:
            report["truncated_at_byte"] = cut
            report["warnings"].append(f"{self.name}: the file ends inside a message (byte "
                                      f"{cut} of {len(raw)}), as a log cut by power loss "
                                      "does; that last message is dropped")
        import io

        from pyulog import ULog
        from pyulog.core import ULogException

        try:
            self.ulog = ULog(io.BytesIO(raw), message_name_filter_list=list(_TOPICS))
        except (ULogException, ValueError, IndexError, KeyError, struct.error,
                UnicodeDecodeError) as err:
            raise ULogFormatError(self.name, f"expected a readable ULog file, got {err}"
                                  + self._cut_note(), path=path) from None
        if self.ulog.file_corruption:
            report["warnings"].append(f"{self.name}: pyulog found corrupt data and skipped "
                                      "it")
        self.topics = {d.name: d for d in self.ulog.data_list if d.multi_id == 0}
        report["topics"] = sorted(self.topics)

    def _cut_note(self) -> str:
        cut = self.report.get("truncated_at_byte")
        return "" if cut is None else f" (the file is truncated at byte {cut})"

    def has(self, topic: str) -> bool:
        return topic in self.topics

    def missing(self, what: str, topics: tuple[str, ...]) -> ULogFormatError:
        return ULogFormatError(self.name, f"expected {what} in topic {' or '.join(topics)}, "
                               f"found none{self._cut_note()} (topics logged: "
                               f"{', '.join(sorted(self.topics)) or 'none'})", path=self.path)

    def table(self, topic: str, fields: dict[str, str]) -> Table:
        """``fields`` maps column names to the topic's fields; "t" is the sample time."""
        data = self.topics[topic].data
        names, columns = [], []
        for name, field in fields.items():
            if field not in data:
                raise ULogFormatError(self.name, f"expected a field {field!r} in topic "
                                      f"{topic}, found none", column=field, path=self.path)
            names.append(name)
            columns.append(np.asarray(data[field], dtype=np.float64))
        table = _Topic(self.name, self.path, tuple(names), np.column_stack(columns),
                       np.arange(len(columns[0])), 1, unit=f"{topic} message", part=topic)
        self.report["rows"][topic] = len(table)
        return table

    def times(self, topic: str) -> str:
        data = self.topics[topic].data
        if "timestamp_sample" in data and np.all(data["timestamp_sample"] > 0):
            return "timestamp_sample"
        return "timestamp"

    def parameter(self, name: str) -> float | None:
        value = self.ulog.initial_parameters.get(name)
        return None if value is None or not math.isfinite(float(value)) else float(value)


def _checked(log: _Log, table: Table, policy: str, limit: float) -> tuple[Table, np.ndarray]:
    table, t = check_times(table, table.col("t") * 1e-6, policy, log.report)
    log.report["gaps"][table.key] = gaps(table, t, limit)
    return table, t


def _xyz(prefix: str) -> dict[str, str]:
    return {f"{prefix}[{k}]": f"{prefix}[{k}]" for k in range(3)}


def _vectors(table: Table, prefix: str) -> np.ndarray:
    return np.column_stack([table.col(f"{prefix}[{k}]") for k in range(3)])


def _load_imu(log: _Log, policy: str, max_gap_s: float) -> ImuData:
    if log.has("sensor_combined"):
        topic = "sensor_combined"
        table = log.table(topic, {"t": "timestamp", **_xyz("gyro_rad"),
                                  **_xyz("accelerometer_m_s2"),
                                  "rel": "accelerometer_timestamp_relative"})
        table = table.take(table.col("rel") != _RELATIVE_INVALID)
        gyro = lambda tb: _vectors(tb, "gyro_rad")  # noqa: E731
        accel = lambda tb: _vectors(tb, "accelerometer_m_s2")  # noqa: E731
    elif log.has("vehicle_imu"):
        topic = "vehicle_imu"
        table = log.table(topic, {"t": log.times(topic), **_xyz("delta_angle"),
                                  **_xyz("delta_velocity"), "delta_angle_dt": "delta_angle_dt",
                                  "delta_velocity_dt": "delta_velocity_dt"})
        for dt in ("delta_angle_dt", "delta_velocity_dt"):
            table.require(dt, table.col(dt) > 0, "a positive dt [us]")
        gyro = lambda tb: _vectors(tb, "delta_angle") / (  # noqa: E731
            tb.col("delta_angle_dt")[:, None] * 1e-6)
        accel = lambda tb: _vectors(tb, "delta_velocity") / (  # noqa: E731
            tb.col("delta_velocity_dt")[:, None] * 1e-6)
    elif log.has("sensor_gyro") and log.has("sensor_accel"):
        topic = "sensor_gyro"
        acc, t_acc = _checked(log, log.table("sensor_accel", {
            "t": log.times("sensor_accel"), "x": "x", "y": "y", "z": "z"}), policy, max_gap_s)
        acc.require_finite()
        table = log.table(topic, {"t": log.times(topic), "x": "x", "y": "y", "z": "z"})
        t_g = table.col("t") * 1e-6
        table = table.take((t_g >= t_acc[0]) & (t_g <= t_acc[-1]))
        gyro = lambda tb: np.column_stack([tb.col(a) for a in "xyz"])  # noqa: E731
        accel = lambda tb: np.column_stack(  # noqa: E731
            [np.interp(tb.col("t") * 1e-6, t_acc, acc.col(a)) for a in "xyz"])
    else:
        raise log.missing("IMU samples", IMU_TOPICS[:2] + ("sensor_gyro with sensor_accel",))
    log.report["imu_source"] = topic
    table.require_finite()
    table, t = check_times(table, table.col("t") * 1e-6, policy, log.report)
    if len(table) < 2:
        raise table.error(f"expected at least 2 IMU samples, got {len(table)}")
    log.report["imu_gaps"] = gaps(table, t, max_gap_s)
    return flight_part(table, lambda: ImuData(t, gyro(table), accel(table)))


def _position_fields(log: _Log, topic: str) -> tuple[dict[str, str], tuple[float, ...]]:
    """Fields and scales (lat, lon, alt) of either layout; the ellipsoidal height where
    the log fills it in."""
    data = log.topics[topic].data
    if "latitude_deg" in data:
        alt = "altitude_ellipsoid_m"
        if alt not in data or not np.any(data[alt]):
            alt = "altitude_msl_m"
        return {"lat": "latitude_deg", "lon": "longitude_deg", "alt": alt}, (1.0, 1.0, 1.0)
    alt = "alt_ellipsoid" if "alt_ellipsoid" in data and np.any(data["alt_ellipsoid"]) \
        else "alt"
    if data.get("lat") is not None and np.issubdtype(data["lat"].dtype, np.integer):
        return {"lat": "lat", "lon": "lon", "alt": alt}, (1e-7, 1e-7, 1e-3)
    return {"lat": "lat", "lon": "lon", "alt": alt}, (1.0, 1.0, 1.0)


def _geodetic(table: Table, scales: tuple[float, ...]) -> tuple[np.ndarray, ...]:
    return tuple(table.col(n) * s for n, s in zip(("lat", "lon", "alt"), scales, strict=True))


def _load_gnss(log: _Log, policy: str, max_fix_gap_s: float
               ) -> tuple[PositionFixes, PositionFixes | None]:
    topic = next((tp for tp in GNSS_TOPICS if log.has(tp)), None)
    if topic is None:
        raise log.missing("GNSS fixes", GNSS_TOPICS)
    log.report["gnss_source"] = topic
    fields, scales = _position_fields(log, topic)
    log.report["gnss_height"] = fields["alt"]
    table = log.table(topic, {"t": log.times(topic), **fields, "eph": "eph", "epv": "epv",
                              "fix_type": "fix_type"})
    table, t = check_times(table, table.col("t") * 1e-6, policy, log.report)
    lat, lon, alt = _geodetic(table, scales)
    fix = table.col("fix_type")
    valid = ((fix >= _MIN_3D_FIX) & ~((lat == 0.0) & (lon == 0.0))
             & (table.col("eph") > 0) & (table.col("epv") > 0))
    valid &= np.isfinite(table.data).all(axis=1)
    kinds, counts = np.unique(fix, return_counts=True)
    log.report["gnss_fix_types"] = {str(int(k)): int(c) for k, c in zip(kinds, counts,
                                                                        strict=True)}
    log.report["gnss_nofix_dropped"] = int(np.count_nonzero(~valid))
    if not np.any(valid):
        raise ULogFormatError(log.name, f"expected at least one valid GNSS fix (fix_type >= "
                              f"3 with eph, epv > 0) in topic {topic}, got none (fix types: "
                              f"{log.report['gnss_fix_types']})", column="fix_type",
                              path=log.path)
    table, t = table.take(valid), t[valid]
    lat, lon, alt = _geodetic(table, scales)
    degrees = _Topic(table.file, table.path, ("lat", "lon"), np.column_stack([lat, lon]),
                     table.rows, 1, unit=table.unit, part=table.part)
    require_lat_lon(degrees, "lat", "lon")
    log.report["gaps"][topic] = gaps(table, t, max_fix_gap_s)
    var = np.column_stack([table.col("eph") ** 2, table.col("eph") ** 2,
                           table.col("epv") ** 2])
    fixes = flight_part(table, lambda: PositionFixes(t, np.radians(lat), np.radians(lon), alt,
                                                     var))
    rtk_mask = np.isin(table.col("fix_type"), list(_RTK_FIX_TYPES))
    log.report["rtk_fixes"] = int(np.count_nonzero(rtk_mask))
    rtk = None
    if np.any(rtk_mask):
        status = np.array([_RTK_FIX_TYPES[int(k)] for k in table.col("fix_type")[rtk_mask]])
        rtk = PositionFixes(t[rtk_mask], np.radians(lat[rtk_mask]), np.radians(lon[rtk_mask]),
                            alt[rtk_mask], var[rtk_mask], status)
    return fixes, rtk


def _interp_columns(t: np.ndarray, t_src: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Linear interpolation per column; NaN outside the source span."""
    out = np.column_stack([np.interp(t, t_src, values[:, k]) for k in range(values.shape[1])])
    out[(t < t_src[0]) | (t > t_src[-1])] = np.nan
    return out


def _quaternions(log: _Log, topic: str, t: np.ndarray, policy: str) -> np.ndarray | None:
    """A topic's q (Hamilton, FRD -> NED) at times ``t``: sign-continuous, interpolated and
    renormalised; NaN outside its span."""
    if not log.has(topic):
        return None
    table = log.table(topic, {"t": log.times(topic), **{f"q{k}": f"q[{k}]" for k in range(4)}})
    table, t_q = check_times(table, table.col("t") * 1e-6, policy, log.report)
    q = table.data[:, 1:5].copy()
    if len(q) < 2:
        return None
    flip = np.concatenate([[False], np.cumsum(np.einsum("ij,ij->i", q[1:], q[:-1]) < 0) % 2
                           == 1])
    q[flip] *= -1.0
    out = _interp_columns(t, t_q, q)
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def _global_track(log: _Log, topic: str, policy: str) -> tuple[Table, np.ndarray, tuple]:
    fields, scales = _position_fields(log, topic)
    table = log.table(topic, {"t": log.times(topic), **fields, "eph": "eph", "epv": "epv"})
    table, t = check_times(table, table.col("t") * 1e-6, policy, log.report)
    lat, lon, alt = _geodetic(table, scales)
    keep = np.isfinite(lat) & np.isfinite(lon) & np.isfinite(alt) & ~((lat == 0) & (lon == 0))
    table, t = table.take(keep), t[keep]
    return table, t, _geodetic(table, scales)


def _load_estimate(log: _Log, policy: str) -> Trajectory | None:
    topic = next((tp for tp in ESTIMATE_TOPICS if log.has(tp)), None)
    if topic is None:
        return None
    table, t, (lat, lon, alt) = _global_track(log, topic, policy)
    if len(table) < 2:
        return None
    log.report["estimate_source"] = topic
    x = np.zeros((t.size, st.NX))  # biases: PX4 keeps its own, not compared here
    x[:, st.LAT], x[:, st.LON], x[:, st.H] = np.radians(lat), np.radians(lon), alt
    x[:, 3:6] = np.nan
    if log.has("vehicle_local_position"):
        vel = log.table("vehicle_local_position", {
            "t": log.times("vehicle_local_position"), "vx": "vx", "vy": "vy", "vz": "vz"})
        vel, t_v = check_times(vel, vel.col("t") * 1e-6, policy, log.report)
        if len(vel) > 1:
            x[:, 3:6] = _interp_columns(t, t_v, vel.data[:, 1:4])
    else:  # the velocity of the track itself
        x[:, 3:6] = np.gradient(earth.geodetic_to_ned(x[:, st.LAT], x[:, st.LON], x[:, st.H],
                                                      (x[0, st.LAT], x[0, st.LON], x[0, st.H])),
                                t, axis=0)
    q = _quaternions(log, "vehicle_attitude", t, policy)
    x[:, st.QUAT] = np.nan if q is None else q
    # Epochs outside the velocity or attitude topics' spans are left out: a trajectory
    # state is whole or absent.
    whole = np.all(np.isfinite(x), axis=1)
    if np.count_nonzero(whole) < 2:
        log.report["warnings"].append(f"{log.name}: {topic} has no epochs with velocity and "
                                      "attitude (vehicle_local_position, vehicle_attitude); "
                                      "the onboard estimate is not shown")
        return None
    table, t, x = table.take(whole), t[whole], x[whole]
    P = np.full((t.size, st.NE, st.NE), np.nan)
    eph, epv = table.col("eph"), table.col("epv")
    for k, sigma in enumerate((eph, eph, epv)):
        P[:, k, k] = np.where(sigma > 0, sigma ** 2, np.nan)  # 0 means "not reported"
    return Trajectory(PEER_METHOD, t, x, P, meta={"source": topic})


def _load_truth(log: _Log, policy: str, ref: tuple, gnss: PositionFixes
                ) -> GroundTruth | None:
    topic = "vehicle_global_position_groundtruth"
    if not (log.has(topic) and log.has("vehicle_attitude_groundtruth")):
        return None
    table, t, (lat, lon, alt) = _global_track(log, topic, policy)
    if len(table) < 2:
        return None
    offset = float(np.median(alt) - np.median(gnss.alt))
    if abs(offset) > _TRUTH_HEIGHT_TOLERANCE_M:
        log.report["warnings"].append(
            f"{log.name}: {topic} is not used as ground truth: its height is {offset:+.1f} m "
            "from the GNSS fixes' (older simulators leave it 0)")
        return None
    q = _quaternions(log, "vehicle_attitude_groundtruth", t, policy)
    inside = np.all(np.isfinite(q), axis=1)
    if np.count_nonzero(inside) < 2:
        return None
    p_ned = earth.geodetic_to_ned(np.radians(lat), np.radians(lon), alt, ref)
    log.report["truth_source"] = topic
    return flight_part(table.take(inside), lambda: GroundTruth(t[inside], p_ned[inside],
                                                               q[inside]))


def _log_parameters(log: _Log) -> dict[str, Any]:
    out: dict[str, Any] = {}
    # Parameters are float32: rounded back to the micrometre and microsecond they were set.
    arm = [log.parameter(f"EKF2_GPS_POS_{a}") for a in "XYZ"]
    if all(v is not None for v in arm):
        out["lever_arm_m"] = tuple(round(v, 6) for v in arm)
    delay = log.parameter("EKF2_GPS_DELAY")
    if delay is not None:
        out["gnss_latency_s"] = round(delay, 3) * 1e-3
    return out


def _new_report(path: Path, policy: str, max_gap_s: float) -> dict[str, Any]:
    return {"log": str(path), "timestamp_policy": policy, "topics": [], "rows": {},
            "timestamps": {}, "timestamp_problems": 0, "timestamp_rows_dropped": 0,
            "gaps": {}, "imu_gaps": {"limit_s": float(max_gap_s), "count": 0,
                                     "max_dt_s": 0.0, "gaps": []},
            "imu_source": None, "gnss_source": None, "gnss_height": None,
            "gnss_fix_types": {}, "gnss_nofix_dropped": 0, "rtk_fixes": 0,
            "estimate_source": None, "truth_source": None, "reference_source": None,
            "log_parameters": {}, "truncated_at_byte": None, "campaign": None,
            "warnings": []}


def load_ulog(path: str | os.PathLike, timestamp_policy: str = "error", *,
              max_gap_s: float = 0.05, max_fix_gap_s: float = 1.0,
              reference_deg: tuple[float, float, float] | None = None,
              report: dict | None = None) -> Flight:
    """Load a PX4 ULog file as a :class:`Flight` (see the module docstring).

    ``timestamp_policy``, ``max_gap_s`` and ``max_fix_gap_s`` act as in
    :func:`blends.data.insane.load_insane`. ``reference_deg`` (lat, lon deg, h m) fixes the
    local frame's origin; by default it is the first valid fix. The load report is
    ``flight.meta["load_report"]`` (or filled into ``report``, also when the load raises).
    Raises :class:`ULogFormatError`, or FileNotFoundError if ``path`` does not exist.
    """
    check_policy(timestamp_policy)
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such ULog file")
    rep = _new_report(path.resolve(), timestamp_policy, max_gap_s)
    if report is not None:
        report.clear()
        report.update(rep)
        rep = report
    log = _Log(path, rep)
    imu = _load_imu(log, timestamp_policy, max_gap_s)
    gnss, rtk = _load_gnss(log, timestamp_policy, max_fix_gap_s)
    if reference_deg is None:
        ref = (float(gnss.lat[0]), float(gnss.lon[0]), float(gnss.alt[0]))
        rep["reference_source"] = "first valid fix"
    else:
        lat0, lon0, h0 = (float(v) for v in reference_deg)
        ref = (math.radians(lat0), math.radians(lon0), h0)
        rep["reference_source"] = "configured"
    estimate = _load_estimate(log, timestamp_policy)
    truth = _load_truth(log, timestamp_policy, ref, gnss)
    params = _log_parameters(log)
    rep["log_parameters"] = dict(params)
    meta = {"load_report": rep, "log_parameters": params,
            "reference_deg": tuple(math.degrees(v) for v in ref[:2]) + (ref[2],),
            "split": None}
    return Flight(name=path.stem, imu=imu, gnss=gnss, ref=ref, rtk=rtk, truth=truth,
                  source=f"ulog:{path.resolve()}", meta=meta,
                  peers={} if estimate is None else {PEER_METHOD: estimate})
