"""MAVLink in (IMU, baro, SYSTEM_TIME -> events) and out (GPS_INPUT) over loopback UDP, and the decoder's logic."""

import math
import socket
import threading
import time

import numpy as np
import pytest

from starfusion.errors import InputError
from starfusion.live.events import BaroBatch, ImuBatch, LiveState, SourceStatus
from starfusion.live.mavlink_in import MavlinkDecoder, MavlinkImuSource, parse_raw_imu_scale
from starfusion.live.mavlink_out import GpsInputSink, gps_input_fields, gps_week_ms
from starfusion.timeutil import format_utc_ns, parse_utc_ns

T0_US = parse_utc_ns("2026-05-04T03:02:01Z") // 1000  # the autopilot's UTC at boot (us)
G = 9.80665


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(predicate, timeout_s=3.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.005)
    return predicate()


class Collector:
    def __init__(self):
        self.events, self.lock = [], threading.Lock()

    def __call__(self, event):
        with self.lock:
            self.events.append(event)

    def of(self, kind):
        with self.lock:
            return [e for e in self.events if isinstance(e, kind)]

    def imu(self):
        batches = self.of(ImuBatch)
        if not batches:
            return np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3))
        return (np.concatenate([b.t_ns for b in batches]), np.concatenate([b.accel_body_m_s2 for b in batches]),
                np.concatenate([b.gyro_body_rad_s for b in batches]))


@pytest.fixture
def link():
    """(source factory, simulated autopilot): the source listens on udpin, the autopilot sends to it."""
    from pymavlink import mavutil

    made = []

    def make(**options):
        port = free_udp_port()
        source = MavlinkImuSource(f"udpin:127.0.0.1:{port}", **options)
        autopilot = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1,
                                               dialect="ardupilotmega")
        sink = Collector()
        source.start(sink)
        made.append((source, autopilot))
        return source, autopilot, sink

    yield make
    for source, autopilot in made:
        source.stop()
        autopilot.close()


def highres(ap, boot_us, a, w, flags=0x3F):
    ap.mav.highres_imu_send(boot_us, *a, *w, 0.2, 0.0, 0.4, 1013.0, 0.0, 0.0, 25.0, flags)


