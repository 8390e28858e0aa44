"""Star detection against synthetic frames with known truth.

The generator below renders Gaussian PSFs integrated over each pixel (erf),
adds a sky gradient with vignetting, Poisson and read noise, hot pixels and
saturated stars, and returns the true centroids (pixel conventions:
docs/conventions.md). tools/bench_detect.py uses it too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest
from scipy.special import erf

from starfusion.detect import assess_frame, detect_stars, estimate_background
from starfusion.errors import InputError


@dataclass(frozen=True)
class SyntheticFrame:
    pixels: np.ndarray  # uint16 (or float32 when quantise=False), ADU
    x_px: np.ndarray  # true centroids
    y_px: np.ndarray
    flux_adu: np.ndarray  # true integrated flux
    saturated: np.ndarray  # true peak pixel above the clip level
    hot_x_px: np.ndarray
    hot_y_px: np.ndarray
    sky_adu: np.ndarray  # noiseless background (H, W)
    sky_sigma_adu: float  # noise at the mean sky level
    saturation_adu: float
    gain_e_per_adu: float
    psf_sigma_px: float  # optical Gaussian sigma (before pixel integration)

    @property
    def psf_sigma_recorded_px(self) -> float:
        """Sigma of the pixel-integrated profile: optics plus the pixel's 1/12 px^2."""
        return math.sqrt(self.psf_sigma_px**2 + 1.0 / 12.0)


def render_stars(shape, x, y, flux, sigma_px) -> np.ndarray:
    """Sum of pixel-integrated Gaussians (float64), exact per pixel via erf."""
    h, w = shape
    img = np.zeros(h * w)
    half = int(math.ceil(6 * sigma_px)) + 1
    offs = np.arange(-half, half + 1)
    cx = np.round(x).astype(int)
    cy = np.round(y).astype(int)
    s = math.sqrt(2.0) * sigma_px
    cols = cx[:, None] + offs[None, :]
    rows = cy[:, None] + offs[None, :]
    ex = 0.5 * (erf((cols + 0.5 - x[:, None]) / s) - erf((cols - 0.5 - x[:, None]) / s))
    ey = 0.5 * (erf((rows + 0.5 - y[:, None]) / s) - erf((rows - 0.5 - y[:, None]) / s))
    stamp = flux[:, None, None] * ey[:, :, None] * ex[:, None, :]
    rr = np.broadcast_to(rows[:, :, None], stamp.shape)
    cc = np.broadcast_to(cols[:, None, :], stamp.shape)
    ok = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
    np.add.at(img, (rr[ok] * w + cc[ok]), stamp[ok])
    return img.reshape(h, w)


def synthetic_frame(
    seed: int = 0,
    *,
    shape=(512, 768),
    n_stars: int = 150,
    flux_range_adu=(150.0, 60000.0),
    psf_sigma_px: float = 1.2,
    sky_adu: float = 800.0,
    gradient_adu: float = 300.0,
    vignetting: float = 0.25,
    gain_e_per_adu: float = 1.0,
    read_noise_e: float = 3.0,
    bias_adu: float = 100.0,
    n_hot: int = 10,
    n_saturated: int = 2,
    saturation_adu: float = 65535.0,
    margin_px: int = 12,
    min_separation_px: float = 12.0,
    quantise: bool = True,
) -> SyntheticFrame:
    rng = np.random.default_rng(seed)
    h, w = shape
    # Star positions on a jittered lattice so that none overlap (blends are not tested here).
    xs, ys = [], []
    while len(xs) < n_stars:
        cand = rng.uniform([margin_px, margin_px], [w - 1 - margin_px, h - 1 - margin_px], size=(4 * n_stars, 2))
        for cx, cy in cand:
            if len(xs) >= n_stars:
                break
            if all((cx - a) ** 2 + (cy - b) ** 2 >= min_separation_px**2 for a, b in zip(xs, ys)):
                xs.append(cx)
                ys.append(cy)
        if len(cand) and len(xs) < n_stars and min_separation_px > 2:
            min_separation_px *= 0.9
    x = np.array(xs)
    y = np.array(ys)
    lo, hi = flux_range_adu
    flux = np.exp(rng.uniform(math.log(lo), math.log(hi), n_stars))
    # A few saturated stars: peak far above the clip level.
    peak_frac = 1.0 / (2 * math.pi * psf_sigma_px**2)
    if n_saturated:
        flux[:n_saturated] = rng.uniform(3.0, 8.0, n_saturated) * (saturation_adu - sky_adu - bias_adu) / peak_frac
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    r2 = ((xx - (w - 1) / 2) ** 2 + (yy - (h - 1) / 2) ** 2) / (((w - 1) / 2) ** 2 + ((h - 1) / 2) ** 2)
    sky = (sky_adu + gradient_adu * (xx / w - 0.5) + 0.5 * gradient_adu * (yy / h - 0.5)) * (1 - vignetting * r2)
    sky = np.maximum(sky, 0.0)
    stars = render_stars(shape, x, y, flux, psf_sigma_px)
    electrons = rng.poisson((sky + stars) * gain_e_per_adu).astype(np.float64)
    electrons += rng.normal(0.0, read_noise_e, shape)
    adu = electrons / gain_e_per_adu + bias_adu
    hot_idx = rng.choice(h * w, n_hot, replace=False)
    hot_y, hot_x = np.divmod(hot_idx, w)
    adu.reshape(-1)[hot_idx] += rng.uniform(500.0, 5000.0, n_hot)
    if quantise:
        adu = np.clip(np.round(adu), 0, saturation_adu).astype(np.uint16)
    else:
        adu = np.minimum(adu, saturation_adu).astype(np.float32)
    peak = flux * peak_frac + sky_adu + bias_adu
    sigma_sky = math.sqrt(sky_adu / gain_e_per_adu + (read_noise_e / gain_e_per_adu) ** 2)
    return SyntheticFrame(
        adu, x, y, flux, peak >= saturation_adu, hot_x.astype(float), hot_y.astype(float), sky + bias_adu,
        sigma_sky, float(saturation_adu), gain_e_per_adu, psf_sigma_px,
    )


