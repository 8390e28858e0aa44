"""Fusion of a recorded flight log: frames solved as they come, estimates written to MCAP (I/O glue)."""

from __future__ import annotations

import warnings
from dataclasses import replace
from typing import Callable

import numpy as np

from starfusion import earth
from starfusion.errors import InputError
from starfusion.strapdown import accelerometer_vertical
from starfusion.timeutil import NS_PER_S
from starfusion.fusion.config import FusionConfig
from starfusion.fusion.pipeline import run_fusion
from starfusion.fusion.types import FrameObservation, FusionResult, KnownState

RESULT_METADATA = "starfusion_fusion.result"  # metadata record written when the run ends


def baro_heights(log) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """/baro as (t_ns, standard-atmosphere height m, sigma m), or None when the log has no barometer."""
    from starfusion.baro import height_m_from_pressure_pa, height_sigma_m_from_pressure_sigma_pa

    baro = getattr(log, "baro", None)
    if baro is None or len(baro) == 0:
        return None
    h = np.asarray(height_m_from_pressure_pa(baro.pressure_pa))
    var = np.asarray(baro.variance_pa2, dtype=np.float64)
    sig_pa = np.sqrt(np.where(var > 0, var, 9.0))  # FluidPressure variance 0 = unknown: take 3 Pa
    return np.asarray(baro.t_ns), h, np.asarray(height_sigma_m_from_pressure_sigma_pa(baro.pressure_pa, sig_pa))


def known_start_from_gnss(log, position_sigma_m: float = 10.0, velocity_sigma_m_s: float = 0.5):
    """The start state from /gps/fix (the last GNSS solution before it was lost): position and a differenced velocity."""
    g = log.gnss
    if len(g) < 3:
        raise InputError("--start-from-gnss: the log has fewer than 3 /gps/fix samples")
    p = earth.ecef_from_geodetic(g.latitude_deg, g.longitude_deg, g.altitude_m)
    t = g.t_ns.astype(np.float64)

    def at(t_ns: int) -> KnownState:
        if not (t[0] <= t_ns <= t[-1]):
            raise InputError(f"--start-from-gnss: no /gps/fix around the first frame (t={t_ns} ns)")
        pos = np.array([np.interp(t_ns, t, p[:, j]) for j in range(3)])
        lo = max(0, int(np.searchsorted(t, t_ns - 5e8)) - 1)
        hi = min(len(t) - 1, int(np.searchsorted(t, t_ns + 5e8)))
        vel = (p[hi] - p[lo]) / ((t[hi] - t[lo]) / NS_PER_S)
        return KnownState(pos, vel, position_sigma_m, velocity_sigma_m_s)

    return at


def fuse_flight_log(log, config: FusionConfig = FusionConfig(), *, smooth: bool = True, solver=None,
                    start_from_gnss: bool = False,
                    progress: Callable[[str], None] | None = None,
                    on_state: Callable | None = None,
                    gyro_motion: bool = True, rolling_shutter: bool = True) -> tuple[FusionResult, list]:
    """Run the estimator over ``log`` (a ``FlightLog``): every frame plate-solved at its turn.

    The log's own issues (``log.issues``, ``log.data_lost``) are the caller's to
    report; the command line prints them and records them in its output.

    Returns the result and the per-frame ``ZenithFix`` list (refused ones
    carry their reason). on_state(t_ns, position_ecef_m, cov_ecef_m2,
    ecef_R_body, velocity_ecef_m_s): each online state as it is estimated
    (``FusionOutput.online_state``).
    gyro_motion / rolling_shutter False: the frames solved without the gyro's motion (point sources
    only, as before trails were solved) / with the camera taken as a global shutter; for comparison.
    """
    if log.camera_info is None:
        raise InputError("the log has no /star_camera/camera_info: the camera intrinsics are needed")
    if len(log.imu) < 2:
        raise InputError("the log has no /imu samples: the estimator needs the IMU")
    if log.n_frames == 0:
        raise InputError("the log has no /star_camera/image frames: nothing to fix the position with")
    camera = log.camera_info.to_camera_model()
    camera = _carried_line_time(camera, config)
    if not rolling_shutter:
        camera = replace(camera, line_time_s=0.0)
    body_R_cam = log.require_mounting().body_R_cam
    baro = baro_heights(log)
    if baro is None:
        warnings.warn("the log has no /baro: the height is held only by a weak prior (stars and IMU give none)",
                      stacklevel=2)
    frame_t = np.asarray(log.frame_times_ns, dtype=np.int64)
    frames = FrameSolver(camera, body_R_cam, log, solver=solver, gyro_motion=gyro_motion)

    def observe(i: int, up_cam: np.ndarray | None) -> FrameObservation | None:
        return frames.observe(i, log.frame(i), up_cam)

    known = known_start_from_gnss(log) if start_from_gnss else None
    result = run_fusion(log.imu_body, frame_t, observe, body_R_cam, config, baro=baro, smooth=smooth, known_start=known,
                        flow=frames.flow if config.use_star_flow else None,
                        trail=frames.trail if config.use_star_trails else None,
                        progress=progress, on_state=on_state)
    return result, [frames.fixes.get(i) for i in range(len(frame_t))]


