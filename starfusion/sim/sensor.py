"""Sensor and lens model of the simulated star camera: photometry, noise, digitisation.

Pure numpy. Defaults describe a ZWO ASI178MM (Sony IMX178, 3096x2080, 2.4 um
pixels, 14-bit ADC whose output the camera scales to 16 bit) behind a 16 mm f/2
lens (8 mm aperture), uncooled, at gain 0. Pixel conventions: docs/conventions.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from starfusion.camera import CameraModel
from starfusion.earth import RAD_TO_ARCSEC
from starfusion.errors import InputError


# Gaia DR3 G photometric zero point (Vega): G = -2.5 log10(e-/s) + 25.6874 for
# Gaia's 0.7278 m^2 aperture, i.e. 2.58e10 e-/s/m^2 for G = 0 with Gaia's
# optics and CCDs. Our lens+sensor is taken at 0.6 of Gaia's broad-band
# efficiency (lens transmission ~0.9, IMX178 QE below Gaia's in the red).
_GAIA_G0_E_PER_S_M2 = 10 ** (0.4 * 25.6874) / 0.7278
_RELATIVE_EFFICIENCY = 0.6
_DEFAULT_APERTURE_MM = 8.0
DEFAULT_ZERO_POINT_E_PER_S = _GAIA_G0_E_PER_S_M2 * math.pi * (0.5e-3 * _DEFAULT_APERTURE_MM) ** 2 * _RELATIVE_EFFICIENCY


@dataclass(frozen=True)
class SensorModel:
    """Photometric and electronic model of the star camera (sensor + lens).

    Geometry (``width_px`` .. ``focal_length_mm``) only feeds ``camera_model()``;
    ``render_frame`` takes the image geometry from the ``CameraModel`` it is
    given, so a small test camera can reuse this sensor's noise model.

    zero_point_e_per_s: photo-electrons per second from a G = 0 star above the
      atmosphere through the whole aperture (default ~7.8e5 for 8 mm, see the
      module constant's derivation). A G = 10 star gives ~39 e- in 0.5 s.
    gain_e_per_count / bias_counts / adc_bits: native ADC; the output image is
      scaled by 2**(16 - adc_bits), as the ASI cameras do for 16-bit frames.
    hot pixels: a fixed pattern (``hot_pixel_seed``), independent of the frame's
      random generator, with dark rates drawn from an exponential distribution
      of mean ``hot_pixel_mean_e_per_s``.
    psf_sigma_px: 1-sigma of the Gaussian PSF (optics + seeing + focus).
    """

    name: str = "ZWO ASI178MM + 16 mm f/2"
    width_px: int = 3096
    height_px: int = 2080
    pixel_pitch_um: float = 2.4
    focal_length_mm: float = 16.0
    aperture_diameter_mm: float = _DEFAULT_APERTURE_MM
    zero_point_e_per_s: float = DEFAULT_ZERO_POINT_E_PER_S
    psf_sigma_px: float = 1.2
    adc_bits: int = 14
    gain_e_per_count: float = 0.92
    bias_counts: float = 64.0
    read_noise_e: float = 2.0
    full_well_e: float = 15000.0
    dark_current_e_per_s: float = 0.1
    hot_pixel_fraction: float = 1e-5
    hot_pixel_mean_e_per_s: float = 500.0
    hot_pixel_seed: int = 178
    # Rolling shutter: first row to last. ZWO quotes ~60 frames/s at full resolution (rows read over
    # ~16 ms; not measured here); binning reads the same rows, so the binned row time doubles. 0: global.
    readout_time_s: float = 0.016

    def __post_init__(self) -> None:
        positive = (
            "pixel_pitch_um",
            "focal_length_mm",
            "aperture_diameter_mm",
            "zero_point_e_per_s",
            "psf_sigma_px",
            "gain_e_per_count",
            "full_well_e",
        )
        for name in positive:
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v > 0):
                raise InputError(f"SensorModel {name}={getattr(self, name)!r}: pass a finite positive number")
        non_negative = ("bias_counts", "read_noise_e", "dark_current_e_per_s", "hot_pixel_mean_e_per_s", "readout_time_s")
        for name in non_negative:
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v >= 0):
                raise InputError(f"SensorModel {name}={getattr(self, name)!r}: pass a finite number >= 0")
        if not 0.0 <= float(self.hot_pixel_fraction) <= 0.01:
            raise InputError(f"SensorModel hot_pixel_fraction={self.hot_pixel_fraction!r}: pass a fraction in [0, 0.01]")
        if int(self.adc_bits) != self.adc_bits or not 8 <= int(self.adc_bits) <= 16:
            raise InputError(f"SensorModel adc_bits={self.adc_bits!r}: pass an integer from 8 to 16")
        if int(self.width_px) <= 0 or int(self.height_px) <= 0:
            raise InputError(f"SensorModel size {self.width_px}x{self.height_px} px: pass positive integers")
        if self.psf_sigma_px > 20:
            raise InputError(f"SensorModel psf_sigma_px={self.psf_sigma_px}: pass at most 20 px (stamps are sized from it)")

    @property
    def focal_px(self) -> float:
        return self.focal_length_mm * 1000.0 / self.pixel_pitch_um

    @property
    def plate_scale_arcsec_per_px(self) -> float:
        return RAD_TO_ARCSEC / self.focal_px

    @property
    def output_scale(self) -> int:
        """Factor from native ADC counts to 16-bit output ADU."""
        return 2 ** (16 - int(self.adc_bits))

    @property
    def gain_e_per_adu16(self) -> float:
        return self.gain_e_per_count / self.output_scale

    @property
    def bias_adu16(self) -> float:
        return self.bias_counts * self.output_scale

    @property
    def max_counts(self) -> int:
        return 2 ** int(self.adc_bits) - 1

    @property
    def max_adu16(self) -> int:
        return self.max_counts * self.output_scale

    def camera_model(self, dist_coeffs: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)) -> CameraModel:
        """Pinhole camera of this sensor and lens, principal point at the image centre."""
        line_time = self.readout_time_s / (self.height_px - 1) if self.height_px > 1 else 0.0
        return CameraModel.from_focal(self.width_px, self.height_px, self.focal_px, dist_coeffs=tuple(dist_coeffs),
                                      line_time_s=line_time)

    def star_rate_e_per_s(self, mag_g: np.ndarray) -> np.ndarray:
        """Photo-electrons per second of stars of G magnitude ``mag_g`` above the atmosphere."""
        return self.zero_point_e_per_s * 10.0 ** (-0.4 * np.asarray(mag_g, dtype=np.float64))


def asi178mm_16mm_camera(dist_coeffs: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)) -> CameraModel:
    """CameraModel of the default star camera: 3096x2080, focal 6666.7 px (16 mm / 2.4 um)."""
    return SensorModel().camera_model(dist_coeffs)


def hot_pixel_pattern(sensor: SensorModel, width_px: int, height_px: int) -> tuple[np.ndarray, np.ndarray]:
    """Fixed hot-pixel pattern: (flat pixel index, dark rate e-/s), the same for every frame."""
    return _hot_pixel_pattern(
        sensor.hot_pixel_fraction, sensor.hot_pixel_mean_e_per_s, sensor.hot_pixel_seed, int(width_px), int(height_px)
    )


@lru_cache(maxsize=4)
def _hot_pixel_pattern(fraction: float, mean_e_per_s: float, seed: int, width_px: int, height_px: int):
    # cached: drawing it costs ~20 ms of a frame, and it is the same for every frame
    n_pix = width_px * height_px
    n_hot = int(round(fraction * n_pix))
    if n_hot == 0 or mean_e_per_s == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0)
    pattern_rng = np.random.default_rng(seed)
    index = np.sort(pattern_rng.choice(n_pix, size=n_hot, replace=False)).astype(np.int64)
    rate = pattern_rng.exponential(mean_e_per_s, size=n_hot)
    index.setflags(write=False)
    rate.setflags(write=False)
    return index, rate


_TABLE_BITS = 16
_TABLE_MAX_RATE = 5000.0


def poisson_uniform(rate: float, shape: tuple[int, ...], rng: np.random.Generator) -> np.ndarray:
    """Poisson counts of one rate for a whole frame, ~5x faster than ``rng.poisson``.

    Inverse-CDF sampling: a 16-bit uniform picks a table bucket; where no CDF
    step falls inside the bucket the count is known at once, and the few
    buckets holding a step are refined with a float64 uniform. The result is
    exact Poisson up to float64 rounding of the CDF (and a tail below 1e-15).
    """
    if rate <= 0.0:
        return np.zeros(shape, dtype=np.int64)
    if rate > _TABLE_MAX_RATE:
        return rng.poisson(rate, size=shape)
    from scipy.special import pdtr

    k_max = int(rate + 12.0 * math.sqrt(rate) + 20.0)
    cdf = pdtr(np.arange(k_max + 1), rate)
    cdf = cdf[cdf < 1.0 - 1e-15]
    n_bucket = 2**_TABLE_BITS
    bucket_start = np.arange(n_bucket) / n_bucket
    k_at_start = np.searchsorted(cdf, bucket_start, side="right")
    k_at_end = np.searchsorted(cdf, bucket_start + 1.0 / n_bucket, side="left")
    ambiguous = k_at_end > k_at_start
    bucket = rng.integers(0, n_bucket, size=shape, dtype=np.uint16)
    counts = k_at_start.astype(np.uint16)[bucket]
    refine = np.flatnonzero(ambiguous[bucket])
    if len(refine):
        u = (bucket.reshape(-1)[refine] + rng.random(len(refine))) / n_bucket
        counts.reshape(-1)[refine] = np.searchsorted(cdf, u, side="right")
    return counts


def expose(
    sensor: SensorModel,
    width_px: int,
    height_px: int,
    exposure_s: float,
    background_e_per_px: float,
    star_index: np.ndarray,
    star_e: np.ndarray,
    rng: np.random.Generator,
) -> np.ndarray:
    """Expected signal -> uint16 image (H, W) in 16-bit output ADU.

    background_e_per_px: expected sky + dark electrons per pixel over the exposure.
    star_index / star_e: flat pixel indices (unique) and expected star electrons there.
    Photon noise is Poisson on every source; the well clips at ``full_well_e``,
    then read noise, then the ADC rounds and clips to its range.
    """
    shape = (int(height_px), int(width_px))
    # The background is uniform, so one scalar-rate Poisson draw covers it; the
    # sparse sources (stars, hot pixels) are independent Poisson terms added on.
    electrons = poisson_uniform(float(background_e_per_px), shape, rng).astype(np.float32)
    flat = electrons.reshape(-1)
    hot_index, hot_rate = hot_pixel_pattern(sensor, width_px, height_px)
    if len(hot_index):
        flat[hot_index] += rng.poisson(hot_rate * exposure_s)
    if len(star_index):
        flat[star_index] += rng.poisson(star_e)
    np.minimum(electrons, np.float32(sensor.full_well_e), out=electrons)
    if sensor.read_noise_e > 0:
        noise = rng.standard_normal(shape, dtype=np.float32)
        noise *= np.float32(sensor.read_noise_e)
        electrons += noise
    electrons *= np.float32(1.0 / sensor.gain_e_per_count)
    electrons += np.float32(sensor.bias_counts)
    np.rint(electrons, out=electrons)
    np.clip(electrons, 0, sensor.max_counts, out=electrons)
    image = electrons.astype(np.uint16)
    if sensor.output_scale != 1:
        image *= np.uint16(sensor.output_scale)
    return image
