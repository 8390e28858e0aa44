"""Star-inertial estimation on a GTSAM factor graph in the Earth-fixed frame (ITRS/ECEF).

States at keyframes (every solved frame, and at ``keyframe_interval_s`` across
gaps): pose ``X`` (ECEF <- body), velocity ``V`` (ECEF), IMU bias ``B`` and the
gravitation ``G`` acting over the following IMU interval. Between keyframes a
``CombinedImuFactorWithGravityVector`` (preintegration, bias random walk,
Coriolis and centrifugal terms of the rotating Earth) with ``G`` tied to the
WGS84 normal gravitation at the pose (``factors.gravity_link``), so gravity
follows the position and its gradient is in the Jacobians. With
``bias_model="gauss_markov"`` a chain ``C`` (the turn-on bias) and a pull
B - C per keyframe make the in-run bias a Gauss-Markov process (docs/fusion.md).

What each frame adds:
- ``fix`` factor (position): the zenith among the stars, with the vertical
  from the accelerometer over the exposure, corrected by the estimate's bias,
  Coriolis and the turn's centripetal acceleration (body rate x velocity).
  Its covariance includes the vehicle acceleration the correction does not
  model, estimated from the fixes' own residuals (``variance.py``; the
  configured ``vehicle_accel_sigma_m_s2`` is the start): that, not the stars,
  sets how much one fix says. Huber loss and a gate against wild fixes.
- ``attitude`` factor (coupling "tight"): the plate's Earth-fixed camera
  attitude through an estimated camera-mount misalignment ``M``.

Why the fix cannot take its vertical from the estimate alone: in an
Earth-fixed graph the estimate's vertical is a function of its own position,
so such a "fix" returns that position (no information). Position comes from
the accelerometer's gravity direction, and that only up to the vehicle's
acceleration, which the IMU itself cannot tell apart from gravity.

A barometric height factor (with an unknown offset) holds the vertical
channel, which stars and IMU alone cannot.
"""

from __future__ import annotations

import bisect
import collections
import dataclasses
import math
import time
import warnings
from dataclasses import dataclass, field
from typing import Callable, Sequence

import gtsam
import numpy as np
import scipy.linalg
from gtsam.symbol_shorthand import B, C, G, M, V, X, Z

from starfusion import earth
from starfusion.errors import InputError
from starfusion.fusion import factors
from starfusion.fusion.frozen import FrozenFactors
from starfusion.fusion.gyro_calibration import GyroScaleCalibrator, GyroScaleEstimate
from starfusion.fusion.variance import VarianceComponent, estimate_variance_component
from starfusion.strapdown import skew
from starfusion.fusion.preintegration import (  # noqa: F401 (re-exported)
    NS,
    ImuNoise,
    _imu_params,
    _ImuCursor,
    _interval_params,
    manoeuvre_bias_step_var,
    gauss_markov_pull_scale,
    keyframe_times,
    predict_state,
)

# The camera mount misalignment M(k) and the baro offset Z(k) are per-keyframe
# random walks (a mount that flexes a little, weather that drifts), not single
# global variables: a variable tied to every keyframe makes each iSAM2 update
# O(n), a chain keeps it O(1).
COUPLINGS = ("tight", "loose")
BIAS_MODELS = ("random_walk", "gauss_markov")
GYRO_CALIBRATION = ("auto", "on", "off")
FIX_RATES = ("plates", "gyro")
MANOEUVRE_BIAS_WALKS = ("auto", "online", "both", "off")
AUTO_GYRO_CALIBRATION_PPM = 1000.0  # "auto" calibrates gyros with a scale factor of this or more
AUTO_MANOEUVRE_WALK_PPM = 1000.0  # "auto" widens the bias walk for accelerometers with a scale factor of this or more
# the turn-on bias C's walk, per sqrt(correlation time), in GM sigmas: a chain for O(1) updates;
# 1e-3 (constant in effect) was measured to make the online estimate diverge from an unknown start
# (whitened Jacobians ~1e8 against a 30 km position prior)
BIAS_MEAN_WALK = 0.3
STAR_FLOW_FLOOR_ARCSEC = (1.5, 1.5, 8.0)  # camera x, y, boresight
STAR_FLOW_SMEAR_FRACTION = 0.05  # of the rotation between frames, 1-sigma
# online the vehicle acceleration is re-estimated every VA_EVERY fixes from the offsets of the
# last VA_WINDOW from their predictions (a flight leaves smooth air: it follows within minutes)
VA_EVERY = 30
VA_WINDOW = 600
# blocks of _state_cov's joint covariance: pose (rotation, translation; body), velocity (ECEF),
# bias (accelerometer, gyro; body), mount
STATE_COV_POSITION = slice(3, 6)  # the pose's tangent: body axes
STATE_COV_VELOCITY = slice(6, 9)
STATE_COV_ACCEL_BIAS = slice(9, 12)
STATE_COV_GYRO_BIAS = slice(12, 15)
# mean Earth radius: R/g turns an error of the vertical's acceleration into one of the fix
EARTH_RADIUS_M = 6_371_000.0
# online speed changes (``_speed_change_online``)
SPEED_WINDOW_S = 120.0
SPEED_MIN_SAMPLES = 30
SPEED_MAX_DIRECTION_RAD = 0.05


@dataclass(frozen=True)
class _FixMeasurement:
    """A zenith fix linearised at an estimate: p_fix(v, b, M) ~ p0 + E J (v - v0, b - b0, Log(M0^T M))."""

    p0: np.ndarray  # ECEF point of the fix
    E: np.ndarray  # (3, 2) east, north at the fix
    J: np.ndarray  # (2, 12) d(east, north) / d(velocity, accel bias, gyro bias, mount)
    v0: np.ndarray
    b0: np.ndarray
    M0: np.ndarray
    sigma_h: float  # white part, per horizontal axis (m)
    # sigma_h^2 = var_coef * sigma_a^2 + var_other: sigma_a the unmodelled vehicle acceleration
    var_coef: float = 0.0  # (m per m/s^2)^2
    var_other: float = 0.0  # m^2
    # along the track only: a change of speed the correction (turn x velocity) cannot see
    # (``_speed_change``); along_en is the unit track direction (east, north)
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
        return factors.fix_residual(self.E, p, self.p0, self.J, v, self.v0, b6, self.b0,
                                    _mount_rotvec(self.M0.T @ M))


class FusionWarning(UserWarning):
    """Something in the data the estimator worked around (gap, bad sample, rejected fix)."""


@dataclass(frozen=True)
class FrameObservation:
    """One solved frame: Earth-fixed camera attitude at the mid-exposure stamp.

    ecef_R_cam: ITRS <- camera (``ZenithFix.ecef_R_cam``). attitude_cov_cam_rad2:
    3x3 covariance of small rotations on the camera side (right-multiplied).
    """

    t_ns: int
    ecef_R_cam: np.ndarray
    attitude_cov_cam_rad2: np.ndarray
    exposure_s: float = 0.5
    stars_matched: int = 0


@dataclass(frozen=True)
class KnownState:
    """Position and velocity known at the start (ECEF), e.g. the last GNSS solution before it was lost."""

    position_ecef_m: np.ndarray
    velocity_ecef_m_s: np.ndarray
    position_sigma_m: float = 10.0
    velocity_sigma_m_s: float = 0.5


