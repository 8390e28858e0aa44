"""Zenith fixes for every frame of a flight log (the single-frame baseline the fusion improves on).

The vertical for each frame comes from the accelerometer alone (mean specific
force over the exposure, rotated into the camera by the log's body ->
star_camera transform) or, for simulated logs, from the truth. The
accelerometer vertical is only right in unaccelerated motion: a turn or a
speed change tilts it by a/g (a 30 deg bank tilts it 30 deg), which is why
the fusion exists; such frames give fixes far off, with the stated sigma.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

from starfusion.errors import InputError
from starfusion.fix import FixOptions, ZenithFix, default_solver, zenith_fix
from starfusion.strapdown import accelerometer_vertical
from starfusion.timeutil import NS_PER_S

VERTICALS = ("accelerometer", "truth")
# 1 mg of accelerometer bias tilts the vertical by 206"; the default sigma of an
# accelerometer-only vertical at rest (docs/error_budget.md).
DEFAULT_ACCEL_SIGMA_UP_ARCSEC = 206.0
# A zenith fix says nothing about height: NavSatFix wants a finite variance, so a huge one.
UNKNOWN_ALTITUDE_VARIANCE_M2 = 1e12
FIX_LOG_METADATA = "starfusion.fix_log"  # metadata record written when every frame has been fixed


@dataclass(frozen=True)
class LogFixes:
    """One ``ZenithFix`` per frame, in frame order, and how the vertical was taken."""

    fixes: tuple[ZenithFix, ...]
    vertical: str
    sigma_up_arcsec: float

    @property
    def solved(self) -> int:
        return sum(f.ok for f in self.fixes)


def vertical_sigma_arcsec(vertical: str, sigma_up_arcsec: float | None = None) -> float:
    """The vertical's 1-sigma: as given, else 0 for the truth and 1 mg (206") for the accelerometer."""
    if sigma_up_arcsec is not None:
        return float(sigma_up_arcsec)
    return 0.0 if vertical == "truth" else DEFAULT_ACCEL_SIGMA_UP_ARCSEC


def accelerometer_up_body(log, t_ns: int, half_window_s: float) -> np.ndarray:
    """Unit vector opposite to gravity in the body frame: the mean specific force over the window
    (``strapdown.accelerometer_vertical``, no bias or acceleration known)."""
    imu = log.imu_body
    lo = np.searchsorted(imu.t_ns, int(t_ns - half_window_s * NS_PER_S))
    hi = np.searchsorted(imu.t_ns, int(t_ns + half_window_s * NS_PER_S), side="right")
    if hi - lo < 1:
        raise InputError(f"no IMU samples within {half_window_s} s of frame time {t_ns}: the log's /imu has a gap")
    up, g = accelerometer_vertical(imu.accel_body_m_s2[lo:hi].mean(axis=0))
    if g < 1.0:
        raise InputError(f"specific force {g:.2f} m/s^2 near {t_ns}: free fall, or /imu is not in m/s^2")
    return up


