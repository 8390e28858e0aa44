"""Synthetic sky: the image a camera takes at a given site, time and attitude.

Apparent places come from astropy's high-level frames only (``SkyCoord`` with
proper motion, ``apply_space_motion`` to the observation epoch, then
``transform_to(AltAz(...))`` with refraction). Nothing here imports the fix
path's reduction code (``starfusion.reduction``, ``starfusion.iers``, solvers),
so a fix computed from these images is checked against an independent chain.

Conventions (pixels, camera axes, ``up_cam``, ``a_R_b``, ENU): docs/conventions.md.
Latitude and longitude of a scene are astronomical and geodetic at once: the
simulator has no deflection of the vertical.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, field

import numpy as np
from astropy.utils import iers

# Offline: the tables bundled in astropy-iers-data are used as shipped. Their
# age is no reason to refuse a time they cover (predictions included).
iers.conf.auto_download = False
iers.conf.auto_max_age = None

import astropy.units as u  # noqa: E402
import erfa  # noqa: E402
from astropy.coordinates import AltAz, EarthLocation, SkyCoord  # noqa: E402
from astropy.time import Time  # noqa: E402

from starfusion.camera import CameraModel  # noqa: E402
from starfusion.catalog import StarCatalog, load_catalog  # noqa: E402
from starfusion.errors import InputError, TimeInputError  # noqa: E402
from starfusion.sim.psf import render_stamps  # noqa: E402
from starfusion.earth import RAD_TO_ARCSEC  # noqa: E402
from starfusion.sim.sensor import SensorModel, expose  # noqa: E402
from starfusion.timeutil import astropy_time_from_utc_ns  # noqa: E402

# IERS conventional mean angular velocity of the Earth (rad/s).
EARTH_ROTATION_RAD_S = 7.292115e-5
# Longest step of a trail between two rendered sub-step positions.
_MAX_SUBSTEP_PX = 0.25
_MAX_SUBSTEPS = 1000
# Positions per exposure averaged for a path that is not a constant rate (see _geometry).
_MIN_PATH_SAMPLES = 9
# Extra cone radius for the catalogue cull: refraction at the horizon (~0.6 deg),
# aberration differences across the field, proper motion over decades.
_CULL_MARGIN_RAD = math.radians(1.0)


def _rotvec_matrix(rotvec: np.ndarray) -> np.ndarray:
    """Rotation matrix of a rotation vector (axis * angle, rad), Rodrigues' formula.

    Written here again on purpose (not ``strapdown.so3_exp``): the renderer shares no code with
    the fix path it checks (module notes)."""
    theta = float(np.linalg.norm(rotvec))
    if theta < 1e-15:
        return np.eye(3)
    k = np.asarray(rotvec, dtype=np.float64) / theta
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(theta) * kx + (1.0 - math.cos(theta)) * (kx @ kx)


def enu_R_cam_from(tilt_deg: float, tilt_azimuth_deg: float = 0.0, roll_deg: float = 0.0) -> np.ndarray:
    """Camera attitude at the site: rotation mapping camera-frame vectors to local ENU.

    Convention: ``enu_R_cam = R_tilt @ Rz(roll)``.
    - tilt 0, roll 0 is the identity: boresight +z_cam at the zenith, +x_cam
      (image right) to the east, +y_cam (image down) to the north.
    - ``roll_deg`` turns the camera about its own boresight, right-handed about
      +z_cam: at tilt 0 a positive roll swings +x_cam from east toward north.
    - ``tilt_deg`` then tips the boresight away from the zenith toward the
      horizon at azimuth ``tilt_azimuth_deg`` (from north through east), about
      the horizontal axis ``up x h`` where ``h`` is that horizontal direction.
      The boresight ends at altitude ``90 - tilt``, azimuth ``tilt_azimuth``.
    ``up_cam = enu_R_cam.T @ [0, 0, 1]``.
    """
    values = (tilt_deg, tilt_azimuth_deg, roll_deg)
    if not all(isinstance(v, (int, float, np.integer, np.floating)) and math.isfinite(float(v)) for v in values):
        raise InputError(f"enu_R_cam_from{values}: pass finite angles in degrees")
    if not 0.0 <= float(tilt_deg) <= 180.0:
        raise InputError(f"tilt_deg={tilt_deg}: pass 0..180 deg from the zenith")
    a = math.radians(float(tilt_azimuth_deg))
    axis = np.array([-math.cos(a), math.sin(a), 0.0])  # up x (sin a, cos a, 0)
    r_tilt = _rotvec_matrix(axis * math.radians(float(tilt_deg)))
    r_roll = _rotvec_matrix(np.array([0.0, 0.0, math.radians(float(roll_deg))]))
    return r_tilt @ r_roll


def _finite(name: str, value, lo: float | None = None, hi: float | None = None, hint: str = "") -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name}={value!r}: pass a number{hint}") from None
    if not math.isfinite(v):
        raise InputError(f"{name}={value!r} is not finite: pass a number{hint}")
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        raise InputError(f"{name}={value!r} is outside [{lo}, {hi}]{hint}")
    return v


@dataclass(frozen=True, eq=False)
class SkyScene:
    """One exposure: where, when, how the camera points, and the atmosphere.

    t_utc_ns: mid-exposure (of the centre row, for a rolling shutter: the camera model's
      ``line_time_s`` exposes each row at its own time), integer ns of POSIX UTC time.
    latitude_deg / longitude_deg / height_m: WGS84 site (astronomical = geodetic here).
    enu_R_cam: camera -> local ENU at mid-exposure (see ``enu_R_cam_from``).
    pressure_hpa: 0 switches refraction off; temperature_C, relative_humidity
      (0..1) and wavelength_um feed astropy's (ERFA) refraction model.
    angular_velocity_cam_rad_s: camera angular velocity in the camera frame,
      relative to the ground, constant over the exposure (star trails); the
      sky's diurnal motion is always included.
    rotation_path_cam_rad: (K, 3), K odd >= 3, replaces the constant rate: the
      camera's rotation (rotation vectors, camera frame at mid-exposure,
      relative to the ground) from mid-exposure to K equally spaced times
      from the exposure's start to its end (middle row zero; a rolling
      shutter's: from the first-read row's start to the last row's end, the
      exposure widened by the camera's ``readout_time_s``); linear in
      between. A simulated flight passes its true attitude here (a rate that
      changes during the exposure: gusts, a roll into a turn).
    sky_mag_per_arcsec2: sky background (21 dark site, ~18 suburb, ~12
      twilight, ~4 daylight).
    extinction_mag_per_airmass: starlight lost per airmass (Kasten-Young).
    cloud_cover_fraction: part of the image under cloud (a smooth random mask
      from ``cloud_seed``; 1 = uniform haze); cloud_transmission: fraction of
      starlight that passes where there is cloud (0 = opaque).
    """

    t_utc_ns: int
    latitude_deg: float
    longitude_deg: float
    height_m: float = 0.0
    enu_R_cam: np.ndarray = field(default_factory=lambda: np.eye(3))
    exposure_s: float = 0.5
    pressure_hpa: float = 1013.25
    temperature_C: float = 10.0
    relative_humidity: float = 0.5
    wavelength_um: float = 0.6
    angular_velocity_cam_rad_s: np.ndarray = field(default_factory=lambda: np.zeros(3))
    rotation_path_cam_rad: np.ndarray | None = None
    sky_mag_per_arcsec2: float = 21.0
    extinction_mag_per_airmass: float = 0.2
    cloud_cover_fraction: float = 0.0
    cloud_transmission: float = 0.0
    cloud_seed: int = 0

    def __post_init__(self) -> None:
        t = self.t_utc_ns
        if isinstance(t, bool) or not isinstance(t, (int, np.integer)):
            raise TimeInputError(
                f"t_utc_ns={t!r}: pass integer ns since the POSIX epoch (UTC), "
                "e.g. starfusion.timeutil.parse_utc_ns('2026-03-20T21:00:00Z')"
            )
        object.__setattr__(self, "t_utc_ns", int(t))
        set_ = lambda name, v: object.__setattr__(self, name, v)  # noqa: E731
        set_("latitude_deg", _finite("latitude_deg", self.latitude_deg, -90.0, 90.0, " (degrees, north positive)"))
        set_("longitude_deg", _finite("longitude_deg", self.longitude_deg, -360.0, 360.0, " (degrees, east positive)"))
        set_("height_m", _finite("height_m", self.height_m, -1.0e4, 1.0e5, " (metres above the WGS84 ellipsoid)"))
        set_("exposure_s", _finite("exposure_s", self.exposure_s, 1e-6, 3600.0, " (seconds, > 0)"))
        set_("pressure_hpa", _finite("pressure_hpa", self.pressure_hpa, 0.0, 1200.0, " (hPa; 0 = no refraction)"))
        set_("temperature_C", _finite("temperature_C", self.temperature_C, -100.0, 70.0, " (deg C)"))
        set_("relative_humidity", _finite("relative_humidity", self.relative_humidity, 0.0, 1.0, " (a fraction, not %)"))
        set_("wavelength_um", _finite("wavelength_um", self.wavelength_um, 0.2, 30.0, " (micrometres)"))
        set_("sky_mag_per_arcsec2", _finite("sky_mag_per_arcsec2", self.sky_mag_per_arcsec2, -10.0, 30.0))
        set_("extinction_mag_per_airmass", _finite("extinction_mag_per_airmass", self.extinction_mag_per_airmass, 0.0, 10.0))
        set_("cloud_cover_fraction", _finite("cloud_cover_fraction", self.cloud_cover_fraction, 0.0, 1.0))
        set_("cloud_transmission", _finite("cloud_transmission", self.cloud_transmission, 0.0, 1.0))
        set_("cloud_seed", int(self.cloud_seed))

        r = np.array(self.enu_R_cam, dtype=np.float64, copy=True)
        if r.shape != (3, 3):
            raise InputError(f"enu_R_cam has shape {r.shape}: pass a 3x3 rotation (camera -> ENU), e.g. enu_R_cam_from(...)")
        if not np.all(np.isfinite(r)):
            raise InputError("enu_R_cam has non-finite entries: pass a 3x3 rotation (camera -> ENU)")
        ortho = float(np.max(np.abs(r.T @ r - np.eye(3))))
        if ortho > 1e-6:
            raise InputError(
                f"enu_R_cam is not a rotation: |R^T R - I| = {ortho:.3g}; pass an orthonormal matrix "
                "with det +1, e.g. from starfusion.sim.enu_R_cam_from(tilt_deg, tilt_azimuth_deg, roll_deg)"
            )
        if np.linalg.det(r) < 0:
            raise InputError("enu_R_cam has det -1 (a reflection): pass a proper rotation with det +1")
        r.setflags(write=False)
        set_("enu_R_cam", r)

        w = np.array(self.angular_velocity_cam_rad_s, dtype=np.float64, copy=True).reshape(-1)
        if w.shape != (3,) or not np.all(np.isfinite(w)):
            raise InputError(
                f"angular_velocity_cam_rad_s={self.angular_velocity_cam_rad_s!r}: pass 3 finite rad/s (camera frame)"
            )
        if float(np.linalg.norm(w)) > 10.0:
            raise InputError(f"angular_velocity_cam_rad_s has norm {np.linalg.norm(w):.3g} rad/s: pass at most 10 rad/s")
        w.setflags(write=False)
        set_("angular_velocity_cam_rad_s", w)
        if self.rotation_path_cam_rad is not None:
            path = np.array(self.rotation_path_cam_rad, dtype=np.float64, copy=True)
            if path.ndim != 2 or path.shape[1] != 3 or path.shape[0] < 3 or path.shape[0] % 2 == 0:
                raise InputError(f"rotation_path_cam_rad has shape {path.shape}: pass (K, 3) rotation vectors, K odd >= 3")
            if not np.all(np.isfinite(path)) or float(np.max(np.abs(path[path.shape[0] // 2]))) > 1e-9:
                raise InputError("rotation_path_cam_rad: pass finite rotation vectors with the middle row zero (mid-exposure)")
            if float(np.max(np.linalg.norm(path, axis=1))) > 5.0 * self.exposure_s:
                raise InputError("rotation_path_cam_rad turns by more than 10 rad/s on average: pass rad, not deg")
            path.setflags(write=False)
            set_("rotation_path_cam_rad", path)

    @property
    def up_cam(self) -> np.ndarray:
        """Unit vector to the zenith in the camera frame."""
        return self.enu_R_cam.T @ np.array([0.0, 0.0, 1.0])

    @property
    def boresight_enu(self) -> np.ndarray:
        return self.enu_R_cam[:, 2].copy()


@dataclass(frozen=True, eq=False)
class RenderedFrame:
    """A rendered exposure and its truth. Star arrays are brightest first.

    image: (H, W) uint16, 16-bit output ADU.
    x_px, y_px: true centroid at mid-exposure (of the star's row, for a rolling shutter;
      docs/conventions.md pixels),
      including stars just outside the image whose PSF reaches into it
      (``in_image`` marks centroids inside).
    ra_deg, dec_deg: ICRS astrometric place at the observation epoch (catalogue
      proper motion applied; stars without a known motion stay at the catalogue epoch);
      alt_deg, az_deg: apparent (refracted when pressure > 0).
    flux_e: expected photo-electrons over the exposure (after extinction and cloud).
    saturated: the expected signal in the star's nearest pixel reaches full well.
    up_cam: zenith in the camera frame. zenith_icrs: ICRS astrometric unit
      vector of the site's zenith at mid-exposure, from astropy ``AltAz(alt=90deg)``.
    icrs_R_cam: least-squares rotation taking camera rays of a 5x5 grid over
      the image to their ICRS astrometric directions, refraction excluded. The
      sky -> camera map is not exactly a rotation (differential aberration,
      refraction), so ``icrs_R_cam @ up_cam`` and ``zenith_icrs`` differ by a
      few arcsec; ``zenith_icrs`` is the truth for a fix.
    background_e_per_px: expected sky + dark electrons per pixel.
    n_substeps: positions per star summed over the exposure (1 = still).
    """

    image: np.ndarray
    x_px: np.ndarray
    y_px: np.ndarray
    mag_g: np.ndarray
    flux_e: np.ndarray
    source_id: np.ndarray
    ra_deg: np.ndarray
    dec_deg: np.ndarray
    alt_deg: np.ndarray
    az_deg: np.ndarray
    in_image: np.ndarray
    saturated: np.ndarray
    up_cam: np.ndarray
    zenith_icrs: np.ndarray
    zenith_ra_deg: float
    zenith_dec_deg: float
    icrs_R_cam: np.ndarray
    background_e_per_px: float
    n_substeps: int
    scene: SkyScene
    camera: CameraModel
    render_time_ms: float

    def __len__(self) -> int:
        return int(len(self.x_px))

    @property
    def xy_px(self) -> np.ndarray:
        return np.column_stack((self.x_px, self.y_px))


def _enu_from_alt_az(alt_rad: np.ndarray, az_rad: np.ndarray) -> np.ndarray:
    """Azimuth from north through east; ENU = (east, north, up)."""
    ca = np.cos(alt_rad)
    return np.column_stack((ca * np.sin(az_rad), ca * np.cos(az_rad), np.sin(alt_rad)))


def _alt_az_from_enu(v_enu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    v = v_enu / np.linalg.norm(v_enu, axis=1, keepdims=True)
    return np.arcsin(np.clip(v[:, 2], -1.0, 1.0)), np.arctan2(v[:, 0], v[:, 1]) % (2 * math.pi)


def _unit_icrs(ra_rad: np.ndarray, dec_rad: np.ndarray) -> np.ndarray:
    cd = np.cos(dec_rad)
    return np.column_stack((cd * np.cos(ra_rad), cd * np.sin(ra_rad), np.sin(dec_rad)))


def _location(scene: SkyScene) -> EarthLocation:
    return EarthLocation.from_geodetic(
        lon=scene.longitude_deg * u.deg, lat=scene.latitude_deg * u.deg, height=scene.height_m * u.m, ellipsoid="WGS84"
    )


def _altaz_frame(scene: SkyScene, obstime: Time, refracted: bool) -> AltAz:
    if refracted and scene.pressure_hpa > 0:
        return AltAz(
            location=_location(scene),
            obstime=obstime,
            pressure=scene.pressure_hpa * u.hPa,
            temperature=scene.temperature_C * u.deg_C,
            relative_humidity=scene.relative_humidity,
            obswl=scene.wavelength_um * u.um,
        )
    return AltAz(location=_location(scene), obstime=obstime)


def _icrs_of_enu(scene: SkyScene, obstime: Time, v_enu: np.ndarray) -> np.ndarray:
    """Geometric (unrefracted) local directions -> ICRS astrometric unit vectors, via astropy."""
    alt, az = _alt_az_from_enu(v_enu)
    coord = SkyCoord(alt=alt * u.rad, az=az * u.rad, frame=_altaz_frame(scene, obstime, refracted=False))
    icrs = coord.icrs
    return _unit_icrs(icrs.ra.rad, icrs.dec.rad)


def true_zenith_icrs(t_utc_ns: int, latitude_deg: float, longitude_deg: float, height_m: float = 0.0) -> np.ndarray:
    """ICRS astrometric unit vector of the (geodetic) zenith of a site at a time, by astropy."""
    scene = SkyScene(t_utc_ns=t_utc_ns, latitude_deg=latitude_deg, longitude_deg=longitude_deg, height_m=height_m)
    return _icrs_of_enu(scene, astropy_time_from_utc_ns(scene.t_utc_ns), np.array([[0.0, 0.0, 1.0]]))[0]


_UNIT_CACHE: dict[int, tuple[StarCatalog, np.ndarray]] = {}


def _catalog_units(catalog: StarCatalog) -> np.ndarray:
    """ICRS unit vectors at the catalogue epoch (for culling); cached per catalogue object."""
    hit = _UNIT_CACHE.get(id(catalog))
    if hit is not None and hit[0] is catalog:
        return hit[1]
    units = _unit_icrs(np.radians(catalog.ra_deg), np.radians(catalog.dec_deg))
    _UNIT_CACHE.clear()
    _UNIT_CACHE[id(catalog)] = (catalog, units)
    return units


def _wahba(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotation R minimising sum |b_i - R a_i|^2 (SVD solution)."""
    h = b.T @ a
    uu, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(uu @ vt))
    return uu @ np.diag([1.0, 1.0, d]) @ vt


