"""The paper's method: its sidereal time, and the bias it must show.

The bias test predicts the error from precession theory (rates of general
precession m and n, Lieske 1977 / IAU 2006 to the precision needed here),
not from an earlier run of this code.
"""

import warnings

import numpy as np
import pytest

from starfusion import iers
from starfusion.reduction import icrs_zenith_from_site, site_from_icrs_zenith
from starfusion.timeutil import astropy_time_from_utc_ns, parse_utc_ns
from starfusion.usno import gast_usno_hours

from conftest import T_2000_NS, T_2030_NS

# Annual precession in RA (m) and Dec (n) near J2000, arcsec per Julian year.
PRECESSION_M_ARCSEC_YR = 46.124
PRECESSION_N_ARCSEC_YR = 20.043


def test_gast_matches_astropy_to_the_approximation_accuracy(rng):
    t = rng.integers(T_2000_NS, T_2030_NS, 2000)
    at = astropy_time_from_utc_ns(t)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        eo = iers.earth_orientation(at.jd1, at.jd2, warn=False)
        at.delta_ut1_utc = eo.dut1_s
        gast = at.sidereal_time("apparent", "greenwich", model="IAU2006A").hour
    # the approximation evaluated at UT1, to isolate the formula's own error
    usno = gast_usno_hours(t + np.round(eo.dut1_s * 1e9).astype(np.int64))
    err_s = ((usno - gast + 12.0) % 24.0 - 12.0) * 3600.0
    assert np.max(np.abs(err_s)) < 0.1  # the approximation's stated accuracy (~0.1 s)
    assert np.sqrt(np.mean(err_s**2)) < 0.03


def test_paper_method_shows_the_precession_bias(rng):
    n = 400
    lat = rng.uniform(-50.0, 50.0, n)
    lon = rng.uniform(-180.0, 180.0, n)
    t = rng.integers(parse_utc_ns("2018-01-01T00:00:00Z"), parse_utc_ns("2019-01-01T00:00:00Z"), n)
    z = icrs_zenith_from_site(lat, lon, t)
    paper = site_from_icrs_zenith(z.ra_deg, z.dec_deg, t, method="usno")
    years = (t - parse_utc_ns("2000-01-01T12:00:00Z")) / (365.25 * 86400e9)
    # Precession carries the zenith of date away from its J2000 coordinates:
    # dRA = (m + n sin(ra) tan(dec)) t, dDec = n cos(ra) t. The paper takes
    # the J2000 values as of date, so it is off by minus those.
    ra, dec = np.radians(z.ra_deg), np.radians(z.dec_deg)
    dlon_pred = -(PRECESSION_M_ARCSEC_YR + PRECESSION_N_ARCSEC_YR * np.sin(ra) * np.tan(dec)) * years
    dlat_pred = -PRECESSION_N_ARCSEC_YR * np.cos(ra) * years
    dlon = ((paper.longitude_deg - lon + 180.0) % 360.0 - 180.0) * 3600.0
    dlat = (paper.latitude_deg - lat) * 3600.0
    # What theory leaves out: nutation (<= 17.2" (cos eps + sin eps |sin ra tan dec|) in RA, 9.2" in Dec),
    # annual aberration (20.5"/cos dec, 20.5"), UT1-UTC (0.9 s = 13.5"), the GAST formula (0.1 s).
    tan_d = np.abs(np.tan(dec))
    tol_lon = 17.2 * (0.92 + 0.40 * tan_d) + 20.5 / np.cos(dec) + 13.5 + 1.5 + 5.0
    tol_lat = 9.2 + 20.5 + 5.0
    assert np.all(np.abs(dlon - dlon_pred) < tol_lon)
    assert np.all(np.abs(dlat - dlat_pred) < tol_lat)
    # the size the paper saw: a few tenths of a degree west, latitude up to ~0.1 deg either way
    assert np.all(dlon < 0.0)
    assert 0.2 < -np.median(dlon) / 3600.0 < 0.3
    assert 0.08 < np.max(np.abs(dlat)) / 3600.0 < 0.12
    # and it does depend on RA as theory says: the sign of the latitude error follows -cos(ra)
    big = np.abs(np.cos(ra)) > 0.5
    assert np.all(np.sign(dlat[big]) == -np.sign(np.cos(ra[big])))


def test_paper_method_is_dec_and_ra_minus_gast():
    t = parse_utc_ns("2018-07-10T18:21:13Z")
    pos = site_from_icrs_zenith(100.0, 20.0, t, method="usno")
    assert float(pos.latitude_deg) == 20.0
    expected = (100.0 - 15.0 * float(gast_usno_hours(t)) + 180.0) % 360.0 - 180.0
    assert float(pos.longitude_deg) == pytest.approx(expected, abs=1e-12)
