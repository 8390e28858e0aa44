"""A ZWO ASI camera (``zwoasi``, the ASI SDK's C library through ctypes) as a live frame ``Source``.

Capture is in snapshot mode (``ASIStartExposure`` / ``ASIGetExpStatus`` /
``ASIGetDataAfterExp``), not video mode: the host starts every exposure
itself, so it knows when each one began, and each frame it reads is the one
it asked for. In video mode the camera free-runs and the SDK hands over the
newest finished frame from its buffer: when that frame was exposed is known
only from when it arrived, after a readout and a USB transfer whose length
varies by tens of milliseconds, and a frame that waited in the buffer looks
like a fresh one. A star camera at 1 Hz or slower loses nothing by waiting
for each exposure; video mode is for planets at tens of frames a second.

Stamping (docs/live.md, "Cameras"): the host clock (``time.time_ns``, UTC) is
read just before and just after ``ASIStartExposure``; the exposure is taken
to start at the middle of those two readings plus ``start_latency_s`` (the
camera's fixed delay from the call to the first row's exposure, 0 unless
measured), and the stamp is that plus half the exposure plus, for a rolling
shutter, half the readout to the centre row (``line_time_s`` x (rows - 1) / 2),
so it is the centre row's mid-exposure like every frame stamp
(docs/conventions.md). Its error: half the call's duration (measured per
frame: ``AsiFrameEvent.stamp_bracket_s``, typically well under 1 ms), plus
the part of the camera's start latency that ``start_latency_s`` does not
remove (a few ms, fixed for a camera and its settings), plus the error of the
host clock itself (``clock_source``; see ``hostclock``).

Health (``SourceStatus``): the camera disconnects (an SDK call says "camera
removed" / "camera closed", or an exposure fails and the camera is no longer
connected): the camera is closed and reopened with backoff (0.5 s doubling to
``max_backoff_s``) until it is back, then configured as before; a dropped
frame (an exposure that fails with the camera still there, or whose data
cannot be read); an exposure timeout (no data ``timeout_s`` after the
exposure's end: the exposure is stopped and started again; two in a row
count as a disconnect).

The SDK library is found from ``ZWO_ASI_LIB`` (the file, or a folder holding
it) or the usual places (``find_sdk_library``); without it an ``InputError``
says what to install. Tests install a fake library object as
``zwoasi.zwolib`` (tests/fake_asi.py).
"""

from __future__ import annotations

import ctypes.util
import glob
import logging
import math
import os
import platform
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from starfusion.errors import InputError
from starfusion.flightlog.types import CameraFrame
from starfusion.live.events import EventSink, FrameEvent, SourceStatus

SDK_ENV = "ZWO_ASI_LIB"
SDK_URL = "https://www.zwoastro.com/software/"
# ASI SDK tarball (ASI_linux_mac_SDK_V1.xx): lib/<arch>/libASICamera2.so.1.xx
_ARCH_DIRS = {"x86_64": "x64", "amd64": "x64", "aarch64": "armv8", "arm64": "armv8", "armv7l": "armv7",
              "armv6l": "armv6", "i386": "x86", "i686": "x86"}
_LIB_GLOBS = ("libASICamera2.so*", "libASICamera2*.dylib", "ASICamera2.dll")
# zwoasi error codes that mean the camera is gone: invalid ID, camera closed, camera removed
_REMOVED_CODES = (2, 4, 5)
MAX_EXPOSURE_S = 3600.0


# -- the SDK library ------------------------------------------------------------------------------


def _arch_dir() -> str:
    return _ARCH_DIRS.get(platform.machine().lower(), "x64")


def sdk_search_paths() -> list[Path]:
    """Folders searched for libASICamera2 after ``ZWO_ASI_LIB`` and the linker's path, in order."""
    arch = _arch_dir()
    multiarch = {"x64": "x86_64-linux-gnu", "armv8": "aarch64-linux-gnu", "armv7": "arm-linux-gnueabihf",
                 "armv6": "arm-linux-gnueabihf", "x86": "i386-linux-gnu"}[arch]
    dirs = [Path("/usr/local/lib"), Path("/usr/lib"), Path("/usr/local/lib") / multiarch, Path("/usr/lib") / multiarch,
            Path("/opt/homebrew/lib")]
    for root in ("/opt", str(Path.home()), str(Path.home() / "Downloads"), os.getcwd()):
        for sdk in sorted(glob.glob(os.path.join(root, "ASI*SDK*"))):
            dirs.append(Path(sdk) / "lib" / ("mac" if platform.system() == "Darwin" else arch))
    return dirs


