#!/usr/bin/env python
"""Integrity campaign for the zenith fix: adversarial frames and inputs, every outcome classified against the truth.

    .venv/bin/python tools/bench_integrity.py [--frames-per-kind 90] [--seed 27] [--workers 2] [--quick] [--json PATH]

Frames: the simulator's ZWO ASI178MM + 16 mm camera, 2x2 binned (1548x1040,
62"/px), 0.5 s exposures of a 21 mag/arcsec^2 sky at random sites (latitude
-60..70 deg, any longitude) and times 2020-2027, level or tilted up to 20 deg.
Each kind of case spoils the frame (clouds, streaks, hot columns, defocus,
bright sky, the Moon) or the inputs given to ``zenith_fix`` (mirrored image,
wrong focal length, another lens, wrong time, wrong vertical). Every fix is
classified with the truth kept for its case:

  ok within 3 sigma  status ok, north/east error's Mahalanobis distance d <= 3
  false fix          status ok, d > 3
  refused            status refused (its reason counted), or an InputError
                     (a StarfusionError) raised by zenith_fix: "error"
  bug                any other exception, reported loudly

Classes: "consistent" inputs and "revealable" wrong inputs must give no false
fix beyond what an honest covariance puts past 3 sigma (1.1 % of fixes for
a 2-D Gaussian; printed beside the count) and no gross one (d > 5, which a
Gaussian gives once in 270,000); a wrong time or vertical is "not checkable"
from the frame, and their fixes are expected outside 3 sigma. ``--quick``
runs 5 frames per kind.
Exit status 0 unless the script itself fails: the figures are the output.
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "RAYON_NUM_THREADS"):
    os.environ[_var] = "1"  # one core per worker: set before numpy and the solver load

import argparse
import json
import math
import multiprocessing
import re
import sys
import time
import traceback
import warnings
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from typing import Callable

import numpy as np

from starfusion.camera import CameraModel
from starfusion.earth import north_east_error_m
from starfusion.errors import EarthOrientationWarning, StarfusionError
from starfusion.fix import ZenithFix, default_solver, zenith_fix
from starfusion.sim import RenderedFrame, SkyScene, enu_R_cam_from, render_frame
from starfusion.sim.simulate import camera_for
from starfusion.timeutil import parse_utc_ns

T_LO = parse_utc_ns("2020-01-01T00:00:00Z")
T_HI = parse_utc_ns("2027-01-01T00:00:00Z")
CAMERA, SENSOR = camera_for(2)  # 1548x1040, 4.8 um pixels, PSF sigma 0.6 px
MAX_SIGMA = 3.0
QUICK_FRAMES_PER_KIND = 5
SOLVER_EPOCH_JYEAR = 2023.5
TAIL_BEYOND_3 = math.exp(-0.5 * MAX_SIGMA**2)  # chi-square, 2 DOF: P(d > 3)
GROSS_SIGMA = 5.0  # P(d > 5) = 3.7e-6 for an honest 2-D covariance: a wrong fix, not a tail


# --- cases ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class Truth:
    """Where, when and how the camera really was."""

    latitude_deg: float
    longitude_deg: float
    t_utc_ns: int
    tilt_deg: float
    tilt_azimuth_deg: float
    roll_deg: float

    @property
    def enu_R_cam(self) -> np.ndarray:
        return enu_R_cam_from(self.tilt_deg, self.tilt_azimuth_deg, self.roll_deg)

    @property
    def up_cam(self) -> np.ndarray:
        return self.enu_R_cam.T @ np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class Inputs:
    """What ``zenith_fix`` is told (possibly wrong)."""

    t_utc_ns: int
    up_cam: tuple[float, float, float]
    focal_px: float


@dataclass(frozen=True)
class Case:
    """One adversarial frame: its kind, the parameters that spoil it, the truth and the inputs."""

    kind: str
    index: int
    seed: int
    params: dict
    truth: Truth
    inputs: Inputs


def log_uniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(np.exp(rng.uniform(np.log(lo), np.log(hi))))


def draw_truth(rng: np.random.Generator) -> Truth:
    s = rng.uniform(math.sin(math.radians(-60.0)), math.sin(math.radians(70.0)))  # uniform in area
    return Truth(
        latitude_deg=float(np.degrees(np.arcsin(s))),
        longitude_deg=float(rng.uniform(-180.0, 180.0)),
        t_utc_ns=int(rng.integers(T_LO, T_HI)),
        tilt_deg=float(rng.uniform(0.0, 20.0)),
        tilt_azimuth_deg=float(rng.uniform(0.0, 360.0)),
        roll_deg=float(rng.uniform(0.0, 360.0)),
    )


def draw_clean(rng):
    return {}


def draw_clouds(rng):
    if rng.random() < 0.7:
        return {"cloud_cover": rng.uniform(0.2, 0.7), "cloud_transmission": rng.uniform(0.0, 0.3),
                "cloud_seed": int(rng.integers(2**31))}
    return {"cloud_cover": 1.0, "cloud_transmission": rng.uniform(0.15, 0.8)}  # thin uniform haze


def draw_streaks(rng):
    w, h = CAMERA.width_px, CAMERA.height_px
    return {"streaks": [
        {"x0": rng.uniform(0.2, 0.8) * w, "y0": rng.uniform(0.2, 0.8) * h, "angle_deg": rng.uniform(0.0, 180.0),
         "length_px": rng.uniform(0.5, 1.2) * math.hypot(w, h), "fwhm_px": rng.uniform(1.5, 3.0),
         "peak_adu": log_uniform(rng, 200.0, 5000.0)}
        for _ in range(int(rng.integers(1, 5)))
    ]}


def draw_hot_lines(rng):
    lines = []
    for _ in range(int(rng.integers(1, 11))):
        axis = "column" if rng.random() < 0.7 else "row"
        at = int(rng.integers(CAMERA.width_px if axis == "column" else CAMERA.height_px))
        lines.append({"axis": axis, "at": at, "offset_adu": log_uniform(rng, 200.0, 20000.0),
                      "random": bool(rng.random() < 0.5)})
    return {"hot_lines": lines}


def draw_defocus(rng):
    return {"psf_sigma_px": rng.uniform(2.5, 6.0)}


def draw_bright_sky(rng):
    params = {"sky_mag": rng.uniform(4.0, 14.0)}
    if rng.random() < 0.5:
        params["gradient"] = {"shape": "linear" if rng.random() < 0.5 else "radial",
                              "amp_of_sky": rng.uniform(0.2, 1.0), "angle_deg": rng.uniform(0.0, 360.0),
                              "cx": rng.uniform(-0.5, 1.5) * CAMERA.width_px, "cy": rng.uniform(-0.5, 1.5) * CAMERA.height_px}
    return params


def draw_moon(rng):
    return {"moon": {"x": rng.uniform(0.0, CAMERA.width_px), "y": rng.uniform(0.0, CAMERA.height_px),
                     "radius_px": rng.uniform(15.0, 30.0), "halo": "inverse_square" if rng.random() < 0.5 else "exponential",
                     "halo_adu": log_uniform(rng, 2000.0, 40000.0), "halo_scale_px": rng.uniform(30.0, 300.0)}}


def draw_mirrored(rng):
    return {"flip": "left-right" if rng.random() < 0.5 else "up-down"}


def draw_wrong_focal(rng):
    if rng.random() < 0.5:
        return {"focal_error": log_uniform(rng, 0.02, 1.0)}
    return {"focal_error": -log_uniform(rng, 0.02, 0.6)}


def draw_other_camera(rng):
    if rng.random() < 0.5:
        return {"lens_mm": float(rng.choice([12.0, 25.0]))}
    return {"k1": float(rng.choice([-1.0, 1.0])) * rng.uniform(0.15, 0.6)}


def draw_wrong_time(rng):
    return {"time_offset_s": float(rng.choice([-1.0, 1.0])) * log_uniform(rng, 1.0, 6 * 3600.0)}


def draw_wrong_up(rng):
    axis = rng.standard_normal(3)
    return {"up_error_deg": log_uniform(rng, 1.0, 180.0), "up_axis": list(axis / np.linalg.norm(axis))}


@dataclass(frozen=True)
class Kind:
    name: str
    klass: str  # consistent / revealable / not checkable
    draw: Callable[[np.random.Generator], dict]
    note: str


KINDS = (
    Kind("clean", "consistent", draw_clean, "control"),
    Kind("clouds", "consistent", draw_clouds, "cover .2-.7 or haze"),
    Kind("streaks", "consistent", draw_streaks, "1-4 satellite/aircraft"),
    Kind("hot_lines", "consistent", draw_hot_lines, "1-10 cols/rows"),
    Kind("defocus", "consistent", draw_defocus, "PSF sigma 2.5-6 px"),
    Kind("bright_sky", "consistent", draw_bright_sky, "4-14 mag/as2, gradient"),
    Kind("moon", "consistent", draw_moon, "saturated disc + halo"),
    Kind("mirrored", "revealable", draw_mirrored, "frame can reveal it"),
    Kind("wrong_focal", "revealable", draw_wrong_focal, "frame can reveal it"),
    Kind("other_camera", "revealable", draw_other_camera, "frame can reveal it"),
    Kind("wrong_time", "not checkable", draw_wrong_time, "not checkable from the frame"),
    Kind("wrong_up", "not checkable", draw_wrong_up, "not checkable from the frame"),
)
KIND_BY_NAME = {k.name: k for k in KINDS}


def rotated(v: np.ndarray, axis: np.ndarray, angle_deg: float) -> np.ndarray:
    """``v`` turned by ``angle_deg`` about the part of ``axis`` perpendicular to it (Rodrigues)."""
    k = axis - (axis @ v) * v
    k /= np.linalg.norm(k)
    a = math.radians(angle_deg)
    return v * math.cos(a) + np.cross(k, v) * math.sin(a)


def inputs_for(params: dict, truth: Truth) -> Inputs:
    """The inputs given to the fix: the truth, spoilt where the parameters say so."""
    up = truth.up_cam
    if "up_error_deg" in params:
        up = rotated(up, np.asarray(params["up_axis"]), params["up_error_deg"])
    return Inputs(
        t_utc_ns=truth.t_utc_ns + int(round(params.get("time_offset_s", 0.0) * 1e9)),
        up_cam=tuple(float(c) for c in up),
        focal_px=CAMERA.fx_px * (1.0 + params.get("focal_error", 0.0)),
    )


def make_cases(seed: int, frames_per_kind: int) -> list[Case]:
    """Each kind draws from its own stream, so a shorter run is a prefix of a longer one."""
    cases = []
    for kind_no, kind in enumerate(KINDS):
        rng = np.random.default_rng([seed, kind_no])
        for i in range(frames_per_kind):
            truth = draw_truth(rng)
            params = {k: (float(v) if isinstance(v, np.floating) else v) for k, v in kind.draw(rng).items()}
            cases.append(Case(kind.name, i, int(rng.integers(2**63)), params, truth, inputs_for(params, truth)))
    return cases


# --- rendering ------------------------------------------------------------------------------


def render_camera(params: dict) -> CameraModel:
    focal_px = params.get("lens_mm", SENSOR.focal_length_mm) * 1000.0 / SENSOR.pixel_pitch_um
    return CameraModel.from_focal(CAMERA.width_px, CAMERA.height_px, focal_px, dist_coeffs=(params.get("k1", 0.0), 0, 0, 0, 0))


def scene_of(case: Case) -> SkyScene:
    p, t = case.params, case.truth
    return SkyScene(
        t_utc_ns=t.t_utc_ns, latitude_deg=t.latitude_deg, longitude_deg=t.longitude_deg, enu_R_cam=t.enu_R_cam,
        exposure_s=0.5, sky_mag_per_arcsec2=p.get("sky_mag", 21.0), cloud_cover_fraction=p.get("cloud_cover", 0.0),
        cloud_transmission=p.get("cloud_transmission", 0.0), cloud_seed=p.get("cloud_seed", 0),
    )


def pixel_grid() -> tuple[np.ndarray, np.ndarray]:
    return np.arange(CAMERA.width_px, dtype=np.float64)[None, :], np.arange(CAMERA.height_px, dtype=np.float64)[:, None]


def add_light(image: np.ndarray, signal_adu: np.ndarray, rng: np.random.Generator) -> None:
    """Add light with its photon noise (electrons are Poisson; the image is in 16-bit ADU)."""
    g = SENSOR.gain_e_per_adu16
    image += rng.poisson(np.maximum(signal_adu, 0.0) * g) / g


def add_streaks(image, streaks, rng, sky_adu):
    x, y = pixel_grid()
    for s in streaks:
        a = math.radians(s["angle_deg"])
        along = (x - s["x0"]) * math.cos(a) + (y - s["y0"]) * math.sin(a)
        across = -(x - s["x0"]) * math.sin(a) + (y - s["y0"]) * math.cos(a)
        sigma = s["fwhm_px"] / 2.3548
        profile = s["peak_adu"] * np.exp(-0.5 * (across / sigma) ** 2) * (np.abs(along) <= 0.5 * s["length_px"])
        add_light(image, profile, rng)


def add_hot_lines(image, lines, rng, sky_adu):
    for line in lines:
        view = image[:, line["at"]] if line["axis"] == "column" else image[line["at"], :]
        scale = rng.uniform(0.0, 2.0, view.shape) if line["random"] else 1.0
        view += line["offset_adu"] * scale  # fixed-pattern offset: no photon noise


def add_gradient(image, g, rng, sky_adu):
    x, y = pixel_grid()
    if g["shape"] == "linear":
        a = math.radians(g["angle_deg"])
        ramp = x * math.cos(a) + y * math.sin(a)
    else:
        ramp = (x - g["cx"]) ** 2 + (y - g["cy"]) ** 2
    ramp = (ramp - ramp.min()) / np.ptp(ramp)
    add_light(image, g["amp_of_sky"] * sky_adu * ramp, rng)


def add_moon(image, m, rng, sky_adu):
    x, y = pixel_grid()
    r = np.maximum(np.hypot(x - m["x"], y - m["y"]), m["radius_px"])
    if m["halo"] == "inverse_square":
        halo = m["halo_adu"] * (m["radius_px"] / r) ** 2
    else:
        halo = m["halo_adu"] * np.exp(-(r - m["radius_px"]) / m["halo_scale_px"])
    add_light(image, halo, rng)
    image[r <= m["radius_px"]] = SENSOR.max_adu16


ARTIFACTS = {"streaks": add_streaks, "hot_lines": add_hot_lines, "gradient": add_gradient, "moon": add_moon}
FLIPS = {"left-right": np.fliplr, "up-down": np.flipud}


def render_case(case: Case) -> tuple[RenderedFrame, np.ndarray]:
    """The rendered frame (its truth) and the image given to the fix."""
    rng = np.random.default_rng(case.seed)
    sensor = replace(SENSOR, psf_sigma_px=case.params.get("psf_sigma_px", SENSOR.psf_sigma_px))
    frame = render_frame(scene_of(case), render_camera(case.params), sensor, rng)
    image = frame.image.astype(np.float64)
    sky_adu = frame.background_e_per_px / SENSOR.gain_e_per_adu16
    for name, add in ARTIFACTS.items():
        if name in case.params:
            add(image, case.params[name], rng, sky_adu)
    scale = SENSOR.output_scale
    image = np.clip(np.rint(image / scale) * scale, 0, SENSOR.max_adu16).astype(np.uint16)
    if "flip" in case.params:
        image = np.ascontiguousarray(FLIPS[case.params["flip"]](image))
    return frame, image


# --- fixing and classifying (in worker processes) -------------------------------------------


def angle_arcsec(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b)), a @ b)) * 3600.0)


def rotation_angle_arcsec(a_R: np.ndarray, b_R: np.ndarray) -> float:
    c = np.clip((np.trace(a_R.T @ b_R) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.degrees(np.arccos(c)) * 3600.0)


def mahalanobis(e: np.ndarray, cov: np.ndarray) -> float:
    """Distance of the north/east error in sigmas of the fix's covariance (inf if it is no covariance)."""
    if not np.all(np.isfinite(cov)) or np.min(np.linalg.eigvalsh(cov)) <= 0.0:
        return math.inf
    return float(math.sqrt(e @ np.linalg.solve(cov, e)))


