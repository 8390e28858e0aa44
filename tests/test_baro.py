"""Barometric altimeter: standard atmosphere, /baro in flight logs, simulated barometer."""

from __future__ import annotations

import io
import math

import numpy as np
import pytest

from starfusion import earth
from starfusion.baro import (
    EXPONENT,
    height_m_from_pressure_pa,
    height_sigma_m_from_pressure_sigma_pa,
    pressure_pa_from_height_m,
)
from starfusion.errors import InputError
from starfusion.flightlog import LOSS_KINDS, BaroStream, FlightLogWriter, IssueKind, read_flight_log, summarize
from starfusion.flightlog import ros2_schemas as msgs
from starfusion.sim.simulate import SimulationConfig, simulate_flight
from starfusion.timeutil import parse_utc_ns

T0 = parse_utc_ns("2026-03-01T02:00:00Z")
MS = 1_000_000


# -- standard atmosphere -------------------------------------------------------------------


def test_atmosphere_round_trip_and_known_values():
    h = np.linspace(-1000.0, 11000.0, 241)
    p = pressure_pa_from_height_m(h)
    np.testing.assert_allclose(height_m_from_pressure_pa(p), h, rtol=1e-9, atol=1e-9)
    pp = np.linspace(20000.0, 110000.0, 181)
    np.testing.assert_allclose(pressure_pa_from_height_m(height_m_from_pressure_pa(pp)), pp, rtol=1e-9)
    assert abs(pressure_pa_from_height_m(1000.0) - 89874.6) < 1.0
    assert pressure_pa_from_height_m(0.0) == 101325.0 and height_m_from_pressure_pa(101325.0) == 0.0
    assert abs(pressure_pa_from_height_m(11000.0) - 22632.0) < 2.0  # ICAO tropopause
    assert abs(EXPONENT - 5.25588) < 1e-5
    assert isinstance(pressure_pa_from_height_m(10.0), float) and pressure_pa_from_height_m(np.array([[10.0]])).shape == (1, 1)


def test_height_sigma_is_the_derivative():
    p = np.array([101325.0, 70000.0, 30000.0])
    eps = 1e-3
    numeric = (height_m_from_pressure_pa(p - eps) - height_m_from_pressure_pa(p + eps)) / (2 * eps)
    np.testing.assert_allclose(height_sigma_m_from_pressure_sigma_pa(p, 1.0), numeric, rtol=1e-6)
    assert abs(height_sigma_m_from_pressure_sigma_pa(101325.0, 3.0) - 0.2497) < 1e-3  # ~8.3 cm/Pa at sea level
    assert height_sigma_m_from_pressure_sigma_pa(p, 0.0).tolist() == [0.0, 0.0, 0.0]


@pytest.mark.parametrize("bad", [0.0, -5.0, math.nan, math.inf])
def test_atmosphere_refuses_bad_pressure(bad):
    with pytest.raises(InputError, match="pressure .* Pa: pass"):
        height_m_from_pressure_pa(bad)
    with pytest.raises(InputError, match="pressure"):
        height_m_from_pressure_pa(np.array([101325.0, bad]))
    with pytest.raises(InputError, match="pressure"):
        height_sigma_m_from_pressure_sigma_pa(bad, 1.0)


def test_atmosphere_refuses_bad_height_and_sigma():
    with pytest.raises(InputError, match="height nan m"):
        pressure_pa_from_height_m(math.nan)
    with pytest.raises(InputError, match="height 50000.0 m"):
        pressure_pa_from_height_m([0.0, 50000.0])
    with pytest.raises(InputError, match="sigma -1.0 Pa"):
        height_sigma_m_from_pressure_sigma_pa(101325.0, -1.0)


# -- /baro in flight logs ------------------------------------------------------------------


