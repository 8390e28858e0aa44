"""NMEA GGA/RMC/GST over UDP, TCP and a serial port, read back by a parser written here (not pynmea2)."""

import datetime as dt
import math
import socket
import time

import numpy as np
import pytest

from starfusion.errors import InputError
from starfusion.live.events import LiveState
from starfusion.live.nmea import NmeaSink, nmea_sentences
from starfusion.timeutil import parse_utc_ns

T = parse_utc_ns("2026-02-28T23:59:58.767Z")


# -- an independent reader: framing, checksum, fields -----------------------------------------------------------


def parse(sentence: str) -> tuple[str, list[str]]:
    """'$TTSSS,f1,...*HH\\r\\n' -> ('TTSSS', [f1, ...]); checks the framing and the XOR checksum."""
    assert sentence.startswith("$") and sentence.endswith("\r\n"), repr(sentence)
    body, star, checksum = sentence[1:-2].rpartition("*")
    assert star and len(checksum) == 2, repr(sentence)
    x = 0
    for ch in body.encode("ascii"):
        x ^= ch
    assert x == int(checksum, 16), f"checksum {checksum} != {x:02X} in {sentence!r}"
    fields = body.split(",")
    return fields[0], fields[1:]


def split_lines(data: bytes) -> list[str]:
    text = data.decode("ascii")
    return [line + "\r\n" for line in text.split("\r\n") if line]


def degrees(value: str, hemisphere: str, degree_digits: int) -> float:
    d = int(value[:degree_digits]) + float(value[degree_digits:]) / 60.0
    return -d if hemisphere in "SW" else d


def by_type(sentences):
    out = {}
    for s in sentences:
        kind, fields = parse(s)
        out[kind] = fields
    return out


def rotated_covariance(major, minor, direction_deg, up):
    """ENU covariance of an ellipse whose major axis points direction_deg east of north."""
    a = math.radians(direction_deg)
    major_axis = np.array([math.sin(a), math.cos(a)])  # (east, north)
    minor_axis = np.array([math.cos(a), -math.sin(a)])
    c = np.zeros((3, 3))
    c[:2, :2] = major**2 * np.outer(major_axis, major_axis) + minor**2 * np.outer(minor_axis, minor_axis)
    c[2, 2] = up**2
    return c


STATE = LiveState(T, True, -12.3456789, -77.0123456, 152.75, rotated_covariance(40.0, 15.0, 30.0, 60.0),
                  np.array([-6.0, 8.0, 0.5]), 0.3)


def check_valid(sentences, state=STATE, quality="6", separation=None):
    f = by_type(sentences)
    assert set(f) == {"GPGGA", "GPRMC", "GPGST"}
    gga, rmc, gst = f["GPGGA"], f["GPRMC"], f["GPGST"]
    assert gga[0] == "235958.76" and rmc[0] == gga[0] and gst[0] == gga[0]
    assert abs(degrees(gga[1], gga[2], 2) - state.latitude_deg) < 1e-7
    assert abs(degrees(gga[3], gga[4], 3) - state.longitude_deg) < 1e-7
    assert gga[5] == quality and gga[6] == "00" and gga[7] == ""
    n = 0.0 if separation is None else separation
    assert float(gga[8]) == pytest.approx(state.altitude_m - n, abs=1e-3) and gga[9] == "M"
    assert float(gga[10]) == pytest.approx(n) and gga[11] == "M"
    assert float(gga[8]) + float(gga[10]) == pytest.approx(state.altitude_m, abs=1e-3)  # the ellipsoidal height
    assert rmc[1] == "A" and degrees(rmc[2], rmc[3], 2) == pytest.approx(state.latitude_deg, abs=1e-7)
    assert float(rmc[6]) == pytest.approx(10.0 * 3600 / 1852, abs=0.01)  # 10 m/s in knots
    assert float(rmc[7]) == pytest.approx(360 - math.degrees(math.atan2(6, 8)), abs=0.05)  # north-west-ish
    assert rmc[8] == dt.datetime(2026, 2, 28).strftime("%d%m%y") and rmc[11] == "E"
    assert gst[1] == ""
    assert (float(gst[2]), float(gst[3]), float(gst[4])) == pytest.approx((40.0, 15.0, 30.0), abs=0.01)
    c = state.covariance_enu_m2
    assert float(gst[5]) == pytest.approx(math.sqrt(c[1, 1]), abs=0.01)  # latitude: north
    assert float(gst[6]) == pytest.approx(math.sqrt(c[0, 0]), abs=0.01)  # longitude: east
    assert float(gst[7]) == pytest.approx(60.0, abs=0.01)


