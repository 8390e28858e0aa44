"""Reading flight logs from MCAP (docs/flight_log.md); the writer is in ``writer.py``.

``read_flight_log`` takes a path (a file, or a rosbag2 directory holding one
.mcap) or a seekable binary file object. It reads rosbag2 recordings as they
are: ROS 2 message types decoded with mcap-ros2-support from the schemas in
the file, header stamps as sensor time. Bytes are walked by
``mcap_scan.McapScanner``, which survives truncated and damaged files; this
module turns messages into typed streams and reports every problem as a
``LogIssue`` (``checks`` holds the policies). Only a file with no MCAP
structure at all raises (``InputError``).
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import struct
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Callable, Iterator, Sequence

import numpy as np
from mcap.records import Channel, Message, Schema

from starfusion.errors import InputError
from starfusion.timeutil import NS_PER_S
from starfusion.flightlog import checks
from starfusion.flightlog import ros2_schemas as msgs
from starfusion.flightlog.mcap_scan import ChunkError, Location, McapScanner, read_message, decode_chunk, read_record_at
from starfusion.flightlog.types import (
    DEFAULT_TOPICS,
    BaroStream,
    CameraFrame,
    CameraInfo,
    FlightLog,
    FlightLogTopics,
    GnssStream,
    ImuStream,
    ROLLING_SHUTTER_DIRECTION_KEY,
    ROLLING_SHUTTER_LINE_TIME_KEY,
    IssueKind,
    LogIssue,
    StaticTransform,
    TopicInfo,
    TruthStream,
)
from starfusion.flightlog.writer import TRUTH_METADATA

BODY_FRAME = "body"

# role -> message types accepted on its topic
_ACCEPTED = {
    "imu": {msgs.IMU},
    "image": {msgs.IMAGE, msgs.COMPRESSED_IMAGE},
    "camera_info": {msgs.CAMERA_INFO},
    "exposure": {msgs.EXPOSURE},
    "tf_static": {msgs.TF_MESSAGE},
    "gnss": {msgs.NAV_SAT_FIX},
    "baro": {msgs.FLUID_PRESSURE},
    "truth": {msgs.NAV_STATE},
    "zenith_fix": {msgs.NAV_SAT_FIX},
    "trajectory": {msgs.NAV_SAT_FIX},
}
# Absent required topics are issues; the others are optional parts of a log.
_REQUIRED = {
    "imu": "no IMU samples (no vertical reference, no dead reckoning)",
    "image": "no star-camera frames (no zenith fixes)",
    "camera_info": "no camera calibration (frames cannot be plate-solved without one)",
    "tf_static": "no static transforms (camera and IMU mounting unknown)",
}
_RAW_ENCODINGS = {"mono8": ("mono8", 1), "8uc1": ("mono8", 1), "mono16": ("mono16", 2), "16uc1": ("mono16", 2)}
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


# -- opening ---------------------------------------------------------------------------


class _Opener:
    """A path (re-opened for every pass) or a caller's seekable file object (never closed here)."""

    def __init__(self, source: str | os.PathLike | IO[bytes]):
        if hasattr(source, "read"):
            self.path = None
            self.fileobj: IO[bytes] | None = source  # type: ignore[assignment]
            self.name = str(getattr(source, "name", "<stream>"))
            try:
                seekable = source.seekable()  # type: ignore[union-attr]
            except (AttributeError, ValueError):
                seekable = False
            if not seekable:
                raise InputError(f"{self.name}: pass a path or a seekable binary file (frames are re-read from it)")
            return
        path = Path(source)
        if path.is_dir():
            found = sorted(path.glob("*.mcap"))
            if len(found) != 1:
                listing = ", ".join(p.name for p in found) or "none"
                raise InputError(f"{path} is a directory with {len(found)} .mcap files ({listing}); pass one .mcap file")
            path = found[0]
        if not path.exists():
            raise InputError(f"{path}: no such file; pass the path of an MCAP flight log")
        self.path = path
        self.fileobj = None
        self.name = str(path)

    @contextlib.contextmanager
    def open(self) -> Iterator[tuple[IO[bytes], int]]:
        if self.fileobj is not None:
            f = self.fileobj
            f.seek(0, io.SEEK_END)
            yield f, f.tell()
            return
        try:
            f = open(self.path, "rb")  # type: ignore[arg-type]
        except OSError as exc:
            raise InputError(f"{self.name}: cannot open it ({exc.strerror})") from exc
        with f:
            yield f, os.fstat(f.fileno()).st_size