def _library_in(folder: Path) -> Path | None:
    for folder_ in (folder, folder / "lib" / _arch_dir()):
        for pattern in _LIB_GLOBS:
            hits = sorted(p for p in folder_.glob(pattern) if p.is_file())
            if hits:
                return hits[-1]
    return None


def _install_hint() -> str:
    return (f"install the ZWO ASI Camera SDK (Linux/macOS: ASI_linux_mac_SDK, from {SDK_URL}, 'For Developers'): "
            f"unpack it, copy lib/asi.rules to /etc/udev/rules.d (to use the camera without root) and set "
            f"{SDK_ENV}=/path/to/ASI_linux_mac_SDK_V1.xx/lib/{_arch_dir()}/libASICamera2.so.1.xx (or copy the "
            "library to /usr/local/lib and run ldconfig)")


def find_sdk_library(environ: dict | None = None) -> str:
    """The ASI SDK's shared library: ``ZWO_ASI_LIB`` (a file, or a folder holding it), else the linker's
    search path, else ``sdk_search_paths()``. Raises InputError saying what to install when none is found."""
    env = os.environ if environ is None else environ
    given = env.get(SDK_ENV)
    if given:
        p = Path(given).expanduser()
        if p.is_file():
            return str(p)
        if p.is_dir():
            hit = _library_in(p)
            if hit is not None:
                return str(hit)
            raise InputError(f"{SDK_ENV}={given}: no libASICamera2 in that folder (nor in its lib/{_arch_dir()}); "
                             "point it at the library file")
        raise InputError(f"{SDK_ENV}={given}: no such file; point it at libASICamera2.so from the ASI SDK "
                         f"(lib/{_arch_dir()}/ of ASI_linux_mac_SDK)")
    found = ctypes.util.find_library("ASICamera2")
    if found:
        return found
    searched = sdk_search_paths()
    for folder in searched:
        hit = _library_in(folder) if folder.is_dir() else None
        if hit is not None:
            return str(hit)
    raise InputError("the ZWO ASI SDK library (libASICamera2) was not found; " + _install_hint()
                     + f". Searched {SDK_ENV} (unset), the linker's path and " + ", ".join(map(str, searched[:6]))
                     + (" ..." if len(searched) > 6 else ""))


def import_zwoasi():
    """``import zwoasi`` without its import-time "ASI SDK library not found" warning on the root logger
    (the library is loaded by ``load_sdk``, which says what is missing)."""
    root = logging.getLogger()
    quiet = logging.NullHandler()
    no_handlers = not root.handlers

    def drop(record: logging.LogRecord) -> bool:
        return "ASI SDK library" not in str(record.msg)

    if no_handlers:  # logging.warning() would call basicConfig() and install a stderr handler for good
        root.addHandler(quiet)
    root.addFilter(drop)
    try:
        import zwoasi
    except ImportError as exc:
        raise InputError(f"the zwoasi package is not installed ({exc}): pip install zwoasi") from exc
    finally:
        root.removeFilter(drop)
        if no_handlers:
            root.removeHandler(quiet)
    return zwoasi


def load_sdk(library: str | os.PathLike | None = None):
    """zwoasi with its SDK library loaded (``zwoasi.init``); a library object already in ``zwoasi.zwolib``
    (loaded before, or a test's fake) is kept."""
    zw = import_zwoasi()
    if zw.zwolib is not None:
        return zw
    path = str(library) if library is not None else find_sdk_library()
    try:
        zw.init(path)
    except OSError as exc:
        raise InputError(f"the ASI SDK library {path} cannot be loaded ({exc}); " + _install_hint()) from exc
    except zw.ZWO_Error as exc:
        raise InputError(f"the ASI SDK library {path}: {exc}; " + _install_hint()) from exc
    return zw


def list_cameras(library: str | os.PathLike | None = None) -> list[str]:
    """Model names of the connected ZWO cameras, by index."""
    return list(load_sdk(library).list_cameras())


_CAMERA_CLASS: dict[int, type] = {}


