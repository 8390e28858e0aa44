"""The zenith fix as a measurement of the state: where the stars put the vertical, given bias, velocity and mount.

A frame's plate solution gives the camera's Earth-fixed attitude; the
accelerometer over the exposure gives "up" in the body frame, once the
vehicle's own acceleration is taken out (``strapdown.accelerometer_vertical``).
Together: the direction of the local vertical in ECEF, i.e. latitude and
longitude. The vehicle acceleration is modelled as the turn of the velocity
(body rate x velocity, plus Coriolis) and, where one is seen, a change of
speed along the track; the rest is noise whose size is estimated from the
fixes' residuals (``variance.py``).

Why the fix cannot take its vertical from the estimate alone: in an
Earth-fixed graph the estimate's vertical is a function of its own position,
so such a "fix" returns that position (no information). Position comes from
the accelerometer's gravity direction, and that only up to the vehicle's
acceleration, which the IMU itself cannot tell apart from gravity.

Pure numpy (and ``starfusion.earth``); the graph factor that uses it is
``fusion.factors.zenith_fix``. Frames: docs/conventions.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from starfusion import earth
from starfusion.fusion.config import EARTH_RADIUS_M, MIN_EXPOSURE_S, TURN_MODEL_FRACTION
from starfusion.strapdown import accelerometer_vertical, so3_exp, so3_log

# finite-difference steps of the fix's Jacobian: velocity (m/s), bias (m/s^2, rad/s), mount (rad)
_STEP_VELOCITY = 0.1
_STEP_BIAS = 1e-4
_STEP_MOUNT = 1e-5
# STATE_COV blocks (the online prediction's joint covariance of pose, velocity, bias and mount)
STATE_COV_POSITION = slice(3, 6)  # the pose's tangent: body axes
STATE_COV_VELOCITY = slice(6, 9)
STATE_COV_ACCEL_BIAS = slice(9, 12)
STATE_COV_GYRO_BIAS = slice(12, 15)


@dataclass(frozen=True)
class FixMeasurement:
    """A zenith fix linearised at an estimate: p_fix(v, b, M) ~ p0 + E J (v - v0, b - b0, Log(M0^T M)).

    sigma_h: the white part per horizontal axis (m); sigma_h^2 = var_coef * sigma_a^2 +
    var_other, sigma_a the unmodelled vehicle acceleration. along_en, var_along: along the
    track only, a change of speed the correction (turn x velocity) cannot see.
    """

    p0: np.ndarray  # ECEF point of the fix
    E: np.ndarray  # (3, 2) east, north at the fix
    J: np.ndarray  # (2, 12) d(east, north) / d(velocity, accel bias, gyro bias, mount)
    v0: np.ndarray
    b0: np.ndarray
    M0: np.ndarray
    sigma_h: float
    var_coef: float = 0.0  # (m per m/s^2)^2
    var_other: float = 0.0  # m^2
    along_en: np.ndarray | None = None
    var_along: float = 0.0  # m^2

    @property
    def cov_en_m2(self) -> np.ndarray:
        """The fix's (east, north) covariance: sigma_h per axis plus the along-track part."""
        cov = self.sigma_h**2 * np.eye(2)
        if self.along_en is not None and self.var_along > 0.0:
            cov = cov + self.var_along * np.outer(self.along_en, self.along_en)
        return cov

    def residual_m(self, p: np.ndarray, v: np.ndarray, b6: np.ndarray, M: np.ndarray) -> np.ndarray:
        """East/north residual of the fix factor at a state (the factor's error, unwhitened)."""
        return fix_residual(self.E, p, self.p0, self.J, v, self.v0, b6, self.b0, so3_log(self.M0.T @ M))


def fix_residual(E_h: np.ndarray, p: np.ndarray, p_fix0: np.ndarray, J: np.ndarray, v: np.ndarray, v0: np.ndarray,
                 b: np.ndarray, b0: np.ndarray, dm: np.ndarray) -> np.ndarray:
    """East/north of p - p_fix(v, b, M) for a fix linearised about (v0, b0, M0); dm = Log(M0^T M)."""
    return E_h.T @ (p - p_fix0) - J[:, 0:3] @ (v - v0) - J[:, 3:9] @ (b - b0) - J[:, 9:12] @ dm


def gyro_rate_sigma(gyro_noise_rad_s_rt_hz: float, exposure_s: float) -> float:
    """The white noise of the gyro's mean rate over an exposure (rad/s)."""
    return gyro_noise_rad_s_rt_hz / math.sqrt(max(exposure_s, MIN_EXPOSURE_S))


