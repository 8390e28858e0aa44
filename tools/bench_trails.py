"""What star trails within one exposure could tell the estimator: a measurement study.

The estimator has no trail factors (issue 5 asks for them; docs/fusion.md "Not done"
says why). This prints the figures that decision rests on: full-resolution frames of the
simulator's camera (ASI178, 16 mm, 31"/px, PSF sigma 1.2 px, 0.5 s exposure) rendered with
the camera turning at a known rate about an axis across the boresight; each of the
brightest unsaturated stars' trail length from its second moments (along minus across
the trail, so the PSF cancels: L^2 / 12), at its true mid-exposure position (the best
case: real frames would need a trail detector first); the rate is L / (f T). Beside it:
the gyro's white noise over the same exposure (tactical, consumer MEMS datasheets of
starfusion.sim.imu) and the rate from two plates 1 s apart (the plate model's 0.25"
across the boresight per plate).

    .venv/bin/python tools/bench_trails.py [--stars 40] [--seed 1]
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from starfusion import earth  # noqa: E402
from starfusion.fusion.plate_model import PlateModel  # noqa: E402
from starfusion.sim.imu import imu_grade  # noqa: E402
from starfusion.sim.simulate import camera_for  # noqa: E402
from starfusion.sim.sky import SkyScene, enu_R_cam_from, render_frame  # noqa: E402

EXPOSURE_S = 0.5
RATES_DEG_S = (0.0, 0.02, 0.05, 0.2, 1.0, 3.0)
LAT_DEG = 47.0


def window_half_px(trail_px: float, psf_sigma_px: float) -> int:
    """Half-width of the window a trail of that length fits (neighbours stay out of short ones)."""
    return int(max(8, 0.6 * trail_px + 6 * psf_sigma_px))


def trail_lengths_px(image: np.ndarray, x_px, y_px, half: int) -> np.ndarray:
    """Trail length of each star from the second moments of its background-subtracted window."""
    img = image.astype(np.float64)
    bg = float(np.median(img))
    sigma_bg = 1.4826 * float(np.median(np.abs(img - bg)))
    yy, xx = np.mgrid[-half:half + 1, -half:half + 1]
    out = []
    for x, y in zip(x_px, y_px):
        x0, y0 = int(round(x)), int(round(y))
        if x0 - half < 0 or y0 - half < 0 or x0 + half >= img.shape[1] or y0 + half >= img.shape[0]:
            continue
        w = img[y0 - half:y0 + half + 1, x0 - half:x0 + half + 1] - bg
        w = np.where(w > 3.0 * sigma_bg, w, 0.0)  # the wide window's noise would swamp the moments
        flux = w.sum()
        if flux <= 0:
            continue
        mx, my = (w * xx).sum() / flux, (w * yy).sum() / flux
        c = np.array([[(w * (xx - mx) ** 2).sum(), (w * (xx - mx) * (yy - my)).sum()],
                      [(w * (xx - mx) * (yy - my)).sum(), (w * (yy - my) ** 2).sum()]]) / flux
        ev = np.linalg.eigvalsh(c)
        out.append(math.sqrt(12.0 * max(ev[1] - ev[0], 0.0)))
    return np.asarray(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--stars", type=int, default=40, help="brightest unsaturated stars measured per frame")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args(argv)
    camera, sensor = camera_for(1)
    f_px = float(camera.K[0, 0])
    rng = np.random.default_rng(args.seed)
    enu_R_cam = enu_R_cam_from(10.0, 30.0)
    # the sky turns too: the camera's rate relative to the stars is its rate over the ground plus the Earth's
    lat = math.radians(LAT_DEG)
    earth_cam = enu_R_cam.T @ (earth.WGS84_OMEGA_RAD_S * np.array([0.0, math.cos(lat), math.sin(lat)]))
    deg_h = math.degrees(1.0) * 3600.0  # rad/s -> deg/h
    gyro = {g: imu_grade(g).gyro_noise_deg_rt_h / 60.0 / math.sqrt(EXPOSURE_S) * 3600.0
            for g in ("tactical", "consumer_mems")}
    plate = math.sqrt(2.0) * PlateModel().sigma_cam_arcsec[0] / 1.0  # "/s over 1 s = deg/h
    print(f"frames: {camera.width_px}x{camera.height_px}, {206265 / f_px:.1f}\"/px, PSF sigma {sensor.psf_sigma_px} px, "
          f"exposure {EXPOSURE_S} s; {args.stars} brightest unsaturated stars per frame at their true positions")
    print(f"baselines, rate sigma per exposure: gyro tactical {gyro['tactical']:.0f} deg/h, consumer MEMS "
          f"{gyro['consumer_mems']:.0f} deg/h; two plates 1 s apart {plate:.2f} deg/h (across the boresight)")
    print(f"{'rate deg/s':>10s} {'true L px':>9s} {'median L':>9s} {'bias':>7s} {'per star':>10s} {'per frame':>10s}")
    for rate in RATES_DEG_S:
        w_cam = np.array([math.radians(rate), 0.0, 0.0])
        scene = SkyScene(t_utc_ns=1_764_014_400 * 10**9, latitude_deg=LAT_DEG, longitude_deg=8.0, enu_R_cam=enu_R_cam,
                         exposure_s=EXPOSURE_S, angular_velocity_cam_rad_s=w_cam)
        fr = render_frame(scene, camera, sensor, rng)
        w_total = w_cam + earth_cam
        true_L = float(np.hypot(w_total[0], w_total[1])) * EXPOSURE_S * f_px  # at the boresight
        use = np.flatnonzero(fr.in_image & ~fr.saturated)[:args.stars]
        half = window_half_px(true_L, sensor.psf_sigma_px)
        L = trail_lengths_px(fr.image, fr.x_px[use], fr.y_px[use], half)
        rate_est = L / (f_px * EXPOSURE_S)
        spread = 1.4826 * float(np.median(np.abs(rate_est - np.median(rate_est)))) * deg_h
        bias = (float(np.median(L)) - true_L) / max(true_L, 1e-9)
        print(f"{rate:10.2f} {true_L:9.2f} {np.median(L):9.2f} {bias:+7.1%} {spread:7.1f} deg/h {spread / math.sqrt(len(L)):7.1f} deg/h"
              f"  ({len(L)} stars)")
    print("trail: magnitude of the rate across the boresight only (a trail has no arrow; the gyro gives the sign); "
          "per frame = per star / sqrt(stars), if independent")
    return 0


if __name__ == "__main__":
    sys.exit(main())
