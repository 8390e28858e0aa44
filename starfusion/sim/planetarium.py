"""Planetarium-style "screenshot" of the sky: 8-bit RGB, no noise, stars as discs.

Same apparent-place physics as ``render_frame`` (astropy, refraction as the
scene says), drawn the way sky-chart programs draw: anti-aliased discs whose
radius grows with brightness, gamma-encoded, the brightest stars flat white.
It lets the fix path be tested on images that no sensor model produced.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from starfusion.camera import CameraModel
from starfusion.catalog import StarCatalog, load_catalog
from starfusion.errors import InputError
from starfusion.sim.sky import SkyScene, _check_inputs, _geometry, _truth_fields


@dataclass(frozen=True)
class PlanetariumStyle:
    """How stars are drawn. Disc radius = radius_faint_px + radius_per_mag_px *
    (mag_limit_g - G), at most radius_max_px; linear intensity 10**(-0.4 (G -
    mag_white_g)) clipped to [intensity_faint, 1], so stars brighter than
    mag_white_g are flat white discs."""

    mag_limit_g: float = 7.5
    radius_faint_px: float = 0.8
    radius_per_mag_px: float = 0.6
    radius_max_px: float = 7.0
    mag_white_g: float = 1.5
    intensity_faint: float = 0.08
    gamma: float = 2.2
    background_rgb: tuple[int, int, int] = (4, 6, 18)
    star_rgb: tuple[int, int, int] = (255, 250, 240)

    def __post_init__(self) -> None:
        for name in ("radius_faint_px", "radius_per_mag_px", "radius_max_px", "gamma", "intensity_faint"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v > 0):
                raise InputError(f"PlanetariumStyle {name}={v}: pass a finite positive number")
        if self.radius_max_px > 50:
            raise InputError(f"PlanetariumStyle radius_max_px={self.radius_max_px}: pass at most 50 px")
        for name in ("background_rgb", "star_rgb"):
            rgb = tuple(getattr(self, name))
            if len(rgb) != 3 or not all(0 <= int(c) <= 255 for c in rgb):
                raise InputError(f"PlanetariumStyle {name}={rgb}: pass three integers 0..255")


@dataclass(frozen=True, eq=False)
class PlanetariumFrame:
    """A planetarium-style image and its truth (fields as in ``RenderedFrame``).

    image: (H, W, 3) uint8 RGB. x_px, y_px: disc centres (apparent place at
    ``scene.t_utc_ns``, no motion). radius_px: drawn disc radius.
    """

    image: np.ndarray
    x_px: np.ndarray
    y_px: np.ndarray
    mag_g: np.ndarray
    radius_px: np.ndarray
    source_id: np.ndarray
    ra_deg: np.ndarray
    dec_deg: np.ndarray
    alt_deg: np.ndarray
    az_deg: np.ndarray
    in_image: np.ndarray
    up_cam: np.ndarray
    zenith_icrs: np.ndarray
    zenith_ra_deg: float
    zenith_dec_deg: float
    icrs_R_cam: np.ndarray
    scene: SkyScene
    camera: CameraModel
    render_time_ms: float

    def __len__(self) -> int:
        return int(len(self.x_px))

    @property
    def xy_px(self) -> np.ndarray:
        return np.column_stack((self.x_px, self.y_px))


def render_planetarium(
    scene: SkyScene,
    camera: CameraModel,
    style: PlanetariumStyle | None = None,
    catalog: StarCatalog | None = None,
) -> PlanetariumFrame:
    """Draw the scene's sky as a sky-chart program would (deterministic, no noise)."""
    t_start = time.perf_counter()
    _check_inputs(scene, camera, None, catalog)
    style = PlanetariumStyle() if style is None else style
    if not isinstance(style, PlanetariumStyle):
        raise InputError(f"style is {type(style).__name__}: pass a starfusion.sim.PlanetariumStyle")
    if catalog is None:
        catalog = load_catalog()
    w, h = camera.width_px, camera.height_px
    reach = style.radius_max_px + 1.0
    geo = _geometry(scene, camera, catalog, style.mag_limit_g, reach, with_motion=False)
    st = geo.stars
    mag = catalog.mag_g[st.catalog_index]
    radius = np.minimum(style.radius_faint_px + style.radius_per_mag_px * (style.mag_limit_g - mag), style.radius_max_px)
    intensity = np.clip(10.0 ** (-0.4 * (mag - style.mag_white_g)), style.intensity_faint, 1.0)

    linear = np.zeros(h * w)
    if len(mag):
        half = int(math.ceil(reach))
        offs = np.arange(-half, half + 1)
        cx = np.rint(st.x_px).astype(np.int64)
        cy = np.rint(st.y_px).astype(np.int64)
        cols = cx[:, None, None] + offs[None, None, :]
        rows = cy[:, None, None] + offs[None, :, None]
        dist = np.hypot(cols - st.x_px[:, None, None], rows - st.y_px[:, None, None])
        # Linear ramp over one pixel at the rim: the usual analytic anti-aliasing,
        # symmetric about the centre so discs do not shift their centroid.
        cover = np.clip(radius[:, None, None] + 0.5 - dist, 0.0, 1.0)
        inside = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w) & (cover > 0)
        linear = np.bincount(
            (rows * w + cols)[inside], weights=(cover * intensity[:, None, None])[inside], minlength=h * w
        )
    bg = np.asarray(style.background_rgb, dtype=np.float64)
    fg = np.asarray(style.star_rgb, dtype=np.float64)
    image = np.empty((h * w, 3), dtype=np.uint8)
    image[:] = np.asarray(style.background_rgb, dtype=np.uint8)
    lit = np.flatnonzero(linear)  # stars cover a small part of the frame
    level = np.clip(linear[lit], 0.0, 1.0) ** (1.0 / style.gamma)
    image[lit] = np.rint(bg[None, :] + level[:, None] * (fg - bg)[None, :]).astype(np.uint8)
    image = image.reshape(h, w, 3)

    return PlanetariumFrame(
        image=image,
        radius_px=radius,
        **_truth_fields(scene, camera, catalog, geo, mag),
        render_time_ms=(time.perf_counter() - t_start) * 1000.0,
    )
