"""Synthetic sky renderer: geometry against skyfield/OpenCV, photometry and noise
against the sensor model, refraction against the 58" tan z rule, input refusal."""

from __future__ import annotations

import datetime as dt
import math
import os

import numpy as np
import pytest

from starfusion.camera import CameraModel
from starfusion.catalog import StarCatalog, load_catalog
from starfusion.errors import InputError
from starfusion.sim import (
    PlanetariumStyle,
    SensorModel,
    SkyScene,
    asi178mm_16mm_camera,
    enu_R_cam_from,
    hot_pixel_pattern,
    render_frame,
    render_planetarium,
    true_zenith_icrs,
)
from starfusion.sim.psf import render_stamps
from starfusion.timeutil import parse_utc_ns

ARCSEC = math.pi / (180 * 3600)
T_NS = parse_utc_ns("2026-03-20T21:00:00.25Z")
SITE = dict(latitude_deg=48.1, longitude_deg=11.6, height_m=500.0)
# Small, wide test camera: ~48 x 37 deg, 3.4'/px.
CAM = CameraModel.from_focal(800, 600, 900.0)
QUIET = SensorModel(hot_pixel_fraction=0.0)


def scene(**kw) -> SkyScene:
    args = dict(t_utc_ns=T_NS, **SITE)
    args.update(kw)
    return SkyScene(**args)


def one_star_catalog(ra_deg: float, dec_deg: float, mag_g: float) -> StarCatalog:
    return StarCatalog(
        source_id=np.array([1], dtype=np.int64),
        ra_deg=np.array([ra_deg]),
        dec_deg=np.array([dec_deg]),
        mag_g=np.array([mag_g]),
        pmra_mas_yr=np.zeros(1),
        pmdec_mas_yr=np.zeros(1),
    )


def radec_of(v_icrs: np.ndarray) -> tuple[float, float]:
    return math.degrees(math.atan2(v_icrs[1], v_icrs[0])) % 360.0, math.degrees(math.asin(v_icrs[2]))


def window_centroid(image: np.ndarray, x: float, y: float, half: int, background: float) -> tuple[float, float, float]:
    r0, c0 = int(round(y)) - half, int(round(x)) - half
    win = image[r0 : r0 + 2 * half + 1, c0 : c0 + 2 * half + 1].astype(np.float64) - background
    rows, cols = np.mgrid[r0 : r0 + 2 * half + 1, c0 : c0 + 2 * half + 1]
    total = win.sum()
    return float((win * cols).sum() / total), float((win * rows).sum() / total), float(total)


# --- attitude convention ------------------------------------------------------------


def test_enu_R_cam_from_convention():
    assert np.allclose(enu_R_cam_from(0, 0, 0), np.eye(3))
    r = enu_R_cam_from(30.0, 90.0, 0.0)  # boresight tipped 30 deg toward the east
    assert np.allclose(r[:, 2], [math.sin(math.radians(30)), 0.0, math.cos(math.radians(30))])
    r = enu_R_cam_from(0.0, 0.0, 90.0)  # roll swings +x_cam from east to north
    assert np.allclose(r[:, 0], [0.0, 1.0, 0.0])
    r = enu_R_cam_from(25.0, 233.0, 71.0)
    assert np.allclose(r.T @ r, np.eye(3)) and np.isclose(np.linalg.det(r), 1.0)
    s = scene(enu_R_cam=r)
    assert np.allclose(s.up_cam, r.T @ [0, 0, 1])
    assert math.isclose(math.degrees(math.acos(s.up_cam[2])), 25.0, abs_tol=1e-9)


# --- geometry ---------------------------------------------------------------------------


def with_synthetic_proper_motion(catalog: StarCatalog, seed: int) -> StarCatalog:
    """The catalogue's stars with random proper motions of realistic size for
    every star, one in 50 as fast as Barnard's star."""
    rng = np.random.default_rng(seed)
    pmra = rng.normal(0.0, 80.0, len(catalog))
    pmdec = rng.normal(0.0, 80.0, len(catalog))
    pmra[::50] = -800.0
    pmdec[::50] = 10360.0
    return StarCatalog(catalog.source_id, catalog.ra_deg, catalog.dec_deg, catalog.mag_g, pmra, pmdec, catalog.epoch_jyear)


