"""The WGS84 Earth model (starfusion.earth): geodesy, local frames, normal gravity, Earth rate.

Authorities: the WGS84 defining and derived values (NIMA TR8350.2), the closed-form
normal gravity evaluated with 40-digit decimals, Somigliana with the height series,
and astropy's independent geodetic conversion (ERFA's gd2gc / gc2gd).
"""

from __future__ import annotations

import math
from decimal import Decimal, getcontext

import numpy as np
import pytest

from starfusion import earth, reduction

ARCSEC = math.pi / (180.0 * 3600.0)


def test_wgs84_constants_agree_with_reduction():
    assert earth.WGS84_A_M == reduction.WGS84_A_M
    assert earth.WGS84_F == reduction.WGS84_F
    m, n = reduction.radii_of_curvature_m(np.array([0.0, 37.0, 90.0]))
    assert np.allclose(earth.meridian_radius_m([0.0, 37.0, 90.0]), m, rtol=1e-15)
    assert np.allclose(earth.prime_vertical_radius_m([0.0, 37.0, 90.0]), n, rtol=1e-15)
    b = earth.WGS84_B_M
    assert earth.meridian_radius_m(0.0) == pytest.approx(earth.WGS84_A_M * (1 - earth.WGS84_E2), rel=1e-15)
    assert earth.prime_vertical_radius_m(90.0) == pytest.approx(earth.WGS84_A_M**2 / b, rel=1e-15)


def test_geodetic_round_trip_below_a_millimetre():
    rng = np.random.default_rng(7)
    n = 200_000
    lat = np.degrees(np.arcsin(rng.uniform(-1, 1, n)))
    lat[:4] = [90.0, -90.0, 0.0, 89.9999999]
    lon = rng.uniform(-180, 180, n)
    h = rng.uniform(-10_000.0, 1_000_000.0, n)
    r = earth.ecef_from_geodetic(lat, lon, h)
    lat2, lon2, h2 = earth.geodetic_from_ecef(r)
    r2 = earth.ecef_from_geodetic(lat2, lon2, h2)
    assert np.max(np.linalg.norm(r2 - r, axis=-1)) < 1e-6  # metres (1e-3 mm)
    assert np.max(np.abs(h2 - h)) < 1e-6
    assert np.allclose(earth.ecef_from_geodetic(0.0, 0.0, 0.0), [earth.WGS84_A_M, 0.0, 0.0], atol=1e-9)
    assert np.allclose(earth.ecef_from_geodetic(90.0, 0.0, 0.0), [0.0, 0.0, earth.WGS84_B_M], atol=1e-9)
    assert np.all((lon2 >= -180.0) & (lon2 < 180.0))


def test_local_frames_are_rotations_with_up_along_the_normal():
    lat, lon = np.array([0.0, 48.1, -33.9, 89.0]), np.array([0.0, 11.6, 151.2, -70.0])
    for rot in (earth.ecef_R_enu(lat, lon), earth.ecef_R_ned(lat, lon)):
        assert np.allclose(np.swapaxes(rot, -1, -2) @ rot, np.eye(3), atol=1e-15)
        assert np.allclose(np.linalg.det(rot), 1.0)
    enu = earth.ecef_R_enu(lat, lon)
    ned = earth.ecef_R_ned(lat, lon)
    assert np.allclose(ned[..., 0], enu[..., 1]) and np.allclose(ned[..., 2], -enu[..., 2])
    # Up = direction in which the height grows.
    r0 = earth.ecef_from_geodetic(lat, lon, 100.0)
    _, _, h = earth.geodetic_from_ecef(r0 + enu[..., 2])
    assert np.allclose(h, 101.0, atol=1e-9)


