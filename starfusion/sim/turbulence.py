"""Turbulence as the field models it: Dryden gust velocities and a vehicle's response to them.

Pure math for the simulator's truth (``flight.make_trajectory(turbulence=...)``); no I/O.

Gusts are the air's velocity in the flight-path axes: along the horizontal track, across it to the
right, and up (m/s; zero mean: no steady wind). Dryden's spectra (MIL-F-8785C, MIL-HDBK-1797),
one-sided, per rad/s of time frequency for a vehicle flying through the frozen field at airspeed V:

    Phi_u(w) = sigma_u^2 (2 L_u / (pi V)) / (1 + (L_u w / V)^2)
    Phi_v(w) = sigma_v^2 (L_v / (pi V)) (1 + 3 (L_v w / V)^2) / (1 + (L_v w / V)^2)^2   (w likewise)

Intensities and scale lengths from height above ground and severity (``dryden_parameters``):

- below 1000 ft: L_w = h, L_u = L_v = h / (0.177 + 0.000823 h)^1.2 (h in ft), sigma_w = 0.1 W20,
  sigma_u = sigma_v = sigma_w / (0.177 + 0.000823 h)^0.4, W20 (the wind at 20 ft) 15, 30 and 45 kt
  for light, moderate and severe;
- above 2000 ft: L = 1750 ft on every axis, sigma from MIL-F-8785C's figure of the intensity
  exceeded with probability 1e-2 (light), 1e-3 (moderate) and 1e-5 (severe) against altitude;
- in between, linear in height.

The time series (``dryden_gusts``) are the spectra's shaping filters discretised exactly over each
step, with the state kept at unit stationary variance, so that the intensity and the time
constants L / V may change along the flight (climbs, speed changes) without transients.

The vehicle's response (``gust_response``) is a linear model per profile, in the same axes:

- fixed wing: an updraft raises the angle of attack and the lift (plunge time constant
  tau_w = 2 (W/S) / (g rho V C_L_alpha), 0.4-0.6 s for the profile's 700 N/m^2 at 50-70 m/s), so
  does a head gust through the lift's square law (2 g / V per m/s of airspeed); side gusts push
  across the track over ``SIDE_TAU_S``; the autopilot holds airspeed (the ground speed follows the
  along-track gust over ``AIRSPEED_HOLD_TAU_S``), altitude and track (PID, slow: 0.15 and 0.1 rad/s);
- multirotor: the air drags the vehicle (``drag_per_s`` of the profile, per m/s of air-relative
  velocity; 2x vertically) and its position hold pulls it back (PID, 0.6 and 1 rad/s).

Turbulence angular rates (p_g, q_g, r_g) are not modelled: the attitude follows the path
(``flight``'s attitude physics).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from starfusion import earth
from starfusion.errors import InputError

FT_M = 0.3048
KT_M_S = 1852.0 / 3600.0
G_M_S2 = earth.STANDARD_GRAVITY_M_S2

SEVERITIES = ("light", "moderate", "severe")
_W20_KT = {"light": 15.0, "moderate": 30.0, "severe": 45.0}
# MIL-F-8785C figure 7: intensity (ft/s) against altitude (ft) exceeded with probability
# 1e-2 (light), 1e-3 (moderate), 1e-5 (severe)
_POE_ALT_FT = np.array([500.0, 1750.0, 3750.0, 7500.0, 15000.0, 25000.0, 35000.0, 45000.0, 55000.0, 65000.0,
                        75000.0, 80000.0])
_POE_SIGMA_FT_S = {
    "light": np.array([6.6, 6.9, 7.4, 6.7, 4.6, 2.7, 0.4, 0.0, 0.0, 0.0, 0.0, 0.0]),
    "moderate": np.array([8.6, 9.6, 10.6, 10.1, 8.0, 6.6, 5.0, 4.2, 2.7, 0.0, 0.0, 0.0]),
    "severe": np.array([15.6, 17.6, 23.0, 23.6, 22.1, 20.0, 16.0, 15.1, 12.1, 7.9, 6.2, 5.1]),
}
_LOW_FT, _HIGH_FT, _L_HIGH_FT, _MIN_HEIGHT_FT = 1000.0, 2000.0, 1750.0, 10.0

# fixed wing: wing loading, lift slope; side-force and autopilot time constants and rates
WING_LOADING_N_M2 = 700.0
LIFT_SLOPE_PER_RAD = 5.0
SIDE_TAU_S = 2.0
AIRSPEED_HOLD_TAU_S = 5.0
ALTITUDE_HOLD_RAD_S = 0.15
TRACK_HOLD_RAD_S = 0.1
# multirotor position hold (horizontal, vertical); the holds are PID with three poles at -w
POSITION_HOLD_RAD_S = (0.6, 1.0)


@dataclass(frozen=True)
class DrydenParameters:
    """Intensities (m/s, 1-sigma) and scale lengths (m) along, across and up; arrays over time."""

    sigma_m_s: np.ndarray  # (..., 3)
    length_m: np.ndarray  # (..., 3)


def check_severity(severity: str) -> str:
    if severity not in SEVERITIES:
        raise InputError(f"turbulence {severity!r}: pass one of {', '.join(SEVERITIES)} (or calm)")
    return severity


def check_turbulence(profile: str, turbulence: str, turbulence_m_s2: float) -> None:
    """Refuse Dryden turbulence where it does not apply: an unknown severity, the ship, or together
    with the sinusoid gusts of ``turbulence_m_s2``."""
    if turbulence == "calm":
        return
    check_severity(turbulence)
    if profile == "ship":
        raise InputError("Dryden turbulence is for the drone and the fixed wing: a ship's seaway is not modelled by "
                         "it; pass turbulence_m_s2 (sinusoid gusts) for the ship")
    if turbulence_m_s2 > 0:
        raise InputError(f"turbulence={turbulence!r} and turbulence_m_s2={turbulence_m_s2}: pass one of them")


def dryden_parameters(height_agl_m, severity: str) -> DrydenParameters:
    """Dryden's intensities and scale lengths at heights above ground (see the module notes)."""
    check_severity(severity)
    h = np.maximum(np.asarray(height_agl_m, dtype=np.float64) / FT_M, _MIN_HEIGHT_FT)
    hl = np.minimum(h, _LOW_FT)
    den = 0.177 + 0.000823 * hl
    sigma_w_lo = 0.1 * _W20_KT[severity] * KT_M_S
    lo_sigma = np.stack((sigma_w_lo / den**0.4, sigma_w_lo / den**0.4, np.full_like(h, sigma_w_lo)), axis=-1)
    lo_len = np.stack((hl / den**1.2, hl / den**1.2, hl), axis=-1) * FT_M
    hi = np.interp(h, _POE_ALT_FT, _POE_SIGMA_FT_S[severity]) * FT_M
    hi_sigma = np.stack((hi, hi, hi), axis=-1)
    hi_len = np.full(h.shape + (3,), _L_HIGH_FT * FT_M)
    f = np.clip((h - _LOW_FT) / (_HIGH_FT - _LOW_FT), 0.0, 1.0)[..., None]
    return DrydenParameters((1 - f) * lo_sigma + f * hi_sigma, (1 - f) * lo_len + f * hi_len)


