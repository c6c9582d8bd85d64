"""Measurement models behind one small protocol.

A model gives, at a nominal state, the measurement residual ``z`` (measured minus
predicted) and its Jacobian ``H`` with respect to the error states, so that
``z ~ H dx + noise``. The filter engine sees only (z, H, R); the compiled kernel calls
the numba function of each model directly.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from blends.kernels import kernel
from blends.navigation.mechanization import quat_to_dcm1, radii1, skew3


class MeasurementModel(Protocol):
    dim: int

    def residual(self, x: np.ndarray, measurement: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(z, H): measured minus predicted, and d(z)/d(dx) with sign so z = H dx."""
        ...


@kernel
def gnss_position_residual(x, lever_b, lat, lon, h, n_error=15):
    """Antenna position residual in NED metres at the nominal state x, and its H (3 x n).

    z = p_gnss - (p_ins + R_nb l_b); with R_true = Exp(psi) R_nb the antenna moves by
    psi x (R_nb l_b) = -[(R_nb l_b) x] psi, hence the attitude column of H. With the
    GNSS error states (n_error = 18, nominal x[16:19] in NED m) the fix is
    p + R_nb l_b + b + v: z also subtracts the nominal b and H holds I in columns 15-17.
    """
    r_m, r_n = radii1(x[0])
    dcm = quat_to_dcm1(x[6:10])
    lever_n = np.zeros(3)  # written out: numba's matmul goes through scipy's BLAS
    for i in range(3):
        for j in range(3):
            lever_n[i] += dcm[i, j] * lever_b[j]
    z = np.empty(3)
    z[0] = (lat - x[0]) * (r_m + x[2]) - lever_n[0]
    z[1] = (lon - x[1]) * (r_n + x[2]) * np.cos(x[0]) - lever_n[1]
    z[2] = -(h - x[2]) - lever_n[2]
    H = np.zeros((3, n_error))
    H[0, 0] = 1.0
    H[1, 1] = 1.0
    H[2, 2] = 1.0
    H[:, 6:9] = -skew3(lever_n)
    if n_error > 15:
        for j in range(3):
            z[j] -= x[16 + j]
            H[j, 15 + j] = 1.0
    return z, H


class GnssPosition:
    """GNSS antenna position fix (lat, lon, h) with the antenna lever arm in body FRD; on a
    nominal state with the GNSS error tail (19 values) the fix includes that error."""

    dim = 3

    def __init__(self, lever_arm_m=(0.0, 0.0, 0.0)):
        self.lever_b = np.asarray(lever_arm_m, dtype=float)

    def residual(self, x, measurement):
        lat, lon, h = (float(v) for v in measurement)
        x = np.asarray(x, dtype=float)
        return gnss_position_residual(x, self.lever_b, lat, lon, h, x.size - 1)