def skyfield_alt_az(
    cat: StarCatalog, source_id: np.ndarray, t_utc_ns: int, site: dict
) -> tuple[np.ndarray, np.ndarray]:
    """Apparent (unrefracted) alt/az by skyfield with DE421 and the same IERS data file."""
    import astropy_iers_data
    import skyfield_data
    from skyfield.api import Loader, Star, wgs84
    from skyfield.data import iers as sf_iers
    from skyfield.timelib import Timescale

    path = os.path.join(os.path.dirname(astropy_iers_data.__file__), "data", "finals2000A.all")
    with open(path, "rb") as fh:
        finals = sf_iers.parse_x_y_dut1_from_finals_all(fh)
    tt, delta_t, leap_dates, leap_offsets = sf_iers.build_timescale_arrays(finals["utc_mjd"], finals["dut1"])
    ts = Timescale((tt, delta_t), leap_dates, leap_offsets)
    sf_iers.install_polar_motion_table(ts, finals)
    eph = Loader(os.path.join(os.path.dirname(skyfield_data.__file__), "data"))("de421.bsp")
    idx = np.array([np.flatnonzero(cat.source_id == s)[0] for s in source_id])
    star = Star(
        ra_hours=cat.ra_deg[idx] / 15.0,
        dec_degrees=cat.dec_deg[idx],
        ra_mas_per_year=cat.pmra_mas_yr[idx],
        dec_mas_per_year=cat.pmdec_mas_yr[idx],
        epoch=ts.J(cat.epoch_jyear),
    )
    sec, ns = divmod(t_utc_ns, 10**9)
    d = dt.datetime.fromtimestamp(sec, tz=dt.timezone.utc)
    t = ts.utc(d.year, d.month, d.day, d.hour, d.minute, d.second + ns * 1e-9)
    try:
        observer = eph["earth"] + wgs84.latlon(site["latitude_deg"], site["longitude_deg"], elevation_m=site["height_m"])
        alt, az, _ = observer.at(t).observe(star).apparent().altaz()
    finally:
        eph.close()
    return alt.radians, az.radians


def test_truth_positions_match_skyfield_and_pinhole():
    r = enu_R_cam_from(40.0, 200.0, 15.0)
    s = scene(enu_R_cam=r, pressure_hpa=0.0)
    cat = with_synthetic_proper_motion(load_catalog().brighter_than(6.5), seed=1)
    f = render_frame(s, CAM, QUIET, np.random.default_rng(0), catalog=cat)
    assert f.in_image.sum() > 50
    alt, az = skyfield_alt_az(cat, f.source_id, T_NS, SITE)
    v_enu = np.column_stack((np.cos(alt) * np.sin(az), np.cos(alt) * np.cos(az), np.sin(alt)))
    v_cam = v_enu @ r  # = (enu_R_cam.T @ v_enu.T).T
    x = CAM.fx_px * v_cam[:, 0] / v_cam[:, 2] + CAM.cx_px
    y = CAM.fy_px * v_cam[:, 1] / v_cam[:, 2] + CAM.cy_px
    assert np.max(np.hypot(x - f.x_px, y - f.y_px)) < 0.01
    # Stated in angle too: astropy and skyfield agree to a few mas.
    assert np.max(np.hypot(x - f.x_px, y - f.y_px)) / CAM.fx_px / ARCSEC < 0.01


def test_bundled_catalogue_proper_motions_are_real_and_rendered():
    cat = load_catalog()
    # Outside values (mas/yr): Gaia DR3 for Barnard's star and 61 Cyg A/B,
    # Hipparcos 1997 for Arcturus (too bright for Gaia). The catalogue holds
    # Hipparcos-2 motions of 1991.25: within 1 % (Barnard's star's perspective
    # acceleration, 61 Cyg's orbital motion).
    known = {87937: (-801.551, 10362.394), 104214: (4164.2, 3249.9), 104217: (4106.0, 3155.9), 69673: (-1093.45, -1999.40)}
    for hip, (pmra, pmdec) in known.items():
        k = np.flatnonzero(cat.hip_id == hip)
        assert len(k) == 1 and cat.pm_known[k[0]], hip
        miss = math.hypot(cat.pmra_mas_yr[k[0]] - pmra, cat.pmdec_mas_yr[k[0]] - pmdec)
        assert miss < 0.01 * math.hypot(pmra, pmdec), (hip, miss)
    # The renderer moves each star from J2016.0 by its catalogue motion (linear
    # space motion over 10.2 years), and leaves stars without one in place.
    f = render_frame(scene(), CAM, QUIET, np.random.default_rng(0), mag_limit_g=6.0)
    idx = np.array([np.flatnonzero(cat.source_id == s)[0] for s in f.source_id])
    dt_yr = (T_NS / 1e9 - 946_728_000.0) / (365.25 * 86400.0) + 2000.0 - cat.epoch_jyear
    def unit(ra_deg, dec_deg):
        ra, dec = np.radians(ra_deg), np.radians(dec_deg)
        return np.column_stack((np.cos(dec) * np.cos(ra), np.cos(dec) * np.sin(ra), np.sin(dec)))

    u0, u1 = unit(cat.ra_deg[idx], cat.dec_deg[idx]), unit(f.ra_deg, f.dec_deg)
    moved_mas = np.degrees(np.arctan2(np.linalg.norm(np.cross(u0, u1), axis=1), np.sum(u0 * u1, axis=1))) * 3600e3
    expected_mas = np.hypot(cat.pmra_mas_yr[idx], cat.pmdec_mas_yr[idx]) * dt_yr
    assert cat.pm_known[idx].sum() > 100 and expected_mas.max() > 1000.0
    np.testing.assert_allclose(moved_mas, expected_mas, rtol=0, atol=1.0)


