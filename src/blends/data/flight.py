"""The Flight data model: one run's IMU samples, GNSS fixes, RTK fixes and ground truth.

All arrays are float64 in SI and the package conventions (FRD body, NED, rad); times are
seconds on the IMU clock exactly as the source gives them (absolute Unix time for INSANE).
Every container validates its shapes and values on construction, so a Flight that exists
is usable.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np


class FlightDataError(ValueError):
    """Flight data that violates the model (shape, finiteness, ordering)."""


def _as_array(name: str, value, shape_tail: tuple[int, ...], n: int | None) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != 1 + len(shape_tail) or arr.shape[1:] != shape_tail:
        raise FlightDataError(f"{name}: expected shape (N, {', '.join(map(str, shape_tail))})"
                              f" but got {arr.shape}" if shape_tail else
                              f"{name}: expected a 1-D array but got shape {arr.shape}")
    if n is not None and arr.shape[0] != n:
        raise FlightDataError(f"{name}: expected {n} rows to match the times, got {arr.shape[0]}")
    if not np.all(np.isfinite(arr)):
        bad = int(np.argwhere(~np.isfinite(arr.reshape(arr.shape[0], -1)))[0, 0])
        raise FlightDataError(f"{name}: non-finite value at row {bad}")
    return arr


def _check_times(name: str, t: np.ndarray) -> None:
    if t.size and np.any(np.diff(t) <= 0.0):
        i = int(np.argwhere(np.diff(t) <= 0.0)[0, 0])
        raise FlightDataError(
            f"{name}: times must increase strictly; row {i + 1} has t={t[i + 1]!r} after "
            f"t={t[i]!r}"
        )


@dataclasses.dataclass(frozen=True)
class ImuData:
    """IMU samples: angular rate [rad/s] and specific force [m/s^2] in body FRD."""

    t: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray

    def __post_init__(self):
        t = _as_array("imu.t", self.t, (), None)
        _check_times("imu.t", t)
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "gyro", _as_array("imu.gyro", self.gyro, (3,), t.size))
        object.__setattr__(self, "accel", _as_array("imu.accel", self.accel, (3,), t.size))
        if t.size < 2:
            raise FlightDataError("imu: at least two samples are needed")

    def __len__(self) -> int:
        return self.t.size


@dataclasses.dataclass(frozen=True)
class PositionFixes:
    """Geodetic position fixes (GNSS or RTK) with reported NED variances [m^2]."""

    t: np.ndarray
    lat: np.ndarray  # rad
    lon: np.ndarray  # rad
    alt: np.ndarray  # m above the ellipsoid
    var_ned: np.ndarray  # (N, 3) reported variances [m^2]
    status: np.ndarray | None = None  # receiver status per fix (RTK: 1 fixed, 0 float, -1 none)

    def __post_init__(self):
        t = _as_array("fixes.t", self.t, (), None)
        _check_times("fixes.t", t)
        object.__setattr__(self, "t", t)
        for name in ("lat", "lon", "alt"):
            object.__setattr__(self, name, _as_array(f"fixes.{name}", getattr(self, name), (),
                                                     t.size))
        var = _as_array("fixes.var_ned", self.var_ned, (3,), t.size)
        if np.any(var <= 0.0):
            raise FlightDataError("fixes.var_ned: variances must be positive")
        object.__setattr__(self, "var_ned", var)
        if np.any(np.abs(self.lat) > np.pi / 2):
            raise FlightDataError("fixes.lat: latitude outside [-90, 90] deg (expected rad)")
        if self.status is not None:
            object.__setattr__(self, "status", np.asarray(self.status, dtype=np.int64))

    def __len__(self) -> int:
        return self.t.size

    def select(self, mask: np.ndarray) -> PositionFixes:
        mask = np.asarray(mask, dtype=bool)
        return PositionFixes(self.t[mask], self.lat[mask], self.lon[mask], self.alt[mask],
                             self.var_ned[mask],
                             None if self.status is None else self.status[mask])


@dataclasses.dataclass(frozen=True)
class GroundTruth:
    """Reference poses of the IMU point: local NED position about the reference, R_nb."""

    t: np.ndarray
    p_ned: np.ndarray  # (N, 3) m about Flight.ref
    q_nb: np.ndarray  # (N, 4) Hamilton scalar first, FRD body to NED
    v_ned: np.ndarray | None = None  # (N, 3) m/s where the source has it (simulation)

    def __post_init__(self):
        t = _as_array("truth.t", self.t, (), None)
        _check_times("truth.t", t)
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "p_ned", _as_array("truth.p_ned", self.p_ned, (3,), t.size))
        q = _as_array("truth.q_nb", self.q_nb, (4,), t.size)
        norms = np.linalg.norm(q, axis=1)
        if np.any(np.abs(norms - 1.0) > 1e-3):
            raise FlightDataError("truth.q_nb: quaternions must have unit norm")
        object.__setattr__(self, "q_nb", q / norms[:, None])
        if self.v_ned is not None:
            object.__setattr__(self, "v_ned", _as_array("truth.v_ned", self.v_ned, (3,),
                                                        t.size))

    def __len__(self) -> int:
        return self.t.size


@dataclasses.dataclass(frozen=True)
class Flight:
    """One run. ``ref`` is the local-frame origin (lat, lon in rad, h in m)."""

    name: str
    imu: ImuData
    gnss: PositionFixes
    ref: tuple[float, float, float]
    rtk: PositionFixes | None = None
    truth: GroundTruth | None = None
    zone: int | None = None
    source: str = ""
    meta: dict[str, Any] = dataclasses.field(default_factory=dict)
    # The file each stream came from ("imu", "gnss", "rtk", "truth"), for messages.
    files: dict[str, str] = dataclasses.field(default_factory=dict)
    # Trajectories the source itself carries (a ULog's onboard estimate as "px4"), shown
    # beside ours; navigation.records.Trajectory objects keyed by method name.
    peers: dict[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        ref = tuple(float(v) for v in self.ref)
        if len(ref) != 3 or not all(np.isfinite(ref)) or abs(ref[0]) > np.pi / 2:
            raise FlightDataError(f"{self.name}: ref must be finite (lat, lon, h) in rad, m")
        object.__setattr__(self, "ref", ref)
        if len(self.gnss) == 0:
            raise FlightDataError(f"{self.name}: no usable GNSS fixes")

    @property
    def t0(self) -> float:
        return float(self.imu.t[0])

    @property
    def duration_s(self) -> float:
        return float(self.imu.t[-1] - self.imu.t[0])
