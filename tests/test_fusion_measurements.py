"""The fusion's measurement models (pure numpy, no graph) and its configuration, against physics and the truth."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import NS

from starfusion import earth
from starfusion.errors import InputError
from starfusion.fusion import Ablations, FrameObservation, FusionConfig
from starfusion.fusion.measurements.plate_rate import plate_rate
from starfusion.fusion.measurements.speed_change import OnlineSpeedChange, centred_speed_rate
from starfusion.fusion.measurements.zenith_fix import fix_point, linearise_fix, rate_velocity_var, raw_fix_sigma_m
from starfusion.fusion.online import next_resolve_s
from starfusion.strapdown import accelerometer_vertical, so3_exp

G = earth.STANDARD_GRAVITY_M_S2


def test_accelerometer_vertical_is_up_less_bias_and_acceleration():
    f = np.array([0.3, -0.2, -G])  # FRD at rest, slightly tilted: the reaction to gravity points up (-z)
    up, g = accelerometer_vertical(f)
    assert g == pytest.approx(np.linalg.norm(f)) and np.linalg.norm(up) == pytest.approx(1.0)
    b = np.array([0.01, 0.0, 0.0])
    a = np.array([0.0, 0.5, 0.0])
    up2, _ = accelerometer_vertical(f + b + a, accel_bias_m_s2=b, vehicle_accel_body_m_s2=a)
    np.testing.assert_allclose(up2, up, atol=1e-15)


def _level_camera_at(lat_deg: float, lon_deg: float):
    """A level vehicle (FRD body) at the site with a camera looking up: ECEF <- body, ECEF <- camera."""
    ned = earth.ecef_R_ned(lat_deg, lon_deg)
    body_R_cam = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])  # camera z up = body -z
    return ned, ned @ body_R_cam, body_R_cam


def test_fix_point_at_rest_is_the_site_and_a_bias_moves_it_by_R_over_g():
    """At rest with the true vertical the fix is the site; 1 mg of accelerometer bias left in tilts the
    vertical by b/g towards the bias's horizontal direction and moves the fix that way by R b / g (6.4 km)."""
    lat, lon = 47.3, 8.5
    R, cam, body_R_cam = _level_camera_at(lat, lon)
    g_local = np.linalg.norm(earth.normal_gravity_ecef_m_s2(earth.ecef_from_geodetic(lat, lon, 0.0)))
    f = np.array([0.0, 0.0, -g_local])
    p, g_mag, rate = fix_point(cam, f, np.zeros(3), R, np.zeros(3), np.zeros(6), np.zeros(3), 0.0, body_R_cam)
    assert g_mag == pytest.approx(g_local) and rate == pytest.approx(0.0, abs=1e-4)  # the Earth's rate is taken off
    site = earth.ecef_from_geodetic(lat, lon, 0.0)
    assert np.linalg.norm(p - site) < 1.0  # astronomical = geodetic here (no deflection): the ellipsoid normal
    bias = np.r_[1e-3 * G, 0.0, 0.0, np.zeros(3)]  # 1 mg forward (north), not known to the fix
    p_b, _, _ = fix_point(cam, f + bias[:3], np.zeros(3), R, np.zeros(3), np.zeros(6), np.zeros(3), 0.0, body_R_cam)
    north = earth.ecef_R_enu(lat, lon)[:, 1]
    assert (p_b - site) @ north == pytest.approx(6_371_000.0 * 1e-3, rel=0.01)
    p_known, _, _ = fix_point(cam, f + bias[:3], np.zeros(3), R, np.zeros(3), bias, np.zeros(3), 0.0, body_R_cam)
    assert np.linalg.norm(p_known - site) < 1.0  # the bias known: the site again


