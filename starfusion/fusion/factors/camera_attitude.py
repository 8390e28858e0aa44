"""A plate solution's Earth-fixed camera attitude, through the estimated camera-mount misalignment."""

from __future__ import annotations

import math

import gtsam
import numpy as np
from gtsam.symbol_shorthand import M, X

from starfusion.fusion.factors import robust
from starfusion.strapdown import skew


def camera_attitude(pose_key: int, mount_key: int, ecef_R_cam_measured: np.ndarray, body_R_cam_nominal: np.ndarray,
                    noise: gtsam.noiseModel.Base) -> gtsam.CustomFactor:
    """Residual Log(R_meas^T R_body R_bc0 M) in the camera frame (M: mount misalignment, camera side)."""
    Rm_T = np.asarray(ecef_R_cam_measured, dtype=np.float64).T.copy()
    Rbc0 = np.asarray(body_R_cam_nominal, dtype=np.float64)

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list[np.ndarray] | None) -> np.ndarray:
        R = values.atPose3(this.keys()[0]).rotation().matrix()
        Mr = values.atRot3(this.keys()[1]).matrix()
        Rbc = Rbc0 @ Mr
        E = Rm_T @ R @ Rbc
        r = gtsam.Rot3.Logmap(gtsam.Rot3(E))
        if H is not None:
            # right perturbations: R Exp(d) -> E Exp(Rbc^T d); M Exp(m) -> E Exp(m)
            Jinv = so3_right_jacobian_inverse(r)
            H[0] = np.hstack((Jinv @ Rbc.T, np.zeros((3, 3))))
            H[1] = Jinv
        return r

    return gtsam.CustomFactor(noise, [pose_key, mount_key], error)


def so3_right_jacobian_inverse(r: np.ndarray) -> np.ndarray:
    theta = float(np.linalg.norm(r))
    W = skew(r)
    if theta < 1e-8:
        return np.eye(3) + 0.5 * W
    return np.eye(3) + 0.5 * W + (1.0 / theta**2 - (1.0 + math.cos(theta)) / (2.0 * theta * math.sin(theta))) * (W @ W)


def attitude_factor(k: int, ecef_R_cam: np.ndarray, cov_cam_rad2: np.ndarray, body_R_cam_nominal: np.ndarray, *,
                    floor_rad: float, timing_rad: float, huber_k: float) -> gtsam.CustomFactor:
    """Keyframe k's plate attitude: its covariance plus a floor (the catalogue, the refit) and the
    stamp's timing error turned by the rate (timing_rad = frame time sigma x rate)."""
    cov = np.asarray(cov_cam_rad2) + (floor_rad**2 + timing_rad**2) * np.eye(3)
    return camera_attitude(X(k), M(k), ecef_R_cam, body_R_cam_nominal, robust(gtsam.noiseModel.Gaussian.Covariance(cov), huber_k))


__all__ = ["attitude_factor", "camera_attitude", "so3_right_jacobian_inverse"]
