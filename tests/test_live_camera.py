"""The ZWO ASI camera source and `starfusion capture`, against a fake SDK library object (tests/fake_asi.py)
installed as ``zwoasi.zwolib``: which SDK calls are made, in which order, with which arguments; a camera that
disconnects and comes back; a dropped frame; an exposure timeout; the host clock's source."""

import math
import shutil

import numpy as np
import pytest

from fake_asi import COOLER_ON, EXPOSURE, GAIN, RAW16, TARGET_TEMP, TEMPERATURE, FakeAsiSdk
from starfusion.errors import InputError
from starfusion.live import asi
from starfusion.live.asi import AsiCamera, AsiFrameEvent, find_sdk_library, import_zwoasi, load_sdk
from starfusion.live.events import FrameEvent, SourceStatus
from starfusion.live.hostclock import ClockStepDetector, detect_clock_source, parse_chrony_tracking


@pytest.fixture
def install(monkeypatch):
    zw = import_zwoasi()

    def put(**kw) -> FakeAsiSdk:
        fake = FakeAsiSdk(**kw)
        monkeypatch.setattr(zw, "zwolib", fake)
        return fake

    return put


def _run(fake, frames=2, **kw):
    """Capture ``frames`` frames on the fake's clock; (events, camera, sleeps asked for)."""
    events, sleeps = [], []

    def sleep(s):
        sleeps.append(s)
        fake.sleep(s)

    kw.setdefault("clock_source", "host")
    cam = AsiCamera(0, frames=frames, clock=fake.clock, sleep=sleep, **kw)
    cam.start(events.append)
    assert cam.join(timeout=20)
    cam.stop()
    return events, cam, sleeps


def _frames(events):
    return [e for e in events if isinstance(e, FrameEvent)]


def _statuses(events):
    return [e for e in events if isinstance(e, SourceStatus)]


# -- the SDK library --------------------------------------------------------------------------------------


def test_no_sdk_library_says_what_to_install(monkeypatch, tmp_path):
    monkeypatch.delenv("ZWO_ASI_LIB", raising=False)
    monkeypatch.setattr(asi.ctypes.util, "find_library", lambda name: None)
    monkeypatch.setattr(asi, "sdk_search_paths", lambda: [tmp_path])
    with pytest.raises(InputError, match="ZWO_ASI_LIB=.*libASICamera2") as e:
        find_sdk_library()
    assert "zwoastro.com" in str(e.value) and "asi.rules" in str(e.value)
    monkeypatch.setattr(import_zwoasi(), "zwolib", None)
    with pytest.raises(InputError, match="was not found"):
        load_sdk()


def test_sdk_library_from_the_environment(monkeypatch, tmp_path):
    with pytest.raises(InputError, match=r"ZWO_ASI_LIB=.*nowhere.*no such file"):
        find_sdk_library({"ZWO_ASI_LIB": str(tmp_path / "nowhere.so")})
    sdk = tmp_path / "ASI_linux_mac_SDK_V1.36" / "lib" / asi._arch_dir()
    sdk.mkdir(parents=True)
    lib = sdk / "libASICamera2.so.1.36"
    lib.write_bytes(b"not a library")
    assert find_sdk_library({"ZWO_ASI_LIB": str(lib)}) == str(lib)
    assert find_sdk_library({"ZWO_ASI_LIB": str(tmp_path / "ASI_linux_mac_SDK_V1.36")}) == str(lib)  # the SDK folder
    with pytest.raises(InputError, match="no libASICamera2 in that folder"):
        find_sdk_library({"ZWO_ASI_LIB": str(tmp_path)})
    monkeypatch.setattr(import_zwoasi(), "zwolib", None)
    with pytest.raises(InputError, match="cannot be loaded"):
        load_sdk(lib)


def test_importing_zwoasi_leaves_logging_alone():
    import logging

    root = logging.getLogger()
    handlers = list(root.handlers)
    import_zwoasi()
    assert root.handlers == handlers and not root.filters


# -- what the source asks the SDK -------------------------------------------------------------------------


