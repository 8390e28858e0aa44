"""The folder source: frames other capture software writes into a folder, stamped from FITS headers, a
manifest or the file name; files still being written are waited for."""

import math
import time

import cv2
import numpy as np
import pytest
from astropy.io import fits

from starfusion.errors import InputError
from starfusion.live.events import FrameEvent, SourceStatus
from starfusion.live.folder import FolderSource, fits_frame_time
from starfusion.timeutil import parse_utc_ns

T = "2025-11-24T20:00:01.250000000"
T_NS = parse_utc_ns(T + "Z")


class Mono:
    """A monotonic clock the test moves."""

    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def _fits(path, image=None, **cards):
    hdr = fits.Header()
    for k, v in cards.items():
        hdr[k.replace("_", "-")] = v
    img = np.arange(48, dtype=np.uint16).reshape(6, 8) * 1000 if image is None else image
    fits.PrimaryHDU(img, header=hdr).writeto(path)
    return img


def test_fits_header_times():
    h = fits.Header({"DATE-OBS": T, "EXPTIME": 0.5})
    assert fits_frame_time(h).t_ns == T_NS + 250_000_000  # start + half the exposure
    assert fits_frame_time(h, date_obs="mid").t_ns == T_NS
    h["DATE-AVG"] = "2025-11-24T20:00:02"  # the middle, said outright: wins
    assert fits_frame_time(h).t_ns == parse_utc_ns("2025-11-24T20:00:02Z")
    beg = fits.Header({"DATE-BEG": T, "EXPOSURE": 2.0, "DATE-OBS": "2000-01-01T00:00:00"})
    assert fits_frame_time(beg).t_ns == T_NS + 1_000_000_000
    split = fits.Header({"DATE-OBS": "2025-11-24", "TIME-OBS": "20:00:01.25", "EXPTIME": 1.0})
    assert fits_frame_time(split).t_ns == T_NS + 500_000_000
    with pytest.raises(InputError, match="exposure time is unknown"):
        fits_frame_time(fits.Header({"DATE-OBS": T}))
    assert fits_frame_time(fits.Header({"DATE-OBS": T}), exposure_s=1.0).t_ns == T_NS + 500_000_000
    with pytest.raises(InputError, match="TIMESYS='TT'"):
        fits_frame_time(fits.Header({"DATE-OBS": T, "EXPTIME": 1.0, "TIMESYS": "TT"}))
    assert fits_frame_time(fits.Header({"EXPTIME": 1.0})) is None


def test_new_fits_file_is_delivered_once(tmp_path):
    _fits(tmp_path / "old.fits", DATE_OBS=T, EXPTIME=0.5)
    mono = Mono()
    src = FolderSource(tmp_path, settle_s=0.5, monotonic=mono, clock=lambda: 42)
    got = []
    assert src.poll_once(got.append) == 0  # old.fits was there before: skipped
    img = _fits(tmp_path / "new.fits", DATE_OBS=T, EXPTIME=0.5, CCD_TEMP=-4.5)
    assert src.poll_once(got.append) == 0  # seen, not yet settled
    mono.t += 0.6
    assert src.poll_once(got.append) == 1
    mono.t += 0.6
    assert src.poll_once(got.append) == 0
    (ev,) = got
    assert isinstance(ev, FrameEvent) and ev.received_ns == 42 and ev.sensor_temperature_c == -4.5
    assert ev.frame.t_ns == T_NS + 250_000_000 and ev.frame.exposure_s == 0.5 and ev.frame.index == 0
    assert ev.frame.image.dtype == np.uint16 and ev.frame.encoding == "mono16"
    np.testing.assert_array_equal(ev.frame.image, img)


def test_file_still_being_written_is_waited_for(tmp_path):
    full = tmp_path / "full.fits"
    _fits(full, image=np.full((64, 64), 7, np.uint16), DATE_OBS=T, EXPTIME=0.5)
    data = full.read_bytes()
    full.unlink()
    mono = Mono()
    src = FolderSource(tmp_path, settle_s=0.5, give_up_s=10, monotonic=mono)
    got = []
    src.poll_once(got.append)
    target = tmp_path / "frame.fits"
    n = 4000
    target.write_bytes(data[:n])  # a writer part way through
    for _ in range(3):  # growing: never read
        src.poll_once(got.append)
        mono.t += 0.3
        n += 1000
        target.write_bytes(data[:n])
    src.poll_once(got.append)
    mono.t += 0.6
    src.poll_once(got.append)  # settled but truncated: not decodable yet, tried again later (not refused)
    assert got == [] and src.files_refused == []
    target.write_bytes(data)
    mono.t += 0.1
    src.poll_once(got.append)
    mono.t += 0.6
    src.poll_once(got.append)
    assert len(got) == 1 and int(got[0].frame.image[0, 0]) == 7


