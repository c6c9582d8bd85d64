"""WGS-84 model values and geodetic conversions against pymap3d."""

import numpy as np
import pymap3d
import pytest

from blends.navigation import earth


def test_radii_and_gravity_at_equator_and_pole():
    r_m, r_n = earth.radii(0.0)
    assert r_n == pytest.approx(earth.A)
    assert r_m == pytest.approx(earth.A * (1 - earth.E2))
    r_m_p, r_n_p = earth.radii(np.pi / 2)
    assert r_m_p == pytest.approx(r_n_p)  # the ellipsoid is round at the pole
    assert r_n_p == pytest.approx(earth.A**2 / earth.B)
    assert earth.normal_gravity(0.0, 0.0) == pytest.approx(9.7803253359, abs=1e-9)
    assert earth.normal_gravity(np.pi / 2, 0.0) == pytest.approx(9.8321849378, abs=1e-9)
    # Free-air gradient about -3.086e-6 s^-2.
    grad = (earth.normal_gravity(0.5, 100.0) - earth.normal_gravity(0.5, 0.0)) / 100.0
    assert grad == pytest.approx(-3.086e-6, rel=5e-3)


def test_rates():
    np.testing.assert_allclose(earth.earth_rate_n(0.0), [earth.OMEGA_IE, 0, 0])
    np.testing.assert_allclose(earth.earth_rate_n(np.pi / 2), [0, 0, -earth.OMEGA_IE], atol=1e-20)
    lat = 0.3
    r_m, r_n = earth.radii(lat)
    w = earth.transport_rate_n(lat, 100.0, np.array([10.0, 5.0, 0.0]))
    np.testing.assert_allclose(w, [5 / (r_n + 100), -10 / (r_m + 100),
                                   -5 * np.tan(lat) / (r_n + 100)])


@pytest.mark.parametrize("lat_deg,lon_deg,h", [(30.6, 34.87, 526.6), (-89.9, -170.0, -50.0),
                                               (0.0, 0.0, 0.0), (61.2, 179.9, 8000.0)])
def test_geodetic_round_trips_against_pymap3d(lat_deg, lon_deg, h):
    lat, lon = np.radians(lat_deg), np.radians(lon_deg)
    xyz = earth.geodetic_to_ecef(lat, lon, h)
    np.testing.assert_allclose(xyz, pymap3d.geodetic2ecef(lat_deg, lon_deg, h), atol=1e-6)
    back = earth.ecef_to_geodetic(xyz)
    assert np.degrees(back[0]) == pytest.approx(lat_deg, abs=1e-10)
    assert np.degrees(back[1]) == pytest.approx(lon_deg, abs=1e-10)
    assert back[2] == pytest.approx(h, abs=1e-3)
    ref = (lat + 0.001, lon - 0.002, h + 30.0)
    ned = earth.geodetic_to_ned(lat, lon, h, ref)
    expect = pymap3d.geodetic2ned(lat_deg, lon_deg, h, *np.degrees(ref[:2]), ref[2])
    np.testing.assert_allclose(ned, expect, atol=1e-3)
    enu = earth.geodetic_to_enu(lat, lon, h, ref)
    np.testing.assert_allclose(enu, [ned[1], ned[0], -ned[2]], atol=1e-12)
    lat2, lon2, h2 = earth.ned_to_geodetic(ned, ref)
    np.testing.assert_allclose([lat2, lon2], [lat, lon], atol=1e-12)
    assert h2 == pytest.approx(h, abs=1e-6)
