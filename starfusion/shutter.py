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


def rate_error_from_rows(xy_px: np.ndarray, residual_px: np.ndarray, cov_px2: np.ndarray,
                         camera: CameraModel) -> tuple[np.ndarray, np.ndarray] | None:
    """What a plate fit's residuals (measured minus predicted, px, at the stars' positions xy_px, with
    their (N, 2, 2) covariance) say the rate used for ``stars_at_stamp`` is off by: (dw, cov), rad/s,
    camera frame; None with fewer than 6 stars or no spread in row time.

    A star seen dt after the stamp and moved with rate w where the camera turned at w_true is off by
    (w - w_true) dt x d, so its residual is -dt A dw with A = J(d) [d]x (the pinhole's derivative
    times the cross-product matrix); the fitted attitude may still be off by a small rotation (A phi),
    fitted alongside. Weighted by each star's covariance (scaled up by the fit's own chi-square when
    that is above 1). The residuals must be those of the apparent-place fit (refraction and
    aberration squeeze the field unevenly: against the catalogue's places they look like a roll rate
    of 0.2 deg/s, measured). A sign-flipped rate is off by 2 w: a shear of 2 w dt, one binned pixel
    at the field's edge at 1 deg/s."""
    from starfusion.fusion.measurements.star_trail import trail_design

    xy = np.asarray(xy_px, dtype=np.float64).reshape(-1, 2)
    r = np.asarray(residual_px, dtype=np.float64).reshape(-1, 2)
    if len(xy) < 6 or not np.all(np.isfinite(r)):
        return None
    dt = camera.row_time_offset_s(xy[:, 1])
    if float(np.ptp(dt)) <= 0.0:
        return None
    A = trail_design(camera, xy[:, 0], xy[:, 1], 1.0)
    D = np.concatenate((A, -dt[:, None, None] * A), axis=2)  # (n, 2, 6): phi, dw
    L = np.linalg.cholesky(np.linalg.inv(np.asarray(cov_px2, dtype=np.float64)))  # whitening: L^T r
    Dw = np.einsum("nji,njk->nik", L, D).reshape(-1, 6)
    rw = np.einsum("nji,nj->ni", L, r).reshape(-1)
    info = Dw.T @ Dw
    if np.linalg.cond(info) > 1e14:
        return None
    x = np.linalg.solve(info, Dw.T @ rw)
    chi2 = float(np.sum((Dw @ x - rw) ** 2)) / max(len(rw) - 6, 1)
    cov = np.linalg.inv(info) * max(chi2, 1.0)
    return x[3:], cov[3:, 3:]
