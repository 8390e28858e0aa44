"""Recording a live frame source: an MCAP flight log and/or a folder of FITS files (``starfusion capture``).

MCAP (docs/flight_log.md): /star_camera/image and /star_camera/exposure per
frame (stamp = mid-exposure of the centre row, UTC), /star_camera/camera_info
once before the first frame, and metadata records:

- ``starfusion.capture``: the camera and its settings, how frames are stamped,
  the host clock's source; at the end ``status`` (complete / interrupted /
  failed) and the counts;
- ``starfusion.capture.frames``: one record per frame, key = the frame's stamp
  (int ns as text), value = JSON ``{"frame", "received_ns",
  "sensor_temperature_c", "clock_source", "stamp_bracket_s",
  "exposure_start_ns"}`` (records of one name are merged by the reader, so
  ``log.metadata["starfusion.capture.frames"]`` maps every stamp to its row);
- ``starfusion.capture.status``: the source's health messages, key
  ``"<t_ns>:<n>"``, value JSON ``{"healthy", "message"}``.

Each frame is flushed to the operating system when it is written, so an
interrupted capture leaves a readable log (the CLI writes it through
``starfusion.outputs.DurableOutput``).

FITS (``FitsFolder``): one file per frame, written under a hidden temporary
name and renamed when complete (a folder watcher never sees half a file), with
DATE-OBS = DATE-AVG = mid-exposure UTC, DATE-BEG / DATE-END the exposure's
start and end, EXPTIME, CCD-TEMP and the camera's settings (``fits_cards``).
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
import queue
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from starfusion.errors import InputError
from starfusion.live.events import FrameEvent, Source, SourceStatus
from starfusion.timeutil import NS_PER_S

CAPTURE_METADATA = "starfusion.capture"
FRAMES_METADATA = "starfusion.capture.frames"
STATUS_METADATA = "starfusion.capture.status"
STAMP_METHOD = ("mid-exposure of the centre row, UTC: host clock read before and after ASIStartExposure (snapshot "
                "mode), their middle + start_latency_s + exposure/2 + line_time_s*(rows-1)/2")


# -- camera_info for the captured frames ---------------------------------------------------------------


def camera_model_for_capture(model, *, width_px: int, height_px: int, binning: int = 1, roi_xy: tuple[int, int] = (0, 0),
                             sensor_px: tuple[int, int] | None = None):
    """The camera model of the captured frames -> (CameraModel, what was done).

    A model of the frames' own size is used as it is. A model of the whole unbinned sensor
    (``sensor_px``) is carried to the binning and ROI: a binned pixel j covers sensor pixels
    b*j .. b*j+b-1, so ``f' = f / b``, ``c' = (c - (b - 1) / 2) / b - roi origin``, and a row
    of the binned frame takes b sensor rows (line time x b). Other sizes are refused."""
    from dataclasses import replace

    if (model.width_px, model.height_px) == (width_px, height_px):
        return model, "the camera file as it is (its size is the frames')"
    if sensor_px is not None and (model.width_px, model.height_px) == tuple(sensor_px):
        b = float(binning)
        x0, y0 = roi_xy
        out = replace(model, width_px=width_px, height_px=height_px, fx_px=model.fx_px / b, fy_px=model.fy_px / b,
                      cx_px=(model.cx_px - (b - 1) / 2) / b - x0, cy_px=(model.cy_px - (b - 1) / 2) / b - y0,
                      line_time_s=min(model.line_time_s * b, 1e-3))
        return out, (f"the camera file's full {model.width_px}x{model.height_px} sensor carried to binning {binning} "
                     f"and ROI origin {x0},{y0} ({width_px}x{height_px})")
    raise InputError(f"camera file is {model.width_px}x{model.height_px} px but the frames are {width_px}x{height_px}"
                     + (f" and the sensor {sensor_px[0]}x{sensor_px[1]}" if sensor_px else "")
                     + ": pass a camera file of the frames' size or of the whole unbinned sensor")


def uncalibrated_camera_info(width_px: int, height_px: int, frame_id: str = "star_camera"):
    """camera_info with K = 0 (ROS: uncalibrated) for frames with no known intrinsics."""
    from starfusion.flightlog.types import CameraInfo

    return CameraInfo(width_px, height_px, np.zeros((3, 3)), (0.0,) * 5, frame_id)


def capture_camera_info(width_px: int, height_px: int, *, model=None, focal_px: float | None = None, binning: int = 1,
                        roi_xy: tuple[int, int] = (0, 0), sensor_px: tuple[int, int] | None = None,
                        frame_id: str = "star_camera"):
    """camera_info for captured frames -> (CameraInfo, CameraModel or None, what it is): from a camera
    model (``camera_model_for_capture``), else a pinhole of ``focal_px`` (binned pixels) about the
    image centre, else uncalibrated (K = 0)."""
    from starfusion.camera import CameraModel
    from starfusion.flightlog.types import CameraInfo

    if model is not None:
        m, note = camera_model_for_capture(model, width_px=width_px, height_px=height_px, binning=binning, roi_xy=roi_xy,
                                           sensor_px=sensor_px)
        return CameraInfo.from_camera_model(m, frame_id), m, note
    if focal_px is not None:
        if not (math.isfinite(focal_px) and focal_px > 0):
            raise InputError(f"--focal-px {focal_px}: pass the focal length in (binned) pixels, > 0")
        m = CameraModel.from_focal(width_px, height_px, focal_px)
        return (CameraInfo.from_camera_model(m, frame_id), m,
                f"a pinhole of focal length {focal_px:g} px about the image centre, no distortion, global shutter")
    return (uncalibrated_camera_info(width_px, height_px, frame_id), None,
            "uncalibrated (K = 0): no camera file and no focal length; pass --camera-file (e.g. from `starfusion "
            "calibrate` on frames of this capture) or --focal-px")


# -- FITS -----------------------------------------------------------------------------------------------


def fits_time(t_ns: int) -> str:
    """int ns UTC -> FITS datetime text (no zone: TIMESYS = 'UTC'), to the nanosecond."""
    sec, ns = divmod(int(t_ns), NS_PER_S)
    d = _dt.datetime(1970, 1, 1) + _dt.timedelta(seconds=sec)
    return d.strftime("%Y-%m-%dT%H:%M:%S") + f".{ns:09d}"


def fits_cards(settings: Mapping[str, Any]) -> dict[str, tuple[Any, str]]:
    """FITS cards of a camera's settings (``AsiCamera.settings``): INSTRUME, GAIN, OFFSET, XBINNING,
    YBINNING, XORGSUBF, YORGSUBF, XPIXSZ, YPIXSZ, EGAIN, SET-TEMP, ROWTIME."""
    cards: dict[str, tuple[Any, str]] = {}

    def put(key, value, comment):
        if value is not None and not (isinstance(value, float) and not math.isfinite(value)):
            cards[key] = (value, comment)

    put("INSTRUME", settings.get("camera"), "camera model")
    put("GAIN", settings.get("gain"), "sensor gain (SDK units)")
    put("OFFSET", settings.get("offset"), "sensor offset (SDK units)")
    b = settings.get("binning")
    put("XBINNING", b, "binning along rows")
    put("YBINNING", b, "binning along columns")
    roi = settings.get("roi")
    if roi:
        put("XORGSUBF", int(roi[0]), "ROI origin x, binned px")
        put("YORGSUBF", int(roi[1]), "ROI origin y, binned px")
    pix = settings.get("pixel_um")
    if pix is not None and b:
        put("XPIXSZ", float(pix) * b, "[um] pixel size, binned")
        put("YPIXSZ", float(pix) * b, "[um] pixel size, binned")
    put("EGAIN", settings.get("e_per_adu"), "[e-/ADU] at this gain (SDK)")
    put("SET-TEMP", settings.get("target_temp_c"), "[C] cooler set point")
    put("ROWTIME", settings.get("line_time_s"), "[s] rolling shutter row time used in the stamp")
    return cards


class FitsFolder:
    """Writes each frame as ``DIR/<prefix>_<n>_<YYYYmmddTHHMMSS.fffffffff>Z.fits`` (16-bit unsigned:
    BITPIX 16, BZERO 32768), renamed into place when complete. cards: extra cards for every file."""

    def __init__(self, folder: str | os.PathLike, *, prefix: str = "frame", cards: Mapping[str, tuple[Any, str]] | None = None):
        self.folder = Path(folder)
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise InputError(f"--folder {folder}: cannot create it ({exc.strerror}); pass a writable folder") from exc
        if not os.access(self.folder, os.W_OK):
            raise InputError(f"--folder {folder} is not writable; pass a writable folder")
        self.prefix = prefix
        self.cards = dict(cards or {})
        self.written: list[Path] = []

    def write(self, event: FrameEvent, number: int, extra: Mapping[str, tuple[Any, str]] | None = None) -> Path:
        from astropy.io import fits

        f = event.frame
        exposure_ns = int(round(f.exposure_s * NS_PER_S)) if math.isfinite(f.exposure_s) else 0
        start_ns = getattr(event, "exposure_start_ns", 0) or f.t_ns - exposure_ns // 2
        hdr = fits.Header()
        hdr["DATE-OBS"] = (fits_time(f.t_ns), "[UTC] mid-exposure (not the start)")
        hdr["DATE-AVG"] = (fits_time(f.t_ns), "[UTC] mid-exposure (centre row)")
        hdr["DATE-BEG"] = (fits_time(start_ns), "[UTC] exposure start (first row)")
        if exposure_ns:
            hdr["DATE-END"] = (fits_time(start_ns + exposure_ns), "[UTC] exposure end (first row)")
        hdr["TIMESYS"] = ("UTC", "time scale of DATE-*")
        hdr["EXPTIME"] = (float(f.exposure_s), "[s] exposure time")
        hdr["EXPOSURE"] = (float(f.exposure_s), "[s] exposure time")
        if math.isfinite(event.sensor_temperature_c):
            hdr["CCD-TEMP"] = (float(event.sensor_temperature_c), "[C] sensor temperature")
        hdr["FRAMENO"] = (int(number), "frame number in this capture")
        hdr["CLOCKSRC"] = (str(event.clock_source), "what disciplined the host clock")
        bracket = getattr(event, "stamp_bracket_s", math.nan)
        if math.isfinite(bracket):
            hdr["TSBRACKT"] = (float(bracket), "[s] host clock before/after the exposure call")
        for key, (value, comment) in {**self.cards, **(extra or {})}.items():
            hdr[key] = (value, comment)
        hdr["DATE"] = (fits_time(time.time_ns())[:19], "[UTC] file written")
        hdr["ORIGIN"] = ("starfusion capture", "")
        stamp = fits_time(f.t_ns).replace("-", "").replace(":", "")
        name = f"{self.prefix}_{number:06d}_{stamp}Z.fits"
        path = self.folder / name
        tmp = self.folder / f".{name}.partial"
        hdu = fits.PrimaryHDU(data=np.ascontiguousarray(f.image), header=hdr)
        try:
            hdu.writeto(tmp, overwrite=True)
            os.replace(tmp, path)
        except OSError as exc:
            tmp.unlink(missing_ok=True)
            raise InputError(f"cannot write {path}: {exc}") from exc
        self.written.append(path)
        return path


# -- recording ------------------------------------------------------------------------------------------


@dataclass
class CaptureSummary:
    frames: int = 0
    skipped: int = 0  # frames not written (stamp not after the previous one)
    statuses: list[SourceStatus] = field(default_factory=list)
    first_t_ns: int | None = None
    last_t_ns: int | None = None
    wall_s: float = 0.0
    fits_paths: list[Path] = field(default_factory=list)
    temperatures_c: list[float] = field(default_factory=list)
    status: str = "complete"
    ended: bool = False  # the source said it has nothing more (SourceStatus.ended)


def _finite_or_none(v: float):
    return float(v) if v is not None and math.isfinite(v) else None


def record_frames(
    source: Source,
    *,
    writer=None,
    folder: FitsFolder | None = None,
    camera_info: Callable[[int, int], Any] | None = None,
    frames: int | None = None,
    duration_s: float | None = None,
    metadata: Mapping[str, Any] | None = None,
    on_event: Callable[[Any], None] | None = None,
    monotonic: Callable[[], float] = time.monotonic,
) -> CaptureSummary:
    """Start ``source``, write what it delivers until ``frames`` frames or ``duration_s`` seconds (or the
    source ends), stop it. writer: a FlightLogWriter (or None); folder: a FitsFolder (or None);
    camera_info(width, height) -> CameraInfo, written before the first frame. metadata: the
    ``starfusion.capture`` record (written at once, completed at the end). on_event: sees every
    event (progress). Ctrl-C (KeyboardInterrupt) stops the source and is raised again after the
    final metadata is written."""
    if frames is not None and frames < 1:
        raise InputError(f"frames={frames}: pass 1 or more")
    if duration_s is not None and not (math.isfinite(duration_s) and duration_s > 0):
        raise InputError(f"duration_s={duration_s}: pass a positive number of seconds")
    summary = CaptureSummary()
    events: "queue.Queue[Any]" = queue.Queue()
    t_wall0 = monotonic()
    if writer is not None and metadata:
        writer.write_metadata(CAPTURE_METADATA, dict(metadata))
    statuses = 0

    def handle(ev) -> None:
        nonlocal statuses
        if on_event is not None:
            on_event(ev)
        if isinstance(ev, SourceStatus):
            summary.statuses.append(ev)
            summary.ended = summary.ended or ev.ended
            if writer is not None:
                writer.write_metadata(STATUS_METADATA, {f"{ev.t_ns}:{statuses}": {"healthy": ev.healthy, "message": ev.message}})
            statuses += 1
            return
        if not isinstance(ev, FrameEvent):
            return
        f = ev.frame
        if summary.last_t_ns is not None and f.t_ns <= summary.last_t_ns:
            summary.skipped += 1
            handle(SourceStatus(getattr(source, "name", "source"), f"frame stamped {f.t_ns} does not follow the previous "
                                f"one ({summary.last_t_ns}): not written (did the host clock step back?)", True, f.t_ns))
            return
        n = summary.frames
        if writer is not None:
            if n == 0 and camera_info is not None:
                writer.write_camera_info(f.t_ns, camera_info(f.image.shape[1], f.image.shape[0]))
            writer.write_frame(f.t_ns, f.image, exposure_s=f.exposure_s, frame_id=f.frame_id)
            row = {"frame": n, "received_ns": int(ev.received_ns),
                   "sensor_temperature_c": _finite_or_none(ev.sensor_temperature_c), "clock_source": ev.clock_source,
                   "stamp_bracket_s": _finite_or_none(getattr(ev, "stamp_bracket_s", math.nan)),
                   "exposure_start_ns": int(getattr(ev, "exposure_start_ns", 0)) or None}
            writer.write_metadata(FRAMES_METADATA, {str(f.t_ns): row})
            writer.flush()
        if folder is not None:
            summary.fits_paths.append(folder.write(ev, n))
        summary.frames += 1
        summary.first_t_ns = f.t_ns if summary.first_t_ns is None else summary.first_t_ns
        summary.last_t_ns = f.t_ns
        summary.temperatures_c.append(float(ev.sensor_temperature_c))

    def done() -> bool:
        if summary.ended:
            return True
        if frames is not None and summary.frames >= frames:
            return True
        return duration_s is not None and monotonic() - t_wall0 >= duration_s

    try:
        source.start(events.put)
        while not done():
            try:
                ev = events.get(timeout=0.1)
            except queue.Empty:
                if not getattr(source, "running", True) and events.empty():
                    break
                continue
            handle(ev)
    except KeyboardInterrupt:
        summary.status = "interrupted"
        raise
    except BaseException:
        summary.status = "failed"
        raise
    finally:
        try:
            source.stop()
        finally:
            if summary.status == "complete":  # what was captured before the end (not after Ctrl-C or a failure)
                while not done():
                    try:
                        handle(events.get_nowait())
                    except queue.Empty:
                        break
            if summary.status == "complete" and getattr(source, "error", None) is not None:
                summary.status = "failed"
            summary.wall_s = monotonic() - t_wall0
            if folder is not None:
                summary.fits_paths = list(folder.written)
            if writer is not None:
                temps = [t for t in summary.temperatures_c if math.isfinite(t)]
                writer.write_metadata(CAPTURE_METADATA, {
                    "status": summary.status, "frames": str(summary.frames), "skipped": str(summary.skipped),
                    "status_messages": str(len(summary.statuses)), "wall_s": f"{summary.wall_s:.3f}",
                    "sensor_temperature_c_range": json.dumps([min(temps), max(temps)] if temps else None)})
    return summary


__all__ = ["CAPTURE_METADATA", "CaptureSummary", "FRAMES_METADATA", "FitsFolder", "STATUS_METADATA",
           "camera_model_for_capture", "capture_camera_info", "fits_cards", "fits_time", "record_frames",
           "uncalibrated_camera_info"]