def match(stars, x_true, y_true, max_dist_px: float = 2.0):
    """Index of the detected star nearest each true star (-1 if none within max_dist_px)."""
    if len(stars) == 0:
        return np.full(len(x_true), -1)
    d2 = (stars.x_px[None, :] - x_true[:, None]) ** 2 + (stars.y_px[None, :] - y_true[:, None]) ** 2
    j = np.argmin(d2, axis=1)
    return np.where(d2[np.arange(len(x_true)), j] <= max_dist_px**2, j, -1)


def true_snr(frame: SyntheticFrame) -> np.ndarray:
    """Aperture SNR the detector should report (radius 3 sigma, shot noise included)."""
    r_ap = max(2.5, 3.0 * frame.psf_sigma_recorded_px)
    n_ap = math.pi * r_ap**2
    return frame.flux_adu / np.sqrt(n_ap * frame.sky_sigma_adu**2 + frame.flux_adu / frame.gain_e_per_adu)


def centroid_errors_by_snr(frame: SyntheticFrame, stars, bins=(10, 20, 50, 100, 1e9)):
    """[(lo, hi, n, rms_px)] over matched unsaturated stars, binned by true SNR."""
    j = match(stars, frame.x_px, frame.y_px)
    snr = true_snr(frame)
    out = []
    for lo, hi in zip(bins[:-1], bins[1:]):
        sel = (j >= 0) & (snr >= lo) & (snr < hi) & ~frame.saturated
        ex = stars.x_px[j[sel]] - frame.x_px[sel]
        ey = stars.y_px[j[sel]] - frame.y_px[sel]
        rms = float(np.sqrt(np.mean(ex**2 + ey**2) / 2)) if sel.any() else float("nan")
        out.append((lo, hi, int(sel.sum()), rms))
    return out


# ---------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def frame() -> SyntheticFrame:
    return synthetic_frame(1)


@pytest.fixture(scope="module")
def stars(frame):
    return detect_stars(
        frame.pixels, saturation_adu=frame.saturation_adu, gain_e_per_adu=frame.gain_e_per_adu, max_stars=500
    )


# ---------------------------------------------------------------- accuracy


def test_centroid_rms_by_snr(frame, stars):
    table = centroid_errors_by_snr(frame, stars)
    report = ", ".join(f"SNR {lo:g}-{hi:g}: n={n} rms={rms:.3f}px" for lo, hi, n, rms in table)  # the failure message
    by_lo = {lo: (n, rms) for lo, hi, n, rms in table}
    n50, rms50 = by_lo[50]
    n100, rms100 = by_lo[100]
    assert n50 + n100 >= 30
    # Target: 0.1 px RMS for SNR > 50; the windowed centroid should be near sqrt(2) sigma / SNR_psf.
    assert rms50 <= 0.1 and rms100 <= 0.1, report
    assert by_lo[10][1] <= 0.3, report


