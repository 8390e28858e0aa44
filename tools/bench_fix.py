#!/usr/bin/env python
"""Benchmark of the zenith fix from images (issue: zenith fix). Each figure beside its target or baseline.

    .venv/bin/python tools/bench_fix.py [--frames 50] [--seed 11] [--no-astrometry] [--no-zenith-fixer]

Frames: synthetic ZWO ASI178MM + 16 mm (3096x2080, 2.4 um) from starfusion.sim
(astropy apparent places, Poisson + read noise, hot pixels), random sites and
times 2020-2027, level and tilted up to 20 deg (true up_cam given). Compared on
the same frames: our fix with tetra3rs, with astrometry.net, the paper's method
(J2000 zenith + USNO GAST) and zenith-fixer (PyPI, the closest existing tool).
Timing runs pinned to one core with single-threaded BLAS and solvers.
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "RAYON_NUM_THREADS"):
    os.environ[_var] = "1"  # "on one core": set before numpy and the solvers load

import argparse
import datetime as dt
import tempfile
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from starfusion.detect import detect_stars
from starfusion.errors import DependencyMissingError, EarthOrientationWarning
from starfusion.fix import ZenithFix, default_solver, zenith_fix
from starfusion.imageio import read_image
from starfusion.earth import north_east_error_m
from starfusion.reduction import site_from_icrs_zenith
from starfusion.sim import (
    PlanetariumStyle,
    SensorModel,
    SkyScene,
    asi178mm_16mm_camera,
    enu_R_cam_from,
    render_frame,
    render_planetarium,
)
from starfusion.timeutil import parse_utc_ns

T_LO = parse_utc_ns("2020-01-01T00:00:00Z")
T_HI = parse_utc_ns("2027-06-01T00:00:00Z")


@dataclass
class Frame:
    scene: SkyScene
    fits16: bytes
    png16: bytes
    image: np.ndarray
    up_cam: np.ndarray
    truth_x: np.ndarray
    truth_y: np.ndarray
    truth_mag: np.ndarray
    truth_in: np.ndarray


@dataclass
class Row:
    method: str
    errors_m: list = field(default_factory=list)
    nees: list = field(default_factory=list)
    times_ms: list = field(default_factory=list)
    refused: list = field(default_factory=list)
    false_fixes: int = 0
    wrong_m: float = 1000.0  # a fix further off than this counts as wrong

    def summary(self, n_frames: int) -> str:
        e = np.asarray(self.errors_m)
        solved = len(e) + self.false_fixes
        wrong = f"wrong(>{self.wrong_m / 1e3:g} km) {self.false_fixes:2d}" if np.isfinite(self.wrong_m) else " " * 15
        txt = f"{self.method:34s} solved {solved:3d}/{n_frames:<3d} refused {len(self.refused):3d} {wrong}"
        if len(e):
            txt += f" | error median {np.median(e):8.1f} m  95th {np.percentile(e, 95):8.1f} m  max {e.max():9.1f} m"
        if self.times_ms:
            txt += f" | time median {np.median(self.times_ms):7.0f} ms"
        return txt


def fits_bytes(image: np.ndarray) -> bytes:
    """16-bit FITS, as astronomy camera software writes frames."""
    import io

    from astropy.io import fits

    buf = io.BytesIO()
    fits.PrimaryHDU(image).writeto(buf)
    return buf.getvalue()


def make_frames(rng, n, max_tilt_deg, cam, sensor) -> list[Frame]:
    out = []
    for _ in range(n):
        lat = float(np.degrees(np.arcsin(rng.uniform(-1.0, 1.0))))
        lon = float(rng.uniform(-180.0, 180.0))
        t = int(rng.integers(T_LO, T_HI))
        tilt = float(rng.uniform(0.0, max_tilt_deg)) if max_tilt_deg else 0.0
        R = enu_R_cam_from(tilt, float(rng.uniform(0, 360)), float(rng.uniform(0, 360)))
        scene = SkyScene(t_utc_ns=t, latitude_deg=lat, longitude_deg=lon, enu_R_cam=R)
        fr = render_frame(scene, cam, sensor, rng)
        ok, png = cv2.imencode(".png", fr.image, [cv2.IMWRITE_PNG_COMPRESSION, 1])
        out.append(Frame(scene, fits_bytes(fr.image), png.tobytes(), fr.image, fr.up_cam, fr.x_px, fr.y_px, fr.mag_g, fr.in_image))
    return out


def record(row: Row, frame: Frame, fix: ZenithFix | None, lat=None, lon=None, cov=None, ms=None, reason=""):
    sc = frame.scene
    if fix is not None:
        if not fix.ok:
            row.refused.append(fix.reason)
            return
        lat, lon, cov, ms = fix.latitude_deg, fix.longitude_deg, fix.covariance_ne_m2, fix.solve_time_ms
    if lat is None:
        row.refused.append(reason)
        return
    e = np.array(north_east_error_m(sc.latitude_deg, sc.longitude_deg, lat, lon))
    if np.hypot(*e) > row.wrong_m:
        row.false_fixes += 1
        return
    row.errors_m.append(float(np.hypot(*e)))
    if cov is not None:
        row.nees.append(float(e @ np.linalg.solve(cov, e)))
    if ms is not None:
        row.times_ms.append(ms)


def run_ours(frames, solver_name, label, fmt="fits") -> tuple[Row, list[ZenithFix]]:
    row = Row(label)
    solver = default_solver(solver_name)
    fixes = []
    for f in frames:
        data = f.fits16 if fmt == "fits" else f.png16
        fix = zenith_fix(data, f.scene.t_utc_ns, CAM, up_cam=f.up_cam, solver=solver)
        fixes.append(fix)
        record(row, f, fix)
    return row, fixes


def run_paper(frames, fixes) -> Row:
    """The paper's reduction of the same plate solutions: J2000 zenith, lat = Dec, lon = RA - GAST(USNO)."""
    row = Row("paper's method (USNO, J2000)", wrong_m=np.inf)
    for f, fix in zip(frames, fixes):
        if fix.plate is None or not fix.plate.ok:
            row.refused.append("no plate solution")
            continue
        z = fix.plate.icrs_R_cam @ f.up_cam
        ra = float(np.degrees(np.arctan2(z[1], z[0])) % 360.0)
        dec = float(np.degrees(np.arcsin(z[2])))
        p = site_from_icrs_zenith(ra, dec, f.scene.t_utc_ns, method="usno")
        record(row, f, None, float(p.latitude_deg), float(p.longitude_deg))
    return row


