"""ECEF-frame strapdown inertial navigation, and the SO(3) helpers it needs. Pure numpy.

State: position and velocity in ECEF (m, m/s) and attitude ``ecef_R_body``
(body -> ECEF). Inputs are *instantaneous* IMU samples, as sensor_msgs/Imu
carries them: specific force ``accel_body_m_s2`` and inertial angular rate
``gyro_body_rad_s`` (body w.r.t. inertial space, in body axes) at times
``t_s``. Body axes are whatever the IMU's are (starfusion's simulator uses
FRD: x forward, y right, z down).

Mechanization (ECEF, Groves ch. 5.2 / Savage):

- attitude: ``C_eb(k+1) = Rz(-w_ie T) C_eb(k) exp([phi_k]x)``, exact for the
  Earth-rate term; ``phi_k`` is the body rotation vector over the step from a
  4th-order Magnus formula ``T/6 (w0 + 4 wm + w1) + T^2/12 w0 x w1``
  (coning-compensated), with the mid-step rate from a cubic through the
  neighbouring samples;
- velocity and position: classical RK4 on
  ``r' = v, v' = C_eb f + gamma(r) - 2 w_ie x v - w_ie x (w_ie x r)``, with
  ``C_eb f`` at the step's start, middle and end (Simpson-consistent) and the
  gravitation ``gamma`` linearised about a reference point refreshed every
  100 m of travel (error < 1e-8 m/s^2).

Global error is 4th order in the sample interval; with clean 100 Hz samples
of a manoeuvring aircraft it stays below a millimetre and 0.01 arcsec over
ten minutes (tests/test_flight.py). The mid-step cubic uses one sample ahead,
so this batch integrator is non-causal by one sample.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from starfusion.earth import WGS84_OMEGA_RAD_S, GravityModel
from starfusion.errors import InputError

# --- SO(3) helpers -------------------------------------------------------------


def skew(v) -> np.ndarray:
    """Cross-product matrices (..., 3, 3) of vectors (..., 3): skew(a) @ b = a x b."""
    v = np.asarray(v, dtype=np.float64)
    z = np.zeros(v.shape[:-1])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return np.stack(
        (np.stack((z, -w, y), axis=-1), np.stack((w, z, -x), axis=-1), np.stack((-y, x, z), axis=-1)), axis=-2
    )


def so3_exp(rotvec) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of rotation vectors (axis x angle, rad), Rodrigues' formula."""
    v = np.asarray(rotvec, dtype=np.float64)
    theta2 = np.sum(v * v, axis=-1)
    theta = np.sqrt(theta2)
    small = theta < 1e-4
    safe = np.where(small, 1.0, theta)
    # Taylor series below 1e-4 rad: the next terms are < 1e-20.
    a = np.where(small, 1.0 - theta2 / 6.0 + theta2 * theta2 / 120.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta2 / 24.0 + theta2 * theta2 / 720.0, 2.0 * np.sin(0.5 * safe) ** 2 / (safe * safe))
    k = skew(v)
    return np.eye(3) + a[..., None, None] * k + b[..., None, None] * (k @ k)


def quat_wxyz_from_matrix(rot) -> np.ndarray:
    """Unit quaternions (..., 4), scalar first and w >= 0, of rotation matrices (..., 3, 3)."""
    m = np.asarray(rot, dtype=np.float64)
    tr = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    d0, d1, d2 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    s10, s20, s21 = m[..., 1, 0] + m[..., 0, 1], m[..., 2, 0] + m[..., 0, 2], m[..., 2, 1] + m[..., 1, 2]
    a21, a02, a10 = m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]
    # Each row is 4 q_i q (for i = w, x, y, z).
    cand = np.stack(
        (
            np.stack((1.0 + tr, a21, a02, a10), -1),
            np.stack((a21, 1.0 + 2 * d0 - tr, s10, s20), -1),
            np.stack((a02, s10, 1.0 + 2 * d1 - tr, s21), -1),
            np.stack((a10, s20, s21, 1.0 + 2 * d2 - tr), -1),
        ),
        axis=-2,
    )
    # Shepperd: take the row with the largest diagonal term, well conditioned for every rotation.
    diag = np.stack((tr, m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]), axis=-1)
    best = np.argmax(diag, axis=-1)
    q = np.take_along_axis(cand, best[..., None, None], axis=-2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0.0, -q, q)


