"""WGS-84 Earth model: radii, rates, normal gravity and coordinate conversions.

Angles in rad unless a name ends in ``_deg``. Local frames (NED, ENU) are tangent planes
about a reference point given as (lat, lon, h) in rad and m.
"""

from __future__ import annotations

import numpy as np

A = 6378137.0  # semi-major axis [m]
F = 1.0 / 298.257223563  # flattening
B = A * (1.0 - F)  # semi-minor axis [m]
E2 = F * (2.0 - F)  # first eccentricity squared
OMEGA_IE = 7.292115e-5  # Earth rotation rate [rad/s]
GM = 3.986004418e14  # gravitational constant [m^3/s^2]
GAMMA_E = 9.7803253359  # normal gravity at the equator [m/s^2]
GAMMA_P = 9.8321849378  # normal gravity at the poles [m/s^2]
_K_SOMIGLIANA = (B * GAMMA_P - A * GAMMA_E) / (A * GAMMA_E)
_M = OMEGA_IE**2 * A**2 * B / GM


def radii(lat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Meridian (north) and transverse (east) radii of curvature R_M, R_N [m]."""
    s2 = np.sin(lat) ** 2
    w = np.sqrt(1.0 - E2 * s2)
    r_n = A / w
    r_m = A * (1.0 - E2) / w**3
    return r_m, r_n


def earth_rate_n(lat: np.ndarray) -> np.ndarray:
    """Earth rate in NED, omega_ie^n."""
    lat = np.asarray(lat, dtype=float)
    return np.stack([OMEGA_IE * np.cos(lat), np.zeros_like(lat), -OMEGA_IE * np.sin(lat)], -1)


def transport_rate_n(lat: np.ndarray, h: np.ndarray, v_n: np.ndarray) -> np.ndarray:
    """Transport rate omega_en^n of the NED frame moving over the ellipsoid."""
    r_m, r_n = radii(lat)
    v = np.asarray(v_n, dtype=float)
    return np.stack(
        [
            v[..., 1] / (r_n + h),
            -v[..., 0] / (r_m + h),
            -v[..., 1] * np.tan(lat) / (r_n + h),
        ],
        -1,
    )


def normal_gravity(lat: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Magnitude of normal gravity [m/s^2]: Somigliana on the ellipsoid, second-order in h."""
    s2 = np.sin(lat) ** 2
    g0 = GAMMA_E * (1.0 + _K_SOMIGLIANA * s2) / np.sqrt(1.0 - E2 * s2)
    return g0 * (1.0 - 2.0 / A * (1.0 + F + _M - 2.0 * F * s2) * h + 3.0 / A**2 * h**2)


def gravity_n(lat: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Normal gravity vector in NED (down component only; deflection neglected)."""
    g = np.asarray(normal_gravity(lat, h), dtype=float)
    z = np.zeros_like(g)
    return np.stack([z, z, g], -1)


def geodetic_to_ecef(lat: np.ndarray, lon: np.ndarray, h: np.ndarray) -> np.ndarray:
    _, r_n = radii(lat)
    cl = np.cos(lat)
    return np.stack(
        [(r_n + h) * cl * np.cos(lon), (r_n + h) * cl * np.sin(lon),
         (r_n * (1.0 - E2) + h) * np.sin(lat)],
        -1,
    )


def ecef_to_geodetic(xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Geodetic lat, lon [rad], h [m] from ECEF, by Bowring's start and Newton refinement."""
    xyz = np.asarray(xyz, dtype=float)
    x, y, z = xyz[..., 0], xyz[..., 1], xyz[..., 2]
    lon = np.arctan2(y, x)
    p = np.hypot(x, y)
    ep2 = E2 / (1.0 - E2)
    theta = np.arctan2(z * A, p * B)
    lat = np.arctan2(z + ep2 * B * np.sin(theta) ** 3, p - E2 * A * np.cos(theta) ** 3)
    for _ in range(3):
        _, r_n = radii(lat)
        h = np.where(
            np.abs(np.cos(lat)) > 1e-10,
            p / np.where(np.abs(np.cos(lat)) > 1e-10, np.cos(lat), 1.0) - r_n,
            np.abs(z) - B,
        )
        lat = np.arctan2(z, p * (1.0 - E2 * r_n / (r_n + h)))
    _, r_n = radii(lat)
    # Height from the formula that is well conditioned at every latitude.
    h = p * np.cos(lat) + z * np.sin(lat) - A**2 / r_n
    return lat, lon, h


def dcm_ecef_to_ned(lat: np.ndarray, lon: np.ndarray) -> np.ndarray:
    """R_ne: rotates ECEF vectors into the NED frame at (lat, lon)."""
    sl, cl = np.sin(lat), np.cos(lat)
    so, co = np.sin(lon), np.cos(lon)
    lat = np.asarray(lat, dtype=float)
    out = np.empty(np.broadcast(lat, lon).shape + (3, 3))
    out[..., 0, 0] = -sl * co
    out[..., 0, 1] = -sl * so
    out[..., 0, 2] = cl
    out[..., 1, 0] = -so
    out[..., 1, 1] = co
    out[..., 1, 2] = 0.0
    out[..., 2, 0] = -cl * co
    out[..., 2, 1] = -cl * so
    out[..., 2, 2] = -sl
    return out


def geodetic_to_ned(lat, lon, h, ref) -> np.ndarray:
    """Local NED coordinates [m] about ``ref = (lat0, lon0, h0)`` (rad, rad, m)."""
    lat0, lon0, h0 = ref
    d = geodetic_to_ecef(lat, lon, h) - geodetic_to_ecef(lat0, lon0, h0)
    return np.einsum("ij,...j->...i", dcm_ecef_to_ned(lat0, lon0), d)


def ned_to_geodetic(ned, ref) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    lat0, lon0, h0 = ref
    d = np.einsum("ji,...j->...i", dcm_ecef_to_ned(lat0, lon0), np.asarray(ned, dtype=float))
    return ecef_to_geodetic(geodetic_to_ecef(lat0, lon0, h0) + d)


def ned_to_enu(p: np.ndarray) -> np.ndarray:
    """Swap (N, E, D) <-> (E, N, U); the map is its own inverse."""
    p = np.asarray(p, dtype=float)
    return np.stack([p[..., 1], p[..., 0], -p[..., 2]], -1)


enu_to_ned = ned_to_enu


def geodetic_to_enu(lat, lon, h, ref) -> np.ndarray:
    return ned_to_enu(geodetic_to_ned(lat, lon, h, ref))


def enu_to_geodetic(enu, ref):
    return ned_to_geodetic(enu_to_ned(enu), ref)
