"""An autopilot's IMU and barometer over MAVLink, as live ``ImuBatch``/``BaroBatch`` events (docs/live.md).

``MavlinkImuSource(connection)`` opens a pymavlink connection (``udpin:0.0.0.0:14550``,
``tcp:127.0.0.1:5760``, ``/dev/ttyACM0,115200``, ...) or uses one already open, and
runs ``recv_match`` in its own thread. ``MavlinkDecoder`` is the message logic without
the thread (fed messages and host times, it returns events).

Messages and units (MAVLink common.xml, as generated in pymavlink's dialects):

- ``HIGHRES_IMU``: m/s^2, rad/s, ``time_usec`` (us since boot, or UNIX time when the
  number is that large: then used as UTC directly). Only samples whose
  ``fields_updated`` says accel and gyro are new (or is 0: not filled in) are used.
- ``SCALED_IMU``/``SCALED_IMU2``/``SCALED_IMU3``: mG (x 9.80665e-3 -> m/s^2) and mrad/s
  (x 1e-3), ``time_boot_ms`` (ms resolution).
- ``RAW_IMU``: the definition says raw sensor counts (ArduPilot fills it like
  SCALED_IMU: mG, mrad/s), so it needs ``raw_imu_scale=(accel_m_s2_per_count,
  gyro_rad_s_per_count)`` (``--raw-imu-scale A,G``; ArduPilot: ``0.00980665,0.001``);
  without it RAW_IMU is refused.
- ``SCALED_PRESSURE``: ``press_abs`` hPa (x 100 -> Pa), ``time_boot_ms``; a ``BaroBatch``
  with variance 0 (unknown).

Axes: the MAVLink definition of HIGHRES_IMU says "in NED body frame"; ArduPilot and
PX4 report every IMU message in the vehicle's body axes after the board rotation
(``AHRS_ORIENTATION``, ``SENS_BOARD_ROT``): x forward, y right, z down -- the
estimator's FRD body. At rest the accelerometer reads the specific force, about
-9.8 m/s^2 (-1000 mG) on z, as docs/conventions.md wants: no sign change.
``body_R_imu`` rotates the samples when the estimator's body is not the autopilot's.

Time: the IMU and baro stamps are the autopilot's boot time. ``time_source``:

- ``"system_time"`` (default): ``SYSTEM_TIME`` from the same system and component as
  the IMU gives UTC = boot time + (``time_unix_usec`` - ``time_boot_ms``). Because
  ``time_boot_ms`` is truncated to ms, each SYSTEM_TIME overstates the offset by 0-1 ms;
  the smallest of the last 8 is used. Until the first SYSTEM_TIME with a UTC
  (``time_unix_usec`` 0 = the autopilot has no UTC) samples are **held** (up to
  ``max_held`` samples, the oldest dropped beyond) and delivered stamped once it
  arrives. A SYSTEM_TIME whose offset differs from the current one by more than
  ``clock_jump_s`` is a clock jump: ``SourceStatus(healthy=False)``, the new offset is
  used from then on (stamps that would go back are dropped), and the next consistent
  SYSTEM_TIME gives ``healthy=True``. A boot time that goes back by more than 1 s is a
  reboot: unhealthy, and samples are held again until the next SYSTEM_TIME.
- ``"host"``: UTC = boot time + min over the last ``host_window_s`` of (host receive
  time - boot time) - ``host_latency_s``: the host clock (the one that stamps the
  camera frames) with the link's minimum latency taken out. For autopilots without a
  UTC (GNSS-denied, RTC never set).

Health: no IMU message for ``silence_s`` (0.5 s) is ``SourceStatus(healthy=False)``; the
next one is ``healthy=True``. Samples are delivered in batches of ``batch_size`` (10) or
after ``max_batch_delay_s`` (0.1 s), whichever first. Stamps are strictly increasing
(duplicates and late samples are dropped and counted in ``dropped``).
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Callable

import numpy as np

from starfusion.errors import InputError
from starfusion.live.events import BaroBatch, Event, EventSink, ImuBatch, SourceStatus

log = logging.getLogger(__name__)

G0_M_S2 = 9.80665  # 1 G of the MAVLink "mG" unit
NS_PER_S = 1_000_000_000
IMU_MESSAGES = ("HIGHRES_IMU", "SCALED_IMU", "SCALED_IMU2", "SCALED_IMU3", "RAW_IMU")
TIME_SOURCES = ("system_time", "host")
_UNIX_US_THRESHOLD = 10**15  # a time_usec this large is UNIX time (2001-09 on), not time since boot
_HIGHRES_ACCEL_GYRO_BITS = 0x3F  # HIGHRES_IMU_UPDATED_XACC .. _ZGYRO
_REBOOT_NS = NS_PER_S  # a boot time that goes back more than this is a reboot
_ARDUPILOT_RAW_SCALE = "0.00980665,0.001"
_MAV_CMD_SET_MESSAGE_INTERVAL = 511
_MESSAGE_IDS = {"HIGHRES_IMU": 105, "SCALED_IMU": 26, "SCALED_IMU2": 116, "SCALED_IMU3": 129, "RAW_IMU": 27,
                "SCALED_PRESSURE": 29, "SYSTEM_TIME": 2}


def parse_raw_imu_scale(text: str) -> tuple[float, float]:
    """``--raw-imu-scale accel_m_s2_per_count,gyro_rad_s_per_count`` -> (accel, gyro) scale factors."""
    parts = [p.strip() for p in str(text).split(",")]
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        values = ()
    if len(values) != 2 or not all(np.isfinite(v) and v > 0 for v in values):
        raise InputError(f"--raw-imu-scale {text!r}: pass two positive numbers, accel_m_s2_per_count,gyro_rad_s_per_count "
                         f"(ArduPilot's RAW_IMU is in mG and mrad/s: {_ARDUPILOT_RAW_SCALE})")
    return float(values[0]), float(values[1])


def _raw_imu_refusal() -> str:
    return ("RAW_IMU carries raw sensor counts whose scale the message does not give: pass raw_imu_scale="
            f"(accel_m_s2_per_count, gyro_rad_s_per_count) (--raw-imu-scale A,G; ArduPilot fills RAW_IMU in mG and "
            f"mrad/s: {_ARDUPILOT_RAW_SCALE}), or stream SCALED_IMU or HIGHRES_IMU instead")


class AutopilotClock:
    """Maps the autopilot's boot time (ns) to UTC ns; see the module docstring for the two modes."""

    def __init__(self, time_source: str = "system_time", *, clock_jump_s: float = 0.01,
                 host_latency_s: float = 0.0, host_window_s: float = 10.0, window: int = 8):
        if time_source not in TIME_SOURCES:
            raise InputError(f"time_source {time_source!r}: pass one of {', '.join(TIME_SOURCES)}")
        self.time_source = time_source
        self.jump_ns = int(round(clock_jump_s * NS_PER_S))
        self.host_latency_ns = int(round(host_latency_s * NS_PER_S))
        self.host_window_ns = int(round(host_window_s * NS_PER_S))
        self._candidates: deque[int] = deque(maxlen=window)
        self._host: deque[tuple[int, int]] = deque()  # (received_ns, received - boot), increasing second element
        self.offset_ns: int | None = None
        self.last_boot_ms: int | None = None

    def reset(self) -> None:
        self._candidates.clear()
        self._host.clear()
        self.offset_ns = None
        self.last_boot_ms = None

    def system_time(self, time_unix_usec: int, time_boot_ms: int) -> tuple[str, int]:
        """One SYSTEM_TIME -> (what happened, offset change ns): "no_utc", "synced", "steady", "jump", "reboot"."""
        if self.last_boot_ms is not None and time_boot_ms * 1_000_000 < self.last_boot_ms * 1_000_000 - _REBOOT_NS:
            self.reset()
            self.last_boot_ms = int(time_boot_ms)
            return "reboot", 0
        self.last_boot_ms = int(time_boot_ms)
        if time_unix_usec <= 0:
            return "no_utc", 0
        candidate = int(time_unix_usec) * 1000 - int(time_boot_ms) * 1_000_000
        if self.offset_ns is None:
            self._candidates.clear()
            self._candidates.append(candidate)
            self.offset_ns = candidate
            return "synced", 0
        change = candidate - self.offset_ns
        if abs(change) > self.jump_ns:
            self._candidates.clear()
            self._candidates.append(candidate)
            self.offset_ns = candidate
            return "jump", change
        self._candidates.append(candidate)
        self.offset_ns = min(self._candidates)
        return "steady", change

    def host_sample(self, boot_ns: int, received_ns: int) -> None:
        """Host mode: one message's boot stamp and host receive time (sliding-window minimum of the difference)."""
        d = int(received_ns) - int(boot_ns)
        while self._host and self._host[-1][1] >= d:
            self._host.pop()
        self._host.append((int(received_ns), d))
        while self._host[0][0] < received_ns - self.host_window_ns:
            self._host.popleft()
        self.offset_ns = self._host[0][1] - self.host_latency_ns

    def utc_ns(self, boot_ns: int) -> int | None:
        return None if self.offset_ns is None else int(boot_ns) + self.offset_ns


