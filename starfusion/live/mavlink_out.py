"""Live positions to an autopilot as MAVLink ``GPS_INPUT`` (ArduPilot ``GPS1_TYPE=14``, docs/live.md).

``gps_input_fields(state)`` is the message as a dict (pure); ``GpsInputSink`` sends it
from its own thread (``sinkthread``), at most ``rate_hz`` times a second, the newest
state each time (``send`` never blocks the session).

What each field carries:

- ``time_usec``: the state's time, UNIX us (UTC). ``time_week``/``time_week_ms``: the
  same instant in GPS time (GPS = UTC + (TAI-UTC) - 19 s, TAI-UTC from the leap-second
  table of astropy-iers-data, no network; past the table's expiry the last value is
  used and a ``LeapSecondTableWarning`` is issued once). ArduPilot uses the week and
  ms to correct the link's jitter.
- ``lat``/``lon``: degE7 of the state's geodetic WGS84 latitude and longitude.
- ``alt``: the definition wants metres above mean sea level; the estimate is
  ellipsoidal. No geoid model ships offline with the project, so ``alt`` = ellipsoidal
  height - ``geoid_separation_m`` when that is given (the geoid's height above the
  ellipsoid where you fly, from a chart or a GNSS receiver's GGA), else the
  ellipsoidal height itself (off from MSL by the undulation, -107 to +86 m).
- ``vn``/``ve``/``vd``: the state's ENU velocity as north, east, down (ignored when NaN).
- ``horiz_accuracy``: 1-sigma in metres along the worst horizontal axis (sqrt of the
  largest eigenvalue of the ENU covariance's horizontal block): ArduPilot's EKF takes it
  as the 1-sigma noise of north and east alike (it caps it at 100 m). ``vert_accuracy``:
  1-sigma up. ``speed_accuracy``: the state's velocity sigma.
- ``hdop``/``vdop``: not known (a star fix has no satellite geometry): UINT16_MAX with
  their ignore flags, unless ``dop`` is given.
- ``fix_type``: 3 (3D) with a valid estimate, 0 without (then ``satellites_visible`` 0
  and every ignore flag set); ``satellites_visible`` with an estimate:
  ``satellites_valid`` (default 0: there are none).
- ``ignore_flags``: set for every field not provided; ``gps_id`` 0 (``gps_id``); ``yaw`` 0
  (not available).
"""

from __future__ import annotations

import math
import threading
import warnings
from functools import lru_cache

import numpy as np

from starfusion.errors import InputError, StarfusionWarning
from starfusion.live.events import LiveState
from starfusion.live.mavlink_in import _open, connection_lock
from starfusion.live.sinkthread import LatestStateWorker

NS_PER_S = 1_000_000_000
GPS_EPOCH_UNIX_S = 315_964_800  # 1980-01-06T00:00:00Z
GPS_MINUS_TAI_S = -19
SECONDS_PER_WEEK = 604_800
UINT16_MAX = 65535

# GPS_INPUT_IGNORE_FLAGS (common.xml)
IGNORE_ALT = 1
IGNORE_HDOP = 2
IGNORE_VDOP = 4
IGNORE_VEL_HORIZ = 8
IGNORE_VEL_VERT = 16
IGNORE_SPEED_ACCURACY = 32
IGNORE_HORIZONTAL_ACCURACY = 64
IGNORE_VERTICAL_ACCURACY = 128
IGNORE_ALL = 255

FIX_NONE = 0
FIX_3D = 3


class LeapSecondTableWarning(StarfusionWarning):
    """A time past the leap-second table's expiry: GPS time assumes no leap second was added since."""


