"""Zenith fix from synthetic frames (starfusion.sim is independent of the fix path beyond astropy).

Error budget behind the tolerances: centroids ~0.05 px on ~200 stars give a
plate solution of ~0.1" (3 m); catalogue positions ~0.1"; refraction and
aberration modelled. 25 m leaves room for a bad draw without hiding a
missing reduction (each missing term costs hundreds of metres).
"""

import csv
import json

import cv2
import numpy as np
import pytest

from starfusion.camera import CameraModel
from starfusion.cli import main
from starfusion.errors import InputError
from starfusion.fix import Atmosphere, FixOptions, zenith_fix
from starfusion.earth import north_east_error_m
from starfusion.sim import (
    PlanetariumStyle,
    SensorModel,
    SkyScene,
    asi178mm_16mm_camera,
    enu_R_cam_from,
    render_frame,
    render_planetarium,
)
from starfusion.timeutil import format_utc_ns, parse_utc_ns

CAM = asi178mm_16mm_camera()
T = parse_utc_ns("2025-02-01T03:00:00.25Z")
SITE = dict(latitude_deg=35.0, longitude_deg=-106.0)
TOL_M = 25.0


def _error_m(fix, latitude_deg, longitude_deg):
    return np.array(north_east_error_m(latitude_deg, longitude_deg, fix.latitude_deg, fix.longitude_deg))


@pytest.fixture(scope="module")
def level_frame():
    return render_frame(SkyScene(t_utc_ns=T, **SITE), CAM, SensorModel(), np.random.default_rng(1))


@pytest.fixture(scope="module")
def tilted_frame():
    scene = SkyScene(t_utc_ns=T, enu_R_cam=enu_R_cam_from(20.0, 130.0, 40.0), **SITE)
    return render_frame(scene, CAM, SensorModel(), np.random.default_rng(2))


def test_level_frame(level_frame):
    fix = zenith_fix(level_frame.image, T, CAM)
    assert fix.ok, fix.reason
    err = _error_m(fix, **SITE)
    assert np.hypot(*err) < TOL_M
    assert fix.stars_matched >= 50 and fix.stars_detected >= fix.stars_matched
    # honest covariance: a few metres, and the error within ~4 sigma of it (+ catalogue floor)
    assert 0.5 < fix.sigma_north_m < 15 and 0.5 < fix.sigma_east_m < 15
    assert np.all(np.abs(err) < 4 * np.sqrt(np.diag(fix.covariance_ne_m2)) + 5.0)
    d = fix.to_dict()
    assert d["status"] == "ok" and d["latitude_kind"] == "astronomical"


def test_tilted_frame_needs_refraction(tilted_frame):
    up = tilted_frame.up_cam
    fix = zenith_fix(tilted_frame.image, T, CAM, up_cam=up)
    assert fix.ok, fix.reason
    assert np.hypot(*_error_m(fix, **SITE)) < TOL_M
    # Without the refraction model the stars 20 deg off the zenith are lifted
    # by ~58" tan(20 deg) = 21": the zenith found is off by that, ~650 m.
    no_refr = zenith_fix(tilted_frame.image, T, CAM, up_cam=up, options=FixOptions(atmosphere=Atmosphere(pressure_hpa=0.0)))
    assert no_refr.ok
    assert 300.0 < np.hypot(*_error_m(no_refr, **SITE)) < 1000.0


def test_vertical_sigma_enters_covariance(level_frame):
    fix = zenith_fix(level_frame.image, T, CAM, sigma_up_arcsec=10.0)
    # 10" of vertical = 10 x 30.8 m per axis, far above the plate's few metres
    assert fix.sigma_north_m == pytest.approx(308.0, rel=0.05)
    assert fix.sigma_east_m == pytest.approx(308.0, rel=0.05)


@pytest.mark.parametrize("lat,lon", [(-33.9, 18.4), (64.1, -21.9), (0.3, 100.0), (40.0, -100.0)])
def test_planetarium_screenshot_8bit_rgb(tmp_path, lat, lon):
    scene = SkyScene(t_utc_ns=T, latitude_deg=lat, longitude_deg=lon)
    rgb = render_planetarium(scene, CAM, PlanetariumStyle()).image
    path = tmp_path / "screenshot.png"
    cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    fix = zenith_fix(path, T, CAM)
    assert fix.ok, fix.reason
    assert np.hypot(*_error_m(fix, lat, lon)) < TOL_M


def test_saturated_bright_stars():
    scene = SkyScene(t_utc_ns=T, exposure_s=5.0, **SITE)
    frame = render_frame(scene, CAM, SensorModel(), np.random.default_rng(4))
    assert frame.saturated.sum() >= 3
    fix = zenith_fix(frame.image, T, CAM)
    assert fix.ok, fix.reason
    assert np.hypot(*_error_m(fix, **SITE)) < TOL_M


