"""Plate solvers on synthetic frames made from the bundled catalogue.

Frames: catalogue stars at the observation epoch projected through a known
camera and rotation (``CameraModel.rays_cam_to_pixels``), plus centroid noise,
missing stars and false detections; no image rendering. The expected attitude
is the simulation truth; tolerances follow from 0.1 px noise at 31"/px over
the ~3000 stars to G = 9 in a 26 x 18 deg field: across the boresight
0.1 px x 31"/px / sqrt(N) ~ 0.06", in roll 0.1 px / (r_rms ~ 1080 px x sqrt(N))
~ 0.35" (1-sigma). Hence "< 1 arcsec" on the whole rotation, and every axis
within 4 sigma of the reported covariance.
"""

from __future__ import annotations

import warnings

import erfa
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from starfusion.camera import CameraModel
from starfusion.catalog import StarCatalog, load_catalog
from starfusion.errors import DependencyMissingError, InputError
from starfusion.solvers import astrometry_net
from starfusion.solvers.astrometry_net import AstrometryNetSolver, check_installed, write_xylist
from starfusion.solvers.base import PlateSolution
from starfusion.solvers.epoch import (
    MAS_TO_RAD,
    catalog_at_epoch,
    jyear_from_utc_ns,
    has_proper_motion,
    propagate_unit_vectors,
    radec_to_unit,
)
from starfusion.solvers.refit import RAD_TO_ARCSEC
from starfusion.solvers.tetra3 import EPOCH_TOLERANCE_YEARS, TetraSolver, build_tetra3_database, database_epoch_jyear
from starfusion.stars import StarList
from starfusion.timeutil import parse_utc_ns

W, H, F = 3096, 2080, 6666.7  # ZWO ASI178MM + 16 mm lens: 26.1 x 17.7 deg
T_NS = parse_utc_ns("2026-03-01T22:00:00Z")
CAMERA = CameraModel.from_focal(W, H, F, cx_px=1550.0, cy_px=1037.0, dist_coeffs=(-0.01, 0.0, 0.0, 0.0, 0.0))


@pytest.fixture(scope="session")
def catalog() -> StarCatalog:
    return load_catalog()


@pytest.fixture(scope="session")
def sky(catalog):
    return catalog_at_epoch(catalog, jyear_from_utc_ns(T_NS))


@pytest.fixture(scope="session")
def small_db(tmp_path_factory):
    """FOV 20-30 deg, stars to mag 6: builds in about a second."""
    messages: list[str] = []
    path = tmp_path_factory.mktemp("tetra3") / "db.bin"
    info = build_tetra3_database(20.0, 30.0, 2026.0, path, progress=messages.append, star_max_magnitude=6.0)
    return info, messages


def make_frame(sky, seed: int, camera: CameraModel = CAMERA, mag_limit: float = 9.0, noise_px: float = 0.1, n_false: int = 15):
    """Synthetic detections; returns (stars, icrs_R_cam_true, catalogue row per star or -1 for false ones)."""
    rng = np.random.default_rng(seed)
    R = Rotation.random(random_state=seed).as_matrix()
    rows = sky.cone(R[:, 2], 17.0, mag_limit=mag_limit)
    v = sky.dirs_icrs[rows] @ R
    rows, v = rows[v[:, 2] > 0], v[v[:, 2] > 0]
    px = camera.rays_cam_to_pixels(v)
    inside = (px[:, 0] >= 0) & (px[:, 0] <= W - 1) & (px[:, 1] >= 0) & (px[:, 1] <= H - 1)
    inside &= rng.random(len(px)) > 0.05  # 5 % missed
    rows, px = rows[inside], px[inside] + rng.normal(0.0, noise_px, (inside.sum(), 2))
    flux = 10 ** (-0.4 * (sky.mag_g[rows] + rng.normal(0.0, 0.3, len(rows))))  # sensor band != G
    fake = np.column_stack((rng.uniform(0, W - 1, n_false), rng.uniform(0, H - 1, n_false)))
    xy = np.vstack((px, fake))
    flux = np.concatenate((flux, rng.uniform(0.0, flux.max(), n_false)))  # hot pixels can be bright
    truth = np.concatenate((rows, -np.ones(n_false, dtype=int)))
    order = np.argsort(-flux)
    n = len(xy)
    stars = StarList(
        x_px=xy[order, 0],
        y_px=xy[order, 1],
        flux_adu=flux[order],
        snr=np.full(n, 50.0),
        sigma_px=np.full(n, noise_px),
        saturated=np.zeros(n, dtype=bool),
        width_px=W,
        height_px=H,
        background_adu=0.0,
        background_sigma_adu=1.0,
    )
    return stars, R, truth[order]


