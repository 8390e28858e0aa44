"""A change of speed, which the zenith fix's correction (turn x velocity) does not model (pure numpy).

The correction assumes a constant speed. A fixed-wing's 0.5 m/s^2 speed change
(thrust) breaks that by 300 km of fix along the track; in a turn the fix's
velocity Jacobian (~30 km per m/s) let it through as ~10 m/s of velocity
error (consumer MEMS tuning seed 10, the same with an error-free IMU). Where
the velocities show a change of speed, the fix takes it out and its
along-track sigma grows by it (``zenith_fix.linearise_fix``).
"""

from __future__ import annotations

import collections
import math

import numpy as np

from starfusion import earth
from starfusion.fusion.config import (EARTH_RADIUS_M, SPEED_MAX_DIRECTION_RAD, SPEED_MIN_SAMPLES,
                                      SPEED_WINDOW_S)
from starfusion.fusion.measurements.zenith_fix import STATE_COV_ACCEL_BIAS, STATE_COV_POSITION, STATE_COV_VELOCITY
from starfusion.timeutil import NS_PER_S


def centred_speed_rate(speed_before_m_s: float, speed_after_m_s: float, dt_s: float, floor_m_s2: float) -> float:
    """Smoothing: the change of speed from the keyframe before to the one after (m/s^2), 0 under the floor."""
    s = (speed_after_m_s - speed_before_m_s) / dt_s
    return s if abs(s) > floor_m_s2 else 0.0


class OnlineSpeedChange:
    """Online: the prediction's change of speed since the last keyframe, less its median over the last
    SPEED_WINDOW_S (m/s^2), where that is beyond 3 sigma of the prediction's bias and tilt along the
    track and the floor; else 0.

    The prediction's change of speed also carries its accelerometer bias and tilt (position)
    error along the track, which the estimate can be sure of wrongly: taken as it is, it fired
    all through tuning seed 10's cruise and the fixes lost the track (online NEES 37 -> 103). A
    change of thrust is a pulse against that slow part, so the median of the window is taken
    off. Not with fewer than SPEED_MIN_SAMPLES frames in it, nor while the track's direction is
    worse than SPEED_MAX_DIRECTION_RAD (the rate would go along the wrong line).
    """

    def __init__(self, floor_m_s2: float):
        self.floor_m_s2 = floor_m_s2
        self._previous: tuple[int, np.ndarray] | None = None  # (t_ns, velocity) of the last keyframe's estimate
        self._history: collections.deque[tuple[int, float]] = collections.deque()  # (t_ns, m/s^2)

    def set_previous(self, t_ns: int, velocity_ecef_m_s: np.ndarray) -> None:
        """The estimate the next keyframe's prediction starts from."""
        self._previous = (t_ns, np.asarray(velocity_ecef_m_s))

    def rate(self, t_ns: int, v: np.ndarray, ecef_R_body: np.ndarray, state_cov: np.ndarray) -> float:
        """The change of speed at keyframe t_ns for the prediction (v, attitude, joint covariance)."""
        speed = float(np.linalg.norm(v))
        if self._previous is None or speed < 1.0:
            return 0.0
        t_prev, v_prev = self._previous
        s = (speed - float(np.linalg.norm(v_prev))) / ((t_ns - t_prev) / NS_PER_S)
        hist = self._history
        hist.append((t_ns, s))
        while hist[0][0] < t_ns - int(SPEED_WINDOW_S * NS_PER_S):
            hist.popleft()
        if len(hist) < SPEED_MIN_SAMPLES:
            return 0.0
        dir_sigma = math.sqrt(max(float(np.trace(state_cov[STATE_COV_VELOCITY, STATE_COV_VELOCITY])), 0.0) / 2.0) / speed
        if dir_sigma > SPEED_MAX_DIRECTION_RAD:
            return 0.0
        u = ecef_R_body.T @ (np.asarray(v) / speed)  # the track, body axes (the pose's and bias's tangents)
        tilt = earth.STANDARD_GRAVITY_M_S2 / EARTH_RADIUS_M
        var = u @ state_cov[STATE_COV_ACCEL_BIAS, STATE_COV_ACCEL_BIAS] @ u \
            + tilt**2 * (u @ state_cov[STATE_COV_POSITION, STATE_COV_POSITION] @ u)
        d = s - float(np.median([x for _, x in hist]))
        return d if abs(d) > 3.0 * math.sqrt(max(float(var), 0.0)) + self.floor_m_s2 else 0.0

    def forget(self, t_ns: int) -> None:
        """A keyframe that was dropped (``rollback``): its change of speed leaves the window."""
        if self._history and self._history[-1][0] == t_ns:
            self._history.pop()


__all__ = ["OnlineSpeedChange", "centred_speed_rate"]
