"""The star-inertial estimator end to end on short simulated flights, and its handling of bad data.

Frames are modelled from the truth (starfusion.fusion.plate_model; ``modelled_flight`` in
conftest.py) so that a flight of a few minutes runs in seconds; tests/test_fusion_cli.py runs
the rendered-frame path through the CLI. The pure measurement models are tested in
tests/test_fusion_measurements.py.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from conftest import NS, modelled_flight

from starfusion import earth
from starfusion.flightlog import read_flight_log
from starfusion.flightlog.types import ImuStream
from starfusion.fusion import Ablations, FusionConfig, FusionWarning, run_fusion
from starfusion.fusion.flightlog_fusion import baro_heights
from starfusion.sim.imu import NOMINAL_BODY_R_CAM

pytestmark = pytest.mark.slow  # end-to-end runs of minutes of flight: the full suite, not the fast tier


@pytest.fixture
def flight(fusion_flight):
    return fusion_flight


@pytest.fixture
def clean(fusion_clean):
    return fusion_clean


def _run(log, stamps, obs, imu=None, cfg=FusionConfig(), smooth=True):
    return run_fusion(log.imu if imu is None else imu, stamps, lambda i, up: obs[i], NOMINAL_BODY_R_CAM, cfg,
                      baro=baro_heights(log), smooth=smooth)


def _north_east_error_m(log, traj) -> tuple[np.ndarray, np.ndarray]:
    tr = log.truth
    i = np.clip(np.searchsorted(tr.t_ns, traj.t_ns), 0, len(tr.t_ns) - 1)
    lat_t, lon_t, _ = earth.geodetic_from_ecef(tr.position_ecef_m[i])
    lat, lon, _ = earth.geodetic_from_ecef(traj.position_ecef_m)
    return earth.north_east_error_m(lat_t, lon_t, lat, lon)


def _horizontal_error_m(log, traj) -> np.ndarray:
    return np.hypot(*_north_east_error_m(log, traj))


def _horizontal_nees(log, traj) -> np.ndarray:
    """Per state: the horizontal error against the truth in its own (east, north) covariance."""
    n, e = _north_east_error_m(log, traj)
    out = np.empty(len(n))
    for k, p in enumerate(traj.position_ecef_m):
        lat, lon, _ = earth.geodetic_from_ecef(p)
        E = earth.ecef_R_enu(float(lat), float(lon))[:, :2]
        d = np.array([e[k], n[k]])
        out[k] = d @ np.linalg.solve(E.T @ traj.cov_position_ecef_m2[k] @ E, d)
    return out


def test_vehicle_acceleration_is_estimated_from_the_fixes_residuals(flight, clean, tmp_path):
    """Calm air and gusts of 0.03 m/s^2 RMS per axis: the fixes' residuals tell them apart.

    The fix's correction (turn x velocity) misses the along-track gust entirely and part of
    the rest, and the plates' rate spreads the bend of the gusts into the modelled part of its
    sigma, so the estimate is a share of the gusts' RMS: between 0.3 and 1.5 of it (smoothed,
    and online from a known start). In calm air
    the residuals are within the modelled rest (plate and rate noise): a few 1e-4 m/s^2 at
    most. Not estimated, the configured 0.005 stays and nothing is reported.
    """
    from starfusion.fusion.flightlog_fusion import known_start_from_gnss

    gusty = modelled_flight(tmp_path / "gusty.mcap", 31, turbulence_m_s2=0.03)
    res = _run(*gusty)
    # online the estimate comes from the fixes' offsets from the prediction, whose own sigma is
    # kilometres for minutes from an unknown start: the GNSS start makes it sharp in 4 minutes
    log, t, obs = gusty
    known = run_fusion(log.imu, t, lambda i, up: obs[i], NOMINAL_BODY_R_CAM, FusionConfig(), baro=baro_heights(log),
                       known_start=known_start_from_gnss(log))
    for va in (known.vehicle_accel_online, res.vehicle_accel_smoothed, known.vehicle_accel_smoothed):
        assert va is not None and 0.3 * 0.03 < va.sigma < 1.5 * 0.03
        assert va.mean_chi2 == pytest.approx(2.0, abs=1e-3) and va.used >= 50
    # the fixes rebuilt with their new sigma move the Huber weights within a Gauss-Newton step:
    # the full step raised the cost 300x here, a halved one does not (estimator.smooth)
    assert not [w for w in res.warnings if "Gauss-Newton" in w]
    calm = clean.vehicle_accel_smoothed
    assert calm is not None and calm.sigma < 0.1 * res.vehicle_accel_smoothed.sigma
    fixed = _run(*gusty, cfg=FusionConfig(estimate_vehicle_accel=False))
    assert fixed.vehicle_accel_online is None and fixed.vehicle_accel_smoothed is None
    # the estimate goes out with the trajectory and into the CLI's summary
    from starfusion.fusion.flightlog_fusion import fusion_summary, write_fusion_output

    write_fusion_output(tmp_path / "out.mcap", res, source="gusty")
    meta = read_flight_log(tmp_path / "out.mcap").metadata["starfusion_fusion.result"]
    assert float(meta["vehicle_accel_sigma_m_s2.smoothed"]) == pytest.approx(res.vehicle_accel_smoothed.sigma, rel=1e-4)
    assert "unmodelled vehicle acceleration from the fixes' residuals" in fusion_summary(res)
    assert "unmodelled vehicle acceleration" not in fusion_summary(fixed)


def test_fusion_beats_single_fixes_and_is_consistent(flight, clean):
    """4 minutes, unknown start: better than single fixes with the accelerometer vertical, and honest.

    In 4 minutes the body-fixed errors (1 mg turn-on bias ~ 6 km, 0.1 deg mount
    ~ 11 km) are only partly separated by the turns, so the test asks for
    consistency and a gain over the baseline, not for the 30-minute figures
    (tools/bench_fusion.py).
    """
    from starfusion.fusion.flightlog_fusion import single_frame_fixes

    log, t, obs = flight
    err = _horizontal_error_m(log, clean.smoothed)
    tf, pf = single_frame_fixes(log.imu, t, obs, NOMINAL_BODY_R_CAM)
    tr = log.truth
    i = np.clip(np.searchsorted(tr.t_ns, tf), 0, len(tr.t_ns) - 1)
    lat_t, lon_t, _ = earth.geodetic_from_ecef(tr.position_ecef_m[i])
    lat, lon, _ = earth.geodetic_from_ecef(pf)
    base = np.hypot(*earth.north_east_error_m(lat_t, lon_t, lat, lon))
    assert np.sqrt(np.mean(err**2)) < np.sqrt(np.mean(base**2))
    assert clean.frames_used >= 0.3 * len(obs)
    # covariance honest: the horizontal error inside 3 sigma of the marginal (trace of the 3x3, conservative)
    sig = np.sqrt(np.trace(clean.smoothed.cov_position_ecef_m2, axis1=1, axis2=2))
    assert np.all(np.isfinite(sig))
    assert np.mean(err < 3 * sig) > 0.9
    # the online estimate exists at every keyframe and is causal and finite
    assert len(clean.online) == len(clean.smoothed)
    assert np.all(np.isfinite(clean.online.position_ecef_m))
    assert np.all(np.diff(clean.online.t_ns) > 0)


def test_transport_rate_in_place_of_fixes(flight):
    """Ablation path: zenith changes 30 s apart instead of absolute fixes: used, finite, honest.

    Four minutes are too short for either to say much from an unknown start
    (tools/bench_fusion.py measures 30 minutes); the test asks that the factors
    are built and that the estimate stays covered by its covariance.
    """
    log, t, obs = flight
    att = _run(log, t, obs, cfg=FusionConfig(ablations=Ablations(use_fixes=False)))
    tr = _run(log, t, obs, cfg=FusionConfig(ablations=Ablations(use_fixes=False, use_transport_rate=True)))
    assert att.transport_factors == 0 and tr.transport_factors >= 0.2 * tr.frames_used
    for res in (att, tr):
        err = _horizontal_error_m(log, res.smoothed)
        sig = np.sqrt(np.trace(res.smoothed.cov_position_ecef_m2, axis1=1, axis2=2))
        assert np.all(np.isfinite(err)) and np.mean(err < 3 * sig) > 0.9


def test_gauss_markov_bias_model(flight, clean):
    """The bias as a Gauss-Markov process about an estimated turn-on bias: finite, covered, held.

    Four minutes say little about which model is more accurate (tools/bench_fusion.py
    measures 30 minutes); the test asks for a consistent estimate whose in-run
    bias stays near the turn-on value it estimates.
    """
    log, t, obs = flight
    res = _run(log, t, obs, cfg=FusionConfig(bias_model="gauss_markov"))
    for traj in (res.online, res.smoothed):
        err = _horizontal_error_m(log, traj)
        sig = np.sqrt(np.trace(traj.cov_position_ecef_m2, axis1=1, axis2=2))
        assert np.all(np.isfinite(err)) and np.mean(err < 3 * sig) > 0.9
    # held to its turn-on value, the accelerometer bias estimate moves less than the random walk's
    # (measured 4.7 vs 6.9 ug over the 4 minutes, both walks widened alike)
    spread_gm = np.ptp(res.smoothed.accel_bias_m_s2, axis=0)
    spread_rw = np.ptp(clean.smoothed.accel_bias_m_s2, axis=0)
    assert np.max(spread_gm) < np.max(spread_rw), (spread_gm, spread_rw)
    assert len(res.smoothed) == len(clean.smoothed)


def test_nan_imu_samples_are_dropped_with_a_warning(flight, clean, tmp_path):
    """NaN samples in /imu: the reader drops them (reported), the estimator coasts over the hole."""
    import io

    from starfusion.flightlog.types import IssueKind
    from test_flightlog import imu_file  # a foreign writer: ours refuses NaN samples

    log, t, obs = flight
    bad = log.imu.accel_body_m_s2.copy()
    bad[5000:5010] = np.nan
    read = read_flight_log(io.BytesIO(imu_file(log.imu.t_ns, bad, log.imu.gyro_body_rad_s)))
    assert len(read.imu) == len(log.imu) - 10
    assert read.issues_of(IssueKind.NONFINITE)
    with pytest.warns(FusionWarning, match="IMU gap"):
        res = _run(log, t, obs, imu=read.imu, smooth=False)
    err = _horizontal_error_m(log, res.online)
    err_clean = _horizontal_error_m(log, clean.online)
    assert np.sqrt(np.mean(err**2)) < 1.5 * np.sqrt(np.mean(err_clean**2)) + 100.0


def test_imu_gap_is_coasted_with_a_warning(flight, clean):
    log, t, obs = flight
    imu = log.imu
    keep = np.ones(len(imu), bool)
    keep[12000:12200] = False  # 2 s without IMU
    gappy = ImuStream(imu.t_ns[keep], imu.accel_body_m_s2[keep], imu.gyro_body_rad_s[keep])
    with pytest.warns(FusionWarning, match="IMU gap of 2.0"):
        res = _run(log, t, obs, imu=gappy)
    # reported by the online pass (once per keyframe interval it spans), not again when the
    # smoother preintegrates the intervals anew
    online = _run(log, t, obs, imu=gappy, smooth=False)
    n_gap = [sum(w.startswith("IMU gap of 2.0") for w in r.warnings) for r in (res, online)]
    assert n_gap[0] == n_gap[1] >= 1, n_gap
    err = _horizontal_error_m(log, res.smoothed)
    err_clean = _horizontal_error_m(log, clean.smoothed)
    assert np.sqrt(np.mean(err**2)) < 1.5 * np.sqrt(np.mean(err_clean**2)) + 100.0


def test_frame_stamped_out_of_order_is_warned_and_used_in_time_order(flight, clean):
    log, t, obs = flight
    t2, obs2 = t.copy(), list(obs)
    i, j = 100, 101
    t2[[i, j]] = t2[[j, i]]
    obs2[i], obs2[j] = obs2[j], obs2[i]
    with pytest.warns(FusionWarning, match="not in time order"):
        res = _run(log, t2, obs2, smooth=False)
    assert np.all(np.diff(res.online.t_ns) > 0)
    err = _horizontal_error_m(log, res.online)
    err_clean = _horizontal_error_m(log, clean.online)
    assert abs(np.sqrt(np.mean(err**2)) - np.sqrt(np.mean(err_clean**2))) < 0.2 * np.sqrt(np.mean(err_clean**2)) + 50


def test_wild_plate_solution_is_rejected_not_followed(flight, clean):
    """A false match (attitude 2 deg off) late in the flight: rejected with a warning, track unmoved."""
    from starfusion.strapdown import so3_exp

    log, t, obs = flight
    k = next(i for i in range(200, len(obs)) if obs[i] is not None)
    obs2 = list(obs)
    o = obs2[k]
    obs2[k] = dataclasses.replace(o, ecef_R_cam=o.ecef_R_cam @ so3_exp(np.radians([2.0, -1.0, 0.5])))
    with pytest.warns(FusionWarning, match="rejected"):
        res = _run(log, t, obs2)
    assert res.attitudes_rejected + res.fixes_rejected >= 1
    err = _horizontal_error_m(log, res.smoothed)
    err_clean = _horizontal_error_m(log, clean.smoothed)
    assert np.max(np.abs(err - err_clean)) < 200.0


def test_unusable_plate_solutions_are_refused_with_a_warning(flight, clean):
    """A NaN covariance, a non-rotation attitude and a negative covariance (the first frame among
    them): each refused as unsolved with a warning naming the problem, the track as without them."""
    log, t, obs = flight
    solved = [i for i in range(len(obs)) if obs[i] is not None]
    obs2 = list(obs)
    mid, late = solved[len(solved) // 2], solved[-10]
    bad = {solved[0]: dict(attitude_cov_cam_rad2=np.full((3, 3), np.nan)),
           mid: dict(ecef_R_cam=2.0 * obs[mid].ecef_R_cam),
           late: dict(attitude_cov_cam_rad2=-np.eye(3) * 1e-10)}
    for i, change in bad.items():
        obs2[i] = dataclasses.replace(obs[i], **change)
    with pytest.warns(FusionWarning) as record:
        res = _run(log, t, obs2)
    text = " ".join(str(w.message) for w in record)
    for problem in ("not a finite 3x3 matrix", "not a finite 3x3 rotation", "not symmetric positive definite"):
        assert problem in text
    assert res.frames_used <= clean.frames_used - 3
    err = _horizontal_error_m(log, res.smoothed)
    assert np.all(np.isfinite(err)) and np.all(np.isfinite(res.smoothed.cov_position_ecef_m2))
    rms, rms_clean = (float(np.sqrt(np.mean(e**2))) for e in (err, _horizontal_error_m(log, clean.smoothed)))
    # the start moves to the next frame's raw fix (measured 21.2 vs 20.5 km on this turnless 4 min)
    assert abs(rms - rms_clean) < 2000.0


def test_no_solvable_frame_is_a_clear_error(flight):
    from starfusion.errors import InputError

    log, t, obs = flight
    with pytest.raises(InputError, match=r"none of the \d+ frames within the IMU.s time span .* could be solved"):
        _run(log, t, [None] * len(obs), smooth=False)


def test_solver_failure_keeps_the_estimate_so_far(flight, monkeypatch):
    """GTSAM throwing mid-flight (e.g. an indeterminate system): a warning, the estimate up to there, no crash."""
    from starfusion.fusion.backends import Isam2Backend

    log, t, obs = flight
    calls = {"n": 0}
    original = Isam2Backend.add

    def flaky(self, graph, values, stamps, last=None):
        calls["n"] += bool(stamps)  # a keyframe's update (the re-solve's restart has no new states)
        if stamps and calls["n"] == 120:
            raise RuntimeError("Indeterminate linear system detected while working near variable x119")
        return original(self, graph, values, stamps, last)

    monkeypatch.setattr(Isam2Backend, "add", flaky)
    with pytest.warns(FusionWarning, match="estimator failed"):
        res = _run(log, t, obs)
    assert 100 <= len(res.online) < 125 and len(res.smoothed) == len(res.online)
    assert np.all(np.isfinite(res.smoothed.position_ecef_m))


def test_gyro_calibration_on_and_off(flight, clean):
    """The in-flight gyro calibration: estimated, applied, reported; off (auto for tactical) it is absent.

    The 4-minute flight's turns measure the turn axis (body z) scale factor better than the
    300 ppm datasheet prior; tests/test_gyro_calibration.py checks the estimate against the truth.
    """
    from starfusion.errors import InputError

    log, t, obs = flight
    on = _run(log, t, obs, cfg=FusionConfig(gyro_calibration="on"))
    g = on.gyro_scale
    assert g is not None and g.intervals >= 0.5 * on.frames_used
    assert g.sigma[2] < 300e-6 and np.all(np.isfinite(g.S))
    assert clean.gyro_scale is None  # auto: a tactical gyro is not calibrated
    assert FusionConfig(imu_grade="consumer_mems").calibrates_gyro and not FusionConfig().calibrates_gyro
    with pytest.raises(InputError, match="gyro_calibration"):
        FusionConfig(gyro_calibration=True)
    for res in (clean, on):
        err = _horizontal_error_m(log, res.smoothed)
        sig = np.sqrt(np.trace(res.smoothed.cov_position_ecef_m2, axis1=1, axis2=2))
        assert np.all(np.isfinite(err)) and np.mean(err < 3 * sig) > 0.9


def test_fix_gate_sigma_carries_velocity_bias_and_mount_through_the_fix(flight):
    """The gate's prediction sigma of a fix: position, and velocity, bias and mount through J.

    In a turn a fix moves ~30 km per m/s of velocity error (R/g x rate), which the position's
    sigma alone did not have (consumer MEMS: the gate refused the fixes that would correct the
    velocity). Checked block by block against iSAM2's single-key marginals.
    """
    from gtsam.symbol_shorthand import B, M, V, X

    from starfusion.fusion.measurements.zenith_fix import FixMeasurement, predicted_fix_sigma_h
    from starfusion.fusion.online import OnlineEstimator

    log, t, obs = flight
    est = OnlineEstimator(FusionConfig(), log.imu, NOMINAL_BODY_R_CAM, baro=baro_heights(log))
    first = next(i for i, o in enumerate(obs) if o is not None)
    assert est.initialise(int(t[first]), obs[first], first)
    for i in range(first + 1, first + 40):
        est.step(int(t[i]), obs[i], i, None)
    k = len(est.graph) - 1
    state = est.graph.states[-1]
    R = state.ecef_R_body
    lat, lon, _ = earth.geodetic_from_ecef(state.position_ecef_m)
    E = earth.ecef_R_enu(float(lat), float(lon))[:, :2]
    joint = est.backend.joint_marginal([X(k), V(k), B(k), M(k)])
    rng = np.random.default_rng(3)

    def sigma(E_h, J):
        return predicted_fix_sigma_h(FixMeasurement(np.zeros(3), E_h, J, np.zeros(3), np.zeros(6), np.eye(3), 1.0), R, joint)

    # position alone: the horizontal position sigma (east and north together) of the state
    ce = E.T @ state.cov_position_ecef_m2 @ E
    assert sigma(E, np.zeros((2, 12))) == pytest.approx(math.sqrt(np.trace(ce)), rel=1e-6)
    none = np.zeros((3, 2))
    for cols, key, block in ((slice(0, 3), V(k), slice(0, 3)), (slice(3, 9), B(k), slice(0, 6)),
                             (slice(9, 12), M(k), slice(0, 3))):
        J = np.zeros((2, 12))
        J[:, cols] = rng.normal(size=(2, cols.stop - cols.start)) * 3e4
        cov = est.backend.marginal(key)[block, block]
        A = J[:, cols]
        assert sigma(none, J) == pytest.approx(math.sqrt(np.trace(A @ cov @ A.T)), rel=1e-6)


def test_consumer_velocity_from_an_unknown_start_is_not_overconfident(tmp_path):
    """Consumer MEMS from an unknown start (velocity 0 +- 100 m/s, gyro bias 0.5 deg/s unknown).

    The fix's turn correction is rate x velocity. Linearised at velocity 0 with the gyro's
    biased rate, it once claimed the velocity to 1 m/s within 5 s while it was ~60 m/s off.
    Over the first 40 s the horizontal velocity error must stay within 4 sigma of its marginal.
    """
    from gtsam.symbol_shorthand import V

    from starfusion.fusion.online import OnlineEstimator

    log, t, obs = modelled_flight(tmp_path / "consumer.mcap", 10, imu_grade="consumer_mems")
    est = OnlineEstimator(FusionConfig(imu_grade="consumer_mems"), log.imu, NOMINAL_BODY_R_CAM, baro=baro_heights(log))
    first = next(i for i, o in enumerate(obs) if o is not None)
    assert est.initialise(int(t[first]), obs[first], first)
    tr = log.truth
    ratios = []
    for i in range(first + 1, first + 40):
        est.step(int(t[i]), obs[i], i, None)
        k = len(est.graph) - 1
        j = int(np.searchsorted(tr.t_ns, t[i]))
        p = tr.position_ecef_m[j]
        lat, lon, _ = earth.geodetic_from_ecef(p)
        E = earth.ecef_R_enu(float(lat), float(lon))[:, :2]
        dv = E.T @ (est.graph.states[-1].velocity_ecef_m_s - tr.velocity_ecef_m_s[j])
        cov = E.T @ est.backend.marginal(V(k)) @ E
        ratios.append(math.sqrt(float(dv @ np.linalg.solve(cov, dv)) / 2.0))
    assert max(ratios) < 4.0, ratios


def test_consumer_online_stays_consistent_after_the_climb_levels_off(tmp_path):
    """Consumer MEMS (0.5 % accelerometer scale factor), online from an unknown start.

    Seed 50 levels off at ~160 s and speeds up: the forward specific force loses ~1.2 m/s^2
    (the climb's pitch) and the effective bias s f steps by ~6 mg and stays there, which the
    datasheet bias walk does not allow (``manoeuvre_bias_step_var``). Measured mean NEES over
    160-240 s: 3.5 with the online walk, 7.5 without it (``manoeuvre_bias_walk="off"``).
    """
    log, t, obs = modelled_flight(tmp_path / "level_off.mcap", 50, imu_grade="consumer_mems")
    res = _run(log, t, obs, cfg=FusionConfig(imu_grade="consumer_mems"), smooth=False)
    traj = res.online
    nees = _horizontal_nees(log, traj)[(traj.t_ns - log.imu.t_ns[0]) / NS >= 160.0]
    assert len(nees) > 60 and np.mean(nees) < 5.0, np.mean(nees)


def test_smoothing_takes_a_speed_change_out_of_the_fix(tmp_path):
    """A change of speed (thrust) is along-track acceleration the fix's turn correction misses.

    Seed 50 speeds up at ~0.5 m/s^2 from ~167 s (the end of its climb): 50 mrad of vertical,
    ~330 km of fix along the track. The fix takes the velocities' change of speed out and puts
    its size into the along-track sigma. Online (the prediction's change less its median over
    two minutes) it must find most of the speed-up within 10 % and hardly fire in cruise.
    Smoothing (centred): at the true state the fix must come within a tenth of the
    constant-speed fix's error (the rest: the axis misalignment and mount, ~1 mrad), and a
    keyframe in cruise is untouched.
    """
    import gtsam
    from gtsam.symbol_shorthand import V

    from starfusion.fusion.fixes import FixBuilder
    from starfusion.fusion.online import OnlineEstimator
    from starfusion.strapdown import matrix_from_quat_wxyz

    log, t, obs = modelled_flight(tmp_path / "speed.mcap", 50)
    est = OnlineEstimator(FusionConfig(), log.imu, NOMINAL_BODY_R_CAM, baro=baro_heights(log))
    first = next(i for i, o in enumerate(obs) if o is not None)
    assert est.initialise(int(t[first]), obs[first], first)
    for i in range(first + 1, len(t)):
        est.step(int(t[i]), obs[i], i, None)
    g, tr = est.graph, log.truth
    j = np.clip(np.searchsorted(tr.t_ns, np.asarray(g.t)), 0, len(tr.t_ns) - 1)
    values = est.backend.all_values()
    for k in range(len(g)):
        values.update(V(k), tr.velocity_ecef_m_s[j[k]])
    speed = np.linalg.norm(tr.velocity_ecef_m_s[j], axis=1)
    rate = np.gradient(speed, (np.asarray(g.t) - g.t[0]) / NS)
    online = np.array([g.speed_rate_online.get(k, np.nan) for k in range(len(g))])
    fast, cruise = rate > 0.45, np.isfinite(online) & (np.abs(rate) < 1e-3)
    assert np.mean(np.abs(online[fast] / rate[fast] - 1.0) < 0.1) > 0.8, online[fast]
    assert cruise.sum() > 100 and np.mean(online[cruise] != 0.0) < 0.02
    k_fast = next(k for k in range(1, len(g) - 1) if rate[k] > 0.45 and k in g.frames)
    k_cruise = next(k for k in range(1, len(g) - 1) if abs(rate[k]) < 1e-4 and k in g.frames)
    mount = NOMINAL_BODY_R_CAM.T @ np.asarray(tr.metadata["body_R_cam"])
    constant_speed = FixBuilder(FusionConfig(ablations=Ablations(fix_speed_changes=False)), est.imu, NOMINAL_BODY_R_CAM, g)

    def fix(k, builder, speed_rates):
        jj = j[k]
        bias = gtsam.imuBias.ConstantBias(tr.accel_bias_m_s2[jj], tr.gyro_bias_rad_s[jj])
        fm = builder.measurement(k, g.frames[k], matrix_from_quat_wxyz(tr.ecef_quat_wxyz_body[jj]), tr.position_ecef_m[jj],
                                 tr.velocity_ecef_m_s[jj], bias, mount, speed_rates)
        return fm, float(np.linalg.norm(fm.E.T @ (fm.p0 - tr.position_ecef_m[jj])))

    centred = est.fixes.centred_speed_rates(values)  # the smoother's later passes
    fm, err = fix(k_fast, est.fixes, centred)
    fm0, err0 = fix(k_fast, constant_speed, centred)
    assert err0 > 200e3 and err < 0.1 * err0, (err, err0)
    s = (speed[k_fast + 1] - speed[k_fast - 1]) / ((g.t[k_fast + 1] - g.t[k_fast - 1]) / NS)
    assert fm.var_along == pytest.approx(fm.var_coef * s**2, rel=1e-9) and fm0.var_along == 0.0
    assert float(fm.along_en @ fm.cov_en_m2 @ fm.along_en) == pytest.approx(fm.sigma_h**2 + fm.var_along)
    cruise, _ = fix(k_cruise, est.fixes, centred)
    assert cruise.var_along == 0.0
    # the first pass starts from the online estimates: their speed changes
    first_pass = fix(k_fast, est.fixes, est.fixes.online_speed_rates())[0]
    assert first_pass.var_along == pytest.approx(first_pass.var_coef * g.speed_rate_online[k_fast] ** 2, rel=1e-9)


def test_online_relinearisation_uses_only_past_data(flight):
    """The online re-solve (``online_relinearise_s``) at 60, 120 and 240 s: the online states up to a
    time are the same whether or not the frames after it exist (nothing from the future), and the
    estimate stays as good as without it."""
    log, t, obs = flight
    cfg = FusionConfig(ablations=Ablations(online_relinearise_s=60.0))
    full = _run(log, t, obs, cfg=cfg, smooth=False)
    assert full.online_relinearisations == 2  # 60 and 120 s after the start (the flight ends before 240 s)
    cut = int(t[0]) + 150 * NS
    part = _run(log, t, [o if tt <= cut else None for o, tt in zip(obs, t)], cfg=cfg, smooth=False)
    upto = full.online.t_ns <= cut
    np.testing.assert_array_equal(part.online.t_ns[:upto.sum()], full.online.t_ns[upto])
    np.testing.assert_allclose(part.online.position_ecef_m[:upto.sum()], full.online.position_ecef_m[upto], rtol=0, atol=1e-6)
    off = _run(log, t, obs, cfg=FusionConfig(ablations=Ablations(online_relinearise_s=0.0)), smooth=False)
    assert off.online_relinearisations == 0
    late = (full.online.t_ns - full.online.t_ns[0]) > 150 * NS
    assert np.sqrt(np.mean(_horizontal_error_m(log, full.online)[late] ** 2)) < \
        1.2 * np.sqrt(np.mean(_horizontal_error_m(log, off.online)[late] ** 2)) + 50.0


def test_online_estimate_is_the_batch_over_the_data_so_far(flight, clean):
    """The causal floor (tools/bench_fusion.py --only-floor): at a time in the first two minutes the
    online state is where the batch smoother over the data up to that time puts it, well inside
    the batch's own sigma; online cannot know more than that batch, so this is its best."""
    log, t, obs = flight
    online = clean.online  # the default configuration's online estimate of the whole flight
    for s in (40, 100):
        # the data up to frame s: the IMU to the first sample at or after it
        n_imu = int(np.searchsorted(log.imu.t_ns, t[s])) + 1
        imu = ImuStream(log.imu.t_ns[:n_imu], log.imu.accel_body_m_s2[:n_imu], log.imu.gyro_body_rad_s[:n_imu])
        batch = _run(log, t[:s + 1], obs[:s + 1], imu=imu).smoothed  # tactical: no manoeuvre walk online either
        assert batch.t_ns[-1] == t[s]
        j = int(np.searchsorted(online.t_ns, t[s]))
        lat, lon, _ = earth.geodetic_from_ecef(batch.position_ecef_m[-1])
        E = earth.ecef_R_enu(float(lat), float(lon))
        d_en = (E.T @ (online.position_ecef_m[j] - batch.position_ecef_m[-1]))[:2]
        cov_en = (E.T @ batch.cov_position_ecef_m2[-1] @ E)[:2, :2]
        assert float(d_en @ np.linalg.solve(cov_en, d_en)) < 0.02**2  # within 2 % of its sigma (measured 0.5 %)


def test_online_resolve_failure_is_a_warning_not_the_end(flight, monkeypatch):
    """GTSAM throwing inside the online re-solve: a warning, iSAM2 goes on as it was, the flight is estimated to its end."""
    import starfusion.fusion.online as online

    def boom(graph, values, n_keyframes, warn, label=""):
        raise RuntimeError("Indeterminant linear system detected")

    monkeypatch.setattr(online, "gauss_newton", boom)
    log, t, obs = flight
    with pytest.warns(UserWarning, match="online re-solve at t=.* failed.*goes on as it was"):
        res = _run(log, t, obs, cfg=FusionConfig(ablations=Ablations(online_relinearise_s=60.0)), smooth=False)
    assert res.online_relinearisations == 0
    assert res.online.t_ns[-1] >= t[-10]  # not cut short at the first re-solve


def test_fixed_lag_smoother_estimates_the_whole_flight(flight, clean):
    """The fixed-lag smoother (``fixed_lag_s``) runs to the end: the frozen factors it marginalises are
    forgotten, not refrozen (it once stopped 10 s in, when its window first slid). Its estimate is the
    same problem's with less of the past kept: as good as full iSAM2's within its own covariance."""
    log, t, obs = flight
    res = _run(log, t, obs, cfg=FusionConfig(fixed_lag_s=10.0), smooth=False)
    assert not [w for w in res.warnings if "estimator failed" in w]
    assert len(res.online) == len(clean.online)
    err = _horizontal_error_m(log, res.online)
    sig = np.sqrt(np.trace(res.online.cov_position_ecef_m2, axis1=1, axis2=2))
    assert np.all(np.isfinite(err)) and np.mean(err < 3 * sig) > 0.9
