"""Flight logs: typed streams and MCAP files with ROS 2 messages (docs/flight_log.md).

    from starfusion.flightlog import read_flight_log, FlightLogWriter, summarize

    log = read_flight_log("flight.mcap")
    print(summarize(log))
    for frame in log.frames():       # decoded one at a time from the file
        ...
"""

from starfusion.flightlog.mcap_io import read_flight_log
from starfusion.flightlog.summary import summarize
from starfusion.flightlog.types import (
    DEFAULT_TOPICS,
    LOSS_KINDS,
    BaroStream,
    CameraFrame,
    CameraInfo,
    FlightLog,
    FlightLogTopics,
    GnssStream,
    ImuStream,
    IssueKind,
    LogIssue,
    StaticTransform,
    TopicInfo,
    TruthStream,
)
from starfusion.flightlog.writer import FlightLogWriter

__all__ = [
    "DEFAULT_TOPICS",
    "LOSS_KINDS",
    "BaroStream",
    "CameraFrame",
    "CameraInfo",
    "FlightLog",
    "FlightLogTopics",
    "FlightLogWriter",
    "GnssStream",
    "ImuStream",
    "IssueKind",
    "LogIssue",
    "StaticTransform",
    "TopicInfo",
    "TruthStream",
    "read_flight_log",
    "summarize",
]
