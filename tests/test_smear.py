"""Stars smeared into trails: geometry, detection at mid-exposure, the fix in a turn, wrong rates refused."""

import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from starfusion.errors import InputError
from starfusion.fix import FixOptions, zenith_fix
from starfusion.sim import SkyScene, enu_R_cam_from, render_frame
from starfusion.sim.simulate import camera_for
from starfusion.timeutil import parse_utc_ns
from starfusion.smear import MIN_TRAIL_PX, CameraMotion, detect_trails, refit_short_trails, trail_nodes_px

CAMERA, SENSOR = camera_for(2)
T_NS = parse_utc_ns("2025-02-01T03:00:00Z")
EXACT_STAMP = FixOptions(time_sigma_s=0.0)  # the renderer's stamp is exact: no clock error turns the vertical
CHI2_2DOF_999 = 13.8  # 99.9 % point of chi-square with 2 degrees of freedom


def _render(rate_deg_s: float, axis, *, seed=1, path=None, tilt_deg=8.0):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    scene = SkyScene(t_utc_ns=T_NS, latitude_deg=35.0, longitude_deg=-106.0,
                     enu_R_cam=enu_R_cam_from(tilt_deg, 40.0, 10.0),
                     angular_velocity_cam_rad_s=axis * math.radians(rate_deg_s), rotation_path_cam_rad=path)
    return render_frame(scene, CAMERA, SENSOR, np.random.default_rng(seed))


def _gyro_rate(frame, rate_cam):
    """What a gyro reads: the camera's rate relative to the ground plus the Earth's."""
    from starfusion.earth import WGS84_OMEGA_RAD_S

    lat = math.radians(frame.scene.latitude_deg)
    return rate_cam + frame.scene.enu_R_cam.T @ (WGS84_OMEGA_RAD_S * np.array([0.0, math.cos(lat), math.sin(lat)]))


@pytest.fixture(scope="module")
def smeared():
    """A 2x2-binned frame turning at 3 deg/s (trails ~90 px) and the rate a gyro would give."""
    axis = np.array([0.3, 1.0, 0.1])
    frame = _render(3.0, axis)
    rate = _gyro_rate(frame, axis / np.linalg.norm(axis) * math.radians(3.0))
    return frame, CameraMotion(rate, 0.5)


def _nees(xy, cov, frame):
    tree = cKDTree(np.column_stack((frame.x_px, frame.y_px)))
    d, j = tree.query(xy)
    near = d < 3.0
    e = xy[near] - np.column_stack((frame.x_px, frame.y_px))[j[near]]
    return np.einsum("ni,nij,nj->n", e, np.linalg.inv(cov[near]), e), e


def test_motion_is_validated():
    with pytest.raises(InputError, match="rate_cam_rad_s"):
        CameraMotion([1.0, 2.0], 0.5)
    with pytest.raises(InputError, match="exposure"):
        CameraMotion([0.0, 0.0, 0.1], 0.0)
    with pytest.raises(InputError, match="at most"):
        CameraMotion([20.0, 0.0, 0.0], 0.5)
    with pytest.raises(InputError, match="accel_cam_rad_s2"):
        CameraMotion([0.0, 0.0, 0.1], 0.5, accel_cam_rad_s2=[np.nan, 0, 0])


