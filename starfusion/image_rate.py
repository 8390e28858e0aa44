"""The camera's rate during an exposure from its stars' trails alone (no gyro, no hint).

A frame fixed with neither a gyro nor ``fix --rate-deg-s`` may still be smeared. Its trails give the
rate, up to its sign (a constant rotation draws the same trail either way round):

1. Blobs: the background-subtracted frame binned f x f (f = 1, 2, 4, 8: a long trail's SNR per bin
   grows with f, a short one needs the full resolution) and smoothed, thresholded at
   ``BLOB_THRESHOLD_SIGMA``; each connected blob's light-weighted second moments (full-resolution px).
   The moments' traceless part is the trail's alone (binning, smoothing and a round PSF add to both
   axes alike), so each blob gives |d|^2 / 24 (cos 2a, sin 2a) for a trail d, without its arrow.
2. First rate: each trail's vector solves T J(u) [u]x w = d up to its arrow
   (``fusion.measurements.star_trail.trail_design``); blends of two trails are gross outliers, so w
   is found by consensus over pairs of trails and refitted on the trails that agree with it. The
   threshold cuts the faint ends, so w is a few per cent low. The binning with the most trails in
   agreement is kept.
3. Refinement: the trails found with that rate (``smear.detect_trails``) are fitted for their length
   and turn against the prediction (``smear.measure_trail_shapes``); the differences, weighted by
   their fit's sigma, correct w by least squares (twice). Its covariance comes from that fit.

The sign is left to the fix (``starfusion.fix``): with a global shutter it does not matter; with a
rolling shutter the rows tell it, and the fix tries both. Pure numpy/OpenCV on one frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from starfusion.camera import CameraModel
from starfusion.errors import InputError

BLOB_THRESHOLD_SIGMA = 4.0
MIN_TRAILS = 5  # a 3-parameter rate from 2 numbers a trail, with outliers to reject
MAX_BLOBS = 60
# Trails measured to refine the rate; their scale's fit sigma gets this floor (the trail model's own
# imperfection: _SHAPE_FLOOR_SCALE in smear is the check's, three times it).
REFINE_STARS = 16
_REFINE_FLOOR_SCALE = 0.01
_REFINE_FLOOR_TURN_RAD = math.radians(0.3)


@dataclass(frozen=True)
class ImageRate:
    """The rate the trails give. rate_cam_rad_s: inertial angular velocity (camera frame, rad/s, up
    to its sign), cov_rad2_s2 its 3x3 covariance; None when the frame is still (trails under
    ``smear.MIN_TRAIL_PX``) or the trails cannot give it (``reason``). trails: how many were used;
    trail_length_px: their median length."""

    rate_cam_rad_s: np.ndarray | None
    cov_rad2_s2: np.ndarray | None
    exposure_s: float
    trails: int
    trail_length_px: float
    still: bool
    reason: str = ""

    def motion(self, sign: float = 1.0):
        """As a ``smear.CameraMotion`` (source "image"), with the rate's sign given."""
        from starfusion.smear import CameraMotion

        if self.rate_cam_rad_s is None:
            raise InputError(f"no rate from the image: {self.reason or 'a still frame'}")
        sigma = math.sqrt(max(float(np.max(np.linalg.eigvalsh(self.cov_rad2_s2))), 0.0))
        return CameraMotion(sign * self.rate_cam_rad_s, self.exposure_s, rate_sigma_rad_s=sigma, source="image")


@dataclass(frozen=True)
class _Blobs:
    xy_px: np.ndarray  # (N, 2) light-weighted centroids, full resolution
    traceless_px2: np.ndarray  # (N, 2) ((Cxx - Cyy) / 2, Cxy)
    length_px: np.ndarray  # sqrt(12 (l1 - l2)): the trail's length for a line
    flux: np.ndarray


