"""Barometric pressure <-> height in the ICAO standard atmosphere (pure numpy).

Troposphere only (valid from about -5 km to 11 km): temperature falls linearly
from T0 = 288.15 K at a lapse rate L = 0.0065 K/m, so

    p(h) = P0 * (1 - L h / T0) ** (g0 / (R L)),   g0 / (R L) = 5.25588

with P0 = 101325 Pa, g0 = 9.80665 m/s^2, R = 287.05287 J/(kg K) (ICAO Doc
7488). ``h`` is the standard-atmosphere (pressure) altitude.

Heights here are what a real barometer calls *pressure altitude*: the height
at which the standard atmosphere has the measured pressure. It differs from
the geodetic height above the WGS84 ellipsoid by the weather (actual sea-level
pressure and temperature, i.e. QNH and the temperature error, tens of metres
and drifting over hours) and by the geoid undulation (tens of metres). The
simulator treats the standard-atmosphere height as geodetic height plus a
slowly drifting offset; that offset is what a fusion estimator's baro bias
state absorbs.
"""

from __future__ import annotations

import numpy as np

from starfusion.earth import STANDARD_GRAVITY_M_S2
from starfusion.errors import InputError

P0_PA = 101325.0  # sea-level standard pressure
T0_K = 288.15  # sea-level standard temperature
LAPSE_K_M = 0.0065  # tropospheric temperature lapse rate
G0_M_S2 = STANDARD_GRAVITY_M_S2  # the ICAO atmosphere is defined with standard gravity
R_AIR_J_KG_K = 287.05287  # specific gas constant of dry air (ICAO)
EXPONENT = G0_M_S2 / (R_AIR_J_KG_K * LAPSE_K_M)  # 5.25588
TROPOPAUSE_M = 11000.0  # upper limit of the model's validity
_H_ZERO_P_M = T0_K / LAPSE_K_M  # 44330.8 m: where the linear law reaches 0 K / 0 Pa


def _finite(name: str, values, unit: str, what: str) -> np.ndarray:
    a = np.asarray(values, dtype=np.float64)
    bad = ~np.isfinite(a)
    if bad.any():
        v = a.reshape(-1)[int(np.flatnonzero(bad.reshape(-1))[0])]
        raise InputError(f"{name} {v} {unit}: pass finite {what}")
    return a


def _pressure(p_pa) -> np.ndarray:
    p = _finite("pressure", p_pa, "Pa", "pressures in Pa (e.g. 101325 at sea level, not hPa)")
    nonpos = p <= 0
    if nonpos.any():
        v = p.reshape(-1)[int(np.flatnonzero(nonpos.reshape(-1))[0])]
        raise InputError(f"pressure {v} Pa: pass positive pressures in Pa (e.g. 101325 at sea level, not hPa)")
    return p


def pressure_pa_from_height_m(h_m):
    """Standard-atmosphere pressure (Pa) at height ``h_m`` (m); scalar or array in, same out."""
    h = _finite("height", h_m, "m", "heights in m")
    high = h >= _H_ZERO_P_M
    if high.any():
        v = h.reshape(-1)[int(np.flatnonzero(high.reshape(-1))[0])]
        raise InputError(f"height {v} m: the tropospheric standard atmosphere is valid below {TROPOPAUSE_M:.0f} m; pass a lower height")
    p = P0_PA * (1.0 - LAPSE_K_M * h / T0_K) ** EXPONENT
    return float(p) if np.ndim(p) == 0 else p


def height_m_from_pressure_pa(p_pa):
    """Standard-atmosphere (pressure) altitude (m) at pressure ``p_pa`` (Pa); exact inverse of
    ``pressure_pa_from_height_m``. Raises InputError for non-finite or non-positive pressure."""
    p = _pressure(p_pa)
    h = (T0_K / LAPSE_K_M) * (1.0 - (p / P0_PA) ** (1.0 / EXPONENT))
    return float(h) if np.ndim(h) == 0 else h


def height_sigma_m_from_pressure_sigma_pa(p_pa, sigma_pa):
    """1-sigma height (m) of a pressure ``p_pa`` known to ``sigma_pa`` (Pa), to first order:
    |dh/dp| sigma = R T(p) / (g0 p) sigma (about 0.083 m/Pa at sea level)."""
    p = _pressure(p_pa)
    s = _finite("pressure sigma", sigma_pa, "Pa", "non-negative sigmas in Pa")
    if (s < 0).any():
        v = s.reshape(-1)[int(np.flatnonzero((s < 0).reshape(-1))[0])]
        raise InputError(f"pressure sigma {v} Pa: pass a non-negative 1-sigma in Pa")
    dh_dp = (T0_K / (LAPSE_K_M * EXPONENT * P0_PA)) * (p / P0_PA) ** (1.0 / EXPONENT - 1.0)
    out = dh_dp * s
    return float(out) if np.ndim(out) == 0 else out
