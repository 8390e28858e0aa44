"""Star trails within one exposure: the camera's rotation rate from the stars' smear (pure math).

A camera turning at w (its inertial rate, camera axes) smears a star at ray u into a line
d = T J(u) (u x w) px long over the exposure T (J: the pinhole's derivative at u), convolved
with the PSF. Its second-moment tensor is the PSF's plus d d^T / 12; the traceless part
cancels a round PSF of any size, so each star gives two numbers, |d|^2 / 24 (cos 2a, sin 2a).
A Gauss-Newton fit of w to all of them, started from the gyro's rate, gives the rate across
the boresight and, from the stars toward the field's edge, about it.

A trail has no arrow (w and -w smear alike): the start picks the branch, so a rate is
returned only where it is well above the start's uncertainty. Below a few pixels of trail the
traceless moments are the PSF's noise (they grow with |d|^2), so slow frames give nothing;
between two solved frames the star flow (star_flow.py) says more anyway. Where the trail
says something the flow cannot is a frame whose neighbour has no stars in common with it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from starfusion.camera import CameraModel
from starfusion.stars import StarList
from starfusion.strapdown import skew

# The 3-sigma pixel threshold clips a trail's faint ends: tools/bench_trails.py measures the
# rate low by 6 / 1.5 / 0.3 / 3 % at 0.05 / 0.2 / 1 / 3 deg/s. Not corrected (it depends on
# the star's brightness), so that much goes into the sigma along the rate.
TRAIL_SCALE_SIGMA = 0.06
MIN_TRAIL_PX = 3.0  # at the boresight; below it the fit is the PSF's noise
MAX_STARS = 40
MIN_STARS = 8


@dataclass(frozen=True)
class TrailMoments:
    """Per star: centroid (px) and the traceless second moments ((Cxx - Cyy) / 2, Cxy) in px^2."""

    x_px: np.ndarray
    y_px: np.ndarray
    traceless_px2: np.ndarray

    def __len__(self) -> int:
        return int(len(self.x_px))


@dataclass(frozen=True)
class TrailRate:
    """The camera's inertial angular velocity during the exposure (camera axes, rad/s) and its 3x3
    covariance; stars used and their rms residual (px^2)."""

    rate_cam_rad_s: np.ndarray
    cov_rad2_s2: np.ndarray
    stars: int
    rms_px2: float


def window_half_px(trail_px: float, psf_sigma_px: float = 1.5) -> int:
    """Half-width of the window a trail of that length fits (neighbours stay out of short ones)."""
    return int(max(8, 0.6 * trail_px + 6 * psf_sigma_px))


def second_moments(pixels: np.ndarray, x_px, y_px, half: int, background_adu: float | None = None,
                   background_sigma_adu: float | None = None, clip_sigma: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """Second-moment tensor (n, 2, 2) of each star's background-subtracted window, and which were measured.

    Pixels under clip_sigma of the background are left out: the wide window's noise would swamp the moments.
    """
    img = np.asarray(pixels, dtype=np.float64)
    bg = float(np.median(img)) if background_adu is None else float(background_adu)
    sigma_bg = (1.4826 * float(np.median(np.abs(img - bg)))) if background_sigma_adu is None else float(background_sigma_adu)
    yy, xx = np.mgrid[-half:half + 1, -half:half + 1].astype(np.float64)
    x_px, y_px = np.asarray(x_px, dtype=np.float64), np.asarray(y_px, dtype=np.float64)
    out = np.zeros((len(x_px), 2, 2))
    ok = np.zeros(len(x_px), bool)
    for n, (x, y) in enumerate(zip(x_px, y_px)):
        x0, y0 = int(round(x)), int(round(y))
        if x0 - half < 0 or y0 - half < 0 or x0 + half >= img.shape[1] or y0 + half >= img.shape[0]:
            continue
        w = img[y0 - half:y0 + half + 1, x0 - half:x0 + half + 1] - bg
        w = np.where(w > clip_sigma * sigma_bg, w, 0.0)
        flux = w.sum()
        if flux <= 0:
            continue
        mx, my = (w * xx).sum() / flux, (w * yy).sum() / flux
        dx, dy = xx - mx, yy - my
        out[n] = np.array([[(w * dx * dx).sum(), (w * dx * dy).sum()], [(w * dx * dy).sum(), (w * dy * dy).sum()]]) / flux
        ok[n] = True
    return out, ok


def trail_moments(pixels: np.ndarray, stars: StarList, half: int, trail_px: float = 0.0,
                  max_stars: int = MAX_STARS) -> TrailMoments:
    """The brightest unsaturated trails' traceless moments.

    The detector finds a long trail as several peaks along it: detections closer than the
    expected trail length (plus the PSF) are taken as one trail, centred on their flux. A
    trail with another one in its window is left out, as is one with a saturated peak.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    x, y = np.asarray(stars.x_px, dtype=np.float64), np.asarray(stars.y_px, dtype=np.float64)
    flux = np.maximum(np.asarray(stars.flux_adu, dtype=np.float64), 0.0)
    if len(x) == 0:
        return TrailMoments(np.zeros(0), np.zeros(0), np.zeros((0, 2)))
    pairs = cKDTree(np.column_stack((x, y))).query_pairs(trail_px + 4.0, output_type="ndarray")
    adj = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(x), len(x))) if len(pairs) else \
        coo_matrix((len(x), len(x)))
    n_groups, label = connected_components(adj, directed=False)
    f_g = np.bincount(label, flux, n_groups) + 1e-12
    gx, gy = np.bincount(label, flux * x, n_groups) / f_g, np.bincount(label, flux * y, n_groups) / f_g
    sat = np.bincount(label, np.asarray(stars.saturated, bool).astype(float), n_groups) > 0
    tree = cKDTree(np.column_stack((gx, gy)))
    use = []
    for g in np.argsort(-f_g):
        if sat[g]:
            continue
        if len(tree.query_ball_point([gx[g], gy[g]], r=math.sqrt(2.0) * half + 0.6 * trail_px + 4.0)) == 1:
            use.append(g)
        if len(use) == max_stars:
            break
    use = np.asarray(use, dtype=np.int64)
    C, ok = second_moments(pixels, gx[use], gy[use], half, stars.background_adu, stars.background_sigma_adu)
    C = C[ok]
    traceless = np.column_stack((0.5 * (C[:, 0, 0] - C[:, 1, 1]), C[:, 0, 1]))
    return TrailMoments(gx[use][ok], gy[use][ok], traceless)


