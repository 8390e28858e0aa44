"""Zenith fix from one frame: image + UTC + vertical reference -> latitude, longitude, covariance.

Data flow (docs/conventions.md for frames):

    image -> stars (starfusion.detect) -> plate solution (starfusion.solvers)
          -> final fit in the apparent frame of date, with refraction toward up_cam
          -> ICRS direction of the zenith -> site (starfusion.reduction)

Why a final fit here: the solvers fit ``icrs_R_cam`` against astrometric
catalogue directions, but the camera sees apparent, refracted ones. Annual
aberration (20") is conformal, so a solver absorbs it into the focal length,
which is exact only at the boresight; refraction (58" tan z toward the
zenith) is not a rotation at all. Fitting the matched stars against their
geocentric apparent (CIRS) places, refracted toward the measured vertical,
makes the camera-to-sky map a true rotation everywhere in the field, so a
tilted camera's zenith (off the boresight) is as good as a level one's.

A frame that cannot be solved, or whose solution fails the checks below, is
refused with a reason; it is never guessed.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import IO, TYPE_CHECKING

import erfa
import numpy as np

from starfusion.camera import CameraModel
from starfusion.earth import RAD_TO_ARCSEC
from starfusion.errors import InputError
from starfusion.reduction import ARCSEC_TO_RAD, site_from_icrs_zenith
from starfusion.solvers.base import PlateSolution, PlateSolver
from starfusion.stars import StarList
from starfusion.strapdown import skew, so3_exp
from starfusion.timeutil import as_utc_ns_array, astropy_time_from_utc_ns

if TYPE_CHECKING:
    from starfusion.smear import CameraMotion
    from starfusion.imageio import LoadedImage



@dataclass(frozen=True)
class Atmosphere:
    """Air at the camera, for refraction of the stars used (not of the zenith, which has none).

    pressure_hpa = 0 turns refraction off (e.g. for planetarium renders).
    """

    pressure_hpa: float = 1013.25
    temperature_C: float = 10.0
    relative_humidity: float = 0.5
    wavelength_um: float = 0.6

    def __post_init__(self) -> None:
        if not (0.0 <= self.pressure_hpa <= 1200.0):
            raise InputError(f"pressure {self.pressure_hpa} hPa: pass 0 (no refraction) to 1200 hPa")
        if not (-90.0 <= self.temperature_C <= 60.0):
            raise InputError(f"temperature {self.temperature_C} C: pass degrees Celsius in [-90, 60]")
        if not (0.0 <= self.relative_humidity <= 1.0):
            raise InputError(f"relative humidity {self.relative_humidity}: pass a fraction in [0, 1]")
        if not (0.3 <= self.wavelength_um <= 2.5):
            raise InputError(f"wavelength {self.wavelength_um} um: pass micrometres in [0.3, 2.5]")

    @classmethod
    def standard_at_height(cls, height_m: float) -> "Atmosphere":
        """Standard atmosphere pressure for a height (8.4 km scale height), 10 C."""
        return cls(pressure_hpa=1013.25 * float(np.exp(-max(height_m, 0.0) / 8434.5)))


@dataclass(frozen=True)
class FixOptions:
    """Checks and models of the fix.

    min_stars_matched: fewer matched stars are refused. max_rmse_arcsec: a
    worse final fit is refused (a wrong focal length or a bad match shows
    here). max_focal_change: the fit may refine the given focal length
    (aberration, refraction, temperature) but a larger relative change means
    the camera model is wrong and the frame is refused. max_zenith_sigma_arcsec: refuse frames whose plate solution gives
    the zenith direction worse than this (1-sigma, per axis; the vertical's
    own sigma is not part of this check). time_sigma_s: clock uncertainty of
    the mid-exposure stamp.
    """

    min_stars_matched: int = 10
    max_focal_change: float = 0.02
    max_rmse_arcsec: float = 15.0
    max_zenith_sigma_arcsec: float = 30.0
    time_sigma_s: float = 0.001
    atmosphere: Atmosphere = field(default_factory=Atmosphere)


@dataclass(frozen=True)
class ZenithFix:
    """One frame's fix. Latitude/longitude are astronomical (docs/conventions.md).

    status "ok" or "refused" (then ``reason`` says why and the numbers are NaN).
    covariance_ne_m2: north/east covariance from the plate solution, the
    vertical's sigma, the clock sigma and UT1-UTC. zenith_ra_deg/dec_deg:
    astrometric ICRS direction of the zenith. solve_time_ms: image decode to fix.
    """

    status: str
    reason: str
    t_utc_ns: int
    latitude_deg: float = float("nan")
    longitude_deg: float = float("nan")
    covariance_ne_m2: np.ndarray = field(default_factory=lambda: np.full((2, 2), np.nan))
    zenith_ra_deg: float = float("nan")
    zenith_dec_deg: float = float("nan")
    zenith_sigma_arcsec: float = float("nan")
    stars_detected: int = 0
    stars_matched: int = 0
    plate_rmse_arcsec: float = float("nan")
    solver: str = ""
    eop_source: str = ""
    solve_time_ms: float = float("nan")
    plate: PlateSolution | None = None
    # Earth-fixed camera attitude (ITRS <- camera, through UT1, polar motion and
    # diurnal aberration at the zenith) and its covariance as small rotations in
    # the camera frame (rad^2): what the fusion's attitude factors use.
    ecef_R_cam: np.ndarray | None = field(default=None, repr=False)
    attitude_cov_cam_rad2: np.ndarray | None = field(default=None, repr=False)
    # the frame's detected stars (also for refused frames that had any): star-flow factors use them
    stars: StarList | None = field(default=None, repr=False)
    # the camera's rate the stars were measured with (camera frame, inertial) and where it came from:
    # "gyro", "given", "image" (the trails alone, ``starfusion.image_rate``); None / "" for a still frame
    rate_cam_rad_s: np.ndarray | None = field(default=None, repr=False)
    rate_source: str = ""

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    @property
    def sigma_north_m(self) -> float:
        return float(np.sqrt(self.covariance_ne_m2[0, 0]))

    @property
    def sigma_east_m(self) -> float:
        return float(np.sqrt(self.covariance_ne_m2[1, 1]))

    def to_dict(self) -> dict:
        def num(v):
            return None if not np.isfinite(v) else float(v)

        return {
            "status": self.status,
            "reason": self.reason,
            "t_utc_ns": int(self.t_utc_ns),
            "latitude_deg": num(self.latitude_deg),
            "longitude_deg": num(self.longitude_deg),
            "latitude_kind": "astronomical",
            "sigma_north_m": num(self.sigma_north_m),
            "sigma_east_m": num(self.sigma_east_m),
            "covariance_ne_m2": None if not self.ok else np.asarray(self.covariance_ne_m2).tolist(),
            "zenith_ra_deg": num(self.zenith_ra_deg),
            "zenith_dec_deg": num(self.zenith_dec_deg),
            "stars_detected": int(self.stars_detected),
            "stars_matched": int(self.stars_matched),
            "plate_rmse_arcsec": num(self.plate_rmse_arcsec),
            "solver": self.solver,
            "eop_source": self.eop_source,
            "solve_time_ms": num(self.solve_time_ms),
            "rate_source": self.rate_source,
            "rate_cam_deg_s": None if self.rate_cam_rad_s is None else np.degrees(self.rate_cam_rad_s).tolist(),
        }


def _refused(reason: str, t_utc_ns: int, t0: float, **kw) -> ZenithFix:
    return ZenithFix(status="refused", reason=reason, t_utc_ns=int(t_utc_ns), solve_time_ms=(time.perf_counter() - t0) * 1e3, **kw)


def validate_up_cam(up_cam) -> np.ndarray:
    u = np.asarray(up_cam, dtype=np.float64).reshape(-1)
    if u.shape != (3,) or not np.all(np.isfinite(u)):
        raise InputError(f"up_cam {up_cam!r}: pass three finite numbers, the zenith direction in the camera frame")
    norm = float(np.linalg.norm(u))
    if norm < 1e-6:
        raise InputError("up_cam is the zero vector: pass the zenith direction in the camera frame, e.g. 0,0,1")
    return u / norm


def _unit(ra_rad, dec_rad) -> np.ndarray:
    c = np.cos(dec_rad)
    return np.stack((c * np.cos(ra_rad), c * np.sin(ra_rad), np.sin(dec_rad)), axis=-1)


def _radec(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return np.arctan2(v[..., 1], v[..., 0]) % (2 * np.pi), np.arcsin(np.clip(v[..., 2], -1.0, 1.0))


def _apparent_context(t_utc_ns: int):
    """Geocentric apparent-place parameters (ERFA ``astrom``) for one instant."""
    t = astropy_time_from_utc_ns(int(t_utc_ns))
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=erfa.ErfaWarning)
        tai1, tai2 = erfa.utctai(t.jd1, t.jd2)
    tt1, tt2 = erfa.taitt(tai1, tai2)
    astrom, _ = erfa.apci13(tt1, tt2)
    return astrom


def _refract_toward(v_cam: np.ndarray, up_cam: np.ndarray, refa: float, refb: float) -> np.ndarray:
    """Unrefracted camera-frame directions -> observed ones (lifted toward the zenith).

    ERFA's model dZ = A tan Z + B tan^3 Z is in the observed zenith distance;
    two fixed-point steps from the true one are far below a milliarcsecond.
    """
    cos_z = np.clip(v_cam @ up_cam, -1.0, 1.0)
    z_true = np.arccos(cos_z)
    z_obs = z_true
    for _ in range(2):
        t = np.tan(np.minimum(z_obs, np.radians(80.0)))
        z_obs = z_true - (refa * t + refb * t**3)
    toward = up_cam[None, :] - cos_z[:, None] * v_cam
    norm = np.linalg.norm(toward, axis=1, keepdims=True)
    toward = np.divide(toward, norm, out=np.zeros_like(toward), where=norm > 1e-12)
    lift = (z_true - z_obs)[:, None]
    return v_cam * np.cos(lift) + toward * np.sin(lift)


def _ne_basis(z: np.ndarray) -> np.ndarray:
    """(3, 2) north and east unit vectors on the sky at direction z (pole of the frame as north)."""
    east = np.cross([0.0, 0.0, 1.0], z)
    n = np.linalg.norm(east)
    east = east / n if n > 1e-9 else np.array([0.0, 1.0, 0.0])
    north = np.cross(z, east)
    return np.column_stack((north, east))


def observed_directions(plate: PlateSolution, t_utc_ns: int, up_cam: np.ndarray, atmosphere: Atmosphere):
    """Matched catalogue stars as the camera sees them, in the geocentric apparent frame (CIRS).

    Returns (dirs (n, 3) in CIRS, refracted toward the zenith given by
    ``up_cam``; the solver's attitude rotated into CIRS as a starting
    ``cirs_R_cam``; ERFA's ``astrom`` for going back to ICRS).
    """
    astrom = _apparent_context(t_utc_ns)
    zeros = np.zeros(plate.stars_matched)
    ri, di = erfa.atciq(np.radians(plate.matched_ra_deg), np.radians(plate.matched_dec_deg), zeros, zeros, zeros, zeros, astrom)
    dirs_cirs = _unit(ri, di)
    cirs_R_cam = astrom["bpn"] @ plate.icrs_R_cam  # solver's attitude as a start (aberration < 21")
    if atmosphere.pressure_hpa > 0:
        refa, refb = erfa.refco(atmosphere.pressure_hpa, atmosphere.temperature_C, atmosphere.relative_humidity,
                                atmosphere.wavelength_um)
        # Refraction from the solver's attitude: its error (< 21") changes the
        # refraction by < 0.01", so one pass is enough.
        dirs_cirs = _refract_toward(dirs_cirs @ cirs_R_cam, up_cam, refa, refb) @ cirs_R_cam.T
    return dirs_cirs, cirs_R_cam, astrom


def _max_rmse_arcsec(options: FixOptions, stars: StarList, rows: np.ndarray, fx_px: float) -> float:
    """The fit-residual limit: ``options.max_rmse_arcsec``, or for trails (stated covariances, long
    along the trail) three times the RMS those covariances predict, if larger."""
    if stars.cov_px2 is None or len(rows) == 0:
        return options.max_rmse_arcsec
    expected_px = float(np.sqrt(np.mean(np.trace(stars.cov_px2[rows], axis1=1, axis2=2))))
    return max(options.max_rmse_arcsec, 3.0 * expected_px / fx_px * RAD_TO_ARCSEC)


def fix_from_plate(
    plate: PlateSolution,
    stars: StarList,
    t_utc_ns: int,
    camera: CameraModel,
    *,
    up_cam=(0.0, 0.0, 1.0),
    sigma_up_arcsec: float = 0.0,
    height_m: float = 0.0,
    options: FixOptions = FixOptions(),
    t0: float | None = None,
    motion: "CameraMotion | None" = None,
    trails: bool = False,
    stars_at_rows: StarList | None = None,
    solver: PlateSolver | None = None,
) -> ZenithFix:
    """The fix from a plate solution: apparent-place refit, zenith, reduction, covariance.

    motion: the camera's rotation during the exposure; its uncertainty (the mid-exposure attitude
    from trails measured by their ends, ``trails``, or from point sources) and the time stamp's
    (the vertical turns by the rate times the stamp's error) enter the covariance. stars_at_rows:
    ``stars`` before a rolling shutter's rows were moved to the stamp with ``motion``; given, the
    rate's sign is checked (the stars moved with the opposite rate must fit worse; with ``solver``
    the frame is solved again with it where the refit alone cannot tell).
    """
    from starfusion.solvers.refit import RefitError, RefitOptions, fit_matched_stars

    t0 = time.perf_counter() if t0 is None else t0
    up = validate_up_cam(up_cam)
    if not np.isfinite(sigma_up_arcsec) or sigma_up_arcsec < 0:
        raise InputError(f"sigma_up_arcsec={sigma_up_arcsec}: pass a non-negative 1-sigma in arcseconds")
    common = dict(stars_detected=len(stars), solver=plate.solver, plate=plate)
    if not plate.ok:
        return _refused(f"plate solve refused: {plate.reason}", t_utc_ns, t0, **common)
    if plate.stars_matched < options.min_stars_matched:
        return _refused(
            f"only {plate.stars_matched} stars matched (need {options.min_stars_matched})", t_utc_ns, t0,
            stars_matched=plate.stars_matched, **common,
        )

    observed_cirs, cirs_R_cam, astrom = observed_directions(plate, t_utc_ns, up, options.atmosphere)
    idx = plate.matched_star_index
    xy = stars.xy_px[idx]
    sig = (stars.sigma_px if stars.cov_px2 is None else stars.cov_px2)[idx]
    refit = RefitOptions(fit_focal=True, fit_k1="k1" in plate.fitted_parameters, fit_k2="k2" in plate.fitted_parameters)
    try:
        fit = fit_matched_stars(xy, sig, observed_cirs, plate.camera, cirs_R_cam, options=refit)
    except RefitError as exc:
        return _refused(f"apparent-place refit failed: {exc}", t_utc_ns, t0, **common)
    cirs_R_cam = fit.ref_R_cam

    res = fit.residuals_px[fit.inlier]
    rmse_arcsec = float(np.sqrt(np.mean(np.sum(res**2, axis=1))) / fit.camera.fx_px * RAD_TO_ARCSEC)
    n_used = int(np.count_nonzero(fit.inlier))
    common.update(stars_matched=n_used, plate_rmse_arcsec=rmse_arcsec)
    if n_used < options.min_stars_matched:
        return _refused(f"only {n_used} stars survive the final fit (need {options.min_stars_matched})", t_utc_ns, t0, **common)
    focal_change = fit.camera.fx_px / camera.fx_px - 1.0
    if abs(focal_change) > options.max_focal_change:
        return _refused(
            f"the stars fit a focal length of {fit.camera.fx_px:.1f} px, {100 * focal_change:+.1f}% from the given "
            f"{camera.fx_px:.1f} px: pass the right focal length (or run starfusion calibrate)", t_utc_ns, t0, **common,
        )
    max_rmse = _max_rmse_arcsec(options, stars, idx[fit.inlier], fit.camera.fx_px)
    if rmse_arcsec > max_rmse:
        return _refused(
            f"final fit residual {rmse_arcsec:.1f}\" RMS exceeds {max_rmse:.1f}\": wrong focal length, "
            "strong uncorrected distortion or a false match", t_utc_ns, t0, **common,
        )
    if motion is not None and camera.line_time_s > 0.0 and stars.cov_px2 is not None:
        inl = fit.inlier
        rows = _rows_disagree(xy[inl], fit.residuals_px[inl], np.asarray(stars.cov_px2)[idx[inl]], fit.camera, motion)
        if rows:
            return _refused(rows, t_utc_ns, t0, **common)
    if motion is not None and stars_at_rows is not None and camera.line_time_s > 0.0 and motion.source != "image":
        # (a rate from the image has no sign of its own: _fix_with_image_rate compares both)
        def resolve(other: StarList):
            again = solver.solve(other, camera, t_utc_ns)
            if not again.ok:
                return None
            dirs, start, _ = observed_directions(again, t_utc_ns, up, options.atmosphere)
            return again.matched_star_index, dirs, again.camera, start

        flip = _sign_looks_flipped(stars, stars_at_rows, idx, observed_cirs, plate, camera, motion, refit, fit,
                                   resolve=None if solver is None else resolve)
        if flip:
            return _refused(flip, t_utc_ns, t0, **common)

    zen_cirs = cirs_R_cam @ up
    # covariance of the zenith direction: attitude (camera frame, right-multiplied) and the vertical
    ux = skew(up)
    basis = _ne_basis(zen_cirs)
    to_ne = (cirs_R_cam.T @ basis).T * RAD_TO_ARCSEC  # camera-frame small angles -> N/E arcsec
    attitude_cov = np.asarray(fit.cov[:3, :3], dtype=np.float64)
    if motion is not None:
        attitude_cov = attitude_cov + motion.path_attitude_cov_rad2(trails=trails)
    cov_plate_ne = to_ne @ (ux @ attitude_cov @ ux.T) @ to_ne.T
    plate_sigma = float(np.sqrt(np.max(np.linalg.eigvalsh(cov_plate_ne))))
    # the check is on the stars' part alone: the vertical's sigma is the caller's to state
    if plate_sigma > options.max_zenith_sigma_arcsec:
        return _refused(
            f"plate solution gives the zenith only to {plate_sigma:.1f}\" (1-sigma), worse than "
            f"{options.max_zenith_sigma_arcsec}\"", t_utc_ns, t0, **common
        )
    cov_up = (sigma_up_arcsec * ARCSEC_TO_RAD) ** 2 * (np.eye(3) - np.outer(up, up))
    if motion is not None:
        # a stamp off by dt takes the vertical where the camera had turned on by rate x dt
        turn = np.cross(motion.rate_cam_rad_s, up)
        cov_up = cov_up + options.time_sigma_s**2 * np.outer(turn, turn)
    cov_ne_arcsec2 = cov_plate_ne + to_ne @ cov_up @ to_ne.T
    zenith_sigma = float(np.sqrt(np.max(np.linalg.eigvalsh(cov_ne_arcsec2))))
    rz, dz = _radec(zen_cirs)
    rc, dc = erfa.aticq(rz, dz, astrom)  # astrometric ICRS of the point seen at the zenith
    pos = site_from_icrs_zenith(
        float(np.degrees(rc) % 360.0), float(np.degrees(dc)), int(t_utc_ns), cov_ne_arcsec2=cov_ne_arcsec2,
        time_sigma_s=options.time_sigma_s, height_m=height_m,
    )
    ecef_R_cam = _ecef_attitude(cirs_R_cam, up, float(pos.latitude_deg), float(pos.longitude_deg), int(t_utc_ns))
    return ZenithFix(
        status="ok",
        reason="",
        t_utc_ns=int(t_utc_ns),
        latitude_deg=float(pos.latitude_deg),
        longitude_deg=float(pos.longitude_deg),
        covariance_ne_m2=np.asarray(pos.covariance_ne_m2),
        zenith_ra_deg=float(np.degrees(rc) % 360.0),
        zenith_dec_deg=float(np.degrees(dc)),
        zenith_sigma_arcsec=zenith_sigma,
        eop_source=str(pos.eop_source),
        solve_time_ms=(time.perf_counter() - t0) * 1e3,
        ecef_R_cam=ecef_R_cam,
        attitude_cov_cam_rad2=attitude_cov,
        **common,
    )


def _ecef_attitude(cirs_R_cam: np.ndarray, up_cam: np.ndarray, lat_deg: float, lon_deg: float, t_utc_ns: int) -> np.ndarray:
    """ITRS <- camera: CIRS -> ITRS rotation, then the small turn that puts ``up_cam`` on the rigorous zenith.

    The second step carries what a pure rotation of CIRS misses at the site
    (diurnal aberration, < 0.32"), so the zenith of this attitude equals the fix.
    """
    from starfusion.reduction import itrs_R_cirs

    R = itrs_R_cirs(t_utc_ns) @ cirs_R_cam
    z_naive = R @ up_cam
    la, lo = np.radians(lat_deg), np.radians(lon_deg)
    z_fix = np.array([np.cos(la) * np.cos(lo), np.cos(la) * np.sin(lo), np.sin(la)])
    axis = np.cross(z_naive, z_fix)
    s = float(np.linalg.norm(axis))
    if s < 1e-15:
        return R
    angle = math.atan2(s, float(z_naive @ z_fix))
    return so3_exp(axis / s * angle) @ R


@dataclass(frozen=True)
class MeasuredStars:
    """A frame's stars as the fix measures them: at mid-exposure, at the stamp's attitude.

    trails: measured as trails (``smear.detect_trails``), else as point sources. motion: the motion
    used (None when there was none, or when the trails were not where it put them and the frame was
    tried as still). reason: why the stars cannot give a fix ("" when they can). stars_at_rows:
    the same stars where their rows saw them, before they were moved to the stamp (None when they
    were not moved: a global shutter, no motion, or ``at_stamp`` False).
    """

    stars: StarList
    trails: bool
    motion: "CameraMotion | None"
    reason: str
    stars_at_rows: StarList | None = None


def measure_stars(loaded: "LoadedImage", camera: CameraModel, motion: "CameraMotion | None",
                  options: FixOptions = FixOptions(), *, at_stamp: bool = True) -> MeasuredStars:
    """Detect and measure a frame's stars (``zenith_fix``'s first step; ``calibrate`` shares it, with
    at_stamp False: the stars where their rows saw them, for it to fit the line time)."""
    from starfusion.detect import assess_frame, detect_stars
    from starfusion.image_rate import smear_length_px
    from starfusion.shutter import stars_at_stamp
    from starfusion.smear import (MIN_TRAIL_PX, SHORT_FALLBACK_PX, TRAIL_MIN_SNR, MotionMismatch, check_short_trails,
                                   detect_trails, refit_short_trails)

    length_px = motion.trail_length_px(camera) if motion is not None else 0.0
    trails = length_px >= MIN_TRAIL_PX
    trail_reason, dropped = None, False
    if trails:
        mismatch = False
        try:
            stars = detect_trails(loaded.pixels, camera, motion, saturation_adu=loaded.saturation_adu)
        except MotionMismatch as exc:
            trail_reason, mismatch = str(exc), True
        else:
            quality = assess_frame(stars, saturation_adu=loaded.saturation_adu, min_good_stars=options.min_stars_matched,
                                   min_snr=TRAIL_MIN_SNR)
            trail_reason = None if quality.usable else quality.reason
        if trail_reason is not None:
            trails = False
            # no trails where the rate puts them: the rate may be a gyro's bias (consumer MEMS: 0.5 deg/s)
            # on a still camera, so the frame is tried as still (a smeared one is then refused as before);
            # too few short ones found: point sources measured with the motion (without it a rate's change
            # and the rolling shutter put a 0.2 deg/s frame 380 m off, measured)
            if mismatch or length_px > SHORT_FALLBACK_PX:
                motion, dropped = None, True
    if not trails:
        stars = detect_stars(loaded.pixels, saturation_adu=loaded.saturation_adu)
        if dropped:
            # tried as still only if it looks still: smeared stars measured as points put the fix where
            # the camera lingered (a pull-up at 6 deg/s^2 was fixed 21 km off with NEES 3e5, measured)
            smear = smear_length_px(loaded.pixels, stars)
            if np.isfinite(smear) and smear > SHORT_FALLBACK_PX:
                return MeasuredStars(stars, False, None, f"{trail_reason}; as a still frame: its stars are smeared "
                                     f"(median {smear:.0f} px), so they are not measured as points")
        if motion is not None and length_px >= MIN_TRAIL_PX:
            try:  # trails longer than the motion's: the camera turned faster than its rate says
                check_short_trails(loaded.pixels, stars, camera, motion)
            except MotionMismatch as exc:
                return MeasuredStars(stars, False, None, str(exc) if trail_reason is None else f"{trail_reason}; {exc}")
        if motion is not None:
            stars = refit_short_trails(loaded.pixels, stars, camera, motion, saturation_adu=loaded.saturation_adu)
        quality = assess_frame(stars, saturation_adu=loaded.saturation_adu, min_good_stars=options.min_stars_matched)
    if not quality.usable:
        reason = quality.reason if trail_reason is None else f"{trail_reason}; as a still frame: {quality.reason}"
        return MeasuredStars(stars, trails, motion, reason)
    if motion is not None and at_stamp and camera.line_time_s > 0.0:
        # each row saw the sky at its own time: every star to where it was at the stamp
        return MeasuredStars(stars_at_stamp(stars, camera, motion), trails, motion, "", stars_at_rows=stars)
    return MeasuredStars(stars, trails, motion, "")


def zenith_fix(
    image: "np.ndarray | LoadedImage | str | Path | IO[bytes] | bytes",
    t_utc_ns: int,
    camera: CameraModel,
    *,
    up_cam=(0.0, 0.0, 1.0),
    sigma_up_arcsec: float = 0.0,
    height_m: float = 0.0,
    solver: PlateSolver | None = None,
    options: FixOptions = FixOptions(),
    motion: "CameraMotion | None" = None,
    exposure_s: float | None = None,
) -> ZenithFix:
    """Fix from one frame. ``image``: a 2-D array (ADU), a ``LoadedImage`` or a FITS/PNG/TIFF file, path or bytes.

    t_utc_ns: mid-exposure, integer ns of POSIX UTC. camera: intrinsics
    (docs/conventions.md); its size must match the image. up_cam: zenith in
    the camera frame; sigma_up_arcsec: its 1-sigma per axis (0 = exact).
    solver: a ``PlateSolver`` (default ``default_solver()``, tetra3rs).
    motion: the camera's rotation during the exposure (``starfusion.smear.CameraMotion``,
    e.g. from the gyro): trails of ``smear.MIN_TRAIL_PX`` or more are found and
    measured at mid-exposure by ``smear.detect_trails``; None: a still camera. With a motion, a
    rolling-shutter camera's stars are moved to the stamp's attitude (``starfusion.shutter``).
    exposure_s: with no motion, the rate is measured from the frame's trails
    (``starfusion.image_rate``; a frame of round stars is fixed as still). Its sign is not in the
    trails: with a rolling shutter both are tried and the one the plate fits better is kept (the
    other's fix within the covariance when the fit cannot tell them apart).
    """
    from starfusion.imageio import LoadedImage, as_image, read_image
    from starfusion.smear import CameraMotion

    if motion is not None and not isinstance(motion, CameraMotion):
        raise InputError(f"motion is {type(motion).__name__}: pass a starfusion.smear.CameraMotion or None")

    t0 = time.perf_counter()
    t_utc_ns = int(as_utc_ns_array(t_utc_ns))
    up = validate_up_cam(up_cam)
    if isinstance(image, LoadedImage):
        loaded = image
    elif isinstance(image, np.ndarray):
        loaded = as_image(image)
    else:
        loaded = read_image(image)
    if (loaded.width_px, loaded.height_px) != (camera.width_px, camera.height_px):
        raise InputError(
            f"image is {loaded.width_px}x{loaded.height_px} px but the camera model is "
            f"{camera.width_px}x{camera.height_px}: pass the intrinsics of this image"
        )
    solver = default_solver() if solver is None else solver
    args = (loaded, t_utc_ns, camera, up, sigma_up_arcsec, height_m, solver, options, t0)
    if motion is None and exposure_s is not None:
        return _fix_with_image_rate(*args, exposure_s)
    return _fix_measured(*args, motion)


def _fix_measured(loaded, t_utc_ns, camera, up, sigma_up_arcsec, height_m, solver, options, t0, motion) -> ZenithFix:
    measured = measure_stars(loaded, camera, motion, options)
    stars, motion = measured.stars, measured.motion
    rate = {} if motion is None else {"rate_cam_rad_s": motion.rate_cam_rad_s, "rate_source": motion.source}
    if measured.reason:
        return _refused(measured.reason, t_utc_ns, t0, stars_detected=len(stars), stars=stars, **rate)
    plate = solver.solve(stars, camera, t_utc_ns)
    fix = fix_from_plate(
        plate, stars, t_utc_ns, camera, up_cam=up, sigma_up_arcsec=sigma_up_arcsec, height_m=height_m, options=options, t0=t0,
        motion=motion, trails=measured.trails, stars_at_rows=measured.stars_at_rows, solver=solver,
    )
    return replace(fix, stars=stars, **rate)


# A rolling shutter's rows see the rate: the apparent-place fit's residuals against row time give the
# rate's error (shutter.rate_error_from_rows). Refused beyond the 99.9 % point of chi-square in 3 DOF,
# with the motion's own sigma, 25 % of the rate and 0.1 deg/s added in quadrature: the check is for
# gross errors (a flipped sign is off by 2 w: measured 1.7-2.1 w on 24 rendered frames at 1-10 deg/s,
# which otherwise gave fixes up to 1.5 km off with NEES up to 11); the models' own imperfections reach
# 0.5-0.6 w in pull-ups (6 deg/s^2, the rate 0 to 3 deg/s within the exposure) and 0.15 deg/s about
# the boresight on a hovering drone (0.016 px at the field's edge), measured. Not all flips are caught
# by it (4 of tools/bench_smear.py's 140 were fixed, 2 beyond 5 sigma): _sign_looks_flipped follows.
_ROWS_CHI2_3DOF = 16.3
_ROWS_RATE_FLOOR = 0.25
_ROWS_RATE_FLOOR_RAD_S = math.radians(0.1)


def _rows_disagree(xy_px, residual_px, cov_px2, camera: CameraModel, motion) -> str:
    """Why the rows refuse the rate the stars were moved with ("" when they agree or cannot tell)."""
    from starfusion.shutter import rate_error_from_rows

    got = rate_error_from_rows(xy_px, residual_px, cov_px2, camera)
    if got is None:
        return ""
    dw, cov = got
    floor2 = (motion.rate_sigma_rad_s**2 + (_ROWS_RATE_FLOOR * float(np.linalg.norm(motion.rate_cam_rad_s))) ** 2
              + _ROWS_RATE_FLOOR_RAD_S**2)
    chi2 = float(dw @ np.linalg.solve(cov + floor2 * np.eye(3), dw))
    if chi2 <= _ROWS_CHI2_3DOF:
        return ""
    w = np.degrees(motion.rate_cam_rad_s)
    return (f"the rolling shutter's rows disagree with the camera rate ({', '.join(f'{v:+.3f}' for v in w)} deg/s): "
            f"they put it off by {', '.join(f'{v:+.3f}' for v in np.degrees(dw))} deg/s (chi-square {chi2:.0f}, 3 DOF); "
            "pass the rate during this exposure (gyro, camera frame, inertial; its sign as the camera turns)")


def _sign_looks_flipped(stars, stars_at_rows, idx, observed_cirs, plate, camera, motion, refit, fit,
                        resolve=None) -> str:
    """Why the rate's sign looks flipped ("" when the sign given fits better, or the stars cannot tell).

    The rows' check above sees a flipped sign only in part: the refit's clipping drops the stars the
    shear moves most, and what is left looks like 1.1-1.2 w, not 2 w (measured on the bench's flips
    fixed 3-5 km off). Refitting the same matches with the stars moved to the stamp with the
    opposite rate asks directly: the fits' capped chi-squares (``_capped_chi2``) are compared. Where
    the sign moves stars by pixels the matches themselves may follow the wrong sign: ``resolve``
    (stars -> (matched rows, apparent directions, plate camera, attitude) or None) solves again."""
    from starfusion.shutter import stars_at_stamp
    from starfusion.solvers.refit import RefitError, fit_matched_stars

    other = stars_at_stamp(stars_at_rows, camera, flipped_motion(motion))
    cov_other = other.position_cov_px2()
    given = _capped_chi2(fit.residuals_px, stars.position_cov_px2()[idx])

    def refit_other(rows, dirs, plate_camera, start):
        sig = (other.sigma_px if other.cov_px2 is None else other.cov_px2)[rows]
        try:
            alt = fit_matched_stars(other.xy_px[rows], sig, dirs, plate_camera, start, options=refit)
        except RefitError:
            return None
        return _capped_chi2(alt.residuals_px, cov_other[rows])

    flipped = refit_other(idx, observed_cirs, plate.camera, fit.ref_R_cam)
    if flipped is None:
        return ""
    gain = float(given.sum() - flipped.sum())
    if gain > _FLIP_CHI2:
        return _flip_reason(gain, len(idx), "refitted on the same matches")
    shift_px = float(np.max(np.linalg.norm(other.xy_px[idx] - stars.xy_px[idx], axis=1)))
    if shift_px <= _FLIP_RESOLVE_SHIFT_PX or gain <= -_FLIP_RESOLVE_CHI2 or resolve is None:
        return ""
    solved = resolve(other)
    again = None if solved is None else refit_other(*solved)
    if again is None:
        return ""
    # other matches: over the stars either solve matched, one left out counts as the cap
    union = np.union1d(idx, solved[0])
    mine, theirs = np.full(len(stars), _FLIP_CAP), np.full(len(stars), _FLIP_CAP)
    mine[idx], theirs[solved[0]] = given, again
    gain = float(mine[union].sum() - theirs[union].sum())
    if gain > _FLIP_CHI2:
        return _flip_reason(gain, len(union), f"solved again: {len(solved[0])} stars matched against {len(idx)}")
    return ""


def _flip_reason(gain: float, n: int, how: str) -> str:
    return (f"the rate looks flipped: the stars moved to the stamp with the opposite sign fit better (capped "
            f"chi-square {gain:.0f} lower over {n} stars, {how}); pass the rate during this exposure as the camera "
            "turns (gyro axes in the camera frame, inertial)")


def _capped_chi2(residual_px: np.ndarray, cov_px2: np.ndarray) -> np.ndarray:
    """Each star's r^T C^-1 r, capped at ``_FLIP_CAP``: a false match (every fit carries a few) counts
    the same under either sign, and the shear's small shifts of many stars add up."""
    q = np.einsum("ni,nij,nj->n", residual_px, np.linalg.inv(cov_px2), residual_px)
    return np.minimum(q, _FLIP_CAP)


# A flipped sign's shear moves each star by little (at 0.1 deg/s, 2x2 binned: a tenth of a pixel at
# the field's edge) but the same way over the field: summed over the stars, the two signs' fits
# differ by 75-360 in chi-square at 0.1-0.5 deg/s, measured (docs/experiments/wrong-rates-and-image-rate.md);
# a false match counts 16 either way. Refused when the opposite sign fits better by more than 16.
_FLIP_CAP = 16.0
_FLIP_CHI2 = 16.0
# Solved again with the opposite sign when it moves a star by over a pixel (the matches can follow
# the sign) and its refit on the same matches is not clearly worse.
_FLIP_RESOLVE_SHIFT_PX = 1.0
_FLIP_RESOLVE_CHI2 = 50.0


def flipped_motion(motion: "CameraMotion") -> "CameraMotion":
    """The same motion with the rate's sign flipped (a gyro mounted or configured the wrong way round)."""
    neg = (lambda a: None if a is None else -np.asarray(a))
    return replace(motion, rate_cam_rad_s=-np.asarray(motion.rate_cam_rad_s), path_cam_rad=neg(motion.path_cam_rad),
                   smooth_path_cam_rad=neg(motion.smooth_path_cam_rad))


# With a rolling shutter the two signs of an image's rate move the rows' stars opposite ways; the plate
# fit of the wrong one is this much worse, or the sign is taken as unknown (measured at 0.4-7 deg/s, 2x2
# binned ASI178MM: 3.6-5x worse, or refused by the rows)
_SIGN_RMSE_RATIO = 1.5


def _fix_with_image_rate(loaded, t_utc_ns, camera, up, sigma_up_arcsec, height_m, solver, options, t0, exposure_s):
    """``zenith_fix`` with the rate measured from the frame's trails (``starfusion.image_rate``)."""
    from starfusion.earth import north_east_error_m
    from starfusion.image_rate import estimate_rate

    args = (loaded, t_utc_ns, camera, up, sigma_up_arcsec, height_m, solver, options, t0)
    est = estimate_rate(loaded.pixels, camera, exposure_s, saturation_adu=loaded.saturation_adu)
    if est.rate_cam_rad_s is None:
        fix = _fix_measured(*args, None)
        if fix.ok or est.still:
            return fix
        return replace(fix, reason=f"{fix.reason}; no rate from the trails: {est.reason}")
    signs = (1.0,) if camera.line_time_s == 0.0 else (1.0, -1.0)
    fixes = [_fix_measured(*args, est.motion(sign)) for sign in signs]
    ok = sorted((f for f in fixes if f.ok), key=lambda f: f.plate_rmse_arcsec)
    if not ok:
        return fixes[0]
    best = ok[0]
    if len(ok) == 2 and ok[1].plate_rmse_arcsec < _SIGN_RMSE_RATIO * best.plate_rmse_arcsec:
        # the rows do not tell the sign: the other fix is as likely, so the covariance spans it
        n, e = north_east_error_m(best.latitude_deg, best.longitude_deg, ok[1].latitude_deg, ok[1].longitude_deg)
        d = np.array([float(n), float(e)])
        best = replace(best, covariance_ne_m2=best.covariance_ne_m2 + np.outer(d, d))
    return replace(best, solve_time_ms=(time.perf_counter() - t0) * 1e3)


SOLVERS = ("tetra3rs", "astrometry")
_DEFAULT_SOLVERS: dict[str, PlateSolver] = {}


def default_solver(name: str = "tetra3rs") -> PlateSolver:
    """A process-wide solver instance (its database stays loaded between frames)."""
    if name not in SOLVERS:
        raise InputError(f"solver {name!r} is unknown: pass one of {', '.join(SOLVERS)}")
    if name not in _DEFAULT_SOLVERS:
        if name == "tetra3rs":
            from starfusion.solvers.tetra3 import TetraSolver

            _DEFAULT_SOLVERS[name] = TetraSolver()
        else:
            from starfusion.solvers.astrometry_net import AstrometryNetSolver

            _DEFAULT_SOLVERS[name] = AstrometryNetSolver()
    return _DEFAULT_SOLVERS[name]