def _carried_line_time(camera, config: FusionConfig):
    """The camera with the calibration's rolling-shutter line time where the log's camera_info has none (0);
    a log that has one keeps it (said where the two differ)."""
    cal = config.calibration
    if cal is None or cal.line_time_s is None or cal.line_time_s == camera.line_time_s:
        return camera
    if camera.line_time_s == 0.0:
        warnings.warn(f"the log's camera_info has no rolling-shutter line time: the calibration's "
                      f"{cal.line_time_s * 1e6:.3f} us per row is used ({cal.label})", stacklevel=3)
        return replace(camera, line_time_s=cal.line_time_s)
    warnings.warn(f"the log's camera_info line time {camera.line_time_s * 1e6:.3f} us per row differs from the "
                  f"calibration's {cal.line_time_s * 1e6:.3f} us; the log's is used", stacklevel=3)
    return camera


class FrameSolver:
    """Frames to the estimator's observations: each plate-solved with the gyro's motion over its exposure,
    star flow between two solved frames, the rate from one frame's trails (``run_fusion``'s observe, flow,
    trail).

    sensors: what the frames are solved with, a ``FlightLog`` or anything with its ``imu_body``, ``baro``
    and ``gnss`` streams around the frames (the live session's recent samples). ``fixes``: frame index ->
    ``ZenithFix`` (refused ones carry their reason).
    """

    def __init__(self, camera, body_R_cam: np.ndarray, sensors, *, solver=None, gyro_motion: bool = True):
        from starfusion.fix import default_solver

        self.camera = camera
        self.body_R_cam = np.asarray(body_R_cam, dtype=np.float64)
        self.sensors = sensors
        self.solver = default_solver() if solver is None else solver
        self.gyro_motion = gyro_motion
        self.fixes: dict[int, object] = {}
        self._last_frame: dict = {}  # the frame observe() read last, for its trails (step() follows observe())

    def observe(self, i: int, frame, up_cam: np.ndarray | None) -> FrameObservation | None:
        """Plate-solve frame i (``up_cam``: the estimate's vertical, for refraction; None before the first)."""
        from starfusion.fix import FixOptions, zenith_fix
        from starfusion.logfix import camera_motion, frame_options

        up = np.array([0.0, 0.0, 1.0]) if up_cam is None else up_cam
        log = self.sensors
        fix = zenith_fix(frame.image, frame.t_ns, self.camera, up_cam=up, solver=self.solver,
                         options=frame_options(log, frame.t_ns, FixOptions()),
                         motion=camera_motion(log, frame, self.body_R_cam) if self.gyro_motion else None)
        return self.observed(i, frame, fix)

    def observed(self, i: int, frame, fix) -> FrameObservation | None:
        """Frame i's fix (made here by ``observe``, or elsewhere: a live session's solver process) kept for
        its flow and trails, as an observation (None: refused)."""
        self._last_frame.clear()
        self._last_frame[i] = frame
        self.fixes[i] = fix
        if not fix.ok or fix.ecef_R_cam is None:
            return None
        exposure = frame.exposure_s if np.isfinite(frame.exposure_s) else 0.5
        return FrameObservation(int(frame.t_ns), fix.ecef_R_cam, fix.attitude_cov_cam_rad2, exposure, fix.stars_matched)

    def flow(self, i_prev: int, i: int, prev_R_cur_pred: np.ndarray):
        from starfusion.fusion.measurements.star_flow import star_flow

        a, b = self.fixes.get(i_prev), self.fixes.get(i)
        if a is None or b is None or a.stars is None or b.stars is None:
            return None
        return star_flow(a.stars, b.stars, self.camera, prev_R_cur_pred)

    def trail(self, i: int, guess):
        from starfusion.fusion.measurements.star_trail import trail_rate

        frame, fix = self._last_frame.get(i), self.fixes.get(i)
        if frame is None or fix is None or fix.stars is None:
            return None
        exposure = frame.exposure_s if np.isfinite(frame.exposure_s) else 0.5
        g = guess(exposure)
        if g is None:
            return None
        return trail_rate(frame.image, fix.stars, self.camera, exposure, *g)

    def forget_before(self, i: int) -> None:
        """Drop the fixes of frames before ``i`` (a live session keeps only what star flow may still pair)."""
        for j in [j for j in self.fixes if j < i]:
            del self.fixes[j]


