"""The graph's custom factors: analytic Jacobians against numerical ones, and the Earth-fixed IMU physics."""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import B, G, M, V, X, Z

from starfusion import earth
from starfusion.fusion.factors.baro_height import baro_height
from starfusion.fusion.factors.camera_attitude import camera_attitude
from starfusion.fusion.factors.imu_link import gravity_link
from starfusion.fusion.factors.zenith_fix import linearised_fix, linearised_zenith_change
from starfusion.fusion.preintegration import ImuCursor, ImuNoise, imu_params, predict_state


def _numeric_jacobians(factor, values: gtsam.Values, keys, eps=1e-6):
    base = factor.unwhitenedError(values)
    out = []
    for key in keys:
        if values.exists(key):
            v = values
            try:
                x = v.atPose3(key)
                d = 6
            except RuntimeError:
                try:
                    x = v.atRot3(key)
                    d = 3
                except RuntimeError:
                    try:
                        b = v.atConstantBias(key)
                        x, d = ("bias", np.r_[b.accelerometer(), b.gyroscope()]), 6
                    except RuntimeError:
                        x = np.asarray(v.atVector(key))
                        d = len(x)
            J = np.zeros((len(base), d))
            for i in range(d):
                delta = np.zeros(d)
                delta[i] = eps
                vv = gtsam.Values(values)
                if isinstance(x, tuple):
                    b = x[1] + delta
                    vv.update(key, gtsam.imuBias.ConstantBias(b[:3], b[3:]))
                elif isinstance(x, np.ndarray):
                    vv.update(key, x + delta)
                else:
                    vv.update(key, x.retract(delta))
                J[:, i] = (factor.unwhitenedError(vv) - base) / eps
            out.append(J)
    return out


def _analytic(factor, values):
    lin = factor.linearize(values)
    A, b = lin.jacobian()
    # undo the whitening of an isotropic/diagonal model: compare up to the row scaling
    return A


@pytest.fixture
def pose():
    rng = np.random.default_rng(3)
    p = earth.ecef_from_geodetic(47.3, 8.5, 1200.0)
    return gtsam.Pose3(gtsam.Rot3.Expmap(rng.standard_normal(3)), p)


def test_gravity_link_jacobian_matches_numerical(pose):
    vals = gtsam.Values()
    vals.insert(X(0), pose)
    g = earth.normal_gravitation_ecef_m_s2(np.asarray(pose.translation()))
    vals.insert(G(0), g + 1e-4)
    f = gravity_link(X(0), G(0), 1.0)
    Jn = _numeric_jacobians(f, vals, [X(0), G(0)], eps=1.0)  # metres: the gradient is ~1.5e-6 /s^2
    A = _analytic(f, vals)
    # point-mass gradient vs the exact field (J2): within 3 % of the 1.5e-6 /s^2 scale
    np.testing.assert_allclose(A[:, :6], Jn[0], atol=5e-8)
    np.testing.assert_allclose(A[:, 6:], Jn[1], atol=1e-9)
    # the residual is the exact WGS84 normal gravitation
    np.testing.assert_allclose(f.unwhitenedError(vals), 1e-4, atol=1e-12)


def test_camera_attitude_jacobian_matches_numerical(pose):
    rng = np.random.default_rng(4)
    R_bc0 = gtsam.Rot3.Expmap(rng.standard_normal(3)).matrix()
    Mr = gtsam.Rot3.Expmap(np.radians([0.1, -0.05, 0.2]))
    meas = pose.rotation().matrix() @ R_bc0 @ Mr.matrix() @ gtsam.Rot3.Expmap([1e-3, -2e-3, 5e-4]).matrix()
    f = camera_attitude(X(0), M(0), meas, R_bc0, gtsam.noiseModel.Isotropic.Sigma(3, 1.0))
    vals = gtsam.Values()
    vals.insert(X(0), pose)
    vals.insert(M(0), Mr)
    Jn = _numeric_jacobians(f, vals, [X(0), M(0)])
    A = _analytic(f, vals)
    np.testing.assert_allclose(A[:, :6], Jn[0], atol=1e-5)
    np.testing.assert_allclose(A[:, 6:], Jn[1], atol=1e-5)
    # residual: the measurement's perturbation, seen from the camera
    np.testing.assert_allclose(f.unwhitenedError(vals), -np.array([1e-3, -2e-3, 5e-4]), atol=1e-8)


