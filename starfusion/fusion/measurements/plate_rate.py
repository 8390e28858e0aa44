"""The camera's rate relative to the Earth at a frame, from the plate attitudes around it (pure numpy).

The zenith fix needs the vehicle's acceleration, modelled as the turn of its
velocity (rate x velocity). In steady flight and turns the plates' rate is
~10x sharper than the gyro over one exposure (tactical: ~6e-6 rad/s about
the boresight against 6e-5), and times a 60 m/s velocity the gyro's noise
alone is ~0.4 mrad (2.4 km) of vertical per fix.
"""

from __future__ import annotations

import math
from typing import Mapping

import numpy as np

from starfusion.fusion.config import PLATE_RATE_MAX_SPAN_S
from starfusion.fusion.measurements.zenith_fix import gyro_rate_sigma
from starfusion.fusion.types import FrameObservation
from starfusion.strapdown import so3_log
from starfusion.timeutil import NS_PER_S


def plate_rate(frames: Mapping[int, FrameObservation], accepted: set[int], k: int, *,
               gyro_cam: np.ndarray | None, gyro_bias_var: float, frame_time_sigma_s: float,
               gyro_noise_rad_s_rt_hz: float) -> tuple[np.ndarray, np.ndarray] | None:
    """The rate at keyframe k (camera axes, rad/s) and its covariance, or None where the gyro is as good.

    frames: solved frames by keyframe; accepted: keyframes whose plate attitude was accepted.
    Centred (smoothing, k+1 solved): the mean rate from k-1 to k+1. Online k+1 is not there
    yet: the rate from k-1 to k extrapolated to k with the change since k-2 -> k-1 (exact for
    a rate that changes linearly). The covariance propagates the plates' and adds the rate's
    bend between the two intervals (where it bends, as at a turn's start, a mean or an
    extrapolation is off by up to about that), less what the plates' own noise puts into the
    bend. None unless the three frames are accepted and within PLATE_RATE_MAX_SPAN_S, and the
    result beats the gyro over the exposure. gyro_cam: the gyro's rate over the exposure
    (less the estimated bias, camera axes); an extrapolation more than 3 sigma of the gyro's
    noise and its bias's uncertainty (gyro_bias_var, rad^2/s^2) from it is not used (a turn
    that starts within the last interval bends the rate after the plates saw it; without
    the bias's uncertainty a consumer gyro's 0.5 deg/s turn-on bias refused the plates' rate
    for the first minutes, and the biased gyro rate went into the fix).
    """
    i0, i1, i2 = (k - 1, k, k + 1) if k + 1 in frames else (k - 2, k - 1, k)
    fr = [frames.get(i) for i in (i0, i1, i2)]
    if any(o is None for o in fr) or not {i0, i1, i2} <= accepted:
        return None
    a, c, b = fr
    dt_a, dt_b = (c.t_ns - a.t_ns) / NS_PER_S, (b.t_ns - c.t_ns) / NS_PER_S
    if not (dt_a > 0.0 and dt_b > 0.0 and dt_a + dt_b <= PLATE_RATE_MAX_SPAN_S):
        return None

    def rate(R0: np.ndarray, R1: np.ndarray, dt: float) -> np.ndarray:
        return so3_log(R0.T @ R1) / dt

    w_a, w_b = rate(a.ecef_R_cam, c.ecef_R_cam, dt_a), rate(c.ecef_R_cam, b.ecef_R_cam, dt_b)
    ca, cc, cb = (np.asarray(o.attitude_cov_cam_rad2) for o in (a, c, b))
    if i1 == k:  # centred: (w_a dt_a + w_b dt_b) / (dt_a + dt_b), the rotation a -> b over its time
        w = rate(a.ecef_R_cam, b.ecef_R_cam, dt_a + dt_b)
        coef = np.array([1.0, 0.0, 1.0]) / (dt_a + dt_b)
        bend_gain = 0.5
    else:  # extrapolated from the middle of b's interval to its end
        lam = dt_b / (dt_a + dt_b)
        w = (1.0 + lam) * w_b - lam * w_a
        coef = np.array([lam / dt_a, (1.0 + lam) / dt_b + lam / dt_a, (1.0 + lam) / dt_b])
        bend_gain = 1.0
    plates = coef[0] ** 2 * ca + coef[1] ** 2 * cc + coef[2] ** 2 * cb
    bend2 = bend_gain**2 * float(np.sum((w_b - w_a) ** 2))
    noise2 = bend_gain**2 * float(np.trace(ca / dt_a**2 + cb / dt_b**2 + cc * (1.0 / dt_a + 1.0 / dt_b) ** 2))
    jitter = math.sqrt(2.0) * frame_time_sigma_s * float(np.linalg.norm(w)) / (dt_a + dt_b)
    cov = plates + (jitter**2 + max(bend2 - noise2, 0.0)) * np.eye(3)
    sg = gyro_rate_sigma(gyro_noise_rad_s_rt_hz, frames[k].exposure_s)
    if np.max(np.linalg.eigvalsh(cov)) >= sg**2:
        return None
    if i1 != k and (gyro_cam is None or np.linalg.norm(w - gyro_cam) > 3.0 * math.sqrt(sg**2 + gyro_bias_var)):
        return None
    return w, cov


__all__ = ["plate_rate"]
