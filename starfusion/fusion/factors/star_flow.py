"""The camera's rotation between consecutive frames, from the stars they share, as a factor on two poses.

``fusion.measurements.star_flow`` measures the inertial rotation camera(k-1)
<- camera(k) from the matched stars; here it becomes a relative rotation of
the body in ECEF between X(k-1) and X(k) (translation left free), with a
covariance that carries what the formal fit does not (docs/fusion.md).
"""

from __future__ import annotations


import gtsam
import numpy as np
from gtsam.symbol_shorthand import X

from starfusion import earth
from starfusion.fusion.config import NO_INFORMATION_VAR, STAR_FLOW_FLOOR_ARCSEC, STAR_FLOW_SMEAR_FRACTION
from starfusion.fusion.factors import robust


def flow_factor(k: int, prev_R_cur_cam: np.ndarray, flow_cov_rad2: np.ndarray, pose_i: gtsam.Pose3,
                pose_j: gtsam.Pose3, dt_s: float, body_R_cam: np.ndarray, mount_cov_rad2: np.ndarray, *,
                frame_time_sigma_s: float, huber_k: float) -> gtsam.BetweenFactorPose3:
    """X(k-1) -> X(k) from the flow's camera rotation (prev_R_cur_cam, its covariance), about the prediction.

    body_R_cam: the mount as estimated; mount_cov_rad2: its marginal (camera side).
    """
    Rbc = body_R_cam
    d_body = Rbc @ prev_R_cur_cam @ Rbc.T  # inertial body rotation k-1 <- k
    Ri = pose_i.rotation().matrix()
    earth_turn = gtsam.Rot3.Expmap(-earth.EARTH_RATE_ECEF_RAD_S * dt_s).matrix()
    rel = Ri.T @ earth_turn @ Ri @ d_body  # ECEF: R(k-1)^T R(k)
    t_rel = Ri.T @ (np.asarray(pose_j.translation()) - np.asarray(pose_i.translation()))
    cov = np.zeros((6, 6))
    # Measured against the refit plate attitudes of consecutive rendered frames: the flow differs by
    # ~1.5" across and ~8" about the boresight, far above its formal sigma (centroid biases that
    # do not average out between two frames); that floor is its honest sigma.
    floor = np.diag(np.radians(np.array(STAR_FLOW_FLOOR_ARCSEC) / 3600.0) ** 2)
    cov[:3, :3] = Rbc @ (flow_cov_rad2 + floor) @ Rbc.T
    # The camera rotation reaches the body through the mount estimate: a mount error dm turns
    # the body rotation by Rbc (I - D) dm (D: the camera's rotation between the frames), e.g.
    # 0.1 deg x 12 deg of turn = 75". Its uncertainty goes into the factor, else a fast-turning
    # vehicle's flow drags the mount (measured on the demo's drone: 40 km instead of 7).
    D = prev_R_cur_cam
    A = rel.T @ (Ri.T @ earth_turn @ Ri) @ Rbc @ (np.eye(3) - D)
    cov[:3, :3] += A @ mount_cov_rad2 @ A.T
    # each frame's stamp is uncertain by frame_time_sigma_s: at rate w the rotation between two
    # frames is off by w x (dt_k - dt_k-1), as in the attitude factor
    angle = float(np.linalg.norm(gtsam.Rot3.Logmap(gtsam.Rot3(D))))
    rate = angle / max(dt_s, 1e-3)
    cov[:3, :3] += np.eye(3) * 2.0 * (frame_time_sigma_s * rate) ** 2
    # smeared stars (fast rotation, frames the solver refused) give biased centroids: on the
    # rendered drone flight of the demo the flow was off by up to 5 % of the rotation between
    # frames (270" in a 1.5 deg step, against 8" of floor), so that much is added
    cov[:3, :3] += np.eye(3) * (STAR_FLOW_SMEAR_FRACTION * angle) ** 2
    cov[3:, 3:] = np.eye(3) * NO_INFORMATION_VAR  # translation: no information
    return gtsam.BetweenFactorPose3(X(k - 1), X(k), gtsam.Pose3(gtsam.Rot3(rel), t_rel),
                                    robust(gtsam.noiseModel.Gaussian.Covariance(cov), huber_k))


def camera_rotation_predicted(delta_R_body: np.ndarray, body_R_cam: np.ndarray) -> np.ndarray:
    """The gyro's inertial rotation camera(k-1) <- camera(k), from the preintegrated body rotation."""
    return body_R_cam.T @ delta_R_body @ body_R_cam


__all__ = ["camera_rotation_predicted", "flow_factor"]
