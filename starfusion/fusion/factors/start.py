"""The priors of the first keyframe: where the estimate starts and how sure it is."""

from __future__ import annotations

import math

import gtsam
import numpy as np
import scipy.linalg
from gtsam.symbol_shorthand import B, C, M, V, X, Z

from starfusion import earth
from starfusion.fusion.config import EARTH_RADIUS_M, START_ATTITUDE_SIGMA_DEG, START_HEIGHT_SIGMA_M, FusionConfig
from starfusion.fusion.factors.bias import gauss_markov_pull, is_gauss_markov, turn_on_cov, turn_on_prior, turn_on_sigmas
from starfusion.fusion.preintegration import ImuNoise


def start_priors(t_ns: int, pose: gtsam.Pose3, v0: np.ndarray, position_sigma_m: float, velocity_sigma_m_s: float,
                 noise: ImuNoise, config: FusionConfig, *, mount: tuple[np.ndarray, np.ndarray] | None = None,
                 accel_bias: tuple[np.ndarray, np.ndarray] | None = None):
    """(graph of priors, initial values, key stamps, the priors' joint covariance of pose, velocity, bias, mount).

    Attitude: the plate's, to START_ATTITUDE_SIGMA_DEG (the mount is not known yet).
    Position: position_sigma_m horizontally, START_HEIGHT_SIGMA_M vertically with the Earth's
    curvature over position_sigma_m (the barometer takes it from there). Bias zero +- turn-on;
    mount identity +- mount_sigma_deg, or mount = (rotation, 3x3 covariance rad^2): a calibration
    carried from an earlier flight (``Calibration.mount_prior``), and accel_bias = (mean, 3x3 covariance)
    the accelerometer bias's (``Calibration.accel_bias_prior``); baro offset 0 +- baro_offset_sigma_m.
    The joint covariance is the first fix's prediction (its gate).
    """
    R, p = pose.rotation().matrix(), np.asarray(pose.translation())
    zero_bias = gtsam.imuBias.ConstantBias() if accel_bias is None else \
        gtsam.imuBias.ConstantBias(np.asarray(accel_bias[0], dtype=np.float64), np.zeros(3))
    lat, lon, _ = earth.geodetic_from_ecef(p)
    E = earth.ecef_R_enu(float(lat), float(lon))
    s, sv = position_sigma_m, velocity_sigma_m_s
    values = gtsam.Values()
    graph = gtsam.NonlinearFactorGraph()
    values.insert(X(0), pose)
    values.insert(V(0), v0)
    values.insert(B(0), zero_bias)
    values.insert(M(0), gtsam.Rot3() if mount is None else gtsam.Rot3(mount[0]))
    values.insert(Z(0), np.zeros(1))
    # the prior is flat in the tangent plane at the start: a position s away along the ground lies
    # s^2 / 2R below it (the barometer holds the height; 400 km off is 12.7 km below, 63 sigma of 200 m)
    s_up = math.hypot(START_HEIGHT_SIGMA_M, s**2 / EARTH_RADIUS_M)
    cov_t_body = R.T @ E @ np.diag([s**2, s**2, s_up**2]) @ E.T @ R
    cov6 = np.zeros((6, 6))
    cov6[:3, :3] = np.eye(3) * math.radians(START_ATTITUDE_SIGMA_DEG) ** 2  # the plate, before the mount is known
    cov6[3:, 3:] = cov_t_body
    graph.add(gtsam.PriorFactorPose3(X(0), pose, gtsam.noiseModel.Gaussian.Covariance(cov6)))
    graph.add(gtsam.PriorFactorVector(V(0), v0, gtsam.noiseModel.Isotropic.Sigma(3, sv)))
    stamps = {X(0): t_ns, V(0): t_ns, B(0): t_ns, M(0): t_ns, Z(0): t_ns}
    if is_gauss_markov(noise):
        values.insert(C(0), zero_bias)
        graph.add(turn_on_prior(C(0), noise, accel_bias))
        graph.add(gauss_markov_pull(0, noise, config.keyframe_interval_s, first=True))
        stamps[C(0)] = t_ns
    else:
        graph.add(turn_on_prior(B(0), noise, accel_bias))
    if mount is None:
        graph.add(gtsam.PriorFactorRot3(M(0), gtsam.Rot3(), gtsam.noiseModel.Isotropic.Sigma(3, math.radians(config.mount_sigma_deg))))
        mount_cov = math.radians(config.mount_sigma_deg) ** 2 * np.eye(3)
    else:
        mount_cov = np.asarray(mount[1], dtype=np.float64)
        graph.add(gtsam.PriorFactorRot3(M(0), gtsam.Rot3(mount[0]), gtsam.noiseModel.Gaussian.Covariance(mount_cov)))
    graph.add(gtsam.PriorFactorVector(Z(0), np.zeros(1), gtsam.noiseModel.Isotropic.Sigma(1, config.baro_offset_sigma_m)))
    bias_cov = np.diag(turn_on_sigmas(noise) ** 2) if accel_bias is None else turn_on_cov(noise, accel_bias)
    joint_cov = scipy.linalg.block_diag(cov6, sv**2 * np.eye(3), bias_cov, mount_cov)
    return graph, values, stamps, joint_cov


__all__ = ["start_priors"]