def test_truth_positions_with_distortion_match_opencv():
    import cv2

    dist = (-0.12, 0.03, 1e-4, -2e-4, 0.0)
    cam = CameraModel.from_focal(800, 600, 900.0, dist_coeffs=dist)
    r = enu_R_cam_from(20.0, 45.0, -30.0)
    s = scene(enu_R_cam=r)
    f = render_frame(s, cam, QUIET, np.random.default_rng(0), mag_limit_g=6.0)
    alt, az = np.radians(f.alt_deg), np.radians(f.az_deg)
    v_cam = np.column_stack((np.cos(alt) * np.sin(az), np.cos(alt) * np.cos(az), np.sin(alt))) @ r
    xy, _ = cv2.projectPoints(v_cam.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), cam.K, np.asarray(dist))
    assert np.max(np.abs(xy.reshape(-1, 2) - f.xy_px)) < 0.01


def test_zenith_truth_round_trips_to_alt_90():
    import astropy.units as u
    from astropy.coordinates import AltAz, EarthLocation, SkyCoord

    from starfusion.timeutil import astropy_time_from_utc_ns

    z = true_zenith_icrs(T_NS, **SITE)
    ra, dec = radec_of(z)
    loc = EarthLocation.from_geodetic(SITE["longitude_deg"] * u.deg, SITE["latitude_deg"] * u.deg, SITE["height_m"] * u.m)
    back = SkyCoord(ra=ra * u.deg, dec=dec * u.deg, frame="icrs").transform_to(
        AltAz(location=loc, obstime=astropy_time_from_utc_ns(T_NS))
    )
    assert (90.0 - back.alt.deg) * 3600e3 < 1.0  # mas
    # The frame carries the same truth; with a level camera the fitted attitude
    # maps up_cam to within a few arcsec (differential aberration) of it.
    f = render_frame(scene(), CAM, QUIET, np.random.default_rng(0), mag_limit_g=3.0)
    assert np.allclose(f.zenith_icrs, z, atol=1e-12)
    assert np.allclose(f.up_cam, [0, 0, 1])
    assert math.acos(min(1.0, f.icrs_R_cam @ f.up_cam @ z)) / ARCSEC < 5.0
    # Sanity: the zenith's declination is the latitude to within precession since J2000.
    assert abs(dec - SITE["latitude_deg"]) < 0.5


# --- photometry and noise ----------------------------------------------------------------


@pytest.mark.parametrize("sky_mag", [21.0, 17.0])
def test_background_matches_poisson_plus_read_noise(sky_mag):
    sensor = SensorModel(hot_pixel_fraction=0.0, dark_current_e_per_s=0.2)
    s = scene(sky_mag_per_arcsec2=sky_mag)
    f = render_frame(s, CAM, sensor, np.random.default_rng(3), mag_limit_g=-5.0)  # no stars
    assert len(f) == 0
    pixel_arcsec2 = (1.0 / CAM.fx_px / ARCSEC) ** 2
    lam = (sensor.zero_point_e_per_s * 10 ** (-0.4 * sky_mag) * pixel_arcsec2 + 0.2) * s.exposure_s
    assert math.isclose(f.background_e_per_px, lam, rel_tol=1e-9)
    g, scale = sensor.gain_e_per_count, 4  # 14-bit counts shifted to 16 bit
    mean_model = scale * (sensor.bias_counts + lam / g)
    std_model = scale * math.sqrt((lam + sensor.read_noise_e**2) / g**2 + 1.0 / 12.0)  # + ADC rounding
    img = f.image.astype(np.float64)
    assert f.image.dtype == np.uint16 and f.image.shape == (600, 800)
    assert np.all(f.image % 4 == 0)
    assert abs(img.mean() - mean_model) < 0.01 * mean_model
    assert abs(img.std() - std_model) < 0.03 * std_model


