"""Calibration carried between flights (starfusion.fusion.calibration; smooth --save-calibration, --calibration)."""

from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest

from starfusion.errors import InputError
from starfusion.fusion.calibration import (AccelBias, Calibration, GyroCalibration, accel_bias_split, read_calibration,
                                           repeatable_part, write_calibration)
from starfusion.sim.imu import NOMINAL_BODY_R_CAM
from starfusion.strapdown import so3_exp, so3_log

from conftest import NS, modelled_flight

ARCSEC = math.pi / 180 / 3600
EARTH_RADIUS_M = 6_371_000.0


def _calibration(**kw) -> Calibration:
    rng = np.random.default_rng(5)
    A = rng.standard_normal((6, 6)) * 1e-5
    fields = dict(
        mount_misalignment_rad=np.array([120.0, -80.0, 300.0]) * ARCSEC,
        mount_cov_rad2=np.diag([30.0, 25.0, 40.0]) ** 2 * ARCSEC**2 + 1e-12,
        body_R_cam_nominal=NOMINAL_BODY_R_CAM, imu_grade="consumer_mems", bias_model="gauss_markov",
        gyro=GyroCalibration(params=np.array([1800.0, -14000.0, 4400.0, 20.0, -30.0, 5.0]) * 1e-6,
                             cov=A @ A.T + np.eye(6) * 1e-8, intervals=240),
        accel_bias=AccelBias(estimate_m_s2=np.array([0.05, -0.02, 0.01]), estimate_cov_m2_s4=np.eye(3) * 1e-6,
                             repeatable_m_s2=np.array([0.012, -0.005, 0.002]), repeatable_cov_m2_s4=np.eye(3) * 2e-5,
                             model="gauss_markov"),
        line_time_s=7.7e-6, source="flight1.mcap", flight_start_utc="2025-11-24T20:00:00.000000000Z",
        flight_end_utc="2025-11-24T20:10:00.000000000Z", created_utc="2025-11-25T08:00:00Z", airframe="HB-XYZ")
    fields.update(kw)
    return Calibration(**fields)


def test_json_round_trip_keeps_every_field(tmp_path):
    cal = _calibration()
    path = write_calibration(tmp_path / "cal.json", cal, inputs=[tmp_path / "flight.mcap"])
    assert path == tmp_path / "cal.json" and not (tmp_path / "cal.partial.json").exists()
    back = read_calibration(path)
    np.testing.assert_allclose(back.mount_misalignment_rad, cal.mount_misalignment_rad, rtol=1e-12)
    np.testing.assert_allclose(back.mount_cov_rad2, cal.mount_cov_rad2, rtol=1e-12)
    np.testing.assert_array_equal(back.body_R_cam_nominal, cal.body_R_cam_nominal)
    np.testing.assert_allclose(back.gyro.params, cal.gyro.params, rtol=1e-12)
    np.testing.assert_allclose(back.gyro.cov, cal.gyro.cov, rtol=1e-12)
    for name in ("estimate_m_s2", "estimate_cov_m2_s4", "repeatable_m_s2", "repeatable_cov_m2_s4"):
        np.testing.assert_allclose(getattr(back.accel_bias, name), getattr(cal.accel_bias, name), rtol=1e-12)
    for name in ("imu_grade", "bias_model", "line_time_s", "source", "flight_start_utc", "flight_end_utc", "created_utc",
                 "airframe"):
        assert getattr(back, name) == getattr(cal, name), name
    assert back.gyro.intervals == 240 and back.accel_bias.model == "gauss_markov"
    data = json.loads(path.read_text())
    # readable units, each value with its sigma
    assert data["camera_mount"]["misalignment_cam_arcsec"] == pytest.approx([120.0, -80.0, 300.0])
    assert data["camera_mount"]["sigma_arcsec"] == pytest.approx([30.0, 25.0, 40.0], rel=1e-3)
    assert len(data["gyro_scale_axis"]["sigma_ppm"]) == 6 and "s_x" in data["gyro_scale_axis"]["params"]
    # the optional parts may be null; an output that is an input is refused
    bare = read_calibration(write_calibration(tmp_path / "bare.json", _calibration(gyro=None, accel_bias=None,
                                                                                   line_time_s=None)))
    assert bare.gyro is None and bare.accel_bias is None and bare.line_time_s is None
    with pytest.raises(InputError, match="would overwrite the input"):
        write_calibration(tmp_path / "cal.json", cal, inputs=[tmp_path / "cal.json"])


