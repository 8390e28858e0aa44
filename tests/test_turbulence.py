"""Dryden turbulence (sim.turbulence) and the flights flown through it (flight.make_trajectory)."""

import math

import numpy as np
import pytest
from scipy.signal import welch

from starfusion import earth
from starfusion.cli import main
from starfusion.errors import InputError
from starfusion.sim import turbulence as tb
from starfusion.sim.flight import make_trajectory
from starfusion.timeutil import parse_utc_ns

T0_NS = parse_utc_ns("2026-01-20T22:00:00Z")


def test_intensities_and_scale_lengths_follow_the_milspec():
    # low altitude (h = 100 m = 328 ft): L_w = h, L_u = h / (0.177 + 0.000823 h)^1.2, sigma_w = W20 / 10
    p = tb.dryden_parameters(100.0, "moderate")
    h_ft = 100.0 / 0.3048
    den = 0.177 + 0.000823 * h_ft
    assert p.length_m[2] == pytest.approx(100.0)
    assert p.length_m[0] == pytest.approx(h_ft / den**1.2 * 0.3048)
    assert p.sigma_m_s[2] == pytest.approx(3.0 * 1852 / 3600)  # 30 kt / 10
    assert p.sigma_m_s[0] == pytest.approx(p.sigma_m_s[2] / den**0.4)
    # medium altitude (3750 ft): 1750 ft on every axis, the 1e-3 exceedance intensity 10.6 ft/s
    q = tb.dryden_parameters(3750 * 0.3048, "moderate")
    assert np.allclose(q.length_m, 1750 * 0.3048) and np.allclose(q.sigma_m_s, 10.6 * 0.3048)
    # light < moderate < severe; and no jump within the 1000-2000 ft blend
    s = [tb.dryden_parameters(2000.0, k).sigma_m_s[2] for k in tb.SEVERITIES]
    assert s[0] < s[1] < s[2]
    hs = np.linspace(250.0, 700.0, 200)
    assert np.max(np.abs(np.diff(tb.dryden_parameters(hs, "light").sigma_m_s[:, 2]))) < 0.05
    with pytest.raises(InputError, match="light, moderate, severe"):
        tb.dryden_parameters(100.0, "strong")


@pytest.mark.parametrize("height_m", [100.0, 2000.0])
def test_gusts_have_drydens_spectra_and_intensities(height_m):
    p = tb.dryden_parameters(height_m, "light")
    n, dt, v = 60000, 0.1, 55.0
    params = tb.DrydenParameters(np.tile(p.sigma_m_s, (n, 1)), np.tile(p.length_m, (n, 1)))
    g = tb.dryden_gusts(dt, np.full(n, v), params, np.random.default_rng(3))
    # the sample sigma of a process correlated over T = L / V (5-10 s) from 6000 s: ~ sqrt(2 T / 6000) ~ 6 %
    assert np.allclose(g.std(axis=0), p.sigma_m_s, rtol=0.15)
    f, psd = welch(g, fs=1.0 / dt, axis=0, nperseg=2048)
    w = 2 * math.pi * f
    ref = tb.dryden_psd(w, v, p.sigma_m_s, p.length_m) * 2 * math.pi  # per Hz
    band = (w > 0.05) & (w < 3.0)
    ratio = np.median(psd[band] / ref[band], axis=0)
    assert np.allclose(ratio, 1.0, atol=0.1), ratio
    # the spectra integrate to sigma^2
    ww = np.linspace(0.0, 2000.0, 2_000_001)
    var = np.trapezoid(tb.dryden_psd(ww, v, p.sigma_m_s, p.length_m), ww, axis=0)
    assert np.allclose(var, p.sigma_m_s**2, rtol=0.01)


def test_gusts_stay_stationary_when_the_scale_length_changes():
    # a climb through the low-altitude layer: L_w from 30 to 300 m, the same sigma: no transient
    n = 40000
    L = np.column_stack((np.full(n, 200.0), np.full(n, 200.0), np.linspace(30.0, 300.0, n)))
    params = tb.DrydenParameters(np.ones((n, 3)), L)
    g = tb.dryden_gusts(0.1, np.full(n, 50.0), params, np.random.default_rng(8))
    for part in np.array_split(g[:, 2], 4):
        assert part.std() == pytest.approx(1.0, rel=0.2)


