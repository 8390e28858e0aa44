"""Typed flight-log streams (pure: numpy only, no file access).

Conventions (frames, rotations, quaternions wxyz, time as int ns POSIX UTC)
are in docs/conventions.md; what each MCAP topic holds is in
docs/flight_log.md. Every stream validates itself on construction, so code
that receives one can trust it: times strictly increasing int64 ns, arrays of
the stated shapes, required values finite. Arrays are made read-only.
"""

from __future__ import annotations

import enum
import functools
import math
from dataclasses import dataclass, field
from typing import Any, Iterator, Protocol, Sequence

import numpy as np

from starfusion.camera import MAX_LINE_TIME_S, CameraModel
from starfusion.errors import InputError
from starfusion.flightlog.rosbag2_dir import Rosbag2Metadata

# camera_info channel metadata keys of the rolling shutter (docs/flight_log.md)
ROLLING_SHUTTER_LINE_TIME_KEY = "starfusion.line_time_s"
ROLLING_SHUTTER_DIRECTION_KEY = "starfusion.readout_direction"


class IssueKind(enum.StrEnum):
    """What went wrong while reading a flight log (docs/flight_log.md, "Issues")."""

    TRUNCATED = "truncated"  # the file ends early; what follows the cut is lost
    CORRUPT = "corrupt"  # bytes that cannot be read where data were (bad chunk, bad record, bad metadata)
    DAMAGED = "damaged"  # damaged bytes that hold no data (magic, footer, summary): read without them, nothing lost
    LOST = "lost"  # messages known to exist (summary counts, sequence gaps) but not read
    MISSING_TOPIC = "missing_topic"
    WRONG_TYPE = "wrong_type"  # topic carries a message type the reader does not take
    UNDECODABLE = "undecodable"  # a message whose bytes do not decode with its schema
    NONFINITE = "nonfinite"  # NaN or inf in a sample; the sample is dropped
    OUT_OF_RANGE = "out_of_range"  # e.g. latitude beyond +-90 deg; dropped
    NON_MONOTONIC = "non_monotonic"  # stamps go backwards in file order; sorted
    DUPLICATE_STAMP = "duplicate_stamp"  # same stamp as an earlier sample; later one dropped
    STAMP_MISMATCH = "stamp_mismatch"  # MCAP log_time differs from the header stamp
    STAMP_MISSING = "stamp_missing"  # header stamp zero; log_time used instead
    TIME_BASE = "time_base"  # stamps that cannot be POSIX UTC (e.g. time since boot)
    UNITS_SUSPECT = "units_suspect"  # magnitudes that suggest deg/s or g; not rescaled
    GAP = "gap"  # a long interval without samples
    BAD_QUATERNION = "bad_quaternion"  # not unit norm
    BAD_IMAGE = "bad_image"  # unsupported encoding, wrong size, undecodable
    CAMERA_INFO = "camera_info"  # uncalibrated, changed mid-log, size mismatch
    MISSING_TRANSFORM = "missing_transform"
    TRANSFORM_CHANGED = "transform_changed"  # a static transform given twice with different values; the later wins
    SCHEMA_FALLBACK = "schema_fallback"  # file's schema text unparseable; built-in definition used
    BAG_METADATA = "bag_metadata"  # rosbag2 metadata.yaml absent, unusable or disagreeing with the files (informational)


# Kinds that mean data that was in the file did not reach the streams.
LOSS_KINDS = frozenset(
    {
        IssueKind.TRUNCATED,
        IssueKind.CORRUPT,
        IssueKind.LOST,
        IssueKind.UNDECODABLE,
        IssueKind.NONFINITE,
        IssueKind.OUT_OF_RANGE,
        IssueKind.DUPLICATE_STAMP,
        IssueKind.BAD_QUATERNION,
        IssueKind.BAD_IMAGE,
        IssueKind.WRONG_TYPE,
    }
)


