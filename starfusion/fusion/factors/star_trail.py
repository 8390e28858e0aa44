"""Star trails within an exposure as a prior on the gyro bias (the accelerometer's left free).

The trail gives the camera's inertial rate w_c over the exposure
(``fusion.measurements.star_trail``); the gyro reads R_bc w_c + b there, so
b = w_gyro - R_bc w_c.
"""

from __future__ import annotations

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B

from starfusion.fusion.config import NO_INFORMATION_VAR, TRAIL_GATE_CHI2
from starfusion.fusion.factors import robust
from starfusion.fusion.types import TrailBias
from starfusion.strapdown import skew


def trail_bias_prior(k: int, t_ns: int, rate_cam_rad_s: np.ndarray, rate_cov_rad2_s2: np.ndarray,
                     gyro_mean_rad_s: np.ndarray, bias_estimate, body_R_cam: np.ndarray, mount_cov_rad2: np.ndarray, *,
                     gyro_white_var: float, gyro_scale_error: float, bias_var: float,
                     huber_k: float) -> tuple[gtsam.PriorFactorConstantBias, TrailBias] | None:
    """The prior on B(k) and what it says, or None where the trail is more than the gate from the gyro.

    Its sigma: the trail's, the gyro's white noise (gyro_white_var) and scale error over the
    exposure, and the mount's uncertainty turned by the rate. The gate (TRAIL_GATE_CHI2) is
    against the bias estimate with its own uncertainty (bias_var, the largest of its marginal).
    """
    R_bc = body_R_cam
    b_g = np.asarray(bias_estimate.gyroscope())
    w = gyro_mean_rad_s
    wc = np.asarray(rate_cam_rad_s)
    A = R_bc @ skew(wc)  # d(R_bc w_c) / d(mount rotation on the camera side), up to sign
    cov_g = (R_bc @ rate_cov_rad2_s2 @ R_bc.T + A @ mount_cov_rad2 @ A.T
             + np.eye(3) * (gyro_white_var + (gyro_scale_error * float(np.linalg.norm(w))) ** 2))
    b_meas = w - R_bc @ wc
    d = b_meas - b_g
    if float(d @ np.linalg.solve(cov_g + bias_var * np.eye(3), d)) > TRAIL_GATE_CHI2:
        return None
    cov = np.zeros((6, 6))
    cov[:3, :3] = np.eye(3) * NO_INFORMATION_VAR  # accelerometer bias: no information
    cov[3:, 3:] = cov_g
    bias = gtsam.imuBias.ConstantBias(np.asarray(bias_estimate.accelerometer()), b_meas)
    factor = gtsam.PriorFactorConstantBias(B(k), bias, robust(gtsam.noiseModel.Gaussian.Covariance(cov), huber_k))
    return factor, TrailBias(t_ns=t_ns, gyro_bias_rad_s=b_meas, cov_rad2_s2=cov_g)


__all__ = ["trail_bias_prior"]
