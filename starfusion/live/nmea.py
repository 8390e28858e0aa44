"""Live positions as NMEA 0183 GGA, RMC and GST sentences over UDP, TCP or a serial port (docs/live.md).

``nmea_sentences(state)`` builds the three sentences with pynmea2 (checksums, CR LF);
``NmeaSink(target)`` writes them from its own thread, at most ``rate_hz`` times a second:

- ``udp:HOST:PORT``: one datagram per state (the three sentences); a broadcast address works.
- ``tcp:PORT`` or ``tcp:HOST:PORT``: a server the consumers connect to (several at once;
  a client that stops reading for 1 s is dropped). Port 0 picks a free one (``port``).
- ``serial:DEV:BAUD``: a serial port (pyserial; also its URLs, e.g. ``serial:loop://:9600``).

What is written:

- Talker ``GP`` (``talker``): what most consumers accept; the fix is not from GPS.
- GGA quality: 0 without an estimate (``state.valid`` False: empty position fields);
  with one, ``quality`` (default 6, "estimated (dead reckoning)": a celestial fix fused
  with an IMU is neither a GNSS nor a differential fix). Satellites ``00``; HDOP empty
  (no satellite geometry) unless ``hdop`` is given.
- GGA altitude: "above mean sea level" plus the geoid separation field. No geoid model
  ships offline with the project, so without ``geoid_separation_m`` the altitude field
  is the ellipsoidal height and the separation ``0.0`` (their sum, the ellipsoidal
  height, is right; the MSL altitude is off by the undulation, -107 to +86 m). With it:
  altitude = ellipsoidal height - N, separation N.
- RMC: status ``A`` with an estimate, ``V`` without; speed (knots) and true course from
  the ENU velocity (empty when unknown); mode indicator ``E`` (estimated) for quality 6,
  ``A`` for 1, ``D`` for 2, ``N`` without an estimate. Magnetic variation empty.
- GST: RMS of residuals empty; the 1-sigma semi-major and semi-minor axes (m) of the
  horizontal error ellipse and the major axis' direction (degrees from true north,
  clockwise, 0-180); 1-sigma of latitude (north, m), longitude (east, m) and altitude
  (m), all from the state's ENU covariance. Empty without an estimate.

Positions are written with 6 decimals of arc minutes (2 mm), times as hhmmss.ss UTC.
"""

from __future__ import annotations

import datetime as _dt
import logging
import math
import socket
import threading

import numpy as np

from starfusion.errors import InputError
from starfusion.live.events import LiveState
from starfusion.live.sinkthread import LatestStateWorker

log = logging.getLogger(__name__)

NS_PER_S = 1_000_000_000
KNOTS_PER_M_S = 3600.0 / 1852.0
_MODE = {1: "A", 2: "D", 6: "E"}
_CLIENT_TIMEOUT_S = 1.0


def _utc(t_ns: int) -> tuple[str, str]:
    """("hhmmss.ss", "ddmmyy") of a UTC instant (POSIX ns), centiseconds truncated."""
    sec, ns = divmod(int(t_ns), NS_PER_S)
    d = _dt.datetime.fromtimestamp(sec, tz=_dt.timezone.utc)
    return f"{d:%H%M%S}.{ns // 10_000_000:02d}", f"{d:%d%m%y}"


def _angle(value_deg: float, degree_digits: int) -> str:
    """dddmm.mmmmmm of |value| (6 decimals of minutes, rounded, carried into the degrees)."""
    micro_min = int(round(abs(value_deg) * 60e6))
    deg, micro = divmod(micro_min, 60_000_000)
    return f"{deg:0{degree_digits}d}{micro // 1_000_000:02d}.{micro % 1_000_000:06d}"


def _num(value: float, fmt: str) -> str:
    return format(value, fmt) if math.isfinite(value) else ""


