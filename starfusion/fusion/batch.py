"""The batch smoother: the whole keyframe graph solved by Gauss-Newton (QR), marginal covariances after.

Graph in, smoothed trajectory out. Each pass rebuilds every zenith-fix factor
at the last pass's estimate (``rebuilt_graph``); the first keeps the changes
of speed the fixes took out online, later ones take the centred change of the
estimate's own speed. Between passes the unmodelled vehicle acceleration is
estimated again from the fixes' residuals. The IMU intervals are
reintegrated with the whole flight's gyro calibration (and without the online
bias-walk widening unless ``manoeuvre_bias_walk`` is "both"). LM was measured
to crawl here: its damping fights the weakly observable bias/position mode.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, C, M, V, X, Z

from starfusion.fusion.config import GN_CONVERGED_M, GN_COST_RTOL, GN_ITERATIONS, GN_STEP_SCALES, FusionConfig
from starfusion.fusion.factors.imu_link import imu_factor
from starfusion.fusion.fixes import FixBuilder, SpeedRate
from starfusion.fusion.graph import KeyframeGraph
from starfusion.fusion.imu_model import ImuModel
from starfusion.fusion.types import KeyframeState, Trajectory, pose_cov_ecef
from starfusion.fusion.variance import VarianceComponent, estimate_variance_component
from starfusion.strapdown import so3_log


def rebuilt_graph(graph: KeyframeGraph, fixes: FixBuilder, imu: ImuModel, config: FusionConfig, values: gtsam.Values,
                  *, keep_walk: bool, speed: SpeedRate) -> tuple[gtsam.NonlinearFactorGraph, list[int]]:
    """The graph with every fix (and transport-rate) factor rebuilt at ``values`` -> (graph, keyframes with a fix).

    A fix the online gate refused is retried with the same gate against ``values``.
    keep_walk: keep the online bias walk's widening in manoeuvres in the IMU factors
    (reintegrated when the gyro was calibrated or the widening is dropped). The graph
    itself is returned where nothing is rebuilt.
    """
    drop_walk = not keep_walk and imu.widens_walk
    if not (graph.fix_meas or imu.calibrator is not None or drop_walk):
        return graph.factors, []
    out = gtsam.NonlinearFactorGraph()
    rebuilt = set(graph.fix_factor_index.values()) | set(graph.transport_factor_index.values())
    imu_factors = {}
    if imu.calibrator is not None or drop_walk:
        for k, i in graph.imu_factor_index.items():
            pim = imu.reintegrate(k, graph.t[k - 1], graph.t[k], values.atConstantBias(B(k - 1)), keep_walk)
            imu_factors[i] = imu_factor(k, pim)
    for i in range(graph.factors.size()):
        if i not in rebuilt:
            out.add(imu_factors.get(i, graph.factors.at(i)))
    use_fixes = config.ablations.use_fixes
    with_fix = []
    for k in sorted(graph.frames if use_fixes else graph.fix_meas):
        pose = values.atPose3(X(k))
        R, p = pose.rotation().matrix(), np.asarray(pose.translation())
        fm = fixes.measurement(k, graph.frames[k], R, p, np.asarray(values.atVector(V(k))), values.atConstantBias(B(k)),
                               values.atRot3(M(k)).matrix(), speed)
        if fm is None:
            continue
        refused_online = k not in graph.fix_factor_index and use_fixes
        if refused_online and not fixes.passes_gate(k, fm, p)[0]:
            continue
        f = fixes.accept(k, fm)
        if use_fixes:
            out.add(f)
            with_fix.append(k)
    for k in graph.transport_factor_index:
        f = fixes.transport(k)
        if f is not None:
            out.add(f)
    return out, with_fix


def gauss_newton(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, n_keyframes: int,
                 warn: Callable[[str], None], label: str = "smoothing") -> tuple[gtsam.Values, gtsam.Ordering]:
    """Gauss-Newton with QR from ``values``; a step that raises the cost is halved, down to 1/8.

    Ends after GN_ITERATIONS, or when no sampled position moves by GN_CONVERGED_M.
    """
    ordering = graph.orderingCOLAMD()
    err = graph.error(values)
    for _ in range(GN_ITERATIONS):
        bayes_tree = graph.linearize(values).eliminateMultifrontal(ordering, gtsam.EliminateQR)
        delta = bayes_tree.optimize()
        trial = values.retract(delta)
        err_trial = graph.error(trial)
        # a full step can overshoot where the Huber weights change within it (fixes whose
        # sigma the residuals just shrank): halve it, up to 1/8, before giving up
        full = delta
        for step in GN_STEP_SCALES:
            if np.isfinite(err_trial) and err_trial <= err:
                break
            delta = full.scale(step)
            trial = values.retract(delta)
            err_trial = graph.error(trial)
        if not np.isfinite(err_trial) or err_trial > err:  # no step that helps: keep
            if not err_trial <= err * (1.0 + GN_COST_RTOL):  # not merely converged (equal to rounding)
                warn(f"{label}: a Gauss-Newton step raised the cost ({err:.4g} -> {err_trial:.4g}) "
                     "even at 1/8 of it; kept the previous estimate")
            break
        values, err = trial, err_trial
        n = n_keyframes
        if max(np.max(np.abs(delta.at(X(k))[3:])) for k in range(0, n, max(1, n // 50))) < GN_CONVERGED_M:
            break
    return values, ordering


def vehicle_accel_from_residuals(graph: KeyframeGraph, keyframes: list[int], values: gtsam.Values) -> VarianceComponent | None:
    """The vehicle-acceleration variance from the fixes at ``keyframes``, against ``values``."""
    rows = []
    for k in keyframes:
        fm = graph.fix_meas[k]
        bias = values.atConstantBias(B(k))
        r = fm.residual_m(np.asarray(values.atPose3(X(k)).translation()), np.asarray(values.atVector(V(k))),
                          np.r_[bias.accelerometer(), bias.gyroscope()], values.atRot3(M(k)).matrix())
        rows.append((float(r @ r), fm.var_coef, fm.var_other + fm.var_along / 2.0))
    return estimate_variance_component(*np.array(rows).T) if rows else None


@dataclass(frozen=True)
class SmoothedCalibration:
    """The calibration states at the flight's end with their marginals from the final QR elimination.

    mount_cov_rad2: M(n-1) (camera side). accel_bias_m_s2 / accel_bias_cov_m2_s4: the accelerometer
    part of B(n-1), or of the turn-on bias C(n-1) in the Gauss-Markov model.
    """

    mount_rad: np.ndarray
    mount_cov_rad2: np.ndarray
    accel_bias_m_s2: np.ndarray
    accel_bias_cov_m2_s4: np.ndarray


def smooth(graph: KeyframeGraph, fixes: FixBuilder, imu: ImuModel, config: FusionConfig, values: gtsam.Values,
           warn: Callable[[str], None]) -> tuple[Trajectory, np.ndarray, float, VarianceComponent | None,
                                                 SmoothedCalibration]:
    """The whole flight smoothed from ``values`` -> (trajectory, mount misalignment rotvec, baro offset m,
    the vehicle acceleration from the residuals or None, the calibration states with their marginals)."""
    n = len(graph)
    imu.calibrate(None, force=True)  # the whole flight's gyro calibration
    keep_walk = config.bias_walk_in_manoeuvres == "both"
    estimate_va = config.estimate_vehicle_accel and config.ablations.use_fixes
    vehicle_accel = None
    with_fix: list[int] = []
    for i_pass in range(config.ablations.smoothing_passes):
        if i_pass > 0 and estimate_va:
            # the fixes' noise from their residuals against the last pass's whole-flight estimate
            va = vehicle_accel_from_residuals(graph, with_fix, values)
            if va is not None:
                fixes.vehicle_accel_var = va.variance
                vehicle_accel = va
        speed = fixes.online_speed_rates() if i_pass == 0 else fixes.centred_speed_rates(values)
        factors, with_fix = rebuilt_graph(graph, fixes, imu, config, values, keep_walk=keep_walk, speed=speed)
        values, ordering = gauss_newton(factors, values, n, warn)
    # Marginals from a QR elimination at the final estimate: each variable's marginal is a
    # conditional R (information R^T R). The Bayes tree's own marginalCovariance uses
    # Cholesky, which throws here; a fresh iSAM2 for its marginals was 10x slower.
    bayes_tree = factors.linearize(values).eliminateMultifrontal(ordering, gtsam.EliminateQR)

    def marginal_cov(key: int) -> np.ndarray:
        # R() is a view into the conditional's memory: copied while the conditional is alive
        # (read after it was freed, it was garbage now and then: "overflow in matmul", inf)
        conditional = bayes_tree.marginalFactor(key, gtsam.EliminateQR)
        R_inv = np.linalg.inv(np.array(conditional.R()))
        return R_inv @ R_inv.T

    states = []
    for k in range(n):
        pose = values.atPose3(X(k))
        R = pose.rotation().matrix()
        cov = marginal_cov(X(k))
        bias = values.atConstantBias(B(k))
        states.append(KeyframeState(
            t_ns=graph.t[k], position_ecef_m=np.asarray(pose.translation()), velocity_ecef_m_s=np.asarray(values.atVector(V(k))),
            ecef_R_body=R, accel_bias_m_s2=bias.accelerometer(), gyro_bias_rad_s=bias.gyroscope(),
            cov_position_ecef_m2=R @ cov[3:, 3:] @ R.T, frame_used=graph.frame_used[k], cov_pose_ecef=pose_cov_ecef(R, cov)))
    mount = so3_log(values.atRot3(M(n - 1)).matrix())
    bias_key = C(n - 1) if values.exists(C(n - 1)) else B(n - 1)
    bias_cov = marginal_cov(bias_key)  # accelerometer then gyro (ConstantBias's tangent)
    calibration = SmoothedCalibration(mount, marginal_cov(M(n - 1)), values.atConstantBias(bias_key).accelerometer(),
                                      bias_cov[:3, :3])
    return (Trajectory.from_states("smoothed", states), mount, float(values.atVector(Z(n - 1))[0]), vehicle_accel,
            calibration)


__all__ = ["SmoothedCalibration", "gauss_newton", "rebuilt_graph", "smooth", "vehicle_accel_from_residuals"]