def system_time(ap, boot_us, unix_offset_us=T0_US):
    ap.mav.system_time_send(unix_offset_us + boot_us, boot_us // 1000)


# -- loopback: the source's thread, scaling, UTC stamps --------------------------------------------------------


def test_highres_imu_held_until_system_time_then_stamped_in_utc(link, rng):
    source, ap, sink = link()
    boots = 10_000_000 + np.arange(25) * 10_000 + 7  # us since boot, 100 Hz, not on a ms boundary
    acc = rng.normal(0, 1, (25, 3)) + [0.0, 0.0, -G]
    gyr = rng.normal(0, 0.1, (25, 3))
    for k in range(5):  # before any SYSTEM_TIME: held
        highres(ap, int(boots[k]), acc[k], gyr[k])
    assert wait_for(lambda: any("holding" in s.message for s in sink.of(SourceStatus)))
    assert not sink.of(ImuBatch)
    system_time(ap, 10_045_000)
    for k in range(5, 25):
        highres(ap, int(boots[k]), acc[k], gyr[k])
    assert wait_for(lambda: len(sink.imu()[0]) == 25)
    t, a, w = sink.imu()
    np.testing.assert_array_equal(t, (T0_US + boots) * 1000)
    np.testing.assert_allclose(a, acc.astype(np.float32), rtol=0, atol=0)
    np.testing.assert_allclose(w, gyr.astype(np.float32), rtol=0, atol=0)
    assert all(len(b.t_ns) <= 10 for b in sink.of(ImuBatch))
    assert max(len(b.t_ns) for b in sink.of(ImuBatch)) == 10
    synced = [s for s in sink.of(SourceStatus) if s.message.startswith("clock:")]
    assert len(synced) == 1 and synced[0].healthy
    now = time.time_ns()
    assert all(abs(b.received_ns - now) < 5e9 for b in sink.of(ImuBatch))


def test_scaled_imu_and_pressure_scaled_to_si(link):
    source, ap, sink = link(imu="SCALED_IMU")
    system_time(ap, 5_000_000)
    sent = []
    for k in range(12):
        boot_ms = 5_010 + 20 * k
        a_mg, w_mrad = (12, -30 + k, -1003), (100, -250, 7 * k)
        ap.mav.scaled_imu2_send(boot_ms, 999, 999, 999, 999, 999, 999, 0, 0, 0)  # another IMU: not mixed in
        ap.mav.scaled_imu_send(boot_ms, *a_mg, *w_mrad, 0, 0, 0)
        sent.append((boot_ms, a_mg, w_mrad))
        if k % 4 == 0:
            ap.mav.scaled_pressure_send(boot_ms + 1, 1013.25 - k, 0.0, 2500)
    assert wait_for(lambda: len(sink.imu()[0]) == 12 and sum(len(b.t_ns) for b in sink.of(BaroBatch)) == 3)
    t, a, w = sink.imu()
    np.testing.assert_array_equal(t, [(T0_US + b * 1000) * 1000 for b, _, _ in sent])
    np.testing.assert_allclose(a, [np.array(x) * G / 1000 for _, x, _ in sent], rtol=1e-12)
    np.testing.assert_allclose(w, [np.array(x) / 1000 for _, _, x in sent], rtol=1e-12)
    assert a[0, 2] == pytest.approx(-9.8361, abs=1e-4)  # at rest z reads about -1 G (specific force, FRD)
    baro = sink.of(BaroBatch)
    tb = np.concatenate([b.t_ns for b in baro])
    pb = np.concatenate([b.pressure_pa for b in baro])
    np.testing.assert_array_equal(tb, [(T0_US + (5_011 + 20 * k) * 1000) * 1000 for k in (0, 4, 8)])
    np.testing.assert_allclose(pb, [(1013.25 - k) * 100 for k in (0, 4, 8)], rtol=1e-6)
    assert np.all(np.concatenate([b.variance_pa2 for b in baro]) == 0)


def test_silent_imu_is_unhealthy_until_messages_return(link):
    source, ap, sink = link(silence_s=0.2)
    system_time(ap, 1_000_000)
    for k in range(3):
        highres(ap, 1_000_000 + 10_000 * k, (0, 0, -G), (0, 0, 0))
    assert wait_for(lambda: len(sink.imu()[0]) == 3)
    assert wait_for(lambda: any(not s.healthy and "silent" in s.message for s in sink.of(SourceStatus)), 2.0)
    highres(ap, 2_000_000, (0, 0, -G), (0, 0, 0))
    assert wait_for(lambda: any(s.healthy and "again" in s.message for s in sink.of(SourceStatus)))
    statuses = [s for s in sink.of(SourceStatus) if "silent" in s.message or "again" in s.message]
    assert [s.healthy for s in statuses[-2:]] == [False, True] and "since the last one" in statuses[-2].message


def test_clock_jump_is_a_status_and_later_stamps_follow_the_new_clock(link):
    source, ap, sink = link()
    system_time(ap, 1_000_000)
    highres(ap, 1_010_000, (0, 0, -G), (0, 0, 0))
    system_time(ap, 1_020_000, T0_US + 2_500_000)  # the autopilot's UTC steps 2.5 s ahead
    highres(ap, 1_030_000, (0, 0, -G), (0, 0, 0))
    system_time(ap, 1_040_000, T0_US + 2_500_000)  # and stays there
    assert wait_for(lambda: any(s.healthy and "steady" in s.message for s in sink.of(SourceStatus)))
    jumps = [s for s in sink.of(SourceStatus) if s.message.startswith("clock jump")]
    assert len(jumps) == 1 and not jumps[0].healthy and "+2.500000 s" in jumps[0].message
    assert wait_for(lambda: len(sink.imu()[0]) == 2)
    np.testing.assert_array_equal(sink.imu()[0], [(T0_US + 1_010_000) * 1000, (T0_US + 2_500_000 + 1_030_000) * 1000])


def test_request_rates_on_heartbeat(link):
    from pymavlink import mavutil

    source, ap, sink = link(imu="HIGHRES_IMU", request_rate_hz=50.0)
    asked = {}
    deadline = time.monotonic() + 3
    while len(asked) < 3 and time.monotonic() < deadline:
        ap.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_FIXED_WING, mavutil.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 0)
        msg = ap.recv_match(type="COMMAND_LONG", blocking=True, timeout=0.2)
        if msg is not None and msg.command == 511:
            asked[int(msg.param1)] = msg.param2
    assert asked == {105: pytest.approx(20_000), 29: pytest.approx(100_000), 2: pytest.approx(1_000_000)}


