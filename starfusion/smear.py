"""Stars smeared into trails by the camera's rotation during an exposure.

Pure numpy/OpenCV on one frame (pixels: docs/conventions.md). Given the
camera's inertial angular velocity over the exposure (``CameraMotion``: from
the gyro, given, or measured from the trails by ``starfusion.image_rate``), every
star's trail is predicted, found with a filter matched to it, and measured
at mid-exposure with a covariance that follows the trail:

1. Trail geometry: a star seen along the camera ray ``d`` at mid-exposure is
   seen along ``Exp(-theta(t)) d`` at time t, theta(t) the camera's rotation
   since mid-exposure (rate and angular acceleration); projected through the
   camera, ``trail_nodes_px`` gives its pixel path at equal time steps.
   A constant rotation traces the same curve either way round, so the path
   (and the mid-exposure position) does not depend on the rate's sign (a
   rolling shutter's move to the stamp does: ``starfusion.shutter``).
2. Detection: the background-subtracted frame, binned 2x or 4x for long
   trails (a trail of 100 px keeps its SNR at a quarter of the pixels), is
   correlated with the trail of each tile's centre blurred by the PSF (tiles
   small enough that the trail changes by under a PSF width within one).
   Peaks above ``threshold_sigma`` (robust noise of the filtered image),
   one per trail (weaker peaks inside a stronger one's trail are dropped).
3. Measurement: each candidate's pixels within 3.5 PSF sigmas of its trail are
   fitted (weighted Gauss-Newton) by the trail model: a Gaussian across the
   path times an erf step at each end along it, in curvilinear coordinates
   of the predicted path, parameters along-track and across-track shift,
   flux and local background. Pixel variance: background noise plus the
   model over the gain (estimated from the residuals when not given). The
   inverse normal matrix, scaled by the reduced chi-square when above 1, is
   the position covariance: along-track it comes from the two ends only
   (~sigma_psf / SNR_end), across-track from the whole trail. The trail is
   then re-predicted at the fitted position and fitted again.
4. Clean-up: fits that converge onto a stronger star's trail, fits worse
   than ``MAX_TRAIL_CHI2`` (blends, a rate that does not match the trails)
   and faint fits are dropped.
5. The rate checked (``MotionMismatch``): the brightest trails' fitted length
   and turn against the prediction, and the light beyond their predicted ends
   (a rate under the true one fits pieces of the real trails); short trails
   measured as point sources get the second check (``check_short_trails``).
   A sign-flipped rate draws the same trails; a rolling shutter's rows tell it
   (``starfusion.shutter.rate_error_from_rows``, in the fix).

The PSF sigma is fitted on the brightest trails when not given.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from scipy.special import ndtr

from starfusion.camera import CameraModel
from starfusion.errors import InputError, StarfusionError
from starfusion.stars import StarList
from starfusion.strapdown import so3_exp

# Longest trail (px, over the field) measured from point-source detections refitted along their
# path (``refit_short_trails``); longer ones are found and measured as trails (``detect_trails``).
# The point-source detector finds a star of 6 px at ~80 % of its still SNR.
MIN_TRAIL_PX = 6.0
# Trails up to this long that the trail detector finds too few of (faint, at its lower end) are
# measured from point-source detections instead, with the motion (their light's mean is off
# mid-exposure by the rate's change; a rolling shutter needs the rate too).
SHORT_FALLBACK_PX = 2.0 * MIN_TRAIL_PX
# Fits whose reduced chi-square exceeds this are not a lone trail of the predicted shape.
MAX_TRAIL_CHI2 = 3.0
# Detection threshold in sigmas of the matched-filtered image; a measured trail's flux SNR at least
# this (the fit's flux sigma: a trail's light is spread, so fewer reach the point-source 10).
TRAIL_THRESHOLD_SIGMA = 6.0
TRAIL_MIN_SNR = 6.0
# Stars measured per frame: plate solvers need ~10-30; more costs time for little.
MAX_TRAIL_STARS = 60
# Nodes on each trail's predicted path (8 segments: the chord error of a curved
# trail is 1/64 of its sagitta).
_N_NODES = 9
_RT2PI = math.sqrt(2.0 * math.pi)
_DEFAULT_PSF_SIGMA_PX = 1.2
_BAND_SIGMAS = 3.5
_MIDDLE_ROWS = 32
# Added to every measured position's variance per axis: fainter stars' trails crossing a trail and the
# PSF's sub-pixel phase across it (measured on rendered frames: 0.02-0.05 px at high SNR).
_POSITION_FLOOR_PX = 0.03
_SHORT_WINDOW_SIGMAS = 2.5


@dataclass(frozen=True)
class CameraMotion:
    """The camera's rotation during one exposure.

    rate_cam_rad_s: inertial angular velocity of the camera, camera frame, at
    mid-exposure (a gyro's reading rotated into the camera frame).
    accel_cam_rad_s2: its rate of change (bends the trails; zeros if unknown).
    exposure_s: integration time. rate_sigma_rad_s / accel_sigma_rad_s2:
    1-sigma per axis of the rate and of its change (0 if exact); the latter
    is what the mid-exposure attitude is uncertain by (``path_attitude_cov_rad2``).
    path_cam_rad: optional (K, 3), K odd >= 3: the rotation itself, integrated
    from the gyro (rotation vectors, camera frame at mid-exposure, from
    mid-exposure to K equal times from the exposure's start to its end, middle
    row zero; linear in between), used instead of rate and acceleration (which
    then only size the search). angle_random_walk_rad_rt_s: the gyro's noise
    density, the path's own error. smooth_path_cam_rad: optional, the same
    shape: a smooth fit's path (a polynomial through the gyro's samples),
    along which short trails are measured (``smooth``), its light-mean offset
    known to smooth_offset_sigma_rad per axis. smooth_fits: False when the
    rate's samples show changes the fit does not follow (a roll into a turn,
    a sharp gust): short trails are then measured along the path too. source:
    where it came from ("gyro", "given").
    """

    rate_cam_rad_s: np.ndarray
    exposure_s: float
    accel_cam_rad_s2: np.ndarray = None  # type: ignore[assignment]
    rate_sigma_rad_s: float = 0.0
    accel_sigma_rad_s2: float = 0.0
    path_cam_rad: np.ndarray | None = None
    angle_random_walk_rad_rt_s: float = 0.0
    smooth_path_cam_rad: np.ndarray | None = None
    smooth_offset_sigma_rad: float = 0.0
    smooth_fits: bool = True
    source: str = "given"

    def __post_init__(self):
        w = np.asarray(self.rate_cam_rad_s, dtype=np.float64).reshape(-1)
        if w.shape != (3,) or not np.all(np.isfinite(w)):
            raise InputError(f"rate_cam_rad_s={self.rate_cam_rad_s!r}: pass 3 finite rad/s in the camera frame")
        if np.linalg.norm(w) > 10.0:
            raise InputError(f"camera rate {np.degrees(np.linalg.norm(w)):.0f} deg/s: pass at most 570 deg/s (10 rad/s)")
        a = np.zeros(3) if self.accel_cam_rad_s2 is None else np.asarray(self.accel_cam_rad_s2, dtype=np.float64).reshape(-1)
        if a.shape != (3,) or not np.all(np.isfinite(a)):
            raise InputError(f"accel_cam_rad_s2={self.accel_cam_rad_s2!r}: pass 3 finite rad/s^2 or None")
        e = float(self.exposure_s)
        if not (np.isfinite(e) and 0.0 < e <= 60.0):
            raise InputError(f"exposure_s={self.exposure_s!r}: pass the exposure time in seconds (0 < t <= 60)")
        for name in ("rate_sigma_rad_s", "accel_sigma_rad_s2", "angle_random_walk_rad_rt_s", "smooth_offset_sigma_rad"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise InputError(f"{name}={v!r}: pass a non-negative 1-sigma")
        for name in ("path_cam_rad", "smooth_path_cam_rad"):
            if getattr(self, name) is not None:
                object.__setattr__(self, name, _checked_path(name, getattr(self, name), e))
        object.__setattr__(self, "rate_cam_rad_s", w)
        object.__setattr__(self, "accel_cam_rad_s2", a)
        object.__setattr__(self, "exposure_s", e)

    def path_attitude_cov_rad2(self, *, trails: bool) -> np.ndarray:
        """Covariance (camera frame, rad^2) of the mid-exposure attitude the stars give, from what the
        motion does not know of the path. Trails are measured by their ends and point sources by their
        light's mean, so what counts is the mid-exposure attitude relative to the ends' centre or to
        the mean: the rate's change lies alpha T^2 / 8 (trails) or alpha T^2 / 24 (points) from it, a
        gyro's angle random walk N gives N^2 T / 4 (about the rate's axis) or N^2 T / 12 (two walks out
        from the middle; trails across their length average it as points do). The
        rate's own error moves both ends alike (no first-order change of the mid). Trails follow the
        path where there is one, points the smooth motion where it fits (``smooth``)."""
        T = self.exposure_s
        if self.path_cam_rad is not None and (trails or not self.smooth_fits):
            walk = self.angle_random_walk_rad_rt_s**2 * T
            w = np.linalg.norm(self.rate_cam_rad_s)
            if not trails or w == 0.0:
                return walk / (4.0 if trails else 12.0) * np.eye(3)
            # about the rate's axis the walk moves stars along their trails (the ends place them: T / 4),
            # about the other axes across them (the whole trail places them, as a point's mean: T / 12)
            u = self.rate_cam_rad_s / w
            return walk / 12.0 * np.eye(3) + walk / 6.0 * np.outer(u, u)
        if not trails and self.smooth_path_cam_rad is not None:
            return self.smooth_offset_sigma_rad**2 * np.eye(3)
        return (self.accel_sigma_rad_s2 * T**2 / (8.0 if trails else 24.0)) ** 2 * np.eye(3)

    def smooth(self) -> "CameraMotion":
        """This motion with the smooth fit's path in place of the gyro's (or, without one, rate and rate
        change only). Point sources are measured with it: the mean of a short trail is offset from
        mid-exposure (by alpha T^2 / 24 for a steady change of rate), which a smooth fit through the
        gyro's samples knows to ~0.7" where the raw path (its angle random walk) knows it to ~2" per
        axis (tactical, 0.5 s). Where the fit does not follow the samples (``smooth_fits`` False) the
        motion is returned as it is."""
        if not self.smooth_fits:
            return self
        return replace(self, path_cam_rad=self.smooth_path_cam_rad, smooth_path_cam_rad=None, angle_random_walk_rad_rt_s=0.0)

    def rotations(self, t_s: np.ndarray) -> np.ndarray:
        """(K, 3, 3) camera rotations from mid-exposure to each time: the path where given (linear
        between its rows), else second order in the angular acceleration."""
        t = np.asarray(t_s, dtype=np.float64).reshape(-1)
        if self.path_cam_rad is not None:
            taus = np.linspace(-0.5, 0.5, len(self.path_cam_rad)) * self.exposure_s
            phi = np.column_stack([np.interp(t, taus, self.path_cam_rad[:, k]) for k in range(3)])
            # beyond the exposure (a rolling shutter's rows, milliseconds): on at the rate there
            h = 0.5 * self.exposure_s
            over = np.clip(np.abs(t) - h, 0.0, None) * np.sign(t)
            if np.any(over):
                end_rate = self.rate_cam_rad_s[None] + self.accel_cam_rad_s2[None] * (np.sign(t) * h)[:, None]
                phi = phi + end_rate * over[:, None]
            return so3_exp(phi)
        # Rotation vector omega t + alpha t^2 / 2 and the commutator term of a rate that turns (Magnus expansion).
        w, a = self.rate_cam_rad_s, self.accel_cam_rad_s2
        phi = w[None] * t[:, None] + 0.5 * a[None] * (t * t)[:, None] + np.cross(w, a)[None] * (t**3 / 12.0)[:, None]
        return so3_exp(phi)

    def trail_length_px(self, camera: CameraModel) -> float:
        """Longest trail over a 5x5 grid of the image, px."""
        gx, gy = np.meshgrid(np.linspace(0, camera.width_px - 1, 5), np.linspace(0, camera.height_px - 1, 5))
        nodes = trail_nodes_px(camera, np.column_stack((gx.ravel(), gy.ravel())), self, n_nodes=3)
        return float(np.max(_path_length(nodes)))


def _checked_path(name: str, value, exposure_s: float) -> np.ndarray:
    path = np.array(value, dtype=np.float64, copy=True)
    if path.ndim != 2 or path.shape[1] != 3 or path.shape[0] < 3 or path.shape[0] % 2 == 0:
        raise InputError(f"{name} has shape {path.shape}: pass (K, 3) rotation vectors, K odd >= 3")
    if not np.all(np.isfinite(path)) or float(np.max(np.abs(path[path.shape[0] // 2]))) > 1e-9:
        raise InputError(f"{name}: pass finite rotation vectors with the middle row zero (mid-exposure)")
    if float(np.max(np.linalg.norm(path, axis=1))) > 5.0 * exposure_s:
        raise InputError(f"{name} turns by more than 10 rad/s on average: pass rad, not deg")
    path.setflags(write=False)
    return path


def trail_nodes_px(camera: CameraModel, xy_px: np.ndarray, motion: CameraMotion, n_nodes: int = _N_NODES,
                   *, slices: bool = False) -> np.ndarray:
    """(N, n_nodes, 2) pixel path over the exposure of stars at ``xy_px`` (N, 2) at mid-exposure; node n//2 is mid.

    Nodes at equal times from the exposure's start to its end, or with ``slices`` at the middles of
    n_nodes equal slices of it (their mean is the light's mean over the exposure; with the ends
    included it would weigh the ends double).
    """
    from starfusion.solvers.refit import pixels_to_rays

    xy = np.asarray(xy_px, dtype=np.float64).reshape(-1, 2)
    rays = pixels_to_rays(camera, xy)
    if slices:
        taus = ((np.arange(n_nodes) + 0.5) / n_nodes - 0.5) * motion.exposure_s
    else:
        taus = np.linspace(-0.5, 0.5, n_nodes) * motion.exposure_s
    R = motion.rotations(taus)  # camera at t relative to mid: v_cam(t) = R(t)^T v_cam(0)
    v = np.einsum("nj,kji->nki", rays, R)  # rows: v_cam(0)^T R(t)  (= (R(t)^T v)^T)
    out = _project(camera, v)
    if camera.line_time_s > 0.0 and len(xy):
        # a rolling shutter exposes the trail's rows at their own times: the node of phase tau is seen
        # line_time x (its row - the mid's row) later than tau (a 12 deg/s trail along the rows is 1 %
        # longer); two fixed-point steps (a star crosses a row in far more than a line time)
        for _ in range(2):
            t = taus[None, :] + camera.row_time_offset_s(out[..., 1]) - camera.row_time_offset_s(xy[:, None, 1])
            t = np.where(np.isfinite(t), t, taus[None, :])
            Rt = motion.rotations(t.ravel()).reshape(len(xy), n_nodes, 3, 3)
            out = _project(camera, np.einsum("nj,nkji->nki", rays, Rt))
    out[:, n_nodes // 2] = xy
    return out


def _project(camera: CameraModel, v: np.ndarray) -> np.ndarray:
    z = np.where(v[..., 2] > 1e-6, v[..., 2], np.nan)
    xn, yn = v[..., 0] / z, v[..., 1] / z
    if camera.has_distortion:
        from starfusion.solvers.refit import _distort

        xn, yn = _distort(xn, yn, np.asarray(tuple(camera.dist_coeffs) + (0.0,) * (5 - len(camera.dist_coeffs)))[:5])
    return np.stack((camera.fx_px * xn + camera.cx_px, camera.fy_px * yn + camera.cy_px), axis=-1)


def _path_length(nodes: np.ndarray) -> np.ndarray:
    return np.sum(np.linalg.norm(np.diff(nodes, axis=-2), axis=-1), axis=-1)


def refit_short_trails(
    pixels: np.ndarray,
    stars: StarList,
    camera: CameraModel,
    motion: CameraMotion,
    *,
    saturation_adu: float | None = None,
    background=None,
) -> StarList:
    """Point-source detections of a frame whose trails are short (under ``MIN_TRAIL_PX``, or up to
    ``SHORT_FALLBACK_PX`` where the trail detector found too few) measured again at mid-exposure,
    with covariance.

    A windowed centroid finds the core of the light, which is not the mid-exposure position once the
    path bends (a rate that changes during the exposure: a gust, a roll into a turn, alpha T^2 / 8 of
    rotation between the ends, 5" at 0.1 deg/s^2 over 0.5 s). Each star is fitted by its predicted
    path: the mean of pixel-integrated Gaussians at ``_N_NODES`` equal-time nodes (spacing under a PSF sigma for the
    trails this serves), parameters position, flux, background; the PSF sigma first from the
    brightest. Saturated stars keep their plateau centroid, moved by the path's mean offset.
    Nodes at the middles of equal time slices (``trail_nodes_px(slices=True)``) of the smooth
    motion (``CameraMotion.smooth``).
    """
    from starfusion.detect import estimate_background

    n = len(stars)
    if n == 0:
        return stars
    img = np.asarray(pixels, dtype=np.float32)
    bg = estimate_background(img) if background is None else background
    # nodes under ~half a pixel apart (a binned PSF is 0.6 px: sparser nodes ripple the model)
    length = motion.trail_length_px(camera)
    n_nodes = max(_N_NODES, 2 * min(int(math.ceil(length)), 40) + 1)
    nodes = trail_nodes_px(camera, stars.xy_px, motion.smooth(), n_nodes, slices=True)
    rel = nodes - nodes[:, n_nodes // 2 : n_nodes // 2 + 1]
    ok_path = np.all(np.isfinite(rel), axis=(1, 2))
    rel = np.where(ok_path[:, None, None], rel, 0.0)
    bg_var = max(bg.median_sigma_adu, 1e-6) ** 2
    fit_rows = np.flatnonzero(~np.asarray(stars.saturated, bool) & ok_path)
    x = stars.x_px.copy()
    y = stars.y_px.copy()
    cov = stars.position_cov_px2().copy()
    # saturated: the plateau's centroid is the light's mean over the path
    sat_rows = np.flatnonzero(np.asarray(stars.saturated, bool) & ok_path)
    shift = rel.mean(axis=1)
    x[sat_rows] -= shift[sat_rows, 0]
    y[sat_rows] -= shift[sat_rows, 1]
    if len(fit_rows):
        sigma = _DEFAULT_PSF_SIGMA_PX
        bright = fit_rows[:10]
        f = _fit_nodes(img, bg, saturation_adu, stars.xy_px[bright], rel[bright], sigma, bg_var, fit_sigma=True)
        good = f["ok"] & (f["chi2"] < 2 * MAX_TRAIL_CHI2)
        if good.any():
            sigma = float(np.clip(np.median(f["sigma"][good]), 0.3, 20.0))
        f = _fit_nodes(img, bg, saturation_adu, stars.xy_px[fit_rows], rel[fit_rows], sigma, bg_var)
        done = fit_rows[f["ok"]]
        x[done], y[done] = f["c"][f["ok"], 0], f["c"][f["ok"], 1]
        cov[done] = f["cov"][f["ok"]] * np.maximum(f["chi2"][f["ok"]], 1.0)[:, None, None] + _POSITION_FLOOR_PX**2 * np.eye(2)
    return replace(stars, x_px=x, y_px=y, cov_px2=cov, sigma_px=np.sqrt(0.5 * np.trace(cov, axis1=1, axis2=2)))


def _inverse_gain(r: np.ndarray, model_adu: np.ndarray, w: np.ndarray, bg_var: float) -> float:
    """ADU per electron from fit residuals: E[r^2] = bg_var + model / gain + (c model)^2, the last term
    a model that is a little off (1 % of a bright star's core), which would otherwise pass for shot noise."""
    mm = (model_adu * w).ravel()
    y = ((r * r - bg_var) * w).ravel()
    use = w.ravel() > 0
    A = np.column_stack((mm[use], mm[use] ** 2))
    if len(A) < 3:
        return 0.0
    coef, *_ = np.linalg.lstsq(A, y[use], rcond=None)
    return float(max(coef[0], 0.0))


def _pixel_profile(u: np.ndarray, sigma: np.ndarray):
    """A unit Gaussian integrated over pixels of centre offset u (px), and its derivatives by the
    centre and by sigma: the PSF is as narrow as a pixel in these cameras, and a point-sampled model
    would be biased by the star's sub-pixel phase."""
    a = (u + 0.5) / sigma
    b = (u - 0.5) / sigma
    pa = np.exp(-0.5 * a * a) / _RT2PI
    pb = np.exp(-0.5 * b * b) / _RT2PI
    e = ndtr(a) - ndtr(b)
    de_dc = -(pa - pb) / sigma
    de_ds = -(a * pa - b * pb) / sigma
    return e, de_dc, de_ds


def _fit_nodes(img, bg, saturation_adu, xy, rel, sigma, bg_var, *, fit_sigma: bool = False, iters: int = 6):
    """Gauss-Newton fit of the mean-of-Gaussians path model (pixel-integrated) to windows around ``xy``."""
    k = len(xy)
    # a tight window: a faint neighbour inside it pulls the fit (the still detector's window is the PSF)
    reach = float(np.max(np.abs(rel))) + _SHORT_WINDOW_SIGMAS * sigma + 1.0
    half = int(math.ceil(reach))
    h, w = img.shape
    offs = np.arange(-half, half + 1)
    cx0, cy0 = np.rint(xy[:, 0]).astype(int), np.rint(xy[:, 1]).astype(int)
    inside = (cx0 - half >= 0) & (cx0 + half < w) & (cy0 - half >= 0) & (cy0 + half < h)
    cx0, cy0 = np.clip(cx0, half, w - half - 1), np.clip(cy0, half, h - half - 1)
    xs = (cx0[:, None] + offs[None, :]).astype(np.float64)  # (k, n) columns
    ys = (cy0[:, None] + offs[None, :]).astype(np.float64)  # (k, n) rows
    Xi = np.broadcast_to(xs[:, None, :], (k, len(offs), len(offs))).astype(int)
    Yi = np.broadcast_to(ys[:, :, None], (k, len(offs), len(offs))).astype(int)
    raw = img[Yi, Xi].astype(np.float64)
    V = raw - bg.level_at(Xi.astype(np.float64), Yi.astype(np.float64))
    W = np.isfinite(V).astype(np.float64)
    if saturation_adu is not None:
        W *= raw < saturation_adu
    V = np.where(W > 0, V, 0.0)
    c = np.asarray(xy, dtype=np.float64).copy()
    sig = np.full(k, float(sigma))
    b = np.zeros(k)
    flux = np.maximum((V * W).sum(axis=(1, 2)), 1.0)
    inv_gain = 0.0
    npar = 5 if fit_sigma else 4
    n_nodes = rel.shape[1]

    def model(c, sig):
        s = sig[:, None, None]
        ux = xs[:, None, :] - (c[:, 0, None, None] + rel[:, :, 0, None])  # (k, K, n)
        uy = ys[:, None, :] - (c[:, 1, None, None] + rel[:, :, 1, None])
        ex, ex_c, ex_s = _pixel_profile(ux, s)
        ey, ey_c, ey_s = _pixel_profile(uy, s)
        # rows (y) x columns (x), averaged over the nodes
        m = np.einsum("kqr,kqc->krc", ey, ex) / n_nodes
        mx = np.einsum("kqr,kqc->krc", ey, ex_c) / n_nodes
        my = np.einsum("kqr,kqc->krc", ey_c, ex) / n_nodes
        ms = (np.einsum("kqr,kqc->krc", ey_s, ex) + np.einsum("kqr,kqc->krc", ey, ex_s)) / n_nodes
        return m, mx, my, ms

    for it in range(iters):
        m, mx, my, ms = model(c, sig)
        var = bg_var + np.maximum(flux[:, None, None] * m, 0.0) * inv_gain
        wt = W / var
        r = (V - flux[:, None, None] * m - b[:, None, None]) * W
        cols = [flux[:, None, None] * mx, flux[:, None, None] * my, m, np.ones_like(m)]
        if fit_sigma:
            cols.append(flux[:, None, None] * ms)
        J = np.stack(cols, axis=-1).reshape(k, -1, npar)
        JwT = np.swapaxes(J * wt.reshape(k, -1, 1), 1, 2)
        A = JwT @ J + 1e-12 * np.eye(npar)
        g_ = (JwT @ r.reshape(k, -1, 1))[..., 0]
        try:
            step = np.linalg.solve(A, g_[..., None])[..., 0]
        except np.linalg.LinAlgError:
            break
        step[~np.all(np.isfinite(step), axis=1)] = 0.0
        c += np.clip(step[:, :2], -2.0, 2.0)
        flux = np.maximum(flux + step[:, 2], 1e-3)
        b += step[:, 3]
        if fit_sigma:
            sig = np.clip(sig + step[:, 4], 0.3, 20.0)
    m, mx, my, ms = model(c, sig)
    r = (V - flux[:, None, None] * m - b[:, None, None]) * W
    inv_gain = _inverse_gain(r, flux[:, None, None] * m, W, bg_var)
    var = bg_var + np.maximum(flux[:, None, None] * m, 0.0) * inv_gain
    npx = W.sum(axis=(1, 2))
    chi2 = (r * r / var).sum(axis=(1, 2)) / np.maximum(npx - npar, 1.0)
    J = np.stack([flux[:, None, None] * mx, flux[:, None, None] * my, m, np.ones_like(m)], axis=-1).reshape(k, -1, 4)
    A = np.swapaxes(J * (W / var).reshape(k, -1, 1), 1, 2) @ J + 1e-12 * np.eye(4)
    cov = np.full((k, 2, 2), np.nan)
    fin = np.all(np.isfinite(A), axis=(1, 2))
    if fin.any():
        cov[fin] = np.linalg.inv(A[fin])[:, :2, :2]
    moved = np.hypot(*(c - xy).T)
    ok = (inside & fin & np.all(np.isfinite(c), axis=1) & (moved < half) & (chi2 <= 2 * MAX_TRAIL_CHI2)
          & np.all(np.isfinite(cov), axis=(1, 2)))
    return {"c": c, "cov": cov, "sigma": sig, "chi2": chi2, "ok": ok}


# ---------------------------------------------------------------- detection


def _kernel(path_rel: np.ndarray, sigma_px: float) -> np.ndarray:
    """The trail (nodes relative to its mid point) drawn densely and blurred by the PSF, unit sum."""
    import cv2

    reach = float(np.max(np.abs(path_rel), initial=0.0))
    half = int(math.ceil(reach + 3.0 * sigma_px + 1.0))
    k = np.zeros((2 * half + 1, 2 * half + 1), np.float32)
    length = float(_path_length(path_rel))
    m = max(int(length * 3.0), 1)
    s = np.linspace(0.0, len(path_rel) - 1.0, m)
    x = np.interp(s, np.arange(len(path_rel)), path_rel[:, 0]) + half
    y = np.interp(s, np.arange(len(path_rel)), path_rel[:, 1]) + half
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - x0, y - y0
    for dx, dy, w in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
        np.add.at(k, (y0 + dy, x0 + dx), w.astype(np.float32))
    k = cv2.GaussianBlur(k, (0, 0), max(sigma_px, 0.5))
    return k / float(k.sum())


def _binned_signal(img: np.ndarray, bg, f: int) -> np.ndarray:
    """The frame binned f x f (block means) minus its background, NaN as 0."""
    import cv2

    from starfusion.detect import _upsample

    h, w = (img.shape[0] // f) * f, (img.shape[1] // f) * f
    binned = img[:h, :w] if f == 1 else cv2.resize(img[:h, :w], (w // f, h // f), interpolation=cv2.INTER_AREA)
    # the background's node grid (every 16 px) is the same grid every 16 / f binned pixels
    level = _upsample(bg.level_adu, bg.step_px // f, h // f, w // f)
    return np.nan_to_num(binned - level, nan=0.0, posinf=0.0, neginf=0.0)


def _binning(length_px: float, psf_sigma_px: float | None, step_px: int) -> int:
    """Detection binning: long trails keep >= 16-40 binned pixels and the filter's cost falls as f^4;
    the binned PSF stays >= 0.3 px (sharper, faint trails fall between bins: measured)."""
    f = 1 if length_px < 32 else (2 if length_px < 160 else 4)
    if psf_sigma_px is not None:
        while f > 1 and psf_sigma_px / f < 0.3:
            f //= 2
    return f if step_px % f == 0 else 1


def _tiles(camera: CameraModel, motion: CameraMotion, sigma_px: float) -> tuple[int, int]:
    """Tile grid so that within a tile the trail's end points move by under ~a PSF sigma + 1 px."""
    gx, gy = np.meshgrid(np.linspace(0, camera.width_px - 1, 5), np.linspace(0, camera.height_px - 1, 5))
    ends = trail_nodes_px(camera, np.column_stack((gx.ravel(), gy.ravel())), motion, n_nodes=3)
    d = (ends[:, 2] - ends[:, 0]).reshape(5, 5, 2)
    tol = 2.0 * sigma_px + 2.0  # a kernel this far off loses ~10 % of the SNR; the fit, not the filter, measures
    across_x = float(np.max(np.linalg.norm(np.diff(d, axis=1), axis=-1))) * 4  # change over the width
    across_y = float(np.max(np.linalg.norm(np.diff(d, axis=0), axis=-1))) * 4
    return int(np.clip(math.ceil(across_y / tol), 1, 6)), int(np.clip(math.ceil(across_x / tol), 1, 8))


def _matched_filter(img: np.ndarray, camera: CameraModel, motion: CameraMotion, sigma_px: float, binning: int):
    """Correlate the binned signal with the local trail; the filtered image in units of its noise, binned grid."""
    import cv2

    h, w = img.shape
    ty, tx = _tiles(camera, motion, sigma_px)
    out = np.empty_like(img)
    sig_b = math.sqrt(sigma_px**2 / binning**2 + (1.0 - 1.0 / binning**2) / 12.0)
    tiles = [(i * h // ty, (i + 1) * h // ty, j * w // tx, (j + 1) * w // tx) for i in range(ty) for j in range(tx)]
    centres = np.array([[(x0 + x1) / 2 * binning, (y0 + y1) / 2 * binning] for y0, y1, x0, x1 in tiles])
    paths = trail_nodes_px(camera, centres, motion)  # all tiles at once: one rotation set, not one per tile
    for (y0, y1, x0, x1), path in zip(tiles, paths):
        k = _kernel((path - path[_N_NODES // 2]) / binning, sig_b)
        m = k.shape[0] // 2
        ya, yb, xa, xb = max(y0 - m, 0), min(y1 + m, h), max(x0 - m, 0), min(x1 + m, w)
        f = cv2.filter2D(img[ya:yb, xa:xb], cv2.CV_32F, k, borderType=cv2.BORDER_REFLECT)
        out[y0:y1, x0:x1] = f[y0 - ya:y1 - ya, x0 - xa:x1 - xa]
    sample = out[::2, ::2]
    med = float(np.median(sample))
    mad = 1.4826 * float(np.median(np.abs(sample - med)))
    return (out - med) / max(mad, 1e-12)


def _candidates(filt: np.ndarray, binning: int, threshold: float, camera, motion, max_n: int) -> np.ndarray:
    """Peaks of the filtered image, one per trail, strongest first: (N, 2) full-resolution pixels."""
    import cv2
    from scipy.spatial import cKDTree

    dil = cv2.dilate(filt, np.ones((5, 5), np.uint8))
    pk = np.argwhere((filt == dil) & (filt > threshold))
    if len(pk) == 0:
        return np.zeros((0, 2))
    vals = filt[pk[:, 0], pk[:, 1]]
    order = np.argsort(-vals)[: 20 * max_n]
    xy = (pk[order][:, ::-1].astype(np.float64) + 0.5) * binning - 0.5
    ends = trail_nodes_px(camera, xy, motion, n_nodes=3)
    d = ends[:, 2] - ends[:, 0]
    length = np.linalg.norm(d, axis=1)
    u = d / np.maximum(length, 1e-9)[:, None]
    tree = cKDTree(xy)
    suppressed = np.zeros(len(xy), bool)
    keep = []
    for i in range(len(xy)):
        if suppressed[i]:
            continue
        keep.append(i)
        if len(keep) >= max_n:
            break
        near = np.asarray(tree.query_ball_point(xy[i], 0.75 * length[i] + 4.0), dtype=int)
        rel = xy[near] - xy[i]
        along = np.abs(rel @ u[i])
        across = np.abs(rel[:, 0] * u[i, 1] - rel[:, 1] * u[i, 0])
        suppressed[near[(along < 0.75 * length[i] + 3.0) & (across < 3.0 + binning)]] = True
    return xy[keep]


# ---------------------------------------------------------------- measurement


def _path_coordinates(rel: np.ndarray):
    """The trail's own frame and its time density along it, from nodes at equal times (mid node at 0).

    Axis u: the chord, or the nodes' principal direction where the path folds back (a rate that
    changes sign during the exposure, e.g. a roll into a turn) and its chord is short. Along u, each
    pair of consecutive nodes holds an equal share of the exposure: the light per pixel follows the
    time spent there, so a trail that slows down or turns back is modelled as it is. Returns (u, node
    along / across coordinates sorted along u, segment intervals lo, hi (S,), their weights (S,)).
    A trail of uniform speed that never turns back is one segment.
    """
    chord = rel[-1] - rel[0]
    extent = float(np.max(np.linalg.norm(rel - rel.mean(axis=0), axis=1)))
    cl = float(np.hypot(*chord))
    if cl > 1e-9 and cl >= extent:
        u = chord / cl
    elif extent > 1e-9:
        _, _, vt = np.linalg.svd(rel - rel.mean(axis=0))
        u = vt[0]
    else:
        u = np.array([1.0, 0.0])
    nrm = np.array([-u[1], u[0]])
    ns = rel @ u
    nn = rel @ nrm
    d = np.diff(ns)
    monotone = np.all(d > 0) or np.all(d < 0)
    if monotone and np.ptp(np.abs(d)) <= 0.03 * np.mean(np.abs(d)):
        lo, hi, wts = np.array([ns.min()]), np.array([ns.max()]), np.ones(1)
    else:
        lo, hi = np.minimum(ns[:-1], ns[1:]), np.maximum(ns[:-1], ns[1:])
        wts = np.full(len(d), 1.0 / len(d))
    order = np.argsort(ns, kind="stable")
    return u, nrm, ns[order], nn[order], lo, hi, wts


@dataclass
class _Pixels:
    s: np.ndarray  # (k, M) along-track coordinate of each pixel (from the mid-exposure point)
    n: np.ndarray  # across-track, from the path
    v: np.ndarray  # background-subtracted value
    w: np.ndarray  # 1 = a pixel of this star, 0 = padding
    lo: np.ndarray  # (k, S) the time segments' intervals along the track
    hi: np.ndarray
    seg_w: np.ndarray  # (k, S) their shares of the exposure (0 = padding)
    frames: np.ndarray  # (k, 2, 2) columns: along and across unit vectors
    rows: np.ndarray  # which candidates these are

    def take(self, a: np.ndarray) -> "_Pixels":
        return _Pixels(self.s[a], self.n[a], self.v[a], self.w[a], self.lo[a], self.hi[a], self.seg_w[a],
                       self.frames[a], self.rows[a])


def _rect_pixels(cx: float, cy: float, ux: float, uy: float, half_along: float, half_across: float):
    """Integer pixels inside a rotated rectangle (centre, unit axis u, half sizes), row by row."""
    ext_y = abs(uy) * half_along + abs(ux) * half_across
    rows = np.arange(math.ceil(cy - ext_y), math.floor(cy + ext_y) + 1)
    dy = rows - cy
    lo = np.full(rows.shape, -np.inf)
    hi = np.full(rows.shape, np.inf)
    # |(x - cx) ux + dy uy| <= A and |-(x - cx) uy + dy ux| <= B, each an interval in x for a row
    for a, b, half in ((ux, dy * uy, half_along), (-uy, dy * ux, half_across)):
        if abs(a) > 1e-12:
            e1, e2 = (-half - b) / a, (half - b) / a
            lo = np.maximum(lo, np.minimum(e1, e2))
            hi = np.minimum(hi, np.maximum(e1, e2))
        else:
            inside = np.abs(b) <= half
            lo = np.where(inside, lo, np.inf)
    x0 = np.ceil(cx + lo).astype(np.int64)
    x1 = np.floor(cx + hi).astype(np.int64)
    count = np.maximum(x1 - x0 + 1, 0)
    total = int(count.sum())
    yy = np.repeat(rows, count)
    start = np.repeat(x0 - np.concatenate(([0], np.cumsum(count)[:-1])), count)
    xx = start + np.arange(total)
    return xx, yy


def _gather(img, bg, saturation_adu, centres, paths, reach) -> list[_Pixels]:
    """Each candidate's pixels near its predicted trail, in the trail's frame; grouped by the number
    of time segments its model needs (one for a uniform trail), so that simple trails stay cheap."""
    h, w = img.shape
    items = []
    for i, (c, nodes) in enumerate(zip(centres, paths)):
        rel = nodes - c
        if not np.all(np.isfinite(rel)):
            continue
        u, nrm, ns, nn, lo, hi, wts = _path_coordinates(rel)
        mid_n = 0.5 * (nn.min() + nn.max())
        half_across = reach + 0.5 * float(np.ptp(nn)) + 1.0
        centre = c + u * 0.5 * (ns.min() + ns.max()) + nrm * mid_n
        xx, yy = _rect_pixels(centre[0], centre[1], u[0], u[1], 0.5 * float(np.ptp(ns)) + reach + 1.0, half_across)
        if len(xx) == 0 or xx.min() < 0 or yy.min() < 0 or xx.max() >= w or yy.max() >= h:
            continue
        dx, dy = xx - c[0], yy - c[1]
        sp = dx * u[0] + dy * u[1]
        n = dx * nrm[0] + dy * nrm[1] - np.interp(sp, ns, nn)
        band = (np.abs(n) <= reach) & (sp >= ns[0] - reach) & (sp <= ns[-1] + reach)
        if len(wts) == 1:
            # Along-track position comes from the two ends, across-track from the whole trail (and is
            # ~10x better already): a long uniform trail's middle is thinned to _MIDDLE_ROWS rows.
            end_zone = 2.0 * reach + 2.0
            middle = (sp > lo[0] + end_zone) & (sp < hi[0] - end_zone)
            step = max(1, int((hi[0] - lo[0] - 2 * end_zone) / _MIDDLE_ROWS))
            if step > 1:
                band &= ~middle | (np.floor(np.abs(sp)).astype(np.int64) % step == 0)  # the same rows either way round
        xx, yy, sp, n = xx[band], yy[band], sp[band], n[band]
        raw = img[yy, xx]
        v = raw - bg.level_at(xx, yy)
        ok = np.isfinite(v)
        if saturation_adu is not None:
            ok &= raw < saturation_adu
        if np.count_nonzero(ok) < 12:
            continue
        items.append((i, sp[ok], n[ok], v[ok].astype(np.float64), lo, hi, wts, np.column_stack((u, nrm))))
    groups = []
    for n_seg in sorted({len(it[6]) for it in items}):
        its = [it for it in items if len(it[6]) == n_seg]
        m = max(len(it[1]) for it in its)
        k = len(its)
        S, N, V, W = (np.zeros((k, m)) for _ in range(4))
        for r, (_, sp, n, v, *_rest) in enumerate(its):
            S[r, : len(sp)], N[r, : len(sp)], V[r, : len(sp)], W[r, : len(sp)] = sp, n, v, 1.0
        groups.append(_Pixels(S, N, V, W, np.array([it[4] for it in its]), np.array([it[5] for it in its]),
                              np.array([it[6] for it in its]), np.array([it[7] for it in its]),
                              np.array([it[0] for it in its])))
    return groups


def _model(p: _Pixels, da, dn, sigma, by_sigma: bool = False):
    """Unit-flux trail model and its derivatives by the along / across shifts and (``by_sigma``, else
    None) by sigma: a Gaussian across the path times, along it, each time segment's uniform stretch
    blurred by the PSF."""
    s2 = sigma * sigma
    k0 = 1.0 / (_RT2PI * sigma)
    a = p.s - da
    n = p.n - dn
    g = np.exp(-0.5 * n * n / s2) * k0
    h = np.zeros_like(a)
    dh = np.zeros_like(a)
    dh_s = np.zeros_like(a) if by_sigma else None
    for j in range(p.lo.shape[1]):
        lo, hi = p.lo[:, j : j + 1], p.hi[:, j : j + 1]
        wl = p.seg_w[:, j : j + 1] / np.maximum(hi - lo, 1e-2)
        ua, ub = (a - lo) / sigma, (a - hi) / sigma
        ea, eb = np.exp(-0.5 * ua * ua), np.exp(-0.5 * ub * ub)
        h += wl * (ndtr(ua) - ndtr(ub))
        dh += wl * (ea - eb) * k0
        if by_sigma:
            dh_s -= wl * (ua * ea - ub * eb) * k0
    m = g * h
    d_da = -g * dh
    d_dn = m * n / s2
    d_sig = m * (n * n / s2 - 1.0) / sigma + g * dh_s if by_sigma else None
    return m, d_da, d_dn, d_sig


def _fit(p: _Pixels, sigma, bg_var, inv_gain, iters: int, fit_sigma: bool = False, start=None):
    """Weighted Gauss-Newton over all candidates at once, from zero shift and ``start`` = (flux, b) per
    candidate when given. Returns da, dn, flux, b, sigma, cov (n, 4, 4), chi2, residuals, model."""
    k = p.v.shape[0]
    da = np.zeros((k, 1))
    dn = np.zeros((k, 1))
    if start is None:
        b = np.zeros((k, 1))
        flux = np.maximum((p.v * p.w).sum(axis=1, keepdims=True), 1.0)
    else:
        flux, b = (np.asarray(x, dtype=np.float64).reshape(k, 1).copy() for x in start)
    sig = np.full((k, 1), float(sigma))
    npar = 5 if fit_sigma else 4
    active = np.ones(k, bool)
    for _ in range(iters):
        a = np.flatnonzero(active)  # converged stars are left as they are
        q = p.take(a)
        m, m_a, m_n, m_s = _model(q, da[a], dn[a], sig[a], fit_sigma)
        fa = flux[a]
        var = bg_var + np.maximum(fa * m, 0.0) * inv_gain
        wt = q.w / var
        r = (q.v - fa * m - b[a]) * q.w
        cols = [fa * m_a, fa * m_n, m, np.ones_like(m)] + ([fa * m_s] if fit_sigma else [])
        J = np.stack(cols, axis=-1)
        JwT = np.swapaxes(J * wt[..., None], 1, 2)
        A = JwT @ J + 1e-12 * np.eye(npar)
        g = (JwT @ r[..., None])[..., 0]
        try:
            step = np.linalg.solve(A, g[..., None])[..., 0]
        except np.linalg.LinAlgError:
            step = np.zeros((len(a), npar))
        step[~np.all(np.isfinite(step), axis=1)] = 0.0
        da[a] += np.clip(step[:, 0:1], -8.0, 8.0)
        dn[a] += np.clip(step[:, 1:2], -2.0, 2.0)
        flux[a] = np.maximum(fa + step[:, 2:3], 1e-3)
        b[a] += step[:, 3:4]
        if fit_sigma:
            sig[a] = np.clip(sig[a] + step[:, 4:5], 0.3, 20.0)
        # converged: a step under 0.01 px is a tenth of the best stars' sigma (and of the floor)
        active[a] = (np.abs(step[:, 0]) > 1e-2) | (np.abs(step[:, 1]) > 1e-2)
        if not active.any():
            break
    m, m_a, m_n, _ = _model(p, da, dn, sig)
    var = bg_var + np.maximum(flux * m, 0.0) * inv_gain
    r = (p.v - flux * m - b) * p.w
    npx = p.w.sum(axis=1)
    chi2 = (r * r / var).sum(axis=1) / np.maximum(npx - npar, 1.0)
    J = np.stack([flux * m_a, flux * m_n, m, np.ones_like(m)], axis=-1)
    A = np.swapaxes(J * (p.w / var)[..., None], 1, 2) @ J + 1e-12 * np.eye(4)
    ok = np.all(np.isfinite(A), axis=(1, 2))
    cov = np.full((k, 4, 4), np.nan)
    if ok.any():
        cov[ok] = np.linalg.inv(A[ok])
    return dict(da=da[:, 0], dn=dn[:, 0], flux=flux[:, 0], b=b[:, 0], sigma=sig[:, 0], cov=cov, chi2=chi2, r=r, m=m * flux)


def _psf_sigma(img, bg, sat, camera, motion, xy, sigma0, bg_var, inv_gain) -> float:
    """The PSF sigma fitted on the trails at xy (the brightest), from sigma0; sigma0 when none fits."""
    paths = trail_nodes_px(camera, xy, motion)
    fitted = [_fit(p, sigma0, bg_var, inv_gain, iters=8, fit_sigma=True)
              for p in _gather(img, bg, sat, xy, paths, _BAND_SIGMAS * sigma0 + 1.5)]
    sig = np.concatenate([f["sigma"][np.isfinite(f["sigma"]) & (f["chi2"] < 2 * MAX_TRAIL_CHI2)] for f in fitted] or [np.zeros(0)])
    return float(np.clip(np.median(sig), 0.3, 20.0)) if len(sig) else float(sigma0)


class MotionMismatch(StarfusionError):
    """The trails in the frame are not those the given rate predicts (a wrong or stale rate)."""


# The rate is refused when the brightest trails' fitted length scale or turn about their middle differ
# from the prediction beyond their fit's uncertainty (with a floor for the model's own imperfection):
# a rate 2x or half off would fit every star to the wrong part of its trail, one 20 deg off its axis
# changes the trails' lengths by 12-28 % across the field (measured).
_SHAPE_FLOOR_SCALE = 0.03
_SHAPE_FLOOR_TURN_RAD = math.radians(1.0)
_SHAPE_MAX_CHI2 = 9.0  # per degree of freedom, over the check stars: far beyond chance
_CHECK_STARS = 8
_CHECK_MIN_SNR = 10.0


def _shape_fit(p: _Pixels, da, dn, flux, b, sigma, bg_var, inv_gain, iters: int = 6):
    """Fit each trail's length scale and turn about its middle with its position, flux, background."""
    k = p.s.shape[0]
    x = np.column_stack((da, dn, flux, b, np.ones(k), np.zeros(k)))  # da, dn, flux, b, scale, turn

    def model(x):
        q = _Pixels(p.s, p.n - x[:, 5:6] * p.s, p.v, p.w, p.lo * x[:, 4:5], p.hi * x[:, 4:5], p.seg_w, p.frames, p.rows)
        m, m_a, m_n, _ = _model(q, x[:, 0:1], x[:, 1:2], sigma)
        return m, m_a, m_n

    for _ in range(iters):
        m, m_a, m_n = model(x)
        eps = 1e-4
        xs = x.copy()
        xs[:, 4] += eps
        m_l = (model(xs)[0] - m) / eps
        f = x[:, 2:3]
        var = bg_var + np.maximum(f * m, 0.0) * inv_gain
        r = (p.v - f * m - x[:, 3:4]) * p.w
        J = np.stack((f * m_a, f * m_n, m, np.ones_like(m), f * m_l, f * m_n * p.s), axis=-1)
        JwT = np.swapaxes(J * (p.w / var)[..., None], 1, 2)
        A = JwT @ J + 1e-12 * np.eye(6)
        step = np.linalg.solve(A, (JwT @ r[..., None]))[..., 0]
        step[~np.all(np.isfinite(step), axis=1)] = 0.0
        step[:, 4] = np.clip(step[:, 4], -0.3, 0.3)
        step[:, 5] = np.clip(step[:, 5], -0.2, 0.2)
        x += step
        x[:, 4] = np.clip(x[:, 4], 0.2, 5.0)
    cov = np.linalg.inv(A)
    npx = p.w.sum(axis=1)
    chi2 = (r * r / var).sum(axis=1) / np.maximum(npx - 6, 1.0)
    scale = np.sqrt(np.maximum(chi2, 1.0))
    return x[:, 4], np.sqrt(cov[:, 4, 4]) * scale, x[:, 5], np.sqrt(cov[:, 5, 5]) * scale


# A rate well under the true one predicts trails shorter than the real ones, and pieces of the real
# trails fit as trails of the predicted length (the length fit sees no end within its window): given
# half the rate, 1 of 140 frames was fixed 38 km off (NEES 7,000, measured). The light beyond each
# predicted end tells: the median over the check stars (a fainter star's trail beyond one star's end does not
# refuse a frame) of the larger end's share of the light along the trail's middle, ~0 with the right
# rate, ~1 with half of it.
_BEYOND_MAX_SHARE = 0.5


def _light_beyond_ends(img, bg, camera, motion, centres, sigma) -> tuple[float, float, int]:
    """Median over the stars of the larger share of light beyond the predicted ends, its median noise,
    and the number of stars it was measured on. Beyond an end: where the trail would be were the
    rotation twice the predicted one (each point of the end's outer half of the path twice as far
    from the middle), leaving out what lies within the PSF's reach of the predicted trail itself (a
    path that folds back at a rate reversal); the share is the median signal there over the median along
    the middle half of the predicted trail, on three lines 0.8 PSF sigma apart."""
    from scipy.ndimage import map_coordinates

    h, w = img.shape
    ends = trail_nodes_px(camera, centres, motion, n_nodes=3)
    length = float(np.nanmedian(np.linalg.norm(ends[:, 2] - ends[:, 0], axis=1)))
    if not np.isfinite(length) or length <= 0.0:
        return 0.0, math.inf, 0
    k = int(np.clip(2.0 * length, 81, 801)) | 1  # nodes under 0.5 px apart
    nodes = trail_nodes_px(camera, centres, motion, n_nodes=k)  # (N, k, 2), equal times
    tau = np.linspace(-0.5, 0.5, k)
    gap = 2.0 * sigma + 0.5  # the end's PSF tail
    noise = float(bg.median_sigma_adu)
    off = 0.8 * sigma

    def sample(pts):
        """Background-subtracted values along pts (M, 2) and across it; NaN outside the frame."""
        d = np.gradient(pts, axis=0)
        nrm = np.column_stack((-d[:, 1], d[:, 0])) / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
        p = np.concatenate([pts + o * nrm for o in (-off, 0.0, off)])
        inside = np.all(np.isfinite(p), axis=1) & (p[:, 0] >= 0) & (p[:, 1] >= 0) & (p[:, 0] <= w - 1) & (p[:, 1] <= h - 1)
        p = p[inside]
        if len(p) < 12:
            return None
        v = map_coordinates(img, [p[:, 1], p[:, 0]], order=1, mode="nearest") - bg.level_at(p[:, 0], p[:, 1])
        v = v[np.isfinite(v)]
        # independent pixels: ~1.5 per px of the line's length (the 3 lines span ~2 px across)
        arc = float(np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1)))
        # the median, not the mean: a neighbour's trail in line with this one covers part of the
        # stretch (two refusals of the right rate at 7.5-8.6 deg/s, 2x2 binned, were that)
        return (float(np.median(v)), 1.25 * noise / math.sqrt(max(1.5 * arc, 1.0))) if len(v) >= 12 else None

    shares, sigmas = [], []
    for path in nodes:
        if not np.all(np.isfinite(path)):
            continue
        mid = path[k // 2]
        middle = sample(path[np.abs(tau) <= 0.25])
        if middle is None or middle[0] < 5.0 * middle[1]:  # no trail there to compare with
            continue
        side = []
        for outer in (tau <= -0.25, tau >= 0.25):
            rel = path[outer] - mid
            far = float(np.max(np.linalg.norm(rel, axis=1)))
            if far <= 0.0:
                continue
            # twice the rotation; for short trails far enough to clear the end's PSF by 3 px
            scale = max(2.0, 1.0 + (gap + 3.0) / far)
            q = mid + scale * rel
            clear = np.min(np.linalg.norm(q[:, None, :] - path[None, :, :], axis=2), axis=1) > gap
            got = sample(q[clear]) if clear.sum() >= 4 else None
            if got is not None:
                side.append((got[0] / middle[0], got[1] / middle[0]))
        if side:
            share, s_ = max(side)
            shares.append(share)
            sigmas.append(s_)
    if not shares:
        return 0.0, math.inf, 0
    return float(np.median(shares)), float(np.median(sigmas)), len(shares)


def _refuse_light_beyond_ends(img, bg, camera, motion, centres, sigma) -> None:
    """Raise MotionMismatch when light goes on beyond the trails' predicted ends (``_light_beyond_ends``)."""
    share, share_sigma, n_share = _light_beyond_ends(img, bg, camera, motion, centres, sigma)
    if n_share >= 3 and share > _BEYOND_MAX_SHARE and share > 3.0 * share_sigma:
        raise MotionMismatch(
            f"the star trails go on beyond the ends the given rate ({np.degrees(np.linalg.norm(motion.rate_cam_rad_s)):.2f} deg/s) "
            f"predicts ({100 * share:.0f} % of their light there, median of {n_share}): the rate is too low; pass the "
            "camera's rate during this exposure (gyro, camera frame, inertial)"
        )


def _trail_shapes(img, bg, sat, camera, motion, centres, sigma, bg_var, inv_gain, reach):
    """Each trail's fitted length scale and turn about its middle, their 1-sigma, and which stars they
    are (rows of ``centres``)."""
    paths = trail_nodes_px(camera, centres, motion)
    out = [[], [], [], [], []]
    for p in _gather(img, bg, sat, centres, paths, reach):
        f = _fit(p, sigma, bg_var, inv_gain, iters=4)
        fitted = _shape_fit(p, f["da"], f["dn"], f["flux"], np.zeros(len(f["da"])), sigma, bg_var, inv_gain)
        for arr, v in zip(out, fitted + (p.rows,)):
            arr.extend(np.asarray(v).tolist())
    scale, s_sig, turn, t_sig, rows = (np.asarray(a, dtype=np.float64) for a in out)
    ok = np.isfinite(scale) & np.isfinite(turn) & np.isfinite(s_sig) & np.isfinite(t_sig)
    return scale[ok], s_sig[ok], turn[ok], t_sig[ok], rows[ok].astype(np.int64)


def _check_motion(img, bg, sat, camera, motion, centres, sigma, bg_var, inv_gain, reach) -> None:
    """Raise MotionMismatch when the brightest trails are not of the predicted length and direction,
    when light goes on beyond their predicted ends, or when fewer than three can be measured: an
    unchecked rate could place every star wrong, so such a frame is refused, not guessed."""
    if len(centres) < 3:
        raise MotionMismatch(f"only {len(centres)} star trail(s) found to check the given rate against (3 needed): "
                             "a longer exposure or a slower turn gives more")
    _refuse_light_beyond_ends(img, bg, camera, motion, centres, sigma)
    scale, s_sig, turn, t_sig, _ = _trail_shapes(img, bg, sat, camera, motion, centres, sigma, bg_var, inv_gain, reach)
    if len(scale) < 3:
        raise MotionMismatch(f"only {len(scale)} star trail(s) could be measured to check the given rate against "
                             "(3 needed): a longer exposure or a slower turn gives more")
    ds = np.hypot(s_sig, _SHAPE_FLOOR_SCALE)
    dt = np.hypot(t_sig, _SHAPE_FLOOR_TURN_RAD)
    chi2 = float(np.mean(((scale - 1.0) / ds) ** 2 + (turn / dt) ** 2) / 2.0)
    if chi2 > _SHAPE_MAX_CHI2:
        raise MotionMismatch(
            f"the star trails are {np.median(scale):.2f}x the length and turned {np.degrees(np.median(turn)):+.1f} deg "
            f"from what the given rate ({np.degrees(np.linalg.norm(motion.rate_cam_rad_s)):.2f} deg/s) predicts "
            f"(chi-square {chi2:.0f} per degree of freedom): pass the camera's rate during this exposure (gyro, "
            "camera frame, inertial), or none to treat the frame as still"
        )


def check_short_trails(pixels: np.ndarray, stars: StarList, camera: CameraModel, motion: CameraMotion, *,
                       background=None) -> None:
    """Raise MotionMismatch when light goes on beyond the predicted ends of the brightest point-source
    detections' trails: the short-trail path (``refit_short_trails``) would otherwise fit trails twice
    the predicted length as pieces (given half the rate, a 0.75 deg/s frame was fixed 5.9 km off with
    NEES 11,000, measured). Silent with fewer than 3 unsaturated detections."""
    from starfusion.detect import estimate_background

    img = np.asarray(pixels, dtype=np.float32)
    bg = estimate_background(img) if background is None else background
    use = np.flatnonzero(~np.asarray(stars.saturated, bool))
    use = use[np.argsort(-np.asarray(stars.snr)[use])][:_CHECK_STARS]
    if len(use) < 3:
        return
    _refuse_light_beyond_ends(img, bg, camera, motion, stars.xy_px[use], _DEFAULT_PSF_SIGMA_PX)


@dataclass(frozen=True)
class TrailShapes:
    """Trails measured against a motion's prediction: at xy_px (N, 2), the predicted trail vector
    predicted_px (N, 2; end minus start, px), the measured length over the predicted (scale) and the
    turn about the trail's middle (rad, image plane, x toward y), each with its 1-sigma."""

    xy_px: np.ndarray
    predicted_px: np.ndarray
    scale: np.ndarray
    scale_sigma: np.ndarray
    turn_rad: np.ndarray
    turn_sigma_rad: np.ndarray

    def __len__(self) -> int:
        return int(len(self.scale))


def measure_trail_shapes(pixels: np.ndarray, camera: CameraModel, motion: CameraMotion, xy_px: np.ndarray, *,
                         saturation_adu: float | None = None, background=None) -> TrailShapes:
    """The length and direction of the trails at ``xy_px`` (mid-exposure, e.g. ``detect_trails``'
    brightest) against those ``motion`` predicts; the PSF sigma fitted on them."""
    from starfusion.detect import estimate_background

    img = np.asarray(pixels, dtype=np.float32)
    bg = estimate_background(img) if background is None else background
    xy = np.asarray(xy_px, dtype=np.float64).reshape(-1, 2)
    bg_var = max(bg.median_sigma_adu, 1e-6) ** 2
    sat = None if saturation_adu is None else float(saturation_adu)
    sigma = _psf_sigma(img, bg, sat, camera, motion, xy, _DEFAULT_PSF_SIGMA_PX, bg_var, 0.0)
    reach = _BAND_SIGMAS * sigma + 1.5
    scale, s_sig, turn, t_sig, rows = _trail_shapes(img, bg, sat, camera, motion, xy, sigma, bg_var, 0.0, reach)
    ends = trail_nodes_px(camera, xy[rows], motion, n_nodes=3)
    return TrailShapes(xy[rows], ends[:, 2] - ends[:, 0], scale, s_sig, turn, t_sig)


def detect_trails(
    pixels: np.ndarray,
    camera: CameraModel,
    motion: CameraMotion,
    *,
    saturation_adu: float | None = None,
    psf_sigma_px: float | None = None,
    gain_e_per_adu: float | None = None,
    threshold_sigma: float = TRAIL_THRESHOLD_SIGMA,
    max_stars: int = MAX_TRAIL_STARS,
    background=None,
    check_motion: bool = True,
) -> StarList:
    """Stars of a smeared frame at mid-exposure, brightest first, with per-star covariance ``cov_px2``.

    pixels: (H, W) ADU; camera: intrinsics of this image; motion: the
    camera's rotation during the exposure. See the module notes. An empty
    frame gives an empty list, never an error. check_motion: raise
    ``MotionMismatch`` when the brightest trails' length or direction is not
    the predicted one (a wrong rate would fit every star at the wrong place).
    """
    from starfusion.detect import estimate_background

    if not isinstance(motion, CameraMotion):
        raise InputError(f"motion is {type(motion).__name__}: pass a starfusion.smear.CameraMotion")
    img = np.asarray(pixels, dtype=np.float32)
    if img.ndim != 2 or img.shape != (camera.height_px, camera.width_px):
        raise InputError(f"image is {img.shape[::-1]} px, camera {camera.width_px}x{camera.height_px}: pass this image's intrinsics")
    bg = estimate_background(img) if background is None else background
    sat = None if saturation_adu is None else float(saturation_adu)
    bg_var = max(bg.median_sigma_adu, 1e-6) ** 2
    inv_gain = 0.0 if gain_e_per_adu is None else 1.0 / float(gain_e_per_adu)
    h, w = img.shape

    def empty() -> StarList:
        z = np.zeros(0)
        return StarList(z, z, z, z, z, np.zeros(0, bool), w, h, bg.median_level_adu, bg.median_sigma_adu,
                        cov_px2=np.zeros((0, 2, 2)))

    length = motion.trail_length_px(camera)
    sigma0 = _DEFAULT_PSF_SIGMA_PX if psf_sigma_px is None else float(psf_sigma_px)
    binning = _binning(length, sigma0 if psf_sigma_px is not None else None, bg.step_px)
    xy = _candidates(_matched_filter(_binned_signal(img, bg, binning), camera, motion, sigma0, binning),
                     binning, threshold_sigma, camera, motion, max_stars)
    if len(xy) == 0:
        return empty()
    reach = _BAND_SIGMAS * sigma0 + 1.5
    sigma = sigma0
    if psf_sigma_px is None:
        # the PSF (and with it the band) from the brightest trails first
        sigma = _psf_sigma(img, bg, sat, camera, motion, xy[:10], sigma0, bg_var, inv_gain)
        reach = _BAND_SIGMAS * sigma + 1.5
        finer = _binning(length, sigma, bg.step_px)
        if finer < binning:  # a PSF this sharp loses faint trails in bins this coarse: find them again
            binning = finer
            xy = _candidates(_matched_filter(_binned_signal(img, bg, binning), camera, motion, sigma, binning),
                             binning, threshold_sigma, camera, motion, max_stars)
            if len(xy) == 0:
                return empty()
    centres = xy.copy()
    for rep, iters in enumerate((10, 4)):
        paths = trail_nodes_px(camera, centres, motion)
        groups = _gather(img, bg, sat, centres, paths, reach)
        if not groups:
            return empty()
        # the second pass starts from the first's flux and background (its shifts are in the centres)
        fits = [_fit(p, sigma, bg_var, inv_gain, iters=iters,
                     start=None if rep == 0 else (fit["flux"][p.rows], fit["b"][p.rows])) for p in groups]
        if gain_e_per_adu is None and rep == 0:
            inv_gain = _inverse_gain(np.concatenate([f["r"].ravel() for f in fits]),
                                     np.concatenate([f["m"].ravel() for f in fits]),
                                     np.concatenate([p.w.ravel() for p in groups]), bg_var)
        rows = np.concatenate([p.rows for p in groups])
        frames = np.concatenate([p.frames for p in groups])
        fit = {key: np.concatenate([f[key] for f in fits]) for key in ("da", "dn", "flux", "b", "cov", "chi2")}
        shift = np.einsum("kij,kj->ki", frames, np.column_stack((fit["da"], fit["dn"])))
        centres = centres[rows] + shift
        fit_frames = frames
    cov_xy = np.einsum("kij,kjl,kml->kim", fit_frames, fit["cov"][:, :2, :2], fit_frames)
    cov_xy = cov_xy * np.maximum(fit["chi2"], 1.0)[:, None, None] + _POSITION_FLOOR_PX**2 * np.eye(2)
    flux = fit["flux"]
    flux_sigma = np.sqrt(np.maximum(fit["cov"][:, 2, 2], 1e-30))
    snr = flux / flux_sigma
    ok = (np.all(np.isfinite(cov_xy), axis=(1, 2)) & np.all(np.isfinite(centres), axis=1)
          & (fit["chi2"] <= MAX_TRAIL_CHI2) & (snr >= TRAIL_MIN_SNR)
          & (centres[:, 0] >= -0.5) & (centres[:, 0] < w - 0.5) & (centres[:, 1] >= -0.5) & (centres[:, 1] < h - 0.5))
    idx = np.flatnonzero(ok)
    idx = idx[np.argsort(-snr[idx])]
    # one star per trail: a fit inside a stronger fit's trail converged onto that star
    kept: list[int] = []
    if len(idx):
        ends = trail_nodes_px(camera, centres[idx], motion, n_nodes=3)
        d = ends[:, 2] - ends[:, 0]
        lens = np.linalg.norm(d, axis=1)
        u = d / np.maximum(lens, 1e-9)[:, None]
        for a in range(len(idx)):
            dup = False
            for b_ in kept:
                rel = centres[idx[a]] - centres[idx[b_]]
                along = abs(rel @ u[b_])
                across = abs(rel[0] * u[b_, 1] - rel[1] * u[b_, 0])
                if along < 0.5 * lens[b_] + 2.0 and across < 3.0:
                    dup = True
                    break
            if not dup:
                kept.append(a)
    sel = idx[np.array(kept, dtype=int)] if kept else np.zeros(0, int)
    if check_motion and len(sel) >= 3:  # fewer stars: the frame is refused as starless downstream
        bright = sel[snr[sel] >= _CHECK_MIN_SNR]
        if len(bright) < 3:  # a faint frame: its best trails check the rate less tightly, but they check it
            bright = sel
        bright = bright[np.argsort(-snr[bright])][:_CHECK_STARS]
        _check_motion(img, bg, sat, camera, motion, centres[bright], sigma, bg_var, inv_gain, reach)
    sel = sel[np.argsort(-flux[sel], kind="stable")]
    cov_sel = cov_xy[sel]
    return StarList(
        x_px=centres[sel, 0],
        y_px=centres[sel, 1],
        flux_adu=flux[sel],
        snr=snr[sel],
        sigma_px=np.sqrt(0.5 * np.trace(cov_sel, axis1=1, axis2=2)),
        saturated=np.zeros(len(sel), bool),
        width_px=w,
        height_px=h,
        background_adu=bg.median_level_adu,
        background_sigma_adu=bg.median_sigma_adu,
        cov_px2=cov_sel,
    )
