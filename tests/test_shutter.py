"""Rolling shutter: rows exposed at their own time in the renderer, stars moved to the stamp in the fix,
the line time carried by camera files and flight logs and fitted by calibrate."""

import json
import math
from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from starfusion.camera import CameraModel
from starfusion.cli import main
from starfusion.earth import WGS84_OMEGA_RAD_S, north_east_error_m
from starfusion.errors import InputError
from starfusion.fix import FixOptions, measure_stars, zenith_fix
from starfusion.flightlog.types import CameraInfo
from starfusion.imageio import as_image
from starfusion.shutter import stars_at_stamp
from starfusion.sim import SkyScene, enu_R_cam_from, render_frame
from starfusion.sim.simulate import camera_for
from starfusion.smear import CameraMotion
from starfusion.stars import StarList
from starfusion.timeutil import parse_utc_ns

CAMERA, SENSOR = camera_for(2)  # the ASI178MM binned: rows read over 16 ms
T_NS = parse_utc_ns("2025-02-01T03:00:00Z")
EXACT_STAMP = FixOptions(time_sigma_s=0.0)
CHI2_2DOF_999 = 13.8


def _scene(rate_cam, t_ns=T_NS, exposure_s=0.5, tilt=(8.0, 40.0, 10.0)):
    return SkyScene(t_utc_ns=t_ns, latitude_deg=35.0, longitude_deg=-106.0, enu_R_cam=enu_R_cam_from(*tilt),
                    exposure_s=exposure_s, angular_velocity_cam_rad_s=np.asarray(rate_cam, float))


def _gyro(scene, rate_cam):
    lat = math.radians(scene.latitude_deg)
    return np.asarray(rate_cam) + scene.enu_R_cam.T @ (WGS84_OMEGA_RAD_S * np.array([0.0, math.cos(lat), math.sin(lat)]))


def test_row_times_and_their_validation(tmp_path):
    assert CAMERA.readout_time_s == pytest.approx(0.016)
    assert CAMERA.line_time_s == pytest.approx(0.016 / 1039)
    mid = 0.5 * (CAMERA.height_px - 1)
    assert CAMERA.row_time_offset_s(mid) == 0.0
    assert CAMERA.row_time_offset_s(CAMERA.height_px - 1) == pytest.approx(0.008)
    up = replace(CAMERA, readout_direction=-1)
    assert up.row_time_offset_s(0.0) == pytest.approx(0.008)
    assert camera_for(1)[0].line_time_s == pytest.approx(0.5 * CAMERA.line_time_s, rel=1e-3)
    assert camera_for(2, 0.0)[0].line_time_s == 0.0
    with pytest.raises(InputError, match="line_time_s"):
        replace(CAMERA, line_time_s=-1e-6)
    with pytest.raises(InputError, match="line_time_s"):
        replace(CAMERA, line_time_s=0.01)  # 10 ms a row: milliseconds passed as seconds
    with pytest.raises(InputError, match="readout_direction"):
        replace(CAMERA, readout_direction=0)
    # camera files carry it; files without it are a global shutter
    path = tmp_path / "cam.json"
    path.write_text(json.dumps(CAMERA.to_dict()))
    assert CameraModel.from_file(path) == CAMERA
    old = {k: v for k, v in CAMERA.to_dict().items() if k not in ("line_time_s", "readout_direction")}
    path.write_text(json.dumps(old))
    assert CameraModel.from_file(path).line_time_s == 0.0
    # and CameraInfo (the flight log's camera_info and its channel metadata)
    info = CameraInfo.from_camera_model(CAMERA)
    assert info.to_camera_model() == CAMERA and not info.same_as(CameraInfo.from_camera_model(camera_for(2, 0.0)[0]))
    assert float(info.channel_metadata()["starfusion.line_time_s"]) == CAMERA.line_time_s