@dataclass
class _Pending:
    t: list
    a: list
    w: list
    first_mono_ns: int = 0
    received_ns: int = 0

    def clear(self) -> None:
        self.t, self.a, self.w = [], [], []


class MavlinkDecoder:
    """The message logic of ``MavlinkImuSource``, without I/O: ``handle(msg, received_ns, mono_ns)`` and
    ``poll(now_ns, mono_ns)`` return the events to deliver (times: host UTC ns and host monotonic ns)."""

    def __init__(self, name: str = "mavlink", *, imu: str = "auto", imu_id: int | None = None,
                 raw_imu_scale: tuple[float, float] | None = None, baro: bool = True,
                 time_source: str = "system_time", clock_jump_s: float = 0.01, host_latency_s: float = 0.0,
                 host_window_s: float = 10.0, batch_size: int = 10, max_batch_delay_s: float = 0.1,
                 silence_s: float = 0.5, max_held: int = 4000, body_R_imu=None,
                 system_id: int | None = None, component_id: int | None = None):
        if imu != "auto" and imu not in IMU_MESSAGES:
            raise InputError(f"imu {imu!r}: pass auto or one of {', '.join(IMU_MESSAGES)}")
        if raw_imu_scale is not None:
            raw_imu_scale = parse_raw_imu_scale(",".join(str(v) for v in raw_imu_scale))
        if imu == "RAW_IMU" and raw_imu_scale is None:
            raise InputError(_raw_imu_refusal())
        if batch_size < 1:
            raise InputError(f"batch_size {batch_size}: pass 1 or more samples")
        self.name = name
        self.imu = imu
        self.imu_id = imu_id
        self.raw_imu_scale = raw_imu_scale
        self.baro = baro
        self.clock = AutopilotClock(time_source, clock_jump_s=clock_jump_s, host_latency_s=host_latency_s,
                                    host_window_s=host_window_s)
        self.batch_size = int(batch_size)
        self.max_batch_delay_ns = int(max_batch_delay_s * NS_PER_S)
        self.silence_ns = int(silence_s * NS_PER_S)
        self.max_held = int(max_held)
        r = np.eye(3) if body_R_imu is None else np.asarray(body_R_imu, dtype=np.float64)
        if r.shape != (3, 3) or not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
            raise InputError("body_R_imu: pass a 3x3 rotation matrix (v_body = body_R_imu @ v_imu)")
        self.body_R_imu = None if body_R_imu is None else r
        self.system_id, self.component_id = system_id, component_id
        self._imu_type: str | None = None if imu == "auto" else imu
        self._sender: tuple[int, int] | None = None
        self._system_times: dict[tuple[int, int], tuple[int, int, int]] = {}  # sender -> (unix_us, boot_ms, received)
        self._imu = _Pending([], [], [])
        self._baro = _Pending([], [], [])
        self._held: deque = deque()  # ("imu"|"baro", boot_ns, values..., received_ns)
        self._last_imu_t: int | None = None
        self._last_baro_t: int | None = None
        self._last_imu_boot: int | None = None
        self._last_imu_mono: int | None = None
        self._start_mono: int | None = None
        self._silent = False
        self._jumped = False
        self._resync = False
        self._said: set[str] = set()
        self.dropped = {"imu_out_of_order": 0, "baro_out_of_order": 0, "held_overflow": 0, "stale_fields": 0}
        self.seen: dict[str, int] = {}

    # -- helpers -----------------------------------------------------------------------------------------

    def _status(self, message: str, healthy: bool, now_ns: int) -> SourceStatus:
        (log.info if healthy else log.warning)("%s: %s", self.name, message)
        return SourceStatus(self.name, message, healthy, int(now_ns))

    def _once(self, key: str, message: str, healthy: bool, now_ns: int, out: list) -> None:
        if key not in self._said:
            self._said.add(key)
            out.append(self._status(message, healthy, now_ns))

    def _wants_sender(self, sender: tuple[int, int]) -> bool:
        if self.system_id is not None and sender[0] != self.system_id:
            return False
        if self.component_id is not None and sender[1] != self.component_id:
            return False
        return self._sender is None or sender == self._sender

    def _imu_sample(self, msg, kind: str):
        """(boot_ns or None, utc_ns or None, accel, gyro) of an IMU message, None to skip it."""
        if kind == "HIGHRES_IMU":
            flags = int(getattr(msg, "fields_updated", 0) or 0)
            if flags and (flags & _HIGHRES_ACCEL_GYRO_BITS) != _HIGHRES_ACCEL_GYRO_BITS:
                self.dropped["stale_fields"] += 1
                return None
            a = np.array([msg.xacc, msg.yacc, msg.zacc], dtype=np.float64)
            w = np.array([msg.xgyro, msg.ygyro, msg.zgyro], dtype=np.float64)
            usec = int(msg.time_usec)
        elif kind == "RAW_IMU":
            sa, sg = self.raw_imu_scale
            a = np.array([msg.xacc, msg.yacc, msg.zacc], dtype=np.float64) * sa
            w = np.array([msg.xgyro, msg.ygyro, msg.zgyro], dtype=np.float64) * sg
            usec = int(msg.time_usec)
        else:
            a = np.array([msg.xacc, msg.yacc, msg.zacc], dtype=np.float64) * (G0_M_S2 * 1e-3)
            w = np.array([msg.xgyro, msg.ygyro, msg.zgyro], dtype=np.float64) * 1e-3
            usec = None
        if self.body_R_imu is not None:
            a, w = self.body_R_imu @ a, self.body_R_imu @ w
        if usec is None:
            return int(msg.time_boot_ms) * 1_000_000, None, a, w
        if usec >= _UNIX_US_THRESHOLD:
            return None, usec * 1000, a, w
        return usec * 1000, None, a, w

    def _choose_imu(self, kind: str, now_ns: int, out: list) -> bool:
        if self._imu_type is not None:
            return kind == self._imu_type
        if kind == "RAW_IMU" and self.raw_imu_scale is None:
            self._once("raw_refused", "RAW_IMU ignored: " + _raw_imu_refusal(), False, now_ns, out)
            return False
        self._imu_type = kind
        others = sorted(k for k in self.seen if k in IMU_MESSAGES and k != kind)
        also = f" (also seen: {', '.join(others)})" if others else ""
        out.append(self._status(f"IMU from {kind}{also}", True, now_ns))
        return True

    # -- delivery ----------------------------------------------------------------------------------------

    def _add_imu(self, t_ns: int, a, w, received_ns: int, mono_ns: int, out: list) -> None:
        if self._last_imu_t is not None and t_ns <= self._last_imu_t:
            self.dropped["imu_out_of_order"] += 1
            return
        self._last_imu_t = t_ns
        p = self._imu
        if not p.t:
            p.first_mono_ns = mono_ns
        p.t.append(t_ns)
        p.a.append(a)
        p.w.append(w)
        p.received_ns = received_ns
        if len(p.t) >= self.batch_size:
            out.append(self._flush_imu())

    def _flush_imu(self) -> ImuBatch:
        p = self._imu
        batch = ImuBatch(np.asarray(p.t, dtype=np.int64), np.asarray(p.a, dtype=np.float64).reshape(-1, 3),
                         np.asarray(p.w, dtype=np.float64).reshape(-1, 3), int(p.received_ns))
        p.clear()
        return batch

    def _add_baro(self, t_ns: int, pa: float, received_ns: int, mono_ns: int, out: list) -> None:
        if self._last_baro_t is not None and t_ns <= self._last_baro_t:
            self.dropped["baro_out_of_order"] += 1
            return
        self._last_baro_t = t_ns
        p = self._baro
        if not p.t:
            p.first_mono_ns = mono_ns
        p.t.append(t_ns)
        p.a.append(pa)
        p.received_ns = received_ns
        if len(p.t) >= self.batch_size:
            out.append(self._flush_baro())

    def _flush_baro(self) -> BaroBatch:
        p = self._baro
        batch = BaroBatch(np.asarray(p.t, dtype=np.int64), np.asarray(p.a, dtype=np.float64),
                          np.zeros(len(p.t)), int(p.received_ns))
        p.clear()
        return batch

    def flush(self) -> list[Event]:
        """Whatever is pending, as batches (held samples without a UTC stay held)."""
        out: list[Event] = []
        if self._imu.t:
            out.append(self._flush_imu())
        if self._baro.t:
            out.append(self._flush_baro())
        return out

    def _hold(self, item: tuple, now_ns: int, out: list) -> None:
        self._held.append(item)
        if len(self._held) > self.max_held:
            self._held.popleft()
            self.dropped["held_overflow"] += 1
            self._once("held_overflow", f"no UTC for the autopilot's clock yet: holding the last {self.max_held} "
                       "samples, dropping older ones", False, now_ns, out)

    def _release_held(self, mono_ns: int, out: list) -> None:
        while self._held:
            kind, boot_ns, value, w, received_ns = self._held.popleft()
            t = self.clock.utc_ns(boot_ns)
            if kind == "imu":
                self._add_imu(t, value, w, received_ns, mono_ns, out)
            else:
                self._add_baro(t, value, received_ns, mono_ns, out)

    def _stamp(self, kind: str, boot_ns: int | None, utc_ns: int | None, value, w, received_ns: int,
               mono_ns: int, out: list) -> None:
        if utc_ns is None:
            if self.clock.time_source == "host":
                self.clock.host_sample(boot_ns, received_ns)
            utc_ns = self.clock.utc_ns(boot_ns)
        if utc_ns is None:
            self._hold((kind, boot_ns, value, w, received_ns), received_ns, out)
            self._once("waiting_utc", "holding samples until a SYSTEM_TIME with a UTC arrives from the autopilot",
                       False, received_ns, out)
            return
        if self._resync and self.clock.time_source == "host":
            self._resync = False
            out.append(self._status("stamping by the host clock again after the reboot", True, received_ns))
        if self._held:
            self._release_held(mono_ns, out)
        if kind == "imu":
            self._add_imu(utc_ns, value, w, received_ns, mono_ns, out)
        else:
            self._add_baro(utc_ns, value, received_ns, mono_ns, out)

    # -- messages ----------------------------------------------------------------------------------------

    def _rebooted(self, why: str, received_ns: int, out: list, reset_clock: bool = True) -> None:
        out.extend(self.flush())
        self.dropped["held_overflow"] += len(self._held)  # unstamped samples of the old boot: no UTC for them now
        self._held.clear()
        if reset_clock:
            self.clock.reset()
        self._last_imu_boot = None
        self._said.discard("waiting_utc")
        self._resync = True
        then = ("samples are held until its next SYSTEM_TIME" if self.clock.time_source == "system_time"
                else "the host-clock mapping starts again")
        out.append(self._status(f"the autopilot rebooted ({why}): {then}", False, received_ns))

    def _on_system_time(self, sender, msg, received_ns: int, mono_ns: int, out: list) -> None:
        self._system_times[sender] = (int(msg.time_unix_usec), int(msg.time_boot_ms), received_ns)
        if self._sender is None or sender != self._sender or self.clock.time_source != "system_time":
            return
        self._apply_system_time(int(msg.time_unix_usec), int(msg.time_boot_ms), received_ns, mono_ns, out)

    def _apply_system_time(self, unix_us: int, boot_ms: int, received_ns: int, mono_ns: int, out: list) -> None:
        what, change = self.clock.system_time(unix_us, boot_ms)
        if what == "no_utc":
            self._once("no_utc", "the autopilot has no UTC (SYSTEM_TIME time_unix_usec 0): samples are held until it "
                       "has one (set its clock, e.g. SYSTEM_TIME from the companion, or use time_source host)",
                       False, received_ns, out)
        elif what == "reboot":
            self._rebooted("SYSTEM_TIME boot time went back", received_ns, out, reset_clock=False)
        elif what == "synced":
            lag_ms = (received_ns - (unix_us * 1000)) / 1e6
            self._said.discard("no_utc")
            out.append(self._status(f"clock: autopilot boot time -> UTC from SYSTEM_TIME of {self._sender[0]}/"
                                    f"{self._sender[1]} (host receive time - autopilot UTC = {lag_ms:+.1f} ms: "
                                    "link latency plus the clocks' difference)", True, received_ns))
            self._release_held(mono_ns, out)
        elif what == "jump":
            out.extend(self.flush())  # what was stamped with the old offset goes out as it was
            self._jumped = True
            out.append(self._status(f"clock jump: the autopilot's UTC moved by {change / 1e9:+.6f} s "
                                    "(SYSTEM_TIME); stamps follow the new clock", False, received_ns))
        elif what == "steady" and self._jumped:
            self._jumped = False
            out.append(self._status("clock steady again after the jump", True, received_ns))

    def handle(self, msg, received_ns: int, mono_ns: int) -> list[Event]:
        out: list[Event] = []
        if self._start_mono is None:
            self._start_mono = mono_ns
        kind = msg.get_type()
        if kind == "BAD_DATA":
            return out
        self.seen[kind] = self.seen.get(kind, 0) + 1
        sender = (int(msg.get_srcSystem()), int(msg.get_srcComponent()))
        if kind == "SYSTEM_TIME":
            self._on_system_time(sender, msg, received_ns, mono_ns, out)
            return out
        if kind in IMU_MESSAGES:
            if not self._wants_sender(sender) or not self._choose_imu(kind, received_ns, out):
                return out
            if kind in ("HIGHRES_IMU", "RAW_IMU"):
                instance = int(getattr(msg, "id", 0) or 0)
                if self.imu_id is None:
                    self.imu_id = instance
                elif instance != self.imu_id:
                    return out
            if self._sender is None:
                self._sender = sender
                known = self._system_times.get(sender)
                if known is not None and self.clock.time_source == "system_time":
                    self._apply_system_time(known[0], known[1], known[2], mono_ns, out)
            sample = self._imu_sample(msg, kind)
            self._last_imu_mono = mono_ns
            if self._silent:
                self._silent = False
                out.append(self._status(f"IMU messages ({kind}) again", True, received_ns))
            if sample is None:
                return out
            boot_ns, utc_ns, a, w = sample
            if boot_ns is not None:
                if self._last_imu_boot is not None and boot_ns < self._last_imu_boot - _REBOOT_NS:
                    self._rebooted("IMU boot time went back", received_ns, out)
                self._last_imu_boot = boot_ns
            self._stamp("imu", boot_ns, utc_ns, a, w, received_ns, mono_ns, out)
            return out
        if kind == "SCALED_PRESSURE" and self.baro:
            if self._sender is None or sender != self._sender:
                return out
            boot_ns = int(msg.time_boot_ms) * 1_000_000
            utc = self.clock.utc_ns(boot_ns)
            if utc is None:
                self._hold(("baro", boot_ns, float(msg.press_abs) * 100.0, None, received_ns), received_ns, out)
            else:
                self._add_baro(utc, float(msg.press_abs) * 100.0, received_ns, mono_ns, out)
        return out

    def poll(self, now_ns: int, mono_ns: int) -> list[Event]:
        """Timers: a silent IMU, batches waiting longer than ``max_batch_delay_s``."""
        out: list[Event] = []
        if self._start_mono is None:
            self._start_mono = mono_ns
        last = self._last_imu_mono if self._last_imu_mono is not None else self._start_mono
        if not self._silent and mono_ns - last > self.silence_ns:
            self._silent = True
            what = self._imu_type or "HIGHRES_IMU/SCALED_IMU"
            since = "since the start" if self._last_imu_mono is None else "since the last one"
            out.append(self._status(f"IMU silent: no {what} message for {(mono_ns - last) / 1e9:.2f} s ({since})",
                                    False, now_ns))
        if self._imu.t and mono_ns - self._imu.first_mono_ns >= self.max_batch_delay_ns:
            out.append(self._flush_imu())
        if self._baro.t and mono_ns - self._baro.first_mono_ns >= self.max_batch_delay_ns:
            out.append(self._flush_baro())
        return out


