"""Zenith reduction against physics and independent implementations.

Tolerances: ERFA's own forward/inverse agree to micro-arcseconds, so 0.001"
leaves room; skyfield (its own precession-nutation, aberration and DE421) and
ERFA (analytic Earth ephemeris epv00) agree to a few milliarcseconds at most.
"""

import warnings

import numpy as np
import pytest
from astropy import units as u
from astropy.coordinates import AltAz, EarthLocation, SkyCoord

from starfusion import iers
from starfusion.crosscheck import skyfield_zenith_offsets
from starfusion.errors import EarthOrientationWarning, InputError
from starfusion.reduction import (
    EARTH_ROTATION_RAD_S,
    _utc_jd,
    icrs_zenith_from_site,
    radii_of_curvature_m,
    site_from_icrs_zenith,
)
from starfusion.timeutil import astropy_time_from_utc_ns, parse_utc_ns

from conftest import T_2000_NS, T_2030_NS, random_sites

ARCSEC = 1.0 / 3600.0


def _sep_arcsec(lat1, lon1, lat2, lon2):
    dlon = np.radians((lon2 - lon1 + 180.0) % 360.0 - 180.0)
    dn = np.radians(lat2 - lat1)
    de = dlon * np.cos(np.radians(lat1))
    return np.degrees(np.hypot(dn, de)) * 3600.0


def test_forward_then_inverse_returns_the_site(rng):
    lat, lon, t = random_sites(rng, 3000, T_2000_NS, T_2030_NS)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", EarthOrientationWarning)
        z = icrs_zenith_from_site(lat, lon, t)
        back = site_from_icrs_zenith(z.ra_deg, z.dec_deg, t)
    assert np.max(_sep_arcsec(lat, lon, back.latitude_deg, back.longitude_deg)) < 0.001
    assert np.all((back.longitude_deg >= -180.0) & (back.longitude_deg < 180.0))


def test_agrees_with_skyfield(rng):
    lat, lon, t = random_sites(rng, 60, T_2000_NS, T_2030_NS)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", EarthOrientationWarning)
        z = icrs_zenith_from_site(lat, lon, t)
        eo = iers.earth_orientation(*_utc_jd(t))
    xp, yp = (np.degrees(a) * 3600.0 for a in (eo.xp_rad, eo.yp_rad))
    off = skyfield_zenith_offsets(lat, lon, t, z.ra_deg, z.dec_deg, eo.dut1_s, xp, yp)
    assert np.max(off.offset_arcsec) < 0.01


def test_agrees_with_astropy_altaz(rng):
    lat, lon, t = random_sites(rng, 20)
    z = icrs_zenith_from_site(lat, lon, t)
    frame = AltAz(obstime=astropy_time_from_utc_ns(t), location=EarthLocation.from_geodetic(lon * u.deg, lat * u.deg))
    alt = SkyCoord(ra=z.ra_deg * u.deg, dec=z.dec_deg * u.deg).transform_to(frame).alt.deg
    assert np.max((90.0 - alt) * 3600.0) < 0.005


def test_clock_error_moves_longitude_west_at_the_sidereal_rate():
    t = parse_utc_ns("2021-03-01T02:00:00Z")
    z = icrs_zenith_from_site(30.0, 40.0, t)
    late = site_from_icrs_zenith(z.ra_deg, z.dec_deg, t + 10**9)  # clock reads 1 s late
    dlon_arcsec = (float(late.longitude_deg) - 40.0) * 3600.0
    assert dlon_arcsec == pytest.approx(-np.degrees(EARTH_ROTATION_RAD_S) * 3600.0, abs=0.01)
    assert float(late.latitude_deg) == pytest.approx(30.0, abs=0.01 * ARCSEC)


@pytest.mark.parametrize("lat,lon", [(89.9999, 10.0), (-89.9999, -150.0), (0.0, 179.99999), (0.0, -180.0), (45.0, 0.0)])
def test_edges(lat, lon):
    t = parse_utc_ns("2019-05-05T05:05:05Z")
    z = icrs_zenith_from_site(lat, lon, t)
    back = site_from_icrs_zenith(z.ra_deg, z.dec_deg, t)
    assert _sep_arcsec(lat, lon, back.latitude_deg, back.longitude_deg) < 0.001


