"""Writing flight logs: MCAP, ``ros2msg`` schemas, CDR messages (docs/flight_log.md).

Messages are encoded by mcap-ros2-support's CDR encoder and written with the
``mcap`` writer using the ``ros2`` profile, the same two parts
``mcap_ros2.writer.Writer`` is made of. They are used directly because that
wrapper cannot give a channel metadata (``offered_qos_profiles``, which rosbag2
expects, and ``estimator`` on ``/starfusion/trajectory``) nor two channels on
one topic (online and smoothed trajectories).

An interrupted writer leaves a readable file: chunks are closed every
``max_chunk_duration_s`` of sensor time (and before and after each image, so
images sit in their own chunks), and each closed chunk goes straight to the
operating system. ``flush()`` closes the current chunk on demand.
"""

from __future__ import annotations

import heapq
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Callable, Iterator, Mapping, Sequence

import numpy as np
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter

from starfusion import __version__
from starfusion.errors import InputError
from starfusion.timeutil import NS_PER_S
from starfusion.flightlog import ros2_schemas as msgs
from starfusion.flightlog.mcap_scan import METADATA_CRC_KEY, metadata_crc
from starfusion.flightlog.types import (
    COVARIANCE_TYPE_KNOWN,
    DEFAULT_TOPICS,
    BaroStream,
    CameraFrame,
    CameraInfo,
    FlightLog,
    FlightLogTopics,
    GnssStream,
    ImuStream,
    StaticTransform,
    TruthStream,
)

FORMAT_VERSION = "1"
RUN_METADATA = "starfusion"  # metadata record: format version, writer, user keys
TRUTH_METADATA = "starfusion.truth"  # metadata record: run-level truth, JSON values
SOURCE_METADATA = "starfusion.source"  # metadata record: the log an output was made from, and its issues
_MAX_SOURCE_ISSUES = 50
ESTIMATORS = ("online", "smoothed")
ODOMETRY_TOPIC = "/starfusion/odometry"  # nav_msgs/Odometry, one topic per estimator: ODOMETRY_TOPIC/<estimator>
EARTH_FRAME = "earth"  # REP 105: the Earth-fixed (ECEF) frame, parent of the map frame on /tf_static
# Odometry covariance written where the estimate has none (attitude, velocity, angular rate): a variance so large
# (1e6 rad^2, (1e3 m/s)^2) that a consumer weighting by it ignores the value. docs/flight_log.md
UNKNOWN_VARIANCE = 1.0e6
FRAME_FORMATS = ("raw", "png")  # sensor_msgs/Image (mono8/mono16) or CompressedImage (png)

_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
_INT32_MAX = 2**31 - 1


def ros_time(t_ns: int) -> dict[str, int]:
    """int ns since the POSIX epoch -> builtin_interfaces/Time (sec int32, nanosec)."""
    sec, nanosec = divmod(int(t_ns), NS_PER_S)
    if not -(2**31) <= sec <= _INT32_MAX:
        raise InputError(
            f"time {t_ns} ns cannot be stored: ROS 2 builtin_interfaces/Time has int32 seconds "
            "(1901-12-13 .. 2038-01-19 UTC)"
        )
    return {"sec": sec, "nanosec": nanosec}


def _t(name: str, t_ns) -> int:
    if isinstance(t_ns, (bool, np.bool_)) or not isinstance(t_ns, (int, np.integer)):
        raise InputError(f"{name}: pass integer ns since the POSIX epoch (UTC), got {type(t_ns).__name__} {t_ns!r}")
    return int(t_ns)


def _vec(name: str, v, n: int = 3) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64)
    if a.shape != (n,) or not np.all(np.isfinite(a)):
        raise InputError(f"{name}: pass {n} finite numbers, got {np.asarray(v).tolist()!r}")
    return a


def _cov3(name: str, cov) -> np.ndarray:
    c = np.asarray(cov, dtype=np.float64)
    if c.shape != (3, 3) or not np.all(np.isfinite(c)):
        raise InputError(f"{name}: pass a finite 3x3 covariance (ENU, m^2), got shape {c.shape}")
    return c


def _xyz(v) -> dict[str, float]:
    return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}


def _ros_quat(q_wxyz) -> dict[str, float]:
    # ROS geometry_msgs/Quaternion is x, y, z, w: the seam where wxyz becomes xyzw.
    return {"x": float(q_wxyz[1]), "y": float(q_wxyz[2]), "z": float(q_wxyz[3]), "w": float(q_wxyz[0])}


def _jsonable(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, (np.floating,)):
        return float(v)
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    return v