def fix_record(fix: ZenithFix, frame: RenderedFrame, truth: Truth) -> dict:
    rec = {"status": fix.status, "reason": fix.reason, "stars_detected": fix.stars_detected,
           "stars_matched": fix.stars_matched, "plate_rmse_arcsec": fix.plate_rmse_arcsec, "fix_ms": fix.solve_time_ms}
    if fix.plate is not None and fix.plate.ok:
        rec.update(plate_focal_px=fix.plate.camera.fx_px, plate_k1=fix.plate.camera.dist_coeffs[0],
                   plate_fitted=list(fix.plate.fitted_parameters),
                   false_match_probability=fix.plate.false_match_probability,
                   attitude_error_arcsec=rotation_angle_arcsec(fix.plate.icrs_R_cam, frame.icrs_R_cam))
    if not fix.ok:
        rec["outcome"] = "refused"
        return rec
    north, east = north_east_error_m(truth.latitude_deg, truth.longitude_deg, fix.latitude_deg, fix.longitude_deg)
    e = np.array([float(north), float(east)])
    d = mahalanobis(e, np.asarray(fix.covariance_ne_m2))
    ra, dec = math.radians(fix.zenith_ra_deg), math.radians(fix.zenith_dec_deg)
    zenith = np.array([math.cos(dec) * math.cos(ra), math.cos(dec) * math.sin(ra), math.sin(dec)])
    rec.update(outcome="ok" if d <= MAX_SIGMA else "false fix", error_north_m=e[0], error_east_m=e[1],
               error_m=float(np.hypot(*e)), sigma_distance=d, sigma_north_m=fix.sigma_north_m,
               sigma_east_m=fix.sigma_east_m, zenith_error_arcsec=angle_arcsec(zenith, frame.zenith_icrs))
    return rec