def error_ellipse(covariance_enu_m2) -> tuple[float, float, float]:
    """(semi-major sigma m, semi-minor sigma m, major axis direction deg from north clockwise, [0, 180))."""
    c = np.asarray(covariance_enu_m2, dtype=np.float64)[:2, :2]
    if not np.all(np.isfinite(c)):
        return math.nan, math.nan, math.nan
    c = 0.5 * (c + c.T)
    w, v = np.linalg.eigh(c)
    east, north = v[0, 1], v[1, 1]
    direction = math.degrees(math.atan2(east, north)) % 180.0
    return math.sqrt(max(w[1], 0.0)), math.sqrt(max(w[0], 0.0)), direction


def nmea_sentences(state: LiveState, *, talker: str = "GP", quality: int = 6,
                   geoid_separation_m: float | None = None, hdop: float | None = None) -> list[str]:
    """GGA, RMC and GST of one state (module docstring), each ``$...*HH\\r\\n``."""
    import pynmea2

    hms, dmy = _utc(state.t_ns)
    valid = bool(state.valid) and all(math.isfinite(float(x)) for x in
                                      (state.latitude_deg, state.longitude_deg, state.altitude_m))
    if valid:
        lat = (_angle(state.latitude_deg, 2), "N" if state.latitude_deg >= 0 else "S")
        lon = (_angle(state.longitude_deg, 3), "E" if state.longitude_deg >= 0 else "W")
        n = 0.0 if geoid_separation_m is None else float(geoid_separation_m)
        alt = (f"{state.altitude_m - n:.3f}", "M", f"{n:.1f}", "M")
        gga_q = str(int(quality))
        hd = "" if hdop is None else f"{hdop:.1f}"
    else:
        lat, lon, alt, gga_q, hd = ("", ""), ("", ""), ("", "", "", ""), "0", ""
    gga = pynmea2.GGA(talker, "GGA", (hms, *lat, *lon, gga_q, "00", hd, *alt, "", ""))

    v = np.asarray(state.velocity_enu_m_s, dtype=np.float64)
    if valid and np.all(np.isfinite(v[:2])):
        speed = f"{math.hypot(v[0], v[1]) * KNOTS_PER_M_S:.2f}"
        course = f"{math.degrees(math.atan2(v[0], v[1])) % 360.0:.1f}"
    else:
        speed = course = ""
    mode = _MODE.get(int(quality), "E") if valid else "N"
    rmc = pynmea2.RMC(talker, "RMC", (hms, "A" if valid else "V", *lat, *lon, speed, course, dmy, "", "", mode))

    if valid:
        major, minor, direction = error_ellipse(state.covariance_enu_m2)
        c = np.asarray(state.covariance_enu_m2, dtype=np.float64)
        sig = [math.sqrt(max(float(c[i, i]), 0.0)) if math.isfinite(float(c[i, i])) else math.nan for i in (1, 0, 2)]
        gst_fields = (hms, "", _num(major, ".2f"), _num(minor, ".2f"), _num(direction, ".1f"),
                      *(_num(s, ".2f") for s in sig))
    else:
        gst_fields = (hms, "", "", "", "", "", "", "")
    gst = pynmea2.GST(talker, "GST", gst_fields)
    return [m.render(checksum=True, dollar=True, newline=True) for m in (gga, rmc, gst)]


# -- transports ---------------------------------------------------------------------------------------------


class _Udp:
    def __init__(self, host: str, port: int):
        self.address = (host, port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)

    def write(self, data: bytes) -> None:
        self.sock.sendto(data, self.address)

    def close(self) -> None:
        self.sock.close()


