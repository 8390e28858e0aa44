"""The live path: the incremental estimator against run_fusion, the session's threads, health, the record."""

from __future__ import annotations

import threading
import time
import warnings

import numpy as np
import pytest

from starfusion.cli import main
from starfusion.flightlog import read_flight_log
from starfusion.fusion import FusionConfig
from starfusion.fusion.flightlog_fusion import fuse_flight_log
from starfusion.live.estimator import MAX_PENDING_FRAMES, LiveEstimator
from starfusion.live.events import BaroBatch, FrameEvent, ImuBatch, SourceStatus
from starfusion.live.replay import ReplaySource
from starfusion.live.session import LiveSession


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    path = tmp_path_factory.mktemp("live") / "flight.mcap"
    assert main(["simulate", "-o", str(path), "--profile", "small_drone", "--duration-s", "12", "--binning", "2",
                 "--seed", "61", "--workers", "2"]) == 0
    return path, read_flight_log(path)


def feed(est: LiveEstimator, events) -> None:
    for _, ev in events:
        if isinstance(ev, ImuBatch):
            est.add_imu(ev.t_ns, ev.accel_body_m_s2, ev.gyro_body_rad_s)
        elif isinstance(ev, BaroBatch):
            est.add_baro(ev.t_ns, ev.pressure_pa, ev.variance_pa2)
        elif isinstance(ev, FrameEvent):
            est.add_frame(ev.frame)
        est.advance()
    est.finish()


def test_samples_fed_as_they_arrive_give_run_fusions_online_states(flight):
    """The same keyframes, frames and IMU: bit-identical states (the live estimator is run_fusion, incremental)."""
    _, log = flight
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res, _ = fuse_flight_log(log, FusionConfig(), smooth=False)
        est = LiveEstimator(FusionConfig(), log.camera_info.to_camera_model(), log.require_mounting().body_R_cam)
        feed(est, ReplaySource(log).events())
    live = {s.t_ns: s for s in est.est.graph.states}
    frames = set(int(t) for t in log.frame_times_ns)
    matched = [k for k, t in enumerate(res.online.t_ns) if int(t) in frames]
    assert len(matched) >= log.n_frames - 1 and all(int(res.online.t_ns[k]) in live for k in matched)
    for k in matched:
        s = live[int(res.online.t_ns[k])]
        np.testing.assert_array_equal(s.position_ecef_m, res.online.position_ecef_m[k])
        np.testing.assert_array_equal(s.cov_position_ecef_m2, res.online.cov_position_ecef_m2[k])
    assert {d.outcome for d in est.done} == {"used"}
    # carried forward by the IMU between keyframes: continuous with the next keyframe
    st = est.state_at(int(log.imu.t_ns[-1]))
    assert st.valid and np.isfinite(st.horizontal_sigma_m) and st.horizontal_sigma_m >= np.sqrt(
        np.trace(res.online.cov_position_ecef_m2[-1])) * 0.5


def test_an_estimator_behind_drops_the_oldest_frames_and_keeps_the_imu(flight):
    _, log = flight
    est = LiveEstimator(FusionConfig(), log.camera_info.to_camera_model(), log.require_mounting().body_R_cam)
    frames = list(log.frames(0, MAX_PENDING_FRAMES + 2))
    for f in frames:
        est.add_frame(f)
    dropped = [d for d in est.done if d.outcome == "dropped"]
    assert [d.t_ns for d in dropped] == [int(f.t_ns) for f in frames[:2]]
    assert len(est.pending) == MAX_PENDING_FRAMES
    assert not est.state_at(int(frames[0].t_ns)).valid  # no IMU, no estimate: said, not guessed


class ListSink:
    name = "list"

    def __init__(self):
        self.states, self.closed = [], False

    def send(self, state):
        self.states.append(state)

    def close(self):
        self.closed = True


class GapSource:
    """A replay whose IMU stops for ``gap_s`` (wall) after ``after_s`` of flight: a silent IMU."""

    name = "gappy"

    def __init__(self, log, speed, after_s, gap_s):
        self.replay = ReplaySource(log, speed=speed)
        self.after_ns, self.gap_s = int(log.imu.t_ns[0] + after_s * 1e9), gap_s
        self._stop = threading.Event()

    def start(self, sink):
        def run():
            gapped = False
            for t, ev in self.replay.events():
                if self._stop.is_set():
                    return
                if not gapped and t > self.after_ns:
                    gapped = True
                    time.sleep(self.gap_s)
                wait = (self.replay.wall_of(t) - time.time_ns()) / 1e9
                if wait > 0:
                    time.sleep(wait)
                sink(ev)
            sink(SourceStatus(self.name, "done", False, ended=True))

        self.replay.wall0_ns = time.time_ns()  # after the gap the samples catch up with this clock
        threading.Thread(target=run, daemon=True).start()

    def stop(self):
        self._stop.set()


