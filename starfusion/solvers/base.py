"""The plate-solver seam: one protocol, one typed result.

A solver takes detected stars and a camera model and returns the rotation
``icrs_R_cam`` (camera frame -> ICRS, astrometric directions at the
observation epoch) or a refusal with a reason. It never guesses.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol

import numpy as np

from starfusion.camera import CameraModel
from starfusion.stars import StarList

if TYPE_CHECKING:
    from starfusion.solvers.epoch import CatalogAtEpoch
    from starfusion.solvers.refit import RefitOptions


@dataclass(frozen=True)
class PlateSolution:
    """Result of plate solving one frame.

    status: "ok" or "refused"; reason says why when refused.
    icrs_R_cam: 3x3 rotation mapping camera-frame vectors to ICRS.
    camera: the camera model after any refit (focal length, distortion).
    matched_star_index / matched_catalog_index: pairs of detected star (row of
    the StarList) and catalogue entry (row of ``starfusion.catalog.load_catalog()``)
    used in the final fit, outliers excluded.
    matched_ra_deg / matched_dec_deg: catalogue ICRS position of each match at the epoch.
    residuals_arcsec: per-match angular residual after the fit.
    solve_time_ms: wall time of ``solve`` (identification + refit).
    attitude_cov_rad2: 3x3 covariance of a small rotation error (camera frame):
    icrs_R_cam_true = icrs_R_cam @ Exp(dtheta), cov(dtheta); scaled by the
    fitted residual variance.
    catalog_epoch_jyear: epoch the catalogue positions used really refer to
    (the observation epoch when proper motion was applied, else the
    catalogue epoch; see ``starfusion.solvers.epoch``).
    false_match_probability: the identifying solver's probability that its
    match is chance (NaN when the solver gives none).
    solver_stars_matched: stars the identifying solver matched, before the
    catalogue-guided re-match of the refit.
    centroid_sigma_scale: sqrt of the refit's reduced chi-square; above 1 the
    centroids scatter more than their stated sigma_px (already folded into
    attitude_cov_rad2).
    fitted_parameters: camera terms the refit fitted besides the rotation
    (e.g. 'focal_scale', 'k1'); ``camera`` holds the fitted values.
    """

    status: str
    reason: str
    solver: str
    icrs_R_cam: np.ndarray | None = None
    camera: CameraModel | None = None
    matched_star_index: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    matched_catalog_index: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    matched_ra_deg: np.ndarray = field(default_factory=lambda: np.zeros(0))
    matched_dec_deg: np.ndarray = field(default_factory=lambda: np.zeros(0))
    residuals_arcsec: np.ndarray = field(default_factory=lambda: np.zeros(0))
    attitude_cov_rad2: np.ndarray | None = None
    solve_time_ms: float = float("nan")
    catalog_epoch_jyear: float = float("nan")
    false_match_probability: float = float("nan")
    solver_stars_matched: int = 0
    centroid_sigma_scale: float = float("nan")
    fitted_parameters: tuple[str, ...] = ()

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    @property
    def stars_matched(self) -> int:
        return int(len(self.matched_star_index))

    @property
    def rmse_arcsec(self) -> float:
        r = self.residuals_arcsec
        return float(np.sqrt(np.mean(r * r))) if len(r) else float("nan")

    def wcs(self):
        """The solution as a FITS TAN WCS about the principal point (astropy ``WCS``).

        CRPIX is the principal point (1-based, FITS), CRVAL the ICRS direction
        seen there; the camera's distortion (``camera.dist_coeffs``) is not in
        the WCS, so apply it to pixels first (``camera.pixels_to_rays_cam``).
        """
        from astropy.wcs import WCS

        if self.icrs_R_cam is None or self.camera is None:
            raise ValueError(f"refused solution has no WCS: {self.reason}")
        R, cam = self.icrs_R_cam, self.camera
        c = R[:, 2]
        east = np.cross([0.0, 0.0, 1.0], c)
        east /= np.linalg.norm(east)
        north = np.cross(c, east)
        # tangent-plane coordinates of pixel offsets: xi = u e.Rx + v e.Ry, eta likewise
        cd = np.degrees(
            np.array([[east @ R[:, 0] / cam.fx_px, east @ R[:, 1] / cam.fy_px],
                      [north @ R[:, 0] / cam.fx_px, north @ R[:, 1] / cam.fy_px]])
        )
        w = WCS(naxis=2)
        w.wcs.ctype = ["RA---TAN", "DEC--TAN"]
        w.wcs.crpix = [cam.cx_px + 1.0, cam.cy_px + 1.0]
        w.wcs.crval = list(self.boresight_ra_dec_deg)
        w.wcs.cd = cd
        w.wcs.radesys = "ICRS"
        w.pixel_shape = (cam.width_px, cam.height_px)
        return w

    @property
    def boresight_ra_dec_deg(self) -> tuple[float, float]:
        if self.icrs_R_cam is None:
            raise ValueError("refused solution has no attitude")
        z = self.icrs_R_cam[:, 2]
        return float(np.degrees(np.arctan2(z[1], z[0])) % 360.0), float(np.degrees(np.arcsin(z[2])))


def refused(solver: str, reason: str, solve_time_ms: float = float("nan")) -> PlateSolution:
    return PlateSolution(status="refused", reason=reason, solver=solver, solve_time_ms=solve_time_ms)


class PlateSolver(Protocol):
    name: str

    def solve(self, stars: StarList, camera: CameraModel, t_utc_ns: int) -> PlateSolution:
        """Solve the frame; ``t_utc_ns`` sets the catalogue epoch (proper motion)."""
        ...


def plate_solution_from_matches(
    solver: str,
    stars: StarList,
    camera: CameraModel,
    cat: "CatalogAtEpoch",
    icrs_R_cam0: np.ndarray,
    star_idx: np.ndarray,
    catalog_rows: np.ndarray,
    options: "RefitOptions",
    t0: float,
    false_match_probability: float = float("nan"),
) -> PlateSolution:
    """Shared tail of the solvers: refit against the catalogue field, wrap as a PlateSolution.

    icrs_R_cam0 / star_idx / catalog_rows: the identifying solver's rotation
    and matches (rows of ``cat``); ``t0`` is its ``time.perf_counter()`` start.
    """
    from starfusion.solvers.epoch import unit_to_radec_deg
    from starfusion.solvers.refit import RefitError, refine_solution

    # Field: every catalogue star within the half-diagonal (+0.5 deg for
    # distortion and pointing error) of the boresight.
    half_diag_deg = float(np.degrees(np.arctan(0.5 * np.hypot(camera.width_px, camera.height_px) / camera.fx_px)))
    field = cat.cone(icrs_R_cam0[:, 2], half_diag_deg + 0.5)
    # Association sees every field star, so a detection finds its own star and
    # blends are seen; only ``precise`` stars (known motion) enter the fit.
    # field is sorted: locate the solver's rows in it, drop those outside.
    at = np.clip(np.searchsorted(field, catalog_rows), 0, max(len(field) - 1, 0))
    keep = (field[at] == catalog_rows) if len(field) else np.zeros(len(catalog_rows), dtype=bool)
    pairs = (np.asarray(star_idx)[keep], at[keep])
    try:
        fit = refine_solution(
            stars,
            camera,
            cat.dirs(field),
            field,
            icrs_R_cam0,
            initial_pairs=pairs,
            catalog_mag=cat.mag_g[field],
            options=options,
            fit_rows=cat.catalog.precise[field],
        )
    except RefitError as exc:
        return refused(solver, f"refit failed: {exc}", (time.perf_counter() - t0) * 1e3)
    ra, dec = unit_to_radec_deg(cat.dirs(fit.catalog_index))
    return PlateSolution(
        status="ok",
        reason="",
        solver=solver,
        icrs_R_cam=fit.ref_R_cam,
        camera=fit.camera,
        matched_star_index=fit.star_index,
        matched_catalog_index=fit.catalog_index,
        matched_ra_deg=ra,
        matched_dec_deg=dec,
        residuals_arcsec=fit.residuals_arcsec,
        attitude_cov_rad2=fit.attitude_cov_rad2,
        solve_time_ms=(time.perf_counter() - t0) * 1e3,
        catalog_epoch_jyear=cat.position_epoch_jyear,
        false_match_probability=false_match_probability,
        solver_stars_matched=int(len(pairs[0])),
        centroid_sigma_scale=fit.sigma_scale,
        fitted_parameters=fit.fitted_parameters,
    )
