"""Star trails within one exposure: what they tell the estimator, measured.

Full-resolution frames of the simulator's camera (ASI178, 16 mm, 31"/px, PSF sigma 1.2 px,
0.5 s exposure) rendered with the camera turning at a known rate. Two sections:

1. The trail length of each of the brightest unsaturated stars from its second moments
   (along minus across the trail, so the PSF cancels: L^2 / 12) at its true mid-exposure
   position (the best case); the rate is L / (f T).
2. The estimator's fit (starfusion/fusion/measurements/star_trail.py): the detector's stars (a long trail
   is found as several peaks, merged), the camera's 3-axis rate fitted to all their moments
   from a tactical gyro's rate; its error against the truth and against its own covariance.

Beside them: the gyro's white noise over the same exposure (tactical, consumer MEMS datasheets
of starfusion.sim.imu) and the rate from two plates 1 s apart (the plate model's 0.25" across
the boresight per plate).

    .venv/bin/python tools/bench_trails.py [--stars 40] [--seed 1] [--frames 8]
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from starfusion import earth  # noqa: E402
from starfusion.detect import detect_stars  # noqa: E402
from starfusion.fusion.measurements.star_trail import MIN_TRAIL_PX, second_moments, trail_rate, window_half_px  # noqa: E402
from starfusion.fusion.plate_model import PlateModel  # noqa: E402
from starfusion.sim.imu import imu_grade  # noqa: E402
from starfusion.sim.simulate import camera_for  # noqa: E402
from starfusion.sim.sky import SkyScene, enu_R_cam_from, render_frame  # noqa: E402

EXPOSURE_S = 0.5
RATES_DEG_S = (0.0, 0.02, 0.05, 0.2, 1.0, 3.0)
LAT_DEG = 47.0


def trail_lengths_px(image: np.ndarray, x_px, y_px, half: int) -> np.ndarray:
    """Trail length of each star from the second moments of its background-subtracted window."""
    C, ok = second_moments(image, x_px, y_px, half)
    ev = np.linalg.eigvalsh(C[ok])
    return np.sqrt(12.0 * np.maximum(ev[:, 1] - ev[:, 0], 0.0))


def fit_section(camera, sensor, rng, frames: int, scene_kw: dict, earth_cam: np.ndarray) -> None:
    """The estimator's fit (star_trails.trail_rate, from the detector's stars) against the true rate."""
    deg_h = math.degrees(1.0) * 3600.0
    gyro_sigma = imu_grade("tactical").gyro_noise_deg_rt_h / 60.0 / math.sqrt(EXPOSURE_S) / deg_h
    print(f"\nthe estimator's fit (star_trails.trail_rate): {frames} frames per rate about random axes, detected "
          f"stars, a tactical gyro's rate as the start; error RMS / median sigma per camera axis (deg/h)")
    print(f"{'rate deg/s':>10s} {'fitted':>7s} {'err x':>7s} {'err y':>7s} {'err z':>7s} {'sig x':>7s} {'sig y':>7s} "
          f"{'sig z':>7s} {'NEES (3)':>8s} {'ms':>4s}")  # ms: the fit, after detection
    for rate in sorted(RATES_DEG_S + (0.1, 0.5, 2.0)):
        errs, sigs, nees, ms = [], [], [], []
        for rep in range(frames):
            axis = rng.normal(size=3)
            axis[2] *= 0.3  # mostly across the boresight, as in a bank or a pitch
            w_cam = math.radians(rate) * axis / np.linalg.norm(axis)
            scene = SkyScene(**{**scene_kw, "t_utc_ns": scene_kw["t_utc_ns"] + 60 * rep * 10**9},
                             exposure_s=EXPOSURE_S, angular_velocity_cam_rad_s=w_cam)
            fr = render_frame(scene, camera, sensor, rng)
            w_true = w_cam + earth_cam
            guess = w_true + rng.normal(0.0, gyro_sigma, 3)
            stars = detect_stars(fr.image)
            t = time.perf_counter()
            tr = trail_rate(fr.image, stars, camera, EXPOSURE_S, guess, 1.5 * gyro_sigma)
            ms.append(1e3 * (time.perf_counter() - t))
            if tr is None:
                continue
            e = tr.rate_cam_rad_s - w_true
            errs.append(e * deg_h)
            sigs.append(np.sqrt(np.diag(tr.cov_rad2_s2)) * deg_h)
            nees.append(float(e @ np.linalg.solve(tr.cov_rad2_s2, e)))
        if not errs:
            print(f"{rate:10.2f} {0:4d}/{frames:<2d}  none (under {MIN_TRAIL_PX:.0f} px of trail at the boresight, or refused)")
            continue
        e, sg = np.sqrt(np.mean(np.square(errs), axis=0)), np.median(sigs, axis=0)
        print(f"{rate:10.2f} {len(errs):4d}/{frames:<2d} {e[0]:7.1f} {e[1]:7.1f} {e[2]:7.1f} {sg[0]:7.1f} {sg[1]:7.1f} "
              f"{sg[2]:7.1f} {np.mean(nees):8.2f} {np.median(ms):4.0f}")
    print("NEES: the error against the fit's own covariance, 3 axes (3 is ideal); z is about the boresight")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--stars", type=int, default=40, help="brightest unsaturated stars measured per frame")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--frames", type=int, default=8, help="frames per rate in the fit section")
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
    fit_section(camera, sensor, rng, args.frames, dict(t_utc_ns=1_764_014_400 * 10**9, latitude_deg=LAT_DEG,
                                                       longitude_deg=8.0, enu_R_cam=enu_R_cam), earth_cam)
    return 0


if __name__ == "__main__":
    sys.exit(main())