class FusionOutput:
    """/starfusion/trajectory and /starfusion/odometry/<estimator> written as estimated (docs/flight_log.md).

    Each online state goes out when the estimator has it (the writer closes a
    chunk every second of flight time, so an interrupted run keeps all but
    the last second); the smoothed states and the result record
    ``starfusion_fusion.result`` (status, frames used, mount and baro offset
    estimates) follow at the end. ``close(status)`` is safe after a failure:
    the file ends with a proper summary and says how the run ended.
    source_log: the ``FlightLog`` read from ``source``; its issues go into
    the ``starfusion.source`` record, and its ``mounting`` names the body
    frame (``body_frame``, ``frame_R_body``; default ``body``, FRD).
    map_frame / map_origin: the Odometry's ENU tangent frame, on /tf_static
    under ``earth``; its origin (lat deg, lon deg, ellipsoidal height m)
    defaults to the first state written. odometry False: NavSatFix only.
    """

    def __init__(self, path, *, source: str = "", config: FusionConfig | None = None,
                 estimators: tuple[str, ...] = ("online", "smoothed"), source_log=None,
                 map_frame: str = "map", map_origin: tuple[float, float, float] | None = None,
                 body_frame: str | None = None, frame_R_body=None, odometry: bool = True):
        from starfusion.flightlog.writer import FlightLogWriter, MapFrame

        mounting = getattr(source_log, "mounting", None)
        self.body_frame = body_frame or (mounting.body_frame if mounting is not None else "body")
        if frame_R_body is None and mounting is not None and body_frame in (None, mounting.body_frame):
            frame_R_body = mounting.frame_R_body
        self.frame_R_body = np.eye(3) if frame_R_body is None else np.asarray(frame_R_body, dtype=np.float64)
        self.odometry = odometry
        self.map_frame_name = map_frame
        self.map_frame = MapFrame(map_frame, *map_origin) if map_origin is not None else None
        if self.map_frame is None:
            MapFrame(map_frame, 0.0, 0.0, 0.0)  # the name is checked before anything is written
        if map_frame == self.body_frame:
            raise InputError(f"map frame {map_frame!r} is the body frame's name: pass another map frame name")

        meta = {"source_log": str(source)}
        if config is not None:
            meta.update(config.as_metadata())
        self.estimators = estimators
        self.written: dict[str, int] = {name: 0 for name in estimators}
        self._out = FlightLogWriter(path, metadata={"starfusion_fusion": meta}, max_chunk_duration_s=1.0)
        if source_log is not None:  # the input's path and what its reader found (lost data, damage)
            self._out.write_source_metadata(source, source_log)
        self._done = False
        self._map_written = False

    @property
    def writer(self):
        """The ``FlightLogWriter`` underneath (a live session records its inputs through it too)."""
        return self._out

    def online_state(self, t_ns: int, position_ecef_m: np.ndarray, cov_position_ecef_m2: np.ndarray,
                     ecef_R_body: np.ndarray | None = None, velocity_ecef_m_s: np.ndarray | None = None, *,
                     cov_pose_ecef: np.ndarray | None = None) -> None:
        """One online state (``run_fusion``'s on_state); without ``ecef_R_body`` no Odometry is written for it."""
        if "online" in self.estimators:
            self._state("online", t_ns, position_ecef_m, cov_position_ecef_m2, ecef_R_body, velocity_ecef_m_s, cov_pose_ecef)

    def _state(self, name: str, t_ns: int, p_ecef: np.ndarray, cov_ecef: np.ndarray, ecef_R_body=None,
               velocity_ecef=None, cov_pose_ecef=None) -> None:
        from starfusion.flightlog.writer import MapFrame

        lat, lon, h = earth.geodetic_from_ecef(np.asarray(p_ecef, dtype=np.float64))
        E = earth.ecef_R_enu(float(lat), float(lon))
        self._out.write_trajectory_state(int(t_ns), float(lat), float(lon), float(h), E.T @ cov_ecef @ E, estimator=name,
                                         frame_id=self.body_frame)
        if self.odometry and ecef_R_body is not None:
            if not self._map_written:
                if self.map_frame is None:
                    self.map_frame = MapFrame.at(self.map_frame_name, p_ecef)
                self._out.write_map_frame(int(t_ns), self.map_frame)
                self._map_written = True
            self._out.write_odometry_state(int(t_ns), p_ecef, ecef_R_body, cov_ecef, velocity_ecef, estimator=name,
                                           body_frame=self.body_frame, frame_R_body=self.frame_R_body,
                                           cov_pose_ecef=cov_pose_ecef)
        self.written[name] += 1

    def finish(self, result: FusionResult) -> None:
        """The smoothed trajectory (if asked for) and the result record; then close."""
        traj = result.smoothed
        if traj is not None and "smoothed" in self.estimators:
            for i in range(len(traj)):
                self._state("smoothed", traj.t_ns[i], traj.position_ecef_m[i], traj.cov_position_ecef_m2[i],
                            traj.ecef_R_body[i], traj.velocity_ecef_m_s[i],
                            None if traj.cov_pose_ecef is None else traj.cov_pose_ecef[i])
        mis = np.degrees(result.mount_misalignment_rad) * 3600
        self._out.write_metadata(RESULT_METADATA, {
            "status": "complete", "frames_used": str(result.frames_used),
            "mount_misalignment_cam_arcsec": ",".join(f"{x:.2f}" for x in mis),
            "baro_offset_m": f"{result.baro_offset_m:.2f}",
            **_gyro_scale_metadata(result),
            **{f"vehicle_accel_sigma_m_s2.{name}": f"{va.sigma:.6f}" for name, va in result.vehicle_accel.items()},
            **{f"states.{k}": str(v) for k, v in self.written.items()}})
        self._done = True
        self._out.close()

    def close(self, status: str = "interrupted") -> None:
        """End the file; without ``finish`` the result record says ``status`` (what was written is kept)."""
        if not self._done:
            self._done = True
            self._out.write_metadata(RESULT_METADATA, {"status": status,
                                                       **{f"states.{k}": str(v) for k, v in self.written.items()}})
        self._out.close()

    def __enter__(self) -> "FusionOutput":
        return self

    def __exit__(self, exc_type, *exc) -> None:
        self.close("interrupted" if exc_type is KeyboardInterrupt else "failed")