@pytest.mark.parametrize("edit, match", [
    (lambda d: d.pop("camera_mount"), "camera_mount is missing: pass"),
    (lambda d: d["camera_mount"].pop("cov_arcsec2"), r"camera_mount.cov_arcsec2 is missing"),
    (lambda d: d["camera_mount"].update(misalignment_cam_arcsec=[1.0, 2.0]),
     r"camera_mount.misalignment_cam_arcsec is \[1.0, 2.0\]: pass 3 numbers"),
    (lambda d: d["camera_mount"].update(cov_arcsec2=[[1.0, 0, 0], [0, -1.0, 0], [0, 0, 1.0]]),
     "camera_mount.cov_arcsec2 is not symmetric positive definite"),
    (lambda d: d["camera_mount"].update(sigma_arcsec=[1.0, 1.0, 1.0]), "camera_mount.sigma_arcsec disagrees"),
    (lambda d: d["camera_mount"].update(body_R_cam_nominal=np.diag([1.0, 1.0, 2.0]).tolist()),
     "body_R_cam_nominal is not a rotation"),
    (lambda d: d["gyro_scale_axis"].update(params_ppm=["a"] * 6), "gyro_scale_axis.params_ppm is"),
    (lambda d: d["accelerometer_bias"].pop("repeatable_m_s2"), "accelerometer_bias.repeatable_m_s2 is missing"),
    (lambda d: d["accelerometer_bias"].update(model="kalman"), "accelerometer_bias.model is 'kalman'"),
    (lambda d: d.update(imu_grade="mems"), "imu_grade.*pass one of consumer_mems, tactical, navigation"),
    (lambda d: d.update(camera_line_time_s=-1.0), "camera_line_time_s.*row time"),
    (lambda d: d.update(format="other"), "format is 'other': pass a file written by starfusion smooth --save-calibration"),
    (lambda d: d.update(version=2), "version is 2: this starfusion reads version 1"),
    (lambda d: d.update(airframe=3), "airframe is 3: pass text"),
])
def test_a_bad_file_names_the_field_and_what_to_pass(tmp_path, edit, match):
    data = _calibration().to_json()
    edit(data)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data))
    with pytest.raises(InputError, match=match):
        read_calibration(path)


def test_unreadable_and_non_json_files_are_refused(tmp_path):
    with pytest.raises(InputError, match="cannot read it"):
        read_calibration(tmp_path / "missing.json")
    (tmp_path / "x.json").write_text("{not json")
    with pytest.raises(InputError, match="not JSON"):
        read_calibration(tmp_path / "x.json")
    (tmp_path / "y.json").write_text("[1, 2]")
    with pytest.raises(InputError, match="not a JSON object"):
        read_calibration(tmp_path / "y.json")


def test_config_takes_a_calibration_of_its_own_imu_grade_only():
    from starfusion.fusion import FusionConfig

    cal = _calibration(imu_grade="tactical", gyro=None)
    cfg = FusionConfig(calibration=cal)
    assert cfg.as_metadata()["config.calibration"] == cal.label and "HB-XYZ" in cal.label
    assert FusionConfig().as_metadata()["config.calibration"] == "None"
    assert FusionConfig().mount_stability_arcsec == 20.0 and FusionConfig().gyro_stability_ppm == 200.0
    with pytest.raises(InputError, match="tactical IMU, this run's imu_grade is navigation: pass --imu-grade tactical"):
        FusionConfig(imu_grade="navigation", calibration=cal)
    with pytest.raises(InputError, match="mount_stability_arcsec"):
        FusionConfig(mount_stability_arcsec=-1.0)
    with pytest.raises(InputError, match="pass a starfusion.fusion.calibration.Calibration"):
        FusionConfig(calibration={"mount": 1})