def _blobs(img: np.ndarray, bg, f: int) -> _Blobs:
    """Connected blobs above the threshold in the frame binned f x f, brightest first."""
    import cv2

    from starfusion.smear import _binned_signal

    sig = _binned_signal(img, bg, f)
    sm = cv2.GaussianBlur(sig, (0, 0), 1.0)
    sample = sm[::2, ::2]
    med = float(np.median(sample))
    noise = 1.4826 * float(np.median(np.abs(sample - med)))
    mask = (sm - med > BLOB_THRESHOLD_SIGMA * max(noise, 1e-9)).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if n <= 1:
        z = np.zeros((0, 2))
        return _Blobs(z, z, np.zeros(0), np.zeros(0))
    ys, xs = np.nonzero(labels)
    lab = labels[ys, xs]
    w = np.maximum(sm[ys, xs] - med, 0.0).astype(np.float64)
    W = np.bincount(lab, w, n) + 1e-12
    mx, my = np.bincount(lab, w * xs, n) / W, np.bincount(lab, w * ys, n) / W
    dx, dy = xs - mx[lab], ys - my[lab]
    cxx, cyy, cxy = (np.bincount(lab, w * a, n) / W for a in (dx * dx, dy * dy, dx * dy))
    h, wd = sm.shape
    x0, y0 = stats[:, cv2.CC_STAT_LEFT], stats[:, cv2.CC_STAT_TOP]
    x1, y1 = x0 + stats[:, cv2.CC_STAT_WIDTH], y0 + stats[:, cv2.CC_STAT_HEIGHT]
    keep = (stats[:, cv2.CC_STAT_AREA] >= 3) & (x0 > 0) & (y0 > 0) & (x1 < wd) & (y1 < h)  # cut trails are short
    keep[0] = False
    idx = np.flatnonzero(keep)
    idx = idx[np.argsort(-W[idx])][:MAX_BLOBS]
    f2 = float(f * f)
    a, b = 0.5 * (cxx[idx] - cyy[idx]) * f2, cxy[idx] * f2
    # l1 - l2 = 2 sqrt(a^2 + b^2) for the tensor's eigenvalues; a line of length L adds L^2 / 12 to l1
    length = np.sqrt(24.0 * np.hypot(a, b))
    xy = np.column_stack(((mx[idx] + 0.5) * f - 0.5, (my[idx] + 0.5) * f - 0.5))
    return _Blobs(xy, np.column_stack((a, b)), length, W[idx])


def _first_rate(camera: CameraModel, blobs: _Blobs, exposure_s: float):
    """The rate from the blobs' trail vectors, (rate, cov, inliers) or None. Each vector d solves
    T J(u) [u]x w = d up to its arrow; blends of two trails are gross outliers, so the rate is found by
    consensus (RANSAC over pairs of trails, both relative arrows, each trail's arrow then chosen by the
    model; seeded) among the longest blobs and refitted on those within ``_inlier_px`` of it."""
    from starfusion.fusion.measurements.star_trail import trail_design

    # a faint trail breaks into pieces above the threshold, each short but along the trail: only the
    # longest blobs (whole trails; for a roll, those far from its axis) give the rate's size
    whole = blobs.length_px >= 0.5 * float(np.percentile(blobs.length_px, 90))
    if whole.sum() < MIN_TRAILS:
        return None
    xy, length, traceless = blobs.xy_px[whole], blobs.length_px[whole], blobs.traceless_px2[whole]
    A = trail_design(camera, xy[:, 0], xy[:, 1], exposure_s)
    ang = 0.5 * np.arctan2(traceless[:, 1], traceless[:, 0])
    d = length[:, None] * np.column_stack((np.cos(ang), np.sin(ang)))
    tol = _inlier_px(length)
    n = len(d)

    def score(w):
        pred = A @ w
        s = np.where(np.sum(pred * d, axis=1) >= 0, 1.0, -1.0)
        r = np.linalg.norm(s[:, None] * d - pred, axis=1)
        return r < tol, s, r

    rng = np.random.default_rng(0)
    best, best_n = None, 0
    for _ in range(min(300, n * (n - 1))):
        i, j = rng.choice(n, 2, replace=False)
        for sj in (1.0, -1.0):
            w, *_ = np.linalg.lstsq(np.concatenate((A[i], A[j])), np.concatenate((d[i], sj * d[j])), rcond=None)
            inl, _, _ = score(w)
            if inl.sum() > best_n:
                best, best_n = w, int(inl.sum())
    if best is None or best_n < MIN_TRAILS:
        return None
    w = best
    for _ in range(3):
        inl, s, _ = score(w)
        if inl.sum() < MIN_TRAILS:
            return None
        w, *_ = np.linalg.lstsq(A[inl].reshape(-1, 3), (s[inl, None] * d[inl]).reshape(-1), rcond=None)
    inl, s, r = score(w)
    Ai = A[inl].reshape(-1, 3)
    info = Ai.T @ Ai
    if inl.sum() < MIN_TRAILS or np.linalg.cond(info) > 1e12:
        return None
    s2 = float(np.sum(r[inl] ** 2)) / max(2 * int(inl.sum()) - 3, 1)
    return w, s2 * np.linalg.inv(info), int(inl.sum())


