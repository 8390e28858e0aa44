"""What goes into the fusion and what comes out (typed records, built by keyword).

Frames and rotations as in docs/conventions.md: ``a_R_b`` maps b-frame vectors
into a; ECEF is ITRS; times are int ns of POSIX UTC.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable, Sequence

import numpy as np

if TYPE_CHECKING:
    from starfusion.fusion.calibration import Calibration
    from starfusion.fusion.gyro_calibration import GyroScaleEstimate
    from starfusion.fusion.variance import VarianceComponent


class FusionWarning(UserWarning):
    """Something in the data the estimator worked around (gap, bad sample, rejected fix)."""


@dataclass(frozen=True)
class FrameObservation:
    """One solved frame: Earth-fixed camera attitude at the mid-exposure stamp.

    ecef_R_cam: ITRS <- camera (``ZenithFix.ecef_R_cam``). attitude_cov_cam_rad2:
    3x3 covariance of small rotations on the camera side (right-multiplied).
    """

    t_ns: int
    ecef_R_cam: np.ndarray
    attitude_cov_cam_rad2: np.ndarray
    exposure_s: float = 0.5
    stars_matched: int = 0


# observe(i, up_cam_guess) -> the solved frame i, or None (refused); see ``run_fusion``
FrameSource = Callable[[int, "np.ndarray | None"], "FrameObservation | None"]


@dataclass(frozen=True)
class KnownState:
    """Position and velocity known at the start (ECEF), e.g. the last GNSS solution before it was lost."""

    position_ecef_m: np.ndarray
    velocity_ecef_m_s: np.ndarray
    position_sigma_m: float = 10.0
    velocity_sigma_m_s: float = 0.5


@dataclass(frozen=True, kw_only=True)
class KeyframeState:
    """The estimate at one keyframe, as written out (and, online, as the estimator goes on from it).

    cov_position_ecef_m2: marginal of the position. cov_pose_ecef: the 6x6 marginal of
    position (m) and attitude (rad, small rotations about the ECEF axes), position first
    (``pose_cov_ecef`` from GTSAM's Pose3 marginal). mount_R_cam: the mount misalignment
    (camera side); baro_offset_m: the barometer's height offset; bias_mean: the turn-on
    bias (Gauss-Markov model; zeros otherwise), accelerometer then gyro.
    """

    t_ns: int
    position_ecef_m: np.ndarray
    velocity_ecef_m_s: np.ndarray
    ecef_R_body: np.ndarray
    accel_bias_m_s2: np.ndarray
    gyro_bias_rad_s: np.ndarray
    cov_position_ecef_m2: np.ndarray
    frame_used: bool
    mount_R_cam: np.ndarray = field(default_factory=lambda: np.eye(3))
    baro_offset_m: float = 0.0
    bias_mean: np.ndarray = field(default_factory=lambda: np.zeros(6))
    cov_pose_ecef: np.ndarray | None = None


def pose_cov_ecef(ecef_R_body: np.ndarray, pose3_cov: np.ndarray) -> np.ndarray:
    """GTSAM's Pose3 marginal (rotation then translation, body axes) -> position then attitude in ECEF axes.

    Pose3's retraction perturbs both in the body frame (R Exp(dtheta), p + R dt), so both rotate by R.
    """
    T = np.kron(np.eye(2), ecef_R_body)
    c = T @ np.asarray(pose3_cov, dtype=np.float64) @ T.T
    order = [3, 4, 5, 0, 1, 2]
    out = c[np.ix_(order, order)]
    return 0.5 * (out + out.T)


@dataclass(frozen=True)
class Trajectory:
    """Estimated states, one row per keyframe (ECEF). cov_position_ecef_m2: (N, 3, 3) marginal."""

    estimator: str
    t_ns: np.ndarray
    position_ecef_m: np.ndarray
    velocity_ecef_m_s: np.ndarray
    ecef_R_body: np.ndarray
    accel_bias_m_s2: np.ndarray
    gyro_bias_rad_s: np.ndarray
    cov_position_ecef_m2: np.ndarray
    frame_used: np.ndarray  # bool: a solved frame at this keyframe
    cov_pose_ecef: np.ndarray | None = None  # (N, 6, 6) position and attitude (KeyframeState), when every state has it

    def __len__(self) -> int:
        return len(self.t_ns)

    @classmethod
    def from_states(cls, estimator: str, states: Sequence[KeyframeState]) -> "Trajectory":
        if not states:
            z = np.zeros((0, 3))
            return cls(estimator, np.zeros(0, np.int64), z, z, np.zeros((0, 3, 3)), z, z, np.zeros((0, 3, 3)),
                       np.zeros(0, bool))
        return cls(
            estimator,
            np.asarray([s.t_ns for s in states], dtype=np.int64),
            np.asarray([s.position_ecef_m for s in states]),
            np.asarray([s.velocity_ecef_m_s for s in states]),
            np.asarray([s.ecef_R_body for s in states]),
            np.asarray([s.accel_bias_m_s2 for s in states]),
            np.asarray([s.gyro_bias_rad_s for s in states]),
            np.asarray([s.cov_position_ecef_m2 for s in states]),
            np.asarray([s.frame_used for s in states], dtype=bool),
            np.asarray([s.cov_pose_ecef for s in states]) if all(s.cov_pose_ecef is not None for s in states) else None,
        )


@dataclass(frozen=True, kw_only=True)
class TrailBias:
    """What one star-trail factor said: the gyro bias (rad/s, body) and its 3x3 covariance at t_ns."""

    t_ns: int
    gyro_bias_rad_s: np.ndarray
    cov_rad2_s2: np.ndarray

    def __iter__(self):  # (t_ns, bias, cov), as before
        return iter((self.t_ns, self.gyro_bias_rad_s, self.cov_rad2_s2))


@dataclass(frozen=True, kw_only=True)
class FusionResult:
    """One run: the online (and smoothed) trajectory, calibration estimates and what was used or refused."""

    online: Trajectory | None
    smoothed: Trajectory | None
    mount_misalignment_rad: np.ndarray
    baro_offset_m: float
    warnings: tuple[str, ...]
    timing_s: dict[str, float] = field(default_factory=dict)
    frames_used: int = 0
    fixes_rejected: int = 0
    attitudes_rejected: int = 0
    flows_used: int = 0
    transport_factors: int = 0
    # each trail factor's gyro bias: to check it against the truth
    trail_biases: tuple[TrailBias, ...] = ()
    online_relinearisations: int = 0
    gyro_scale: "GyroScaleEstimate | None" = None
    # the unmodelled vehicle acceleration estimated from the fixes' residuals (None: not estimated)
    vehicle_accel_online: "VarianceComponent | None" = None
    vehicle_accel_smoothed: "VarianceComponent | None" = None
    # what the smoothed flight carries to the next one of its airframe (None: not smoothed)
    calibration: "Calibration | None" = None

    @property
    def trails_used(self) -> int:
        return len(self.trail_biases)

    @property
    def vehicle_accel(self) -> dict[str, "VarianceComponent"]:
        """The vehicle-acceleration estimates made, by estimator ("online", "smoothed")."""
        pairs = (("online", self.vehicle_accel_online), ("smoothed", self.vehicle_accel_smoothed))
        return {name: va for name, va in pairs if va is not None}


__all__ = ["FrameObservation", "FrameSource", "FusionResult", "FusionWarning", "KeyframeState", "KnownState",
           "TrailBias", "Trajectory"]
