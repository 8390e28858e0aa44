"""Zenith fixes for every frame of a flight log (the single-frame baseline the fusion improves on).

The vertical for each frame comes from the accelerometer alone (mean specific
force over the exposure, rotated into the camera by the log's body ->
star_camera transform) or, for simulated logs, from the truth. The
accelerometer vertical is only right in unaccelerated motion: a turn or a
speed change tilts it by a/g (a 30 deg bank tilts it 30 deg), which is why
the fusion exists; such frames give fixes far off, with the stated sigma.
"""

from __future__ import annotations

from dataclasses import dataclass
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
    imu = log.imu
    lo = np.searchsorted(imu.t_ns, int(t_ns - half_window_s * NS_PER_S))
    hi = np.searchsorted(imu.t_ns, int(t_ns + half_window_s * NS_PER_S), side="right")
    if hi - lo < 1:
        raise InputError(f"no IMU samples within {half_window_s} s of frame time {t_ns}: the log's /imu has a gap")
    up, g = accelerometer_vertical(imu.accel_body_m_s2[lo:hi].mean(axis=0))
    if g < 1.0:
        raise InputError(f"specific force {g:.2f} m/s^2 near {t_ns}: free fall, or /imu is not in m/s^2")
    return up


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
    half = 0.5 * (frame.exposure_s if np.isfinite(frame.exposure_s) else 0.5)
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
    body_R_cam = log.transform("body", "star_camera").parent_R_child
    sigma_up_arcsec = vertical_sigma_arcsec(vertical, sigma_up_arcsec)
    solver = default_solver() if solver is None else solver
    fixes = []
    for frame in log.frames():
        try:
            up_cam = _vertical_cam(log, frame, vertical, body_R_cam)
        except InputError as exc:  # this frame has no vertical (an IMU gap, a truncated log): refused, not the run
            fixes.append(ZenithFix(status="refused", reason=f"no vertical for this frame: {exc}", t_utc_ns=int(frame.t_ns)))
        else:
            fixes.append(zenith_fix(frame.image, frame.t_ns, camera, up_cam=up_cam, sigma_up_arcsec=sigma_up_arcsec,
                                    solver=solver, options=options))
        if on_fix is not None:
            on_fix(fixes[-1])
        if progress:
            progress(f"fix-log: frame {frame.index + 1}/{log.n_frames}, {sum(f.ok for f in fixes)} fixed")
    return LogFixes(tuple(fixes), vertical, float(sigma_up_arcsec))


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