def write_fusion_output(path, result: FusionResult, *, source: str = "", config: FusionConfig | None = None,
                        estimators: tuple[str, ...] = ("online", "smoothed"), **options) -> dict[str, int]:
    """Write a finished result to ``path`` (see ``FusionOutput``, which takes ``options``); returns rows per estimator."""
    with FusionOutput(path, source=source, config=config, estimators=estimators, **options) as out:
        if result.online is not None:
            on = result.online
            for i in range(len(on)):
                out.online_state(on.t_ns[i], on.position_ecef_m[i], on.cov_position_ecef_m2[i], on.ecef_R_body[i],
                                 on.velocity_ecef_m_s[i], cov_pose_ecef=None if on.cov_pose_ecef is None else on.cov_pose_ecef[i])
        out.finish(result)
    return {k: v for k, v in out.written.items() if v}


def _gyro_scale_metadata(result: FusionResult) -> dict[str, str]:
    g = result.gyro_scale
    if g is None:
        return {}
    return {"gyro_scale_sym_ppm": ",".join(f"{x:.0f}" for x in g.params * 1e6),  # s_x, s_y, s_z, m_xy, m_xz, m_yz
            "gyro_scale_sigma_ppm": ",".join(f"{x:.0f}" for x in g.sigma * 1e6),
            "gyro_scale_intervals": str(g.intervals)}