def subset(stars: StarList, idx) -> StarList:
    return StarList(
        stars.x_px[idx], stars.y_px[idx], stars.flux_adu[idx], stars.snr[idx], stars.sigma_px[idx],
        stars.saturated[idx], stars.width_px, stars.height_px, stars.background_adu, stars.background_sigma_adu,
    )  # fmt: skip


def check_solution(sol: PlateSolution, R_true: np.ndarray, truth: np.ndarray, sky) -> np.ndarray:
    assert sol.ok, sol.reason
    e = Rotation.from_matrix(R_true.T @ sol.icrs_R_cam).as_rotvec() * RAD_TO_ARCSEC
    sd = np.sqrt(np.diag(sol.attitude_cov_rad2)) * RAD_TO_ARCSEC
    # across the boresight (what a zenith fix needs) < 1"; roll is weaker in a
    # 26 deg field and is held to its stated sigma
    assert np.linalg.norm(e[:2]) < 1.0, (e, sd)
    assert np.all(np.abs(e) < 4.0 * sd), (e, sd)
    # Every match is the right star (or its unresolved companion, < 5" = 0.16 px
    # away, when the frame generator dropped the other) and no false detection was used.
    t = truth[sol.matched_star_index]
    assert np.all(t >= 0)
    sep = np.linalg.norm(np.cross(sky.dirs_icrs[sol.matched_catalog_index], sky.dirs_icrs[t]), axis=1) * RAD_TO_ARCSEC
    assert np.all(sep < 5.0)
    assert np.mean(sol.matched_catalog_index == t) > 0.995  # the rest: companions < 5" (checked above)
    # Most real detections are used; blends with a < 2.5 mag fainter neighbour are not.
    assert sol.stars_matched > 0.85 * np.sum(sky.catalog.precise[truth[truth >= 0]])
    assert np.all(sky.catalog.precise[sol.matched_catalog_index])
    ra, dec = sky.ra_dec_deg(sol.matched_catalog_index)
    np.testing.assert_allclose(sol.matched_ra_deg, ra)
    np.testing.assert_allclose(sol.matched_dec_deg, dec)
    # The principal point is held (not fitted by default).
    assert (sol.camera.cx_px, sol.camera.cy_px) == (CAMERA.cx_px, CAMERA.cy_px)
    return e


# ------------------------------------------------------------------ epoch


def test_jyear_from_utc_ns():
    assert jyear_from_utc_ns(parse_utc_ns("2000-01-01T12:00:00Z")) == pytest.approx(2000.0, abs=1e-12)
    # 2000-2015 hold 4 leap days, so 16 Julian years later is again 1 January, noon.
    assert jyear_from_utc_ns(parse_utc_ns("2016-01-01T12:00:00Z")) == pytest.approx(2016.0, abs=1e-9)
    assert jyear_from_utc_ns(parse_utc_ns("2016-07-02T03:00:00Z")) == pytest.approx(2016.5, abs=1e-9)
    with pytest.raises(Exception):
        jyear_from_utc_ns(2.5e18)


