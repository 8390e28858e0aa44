"""What live sources hand the session, and what the session hands its sinks (pure data, no I/O).

Times are int ns since the POSIX epoch, UTC (docs/conventions.md); a
sensor's own stamp (``t_ns``) is kept apart from when the host received the
sample (``received_ns``, also UTC from the host clock), so latency can be
measured. IMU samples are in the estimator's FRD body axes (a source that
reads another frame rotates them first, as the log reader does).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Protocol

import numpy as np

from starfusion.flightlog.types import CameraFrame


@dataclass(frozen=True, eq=False)
class ImuBatch:
    """Consecutive IMU samples: (N,) stamps, (N, 3) specific force m/s^2 and rate rad/s, body FRD."""

    t_ns: np.ndarray
    accel_body_m_s2: np.ndarray
    gyro_body_rad_s: np.ndarray
    received_ns: int = 0


@dataclass(frozen=True, eq=False)
class BaroBatch:
    """Static pressure samples (Pa) and their variance (Pa^2, 0 = unknown)."""

    t_ns: np.ndarray
    pressure_pa: np.ndarray
    variance_pa2: np.ndarray
    received_ns: int = 0


@dataclass(frozen=True, eq=False)
class FrameEvent:
    """One star-camera frame (stamp = mid-exposure of the centre row), as it arrived."""

    frame: CameraFrame
    received_ns: int = 0
    sensor_temperature_c: float = float("nan")
    clock_source: str = "host"  # how the host clock was disciplined (e.g. "chrony+pps", "host")


@dataclass(frozen=True)
class SourceStatus:
    """A source's health: ``healthy`` False while it is down (camera gone, IMU silent, clock jump);
    ``ended``: it has nothing more to give (a replay played to its end, a capture of N frames done)."""

    source: str
    message: str
    healthy: bool
    t_ns: int = 0
    ended: bool = False


Event = ImuBatch | BaroBatch | FrameEvent | SourceStatus
EventSink = Callable[[Event], None]


class Source(Protocol):
    """A live input: ``start(sink)`` begins delivering events (from its own thread), ``stop()`` ends it."""

    name: str

    def start(self, sink: EventSink) -> None: ...

    def stop(self) -> None: ...


@dataclass(frozen=True)
class LiveState:
    """One output position: the online estimate propagated to ``t_ns`` (or no estimate: ``valid`` False).

    covariance_enu_m2: 3x3 position covariance in the local ENU axes.
    velocity_enu_m_s and velocity_sigma_m_s: NaN when unknown.
    """

    t_ns: int
    valid: bool
    latitude_deg: float = float("nan")
    longitude_deg: float = float("nan")
    altitude_m: float = float("nan")  # ellipsoidal (WGS84)
    covariance_enu_m2: np.ndarray = field(default_factory=lambda: np.full((3, 3), np.nan))
    velocity_enu_m_s: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    velocity_sigma_m_s: float = float("nan")
    reason: str = ""  # why not valid, or what degrades it

    @property
    def horizontal_sigma_m(self) -> float:
        c = self.covariance_enu_m2
        return float(np.sqrt(max(c[0, 0] + c[1, 1], 0.0))) if self.valid else float("nan")

    @property
    def vertical_sigma_m(self) -> float:
        return float(np.sqrt(max(self.covariance_enu_m2[2, 2], 0.0))) if self.valid else float("nan")


class PositionSink(Protocol):
    """A live output (GPS_INPUT, NMEA): ``send(state)`` at the output rate; ``close()`` at the end."""

    name: str

    def send(self, state: LiveState) -> None: ...

    def close(self) -> None: ...
