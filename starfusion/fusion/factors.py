"""The custom factors of the star-inertial graph (Earth-fixed frame, ITRS/ECEF).

Pose3 tangent order in GTSAM is (rotation, translation), both in the body
frame: ``T.retract([w, v])`` = ``(R Exp(w), p + R v)``. Each factor is a small
residual function with analytic Jacobians; everything else in the graph is a
built-in GTSAM factor. Only what GTSAM has no factor for lives here:

- ``gravity_link``: the IMU factor's gravitation variable equals the WGS84
  normal gravitation at the pose's position. This is the position-dependent
  gravity (and its gradient) an Earth-fixed graph needs; the built-in
  ``CombinedImuFactor`` takes gravity as a constant.
- ``camera_attitude``: a plate solution's Earth-fixed camera attitude,
  through an estimated camera-mount misalignment.
- ``baro_height``: barometric height with an unknown offset.
"""

from __future__ import annotations

import math

import gtsam
import numpy as np

from starfusion import earth

_GM = earth.WGS84_GM_M3_S2


def gravitation_and_gradient(p_ecef_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """WGS84 normal gravitation at p (exact) and its gradient (point-mass; J2 terms are 0.3 % of it)."""
    g = earth.normal_gravitation_ecef_m_s2(p_ecef_m)
    r = float(np.linalg.norm(p_ecef_m))
    u = p_ecef_m / r
    grad = -(_GM / r**3) * (np.eye(3) - 3.0 * np.outer(u, u))
    return g, grad


def _pose_parts(values: gtsam.Values, key: int) -> tuple[np.ndarray, np.ndarray]:
    pose = values.atPose3(key)
    return pose.rotation().matrix(), np.asarray(pose.translation())


def gravity_link(pose_key: int, gravity_key: int, sigma_m_s2: float) -> gtsam.CustomFactor:
    """Residual G - g(p): the gravitation variable of one IMU interval at the pose's position."""
    noise = gtsam.noiseModel.Isotropic.Sigma(3, sigma_m_s2)

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list[np.ndarray] | None) -> np.ndarray:
        R, p = _pose_parts(values, this.keys()[0])
        G = np.asarray(values.atPoint3(this.keys()[1]))
        g, grad = gravitation_and_gradient(p)
        if H is not None:
            H[0] = np.hstack((np.zeros((3, 3)), -grad @ R))
            H[1] = np.eye(3)
        return G - g

    return gtsam.CustomFactor(noise, [pose_key, gravity_key], error)


def camera_attitude(pose_key: int, mount_key: int, ecef_R_cam_measured: np.ndarray, body_R_cam_nominal: np.ndarray,
                    noise: gtsam.noiseModel.Base) -> gtsam.CustomFactor:
    """Residual Log(R_meas^T R_body R_bc0 M) in the camera frame (M: mount misalignment, camera side)."""
    Rm_T = np.asarray(ecef_R_cam_measured, dtype=np.float64).T.copy()
    Rbc0 = np.asarray(body_R_cam_nominal, dtype=np.float64)

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list[np.ndarray] | None) -> np.ndarray:
        R = values.atPose3(this.keys()[0]).rotation().matrix()
        M = values.atRot3(this.keys()[1]).matrix()
        Rbc = Rbc0 @ M
        E = Rm_T @ R @ Rbc
        r = gtsam.Rot3.Logmap(gtsam.Rot3(E))
        if H is not None:
            # right perturbations: R Exp(d) -> E Exp(Rbc^T d); M Exp(m) -> E Exp(m)
            Jinv = _so3_right_jacobian_inverse(r)
            H[0] = np.hstack((Jinv @ Rbc.T, np.zeros((3, 3))))
            H[1] = Jinv
        return r

    return gtsam.CustomFactor(noise, [pose_key, mount_key], error)


def _so3_right_jacobian_inverse(r: np.ndarray) -> np.ndarray:
    theta = float(np.linalg.norm(r))
    W = np.array([[0.0, -r[2], r[1]], [r[2], 0.0, -r[0]], [-r[1], r[0], 0.0]])
    if theta < 1e-8:
        return np.eye(3) + 0.5 * W
    return np.eye(3) + 0.5 * W + (1.0 / theta**2 - (1.0 + math.cos(theta)) / (2.0 * theta * math.sin(theta))) * (W @ W)


def baro_height(pose_key: int, offset_key: int, height_m: float, sigma_m: float) -> gtsam.CustomFactor:
    """Residual h(p) - (h_baro - offset): geodetic height of the pose against the baro height."""
    noise = gtsam.noiseModel.Isotropic.Sigma(1, sigma_m)

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list[np.ndarray] | None) -> np.ndarray:
        R, p = _pose_parts(values, this.keys()[0])
        b = float(values.atVector(this.keys()[1])[0])
        lat, lon, h = earth.geodetic_from_ecef(p)
        if H is not None:
            la, lo = math.radians(float(lat)), math.radians(float(lon))
            up = np.array([math.cos(la) * math.cos(lo), math.cos(la) * math.sin(lo), math.sin(la)])
            H[0] = np.hstack((np.zeros(3), up @ R))[None, :]
            H[1] = np.ones((1, 1))
        return np.array([float(h) - (height_m - b)])

    return gtsam.CustomFactor(noise, [pose_key, offset_key], error)


def fix_residual(E_h: np.ndarray, p: np.ndarray, p_fix0: np.ndarray, J: np.ndarray, v: np.ndarray, v0: np.ndarray,
                 b: np.ndarray, b0: np.ndarray, dm: np.ndarray) -> np.ndarray:
    """East/north of p - p_fix(v, b, M) for a fix linearised about (v0, b0, M0); dm = Log(M0^T M)."""
    return E_h.T @ (p - p_fix0) - J[:, 0:3] @ (v - v0) - J[:, 3:9] @ (b - b0) - J[:, 9:12] @ dm


def linearised_fix(pose_key: int, vel_key: int, bias_key: int, mount_key: int, p_fix0: np.ndarray, E_h: np.ndarray,
                   J: np.ndarray, v0: np.ndarray, b0: np.ndarray, M0: np.ndarray, noise) -> gtsam.CustomFactor:
    """Residual E_h^T (p - p_fix(v, b, M)) with the fix linearised about (v0, b0, M0).

    E_h: (3, 2) east/north unit vectors at the fix; J: (2, 12) d(fix east/north)
    / d(velocity, accel bias, gyro bias, mount rotation). The fix's own
    dependence on the state is small and smooth (m per m/s, km per mg), so a
    linearisation at the estimate is exact enough; the smoother rebuilds it.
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


def linearised_zenith_change(keys_i: tuple[int, int, int, int], keys_j: tuple[int, int, int, int], fix_i, fix_j,
                             E_h: np.ndarray, noise) -> gtsam.CustomFactor:
    """Residual E_h^T ((p_j - p_i) - (p_fix_j - p_fix_i)): displacement from the change of zenith (transport rate).

    keys_*: (pose, velocity, bias, mount) of the two keyframes; fix_*: their
    linearised fixes (``estimator._FixMeasurement``: p0, J, v0, b0, M0). The
    fixes' common body-fixed error cancels in the difference except where the
    attitude changed between them, which the two Jacobians keep.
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