def test_centroids_are_unbiased(frame, stars):
    j = match(stars, frame.x_px, frame.y_px)
    sel = (j >= 0) & (true_snr(frame) > 30) & ~frame.saturated
    ex = stars.x_px[j[sel]] - frame.x_px[sel]
    ey = stars.y_px[j[sel]] - frame.y_px[sel]
    assert abs(ex.mean()) < 0.01 and abs(ey.mean()) < 0.01


def test_completeness_above_10_sigma(frame, stars):
    j = match(stars, frame.x_px, frame.y_px)
    bright = true_snr(frame) >= 10
    missed = np.flatnonzero(bright & (j < 0))
    assert len(missed) == 0, f"missed {len(missed)} of {bright.sum()}: SNR {true_snr(frame)[missed]}"


def test_fluxes_and_snr_match_truth(frame, stars):
    j = match(stars, frame.x_px, frame.y_px)
    sel = (j >= 0) & (true_snr(frame) > 30) & ~frame.saturated
    ratio = stars.flux_adu[j[sel]] / frame.flux_adu[sel]
    # A 3-sigma aperture holds ~98.9% of a Gaussian's flux.
    assert 0.95 < np.median(ratio) < 1.01
    snr_ratio = stars.snr[j[sel]] / true_snr(frame)[sel]
    assert 0.8 < np.median(snr_ratio) < 1.2


def test_brightest_first(stars):
    assert np.all(np.diff(stars.flux_adu) <= 0)


def test_hot_pixels_are_not_stars(frame, stars):
    j = match(stars, frame.hot_x_px, frame.hot_y_px, max_dist_px=1.0)
    assert np.all(j < 0), f"hot pixels reported as stars at {frame.hot_x_px[j >= 0]}, {frame.hot_y_px[j >= 0]}"


def test_saturated_stars_flagged_and_centroided(frame, stars):
    assert frame.saturated.sum() >= 2
    j = match(stars, frame.x_px, frame.y_px)
    sat = frame.saturated
    assert np.all(j[sat] >= 0)
    assert np.all(stars.saturated[j[sat]])
    err = np.hypot(stars.x_px[j[sat]] - frame.x_px[sat], stars.y_px[j[sat]] - frame.y_px[sat])
    assert np.all(err < 0.3), err
    # Only the saturated stars are flagged, and each appears once.
    assert stars.saturated.sum() == sat.sum()
    # The rim fit ranks them above every unsaturated star.
    assert np.all(stars.saturated[: sat.sum()])


def test_background_follows_gradient_and_vignetting(frame):
    bg = estimate_background(frame.pixels)
    level = bg.level_map()
    resid = level - frame.sky_adu
    assert level.shape == frame.pixels.shape
    assert np.sqrt(np.mean(resid**2)) < 0.15 * frame.sky_sigma_adu + 0.5
    assert bg.median_sigma_adu == pytest.approx(frame.sky_sigma_adu, rel=0.1)
    # Point evaluation agrees with the full-resolution map, edges included.
    ys = np.array([0, 5, 250, 511])
    xs = np.array([0, 767, 300, 10])
    assert np.allclose(bg.level_at(xs, ys), level[ys, xs], atol=0.05)


# ---------------------------------------------------------------- noise model


def test_sigma_px_matches_monte_carlo():
    # Same stars, many noise draws: empirical scatter per star vs reported sigma_px.
    rng = np.random.default_rng(7)
    n = 40
    h, w = 256, 256
    gx, gy = np.meshgrid(np.linspace(24, w - 25, 8), np.linspace(24, h - 25, 5))
    x = gx.ravel() + rng.uniform(-0.5, 0.5, n)
    y = gy.ravel() + rng.uniform(-0.5, 0.5, n)
    flux = np.geomspace(2000, 100000, n)
    gain, sky = 1.5, 500.0
    stars_img = render_stars((h, w), x, y, flux, 1.3)
    errs, sig = [], []
    for draw in range(40):
        e = rng.poisson((stars_img + sky) * gain) + rng.normal(0, 4.0, (h, w))
        img = (e / gain).astype(np.float32)
        s = detect_stars(img, psf_sigma_px=math.sqrt(1.3**2 + 1 / 12), gain_e_per_adu=gain, max_stars=100)
        j = match(s, x, y)
        assert np.all(j >= 0)
        errs.append(np.column_stack((s.x_px[j] - x, s.y_px[j] - y)))
        sig.append(s.sigma_px[j])
    errs = np.array(errs)  # (draws, n, 2)
    empirical = np.sqrt(np.mean((errs - errs.mean(axis=0)) ** 2, axis=(0, 2)))
    reported = np.mean(sig, axis=0)
    ratio = empirical / reported
    # 40 draws x 2 axes: the empirical sigma itself is uncertain by ~11% per star.
    assert 1 / 1.5 < np.median(ratio) < 1.5, ratio
    assert np.all((ratio > 1 / 1.8) & (ratio < 1.8)), ratio