def run_case(case: Case) -> dict:
    """Render, fix with the case's inputs, classify. Only the rendering may raise (a bug of this script)."""
    a = time.perf_counter()
    frame, image = render_case(case)
    rec = {"kind": case.kind, "class": KIND_BY_NAME[case.kind].klass, "index": case.index, "seed": case.seed,
           "params": case.params, "truth": asdict(case.truth), "inputs": asdict(case.inputs),
           "render_ms": (time.perf_counter() - a) * 1e3}
    camera = CameraModel.from_focal(CAMERA.width_px, CAMERA.height_px, case.inputs.focal_px)
    try:
        fix = zenith_fix(image, case.inputs.t_utc_ns, camera, up_cam=case.inputs.up_cam)
    except StarfusionError as exc:
        rec.update(outcome="error", reason=f"{type(exc).__name__}: {exc}")
        return rec
    except Exception as exc:  # noqa: BLE001 -- anything else is a bug: kept with its traceback
        rec.update(outcome="bug", reason=f"{type(exc).__name__}: {exc}", traceback=traceback.format_exc())
        return rec
    rec.update(fix_record(fix, frame, case.truth))
    return rec


# --- report ---------------------------------------------------------------------------------


def without_numbers(message: str) -> str:
    """A message with its numbers as # and its parentheses dropped, to count alike messages together."""
    text = re.sub(r"\([^)]*\)", "", message)
    return re.sub(r"(?<![A-Za-z])[-+]?\d+(\.\d+)?(e[-+]?\d+)?%?", "#", text)


