"""The simulated camera: the simulator's frames for a simulated flight, rendered on the fly and delivered
paced by a (fake) clock; from a fixed site; render times measured."""

import numpy as np
import pytest

from starfusion.errors import InputError
from starfusion.live.events import FrameEvent, SourceStatus
from starfusion.live.sim_camera import SimulatedCamera
from starfusion.strapdown import rotation_angle_rad
from starfusion.timeutil import parse_utc_ns

NS = 1_000_000_000


class FakeClock:
    def __init__(self, t_ns=5 * 10**17):
        self.t = t_ns
        self.sleeps = []

    def __call__(self):
        return self.t

    def sleep(self, s):
        self.sleeps.append(s)
        self.t += int(s * NS)


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    from starfusion.flightlog import read_flight_log
    from starfusion.sim.simulate import SimulationConfig, simulate_flight

    path = tmp_path_factory.mktemp("simcam") / "flight.mcap"
    simulate_flight(SimulationConfig(profile="small_drone", duration_s=3.0, binning=2, seed=5, workers=1,
                                     start_utc_ns=parse_utc_ns("2025-11-24T20:00:00Z")), path, progress=None)
    return read_flight_log(path)


def _run(cam, clock):
    events = []
    cam.start(events.append)
    assert cam.join(timeout=120)
    cam.stop()
    return [e for e in events if isinstance(e, FrameEvent)], [e for e in events if isinstance(e, SourceStatus)]


def test_frames_of_a_simulated_log_are_the_simulators(flight):
    clock = FakeClock()
    cam = SimulatedCamera.from_log(flight, frames=2, clock=clock, sleep=clock.sleep)
    assert "rebuilt" in cam.description
    wall0 = clock.t
    frames, statuses = _run(cam, clock)
    logged = list(flight.frames())
    assert len(frames) == 2
    for ev in frames:
        f = logged[ev.frame.index]
        assert ev.frame.t_ns == f.t_ns  # the log's stamp (its simulated clock error included)
        np.testing.assert_array_equal(ev.frame.image, f.image)  # bit for bit
        assert ev.frame.exposure_s == f.exposure_s and ev.clock_source == "simulated"
    # paced: flight time runs from the log's first IMU sample at wall0; a frame arrives when its last row is read
    true_t = flight.truth.metadata["frame_true_t_ns"]
    t0 = int(flight.imu.t_ns[0])
    readout = cam.camera.readout_time_s
    for ev, t in zip(frames, true_t):
        due = wall0 + (t + int((0.5 + readout) / 2 * NS)) - t0
        assert ev.received_ns == pytest.approx(due, abs=1)  # the fake sleeps exactly; host (wall) time
    assert cam.wall_of(t0) == wall0 and cam.start_sim_ns == t0
    assert statuses[-1].ended and "2 frames delivered" in statuses[-1].message
    # the render time is measured and reported (the first render, with the catalogue, separately)
    assert len(cam.render_times_s) == 1 and cam.warm_up_s > 0
    assert any("frames rendered" in s.message and "s each" in s.message for s in statuses)


def test_logged_truth_is_close_to_the_exact_trajectory(flight):
    exact = SimulatedCamera.from_log(flight)
    logged = SimulatedCamera.from_log(flight, truth="logged")
    assert "interpolated" in logged.description
    for a, b in zip(exact.shots, logged.shots):
        sa, sb = exact.scene(a), logged.scene(b)
        # /truth/state at 10 Hz, geodesic in between: the drone's attitude to a few arcsec, its position to mm
        assert np.degrees(rotation_angle_rad(sa["enu_R_cam"], sb["enu_R_cam"])) * 3600 < 30
        assert abs(sa["latitude_deg"] - sb["latitude_deg"]) * 111e3 < 0.01 and abs(sa["height_m"] - sb["height_m"]) < 0.01
        assert np.abs(sa["rotation_path_cam_rad"] - sb["rotation_path_cam_rad"]).max() < np.radians(30 / 3600)
        assert a.stamp_ns == b.stamp_ns and a.true_t_ns == b.true_t_ns