def test_a_fixed_wing_plunges_with_an_updraft_and_its_autopilot_brings_it_back():
    n, dt = 3000, 0.1
    gust = np.zeros((n, 3))
    gust[10:, 2] = 1.0  # a sharp-edged 1 m/s updraft
    r = tb.gust_response("fixed_wing", dt, np.full(n, 60.0), np.full(n, 1500.0), gust)
    tau = 2 * tb.WING_LOADING_N_M2 / (tb.G_M_S2 * tb.air_density_kg_m3(1500.0) * 60.0 * tb.LIFT_SLOPE_PER_RAD)
    assert 0.3 < tau < 0.7
    a0 = (r.velocity_m_s[11, 2] - r.velocity_m_s[10, 2]) / dt
    assert a0 == pytest.approx(1.0 / tau * math.exp(-0.05 / tau), rel=0.25)  # the first step's mean
    assert r.velocity_m_s[40, 2] > 0.5  # it rises with the air ...
    assert abs(r.displacement_m[-1, 2]) < 0.2 * np.max(np.abs(r.displacement_m[:, 2]))  # ... then holds altitude
    # the steered part is the altitude hold alone
    assert np.allclose(r.steered_m_s2[:, 0], 0.0)
    d = tb.gust_response("multirotor", dt, np.zeros(n), np.full(n, 100.0), gust, drag_per_s=0.15)
    assert abs(d.displacement_m[-1, 2]) < 0.02 and np.max(d.displacement_m[:, 2]) > 0.05  # position hold
    with pytest.raises(InputError, match="fixed_wing or multirotor"):
        tb.gust_response("ship", dt, np.ones(n), np.ones(n), gust)


def test_flights_in_dryden_turbulence_keep_the_plan_and_see_its_accelerations():
    calm = make_trajectory("fixed_wing", 300.0, 47.3, 8.5, 30.0, seed=9107, t0_utc_ns=T0_NS)
    light = make_trajectory("fixed_wing", 300.0, 47.3, 8.5, 30.0, seed=9107, t0_utc_ns=T0_NS, turbulence="light")
    moderate = make_trajectory("fixed_wing", 300.0, 47.3, 8.5, 30.0, seed=9107, t0_utc_ns=T0_NS, turbulence="moderate")
    assert light.segments == calm.segments
    t = np.arange(0.0, 300.0, 0.05)
    a = calm.sample(t)
    rms = {}
    for name, tr in (("light", light), ("moderate", moderate)):
        b = tr.sample(t)
        c_en = earth.ecef_R_ned(b.latitude_deg, b.longitude_deg)
        da = np.einsum("kji,kj->ki", c_en, b.acceleration_ecef_m_s2 - a.acceleration_ecef_m_s2)
        rms[name] = np.sqrt(np.mean(da**2, axis=0))
        # the air moves about zero with the asked intensity (1-3 m/s at 1-3 km)
        assert 0.5 < float(np.mean(tr.wind_ned_m_s(t).std(axis=0))) < 5.0
    # a small aircraft in light air: 0.3-3 m/s^2 (vertical the most), more in moderate
    assert 0.3 < rms["light"][2] < 3.0 and rms["light"][2] > rms["light"][0]
    assert np.all(rms["moderate"] > rms["light"])
    assert np.allclose(calm.wind_ned_m_s(t), 0.0)
    # a multirotor's thrust leans into the air: it tilts with the gusts
    drone = make_trajectory("small_drone", 120.0, 47.3, 8.5, 0.0, seed=2, t0_utc_ns=T0_NS, turbulence="moderate")
    still = make_trajectory("small_drone", 120.0, 47.3, 8.5, 0.0, seed=2, t0_utc_ns=T0_NS)
    tt = np.arange(0.0, 120.0, 0.1)
    dr = np.degrees(drone.sample(tt).omega_ib_body_rad_s - still.sample(tt).omega_ib_body_rad_s)
    assert 0.3 < float(np.sqrt(np.mean(dr[:, :2] ** 2))) < 10.0
    with pytest.raises(InputError, match="seaway"):
        make_trajectory("ship", 60.0, 47.3, 8.5, 0.0, seed=1, t0_utc_ns=T0_NS, turbulence="light")
    with pytest.raises(InputError, match="pass one of them"):
        make_trajectory("fixed_wing", 60.0, 47.3, 8.5, 0.0, seed=1, t0_utc_ns=T0_NS, turbulence="light",
                        turbulence_m_s2=0.1)


def test_simulate_takes_the_turbulence_severity(tmp_path, capsys):
    import json

    from starfusion.flightlog import read_flight_log

    out = tmp_path / "gusty.mcap"
    assert main(["simulate", "-o", str(out), "--duration-s", "3", "--frame-rate-hz", "0", "--turbulence", "light"]) == 0
    assert json.loads(read_flight_log(out).metadata["starfusion"]["simulation"])["turbulence"] == "light"
    assert main(["simulate", "-o", str(out), "--profile", "ship", "--duration-s", "3", "--frame-rate-hz", "0",
                 "--turbulence", "light"]) == 2
    assert "Dryden turbulence is for the drone and the fixed wing" in capsys.readouterr().err
