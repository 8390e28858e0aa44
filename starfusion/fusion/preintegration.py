"""IMU preintegration pieces of the graph: noise from a datasheet grade, the sample walker, the prediction.

Pure of the graph itself: what the estimator feeds GTSAM's
``CombinedImuFactorWithGravityVector`` between two keyframes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Sequence

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, G, V, X

from starfusion import earth
from starfusion.timeutil import NS_PER_S

# The random-walk bias's widening for scale factor and axis misalignment, as a share of their
# error at 1 g per sqrt(minute). 0.02 (until 2026-12) left the smoothed covariance
# conservative; 0.01 on the tuning flights (tactical 101-104, consumer 8-11): smoothed NEES
# 0.49 -> 0.97 and 1.8 -> 2.1 (flight means), consumer RMS better on all four, tactical
# 40 -> 43 m on average.
SCALE_FACTOR_WALK_PER_SQRT_MIN = 0.01
# specific-force changes smaller than this wait to add up before they widen the bias walk
# (``manoeuvre_bias_step_var``): over the 1 s interval means' noise (consumer MEMS ~0.001 m/s^2)
MANOEUVRE_DEADBAND_M_S2 = 0.05


@dataclass(frozen=True)
class ImuNoise:
    """Continuous-time IMU noise for preintegration (SI), e.g. from a grade's datasheet."""

    accel_noise_m_s2_rt_hz: float
    gyro_noise_rad_s_rt_hz: float
    accel_bias_rw_m_s2_rt_s: float
    gyro_bias_rw_rad_s_rt_s: float
    accel_turn_on_sigma_m_s2: float
    gyro_turn_on_sigma_rad_s: float
    # scale factor + axis misalignment (fraction): errors proportional to the
    # manoeuvre that a constant bias cannot follow
    accel_scale_error: float = 0.0
    gyro_scale_error: float = 0.0
    # the accelerometer's scale factor alone (fraction, 1-sigma per axis): ``manoeuvre_bias_step_var``
    accel_scale_factor: float = 0.0
    # extra accelerometer bias walk per body axis (added in quadrature)
    accel_bias_rw_axis_m_s2_rt_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    # in-run bias instability as a first-order Gauss-Markov process about the
    # turn-on bias: 1-sigma and correlation time (0: the random walk alone)
    accel_bias_gm_sigma_m_s2: float = 0.0
    gyro_bias_gm_sigma_rad_s: float = 0.0
    bias_correlation_time_s: float = 0.0

    @property
    def bias_gm_sigmas(self) -> np.ndarray:
        """Gauss-Markov 1-sigma per bias component (accelerometer x, y, z, gyro x, y, z)."""
        return np.r_[np.full(3, self.accel_bias_gm_sigma_m_s2), np.full(3, self.gyro_bias_gm_sigma_rad_s)]

    @classmethod
    def from_grade(cls, grade: str, bias_model: str = "random_walk") -> "ImuNoise":
        """Noise of a datasheet grade. bias_model "random_walk": the in-run bias as a random walk of
        the Gauss-Markov's short-term growth, widened for scale-factor and axis errors in manoeuvres;
        "gauss_markov": the same walk held to the turn-on value by the estimator's pull (bounded)."""
        from starfusion.sim.imu import imu_grade

        g = imu_grade(grade)
        tau = g.bias_correlation_time_s
        # Gauss-Markov bias (sigma, tau) as a random walk of the same short-term growth: q = 2 sigma^2 / tau.
        # Scale factor and axis misalignment act as extra bias in manoeuvres: folded in at 1 g.
        mis = math.radians(g.axis_misalignment_deg)
        sf_acc = earth.STANDARD_GRAVITY_M_S2 * (g.accel_scale_factor_ppm * 1e-6 + mis)
        q_gm = 2.0 * g.accel_bias_instability_m_s2**2 / tau
        gm = bias_model == "gauss_markov"
        if gm:
            # only what tilts the vertical per axis: misalignment on x/y, scale factor on z (along gravity)
            axis = SCALE_FACTOR_WALK_PER_SQRT_MIN * earth.STANDARD_GRAVITY_M_S2 * np.array([mis, mis, g.accel_scale_factor_ppm * 1e-6 + mis]) / math.sqrt(60.0)
            q_iso = q_gm
        else:
            axis = np.zeros(3)
            q_iso = q_gm + (SCALE_FACTOR_WALK_PER_SQRT_MIN * sf_acc) ** 2 / 60.0
        return cls(
            accel_noise_m_s2_rt_hz=g.accel_noise_m_s2_rt_hz,
            gyro_noise_rad_s_rt_hz=max(g.gyro_noise_rad_s_rt_hz, 1e-7),
            accel_bias_rw_m_s2_rt_s=math.sqrt(q_iso),
            gyro_bias_rw_rad_s_rt_s=math.sqrt(2.0 * g.gyro_bias_instability_rad_s**2 / tau) + 1e-7,
            accel_turn_on_sigma_m_s2=math.hypot(g.accel_turn_on_bias_m_s2, sf_acc),
            gyro_turn_on_sigma_rad_s=max(g.gyro_turn_on_bias_rad_s, 1e-6),
            accel_scale_error=g.accel_scale_factor_ppm * 1e-6 + mis,
            gyro_scale_error=g.gyro_scale_factor_ppm * 1e-6 + mis,
            accel_scale_factor=g.accel_scale_factor_ppm * 1e-6,
            accel_bias_rw_axis_m_s2_rt_s=tuple(float(a) for a in axis),
            accel_bias_gm_sigma_m_s2=g.accel_bias_instability_m_s2 if gm else 0.0,
            gyro_bias_gm_sigma_rad_s=g.gyro_bias_instability_rad_s if gm else 0.0,
            bias_correlation_time_s=tau if gm else 0.0,
        )