def test_fix_jacobian_matches_the_geometry_of_bias_mount_and_coriolis():
    """At rest: d(fix)/d(accelerometer bias) is -R/g per horizontal axis, d(fix)/d(mount) R per radian of
    tilt, and d(fix)/d(horizontal velocity) the Coriolis term's R/g x 2 Omega sin(latitude), across the track."""
    lat, lon = -33.9, 151.2
    R, cam, body_R_cam = _level_camera_at(lat, lon)
    p = earth.ecef_from_geodetic(lat, lon, 500.0)
    f = -R.T @ earth.normal_gravity_ecef_m_s2(p)
    w = R.T @ earth.EARTH_RATE_ECEF_RAD_S  # a gyro at rest reads the Earth's rate
    fm = linearise_fix(cam, np.eye(3) * 1e-12, 0.5, f, w, R, p, np.zeros(3), np.zeros(6), np.eye(3),
                       body_R_cam, gyro_noise_rad_s_rt_hz=1e-5, accel_noise_m_s2_rt_hz=4e-4, vehicle_accel_var=0.0)
    scale = 6_371_000.0 / float(np.linalg.norm(f))
    # body x (forward) = north, body y (right) = east: a larger bias estimate takes the fix the other way
    assert fm.J[1, 3] == pytest.approx(-scale, rel=0.01) and fm.J[0, 4] == pytest.approx(-scale, rel=0.01)
    assert abs(fm.J[0, 3]) < 1e-3 * scale and abs(fm.J[1, 4]) < 1e-3 * scale
    assert np.max(np.abs(fm.J[:, 9:11])) == pytest.approx(6_371_000.0, rel=0.01)  # a mount tilt of 1 rad
    E = earth.ecef_R_enu(lat, lon)[:, :2]
    coriolis = scale * 2.0 * earth.WGS84_OMEGA_RAD_S * abs(math.sin(math.radians(lat)))  # 53 m per m/s here
    np.testing.assert_allclose(np.linalg.svd(fm.J[:, 0:3] @ E, compute_uv=False), [coriolis, coriolis], rtol=0.02)
    # its sigma: the accelerometer's noise over the exposure times R/g, and the plate's
    assert fm.sigma_h == pytest.approx(scale * 4e-4 / math.sqrt(0.5), rel=0.01)


@pytest.mark.parametrize("rate_deg_s", [0.0, 0.3])
def test_raw_fix_sigma_matches_the_scatter_of_fixes_over_the_start_priors(rate_deg_s):
    """The start's raw fix (zero velocity, bias and mount) is off by what those priors allow: sampled
    velocity (0 +- 100 m/s), bias (1 mg) and mount (0.1 deg), the fixes' scatter per horizontal axis is
    the sigma. Still, that is the bias and the mount (6.2 and 11.1 km) with Coriolis; in a yaw of
    0.3 deg/s the unknown velocity's turn term w x v adds ~340 km (linear there: 3 deg of tilt)."""
    lat, lon = 47.3, 8.5
    R, cam, body_R_cam = _level_camera_at(lat, lon)
    p = earth.ecef_from_geodetic(lat, lon, 1000.0)
    f = -R.T @ earth.normal_gravity_ecef_m_s2(p)
    w = R.T @ earth.EARTH_RATE_ECEF_RAD_S + np.radians([0.0, 0.0, rate_deg_s])  # a yaw rate
    sv, sb, sm = 100.0, 1e-3 * G, math.radians(0.1)
    prior = np.zeros((18, 18))
    prior[6:9, 6:9], prior[9:12, 9:12], prior[15:18, 15:18] = sv**2 * np.eye(3), sb**2 * np.eye(3), sm**2 * np.eye(3)
    fm = linearise_fix(cam, np.eye(3) * 1e-12, 0.5, f, w, R, p, np.zeros(3), np.zeros(6), np.eye(3),
                       body_R_cam, gyro_noise_rad_s_rt_hz=1e-5, accel_noise_m_s2_rt_hz=4e-4, vehicle_accel_var=0.0)
    s = raw_fix_sigma_m(fm, R, prior)
    rng = np.random.default_rng(7)
    p0, _, _ = fix_point(cam, f, w, R, np.zeros(3), np.zeros(6), np.zeros(3), 1000.0, body_R_cam)
    E = earth.ecef_R_enu(lat, lon)[:, :2]
    off = []
    for _ in range(400):  # the truth drawn from the priors: the raw fix's offset from the fix that knows it
        v, b, m = rng.normal(0, sv, 3), np.r_[rng.normal(0, sb, 3), 0.0, 0.0, 0.0], rng.normal(0, sm, 3)
        off.append(E.T @ (fix_point(cam, f, w, R, v, b, m, 1000.0, body_R_cam)[0] - p0))
    scatter = float(np.sqrt(np.mean(np.square(off))))
    assert s == pytest.approx(scatter, rel=0.1)
    still = math.hypot(6_371_000.0 * 1e-3, 6_371_000.0 * math.radians(0.1))
    if rate_deg_s == 0.0:
        assert still < s < 1.2 * still  # Coriolis x 100 m/s adds a little
    else:
        assert s > 20 * still


def test_rate_velocity_variance_matches_monte_carlo():
    """The fix correction's second-order part d_rate x d_velocity, per axis, against sampling."""
    rng = np.random.default_rng(4)
    A = rng.normal(size=(3, 3))
    cov_v = A @ A.T * 400.0  # m^2/s^2
    cov_bg = np.diag([3e-5, 1e-5, 6e-5])  # rad^2/s^2 (body)
    R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    R *= np.sign(np.linalg.det(R))
    state = np.zeros((18, 18))
    state[6:9, 6:9], state[12:15, 12:15] = cov_v, cov_bg
    n = 200_000
    w = rng.multivariate_normal(np.zeros(3), R @ cov_bg @ R.T, n)
    v = rng.multivariate_normal(np.zeros(3), cov_v, n)
    mc = float(np.mean(np.sum(np.cross(w, v) ** 2, axis=1))) / 3.0
    assert rate_velocity_var(state, R, np.eye(3), None) == pytest.approx(mc, rel=0.02)
    assert rate_velocity_var(None, R, np.eye(3), None) == 0.0