def test_a_file_that_never_decodes_is_skipped_and_said(tmp_path):
    mono = Mono()
    src = FolderSource(tmp_path, settle_s=0.1, give_up_s=2.0, monotonic=mono)
    got = []
    src.poll_once(got.append)
    (tmp_path / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    for _ in range(6):
        src.poll_once(got.append)
        mono.t += 0.5
    (status,) = got
    assert isinstance(status, SourceStatus) and "broken.png skipped" in status.message and "PNG" in status.message
    assert src.files_refused[0][0] == "broken.png"


def test_png_and_tiff_stamped_from_the_name_or_a_manifest(tmp_path):
    src = FolderSource(tmp_path, settle_s=0, exposure_s=0.2, manifest=tmp_path / "frames.csv")
    got = []
    src.poll_once(got.append)
    img8 = (np.arange(30, dtype=np.uint8).reshape(5, 6) * 8)
    cv2.imwrite(str(tmp_path / "cam_20251124T200001.250Z.png"), img8)
    img16 = np.arange(30, dtype=np.uint16).reshape(5, 6) * 2000
    cv2.imwrite(str(tmp_path / "shot-0001.tif"), img16)
    (tmp_path / ".hidden_20251124T200001.250Z.png").write_bytes(b"x")
    (tmp_path / "cam_20251124T200005Z.png.partial").write_bytes(b"x")
    src.poll_once(got.append)
    assert [e.frame.encoding for e in got] == ["mono8"]  # the TIFF has no time yet (no manifest row)
    assert got[0].frame.t_ns == T_NS + 100_000_000  # the name's time is the start (date_obs="start") + 0.2 s / 2
    np.testing.assert_array_equal(got[0].frame.image, img8)
    (tmp_path / "frames.csv").write_text("image,utc,exposure_s\nshot-0001.tif,2025-11-24T20:00:03.5Z,1.0\n")
    src.poll_once(got.append)
    assert len(got) == 2 and got[1].frame.t_ns == parse_utc_ns("2025-11-24T20:00:03.5Z")  # manifest utc: mid-exposure
    assert got[1].frame.exposure_s == 1.0 and got[1].frame.encoding == "mono16"
    np.testing.assert_array_equal(got[1].frame.image, img16)


def test_name_times_as_mid_exposure_and_other_patterns(tmp_path):
    src = FolderSource(tmp_path, settle_s=0, date_obs="mid", include_existing=True,
                       name_pattern=r"_(?P<utc>\d{4}-\d\d-\d\d_\d\d-\d\d-\d\d)_")
    cv2.imwrite(str(tmp_path / "Light_2025-11-24_20-00-01_0001.png"), np.zeros((4, 8), np.uint16))
    got = []
    src.poll_once(got.append)
    assert got[0].frame.t_ns == parse_utc_ns("2025-11-24T20:00:01Z")
    with pytest.raises(InputError, match="needs a group"):
        FolderSource(tmp_path, name_pattern=r"\d+")
    with pytest.raises(InputError, match="pass the manifest"):
        FolderSource(tmp_path, time_from="manifest")
    with pytest.raises(InputError, match="not a folder"):
        FolderSource(tmp_path / "nowhere")


def test_frames_of_one_scan_come_in_time_order(tmp_path):
    src = FolderSource(tmp_path, settle_s=0, date_obs="mid")
    got = []
    src.poll_once(got.append)
    for name, t in (("a.fits", "2025-11-24T20:00:03"), ("b.fits", "2025-11-24T20:00:01"), ("c.fits", "2025-11-24T20:00:02")):
        _fits(tmp_path / name, DATE_OBS=t, EXPTIME=1.0)
    src.poll_once(got.append)
    assert [e.frame.t_ns for e in got] == sorted(e.frame.t_ns for e in got)
    assert [e.frame.index for e in got] == [0, 1, 2]


def test_float_fits_is_rounded_and_said_once(tmp_path):
    src = FolderSource(tmp_path, settle_s=0, date_obs="mid")
    got = []
    src.poll_once(got.append)
    _fits(tmp_path / "f.fits", image=np.array([[1.4, 2.6], [-3.0, 70000.0]], np.float32), DATE_OBS=T)
    src.poll_once(got.append)
    status, frame = got
    assert "rounded and clipped" in status.message
    np.testing.assert_array_equal(frame.frame.image, [[1, 3], [0, 65535]])
    assert math.isnan(frame.frame.exposure_s)


def test_the_watching_thread(tmp_path):
    got = []
    src = FolderSource(tmp_path, settle_s=0.05, poll_s=0.02)
    src.start(got.append)
    try:
        _fits(tmp_path / "f.fits", DATE_AVG=T)
        deadline = time.monotonic() + 10
        while not got and time.monotonic() < deadline:
            time.sleep(0.02)
    finally:
        src.stop()
    assert len(got) == 1 and got[0].frame.t_ns == T_NS and not src.running


def test_folder_source_for_the_live_command(tmp_path):
    from starfusion.live.folder import folder_source

    src = folder_source(tmp_path, date_obs="mid")
    assert isinstance(src, FolderSource) and src.name == "folder" and src.date_obs == "mid"