def test_sdk_calls_in_order_with_their_arguments(install):
    fake = install()
    events, cam, _ = _run(fake, frames=2, exposure_s=0.5, gain=120, binning=2, roi=(8, 4, 640, 480))
    w, h = 640, 480
    open_calls = [
        ("ASIGetNumOfConnectedCameras", ()), ("ASIGetNumOfConnectedCameras", ()),  # ours, then zwoasi.Camera's check
        ("ASIOpenCamera", (0,)), ("ASIInitCamera", (0,)),
        ("ASIGetCameraProperty", ("out", 0)), ("ASIGetNumOfControls", (0, "out")),
        *[("ASIGetControlCaps", (0, i, "out")) for i in range(7)],
        ("ASIGetCameraProperty", ("out", 0)), ("ASIGetROIFormat", (0, "out", "out", "out", "out")),  # set_roi
        ("ASIGetCameraProperty", ("out", 0)), ("ASISetROIFormat", (0, w, h, 2, RAW16)), ("ASISetStartPos", (0, 8, 4)),
        ("ASISetControlValue", (0, EXPOSURE, 500_000, 0)), ("ASISetControlValue", (0, GAIN, 120, 0)),
        ("ASIGetROIFormat", (0, "out", "out", "out", "out")), ("ASIGetStartPos", (0, "out", "out")),
        ("ASIGetControlValue", (0, GAIN, "out", "out")),
    ]
    assert fake.calls[:len(open_calls)] == open_calls
    frame_calls = [("ASIStartExposure", (0, 0)), ("ASIGetExpStatus", (0, "out")),
                   ("ASIGetDataAfterExp", (0, ("buf", w * h * 2), w * h * 2)),
                   ("ASIGetControlValue", (0, TEMPERATURE, "out", "out"))]
    rest = [c for c in fake.calls[len(open_calls):]]
    squeezed = [c for i, c in enumerate(rest) if not (c[0] == "ASIGetExpStatus" and rest[i - 1][0] == "ASIGetExpStatus")]
    assert squeezed == frame_calls * 2 + [("ASICloseCamera", (0,))]
    # the status is polled after the exposure, not before it: the first poll comes exposure_s after the start
    assert fake.names().count("ASIGetExpStatus") == 2
    assert cam.settings["gain"] == 120 and cam.roi == (8, 4, 640, 480) and (cam.width_px, cam.height_px) == (w, h)
    assert fake.values[EXPOSURE] == 500_000


def test_frames_are_stamped_at_mid_exposure_from_the_host_clock(install):
    fake = install(start_call_ns=400_000)
    t0 = fake.clock()
    events, cam, _ = _run(fake, frames=2, exposure_s=0.25, line_time_s=10e-6, start_latency_s=0.002)
    f0, f1 = _frames(events)
    assert isinstance(f0, AsiFrameEvent)
    h = cam.height_px
    # host clock before the call t0, after it t0 + 0.4 ms: start = middle + latency; stamp = + exposure/2 + centre row
    start = t0 + 200_000 + 2_000_000
    assert f0.exposure_start_ns == start
    assert f0.frame.t_ns == start + 125_000_000 + round(10e-6 * (h - 1) / 2 * 1e9)
    assert f0.stamp_bracket_s == pytest.approx(400e-6)
    assert f0.received_ns > f0.frame.t_ns + 125_000_000  # after the exposure's end
    assert f0.sensor_temperature_c == 21.5 and f0.clock_source == "host" and f0.camera == "ZWO ASI178MM"
    assert f0.frame.image.dtype == np.uint16 and f0.frame.image.shape == (2080, 3096)
    np.testing.assert_array_equal(f0.frame.image, fake.image(0))
    np.testing.assert_array_equal(f1.frame.image, fake.image(1))
    assert (f0.frame.index, f1.frame.index) == (0, 1) and f0.frame.exposure_s == 0.25 and f0.frame.encoding == "mono16"
    last = _statuses(events)[-1]
    assert last.ended and "2 frames captured" in last.message


def test_cooler_set_point_and_a_camera_without_a_cooler(install):
    fake = install(cooler=True)
    events, cam, _ = _run(fake, frames=1, target_temp_c=-10)
    sets = [c[1] for c in fake.calls if c[0] == "ASISetControlValue"]
    assert (0, TARGET_TEMP, -10, 0) in sets and (0, COOLER_ON, 1, 0) in sets
    assert sets[-1] == (0, COOLER_ON, 0, 0)  # off again when the camera is closed
    assert cam.settings["target_temp_c"] == -10
    fake = install(cooler=False)
    events, cam, _ = _run(fake, frames=1, target_temp_c=-10)
    assert "has no cooler" in _statuses(events)[0].message
    assert all(c[1][1] != TARGET_TEMP for c in fake.calls if c[0] == "ASISetControlValue")