def gauss_markov_pull_scale(dt_s: float, tau_s: float, first: bool = False) -> float:
    """Sigma of the pull B(k) - C(k) towards the turn-on bias, in units of the Gauss-Markov sigma.

    The GM sequence g_k = phi g_k-1 + w (phi = exp(-dt/tau), var w = sigma^2 (1 - phi^2))
    has the information of a random walk of variance ~ var w / phi between keyframes (the
    IMU factor's, q dt with q = 2 sigma^2 / tau) plus a pull towards the mean at each
    keyframe of variance sigma^2 (1 + phi) / (1 - phi); the first keyframe's is
    sigma^2 (1 + phi). (The newest keyframe's exact pull would be the first's; it gets the
    interior one, a little less information, as it will have once the next one comes.)
    """
    phi = math.exp(-dt_s / tau_s)
    return math.sqrt(1.0 + phi) if first else math.sqrt((1.0 + phi) / (1.0 - phi))


def imu_params(noise: ImuNoise) -> gtsam.PreintegrationCombinedParams:
    p = gtsam.PreintegrationCombinedParams(np.zeros(3))  # gravitation comes from the G variables
    p.setAccelerometerCovariance(np.eye(3) * noise.accel_noise_m_s2_rt_hz**2)
    p.setGyroscopeCovariance(np.eye(3) * noise.gyro_noise_rad_s_rt_hz**2)
    p.setIntegrationCovariance(np.eye(3) * 1e-12)
    p.setBiasAccCovariance(np.diag(noise.accel_bias_rw_m_s2_rt_s**2 + np.asarray(noise.accel_bias_rw_axis_m_s2_rt_s) ** 2))
    p.setBiasOmegaCovariance(np.eye(3) * noise.gyro_bias_rw_rad_s_rt_s**2)
    p.setOmegaCoriolis(earth.EARTH_RATE_ECEF_RAD_S.copy())
    return p