# -- decoding ---------------------------------------------------------------------------


def _make_decoder(schema: Schema) -> tuple[Callable[[bytes], Any], bool]:
    """mcap-ros2-support decoder for a schema -> (decoder, used the built-in definition).

    A file's own schema text is used when it parses; if it does not and the
    type is one starfusion knows, the built-in definition (same CDR layout) is.
    """
    from mcap_ros2.decoder import DecoderFactory

    # the vendored rosidl parser prints its complaints to stderr before raising
    with contextlib.redirect_stderr(io.StringIO()):
        try:
            dec = DecoderFactory().decoder_for("cdr", schema)
            if dec is not None:
                return dec, False
        except Exception:
            pass
        name = msgs.canonical_name(schema.name)
        if name not in msgs.DEFINITIONS:
            raise InputError(f"schema {schema.name!r} ({schema.encoding}) cannot be parsed")
        builtin = Schema(id=schema.id, name=name, encoding="ros2msg", data=msgs.full_text(name).encode())
        return DecoderFactory().decoder_for("cdr", builtin), True  # type: ignore[return-value]


def _stamp_ns(header) -> int:
    return int(header.stamp.sec) * NS_PER_S + int(header.stamp.nanosec)


class _BadImage(Exception):
    pass


def _image_layout(kind: str, m) -> tuple[str, int, int]:
    """Check a decoded image message without decoding pixels -> (encoding, width, height)."""
    if kind == msgs.IMAGE:
        enc = str(m.encoding).strip().lower()
        if enc not in _RAW_ENCODINGS:
            raise _BadImage(f"encoding {m.encoding!r} is not supported (pass mono8 or mono16)")
        norm, bpp = _RAW_ENCODINGS[enc]
        w, h, step = int(m.width), int(m.height), int(m.step)
        if w <= 0 or h <= 0:
            raise _BadImage(f"size {w}x{h}")
        if step < w * bpp:
            raise _BadImage(f"step {step} bytes is shorter than a row ({w} x {bpp} bytes)")
        if len(m.data) < step * (h - 1) + w * bpp:
            raise _BadImage(f"{len(m.data)} bytes of pixels, {w}x{h} {norm} needs {step * h}")
        return norm, w, h
    fmt = str(m.format).lower()
    data = bytes(m.data[:33])
    if "png" not in fmt or not data.startswith(_PNG_SIGNATURE):
        raise _BadImage(f"compressed format {m.format!r} is not supported (pass png)")
    if data[12:16] != b"IHDR" or len(data) < 29:
        raise _BadImage("PNG without an IHDR header")
    w, h, depth, colour = struct.unpack(">IIBB", data[16:26])
    if colour != 0 or depth not in (8, 16):
        raise _BadImage(f"PNG colour type {colour}, depth {depth}: pass 8- or 16-bit greyscale")
    if w == 0 or h == 0:
        raise _BadImage(f"PNG size {w}x{h}")
    return "png", w, h


