"""The IMU bias model's factors: the turn-on prior and, for the Gauss-Markov model, its pull and chain.

``bias_model="random_walk"``: the bias B walks (in the IMU factor) from a
turn-on prior. ``"gauss_markov"``: a chain C (the turn-on bias) and a pull
B - C per keyframe make the in-run bias a Gauss-Markov process about it
(``preintegration.gauss_markov_pull_scale``). Without the pull the bias wanders
without bound, and the position with it along the Schuler-like mode that
fixes and IMU cannot tell apart (1 mg of bias ~ 6 km of fix).
"""

from __future__ import annotations

import math

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, C

from starfusion.fusion.config import BIAS_MEAN_WALK
from starfusion.fusion.preintegration import ImuNoise, gauss_markov_pull_scale


def turn_on_sigmas(noise: ImuNoise) -> np.ndarray:
    """The turn-on bias's 1-sigma per component (accelerometer x, y, z, gyro x, y, z)."""
    return np.r_[np.full(3, noise.accel_turn_on_sigma_m_s2), np.full(3, noise.gyro_turn_on_sigma_rad_s)]


def turn_on_prior(key: int, noise: ImuNoise, accel: tuple[np.ndarray, np.ndarray] | None = None
                  ) -> gtsam.PriorFactorConstantBias:
    """Zero bias +- the grade's turn-on sigmas: on B(0), or on C(0) in the Gauss-Markov model.

    accel: (mean, 3x3 covariance) of the accelerometer's part instead, from a calibration carried
    from an earlier flight (``Calibration.accel_bias_prior``); the gyro's stays the grade's.
    """
    if accel is None:
        return gtsam.PriorFactorConstantBias(key, gtsam.imuBias.ConstantBias(),
                                             gtsam.noiseModel.Diagonal.Sigmas(turn_on_sigmas(noise)))
    return gtsam.PriorFactorConstantBias(key, gtsam.imuBias.ConstantBias(np.asarray(accel[0], dtype=np.float64), np.zeros(3)),
                                         gtsam.noiseModel.Gaussian.Covariance(turn_on_cov(noise, accel)))


def turn_on_cov(noise: ImuNoise, accel: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """The turn-on prior's 6x6 covariance (accelerometer, gyro), ``turn_on_prior``'s."""
    cov = np.diag(turn_on_sigmas(noise) ** 2)
    if accel is not None:
        cov[:3, :3] = np.asarray(accel[1], dtype=np.float64)
    return cov


def gauss_markov_pull(k: int, noise: ImuNoise, dt_s: float, first: bool) -> gtsam.BetweenFactorConstantBias:
    """B(k) - C(k): the Gauss-Markov bias's pull towards its turn-on value C (first: keyframe 0)."""
    scale = gauss_markov_pull_scale(dt_s, noise.bias_correlation_time_s, first)
    return gtsam.BetweenFactorConstantBias(C(k), B(k), gtsam.imuBias.ConstantBias(),
                                           gtsam.noiseModel.Diagonal.Sigmas(noise.bias_gm_sigmas * scale))


def bias_mean_link(k: int, noise: ImuNoise, dt_s: float) -> gtsam.BetweenFactorConstantBias:
    """C(k-1) -> C(k): the turn-on bias, constant but for a slow walk that keeps it a chain."""
    sig = BIAS_MEAN_WALK * noise.bias_gm_sigmas * math.sqrt(dt_s / noise.bias_correlation_time_s)
    return gtsam.BetweenFactorConstantBias(C(k - 1), C(k), gtsam.imuBias.ConstantBias(),
                                           gtsam.noiseModel.Diagonal.Sigmas(sig))


def is_gauss_markov(noise: ImuNoise) -> bool:
    """Whether the noise describes a Gauss-Markov bias (``ImuNoise.from_grade(..., "gauss_markov")``)."""
    return noise.bias_correlation_time_s > 0 and noise.accel_bias_gm_sigma_m_s2 > 0 and noise.gyro_bias_gm_sigma_rad_s > 0


__all__ = ["bias_mean_link", "gauss_markov_pull", "is_gauss_markov", "turn_on_cov", "turn_on_prior", "turn_on_sigmas"]
