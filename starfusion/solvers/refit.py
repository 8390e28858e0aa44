"""Plate refit: camera attitude (and focal length, distortion) from matched stars.

Pure math, no I/O. Both plate solvers call ``refine_solution``: they supply a
first rotation and their star matches; the refit then

1. fits ``ref_R_cam`` (plus focal length and k1 when enough stars) to those
   matches by weighted least squares in pixel space, rejecting outliers with an
   iterated clip on the whitened residuals;
2. projects every catalogue star of the field with the fitted model, associates
   the nearest detected star within a radius (mutual nearest, blends refused),
   and refits; this is done ``rematch_iterations`` times (default twice), so the
   final fit uses all detected stars that have a catalogue counterpart, not
   only the few the solver matched.

The reference frame ``ref`` is whatever frame the catalogue vectors are in
(astrometric ICRS at the observation epoch by default; apparent place later).

Model (conventions: docs/conventions.md): a catalogue direction ``v_ref`` maps
to ``v_cam = ref_R_cam.T @ v_ref`` and then to pixels through the pinhole
camera with OpenCV distortion (``CameraModel.rays_cam_to_pixels``). The
rotation is updated on the right, ``ref_R_cam = R0 @ Exp(dtheta)``, so the
attitude covariance is that of ``dtheta``: a small rotation in the camera frame.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from starfusion.camera import CameraModel
from starfusion.earth import RAD_TO_ARCSEC
from starfusion.errors import InputError, StarfusionError
from starfusion.stars import StarList
from starfusion.strapdown import so3_exp


# Fewest matches for which a parameter is fitted at all (below, it is held):
# focal scale and k1 need stars spread over the field to separate from the
# rotation; the principal point is nearly a rotation (1 px ~ 1/f rad), so it
# needs many stars and a wide field even to be tried.
_MIN_MATCHES_FOCAL = 10
_MIN_MATCHES_K1 = 30
_MIN_MATCHES_K2 = 60
_MIN_MATCHES_PRINCIPAL_POINT = 100


class RefitError(StarfusionError):
    """The refit could not produce an attitude (too few matches, degenerate geometry)."""


@dataclass(frozen=True)
class RefitOptions:
    """What the refit may adjust and how it matches and rejects stars.

    fit_focal / fit_k1 / fit_k2: fit a common focal scale (fx, fy keep their
    ratio) and the OpenCV radial coefficients, each only with enough matches
    (see the module constants). fit_principal_point: try cx, cy too; kept only
    if their fitted 1-sigma is below ``max_principal_point_sigma_px``.
    clip_sigma: outlier threshold on the whitened radial residual, in units of
    the robust residual scale (3.5 rejects 0.2 % of good stars).
    match_radius_px: association radius of the first re-match; later re-matches
    use 5x the fitted residual scale, at least 1 px and at most this value.
    candidate_factor: the re-match considers the brightest
    ``candidate_factor x len(stars)`` catalogue stars in the image (needs
    ``catalog_mag``), so faint catalogue stars cannot steal detections.
    blend_radius_px / blend_delta_mag: a match is refused when another
    catalogue star lies within the blend radius and is less than
    ``blend_delta_mag`` fainter (its light would bias the centroid).
    min_matches: fewer final matches raise ``RefitError``.
    sigma_floor_px: centroid sigmas below this are raised to it.
    """

    fit_focal: bool = True
    fit_k1: bool = True
    fit_k2: bool = False
    fit_principal_point: bool = False
    clip_sigma: float = 3.5
    match_radius_px: float = 3.0
    rematch_iterations: int = 2
    candidate_factor: float = 3.0
    blend_radius_px: float = 4.0
    blend_delta_mag: float = 2.5
    min_matches: int = 8
    sigma_floor_px: float = 0.02
    max_principal_point_sigma_px: float = 2.0
    max_clip_iterations: int = 10


@dataclass(frozen=True)
class RefitResult:
    """Refined attitude and camera.

    ref_R_cam: camera frame -> reference frame (the catalogue vectors' frame).
    camera: the camera with fitted focal length / distortion / principal point.
    star_index: rows of the StarList used in the final fit (inliers only).
    catalog_row: rows of ``catalog_dirs_ref`` they matched.
    catalog_index: ``catalog_index[catalog_row]`` (the caller's labels).
    residuals_px: (n, 2) measured minus predicted pixel position.
    residuals_arcsec: (n,) angle between the measured ray and the catalogue direction.
    attitude_cov_rad2: 3x3 covariance of the small rotation dtheta in the camera
    frame (ref_R_cam_true = ref_R_cam @ Exp(dtheta)), marginalised over the other
    fitted parameters and scaled by the fitted residual variance.
    sigma_scale: sqrt of the reduced chi-square: how much larger the real
    centroid scatter was than the StarList sigmas (1 = as stated).
    fitted_parameters / parameter_sigma: names of what was fitted besides the
    rotation ('focal_scale', 'k1', 'k2', 'cx_px', 'cy_px') and their 1-sigma
    (focal_scale is dimensionless: f = f0 (1 + s)).
    n_rejected: matches dropped as outliers in the final fit.
    """

    ref_R_cam: np.ndarray
    camera: CameraModel
    star_index: np.ndarray
    catalog_row: np.ndarray
    catalog_index: np.ndarray
    residuals_px: np.ndarray
    residuals_arcsec: np.ndarray
    attitude_cov_rad2: np.ndarray
    sigma_scale: float
    fitted_parameters: tuple[str, ...]
    parameter_sigma: tuple[float, ...]
    n_rejected: int

    @property
    def rmse_arcsec(self) -> float:
        r = self.residuals_arcsec
        return float(np.sqrt(np.mean(r * r))) if len(r) else float("nan")


# ---------------------------------------------------------------- geometry


def kabsch_rotation(dirs_cam: np.ndarray, dirs_ref: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Wahba's problem by SVD: the rotation ``ref_R_cam`` minimising sum w |v_ref - R v_cam|^2."""
    a = np.asarray(dirs_cam, dtype=np.float64).reshape(-1, 3)
    b = np.asarray(dirs_ref, dtype=np.float64).reshape(-1, 3)
    if len(a) != len(b) or len(a) < 2:
        raise InputError(f"Wahba fit needs at least 2 matched pairs of equal count, got {len(a)} and {len(b)}")
    w = np.ones(len(a)) if weights is None else np.asarray(weights, dtype=np.float64)
    B = (b * w[:, None]).T @ a
    U, _, Vt = np.linalg.svd(B)
    d = np.sign(np.linalg.det(U @ Vt))
    return U @ np.diag([1.0, 1.0, d]) @ Vt


def _distort(xn: np.ndarray, yn: np.ndarray, dist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    k1, k2, p1, p2, k3 = dist
    r2 = xn * xn + yn * yn
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = xn * radial + 2.0 * p1 * xn * yn + p2 * (r2 + 2.0 * xn * xn)
    yd = yn * radial + p1 * (r2 + 2.0 * yn * yn) + 2.0 * p2 * xn * yn
    return xd, yd


def undistort_normalized(xd: np.ndarray, yd: np.ndarray, dist_coeffs: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Invert the OpenCV distortion on normalised coordinates by fixed-point iteration."""
    dist = np.asarray(tuple(dist_coeffs) + (0.0,) * (5 - len(dist_coeffs)), dtype=np.float64)
    xn, yn = np.array(xd, dtype=np.float64), np.array(yd, dtype=np.float64)
    if not np.any(dist):
        return xn, yn
    for _ in range(30):
        k1, k2, p1, p2, k3 = dist
        r2 = xn * xn + yn * yn
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        dx = 2.0 * p1 * xn * yn + p2 * (r2 + 2.0 * xn * xn)
        dy = p1 * (r2 + 2.0 * yn * yn) + 2.0 * p2 * xn * yn
        xn_new, yn_new = (xd - dx) / radial, (yd - dy) / radial
        done = np.max(np.abs(xn_new - xn), initial=0.0) < 1e-13 and np.max(np.abs(yn_new - yn), initial=0.0) < 1e-13
        xn, yn = xn_new, yn_new
        if done:
            break
    return xn, yn


def pixels_to_rays(camera: CameraModel, xy_px: np.ndarray) -> np.ndarray:
    """(N, 2) pixels -> (N, 3) unit rays in the camera frame (numpy only, no OpenCV)."""
    xy = np.asarray(xy_px, dtype=np.float64).reshape(-1, 2)
    xd = (xy[:, 0] - camera.cx_px) / camera.fx_px
    yd = (xy[:, 1] - camera.cy_px) / camera.fy_px
    xn, yn = undistort_normalized(xd, yd, camera.dist_coeffs)
    rays = np.column_stack((xn, yn, np.ones_like(xn)))
    return rays / np.linalg.norm(rays, axis=1, keepdims=True)


def project_to_pixels(camera: CameraModel, ref_R_cam: np.ndarray, dirs_ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Catalogue directions -> pixels; returns (xy_px (N, 2), in_front (N,) bool)."""
    v = np.asarray(dirs_ref, dtype=np.float64).reshape(-1, 3) @ ref_R_cam
    front = v[:, 2] > 1e-6
    z = np.where(front, v[:, 2], 1.0)
    xd, yd = _distort(v[:, 0] / z, v[:, 1] / z, np.asarray(camera.dist_coeffs))
    xy = np.column_stack((camera.fx_px * xd + camera.cx_px, camera.fy_px * yd + camera.cy_px))
    return xy, front


def angular_residuals_arcsec(
    camera: CameraModel, ref_R_cam: np.ndarray, xy_px: np.ndarray, dirs_ref: np.ndarray
) -> np.ndarray:
    """Angle between each measured ray (rotated to ref) and its catalogue direction."""
    rays_ref = pixels_to_rays(camera, xy_px) @ ref_R_cam.T
    d = np.asarray(dirs_ref, dtype=np.float64).reshape(-1, 3)
    cross = np.linalg.norm(np.cross(rays_ref, d), axis=1)
    return np.arctan2(cross, np.sum(rays_ref * d, axis=1)) * RAD_TO_ARCSEC


# ---------------------------------------------------------------- fitting


@dataclass(frozen=True)
class _Model:
    """Parameter layout: [dtheta (3), then the fitted extras in ``names`` order]."""

    camera0: CameraModel
    R0: np.ndarray
    names: tuple[str, ...]

    def _intrinsics(self, p: np.ndarray) -> tuple[float, float, float, float, np.ndarray]:
        c = self.camera0
        fx, fy, cx, cy = c.fx_px, c.fy_px, c.cx_px, c.cy_px
        dist = np.array(c.dist_coeffs, dtype=np.float64)
        for name, val in zip(self.names, p[3:]):
            if name == "focal_scale":
                fx, fy = c.fx_px * (1.0 + val), c.fy_px * (1.0 + val)
            elif name == "k1":
                dist[0] += val
            elif name == "k2":
                dist[1] += val
            elif name == "cx_px":
                cx += val
            elif name == "cy_px":
                cy += val
        return fx, fy, cx, cy, dist

    def unpack(self, p: np.ndarray) -> tuple[np.ndarray, CameraModel]:
        fx, fy, cx, cy, dist = self._intrinsics(p)
        return self.R0 @ so3_exp(p[:3]), _camera_like(self.camera0, fx, fy, cx, cy, tuple(dist))

    def project(self, p: np.ndarray, v_cam0: np.ndarray) -> np.ndarray:
        # v_cam = Exp(dtheta)^T R0^T v_ref, with v_cam0 = R0^T v_ref precomputed (rows).
        v = v_cam0 @ so3_exp(p[:3])
        fx, fy, cx, cy, dist = self._intrinsics(p)
        xd, yd = _distort(v[:, 0] / v[:, 2], v[:, 1] / v[:, 2], dist)
        return np.column_stack((fx * xd + cx, fy * yd + cy))


def _camera_like(c: CameraModel, fx: float, fy: float, cx: float, cy: float, dist: tuple[float, ...]) -> CameraModel:
    # dataclasses.replace keeps what the fit does not touch (the rolling shutter's timing)
    return replace(c, fx_px=float(fx), fy_px=float(fy), cx_px=float(cx), cy_px=float(cy), dist_coeffs=tuple(float(x) for x in dist))


# Central-difference steps per parameter kind (rotation and scale ~1e-7 is
# 1e-3 px at f = 6700 px: far above rounding, far below the noise).
_STEP = {"rot": 1e-7, "focal_scale": 1e-7, "k1": 1e-6, "k2": 1e-6, "cx_px": 1e-3, "cy_px": 1e-3}


@dataclass(frozen=True)
class PairFit:
    """Fit to a fixed set of pairs: ``inlier`` marks the pairs kept by the clip;
    ``residuals_px`` (all pairs, measured - predicted); ``cov`` over
    [dtheta (3), then ``names``]; ``rms_px`` per axis over the inliers."""

    ref_R_cam: np.ndarray
    camera: CameraModel
    inlier: np.ndarray
    residuals_px: np.ndarray
    cov: np.ndarray
    names: tuple[str, ...]
    sigma_scale: float
    rms_px: float


def _parameter_names(n: int, options: RefitOptions) -> tuple[str, ...]:
    names: list[str] = []
    if options.fit_focal and n >= _MIN_MATCHES_FOCAL:
        names.append("focal_scale")
    if options.fit_k1 and n >= _MIN_MATCHES_K1:
        names.append("k1")
    if options.fit_k2 and n >= _MIN_MATCHES_K2:
        names.append("k2")
    if options.fit_principal_point and n >= _MIN_MATCHES_PRINCIPAL_POINT:
        names += ["cx_px", "cy_px"]
    return tuple(names)


def _robust_scale(r_norm: np.ndarray) -> float:
    # Radial norm of a 2-D Gaussian residual with per-axis sigma s has
    # median s * sqrt(2 ln 2); invert that.
    return float(np.median(r_norm) / np.sqrt(2.0 * np.log(2.0)))


@dataclass(frozen=True)
class _Whitener:
    """Per-star pixel uncertainty: round (sigma, as the point-source detector gives it) or a full 2x2
    covariance (a star trail: long along the trail). ``whiten`` divides residuals by it."""

    sigma: np.ndarray | None = None  # (n,)
    inv_chol: np.ndarray | None = None  # (n, 2, 2): L^-1 with cov = L L^T

    @staticmethod
    def of(sigma_or_cov, floor_px: float) -> "_Whitener":
        a = np.asarray(sigma_or_cov, dtype=np.float64)
        if a.ndim == 3:
            # the floor as for round sigmas: no axis below floor_px
            ev, vec = np.linalg.eigh(a.reshape(-1, 2, 2))
            cov = (vec * np.maximum(ev, floor_px**2)[:, None, :]) @ np.swapaxes(vec, 1, 2)
            try:
                return _Whitener(inv_chol=np.linalg.inv(np.linalg.cholesky(cov)))
            except np.linalg.LinAlgError as exc:
                raise InputError("star position covariances must be symmetric positive definite") from exc
        return _Whitener(sigma=np.maximum(a.reshape(-1), floor_px))

    def whiten(self, r_px: np.ndarray) -> np.ndarray:
        if self.sigma is not None:
            return r_px / self.sigma[:, None]
        w = self.inv_chol
        return w[:, :, 0] * r_px[:, 0:1] + w[:, :, 1] * r_px[:, 1:2]

    def weights(self) -> np.ndarray:
        """Scalar weight per star (the Wahba start): 1 / mean variance."""
        if self.sigma is not None:
            return 1.0 / self.sigma**2
        return 0.5 * np.sum(self.inv_chol**2, axis=(1, 2))

    def __getitem__(self, rows) -> "_Whitener":
        if self.sigma is not None:
            return _Whitener(sigma=self.sigma[rows])
        return _Whitener(inv_chol=self.inv_chol[rows])

    def __len__(self) -> int:
        return len(self.sigma) if self.sigma is not None else len(self.inv_chol)


def _fit_once(model: _Model, v_cam0: np.ndarray, xy: np.ndarray, sig: "_Whitener", p0: np.ndarray, loss: str, f_scale: float):
    """Gauss-Newton (chord form) with iteratively reweighted residuals (soft-L1 or plain).

    The model is nearly linear in its small parameters, so the Jacobian at the
    start serves every step (and the covariance: it changes by ~1e-4 over the
    step); this keeps the fit to ~10 model evaluations, which matters because
    the whole fix has ~100 ms per frame.
    """
    steps = np.array([_STEP["rot"]] * 3 + [_STEP[n] for n in model.names])

    def fun(p):
        return sig.whiten(xy - model.project(p, v_cam0)).ravel()

    def jac(p):
        J = np.empty((2 * len(xy), len(p)))
        for k in range(len(p)):
            dp = np.zeros_like(p)
            dp[k] = steps[k]
            J[:, k] = (fun(p + dp) - fun(p - dp)) / (2.0 * steps[k])
        return J

    p = np.array(p0, dtype=np.float64)
    f = fun(p)
    J = jac(p)
    for _ in range(30):
        # soft-L1: rho(z) = 2 (sqrt(1 + z) - 1), z = (f / f_scale)^2; IRLS weight rho'(z)
        w = 1.0 / np.sqrt(1.0 + (f / f_scale) ** 2) if loss == "soft_l1" else np.ones_like(f)
        JtW = J.T * w
        try:
            delta = np.linalg.solve(JtW @ J, -(JtW @ f))
        except np.linalg.LinAlgError as exc:
            raise RefitError("degenerate star geometry: the normal matrix is singular") from exc
        p = p + delta
        f = fun(p)
        if np.all(np.abs(delta) <= 1e-10 * np.maximum(1.0, np.abs(p)) + steps * 1e-4):
            break
    return p, f, J


def fit_matched_stars(
    xy_px: np.ndarray,
    sigma_px: np.ndarray,
    dirs_ref: np.ndarray,
    camera: CameraModel,
    initial_ref_R_cam: np.ndarray | None = None,
    options: RefitOptions = RefitOptions(),
) -> PairFit:
    """Robust weighted fit of rotation (and camera terms) to fixed matched pairs.

    sigma_px: each star's 1-sigma per axis (N,), or its (N, 2, 2) pixel covariance (trails).

    ``refine_solution`` adds the catalogue-guided re-match on top of this.
    """
    xy = np.asarray(xy_px, dtype=np.float64).reshape(-1, 2)
    d = np.asarray(dirs_ref, dtype=np.float64).reshape(-1, 3)
    sig = _Whitener.of(sigma_px, options.sigma_floor_px)
    n = len(xy)
    if len(sig) != n:
        raise InputError(f"{n} star positions but {len(sig)} uncertainties: pass one sigma (or 2x2 covariance) per star")
    if n < 3:
        raise RefitError(f"{n} matched stars: an attitude fit needs at least 3")
    # Wahba/Kabsch start from the current camera: robust enough because the
    # solvers' matches are nearly all right; outliers are clipped below.
    R_start = kabsch_rotation(pixels_to_rays(camera, xy), d, sig.weights())
    if initial_ref_R_cam is not None:
        R_init = np.asarray(initial_ref_R_cam, dtype=np.float64)
        # Keep the solver's rotation if Kabsch disagrees grossly (a bad pair).
        if np.degrees(np.arccos(np.clip((np.trace(R_init.T @ R_start) - 1.0) / 2.0, -1.0, 1.0))) > 1.0:
            R_start = R_init

    inlier = np.ones(n, dtype=bool)
    names = _parameter_names(n, options)
    model = _Model(camera, R_start, names)
    v_cam0 = d @ R_start
    p = np.zeros(3 + len(names))
    # First pass with a robust loss so a few wrong pairs cannot drag the start.
    p, f, J = _fit_once(model, v_cam0, xy, sig, p, "soft_l1", options.clip_sigma)
    for _ in range(options.max_clip_iterations):
        r = np.hypot(*sig.whiten(xy - model.project(p, v_cam0)).T)
        s = _robust_scale(r[inlier]) if inlier.sum() >= 3 else 1.0
        new_inlier = r <= options.clip_sigma * max(s, 1e-12)
        if new_inlier.sum() < 3:
            raise RefitError(f"outlier clipping left {new_inlier.sum()} of {n} matched stars")
        # Parameters can only be dropped here (too few inliers), never added.
        names_now = tuple(nm for nm in _parameter_names(int(new_inlier.sum()), options) if nm in model.names)
        if names_now != model.names:
            # Fewer inliers than a parameter needs: restart with fewer parameters.
            keep = [model.names.index(nm) for nm in names_now]
            p = np.concatenate((p[:3], p[3:][keep]))
            model = replace(model, names=names_now)
        changed = not np.array_equal(new_inlier, inlier)
        inlier = new_inlier
        p, f, J = _fit_once(model, v_cam0[inlier], xy[inlier], sig[inlier], p, "linear", 1.0)
        if not changed:
            break

    m = int(inlier.sum())
    dof = 2 * m - len(p)
    if dof <= 0:
        raise RefitError(f"{m} matched stars cannot constrain {len(p)} parameters")
    chi2 = float(f @ f)
    s2 = chi2 / dof
    JtJ = J.T @ J
    try:
        cov = s2 * np.linalg.inv(JtJ)
    except np.linalg.LinAlgError as exc:
        raise RefitError(f"degenerate star geometry ({m} stars): the normal matrix is singular") from exc
    R, cam = model.unpack(p)
    res_px = xy - model.project(p, v_cam0)
    fit = PairFit(R, cam, inlier, res_px, cov, model.names, float(np.sqrt(s2)), float(np.sqrt(np.mean(res_px[inlier] ** 2))))

    if "cx_px" in model.names:
        i = 3 + model.names.index("cx_px")
        if max(np.sqrt(cov[i, i]), np.sqrt(cov[i + 1, i + 1])) > options.max_principal_point_sigma_px:
            # Principal point not constrained by this frame: hold it instead.
            return fit_matched_stars(xy, sigma_px, d, camera, R, replace(options, fit_principal_point=False))
    return fit


# ---------------------------------------------------------------- matching


def match_catalog_stars(
    xy_px: np.ndarray,
    camera: CameraModel,
    ref_R_cam: np.ndarray,
    catalog_dirs_ref: np.ndarray,
    radius_px: float,
    catalog_mag: np.ndarray | None = None,
    max_candidates: int | None = None,
    blend_radius_px: float = 4.0,
    blend_delta_mag: float = 2.5,
) -> tuple[np.ndarray, np.ndarray]:
    """Associate detected stars with projected catalogue stars.

    Each detected star takes its nearest candidate within ``radius_px``; a
    catalogue star claimed twice keeps only its nearest detection. With
    magnitudes, candidates are the ``max_candidates`` brightest stars in the
    image and a match is refused when another catalogue star within
    ``blend_radius_px`` is less than ``blend_delta_mag`` fainter.
    Returns (star_index, catalog_row).
    """
    from scipy.spatial import cKDTree

    xy = np.asarray(xy_px, dtype=np.float64).reshape(-1, 2)
    proj, front = project_to_pixels(camera, ref_R_cam, catalog_dirs_ref)
    m = radius_px + blend_radius_px
    inside = (
        front
        & (proj[:, 0] > -m)
        & (proj[:, 0] < camera.width_px - 1 + m)
        & (proj[:, 1] > -m)
        & (proj[:, 1] < camera.height_px - 1 + m)
    )
    rows_in = np.flatnonzero(inside)
    if len(rows_in) == 0 or len(xy) == 0:
        return np.zeros(0, dtype=int), np.zeros(0, dtype=int)
    cand = rows_in
    if catalog_mag is not None:
        mag = np.asarray(catalog_mag, dtype=np.float64)
        cand = rows_in[np.argsort(mag[rows_in], kind="stable")]
        if max_candidates is not None:
            cand = cand[: int(max_candidates)]
    tree = cKDTree(proj[cand])
    dist, k = tree.query(xy, k=1, distance_upper_bound=radius_px)
    ok = np.isfinite(dist)
    star = np.flatnonzero(ok)
    row = cand[k[ok]]
    dist = dist[ok]
    # One detection per catalogue star: keep the nearest.
    order = np.lexsort((dist, row))
    first = np.ones(len(order), dtype=bool)
    first[1:] = row[order][1:] != row[order][:-1]
    keep = order[first]
    star, row = star[keep], row[keep]
    if catalog_mag is not None and blend_radius_px > 0 and len(row):
        all_tree = cKDTree(proj[rows_in])
        neigh = all_tree.query_ball_point(proj[row], blend_radius_px)
        mag = np.asarray(catalog_mag, dtype=np.float64)
        clean = np.array(
            [not np.any((rows_in[nb] != r) & (mag[rows_in[nb]] < mag[r] + blend_delta_mag)) for r, nb in zip(row, neigh)],
            dtype=bool,
        )
        star, row = star[clean], row[clean]
    order = np.argsort(star)
    return star[order], row[order]


# ---------------------------------------------------------------- public


def _validate(stars: StarList, camera: CameraModel, dirs: np.ndarray, index: np.ndarray, R: np.ndarray) -> None:
    if dirs.ndim != 2 or dirs.shape[1] != 3 or not np.all(np.isfinite(dirs)):
        raise InputError(f"catalog_dirs_ref has shape {dirs.shape}: pass finite (M, 3) unit vectors")
    if len(index) != len(dirs):
        raise InputError(f"catalog_index has {len(index)} entries for {len(dirs)} catalogue vectors: pass one label per vector")
    if R.shape != (3, 3) or not np.all(np.isfinite(R)) or not np.allclose(R.T @ R, np.eye(3), atol=1e-6):
        raise InputError("initial_ref_R_cam: pass a 3x3 rotation matrix (orthonormal, det +1)")
    if np.linalg.det(R) < 0:
        raise InputError("initial_ref_R_cam has det -1 (a reflection): pass a proper rotation")
    if stars.width_px != camera.width_px or stars.height_px != camera.height_px:
        raise InputError(
            f"stars come from a {stars.width_px}x{stars.height_px} image but the camera is "
            f"{camera.width_px}x{camera.height_px}: pass the camera model of that image"
        )


def refine_solution(
    stars: StarList,
    camera: CameraModel,
    catalog_dirs_ref: np.ndarray,
    catalog_index: np.ndarray,
    initial_ref_R_cam: np.ndarray,
    *,
    initial_pairs: tuple[np.ndarray, np.ndarray] | None = None,
    catalog_mag: np.ndarray | None = None,
    options: RefitOptions = RefitOptions(),
    fit_rows: np.ndarray | None = None,
) -> RefitResult:
    """Refit the attitude (and camera) of one frame against catalogue stars.

    stars: detections (pixels per docs/conventions.md, per-star sigma_px).
    camera: starting camera model.
    catalog_dirs_ref (M, 3): unit vectors of the catalogue stars near the field
    in the reference frame (e.g. ICRS at the epoch); catalog_index (M,): the
    caller's label of each (e.g. catalogue row), reported back for the matches.
    initial_ref_R_cam: the solver's rotation (camera -> ref).
    initial_pairs: (star_index, catalog_row) matches from the solver, rows into
    ``catalog_dirs_ref``; without them the first match is made by projecting
    the catalogue with the initial rotation (tracking).
    catalog_mag (M,): magnitudes; enables the candidate limit and blend check.
    Raises ``RefitError`` when fewer than ``options.min_matches`` stars remain.
    """
    dirs = np.asarray(catalog_dirs_ref, dtype=np.float64)
    labels = np.asarray(catalog_index)
    R = np.asarray(initial_ref_R_cam, dtype=np.float64)
    _validate(stars, camera, dirs, labels, R)
    xy = stars.xy_px
    sig = np.asarray(stars.sigma_px if stars.cov_px2 is None else stars.cov_px2, dtype=np.float64)
    if not np.all(np.isfinite(xy)) or not np.all(np.isfinite(sig)):
        raise InputError("stars have non-finite x_px, y_px or sigma_px: drop those detections first")
    max_cand = max(50, int(options.candidate_factor * len(stars)))

    if initial_pairs is not None:
        si, ri = (np.asarray(a, dtype=int).reshape(-1) for a in initial_pairs)
        if len(si) != len(ri):
            raise InputError(f"initial_pairs: {len(si)} star indices but {len(ri)} catalogue rows")
        if len(si) and (si.min() < 0 or si.max() >= len(stars) or ri.min() < 0 or ri.max() >= len(dirs)):
            raise InputError("initial_pairs index out of range of stars or catalog_dirs_ref")
    else:
        si, ri = match_catalog_stars(
            xy, camera, R, dirs, options.match_radius_px, catalog_mag, max_cand, options.blend_radius_px, options.blend_delta_mag
        )
    usable = np.ones(len(dirs), dtype=bool) if fit_rows is None else np.asarray(fit_rows, dtype=bool)
    si, ri = si[usable[ri]], ri[usable[ri]]
    if len(si) < max(3, options.min_matches):
        raise RefitError(f"only {len(si)} matched stars to start the refit; need at least {max(3, options.min_matches)}")
    fit = fit_matched_stars(xy[si], sig[si], dirs[ri], camera, R, options)

    for it in range(options.rematch_iterations):
        radius = options.match_radius_px if it == 0 else float(np.clip(5.0 * fit.rms_px, 1.0, options.match_radius_px))
        si_new, ri_new = match_catalog_stars(
            xy, fit.camera, fit.ref_R_cam, dirs, radius, catalog_mag, max_cand, options.blend_radius_px, options.blend_delta_mag
        )
        si_new, ri_new = si_new[usable[ri_new]], ri_new[usable[ri_new]]
        if len(si_new) < max(3, options.min_matches):
            break  # keep the previous, smaller match set
        si, ri = si_new, ri_new
        fit = fit_matched_stars(xy[si], sig[si], dirs[ri], fit.camera, fit.ref_R_cam, options)

    inl = fit.inlier
    if inl.sum() < options.min_matches:
        raise RefitError(f"{int(inl.sum())} stars left after outlier rejection; need at least {options.min_matches}")
    si_f, ri_f = si[inl], ri[inl]
    k = len(fit.names)
    return RefitResult(
        ref_R_cam=fit.ref_R_cam,
        camera=fit.camera,
        star_index=si_f,
        catalog_row=ri_f,
        catalog_index=labels[ri_f],
        residuals_px=fit.residuals_px[inl],
        residuals_arcsec=angular_residuals_arcsec(fit.camera, fit.ref_R_cam, xy[si_f], dirs[ri_f]),
        attitude_cov_rad2=fit.cov[:3, :3].copy(),
        sigma_scale=fit.sigma_scale,
        fitted_parameters=fit.names,
        parameter_sigma=tuple(float(np.sqrt(fit.cov[3 + i, 3 + i])) for i in range(k)),
        n_rejected=int((~inl).sum()),
    )