def camera_motion(log, frame, body_R_cam: np.ndarray):
    """The camera's rotation during ``frame``'s exposure from the gyro (``smear.CameraMotion``), or None
    when the log's IMU samples do not span the exposure.

    The path: the gyro's rate (linear between samples) integrated out from mid-exposure, rotated into
    the camera frame; no model of how the rate changes, so a roll into a turn or a gust is followed as
    it happened. Its error is the gyro's white noise, taken from the samples' second differences (smooth
    motion cancels there; vibration makes it conservative). Rate and its change at mid-exposure (a
    cubic fit over twice the exposure, with the fit's own sigmas) size the trail search; the fit's
    path places short trails, unless the samples show the fit does not follow them. The
    gyro's bias (< 0.01 deg/s for the grades simulated) is far below what changes a trail.
    """
    from starfusion.smear import CameraMotion

    exposure = frame.exposure_s if np.isfinite(frame.exposure_s) and frame.exposure_s > 0 else _DEFAULT_EXPOSURE_S
    imu = log.imu_body
    t_mid = int(frame.t_ns)
    half_ns = int(MOTION_WINDOW_EXPOSURES * 0.5 * exposure * NS_PER_S)
    lo = np.searchsorted(imu.t_ns, t_mid - half_ns)
    hi = np.searchsorted(imu.t_ns, t_mid + half_ns, side="right")
    if hi - lo < 5:
        return None
    t = (imu.t_ns[lo:hi] - t_mid) / NS_PER_S
    if t[0] > -0.5 * exposure or t[-1] < 0.5 * exposure:
        return None  # the samples stop inside the exposure
    gaps = np.diff(t)
    if float(np.max(gaps)) > max(0.1 * exposure, 3.0 * float(np.median(gaps))):
        return None  # a gap in the IMU stream: the path would be guessed
    w = imu.gyro_body_rad_s[lo:hi] @ body_R_cam  # camera frame: w_cam = body_R_cam^T w_body
    design = np.column_stack([t**k for k in range(_RATE_POLY_DEGREE + 1)])
    coef, *_ = np.linalg.lstsq(design, w, rcond=None)
    # white noise per sample from second differences: var(w[k+1] - 2 w[k] + w[k-1]) = 6 sigma^2
    sigma_sample = max(math.sqrt(float(np.mean(np.diff(w, n=2, axis=0) ** 2)) / 6.0), 1e-12)
    coef_cov = np.linalg.inv(design.T @ design)  # per sigma^2 of a sample
    dof = len(t) - design.shape[1]
    chi2 = np.sum((w - design @ coef) ** 2, axis=0) / sigma_sample**2
    rate_hz = 1.0 / float(np.median(gaps))
    # the smooth path and the 1-sigma of its light-mean offset from mid-exposure (what short trails need)
    tf = np.linspace(-0.5, 0.5, 4 * _PATH_ROWS + 1) * exposure
    smooth_path = gyro_path_cam_rad(tf, np.column_stack([tf**k for k in range(design.shape[1])]) @ coef, exposure)
    m = mean_offset_moments(exposure, design.shape[1])
    return CameraMotion(coef[0], exposure, coef[1], rate_sigma_rad_s=sigma_sample * math.sqrt(coef_cov[0, 0]),
                        accel_sigma_rad_s2=sigma_sample * math.sqrt(coef_cov[1, 1]),
                        path_cam_rad=gyro_path_cam_rad(t, w, exposure),
                        angle_random_walk_rad_rt_s=sigma_sample / math.sqrt(rate_hz),
                        smooth_path_cam_rad=smooth_path, smooth_offset_sigma_rad=sigma_sample * math.sqrt(m @ coef_cov @ m),
                        smooth_fits=bool(np.max(chi2) <= dof + _MISFIT_SIGMAS * math.sqrt(2.0 * dof)), source="gyro")


def mean_offset_moments(exposure_s: float, n_terms: int) -> np.ndarray:
    """m_k such that the attitude's mean over the exposure, from mid-exposure, is sum_k c_k m_k for a
    rate sum_k c_k t^k: m_k = integral of K(s) s^k, K(s) = sign(s) (T/2 - |s|) / T (zero for even k;
    T^2/24 for k = 1, T^4/320 for k = 3)."""
    h = 0.5 * exposure_s
    return np.array([0.0 if k % 2 == 0 else 2.0 / exposure_s * h ** (k + 2) / ((k + 1) * (k + 2)) for k in range(n_terms)])


# The rate over the fit's window as a cubic: a quadratic misplaces short trails in gusts of a 2 s
# period by ~3" (light-mean offset); a cubic by 0.1", for 0.7" of noise instead of 0.3" (tactical).
_RATE_POLY_DEGREE = 3


# The rate fit's misfit test: its chi-square over the window beyond this many sigmas of its own
# spread means the rate changed in a way it does not follow (a roll-in: 6x the noise, measured).
_MISFIT_SIGMAS = 5.0


# Rows of the integrated gyro path (the renderer's flights use as many).
_PATH_ROWS = 17
# Integration steps per path row (trapezoidal rate; the commutator of a turning rate is kept by composing).
_PATH_SUBSTEPS = 8


