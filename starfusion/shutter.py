"""Rolling shutter: each row of a frame sees the sky at its own time (docs/conventions.md).

A rolling-shutter sensor (the ASI178MM's IMX178) starts and ends each row's
exposure one line time after the previous row's; a frame's stamp is the centre
row's mid-exposure, and a star measured on row y was seen
``camera.row_time_offset_s(y)`` later (earlier for rows above the centre). A
turning camera has then turned by theta(dt) = w dt + a dt^2 / 2 (rate and its
change, camera frame); the star's direction at the stamp is ``Exp(theta) d``
(a direction turns by -w in the camera frame, docs/conventions.md). This
module moves every measured star to where it was at the stamp, so the plate
solution is the stamp's attitude. Pure numpy.

What is left: the rate's error moves a star by sigma_w |dt|, added to its
position variance (independent per star, as a bound: the rate's error is
common to the frame, and a common error mostly bends the field into a
shear or scale the attitude does not take).
"""

from __future__ import annotations

from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np

from starfusion.camera import CameraModel
from starfusion.stars import StarList
from starfusion.strapdown import so3_exp

if TYPE_CHECKING:
    from starfusion.smear import CameraMotion


def turn_since_stamp_rad(motion: "CameraMotion", dt_s: np.ndarray) -> np.ndarray:
    """(N, 3) rotation vectors of the camera from the stamp to times dt_s (second order; the
    readout's few milliseconds keep the third-order term below a milliarcsecond)."""
    dt = np.asarray(dt_s, dtype=np.float64).reshape(-1, 1)
    return motion.rate_cam_rad_s[None] * dt + 0.5 * motion.accel_cam_rad_s2[None] * dt * dt


def xy_at_stamp_px(xy_px: np.ndarray, camera: CameraModel, motion: "CameraMotion", line_time_s: float | None = None) -> np.ndarray:
    """(N, 2) pixels measured on their rows -> where the stars were at the stamp. line_time_s replaces
    the camera's (``calibrate`` tries values; it may be any real number there)."""
    xy = np.asarray(xy_px, dtype=np.float64).reshape(-1, 2)
    dt = camera.row_time_offset_s(xy[:, 1], line_time_s)
    rays = camera.pixels_to_rays_cam(xy)
    return camera.rays_cam_to_pixels(np.einsum("nij,nj->ni", so3_exp(turn_since_stamp_rad(motion, dt)), rays))


def stars_at_stamp(stars: StarList, camera: CameraModel, motion: "CameraMotion") -> StarList:
    """``stars`` moved to where they were at the frame's stamp; unchanged for a global shutter."""
    if camera.line_time_s == 0.0 or len(stars) == 0:
        return stars
    xy = xy_at_stamp_px(stars.xy_px, camera, motion)
    dt = camera.row_time_offset_s(stars.y_px)
    var_px2 = (motion.rate_sigma_rad_s * np.abs(dt) * max(camera.fx_px, camera.fy_px)) ** 2
    moved = replace(stars, x_px=xy[:, 0], y_px=xy[:, 1], sigma_px=np.sqrt(np.asarray(stars.sigma_px) ** 2 + var_px2))
    if stars.cov_px2 is not None:
        moved = replace(moved, cov_px2=np.asarray(stars.cov_px2) + var_px2[:, None, None] * np.eye(2)[None])
    return moved