def test_star_flux_and_centroid_of_an_isolated_star():
    z = true_zenith_icrs(T_NS, **SITE)
    ra, dec = radec_of(z)
    s = scene(pressure_hpa=0.0)
    f = render_frame(s, CAM, QUIET, np.random.default_rng(4), catalog=one_star_catalog(ra, dec + 0.3, 2.0))
    assert len(f) == 1 and f.in_image[0]
    airmass = 1.0 / math.sin(math.radians(f.alt_deg[0]))  # ~1 near the zenith
    expected = QUIET.zero_point_e_per_s * 10 ** (-0.4 * 2.0) * 0.5 * 10 ** (-0.4 * 0.2 * airmass)
    assert math.isclose(f.flux_e[0], expected, rel_tol=1e-3)
    bg_adu = 4 * (QUIET.bias_counts + f.background_e_per_px / QUIET.gain_e_per_count)
    x, y, total_adu = window_centroid(f.image, f.x_px[0], f.y_px[0], 6, bg_adu)
    total_e = total_adu / 4 * QUIET.gain_e_per_count
    noise_e = math.sqrt(f.flux_e[0] + 169 * (f.background_e_per_px + 4.0))
    assert abs(total_e - f.flux_e[0]) < 4 * noise_e
    assert math.hypot(x - f.x_px[0], y - f.y_px[0]) < 0.05


def test_stamps_are_unbiased_at_any_subpixel_phase():
    x = np.array([10.0, 40.37, 70.5, 100.83])
    y = np.array([12.21, 12.5, 13.99, 15.0])
    idx, e = render_stamps(x, y, np.full(4, 1000.0), 1.2, 120, 30)
    rows, cols = np.divmod(idx, 120)
    for xi, yi in zip(x, y):
        m = np.hypot(cols - xi, rows - yi) < 8
        assert math.isclose(e[m].sum(), 1000.0, rel_tol=1e-5)
        assert abs((e[m] * cols[m]).sum() / e[m].sum() - xi) < 1e-4
        assert abs((e[m] * rows[m]).sum() / e[m].sum() - yi) < 1e-4


def test_saturation_clips_at_full_well_and_adc():
    z = true_zenith_icrs(T_NS, **SITE)
    ra, dec = radec_of(z)
    f = render_frame(scene(), CAM, QUIET, np.random.default_rng(5), catalog=one_star_catalog(ra, dec, -1.0))
    assert f.saturated[0]
    r, c = int(round(f.y_px[0])), int(round(f.x_px[0]))
    full_well_adu = 4 * (QUIET.bias_counts + QUIET.full_well_e / QUIET.gain_e_per_count)
    assert f.image[r, c] >= full_well_adu - 4 * 4 * QUIET.read_noise_e / QUIET.gain_e_per_count
    assert f.image.max() <= QUIET.max_adu16
    # Daylight: every pixel at the well limit, nothing wraps around.
    day = render_frame(scene(sky_mag_per_arcsec2=4.0), CAM, QUIET, np.random.default_rng(5), mag_limit_g=-5.0)
    assert day.image.min() > 0.99 * full_well_adu and day.image.max() <= QUIET.max_adu16


def test_same_seed_same_image_and_hot_pixels_fixed():
    s = scene(enu_R_cam=enu_R_cam_from(10, 30, 5))
    sensor = SensorModel(hot_pixel_fraction=1e-4, hot_pixel_mean_e_per_s=20000.0)
    a = render_frame(s, CAM, sensor, np.random.default_rng(11), mag_limit_g=7.0)
    b = render_frame(s, CAM, sensor, np.random.default_rng(11), mag_limit_g=7.0)
    c = render_frame(s, CAM, sensor, np.random.default_rng(12), mag_limit_g=7.0)
    assert np.array_equal(a.image, b.image)
    assert not np.array_equal(a.image, c.image)
    # The hot-pixel pattern belongs to the sensor, not to the frame's generator.
    index, rate_e_per_s = hot_pixel_pattern(sensor, CAM.width_px, CAM.height_px)
    assert len(index) == round(1e-4 * 800 * 600)
    strong = index[rate_e_per_s * s.exposure_s > 2000.0]
    assert len(strong) > 20
    level = 4 * (sensor.bias_counts + 1000.0 / sensor.gain_e_per_count)
    assert np.all(a.image.flat[strong] > level) and np.all(c.image.flat[strong] > level)


