"""Barometric height with an unknown, slowly drifting offset (the weather's): it holds the vertical channel,
which stars and IMU alone cannot."""

from __future__ import annotations

import math

import gtsam
import numpy as np

from starfusion import earth


def baro_height(pose_key: int, offset_key: int, height_m: float, sigma_m: float) -> gtsam.CustomFactor:
    """Residual h(p) - (h_baro - offset): geodetic height of the pose against the baro height."""
    noise = gtsam.noiseModel.Isotropic.Sigma(1, sigma_m)

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list[np.ndarray] | None) -> np.ndarray:
        pose = values.atPose3(this.keys()[0])
        R, p = pose.rotation().matrix(), np.asarray(pose.translation())
        b = float(values.atVector(this.keys()[1])[0])
        lat, lon, h = earth.geodetic_from_ecef(p)
        if H is not None:
            la, lo = math.radians(float(lat)), math.radians(float(lon))
            up = np.array([math.cos(la) * math.cos(lo), math.cos(la) * math.sin(lo), math.sin(la)])
            H[0] = np.hstack((np.zeros(3), up @ R))[None, :]
            H[1] = np.ones((1, 1))
        return np.array([float(h) - (height_m - b)])

    return gtsam.CustomFactor(noise, [pose_key, offset_key], error)


__all__ = ["baro_height"]
