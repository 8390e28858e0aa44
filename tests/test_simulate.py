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
    # the rolling shutter: the ASI178MM's 16 ms readout by default, in the log's camera_info; 0 a global shutter
    assert read_flight_log(gusty).camera_info.line_time_s == pytest.approx(0.016 / 2079)
    assert main(["simulate", "-o", str(gusty), "--duration-s", "3", "--frame-rate-hz", "0", "--readout-ms", "0"]) == 0
    assert read_flight_log(gusty).camera_info.line_time_s == 0.0
    assert main(["simulate", "-o", str(gusty), "--readout-ms", "-1"]) == 2
    assert "readout_time_s" in capsys.readouterr().err
    assert main(["simulate", "-o", str(gusty), "--turbulence-m-s2", "-1"]) == 2
    assert "turbulence_m_s2=-1.0: pass a finite number >= 0" in capsys.readouterr().err


def test_bad_config():
    with pytest.raises(InputError, match="exposure"):
        SimulationConfig(frame_rate_hz=4.0, exposure_s=0.5)
    with pytest.raises(InputError, match="binning"):
        SimulationConfig(binning=3)


def test_camera_motion_and_air_of_a_frame_from_the_log(flight):
    # the gyro gives the camera's rate during each exposure; the barometer the air for refraction
    from starfusion.fix import FixOptions
    from starfusion.logfix import camera_motion, frame_options
    from starfusion.sim.simulate import _rotvec_of
    from starfusion.sim.imu import imu_grade
    from starfusion.strapdown import so3_exp as _rotvec_matrix

    cfg, summary, log = flight
    body_R_cam = log.transform("body", "star_camera").parent_R_child
    tr = log.truth
    for k in (2, 5):
        frame = log.frame(k)
        motion = camera_motion(log, frame, body_R_cam)
        i = int(np.argmin(np.abs(tr.t_ns - frame.t_ns)))
        dt = (tr.t_ns[i + 1] - tr.t_ns[i - 1]) / 1e9
        rel = _rotvec_of((tr.ecef_R_body[i - 1].T @ tr.ecef_R_body[i + 1])[None])[0] / dt
        truth_rate_body = rel + tr.ecef_R_body[i].T @ earth.EARTH_RATE_ECEF_RAD_S  # inertial, as a gyro reads
        # agreement to the gyro's noise and the rate's change over the 0.2 s of the difference
        assert np.degrees(np.linalg.norm(body_R_cam @ motion.rate_cam_rad_s - truth_rate_body)) < 0.05
        assert motion.source == "gyro" and motion.exposure_s == cfg.exposure_s and motion.angle_random_walk_rad_rt_s > 0
        # the integrated path: the camera's inertial turn between two truth samples inside the exposure
        ta, tb = ((tr.t_ns[j] - frame.t_ns) / 1e9 for j in (i - 2, i + 2))
        Ra, Rb = motion.rotations(np.array([ta, tb]))
        cam = tr.ecef_R_body[[i - 2, i + 2]] @ body_R_cam
        turn_earth = _rotvec_matrix(earth.EARTH_RATE_ECEF_RAD_S * (tb - ta))  # ECEF turns in inertial space
        truth_rel = cam[0].T @ turn_earth @ cam[1]
        # to the gyro's noise (angle random walk, 0.15 deg/rt h: 5.7" per axis over 0.4 s) and bias (10 deg/h)
        grade = imu_grade("tactical")
        assert motion.angle_random_walk_rad_rt_s == pytest.approx(grade.gyro_noise_rad_s_rt_hz, rel=0.2)
        walk = grade.gyro_noise_rad_s_rt_hz * np.sqrt(3.0 * (tb - ta))  # 3-axis 1-sigma norm
        bias = 3.0 * grade.gyro_turn_on_bias_rad_s * np.sqrt(3.0) * (tb - ta)
        assert np.linalg.norm(_rotvec_of((truth_rel.T @ Ra.T @ Rb)[None])[0]) < 4.0 * walk + bias
        lat, lon, h, _ = truth_at(log, frame.t_ns)
        air = frame_options(log, frame.t_ns, FixOptions()).atmosphere
        # the barometer's pressure: the standard atmosphere at the true height, within its weather offset (30 m)
        assert air.pressure_hpa == pytest.approx(1013.25 * np.exp(-h / 8434.5), rel=0.01)
    assert frame_options(log, frame.t_ns, FixOptions(atmosphere=type(air)(pressure_hpa=0.0))).atmosphere.pressure_hpa == 0.0


def test_render_workers_die_of_the_pools_sigterm():
    # the pool ends its forked workers with SIGTERM; the command's handler (inherited) must not outlive the fork
    import multiprocessing as mp
    import signal

    from starfusion.sim.simulate import _pool_worker_init

    def probe(q):
        signal.signal(signal.SIGTERM, lambda *_: None)  # as the command's handler would be
        _pool_worker_init(None, None)
        q.put((signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)))

    ctx = mp.get_context("fork")
    q = ctx.Queue()
    p = ctx.Process(target=probe, args=(q,))
    p.start()
    term, intr = q.get(timeout=30)
    p.join(30)
    assert term == signal.SIG_DFL and intr == signal.SIG_IGN


def test_accelerometer_vertical_is_refused_in_a_turn(flight, monkeypatch):
    # a turn's centripetal acceleration tilts the accelerometer's vertical far beyond its 1 mg sigma
    from dataclasses import replace

    import starfusion.logfix as logfix
    from starfusion.fix import FixOptions

    _, _, log = flight
    body_R_cam = log.transform("body", "star_camera").parent_R_child
    frame = log.frame(2)
    still = logfix.camera_motion(log, frame, body_R_cam)
    monkeypatch.setattr(logfix, "camera_motion", lambda *a: replace(still, rate_cam_rad_s=np.radians([0.0, 0.0, 3.0])))
    fix = logfix.fix_frame(log, frame, log.camera_info.to_camera_model(), body_R_cam, vertical="accelerometer",
                           sigma_up_arcsec=206.0, solver=None, options=FixOptions())
    assert not fix.ok and "turning at 3.0 deg/s" in fix.reason and "--vertical truth" in fix.reason