def test_propagation_matches_erfa_pmsafe():
    # Barnard's star, 61 Cyg A, and slow stars; linear space motion with zero parallax and RV.
    ra = np.array([269.45, 316.73, 10.0, 200.0, 88.0])
    dec = np.array([4.74, 38.75, -60.0, 89.5, -0.5])
    pmra = np.array([-801.6, 4164.2, 25.0, -300.0, 3.0])  # mas/yr, with cos(dec)
    pmdec = np.array([10362.4, 3249.9, -40.0, 150.0, 1.0])
    dt = 10.0
    ours = propagate_unit_vectors(ra, dec, pmra, pmdec, dt)
    r, d = np.radians(ra), np.radians(dec)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # pmsafe notes that it raised the zero parallax
        r2, d2, *_ = erfa.pmsafe(
            r, d, pmra * MAS_TO_RAD / np.cos(d), pmdec * MAS_TO_RAD, np.zeros(5), np.zeros(5),
            2457389.0, 0.0, 2457389.0 + dt * 365.25, 0.0,
        )  # fmt: skip
    ref = radec_to_unit(np.degrees(r2), np.degrees(d2))
    sep_arcsec = np.linalg.norm(np.cross(ours, ref), axis=1) * RAD_TO_ARCSEC
    assert sep_arcsec.max() < 1e-3
    moved = np.linalg.norm(np.cross(ours, radec_to_unit(ra, dec)), axis=1) * RAD_TO_ARCSEC
    np.testing.assert_allclose(moved, np.hypot(pmra, pmdec) * 1e-3 * dt, rtol=1e-6)


def test_proper_motion_applied_when_present():
    n = 1000
    rng = np.random.default_rng(0)
    base = dict(
        source_id=np.arange(1, n + 1), ra_deg=rng.uniform(0, 360, n), dec_deg=rng.uniform(-90, 90, n),
        mag_g=np.sort(rng.uniform(5, 10, n)),
    )  # fmt: skip
    none = StarCatalog(**base, pmra_mas_yr=np.zeros(n), pmdec_mas_yr=np.zeros(n))
    real = StarCatalog(**base, pmra_mas_yr=rng.normal(0, 30, n), pmdec_mas_yr=rng.normal(0, 30, n))
    assert has_proper_motion(real) and not has_proper_motion(none)
    moved = catalog_at_epoch(real, 2026.0)
    assert moved.proper_motion_applied and moved.position_epoch_jyear == 2026.0
    shift = np.linalg.norm(np.cross(moved.dirs_icrs, radec_to_unit(real.ra_deg, real.dec_deg)), axis=1) * RAD_TO_ARCSEC
    np.testing.assert_allclose(shift, np.hypot(real.pmra_mas_yr, real.pmdec_mas_yr) * 1e-2, rtol=1e-6)
    kept = catalog_at_epoch(none, 2026.0)
    assert not kept.proper_motion_applied and kept.position_epoch_jyear == 2016.0
    np.testing.assert_allclose(kept.dirs_icrs, radec_to_unit(none.ra_deg, none.dec_deg))
    assert database_epoch_jyear(2026.3, real) == 2026.0
    assert database_epoch_jyear(2026.3, none) == 2016.0
    # one database per 10-year span about the catalogue epoch: a new year builds none,
    # and no observation is more than EPOCH_TOLERANCE_YEARS from its database's epoch
    assert {database_epoch_jyear(y, real) for y in (2021.1, 2024.0, 2027.0, 2030.9)} == {2026.0}
    for y in np.linspace(1890.0, 2110.0, 441):
        assert abs(database_epoch_jyear(y, real) - y) <= EPOCH_TOLERANCE_YEARS