def matrix_from_quat_wxyz(quat_wxyz) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of quaternions (w, x, y, z) (normalised first)."""
    q = np.asarray(quat_wxyz, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        (
            np.stack((1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)), -1),
            np.stack((2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)), -1),
            np.stack((2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)), -1),
        ),
        axis=-2,
    )


def so3_log(rot) -> np.ndarray:
    """Rotation vectors (..., 3) of rotation matrices, angle in [0, pi]; accurate for tiny angles."""
    q = quat_wxyz_from_matrix(rot)
    vec = q[..., 1:]
    s = np.linalg.norm(vec, axis=-1)
    angle = 2.0 * np.arctan2(s, q[..., 0])
    scale = np.where(s > 1e-12, angle / np.where(s > 1e-12, s, 1.0), 2.0 / np.maximum(q[..., 0], 1e-300))
    return vec * scale[..., None]


def rotation_angle_rad(a_R_b, a_R_b_other) -> np.ndarray:
    """Angle (rad) of the rotation between two estimates of the same rotation."""
    return np.linalg.norm(so3_log(np.swapaxes(np.asarray(a_R_b), -1, -2) @ np.asarray(a_R_b_other)), axis=-1)


# --- the accelerometer's vertical ------------------------------------------------------


def accelerometer_vertical(f_body_m_s2, *, accel_bias_m_s2=0.0, vehicle_accel_body_m_s2=0.0) -> tuple[np.ndarray, float]:
    """Unit vector opposite to gravity in the body frame, and its size, from the specific force.

    The accelerometer reads f = a - g (+ bias): at rest +g upward. Less its bias and the
    vehicle's own acceleration a (body axes), f is the reaction to gravity alone, so it points
    up. Every vertical from an accelerometer (the single-frame fixes, the fusion's fix factor,
    its first fix) is this function; the caller says what it knows of bias and acceleration.
    """
    up = np.asarray(f_body_m_s2, dtype=np.float64) - accel_bias_m_s2 - vehicle_accel_body_m_s2
    g = float(np.linalg.norm(up))
    return up / g, g


# --- strapdown -------------------------------------------------------------------


@dataclass(frozen=True)
class NavState:
    """One navigation state: position and velocity in ECEF, attitude body -> ECEF."""

    t_s: float
    position_ecef_m: np.ndarray
    velocity_ecef_m_s: np.ndarray
    ecef_R_body: np.ndarray

    def __post_init__(self) -> None:
        r = np.array(self.position_ecef_m, dtype=np.float64).reshape(-1)
        v = np.array(self.velocity_ecef_m_s, dtype=np.float64).reshape(-1)
        c = np.array(self.ecef_R_body, dtype=np.float64)
        if r.shape != (3,) or v.shape != (3,) or c.shape != (3, 3):
            raise InputError("NavState needs position_ecef_m (3,), velocity_ecef_m_s (3,) and ecef_R_body (3, 3)")
        if not (np.all(np.isfinite(r)) and np.all(np.isfinite(v)) and np.all(np.isfinite(c)) and math.isfinite(self.t_s)):
            raise InputError("NavState has NaN or infinite entries: pass finite ECEF metres, m/s and a rotation")
        if float(np.max(np.abs(c.T @ c - np.eye(3)))) > 1e-9 or np.linalg.det(c) < 0:
            raise InputError("NavState.ecef_R_body is not a rotation (orthonormal, det +1): pass body -> ECEF")
        for name, arr in (("position_ecef_m", r), ("velocity_ecef_m_s", v), ("ecef_R_body", c)):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        object.__setattr__(self, "t_s", float(self.t_s))


@dataclass(frozen=True)
class NavSolution:
    """Strapdown output at every input sample time (arrays, first axis time)."""

    t_s: np.ndarray
    position_ecef_m: np.ndarray
    velocity_ecef_m_s: np.ndarray
    ecef_R_body: np.ndarray


def _interp_weights(t: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lagrange weights (n-1, m) and node indices of a cubic (or lower) through the samples
    around each interval [t_k, t_k+1], evaluated at ``target[k]``."""
    n = t.size
    m = min(4, n)
    k = np.arange(n - 1)
    start = np.clip(k - 1, 0, n - m)
    idx = start[:, None] + np.arange(m)[None, :]
    nodes = t[idx]
    w = np.ones((n - 1, m))
    for j in range(m):
        for i in range(m):
            if i != j:
                w[:, j] *= (target - nodes[:, i]) / (nodes[:, j] - nodes[:, i])
    return w, idx


