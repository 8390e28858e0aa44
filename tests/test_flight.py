"""Flight truth, IMU synthesis and ECEF strapdown (the Earth model: tests/test_earth.py).

Authorities: finite differences of the truth in an inertial frame (independent
of the IMU and strapdown formulas); the strapdown must give back the truth from
a clean IMU; the grades' datasheet table (docs/sensors.md).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from starfusion import earth
from starfusion.errors import InputError, TimeInputError
from starfusion.sim.flight import PROFILES, make_stationary, make_trajectory
from starfusion.sim.imu import (
    IMU_GRADES,
    NOMINAL_BODY_R_CAM,
    VibrationModel,
    VibrationTone,
    body_R_cam,
    camera_mount,
    ideal_imu,
    imu_grade,
    synthesize_imu,
)
from starfusion.strapdown import (
    NavState,
    integrate_strapdown,
    matrix_from_quat_wxyz,
    quat_wxyz_from_matrix,
    rotation_angle_rad,
    so3_exp,
    so3_log,
)
from starfusion.timeutil import parse_utc_ns

T0_NS = parse_utc_ns("2026-03-20T20:00:00Z")
ARCSEC = math.pi / (180.0 * 3600.0)
G0 = earth.STANDARD_GRAVITY_M_S2


def _rz(angle):
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# --- IMU at rest ----------------------------------------------------------------------


@pytest.mark.parametrize(
    "lat_deg, lon_deg, height_m, euler_deg",
    [
        (0.0, 0.0, 0.0, (0.0, 0.0, 0.0)),
        (48.1, 11.6, 520.0, (2.0, -3.0, 75.0)),
        (-33.9, 151.2, 3000.0, (-10.0, 5.0, 200.0)),
        (78.0, 15.0, 0.0, (0.0, 0.0, 0.0)),
        (-89.5, -60.0, 8000.0, (1.0, 1.0, 10.0)),
    ],
)
def test_still_imu_reads_gravity_and_earth_rate(lat_deg, lon_deg, height_m, euler_deg):
    roll, pitch, yaw = euler_deg
    traj = make_stationary(
        lat_deg, lon_deg, height_m, duration_s=5.0, t0_utc_ns=T0_NS, roll_deg=roll, pitch_deg=pitch, yaw_deg=yaw
    )
    imu = synthesize_imu(traj, 100.0, "ideal", np.random.default_rng(0))
    truth = traj.sample(imu.t_s)
    assert np.max(np.linalg.norm(truth.velocity_ecef_m_s, axis=-1)) < 1e-9
    # Independent authority: Somigliana + height series for |g| (good to ~1e-7 g at these heights).
    f_norm = np.linalg.norm(imu.accel_body_m_s2, axis=-1)
    assert np.max(np.abs(f_norm - earth.normal_gravity_somigliana_m_s2(lat_deg, height_m))) < 1e-6 * G0
    # Direction: opposite to normal gravity at the place (= the ellipsoid normal on the ellipsoid).
    f_ecef = np.einsum("kij,kj->ki", truth.ecef_R_body, imu.accel_body_m_s2)
    g = earth.normal_gravity_ecef_m_s2(truth.position_ecef_m)
    assert np.max(np.linalg.norm(f_ecef + g, axis=-1)) < 1e-9 * G0
    if height_m == 0.0:
        up = earth.ecef_R_enu(lat_deg, lon_deg)[:, 2]
        assert np.max(np.linalg.norm(np.cross(f_ecef / f_norm[:, None], up), axis=-1)) < 1e-9
    # Gyro: Earth rate, (w cos lat, 0, -w sin lat) in NED.
    c_nb = earth.ecef_R_ned(lat_deg, lon_deg).T @ truth.ecef_R_body
    w_ned = np.einsum("kij,kj->ki", c_nb, imu.gyro_body_rad_s)
    om = earth.WGS84_OMEGA_RAD_S
    expect = np.array([om * math.cos(math.radians(lat_deg)), 0.0, -om * math.sin(math.radians(lat_deg))])
    assert np.max(np.abs(w_ned - expect)) < 1e-13
    # Attitude as requested.
    assert np.allclose(truth.roll_deg, roll, atol=1e-9) and np.allclose(truth.pitch_deg, pitch, atol=1e-9)
    assert np.allclose((truth.yaw_deg - yaw + 180.0) % 360.0 - 180.0, 0.0, atol=1e-9)


def test_deflection_of_the_vertical_tilts_the_specific_force():
    xi, eta = 5.0, -7.5  # arcsec
    model = earth.GravityModel(deflection_xi_arcsec=xi, deflection_eta_arcsec=eta)
    for lat_deg, lon_deg in ((47.0, 8.0), (-20.0, 130.0), (0.0, -60.0)):
        traj = make_stationary(lat_deg, lon_deg, 0.0, duration_s=1.0, t0_utc_ns=T0_NS, yaw_deg=30.0)
        truth = traj.sample(np.array([0.0, 0.5]))
        f_plain, _ = ideal_imu(truth)
        f_defl, _ = ideal_imu(truth, model)
        c_en = earth.ecef_R_enu(lat_deg, lon_deg)
        f_enu = np.einsum("ij,kjl,kl->ki", c_en.T, truth.ecef_R_body, f_defl)
        assert np.allclose(np.arctan2(f_enu[:, 1], f_enu[:, 2]) / ARCSEC, xi, atol=1e-5)
        assert np.allclose(np.arctan2(f_enu[:, 0], f_enu[:, 2]) / ARCSEC, eta, atol=1e-5)
        assert np.allclose(np.linalg.norm(f_defl, axis=-1), np.linalg.norm(f_plain, axis=-1), rtol=1e-15)
        # The plumb-line zenith has astronomical latitude geodetic + xi, longitude + eta / cos(lat).
        z = c_en @ (f_enu[0] / np.linalg.norm(f_enu[0]))
        astro_lat = math.degrees(math.atan2(z[2], math.hypot(z[0], z[1])))
        astro_lon = math.degrees(math.atan2(z[1], z[0]))
        # (to second order in the deflection: 1e-3")
        assert (astro_lat - lat_deg) * 3600.0 == pytest.approx(xi, abs=1e-3)
        assert (astro_lon - lon_deg) * 3600.0 * math.cos(math.radians(lat_deg)) == pytest.approx(eta, abs=1e-3)


# --- trajectories ----------------------------------------------------------------------


def test_truth_kinematics_agree_in_an_inertial_frame():
    """Finite differences of the truth in an inertial frame give the ideal IMU (independent derivation)."""
    traj = make_trajectory("fixed_wing", 400.0, 47.0, 8.0, 30.0, seed=5, t0_utc_ns=T0_NS)
    centre = np.linspace(20.0, 380.0, 37)
    om = earth.WGS84_OMEGA_RAD_S

    def stencil(h):
        s = traj.sample((centre[:, None] + np.arange(-2, 3)[None, :] * h).ravel())
        c_ie = np.stack([_rz(om * t) for t in s.t_s])  # inertial frame = ECEF at t = 0
        r_i = np.einsum("kij,kj->ki", c_ie, s.position_ecef_m).reshape(-1, 5, 3)
        return s, c_ie, r_i, (c_ie @ s.ecef_R_body).reshape(-1, 5, 3, 3)

    mid = slice(2, None, 5)
    # Specific force = inertial acceleration - gravitation (4th-order central differences, h = 0.05 s).
    h = 0.05
    s, c_ie, r_i, c_ib = stencil(h)
    acc_i = (-r_i[:, 0] + 16 * r_i[:, 1] - 30 * r_i[:, 2] + 16 * r_i[:, 3] - r_i[:, 4]) / (12 * h * h)
    grav_i = np.einsum("kij,kj->ki", c_ie[mid], earth.normal_gravitation_ecef_m_s2(s.position_ecef_m[mid]))
    f_b_fd = np.einsum("kji,kj->ki", c_ib[:, 2], acc_i - grav_i)
    f_b, _ = ideal_imu(s)
    assert np.max(np.abs(f_b_fd - f_b[mid])) < 2e-5  # m/s^2; FD rounding of 6e6 m positions dominates
    v_fd = (s.position_ecef_m.reshape(-1, 5, 3)[:, 3] - s.position_ecef_m.reshape(-1, 5, 3)[:, 1]) / (2 * h)
    assert np.max(np.abs(v_fd - s.velocity_ecef_m_s[mid])) < 1e-3
    # Inertial angular rate from the attitude alone (Richardson-extrapolated central differences).
    h = 0.01
    s, _, _, c_ib = stencil(h)
    d1 = so3_log(np.swapaxes(c_ib[:, 1], -1, -2) @ c_ib[:, 3]) / (2 * h)
    d2 = so3_log(np.swapaxes(c_ib[:, 0], -1, -2) @ c_ib[:, 4]) / (4 * h)
    w_fd = (4 * d1 - d2) / 3
    assert np.max(np.abs(w_fd - s.omega_ib_body_rad_s[mid])) < 1e-8
    assert np.max(np.abs(s.omega_ib_body_rad_s)) > 0.05  # it does turn


@pytest.mark.parametrize("profile", PROFILES)
def test_profiles_look_like_their_vehicle_class(profile):
    traj = make_trajectory(profile, 3600.0, 47.0, 8.0, 30.0, seed=11, t0_utc_ns=T0_NS, start_height_m=400.0)
    s = traj.sample(np.arange(0.0, 3600.0, 0.5))
    speed = np.linalg.norm(s.velocity_ned_m_s[:, :2], axis=-1)
    agl = s.height_m - 400.0
    f_b, _ = ideal_imu(s)
    if profile == "small_drone":
        cruise = speed[s.t_s > 120.0]
        assert 9.5 < np.median(cruise) < 15.5 and speed.max() < 16.0
        assert 50.0 < np.median(agl[s.t_s > 120.0]) < 155.0 and agl.min() > -0.01
        assert np.max(np.hypot(s.roll_deg, s.pitch_deg)) < 35.0
    elif profile == "fixed_wing":
        assert 49.0 < speed.min() and speed.max() < 71.0
        assert agl[0] == pytest.approx(50.0, abs=1e-6) and 950.0 < agl.max() < 3050.0
        assert 15.0 < np.max(np.abs(s.roll_deg)) < 30.5
        # Coordinated flight: no side force.
        assert np.max(np.abs(f_b[:, 1])) < 0.05
        assert np.all(s.pitch_deg > -15.0) and np.all(s.pitch_deg < 20.0)
    else:
        assert 5.9 < speed.min() and speed.max() < 10.1
        assert np.max(np.abs(agl)) < 2.1
        assert 1.5 < np.max(np.abs(s.roll_deg)) < 7.0 and np.max(np.abs(s.pitch_deg)) < 2.5
    kinds = {seg.kind for seg in traj.segments}
    assert "turn" in kinds or "orbit" in kinds


def test_trajectories_are_deterministic_for_a_seed():
    t = np.linspace(0.0, 300.0, 1001)
    a = make_trajectory("small_drone", 300.0, 10.0, 20.0, 0.0, seed=4, t0_utc_ns=T0_NS).sample(t)
    b = make_trajectory("small_drone", 300.0, 10.0, 20.0, 0.0, seed=4, t0_utc_ns=T0_NS).sample(t)
    c = make_trajectory("small_drone", 300.0, 10.0, 20.0, 0.0, seed=5, t0_utc_ns=T0_NS).sample(t)
    assert np.array_equal(a.position_ecef_m, b.position_ecef_m) and np.array_equal(a.ecef_R_body, b.ecef_R_body)
    assert not np.allclose(a.position_ecef_m, c.position_ecef_m)
    assert a.t_utc_ns[0] == T0_NS and a.t_utc_ns[-1] == T0_NS + 300 * 10**9
    assert a.latitude_deg[0] == pytest.approx(10.0, abs=1e-12) and a.height_m[0] == pytest.approx(0.0, abs=1e-6)


def test_turbulence_adds_gusts_of_the_asked_rms_to_the_calm_flight():
    """Gusts on top of the calm plan: the same segments, accelerations off by the asked RMS per axis.

    Eight sinusoids per axis with amplitudes set for the RMS: over 600 s (20+ periods of the
    slowest) the sample RMS is within 20 % of it. The gusts' displacement stays metres (the
    flight is the calm one), and kinematics stay consistent (velocity's derivative is the
    acceleration, to the 0.1 s spline's accuracy).
    """
    calm = make_trajectory("fixed_wing", 600.0, 47.0, 8.0, 30.0, seed=3, t0_utc_ns=T0_NS)
    gusty = make_trajectory("fixed_wing", 600.0, 47.0, 8.0, 30.0, seed=3, t0_utc_ns=T0_NS, turbulence_m_s2=0.05)
    assert calm.segments == gusty.segments
    t = np.arange(0.0, 600.0, 0.1)
    a, b = calm.sample(t), gusty.sample(t)
    da = b.acceleration_ecef_m_s2 - a.acceleration_ecef_m_s2
    assert np.sqrt(np.mean(np.sum(da**2, axis=1)) / 3) == pytest.approx(0.05, rel=0.2)
    assert np.max(np.linalg.norm(b.position_ecef_m - a.position_ecef_m, axis=1)) < 30.0
    fd = (b.velocity_ecef_m_s[2:] - b.velocity_ecef_m_s[:-2]) / 0.2
    assert np.max(np.abs(fd - b.acceleration_ecef_m_s2[1:-1])) < 0.01
    same = make_trajectory("fixed_wing", 600.0, 47.0, 8.0, 30.0, seed=3, t0_utc_ns=T0_NS, turbulence_m_s2=0.0)
    assert np.array_equal(same.sample(t).position_ecef_m, a.position_ecef_m)
    with pytest.raises(InputError, match="turbulence_m_s2=-1.0 is outside"):
        make_trajectory("fixed_wing", 60.0, 47.0, 8.0, 0.0, seed=1, t0_utc_ns=T0_NS, turbulence_m_s2=-1.0)


# --- strapdown ----------------------------------------------------------------------------


def test_so3_helpers():
    rng = np.random.default_rng(3)
    v = rng.normal(size=(1000, 3)) * np.array([[1.0]] * 500 + [[1e-7]] * 500)
    v[0] = [math.pi - 1e-9, 0, 0]
    rot = so3_exp(v)
    assert np.allclose(np.swapaxes(rot, -1, -2) @ rot, np.eye(3), atol=1e-14)
    back = so3_log(rot)
    wrap = np.linalg.norm(v, axis=-1) < math.pi
    assert np.allclose(back[wrap], v[wrap], atol=1e-12, rtol=1e-9)
    assert np.allclose(matrix_from_quat_wxyz(quat_wxyz_from_matrix(rot)), rot, atol=1e-14)
    assert rotation_angle_rad(rot[1], rot[1] @ so3_exp([0.0, 2e-9, 0.0])) == pytest.approx(2e-9, rel=1e-6)


def _strapdown_errors(traj, rate_hz, t=None):
    if t is None:
        t = np.arange(0, int(traj.duration_s * rate_hz) + 1) / rate_hz
    s = traj.sample(t)
    f, w = ideal_imu(s)
    nav = integrate_strapdown(t, f, w, s.nav_state(0))
    dp = np.linalg.norm(nav.position_ecef_m - s.position_ecef_m, axis=-1)
    dv = np.linalg.norm(nav.velocity_ecef_m_s - s.velocity_ecef_m_s, axis=-1)
    da = rotation_angle_rad(nav.ecef_R_body, s.ecef_R_body) / ARCSEC
    return s, dp, dv, da


def test_strapdown_reproduces_ten_minutes_of_manoeuvring_fixed_wing():
    traj = make_trajectory("fixed_wing", 600.0, 47.0, 8.0, 30.0, seed=3, t0_utc_ns=T0_NS)
    s, dp, dv, da = _strapdown_errors(traj, 100.0)
    # The flight does manoeuvre: banked turns, a climb, heading changes.
    assert np.max(np.abs(s.roll_deg)) > 15.0
    assert s.height_m.max() - s.height_m[0] > 300.0
    assert np.ptp(np.unwrap(np.radians(s.yaw_deg))) > math.radians(90.0)
    assert dp.max() < 1.0  # requirement: 1 m over 10 min
    assert da.max() < 1.0  # requirement: ~1 arcsec
    # What the 4th-order scheme actually achieves (regression guard).
    assert dp.max() < 0.01 and da.max() < 0.01


@pytest.mark.parametrize("profile", ["small_drone", "ship"])
def test_strapdown_reproduces_other_profiles(profile):
    traj = make_trajectory(profile, 300.0, -35.0, 150.0, 200.0, seed=8, t0_utc_ns=T0_NS)
    _, dp, _, da = _strapdown_errors(traj, 100.0)
    assert dp.max() < 0.01 and da.max() < 0.01


def test_strapdown_with_jittered_timestamps():
    traj = make_trajectory("fixed_wing", 120.0, 60.0, -150.0, 90.0, seed=2, t0_utc_ns=T0_NS)
    rng = np.random.default_rng(1)
    t = np.arange(0, 12001) / 100.0
    t[1:-1] += rng.uniform(-0.002, 0.002, t.size - 2)
    _, dp, _, da = _strapdown_errors(traj, 100.0, t)
    assert dp.max() < 0.01 and da.max() < 0.01


def test_strapdown_keeps_a_still_imu_still():
    traj = make_stationary(45.0, 7.0, 300.0, duration_s=600.0, t0_utc_ns=T0_NS, yaw_deg=40.0)
    _, dp, dv, da = _strapdown_errors(traj, 100.0)
    assert dp.max() < 1e-3 and dv.max() < 1e-5 and da.max() < 1e-3


def test_strapdown_refuses_bad_input():
    state = NavState(0.0, earth.ecef_from_geodetic(0.0, 0.0, 0.0), np.zeros(3), np.eye(3))
    with pytest.raises(InputError, match="strictly increasing"):
        integrate_strapdown([0.0, 0.0, 1.0], np.zeros((3, 3)), np.zeros((3, 3)), state)
    with pytest.raises(InputError, match=r"\(n, 3\)"):
        integrate_strapdown([0.0, 1.0], np.zeros((2, 2)), np.zeros((2, 3)), state)
    with pytest.raises(InputError, match="NaN"):
        integrate_strapdown([0.0, 1.0], np.full((2, 3), np.nan), np.zeros((2, 3)), state)
    with pytest.raises(InputError, match="rotation"):
        NavState(0.0, np.zeros(3), np.zeros(3), 2 * np.eye(3))


# --- IMU errors ------------------------------------------------------------------------------


def test_grades_are_the_design_table():
    c, t, n = IMU_GRADES["consumer_mems"], IMU_GRADES["tactical"], IMU_GRADES["navigation"]
    assert (c.accel_noise_ug_rt_hz, t.accel_noise_ug_rt_hz, n.accel_noise_ug_rt_hz) == (100.0, 40.0, 10.0)
    assert (c.accel_bias_instability_ug, t.accel_bias_instability_ug, n.accel_bias_instability_ug) == (50.0, 20.0, 5.0)
    assert (c.accel_turn_on_bias_mg, t.accel_turn_on_bias_mg, n.accel_turn_on_bias_mg) == (10.0, 1.0, 0.025)
    assert (c.accel_scale_factor_ppm, t.accel_scale_factor_ppm, n.accel_scale_factor_ppm) == (5000.0, 300.0, 50.0)
    assert c.gyro_noise_rad_s_rt_hz == pytest.approx(math.radians(0.007))  # 0.007 deg/s/rtHz
    assert t.gyro_noise_rad_s_rt_hz == pytest.approx(math.radians(0.15) / 60.0)  # 0.15 deg/rt(h)
    assert n.gyro_noise_rad_s_rt_hz == pytest.approx(math.radians(0.002) / 60.0)
    assert (c.gyro_bias_instability_deg_h, t.gyro_bias_instability_deg_h, n.gyro_bias_instability_deg_h) == (5.0, 0.5, 0.003)
    assert c.gyro_turn_on_bias_rad_s == pytest.approx(math.radians(0.5))  # 0.5 deg/s
    assert (t.gyro_turn_on_bias_deg_h, n.gyro_turn_on_bias_deg_h) == (10.0, 0.01)
    assert c.accel_turn_on_bias_m_s2 == pytest.approx(0.01 * G0)
    assert all(g.axis_misalignment_deg == 0.05 for g in (c, t, n))


@pytest.mark.parametrize("grade_name", list(IMU_GRADES))
def test_white_noise_matches_the_density(grade_name):
    grade = IMU_GRADES[grade_name]
    rate = 200.0
    traj = make_stationary(30.0, 0.0, duration_s=120.0, t0_utc_ns=T0_NS)
    imu = synthesize_imu(traj, rate, grade, np.random.default_rng(12))
    e = imu.errors
    k_acc = (np.eye(3) + np.diag(e.accel_scale_factor)) @ (np.eye(3) + e.accel_misalignment)
    k_gyr = (np.eye(3) + np.diag(e.gyro_scale_factor)) @ (np.eye(3) + e.gyro_misalignment)
    n_acc = imu.accel_body_m_s2 - imu.accel_true_body_m_s2 @ k_acc.T - imu.accel_bias_body_m_s2
    n_gyr = imu.gyro_body_rad_s - imu.gyro_true_body_rad_s @ k_gyr.T - imu.gyro_bias_body_rad_s
    assert np.allclose(np.std(n_acc, axis=0), grade.accel_noise_m_s2_rt_hz * math.sqrt(rate), rtol=0.03)
    assert np.allclose(np.std(n_gyr, axis=0), grade.gyro_noise_rad_s_rt_hz * math.sqrt(rate), rtol=0.03)
    for x in (n_acc, n_gyr):  # white: no lag-1 correlation
        x = x - x.mean(axis=0)
        rho = np.sum(x[1:] * x[:-1], axis=0) / np.sum(x * x, axis=0)
        assert np.all(np.abs(rho) < 0.03)
    # Angle random walk: the integrated gyro noise grows as density x sqrt(t).
    walk = np.cumsum(n_gyr, axis=0)[-1] / rate
    assert np.all(np.abs(walk) < 5.0 * grade.gyro_noise_rad_s_rt_hz * math.sqrt(120.0))


def test_biases_turn_on_constant_and_instability_sized_by_the_grade():
    grade = IMU_GRADES["consumer_mems"]
    traj = make_stationary(10.0, 10.0, duration_s=60.0, t0_utc_ns=T0_NS)
    turn_on, first, drift, sf = [], [], [], []
    for seed in range(150):
        imu = synthesize_imu(traj, 10.0, grade, np.random.default_rng(seed))
        turn_on.append(imu.errors.accel_turn_on_bias_m_s2)
        first.append(imu.accel_bias_body_m_s2[0] - imu.errors.accel_turn_on_bias_m_s2)
        drift.append(imu.gyro_bias_body_rad_s[-1] - imu.gyro_bias_body_rad_s[0])
        sf.append(imu.errors.accel_scale_factor)
    turn_on, first, drift, sf = (np.array(x).ravel() for x in (turn_on, first, drift, sf))
    assert np.std(turn_on) == pytest.approx(grade.accel_turn_on_bias_m_s2, rel=0.12)
    assert np.std(sf) == pytest.approx(grade.accel_scale_factor_ppm * 1e-6, rel=0.12)
    # Gauss-Markov: stationary sigma = bias instability; over a lag L, var = 2 sigma^2 (1 - exp(-L / tau)).
    assert np.std(first) == pytest.approx(grade.accel_bias_instability_m_s2, rel=0.12)
    lag_sigma = grade.gyro_bias_instability_rad_s * math.sqrt(2 * (1 - math.exp(-60.0 / grade.bias_correlation_time_s)))
    assert np.std(drift) == pytest.approx(lag_sigma, rel=0.12)
    # Within one run the turn-on part is one constant; the rest is the slow Gauss-Markov drift.
    imu = synthesize_imu(traj, 10.0, grade, np.random.default_rng(3))
    gm = imu.accel_bias_body_m_s2 - imu.errors.accel_turn_on_bias_m_s2
    step_sigma = grade.accel_bias_instability_m_s2 * math.sqrt(2 * 0.1 / grade.bias_correlation_time_s)
    assert np.max(np.abs(np.diff(gm, axis=0))) < 5 * step_sigma
    assert np.max(np.abs(gm)) < 5 * grade.accel_bias_instability_m_s2


def test_gauss_markov_over_a_long_run():
    grade = IMU_GRADES["tactical"]
    traj = make_stationary(0.0, 0.0, duration_s=12 * 3600.0, t0_utc_ns=T0_NS)
    imu = synthesize_imu(traj, 1.0, grade, np.random.default_rng(9))
    gm = imu.gyro_bias_body_rad_s - imu.errors.gyro_turn_on_bias_rad_s
    # 72 correlation times: the sample sigma is within ~20 % of the truth.
    assert np.std(gm) == pytest.approx(grade.gyro_bias_instability_rad_s, rel=0.2)
    x = gm - gm.mean(axis=0)
    lag = int(grade.bias_correlation_time_s)
    rho = np.sum(x[lag:] * x[:-lag]) / np.sum(x * x)
    assert rho == pytest.approx(math.exp(-1.0), abs=0.12)


def test_imu_is_deterministic_for_a_seed():
    traj = make_trajectory("ship", 120.0, 40.0, 5.0, 10.0, seed=1, t0_utc_ns=T0_NS)
    a = synthesize_imu(traj, 50.0, "tactical", np.random.default_rng(42))
    b = synthesize_imu(traj, 50.0, "tactical", np.random.default_rng(42))
    c = synthesize_imu(traj, 50.0, "tactical", np.random.default_rng(43))
    assert np.array_equal(a.accel_body_m_s2, b.accel_body_m_s2) and np.array_equal(a.gyro_body_rad_s, b.gyro_body_rad_s)
    assert not np.array_equal(a.accel_body_m_s2, c.accel_body_m_s2)
    assert a.t_s.size == 6001 and a.t_s[-1] == 120.0
    assert a.t_utc_ns[-1] - a.t_utc_ns[0] == 120 * 10**9


def test_misalignment_and_scale_factor_are_applied():
    traj = make_stationary(0.0, 0.0, duration_s=1.0, t0_utc_ns=T0_NS, pitch_deg=30.0)
    imu = synthesize_imu(traj, 10.0, "consumer_mems", np.random.default_rng(5))
    e = imu.errors
    assert np.all(np.diag(e.accel_misalignment) == 0.0) and np.all(np.diag(e.gyro_misalignment) == 0.0)
    off = e.accel_misalignment[~np.eye(3, dtype=bool)]
    assert np.max(np.abs(off)) < 4 * math.radians(0.05) and np.max(np.abs(off)) > 0.0
    assert not np.allclose(e.accel_misalignment, e.gyro_misalignment)


def test_vibration_tone_and_band():
    traj = make_stationary(0.0, 0.0, duration_s=20.0, t0_utc_ns=T0_NS)
    vib = VibrationModel(
        tones=(VibrationTone(35.0, accel_amplitude_m_s2=(0.5, 0.0, 1.0), gyro_amplitude_rad_s=(0.0, 0.01, 0.0)),),
        band_low_hz=10.0, band_high_hz=40.0, accel_band_rms_m_s2=0.2, gyro_band_rms_rad_s=0.0,
    )
    quiet = synthesize_imu(traj, 100.0, "ideal", np.random.default_rng(1))
    loud = synthesize_imu(traj, 100.0, "ideal", np.random.default_rng(1), vibration=vib)
    da = loud.accel_body_m_s2 - quiet.accel_body_m_s2
    dg = loud.gyro_body_rad_s - quiet.gyro_body_rad_s
    spec = np.abs(np.fft.rfft(dg[:-1, 1])) * 2 / (dg.shape[0] - 1)
    freq = np.fft.rfftfreq(dg.shape[0] - 1, 0.01)
    assert freq[np.argmax(spec)] == pytest.approx(35.0) and spec.max() == pytest.approx(0.01, rel=1e-6)
    assert np.std(da[:, 1]) == pytest.approx(0.2, rel=1e-6)  # band only on y
    assert np.std(da[:, 2]) == pytest.approx(math.sqrt(0.5 + 0.04), rel=0.02)
    with pytest.raises(InputError, match="Nyquist"):
        synthesize_imu(traj, 50.0, "ideal", np.random.default_rng(1), vibration=vib)


def test_camera_mount_looks_up():
    # Level, heading north: image right = east, image down = north, boresight up (enu_R_cam = I).
    traj = make_stationary(48.0, 11.0, duration_s=1.0, t0_utc_ns=T0_NS)
    s = traj.sample(np.array([0.0]))
    enu_R_cam = earth.ecef_R_enu(48.0, 11.0).T @ s.ecef_R_body[0] @ NOMINAL_BODY_R_CAM
    assert np.allclose(enu_R_cam, np.eye(3), atol=1e-12)
    assert np.allclose(NOMINAL_BODY_R_CAM @ [0, 0, 1], [0, 0, -1])
    mis = np.array([camera_mount(np.random.default_rng(s)).misalignment_cam_deg for s in range(300)])
    assert np.std(mis) == pytest.approx(0.1, rel=0.1)
    m = camera_mount(np.random.default_rng(2))
    assert np.allclose(m.body_R_cam, body_R_cam(m.misalignment_cam_deg), atol=1e-15)
    assert rotation_angle_rad(m.body_R_cam, NOMINAL_BODY_R_CAM) == pytest.approx(np.linalg.norm(m.misalignment_cam_rad))
    assert np.array_equal(camera_mount().body_R_cam, NOMINAL_BODY_R_CAM)


# --- refusals -------------------------------------------------------------------------------


def test_bad_input_is_refused_with_a_reason():
    traj = make_stationary(0.0, 0.0, duration_s=10.0, t0_utc_ns=T0_NS)
    rng = np.random.default_rng(0)
    with pytest.raises(InputError, match="unknown.*consumer_mems"):
        synthesize_imu(traj, 100.0, "automotive", rng)
    with pytest.raises(InputError, match="unknown"):
        imu_grade("Tactical")
    with pytest.raises(InputError, match="positive"):
        make_trajectory("fixed_wing", -5.0, 47.0, 8.0, 0.0, seed=1, t0_utc_ns=T0_NS)
    with pytest.raises(InputError, match="start_lat_deg.*not finite"):
        make_trajectory("fixed_wing", 60.0, float("nan"), 8.0, 0.0, seed=1, t0_utc_ns=T0_NS)
    with pytest.raises(InputError, match="latitude_deg.*not finite"):
        make_stationary(float("nan"), 0.0, duration_s=1.0, t0_utc_ns=T0_NS)
    with pytest.raises(InputError, match="profile 'glider' is unknown"):
        make_trajectory("glider", 60.0, 47.0, 8.0, 0.0, seed=1, t0_utc_ns=T0_NS)
    with pytest.raises(InputError, match="outside"):
        make_trajectory("ship", 60.0, 85.0, 8.0, 0.0, seed=1, t0_utc_ns=T0_NS)
    with pytest.raises(TimeInputError, match="integer ns"):
        make_trajectory("ship", 60.0, 45.0, 8.0, 0.0, seed=1, t0_utc_ns=1.7e18)
    with pytest.raises(InputError, match="seed"):
        make_trajectory("ship", 60.0, 45.0, 8.0, 0.0, seed=-1, t0_utc_ns=T0_NS)
    with pytest.raises(InputError, match="covers"):
        traj.sample([0.0, 11.0])
    with pytest.raises(InputError, match="rate_hz"):
        synthesize_imu(traj, 0.0, "tactical", rng)
    with pytest.raises(InputError, match="duration_s"):
        synthesize_imu(traj, 10.0, "tactical", rng, duration_s=20.0)
    with pytest.raises(InputError, match="Generator"):
        synthesize_imu(traj, 10.0, "tactical", 3)
    with pytest.raises(InputError, match="deflection_xi_arcsec"):
        earth.GravityModel(deflection_xi_arcsec=float("nan"))
    with pytest.raises(InputError, match="latitude"):
        earth.ecef_from_geodetic(91.0, 0.0, 0.0)