def _camera_class(zw) -> type:
    """zwoasi.Camera whose close() runs once: zwoasi's ``__del__`` closes unconditionally, so a camera object
    garbage-collected after a reconnect would close the reopened camera (the same index)."""
    cls = _CAMERA_CLASS.get(id(zw))
    if cls is None:
        class _Camera(zw.Camera):
            def close(self):
                if getattr(self, "closed", True):
                    return
                super().close()

        cls = _CAMERA_CLASS[id(zw)] = _Camera
    return cls


# -- events ---------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class AsiFrameEvent(FrameEvent):
    """A FrameEvent with how it was stamped: stamp_bracket_s, the host clock's reading after
    ``ASIStartExposure`` minus the one before (the stamp's error from the call is at most half of it);
    exposure_start_ns, the exposure's start as stamped (host clock, UTC); gain and camera as set."""

    stamp_bracket_s: float = math.nan
    exposure_start_ns: int = 0
    gain: float = math.nan
    camera: str = ""
    clock_detail: str = ""


class AsiError(InputError):
    """The SDK refused to open or configure the camera (its message kept); a reconnect tries again."""


class _Removed(Exception):
    """The camera is gone (unplugged, powered off)."""


class _Dropped(Exception):
    """One exposure gave no frame; the camera is still there."""


class _TimedOut(Exception):
    """No data long after the exposure's end."""


# -- the camera source ----------------------------------------------------------------------------


