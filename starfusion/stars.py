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
    cov_px2: (N, 2, 2) full position covariance where it is not round (a
    star trail: long along the trail, short across it); None: sigma_px per axis.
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
    cov_px2: np.ndarray | None = None

    def __len__(self) -> int:
        return int(len(self.x_px))

    @property
    def xy_px(self) -> np.ndarray:
        return np.column_stack((self.x_px, self.y_px))

    def position_cov_px2(self) -> np.ndarray:
        """(N, 2, 2) position covariance of every star (round from sigma_px unless cov_px2 is given)."""
        if self.cov_px2 is not None:
            return np.asarray(self.cov_px2, dtype=np.float64)
        s2 = np.asarray(self.sigma_px, dtype=np.float64) ** 2
        return s2[:, None, None] * np.eye(2)[None]