@dataclass(frozen=True)
class FusionConfig:
    """How the graph is built. Sigmas are 1-sigma."""

    imu_grade: str = "tactical"
    coupling: str = "tight"  # "tight": attitude + fix factors; "loose": fix factors only
    use_fixes: bool = True
    use_star_flow: bool = True  # relative rotation between consecutive frames from their stars
    use_star_trails: bool = True  # the rate during an exposure from its stars' smear (image frames only)
    use_transport_rate: bool = False  # displacement from the change of zenith (ablation; with use_fixes=False)
    # the gyro's scale factor and symmetric axis error from plate-to-plate rotations, applied as
    # estimated online and in full when smoothing (gyro_calibration.py). "auto": on for gyros
    # whose scale factor is 0.1 % or more (consumer MEMS: measured 351 -> 306 m), off for better
    # ones (tactical: better on 30 min, worse on the 1-2 h flights; docs/fusion.md)
    gyro_calibration: str = "auto"
    transport_rate_baseline_s: float = 30.0
    # the vehicle acceleration the fix's correction (turn x velocity) does not model: turbulence,
    # speed changes. With estimate_vehicle_accel the configured sigma is only the start: the
    # fixes' own residuals estimate it (variance.py), online and again when smoothing
    vehicle_accel_sigma_m_s2: float = 0.005
    estimate_vehicle_accel: bool = True
    # "random_walk": IMU bias as a random walk (widened for scale-factor errors); "gauss_markov":
    # the datasheet's bias instability as a Gauss-Markov process about an estimated turn-on bias
    bias_model: str = "random_walk"
    keyframe_interval_s: float = 1.0
    gravity_sigma_m_s2: float = 2e-4  # normal field vs the real one: anomalies, deflection ~5"
    baro_sigma_m: float = 1.0
    baro_offset_sigma_m: float = 100.0
    baro_drift_m_rt_s: float = 0.1
    # the camera-to-IMU mount's 1-sigma per axis before calibration: DESIGN.md's 0.1 deg (it was
    # 0.3 deg, three times the spec: the online sigma before the first turn was 35 km tactical
    # for a 12 km error, NEES 0.2-0.7 in the first 120 s of the tuning flights; now 0.8-2.3)
    mount_sigma_deg: float = 0.1
    mount_rw_arcsec_rt_s: float = 0.05
    # None: the raw first fix's own error, from the accelerometer's turn-on bias (with scale factor
    # and misalignment at 1 g) and the mount's tilt (``_raw_fix_sigma_m``: tactical 15 km, consumer
    # MEMS 75 km; 35 and 81 km with the 0.3 deg mount). It was 30 km for every grade, a third of a
    # consumer fix's error: online NEES 4.6 at the first fix of tuning seed 10
    initial_position_sigma_m: float | None = None
    initial_velocity_sigma_m_s: float = 100.0
    huber_k: float = 2.0
    fix_gate_sigma: float = 8.0
    attitude_gate_arcsec: float = 120.0
    attitude_floor_arcsec: float = 0.3
    frame_time_sigma_s: float = 0.002
    max_imu_gap_s: float = 0.05
    no_baro_height_sigma_m: float = 300.0
    # > 0: the online estimate from gtsam's IncrementalFixedLagSmoother over this
    # many seconds (measured slower than full iSAM2 here, so 0 = full iSAM2)
    fixed_lag_s: float = 0.0
    smoothing_passes: int = 2
    # online: iSAM2 keeps each factor linearised where it was added (its thresholds are 1000 on
    # every tangent component: it relinearises only km-scale moves); from an unknown start the
    # first seconds learn the gyro bias and move the attitude by degrees, and those points are
    # tens of km and mrad off. So the graph so far is solved again by Gauss-Newton (fix factors
    # rebuilt at the estimate, only past data) and iSAM2 restarts from it: every
    # online_relinearise_s until online_relinearise_dense_s after the start, then at every
    # doubling of that (240, 480, ... s). 0: never. Full iSAM2 only (fixed_lag_s = 0). Chosen on
    # the tuning flights: docs/fusion.md "Online re-solve"
    online_relinearise_s: float = 2.0
    online_relinearise_dense_s: float = 120.0
    # the body rate in the fix's vehicle acceleration (w x v): "plates", from the solved frames
    # around the fix where they are sharper than the gyro (centred when smoothing, extrapolated
    # from the two before online); "gyro": the gyro over the exposure. docs/fusion.md
    fix_rate: str = "plates"
    # a change of speed (thrust) is an acceleration along the track the fix's correction (turn x
    # velocity) does not model. Where the velocities change speed by more than the floor (online:
    # the prediction's, beyond its own bias and tilt), the fix takes it out and its along-track
    # sigma grows by it (``_speed_change``). False: every fix assumes a constant speed (ablation).
    # The floor keeps gusts to the fixes' noise (estimated, above): at 0.01 m/s^2 they dropped
    # the along-track information of many fixes (tuning seed 102 in 0.01 m/s^2 gusts: 181 m
    # smoothed, 112 m at 0.05, 174 m off)
    fix_speed_changes: bool = True
    speed_change_floor_m_s2: float = 0.05
    # the accelerometer's scale factor makes its effective bias step when the specific force
    # changes (a climb levelling off, a speed change) and stay stepped: the bias walk widens by
    # it (``preintegration.manoeuvre_bias_step_var``). "online": in the online estimate only,
    # the smoother keeps the datasheet walk; "both": the smoother too; "off": neither; "auto":
    # "online" for accelerometers whose scale factor is 0.1 % or more (consumer MEMS: online
    # pooled NEES 2.37 -> 1.26 on the tuning flights), else "off" (tactical: 1.37 -> 1.11, further
    # from 2, and no more accurate). A walk cannot say the step comes back with the same scale
    # factor: in the smoother it was more accurate but underconfident on the tuning flights
    # (docs/fusion.md "The accelerometer's scale factor in manoeuvres")
    manoeuvre_bias_walk: str = "auto"

    @property
    def bias_walk_in_manoeuvres(self) -> str:
        """``manoeuvre_bias_walk`` with "auto" resolved: "online", "both" or "off"."""
        if self.manoeuvre_bias_walk != "auto":
            return self.manoeuvre_bias_walk
        from starfusion.sim.imu import imu_grade

        return "online" if imu_grade(self.imu_grade).accel_scale_factor_ppm >= AUTO_MANOEUVRE_WALK_PPM else "off"

    @property
    def calibrates_gyro(self) -> bool:
        if self.gyro_calibration != "auto":
            return self.gyro_calibration == "on"
        from starfusion.sim.imu import imu_grade

        return imu_grade(self.imu_grade).gyro_scale_factor_ppm >= AUTO_GYRO_CALIBRATION_PPM

    def __post_init__(self) -> None:
        if self.coupling not in COUPLINGS:
            raise InputError(f"coupling {self.coupling!r}: pass one of {', '.join(COUPLINGS)}")
        if self.gyro_calibration not in GYRO_CALIBRATION:
            raise InputError(f"gyro_calibration {self.gyro_calibration!r}: pass one of {', '.join(GYRO_CALIBRATION)}")
        if self.fix_rate not in FIX_RATES:
            raise InputError(f"fix_rate {self.fix_rate!r}: pass one of {', '.join(FIX_RATES)}")
        if self.manoeuvre_bias_walk not in MANOEUVRE_BIAS_WALKS:
            raise InputError(f"manoeuvre_bias_walk {self.manoeuvre_bias_walk!r}: pass one of {', '.join(MANOEUVRE_BIAS_WALKS)}")
        if self.bias_model not in BIAS_MODELS:
            raise InputError(f"bias_model {self.bias_model!r}: pass one of {', '.join(BIAS_MODELS)}")
        if self.initial_position_sigma_m is not None and not (
                isinstance(self.initial_position_sigma_m, (int, float)) and 0 < self.initial_position_sigma_m < math.inf):
            raise InputError(f"FusionConfig.initial_position_sigma_m={self.initial_position_sigma_m!r}: pass a positive "
                             "number of metres, or None for the first fix's own error")
        for name in ("vehicle_accel_sigma_m_s2", "keyframe_interval_s", "gravity_sigma_m_s2", "baro_sigma_m",
                     "mount_sigma_deg", "initial_velocity_sigma_m_s", "online_relinearise_dense_s", "huber_k",
                     "transport_rate_baseline_s", "speed_change_floor_m_s2"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise InputError(f"FusionConfig.{name}={v!r}: pass a positive number")
        if not (isinstance(self.online_relinearise_s, (int, float)) and 0 <= self.online_relinearise_s < math.inf):
            raise InputError(f"online_relinearise_s={self.online_relinearise_s!r}: pass 0 (never) or seconds after the start")
        if not (self.fixed_lag_s >= 0):
            raise InputError(f"fixed_lag_s={self.fixed_lag_s}: pass 0 (full iSAM2) or a lag in seconds")


@dataclass(frozen=True)
class Trajectory:
    """Estimated states, one row per keyframe (ECEF). cov_position_ecef_m2: (N, 3, 3) marginal."""

    estimator: str
    t_ns: np.ndarray
    position_ecef_m: np.ndarray
    velocity_ecef_m_s: np.ndarray
    ecef_R_body: np.ndarray
    accel_bias_m_s2: np.ndarray
    gyro_bias_rad_s: np.ndarray
    cov_position_ecef_m2: np.ndarray
    frame_used: np.ndarray  # bool: a solved frame at this keyframe

    def __len__(self) -> int:
        return len(self.t_ns)


@dataclass(frozen=True)
class FusionResult:
    online: Trajectory | None
    smoothed: Trajectory | None
    mount_misalignment_rad: np.ndarray
    baro_offset_m: float
    warnings: tuple[str, ...]
    timing_s: dict[str, float] = field(default_factory=dict)
    frames_used: int = 0
    fixes_rejected: int = 0
    attitudes_rejected: int = 0
    flows_used: int = 0
    transport_factors: int = 0
    trails_used: int = 0
    # each trail factor's gyro bias (t_ns, rad/s, 3x3 covariance): to check it against the truth
    trail_biases: tuple = ()
    online_relinearisations: int = 0
    gyro_scale: GyroScaleEstimate | None = None
    # the unmodelled vehicle acceleration estimated from the fixes' residuals (None: not estimated)
    vehicle_accel_online: VarianceComponent | None = None
    vehicle_accel_smoothed: VarianceComponent | None = None

    @property
    def vehicle_accel(self) -> dict[str, VarianceComponent]:
        """The vehicle-acceleration estimates made, by estimator ("online", "smoothed")."""
        pairs = (("online", self.vehicle_accel_online), ("smoothed", self.vehicle_accel_smoothed))
        return {name: va for name, va in pairs if va is not None}


FrameSource = Callable[[int, np.ndarray | None], FrameObservation | None]


def _isam_params() -> gtsam.ISAM2Params:
    params = gtsam.ISAM2Params()
    params.setFactorization("QR")  # Cholesky throws on this badly scaled problem (gtsam 4.3)
    # Thresholds are on raw tangent deltas (rad, m, m/s): only km-scale moves of
    # an ECEF position need relinearising these smooth factors (it was O(n) per step).
    params.relinearizeSkip = 10
    params.setRelinearizeThreshold(1000.0)
    # The online estimate is the newest state, which every update re-eliminates. Back-substitution
    # into older states ("wildfire") would touch the whole track each step (each fix moves it a
    # little): O(n) per step, measured 2.6x the cost of a 40-min flight. Older states keep the
    # value they had when they were newest (their relinearisation is left to the smoother);
    # measured: the same online and smoothed accuracy on the tuning flights.
    params.setOptimizationParams(gtsam.ISAM2GaussNewtonParams(1e3))
    return params


def _enu_basis(p_ecef: np.ndarray) -> np.ndarray:
    lat, lon, _ = earth.geodetic_from_ecef(p_ecef)
    return earth.ecef_R_enu(float(lat), float(lon))


class StarInertialEstimator:
    """Incremental (iSAM2) estimator; ``smooth()`` re-optimises the whole graph afterwards."""

    def __init__(self, config: FusionConfig, imu, body_R_cam_nominal: np.ndarray, *, baro=None):
        self.cfg = config
        self.noise = ImuNoise.from_grade(config.imu_grade, config.bias_model)
        self._gyro_scale_error0 = self.noise.gyro_scale_error
        self.params = _imu_params(self.noise)
        self.R_bc0 = np.asarray(body_R_cam_nominal, dtype=np.float64)
        self.warnings: list[str] = []
        self._warned: set[str] = set()
        self.imu = _ImuCursor(np.asarray(imu.t_ns), np.asarray(imu.accel_body_m_s2), np.asarray(imu.gyro_body_rad_s),
                              config.max_imu_gap_s, self._warn)
        self.baro = baro  # (t_ns, height_m, sigma_m) arrays or None
        self.graph = gtsam.NonlinearFactorGraph()  # everything, for the batch smoother
        self.fix_factor_index: dict[int, int] = {}  # keyframe -> index in self.graph (rebuilt when smoothing)
        self.transport_factor_index: dict[int, int] = {}
        self._fix_meas: dict[int, _FixMeasurement] = {}
        self._gate_sigma_h: dict[int, float] = {}  # online position sigma each fix was gated with
        self.frames: dict[int, FrameObservation] = {}
        self.attitude_ok: set[int] = set()  # keyframes whose plate attitude was accepted
        self.t: list[int] = []
        self.frame_used: list[bool] = []
        self.pims: list = []
        if config.fixed_lag_s > 0:
            self.smoother = gtsam.IncrementalFixedLagSmoother(config.fixed_lag_s, _isam_params())
        else:
            self.smoother = None
        self.isam = gtsam.ISAM2(_isam_params())
        self._smooth_pass = -1  # the smoothing pass running (``_speed_change``)
        self._next_relinearise_s = config.online_relinearise_s
        self.relinearisations = 0
        self._prev_velocity: tuple[int, np.ndarray] | None = None
        self._speed_rate_online: dict[int, float] = {}  # keyframe -> what its fix took out online
        self._speed_rates: collections.deque[tuple[int, float]] = collections.deque()  # online (t_ns, m/s^2)
        self._frozen = FrozenFactors()
        self.online_rows: list[tuple] = []
        self.fixes_rejected = 0
        # the unmodelled vehicle acceleration's variance: the configured one until the fixes'
        # residuals estimate it (online every VA_EVERY fixes, again between smoothing passes)
        self.vehicle_accel_var = config.vehicle_accel_sigma_m_s2**2
        self.vehicle_accel_online: VarianceComponent | None = None
        self.vehicle_accel_smoothed: VarianceComponent | None = None
        self._va_samples: list[tuple[float, float, float]] = []  # (offset^2, coef, other) online
        self._smoothed_fixes: list[int] = []  # keyframes whose fix is in the smoother's graph
        self.attitudes_rejected = 0
        self.current: dict | None = None
        self.frame_index: list[int | None] = []
        self.flows_used = 0
        self.trail_biases: list[tuple[int, np.ndarray, np.ndarray]] = []  # (t_ns, gyro bias, 3x3 cov): what each said
        self.imu_factor_index: dict[int, int] = {}  # keyframe k -> index of the IMU factor (k-1, k) in self.graph
        # the mean specific force of the first interval and the last one accounted for (``_manoeuvre_bias_step``),
        # and each interval's bias-step variance (reused when the IMU factors are reintegrated)
        self._f_ref_body: np.ndarray | None = None
        self._f_prev_body: np.ndarray | None = None
        self._bias_step_var: dict[int, np.ndarray] = {}
        self._manoeuvre_walk = config.bias_walk_in_manoeuvres  # "auto" resolved once, not per keyframe
        self.gyro_cal = self._gyro_calibrator(imu) if config.calibrates_gyro else None

    # -- helpers ---------------------------------------------------------------------

    def _gyro_calibrator(self, imu) -> GyroScaleCalibrator:
        from starfusion.sim.imu import imu_grade

        g, nz = imu_grade(self.cfg.imu_grade), self.noise
        return GyroScaleCalibrator(
            np.asarray(imu.t_ns), np.asarray(imu.gyro_body_rad_s), self.R_bc0,
            scale_sigma=max(g.gyro_scale_factor_ppm * 1e-6, 1e-6), axis_sigma_rad=max(math.radians(g.axis_misalignment_deg), 1e-6),
            mount_sigma_rad=math.radians(self.cfg.mount_sigma_deg), turn_on_sigma_rad_s=nz.gyro_turn_on_sigma_rad_s,
            bias_rw_rad_s_rt_s=nz.gyro_bias_rw_rad_s_rt_s, gyro_noise_rad_s_rt_hz=nz.gyro_noise_rad_s_rt_hz,
            frame_time_sigma_s=self.cfg.frame_time_sigma_s, attitude_floor_rad=math.radians(self.cfg.attitude_floor_arcsec / 3600.0))

    def _calibrate_gyro(self, obs: FrameObservation | None, force: bool = False) -> None:
        """Feed a solved frame to the gyro calibration; after a long interval (a turn) or every 30, re-solve and apply.

        Only frames whose plate attitude the estimator accepted: a false match 2 deg off would
        otherwise be taken for scale factor (measured: 11 km of smoothed error on the test flight).
        """
        cal = self.gyro_cal
        if cal is None:
            return
        span_s = cal.add_frame(obs.t_ns, obs.ecef_R_cam, obs.attitude_cov_cam_rad2) if obs is not None else 0.0
        if not (force or span_s > 3.0 or (span_s > 0 and cal.intervals % 30 == 0)):
            return
        est = cal.solve()
        self.imu.gyro_S = est.S
        # what is left of the scale error after calibration goes into the turn noise (_interval_params)
        left = max(est.residual_scale_error, 2e-5)
        self.noise = dataclasses.replace(self.noise, gyro_scale_error=min(self._gyro_scale_error0, left))

    def _warn(self, message: str) -> None:
        key = message.split(" after ")[0] if message.startswith("IMU gap") else message
        self.warnings.append(message)
        if key not in self._warned or not message.startswith("IMU gap"):
            warnings.warn(message, FusionWarning, stacklevel=3)
        self._warned.add(key)

    def _baro_near(self, t_ns: int) -> tuple[float, float] | None:
        if self.baro is None or len(self.baro[0]) == 0:
            return None
        tb = self.baro[0]
        i = int(np.searchsorted(tb, t_ns))
        best = None
        for j in (i - 1, i):
            if 0 <= j < len(tb) and abs(int(tb[j]) - t_ns) <= 0.06 * NS:
                if best is None or abs(int(tb[j]) - t_ns) < abs(int(tb[best]) - t_ns):
                    best = j
        if best is None:
            return None
        return float(self.baro[1][best]), float(self.baro[2][best])

    def _exposure_imu(self, obs: FrameObservation) -> tuple[np.ndarray, np.ndarray] | None:
        """Mean specific force and rate over the frame's exposure."""
        half = int(0.5 * (obs.exposure_s if np.isfinite(obs.exposure_s) else 0.5) * NS)
        return self.imu.mean(obs.t_ns - half, obs.t_ns + half)

    def _fix_point(self, obs: FrameObservation, f: np.ndarray, w: np.ndarray, R: np.ndarray, v: np.ndarray,
                   b6: np.ndarray, mount_rotvec: np.ndarray, h: float,
                   w_ec_cam: np.ndarray | None = None, speed_rate_m_s2: float = 0.0) -> tuple[np.ndarray, float, float]:
        """Zenith fix (ECEF point at height h) for a given bias, velocity and mount: the measurement function.

        The vehicle's acceleration is taken as the turn of its velocity, w_eb x v, with w_eb the
        body's rate relative to the Earth: from the gyro (w, less its bias and the Earth rate) or,
        given w_ec_cam, from the plates on either side of the frame (camera axes). speed_rate_m_s2:
        a change of speed along the velocity (``_speed_change``).
        """
        W = earth.EARTH_RATE_ECEF_RAD_S
        R_bc = self.R_bc0 @ gtsam.Rot3.Expmap(mount_rotvec).matrix()
        w_eb = w - b6[3:] - R.T @ W if w_ec_cam is None else R_bc @ w_ec_cam
        a_ecef = np.cross(R @ w_eb, v) + 2.0 * np.cross(W, v)
        if speed_rate_m_s2:
            a_ecef = a_ecef + speed_rate_m_s2 * v / max(float(np.linalg.norm(v)), 1e-9)
        up = f - b6[:3] - R.T @ a_ecef
        g_mag = float(np.linalg.norm(up))
        up_cam = R_bc.T @ (up / g_mag)
        lat, lon = earth.latitude_longitude_of_direction(obs.ecef_R_cam @ up_cam)
        return earth.ecef_from_geodetic(lat, lon, h), g_mag, float(np.linalg.norm(w_eb))

    def _plate_rate(self, k: int, gyro_cam: np.ndarray | None = None,
                    gyro_bias_var: float = 0.0) -> tuple[np.ndarray, np.ndarray] | None:
        """The camera's rate relative to the Earth at keyframe k from the plates around it (camera axes).

        Centred (smoothing): the mean rate from k-1 to k+1. Online k+1 is not there yet: the
        rate from k-1 to k extrapolated to k with the change since k-2 -> k-1 (exact for a rate
        that changes linearly). The covariance propagates the plates' and adds the rate's bend
        between the two intervals (where it bends, as at a turn's start, a mean or an
        extrapolation is off by up to about that), less what the plates' own noise puts into
        the bend. None unless the three frames are solved with accepted attitudes, within 3 s,
        and the result beats the gyro over the exposure. In steady flight and turns it is ~10x
        sharper (tactical: ~6e-6 rad/s about the boresight against 6e-5), and times a 60 m/s
        velocity the gyro's noise alone is ~0.4 mrad (2.4 km) of vertical per fix.
        gyro_cam: the gyro's rate over the exposure (less the estimated bias, camera axes); an
        extrapolation more than 3 sigma of the gyro's noise and its bias's uncertainty
        (gyro_bias_var, rad^2/s^2, the largest of the bias marginal) from it is not used (a turn
        that starts within the last interval bends the rate after the plates saw it). Without the
        bias's uncertainty a consumer gyro's 0.5 deg/s turn-on bias refused the plates' rate for
        the first minutes, and the biased gyro rate went into the fix.
        """
        i0, i1, i2 = (k - 1, k, k + 1) if k + 1 in self.frames else (k - 2, k - 1, k)
        fr = [self.frames.get(i) for i in (i0, i1, i2)]
        if any(o is None for o in fr) or not {i0, i1, i2} <= self.attitude_ok:
            return None
        a, c, b = fr
        dt_a, dt_b = (c.t_ns - a.t_ns) / NS, (b.t_ns - c.t_ns) / NS
        if not (dt_a > 0.0 and dt_b > 0.0 and dt_a + dt_b <= 3.0):
            return None

        def rate(R0: np.ndarray, R1: np.ndarray, dt: float) -> np.ndarray:
            return np.asarray(gtsam.Rot3.Logmap(gtsam.Rot3(R0.T @ R1))) / dt

        w_a, w_b = rate(a.ecef_R_cam, c.ecef_R_cam, dt_a), rate(c.ecef_R_cam, b.ecef_R_cam, dt_b)
        ca, cc, cb = (np.asarray(o.attitude_cov_cam_rad2) for o in (a, c, b))
        if i1 == k:  # centred: (w_a dt_a + w_b dt_b) / (dt_a + dt_b), the rotation a -> b over its time
            w = rate(a.ecef_R_cam, b.ecef_R_cam, dt_a + dt_b)
            coef = np.array([1.0, 0.0, 1.0]) / (dt_a + dt_b)
            bend_gain = 0.5
        else:  # extrapolated from the middle of b's interval to its end
            lam = dt_b / (dt_a + dt_b)
            w = (1.0 + lam) * w_b - lam * w_a
            coef = np.array([lam / dt_a, (1.0 + lam) / dt_b + lam / dt_a, (1.0 + lam) / dt_b])
            bend_gain = 1.0
        plates = coef[0] ** 2 * ca + coef[1] ** 2 * cc + coef[2] ** 2 * cb
        bend2 = bend_gain**2 * float(np.sum((w_b - w_a) ** 2))
        noise2 = bend_gain**2 * float(np.trace(ca / dt_a**2 + cb / dt_b**2 + cc * (1.0 / dt_a + 1.0 / dt_b) ** 2))
        jitter = math.sqrt(2.0) * self.cfg.frame_time_sigma_s * float(np.linalg.norm(w)) / (dt_a + dt_b)
        cov = plates + (jitter**2 + max(bend2 - noise2, 0.0)) * np.eye(3)
        sg = self._gyro_rate_sigma(self.frames[k].exposure_s)
        if np.max(np.linalg.eigvalsh(cov)) >= sg**2:
            return None
        if i1 != k and (gyro_cam is None or np.linalg.norm(w - gyro_cam) > 3.0 * math.sqrt(sg**2 + gyro_bias_var)):
            return None
        return w, cov

    def _gyro_rate_sigma(self, exposure_s: float) -> float:
        """The white noise of the gyro's mean rate over an exposure (rad/s)."""
        return self.noise.gyro_noise_rad_s_rt_hz / math.sqrt(max(exposure_s, 0.05))

    def _fix_measurement(self, k: int, obs: FrameObservation, R: np.ndarray, p: np.ndarray, v: np.ndarray, bias,
                         M_hat: np.ndarray, state_cov: np.ndarray | None = None,
                         values: gtsam.Values | None = None) -> "_FixMeasurement | None":
        """Keyframe k's zenith fix linearised at the estimate (bias, velocity, mount): the measurement function.

        The vertical is the accelerometer's over the exposure minus the
        estimate's bias, Coriolis and centripetal (body rate x velocity; the rate
        from the plates around the frame where they are sharper, ``_plate_rate``)
        terms, so the fix is a function of bias, velocity and mount: J carries that
        dependence (finite differences at the estimate). sigma_h: its white
        part per horizontal axis (vehicle acceleration the correction misses,
        accelerometer noise over the exposure, plate noise).

        state_cov: online, the prediction's joint covariance (``_state_cov``). The correction's
        rate x velocity is bilinear, and J holds it at the estimate: its second-order part (rate
        error x velocity error) goes into sigma_h. From an unknown start (velocity 0 +- 100 m/s)
        with a consumer gyro's 0.5 deg/s bias not yet known, J_v alone claimed the velocity to
        1 m/s within 5 s while it was 59 m/s off (tuning seed 10).

        values: smoothing, the last pass's estimate (for the change of speed). A change of speed
        where the velocities show one is taken out too, with an along-track sigma (``_speed_change``).
        """
        m = self._exposure_imu(obs)
        if m is None:
            return None
        f, w = m
        _, _, h = earth.geodetic_from_ecef(p)
        b6 = np.r_[bias.accelerometer(), bias.gyroscope()]
        m0 = np.asarray(gtsam.Rot3.Logmap(gtsam.Rot3(M_hat)))
        plate_rate = None
        if self.cfg.fix_rate == "plates":
            gyro_cam = (self.R_bc0 @ M_hat).T @ (w - b6[3:] - R.T @ earth.EARTH_RATE_ECEF_RAD_S)
            bg = STATE_COV_GYRO_BIAS
            bg_var = 0.0 if state_cov is None else float(np.max(np.linalg.eigvalsh(state_cov[bg, bg])))
            plate_rate = self._plate_rate(k, gyro_cam, bg_var)
        w_cam, w_cov = plate_rate if plate_rate is not None else (None, None)
        speed_rate = self._speed_change(k, values, v, R, state_cov) if self.cfg.fix_speed_changes else 0.0
        p0, g_mag, rate = self._fix_point(obs, f, w, R, v, b6, m0, float(h), w_cam, speed_rate)
        if g_mag < 1.0:
            return None
        E = _enu_basis(p0)[:, :2]  # east, north at the fix
        J = np.zeros((2, 12))  # columns: velocity (3), bias acc+gyro (6), mount (3)
        for j, (step, which) in enumerate([(0.1, "v")] * 3 + [(1e-4, "b")] * 6 + [(1e-5, "m")] * 3):
            if which == "b" and j >= 6 and w_cam is not None:
                continue  # the plates' rate has no gyro bias in it
            dv, db, dm = np.zeros(3), np.zeros(6), np.zeros(3)
            {"v": dv, "b": db, "m": dm}[which][(j if j < 3 else j - 3 if j < 9 else j - 9)] = step
            pj = self._fix_point(obs, f, w, R, v + dv, b6 + db, m0 + dm, float(h), w_cam, speed_rate)[0]
            J[:, j] = E.T @ (pj - p0) / step
        re = EARTH_RADIUS_M
        speed = float(np.linalg.norm(v))
        turn = rate * speed
        if w_cov is None:
            sw = self._gyro_rate_sigma(obs.exposure_s)
        else:
            sw = math.sqrt(max(float(np.max(np.linalg.eigvalsh(w_cov))), 0.0))
        sa2 = (0.05 * turn) ** 2 + (sw * speed) ** 2  # the modelled part; the vehicle's own below
        sn = self.noise.accel_noise_m_s2_rt_hz / math.sqrt(max(obs.exposure_s, 0.05))
        plate = math.sqrt(max(np.trace(obs.attitude_cov_cam_rad2[:2, :2]) / 2.0, 0.0))
        coef = (re / g_mag) ** 2
        other = coef * (sa2 + sn**2 + _rate_velocity_var(state_cov, R, self.R_bc0 @ M_hat, w_cov)) + (re * plate) ** 2
        sig_h = math.sqrt(coef * self.vehicle_accel_var + other)
        along, var_along = None, 0.0
        v_en = E.T @ np.asarray(v)  # the 3-D velocity in the fix's plane: along its great circle
        if speed_rate and float(np.linalg.norm(v_en)) > 1.0:
            # the speed rate is taken out of the fix (its up vector and Jacobians near the truth)
            # and its whole size goes into the along-track sigma: the velocities' change of speed
            # carries the tilt the fix measures along the track, so such a fix says little there
            along = v_en / float(np.linalg.norm(v_en))
            var_along = coef * speed_rate**2
        return _FixMeasurement(p0, E, J, np.asarray(v, dtype=np.float64), b6, np.asarray(M_hat), sig_h, coef, other,
                               along, var_along)

    def _speed_change(self, k: int, values: gtsam.Values | None, v: np.ndarray, R: np.ndarray,
                      state_cov: np.ndarray | None) -> float:
        """Keyframe k's rate of change of speed (m/s^2) where the velocities show one, else 0.

        The fix's correction (turn x velocity) assumes a constant speed. A fixed-wing's 0.5 m/s^2
        speed change (thrust) breaks that by 300 km of fix along the track; in a turn the fix's
        velocity Jacobian (~30 km per m/s) let it through as ~10 m/s of velocity error (consumer
        MEMS tuning seed 10, the same with an error-free IMU). Smoothing (values): the centred
        change of speed k-1 -> k+1 of the last pass's estimate; the first pass keeps the online
        one (the online estimates' velocities jump where fixes moved them, and a fix accepted
        online as a speed change must not come back as a constant-speed fix 300 km off). Online
        (state_cov, the prediction's): ``_speed_change_online``.
        """
        if values is None:
            if state_cov is None:
                return 0.0
            self._speed_rate_online[k] = self._speed_change_online(k, v, R, state_cov)
            return self._speed_rate_online[k]
        if self._smooth_pass < 1:
            return self._speed_rate_online.get(k, 0.0)
        if k < 1 or k + 1 >= len(self.t):
            return 0.0
        if not (values.exists(V(k - 1)) and values.exists(V(k + 1))):
            return 0.0
        s = (float(np.linalg.norm(values.atVector(V(k + 1)))) - float(np.linalg.norm(values.atVector(V(k - 1))))) \
            / ((self.t[k + 1] - self.t[k - 1]) / NS)
        return s if abs(s) > self.cfg.speed_change_floor_m_s2 else 0.0

    def _speed_change_online(self, k: int, v: np.ndarray, R: np.ndarray, state_cov: np.ndarray) -> float:
        """Online: the prediction's change of speed since keyframe k-1 less its median over the last
        SPEED_WINDOW_S (m/s^2), where that is beyond 3 sigma of the prediction's bias and tilt along
        the track and the floor; else 0.

        The prediction's change of speed also carries its accelerometer bias and tilt (position)
        error along the track, which the estimate can be sure of wrongly: taken as it is, it
        fired all through tuning seed 10's cruise and the fixes lost the track (online NEES
        37 -> 103). A change of thrust is a pulse against that slow part, so the median of the
        window is taken off. Not with fewer than SPEED_MIN_SAMPLES frames in it, nor while the track's
        direction is worse than SPEED_MAX_DIRECTION_RAD (the rate would go along the wrong line).
        """
        speed = float(np.linalg.norm(v))
        if self._prev_velocity is None or speed < 1.0:
            return 0.0
        t_prev, v_prev = self._prev_velocity
        s = (speed - float(np.linalg.norm(v_prev))) / ((self.t[k] - t_prev) / NS)
        hist = self._speed_rates
        hist.append((self.t[k], s))
        while hist[0][0] < self.t[k] - int(SPEED_WINDOW_S * NS):
            hist.popleft()
        if len(hist) < SPEED_MIN_SAMPLES:
            return 0.0
        dir_sigma = math.sqrt(max(float(np.trace(state_cov[STATE_COV_VELOCITY, STATE_COV_VELOCITY])), 0.0) / 2.0) / speed
        if dir_sigma > SPEED_MAX_DIRECTION_RAD:
            return 0.0
        u = R.T @ (np.asarray(v) / speed)  # the track, body axes (the pose's and bias's tangents)
        tilt = earth.STANDARD_GRAVITY_M_S2 / EARTH_RADIUS_M
        var = u @ state_cov[STATE_COV_ACCEL_BIAS, STATE_COV_ACCEL_BIAS] @ u \
            + tilt**2 * (u @ state_cov[STATE_COV_POSITION, STATE_COV_POSITION] @ u)
        d = s - float(np.median([x for _, x in hist]))
        return d if abs(d) > 3.0 * math.sqrt(max(float(var), 0.0)) + self.cfg.speed_change_floor_m_s2 else 0.0

    def _fix_factor(self, k: int, obs: FrameObservation, R: np.ndarray, p: np.ndarray, v: np.ndarray, bias, M_hat: np.ndarray,
                    gate: bool, gate_smoothed: bool = False, state_cov: np.ndarray | None = None,
                    values: gtsam.Values | None = None):
        """Horizontal position factor from the frame's zenith, on (X, V, B, M); Huber loss, gated when online.

        gate_smoothed: a fix the online gate refused, retried with the same gate (the online
        prediction's sigma of the fix at its keyframe, ``_predicted_fix_sigma_h``) against the
        current smoothed estimate instead of the prediction it was refused by. state_cov: the
        prediction's joint covariance, online (``_fix_measurement``).
        """
        fm = self._fix_measurement(k, obs, R, p, v, bias, M_hat, state_cov, values)
        if fm is None:
            return None
        if gate or gate_smoothed:
            offset_m = float(np.linalg.norm(fm.E.T @ (fm.p0 - p)))
            if gate:
                self._gate_sigma_h[k] = self._predicted_fix_sigma_h(fm, R)
                if self.cfg.estimate_vehicle_accel:
                    self._vehicle_accel_innovation(offset_m, fm, self._gate_sigma_h[k])
            if offset_m > self.cfg.fix_gate_sigma * math.hypot(fm.sigma_h, math.sqrt(fm.var_along),
                                                               self._gate_sigma_h.get(k, 0.0)):
                if gate:
                    self.fixes_rejected += 1
                    self._warn(f"fix at t={obs.t_ns} ns rejected: {offset_m:.0f} m from the prediction "
                               f"(gate {self.cfg.fix_gate_sigma} sigma)")
                return None
        self._fix_meas[k] = fm
        base = gtsam.noiseModel.Isotropic.Sigma(2, fm.sigma_h) if fm.var_along <= 0.0 else \
            gtsam.noiseModel.Gaussian.Covariance(fm.cov_en_m2)
        noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(self.cfg.huber_k), base)
        return factors.linearised_fix(X(k), V(k), B(k), M(k), fm.p0, fm.E, fm.J, fm.v0, fm.b0, fm.M0, noise)

    def _vehicle_accel_innovation(self, offset_m: float, fm: _FixMeasurement, pred_sigma_h_m: float) -> None:
        """Online: the fix's offset from the prediction (refused fixes too); every VA_EVERY, a new sigma.

        The offset's variance is the fix's plus the prediction's (pred_sigma_h_m: both axes
        together), so nothing the later fixes do to the estimate enters it. Refused fixes count:
        in gusts after calm air the gate refuses the fixes that would widen it. The configured
        sigma as a floor online was measured worse for smoothing on the three tuning flights
        (61 / 30 / 94 m against 82 / 59 / 114 m) and is not applied (docs/fusion.md).
        """
        self._va_samples.append((offset_m**2, fm.var_coef, fm.var_other + (pred_sigma_h_m**2 + fm.var_along) / 2.0))
        if len(self._va_samples) % VA_EVERY == 0:
            va = estimate_variance_component(*np.array(self._va_samples[-VA_WINDOW:]).T)
            if va is not None:
                self.vehicle_accel_var = va.variance
                self.vehicle_accel_online = va

    def _transport_factor(self, k: int):
        """Transport rate: the change of the zenith since the frame ``transport_rate_baseline_s`` earlier.

        The horizontal displacement between the two frames from their zenith
        fixes, whose body-fixed error (bias, mount) cancels up to the attitude
        change between them (kept through both fixes' Jacobians). Its noise is
        the two fixes' white parts. It uses the same accelerometer samples as
        the fix factors, so it replaces them (``use_fixes=False``) rather than
        adding to them.
        """
        fm = self._fix_meas.get(k)
        if fm is None:
            return None
        # the latest fix at least the baseline before (keyframes are in time order)
        j = bisect.bisect_right(self.t, self.t[k] - int(self.cfg.transport_rate_baseline_s * NS), 0, k) - 1
        while j >= 0 and j not in self._fix_meas:
            j -= 1
        best = j if j >= 0 else None
        if best is None or (self.t[k] - self.t[best]) / NS > 2 * self.cfg.transport_rate_baseline_s:
            return None
        fi = self._fix_meas[best]
        noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(self.cfg.huber_k),
                                               gtsam.noiseModel.Isotropic.Sigma(2, math.sqrt(
                                                   fm.sigma_h**2 + fi.sigma_h**2 + fm.var_along + fi.var_along)))
        return factors.linearised_zenith_change((X(best), V(best), B(best), M(best)), (X(k), V(k), B(k), M(k)), fi, fm,
                                                fm.E, noise)

    def _predicted_fix_sigma_h(self, fm: _FixMeasurement, R: np.ndarray) -> float:
        """The prediction's sigma of the fix (both horizontal axes together): position, and velocity, bias
        and mount through the fix's Jacobian, from their joint marginal at the last keyframe.

        The position's sigma alone was the gate once: in a turn the fix moves ~30 km per m/s of
        velocity error (R/g x rate), so after a turn without stars the gate refused the fixes
        that would have corrected the velocity (consumer MEMS tuning seed 8: 303 refused).
        """
        cov = self._last_state_cov
        if cov is None:
            return self._last_sigma_h
        H = np.hstack((np.zeros((2, 3)), fm.E.T @ R, -fm.J))  # pose (rot, trans), v, bias, mount
        return math.sqrt(max(float(np.trace(H @ cov @ H.T)), 0.0))

    def _state_cov(self, k: int) -> np.ndarray | None:
        """Joint marginal covariance of keyframe k's pose, velocity, bias and mount (18 x 18), or None."""
        src = self.smoother.getISAM2() if self.smoother is not None else self.isam
        keys = [X(k), V(k), B(k), M(k)]
        try:
            jm = src.jointMarginalCovariance(keys)
            cov = np.block([[np.asarray(jm.at(a, b)) for b in keys] for a in keys])
        except RuntimeError:  # an indeterminate system: the gate falls back to the position's sigma
            return None
        return cov if np.all(np.isfinite(cov)) else None

    def _attitude_factor(self, k: int, obs: FrameObservation, R_pred: np.ndarray, M_hat: np.ndarray, omega_cam: float):
        floor = math.radians(self.cfg.attitude_floor_arcsec / 3600.0)
        timing = self.cfg.frame_time_sigma_s * omega_cam
        cov = np.asarray(obs.attitude_cov_cam_rad2) + (floor**2 + timing**2) * np.eye(3)
        Rbc = self.R_bc0 @ M_hat
        innov = math.degrees(float(np.linalg.norm(gtsam.Rot3.Logmap(gtsam.Rot3(obs.ecef_R_cam.T @ R_pred @ Rbc))))) * 3600
        if self._attitude_known and innov > max(self.cfg.attitude_gate_arcsec, 6 * self._att_sigma_arcsec):
            self.attitudes_rejected += 1
            self._warn(f"plate attitude at t={obs.t_ns} ns rejected: {innov:.0f}\" from the prediction (false match?)")
            return None
        noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(self.cfg.huber_k),
                                               gtsam.noiseModel.Gaussian.Covariance(cov))
        return factors.camera_attitude(X(k), M(k), obs.ecef_R_cam, self.R_bc0, noise)

    # -- the bias model --------------------------------------------------------------

    @property
    def _gauss_markov(self) -> bool:
        nb = self.noise
        return nb.bias_correlation_time_s > 0 and nb.accel_bias_gm_sigma_m_s2 > 0 and nb.gyro_bias_gm_sigma_rad_s > 0

    def _bias_pull(self, k: int, dt_s: float | None):
        """B(k) - C(k): the Gauss-Markov bias's pull towards its turn-on value C (dt_s None: first keyframe).

        Without it the bias wanders without bound, and the position with it along the
        Schuler-like mode fixes and IMU cannot tell apart (1 mg of bias ~ 6 km of fix).
        """
        nb = self.noise
        scale = gauss_markov_pull_scale(dt_s or self.cfg.keyframe_interval_s, nb.bias_correlation_time_s, dt_s is None)
        sig = nb.bias_gm_sigmas * scale
        return gtsam.BetweenFactorConstantBias(C(k), B(k), gtsam.imuBias.ConstantBias(), gtsam.noiseModel.Diagonal.Sigmas(sig))

    def _bias_mean_link(self, k: int, dt_s: float):
        """C(k-1) -> C(k): the turn-on bias, constant but for a slow walk that keeps it a chain."""
        nb = self.noise
        sig = BIAS_MEAN_WALK * nb.bias_gm_sigmas * math.sqrt(dt_s / nb.bias_correlation_time_s)
        return gtsam.BetweenFactorConstantBias(C(k - 1), C(k), gtsam.imuBias.ConstantBias(), gtsam.noiseModel.Diagonal.Sigmas(sig))

    # -- the incremental pass --------------------------------------------------------

    def initialise(self, t_ns: int, obs: FrameObservation, known: "KnownState | None" = None) -> bool:
        """First state at a solved frame: attitude from the plate, position from an uncorrected fix.

        ``known``: position and velocity known at the start (e.g. the last GNSS
        solution before it was lost), with their sigmas.
        """
        R = obs.ecef_R_cam @ self.R_bc0.T
        zero_bias = gtsam.imuBias.ConstantBias()
        m = self._exposure_imu(obs)
        if m is None:
            return False
        b = self._baro_near(t_ns)
        h0 = b[0] if b is not None else 0.0
        # rough fix: the vertical from the raw accelerometer (no bias, velocity or mount known yet)
        p, g_mag, _ = self._fix_point(obs, m[0], m[1], R, np.zeros(3), np.zeros(6), np.zeros(3), h0)
        if g_mag < 1.0:
            return False
        # The raw fix is off by the turn-on bias and the mount error (1 mg ~ 6 km, 0.1 deg ~ 11 km).
        # A prior this wide made the online estimate diverge until the re-solve ran every 2 s at the start
        s = self._raw_fix_sigma_m() if self.cfg.initial_position_sigma_m is None else self.cfg.initial_position_sigma_m
        v0, sv = np.zeros(3), self.cfg.initial_velocity_sigma_m_s
        if known is not None:
            p, s = np.asarray(known.position_ecef_m, dtype=np.float64), known.position_sigma_m
            v0, sv = np.asarray(known.velocity_ecef_m_s, dtype=np.float64), known.velocity_sigma_m_s
        E = _enu_basis(p)
        pose = gtsam.Pose3(gtsam.Rot3(R), p)
        values = gtsam.Values()
        graph = gtsam.NonlinearFactorGraph()
        values.insert(X(0), pose)
        values.insert(V(0), v0)
        values.insert(B(0), zero_bias)
        values.insert(M(0), gtsam.Rot3())
        values.insert(Z(0), np.zeros(1))
        cov_t_body = R.T @ E @ np.diag([s**2, s**2, 200.0**2]) @ E.T @ R
        cov6 = np.zeros((6, 6))
        cov6[:3, :3] = np.eye(3) * math.radians(0.5) ** 2  # the plate, before the mount is known
        cov6[3:, 3:] = cov_t_body
        graph.add(gtsam.PriorFactorPose3(X(0), pose, gtsam.noiseModel.Gaussian.Covariance(cov6)))
        graph.add(gtsam.PriorFactorVector(V(0), v0, gtsam.noiseModel.Isotropic.Sigma(3, sv)))
        nb = self.noise
        turn_on_sigmas = np.r_[np.full(3, nb.accel_turn_on_sigma_m_s2), np.full(3, nb.gyro_turn_on_sigma_rad_s)]
        turn_on = gtsam.noiseModel.Diagonal.Sigmas(turn_on_sigmas)
        stamps = {X(0): t_ns, V(0): t_ns, B(0): t_ns, M(0): t_ns, Z(0): t_ns}
        if self._gauss_markov:
            values.insert(C(0), zero_bias)
            graph.add(gtsam.PriorFactorConstantBias(C(0), zero_bias, turn_on))
            graph.add(self._bias_pull(0, None))
            stamps[C(0)] = t_ns
        else:
            graph.add(gtsam.PriorFactorConstantBias(B(0), zero_bias, turn_on))
        graph.add(gtsam.PriorFactorRot3(M(0), gtsam.Rot3(), gtsam.noiseModel.Isotropic.Sigma(3, math.radians(self.cfg.mount_sigma_deg))))
        graph.add(gtsam.PriorFactorVector(Z(0), np.zeros(1), gtsam.noiseModel.Isotropic.Sigma(1, self.cfg.baro_offset_sigma_m)))
        for i in range(graph.size()):
            self.graph.add(graph.at(i))  # the priors belong to the batch problem too
        self._attitude_known = False
        self._att_sigma_arcsec = 1800.0
        self._last_sigma_h = s
        # the first fix's prediction: the priors (the joint marginals follow from the first update)
        self._last_state_cov = scipy.linalg.block_diag(
            cov6, sv**2 * np.eye(3), np.diag(turn_on_sigmas**2), math.radians(self.cfg.mount_sigma_deg) ** 2 * np.eye(3))
        self.t = [t_ns]
        self.frames[0] = obs
        self.frame_used = [True]
        self.current = dict(pose=pose, v=v0, bias=zero_bias, M=np.eye(3), c=zero_bias)
        self._add_frame_factors(0, obs, graph, values, gate=False)
        self._calibrate_gyro(obs)
        self._add_baro(0, t_ns, graph)
        self._update(graph, values, stamps)
        self._last_state_cov = self._state_cov(0)
        return True

    def _raw_fix_sigma_m(self) -> float:
        """Per horizontal axis, the error of a fix with the raw accelerometer's vertical: its turn-on bias
        (with scale factor and misalignment at 1 g) and the camera mount's tilt, both unknown at the start."""
        g = earth.STANDARD_GRAVITY_M_S2
        return EARTH_RADIUS_M / g * math.hypot(self.noise.accel_turn_on_sigma_m_s2,
                                               g * math.radians(self.cfg.mount_sigma_deg))

    def _add_frame_factors(self, k: int, obs: FrameObservation, graph, values, gate: bool) -> bool:
        """The frame's attitude and fix factors; False if its plate attitude was refused (a false match?)."""
        cur = self.current
        accepted = True
        R, Mh = cur["pose"].rotation().matrix(), cur["M"]
        if self.cfg.coupling == "loose":
            self.attitude_ok.add(k)  # no attitude gate: every solved frame's plate counts
        else:
            m = self.imu.mean(obs.t_ns - NS // 20, obs.t_ns + NS // 20)
            omega = float(np.linalg.norm(m[1])) if m is not None else 0.0
            af = self._attitude_factor(k, obs, R, Mh, omega)
            accepted = af is not None
            if af is not None:
                self.attitude_ok.add(k)
                graph.add(af)
                self.graph.add(af)
        self._add_fix_factors(k, obs, cur, graph, gate)
        return accepted

    def _add_fix_factors(self, k: int, obs: FrameObservation, state: dict, graph, gate: bool) -> None:
        """The frame's fix (and transport-rate) factors, linearised at ``state``, the estimate at keyframe k."""
        R, p, v, bias, Mh = (state["pose"].rotation().matrix(), np.asarray(state["pose"].translation()), state["v"],
                             state["bias"], state["M"])
        if self.cfg.use_fixes or self.cfg.use_transport_rate:
            ff = self._fix_factor(k, obs, R, p, v, bias, Mh, gate, state_cov=self._last_state_cov)
            if ff is not None and self.cfg.use_fixes:
                self.fix_factor_index[k] = self.graph.size()
                graph.add(ff)
                self.graph.add(ff)
            tf = self._transport_factor(k) if ff is not None and self.cfg.use_transport_rate else None
            if tf is not None:
                self.transport_factor_index[k] = self.graph.size()
                graph.add(tf)
                self.graph.add(tf)

    def _add_baro(self, k: int, t_ns: int, graph) -> None:
        b = self._baro_near(t_ns)
        if b is None:
            if self.baro is not None and len(self.baro[0]):
                return  # a barometer gap: coast
            # no barometer at all: hold the height loosely at its start so the vertical channel cannot run away
            if not hasattr(self, "_h_hold"):
                self._h_hold = float(earth.geodetic_from_ecef(np.asarray(self.current["pose"].translation()))[2])
            b = (self._h_hold, self.cfg.no_baro_height_sigma_m)
        f = factors.baro_height(X(k), Z(k), b[0], math.hypot(b[1], self.cfg.baro_sigma_m))
        graph.add(f)
        self.graph.add(f)

    def _update(self, graph, values, stamps: dict[int, int]) -> None:
        # custom factors frozen at their own values: evaluated inside iSAM2 each would copy the
        # whole graph's Values, O(states) per step (frozen.py)
        src = self.smoother if self.smoother is not None else self.isam
        self._frozen.update(self._isam_update, src.getLinearizationPoint, graph, values, stamps)

    def _isam_update(self, graph, values, stamps: dict[int, int], remove: list[int],
                     last: list[int] | None = None) -> tuple[list[int], list[int]]:
        """One iSAM2 (or fixed-lag) update: the indices the new factors got, and the keys it marked.

        last: keys to eliminate last (the newest states) instead of iSAM2's default, the keys
        of the new factors: refrozen factors are on old states, which would otherwise go to the
        top of the Bayes tree, and every later step would re-eliminate down to them (measured:
        the consumer flight's online run 5x slower).
        """
        if self.smoother is not None:  # orders by time itself
            ts = gtsam.FixedLagSmootherKeyTimestampMap()
            for key, t in stamps.items():
                ts.insert((key, t / NS))
            self.smoother.update(graph, values, ts, remove)
            result = self.smoother.getISAM2Result()
        elif last:
            groups = gtsam.KeyGroupMap()
            for key in last:
                groups.insert2(key, 1)
            result = self.isam.update(graph, values, remove, groups)
        else:
            result = self.isam.update(graph, values, remove)
        return list(result.getNewFactorsIndices()), list(result.getMarkedKeys())

    def _estimate(self, k: int) -> tuple:
        src = self.smoother if self.smoother is not None else self.isam
        if self.smoother is not None:
            sm = self.smoother
            pose, v = sm.calculateEstimatePose3(X(k)), sm.calculateEstimateVector(V(k))
            bias, Mr = sm.calculateEstimateConstantBias(B(k)), sm.calculateEstimateRot3(M(k))
            cov = sm.marginalCovariance(X(k))
        else:
            pose = src.calculateEstimatePose3(X(k))
            v = src.calculateEstimateVector(V(k))
            bias = src.calculateEstimateConstantBias(B(k))
            Mr = src.calculateEstimateRot3(M(k))
            cov = src.marginalCovariance(X(k))
        R = pose.rotation().matrix()
        cov_p = R @ cov[3:, 3:] @ R.T
        return pose, np.asarray(v), bias, Mr.matrix(), cov, cov_p

    def step(self, t_ns: int, obs: FrameObservation | None, frame_index: int | None = None, flow=None,
             trail=None) -> None:
        """Add the keyframe at ``t_ns`` (with its frame, if solved) and update the online estimate.

        frame_index: the frame taken at this keyframe (solved or not); flow(i_prev, i, prev_R_cur_pred)
        -> StarFlow | None gives the camera's rotation between consecutive frames from their stars;
        trail(i, guess) -> TrailRate | None the camera's rate during frame i's exposure from its
        stars' smear, with guess(exposure_s) -> (the gyro's rate in camera axes, its sigma) or None.
        """
        k = len(self.t)
        t_prev = self.t[-1]
        if t_ns <= t_prev:
            self._warn(f"keyframe at t={t_ns} ns is not after the last one ({t_prev} ns): skipped (stamp out of order)")
            return
        cur = self.current
        m = self.imu.stats(t_prev, t_ns)
        dt_s = (t_ns - t_prev) / NS
        params = self.params if m is None else _interval_params(self.noise, self.params, *m,
                                                                 self._manoeuvre_bias_step(k, t_prev, t_ns), dt_s)
        pim = gtsam.PreintegratedCombinedMeasurements(params, cur["bias"])
        self.imu.integrate(pim, t_prev, t_ns)
        pose_i, v_i = cur["pose"], cur["v"]
        self._prev_velocity = (t_prev, np.asarray(v_i))  # the last estimate, for _speed_change_online
        p_i = np.asarray(pose_i.translation())
        g_i = factors.gravitation_and_gradient(p_i)[0]
        pose_j, v_j = predict_state(pim, pose_i, v_i, cur["bias"], g_i)
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        values.insert(X(k), pose_j)
        values.insert(V(k), v_j)
        values.insert(B(k), cur["bias"])
        values.insert(G(k - 1), g_i)
        values.insert(M(k), gtsam.Rot3(cur["M"]))
        values.insert(Z(k), np.array([cur.get("z", 0.0)]))
        graph.add(gtsam.BetweenFactorRot3(M(k - 1), M(k), gtsam.Rot3(), gtsam.noiseModel.Isotropic.Sigma(
            3, math.radians(self.cfg.mount_rw_arcsec_rt_s / 3600.0) * math.sqrt(dt_s))))
        graph.add(gtsam.BetweenFactorVector(Z(k - 1), Z(k), np.zeros(1), gtsam.noiseModel.Isotropic.Sigma(
            1, self.cfg.baro_drift_m_rt_s * math.sqrt(dt_s))))
        stamps = {X(k): t_ns, V(k): t_ns, B(k): t_ns, G(k - 1): t_prev, M(k): t_ns, Z(k): t_ns}
        if self._gauss_markov:
            values.insert(C(k), cur["c"])
            graph.add(self._bias_mean_link(k, dt_s))
            graph.add(self._bias_pull(k, dt_s))
            stamps[C(k)] = t_ns
        for i in range(graph.size()):
            self.graph.add(graph.at(i))
        imu_f = gtsam.CombinedImuFactorWithGravityVector(X(k - 1), V(k - 1), X(k), V(k), B(k - 1), B(k), G(k - 1), pim)
        link = factors.gravity_link(X(k - 1), G(k - 1), self.cfg.gravity_sigma_m_s2)
        self.imu_factor_index[k] = self.graph.size()
        for f in (imu_f, link):
            graph.add(f)
            self.graph.add(f)
        self.t.append(t_ns)
        self.frame_used.append(obs is not None)
        self.current = dict(pose=pose_j, v=v_j, bias=cur["bias"], M=cur["M"], z=cur.get("z", 0.0), c=cur["c"])
        if obs is not None:
            self.frames[k] = obs
            if self._add_frame_factors(k, obs, graph, values, gate=True):
                self._calibrate_gyro(obs)  # applies from the next interval on
        prev_frame = self.frame_index[-1] if self.frame_index else None
        self.frame_index.append(frame_index)
        if flow is not None and frame_index is not None and prev_frame is not None and frame_index == prev_frame + 1:
            f = self._flow_factor(k, pim, pose_i, pose_j, cur, flow(prev_frame, frame_index, self._cam_delta(pim, cur)))
            if f is not None:
                graph.add(f)
                self.graph.add(f)
                self.flows_used += 1
        if trail is not None and frame_index is not None:
            f = self._trail_factor(k, t_ns, cur, trail, frame_index)
            if f is not None:
                graph.add(f)
                self.graph.add(f)
        self._add_baro(k, t_ns, graph)
        # a failure here (RuntimeError from GTSAM) is handled by run_fusion: rollback, warning, estimate kept
        self._update(graph, values, stamps)
        elapsed_s = (t_ns - self.t[0]) / NS
        if self._next_relinearise_s > 0 and self.smoother is None and elapsed_s >= self._next_relinearise_s:
            self._relinearise_online()
            self._next_relinearise_s = self._next_resolve_s(elapsed_s)
        pose, v, bias, Mh, cov, cov_p = self._estimate(k)
        if not (np.all(np.isfinite(np.asarray(pose.translation()))) and np.all(np.isfinite(cov_p))):
            raise InputError("non-finite estimate")
        if obs is not None and self.cfg.coupling == "tight":
            self._attitude_known = True
        # the attitude gate's sigma is the marginal at every keyframe, so it grows across a run of
        # refused or missing frames (a turn without stars) instead of staying at the last frame's
        self._att_sigma_arcsec = math.degrees(math.sqrt(max(np.max(np.linalg.eigvalsh(cov[:3, :3])), 0.0))) * 3600
        E = _enu_basis(np.asarray(pose.translation()))
        ce = E.T @ cov_p @ E
        self._last_sigma_h = math.sqrt(max(ce[0, 0] + ce[1, 1], 0.0))
        self._last_state_cov = self._state_cov(k)
        z = self._baro_offset(k)
        c = self._bias_mean(k)
        self.current = dict(pose=pose, v=v, bias=bias, M=Mh, z=z, c=c)
        self.online_rows.append((t_ns, np.asarray(pose.translation()), v, pose.rotation().matrix(), bias.accelerometer(),
                                 bias.gyroscope(), cov_p, obs is not None, Mh, z, c))

    def _manoeuvre_bias_step(self, k: int, t0_ns: int, t1_ns: int) -> np.ndarray | None:
        """The accelerometer's effective-bias step variance over interval k (None: no widening)."""
        if self._manoeuvre_walk == "off":
            return None
        m = self.imu.mean(t0_ns, t1_ns)
        if m is None:
            return None
        f = np.asarray(m[0], dtype=np.float64)
        if self._f_ref_body is None:
            self._f_ref_body = self._f_prev_body = f
            return None
        var, self._f_prev_body = manoeuvre_bias_step_var(self.noise, self._f_prev_body, f, self._f_ref_body)
        if not np.any(var > 0.0):
            return None
        self._bias_step_var[k] = var
        return var

    def _next_resolve_s(self, elapsed_s: float) -> float:
        """When the online re-solve runs next (s after the start): every online_relinearise_s until
        online_relinearise_dense_s, then at each doubling of it."""
        every, dense = self.cfg.online_relinearise_s, self.cfg.online_relinearise_dense_s
        if elapsed_s + every < dense:
            return elapsed_s + every
        if elapsed_s < dense:
            return dense
        return max(self._next_relinearise_s, dense) * 2.0

    def _relinearise_online(self) -> None:
        """Gauss-Newton over the graph so far from the online estimate, then iSAM2 restarted there.

        Causal: only the keyframes up to now. The fix factors are rebuilt at the estimate with the
        online speed changes (as the first smoothing pass); fixes the online gate refused are
        retried against it (as when smoothing).
        """
        old = self.isam, self._frozen
        values = self.isam.calculateEstimate()
        self._smooth_pass = 0
        try:
            graph = self._graph_with_fixes(values, online=True)
            values, _ = self._gauss_newton(graph, values, label="online re-solve")
            k = len(self.t) - 1
            newest = [key for key in (X(k), V(k), B(k), M(k), Z(k), C(k)) if values.exists(key)]
            self.isam, self._frozen = gtsam.ISAM2(_isam_params()), FrozenFactors()
            self._frozen.update(self._isam_update, self.isam.getLinearizationPoint, graph, values, {}, newest)
        except RuntimeError as exc:  # e.g. an indeterminate system: the online estimate goes on without it
            self.isam, self._frozen = old
            self._warn(f"online re-solve at t={self.t[-1]} ns failed ({str(exc).strip().splitlines()[0]}); "
                       "iSAM2 goes on as it was")
            return
        finally:
            self._smooth_pass = -1
        self.relinearisations += 1

    def _cam_delta(self, pim, cur) -> np.ndarray:
        """Gyro-predicted inertial rotation camera(k-1) <- camera(k)."""
        Rbc = self.R_bc0 @ cur["M"]
        return Rbc.T @ pim.deltaRij().matrix() @ Rbc

    def _flow_factor(self, k: int, pim, pose_i: gtsam.Pose3, pose_j: gtsam.Pose3, cur, sf):
        """Star flow as a relative-rotation factor between X(k-1) and X(k) (translation left free)."""
        if sf is None:
            return None
        Rbc = self.R_bc0 @ cur["M"]
        d_body = Rbc @ sf.prev_R_cur @ Rbc.T  # inertial body rotation k-1 <- k
        Ri = pose_i.rotation().matrix()
        dt = pim.deltaTij()
        earth_turn = gtsam.Rot3.Expmap(-earth.EARTH_RATE_ECEF_RAD_S * dt).matrix()
        rel = Ri.T @ earth_turn @ Ri @ d_body  # ECEF: R(k-1)^T R(k)
        t_rel = Ri.T @ (np.asarray(pose_j.translation()) - np.asarray(pose_i.translation()))
        cov = np.zeros((6, 6))
        # Measured against the refit plate attitudes of consecutive rendered frames: the flow differs by
        # ~1.5" across and ~8" about the boresight, far above its formal sigma (centroid biases that
        # do not average out between two frames); that floor is its honest sigma.
        floor = np.diag(np.radians(np.array(STAR_FLOW_FLOOR_ARCSEC) / 3600.0) ** 2)
        cov[:3, :3] = Rbc @ (sf.cov_rad2 + floor) @ Rbc.T
        # The camera rotation reaches the body through the mount estimate: a mount error dm turns
        # the body rotation by Rbc (I - D) dm (D: the camera's rotation between the frames), e.g.
        # 0.1 deg x 12 deg of turn = 75". Its uncertainty goes into the factor, else a fast-turning
        # vehicle's flow drags the mount (measured on the demo's drone: 40 km instead of 7).
        D = sf.prev_R_cur
        A = rel.T @ (Ri.T @ earth_turn @ Ri) @ Rbc @ (np.eye(3) - D)
        cov[:3, :3] += A @ self._mount_cov(k - 1) @ A.T
        # each frame's stamp is uncertain by frame_time_sigma_s: at rate w the rotation between two
        # frames is off by w x (dt_k - dt_k-1), as in the attitude factor
        angle = float(np.linalg.norm(gtsam.Rot3.Logmap(gtsam.Rot3(D))))
        rate = angle / max(dt, 1e-3)
        cov[:3, :3] += np.eye(3) * 2.0 * (self.cfg.frame_time_sigma_s * rate) ** 2
        # smeared stars (fast rotation, frames the solver refused) give biased centroids: on the
        # rendered drone flight of the demo the flow was off by up to 5 % of the rotation between
        # frames (270" in a 1.5 deg step, against 8" of floor), so that much is added
        cov[:3, :3] += np.eye(3) * (STAR_FLOW_SMEAR_FRACTION * angle) ** 2
        cov[3:, 3:] = np.eye(3) * 1e8  # translation: no information
        noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(self.cfg.huber_k),
                                               gtsam.noiseModel.Gaussian.Covariance(cov))
        return gtsam.BetweenFactorPose3(X(k - 1), X(k), gtsam.Pose3(gtsam.Rot3(rel), t_rel), noise)

    def _trail_factor(self, k: int, t_ns: int, cur: dict, trail, frame_index: int):
        """Star trails within the frame's exposure as a prior on the gyro bias B(k) (accelerometer left free).

        The trail gives the camera's inertial rate w_c over the exposure; the gyro reads
        R_bc w_c + b there, so b = w_gyro - R_bc w_c. Its sigma: the trail's, the gyro's white noise
        and scale error over the exposure, and the mount's uncertainty turned by the rate. A trail
        more than 5 sigma (with the bias's own uncertainty) from the gyro is not used.
        """
        R_bc = self.R_bc0 @ cur["M"]
        b_g = np.asarray(cur["bias"].gyroscope())
        sc = self._last_state_cov
        bg_var = 0.0 if sc is None else float(np.max(np.linalg.eigvalsh(sc[STATE_COV_GYRO_BIAS, STATE_COV_GYRO_BIAS])))
        seen: dict = {}

        def guess(exposure_s: float):
            half = int(0.5 * exposure_s * NS)
            m = self.imu.mean(t_ns - half, t_ns + half)
            if m is None or not (exposure_s > 0):
                return None
            seen["w"], seen["white"] = m[1], self._gyro_rate_sigma(exposure_s) ** 2
            return R_bc.T @ (m[1] - b_g), math.sqrt(seen["white"] + bg_var)

        try:
            tr = trail(frame_index, guess)
        except np.linalg.LinAlgError:  # a degenerate star field: no trail rate, not a failed run
            return None
        if tr is None or "w" not in seen:
            return None
        w = seen["w"]
        wc = np.asarray(tr.rate_cam_rad_s)
        A = R_bc @ skew(wc)  # d(R_bc w_c) / d(mount rotation on the camera side), up to sign
        cov_g = (R_bc @ tr.cov_rad2_s2 @ R_bc.T + A @ self._mount_cov(k - 1) @ A.T
                 + np.eye(3) * (seen["white"] + (self.noise.gyro_scale_error * float(np.linalg.norm(w))) ** 2))
        b_meas = w - R_bc @ wc
        d = b_meas - b_g
        if float(d @ np.linalg.solve(cov_g + bg_var * np.eye(3), d)) > 25.0:
            return None
        cov = np.zeros((6, 6))
        cov[:3, :3] = np.eye(3) * 1e8  # accelerometer bias: no information
        cov[3:, 3:] = cov_g
        noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(self.cfg.huber_k),
                                               gtsam.noiseModel.Gaussian.Covariance(cov))
        bias = gtsam.imuBias.ConstantBias(np.asarray(cur["bias"].accelerometer()), b_meas)
        self.trail_biases.append((t_ns, b_meas, cov_g))
        return gtsam.PriorFactorConstantBias(B(k), bias, noise)

    def _mount_cov(self, k: int) -> np.ndarray:
        """Marginal covariance of the mount misalignment M(k) (rad^2, camera side)."""
        src = self.smoother if self.smoother is not None else self.isam
        try:
            return np.asarray(src.marginalCovariance(M(k)))
        except RuntimeError:  # e.g. already marginalised by the fixed-lag smoother
            return np.eye(3) * math.radians(self.cfg.mount_sigma_deg) ** 2

    def rollback(self) -> None:
        """Forget a keyframe whose update failed: its states and factors leave the batch graph."""
        k = len(self.online_rows)
        if len(self.t) <= k:
            return
        t_dropped = self.t[k]
        del self.t[k:], self.frame_used[k:], self.frame_index[k:]
        self.frames = {i: o for i, o in self.frames.items() if i < k}
        self.attitude_ok = {i for i in self.attitude_ok if i < k}
        dropped = {X(k), V(k), B(k), M(k), Z(k), G(k - 1), C(k)}
        keep = gtsam.NonlinearFactorGraph()
        moved = {}
        for i in range(self.graph.size()):
            f = self.graph.at(i)
            if f is None or any(key in dropped for key in f.keys()):
                continue
            moved[i] = keep.size()
            keep.add(f)
        self.graph = keep
        self.fix_factor_index = {kk: moved[i] for kk, i in self.fix_factor_index.items() if i in moved}
        self.transport_factor_index = {kk: moved[i] for kk, i in self.transport_factor_index.items() if i in moved}
        self.imu_factor_index = {kk: moved[i] for kk, i in self.imu_factor_index.items() if i in moved}
        self._fix_meas = {kk: m for kk, m in self._fix_meas.items() if kk < k}
        self._speed_rate_online.pop(k, None)
        self.trail_biases = [e for e in self.trail_biases if e[0] < t_dropped]
        if self._speed_rates and self._speed_rates[-1][0] == t_dropped:
            self._speed_rates.pop()  # the dropped frame's change of speed

    def record_first(self) -> None:
        pose, v, bias, Mh, cov, cov_p = self._estimate(0)
        z = self._baro_offset(0)
        c = self._bias_mean(0)
        self.current = dict(pose=pose, v=v, bias=bias, M=Mh, z=z, c=c)
        self.online_rows.insert(0, (self.t[0], np.asarray(pose.translation()), v, pose.rotation().matrix(),
                                    bias.accelerometer(), bias.gyroscope(), cov_p, True, Mh, z, c))

    def online_trajectory(self) -> Trajectory:
        return _rows_to_trajectory("online", self.online_rows)

    # -- batch ------------------------------------------------------------------------

    def smooth(self) -> tuple[Trajectory, np.ndarray, float]:
        """Gauss-Newton over the whole graph from the online estimate; covariances from marginals."""
        if self.smoother is not None:
            # the fixed-lag smoother has forgotten old states: start from the online estimates
            values = self._values_from_rows()
        else:
            # each state as last solved online (a full linear solve at the online linearisation
            # points, calculateBestEstimate, was measured a worse start after a km-scale shift)
            values = self.isam.calculateEstimate()
        n = len(self.t)
        self._calibrate_gyro(None, force=True)  # the whole flight's gyro calibration
        # Gauss-Newton with QR (LM crawled here: its damping fights the weakly
        # observable bias/position mode); the fix factors are rebuilt at each
        # pass's estimate; covariances from the final QR elimination (below).
        bayes_tree = None
        passes = max(1, self.cfg.smoothing_passes)
        for i_pass in range(passes):
            self._smooth_pass = i_pass
            if i_pass > 0 and self.cfg.estimate_vehicle_accel and self.cfg.use_fixes:
                # the fixes' noise from their residuals against the last pass's whole-flight estimate
                va = self._vehicle_accel_from_residuals(values)
                if va is not None:
                    self.vehicle_accel_var = va.variance
                    self.vehicle_accel_smoothed = va
            graph = self._graph_with_fixes(values)
            values, ordering = self._gauss_newton(graph, values)
        # Marginals from a QR elimination at the final estimate: each variable's marginal is a
        # conditional R (information R^T R). The Bayes tree's own marginalCovariance uses
        # Cholesky, which throws here; a fresh iSAM2 for its marginals was 10x slower.
        bayes_tree = graph.linearize(values).eliminateMultifrontal(ordering, gtsam.EliminateQR)

        def marginal_cov(key: int) -> np.ndarray:
            # R() is a view into the conditional's memory: copied while the conditional is alive
            # (read after it was freed, it was garbage now and then: "overflow in matmul", inf)
            conditional = bayes_tree.marginalFactor(key, gtsam.EliminateQR)
            R_inv = np.linalg.inv(np.array(conditional.R()))
            return R_inv @ R_inv.T

        rows = []
        for k in range(n):
            pose = values.atPose3(X(k))
            R = pose.rotation().matrix()
            cov = marginal_cov(X(k))
            bias = values.atConstantBias(B(k))
            rows.append((self.t[k], np.asarray(pose.translation()), np.asarray(values.atVector(V(k))), R,
                         bias.accelerometer(), bias.gyroscope(), R @ cov[3:, 3:] @ R.T, self.frame_used[k]))
        return (_rows_to_trajectory("smoothed", rows), _mount_rotvec(values.atRot3(M(n - 1)).matrix()),
                float(values.atVector(Z(n - 1))[0]))

    def _gauss_newton(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, iterations: int = 3,
                      label: str = "smoothing") -> tuple[gtsam.Values, gtsam.Ordering]:
        """Gauss-Newton with QR from ``values`` (LM crawled here: its damping fights the weakly
        observable bias/position mode); a step that raises the cost is halved, down to 1/8."""
        n = len(self.t)
        ordering = graph.orderingCOLAMD()
        err = graph.error(values)
        for _ in range(iterations):
            bayes_tree = graph.linearize(values).eliminateMultifrontal(ordering, gtsam.EliminateQR)
            delta = bayes_tree.optimize()
            trial = values.retract(delta)
            err_trial = graph.error(trial)
            # a full step can overshoot where the Huber weights change within it (fixes whose
            # sigma the residuals just shrank): halve it, up to 1/8, before giving up
            full = delta
            for step in (0.5, 0.25, 0.125):
                if np.isfinite(err_trial) and err_trial <= err:
                    break
                delta = full.scale(step)
                trial = values.retract(delta)
                err_trial = graph.error(trial)
            if not np.isfinite(err_trial) or err_trial > err:  # no step that helps: keep
                if not err_trial <= err * (1.0 + 1e-3):  # not merely converged (equal to rounding)
                    self._warn(f"{label}: a Gauss-Newton step raised the cost ({err:.4g} -> {err_trial:.4g}) "
                               "even at 1/8 of it; kept the previous estimate")
                break
            values, err = trial, err_trial
            if max(np.max(np.abs(delta.at(X(k))[3:])) for k in range(0, n, max(1, n // 50))) < 0.5:
                break
        return values, ordering

    def _vehicle_accel_from_residuals(self, values) -> VarianceComponent | None:
        """The vehicle-acceleration variance from the fixes in the graph, against ``values``."""
        rows = []
        for k in self._smoothed_fixes:
            fm = self._fix_meas[k]
            bias = values.atConstantBias(B(k))
            r = fm.residual_m(np.asarray(values.atPose3(X(k)).translation()), np.asarray(values.atVector(V(k))),
                              np.r_[bias.accelerometer(), bias.gyroscope()], values.atRot3(M(k)).matrix())
            rows.append((float(r @ r), fm.var_coef, fm.var_other + fm.var_along / 2.0))
        return estimate_variance_component(*np.array(rows).T) if rows else None

    def _graph_with_fixes(self, values, online: bool = False) -> gtsam.NonlinearFactorGraph:
        """The graph with every fix (and transport-rate) factor rebuilt at the current estimate
        (the graph itself when there is nothing to rebuild: no fix and no gyro calibration).
        online: for the online re-solve, which keeps the online bias walk (``manoeuvre_bias_walk``)."""
        self._smoothed_fixes = []
        # the IMU factors are reintegrated with the whole flight's gyro calibration, or without the
        # online bias widening where the smoother drops it
        keep_walk = online or self._manoeuvre_walk == "both"
        drop_walk = not keep_walk and bool(self._bias_step_var)
        if not (self._fix_meas or self.gyro_cal is not None or drop_walk):
            return self.graph
        out = gtsam.NonlinearFactorGraph()
        rebuilt = set(self.fix_factor_index.values()) | set(self.transport_factor_index.values())
        imu_factors = self._reintegrated_imu_factors(values, keep_walk) if self.gyro_cal is not None or drop_walk else {}
        for i in range(self.graph.size()):
            if i not in rebuilt:
                out.add(imu_factors.get(i, self.graph.at(i)))
        for k in sorted(self.frames if self.cfg.use_fixes else self._fix_meas):
            pose = values.atPose3(X(k))
            online = k in self.fix_factor_index or not self.cfg.use_fixes
            f = self._fix_factor(k, self.frames[k], pose.rotation().matrix(), np.asarray(pose.translation()),
                                 np.asarray(values.atVector(V(k))), values.atConstantBias(B(k)),
                                 values.atRot3(M(k)).matrix(), gate=False, gate_smoothed=not online, values=values)
            if f is not None and self.cfg.use_fixes:
                out.add(f)
                self._smoothed_fixes.append(k)
        for k in self.transport_factor_index:
            f = self._transport_factor(k)
            if f is not None:
                out.add(f)
        return out

    def _reintegrated_imu_factors(self, values, keep_walk: bool) -> dict[int, gtsam.NonlinearFactor]:
        """Every IMU factor preintegrated again with the final gyro calibration, about the current bias.

        Online, each interval was integrated with the calibration known at its time (none
        before the first turn); the smoother has the whole flight's. keep_walk: with the bias
        walk's widening in manoeuvres (``manoeuvre_bias_walk``).
        """
        steps = self._bias_step_var if keep_walk else {}
        out = {}
        warn, self.imu.warn = self.imu.warn, lambda message: None  # its gaps were reported the first time
        try:
            for k, i in self.imu_factor_index.items():
                t0, t1 = self.t[k - 1], self.t[k]
                m = self.imu.stats(t0, t1)
                params = self.params if m is None else _interval_params(self.noise, self.params, *m,
                                                                         steps.get(k), (t1 - t0) / NS)
                pim = gtsam.PreintegratedCombinedMeasurements(params, values.atConstantBias(B(k - 1)))
                self.imu.integrate(pim, t0, t1)
                out[i] = gtsam.CombinedImuFactorWithGravityVector(X(k - 1), V(k - 1), X(k), V(k), B(k - 1), B(k), G(k - 1), pim)
        finally:
            self.imu.warn = warn
        return out

    def _values_from_rows(self) -> gtsam.Values:
        values = gtsam.Values()
        for k, row in enumerate(self.online_rows):
            t, p, v, R, ba, bg = row[:6]
            values.insert(X(k), gtsam.Pose3(gtsam.Rot3(R), p))
            values.insert(V(k), np.asarray(v))
            values.insert(B(k), gtsam.imuBias.ConstantBias(ba, bg))
            if k + 1 < len(self.online_rows):
                values.insert(G(k), factors.gravitation_and_gradient(np.asarray(p))[0])
            values.insert(M(k), gtsam.Rot3(row[8]))
            values.insert(Z(k), np.array([row[9]]))
            if self._gauss_markov:
                values.insert(C(k), row[10])
        return values

    def _baro_offset(self, k: int) -> float:
        src = self.smoother if self.smoother is not None else self.isam
        return float(src.calculateEstimateVector(Z(k))[0])

    def _bias_mean(self, k: int):
        if not self._gauss_markov:
            return gtsam.imuBias.ConstantBias()
        src = self.smoother if self.smoother is not None else self.isam
        return src.calculateEstimateConstantBias(C(k))


def _rate_velocity_var(state_cov: np.ndarray | None, R: np.ndarray, body_R_cam: np.ndarray,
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


def _mount_rotvec(M: np.ndarray) -> np.ndarray:
    return np.asarray(gtsam.Rot3.Logmap(gtsam.Rot3(M)))


def _rows_to_trajectory(name: str, rows: list[tuple]) -> Trajectory:
    if not rows:
        z = np.zeros((0, 3))
        return Trajectory(name, np.zeros(0, np.int64), z, z, np.zeros((0, 3, 3)), z, z, np.zeros((0, 3, 3)), np.zeros(0, bool))
    cols = list(zip(*rows))
    return Trajectory(name, np.asarray(cols[0], dtype=np.int64), np.asarray(cols[1]), np.asarray(cols[2]), np.asarray(cols[3]),
                      np.asarray(cols[4]), np.asarray(cols[5]), np.asarray(cols[6]), np.asarray(cols[7], dtype=bool))


def _usable(obs: FrameObservation | None, warn: Callable[[str], None]) -> FrameObservation | None:
    """The observation, or None (the frame counts as unsolved) if its attitude or covariance cannot be used."""
    if obs is None:
        return None
    R = np.asarray(obs.ecef_R_cam, dtype=np.float64)
    C = np.asarray(obs.attitude_cov_cam_rad2, dtype=np.float64)
    problem = None
    if R.shape != (3, 3) or not np.all(np.isfinite(R)) or not np.allclose(R.T @ R, np.eye(3), atol=1e-6):
        problem = "its attitude ecef_R_cam is not a finite 3x3 rotation matrix"
    elif C.shape != (3, 3) or not np.all(np.isfinite(C)):
        problem = "its attitude covariance is not a finite 3x3 matrix (NaN or inf)"
    elif not np.allclose(C, C.T, rtol=1e-6, atol=1e-30) or np.min(np.linalg.eigvalsh(0.5 * (C + C.T))) <= 0.0:
        problem = "its attitude covariance is not symmetric positive definite"
    if problem is None:
        return obs
    warn(f"frame at t={obs.t_ns} ns refused: {problem}; it is treated as unsolved "
         "(pass a rotation matrix and a finite positive-definite covariance in rad^2)")
    return None


def run_fusion(imu, frame_t_ns: Sequence[int], observe: FrameSource, body_R_cam_nominal: np.ndarray,
               config: FusionConfig = FusionConfig(), *, baro=None, smooth: bool = True,
               known_start: Callable[[int], KnownState | None] | None = None,
               flow: Callable | None = None, trail: Callable | None = None,
               progress: Callable[[str], None] | None = None,
               on_state: Callable[[int, np.ndarray, np.ndarray], None] | None = None) -> FusionResult:
    """Run the estimator over a recorded flight in time order (as if live), then smooth the whole graph.

    imu: ``ImuStream``. frame_t_ns: mid-exposure stamps of the frames.
    observe(i, up_cam_guess) -> FrameObservation or None (frame i refused);
    up_cam_guess is the estimate's vertical in the camera frame (for
    refraction), None before the first fix. baro: (t_ns, height_m, sigma_m).
    on_state(t_ns, position_ecef_m, cov_position_ecef_m2): each online state
    as soon as it is estimated (to stream it out; an interrupted run keeps them).
    flow, trail: star flow between consecutive frames and trails within one (``step``).
    """
    if len(imu) < 2:
        raise InputError("the flight has fewer than 2 IMU samples: the estimator needs /imu")
    est = StarInertialEstimator(config, imu, body_R_cam_nominal, baro=baro)
    timing = {"solve_s": 0.0, "estimate_s": 0.0, "smooth_s": 0.0}
    frame_t = np.asarray(frame_t_ns, dtype=np.int64)
    t_imu0, t_imu1 = int(imu.t_ns[0]), int(imu.t_ns[-1])
    order = np.argsort(frame_t, kind="stable")
    if np.any(np.diff(frame_t) < 0):
        est._warn("frame stamps are not in time order: frames are taken in stamp order")
    inside = [int(i) for i in order if t_imu0 <= frame_t[i] <= t_imu1]
    if len(inside) < len(frame_t):
        est._warn(f"{len(frame_t) - len(inside)} frames lie outside the IMU's time span and are not used")
    # first solved frame starts the estimate
    start = None
    for n, i in enumerate(inside):
        t0 = time.perf_counter()
        obs = _usable(observe(i, None), est._warn)
        timing["solve_s"] += time.perf_counter() - t0
        if obs is not None:
            t1 = time.perf_counter()
            known = known_start(int(frame_t[i])) if known_start is not None else None
            if est.initialise(int(frame_t[i]), obs, known):
                start = n
                timing["estimate_s"] += time.perf_counter() - t1
                break
    if start is None:
        from starfusion.timeutil import format_utc_ns

        span = f"the IMU's time span ({format_utc_ns(t_imu0)} .. {format_utc_ns(t_imu1)})"
        if not inside:
            raise InputError(f"no frame lies within {span}: the {len(frame_t)} frames "
                             f"({format_utc_ns(int(frame_t.min()))} .. {format_utc_ns(int(frame_t.max()))}) "
                             "have no IMU samples around them (a truncated log?); the estimator needs both")
        raise InputError(f"none of the {len(inside)} frames within {span} could be solved "
                         f"({len(frame_t) - len(inside)} more lie outside it): the estimator needs at least one "
                         "star fix to start")
    est.record_first()
    if on_state is not None:
        on_state(*est.online_rows[0][:2], est.online_rows[0][6])
    est.frame_index = [inside[start]]
    remaining = inside[start + 1:]
    frame_at = {int(frame_t[i]): i for i in remaining}
    kts = keyframe_times([int(frame_t[i]) for i in remaining], est.t[0], t_imu1, config.keyframe_interval_s)
    used = 1
    for j, t in enumerate(kts[1:]):
        t = int(t)
        obs = None
        if t in frame_at:
            cur = est.current
            R = cur["pose"].rotation().matrix()
            p = np.asarray(cur["pose"].translation())
            # predicted vertical for the frame's refraction: the local normal at the estimate
            lat, lon, _ = earth.geodetic_from_ecef(p)
            up_body = R.T @ earth.ecef_R_enu(float(lat), float(lon))[:, 2]
            up_cam = (est.R_bc0 @ cur["M"]).T @ up_body
            t0 = time.perf_counter()
            obs = _usable(observe(frame_at[t], up_cam), est._warn)
            timing["solve_s"] += time.perf_counter() - t0
        t1 = time.perf_counter()
        n_rows = len(est.online_rows)
        try:
            est.step(t, obs, frame_at.get(t), flow, trail)
        except (RuntimeError, InputError) as exc:  # solver failure or a non-finite estimate: keep what was estimated
            est.rollback()
            est._warn(f"the estimator failed at t={t} ns ({str(exc).strip().splitlines()[0]}); "
                      "the estimate ends at the keyframe before")
            break
        timing["estimate_s"] += time.perf_counter() - t1
        if on_state is not None and len(est.online_rows) > n_rows:
            on_state(*est.online_rows[-1][:2], est.online_rows[-1][6])
        used += obs is not None
        if progress and j % 100 == 0:
            progress(f"fusion: {j + 1}/{len(kts) - 1} keyframes, {used} frames used")
    online = est.online_trajectory()
    smoothed, mount, baro_off = None, np.asarray(gtsam.Rot3.Logmap(gtsam.Rot3(est.current["M"]))), 0.0
    if smooth:
        t2 = time.perf_counter()
        smoothed, mount, baro_off = est.smooth()
        timing["smooth_s"] = time.perf_counter() - t2
    return FusionResult(online, smoothed, mount, baro_off, tuple(est.warnings), timing, used, est.fixes_rejected,
                        est.attitudes_rejected, est.flows_used, len(est.transport_factor_index), len(est.trail_biases),
                        tuple(est.trail_biases), est.relinearisations,
                        est.gyro_cal.solve() if est.gyro_cal is not None else None,
                        est.vehicle_accel_online, est.vehicle_accel_smoothed)
