"""Flight truth on the rotating WGS84 Earth: drone, fixed-wing and ship trajectories.

``make_trajectory`` builds a deterministic (seeded) flight from a profile's
segments (take-off/climb, cruise legs, coordinated turns, orbits, climbs and
descents, speed changes; for the ship also roll/pitch/yaw sway and heave).
The result is a smooth function of time that can be sampled at any rate:

- position: a quintic spline of ECEF position through a kinematic model
  integrated at a fine internal step (0.1 s, ship 0.2 s); velocity and
  acceleration are the spline's derivatives, so the three agree exactly;
- attitude: ``ecef_R_body = ecef_R_ned(lat, lon) @ ned_R_body(roll, pitch,
  yaw)`` with the Euler angles (ZYX: yaw, then pitch, then roll, relative to
  local NED at the geodetic position) as quintic splines; the angular rate
  ``omega_ib_body`` is derived analytically (Euler rates + transport rate +
  Earth rate), so an ideal gyro and the attitude agree exactly.

Frames: body axes are FRD (x forward, y right, z down); ``a_R_b`` maps frame
b to frame a (docs/conventions.md). Positions are WGS84 geodetic (ellipsoid
normal); sea level is the ellipsoid (no geoid). No steady wind; Dryden
turbulence (``turbulence=``, ``sim.turbulence``) moves the air about zero and the
vehicle with it (``wind_ned_m_s``).

Attitude physics: the fixed-wing flies coordinated (no sideslip, no side
force): the body y axis is normal to both velocity and specific force, so the
bank angle is the one of the lift vector, with the nose an angle of attack
(proportional to the load factor) above the velocity; in Dryden turbulence the
bank and the load factor are those of the plan and the autopilot's holds (a
gust's side force is sideslip, its lift the air's change of the angle of
attack). The multirotor points its thrust (specific force minus linear drag of
the air-relative velocity) along body -z and yaws to its course; its response
to gusts is taken in axes fixed at its start heading (it may hover). The ship
keeps its heading and sways about it; its accelerometers see the side forces
that implies.

Time: ``t_s`` counts seconds since the flight start; ``t0_utc_ns`` (integer ns
of POSIX UTC) is the start, so ``t_utc_ns = t0_utc_ns + round(t_s * NS_PER_S)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.interpolate import BSpline, make_interp_spline

from starfusion import earth
from starfusion.errors import InputError, TimeInputError
from starfusion.strapdown import NavState
from starfusion.timeutil import NS_PER_S

PROFILES = ("small_drone", "fixed_wing", "ship")
MAX_DURATION_S = 24.0 * 3600.0
# Beyond this latitude the NED-based attitude representation degenerates.
MAX_FLIGHT_LATITUDE_DEG = 80.0
_G = earth.STANDARD_GRAVITY_M_S2


# --- smooth pulses ----------------------------------------------------------------


def _smoothstep(x: np.ndarray) -> np.ndarray:
    """C3 step 0 -> 1 on [0, 1] (septic); its integral over [0, 1] is 1/2."""
    x = np.clip(x, 0.0, 1.0)
    return x**4 * (35.0 - 84.0 * x + 70.0 * x * x - 20.0 * x**3)


def _smoothstep_integral(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x**5 * (7.0 - 14.0 * x + 10.0 * x * x - 2.5 * x**3)


def _pulse_integral(t: np.ndarray, start: float, duration: float, ramp: float) -> np.ndarray:
    """Integral from -inf to t of a unit pulse on [start, start + duration] with smooth ramps."""
    tau = min(ramp, 0.5 * duration)
    tt = t - start
    out = np.where(tt <= 0.0, 0.0, tau * _smoothstep_integral(tt / tau))
    out = np.where(tt > tau, 0.5 * tau + (tt - tau), out)
    tail = tt > duration - tau
    out = np.where(tail, (duration - tau) - tau * _smoothstep_integral((duration - tt) / tau), out)
    return np.where(tt >= duration, duration - tau, out)


@dataclass(frozen=True)
class FlightSegment:
    """One manoeuvre: a smooth pulse of turn rate, vertical rate or acceleration.

    Rates ramp up over ``ramp_s`` (C3), hold, and ramp down over ``ramp_s``
    before ``start_s + duration_s``; the change they make (heading, height,
    speed) is ``rate x (duration_s - ramp_s)``. Straight, level, constant-speed
    flight is the absence of segments. Times are seconds since the flight start
    (a segment may start before 0 when the flight begins mid-manoeuvre).
    """

    kind: str
    start_s: float
    duration_s: float
    ramp_s: float
    turn_rate_deg_s: float = 0.0
    vertical_rate_m_s: float = 0.0
    acceleration_m_s2: float = 0.0

    @property
    def end_s(self) -> float:
        return self.start_s + self.duration_s


def _segment(kind, start, change, rate, ramp, channel) -> FlightSegment:
    """Segment that changes a channel by ``change`` at a peak ``rate`` (same sign handling)."""
    rate = math.copysign(abs(rate), change)
    if abs(change / rate) < ramp:
        # Too small a change for two full ramps at this rate: keep the ramps, lower the peak.
        rate = change / ramp
    duration = abs(change / rate) + ramp
    kw = {channel: rate}
    return FlightSegment(kind=kind, start_s=float(start), duration_s=float(duration), ramp_s=float(ramp), **kw)


def _channel(t: np.ndarray, segments, attr: str, scale: float = 1.0) -> np.ndarray:
    """Change of a channel since t = 0 (integral of its pulses)."""
    out = np.zeros_like(t)
    for s in segments:
        amp = getattr(s, attr)
        if amp == 0.0:
            continue
        i = _pulse_integral(t, s.start_s, s.duration_s, s.ramp_s)
        out += amp * scale * (i - _pulse_integral(np.zeros(1), s.start_s, s.duration_s, s.ramp_s))
    return out


# --- profile plans -------------------------------------------------------------------


@dataclass(frozen=True)
class _Plan:
    speed0_m_s: float
    height0_m: float  # above the start height
    segments: tuple[FlightSegment, ...]
    attitude: str  # "multirotor", "fixed_wing", "ship"
    params: dict = field(default_factory=dict)


def _speed_at(t: float, v0: float, segments) -> float:
    return v0 + float(_channel(np.array([t]), segments, "acceleration_m_s2")[0])


def _plan_small_drone(rng: np.random.Generator, duration_s: float) -> _Plan:
    segs: list[FlightSegment] = []
    altitude = rng.uniform(80.0, 120.0)
    segs.append(_segment("takeoff", 0.0, altitude, 3.0, 2.0, "vertical_rate_m_s"))
    t = segs[-1].end_s + 3.0  # hover
    cruise = rng.uniform(10.0, 15.0)
    segs.append(_segment("accelerate", t, cruise, 2.0, 1.5, "acceleration_m_s2"))
    t = segs[-1].end_s + rng.uniform(5.0, 15.0)
    speed, height = cruise, altitude
    while t < duration_s:
        kind = rng.choice(["cruise", "turn", "orbit", "climb", "speed"], p=[0.25, 0.3, 0.15, 0.2, 0.1])
        if kind == "cruise":
            t += rng.uniform(20.0, 90.0)
            continue
        if kind == "turn":
            bank = math.radians(rng.uniform(10.0, 20.0))
            angle = math.copysign(rng.uniform(45.0, 180.0), rng.choice([-1.0, 1.0]))
            rate = math.degrees(_G * math.tan(bank) / speed)
            segs.append(_segment("turn", t, angle, rate, 2.0, "turn_rate_deg_s"))
        elif kind == "orbit":
            # At most 25 deg of tilt from the centripetal acceleration.
            radius = max(rng.uniform(40.0, 80.0), speed**2 / (_G * math.tan(math.radians(25.0))))
            angle = math.copysign(360.0 * rng.integers(1, 3), rng.choice([-1.0, 1.0]))
            segs.append(_segment("orbit", t, angle, math.degrees(speed / radius), 2.0, "turn_rate_deg_s"))
        elif kind == "climb":
            target = rng.uniform(60.0, 150.0)
            if abs(target - height) < 10.0:
                continue
            kind = "climb" if target > height else "descent"
            segs.append(_segment(kind, t, target - height, 2.0, 2.0, "vertical_rate_m_s"))
            height = target
        else:
            target = rng.uniform(10.0, 15.0)
            segs.append(_segment("speed", t, target - speed, 1.0, 1.5, "acceleration_m_s2"))
            speed = target
        t = segs[-1].end_s + rng.uniform(5.0, 30.0)
    return _Plan(0.0, 0.0, tuple(segs), "multirotor", {"drag_per_s": rng.uniform(0.12, 0.2)})


def _plan_fixed_wing(rng: np.random.Generator, duration_s: float) -> _Plan:
    segs: list[FlightSegment] = []
    v0 = rng.uniform(50.0, 58.0)
    h0 = 50.0  # just after lift-off, already climbing
    cruise_alt = rng.uniform(1000.0, 3000.0)
    climb_rate = rng.uniform(5.0, 7.0)
    ramp = 4.0  # roll-in and speed changes
    # Pitch changes are gentle (< 0.08 g of vertical acceleration), so a level-off
    # during a 28 deg turn stays below 30 deg of bank.
    v_ramp = 15.0
    # Starts one ramp before t = 0 so the climb is established at t = 0.
    climb = _segment("climb", -v_ramp, cruise_alt - h0 + 0.5 * climb_rate * v_ramp, climb_rate, v_ramp, "vertical_rate_m_s")
    segs.append(climb)
    speed = rng.uniform(55.0, 70.0)
    segs.append(_segment("accelerate", climb.end_s, speed - v0, 0.5, ramp, "acceleration_m_s2"))
    speed_segs = [segs[-1]]
    # Altitude and speed changes during cruise.
    t, height = segs[-1].end_s + rng.uniform(120.0, 600.0), cruise_alt
    while t < duration_s:
        if rng.uniform() < 0.6:
            target = rng.uniform(1000.0, 3000.0)
            if abs(target - height) > 200.0:
                kind = "climb" if target > height else "descent"
                segs.append(_segment(kind, t, target - height, rng.uniform(3.0, 5.0), v_ramp, "vertical_rate_m_s"))
                height = target
        else:
            target = rng.uniform(50.0, 70.0)
            speed_segs.append(_segment("speed", t, target - speed, 0.5, ramp, "acceleration_m_s2"))
            segs.append(speed_segs[-1])
            speed = target
        t = segs[-1].end_s + rng.uniform(300.0, 900.0)
    # Turns and orbits throughout, the climb included (climbing turns).
    t = rng.uniform(20.0, 60.0)
    while t < duration_s:
        if rng.uniform() < 0.2:
            bank = math.radians(rng.uniform(20.0, 28.0))
            angle = 360.0 * rng.integers(1, 3)
            kind = "orbit"
        else:
            bank = math.radians(rng.uniform(15.0, 28.0))
            angle = rng.uniform(60.0, 200.0)
            kind = "turn"
        angle = math.copysign(angle, rng.choice([-1.0, 1.0]))
        # Bank = atan(v x turn rate / g): size the rate for the fastest speed during the turn
        # (a speed change may overlap it), so the bank never exceeds the drawn value.
        v = _speed_at(t, v0, speed_segs)
        for _ in range(2):
            seg = _segment(kind, t, angle, math.degrees(_G * math.tan(bank) / v), ramp, "turn_rate_deg_s")
            window = np.linspace(seg.start_s, seg.end_s, 50)
            v = float(np.max(v0 + _channel(window, speed_segs, "acceleration_m_s2")))
        segs.append(_segment(kind, t, angle, math.degrees(_G * math.tan(bank) / v), ramp, "turn_rate_deg_s"))
        t = segs[-1].end_s + rng.uniform(30.0, 120.0)
    segs.sort(key=lambda s: s.start_s)
    return _Plan(v0, h0, tuple(segs), "fixed_wing", {"alpha_1g_rad": math.radians(rng.uniform(2.0, 4.0))})


def _plan_ship(rng: np.random.Generator, duration_s: float) -> _Plan:
    segs: list[FlightSegment] = []
    v0 = rng.uniform(7.0, 9.0)
    speed = v0
    t = rng.uniform(60.0, 300.0)
    while t < duration_s:
        if rng.uniform() < 0.75:
            angle = math.copysign(rng.uniform(20.0, 120.0), rng.choice([-1.0, 1.0]))
            segs.append(_segment("turn", t, angle, rng.uniform(0.3, 0.8), 20.0, "turn_rate_deg_s"))
        else:
            target = rng.uniform(6.0, 10.0)
            segs.append(_segment("speed", t, target - speed, 0.05, 10.0, "acceleration_m_s2"))
            speed = target
        t = segs[-1].end_s + rng.uniform(300.0, 1200.0)
    def comp(amp_lo, amp_hi, period_lo, period_hi):
        # (amplitude, period s, phase rad) of one sinusoid
        return (rng.uniform(amp_lo, amp_hi), rng.uniform(period_lo, period_hi), rng.uniform(0.0, 2.0 * math.pi))

    d = math.radians(1.0)
    sway = {
        "roll_rad": [comp(2.0 * d, 5.0 * d, 8.0, 14.0), comp(0.5 * d, 1.5 * d, 4.0, 7.0)],
        "pitch_rad": [comp(0.5 * d, 1.5 * d, 5.0, 9.0), comp(0.2 * d, 0.5 * d, 3.0, 5.0)],
        "yaw_rad": [comp(0.2 * d, 0.8 * d, 10.0, 20.0)],
        "heave_m": [comp(0.3, 1.0, 6.0, 10.0)],
    }
    return _Plan(v0, 0.0, tuple(segs), "ship", {"sway": sway})


_PLANNERS = {"small_drone": _plan_small_drone, "fixed_wing": _plan_fixed_wing, "ship": _plan_ship}
_KNOT_S = {"small_drone": 0.1, "fixed_wing": 0.1, "ship": 0.2, "stationary": 1.0}


# gusts: sinusoids with periods log-uniform over this band (s), so the spline knots resolve them
GUST_PERIODS_S = (2.0, 30.0)
GUST_COMPONENTS = 8


def _gusts(rng: np.random.Generator, rms_m_s2: float) -> list[tuple[float, float, float]]:
    """(acceleration amplitude m/s^2, angular frequency rad/s, phase) of one axis's gusts, RMS rms_m_s2."""
    periods = np.exp(rng.uniform(*np.log(GUST_PERIODS_S), GUST_COMPONENTS))
    amp = rms_m_s2 * math.sqrt(2.0 / GUST_COMPONENTS)
    return [(amp, 2.0 * math.pi / float(p), float(rng.uniform(0.0, 2.0 * math.pi))) for p in periods]