# -- the decoder without sockets ---------------------------------------------------------------------------------


@pytest.fixture
def mav():
    """Pack-and-decode helper: messages as they arrive from (sysid, compid)."""
    from pymavlink.dialects.v20 import ardupilotmega as dialect

    def message(kind, *args, sysid=1, compid=1):
        m = dialect.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        msg = getattr(dialect, f"MAVLink_{kind.lower()}_message")(*args)
        return m.decode(bytearray(msg.pack(m)))

    return message


def feed(decoder, messages, t0_ns=10**18, mono0=0, step_ns=1_000_000):
    out = []
    for k, msg in enumerate(messages):
        out += decoder.handle(msg, t0_ns + k * step_ns, mono0 + k * step_ns)
    return out + decoder.flush()


def imu_of(events):
    b = [e for e in events if isinstance(e, ImuBatch)]
    return np.concatenate([x.t_ns for x in b]) if b else np.zeros(0, np.int64), (
        np.concatenate([x.accel_body_m_s2 for x in b]) if b else np.zeros((0, 3)))


def test_raw_imu_needs_scale_factors(mav):
    with pytest.raises(InputError, match="raw-imu-scale"):
        MavlinkDecoder(imu="RAW_IMU")
    with pytest.raises(InputError, match="0.00980665,0.001"):
        parse_raw_imu_scale("1,x")
    assert parse_raw_imu_scale(" 0.00980665, 0.001 ") == (0.00980665, 0.001)
    raw = [mav("SYSTEM_TIME", T0_US + 1_000_000, 1000)] + [
        mav("RAW_IMU", 1_000_000 + 5000 * k, 10, 20, -1000, 1, 2, 3, 0, 0, 0) for k in range(3)]
    events = feed(MavlinkDecoder(), raw)  # auto: RAW_IMU refused, said once
    refusals = [e for e in events if isinstance(e, SourceStatus) and "RAW_IMU" in e.message]
    assert len(refusals) == 1 and not refusals[0].healthy and "--raw-imu-scale" in refusals[0].message
    assert len(imu_of(events)[0]) == 0
    events = feed(MavlinkDecoder(imu="RAW_IMU", raw_imu_scale=(0.002, 0.0005)), raw)
    t, a = imu_of(events)
    np.testing.assert_array_equal(t, (T0_US + 1_000_000 + 5000 * np.arange(3)) * 1000)
    np.testing.assert_allclose(a, [[0.02, 0.04, -2.0]] * 3)


def test_system_time_of_another_component_is_not_used(mav):
    """A ground station's SYSTEM_TIME (255/190) on the same link says nothing about the autopilot's boot clock."""
    msgs = [mav("SYSTEM_TIME", T0_US + 7_000_000, 500, sysid=255, compid=190),
            mav("HIGHRES_IMU", 1_000_000, 0, 0, -G, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0x3F),
            mav("SYSTEM_TIME", T0_US + 1_010_000, 1010),
            mav("HIGHRES_IMU", 1_020_000, 0, 0, -G, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0x3F)]
    t, _ = imu_of(feed(MavlinkDecoder(), msgs))
    np.testing.assert_array_equal(t, (T0_US + np.array([1_000_000, 1_020_000])) * 1000)


def test_autopilot_without_utc_holds_and_says_so(mav):
    msgs = [mav("SYSTEM_TIME", 0, 1000)] + [
        mav("HIGHRES_IMU", 1_000_000 + 10_000 * k, 0, 0, -G, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0x3F) for k in range(5)]
    events = feed(MavlinkDecoder(), msgs)
    assert len(imu_of(events)[0]) == 0
    assert any("no UTC" in e.message and not e.healthy for e in events if isinstance(e, SourceStatus))


