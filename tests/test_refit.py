"""Refit (starfusion.solvers.refit): pure math on synthetic star fields.

Truth comes from the simulation: catalogue directions are made by rotating
rays of a known camera, so every expected value is known exactly. Tolerances
follow from the noise: 0.1 px at 31"/px over ~1000 stars spread over the
field gives ~0.1" across the boresight and ~0.5" in roll (1-sigma).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from starfusion.camera import CameraModel
from starfusion.errors import InputError
from starfusion.solvers.refit import (
    RAD_TO_ARCSEC,
    RefitError,
    RefitOptions,
    _distort,
    angular_residuals_arcsec,
    fit_matched_stars,
    kabsch_rotation,
    match_catalog_stars,
    pixels_to_rays,
    project_to_pixels,
    refine_solution,
    undistort_normalized,
)
from starfusion.stars import StarList

W, H, F = 3096, 2080, 6666.7  # ZWO ASI178MM + 16 mm lens


def star_list(xy: np.ndarray, sigma_px: float | np.ndarray = 0.1) -> StarList:
    n = len(xy)
    sig = np.broadcast_to(np.asarray(sigma_px, dtype=float), (n,)).copy()
    return StarList(
        x_px=xy[:, 0].copy(),
        y_px=xy[:, 1].copy(),
        flux_adu=np.ones(n),
        snr=np.full(n, 50.0),
        sigma_px=sig,
        saturated=np.zeros(n, dtype=bool),
        width_px=W,
        height_px=H,
        background_adu=0.0,
        background_sigma_adu=1.0,
    )


def synthetic_field(seed: int, true_camera: CameraModel, n_catalog: int = 3000, mag_limit: float = 8.5, noise_px: float = 0.1):
    """Catalogue of random directions around a random boresight; detections of the bright ones.

    Returns (stars, icrs_R_cam_true, dirs_ref, mag, catalog_row_of_star).
    """
    rng = np.random.default_rng(seed)
    icrs_R_cam = Rotation.random(random_state=seed).as_matrix()
    # Directions behind pixels slightly beyond the image, so the border is populated.
    xy = np.column_stack((rng.uniform(-60, W + 60, n_catalog), rng.uniform(-60, H + 60, n_catalog)))
    dirs_ref = pixels_to_rays(true_camera, xy) @ icrs_R_cam.T
    mag = rng.uniform(2.0, 10.0, n_catalog)
    px = true_camera.rays_cam_to_pixels(dirs_ref @ icrs_R_cam)
    seen = (px[:, 0] >= 0) & (px[:, 0] <= W - 1) & (px[:, 1] >= 0) & (px[:, 1] <= H - 1) & (mag < mag_limit)
    rows = np.flatnonzero(seen)
    rows = rows[np.argsort(mag[rows])]  # detections brightest first
    det = px[rows] + rng.normal(0.0, noise_px, (len(rows), 2))
    return star_list(det), icrs_R_cam, dirs_ref, mag, rows


def rotation_error_arcsec(R_true: np.ndarray, R_est: np.ndarray) -> np.ndarray:
    """Small rotation e (camera frame) with R_est = R_true Exp(e), in arcsec."""
    return Rotation.from_matrix(R_true.T @ R_est).as_rotvec() * RAD_TO_ARCSEC


def test_kabsch_recovers_rotation_exactly():
    rng = np.random.default_rng(1)
    R = Rotation.random(random_state=1).as_matrix()
    cam = rng.normal(size=(20, 3))
    cam /= np.linalg.norm(cam, axis=1, keepdims=True)
    est = kabsch_rotation(cam, cam @ R.T)
    assert np.abs(rotation_error_arcsec(R, est)).max() < 1e-9
    assert np.linalg.det(est) == pytest.approx(1.0)


def test_undistort_inverts_opencv_distortion():
    rng = np.random.default_rng(2)
    x, y = rng.uniform(-0.25, 0.25, 500), rng.uniform(-0.17, 0.17, 500)
    dist = (-0.05, 0.02, 1e-4, -2e-4, 0.003)
    xd, yd = _distort(x, y, np.array(dist))
    xu, yu = undistort_normalized(xd, yd, dist)
    assert np.abs(xu - x).max() < 1e-12 and np.abs(yu - y).max() < 1e-12


def test_projection_matches_camera_model():
    cam = CameraModel.from_focal(W, H, F, dist_coeffs=(-0.03, 0.01, 0.0, 0.0, 0.0))
    rng = np.random.default_rng(3)
    xy = np.column_stack((rng.uniform(0, W - 1, 100), rng.uniform(0, H - 1, 100)))
    rays = pixels_to_rays(cam, xy)
    back, front = project_to_pixels(cam, np.eye(3), rays)
    assert front.all()
    assert np.abs(back - xy).max() < 1e-8
    assert np.abs(cam.rays_cam_to_pixels(rays) - xy).max() < 1e-8
    assert np.abs(angular_residuals_arcsec(cam, np.eye(3), xy, rays)).max() < 1e-6


def test_refit_recovers_focal_length_k1_and_attitude():
    true_cam = CameraModel.from_focal(W, H, F, dist_coeffs=(-0.03, 0.0, 0.0, 0.0, 0.0))
    stars, R, dirs, mag, rows = synthetic_field(10, true_cam)
    start_cam = CameraModel.from_focal(W, H, F * 1.005)  # 0.5 % focal error, no distortion
    R0 = R @ Rotation.from_rotvec([2e-4, -1e-4, 3e-4]).as_matrix()  # ~1' off
    pairs = (np.arange(40), rows[:40])
    res = refine_solution(stars, start_cam, dirs, np.arange(len(dirs)), R0, initial_pairs=pairs, catalog_mag=mag)

    assert res.fitted_parameters == ("focal_scale", "k1")
    assert res.camera.fx_px == pytest.approx(F, abs=0.2)  # 30 ppm; fitted sigma ~5 ppm
    assert res.camera.dist_coeffs[0] == pytest.approx(-0.03, abs=5e-4)
    # The re-match found (nearly) every detected star, not just the 40 given.
    assert len(res.star_index) > 0.95 * len(stars)
    np.testing.assert_array_equal(res.catalog_index, rows[res.star_index])
    e = rotation_error_arcsec(R, res.ref_R_cam)
    sd = np.sqrt(np.diag(res.attitude_cov_rad2)) * RAD_TO_ARCSEC
    assert np.linalg.norm(e) < 1.0
    assert np.all(np.abs(e) < 4 * sd)
    assert sd[0] < 0.2 and sd[1] < 0.2  # across the boresight
    assert res.sigma_scale == pytest.approx(1.0, abs=0.1)
    # rms of a 2-D residual with 0.1 px per axis at 30.9"/px
    assert res.rmse_arcsec == pytest.approx(0.1 * np.sqrt(2) * RAD_TO_ARCSEC / F, rel=0.1)


def test_refit_rejects_outliers():
    true_cam = CameraModel.from_focal(W, H, F)
    stars, R, dirs, mag, rows = synthetic_field(11, true_cam)
    xy = stars.xy_px.copy()
    rng = np.random.default_rng(11)
    bad = rng.choice(len(xy), 30, replace=False)
    xy[bad] += rng.choice([-1, 1], (30, 2)) * rng.uniform(1.5, 2.8, (30, 2))  # inside the match radius
    stars = star_list(xy)
    pairs_star = np.arange(40)
    pairs_row = rows[:40].copy()
    pairs_row[:3] = rows[[100, 101, 102]]  # three wrong identifications from the "solver"
    res = refine_solution(
        stars, true_cam, dirs, np.arange(len(dirs)), R, initial_pairs=(pairs_star, pairs_row), catalog_mag=mag
    )
    kept = set(res.star_index.tolist())
    assert not kept & set(bad.tolist())  # clipped, or outside the final 1 px match radius
    np.testing.assert_array_equal(res.catalog_index, rows[res.star_index])
    assert np.linalg.norm(rotation_error_arcsec(R, res.ref_R_cam)) < 1.0
    assert np.abs(res.residuals_px).max() < 0.6

    # The clip itself: all pairs given, the displaced ones are flagged.
    fit = fit_matched_stars(xy, stars.sigma_px, dirs[rows], true_cam, R)
    assert not fit.inlier[bad].any()
    assert fit.inlier.sum() > len(xy) - len(bad) - 0.01 * len(xy)


def test_covariance_is_consistent_with_errors():
    # Over independent noise draws, e^T C^-1 e has mean 3 (chi-square, 3 dof).
    true_cam = CameraModel.from_focal(W, H, F)
    chi2 = []
    for seed in range(20, 32):
        stars, R, dirs, mag, rows = synthetic_field(seed, true_cam, n_catalog=1500)
        res = refine_solution(
            stars, true_cam, dirs, np.arange(len(dirs)), R, initial_pairs=(np.arange(30), rows[:30]), catalog_mag=mag
        )
        e = rotation_error_arcsec(R, res.ref_R_cam) / RAD_TO_ARCSEC
        chi2.append(e @ np.linalg.solve(res.attitude_cov_rad2, e))
    assert 1.2 < np.mean(chi2) < 6.0


def test_tracking_mode_without_initial_pairs():
    true_cam = CameraModel.from_focal(W, H, F, dist_coeffs=(-0.01, 0.0, 0.0, 0.0, 0.0))
    stars, R, dirs, mag, rows = synthetic_field(12, true_cam)
    R0 = R @ Rotation.from_rotvec([0.0, 0.0, 5e-5]).as_matrix()  # 10" roll: < 1 px at the corners
    res = refine_solution(stars, true_cam, dirs, np.arange(len(dirs)), R0, catalog_mag=mag)
    assert np.linalg.norm(rotation_error_arcsec(R, res.ref_R_cam)) < 1.0


def test_too_few_matches_raise_refit_error():
    true_cam = CameraModel.from_focal(W, H, F)
    stars, R, dirs, mag, rows = synthetic_field(13, true_cam, n_catalog=40, mag_limit=4.0)
    assert len(stars) < 8
    with pytest.raises(RefitError, match="matched stars"):
        refine_solution(stars, true_cam, dirs, np.arange(len(dirs)), R, initial_pairs=(np.arange(len(stars)), rows))


def test_match_refuses_blends():
    cam = CameraModel.from_focal(W, H, F)
    xy = np.array([[500.0, 500.0], [502.0, 500.0], [1500.0, 1000.0]])  # first two 2 px apart
    dirs = pixels_to_rays(cam, xy)
    star, row = match_catalog_stars(xy[[0, 2]], cam, np.eye(3), dirs, 3.0, catalog_mag=np.array([6.0, 7.0, 6.0]))
    np.testing.assert_array_equal(row, [2])  # the pair is a blend; a 6 vs 7 mag neighbour biases the centroid
    star, row = match_catalog_stars(xy[[0, 2]], cam, np.eye(3), dirs, 3.0, catalog_mag=np.array([6.0, 9.5, 6.0]))
    np.testing.assert_array_equal(row, [0, 2])  # 3.5 mag fainter: harmless


def test_input_validation():
    cam = CameraModel.from_focal(W, H, F)
    stars, R, dirs, mag, rows = synthetic_field(14, cam, n_catalog=500)
    with pytest.raises(InputError, match="rotation"):
        refine_solution(stars, cam, dirs, np.arange(len(dirs)), 2 * R)
    with pytest.raises(InputError, match="reflection"):
        refine_solution(stars, cam, dirs, np.arange(len(dirs)), R @ np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(InputError, match="one label per vector"):
        refine_solution(stars, cam, dirs, np.arange(3), R)
    with pytest.raises(InputError, match="camera is"):
        refine_solution(stars, CameraModel.from_focal(W // 2, H // 2, F / 2), dirs, np.arange(len(dirs)), R)
    with pytest.raises(InputError, match="out of range"):
        refine_solution(stars, cam, dirs, np.arange(len(dirs)), R, initial_pairs=(np.array([0]), np.array([10**6])))


def test_principal_point_fit_when_requested():
    # With many stars over a wide, distorted field the principal point is
    # measurable, at the price of a much larger attitude covariance (it trades
    # against the rotation), which is why it is off by default.
    true_cam = CameraModel.from_focal(W, H, F, cx_px=1550.5, cy_px=1037.5, dist_coeffs=(-0.03, 0.0, 0.0, 0.0, 0.0))
    stars, R, dirs, mag, rows = synthetic_field(15, true_cam)
    start = CameraModel.from_focal(W, H, F, dist_coeffs=(-0.03, 0.0, 0.0, 0.0, 0.0))
    opts = RefitOptions(fit_principal_point=True)
    res = refine_solution(
        stars, start, dirs, np.arange(len(dirs)), R, initial_pairs=(np.arange(40), rows[:40]), catalog_mag=mag, options=opts
    )
    assert "cx_px" in res.fitted_parameters
    sig = dict(zip(res.fitted_parameters, res.parameter_sigma))
    assert abs(res.camera.cx_px - 1550.5) < 4 * sig["cx_px"]
    assert abs(res.camera.cy_px - 1037.5) < 4 * sig["cy_px"]
    e = rotation_error_arcsec(R, res.ref_R_cam)
    assert np.all(np.abs(e) < 4 * np.sqrt(np.diag(res.attitude_cov_rad2)) * RAD_TO_ARCSEC)
