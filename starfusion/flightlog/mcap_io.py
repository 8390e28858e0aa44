"""Reading flight logs from MCAP (docs/flight_log.md); the writer is in ``writer.py``.

``read_flight_log`` takes a path (a file, or a rosbag2 directory: its .mcap
files read as one log in the order of metadata.yaml, ``rosbag2_dir``) or a
seekable binary file object. It reads rosbag2 recordings as they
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
from dataclasses import dataclass, replace
from pathlib import Path
from typing import IO, Any, Callable, Iterator, Sequence

import numpy as np
from mcap.records import Channel, Message, Schema

from starfusion.errors import InputError
from starfusion.timeutil import NS_PER_S
from starfusion.flightlog import checks, rosbag2_dir, tf_tree, topic_map
from starfusion.flightlog import ros2_schemas as msgs
from starfusion.flightlog.mcap_scan import ChunkError, Location, McapScanner, read_message, decode_chunk, read_record_at
from starfusion.flightlog.rosbag2_dir import Rosbag2Metadata
from starfusion.flightlog.types import (
    DEFAULT_TOPICS,
    BaroStream,
    BodyMounting,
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


# role -> message types accepted on its topic
_ACCEPTED = {
    "imu": {msgs.IMU},
    "image": {msgs.IMAGE, msgs.COMPRESSED_IMAGE},
    "camera_info": {msgs.CAMERA_INFO},
    "exposure": {msgs.EXPOSURE},
    "tf_static": {msgs.TF_MESSAGE},
    "tf": {msgs.TF_MESSAGE},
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
    """The files a log is read from, in order: one path, a rosbag2 directory's parts, or a caller's file object.

    Paths are re-opened for every pass; a caller's seekable file object is
    never closed here. ``paths``: the files, read as one log in this order
    (``part_names`` names them; empty for a file object); ``bag``: a
    directory's metadata.yaml; ``issues``: what the directory itself gets
    wrong (missing parts, an inferred order).
    """

    def __init__(self, source: str | os.PathLike | IO[bytes]):
        self.bag: Rosbag2Metadata | None = None
        self.issues: list[LogIssue] = []
        if hasattr(source, "read"):
            self.paths: list[Path] = []
            self.fileobj: IO[bytes] | None = source  # type: ignore[assignment]
            self.name = str(getattr(source, "name", "<stream>"))
            self.part_names = [self.name]
            try:
                seekable = source.seekable()  # type: ignore[union-attr]
            except (AttributeError, ValueError):
                seekable = False
            if not seekable:
                raise InputError(f"{self.name}: pass a path or a seekable binary file (frames are re-read from it)")
            return
        path = Path(source)
        self.fileobj = None
        if path.is_dir():
            self.paths, listed = self._directory(path)
            self.name = str(path) if listed > 1 else str(self.paths[0])
        else:
            if not path.exists():
                raise InputError(f"{path}: no such file; pass the path of an MCAP flight log")
            self.paths = [path]
            self.name = str(path)
        self.part_names = [str(p) for p in self.paths]

    def _directory(self, path: Path) -> tuple[list[Path], int]:
        """A rosbag2 directory -> (its .mcap parts in recording order, how many files it should have)."""
        found = [p for p in path.glob("*.mcap") if p.is_file()]
        found_names = rosbag2_dir.name_order(p.name for p in found)
        listing = ", ".join(found_names) or "none"
        meta_path = path / rosbag2_dir.METADATA_FILE
        if not meta_path.exists():
            if not found:
                others = sorted(p.name for p in path.glob("*.db3"))
                hint = f" (it holds {', '.join(others)}: SQLite storage; convert it to MCAP with `ros2 bag convert`)" if others else ""
                raise InputError(f"{path} is a directory with 0 .mcap files{hint}; pass an MCAP flight log or a rosbag2 directory")
            order = found_names
            if len(order) > 1:
                self.issues.append(LogIssue("", None, IssueKind.BAG_METADATA,
                                            f"{path} has no {rosbag2_dir.METADATA_FILE}: its {len(order)} .mcap files are read as one log "
                                            f"in the order of the numbers in their names ({', '.join(order)})"))
            return [path / n for n in order], len(order)
        try:
            self.bag = rosbag2_dir.parse_metadata(meta_path.read_text(encoding="utf-8", errors="replace"))
        except (OSError, rosbag2_dir.BagMetadataError) as exc:
            why = f"cannot be read ({exc.strerror})" if isinstance(exc, OSError) else str(exc)
            if len(found) != 1:
                raise InputError(f"{meta_path} {why}, and {path} is a directory with {len(found)} .mcap files ({listing}): "
                                 f"repair {rosbag2_dir.METADATA_FILE}, remove it to read the files in the order of their names, "
                                 "or pass one .mcap file") from exc
            self.issues.append(LogIssue("", None, IssueKind.BAG_METADATA,
                                        f"{meta_path} {why}; the directory's one .mcap file is read (message counts not checked)"))
            return found, 1
        bag = self.bag
        if bag.storage.lower() != "mcap":
            raise InputError(f"{path}: the bag's storage is {bag.storage!r} ({', '.join(bag.files)}); the reader takes MCAP storage: "
                             f"convert the bag with `ros2 bag convert` (storage_id: mcap)")
        if bag.compression_mode:
            raise InputError(f"{path}: the bag is compressed by rosbag2 ({bag.compression_format or '?'}, compression_mode "
                             f"{bag.compression_mode}); the reader takes uncompressed MCAP files (MCAP's own chunk compression is fine): "
                             "convert it with `ros2 bag convert` without compression")
        parts, missing = [], []
        for k, rel in enumerate(bag.files):
            p = path / rel
            if not p.is_file() and (path / Path(rel).name).is_file():
                p = path / Path(rel).name  # rosbag2 before Galactic put the bag's directory in front
            if p.is_file():
                parts.append(p)
            else:
                missing.append((k, rel, p))
        if not parts:
            raise InputError(f"{meta_path} lists {', '.join(bag.files)}, and none of them is in {path}; "
                             f"the directory has {len(found)} .mcap files ({listing})")
        for k, rel, p in missing:
            n = bag.file_count(rel)
            self.issues.append(LogIssue("", None, IssueKind.LOST,
                                        f"{p.name}, part {k + 1} of {len(bag.files)} in {rosbag2_dir.METADATA_FILE}, is missing; its "
                                        + (f"{n} messages are lost" if n is not None else "messages are lost")))
        for p in parts:
            if p.suffix != ".mcap":
                raise InputError(f"{meta_path} lists {p.name}, not an .mcap file; the reader takes MCAP storage")
        unlisted = sorted(set(p.resolve() for p in found) - set(p.resolve() for p in parts + [m[2] for m in missing]))
        if unlisted:
            self.issues.append(LogIssue("", None, IssueKind.BAG_METADATA,
                                        f"{', '.join(p.name for p in unlisted)} in {path} not listed in {rosbag2_dir.METADATA_FILE}; not read"))
        if bag.version > rosbag2_dir.NEWEST_VERSION:
            self.issues.append(LogIssue("", None, IssueKind.BAG_METADATA,
                                        f"{rosbag2_dir.METADATA_FILE} is version {bag.version}, newer than the reader knows "
                                        f"({rosbag2_dir.NEWEST_VERSION}); read by the fields it knows"))
        return parts, len(bag.files)

    @contextlib.contextmanager
    def open(self, part: int = 0) -> Iterator[tuple[IO[bytes], int]]:
        if self.fileobj is not None:
            f = self.fileobj
            f.seek(0, io.SEEK_END)
            yield f, f.tell()
            return
        try:
            f = open(self.paths[part], "rb")
        except OSError as exc:
            raise InputError(f"{self.part_names[part]}: cannot open it ({exc.strerror})") from exc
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


# Channel ids are per file (uint16); in a log of several files (a split rosbag2 bag) the reader
# numbers a channel part << _PART_SHIFT | its id in the file, so every id is unique across the parts.
_PART_SHIFT = 16


def _log_channel_id(part: int, channel_id: int) -> int:
    return (part << _PART_SHIFT) | channel_id


def _part_of(log_channel_id: int) -> tuple[int, int]:
    """A log-wide channel id -> (part, the channel's id in that file)."""
    return log_channel_id >> _PART_SHIFT, log_channel_id & ((1 << _PART_SHIFT) - 1)


@dataclass(frozen=True)
class _FrameRef:
    message_index: int
    t_ns: int
    location: Location  # in the file of the channel's part
    channel_id: int  # log-wide (_log_channel_id)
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
        with contextlib.ExitStack() as stack:
            files: dict[int, IO[bytes]] = {}
            cached: tuple[int, int, list] | None = None  # (part, chunk offset, its records)
            for k in indices:
                ref = self._refs[k]
                part, file_channel_id = _part_of(ref.channel_id)
                if part not in files:
                    files[part] = stack.enter_context(self._opener.open(part))[0]
                f = files[part]
                where = f"{self._opener.part_names[part]}: frame {k} (message #{ref.message_index} at byte {ref.location.offset})"
                try:
                    if ref.location.in_chunk >= 0:
                        if cached is None or cached[:2] != (part, ref.location.offset):
                            _, body = read_record_at(f, ref.location.offset)
                            cached = (part, ref.location.offset, decode_chunk(body))
                        msg = cached[2][ref.location.in_chunk]
                    else:
                        _, body = read_record_at(f, ref.location.offset)
                        msg = read_message(body)
                    if not isinstance(msg, Message) or msg.channel_id != file_channel_id:
                        raise ChunkError("the record there is no longer this frame")
                    dec = self._decoders.get(ref.channel_id)
                    if dec is None:
                        dec = self._decoders[ref.channel_id] = _make_decoder(self._schemas[ref.channel_id])[0]
                    image = _image_pixels(ref.kind, dec(msg.data))
                except (ChunkError, _BadImage, ValueError, IndexError, struct.error) as exc:
                    raise InputError(f"{where} cannot be read again ({exc}); was the file changed since it was read?") from exc
                yield CameraFrame(ref.t_ns, image, ref.exposure_s, ref.encoding, ref.frame_id, k)


# -- the parts of a log, scanned in order -----------------------------------------------


class _ScannedLog:
    """What ``read_flight_log`` uses of a ``McapScanner``, over every part of a log read as one.

    channels: log-wide channel id (``_log_channel_id``) -> its Channel (with
    that id). header / summary: the first part's, the summary only when every
    part has one with statistics (then the scanners have checked the counts).
    topic_counts: messages read per topic, over the parts.
    """

    def __init__(self, issues: list[LogIssue]):
        self.issues = issues
        self.channels: dict[int, Channel] = {}
        self.metadata: dict[str, dict[str, str]] = {}
        self.header = None
        self.summary = None
        self.topic_counts: dict[str, int] = defaultdict(int)


def _scan(opener: _Opener, col: _Collector) -> _ScannedLog:
    """Every message of every part, in order, into ``col``; a split bag's channels renumbered log-wide."""
    out = _ScannedLog(list(opener.issues))
    n_parts = max(1, len(opener.paths))
    summaries, unreadable = [], []
    for part in range(n_parts):
        name = opener.part_names[part]
        renumbered: dict[int, Channel] = {}
        try:
            with opener.open(part) as (f, size):
                scanner = McapScanner(f, size, name)
                for ch, msg, loc in scanner.messages():
                    if part:
                        ch = renumbered.get(ch.id) or renumbered.setdefault(ch.id, replace(ch, id=_log_channel_id(part, ch.id)))
                    out.topic_counts[ch.topic] += 1
                    col.add(scanner, ch, msg, loc)
                scanner.finish()
        except InputError as exc:  # raised before any message: not MCAP, empty, cannot be opened
            if n_parts == 1:
                raise
            unreadable.append(str(exc))
            out.issues.append(LogIssue("", None, IssueKind.CORRUPT, f"{exc}; part {part + 1} of {n_parts}: its messages are lost"))
            continue
        if n_parts == 1:
            out.issues += scanner.issues
        else:
            short = Path(name).name
            out.issues += [LogIssue(i.topic, i.index, i.kind, f"{short}: {i.message}", i.indices) for i in scanner.issues]
        for cid, ch in scanner.channels.items():
            out.channels[_log_channel_id(part, cid)] = renumbered.get(cid) or (replace(ch, id=_log_channel_id(part, cid)) if part else ch)
        for md_name, values in scanner.metadata.items():
            out.metadata.setdefault(md_name, {}).update(values)
        if out.header is None:
            out.header = scanner.header
        summaries.append(scanner.summary)
    if len(unreadable) == n_parts:
        raise InputError(f"{opener.name}: none of its {n_parts} .mcap files is readable ({'; '.join(unreadable)})")
    if summaries and all(s is not None and s.statistics is not None for s in summaries) and not unreadable:
        out.summary = summaries[0]
    if opener.bag is not None:
        out.issues += _bag_count_issues(opener.bag, out.topic_counts)
    return out


def _bag_count_issues(bag: Rosbag2Metadata, read: dict[str, int]) -> list[LogIssue]:
    """metadata.yaml's message counts against what was read: a shortfall is ``lost``, more is informational."""
    out, where = [], rosbag2_dir.METADATA_FILE
    for topic, n in bag.topic_counts.items():
        got = read.get(topic, 0)
        if got < n:
            out.append(LogIssue(topic, None, IssueKind.LOST, f"{where} counts {n} messages on {topic}, {got} were read; {n - got} lost"))
        elif got > n:
            out.append(LogIssue(topic, None, IssueKind.BAG_METADATA, f"{where} counts {n} messages on {topic}, {got} were read"))
    unlisted = sorted(t for t in read if t not in bag.topic_counts)
    if unlisted and bag.topic_counts:
        out.append(LogIssue("", None, IssueKind.BAG_METADATA, f"{where} does not list the topics {', '.join(unlisted)} (read regardless)"))
    return out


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
        # every topic that could serve a role (named, a common name, or of the role's type) -> its type;
        # rows, frames and calibrations are kept per topic until topic_map chooses (select_topics)
        self.candidates: dict[str, dict[str, str]] = defaultdict(dict)
        self.frames_of: dict[str, list[_FrameRef]] = defaultdict(list)
        self.bad_frames_of: dict[str, dict[str, list[int]]] = defaultdict(lambda: defaultdict(list))
        self.camera_infos_of: dict[str, list[tuple[int, CameraInfo]]] = defaultdict(list)
        self.channel_role: dict[int, str | None] = {}
        self.key = ""  # rows key of the message being added: "role|topic"
        self.transforms: list[tuple[int, int, str, str, tuple, tuple]] = []
        # /tf per edge: (first message index, first transform, moved): constant edges are mountings
        self.tf_edges: dict[tuple[str, str], list] = {}
        self.channel_schema: dict[int, Schema] = {}

    def add(self, scanner: McapScanner, ch: Channel, msg: Message, loc: Location) -> None:
        topic = ch.topic
        schema = scanner.schemas.get(ch.schema_id)
        self.topic_schemas[topic].add(schema.name if schema is not None else "(no schema)")
        self.topic_count[topic] += 1
        self.topic_first.setdefault(topic, msg.log_time)
        self.topic_last[topic] = msg.log_time
        self.sequences[ch.id].append(msg.sequence)
        if ch.id not in self.channel_role:
            self.channel_role[ch.id] = self.roles.get(topic) or _candidate_role(topic, schema)
        role = self.channel_role[ch.id]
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
        self.candidates[role][topic] = msgs.canonical_name(schema.name)
        self.key = f"{role}|{topic}"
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
        r = self.rows[self.key]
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
            self.bad_frames_of[ch.topic][str(exc)].append(i)
            return
        self.frames_of[ch.topic].append(_FrameRef(i, _stamp_ns(m.header), loc, ch.id, kind, enc, w, h, str(m.header.frame_id)))
        self.rows[self.key]["log"].append(msg.log_time)

    def _add_exposure(self, ch, m, msg, loc, i, schema) -> None:
        r = self.rows[self.key]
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
        self.camera_infos_of[ch.topic].append((i, info))

    def _add_tf_static(self, ch, m, msg, loc, i, schema) -> None:
        for tf in m.transforms:
            tr, q = tf.transform.translation, tf.transform.rotation
            self.transforms.append((i, _stamp_ns(tf.header), str(tf.header.frame_id), str(tf.child_frame_id),
                                    (tr.x, tr.y, tr.z), (q.w, q.x, q.y, q.z)))  # ROS xyzw -> wxyz

    def _add_tf(self, ch, m, msg, loc, i, schema) -> None:
        for tf in m.transforms:
            tr, q = tf.transform.translation, tf.transform.rotation
            key = (str(tf.header.frame_id), str(tf.child_frame_id))
            value = ((tr.x, tr.y, tr.z), (q.w, q.x, q.y, q.z))
            edge = self.tf_edges.get(key)
            if edge is None:
                self.tf_edges[key] = [i, _stamp_ns(tf.header), value, False]
            elif not edge[3] and value != edge[2]:
                a, b = np.asarray(edge[2][1]), np.asarray(value[1])
                edge[3] = bool(abs(abs(float(a @ b)) / max(np.linalg.norm(a) * np.linalg.norm(b), 1e-300) - 1.0) > 1e-12)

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
        self._navsat(self.key, m, msg, i)

    def _add_zenith_fix(self, ch, m, msg, loc, i, schema) -> None:
        self._navsat("zenith_fix", m, msg, i)

    def _add_trajectory(self, ch, m, msg, loc, i, schema) -> None:
        self._navsat("trajectory:" + ch.metadata.get("estimator", "unknown"), m, msg, i)

    def _add_baro(self, ch, m, msg, loc, i, schema) -> None:
        r = self.rows[self.key]
        r["i"].append(i)
        r["stamp"].append(_stamp_ns(m.header))
        r["log"].append(msg.log_time)
        r["v"].append((float(m.fluid_pressure), float(m.variance)))
        r["frame_id"].append(m.header.frame_id)

    def _add_truth(self, ch, m, msg, loc, i, schema) -> None:
        r = self.rows[self.key]
        r["i"].append(i)
        r["stamp"].append(_stamp_ns(m.header))
        r["log"].append(msg.log_time)
        p, v, q, ba, bg = m.position_ecef_m, m.velocity_ecef_m_s, m.ecef_q_body, m.accel_bias_m_s2, m.gyro_bias_rad_s
        r["v"].append((p.x, p.y, p.z, v.x, v.y, v.z, q.w, q.x, q.y, q.z, ba.x, ba.y, ba.z, bg.x, bg.y, bg.z))


def _candidate_role(topic: str, schema: Schema | None) -> str | None:
    """The role an unnamed topic could serve: a common name of the role, or a type some role may be found by."""
    if schema is None:
        return None
    name = msgs.canonical_name(schema.name)
    for role in topic_map.ROLES:
        if name in _ACCEPTED.get(role, ()) and (topic in topic_map.ALIASES.get(role, ()) or role in topic_map.BY_TYPE):
            return role
    return None


def _select_topics(col: _Collector, topics: FlightLogTopics) -> tuple[FlightLogTopics, dict[str, topic_map.TopicChoice]]:
    """The topic serving each role (``topic_map.choose``); its rows become the role's, the other candidates go."""
    choices: dict[str, topic_map.TopicChoice] = {}
    used: dict[str, str] = {}
    for role in ("image",) + tuple(r for r in _ACCEPTED if r != "image"):  # the image first: camera_info sits beside it
        extra = topic_map.camera_info_siblings(used["image"]) if role == "camera_info" and "image" in used else ()
        c = topic_map.choose(role, topics, col.candidates.get(role, {}), extra)
        choices[role] = c
        if c.topic is not None:
            used[role] = c.topic
    for key in [k for k in col.rows if "|" in k]:
        role, topic = key.split("|", 1)
        rows = col.rows.pop(key)
        if used.get(role) == topic:
            col.rows[role] = rows
    col.frames = col.frames_of.get(used.get("image", ""), [])
    col.bad_frames = col.bad_frames_of.get(used.get("image", ""), {})
    col.camera_infos = col.camera_infos_of.get(used.get("camera_info", ""), [])
    return replace(topics, **{r: t for r, t in used.items() if r != "trajectory"}), choices


def read_flight_log(source: str | os.PathLike | IO[bytes], *, topics: FlightLogTopics = DEFAULT_TOPICS,
                    body_frame: str | None = None, body_axes: str = "auto") -> FlightLog:
    """Read an MCAP flight log into typed streams; see docs/flight_log.md.

    body_frame / body_axes: the tf frame taken as the vehicle body (default:
    the root of the tree holding the IMU and the camera) and its axes ("frd",
    "flu", or "auto" from its name); they set ``FlightLog.mounting``
    (``tf_tree.body_mounting``).

    Reads everything readable and lists every problem in ``FlightLog.issues``
    (truncation, damaged bytes, missing topics, dropped or reordered samples,
    suspicious units). Raises ``InputError`` only when the source is not an
    MCAP file at all (or cannot be opened), or a rosbag2 directory that
    cannot be read as MCAP (``_Opener``: other storage, unusable metadata). Frames stay in the file:
    ``FlightLog.frames()`` decodes them one at a time.
    """
    opener = _Opener(source)
    col = _Collector(topics)
    scanner = _scan(opener, col)  # every part in order: one file, or a rosbag2 directory's .mcap files as one log
    issues: list[LogIssue] = list(scanner.issues) + col.issues
    for cid, n in sorted(col.skipped.items()):
        ch = scanner.channels[cid]
        issues.append(LogIssue(ch.topic, None, IssueKind.LOST, f"{n} messages on channel {cid} skipped (see the issue above)"))
    for topic, idx in sorted(col.undecodable.items()):
        issues.append(LogIssue(topic, idx[0], IssueKind.UNDECODABLE,
                               f"{len(idx)} messages do not decode with their schema ({checks.describe_indices(idx)}); dropped", tuple(idx)))
    issues += _sequence_gaps(scanner, col)
    topics, topic_choices = _select_topics(col, topics)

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
        topic, choice = getattr(topics, role), topic_choices[role]
        if choice.topic is None and topic not in col.topic_count:
            issues.append(LogIssue(topic, None, IssueKind.MISSING_TOPIC, f"topic {topic} is absent: {consequence}; its stream is empty"
                                   + (f" ({choice.reason})" if choice.reason.startswith("several") else "")))
    for role, choice in topic_choices.items():
        if role not in _REQUIRED and choice.reason.startswith("several"):
            issues.append(LogIssue(getattr(topics, role), None, IssueKind.MISSING_TOPIC, f"no {role} stream: {choice.reason}"))
    mounting = _mounting(transforms, imu, camera_info, frame_refs, topics, col, issues, body_frame, body_axes)

    latency = _recorder_latency(col, topics, frame_refs)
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
        mounting=mounting,
        topic_choices=topic_choices,
        recorder_latency_ms=latency,
        bag=opener.bag,
    )


