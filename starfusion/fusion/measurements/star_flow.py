"""Star flow between consecutive frames: the camera's rotation relative to the stars (pure math).

Stars are fixed in inertial space, so the same star seen in two frames gives
the camera's inertial rotation between them, whether or not either frame was
plate-solved (a frame the solver refuses, e.g. partly clouded or in a turn,
can still show the stars it shares with its neighbour). Matching needs no
catalogue: the gyro predicts where each star moved, the nearest detection
within a few pixels is taken (mutual nearest only), and a weighted Kabsch fit
with outlier rejection gives the rotation and its covariance.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from starfusion.camera import CameraModel
from starfusion.stars import StarList


@dataclass(frozen=True)
class StarFlow:
    """prev_R_cur: camera k-1 <- camera k, inertial. cov_rad2: 3x3 covariance of small rotations
    on the current camera's side. stars: pairs used; rms_px: their residual."""

    prev_R_cur: np.ndarray
    cov_rad2: np.ndarray
    stars: int
    rms_px: float


def _kabsch(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Rotation R minimising sum w |a - R b|^2 (a, b unit vectors)."""
    H = (b * w[:, None]).T @ a
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    return Vt.T @ np.diag([1.0, 1.0, d]) @ U.T


def star_flow(prev: StarList, cur: StarList, camera: CameraModel, prev_R_cur_predicted: np.ndarray, *,
              match_radius_px: float = 6.0, min_stars: int = 8) -> StarFlow | None:
    """Rotation between two frames from the stars they share; None when too few match."""
    if len(prev) < min_stars or len(cur) < min_stars:
        return None
    xy_p = np.column_stack((prev.x_px, prev.y_px))
    xy_c = np.column_stack((cur.x_px, cur.y_px))
    u_p = camera.pixels_to_rays_cam(xy_p)
    u_c = camera.pixels_to_rays_cam(xy_c)
    # where the previous frame's stars should be now
    pred_c = u_p @ prev_R_cur_predicted  # rows: (R^T u)^T
    front = pred_c[:, 2] > 0.1
    if front.sum() < min_stars:
        return None
    xy_pred = np.full_like(xy_p, np.nan)
    xy_pred[front] = camera.rays_cam_to_pixels(pred_c[front])
    ok = np.all(np.isfinite(xy_pred), axis=1)
    tree = cKDTree(xy_c)
    d, j = tree.query(np.where(ok[:, None], xy_pred, 1e9), distance_upper_bound=match_radius_px)
    back = cKDTree(np.where(ok[:, None], xy_pred, 1e9))
    i_all = np.flatnonzero(np.isfinite(d))
    if len(i_all) < min_stars:
        return None
    _, i_back = back.query(xy_c[j[i_all]])
    mutual = i_all[i_back == i_all]
    if len(mutual) < min_stars:
        return None
    a, b = u_p[mutual], u_c[j[mutual]]
    sig = np.hypot(prev.sigma_px[mutual], cur.sigma_px[j[mutual]]) / camera.fx_px  # rad
    w = 1.0 / np.maximum(sig, 1e-7) ** 2
    keep = np.ones(len(mutual), bool)
    for _ in range(3):
        R = _kabsch(a[keep], b[keep], w[keep])
        res = np.linalg.norm(a - b @ R.T, axis=1)
        new = res < max(3.0 * float(np.median(res[keep])) * 1.4826, 4.0 * float(np.median(sig)))
        if new.sum() < min_stars:
            return None
        if np.array_equal(new, keep):
            break
        keep = new
    bb = b[keep]
    # information of a rotation from unit-vector pairs: sum w (I - b b^T)
    info = np.einsum("n,nij->ij", w[keep], np.eye(3)[None] - bb[:, :, None] * bb[:, None, :])
    cov = np.linalg.inv(info)
    rms_px = float(np.sqrt(np.mean(res[keep] ** 2))) * camera.fx_px
    return StarFlow(R, cov, int(keep.sum()), rms_px)
