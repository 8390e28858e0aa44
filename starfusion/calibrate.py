"""Camera calibration from several solved frames: one set of intrinsics, one attitude per frame.

Each frame is plate-solved with the starting camera; its matched stars, in the
apparent frame of date and refracted toward the frame's vertical (as the fix
does), then enter one joint least-squares fit: focal length, radial
distortion k1 (k2 optional), principal point, and a rotation per frame.
Several frames at different attitudes separate focal length from distortion
and pin the principal point, which one frame alone cannot.

The rolling shutter's line time (``line_time_s``) is fitted from frames taken
while the camera turns, each with its rate (``CalibrationFrame.motion``): a
star on row y was seen ``line_time_s (y - centre)`` after the stamp, when the
camera had turned on by the rate times that (``starfusion.shutter``). A turn
about the camera's y axis shears the field, one about its boresight bends it;
neither is an intrinsic, so one turning frame beside still ones pins it. Stars
are weighted by their full covariance (a trail's is long along it).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix
from scipy.spatial.transform import Rotation

from starfusion.camera import CameraModel
from starfusion.earth import RAD_TO_ARCSEC
from starfusion.errors import InputError
from starfusion.fix import Atmosphere, observed_directions, validate_up_cam
from starfusion.solvers.base import PlateSolver
from starfusion.solvers.refit import project_to_pixels

# Added to every star's position variance: a floor for what the detector's own sigma leaves out (px).
_POSITION_FLOOR_PX = 0.02
_GLOBALS = ("focal_scale", "k1", "k2", "cx_px", "cy_px", "line_time_s")


@dataclass(frozen=True)
class CalibrationFrame:
    """One frame for calibration: its measured stars (on their rows, not moved to the stamp), the
    stamp (mid-exposure of the centre row), vertical, and the camera's rotation (None: still)."""

    stars: object  # starfusion.stars.StarList
    t_utc_ns: int
    up_cam: tuple[float, float, float] = (0.0, 0.0, 1.0)
    motion: object = None  # starfusion.smear.CameraMotion


@dataclass(frozen=True)
class Calibration:
    """Fitted camera, 1-sigma of each fitted term, residual RMS before and after (arcsec)."""

    camera: CameraModel
    fitted: tuple[str, ...]
    sigma: dict
    frames_used: int
    frames_refused: tuple[str, ...]
    stars_used: int
    rms_before_arcsec: float
    rms_after_arcsec: float


def _apply(camera: CameraModel, names, values) -> CameraModel:
    fx, fy, cx, cy = camera.fx_px, camera.fy_px, camera.cx_px, camera.cy_px
    dist = list(camera.dist_coeffs)
    line_time = camera.line_time_s
    for name, v in zip(names, values):
        if name == "focal_scale":
            fx, fy = camera.fx_px * (1.0 + v), camera.fy_px * (1.0 + v)
        elif name == "k1":
            dist[0] = camera.dist_coeffs[0] + v
        elif name == "k2":
            dist[1] = camera.dist_coeffs[1] + v
        elif name == "cx_px":
            cx = camera.cx_px + v
        elif name == "cy_px":
            cy = camera.cy_px + v
        elif name == "line_time_s":
            line_time = camera.line_time_s + v
    # a trial line time may go negative on the way (CameraModel refuses that): kept apart
    return replace(camera, fx_px=fx, fy_px=fy, cx_px=cx, cy_px=cy, dist_coeffs=tuple(dist)), line_time