def test_baro_height_jacobian_and_value(pose):
    vals = gtsam.Values()
    vals.insert(X(0), pose)
    vals.insert(Z(0), np.array([12.0]))
    f = baro_height(X(0), Z(0), 1212.0, 1.0)
    np.testing.assert_allclose(f.unwhitenedError(vals), [0.0], atol=1e-6)  # 1200 m + 12 m offset = 1212 m
    Jn = _numeric_jacobians(f, vals, [X(0), Z(0)], eps=1e-3)
    A = _analytic(f, vals)
    np.testing.assert_allclose(A[:, :6], Jn[0], atol=1e-5)  # finite-difference error at 1 mm steps
    np.testing.assert_allclose(A[:, 6:], Jn[1], atol=1e-9)


def test_zenith_change_is_the_difference_of_two_fixes(pose):
    """Transport-rate factor: value and Jacobians against numerical ones, and = fix(j) - fix(i) residuals."""
    from starfusion.fusion.measurements.zenith_fix import FixMeasurement

    rng = np.random.default_rng(5)
    E = earth.ecef_R_enu(47.3, 8.5)[:, :2]
    pose_j = gtsam.Pose3(gtsam.Rot3.Expmap(rng.standard_normal(3)), np.asarray(pose.translation()) + [900.0, -400.0, 30.0])
    fixes = []
    vals = gtsam.Values()
    for n, ps in enumerate((pose, pose_j)):
        J = rng.standard_normal((2, 12)) * np.r_[np.full(3, 2.0), np.full(6, 6e5), np.full(3, 6e6)]
        v0, b0 = rng.standard_normal(3) * 50, rng.standard_normal(6) * 1e-3
        M0 = gtsam.Rot3.Expmap(rng.standard_normal(3) * 1e-3).matrix()
        fixes.append(FixMeasurement(np.asarray(ps.translation()) + rng.standard_normal(3) * 100, E, J, v0, b0, M0, 50.0))
        vals.insert(X(n), ps)
        vals.insert(V(n), v0 + rng.standard_normal(3))
        vals.insert(B(n), gtsam.imuBias.ConstantBias(b0[:3] + 1e-4, b0[3:] - 1e-5))
        vals.insert(M(n), gtsam.Rot3(M0 @ gtsam.Rot3.Expmap([2e-5, -1e-5, 3e-5]).matrix()))
    noise = gtsam.noiseModel.Isotropic.Sigma(2, 1.0)
    f = linearised_zenith_change((X(0), V(0), B(0), M(0)), (X(1), V(1), B(1), M(1)), fixes[0], fixes[1], E, noise)
    single = [linearised_fix(X(n), V(n), B(n), M(n), fm.p0, E, fm.J, fm.v0, fm.b0, fm.M0, noise)
              for n, fm in enumerate(fixes)]
    np.testing.assert_allclose(f.unwhitenedError(vals), single[1].unwhitenedError(vals) - single[0].unwhitenedError(vals),
                               atol=1e-6)
    keys = [X(0), V(0), B(0), M(0), X(1), V(1), B(1), M(1)]
    A = _analytic(f, vals)
    col = 0
    for key, Jn in zip(keys, _numeric_jacobians(f, vals, keys, eps=1e-6)):
        np.testing.assert_allclose(A[:, col:col + Jn.shape[1]], Jn, rtol=1e-4, atol=1e-3 * max(1.0, np.abs(Jn).max()))
        col += Jn.shape[1]


def _coast(truth, imu, n_s: int, position_dependent: bool) -> float:
    """Dead-reckon n_s seconds through the graph's IMU factors from the true state; horizontal error (m)."""
    params = imu_params(ImuNoise.from_grade("navigation"))
    t0 = int(truth.t_ns[0])
    R0 = truth.ecef_R_body[0]
    pose = gtsam.Pose3(gtsam.Rot3(R0), truth.position_ecef_m[0])
    v = truth.velocity_ecef_m_s[0].copy()
    bias = gtsam.imuBias.ConstantBias()
    g_fixed = earth.normal_gravitation_ecef_m_s2(truth.position_ecef_m[0])
    cursor = ImuCursor(imu.t_ns, imu.accel_body_m_s2, imu.gyro_body_rad_s, 0.05, [].append)
    for k in range(n_s):
        pim = gtsam.PreintegratedCombinedMeasurements(params, bias)
        cursor.integrate(pim, t0 + k * 1_000_000_000, t0 + (k + 1) * 1_000_000_000)
        p = np.asarray(pose.translation())
        g = earth.normal_gravitation_ecef_m_s2(p) if position_dependent else g_fixed
        # what the graph's IMU factor says between the states, solved forward (its residual is zero there)
        pose, v = predict_state(pim, pose, v, bias, g)
    j = np.searchsorted(truth.t_ns, t0 + n_s * 1_000_000_000)
    lat_t, lon_t, _ = earth.geodetic_from_ecef(truth.position_ecef_m[j])
    lat, lon, _ = earth.geodetic_from_ecef(np.asarray(pose.translation()))
    n, e = earth.north_east_error_m(lat_t, lon_t, lat, lon)
    return float(np.hypot(n, e))


