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
from starfusion.strapdown import matrix_from_quat_wxyz, so3_exp, so3_log

ARCSEC = np.pi / 180 / 3600


@dataclass(frozen=True)
class RateBin:
    """Frames whose body rate is below ``max_rate_deg_s`` (and above the previous bin's): the share
    solved and the attitude noise of those solved (1-sigma, camera axes x, y, boresight z)."""

    max_rate_deg_s: float
    solved_fraction: float
    sigma_cam_arcsec: tuple[float, float, float]


@dataclass(frozen=True)
class PlateModel:
    """Noise and refusal of a solved frame (1-sigma, camera axes x, y, boresight z).

    Without ``rate_bins``: every frame up to ``max_rate_deg_s`` (the gyro's mean rate) solved with
    ``sigma_cam_arcsec`` (still frames' noise). With them (measured on rendered frames in turns): each
    frame solved with the probability and noise of its true body rate's bin, refused above the last.
    """

    sigma_cam_arcsec: tuple[float, float, float] = (0.25, 0.25, 1.6)
    max_rate_deg_s: float = 3.0
    exposure_s: float = 0.5
    rate_bins: tuple[RateBin, ...] = ()
    name: str = "still frames up to 3 deg/s"

    def at_rate(self, rate_deg_s: float) -> tuple[float, tuple[float, float, float]]:
        """(probability the frame is solved, its noise sigmas) at a body rate."""
        if not self.rate_bins:
            return float(rate_deg_s <= self.max_rate_deg_s), self.sigma_cam_arcsec
        for b in self.rate_bins:
            if rate_deg_s < b.max_rate_deg_s:
                return b.solved_fraction, b.sigma_cam_arcsec
        return 0.0, self.rate_bins[-1].sigma_cam_arcsec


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
    t_arr = np.asarray(frame_t_ns, np.int64)
    if model.rate_bins:
        # the true body rate over the exposure (what smears the frame; a consumer gyro's 0.5 deg/s bias
        # would put every frame in a turning bin)
        half = int(model.exposure_s * 5e8)
        R0 = _slerp_R(t_arr - half, truth.t_ns, truth.ecef_quat_wxyz_body)
        R1 = _slerp_R(t_arr + half, truth.t_ns, truth.ecef_quat_wxyz_body)
        true_rates = np.degrees(np.linalg.norm(so3_log(np.einsum("nji,njk->nik", R0, R1)), axis=-1)) / model.exposure_s
    out: list[FrameObservation | None] = []
    for k, (t, Rb) in enumerate(zip(frame_t_ns, R_b)):
        if model.rate_bins:
            rate = float(true_rates[k])
        else:  # the still model as it always was: the gyro's mean
            lo = np.searchsorted(imu.t_ns, t - int(model.exposure_s * 5e8))
            hi = np.searchsorted(imu.t_ns, t + int(model.exposure_s * 5e8))
            rate = np.degrees(np.linalg.norm(imu.gyro_body_rad_s[lo:hi].mean(axis=0))) if hi > lo else 0.0
        p_solved, sigmas = model.at_rate(float(rate))
        sig = np.asarray(sigmas) * ARCSEC
        noise = rng.standard_normal(3) * sig
        # a measured model draws whether the frame is solved (the still model's draws stay as they were)
        solved = p_solved > 0.0 and (not model.rate_bins or rng.uniform() < p_solved)
        if not solved or clouded(int(t)):
            out.append(None)
            continue
        out.append(FrameObservation(int(t), Rb @ body_R_cam @ so3_exp(noise), np.diag(sig**2), model.exposure_s, 100))
    return out


# Measured on rendered frames (ZWO ASI178MM + 16 mm, 2x2 binned, 0.5 s, rolling shutter 16 ms) of a
# fixed-wing flight in gusts with standard-rate and steeper turns: `tools/bench_shutter.py --flight-only
# --flight-log LOG` on `starfusion simulate --profile fixed_wing --duration-s 200 --imu-grade tactical
# --binning 2 --seed 9107 --lat-deg 47.3 --lon-deg 8.5 --start 2026-01-20T22:00:00Z --turbulence-m-s2 0.01`
# (attitude error of the solved frames against the truth, per camera axis; docs/benchmarks.md). The share
# solved above 5 deg/s is from the random-axis frames of tools/bench_shutter.py and tools/bench_smear.py
# (10 of 12 and 16 of 20 at 5-10 deg/s, 4 of 20 at 10-20), the flight having only 4 frames there; the
# noise above 10 deg/s is taken as the 5-10 bin's. Bins of fewer than 10 frames are marked.
TURNS_TRAILS_BINNED = PlateModel(
    rate_bins=(
        RateBin(0.5, 1.0, (0.64, 0.69, 1.10)),    # 134 frames
        RateBin(3.0, 1.0, (3.8, 1.7, 8.1)),       # 8 frames
        RateBin(5.0, 1.0, (2.64, 4.23, 5.20)),    # 50 frames
        RateBin(10.0, 0.8, (2.4, 5.9, 13.3)),     # 4 frames (noise)
        RateBin(20.0, 0.2, (2.4, 5.9, 13.3)),     # 4 frames (noise)
    ),
    name="turns, trails solved (2x2 binned, measured)",
)
# The same flight's frames with the point-source detector (before trails were solved): 133 of 134 below
# 0.5 deg/s, none of the 66 above (nor 1 of 40 at 0.5-2 deg/s in tools/bench_smear.py).
TURNS_POINT_SOURCES_BINNED = PlateModel(
    rate_bins=(
        RateBin(0.5, 0.993, (1.06, 2.43, 3.77)),  # 134 frames
        RateBin(90.0, 0.0, (1.06, 2.43, 3.77)),   # 66 frames, none solved
    ),
    name="turns, point sources only (2x2 binned, measured)",
)
