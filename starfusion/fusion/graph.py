"""The keyframe graph: the states' times, the frames they saw, and every factor added (the batch problem).

States sit at keyframes: every solved frame, and every ``keyframe_interval_s``
across gaps (``preintegration.keyframe_times``). Keys per keyframe k: pose
``X(k)`` (ECEF <- body), velocity ``V(k)``, IMU bias ``B(k)``, gravitation
``G(k)`` over the next interval, mount ``M(k)``, barometer offset ``Z(k)`` and,
in the Gauss-Markov bias model, the turn-on bias ``C(k)``. The online
estimator adds to this graph as it goes; the batch smoother solves it whole,
with the zenith-fix factors rebuilt at its own estimate (their indices here
say which factors those are).
"""

from __future__ import annotations

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, C, G, M, V, X, Z

from starfusion.fusion.factors.imu_link import gravitation_and_gradient
from starfusion.fusion.measurements.zenith_fix import FixMeasurement
from starfusion.fusion.types import FrameObservation, KeyframeState, TrailBias


class KeyframeGraph:
    """Keyframes, their frames and factors; ``rollback`` forgets a keyframe whose update failed."""

    def __init__(self) -> None:
        self.t: list[int] = []  # keyframe times (ns)
        self.frames: dict[int, FrameObservation] = {}  # keyframe -> its solved frame
        self.frame_used: list[bool] = []
        self.frame_index: list[int | None] = []  # keyframe -> the flight's frame taken there (solved or not)
        self.attitude_ok: set[int] = set()  # keyframes whose plate attitude was accepted
        self.factors = gtsam.NonlinearFactorGraph()  # everything, for the batch smoother
        self.fix_factor_index: dict[int, int] = {}  # keyframe -> index of its fix factor in ``factors``
        self.transport_factor_index: dict[int, int] = {}
        self.imu_factor_index: dict[int, int] = {}  # keyframe k -> index of the IMU factor (k-1, k)
        self.fix_meas: dict[int, FixMeasurement] = {}  # keyframe -> its fix as last linearised
        self.speed_rate_online: dict[int, float] = {}  # keyframe -> the change of speed its fix took out online
        self.trail_biases: list[TrailBias] = []
        self.states: list[KeyframeState] = []  # the online estimate, one per keyframe

    def __len__(self) -> int:
        return len(self.t)

    def add(self, factor: gtsam.NonlinearFactor) -> int:
        """Add a factor to the batch problem; returns its index."""
        index = self.factors.size()
        self.factors.add(factor)
        return index

    def add_all(self, graph: gtsam.NonlinearFactorGraph) -> None:
        for i in range(graph.size()):
            self.factors.add(graph.at(i))

    def rollback(self) -> int | None:
        """Forget the newest keyframe if it has no online state (its update failed): its states and
        factors leave the batch graph. Returns its time, or None if there was nothing to forget."""
        k = len(self.states)
        if len(self.t) <= k:
            return None
        t_dropped = self.t[k]
        del self.t[k:], self.frame_used[k:], self.frame_index[k:]
        self.frames = {i: o for i, o in self.frames.items() if i < k}
        self.attitude_ok = {i for i in self.attitude_ok if i < k}
        dropped = {X(k), V(k), B(k), M(k), Z(k), G(k - 1), C(k)}
        keep = gtsam.NonlinearFactorGraph()
        moved = {}
        for i in range(self.factors.size()):
            f = self.factors.at(i)
            if f is None or any(key in dropped for key in f.keys()):
                continue
            moved[i] = keep.size()
            keep.add(f)
        self.factors = keep
        self.fix_factor_index = {kk: moved[i] for kk, i in self.fix_factor_index.items() if i in moved}
        self.transport_factor_index = {kk: moved[i] for kk, i in self.transport_factor_index.items() if i in moved}
        self.imu_factor_index = {kk: moved[i] for kk, i in self.imu_factor_index.items() if i in moved}
        self.fix_meas = {kk: m for kk, m in self.fix_meas.items() if kk < k}
        self.speed_rate_online.pop(k, None)
        self.trail_biases = [e for e in self.trail_biases if e.t_ns < t_dropped]
        return t_dropped

    def values_from_states(self, gauss_markov: bool) -> gtsam.Values:
        """Values at the online estimates (the fixed-lag smoother has forgotten the old ones)."""
        values = gtsam.Values()
        for k, s in enumerate(self.states):
            values.insert(X(k), gtsam.Pose3(gtsam.Rot3(s.ecef_R_body), s.position_ecef_m))
            values.insert(V(k), np.asarray(s.velocity_ecef_m_s))
            values.insert(B(k), gtsam.imuBias.ConstantBias(s.accel_bias_m_s2, s.gyro_bias_rad_s))
            if k + 1 < len(self.states):
                values.insert(G(k), gravitation_and_gradient(np.asarray(s.position_ecef_m))[0])
            values.insert(M(k), gtsam.Rot3(s.mount_R_cam))
            values.insert(Z(k), np.array([s.baro_offset_m]))
            if gauss_markov:
                values.insert(C(k), gtsam.imuBias.ConstantBias(s.bias_mean[:3], s.bias_mean[3:]))
        return values


__all__ = ["KeyframeGraph"]
