"""Plate solutions modelled from simulator truth (benchmarks of long flights only).

Rendering and solving full frames runs at ~2x real time here, too slow for
hour-long benchmark flights. This model replaces the frames by what solving
them gives: the true Earth-fixed camera attitude (truth body attitude x the
true mount) rotated by Gaussian noise with the per-axis sigmas measured on
rendered frames, and refused where the solver refuses (body rate above the
measured limit; overcast windows). ``tools/bench_fusion.py`` measures the
model against rendered frames of the same flight and prints both.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from starfusion.fusion.types import FrameObservation
from starfusion.strapdown import matrix_from_quat_wxyz, so3_exp

ARCSEC = np.pi / 180 / 3600


@dataclass(frozen=True)
class PlateModel:
    """Noise and refusal of a solved frame (1-sigma, camera axes x, y, boresight z)."""

    sigma_cam_arcsec: tuple[float, float, float] = (0.25, 0.25, 1.6)
    max_rate_deg_s: float = 3.0
    exposure_s: float = 0.5


def _slerp_R(t_ns: np.ndarray, truth_t_ns: np.ndarray, quats_wxyz: np.ndarray) -> np.ndarray:
    i = np.clip(np.searchsorted(truth_t_ns, t_ns), 1, len(truth_t_ns) - 1)
    w = (t_ns - truth_t_ns[i - 1]) / (truth_t_ns[i] - truth_t_ns[i - 1])
    q0, q1 = quats_wxyz[i - 1], quats_wxyz[i]
    q1 = np.where((np.sum(q0 * q1, axis=1) < 0)[:, None], -q1, q1)
    q = q0 * (1 - w)[:, None] + q1 * w[:, None]  # nlerp: truth at >= 10 Hz, error << 0.01"
    return matrix_from_quat_wxyz(q / np.linalg.norm(q, axis=1, keepdims=True))


def modelled_observations(log, frame_t_ns: np.ndarray, rng: np.random.Generator, model: PlateModel = PlateModel(),
                          clouded=lambda t_ns: False) -> list[FrameObservation | None]:
    truth = log.truth
    body_R_cam = np.asarray(truth.metadata["body_R_cam"], dtype=np.float64)
    R_b = _slerp_R(np.asarray(frame_t_ns, np.int64), truth.t_ns, truth.ecef_quat_wxyz_body)
    imu = log.imu
    sig = np.asarray(model.sigma_cam_arcsec) * ARCSEC
    cov = np.diag(sig**2)
    out: list[FrameObservation | None] = []
    for t, Rb in zip(frame_t_ns, R_b):
        lo = np.searchsorted(imu.t_ns, t - int(model.exposure_s * 5e8))
        hi = np.searchsorted(imu.t_ns, t + int(model.exposure_s * 5e8))
        rate = np.degrees(np.linalg.norm(imu.gyro_body_rad_s[lo:hi].mean(axis=0))) if hi > lo else 0.0
        noise = rng.standard_normal(3) * sig
        if rate > model.max_rate_deg_s or clouded(int(t)):
            out.append(None)
            continue
        out.append(FrameObservation(int(t), Rb @ body_R_cam @ so3_exp(noise), cov, model.exposure_s, 100))
    return out
