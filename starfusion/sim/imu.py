"""Inertial-sensor synthesis from flight truth, and the star-camera mount on the body.

Ideal signals (``ideal_imu``), ECEF frame, Earth rate ``w_ie`` constant:

    inertial acceleration  = a_e + 2 w_ie x v_e + w_ie x (w_ie x r_e)
    specific force f_b     = body_R_ecef (inertial acceleration - gravitation(r_e))
                           = body_R_ecef (a_e + 2 w_ie x v_e - gravity(r_e))
    gyro w_ib_b            = angular rate of the body w.r.t. inertial space, body axes

with gravity = gravitation + centrifugal from ``starfusion.earth.GravityModel``
(WGS84 normal gravity, optionally deflected). At rest f_b = -gravity.

Sensor model per triad (accelerometer, gyro), per sample k:

    y_k = (I + diag(s)) (I + M) x_k + b_turn_on + b_gm(t_k) + n_k + vibration_k

- ``s``: scale-factor errors, N(0, grade ppm) per axis, constant per run;
- ``M``: axis misalignment / non-orthogonality, off-diagonal N(0, 0.05 deg),
  independent for the two triads, constant per run;
- ``b_turn_on``: N(0, turn-on sigma) per axis, constant per run;
- ``b_gm``: bias instability as a stationary first-order Gauss-Markov process
  with 1-sigma equal to the grade's bias-instability value and correlation time
  ``bias_correlation_time_s`` (exact discretisation). Its Allan deviation peaks
  at 0.62 sigma near 1.9 tau, close to the 0.664 B floor a flicker bias of
  instability B shows, which is how datasheets define the figure;
- ``n_k``: white noise with per-sample sigma = density x sqrt(rate_hz) (the
  convention under which summed samples give the random walk density x sqrt(t);
  ARW/VRW of the grade);
- vibration (optional): sinusoids plus band-limited Gaussian noise, additive.

Grades are docs/sensors.md, 1-sigma. The table has no gyro scale factor;
``gyro_scale_factor_ppm`` uses typical datasheet values (marked below).

Camera mount: ``NOMINAL_BODY_R_CAM`` points the camera up out of the top of
the vehicle: camera +z (boresight) = body -z (up when level), camera +x (image
right) = body +y (right), camera +y (image down) = body +x (forward). A level
vehicle heading north thus has ``enu_R_cam`` = identity (image right = east,
down = north), the level camera of docs/conventions.md.
``camera_mount`` adds the seeded misalignment (0.1 deg per axis by default).
The IMU frame is the body frame (``body -> imu`` is the identity); the axis
misalignment lives inside the sensor model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.signal import lfilter

from starfusion import earth
from starfusion.errors import InputError
from starfusion.sim.flight import Trajectory, TruthSamples
from starfusion.strapdown import so3_exp

_UG_TO_M_S2 = 1e-6 * earth.STANDARD_GRAVITY_M_S2
_DEG = math.pi / 180.0
_DEG_H_TO_RAD_S = _DEG / 3600.0
_DEG_RT_H_TO_RAD_RT_S = _DEG / 60.0  # deg/sqrt(h) -> rad/sqrt(s)


def _real(value) -> float | None:
    """float(value) for a finite real number (not a bool), else None."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        return None
    v = float(value)
    return v if math.isfinite(v) else None