# ---------------------------------------------------------------- robustness


def test_pure_noise_frame_has_few_false_detections():
    rng = np.random.default_rng(3)
    img = rng.normal(1000.0, 12.0, (1024, 1024)).astype(np.float32)
    s = detect_stars(img)
    assert len(s) <= 3
    assert s.background_sigma_adu == pytest.approx(12.0, rel=0.05)
    assert s.background_adu == pytest.approx(1000.0, abs=0.5)


def test_empty_and_uniform_sky_give_zero_stars():
    assert len(detect_stars(np.full((300, 400), 1000.0, np.float32))) == 0
    assert len(detect_stars(np.zeros((300, 400), np.uint16))) == 0
    tiny = detect_stars(np.ones((5, 5)))
    assert len(tiny) == 0 and tiny.width_px == 5


def test_auto_psf_sigma_matches_given(frame):
    f = synthetic_frame(4, psf_sigma_px=2.0, n_saturated=0, n_hot=0)
    auto = detect_stars(f.pixels, saturation_adu=f.saturation_adu, gain_e_per_adu=1.0, max_stars=500)
    given = detect_stars(
        f.pixels, saturation_adu=f.saturation_adu, gain_e_per_adu=1.0, max_stars=500,
        psf_sigma_px=f.psf_sigma_recorded_px,
    )
    bright = true_snr(f) >= 10
    for s in (auto, given):
        table = {lo: rms for lo, hi, n, rms in centroid_errors_by_snr(f, s)}
        assert table[50] <= 0.1 and table[100] <= 0.1
        assert np.all(match(s, f.x_px, f.y_px)[bright] >= 0)
    # The measured PSF sets the centroid window: errors as small as with the true sigma.
    ja, jg = match(auto, f.x_px, f.y_px), match(given, f.x_px, f.y_px)
    sel = bright & (ja >= 0) & (jg >= 0)
    err_a = np.hypot(auto.x_px[ja[sel]] - f.x_px[sel], auto.y_px[ja[sel]] - f.y_px[sel])
    err_g = np.hypot(given.x_px[jg[sel]] - f.x_px[sel], given.y_px[jg[sel]] - f.y_px[sel])
    assert np.sqrt(np.mean(err_a**2)) < 1.1 * np.sqrt(np.mean(err_g**2))


def test_moonlit_vignetted_sky_has_no_false_detections():
    # Sky 1500-4500 ADU across the frame and 45% vignetting: the background model must follow the
    # curvature to a fraction of the filtered noise, or thousands of noise peaks pass the threshold.
    f = synthetic_frame(11, sky_adu=3000, gradient_adu=2500, vignetting=0.45)
    s = detect_stars(f.pixels, saturation_adu=f.saturation_adu, gain_e_per_adu=f.gain_e_per_adu, max_stars=500)
    j = match(s, f.x_px, f.y_px)
    assert np.all(j[true_snr(f) >= 10] >= 0)
    matched = np.zeros(len(s), bool)
    matched[j[j >= 0]] = True
    assert np.count_nonzero(~matched) <= 2


def test_hot_pixel_beside_star_neither_hides_nor_pulls_it():
    rng = np.random.default_rng(12)
    h, w = 200, 300
    x = np.array([50.3, 150.6, 250.1])
    y = np.array([100.4, 99.8, 100.2])
    img = render_stars((h, w), x, y, np.array([3000.0, 8000.0, 2000.0]), 1.2) + 100.0
    img = rng.poisson(img).astype(np.float64) + rng.normal(0, 3, (h, w))
    for (cx, cy), (dx, dy) in zip(zip(x, y), ((-2, 3), (-2, 2), (1, -3))):
        img[int(round(cy)) + dy, int(round(cx)) + dx] += 3000.0
    s = detect_stars(img.astype(np.float32), gain_e_per_adu=1.0)
    j = match(s, x, y, max_dist_px=1.0)
    assert np.all(j >= 0) and len(s) == 3
    assert np.all(np.hypot(s.x_px[j] - x, s.y_px[j] - y) < 0.1)


