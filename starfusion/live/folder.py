"""Frames written into a folder by other capture software (SharpCap, NINA, KStars/Ekos, FireCapture,
``starfusion capture --folder``) as a live frame ``Source`` (docs/live.md, "Cameras").

The folder is polled (every ``poll_s``; portable, no inotify); a new FITS,
PNG or TIFF file is read once its size and modification time have not
changed for ``settle_s`` (a file still being written is waited for), and a
file that still does not decode is tried again until ``give_up_s``, then
reported and skipped. Hidden files and names ending in .partial, .part, .tmp
or ~ are ignored (what writers use before renaming into place). Files
already there when the source starts are skipped unless
``include_existing``. Images are read by ``starfusion.imageio``.

Each frame's stamp (mid-exposure, UTC) comes from, in this order
(``time_from="auto"``; or only one of "fits", "manifest", "name"):

1. the FITS header: ``DATE-AVG`` (mid-exposure), else ``DATE-BEG`` (start)
   plus half of ``EXPTIME`` (or ``EXPOSURE``), else ``DATE-OBS`` (with
   ``TIME-OBS`` when DATE-OBS holds only the date), which is the START of the
   exposure (``date_obs="start"``, the FITS convention and what most capture
   programs write) or its middle (``date_obs="mid"``); the times are UTC
   (``TIMESYS`` absent or UTC; other time scales are refused);
2. a manifest: a CSV file (``manifest``) with columns ``image`` (file name)
   and ``utc`` (mid-exposure, ISO 8601 with a zone, as ``starfusion fix
   --manifest``) or ``utc_start`` (the start), and optionally
   ``exposure_s``; a file whose row is not there yet is waited for;
3. the file name: ``name_pattern``, a regular expression whose group
   ``utc`` holds the time, basic or extended ISO 8601 (20251124T200001.250Z,
   2025-11-24T20-00-01.250Z, 2025-11-24_20:00:01; read as UTC), taken as the
   start or the middle by ``date_obs`` like DATE-OBS.

A start time needs the exposure time (the header's, the manifest's, or
``exposure_s``) to become a mid-exposure stamp.
"""

from __future__ import annotations

import csv
import gzip
import io
import math
import os
import re
import threading
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from starfusion.errors import InputError, StarfusionError
from starfusion.flightlog.types import CameraFrame
from starfusion.live.events import EventSink, FrameEvent, SourceStatus
from starfusion.timeutil import NS_PER_S, parse_utc_ns

EXTENSIONS = (".fits", ".fit", ".fts", ".fits.gz", ".fit.gz", ".png", ".tif", ".tiff")
TIME_SOURCES = ("auto", "fits", "manifest", "name")
DATE_OBS_MEANINGS = ("start", "mid")
DEFAULT_NAME_PATTERN = (r"(?P<utc>\d{4}-?\d{2}-?\d{2}[T_ ]?\d{2}[-_:]?\d{2}[-_:]?\d{2}(?:[.,]\d{1,9})?Z?)")
_IGNORED_SUFFIXES = (".partial", ".part", ".tmp", "~", ".crdownload")
_NAME_TIME = re.compile(r"^(\d{4})-?(\d{2})-?(\d{2})[T_ ]?(\d{2})[-_:]?(\d{2})[-_:]?(\d{2})(?:[.,](\d{1,9}))?Z?$")


@dataclass(frozen=True)
class FrameTime:
    """A file's stamp: mid-exposure UTC ns, the exposure (NaN if unknown) and where both came from."""

    t_ns: int
    exposure_s: float
    how: str


def _name_time_ns(text: str) -> int:
    m = _NAME_TIME.match(text.strip())
    if not m:
        raise InputError(f"time {text!r} in a file name: write it as 20251124T200001.250Z or 2025-11-24T20-00-01.250Z")
    y, mo, d, h, mi, s, frac = m.groups()
    return parse_utc_ns(f"{y}-{mo}-{d}T{h}:{mi}:{s}{'.' + frac if frac else ''}Z")


