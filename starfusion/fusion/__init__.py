"""Fusion of star fixes and IMU on a GTSAM factor graph (Earth-fixed frame)."""

from starfusion.fusion.estimator import (  # noqa: F401
    FrameObservation,
    FusionConfig,
    FusionResult,
    FusionWarning,
    ImuNoise,
    KnownState,
    StarInertialEstimator,
    Trajectory,
    run_fusion,
)

__all__ = ["FrameObservation", "FusionConfig", "FusionResult", "FusionWarning", "ImuNoise", "KnownState",
           "StarInertialEstimator", "Trajectory", "run_fusion"]