def _interp(values: np.ndarray, w: np.ndarray, idx: np.ndarray) -> np.ndarray:
    return np.einsum("km,kmc->kc", w, values[idx])


def _cumulative_product(mats: np.ndarray) -> np.ndarray:
    """P_k = M_0 M_1 ... M_k for (n, 3, 3), by a log-depth parallel scan."""
    p = mats.copy()
    d = 1
    while d < p.shape[0]:
        p[d:] = p[:-d] @ p[d:]
        d *= 2
    return p


def _rz(angle_rad: np.ndarray) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    z, o = np.zeros_like(c), np.ones_like(c)
    return np.stack((np.stack((c, -s, z), -1), np.stack((s, c, z), -1), np.stack((z, z, o), -1)), -2)


def _orthonormalise(rot: np.ndarray) -> np.ndarray:
    u, _, vt = np.linalg.svd(rot)
    return u @ vt


def _check_imu(t_s, accel_body_m_s2, gyro_body_rad_s):
    t = np.asarray(t_s, dtype=np.float64).reshape(-1)
    f = np.asarray(accel_body_m_s2, dtype=np.float64)
    w = np.asarray(gyro_body_rad_s, dtype=np.float64)
    if t.size < 2:
        raise InputError(f"need at least 2 IMU samples, got {t.size}")
    if f.shape != (t.size, 3) or w.shape != (t.size, 3):
        raise InputError(
            f"accel_body_m_s2 {f.shape} and gyro_body_rad_s {w.shape} must both be (n, 3) with n = len(t_s) = {t.size}"
        )
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(f)) and np.all(np.isfinite(w))):
        raise InputError("IMU samples contain NaN or infinity: pass finite s, m/s^2 and rad/s")
    if np.any(np.diff(t) <= 0.0):
        raise InputError("t_s must be strictly increasing (seconds)")
    return t, f, w