@lru_cache(maxsize=1)
def _leap_table() -> tuple[np.ndarray, np.ndarray, int]:
    """(step times UNIX ns, TAI-UTC s from then on, expiry UNIX ns) from astropy-iers-data's file (no download)."""
    from astropy.utils import iers

    table = iers.LeapSeconds.from_iers_leap_seconds(iers.IERS_LEAP_SECOND_FILE)
    mjd = np.asarray(table["mjd"], dtype=np.int64)
    steps = (mjd - 40587) * 86400 * NS_PER_S
    tai_utc = np.asarray(table["tai_utc"], dtype=np.int64)
    expires_mjd = int(round(float(table.expires.mjd)))
    return steps, tai_utc, (expires_mjd - 40587) * 86400 * NS_PER_S


_warned_expiry = False


def tai_minus_utc_s(t_utc_ns: int) -> int:
    """TAI - UTC (whole seconds) at a UTC instant from 1972 on."""
    global _warned_expiry
    steps, tai_utc, expires = _leap_table()
    t = int(t_utc_ns)
    if t < steps[0]:
        raise InputError(f"time {t} ns: before 1972, outside the leap-second table")
    if t > expires and not _warned_expiry:
        _warned_expiry = True
        warnings.warn("the time is past the expiry of astropy-iers-data's leap-second table: GPS time assumes no "
                      "leap second since (update astropy-iers-data)", LeapSecondTableWarning, stacklevel=2)
    return int(tai_utc[int(np.searchsorted(steps, t, side="right")) - 1])