def _image_pixels(kind: str, m) -> np.ndarray:
    if kind == msgs.IMAGE:
        norm, bpp = _RAW_ENCODINGS[str(m.encoding).strip().lower()]
        w, h, step = int(m.width), int(m.height), int(m.step)
        buf = np.frombuffer(m.data, np.uint8)
        if len(buf) < step * h:  # the last row may lack its padding
            buf = np.concatenate([buf, np.zeros(step * h - len(buf), np.uint8)])
        rows = buf[: step * h].reshape(h, step)[:, : w * bpp]
        if bpp == 1:
            return rows.copy()
        dt = np.dtype(">u2" if int(m.is_bigendian) else "<u2")
        return np.ascontiguousarray(rows).view(dt).reshape(h, w).astype(np.uint16)
    import cv2

    img = cv2.imdecode(np.frombuffer(m.data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None or img.ndim != 2 or img.dtype not in (np.uint8, np.uint16):
        raise _BadImage("the PNG does not decode to a greyscale image")
    return img


# -- frames, read lazily -----------------------------------------------------------------


@dataclass(frozen=True)
class _FrameRef:
    message_index: int
    t_ns: int
    location: Location
    channel_id: int
    kind: str  # schema name: Image or CompressedImage
    encoding: str
    width_px: int
    height_px: int
    frame_id: str
    exposure_s: float = math.nan


class _McapFrameSource:
    """Decodes frames on demand by re-reading their chunk (one chunk held at a time)."""

    def __init__(self, opener: _Opener, refs: Sequence[_FrameRef], schemas: dict[int, Schema]):
        self._opener = opener
        self._refs = list(refs)
        self._schemas = schemas
        self._decoders: dict[int, Callable[[bytes], Any]] = {}

    def read_frames(self, indices: Sequence[int]) -> Iterator[CameraFrame]:
        with self._opener.open() as (f, _size):
            cached: tuple[int, list] | None = None
            for k in indices:
                ref = self._refs[k]
                where = f"{self._opener.name}: frame {k} (message #{ref.message_index} at byte {ref.location.offset})"
                try:
                    if ref.location.in_chunk >= 0:
                        if cached is None or cached[0] != ref.location.offset:
                            _, body = read_record_at(f, ref.location.offset)
                            cached = (ref.location.offset, decode_chunk(body))
                        msg = cached[1][ref.location.in_chunk]
                    else:
                        _, body = read_record_at(f, ref.location.offset)
                        msg = read_message(body)
                    if not isinstance(msg, Message) or msg.channel_id != ref.channel_id:
                        raise ChunkError("the record there is no longer this frame")
                    dec = self._decoders.get(ref.channel_id)
                    if dec is None:
                        dec = self._decoders[ref.channel_id] = _make_decoder(self._schemas[ref.channel_id])[0]
                    image = _image_pixels(ref.kind, dec(msg.data))
                except (ChunkError, _BadImage, ValueError, IndexError, struct.error) as exc:
                    raise InputError(f"{where} cannot be read again ({exc}); was the file changed since it was read?") from exc
                yield CameraFrame(ref.t_ns, image, ref.exposure_s, ref.encoding, ref.frame_id, k)


# -- reading -----------------------------------------------------------------------------


class _Collector:
    """Raw samples per topic in file order, plus what could not be used."""

    def __init__(self, topics: FlightLogTopics):
        self.topics = topics
        self.roles = {getattr(topics, role): role for role in _ACCEPTED}
        self.issues: list[LogIssue] = []
        self.index: dict[str, int] = defaultdict(int)
        self.decoders: dict[int, Callable[[bytes], Any] | None] = {}
        self.skipped: dict[int, int] = defaultdict(int)
        self.undecodable: dict[str, list[int]] = defaultdict(list)
        self.topic_schemas: dict[str, set[str]] = defaultdict(set)
        self.topic_count: dict[str, int] = defaultdict(int)
        self.topic_first: dict[str, int] = {}
        self.topic_last: dict[str, int] = {}
        self.sequences: dict[int, list[int]] = defaultdict(list)
        self.rows: dict[str, dict[str, list]] = defaultdict(lambda: defaultdict(list))
        self.frames: list[_FrameRef] = []
        self.bad_frames: dict[str, list[int]] = defaultdict(list)
        self.camera_infos: list[tuple[int, CameraInfo]] = []
        self.transforms: list[tuple[int, int, str, str, tuple, tuple]] = []
        self.channel_schema: dict[int, Schema] = {}

    def add(self, scanner: McapScanner, ch: Channel, msg: Message, loc: Location) -> None:
        topic = ch.topic
        schema = scanner.schemas.get(ch.schema_id)
        self.topic_schemas[topic].add(schema.name if schema is not None else "(no schema)")
        self.topic_count[topic] += 1
        self.topic_first.setdefault(topic, msg.log_time)
        self.topic_last[topic] = msg.log_time
        self.sequences[ch.id].append(msg.sequence)
        role = self.roles.get(topic)
        if role is None:
            return
        i = self.index[topic]
        self.index[topic] += 1
        if ch.id not in self.decoders:
            self.decoders[ch.id] = self._decoder_for(ch, schema, role)
        dec = self.decoders[ch.id]
        if dec is None:
            self.skipped[ch.id] += 1
            return
        try:
            m = dec(msg.data)
            getattr(self, f"_add_{role}")(ch, m, msg, loc, i, schema)
        except Exception:  # any decode failure is reported (as undecodable), never raised
            self.undecodable[topic].append(i)

    def _decoder_for(self, ch: Channel, schema: Schema | None, role: str):
        accepted = _ACCEPTED[role]
        if schema is None or ch.message_encoding != "cdr" or schema.encoding != "ros2msg":
            what = f"encoding {ch.message_encoding!r}, schema {(schema.name, schema.encoding) if schema else None}"
            self._channel_issue(ch, IssueKind.WRONG_TYPE, f"channel {ch.id} has {what}; the reader takes ROS 2 CDR with ros2msg schemas")
            return None
        name = msgs.canonical_name(schema.name)
        if name not in accepted:
            self._channel_issue(ch, IssueKind.WRONG_TYPE, f"channel {ch.id} carries {schema.name}; expected {' or '.join(sorted(accepted))}")
            return None
        try:
            dec, fallback = _make_decoder(schema)
        except InputError as exc:
            self._channel_issue(ch, IssueKind.UNDECODABLE, f"channel {ch.id}: {exc}")
            return None
        if fallback:
            self.issues.append(LogIssue(ch.topic, None, IssueKind.SCHEMA_FALLBACK,
                                        f"the {schema.name} definition in the file does not parse; starfusion's built-in definition is used"))
        self.channel_schema[ch.id] = schema
        return dec

    def _channel_issue(self, ch: Channel, kind: IssueKind, text: str) -> None:
        self.issues.append(LogIssue(ch.topic, None, kind, text + " (its messages are skipped; count below)"))

    # per-role extraction: raw values in file order

    def _add_imu(self, ch, m, msg, loc, i, schema) -> None:
        r = self.rows["imu"]
        r["i"].append(i)
        r["stamp"].append(_stamp_ns(m.header))
        r["log"].append(msg.log_time)
        a, w = m.linear_acceleration, m.angular_velocity
        r["v"].append((a.x, a.y, a.z, w.x, w.y, w.z))
        r["frame_id"].append(m.header.frame_id)

    def _add_image(self, ch, m, msg, loc, i, schema) -> None:
        kind = msgs.canonical_name(schema.name)
        try:
            enc, w, h = _image_layout(kind, m)
        except _BadImage as exc:
            self.bad_frames[str(exc)].append(i)
            return
        self.frames.append(_FrameRef(i, _stamp_ns(m.header), loc, ch.id, kind, enc, w, h, str(m.header.frame_id)))
        self.rows["image"]["log"].append(msg.log_time)

    def _add_exposure(self, ch, m, msg, loc, i, schema) -> None:
        r = self.rows["exposure"]
        r["i"].append(i)
        r["stamp"].append(_stamp_ns(m.header))
        r["log"].append(msg.log_time)
        r["v"].append(float(m.exposure_s))

    def _add_camera_info(self, ch, m, msg, loc, i, schema) -> None:
        meta = ch.metadata or {}
        try:
            try:
                line_time = float(meta.get(ROLLING_SHUTTER_LINE_TIME_KEY, 0.0))
                direction = int(meta.get(ROLLING_SHUTTER_DIRECTION_KEY, 1))
            except ValueError as exc:
                raise InputError(f"rolling-shutter channel metadata {dict(meta)} is not numbers") from exc
            info = CameraInfo(int(m.width), int(m.height), np.asarray(m.k, dtype=np.float64), tuple(m.d), str(m.header.frame_id),
                              str(m.distortion_model), line_time, direction)
        except InputError as exc:
            self.issues.append(LogIssue(ch.topic, i, IssueKind.CAMERA_INFO, f"unusable camera_info ({exc}); dropped", (i,)))
            return
        self.camera_infos.append((i, info))

    def _add_tf_static(self, ch, m, msg, loc, i, schema) -> None:
        for tf in m.transforms:
            tr, q = tf.transform.translation, tf.transform.rotation
            self.transforms.append((i, _stamp_ns(tf.header), str(tf.header.frame_id), str(tf.child_frame_id),
                                    (tr.x, tr.y, tr.z), (q.w, q.x, q.y, q.z)))  # ROS xyzw -> wxyz

    def _navsat(self, key: str, m, msg, i) -> None:
        r = self.rows[key]
        r["i"].append(i)
        r["stamp"].append(_stamp_ns(m.header))
        r["log"].append(msg.log_time)
        r["v"].append((m.latitude, m.longitude, m.altitude))
        r["cov"].append(tuple(m.position_covariance))
        r["status"].append(int(m.status.status))
        r["cov_type"].append(int(m.position_covariance_type))
        r["frame_id"].append(m.header.frame_id)

    def _add_gnss(self, ch, m, msg, loc, i, schema) -> None:
        self._navsat("gnss", m, msg, i)

    def _add_zenith_fix(self, ch, m, msg, loc, i, schema) -> None:
        self._navsat("zenith_fix", m, msg, i)

    def _add_trajectory(self, ch, m, msg, loc, i, schema) -> None:
        self._navsat("trajectory:" + ch.metadata.get("estimator", "unknown"), m, msg, i)

    def _add_baro(self, ch, m, msg, loc, i, schema) -> None:
        r = self.rows["baro"]
        r["i"].append(i)
        r["stamp"].append(_stamp_ns(m.header))
        r["log"].append(msg.log_time)
        r["v"].append((float(m.fluid_pressure), float(m.variance)))
        r["frame_id"].append(m.header.frame_id)

    def _add_truth(self, ch, m, msg, loc, i, schema) -> None:
        r = self.rows["truth"]
        r["i"].append(i)
        r["stamp"].append(_stamp_ns(m.header))
        r["log"].append(msg.log_time)
        p, v, q, ba, bg = m.position_ecef_m, m.velocity_ecef_m_s, m.ecef_q_body, m.accel_bias_m_s2, m.gyro_bias_rad_s
        r["v"].append((p.x, p.y, p.z, v.x, v.y, v.z, q.w, q.x, q.y, q.z, ba.x, ba.y, ba.z, bg.x, bg.y, bg.z))


def read_flight_log(source: str | os.PathLike | IO[bytes], *, topics: FlightLogTopics = DEFAULT_TOPICS) -> FlightLog:
    """Read an MCAP flight log into typed streams; see docs/flight_log.md.

    Reads everything readable and lists every problem in ``FlightLog.issues``
    (truncation, damaged bytes, missing topics, dropped or reordered samples,
    suspicious units). Raises ``InputError`` only when the source is not an
    MCAP file at all (or cannot be opened). Frames stay in the file:
    ``FlightLog.frames()`` decodes them one at a time.
    """
    opener = _Opener(source)
    col = _Collector(topics)
    with opener.open() as (f, size):
        scanner = McapScanner(f, size, opener.name)
        for ch, msg, loc in scanner.messages():
            col.add(scanner, ch, msg, loc)
        scanner.finish()
    issues: list[LogIssue] = list(scanner.issues) + col.issues
    for cid, n in sorted(col.skipped.items()):
        ch = scanner.channels[cid]
        issues.append(LogIssue(ch.topic, None, IssueKind.LOST, f"{n} messages on channel {cid} skipped (see the issue above)"))
    for topic, idx in sorted(col.undecodable.items()):
        issues.append(LogIssue(topic, idx[0], IssueKind.UNDECODABLE,
                               f"{len(idx)} messages do not decode with their schema ({checks.describe_indices(idx)}); dropped", tuple(idx)))
    issues += _sequence_gaps(scanner, col)

    imu = _imu(col, topics.imu, issues)
    camera_info = _camera_info(col, topics.camera_info, issues)
    frame_refs = _frames(col, topics, camera_info, issues)
    transforms = _transforms(col, topics.tf_static, issues)
    gnss = _navsat_stream(col, "gnss", topics.gnss, "geodetic", issues)
    baro = _baro(col, topics.baro, issues)
    zenith = _navsat_stream(col, "zenith_fix", topics.zenith_fix, "astronomical", issues)
    trajectories = {
        key.split(":", 1)[1]: _navsat_stream(col, key, topics.trajectory, "geodetic", issues)
        for key in sorted(k for k in col.rows if k.startswith("trajectory:"))
    }
    truth = _truth(col, topics.truth, scanner.metadata.get(TRUTH_METADATA, {}), issues)

    for role, consequence in _REQUIRED.items():
        topic = getattr(topics, role)
        if topic not in col.topic_count:
            issues.append(LogIssue(topic, None, IssueKind.MISSING_TOPIC, f"topic {topic} is absent: {consequence}; its stream is empty"))
    _check_mounting(transforms, imu, camera_info, frame_refs, topics, col, issues)

    topic_infos = {
        t: TopicInfo(t, tuple(sorted(col.topic_schemas[t])), col.topic_count[t], col.topic_first.get(t), col.topic_last.get(t))
        for t in sorted(col.topic_count)
    }
    schemas = {cid: s for cid, s in col.channel_schema.items()}
    return FlightLog(
        source=opener.name,
        imu=imu,
        camera_info=camera_info,
        frame_times_ns=np.array([r.t_ns for r in frame_refs], dtype=np.int64),
        frame_exposures_s=np.array([r.exposure_s for r in frame_refs], dtype=np.float64),
        static_transforms=tuple(transforms),
        gnss=gnss,
        baro=baro,
        truth=truth,
        zenith_fixes=zenith,
        trajectories=trajectories,
        metadata={k: dict(v) for k, v in scanner.metadata.items()},
        topics=topic_infos,
        issues=issues,
        frame_encodings=tuple(r.encoding for r in frame_refs),
        frame_source=_McapFrameSource(opener, frame_refs, schemas) if frame_refs else None,
    )


def _arrays(col: _Collector, key: str) -> dict[str, np.ndarray]:
    r = col.rows.get(key, {})
    out = {"i": np.asarray(r.get("i", []), dtype=np.int64), "stamp": np.asarray(r.get("stamp", []), dtype=np.int64),
           "log": np.asarray(r.get("log", []), dtype=np.int64)}
    for k, v in r.items():
        if k not in out and k != "frame_id":
            out[k] = np.asarray(v, dtype=np.float64)
    return out


def _frame_id(col: _Collector, key: str, default: str) -> str:
    ids = col.rows.get(key, {}).get("frame_id", [])
    return str(ids[0]) if ids else default


def _imu(col: _Collector, topic: str, issues: list[LogIssue]) -> ImuStream:
    a = _arrays(col, "imu")
    if not len(a["stamp"]):
        return ImuStream.empty()
    v = a["v"].reshape(-1, 6)
    kept, t, found = checks.clean(topic, a["stamp"], a["log"], [v], message_index=a["i"])
    issues += found
    accel, gyro = v[kept, :3], v[kept, 3:]
    issues += checks.imu_unit_checks(topic, a["i"][kept], accel, gyro)
    issues += checks.gap_checks(topic, a["i"][kept], t)
    return ImuStream(t, accel, gyro, _frame_id(col, "imu", "imu"))


def _camera_info(col: _Collector, topic: str, issues: list[LogIssue]) -> CameraInfo | None:
    if not col.camera_infos:
        return None
    first_i, info = col.camera_infos[0]
    changed = [i for i, other in col.camera_infos[1:] if not other.same_as(info)]
    if changed:
        issues.append(LogIssue(topic, changed[0], IssueKind.CAMERA_INFO,
                               f"camera_info changes at {checks.describe_indices(changed)}; the first one (#{first_i}) is used", tuple(changed)))
    if not info.is_calibrated:
        issues.append(LogIssue(topic, first_i, IssueKind.CAMERA_INFO, "camera_info is uncalibrated (K[0] = 0)"))
    return info


def _frames(col: _Collector, topics: FlightLogTopics, info: CameraInfo | None, issues: list[LogIssue]) -> list[_FrameRef]:
    topic = topics.image
    for reason, idx in sorted(col.bad_frames.items()):
        issues.append(LogIssue(topic, idx[0], IssueKind.BAD_IMAGE, f"{len(idx)} frames unusable: {reason} ({checks.describe_indices(idx)}); dropped",
                               tuple(idx)))
    exposure = _exposures(col, topics.exposure, issues)
    refs = col.frames
    if not refs:
        return []
    stamps = np.array([r.t_ns for r in refs], dtype=np.int64)
    logs = np.asarray(col.rows["image"]["log"], dtype=np.int64)
    kept, t, found = checks.clean(topic, stamps, logs, [], message_index=np.array([r.message_index for r in refs]))
    issues += found
    out = []
    for k, tk in zip(kept, t):
        r = refs[int(k)]
        out.append(_FrameRef(r.message_index, int(tk), r.location, r.channel_id, r.kind, r.encoding, r.width_px, r.height_px, r.frame_id,
                             exposure.get(int(tk), math.nan)))
    if info is not None:
        wrong = [r.message_index for r in out if (r.width_px, r.height_px) != (info.width_px, info.height_px)]
        if wrong:
            issues.append(LogIssue(topic, wrong[0], IssueKind.CAMERA_INFO,
                                   f"{len(wrong)} frames are not {info.width_px}x{info.height_px} px as camera_info says "
                                   f"({checks.describe_indices(wrong)}); kept", tuple(wrong)))
    issues += checks.gap_checks(topic, np.array([r.message_index for r in out]), np.array([r.t_ns for r in out]), factor=3.0, min_gap_s=0.0)
    return out


def _exposures(col: _Collector, topic: str, issues: list[LogIssue]) -> dict[int, float]:
    a = _arrays(col, "exposure")
    if not len(a["stamp"]):
        return {}
    v = a["v"]
    with np.errstate(invalid="ignore"):
        bad = ~(v > 0)
    kept, t, found = checks.clean(topic, a["stamp"], a["log"], [v],
                                  [checks.Rejection(bad & np.isfinite(v), IssueKind.OUT_OF_RANGE, "have a non-positive exposure")],
                                  message_index=a["i"])
    issues += found
    return {int(tk): float(v[k]) for k, tk in zip(kept, t)}


def _transforms(col: _Collector, topic: str, issues: list[LogIssue]) -> list[StaticTransform]:
    latest: dict[tuple[str, str], StaticTransform] = {}
    for i, t, parent, child, tr, q in col.transforms:
        qa, ta = np.asarray(q, dtype=np.float64), np.asarray(tr, dtype=np.float64)
        name = f"{parent}->{child}"
        if not (np.all(np.isfinite(qa)) and np.all(np.isfinite(ta))):
            issues.append(LogIssue(topic, i, IssueKind.NONFINITE, f"transform {name} contains NaN or inf; dropped", (i,)))
            continue
        norm = float(np.linalg.norm(qa))
        if abs(norm - 1.0) > 1e-3:
            issues.append(LogIssue(topic, i, IssueKind.BAD_QUATERNION, f"transform {name} has a quaternion of norm {norm:.6f}; dropped", (i,)))
            continue
        if abs(norm - 1.0) > 1e-9:
            # Hand-typed quaternions (0.7071, ...) are a little off; scaling them is what tf2 does too.
            issues.append(LogIssue(topic, i, IssueKind.BAD_QUATERNION, f"transform {name} has a quaternion of norm {norm:.6f}; renormalised", ()))
            qa = qa / norm
        try:
            st = StaticTransform(parent, child, ta, qa, t)
        except InputError as exc:
            issues.append(LogIssue(topic, i, IssueKind.MISSING_TRANSFORM, f"unusable transform {name} ({exc}); dropped", (i,)))
            continue
        old = latest.get((parent, child))
        if old is not None and not (np.array_equal(old.translation_m, st.translation_m)
                                    and np.array_equal(old.parent_quat_wxyz_child, st.parent_quat_wxyz_child)):
            issues.append(LogIssue(topic, i, IssueKind.TRANSFORM_CHANGED, f"static transform {name} is given again with other values; the later one is used"))
        latest[(parent, child)] = st
    return list(latest.values())


def _navsat_stream(col: _Collector, key: str, topic: str, kind: str, issues: list[LogIssue]) -> GnssStream:
    a = _arrays(col, key)
    default_frame = {"gnss": "gps", "zenith_fix": "star_camera"}.get(key, "body")
    if not len(a["stamp"]):
        return GnssStream.empty(default_frame, kind)
    v = a["v"].reshape(-1, 3)
    cov = a["cov"].reshape(-1, 9)
    with np.errstate(invalid="ignore"):
        out_of_range = (np.abs(v[:, 0]) > 90.0) | (np.abs(v[:, 1]) > 360.0) | np.isinf(v[:, 2])
    kept, t, found = checks.clean(
        topic, a["stamp"], a["log"], [v[:, :2], cov],
        [checks.Rejection(out_of_range, IssueKind.OUT_OF_RANGE, "have latitude beyond +-90 deg, longitude beyond +-360 deg or infinite altitude")],
        message_index=a["i"],
    )
    issues += found
    status = a["status"][kept].astype(np.int8)
    return GnssStream(t, v[kept, 0], v[kept, 1], v[kept, 2], cov[kept].reshape(-1, 3, 3), status,
                      a["cov_type"][kept].astype(np.uint8), _frame_id(col, key, default_frame), kind)


def _baro(col: _Collector, topic: str, issues: list[LogIssue]) -> BaroStream:
    """/baro is optional (older logs have none): an absent topic is an empty stream, no issue."""
    a = _arrays(col, "baro")
    if not len(a["stamp"]):
        return BaroStream.empty()
    v = a["v"].reshape(-1, 2)
    with np.errstate(invalid="ignore"):
        out_of_range = (v[:, 0] <= 0) | (v[:, 1] < 0)
    kept, t, found = checks.clean(
        topic, a["stamp"], a["log"], [v],
        [checks.Rejection(out_of_range, IssueKind.OUT_OF_RANGE, "have a non-positive pressure or a negative variance")],
        message_index=a["i"],
    )
    issues += found
    issues += checks.baro_unit_checks(topic, v[kept, 0])
    issues += checks.gap_checks(topic, a["i"][kept], t, min_gap_s=1.0)
    return BaroStream(t, v[kept, 0], v[kept, 1], _frame_id(col, "baro", "baro"))


def _truth(col: _Collector, topic: str, raw_meta: dict[str, str], issues: list[LogIssue]) -> TruthStream:
    meta: dict[str, Any] = {}
    for k, s in raw_meta.items():
        try:
            meta[k] = json.loads(s)
        except ValueError:
            meta[k] = s
            issues.append(LogIssue("", None, IssueKind.CORRUPT, f"truth metadata {k!r} is not JSON; kept as text"))
    a = _arrays(col, "truth")
    if not len(a["stamp"]):
        empty = TruthStream.empty()
        return TruthStream(empty.t_ns, empty.position_ecef_m, empty.velocity_ecef_m_s, empty.ecef_quat_wxyz_body,
                           empty.accel_bias_m_s2, empty.gyro_bias_rad_s, meta)
    v = a["v"].reshape(-1, 16)
    kept, t, found = checks.clean(topic, a["stamp"], a["log"], [v], [checks.quaternion_norm_rejection(v[:, 6:10])], message_index=a["i"])
    issues += found
    v = v[kept]
    return TruthStream(t, v[:, 0:3], v[:, 3:6], v[:, 6:10], v[:, 10:13], v[:, 13:16], meta)


def _sequence_gaps(scanner: McapScanner, col: _Collector) -> list[LogIssue]:
    """starfusion numbers each channel's messages 0, 1, 2, ...: holes mean lost messages.

    Used only without a summary (whose counts are checked by the scanner) and
    only for files starfusion wrote (other writers use sequence differently).
    """
    if scanner.header is None or not scanner.header.library.startswith("starfusion"):
        return []
    if scanner.summary is not None and scanner.summary.statistics is not None:
        return []
    out = []
    for cid, seqs in sorted(col.sequences.items()):
        s = np.unique(np.asarray(seqs, dtype=np.int64))
        missing = int(s[-1]) + 1 - len(s) if len(s) else 0
        if missing > 0:
            ch = scanner.channels[cid]
            first_gap = int(np.flatnonzero(np.diff(np.concatenate([[-1], s])) > 1)[0])
            out.append(LogIssue(ch.topic, first_gap, IssueKind.LOST,
                                f"message sequence numbers show {missing} messages missing (first before message #{first_gap} as read)"))
    return out


def _check_mounting(transforms, imu, info, frames, topics, col, issues) -> None:
    if topics.tf_static not in col.topic_count:
        return
    have = {(t.parent, t.child) for t in transforms}
    needed = []
    cam = info.frame_id if info is not None else (frames[0].frame_id if frames else None)
    if cam and cam != BODY_FRAME:
        needed.append(cam)
    if len(imu) and imu.frame_id != BODY_FRAME:
        needed.append(imu.frame_id)
    for child in needed:
        if (BODY_FRAME, child) not in have:
            issues.append(LogIssue(topics.tf_static, None, IssueKind.MISSING_TRANSFORM,
                                   f"no static transform {BODY_FRAME}->{child}; the mounting of {child} is unknown"))