def trail_design(camera: CameraModel, x_px, y_px, exposure_s: float) -> np.ndarray:
    """(n, 2, 3): each star's trail vector (px) per rad/s of camera rate, T J(u) [u]x (pinhole at the undistorted ray)."""
    u = camera.pixels_to_rays_cam(np.column_stack((x_px, y_px)))
    x, y, z = u[:, 0] / u[:, 2], u[:, 1] / u[:, 2], u[:, 2]
    J = np.zeros((len(u), 2, 3))
    J[:, 0, 0] = camera.fx_px / z
    J[:, 0, 2] = -camera.fx_px * x / z
    J[:, 1, 1] = camera.fy_px / z
    J[:, 1, 2] = -camera.fy_px * y / z
    return exposure_s * J @ skew(u)


def _model(A: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Predicted traceless moments (n, 2) and their Jacobian (n, 2, 3) for rate w."""
    d = A @ w
    dx, dy = d[:, 0], d[:, 1]
    h = np.column_stack(((dx * dx - dy * dy) / 24.0, dx * dy / 12.0))
    dh = np.stack((np.stack((dx, -dy), axis=1) / 12.0, np.stack((dy, dx), axis=1) / 12.0), axis=1)  # (n, 2, 2)
    return h, dh @ A


def fit_trail_rate(moments: TrailMoments, camera: CameraModel, exposure_s: float, rate_guess_cam_rad_s: np.ndarray,
                   guess_sigma_rad_s: float, *, min_stars: int = MIN_STARS,
                   min_trail_px: float = MIN_TRAIL_PX) -> TrailRate | None:
    """The camera rate that smears the stars as measured, from the gyro's guess; None when the trails say
    too little (too few stars, trails under ``min_trail_px`` at the boresight, a rate within 3 sigma of
    the guess's own uncertainty, where its sign is not certain, or no convergence)."""
    if len(moments) < min_stars:
        return None
    A = trail_design(camera, moments.x_px, moments.y_px, exposure_s)
    A_c = trail_design(camera, [camera.cx_px], [camera.cy_px], exposure_s)[0]
    m = moments.traceless_px2
    w = np.asarray(rate_guess_cam_rad_s, dtype=np.float64).copy()
    if float(np.linalg.norm(A_c @ w)) < 0.5 * min_trail_px:
        return None  # the gyro says the trails are too short to fit (and the fit's gradient vanishes at 0)
    keep = np.ones(len(m), bool)
    for _ in range(30):
        h, H = _model(A, w)
        r = m - h
        Hk, rk = H[keep].reshape(-1, 3), r[keep].reshape(-1)
        step, *_ = np.linalg.lstsq(Hk, rk, rcond=None)
        w = w + step
        if float(np.linalg.norm(step)) < 1e-4 * max(float(np.linalg.norm(w)), 1e-9):
            h, H = _model(A, w)
            r = m - h
            res = np.linalg.norm(r, axis=1)
            s = 1.4826 * float(np.median(res[keep])) / math.sqrt(2.0) + 1e-12
            new = res < 4.0 * s * math.sqrt(2.0)  # blends, cosmic rays, a star at the window's edge
            if np.array_equal(new, keep) or new.sum() < min_stars:
                break
            keep = new
    else:
        return None
    if keep.sum() < min_stars:
        return None
    Hk, rk = H[keep].reshape(-1, 3), r[keep].reshape(-1)
    dof = max(len(rk) - 3, 1)
    s2 = float(rk @ rk) / dof
    info = Hk.T @ Hk
    if np.linalg.cond(info) > 1e12:
        return None
    cov = s2 * np.linalg.inv(info) + TRAIL_SCALE_SIGMA**2 * np.outer(w, w)
    rate = float(np.linalg.norm(w))
    if float(np.linalg.norm(A_c @ w)) < min_trail_px or rate < 3.0 * guess_sigma_rad_s:
        return None
    return TrailRate(w, cov, int(keep.sum()), float(math.sqrt(s2)))


def trail_rate(pixels: np.ndarray, stars: StarList, camera: CameraModel, exposure_s: float,
               rate_guess_cam_rad_s: np.ndarray, guess_sigma_rad_s: float, **kw) -> TrailRate | None:
    """Detected stars' trails -> the camera's rate during the exposure (see ``fit_trail_rate``)."""
    A_c = trail_design(camera, [camera.cx_px], [camera.cy_px], exposure_s)[0]
    guess_px = float(np.linalg.norm(A_c @ np.asarray(rate_guess_cam_rad_s, dtype=np.float64)))
    moments = trail_moments(pixels, stars, window_half_px(guess_px), guess_px)
    return fit_trail_rate(moments, camera, exposure_s, rate_guess_cam_rad_s, guess_sigma_rad_s, **kw)
