"""A recorded flight log played as live sensors: IMU, baro and frames when they would have arrived.

Each sample becomes available at its stamp (a frame at the end of its
exposure, plus its readout), played ``speed`` times real time from the
moment ``start`` is called: sensor time t arrives at wall time
``wall0 + (t - t0) / speed`` (``wall_of``). ``events()`` gives the same
sequence without a clock (tests, and the fastest replay).
"""

from __future__ import annotations

import heapq
import threading
import time
from typing import Callable, Iterator

import numpy as np

from starfusion.errors import InputError
from starfusion.live.events import BaroBatch, Event, EventSink, FrameEvent, ImuBatch, SourceStatus
from starfusion.timeutil import NS_PER_S

IMU_BATCH = 10  # samples per ImuBatch (0.1 s at 100 Hz, as an autopilot streams them)


class ReplaySource:
    """``--replay FLIGHT.mcap [--speed X]``: the log's IMU (in its FRD body), baro and frames, paced."""

    name = "replay"

    def __init__(self, log, *, speed: float = 1.0, clock: Callable[[], int] = time.time_ns,
                 sleep: Callable[[float], None] = time.sleep, frames: bool = True, imu: bool = True):
        if not speed > 0:
            raise InputError(f"replay speed {speed}: pass a positive factor (1 = real time)")
        if len(log.imu) < 2:
            raise InputError(f"{log.source}: no /imu samples to replay")
        self.log, self.speed, self.clock, self.sleep = log, float(speed), clock, sleep
        self.with_frames, self.with_imu = frames, imu
        self.t0_ns = int(log.imu.t_ns[0])
        self.wall0_ns: int | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.finished = threading.Event()

    def wall_of(self, t_ns: int) -> int:
        """The wall time (host UTC ns) at which sensor time ``t_ns`` is played."""
        w0 = self.wall0_ns if self.wall0_ns is not None else self.clock()
        return int(w0 + (int(t_ns) - self.t0_ns) / self.speed)

    def events(self) -> Iterator[tuple[int, Event]]:
        """(sensor time at which it becomes available, event), in that order."""
        streams = []
        log = self.log
        if self.with_imu:
            imu = log.imu_body
            t = np.asarray(imu.t_ns)
            starts = range(0, len(t), IMU_BATCH)
            streams.append(((int(t[min(k + IMU_BATCH, len(t)) - 1]), 0, k) for k in starts))
        if len(log.baro):
            tb = np.asarray(log.baro.t_ns)
            streams.append(((int(tb[k]), 1, k) for k in range(len(tb))))
        if self.with_frames and log.n_frames:
            readout = log.camera_info.line_time_s * log.camera_info.height_px if log.camera_info is not None else 0.0
            exp = np.where(np.isfinite(log.frame_exposures_s), log.frame_exposures_s, 0.5)
            avail = np.asarray(log.frame_times_ns) + ((0.5 * exp + 0.5 * readout) * NS_PER_S).astype(np.int64)
            streams.append(((int(avail[k]), 2, k) for k in range(log.n_frames)))
        imu = log.imu_body if self.with_imu else None
        frames = log.frames() if self.with_frames and log.n_frames else iter(())
        for t_avail, kind, k in heapq.merge(*streams):
            if kind == 0:
                sl = slice(k, k + IMU_BATCH)
                yield t_avail, ImuBatch(np.asarray(imu.t_ns[sl]), np.asarray(imu.accel_body_m_s2[sl]),
                                        np.asarray(imu.gyro_body_rad_s[sl]))
            elif kind == 1:
                yield t_avail, BaroBatch(log.baro.t_ns[k:k + 1], log.baro.pressure_pa[k:k + 1], log.baro.variance_pa2[k:k + 1])
            else:
                yield t_avail, FrameEvent(next(frames), clock_source="replay")

    def start(self, sink: EventSink) -> None:
        self.wall0_ns = self.clock()
        self._thread = threading.Thread(target=self._run, args=(sink,), name="replay", daemon=True)
        self._thread.start()

    def _run(self, sink: EventSink) -> None:
        try:
            for t_avail, ev in self.events():
                if self._stop.is_set():
                    return
                wait_s = (self.wall_of(t_avail) - self.clock()) / NS_PER_S
                if wait_s > 0:
                    self.sleep(wait_s)
                sink(_received(ev, self.clock()))
            sink(SourceStatus(self.name, "the log has been played to its end", False, self.clock(), ended=True))
        finally:
            self.finished.set()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)


def _received(ev: Event, now_ns: int) -> Event:
    from dataclasses import replace

    return replace(ev, received_ns=int(now_ns)) if hasattr(ev, "received_ns") else ev