def gps_week_ms(t_utc_ns: int) -> tuple[int, int]:
    """(GPS week, ms of the week, truncated) of a UTC instant (POSIX ns)."""
    gps_ns = int(t_utc_ns) + (tai_minus_utc_s(t_utc_ns) + GPS_MINUS_TAI_S) * NS_PER_S - GPS_EPOCH_UNIX_S * NS_PER_S
    if gps_ns < 0:
        raise InputError(f"time {t_utc_ns} ns: before the GPS epoch (1980-01-06)")
    week, ns_of_week = divmod(gps_ns, SECONDS_PER_WEEK * NS_PER_S)
    return int(week), int(ns_of_week // 1_000_000)


def horizontal_accuracy_m(covariance_enu_m2) -> float:
    """1-sigma along the worst horizontal axis: sqrt of the largest eigenvalue of the ENU covariance's 2x2 block."""
    c = np.asarray(covariance_enu_m2, dtype=np.float64)[:2, :2]
    if not np.all(np.isfinite(c)):
        return math.nan
    return float(math.sqrt(max(float(np.linalg.eigvalsh(0.5 * (c + c.T))[-1]), 0.0)))


def _finite(*values) -> bool:
    return all(math.isfinite(float(v)) for v in values)


def gps_input_fields(state: LiveState, *, geoid_separation_m: float | None = None, satellites_valid: int = 0,
                     dop: float | None = None, gps_id: int = 0) -> dict:
    """The GPS_INPUT message for one state, as pymavlink's ``gps_input_send`` keywords (module docstring)."""
    week, week_ms = gps_week_ms(state.t_ns)
    fields = dict(time_usec=int(state.t_ns) // 1000, gps_id=int(gps_id), ignore_flags=IGNORE_ALL,
                  time_week_ms=week_ms, time_week=week, fix_type=FIX_NONE, lat=0, lon=0, alt=0.0,
                  hdop=float(UINT16_MAX), vdop=float(UINT16_MAX), vn=0.0, ve=0.0, vd=0.0, speed_accuracy=0.0,
                  horiz_accuracy=0.0, vert_accuracy=0.0, satellites_visible=0, yaw=0)
    if not (state.valid and _finite(state.latitude_deg, state.longitude_deg, state.altitude_m)):
        return fields
    ignore = 0
    fields["fix_type"] = FIX_3D
    fields["satellites_visible"] = int(satellites_valid)
    fields["lat"] = int(round(state.latitude_deg * 1e7))
    fields["lon"] = int(round(state.longitude_deg * 1e7))
    n = 0.0 if geoid_separation_m is None else float(geoid_separation_m)
    fields["alt"] = float(state.altitude_m) - n
    if dop is not None:
        fields["hdop"] = fields["vdop"] = float(dop)
    else:
        ignore |= IGNORE_HDOP | IGNORE_VDOP
    v = np.asarray(state.velocity_enu_m_s, dtype=np.float64)
    if _finite(v[0], v[1]):
        fields["vn"], fields["ve"] = float(v[1]), float(v[0])
    else:
        ignore |= IGNORE_VEL_HORIZ
    if _finite(v[2]):
        fields["vd"] = float(-v[2])
    else:
        ignore |= IGNORE_VEL_VERT
    if _finite(state.velocity_sigma_m_s) and state.velocity_sigma_m_s >= 0:
        fields["speed_accuracy"] = float(state.velocity_sigma_m_s)
    else:
        ignore |= IGNORE_SPEED_ACCURACY
    h = horizontal_accuracy_m(state.covariance_enu_m2)
    if _finite(h):
        fields["horiz_accuracy"] = h
    else:
        ignore |= IGNORE_HORIZONTAL_ACCURACY
    cuu = float(np.asarray(state.covariance_enu_m2, dtype=np.float64)[2, 2])
    if _finite(cuu):
        fields["vert_accuracy"] = math.sqrt(max(cuu, 0.0))
    else:
        ignore |= IGNORE_VERTICAL_ACCURACY
    fields["ignore_flags"] = ignore
    return fields


class GpsInputSink:
    """``PositionSink``: GPS_INPUT to an autopilot over MAVLink (module docstring: the fields).

    connection: a pymavlink connection string (``udpout:HOST:PORT``, ``tcp:HOST:PORT``, ``/dev/ttyX,BAUD``;
    a ``udpin:`` link sends to every peer it has heard from) or an open pymavlink connection, e.g.
    ``MavlinkImuSource(...).connection`` to send on the link the IMU comes in on (then not closed here).
    rate_hz: at most this many messages a second (the newest state each time; a state is never repeated).
    """

    name = "gps_input"

    def __init__(self, connection, rate_hz: float = 5.0, *, geoid_separation_m: float | None = None,
                 satellites_valid: int = 0, dop: float | None = None, gps_id: int = 0, baud: int = 115200,
                 source_system: int = 255, source_component: int = 191):
        if geoid_separation_m is not None and not (math.isfinite(geoid_separation_m)
                                                   and abs(geoid_separation_m) < 200):
            raise InputError(f"geoid_separation_m {geoid_separation_m}: pass the geoid's height above the WGS84 "
                             "ellipsoid in metres (-107 to +86 on Earth)")
        if not 0 <= int(satellites_valid) <= 255 or not 0 <= int(gps_id) <= 255:
            raise InputError("satellites_valid and gps_id: pass 0 to 255")
        self.options = dict(geoid_separation_m=geoid_separation_m, satellites_valid=int(satellites_valid),
                            dop=dop, gps_id=int(gps_id))
        if isinstance(connection, str):
            self.connection = _open(connection, baud=baud, source_system=source_system,
                                    source_component=source_component)
            self._owns = True
        else:
            self.connection = connection
            self._owns = False
        self._lock = connection_lock(self.connection)
        self._closed = threading.Event()
        self._worker = LatestStateWorker(self._write, rate_hz, self.name)

    @property
    def sent(self) -> int:
        return self._worker.written

    def send(self, state: LiveState) -> None:
        self._worker.offer(state)

    def _write(self, state: LiveState) -> None:
        fields = gps_input_fields(state, **self.options)
        with self._lock:
            self.connection.mav.gps_input_send(**fields)

    def close(self) -> None:
        if self._closed.is_set():
            return
        self._closed.set()
        self._worker.close()
        if self._owns:
            try:
                self.connection.close()
            except Exception:
                pass


__all__ = ["FIX_3D", "FIX_NONE", "GpsInputSink", "LeapSecondTableWarning", "gps_input_fields", "gps_week_ms",
           "horizontal_accuracy_m", "tai_minus_utc_s"]