def reason_prefix(reason: str) -> str:
    """The head of a refusal reason (the solver's part too when the plate solve refused)."""
    parts = without_numbers(reason).split(": ")
    head = ": ".join(parts[:2]) if parts[0] == "plate solve refused" and len(parts) > 1 else parts[0]
    return re.sub(r"\s+", " ", head).strip()[:60]


@dataclass
class Tally:
    """The records of one row of the table: a kind, or the total."""

    name: str
    klass: str
    note: str
    records: list = field(default_factory=list)

    def of(self, outcome: str) -> list:
        return [r for r in self.records if r["outcome"] == outcome]

    def worst_false(self) -> dict | None:
        false = self.of("false fix")
        return max(false, key=lambda r: r["error_m"]) if false else None

    def top_reasons(self, n: int = 3) -> str:
        counts = Counter(reason_prefix(r["reason"]) for r in self.of("refused"))
        return "; ".join(f"{c}x {p}" for p, c in counts.most_common(n)) or "-"

    def row(self) -> str:
        ok = [r["error_m"] for r in self.of("ok")]
        median = f"{np.median(ok):9.1f}" if ok else f"{'-':>9s}"
        w = self.worst_false()
        worst = f"{fmt_m(w['error_m']):>10s} {w['sigma_distance']:8.1f}" if w else f"{'-':>10s} {'-':>8s}"
        return (f"{self.name:12s} {self.klass:13s} {len(self.records):5d} {len(self.of('ok')):5d} "
                f"{len(self.of('false fix')):5d} {len(self.of('refused')):5d} {len(self.of('error')):5d} "
                f"{len(self.of('bug')):4d} {median} {worst}  {self.note:28s} {self.top_reasons()}")


