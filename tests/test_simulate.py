"""`starfusion simulate` end to end: the file reads back, and its frames fix to the truth.

Tolerances: frames are 2x2 binned (62"/px), so a fix is good to ~1" (30 m);
the GNSS truth is the trajectory itself (mm).
"""

import json

import numpy as np
import pytest

from starfusion import earth
from starfusion.cli import main
from starfusion.errors import InputError
from starfusion.fix import zenith_fix
from starfusion.flightlog import read_flight_log
from starfusion.sim.simulate import SimulationConfig, simulate_flight, truth_at
from starfusion.timeutil import parse_utc_ns

START = parse_utc_ns("2025-11-24T21:00:00Z")


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    path = tmp_path_factory.mktemp("sim") / "drone.mcap"
    cfg = SimulationConfig(profile="small_drone", duration_s=8.0, binning=2, start_utc_ns=START, seed=3,
                           imu_grade="tactical", workers=2)
    summary = simulate_flight(cfg, path, progress=None)
    return cfg, summary, read_flight_log(path)


def test_log_contents(flight):
    cfg, summary, log = flight
    assert not log.issues, [str(i) for i in log.issues]
    assert len(log.imu) == summary.imu_samples == 801
    assert log.n_frames == summary.frames == 8
    assert len(log.gnss) == 81 and len(log.truth) == 81
    # GNSS truth is the trajectory: agrees with the ECEF truth to the mm
    r = earth.ecef_from_geodetic(log.gnss.latitude_deg, log.gnss.longitude_deg, log.gnss.altitude_m)
    assert np.max(np.linalg.norm(r - log.truth.position_ecef_m, axis=1)) < 0.01
    cam = log.transform("body", "star_camera").parent_R_child
    np.testing.assert_allclose(cam, summary.body_R_cam, atol=1e-9)
    assert log.camera_info.to_camera_model().width_px == 1548


def test_deterministic(flight, tmp_path):
    cfg, summary, log = flight
    again = simulate_flight(cfg, tmp_path / "again.mcap", progress=None)
    log2 = read_flight_log(again.path)
    np.testing.assert_array_equal(log.imu.accel_body_m_s2, log2.imu.accel_body_m_s2)
    np.testing.assert_array_equal(next(log.frames(3, 4)).image, next(log2.frames(3, 4)).image)


def test_frames_fix_to_the_true_position(flight):
    cfg, summary, log = flight
    camera = log.camera_info.to_camera_model()
    errors = []
    for frame in log.frames():
        lat, lon, _, up_cam = truth_at(log, frame.t_ns)  # truth at 10 Hz, frames mid-exposure on 0.5 s
        fix = zenith_fix(frame.image, frame.t_ns, camera, up_cam=up_cam)
        assert fix.ok, fix.reason
        errors.append(np.hypot(*earth.north_east_error_m(lat, lon, fix.latitude_deg, fix.longitude_deg)))
    # every frame within 1" (31 m) of the truth; truth is sampled at the mid-exposure instant
    assert np.median(errors) < 15.0 and np.max(errors) < 31.0, errors


def test_cli_simulate_and_log_info(tmp_path, capsys):
    out = tmp_path / "ship.mcap"
    assert main(["simulate", "-o", str(out), "--profile", "ship", "--duration-s", "3", "--frame-rate-hz", "0",
                 "--imu-grade", "consumer_mems", "--start", "2025-11-24T21:00:00Z"]) == 0
    assert "wrote" in capsys.readouterr().out
    assert main(["log-info", str(out)]) == 0
    assert "/imu" in capsys.readouterr().out
    assert main(["simulate", "-o", str(out), "--cloud-gap", "5"]) == 2
    assert "--cloud-gap" in capsys.readouterr().err
    gusty = tmp_path / "gusty.mcap"
    assert main(["simulate", "-o", str(gusty), "--duration-s", "3", "--frame-rate-hz", "0",
                 "--turbulence-m-s2", "0.05"]) == 0
    assert json.loads(read_flight_log(gusty).metadata["starfusion"]["simulation"])["turbulence_m_s2"] == 0.05
    assert main(["simulate", "-o", str(gusty), "--turbulence-m-s2", "-1"]) == 2
    assert "turbulence_m_s2=-1.0: pass a finite number >= 0" in capsys.readouterr().err


def test_bad_config():
    with pytest.raises(InputError, match="exposure"):
        SimulationConfig(frame_rate_hz=4.0, exposure_s=0.5)
    with pytest.raises(InputError, match="binning"):
        SimulationConfig(binning=3)
