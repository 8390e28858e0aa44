"""``run_fusion``: a recorded flight through the online estimator in time order (as if live), then smoothed."""

from __future__ import annotations

import time
from typing import Callable, Sequence

import numpy as np

from starfusion.errors import InputError
from starfusion.fusion import batch
from starfusion.fusion.calibration import (AccelBias, Calibration, GyroCalibration, accel_bias_split,
                                           calibration_from_run, repeatable_part)
from starfusion.fusion.config import FusionConfig
from starfusion.fusion.online import OnlineEstimator
from starfusion.fusion.preintegration import keyframe_times
from starfusion.fusion.types import FrameObservation, FrameSource, FusionResult, KnownState, Trajectory
from starfusion.strapdown import so3_log
from starfusion.timeutil import format_utc_ns

# on_state(t_ns, position_ecef_m, cov_position_ecef_m2, ecef_R_body, velocity_ecef_m_s, *, cov_pose_ecef): each
# online state as it is estimated
StateSink = Callable[..., None]


def run_fusion(imu, frame_t_ns: Sequence[int], observe: FrameSource, body_R_cam_nominal: np.ndarray,
               config: FusionConfig = FusionConfig(), *, baro=None, smooth: bool = True,
               known_start: Callable[[int], KnownState | None] | None = None,
               flow: Callable | None = None, trail: Callable | None = None,
               progress: Callable[[str], None] | None = None, on_state: StateSink | None = None) -> FusionResult:
    """Run the estimator over a recorded flight in time order (as if live), then smooth the whole graph.

    imu: ``ImuStream``. frame_t_ns: mid-exposure stamps of the frames.
    observe(i, up_cam_guess) -> FrameObservation or None (frame i refused);
    up_cam_guess is the estimate's vertical in the camera frame (for
    refraction), None before the first fix. baro: (t_ns, height_m, sigma_m).
    known_start(t_ns) -> KnownState: the start's position and velocity (e.g. GNSS before
    it was lost); default unknown. on_state: each online state as soon as it is estimated
    (to stream it out; an interrupted run keeps them). flow, trail: star flow between
    consecutive frames and trails within one (``OnlineEstimator.step``).
    """
    if len(imu) < 2:
        raise InputError("the flight has fewer than 2 IMU samples: the estimator needs /imu")
    est = OnlineEstimator(config, imu, body_R_cam_nominal, baro=baro)
    timing = {"solve_s": 0.0, "estimate_s": 0.0, "smooth_s": 0.0}
    frame_t = np.asarray(frame_t_ns, dtype=np.int64)
    t_imu0, t_imu1 = est.imu.t_first_ns, est.imu.t_last_ns
    order = np.argsort(frame_t, kind="stable")
    if np.any(np.diff(frame_t) < 0):
        est.warn("frame stamps are not in time order: frames are taken in stamp order")
    inside = [int(i) for i in order if t_imu0 <= frame_t[i] <= t_imu1]
    if len(inside) < len(frame_t):
        est.warn(f"{len(frame_t) - len(inside)} frames lie outside the IMU's time span and are not used")
    start = _start(est, inside, frame_t, observe, known_start, timing)
    if start is None:
        _no_start(frame_t, inside, t_imu0, t_imu1)
    _emit(on_state, est)
    remaining = inside[start + 1:]
    frame_at = {int(frame_t[i]): i for i in remaining}
    # the start's own time first: keyframe_times begins at the first time it is given, and the loop
    # below takes the ones after it (without it, the frame after the start was never used)
    kts = keyframe_times([est.graph.t[0]] + [int(frame_t[i]) for i in remaining], est.graph.t[0], t_imu1,
                         config.keyframe_interval_s)
    used = 1
    for j, t in enumerate(kts[1:]):
        t = int(t)
        obs = None
        if t in frame_at:
            t0 = time.perf_counter()
            obs = _usable(observe(frame_at[t], est.predicted_up_cam()), est.warn)
            timing["solve_s"] += time.perf_counter() - t0
        t1 = time.perf_counter()
        n_states = len(est.graph.states)
        try:
            est.step(t, obs, frame_at.get(t), flow, trail)
        except (RuntimeError, InputError) as exc:  # solver failure or a non-finite estimate: keep what was estimated
            est.rollback()
            est.warn(f"the estimator failed at t={t} ns ({str(exc).strip().splitlines()[0]}); "
                     "the estimate ends at the keyframe before")
            break
        timing["estimate_s"] += time.perf_counter() - t1
        if len(est.graph.states) > n_states:
            _emit(on_state, est)
        used += obs is not None
        if progress and j % 100 == 0:
            progress(f"fusion: {j + 1}/{len(kts) - 1} keyframes, {used} frames used")
    online = Trajectory.from_states("online", est.graph.states)
    smoothed, mount, baro_off, va_smoothed, calibration = None, so3_log(est.current.M), 0.0, None, None
    if smooth:
        t2 = time.perf_counter()
        smoothed, mount, baro_off, va_smoothed, marginals = batch.smooth(est.graph, est.fixes, est.imu, config,
                                                                         est.start_values(), est.warn)
        timing["smooth_s"] = time.perf_counter() - t2
        try:
            calibration = _calibration(config, body_R_cam_nominal, marginals, est)
        except InputError as exc:  # e.g. a marginal that is not positive definite: the trajectory stands
            est.warn(f"no calibration from this flight ({exc})")
    return FusionResult(
        online=online, smoothed=smoothed, mount_misalignment_rad=mount, baro_offset_m=baro_off,
        warnings=tuple(est.warn.messages), timing_s=timing, frames_used=used, fixes_rejected=est.fixes_rejected,
        attitudes_rejected=est.attitudes_rejected, flows_used=est.flows_used,
        transport_factors=len(est.graph.transport_factor_index), trail_biases=tuple(est.graph.trail_biases),
        online_relinearisations=est.relinearisations,
        gyro_scale=est.imu.calibrator.solve() if est.imu.calibrator is not None else None,
        vehicle_accel_online=est.vehicle_accel_online, vehicle_accel_smoothed=va_smoothed, calibration=calibration)