@dataclass(frozen=True)
class FlightLogTopics:
    """Topic names of a flight log; the defaults are docs/flight_log.md."""

    imu: str = "/imu"
    image: str = "/star_camera/image"
    camera_info: str = "/star_camera/camera_info"
    exposure: str = "/star_camera/exposure"
    tf_static: str = "/tf_static"
    tf: str = "/tf"  # mountings published there (constant edges) count as static
    gnss: str = "/gps/fix"
    baro: str = "/baro"
    truth: str = "/truth/state"
    zenith_fix: str = "/starfusion/zenith_fix"
    trajectory: str = "/starfusion/trajectory"


DEFAULT_TOPICS = FlightLogTopics()


@dataclass(frozen=True)
class LogIssue:
    """One problem found while reading.

    topic: the topic, or "" for the file as a whole. index: the first affected
    message, counted on that topic in file order from 0 (None for file-level
    issues). indices: every affected message index (every dropped sample is
    listed here; kinds that drop nothing, such as ``stamp_mismatch``, list at
    most the first 1000). kind: an ``IssueKind``. message: what happened and
    what the reader did about it.
    """

    topic: str
    index: int | None
    kind: IssueKind
    message: str
    indices: tuple[int, ...] = ()

    def __str__(self) -> str:
        where = self.topic or "file"
        if self.index is not None:
            where += f" #{self.index}"
        return f"[{self.kind}] {where}: {self.message}"


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a, copy=True)
    a.setflags(write=False)
    return a


def _times(name: str, t_ns, allow_equal: bool = False) -> np.ndarray:
    t = np.asarray(t_ns)
    if t.ndim != 1:
        raise InputError(f"{name}: pass a 1-D array of int ns, got shape {t.shape}")
    if t.size and t.dtype.kind not in "iu":
        raise InputError(f"{name}: times must be integer ns since the POSIX epoch (UTC), got dtype {t.dtype}")
    t = t.astype(np.int64)
    d = np.diff(t)
    if d.size and (d.min() < 0 or (not allow_equal and d.min() == 0)):
        i = int(np.argmax(d < 0 if allow_equal else d <= 0)) + 1
        raise InputError(
            f"{name}: times must be strictly increasing; sample {i} ({t[i]}) follows {t[i - 1]}. "
            "Sort them and drop duplicates (read_flight_log does and reports it)"
        )
    return _readonly(t)


def _array(name: str, values, shape_tail: tuple[int, ...], n: int, finite: bool = True, dtype=np.float64) -> np.ndarray:
    a = np.asarray(values, dtype=dtype)
    if n == 0 and a.size == 0:
        a = a.reshape((0,) + shape_tail)
    if a.shape != (n,) + shape_tail:
        raise InputError(f"{name}: expected shape {(n,) + shape_tail}, got {a.shape}")
    if finite and a.size and not np.all(np.isfinite(a)):
        bad = int(np.flatnonzero(~np.isfinite(a.reshape(n, -1)).all(axis=1))[0])
        raise InputError(f"{name}: sample {bad} is not finite; drop it first")
    return _readonly(a)


def R_from_quat_wxyz(q_wxyz) -> np.ndarray:
    """Unit quaternion(s) (..., 4) wxyz -> rotation matrices (..., 3, 3) (a_R_b for a_quat_wxyz_b)."""
    q = np.asarray(q_wxyz, dtype=np.float64)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - w * z)
    R[..., 0, 2] = 2 * (x * z + w * y)
    R[..., 1, 0] = 2 * (x * y + w * z)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - w * x)
    R[..., 2, 0] = 2 * (x * z - w * y)
    R[..., 2, 1] = 2 * (y * z + w * x)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def quat_wxyz_from_R(R) -> np.ndarray:
    """Rotation matrix (3, 3) -> unit quaternion wxyz with w >= 0 (Shepperd's method)."""
    m = np.asarray(R, dtype=np.float64)
    if m.shape != (3, 3):
        raise InputError(f"rotation matrix: expected shape (3, 3), got {m.shape}")
    tr = np.trace(m)
    if tr > 0:
        s = 2.0 * math.sqrt(1.0 + tr)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


_QUAT_TOL = 1e-6  # |norm - 1| accepted as unit: float64 round trips are exact to ~1e-16