def test_cone_query_matches_brute_force(sky):
    c = radec_to_unit([123.0], [-35.0])[0]
    idx = sky.cone(c, 12.0, mag_limit=9.0)
    ang = np.degrees(np.arccos(np.clip(sky.dirs_icrs @ c, -1, 1)))
    brute = np.flatnonzero((ang <= 12.0) & (sky.mag_g <= 9.0))
    np.testing.assert_array_equal(idx, brute)
    assert np.all(np.diff(sky.mag_g[idx]) >= 0)  # brightest first
    rows = np.array([5, 1000, 400000])
    np.testing.assert_array_equal(sky.index_of_source_id(sky.catalog.source_id[rows]), rows)
    assert sky.index_of_source_id([12345])[0] == -1
    np.testing.assert_array_equal(sky.nearest(sky.dirs_icrs[rows], 1.0), rows)


# ------------------------------------------------------------------ tetra3rs


def test_database_build_and_reuse(small_db, tmp_path):
    info, messages = small_db
    assert info.path.exists() and info.size_bytes == info.path.stat().st_size
    assert info.num_stars > 1000 and info.num_patterns > 10000
    assert info.fov_min_deg == pytest.approx(20.0) and info.fov_max_deg == pytest.approx(30.0, abs=1e-4)
    assert info.build_time_s > 0 and len(messages) == 2 and "building" in messages[0]
    again = build_tetra3_database(20.0, 30.0, 2026.0, info.path, progress=messages.append)
    assert np.isnan(again.build_time_s) and len(messages) == 2  # reused, not rebuilt


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_tetra3_solves_wide_field_below_one_arcsec(small_db, sky, seed):
    stars, R, truth = make_frame(sky, seed)
    solver = TetraSolver(database_path=small_db[0].path)
    sol = solver.solve(stars, CAMERA, T_NS)
    check_solution(sol, R, truth, sky)
    assert sol.solver == "tetra3rs"
    assert sol.false_match_probability < 1e-7
    assert sol.solver_stars_matched < sol.stars_matched  # the re-match added stars
    assert sol.catalog_epoch_jyear == sky.position_epoch_jyear
    assert sol.fitted_parameters == ("focal_scale", "k1")
    assert sol.centroid_sigma_scale == pytest.approx(1.0, abs=0.15)
    assert 0 < sol.solve_time_ms < 5000


def test_tetra3_with_focal_length_off(small_db, sky):
    stars, R, truth = make_frame(sky, 3)
    off = CameraModel(W, H, F * 1.01, F * 1.01, CAMERA.cx_px, CAMERA.cy_px, (0.0,) * 5)
    sol = TetraSolver(database_path=small_db[0].path).solve(stars, off, T_NS)
    assert sol.ok, sol.reason
    assert sol.camera.fx_px == pytest.approx(F, rel=1e-4)
    assert sol.camera.dist_coeffs[0] == pytest.approx(-0.01, abs=1e-3)
    e = Rotation.from_matrix(R.T @ sol.icrs_R_cam).as_rotvec() * RAD_TO_ARCSEC
    assert np.linalg.norm(e) < 1.0


def test_tetra3_refuses_random_centroids(small_db):
    rng = np.random.default_rng(7)
    n = 300
    stars = StarList(
        rng.uniform(0, W - 1, n), rng.uniform(0, H - 1, n), rng.uniform(1, 100, n), np.full(n, 20.0),
        np.full(n, 0.2), np.zeros(n, bool), W, H, 0.0, 1.0,
    )  # fmt: skip
    sol = TetraSolver(database_path=small_db[0].path).solve(stars, CAMERA, T_NS)
    assert sol.status == "refused" and not sol.ok
    assert "no match" in sol.reason
    assert sol.icrs_R_cam is None and np.isfinite(sol.solve_time_ms)


def test_tetra3_refuses_too_few_stars(small_db, sky):
    stars, R, truth = make_frame(sky, 4)
    sol = TetraSolver(database_path=small_db[0].path).solve(subset(stars, np.arange(5)), CAMERA, T_NS)
    assert sol.status == "refused" and "too few stars" in sol.reason