def _json(record: str, key: str, value: Any) -> str:
    try:
        return json.dumps(_jsonable(value), allow_nan=True)
    except (TypeError, ValueError) as exc:
        raise InputError(
            f"metadata {record}.{key}: {type(value).__name__} is not JSON-serialisable ({exc}); "
            "pass str, numbers, bools, None, lists, dicts or numpy arrays"
        ) from exc


class _Sink:
    """An unbuffered file for mcap's writer: every record it writes reaches the OS at once.

    (mcap wraps raw files in a BufferedWriter; this object is not a RawIOBase, so it does not.)
    """

    def __init__(self, raw: IO[bytes]):
        self._raw = raw

    def write(self, data) -> int:
        view = memoryview(data)
        while view.nbytes:
            n = self._raw.write(view)
            view = view[n:]
        return len(data)

    def tell(self) -> int:
        return self._raw.tell()

    def flush(self) -> None:
        self._raw.flush()

    def fileno(self) -> int:
        return self._raw.fileno()

    def close(self) -> None:
        self._raw.close()


@dataclass(frozen=True)
class MapFrame:
    """A local ENU tangent frame (ROS ``map``, REP 105) at a geodetic origin: x east, y north, z up.

    The axes are those of the ellipsoid's tangent plane at the origin, fixed to
    the Earth: far from the origin the local "up" tilts away from z (about
    0.54 arcmin per km, 0.9 deg per 100 km). ``ecef_R_map`` and ``origin_ecef_m`` make the
    ``earth`` -> map transform (``v_ecef = ecef_R_map @ v_map + origin_ecef_m``).
    """

    name: str
    latitude_deg: float
    longitude_deg: float
    height_m: float

    def __post_init__(self) -> None:
        if not self.name or self.name == EARTH_FRAME or any(c.isspace() for c in self.name):
            raise InputError(f"map frame {self.name!r}: pass a non-empty frame name without spaces, not {EARTH_FRAME!r}")
        lat, lon, h = float(self.latitude_deg), float(self.longitude_deg), float(self.height_m)
        if not (math.isfinite(lat) and math.isfinite(lon) and math.isfinite(h) and abs(lat) <= 90.0 and abs(lon) <= 360.0):
            raise InputError(f"map origin {lat}, {lon}, {h}: pass finite latitude (|lat| <= 90) and longitude in degrees "
                             "and an ellipsoidal height in metres")
        object.__setattr__(self, "latitude_deg", lat)
        object.__setattr__(self, "longitude_deg", lon)
        object.__setattr__(self, "height_m", h)

    @classmethod
    def at(cls, name: str, position_ecef_m) -> "MapFrame":
        """The map frame whose origin is ``position_ecef_m`` (e.g. the first estimated position)."""
        from starfusion import earth

        lat, lon, h = earth.geodetic_from_ecef(_vec("map origin position_ecef_m", position_ecef_m))
        return cls(name, float(lat), float(lon), float(h))

    @property
    def origin_ecef_m(self) -> np.ndarray:
        from starfusion import earth

        return np.asarray(earth.ecef_from_geodetic(self.latitude_deg, self.longitude_deg, self.height_m), dtype=np.float64)

    @property
    def ecef_R_map(self) -> np.ndarray:
        from starfusion import earth

        return np.asarray(earth.ecef_R_enu(self.latitude_deg, self.longitude_deg), dtype=np.float64)

    def position_m(self, position_ecef_m) -> np.ndarray:
        """An ECEF position in map coordinates (m)."""
        return self.ecef_R_map.T @ (np.asarray(position_ecef_m, dtype=np.float64) - self.origin_ecef_m)

    def static_transform(self, t_ns: int = 0) -> StaticTransform:
        """``earth`` -> map: the map origin in ECEF and ``ecef_R_map``."""
        return StaticTransform.from_rotation(EARTH_FRAME, self.name, self.ecef_R_map, self.origin_ecef_m, t_ns)

    def channel_metadata(self) -> dict[str, str]:
        o = self.origin_ecef_m
        return {"map_frame": self.name, "map_parent_frame": EARTH_FRAME, "map_axes": "enu",
                "map_origin_latitude_deg": repr(self.latitude_deg), "map_origin_longitude_deg": repr(self.longitude_deg),
                "map_origin_height_m": repr(self.height_m), "map_origin_ecef_m": ",".join(repr(float(x)) for x in o)}


def _rotation(name: str, R) -> np.ndarray:
    m = np.asarray(R, dtype=np.float64)
    if m.shape != (3, 3) or not np.all(np.isfinite(m)) or not np.allclose(m @ m.T, np.eye(3), atol=1e-6) or np.linalg.det(m) < 0:
        raise InputError(f"{name}: pass a 3x3 rotation matrix")
    return m