@pytest.mark.parametrize(
    "kind,reason",
    [
        ("lens cap", "unsaturated stars"),
        ("overcast", "unsaturated stars"),
        ("daylight", "daylight"),
    ],
)
def test_unusable_frames_refused(kind, reason):
    rng = np.random.default_rng(5)
    if kind == "lens cap":
        img = (300 + rng.poisson(5.0, (CAM.height_px, CAM.width_px))).astype(np.uint16)
    else:
        opts = {"overcast": dict(cloud_cover_fraction=1.0, cloud_transmission=0.01),
                "daylight": dict(sky_mag_per_arcsec2=5.0)}[kind]
        img = render_frame(SkyScene(t_utc_ns=T, **SITE, **opts), CAM, SensorModel(), rng).image
    fix = zenith_fix(img, T, CAM)
    assert fix.status == "refused" and reason in fix.reason
    assert np.isnan(fix.latitude_deg)


def test_wrong_focal_length_refused(level_frame):
    wrong = CameraModel.from_focal(CAM.width_px, CAM.height_px, CAM.fx_px * 1.15)
    fix = zenith_fix(level_frame.image, T, wrong)
    assert fix.status == "refused"
    assert "focal length" in fix.reason


def test_bad_inputs(level_frame):
    small = CameraModel.from_focal(800, 600, 1000.0)
    with pytest.raises(InputError, match="camera model is 800x600"):
        zenith_fix(level_frame.image, T, small)
    with pytest.raises(InputError, match="up_cam"):
        zenith_fix(level_frame.image, T, CAM, up_cam=(0, 0, 0))
    with pytest.raises(InputError, match="sigma_up_arcsec"):
        zenith_fix(level_frame.image, T, CAM, sigma_up_arcsec=-1.0)


def test_cli_fix_single_and_manifest(level_frame, tmp_path, capsys):
    png = tmp_path / "frame.png"
    cv2.imwrite(str(png), level_frame.image)
    argv = ["fix", str(png), "--time", format_utc_ns(T), "--focal-px", str(CAM.fx_px), "--json"]
    assert main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["status"] == "ok" and out["solve_time_ms"] > 0
    assert abs(out["latitude_deg"] - 35.0) < 0.001

    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((CAM.height_px, CAM.width_px), 200, np.uint16))
    manifest = tmp_path / "frames.csv"
    with manifest.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["image", "utc", "focal_px", "up_x", "up_y", "up_z"])
        w.writerow(["frame.png", format_utc_ns(T), CAM.fx_px, 0, 0, 1])
        w.writerow(["blank.png", format_utc_ns(T), CAM.fx_px, "", "", ""])
        w.writerow(["missing.png", format_utc_ns(T), CAM.fx_px, "", "", ""])
    assert main(["fix", "--manifest", str(manifest), "--json"]) == 1  # a frame was refused
    lines = [json.loads(x) for x in capsys.readouterr().out.strip().splitlines()]
    assert [x["status"] for x in lines] == ["ok", "refused", "refused"]
    keys = {"image", "status", "reason", "latitude_deg", "longitude_deg", "sigma_north_m", "sigma_east_m",
            "stars_detected", "stars_matched", "solve_time_ms"}
    assert all(keys <= set(x) for x in lines)
    assert "cannot be read" in lines[2]["reason"]


def test_cli_fix_errors(level_frame, tmp_path, capsys):
    png = tmp_path / "frame.png"
    cv2.imwrite(str(png), level_frame.image)
    assert main(["fix", str(png), "--time", format_utc_ns(T)]) == 2
    assert "focal" in capsys.readouterr().err
    assert main(["fix", str(png), "--time", "2025-02-01T03:00:00", "--focal-px", "6666"]) == 2
    assert "no time zone" in capsys.readouterr().err
    assert main(["fix", str(png), "--time", format_utc_ns(T), "--focal-px", "6666", "--up", "1,2"]) == 2
    assert "--up" in capsys.readouterr().err
    bad = tmp_path / "bad.csv"
    bad.write_text("file,time\nx.png,2025-01-01T00:00:00Z\n")
    assert main(["fix", "--manifest", str(bad)]) == 2
    assert "missing column" in capsys.readouterr().err


def test_plate_solution_as_wcs(level_frame):
    fix = zenith_fix(level_frame.image, T, CAM)
    w = fix.plate.wcs()
    # the WCS maps truth pixel positions of bright stars to their catalogue places to ~an arcsec
    # (apparent-vs-astrometric differential aberration and refraction over the field are ~1-3")
    sel = level_frame.in_image & (level_frame.mag_g < 6)
    ra, dec = w.pixel_to_world_values(level_frame.x_px[sel], level_frame.y_px[sel])
    dra = ((ra - level_frame.ra_deg[sel] + 180) % 360 - 180) * np.cos(np.radians(level_frame.dec_deg[sel]))
    sep = np.hypot(dra, dec - level_frame.dec_deg[sel]) * 3600
    assert np.median(sep) < 5.0, np.median(sep)