def test_session_outputs_at_its_rate_and_a_silent_imu_is_no_fix(flight):
    _, log = flight
    est = LiveEstimator(FusionConfig(), log.camera_info.to_camera_model(), log.require_mounting().body_R_cam)
    src = GapSource(log, speed=2.0, after_s=8.0, gap_s=1.5)
    sink = ListSink()
    session = LiveSession(est, [src], [sink], out_rate_hz=10.0, wall_of=lambda t: src.replay.wall_of(t),
                          imu_source=src.name)
    report = session.run(duration_s=60.0)
    assert sink.closed and report.outputs == len(sink.states) >= 20
    valid = [s for s in sink.states if s.valid]
    assert valid and report.states >= 5
    reasons = {s.reason for s in sink.states if not s.valid}
    assert any("no estimate yet" in r for r in reasons)  # before the first solved frame
    assert any("IMU is silent" in r for r in reasons)  # the gap: fix_type 0, not a confident position
    # after the gap the estimate comes back, and its sigma is honest about dead reckoning
    last = report.last_state
    assert last.valid is False or np.isfinite(last.horizontal_sigma_m)
    truth = log.truth
    s = valid[-1]
    j = int(np.argmin(np.abs(truth.t_ns - s.t_ns)))
    from starfusion import earth

    lat, lon, _ = earth.geodetic_from_ecef(truth.position_ecef_m[j])
    err_m = np.hypot((s.latitude_deg - lat) * 111_000, (s.longitude_deg - lon) * 111_000 * np.cos(np.radians(lat)))
    assert err_m < 5 * s.horizontal_sigma_m + 100.0


@pytest.mark.slow  # real time and a smoothing run
def test_live_command_replays_records_and_the_record_smooths(flight, tmp_path, capsys):
    path, log = flight
    rec = tmp_path / "record.mcap"
    assert main(["live", "--replay", str(path), "--speed", "1.5", "-o", str(rec), "--json"]) == 0
    import json

    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["states"] >= 5 and out["valid_outputs"] >= 1 and out["frames"]["used"] >= 5
    assert out["latency"]["imu_to_output"]["n"] >= 1
    got = read_flight_log(rec)
    assert len(got.imu) == len(log.imu) and got.n_frames == log.n_frames and len(got.trajectories["online"]) >= 5
    assert not got.data_lost
    np.testing.assert_array_equal(got.imu.accel_body_m_s2, log.imu_body.accel_body_m_s2)
    report = got.metadata["starfusion_live.report"]
    assert int(report["frames.used"]) == out["frames"]["used"] and "latency.frame_to_state.median_s" in report
    # a live session can be smoothed afterwards (its inputs are all there)
    assert main(["smooth", str(rec), "-o", str(tmp_path / "smoothed.mcap")]) == 0


