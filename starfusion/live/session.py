"""``starfusion live``: sources in, the online estimator at real time, positions out, everything recorded.

Three threads, so that none waits for another: the sources' own threads
put events on a queue; the **ingest** loop (the caller's thread) takes them
off, appends samples to the estimator's buffers and records them; the
**estimator** thread solves the frames the IMU has passed and adds their
keyframes (a frame takes about half a second: capture and output go on
meanwhile, and when it falls behind it drops frames and keeps the IMU); the
**output** thread carries the last keyframe forward by the IMU at the output
rate and sends it to every sink. Health decides validity: a silent IMU or an
unhealthy IMU source (a clock jump) makes the output invalid (fix_type 0)
until it recovers; a camera that stops or frames refused in a row leave it
valid, with the covariance growing by dead reckoning, and are reported.
"""

from __future__ import annotations

import queue
import signal
import threading
import time
from dataclasses import dataclass, field, replace
from typing import Callable, Sequence

import numpy as np

from starfusion import earth
from starfusion.live.estimator import NO_ESTIMATE, LiveEstimator, propagate
from starfusion.live.events import BaroBatch, FrameEvent, ImuBatch, LiveState, PositionSink, Source, SourceStatus
from starfusion.timeutil import NS_PER_S

def _on_interrupt(handler) -> dict | None:
    """SIGINT and SIGTERM call ``handler`` (in the main thread only, where signals are delivered)."""
    if threading.current_thread() is not threading.main_thread():
        return None
    return {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}


def _restore(previous: dict | None) -> None:
    for sig, handler in (previous or {}).items():
        signal.signal(sig, handler)


IMU_SILENT_S = 0.5  # no IMU sample for this long (wall time): the output is invalid
REFUSED_IN_A_ROW_WARN = 10


@dataclass
class LatencyLog:
    """Latencies in wall seconds: frame exposure end -> the state that used it; IMU sample -> the output with it."""

    frame_s: list[float] = field(default_factory=list)
    output_s: list[float] = field(default_factory=list)

    @staticmethod
    def summary(values: Sequence[float]) -> dict[str, float]:
        if not values:
            return {"n": 0}
        a = np.asarray(values)
        return {"n": int(a.size), "median_s": float(np.median(a)), "p95_s": float(np.percentile(a, 95)), "max_s": float(a.max())}

    def to_dict(self) -> dict[str, dict[str, float]]:
        return {"frame_to_state": self.summary(self.frame_s), "imu_to_output": self.summary(self.output_s)}


@dataclass
class LiveReport:
    """How a session went: states and outputs, frames by outcome, latencies, what went wrong."""

    states: int = 0
    outputs: int = 0
    valid_outputs: int = 0
    frames: dict[str, int] = field(default_factory=dict)
    latency: LatencyLog = field(default_factory=LatencyLog)
    events: list[str] = field(default_factory=list)
    last_state: LiveState | None = None


class _Recorder:
    """The session's MCAP record (inputs and online states) behind one lock: three threads write to it."""

    def __init__(self, out):
        self.out = out  # FusionOutput or None
        self.lock = threading.Lock()

    def imu(self, b: ImuBatch) -> None:
        if self.out is None:
            return
        with self.lock:
            for t, f, w in zip(b.t_ns, b.accel_body_m_s2, b.gyro_body_rad_s):
                self.out.writer.write_imu(int(t), f, w, frame_id="body")

    def baro(self, b: BaroBatch) -> None:
        if self.out is None:
            return
        with self.lock:
            for t, p, v in zip(b.t_ns, b.pressure_pa, b.variance_pa2):
                self.out.writer.write_baro(int(t), float(p), float(v))

    def frame(self, e: FrameEvent) -> None:
        if self.out is None:
            return
        with self.lock:
            self.out.writer.write_frame(int(e.frame.t_ns), e.frame.image, exposure_s=e.frame.exposure_s)

    def state(self, s) -> None:
        if self.out is None:
            return
        with self.lock:
            self.out.online_state(s.t_ns, s.position_ecef_m, s.cov_position_ecef_m2, s.ecef_R_body, s.velocity_ecef_m_s,
                                  cov_pose_ecef=s.cov_pose_ecef)