@pytest.mark.slow
def test_earth_fixed_imu_factor_physics(tmp_path):
    """Noise-free IMU through the graph's IMU factors in ECEF: metres over 5 minutes with position-dependent
    gravity (and the factor's Coriolis/centrifugal terms); a constant-gravity frame drifts kilometres."""
    from starfusion.flightlog import read_flight_log
    from starfusion.sim.simulate import SimulationConfig, simulate_flight

    path = tmp_path / "ideal.mcap"
    simulate_flight(SimulationConfig(profile="fixed_wing", duration_s=310, frame_rate_hz=0, imu_grade="ideal",
                                     truth_rate_hz=100, baro_rate_hz=0, seed=8), path, progress=None)
    log = read_flight_log(path)
    err_dep = _coast(log.truth, log.imu, 300, True)
    err_const = _coast(log.truth, log.imu, 300, False)
    assert err_dep < 5.0, err_dep  # measured 0.4 m
    # constant gravity: its direction is wrong by (distance / R) -> g v t^3 / (6 R) ~ 100-300 m in 5 minutes
    assert err_const > 50.0 and err_const > 20 * max(err_dep, 1.0), (err_dep, err_const)


def test_gravity_vector_factor_applies_centrifugal_and_coriolis():
    """A body at rest on the rotating Earth: zero residual with G = gravitation (not gravity)."""
    params = imu_params(ImuNoise.from_grade("tactical"))
    p = earth.ecef_from_geodetic(47.0, 8.0, 500.0)
    R = earth.ecef_R_ned(47.0, 8.0)  # body = NED axes, at rest
    g = earth.normal_gravity_ecef_m_s2(p)
    f_body = R.T @ (-g)
    w_body = R.T @ earth.EARTH_RATE_ECEF_RAD_S
    pim = gtsam.PreintegratedCombinedMeasurements(params, gtsam.imuBias.ConstantBias())
    for _ in range(100):
        pim.integrateMeasurement(f_body, w_body, 0.01)
    fac = gtsam.CombinedImuFactorWithGravityVector(X(0), V(0), X(1), V(1), B(0), B(1), G(0), pim)
    vals = gtsam.Values()
    pose = gtsam.Pose3(gtsam.Rot3(R), p)
    for k in (0, 1):
        vals.insert(X(k), pose)
        vals.insert(V(k), np.zeros(3))
        vals.insert(B(k), gtsam.imuBias.ConstantBias())
    vals.insert(G(0), earth.normal_gravitation_ecef_m_s2(p))
    r = fac.unwhitenedError(vals)
    assert np.max(np.abs(r[3:9])) < 5e-5  # m, m/s over 1 s (second-order terms of the Earth's rotation)
    assert math.isfinite(float(fac.error(vals)))


def _chain_covariance(sigma: float, tau_s: float, dt_s: float, n: int, pulls: bool) -> np.ndarray:
    """Covariance of a scalar bias chain (its mean known): random walk q dt (the IMU factor's) plus the pulls."""
    from starfusion.fusion.preintegration import gauss_markov_pull_scale

    q = 2.0 * sigma**2 / tau_s
    info = np.zeros((n, n))
    for k in range(1, n):
        a = np.zeros(n)
        a[k], a[k - 1] = 1.0, -1.0
        info += np.outer(a, a) / (q * dt_s)
    if pulls:
        for k in range(n):
            info[k, k] += 1.0 / (sigma * gauss_markov_pull_scale(dt_s, tau_s, first=(k == 0))) ** 2
    else:
        info[0, 0] += 1.0 / sigma**2  # the start as the GM's stationary spread
    return np.linalg.inv(info)