@pytest.mark.parametrize("kw,message", [
    ({"gain": 9999}, r"gain=9999: the camera ZWO ASI178MM takes 0 to 510"),
    ({"binning": 5}, r"binning=5: the camera ZWO ASI178MM supports \[1, 2, 3, 4\]"),
    ({"roi": (0, 0, 642, 480)}, r"width a multiple of 8"),
    ({"roi": (1200, 0, 640, 480), "binning": 2}, r"x \+ width <= 1548"),
])
def test_settings_the_camera_refuses(install, kw, message):
    fake = install()
    with pytest.raises(InputError, match=message):
        AsiCamera(0, clock=fake.clock, sleep=fake.sleep, clock_source="host", **kw).open()
    assert fake.calls[-1] == ("ASICloseCamera", (0,))  # opened, refused, closed


def test_no_camera_at_that_index(install):
    fake = install()
    with pytest.raises(InputError, match=r"camera index 1: 1 ZWO camera\(s\) connected: pass --camera-index 0..0"):
        AsiCamera(1, clock_source="host").open()
    fake.connected, fake._polls_left = False, 99
    with pytest.raises(InputError, match="0 ZWO camera.*udev"):
        AsiCamera(0, clock_source="host").open()


def test_a_camera_the_sdk_cannot_open(install):
    install(fail_opens=1)
    with pytest.raises(asi.AsiError, match="cannot open it.*General error"):
        AsiCamera(0, clock_source="host").open()


# -- health -------------------------------------------------------------------------------------------------


def test_camera_disconnects_and_comes_back(install):
    fake = install(script={1: "unplug"}, unplugged_polls=2)
    events, cam, sleeps = _run(fake, frames=3, exposure_s=0.3)
    frames, statuses = _frames(events), _statuses(events)
    assert len(frames) == 3 and [f.frame.index for f in frames] == [0, 1, 2]
    lost = next(s for s in statuses if "disconnected" in s.message)
    back = next(s for s in statuses if "reconnected" in s.message)
    assert not lost.healthy and "Camera removed" in lost.message and back.healthy and "3 attempt(s)" in back.message
    assert statuses.index(lost) < statuses.index(back)
    assert cam.reconnects == 1
    # closed, then polled with backoff (0.5, 1, 2 s) until it is on the bus again, opened and configured as before
    names = fake.names()
    k = names.index("ASICloseCamera")
    assert names[k + 1:k + 4] == ["ASIGetNumOfConnectedCameras"] * 3
    assert names[k + 4:k + 8] == ["ASIGetNumOfConnectedCameras", "ASIGetNumOfConnectedCameras", "ASIOpenCamera",
                                  "ASIInitCamera"]
    assert [0.5, 1.0, 2.0] in [sleeps[i:i + 3] for i in range(len(sleeps))]  # the backoff, nothing in between
    assert sum(1 for c in fake.calls if c == ("ASISetROIFormat", (0, 3096, 2080, 1, RAW16))) == 2
    assert frames[1].frame.t_ns - frames[0].frame.t_ns > 3.5e9  # the time it was away


def test_reopening_that_fails_is_tried_again(install):
    fake = install(script={1: "unplug"}, unplugged_polls=0)
    fake_open = fake.ASIOpenCamera

    def open_camera(cid):  # after the unplug, the first reopen fails
        if fake.exposures > 1 and not getattr(fake, "_failed_once", False):
            fake._failed_once = True
            fake.fail_opens = 1
        return fake_open(cid)

    fake.ASIOpenCamera = open_camera
    events, cam, _ = _run(fake, frames=2)
    messages = [s.message for s in _statuses(events)]
    failed = next(m for m in messages if m.startswith("reopening the camera failed"))
    assert "General error" in failed and "retrying in 1 s" in failed  # after 0.5 s: 1 s next
    assert any(m.startswith("camera reconnected") and "2 attempt(s)" in m for m in messages)
    assert len(_frames(events)) == 2


