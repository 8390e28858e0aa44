"""Pinhole camera with OpenCV distortion (conventions: docs/conventions.md).

Pure math: no file or device I/O here except the small ``from_file`` parser,
which takes a path or a file object.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

import numpy as np

from starfusion.errors import InputError

# A row time above 1 ms (a 1000-row frame read over a second) is a unit mistake, not a camera.
MAX_LINE_TIME_S = 1e-3

@dataclass(frozen=True)
class CameraModel:
    """Intrinsics of a camera; pixel and camera-frame conventions per docs/conventions.md."""

    width_px: int
    height_px: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    # OpenCV (k1, k2, p1, p2, k3); all zero means an ideal pinhole.
    dist_coeffs: tuple[float, ...] = field(default=(0.0, 0.0, 0.0, 0.0, 0.0))
    # Rolling shutter: time between successive rows' exposures (0 = global shutter) and the
    # direction rows are read in: +1 row 0 first (later rows are exposed later), -1 the last row first.
    line_time_s: float = 0.0
    readout_direction: int = 1

    def __post_init__(self) -> None:
        if int(self.width_px) <= 0 or int(self.height_px) <= 0:
            raise InputError(f"camera size {self.width_px}x{self.height_px} px: pass positive width and height")
        for name in ("fx_px", "fy_px", "cx_px", "cy_px"):
            v = float(getattr(self, name))
            if not np.isfinite(v):
                raise InputError(f"camera {name}={v}: pass a finite number of pixels")
        if self.fx_px <= 0 or self.fy_px <= 0:
            raise InputError(f"focal length fx={self.fx_px}, fy={self.fy_px} px: pass positive pixels")
        d = tuple(float(c) for c in self.dist_coeffs)
        if len(d) not in (4, 5) or not all(np.isfinite(d)):
            raise InputError(f"distortion {self.dist_coeffs}: pass 4 or 5 finite OpenCV coefficients (k1, k2, p1, p2[, k3])")
        object.__setattr__(self, "dist_coeffs", d + (0.0,) * (5 - len(d)) if len(d) == 4 else d)
        lt = float(self.line_time_s)
        if not (math.isfinite(lt) and 0.0 <= lt <= MAX_LINE_TIME_S):
            raise InputError(f"line_time_s={self.line_time_s}: pass the rolling shutter's row time in seconds "
                             f"(0 for a global shutter, at most {MAX_LINE_TIME_S * 1e3:g} ms)")
        if self.readout_direction not in (1, -1):
            raise InputError(f"readout_direction={self.readout_direction!r}: pass 1 (row 0 read first) or -1 (last row first)")
        object.__setattr__(self, "line_time_s", lt)
        object.__setattr__(self, "readout_direction", int(self.readout_direction))

    @classmethod
    def from_focal(
        cls,
        width_px: int,
        height_px: int,
        focal_px: float,
        cx_px: float | None = None,
        cy_px: float | None = None,
        dist_coeffs: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0),
        line_time_s: float = 0.0,
        readout_direction: int = 1,
    ) -> "CameraModel":
        """Square pixels; principal point defaults to the image centre ((W-1)/2, (H-1)/2)."""
        return cls(
            width_px=int(width_px),
            height_px=int(height_px),
            fx_px=float(focal_px),
            fy_px=float(focal_px),
            cx_px=(width_px - 1) / 2.0 if cx_px is None else float(cx_px),
            cy_px=(height_px - 1) / 2.0 if cy_px is None else float(cy_px),
            dist_coeffs=tuple(dist_coeffs),
            line_time_s=float(line_time_s),
            readout_direction=int(readout_direction),
        )

    @classmethod
    def from_file(cls, source: str | Path | IO[str]) -> "CameraModel":
        """Read a JSON camera file: width_px, height_px, fx_px, fy_px, cx_px, cy_px, dist_coeffs[,
        line_time_s, readout_direction] (absent: a global shutter)."""
        try:
            if hasattr(source, "read"):
                data = json.load(source)  # type: ignore[arg-type]
            else:
                data = json.loads(Path(source).read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise InputError(f"camera file {source}: cannot read it as JSON ({exc})") from exc
        keys = {"width_px", "height_px", "fx_px", "fy_px", "cx_px", "cy_px"}
        missing = keys - set(data)
        if missing:
            raise InputError(f"camera file {source}: missing {sorted(missing)}; see docs/conventions.md")
        return cls(**{k: data[k] for k in keys}, dist_coeffs=tuple(data.get("dist_coeffs", (0.0,) * 5)),
                   line_time_s=data.get("line_time_s", 0.0), readout_direction=data.get("readout_direction", 1))

    def to_dict(self) -> dict:
        return {
            "width_px": self.width_px,
            "height_px": self.height_px,
            "fx_px": self.fx_px,
            "fy_px": self.fy_px,
            "cx_px": self.cx_px,
            "cy_px": self.cy_px,
            "dist_coeffs": list(self.dist_coeffs),
            "line_time_s": self.line_time_s,
            "readout_direction": self.readout_direction,
        }

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0.0, 0.0, 1.0]])

    @property
    def readout_time_s(self) -> float:
        """First row to last: how much later the last-read row is exposed than the first."""
        return self.line_time_s * (self.height_px - 1)

    def row_time_offset_s(self, y_px, line_time_s: float | None = None) -> np.ndarray:
        """When row ``y_px`` is exposed relative to the frame's stamp (the centre row's mid-exposure,
        docs/conventions.md); zeros for a global shutter. line_time_s replaces the camera's (a trial
        value in ``calibrate``, unchecked)."""
        y = np.asarray(y_px, dtype=np.float64)
        lt = self.line_time_s if line_time_s is None else float(line_time_s)
        return self.readout_direction * lt * (y - 0.5 * (self.height_px - 1))

    @property
    def has_distortion(self) -> bool:
        return any(c != 0.0 for c in self.dist_coeffs)

    @property
    def fov_diagonal_deg(self) -> float:
        half_diag = 0.5 * np.hypot(self.width_px, self.height_px)
        return float(np.degrees(2.0 * np.arctan(half_diag / self.fx_px)))

    @property
    def fov_horizontal_deg(self) -> float:
        return float(np.degrees(2.0 * np.arctan(0.5 * self.width_px / self.fx_px)))

    def pixels_to_rays_cam(self, xy_px: np.ndarray) -> np.ndarray:
        """(N, 2) pixel (x=col, y=row) -> (N, 3) unit rays in the camera frame (undistorted)."""
        import cv2

        xy = np.asarray(xy_px, dtype=np.float64).reshape(-1, 1, 2)
        if self.has_distortion:
            norm = cv2.undistortPoints(xy, self.K, np.asarray(self.dist_coeffs)).reshape(-1, 2)
        else:
            norm = np.column_stack(
                ((xy[:, 0, 0] - self.cx_px) / self.fx_px, (xy[:, 0, 1] - self.cy_px) / self.fy_px)
            )
        rays = np.column_stack((norm, np.ones(len(norm))))
        return rays / np.linalg.norm(rays, axis=1, keepdims=True)

    def rays_cam_to_pixels(self, rays_cam: np.ndarray) -> np.ndarray:
        """(N, 3) camera-frame directions (z > 0) -> (N, 2) pixels (x=col, y=row), distortion applied."""
        r = np.asarray(rays_cam, dtype=np.float64).reshape(-1, 3)
        xn = r[:, 0] / r[:, 2]
        yn = r[:, 1] / r[:, 2]
        if self.has_distortion:
            k1, k2, p1, p2, k3 = self.dist_coeffs[:5]
            r2 = xn * xn + yn * yn
            radial = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
            xd = xn * radial + 2 * p1 * xn * yn + p2 * (r2 + 2 * xn * xn)
            yd = yn * radial + p1 * (r2 + 2 * yn * yn) + 2 * p2 * xn * yn
            xn, yn = xd, yd
        return np.column_stack((self.fx_px * xn + self.cx_px, self.fy_px * yn + self.cy_px))
