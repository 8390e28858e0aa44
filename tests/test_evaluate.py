"""Evaluation against truth (known offsets) and the fix-log -> evaluate pipeline on a simulated flight."""

import json

import numpy as np
import pytest

from starfusion.cli import main
from starfusion.earth import meridian_radius_m, prime_vertical_radius_m
from starfusion.errors import InputError
from starfusion.evaluate import evaluate_track
from starfusion.flightlog.types import GnssStream
from starfusion.sim.simulate import SimulationConfig, simulate_flight
from starfusion.timeutil import parse_utc_ns

T0 = parse_utc_ns("2025-11-24T21:00:00Z")


def stream(t_s, lat, lon, sigma_m=None):
    n = len(t_s)
    cov = np.zeros((n, 3, 3))
    cov[:, 0, 0] = cov[:, 1, 1] = (sigma_m or 1.0) ** 2
    cov[:, 2, 2] = 1.0
    return GnssStream(T0 + (np.asarray(t_s) * 1e9).astype(np.int64), np.asarray(lat, float), np.asarray(lon, float),
                      np.zeros(n), cov, np.zeros(n, np.int8), np.full(n, 3, np.uint8))


def test_known_offsets_and_nees():
    t = np.arange(0.0, 100.0, 0.1)
    lat0, lon0 = 45.0, 7.0
    truth = stream(t, np.full(len(t), lat0), lon0 + 1e-5 * t)  # moving east
    te = np.arange(0.55, 99.0, 1.0)
    north_m, east_m = 3.0, 4.0
    lat = lat0 + np.degrees(north_m / meridian_radius_m(lat0))
    lon = lon0 + 1e-5 * te + np.degrees(east_m / (prime_vertical_radius_m(lat0) * np.cos(np.radians(lat0))))
    est = stream(np.append(te, 150.0), np.append(np.full(len(te), lat), lat), np.append(lon, lon[-1]), sigma_m=5.0)
    ev = evaluate_track(est, truth)
    assert ev.matched == len(te) and ev.unmatched == 1  # the one after the truth ends
    np.testing.assert_allclose(ev.north_m, north_m, atol=1e-3)
    np.testing.assert_allclose(ev.east_m, east_m, atol=1e-3)
    assert ev.horizontal.rms_m == pytest.approx(5.0, abs=1e-3)
    assert ev.mean_nees == pytest.approx(1.0, rel=1e-3)  # |e|^2 / sigma^2 = 25 / 25
    with pytest.raises(InputError, match="max_diff_s"):
        evaluate_track(est, truth, max_diff_s=0.0)


def test_fix_log_and_evaluate_cli(tmp_path, capsys):
    flight = tmp_path / "drone.mcap"
    simulate_flight(SimulationConfig(profile="small_drone", duration_s=6.0, binning=2, start_utc_ns=T0, seed=3),
                    flight, progress=None)
    fixes = tmp_path / "fixes.mcap"
    assert main(["fix-log", str(flight), "-o", str(fixes), "--vertical", "truth"]) == 0
    assert "frames fixed" in capsys.readouterr().out
    assert main(["evaluate", str(fixes), "--truth", str(flight), "--json", "--plot-dir", str(tmp_path / "plots")]) == 0
    out = json.loads(capsys.readouterr().out)["zenith_fixes"]
    assert out["matched"] >= 5 and out["horizontal_m"]["rms_m"] < 31.0  # 1" on 2x2 binned frames
    assert (tmp_path / "plots" / "zenith_fixes_error.png").exists()
    # accelerometer vertical: fixes come, but off by the IMU bias and the camera misalignment (km)
    acc = tmp_path / "acc.mcap"
    assert main(["fix-log", str(flight), "-o", str(acc)]) == 0
    capsys.readouterr()
    assert main(["evaluate", str(acc), "--truth", str(flight), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)["zenith_fixes"]
    assert out["horizontal_m"]["median_m"] > 300.0
    assert main(["evaluate", str(flight), "--truth", str(flight)]) == 2  # no estimates in it
