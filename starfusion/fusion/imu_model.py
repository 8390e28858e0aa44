"""The IMU as the graph sees it: datasheet noise, preintegration between keyframes, in-flight calibration.

Shared by the online estimator and the batch smoother: the gyro calibration
learnt in flight changes the samples (``gyro_S``) and the noise left for the
turns, and the smoother reintegrates every interval with the whole flight's.
The accelerometer's scale factor steps its effective bias where the specific
force changes; where ``manoeuvre_bias_walk`` says so, the bias walk widens by
that step (``preintegration.manoeuvre_bias_step_var``).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable

import gtsam
import numpy as np

from starfusion.fusion.config import GYRO_CAL_EVERY, GYRO_CAL_TURN_SPAN_S, GYRO_SCALE_ERROR_FLOOR, FusionConfig
from starfusion.fusion.gyro_calibration import GyroScaleCalibrator, sym_from_params
from starfusion.fusion.measurements.zenith_fix import gyro_rate_sigma
from starfusion.fusion.preintegration import (ImuNoise, imu_params, ImuCursor, interval_params,
                                              manoeuvre_bias_step_var)
from starfusion.errors import InputError
from starfusion.fusion.types import FrameObservation
from starfusion.timeutil import NS_PER_S


class ImuModel:
    """Noise, samples and calibration of one flight's IMU."""

    def __init__(self, config: FusionConfig, imu, body_R_cam_nominal: np.ndarray, warn: Callable[[str], None]):
        self.noise = ImuNoise.from_grade(config.imu_grade, config.bias_model)
        self._gyro_scale_error0 = self.noise.gyro_scale_error
        self.params = imu_params(self.noise)
        self.cursor = ImuCursor(np.asarray(imu.t_ns), np.asarray(imu.accel_body_m_s2), np.asarray(imu.gyro_body_rad_s),
                                 config.max_imu_gap_s, warn)
        self.calibrator = _gyro_calibrator(config, imu, body_R_cam_nominal, self.noise) if config.calibrates_gyro else None
        self._walk = config.bias_walk_in_manoeuvres
        # a gyro calibration carried from an earlier flight: applied from the first sample, the
        # calibrator's prior centred on it; without a calibrator it stays as carried
        self.carried_gyro = None if config.calibration is None else config.calibration.gyro_prior(config.gyro_stability_ppm * 1e-6)
        if self.carried_gyro is not None:
            params, cov = self.carried_gyro
            if self.calibrator is not None:
                self.calibrator.centre_prior(params, cov)
            self.cursor.gyro_S = sym_from_params(params)
            left = max(math.sqrt(float(np.trace(cov))), GYRO_SCALE_ERROR_FLOOR)
            self.noise = dataclasses.replace(self.noise, gyro_scale_error=min(self._gyro_scale_error0, left))
        # the mean specific force of the first interval and of the last one accounted for
        self._f_ref_body: np.ndarray | None = None
        self._f_prev_body: np.ndarray | None = None
        self.bias_step_var: dict[int, np.ndarray] = {}  # keyframe -> its interval's bias-step variance

    def extend(self, imu) -> None:
        """The same stream with more samples after the last (live): the cursor walks the longer arrays.

        Gyro calibration needs the whole flight's span up front, so a live stream runs without it."""
        if self.calibrator is not None:
            raise InputError("the gyro calibration needs the whole flight: run live IMU streams with gyro_calibration='off'")
        t = np.asarray(imu.t_ns)
        if len(t) < len(self.cursor.t) or (len(self.cursor.t) and t[len(self.cursor.t) - 1] != self.cursor.t[-1]):
            raise InputError("ImuModel.extend: pass the same stream with samples added after its last one")
        self.cursor.t, self.cursor.f, self.cursor.w = t, np.asarray(imu.accel_body_m_s2), np.asarray(imu.gyro_body_rad_s)

    @property
    def t_first_ns(self) -> int:
        return int(self.cursor.t[0])

    @property
    def t_last_ns(self) -> int:
        return int(self.cursor.t[-1])

    def mean(self, t_lo_ns: int, t_hi_ns: int) -> tuple[np.ndarray, np.ndarray] | None:
        """Mean specific force and (calibrated) rate over [t_lo, t_hi], body axes."""
        return self.cursor.mean(t_lo_ns, t_hi_ns)

    def exposure_mean(self, obs: FrameObservation) -> tuple[np.ndarray, np.ndarray] | None:
        """Mean specific force and rate over the frame's exposure."""
        half = int(0.5 * (obs.exposure_s if np.isfinite(obs.exposure_s) else 0.5) * NS_PER_S)
        return self.cursor.mean(obs.t_ns - half, obs.t_ns + half)

    def gyro_rate_sigma(self, exposure_s: float) -> float:
        """The white noise of the gyro's mean rate over an exposure (rad/s)."""
        return gyro_rate_sigma(self.noise.gyro_noise_rad_s_rt_hz, exposure_s)

    def preintegrate(self, k: int, t0_ns: int, t1_ns: int, bias) -> gtsam.PreintegratedCombinedMeasurements:
        """Keyframe k's interval, online: its noise (turns, the bias walk's step) and the samples."""
        m = self.cursor.stats(t0_ns, t1_ns)
        params = self.params if m is None else interval_params(self.noise, self.params, *m,
                                                                 self._manoeuvre_bias_step(k, t0_ns, t1_ns),
                                                                 (t1_ns - t0_ns) / NS_PER_S)
        pim = gtsam.PreintegratedCombinedMeasurements(params, bias)
        self.cursor.integrate(pim, t0_ns, t1_ns)
        return pim

    def reintegrate(self, k: int, t0_ns: int, t1_ns: int, bias, keep_walk: bool) -> gtsam.PreintegratedCombinedMeasurements:
        """Keyframe k's interval again with today's calibration about ``bias``; keep_walk: with the
        bias walk's widening in manoeuvres (gaps are not reported again)."""
        warn, self.cursor.warn = self.cursor.warn, lambda message: None
        try:
            m = self.cursor.stats(t0_ns, t1_ns)
            step = self.bias_step_var.get(k) if keep_walk else None
            params = self.params if m is None else interval_params(self.noise, self.params, *m, step,
                                                                     (t1_ns - t0_ns) / NS_PER_S)
            pim = gtsam.PreintegratedCombinedMeasurements(params, bias)
            self.cursor.integrate(pim, t0_ns, t1_ns)
        finally:
            self.cursor.warn = warn
        return pim

    @property
    def widens_walk(self) -> bool:
        """Whether any interval's bias walk was widened for a manoeuvre."""
        return bool(self.bias_step_var)

    def _manoeuvre_bias_step(self, k: int, t0_ns: int, t1_ns: int) -> np.ndarray | None:
        """The accelerometer's effective-bias step variance over interval k (None: no widening)."""
        if self._walk == "off":
            return None
        m = self.cursor.mean(t0_ns, t1_ns)
        if m is None:
            return None
        f = np.asarray(m[0], dtype=np.float64)
        if self._f_ref_body is None:
            self._f_ref_body = self._f_prev_body = f
            return None
        var, self._f_prev_body = manoeuvre_bias_step_var(self.noise, self._f_prev_body, f, self._f_ref_body)
        if not np.any(var > 0.0):
            return None
        self.bias_step_var[k] = var
        return var

    def calibrate(self, obs: FrameObservation | None, force: bool = False) -> None:
        """Feed a solved frame to the gyro calibration; after a long interval (a turn) or every
        GYRO_CAL_EVERY, re-solve and apply it (to the samples and the turns' noise) from then on.

        Only frames whose plate attitude the estimator accepted: a false match 2 deg off would
        otherwise be taken for scale factor (measured: 11 km of smoothed error on the test flight).
        """
        cal = self.calibrator
        if cal is None:
            return
        span_s = cal.add_frame(obs.t_ns, obs.ecef_R_cam, obs.attitude_cov_cam_rad2) if obs is not None else 0.0
        if not (force or span_s > GYRO_CAL_TURN_SPAN_S or (span_s > 0 and cal.intervals % GYRO_CAL_EVERY == 0)):
            return
        est = cal.solve()
        self.cursor.gyro_S = est.S
        # what is left of the scale error after calibration goes into the turn noise (interval_params)
        left = max(est.residual_scale_error, GYRO_SCALE_ERROR_FLOOR)
        self.noise = dataclasses.replace(self.noise, gyro_scale_error=min(self._gyro_scale_error0, left))


def _gyro_calibrator(config: FusionConfig, imu, body_R_cam_nominal: np.ndarray, noise: ImuNoise) -> GyroScaleCalibrator:
    from starfusion.sim.imu import imu_grade

    g = imu_grade(config.imu_grade)
    return GyroScaleCalibrator(
        np.asarray(imu.t_ns), np.asarray(imu.gyro_body_rad_s), body_R_cam_nominal,
        scale_sigma=max(g.gyro_scale_factor_ppm * 1e-6, 1e-6), axis_sigma_rad=max(math.radians(g.axis_misalignment_deg), 1e-6),
        mount_sigma_rad=math.radians(config.mount_sigma_deg), turn_on_sigma_rad_s=noise.gyro_turn_on_sigma_rad_s,
        bias_rw_rad_s_rt_s=noise.gyro_bias_rw_rad_s_rt_s, gyro_noise_rad_s_rt_hz=noise.gyro_noise_rad_s_rt_hz,
        frame_time_sigma_s=config.frame_time_sigma_s, attitude_floor_rad=math.radians(config.attitude_floor_arcsec / 3600.0))


__all__ = ["ImuModel"]
