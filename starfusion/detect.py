"""Star detection: background, matched filter, peaks, sub-pixel centroids.

Pure numpy/OpenCV on one frame; pixel conventions in docs/conventions.md
(x = col, y = row, (0, 0) the centre of the top-left pixel).

Pipeline, and why each step is done this way:

1. Background and noise: per block of ``background_block_px`` (16x16
   samples each) the median, and the noise from the 10-90% width of
   differences between samples (a gradient across the block does not
   inflate it); integer data get a fixed sub-ADU dither first so that a
   median of ties is not biased by quantisation. Blocks -> surface: a
   robust 2-D polynomial (degree <= 4: gradients, moonlight, vignetting)
   plus the 3x3-median-filtered residual (local structure, and blocks a
   bright star spoils), tabulated every 16 px and bilinear in between.
   A median filter or bilinear interpolation of the blocks alone is biased
   by a block's worth of curvature, which at a bright vignetted sky is a
   filtered-noise sigma and lets noise peaks through.
2. Matched filter: a Gaussian blur with the PSF sigma (truncated at ~2
   sigma: 2% below the full kernel's SNR, 30% faster), the optimal linear
   detector for a Gaussian PSF in white noise. Its level and noise are
   measured on the filtered image itself (differences of samples >= 4 sigma
   apart), so correlated sensor noise is accounted for.
3. Candidates: local maxima of the filtered image more than
   ``threshold_sigma`` filtered-noise sigmas above the background.
4. Hot pixels: a single-pixel spike passes only a fraction w0 (the kernel's
   central weight, ~0.11 for sigma 1.2) of its height through the filter, a
   PSF-wide star about half; candidates with filtered/raw peak below
   1.45 w0 are spikes (a likelihood-ratio test of spike against PSF). Their
   light is taken back out of the filtered image so that a star beside one
   is still a peak, and they, and spikes on a star's wing that never were
   peaks, are patched out of the centroid stamps.
5. Centroids: iterated Gaussian-windowed first moments (SExtractor's XWIN)
   with the window sigma equal to the PSF sigma. Its fixed point is the
   peak of the image cross-correlated with the PSF, i.e. the maximum-
   likelihood position for a Gaussian PSF on a background-limited frame,
   it is insensitive to background offsets (the window is centred on the
   star) and needs no nonlinear fit. The 2x step makes it converge in a
   few iterations. Background is subtracted per stamp pixel from the grid.
6. Size: windowed second moments give the PSF sigma (median over bright
   stars when ``psf_sigma_px`` is None, then centroids are redone with it)
   and reject extended blobs and remaining sharp artefacts.
7. Saturated stars (pixels at or above ``saturation_adu`` in the core):
   the clipped plateau is symmetric about the star, so a wide window
   (sigma^2 = psf^2 + r_sat^2) over the clipped pixels still centres it;
   flux is the larger of the clipped aperture sum and a Gaussian fit to the
   unsaturated rim (used for ranking, not photometry).
8. Flux: aperture sum, radius max(2.5, 3 sigma) px; SNR = flux over its
   noise (background noise in the aperture plus shot noise when the gain is
   known). ``sigma_px`` is the delta-method variance of the windowed
   centroid estimator with per-pixel variance sigma_bg^2 + model/gain
   (= sqrt(2) sigma / SNR_psf background-limited, the Cramer-Rao bound);
   saturated stars get at least 0.1 px.
"""

from __future__ import annotations

import functools
import math
import threading
from dataclasses import dataclass

import numpy as np

from starfusion.errors import InputError
from starfusion.stars import StarList

DEFAULT_PSF_SIGMA_PX = 1.2
# 90th percentile of a unit normal: converts quantile widths to sigma.
_Z90 = 1.2815516
_SAMPLES_PER_BLOCK_SIDE = 16
_HOT_PIXEL_RATIO_FACTOR = 1.45
# Windowed second moment over its point-source value: above -> extended, below -> sharp.
_EXTENDED_MOMENT_RATIO = 1.5
_SHARP_MOMENT_RATIO = 0.45
_SATURATED_SIGMA_FLOOR_PX = 0.1
_MAX_SATURATED_HALF_PX = 64
# Sirius in 0.5 s through a fast 16 mm lens clips a few px; the Moon's disc is ~30 px in radius.
_MAX_SATURATED_RADIUS_PX = 16.0
# Flux of a wide source inside its half-peak plateau + 2 PSF sigma, over that inside + 6 sigma:
# ~1 for a blurred disc, 0.75 for a Gaussian blob of 6 px sigma (1.2 px PSF).
_DISC_EDGE_FLUX_FRACTION = 0.9
# Background model: polynomial degree (vignetting is ~r^2 + r^4) and node spacing of its table.
_POLY_DEGREE = 4
_NODE_STEP_PX = 16
# Smaller images cannot hold a star field a frame can be solved from (and defeat the background grid).
MIN_FRAME_SIDE_PX = 16


@dataclass(frozen=True)
class Background:
    """Background level and per-pixel noise of one frame, tabulated every ``step_px`` pixels.

    level_adu / sigma_adu: (ny, nx) node values; node (i, j) sits at row
    (i - 0.5) * step_px - 0.5, col (j - 0.5) * step_px - 0.5, so the nodes
    reach one step beyond every edge. Between nodes: bilinear. The nodes
    come from a robust 2-D polynomial (gradients, moonlight, vignetting)
    fitted to block medians plus the median-filtered block residual (what a
    polynomial does not follow); see the module notes.
    """

    level_adu: np.ndarray
    sigma_adu: np.ndarray
    step_px: int
    height_px: int
    width_px: int

    @property
    def median_level_adu(self) -> float:
        return float(np.median(self.level_adu[1:-1, 1:-1]))

    @property
    def median_sigma_adu(self) -> float:
        return float(np.median(self.sigma_adu[1:-1, 1:-1]))

    def level_at(self, x_px, y_px) -> np.ndarray:
        return _node_interp(self.level_adu, self.step_px, x_px, y_px)

    def sigma_at(self, x_px, y_px) -> np.ndarray:
        return np.maximum(_node_interp(self.sigma_adu, self.step_px, x_px, y_px), 0.0)

    def level_map(self) -> np.ndarray:
        """Full-resolution background (H, W) float32."""
        return _upsample(self.level_adu, self.step_px, self.height_px, self.width_px).copy()


def estimate_background(pixels: np.ndarray, *, block_px: int = 64) -> Background:
    """Background level and noise of a frame from blocks of ``block_px`` (see module notes)."""
    img = _validated_pixels(pixels)
    geom = _grid_geometry(img.shape, int(block_px))
    level, sigma, bad = _block_stats(img, geom, correlation_px=1.0)
    level_nodes, sigma_nodes = _surface(np.stack((level, sigma)), bad, geom, img.shape)
    return Background(level_nodes, sigma_nodes, _NODE_STEP_PX, img.shape[0], img.shape[1])