def test_trail_of_a_star_at_the_centre_is_the_rotation_times_the_focal_length():
    # rotation about the camera's y axis by w: a star on the boresight moves along -x by f tan(w t)
    w = math.radians(2.0)
    m = CameraMotion([0.0, w, 0.0], 0.5)
    nodes = trail_nodes_px(CAMERA, np.array([[CAMERA.cx_px, CAMERA.cy_px]]), m)[0]
    assert nodes[len(nodes) // 2] == pytest.approx([CAMERA.cx_px, CAMERA.cy_px])
    d = nodes[-1] - nodes[0]
    assert d[0] == pytest.approx(-2.0 * CAMERA.fx_px * math.tan(w * 0.25), rel=1e-9)
    assert abs(d[1]) < 1e-9
    # the same curve traversed the other way round
    back = trail_nodes_px(CAMERA, np.array([[CAMERA.cx_px, CAMERA.cy_px]]), CameraMotion([0.0, -w, 0.0], 0.5))[0]
    assert np.allclose(back[::-1], nodes, atol=1e-9)


def test_rotation_with_a_changing_rate_matches_integrating_it():
    # Magnus expansion to third order against a fine integration of dR/dt = R [w(t)]x
    from starfusion.strapdown import so3_exp

    w, a = np.radians([3.0, -5.0, 8.0]), np.radians([20.0, 10.0, -15.0])
    R, dt, t = np.eye(3), 1e-4, 0.0
    for _ in range(2500):
        R = R @ so3_exp((w + a * (t + dt / 2)) * dt)
        t += dt
    Rm = CameraMotion(w, 0.5, a).rotations(np.array([0.25]))[0]
    assert np.degrees(np.arccos(np.clip((np.trace(Rm.T @ R) - 1) / 2, -1, 1))) * 3600 < 0.1


def test_trails_are_measured_at_mid_exposure_with_their_covariance(smeared):
    frame, motion = smeared
    assert motion.trail_length_px(CAMERA) > 50
    stars = detect_trails(frame.image, CAMERA, motion, saturation_adu=65535)
    assert len(stars) >= 25
    nees, e = _nees(stars.xy_px, stars.cov_px2, frame)
    assert len(nees) >= 0.9 * len(stars)
    # honest per-star covariance (up to blends with fainter trails): few beyond the 99.9 % point
    assert np.mean(nees > CHI2_2DOF_999) < 0.1
    # the covariance is long along the trail: along-track sigma several times the across-track one
    ev = np.linalg.eigvalsh(stars.cov_px2)
    assert np.median(np.sqrt(ev[:, 1] / ev[:, 0])) > 3.0


def test_smeared_frame_fixed_with_the_rate_and_refused_without(smeared):
    frame, motion = smeared
    up = frame.up_cam
    without = zenith_fix(frame.image, T_NS, CAMERA, up_cam=up, options=EXACT_STAMP)
    assert not without.ok  # the point-source detector sees no stars in 90 px trails
    fix = zenith_fix(frame.image, T_NS, CAMERA, up_cam=up, motion=motion, options=EXACT_STAMP)
    assert fix.ok, fix.reason
    from starfusion.earth import north_east_error_m

    n, e = north_east_error_m(35.0, -106.0, fix.latitude_deg, fix.longitude_deg)
    d = np.array([float(n), float(e)])
    assert d @ np.linalg.solve(fix.covariance_ne_m2, d) < CHI2_2DOF_999
    assert np.hypot(*d) < 500.0
    # a constant rotation traces the same trails either way round, so the trails do not tell the sign;
    # the rolling shutter does (its rows move the other way): refused, never confidently wrong
    flipped = zenith_fix(frame.image, T_NS, CAMERA, up_cam=up, motion=CameraMotion(-motion.rate_cam_rad_s, 0.5),
                         options=EXACT_STAMP)
    if flipped.ok:
        n2, e2 = north_east_error_m(35.0, -106.0, flipped.latitude_deg, flipped.longitude_deg)
        d2 = np.array([float(n2), float(e2)])
        assert d2 @ np.linalg.solve(flipped.covariance_ne_m2, d2) < CHI2_2DOF_999
    # with a global shutter the sign does not matter
    from dataclasses import replace

    glob = replace(CAMERA, line_time_s=0.0)
    frame_g = render_frame(frame.scene, glob, SENSOR, np.random.default_rng(1))
    a = zenith_fix(frame_g.image, T_NS, glob, up_cam=up, motion=motion, options=EXACT_STAMP)
    b = zenith_fix(frame_g.image, T_NS, glob, up_cam=up, motion=CameraMotion(-motion.rate_cam_rad_s, 0.5), options=EXACT_STAMP)
    assert a.ok and b.ok, (a.reason, b.reason)
    n2, e2 = north_east_error_m(a.latitude_deg, a.longitude_deg, b.latitude_deg, b.longitude_deg)
    assert math.hypot(float(n2), float(e2)) < 0.5 * math.sqrt(np.trace(a.covariance_ne_m2))


@pytest.mark.parametrize("factor", [2.0, 0.5])
def test_a_wrong_rate_is_refused_not_guessed(smeared, factor):
    frame, motion = smeared
    fix = zenith_fix(frame.image, T_NS, CAMERA, up_cam=frame.up_cam, motion=CameraMotion(factor * motion.rate_cam_rad_s, 0.5),
                     options=EXACT_STAMP)
    assert not fix.ok


def test_a_rate_under_the_true_one_is_caught_by_the_light_beyond_the_trails_ends(smeared):
    # half the rate predicts trails half as long: pieces of the real ones fit as trails of that length,
    # which the length fit (it sees no end in its window) cannot tell; the light beyond the ends does
    from starfusion.smear import MotionMismatch

    frame, motion = smeared
    with pytest.raises(MotionMismatch, match="beyond the ends"):
        detect_trails(frame.image, CAMERA, CameraMotion(0.5 * motion.rate_cam_rad_s, 0.5), saturation_adu=65535)
    assert len(detect_trails(frame.image, CAMERA, motion, saturation_adu=65535)) >= 25


def test_half_or_twice_the_rate_of_short_trails_is_refused():
    # 0.75 deg/s: 22 px trails; half the rate predicts 11 px, which the trail detector finds too few of
    # and the point-source path would fit as pieces of the real ones (5.9 km off, measured)
    from starfusion.fix import measure_stars
    from starfusion.imageio import as_image

    axis = np.array([1.0, 0.4, 0.0])
    frame = _render(0.75, axis, seed=11)
    rate = _gyro_rate(frame, axis / np.linalg.norm(axis) * math.radians(0.75))
    half = measure_stars(as_image(frame.image), CAMERA, CameraMotion(0.5 * rate, 0.5), EXACT_STAMP)
    assert "beyond the ends" in half.reason
    right = measure_stars(as_image(frame.image), CAMERA, CameraMotion(rate, 0.5), EXACT_STAMP)
    assert right.reason == "" and right.motion is not None
    # twice the rate: the trails disagree, and the frame is not tried as still (its stars are smeared)
    double = measure_stars(as_image(frame.image), CAMERA, CameraMotion(2.0 * rate, 0.5), EXACT_STAMP)
    assert "smeared" in double.reason
    from starfusion.detect import detect_stars
    from starfusion.image_rate import smear_length_px

    assert 15.0 < smear_length_px(frame.image, detect_stars(frame.image, saturation_adu=65535)) < 30.0  # 22 px trails
    still = _render(0.0, axis, seed=11)
    assert smear_length_px(still.image, detect_stars(still.image, saturation_adu=65535)) < 6.0


def test_short_trails_refitted_along_their_bent_path():
    # a rate that changes during the exposure bends the path: the point-source centroid finds its
    # core, tens of arcseconds from mid-exposure; the refit along the predicted path does not
    from starfusion.detect import detect_stars
    from starfusion.sim.simulate import _rotvec_of

    w, a = np.radians([0.02, 0.05, 0.0]), np.radians([0.5, 1.0, -0.2])
    motion = CameraMotion(w, 0.5, a)
    taus = np.linspace(-0.25, 0.25, 17)
    path = _rotvec_of(motion.rotations(taus))
    path[8] = 0.0
    frame = _render(0.0, [1.0, 0.0, 0.0], path=path, tilt_deg=0.0)
    assert motion.trail_length_px(CAMERA) < MIN_TRAIL_PX
    raw = detect_stars(frame.image, saturation_adu=65535)
    refit = refit_short_trails(frame.image, raw, CAMERA, motion, saturation_adu=65535)
    _, e_raw = _nees(raw.xy_px, raw.position_cov_px2(), frame)
    _, e_fit = _nees(refit.xy_px, refit.cov_px2, frame)
    assert np.linalg.norm(e_raw.mean(axis=0)) > 0.3  # px: the bend's pull on the core
    assert np.linalg.norm(e_fit.mean(axis=0)) < 0.1


def test_rotation_path_is_validated():
    with pytest.raises(InputError, match="rotation_path_cam_rad"):
        SkyScene(t_utc_ns=T_NS, latitude_deg=0.0, longitude_deg=0.0, rotation_path_cam_rad=np.zeros((4, 3)))
    with pytest.raises(InputError, match="middle row zero"):
        SkyScene(t_utc_ns=T_NS, latitude_deg=0.0, longitude_deg=0.0, rotation_path_cam_rad=np.ones((3, 3)) * 1e-3)


def test_anisotropic_star_covariance_in_the_refit_equals_the_round_one_when_round():
    from starfusion.solvers.refit import fit_matched_stars, pixels_to_rays

    rng = np.random.default_rng(3)
    xy = rng.uniform([100, 100], [1400, 900], size=(40, 2))
    dirs = pixels_to_rays(CAMERA, xy + rng.normal(0, 0.1, xy.shape))
    sig = rng.uniform(0.05, 0.3, len(xy))
    a = fit_matched_stars(xy, sig, dirs, CAMERA, np.eye(3))
    b = fit_matched_stars(xy, sig[:, None, None] ** 2 * np.eye(2), dirs, CAMERA, np.eye(3))
    assert np.allclose(a.cov, b.cov, rtol=1e-6, atol=0)
    assert np.allclose(a.ref_R_cam, b.ref_R_cam, atol=1e-12)


def _write_png(tmp_path, frame, name="smeared.png"):
    import cv2

    path = tmp_path / name
    cv2.imwrite(str(path), frame.image)
    return path


def test_cli_fix_with_the_rate(smeared, tmp_path, capsys):
    import json

    from starfusion.cli import main
    from starfusion.timeutil import format_utc_ns

    frame, motion = smeared
    png = _write_png(tmp_path, frame)
    rate = ",".join(f"{v:.9f}" for v in np.degrees(motion.rate_cam_rad_s))
    up = ",".join(f"{v:.12f}" for v in frame.up_cam)
    common = [str(png), "--time", format_utc_ns(T_NS), "--focal-px", repr(CAMERA.fx_px), f"--up={up}", "--json"]
    assert main(["fix", *common]) == 1  # refused: no stars as points
    capsys.readouterr()
    assert main(["fix", *common, f"--rate-deg-s={rate}", "--exposure-s", "0.5"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["status"] == "ok" and out["stars_matched"] >= 10
    # the manifest takes the rate per row
    csv = tmp_path / "frames.csv"
    row = [float(CAMERA.fx_px), *map(float, frame.up_cam), *map(float, np.degrees(motion.rate_cam_rad_s)), 0.5]
    csv.write_text("image,utc,focal_px,up_x,up_y,up_z,rate_x_deg_s,rate_y_deg_s,rate_z_deg_s,exposure_s\n"
                   + ",".join([png.name, format_utc_ns(T_NS), *map(repr, row)]) + "\n")
    assert main(["fix", "--manifest", str(csv)]) == 0
    assert json.loads(capsys.readouterr().out)["status"] == "ok"


@pytest.mark.parametrize("extra, message", [
    (["--rate-deg-s", "1,2,3"], "--exposure-s"),
    (["--exposure-s", "-1"], "--exposure-s"),
    (["--rate-deg-s", "1,2", "--exposure-s", "0.5"], "--rate-deg-s"),
    (["--rate-deg-s", "1,2,3", "--exposure-s", "-1"], "exposure"),
])
def test_cli_fix_rate_needs_its_exposure(smeared, tmp_path, capsys, extra, message):
    from starfusion.cli import main
    from starfusion.timeutil import format_utc_ns

    png = _write_png(tmp_path, smeared[0])
    assert main(["fix", str(png), "--time", format_utc_ns(T_NS), "--focal-px", "3300", *extra]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and message in err


def _gyro_log(rate_fn, *, sigma_rad_s, seed=3, rate_hz=100.0):
    """A log-shaped object with a gyro sampling ``rate_fn(t)`` (camera = body axes) plus white noise."""
    from types import SimpleNamespace

    t = np.arange(0.0, 4.0, 1.0 / rate_hz)
    w = np.array([rate_fn(x) for x in t]) + np.random.default_rng(seed).normal(0.0, sigma_rad_s, (t.size, 3))
    imu = SimpleNamespace(t_ns=(t * 1e9).astype(np.int64), gyro_body_rad_s=w)
    return SimpleNamespace(imu=imu, imu_body=imu), SimpleNamespace(t_ns=int(2.0e9), exposure_s=0.5)


def test_gyro_motion_sigmas_and_the_misfit_of_a_roll_in():
    from starfusion.logfix import camera_motion

    sigma = math.radians(0.025)  # a tactical gyro's white noise per 100 Hz sample
    alpha = math.radians(0.1)  # a gust's change of rate, rad/s^2
    from starfusion.strapdown import so3_log

    estimates, offsets = [], []
    tau = np.linspace(-0.25, 0.25, 201)
    for seed in range(40):
        log, frame = _gyro_log(lambda t: np.array([0.01, alpha * (t - 2.0), 0.0]), sigma_rad_s=sigma, seed=seed)
        m = camera_motion(log, frame, np.eye(3))
        assert m.smooth_fits and m.smooth() is not m
        estimates.append(m.accel_cam_rad_s2[1])
        # the light's mean offset from mid-exposure along the smooth path (what a short trail's fit uses)
        offsets.append(so3_log(m.smooth().rotations(tau)).mean(axis=0)[1])
    # the stated sigmas are what the estimates scatter by (40 draws: within 30 %), about the truth
    assert np.std(estimates) == pytest.approx(m.accel_sigma_rad_s2, rel=0.3)
    assert abs(np.mean(estimates) - alpha) < 4 * m.accel_sigma_rad_s2 / math.sqrt(40)
    assert np.std(offsets) == pytest.approx(m.smooth_offset_sigma_rad, rel=0.3)
    assert abs(np.mean(offsets) - alpha * 0.25 / 24) < 4 * m.smooth_offset_sigma_rad / math.sqrt(40)
    assert m.path_attitude_cov_rad2(trails=False)[0, 0] == pytest.approx(m.smooth_offset_sigma_rad**2)
    # a roll into a turn within the exposure: 0 -> 4 deg/s in ~0.2 s; the quadratic cannot follow it
    log, frame = _gyro_log(lambda t: np.array([math.radians(2.0) * (1 + math.tanh((t - 2.0) / 0.1)), 0.0, 0.0]),
                           sigma_rad_s=sigma)
    m = camera_motion(log, frame, np.eye(3))
    assert not m.smooth_fits and m.smooth() is m
    # points then follow the gyro's path, with its angle random walk over the exposure
    arw = m.angle_random_walk_rad_rt_s
    assert arw == pytest.approx(sigma / math.sqrt(100.0), rel=0.15)
    assert m.path_attitude_cov_rad2(trails=False)[0, 0] == pytest.approx(arw**2 * 0.5 / 12)
