#!/usr/bin/env python
"""Benchmark of the zenith reduction (issue: foundation). Prints each figure beside its target or baseline.

    .venv/bin/python tools/bench_reduction.py [--n-skyfield 500] [--seed 7]

1. forward -> inverse round trip (target < 0.001")
2. agreement with skyfield, an independent (non-ERFA) implementation (target <= 0.1")
3. the paper's USNO GAST vs astropy's apparent sidereal time (stated accuracy ~0.1 s)
4. the paper's method on 2018 dates: the bias, beside the precession-theory prediction
5. throughput of the vectorised reduction, beside a per-call loop and astropy's SkyCoord
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np

from starfusion import iers
from starfusion.crosscheck import skyfield_eop, skyfield_zenith_offsets
from starfusion.errors import EarthOrientationWarning
from starfusion.reduction import _utc_jd, icrs_zenith_from_site, radii_of_curvature_m, site_from_icrs_zenith
from starfusion.timeutil import astropy_time_from_utc_ns, parse_utc_ns
from starfusion.usno import gast_usno_hours

T0 = parse_utc_ns("2000-01-01T00:00:00Z")
T1 = parse_utc_ns("2030-01-01T00:00:00Z")
M_PER_ARCSEC = np.radians(1.0 / 3600.0) * 6371000.0


def sites(rng, n, lo=T0, hi=T1):
    return np.degrees(np.arcsin(rng.uniform(-1, 1, n))), rng.uniform(-180, 180, n), rng.integers(lo, hi, n)


def sep_arcsec(lat1, lon1, lat2, lon2):
    dlon = np.radians((lon2 - lon1 + 180.0) % 360.0 - 180.0)
    return np.degrees(np.hypot(np.radians(lat2 - lat1), dlon * np.cos(np.radians(lat1)))) * 3600.0


def median_time(fn, repeats=3):
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n-skyfield", type=int, default=500)
    ap.add_argument("--seed", type=int, default=7)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    warnings.simplefilter("ignore", EarthOrientationWarning)

    print("== 1. round trip, 20000 random sites and instants 2000-2030")
    lat, lon, t = sites(rng, 20000)
    z = icrs_zenith_from_site(lat, lon, t)
    back = site_from_icrs_zenith(z.ra_deg, z.dec_deg, t)
    err = sep_arcsec(lat, lon, back.latitude_deg, back.longitude_deg)
    print(f"   max {err.max():.2e} arcsec   (target < 1e-03 arcsec)")

    n = args.n_skyfield
    print(f"== 2. agreement with skyfield (own precession-nutation, aberration, DE421), {n} random sites 2000-2030")
    lat, lon, t = sites(rng, n)
    z = icrs_zenith_from_site(lat, lon, t)
    eo = iers.earth_orientation(*_utc_jd(t), warn=False)
    xp, yp = (np.degrees(a) * 3600.0 for a in (eo.xp_rad, eo.yp_rad))
    off = skyfield_zenith_offsets(lat, lon, t, z.ra_deg, z.dec_deg, eo.dut1_s, xp, yp).offset_arcsec
    m = off * M_PER_ARCSEC
    print(f"   same UT1-UTC and polar motion in both: max {off.max():.1e}\"  RMS {np.sqrt(np.mean(off**2)):.1e}\""
          f"  = max {m.max():.1e} m  RMS {np.sqrt(np.mean(m**2)):.1e} m   (target <= 0.1\" = 3.1 m)")
    sf_dut1, sf_x, sf_y, inside = skyfield_eop(t)
    inside &= eo.in_table
    if inside.any():
        own = skyfield_zenith_offsets(lat[inside], lon[inside], t[inside], z.ra_deg[inside], z.dec_deg[inside],
                                      sf_dut1[inside], sf_x[inside], sf_y[inside]).offset_arcsec
        print(f"   skyfield's own bundled EOP ({int(inside.sum())} instants inside both tables): "
              f"median {np.median(own):.4f}\"  95th {np.percentile(own, 95):.4f}\"  max {own.max():.4f}\"")

    print("== 3. the paper's USNO GAST vs astropy apparent sidereal time (IAU 2006/2000A), 20000 instants 2000-2030")
    t = rng.integers(T0, T1, 20000)
    at = astropy_time_from_utc_ns(t)
    eo = iers.earth_orientation(at.jd1, at.jd2, warn=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        at.delta_ut1_utc = eo.dut1_s
        gast = at.sidereal_time("apparent", "greenwich", model="IAU2006A").hour
    for label, t_in in (("formula at UT1", t + np.round(eo.dut1_s * 1e9).astype(np.int64)), ("UT = UTC (paper)", t)):
        e = ((gast_usno_hours(t_in) - gast + 12.0) % 24.0 - 12.0) * 3600.0
        print(f"   {label:17s} max {np.abs(e).max():.3f} s  RMS {np.sqrt(np.mean(e**2)):.4f} s   (stated accuracy ~0.1 s)")

    print("== 4. the paper's method on 2018 zenith directions, 2000 random sites |lat| <= 60")
    n = 2000
    lat = rng.uniform(-60, 60, n)
    lon = rng.uniform(-180, 180, n)
    t = rng.integers(parse_utc_ns("2018-01-01T00:00:00Z"), parse_utc_ns("2019-01-01T00:00:00Z"), n)
    z = icrs_zenith_from_site(lat, lon, t)
    paper = site_from_icrs_zenith(z.ra_deg, z.dec_deg, t, method="usno")
    ours = site_from_icrs_zenith(z.ra_deg, z.dec_deg, t)
    years = (t - parse_utc_ns("2000-01-01T12:00:00Z")) / (365.25 * 86400e9)
    ra, dec = np.radians(z.ra_deg), np.radians(z.dec_deg)
    dlon = (paper.longitude_deg - lon + 180.0) % 360.0 - 180.0
    dlat = paper.latitude_deg - lat
    pred_lon = -(46.124 + 20.043 * np.sin(ra) * np.tan(dec)) * years / 3600.0
    pred_lat = -20.043 * np.cos(ra) * years / 3600.0
    m_n, m_e = radii_of_curvature_m(lat)
    east_km = np.radians(dlon) * m_e * np.cos(np.radians(lat)) / 1e3
    north_km = np.radians(dlat) * m_n / 1e3
    print(f"   longitude error: median {np.median(dlon):+.3f} deg (precession theory {np.median(pred_lon):+.3f} deg),"
          f" range {dlon.min():+.3f}..{dlon.max():+.3f} deg; east error median {np.median(east_km):+.1f} km")
    print(f"   latitude error: range {dlat.min():+.3f}..{dlat.max():+.3f} deg (theory {pred_lat.min():+.3f}..{pred_lat.max():+.3f});"
          f" |north error| median {np.median(np.abs(north_km)):.1f} km")
    print(f"   rigorous on the same frames: max {sep_arcsec(lat, lon, ours.latitude_deg, ours.longitude_deg).max():.1e}\"")

    print("== 5. throughput (median of 3 runs, one process)")
    n = 20000
    lat, lon, t = sites(rng, n, hi=parse_utc_ns("2027-01-01T00:00:00Z"))
    z = icrs_zenith_from_site(lat, lon, t)
    inv = n / median_time(lambda: site_from_icrs_zenith(z.ra_deg, z.dec_deg, t))
    fwd = n / median_time(lambda: icrs_zenith_from_site(lat, lon, t))
    k = 200
    loop = k / median_time(lambda: [site_from_icrs_zenith(float(z.ra_deg[i]), float(z.dec_deg[i]), int(t[i])) for i in range(k)])
    from astropy import units as u
    from astropy.coordinates import AltAz, EarthLocation, SkyCoord

    at = astropy_time_from_utc_ns(t)
    loc = EarthLocation.from_geodetic(lon * u.deg, lat * u.deg)
    sky = n / median_time(lambda: SkyCoord(AltAz(alt=90 * u.deg * np.ones(n), az=0 * u.deg * np.ones(n), obstime=at,
                                                    location=loc)).icrs)
    print(f"   inverse (ICRS zenith -> site), vectorised: {inv:10.0f} /s")
    print(f"   forward (site -> ICRS zenith), vectorised: {fwd:10.0f} /s")
    print(f"   baseline: inverse one call per fix:        {loop:10.0f} /s   (vectorised is {inv / loop:.0f}x)")
    print(f"   baseline: astropy SkyCoord AltAz -> ICRS:  {sky:10.0f} /s   (forward is {fwd / sky:.1f}x)")


if __name__ == "__main__":
    main()
