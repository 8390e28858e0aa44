"""Earth orientation (UT1-UTC, polar motion) from the IERS tables shipped offline.

The tables come from the ``astropy-iers-data`` package (IERS finals2000A:
final values, rapid values and about a year of predictions). Nothing is
downloaded at run time: astropy's automatic downloads are switched off here,
so every part of starfusion that uses astropy works offline.

Outside the table UT1-UTC is not known. UTC guarantees |UT1-UTC| < 0.9 s, so
we take 0 with the 1-sigma of a uniform spread over +-0.9 s and warn
(``EarthOrientationWarning``); callers widen their covariance with
``dut1_sigma_s``. The same holds for polar motion (0 +- 0.3").
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from astropy.utils import iers as _astropy_iers

from starfusion.errors import EarthOrientationWarning

# Offline by design: the bundled tables are the source; see module docstring.
_astropy_iers.conf.auto_download = False
_astropy_iers.conf.auto_max_age = None

ARCSEC_TO_RAD = np.pi / (180.0 * 3600.0)
# UTC is steered so that |UT1-UTC| < 0.9 s; uniform over that range.
DUT1_SIGMA_UNKNOWN_S = 0.9 / np.sqrt(3.0)
POLAR_MOTION_SIGMA_UNKNOWN_ARCSEC = 0.3
# Final (IERS B) values are good to ~10 us in UT1 and ~0.05 mas in polar motion.
DUT1_SIGMA_FLOOR_S = 1e-5
POLAR_MOTION_SIGMA_FLOOR_ARCSEC = 5e-5


@dataclass(frozen=True)
class EarthOrientation:
    """UT1-UTC and polar motion for each requested time (arrays, same shape as the times).

    source: "final", "rapid", "prediction" or "unknown" (outside the table).
    """

    dut1_s: np.ndarray
    dut1_sigma_s: np.ndarray
    xp_rad: np.ndarray
    yp_rad: np.ndarray
    polar_motion_sigma_rad: np.ndarray
    source: np.ndarray

    @property
    def in_table(self) -> np.ndarray:
        return self.source != "unknown"


@dataclass(frozen=True)
class _Table:
    table: object
    mjd: np.ndarray
    e_dut1_s: np.ndarray
    e_pm_arcsec: np.ndarray
    first_mjd: float
    last_mjd: float


@lru_cache(maxsize=1)
def _table() -> _Table:
    import astropy_iers_data

    t = _astropy_iers.IERS_A.open(astropy_iers_data.IERS_A_FILE)
    mjd = np.asarray(t["MJD"].value, dtype=np.float64)
    e_dut1 = np.asarray(t["e_UT1_UTC_A"].to_value("s"), dtype=np.float64)
    e_pm = np.hypot(
        np.asarray(t["e_PM_x_A"].to_value("arcsec")), np.asarray(t["e_PM_y_A"].to_value("arcsec"))
    ) / np.sqrt(2.0)
    ok = np.isfinite(np.asarray(t["UT1_UTC"].to_value("s")))
    return _Table(t, mjd, e_dut1, e_pm, float(mjd[ok][0]), float(mjd[ok][-1]))


def table_range_mjd() -> tuple[float, float]:
    """First and last UTC MJD covered by the bundled table (predictions included)."""
    tab = _table()
    return tab.first_mjd, tab.last_mjd


def earth_orientation(jd1_utc, jd2_utc, *, warn: bool = True) -> EarthOrientation:
    """Earth orientation at UTC two-part (quasi) Julian dates, vectorised."""
    tab = _table()
    jd1 = np.asarray(jd1_utc, dtype=np.float64)
    jd2 = np.asarray(jd2_utc, dtype=np.float64)
    t = tab.table
    dut1, st_ut1 = t.ut1_utc(jd1, jd2, return_status=True)
    pmx, pmy, st_pm = t.pm_xy(jd1, jd2, return_status=True)
    dut1 = np.asarray(dut1.to_value("s"), dtype=np.float64)
    xp = np.asarray(pmx.to_value("rad"), dtype=np.float64)
    yp = np.asarray(pmy.to_value("rad"), dtype=np.float64)
    st_ut1 = np.asarray(st_ut1)
    st_pm = np.asarray(st_pm)
    mjd = (jd1 - 2400000.5) + jd2
    e_dut1 = np.maximum(np.interp(mjd, tab.mjd, tab.e_dut1_s), DUT1_SIGMA_FLOOR_S)
    e_pm = np.maximum(np.interp(mjd, tab.mjd, tab.e_pm_arcsec), POLAR_MOTION_SIGMA_FLOOR_ARCSEC)
    # final (B) values are far better than the A-series errors say
    e_dut1 = np.where(st_ut1 == _astropy_iers.FROM_IERS_B, DUT1_SIGMA_FLOOR_S, e_dut1)
    e_pm = np.where(st_pm == _astropy_iers.FROM_IERS_B, POLAR_MOTION_SIGMA_FLOOR_ARCSEC, e_pm)

    unknown_ut1 = st_ut1 < 0
    unknown_pm = st_pm < 0
    dut1 = np.where(unknown_ut1, 0.0, dut1)
    e_dut1 = np.where(unknown_ut1, DUT1_SIGMA_UNKNOWN_S, e_dut1)
    xp = np.where(unknown_pm, 0.0, xp)
    yp = np.where(unknown_pm, 0.0, yp)
    e_pm = np.where(unknown_pm, POLAR_MOTION_SIGMA_UNKNOWN_ARCSEC, e_pm)

    source = np.select(
        [unknown_ut1, st_ut1 == _astropy_iers.FROM_IERS_A_PREDICTION, st_ut1 == _astropy_iers.FROM_IERS_A],
        ["unknown", "prediction", "rapid"],
        default="final",
    )
    if warn and np.any(unknown_ut1):
        first, last = table_range_mjd()
        warnings.warn(
            f"{int(np.count_nonzero(unknown_ut1))} time(s) outside the bundled IERS table "
            f"(MJD {first:.0f} to {last:.0f}, i.e. {_mjd_to_date(first)} to {_mjd_to_date(last)}): "
            f"UT1-UTC taken as 0 +- {DUT1_SIGMA_UNKNOWN_S:.2f} s (up to 13.5\" of longitude) and "
            f"polar motion as 0 +- {POLAR_MOTION_SIGMA_UNKNOWN_ARCSEC}\"; the covariance is widened. "
            "Update the table with: pip install -U astropy-iers-data",
            EarthOrientationWarning,
            stacklevel=2,
        )
    return EarthOrientation(
        dut1_s=dut1,
        dut1_sigma_s=e_dut1,
        xp_rad=xp,
        yp_rad=yp,
        polar_motion_sigma_rad=e_pm * ARCSEC_TO_RAD,
        source=np.asarray(source),
    )


def _mjd_to_date(mjd: float) -> str:
    import datetime as dt

    return (dt.date(1858, 11, 17) + dt.timedelta(days=int(mjd))).isoformat()