def calibrate_camera(
    frames: list[CalibrationFrame],
    camera: CameraModel,
    solver: PlateSolver,
    *,
    fit: tuple[str, ...] = ("focal_scale", "k1", "cx_px", "cy_px"),
    atmosphere: Atmosphere = Atmosphere(),
) -> Calibration:
    """Refine ``camera`` from several frames (at least 2 solved; more, at varied attitudes, is better)."""
    unknown = set(fit) - set(_GLOBALS)
    if unknown:
        raise InputError(f"cannot fit {sorted(unknown)}: choose from {', '.join(_GLOBALS)}")
    if "line_time_s" in fit and not any(fr.motion is not None for fr in frames):
        raise InputError("fitting line_time_s needs frames taken while the camera turns, each with its rate "
                         "(manifest columns rate_x_deg_s,rate_y_deg_s,rate_z_deg_s)")
    blocks, refused = [], []
    for k, fr in enumerate(frames):
        up = validate_up_cam(fr.up_cam)
        stars = fr.stars
        if fr.motion is not None:
            from starfusion.shutter import stars_at_stamp

            stars = stars_at_stamp(stars, camera, fr.motion)  # the starting line time, for the match only
        plate = solver.solve(stars, camera, int(fr.t_utc_ns))
        if not plate.ok or plate.stars_matched < 10:
            refused.append(f"frame {k}: {plate.reason or 'too few matched stars'}")
            continue
        dirs, R0, _ = observed_directions(plate, int(fr.t_utc_ns), up, atmosphere)
        idx = plate.matched_star_index
        cov = fr.stars.position_cov_px2()[idx] + _POSITION_FLOOR_PX**2 * np.eye(2)[None]
        whiten = np.linalg.inv(np.linalg.cholesky(cov))  # r_white = L^-1 r, L L^T = cov
        blocks.append((fr.stars.xy_px[idx], whiten, dirs, R0, fr.motion))
    if len(blocks) < 2:
        raise InputError(
            f"calibration needs at least 2 solved frames, got {len(blocks)} ({'; '.join(refused) or 'none given'}): "
            "pass more frames, or a closer starting focal length"
        )
    names = tuple(n for n in _GLOBALS if n in fit)
    ng = len(names)
    n_res = sum(2 * len(b[0]) for b in blocks)

    def differences_px(p):
        from starfusion.shutter import xy_at_stamp_px

        cam, line_time = _apply(camera, names, p[:ng])
        out = []
        for i, (xy, _, dirs, R0, motion) in enumerate(blocks):
            R = R0 @ Rotation.from_rotvec(p[ng + 3 * i: ng + 3 * i + 3]).as_matrix()
            pred, _ = project_to_pixels(cam, R, dirs)
            seen = xy if motion is None else xy_at_stamp_px(xy, cam, motion, line_time)
            out.append(seen - pred)
        return out

    def residuals(p):
        return np.concatenate([np.einsum("nij,nj->ni", b[1], d).ravel() for b, d in zip(blocks, differences_px(p))])

    sparsity = lil_matrix((n_res, ng + 3 * len(blocks)), dtype=int)
    row = 0
    for i, b in enumerate(blocks):
        m = 2 * len(b[0])
        sparsity[row: row + m, :ng] = 1
        sparsity[row: row + m, ng + 3 * i: ng + 3 * i + 3] = 1
        row += m
    p0 = np.zeros(ng + 3 * len(blocks))
    sol = least_squares(residuals, p0, jac_sparsity=sparsity, loss="soft_l1", f_scale=3.0, x_scale="jac")
    cam, line_time = _apply(camera, names, sol.x[:ng])
    if line_time < 0.0:
        raise InputError(f"the frames fit a negative line time ({line_time * 1e6:.1f} us): the readout direction "
                         "is the other way round, or the rates are not the camera's (pass them in the camera frame)")
    cam = replace(cam, line_time_s=line_time)
    # covariance from the Jacobian, scaled by the reduced chi-square
    J = sol.jac.toarray() if hasattr(sol.jac, "toarray") else sol.jac
    dof = max(n_res - len(p0), 1)
    chi2 = float(np.sum(sol.fun**2) / dof)
    cov = np.linalg.pinv(J.T @ J) * chi2
    sigma = {n: float(np.sqrt(cov[j, j])) for j, n in enumerate(names)}
    pix_arcsec = RAD_TO_ARCSEC / camera.fx_px

    def rms_arcsec(p):
        d = np.concatenate(differences_px(p))
        return float(np.sqrt(np.mean(np.sum(d**2, axis=1))) * pix_arcsec)

    return Calibration(
        camera=cam, fitted=names, sigma=sigma, frames_used=len(blocks), frames_refused=tuple(refused),
        stars_used=n_res // 2, rms_before_arcsec=rms_arcsec(p0), rms_after_arcsec=rms_arcsec(sol.x),
    )