def test_gauss_markov_pull_gives_the_stationary_process():
    """Random walk + pulls = the first-order Gauss-Markov process: bounded variance, exp(-lag/tau) correlation.

    Against the exact process (variance sigma^2, correlation exp(-lag/tau)); the
    random walk alone (the "random_walk" bias model) grows as 2 sigma^2 t / tau.
    """
    sigma, tau, dt, n = 50e-6 * 9.8, 100.0, 1.0, 800
    cov = _chain_covariance(sigma, tau, dt, n, pulls=True)
    var = np.diag(cov) / sigma**2
    body = var[: n - int(3 * tau / dt)]
    assert np.all(np.abs(body - 1.0) < 0.03), (body.min(), body.max())
    # the newest keyframe has the interior pull, not the exact end's (information cannot be taken
    # back from iSAM2 when the next keyframe comes): up to 2 sigma^2 at the head of the chain
    assert 1.0 <= var[-1] < 2.05
    mid = n // 2
    for lag in (10, 100, 300):
        rho = cov[mid, mid + lag] / math.sqrt(cov[mid, mid] * cov[mid + lag, mid + lag])
        assert abs(rho - math.exp(-lag * dt / tau)) < 0.02, (lag, rho)
    rw = np.diag(_chain_covariance(sigma, tau, dt, n, pulls=False)) / sigma**2
    assert rw[-1] > 10.0  # unbounded: ~2 t / tau


def test_bias_models_from_the_grade():
    rw = ImuNoise.from_grade("consumer_mems")
    gm = ImuNoise.from_grade("consumer_mems", "gauss_markov")
    assert rw.bias_correlation_time_s == 0.0 and gm.bias_correlation_time_s == 100.0
    # the random-walk model widens its walk for the 0.5 % scale factor; the GM model only per tilting axis
    assert gm.accel_bias_rw_m_s2_rt_s < rw.accel_bias_rw_m_s2_rt_s
    assert gm.accel_bias_rw_axis_m_s2_rt_s[2] > gm.accel_bias_rw_axis_m_s2_rt_s[0] > 0.0


def test_manoeuvre_bias_step_adds_up_to_the_scale_factor_step():
    """A climb levelling off over 10 intervals takes 1.2 m/s^2 off the forward specific force: the
    scale factor's effective-bias step is s x 1.2 m/s^2, and the walk's shares must add up to it
    (one step of s^2 df^2 per interval adds up to a tenth of it), and as much again on the way back."""
    from starfusion.fusion.preintegration import MANOEUVRE_DEADBAND_M_S2, interval_params, manoeuvre_bias_step_var

    noise = ImuNoise.from_grade("consumer_mems")
    s = noise.accel_scale_factor
    ref = np.array([1.2, 0.0, -9.8])
    ramp = [ref - np.array([1.2 * i / 10, 0.0, 0.0]) for i in range(11)]

    def walk(fs):
        total, prev = np.zeros(3), fs[0]
        for f in fs[1:]:
            var, prev = manoeuvre_bias_step_var(noise, prev, f, ref)
            total += var
        return total

    out = walk(ramp)
    assert out[0] == pytest.approx((s * 1.2) ** 2, rel=1e-9)
    assert out[1] == 0.0 and out[2] == 0.0
    assert walk(ramp[::-1])[0] == pytest.approx((s * 1.2) ** 2, rel=1e-9)
    # a slow ramp (0.01 m/s^2 per interval, under the deadband) adds up to the same, but for
    # what is left under the deadband at its end
    slow = [ref - np.array([1.2 * i / 120, 0.0, 0.0]) for i in range(121)]
    assert (s * (1.2 - MANOEUVRE_DEADBAND_M_S2)) ** 2 <= walk(slow)[0] <= (s * 1.2) ** 2
    # the interval means' noise in steady flight away from the reference: nothing
    rng = np.random.default_rng(0)
    level = [ref - [1.2, 0.0, 0.0] + rng.normal(0.0, 0.002, 3) for _ in range(600)]
    assert np.all(walk(level) == 0.0)
    # crossing the reference: never less than the step itself
    cross, _ = manoeuvre_bias_step_var(noise, ref + [0.5, 0, 0], ref - [0.5, 0, 0], ref)
    assert cross[0] == pytest.approx((s * 1.0) ** 2)
    # the interval's bias walk carries it; steady flight keeps the datasheet walk
    base = imu_params(noise)
    p = interval_params(noise, base, 0.0, 0.0, out / 10, 1.0)
    datasheet = np.diag(base.getBiasAccCovariance())
    assert np.diag(p.getBiasAccCovariance())[0] == pytest.approx(datasheet[0] + out[0] / 10)
    assert interval_params(noise, base, 0.0, 0.0, np.zeros(3), 1.0) is base