def test_stars_at_stamp_undoes_the_turn_of_each_row():
    # stars seen at the stamp along d0; a row y sees them dt(y) later, turned by -w dt (scipy's rotation,
    # independent of the code under test); moved back, they land where they were at the stamp
    rng = np.random.default_rng(3)
    xy0 = np.column_stack((rng.uniform(50, 1500, 40), rng.uniform(20, 1020, 40)))
    w = np.radians([1.5, -4.0, 3.0])
    d0 = CAMERA.pixels_to_rays_cam(xy0)
    y = xy0[:, 1].copy()
    for _ in range(5):  # the row a star is seen on depends on where it is then
        dt = CAMERA.row_time_offset_s(y)
        seen = CAMERA.rays_cam_to_pixels(Rotation.from_rotvec(-w[None] * dt[:, None]).apply(d0))
        y = seen[:, 1]
    n = len(seen)
    stars = StarList(seen[:, 0], seen[:, 1], np.ones(n), np.full(n, 50.0), np.full(n, 0.05), np.zeros(n, bool),
                     CAMERA.width_px, CAMERA.height_px, 0.0, 1.0)
    moved = stars_at_stamp(stars, CAMERA, CameraMotion(w, 0.5, rate_sigma_rad_s=math.radians(0.01)))
    assert np.max(np.abs(seen - xy0)) > 0.5  # the effect is there: ~1.6 px at the edge rows
    assert np.max(np.abs(moved.xy_px - xy0)) < 1e-3
    # the rate's error grows the sigma with the distance from the centre row
    edge, centre = np.argmax(np.abs(y - 519.5)), np.argmin(np.abs(y - 519.5))
    assert moved.sigma_px[edge] > moved.sigma_px[centre] >= 0.05
    # a global shutter is left alone
    assert stars_at_stamp(stars, replace(CAMERA, line_time_s=0.0), CameraMotion(w, 0.5)) is stars


def test_renderer_exposes_each_row_at_its_own_time():
    w = np.radians([2.0, 3.0, 1.0])
    scene = _scene(w)
    rolling = render_frame(scene, CAMERA, SENSOR, np.random.default_rng(1), mag_limit_g=8.0)
    glob = render_frame(scene, replace(CAMERA, line_time_s=0.0), SENSOR, np.random.default_rng(1), mag_limit_g=8.0)
    # (stars at the border come and go: the rows move them by up to ~2 px)
    common, i, j = np.intersect1d(rolling.source_id, glob.source_id, return_indices=True)
    assert len(common) > 0.99 * len(glob.source_id)
    xy_r = np.column_stack((rolling.x_px, rolling.y_px))[i]
    xy_g = np.column_stack((glob.x_px, glob.y_px))[j]
    # the rolling frame's star on row y is the global one turned on by the gyro's rate for dt(y)
    dt = CAMERA.row_time_offset_s(xy_r[:, 1])
    d = CAMERA.pixels_to_rays_cam(xy_g)
    pred = CAMERA.rays_cam_to_pixels(Rotation.from_rotvec(-_gyro(scene, w)[None] * dt[:, None]).apply(d))
    assert np.max(np.hypot(*(xy_r - xy_g).T)) > 1.0
    assert np.max(np.hypot(*(xy_r - pred).T)) < 0.01



@pytest.fixture(scope="module")
def turning():
    """A binned rolling-shutter frame turning at 4 deg/s, largely about the boresight (the roll that
    bends the field: no intrinsic takes it), and the gyro's rate."""
    axis = np.array([0.3, 0.4, 1.0]) / np.linalg.norm([0.3, 0.4, 1.0])
    w = axis * math.radians(4.0)
    scene = _scene(w, tilt=(12.0, 200.0, 30.0))
    return render_frame(scene, CAMERA, SENSOR, np.random.default_rng(5)), CameraMotion(_gyro(scene, w), 0.5)


def _error_m(fix):
    n, e = north_east_error_m(35.0, -106.0, fix.latitude_deg, fix.longitude_deg)
    d = np.array([n, e])
    return float(np.hypot(n, e)), float(d @ np.linalg.solve(fix.covariance_ne_m2, d))


def test_fix_in_a_turn_takes_the_rolling_shutter_into_account(turning):
    frame, motion = turning
    fix = zenith_fix(frame.image, T_NS, CAMERA, up_cam=frame.up_cam, motion=motion, options=EXACT_STAMP)
    assert fix.ok, fix.reason
    err, nees = _error_m(fix)
    assert nees < CHI2_2DOF_999, (err, nees)
    # the same frame taken as a global shutter's: worse by far, or refused (its residuals are the shear)
    blind = zenith_fix(frame.image, T_NS, replace(CAMERA, line_time_s=0.0), up_cam=frame.up_cam, motion=motion,
                       options=EXACT_STAMP)
    assert not blind.ok or _error_m(blind)[0] > 2.0 * err + 50.0, (err, blind.reason or _error_m(blind))