def test_next_flight_priors_widen_the_carried_estimates():
    cal = _calibration()
    M0, cov, moved = cal.mount_prior(NOMINAL_BODY_R_CAM, 20.0 * ARCSEC)
    np.testing.assert_allclose(so3_log(M0), cal.mount_misalignment_rad, atol=1e-15)
    np.testing.assert_allclose(cov, cal.mount_cov_rad2 + (20.0 * ARCSEC) ** 2 * np.eye(3))
    assert moved == 0.0
    # a nominal mount surveyed again: the same physical mount, re-expressed
    other = NOMINAL_BODY_R_CAM @ so3_exp(np.array([0.0, 50.0, 0.0]) * ARCSEC)
    M1, _, moved = cal.mount_prior(other, 0.0)
    np.testing.assert_allclose(other @ M1, NOMINAL_BODY_R_CAM @ so3_exp(cal.mount_misalignment_rad), atol=1e-14)
    assert moved == pytest.approx(50.0 * ARCSEC)
    params, gcov = cal.gyro_prior(200e-6)
    np.testing.assert_allclose(gcov, cal.gyro.cov + (200e-6) ** 2 * np.eye(6))
    mean, acov = cal.accel_bias_prior()
    rest = accel_bias_split("consumer_mems")[1]
    np.testing.assert_allclose(mean, cal.accel_bias.repeatable_m_s2)
    np.testing.assert_allclose(acov, cal.accel_bias.repeatable_cov_m2_s4 + np.diag(rest**2))


def test_repeatable_part_of_the_accelerometer_bias_by_grade():
    """The bias state holds the turn-on bias (new each power cycle) and, at 1 g, the unit's axis
    misalignment (x, y: 0.87 mg) and scale factor (z): what repeats of a horizontal estimate is most
    of a navigation unit's (0.87 mg against its prior's 0.3 mg rest), a third of a tactical unit's
    (1 mg turn-on and the prior's scale-factor share), next to nothing of a consumer unit's (10 mg)."""
    b = np.array([1e-2, -5e-3, 2e-3])
    for grade, share in (("navigation", (0.894, 0.894, 0.00293)), ("tactical", (0.321, 0.321, 0.0379)),
                         ("consumer_mems", (0.0057, 0.0057, 0.186))):
        rep, rest = accel_bias_split(grade)
        np.testing.assert_allclose(rep[:2], 9.80665 * math.radians(0.05))
        # the two parts make up the estimator's prior
        from starfusion.fusion.preintegration import ImuNoise

        np.testing.assert_allclose(np.hypot(rep, rest), ImuNoise.from_grade(grade).accel_turn_on_sigma_m_s2)
        mean, cov = repeatable_part(b, np.zeros((3, 3)), np.zeros(3), np.diag(rep**2), rest)
        np.testing.assert_allclose(mean, np.array(share) * b, rtol=0.01, err_msg=grade)
        # what is left unknown of the repeatable part: its prior less what the sum told
        np.testing.assert_allclose(np.diag(cov), rep**2 * rest**2 / (rep**2 + rest**2), rtol=1e-9)
    # a second flight narrows it further (the first's result as the prior)
    rep, rest = accel_bias_split("tactical")
    m1, c1 = repeatable_part(b, np.zeros((3, 3)), np.zeros(3), np.diag(rep**2), rest)
    _, c2 = repeatable_part(b, np.zeros((3, 3)), m1, c1, rest)
    assert np.all(np.diag(c2) < np.diag(c1))