class _TcpServer:
    def __init__(self, host: str, port: int):
        self.server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.server.bind((host, port))
        self.server.listen(8)
        self.server.settimeout(0.2)
        self.port = self.server.getsockname()[1]
        self.clients: list[socket.socket] = []
        self._lock = threading.Lock()
        self._closed = threading.Event()
        self._thread = threading.Thread(target=self._accept, name=f"nmea-tcp-{self.port}", daemon=True)
        self._thread.start()

    def _accept(self) -> None:
        while not self._closed.is_set():
            try:
                client, address = self.server.accept()
            except (socket.timeout, TimeoutError):
                continue
            except OSError:
                return
            client.settimeout(_CLIENT_TIMEOUT_S)
            client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            log.info("nmea: TCP client %s:%s connected", *address[:2])
            with self._lock:
                self.clients.append(client)

    def write(self, data: bytes) -> None:
        with self._lock:
            clients = list(self.clients)
        for client in clients:
            try:
                client.sendall(data)
            except OSError as exc:  # gone, or not reading
                log.info("nmea: TCP client dropped (%s)", exc)
                with self._lock:
                    if client in self.clients:
                        self.clients.remove(client)
                client.close()

    def close(self) -> None:
        self._closed.set()
        self.server.close()
        self._thread.join(timeout=1.0)
        with self._lock:
            for client in self.clients:
                client.close()
            self.clients.clear()


class _Serial:
    def __init__(self, device: str, baud: int):
        import serial

        try:
            self.port = serial.serial_for_url(device, baudrate=baud, write_timeout=1.0)
        except (serial.SerialException, ValueError) as exc:
            raise InputError(f"NMEA serial port {device!r} at {baud} baud: {exc}") from exc

    def write(self, data: bytes) -> None:
        self.port.write(data)

    def close(self) -> None:
        self.port.close()


def _transport(target: str):
    kind, sep, rest = str(target).partition(":")
    hint = "pass udp:HOST:PORT, tcp:PORT (or tcp:HOST:PORT) or serial:DEV:BAUD"
    try:
        if kind == "udp" and sep:
            host, _, port = rest.rpartition(":")
            if not host:
                raise ValueError("no host")
            return _Udp(host, int(port))
        if kind == "tcp" and sep:
            host, _, port = rest.rpartition(":")
            return _TcpServer(host or "0.0.0.0", int(port))
        if kind == "serial" and sep:
            device, _, baud = rest.rpartition(":")
            if not device:
                raise ValueError("no device")
            return _Serial(device, int(baud))
    except ValueError as exc:
        raise InputError(f"NMEA target {target!r}: {exc}; {hint}") from exc
    except OSError as exc:
        raise InputError(f"NMEA target {target!r}: {exc}") from exc
    raise InputError(f"NMEA target {target!r}: {hint}")


class NmeaSink:
    """``PositionSink``: GGA, RMC and GST (``nmea_sentences``) to ``target`` (module docstring)."""

    def __init__(self, target: str, rate_hz: float | None = 5.0, *, talker: str = "GP", quality: int = 6,
                 geoid_separation_m: float | None = None, hdop: float | None = None):
        if len(talker) != 2 or not talker.isalpha() or not talker.isupper():
            raise InputError(f"talker {talker!r}: pass two capital letters (GP, GN, IN)")
        if int(quality) not in range(1, 10):
            raise InputError(f"GGA quality {quality}: pass 1 to 9 (6 = estimated / dead reckoning)")
        self.target = target
        self.name = f"nmea({target})"
        self.options = dict(talker=talker, quality=int(quality), geoid_separation_m=geoid_separation_m, hdop=hdop)
        self.transport = _transport(target)
        self._closed = False
        self._worker = LatestStateWorker(self._write, rate_hz, self.name)

    @property
    def port(self) -> int | None:
        """The TCP server's port (useful with ``tcp:0``), else None."""
        return getattr(self.transport, "port", None) if isinstance(self.transport, _TcpServer) else None

    @property
    def serial_port(self):
        """The pyserial port object of a ``serial:`` target, else None."""
        return self.transport.port if isinstance(self.transport, _Serial) else None

    @property
    def sent(self) -> int:
        return self._worker.written

    def send(self, state: LiveState) -> None:
        self._worker.offer(state)

    def _write(self, state: LiveState) -> None:
        self.transport.write("".join(nmea_sentences(state, **self.options)).encode("ascii"))

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._worker.close()
        self.transport.close()


__all__ = ["NmeaSink", "error_ellipse", "nmea_sentences"]
