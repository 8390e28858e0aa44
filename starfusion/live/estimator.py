"""The online estimator fed as samples arrive (I/O-free: the session does the threads and the clocks).

``run_fusion`` walks a finished log; here the same ``OnlineEstimator`` takes
keyframes as the IMU passes them: a frame is solved once the IMU covers its
exposure, each frame time is a keyframe (solved or not), and across a gap
in the frames a keyframe follows every ``keyframe_interval_s`` as in
``preintegration.keyframe_times``. Between keyframes the output state is the
last one carried forward by the IMU (``state_at``), its position covariance
grown by the preintegration's and the velocity's.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, replace
from typing import Callable

import gtsam
import numpy as np

from starfusion import earth
from starfusion.errors import InputError
from starfusion.flightlog.types import CameraFrame
from starfusion.fusion.config import FusionConfig
from starfusion.fusion.flightlog_fusion import FrameSolver
from starfusion.fusion.online import OnlineEstimator
from starfusion.fusion.pipeline import _usable
from starfusion.fusion.preintegration import predict_state
from starfusion.fusion.types import FrameObservation
from starfusion.live.buffers import LiveSensors
from starfusion.logfix import MOTION_WINDOW_EXPOSURES
from starfusion.live.events import LiveState
from starfusion.timeutil import NS_PER_S

# The IMU must reach this far past the gyro's window around a frame before the frame is solved.
FRAME_MARGIN_S = 0.1
# How late a frame may arrive after its stamp; across a longer silence the keyframes are filled in.
FRAME_LATE_S = 2.0
# Frames waiting to be solved when the estimator falls behind: older ones are dropped (the IMU is kept).
MAX_PENDING_FRAMES = 3


@dataclass(frozen=True)
class FrameDone:
    """What became of one frame: solved and used, refused (why), or dropped (the estimator was behind)."""

    t_ns: int
    outcome: str  # "used", "refused", "dropped", "before_start"
    reason: str = ""
    exposure_s: float = 0.5


class LiveEstimator:
    """Samples and frames in (``add_*``), keyframes as the IMU passes them (``advance``), states out."""

    def __init__(self, config: FusionConfig, camera, body_R_cam: np.ndarray, *, solver=None,
                 warn: Callable[[str], None] | None = None, solve: Callable | None = None):
        """solve(frame, up_cam, near) -> ZenithFix: where frames are plate-solved (default here, with
        ``solver``; a live session passes ``SolverProcess.solve``)."""
        if config.calibrates_gyro:
            config = replace(config, gyro_calibration="off")  # it needs the whole flight up front
        self.cfg = config
        self.sensors = LiveSensors()
        self.frames = FrameSolver(camera, body_R_cam, self.sensors, solver=solver)
        self.body_R_cam = np.asarray(body_R_cam, dtype=np.float64)
        self.est: OnlineEstimator | None = None
        self.pending: deque[tuple[int, CameraFrame]] = deque()
        self.done: list[FrameDone] = []
        self._n_frames = 0
        self._warn = warn or (lambda m: None)
        self._last_key_ns: int | None = None
        self.states_estimated = 0
        self._solve = solve

    # -- input ---------------------------------------------------------------------------

    def add_imu(self, t_ns, accel_body_m_s2, gyro_body_rad_s) -> None:
        self.sensors.add_imu(t_ns, accel_body_m_s2, gyro_body_rad_s)

    def add_baro(self, t_ns, pressure_pa, variance_pa2) -> None:
        self.sensors.add_baro(t_ns, pressure_pa, variance_pa2)

    def add_frame(self, frame: CameraFrame) -> None:
        i = self._n_frames
        self._n_frames += 1
        self.pending.append((i, frame))
        while len(self.pending) > MAX_PENDING_FRAMES:
            _, old = self.pending.popleft()
            self.done.append(FrameDone(int(old.t_ns), "dropped", "the estimator was behind"))
            self._warn(f"frame at t={int(old.t_ns)} ns dropped: the estimator is behind (the IMU is kept)")

    # -- keyframes -----------------------------------------------------------------------

    @property
    def started(self) -> bool:
        return self.est is not None and bool(self.est.graph.states)

    def advance(self) -> int:
        """Solve the frames the IMU now covers and add the keyframes due; returns the new states' count."""
        t_imu = self.sensors.imu_last_t_ns
        if t_imu is None:
            return 0
        before = self.states_estimated
        while self.pending:
            i, frame = self.pending[0]
            exposure = frame.exposure_s if np.isfinite(frame.exposure_s) else 0.5
            # the gyro's path over the frame (logfix.camera_motion) reads samples this far past it
            if int(frame.t_ns + (0.5 * MOTION_WINDOW_EXPOSURES * exposure + FRAME_MARGIN_S) * NS_PER_S) > t_imu:
                break
            self.pending.popleft()
            self._fill_in(int(frame.t_ns))
            self._frame(i, frame)
        # a frame may still be on its way (exposure, readout, transfer): fill in only behind that
        self._fill_in(t_imu - int(FRAME_LATE_S * NS_PER_S) if not self.pending else int(self.pending[0][1].t_ns))
        return self.states_estimated - before

    def finish(self) -> int:
        """The inputs have ended: solve the frames still waiting with the IMU there is (as ``run_fusion``
        takes a log's last frames); returns the new states' count."""
        before = self.states_estimated
        t_imu = self.sensors.imu_last_t_ns
        while self.pending:
            i, frame = self.pending.popleft()
            if t_imu is None or int(frame.t_ns) > t_imu:
                self.done.append(FrameDone(int(frame.t_ns), "refused", "after the last IMU sample", _exposure(frame)))
                continue
            self._fill_in(int(frame.t_ns))
            self._frame(i, frame)
        return self.states_estimated - before

    def _fill_in(self, t_until_ns: int) -> None:
        """Keyframes every interval across a frame gap up to ``t_until`` (as keyframe_times spaces them)."""
        if not self.started:
            return
        step = int(self.cfg.keyframe_interval_s * NS_PER_S)
        while t_until_ns - self._last_key_ns > 1.5 * step:
            self._step(self._last_key_ns + step, None, None)

    def _frame(self, i: int, frame: CameraFrame) -> None:
        imu_snapshot = self.sensors.imu_body
        if len(imu_snapshot) < 2 or int(frame.t_ns) <= int(imu_snapshot.t_ns[0]):
            self.done.append(FrameDone(int(frame.t_ns), "before_start", "no IMU samples before the frame"))
            return
        up = self.est.predicted_up_cam() if self.started else None
        near = self.sensors.around(int(frame.t_ns), 5.0)
        if self._solve is None:
            self.frames.sensors = near
            obs = self.frames.observe(i, frame, up)
        else:
            obs = self.frames.observed(i, frame, self._solve(frame, up, near))
        obs = _usable(obs, self._warn)
        fix = self.frames.fixes.get(i)
        self.frames.forget_before(i - 1)
        if not self.started:
            self._start(i, frame, obs, fix)
            return
        self._step(int(frame.t_ns), obs, i)
        self.done.append(FrameDone(int(frame.t_ns), "used" if obs is not None else "refused",
                                   "" if obs is not None else getattr(fix, "reason", "") or "not solved", _exposure(frame)))

    def _start(self, i: int, frame: CameraFrame, obs: FrameObservation | None, fix) -> None:
        if obs is None:
            self.done.append(FrameDone(int(frame.t_ns), "refused", getattr(fix, "reason", "") or "not solved"))
            return
        est = OnlineEstimator(self.cfg, self.sensors.imu_body, self.body_R_cam, baro=self.sensors.baro_heights())
        if not est.initialise(int(frame.t_ns), obs, i, None):
            self.done.append(FrameDone(int(frame.t_ns), "refused", "could not start the estimate at this frame"))
            return
        self.est = est
        self._last_key_ns = int(frame.t_ns)
        self.states_estimated += 1
        self.done.append(FrameDone(int(frame.t_ns), "used", "", _exposure(frame)))

    def _step(self, t_ns: int, obs: FrameObservation | None, i: int | None) -> None:
        est = self.est
        est.imu.extend(self.sensors.imu_body)
        est.baro = self.sensors.baro_heights()
        n = len(est.graph.states)
        flow = self.frames.flow if self.cfg.use_star_flow else None
        trail = self.frames.trail if self.cfg.use_star_trails else None
        try:
            est.step(t_ns, obs, i, flow, trail)
        except (RuntimeError, InputError) as exc:
            est.rollback()
            self._warn(f"the estimator failed at t={t_ns} ns ({str(exc).strip().splitlines()[0]}); "
                       "the keyframe is dropped and the estimate goes on from the one before")
            self._last_key_ns = t_ns
            return
        self._last_key_ns = t_ns
        self.states_estimated += len(est.graph.states) - n

    # -- output --------------------------------------------------------------------------

    def snapshot(self) -> "Snapshot | None":
        """The last keyframe's estimate, to carry forward from another thread (``propagate``)."""
        if not self.started:
            return None
        est = self.est
        s, cur = est.graph.states[-1], est.current
        R = cur.pose.rotation().matrix()
        sc = est.state_cov
        cov_v = R @ sc[6:9, 6:9] @ R.T if sc is not None and sc.shape[0] >= 9 else np.eye(3) * DEFAULT_VELOCITY_VAR_M2_S2
        return Snapshot(int(s.t_ns), cur.pose, np.asarray(cur.v, dtype=np.float64), cur.bias,
                        np.asarray(s.cov_position_ecef_m2), cov_v, est.imu.params, self.cfg.max_imu_gap_s)

    def state_at(self, t_ns: int) -> LiveState:
        """The estimate carried to ``t_ns`` by the IMU (at most to its last sample), or an invalid state."""
        snap = self.snapshot()
        if snap is None:
            return LiveState(int(t_ns), False, reason=NO_ESTIMATE)
        return propagate(snap, t_ns, self.sensors)


