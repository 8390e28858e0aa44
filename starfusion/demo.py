"""The README demo: the zenith reduction on built-in cases, rigorous vs. the paper's method.

Each case starts from a known site and instant, computes the ICRS direction a
plate solver would report for the zenith (forward reduction), then reduces it
back with both methods and prints how far each lands from the true site.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import TextIO

import numpy as np

from starfusion.errors import EarthOrientationWarning
from starfusion.reduction import icrs_zenith_from_site, radii_of_curvature_m, site_from_icrs_zenith
from starfusion.timeutil import parse_utc_ns


@dataclass(frozen=True)
class DemoCase:
    name: str
    latitude_deg: float
    longitude_deg: float
    time_utc: str


CASES = (
    DemoCase("USNO, Washington DC", 38.9217, -77.0669, "2018-07-10T03:21:13Z"),
    DemoCase("Greenwich", 51.4769, -0.0005, "2024-01-15T22:00:00Z"),
    DemoCase("Mauna Kea", 19.8207, -155.4681, "2026-03-20T10:00:00Z"),
    DemoCase("Paranal", -24.6272, -70.4039, "2021-06-01T04:00:00Z"),
    DemoCase("Tromso (beyond IERS table)", 69.6492, 18.9553, "2030-01-01T00:00:00Z"),
)

SIGMA_ARCSEC = 1.0  # a good plate solution
TIME_SIGMA_S = 0.001


def _error_ne_m(lat_true, lon_true, lat, lon):
    m_n, m_e = radii_of_curvature_m(lat_true)
    dlon = (lon - lon_true + 180.0) % 360.0 - 180.0
    return np.radians(lat - lat_true) * m_n, np.radians(dlon) * m_e * np.cos(np.radians(lat_true))


def run_demo(out: TextIO) -> None:
    out.write("starfusion demo: zenith reduction, rigorous (ERFA + IERS) vs. the paper's USNO method\n")
    out.write(f"direction sigma {SIGMA_ARCSEC}\" per axis, clock sigma {TIME_SIGMA_S * 1e3:.0f} ms\n\n")
    header = f"{'case':28s} {'UTC':20s} {'RA zenith':>10s} {'Dec':>9s} | {'rigorous err':>12s} {'1-sigma N/E':>13s} | {'paper N err':>11s} {'paper E err':>11s}"
    out.write(header + "\n" + "-" * len(header) + "\n")
    for case in CASES:
        t_ns = parse_utc_ns(case.time_utc)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", EarthOrientationWarning)
            z = icrs_zenith_from_site(case.latitude_deg, case.longitude_deg, t_ns)
            rig = site_from_icrs_zenith(z.ra_deg, z.dec_deg, t_ns, sigma_arcsec=SIGMA_ARCSEC, time_sigma_s=TIME_SIGMA_S)
        usno = site_from_icrs_zenith(z.ra_deg, z.dec_deg, t_ns, method="usno")
        rn, re = _error_ne_m(case.latitude_deg, case.longitude_deg, rig.latitude_deg, rig.longitude_deg)
        un, ue = _error_ne_m(case.latitude_deg, case.longitude_deg, usno.latitude_deg, usno.longitude_deg)
        flag = " *" if caught else ""
        out.write(
            f"{case.name:28s} {case.time_utc:20s} {float(z.ra_deg):10.5f} {float(z.dec_deg):+9.5f} | "
            f"{np.hypot(rn, re) * 1e3:9.3f} mm {float(rig.sigma_north_m):5.0f}/{float(rig.sigma_east_m):<5.0f} m | "
            f"{un / 1e3:+8.2f} km {ue / 1e3:+8.2f} km{flag}\n"
        )
    out.write(
        "\n* outside the bundled IERS table: UT1-UTC unknown, taken as 0 +- 0.52 s, so the east sigma widens.\n"
        "The paper's method treats the J2000 (ICRS) direction as the zenith of date and UT1 as UTC:\n"
        "precession alone moves the zenith by ~50\"/year since 2000, i.e. tens of km by the 2020s.\n"
    )