def _integrated(t: np.ndarray, gusts, order: int) -> np.ndarray:
    """The gusts' acceleration integrated ``order`` times (1: a speed, 2: a displacement), 0 at t = 0."""

    def at(tt: np.ndarray) -> np.ndarray:
        out = np.zeros_like(tt)
        for amp, w, phase in gusts:
            # d/dt of -cos/w is sin; d2/dt2 of -sin/w^2 is sin
            out += (-amp / w * np.cos(w * tt + phase)) if order == 1 else (-amp / w**2 * np.sin(w * tt + phase))
        return out

    return at(t) - at(np.zeros(1))[0]  # the calm flight's start state is kept


def _sway(t: np.ndarray, components) -> np.ndarray:
    out = np.zeros_like(t)
    for amp, period, phase in components:
        out += amp * np.sin(2.0 * math.pi * t / period + phase)
    return out


# --- truth -------------------------------------------------------------------------


@dataclass(frozen=True)
class TruthSamples:
    """Trajectory truth at sample times (first axis time). Frames: docs/conventions.md.

    position_ecef_m, velocity_ecef_m_s, acceleration_ecef_m_s2: kinematics in
      the Earth-fixed frame (velocity and acceleration relative to ECEF).
    ecef_R_body: body (FRD) -> ECEF. omega_ib_body_rad_s: angular velocity of
      the body w.r.t. inertial space, in body axes (what an ideal gyro reads).
    latitude_deg, longitude_deg, height_m: geodetic WGS84.
    roll_deg, pitch_deg, yaw_deg: ZYX Euler angles of ``ned_R_body`` (yaw from
      north through east, pitch nose up, roll right wing down); yaw in [0, 360).
    """

    t_s: np.ndarray
    t_utc_ns: np.ndarray
    position_ecef_m: np.ndarray
    velocity_ecef_m_s: np.ndarray
    acceleration_ecef_m_s2: np.ndarray
    ecef_R_body: np.ndarray
    omega_ib_body_rad_s: np.ndarray
    latitude_deg: np.ndarray
    longitude_deg: np.ndarray
    height_m: np.ndarray
    roll_deg: np.ndarray
    pitch_deg: np.ndarray
    yaw_deg: np.ndarray

    @property
    def velocity_ned_m_s(self) -> np.ndarray:
        c_en = earth.ecef_R_ned(self.latitude_deg, self.longitude_deg)
        return np.einsum("kji,kj->ki", c_en, self.velocity_ecef_m_s)

    def nav_state(self, index: int = 0) -> NavState:
        """The truth at one sample as a strapdown ``NavState`` (e.g. to initialise one)."""
        return NavState(
            t_s=float(self.t_s[index]),
            position_ecef_m=self.position_ecef_m[index],
            velocity_ecef_m_s=self.velocity_ecef_m_s[index],
            ecef_R_body=self.ecef_R_body[index],
        )