def _exact_gamma_decimal():
    """Normal gravity at equator and pole, closed form (TR8350.2 eq. 3-13/3-14) in 40 digits."""
    getcontext().prec = 40

    def atan(x):
        s, t, n = Decimal(0), x, 0
        while abs(t) > Decimal("1e-45"):
            s += t / (2 * n + 1) * (1 if n % 2 == 0 else -1)
            t *= x * x
            n += 1
        return s

    a, f = Decimal(6378137), 1 / Decimal("298.257223563")
    gm, w = Decimal("3.986004418e14"), Decimal("7.292115e-5")
    b = a * (1 - f)
    e = (a * a - b * b).sqrt()
    m = w * w * a * a * b / gm
    q0 = ((1 + 3 * b * b / e**2) * atan(e / b) - 3 * b / e) / 2
    q0p = 3 * (1 + b * b / e**2) * (1 - b / e * atan(e / b)) - 1
    ga = gm / (a * b) * (1 - m - m * (e / b) * q0p / (6 * q0))
    gb = gm / (a * a) * (1 + m * (e / b) * q0p / (3 * q0))
    return float(ga), float(gb)


def test_normal_gravity_matches_wgs84_defining_values():
    g_eq = np.linalg.norm(earth.normal_gravity_ecef_m_s2(earth.ecef_from_geodetic(0.0, 25.0, 0.0)))
    g_np = np.linalg.norm(earth.normal_gravity_ecef_m_s2(earth.ecef_from_geodetic(90.0, 0.0, 0.0)))
    g_sp = np.linalg.norm(earth.normal_gravity_ecef_m_s2(earth.ecef_from_geodetic(-90.0, 0.0, 0.0)))
    # Published values have 10 decimals (the polar one truncated, not rounded).
    assert abs(g_eq - 9.7803253359) < 1e-10
    assert abs(g_np - 9.8321849378) < 1e-10 and abs(g_sp - g_np) < 1e-13
    ga, gb = _exact_gamma_decimal()
    assert abs(g_eq - ga) < 1e-13 and abs(g_np - gb) < 1e-13


def test_normal_gravity_is_the_gradient_of_the_potential():
    lat = np.array([0.0, 30.0, 60.0, 89.0, -45.0])
    for h_m in (0.0, 3000.0, 400_000.0):
        r = earth.ecef_from_geodetic(lat, 17.0, h_m)
        step = 10.0
        fd = np.stack(
            [
                (earth.normal_potential_m2_s2(r + step * e) - earth.normal_potential_m2_s2(r - step * e)) / (2 * step)
                for e in np.eye(3)
            ],
            axis=-1,
        )
        assert np.max(np.abs(fd - earth.normal_gravity_ecef_m_s2(r))) < 5e-9
    # The ellipsoid is an equipotential surface, U0 = 62636851.7146 m^2/s^2 (TR8350.2 table 3.4).
    u_surface = earth.normal_potential_m2_s2(earth.ecef_from_geodetic(np.linspace(-90, 90, 19), 33.0, 0.0))
    assert np.ptp(u_surface) < 1e-6
    assert np.all(np.abs(u_surface - 62636851.7146) < 1e-4)


def test_normal_gravity_agrees_with_somigliana_and_the_normal():
    lat = np.linspace(-90.0, 90.0, 37)
    lon = np.linspace(-180.0, 170.0, 37)
    g0 = earth.normal_gravity_ecef_m_s2(earth.ecef_from_geodetic(lat, lon, 0.0))
    assert np.allclose(np.linalg.norm(g0, axis=-1), earth.normal_gravity_somigliana_m_s2(lat), rtol=0, atol=1e-10)
    up = earth.ecef_R_enu(lat, lon)[..., 2]
    assert np.max(np.linalg.norm(np.cross(-g0 / np.linalg.norm(g0, axis=-1, keepdims=True), up), axis=-1)) < 1e-12
    for h_m in (1000.0, 3000.0, 10_000.0):
        g = earth.normal_gravity_ecef_m_s2(earth.ecef_from_geodetic(lat, lon, h_m))
        assert np.max(np.abs(np.linalg.norm(g, axis=-1) - earth.normal_gravity_somigliana_m_s2(lat, h_m))) < 1e-6
    # Curvature of the normal plumb line: ~0.17" per km x sin(2 lat) (Heiskanen & Moritz 5-34).
    r = earth.ecef_from_geodetic(45.0, 0.0, 10_000.0)
    g_enu = earth.ecef_R_enu(45.0, 0.0).T @ earth.normal_gravity_ecef_m_s2(r)
    tilt_arcsec = math.atan2(-g_enu[1], -g_enu[2]) / ARCSEC
    assert tilt_arcsec == pytest.approx(1.7, rel=0.03)