def _exposure(frame: CameraFrame) -> float:
    return float(frame.exposure_s) if np.isfinite(frame.exposure_s) else 0.5


NO_ESTIMATE = "no estimate yet (waiting for the first solved frame)"
DEFAULT_VELOCITY_VAR_M2_S2 = 100.0  # 10 m/s per axis when the marginal is unavailable


@dataclass(frozen=True, eq=False)
class Snapshot:
    """One keyframe's estimate and what carrying it forward needs (immutable: safe across threads)."""

    t_ns: int
    pose: gtsam.Pose3
    velocity_ecef_m_s: np.ndarray
    bias: object  # gtsam.imuBias.ConstantBias
    cov_position_ecef_m2: np.ndarray
    cov_velocity_ecef_m2_s2: np.ndarray
    imu_params: object
    max_imu_gap_s: float


def propagate(snap: Snapshot, t_ns: int, sensors: LiveSensors) -> LiveState:
    """``snap`` carried to ``t_ns`` (at most the last IMU sample) by the IMU samples since it.

    The position covariance grows by the preintegration's and by the
    velocity's uncertainty times the elapsed time (their correlation is left
    out: the larger of the two dominates within a keyframe interval).
    """
    from starfusion.fusion.factors.imu_link import gravitation_and_gradient
    from starfusion.fusion.preintegration import ImuCursor

    t_imu = sensors.imu_last_t_ns
    t = int(min(t_ns, t_imu)) if t_imu is not None else snap.t_ns
    R = snap.pose.rotation().matrix()
    p, v = np.asarray(snap.pose.translation()), snap.velocity_ecef_m_s
    cov_p, cov_v = snap.cov_position_ecef_m2, snap.cov_velocity_ecef_m2_s2
    if t > snap.t_ns:
        near = sensors.window(snap.t_ns, t)
        cursor = ImuCursor(near.t_ns, near.accel_body_m_s2, near.gyro_body_rad_s, snap.max_imu_gap_s, lambda m: None)
        pim = gtsam.PreintegratedCombinedMeasurements(snap.imu_params, snap.bias)
        cursor.integrate(pim, snap.t_ns, t)
        pose_j, v_j = predict_state(pim, snap.pose, v, snap.bias, gravitation_and_gradient(p)[0])
        dt = (t - snap.t_ns) / NS_PER_S
        C = np.asarray(pim.preintMeasCov())
        cov_p = cov_p + R @ C[3:6, 3:6] @ R.T + dt * dt * cov_v
        cov_v = cov_v + R @ C[6:9, 6:9] @ R.T
        p, v = np.asarray(pose_j.translation()), np.asarray(v_j)
    lat, lon, h = earth.geodetic_from_ecef(p)
    E = earth.ecef_R_enu(float(lat), float(lon))
    cov_enu = E.T @ cov_p @ E
    cv = E.T @ cov_v @ E
    return LiveState(t, True, float(lat), float(lon), float(h), 0.5 * (cov_enu + cov_enu.T), E.T @ v,
                     float(math.sqrt(max(np.trace(cv), 0.0))))