def test_host_time_source_uses_the_minimum_latency(mav):
    """time_source host: UTC = boot + min(receive - boot) - latency; late arrivals do not bend the stamps."""
    decoder = MavlinkDecoder(time_source="host", host_latency_s=0.002)
    rng = np.random.default_rng(3)
    offset_ns = 10**18
    out = []
    for k in range(50):
        boot_us = 2_000_000 + 10_000 * k
        latency_ns = 2_000_000 + int(rng.exponential(3e6)) if k else 2_000_000  # the first arrives fastest
        msg = mav("HIGHRES_IMU", boot_us, 0, 0, -G, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0x3F)
        out += decoder.handle(msg, offset_ns + boot_us * 1000 + latency_ns, boot_us * 1000 + latency_ns)
    t, _ = imu_of(out + decoder.flush())
    np.testing.assert_array_equal(t, offset_ns + (2_000_000 + 10_000 * np.arange(50)) * 1000)


def test_reboot_is_unhealthy_and_resynchronises(mav):
    msgs = [mav("SYSTEM_TIME", T0_US + 100_000_000, 100_000),
            mav("HIGHRES_IMU", 100_010_000, 0, 0, -G, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0x3F),
            mav("HIGHRES_IMU", 20_000, 0, 0, -G, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0x3F),  # rebooted: held
            mav("SYSTEM_TIME", T0_US + 200_000_000 + 30_000, 30),
            mav("HIGHRES_IMU", 40_000, 0, 0, -G, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0x3F)]
    events = feed(MavlinkDecoder(), msgs)
    t, _ = imu_of(events)
    np.testing.assert_array_equal(t, [(T0_US + 100_010_000) * 1000, (T0_US + 200_020_000) * 1000,
                                      (T0_US + 200_040_000) * 1000])
    statuses = [e for e in events if isinstance(e, SourceStatus)]
    assert any("rebooted" in s.message and not s.healthy for s in statuses)
    assert statuses[-1].healthy and statuses[-1].message.startswith("clock:")


def test_body_rotation_and_stale_highres_fields(mav):
    r = np.array([[0, 1, 0], [-1, 0, 0], [0, 0, 1.0]])  # imu x = body -y ...
    msgs = [mav("SYSTEM_TIME", T0_US + 1_000_000, 1000),
            mav("HIGHRES_IMU", 1_010_000, 1.0, 2.0, -G, 0.1, 0.2, 0.3, 0, 0, 0, 0, 0, 0, 0, 0x3F),
            mav("HIGHRES_IMU", 1_020_000, 1.0, 2.0, -G, 0.1, 0.2, 0.3, 0, 0, 0, 0, 0, 0, 0, 0x1C0)]  # mag only
    decoder = MavlinkDecoder(body_R_imu=r)
    t, a = imu_of(feed(decoder, msgs))
    assert len(t) == 1 and decoder.dropped["stale_fields"] == 1
    np.testing.assert_allclose(a[0], r @ [1.0, 2.0, np.float32(-G)])


def test_silence_from_the_start(mav):
    decoder = MavlinkDecoder(silence_s=0.5)
    assert decoder.poll(1, 0) == []
    events = decoder.poll(2, 600_000_000)
    assert len(events) == 1 and not events[0].healthy and "since the start" in events[0].message
    assert decoder.poll(3, 700_000_000) == []  # said once


# -- GPS_INPUT ------------------------------------------------------------------------------------------------


def _state(t_ns, valid=True):
    a, b, c = 900.0, 400.0, 300.0  # N-E covariance with correlation: worst axis sigma is known in closed form
    cov = np.array([[b, c, 0.0], [c, a, 0.0], [0.0, 0.0, 2500.0]])
    if not valid:
        return LiveState(t_ns, False, reason="no fix yet")
    return LiveState(t_ns, True, 47.3977419, 8.5455938, 488.25, cov, np.array([12.5, -3.25, 0.75]), 0.4)