def _inlier_px(length_px: np.ndarray) -> np.ndarray:
    """How far a trail's vector from its blob may lie from the model's: the threshold cuts the faint
    ends (a few per cent of the length), the PSF and the binning blur the rest."""
    return 3.0 + 0.1 * np.asarray(length_px)


def _refined(img, bg, camera: CameraModel, rate: np.ndarray, exposure_s: float, saturation_adu):
    """One correction of the rate from the shapes of the trails it finds; (rate, cov, trails) or None."""
    from starfusion.fusion.measurements.star_trail import trail_design
    from starfusion.smear import MotionMismatch, CameraMotion, detect_trails, measure_trail_shapes

    motion = CameraMotion(rate, exposure_s)
    try:
        stars = detect_trails(img, camera, motion, saturation_adu=saturation_adu, background=bg, check_motion=False)
    except MotionMismatch:
        return None
    if len(stars) < MIN_TRAILS:
        return None
    bright = np.argsort(-np.asarray(stars.snr))[:REFINE_STARS]
    shapes = measure_trail_shapes(img, camera, motion, stars.xy_px[bright], saturation_adu=saturation_adu, background=bg)
    if len(shapes) < MIN_TRAILS:
        return None
    d = shapes.predicted_px
    L = np.linalg.norm(d, axis=1)
    u = d / np.maximum(L, 1e-9)[:, None]
    nrm = np.column_stack((-u[:, 1], u[:, 0]))
    # measured - predicted trail vector, along and across the predicted one, and their sigmas
    c, s_ = np.cos(shapes.turn_rad), np.sin(shapes.turn_rad)
    delta_along = L * (shapes.scale * c - 1.0)
    delta_across = L * shapes.scale * s_
    sig_along = L * np.hypot(shapes.scale_sigma, _REFINE_FLOOR_SCALE)
    sig_across = L * np.hypot(shapes.turn_sigma_rad, _REFINE_FLOOR_TURN_RAD)
    A = trail_design(camera, shapes.xy_px[:, 0], shapes.xy_px[:, 1], exposure_s)
    rows = np.concatenate((np.einsum("ni,nij->nj", u, A) / sig_along[:, None],
                           np.einsum("ni,nij->nj", nrm, A) / sig_across[:, None]))
    rhs = np.concatenate((delta_along / sig_along, delta_across / sig_across))
    keep = np.ones(len(rhs), bool)
    for _ in range(3):  # blends and a neighbour's trail in the window: 4-sigma outliers out
        step, *_ = np.linalg.lstsq(rows[keep], rhs[keep], rcond=None)
        res = rows @ step - rhs
        new = np.abs(res) < 4.0 * max(1.4826 * float(np.median(np.abs(res[keep]))), 1.0)
        if np.array_equal(new, keep) or new.sum() < 2 * MIN_TRAILS:
            break
        keep = new
    info = rows[keep].T @ rows[keep]
    if np.linalg.cond(info) > 1e12:
        return None
    dof = max(int(keep.sum()) - 3, 1)
    chi2 = float(np.sum((rows[keep] @ step - rhs[keep]) ** 2)) / dof
    cov = np.linalg.inv(info) * max(chi2, 1.0)
    return rate + step, cov, len(shapes)