def _unit_quats(name: str, q: np.ndarray) -> np.ndarray:
    if q.size:
        dev = np.abs(np.linalg.norm(q.reshape(-1, 4), axis=1) - 1.0)
        if dev.max() > _QUAT_TOL:
            i = int(np.argmax(dev > _QUAT_TOL))
            raise InputError(f"{name}: quaternion {i} has norm {1 + dev[i]:.9f}; pass unit quaternions (w, x, y, z)")
    return q


@dataclass(frozen=True, eq=False)
class ImuStream:
    """IMU samples: specific force and angular rate in the body (IMU) axes.

    t_ns: (N,) int64 sensor time, ns since the POSIX epoch (UTC).
    accel_body_m_s2: (N, 3) specific force (what an accelerometer measures;
    about +9.8 m/s^2 upward at rest). gyro_body_rad_s: (N, 3) angular rate.
    frame_id: the frame the axes belong to (``body_R_<frame_id>`` is in the
    log's static transforms).
    """

    t_ns: np.ndarray
    accel_body_m_s2: np.ndarray
    gyro_body_rad_s: np.ndarray
    frame_id: str = "imu"

    def __post_init__(self) -> None:
        t = _times("ImuStream.t_ns", self.t_ns)
        object.__setattr__(self, "t_ns", t)
        object.__setattr__(self, "accel_body_m_s2", _array("ImuStream.accel_body_m_s2", self.accel_body_m_s2, (3,), len(t)))
        object.__setattr__(self, "gyro_body_rad_s", _array("ImuStream.gyro_body_rad_s", self.gyro_body_rad_s, (3,), len(t)))

    def __len__(self) -> int:
        return len(self.t_ns)

    @classmethod
    def empty(cls, frame_id: str = "imu") -> "ImuStream":
        return cls(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3)), frame_id)