def test_tetra3_input_errors(small_db, sky):
    stars, R, truth = make_frame(sky, 5, n_false=0)
    with pytest.raises(InputError, match="camera is"):
        TetraSolver(database_path=small_db[0].path).solve(stars, CameraModel.from_focal(1000, 800, 2000), T_NS)
    with pytest.raises(InputError, match="outside the solver"):
        TetraSolver(fov_min_deg=5, fov_max_deg=15).solve(stars, CAMERA, T_NS)


def test_tetra3_default_cache(tmp_path, monkeypatch, sky):
    monkeypatch.setenv("STARFUSION_CACHE_DIR", str(tmp_path))
    messages: list[str] = []
    stars, R, truth = make_frame(sky, 6)
    kw = dict(fov_min_deg=20, fov_max_deg=30, star_max_magnitude=6.0, progress=messages.append)
    sol = TetraSolver(**kw).solve(stars, CAMERA, T_NS)
    assert sol.ok, sol.reason
    epoch = database_epoch_jyear(jyear_from_utc_ns(T_NS), sky.catalog)
    assert (tmp_path / f"tetra3rs_fov20-30_mag6_ep{epoch:.0f}.bin").exists()
    assert len(messages) == 2
    TetraSolver(**kw).solve(stars, CAMERA, T_NS)  # a new solver finds the cached file
    assert len(messages) == 2


# ------------------------------------------------------------------ astrometry.net


def test_xylist_is_one_based(tmp_path):
    from astropy.io import fits

    stars = StarList(
        np.array([0.0, 10.5]), np.array([0.0, 20.25]), np.array([5.0, 9.0]), np.ones(2), np.ones(2),
        np.zeros(2, bool), W, H, 0.0, 1.0,
    )  # fmt: skip
    write_xylist(tmp_path / "f.xyls", stars, np.array([1, 0]))
    with fits.open(tmp_path / "f.xyls") as h:
        np.testing.assert_allclose(h[1].data["X"], [11.5, 1.0])
        np.testing.assert_allclose(h[1].data["Y"], [21.25, 1.0])
        assert h[1].header["IMAGEW"] == W and h[1].header["IMAGEH"] == H


def test_astrometry_missing_is_a_typed_error(monkeypatch):
    monkeypatch.setattr(astrometry_net.shutil, "which", lambda name: None)
    with pytest.raises(DependencyMissingError, match="tools/install_astrometry.sh"):
        AstrometryNetSolver().solve(None, CAMERA, T_NS)  # type: ignore[arg-type]


def _astrometry_available() -> str:
    try:
        check_installed()
    except DependencyMissingError as exc:
        return str(exc)
    return ""


@pytest.mark.skipif(bool(_astrometry_available()), reason=f"astrometry.net not installed: {_astrometry_available()}")
def test_astrometry_net_solves_wide_field_below_one_arcsec(sky):
    stars, R, truth = make_frame(sky, 8)
    sol = AstrometryNetSolver().solve(stars, CAMERA, T_NS)
    check_solution(sol, R, truth, sky)
    assert sol.solver == "astrometry"
    assert sol.false_match_probability < 1e-9
    assert sol.catalog_epoch_jyear == sky.position_epoch_jyear


@pytest.mark.skipif(bool(_astrometry_available()), reason="astrometry.net not installed")
def test_astrometry_net_refuses_random_centroids():
    rng = np.random.default_rng(9)
    n = 200
    stars = StarList(
        rng.uniform(0, W - 1, n), rng.uniform(0, H - 1, n), rng.uniform(1, 100, n), np.full(n, 20.0),
        np.full(n, 0.2), np.zeros(n, bool), W, H, 0.0, 1.0,
    )  # fmt: skip
    sol = AstrometryNetSolver(time_limit_s=5).solve(stars, CAMERA, T_NS)
    assert sol.status == "refused" and "no match" in sol.reason