def dryden_psd(omega_rad_s, airspeed_m_s: float, sigma_m_s, length_m) -> np.ndarray:
    """One-sided Dryden spectra (m/s)^2 per rad/s at time frequencies ``omega_rad_s``: (..., 3)
    along (longitudinal form), across and up (transverse form), for one airspeed, sigma and L."""
    w = np.asarray(omega_rad_s, dtype=np.float64)[..., None]
    s = np.asarray(sigma_m_s, dtype=np.float64)
    L = np.asarray(length_m, dtype=np.float64)
    x = (L * w / airspeed_m_s) ** 2
    lon = s**2 * 2.0 * L / (math.pi * airspeed_m_s) / (1.0 + x)
    tra = s**2 * L / (math.pi * airspeed_m_s) * (1.0 + 3.0 * x) / (1.0 + x) ** 2
    return np.concatenate((lon[..., :1], tra[..., 1:]), axis=-1)


def dryden_gusts(dt_s: float, airspeed_m_s, params: DrydenParameters, rng: np.random.Generator) -> np.ndarray:
    """Gust velocities (N, 3), m/s, along / across / up, at N steps of ``dt_s`` (airspeed and
    parameters given per step). Longitudinal: a unit first-order Gauss-Markov process (time
    constant T = L / V); transverse: two cascaded lags of T whose combination sqrt(3) x1 + (1 -
    sqrt(3)) x2 has Dryden's transverse spectrum, its stationary covariance [[1, 1/2], [1/2, 1/2]]
    independent of T; each step exact (transition and noise covariance of the continuous filter)."""
    v = np.maximum(np.asarray(airspeed_m_s, dtype=np.float64), 0.5)
    L = np.asarray(params.length_m, dtype=np.float64)
    n = len(v)
    if L.shape != (n, 3):
        raise InputError(f"dryden parameters for {L.shape[0]} steps, airspeed for {n}: pass one per step")
    h = dt_s * v[:, None] / L  # dt / T per axis
    a = np.exp(-h)
    noise = rng.standard_normal((n, 5))
    out = np.empty((n, 3))
    # along: x <- a x + sqrt(1 - a^2) n
    la = np.sqrt(1.0 - a[:, 0] ** 2)
    x = float(rng.standard_normal())
    # across, up: z <- a [[1, 0], [h, 1]] z + chol(P - Phi P Phi^T) n
    q11 = 1.0 - a[:, 1:] ** 2
    q12 = 0.5 - a[:, 1:] ** 2 * (h[:, 1:] + 0.5)
    q22 = 0.5 - a[:, 1:] ** 2 * (h[:, 1:] ** 2 + h[:, 1:] + 0.5)
    l11 = np.sqrt(q11)
    l21 = q12 / np.maximum(l11, 1e-300)
    l22 = np.sqrt(np.maximum(q22 - l21**2, 0.0))
    z1 = rng.standard_normal(2)
    z2 = 0.5 * z1 + 0.5 * rng.standard_normal(2)  # stationary start: var 1/2, cov 1/2
    c1, c2 = math.sqrt(3.0) / math.sqrt(2.0), (1.0 - math.sqrt(3.0)) / math.sqrt(2.0)
    # plain floats: the recursion is sequential, and numpy's per-call cost would dominate it
    cols = [c.tolist() for c in (a[:, 0], la, a[:, 1], a[:, 2], h[:, 1], h[:, 2], l11[:, 0], l11[:, 1],
                                 l21[:, 0], l21[:, 1], l22[:, 0], l22[:, 1])]
    nz = noise.T.tolist()
    xs, vs, ws = [0.0] * n, [0.0] * n, [0.0] * n
    p1, q1 = float(z1[0]), float(z1[1])  # x1 across, up
    p2, q2 = float(z2[0]), float(z2[1])  # x2 across, up
    for k, (au, lu, av, aw, hv, hw, m11v, m11w, m21v, m21w, m22v, m22w) in enumerate(zip(*cols)):
        x = au * x + lu * nz[0][k]
        p2 = av * (hv * p1 + p2) + m21v * nz[1][k] + m22v * nz[3][k]
        q2 = aw * (hw * q1 + q2) + m21w * nz[2][k] + m22w * nz[4][k]
        p1 = av * p1 + m11v * nz[1][k]
        q1 = aw * q1 + m11w * nz[2][k]
        xs[k], vs[k], ws[k] = x, c1 * p1 + c2 * p2, c1 * q1 + c2 * q2
    out[:, 0], out[:, 1], out[:, 2] = xs, vs, ws
    return out * np.asarray(params.sigma_m_s, dtype=np.float64)