def _turning_frames(rate_rad_s: np.ndarray, n: int, sigma_rad: float, rng, dt_s: float = 1.0):
    """Plate attitudes of a camera turning at a constant rate (camera axes), with noise, 1 s apart."""
    cov = np.eye(3) * sigma_rad**2
    R0 = so3_exp(rng.normal(size=3))
    frames = {}
    for k in range(n):
        R = R0 @ so3_exp(rate_rad_s * k * dt_s) @ so3_exp(rng.normal(size=3) * sigma_rad)
        frames[k] = FrameObservation(int(k * dt_s * NS), R, cov, 0.5, 100)
    return frames


@pytest.mark.parametrize("centred", [True, False])
def test_plate_rate_is_within_its_covariance_and_sharper_than_the_gyro(centred):
    """The body rate for the fix's vehicle acceleration from the plates around a frame: centred on it
    (smoothing) or extrapolated from the two intervals before it (online). A constant turn of 3 deg/s
    with 0.3" plates: within its stated covariance (chi-square, 3 DOF, mean 3), and a tactical
    gyro's white noise over the exposure (0.15 deg/rt-h) is far worse."""
    rng = np.random.default_rng(7)
    w_true = np.radians([0.4, -0.3, 3.0])
    sigma = math.radians(0.3 / 3600)
    gyro_noise = math.radians(0.15) / 60.0  # rad/s/rt-Hz
    chi2 = []
    for trial in range(200):
        frames = _turning_frames(w_true, 5, sigma, rng)
        k = 2 if centred else 4
        seen = frames if centred else {i: o for i, o in frames.items() if i <= k}
        got = plate_rate(seen, set(seen), k, gyro_cam=w_true, gyro_bias_var=0.0, frame_time_sigma_s=0.0,
                         gyro_noise_rad_s_rt_hz=gyro_noise)
        assert got is not None
        w, cov = got
        d = w - w_true
        chi2.append(float(d @ np.linalg.solve(cov, d)))
        assert np.sqrt(np.max(np.linalg.eigvalsh(cov))) < 0.3 * gyro_noise / math.sqrt(0.5)
    assert 1.5 < np.mean(chi2) < 4.5  # 3 ideal; 200 draws: +- 0.3 (1-sigma)


def test_plate_rate_needs_three_accepted_frames_close_together():
    rng = np.random.default_rng(8)
    frames = _turning_frames(np.radians([0.0, 0.0, 1.0]), 3, 1e-6, rng)
    args = dict(gyro_cam=None, gyro_bias_var=0.0, frame_time_sigma_s=0.0, gyro_noise_rad_s_rt_hz=1e-4)
    assert plate_rate(frames, {0, 1, 2}, 1, **args) is not None
    assert plate_rate(frames, {0, 2}, 1, **args) is None  # the middle plate was refused
    far = _turning_frames(np.radians([0.0, 0.0, 1.0]), 3, 1e-6, rng, dt_s=2.0)  # 4 s: past PLATE_RATE_MAX_SPAN_S
    assert plate_rate(far, {0, 1, 2}, 1, **args) is None
    assert plate_rate(frames, {0, 1, 2}, 2, **args) is None  # extrapolated, but no gyro rate to check it against


def test_online_speed_change_fires_on_a_pulse_not_on_a_steady_trend():
    """The prediction's change of speed less its median over the window: a thrust pulse of 0.5 m/s^2
    is taken out; a steady 0.02 m/s^2 trend (the estimate's own bias along the track) is not."""
    sc = OnlineSpeedChange(floor_m_s2=0.05)
    cov = np.zeros((18, 18))
    cov[6:9, 6:9] = np.eye(3) * 0.01  # a well-known track direction
    R = np.eye(3)
    v = np.array([60.0, 0.0, 0.0])
    rates = []
    for k in range(1, 80):
        a = 0.5 if 60 <= k < 65 else 0.02
        sc.set_previous((k - 1) * NS, v)
        v = v + np.array([a, 0.0, 0.0])
        rates.append(sc.rate(k * NS, v, R, cov))
    rates = np.array(rates)
    assert np.all(rates[:29] == 0.0)  # fewer than SPEED_MIN_SAMPLES in the window
    assert np.all(rates[59:64] == pytest.approx(0.48, abs=0.01))  # the pulse, less the trend's median
    assert np.all(rates[29:59] == 0.0) and np.all(rates[64:] == 0.0)
    assert centred_speed_rate(60.0, 61.0, 2.0, 0.05) == 0.5 and centred_speed_rate(60.0, 60.08, 2.0, 0.05) == 0.0


