"""SO(3) maps for the fusion's measurement models (temporary: GTSAM's, while the refactor is checked bit for bit)."""

from __future__ import annotations

import gtsam
import numpy as np


def so3_exp(rotvec) -> np.ndarray:
    return gtsam.Rot3.Expmap(np.asarray(rotvec, dtype=np.float64)).matrix()


def so3_log(rot) -> np.ndarray:
    return np.asarray(gtsam.Rot3.Logmap(gtsam.Rot3(np.asarray(rot, dtype=np.float64))))