def air_density_kg_m3(height_m) -> np.ndarray:
    """ISA troposphere density at geometric height (m; below 11 km)."""
    h = np.clip(np.asarray(height_m, dtype=np.float64), -500.0, 11000.0)
    return 1.225 * (1.0 - 2.25577e-5 * h) ** 4.25588


@dataclass(frozen=True)
class GustResponse:
    """The vehicle's departure from its calm path, flight-path axes (along, across, up), per step:
    velocity (N, 3) m/s and displacement (N, 3) m; the air's velocity it flew through (N, 3); and
    the part of its acceleration its controls steered (N, 3) m/s^2 (a fixed wing banks and pulls
    for its track and altitude holds)."""

    velocity_m_s: np.ndarray
    displacement_m: np.ndarray
    air_velocity_m_s: np.ndarray
    steered_m_s2: np.ndarray


def gust_response(kind: str, dt_s: float, airspeed_m_s, height_m, gusts_m_s: np.ndarray,
                  drag_per_s: float = 0.15) -> GustResponse:
    """The response of a ``kind`` ("fixed_wing" or "multirotor") vehicle to gusts (N, 3) flown through
    at N steps of ``dt_s`` (see the module notes). The calm path's state at the first step is kept."""
    g = np.asarray(gusts_m_s, dtype=np.float64)
    n = len(g)
    v_air = np.maximum(np.asarray(airspeed_m_s, dtype=np.float64), 1.0)
    vel = np.zeros((n, 3))
    pos = np.zeros((n, 3))
    steer = np.zeros((n, 3))
    if kind == "fixed_wing":
        tau_w = 2.0 * WING_LOADING_N_M2 / (G_M_S2 * air_density_kg_m3(height_m) * v_air * LIFT_SLOPE_PER_RAD)
    elif kind != "multirotor":
        raise InputError(f"gust response for {kind!r}: pass fixed_wing or multirotor")
    # sub-steps keep the fastest time constant (the plunge, ~0.4 s) resolved; plain floats (sequential)
    sub = max(1, int(math.ceil(dt_s / 0.02)))
    h = dt_s / sub
    fixed = kind == "fixed_wing"
    taus = tau_w.tolist() if fixed else [0.0] * n
    lift = (2.0 * G_M_S2 / v_air).tolist()
    wh, wz = POSITION_HOLD_RAD_S
    wc, wu = (TRACK_HOLD_RAD_S, ALTITUDE_HOLD_RAD_S) if fixed else (wh, wz)

    def hold(w, x, v, i):  # PID with poles at -w (three): no offset under a steady push
        return -3.0 * w * v - 3.0 * w * w * x - w**3 * i

    va = vc = vu = pa = pc = pu = ia = ic = iu = 0.0
    for k, (ga, gc, gu) in enumerate(g.tolist()):
        vel[k] = (va, vc, vu)  # the state at step k, then on to step k + 1 under its gust
        pos[k] = (pa, pc, pu)
        tw, lk = taus[k], lift[k]
        for j in range(sub):
            sc, su = hold(wc, pc, vc, ic), hold(wu, pu, vu, iu)
            if fixed:
                sa = 0.0  # the airspeed hold lets the ground speed go with the air
                aa = (ga - va) / AIRSPEED_HOLD_TAU_S
                ac = (gc - vc) / SIDE_TAU_S + sc
                au = (gu - vu) / tw + lk * (va - ga) + su  # va - ga: airspeed above trim, more lift
            else:
                sa = hold(wh, pa, va, ia)
                aa = drag_per_s * (ga - va) + sa
                ac = drag_per_s * (gc - vc) + sc
                au = 2.0 * drag_per_s * (gu - vu) + su
            if j == 0:
                steer[k] = (sa, sc, su)
            # semi-implicit Euler: velocity first, then the position from it
            va, vc, vu = va + h * aa, vc + h * ac, vu + h * au
            pa, pc, pu = pa + h * va, pc + h * vc, pu + h * vu
            ia, ic, iu = ia + h * pa, ic + h * pc, iu + h * pu
    return GustResponse(vel, pos, g, steer)