@pytest.mark.parametrize("every_s, expected_s", [
    (2.0, [*range(2, 121, 2), 240, 480, 960, 1920, 3840]),  # the default: every 2 s for 120 s, then doublings
    (60.0, [60, 120, 240, 480, 960, 1920, 3840]),
    (300.0, [300, 600, 1200, 2400, 4800]),  # past the dense phase: doublings from the first
])
def test_online_resolve_schedule(every_s, expected_s):
    scheduled, ran = every_s, []
    for elapsed_s in range(0, 5000):  # 1 s keyframes
        if elapsed_s >= scheduled:
            ran.append(elapsed_s)
            scheduled = next_resolve_s(elapsed_s, scheduled, every_s, 120.0)
    assert ran == expected_s


def test_config_validation_and_auto_resolution():
    for kw, match in ((dict(coupling="sideways"), "coupling"), (dict(vehicle_accel_sigma_m_s2=-1.0), "vehicle_accel_sigma"),
                      (dict(bias_model="constant"), "bias_model"),
                      (dict(speed_change_floor_m_s2=float("nan")), "speed_change_floor_m_s2.*positive"),
                      (dict(mount_sigma_deg=float("nan")), "mount_sigma_deg.*positive"),
                      (dict(manoeuvre_bias_walk=True), "manoeuvre_bias_walk.*auto, online, both, off"),
                      (dict(initial_position_sigma_m=-5.0), "initial_position_sigma_m.*or None"),
                      (dict(gyro_calibration=True), "gyro_calibration"), (dict(ablations={"use_fixes": False}), "Ablations")):
        with pytest.raises(InputError, match=match):
            FusionConfig(**kw)
    for kw, match in ((dict(transport_rate_baseline_s=0.0), "transport_rate_baseline_s"),
                      (dict(fix_rate="accelerometer"), "fix_rate.*plates, gyro"),
                      (dict(online_relinearise_s=-1.0), "online_relinearise_s"),
                      (dict(online_relinearise_dense_s=0.0), "online_relinearise_dense_s.*positive"),
                      (dict(smoothing_passes=0), "smoothing_passes")):
        with pytest.raises(InputError, match=match):
            Ablations(**kw)
    # "auto" resolved once, from the grade's datasheet: consumer MEMS 0.5 % scale factors, tactical 300 ppm
    consumer, tactical = FusionConfig(imu_grade="consumer_mems"), FusionConfig()
    assert consumer.bias_walk_in_manoeuvres == "online" and tactical.bias_walk_in_manoeuvres == "off"
    assert consumer.calibrates_gyro and not tactical.calibrates_gyro
    assert FusionConfig(gyro_calibration="on").calibrates_gyro
    assert FusionConfig().initial_position_sigma_m is None  # the first fix's own error
    meta = FusionConfig().as_metadata()
    assert meta["config.imu_grade"] == "tactical" and meta["config.ablations.use_fixes"] == "True"


def test_start_prior_allows_for_the_earth_curving_away_under_a_wide_position_sigma():
    """The start's position prior is flat in the tangent plane: a truth 400 km along the ground at the
    same height lies 12.7 km below that plane. With 1000 km of horizontal sigma the prior must not call
    that a 60-sigma height error (it held light-air starts 20 km off, NEES 400); with 15 km it stays
    at its 200 m (the barometer's start)."""
    import gtsam

    from starfusion.fusion.factors.start import start_priors
    from starfusion.fusion.preintegration import ImuNoise

    lat, lon, h = 47.3, 8.5, 1000.0
    R, _, _ = _level_camera_at(lat, lon)
    pose = gtsam.Pose3(gtsam.Rot3(R), earth.ecef_from_geodetic(lat, lon, h))
    truth = gtsam.Pose3(gtsam.Rot3(R), earth.ecef_from_geodetic(lat + math.degrees(400e3 / 6_371_000.0), lon, h))
    noise = ImuNoise.from_grade("tactical")
    wide = start_priors(0, pose, np.zeros(3), 1_000_000.0, 100.0, noise, FusionConfig())[0].at(0)
    assert 2.0 * wide.error(_values(truth)) < 1.0
    narrow = start_priors(0, pose, np.zeros(3), 15_000.0, 100.0, noise, FusionConfig())[0].at(0)
    up_600m = gtsam.Pose3(gtsam.Rot3(R), earth.ecef_from_geodetic(lat, lon, h + 600.0))
    assert 2.0 * narrow.error(_values(up_600m)) == pytest.approx((600.0 / 200.0) ** 2, rel=0.05)


def _values(pose):
    import gtsam
    from gtsam.symbol_shorthand import X

    v = gtsam.Values()
    v.insert(X(0), pose)
    return v
