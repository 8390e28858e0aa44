"""IMU preintegration between two keyframes, with gravity that follows the position.

``CombinedImuFactorWithGravityVector`` (preintegration, bias random walk,
Coriolis and centrifugal terms of the rotating Earth) takes the gravitation
over its interval as a variable ``G``; ``gravity_link`` ties it to the WGS84
normal gravitation at the pose, so gravity follows the position and its
gradient is in the Jacobians (the built-in ``CombinedImuFactor`` takes a
constant).
"""

from __future__ import annotations

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, G, V, X

from starfusion import earth


def gravitation_and_gradient(p_ecef_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """WGS84 normal gravitation at p (exact) and its gradient (point-mass; J2 terms are 0.3 % of it)."""
    g = earth.normal_gravitation_ecef_m_s2(p_ecef_m)
    r = float(np.linalg.norm(p_ecef_m))
    u = p_ecef_m / r
    grad = -(earth.WGS84_GM_M3_S2 / r**3) * (np.eye(3) - 3.0 * np.outer(u, u))
    return g, grad


def gravity_link(pose_key: int, gravity_key: int, sigma_m_s2: float) -> gtsam.CustomFactor:
    """Residual G - g(p): the gravitation variable of one IMU interval at the pose's position."""
    noise = gtsam.noiseModel.Isotropic.Sigma(3, sigma_m_s2)

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list[np.ndarray] | None) -> np.ndarray:
        pose = values.atPose3(this.keys()[0])
        R, p = pose.rotation().matrix(), np.asarray(pose.translation())
        G_var = np.asarray(values.atPoint3(this.keys()[1]))
        g, grad = gravitation_and_gradient(p)
        if H is not None:
            H[0] = np.hstack((np.zeros((3, 3)), -grad @ R))
            H[1] = np.eye(3)
        return G_var - g

    return gtsam.CustomFactor(noise, [pose_key, gravity_key], error)


def imu_factor(k: int, pim: gtsam.PreintegratedCombinedMeasurements) -> gtsam.CombinedImuFactorWithGravityVector:
    """The IMU factor from keyframe k-1 to k (states X, V, B and the interval's gravitation G(k-1))."""
    return gtsam.CombinedImuFactorWithGravityVector(X(k - 1), V(k - 1), X(k), V(k), B(k - 1), B(k), G(k - 1), pim)


__all__ = ["gravitation_and_gradient", "gravity_link", "imu_factor"]