# --- atmosphere and motion ---------------------------------------------------------------


def test_refraction_lifts_stars_by_58_arcsec_tan_z():
    r = enu_R_cam_from(45.0, 120.0, 0.0)
    common = dict(enu_R_cam=r, temperature_C=10.0, relative_humidity=0.0, wavelength_um=0.6)
    dry = render_frame(scene(pressure_hpa=0.0, **common), CAM, QUIET, np.random.default_rng(0), mag_limit_g=5.5)
    wet = render_frame(scene(pressure_hpa=1013.25, **common), CAM, QUIET, np.random.default_rng(0), mag_limit_g=5.5)
    assert np.array_equal(dry.source_id, wet.source_id) and len(dry) > 20
    tan_z = np.tan(np.radians(90.0 - dry.alt_deg))
    lift_arcsec = (wet.alt_deg - dry.alt_deg) * 3600.0
    moderate = tan_z < 2.0  # 58" tan z is the leading term; higher order grows below ~30 deg altitude
    assert moderate.sum() > 10
    coeff = lift_arcsec[moderate] / tan_z[moderate]
    assert np.all(np.abs(coeff - 58.0) < 0.03 * 58.0)
    daz = (wet.az_deg - dry.az_deg + 180.0) % 360.0 - 180.0
    assert np.max(np.abs(daz * 3600.0 * np.cos(np.radians(dry.alt_deg)))) < 0.01
    # In the image the shift points at the zenith's image point (vertical circles
    # project to lines through it).
    up = wet.up_cam
    zenith_px = np.array([CAM.fx_px * up[0] / up[2] + CAM.cx_px, CAM.fy_px * up[1] / up[2] + CAM.cy_px])
    shift = wet.xy_px - dry.xy_px
    to_zenith = zenith_px - dry.xy_px
    cos_angle = (shift * to_zenith).sum(axis=1) / np.hypot(*shift.T) / np.hypot(*to_zenith.T)
    assert np.all(cos_angle > 0.9999)


def test_motion_smear_trails_with_mid_exposure_truth():
    z = true_zenith_icrs(T_NS, **SITE)
    ra, dec = radec_of(z)
    omega = np.array([0.02, 0.0, 0.0])  # about +x_cam: the image moves along y, 0.02*0.5*900 = 9 px
    s = scene(angular_velocity_cam_rad_s=omega, pressure_hpa=0.0)
    f = render_frame(s, CAM, QUIET, np.random.default_rng(6), catalog=one_star_catalog(ra, dec + 0.5, 2.5))
    assert f.n_substeps >= 8  # 9 px at one PSF sigma (1.2 px) per sub-step
    still = render_frame(scene(pressure_hpa=0.0), CAM, QUIET, np.random.default_rng(6), catalog=one_star_catalog(ra, dec + 0.5, 2.5))
    assert math.hypot(f.x_px[0] - still.x_px[0], f.y_px[0] - still.y_px[0]) < 1e-9
    bg_adu = 4 * (QUIET.bias_counts + f.background_e_per_px / QUIET.gain_e_per_count)
    x, y, _ = window_centroid(f.image, f.x_px[0], f.y_px[0], 10, bg_adu)
    assert math.hypot(x - f.x_px[0], y - f.y_px[0]) < 0.1
    r0, c0 = int(round(f.y_px[0])), int(round(f.x_px[0]))
    win = f.image[r0 - 10 : r0 + 11, c0 - 10 : c0 + 11].astype(float) - bg_adu
    rows, cols = np.mgrid[-10:11, -10:11]
    var_y = (win * (rows - (y - r0)) ** 2).sum() / win.sum()
    var_x = (win * (cols - (x - c0)) ** 2).sum() / win.sum()
    # A uniform 9 px trail adds 9^2/12 = 6.75 px^2 along y only.
    assert abs(var_x - 1.2**2) < 0.3 and abs(var_y - var_x - 6.75) < 1.0