def test_dropped_frame(install):
    fake = install(script={1: "fail"})
    events, cam, _ = _run(fake, frames=3)
    frames, statuses = _frames(events), _statuses(events)
    assert len(frames) == 3 and cam.frames_dropped == 1 and fake.exposures == 4
    dropped = [s for s in statuses if s.message.startswith("frame dropped")]
    assert len(dropped) == 1 and dropped[0].healthy and "exposure failed" in dropped[0].message
    np.testing.assert_array_equal(frames[1].frame.image, fake.image(2))  # exposure 1 gave nothing
    assert fake.names().count("ASIGetDataAfterExp") == 3 and cam.reconnects == 0
    # a failed exposure: is the camera still there? (yes: a dropped frame, not a disconnect)
    k = fake.names().index("ASIStartExposure", fake.names().index("ASIGetDataAfterExp"))
    assert fake.names()[k:k + 4] == ["ASIStartExposure", "ASIGetExpStatus", "ASIGetNumOfConnectedCameras", "ASIStartExposure"]


def test_three_failed_exposures_in_a_row_reopen_the_camera(install):
    fake = install(script={1: "fail", 2: "fail", 3: "fail"})
    events, cam, _ = _run(fake, frames=2)
    assert cam.frames_dropped == 3 and cam.reconnects == 1
    assert any("3 exposures in a row failed" in s.message for s in _statuses(events))


def test_exposure_timeout(install):
    fake = install(script={1: "timeout"})
    events, cam, _ = _run(fake, frames=2, exposure_s=0.5, timeout_s=1.0)
    frames, statuses = _frames(events), _statuses(events)
    assert len(frames) == 2 and cam.timeouts == 1 and cam.reconnects == 0
    timeout = next(s for s in statuses if "timeout" in s.message)
    assert not timeout.healthy and "1 s after the end of a 0.5 s exposure" in timeout.message
    assert statuses[statuses.index(timeout) + 1].message == "capturing again"
    calls = fake.calls
    k = [i for i, c in enumerate(calls) if c[0] == "ASIStopExposure"]
    assert len(k) == 1 and calls[k[0] + 1] == ("ASIStartExposure", (0, 0))  # stopped, then started again
    # gave up 1.5 s after the start (0.5 s exposure + 1 s), not before
    starts = [i for i, c in enumerate(calls) if c[0] == "ASIStartExposure"]
    assert len(starts) == 3


def test_two_timeouts_in_a_row_reopen_the_camera(install):
    fake = install(script={0: "timeout", 1: "timeout"})
    events, cam, _ = _run(fake, frames=1, exposure_s=0.1, timeout_s=0.5)
    assert cam.timeouts == 2 and cam.reconnects == 1 and len(_frames(events)) == 1
    assert any("2 exposures in a row timed out" in s.message for s in _statuses(events))


def test_stop_ends_the_capture_and_closes_the_camera(install):
    fake = install(real_time=True)
    events = []
    cam = AsiCamera(0, exposure_s=0.05, clock_source="host")
    cam.start(events.append)
    import time

    deadline = time.monotonic() + 10
    while len(_frames(events)) < 2 and time.monotonic() < deadline:
        time.sleep(0.01)
    cam.stop()
    assert not cam.running and fake.calls[-1] == ("ASICloseCamera", (0,)) and len(_frames(events)) >= 2
    stamps = [f.frame.t_ns for f in _frames(events)]
    assert stamps == sorted(stamps)


# -- the host clock ----------------------------------------------------------------------------------------

CHRONY_PPS = """Reference ID    : 50505300 (PPS)
Stratum         : 1
Ref time (UTC)  : Mon Nov 24 20:00:00 2025
System time     : 0.000000812 seconds slow of NTP time
Last offset     : -0.000000345 seconds
RMS offset      : 0.000000501 seconds
Frequency       : 7.123 ppm fast
Residual freq   : -0.001 ppm
Skew            : 0.012 ppm
Root delay      : 0.000000001 seconds
Root dispersion : 0.000011234 seconds
Update interval : 16.0 seconds
Leap status     : Normal
"""


