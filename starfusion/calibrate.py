"""Camera calibration from several solved frames: one set of intrinsics, one attitude per frame.

Each frame is plate-solved with the starting camera; its matched stars, in the
apparent frame of date and refracted toward the frame's vertical (as the fix
does), then enter one joint least-squares fit: focal length, radial
distortion k1 (k2 optional), principal point, and a rotation per frame.
Several frames at different attitudes separate focal length from distortion
and pin the principal point, which one frame alone cannot.
"""

from __future__ import annotations

from dataclasses import dataclass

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

_GLOBALS = ("focal_scale", "k1", "k2", "cx_px", "cy_px")


@dataclass(frozen=True)
class CalibrationFrame:
    """One frame for calibration: its detected stars, mid-exposure time and vertical."""

    stars: object  # starfusion.stars.StarList
    t_utc_ns: int
    up_cam: tuple[float, float, float] = (0.0, 0.0, 1.0)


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
    return CameraModel(camera.width_px, camera.height_px, fx, fy, cx, cy, tuple(dist))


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
    blocks, refused = [], []
    for k, fr in enumerate(frames):
        up = validate_up_cam(fr.up_cam)
        plate = solver.solve(fr.stars, camera, int(fr.t_utc_ns))
        if not plate.ok or plate.stars_matched < 10:
            refused.append(f"frame {k}: {plate.reason or 'too few matched stars'}")
            continue
        dirs, R0, _ = observed_directions(plate, int(fr.t_utc_ns), up, atmosphere)
        idx = plate.matched_star_index
        blocks.append((fr.stars.xy_px[idx], np.maximum(fr.stars.sigma_px[idx], 0.02), dirs, R0))
    if len(blocks) < 2:
        raise InputError(
            f"calibration needs at least 2 solved frames, got {len(blocks)} ({'; '.join(refused) or 'none given'}): "
            "pass more frames, or a closer starting focal length"
        )
    names = tuple(n for n in _GLOBALS if n in fit)
    ng = len(names)
    n_res = sum(2 * len(b[0]) for b in blocks)

    def residuals(p):
        cam = _apply(camera, names, p[:ng])
        out = []
        for i, (xy, sig, dirs, R0) in enumerate(blocks):
            R = R0 @ Rotation.from_rotvec(p[ng + 3 * i: ng + 3 * i + 3]).as_matrix()
            pred, _ = project_to_pixels(cam, R, dirs)
            out.append(((xy - pred) / sig[:, None]).ravel())
        return np.concatenate(out)

    sparsity = lil_matrix((n_res, ng + 3 * len(blocks)), dtype=int)
    row = 0
    for i, b in enumerate(blocks):
        m = 2 * len(b[0])
        sparsity[row: row + m, :ng] = 1
        sparsity[row: row + m, ng + 3 * i: ng + 3 * i + 3] = 1
        row += m
    p0 = np.zeros(ng + 3 * len(blocks))
    r0 = residuals(p0)
    sol = least_squares(residuals, p0, jac_sparsity=sparsity, loss="soft_l1", f_scale=3.0, x_scale="jac")
    cam = _apply(camera, names, sol.x[:ng])
    # covariance from the Jacobian, scaled by the reduced chi-square
    J = sol.jac.toarray() if hasattr(sol.jac, "toarray") else sol.jac
    dof = max(n_res - len(p0), 1)
    chi2 = float(np.sum(sol.fun**2) / dof)
    cov = np.linalg.pinv(J.T @ J) * chi2
    sigma = {n: float(np.sqrt(cov[j, j])) for j, n in enumerate(names)}
    pix_arcsec = RAD_TO_ARCSEC / camera.fx_px
    sig_all = np.concatenate([np.repeat(b[1], 2) for b in blocks])

    def rms_arcsec(r):
        return float(np.sqrt(np.mean((r * sig_all) ** 2) * 2) * pix_arcsec)

    return Calibration(
        camera=cam, fitted=names, sigma=sigma, frames_used=len(blocks), frames_refused=tuple(refused),
        stars_used=n_res // 2, rms_before_arcsec=rms_arcsec(r0), rms_after_arcsec=rms_arcsec(residuals(sol.x)),
    )
