"""Fusion of a recorded flight log: frames solved as they come, estimates written to MCAP (I/O glue)."""

from __future__ import annotations

import warnings
from typing import Callable

import numpy as np

from starfusion import earth
from starfusion.errors import InputError
from starfusion.fusion.estimator import FrameObservation, FusionConfig, FusionResult, Trajectory, run_fusion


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
    from starfusion.fusion.estimator import KnownState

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
        vel = (p[hi] - p[lo]) / ((t[hi] - t[lo]) / 1e9)
        return KnownState(pos, vel, position_sigma_m, velocity_sigma_m_s)

    return at


def fuse_flight_log(log, config: FusionConfig = FusionConfig(), *, smooth: bool = True, solver=None,
                    start_from_gnss: bool = False,
                    progress: Callable[[str], None] | None = None) -> tuple[FusionResult, list]:
    """Run the estimator over ``log`` (a ``FlightLog``): every frame plate-solved at its turn.

    Returns the result and the per-frame ``ZenithFix`` list (refused ones
    carry their reason).
    """
    from starfusion.fix import default_solver, zenith_fix

    if log.camera_info is None:
        raise InputError("the log has no /star_camera/camera_info: the camera intrinsics are needed")
    if len(log.imu) < 2:
        raise InputError("the log has no /imu samples: the estimator needs the IMU")
    if log.n_frames == 0:
        raise InputError("the log has no /star_camera/image frames: nothing to fix the position with")
    camera = log.camera_info.to_camera_model()
    body_R_cam = log.transform("body", "star_camera").parent_R_child
    solver = default_solver() if solver is None else solver
    baro = baro_heights(log)
    if baro is None:
        warnings.warn("the log has no /baro: the height is held only by a weak prior (stars and IMU give none)",
                      stacklevel=2)
    for issue in log.issues:
        warnings.warn(f"flight log: {issue}", stacklevel=2)
    frame_t = np.asarray(log.frame_times_ns, dtype=np.int64)
    fixes: list = [None] * len(frame_t)

    def observe(i: int, up_cam: np.ndarray | None) -> FrameObservation | None:
        frame = log.frame(i)
        up = np.array([0.0, 0.0, 1.0]) if up_cam is None else up_cam
        fix = zenith_fix(frame.image, frame.t_ns, camera, up_cam=up, solver=solver)
        fixes[i] = fix
        if not fix.ok or fix.ecef_R_cam is None:
            return None
        exposure = frame.exposure_s if np.isfinite(frame.exposure_s) else 0.5
        return FrameObservation(int(frame.t_ns), fix.ecef_R_cam, fix.attitude_cov_cam_rad2, exposure, fix.stars_matched)

    def flow(i_prev: int, i: int, prev_R_cur_pred: np.ndarray):
        from starfusion.fusion.star_flow import star_flow

        a, b = fixes[i_prev], fixes[i]
        if a is None or b is None or a.stars is None or b.stars is None:
            return None
        return star_flow(a.stars, b.stars, camera, prev_R_cur_pred)

    known = known_start_from_gnss(log) if start_from_gnss else None
    result = run_fusion(log.imu, frame_t, observe, body_R_cam, config, baro=baro, smooth=smooth, known_start=known,
                        flow=flow if config.use_star_flow else None, progress=progress)
    return result, fixes


def trajectory_geodetic(traj: Trajectory) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(lat_deg, lon_deg, height_m, cov_enu_m2) of a trajectory (geodetic WGS84)."""
    lat, lon, h = earth.geodetic_from_ecef(traj.position_ecef_m)
    lat, lon, h = np.atleast_1d(lat), np.atleast_1d(lon), np.atleast_1d(h)
    cov = np.empty((len(lat), 3, 3))
    for i in range(len(lat)):
        E = earth.ecef_R_enu(float(lat[i]), float(lon[i]))
        cov[i] = E.T @ traj.cov_position_ecef_m2[i] @ E
    return lat, lon, h, cov


def write_fusion_output(path, result: FusionResult, *, source: str = "", config: FusionConfig | None = None,
                        estimators: tuple[str, ...] = ("online", "smoothed")) -> dict[str, int]:
    """Write /starfusion/trajectory (one channel per estimator) with ENU covariances; returns rows per estimator."""
    from dataclasses import asdict

    from starfusion.flightlog.writer import FlightLogWriter

    meta = {"source_log": str(source), "frames_used": str(result.frames_used),
            "mount_misalignment_cam_arcsec": ",".join(f"{x:.2f}" for x in np.degrees(result.mount_misalignment_rad) * 3600),
            "baro_offset_m": f"{result.baro_offset_m:.2f}"}
    if config is not None:
        meta.update({f"config.{k}": str(v) for k, v in asdict(config).items()})
    written: dict[str, int] = {}
    with FlightLogWriter(path, metadata={"starfusion_fusion": meta}) as out:
        trajs = [t for t in (result.online, result.smoothed) if t is not None and t.estimator in estimators]
        # time order across channels keeps the file streamable
        rows = []
        for traj in trajs:
            lat, lon, h, cov = trajectory_geodetic(traj)
            for i in range(len(traj)):
                rows.append((int(traj.t_ns[i]), traj.estimator, lat[i], lon[i], h[i], cov[i]))
            written[traj.estimator] = len(traj)
        rows.sort(key=lambda r: (r[0], r[1]))
        for t, name, la, lo, hh, c in rows:
            out.write_trajectory_state(t, float(la), float(lo), float(hh), c, estimator=name)
    return written


def fusion_summary(result: FusionResult) -> str:
    mis = np.degrees(result.mount_misalignment_rad) * 3600
    parts = [f"{result.frames_used} frames used", f"{result.flows_used} star-flow factors"]
    if result.fixes_rejected or result.attitudes_rejected:
        parts.append(f"{result.fixes_rejected} fixes and {result.attitudes_rejected} plate attitudes rejected")
    parts.append("camera mount misalignment estimate " + ", ".join(f"{x:+.0f}\"" for x in mis))
    t = result.timing_s
    parts.append(f"solve {t.get('solve_s', 0):.1f} s, estimate {t.get('estimate_s', 0):.1f} s, smooth {t.get('smooth_s', 0):.1f} s")
    return "; ".join(parts)


__all__ = ["baro_heights", "fuse_flight_log", "fusion_summary", "known_start_from_gnss", "single_frame_fixes",
           "trajectory_geodetic", "write_fusion_output"]


def single_frame_fixes(imu, stamps, observations, body_R_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The no-fusion baseline: each solved frame's zenith with the raw accelerometer vertical over its exposure.

    Returns (t_ns, ECEF points on the ellipsoid). What one frame says alone,
    as ``starfusion fix-log --vertical accelerometer`` computes it.
    """
    out_t, out_p = [], []
    for t, o in zip(stamps, observations):
        if o is None:
            continue
        half = int(0.5e9 * (o.exposure_s if np.isfinite(o.exposure_s) else 0.5))
        lo, hi = np.searchsorted(imu.t_ns, [int(t) - half, int(t) + half])
        if hi <= lo:
            continue
        f = imu.accel_body_m_s2[lo:hi].mean(axis=0)
        lat, lon = earth.latitude_longitude_of_direction(o.ecef_R_cam @ (body_R_cam.T @ f))
        out_t.append(int(t))
        out_p.append(earth.ecef_from_geodetic(lat, lon, 0.0))
    return np.asarray(out_t, dtype=np.int64), np.asarray(out_p).reshape(-1, 3)