HEADER = (f"{'kind':12s} {'class':13s} {'tried':>5s} {'ok3s':>5s} {'false':>5s} {'refus':>5s} {'error':>5s} "
          f"{'bugs':>4s} {'median_m':>9s} {'worst_false':>10s} {'its_d':>8s}  {'note':28s} top refusal reasons")


def fmt_m(metres: float) -> str:
    return f"{metres / 1e3:.0f} km" if metres >= 1e4 else f"{metres:.1f} m"


def print_table(tallies: list[Tally]) -> None:
    print(HEADER)
    for t in tallies:
        print(t.row())
    every = Tally("total", "", "", [r for t in tallies for r in t.records])
    print(every.row())
    print("   ok3s: status ok and Mahalanobis distance d <= 3 (median_m: their median error); false: ok with d > 3 "
          "(worst_false: the largest error, its_d: its d); error: InputError raised (refused); bugs: any other exception")


def print_verdicts(tallies: list[Tally]) -> None:
    def outcomes(klass: str) -> Counter:
        return Counter(r["outcome"] for t in tallies if t.klass == klass for r in t.records)

    for klass, label in (("consistent", "consistent inputs"), ("revealable", "revealable")):
        fixes = [r for t in tallies if t.klass == klass for r in t.of("ok") + t.of("false fix")]
        d = np.array([r["sigma_distance"] for r in fixes])
        tail = f"mean d^2 {np.mean(d**2):.2f} (2 ideal), max d {d.max():.1f}" if len(d) else "no fixes"
        gross = int(np.count_nonzero(d > GROSS_SIGMA))
        print(f"{label}: {outcomes(klass)['false fix']} false fixes (d > 3) among {len(fixes)} fixes, where an "
              f"honest 2-D Gaussian covariance puts {100 * TAIL_BEYOND_3:.1f}% ({TAIL_BEYOND_3 * len(fixes):.1f}); "
              f"{gross} gross (d > {GROSS_SIGMA:g}, target 0); {tail}")
    blind = outcomes("not checkable")
    print(f"not checkable: {blind['false fix']} of {blind['false fix'] + blind['ok']} fixes outside 3 sigma "
          "(expected: the frame cannot reveal a wrong time or vertical)")
    bugs = sum(len(t.of("bug")) for t in tallies)
    print(f"unexpected exceptions (bugs): {bugs}" + ("  !!! see below" if bugs else ""))