def fix_point(ecef_R_cam: np.ndarray, f_body: np.ndarray, w_body: np.ndarray, ecef_R_body: np.ndarray,
              v_ecef: np.ndarray, b6: np.ndarray, mount_rotvec: np.ndarray, height_m: float,
              body_R_cam_nominal: np.ndarray, w_ec_cam: np.ndarray | None = None,
              speed_rate_m_s2: float = 0.0) -> tuple[np.ndarray, float, float]:
    """The zenith fix (ECEF point at ``height_m``) for a bias, velocity and mount -> (point, |up| m/s^2, |rate|).

    The vehicle's acceleration is the turn of its velocity, w_eb x v, with w_eb the
    body's rate relative to the Earth: from the gyro (w_body, less its bias and the
    Earth rate) or, given w_ec_cam, from the plates either side of the frame (camera
    axes); speed_rate_m_s2: a change of speed along the velocity.
    """
    W = earth.EARTH_RATE_ECEF_RAD_S
    R = ecef_R_body
    R_bc = body_R_cam_nominal @ so3_exp(mount_rotvec)
    w_eb = w_body - b6[3:] - R.T @ W if w_ec_cam is None else R_bc @ w_ec_cam
    a_ecef = np.cross(R @ w_eb, v_ecef) + 2.0 * np.cross(W, v_ecef)
    if speed_rate_m_s2:
        a_ecef = a_ecef + speed_rate_m_s2 * v_ecef / max(float(np.linalg.norm(v_ecef)), 1e-9)
    up_body, g_mag = accelerometer_vertical(f_body, accel_bias_m_s2=b6[:3], vehicle_accel_body_m_s2=R.T @ a_ecef)
    lat, lon = earth.latitude_longitude_of_direction(ecef_R_cam @ (R_bc.T @ up_body))
    return earth.ecef_from_geodetic(lat, lon, height_m), g_mag, float(np.linalg.norm(w_eb))


def rate_velocity_var(state_cov: np.ndarray | None, R: np.ndarray, body_R_cam: np.ndarray,
                      plate_rate_cov_cam: np.ndarray | None) -> float:
    """Per-axis variance (m^2/s^4) of d_rate x d_velocity, the fix correction's second-order part.

    E|a x b|^2 = tr(A) tr(B) - tr(A B) for independent zero-mean a, b; a third of it per axis.
    The rate's error is the plates' (camera axes) or, with the gyro's rate, its bias's (body).
    """
    if state_cov is None:
        return 0.0
    v, bg = STATE_COV_VELOCITY, STATE_COV_GYRO_BIAS
    cov_v = state_cov[v, v]  # ECEF
    if plate_rate_cov_cam is not None:
        Rc = R @ body_R_cam
        cov_w = Rc @ plate_rate_cov_cam @ Rc.T
    else:
        cov_w = R @ state_cov[bg, bg] @ R.T
    return max(float(np.trace(cov_w) * np.trace(cov_v) - np.trace(cov_w @ cov_v)), 0.0) / 3.0


def predicted_fix_sigma_h(fm: FixMeasurement, ecef_R_body: np.ndarray, state_cov: np.ndarray) -> float:
    """The prediction's sigma of a fix (both horizontal axes together): position, and velocity, bias and
    mount through the fix's Jacobian, from their joint covariance (pose, velocity, bias, mount; 18 x 18).

    The position's sigma alone was the gate once: in a turn the fix moves ~30 km per m/s of
    velocity error (R/g x rate), so after a turn without stars the gate refused the fixes
    that would have corrected the velocity (consumer MEMS tuning seed 8: 303 refused).
    """
    H = np.hstack((np.zeros((2, 3)), fm.E.T @ ecef_R_body, -fm.J))  # pose (rot, trans), v, bias, mount
    return math.sqrt(max(float(np.trace(H @ state_cov @ H.T)), 0.0))


def raw_fix_sigma_m(fm: FixMeasurement, ecef_R_body: np.ndarray, prior_cov: np.ndarray) -> float:
    """Per horizontal axis, the error of the first frame's fix built at zero velocity, bias and mount (the
    start's position): its white part, and the velocity, bias and mount priors (``prior_cov``, the
    start's joint covariance; its position block is ignored) through its Jacobian.

    The bias and mount alone were its sigma once (1 mg ~ 6 km, 0.1 deg ~ 11 km): a turn or a gust's
    wobble at the first frame puts the unknown velocity into it too (the turn term w x v; 1 deg/s x
    60 m/s is ~700 km), and a start in light turbulence was held 385 km off at 15 km (chi^2 790).
    """
    cov = np.array(prior_cov, dtype=np.float64)
    cov[STATE_COV_POSITION, :] = 0.0
    cov[:, STATE_COV_POSITION] = 0.0
    return math.hypot(fm.sigma_h, predicted_fix_sigma_h(fm, ecef_R_body, cov) / math.sqrt(2.0))


