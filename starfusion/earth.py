"""WGS84 Earth model for inertial work: geodesy, local frames, Earth rate, normal gravity.

Pure numpy; every function is vectorised over leading axes (``(..., 3)``
positions, ``(..., 3, 3)`` rotations). Frames and rotation names follow
docs/conventions.md: ``ecef`` is the WGS84 Earth-fixed frame, ``enu`` /
``ned`` are local level frames at a geodetic latitude and longitude, and
``ecef_R_enu`` maps ENU vectors to ECEF.

Gravity (``normal_gravity_ecef_m_s2``) is the exact closed form of the WGS84
normal field (the field of the rotating level ellipsoid, NIMA TR8350.2 ch. 4,
Heiskanen & Moritz ch. 2-7) in ellipsoidal-harmonic coordinates: no series
truncation, valid everywhere outside the ellipsoid. On the ellipsoid it
reproduces the defining equatorial and polar values (9.7803253359 /
9.8321849378 m/s^2) to ~1e-12 m/s^2 and is normal to the ellipsoid. It is the
model simulator and estimator share; the real Earth differs from it by
gravity anomalies (typically 1e-4 m/s^2) and by the deflection of the vertical,
which ``GravityModel`` can add as a constant tilt.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from starfusion.errors import InputError

# WGS84 defining constants (NIMA TR8350.2); a and f equal starfusion.reduction's.
WGS84_A_M = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_GM_M3_S2 = 3.986004418e14
WGS84_OMEGA_RAD_S = 7.292115e-5
# Derived.
WGS84_B_M = WGS84_A_M * (1.0 - WGS84_F)
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)
WGS84_EP2 = WGS84_E2 / (1.0 - WGS84_E2)
WGS84_LINEAR_ECCENTRICITY_M = math.sqrt(WGS84_A_M**2 - WGS84_B_M**2)
# Normal gravity on the ellipsoid (derived WGS84 values, TR8350.2 table 3.4).
WGS84_GAMMA_EQUATOR_M_S2 = 9.7803253359
WGS84_GAMMA_POLE_M_S2 = 9.8321849378
# Conventional "g" for expressing accelerations in g / ug / mg.
STANDARD_GRAVITY_M_S2 = 9.80665
ARCSEC_TO_RAD = math.pi / (180.0 * 3600.0)
RAD_TO_ARCSEC = 180.0 * 3600.0 / math.pi
MAS_TO_RAD = ARCSEC_TO_RAD / 1000.0

EARTH_RATE_ECEF_RAD_S = np.array([0.0, 0.0, WGS84_OMEGA_RAD_S])
EARTH_RATE_ECEF_RAD_S.setflags(write=False)


def earth_rate_ecef_rad_s() -> np.ndarray:
    """Angular velocity of ECEF w.r.t. inertial space, in ECEF (rad/s): (0, 0, omega)."""
    return EARTH_RATE_ECEF_RAD_S.copy()


def _finite(name: str, value, hint: str) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name} contains NaN or infinity: pass finite {hint}")
    return arr


def _check_latitude(latitude_deg) -> np.ndarray:
    lat = _finite("latitude_deg", latitude_deg, "degrees")
    if np.any(np.abs(lat) > 90.0):
        raise InputError(f"latitude {lat[np.abs(lat) > 90.0].ravel()[0]} deg is outside [-90, 90]: pass degrees")
    return lat


def _check_position(position_ecef_m) -> np.ndarray:
    r = _finite("position_ecef_m", position_ecef_m, "ECEF metres")
    if r.shape[-1:] != (3,):
        raise InputError(f"position_ecef_m has shape {r.shape}: pass (..., 3) ECEF metres")
    return r


# --- radii, geodetic <-> ECEF -------------------------------------------------


def meridian_radius_m(latitude_deg) -> np.ndarray:
    """WGS84 meridian (north-south) radius of curvature M at a geodetic latitude."""
    s2 = np.sin(np.radians(_check_latitude(latitude_deg))) ** 2
    return WGS84_A_M * (1.0 - WGS84_E2) / (1.0 - WGS84_E2 * s2) ** 1.5


def prime_vertical_radius_m(latitude_deg) -> np.ndarray:
    """WGS84 prime-vertical (east-west) radius of curvature N at a geodetic latitude."""
    s2 = np.sin(np.radians(_check_latitude(latitude_deg))) ** 2
    return WGS84_A_M / np.sqrt(1.0 - WGS84_E2 * s2)


def north_east_error_m(latitude_true_deg, longitude_true_deg, latitude_deg, longitude_deg) -> tuple[np.ndarray, np.ndarray]:
    """Small position differences (estimate - truth) as north and east metres at the true latitude."""
    lat0 = np.asarray(latitude_true_deg, dtype=np.float64)
    dlon = (np.asarray(longitude_deg) - longitude_true_deg + 180.0) % 360.0 - 180.0
    north = np.radians(np.asarray(latitude_deg) - lat0) * meridian_radius_m(lat0)
    east = np.radians(dlon) * prime_vertical_radius_m(lat0) * np.cos(np.radians(lat0))
    return north, east


def ecef_from_geodetic(latitude_deg, longitude_deg, height_m=0.0) -> np.ndarray:
    """Geodetic WGS84 latitude, longitude (deg) and ellipsoidal height (m) -> ECEF (..., 3) m."""
    lat = np.radians(_check_latitude(latitude_deg))
    lon = np.radians(_finite("longitude_deg", longitude_deg, "degrees"))
    h = _finite("height_m", height_m, "metres")
    lat, lon, h = np.broadcast_arrays(lat, lon, h)
    sl, cl = np.sin(lat), np.cos(lat)
    n = WGS84_A_M / np.sqrt(1.0 - WGS84_E2 * sl * sl)
    return np.stack(((n + h) * cl * np.cos(lon), (n + h) * cl * np.sin(lon), (n * (1.0 - WGS84_E2) + h) * sl), axis=-1)


def geodetic_from_ecef(position_ecef_m) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ECEF (..., 3) m -> geodetic latitude (deg), longitude (deg, [-180, 180)), height (m).

    Bowring's formula iterated on the reduced latitude: each pass shrinks the
    error by ~e^2 h / a or better, so three passes reach < 1e-12 rad (< 1e-5 mm)
    from -10 km to beyond 1000 km. The height formula stays exact at the poles.
    """
    r = _check_position(position_ecef_m)
    x, y, z = r[..., 0], r[..., 1], r[..., 2]
    p = np.hypot(x, y)
    a, b = WGS84_A_M, WGS84_B_M
    beta = np.arctan2(a * z, b * p)
    for _ in range(3):
        sb, cb = np.sin(beta), np.cos(beta)
        lat = np.arctan2(z + WGS84_EP2 * b * sb**3, p - WGS84_E2 * a * cb**3)
        beta = np.arctan2((1.0 - WGS84_F) * np.sin(lat), np.cos(lat))
    sl, cl = np.sin(lat), np.cos(lat)
    h = p * cl + z * sl - a * np.sqrt(1.0 - WGS84_E2 * sl * sl)
    lon = (np.degrees(np.arctan2(y, x)) + 180.0) % 360.0 - 180.0
    return np.degrees(lat), lon, h


