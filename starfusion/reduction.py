"""Zenith reduction: ICRS direction of the zenith + UTC <-> astronomical latitude, longitude.

``site_from_icrs_zenith`` is the inverse a star fix needs: a plate solver gives
the astrometric ICRS direction of the point that appears at the zenith; the
site is where that holds. ``icrs_zenith_from_site`` is the forward direction,
for tests and the simulator.

Rigorous method: ERFA's ICRS -> observed chain (``atco13``/``atoc13``, IAU
2006/2000A precession-nutation, light deflection by the Sun, annual and
diurnal aberration, Earth rotation angle from UT1, polar motion) with UT1-UTC
and polar motion from the bundled IERS tables (``starfusion.iers``). No
refraction: the zenith is not refracted. The latitude and longitude are
astronomical (plumb line; docs/conventions.md).

The paper's method (``method="usno"``) is in ``starfusion.usno``.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import erfa
import numpy as np

from starfusion import iers
from starfusion.earth import (ARCSEC_TO_RAD, WGS84_A_M, WGS84_F, meridian_radius_m,  # noqa: F401 (re-exported)
                              prime_vertical_radius_m)
from starfusion.errors import InputError
from starfusion.timeutil import as_utc_ns_array, astropy_time_from_utc_ns
from starfusion.usno import site_from_icrs_zenith_usno

METHODS = ("rigorous", "usno")

# d(ERA)/d(UT1), rad/s: longitude error per second of time error.
EARTH_ROTATION_RAD_S = 2.0 * np.pi * 1.00273781191135448 / 86400.0
_CONVERGED_RAD = 1e-7 * ARCSEC_TO_RAD


@dataclass(frozen=True)
class IcrsZenith:
    """Astrometric ICRS direction of the zenith (what a plate solver would report)."""

    ra_deg: np.ndarray
    dec_deg: np.ndarray
    t_utc_ns: np.ndarray


@dataclass(frozen=True)
class ZenithPosition:
    """Observer position from a zenith direction; arrays broadcast to a common shape.

    latitude_deg, longitude_deg: astronomical, longitude east-positive in [-180, 180).
    covariance_ne_m2: (..., 2, 2) north/east covariance in metres^2 from the
    given direction and time sigmas plus the Earth-orientation uncertainty
    (systematic errors of the "usno" method are not in it).
    eop_source: "final", "rapid", "prediction" or "unknown" (outside the IERS table).
    """

    latitude_deg: np.ndarray
    longitude_deg: np.ndarray
    t_utc_ns: np.ndarray
    method: str
    dut1_s: np.ndarray
    dut1_sigma_s: np.ndarray
    eop_source: np.ndarray
    covariance_ne_m2: np.ndarray

    @property
    def sigma_north_m(self) -> np.ndarray:
        return np.sqrt(self.covariance_ne_m2[..., 0, 0])

    @property
    def sigma_east_m(self) -> np.ndarray:
        return np.sqrt(self.covariance_ne_m2[..., 1, 1])

    def to_dict(self) -> dict:
        """JSON-ready dict of a scalar result."""
        if np.ndim(self.latitude_deg) != 0:
            raise InputError("to_dict() needs a single position; index the arrays first")
        return {
            "latitude_deg": float(self.latitude_deg),
            "longitude_deg": float(self.longitude_deg),
            "latitude_kind": "astronomical",
            "method": self.method,
            "t_utc_ns": int(self.t_utc_ns),
            "dut1_s": float(self.dut1_s),
            "dut1_sigma_s": float(self.dut1_sigma_s),
            "eop_source": str(self.eop_source),
            "sigma_north_m": float(self.sigma_north_m),
            "sigma_east_m": float(self.sigma_east_m),
            "covariance_ne_m2": np.asarray(self.covariance_ne_m2).tolist(),
        }


def radii_of_curvature_m(latitude_deg, height_m=0.0) -> tuple[np.ndarray, np.ndarray]:
    """WGS84 meridian (north) and prime-vertical (east) radii of curvature plus height."""
    return meridian_radius_m(latitude_deg) + height_m, prime_vertical_radius_m(latitude_deg) + height_m


def _check_site(latitude_deg, longitude_deg, height_m):
    lat = np.asarray(latitude_deg, dtype=np.float64)
    lon = np.asarray(longitude_deg, dtype=np.float64)
    hm = np.asarray(height_m, dtype=np.float64)
    if not (np.all(np.isfinite(lat)) and np.all(np.isfinite(lon)) and np.all(np.isfinite(hm))):
        raise InputError("latitude, longitude and height must be finite numbers (degrees, degrees, metres)")
    if np.any(np.abs(lat) > 90.0):
        raise InputError(f"latitude {lat[np.abs(lat) > 90.0].ravel()[0]} deg is outside [-90, 90]: pass degrees")
    if np.any(np.abs(lon) > 360.0):
        raise InputError(f"longitude {lon[np.abs(lon) > 360.0].ravel()[0]} deg is outside [-360, 360]: pass degrees")
    if np.any(np.abs(hm) > 1e6):
        raise InputError("height must be within +-1000 km of the ellipsoid (metres)")
    return lat, lon, hm


def _check_direction(ra_deg, dec_deg):
    ra = np.asarray(ra_deg, dtype=np.float64)
    dec = np.asarray(dec_deg, dtype=np.float64)
    if not (np.all(np.isfinite(ra)) and np.all(np.isfinite(dec))):
        raise InputError("RA and Dec must be finite numbers of degrees (got NaN or infinity)")
    if np.any((ra < 0.0) | (ra >= 360.0)):
        bad = ra[(ra < 0.0) | (ra >= 360.0)].ravel()[0]
        raise InputError(f"RA {bad} deg is outside [0, 360): pass right ascension in degrees (hours x 15)")
    if np.any(np.abs(dec) > 90.0):
        raise InputError(f"Dec {dec[np.abs(dec) > 90.0].ravel()[0]} deg is outside [-90, 90]: pass degrees")
    return ra, dec


def _check_sigma(name: str, value) -> np.ndarray:
    v = np.asarray(0.0 if value is None else value, dtype=np.float64)
    if not np.all(np.isfinite(v)) or np.any(v < 0.0):
        raise InputError(f"{name} must be a finite, non-negative number")
    return v


def _utc_jd(t_ns: np.ndarray):
    t = astropy_time_from_utc_ns(t_ns)
    return t.jd1, t.jd2


def _erfa_quiet(func, *args):
    # ERFA flags years past its leap-second table as "dubious"; that case is the
    # out-of-table UT1 already warned about and bounded by starfusion.iers.
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=erfa.ErfaWarning)
        return func(*args)


@dataclass(frozen=True)
class _EpochTerms:
    """Site-independent ERFA terms for a set of instants (what eraApco13 computes).

    Computed once per instant so that iterating over trial sites costs only
    the cheap, site-dependent ``eraApco``.
    """

    tt1: np.ndarray
    tt2: np.ndarray
    ebpv: np.ndarray
    ehp: np.ndarray
    x: np.ndarray
    y: np.ndarray
    s: np.ndarray
    era_rad: np.ndarray
    sp: np.ndarray
    eo: iers.EarthOrientation


def _epoch_terms(t_ns: np.ndarray, *, warn: bool = True) -> _EpochTerms:
    utc1, utc2 = _utc_jd(t_ns)
    eo = iers.earth_orientation(utc1, utc2, warn=warn)
    tai1, tai2 = _erfa_quiet(erfa.utctai, utc1, utc2)
    tt1, tt2 = erfa.taitt(tai1, tai2)
    ut11, ut12 = _erfa_quiet(erfa.utcut1, utc1, utc2, eo.dut1_s)
    # TT stands in for TDB in the Earth ephemeris, as eraApco13 does (< 2 ms).
    pvh, pvb = erfa.epv00(tt1, tt2)
    x, y = erfa.bpn2xy(erfa.pnm06a(tt1, tt2))
    s = erfa.s06(tt1, tt2, x, y)
    return _EpochTerms(tt1, tt2, pvb, pvh["p"], x, y, s, erfa.era00(ut11, ut12), erfa.sp00(tt1, tt2), eo)


def _astrom(ep: _EpochTerms, lon_rad, lat_rad, hm):
    zeros = np.zeros(np.shape(lon_rad))
    # refraction constants 0: the zenith is not refracted, and we want unrefracted az/zd.
    return erfa.apco(
        ep.tt1, ep.tt2, ep.ebpv, ep.ehp, ep.x, ep.y, ep.s, ep.era_rad, lon_rad, lat_rad, hm,
        ep.eo.xp_rad, ep.eo.yp_rad, ep.sp, zeros, zeros,
    )


def icrs_zenith_from_site(latitude_deg, longitude_deg, t_utc_ns, *, height_m=0.0) -> IcrsZenith:
    """Astrometric ICRS direction of the zenith seen from an astronomical site at a UTC instant."""
    lat, lon, hm = _check_site(latitude_deg, longitude_deg, height_m)
    t_ns = as_utc_ns_array(t_utc_ns)
    lat, lon, hm, t_ns = np.broadcast_arrays(lat, lon, hm, t_ns)
    ep = _epoch_terms(t_ns)
    astrom = _astrom(ep, np.radians(lon), np.radians(lat), hm)
    zeros = np.zeros(lat.shape)
    ri, di = erfa.atoiq("A", zeros, zeros, astrom)
    rc, dc = erfa.aticq(ri, di, astrom)
    return IcrsZenith(ra_deg=np.degrees(rc) % 360.0, dec_deg=np.degrees(dc), t_utc_ns=t_ns)


def _enu_to_site(lat_rad, lon_rad, az_rad, zd_rad):
    """Move a trial site to the direction observed at (azimuth, zenith distance)."""
    e = np.sin(zd_rad) * np.sin(az_rad)
    n = np.sin(zd_rad) * np.cos(az_rad)
    u = np.cos(zd_rad)
    sl, cl = np.sin(lat_rad), np.cos(lat_rad)
    so, co = np.sin(lon_rad), np.cos(lon_rad)
    x = -so * e - sl * co * n + cl * co * u
    y = co * e - sl * so * n + cl * so * u
    z = cl * n + sl * u
    return np.arctan2(z, np.hypot(x, y)), np.arctan2(y, x)


def _site_rigorous(ra_deg, dec_deg, t_ns, hm):
    """Fixed-point iteration on the site: each step moves the trial zenith onto the star.

    The observed place depends on the site only through diurnal aberration
    (0.3") and the local frame, so each step shrinks the error by ~1e-5:
    three steps take a 0.3 deg start to micro-arcseconds.
    """
    ep = _epoch_terms(t_ns)
    ra_rad, dec_rad = np.radians(ra_deg), np.radians(dec_deg)
    zeros = np.zeros(ra_rad.shape)
    lat_deg, lon_deg = site_from_icrs_zenith_usno(ra_deg, dec_deg, t_ns)
    lat, lon = np.radians(lat_deg), np.radians(lon_deg)
    for _ in range(5):
        astrom = _astrom(ep, lon, lat, hm)
        ri, di = erfa.atciq(ra_rad, dec_rad, zeros, zeros, zeros, zeros, astrom)
        aob, zob, *_rest = erfa.atioq(ri, di, astrom)
        lat, lon = _enu_to_site(lat, lon, aob, zob)
        if np.all(zob < _CONVERGED_RAD):
            break
    return np.degrees(lat), np.degrees(lon), ep.eo


def site_from_icrs_zenith(
    ra_deg,
    dec_deg,
    t_utc_ns,
    *,
    method: str = "rigorous",
    sigma_arcsec=None,
    cov_ne_arcsec2=None,
    time_sigma_s=None,
    height_m=0.0,
) -> ZenithPosition:
    """Astronomical latitude and longitude from the ICRS direction of the zenith.

    ra_deg, dec_deg: astrometric ICRS direction of the zenith (degrees), e.g.
    a plate solution applied to ``up_cam``. t_utc_ns: integer ns of POSIX UTC
    (``starfusion.timeutil.parse_utc_ns``). Arrays broadcast together.

    Covariance: ``sigma_arcsec`` (isotropic 1-sigma of the direction, per
    axis) or ``cov_ne_arcsec2`` ((..., 2, 2), north/east of the zenith
    direction), ``time_sigma_s`` (clock), plus UT1-UTC and polar-motion
    uncertainty from the IERS table; outside the table an
    ``EarthOrientationWarning`` is issued and UT1-UTC counts as 0 +- 0.52 s
    (more after 2035, ``starfusion.iers``). Times before 1960 or from 2100
    on raise ``TimeInputError``.
    """
    if method not in METHODS:
        raise InputError(f"method {method!r} is unknown: pass one of {', '.join(METHODS)}")
    ra, dec = _check_direction(ra_deg, dec_deg)
    t_ns = as_utc_ns_array(t_utc_ns)
    _, _, hm = _check_site(0.0, 0.0, height_m)
    sigma = _check_sigma("sigma_arcsec", sigma_arcsec)
    time_sigma = _check_sigma("time_sigma_s", time_sigma_s)
    ra, dec, t_ns, hm = np.broadcast_arrays(ra, dec, t_ns, hm)

    if method == "rigorous":
        lat_deg, lon_deg, eo = _site_rigorous(ra, dec, t_ns, hm)
        dut1, dut1_sigma, pm_sigma, source = eo.dut1_s, eo.dut1_sigma_s, eo.polar_motion_sigma_rad, eo.source
    else:
        lat_deg, lon_deg = site_from_icrs_zenith_usno(ra, dec, t_ns)
        # UT1 is taken equal to UTC: its error is the whole of UT1-UTC.
        dut1 = np.zeros(ra.shape)
        dut1_sigma = np.full(ra.shape, iers.DUT1_SIGMA_UNKNOWN_S)
        pm_sigma = np.full(ra.shape, iers.POLAR_MOTION_SIGMA_UNKNOWN_ARCSEC * ARCSEC_TO_RAD)
        source = np.full(ra.shape, "ignored")

    if cov_ne_arcsec2 is not None:
        cov_dir = np.asarray(cov_ne_arcsec2, dtype=np.float64)
        if cov_dir.shape[-2:] != (2, 2) or not np.all(np.isfinite(cov_dir)):
            raise InputError("cov_ne_arcsec2 must be finite with shape (..., 2, 2) (north, east; arcsec^2)")
        if np.any(np.linalg.eigvalsh(0.5 * (cov_dir + np.swapaxes(cov_dir, -1, -2))) < -1e-12):
            raise InputError("cov_ne_arcsec2 must be positive semi-definite")
        cov_dir = cov_dir * ARCSEC_TO_RAD**2
    else:
        cov_dir = (sigma * ARCSEC_TO_RAD)[..., None, None] ** 2 * np.eye(2)
    cov_dir = cov_dir + (pm_sigma**2)[..., None, None] * np.eye(2)
    m_n, m_e = radii_of_curvature_m(lat_deg, hm)
    scale = np.stack((m_n, m_e), axis=-1)
    cov = cov_dir * scale[..., :, None] * scale[..., None, :]
    east_time_m = m_e * np.cos(np.radians(lat_deg)) * EARTH_ROTATION_RAD_S
    cov = cov.copy()
    cov[..., 1, 1] += east_time_m**2 * (time_sigma**2 + dut1_sigma**2)

    lon_deg = (np.asarray(lon_deg) + 180.0) % 360.0 - 180.0
    return ZenithPosition(
        latitude_deg=np.asarray(lat_deg),
        longitude_deg=np.asarray(lon_deg),
        t_utc_ns=t_ns,
        method=method,
        dut1_s=np.asarray(dut1),
        dut1_sigma_s=np.asarray(dut1_sigma),
        eop_source=np.asarray(source),
        covariance_ne_m2=cov,
    )


def itrs_R_cirs(t_utc_ns: int) -> np.ndarray:
    """(3, 3) rotation CIRS -> ITRS at one instant: Earth rotation angle (UT1) and polar motion.

    Geocentric apparent (CIRS) directions become Earth-fixed ones; what is left
    for a topocentric observer is diurnal aberration (< 0.32"), which
    ``site_from_icrs_zenith`` applies at the zenith. An out-of-table time
    is not warned about here: the fix that needs this rotation already has.
    """
    ep = _epoch_terms(np.atleast_1d(np.asarray(t_utc_ns, dtype=np.int64)), warn=False)
    rpom = erfa.pom00(ep.eo.xp_rad[0], ep.eo.yp_rad[0], ep.sp[0])
    return erfa.c2tcio(np.eye(3), ep.era_rad[0], rpom)
