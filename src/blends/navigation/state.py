"""Nominal state layout, error-state indices, and the boxplus/boxminus pair.

See the package docstring for the conventions. Every estimator (feedback, TFS, RTSS,
BLENDS) composes states only through :func:`boxplus` and :func:`boxminus`. States past
the 16 nominal / 15 error navigation states (the GNSS position error of
``filter.gnss_error_state``) are an additive tail: nominal index ``NX + i`` goes with
error index ``NE + i``.
"""

from __future__ import annotations

import numpy as np

from blends.navigation import earth
from blends.navigation.rotation import (
    quat_from_rotvec,
    quat_multiply,
    quat_normalize,
    quat_to_dcm,
    quat_to_rotvec,
)

# Nominal state vector (length NX)
LAT, LON, H = 0, 1, 2
VEL = slice(3, 6)
QUAT = slice(6, 10)
BA = slice(10, 13)
BG = slice(13, 16)
NX = 16

# Error state vector (length NE)
DP = slice(0, 3)
DV = slice(3, 6)
PSI = slice(6, 9)
DBA = slice(9, 12)
DBG = slice(12, 15)
NE = 15
# The optional GNSS position error states (NED m), appended after the navigation states.
GNSS_ERROR = slice(15, 18)
GNSS_ERROR_NOMINAL = slice(16, 19)
NE_GNSS_ERROR = 18
ERROR_STATE_NAMES = (
    "dp_n", "dp_e", "dp_d", "dv_n", "dv_e", "dv_d", "psi_n", "psi_e", "psi_d",
    "dba_x", "dba_y", "dba_z", "dbg_x", "dbg_y", "dbg_z",
)


def make_state(lat, lon, h, v_n, quat, ba=(0.0, 0.0, 0.0), bg=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Assemble a nominal state vector (angles in rad)."""
    x = np.empty(NX)
    x[LAT], x[LON], x[H] = lat, lon, h
    x[VEL] = v_n
    x[QUAT] = quat_normalize(np.asarray(quat, dtype=float))
    x[BA] = ba
    x[BG] = bg
    return x


def dcm_nb(x: np.ndarray) -> np.ndarray:
    """R_nb of (stacked) nominal states."""
    return quat_to_dcm(np.asarray(x)[..., QUAT])


def boxplus(x: np.ndarray, dx: np.ndarray) -> np.ndarray:
    """State ``x`` corrected by error ``dx`` (stacked over leading dimensions).

    Position: NED metres at ``x`` mapped to lat/lon/h with the radii at ``x``.
    Attitude: ``R_nb = Exp(psi) @ R_nb(x)``. Tail states (past 16/15) are additive.
    """
    x = np.asarray(x, dtype=float)
    dx = np.asarray(dx, dtype=float)
    out = np.array(np.broadcast_to(x, np.broadcast_shapes(x.shape, dx.shape[:-1]
                                                          + x.shape[-1:])))
    # Copies: on a 1-D state these would be 0-d views that the updates below change.
    lat, h = out[..., LAT].copy(), out[..., H].copy()
    r_m, r_n = earth.radii(lat)
    out[..., LAT] = lat + dx[..., 0] / (r_m + h)
    out[..., LON] = out[..., LON] + dx[..., 1] / ((r_n + h) * np.cos(lat))
    out[..., H] = h - dx[..., 2]
    out[..., VEL] += dx[..., DV]
    out[..., QUAT] = quat_normalize(quat_multiply(quat_from_rotvec(dx[..., PSI]), out[..., QUAT]))
    out[..., BA] += dx[..., DBA]
    out[..., BG] += dx[..., DBG]
    out[..., NX:] += dx[..., NE:]
    return out


def boxminus(x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """Error ``dx`` with ``boxplus(x2, dx) == x1``; position in NED metres at ``x2``."""
    x1 = np.asarray(x1, dtype=float)
    x2 = np.asarray(x2, dtype=float)
    shape = np.broadcast_shapes(x1.shape, x2.shape)[:-1]
    dx = np.empty(shape + (x2.shape[-1] - 1,))
    lat, h = x2[..., LAT], x2[..., H]
    r_m, r_n = earth.radii(lat)
    dlon = np.angle(np.exp(1j * (x1[..., LON] - x2[..., LON])))
    dx[..., 0] = (x1[..., LAT] - lat) * (r_m + h)
    dx[..., 1] = dlon * (r_n + h) * np.cos(lat)
    dx[..., 2] = -(x1[..., H] - h)
    dx[..., DV] = x1[..., VEL] - x2[..., VEL]
    q2_conj = x2[..., QUAT] * np.array([1.0, -1.0, -1.0, -1.0])
    dx[..., PSI] = quat_to_rotvec(quat_multiply(x1[..., QUAT], q2_conj))
    dx[..., DBA] = x1[..., BA] - x2[..., BA]
    dx[..., DBG] = x1[..., BG] - x2[..., BG]
    dx[..., NE:] = x1[..., NX:] - x2[..., NX:]
    return dx