def test_gravitation_is_gravity_without_centrifugal():
    r = earth.ecef_from_geodetic([10.0, 50.0], [20.0, -100.0], [0.0, 2000.0])
    w = earth.EARTH_RATE_ECEF_RAD_S
    g = earth.normal_gravity_ecef_m_s2(r)
    gam = earth.normal_gravitation_ecef_m_s2(r)
    assert np.allclose(g, gam - np.cross(w, np.cross(w, r)), atol=1e-14)
    model = earth.GravityModel()
    assert np.array_equal(model.gravity_ecef_m_s2(r), g)
    assert np.allclose(model.gravitation_ecef_m_s2(r), gam, atol=1e-15)


def test_geodetic_conversion_agrees_with_astropy():
    """Independent code (ERFA's gd2gc / gc2gd through astropy's EarthLocation): agreement to 1e-6 m."""
    import astropy.units as u
    from astropy.coordinates import EarthLocation

    rng = np.random.default_rng(11)
    lat = np.degrees(np.arcsin(rng.uniform(-1, 1, 500)))
    lon = rng.uniform(-180, 180, 500)
    h = rng.uniform(-500.0, 40_000.0, 500)
    loc = EarthLocation.from_geodetic(lon * u.deg, lat * u.deg, h * u.m, ellipsoid="WGS84")
    xyz = np.stack([c.to_value(u.m) for c in loc.geocentric], axis=-1)
    assert np.max(np.linalg.norm(earth.ecef_from_geodetic(lat, lon, h) - xyz, axis=-1)) < 1e-6
    lat2, lon2, h2 = earth.geodetic_from_ecef(xyz)
    back = EarthLocation.from_geocentric(*(xyz.T * u.m)).to_geodetic("WGS84")
    assert np.max(np.abs(lat2 - back.lat.to_value(u.deg))) < 1e-11
    assert np.max(np.abs(h2 - back.height.to_value(u.m))) < 1e-6


def test_north_east_error_is_arc_length_on_the_ellipsoid():
    """A small offset in latitude / longitude is the meridian / prime-vertical radius times the angle."""
    lat, lon = 47.3, 8.5
    d = 1e-4  # deg
    n, e = earth.north_east_error_m(lat, lon, lat + d, lon)
    assert n == pytest.approx(earth.meridian_radius_m(lat) * math.radians(d), rel=1e-4) and abs(e) < 1e-6
    n, e = earth.north_east_error_m(lat, lon, lat, lon + d)
    assert e == pytest.approx(earth.prime_vertical_radius_m(lat) * math.cos(math.radians(lat)) * math.radians(d),
                              rel=1e-4) and abs(n) < 1e-6


def test_direction_to_latitude_longitude_is_the_ellipsoid_normal():
    """The zenith fix's last step: the unit 'up' in ECEF -> the latitude and longitude whose normal it is."""
    lat = np.array([-89.0, -33.9, 0.0, 47.3, 89.9])
    lon = np.array([-179.0, 151.2, 0.0, 8.5, -70.0])
    up = earth.ecef_R_enu(lat, lon)[..., 2]
    for i in range(len(lat)):
        la, lo = earth.latitude_longitude_of_direction(3.7 * up[i])  # any length
        assert la == pytest.approx(lat[i], abs=1e-10) and lo == pytest.approx(lon[i], abs=1e-10)  # 11 um


def test_earth_rate_is_the_wgs84_value_about_the_pole():
    np.testing.assert_array_equal(earth.EARTH_RATE_ECEF_RAD_S, [0.0, 0.0, 7.292115e-5])
    assert not earth.EARTH_RATE_ECEF_RAD_S.flags.writeable
    # one turn relative to the stars (the stellar day, 86164.0989 s; the nominal rate is rounded)
    assert 2 * math.pi / earth.WGS84_OMEGA_RAD_S == pytest.approx(86164.0989, abs=0.01)
