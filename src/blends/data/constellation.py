"""Satellite geometry of a conventional GNSS fix, for the simulator's revealing errors.

A receiver's single-point fix is the weighted least-squares solution of the pseudoranges
of the satellites it tracks, for position and receiver clock. A range bias ``beta`` of
each satellite (ephemeris and clock, ionosphere and troposphere residuals, multipath)
therefore moves the fix by ``G beta`` with

    G = (H^T W H)^-1 H^T W,   H_k = [-u_k^T, 1]

(``u_k`` the NED unit line of sight to satellite k, the 1 the clock column, ``W`` the
receiver's elevation weights). A bias common to all satellites goes into the clock and
leaves the position alone. When a satellite is lost (antenna tilted away from it, a
terrain feature in the line of sight) or reacquired, ``G`` changes and the error steps;
the receiver's reported accuracy is UERE x HDOP / VDOP of the set it uses at the moment.
"""

from __future__ import annotations

import numpy as np

# Ionospheric obliquity: Earth radius over the radius of the thin-shell layer (350 km)
_R_SHELL = 6371.0 / (6371.0 + 350.0)


def draw_constellation(n: int, mask_deg: float, rng: np.random.Generator):
    """Azimuth and elevation [rad] of ``n`` satellites above the elevation mask: azimuth
    uniform, sin(elevation) uniform (satellites spread evenly over the visible sky)."""
    az = rng.uniform(0.0, 2.0 * np.pi, n)
    s0 = np.sin(np.radians(mask_deg))
    el = np.arcsin(rng.uniform(s0, 1.0, n))
    return az, el


def line_of_sight(az: np.ndarray, el: np.ndarray) -> np.ndarray:
    """(n, 3) NED unit vectors from the receiver towards the satellites."""
    return np.column_stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), -np.sin(el)])


def elevation_weights(el: np.ndarray) -> np.ndarray:
    """The usual receiver weights, range sigma proportional to 1 / sin(elevation)
    (normalized to 1 at the zenith, so that the weighted DOPs are dimensionless)."""
    return np.sin(el) ** 2


def fix_geometry(los: np.ndarray, weights: np.ndarray, used: np.ndarray):
    """Least-squares geometry of fixes from the satellites ``used``.

    ``los`` (K, 3) lines of sight, ``weights`` (K,), ``used`` (N, K) booleans, one row per
    epoch. Returns (G (N, 3, K): position rows of (H^T W H)^-1 H^T W, zero in the columns
    of unused satellites; DOP (N, 3): sqrt of the N, E, D diagonal of (H^T W H)^-1).
    Epochs with fewer than four satellites have no fix: G and DOP are NaN there.
    """
    used = np.asarray(used, dtype=bool)
    h = np.column_stack([-los, np.ones(los.shape[0])])  # (K, 4)
    w = used * weights[None, :]  # (N, K)
    normal = np.einsum("nk,ki,kj->nij", w, h, h)
    ok = used.sum(axis=1) >= 4
    q = np.full(normal.shape, np.nan)
    q[ok] = np.linalg.inv(normal[ok])
    g = np.einsum("nij,kj,nk->nik", q, h, w)[:, :3, :]
    dop = np.sqrt(np.diagonal(q, axis1=1, axis2=2)[:, :3])
    return g, dop


def ionosphere_obliquity(el: np.ndarray) -> np.ndarray:
    """Thin-shell mapping of a vertical ionospheric delay to the slant (1 at the zenith,
    about 3 at the horizon)."""
    return 1.0 / np.sqrt(1.0 - (_R_SHELL * np.cos(el)) ** 2)


def antenna_elevation(los: np.ndarray, dcm_nb: np.ndarray) -> np.ndarray:
    """(N, K) elevation [rad] of each satellite above the antenna's plane, the antenna
    looking along body -z (up on a level vehicle)."""
    up = -dcm_nb[:, :, 2]  # body -z in NED
    return np.arcsin(np.clip(np.einsum("ni,ki->nk", up, los), -1.0, 1.0))


def terrain_blocked(ned: np.ndarray, height_above_ground: np.ndarray, los: np.ndarray,
                    sites_ne: np.ndarray, radius_m: float, height_m: float) -> np.ndarray:
    """(N, K) True where a terrain feature blocks the line of sight.

    Each feature is a vertical cylinder of ``radius_m`` and ``height_m`` above the ground
    at ``sites_ne`` (north, east). The ray from the antenna at ``ned`` (N, 3), itself
    ``height_above_ground`` (N,) up, towards satellite k passes the feature's axis at the
    horizontal distance ``s`` along its azimuth; it is blocked when it passes within the
    radius while still below the top there.
    """
    n, k = ned.shape[0], los.shape[0]
    blocked = np.zeros((n, k), dtype=bool)
    if sites_ne.size == 0:
        return blocked
    horiz = los[:, :2] / np.linalg.norm(los[:, :2], axis=1, keepdims=True)  # (K, 2)
    tan_el = -los[:, 2] / np.linalg.norm(los[:, :2], axis=1)
    for site in sites_ne:
        d = site[None, :] - ned[:, :2]  # (N, 2) antenna to feature
        along = d @ horiz.T  # (N, K)
        across = np.abs(d[:, :1] * horiz[None, :, 1] - d[:, 1:2] * horiz[None, :, 0])
        ray_up = height_above_ground[:, None] + np.maximum(along, 0.0) * tan_el[None, :]
        blocked |= (along > 0.0) & (across < radius_m) & (ray_up < height_m)
    return blocked


def tracked(t: np.ndarray, visible: np.ndarray, reacquire_s: float) -> np.ndarray:
    """(N, K) satellites in the fix: visible, and visible without a break for at least
    ``reacquire_s`` since they were last lost (a receiver needs time to reacquire the
    signal and to let it into the solution). Satellites visible from the first epoch
    count as tracked already."""
    lost_at = np.full(visible.shape[1], -np.inf)
    out = np.zeros_like(visible, dtype=bool)
    for i in range(t.size):
        lost_at = np.where(visible[i], lost_at, t[i])
        out[i] = visible[i] & (t[i] - lost_at >= reacquire_s)
    return out


__all__ = ["draw_constellation", "line_of_sight", "elevation_weights", "fix_geometry",
           "ionosphere_obliquity", "antenna_elevation", "terrain_blocked", "tracked"]