def detect_stars(
    pixels: np.ndarray,
    *,
    saturation_adu: float | None = None,
    threshold_sigma: float = 5.0,
    psf_sigma_px: float | None = None,
    max_stars: int = 200,
    gain_e_per_adu: float | None = None,
    background_block_px: int = 64,
    min_streak_length_px: float | None = None,
) -> StarList:
    """Find stars in one frame, brightest (largest flux) first.

    pixels: (H, W) array in ADU (float32 avoids a conversion); NaN pixels
    are ignored. saturation_adu: clip level of the sensor (``LoadedImage``
    gives it); None turns saturation handling off. threshold_sigma: peak
    significance in the matched-filtered image. psf_sigma_px: Gaussian sigma
    of a star image as recorded (optics and pixel); None measures it from
    the brighter stars (the filter then uses 1.2 px). gain_e_per_adu: adds
    star shot noise to SNR and ``sigma_px``; None treats the frame as
    background-limited. background_block_px: background grid spacing.
    min_streak_length_px: candidates on a line feature at least this long
    (satellite and aircraft streaks) are dropped (``starfusion.streaks``);
    None: a tenth of the image diagonal; inf: keep them.

    An empty, cloudy or bright sky gives fewer or no stars, never an error;
    see ``assess_frame``. Raises InputError for non-2-D, empty or all
    non-finite input and bad parameters.
    """
    img = _validated_pixels(pixels)
    threshold_sigma = _positive(threshold_sigma, "threshold_sigma", "a detection threshold in sigmas, e.g. 5")
    if psf_sigma_px is not None:
        psf_sigma_px = _positive(psf_sigma_px, "psf_sigma_px", "the PSF Gaussian sigma in pixels, e.g. 1.2, or None")
        if not 0.3 <= psf_sigma_px <= 20.0:
            raise InputError(f"psf_sigma_px={psf_sigma_px}: pass a PSF sigma between 0.3 and 20 pixels, or None")
    if gain_e_per_adu is not None:
        gain_e_per_adu = _positive(gain_e_per_adu, "gain_e_per_adu", "electrons per ADU, or None")
    if saturation_adu is not None:
        saturation_adu = float(saturation_adu)
        if not np.isfinite(saturation_adu):
            raise InputError(f"saturation_adu={saturation_adu}: pass a finite clip level in ADU, or None")
    if int(max_stars) < 1:
        raise InputError(f"max_stars={max_stars}: pass a positive number of stars")
    max_stars = int(max_stars)
    if int(background_block_px) < 8:
        raise InputError(f"background_block_px={background_block_px}: pass at least 8 pixels")

    import cv2

    height, width = img.shape
    sigma_filter = psf_sigma_px if psf_sigma_px is not None else DEFAULT_PSF_SIGMA_PX
    # Kernel truncated at ~2 sigma: 5 taps for 1.2 px, ~2% below the untruncated filter's SNR, 30% faster.
    half_kernel = max(2, int(round(2.0 * sigma_filter)))
    kernel_1d = np.exp(-0.5 * (np.arange(-half_kernel, half_kernel + 1) / sigma_filter) ** 2)
    kernel_1d /= kernel_1d.sum()
    k32 = kernel_1d.astype(np.float32)
    work = _workspace()
    filtered = cv2.sepFilter2D(img, cv2.CV_32F, k32, k32, dst=work.get("filtered", img.shape, np.float32),
                               borderType=cv2.BORDER_REFLECT)

    geom = _grid_geometry(img.shape, int(background_block_px))
    level, sigma, bad = _block_stats(img, geom, correlation_px=1.0)
    level_nodes, sigma_nodes = _surface(np.stack((level, sigma)), bad, geom, img.shape)
    bg = Background(level_nodes, sigma_nodes, _NODE_STEP_PX, height, width)
    level_f, sigma_f, bad_f = _block_stats(filtered, geom, correlation_px=4.0 * sigma_filter, grouped=False)
    level_f, sigma_f = _surface(np.stack((level_f, sigma_f)), bad_f, geom, img.shape)
    sigma_f = np.maximum(sigma_f, 0.0)

    def empty() -> StarList:
        z = np.zeros(0)
        return StarList(z, z, z, z, z, np.zeros(0, bool), width, height, bg.median_level_adu, bg.median_sigma_adu)

    # Candidates: filtered > level + k sigma, then local maxima among those pixels.
    floor = 1e-6 * (1.0 + abs(float(np.median(level_f))))
    threshold_nodes = level_f + threshold_sigma * np.maximum(sigma_f, floor)
    px, py, threshold = _above_threshold(filtered, threshold_nodes, _NODE_STEP_PX, work)
    half = max(3, int(math.ceil(4.0 * max(sigma_filter, 1.0))))
    if len(px) == 0 or height < 2 * half + 3 or width < 2 * half + 3:
        return empty()
    inside = (px >= half) & (px < width - half) & (py >= half) & (py < height - half)
    px_all, py_all = px[inside], py[inside]
    flat_f = filtered.reshape(-1)
    flat = img.reshape(-1)
    w0 = float(kernel_1d[half_kernel] ** 2)
    k2d = np.outer(kernel_1d, kernel_1d)
    koffs = np.arange(-half_kernel, half_kernel + 1)
    hot_list = []
    above = np.ones(len(px_all), bool)
    for _ in range(2):
        sel = above & _local_maxima(flat_f, width, py_all * width + px_all)
        px, py = px_all[sel], py_all[sel]
        idx = py * width + px
        raw_peak = flat[idx].astype(np.float64) - bg.level_at(px.astype(float), py.astype(float))
        filt_peak = flat_f[idx].astype(np.float64) - _node_interp(level_f, _NODE_STEP_PX, px.astype(float),
                                                                   py.astype(float))
        hot = filt_peak < _HOT_PIXEL_RATIO_FACTOR * w0 * raw_peak
        if not hot.any():
            break
        # Take each spike's light back out of the filtered image (our scratch buffer), so that its
        # halo neither hides a star beside it nor leaves a peak, then look for maxima again.
        hidx = idx[hot]
        hot_list.append(hidx)
        neighbours = 0.25 * (flat[hidx - 1] + flat[hidx + 1] + flat[hidx - width] + flat[hidx + width])
        excess = flat[hidx].astype(np.float64) - neighbours
        foot = (hidx[:, None, None] + koffs[None, :, None] * width + koffs[None, None, :]).reshape(-1)
        np.subtract.at(flat_f, foot, (excess[:, None, None] * k2d[None]).reshape(-1).astype(np.float32))
        above = filtered[py_all, px_all] > threshold[py_all, px_all]
    keep = ~hot & np.isfinite(raw_peak) & np.isfinite(filt_peak)
    # Hot pixels are patched out of the stamps of stars next to them; marked in a byte map, which is
    # cleared again before returning (a lookup per stamp pixel beats np.isin by 20x).
    hot_idx = np.concatenate(hot_list) if hot_list else np.zeros(0, np.intp)
    hot_map = work.get_zeroed("hot_map", img.shape, np.uint8).reshape(-1)
    hot_map[hot_idx] = 1
    try:
        keep &= ~_on_streaks(px, py, filt_peak, keep, filtered, threshold, sigma_filter, min_streak_length_px)
        return _finish(img, bg, flat, flat_f, width, height, px, py, idx, filt_peak, keep, hot_map, max_stars,
                       saturation_adu, sigma_filter, psf_sigma_px, gain_e_per_adu)
    finally:
        hot_map[hot_idx] = 0