@dataclass(frozen=True, eq=False)
class CameraInfo:
    """Star-camera calibration as in sensor_msgs/CameraInfo.

    K: (3, 3) intrinsics in pixels, OpenCV/ROS convention (pixel centres at
    integer coordinates, (0, 0) the centre of the top-left pixel, the same as
    docs/conventions.md). D: distortion coefficients of ``distortion_model``
    ("plumb_bob": k1, k2, p1, p2, k3). line_time_s / readout_direction: the
    rolling shutter (``CameraModel``); sensor_msgs/CameraInfo has no field for
    it, so the log carries it as the camera_info channel's metadata
    (docs/flight_log.md; absent: a global shutter).
    """

    width_px: int
    height_px: int
    K: np.ndarray
    D: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)
    frame_id: str = "star_camera"
    distortion_model: str = "plumb_bob"
    line_time_s: float = 0.0
    readout_direction: int = 1

    def __post_init__(self) -> None:
        if int(self.width_px) <= 0 or int(self.height_px) <= 0:
            raise InputError(f"CameraInfo size {self.width_px}x{self.height_px} px: pass positive width and height")
        object.__setattr__(self, "width_px", int(self.width_px))
        object.__setattr__(self, "height_px", int(self.height_px))
        k = np.asarray(self.K, dtype=np.float64)
        if k.size != 9:
            raise InputError(f"CameraInfo.K: pass a 3x3 matrix (9 values), got {k.size}")
        k = k.reshape(3, 3)
        if not np.all(np.isfinite(k)):
            raise InputError("CameraInfo.K: values must be finite")
        object.__setattr__(self, "K", _readonly(k))
        d = tuple(float(c) for c in self.D)
        if not all(math.isfinite(c) for c in d):
            raise InputError(f"CameraInfo.D {d}: values must be finite")
        object.__setattr__(self, "D", d)
        lt = float(self.line_time_s)
        if not (math.isfinite(lt) and 0.0 <= lt <= MAX_LINE_TIME_S) or self.readout_direction not in (1, -1):
            raise InputError(f"CameraInfo rolling shutter line_time_s={self.line_time_s}, readout_direction="
                             f"{self.readout_direction}: pass 0 to {MAX_LINE_TIME_S} s and +1 or -1")
        object.__setattr__(self, "line_time_s", lt)
        object.__setattr__(self, "readout_direction", int(self.readout_direction))

    @property
    def is_calibrated(self) -> bool:
        # ROS: "clients may assume that K[0] == 0.0 indicates an uncalibrated camera"
        return self.K[0, 0] != 0.0

    def to_camera_model(self) -> CameraModel:
        """-> ``starfusion.camera.CameraModel``; refuses what it cannot represent."""
        if not self.is_calibrated:
            raise InputError("camera_info is uncalibrated (K[0] = 0); pass a calibrated camera, e.g. from `starfusion calibrate`")
        if self.K[0, 1] != 0.0 or self.K[1, 0] != 0.0 or tuple(self.K[2]) != (0.0, 0.0, 1.0):
            raise InputError(f"camera_info K {self.K.tolist()} has skew or a non-[0 0 1] last row, which CameraModel cannot represent")
        model = self.distortion_model.strip().lower()
        if model not in ("plumb_bob", "") or (model == "" and any(self.D)):
            raise InputError(
                f"camera_info distortion model {self.distortion_model!r} is not supported; "
                "pass plumb_bob (k1, k2, p1, p2, k3)"
            )
        d = self.D if self.D else (0.0,) * 5
        if len(d) not in (4, 5):
            raise InputError(f"camera_info plumb_bob D has {len(d)} coefficients; pass 4 or 5 (k1, k2, p1, p2[, k3])")
        return CameraModel(
            width_px=self.width_px,
            height_px=self.height_px,
            fx_px=float(self.K[0, 0]),
            fy_px=float(self.K[1, 1]),
            cx_px=float(self.K[0, 2]),
            cy_px=float(self.K[1, 2]),
            dist_coeffs=tuple(d),
            line_time_s=self.line_time_s,
            readout_direction=self.readout_direction,
        )

    @classmethod
    def from_camera_model(cls, model: CameraModel, frame_id: str = "star_camera") -> "CameraInfo":
        return cls(model.width_px, model.height_px, model.K, tuple(model.dist_coeffs), frame_id, "plumb_bob",
                   model.line_time_s, model.readout_direction)

    def channel_metadata(self) -> dict[str, str]:
        """The rolling shutter as the camera_info channel's metadata (docs/flight_log.md)."""
        return {ROLLING_SHUTTER_LINE_TIME_KEY: repr(self.line_time_s),
                ROLLING_SHUTTER_DIRECTION_KEY: str(self.readout_direction)}

    def same_as(self, other: "CameraInfo") -> bool:
        return (
            self.width_px == other.width_px
            and self.height_px == other.height_px
            and np.array_equal(self.K, other.K)
            and self.D == other.D
            and self.frame_id == other.frame_id
            and self.distortion_model == other.distortion_model
            and self.line_time_s == other.line_time_s
            and self.readout_direction == other.readout_direction
        )


@dataclass(frozen=True, eq=False)
class StaticTransform:
    """A fixed transform from /tf_static: the pose of ``child`` in ``parent``.

    ``v_parent = parent_R_child @ v_child + translation_m``; translation_m is the
    child origin in the parent frame. The quaternion is wxyz (ROS stores xyzw;
    the reader and writer convert at the seam).
    """

    parent: str
    child: str
    translation_m: np.ndarray
    parent_quat_wxyz_child: np.ndarray
    t_ns: int = 0

    def __post_init__(self) -> None:
        if not self.parent or not self.child or self.parent == self.child:
            raise InputError(f"StaticTransform {self.parent!r} -> {self.child!r}: pass two different, non-empty frame names")
        object.__setattr__(self, "translation_m", _array("StaticTransform.translation_m", np.reshape(self.translation_m, (1, 3)), (3,), 1)[0])
        q = _array("StaticTransform.parent_quat_wxyz_child", np.reshape(self.parent_quat_wxyz_child, (1, 4)), (4,), 1)[0]
        object.__setattr__(self, "parent_quat_wxyz_child", _unit_quats("StaticTransform.parent_quat_wxyz_child", q))
        object.__setattr__(self, "t_ns", int(self.t_ns))

    @property
    def parent_R_child(self) -> np.ndarray:
        return R_from_quat_wxyz(self.parent_quat_wxyz_child)

    @classmethod
    def from_rotation(cls, parent: str, child: str, parent_R_child, translation_m=(0.0, 0.0, 0.0), t_ns: int = 0) -> "StaticTransform":
        return cls(parent, child, np.asarray(translation_m, dtype=np.float64), quat_wxyz_from_R(parent_R_child), t_ns)