def _calibration(config: FusionConfig, body_R_cam_nominal: np.ndarray, marginals: batch.SmoothedCalibration,
                 est: OnlineEstimator) -> Calibration:
    """What the smoothed flight carries to the next one (``fusion.calibration``): the mount and the gyro's
    scale/axis errors where estimated (the whole flight's, solved by the smoother; else as carried in, if
    they were), the accelerometer bias's repeatable part (its estimate recorded beside it)."""
    gyro, gyro_scale = None, est.imu.calibrator.estimate if est.imu.calibrator is not None else None
    if gyro_scale is not None and gyro_scale.cov is not None:
        gyro = GyroCalibration(params=gyro_scale.params, cov=0.5 * (gyro_scale.cov + gyro_scale.cov.T),
                               intervals=gyro_scale.intervals)
    elif est.imu.carried_gyro is not None:
        gyro = GyroCalibration(params=est.imu.carried_gyro[0], cov=est.imu.carried_gyro[1],
                               intervals=config.calibration.gyro.intervals)
    # the accelerometer bias's repeatable part, from its prior before this flight (the datasheet's or as carried)
    sigma_repeatable, rest = accel_bias_split(config.imu_grade)
    carried = config.calibration.accel_bias if config.calibration is not None else None
    prior = (np.zeros(3), np.diag(sigma_repeatable**2)) if carried is None else \
        (carried.repeatable_m_s2, carried.repeatable_cov_m2_s4)
    b_cov = 0.5 * (marginals.accel_bias_cov_m2_s4 + marginals.accel_bias_cov_m2_s4.T)
    r, r_cov = repeatable_part(marginals.accel_bias_m_s2, b_cov, *prior, rest)
    accel = AccelBias(estimate_m_s2=marginals.accel_bias_m_s2, estimate_cov_m2_s4=b_cov, repeatable_m_s2=r,
                      repeatable_cov_m2_s4=r_cov, model=config.bias_model)
    return calibration_from_run(imu_grade=config.imu_grade, bias_model=config.bias_model,
                                body_R_cam_nominal=body_R_cam_nominal, mount_rad=marginals.mount_rad,
                                mount_cov_rad2=marginals.mount_cov_rad2, gyro=gyro, accel_bias=accel,
                                t_first_ns=est.graph.t[0], t_last_ns=est.graph.t[-1], carried=config.calibration)


