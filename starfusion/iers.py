"""Earth orientation (UT1-UTC, polar motion) from the IERS tables shipped offline.

The tables come from the ``astropy-iers-data`` package (IERS finals2000A:
final values, rapid values and about a year of predictions). Nothing is
downloaded at run time: astropy's automatic downloads are switched off here,
so every part of starfusion that uses astropy works offline.

Outside the table UT1-UTC is not known. While leap seconds steer UTC
(|UT1-UTC| < 0.9 s; they end by 2035, CGPM 2022 Resolution 4) we take 0 with
the 1-sigma of a uniform spread over +-0.9 s; after 2035 the 1-sigma grows by
``DUT1_DRIFT_S_PER_YEAR`` (the excess length of day has stayed within about
3 ms over the last century: at most ~1.1 s of UT1 a year). Either way we warn
(``EarthOrientationWarning``) and callers widen their covariance with
``dut1_sigma_s``. The same holds for polar motion (0 +- 0.3").

Times before 1960 (UTC did not exist: a "UTC" stamp then has no defined
relation to the Earth's rotation) and from 2100 on (past ERFA's Earth
ephemeris, 1900-2100, and any knowledge of UT1) are refused with
``TimeInputError``: no honest covariance can be given for them.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from astropy.utils import iers as _astropy_iers

from starfusion.earth import ARCSEC_TO_RAD
from starfusion.errors import EarthOrientationWarning, TimeInputError

# Offline by design: the bundled tables are the source; see module docstring.
_astropy_iers.conf.auto_download = False
_astropy_iers.conf.auto_max_age = None

# UTC is steered so that |UT1-UTC| < 0.9 s; uniform over that range.
DUT1_SIGMA_UNKNOWN_S = 0.9 / np.sqrt(3.0)
# UTC MJDs of the span a time is accepted in: UTC began on 1960-01-01; ERFA's
# Earth ephemeris (epv00) ends on 2100-01-01.
UTC_FIRST_MJD = 36934.0
LAST_MJD = 88069.0
# Leap seconds end by 2035-01-01; after it UT1-UTC drifts, by at most ~3 ms a day.
LEAP_SECONDS_END_MJD = 64328.0
DUT1_DRIFT_S_PER_YEAR = 1.1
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
    _check_span((jd1 - 2400000.5) + jd2)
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
    e_dut1 = np.where(unknown_ut1, dut1_sigma_unknown_s(mjd), e_dut1)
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
            f"UT1-UTC taken as 0 +- {float(np.max(e_dut1[unknown_ut1])):.2f} s "
            f"({15.0 * float(np.max(e_dut1[unknown_ut1])):.1f}\" of longitude) and "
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


def dut1_sigma_unknown_s(mjd_utc) -> np.ndarray:
    """1-sigma of UT1-UTC where the table does not reach: +-0.9 s uniform, growing after leap seconds end."""
    years_after = np.maximum(np.asarray(mjd_utc, dtype=np.float64) - LEAP_SECONDS_END_MJD, 0.0) / 365.25
    return np.hypot(DUT1_SIGMA_UNKNOWN_S, DUT1_DRIFT_S_PER_YEAR * years_after)


def _check_span(mjd: np.ndarray) -> None:
    bad = (mjd < UTC_FIRST_MJD) | (mjd >= LAST_MJD) | ~np.isfinite(mjd)
    if not np.any(bad):
        return
    first = float(np.ravel(mjd)[np.flatnonzero(np.ravel(bad))[0]])
    when = _mjd_to_date(first) if np.isfinite(first) else "not a time"
    if first < UTC_FIRST_MJD:
        why = "UTC began on 1960-01-01: an earlier stamp has no defined relation to the Earth's rotation"
    else:
        why = ("neither UT1-UTC nor the Earth ephemeris ERFA uses (1900-2100) is known from 2100 on, "
               "so no honest uncertainty can be given")
    raise TimeInputError(f"time {when} is outside 1960-01-01 .. 2099-12-31 ({why}): pass a UTC time in that span")


def _mjd_to_date(mjd: float) -> str:
    import datetime as dt

    return (dt.date(1858, 11, 17) + dt.timedelta(days=int(mjd))).isoformat()