def _on_streaks(px, py, filt_peak, keep, filtered, threshold, sigma_filter, min_length_px) -> np.ndarray:
    """Candidates that are fragments of a line feature (``starfusion.streaks``)."""
    from starfusion.streaks import find_streaks

    on = np.zeros(len(px), bool)
    if min_length_px is not None and not np.isfinite(min_length_px):
        return on  # streak removal switched off
    sel = np.flatnonzero(keep)
    _, on_sel = find_streaks(px[sel], py[sel], filt_peak[sel], filtered, threshold, psf_sigma_px=sigma_filter,
                             min_length_px=min_length_px)
    on[sel[on_sel]] = True
    return on


def _finish(img, bg, flat, flat_f, width, height, px, py, idx, filt_peak, keep, hot_map, max_stars,
            saturation_adu, sigma_filter, psf_sigma_px, gain_e_per_adu) -> StarList:
    """Candidates (hot pixels gone) -> measured, filtered, de-duplicated StarList."""

    def empty() -> StarList:
        z = np.zeros(0)
        return StarList(z, z, z, z, z, np.zeros(0, bool), width, height, bg.median_level_adu, bg.median_sigma_adu)

    px, py, idx, filt_peak = px[keep], py[keep], idx[keep], filt_peak[keep]
    if len(idx) == 0:
        return empty()
    # Headroom over max_stars for candidates rejected later (blobs, duplicates).
    order = np.argsort(-filt_peak, kind="stable")[: max_stars + max_stars // 2 + 50]
    px, py, idx = px[order], py[order], idx[order]

    # Saturated cores go their own way (wider window, larger stamps).
    if saturation_adu is not None:
        core = np.zeros(len(idx), bool)
        for off in (-width - 1, -width, -width + 1, -1, 0, 1, width - 1, width, width + 1):
            core |= flat[idx + off] >= saturation_adu
    else:
        core = np.zeros(len(idx), bool)

    # Sub-pixel start from a parabola through the filtered peak.
    x0 = px + _parabola_offset(flat_f[idx - 1], flat_f[idx], flat_f[idx + 1])
    y0 = py + _parabola_offset(flat_f[idx - width], flat_f[idx], flat_f[idx + width])

    unsat = ~core
    sigma_ref = sigma_filter
    res = _measure(img, bg, px[unsat], py[unsat], x0[unsat], y0[unsat], sigma_ref, sigma_ref,
                   saturation_adu, gain_e_per_adu, hot_map)
    if psf_sigma_px is None:
        measured = _psf_sigma_from_moments(res, sigma_ref)
        if measured is not None and abs(measured / sigma_ref - 1.0) > 0.1:
            sigma_ref = measured
            res = _measure(img, bg, px[unsat], py[unsat], res.x, res.y, sigma_ref, sigma_ref,
                           saturation_adu, gain_e_per_adu, hot_map)
    ratio = res.m2 / _reference_moment(res, sigma_ref)
    good = res.valid & (ratio < _EXTENDED_MOMENT_RATIO) & (ratio > _SHARP_MOMENT_RATIO)
    stars = [res.select(good)]
    if core.any():
        stars.append(_measure_saturated(img, bg, px[core], py[core], sigma_ref, saturation_adu, gain_e_per_adu))
    wide = res.valid & (ratio >= _EXTENDED_MOMENT_RATIO)
    if wide.any():
        # compact but wider than the PSF: measured on its half-peak plateau; blobs
        # wider than the brightest star's clipped core are still dropped there
        ux, uy = px[unsat][wide], py[unsat][wide]
        stars.append(_measure_saturated(img, bg, ux, uy, sigma_ref, saturation_adu, gain_e_per_adu, core_fraction=0.5))
    x = np.concatenate([s.x for s in stars])
    y = np.concatenate([s.y for s in stars])
    flux = np.concatenate([s.flux for s in stars])
    snr = np.concatenate([s.snr for s in stars])
    sig = np.concatenate([s.sigma_px for s in stars])
    sat = np.concatenate([s.saturated for s in stars])
    radius = np.concatenate([s.radius for s in stars])
    ok = np.isfinite(x) & np.isfinite(y) & np.isfinite(flux) & (flux > 0)
    x, y, flux, snr, sig, sat, radius = (a[ok] for a in (x, y, flux, snr, sig, sat, radius))
    order = np.argsort(-flux, kind="stable")
    x, y, flux, snr, sig, sat, radius = (a[order] for a in (x, y, flux, snr, sig, sat, radius))
    keep = _suppress_duplicates(x, y, np.maximum(radius, max(2.0, 2.0 * sigma_ref)))[:max_stars]
    return StarList(
        x_px=x[keep],
        y_px=y[keep],
        flux_adu=flux[keep],
        snr=snr[keep],
        sigma_px=sig[keep],
        saturated=sat[keep],
        width_px=width,
        height_px=height,
        background_adu=bg.median_level_adu,
        background_sigma_adu=bg.median_sigma_adu,
    )


@dataclass(frozen=True)
class FrameQuality:
    """Whether a frame is worth plate solving, and why not.

    good_stars: unsaturated stars with SNR >= the threshold used.
    background_fraction_of_saturation: background over the clip level (None
    without a clip level); near 1 means daylight, twilight or glare.
    """

    usable: bool
    reason: str
    stars: int
    good_stars: int
    background_adu: float
    background_sigma_adu: float
    background_fraction_of_saturation: float | None


def assess_frame(
    stars: StarList,
    *,
    saturation_adu: float | None = None,
    min_good_stars: int = 8,
    min_snr: float = 10.0,
    max_background_fraction: float = 0.5,
) -> FrameQuality:
    """Classify a detection result: too small an image, bright sky, too few stars, or usable."""
    good = int(np.count_nonzero((stars.snr >= min_snr) & ~stars.saturated))
    fraction = None
    if saturation_adu is not None and saturation_adu > 0:
        fraction = float(stars.background_adu / saturation_adu)
    if min(stars.width_px, stars.height_px) < MIN_FRAME_SIDE_PX:
        usable, reason = False, (
            f"the image is {stars.width_px}x{stars.height_px} px: too small to hold a star field "
            f"(at least {MIN_FRAME_SIDE_PX} px a side); pass a star-camera frame"
        )
    elif fraction is not None and fraction >= max_background_fraction:
        usable, reason = False, (
            f"sky background is {100 * fraction:.0f}% of saturation (daylight, twilight or glare)"
        )
    elif good < min_good_stars:
        usable, reason = False, (
            f"only {good} unsaturated stars with SNR >= {min_snr:g} (need {min_good_stars}): "
            "cloud, haze, defocus, a covered lens or too short an exposure"
        )
    else:
        usable, reason = True, "ok"
    return FrameQuality(usable, reason, len(stars), good, stars.background_adu, stars.background_sigma_adu, fraction)


# ---------------------------------------------------------------- centroiding


@dataclass(frozen=True)
class _Measured:
    x: np.ndarray
    y: np.ndarray
    flux: np.ndarray
    snr: np.ndarray
    sigma_px: np.ndarray
    saturated: np.ndarray
    m2: np.ndarray  # windowed second moment, mean of the two axes (px^2)
    valid: np.ndarray
    radius: np.ndarray  # duplicate-suppression radius (px)

    def select(self, keep: np.ndarray) -> "_Measured":
        return _Measured(*(getattr(self, f)[keep] for f in self.__dataclass_fields__))


def _stamps(img: np.ndarray, bg: Background, px: np.ndarray, py: np.ndarray, half: int, hot_map=None,
            sigma_psf: float | None = None):
    """(N, K, K) background-subtracted stamps, raw stamps, and pixel offsets -half..half.

    Pixels marked in ``hot_map`` (flat uint8) take the mean of their left and
    right neighbours: one hot pixel in a window would drag the centroid onto itself.
    """
    offs = np.arange(-half, half + 1)
    width = img.shape[1]
    idx = (py[:, None, None] + offs[None, :, None]) * width + (px[:, None, None] + offs[None, None, :])
    raw = img.reshape(-1)[idx].astype(np.float64)
    if hot_map is not None:
        is_hot = hot_map[idx].astype(bool)
        if is_hot.any():
            raw = np.where(is_hot, 0.5 * (np.roll(raw, 1, axis=2) + np.roll(raw, -1, axis=2)), raw)
    # The background is smooth on a stamp's scale: a plane through the grid model.
    fx, fy = px.astype(float), py.astype(float)
    lc = bg.level_at(fx, fy)
    gx = (bg.level_at(fx + half, fy) - bg.level_at(fx - half, fy)) / (2.0 * half)
    gy = (bg.level_at(fx, fy + half) - bg.level_at(fx, fy - half)) / (2.0 * half)
    level = lc[:, None, None] + gx[:, None, None] * offs[None, None, :] + gy[:, None, None] * offs[None, :, None]
    data = raw - level
    if sigma_psf is not None:
        data = _patch_spikes(data, bg.sigma_at(fx, fy), sigma_psf)
    return data, raw, offs.astype(float)


def _patch_spikes(data: np.ndarray, sigma_bg: np.ndarray, sigma_psf: float) -> np.ndarray:
    """Replace pixels far sharper than the PSF (hot pixels on a star's wing) by their 4-neighbour mean.

    A PSF pixel exceeds the mean of its 4 neighbours by at most (1 - r) of its
    height, r = neighbour/centre ratio of the PSF centred on a pixel (0.7 for
    sigma 1.2); a spike by nearly all of it. Flag above 1 - r/2, and 8 sigma,
    with r for a PSF no wider than 0.8 px so that an undersampled star's own
    centre is never taken for a spike (the PSF may not be measured yet).
    """
    s = math.sqrt(max(min(sigma_psf, 0.8) ** 2 - 1.0 / 12.0, 0.01)) * math.sqrt(2.0)
    centre = math.erf(0.5 / s)
    ratio = 0.5 * (math.erf(1.5 / s) - math.erf(0.5 / s)) / centre
    inner = data[:, 1:-1, 1:-1]
    m4 = 0.25 * (data[:, :-2, 1:-1] + data[:, 2:, 1:-1] + data[:, 1:-1, :-2] + data[:, 1:-1, 2:])
    excess = inner - m4
    spike = (excess > (1.0 - 0.5 * ratio) * inner) & (excess > 8.0 * sigma_bg[:, None, None])
    if spike.any():
        data = data.copy()
        data[:, 1:-1, 1:-1] = np.where(spike, m4, inner)
    return data


def _measure(img, bg, px, py, x_start, y_start, sigma_window, sigma_psf, saturation_adu, gain, hot_map) -> _Measured:
    """Windowed centroids, moments, aperture flux, SNR and sigma_px for unsaturated candidates."""
    n = len(px)
    half = max(3, int(math.ceil(max(4.0 * sigma_window, 3.0 * sigma_psf + 1.5))))
    h, w = img.shape
    inside = (px >= half) & (px < w - half) & (py >= half) & (py < h - half)
    if not inside.all():
        px, py = np.clip(px, half, w - 1 - half), np.clip(py, half, h - 1 - half)
    data, raw, offs = _stamps(img, bg, px, py, half, hot_map, sigma_psf)
    xc = np.asarray(x_start, float) - px
    yc = np.asarray(y_start, float) - py
    valid = inside.copy()
    inv2 = 1.0 / (2.0 * sigma_window**2)
    # From the parabola start the error shrinks by |s_psf^2 - s_win^2| / (s_psf^2 + s_win^2) per step.
    for _ in range(8):
        dx = offs[None, :] - xc[:, None]
        dy = offs[None, :] - yc[:, None]
        wx = np.exp(-dx * dx * inv2)
        wy = np.exp(-dy * dy * inv2)
        a = np.einsum("nij,nj->ni", data, wx)
        b = np.einsum("nij,nj->ni", data, wx * dx)
        s0 = np.einsum("ni,ni->n", wy, a)
        sx = np.einsum("ni,ni->n", wy, b)
        sy = np.einsum("ni,ni->n", wy * dy, a)
        good = s0 > 0
        with np.errstate(invalid="ignore", divide="ignore"):
            step_x = np.where(good, 2.0 * sx / s0, 0.0)
            step_y = np.where(good, 2.0 * sy / s0, 0.0)
        valid &= good
        x_new = np.clip(xc + step_x, -half / 2.0, half / 2.0)
        y_new = np.clip(yc + step_y, -half / 2.0, half / 2.0)
        moved = max(np.abs(x_new - xc).max(initial=0.0), np.abs(y_new - yc).max(initial=0.0))
        xc, yc = x_new, y_new
        if moved < 1e-4:
            break
    dx = offs[None, :] - xc[:, None]
    dy = offs[None, :] - yc[:, None]
    wx = np.exp(-dx * dx * inv2)
    wy = np.exp(-dy * dy * inv2)
    a = np.einsum("nij,nj->ni", data, wx)
    s0 = np.einsum("ni,ni->n", wy, a)
    sxx = np.einsum("ni,ni->n", wy, np.einsum("nij,nj->ni", data, wx * dx * dx))
    syy = np.einsum("ni,ni->n", wy * dy * dy, a)
    with np.errstate(invalid="ignore", divide="ignore"):
        m2 = 0.5 * (sxx + syy) / s0
    valid &= (np.abs(xc) < 1.5) & (np.abs(yc) < 1.5) & np.isfinite(m2)

    r_ap = max(2.5, 3.0 * sigma_psf)
    in_ap = (dx[:, None, :] ** 2 + dy[:, :, None] ** 2) <= r_ap * r_ap
    flux = np.where(in_ap, data, 0.0).sum(axis=(1, 2))
    n_ap = in_ap.sum(axis=(1, 2))
    sig_bg = bg.sigma_at(px + xc, py + yc)
    shot = np.maximum(flux, 0.0) / gain if gain else 0.0
    with np.errstate(invalid="ignore", divide="ignore"):
        snr = flux / np.sqrt(n_ap * sig_bg**2 + shot)
    saturated = np.zeros(n, bool)
    if saturation_adu is not None:
        saturated = (in_ap & (raw >= saturation_adu)).any(axis=(1, 2))

    # Delta-method variance of the windowed-centroid fixed point, Gaussian PSF model.
    gx = np.exp(-dx * dx / (2 * sigma_psf**2)) / (math.sqrt(2 * math.pi) * sigma_psf)
    gy = np.exp(-dy * dy / (2 * sigma_psf**2)) / (math.sqrt(2 * math.pi) * sigma_psf)
    f_pos = np.maximum(flux, 0.0)
    var_x = _centroid_variance(wx, wy, gx, gy, dx, f_pos, sig_bg, gain, sigma_window)
    var_y = _centroid_variance(wy, wx, gy, gx, dy, f_pos, sig_bg, gain, sigma_window)
    with np.errstate(invalid="ignore"):
        sigma_px = np.sqrt(0.5 * (var_x + var_y))
    radius = np.full(n, max(2.0, 2.0 * sigma_psf))
    return _Measured(px + xc, py + yc, flux, snr, sigma_px, saturated, m2, valid, radius)


def _centroid_variance(w_a, w_b, g_a, g_b, d_a, flux, sig_bg, gain, sigma_window):
    """Variance along axis a of the windowed centroid; arrays (N, K) separable per axis."""
    num = sig_bg**2 * (w_b**2).sum(1) * (w_a**2 * d_a**2).sum(1)
    if gain:
        num = num + flux / gain * (w_b**2 * g_b).sum(1) * (w_a**2 * d_a**2 * g_a).sum(1)
    den = flux * (w_b * g_b).sum(1) * (w_a * g_a * (d_a**2 / sigma_window**2 - 1.0)).sum(1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return num / den**2


def _reference_moment(res: _Measured, sigma_window: float) -> float:
    """Windowed second moment of a point source: the median over bright stars, else the model's.

    Measured, so that a psf_sigma_px that is somewhat off does not turn every star into a blob.
    """
    sel = res.valid & (res.snr > 20) & ~res.saturated & (res.m2 > 0)
    if np.count_nonzero(sel) >= 5:
        return float(np.median(res.m2[sel]))
    return 0.5 * sigma_window**2


def _psf_sigma_from_moments(res: _Measured, sigma_window: float) -> float | None:
    """Median PSF sigma of bright, compact candidates from windowed second moments."""
    m2 = res.m2
    sel = res.valid & (res.snr > 20) & ~res.saturated & (m2 > 0) & (m2 < 0.9 * sigma_window**2)
    if np.count_nonzero(sel) < 3:
        return None
    m = m2[sel]
    sig2 = m * sigma_window**2 / (sigma_window**2 - m)
    # Drop blobs and spikes before the median: within a factor 2 of the raw median.
    med = np.median(sig2)
    sig2 = sig2[(sig2 > 0.25 * med) & (sig2 < 4.0 * med)]
    return float(np.clip(np.sqrt(np.median(sig2)), 0.3, 20.0))


def _measure_saturated(img, bg, px, py, sigma_psf, saturation_adu, gain, core_fraction=None) -> _Measured:
    """Saturated cores: wide-window centroid over the clipped plateau, rim-fit flux for ranking.

    With ``core_fraction`` the plateau is instead every pixel above that
    fraction of the stamp's peak: compact sources wider than the PSF (a
    defocused bright star, a planetarium's disc) measured the same way.
    """
    h, w = img.shape
    n = len(px)
    out = {k: np.full(n, np.nan) for k in ("x", "y", "flux", "snr", "sigma_px", "radius")}
    valid = np.zeros(n, bool)
    for i in range(n):
        half = int(math.ceil(4 * sigma_psf)) + 8
        for _ in range(4):
            y_lo, y_hi = max(0, py[i] - half), min(h, py[i] + half + 1)
            x_lo, x_hi = max(0, px[i] - half), min(w, px[i] + half + 1)
            raw = img[y_lo:y_hi, x_lo:x_hi].astype(np.float64)
            if core_fraction is None:
                sat = raw >= saturation_adu
            else:
                above = raw - bg.level_at(np.array([float(px[i])]), np.array([float(py[i])]))[0]
                sat = above >= core_fraction * above[min(py[i] - y_lo, above.shape[0] - 1), min(px[i] - x_lo, above.shape[1] - 1)]
            r_sat = math.sqrt(sat.sum() / math.pi)
            need = int(math.ceil(r_sat + (4 if core_fraction is None else 6) * sigma_psf + 2))
            if need <= half or half >= _MAX_SATURATED_HALF_PX:
                break
            half = min(need, _MAX_SATURATED_HALF_PX)
        yy, xx = np.mgrid[y_lo:y_hi, x_lo:x_hi].astype(np.float64)
        data = raw - bg.level_at(xx, yy)
        if not sat.any():
            continue
        xc, yc = xx[sat].mean(), yy[sat].mean()
        sw2 = sigma_psf**2 + r_sat**2
        for _ in range(15):
            wgt = np.exp(-((xx - xc) ** 2 + (yy - yc) ** 2) / (2 * sw2)) * data
            s0 = wgt.sum()
            if not s0 > 0:
                break
            step_x = 1.8 * ((wgt * (xx - xc)).sum() / s0)
            step_y = 1.8 * ((wgt * (yy - yc)).sum() / s0)
            xc, yc = xc + step_x, yc + step_y
            if abs(step_x) < 1e-4 and abs(step_y) < 1e-4:
                break
        r2 = (xx - xc) ** 2 + (yy - yc) ** 2
        r_ap = r_sat + 3 * sigma_psf
        ap = r2 <= r_ap**2
        flux_ap = data[ap].sum()
        rim = ~sat & (r2 <= (r_sat + 4 * sigma_psf) ** 2)
        prof = np.exp(-r2 / (2 * sigma_psf**2)) / (2 * math.pi * sigma_psf**2)
        denom = (prof[rim] ** 2).sum()
        flux_rim = (prof[rim] * data[rim]).sum() / denom if denom > 0 else 0.0
        flux = max(flux_ap, flux_rim)
        sig_bg = float(bg.sigma_at(np.array([xc]), np.array([yc]))[0])
        noise = math.sqrt(ap.sum() * sig_bg**2 + (max(flux, 0.0) / gain if gain else 0.0))
        out["x"][i], out["y"][i], out["flux"][i] = xc, yc, flux
        out["snr"][i] = flux / noise if noise > 0 else np.inf
        out["sigma_px"][i] = max(_SATURATED_SIGMA_FLOOR_PX, 0.05 * r_sat)
        out["radius"][i] = r_sat + 3 * sigma_psf + 2
        on_edge = x_lo == 0 or y_lo == 0 or x_hi == w or y_hi == h
        # A clipped region wider than the brightest star's is the Moon, a lamp or a lit cloud.
        valid[i] = (not on_edge) and need <= half and r_sat <= _MAX_SATURATED_RADIUS_PX and s0 > 0
        if core_fraction is not None and valid[i]:
            # a disc (PSF-blurred plateau) has a sharp edge; a galaxy or glow fades slowly
            inner = data[r2 <= (r_sat + 2 * sigma_psf) ** 2].sum()
            outer = data[r2 <= (r_sat + 6 * sigma_psf) ** 2].sum()
            valid[i] = outer > 0 and inner >= _DISC_EDGE_FLUX_FRACTION * outer
    keep = valid
    return _Measured(
        out["x"][keep], out["y"][keep], out["flux"][keep], out["snr"][keep], out["sigma_px"][keep],
        np.full(int(keep.sum()), core_fraction is None), np.full(int(keep.sum()), np.nan), np.ones(int(keep.sum()), bool),
        out["radius"][keep],
    )


def _suppress_duplicates(x, y, radius) -> np.ndarray:
    """Indices kept when each star (brightest first) hides fainter ones within its radius."""
    from scipy.spatial import cKDTree

    n = len(x)
    if n < 2:
        return np.arange(n)
    pairs = cKDTree(np.column_stack((x, y))).query_pairs(float(radius.max()), output_type="ndarray")
    if len(pairs) == 0:
        return np.arange(n)
    i, j = pairs.min(axis=1), pairs.max(axis=1)  # i brighter (earlier) than j
    d2 = (x[i] - x[j]) ** 2 + (y[i] - y[j]) ** 2
    sel = d2 < radius[i] ** 2
    i, j = i[sel], j[sel]
    alive = np.ones(n, bool)
    for a, b in sorted(zip(i.tolist(), j.tolist())):
        if alive[a]:
            alive[b] = False
    return np.flatnonzero(alive)


def _local_maxima(flat_f: np.ndarray, width: int, idx: np.ndarray) -> np.ndarray:
    """Which flat indices are local maxima of the 8-neighbourhood.

    Strict against earlier neighbours, non-strict against later ones: one peak per flat plateau.
    """
    centre = flat_f[idx]
    is_max = np.ones(len(idx), bool)
    for off, strict in ((-width - 1, True), (-width, True), (-width + 1, True), (-1, True),
                        (1, False), (width - 1, False), (width, False), (width + 1, False)):
        nb = flat_f[idx + off]
        is_max &= (centre > nb) if strict else (centre >= nb)
    return is_max


def _parabola_offset(left, centre, right) -> np.ndarray:
    left, centre, right = (np.asarray(v, np.float64) for v in (left, centre, right))
    den = left - 2.0 * centre + right
    with np.errstate(invalid="ignore", divide="ignore"):
        off = np.where(den < 0, 0.5 * (left - right) / den, 0.0)
    return np.clip(np.nan_to_num(off), -0.5, 0.5)


# ---------------------------------------------------------------- background grid


@dataclass(frozen=True)
class _Geometry:
    rows: np.ndarray  # (n_by, m_y) sample row indices per block row
    cols: np.ndarray  # (n_bx, m_x)
    block_h: int
    block_w: int
    margin_y: int
    margin_x: int


def _grid_geometry(shape, block_px: int) -> _Geometry:
    h, w = shape

    def axis(n):
        block = min(block_px, n)
        count = n // block
        margin = (n - count * block) // 2
        m = min(_SAMPLES_PER_BLOCK_SIDE, block)
        step = block / m
        starts = margin + np.arange(count)[:, None] * block
        return starts + (np.arange(m)[None, :] * step + step / 2).astype(np.intp), block, margin

    rows, bh, my = axis(h)
    cols, bw, mx = axis(w)
    return _Geometry(rows, cols, bh, bw, my, mx)


def _block_samples(img: np.ndarray, g: _Geometry) -> np.ndarray:
    """(n_by, n_bx, m_y, m_x) samples on a regular sub-grid of each block."""
    n_by, m_y = g.rows.shape
    n_bx, m_x = g.cols.shape
    if g.block_h % m_y == 0 and g.block_w % m_x == 0:
        # Evenly spaced samples: a strided view and one copy beat a fancy-index gather.
        sy, sx = g.block_h // m_y, g.block_w // m_x
        view = img[g.rows[0, 0] : g.rows[-1, -1] + 1 : sy, g.cols[0, 0] : g.cols[-1, -1] + 1 : sx]
        return np.ascontiguousarray(view.reshape(n_by, m_y, n_bx, m_x).transpose(0, 2, 1, 3))
    return img[g.rows[:, None, :, None], g.cols[None, :, None, :]]


def _is_integer_valued(samples: np.ndarray) -> bool:
    probe = samples.reshape(-1)[:: max(1, samples.size // 4096)]
    return bool(np.array_equal(probe, np.round(probe), equal_nan=True))


def _block_stats(
    img: np.ndarray, g: _Geometry, *, correlation_px: float, grouped: bool | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Per-block background level (median) and noise sigma from a sample grid (float32 grids).

    Quantile estimators on sorted samples: cheap, and robust to stars
    without clipping iterations. The noise is the 10-90% width of
    differences between samples along a row (/ sqrt 2), so a gradient
    across a block does not inflate it; the samples differenced are at
    least ``correlation_px`` apart (4 sigma for a filtered image, whose
    noise is correlated over the kernel) so that they are independent.
    ``grouped``: integer-valued data, dithered (None: look at the samples).
    """
    samples = _block_samples(img, g)
    n_by, n_bx, m_y, m_x = samples.shape
    if grouped is None:
        grouped = _is_integer_valued(samples)
    if grouped:
        # Integer data: a median of ties is biased by up to 0.5 ADU. Adding a fixed
        # uniform(-0.5, 0.5) dither makes the order statistics unbiased; the extra
        # 1/12 ADU^2 is the quantisation noise the pixels carry anyway.
        samples = samples + _dither(samples.shape)
    v = np.sort(samples.reshape(n_by, n_bx, -1), axis=-1)  # NaNs last
    n_f = _finite_count(v)
    if not n_f.any():
        if not np.isfinite(img).any():
            raise InputError("image has no finite pixel; pass an image with finite values")
        fill = float(np.nanmedian(img))
        return np.full((n_by, n_bx), fill), np.zeros((n_by, n_bx)), np.zeros((n_by, n_bx), bool)
    q10, level = _quantiles(v, n_f, (0.10, 0.5))
    lag = int(math.ceil(correlation_px / (g.block_w / m_x)))
    if m_x > lag:
        d = np.sort((samples[..., lag:] - samples[..., :-lag]).reshape(n_by, n_bx, -1), axis=-1)
        d10, d90 = _quantiles(d, _finite_count(d), (0.10, 0.90))
        sigma = (d90 - d10) / (2.0 * _Z90 * math.sqrt(2.0))
        if grouped:  # the dither's own 1/12 ADU^2 is not the pixels' noise
            sigma = np.sqrt(np.maximum(sigma**2 - 1.0 / 12.0, 0.0))
    else:  # blocks too narrow to difference: lower tail about the median (stars are positive outliers)
        sigma = (level - q10) / _Z90
    bad = (n_f < max(8, v.shape[-1] // 8)) | ~np.isfinite(level) | ~np.isfinite(sigma)
    if bad.all():
        level[:] = np.nanmedian(img)
        sigma[:] = 0.0
        bad[:] = False
    return level, sigma, bad


def _finite_count(v_sorted: np.ndarray) -> np.ndarray:
    """Finite values per row of a sorted array (NaNs sort last, so a finite last entry means all)."""
    if np.isfinite(v_sorted[..., -1]).all():
        return np.full(v_sorted.shape[:-1], v_sorted.shape[-1])
    return np.count_nonzero(np.isfinite(v_sorted), axis=-1)


def _quantiles(v: np.ndarray, n: np.ndarray, qs) -> list[np.ndarray]:
    """Order-statistic quantiles along the last axis of sorted v with n finite values per row."""
    nn = np.maximum(n, 1)
    return [
        np.take_along_axis(v, np.minimum((q * nn).astype(np.intp), nn - 1)[..., None], -1)[..., 0].astype(np.float64)
        for q in qs
    ]


@functools.lru_cache(maxsize=8)
def _dither(shape) -> np.ndarray:
    """Fixed uniform(-0.5, 0.5) pattern, independent between samples; the same on every call."""
    return np.random.default_rng(20240611).uniform(-0.5, 0.5, shape).astype(np.float32)


def _surface(values: np.ndarray, bad: np.ndarray, g: _Geometry, shape) -> np.ndarray:
    """Block values -> node grid (see ``Background``): robust polynomial plus filtered residual.

    A 3x3 median over blocks rejects blocks a bright star or blob spoils,
    but on a curved field (vignetting) it is biased by a block's worth of
    curvature, and bilinear interpolation between block centres adds as
    much again. So the median works on the residual from a smooth
    polynomial, which is evaluated at the nodes directly, corrected from
    block means to point values (f - (b^2 / 24) f'').
    ``values`` may be a stack (k, n_by, n_bx) of grids sharing ``bad``.

    Only small matrix products here: OpenBLAS threads larger ones, which on
    a busy two-core machine turns 0.2 ms into 20 ms.
    """
    values = np.asarray(values, np.float64)
    stack = values if values.ndim == 3 else values[None]
    basis = _surface_basis(shape[0], shape[1], g.block_h, g.block_w, g.margin_y, g.margin_x, stack.shape[1:])
    (r0, rf), (c0, cf) = basis.rows, basis.cols
    out = []
    resids = []
    for grid in stack:
        coef = _robust_poly_fit(basis.design, grid.reshape(-1), ~bad.reshape(-1))
        resid = grid - (basis.design @ coef).reshape(grid.shape)
        resids.append(_pad_grid(_median_3x3(np.where(bad, 0.0, resid))))
        a = np.zeros((basis.degree + 1, basis.degree + 1))  # a[j, i] multiplies u^i v^j
        for (i, j), c in zip(basis.terms, coef):
            a[j, i] = c
        out.append(
            basis.pv @ a @ basis.pu.T
            - basis.curv_u * (basis.pv @ a @ basis.pu2.T)
            - basis.curv_v * (basis.pv2 @ a @ basis.pu.T)
        )
    resid = np.stack(resids)
    by_rows = resid[:, r0] * (1.0 - rf)[None, :, None] + resid[:, r0 + 1] * rf[None, :, None]
    nodes = np.stack(out) + by_rows[:, :, c0] * (1.0 - cf) + by_rows[:, :, c0 + 1] * cf
    nodes = nodes.astype(np.float32)
    return nodes if values.ndim == 3 else nodes[0]


@dataclass(frozen=True)
class _SurfaceBasis:
    degree: int
    terms: list  # (i, j): u^i v^j
    design: np.ndarray  # (blocks, terms): the terms at block centres
    pu: np.ndarray  # powers of u at node columns (and second derivatives, pu2)
    pu2: np.ndarray
    pv: np.ndarray
    pv2: np.ndarray
    curv_u: float  # block-mean -> point correction factors, (block / scale)^2 / 24
    curv_v: float
    rows: tuple  # (index, fraction) into the padded block grid for each node row
    cols: tuple


@functools.lru_cache(maxsize=8)
def _surface_basis(h, w, block_h, block_w, margin_y, margin_x, grid_shape) -> _SurfaceBasis:
    n_by, n_bx = grid_shape
    yc = margin_y + (np.arange(n_by) + 0.5) * block_h - 0.5
    xc = margin_x + (np.arange(n_bx) + 0.5) * block_w - 0.5
    yf = (np.arange(int(math.ceil(h / _NODE_STEP_PX)) + 2) - 0.5) * _NODE_STEP_PX - 0.5
    xf = (np.arange(int(math.ceil(w / _NODE_STEP_PX)) + 2) - 0.5) * _NODE_STEP_PX - 0.5
    sx, sy = 0.5 * w, 0.5 * h
    ub, vb = (xc - 0.5 * (w - 1)) / sx, (yc - 0.5 * (h - 1)) / sy
    uf, vf = (xf - 0.5 * (w - 1)) / sx, (yf - 0.5 * (h - 1)) / sy
    # At least two blocks per degree along each axis, or the fit follows block noise and swings at the edges.
    degree = int(min(_POLY_DEGREE, (min(n_by, n_bx) - 1) // 2))
    terms = [(i, j) for j in range(degree + 1) for i in range(degree + 1 - j)]
    pub, pvb = _poly_powers(ub, degree), _poly_powers(vb, degree)
    design = np.stack([(pvb[:, None, j] * pub[None, :, i]).reshape(-1) for i, j in terms], axis=1)
    return _SurfaceBasis(
        degree, terms, design,
        _poly_powers(uf, degree), _poly_powers(uf, degree, True),
        _poly_powers(vf, degree), _poly_powers(vf, degree, True),
        (block_w / sx) ** 2 / 24.0, (block_h / sy) ** 2 / 24.0,
        _linear_weights(yf, yc), _linear_weights(xf, xc),
    )


def _poly_powers(t: np.ndarray, degree: int, second_derivative: bool = False) -> np.ndarray:
    """(n, degree + 1) columns t^k, or d^2/dt^2 of them."""
    k = np.arange(degree + 1)
    if not second_derivative:
        return t[:, None] ** k
    return np.where(k >= 2, k * (k - 1) * t[:, None] ** np.maximum(k - 2, 0), 0.0)


def _robust_poly_fit(design: np.ndarray, y: np.ndarray, good: np.ndarray) -> np.ndarray:
    """Least squares (normal equations; the terms are well conditioned on [-1, 1]) with 3-sigma MAD clipping."""
    use = good & np.isfinite(y)
    n_terms = design.shape[1]
    coef = np.zeros(n_terms)
    yz = np.where(np.isfinite(y), y, 0.0)
    for _ in range(4):
        if np.count_nonzero(use) < n_terms:
            break
        a = design[use]
        coef = np.linalg.solve(a.T @ a + 1e-12 * np.eye(n_terms), a.T @ yz[use])
        r = yz - design @ coef
        mad = 1.4826 * np.median(np.abs(r[use] - np.median(r[use])))
        new_use = good & np.isfinite(y) & (np.abs(r) <= 3.0 * max(mad, 1e-12))
        if np.array_equal(new_use, use):
            break
        use = new_use
    return coef


def _linear_weights(x_out: np.ndarray, x_nodes: np.ndarray):
    """(index, fraction) for linear interpolation at x_out on uniformly spaced nodes
    padded by one extrapolated node each side (``_pad_grid``): value = v[i] (1 - f) + v[i + 1] f."""
    n = len(x_nodes)
    step = (x_nodes[1] - x_nodes[0]) if n > 1 else 1.0
    t = np.clip((x_out - x_nodes[0]) / step + 1.0, 0.0, n + 1.0)
    i0 = np.minimum(t.astype(np.intp), n)
    return i0, t - i0


def _median_3x3(grid: np.ndarray) -> np.ndarray:
    """3x3 median over blocks, on the linearly padded grid so edges are not pulled to their neighbours."""
    import cv2

    padded = _pad_grid(grid).astype(np.float32)
    return np.ascontiguousarray(cv2.medianBlur(padded, 3)[1:-1, 1:-1]).astype(np.float64)


def _pad_grid(grid: np.ndarray) -> np.ndarray:
    """One extra ring of nodes, linearly extrapolated, so edges are not held constant."""
    g = np.asarray(grid, np.float64)

    def pad_rows(a):
        if a.shape[0] >= 2:
            return np.vstack([2 * a[:1] - a[1:2], a, 2 * a[-1:] - a[-2:-1]])
        return np.vstack([a, a, a])

    return np.ascontiguousarray(pad_rows(pad_rows(g).T).T)


def _node_interp(nodes: np.ndarray, step: int, x, y) -> np.ndarray:
    """Bilinear interpolation of a node grid (``Background`` layout) at pixel positions."""
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    ny, nx = nodes.shape
    u = np.clip((x + 0.5) / step + 0.5, 0.0, nx - 1.0)
    v = np.clip((y + 0.5) / step + 0.5, 0.0, ny - 1.0)
    i0 = np.minimum(u.astype(np.intp), nx - 2)
    j0 = np.minimum(v.astype(np.intp), ny - 2)
    fu = u - i0
    fv = v - j0
    top = nodes[j0, i0] * (1 - fu) + nodes[j0, i0 + 1] * fu
    bot = nodes[j0 + 1, i0] * (1 - fu) + nodes[j0 + 1, i0 + 1] * fu
    return top * (1 - fv) + bot * fv


def _above_threshold(filtered: np.ndarray, nodes: np.ndarray, step: int, work: "_Workspace"):
    """(x, y) of the pixels where ``filtered`` exceeds the bilinear map of ``nodes``, and that map."""
    import cv2

    h, w = filtered.shape
    threshold = _upsample(nodes, step, h, w, work)
    mask = cv2.compare(filtered, threshold, cv2.CMP_GT, dst=work.get("mask", filtered.shape, np.uint8))
    pts = cv2.findNonZero(mask)
    if pts is None:
        return np.zeros(0, np.intp), np.zeros(0, np.intp), threshold
    pts = pts.reshape(-1, 2)  # (x, y); OpenCV 4 adds a middle axis, OpenCV 5 does not
    return pts[:, 0].astype(np.intp), pts[:, 1].astype(np.intp), threshold


def _upsample(nodes: np.ndarray, step: int, height: int, width: int, work: "_Workspace | None" = None) -> np.ndarray:
    """Full-resolution bilinear map of a node grid (OpenCV resize, same mapping as _node_interp)."""
    import cv2

    ny, nx = nodes.shape
    shape = (ny * step, nx * step)
    dst = work.get("upsampled", shape, np.float32) if work is not None else None
    big = cv2.resize(np.asarray(nodes, np.float32), shape[::-1], dst=dst, interpolation=cv2.INTER_LINEAR)
    return big[step : step + height, step : step + width]


# ---------------------------------------------------------------- scratch buffers


class _Workspace:
    """Full-frame scratch arrays kept between calls on one thread.

    A fresh 25 MB array costs ~2 ms of page faults on first touch; three per
    frame are a fifth of the detection budget. Nothing returned to callers
    refers to these buffers.
    """

    def __init__(self) -> None:
        self._buffers: dict[str, np.ndarray] = {}

    def get_zeroed(self, name: str, shape, dtype) -> np.ndarray:
        """A buffer that is all zeros on return; the caller must leave it so."""
        key = ("zeroed:" + name, tuple(shape), np.dtype(dtype).str)
        buf = self._buffers.get(key)
        if buf is None:
            buf = self._buffers[key] = np.zeros(shape, dtype)  # calloc: untouched pages cost nothing
        return buf

    def get(self, name: str, shape, dtype) -> np.ndarray:
        key = (name, tuple(shape), np.dtype(dtype).str)
        buf = self._buffers.get(key)
        if buf is None:
            if len(self._buffers) > 16:  # frame size changed: drop the old ones
                self._buffers.clear()
            buf = self._buffers[key] = np.empty(shape, dtype)
        return buf


_THREAD_LOCAL = threading.local()


def _workspace() -> _Workspace:
    work = getattr(_THREAD_LOCAL, "workspace", None)
    if work is None:
        work = _THREAD_LOCAL.workspace = _Workspace()
    return work


# ---------------------------------------------------------------- validation


def _validated_pixels(pixels) -> np.ndarray:
    a = np.asarray(pixels)
    if a.dtype.kind not in "uif":
        raise InputError(f"pixels of dtype {a.dtype}: pass a numeric 2-D image (float32 preferred)")
    if a.ndim != 2:
        raise InputError(
            f"pixels of shape {a.shape}: pass a 2-D (H, W) image; reduce colour with starfusion.imageio.as_image"
        )
    if a.size == 0:
        raise InputError(f"pixels of shape {a.shape} are empty: pass a non-empty 2-D image")
    return np.ascontiguousarray(a, dtype=np.float32)


def _positive(value, name: str, what: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name}={value!r}: pass {what}") from None
    if not (np.isfinite(v) and v > 0):
        raise InputError(f"{name}={value!r}: pass {what}")
    return v