def run_zenith_fixer(frames) -> Row | None:
    try:
        import zenith
    except ImportError:
        print("   zenith-fixer not installed: .venv/bin/pip install -e '.[bench]'")
        return None
    row = Row("zenith-fixer 0.22 (PyPI)")
    catalog = zenith.bundled_catalog()
    for f in frames:
        t = f.scene.t_utc_ns
        utc = dt.datetime.fromtimestamp(t // 10**9, dt.timezone.utc) + dt.timedelta(microseconds=(t % 10**9) // 1000)
        a = time.perf_counter()
        try:
            img = read_image(f.fits16).pixels.astype(np.uint16)
            up = (float(f.up_cam[0]), float(f.up_cam[1]), float(f.up_cam[2]))
            res = zenith.resolve_fix(img, CAM.fx_px, CAM.cx_px, CAM.cy_px, up, utc, catalog)
        except Exception as exc:  # its refusals are ZenithError; anything else is a refusal too
            row.refused.append(f"{type(exc).__name__}: {str(exc)[:80]}")
            continue
        record(row, f, None, float(res.latitude_deg), float(res.longitude_deg), ms=(time.perf_counter() - a) * 1e3)
    return row


def centroid_accuracy(frames):
    print("== centroid accuracy vs renderer truth (level frames), by magnitude and SNR")
    dx, mags, snrs = [], [], []
    for f in frames[:20]:
        st = detect_stars(f.image.astype(np.float32), saturation_adu=65535.0)
        tx, ty = f.truth_x[f.truth_in], f.truth_y[f.truth_in]
        tm = f.truth_mag[f.truth_in]
        for i in range(len(st)):
            d = np.hypot(tx - st.x_px[i], ty - st.y_px[i])
            j = int(np.argmin(d))
            if d[j] < 1.5 and not st.saturated[i]:
                # a neighbour within 4 px blends the truth: skip
                if np.sum(d < 4.0) == 1:
                    dx.append((st.x_px[i] - tx[j], st.y_px[i] - ty[j]))
                    mags.append(tm[j])
                    snrs.append(st.snr[i])
    dx, mags, snrs = np.asarray(dx), np.asarray(mags), np.asarray(snrs)
    for lo, hi in ((-2, 5), (5, 6), (6, 7), (7, 8), (8, 9), (9, 10)):
        m = (mags >= lo) & (mags < hi)
        if m.sum() >= 5:
            rms = np.sqrt(np.mean(np.sum(dx[m] ** 2, axis=1) / 2))
            print(f"   G {lo:3d}..{hi:<3d} n={m.sum():5d}  RMS per axis {rms:.3f} px  median SNR {np.median(snrs[m]):7.0f}")
    m = snrs > 50
    rms = np.sqrt(np.mean(np.sum(dx[m] ** 2, axis=1) / 2))
    print(f"   SNR > 50   n={m.sum():5d}  RMS per axis {rms:.3f} px   (target <= 0.1 px)")


def styles_and_refusals(rng, sensor):
    print("== frames not in the renderer's style, and frames that must be refused")
    rows = []
    for label, n, kind in (("8-bit RGB planetarium screenshot", 8, "planetarium"), ("bright field, saturated stars (5 s)", 8, "saturated")):
        row = Row(label)
        for _ in range(n):
            lat = float(np.degrees(np.arcsin(rng.uniform(-1, 1))))
            lon = float(rng.uniform(-180, 180))
            t = int(rng.integers(T_LO, T_HI))
            scene = SkyScene(t_utc_ns=t, latitude_deg=lat, longitude_deg=lon, exposure_s=5.0 if kind == "saturated" else 0.5)
            if kind == "planetarium":
                img = render_planetarium(scene, CAM, PlanetariumStyle()).image
                ok, enc = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
            else:
                img = render_frame(scene, CAM, sensor, rng).image
                ok, enc = cv2.imencode(".png", img)
            frame = Frame(scene, b"", enc.tobytes(), img, np.array([0, 0, 1.0]), None, None, None, None)
            record(row, frame, zenith_fix(frame.png16, t, CAM))
        rows.append(row)
        print("   " + row.summary(n))
        for r in row.refused:
            print(f"      refused: {r}")
    t = parse_utc_ns("2025-02-01T03:00:00Z")
    base = dict(t_utc_ns=t, latitude_deg=35.0, longitude_deg=-106.0)
    cases = {
        "no stars (lens cap)": np.full((CAM.height_px, CAM.width_px), 300, np.uint16) + rng.poisson(5, (CAM.height_px, CAM.width_px)).astype(np.uint16),
        "heavy overcast (1% transmission)": render_frame(SkyScene(**base, cloud_cover_fraction=1.0, cloud_transmission=0.01), CAM, sensor, rng).image,
        "daylight sky (5 mag/arcsec^2)": render_frame(SkyScene(**base, sky_mag_per_arcsec2=5.0), CAM, sensor, rng).image,
    }
    for label, img in cases.items():
        fix = zenith_fix(img, t, CAM)
        print(f"   {label:42s} -> {fix.status}: {fix.reason}")
    img = render_frame(SkyScene(**base), CAM, sensor, rng).image
    wrong = asi178mm_16mm_camera().__class__.from_focal(CAM.width_px, CAM.height_px, CAM.fx_px * 1.15)
    fix = zenith_fix(img, t, wrong)
    print(f"   {'wrong focal length (+15%)':42s} -> {fix.status}: {fix.reason}")


def database_build():
    from starfusion.solvers.tetra3 import build_tetra3_database

    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "db.bin"
        a = time.perf_counter()
        info = build_tetra3_database(10.0, 40.0, 2026.0, path, force=True, progress=lambda m: None)
        secs = time.perf_counter() - a
        size = path.stat().st_size / 1e6
    print(f"== tetra3rs database (FOV 10-40 deg): built in {secs:.1f} s, {size:.1f} MB on disk ({info})")


CAM = asi178mm_16mm_camera()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=50)
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--no-astrometry", action="store_true")
    ap.add_argument("--no-zenith-fixer", action="store_true")
    args = ap.parse_args()
    warnings.simplefilter("ignore", EarthOrientationWarning)
    try:
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    except (AttributeError, OSError):
        pass
    rng = np.random.default_rng(args.seed)
    sensor = SensorModel()
    database_build()
    zenith_fix(render_frame(SkyScene(t_utc_ns=T_LO, latitude_deg=0.0, longitude_deg=0.0), CAM, sensor, rng).image, T_LO, CAM)

    for label, tilt in (("level camera", 0.0), ("camera tilted up to 20 deg, true up_cam given", 20.0)):
        frames = make_frames(rng, args.frames, tilt, CAM, sensor)
        decode_ms = {}
        for fmt in ("fits16", "png16"):
            a = time.perf_counter()
            for f in frames[:10]:
                read_image(getattr(f, fmt))
            decode_ms[fmt] = (time.perf_counter() - a) / 10 * 1e3
        print(f"== {args.frames} frames, {label}; 16-bit FITS files (decode {decode_ms['fits16']:.0f} ms/frame, "
              f"included in the times)")
        rows = []
        ours, fixes = run_ours(frames, "tetra3rs", "starfusion + tetra3rs")
        rows.append(ours)
        png_row, _ = run_ours(frames, "tetra3rs", "starfusion + tetra3rs, PNG files", fmt="png")
        rows.append(png_row)
        if not args.no_astrometry:
            try:
                row, _ = run_ours(frames, "astrometry", "starfusion + astrometry.net")
                rows.append(row)
            except DependencyMissingError as exc:
                print(f"   astrometry.net: {exc}")
        rows.append(run_paper(frames, fixes))
        if not args.no_zenith_fixer:
            zf = run_zenith_fixer(frames)
            if zf is not None:
                rows.append(zf)
        for row in rows:
            print("   " + row.summary(len(frames)))
        print("   targets (tetra3rs): median <= 10 m, 95th <= 30 m, median time <= 100 ms on one core")
        if ours.nees:
            print(f"   consistency: mean NEES of our fixes {np.mean(ours.nees):.2f} (2 = ideal for 2 DOF)")
        base = np.median(ours.times_ms)
        for row in rows[2:]:
            if row.times_ms:
                print(f"   speed: {row.method} takes {np.median(row.times_ms) / base:.1f}x the time of starfusion + tetra3rs")
        for reason in sorted(set(ours.refused)):
            print(f"   refused (tetra3rs): {reason}")
        if tilt == 0.0:
            centroid_accuracy(frames)
    styles_and_refusals(rng, sensor)


if __name__ == "__main__":
    main()
