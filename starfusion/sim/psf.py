"""Pixel-integrated Gaussian star stamps, with trails as sums of sub-step positions.

Pixel ``j`` covers ``[j - 0.5, j + 0.5]`` (docs/conventions.md), so a Gaussian
centred at ``x`` puts ``Phi((j + 0.5 - x)/s) - Phi((j - 0.5 - x)/s)`` of its
flux in column ``j``. Integrating (not point-sampling) keeps the flux-weighted
centroid of every stamp at ``x`` exactly, whatever the sub-pixel phase.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.special import erf

# Stamps reach this many sigma beyond the outermost sub-step position; the flux
# lost outside is ~1e-6 per axis.
_STAMP_SIGMAS = 5.0
# Upper bound on elements of one batched (stars x substeps x stamp) array.
_CHUNK_ELEMENTS = 4_000_000


def _axis_weights(edges0: np.ndarray, n: int, centres: np.ndarray, sigma_px: float) -> np.ndarray:
    """(N, K, n) fraction of each sub-step's flux falling in pixels edges0 + 0..n-1 along one axis."""
    edges = edges0[:, None, None] + np.arange(n + 1, dtype=np.float64)[None, None, :] - 0.5
    cdf = erf((edges - centres[:, :, None]) * (1.0 / (math.sqrt(2.0) * sigma_px)))
    return 0.5 * np.diff(cdf, axis=2)


def render_stamps(
    x_px: np.ndarray,
    y_px: np.ndarray,
    flux_e: np.ndarray,
    sigma_px: float,
    width_px: int,
    height_px: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Expected electrons of stars, as (unique flat pixel index, electrons) inside the image.

    x_px, y_px: (N, K) positions of each of N stars at K equal sub-steps of the
    exposure (K = 1 for a still frame); each sub-step carries flux_e / K.
    Pixels outside the image are dropped, so stars near the edge appear partially.
    """
    x = np.asarray(x_px, dtype=np.float64)
    y = np.asarray(y_px, dtype=np.float64)
    if x.ndim == 1:
        x, y = x[:, None], y[:, None]
    flux = np.asarray(flux_e, dtype=np.float64)
    n_star, n_sub = x.shape
    if n_star == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0)
    reach = _STAMP_SIGMAS * sigma_px
    if n_sub > 1:
        # A long trail fills little of its bounding box: draw its sub-steps as
        # separate small stamps instead of one outer product over the box.
        box = (np.ptp(x, axis=1) + 2 * reach + 2) * (np.ptp(y, axis=1) + 2 * reach + 2)
        long_trail = box > n_sub * (2 * reach + 2) ** 2
        if long_trail.any():
            parts = [
                render_stamps(x[long_trail].reshape(-1), y[long_trail].reshape(-1),
                              np.repeat(flux[long_trail] / n_sub, n_sub), sigma_px, width_px, height_px)
            ]
            if (~long_trail).any():
                parts.append(render_stamps(x[~long_trail], y[~long_trail], flux[~long_trail], sigma_px, width_px, height_px))
            index = np.concatenate([p[0] for p in parts])
            value = np.concatenate([p[1] for p in parts])
            summed = np.bincount(index, weights=value, minlength=int(width_px) * int(height_px))
            unique = np.flatnonzero(summed)
            return unique, summed[unique]
    x0 = np.floor(x.min(axis=1) - reach).astype(np.int64)
    y0 = np.floor(y.min(axis=1) - reach).astype(np.int64)
    nx = (np.ceil(x.max(axis=1) + reach).astype(np.int64) - x0 + 1)
    ny = (np.ceil(y.max(axis=1) + reach).astype(np.int64) - y0 + 1)
    # Batch stars of similar stamp size together so padding to a common size stays cheap.
    cost = np.maximum(n_sub * (nx + ny), nx * ny)
    order = np.argsort(cost, kind="stable")
    index_parts: list[np.ndarray] = []
    value_parts: list[np.ndarray] = []
    start = 0
    while start < n_star:
        # cost is ascending along order, so the chunk's last star bounds its size.
        stop = min(n_star, start + max(1, _CHUNK_ELEMENTS // int(cost[order[start]])))
        while True:
            i = order[start:stop]
            sx, sy = int(nx[i].max()), int(ny[i].max())
            if len(i) == 1 or len(i) * max(n_sub * (sx + sy), sx * sy) <= _CHUNK_ELEMENTS:
                break
            stop = start + len(i) // 2
        wx = _axis_weights(x0[i].astype(np.float64), sx, x[i], sigma_px)  # (n, K, sx)
        wy = _axis_weights(y0[i].astype(np.float64), sy, y[i], sigma_px)  # (n, K, sy)
        wy *= (flux[i] / n_sub)[:, None, None]
        stamp = np.matmul(wy.transpose(0, 2, 1), wx)  # (n, sy, sx): sum over sub-steps of outer products
        rows = y0[i][:, None, None] + np.arange(sy)[None, :, None]
        cols = x0[i][:, None, None] + np.arange(sx)[None, None, :]
        inside = (rows >= 0) & (rows < height_px) & (cols >= 0) & (cols < width_px)
        index_parts.append((rows * width_px + cols)[inside])
        value_parts.append(stamp[inside])
        start = stop
    index = np.concatenate(index_parts)
    value = np.concatenate(value_parts)
    if len(index) == 0:
        return index, value
    # Overlapping stamps: sum per pixel so the caller can draw one Poisson per pixel
    # (a full-frame bincount is faster than sorting the indices).
    summed = np.bincount(index, weights=value, minlength=int(width_px) * int(height_px))
    unique = np.flatnonzero(summed)
    return unique, summed[unique]