def ned_R_body_from_euler(roll_rad, pitch_rad, yaw_rad) -> np.ndarray:
    """ned_R_body = Rz(yaw) Ry(pitch) Rx(roll), (..., 3, 3); angles in radians."""
    cr, sr = np.cos(roll_rad), np.sin(roll_rad)
    cp, sp = np.cos(pitch_rad), np.sin(pitch_rad)
    cy, sy = np.cos(yaw_rad), np.sin(yaw_rad)
    return np.stack(
        (
            np.stack((cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr), -1),
            np.stack((sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr), -1),
            np.stack((-sp, cp * sr, cp * cr), -1),
        ),
        -2,
    )


def euler_from_ned_R_body(ned_R_body) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(roll, pitch, yaw) in radians of ``ned_R_body`` (inverse of ``ned_R_body_from_euler``)."""
    c = np.asarray(ned_R_body)
    roll = np.arctan2(c[..., 2, 1], c[..., 2, 2])
    pitch = np.arcsin(np.clip(-c[..., 2, 0], -1.0, 1.0))
    yaw = np.arctan2(c[..., 1, 0], c[..., 0, 0])
    return roll, pitch, yaw


@dataclass(frozen=True, eq=False)
class Trajectory:
    """A flight as a smooth function of time; ``sample(t_s)`` evaluates the truth.

    Valid for ``0 <= t_s <= duration_s`` (seconds since the start at
    ``t0_utc_ns``). ``segments`` lists the manoeuvres (for reports and tests).
    """

    profile: str
    t0_utc_ns: int
    duration_s: float
    seed: int | None
    start_latitude_deg: float
    start_longitude_deg: float
    start_height_m: float
    start_heading_deg: float
    segments: tuple[FlightSegment, ...]
    _origin_ecef_m: np.ndarray = field(repr=False)
    _position: BSpline = field(repr=False)
    _velocity: BSpline = field(repr=False)
    _acceleration: BSpline = field(repr=False)
    _euler: BSpline = field(repr=False)
    _euler_rate: BSpline = field(repr=False)
    _wind: BSpline | None = field(default=None, repr=False)

    def wind_ned_m_s(self, t_s) -> np.ndarray:
        """The air's velocity (N, 3) in NED, m/s, at times ``t_s`` (zero in calm air and with the
        sinusoid gusts of ``turbulence_m_s2``, which move the vehicle, not the air)."""
        t = np.clip(np.atleast_1d(np.asarray(t_s, dtype=np.float64)), 0.0, self.duration_s)
        return np.zeros((len(t), 3)) if self._wind is None else self._wind(t)

    def sample(self, t_s) -> TruthSamples:
        """Truth at times ``t_s`` (seconds since the start, 1-D array or scalar)."""
        t = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
        if t.ndim != 1:
            raise InputError(f"t_s must be a 1-D array of seconds, got shape {t.shape}")
        if not np.all(np.isfinite(t)):
            raise InputError("t_s contains NaN or infinity: pass seconds since the flight start")
        tol = 1e-9 * max(1.0, self.duration_s)
        if t.size and (t.min() < -tol or t.max() > self.duration_s + tol):
            raise InputError(
                f"t_s spans [{t.min():.6g}, {t.max():.6g}] s but the trajectory covers [0, {self.duration_s:.6g}] s"
            )
        t = np.clip(t, 0.0, self.duration_s)
        r = self._origin_ecef_m + self._position(t)
        v = self._velocity(t)
        a = self._acceleration(t)
        lat_deg, lon_deg, h = earth.geodetic_from_ecef(r)
        c_en = earth.ecef_R_ned(lat_deg, lon_deg)
        v_ned = np.einsum("kji,kj->ki", c_en, v)
        lat = np.radians(lat_deg)
        m_h = earth.meridian_radius_m(lat_deg) + h
        n_h = earth.prime_vertical_radius_m(lat_deg) + h
        sl, cl = np.sin(lat), np.cos(lat)
        om = earth.WGS84_OMEGA_RAD_S
        # Angular rate of NED w.r.t. inertial (Earth rate + transport rate), in NED.
        omega_in_ned = np.stack(
            (om * cl + v_ned[:, 1] / n_h, -v_ned[:, 0] / m_h, -om * sl - v_ned[:, 1] * sl / (cl * n_h)), axis=-1
        )
        e = self._euler(t)
        ed = self._euler_rate(t)
        roll, pitch, yaw = e[:, 0], e[:, 1], e[:, 2]
        rd, pd, yd = ed[:, 0], ed[:, 1], ed[:, 2]
        c_nb = ned_R_body_from_euler(roll, pitch, yaw)
        sr, cr, sp, cp = np.sin(roll), np.cos(roll), np.sin(pitch), np.cos(pitch)
        omega_nb_body = np.stack((rd - yd * sp, pd * cr + yd * sr * cp, -pd * sr + yd * cr * cp), axis=-1)
        omega_ib_body = np.einsum("kji,kj->ki", c_nb, omega_in_ned) + omega_nb_body
        t_ns = np.int64(self.t0_utc_ns) + np.round(t * NS_PER_S).astype(np.int64)
        return TruthSamples(
            t_s=t,
            t_utc_ns=t_ns,
            position_ecef_m=r,
            velocity_ecef_m_s=v,
            acceleration_ecef_m_s2=a,
            ecef_R_body=c_en @ c_nb,
            omega_ib_body_rad_s=omega_ib_body,
            latitude_deg=lat_deg,
            longitude_deg=lon_deg,
            height_m=h,
            roll_deg=np.degrees(roll),
            pitch_deg=np.degrees(pitch),
            yaw_deg=np.degrees(yaw) % 360.0,
        )


# --- construction --------------------------------------------------------------------


def _check_number(name: str, value, lo: float, hi: float, hint: str) -> float:
    if isinstance(value, bool):
        raise InputError(f"{name}={value!r}: pass a number{hint}")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name}={value!r}: pass a number{hint}") from None
    if not math.isfinite(v):
        raise InputError(f"{name}={value!r} is not finite: pass a number{hint}")
    if not lo <= v <= hi:
        raise InputError(f"{name}={value!r} is outside [{lo}, {hi}]{hint}")
    return v


def _check_duration(duration_s) -> float:
    hint = f" (seconds, 0 < duration <= {MAX_DURATION_S:.0f})"
    d = _check_number("duration_s", duration_s, -math.inf, math.inf, hint)
    if d <= 0.0:
        raise InputError(f"duration_s={duration_s!r}: pass a positive number of seconds")
    if d > MAX_DURATION_S:
        raise InputError(f"duration_s={duration_s!r}: pass at most {MAX_DURATION_S:.0f} s (24 h)")
    return d


def _check_t0(t0_utc_ns) -> int:
    if isinstance(t0_utc_ns, bool) or not isinstance(t0_utc_ns, (int, np.integer)):
        raise TimeInputError(
            f"t0_utc_ns={t0_utc_ns!r}: pass integer ns since the POSIX epoch (UTC), "
            "e.g. starfusion.timeutil.parse_utc_ns('2026-03-20T21:00:00Z')"
        )
    return int(t0_utc_ns)


def _check_seed(seed) -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InputError(f"seed={seed!r}: pass a non-negative integer (flights are deterministic for a seed)")
    return int(seed)


def _integrate_geodetic(t, speed, heading_rad, height, lat0_rad, lon0_rad):
    """Latitude and longitude along a path of horizontal speed and course (trapezoid, two passes)."""
    v_n = speed * np.cos(heading_rad)
    v_e = speed * np.sin(heading_rad)
    dt = np.diff(t)
    lat = np.full_like(t, lat0_rad)
    for _ in range(2):
        lat_deg = np.degrees(lat)
        rate = v_n / (earth.meridian_radius_m(lat_deg) + height)
        lat = lat0_rad + np.concatenate(([0.0], np.cumsum(0.5 * dt * (rate[1:] + rate[:-1]))))
    lat_deg = np.degrees(lat)
    rate = v_e / ((earth.prime_vertical_radius_m(lat_deg) + height) * np.cos(lat))
    lon = lon0_rad + np.concatenate(([0.0], np.cumsum(0.5 * dt * (rate[1:] + rate[:-1]))))
    return lat, lon


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _build(
    profile: str,
    plan: _Plan,
    duration_s: float,
    lat0_deg: float,
    lon0_deg: float,
    height0_m: float,
    heading0_deg: float,
    t0_utc_ns: int,
    seed,
    euler_override=None,
    turbulence_m_s2: float = 0.0,
    turbulence: str = "calm",
) -> Trajectory:
    dt = _KNOT_S[profile]
    n = int(math.ceil(duration_s / dt)) + 6  # a few knots past the end keep the spline ends away
    t = np.arange(n) * dt
    segs = plan.segments
    speed = plan.speed0_m_s + _channel(t, segs, "acceleration_m_s2")
    heading = math.radians(heading0_deg) + _channel(t, segs, "turn_rate_deg_s", math.pi / 180.0)
    height = height0_m + plan.height0_m + _channel(t, segs, "vertical_rate_m_s")
    if plan.attitude == "ship":
        height = height + _sway(t, plan.params["sway"]["heave_m"]) - _sway(np.zeros(1), plan.params["sway"]["heave_m"])[0]
    if turbulence_m_s2 > 0:
        # gusts along the track, across it and vertically, each of RMS turbulence_m_s2 (a stream
        # of its own: the flight's plan and every other random draw stay those of the calm flight)
        g_rng = np.random.default_rng([int(seed), PROFILES.index(profile) if profile in PROFILES else 9, 101])
        along, across, up = (_gusts(g_rng, turbulence_m_s2) for _ in range(3))
        speed = speed + _integrated(t, along, 1)
        # a lateral acceleration a turns the course at a / v
        heading = heading + _integrated(t, across, 1) / np.maximum(speed, 1.0)
        height = height + _integrated(t, up, 2)
    wind_n = np.zeros((n, 3))
    steered_n = steered_lateral_n = np.zeros((n, 3))
    r_calm = d_n = None
    if turbulence != "calm":
        # Dryden gusts and the vehicle's response (sim.turbulence), a random stream of their own
        from starfusion.sim import turbulence as turb

        kind = "multirotor" if plan.attitude == "multirotor" else "fixed_wing"
        t_rng = np.random.default_rng([int(seed), PROFILES.index(profile) if profile in PROFILES else 9, 102])
        gusts = turb.dryden_gusts(dt, speed, turb.dryden_parameters(height - height0_m, turbulence), t_rng)
        resp = turb.gust_response(kind, dt, speed, height, gusts, plan.params.get("drag_per_s", 0.15))
        course = heading if kind == "fixed_wing" else np.full(n, heading[0])  # a hovering drone has no course
        axes = np.stack((np.stack((np.cos(course), np.sin(course), np.zeros(n)), -1),
                         np.stack((-np.sin(course), np.cos(course), np.zeros(n)), -1),
                         np.tile([0.0, 0.0, -1.0], (n, 1))), axis=-1)  # columns: along, across, up in NED
        wind_n = np.einsum("kij,kj->ki", axes, resp.air_velocity_m_s)
        steered_n = np.einsum("kij,kj->ki", axes, resp.steered_m_s2)
        steered_lateral_n = axes[:, :, 1] * resp.steered_m_s2[:, 1:2]
        if kind == "fixed_wing":
            # along the track a change of ground speed, across one of course, up one of height: the path
            # stays a flown one through the turns (an offset from the planned point would swing round)
            lat_c, lon_c = _integrate_geodetic(t, speed, heading, height, math.radians(lat0_deg), math.radians(lon0_deg))
            r_calm = earth.ecef_from_geodetic(np.degrees(lat_c), np.degrees(lon_c), height)
            speed = speed + resp.velocity_m_s[:, 0]
            heading = heading + resp.velocity_m_s[:, 1] / np.maximum(speed, 1.0)
            height = height + resp.displacement_m[:, 2]
        else:
            d_n = np.einsum("kij,kj->ki", axes, resp.displacement_m)
    if np.any(speed < -1e-9):
        raise InputError(f"profile {profile!r} planned a negative speed (internal error); try another seed")
    lat, lon = _integrate_geodetic(t, speed, heading, height, math.radians(lat0_deg), math.radians(lon0_deg))
    if profile != "stationary" and np.any(np.abs(np.degrees(lat)) > 89.0):
        raise InputError(
            f"the {profile} flight from latitude {lat0_deg} deg reaches within 1 deg of a pole, where the NED "
            "attitude representation degenerates: start further from the pole or fly for less time"
        )
    r = earth.ecef_from_geodetic(np.degrees(lat), np.degrees(lon), height)
    if d_n is not None:
        r = r + np.einsum("kij,kj->ki", earth.ecef_R_ned(np.degrees(lat), np.degrees(lon)), d_n)
    origin = r[0].copy()
    pos_spline = make_interp_spline(t, r - origin, k=5)
    vel_spline = pos_spline.derivative(1)
    acc_spline = pos_spline.derivative(2)

    if euler_override is not None:
        euler = euler_override(t)
    elif plan.attitude == "ship":
        sway = plan.params["sway"]
        yaw = heading + _sway(t, sway["yaw_rad"])
        euler = np.stack((_sway(t, sway["roll_rad"]), _sway(t, sway["pitch_rad"]), yaw), axis=-1)
    else:
        r_k = origin + pos_spline(t)
        v_k = vel_spline(t)
        a_k = acc_spline(t)
        lat_k, lon_k, _ = earth.geodetic_from_ecef(r_k)
        c_en = earth.ecef_R_ned(lat_k, lon_k)
        f_e = a_k + 2.0 * np.cross(earth.EARTH_RATE_ECEF_RAD_S, v_k) - earth.normal_gravity_ecef_m_s2(r_k)
        f_n = np.einsum("kji,kj->ki", c_en, f_e)
        v_n = np.einsum("kji,kj->ki", c_en, v_k)
        if plan.attitude == "fixed_wing":
            # banked for the plan's turns and the track hold; a side gust's push is sideslip, not a
            # bank, and a gust's lift the air's change of the angle of attack, not the body's: the
            # angle of attack is the one the plan and the holds set
            bank, load = f_n, f_n
            if r_calm is not None:
                calm = make_interp_spline(t, r_calm - origin, k=5)
                f_calm_e = (calm.derivative(2)(t) + 2.0 * np.cross(earth.EARTH_RATE_ECEF_RAD_S, calm.derivative(1)(t))
                            - earth.normal_gravity_ecef_m_s2(r_calm))
                f_calm = np.einsum("kji,kj->ki", c_en, f_calm_e)
                bank, load = f_calm + steered_lateral_n, f_calm + steered_n
            y = _unit(np.cross(v_n, bank))
            x0 = _unit(v_n)
            z0 = np.cross(x0, y)
            alpha = plan.params["alpha_1g_rad"] * np.linalg.norm(load, axis=-1) / _G
            x = np.cos(alpha)[:, None] * x0 - np.sin(alpha)[:, None] * z0
        else:  # multirotor: thrust = specific force minus (linear) drag, along body -z
            thrust = f_n + plan.params["drag_per_s"] * (v_n - wind_n)  # drag of the air-relative velocity
            z_ax = -_unit(thrust)
            fwd = np.stack((np.cos(heading), np.sin(heading), np.zeros_like(heading)), axis=-1)
            x = _unit(fwd - np.sum(fwd * z_ax, axis=-1, keepdims=True) * z_ax)
            y = np.cross(z_ax, x)
        z = np.cross(x, y)
        c_nb = np.stack((x, y, z), axis=-1)
        roll, pitch, yaw = euler_from_ned_R_body(c_nb)
        euler = np.stack((roll, pitch, np.unwrap(yaw)), axis=-1)
    euler_spline = make_interp_spline(t, euler, k=5)
    origin.setflags(write=False)
    return Trajectory(
        profile=profile,
        t0_utc_ns=t0_utc_ns,
        duration_s=float(duration_s),
        seed=seed,
        start_latitude_deg=float(lat0_deg),
        start_longitude_deg=float(lon0_deg),
        start_height_m=float(height0_m),
        start_heading_deg=float(heading0_deg),
        segments=tuple(s for s in segs if s.start_s < duration_s),
        _origin_ecef_m=origin,
        _position=pos_spline,
        _velocity=vel_spline,
        _acceleration=acc_spline,
        _euler=euler_spline,
        _euler_rate=euler_spline.derivative(1),
        _wind=make_interp_spline(t, wind_n, k=3) if turbulence != "calm" else None,
    )


def make_trajectory(
    profile: str,
    duration_s: float,
    start_lat_deg: float,
    start_lon_deg: float,
    start_heading_deg: float,
    seed: int,
    *,
    t0_utc_ns: int,
    start_height_m: float = 0.0,
    turbulence_m_s2: float = 0.0,
    turbulence: str = "calm",
) -> Trajectory:
    """A seeded flight of ``duration_s`` seconds for one of ``PROFILES``.

    - ``small_drone``: multirotor; vertical take-off to 80-120 m above the start
      height, 10-15 m/s, turns at 10-20 deg of tilt, orbits of 40-80 m radius,
      climbs and descents within 60-150 m.
    - ``fixed_wing``: starts just after lift-off (50 m up, 50-58 m/s, climbing
      5-7 m/s) to 1-3 km, then 50-70 m/s; coordinated turns and orbits at
      15-28 deg of bank (up to ~30 when levelling off in a turn), from the climb on; altitude and speed changes.
    - ``ship``: 7-9 m/s on the ellipsoid (sea level = ellipsoid), gentle turns
      (0.3-0.8 deg/s), roll 2-5 deg / 8-14 s, pitch 0.5-1.5 deg, heave 0.3-1 m.

    start_lat_deg / start_lon_deg: geodetic WGS84 (|lat| <= 80 deg);
    start_height_m: ellipsoidal height of the ground or sea at the start;
    start_heading_deg: from north through east. t0_utc_ns: flight start
    (integer ns of POSIX UTC). Same arguments, same flight.
    turbulence_m_s2: RMS gust acceleration along the track, across it and vertically, each
    (periods 2-30 s; 0 = calm air). The calm flight's plan is kept: only the gusts are added.
    turbulence: "calm", or Dryden turbulence "light", "moderate" or "severe" for the drone and the
    fixed wing (``sim.turbulence``: gusts for the height above the start and the airspeed, and the
    vehicle's response to them); the calm flight's plan is kept. Not with ``turbulence_m_s2``.
    """
    if profile not in _PLANNERS:
        raise InputError(f"profile {profile!r} is unknown: pass one of {', '.join(PROFILES)}")
    duration = _check_duration(duration_s)
    lat_max = MAX_FLIGHT_LATITUDE_DEG
    lat = _check_number("start_lat_deg", start_lat_deg, -lat_max, lat_max, " (geodetic degrees)")
    lon = _check_number("start_lon_deg", start_lon_deg, -360.0, 360.0, " (degrees east)")
    heading = _check_number("start_heading_deg", start_heading_deg, -360.0, 360.0, " (degrees from north through east)")
    h0 = _check_number("start_height_m", start_height_m, -500.0, 9000.0, " (metres above the WGS84 ellipsoid)")
    seed = _check_seed(seed)
    t0 = _check_t0(t0_utc_ns)
    turb = _check_number("turbulence_m_s2", turbulence_m_s2, 0.0, 5.0, " (RMS gust acceleration, m/s^2; 0 = calm)")
    from starfusion.sim.turbulence import check_turbulence

    check_turbulence(profile, turbulence, turb)
    plan = _PLANNERS[profile](np.random.default_rng([seed, PROFILES.index(profile)]), duration)
    return _build(profile, plan, duration, lat, lon, h0, heading, t0, seed, turbulence_m_s2=turb, turbulence=turbulence)


def make_stationary(
    latitude_deg: float,
    longitude_deg: float,
    height_m: float = 0.0,
    *,
    duration_s: float,
    t0_utc_ns: int,
    roll_deg: float = 0.0,
    pitch_deg: float = 0.0,
    yaw_deg: float = 0.0,
) -> Trajectory:
    """A body at rest on the Earth (profile "stationary"), e.g. a level mount or an IMU on a bench.

    Attitude is fixed w.r.t. local NED (ZYX Euler angles, degrees). Geodetic
    latitude within +-89.9 deg (NED is undefined at the poles).
    """
    lat = _check_number("latitude_deg", latitude_deg, -89.9, 89.9, " (geodetic degrees)")
    lon = _check_number("longitude_deg", longitude_deg, -360.0, 360.0, " (degrees east)")
    h0 = _check_number("height_m", height_m, -1.0e4, 1.0e5, " (metres above the WGS84 ellipsoid)")
    duration = _check_duration(duration_s)
    named = (("roll_deg", roll_deg), ("pitch_deg", pitch_deg), ("yaw_deg", yaw_deg))
    angles = [math.radians(_check_number(name, v, -360.0, 360.0, " (degrees)")) for name, v in named]
    if abs(angles[1]) >= math.radians(89.0):
        raise InputError(f"pitch_deg={pitch_deg!r}: pass |pitch| < 89 deg (Euler angles degenerate at +-90)")
    plan = _Plan(0.0, 0.0, (), "fixed")
    t0 = _check_t0(t0_utc_ns)
    return _build(
        "stationary", plan, duration, lat, lon, h0, math.degrees(angles[2]), t0, None,
        euler_override=lambda t: np.tile(np.array(angles), (t.size, 1)),
    )