def gyro_path_cam_rad(t_s: np.ndarray, w_cam_rad_s: np.ndarray, exposure_s: float) -> np.ndarray:
    """(``_PATH_ROWS``, 3) rotation vectors from mid-exposure to equal times over the exposure, the
    rate samples (t_s from mid-exposure, spanning it) linear in between and integrated by composing
    small rotations outward from the middle."""
    from starfusion.strapdown import so3_exp, so3_log

    n_half = (_PATH_ROWS // 2) * _PATH_SUBSTEPS
    tf = np.linspace(-0.5, 0.5, 2 * n_half + 1) * exposure_s
    wf = np.column_stack([np.interp(tf, t_s, w_cam_rad_s[:, k]) for k in range(3)])
    dt = exposure_s / (2 * n_half)
    steps = so3_exp(0.5 * (wf[1:] + wf[:-1]) * dt)  # step k: from tf[k] to tf[k + 1]
    R = np.empty((2 * n_half + 1, 3, 3))
    R[n_half] = np.eye(3)
    for k in range(n_half, 2 * n_half):  # forward in time: R(t + dt) = R(t) Exp(w dt)
        R[k + 1] = R[k] @ steps[k]
    for k in range(n_half, 0, -1):  # backward: R(t - dt) = R(t) Exp(w dt)^T
        R[k - 1] = R[k] @ steps[k - 1].T
    path = so3_log(R[::_PATH_SUBSTEPS])
    path[_PATH_ROWS // 2] = 0.0
    return path


# The rate's fit spans this many exposures: longer averages the gyro's noise down, shorter follows
# gusts (flight in gusts, 0.5 s exposures: fixes of still frames 17 m RMS at 2x, 28 m at 4x).
MOTION_WINDOW_EXPOSURES = 2.0


def frame_options(log, t_ns: int, options: FixOptions) -> FixOptions:
    """``options`` with the air at the camera at ``t_ns``: the refraction of the stars scales with the
    pressure, and at 1 km it is 11 % below sea level's (a camera tilted 15 deg from the zenith: ~2" of
    zenith, 60 m). Pressure from /baro (interpolated), else the standard atmosphere at the GNSS height,
    else ``options`` as given; the temperature stays the options' (2 % of the refraction per 6 C)."""
    from starfusion.fix import Atmosphere

    air = options.atmosphere
    if air.pressure_hpa == 0:  # refraction switched off on purpose
        return options
    baro = getattr(log, "baro", None)
    if baro is not None and len(baro):
        p_hpa = float(np.interp(int(t_ns), baro.t_ns, baro.pressure_pa)) / 100.0
    elif len(log.gnss):
        h = float(np.interp(int(t_ns), log.gnss.t_ns, log.gnss.altitude_m))
        p_hpa = Atmosphere.standard_at_height(h).pressure_hpa
    else:
        return options
    if not np.isfinite(p_hpa) or not 0.0 < p_hpa <= 1200.0:
        return options
    return replace(options, atmosphere=replace(air, pressure_hpa=p_hpa))


# Above this body rate fix-log refuses the accelerometer's vertical: a turn's centripetal acceleration
# tilts it by speed x rate / g, unknown without the speed (before trails were solved, such frames
# were refused as unsolvable; gusts below it still exceed the 1 mg sigma at speed).
ACCELEROMETER_MAX_RATE_DEG_S = 0.5
# A log without exposure times is taken at the simulator's default.
_DEFAULT_EXPOSURE_S = 0.5
# The truth is sampled at 10 Hz: a frame farther than this from every sample lies outside the truth.
_TRUTH_MAX_GAP_S = 0.1


def _vertical_cam(log, frame, vertical: str, body_R_cam: np.ndarray) -> np.ndarray:
    """The zenith in the camera frame for one frame: from the simulator's truth or the accelerometer."""
    if vertical == "truth":
        from starfusion.sim.simulate import truth_at

        gap_ns = int(np.min(np.abs(log.truth.t_ns - int(frame.t_ns))))
        if gap_ns > _TRUTH_MAX_GAP_S * NS_PER_S:
            raise InputError(f"no /truth/state sample within {_TRUTH_MAX_GAP_S} s of the frame (nearest {gap_ns / NS_PER_S:.1f} s)")
        return truth_at(log, frame.t_ns)[3]
    half = 0.5 * (frame.exposure_s if np.isfinite(frame.exposure_s) else _DEFAULT_EXPOSURE_S)
    return body_R_cam.T @ accelerometer_up_body(log, frame.t_ns, half)


def fix_flight_log(
    log,
    *,
    vertical: str = "accelerometer",
    sigma_up_arcsec: float | None = None,
    options: FixOptions = FixOptions(),
    solver=None,
    progress: Callable[[str], None] | None = None,
    on_fix: Callable[[ZenithFix], None] | None = None,
) -> LogFixes:
    """Fix every frame of ``log`` (a ``FlightLog``); ``on_fix(fix)`` sees each as it is made (to stream it out)."""
    if vertical not in VERTICALS:
        raise InputError(f"vertical {vertical!r}: pass one of {', '.join(VERTICALS)}")
    if log.camera_info is None:
        raise InputError("the log has no /star_camera/camera_info: the camera intrinsics are needed for a fix")
    if vertical == "truth" and len(log.truth) == 0:
        raise InputError("vertical 'truth' needs a simulated log with /truth/state; pass vertical='accelerometer'")
    camera = log.camera_info.to_camera_model()
    body_R_cam = log.require_mounting().body_R_cam
    sigma_up_arcsec = vertical_sigma_arcsec(vertical, sigma_up_arcsec)
    solver = default_solver() if solver is None else solver
    if vertical == "truth":
        # the simulator's attitude at the frame's true time: no stamp error turns this vertical
        options = replace(options, time_sigma_s=0.0)
    fixes = []
    for frame in log.frames():
        fixes.append(fix_frame(log, frame, camera, body_R_cam, vertical=vertical, sigma_up_arcsec=sigma_up_arcsec,
                               solver=solver, options=options))
        if on_fix is not None:
            on_fix(fixes[-1])
        if progress:
            progress(f"fix-log: frame {frame.index + 1}/{log.n_frames}, {sum(f.ok for f in fixes)} fixed")
    return LogFixes(tuple(fixes), vertical, float(sigma_up_arcsec))


def fix_frame(log, frame, camera, body_R_cam: np.ndarray, *, vertical: str, sigma_up_arcsec: float, solver,
              options: FixOptions, use_gyro: bool = True) -> ZenithFix:
    """One frame of ``log`` fixed as ``fix_flight_log`` does (``options`` with the time sigma already set):
    the vertical, the air at the camera and the gyro's motion over the exposure (``use_gyro`` False: a
    still camera, the point-source detector, for comparison)."""
    try:
        up_cam = _vertical_cam(log, frame, vertical, body_R_cam)
    except InputError as exc:  # this frame has no vertical (an IMU gap, a truncated log): refused, not the run
        return ZenithFix(status="refused", reason=f"no vertical for this frame: {exc}", t_utc_ns=int(frame.t_ns))
    motion = camera_motion(log, frame, body_R_cam) if use_gyro or vertical == "accelerometer" else None
    if vertical == "accelerometer" and motion is not None:
        rate_deg_s = math.degrees(float(np.linalg.norm(motion.rate_cam_rad_s)))
        if rate_deg_s > ACCELEROMETER_MAX_RATE_DEG_S:
            return ZenithFix(status="refused", t_utc_ns=int(frame.t_ns), reason=(
                f"turning at {rate_deg_s:.1f} deg/s: the accelerometer's vertical is off by the turn's acceleration "
                "(speed x rate / g: 5 deg at 1 deg/s and 50 m/s), far beyond its 1 mg sigma; fuse the flight "
                "(starfusion smooth) or, for simulated logs, pass --vertical truth"))
    if not use_gyro:
        motion = None
    return zenith_fix(frame.image, frame.t_ns, camera, up_cam=up_cam, sigma_up_arcsec=sigma_up_arcsec, solver=solver,
                      options=frame_options(log, frame.t_ns, options), motion=motion)


def fixes_as_stream(fixes: LogFixes):
    """The solved fixes as a ``GnssStream`` (astronomical lat/lon, ENU covariance, no altitude)."""
    from starfusion.flightlog.types import GnssStream

    ok = [f for f in fixes.fixes if f.ok]
    cov = np.zeros((len(ok), 3, 3))
    for i, f in enumerate(ok):
        c = f.covariance_ne_m2
        cov[i, :2, :2] = [[c[1, 1], c[1, 0]], [c[0, 1], c[0, 0]]]  # N,E -> E,N
        cov[i, 2, 2] = UNKNOWN_ALTITUDE_VARIANCE_M2
    return GnssStream(
        t_ns=np.array([f.t_utc_ns for f in ok], dtype=np.int64),
        latitude_deg=np.array([f.latitude_deg for f in ok]),
        longitude_deg=np.array([f.longitude_deg for f in ok]),
        altitude_m=np.full(len(ok), np.nan),
        covariance_m2=cov,
        status=np.zeros(len(ok), dtype=np.int8),
        covariance_type=np.full(len(ok), 3, dtype=np.uint8),
        frame_id="star_camera",
        latitude_kind="astronomical",
    )