def test_cloud_attenuates_starlight():
    s = scene(enu_R_cam=enu_R_cam_from(5, 0, 0))
    clear = render_frame(s, CAM, QUIET, np.random.default_rng(0), mag_limit_g=6.0)
    haze = render_frame(scene(enu_R_cam=s.enu_R_cam, cloud_cover_fraction=1.0, cloud_transmission=0.5), CAM, QUIET,
                        np.random.default_rng(0), mag_limit_g=6.0)
    assert np.allclose(haze.flux_e, 0.5 * clear.flux_e)
    patchy = render_frame(scene(enu_R_cam=s.enu_R_cam, cloud_cover_fraction=0.5, cloud_seed=3), CAM, QUIET,
                          np.random.default_rng(0), mag_limit_g=6.0)
    blocked = patchy.flux_e < 0.5 * clear.flux_e
    assert 0.3 < blocked.mean() < 0.7


# --- planetarium style -----------------------------------------------------------------


def test_planetarium_frame_shares_the_geometry():
    s = scene(enu_R_cam=enu_R_cam_from(15, 300, 40))
    p = render_planetarium(s, CAM, PlanetariumStyle(mag_limit_g=6.0))
    f = render_frame(s, CAM, QUIET, np.random.default_rng(0), mag_limit_g=6.0)
    assert p.image.dtype == np.uint8 and p.image.shape == (600, 800, 3)
    common, ip, jf = np.intersect1d(p.source_id, f.source_id, return_indices=True)
    assert len(common) > 100 and set(p.source_id[p.in_image]) == set(f.source_id[f.in_image])
    assert np.allclose(p.xy_px[ip], f.xy_px[jf], atol=1e-9)
    # The disc of the brightest isolated star is centred on its truth position.
    lum = p.image.astype(float).mean(axis=2) - np.mean(PlanetariumStyle().background_rgb)
    for i in np.flatnonzero(p.in_image)[:20]:
        others = np.hypot(p.x_px - p.x_px[i], p.y_px - p.y_px[i])
        if np.sort(others)[1] > 25 and 10 < p.x_px[i] < 790 and 10 < p.y_px[i] < 590:
            x, y, _ = window_centroid(lum, p.x_px[i], p.y_px[i], 9, 0.0)
            assert math.hypot(x - p.x_px[i], y - p.y_px[i]) < 0.05
            assert p.image[int(round(p.y_px[i])), int(round(p.x_px[i]))].max() > 200
            break
    else:
        pytest.fail("no isolated bright star in the planetarium frame")


# --- defaults and refusals ---------------------------------------------------------------


def test_asi178_defaults():
    cam = asi178mm_16mm_camera()
    assert (cam.width_px, cam.height_px) == (3096, 2080)
    assert math.isclose(cam.fx_px, 6666.7, abs_tol=0.05)
    sensor = SensorModel()
    assert math.isclose(sensor.plate_scale_arcsec_per_px, 30.94, abs_tol=0.01)
    assert 5e5 < sensor.zero_point_e_per_s < 1.5e6  # G = 0 through an 8 mm aperture
    assert sensor.max_adu16 == 65532


@pytest.mark.parametrize(
    "kw, words",
    [
        (dict(enu_R_cam=np.diag([1.0, 1.0, 1.1])), "not a rotation"),
        (dict(enu_R_cam=np.diag([1.0, 1.0, -1.0])), "det -1"),
        (dict(enu_R_cam=np.eye(2)), "shape"),
        (dict(latitude_deg=float("nan")), "latitude_deg"),
        (dict(latitude_deg=95.0), "latitude_deg"),
        (dict(t_utc_ns=1.7e18), "integer ns"),
        (dict(exposure_s=0.0), "exposure_s"),
        (dict(relative_humidity=50.0), "fraction"),
        (dict(angular_velocity_cam_rad_s=[0.0, 0.1]), "angular_velocity"),
        (dict(pressure_hpa=-1.0), "pressure_hpa"),
    ],
)
def test_bad_scene_is_refused(kw, words):
    with pytest.raises(InputError, match=words):
        scene(**kw)


def test_bad_render_arguments_are_refused():
    with pytest.raises(InputError, match="Generator"):
        render_frame(scene(), CAM, QUIET, 42)
    with pytest.raises(InputError, match="CameraModel"):
        render_frame(scene(), "asi178", QUIET, np.random.default_rng(0))
    with pytest.raises(InputError, match="mag_limit_g"):
        render_frame(scene(), CAM, QUIET, np.random.default_rng(0), mag_limit_g=float("nan"))
    with pytest.raises(InputError, match="psf_sigma_px"):
        SensorModel(psf_sigma_px=0.0)
    with pytest.raises(InputError, match="finite angles"):
        enu_R_cam_from(float("nan"), 0.0, 0.0)
