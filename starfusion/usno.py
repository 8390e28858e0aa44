"""The paper's method, kept for comparison: USNO approximate sidereal time.

Latitude = Dec and longitude = RA - GAST, taking the solver's J2000 (ICRS)
direction as if it were the zenith of date and UT1 as equal to UTC. It skips
precession, nutation (except in GAST), aberration and UT1-UTC, which is why it
is biased by tenths of a degree (tools/bench_reduction.py prints it).

GAST from the USNO "approximate sidereal time" formulas, as the paper used.
"""

from __future__ import annotations

import numpy as np

from starfusion.timeutil import NS_PER_S, as_utc_ns_array

_NS_PER_DAY = 86400 * NS_PER_S
_JD_UNIX_EPOCH = 2440587.5
_J2000_JD = 2451545.0


def gast_usno_hours(t_utc_ns) -> np.ndarray:
    """Greenwich apparent sidereal time (hours, [0, 24)) by the USNO approximation, UT = UTC."""
    t = as_utc_ns_array(t_utc_ns)
    days, rem_ns = np.divmod(t, _NS_PER_DAY)
    jd0 = _JD_UNIX_EPOCH + days.astype(np.float64)  # previous midnight
    h = rem_ns.astype(np.float64) / (3600.0 * NS_PER_S)
    d = (jd0 - _J2000_JD) + h / 24.0
    d0 = jd0 - _J2000_JD
    t_cent = d / 36525.0
    gmst = (6.697374558 + 0.06570982441908 * d0 + 1.00273790935 * h + 0.000026 * t_cent**2) % 24.0
    omega = np.radians(125.04 - 0.052954 * d)
    sun_l = np.radians(280.47 + 0.98565 * d)
    eps = np.radians(23.4393 - 0.0000004 * d)
    dpsi_h = -0.000319 * np.sin(omega) - 0.000024 * np.sin(2.0 * sun_l)
    return (gmst + dpsi_h * np.cos(eps)) % 24.0


def site_from_icrs_zenith_usno(ra_deg, dec_deg, t_utc_ns) -> tuple[np.ndarray, np.ndarray]:
    """The paper's zenith fix: (latitude_deg, longitude_deg) = (Dec, RA - GAST), lon in [-180, 180)."""
    ra = np.asarray(ra_deg, dtype=np.float64)
    dec = np.asarray(dec_deg, dtype=np.float64)
    lon = ra - 15.0 * gast_usno_hours(t_utc_ns)
    return dec.copy(), (lon + 180.0) % 360.0 - 180.0