def test_vectorised_shapes():
    t = parse_utc_ns("2019-05-05T05:05:05Z") + np.arange(12, dtype=np.int64).reshape(3, 4) * 10**9
    z = icrs_zenith_from_site(10.0, 20.0, t)
    assert z.ra_deg.shape == (3, 4)
    pos = site_from_icrs_zenith(z.ra_deg, z.dec_deg, t, sigma_arcsec=1.0)
    assert pos.latitude_deg.shape == (3, 4) and pos.covariance_ne_m2.shape == (3, 4, 2, 2)
    np.testing.assert_allclose(pos.latitude_deg, 10.0, atol=1e-6)
    scalar = site_from_icrs_zenith(float(z.ra_deg[0, 0]), float(z.dec_deg[0, 0]), int(t[0, 0]))
    assert np.ndim(scalar.latitude_deg) == 0
    assert scalar.to_dict()["method"] == "rigorous"


def test_covariance_from_sigmas():
    t = parse_utc_ns("2019-05-05T05:05:05Z")
    lat = 45.0
    z = icrs_zenith_from_site(lat, 7.0, t)
    m_n, m_e = radii_of_curvature_m(lat)
    arcsec_rad = np.radians(ARCSEC)
    pos = site_from_icrs_zenith(z.ra_deg, z.dec_deg, t, sigma_arcsec=2.0)
    assert float(pos.sigma_north_m) == pytest.approx(2.0 * arcsec_rad * m_n, rel=1e-3)
    assert float(pos.sigma_east_m) == pytest.approx(2.0 * arcsec_rad * m_e, rel=1e-3)
    assert abs(float(pos.covariance_ne_m2[0, 1])) < 1e-9
    timed = site_from_icrs_zenith(z.ra_deg, z.dec_deg, t, time_sigma_s=1.0)
    # 1 s of clock error: Earth rotation at 45 deg carries the site ~329 m east
    expected = m_e * np.cos(np.radians(lat)) * EARTH_ROTATION_RAD_S
    assert float(timed.sigma_east_m) == pytest.approx(expected, rel=1e-3)
    assert float(timed.sigma_north_m) < 0.1
    cov = site_from_icrs_zenith(z.ra_deg, z.dec_deg, t, cov_ne_arcsec2=[[4.0, 1.0], [1.0, 1.0]])
    assert float(cov.covariance_ne_m2[0, 1]) == pytest.approx(arcsec_rad**2 * m_n * m_e, rel=1e-3)


def test_outside_iers_table_warns_and_widens_east_sigma():
    t = parse_utc_ns("2031-06-01T00:00:00Z")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", EarthOrientationWarning)
        z = icrs_zenith_from_site(0.0, 0.0, t)
    with pytest.warns(EarthOrientationWarning):
        pos = site_from_icrs_zenith(z.ra_deg, z.dec_deg, t, sigma_arcsec=0.0)
    assert str(pos.eop_source) == "unknown"
    # UT1-UTC 0 +- 0.52 s at the equator: ~240 m east
    assert 200.0 < float(pos.sigma_east_m) < 300.0
    assert float(pos.sigma_north_m) < 15.0  # polar motion 0.3" only


@pytest.mark.parametrize(
    "ra,dec,match",
    [(-1.0, 0.0, "RA -1.0"), (360.0, 0.0, "outside \\[0, 360\\)"), (np.nan, 0.0, "finite"), (10.0, 91.0, "Dec 91.0"),
     (10.0, np.inf, "finite")],
)
def test_bad_directions(ra, dec, match):
    with pytest.raises(InputError, match=match):
        site_from_icrs_zenith(ra, dec, parse_utc_ns("2019-01-01T00:00:00Z"))


def test_bad_options():
    t = parse_utc_ns("2019-01-01T00:00:00Z")
    with pytest.raises(InputError, match="rigorous, usno"):
        site_from_icrs_zenith(1.0, 2.0, t, method="paper")
    with pytest.raises(InputError, match="sigma_arcsec"):
        site_from_icrs_zenith(1.0, 2.0, t, sigma_arcsec=-1.0)
    with pytest.raises(InputError, match="cov_ne_arcsec2"):
        site_from_icrs_zenith(1.0, 2.0, t, cov_ne_arcsec2=[1.0, 2.0])
    with pytest.raises(InputError, match="latitude"):
        icrs_zenith_from_site(95.0, 0.0, t)