@dataclass
class _Channel:
    id: int
    topic: str
    encode: Callable[[Any], bytes]
    last_t_ns: int | None = None
    sequence: int = 0


class FlightLogWriter:
    """Writes an MCAP flight log (docs/flight_log.md); use as a context manager.

    target: a path, or a binary file object (left open). compression: chunk
    compression, "zstd" (default), "lz4" or "none". frame_format: "raw"
    (sensor_msgs/Image mono8/mono16) or "png" (sensor_msgs/CompressedImage).
    metadata: run-level key/values for the "starfusion" metadata record (str
    values as given, others as JSON). Times are int ns since the POSIX epoch
    (UTC); each topic's times must increase strictly.
    """

    def __init__(
        self,
        target: str | os.PathLike | IO[bytes],
        *,
        topics: FlightLogTopics = DEFAULT_TOPICS,
        compression: str = "zstd",
        frame_format: str = "raw",
        chunk_size_bytes: int = 512 * 1024,
        max_chunk_duration_s: float = 1.0,
        metadata: Mapping[str, Any] | None = None,
    ):
        if compression not in _COMPRESSION:
            raise InputError(f"compression {compression!r}: pass one of {sorted(_COMPRESSION)}")
        if frame_format not in FRAME_FORMATS:
            raise InputError(f"frame_format {frame_format!r}: pass 'raw' (sensor_msgs/Image) or 'png' (CompressedImage)")
        if not (max_chunk_duration_s > 0 and chunk_size_bytes > 0):
            raise InputError("chunk_size_bytes and max_chunk_duration_s must be positive")
        self.topics = topics
        self.frame_format = frame_format
        self._owns = not hasattr(target, "write")
        if self._owns:
            path = Path(target)  # type: ignore[arg-type]
            try:
                self._out: Any = _Sink(open(path, "wb", buffering=0))
            except OSError as exc:
                raise InputError(f"cannot create flight log {path}: {exc.strerror}; pass a path in an existing, "
                                 "writable folder") from exc
            self.name = str(path)
        else:
            self._out = target
            self.name = getattr(target, "name", "<stream>")
        self._mcap = McapWriter(self._out, chunk_size=int(chunk_size_bytes), compression=_COMPRESSION[compression], enable_crcs=True)
        self._mcap.start(profile="ros2", library=f"starfusion/{__version__} ({_library_versions()})")
        # mcap has no public "close the chunk now"; without it chunks close on size alone
        self._finalize = getattr(self._mcap, "_Writer__finalize_chunk", None)
        self._max_chunk_ns = int(max_chunk_duration_s * NS_PER_S)
        self._chunk_t0: int | None = None
        self._schemas: dict[str, int] = {}
        self._encoders: dict[str, Callable[[Any], bytes]] = {}
        self._channels: dict[tuple[str, str], _Channel] = {}
        self._closed = False
        self._map: MapFrame | None = None  # write_map_frame: the frame odometry is written in
        self.write_metadata(RUN_METADATA, {"format_version": FORMAT_VERSION, "writer": f"starfusion {__version__}", **(metadata or {})})

    # -- plumbing ---------------------------------------------------------------------

    def __enter__(self) -> "FlightLogWriter":
        return self

    def __exit__(self, *exc) -> None:
        # Finish even after an exception: the file then ends with a proper summary.
        self.close()

    def _channel(self, topic: str, schema_name: str, key: str = "", metadata: Mapping[str, str] | None = None) -> _Channel:
        ch = self._channels.get((topic, key))
        if ch is not None:
            return ch
        if schema_name not in self._schemas:
            self._schemas[schema_name] = self._mcap.register_schema(schema_name, "ros2msg", msgs.full_text(schema_name).encode())
            from mcap_ros2._dynamic import serialize_dynamic

            self._encoders[schema_name] = serialize_dynamic(schema_name, msgs.full_text(schema_name))[schema_name]
        meta = {"offered_qos_profiles": msgs.qos_profile_yaml(transient_local=topic == self.topics.tf_static)}
        meta.update(metadata or {})
        cid = self._mcap.register_channel(topic=topic, message_encoding="cdr", schema_id=self._schemas[schema_name], metadata=meta)
        ch = _Channel(cid, topic, self._encoders[schema_name])
        self._channels[(topic, key)] = ch
        return ch

    def _write(self, ch: _Channel, t_ns: int, message: dict, isolate: bool = False) -> None:
        if self._closed:
            raise InputError(f"{self.name}: the writer is closed")
        if ch.last_t_ns is not None and t_ns <= ch.last_t_ns:
            raise InputError(
                f"{ch.topic}: time {t_ns} ns does not follow the previous message ({ch.last_t_ns} ns); "
                "write each topic in strictly increasing time"
            )
        data = ch.encode(message)
        if isolate:
            self._close_chunk()
        self._mcap.add_message(channel_id=ch.id, log_time=t_ns, publish_time=t_ns, sequence=ch.sequence & 0xFFFFFFFF, data=data)
        ch.sequence += 1
        ch.last_t_ns = t_ns
        if isolate:
            self._close_chunk()
        elif self._chunk_t0 is None:
            self._chunk_t0 = t_ns
        elif abs(t_ns - self._chunk_t0) >= self._max_chunk_ns:
            self._close_chunk()

    def _close_chunk(self) -> None:
        if self._finalize is not None:
            self._finalize()
        self._chunk_t0 = None
        self._out.flush()

    def flush(self, durable: bool = False) -> None:
        """Close the current chunk and hand it to the OS (``durable``: also fsync to disk)."""
        self._close_chunk()
        if durable and hasattr(self._out, "fileno"):
            os.fsync(self._out.fileno())

    def close(self) -> None:
        """Write the summary and footer; closes the file if the writer opened it."""
        if self._closed:
            return
        self._closed = True
        self._mcap.finish()
        self._out.flush()
        if self._owns:
            self._out.close()

    def _header(self, t_ns: int, frame_id: str) -> dict:
        return {"stamp": ros_time(t_ns), "frame_id": frame_id}

    # -- metadata ---------------------------------------------------------------------

    def write_metadata(self, name: str, values: Mapping[str, Any]) -> None:
        """An MCAP metadata record: str values as given, others as JSON; CRC-protected."""
        data = {str(k): v if isinstance(v, str) else _json(name, k, v) for k, v in values.items()}
        data[METADATA_CRC_KEY] = metadata_crc(name, data)
        self._mcap.add_metadata(name, data)

    def write_source_metadata(self, path: str | os.PathLike, log: FlightLog) -> None:
        """What the output was made from: the input log's path and what its reader found (lost data, damage)."""
        from starfusion.flightlog.summary import data_loss_verdict

        self.write_metadata(SOURCE_METADATA, {
            "path": str(path),
            "data_lost": "true" if log.data_lost else "false",
            "verdict": data_loss_verdict(log),
            "issue_count": str(len(log.issues)),
            "issues": [str(i) for i in log.issues[:_MAX_SOURCE_ISSUES]],
        })

    def write_truth_metadata(self, **values: Any) -> None:
        """Run-level truth (docs/flight_log.md): e.g. imu_grade="tactical", body_R_cam=3x3,
        clock_offset_s=0.002, seed=7. Every value is stored as JSON."""
        self.write_metadata(TRUTH_METADATA, {k: _json(TRUTH_METADATA, k, v) for k, v in values.items()})

    # -- sensors ----------------------------------------------------------------------

    def write_imu(self, t_ns: int, accel_body_m_s2, gyro_body_rad_s, *, frame_id: str = "imu") -> None:
        """One IMU sample: specific force (m/s^2) and angular rate (rad/s) in the IMU/body axes."""
        t = _t("imu t_ns", t_ns)
        a = _vec("accel_body_m_s2", accel_body_m_s2)
        w = _vec("gyro_body_rad_s", gyro_body_rad_s)
        zeros = [0.0] * 9
        self._write(
            self._channel(self.topics.imu, msgs.IMU),
            t,
            {
                "header": self._header(t, frame_id),
                "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
                "orientation_covariance": [-1.0] + [0.0] * 8,  # ROS: -1 = no orientation estimate
                "angular_velocity": _xyz(w),
                "angular_velocity_covariance": zeros,
                "linear_acceleration": _xyz(a),
                "linear_acceleration_covariance": zeros,
            },
        )

    def write_imu_stream(self, imu: ImuStream) -> None:
        for t, a, w in zip(imu.t_ns, imu.accel_body_m_s2, imu.gyro_body_rad_s):
            self.write_imu(int(t), a, w, frame_id=imu.frame_id)

    def write_camera_info(self, t_ns: int, info: CameraInfo) -> None:
        t = _t("camera_info t_ns", t_ns)
        K = info.K
        P = [K[0, 0], K[0, 1], K[0, 2], 0.0, K[1, 0], K[1, 1], K[1, 2], 0.0, 0.0, 0.0, 1.0, 0.0]
        self._write(
            self._channel(self.topics.camera_info, msgs.CAMERA_INFO, metadata=info.channel_metadata()),
            t,
            {
                "header": self._header(t, info.frame_id),
                "height": info.height_px,
                "width": info.width_px,
                "distortion_model": info.distortion_model,
                "d": [float(c) for c in info.D],
                "k": [float(c) for c in K.ravel()],
                "r": [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                "p": [float(c) for c in P],
                "binning_x": 0,
                "binning_y": 0,
                "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False},
            },
        )

    def write_static_transforms(self, t_ns: int, transforms: Sequence[StaticTransform]) -> None:
        """One tf2_msgs/TFMessage on /tf_static with every transform (ROS keeps the latest per child)."""
        t = _t("tf_static t_ns", t_ns)
        if not transforms:
            raise InputError("write_static_transforms: pass at least one StaticTransform")
        self._write(
            self._channel(self.topics.tf_static, msgs.TF_MESSAGE),
            t,
            {
                "transforms": [
                    {
                        "header": self._header(t, tf.parent),
                        "child_frame_id": tf.child,
                        "transform": {"translation": _xyz(tf.translation_m), "rotation": _ros_quat(tf.parent_quat_wxyz_child)},
                    }
                    for tf in transforms
                ]
            },
        )

    def write_frame(self, t_ns: int, image: np.ndarray, *, exposure_s: float = math.nan, frame_id: str = "star_camera") -> None:
        """One star-camera frame, stamped at mid-exposure; 2-D uint16 (mono16) or uint8 (mono8).

        A finite ``exposure_s`` also goes on the exposure topic with the same stamp.
        """
        t = _t("frame t_ns", t_ns)
        img = np.asarray(image)
        if img.ndim != 2 or img.dtype not in (np.uint8, np.uint16) or img.size == 0:
            raise InputError(f"write_frame: pass a non-empty 2-D uint8 or uint16 image, got {img.dtype} {img.shape}")
        if not (math.isnan(exposure_s) or (math.isfinite(exposure_s) and exposure_s > 0)):
            raise InputError(f"write_frame: exposure_s={exposure_s}: pass a positive number of seconds, or NaN if unknown")
        h, w = img.shape
        if self.frame_format == "png":
            import cv2

            ok, png = cv2.imencode(".png", np.ascontiguousarray(img), [cv2.IMWRITE_PNG_COMPRESSION, 1])
            if not ok:
                raise InputError("write_frame: OpenCV could not encode the frame as PNG")
            ch = self._channel(self.topics.image, msgs.COMPRESSED_IMAGE)
            message = {"header": self._header(t, frame_id), "format": "png", "data": png.tobytes()}
        else:
            ch = self._channel(self.topics.image, msgs.IMAGE)
            little = img.astype(img.dtype.newbyteorder("<"), copy=False)
            message = {
                "header": self._header(t, frame_id),
                "height": h,
                "width": w,
                "encoding": "mono16" if img.dtype == np.uint16 else "mono8",
                "is_bigendian": 0,
                "step": w * img.itemsize,
                "data": np.ascontiguousarray(little).tobytes(),
            }
        self._write(ch, t, message, isolate=True)
        if not math.isnan(exposure_s):
            self._write(
                self._channel(self.topics.exposure, msgs.EXPOSURE),
                t,
                {"header": self._header(t, frame_id), "exposure_s": float(exposure_s)},
            )

    def _navsatfix(self, t: int, frame_id: str, lat, lon, alt, cov, status: int, service: int, cov_type: int | None) -> dict:
        lat, lon = float(lat), float(lon)
        if not (math.isfinite(lat) and math.isfinite(lon) and abs(lat) <= 90.0 and abs(lon) <= 360.0):
            raise InputError(f"latitude {lat}, longitude {lon} deg: pass finite degrees, |lat| <= 90")
        alt = float(alt)
        if math.isinf(alt):
            raise InputError("altitude_m: pass metres above the WGS84 ellipsoid, or NaN if unknown")
        c = _cov3("covariance_enu_m2", cov)
        return {
            "header": self._header(t, frame_id),
            "status": {"status": int(status), "service": int(service)},
            "latitude": lat,
            "longitude": lon,
            "altitude": alt,
            "position_covariance": [float(x) for x in c.ravel()],
            "position_covariance_type": int(COVARIANCE_TYPE_KNOWN if cov_type is None else cov_type),
        }

    def write_gnss(
        self,
        t_ns: int,
        latitude_deg: float,
        longitude_deg: float,
        altitude_m: float,
        covariance_enu_m2,
        *,
        status: int = 0,
        service: int = 1,
        covariance_type: int | None = None,
        frame_id: str = "gps",
    ) -> None:
        """One /gps/fix (WGS84 geodetic, ellipsoidal altitude, ENU covariance in m^2)."""
        t = _t("gnss t_ns", t_ns)
        self._write(self._channel(self.topics.gnss, msgs.NAV_SAT_FIX), t,
                    self._navsatfix(t, frame_id, latitude_deg, longitude_deg, altitude_m, covariance_enu_m2, status, service, covariance_type))

    def write_gnss_stream(self, gnss: GnssStream) -> None:
        for i in range(len(gnss)):
            self.write_gnss(int(gnss.t_ns[i]), gnss.latitude_deg[i], gnss.longitude_deg[i], gnss.altitude_m[i], gnss.covariance_m2[i],
                            status=int(gnss.status[i]), covariance_type=int(gnss.covariance_type[i]), frame_id=gnss.frame_id)

    def write_baro(self, t_ns: int, pressure_pa: float, variance_pa2: float, *, frame_id: str = "baro") -> None:
        """One /baro sample (sensor_msgs/msg/FluidPressure): static pressure in Pa (not hPa) and its
        variance in Pa^2 (0 = unknown)."""
        t = _t("baro t_ns", t_ns)
        p, var = float(pressure_pa), float(variance_pa2)
        if not (math.isfinite(p) and p > 0):
            raise InputError(f"pressure_pa={p}: pass a positive, finite pressure in Pa (e.g. 101325 at sea level)")
        if not (math.isfinite(var) and var >= 0):
            raise InputError(f"variance_pa2={var}: pass a finite variance >= 0 in Pa^2 (0 = unknown)")
        self._write(self._channel(self.topics.baro, msgs.FLUID_PRESSURE), t,
                    {"header": self._header(t, frame_id), "fluid_pressure": p, "variance": var})

    def write_baro_stream(self, baro: BaroStream) -> None:
        for t, p, var in zip(baro.t_ns, baro.pressure_pa, baro.variance_pa2):
            self.write_baro(int(t), p, var, frame_id=baro.frame_id)

    def write_truth(self, t_ns: int, position_ecef_m, velocity_ecef_m_s, ecef_quat_wxyz_body, accel_bias_m_s2, gyro_bias_rad_s) -> None:
        """One simulator truth state on /truth/state (starfusion_msgs/msg/NavState)."""
        t = _t("truth t_ns", t_ns)
        q = _vec("ecef_quat_wxyz_body", ecef_quat_wxyz_body, 4)
        if abs(np.linalg.norm(q) - 1.0) > 1e-6:
            raise InputError(f"ecef_quat_wxyz_body {q.tolist()}: pass a unit quaternion (w, x, y, z)")
        self._write(
            self._channel(self.topics.truth, msgs.NAV_STATE),
            t,
            {
                "header": self._header(t, "ecef"),
                "position_ecef_m": _xyz(_vec("position_ecef_m", position_ecef_m)),
                "velocity_ecef_m_s": _xyz(_vec("velocity_ecef_m_s", velocity_ecef_m_s)),
                "ecef_q_body": _ros_quat(q),
                "accel_bias_m_s2": _xyz(_vec("accel_bias_m_s2", accel_bias_m_s2)),
                "gyro_bias_rad_s": _xyz(_vec("gyro_bias_rad_s", gyro_bias_rad_s)),
            },
        )

    def write_truth_stream(self, truth: TruthStream) -> None:
        if truth.metadata:
            self.write_truth_metadata(**truth.metadata)
        for i in range(len(truth)):
            self.write_truth(int(truth.t_ns[i]), truth.position_ecef_m[i], truth.velocity_ecef_m_s[i], truth.ecef_quat_wxyz_body[i],
                             truth.accel_bias_m_s2[i], truth.gyro_bias_rad_s[i])

    # -- starfusion outputs -----------------------------------------------------------

    def write_fix(self, t_ns: int, latitude_deg: float, longitude_deg: float, altitude_m: float, covariance_enu_m2) -> None:
        """One zenith fix on /starfusion/zenith_fix: astronomical lat/lon (deg), NaN altitude if none.

        status 0 (STATUS_FIX), service 0 (no GNSS constellation: a celestial fix)."""
        t = _t("zenith fix t_ns", t_ns)
        ch = self._channel(self.topics.zenith_fix, msgs.NAV_SAT_FIX, metadata={"latitude_kind": "astronomical"})
        self._write(ch, t, self._navsatfix(t, "star_camera", latitude_deg, longitude_deg, altitude_m, covariance_enu_m2, 0, 0, None))

    def write_trajectory_state(
        self, t_ns: int, latitude_deg: float, longitude_deg: float, altitude_m: float, covariance_enu_m2, *, estimator: str,
        frame_id: str = "body",
    ) -> None:
        """One estimated state on /starfusion/trajectory; ``estimator`` "online" or "smoothed" names the channel.

        status 0 (STATUS_FIX), service 0 (no GNSS constellation: a celestial-inertial estimate)."""
        if estimator not in ESTIMATORS:
            raise InputError(f"estimator {estimator!r}: pass one of {ESTIMATORS}")
        t = _t("trajectory t_ns", t_ns)
        ch = self._channel(self.topics.trajectory, msgs.NAV_SAT_FIX, key=estimator, metadata={"estimator": estimator})
        self._write(ch, t, self._navsatfix(t, frame_id, latitude_deg, longitude_deg, altitude_m, covariance_enu_m2, 0, 0, None))

    def write_map_frame(self, t_ns: int, map_frame: MapFrame) -> None:
        """``earth`` -> ``map_frame.name`` on /tf_static (REP 105: earth is ECEF); once, before any odometry."""
        if self._map is not None:
            raise InputError(f"{self.name}: the map frame is written already ({self._map.name})")
        self.write_static_transforms(_t("map frame t_ns", t_ns), [map_frame.static_transform(t_ns)])
        self._map = map_frame

    def write_odometry_state(
        self, t_ns: int, position_ecef_m, ecef_R_body, cov_position_ecef_m2, velocity_ecef_m_s=None, *, estimator: str,
        body_frame: str = "body", frame_R_body=None, cov_pose_ecef=None,
    ) -> None:
        """One estimated state as nav_msgs/Odometry on ``ODOMETRY_TOPIC/<estimator>`` (docs/flight_log.md).

        Pose of ``body_frame`` in the map frame (``write_map_frame`` first):
        position ENU, orientation ``map_R_ecef @ ecef_R_body @ frame_R_body.T``
        (frame_R_body: the estimator's FRD body axes -> ``body_frame``'s axes,
        default identity). Covariance 6x6 row-major (x, y, z, rotations about
        X, Y, Z), in map axes: ``cov_pose_ecef`` (6x6, position then attitude,
        ECEF axes; the estimator's joint marginal) when given, else the
        position block from ``cov_position_ecef_m2`` with ``UNKNOWN_VARIANCE``
        on the attitude diagonal. Twist in ``body_frame``: the velocity
        relative to the Earth; angular rate 0; both with ``UNKNOWN_VARIANCE``
        (the estimate carries no velocity covariance).
        """
        if estimator not in ESTIMATORS:
            raise InputError(f"estimator {estimator!r}: pass one of {ESTIMATORS}")
        m = self._map
        if m is None:
            raise InputError(f"{self.name}: write_map_frame before the first odometry state")
        if not body_frame or body_frame == m.name:
            raise InputError(f"body_frame {body_frame!r}: pass a frame name other than the map frame's")
        from starfusion.strapdown import quat_wxyz_from_matrix

        t = _t("odometry t_ns", t_ns)
        p = _vec("position_ecef_m", position_ecef_m)
        R = _rotation("ecef_R_body", ecef_R_body)
        F = np.eye(3) if frame_R_body is None else _rotation("frame_R_body", frame_R_body)
        c = _cov3("cov_position_ecef_m2", cov_position_ecef_m2)
        map_R_ecef = m.ecef_R_map.T
        if cov_pose_ecef is not None:
            c6 = np.asarray(cov_pose_ecef, dtype=np.float64)
            if c6.shape != (6, 6) or not np.all(np.isfinite(c6)):
                raise InputError("cov_pose_ecef: pass a finite 6x6 covariance (position then attitude)")
            T = np.kron(np.eye(2), map_R_ecef)
            pose_cov = T @ c6 @ T.T
        else:
            pose_cov = np.diag([0.0, 0.0, 0.0, UNKNOWN_VARIANCE, UNKNOWN_VARIANCE, UNKNOWN_VARIANCE])
            pose_cov[:3, :3] = map_R_ecef @ c @ map_R_ecef.T
        pose_cov = 0.5 * (pose_cov + pose_cov.T)
        twist_cov = np.diag([UNKNOWN_VARIANCE] * 6)
        v_frame = np.zeros(3) if velocity_ecef_m_s is None else F @ R.T @ _vec("velocity_ecef_m_s", velocity_ecef_m_s)
        ch = self._channel(f"{ODOMETRY_TOPIC}/{estimator}", msgs.ODOMETRY, key=estimator,
                           metadata={"estimator": estimator, "child_frame_id": body_frame, **m.channel_metadata()})
        self._write(ch, t, {
            "header": self._header(t, m.name),
            "child_frame_id": body_frame,
            "pose": {"pose": {"position": _xyz(m.position_m(p)), "orientation": _ros_quat(quat_wxyz_from_matrix(map_R_ecef @ R @ F.T))},
                     "covariance": [float(x) for x in pose_cov.ravel()]},
            "twist": {"twist": {"linear": _xyz(v_frame), "angular": _xyz(np.zeros(3))},
                      "covariance": [float(x) for x in twist_cov.ravel()]},
        })

    # -- whole logs -------------------------------------------------------------------

    def write_log(self, log: FlightLog) -> None:
        """Copy a FlightLog (e.g. a repaired truncated one) in time order; frames are streamed."""
        for name, values in log.metadata.items():
            if name == RUN_METADATA:  # this writer already wrote its own format/writer keys
                values = {k: v for k, v in values.items() if k not in ("format_version", "writer")}
            if name != TRUTH_METADATA and values:
                self.write_metadata(name, values)
        if log.truth.metadata:
            self.write_truth_metadata(**log.truth.metadata)
        starts = [s for s in (log.imu.t_ns[:1], log.frame_times_ns[:1], log.gnss.t_ns[:1], log.baro.t_ns[:1], log.truth.t_ns[:1])
                  if len(s)]
        t0 = int(min(int(s[0]) for s in starts)) if starts else 0
        if log.camera_info is not None:
            self.write_camera_info(t0, log.camera_info)
        if log.static_transforms:
            self.write_static_transforms(t0, list(log.static_transforms))

        def events(ts: np.ndarray, prio: int, act: Callable[[int], None]) -> Iterator[tuple[int, int, int, Callable[[int], None]]]:
            for i, t in enumerate(ts):
                yield int(t), prio, i, act

        imu, gnss, truth = log.imu, log.gnss, log.truth
        frames = log.frames()

        def frame_act(i: int) -> None:
            f: CameraFrame = next(frames)
            self.write_frame(f.t_ns, f.image, exposure_s=f.exposure_s, frame_id=f.frame_id)

        streams = [
            events(imu.t_ns, 0, lambda i: self.write_imu(int(imu.t_ns[i]), imu.accel_body_m_s2[i], imu.gyro_body_rad_s[i], frame_id=imu.frame_id)),
            events(log.frame_times_ns, 1, frame_act),
            events(gnss.t_ns, 2, lambda i: self.write_gnss(int(gnss.t_ns[i]), gnss.latitude_deg[i], gnss.longitude_deg[i], gnss.altitude_m[i],
                                                           gnss.covariance_m2[i], status=int(gnss.status[i]),
                                                           covariance_type=int(gnss.covariance_type[i]), frame_id=gnss.frame_id)),
            events(truth.t_ns, 3, lambda i: self.write_truth(int(truth.t_ns[i]), truth.position_ecef_m[i], truth.velocity_ecef_m_s[i],
                                                             truth.ecef_quat_wxyz_body[i], truth.accel_bias_m_s2[i], truth.gyro_bias_rad_s[i])),
        ]
        baro = log.baro
        streams.append(events(baro.t_ns, 2, lambda i: self.write_baro(int(baro.t_ns[i]), baro.pressure_pa[i], baro.variance_pa2[i],
                                                                      frame_id=baro.frame_id)))
        zf = log.zenith_fixes
        streams.append(events(zf.t_ns, 4, lambda i: self.write_fix(int(zf.t_ns[i]), zf.latitude_deg[i], zf.longitude_deg[i], zf.altitude_m[i],
                                                                   zf.covariance_m2[i])))
        for k, (est, tr) in enumerate(sorted(log.trajectories.items())):
            if est not in ESTIMATORS:
                continue

            def act(i: int, tr=tr, est=est) -> None:
                self.write_trajectory_state(int(tr.t_ns[i]), tr.latitude_deg[i], tr.longitude_deg[i], tr.altitude_m[i], tr.covariance_m2[i],
                                            estimator=est)

            streams.append(events(tr.t_ns, 5 + k, act))
        for _, _, i, act in heapq.merge(*streams, key=lambda e: (e[0], e[1], e[2])):
            act(i)


def _library_versions() -> str:
    from importlib.metadata import PackageNotFoundError, version

    parts = []
    for dist in ("mcap", "mcap-ros2-support"):
        try:
            parts.append(f"{dist}/{version(dist)}")
        except PackageNotFoundError:  # pragma: no cover - installed with starfusion
            parts.append(f"{dist}/?")
    return ", ".join(parts)