def fusion_summary(result: FusionResult) -> str:
    mis = np.degrees(result.mount_misalignment_rad) * 3600
    parts = [f"{result.frames_used} frames used", f"{result.flows_used} star-flow factors",
             f"{result.trails_used} star-trail factors"]
    if result.fixes_rejected or result.attitudes_rejected:
        parts.append(f"{result.fixes_rejected} fixes and {result.attitudes_rejected} plate attitudes rejected")
    parts.append("camera mount misalignment estimate " + ", ".join(f"{x:+.0f}\"" for x in mis))
    if result.gyro_scale is not None:
        g = result.gyro_scale
        parts.append("gyro scale factor estimate (x, y, z) " + ", ".join(
            f"{s * 1e6:+.0f} +- {e * 1e6:.0f} ppm" for s, e in zip(np.diag(g.S), g.sigma[:3])))
    if result.vehicle_accel:
        parts.append("unmodelled vehicle acceleration from the fixes' residuals " + ", ".join(
            f"{name} {v.sigma:.4f} m/s^2" for name, v in result.vehicle_accel.items()))
    t = result.timing_s
    parts.append(f"solve {t.get('solve_s', 0):.1f} s, estimate {t.get('estimate_s', 0):.1f} s, smooth {t.get('smooth_s', 0):.1f} s")
    return "; ".join(parts)


__all__ = ["FusionOutput", "RESULT_METADATA", "baro_heights", "fuse_flight_log", "fusion_summary", "known_start_from_gnss", "single_frame_fixes",
           "write_fusion_output"]


def single_frame_fixes(imu, stamps, observations, body_R_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The no-fusion baseline: each solved frame's zenith with the raw accelerometer vertical over its exposure.

    Returns (t_ns, ECEF points on the ellipsoid). What one frame says alone,
    as ``starfusion fix-log --vertical accelerometer`` computes it.
    """
    out_t, out_p = [], []
    for t, o in zip(stamps, observations):
        if o is None:
            continue
        half = int(0.5 * NS_PER_S * (o.exposure_s if np.isfinite(o.exposure_s) else 0.5))
        lo, hi = np.searchsorted(imu.t_ns, [int(t) - half, int(t) + half])
        if hi <= lo:
            continue
        up, _ = accelerometer_vertical(imu.accel_body_m_s2[lo:hi].mean(axis=0))
        lat, lon = earth.latitude_longitude_of_direction(o.ecef_R_cam @ (body_R_cam.T @ up))
        out_t.append(int(t))
        out_p.append(earth.ecef_from_geodetic(lat, lon, 0.0))
    return np.asarray(out_t, dtype=np.int64), np.asarray(out_p).reshape(-1, 3)
