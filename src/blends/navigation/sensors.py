"""The sensor streams the filters consume: IMU samples and position fixes.

Float64 in SI and the package conventions (FRD body, NED, angles in rad); times are
seconds on the IMU clock. Each container validates its shapes and values on
construction. The navigation core reads only these; :mod:`blends.data.flight` builds a
whole Flight (with its truth and metadata) on top of them.
"""

from __future__ import annotations

import dataclasses

import numpy as np


class FlightDataError(ValueError):
    """Flight data that violates the model (shape, finiteness, ordering)."""


def as_float_array(name: str, value, shape_tail: tuple[int, ...], n: int | None) -> np.ndarray:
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


def check_increasing_times(name: str, t: np.ndarray) -> None:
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
        t = as_float_array("imu.t", self.t, (), None)
        check_increasing_times("imu.t", t)
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "gyro", as_float_array("imu.gyro", self.gyro, (3,), t.size))
        object.__setattr__(self, "accel", as_float_array("imu.accel", self.accel, (3,), t.size))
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
        t = as_float_array("fixes.t", self.t, (), None)
        check_increasing_times("fixes.t", t)
        object.__setattr__(self, "t", t)
        for name in ("lat", "lon", "alt"):
            object.__setattr__(self, name, as_float_array(f"fixes.{name}", getattr(self, name), (),
                                                     t.size))
        var = as_float_array("fixes.var_ned", self.var_ned, (3,), t.size)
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