@dataclass(frozen=True)
class ImuGrade:
    """An IMU class: error magnitudes (1-sigma) in datasheet units, SI views as properties."""

    name: str
    accel_noise_ug_rt_hz: float
    accel_bias_instability_ug: float
    accel_turn_on_bias_mg: float
    accel_scale_factor_ppm: float
    gyro_noise_deg_rt_h: float
    gyro_bias_instability_deg_h: float
    gyro_turn_on_bias_deg_h: float
    gyro_scale_factor_ppm: float
    bias_correlation_time_s: float
    axis_misalignment_deg: float = 0.05

    def __post_init__(self) -> None:
        for name in (
            "accel_noise_ug_rt_hz", "accel_bias_instability_ug", "accel_turn_on_bias_mg", "accel_scale_factor_ppm",
            "gyro_noise_deg_rt_h", "gyro_bias_instability_deg_h", "gyro_turn_on_bias_deg_h", "gyro_scale_factor_ppm",
            "axis_misalignment_deg",
        ):
            v = _real(getattr(self, name))
            if v is None or v < 0:
                raise InputError(f"ImuGrade.{name}={getattr(self, name)!r}: pass a finite, non-negative number")
            object.__setattr__(self, name, v)
        tau = _real(self.bias_correlation_time_s)
        if tau is None or tau <= 0:
            raise InputError(
                f"ImuGrade.bias_correlation_time_s={self.bias_correlation_time_s!r}: pass a positive number of seconds"
            )
        object.__setattr__(self, "bias_correlation_time_s", tau)

    # SI views
    @property
    def accel_noise_m_s2_rt_hz(self) -> float:
        return self.accel_noise_ug_rt_hz * _UG_TO_M_S2

    @property
    def accel_bias_instability_m_s2(self) -> float:
        return self.accel_bias_instability_ug * _UG_TO_M_S2

    @property
    def accel_turn_on_bias_m_s2(self) -> float:
        return self.accel_turn_on_bias_mg * 1e3 * _UG_TO_M_S2

    @property
    def gyro_noise_rad_s_rt_hz(self) -> float:
        return self.gyro_noise_deg_rt_h * _DEG_RT_H_TO_RAD_RT_S

    @property
    def gyro_bias_instability_rad_s(self) -> float:
        return self.gyro_bias_instability_deg_h * _DEG_H_TO_RAD_S

    @property
    def gyro_turn_on_bias_rad_s(self) -> float:
        return self.gyro_turn_on_bias_deg_h * _DEG_H_TO_RAD_S


IMU_GRADES: dict[str, ImuGrade] = {
    "consumer_mems": ImuGrade(
        name="consumer_mems",
        accel_noise_ug_rt_hz=100.0,
        accel_bias_instability_ug=50.0,
        accel_turn_on_bias_mg=10.0,
        accel_scale_factor_ppm=5000.0,  # 0.5 %
        gyro_noise_deg_rt_h=0.007 * 60.0,  # table: 0.007 deg/s/rtHz = 0.42 deg/rt(h)
        gyro_bias_instability_deg_h=5.0,
        gyro_turn_on_bias_deg_h=0.5 * 3600.0,  # table: 0.5 deg/s
        gyro_scale_factor_ppm=5000.0,  # not in the table: typical MEMS datasheet
        bias_correlation_time_s=100.0,
    ),
    "tactical": ImuGrade(
        name="tactical",
        accel_noise_ug_rt_hz=40.0,
        accel_bias_instability_ug=20.0,
        accel_turn_on_bias_mg=1.0,
        accel_scale_factor_ppm=300.0,
        gyro_noise_deg_rt_h=0.15,
        gyro_bias_instability_deg_h=0.5,
        gyro_turn_on_bias_deg_h=10.0,
        gyro_scale_factor_ppm=300.0,  # not in the table: typical tactical datasheet
        bias_correlation_time_s=600.0,
    ),
    "navigation": ImuGrade(
        name="navigation",
        accel_noise_ug_rt_hz=10.0,
        accel_bias_instability_ug=5.0,
        accel_turn_on_bias_mg=0.025,  # table: 25 ug
        accel_scale_factor_ppm=50.0,
        gyro_noise_deg_rt_h=0.002,
        gyro_bias_instability_deg_h=0.003,
        gyro_turn_on_bias_deg_h=0.01,
        gyro_scale_factor_ppm=5.0,  # not in the table: typical ring-laser / fibre-optic gyro
        bias_correlation_time_s=3600.0,
    ),
}


# Error-free sensor (name "ideal"): for mechanization tests and truth-only runs.
IDEAL_GRADE = ImuGrade(
    name="ideal",
    accel_noise_ug_rt_hz=0.0,
    accel_bias_instability_ug=0.0,
    accel_turn_on_bias_mg=0.0,
    accel_scale_factor_ppm=0.0,
    gyro_noise_deg_rt_h=0.0,
    gyro_bias_instability_deg_h=0.0,
    gyro_turn_on_bias_deg_h=0.0,
    gyro_scale_factor_ppm=0.0,
    bias_correlation_time_s=1.0,
    axis_misalignment_deg=0.0,
)
# what the simulator can fly with: the datasheet grades and the error-free one
SIMULATED_IMU_GRADES = (*IMU_GRADES, IDEAL_GRADE.name)