class LiveSession:
    """Run ``sources`` into ``estimator`` and its states out to ``sinks`` at ``out_rate_hz``.

    wall_of(t_ns): the wall time (host UTC ns) at which sensor time t_ns happened: identity for live
    sensors stamped in UTC, the replay's clock for a replayed log (latencies are measured with it).
    record: a ``FusionOutput`` the inputs and online states are written to as they come, or None.
    """

    def __init__(self, estimator: LiveEstimator, sources: Sequence[Source], sinks: Sequence[PositionSink], *,
                 out_rate_hz: float = 5.0, record=None, wall_of: Callable[[int], int] = lambda t: int(t),
                 clock: Callable[[], int] = time.time_ns, say: Callable[[str], None] = lambda m: None,
                 imu_source: str | None = None):
        self.est, self.sources, self.sinks = estimator, list(sources), list(sinks)
        self.period_s = 1.0 / out_rate_hz
        self.rec = _Recorder(record)
        self.wall_of, self.clock, self.say = wall_of, clock, say
        self.imu_source = imu_source
        self.q: queue.Queue = queue.Queue()
        self.report = LiveReport()
        self._stop = threading.Event()
        self._work = threading.Event()  # new samples or frames for the estimator
        self._est_lock = threading.Lock()  # held by the estimator thread while it adds keyframes
        self._snapshot = None
        self._last_imu_wall: int | None = None
        self._health: dict[str, SourceStatus] = {}
        self._ended: set[str] = set()
        self._frame_wall: dict[int, int] = {}
        self._refused_in_a_row = 0
        self._busy = False  # the estimator thread is inside advance()
        self._finishing = False  # every source has ended: the last frames are solved with the IMU there is

    # -- ingest (the caller's thread) ---------------------------------------------------

    def run(self, duration_s: float | None = None) -> LiveReport:
        """Until every source has ended, ``stop()`` is called, Ctrl-C, or ``duration_s`` of wall time."""
        # Ctrl-C (or SIGTERM) is how a live session ends: a flag the loop sees between events, not an
        # exception that could strike inside a write to the record
        previous = _on_interrupt(self._interrupt)
        threads = [threading.Thread(target=self._estimate_loop, name="estimator", daemon=True),
                   threading.Thread(target=self._output_loop, name="output", daemon=True)]
        for t in threads:
            t.start()
        t_end = None if duration_s is None else time.monotonic() + duration_s
        try:
            for s in self.sources:
                s.start(self.q.put)
            self._ingest_loop(t_end)
        finally:
            _restore(previous)
            for s in self.sources:
                s.stop()
            self._drain()
            self._stop.set()
            self._work.set()
            for t in threads:
                t.join(timeout=30.0)
            for sink in self.sinks:
                sink.close()
        self.report.frames = {k: sum(1 for d in self.est.done if d.outcome == k) for k in ("used", "refused", "dropped", "before_start")}
        return self.report

    def _ingest_loop(self, t_end: float | None) -> None:
        while not self._stop.is_set():
            if t_end is not None and time.monotonic() >= t_end:
                break
            try:
                ev = self.q.get(timeout=0.05)
            except queue.Empty:
                if self._ended >= {s.name for s in self.sources}:
                    if not self._finishing:  # the estimator solves the last frames with the IMU there is
                        self._finishing = True
                        self._work.set()
                    elif not self._work.is_set() and not self.est.pending and not self._busy:
                        break
                continue
            self._ingest(ev)

    def stop(self) -> None:
        self._stop.set()

    def _interrupt(self, signum, frame) -> None:
        self.report.events.append("ended by an interrupt (Ctrl-C or SIGTERM)")
        self.say("ending the session (interrupt): frames still waiting are dropped, the record is closed")
        self.est.pending.clear()
        self._stop.set()

    def _drain(self) -> None:
        """The events already queued, then the estimator's last frames (a replay that ended)."""
        while True:
            try:
                self._ingest(self.q.get_nowait())
            except queue.Empty:
                break
        deadline = time.monotonic() + 60.0
        while (self.est.pending or self._work.is_set()) and time.monotonic() < deadline and not self._stop.is_set():
            time.sleep(0.02)

    def _ingest(self, ev) -> None:
        now = self.clock()
        if isinstance(ev, ImuBatch):
            self.est.add_imu(ev.t_ns, ev.accel_body_m_s2, ev.gyro_body_rad_s)
            self._last_imu_wall = now
            self.rec.imu(ev)
            self._work.set()
        elif isinstance(ev, BaroBatch):
            self.est.add_baro(ev.t_ns, ev.pressure_pa, ev.variance_pa2)
            self.rec.baro(ev)
        elif isinstance(ev, FrameEvent):
            self.est.add_frame(ev.frame)
            self.rec.frame(ev)
            self._work.set()
        elif isinstance(ev, SourceStatus):
            self._health[ev.source] = ev
            self.report.events.append(f"{ev.source}: {ev.message}")
            self.say(f"{ev.source}: {ev.message}")
            if ev.ended:
                self._ended.add(ev.source)

    # -- the estimator thread -----------------------------------------------------------

    def _estimate_loop(self) -> None:
        while not self._stop.is_set() or self.est.pending:
            if not self._work.wait(timeout=0.1):
                continue
            self._busy = True
            self._work.clear()
            with self._est_lock:
                n_done = len(self.est.done)
                n_states = len(self.est.est.graph.states) if self.est.started else 0
                try:
                    self.est.advance()
                    if self._finishing:
                        self.est.finish()
                except Exception as exc:  # a session goes on: say it, forget the frame, keep the IMU
                    self.report.events.append(f"estimator: {type(exc).__name__}: {exc}")
                    self.say(f"estimator error ({type(exc).__name__}: {exc}); the session goes on")
                states = self.est.est.graph.states[n_states:] if self.est.started else []
                new_done = self.est.done[n_done:]
                self._snapshot = self.est.snapshot()
            now = self.clock()
            for d in new_done:
                if d.outcome == "used":
                    exposure_end = d.t_ns + int(0.5 * d.exposure_s * NS_PER_S)
                    self.report.latency.frame_s.append((now - self.wall_of(exposure_end)) / NS_PER_S)
                self._refused_in_a_row = self._refused_in_a_row + 1 if d.outcome == "refused" else 0
                if self._refused_in_a_row == REFUSED_IN_A_ROW_WARN:
                    self.say(f"{REFUSED_IN_A_ROW_WARN} frames refused in a row (last: {d.reason}): dead reckoning, "
                             "the sigmas grow")
            for s in states:
                self.rec.state(s)
            self.report.states += len(states)
            self._busy = False

    # -- the output thread --------------------------------------------------------------

    def _output_loop(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            next_t += self.period_s
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                next_t = time.monotonic()
            try:
                state = self._state_now()
            except Exception as exc:  # never a confident position from a failed propagation
                state = LiveState(self.clock(), False, reason=f"the output could not be computed ({exc})")
            for sink in self.sinks:
                try:
                    sink.send(state)
                except OSError as exc:
                    self.say(f"output {sink.name}: {exc}")
            self.report.outputs += 1
            self.report.valid_outputs += state.valid
            self.report.last_state = state

    def _state_now(self) -> LiveState:
        now = self.clock()
        t_imu = self.est.sensors.imu_last_t_ns
        if t_imu is None:
            return LiveState(now, False, reason="no IMU samples yet")
        snap = self._snapshot
        if snap is None:
            return LiveState(int(t_imu), False, reason=NO_ESTIMATE)
        state = propagate(snap, t_imu, self.est.sensors)
        self.report.latency.output_s.append((now - self.wall_of(t_imu)) / NS_PER_S)
        silent = self._last_imu_wall is not None and now - self._last_imu_wall > IMU_SILENT_S * NS_PER_S
        imu_down = self.imu_source is not None and not self._health.get(self.imu_source, SourceStatus("", "", True)).healthy
        if silent or imu_down:
            why = "the IMU is silent" if silent else f"the IMU source is unhealthy ({self._health[self.imu_source].message})"
            return replace(state, valid=False, reason=why)
        return state