def test_rows_give_back_the_rates_error():
    # stars over the field whose rows saw the sky off by dw x d dt (dt their row's time), plus a small
    # attitude error and centroid noise: the rows' fit returns dw within its covariance
    from starfusion.fusion.measurements.star_trail import trail_design
    from starfusion.shutter import rate_error_from_rows

    rng = np.random.default_rng(4)
    xy = np.column_stack((rng.uniform(0, CAMERA.width_px, 40), rng.uniform(0, CAMERA.height_px, 40)))
    A = trail_design(CAMERA, xy[:, 0], xy[:, 1], 1.0)
    dt = CAMERA.row_time_offset_s(xy[:, 1])
    dw_true, phi = np.radians([0.3, -0.5, 0.8]), np.radians([2.0, -1.0, 3.0]) / 3600.0
    sigma = 0.1
    r = A @ phi - dt[:, None] * (A @ dw_true) + rng.normal(0.0, sigma, (40, 2))
    dw, cov = rate_error_from_rows(xy, r, np.tile(sigma**2 * np.eye(2), (40, 1, 1)), CAMERA)
    e = dw - dw_true
    assert e @ np.linalg.solve(cov, e) < 16.3
    assert rate_error_from_rows(xy[:5], r[:5], np.tile(np.eye(2), (5, 1, 1)), CAMERA) is None  # too few
    assert rate_error_from_rows(xy, r, np.tile(np.eye(2), (40, 1, 1)), replace(CAMERA, line_time_s=0.0)) is None


def test_a_flipped_rate_is_refused_by_the_rows(turning):
    frame, motion = turning
    assert zenith_fix(frame.image, T_NS, CAMERA, up_cam=frame.up_cam, motion=motion, options=EXACT_STAMP).ok
    flipped = zenith_fix(frame.image, T_NS, CAMERA, up_cam=frame.up_cam, motion=CameraMotion(-motion.rate_cam_rad_s, 0.5),
                         options=EXACT_STAMP)
    assert not flipped.ok


def test_a_flipped_rate_is_refused_by_the_refit_with_the_other_sign(turning, monkeypatch):
    # the rows' check and the residual limit see a flip only in part (the refit's clipping drops the
    # most sheared stars): without either, the same matches refitted with the stars moved the other
    # way refuse the flip
    import starfusion.fix as fix_module

    frame, motion = turning
    monkeypatch.setattr(fix_module, "_rows_disagree", lambda *a, **k: "")
    lenient = replace(EXACT_STAMP, max_rmse_arcsec=1e4)
    flipped = zenith_fix(frame.image, T_NS, CAMERA, up_cam=frame.up_cam, motion=fix_module.flipped_motion(motion),
                         options=lenient)
    assert not flipped.ok and "rate looks flipped" in flipped.reason, flipped.reason
    assert zenith_fix(frame.image, T_NS, CAMERA, up_cam=frame.up_cam, motion=motion, options=lenient).ok
    # the flipped motion turns the path round too (a gyro mounted the wrong way round)
    path = np.linspace(-1.0, 1.0, 5)[:, None] * motion.rate_cam_rad_s * 0.25
    m = CameraMotion(motion.rate_cam_rad_s, 0.5, path_cam_rad=path)
    f = fix_module.flipped_motion(m)
    assert np.allclose(f.rate_cam_rad_s, -m.rate_cam_rad_s) and np.allclose(f.path_cam_rad, -path)


def test_calibrate_fits_the_line_time_from_turning_frames(tmp_path, capsys):
    from starfusion.calibrate import CalibrationFrame, calibrate_camera
    from starfusion.fix import default_solver

    start = replace(CAMERA, line_time_s=0.0)
    frames = []
    for k, (rate_deg_s, axis) in enumerate(((0.0, (1, 0, 0)), (0.0, (1, 0, 0)), (2.5, (0.2, 1.0, 0.3)), (3.0, (0.3, 0.2, 1.0)))):
        w = np.asarray(axis, float) / np.linalg.norm(axis) * math.radians(rate_deg_s)
        scene = _scene(w, t_ns=T_NS + k * 900 * 10**9, exposure_s=0.2, tilt=(10.0 * k, 90.0 * k, 20.0 * k))
        fr = render_frame(scene, CAMERA, SENSOR, np.random.default_rng(10 + k))
        motion = CameraMotion(_gyro(scene, w), 0.2) if rate_deg_s else None
        m = measure_stars(as_image(fr.image), start, motion, at_stamp=False)
        frames.append(CalibrationFrame(m.stars, scene.t_utc_ns, tuple(fr.up_cam), m.motion))
    cal = calibrate_camera(frames, start, default_solver(), fit=("focal_scale", "line_time_s"))
    sigma = cal.sigma["line_time_s"]
    assert sigma < 0.2 * CAMERA.line_time_s
    assert abs(cal.camera.line_time_s - CAMERA.line_time_s) < 4.0 * sigma, (cal.camera.line_time_s, sigma)
    with pytest.raises(InputError, match="turns"):
        calibrate_camera(frames[:2], start, default_solver(), fit=("focal_scale", "line_time_s"))