def _fits_utc_ns(text: str, card: str) -> int:
    t = str(text).strip()
    if t.endswith("Z"):
        t = t[:-1]
    try:
        return parse_utc_ns(t + "Z")
    except StarfusionError as exc:
        raise InputError(f"FITS {card}={text!r} is not a FITS date-time (YYYY-MM-DDThh:mm:ss[.s])") from exc


def _exposure(header) -> float:
    for key in ("EXPTIME", "EXPOSURE", "EXP_TIME"):
        if key in header:
            try:
                v = float(header[key])
            except (TypeError, ValueError):
                continue
            if math.isfinite(v) and v > 0:
                return v
    return math.nan


def _from_start(start_ns: int, exposure_s: float, what: str) -> int:
    if not (math.isfinite(exposure_s) and exposure_s > 0):
        raise InputError(f"{what} is the exposure's start but the exposure time is unknown: pass exposure_s "
                         "(--exposure-s), or an EXPTIME card / exposure_s column")
    return start_ns + int(round(exposure_s * NS_PER_S / 2))


def fits_frame_time(header, *, date_obs: str = "start", exposure_s: float | None = None) -> FrameTime | None:
    """The stamp from a FITS header (module docstring, 1.); None when it has no date."""
    if date_obs not in DATE_OBS_MEANINGS:
        raise InputError(f"date_obs={date_obs!r}: pass 'start' (DATE-OBS is the exposure's start) or 'mid'")
    timesys = str(header.get("TIMESYS", "UTC")).strip().upper()
    exp = _exposure(header)
    if not math.isfinite(exp) and exposure_s is not None:
        exp = float(exposure_s)
    if timesys not in ("UTC", ""):
        if any(k in header for k in ("DATE-AVG", "DATE-BEG", "DATE-OBS")):
            raise InputError(f"FITS TIMESYS={timesys!r}: only UTC times are read; pass files stamped in UTC")
    if "DATE-AVG" in header:
        return FrameTime(_fits_utc_ns(header["DATE-AVG"], "DATE-AVG"), exp, "FITS DATE-AVG (mid-exposure)")
    if "DATE-BEG" in header:
        return FrameTime(_from_start(_fits_utc_ns(header["DATE-BEG"], "DATE-BEG"), exp, "DATE-BEG"), exp,
                         "FITS DATE-BEG (start) + EXPTIME/2")
    if "DATE-OBS" in header:
        text = str(header["DATE-OBS"]).strip()
        if re.fullmatch(r"\d{4}-\d{2}-\d{2}", text) and "TIME-OBS" in header:
            text = f"{text}T{str(header['TIME-OBS']).strip()}"
        t = _fits_utc_ns(text, "DATE-OBS")
        if date_obs == "mid":
            return FrameTime(t, exp, "FITS DATE-OBS (mid-exposure, as told)")
        return FrameTime(_from_start(t, exp, "DATE-OBS"), exp, "FITS DATE-OBS (start) + EXPTIME/2")
    return None


def _fits_header(data: bytes):
    """The primary header merged with the first image extension's (compressed FITS keep theirs there)."""
    from astropy.io import fits

    if data[:2] == b"\x1f\x8b":
        data = gzip.decompress(data)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with fits.open(io.BytesIO(data), memmap=False, lazy_load_hdus=True) as hdul:
            header = hdul[0].header.copy()
            for hdu in hdul[1:2]:
                for card in hdu.header.cards:
                    if card.keyword not in header and card.keyword not in ("XTENSION", "PCOUNT", "GCOUNT"):
                        header[card.keyword] = card.value
    return header


def _as_frame_image(pixels: np.ndarray, bit_depth: int) -> tuple[np.ndarray, str, bool]:
    """LoadedImage pixels (float32) -> uint8/uint16 and its encoding; True if values had to be rounded or clipped."""
    p = np.nan_to_num(pixels, nan=0.0)
    lo, hi = float(p.min()), float(p.max())
    integral = bool(np.all(p == np.round(p)))
    if bit_depth <= 8 and integral and lo >= 0 and hi <= 255:
        return p.astype(np.uint8), "mono8", False
    if integral and lo >= 0 and hi <= 65535:
        return p.astype(np.uint16), "mono16", False
    return np.clip(np.round(p), 0, 65535).astype(np.uint16), "mono16", True


