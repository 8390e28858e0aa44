"""The online estimator's solver behind one small interface: full iSAM2, or gtsam's fixed-lag smoother.

Custom (Python) factors enter either frozen at the solver's own linearisation
point (``fusion.frozen``): evaluated inside iSAM2 each would copy the whole
graph's Values, O(states) per step.
"""

from __future__ import annotations

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, M, V, X

from starfusion.fusion.config import ISAM2_RELINEARIZE_SKIP, ISAM2_RELINEARIZE_THRESHOLD, ISAM2_WILDFIRE_THRESHOLD
from starfusion.fusion.frozen import FrozenFactors
from starfusion.timeutil import NS_PER_S


def isam2_params() -> gtsam.ISAM2Params:
    params = gtsam.ISAM2Params()
    params.setFactorization("QR")  # Cholesky throws on this badly scaled problem (gtsam 4.3)
    # Thresholds are on raw tangent deltas (rad, m, m/s): only km-scale moves of
    # an ECEF position need relinearising these smooth factors (it was O(n) per step).
    params.relinearizeSkip = ISAM2_RELINEARIZE_SKIP
    params.setRelinearizeThreshold(ISAM2_RELINEARIZE_THRESHOLD)
    # The online estimate is the newest state, which every update re-eliminates. Back-substitution
    # into older states ("wildfire") would touch the whole track each step (each fix moves it a
    # little): O(n) per step, measured 2.6x the cost of a 40-min flight. Older states keep the
    # value they had when they were newest (their relinearisation is left to the smoother);
    # measured: the same online and smoothed accuracy on the tuning flights.
    params.setOptimizationParams(gtsam.ISAM2GaussNewtonParams(ISAM2_WILDFIRE_THRESHOLD))
    return params


class _Backend:
    """What both solvers answer alike: the estimate and marginals of keyframe states (``_solver``: GTSAM's)."""

    restartable = False  # whether the online re-solve can start a new one from a batch estimate

    def __init__(self, solver) -> None:
        self._solver = solver
        self._frozen = FrozenFactors()

    def add(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, stamps: dict[int, int],
            last: list[int] | None = None) -> None:
        """New factors and states (stamps: key -> ns; last: keys to eliminate last instead of iSAM2's default)."""
        self._frozen.update(self._update, self._solver.getLinearizationPoint, graph, values, stamps, last)

    def estimate(self, k: int):
        """Pose, velocity, bias, mount (matrix) and the pose's marginal (6x6, body tangent) of keyframe k."""
        s = self._solver
        return (s.calculateEstimatePose3(X(k)), np.asarray(s.calculateEstimateVector(V(k))),
                s.calculateEstimateConstantBias(B(k)), s.calculateEstimateRot3(M(k)).matrix(), s.marginalCovariance(X(k)))

    def marginal(self, key: int) -> np.ndarray:
        return np.asarray(self._solver.marginalCovariance(key))

    def vector(self, key: int) -> np.ndarray:
        return self._solver.calculateEstimateVector(key)

    def bias(self, key: int):
        return self._solver.calculateEstimateConstantBias(key)

    def joint_marginal(self, keys: list[int]) -> np.ndarray:
        jm = self._isam2().jointMarginalCovariance(keys)
        return np.block([[np.asarray(jm.at(a, b)) for b in keys] for a in keys])


class Isam2Backend(_Backend):
    """Full iSAM2 over every keyframe so far."""

    restartable = True

    def __init__(self) -> None:
        super().__init__(gtsam.ISAM2(isam2_params()))

    def _isam2(self) -> gtsam.ISAM2:
        return self._solver

    def _update(self, graph, values, stamps, remove, last=None) -> tuple[list[int], list[int]]:
        # last: refrozen factors are on old states, which would otherwise go to the top of the
        # Bayes tree, and every later step would re-eliminate down to them (measured: the
        # consumer flight's online run 5x slower)
        if last:
            groups = gtsam.KeyGroupMap()
            for key in last:
                groups.insert2(key, 1)
            result = self._solver.update(graph, values, remove, groups)
        else:
            result = self._solver.update(graph, values, remove)
        return list(result.getNewFactorsIndices()), list(result.getMarkedKeys())

    def all_values(self) -> gtsam.Values:
        """Each state as last solved (older states keep the value they had when newest)."""
        return self._solver.calculateEstimate()


class FixedLagBackend(_Backend):
    """gtsam's IncrementalFixedLagSmoother over ``lag_s`` seconds (it orders by time itself)."""

    def __init__(self, lag_s: float) -> None:
        super().__init__(gtsam.IncrementalFixedLagSmoother(lag_s, isam2_params()))

    def _isam2(self) -> gtsam.ISAM2:
        return self._solver.getISAM2()

    def _update(self, graph, values, stamps, remove, last=None) -> tuple[list[int], list[int]]:
        ts = gtsam.FixedLagSmootherKeyTimestampMap()
        for key, t in stamps.items():
            ts.insert((key, t / NS_PER_S))
        self._solver.update(graph, values, ts, remove)
        result = self._solver.getISAM2Result()
        return list(result.getNewFactorsIndices()), list(result.getMarkedKeys())

    def all_values(self) -> None:
        return None  # old states are marginalised out: start from the online states instead


__all__ = ["FixedLagBackend", "Isam2Backend", "isam2_params"]
