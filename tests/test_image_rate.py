"""The camera's rate from its stars' trails alone: measured against the rendered rate, a still frame
seen as still, too few trails refused, and the fix (API and CLI) with no rate given."""

import json
import math

import numpy as np
import pytest

from starfusion.earth import north_east_error_m
from starfusion.errors import InputError
from starfusion.image_rate import estimate_rate
from starfusion.fix import zenith_fix
from test_smear import CAMERA, CHI2_2DOF_999, EXACT_STAMP, T_NS, _gyro_rate, _render, _write_png


@pytest.fixture(scope="module")
def rolling():
    """A 2x2-binned frame rolling and turning at 5 deg/s (trails ~140 px, curved by the roll)."""
    axis = np.array([0.4, -0.6, 1.0])
    frame = _render(5.0, axis, seed=7)
    return frame, _gyro_rate(frame, axis / np.linalg.norm(axis) * math.radians(5.0))


def _signed_error(est, true):
    w = est.rate_cam_rad_s
    return (w if w @ true > 0 else -w) - true


def test_rate_of_a_turning_frame_within_its_covariance(rolling):
    frame, true = rolling
    est = estimate_rate(frame.image, CAMERA, 0.5, saturation_adu=65535)
    assert est.rate_cam_rad_s is not None, est.reason
    assert not est.still and est.trails >= 8
    err = _signed_error(est, true)
    # within 1 % of the rate and within its covariance (3-sigma in 3 DOF: chi-square 14.2 at 99.7 %)
    assert np.linalg.norm(err) < 0.01 * np.linalg.norm(true)
    assert err @ np.linalg.solve(est.cov_rad2_s2, err) < 14.2
    m = est.motion()
    assert m.source == "image" and m.rate_sigma_rad_s > 0


def test_a_still_frame_is_still_and_a_starless_one_gives_no_rate():
    still = _render(0.0, [1.0, 0.0, 0.0], seed=8)
    est = estimate_rate(still.image, CAMERA, 0.5)
    assert est.still and est.rate_cam_rad_s is None
    dark = np.full((CAMERA.height_px, CAMERA.width_px), 200.0) + np.random.default_rng(0).normal(0, 5, (CAMERA.height_px, CAMERA.width_px))
    est = estimate_rate(dark, CAMERA, 0.5)
    assert est.rate_cam_rad_s is None and not est.still and "star" in est.reason
    with pytest.raises(InputError, match="exposure"):
        estimate_rate(dark, CAMERA, 0.0)
    with pytest.raises(InputError, match="no rate"):
        est.motion()


def test_smeared_frame_fixed_without_a_rate(rolling):
    frame, true = rolling
    fix = zenith_fix(frame.image, T_NS, CAMERA, up_cam=frame.up_cam, exposure_s=0.5, options=EXACT_STAMP)
    assert fix.ok, fix.reason
    assert fix.rate_source == "image"
    n, e = north_east_error_m(35.0, -106.0, fix.latitude_deg, fix.longitude_deg)
    d = np.array([float(n), float(e)])
    assert d @ np.linalg.solve(fix.covariance_ne_m2, d) < CHI2_2DOF_999
    # the rolling shutter told the sign: the rate kept is the true one, not its opposite
    assert fix.rate_cam_rad_s @ true > 0
    # without the exposure the frame is taken as still, and its trails refuse it
    assert not zenith_fix(frame.image, T_NS, CAMERA, up_cam=frame.up_cam, options=EXACT_STAMP).ok


def test_cli_fix_with_the_exposure_alone(rolling, tmp_path, capsys):
    from starfusion.cli import main
    from starfusion.timeutil import format_utc_ns

    frame, true = rolling
    png = _write_png(tmp_path, frame)
    up = ",".join(f"{v:.12f}" for v in frame.up_cam)
    args = ["fix", str(png), "--time", format_utc_ns(T_NS), "--focal-px", repr(CAMERA.fx_px), f"--up={up}",
            "--time-sigma-s", "0", "--exposure-s", "0.5"]
    assert main([*args, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["status"] == "ok" and out["rate_source"] == "image"
    assert np.dot(out["rate_cam_deg_s"], np.degrees(true)) > 0
    assert main(args) == 0
    assert "rate from the trails" in capsys.readouterr().out