def _ignored(name: str) -> bool:
    low = name.lower()
    return name.startswith((".", "~")) or low.endswith(_IGNORED_SUFFIXES) or not low.endswith(EXTENSIONS)


@dataclass
class _Pending:
    size: int
    mtime_ns: int
    first_seen: float
    stable_since: float
    last_error: str = ""


class FolderSource:
    """New frame files in ``folder`` as a ``Source`` of FrameEvents (module docstring).

    date_obs: "start" or "mid", what DATE-OBS (and a time in a file name) means. exposure_s: the
    exposure when the files do not say. manifest: CSV of image,utc|utc_start[,exposure_s]. name_pattern:
    regex with a group ``utc``. time_from: "auto", "fits", "manifest" or "name". clock_source: for
    FrameEvent.clock_source (a FITS ``CLOCKSRC`` card wins). clock, sleep, monotonic: for tests.
    ``poll_once(sink)`` scans once (what the thread does every ``poll_s``); returns frames delivered.
    """

    def __init__(
        self,
        folder: str | os.PathLike,
        *,
        date_obs: str = "start",
        exposure_s: float | None = None,
        manifest: str | os.PathLike | None = None,
        name_pattern: str = DEFAULT_NAME_PATTERN,
        time_from: str = "auto",
        include_existing: bool = False,
        settle_s: float = 0.5,
        poll_s: float = 0.2,
        give_up_s: float = 10.0,
        clock_source: str = "host",
        name: str = "folder",
        frame_id: str = "star_camera",
        clock: Callable[[], int] = time.time_ns,
        monotonic: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] | None = None,
    ):
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise InputError(f"frame folder {folder}: not a folder; pass the folder the capture software writes into")
        if date_obs not in DATE_OBS_MEANINGS:
            raise InputError(f"date_obs={date_obs!r}: pass 'start' (DATE-OBS is the exposure's start) or 'mid'")
        if time_from not in TIME_SOURCES:
            raise InputError(f"time_from={time_from!r}: pass one of {', '.join(TIME_SOURCES)}")
        if time_from == "manifest" and manifest is None:
            raise InputError("time_from='manifest': pass the manifest CSV (--manifest FILE)")
        if exposure_s is not None and not (math.isfinite(exposure_s) and exposure_s > 0):
            raise InputError(f"exposure_s={exposure_s!r}: pass seconds > 0")
        try:
            self.name_pattern = re.compile(name_pattern)
        except re.error as exc:
            raise InputError(f"name_pattern {name_pattern!r}: not a regular expression ({exc})") from exc
        if "utc" not in self.name_pattern.groupindex:
            raise InputError(f"name_pattern {name_pattern!r}: needs a group (?P<utc>...) holding the time")
        for label, v in (("settle_s", settle_s), ("poll_s", poll_s), ("give_up_s", give_up_s)):
            if not (math.isfinite(v) and v >= 0):
                raise InputError(f"{label}={v!r}: pass seconds >= 0")
        self.date_obs, self.exposure_s, self.time_from = date_obs, exposure_s, time_from
        self.manifest = None if manifest is None else Path(manifest)
        self.include_existing = include_existing
        self.settle_s, self.poll_s, self.give_up_s = float(settle_s), float(poll_s), float(give_up_s)
        self.clock_source, self.name, self.frame_id = clock_source, name, frame_id
        self._clock, self._monotonic, self._sleep = clock, monotonic, sleep
        self._pending: dict[str, _Pending] = {}
        self._done: set[str] = set()
        self._manifest_rows: dict[str, dict] = {}
        self._manifest_stat: tuple[int, int] | None = None
        self._started = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._rounded_said = False
        self.frames_delivered = 0
        self.files_refused: list[tuple[str, str]] = []
        self.error: BaseException | None = None

    # -- Source -----------------------------------------------------------------------------

    def start(self, sink: EventSink) -> None:
        if self._thread is not None:
            raise InputError(f"{self.name}: already started")
        self._begin()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, args=(sink,), name=f"starfusion-{self.name}", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        t = self._thread
        if t is not None and t is not threading.current_thread():
            t.join(timeout=max(5.0, 2 * self.poll_s))
        self._thread = None

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def _begin(self) -> None:
        if self._started:
            return
        self._started = True
        if not self.include_existing:
            self._done.update(e.name for e in self._scan())

    def _run(self, sink: EventSink) -> None:
        try:
            while not self._stop.is_set():
                self.poll_once(sink)
                if self._sleep is not None:
                    self._sleep(self.poll_s)
                else:
                    self._stop.wait(self.poll_s)
        except BaseException as exc:
            self.error = exc
            sink(SourceStatus(self.name, f"folder watch stopped: {type(exc).__name__}: {exc}", False, self._clock(),
                              ended=True))

    # -- scanning ---------------------------------------------------------------------------

    def _scan(self) -> list[os.DirEntry]:
        try:
            with os.scandir(self.folder) as it:
                return [e for e in it if not _ignored(e.name) and e.is_file()]
        except OSError:
            return []

    def poll_once(self, sink: EventSink) -> int:
        """One scan: files whose size has settled are read and delivered (in stamp order)."""
        self._begin()
        now = self._monotonic()
        ready: list[tuple[int, str, CameraFrame, float, str, bool]] = []
        for entry in sorted(self._scan(), key=lambda e: e.name):
            name = entry.name
            if name in self._done:
                continue
            try:
                st = entry.stat()
            except OSError:
                continue
            p = self._pending.get(name)
            if p is None or (p.size, p.mtime_ns) != (st.st_size, st.st_mtime_ns):
                first = now if p is None else p.first_seen
                self._pending[name] = _Pending(st.st_size, st.st_mtime_ns, first, now, p.last_error if p else "")
                if self.settle_s > 0:
                    continue
                p = self._pending[name]
            if st.st_size == 0 or now - p.stable_since < self.settle_s:
                continue
            try:
                frame, temperature, clock_source, rounded = self._read(entry.path, name)
            except InputError as exc:
                p.last_error = str(exc)
                if now - p.first_seen >= self.give_up_s:
                    self._refuse(sink, name, p.last_error)
                continue
            ready.append((frame.t_ns, name, frame, temperature, clock_source, rounded))
        delivered = 0
        for _, name, frame, temperature, clock_source, rounded in sorted(ready, key=lambda r: (r[0], r[1])):
            if rounded and not self._rounded_said:
                self._rounded_said = True
                sink(SourceStatus(self.name, f"{name}: pixel values are not 16-bit unsigned integers; rounded and "
                                             "clipped to 0..65535 (said once)", True, self._clock()))
            self._done.add(name)
            self._pending.pop(name, None)
            frame = CameraFrame(frame.t_ns, frame.image, frame.exposure_s, frame.encoding, frame.frame_id,
                                self.frames_delivered)
            self.frames_delivered += 1
            delivered += 1
            sink(FrameEvent(frame, self._clock(), temperature, clock_source))
        return delivered

    def _refuse(self, sink: EventSink, name: str, why: str) -> None:
        self._done.add(name)
        self._pending.pop(name, None)
        self.files_refused.append((name, why))
        sink(SourceStatus(self.name, f"frame file {name} skipped: {why}", True, self._clock()))

    # -- one file ---------------------------------------------------------------------------

    def _manifest_row(self, name: str) -> dict | None:
        if self.manifest is None:
            return None
        try:
            st = self.manifest.stat()
        except OSError:
            return None
        key = (st.st_size, st.st_mtime_ns)
        if key != self._manifest_stat:
            try:
                with self.manifest.open(newline="", encoding="utf-8-sig") as f:
                    rows = list(csv.DictReader(f))
            except (OSError, UnicodeDecodeError, csv.Error):
                return None  # being written: read again next time
            self._manifest_rows = {Path((r.get("image") or "").strip()).name: r for r in rows if r.get("image")}
            self._manifest_stat = key
        return self._manifest_rows.get(name)

    def _manifest_time(self, name: str, header_exposure: float) -> FrameTime | None:
        row = self._manifest_row(name)
        if row is None:
            return None
        exp = header_exposure
        text = (row.get("exposure_s") or "").strip()
        if text:
            try:
                exp = float(text)
            except ValueError:
                raise InputError(f"manifest {self.manifest}: exposure_s {text!r} of {name} is not a number") from None
        if not math.isfinite(exp) and self.exposure_s is not None:
            exp = self.exposure_s
        if (row.get("utc") or "").strip():
            return FrameTime(parse_utc_ns(row["utc"].strip()), exp, "manifest utc (mid-exposure)")
        if (row.get("utc_start") or "").strip():
            return FrameTime(_from_start(parse_utc_ns(row["utc_start"].strip()), exp, f"manifest utc_start of {name}"),
                             exp, "manifest utc_start + exposure/2")
        raise InputError(f"manifest {self.manifest}: the row of {name} has no utc (mid-exposure) or utc_start")

    def _name_time(self, name: str, exposure: float) -> FrameTime | None:
        m = self.name_pattern.search(name)
        if m is None or not m.group("utc"):
            return None
        t = _name_time_ns(m.group("utc"))
        if not math.isfinite(exposure) and self.exposure_s is not None:
            exposure = self.exposure_s
        if self.date_obs == "mid":
            return FrameTime(t, exposure, "file name (mid-exposure, as told)")
        return FrameTime(_from_start(t, exposure, f"the time in the name {name}"), exposure, "file name (start) + exposure/2")

    def frame_time(self, name: str, header=None) -> FrameTime:
        """The stamp of file ``name`` (its FITS header if any), by ``time_from``; InputError when there is none."""
        exposure = _exposure(header) if header is not None else math.nan
        order = ("fits", "manifest", "name") if self.time_from == "auto" else (self.time_from,)
        for way in order:
            ft = None
            if way == "fits" and header is not None:
                ft = fits_frame_time(header, date_obs=self.date_obs, exposure_s=self.exposure_s)
            elif way == "manifest":
                ft = self._manifest_time(name, exposure)
            elif way == "name":
                ft = self._name_time(name, exposure)
            if ft is not None:
                if not math.isfinite(ft.exposure_s) and self.exposure_s is not None:
                    ft = FrameTime(ft.t_ns, float(self.exposure_s), ft.how)
                return ft
        waiting = " (its manifest row may not be written yet)" if "manifest" in order and self.manifest else ""
        raise InputError(f"no time for {name}{waiting}: give FITS DATE-OBS/DATE-AVG, a manifest row or a time in the "
                         "name (see docs/live.md, 'Folder source')")

    def _read(self, path: str, name: str) -> tuple[CameraFrame, float, str, bool]:
        from starfusion.imageio import read_image

        try:
            data = Path(path).read_bytes()
        except OSError as exc:
            raise InputError(f"cannot read {name} ({exc.strerror})") from exc
        loaded = read_image(data, name=name)
        header = _fits_header(data) if loaded.format == "fits" else None
        ft = self.frame_time(name, header)
        image, encoding, rounded = _as_frame_image(loaded.pixels, loaded.bit_depth)
        temperature = math.nan
        clock_source = self.clock_source
        if header is not None:
            for key in ("CCD-TEMP", "SENSOR-T", "CCD_TEMP", "TEMPERAT"):
                if key in header:
                    try:
                        temperature = float(header[key])
                        break
                    except (TypeError, ValueError):
                        pass
            if "CLOCKSRC" in header:
                clock_source = str(header["CLOCKSRC"])
        exposure = ft.exposure_s if math.isfinite(ft.exposure_s) else math.nan
        return CameraFrame(ft.t_ns, image, exposure, encoding, self.frame_id), temperature, clock_source, rounded


def folder_source(folder: str | os.PathLike, **kw) -> FolderSource:
    """``starfusion live --camera folder:DIR``: new frames in DIR (keywords: ``FolderSource``'s)."""
    return FolderSource(folder, **kw)


__all__ = ["folder_source", "DATE_OBS_MEANINGS", "DEFAULT_NAME_PATTERN", "EXTENSIONS", "FolderSource", "FrameTime", "TIME_SOURCES",
           "fits_frame_time"]