def _start(est: OnlineEstimator, inside: list[int], frame_t: np.ndarray, observe: FrameSource, known_start,
           timing: dict[str, float]) -> int | None:
    """The first solved frame that starts the estimate (its position in ``inside``), or None."""
    for n, i in enumerate(inside):
        t0 = time.perf_counter()
        obs = _usable(observe(i, None), est.warn)
        timing["solve_s"] += time.perf_counter() - t0
        if obs is not None:
            t1 = time.perf_counter()
            known = known_start(int(frame_t[i])) if known_start is not None else None
            if est.initialise(int(frame_t[i]), obs, i, known):
                timing["estimate_s"] += time.perf_counter() - t1
                return n
    return None


def _no_start(frame_t: np.ndarray, inside: list[int], t_imu0: int, t_imu1: int) -> None:
    span = f"the IMU's time span ({format_utc_ns(t_imu0)} .. {format_utc_ns(t_imu1)})"
    if not inside:
        raise InputError(f"no frame lies within {span}: the {len(frame_t)} frames "
                         f"({format_utc_ns(int(frame_t.min()))} .. {format_utc_ns(int(frame_t.max()))}) "
                         "have no IMU samples around them (a truncated log?); the estimator needs both")
    raise InputError(f"none of the {len(inside)} frames within {span} could be solved "
                     f"({len(frame_t) - len(inside)} more lie outside it): the estimator needs at least one "
                     "star fix to start")


def _emit(on_state: StateSink | None, est: OnlineEstimator) -> None:
    if on_state is not None:
        s = est.graph.states[-1]
        on_state(s.t_ns, s.position_ecef_m, s.cov_position_ecef_m2, s.ecef_R_body, s.velocity_ecef_m_s,
                 cov_pose_ecef=s.cov_pose_ecef)


def _usable(obs: FrameObservation | None, warn: Callable[[str], None]) -> FrameObservation | None:
    """The observation, or None (the frame counts as unsolved) if its attitude or covariance cannot be used."""
    if obs is None:
        return None
    R = np.asarray(obs.ecef_R_cam, dtype=np.float64)
    C = np.asarray(obs.attitude_cov_cam_rad2, dtype=np.float64)
    problem = None
    if R.shape != (3, 3) or not np.all(np.isfinite(R)) or not np.allclose(R.T @ R, np.eye(3), atol=1e-6):
        problem = "its attitude ecef_R_cam is not a finite 3x3 rotation matrix"
    elif C.shape != (3, 3) or not np.all(np.isfinite(C)):
        problem = "its attitude covariance is not a finite 3x3 matrix (NaN or inf)"
    elif not np.allclose(C, C.T, rtol=1e-6, atol=1e-30) or np.min(np.linalg.eigvalsh(0.5 * (C + C.T))) <= 0.0:
        problem = "its attitude covariance is not symmetric positive definite"
    if problem is None:
        return obs
    warn(f"frame at t={obs.t_ns} ns refused: {problem}; it is treated as unsolved "
         "(pass a rotation matrix and a finite positive-definite covariance in rad^2)")
    return None


__all__ = ["run_fusion"]
