"""Detected stars: the typed output of star detection (conventions: docs/conventions.md)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class StarList:
    """Stars found in one image, brightest first.

    x_px, y_px: sub-pixel centroid (x = col, y = row, (0, 0) = centre of the
    top-left pixel). sigma_px: 1-sigma centroid uncertainty per axis.
    flux_adu: background-subtracted integrated flux. snr: flux over its noise.
    saturated: the star has pixels at or above the saturation level.
    """

    x_px: np.ndarray
    y_px: np.ndarray
    flux_adu: np.ndarray
    snr: np.ndarray
    sigma_px: np.ndarray
    saturated: np.ndarray
    width_px: int
    height_px: int
    background_adu: float
    background_sigma_adu: float

    def __len__(self) -> int:
        return int(len(self.x_px))

    @property
    def xy_px(self) -> np.ndarray:
        return np.column_stack((self.x_px, self.y_px))