def estimate_rate(pixels: np.ndarray, camera: CameraModel, exposure_s: float, *, saturation_adu: float | None = None,
                  background=None) -> ImageRate:
    """The camera's inertial rate during the exposure from the frame's trails (see the module notes).

    Returns ``still`` True for a frame whose stars are round (trails under ``smear.MIN_TRAIL_PX``), and
    rate None with a ``reason`` when the trails cannot give it (too few, or no consistent rate)."""
    from starfusion.detect import estimate_background
    from starfusion.smear import MIN_TRAIL_PX, CameraMotion

    e = float(exposure_s)
    if not (math.isfinite(e) and 0.0 < e <= 60.0):
        raise InputError(f"exposure_s={exposure_s!r}: pass the exposure time in seconds (0 < t <= 60)")
    img = np.asarray(pixels, dtype=np.float32)
    if img.shape != (camera.height_px, camera.width_px):
        raise InputError(f"image is {img.shape[::-1]} px, camera {camera.width_px}x{camera.height_px}: pass this image's intrinsics")
    bg = estimate_background(img) if background is None else background
    # every binning: short trails are resolved at full resolution, long ones keep their SNR binned
    # (and faint ones break up unbinned); the binning whose blobs agree on a rate best is used
    first, n_blobs, length = None, 0, 0.0
    for f in (1, 2, 4, 8):
        if bg.step_px % f:
            continue
        blobs = _blobs(img, bg, f)
        if len(blobs.flux) < MIN_TRAILS:
            continue
        med = float(np.median(blobs.length_px[:20]))
        if f == 1 and med < MIN_TRAIL_PX:
            return ImageRate(None, None, e, len(blobs.flux), med, True)
        n_blobs = max(n_blobs, len(blobs.flux))
        if med < 4.0 * f:  # at this binning trails this short are the binned PSF's
            continue
        fit = _first_rate(camera, blobs, e)
        if fit is not None and (first is None or fit[2] > first[2]):
            first, length = fit, med
    if n_blobs < MIN_TRAILS:
        return ImageRate(None, None, e, n_blobs, 0.0, False,
                         f"only {n_blobs} star(s) found to measure the rate from ({MIN_TRAILS} needed)")
    if first is None:
        return ImageRate(None, None, e, n_blobs, length, False,
                         f"the {n_blobs} star trails fit no rotation of the camera")
    rate, cov, n = first
    for _ in range(2):
        if CameraMotion(rate, e).trail_length_px(camera) < MIN_TRAIL_PX:
            return ImageRate(None, None, e, n, length, True)
        better = _refined(img, bg, camera, rate, e, saturation_adu)
        if better is None:
            break
        rate, cov, n = better
    return ImageRate(rate, cov, e, n, length, False)


# Window for ``smear_length_px``: holds a trail of twice SHORT_FALLBACK_PX whole, and the start of a longer
# one; pixels above this many sigmas of the background count (noise far out in the window weighs as r^2).
_SMEAR_WINDOW_HALF_PX = 16
_SMEAR_CLIP_SIGMA = 5.0


def smear_length_px(pixels: np.ndarray, stars, *, max_stars: int = 20) -> float:
    """Median length (px) of the smear of the brightest unsaturated point-source detections (``stars``, a
    StarList): the traceless second moments of the pixels above ``_SMEAR_CLIP_SIGMA`` in a window
    around each (``sqrt(24 |traceless|)``: a round PSF of any size gives 0, a line of length L gives
    L, a trail longer than the window at least ~20 px). NaN with fewer than 5 detections. A few
    milliseconds."""
    from starfusion.fusion.measurements.star_trail import second_moments

    use = np.flatnonzero(~np.asarray(stars.saturated, bool))
    use = use[np.argsort(-np.asarray(stars.snr)[use])][:max_stars]
    C, ok = second_moments(pixels, stars.x_px[use], stars.y_px[use], _SMEAR_WINDOW_HALF_PX, stars.background_adu,
                           stars.background_sigma_adu, clip_sigma=_SMEAR_CLIP_SIGMA)
    C = C[ok]
    out = np.sqrt(24.0 * np.hypot(0.5 * (C[:, 0, 0] - C[:, 1, 1]), C[:, 0, 1]))
    return float(np.median(out)) if len(out) >= MIN_TRAILS else math.nan
