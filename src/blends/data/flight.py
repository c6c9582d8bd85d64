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

from blends.navigation.sensors import (
    FlightDataError,
    ImuData,
    PositionFixes,
    as_float_array,
    check_increasing_times,
)


@dataclasses.dataclass(frozen=True)
class GroundTruth:
    """Reference poses of the IMU point: local NED position about the reference, R_nb."""

    t: np.ndarray
    p_ned: np.ndarray  # (N, 3) m about Flight.ref
    q_nb: np.ndarray  # (N, 4) Hamilton scalar first, FRD body to NED
    v_ned: np.ndarray | None = None  # (N, 3) m/s where the source has it (simulation)

    def __post_init__(self):
        t = as_float_array("truth.t", self.t, (), None)
        check_increasing_times("truth.t", t)
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "p_ned", as_float_array("truth.p_ned", self.p_ned, (3,), t.size))
        q = as_float_array("truth.q_nb", self.q_nb, (4,), t.size)
        norms = np.linalg.norm(q, axis=1)
        if np.any(np.abs(norms - 1.0) > 1e-3):
            raise FlightDataError("truth.q_nb: quaternions must have unit norm")
        object.__setattr__(self, "q_nb", q / norms[:, None])
        if self.v_ned is not None:
            object.__setattr__(self, "v_ned", as_float_array("truth.v_ned", self.v_ned, (3,),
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