def test_gps_input_over_udp_matches_the_state():
    from pymavlink import mavutil

    port = free_udp_port()
    autopilot = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", dialect="ardupilotmega")
    sink = GpsInputSink(f"udpout:127.0.0.1:{port}", rate_hz=50, geoid_separation_m=48.5)
    try:
        t = parse_utc_ns("2026-08-09T10:11:12.345Z")
        sink.send(_state(t))
        got = autopilot.recv_match(type="GPS_INPUT", blocking=True, timeout=3)
        sink.send(_state(t + 200_000_000, valid=False))
        none = autopilot.recv_match(type="GPS_INPUT", blocking=True, timeout=3)
    finally:
        sink.close()
        autopilot.close()
    assert got is not None and none is not None
    s = _state(t)
    assert abs(got.lat / 1e7 - s.latitude_deg) <= 0.5e-7 and abs(got.lon / 1e7 - s.longitude_deg) <= 0.5e-7
    assert got.alt == pytest.approx(488.25 - 48.5, abs=1e-4)
    assert (got.vn, got.ve, got.vd) == pytest.approx((-3.25, 12.5, -0.75), abs=1e-6)
    worst = math.sqrt((900 + 400) / 2 + math.sqrt(((900 - 400) / 2) ** 2 + 300**2))
    assert got.horiz_accuracy == pytest.approx(worst, rel=1e-6)
    assert got.vert_accuracy == pytest.approx(50.0, rel=1e-6) and got.speed_accuracy == pytest.approx(0.4, rel=1e-6)
    assert got.fix_type == 3 and got.gps_id == 0 and got.time_usec == t // 1000
    assert got.ignore_flags == 2 | 4  # only hdop and vdop are not provided
    from astropy.time import Time

    gps_s = Time(format_utc_ns(t)[:-1], scale="utc").gps  # ERFA's leap seconds, not our table
    assert got.time_week == int(gps_s // 604800)
    assert got.time_week_ms == int(round((gps_s - got.time_week * 604800) * 1000))
    assert none.fix_type == 0 and none.satellites_visible == 0 and none.ignore_flags == 255
    assert none.lat == 0 and none.lon == 0


def test_gps_week_against_astropy_across_leap_seconds(rng):
    from astropy.time import Time

    instants = [parse_utc_ns(x) for x in ("1999-08-21T23:59:47Z", "2016-12-31T23:59:59Z", "2017-01-01T00:00:00Z",
                                          "2006-01-01T00:00:00.001Z")]
    instants += list(rng.integers(parse_utc_ns("1990-01-01T00:00:00Z"), parse_utc_ns("2027-06-01T00:00:00Z"), 20)
                     // 1_000_000 * 1_000_000)
    for t in instants:
        week, ms = gps_week_ms(int(t))
        # from the ISO text: astropy's "unix" spreads a leap second over its whole day
        gps_ms = int(round(Time(format_utc_ns(int(t))[:-1], scale="utc").gps * 1000))
        assert week * 604_800_000 + ms == gps_ms, t


def test_gps_input_flags_when_velocity_unknown():
    t = parse_utc_ns("2026-01-01T00:00:00Z")
    s = LiveState(t, True, 10.0, 20.0, 100.0, np.diag([4.0, 9.0, 16.0]))
    f = gps_input_fields(s, satellites_valid=6, dop=1.2)
    assert f["ignore_flags"] == 8 | 16 | 32 and f["satellites_visible"] == 6 and f["hdop"] == 1.2
    assert f["horiz_accuracy"] == pytest.approx(3.0) and f["alt"] == 100.0


def test_gps_input_back_on_the_imu_link(link):
    """One link both ways: GPS_INPUT goes back to the autopilot the IMU came from (udpin answers its peers)."""
    source, ap, sink = link()
    highres(ap, 1_000_000, (0, 0, -G), (0, 0, 0))
    assert wait_for(lambda: len(source.connection.clients) == 1)
    out = GpsInputSink(source.connection, rate_hz=50)
    try:
        out.send(_state(parse_utc_ns("2026-08-09T10:11:12Z")))
        got = ap.recv_match(type="GPS_INPUT", blocking=True, timeout=3)
    finally:
        out.close()
    assert got is not None and got.fix_type == 3 and got.get_srcSystem() == 255
