"""Fusion of star fixes and IMU on a GTSAM factor graph in the Earth-fixed frame (docs/fusion.md).

    from starfusion.fusion import FusionConfig, fuse_flight_log
    result, fixes = fuse_flight_log(read_flight_log("flight.mcap"), FusionConfig(imu_grade="tactical"))
    result.smoothed.position_ecef_m, result.online.cov_position_ecef_m2

Data flow, one module each: ``measurements`` (what a frame says, pure numpy)
-> ``factors`` (one file per factor kind) -> ``graph`` (keyframes and their
factors) -> ``online`` (iSAM2 or fixed-lag behind ``backends``) and ``batch``
(the smoother) -> ``pipeline.run_fusion``; ``flightlog_fusion`` reads a flight
log and writes the trajectory. Settings: ``config``; records: ``types``.
The names below are imported on first use (GTSAM loads with the estimator, not
with the configuration).
"""

from importlib import import_module

_HOMES = {
    "Ablations": "config", "FusionConfig": "config", "ImuNoise": "preintegration", "run_fusion": "pipeline",
    "FrameObservation": "types", "FusionResult": "types", "FusionWarning": "types", "KeyframeState": "types",
    "KnownState": "types", "Trajectory": "types", "fuse_flight_log": "flightlog_fusion",
}
__all__ = sorted(_HOMES)


def __getattr__(name: str):
    if name not in _HOMES:
        raise AttributeError(f"module 'starfusion.fusion' has no attribute {name!r}")
    return getattr(import_module(f"starfusion.fusion.{_HOMES[name]}"), name)
