"""rosbag2 bag directories: ``metadata.yaml`` parsed into ``Rosbag2Metadata`` (pure; no I/O).

A rosbag2 recording is a directory holding ``metadata.yaml`` and one or more
storage files (``<name>_0.mcap``, ``<name>_1.mcap``, ... when split). The
metadata's ``rosbag2_bagfile_information`` lists the files in recording order
(``relative_file_paths``) and counts the messages per topic. Its format
versions (rosbag2's ``yaml.hpp``): 3 added compression, 4 the topics'
``offered_qos_profiles`` (a YAML string), 5 ``files`` (per-file counts and
times; Humble writes 5), 6 ``custom_data``, 7 ``type_description_hash``, 8
``ros_distro``, 9 the QoS profiles as YAML lists (Jazzy). The same mapping
is stored in each MCAP file of Iron and later as the ``serialized_metadata``
entry of a metadata record named ``rosbag2``; ``parse_metadata`` takes both.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Any

METADATA_FILE = "metadata.yaml"
INFO_KEY = "rosbag2_bagfile_information"
MCAP_RECORD = "rosbag2"  # MCAP metadata record holding the bag metadata (Iron and later)
MCAP_RECORD_KEY = "serialized_metadata"
NEWEST_VERSION = 9  # Jazzy; newer versions are read by the fields known here


class BagMetadataError(ValueError):
    """metadata.yaml that cannot be used; the message says why."""


@dataclass(frozen=True)
class Rosbag2File:
    """One storage file as metadata.yaml's ``files`` describes it (version 5 and later)."""

    path: str
    message_count: int | None = None
    starting_time_ns: int | None = None
    duration_ns: int | None = None


@dataclass(frozen=True)
class Rosbag2Metadata:
    """A rosbag2 bag's metadata.

    files: ``relative_file_paths``, in recording order. file_info: the
    ``files`` entries (empty before version 5). ros_distro: None before
    version 8. topic_counts / topic_types: per topic, as recorded.
    message_count, starting_time_ns, duration_ns: the bag's totals (None when
    absent).
    """

    version: int
    storage: str
    files: tuple[str, ...]
    topic_counts: dict[str, int] = field(default_factory=dict)
    topic_types: dict[str, str] = field(default_factory=dict)
    file_info: tuple[Rosbag2File, ...] = ()
    message_count: int | None = None
    starting_time_ns: int | None = None
    duration_ns: int | None = None
    ros_distro: str | None = None
    compression_format: str = ""
    compression_mode: str = ""

    def file_count(self, path: str) -> int | None:
        """The message count metadata.yaml gives the file ``path`` (None if it gives none)."""
        return next((f.message_count for f in self.file_info if f.path == path), None)

    def describe(self) -> str:
        """One line: version, distro, storage, files, duration, topics, messages (for log-info)."""
        parts = [f"rosbag2 version {self.version}"]
        if self.ros_distro:
            parts.append(self.ros_distro)
        parts.append(self.storage + (f" ({self.compression_mode} compression {self.compression_format})" if self.compression_mode else ""))
        parts.append(f"{len(self.files)} file{'s' if len(self.files) != 1 else ''}")
        if self.duration_ns is not None:
            parts.append(f"{self.duration_ns / 1e9:.3f} s")
        parts.append(f"{len(self.topic_counts)} topics")
        if self.message_count is not None:
            parts.append(f"{self.message_count} messages")
        return ", ".join(parts)


def _int(value: Any, what: str) -> int:
    if isinstance(value, int) and not isinstance(value, bool):
        return value
    if isinstance(value, str) and re.fullmatch(r"\s*-?\d+\s*", value):
        return int(value)
    raise BagMetadataError(f"{what} is {value!r}, not an integer")


def _opt_int(mapping: dict, key: str, sub: str | None, what: str) -> int | None:
    value = mapping.get(key)
    if value is None:
        return None
    if sub is not None:
        if not isinstance(value, dict) or sub not in value:
            raise BagMetadataError(f"{what} has no {sub}")
        value = value[sub]
    return _int(value, what)


def _str(value: Any, what: str) -> str:
    if value is None:
        return ""
    if not isinstance(value, (str, int, float)) or isinstance(value, bool):
        raise BagMetadataError(f"{what} is {value!r}, not a string")
    return str(value)


