"""What one flight estimated that outlives it, carried to the next flight of the same airframe.

``smooth --save-calibration CAL.json`` writes it; ``run`` / ``smooth --calibration CAL.json``
(``FusionConfig.calibration``) start from it (docs/fusion.md, "Calibration carried between
flights"). What is carried, and why:

- the camera-mount misalignment (camera side, ``body_R_cam = nominal @ Exp(m)``) with its 3x3
  marginal covariance from the smoother's final graph. The next flight's mount prior is centred on
  it, its covariance widened by ``FusionConfig.mount_stability_arcsec`` per axis (a mount can shift
  a little between flights: handling, temperature);
- the repeatable part of the accelerometer's bias. The estimator's bias state holds the turn-on
  bias and, folded in at 1 g, the unit's scale factor and axis misalignment (their sum is its
  prior: ``ImuNoise.accel_turn_on_sigma_m_s2``). The turn-on bias is drawn anew at each power
  cycle (docs/sensors.md, "accel turn-on bias": 10 mg consumer MEMS, 1 mg tactical, 25 ug
  navigation); the axis misalignment times g (x, y: 0.05 deg, 0.87 mg on every grade) and the
  scale factor times g (z) are the unit's, the same each flight (``accel_bias_split``). The
  flight's bias estimate b says how much of both there were together; the repeatable part r is
  what it says about the second, by the two parts' priors (``repeatable_part``): on x and y 89 %
  of a navigation unit's estimate is carried, 32 % of a tactical unit's, 0.6 % of a consumer
  unit's. The next flight's bias prior is r with its covariance plus the rest of the grade's;
- the gyro's scale factors and symmetric axis errors (``gyro_calibration.GyroScaleEstimate``), when
  the flight estimated them, with their 6x6 covariance, widened by ``gyro_stability_ppm``;
- the camera's rolling-shutter line time, when the flight's camera_info gave one.

Not carried: the gyro's turn-on bias (a new power cycle), the barometer's offset (the weather), and
the correlation between the carried parts (each is carried with its own marginal: the sum of mount
tilt and accelerometer bias is known better than the start's covariance then says; conservative).
The flight's own bias estimate is in the file for the record.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import numpy as np

from starfusion.errors import InputError

FORMAT = "starfusion.calibration"
VERSION = 1
ARCSEC_RAD = math.pi / 180.0 / 3600.0
GYRO_PARAMS = "s_x, s_y, s_z, m_xy, m_xz, m_yz (w_meas = (I + S) w + b, S symmetric)"
ACCEL_NOTE = ("estimate: the flight's bias at its end, recorded; repeatable: the part of it carried to the next "
              "flight (axis misalignment and scale factor at 1 g), whose bias prior adds the turn-on bias "
              "(docs/fusion.md, 'Calibration carried between flights')")
# the calibration's nominal camera mount differing from the flight's by more than this (rad) is said
NOMINAL_CHANGE_WARN_RAD = 1.0 * ARCSEC_RAD


def _array(value, shape: tuple[int, ...], name: str, what: str) -> np.ndarray:
    try:
        a = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        a = None
    if a is None or a.shape != shape or not np.all(np.isfinite(a)):
        raise InputError(f"{name}={_short(value)}: pass {what}")
    a.setflags(write=False)
    return a


def _covariance(value, n: int, name: str, unit: str) -> np.ndarray:
    c = _array(value, (n, n), name, f"a {n}x{n} covariance ({unit}), finite")
    if not np.allclose(c, c.T, rtol=1e-9, atol=1e-300) or np.min(np.linalg.eigvalsh(0.5 * (c + c.T))) <= 0.0:
        raise InputError(f"{name} is not symmetric positive definite: pass a {n}x{n} covariance ({unit})")
    return c


def _short(value) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


@dataclass(frozen=True, eq=False, kw_only=True)
class GyroCalibration:
    """Gyro scale factors and symmetric axis errors, parameters ``GYRO_PARAMS`` (fractions), 6x6 covariance."""

    params: np.ndarray
    cov: np.ndarray
    intervals: int = 0  # the plate-to-plate intervals they were estimated from

    def __post_init__(self) -> None:
        object.__setattr__(self, "params", _array(self.params, (6,), "GyroCalibration.params",
                                                  f"6 numbers ({GYRO_PARAMS}), fractions"))
        object.__setattr__(self, "cov", _covariance(self.cov, 6, "GyroCalibration.cov", "fractions^2"))
        if isinstance(self.intervals, bool) or not isinstance(self.intervals, (int, np.integer)) or self.intervals < 0:
            raise InputError(f"GyroCalibration.intervals={self.intervals!r}: pass a whole number >= 0")

    @property
    def sigma(self) -> np.ndarray:
        return np.sqrt(np.diag(self.cov))


@dataclass(frozen=True, eq=False, kw_only=True)
class AccelBias:
    """The accelerometer's bias (body axes, m/s^2): the flight's estimate at its end (recorded) and the
    repeatable part of it that is carried (``repeatable_part``), each with its 3x3 covariance.

    model: random_walk (the in-run bias at the end) or gauss_markov (the estimated turn-on bias).
    """

    estimate_m_s2: np.ndarray
    estimate_cov_m2_s4: np.ndarray
    repeatable_m_s2: np.ndarray
    repeatable_cov_m2_s4: np.ndarray
    model: str = "random_walk"

    def __post_init__(self) -> None:
        from starfusion.fusion.config import BIAS_MODELS

        for name in ("estimate", "repeatable"):
            object.__setattr__(self, f"{name}_m_s2", _array(getattr(self, f"{name}_m_s2"), (3,),
                                                            f"AccelBias.{name}_m_s2", "3 numbers, m/s^2"))
            object.__setattr__(self, f"{name}_cov_m2_s4", _covariance(getattr(self, f"{name}_cov_m2_s4"), 3,
                                                                      f"AccelBias.{name}_cov_m2_s4", "m^2/s^4"))
        if self.model not in BIAS_MODELS:
            raise InputError(f"AccelBias.model={self.model!r}: pass one of {', '.join(BIAS_MODELS)}")


def accel_bias_split(imu_grade: str) -> tuple[np.ndarray, np.ndarray]:
    """(repeatable, rest) 1-sigma per body axis (m/s^2) of the estimator's accelerometer bias prior
    (``ImuNoise.accel_turn_on_sigma_m_s2``, the same on every axis; their squares add up to it).

    Repeatable, the unit's own: in level flight gravity makes the axis misalignment a bias on x and y
    (g x 0.05 deg = 0.87 mg on every grade) and the scale factor one on z (g x the grade's). The rest:
    the turn-on bias (a new power cycle) and what of the scale factor the prior folds in on x and y,
    which follows the manoeuvre, not the unit.
    """
    from starfusion.earth import STANDARD_GRAVITY_M_S2
    from starfusion.fusion.preintegration import ImuNoise
    from starfusion.sim.imu import imu_grade as grade_of

    g = grade_of(imu_grade)
    mis = math.radians(g.axis_misalignment_deg)
    repeatable = STANDARD_GRAVITY_M_S2 * np.array([mis, mis, g.accel_scale_factor_ppm * 1e-6])
    total = ImuNoise.from_grade(imu_grade).accel_turn_on_sigma_m_s2
    repeatable = np.minimum(repeatable, total)
    return repeatable, np.sqrt(np.maximum(total**2 - repeatable**2, 0.0))


def repeatable_part(estimate: np.ndarray, estimate_cov: np.ndarray, prior_mean: np.ndarray, prior_cov: np.ndarray,
                    rest_sigma: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The repeatable part r of a bias b = r + t (t the rest, N(0, rest_sigma^2) per axis, independent of r)
    from the flight's estimate of b (N(estimate, estimate_cov)) and r's prior before it -> (mean, covariance).

    r | b is linear: E = m + K (b - m), Var = (I - K) P with K = P (P + diag(s^2))^-1 (prior m, P); over the
    estimate of b, r's mean is m + K (estimate - m) and its covariance (I - K) P + K C K^T.
    """
    P = np.asarray(prior_cov, dtype=np.float64)
    m = np.asarray(prior_mean, dtype=np.float64)
    K = P @ np.linalg.inv(P + np.diag(np.broadcast_to(np.asarray(rest_sigma, dtype=np.float64) ** 2, (3,))))
    cov = (np.eye(3) - K) @ P + K @ np.asarray(estimate_cov) @ K.T
    return m + K @ (np.asarray(estimate) - m), 0.5 * (cov + cov.T)


@dataclass(frozen=True, eq=False, kw_only=True)
class Calibration:
    """A flight's calibration of its airframe (module docstring: what is carried and why).

    mount_misalignment_rad: camera side, body_R_cam = body_R_cam_nominal @ Exp(m); mount_cov_rad2 its
    marginal (small rotations on the camera side). body_R_cam_nominal: the flight's nominal mount (the
    log's body -> camera transform) the misalignment is relative to. gyro: None where the flight did
    not calibrate its gyro. line_time_s: the camera's rolling-shutter row time, None if unknown.
    source, flight_start_utc, flight_end_utc, created_utc, airframe: where it came from.
    """

    mount_misalignment_rad: np.ndarray
    mount_cov_rad2: np.ndarray
    body_R_cam_nominal: np.ndarray
    imu_grade: str
    bias_model: str = "random_walk"
    gyro: GyroCalibration | None = None
    accel_bias: AccelBias | None = None
    line_time_s: float | None = None
    source: str = ""
    flight_start_utc: str = ""
    flight_end_utc: str = ""
    created_utc: str = ""
    airframe: str = ""

    def __post_init__(self) -> None:
        from starfusion.fusion.config import BIAS_MODELS
        from starfusion.sim.imu import IMU_GRADES

        object.__setattr__(self, "mount_misalignment_rad", _array(
            self.mount_misalignment_rad, (3,), "Calibration.mount_misalignment_rad", "3 numbers, rad about the camera axes"))
        object.__setattr__(self, "mount_cov_rad2", _covariance(self.mount_cov_rad2, 3, "Calibration.mount_cov_rad2", "rad^2"))
        R = _array(self.body_R_cam_nominal, (3, 3), "Calibration.body_R_cam_nominal", "a 3x3 rotation matrix")
        if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise InputError("Calibration.body_R_cam_nominal is not a rotation matrix: pass the flight's nominal "
                             "body <- camera rotation (orthonormal, determinant +1)")
        object.__setattr__(self, "body_R_cam_nominal", R)
        if self.imu_grade not in IMU_GRADES:
            raise InputError(f"Calibration.imu_grade={self.imu_grade!r}: pass one of {', '.join(IMU_GRADES)}")
        if self.bias_model not in BIAS_MODELS:
            raise InputError(f"Calibration.bias_model={self.bias_model!r}: pass one of {', '.join(BIAS_MODELS)}")
        for name, kind in (("gyro", GyroCalibration), ("accel_bias", AccelBias)):
            if getattr(self, name) is not None and not isinstance(getattr(self, name), kind):
                raise InputError(f"Calibration.{name}={_short(getattr(self, name))}: pass a {kind.__name__} or None")
        lt = self.line_time_s
        if lt is not None:
            if isinstance(lt, bool) or not isinstance(lt, (int, float)) or not (math.isfinite(lt) and 0 <= lt < 1e-2):
                raise InputError(f"Calibration.line_time_s={lt!r}: pass the rolling shutter's row time in seconds "
                                 "(0 for a global shutter, under 10 ms), or None if unknown")
            object.__setattr__(self, "line_time_s", float(lt))
        for name in ("source", "flight_start_utc", "flight_end_utc", "created_utc", "airframe"):
            if not isinstance(getattr(self, name), str):
                raise InputError(f"Calibration.{name}={_short(getattr(self, name))}: pass text")

    @property
    def mount_sigma_rad(self) -> np.ndarray:
        return np.sqrt(np.diag(self.mount_cov_rad2))

    @property
    def label(self) -> str:
        """Where the calibration came from, in one line (output metadata, messages)."""
        parts = [self.source or "a flight"]
        if self.flight_start_utc:
            parts.append(f"flown {self.flight_start_utc}")
        if self.airframe:
            parts.append(f"airframe {self.airframe}")
        return ", ".join(parts)

    def mount_prior(self, body_R_cam_nominal: np.ndarray, stability_rad: float) -> tuple[np.ndarray, np.ndarray, float]:
        """The next flight's mount prior -> (mount rotation, 3x3 covariance rad^2, the nominals' difference rad).

        The misalignment is re-expressed against this flight's nominal mount (the true mount
        nominal_old @ Exp(m) is the same); the covariance (camera side) keeps its axes and gains
        stability_rad^2 per axis (the mount's shift between flights).
        """
        from starfusion.strapdown import so3_exp, so3_log

        N_new = np.asarray(body_R_cam_nominal, dtype=np.float64)
        A = N_new.T @ self.body_R_cam_nominal
        M0 = A @ so3_exp(self.mount_misalignment_rad)
        return M0, self.mount_cov_rad2 + stability_rad**2 * np.eye(3), float(np.linalg.norm(so3_log(A)))

    def accel_bias_prior(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The next flight's accelerometer bias prior -> (mean, 3x3 covariance: the repeatable part's plus the
        rest of the grade's prior, the turn-on bias's above all: ``accel_bias_split``), or None (the datasheet's)."""
        if self.accel_bias is None:
            return None
        rest = accel_bias_split(self.imu_grade)[1]
        return self.accel_bias.repeatable_m_s2, self.accel_bias.repeatable_cov_m2_s4 + np.diag(rest**2)

    def gyro_prior(self, stability: float) -> tuple[np.ndarray, np.ndarray] | None:
        """The next flight's gyro scale/axis prior -> (6 params, 6x6 covariance widened by stability^2), or None."""
        if self.gyro is None:
            return None
        return self.gyro.params, self.gyro.cov + stability**2 * np.eye(6)

    # -- JSON ----------------------------------------------------------------------------

    def to_json(self) -> dict:
        """The file's content (``read_calibration`` reads it back): angles in arcsec, gyro errors in ppm."""
        mount = {
            "misalignment_cam_arcsec": (self.mount_misalignment_rad / ARCSEC_RAD).tolist(),
            "sigma_arcsec": (self.mount_sigma_rad / ARCSEC_RAD).tolist(),
            "cov_arcsec2": (self.mount_cov_rad2 / ARCSEC_RAD**2).tolist(),
            "body_R_cam_nominal": self.body_R_cam_nominal.tolist(),
        }
        gyro = None if self.gyro is None else {
            "params": GYRO_PARAMS, "params_ppm": (self.gyro.params * 1e6).tolist(),
            "sigma_ppm": (self.gyro.sigma * 1e6).tolist(), "cov_ppm2": (self.gyro.cov * 1e12).tolist(),
            "intervals": int(self.gyro.intervals)}
        a = self.accel_bias
        accel = None if a is None else {
            "repeatable_m_s2": a.repeatable_m_s2.tolist(), "repeatable_sigma_m_s2": np.sqrt(np.diag(a.repeatable_cov_m2_s4)).tolist(),
            "repeatable_cov_m2_s4": a.repeatable_cov_m2_s4.tolist(),
            "estimate_m_s2": a.estimate_m_s2.tolist(), "estimate_sigma_m_s2": np.sqrt(np.diag(a.estimate_cov_m2_s4)).tolist(),
            "estimate_cov_m2_s4": a.estimate_cov_m2_s4.tolist(), "model": a.model, "note": ACCEL_NOTE}
        return {"format": FORMAT, "version": VERSION, "airframe": self.airframe, "imu_grade": self.imu_grade,
                "bias_model": self.bias_model, "source_flight": self.source, "flight_start_utc": self.flight_start_utc,
                "flight_end_utc": self.flight_end_utc, "created_utc": self.created_utc, "camera_mount": mount,
                "gyro_scale_axis": gyro, "accelerometer_bias": accel, "camera_line_time_s": self.line_time_s}

    @classmethod
    def from_json(cls, data, where: str = "calibration") -> "Calibration":
        """A Calibration from ``to_json``'s dict; InputError naming the field (``where``: the file, for the message)."""
        return _from_json(data, where)


def _from_json(data, where: str) -> Calibration:
    def bad(field: str, what: str):
        return InputError(f"{where}: {field} {what}")

    def get(obj, field: str, path: str, what: str, *, optional: bool = False):
        if not isinstance(obj, dict) or field not in obj:
            if optional:
                return None
            raise bad(path, f"is missing: pass {what} (starfusion smooth --save-calibration writes it)")
        return obj[field]

    def arr(obj, field, path, shape, what, scale=1.0):
        value = get(obj, field, path, what)
        try:
            return _array(value, shape, path, what) * scale
        except InputError:
            raise bad(path, f"is {_short(value)}: pass {what}") from None

    def cov(obj, field, path, n, unit, scale):
        c = arr(obj, field, path, (n, n), f"a {n}x{n} covariance ({unit})", scale)
        if not np.allclose(c, c.T, rtol=1e-9, atol=1e-300) or np.min(np.linalg.eigvalsh(0.5 * (c + c.T))) <= 0.0:
            raise bad(path, f"is not symmetric positive definite: pass a {n}x{n} covariance ({unit})")
        return c

    def sigma_agrees(obj, field, path, c, scale):
        s = get(obj, field, path, "", optional=True)
        if s is None:
            return
        n = len(c)
        given = arr(obj, field, path, (n,), f"{n} numbers (the square roots of the covariance's diagonal)", scale)
        if not np.allclose(given, np.sqrt(np.diag(c)), rtol=1e-3, atol=0.0):
            raise bad(path, "disagrees with the covariance's diagonal: edit both, or remove it (the covariance is "
                            "what is used)")

    if not isinstance(data, dict):
        raise InputError(f"{where}: not a JSON object: pass a file written by starfusion smooth --save-calibration")
    if data.get("format") != FORMAT:
        raise bad("format", f"is {_short(data.get('format'))}: pass a file written by starfusion smooth "
                            f"--save-calibration (format {FORMAT!r})")
    if data.get("version") != VERSION:
        raise bad("version", f"is {_short(data.get('version'))}: this starfusion reads version {VERSION}")
    text = {}
    for field in ("airframe", "source_flight", "flight_start_utc", "flight_end_utc", "created_utc"):
        v = data.get(field, "")
        if not isinstance(v, str):
            raise bad(field, f"is {_short(v)}: pass text")
        text[field] = v
    grade = get(data, "imu_grade", "imu_grade", "the IMU's grade (--imu-grade)")
    bias_model = data.get("bias_model", "random_walk")
    mount = get(data, "camera_mount", "camera_mount", "the mount's misalignment, covariance and nominal rotation")
    m = arr(mount, "misalignment_cam_arcsec", "camera_mount.misalignment_cam_arcsec", (3,),
            "3 numbers (arcsec about the camera axes)", ARCSEC_RAD)
    mc = cov(mount, "cov_arcsec2", "camera_mount.cov_arcsec2", 3, "arcsec^2", ARCSEC_RAD**2)
    sigma_agrees(mount, "sigma_arcsec", "camera_mount.sigma_arcsec", mc, ARCSEC_RAD)
    nominal = arr(mount, "body_R_cam_nominal", "camera_mount.body_R_cam_nominal", (3, 3),
                  "the 3x3 nominal body <- camera rotation")
    gyro = None
    g = data.get("gyro_scale_axis")
    if g is not None:
        gc = cov(g, "cov_ppm2", "gyro_scale_axis.cov_ppm2", 6, "ppm^2", 1e-12)
        sigma_agrees(g, "sigma_ppm", "gyro_scale_axis.sigma_ppm", gc, 1e-6)
        intervals = g.get("intervals", 0) if isinstance(g, dict) else 0
        if isinstance(intervals, bool) or not isinstance(intervals, int) or intervals < 0:
            raise bad("gyro_scale_axis.intervals", f"is {_short(intervals)}: pass a whole number >= 0")
        gyro = GyroCalibration(params=arr(g, "params_ppm", "gyro_scale_axis.params_ppm", (6,),
                                          f"6 numbers in ppm ({GYRO_PARAMS})", 1e-6), cov=gc, intervals=intervals)
    accel = None
    a = data.get("accelerometer_bias")
    if a is not None:
        parts = {}
        for name in ("repeatable", "estimate"):
            c = cov(a, f"{name}_cov_m2_s4", f"accelerometer_bias.{name}_cov_m2_s4", 3, "m^2/s^4", 1.0)
            sigma_agrees(a, f"{name}_sigma_m_s2", f"accelerometer_bias.{name}_sigma_m_s2", c, 1.0)
            parts[f"{name}_cov_m2_s4"] = c
            parts[f"{name}_m_s2"] = arr(a, f"{name}_m_s2", f"accelerometer_bias.{name}_m_s2", (3,), "3 numbers (m/s^2)")
        model = a.get("model", "random_walk")
        try:
            accel = AccelBias(model=model, **parts)
        except InputError as exc:
            raise bad("accelerometer_bias.model", f"is {_short(model)}: {exc}") from None
    lt = data.get("camera_line_time_s")
    try:
        return Calibration(mount_misalignment_rad=m, mount_cov_rad2=mc, body_R_cam_nominal=nominal, imu_grade=grade,
                           bias_model=bias_model, gyro=gyro, accel_bias=accel, line_time_s=lt,
                           source=text["source_flight"], flight_start_utc=text["flight_start_utc"],
                           flight_end_utc=text["flight_end_utc"], created_utc=text["created_utc"],
                           airframe=text["airframe"])
    except InputError as exc:  # the remaining fields: say which, in the file's names
        names = {"imu_grade": "imu_grade", "bias_model": "bias_model", "line_time_s": "camera_line_time_s",
                 "body_R_cam_nominal": "camera_mount.body_R_cam_nominal"}
        field = next((v for k, v in names.items() if f"Calibration.{k}" in str(exc)), "")
        raise InputError(f"{where}: {field + ': ' if field else ''}{exc}") from None


def read_calibration(path: str | os.PathLike) -> Calibration:
    """A calibration file (``write_calibration``'s); InputError naming the field that is wrong and what to pass."""
    where = f"calibration {path}"
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise InputError(f"{where}: cannot read it ({exc.strerror or exc}); pass a file written by "
                         "starfusion smooth --save-calibration") from exc
    except UnicodeDecodeError as exc:
        raise InputError(f"{where}: not UTF-8 text ({exc}): pass a JSON file written by "
                         "starfusion smooth --save-calibration") from exc
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(f"{where}: not JSON ({exc}): pass a file written by starfusion smooth --save-calibration") from exc
    return _from_json(data, where)


def write_calibration(path: str | os.PathLike, calibration: Calibration, *,
                      inputs: Iterable[str | os.PathLike | None] = (), option: str = "--save-calibration") -> Path:
    """Write ``calibration`` as JSON to ``path``, atomically (``starfusion.outputs.DurableOutput``); returns the path."""
    from starfusion.outputs import DurableOutput

    output = DurableOutput(path, inputs=inputs, option=option)
    return write_prepared(output, calibration)


def write_prepared(output, calibration: Calibration) -> Path:
    """Write ``calibration`` through an already made ``DurableOutput`` (checked before a long run) and commit it."""
    try:
        with open(output.partial, "w", encoding="utf-8") as f:
            json.dump(calibration.to_json(), f, indent=2)
            f.write("\n")
    except BaseException:
        output.discard()
        raise
    return output.commit()


def calibration_from_run(*, imu_grade: str, bias_model: str, body_R_cam_nominal: np.ndarray,
                         mount_rad: np.ndarray, mount_cov_rad2: np.ndarray, gyro: GyroCalibration | None,
                         accel_bias: AccelBias | None, t_first_ns: int, t_last_ns: int,
                         carried: Calibration | None = None) -> Calibration:
    """The calibration a run ends with. carried: the one it started from (its airframe and line time are kept)."""
    from starfusion.timeutil import format_utc_ns

    now = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
    return Calibration(
        mount_misalignment_rad=mount_rad, mount_cov_rad2=0.5 * (mount_cov_rad2 + mount_cov_rad2.T),
        body_R_cam_nominal=body_R_cam_nominal, imu_grade=imu_grade, bias_model=bias_model, gyro=gyro,
        accel_bias=accel_bias, line_time_s=carried.line_time_s if carried is not None else None,
        flight_start_utc=format_utc_ns(t_first_ns), flight_end_utc=format_utc_ns(t_last_ns), created_utc=now,
        airframe=carried.airframe if carried is not None else "")


__all__ = ["AccelBias", "Calibration", "GyroCalibration", "accel_bias_split", "calibration_from_run", "read_calibration",
           "repeatable_part", "write_calibration", "write_prepared"]