def test_cli_calibrate_line_time_needs_turning_frames(tmp_path, capsys):
    import cv2

    fr = render_frame(_scene(np.zeros(3)), CAMERA, SENSOR, np.random.default_rng(2))
    rows = ["image,utc"]
    for k in range(2):
        cv2.imwrite(str(tmp_path / f"f{k}.png"), fr.image)
        rows.append(f"f{k}.png,2025-02-01T03:00:00Z")
    (tmp_path / "m.csv").write_text("\n".join(rows) + "\n")
    assert main(["calibrate", "--manifest", str(tmp_path / "m.csv"), "--focal-px", str(CAMERA.fx_px), "--fit",
                 "focal,line_time", "-o", str(tmp_path / "cam.json")]) == 2
    assert "rate_x_deg_s" in capsys.readouterr().err
    (tmp_path / "m.csv").write_text("image,utc,rate_x_deg_s,rate_y_deg_s,rate_z_deg_s\nf0.png,2025-02-01T03:00:00Z,1,2,3\n")
    assert main(["calibrate", "--manifest", str(tmp_path / "m.csv"), "--focal-px", "1000", "-o",
                 str(tmp_path / "cam.json")]) == 2
    err = capsys.readouterr().err
    assert "manifest line 2" in err and "exposure" in err


def test_trail_nodes_follow_the_rows_times():
    # a trail along the rows is stretched: its node of phase tau is seen at tau + line_time (y - y_mid);
    # brute force with scipy's rotations (the star's mid at the centre of the trail's own time)
    from starfusion.smear import trail_nodes_px

    w = np.radians([-12.0, 0.5, 0.2])
    motion = CameraMotion(w, 0.5)
    xy = np.array([[400.0, 300.0], [1200.0, 800.0]])
    nodes = trail_nodes_px(CAMERA, xy, motion, 9)
    taus = np.linspace(-0.25, 0.25, 9)
    d = CAMERA.pixels_to_rays_cam(xy)
    for k in range(len(xy)):
        t = taus.copy()
        for _ in range(6):
            p = CAMERA.rays_cam_to_pixels(Rotation.from_rotvec(-w[None] * t[:, None]).apply(d[k]))
            t = taus + CAMERA.line_time_s * (p[:, 1] - xy[k, 1])
        assert np.max(np.abs(nodes[k] - p)) < 0.01
    glob = trail_nodes_px(replace(CAMERA, line_time_s=0.0), xy, motion, 9)
    assert np.max(np.abs(glob - nodes)) > 1.5  # ~1 % of a 350 px trail


def test_motion_path_goes_on_at_the_rate_beyond_the_exposure():
    # a rolling shutter's rows reach a few ms past the exposure's ends: the gyro's path goes on at its rate
    w = np.radians([3.0, -2.0, 1.0])
    taus = np.linspace(-0.25, 0.25, 17)
    path = w[None] * taus[:, None]
    path[8] = 0.0
    with_path = CameraMotion(w, 0.5, path_cam_rad=path)
    t = np.array([-0.258, -0.1, 0.0, 0.254, 0.258])
    assert np.allclose(with_path.rotations(t), CameraMotion(w, 0.5).rotations(t), atol=1e-12)


def test_cli_fix_takes_the_line_time_from_the_camera_file(turning, tmp_path, capsys):
    import cv2

    from starfusion.timeutil import format_utc_ns

    frame, motion = turning
    cv2.imwrite(str(tmp_path / "f.png"), frame.image)
    rate = ",".join(f"{v:.9f}" for v in np.degrees(motion.rate_cam_rad_s))
    up = ",".join(f"{v:.12f}" for v in frame.up_cam)
    errors = {}
    for name, cam in (("model", CAMERA), ("global", replace(CAMERA, line_time_s=0.0))):
        (tmp_path / f"{name}.json").write_text(json.dumps(cam.to_dict()))
        code = main(["fix", str(tmp_path / "f.png"), "--time", format_utc_ns(T_NS), "--camera", str(tmp_path / f"{name}.json"),
                     f"--up={up}", f"--rate-deg-s={rate}", "--exposure-s", "0.5", "--json"])
        out = json.loads(capsys.readouterr().out)
        errors[name] = (code, out)
    code, out = errors["model"]
    assert code == 0 and out["status"] == "ok"
    n, e = north_east_error_m(35.0, -106.0, out["latitude_deg"], out["longitude_deg"])
    # the camera file's line time is used: within 3 sigma (the CLI's 1 ms clock sigma included)
    assert math.hypot(n, e) < 3.0 * math.hypot(out["sigma_north_m"], out["sigma_east_m"])
    code_g, out_g = errors["global"]
    if out_g["status"] == "ok":
        n2, e2 = north_east_error_m(35.0, -106.0, out_g["latitude_deg"], out_g["longitude_deg"])
        assert math.hypot(n2, e2) > 2.0 * math.hypot(n, e)
