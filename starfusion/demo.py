"""The README demo: zenith fixes from generated star images, then the reduction alone.

Part 1 renders a few ZWO ASI178MM + 16 mm frames with the independent
simulator (starfusion.sim), writes them with a manifest to the output folder
(so ``starfusion fix --manifest`` can be run on them too), fixes each and
prints the error against the true site, beside the paper's method.

Part 2 starts from known sites and instants, computes the ICRS direction a
plate solver would report for the zenith (forward reduction), then reduces it
back with both methods.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

import numpy as np

from starfusion.errors import EarthOrientationWarning
from starfusion.earth import north_east_error_m
from starfusion.reduction import icrs_zenith_from_site, site_from_icrs_zenith
from starfusion.timeutil import parse_utc_ns


@dataclass(frozen=True)
class DemoCase:
    name: str
    latitude_deg: float
    longitude_deg: float
    time_utc: str


CASES = (
    DemoCase("USNO, Washington DC", 38.9217, -77.0669, "2018-07-10T03:21:13Z"),
    DemoCase("Greenwich", 51.4769, -0.0005, "2024-01-15T22:00:00Z"),
    DemoCase("Mauna Kea", 19.8207, -155.4681, "2026-03-20T10:00:00Z"),
    DemoCase("Paranal", -24.6272, -70.4039, "2021-06-01T04:00:00Z"),
    DemoCase("Tromso (beyond IERS table)", 69.6492, 18.9553, "2030-01-01T00:00:00Z"),
)

SIGMA_ARCSEC = 1.0  # a good plate solution
TIME_SIGMA_S = 0.001


@dataclass(frozen=True)
class FrameCase:
    name: str
    latitude_deg: float
    longitude_deg: float
    time_utc: str
    tilt_deg: float
    tilt_azimuth_deg: float


FRAME_CASES = (
    FrameCase("Washington DC, level", 38.9217, -77.0669, "2018-07-10T03:21:13.25Z", 0.0, 0.0),
    FrameCase("Atlantic, tilted 12 deg", 31.5, -40.25, "2024-11-02T01:10:00.5Z", 12.0, 60.0),
    FrameCase("Outback, tilted 20 deg", -25.3, 131.0, "2026-06-15T13:45:00Z", 20.0, 250.0),
)


def run_frames(out: TextIO, out_dir: Path, seed: int = 1) -> list[dict]:
    """Render, write, fix and score the frame cases; returns one record per frame."""
    import csv

    import cv2

    from starfusion.fix import zenith_fix
    from starfusion.sim import SensorModel, SkyScene, asi178mm_16mm_camera, enu_R_cam_from, render_frame
    from starfusion.timeutil import format_utc_ns

    rng = np.random.default_rng(seed)
    cam = asi178mm_16mm_camera()
    out_dir.mkdir(parents=True, exist_ok=True)
    out.write(f"Part 1: zenith fixes from generated frames (ZWO ASI178MM + 16 mm, {cam.width_px}x{cam.height_px}), "
              f"written to {out_dir}/\n\n")
    header = f"{'frame':26s} {'stars':>9s} | {'error':>8s} {'1-sigma N/E':>13s} {'time':>7s} | {'paper N err':>11s} {'paper E err':>11s}"
    out.write(header + "\n" + "-" * len(header) + "\n")
    records = []
    manifest = out_dir / "frames.csv"
    with manifest.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["image", "utc", "focal_px", "up_x", "up_y", "up_z"])
        for i, case in enumerate(FRAME_CASES):
            t_ns = parse_utc_ns(case.time_utc)
            scene = SkyScene(t_utc_ns=t_ns, latitude_deg=case.latitude_deg, longitude_deg=case.longitude_deg,
                             enu_R_cam=enu_R_cam_from(case.tilt_deg, case.tilt_azimuth_deg, 30.0 * i))
            frame = render_frame(scene, cam, SensorModel(), rng)
            name = f"frame{i}.png"
            cv2.imwrite(str(out_dir / name), frame.image)
            up = frame.up_cam
            w.writerow([name, format_utc_ns(t_ns), f"{cam.fx_px:.4f}", *(f"{v:.9f}" for v in up)])
            fix = zenith_fix(out_dir / name, t_ns, cam, up_cam=up)
            if not fix.ok:
                out.write(f"{case.name:26s} refused: {fix.reason}\n")
                records.append({"frame": name, "status": fix.status})
                continue
            en, ee = north_east_error_m(case.latitude_deg, case.longitude_deg, fix.latitude_deg, fix.longitude_deg)
            z = fix.plate.icrs_R_cam @ up  # the paper: the solver's J2000 zenith, USNO sidereal time
            ra, dec = float(np.degrees(np.arctan2(z[1], z[0])) % 360.0), float(np.degrees(np.arcsin(z[2])))
            paper = site_from_icrs_zenith(ra, dec, t_ns, method="usno")
            pn, pe = north_east_error_m(case.latitude_deg, case.longitude_deg, paper.latitude_deg, paper.longitude_deg)
            out.write(
                f"{case.name:26s} {fix.stars_matched:4d}/{fix.stars_detected:<4d} | {np.hypot(en, ee):6.1f} m "
                f"{fix.sigma_north_m:5.1f}/{fix.sigma_east_m:<5.1f} m {fix.solve_time_ms:5.0f} ms | "
                f"{float(pn) / 1e3:+8.2f} km {float(pe) / 1e3:+8.2f} km\n"
            )
            records.append({"frame": name, "status": "ok", "error_m": float(np.hypot(en, ee)),
                            "paper_error_m": float(np.hypot(pn, pe))})
    out.write(f"\nThe same frames from the command line: starfusion fix --manifest {manifest}\n\n")
    return records


SAMPLE_FLIGHT = Path(__file__).resolve().parents[1] / "datasets" / "sample_flight.json"


def run_sample_flight(out: TextIO, out_dir: Path, every: int = 10) -> list[float]:
    """Simulate the sample flight (datasets/sample_flight.json) and fix some of its frames."""
    from starfusion.flightlog import read_flight_log
    from starfusion.fix import FixOptions, default_solver
    from starfusion.logfix import fix_frame
    from starfusion.sim.simulate import config_from_json, simulate_flight, truth_at

    cfg = config_from_json(SAMPLE_FLIGHT)
    path = out_dir / "sample_flight.mcap"
    out.write(f"Part 2: the sample flight ({SAMPLE_FLIGHT.name}: {cfg.duration_s:.0f} s {cfg.profile}, "
              f"{cfg.imu_grade} IMU) simulated to {path}\n")
    s = simulate_flight(cfg, path, progress=None)
    out.write(f"  {s.frames} frames, {s.imu_samples} IMU samples, {s.gnss_samples} GNSS fixes, "
              f"{s.file_size_bytes / 1e6:.0f} MB in {s.wall_time_s:.1f} s ({s.real_time_factor:.1f}x real time)\n")
    log = read_flight_log(path)
    camera = log.camera_info.to_camera_model()
    body_R_cam = log.require_mounting().body_R_cam
    solver = default_solver()
    errors, refused = [], []
    for frame in log.frames():
        if frame.index % every:
            continue
        lat, lon, _, _ = truth_at(log, frame.t_ns)
        # as fix-log --vertical truth does: the gyro's motion over the exposure, the barometer's air
        fix = fix_frame(log, frame, camera, body_R_cam, vertical="truth", sigma_up_arcsec=0.0, solver=solver,
                        options=FixOptions(time_sigma_s=0.0))
        if fix.ok:
            en, ee = north_east_error_m(lat, lon, fix.latitude_deg, fix.longitude_deg)
            errors.append(float(np.hypot(en, ee)))
        else:
            refused.append(f"frame {frame.index}: {fix.reason}")
    out.write(f"  zenith fixes of every {every}th frame with the true vertical and the gyro: {len(errors)} fixed, errors "
              + ", ".join(f"{e:.0f}" for e in errors) + " m (2x2 binned frames: ~1\" = 30 m)\n")
    for r in refused:
        out.write(f"  refused {r}\n")
    out.write(f"  inspect it: starfusion log-info {path}  (or open it in Foxglove)\n\n")
    run_sample_fusion(out, log, out_dir)
    return errors


def run_sample_fusion(out: TextIO, log, out_dir: Path) -> None:
    """Fuse the sample flight (stars + IMU + baro on the GTSAM graph) and compare with its GNSS truth."""
    import warnings as _w

    from starfusion.evaluate import evaluate_track
    from starfusion.flightlog import read_flight_log
    from starfusion.fusion import FusionConfig
    from starfusion.fusion.flightlog_fusion import fuse_flight_log, fusion_summary, write_fusion_output

    path = out_dir / "sample_flight_fused.mcap"
    out.write("Part 2b: the same flight through the fusion (what `starfusion smooth` does), two starts:\n")
    for label, from_gnss in (("unknown start", False), ("start from GNSS, then denied", True)):
        with _w.catch_warnings():
            _w.simplefilter("ignore")
            result, _ = fuse_flight_log(log, FusionConfig(imu_grade="tactical"), start_from_gnss=from_gnss)
        write_fusion_output(path, result, source=str(log.source))
        fused = read_flight_log(path)
        out.write(f"  {label}: {fusion_summary(result)}\n")
        for name, stream in fused.trajectories.items():
            ev = evaluate_track(stream, log.gnss)
            out.write(f"    {name:9s} horizontal RMS {ev.horizontal.rms_m:7.0f} m, max {ev.horizontal.max_m:7.0f} m, "
                      f"vertical RMS {ev.vertical.rms_m:5.1f} m, mean NEES {ev.mean_nees:.2f}\n")
    out.write("  (one minute with a 1 mg accelerometer bias and a 0.1 deg camera mount: turns separate those\n"
              "   slowly; tools/bench_fusion.py measures 30-minute and 2-hour flights)\n")
    out.write(f"  written: {path}; compare yourself: starfusion evaluate {path} --truth {log.source}\n\n")


def run_demo(out: TextIO, out_dir: Path = Path("out/demo")) -> None:
    out.write("starfusion demo\n\n")
    run_frames(out, out_dir)
    run_sample_flight(out, out_dir)
    out.write("Part 3: zenith reduction alone, rigorous (ERFA + IERS) vs. the paper's USNO method\n")
    out.write(f"direction sigma {SIGMA_ARCSEC}\" per axis, clock sigma {TIME_SIGMA_S * 1e3:.0f} ms\n\n")
    header = f"{'case':28s} {'UTC':20s} {'RA zenith':>10s} {'Dec':>9s} | {'rigorous err':>12s} {'1-sigma N/E':>13s} | {'paper N err':>11s} {'paper E err':>11s}"
    out.write(header + "\n" + "-" * len(header) + "\n")
    for case in CASES:
        t_ns = parse_utc_ns(case.time_utc)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", EarthOrientationWarning)
            z = icrs_zenith_from_site(case.latitude_deg, case.longitude_deg, t_ns)
            rig = site_from_icrs_zenith(z.ra_deg, z.dec_deg, t_ns, sigma_arcsec=SIGMA_ARCSEC, time_sigma_s=TIME_SIGMA_S)
        usno = site_from_icrs_zenith(z.ra_deg, z.dec_deg, t_ns, method="usno")
        rn, re = north_east_error_m(case.latitude_deg, case.longitude_deg, rig.latitude_deg, rig.longitude_deg)
        un, ue = north_east_error_m(case.latitude_deg, case.longitude_deg, usno.latitude_deg, usno.longitude_deg)
        flag = " *" if caught else ""
        out.write(
            f"{case.name:28s} {case.time_utc:20s} {float(z.ra_deg):10.5f} {float(z.dec_deg):+9.5f} | "
            f"{np.hypot(rn, re) * 1e3:9.3f} mm {float(rig.sigma_north_m):5.0f}/{float(rig.sigma_east_m):<5.0f} m | "
            f"{un / 1e3:+8.2f} km {ue / 1e3:+8.2f} km{flag}\n"
        )
    out.write(
        "\n* outside the bundled IERS table: UT1-UTC unknown, taken as 0 +- 0.52 s, so the east sigma widens.\n"
        "The paper's method treats the J2000 (ICRS) direction as the zenith of date and UT1 as UTC:\n"
        "precession alone moves the zenith by ~50\"/year since 2000, i.e. tens of km by the 2020s.\n"
    )
