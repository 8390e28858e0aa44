"""``starfusion live``'s command line turned into sources, sinks and a record (I/O set-up, no estimation).

``--replay FLIGHT.mcap`` plays the log's streams that no live source
replaces: with ``--camera`` it gives the IMU and barometer only, with
``--imu`` the frames only, with both nothing (it then only supplies the
camera calibration and mounting).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from starfusion.errors import InputError


CAMERA_KINDS = ("asi", "sim", "folder")


@dataclass
class LiveParts:
    """Everything a session needs, made from the command line; ``close()`` releases what was opened."""

    sources: list = field(default_factory=list)
    sinks: list = field(default_factory=list)
    camera: object = None  # CameraModel
    body_R_cam: np.ndarray | None = None
    wall_of: Callable[[int], int] = lambda t: int(t)
    imu_source: str | None = None
    replay: object = None
    notes: list[str] = field(default_factory=list)
    closers: list[Callable[[], None]] = field(default_factory=list)

    def close(self) -> None:
        for c in self.closers:
            c()
        for s in self.sinks:
            try:
                s.close()
            except OSError:
                pass


def _camera_model(replay_log, camera_file: str | None):
    from starfusion.camera import CameraModel

    if camera_file:
        return CameraModel.from_file(camera_file)
    if replay_log is not None and replay_log.camera_info is not None:
        return replay_log.camera_info.to_camera_model()
    raise InputError("the camera's intrinsics are unknown: pass --camera-file CAMERA.json (see docs/conventions.md) "
                     "or --replay a log with camera_info")


def build_parts(*, replay: str | None = None, speed: float = 1.0, camera: str | None = None, camera_file: str | None = None,
                imu: str | None = None, raw_imu_scale: str | None = None, mavlink_out: str | None = None,
                nmea_out: str | None = None, out_rate_hz: float = 5.0, read_options: dict | None = None) -> LiveParts:
    if camera is not None and camera.partition(":")[0] not in CAMERA_KINDS:
        raise InputError(f"--camera {camera!r}: pass asi[:INDEX], sim or folder:DIR")
    if imu is not None and not (imu.startswith("mavlink:") and len(imu) > len("mavlink:")):
        raise InputError(f"--imu {imu!r}: pass mavlink:CONNECTION (a pymavlink connection string, e.g. "
                         "mavlink:udpin:0.0.0.0:14550 or mavlink:/dev/ttyACM0,115200)")
    parts = LiveParts()
    log = None
    if replay is not None:
        from starfusion.flightlog import read_flight_log

        log = read_flight_log(replay, **(read_options or {}))
    if log is None and (camera is None or imu is None):
        raise InputError("pass --replay FLIGHT.mcap, or both --camera and --imu for live sensors")
    try:
        parts.camera = _camera_model(log, camera_file)
        if log is not None:
            parts.body_R_cam = log.require_mounting().body_R_cam
        else:
            from starfusion.sim.imu import NOMINAL_BODY_R_CAM

            parts.body_R_cam = NOMINAL_BODY_R_CAM
            parts.notes.append("camera mount: nominal (looking up, docs/conventions.md); the misalignment is estimated")
        if log is not None and (camera is None or imu is None):
            from starfusion.live.replay import ReplaySource

            parts.replay = ReplaySource(log, speed=speed, frames=camera is None, imu=imu is None)
            parts.wall_of = parts.replay.wall_of
            if imu is None:
                parts.imu_source = parts.replay.name
        if camera is not None:
            parts.sources.append(_camera_source(camera, parts.camera, log, parts.replay, speed))
        if imu is not None:
            parts.sources.append(_imu_source(imu, raw_imu_scale))
            parts.imu_source = parts.sources[-1].name
        if parts.replay is not None:
            parts.sources.append(parts.replay)
        if mavlink_out is not None:
            from starfusion.live.mavlink_out import GpsInputSink

            parts.sinks.append(GpsInputSink(mavlink_out, rate_hz=out_rate_hz))
        if nmea_out is not None:
            from starfusion.live.nmea import NmeaSink

            parts.sinks.append(NmeaSink(nmea_out, rate_hz=out_rate_hz))
    except BaseException:
        parts.close()
        raise
    return parts


def _imu_source(spec: str, raw_imu_scale: str | None):
    kind, sep, conn = spec.partition(":")
    if kind != "mavlink" or not sep or not conn:
        raise InputError(f"--imu {spec!r}: pass mavlink:CONNECTION (a pymavlink connection string, e.g. "
                         "mavlink:udpin:0.0.0.0:14550 or mavlink:/dev/ttyACM0,115200)")
    from starfusion.live.mavlink_in import MavlinkImuSource, parse_raw_imu_scale

    scale = parse_raw_imu_scale(raw_imu_scale) if raw_imu_scale else None
    return MavlinkImuSource(conn, raw_imu_scale=scale)


def _camera_source(spec: str, camera, log, replay, speed: float):
    kind, _, rest = spec.partition(":")
    if kind == "asi":
        from starfusion.live import asi

        return asi.camera_source(int(rest) if rest else 0, camera)
    if kind == "folder":
        if not rest:
            raise InputError("--camera folder:DIR: pass the folder other capture software writes frames to")
        from starfusion.live import folder

        return folder.folder_source(rest)
    if kind == "sim":
        if log is None or len(log.truth) == 0:
            raise InputError("--camera sim renders a simulated flight's sky: pass --replay SIMULATED.mcap (with /truth/state)")
        from starfusion.live import sim_camera

        return sim_camera.sim_camera_source(log, replay=replay, speed=speed)
    raise InputError(f"--camera {spec!r}: pass asi[:INDEX], sim or folder:DIR")
