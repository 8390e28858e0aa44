"""Benchmark: frame decode and star detection on a full ASI178 frame (3096x2080, 16-bit).

Prints decode time per format, detection time (median of repeats, one
OpenCV thread unless --threads), and centroid RMS per SNR bin beside the
0.1 px target (SNR > 50). Frames come from the synthetic generator in
tests/test_detect.py (Gaussian PSF integrated over pixels, Poisson and
read noise, sky gradient and vignetting, hot pixels, saturated stars).

    .venv/bin/python tools/bench_detect.py [--repeats 15] [--threads 1] [--seed 0]
"""

from __future__ import annotations

import argparse
import io
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from test_detect import centroid_errors_by_snr, synthetic_frame  # noqa: E402

from starfusion import imageio  # noqa: E402
from starfusion.detect import detect_stars  # noqa: E402

TARGET_RMS_PX = 0.1
DECODE_TARGET_MS = 50.0
DETECT_TARGET_MS = 30.0


def timings_ms(fn, repeats: int) -> tuple[float, float]:
    """(median, min) wall time in ms; the minimum shows the cost without other load on the machine."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times), min(times)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--threads", type=int, default=1, help="OpenCV threads (default 1: one core)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--stars", type=int, default=600)
    args = ap.parse_args(argv)

    import cv2
    from astropy.io import fits

    cv2.setNumThreads(args.threads)
    frame = synthetic_frame(
        args.seed, shape=(2080, 3096), n_stars=args.stars, flux_range_adu=(200.0, 200000.0), sky_adu=800.0,
        gradient_adu=400.0, n_hot=200, n_saturated=6, min_separation_px=14.0,
    )
    pixels_u16 = frame.pixels
    print(f"frame 3096x2080 uint16, {args.stars} stars, 200 hot pixels, {frame.saturated.sum()} saturated; "
          f"OpenCV threads={args.threads}; PNG inflate backend={imageio.PNG_INFLATE_BACKEND}")

    ok, png = cv2.imencode(".png", pixels_u16)
    ok, tif = cv2.imencode(".tiff", pixels_u16, [cv2.IMWRITE_TIFF_COMPRESSION, 1])
    ok, tif_lzw = cv2.imencode(".tiff", pixels_u16)
    buf = io.BytesIO()
    fits.PrimaryHDU(pixels_u16).writeto(buf)
    encoded = {
        "PNG 16-bit (OpenCV-written)": png.tobytes(),
        "TIFF 16-bit uncompressed": tif.tobytes(),
        "TIFF 16-bit LZW": tif_lzw.tobytes(),
        "FITS 16-bit (BZERO=32768)": buf.getvalue(),
    }
    print(f"\ndecode (read_image, bytes -> float32)      median    min   [target <= {DECODE_TARGET_MS:.0f} ms]")
    decode_ms = {}
    for label, data in encoded.items():
        loaded = imageio.read_image(data)
        assert np.array_equal(loaded.pixels, pixels_u16.astype(np.float32))
        med, best = timings_ms(lambda: imageio.read_image(data), args.repeats)
        decode_ms[label] = med
        print(f"  {label:36s} {med:7.1f} {best:6.1f} ms   ({len(data) / 1e6:.1f} MB)")
    med, best = timings_ms(lambda: cv2.imdecode(np.frombuffer(encoded["PNG 16-bit (OpenCV-written)"], np.uint8),
                                                cv2.IMREAD_UNCHANGED), args.repeats)
    print(f"  {'(reference: cv2.imdecode, same PNG)':36s} {med:7.1f} {best:6.1f} ms")

    pixels = imageio.as_image(pixels_u16).pixels

    def run():
        return detect_stars(pixels, saturation_adu=frame.saturation_adu, gain_e_per_adu=frame.gain_e_per_adu,
                            max_stars=1000)

    stars = run()
    med, best = timings_ms(run, args.repeats)
    med200, best200 = timings_ms(lambda: detect_stars(pixels, saturation_adu=frame.saturation_adu), args.repeats)
    head = f"detect_stars on 3096x2080 float32, {args.repeats} runs"
    print(f"\n{head:38s} median    min   [target <= {DETECT_TARGET_MS:.0f} ms]")
    print(f"  {'max_stars=200 (default)':36s} {med200:7.1f} {best200:6.1f} ms")
    print(f"  {'max_stars=1000':36s} {med:7.1f} {best:6.1f} ms   ({len(stars)} stars)")
    for label in ("PNG 16-bit (OpenCV-written)", "FITS 16-bit (BZERO=32768)"):
        print(f"  {'decode + detect, ' + label.split(' (')[0]:36s} {decode_ms[label] + med200:7.1f}        ms"
              "   (medians; whole fix <= 100 ms)")

    print(f"\ncentroid RMS per axis vs truth, by true aperture SNR   [target <= {TARGET_RMS_PX} px for SNR > 50]")
    print(f"  {'SNR bin':>14s} {'stars':>6s} {'rms px':>8s}  target")
    for lo, hi, n, rms in centroid_errors_by_snr(frame, stars, bins=(5, 10, 20, 50, 100, 300, 1e9)):
        target = f"<= {TARGET_RMS_PX}" if lo >= 50 else "-"
        verdict = "" if lo < 50 or n == 0 else ("ok" if rms <= TARGET_RMS_PX else "MISS")
        hi_s = "inf" if hi >= 1e9 else f"{hi:g}"
        print(f"  {lo:>6g} - {hi_s:<5s} {n:6d} {rms:8.4f}  {target} {verdict}")
    from test_detect import match

    j = match(stars, frame.x_px, frame.y_px)
    sat = frame.saturated
    err = np.hypot(stars.x_px[j[sat]] - frame.x_px[sat], stars.y_px[j[sat]] - frame.y_px[sat])
    print(f"  saturated stars: {sat.sum()} found {np.count_nonzero(j[sat] >= 0)}, max error {err.max():.3f} px")
    hot = match(stars, frame.hot_x_px, frame.hot_y_px, max_dist_px=1.0)
    print(f"  hot pixels reported as stars: {np.count_nonzero(hot >= 0)} of {len(hot)}")
    matched = np.zeros(len(stars), bool)
    matched[j[j >= 0]] = True
    print(f"  detections with no true star within 2 px: {np.count_nonzero(~matched)} of {len(stars)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
