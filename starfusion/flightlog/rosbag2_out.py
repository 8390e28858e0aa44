"""rosbag2 directories from starfusion's MCAP outputs (``--format ros2``; docs/flight_log.md).

A rosbag2 bag is a folder ``NAME/`` holding ``NAME_0.mcap`` and a
``metadata.yaml`` that lists the file, its time span and, per topic, the
message type, count and offered QoS. starfusion writes the MCAP exactly as
for ``--format mcap`` and describes it afterwards: ``bag_metadata`` (pure)
builds the document from a ``BagTopic`` list, ``topics_from_mcap`` reads
that list from a finished file's summary, ``write_bag_metadata`` does both
and writes the file. Version 8 (rosbag2 Jazzy) with QoS profiles as the YAML
text the channels carry (Humble's integer form), which rosbag2 and rosbags
read alike.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

from starfusion.errors import InputError

BAG_VERSION = 8
METADATA_FILE = "metadata.yaml"
STORAGE_IDENTIFIER = "mcap"


@dataclass(frozen=True)
class BagTopic:
    """One topic of a bag: its message type, how many messages, the QoS its channels offered (YAML text)."""

    name: str
    type: str
    message_count: int
    offered_qos_profiles: str = ""
    serialization_format: str = "cdr"


def bag_file_name(folder: str | os.PathLike) -> str:
    """The MCAP file inside a bag folder, named as rosbag2 names it: ``out/`` -> ``out_0.mcap``."""
    return f"{Path(folder).name}_0.mcap"


def bag_metadata(file_name: str, topics: Sequence[BagTopic], *, start_ns: int, end_ns: int,
                 custom_data: dict[str, str] | None = None) -> dict[str, Any]:
    """The ``metadata.yaml`` document (a dict) of a one-file bag whose messages span [start_ns, end_ns]."""
    count = sum(int(t.message_count) for t in topics)
    start, duration = (int(start_ns), max(0, int(end_ns) - int(start_ns))) if count else (0, 0)
    return {"rosbag2_bagfile_information": {
        "version": BAG_VERSION,
        "storage_identifier": STORAGE_IDENTIFIER,
        "duration": {"nanoseconds": duration},
        "starting_time": {"nanoseconds_since_epoch": start},
        "message_count": count,
        "topics_with_message_count": [
            {"topic_metadata": {"name": t.name, "type": t.type, "serialization_format": t.serialization_format,
                                "offered_qos_profiles": t.offered_qos_profiles, "type_description_hash": ""},
             "message_count": int(t.message_count)}
            for t in topics
        ],
        "compression_format": "",
        "compression_mode": "",
        "relative_file_paths": [file_name],
        "files": [{"path": file_name, "starting_time": {"nanoseconds_since_epoch": start},
                   "duration": {"nanoseconds": duration}, "message_count": count}],
        "custom_data": dict(custom_data or {}),
        "ros_distro": "",
    }}


def metadata_yaml(document: dict[str, Any]) -> str:
    """``bag_metadata``'s document as YAML text (keys in rosbag2's order)."""
    import yaml

    # no line folding: each QoS text stays one double-quoted line, as rosbag2 writes it
    return yaml.safe_dump(document, sort_keys=False, default_flow_style=False, allow_unicode=True, width=float("inf"))


def topics_from_mcap(path: str | os.PathLike) -> tuple[list[BagTopic], int, int]:
    """(topics, first log time ns, last log time ns) from a finished MCAP file's summary.

    Channels sharing a topic, type and QoS (e.g. two estimators on one topic) are one rosbag2 topic.
    """
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    if summary is None or summary.statistics is None:
        raise InputError(f"{path}: the MCAP file has no summary with statistics (not finished?): cannot describe it as a bag")
    stats = summary.statistics
    topics: dict[tuple[str, str, str], int] = {}
    for cid in sorted(summary.channels):
        ch = summary.channels[cid]
        schema = summary.schemas.get(ch.schema_id)
        key = (ch.topic, schema.name if schema is not None else "", ch.metadata.get("offered_qos_profiles", ""))
        topics[key] = topics.get(key, 0) + int(stats.channel_message_counts.get(cid, 0))
    out = [BagTopic(topic, msgtype, n, qos, "cdr") for (topic, msgtype, qos), n in topics.items()]
    return out, int(stats.message_start_time), int(stats.message_end_time)


def write_bag_metadata(folder: str | os.PathLike, file_name: str | None = None, *,
                       custom_data: dict[str, str] | None = None) -> Path:
    """Describe ``folder/file_name`` (default ``bag_file_name(folder)``) in ``folder/metadata.yaml``; synced to disk."""
    folder = Path(folder)
    name = file_name or bag_file_name(folder)
    topics, start, end = topics_from_mcap(folder / name)
    text = metadata_yaml(bag_metadata(name, topics, start_ns=start, end_ns=end, custom_data=custom_data))
    target, tmp = folder / METADATA_FILE, folder / f"{METADATA_FILE}.tmp"
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, target)
    return target


__all__ = ["BAG_VERSION", "BagTopic", "METADATA_FILE", "bag_file_name", "bag_metadata", "metadata_yaml", "topics_from_mcap",
           "write_bag_metadata"]