def test_chrony_tracking_is_read():
    info = parse_chrony_tracking(CHRONY_PPS)
    assert info.source == "chrony+pps" and "PPS" in info.detail and "stratum 1" in info.detail
    assert info.max_error_s == pytest.approx(0.000000812 + 0.000011234 + 0.0000000005)
    gps = parse_chrony_tracking(CHRONY_PPS.replace("50505300 (PPS)", "47505300 (GPS)"))
    assert gps.source == "chrony+gnss"
    ntp = parse_chrony_tracking(CHRONY_PPS.replace("50505300 (PPS)", "C0A80001 (192.168.0.1)"))
    assert ntp.source == "chrony+ntp"
    lost = parse_chrony_tracking(CHRONY_PPS.replace("50505300 (PPS)", "00000000 ()").replace("Normal", "Not synchronised"))
    assert lost.source == "chrony-unsynced" and math.isnan(lost.max_error_s)
    assert parse_chrony_tracking("") is None


def test_clock_source_detection_falls_back():
    answers = {"chronyc": CHRONY_PPS}
    assert detect_clock_source(lambda argv: answers.get(argv[0], "")).source == "chrony+pps"
    assert detect_clock_source(lambda argv: "yes\n" if argv[0] == "timedatectl" else "").source == "ntp"
    assert detect_clock_source(lambda argv: "").source == "host"


def test_clock_steps_are_noticed():
    real = iter([10_000, 10_500, 2_010_600]).__next__
    mono = iter([0, 400, 500]).__next__
    d = ClockStepDetector(threshold_s=0.001, realtime=real, monotonic=mono)
    assert d.check() == 0.0 and d.check() == 0.0  # 100 ns of slew
    assert d.check() == pytest.approx(0.002)  # offset 10100 -> 2010100 ns


# -- starfusion capture ---------------------------------------------------------------------------------------


def test_capture_command_writes_a_flight_log_and_fits_files(install, tmp_path, capsys):
    from astropy.io import fits

    from starfusion.cli import main
    from starfusion.flightlog import read_flight_log
    from starfusion.live.folder import FolderSource

    fake = install(real_time=True, cooler=True, script={1: "fail"})
    out, folder = tmp_path / "frames.mcap", tmp_path / "fits"
    rc = main(["capture", "-o", str(out), "--folder", str(folder), "--exposure-s", "0.02", "--frames", "3", "--binning",
               "2", "--roi", "8,4,640,480", "--target-temp-c", "-10", "--gain", "120", "--focal-px", "1000",
               "--clock-source", "chrony+pps"])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    assert "3 frames" in captured.out and "1 dropped" in captured.out
    assert "frame dropped" in captured.err
    log = read_flight_log(out)
    assert log.n_frames == 3 and np.all(log.frame_exposures_s == 0.02)
    assert log.camera_info.width_px == 640 and log.camera_info.K[0, 0] == 1000.0
    meta = log.metadata["starfusion.capture"]
    assert meta["status"] == "complete" and meta["camera"] == "ZWO ASI178MM" and meta["clock_source"] == "chrony+pps"
    import json

    rows = {int(k): json.loads(v) for k, v in log.metadata["starfusion.capture.frames"].items()}
    assert sorted(rows) == list(log.frame_times_ns)
    assert all(r["sensor_temperature_c"] == 21.5 and r["clock_source"] == "chrony+pps" for r in rows.values())
    assert "frame dropped" in next(iter(log.metadata["starfusion.capture.status"].values()))
    images = [f.image for f in log.frames()]
    np.testing.assert_array_equal(images[0], fake.image(0))
    # the FITS files: DATE-OBS = DATE-AVG = mid-exposure; the folder source reads the same stamps back
    files = sorted(folder.glob("*.fits"))
    assert len(files) == 3
    h = fits.getheader(files[0])
    assert h["EXPTIME"] == 0.02 and h["CCD-TEMP"] == 21.5 and h["XBINNING"] == 2 and h["SET-TEMP"] == -10
    assert h["DATE-OBS"] == h["DATE-AVG"] and h["INSTRUME"] == "ZWO ASI178MM" and h["CLOCKSRC"] == "chrony+pps"
    np.testing.assert_array_equal(fits.getdata(files[0]), images[0])
    src = FolderSource(folder, include_existing=True, settle_s=0)
    got = []
    src.poll_once(got.append)
    assert [e.frame.t_ns for e in got] == list(log.frame_times_ns)
    assert all(e.clock_source == "chrony+pps" and e.sensor_temperature_c == 21.5 for e in got)