def test_airframe_seed_shares_the_mount_and_the_imus_repeatable_errors(tmp_path):
    from starfusion.flightlog import read_flight_log
    from starfusion.sim.simulate import SimulationConfig, simulate_flight

    def truth(seed, **kw):
        simulate_flight(SimulationConfig(duration_s=5.0, frame_rate_hz=0, seed=seed, **kw), tmp_path / f"{seed}{kw}.mcap",
                        progress=None)
        log = read_flight_log(tmp_path / f"{seed}{kw}.mcap")
        return log.truth.metadata, log.metadata["starfusion"]["simulation"]

    a, sim_a = truth(1, airframe_seed=9)
    c, sim_c = truth(1)
    from starfusion.cli import main  # the second flight of the airframe from the command line

    assert main(["simulate", "-o", str(tmp_path / "b.mcap"), "--duration-s", "5", "--frame-rate-hz", "0", "--seed", "2",
                 "--airframe-seed", "9", "--start", "2025-11-24T16:00:00Z"]) == 0
    b = read_flight_log(tmp_path / "b.mcap").truth.metadata
    for key in ("camera_misalignment_cam_rad", "gyro_scale_factor", "accel_scale_factor"):
        np.testing.assert_array_equal(a[key], b[key])
        assert not np.array_equal(a[key], c[key])
    # a new power cycle: the turn-on biases are the flight's own (the same as without airframe_seed)
    assert not np.array_equal(a["accel_turn_on_bias_m_s2"], b["accel_turn_on_bias_m_s2"])
    np.testing.assert_array_equal(a["accel_turn_on_bias_m_s2"], c["accel_turn_on_bias_m_s2"])
    assert "airframe_seed" not in json.loads(sim_c) and json.loads(sim_a)["airframe_seed"] == 9
    with pytest.raises(InputError, match="airframe_seed"):
        SimulationConfig(airframe_seed=-1)


# -- a second flight of one airframe ------------------------------------------------------------------

# seeds of the tests here only (not the benchmarks'): an airframe whose mount is off by ~1.5 sigma (-418, -339"
# about the camera's x, y), a first flight with a turn from 22 to 45 s, a second whose first turn starts at 41 s
AIRFRAME, FIRST, SECOND = 14, 75, 90


def _fuse(log, t, obs, cfg, smooth=True):
    from starfusion.fusion import run_fusion
    from starfusion.fusion.flightlog_fusion import baro_heights

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return run_fusion(log.imu, t, lambda i, up: obs[i], NOMINAL_BODY_R_CAM, cfg, baro=baro_heights(log), smooth=smooth)


def _first_turn_ns(log, rate_deg_s=0.5) -> int:
    from starfusion import earth

    tr = log.truth
    lat, lon, _ = earth.geodetic_from_ecef(tr.position_ecef_m)
    ve = np.einsum("nji,nj->ni", np.array([earth.ecef_R_enu(a, b) for a, b in zip(lat, lon)]), tr.velocity_ecef_m_s)
    course = np.unwrap(np.arctan2(ve[:, 0], ve[:, 1]))
    rate = np.degrees(np.gradient(course, (tr.t_ns - tr.t_ns[0]) / NS))
    return int(tr.t_ns[int(np.argmax(np.abs(rate) > rate_deg_s))])


def _horizontal_error_m(log, t_ns, p_ecef):
    from starfusion import earth

    tr = log.truth
    i = np.clip(np.searchsorted(tr.t_ns, t_ns), 0, len(tr.t_ns) - 1)
    lat_t, lon_t, _ = earth.geodetic_from_ecef(tr.position_ecef_m[i])
    lat, lon, _ = earth.geodetic_from_ecef(p_ecef)
    n, e = earth.north_east_error_m(lat_t, lon_t, lat, lon)
    return np.hypot(n, e)


