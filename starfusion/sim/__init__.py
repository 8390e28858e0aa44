"""Synthetic star-camera images with known truth, independent of the fix path.

Importing this package switches astropy's IERS auto-download off (the tables
in astropy-iers-data are used; no network). Conventions: docs/conventions.md.

    from starfusion.sim import SkyScene, SensorModel, asi178mm_16mm_camera, enu_R_cam_from, render_frame
    scene = SkyScene(t_utc_ns=parse_utc_ns("2026-03-20T21:00:00Z"), latitude_deg=48.1, longitude_deg=11.6,
                     enu_R_cam=enu_R_cam_from(tilt_deg=10, tilt_azimuth_deg=90))
    frame = render_frame(scene, asi178mm_16mm_camera(), SensorModel(), np.random.default_rng(1))
"""

from starfusion.sim.planetarium import PlanetariumFrame, PlanetariumStyle, render_planetarium
from starfusion.sim.sensor import DEFAULT_ZERO_POINT_E_PER_S, SensorModel, asi178mm_16mm_camera, hot_pixel_pattern
from starfusion.sim.sky import (
    EARTH_ROTATION_RAD_S,
    RenderedFrame,
    SkyScene,
    airmass,
    cloud_transmission_at,
    enu_R_cam_from,
    render_frame,
    sky_background_e_per_px_s,
    true_zenith_icrs,
)

__all__ = [
    "DEFAULT_ZERO_POINT_E_PER_S",
    "EARTH_ROTATION_RAD_S",
    "PlanetariumFrame",
    "PlanetariumStyle",
    "RenderedFrame",
    "SensorModel",
    "SkyScene",
    "airmass",
    "asi178mm_16mm_camera",
    "cloud_transmission_at",
    "enu_R_cam_from",
    "hot_pixel_pattern",
    "render_frame",
    "render_planetarium",
    "sky_background_e_per_px_s",
    "true_zenith_icrs",
]
