"""Which topic serves each stream of a flight log (pure: no file access).

A role (``imu``, ``image``, ...) is served by, in order: the topic named for
it (``--topic ROLE=NAME``, a topics file, or the default of
docs/flight_log.md); when the default is absent, a common name (ROS drivers,
image_transport's ``/compressed``, MAVROS); then the only topic in the log
of the role's message type. Several topics of that type and none named is an
ambiguity the reader reports rather than guesses. A named topic that is
absent is absent: no fallback replaces what the user asked for.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, fields, replace
from pathlib import Path

from starfusion.errors import InputError
from starfusion.flightlog.types import DEFAULT_TOPICS, FlightLogTopics

ROLES = tuple(f.name for f in fields(FlightLogTopics))

# Common names per role, tried after the default (the camera_info siblings of the image are added at run time).
ALIASES: dict[str, tuple[str, ...]] = {
    "imu": ("/imu/data_raw", "/imu/data", "/mavros/imu/data_raw", "/mavros/imu/data", "/imu/imu"),
    "image": ("/star_camera/image/compressed", "/star_camera/image_raw", "/star_camera/image_raw/compressed",
              "/camera/image_raw", "/camera/image_raw/compressed", "/image_raw", "/image_raw/compressed"),
    "camera_info": ("/star_camera/image/camera_info", "/camera/camera_info", "/camera_info"),
    "gnss": ("/fix", "/gnss/fix", "/mavros/global_position/raw/fix", "/ublox/fix", "/ublox_gps_node/fix"),
    "baro": ("/mavros/imu/static_pressure", "/air_pressure", "/pressure"),
}
# Roles that a log's only topic of their type may serve (NavSatFix serves several roles: by name only).
BY_TYPE = ("imu", "image", "camera_info", "exposure", "baro", "truth")


@dataclass(frozen=True)
class TopicChoice:
    """The topic chosen for a role and why (for log-info)."""

    role: str
    topic: str | None
    reason: str


def parse_topic_overrides(items: list[str] | None = None, file: str | None = None) -> FlightLogTopics:
    """``--topic ROLE=NAME`` items and a topics file (JSON or YAML ``{role: topic}``) -> FlightLogTopics.

    The command-line items win over the file. Unknown roles and names that are
    not absolute ROS topic names are errors naming what to pass.
    """
    given: dict[str, str] = {}
    if file:
        given.update(_read_topics_file(file))
    for item in items or []:
        role, sep, name = item.partition("=")
        if not sep:
            raise InputError(f"--topic {item!r}: pass ROLE=TOPIC, e.g. imu=/mavros/imu/data_raw")
        given[role.strip()] = name.strip()
    for role, name in given.items():
        if role not in ROLES:
            raise InputError(f"topic role {role!r}: pass one of {', '.join(ROLES)}")
        if not name.startswith("/") or any(c.isspace() for c in name):
            raise InputError(f"topic for {role}: {name!r} is not an absolute ROS topic name (e.g. /imu/data_raw)")
    return replace(DEFAULT_TOPICS, **given)


def _read_topics_file(file: str) -> dict[str, str]:
    path = Path(file)
    try:
        text = path.read_text()
    except OSError as exc:
        raise InputError(f"--topics {file}: cannot read it ({exc.strerror})") from None
    try:
        if path.suffix.lower() == ".json":
            data = json.loads(text)
        else:
            import yaml

            data = yaml.safe_load(text)
    except Exception as exc:  # any parse failure names the file
        raise InputError(f"--topics {file}: not a JSON/YAML mapping of role to topic ({exc})") from None
    if isinstance(data, dict) and isinstance(data.get("topics"), dict):
        data = data["topics"]
    if not isinstance(data, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in data.items()):
        raise InputError(f"--topics {file}: pass a mapping of role to topic, e.g. {{imu: /mavros/imu/data_raw}}")
    return data


def camera_info_siblings(image_topic: str) -> tuple[str, ...]:
    """Where camera drivers put the calibration of an image topic: ``/ns/camera_info`` beside ``/ns/image_raw``."""
    base = image_topic.removesuffix("/compressed")
    ns = base.rsplit("/", 1)[0]
    return tuple(dict.fromkeys((f"{ns}/camera_info", f"{base}/camera_info")))


def choose(role: str, topics: FlightLogTopics, present: dict[str, str], extra_aliases: tuple[str, ...] = ()) -> TopicChoice:
    """The topic for ``role`` among ``present`` (topic -> canonical type of the role's accepted types)."""
    named = getattr(topics, role)
    if named in present:
        how = "as named" if named != getattr(DEFAULT_TOPICS, role) else "the default name"
        return TopicChoice(role, named, how)
    if named != getattr(DEFAULT_TOPICS, role):
        return TopicChoice(role, None, f"{named} (as named) is absent")
    for alias in extra_aliases + ALIASES.get(role, ()):
        if alias in present:
            return TopicChoice(role, alias, "a common name" if alias not in extra_aliases else "beside the image topic")
    if role in BY_TYPE:
        typed = sorted(present)
        if len(typed) == 1:
            return TopicChoice(role, typed[0], f"the only {present[typed[0]]} topic")
        if len(typed) > 1:
            return TopicChoice(role, None, f"several candidates ({', '.join(typed)}): pass --topic {role}=NAME")
    return TopicChoice(role, None, "absent")