def imu_grade(grade: str | ImuGrade) -> ImuGrade:
    """An ``ImuGrade`` by name (``consumer_mems``, ``tactical``, ``navigation``, ``ideal``), or the grade itself."""
    if isinstance(grade, ImuGrade):
        return grade
    if isinstance(grade, str) and grade in IMU_GRADES:
        return IMU_GRADES[grade]
    if grade == "ideal":
        return IDEAL_GRADE
    raise InputError(f"IMU grade {grade!r} is unknown: pass one of {', '.join(IMU_GRADES)}, 'ideal' or an ImuGrade")


@dataclass(frozen=True)
class VibrationTone:
    """A sinusoidal vibration (e.g. a rotor or engine harmonic) seen by both triads."""

    frequency_hz: float
    accel_amplitude_m_s2: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gyro_amplitude_rad_s: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class VibrationModel:
    """Additive vibration: tones with random phases plus band-limited Gaussian noise.

    Frequencies must lie below the Nyquist frequency of the IMU rate (the model
    has no aliasing). ``band_*_rms`` are per-axis RMS values of the noise in
    ``[band_low_hz, band_high_hz]``.
    """

    tones: tuple[VibrationTone, ...] = ()
    band_low_hz: float = 0.0
    band_high_hz: float = 0.0
    accel_band_rms_m_s2: float = 0.0
    gyro_band_rms_rad_s: float = 0.0


@dataclass(frozen=True)
class ImuErrors:
    """The constant error parameters drawn for one run (truth for calibration tests)."""

    accel_turn_on_bias_m_s2: np.ndarray
    gyro_turn_on_bias_rad_s: np.ndarray
    accel_scale_factor: np.ndarray  # dimensionless, per axis (1e-6 = 1 ppm)
    gyro_scale_factor: np.ndarray
    accel_misalignment: np.ndarray  # M, (3, 3), zero diagonal: y = (I + diag s)(I + M) x
    gyro_misalignment: np.ndarray


@dataclass(frozen=True)
class ImuSamples:
    """Synthesised IMU output and its truth; arrays have time as the first axis.

    accel_body_m_s2 / gyro_body_rad_s: what the sensor reports (specific force,
    inertial angular rate; body FRD axes). *_true_*: the ideal signals.
    accel_bias_body_m_s2 / gyro_bias_body_rad_s: the true bias (turn-on plus
    instability), without noise, scale factor, misalignment or vibration.
    """

    t_s: np.ndarray
    t_utc_ns: np.ndarray
    rate_hz: float
    grade: ImuGrade
    accel_body_m_s2: np.ndarray
    gyro_body_rad_s: np.ndarray
    accel_true_body_m_s2: np.ndarray
    gyro_true_body_rad_s: np.ndarray
    accel_bias_body_m_s2: np.ndarray
    gyro_bias_body_rad_s: np.ndarray
    errors: ImuErrors = field(repr=False)


def ideal_imu(truth: TruthSamples, gravity: earth.GravityModel = earth.GravityModel()) -> tuple[np.ndarray, np.ndarray]:
    """Error-free (specific force body m/s^2, inertial angular rate body rad/s) at the truth samples."""
    r, v, a = truth.position_ecef_m, truth.velocity_ecef_m_s, truth.acceleration_ecef_m_s2
    f_e = a + 2.0 * np.cross(earth.EARTH_RATE_ECEF_RAD_S, v) - gravity.gravity_ecef_m_s2(r)
    f_b = np.einsum("kji,kj->ki", truth.ecef_R_body, f_e)
    return f_b, truth.omega_ib_body_rad_s.copy()


def _gauss_markov(rng: np.random.Generator, n: int, dt_s: float, sigma: float, tau_s: float) -> np.ndarray:
    """(n, 3) stationary first-order Gauss-Markov samples, exact discretisation."""
    phi = math.exp(-dt_s / tau_s)
    w = rng.standard_normal((n, 3))
    u = w * (sigma * math.sqrt(1.0 - phi * phi))
    u[0] = w[0] * sigma  # start in the stationary distribution
    return lfilter([1.0], [1.0, -phi], u, axis=0)


def _band_noise(rng: np.random.Generator, n: int, rate_hz: float, lo_hz: float, hi_hz: float, rms: float) -> np.ndarray:
    spec = np.fft.rfft(rng.standard_normal((n, 3)), axis=0)
    freq = np.fft.rfftfreq(n, 1.0 / rate_hz)
    spec[(freq < lo_hz) | (freq > hi_hz)] = 0.0
    x = np.fft.irfft(spec, n=n, axis=0)
    std = np.std(x, axis=0)
    return x * (rms / np.where(std > 0, std, 1.0))