def test_capture_without_intrinsics_writes_uncalibrated_camera_info(install, tmp_path, capsys):
    from starfusion.cli import main
    from starfusion.flightlog import read_flight_log

    install(real_time=True)
    out = tmp_path / "f.mcap"
    assert main(["capture", "-o", str(out), "--exposure-s", "0.01", "--frames", "1", "--binning", "4", "--quiet"]) == 0
    assert "camera_info is uncalibrated" in capsys.readouterr().err
    info = read_flight_log(out).camera_info
    assert not info.is_calibrated and (info.width_px, info.height_px) == (768, 520)


def test_capture_with_a_full_sensor_camera_file(install, tmp_path):
    import json

    from starfusion.camera import CameraModel
    from starfusion.cli import main
    from starfusion.flightlog import read_flight_log

    install(real_time=True)
    full = CameraModel.from_focal(3096, 2080, 6667.0, 1550.0, 1035.0, dist_coeffs=(-0.05, 0, 0, 0, 0), line_time_s=7.7e-6)
    cam_file = tmp_path / "camera.json"
    cam_file.write_text(json.dumps(full.to_dict()))
    out = tmp_path / "f.mcap"
    assert main(["capture", "-o", str(out), "--exposure-s", "0.01", "--frames", "1", "--binning", "2", "--roi",
                 "100,50,640,480", "--camera-file", str(cam_file), "--quiet"]) == 0
    model = read_flight_log(out).camera_info.to_camera_model()
    # the same star: sensor pixel u (unbinned) is binned pixel (u - 0.5) / 2 - roi origin
    ray = full.pixels_to_rays_cam(np.array([[1000.5, 700.5]]))
    np.testing.assert_allclose(model.rays_cam_to_pixels(ray), [[(1000.5 - 0.5) / 2 - 100, (700.5 - 0.5) / 2 - 50]], atol=1e-9)
    assert model.line_time_s == pytest.approx(2 * 7.7e-6)


def test_capture_refuses_a_camera_file_of_another_size(install, tmp_path):
    import json

    from starfusion.camera import CameraModel
    from starfusion.cli import main

    install(real_time=True)
    cam_file = tmp_path / "camera.json"
    cam_file.write_text(json.dumps(CameraModel.from_focal(1000, 800, 3000.0).to_dict()))
    assert main(["capture", "-o", str(tmp_path / "f.mcap"), "--frames", "1", "--camera-file", str(cam_file)]) == 2
    assert not list(tmp_path.glob("f*.mcap"))


def test_capture_needs_an_output():
    from starfusion.cli import main

    assert main(["capture", "--frames", "1"]) == 2


def test_interrupted_capture_leaves_a_readable_log(install, tmp_path):
    from starfusion.flightlog import read_flight_log
    from starfusion.flightlog.writer import FlightLogWriter
    from starfusion.live.capture import record_frames

    fake = install()
    path, copy = tmp_path / "f.partial.mcap", tmp_path / "copy.mcap"
    cam = AsiCamera(0, exposure_s=0.1, clock=fake.clock, sleep=fake.sleep, clock_source="host", binning=4)
    seen = []

    def on_event(ev):
        if isinstance(ev, FrameEvent):
            seen.append(ev)
            if len(seen) == 3:
                shutil.copyfile(path, copy)  # the file as a power cut would leave it: no summary, no footer
                raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        with FlightLogWriter(path) as w:
            record_frames(cam, writer=w, on_event=on_event, metadata={"camera": "fake"})
    cut = read_flight_log(copy)
    assert cut.n_frames == 2 and len(cut.metadata["starfusion.capture.frames"]) == 2  # every frame written so far
    whole = read_flight_log(path)
    assert whole.n_frames == 2 and whole.metadata["starfusion.capture"]["status"] == "interrupted"
    assert not cam.running


def test_camera_source_for_the_live_command(install):
    from starfusion.camera import CameraModel

    fake = install()
    cam = asi.camera_source(0, CameraModel.from_focal(3096, 2080, 6667.0, line_time_s=7.7e-6), clock=fake.clock,
                            sleep=fake.sleep, clock_source="host", frames=1)
    assert cam.line_time_s == 7.7e-6 and cam.name == "asi"
    events = []
    cam.start(events.append)
    assert cam.join(10) and len(_frames(events)) == 1 and _statuses(events)[-1].ended