def _recorder_latency(col: _Collector, topics: FlightLogTopics, frames: list[_FrameRef]) -> dict[str, tuple[float, float]]:
    """topic -> (median, max) of log_time - stamp in ms, where that is a recorder's delay (``checks.is_recorder_latency``)."""
    out = {}
    pairs = {role: (_arrays(col, role)["stamp"], _arrays(col, role)["log"]) for role in ("imu", "exposure", "gnss", "baro", "truth")}
    if frames and len(col.rows.get("image", {}).get("log", [])) == len(col.frames):
        pairs["image"] = (np.array([r.t_ns for r in col.frames], np.int64), np.asarray(col.rows["image"]["log"], np.int64))
    for role, (stamp, log_t) in pairs.items():
        d = (log_t - stamp)[stamp != 0] if len(stamp) == len(log_t) else np.zeros(0)
        if d.size and d.any() and checks.is_recorder_latency(d):
            out[getattr(topics, role)] = (float(np.median(d)) / 1e6, float(d.max()) / 1e6)
    return out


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


def _tf_mountings(col: _Collector, topic: str, static: list[StaticTransform], issues: list[LogIssue]) -> list[StaticTransform]:
    """/tf edges that never move (mountings some drivers publish there), for the mounting tree; /tf_static wins."""
    have = {tf.child for tf in static}
    out = []
    for (parent, child), (i, t, (tr, q), moved) in sorted(col.tf_edges.items()):
        if moved or child in have or parent == child:
            continue
        try:
            qa = np.asarray(q, dtype=np.float64)
            out.append(StaticTransform(parent, child, np.asarray(tr, dtype=np.float64), qa / np.linalg.norm(qa), t))
        except (InputError, FloatingPointError, ValueError) as exc:
            issues.append(LogIssue(topic, i, IssueKind.MISSING_TRANSFORM, f"unusable transform {parent}->{child} ({exc}); dropped", (i,)))
    return out