# sensor_msgs/NavSatStatus and NavSatFix constants
STATUS_NO_FIX = -1
STATUS_FIX = 0
COVARIANCE_TYPE_UNKNOWN = 0
COVARIANCE_TYPE_KNOWN = 3


@dataclass(frozen=True, eq=False)
class GnssStream:
    """NavSatFix-shaped positions: GNSS (/gps/fix) and starfusion's own outputs.

    latitude_deg, longitude_deg: WGS84; ``latitude_kind`` says "geodetic"
    (GNSS, ellipsoid normal) or "astronomical" (zenith fixes, plumb line).
    altitude_m: above the WGS84 ellipsoid, NaN where unknown.
    covariance_m2: (N, 3, 3) East-North-Up, as in NavSatFix. status: (N,) int8
    NavSatStatus (-1 no fix, 0 fix, 1 SBAS, 2 GBAS). covariance_type: (N,)
    uint8 (0 unknown, 1 approximated, 2 diagonal known, 3 known).
    """

    t_ns: np.ndarray
    latitude_deg: np.ndarray
    longitude_deg: np.ndarray
    altitude_m: np.ndarray
    covariance_m2: np.ndarray
    status: np.ndarray
    covariance_type: np.ndarray
    frame_id: str = "gps"
    latitude_kind: str = "geodetic"

    def __post_init__(self) -> None:
        t = _times("GnssStream.t_ns", self.t_ns)
        n = len(t)
        object.__setattr__(self, "t_ns", t)
        for name in ("latitude_deg", "longitude_deg"):
            object.__setattr__(self, name, _array(f"GnssStream.{name}", getattr(self, name), (), n))
        object.__setattr__(self, "altitude_m", _array("GnssStream.altitude_m", self.altitude_m, (), n, finite=False))
        if np.any(np.isinf(self.altitude_m)):
            raise InputError("GnssStream.altitude_m: inf is not an altitude; use NaN for unknown")
        object.__setattr__(self, "covariance_m2", _array("GnssStream.covariance_m2", self.covariance_m2, (3, 3), n))
        object.__setattr__(self, "status", _array("GnssStream.status", self.status, (), n, dtype=np.int8))
        object.__setattr__(self, "covariance_type", _array("GnssStream.covariance_type", self.covariance_type, (), n, dtype=np.uint8))
        if n and (np.abs(self.latitude_deg).max() > 90.0 or np.abs(self.longitude_deg).max() > 360.0):
            raise InputError("GnssStream: latitude beyond +-90 deg or longitude beyond +-360 deg")
        if self.latitude_kind not in ("geodetic", "astronomical"):
            raise InputError(f"GnssStream.latitude_kind {self.latitude_kind!r}: pass 'geodetic' or 'astronomical'")

    def __len__(self) -> int:
        return len(self.t_ns)

    @classmethod
    def empty(cls, frame_id: str = "gps", latitude_kind: str = "geodetic") -> "GnssStream":
        z = np.zeros(0)
        return cls(np.zeros(0, np.int64), z, z, z, np.zeros((0, 3, 3)), np.zeros(0, np.int8), np.zeros(0, np.uint8), frame_id, latitude_kind)


