"""Slow random walks of the calibration states: the camera mount M and the barometer offset Z.

Per-keyframe random walks (a mount that flexes a little, weather that
drifts), not single global variables: a variable tied to every keyframe makes
each iSAM2 update O(n), a chain keeps it O(1).
"""

from __future__ import annotations

import math

import gtsam
import numpy as np
from gtsam.symbol_shorthand import M, Z


def mount_walk(k: int, dt_s: float, arcsec_rt_s: float) -> gtsam.BetweenFactorRot3:
    return gtsam.BetweenFactorRot3(M(k - 1), M(k), gtsam.Rot3(), gtsam.noiseModel.Isotropic.Sigma(
        3, math.radians(arcsec_rt_s / 3600.0) * math.sqrt(dt_s)))


def baro_offset_walk(k: int, dt_s: float, m_rt_s: float) -> gtsam.BetweenFactorVector:
    return gtsam.BetweenFactorVector(Z(k - 1), Z(k), np.zeros(1), gtsam.noiseModel.Isotropic.Sigma(
        1, m_rt_s * math.sqrt(dt_s)))


__all__ = ["baro_offset_walk", "mount_walk"]