def test_extended_blob_rejected():
    rng = np.random.default_rng(5)
    h, w = 300, 300
    x = np.array([80.3, 220.6])
    y = np.array([150.2, 150.7])
    img = render_stars((h, w), x, y, np.array([20000.0, 20000.0]), 1.2)
    img += render_stars((h, w), np.array([150.0]), np.array([60.0]), np.array([60000.0]), 6.0)  # galaxy-like
    img = (img + 500 + rng.normal(0, 5, (h, w))).astype(np.float32)
    s = detect_stars(img)
    assert len(s) == 2
    assert np.all(match(s, x, y) >= 0)


def test_saturated_moon_is_not_a_star():
    rng = np.random.default_rng(13)
    yy, xx = np.mgrid[0:300, 0:400]
    img = 1000.0 + rng.normal(0, 10, (300, 400))
    img[(xx - 200) ** 2 + (yy - 150) ** 2 <= 30**2] = 65535.0  # a clipped disc of 30 px radius
    img = np.minimum(img + render_stars((300, 400), np.array([50.2]), np.array([50.7]), np.array([9000.0]), 1.2),
                     65535.0)
    s = detect_stars(img.astype(np.float32), saturation_adu=65535.0)
    assert len(s) == 1 and abs(s.x_px[0] - 50.2) < 0.1 and not s.saturated[0]


def test_nan_pixels_are_ignored(frame):
    img = frame.pixels.astype(np.float32)
    img[100:140, 200:260] = np.nan
    s = detect_stars(img, saturation_adu=frame.saturation_adu)
    assert len(s) > 50 and np.all(np.isfinite(s.x_px))


def test_bright_sky_and_cloud_are_reported_unusable(frame, stars):
    ok = assess_frame(stars, saturation_adu=frame.saturation_adu)
    assert ok.usable and ok.reason == "ok"
    rng = np.random.default_rng(9)
    day = np.clip(rng.normal(60000, 250, (400, 400)), 0, 65535).astype(np.uint16)
    q = assess_frame(detect_stars(day, saturation_adu=65535), saturation_adu=65535)
    assert not q.usable and "saturation" in q.reason
    cloud = detect_stars(rng.normal(3000, 60, (400, 400)).astype(np.float32))
    q = assess_frame(cloud)
    assert not q.usable and "stars" in q.reason


@pytest.mark.parametrize(
    "bad",
    [np.zeros((0, 10)), np.zeros((10,)), np.zeros((4, 4, 3)), np.full((20, 20), np.nan), np.array([["a"]])],
)
def test_bad_input_raises(bad):
    with pytest.raises(InputError):
        detect_stars(bad)


@pytest.mark.parametrize("kwargs", [{"threshold_sigma": 0}, {"psf_sigma_px": -1}, {"max_stars": 0},
                                    {"gain_e_per_adu": float("nan")}, {"saturation_adu": float("inf")}])
def test_bad_parameters_raise(kwargs):
    with pytest.raises(InputError):
        detect_stars(np.zeros((50, 50), np.float32), **kwargs)


def test_planetarium_discs_are_stars():
    # Sky-chart programs draw stars as flat discs sized by magnitude; a
    # defocused bright star looks the same. They are compact, so kept.
    h, w = 200, 300
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    img = np.full((h, w), 6.0)
    centres = [(50.3, 60.6, 3.0), (150.7, 100.2, 5.0), (240.4, 140.9, 7.0)]
    for cx, cy, r in centres:
        # anti-aliased disc: coverage of each pixel by a disc of radius r
        d = np.hypot(xx - cx, yy - cy)
        img = np.maximum(img, 250.0 * np.clip(r + 0.5 - d, 0.0, 1.0))
    s = detect_stars(img.astype(np.float32), saturation_adu=255.0)
    assert len(s) == 3
    for cx, cy, _ in centres:
        k = int(np.argmin(np.hypot(s.x_px - cx, s.y_px - cy)))
        assert np.hypot(s.x_px[k] - cx, s.y_px[k] - cy) < 0.1
    # and bigger discs rank brighter
    order = [int(np.argmin(np.hypot(s.x_px - cx, s.y_px - cy))) for cx, cy, _ in centres]
    assert s.flux_adu[order[2]] > s.flux_adu[order[1]] > s.flux_adu[order[0]]