@dataclass(frozen=True, eq=False)
class BaroStream:
    """Static pressure from a barometric altimeter (/baro, sensor_msgs/msg/FluidPressure).

    t_ns: (N,) int64 sensor time, ns since the POSIX epoch (UTC).
    pressure_pa: (N,) static pressure in Pa (not hPa), positive. variance_pa2:
    (N,) variance of each sample in Pa^2 (0 = unknown, as in FluidPressure).
    ``starfusion.baro`` converts pressure to standard-atmosphere height.
    """

    t_ns: np.ndarray
    pressure_pa: np.ndarray
    variance_pa2: np.ndarray
    frame_id: str = "baro"

    def __post_init__(self) -> None:
        t = _times("BaroStream.t_ns", self.t_ns)
        n = len(t)
        object.__setattr__(self, "t_ns", t)
        object.__setattr__(self, "pressure_pa", _array("BaroStream.pressure_pa", self.pressure_pa, (), n))
        object.__setattr__(self, "variance_pa2", _array("BaroStream.variance_pa2", self.variance_pa2, (), n))
        if n and self.pressure_pa.min() <= 0:
            i = int(np.argmax(self.pressure_pa <= 0))
            raise InputError(f"BaroStream.pressure_pa: sample {i} is {self.pressure_pa[i]} Pa; pass positive pressures in Pa")
        if n and self.variance_pa2.min() < 0:
            i = int(np.argmax(self.variance_pa2 < 0))
            raise InputError(f"BaroStream.variance_pa2: sample {i} is {self.variance_pa2[i]} Pa^2; pass a variance >= 0 (0 = unknown)")

    def __len__(self) -> int:
        return len(self.t_ns)

    @classmethod
    def empty(cls, frame_id: str = "baro") -> "BaroStream":
        return cls(np.zeros(0, np.int64), np.zeros(0), np.zeros(0), frame_id)


@dataclass(frozen=True, eq=False)
class TruthStream:
    """Simulator ground truth (/truth/state, starfusion_msgs/msg/NavState).

    position_ecef_m, velocity_ecef_m_s: (N, 3) of the body origin in ECEF
    (ITRS, WGS84 axes). ecef_quat_wxyz_body: (N, 4) attitude, the rotation
    mapping body vectors to ECEF. accel_bias_m_s2, gyro_bias_rad_s: (N, 3)
    true sensor biases in body axes. metadata: run-level truth (e.g.
    "imu_grade", "body_R_cam" 3x3, "clock_offset_s", "seed"), JSON values.
    """

    t_ns: np.ndarray
    position_ecef_m: np.ndarray
    velocity_ecef_m_s: np.ndarray
    ecef_quat_wxyz_body: np.ndarray
    accel_bias_m_s2: np.ndarray
    gyro_bias_rad_s: np.ndarray
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        t = _times("TruthStream.t_ns", self.t_ns)
        n = len(t)
        object.__setattr__(self, "t_ns", t)
        for name in ("position_ecef_m", "velocity_ecef_m_s", "accel_bias_m_s2", "gyro_bias_rad_s"):
            object.__setattr__(self, name, _array(f"TruthStream.{name}", getattr(self, name), (3,), n))
        q = _array("TruthStream.ecef_quat_wxyz_body", self.ecef_quat_wxyz_body, (4,), n)
        object.__setattr__(self, "ecef_quat_wxyz_body", _unit_quats("TruthStream.ecef_quat_wxyz_body", q))
        object.__setattr__(self, "metadata", dict(self.metadata))

    def __len__(self) -> int:
        return len(self.t_ns)

    @property
    def ecef_R_body(self) -> np.ndarray:
        """(N, 3, 3) rotation matrices body -> ECEF."""
        return R_from_quat_wxyz(self.ecef_quat_wxyz_body)

    @classmethod
    def empty(cls) -> "TruthStream":
        z3 = np.zeros((0, 3))
        return cls(np.zeros(0, np.int64), z3, z3, np.zeros((0, 4)), z3, z3)


