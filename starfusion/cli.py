"""Command line: a thin layer over library calls (``starfusion --help``).

Errors starfusion raises on purpose are printed as one line naming the problem
and the process exits with status 2; warnings go to stderr as ``warning: ...``.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import threading
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path

from starfusion.errors import StarfusionError

EXIT_DATA_LOST = 1  # done, but an input log lost data (or, for fix / fix-log, frames were refused)
EXIT_INPUT_ERROR = 2
EXIT_INTERRUPTED = 130
# Issues printed per log read (log-info lists them all).
_MAX_ISSUE_LINES = 10


class _Choices:
    """An option's allowed values: the library constant that names them, read when first needed (checking a
    value, printing help), so that building the parser imports none of the modules that own them."""

    def __init__(self, module: str, name: str):
        self.module, self.name = module, name

    def _values(self) -> tuple:
        import importlib

        return tuple(getattr(importlib.import_module(self.module), self.name))

    def __contains__(self, value) -> bool:
        return value in self._values()

    def __iter__(self):
        return iter(self._values())


METHODS = _Choices("starfusion.reduction", "METHODS")
SOLVERS = _Choices("starfusion.fix", "SOLVERS")
VERTICALS = _Choices("starfusion.logfix", "VERTICALS")
PROFILES = _Choices("starfusion.sim.flight", "PROFILES")
IMU_GRADES = _Choices("starfusion.sim.imu", "IMU_GRADES")
SIM_IMU_GRADES = _Choices("starfusion.sim.imu", "SIMULATED_IMU_GRADES")
BINNINGS = _Choices("starfusion.sim.simulate", "BINNINGS")
FRAME_FORMATS = _Choices("starfusion.flightlog.writer", "FRAME_FORMATS")
OUTPUT_FORMATS = _Choices("starfusion.outputs", "OUTPUT_FORMATS")
COUPLINGS = _Choices("starfusion.fusion.config", "COUPLINGS")
BIAS_MODELS = _Choices("starfusion.fusion.config", "BIAS_MODELS")
GYRO_CALIBRATIONS = _Choices("starfusion.fusion.config", "GYRO_CALIBRATIONS")
MANOEUVRE_BIAS_WALKS = _Choices("starfusion.fusion.config", "MANOEUVRE_BIAS_WALKS")


def _print_warning(message, category, filename, lineno, file=None, line=None):
    print(f"warning: {message}", file=sys.stderr)


def _log_args(p) -> None:
    """How a log's topics and frames are read (docs/flight_log.md, "Topics and frames of other recorders")."""
    g = p.add_argument_group("reading the log")
    g.add_argument("--topic", action="append", default=[], metavar="ROLE=TOPIC",
                   help="the topic serving a stream, e.g. imu=/mavros/imu/data_raw or image=/cam/image_raw/compressed "
                        "(repeatable; roles: imu, image, camera_info, exposure, tf_static, tf, gnss, baro, truth, ...)")
    g.add_argument("--topics", default=None, metavar="FILE", help="JSON or YAML mapping of role to topic (--topic wins)")
    g.add_argument("--body-frame", default=None,
                   help="tf frame of the vehicle body (default: the root of the tf tree holding the IMU and the camera)")
    g.add_argument("--body-axes", choices=("auto", "frd", "flu"), default="auto",
                   help="the body frame's axes; auto (default): FRD for 'body' and '*_frd' names, else FLU (REP 103)")


def _read_options(args) -> dict:
    """read_flight_log keywords from _log_args' options (absent on commands without them: the defaults)."""
    from starfusion.flightlog.topic_map import parse_topic_overrides

    return {"topics": parse_topic_overrides(getattr(args, "topic", None), getattr(args, "topics", None)),
            "body_frame": getattr(args, "body_frame", None), "body_axes": getattr(args, "body_axes", "auto")}


def _read_log(path: str, args=None):
    """read_flight_log, printing what the reader found (loss, damage, suspicious data) on stderr."""
    from starfusion.flightlog import read_flight_log
    from starfusion.flightlog.summary import data_loss_verdict
    from starfusion.flightlog.types import IssueKind

    log = read_flight_log(path, **(_read_options(args) if args is not None else {}))
    shown = [i for i in log.issues if i.kind != IssueKind.MISSING_TOPIC]  # the command says what it needs
    for issue in shown[:_MAX_ISSUE_LINES]:
        print(f"warning: {path}: {issue}", file=sys.stderr)
    if len(shown) > _MAX_ISSUE_LINES:
        print(f"warning: {path}: ... and {len(shown) - _MAX_ISSUE_LINES} more issues (starfusion log-info {path} "
              "lists them all)", file=sys.stderr)
    if shown:
        print(f"warning: {path}: {data_loss_verdict(log)}", file=sys.stderr)
    return log


def _status_with_losses(status: int, *logs: tuple[str, object]) -> int:
    """A command's exit status, raised to 1 if a log it read lost data (the output covers what could be read)."""
    lost = [path for path, log in logs if log.data_lost]
    if not lost:
        return status
    print(f"warning: data were lost reading {', '.join(lost)}: the output covers only what could be read "
          f"(exit status {EXIT_DATA_LOST})", file=sys.stderr)
    return max(status, EXIT_DATA_LOST)


def _interrupted(output, what: str) -> int:
    """Ctrl-C or SIGTERM: the partial output keeps what was written, under its ``.partial`` name."""
    output.seal()  # a rosbag2 folder gets its metadata.yaml when its MCAP was finished
    if output.partial.exists():
        print(f"interrupted: {output.partial} holds {what} (not renamed to {output.path}: incomplete)", file=sys.stderr)
    else:
        print("interrupted", file=sys.stderr)
    return EXIT_INTERRUPTED


class _Interrupted(KeyboardInterrupt):
    """An interrupt whose output has been reported (``main`` returns EXIT_INTERRUPTED)."""


class _Durable:
    """``with _Durable(path, inputs) as output``: the output is written at ``output.partial`` inside the
    block, committed when it ends, removed if it fails, kept (and said so) if it is interrupted
    (``starfusion.outputs``). An output path that is an input is refused at once."""

    def __init__(self, path: str, inputs: Sequence[str | None], what: str = "what was written", format: str = "mcap"):
        from starfusion.outputs import DurableOutput

        self.output = DurableOutput(path, inputs=inputs, format=format)
        self.what = what

    def __enter__(self):
        return self.output

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is None:
            self.output.commit()
        elif issubclass(exc_type, KeyboardInterrupt):
            _interrupted(self.output, self.what)
            raise _Interrupted from None
        else:
            self.output.discard()
        return False