def _misalignment(rng: np.random.Generator, sigma_rad: float) -> np.ndarray:
    m = rng.standard_normal((3, 3)) * sigma_rad
    np.fill_diagonal(m, 0.0)
    return m


def synthesize_imu(
    trajectory: Trajectory,
    rate_hz: float,
    grade: str | ImuGrade,
    rng: np.random.Generator,
    *,
    gravity: earth.GravityModel = earth.GravityModel(),
    vibration: VibrationModel | None = None,
    duration_s: float | None = None,
    repeatable_rng: np.random.Generator | None = None,
) -> ImuSamples:
    """IMU samples at ``rate_hz`` from t = 0 to ``duration_s`` (default: the whole trajectory).

    Sample k is at ``k / rate_hz`` s. Deterministic for the state of ``rng``
    (draws: turn-on biases, scale factors, misalignments, bias instability,
    white noise, vibration; in that order). repeatable_rng: the unit's repeatable
    errors (scale factors, then axis misalignments, accelerometer first) drawn from
    it instead, the same on every flight of one IMU; ``rng`` makes the same draws
    either way, so the turn-on biases and noise do not change with it.
    """
    g = imu_grade(grade)
    if not isinstance(rng, np.random.Generator):
        raise InputError("rng must be a numpy Generator, e.g. np.random.default_rng(seed)")
    rate = _real(rate_hz)
    if rate is None or not 0 < rate <= 10000:
        raise InputError(f"rate_hz={rate_hz!r}: pass a sample rate in Hz, 0 < rate <= 10000")
    dur = _real(trajectory.duration_s if duration_s is None else duration_s)
    if dur is None or not 0 < dur <= trajectory.duration_s + 1e-9:
        raise InputError(
            f"duration_s={duration_s!r}: pass seconds in (0, {trajectory.duration_s}] (the trajectory's length)"
        )
    n = int(math.floor(dur * rate + 1e-9)) + 1
    t = np.arange(n) / rate
    truth = trajectory.sample(t)
    f_true, w_true = ideal_imu(truth, gravity)

    acc_b0 = rng.standard_normal(3) * g.accel_turn_on_bias_m_s2
    gyr_b0 = rng.standard_normal(3) * g.gyro_turn_on_bias_rad_s
    acc_sf = rng.standard_normal(3) * g.accel_scale_factor_ppm * 1e-6
    gyr_sf = rng.standard_normal(3) * g.gyro_scale_factor_ppm * 1e-6
    mis = g.axis_misalignment_deg * _DEG
    acc_m = _misalignment(rng, mis)
    gyr_m = _misalignment(rng, mis)
    if repeatable_rng is not None:
        if not isinstance(repeatable_rng, np.random.Generator):
            raise InputError("repeatable_rng must be a numpy Generator (or None: drawn from rng)")
        acc_sf = repeatable_rng.standard_normal(3) * g.accel_scale_factor_ppm * 1e-6
        gyr_sf = repeatable_rng.standard_normal(3) * g.gyro_scale_factor_ppm * 1e-6
        acc_m = _misalignment(repeatable_rng, mis)
        gyr_m = _misalignment(repeatable_rng, mis)
    dt = 1.0 / rate
    acc_bias = acc_b0 + _gauss_markov(rng, n, dt, g.accel_bias_instability_m_s2, g.bias_correlation_time_s)
    gyr_bias = gyr_b0 + _gauss_markov(rng, n, dt, g.gyro_bias_instability_rad_s, g.bias_correlation_time_s)
    sq = math.sqrt(rate)
    acc_noise = rng.standard_normal((n, 3)) * (g.accel_noise_m_s2_rt_hz * sq)
    gyr_noise = rng.standard_normal((n, 3)) * (g.gyro_noise_rad_s_rt_hz * sq)

    k_acc = (np.eye(3) + np.diag(acc_sf)) @ (np.eye(3) + acc_m)
    k_gyr = (np.eye(3) + np.diag(gyr_sf)) @ (np.eye(3) + gyr_m)
    accel = f_true @ k_acc.T + acc_bias + acc_noise
    gyro = w_true @ k_gyr.T + gyr_bias + gyr_noise
    if vibration is not None:
        va, vg = _vibration(rng, t, rate, vibration)
        accel += va
        gyro += vg

    errors = ImuErrors(acc_b0, gyr_b0, acc_sf, gyr_sf, acc_m, gyr_m)
    return ImuSamples(
        t_s=t,
        t_utc_ns=truth.t_utc_ns,
        rate_hz=rate,
        grade=g,
        accel_body_m_s2=accel,
        gyro_body_rad_s=gyro,
        accel_true_body_m_s2=f_true,
        gyro_true_body_rad_s=w_true,
        accel_bias_body_m_s2=acc_bias,
        gyro_bias_body_rad_s=gyr_bias,
        errors=errors,
    )


