"""Calibration recovers a camera the frames were rendered with (simulator truth)."""

import numpy as np
import pytest

from starfusion.calibrate import CalibrationFrame, calibrate_camera
from starfusion.camera import CameraModel
from starfusion.cli import main
from starfusion.detect import detect_stars
from starfusion.errors import InputError
from starfusion.fix import default_solver
from starfusion.sim import SensorModel, SkyScene, enu_R_cam_from, render_frame
from starfusion.timeutil import parse_utc_ns

TRUE = CameraModel(3096, 2080, 6680.0, 6680.0, 1555.0, 1032.0, (-0.04, 0.0, 0.0, 0.0, 0.0))


@pytest.fixture(scope="module")
def frames():
    rng = np.random.default_rng(7)
    out = []
    for k in range(5):
        t = parse_utc_ns("2025-05-01T04:00:00Z") + k * 600 * 10**9
        scene = SkyScene(t_utc_ns=t, latitude_deg=40.0, longitude_deg=10.0,
                         enu_R_cam=enu_R_cam_from(15.0 * (k > 0), 72.0 * k, 10.0 * k))
        fr = render_frame(scene, TRUE, SensorModel(), rng)
        out.append(CalibrationFrame(detect_stars(fr.image.astype(np.float32), saturation_adu=65535.0), t, tuple(fr.up_cam)))
    return out


def test_recovers_focal_distortion_principal_point(frames):
    start = CameraModel.from_focal(3096, 2080, 6650.0)  # 0.45 % off, no distortion, centred
    cal = calibrate_camera(frames, start, default_solver())
    c = cal.camera
    # statistical limits from ~850 stars at ~0.05 px: focal ~0.03 px, k1 ~1e-4, pp ~0.2 px
    assert c.fx_px == pytest.approx(6680.0, abs=0.3)
    assert c.dist_coeffs[0] == pytest.approx(-0.04, abs=0.001)
    assert c.cx_px == pytest.approx(1555.0, abs=1.0) and c.cy_px == pytest.approx(1032.0, abs=1.0)
    assert cal.rms_after_arcsec < 4.0 < cal.rms_before_arcsec
    assert cal.frames_used == 5 and not cal.frames_refused


def test_needs_two_solved_frames(frames):
    with pytest.raises(InputError, match="at least 2 solved frames"):
        calibrate_camera(frames[:1], TRUE, default_solver())
    with pytest.raises(InputError, match="cannot fit"):
        calibrate_camera(frames, TRUE, default_solver(), fit=("k9",))


def test_solver_db_command(tmp_path, capsys):
    out = tmp_path / "db.bin"
    assert main(["solver-db", "--fov-min-deg", "20", "--fov-max-deg", "30", "--epoch-jyear", "2026.5", "--output", str(out)]) == 0
    assert out.exists() and "patterns" in capsys.readouterr().out
    assert main(["solver-db", "--fov-min-deg", "30", "--fov-max-deg", "20", "--output", str(out), "--force"]) == 2