def test_speed_and_a_late_start(flight):
    clock = FakeClock()
    cam = SimulatedCamera.from_log(flight, start_s=1.0, speed=4.0, clock=clock, sleep=clock.sleep)
    assert [s.true_t_ns for s in cam.shots] == flight.truth.metadata["frame_true_t_ns"][1:]
    wall0 = clock.t
    frames, _ = _run(cam, clock)
    assert len(frames) == 2
    gap = frames[1].received_ns - frames[0].received_ns
    assert gap == pytest.approx(NS / 4, abs=2)  # 1 s of flight in 0.25 s
    assert frames[0].received_ns - wall0 == pytest.approx((0.5 + cam.camera.readout_time_s) / 4 * NS, abs=2)


def test_frames_too_late_are_dropped(flight):
    clock = FakeClock()
    cam = SimulatedCamera.from_log(flight, clock=clock, sleep=clock.sleep, start_wall_ns=clock.t - 10 * NS)
    frames, statuses = _run(cam, clock)
    # wall time is 10 s past the start: the first frame (rendered in start()) is delivered, the rest are long due
    assert len(frames) == 1 and cam.frames_dropped == 2
    assert sum("dropped: rendering is" in s.message and not s.healthy for s in statuses) == 2


def test_a_fixed_camera_at_a_site():
    clock = FakeClock()
    t0 = parse_utc_ns("2025-11-24T21:00:00Z")
    cam = SimulatedCamera.fixed(47.0, 8.0, start_utc_ns=t0, frame_rate_hz=2.0, exposure_s=0.2, frames=2,
                                clock=clock, sleep=clock.sleep)
    frames, statuses = _run(cam, clock)
    assert [f.frame.t_ns for f in frames] == [t0, t0 + NS // 2]
    assert frames[0].frame.image.shape == (1040, 1548) and frames[0].frame.image.dtype == np.uint16
    assert frames[0].frame.image.max() > 5 * np.median(frames[0].frame.image)  # stars
    assert not np.array_equal(frames[0].frame.image, frames[1].frame.image)
    # a 2x2-binned frame renders in well under a second (the first, with the catalogue, excepted)
    assert cam.render_times_s and max(cam.render_times_s) < 2.0
    with pytest.raises(InputError, match="rotation"):
        SimulatedCamera.fixed(47.0, 8.0, start_utc_ns=t0, enu_R_cam=np.ones((3, 3)))


def test_from_log_refuses_logs_without_truth(flight, tmp_path):
    from dataclasses import replace

    from starfusion.flightlog.types import TruthStream

    with pytest.raises(InputError, match="no simulator truth"):
        SimulatedCamera.from_log(replace(flight, truth=TruthStream.empty()))
    with pytest.raises(InputError, match="truth="):
        SimulatedCamera.from_log(flight, truth="maybe")


def test_following_a_replays_clock(flight):
    """``starfusion live --replay F --camera sim``: the camera takes the replay's t0, wall start and speed."""
    import threading
    from types import SimpleNamespace

    from starfusion.live.sim_camera import sim_camera_source

    clock = FakeClock()
    replay = SimpleNamespace(t0_ns=int(flight.imu.t_ns[0]), wall0_ns=None, speed=2.0)
    cam = sim_camera_source(flight, replay=replay, frames=1, clock=clock, sleep=clock.sleep)
    events = []
    cam.start(events.append)  # before the replay has started: the camera waits for its clock
    wall0 = clock.t + 10**6 * NS  # ahead of the fake clock, which the waiting camera moves on
    threading.Timer(0.05, lambda: setattr(replay, "wall0_ns", wall0)).start()
    assert cam.join(timeout=60)
    (frame,) = [e for e in events if isinstance(e, FrameEvent)]
    t = flight.truth.metadata["frame_true_t_ns"][0] + int((0.5 + cam.camera.readout_time_s) / 2 * NS)
    assert frame.received_ns == pytest.approx(wall0 + (t - replay.t0_ns) / 2, abs=2)
    assert cam.speed == 2.0 and cam.wall_of(replay.t0_ns) == wall0