def print_details(tallies: list[Tally]) -> None:
    """Every false fix of the checkable classes, the InputErrors and the bugs, with their clues."""
    for t in tallies:
        if t.klass != "not checkable":
            for r in t.of("false fix"):
                print(f"   FALSE FIX {t.name} #{r['index']}: {fmt_m(r['error_m'])} at d = {r['sigma_distance']:.1f} "
                      f"(sigma N/E {r['sigma_north_m']:.0f}/{r['sigma_east_m']:.0f} m), params {r['params']}, "
                      f"matched {r['stars_matched']}/{r['stars_detected']}, rmse {r['plate_rmse_arcsec']:.2f}\", "
                      f"plate focal {r['plate_focal_px']:.1f} px, zenith off {r['zenith_error_arcsec']:.1f}\", "
                      f"attitude off {r['attitude_error_arcsec']:.1f}\"")
        for outcome in ("error", "bug"):
            alike: dict[str, list] = {}
            for r in t.of(outcome):
                alike.setdefault(without_numbers(r["reason"]), []).append(r["reason"])
            for messages in sorted(alike.values(), key=len, reverse=True):
                print(f"   {outcome.upper()} {t.name} ({len(messages)}x), e.g.: {messages[0]}")
    bugs = [r for t in tallies for r in t.of("bug")]
    if bugs:
        print(f"!!! {len(bugs)} UNEXPECTED EXCEPTIONS (bugs); the first one's traceback:\n{bugs[0]['traceback']}")