def test_write_baro_round_trip():
    t = T0 + np.arange(20, dtype=np.int64) * 100 * MS + 3
    p = 95000.0 + np.random.default_rng(1).normal(0, 3, 20)
    stream = BaroStream(t, p, np.full(20, 9.0), "baro_link")
    buf = io.BytesIO()
    with FlightLogWriter(buf) as w:
        w.write_baro_stream(stream)
        w.write_baro(int(t[-1]) + 100 * MS, 95001.5, 0.0)
    log = read_flight_log(io.BytesIO(buf.getvalue()))
    assert not log.issues_of(IssueKind.MISSING_TOPIC, "/baro") and not [i for i in log.issues if i.topic == "/baro"]
    np.testing.assert_array_equal(log.baro.t_ns[:20], t)
    np.testing.assert_array_equal(log.baro.pressure_pa[:20], p)
    assert log.baro.pressure_pa[20] == 95001.5 and log.baro.variance_pa2[20] == 0.0 and log.baro.variance_pa2[0] == 9.0
    assert log.baro.frame_id == "baro_link" and len(log.baro) == 21
    assert log.topics["/baro"].schema_names == (msgs.FLUID_PRESSURE,)
    assert "baro 21" in summarize(log) and "/baro" in summarize(log)
    # write_log copies it
    out = io.BytesIO()
    with FlightLogWriter(out) as w:
        w.write_log(log)
    np.testing.assert_array_equal(read_flight_log(io.BytesIO(out.getvalue())).baro.pressure_pa, log.baro.pressure_pa)


def test_write_baro_refuses_bad_values():
    with FlightLogWriter(io.BytesIO()) as w:
        with pytest.raises(InputError, match="pressure_pa"):
            w.write_baro(T0, math.nan, 1.0)
        with pytest.raises(InputError, match="pressure_pa"):
            w.write_baro(T0, -1.0, 1.0)
        with pytest.raises(InputError, match="variance_pa2"):
            w.write_baro(T0, 101325.0, -1.0)
    with pytest.raises(InputError, match="strictly increasing"):
        BaroStream(np.array([T0, T0], np.int64), [1e5, 1e5], [0.0, 0.0])
    assert len(BaroStream.empty()) == 0


def _raw_baro_log(samples) -> bytes:
    """A log whose /baro samples bypass the writer's checks (NaN, out of order, ...)."""
    buf = io.BytesIO()
    with FlightLogWriter(buf) as w:
        ch = w._channel(w.topics.baro, msgs.FLUID_PRESSURE)
        for t, p, var in samples:
            ch.last_t_ns = None  # allow any order
            w._write(ch, t, {"header": w._header(t, "baro"), "fluid_pressure": p, "variance": var})
    return buf.getvalue()


def test_reader_drops_nan_and_sorts():
    raw = _raw_baro_log([(T0, 1e5, 1.0), (T0 + 2 * MS, math.nan, 1.0), (T0 + 4 * MS, 1e5 + 1, 1.0),
                         (T0 + 3 * MS, 1e5 + 2, 1.0), (T0 + 5 * MS, -3.0, 1.0)])
    log = read_flight_log(io.BytesIO(raw))
    assert log.baro.t_ns.tolist() == [T0, T0 + 3 * MS, T0 + 4 * MS]
    assert log.baro.pressure_pa.tolist() == [1e5, 1e5 + 2, 1e5 + 1]
    (nan,) = log.issues_of(IssueKind.NONFINITE, "/baro")
    assert nan.indices == (1,)
    (neg,) = log.issues_of(IssueKind.OUT_OF_RANGE, "/baro")
    assert neg.indices == (4,)
    assert log.issues_of(IssueKind.NON_MONOTONIC, "/baro")


def test_reader_flags_hpa():
    log = read_flight_log(io.BytesIO(_raw_baro_log([(T0 + k * 100 * MS, 1013.25, 0.0) for k in range(5)])))
    (units,) = log.issues_of(IssueKind.UNITS_SUSPECT, "/baro")
    assert "hPa" in units.message and log.baro.pressure_pa[0] == 1013.25


