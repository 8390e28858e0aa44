"""Gyro scale factor and axis error from plate-to-plate rotations (starfusion.fusion.gyro_calibration)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from starfusion import earth
from starfusion.fusion.gyro_calibration import _PARAM_INDEX, GyroScaleCalibrator, sym_from_params
from starfusion.sim.imu import NOMINAL_BODY_R_CAM
from starfusion.strapdown import _cumulative_product, so3_exp

RATE_HZ = 100.0
ARCSEC = math.pi / 180 / 3600


def _flight(rng, duration_s: float, turns: bool):
    """Body rates (inertial, body axes) of level legs and banked turns, and the inertial attitude they give."""
    t = np.arange(int(duration_s * RATE_HZ) + 1) / RATE_HZ
    w = np.zeros((len(t), 3))
    if turns:
        # 60-200 deg turns at 5 deg/s (the solver refuses frames above 3 deg/s), 20 deg of bank
        start = 30.0
        while start < duration_s - 60:
            angle = math.radians(rng.uniform(60, 200)) * rng.choice([-1, 1])
            dur = abs(angle) / math.radians(5.0)
            on = (t >= start) & (t < start + dur)
            bank = math.radians(20.0) * np.sign(angle)
            w[on, 1] = math.sin(bank) * angle / dur
            w[on, 2] = math.cos(bank) * angle / dur
            # roll in and out over 4 s
            for t0, sgn in ((start - 4.0, 1.0), (start + dur, -1.0)):
                roll = (t >= t0) & (t < t0 + 4.0)
                w[roll, 0] = sgn * bank / 4.0
            start += dur + rng.uniform(40, 90)
    dR = so3_exp(w[:-1] / RATE_HZ)
    R = np.concatenate((np.eye(3)[None], _cumulative_product(dR)))
    return t, w, R


def _calibrate(seed: int, turns: bool, S_true: np.ndarray, duration_s: float = 900.0):
    rng = np.random.default_rng(seed)
    t, w, R_inertial = _flight(rng, duration_s, turns)
    bias = np.radians([0.3, -0.2, 0.4])  # deg/s: a consumer gyro's turn-on bias
    noise = math.radians(0.42) / 60.0 * math.sqrt(RATE_HZ)  # 0.42 deg/sqrt(h) per sample
    gyro = w @ (np.eye(3) + S_true).T + bias + rng.standard_normal(w.shape) * noise
    t_ns = (1_700_000_000 * 10**9 + np.round(t * 1e9)).astype(np.int64)
    cal = GyroScaleCalibrator(t_ns, gyro, NOMINAL_BODY_R_CAM, scale_sigma=5e-3, axis_sigma_rad=math.radians(0.05),
                              mount_sigma_rad=math.radians(0.3), turn_on_sigma_rad_s=math.radians(0.5),
                              bias_rw_rad_s_rt_s=math.radians(5.0 / 3600) * 0.14, gyro_noise_rad_s_rt_hz=math.radians(0.42) / 60,
                              frame_time_sigma_s=0.0, attitude_floor_rad=0.3 * ARCSEC)
    cov = np.diag(np.array([0.25, 0.25, 1.6]) * ARCSEC) ** 2
    for i in range(0, len(t), int(RATE_HZ)):
        if np.linalg.norm(w[i]) > math.radians(3.0):
            continue  # smeared frame: refused
        ecef_R_inertial = so3_exp(-earth.EARTH_RATE_ECEF_RAD_S * t[i])
        noise_rot = so3_exp(rng.standard_normal(3) * np.array([0.25, 0.25, 1.6]) * ARCSEC)
        span = cal.add_frame(int(t_ns[i]), ecef_R_inertial @ R_inertial[i] @ NOMINAL_BODY_R_CAM @ noise_rot, cov)
        if span > 3.0 or cal.intervals % 30 == 0:
            cal.solve()
    return cal.solve()


S_TRUE = sym_from_params(np.array([1.5e-3, -1.2e-3, -6.0e-3, 6.5e-4, -3.0e-4, 1.5e-4]))


def test_params_round_trip():
    assert np.array_equal(sym_from_params(np.arange(6.0))[_PARAM_INDEX], np.arange(6.0))


@pytest.mark.parametrize("seed", [1, 2])
def test_turns_calibrate_the_scale_factor(seed):
    est = _calibrate(seed, True, S_TRUE)
    theta_true = np.array([1.5e-3, -1.2e-3, -6.0e-3, 6.5e-4, -3.0e-4, 1.5e-4])
    theta = est.params
    z = (theta - theta_true) / est.sigma
    assert np.all(np.abs(z) < 4.0), (theta, theta_true, est.sigma)
    # the turn axis (body z): 15 minutes of turns measure it to ~10 % of the 0.6 % error (prior 0.5 %)
    assert est.sigma[2] < 0.15 * 5e-3
    assert abs(theta[2] - theta_true[2]) < 0.2 * abs(theta_true[2])


def test_straight_flight_leaves_the_prior():
    est = _calibrate(3, False, S_TRUE, duration_s=300.0)
    # no rotation: little information about S (only through the early bias error, which the knots
    # absorb); the estimate stays near zero and its sigma near the prior's
    assert np.all(est.sigma[:3] > 0.5 * 5e-3)
    assert np.max(np.abs(np.diag(est.S))) < 1e-3


def test_a_log_of_days_keeps_the_problem_small():
    """48 h of IMU: the bias knots spread out (dense normal matrix), not 8655 unknowns."""
    from starfusion.fusion.gyro_calibration import MAX_KNOTS

    t_ns = np.array([0, 24 * 3600, 48 * 3600], dtype=np.int64) * 10**9
    cal = GyroScaleCalibrator(t_ns, np.zeros((3, 3)), NOMINAL_BODY_R_CAM, scale_sigma=3e-4,
                              axis_sigma_rad=1e-3, mount_sigma_rad=5e-3, turn_on_sigma_rad_s=1e-4,
                              bias_rw_rad_s_rt_s=1e-7, gyro_noise_rad_s_rt_hz=1e-5, frame_time_sigma_s=0.002,
                              attitude_floor_rad=1e-6)
    assert cal.n <= 9 + 3 * (MAX_KNOTS + 2)
    assert np.all(np.isfinite(cal.solve().sigma))