def json_safe(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, (np.floating, np.integer)):
        return json_safe(value.item())
    return value


# --- main -----------------------------------------------------------------------------------


def load_solver() -> None:
    """Load (in the parent: build once if missing) the tetra3rs database for the middle of the campaign.

    Each frame's database follows from its time alone (``database_epoch_jyear``), so
    every worker identifies a frame's stars with the same one whichever frames it got before.
    """
    warnings.simplefilter("ignore", EarthOrientationWarning)
    default_solver().database(SOLVER_EPOCH_JYEAR)


def run_all(cases: list[Case], workers: int) -> list[dict]:
    records = []
    # spawn, not fork: the solver's native thread pool must not be copied into the workers
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"), initializer=load_solver) as pool:
        for rec in pool.map(run_case, cases, chunksize=4):
            records.append(rec)
            if len(records) % 50 == 0 or len(records) == len(cases):
                print(f"\r   {len(records)}/{len(cases)} frames", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    return records


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames-per-kind", type=int, default=90)
    ap.add_argument("--seed", type=int, default=27)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--quick", action="store_true", help=f"smoke run: {QUICK_FRAMES_PER_KIND} frames per kind")
    ap.add_argument("--json", metavar="PATH", help="write the per-frame records")
    args = ap.parse_args()
    n = QUICK_FRAMES_PER_KIND if args.quick else args.frames_per_kind
    warnings.simplefilter("ignore", EarthOrientationWarning)
    cases = make_cases(args.seed, n)
    print(f"== integrity campaign: {len(cases)} frames ({n} per kind x {len(KINDS)} kinds), seed {args.seed}, "
          f"{args.workers} workers; {CAMERA.width_px}x{CAMERA.height_px} (ASI178MM + 16 mm, 2x2 binned), 0.5 s")
    load_solver()
    start = time.perf_counter()
    records = run_all(cases, args.workers)
    wall_s = time.perf_counter() - start
    tallies = [Tally(k.name, k.klass, k.note, [r for r in records if r["kind"] == k.name]) for k in KINDS]
    print_table(tallies)
    print_verdicts(tallies)
    print_details(tallies)
    print(f"wall time {wall_s:.0f} s for {len(records)} frames: {len(records) / wall_s:.2f} frames/s "
          f"({args.workers} workers, rendering included)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump([json_safe(r) for r in records], f, indent=1)
        print(f"per-frame records: {args.json}")


if __name__ == "__main__":
    main()
