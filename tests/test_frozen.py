"""Custom factors frozen for iSAM2 (starfusion.fusion.frozen)."""

from __future__ import annotations

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X, Z

from starfusion import earth
from starfusion.fusion.factors.baro_height import baro_height
from starfusion.fusion.backends import isam2_params
from starfusion.fusion.frozen import FrozenFactors, frozen, local_values

N = 40
FIX_SIGMA_M = 1000.0  # a zenith fix's horizontal sigma


def _track():
    """A 40 s straight leg at 100 m/s (ECEF poses), 1 km up."""
    E = earth.ecef_R_enu(45.0, 7.0)
    p0 = earth.ecef_from_geodetic(45.0, 7.0, 1000.0)
    return [gtsam.Pose3(gtsam.Rot3(E), p0 + E @ np.array([100.0 * k, 0.0, 0.0])) for k in range(N)], E


def _steps(prediction_error_m: float):
    """Per step: new factors (odometry, barometer, a position fix at the truth) and new values.

    Every pose is predicted ``prediction_error_m`` east of the truth; the fixes pull it back.
    """
    truth, E = _track()
    shift = E @ np.array([prediction_error_m, 0.0, 0.0])
    odo = gtsam.noiseModel.Diagonal.Sigmas(np.array([1e-5, 1e-5, 1e-5, 0.5, 0.5, 0.5]))
    fix = gtsam.noiseModel.Diagonal.Sigmas(np.array([1e-3, 1e-3, 1e-3, FIX_SIGMA_M, FIX_SIGMA_M, 1e4]))
    out = []
    for k, pose in enumerate(truth):
        g, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
        v.insert(X(k), gtsam.Pose3(pose.rotation(), np.asarray(pose.translation()) + shift))
        v.insert(Z(k), np.zeros(1))
        if k == 0:
            g.add(gtsam.PriorFactorVector(Z(0), np.zeros(1), gtsam.noiseModel.Isotropic.Sigma(1, 1.0)))
        else:
            g.add(gtsam.BetweenFactorPose3(X(k - 1), X(k), truth[k - 1].between(pose), odo))
            g.add(gtsam.BetweenFactorVector(Z(k - 1), Z(k), np.zeros(1), gtsam.noiseModel.Isotropic.Sigma(1, 0.01)))
        g.add(baro_height(X(k), Z(k), 1000.0, 1.0))
        g.add(gtsam.PriorFactorPose3(X(k), pose, fix))
        out.append((g, v))
    return out, truth


def _run(mode: str, prediction_error_m: float) -> np.ndarray:
    """mode: "python" (iSAM2 with the custom factors), "frozen" (FrozenFactors), "extrapolated" (frozen once, never again)."""
    isam = gtsam.ISAM2(isam2_params())
    steps, truth = _steps(prediction_error_m)
    follower = FrozenFactors()

    def update(graph, values, stamps, remove, last=None):
        result = isam.update(graph, values, remove)
        return list(result.getNewFactorsIndices()), list(result.getMarkedKeys())

    errors = []
    for k, (g, v) in enumerate(steps):
        if mode == "python":
            isam.update(g, v)
        elif mode == "frozen":
            follower.update(update, isam.getLinearizationPoint, g, v, {})
            theta = isam.getLinearizationPoint()
            for f, lin in follower._entries.values():  # the invariant: frozen where iSAM2 linearises
                assert lin.equals(local_values(lin.keys(), theta), 0.0), (k, f.keys())
        else:
            once = gtsam.NonlinearFactorGraph()
            for i in range(g.size()):
                f = g.at(i)
                once.add(frozen(f, local_values(f.keys(), v, isam.getLinearizationPoint())))
            isam.update(once, v)
        p = np.asarray(isam.calculateEstimatePose3(X(k)).translation())
        errors.append((np.linalg.norm(p - np.asarray(truth[k].translation())), float(earth.geodetic_from_ecef(p)[2]) - 1000.0))
    return np.asarray(errors)  # (3-D error m, height error m) per step


def test_frozen_factors_follow_isam2_relinearisation():
    """Every prediction 10 km east of the truth, the fixes at the truth: iSAM2 relinearises the poses
    (every 10th update, moves past 1 km). Frozen factors that follow it are always linearised where
    iSAM2 is, and give what iSAM2 gives with the Python factors themselves; frozen once, they give
    another estimate."""
    python = _run("python", 10e3)
    follows = _run("frozen", 10e3)
    once = _run("extrapolated", 10e3)
    # the same up to the second relinearisation; after it iSAM2's schedule is one update later
    # (the refreeze was an update of its own) and the two differ as two relinearisation times do
    np.testing.assert_allclose(follows[:18], python[:18], atol=1e-3)
    assert np.max(np.abs(follows[:, 1] - python[:, 1])) < 5.0
    assert np.max(np.abs(once[:18] - python[:18])) > 50.0  # never relinearised: another estimate


def test_frozen_factors_reach_isam2_without_their_callbacks():
    """iSAM2 gets LinearContainerFactors: a Python callback there sees (and copies) every value."""
    sizes = []

    def error(this, values, H):
        sizes.append(values.size())
        if H is not None:
            H[0] = np.zeros((1, 6))
        return np.zeros(1)

    isam = gtsam.ISAM2(isam2_params())
    follower = FrozenFactors()
    truth, _ = _track()

    def update(graph, values, stamps, remove, last=None):
        result = isam.update(graph, values, remove)
        return list(result.getNewFactorsIndices()), list(result.getMarkedKeys())

    for k, pose in enumerate(truth):
        g, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
        v.insert(X(k), pose)
        g.add(gtsam.PriorFactorPose3(X(k), pose, gtsam.noiseModel.Isotropic.Sigma(6, 1.0)))
        g.add(gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(1, 1.0), [X(k)], error))
        follower.update(update, isam.getLinearizationPoint, g, v, {})
    assert sizes and max(sizes) == 1  # each linearised once, on its own value
    factors_in_isam = isam.getFactorsUnsafe()
    assert not any(isinstance(factors_in_isam.at(i), gtsam.CustomFactor) for i in range(factors_in_isam.size()))


def test_local_values_prefers_new_values_then_the_linearisation_point():
    isam = gtsam.ISAM2(isam2_params())
    truth, _ = _track()
    g, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
    for k in (0, 1):
        v.insert(X(k), truth[2 * k])  # iSAM2 holds X(1) at truth[2]
        g.add(gtsam.PriorFactorPose3(X(k), truth[2 * k], gtsam.noiseModel.Isotropic.Sigma(6, 1.0)))
    isam.update(g, v)
    new = gtsam.Values()
    new.insert(X(1), truth[1])
    lin = local_values([X(0), X(1)], new, isam.getLinearizationPoint())
    assert lin.size() == 2
    assert np.allclose(np.asarray(lin.atPose3(X(1)).translation()), np.asarray(truth[1].translation()))
    assert np.allclose(np.asarray(lin.atPose3(X(0)).translation()), np.asarray(truth[0].translation()))