def _add_zenith(sub) -> None:
    p = sub.add_parser(
        "zenith",
        help="astronomical latitude/longitude from the ICRS direction of the zenith",
        description="Reduce the ICRS (astrometric, J2000 axes) direction of the zenith at a UTC "
        "instant to astronomical latitude and longitude (east positive).",
    )
    p.add_argument("--ra-deg", type=float, required=True, help="right ascension of the zenith, degrees [0, 360)")
    p.add_argument("--dec-deg", type=float, required=True, help="declination of the zenith, degrees [-90, 90]")
    p.add_argument("--time", required=True, help="UTC instant with a zone, e.g. 2018-07-10T18:21:13Z")
    p.add_argument("--method", choices=METHODS, default="rigorous",
                   help="rigorous (ERFA, default) or usno (the paper's method, for comparison)")
    p.add_argument("--sigma-arcsec", type=float, default=None, help="1-sigma of the zenith direction per axis")
    p.add_argument("--time-sigma-s", type=float, default=None, help="1-sigma of the time stamp, seconds")
    p.add_argument("--height-m", type=float, default=0.0, help="height above the ellipsoid (diurnal aberration)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_cmd_zenith)


def _cmd_zenith(args) -> int:
    from starfusion.reduction import site_from_icrs_zenith
    from starfusion.timeutil import format_utc_ns, parse_utc_ns

    t_ns = parse_utc_ns(args.time)
    pos = site_from_icrs_zenith(
        args.ra_deg, args.dec_deg, t_ns, method=args.method, sigma_arcsec=args.sigma_arcsec,
        time_sigma_s=args.time_sigma_s, height_m=args.height_m,
    )
    out = pos.to_dict()
    out.update(ra_deg=args.ra_deg, dec_deg=args.dec_deg, time_utc=format_utc_ns(t_ns))
    if args.json:
        print(json.dumps(out))
    else:
        print(f"latitude  {out['latitude_deg']:+.7f} deg (astronomical)   1-sigma {out['sigma_north_m']:.1f} m north")
        print(f"longitude {out['longitude_deg']:+.7f} deg (east positive) 1-sigma {out['sigma_east_m']:.1f} m east")
        print(f"method {out['method']}; UT1-UTC {out['dut1_s']:+.4f} s +- {out['dut1_sigma_s']:.4f} s ({out['eop_source']})")
    return 0


def _floats(text: str, n: tuple[int, ...], what: str) -> tuple[float, ...]:
    from starfusion.errors import InputError

    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        vals = ()
    if len(vals) not in n:
        raise InputError(f"{what} {text!r}: pass {' or '.join(map(str, n))} comma-separated numbers")
    return vals


def _add_output_option(p, what: str) -> None:
    p.add_argument("-o", "--output", required=True, help=what)


def _add_output_format_options(p, *, odometry: bool = False) -> None:
    p.add_argument("--format", choices=OUTPUT_FORMATS, default="mcap",
                   help="mcap (default): OUT is one MCAP file; ros2: OUT is a rosbag2 folder (OUT/OUT_0.mcap and "
                        "metadata.yaml) that ros2 bag reads")
    if odometry:
        p.add_argument("--map-frame", default="map",
                       help="name of the ENU tangent frame the nav_msgs/Odometry poses are in (default map; "
                            "earth -> map on /tf_static)")
        p.add_argument("--map-origin", default=None, metavar="LAT,LON,H",
                       help="origin of the map frame: geodetic deg, deg, ellipsoidal m (default: the first estimated position)")


def _map_options(args) -> dict:
    origin = None if args.map_origin is None else _floats(args.map_origin, (3,), "--map-origin")
    return {"map_frame": args.map_frame, "map_origin": origin}


def _add_solver_option(p) -> None:
    p.add_argument("--solver", choices=SOLVERS, default="tetra3rs",
                   help="plate solver: tetra3rs (default) or astrometry (astrometry.net, tools/install_astrometry.sh)")


def _add_fix(sub) -> None:
    p = sub.add_parser(
        "fix",
        help="latitude/longitude from a night-sky image (or a CSV manifest of images)",
        description="Zenith fix: detect stars, plate-solve, reduce the zenith to astronomical latitude and "
        "longitude with a covariance. Exit status 0 = every frame fixed, 1 = a frame was refused, 2 = bad input.",
    )
    p.add_argument("image", nargs="?", help="FITS, PNG or TIFF frame")
    p.add_argument("--manifest", help="CSV with columns image,utc,focal_px[,cx,cy,up_x,up_y,up_z,"
                   "rate_x_deg_s,rate_y_deg_s,rate_z_deg_s,exposure_s]; one JSON line per row")
    p.add_argument("--time", help="mid-exposure UTC with a zone, e.g. 2018-07-10T18:21:13.25Z")
    p.add_argument("--focal-px", type=float, help="focal length in pixels (focal_mm / pixel_mm)")
    p.add_argument("--cx-px", type=float, default=None, help="principal point column, px (default image centre)")
    p.add_argument("--cy-px", type=float, default=None, help="principal point row, px (default image centre)")
    p.add_argument("--dist", default=None, help="OpenCV distortion k1,k2,p1,p2[,k3]")
    p.add_argument("--camera", default=None, help="camera JSON file (see docs/conventions.md); replaces the flags above")
    p.add_argument("--up", default="0,0,1", help="zenith direction in the camera frame (default 0,0,1: level, looking up)")
    p.add_argument("--sigma-up-arcsec", type=float, default=0.0, help="1-sigma of the vertical per axis (default 0)")
    p.add_argument("--time-sigma-s", type=float, default=0.001, help="1-sigma of the time stamp (default 0.001 s)")
    p.add_argument("--rate-deg-s", default=None,
                   help="the camera's rotation rate during the exposure, X,Y,Z deg/s in the camera frame (a gyro's, "
                        "inertial): stars smeared into trails are found and measured at mid-exposure; needs --exposure-s")
    p.add_argument("--exposure-s", type=float, default=None,
                   help="exposure time, s: with --rate-deg-s; alone, the rate is measured from the trails "
                        "(a frame of round stars is fixed as still)")
    p.add_argument("--height-m", type=float, default=0.0, help="height above the ellipsoid")
    p.add_argument("--pressure-hpa", type=float, default=None,
                   help="air pressure for refraction of the stars (default standard at --height-m; 0 = none)")
    p.add_argument("--temperature-c", type=float, default=10.0, help="air temperature, deg C (default 10)")
    _add_solver_option(p)
    p.add_argument("--json", action="store_true", help="print JSON (always on with --manifest)")
    p.set_defaults(func=_cmd_fix)


def _fix_options(args):
    from starfusion.fix import Atmosphere, FixOptions

    if args.pressure_hpa is None:
        atm = Atmosphere.standard_at_height(args.height_m)
        atm = Atmosphere(pressure_hpa=atm.pressure_hpa, temperature_C=args.temperature_c)
    else:
        atm = Atmosphere(pressure_hpa=args.pressure_hpa, temperature_C=args.temperature_c)
    return FixOptions(time_sigma_s=args.time_sigma_s, atmosphere=atm)


def _camera_for(image_path: str, focal_px, cx, cy, dist, camera_file):
    from starfusion.camera import CameraModel
    from starfusion.errors import InputError
    from starfusion.imageio import read_image

    loaded = read_image(image_path)
    if camera_file:
        return loaded, CameraModel.from_file(camera_file)
    if focal_px is None:
        raise InputError("no focal length: pass --focal-px F (pixels) or --camera FILE.json")
    return loaded, CameraModel.from_focal(loaded.width_px, loaded.height_px, focal_px, cx, cy, dist or (0.0,) * 5)


def _motion(rate_text: str | None, exposure_s: float | None, *, image_rate: bool = False):
    """--rate-deg-s X,Y,Z and --exposure-s as a CameraMotion (None without a rate; with image_rate an
    exposure alone is allowed: the rate is then measured from the trails)."""
    from starfusion.errors import InputError
    from starfusion.smear import CameraMotion

    if rate_text is None:
        if exposure_s is not None and not image_rate:
            raise InputError("--exposure-s is used with --rate-deg-s: pass the camera's rate too (or leave both out)")
        if exposure_s is not None and not (math.isfinite(exposure_s) and 0.0 < exposure_s <= 60.0):
            raise InputError(f"--exposure-s {exposure_s!r}: pass the exposure time in seconds (0 < t <= 60)")
        return None
    if exposure_s is None:
        raise InputError("--rate-deg-s needs the exposure time: pass --exposure-s SECONDS")
    return CameraMotion(tuple(math.radians(v) for v in _floats(rate_text, (3,), "--rate-deg-s")), exposure_s)


def _fix_one(image_path, t_text, focal_px, cx, cy, up_text, dist, args, motion=None, exposure_s=None):
    from starfusion.fix import default_solver, zenith_fix
    from starfusion.timeutil import parse_utc_ns

    import time as _time

    t0 = _time.perf_counter()
    t_ns = parse_utc_ns(t_text)
    up = _floats(up_text, (3,), "--up")
    loaded, cam = _camera_for(image_path, focal_px, cx, cy, dist, args.camera)
    fix = zenith_fix(
        loaded, t_ns, cam, up_cam=up,
        sigma_up_arcsec=args.sigma_up_arcsec, height_m=args.height_m, solver=default_solver(args.solver),
        options=_fix_options(args), motion=motion, exposure_s=exposure_s if motion is None else None,
    )
    out = fix.to_dict()
    out["solve_time_ms"] = (_time.perf_counter() - t0) * 1e3  # from the file, decode included
    return out


def _cmd_fix(args) -> int:
    from starfusion.errors import InputError

    if args.manifest:
        if args.image:
            raise InputError("pass either IMAGE or --manifest FILE.csv, not both")
        return _cmd_fix_manifest(args)
    if not args.image or not args.time:
        raise InputError("pass IMAGE --time UTC --focal-px F (or --manifest FILE.csv)")
    dist = _floats(args.dist, (4, 5), "--dist") if args.dist else None
    motion = _motion(args.rate_deg_s, args.exposure_s, image_rate=True)
    out = {"image": args.image,
           **_fix_one(args.image, args.time, args.focal_px, args.cx_px, args.cy_px, args.up, dist, args, motion,
                      args.exposure_s)}
    if args.json:
        print(json.dumps(out))
    elif out["status"] == "ok":
        print(f"latitude  {out['latitude_deg']:+.7f} deg (astronomical)   1-sigma {out['sigma_north_m']:.1f} m north")
        print(f"longitude {out['longitude_deg']:+.7f} deg (east positive) 1-sigma {out['sigma_east_m']:.1f} m east")
        print(f"{out['stars_matched']} of {out['stars_detected']} stars matched ({out['solver']}), "
              f"fit {out['plate_rmse_arcsec']:.2f}\" RMS, {out['solve_time_ms']:.0f} ms")
        if out.get("rate_source") == "image":
            print("camera rate from the trails (deg/s, camera frame, up to its sign): "
                  + ",".join(f"{v:+.4f}" for v in out["rate_cam_deg_s"]))
    else:
        print(f"refused: {out['reason']}")
    return 0 if out["status"] == "ok" else 1


def _read_manifest(path_text: str, required: tuple[str, ...]):
    """CSV manifest -> (folder the image paths are relative to, rows as dicts)."""
    import csv

    from starfusion.errors import InputError

    path = Path(path_text)
    try:
        # utf-8-sig: spreadsheet programs start their CSV with a byte-order mark
        with path.open(newline="", encoding="utf-8-sig") as f:
            rows = list(csv.DictReader(f))
    except OSError as exc:
        raise InputError(f"manifest {path}: cannot read it ({exc.strerror})") from exc
    except (UnicodeDecodeError, csv.Error) as exc:
        raise InputError(f"manifest {path}: not a UTF-8 CSV file ({exc}); save it as CSV (UTF-8)") from exc
    if not rows:
        raise InputError(f"manifest {path}: no rows; columns are {','.join(required)} plus optional ones")
    missing = [c for c in required if c not in rows[0]]
    if missing:
        raise InputError(f"manifest {path}: missing column(s) {', '.join(missing)}; need {','.join(required)}")
    return path.parent, rows


def _row_image_path(folder, row) -> tuple[str, str]:
    image = (row.get("image") or "").strip()
    return image, str(Path(image) if Path(image).is_absolute() else folder / image)


def _row_float(row, name: str) -> float | None:
    from starfusion.errors import InputError

    v = (row.get(name) or "").strip()
    if not v:
        return None
    try:
        x = float(v)
    except ValueError:
        raise InputError(f"column {name} is {v!r}, not a number: pass a number (or leave it empty)") from None
    if not math.isfinite(x):
        raise InputError(f"column {name} is {v!r}: pass a finite number (or leave it empty)")
    return x


MANIFEST_COLUMNS = ("image", "utc", "focal_px")
MANIFEST_OUTPUT = ("status", "reason", "latitude_deg", "longitude_deg", "sigma_north_m", "sigma_east_m",
                   "stars_detected", "stars_matched", "solve_time_ms")


def _cmd_fix_manifest(args) -> int:
    from starfusion.errors import StarfusionError

    folder, rows = _read_manifest(args.manifest, MANIFEST_COLUMNS)
    worst = 0
    for i, row in enumerate(rows, start=2):
        image, image_path = _row_image_path(folder, row)
        try:
            up = [_row_float(row, k) for k in ("up_x", "up_y", "up_z")]
            up_text = args.up if all(v is None for v in up) else ",".join(str(v) for v in up)
            rate = [_row_float(row, k) for k in ("rate_x_deg_s", "rate_y_deg_s", "rate_z_deg_s")]
            rate_text = args.rate_deg_s if all(v is None for v in rate) else ",".join(str(v) for v in rate)
            exposure = args.exposure_s if _row_float(row, "exposure_s") is None else _row_float(row, "exposure_s")
            motion = _motion(rate_text, exposure, image_rate=True)
            out = _fix_one(image_path, (row.get("utc") or "").strip(), _row_float(row, "focal_px"), _row_float(row, "cx"),
                           _row_float(row, "cy"), up_text, None, args, motion, exposure)
        except (StarfusionError, ValueError) as exc:
            out = {"status": "refused", "reason": f"manifest line {i}: {exc}"}
        record = {"image": image, **{k: None for k in MANIFEST_OUTPUT}, **out}
        print(json.dumps(record), flush=True)
        worst = max(worst, 0 if record["status"] == "ok" else 1)
    return worst


def _add_calibrate(sub) -> None:
    p = sub.add_parser(
        "calibrate",
        help="refine focal length, distortion and principal point from several solved frames",
        description="Joint fit of one camera model to several frames (a CSV manifest with columns "
        "image,utc and optionally up_x,up_y,up_z, and for frames taken while the camera turns "
        "rate_x_deg_s,rate_y_deg_s,rate_z_deg_s,exposure_s). Frames at different attitudes separate focal length "
        "from distortion; turning frames give the rolling shutter's line time (--fit ...,line_time).",
    )
    p.add_argument("--manifest", required=True,
                   help="CSV with columns image,utc[,up_x,up_y,up_z][,rate_x_deg_s,rate_y_deg_s,rate_z_deg_s,exposure_s]")
    p.add_argument("--focal-px", type=float, default=None, help="starting focal length in pixels")
    p.add_argument("--camera", default=None, help="starting camera JSON file (instead of --focal-px)")
    p.add_argument("--fit", default="focal,k1,pp",
                   help="terms to fit: focal,k1,k2,pp,line_time (default focal,k1,pp; line_time needs turning frames)")
    _add_output_option(p, "camera JSON file to write")
    _add_solver_option(p)
    p.set_defaults(func=_cmd_calibrate)


def _cmd_calibrate(args) -> int:
    from starfusion.calibrate import CalibrationFrame, calibrate_camera
    from starfusion.errors import InputError
    from starfusion.fix import FixOptions, default_solver, measure_stars
    from starfusion.timeutil import parse_utc_ns

    terms = {"focal": ("focal_scale",), "k1": ("k1",), "k2": ("k2",), "pp": ("cx_px", "cy_px"),
             "line_time": ("line_time_s",)}
    fit = []
    for t in args.fit.split(","):
        if t.strip() not in terms:
            raise InputError(f"--fit term {t!r} is unknown: pass a comma list of focal,k1,k2,pp,line_time")
        fit.extend(terms[t.strip()])
    folder, rows = _read_manifest(args.manifest, ("image", "utc"))
    output = _Durable(args.output, [args.manifest, args.camera, *(_row_image_path(folder, r)[1] for r in rows)])
    frames, camera = [], None
    for i, row in enumerate(rows, start=2):
        image, image_path = _row_image_path(folder, row)
        loaded, cam = _camera_for(image_path, args.focal_px, None, None, None, args.camera)
        if camera is not None and (cam.width_px, cam.height_px) != (camera.width_px, camera.height_px):
            raise InputError(f"manifest line {i}: {image} is {cam.width_px}x{cam.height_px}, the others are not")
        camera = cam
        up = tuple(_row_float(row, k) if _row_float(row, k) is not None else d for k, d in (("up_x", 0.0), ("up_y", 0.0), ("up_z", 1.0)))
        rate = [_row_float(row, k) for k in ("rate_x_deg_s", "rate_y_deg_s", "rate_z_deg_s")]
        try:
            motion = _motion(None if all(v is None for v in rate) else ",".join(str(v) for v in rate),
                             _row_float(row, "exposure_s"))
        except InputError as exc:
            raise InputError(f"manifest line {i}: {exc}") from None
        # the fix's own measurement (trails with a rate), left where the rows saw the stars
        measured = measure_stars(loaded, camera, motion, FixOptions(), at_stamp=False)
        frames.append(CalibrationFrame(measured.stars, parse_utc_ns(row["utc"].strip()), up, measured.motion))
    cal = calibrate_camera(frames, camera, default_solver(args.solver), fit=tuple(fit))
    with output as out:
        out.partial.write_text(json.dumps(cal.camera.to_dict(), indent=2) + "\n")
    c = cal.camera
    print(f"{cal.frames_used} frames, {cal.stars_used} stars; residual {cal.rms_before_arcsec:.2f}\" -> {cal.rms_after_arcsec:.2f}\" RMS")
    print(f"fx = fy = {c.fx_px:.3f} px, cx = {c.cx_px:.2f}, cy = {c.cy_px:.2f}, k1 = {c.dist_coeffs[0]:+.5f}, k2 = {c.dist_coeffs[1]:+.5f}, "
          f"line time {c.line_time_s * 1e6:.3f} us (readout {c.readout_time_s * 1e3:.2f} ms)")
    print("1-sigma: " + ", ".join(f"line_time {v * 1e6:.3g} us" if k == "line_time_s" else f"{k} {v:.3g}"
                                  for k, v in cal.sigma.items()))
    for r in cal.frames_refused:
        print(f"refused {r}")
    print(f"wrote {args.output}")
    return 0


def _add_solver_db(sub) -> None:
    p = sub.add_parser(
        "solver-db",
        help="build (or rebuild) the tetra3rs star-pattern database from the bundled Gaia catalogue",
        description="The tetra3rs solver builds its database on first use; this command builds it ahead "
        "of time (e.g. before a flight) or rebuilds it with --force.",
    )
    p.add_argument("--fov-min-deg", type=float, default=10.0, help="smallest horizontal field of view (default 10)")
    p.add_argument("--fov-max-deg", type=float, default=40.0, help="largest horizontal field of view (default 40)")
    p.add_argument("--epoch-jyear", type=float, default=None, help="epoch of the star positions (default: this year)")
    p.add_argument("-o", "--output", default=None, help="database file (default: the cache the solver uses)")
    p.add_argument("--force", action="store_true", help="rebuild even if the file exists")
    p.set_defaults(func=_cmd_solver_db)


def _cmd_solver_db(args) -> int:
    import datetime as dt

    from starfusion.catalog import load_catalog
    from starfusion.solvers.tetra3 import build_tetra3_database, database_epoch_jyear, default_database_path

    epoch = args.epoch_jyear
    if epoch is None:
        now = dt.datetime.now(dt.timezone.utc)  # only picks the default epoch, never a measurement time
        epoch = now.year + (now.timetuple().tm_yday - 0.5) / 365.25
    db_epoch = database_epoch_jyear(epoch, load_catalog())
    path = args.output or default_database_path(args.fov_min_deg, args.fov_max_deg, db_epoch, None)
    info = build_tetra3_database(args.fov_min_deg, args.fov_max_deg, db_epoch, path, force=args.force)
    print(f"{info.path}: {info.num_stars} stars to mag {info.star_max_magnitude:.2f}, {info.num_patterns} patterns, "
          f"{info.size_bytes / 1e6:.1f} MB, epoch {db_epoch:.1f}")
    return 0


def _add_simulate(sub) -> None:
    p = sub.add_parser(
        "simulate",
        help="write a simulated flight (IMU, star-camera frames, GNSS truth) as an MCAP flight log",
        description="Simulate a flight on the rotating WGS84 Earth with ground truth and write it as MCAP "
        "with ROS 2 messages (docs/flight_log.md). Deterministic for a seed.",
    )
    _add_output_option(p, "MCAP flight log to write")
    p.add_argument("--config", default=None, help="JSON manifest (e.g. datasets/sample_flight.json); replaces the flags below")
    p.add_argument("--profile", choices=PROFILES, default="fixed_wing")
    p.add_argument("--duration-s", type=float, default=600.0)
    p.add_argument("--start", default="2025-11-24T20:00:00Z", help="UTC start with a zone")
    p.add_argument("--lat-deg", type=float, default=47.0, help="start latitude (geodetic)")
    p.add_argument("--lon-deg", type=float, default=8.0, help="start longitude")
    p.add_argument("--heading-deg", type=float, default=0.0)
    p.add_argument("--imu-grade", choices=SIM_IMU_GRADES, default="tactical",
                   help="the IMU's datasheet class (docs/sensors.md); ideal: no errors")
    p.add_argument("--imu-rate-hz", type=float, default=100.0)
    p.add_argument("--frame-rate-hz", type=float, default=1.0, help="0 = no frames")
    p.add_argument("--exposure-s", type=float, default=0.5)
    p.add_argument("--binning", type=int, choices=BINNINGS, default=1, help="2 = 2x2 binned frames (1548x1040)")
    p.add_argument("--readout-ms", type=float, default=16.0,
                   help="rolling shutter: rows read over this time, first to last (ASI178MM ~16 ms); 0 = global shutter")
    p.add_argument("--frame-format", choices=FRAME_FORMATS, default="raw", help="sensor_msgs/Image or CompressedImage png")
    p.add_argument("--cloud-gap", action="append", default=[], metavar="START_S:DURATION_S",
                   help="overcast window (repeatable)")
    p.add_argument("--clock-offset-s", type=float, default=0.0, help="error of the frame time stamps")
    p.add_argument("--frame-jitter-s", type=float, default=0.001)
    p.add_argument("--deflection-arcsec", default="0,0", help="deflection of the vertical xi(north),eta(east)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--airframe-seed", type=int, default=None,
                   help="draw the camera mount and the IMU's scale factors and axis misalignments from this seed "
                        "instead: flights of one airframe (docs/sensors.md)")
    p.add_argument("--turbulence", choices=("calm", "light", "moderate", "severe"), default="calm",
                   help="Dryden turbulence (MIL-HDBK-1797) for the height and airspeed, and the vehicle's response "
                        "(small_drone, fixed_wing)")
    p.add_argument("--turbulence-m-s2", type=float, default=0.0,
                   help="instead: sinusoid gusts, RMS acceleration along, across and up, each (m/s^2; periods 2-30 s)")
    p.add_argument("--workers", type=int, default=2, help="frame-rendering processes")
    p.add_argument("--baro-rate-hz", type=float, default=10.0, help="barometer (/baro) rate; 0 = no barometer")
    p.add_argument("--baro-noise-pa", type=float, default=3.0, help="barometer white noise, 1-sigma per sample (Pa)")
    p.add_argument("--baro-offset-sigma-m", type=float, default=30.0,
                   help="1-sigma of the per-flight barometric height offset (weather/QNH), m")
    p.add_argument("--baro-drift-m-per-h", type=float, default=5.0,
                   help="random-walk drift of that offset, m per sqrt(hour)")
    p.set_defaults(func=_cmd_simulate)


def _cmd_simulate(args) -> int:
    from starfusion.errors import InputError
    from starfusion.sim.simulate import SimulationConfig, config_from_json
    from starfusion.timeutil import parse_utc_ns

    if args.config:
        return _simulate_to(config_from_json(args.config), args.output, inputs=[args.config])
    gaps = []
    for g in args.cloud_gap:
        vals = _floats(g.replace(":", ","), (2,), "--cloud-gap")
        gaps.append((vals[0], vals[1]))
    xi, eta = _floats(args.deflection_arcsec, (2,), "--deflection-arcsec")
    if args.duration_s > 24 * 3600:
        raise InputError("--duration-s: pass at most 86400 s")
    cfg = SimulationConfig(
        profile=args.profile, duration_s=args.duration_s, start_utc_ns=parse_utc_ns(args.start),
        start_latitude_deg=args.lat_deg, start_longitude_deg=args.lon_deg, start_heading_deg=args.heading_deg,
        imu_grade=args.imu_grade, imu_rate_hz=args.imu_rate_hz, frame_rate_hz=args.frame_rate_hz,
        exposure_s=args.exposure_s, binning=args.binning, readout_time_s=args.readout_ms / 1e3, frame_format=args.frame_format, cloud_gaps=tuple(gaps),
        clock_offset_s=args.clock_offset_s, frame_jitter_s=args.frame_jitter_s, deflection_xi_arcsec=xi,
        deflection_eta_arcsec=eta, seed=args.seed, workers=args.workers, turbulence_m_s2=args.turbulence_m_s2,
        turbulence=args.turbulence, baro_rate_hz=args.baro_rate_hz, baro_noise_pa=args.baro_noise_pa,
        baro_offset_sigma_m=args.baro_offset_sigma_m, baro_drift_m_per_h=args.baro_drift_m_per_h,
        airframe_seed=args.airframe_seed,
    )
    return _simulate_to(cfg, args.output)


def _simulate_to(cfg, path: str, inputs: Sequence[str] = ()) -> int:
    from starfusion.sim.simulate import simulate_flight

    with _Durable(path, inputs, "the flight simulated so far (a readable log)") as output:
        s = simulate_flight(cfg, output.partial)
    print(f"wrote {path}: {s.duration_s:.0f} s, {s.frames} frames, {s.imu_samples} IMU samples, "
          f"{s.gnss_samples} GNSS fixes, {s.file_size_bytes / 1e6:.1f} MB in {s.wall_time_s:.1f} s "
          f"({s.real_time_factor:.1f}x real time)")
    return 0


def _add_fix_log(sub) -> None:
    p = sub.add_parser(
        "fix-log",
        help="zenith fix of every frame of a flight log, written to an MCAP (the single-frame baseline)",
        description="Fix every star-camera frame of FLIGHT.mcap with the vertical from the accelerometer alone "
        "(or, for simulated logs, the truth) and write /starfusion/zenith_fix to OUT.mcap. Exit status 1 if "
        "no frame could be fixed.",
    )
    p.add_argument("log", help="MCAP flight log with /imu, /star_camera/image, camera_info and /tf_static")
    _add_output_option(p, "MCAP file for the fixes (a rosbag2 folder with --format ros2)")
    p.add_argument("--vertical", choices=VERTICALS, default="accelerometer",
                   help="accelerometer (default: the specific force over the exposure) or truth (simulated logs)")
    p.add_argument("--sigma-up-arcsec", type=float, default=None,
                   help="1-sigma of the vertical (default 206\" = 1 mg for the accelerometer, 0 for truth)")
    p.add_argument("--json", action="store_true", help="one JSON line per frame on stdout")
    _add_output_format_options(p)
    _log_args(p)
    p.set_defaults(func=_cmd_fix_log)


def _cmd_fix_log(args) -> int:
    from starfusion.flightlog.writer import FlightLogWriter
    from starfusion.logfix import FIX_LOG_METADATA, UNKNOWN_ALTITUDE_VARIANCE_M2, fix_flight_log, vertical_sigma_arcsec

    output = _Durable(args.output, [args.log], "the fixes made so far", args.format)  # refuses an input as output now
    log = _read_log(args.log, args)

    def write(f) -> None:
        if args.json:
            print(json.dumps(f.to_dict()), flush=True)
        if f.ok:
            c = f.covariance_ne_m2
            cov_enu = [[c[1, 1], c[1, 0], 0.0], [c[0, 1], c[0, 0], 0.0], [0.0, 0.0, UNKNOWN_ALTITUDE_VARIANCE_M2]]
            out.write_fix(f.t_utc_ns, f.latitude_deg, f.longitude_deg, float("nan"), cov_enu)

    sigma_up = vertical_sigma_arcsec(args.vertical, args.sigma_up_arcsec)
    with output as target, FlightLogWriter(target.prepare(), metadata={"source_log": str(args.log), "vertical": args.vertical,
                                                                     "sigma_up_arcsec": sigma_up}) as out:
        out.write_source_metadata(args.log, log)
        result = fix_flight_log(log, vertical=args.vertical, sigma_up_arcsec=sigma_up, on_fix=write)
        out.write_metadata(FIX_LOG_METADATA, {"status": "complete", "frames": str(len(result.fixes)),
                                              "fixed": str(result.solved)})
    refused = [f for f in result.fixes if not f.ok]
    lost = "; the log lost data, so frames in its damaged part are not counted" if log.data_lost else ""
    print(f"{result.solved} of {len(result.fixes)} frames fixed (vertical: {result.vertical}, "
          f"{result.sigma_up_arcsec:g}\" 1-sigma){lost}; wrote {args.output}", file=sys.stderr if args.json else sys.stdout)
    for f in refused[:10]:
        print(f"refused frame at {f.t_utc_ns}: {f.reason}", file=sys.stderr)
    return _status_with_losses(0 if result.solved else 1, (args.log, log))


def _fusion_args(p) -> None:
    p.add_argument("log", help="MCAP flight log with /imu, /star_camera/image, camera_info, /tf_static (and /baro)")
    _add_output_option(p, "MCAP file for /starfusion/trajectory and odometry (a rosbag2 folder with --format ros2)")
    p.add_argument("--imu-grade", choices=IMU_GRADES, default="tactical",
                   help="the IMU's datasheet class (docs/sensors.md): sets the preintegration noise and bias priors")
    p.add_argument("--coupling", choices=COUPLINGS, default="tight",
                   help="tight: plate attitudes and zenith fixes as factors; loose: zenith fixes only")
    p.add_argument("--vehicle-accel-sigma-m-s2", type=float, default=0.005,
                   help="1-sigma (m/s^2) of vehicle acceleration the fix's correction does not model (turbulence, "
                        "speed changes): the start; the fixes' residuals estimate it unless --no-estimate-vehicle-accel")
    p.add_argument("--estimate-vehicle-accel", action=argparse.BooleanOptionalAction, default=True,
                   help="estimate that sigma from the fixes' residuals, online and when smoothing (default: on)")
    p.add_argument("--keyframe-interval-s", type=float, default=1.0, help="state spacing across frame gaps")
    p.add_argument("--bias-model", choices=BIAS_MODELS, default="random_walk",
                   help="IMU bias in-run: random walk (default), or Gauss-Markov about an estimated turn-on bias "
                        "(docs/benchmarks.md measures both)")
    p.add_argument("--manoeuvre-bias-walk", choices=MANOEUVRE_BIAS_WALKS, default="auto",
                   help="widen the accelerometer bias walk where the specific force changes (its scale factor "
                        "steps the bias): online, both (the smoother too), off; auto (default): online for "
                        "consumer MEMS, off for tactical and better (docs/fusion.md)")
    p.add_argument("--start-from-gnss", action="store_true",
                   help="start from /gps/fix at the first frame (GNSS lost after that); default: unknown start")
    p.add_argument("--gyro-calibration", choices=GYRO_CALIBRATIONS, default="auto",
                   help="estimate the gyro's scale factor and axis error from plate-to-plate rotations; "
                        "auto (default): on for consumer MEMS, off for tactical and better (docs/fusion.md)")
    p.add_argument("--star-flow", action=argparse.BooleanOptionalAction, default=True,
                   help="the camera's rotation between consecutive frames from the stars they share (default: on)")
    p.add_argument("--star-trails", action=argparse.BooleanOptionalAction, default=True,
                   help="the camera's rate during each exposure from its stars' smear (default: on)")
    p.add_argument("--calibration", default=None, metavar="CAL.json",
                   help="start from the calibration an earlier flight of this airframe saved (smooth "
                        "--save-calibration): camera mount, the accelerometer bias's repeatable part, gyro scale and "
                        "axis errors, line time (docs/fusion.md, 'Calibration carried between flights')")
    p.add_argument("--progress", action="store_true", help="progress on stderr")
    _add_output_format_options(p, odometry=True)
    _log_args(p)


def _fusion_config(args, **kw):
    from starfusion.fusion import FusionConfig

    return FusionConfig(imu_grade=args.imu_grade, coupling=args.coupling,
                        vehicle_accel_sigma_m_s2=args.vehicle_accel_sigma_m_s2,
                        estimate_vehicle_accel=args.estimate_vehicle_accel,
                        keyframe_interval_s=args.keyframe_interval_s, bias_model=args.bias_model,
                        gyro_calibration=args.gyro_calibration, use_star_flow=args.star_flow,
                        use_star_trails=args.star_trails, manoeuvre_bias_walk=args.manoeuvre_bias_walk,
                        calibration=_calibration_arg(args), **kw)


def _calibration_arg(args):
    from starfusion.fusion.calibration import read_calibration

    return read_calibration(args.calibration) if getattr(args, "calibration", None) else None


def _save_calibration(args, result, log, saved) -> str:
    """--save-calibration: the smoothed flight's calibration, with its source, the log's line time and --airframe."""
    from dataclasses import replace

    from starfusion.errors import InputError
    from starfusion.fusion.calibration import write_prepared

    if result.calibration is None:
        saved.discard()
        raise InputError("--save-calibration: the smoother gave no calibration (see the warnings); nothing was saved")
    line_time = float(log.camera_info.line_time_s)  # the log's; a carried one where the log has none
    if line_time == 0.0 and result.calibration.line_time_s is not None:
        line_time = result.calibration.line_time_s
    cal = replace(result.calibration, source=str(args.log), line_time_s=line_time,
                  airframe=args.airframe if args.airframe is not None else result.calibration.airframe)
    return f"; wrote {write_prepared(saved, cal)}"


def _run_fusion_cmd(args, *, smooth: bool, estimators: tuple[str, ...], **kw) -> int:
    from starfusion.fusion.flightlog_fusion import FusionOutput, fuse_flight_log, fusion_summary
    from starfusion.outputs import DurableOutput

    cfg = _fusion_config(args, **kw)
    output = DurableOutput(args.output, inputs=[args.log, getattr(args, "calibration", None)], format=args.format)
    saved = None if getattr(args, "save_calibration", None) is None else DurableOutput(
        args.save_calibration, inputs=[args.log, args.calibration, args.output], option="--save-calibration")
    map_options = _map_options(args)
    log = _read_log(args.log, args)
    progress = (lambda m: print(m, file=sys.stderr, flush=True)) if args.progress else None
    target = output.prepare()
    try:
        out = FusionOutput(target, source=args.log, config=cfg, estimators=estimators, source_log=log, **map_options)
    except BaseException:
        output.discard()
        raise
    try:
        result, fixes = fuse_flight_log(log, cfg, smooth=smooth, start_from_gnss=args.start_from_gnss, progress=progress,
                                        on_state=out.online_state)
        out.finish(result)
    except KeyboardInterrupt:
        out.close("interrupted")
        return _interrupted(output, f"the {out.written.get('online', 0)} online states estimated so far")
    except BaseException:
        out.close("failed")
        if not any(out.written.values()):  # refused before the first state (e.g. no frames): leave no file
            output.discard()
        else:
            print(f"{output.partial} holds the {out.written.get('online', 0)} online states estimated before the failure",
                  file=sys.stderr)
        raise
    output.commit()
    wrote_cal = _save_calibration(args, result, log, saved) if saved is not None else ""
    refused = [f for f in fixes if f is not None and not f.ok]
    rows = ", ".join(f"{n} {name}" for name, n in out.written.items())
    print(f"wrote {args.output}: {rows} states; {fusion_summary(result)}; {len(refused)} frames refused{wrote_cal}")
    return _status_with_losses(0, (args.log, log))


def _add_smooth(sub) -> None:
    p = sub.add_parser(
        "smooth",
        help="batch-smooth a recorded flight (stars + IMU + baro on a GTSAM graph), trajectory to MCAP",
        description="Runs the incremental estimator over FLIGHT.mcap in time order, then re-optimises the whole "
        "graph (Gauss-Newton, QR) and writes /starfusion/trajectory: the smoothed channel with marginal "
        "covariances, and the online channel from the same run.",
    )
    _fusion_args(p)
    p.add_argument("--save-calibration", default=None, metavar="CAL.json",
                   help="write what this flight calibrated that outlives it (camera mount, accelerometer bias's "
                        "repeatable part, gyro scale/axis errors, line time; each with its sigma) for the next "
                        "flight's --calibration")
    p.add_argument("--airframe", default=None, help="the airframe's name in the saved calibration")
    p.set_defaults(func=lambda a: _run_fusion_cmd(a, smooth=True, estimators=("online", "smoothed")))


def _add_run(sub) -> None:
    p = sub.add_parser(
        "run",
        help="online (iSAM2) estimate of a recorded flight, as if live; trajectory to MCAP",
        description="Processes FLIGHT.mcap in time order with iSAM2 (or a fixed-lag smoother with --fixed-lag-s) "
        "and writes the online estimate at each keyframe to /starfusion/trajectory (channel 'online').",
    )
    _fusion_args(p)
    p.add_argument("--fixed-lag-s", type=float, default=0.0, help="> 0: fixed-lag smoother of that many seconds")
    p.set_defaults(func=lambda a: _run_fusion_cmd(a, smooth=False, estimators=("online",), fixed_lag_s=a.fixed_lag_s))


def _add_evaluate(sub) -> None:
    p = sub.add_parser(
        "evaluate",
        help="compare starfusion's fixes / trajectory in OUT.mcap with the GNSS truth of a flight log",
        description="Associates each estimate with the GNSS truth (interpolated, within --max-diff-s of a truth "
        "sample) and prints horizontal and vertical error statistics and the mean NEES.",
    )
    p.add_argument("output_log", help="MCAP with /starfusion/zenith_fix and/or /starfusion/trajectory")
    p.add_argument("--truth", required=True, help="flight log with /gps/fix")
    p.add_argument("--max-diff-s", type=float, default=0.2, help="largest time to the nearest truth sample")
    p.add_argument("--plot-dir", default=None, help="write error-versus-time and track PNGs here")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    _log_args(p)
    p.set_defaults(func=_cmd_evaluate)


def _cmd_evaluate(args) -> int:
    from starfusion.errors import InputError
    from starfusion.evaluate import evaluate_track, plot_evaluation

    est_log = _read_log(args.output_log, args)
    truth_log = _read_log(args.truth, args)
    truth = truth_log.gnss
    streams = {}
    if len(est_log.zenith_fixes):
        streams["zenith_fixes"] = est_log.zenith_fixes
    for name, stream in est_log.trajectories.items():
        if len(stream):
            streams[f"trajectory_{name}"] = stream
    if not streams:
        raise InputError(f"{args.output_log} has no /starfusion/zenith_fix or /starfusion/trajectory messages")
    summary = {}
    for name, stream in streams.items():
        ev = evaluate_track(stream, truth, max_diff_s=args.max_diff_s)
        summary[name] = ev.to_dict()
        if args.plot_dir:
            summary[name]["plots"] = [str(p) for p in plot_evaluation(ev, stream, truth, args.plot_dir, name)]
    if args.json:
        print(json.dumps(summary))
    else:
        for name, d in summary.items():
            h = d["horizontal_m"]
            line = f"{name}: {d['matched']} matched ({d['unmatched']} unmatched)"
            if d["matched"]:
                line += (f"; horizontal RMS {h['rms_m']:.1f} m, median {h['median_m']:.1f} m, 95th {h['p95_m']:.1f} m, "
                         f"max {h['max_m']:.1f} m; mean NEES {d['mean_horizontal_nees'] or float('nan'):.2f} (2 ideal)")
            print(line)
    return _status_with_losses(0, (args.output_log, est_log), (args.truth, truth_log))


def _add_log_info(sub) -> None:
    p = sub.add_parser("log-info", help="summarise a flight log (topics, rates, issues found while reading)",
                       description="Exit status 1 when the reader lost or dropped data (see docs/flight_log.md).")
    p.add_argument("log", help="MCAP flight log, or a rosbag2 directory")
    _log_args(p)
    p.set_defaults(func=_cmd_log_info)


def _cmd_log_info(args) -> int:
    from starfusion.flightlog.mcap_io import read_flight_log
    from starfusion.flightlog.summary import summarize

    log = read_flight_log(args.log, **_read_options(args))
    print(summarize(log))
    # 1 only when data was lost or dropped; damage that holds no data (magic, summary) and
    # informational issues (e.g. rosbag2's receive-time log_time) are printed but do not fail
    return EXIT_DATA_LOST if log.data_lost else 0


def _add_demo(sub) -> None:
    p = sub.add_parser("demo", help="run the built-in demonstration on generated frames")
    p.add_argument("--out-dir", default="out/demo", help="where the generated frames and manifest go (default out/demo)")
    p.set_defaults(func=_cmd_demo)


def _cmd_demo(args) -> int:
    from starfusion.demo import run_demo

    run_demo(sys.stdout, Path(args.out_dir))
    return 0


def _add_capture(sub) -> None:
    p = sub.add_parser(
        "capture",
        help="record a ZWO ASI star camera's frames to an MCAP flight log and/or FITS files",
        description="Capture RAW16 frames in snapshot mode, each stamped at mid-exposure (UTC from the host clock; "
        "docs/live.md, 'Cameras'), to -o FRAMES.mcap (/star_camera/image, /star_camera/exposure, camera_info, the "
        "sensor temperature in metadata; flushed frame by frame) and/or --folder DIR (FITS, DATE-OBS = mid-exposure). "
        "Needs the ZWO ASI SDK library (ZWO_ASI_LIB=/path/to/libASICamera2.so). Runs until --frames, --duration-s "
        "or Ctrl-C.",
    )
    p.add_argument("-o", "--output", default=None, help="MCAP flight log to write")
    p.add_argument("--folder", default=None, help="write each frame as a FITS file in this folder (with or without -o)")
    p.add_argument("--camera-index", type=int, default=0, help="which ZWO camera (default 0, the first)")
    p.add_argument("--exposure-s", type=float, default=0.5, help="exposure time (default 0.5 s)")
    p.add_argument("--gain", type=float, default=None, help="sensor gain, SDK units (default: the camera's current gain)")
    p.add_argument("--offset", type=int, default=None, help="sensor offset, SDK units (default: unchanged)")
    p.add_argument("--binning", type=int, default=1, help="1 (default), 2 (2x2), ... as the camera supports")
    p.add_argument("--roi", default=None, metavar="X,Y,W,H",
                   help="region of interest in binned pixels (W a multiple of 8, H of 2; default the whole sensor)")
    p.add_argument("--target-temp-c", type=float, default=None, help="cooler set point, deg C (cooled cameras)")
    p.add_argument("--interval-s", type=float, default=0.0, help="start exposures this far apart (default: back to back)")
    until = p.add_mutually_exclusive_group()
    until.add_argument("--frames", type=int, default=None, help="stop after N frames")
    until.add_argument("--duration-s", type=float, default=None, help="stop after this many seconds")
    p.add_argument("--camera-file", default=None,
                   help="camera JSON (docs/conventions.md) for camera_info: of the frames' size, or of the whole "
                        "unbinned sensor (carried to --binning and --roi); its line_time_s goes into the stamp")
    p.add_argument("--focal-px", type=float, default=None,
                   help="without --camera-file: focal length in (binned) pixels for camera_info (else uncalibrated)")
    p.add_argument("--start-latency-ms", type=float, default=0.0,
                   help="the camera's measured delay from ASIStartExposure to the exposure's start (default 0)")
    p.add_argument("--clock-source", default="auto",
                   help="label of what disciplines the host clock (default auto: from chronyc / timedatectl)")
    p.add_argument("--sdk-library", default=None, help="libASICamera2 to load (default: $ZWO_ASI_LIB, the usual places)")
    p.add_argument("--frame-format", choices=FRAME_FORMATS, default="raw", help="sensor_msgs/Image or CompressedImage png")
    p.add_argument("--quiet", action="store_true", help="no line per frame on stderr")
    p.set_defaults(func=_cmd_capture)


def _cmd_capture(args) -> int:
    from starfusion.camera import CameraModel
    from starfusion.errors import InputError
    from starfusion.flightlog.writer import FlightLogWriter
    from starfusion.live.asi import AsiCamera
    from starfusion.live.capture import STAMP_METHOD, FitsFolder, capture_camera_info, fits_cards, record_frames
    from starfusion.live.events import FrameEvent
    from starfusion.timeutil import format_utc_ns

    if not args.output and not args.folder:
        raise InputError("pass -o FRAMES.mcap and/or --folder DIR: where the frames go")
    roi = tuple(int(v) for v in _floats(args.roi, (4,), "--roi")) if args.roi else None
    model = CameraModel.from_file(args.camera_file) if args.camera_file else None
    output = _Durable(args.output, [args.camera_file], "the frames captured so far (a readable log)") if args.output else None
    cam = AsiCamera(args.camera_index, exposure_s=args.exposure_s, gain=args.gain, offset=args.offset, binning=args.binning,
                    roi=roi, target_temp_c=args.target_temp_c, interval_s=args.interval_s, frames=args.frames,
                    start_latency_s=args.start_latency_ms / 1e3, library=args.sdk_library,
                    clock_source=None if args.clock_source == "auto" else args.clock_source)
    settings = cam.open()
    try:
        info, used, note = capture_camera_info(cam.width_px, cam.height_px, model=model, focal_px=args.focal_px,
                                               binning=args.binning, roi_xy=cam.roi[:2], sensor_px=tuple(settings["sensor_px"]))
        if used is not None:
            cam.line_time_s = used.line_time_s
            settings["line_time_s"] = used.line_time_s
        print(f"{cam.camera_name}: {cam.width_px}x{cam.height_px} px, binning {args.binning}, {args.exposure_s:g} s, "
              f"gain {settings['gain']}; host clock: {cam.clock_source} {cam.clock_detail}".rstrip(), file=sys.stderr)
        if used is None:
            print(f"warning: camera_info is {note}", file=sys.stderr)
        folder = FitsFolder(args.folder, cards=fits_cards(settings)) if args.folder else None
        meta = {**settings, "stamp": STAMP_METHOD, "clock_source": cam.clock_source, "clock_detail": cam.clock_detail,
                "camera_info": note}

        def progress(ev) -> None:
            if isinstance(ev, FrameEvent):
                if not args.quiet:
                    f = ev.frame
                    print(f"frame {f.index + 1}: {format_utc_ns(f.t_ns)}, {f.exposure_s:g} s, "
                          f"{ev.sensor_temperature_c:.1f} C", file=sys.stderr, flush=True)
            else:
                print(f"{ev.source}: {ev.message}", file=sys.stderr, flush=True)

        run = dict(folder=folder, camera_info=lambda w, h: info, frames=args.frames, duration_s=args.duration_s,
                   metadata=meta, on_event=progress)
        if output is not None:
            with output as out, FlightLogWriter(out.prepare(), frame_format=args.frame_format) as writer:
                summary = record_frames(cam, writer=writer, **run)
        else:
            summary = record_frames(cam, **run)
    finally:
        cam.stop()
    where = " and ".join(x for x in (args.output, args.folder and f"{len(summary.fits_paths)} FITS files in {args.folder}") if x)
    print(f"{summary.frames} frames in {summary.wall_s:.1f} s ({cam.frames_dropped} dropped, {cam.timeouts} timeouts, "
          f"{cam.reconnects} reconnects) to {where}")
    if summary.status == "failed" or (args.frames is not None and summary.frames < args.frames):
        print(f"error: the capture ended early: {cam.error}", file=sys.stderr)
        return EXIT_DATA_LOST
    return 0


def _add_live(sub) -> None:
    p = sub.add_parser(
        "live",
        help="live navigation: sensors in, the online estimator at real time, GPS_INPUT / NMEA out, all recorded",
        description="Runs the online estimator as samples arrive and sends its position at --out-rate-hz. "
        "--replay plays a log's streams that no live source (--camera, --imu) replaces, at --speed x real time. "
        "Ctrl-C ends the session cleanly; -o records the inputs and the online states (docs/live.md).",
    )
    p.add_argument("--replay", default=None, metavar="FLIGHT.mcap", help="play a recorded log as the sensors")
    p.add_argument("--speed", type=float, default=1.0, help="replay speed, x real time (default 1)")
    p.add_argument("--camera", default=None, metavar="asi[:INDEX]|sim|folder:DIR",
                   help="the star camera: a ZWO ASI camera, the simulated flight's sky rendered live (with --replay), "
                        "or frames other software writes to DIR")
    p.add_argument("--camera-file", default=None, help="camera JSON (intrinsics) for a live camera (docs/conventions.md)")
    p.add_argument("--imu", default=None, metavar="mavlink:CONNECTION",
                   help="the autopilot's IMU and barometer over MAVLink (pymavlink connection string)")
    p.add_argument("--raw-imu-scale", default=None, metavar="ACCEL,GYRO",
                   help="RAW_IMU counts to m/s^2 and rad/s (ArduPilot: 0.00980665,0.001)")
    p.add_argument("--mavlink-out", default=None, metavar="CONNECTION", help="send GPS_INPUT there (ArduPilot GPS_TYPE 14)")
    p.add_argument("--nmea-out", default=None, metavar="udp:HOST:PORT|tcp:PORT|serial:DEV:BAUD",
                   help="send GGA, RMC and GST there")
    p.add_argument("--out-rate-hz", type=float, default=5.0, help="output rate (default 5 Hz)")
    p.add_argument("--duration-s", type=float, default=None, help="end the session after this much wall time")
    p.add_argument("-o", "--output", default=None, help="record the inputs and the online states to this MCAP")
    p.add_argument("--imu-grade", choices=IMU_GRADES, default="tactical", help="the IMU's datasheet class (docs/sensors.md)")
    p.add_argument("--json", action="store_true", help="print the session's report as JSON at the end")
    _log_args(p)
    p.set_defaults(func=_cmd_live)


def _cmd_live(args) -> int:
    from starfusion.errors import InputError
    from starfusion.fusion import FusionConfig
    from starfusion.live.estimator import LiveEstimator
    from starfusion.live.session import LiveSession
    from starfusion.live.setup import build_parts

    if not args.out_rate_hz > 0:
        raise InputError(f"--out-rate-hz {args.out_rate_hz}: pass a positive rate")
    output = _Durable(args.output, [args.replay], "the session so far") if args.output else None
    parts = build_parts(replay=args.replay, speed=args.speed, camera=args.camera, camera_file=args.camera_file,
                        imu=args.imu, raw_imu_scale=args.raw_imu_scale, mavlink_out=args.mavlink_out,
                        nmea_out=args.nmea_out, out_rate_hz=args.out_rate_hz,
                        read_options=_read_options(args) if args.replay else None)
    for note in parts.notes:
        print(f"note: {note}", file=sys.stderr)
    say = lambda m: print(m, file=sys.stderr, flush=True)  # noqa: E731
    from starfusion.live.solver_pool import SolverProcess

    pool = SolverProcess(parts.camera, parts.body_R_cam)
    parts.closers.append(pool.close)
    import time

    # before the sources start: the first frame would wait ~10 s for the star database and catalogue
    pool.warm_up(parts.replay.t0_ns if parts.replay is not None else time.time_ns())
    est = LiveEstimator(FusionConfig(imu_grade=args.imu_grade), parts.camera, parts.body_R_cam, warn=say, solve=pool.solve)
    record = _live_record(output.output.prepare(), args, parts) if output is not None else None
    session = LiveSession(est, parts.sources, parts.sinks, out_rate_hz=args.out_rate_hz, record=record,
                          wall_of=parts.wall_of, say=say, imu_source=parts.imu_source)
    try:
        if output is not None:
            with output:  # Ctrl-C ends a session normally (LiveSession.run): the record is committed
                try:
                    report = session.run(args.duration_s)
                    record.writer.write_metadata(LIVE_REPORT_METADATA, _live_summary_record(report))
                finally:
                    record.close("complete")
        else:
            report = session.run(args.duration_s)
    finally:
        parts.close()
    summary = {"states": report.states, "outputs": report.outputs, "valid_outputs": report.valid_outputs,
               "frames": report.frames, "latency": report.latency.to_dict(), "events": report.events[-20:]}
    if report.last_state is not None and report.last_state.valid:
        st = report.last_state
        summary["last"] = {"t_ns": st.t_ns, "latitude_deg": st.latitude_deg, "longitude_deg": st.longitude_deg,
                           "altitude_m": st.altitude_m, "horizontal_sigma_m": st.horizontal_sigma_m}
    if args.json:
        print(json.dumps(summary))
    else:
        lat = summary["latency"]
        f, o = lat["frame_to_state"], lat["imu_to_output"]
        print(f"live: {report.states} states, {report.valid_outputs}/{report.outputs} outputs valid; frames "
              + ", ".join(f"{n} {k}" for k, n in report.frames.items() if n)
              + (f"; latency frame->state median {f['median_s']:.3f} s (95th {f['p95_s']:.3f}, max {f['max_s']:.3f})"
                 if f["n"] else "")
              + (f", IMU->output median {o['median_s']:.3f} s (95th {o['p95_s']:.3f})" if o["n"] else "")
              + (f"; wrote {args.output}" if args.output else ""))
    return 0


LIVE_REPORT_METADATA = "starfusion_live.report"  # the record's metadata: frames by outcome, latencies, events


def _live_summary_record(report) -> dict[str, str]:
    out = {f"frames.{k}": str(n) for k, n in report.frames.items()}
    out.update({"states": str(report.states), "outputs": str(report.outputs), "valid_outputs": str(report.valid_outputs)})
    for name, stats in report.latency.to_dict().items():
        out.update({f"latency.{name}.{k}": f"{v:.4f}" if isinstance(v, float) else str(v) for k, v in stats.items()})
    out["events"] = json.dumps(report.events[-50:])
    return out


def _live_record(path, args, parts):
    """The session's record: the run's format (docs/flight_log.md) with the inputs beside the online states."""
    import time

    import numpy as np

    from starfusion.flightlog import CameraInfo, StaticTransform
    from starfusion.fusion.flightlog_fusion import FusionOutput

    out = FusionOutput(path, source=args.replay or "live", estimators=("online",))
    t0 = parts.replay.t0_ns if parts.replay is not None else time.time_ns()
    out.writer.write_camera_info(t0, CameraInfo.from_camera_model(parts.camera))
    out.writer.write_static_transforms(t0, [StaticTransform.from_rotation("body", "star_camera", parts.body_R_cam),
                                            StaticTransform.from_rotation("body", "imu", np.eye(3))])
    return out


COMMANDS: tuple[Callable, ...] = (
    _add_zenith, _add_fix, _add_calibrate, _add_solver_db, _add_simulate, _add_fix_log, _add_smooth, _add_run, _add_evaluate,
    _add_log_info, _add_demo, _add_capture, _add_live,
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="starfusion", description="Celestial navigation from star images.")
    sub = parser.add_subparsers(dest="command", required=True)
    for add in COMMANDS:
        add(sub)
    return parser


def _sigterm_as_interrupt(signum, frame):
    raise KeyboardInterrupt  # SIGTERM ends a command like Ctrl-C: outputs are closed, not cut


def main(argv: Sequence[str] | None = None, *, ignore_sigterm_after: bool = False) -> int:
    """Run one command; returns its exit status (0 done, 1 refused or data lost, 2 bad input, 130 interrupted).

    ignore_sigterm_after: leave SIGTERM ignored on return (the console command is exiting, so a late
    SIGTERM must not turn its status into 143); otherwise the previous handler is restored.
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    main_thread = threading.current_thread() is threading.main_thread()  # signals can only be set there
    previous = signal.signal(signal.SIGTERM, _sigterm_as_interrupt) if main_thread else None
    try:
        with warnings.catch_warnings():
            warnings.showwarning = _print_warning
            try:
                return int(args.func(args) or 0)
            except StarfusionError as exc:
                print(f"error: {exc}", file=sys.stderr)
                return EXIT_INPUT_ERROR
            except BrokenPipeError:
                return 0
            except _Interrupted:  # the command has said what its output holds
                return EXIT_INTERRUPTED
            except KeyboardInterrupt:  # a command that had nothing to keep
                print("interrupted", file=sys.stderr)
                return EXIT_INTERRUPTED
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, signal.SIG_IGN if ignore_sigterm_after else previous)


def entry_point() -> None:
    """The ``starfusion`` console command: ``main``, then exit with its status.

    A SIGTERM that arrives once the command is done (while the interpreter
    shuts down) is ignored, so the exit status stays the command's own.
    """
    sys.exit(main(ignore_sigterm_after=True))


if __name__ == "__main__":  # pragma: no cover
    entry_point()
