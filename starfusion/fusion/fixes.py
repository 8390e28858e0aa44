"""Zenith-fix and transport-rate factors of one keyframe, built at a state: shared by online and batch.

The online estimator builds each fix at its prediction and gates it; the
batch smoother (and the online re-solve, a causal batch) rebuilds every fix at
its own estimate. What differs between them is passed in, not read from a
mode: the change of speed to take out (``SpeedRate``) and the prediction's
covariance (online only).
"""

from __future__ import annotations

import bisect
import math
from typing import Callable

import gtsam
import numpy as np
from gtsam.symbol_shorthand import V

from starfusion import earth
from starfusion.fusion.config import FusionConfig
from starfusion.fusion.factors.zenith_fix import fix_factor, transport_factor
from starfusion.fusion.graph import KeyframeGraph
from starfusion.fusion.imu_model import ImuModel
from starfusion.fusion.measurements.plate_rate import plate_rate
from starfusion.fusion.measurements.speed_change import centred_speed_rate
from starfusion.fusion.measurements.zenith_fix import STATE_COV_GYRO_BIAS, FixMeasurement, linearise_fix
from starfusion.fusion.types import FrameObservation
from starfusion.timeutil import NS_PER_S

# speed(k, velocity, ecef_R_body, state_cov) -> the change of speed (m/s^2) the fix at keyframe k takes out
SpeedRate = Callable[[int, np.ndarray, np.ndarray, "np.ndarray | None"], float]