class AsiCamera:
    """A ZWO ASI camera as a ``Source`` of ``AsiFrameEvent`` (mono RAW16 frames) and ``SourceStatus``.

    camera_index: the SDK's index (0 = the first camera). exposure_s, gain (the SDK's gain units; None:
    the camera's current gain), offset (None: unchanged), binning (1, 2, ...: the camera's supported
    bins), roi (x, y, width, height in binned pixels; None: the whole binned sensor; width a multiple of
    8, height of 2), target_temp_c (the cooler's set point; a camera without a cooler says so in a
    status and ignores it). interval_s: exposures start at least this far apart (0: back to back).
    frames: stop after this many frames (None: until ``stop()``). line_time_s, start_latency_s: the
    stamp (module docstring). clock_source: the label for FrameEvent.clock_source; None detects it
    (``hostclock.detect_clock_source``, again every ``clock_check_s``). timeout_s: how long after the
    exposure's end data may take (default max(1 s, exposure) + 0.5 s, the SDK's rule).
    library: the SDK library path (default ``find_sdk_library``). clock, sleep: for tests (host UTC ns;
    a sleep; the default wakes on ``stop()``).

    ``start(sink)`` opens and configures the camera in the calling thread (settings it refuses raise
    InputError there), then captures on its own thread; ``stop()`` ends the capture and closes the camera.
    """

    def __init__(
        self,
        camera_index: int = 0,
        *,
        exposure_s: float = 0.5,
        gain: float | None = None,
        offset: int | None = None,
        binning: int = 1,
        roi: tuple[int, int, int, int] | None = None,
        target_temp_c: float | None = None,
        interval_s: float = 0.0,
        frames: int | None = None,
        line_time_s: float = 0.0,
        start_latency_s: float = 0.0,
        clock_source: str | None = None,
        clock_check_s: float = 60.0,
        timeout_s: float | None = None,
        max_backoff_s: float = 30.0,
        library: str | os.PathLike | None = None,
        name: str = "asi",
        frame_id: str = "star_camera",
        clock: Callable[[], int] = time.time_ns,
        sleep: Callable[[float], None] | None = None,
        poll_s: float = 0.01,
    ):
        if isinstance(camera_index, bool) or not isinstance(camera_index, int) or camera_index < 0:
            raise InputError(f"camera_index={camera_index!r}: pass 0 for the first camera, 1 for the second, ...")
        if not (math.isfinite(exposure_s) and 0.0 < exposure_s <= MAX_EXPOSURE_S):
            raise InputError(f"exposure_s={exposure_s!r}: pass seconds, 0 < t <= {MAX_EXPOSURE_S:g}")
        if isinstance(binning, bool) or not isinstance(binning, int) or binning < 1:
            raise InputError(f"binning={binning!r}: pass 1 (none), 2 (2x2), ... as the camera supports")
        if roi is not None:
            roi = tuple(int(v) for v in roi)  # type: ignore[assignment]
            if len(roi) != 4 or roi[0] < 0 or roi[1] < 0 or roi[2] <= 0 or roi[3] <= 0:
                raise InputError(f"roi={roi!r}: pass x, y, width, height in binned pixels (x, y >= 0; width, height > 0)")
        for label, v in (("interval_s", interval_s), ("line_time_s", line_time_s), ("start_latency_s", start_latency_s)):
            if not (math.isfinite(v) and v >= 0.0):
                raise InputError(f"{label}={v!r}: pass seconds >= 0")
        if frames is not None and (isinstance(frames, bool) or int(frames) < 1):
            raise InputError(f"frames={frames!r}: pass 1 or more (or None: until stopped)")
        if target_temp_c is not None and not (math.isfinite(target_temp_c) and -60.0 <= target_temp_c <= 40.0):
            raise InputError(f"target_temp_c={target_temp_c!r}: pass the cooler's set point, -60 to 40 deg C")
        self.camera_index = camera_index
        self.exposure_s = float(exposure_s)
        self.gain, self.offset, self.binning, self.roi_request = gain, offset, binning, roi
        self.target_temp_c = target_temp_c
        self.interval_s = float(interval_s)
        self.frames = None if frames is None else int(frames)
        self.line_time_s, self.start_latency_s = float(line_time_s), float(start_latency_s)
        self.timeout_s = float(timeout_s) if timeout_s is not None else max(1.0, self.exposure_s) + 0.5
        self.max_backoff_s = float(max_backoff_s)
        self.library = library
        self.name, self.frame_id = name, frame_id
        self._clock = clock
        self._sleep = sleep
        self.poll_s = float(poll_s)
        self._auto_clock = clock_source is None
        self.clock_source = clock_source or "host"
        self.clock_detail = ""
        self.clock_check_s = float(clock_check_s)
        self._clock_checked_ns: int | None = None
        self._steps = None
        if clock is time.time_ns:
            from starfusion.live.hostclock import ClockStepDetector

            self._steps = ClockStepDetector()
        self._zw = None
        self._cam = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._cooler_on = False
        # what the camera is, once opened
        self.camera_name = ""
        self.properties: dict[str, Any] = {}
        self.controls: dict[str, dict] = {}
        self.settings: dict[str, Any] = {}
        self.width_px = self.height_px = 0
        self.roi: tuple[int, int, int, int] | None = None
        # counters
        self.frames_delivered = self.frames_dropped = self.timeouts = self.reconnects = 0
        self.error: BaseException | None = None

    # -- opening and configuring ------------------------------------------------------------

    def open(self) -> dict[str, Any]:
        """Open and configure the camera (again after a disconnect); returns ``settings``."""
        zw = self._zw = load_sdk(self.library)
        self._update_clock(force=True)
        n = zw.get_num_cameras()
        if self.camera_index >= n:
            raise InputError(f"camera index {self.camera_index}: {n} ZWO camera(s) connected"
                             + ("; is it plugged in, and can this user open it (udev rules: the SDK's lib/asi.rules)?"
                                if n == 0 else f": pass --camera-index 0..{n - 1}"))
        try:
            cam = _camera_class(zw)(self.camera_index)
        except (zw.ZWO_Error, IndexError) as exc:
            raise AsiError(f"camera index {self.camera_index}: the ASI SDK cannot open it ({exc}); is another program "
                           "using it?") from exc
        try:
            self._configure(zw, cam)
        except BaseException as exc:
            try:
                cam.close()
            except zw.ZWO_Error:
                pass
            if isinstance(exc, zw.ZWO_Error):
                raise AsiError(f"camera {self.camera_name or self.camera_index}: the ASI SDK refused to configure it "
                               f"({exc})") from exc
            raise
        self._cam = cam
        return self.settings

    def _control(self, name: str) -> dict | None:
        return self.controls.get(name)

    def _set(self, cam, name: str, value: int, what: str) -> None:
        c = self._control(name)
        if c is None or not c["IsWritable"]:
            raise InputError(f"{what}: the camera {self.camera_name} has no writable {name} control")
        if not c["MinValue"] <= value <= c["MaxValue"]:
            raise InputError(f"{what}={value}: the camera {self.camera_name} takes {c['MinValue']} to {c['MaxValue']}")
        cam.set_control_value(c["ControlType"], int(value), auto=False)

    def _configure(self, zw, cam) -> None:
        info = cam.get_camera_property()
        self.properties = info
        self.camera_name = str(info["Name"])
        self.controls = cam.get_controls()
        bins = info.get("SupportedBins") or [1]
        if self.binning not in bins:
            raise InputError(f"binning={self.binning}: the camera {self.camera_name} supports {bins}")
        max_w, max_h = int(info["MaxWidth"]) // self.binning, int(info["MaxHeight"]) // self.binning
        x = y = None
        w = h = None
        if self.roi_request is not None:
            x, y, w, h = self.roi_request
            if x + w > max_w or y + h > max_h or w % 8 or h % 2:
                raise InputError(f"roi {self.roi_request}: with binning {self.binning} the {self.camera_name} is "
                                 f"{max_w}x{max_h} px; pass x + width <= {max_w}, y + height <= {max_h}, width a "
                                 "multiple of 8 and height of 2")
        try:
            cam.set_roi(start_x=x, start_y=y, width=w, height=h, bins=self.binning, image_type=zw.ASI_IMG_RAW16)
        except ValueError as exc:
            raise InputError(f"roi {self.roi_request} binning {self.binning}: {exc}") from exc
        self._set(cam, "Exposure", int(round(self.exposure_s * 1e6)), "exposure (us)")
        if self.gain is not None:
            self._set(cam, "Gain", int(round(self.gain)), "gain")
        if self.offset is not None:
            self._set(cam, "Offset", int(self.offset), "offset")
        status = None
        if self.target_temp_c is not None:
            if info.get("IsCoolerCam"):
                self._set(cam, "TargetTemp", int(round(self.target_temp_c)), "target temperature (deg C)")
                self._set(cam, "CoolerOn", 1, "cooler")
                self._cooler_on = True
            else:
                status = f"the {self.camera_name} has no cooler: target temperature {self.target_temp_c:g} C ignored"
        w_, h_, b_, t_ = cam.get_roi_format()
        x_, y_ = cam.get_roi_start_position()
        if t_ != zw.ASI_IMG_RAW16 or b_ != self.binning:
            raise InputError(f"the camera {self.camera_name} did not take RAW16 at binning {self.binning} "
                             f"(it reports image type {t_}, binning {b_})")
        self.width_px, self.height_px, self.roi = int(w_), int(h_), (int(x_), int(y_), int(w_), int(h_))
        gain = cam.get_control_value(self.controls["Gain"]["ControlType"])[0] if "Gain" in self.controls else math.nan
        self.settings = {
            "camera": self.camera_name, "camera_index": self.camera_index, "exposure_s": self.exposure_s,
            "gain": gain, "offset": self.offset, "binning": self.binning, "roi": list(self.roi),
            "sensor_px": [int(info["MaxWidth"]), int(info["MaxHeight"])], "pixel_um": float(info.get("PixelSize", math.nan)),
            "bit_depth": int(info.get("BitDepth", 0)), "e_per_adu": float(f"{float(info.get('ElecPerADU', math.nan)):.6g}"),
            "color": bool(info.get("IsColorCam")), "cooler": bool(info.get("IsCoolerCam")),
            "target_temp_c": self.target_temp_c if self._cooler_on else None, "image_type": "RAW16",
            "capture_mode": "snapshot", "line_time_s": self.line_time_s, "start_latency_s": self.start_latency_s,
        }
        self._open_status = status

    # -- Source -----------------------------------------------------------------------------

    def start(self, sink: EventSink) -> None:
        if self._thread is not None:
            raise InputError(f"{self.name}: already started")
        if self._cam is None:
            self.open()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, args=(sink,), name=f"starfusion-{self.name}", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        t = self._thread
        if t is not None and t is not threading.current_thread():
            t.join(timeout=self.exposure_s + self.timeout_s + 5.0)
        self._thread = None
        self._close()

    def join(self, timeout: float | None = None) -> bool:
        """Wait for the capture thread to end (``frames`` captured, or stopped); True if it has."""
        t = self._thread
        if t is not None:
            t.join(timeout)
            return not t.is_alive()
        return True

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # -- the capture thread -----------------------------------------------------------------

    def _wait(self, seconds: float) -> None:
        if seconds <= 0:
            return
        if self._sleep is not None:
            self._sleep(seconds)
        else:
            self._stop.wait(seconds)

    def _status(self, sink: EventSink, message: str, healthy: bool, ended: bool = False) -> None:
        sink(SourceStatus(self.name, message, healthy, self._clock(), ended=ended))

    def _update_clock(self, force: bool = False) -> None:
        if not self._auto_clock:
            return
        now = time.monotonic_ns()
        if not force and self._clock_checked_ns is not None and now - self._clock_checked_ns < self.clock_check_s * 1e9:
            return
        from starfusion.live.hostclock import detect_clock_source

        info = detect_clock_source()
        self.clock_source, self.clock_detail = info.source, info.detail
        self._clock_checked_ns = now

    def _run(self, sink: EventSink) -> None:
        dropped_in_row = timeouts_in_row = 0
        unhealthy = False
        last_start: int | None = None
        try:
            if getattr(self, "_open_status", None):
                self._status(sink, self._open_status, True)
            while not self._stop.is_set() and (self.frames is None or self.frames_delivered < self.frames):
                if self._cam is None:
                    if not self._reconnect(sink):
                        break
                    unhealthy = False
                    last_start = None
                if last_start is not None and self.interval_s > 0:
                    self._wait((last_start + self.interval_s * 1e9 - self._clock()) / 1e9)
                    if self._stop.is_set():
                        break
                self._update_clock()
                if self._steps is not None:
                    step = self._steps.check()
                    if step:
                        self._status(sink, f"the host clock stepped by {step:+.6f} s (stamps around it are off by that)",
                                     True)
                try:
                    event = self._expose()
                    last_start = event.exposure_start_ns
                except _Removed as exc:
                    self._lost(sink, str(exc))
                    continue
                except _Dropped as exc:
                    if self._stop.is_set():
                        break
                    self.frames_dropped += 1
                    dropped_in_row += 1
                    self._status(sink, f"frame dropped: {exc}", True)
                    if dropped_in_row >= 3:
                        self._lost(sink, f"{dropped_in_row} exposures in a row failed")
                        dropped_in_row = 0
                    continue
                except _TimedOut as exc:
                    self.timeouts += 1
                    timeouts_in_row += 1
                    unhealthy = True
                    self._status(sink, f"exposure timeout: {exc}", False)
                    if timeouts_in_row >= 2:
                        self._lost(sink, f"{timeouts_in_row} exposures in a row timed out")
                        timeouts_in_row = 0
                    continue
                dropped_in_row = timeouts_in_row = 0
                if unhealthy:
                    self._status(sink, "capturing again", True)
                    unhealthy = False
                self.frames_delivered += 1
                sink(event)
            if self.frames is not None and self.frames_delivered >= self.frames:
                self._status(sink, f"{self.frames_delivered} frames captured ({self.frames_dropped} dropped, "
                                   f"{self.timeouts} timeouts, {self.reconnects} reconnects)", False, ended=True)
        except BaseException as exc:  # a bug or an SDK failure not foreseen: say so, end the capture
            self.error = exc
            try:
                self._status(sink, f"capture stopped: {type(exc).__name__}: {exc}", False, ended=True)
            except BaseException:
                pass
        finally:
            self._close()

    def _lost(self, sink: EventSink, why: str) -> None:
        self._close(quiet=True)
        self._status(sink, f"camera disconnected ({why}); reopening", False)

    def _reconnect(self, sink: EventSink) -> bool:
        zw = self._zw
        delay = 0.5
        t_lost = self._clock()
        attempts = 0
        while not self._stop.is_set():
            self._wait(delay)
            if self._stop.is_set():
                return False
            attempts += 1
            try:
                if zw.get_num_cameras() > self.camera_index:
                    self.open()
                    self.reconnects += 1
                    self._status(sink, f"camera reconnected ({self.camera_name}) after {attempts} attempt(s), "
                                       f"{(self._clock() - t_lost) / 1e9:.1f} s", True)
                    return True
            except (zw.ZWO_Error, IndexError, AsiError) as exc:
                self._status(sink, f"reopening the camera failed ({exc}); retrying in {min(delay * 2, self.max_backoff_s):g} s",
                             False)
            delay = min(delay * 2.0, self.max_backoff_s)
        return False

    def _classify(self, exc: BaseException, what: str) -> Exception:
        zw = self._zw
        if isinstance(exc, zw.ZWO_IOError) and getattr(exc, "error_code", None) in _REMOVED_CODES:
            return _Removed(f"{what}: {exc}")
        return _Dropped(f"{what}: {exc}")

    def _expose(self) -> AsiFrameEvent:
        zw, cam = self._zw, self._cam
        clock = self._clock
        exposure_ns = int(round(self.exposure_s * 1e9))
        try:
            t0 = clock()
            cam.start_exposure()
            t1 = clock()
        except zw.ZWO_Error as exc:
            raise self._classify(exc, "ASIStartExposure") from exc
        deadline = t1 + exposure_ns + int(self.timeout_s * 1e9)
        self._wait(self.exposure_s)
        while True:
            if self._stop.is_set():
                self._abort_exposure()
                raise _Dropped("stopped during the exposure")
            try:
                status = cam.get_exposure_status()
            except zw.ZWO_Error as exc:
                raise self._classify(exc, "ASIGetExpStatus") from exc
            if status != zw.ASI_EXP_WORKING:
                break
            if clock() > deadline:
                self._abort_exposure()
                raise _TimedOut(f"no data {self.timeout_s:g} s after the end of a {self.exposure_s:g} s exposure; "
                                "stopped it, starting again")
            self._wait(self.poll_s)
        if status != zw.ASI_EXP_SUCCESS:
            try:
                present = zw.get_num_cameras() > self.camera_index
            except zw.ZWO_Error:
                present = False
            if not present:
                raise _Removed("the exposure failed and the camera is no longer connected")
            raise _Dropped(f"the exposure failed (status {status})")
        buf = bytearray(self.width_px * self.height_px * 2)
        try:
            cam.get_data_after_exposure(buf)
        except zw.ZWO_Error as exc:
            raise self._classify(exc, "ASIGetDataAfterExp") from exc
        received = clock()
        temperature = math.nan
        if "Temperature" in self.controls:
            try:
                temperature = cam.get_control_value(self.controls["Temperature"]["ControlType"])[0] / 10.0
            except zw.ZWO_Error:
                pass  # the next exposure finds out whether the camera is gone
        image = np.frombuffer(buf, dtype="<u2").reshape(self.height_px, self.width_px)
        start_ns = (t0 + t1) // 2 + int(round(self.start_latency_s * 1e9))
        mid_ns = start_ns + exposure_ns // 2 + int(round(self.line_time_s * (self.height_px - 1) / 2.0 * 1e9))
        frame = CameraFrame(mid_ns, image, self.exposure_s, "mono16", self.frame_id, self.frames_delivered)
        return AsiFrameEvent(frame, received, float(temperature), self.clock_source, stamp_bracket_s=(t1 - t0) / 1e9,
                             exposure_start_ns=start_ns, gain=float(self.settings.get("gain", math.nan)),
                             camera=self.camera_name, clock_detail=self.clock_detail)

    def _abort_exposure(self) -> None:
        try:
            self._cam.stop_exposure()
        except self._zw.ZWO_Error:
            pass

    def _close(self, quiet: bool = True) -> None:
        cam, self._cam = self._cam, None
        if cam is None:
            return
        zw = self._zw
        try:
            if self._cooler_on and "CoolerOn" in self.controls:
                cam.set_control_value(self.controls["CoolerOn"]["ControlType"], 0)
        except zw.ZWO_Error:
            pass
        try:
            cam.close()
        except zw.ZWO_Error:
            if not quiet:
                raise


def camera_source(camera_index: int = 0, camera=None, **kw) -> AsiCamera:
    """``starfusion live --camera asi[:INDEX]``: the camera at that index; ``camera`` (a CameraModel of its frames)
    gives the rolling shutter's line time for the stamp. Other keywords go to ``AsiCamera``."""
    if camera is not None and "line_time_s" not in kw:
        kw["line_time_s"] = float(getattr(camera, "line_time_s", 0.0))
    return AsiCamera(camera_index, **kw)


__all__ = ["AsiCamera", "AsiError", "AsiFrameEvent", "camera_source", "SDK_ENV", "find_sdk_library", "import_zwoasi", "list_cameras", "load_sdk",
           "sdk_search_paths"]