def _vibration(rng, t: np.ndarray, rate: float, vib: VibrationModel) -> tuple[np.ndarray, np.ndarray]:
    nyquist = 0.5 * rate
    va = np.zeros((t.size, 3))
    vg = np.zeros((t.size, 3))
    for tone in vib.tones:
        if not (0.0 < tone.frequency_hz < nyquist):
            raise InputError(
                f"vibration tone at {tone.frequency_hz} Hz is not below the Nyquist frequency {nyquist} Hz of "
                f"{rate} Hz samples: raise rate_hz or drop the tone (aliasing is not modelled)"
            )
        phase = rng.uniform(0.0, 2.0 * math.pi, (2, 3))
        arg = 2.0 * math.pi * tone.frequency_hz * t[:, None]
        va += np.asarray(tone.accel_amplitude_m_s2, dtype=np.float64) * np.sin(arg + phase[0])
        vg += np.asarray(tone.gyro_amplitude_rad_s, dtype=np.float64) * np.sin(arg + phase[1])
    if vib.accel_band_rms_m_s2 > 0.0 or vib.gyro_band_rms_rad_s > 0.0:
        if not (0.0 <= vib.band_low_hz < vib.band_high_hz <= nyquist):
            raise InputError(
                f"vibration band [{vib.band_low_hz}, {vib.band_high_hz}] Hz: pass 0 <= low < high <= {nyquist} Hz (Nyquist)"
            )
        va += _band_noise(rng, t.size, rate, vib.band_low_hz, vib.band_high_hz, vib.accel_band_rms_m_s2)
        vg += _band_noise(rng, t.size, rate, vib.band_low_hz, vib.band_high_hz, vib.gyro_band_rms_rad_s)
    return va, vg


# --- camera mount ---------------------------------------------------------------------

NOMINAL_BODY_R_CAM = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
NOMINAL_BODY_R_CAM.setflags(write=False)


@dataclass(frozen=True)
class CameraMount:
    """Star camera on the body: ``body_R_cam = NOMINAL_BODY_R_CAM @ exp([misalignment_cam_rad]x)``.

    misalignment_cam_rad: small rotation about the camera's own axes (x, y, z),
    the mounting error the estimator must calibrate.
    """

    body_R_cam: np.ndarray
    misalignment_cam_rad: np.ndarray

    @property
    def misalignment_cam_deg(self) -> np.ndarray:
        return np.degrees(self.misalignment_cam_rad)


def camera_mount(rng: np.random.Generator | None = None, misalignment_sigma_deg: float = 0.1) -> CameraMount:
    """The up-looking camera mount, misaligned by N(0, sigma) per camera axis (nominal if rng is None)."""
    sigma = _real(misalignment_sigma_deg)
    if sigma is None or sigma < 0:
        raise InputError(f"misalignment_sigma_deg={misalignment_sigma_deg!r}: pass a non-negative number of degrees")
    if rng is None:
        mis = np.zeros(3)
    elif isinstance(rng, np.random.Generator):
        mis = rng.standard_normal(3) * math.radians(sigma)
    else:
        raise InputError("rng must be a numpy Generator (or None for the nominal mount)")
    body_R_cam = NOMINAL_BODY_R_CAM @ so3_exp(mis)
    body_R_cam.setflags(write=False)
    mis.setflags(write=False)
    return CameraMount(body_R_cam=body_R_cam, misalignment_cam_rad=mis)


def body_R_cam(misalignment_cam_deg=(0.0, 0.0, 0.0)) -> np.ndarray:
    """``NOMINAL_BODY_R_CAM`` rotated by a given misalignment about the camera axes (degrees)."""
    mis = np.asarray(misalignment_cam_deg, dtype=np.float64)
    if mis.shape != (3,) or not np.all(np.isfinite(mis)):
        raise InputError(f"misalignment_cam_deg={misalignment_cam_deg!r}: pass 3 finite angles in degrees")
    return NOMINAL_BODY_R_CAM @ so3_exp(np.radians(mis))
