"""Line features in a frame (satellite and aircraft streaks, meteors): found among the star candidates.

A bright streak crossing the frame breaks into dozens of local maxima of the
matched-filtered image, brighter than most stars; left in, they fill the
brightest-first star list and no star pattern matches. They are found and
dropped before the stars are measured (``starfusion.detect``):

1. Proposals: a Hough transform (OpenCV ``HoughLines``) of the brightest
   candidates that have three others within about ``CLUSTER_CELL_PX`` (a streak's
   fragments are a few pixels apart; stars are isolated, so a frame without
   streaks ends the search here), drawn into an image ``DOWNSAMPLE`` times
   smaller. A streak's fragments line up on ``MIN_CELL_FRACTION`` or more of
   the cells it crosses (at least ``MIN_VOTES``).
2. Refinement: a straight-line fit (principal axis) through every candidate
   near the proposal, twice with a tightening band.
3. Verification on the full-resolution filtered image: samples every pixel
   along the line (the best of the three nearest across it) must lie above
   the detection threshold on ``MIN_COVERAGE`` of a run at least
   ``min_length_px`` long, with no gap longer than ``MAX_GAP_PX``. Stars that
   happen to line up are separate blobs, not a continuous ridge, so the
   proposal is dropped.
4. Candidates within the streak's half-width (PSF and its measured spread)
   of a verified run are removed; the rest of the frame is untouched.

Star trails of a turning camera are ridges too; ``min_length_px`` (default a
tenth of the image diagonal: 6 deg/s for the ASI178MM + 16 mm in 0.5 s) keeps
them out of reach.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

DOWNSAMPLE = 4
MIN_VOTES = 8
MIN_CELL_FRACTION = 0.3
MAX_PROPOSALS = 8
MAX_ROUNDS = 6
CLUSTER_CELL_PX = 8
MIN_COVERAGE = 0.6
MAX_GAP_PX = 12.0
MIN_LENGTH_FRACTION_OF_DIAGONAL = 0.1
# How many of the brightest candidates the proposals are drawn from.
PROPOSAL_CANDIDATES = 5000


@dataclass(frozen=True)
class Streak:
    """A verified line feature: from (x0, y0) to (x1, y1) px, half-width px (docs/conventions.md pixels)."""

    x0_px: float
    y0_px: float
    x1_px: float
    y1_px: float
    half_width_px: float

    @property
    def length_px(self) -> float:
        return math.hypot(self.x1_px - self.x0_px, self.y1_px - self.y0_px)


def default_min_length_px(width_px: int, height_px: int) -> float:
    return MIN_LENGTH_FRACTION_OF_DIAGONAL * math.hypot(width_px, height_px)


def find_streaks(x_px: np.ndarray, y_px: np.ndarray, peak: np.ndarray, filtered: np.ndarray, threshold: np.ndarray, *,
                 psf_sigma_px: float, min_length_px: float | None = None) -> tuple[list[Streak], np.ndarray]:
    """Streaks among candidate peaks -> (streaks, boolean mask of the candidates on them).

    x_px, y_px: integer candidate positions; peak: their filtered height (for
    ranking). filtered, threshold: (H, W) matched-filtered image and the
    detection threshold (a pixel above it is significant). psf_sigma_px: the
    matched filter's sigma.
    """
    import cv2

    height, width = filtered.shape
    on = np.zeros(len(x_px), bool)
    if min_length_px is None:
        min_length_px = default_min_length_px(width, height)
    if len(x_px) < MIN_VOTES:
        return [], on
    x = np.asarray(x_px, np.float64)
    y = np.asarray(y_px, np.float64)
    rank = np.argsort(-np.asarray(peak), kind="stable")
    clustered = _clustered(x, y, rank[:PROPOSAL_CANDIDATES], width, height)
    f = DOWNSAMPLE
    small = np.zeros((height // f + 1, width // f + 1), np.uint8)
    streaks: list[Streak] = []
    for _ in range(MAX_ROUNDS):  # each round proposes from the clustered candidates not yet on a streak
        top = clustered[~on[clustered] & ~_near(x[clustered], y[clustered], streaks, 2.0)]
        if len(top) < MIN_VOTES:
            break
        small[:] = 0
        small[(y[top] // f).astype(np.intp), (x[top] // f).astype(np.intp)] = 255
        # a streak of min_length_px puts a fragment in most cells it crosses; chance alignments far fewer
        lines = cv2.HoughLines(small, 1, math.pi / 360, max(MIN_VOTES, int(MIN_CELL_FRACTION * min_length_px / f)))
        if lines is None:
            break
        new = _verified_streaks(lines.reshape(-1, 2)[:MAX_PROPOSALS], x, y, on, filtered, threshold, psf_sigma_px,
                                min_length_px, streaks)
        if not new:
            break
        streaks += new
    return streaks, on


def _verified_streaks(proposals, x, y, on, filtered, threshold, psf_sigma_px, min_length_px,
                      found: list[Streak]) -> list[Streak]:
    """The proposals (rho, theta in the downsampled image) that are streaks; marks their candidates in ``on``."""
    f = DOWNSAMPLE
    chance_per_px2 = len(x) / float(filtered.size)  # candidates per pixel: what chance puts near a line
    streaks: list[Streak] = []
    for rho, theta in proposals:
        # the proposal in full-resolution pixels: points p with p . n = rho, cell centres at f * (i + 0.5)
        n = np.array([math.cos(theta), math.sin(theta)])
        c = np.full(2, (f - 1) / 2.0) + n * (rho * f)
        u = np.array([-n[1], n[0]])
        near = ~on & (np.abs((x - c[0]) * n[0] + (y - c[1]) * n[1]) <= 1.5 * f)
        for band in (1.5 * f, 3.0):
            if np.count_nonzero(near) < MIN_VOTES:
                break
            c, u, n = _principal_line(x[near], y[near])
            near = ~on & (np.abs((x - c[0]) * n[0] + (y - c[1]) * n[1]) <= band)
        if np.count_nonzero(near) < MIN_VOTES:
            continue
        # Worth sampling only if some stretch of min_length_px holds far more candidates than chance puts
        # in the band (a streak has one every few pixels).
        along = np.sort((x[near] - c[0]) * u[0] + (y[near] - c[1]) * u[1])
        in_window = np.searchsorted(along, along + min_length_px, side="right") - np.arange(len(along))
        if in_window.max() < max(MIN_VOTES, 4.0 * chance_per_px2 * 6.0 * min_length_px + 4.0):
            continue
        offsets = (x[near] - c[0]) * n[0] + (y[near] - c[1]) * n[1]
        half = 3.0 * psf_sigma_px + 2.0 + 3.0 * float(np.std(offsets))
        for s0, s1 in _verified_runs(filtered, threshold, c, u, n, min_length_px, found + streaks):
            p0, p1 = c + s0 * u, c + s1 * u
            streaks.append(Streak(float(p0[0]), float(p0[1]), float(p1[0]), float(p1[1]), half))
            along = (x - c[0]) * u[0] + (y - c[1]) * u[1]
            across = np.abs((x - c[0]) * n[0] + (y - c[1]) * n[1])
            on |= (across <= half) & (along >= s0 - half) & (along <= s1 + half)
    return streaks


def _near(x: np.ndarray, y: np.ndarray, streaks: list[Streak], widths: float) -> np.ndarray:
    """Points within ``widths`` half-widths of any of the streaks (segments)."""
    near = np.zeros(len(x), bool)
    for st in streaks:
        a = np.array([st.x0_px, st.y0_px])
        d = np.array([st.x1_px, st.y1_px]) - a
        t = np.clip(((x - a[0]) * d[0] + (y - a[1]) * d[1]) / max(float(d @ d), 1e-9), 0.0, 1.0)
        near |= np.hypot(x - a[0] - t * d[0], y - a[1] - t * d[1]) <= widths * st.half_width_px
    return near


def _clustered(x: np.ndarray, y: np.ndarray, idx: np.ndarray, width: int, height: int) -> np.ndarray:
    """The candidates of ``idx`` with at least three others in the 3x3 cells of ``CLUSTER_CELL_PX`` around them.

    A streak's fragments sit a few pixels apart along it; stars are isolated,
    so on a frame without streaks this leaves few or none and the search ends
    at once. Counted on a grid (one pass, no neighbour search).
    """
    import cv2

    c = CLUSTER_CELL_PX
    nx, ny = width // c + 1, height // c + 1
    cx, cy = (x[idx] // c).astype(np.intp), (y[idx] // c).astype(np.intp)
    counts = np.bincount(cy * nx + cx, minlength=nx * ny).reshape(ny, nx).astype(np.float32)
    around = cv2.boxFilter(counts, -1, (3, 3), normalize=False, borderType=cv2.BORDER_CONSTANT)
    return idx[around[cy, cx] >= 4]  # itself and three more: two fragments on either side


def _principal_line(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centre, direction and normal of the least-squares line through points (principal axis)."""
    c = np.array([x.mean(), y.mean()])
    d = np.column_stack((x - c[0], y - c[1]))
    _, vecs = np.linalg.eigh(d.T @ d)
    u = vecs[:, 1]
    return c, u, np.array([-u[1], u[0]])