@dataclass(frozen=True, eq=False)
class CameraFrame:
    """One decoded star-camera frame.

    t_ns: mid-exposure, ns since the POSIX epoch (UTC). image: 2-D uint16 or
    uint8, ``[row, col]`` (docs/conventions.md). exposure_s: NaN if the log
    does not say. encoding: "mono16", "mono8" (raw sensor_msgs/Image) or
    "png" (sensor_msgs/CompressedImage). index: position in
    ``FlightLog.frame_times_ns``.
    """

    t_ns: int
    image: np.ndarray
    exposure_s: float = math.nan
    encoding: str = "mono16"
    frame_id: str = "star_camera"
    index: int = 0

    def __post_init__(self) -> None:
        img = np.asarray(self.image)
        if img.ndim != 2 or img.dtype not in (np.uint8, np.uint16) or img.size == 0:
            raise InputError(f"CameraFrame.image: pass a non-empty 2-D uint8 or uint16 array, got {img.dtype} {img.shape}")
        if self.encoding not in ("mono16", "mono8", "png"):
            raise InputError(f"CameraFrame.encoding {self.encoding!r}: pass 'mono16', 'mono8' or 'png'")
        object.__setattr__(self, "t_ns", int(self.t_ns))
        object.__setattr__(self, "exposure_s", float(self.exposure_s))


class FrameSource(Protocol):
    """Where ``FlightLog.frames()`` gets pixels from (the reader re-reads the file)."""

    def read_frames(self, indices: Sequence[int]) -> Iterator[CameraFrame]: ...


# The estimator's body axes are FRD (docs/conventions.md); a log's body frame may be FRD or FLU (REP 103).
BODY_AXES = ("frd", "flu")
FRD_R_FLU = np.diag([1.0, -1.0, -1.0])  # 180 deg about x: the same rotation both ways


@dataclass(frozen=True, eq=False)
class BodyMounting:
    """The IMU's and the star camera's mounting, resolved through the log's tf tree.

    body_frame: the log's frame taken as the vehicle body (``--body-frame``;
    default the root of the tree holding both sensors). body_axes: that
    frame's axes, "frd" or "flu". body_R_imu / body_R_cam: IMU and camera axes
    -> the estimator's body, which is always FRD (docs/conventions.md):
    ``body_R_x = frd_R_frame @ frame_R_x``. imu_chain / camera_chain: the
    frames walked from body_frame to each sensor's frame. Translations (lever
    arms) are not used.
    """

    body_frame: str
    body_axes: str
    body_R_imu: np.ndarray
    body_R_cam: np.ndarray
    imu_chain: tuple[str, ...] = ()
    camera_chain: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.body_axes not in BODY_AXES:
            raise InputError(f"BodyMounting.body_axes {self.body_axes!r}: pass one of {', '.join(BODY_AXES)}")
        for name in ("body_R_imu", "body_R_cam"):
            R = np.array(getattr(self, name), dtype=np.float64)
            if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-9) or np.linalg.det(R) < 0:
                raise InputError(f"BodyMounting.{name} must be a 3x3 rotation matrix")
            R.setflags(write=False)
            object.__setattr__(self, name, R)

    @property
    def frame_R_body(self) -> np.ndarray:
        """The estimator's (FRD) body axes -> the axes of ``body_frame`` (identity for an FRD frame)."""
        return FRD_R_FLU.copy() if self.body_axes == "flu" else np.eye(3)


@dataclass(frozen=True)
class TopicInfo:
    """A topic as found in the file: its message type(s) and how many messages were read."""

    topic: str
    schema_names: tuple[str, ...]
    message_count: int
    first_t_ns: int | None
    last_t_ns: int | None