def _open(connection: str, *, baud: int, source_system: int, source_component: int):
    """A pymavlink connection speaking MAVLink 2 (parses MAVLink 1 too) with the ardupilotmega dialect."""
    # pymavlink picks its dialect module from this process-wide variable (and sets it itself on the first
    # MAVLink 2 byte); ArduPilot and PX4 speak MAVLink 2, whose parser also reads MAVLink 1 frames.
    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil

    try:
        return mavutil.mavlink_connection(connection, baud=baud, source_system=source_system,
                                          source_component=source_component, dialect="ardupilotmega",
                                          autoreconnect=connection.startswith("tcp:"))
    except Exception as exc:  # serial.SerialException, OSError, socket.gaierror, ...
        raise InputError(f"MAVLink connection {connection!r}: {exc} (pass e.g. udpin:0.0.0.0:14550, "
                         "tcp:127.0.0.1:5760 or /dev/ttyACM0,115200)") from exc


def connection_lock(conn) -> threading.Lock:
    """A lock shared by everything that sends on one pymavlink connection (pymavlink's send is not thread-safe)."""
    lock = getattr(conn, "_starfusion_send_lock", None)
    if lock is None:
        lock = threading.Lock()
        setattr(conn, "_starfusion_send_lock", lock)
    return lock