def test_sentences_valid_and_invalid():
    check_valid(nmea_sentences(STATE))
    check_valid(nmea_sentences(STATE, geoid_separation_m=-23.5), separation=-23.5)
    f = by_type(nmea_sentences(LiveState(T, False, reason="no stars")))
    assert f["GPGGA"][5] == "0" and f["GPGGA"][1:5] == ["", "", "", ""] and f["GPGGA"][8] == ""
    assert f["GPRMC"][1] == "V" and f["GPRMC"][11] == "N" and f["GPRMC"][2] == ""
    assert f["GPGST"][2:] == [""] * 6


def test_angles_round_into_the_next_degree():
    s = LiveState(T, True, 9.99999999999, 179.99999999999, 0.0, np.diag([1.0, 1.0, 1.0]))
    gga = by_type(nmea_sentences(s))["GPGGA"]
    assert gga[1] == "1000.000000" and gga[3] == "18000.000000"


def test_udp():
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(3.0)
    sink = NmeaSink(f"udp:127.0.0.1:{rx.getsockname()[1]}", rate_hz=None)
    try:
        sink.send(STATE)
        data, _ = rx.recvfrom(4096)
    finally:
        sink.close()
        rx.close()
    check_valid(split_lines(data))


def _read_lines(sock, n, timeout_s=3.0):
    sock.settimeout(timeout_s)
    data = b""
    while data.count(b"\r\n") < n:
        chunk = sock.recv(4096)
        assert chunk, "connection closed"
        data += chunk
    return split_lines(data)


def test_tcp_server_with_two_clients():
    sink = NmeaSink("tcp:127.0.0.1:0", rate_hz=None)
    clients = []
    try:
        for _ in range(2):
            clients.append(socket.create_connection(("127.0.0.1", sink.port), timeout=3))
        deadline = time.monotonic() + 3
        while len(sink.transport.clients) < 2 and time.monotonic() < deadline:
            time.sleep(0.01)
        sink.send(STATE)
        for c in clients:
            check_valid(_read_lines(c, 3))
        clients[0].close()  # one leaves: the other still gets the next state
        sink.send(LiveState(T + 1_000_000_000, False))
        lines = _read_lines(clients[1], 3)
        assert by_type(lines)["GPGGA"][5] == "0"
    finally:
        for c in clients:
            c.close()
        sink.close()


def test_serial_loopback_url():
    sink = NmeaSink("serial:loop://:9600", rate_hz=None, quality=1)
    port = sink.serial_port
    try:
        sink.send(STATE)
        data = b""
        deadline = time.monotonic() + 3
        while data.count(b"\r\n") < 3 and time.monotonic() < deadline:
            data += port.read(port.in_waiting or 1)
    finally:
        sink.close()
    f = by_type(split_lines(data))
    assert f["GPGGA"][5] == "1" and f["GPRMC"][11] == "A"


def test_rate_limit_keeps_the_newest():
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(2.0)
    sink = NmeaSink(f"udp:127.0.0.1:{rx.getsockname()[1]}", rate_hz=5)
    try:
        sink.send(LiveState(T, True, 1.0, 2.0, 3.0, np.eye(3)))
        first, _ = rx.recvfrom(4096)
        t_first = time.monotonic()
        for k in range(1, 5):  # faster than 5 Hz: only the newest goes out, 0.2 s after the first
            sink.send(LiveState(T + k * 10_000_000, True, 1.0, 2.0, 3.0, np.eye(3)))
        second, _ = rx.recvfrom(4096)
        gap_s = time.monotonic() - t_first
        rx.settimeout(0.3)
        with pytest.raises(TimeoutError):  # nothing repeated
            rx.recvfrom(4096)
    finally:
        sink.close()
        rx.close()
    assert by_type(split_lines(first))["GPGGA"][0] == "235958.76"
    assert by_type(split_lines(second))["GPGGA"][0] == "235958.80"
    assert gap_s > 0.15 and sink._worker.dropped == 3


@pytest.mark.parametrize("target", ["udp:9999", "tcp:x", "serial:/dev/null", "file:out.nmea", "serial::9600"])
def test_bad_targets(target):
    with pytest.raises(InputError, match="NMEA target"):
        NmeaSink(target)