@dataclass(frozen=True, eq=False)
class FlightLog:
    """Everything read from one flight log (docs/flight_log.md).

    Frames are not held in memory: ``frame_times_ns`` and
    ``frame_exposures_s`` list them, ``frames()`` decodes them one at a time
    from the file (which must stay where it was, or open, if a file object was
    read). Streams are always present, empty when their topic is absent
    (``baro`` defaults to an empty stream: logs before /baro have none).
    ``metadata`` maps MCAP metadata record names to their key/value strings.
    ``issues`` lists every problem found while reading, including every
    dropped sample.
    """

    source: str
    imu: ImuStream
    camera_info: CameraInfo | None
    frame_times_ns: np.ndarray
    frame_exposures_s: np.ndarray
    static_transforms: tuple[StaticTransform, ...]
    gnss: GnssStream
    truth: TruthStream
    zenith_fixes: GnssStream
    trajectories: dict[str, GnssStream]
    metadata: dict[str, dict[str, str]]
    topics: dict[str, TopicInfo]
    issues: list[LogIssue]
    frame_encodings: tuple[str, ...] = ()
    frame_source: FrameSource | None = field(default=None, repr=False)
    baro: BaroStream = field(default_factory=BaroStream.empty)
    mounting: BodyMounting | None = None  # None: the tf tree does not place both sensors (see the issues)
    topic_choices: dict[str, Any] = field(default_factory=dict)  # role -> topic_map.TopicChoice (what serves each stream, why)
    bag: Rosbag2Metadata | None = None  # a rosbag2 directory's metadata.yaml (rosbag2_dir); None for a file
    recorder_latency_ms: dict[str, tuple[float, float]] = field(default_factory=dict)  # topic -> (median, max) log_time - stamp

    def __post_init__(self) -> None:
        object.__setattr__(self, "frame_times_ns", _times("FlightLog.frame_times_ns", self.frame_times_ns))
        n = len(self.frame_times_ns)
        object.__setattr__(
            self, "frame_exposures_s", _array("FlightLog.frame_exposures_s", self.frame_exposures_s, (), n, finite=False)
        )

    @property
    def n_frames(self) -> int:
        return len(self.frame_times_ns)

    def frames(self, start: int = 0, stop: int | None = None) -> Iterator[CameraFrame]:
        """Decode frames ``start..stop`` in time order, one at a time (bounded memory)."""
        indices = range(self.n_frames)[start:stop]
        if not len(indices):
            return iter(())
        if self.frame_source is None:
            raise InputError(f"{self.source}: this FlightLog has frame times but no file to read pixels from")
        return self.frame_source.read_frames(indices)

    def frame(self, index: int) -> CameraFrame:
        """Decode frame ``index`` (position in ``frame_times_ns``)."""
        if not -self.n_frames <= index < self.n_frames:
            raise InputError(f"{self.source}: frame {index} does not exist; the log has {self.n_frames} frames")
        i = index % self.n_frames
        return next(iter(self.frames(i, i + 1)))

    def require_mounting(self) -> BodyMounting:
        """``mounting``, or an InputError saying why the tf tree does not place the sensors and what to pass."""
        if self.mounting is not None:
            return self.mounting
        why = [i.message for i in self.issues if i.kind == IssueKind.MISSING_TRANSFORM]
        raise InputError(f"{self.source}: the sensors' mounting is unknown ({'; '.join(why) or 'no transforms'})")

    @functools.cached_property
    def imu_body(self) -> ImuStream:
        """The IMU samples rotated into the estimator's FRD body (``mounting.body_R_imu``); what the estimator takes."""
        R = self.require_mounting().body_R_imu
        imu = self.imu
        if np.array_equal(R, np.eye(3)):
            return ImuStream(imu.t_ns, imu.accel_body_m_s2, imu.gyro_body_rad_s, "body")
        return ImuStream(imu.t_ns, imu.accel_body_m_s2 @ R.T, imu.gyro_body_rad_s @ R.T, "body")

    def transform(self, parent: str, child: str) -> StaticTransform:
        """The static transform ``parent`` <- ``child``; raises InputError if the log has none."""
        for tf in self.static_transforms:
            if tf.parent == parent and tf.child == child:
                return tf
        have = ", ".join(f"{tf.parent}->{tf.child}" for tf in self.static_transforms) or "none"
        raise InputError(f"{self.source}: no static transform {parent}->{child} (have {have})")

    def issues_of(self, kind: IssueKind | str, topic: str | None = None) -> list[LogIssue]:
        return [i for i in self.issues if i.kind == kind and (topic is None or i.topic == topic)]

    @property
    def data_lost(self) -> bool:
        """True when data that was in the file did not reach the streams (an issue of a ``LOSS_KINDS`` kind)."""
        return any(i.kind in LOSS_KINDS for i in self.issues)