class MavlinkImuSource:
    """``Source``: an autopilot's IMU and barometer over MAVLink (module docstring: messages, axes, time).

    connection: a pymavlink connection string or an open pymavlink connection (then shared, e.g. with
    ``GpsInputSink``, and not closed by ``stop``). request_rate_hz: if set, on the autopilot's first
    HEARTBEAT ask it (MAV_CMD_SET_MESSAGE_INTERVAL) for the IMU message (``imu`` must name one) at this
    rate, SCALED_PRESSURE at up to 10 Hz and SYSTEM_TIME at 1 Hz. Other keywords: ``MavlinkDecoder``.
    """

    def __init__(self, connection, *, name: str = "mavlink", baud: int = 115200, source_system: int = 255,
                 source_component: int = 191, request_rate_hz: float | None = None,
                 clock: Callable[[], int] = time.time_ns, monotonic: Callable[[], int] = time.monotonic_ns,
                 **decoder_options):
        self.name = name
        self.decoder = MavlinkDecoder(name, **decoder_options)
        if request_rate_hz is not None and (self.decoder.imu == "auto" or not request_rate_hz > 0):
            raise InputError("request_rate_hz: pass a positive rate and name the IMU message (imu=...) to request")
        self.request_rate_hz = request_rate_hz
        self._clock, self._mono = clock, monotonic
        if isinstance(connection, str):
            self.connection = _open(connection, baud=baud, source_system=source_system,
                                    source_component=source_component)
            self._owns = True
        else:
            self.connection = connection
            self._owns = False
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._requested = False

    def start(self, sink: EventSink) -> None:
        if self._thread is not None:
            raise RuntimeError(f"{self.name}: already started")
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, args=(sink,), name=f"{self.name}-recv", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._owns:
            try:
                self.connection.close()
            except Exception:  # already closed
                pass

    def _request(self, heartbeat) -> None:
        target = (heartbeat.get_srcSystem(), heartbeat.get_srcComponent())
        rates = {self.decoder.imu: self.request_rate_hz, "SCALED_PRESSURE": min(self.request_rate_hz, 10.0),
                 "SYSTEM_TIME": 1.0}
        with connection_lock(self.connection):
            for message, hz in rates.items():
                self.connection.mav.command_long_send(target[0], target[1], _MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                                      _MESSAGE_IDS[message], 1e6 / hz, 0, 0, 0, 0, 0)
        self._requested = True

    def _run(self, sink: EventSink) -> None:
        def deliver(events):
            for event in events:
                try:
                    sink(event)
                except Exception:
                    log.exception("%s: the sink failed on %s", self.name, type(event).__name__)

        failed = False
        while not self._stop.is_set():
            try:
                msg = self.connection.recv_match(blocking=True, timeout=0.05)
            except Exception as exc:  # a serial port unplugged, a socket closed
                if not failed:
                    failed = True
                    deliver([SourceStatus(self.name, f"MAVLink link error: {exc}", False, self._clock())])
                self._stop.wait(0.2)
                msg = None
            now, mono = self._clock(), self._mono()
            if msg is not None:
                if failed:
                    failed = False
                    deliver([SourceStatus(self.name, "MAVLink link back", True, now)])
                if (self.request_rate_hz is not None and not self._requested and msg.get_type() == "HEARTBEAT"
                        and getattr(msg, "autopilot", 8) != 8):
                    try:
                        self._request(msg)
                    except Exception as exc:
                        log.warning("%s: could not request message rates: %s", self.name, exc)
                deliver(self.decoder.handle(msg, now, mono))
            deliver(self.decoder.poll(now, mono))
        deliver(self.decoder.flush())


__all__ = ["AutopilotClock", "G0_M_S2", "IMU_MESSAGES", "MavlinkDecoder", "MavlinkImuSource", "TIME_SOURCES",
           "connection_lock", "parse_raw_imu_scale"]