def _mounting(transforms, imu, info, frames, topics, col, issues, body_frame, body_axes) -> BodyMounting | None:
    """The sensors' mounting through the tf tree, or None with a MISSING_TRANSFORM issue saying why."""
    cam = info.frame_id if info is not None and info.frame_id else (frames[0].frame_id if frames else None)
    if not len(imu) or not cam:
        return None  # no sensor to mount (the missing topics are issues already)
    tree = list(transforms) + _tf_mountings(col, topics.tf, transforms, issues)
    if not tree and imu.frame_id != cam and topics.tf_static not in col.topic_count:
        return None  # no transforms at all: the missing /tf_static is the issue
    try:
        mounting = tf_tree.body_mounting(tree, imu.frame_id, cam, body_frame=body_frame, body_axes=body_axes)
    except InputError as exc:
        moving = sorted(f"{p}->{c}" for (p, c), e in col.tf_edges.items() if e[3])
        extra = f"; {topics.tf} edges that move (not mountings): {', '.join(moving[:5])}" if moving else ""
        issues.append(LogIssue(topics.tf_static, None, IssueKind.MISSING_TRANSFORM, f"{exc}{extra}"))
        return None
    _check_body_axes(mounting, imu, topics, issues)
    return mounting


def _check_body_axes(mounting: BodyMounting, imu, topics, issues: list[LogIssue]) -> None:
    """Flags a body frame whose named axes turn the mean specific force downwards (FLU taken for FRD or back).

    A check, not a guess: the mounting is never flipped here. Any flight
    averages the specific force to about +g upwards, i.e. -z in the FRD body.
    """
    f = np.median(imu.accel_body_m_s2 @ mounting.body_R_imu.T, axis=0)
    if float(np.linalg.norm(f)) > 5.0 and f[2] > 0.7 * float(np.linalg.norm(f)):
        other = "frd" if mounting.body_axes == "flu" else "flu"
        issues.append(LogIssue(topics.imu, None, IssueKind.UNITS_SUSPECT,
                               f"with body frame {mounting.body_frame!r} taken as {mounting.body_axes.upper()}, the median specific "
                               f"force points down the body (+{f[2]:.1f} m/s^2 along FRD z): if that frame is {other.upper()}, "
                               f"pass --body-axes {other}"))