def test_log_without_baro_reads_empty():
    buf = io.BytesIO()
    with FlightLogWriter(buf) as w:
        for k in range(10):
            w.write_imu(T0 + k * 10 * MS, [0.0, 0.0, -9.81], [0.0, 0.0, 0.0])
    log = read_flight_log(io.BytesIO(buf.getvalue()))
    assert len(log.baro) == 0 and log.baro.frame_id == "baro"
    assert not [i for i in log.issues if i.topic == "/baro" or i.kind in LOSS_KINDS]
    assert "baro 0" in summarize(log)


# -- simulated barometer -------------------------------------------------------------------


@pytest.fixture(scope="module")
def baro_flight(tmp_path_factory):
    path = tmp_path_factory.mktemp("baro") / "drone.mcap"
    cfg = SimulationConfig(profile="small_drone", duration_s=60.0, frame_rate_hz=0.0, seed=11, workers=1)
    summary = simulate_flight(cfg, path, progress=None)
    return cfg, summary, read_flight_log(path)


def test_simulated_baro_matches_truth(baro_flight):
    cfg, summary, log = baro_flight
    assert not [i for i in log.issues if i.topic == "/baro"], [str(i) for i in log.issues]
    b = log.baro
    assert len(b) == summary.baro_samples == 601
    assert np.all(np.diff(b.t_ns) == 100 * MS)  # 10 Hz
    np.testing.assert_array_equal(b.variance_pa2, cfg.baro_noise_pa**2)
    meta = log.truth.metadata
    off0, off1 = meta["baro_offset_m_start"], meta["baro_offset_m_end"]
    assert abs(off0) < 5 * cfg.baro_offset_sigma_m and abs(off1 - off0) < 5 * cfg.baro_drift_m_per_h * math.sqrt(60 / 3600)
    # truth at the same stamps (both 10 Hz from the start)
    np.testing.assert_array_equal(log.truth.t_ns, b.t_ns)
    _, _, h_true = earth.geodetic_from_ecef(log.truth.position_ecef_m)
    assert np.ptp(h_true) > 5.0  # the drone climbs: the check is not trivial
    h_baro = height_m_from_pressure_pa(b.pressure_pa)
    sigma_h = height_sigma_m_from_pressure_sigma_pa(b.pressure_pa, cfg.baro_noise_pa)
    err = h_baro - h_true
    assert np.all(np.abs(err) < max(abs(off0), abs(off1)) + 1.0 + 5 * sigma_h)
    assert np.all(np.abs(err - off0) < abs(off1 - off0) + 5 * sigma_h)
    # noise: pressure residual about the offset-shifted truth; differences remove the slow drift
    resid = b.pressure_pa - pressure_pa_from_height_m(h_true + off0)
    noise_std = np.std(np.diff(resid)) / math.sqrt(2)
    assert 0.85 * cfg.baro_noise_pa < noise_std < 1.15 * cfg.baro_noise_pa


def test_baro_off_changes_nothing_else(baro_flight, tmp_path):
    cfg, _, log = baro_flight
    from dataclasses import replace

    path = tmp_path / "nobaro.mcap"
    summary = simulate_flight(replace(cfg, baro_rate_hz=0.0), path, progress=None)
    log2 = read_flight_log(path)
    assert len(log2.baro) == 0 and summary.baro_samples == 0 and "/baro" not in log2.topics
    assert "baro_offset_m_start" not in log2.truth.metadata
    np.testing.assert_array_equal(log2.imu.accel_body_m_s2, log.imu.accel_body_m_s2)
    np.testing.assert_array_equal(log2.imu.gyro_body_rad_s, log.imu.gyro_body_rad_s)
    np.testing.assert_array_equal(log2.gnss.latitude_deg, log.gnss.latitude_deg)


def test_bad_baro_config():
    with pytest.raises(InputError, match="baro_rate_hz"):
        SimulationConfig(baro_rate_hz=-1.0)
    with pytest.raises(InputError, match="baro_noise_pa"):
        SimulationConfig(baro_noise_pa=math.nan)