# --- local level frames --------------------------------------------------------


def latitude_longitude_of_direction(direction_ecef) -> tuple[float, float]:
    """(latitude, longitude) in degrees of a unit ECEF direction: where it is the zenith.

    For a plumb-line direction these are astronomical latitude and longitude.
    """
    u = np.asarray(direction_ecef, dtype=np.float64)
    u = u / np.linalg.norm(u)
    return math.degrees(math.asin(float(np.clip(u[2], -1.0, 1.0)))), math.degrees(math.atan2(u[1], u[0]))


def ecef_R_enu(latitude_deg, longitude_deg) -> np.ndarray:
    """Rotation (..., 3, 3) from local ENU (east, north, up) to ECEF at a geodetic point.

    Columns are the east, north and up unit vectors in ECEF.
    """
    lat = np.radians(_check_latitude(latitude_deg))
    lon = np.radians(_finite("longitude_deg", longitude_deg, "degrees"))
    lat, lon = np.broadcast_arrays(lat, lon)
    sl, cl, so, co = np.sin(lat), np.cos(lat), np.sin(lon), np.cos(lon)
    zero = np.zeros_like(sl)
    east = np.stack((-so, co, zero), axis=-1)
    north = np.stack((-sl * co, -sl * so, cl), axis=-1)
    up = np.stack((cl * co, cl * so, sl), axis=-1)
    return np.stack((east, north, up), axis=-1)