@pytest.fixture(scope="module")
def first_flight_calibration(tmp_path_factory):
    """A navigation-grade airframe's first flight (80 s, one turn), smoothed; its calibration through the JSON file."""
    from starfusion.fusion import FusionConfig

    d = tmp_path_factory.mktemp("calibration")
    log, t, obs = modelled_flight(d / "first.mcap", FIRST, "navigation", duration_s=80.0, airframe_seed=AIRFRAME)
    res = _fuse(log, t, obs, FusionConfig(imu_grade="navigation"))
    return read_calibration(write_calibration(d / "cal.json", res.calibration)), res


def test_smoothed_flight_reports_its_calibration_with_marginal_sigmas(first_flight_calibration):
    cal, res = first_flight_calibration
    np.testing.assert_allclose(cal.mount_misalignment_rad, res.mount_misalignment_rad, rtol=1e-9)
    sig = cal.mount_sigma_rad / ARCSEC
    # turns make the mount's tilt observable: well inside its 0.1 deg (360") prior, not implausibly tight;
    # the rotation about the boresight (the vertical) only through the heading, weakly in 80 s
    assert np.all(sig[:2] < 150.0) and np.all(sig > 1.0) and sig[2] <= 361.0, sig
    assert cal.gyro is None  # a navigation gyro is not calibrated ("auto")
    assert cal.imu_grade == "navigation" and cal.flight_start_utc.endswith("Z")
    # the bias estimate's repeatable part: of a navigation unit's horizontal estimate most of it
    a = cal.accel_bias
    np.testing.assert_allclose(a.repeatable_m_s2[:2], 0.894 * a.estimate_m_s2[:2], rtol=0.05, atol=1e-5)


def test_second_flight_of_the_airframe_starts_from_the_calibration(first_flight_calibration, tmp_path):
    """The second flight's mount prior is centred on the first flight's estimate; before its first turn
    its online error is what the calibration leaves, not the single fixes' (navigation grade: the
    turn-on bias is 25 ug, ~160 m, so the error before the turn is the mount's tilt and the
    accelerometer's axis misalignment x g: 20 km on this airframe without the calibration, 3 km with)."""
    import gtsam
    from gtsam.symbol_shorthand import M

    from starfusion.fusion import FusionConfig
    from starfusion.fusion.online import OnlineEstimator

    cal, _ = first_flight_calibration
    log, t, obs = modelled_flight(tmp_path / "second.mcap", SECOND, "navigation", duration_s=50.0, airframe_seed=AIRFRAME)
    cfg = FusionConfig(imu_grade="navigation", calibration=cal)
    est = OnlineEstimator(cfg, log.imu, NOMINAL_BODY_R_CAM)
    assert est.initialise(int(t[0]), obs[0], 0)
    factors = est.graph.factors
    mount_priors = [factors.at(i) for i in range(factors.size())
                    if isinstance(factors.at(i), gtsam.PriorFactorRot3) and factors.at(i).keys()[0] == M(0)]
    assert len(mount_priors) == 1
    np.testing.assert_allclose(so3_log(mount_priors[0].prior().matrix()), cal.mount_misalignment_rad, atol=1e-12)
    widened = cal.mount_cov_rad2 + (cfg.mount_stability_arcsec * ARCSEC) ** 2 * np.eye(3)
    np.testing.assert_allclose(np.linalg.inv(mount_priors[0].noiseModel().information()), widened, rtol=1e-6)

    t_turn = _first_turn_ns(log)
    before = {}
    for name, c in (("without", FusionConfig(imu_grade="navigation")), ("with", cfg)):
        on = _fuse(log, t, obs, c, smooth=False).online
        keep = on.t_ns < t_turn
        assert keep.sum() >= 10
        before[name] = float(np.median(_horizontal_error_m(log, on.t_ns[keep], on.position_ecef_m[keep])))
    # what the calibration leaves, per horizontal axis: the carried mount's tilt sigma and its stability,
    # the accelerometer's (carried part and the new turn-on bias) over g, times the Earth's radius
    mean, acov = cal.accel_bias_prior()
    tilt_var = max(widened[0, 0], widened[1, 1]) + float(np.max(np.diag(acov)[:2])) / 9.81**2
    sigma_h = EARTH_RADIUS_M * math.sqrt(tilt_var)
    assert before["with"] < 3.0 * math.sqrt(2.0) * sigma_h, (before, sigma_h)
    assert before["with"] < 0.5 * before["without"], before