@dataclass(frozen=True)
class _Stars:
    """Stars that reach the image, with their mid-exposure and sub-step pixel positions."""

    catalog_index: np.ndarray
    ra_deg: np.ndarray
    dec_deg: np.ndarray
    alt_rad: np.ndarray
    az_rad: np.ndarray
    x_px: np.ndarray  # (N,) mid-exposure
    y_px: np.ndarray
    x_sub_px: np.ndarray  # (N, K)
    y_sub_px: np.ndarray


@dataclass(frozen=True)
class _Geometry:
    stars: _Stars
    zenith_icrs: np.ndarray
    icrs_R_cam: np.ndarray


def _field_radius_norm(camera: CameraModel, pad_px: float) -> float:
    """Largest undistorted normalised radius of points up to pad_px outside the image border."""
    w, h = camera.width_px, camera.height_px
    xs = np.linspace(-pad_px, w - 1 + pad_px, 9)
    ys = np.linspace(-pad_px, h - 1 + pad_px, 9)
    border = np.concatenate(
        [
            np.column_stack((xs, np.full_like(xs, ys[0]))),
            np.column_stack((xs, np.full_like(xs, ys[-1]))),
            np.column_stack((np.full_like(ys, xs[0]), ys)),
            np.column_stack((np.full_like(ys, xs[-1]), ys)),
        ]
    )
    rays = camera.pixels_to_rays_cam(border)
    return float(np.max(np.hypot(rays[:, 0], rays[:, 1]) / rays[:, 2]))