def parse_metadata(text: str) -> Rosbag2Metadata:
    """metadata.yaml text (or an MCAP ``serialized_metadata`` value) -> Rosbag2Metadata.

    Raises BagMetadataError saying what is wrong: not YAML, no
    ``rosbag2_bagfile_information``, no file list, fields of the wrong type.
    """
    import yaml

    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        where = getattr(exc, "problem_mark", None)
        at = f" (line {where.line + 1})" if where is not None else ""
        raise BagMetadataError(f"is not valid YAML{at}") from exc
    if isinstance(doc, dict) and INFO_KEY in doc:
        info = doc[INFO_KEY]
    elif isinstance(doc, dict) and "relative_file_paths" in doc:
        info = doc  # the serialized_metadata form: the mapping itself
    else:
        raise BagMetadataError(f"has no {INFO_KEY} mapping")
    if not isinstance(info, dict):
        raise BagMetadataError(f"{INFO_KEY} is {type(info).__name__}, not a mapping")
    if "version" not in info:
        raise BagMetadataError("has no version")
    version = _int(info["version"], "version")
    storage = _str(info.get("storage_identifier"), "storage_identifier")
    if not storage:
        raise BagMetadataError("has no storage_identifier")
    paths = info.get("relative_file_paths")
    if not isinstance(paths, list) or not paths:
        raise BagMetadataError("lists no files (relative_file_paths)")
    files = tuple(_str(p, "relative_file_paths entry") for p in paths)
    if any(not f for f in files):
        raise BagMetadataError("has an empty relative_file_paths entry")

    counts: dict[str, int] = {}
    types: dict[str, str] = {}
    topics = info.get("topics_with_message_count") or []
    if not isinstance(topics, list):
        raise BagMetadataError("topics_with_message_count is not a list")
    for k, t in enumerate(topics):
        meta = t.get("topic_metadata") if isinstance(t, dict) else None
        if not isinstance(meta, dict) or "name" not in meta:
            raise BagMetadataError(f"topics_with_message_count entry {k} has no topic_metadata name")
        name = _str(meta["name"], f"topic {k} name")
        counts[name] = counts.get(name, 0) + _int(t.get("message_count", 0), f"message_count of {name}")
        types[name] = _str(meta.get("type"), f"type of {name}")

    file_info = []
    entries = info.get("files") or []
    if not isinstance(entries, list):
        raise BagMetadataError("files is not a list")
    for k, f in enumerate(entries):
        if not isinstance(f, dict) or "path" not in f:
            raise BagMetadataError(f"files entry {k} has no path")
        what = f"files entry {f['path']!r}"
        file_info.append(Rosbag2File(_str(f["path"], what), _opt_int(f, "message_count", None, f"{what} message_count"),
                                     _opt_int(f, "starting_time", "nanoseconds_since_epoch", f"{what} starting_time"),
                                     _opt_int(f, "duration", "nanoseconds", f"{what} duration")))
    distro = info.get("ros_distro")
    return Rosbag2Metadata(
        version=version,
        storage=storage,
        files=files,
        topic_counts=counts,
        topic_types=types,
        file_info=tuple(file_info),
        message_count=_opt_int(info, "message_count", None, "message_count"),
        starting_time_ns=_opt_int(info, "starting_time", "nanoseconds_since_epoch", "starting_time"),
        duration_ns=_opt_int(info, "duration", "nanoseconds", "duration"),
        ros_distro=_str(distro, "ros_distro") or None,
        compression_format=_str(info.get("compression_format"), "compression_format"),
        compression_mode=_str(info.get("compression_mode"), "compression_mode"),
    )


_NUMBERS = re.compile(r"(\d+)")


def natural_key(name: str) -> tuple:
    """Sort key that orders ``bag_2.mcap`` before ``bag_10.mcap`` (numbers compared as numbers)."""
    return tuple(int(p) if p.isdigit() else p for p in _NUMBERS.split(name))


def name_order(names) -> list[str]:
    """File names in the order rosbag2 numbers its split files (``_0``, ``_1``, ..., ``_10``)."""
    return sorted(names, key=natural_key)