def ecef_R_ned(latitude_deg, longitude_deg) -> np.ndarray:
    """Rotation (..., 3, 3) from local NED (north, east, down) to ECEF at a geodetic point."""
    enu = ecef_R_enu(latitude_deg, longitude_deg)
    return np.stack((enu[..., 1], enu[..., 0], -enu[..., 2]), axis=-1)


# --- normal gravity --------------------------------------------------------------

_E = WGS84_LINEAR_ECCENTRICITY_M


# q(u) = 0.5 [(1 + 3u^2/E^2) atan(E/u) - 3u/E] (Heiskanen & Moritz 2-57) loses ~5 digits to
# cancellation near the Earth (q ~ 7e-5 from terms ~ 18), so it is summed as its series in
# eps = E/u: q = sum_n c_n eps^(2n+1), c_n = 2 (-1)^(n+1) n / ((2n+1)(2n+3)), n >= 1.
_Q_TERMS = np.arange(1, 25)
_Q_COEF = 2.0 * (-1.0) ** (_Q_TERMS + 1) * _Q_TERMS / ((2 * _Q_TERMS + 1) * (2 * _Q_TERMS + 3))
_Q_DCOEF = _Q_COEF * (2 * _Q_TERMS + 1)
_Q_SERIES_MAX_EPS = 0.3  # 0.3^48 < 1e-25: the truncated series is exact to rounding


