"""The zenith fix as a factor: horizontal position, linearised in velocity, bias and mount at an estimate.

The measurement model is ``fusion.measurements.zenith_fix``; its dependence on
the state is small and smooth (m per m/s, km per mg), so a linearisation at
the estimate is exact enough, and the smoother rebuilds it at each pass.
Also the transport rate: the displacement between two frames from the change
of their zenith (an ablation in place of the fixes).
"""

from __future__ import annotations

import math

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, M, V, X

from starfusion.fusion.factors import robust
from starfusion.fusion.measurements.zenith_fix import FixMeasurement, fix_residual


def linearised_fix(pose_key: int, vel_key: int, bias_key: int, mount_key: int, p_fix0: np.ndarray, E_h: np.ndarray,
                   J: np.ndarray, v0: np.ndarray, b0: np.ndarray, M0: np.ndarray, noise) -> gtsam.CustomFactor:
    """Residual E_h^T (p - p_fix(v, b, M)) with the fix linearised about (v0, b0, M0).

    E_h: (3, 2) east/north unit vectors at the fix; J: (2, 12) d(fix east/north)
    / d(velocity, accel bias, gyro bias, mount rotation).
    """
    Jv, Jb, Jm = J[:, 0:3], J[:, 3:9], J[:, 9:12]
    M0_T = np.asarray(M0).T.copy()

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list[np.ndarray] | None) -> np.ndarray:
        keys = this.keys()
        pose = values.atPose3(keys[0])
        p = np.asarray(pose.translation())
        v = np.asarray(values.atVector(keys[1]))
        bias = values.atConstantBias(keys[2])
        b = np.r_[bias.accelerometer(), bias.gyroscope()]
        dm = np.asarray(gtsam.Rot3.Logmap(gtsam.Rot3(M0_T @ values.atRot3(keys[3]).matrix())))
        r = fix_residual(E_h, p, p_fix0, J, v, v0, b, b0, dm)
        if H is not None:
            H[0] = np.hstack((np.zeros((2, 3)), E_h.T @ pose.rotation().matrix()))
            H[1] = -Jv
            H[2] = -Jb
            H[3] = -Jm
        return r

    return gtsam.CustomFactor(noise, [pose_key, vel_key, bias_key, mount_key], error)


def fix_factor(k: int, fm: FixMeasurement, huber_k: float) -> gtsam.CustomFactor:
    """Keyframe k's fix on (X, V, B, M) with its covariance (isotropic, or with the along-track part); Huber loss."""
    base = gtsam.noiseModel.Isotropic.Sigma(2, fm.sigma_h) if fm.var_along <= 0.0 else \
        gtsam.noiseModel.Gaussian.Covariance(fm.cov_en_m2)
    return linearised_fix(X(k), V(k), B(k), M(k), fm.p0, fm.E, fm.J, fm.v0, fm.b0, fm.M0, robust(base, huber_k))


def linearised_zenith_change(keys_i: tuple[int, int, int, int], keys_j: tuple[int, int, int, int], fix_i, fix_j,
                             E_h: np.ndarray, noise) -> gtsam.CustomFactor:
    """Residual E_h^T ((p_j - p_i) - (p_fix_j - p_fix_i)): displacement from the change of zenith (transport rate).

    keys_*: (pose, velocity, bias, mount) of the two keyframes; fix_*: their linearised
    fixes (``FixMeasurement``: p0, J, v0, b0, M0). The fixes' common body-fixed error
    cancels in the difference except where the attitude changed between them, which the
    two Jacobians keep.
    """
    fixes = (fix_i, fix_j)
    Ms_T = [np.asarray(f.M0).T.copy() for f in fixes]
    d0 = E_h.T @ (fix_j.p0 - fix_i.p0)

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list[np.ndarray] | None) -> np.ndarray:
        keys = this.keys()
        r = -d0.copy()
        for n, (sign, f) in enumerate(((-1.0, fix_i), (1.0, fix_j))):
            pose = values.atPose3(keys[4 * n])
            v = np.asarray(values.atVector(keys[4 * n + 1]))
            bias = values.atConstantBias(keys[4 * n + 2])
            b = np.r_[bias.accelerometer(), bias.gyroscope()]
            dm = np.asarray(gtsam.Rot3.Logmap(gtsam.Rot3(Ms_T[n] @ values.atRot3(keys[4 * n + 3]).matrix())))
            Jv, Jb, Jm = f.J[:, 0:3], f.J[:, 3:9], f.J[:, 9:12]
            r += sign * (E_h.T @ np.asarray(pose.translation()) - Jv @ (v - f.v0) - Jb @ (b - f.b0) - Jm @ dm)
            if H is not None:
                H[4 * n] = sign * np.hstack((np.zeros((2, 3)), E_h.T @ pose.rotation().matrix()))
                H[4 * n + 1] = -sign * Jv
                H[4 * n + 2] = -sign * Jb
                H[4 * n + 3] = -sign * Jm
        return r

    return gtsam.CustomFactor(noise, [*keys_i, *keys_j], error)


def transport_factor(i: int, j: int, fm_i: FixMeasurement, fm_j: FixMeasurement, huber_k: float) -> gtsam.CustomFactor:
    """The transport rate between keyframes i and j: the two fixes' white parts are its noise."""
    sigma = math.sqrt(fm_j.sigma_h**2 + fm_i.sigma_h**2 + fm_j.var_along + fm_i.var_along)
    return linearised_zenith_change((X(i), V(i), B(i), M(i)), (X(j), V(j), B(j), M(j)), fm_i, fm_j, fm_j.E,
                                    robust(gtsam.noiseModel.Isotropic.Sigma(2, sigma), huber_k))


__all__ = ["fix_factor", "linearised_fix", "linearised_zenith_change", "transport_factor"]