def _verified_runs(filtered: np.ndarray, threshold: np.ndarray, c: np.ndarray, u: np.ndarray, n: np.ndarray,
                   min_length_px: float, found: list[Streak]) -> list[tuple[float, float]]:
    """Stretches along the line c + s u where the filtered image is a continuous significant ridge.

    found: streaks already verified (their samples are left out, see below).
    """
    height, width = filtered.shape
    reach = math.hypot(width, height)
    s = np.arange(-reach, reach, 1.0)
    px = c[0] + s * u[0]
    py = c[1] + s * u[1]
    inside = (px >= 1) & (px <= width - 2) & (py >= 1) & (py <= height - 2)
    s, px, py = s[inside], px[inside], py[inside]
    if len(s) < 2:
        return []
    # Samples on a streak already found neither count nor break a run: a crossing is bridged, and a
    # line at a shallow angle to a found streak gets no length from riding along its ridge.
    keep = ~_near(px, py, found, 1.0)
    s, px, py = s[keep], px[keep], py[keep]
    if len(s) < 2:
        return []
    own = np.arange(len(s), dtype=np.float64)  # length along the line off found streaks, 1 px a sample
    hit = np.zeros(len(s), bool)
    for k in (-1.0, 0.0, 1.0):  # the line is known to a pixel: the best of three across it
        xi = np.rint(px + k * n[0]).astype(np.intp)
        yi = np.rint(py + k * n[1]).astype(np.intp)
        hit |= filtered[yi, xi] > threshold[yi, xi]
    idx = np.flatnonzero(hit)
    if len(idx) == 0:
        return []
    runs = []
    breaks = np.flatnonzero(np.diff(own[idx]) > MAX_GAP_PX)
    for a, b in zip(np.r_[0, breaks + 1], np.r_[breaks, len(idx) - 1]):
        length = own[idx[b]] - own[idx[a]]
        covered = (b - a + 1) / max(length + 1.0, 1.0)
        if length >= min_length_px and covered >= MIN_COVERAGE:
            runs.append((float(s[idx[a]]), float(s[idx[b]])))
    return runs


__all__ = ["Streak", "default_min_length_px", "find_streaks"]