def free_udp_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Autopilot:
    """A simulated autopilot: the log's IMU (HIGHRES_IMU), baro (SCALED_PRESSURE) and clock (SYSTEM_TIME) over UDP,
    at real time x ``speed``, as ArduPilot streams them; it listens for GPS_INPUT on the same link."""

    def __init__(self, log, port: int, speed: float):
        from pymavlink import mavutil

        self.log, self.speed = log, speed
        self.link = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1,
                                               dialect="ardupilotmega")
        self.gps_inputs: list = []
        self._stop = threading.Event()

    def run(self, wall0_ns: int) -> None:
        imu, baro = self.log.imu_body, self.log.baro
        t0 = int(imu.t_ns[0])
        boot_us = lambda t: (int(t) - t0) // 1000 + 5_000_000  # noqa: E731 (booted 5 s before the log)
        kb = 0
        for k in range(len(imu)):
            if self._stop.is_set():
                return
            t = int(imu.t_ns[k])
            wait = (wall0_ns + (t - t0) / self.speed - time.time_ns()) / 1e9
            if wait > 0:
                time.sleep(wait)
            if k % 100 == 0:
                self.link.mav.system_time_send(t // 1000, boot_us(t) // 1000)
            a, w = imu.accel_body_m_s2[k], imu.gyro_body_rad_s[k]
            self.link.mav.highres_imu_send(boot_us(t), *a, *w, 0.2, 0.0, 0.4, 1013.0, 0.0, 0.0, 25.0, 0x3F)
            while kb < len(baro) and int(baro.t_ns[kb]) <= t:
                self.link.mav.scaled_pressure_send(boot_us(int(baro.t_ns[kb])) // 1000, baro.pressure_pa[kb] / 100.0, 0.0, 2500)
                kb += 1
            while (m := self.link.recv_match(type="GPS_INPUT", blocking=False)) is not None:
                self.gps_inputs.append(m)

    def stop(self) -> None:
        self._stop.set()


@pytest.mark.slow  # real time over loopback
def test_autopilot_over_mavlink_in_gps_input_back_against_truth_and_run(flight, tmp_path):
    """IMU and baro from a simulated autopilot over UDP, frames from the log: GPS_INPUT back, as `run` estimates."""
    from starfusion.live.mavlink_in import MavlinkImuSource
    from starfusion.live.mavlink_out import GpsInputSink
    from starfusion.live.solver_pool import SolverProcess

    path, log = flight
    speed = 1.0
    port = free_udp_port()
    source = MavlinkImuSource(f"udpin:127.0.0.1:{port}")
    sink = GpsInputSink(source.connection, rate_hz=5)  # GPS_INPUT back on the link the IMU comes in on
    pool = SolverProcess(log.camera_info.to_camera_model(), log.require_mounting().body_R_cam)
    pool.warm_up(int(log.imu.t_ns[0]))
    est = LiveEstimator(FusionConfig(), log.camera_info.to_camera_model(), log.require_mounting().body_R_cam, solve=pool.solve)
    frames = ReplaySource(log, speed=speed, imu=False)
    ap = Autopilot(log, port, speed)
    session = LiveSession(est, [source, frames], [sink], out_rate_hz=5.0, wall_of=frames.wall_of, imu_source=source.name)
    done = threading.Event()

    def fly():
        while frames.wall0_ns is None:
            time.sleep(0.001)
        ap.run(frames.wall0_ns)
        time.sleep(1.0)
        done.set()

    threading.Thread(target=fly, daemon=True).start()
    t = threading.Thread(target=lambda: session.run(duration_s=60.0), daemon=True)
    t.start()
    done.wait(60.0)
    session.stop()
    t.join(30.0)
    ap.stop()
    pool.close()
    got = [m for m in ap.gps_inputs if m.fix_type == 3]
    assert len(got) >= 10 and any(m.fix_type == 0 for m in ap.gps_inputs)  # no fix before the first solved frame
    # the estimate that went out: against the truth (within its sigma) and against `run` on the same log
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res, _ = fuse_flight_log(log, FusionConfig(), smooth=False)
    from starfusion import earth
    from starfusion.live.mavlink_out import gps_week_ms  # noqa: F401  (the time fields are checked in its tests)

    on = res.online
    lat_run, lon_run, _ = earth.geodetic_from_ecef(on.position_ecef_m[-1])
    truth = log.truth
    lat_t, lon_t, _ = earth.geodetic_from_ecef(truth.position_ecef_m[-1])
    last = got[-1]
    m_per_deg = 111_320.0
    to_run = np.hypot((last.lat / 1e7 - lat_run) * m_per_deg, (last.lon / 1e7 - lon_run) * m_per_deg * np.cos(np.radians(lat_t)))
    to_truth = np.hypot((last.lat / 1e7 - lat_t) * m_per_deg, (last.lon / 1e7 - lon_t) * m_per_deg * np.cos(np.radians(lat_t)))
    sigma = float(np.sqrt(np.trace(on.cov_position_ecef_m2[-1]) + 1.0))
    assert to_truth < 5 * max(last.horiz_accuracy, 1.0) * 1.5 + 5 * sigma
    # the same estimate within what timing changes: frames dropped or the output's age move it within its sigma
    assert to_run < 3 * sigma


@pytest.mark.parametrize("argv, says", [
    ([], "pass --replay FLIGHT.mcap, or both --camera and --imu"),
    (["--camera", "asi", "--imu", "serial:/dev/x"], "pass mavlink:CONNECTION"),
    (["--camera", "webcam", "--imu", "mavlink:udpin:127.0.0.1:0", "--camera-file", "x.json"], "camera"),
    (["--camera", "asi", "--imu", "mavlink:udpin:127.0.0.1:0"], "--camera-file CAMERA.json"),
])
def test_live_refuses_what_it_cannot_use_and_says_what_to_pass(argv, says, capsys):
    assert main(["live", *argv]) == 2
    assert says in capsys.readouterr().err


@pytest.mark.slow  # a real-time session
def test_ctrl_c_ends_a_session_cleanly_with_its_record(flight, tmp_path, monkeypatch, capsys):
    """An interrupt is how a live session ends: the record is committed and readable, the report printed."""
    import _thread

    path, log = flight
    rec = tmp_path / "record.mcap"
    timers = []
    run = LiveSession.run

    def run_then_interrupt(self, duration_s=None):
        timers.append(threading.Timer(4.0, _thread.interrupt_main))  # a few frames into the session
        timers[-1].start()
        return run(self, duration_s)

    monkeypatch.setattr(LiveSession, "run", run_then_interrupt)
    try:
        rc = main(["live", "--replay", str(path), "--speed", "1", "-o", str(rec)])
    finally:
        for t in timers:
            t.cancel()
    assert rc == 0 and "live:" in capsys.readouterr().out
    got = read_flight_log(rec)
    assert not got.data_lost and len(got.imu) > 0
    assert "interrupt" in got.metadata["starfusion_live.report"]["events"]