def manoeuvre_bias_step_var(noise: ImuNoise, f_prev_body: np.ndarray, f_body: np.ndarray,
                            f_ref_body: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Variance (m^2/s^4, per body axis) of the accelerometer's effective-bias step since f_prev, and
    the specific force that variance accounts for (the next call's f_prev).

    With a scale factor s the accelerometer's effective bias is b + s f: when the specific
    force f changes (a climb levelling off takes ~1.2 m/s^2 off the forward axis; a turn
    adds to the down axis), the bias the graph estimates steps by s df and stays there. A
    random walk of var s^2 df^2 per interval adds a ramp of N steps up to s^2 df^2 / N
    (incoherently), so each step gets its share of the change of the squared distance from
    a reference specific force (the flight's first interval): it telescopes to
    s^2 (f - f_ref)^2 over a manoeuvre away from the reference, and as much again on the
    way back; never less than the step itself (where f crosses the reference). Changes under
    MANOEUVRE_DEADBAND_M_S2 wait until they add up to it: the interval means' own noise would
    otherwise widen the walk all through steady flight away from the reference. The scale
    factor only: the axis misalignment's cross-axis steps (m df on the other axes) widened it
    too far, worse online on the tuning flights (docs/fusion.md).
    """
    f_prev, f, ref = (np.asarray(x, dtype=np.float64) for x in (f_prev_body, f_body, f_ref_body))
    step = f - f_prev
    moved = np.abs(step) >= MANOEUVRE_DEADBAND_M_S2
    share = np.maximum(np.abs((f - ref) ** 2 - (f_prev - ref) ** 2), step**2)
    return np.where(moved, noise.accel_scale_factor**2 * share, 0.0), np.where(moved, f, f_prev)


def interval_params(noise: ImuNoise, base: gtsam.PreintegrationCombinedParams, f_dev_m_s2: float,
                     rate_rad_s: float, bias_step_var: np.ndarray | None = None,
                     dt_s: float = 1.0) -> gtsam.PreintegrationCombinedParams:
    """Preintegration noise for one interval: white noise plus scale-factor/misalignment error of this manoeuvre.

    A turn changes the specific force by f_dev and the rate by w: the
    sensor's scale and axis errors then act like a bias step the bias state
    cannot follow; it is added as white noise over the ~1 s interval.
    bias_step_var: the persistent part, the effective bias's step over the interval
    (``manoeuvre_bias_step_var``), added to the bias walk.
    """
    base_walk = np.diag(base.getBiasAccCovariance())
    extra_walk = np.zeros(3) if bias_step_var is None else np.asarray(bias_step_var) / max(dt_s, 1e-3)
    if noise.accel_scale_error * f_dev_m_s2 < 0.2 * noise.accel_noise_m_s2_rt_hz and \
            noise.gyro_scale_error * rate_rad_s < 0.2 * noise.gyro_noise_rad_s_rt_hz and \
            np.all(extra_walk < 0.04 * base_walk):
        return base
    p = imu_params(noise)
    p.setAccelerometerCovariance(np.eye(3) * (noise.accel_noise_m_s2_rt_hz**2 + (noise.accel_scale_error * f_dev_m_s2) ** 2))
    p.setGyroscopeCovariance(np.eye(3) * (noise.gyro_noise_rad_s_rt_hz**2 + (noise.gyro_scale_error * rate_rad_s) ** 2))
    p.setBiasAccCovariance(np.diag(base_walk + extra_walk))
    return p


class ImuCursor:
    """Walks the IMU stream, integrating into a preintegration object between keyframe times."""

    def __init__(self, t_ns: np.ndarray, accel: np.ndarray, gyro: np.ndarray, max_gap_s: float, warn: Callable[[str], None]):
        self.t, self.f, self.w = t_ns, accel, gyro
        self.max_gap_ns = int(max_gap_s * NS_PER_S)
        self.warn = warn
        # gyro scale factor / axis error estimated in flight (gyro_calibration): w_meas = (I + S) w + b
        self.gyro_S = np.zeros((3, 3))

    def integrate(self, pim, t_from_ns: int, t_to_ns: int) -> None:
        """Integrate [t_from, t_to]: samples are instantaneous, so each piece takes the value interpolated
        at its midpoint (trapezoid; a zero-order hold lags by half a sample, ~20 m in 5 minutes of turns)."""
        t, n = self.t, len(self.t)
        i = max(0, int(np.searchsorted(t, t_from_ns, side="right")) - 1)
        cur = int(t_from_ns)
        while cur < t_to_ns:
            t_next = int(t[i + 1]) if i + 1 < n and t[i + 1] > cur else int(t_to_ns)
            end = min(t_next, int(t_to_ns))
            if end > cur:
                if i + 1 < n and t[i] <= cur and t[i + 1] > cur:
                    span = int(t[i + 1] - t[i])
                    if span > self.max_gap_ns:
                        self.warn(f"IMU gap of {span / NS_PER_S:.3f} s after t={int(t[i])} ns: coasting on the interpolated samples")
                    w = ((cur + end) / 2 - t[i]) / span
                    f = self.f[i] * (1 - w) + self.f[i + 1] * w
                    g = self.w[i] * (1 - w) + self.w[i + 1] * w
                else:
                    if end - cur > self.max_gap_ns:
                        self.warn(f"no IMU samples for {(end - cur) / NS_PER_S:.3f} s after t={cur} ns: coasting on the last sample")
                    f, g = self.f[min(i, n - 1)], self.w[min(i, n - 1)]
                pim.integrateMeasurement(f, g - self.gyro_S @ g, (end - cur) / NS_PER_S)
            cur = end
            if i + 1 < n and end >= t[i + 1]:
                i += 1

    def _window(self, t_lo_ns: int, t_hi_ns: int) -> slice | None:
        """The samples in [t_lo, t_hi], or None if there are none."""
        lo = int(np.searchsorted(self.t, t_lo_ns))
        hi = int(np.searchsorted(self.t, t_hi_ns, side="right"))
        return slice(lo, hi) if hi > lo else None

    def stats(self, t_lo_ns: int, t_hi_ns: int) -> tuple[float, float] | None:
        """(largest |specific force| - 1 g deviation, largest rate) over the window: the manoeuvre's size."""
        win = self._window(t_lo_ns, t_hi_ns)
        if win is None:
            return None
        f = np.linalg.norm(self.f[win], axis=1)
        w = np.linalg.norm(self.w[win], axis=1)
        return float(np.max(np.abs(f - earth.STANDARD_GRAVITY_M_S2))), float(np.max(w))

    def mean(self, t_lo_ns: int, t_hi_ns: int) -> tuple[np.ndarray, np.ndarray] | None:
        win = self._window(t_lo_ns, t_hi_ns)
        if win is None:
            return None
        w = self.w[win].mean(axis=0)
        return self.f[win].mean(axis=0), w - self.gyro_S @ w


def predict_state(pim, pose_i: gtsam.Pose3, v_i: np.ndarray, bias, g_i: np.ndarray) -> tuple[gtsam.Pose3, np.ndarray]:
    """The state at the end of ``pim`` where the gravity-vector IMU factor's residual is zero.

    ``pim.predict`` leaves out terms the factor has (Earth-rate centrifugal,
    ~5e-4 m/s per second here), so its prediction is corrected by one step on
    the factor's own residual (it is linear in position and velocity).
    """
    dt = pim.deltaTij()
    nav = pim.predict(gtsam.NavState(pose_i, v_i), bias)
    pose_j = gtsam.Pose3(nav.attitude(), np.asarray(nav.position()) + 0.5 * g_i * dt * dt)
    v_j = np.asarray(nav.velocity()) + g_i * dt
    vals = gtsam.Values()
    vals.insert(X(0), pose_i)
    vals.insert(X(1), pose_j)
    vals.insert(V(0), np.asarray(v_i, dtype=np.float64))
    vals.insert(V(1), v_j)
    vals.insert(B(0), bias)
    vals.insert(B(1), bias)
    vals.insert(G(0), np.asarray(g_i, dtype=np.float64))
    fac = gtsam.CombinedImuFactorWithGravityVector(X(0), V(0), X(1), V(1), B(0), B(1), G(0), pim)
    r = fac.unwhitenedError(vals)
    Ri = pose_i.rotation().matrix()
    # GTSAM's residual is (prediction - state) in frame i
    pose_j = gtsam.Pose3(pose_j.rotation().compose(gtsam.Rot3.Expmap(r[0:3])), np.asarray(pose_j.translation()) + Ri @ r[3:6])
    return pose_j, v_j + Ri @ r[6:9]


def keyframe_times(frame_t_ns: Sequence[int], t_start_ns: int, t_end_ns: int, interval_s: float) -> np.ndarray:
    """Frame times inside [start, end], plus fill-in times so no interval exceeds 1.5 x ``interval_s``."""
    step = int(interval_s * NS_PER_S)
    ft = np.asarray([t for t in frame_t_ns if t_start_ns <= t <= t_end_ns], dtype=np.int64)
    out: list[int] = []
    last = int(ft[0]) if len(ft) else t_start_ns
    out.append(last)
    for t in list(ft[1:]) + [t_end_ns]:
        t = int(t)
        while t - last > 1.5 * step:
            last += step
            out.append(last)
        if t > last and (t in ft or t - last >= step // 2):
            out.append(t)
            last = t
    return np.unique(np.asarray(out, dtype=np.int64))