def test_cli_smooth_save_calibration_then_run_and_smooth_with_it(tmp_path, monkeypatch, capsys):
    """The options end to end through the command line, with the estimator on modelled frames (the
    frame solver is left out: tests/test_fusion_cli.py runs it)."""
    from starfusion.cli import main
    from starfusion.flightlog import read_flight_log
    from starfusion.fusion import run_fusion
    from starfusion.fusion.flightlog_fusion import baro_heights

    frames = {}
    for name, seed in (("first", 63), ("second", 64)):
        frames[name] = modelled_flight(tmp_path / f"{name}.mcap", seed, duration_s=30.0, airframe_seed=AIRFRAME)
    configs = []

    def fuse(log, cfg, *, smooth, on_state=None, **kw):
        configs.append(cfg)
        _, t, obs = frames["first" if str(log.source).endswith("first.mcap") else "second"]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return run_fusion(log.imu, t, lambda i, up: obs[i], NOMINAL_BODY_R_CAM, cfg, baro=baro_heights(log),
                              smooth=smooth, on_state=on_state), []

    monkeypatch.setattr("starfusion.fusion.flightlog_fusion.fuse_flight_log", fuse)
    first, second, cal = tmp_path / "first.mcap", tmp_path / "second.mcap", tmp_path / "cal.json"
    assert main(["smooth", str(first), "-o", str(tmp_path / "out1.mcap"), "--save-calibration", str(cal),
                 "--airframe", "HB-TST"]) == 0
    assert f"wrote {cal}" in capsys.readouterr().out
    saved = read_calibration(cal)
    assert saved.source == str(first) and saved.airframe == "HB-TST" and configs[-1].calibration is None
    assert saved.line_time_s == pytest.approx(read_flight_log(first).camera_info.line_time_s) and saved.line_time_s > 0
    for command in ("run", "smooth"):
        out = tmp_path / f"{command}2.mcap"
        assert main([command, str(second), "-o", str(out), "--calibration", str(cal)]) == 0
        assert configs[-1].calibration is not None
        np.testing.assert_allclose(configs[-1].calibration.mount_misalignment_rad, saved.mount_misalignment_rad)
        meta = json.loads(read_flight_log(out).metadata["starfusion"]["starfusion_fusion"])
        assert meta["config.calibration"] == saved.label and meta["config.mount_stability_arcsec"] == "20.0"
    capsys.readouterr()
    # refusals, each before anything is estimated: a bad file, another IMU, an output over an input
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({**saved.to_json(), "camera_mount": {}}))
    n = len(configs)
    assert main(["run", str(second), "-o", str(tmp_path / "x.mcap"), "--calibration", str(bad)]) == 2
    assert "camera_mount.misalignment_cam_arcsec is missing" in capsys.readouterr().err
    assert main(["run", str(second), "-o", str(tmp_path / "x.mcap"), "--calibration", str(cal),
                 "--imu-grade", "consumer_mems"]) == 2
    assert "pass --imu-grade tactical" in capsys.readouterr().err
    assert main(["smooth", str(first), "-o", str(tmp_path / "y.mcap"), "--save-calibration", str(first)]) == 2
    err = capsys.readouterr().err
    assert "--save-calibration" in err and "would overwrite the input" in err
    assert main(["run", str(second), "-o", str(cal), "--calibration", str(cal)]) == 2
    assert len(configs) == n and not (tmp_path / "x.mcap").exists()