def _project(camera: CameraModel, v_cam: np.ndarray, r_max_norm: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Camera-frame directions -> pixels; ok marks rays in front of the lens within the field
    (outside it a distortion polynomial can fold far rays back into the image)."""
    z = v_cam[..., 2]
    ok = z > 1e-9
    zs = np.where(ok, z, 1.0)
    r_norm = np.hypot(v_cam[..., 0], v_cam[..., 1]) / zs
    ok &= r_norm <= r_max_norm
    safe = np.where(ok[..., None], v_cam, np.array([0.0, 0.0, 1.0]))  # no division by z <= 0
    xy = camera.rays_cam_to_pixels(safe.reshape(-1, 3)).reshape(v_cam.shape[:-1] + (2,))
    return xy[..., 0], xy[..., 1], ok


def _geometry(
    scene: SkyScene,
    camera: CameraModel,
    catalog: StarCatalog,
    mag_limit_g: float | None,
    reach_px: float,
    with_motion: bool,
    psf_sigma_px: float | None = None,
) -> _Geometry:
    obstime = astropy_time_from_utc_ns(scene.t_utc_ns)
    w, h = camera.width_px, camera.height_px
    t_half = 0.5 * scene.exposure_s
    omega_cam = np.asarray(scene.angular_velocity_cam_rad_s) if with_motion else np.zeros(3)
    lat = math.radians(scene.latitude_deg)
    pole_enu = np.array([0.0, math.cos(lat), math.sin(lat)])  # Earth's rotation axis seen from the site
    omega_enu = EARTH_ROTATION_RAD_S * pole_enu if with_motion else np.zeros(3)
    path = scene.rotation_path_cam_rad if with_motion else None
    # A rolling shutter exposes each row at its own time (camera.row_time_offset_s): the light comes
    # over the exposure widened by the readout, which a given path spans (SkyScene).
    rolling = with_motion and camera.line_time_s > 0.0
    t_span = t_half + (0.5 * camera.readout_time_s if rolling else 0.0)
    path_taus = None if path is None else np.linspace(-t_span, t_span, len(path))
    turn_rad = float(np.linalg.norm(omega_cam)) * t_span if path is None else float(np.max(np.linalg.norm(path, axis=1)))
    smear_rad = turn_rad + float(np.linalg.norm(omega_enu)) * t_span

    # One astropy call for the zenith, the boresight and a 5x5 grid of field rays.
    gx, gy = np.meshgrid(np.linspace(0, w - 1, 5), np.linspace(0, h - 1, 5))
    grid_cam = camera.pixels_to_rays_cam(np.column_stack((gx.ravel(), gy.ravel())))
    r_enu = np.asarray(scene.enu_R_cam)
    local = np.vstack(([0.0, 0.0, 1.0], r_enu[:, 2], grid_cam @ r_enu.T))
    icrs = _icrs_of_enu(scene, obstime, local)
    zenith_icrs, boresight_icrs, grid_icrs = icrs[0], icrs[1], icrs[2:]
    icrs_R_cam = _wahba(grid_cam, grid_icrs)

    # Cull by angle from the boresight before the expensive transform.
    pad_px = reach_px + smear_rad * max(camera.fx_px, camera.fy_px)
    r_max_norm = _field_radius_norm(camera, pad_px)
    cone_rad = math.atan(r_max_norm) + smear_rad + _CULL_MARGIN_RAD
    units = _catalog_units(catalog)
    n_cat = len(catalog)
    if mag_limit_g is not None:
        n_cat = int(np.searchsorted(catalog.mag_g, mag_limit_g, side="right"))
    if cone_rad < math.pi:
        candidates = np.flatnonzero(units[:n_cat] @ boresight_icrs >= math.cos(cone_rad))
    else:
        candidates = np.arange(n_cat)

    if len(candidates) == 0:
        empty = np.zeros(0)
        stars = _Stars(
            catalog_index=np.zeros(0, dtype=np.int64), ra_deg=empty, dec_deg=empty, alt_rad=empty, az_rad=empty,
            x_px=empty, y_px=empty, x_sub_px=np.zeros((0, 1)), y_sub_px=np.zeros((0, 1)),
        )
        return _Geometry(stars=stars, zenith_icrs=zenith_icrs, icrs_R_cam=icrs_R_cam)

    # Unknown motions are zero in the catalogue: those stars stay at its epoch.
    pmra, pmdec = catalog.pmra_mas_yr[candidates], catalog.pmdec_mas_yr[candidates]
    epoch = Time(catalog.epoch_jyear, format="jyear", scale="tcb")
    coord = SkyCoord(
        ra=catalog.ra_deg[candidates] * u.deg,
        dec=catalog.dec_deg[candidates] * u.deg,
        pm_ra_cosdec=pmra * u.mas / u.yr,
        pm_dec=pmdec * u.mas / u.yr,
        frame="icrs",
        obstime=epoch,
    )
    with warnings.catch_warnings():
        # Without a distance ERFA places stars at its minimum parallax and says
        # so; barycentric directions are what we want (parallax is not rendered).
        warnings.filterwarnings("ignore", category=erfa.ErfaWarning, message=".*distance overridden.*")
        warnings.filterwarnings("ignore", category=erfa.ErfaWarning, message=".*binary logical OR.*")
        moved = coord.apply_space_motion(new_obstime=obstime)
    # Drop the (unknown) distance and velocities: directions at infinity.
    astrometric = SkyCoord(ra=moved.ra, dec=moved.dec, frame="icrs")
    apparent = astrometric.transform_to(_altaz_frame(scene, obstime, refracted=True))
    alt = np.asarray(apparent.alt.rad, dtype=np.float64)
    az = np.asarray(apparent.az.rad, dtype=np.float64)
    v_enu = _enu_from_alt_az(alt, az)

    # Positions over the exposure: the camera turns by omega_cam (camera frame)
    # and the sky turns by -omega_enu about the Earth's axis (ENU frame):
    # v_cam(t) = Exp(-omega_cam t) enu_R_cam^T Exp(-omega_enu t) v_enu(0).
    def cam_rotation(t_s: float) -> np.ndarray:
        if path is None:
            turn = omega_cam * t_s
        else:
            turn = np.array([np.interp(t_s, path_taus, path[:, k]) for k in range(3)])
        return _rotvec_matrix(-turn) @ r_enu.T @ _rotvec_matrix(-omega_enu * t_s)

    def rows_timed(v: np.ndarray, taus_s: np.ndarray):
        """Pixels of (N, 3) ENU directions at exposure phases taus_s (K,) under the rolling shutter: row y
        sees the sky at phase + row_time_offset_s(y), y where the star then is. Each star's path near
        each phase is taken as quadratic (its velocity and acceleration from the neighbouring phases
        when they are dense, else from positions half a readout either side: over the readout's
        milliseconds the motion's third derivative leaves micro-pixels), and the row it is seen on
        is found on it by a fixed point (a star crosses a row in far more than a line time)."""
        def at(taus):
            dirs = np.stack([v @ cam_rotation(t).T for t in taus], axis=1)  # (N, K, 3)
            return _project(camera, dirs, r_max_norm)

        x, y, ok = at(taus_s)
        if len(taus_s) >= 5:
            step = float(taus_s[1] - taus_s[0])
            vx, vy = (np.gradient(a, step, axis=1, edge_order=2) for a in (x, y))
            ax, ay = (np.gradient(a, step, axis=1, edge_order=2) for a in (vx, vy))
        else:
            h = max(0.5 * camera.readout_time_s, 1e-4)
            (x0, y0, ok0), (x1, y1, ok1) = at(taus_s - h), at(taus_s + h)
            vx, vy = (x1 - x0) / (2 * h), (y1 - y0) / (2 * h)
            ax, ay = (x1 - 2 * x + x0) / h**2, (y1 - 2 * y + y0) / h**2
            ok = ok & ok0 & ok1
        dt = np.zeros_like(x)
        for _ in range(3):
            dt = camera.row_time_offset_s(y + vy * dt + 0.5 * ay * dt * dt)
        return x + vx * dt + 0.5 * ax * dt * dt, y + vy * dt + 0.5 * ay * dt * dt, ok

    keep = alt > 0.0  # the ground hides stars below the horizon
    if rolling:
        x_mid, y_mid, ok_mid = (a[:, 0] for a in rows_timed(v_enu, np.zeros(1)))
    else:
        x_mid, y_mid, ok_mid = _project(camera, v_enu @ r_enu, r_max_norm)
    keep &= ok_mid
    if smear_rad > 0:
        ends = np.stack([v_enu @ cam_rotation(t).T for t in (-t_span, t_span)])
        x_end, y_end, ok_end = _project(camera, ends, r_max_norm)
        keep &= ok_end.all(axis=0)
        path_px = np.hypot(x_end[0] - x_mid, y_end[0] - y_mid) + np.hypot(x_end[1] - x_mid, y_end[1] - y_mid)
        path_max = float(np.max(np.where(keep, path_px, 0.0), initial=0.0))
        # Gaussians one sigma apart sum to a trail whose ripple is exp(-2 pi^2) ~ 3e-9
        # of its level (Poisson summation), so one PSF sigma per sub-step is exact enough
        step_px = psf_sigma_px if psf_sigma_px else _MAX_SUBSTEP_PX
        n_sub = int(min(_MAX_SUBSTEPS, max(1, math.ceil(path_max / step_px))))
    else:
        n_sub = 1
    idx = np.flatnonzero(keep)
    v_keep = v_enu[idx]
    # A rate that changes during the exposure (a given path) moves even a short trail's light centroid
    # off its mid-exposure position (by alpha T^2 / 24: 3" at 0.1 deg/s^2 over 0.5 s), so each sub-step
    # is the mean of `fine` positions over its slice, not the slice's mid-point (the quadratic term's
    # error falls as 1/(n_sub fine)^2). A constant rate's straight, uniform trail needs no such care.
    fine = max(1, math.ceil(_MIN_PATH_SAMPLES / n_sub)) if path is not None else 1
    if n_sub == 1 and fine == 1:
        x_sub, y_sub = x_mid[idx, None], y_mid[idx, None]
    else:
        # Mid-points of K equal slices of the exposure, symmetric about mid-exposure.
        k_all = n_sub * fine
        taus = ((np.arange(k_all) + 0.5) / k_all - 0.5) * scene.exposure_s
        if rolling:
            x_sub, y_sub, ok_sub = rows_timed(v_keep, taus)
        else:
            v_sub = np.stack([v_keep @ cam_rotation(t).T for t in taus], axis=1)  # (N, K, 3)
            x_sub, y_sub, ok_sub = _project(camera, v_sub, r_max_norm)
        if fine > 1:
            x_sub = x_sub.reshape(len(idx), n_sub, fine).mean(axis=2)
            y_sub = y_sub.reshape(len(idx), n_sub, fine).mean(axis=2)
            ok_sub = ok_sub.reshape(len(idx), n_sub, fine).all(axis=2)
        good = ok_sub.all(axis=1)
        idx, v_keep, x_sub, y_sub = idx[good], v_keep[good], x_sub[good], y_sub[good]
    # Keep stars whose stamp reaches into the image.
    inside = (
        (x_sub.max(axis=1) >= -reach_px)
        & (x_sub.min(axis=1) <= w - 1 + reach_px)
        & (y_sub.max(axis=1) >= -reach_px)
        & (y_sub.min(axis=1) <= h - 1 + reach_px)
    )
    idx, x_sub, y_sub = idx[inside], x_sub[inside], y_sub[inside]
    order = np.argsort(catalog.mag_g[candidates[idx]], kind="stable")
    idx, x_sub, y_sub = idx[order], x_sub[order], y_sub[order]
    stars = _Stars(
        catalog_index=candidates[idx],
        ra_deg=np.asarray(astrometric.ra.deg)[idx],
        dec_deg=np.asarray(astrometric.dec.deg)[idx],
        alt_rad=alt[idx],
        az_rad=az[idx],
        x_px=x_mid[idx],
        y_px=y_mid[idx],
        x_sub_px=x_sub,
        y_sub_px=y_sub,
    )
    return _Geometry(stars=stars, zenith_icrs=zenith_icrs, icrs_R_cam=icrs_R_cam)


def airmass(alt_rad: np.ndarray) -> np.ndarray:
    """Kasten & Young (1989) relative airmass; finite (~38) at the horizon."""
    alt_deg = np.degrees(np.maximum(np.asarray(alt_rad, dtype=np.float64), 0.0))
    return 1.0 / (np.sin(np.radians(alt_deg)) + 0.50572 * (alt_deg + 6.07995) ** -1.6364)


def cloud_transmission_at(scene: SkyScene, width_px: int, height_px: int, x_px: np.ndarray, y_px: np.ndarray) -> np.ndarray:
    """Fraction of starlight passing the scene's clouds at image positions (1 = clear)."""
    x = np.asarray(x_px, dtype=np.float64)
    y = np.asarray(y_px, dtype=np.float64)
    cover, t_cloud = scene.cloud_cover_fraction, scene.cloud_transmission
    if cover <= 0.0:
        return np.ones_like(x)
    if cover >= 1.0:
        return np.full_like(x, t_cloud)
    from scipy.ndimage import map_coordinates

    # A smooth random field on a coarse grid (cells ~1/6 of the short side),
    # interpolated with cubic splines and cut at the quantile giving the cover.
    cells = max(int(width_px), int(height_px)) / 6.0
    ny, nx = int(math.ceil(height_px / cells)) + 3, int(math.ceil(width_px / cells)) + 3
    coarse = np.random.default_rng(scene.cloud_seed).standard_normal((ny, nx))

    def field_at(xx: np.ndarray, yy: np.ndarray) -> np.ndarray:
        return map_coordinates(coarse, [yy / cells + 1.0, xx / cells + 1.0], order=3, mode="nearest")

    sx, sy = np.meshgrid(np.linspace(0, width_px - 1, 64), np.linspace(0, height_px - 1, 48))
    sample = field_at(sx.ravel(), sy.ravel())
    threshold = np.quantile(sample, 1.0 - cover)
    edge = 0.1 * float(np.std(sample))
    s = np.clip((field_at(x, y) - threshold) / edge + 0.5, 0.0, 1.0)
    in_cloud = s * s * (3.0 - 2.0 * s)  # smoothstep: soft cloud edges
    return 1.0 - (1.0 - t_cloud) * in_cloud


def sky_background_e_per_px_s(scene: SkyScene, camera: CameraModel, sensor: SensorModel) -> float:
    """Sky photo-electrons per pixel per second (uniform; solid angle of a central pixel)."""
    pixel_arcsec2 = (RAD_TO_ARCSEC / camera.fx_px) * (RAD_TO_ARCSEC / camera.fy_px)
    return float(sensor.zero_point_e_per_s * 10.0 ** (-0.4 * scene.sky_mag_per_arcsec2) * pixel_arcsec2)


def _truth_fields(scene: SkyScene, camera: CameraModel, catalog: StarCatalog, geo: "_Geometry", mag: np.ndarray) -> dict:
    """Star and frame truth shared by every rendering style (RenderedFrame, PlanetariumFrame)."""
    st, z = geo.stars, geo.zenith_icrs
    w, h = camera.width_px, camera.height_px
    return dict(
        x_px=st.x_px,
        y_px=st.y_px,
        mag_g=mag,
        source_id=catalog.source_id[st.catalog_index],
        ra_deg=st.ra_deg,
        dec_deg=st.dec_deg,
        alt_deg=np.degrees(st.alt_rad),
        az_deg=np.degrees(st.az_rad),
        in_image=(st.x_px >= -0.5) & (st.x_px < w - 0.5) & (st.y_px >= -0.5) & (st.y_px < h - 0.5),
        up_cam=scene.up_cam,
        zenith_icrs=z,
        zenith_ra_deg=float(np.degrees(np.arctan2(z[1], z[0])) % 360.0),
        zenith_dec_deg=float(np.degrees(np.arcsin(np.clip(z[2], -1.0, 1.0)))),
        icrs_R_cam=geo.icrs_R_cam,
        scene=scene,
        camera=camera,
    )


def _check_inputs(scene, camera, sensor, catalog=None, mag_limit_g=None) -> None:
    if catalog is not None and not isinstance(catalog, StarCatalog):
        raise InputError(f"catalog is {type(catalog).__name__}: pass a starfusion.catalog.StarCatalog or None")
    if mag_limit_g is not None:
        _finite("mag_limit_g", mag_limit_g, hint=" (G magnitude) or None for the whole catalogue")
    if not isinstance(scene, SkyScene):
        raise InputError(f"scene is {type(scene).__name__}: pass a starfusion.sim.SkyScene")
    if not isinstance(camera, CameraModel):
        raise InputError(f"camera is {type(camera).__name__}: pass a starfusion.camera.CameraModel")
    if sensor is not None and not isinstance(sensor, SensorModel):
        raise InputError(f"sensor is {type(sensor).__name__}: pass a starfusion.sim.SensorModel")


def render_frame(
    scene: SkyScene,
    camera: CameraModel,
    sensor: SensorModel,
    rng: np.random.Generator,
    catalog: StarCatalog | None = None,
    mag_limit_g: float | None = None,
) -> RenderedFrame:
    """Render one exposure with noise; see ``RenderedFrame`` for the truth it carries.

    catalog: defaults to the bundled Gaia catalogue (``starfusion.catalog.load_catalog``).
    mag_limit_g: render only stars with G <= mag_limit_g (default: the whole catalogue, G <= 10).
    """
    t_start = time.perf_counter()
    _check_inputs(scene, camera, sensor, catalog, mag_limit_g)
    if not isinstance(rng, np.random.Generator):
        raise InputError(f"rng is {type(rng).__name__}: pass a seeded numpy Generator, np.random.default_rng(seed)")
    if catalog is None:
        catalog = load_catalog()
    w, h = camera.width_px, camera.height_px
    reach_px = 5.0 * sensor.psf_sigma_px + 1.0
    geo = _geometry(scene, camera, catalog, mag_limit_g, reach_px, with_motion=True, psf_sigma_px=sensor.psf_sigma_px)
    st = geo.stars
    mag = catalog.mag_g[st.catalog_index]
    flux_e = (
        sensor.star_rate_e_per_s(mag)
        * scene.exposure_s
        * 10.0 ** (-0.4 * scene.extinction_mag_per_airmass * airmass(st.alt_rad))
        * cloud_transmission_at(scene, w, h, st.x_px, st.y_px)
    )
    background_e = (sky_background_e_per_px_s(scene, camera, sensor) + sensor.dark_current_e_per_s) * scene.exposure_s
    # Long trails (a swaying ship) spread faint stars below the noise; skip drawing
    # those (their truth stays in the result): a star whose peak pixel would get
    # < 20 % of one sigma of the background noise is far below any detection
    # threshold, and drawing thousands of such trails costs seconds per frame.
    trail_px = np.hypot(np.ptp(st.x_sub_px, axis=1), np.ptp(st.y_sub_px, axis=1))
    psf_area_px = 2.0 * math.pi * sensor.psf_sigma_px**2
    peak_e = flux_e / psf_area_px / np.maximum(1.0, trail_px / (2.5 * sensor.psf_sigma_px))
    drawn = peak_e >= 0.2 * math.sqrt(background_e + sensor.read_noise_e**2)
    star_index, star_e = render_stamps(st.x_sub_px[drawn], st.y_sub_px[drawn], flux_e[drawn], sensor.psf_sigma_px, w, h)
    image = expose(sensor, w, h, scene.exposure_s, background_e, star_index, star_e, rng)

    truth = _truth_fields(scene, camera, catalog, geo, mag)
    in_image = truth["in_image"]
    saturated = np.zeros(len(mag), dtype=bool)
    if len(star_index):
        near = np.flatnonzero(in_image)
        flat = np.rint(st.y_px[near]).astype(np.int64) * w + np.rint(st.x_px[near]).astype(np.int64)
        pos = np.clip(np.searchsorted(star_index, flat), 0, len(star_index) - 1)
        peak = np.where(star_index[pos] == flat, star_e[pos], 0.0)
        saturated[near] = peak + background_e >= sensor.full_well_e
    return RenderedFrame(
        image=image,
        flux_e=flux_e,
        saturated=saturated,
        **truth,
        background_e_per_px=float(background_e),
        n_substeps=int(st.x_sub_px.shape[1]),
        render_time_ms=(time.perf_counter() - t_start) * 1000.0,
    )