class FixBuilder:
    """The measurement and factor of keyframe k's zenith fix (``measurements.zenith_fix``).

    vehicle_accel_var: the unmodelled vehicle acceleration's variance (m^2/s^4) the fixes
    are built with: the configured one until the fixes' residuals estimate it.
    """

    def __init__(self, config: FusionConfig, imu: ImuModel, body_R_cam_nominal: np.ndarray, graph: KeyframeGraph):
        self.cfg = config
        self.imu = imu
        self.R_bc0 = body_R_cam_nominal
        self.graph = graph
        self.vehicle_accel_var = config.vehicle_accel_sigma_m_s2**2
        self.gate_sigma_h: dict[int, float] = {}  # online position sigma each fix was gated with

    def measurement(self, k: int, obs: FrameObservation, R: np.ndarray, p: np.ndarray, v: np.ndarray, bias,
                    M_hat: np.ndarray, speed: SpeedRate, state_cov: np.ndarray | None = None) -> FixMeasurement | None:
        """Keyframe k's fix linearised at the state (R, p, v, bias, M_hat); None without IMU samples or in free fall.

        The body rate in the fix's vehicle acceleration comes from the plates around the frame
        where they are sharper than the gyro (``Ablations.fix_rate``); the change of speed from
        ``speed`` (``Ablations.fix_speed_changes``).
        """
        m = self.imu.exposure_mean(obs)
        if m is None:
            return None
        f, w = m
        b6 = np.r_[bias.accelerometer(), bias.gyroscope()]
        rate = None
        if self.cfg.ablations.fix_rate == "plates":
            gyro_cam = (self.R_bc0 @ M_hat).T @ (w - b6[3:] - R.T @ earth.EARTH_RATE_ECEF_RAD_S)
            bg = STATE_COV_GYRO_BIAS
            bg_var = 0.0 if state_cov is None else float(np.max(np.linalg.eigvalsh(state_cov[bg, bg])))
            rate = plate_rate(self.graph.frames, self.graph.attitude_ok, k, gyro_cam=gyro_cam, gyro_bias_var=bg_var,
                              frame_time_sigma_s=self.cfg.frame_time_sigma_s,
                              gyro_noise_rad_s_rt_hz=self.imu.noise.gyro_noise_rad_s_rt_hz)
        speed_rate = speed(k, v, R, state_cov) if self.cfg.ablations.fix_speed_changes else 0.0
        return linearise_fix(obs.ecef_R_cam, obs.attitude_cov_cam_rad2, obs.exposure_s, f, w, R, p, v, b6, M_hat,
                             self.R_bc0, gyro_noise_rad_s_rt_hz=self.imu.noise.gyro_noise_rad_s_rt_hz,
                             accel_noise_m_s2_rt_hz=self.imu.noise.accel_noise_m_s2_rt_hz,
                             vehicle_accel_var=self.vehicle_accel_var, plate_rate=rate, speed_rate_m_s2=speed_rate,
                             state_cov=state_cov)

    def passes_gate(self, k: int, fm: FixMeasurement, p: np.ndarray) -> tuple[bool, float]:
        """(whether the fix is within ``fix_gate_sigma`` of the state at p, its offset m): the gate's sigma is
        the fix's own with the prediction's at its keyframe when it was gated online."""
        offset_m = float(np.linalg.norm(fm.E.T @ (fm.p0 - p)))
        limit = self.cfg.fix_gate_sigma * math.hypot(fm.sigma_h, math.sqrt(fm.var_along), self.gate_sigma_h.get(k, 0.0))
        return not offset_m > limit, offset_m

    def accept(self, k: int, fm: FixMeasurement) -> gtsam.CustomFactor:
        """The fix factor of keyframe k (its measurement kept for the transport rate and the residuals)."""
        self.graph.fix_meas[k] = fm
        return fix_factor(k, fm, self.cfg.huber_k)

    def transport(self, k: int) -> gtsam.CustomFactor | None:
        """Transport rate: the change of the zenith since the frame ``transport_rate_baseline_s`` earlier.

        The horizontal displacement between the two frames from their zenith fixes, whose
        body-fixed error (bias, mount) cancels up to the attitude change between them (kept
        through both fixes' Jacobians). Its noise is the two fixes' white parts. It uses the
        same accelerometer samples as the fix factors, so it replaces them (``use_fixes``
        off) rather than adding to them.
        """
        g = self.graph
        fm = g.fix_meas.get(k)
        if fm is None:
            return None
        baseline_s = self.cfg.ablations.transport_rate_baseline_s
        # the latest fix at least the baseline before (keyframes are in time order)
        j = bisect.bisect_right(g.t, g.t[k] - int(baseline_s * NS_PER_S), 0, k) - 1
        while j >= 0 and j not in g.fix_meas:
            j -= 1
        if j < 0 or (g.t[k] - g.t[j]) / NS_PER_S > 2 * baseline_s:
            return None
        return transport_factor(j, k, g.fix_meas[j], fm, self.cfg.huber_k)

    # -- the change of speed each kind of pass takes out -------------------------------------------

    def online_speed_rates(self) -> SpeedRate:
        """What each fix took out online (the re-solve and the smoother's first pass keep it: the online
        estimates' velocities jump where fixes moved them, and a fix accepted online as a speed change
        must not come back as a constant-speed fix 300 km off)."""
        rates = self.graph.speed_rate_online
        return lambda k, v, R, state_cov: rates.get(k, 0.0)

    def centred_speed_rates(self, values: gtsam.Values) -> SpeedRate:
        """The centred change of speed k-1 -> k+1 of an estimate (the smoother's later passes)."""
        t = self.graph.t
        floor = self.cfg.speed_change_floor_m_s2

        def speed(k: int, v, R, state_cov) -> float:
            if k < 1 or k + 1 >= len(t):
                return 0.0
            if not (values.exists(V(k - 1)) and values.exists(V(k + 1))):
                return 0.0
            return centred_speed_rate(float(np.linalg.norm(values.atVector(V(k - 1)))),
                                      float(np.linalg.norm(values.atVector(V(k + 1)))),
                                      (t[k + 1] - t[k - 1]) / NS_PER_S, floor)

        return speed


__all__ = ["FixBuilder", "SpeedRate"]
