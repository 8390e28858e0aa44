"""How the fusion graph is built: one configuration surface (docs/fusion.md, "Configuration").

``FusionConfig`` holds what a user chooses (sensor grade, coupling, noise of
what the graph does not model, gates); "auto" choices are resolved once, when
the config is made. ``Ablations`` holds the switches that benchmarks and
tests use to take a part of the model out; a user has no reason to touch
them. The module constants below are the model's fixed numbers, each
explained where it is defined, so that no literal hides in the estimator.
Every sigma is 1-sigma.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace
from typing import TYPE_CHECKING

from starfusion.errors import InputError

if TYPE_CHECKING:
    from starfusion.fusion.calibration import Calibration

COUPLINGS = ("tight", "loose")
BIAS_MODELS = ("random_walk", "gauss_markov")
GYRO_CALIBRATIONS = ("auto", "on", "off")
FIX_RATES = ("plates", "gyro")
MANOEUVRE_BIAS_WALKS = ("auto", "online", "both", "off")
# "auto" calibrates gyros / widens the accelerometer bias walk for scale factors of this or more
AUTO_GYRO_CALIBRATION_PPM = 1000.0
AUTO_MANOEUVRE_WALK_PPM = 1000.0

# -- fixed numbers of the model ----------------------------------------------------------------
# mean Earth radius: R/g turns an error of the vertical's acceleration into one of the fix
EARTH_RADIUS_M = 6_371_000.0
# a sensor average over less than this is taken over this (a zero exposure has no white-noise limit)
MIN_EXPOSURE_S = 0.05
# the turn's centripetal term (rate x velocity) is modelled to this fraction of itself
TURN_MODEL_FRACTION = 0.05
# the plates' rate needs three solved frames within this span (s)
PLATE_RATE_MAX_SPAN_S = 3.0
# a variance that says "no information" on a block of a factor (a 1e4 m or rad sigma)
NO_INFORMATION_VAR = 1e8
# a barometer sample counts for a keyframe within this time of it (s)
BARO_MATCH_S = 0.06
# the rate seen by the attitude factor's time-stamp term: the gyro over this half-window (s)
ATTITUDE_RATE_HALF_WINDOW_S = 0.05
# the first attitude gate's sigma, before any plate attitude was accepted (arcsec)
ATTITUDE_SIGMA_START_ARCSEC = 1800.0
# the plate attitude's sigma at the start, before the mount is known (deg)
START_ATTITUDE_SIGMA_DEG = 0.5
# the start's vertical position sigma (m): the barometer takes it from there
START_HEIGHT_SIGMA_M = 200.0
# the turn-on bias C's walk, per sqrt(correlation time), in Gauss-Markov sigmas: a chain for O(1)
# updates; 1e-3 (constant in effect) made the online estimate diverge from an unknown start
BIAS_MEAN_WALK = 0.3
# star flow between consecutive frames: a floor per camera axis (x, y, boresight; arcsec) and the
# bias of smeared frames as a fraction of the rotation between them (docs/fusion.md)
STAR_FLOW_FLOOR_ARCSEC = (1.5, 1.5, 8.0)
STAR_FLOW_SMEAR_FRACTION = 0.05
# a trail's gyro bias further than this (chi-square, 3 DOF) from the estimate's is not used
TRAIL_GATE_CHI2 = 25.0
# online the vehicle acceleration is re-estimated every VA_EVERY fixes from the offsets of the
# last VA_WINDOW from their predictions (a flight leaves smooth air: it follows within minutes)
VA_EVERY = 30
VA_WINDOW = 600
# online speed changes: the window of the median, its fewest samples, the track's direction's
# largest sigma (rad) for the rate to be taken along it
SPEED_WINDOW_S = 120.0
SPEED_MIN_SAMPLES = 30
SPEED_MAX_DIRECTION_RAD = 0.05
# the gyro calibration re-solves after an interval longer than this (a turn, s) or every N intervals
GYRO_CAL_TURN_SPAN_S = 3.0
GYRO_CAL_EVERY = 30
# the scale error left after calibration is never taken below this (fraction)
GYRO_SCALE_ERROR_FLOOR = 2e-5
# Gauss-Newton: iterations, step halvings, and the largest position step (m) that ends it
GN_ITERATIONS = 3
GN_STEP_SCALES = (0.5, 0.25, 0.125)
GN_CONVERGED_M = 0.5
GN_COST_RTOL = 1e-3
# iSAM2: relinearise only km-scale moves (thresholds on raw tangent deltas) every N updates
ISAM2_RELINEARIZE_THRESHOLD = 1000.0
ISAM2_RELINEARIZE_SKIP = 10
ISAM2_WILDFIRE_THRESHOLD = 1e3


@dataclass(frozen=True)
class Ablations:
    """Parts of the model a benchmark or test can take out or change (defaults: the model as measured).

    use_fixes: zenith-fix factors (off: attitude and IMU only). use_transport_rate: the
    displacement from the change of zenith over ``transport_rate_baseline_s``, in place of
    fixes. fix_rate: the body rate in the fix's vehicle acceleration from the "plates" around
    the frame or the "gyro". fix_speed_changes: take a change of speed out of the fix.
    smoothing_passes: Gauss-Newton passes of the batch smoother, each with the fix factors
    rebuilt. online_relinearise_s / online_relinearise_dense_s: the online re-solve every
    this many seconds until the dense span, then at each doubling (0: never).
    """

    use_fixes: bool = True
    use_transport_rate: bool = False
    transport_rate_baseline_s: float = 30.0
    fix_rate: str = "plates"
    fix_speed_changes: bool = True
    smoothing_passes: int = 2
    online_relinearise_s: float = 2.0
    online_relinearise_dense_s: float = 120.0

    def __post_init__(self) -> None:
        if self.fix_rate not in FIX_RATES:
            raise InputError(f"fix_rate {self.fix_rate!r}: pass one of {', '.join(FIX_RATES)}")
        _positive(self, "transport_rate_baseline_s", "online_relinearise_dense_s")
        if not (isinstance(self.online_relinearise_s, (int, float)) and 0 <= self.online_relinearise_s < math.inf):
            raise InputError(f"online_relinearise_s={self.online_relinearise_s!r}: pass 0 (never) or seconds after the start")
        if not (isinstance(self.smoothing_passes, int) and self.smoothing_passes >= 1):
            raise InputError(f"smoothing_passes={self.smoothing_passes!r}: pass a whole number of passes, 1 or more")


@dataclass(frozen=True)
class FusionConfig:
    """How the graph is built (docs/fusion.md, "Configuration", has the table with units and meaning).

    The "auto" choices are resolved when the config is made: ``calibrates_gyro`` and
    ``bias_walk_in_manoeuvres`` say what they became.
    """

    imu_grade: str = "tactical"
    coupling: str = "tight"  # "tight": attitude + fix factors; "loose": fix factors only
    use_star_flow: bool = True  # relative rotation between consecutive frames from their stars
    use_star_trails: bool = True  # the rate during an exposure from its stars' smear (image frames only)
    gyro_calibration: str = "auto"  # gyro scale factor and axis error from plate-to-plate rotations
    vehicle_accel_sigma_m_s2: float = 0.005  # what the fix's correction misses; the start of its estimate
    estimate_vehicle_accel: bool = True  # from the fixes' residuals, online and when smoothing
    bias_model: str = "random_walk"  # or "gauss_markov" about an estimated turn-on bias
    manoeuvre_bias_walk: str = "auto"  # widen the accelerometer bias walk where the specific force changes
    keyframe_interval_s: float = 1.0
    gravity_sigma_m_s2: float = 2e-4  # normal field vs the real one: anomalies, deflection ~5"
    baro_sigma_m: float = 1.0
    baro_offset_sigma_m: float = 100.0
    baro_drift_m_rt_s: float = 0.1
    mount_sigma_deg: float = 0.1  # camera-to-IMU mount per axis before calibration (the spec, docs/fusion.md)
    mount_rw_arcsec_rt_s: float = 0.05
    # None: the raw first fix's own error (accelerometer turn-on bias, mount tilt)
    initial_position_sigma_m: float | None = None
    initial_velocity_sigma_m_s: float = 100.0
    huber_k: float = 2.0
    fix_gate_sigma: float = 8.0
    attitude_gate_arcsec: float = 120.0
    attitude_floor_arcsec: float = 0.3
    frame_time_sigma_s: float = 0.002
    max_imu_gap_s: float = 0.05
    no_baro_height_sigma_m: float = 300.0
    fixed_lag_s: float = 0.0  # > 0: gtsam's IncrementalFixedLagSmoother over this many seconds online
    speed_change_floor_m_s2: float = 0.05  # smaller changes of speed stay in the fixes' noise
    # a calibration carried from an earlier flight of the airframe (fusion.calibration; None: the datasheet's)
    calibration: "Calibration | None" = None
    mount_stability_arcsec: float = 20.0  # the mount's shift between flights, per axis: widens the carried mount
    gyro_stability_ppm: float = 200.0  # the gyro scale/axis errors' change between flights: widens the carried ones
    ablations: Ablations = field(default_factory=Ablations)
    # resolved from "auto" (not arguments)
    calibrates_gyro: bool = field(init=False)
    bias_walk_in_manoeuvres: str = field(init=False)

    def __post_init__(self) -> None:
        for name, choices in (("coupling", COUPLINGS), ("gyro_calibration", GYRO_CALIBRATIONS),
                              ("manoeuvre_bias_walk", MANOEUVRE_BIAS_WALKS), ("bias_model", BIAS_MODELS)):
            if getattr(self, name) not in choices:
                raise InputError(f"{name} {getattr(self, name)!r}: pass one of {', '.join(choices)}")
        if not isinstance(self.ablations, Ablations):
            raise InputError(f"ablations={self.ablations!r}: pass starfusion.fusion.Ablations(...)")
        if self.initial_position_sigma_m is not None and not (
                isinstance(self.initial_position_sigma_m, (int, float)) and 0 < self.initial_position_sigma_m < math.inf):
            raise InputError(f"FusionConfig.initial_position_sigma_m={self.initial_position_sigma_m!r}: pass a positive "
                             "number of metres, or None for the first fix's own error")
        _positive(self, "vehicle_accel_sigma_m_s2", "keyframe_interval_s", "gravity_sigma_m_s2", "baro_sigma_m",
                  "mount_sigma_deg", "initial_velocity_sigma_m_s", "huber_k", "speed_change_floor_m_s2")
        if not (self.fixed_lag_s >= 0):
            raise InputError(f"fixed_lag_s={self.fixed_lag_s}: pass 0 (full iSAM2) or a lag in seconds")
        for name in ("mount_stability_arcsec", "gyro_stability_ppm"):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and 0 <= v < math.inf):
                raise InputError(f"FusionConfig.{name}={v!r}: pass a finite number >= 0")
        if self.calibration is not None:
            from starfusion.fusion.calibration import Calibration

            if not isinstance(self.calibration, Calibration):
                raise InputError(f"calibration={self.calibration!r}: pass a starfusion.fusion.calibration.Calibration "
                                 "(read_calibration(path)) or None")
            if self.calibration.imu_grade != self.imu_grade:
                raise InputError(f"the calibration ({self.calibration.label}) is of a {self.calibration.imu_grade} IMU, "
                                 f"this run's imu_grade is {self.imu_grade}: pass --imu-grade "
                                 f"{self.calibration.imu_grade} (the same IMU) or a calibration of this one")
        from starfusion.sim.imu import imu_grade

        grade = imu_grade(self.imu_grade)
        gyro = self.gyro_calibration == "on" if self.gyro_calibration != "auto" else \
            grade.gyro_scale_factor_ppm >= AUTO_GYRO_CALIBRATION_PPM
        walk = self.manoeuvre_bias_walk if self.manoeuvre_bias_walk != "auto" else \
            ("online" if grade.accel_scale_factor_ppm >= AUTO_MANOEUVRE_WALK_PPM else "off")
        object.__setattr__(self, "calibrates_gyro", gyro)
        object.__setattr__(self, "bias_walk_in_manoeuvres", walk)

    def as_metadata(self) -> dict[str, str]:
        """Every setting as flat ``config.NAME`` / ``config.ablations.NAME`` strings (output metadata)."""
        out = {}
        for k, v in asdict(replace(self, calibration=None)).items():
            if k == "calibration":
                out["config.calibration"] = "None" if self.calibration is None else self.calibration.label
            elif isinstance(v, dict):
                out.update({f"config.{k}.{kk}": str(vv) for kk, vv in v.items()})
            else:
                out[f"config.{k}"] = str(v)
        return out


def _positive(obj, *names: str) -> None:
    for name in names:
        v = getattr(obj, name)
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise InputError(f"{type(obj).__name__}.{name}={v!r}: pass a positive number")


__all__ = ["Ablations", "FusionConfig", "BIAS_MODELS", "COUPLINGS", "FIX_RATES", "GYRO_CALIBRATIONS",
           "MANOEUVRE_BIAS_WALKS"]