def integrate_strapdown(
    t_s,
    accel_body_m_s2,
    gyro_body_rad_s,
    initial: NavState,
    *,
    gravity: GravityModel = GravityModel(),
    gravity_refresh_m: float = 100.0,
) -> NavSolution:
    """Free-inertial ECEF strapdown through instantaneous IMU samples (see the module docstring).

    ``initial`` is the state at ``t_s[0]`` (its ``t_s`` must match). Samples
    may be unevenly spaced. Returns the state at every sample time.
    """
    t, f, w = _check_imu(t_s, accel_body_m_s2, gyro_body_rad_s)
    if abs(initial.t_s - t[0]) > 1e-9:
        raise InputError(f"initial.t_s = {initial.t_s} s must equal the first sample time t_s[0] = {t[0]} s")
    if not (math.isfinite(gravity_refresh_m) and gravity_refresh_m > 0.0):
        raise InputError("gravity_refresh_m must be a positive number of metres")
    n = t.size
    dt = np.diff(t)
    tk = t[:-1]

    # Body rates at quarter and mid steps, specific force at mid steps (cubic interpolation).
    wq, iq = _interp_weights(t, tk + 0.25 * dt)
    wm, im = _interp_weights(t, tk + 0.5 * dt)
    gyro_q = _interp(w, wq, iq)
    gyro_m = _interp(w, wm, im)
    accel_m = _interp(f, wm, im)
    w0, w1 = w[:-1], w[1:]
    h = dt[:, None]
    # 4th-order Magnus (rotation vector) over the full and the first half step.
    phi = h / 6.0 * (w0 + 4.0 * gyro_m + w1) + h * h / 12.0 * np.cross(w0, w1)
    hh = 0.5 * h
    phi_half = hh / 6.0 * (w0 + 4.0 * gyro_q + gyro_m) + hh * hh / 12.0 * np.cross(w0, gyro_m)

    # Attitude w.r.t. an inertial frame aligned with ECEF at t_s[0]: C_ib(k) = C_ib(0) prod exp(phi).
    steps = np.concatenate((initial.ecef_R_body[None], so3_exp(phi)), axis=0)
    c_ib = _cumulative_product(steps)
    c_ib = _orthonormalise(c_ib)
    omega = WGS84_OMEGA_RAD_S
    c_eb = _rz(-omega * (t - t[0])) @ c_ib
    c_eb_mid = _rz(-omega * (tk + 0.5 * dt - t[0])) @ c_ib[:-1] @ so3_exp(phi_half)

    a_node = np.einsum("kij,kj->ki", c_eb, f)
    a_mid = np.einsum("kij,kj->ki", c_eb_mid, accel_m)

    pos = np.empty((n, 3))
    vel = np.empty((n, 3))
    pos[0] = initial.position_ecef_m
    vel[0] = initial.velocity_ecef_m_s
    w2 = omega * omega
    refresh2 = gravity_refresh_m**2

    def linearise(r0):
        # Gravitation and its gradient (central differences, 10 m) at r0.
        step = 10.0
        pts = np.concatenate((r0[None], r0 + step * np.eye(3), r0 - step * np.eye(3)), axis=0)
        g = gravity.gravitation_ecef_m_s2(pts)
        grad = (g[1:4] - g[4:7]).T / (2.0 * step)  # grad[i, j] = d g_i / d r_j
        return g[0].tolist(), grad.tolist()

    rx, ry, rz = (float(x) for x in pos[0])
    vx, vy, vz = (float(x) for x in vel[0])
    (cx, cy, cz) = (rx, ry, rz)
    g0, gg = linearise(pos[0])
    a_node_l = a_node.tolist()
    a_mid_l = a_mid.tolist()
    dt_l = dt.tolist()

    for k in range(n - 1):
        if (rx - cx) ** 2 + (ry - cy) ** 2 + (rz - cz) ** 2 > refresh2:
            cx, cy, cz = rx, ry, rz
            g0, gg = linearise(np.array([rx, ry, rz]))
        hk = dt_l[k]
        an, am, a1 = a_node_l[k], a_mid_l[k], a_node_l[k + 1]

        def acc(px, py, pz, ux, uy, uz, sf):
            dx, dy, dz = px - cx, py - cy, pz - cz
            gx = g0[0] + gg[0][0] * dx + gg[0][1] * dy + gg[0][2] * dz
            gy = g0[1] + gg[1][0] * dx + gg[1][1] * dy + gg[1][2] * dz
            gz = g0[2] + gg[2][0] * dx + gg[2][1] * dy + gg[2][2] * dz
            # -2 w x v - w x (w x r) with w = (0, 0, omega)
            return (
                sf[0] + gx + 2.0 * omega * uy + w2 * px,
                sf[1] + gy - 2.0 * omega * ux + w2 * py,
                sf[2] + gz,
            )

        k1 = acc(rx, ry, rz, vx, vy, vz, an)
        h2 = 0.5 * hk
        r2 = (rx + h2 * vx, ry + h2 * vy, rz + h2 * vz)
        v2 = (vx + h2 * k1[0], vy + h2 * k1[1], vz + h2 * k1[2])
        k2 = acc(*r2, *v2, am)
        r3 = (rx + h2 * v2[0], ry + h2 * v2[1], rz + h2 * v2[2])
        v3 = (vx + h2 * k2[0], vy + h2 * k2[1], vz + h2 * k2[2])
        k3 = acc(*r3, *v3, am)
        r4 = (rx + hk * v3[0], ry + hk * v3[1], rz + hk * v3[2])
        v4 = (vx + hk * k3[0], vy + hk * k3[1], vz + hk * k3[2])
        k4 = acc(*r4, *v4, a1)
        s6 = hk / 6.0
        rx += s6 * (vx + 2.0 * v2[0] + 2.0 * v3[0] + v4[0])
        ry += s6 * (vy + 2.0 * v2[1] + 2.0 * v3[1] + v4[1])
        rz += s6 * (vz + 2.0 * v2[2] + 2.0 * v3[2] + v4[2])
        vx += s6 * (k1[0] + 2.0 * k2[0] + 2.0 * k3[0] + k4[0])
        vy += s6 * (k1[1] + 2.0 * k2[1] + 2.0 * k3[1] + k4[1])
        vz += s6 * (k1[2] + 2.0 * k2[2] + 2.0 * k3[2] + k4[2])
        pos[k + 1] = (rx, ry, rz)
        vel[k + 1] = (vx, vy, vz)

    return NavSolution(t_s=t.copy(), position_ecef_m=pos, velocity_ecef_m_s=vel, ecef_R_body=c_eb)