def _q_and_dq_du(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """q(u) of the normal potential and its derivative d q / d u."""
    eps = _E / u
    x = eps * eps
    q_poly = np.zeros_like(x)
    dq_poly = np.zeros_like(x)
    for c, c_d in zip(_Q_COEF[::-1], _Q_DCOEF[::-1]):  # Horner in eps^2
        q_poly = q_poly * x + c
        dq_poly = dq_poly * x + c_d
    eps3 = eps * x
    q_series = eps3 * q_poly
    dq_series = -eps3 * dq_poly / u
    if np.all(eps < _Q_SERIES_MAX_EPS):
        return q_series, dq_series
    # Deep inside the Earth (u < 1700 km): closed forms, precise enough there.
    at = np.arctan(eps)
    q_closed = 0.5 * ((1.0 + 3.0 * u * u / _E**2) * at - 3.0 * u / _E)
    dq_closed = 3.0 * u / _E**2 * at - (2.0 * _E**2 + 3.0 * u * u) / (_E * (u * u + _E**2))
    use = eps < _Q_SERIES_MAX_EPS
    return np.where(use, q_series, q_closed), np.where(use, dq_series, dq_closed)


def _q(u: np.ndarray) -> np.ndarray:
    return _q_and_dq_du(np.asarray(u, dtype=np.float64))[0]


_Q0 = float(_q(np.float64(WGS84_B_M)))


def _ellipsoidal_coordinates(r: np.ndarray):
    """Ellipsoidal-harmonic u (semi-minor axis of the confocal ellipsoid), sin/cos of reduced latitude."""
    x, y, z = r[..., 0], r[..., 1], r[..., 2]
    r2 = x * x + y * y + z * z
    d = r2 - _E**2
    u2 = 0.5 * (d + np.sqrt(d * d + 4.0 * _E**2 * z * z))
    u = np.sqrt(u2)
    s = np.sqrt(u2 + _E**2)
    sin_b = z / u
    cos_b = np.hypot(x, y) / s
    return u, s, sin_b, cos_b


def normal_potential_m2_s2(position_ecef_m) -> np.ndarray:
    """WGS84 normal gravity potential U (gravitational + centrifugal), m^2/s^2, closed form."""
    r = _check_position(position_ecef_m)
    u, s, sb, cb = _ellipsoidal_coordinates(r)
    w2 = WGS84_OMEGA_RAD_S**2
    return (
        WGS84_GM_M3_S2 / _E * np.arctan(_E / u)
        + 0.5 * w2 * WGS84_A_M**2 * (_q(u) / _Q0) * (sb * sb - 1.0 / 3.0)
        + 0.5 * w2 * s * s * cb * cb
    )


def _normal_gravity(r: np.ndarray) -> np.ndarray:
    u, s, sb, cb = _ellipsoidal_coordinates(r)
    x, y, z = r[..., 0], r[..., 1], r[..., 2]
    w2 = WGS84_OMEGA_RAD_S**2
    a2 = WGS84_A_M**2
    q, dq_du = _q_and_dq_du(u)
    du = -WGS84_GM_M3_S2 / (s * s) + 0.5 * w2 * a2 * (dq_du / _Q0) * (sb * sb - 1.0 / 3.0) + w2 * u * cb * cb
    # dU/dbeta = k cos(beta); the cos(beta) is folded into dr/dbeta so the poles are regular.
    k = w2 * sb * (a2 * q / _Q0 - s * s)
    g2 = u * u + _E**2 * sb * sb  # h_beta^2; h_u^2 = g2 / s^2
    cu = du * s * s / g2  # dU/du / h_u^2
    cbeta = k / g2
    gx = cu * u * x / (s * s) - cbeta * sb * x
    gy = cu * u * y / (s * s) - cbeta * sb * y
    gz = cu * z / u + cbeta * u * cb * cb
    return np.stack((gx, gy, gz), axis=-1)


def normal_gravity_ecef_m_s2(position_ecef_m) -> np.ndarray:
    """WGS84 normal gravity vector (gravitation + centrifugal) in ECEF, m/s^2, exact closed form.

    Gradient of the normal potential in ellipsoidal-harmonic coordinates; valid
    for any point outside the ellipsoid and down to a few km below it.
    """
    return _normal_gravity(_check_position(position_ecef_m))


def centrifugal_ecef_m_s2(position_ecef_m) -> np.ndarray:
    """Centrifugal acceleration -w_ie x (w_ie x r) of the Earth-fixed frame, m/s^2."""
    r = _check_position(position_ecef_m)
    w2 = WGS84_OMEGA_RAD_S**2
    return np.stack((w2 * r[..., 0], w2 * r[..., 1], np.zeros(r.shape[:-1])), axis=-1)


def normal_gravitation_ecef_m_s2(position_ecef_m) -> np.ndarray:
    """Gravitation of the WGS84 normal field (no centrifugal part), ECEF m/s^2."""
    r = _check_position(position_ecef_m)
    return _normal_gravity(r) - centrifugal_ecef_m_s2(r)


def normal_gravity_somigliana_m_s2(latitude_deg, height_m=0.0) -> np.ndarray:
    """Magnitude of normal gravity from Somigliana's formula plus the 2nd-order height series.

    Somigliana is exact on the ellipsoid; the height series (TR8350.2 eq. 4-3)
    is good to ~2e-7 m/s^2 up to 10 km. An independent check of
    ``normal_gravity_ecef_m_s2``, and enough where only |g| matters.
    """
    lat = np.radians(_check_latitude(latitude_deg))
    h = _finite("height_m", height_m, "metres")
    s2 = np.sin(lat) ** 2
    k = WGS84_B_M * WGS84_GAMMA_POLE_M_S2 / (WGS84_A_M * WGS84_GAMMA_EQUATOR_M_S2) - 1.0
    gamma0 = WGS84_GAMMA_EQUATOR_M_S2 * (1.0 + k * s2) / np.sqrt(1.0 - WGS84_E2 * s2)
    m = WGS84_OMEGA_RAD_S**2 * WGS84_A_M**2 * WGS84_B_M / WGS84_GM_M3_S2
    a = WGS84_A_M
    return gamma0 * (1.0 - 2.0 / a * (1.0 + WGS84_F + m - 2.0 * WGS84_F * s2) * h + 3.0 * h * h / (a * a))


def _rotate_small(v: np.ndarray, rotvec: np.ndarray) -> np.ndarray:
    """Rodrigues rotation of vectors v (..., 3) by rotation vectors (..., 3)."""
    theta = np.linalg.norm(rotvec, axis=-1, keepdims=True)
    safe = np.where(theta > 0.0, theta, 1.0)
    k = rotvec / safe
    kv = np.cross(k, v)
    return v * np.cos(theta) + kv * np.sin(theta) + k * np.sum(k * v, axis=-1, keepdims=True) * (1.0 - np.cos(theta))


@dataclass(frozen=True)
class GravityModel:
    """Gravity used by the simulator and the strapdown: WGS84 normal gravity, optionally deflected.

    deflection_xi_arcsec: north component of the deflection of the vertical,
      astronomical minus geodetic latitude (positive: the plumb-line zenith lies
      north of the ellipsoid normal).
    deflection_eta_arcsec: east component, (astronomical - geodetic longitude)
      x cos(latitude) (positive: zenith east of the normal).
    The deflection is constant over the region, applied as a rotation of the
    normal gravity vector about the local horizontal axes (magnitude kept), so
    that the plumb-line zenith moves ``xi`` north and ``eta`` east. On the
    ellipsoid this makes the astronomical latitude ``geodetic + xi`` and the
    longitude ``geodetic + eta / cos(lat)`` (docs/conventions.md).
    """

    deflection_xi_arcsec: float = 0.0
    deflection_eta_arcsec: float = 0.0

    def __post_init__(self) -> None:
        for name in ("deflection_xi_arcsec", "deflection_eta_arcsec"):
            v = getattr(self, name)
            try:
                f = float(v)
            except (TypeError, ValueError):
                raise InputError(f"{name}={v!r}: pass a number of arcseconds") from None
            if not math.isfinite(f) or abs(f) > 3600.0:
                raise InputError(f"{name}={v!r}: pass a finite deflection within +-3600 arcsec")
            object.__setattr__(self, name, f)

    @property
    def has_deflection(self) -> bool:
        return self.deflection_xi_arcsec != 0.0 or self.deflection_eta_arcsec != 0.0

    def gravity_ecef_m_s2(self, position_ecef_m) -> np.ndarray:
        """Gravity (what a plumb line feels: gravitation + centrifugal), ECEF m/s^2."""
        r = _check_position(position_ecef_m)
        g = _normal_gravity(r)
        if not self.has_deflection:
            return g
        lat, lon, _ = geodetic_from_ecef(r)
        rot = ecef_R_enu(lat, lon)
        # Rotation about -east by xi tips up toward north; about north by eta tips up toward east.
        rotvec_enu = np.array([-self.deflection_xi_arcsec, self.deflection_eta_arcsec, 0.0]) * ARCSEC_TO_RAD
        rotvec_ecef = rot @ rotvec_enu
        return _rotate_small(g, rotvec_ecef)

    def gravitation_ecef_m_s2(self, position_ecef_m) -> np.ndarray:
        """Gravitation (gravity minus the centrifugal part), ECEF m/s^2: what an ECEF strapdown adds."""
        r = _check_position(position_ecef_m)
        return self.gravity_ecef_m_s2(r) - centrifugal_ecef_m_s2(r)