def linearise_fix(ecef_R_cam: np.ndarray, attitude_cov_cam_rad2: np.ndarray, exposure_s: float,
                  f_body: np.ndarray, w_body: np.ndarray, R: np.ndarray, p: np.ndarray, v: np.ndarray,
                  b6: np.ndarray, M_hat: np.ndarray, body_R_cam_nominal: np.ndarray, *,
                  gyro_noise_rad_s_rt_hz: float, accel_noise_m_s2_rt_hz: float, vehicle_accel_var: float,
                  plate_rate: tuple[np.ndarray, np.ndarray] | None = None, speed_rate_m_s2: float = 0.0,
                  state_cov: np.ndarray | None = None) -> FixMeasurement | None:
    """A frame's zenith fix linearised at the estimate (bias b6, velocity v, mount M_hat); None in free fall.

    f_body, w_body: the accelerometer and gyro over the exposure. plate_rate: the plates'
    rate (camera axes) and covariance, used for the turn where given. J carries the fix's
    dependence on velocity, bias and mount (finite differences at the estimate). sigma_h:
    the white part per horizontal axis (vehicle acceleration the correction misses,
    accelerometer noise over the exposure, plate noise). state_cov: online, the
    prediction's joint covariance: the correction's rate x velocity is bilinear and J holds
    it at the estimate, so its second-order part (rate error x velocity error) goes into
    sigma_h (from an unknown start with a consumer gyro's 0.5 deg/s bias not yet known, J_v
    alone claimed the velocity to 1 m/s within 5 s while it was 59 m/s off).
    """
    _, _, h = earth.geodetic_from_ecef(p)
    m0 = so3_log(M_hat)
    w_cam, w_cov = plate_rate if plate_rate is not None else (None, None)

    def point(dv=np.zeros(3), db=np.zeros(6), dm=np.zeros(3)):
        return fix_point(ecef_R_cam, f_body, w_body, R, v + dv, b6 + db, m0 + dm, float(h), body_R_cam_nominal,
                         w_cam, speed_rate_m_s2)

    p0, g_mag, rate = point()
    if g_mag < 1.0:
        return None
    E = earth.ecef_R_enu(*(float(x) for x in earth.geodetic_from_ecef(p0)[:2]))[:, :2]  # east, north at the fix
    J = np.zeros((2, 12))  # columns: velocity (3), bias acc+gyro (6), mount (3)
    for j in range(12):
        if 6 <= j < 9 and w_cam is not None:
            continue  # the plates' rate has no gyro bias in it
        d = [np.zeros(3), np.zeros(6), np.zeros(3)]
        which, i, step = (0, j, _STEP_VELOCITY) if j < 3 else (1, j - 3, _STEP_BIAS) if j < 9 else (2, j - 9, _STEP_MOUNT)
        d[which][i] = step
        J[:, j] = E.T @ (point(*d)[0] - p0) / step
    speed = float(np.linalg.norm(v))
    turn = rate * speed
    if w_cov is None:
        sw = gyro_rate_sigma(gyro_noise_rad_s_rt_hz, exposure_s)
    else:
        sw = math.sqrt(max(float(np.max(np.linalg.eigvalsh(w_cov))), 0.0))
    sa2 = (TURN_MODEL_FRACTION * turn) ** 2 + (sw * speed) ** 2  # the modelled part; the vehicle's own below
    sn = accel_noise_m_s2_rt_hz / math.sqrt(max(exposure_s, MIN_EXPOSURE_S))
    plate = math.sqrt(max(np.trace(attitude_cov_cam_rad2[:2, :2]) / 2.0, 0.0))
    coef = (EARTH_RADIUS_M / g_mag) ** 2
    other = coef * (sa2 + sn**2 + rate_velocity_var(state_cov, R, body_R_cam_nominal @ M_hat, w_cov)) \
        + (EARTH_RADIUS_M * plate) ** 2
    sig_h = math.sqrt(coef * vehicle_accel_var + other)
    along, var_along = None, 0.0
    v_en = E.T @ np.asarray(v)  # the 3-D velocity in the fix's plane: along its great circle
    if speed_rate_m_s2 and float(np.linalg.norm(v_en)) > 1.0:
        # the speed rate is taken out of the fix (its up vector and Jacobians near the truth)
        # and its whole size goes into the along-track sigma: the velocities' change of speed
        # carries the tilt the fix measures along the track, so such a fix says little there
        along = v_en / float(np.linalg.norm(v_en))
        var_along = coef * speed_rate_m_s2**2
    return FixMeasurement(p0, E, J, np.asarray(v, dtype=np.float64), b6, np.asarray(M_hat), sig_h, coef, other,
                          along, var_along)


__all__ = ["FixMeasurement", "fix_point", "fix_residual", "gyro_rate_sigma", "linearise_fix", "predicted_fix_sigma_h",
           "rate_velocity_var", "raw_fix_sigma_m"]
