"""Independent cross-checks of the reduction, for tests and benchmarks.

skyfield implements precession, nutation, aberration and light deflection in
its own code (not ERFA), with the JPL DE421 ephemeris from ``skyfield-data``.
It is an optional (test) dependency, imported only here.
"""

from __future__ import annotations

import datetime as _dt
import warnings
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from starfusion.errors import DependencyMissingError
from starfusion.timeutil import NS_PER_S, as_utc_ns_array


@dataclass(frozen=True)
class ZenithOffsets:
    """Where skyfield sees the given ICRS direction relative to the site's zenith.

    offset_arcsec: angular distance from the zenith; north/east_arcsec: its
    components on the sky (east = toward the east point).
    """

    offset_arcsec: np.ndarray
    north_arcsec: np.ndarray
    east_arcsec: np.ndarray


def _data_path() -> str:
    try:
        import skyfield_data
    except ImportError as exc:
        raise DependencyMissingError("the skyfield cross-check needs skyfield-data: pip install -e '.[test]'") from exc
    with warnings.catch_warnings():
        # skyfield-data warns that its EOP file has "expired": the comparison
        # passes our own EOP in, and DE421 is valid to 2053.
        warnings.simplefilter("ignore", RuntimeWarning)
        return skyfield_data.get_skyfield_data_path()


@lru_cache(maxsize=1)
def _skyfield():
    try:
        from skyfield.api import Loader
    except ImportError as exc:
        raise DependencyMissingError(
            "the skyfield cross-check needs the test extras: pip install -e '.[test]'"
        ) from exc
    load = Loader(_data_path(), expire=False)
    ts = load.timescale(builtin=True)
    # skyfield applies polar motion only when its timescale has a table; each
    # Time gets the caller's values (see skyfield_zenith_offsets), this only
    # switches the step on.
    ts.polar_motion_table = (np.array([0.0, 1e8]), np.zeros(2), np.zeros(2))
    eph = load("de421.bsp")
    return ts, eph


def skyfield_eop(t_utc_ns) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """skyfield's own bundled UT1-UTC (s) and polar motion (arcsec), plus whether in its table."""
    from skyfield.data import iers as sf_iers

    path = f"{_data_path()}/finals2000A.all"
    with open(path, "rb") as f:
        rows = sf_iers.parse_x_y_dut1_from_finals_all(f)
    mjd_utc, dut1, x, y = (np.asarray(rows[k], float) for k in ("utc_mjd", "dut1", "x_arcseconds", "y_arcseconds"))
    t = as_utc_ns_array(t_utc_ns)
    mjd = 40587.0 + t / (86400.0 * NS_PER_S)
    inside = (mjd >= mjd_utc[0]) & (mjd <= mjd_utc[-1])
    # UT1-UTC jumps by +1 s at each leap second (00:00 UTC): interpolate the
    # smooth part and add the step of the day back.
    steps = np.concatenate(([0.0], np.cumsum(np.diff(dut1) > 0.5)))
    day = np.clip(np.searchsorted(mjd_utc, mjd, side="right") - 1, 0, len(mjd_utc) - 1)
    dut1_at = np.interp(mjd, mjd_utc, dut1 - steps) + steps[day]
    return dut1_at, np.interp(mjd, mjd_utc, x), np.interp(mjd, mjd_utc, y), inside


def skyfield_zenith_offsets(
    latitude_deg, longitude_deg, t_utc_ns, ra_deg, dec_deg, dut1_s, xp_arcsec, yp_arcsec
) -> ZenithOffsets:
    """Observe a star at (ra, dec) ICRS from each site with skyfield; offset from the zenith.

    UT1-UTC and polar motion are passed in so that the comparison measures the
    reduction code, not two different Earth-orientation tables.
    """
    from skyfield.api import Star, wgs84
    from skyfield.units import Angle

    ts, eph = _skyfield()
    earth = eph["earth"]
    t_ns = as_utc_ns_array(t_utc_ns).ravel()
    lat = np.broadcast_to(latitude_deg, t_ns.shape)
    lon = np.broadcast_to(longitude_deg, t_ns.shape)
    ra = np.broadcast_to(ra_deg, t_ns.shape)
    dec = np.broadcast_to(dec_deg, t_ns.shape)
    dut1 = np.broadcast_to(dut1_s, t_ns.shape)
    xp = np.broadcast_to(xp_arcsec, t_ns.shape)
    yp = np.broadcast_to(yp_arcsec, t_ns.shape)
    out = np.zeros((3, t_ns.size))
    for i in range(t_ns.size):
        sec, ns = divmod(int(t_ns[i]), NS_PER_S)
        # calendar fields, not seconds since 1970: skyfield counts leap seconds there
        c = _dt.datetime.fromtimestamp(sec, _dt.timezone.utc)
        t = ts.utc(c.year, c.month, c.day, c.hour, c.minute, c.second + ns / NS_PER_S)
        # skyfield's reified attributes can be set before first use
        t.delta_t = 32.184 + t._leap_seconds() - float(dut1[i])
        sprime = -47.0e-6 * (t.tdb - 2451545.0) / 36525.0
        xpi, ypi = float(xp[i]), float(yp[i])
        t.polar_motion_angles = lambda s=sprime, a=xpi, b=ypi: (s, a, b)
        site = earth + wgs84.latlon(float(lat[i]), float(lon[i]), elevation_m=0.0)
        star = Star(ra=Angle(degrees=float(ra[i])), dec=Angle(degrees=float(dec[i])))
        alt, az, _ = site.at(t).observe(star).apparent().altaz()
        zd = np.radians(90.0) - alt.radians
        out[:, i] = zd, zd * np.cos(az.radians), zd * np.sin(az.radians)
    rad_to_arcsec = 180.0 * 3600.0 / np.pi
    shape = np.shape(t_utc_ns)
    return ZenithOffsets(*(o.reshape(shape) * rad_to_arcsec for o in out))
