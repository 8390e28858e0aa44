"""How the host clock that stamps live frames is disciplined, and whether it jumped (docs/live.md, "Cameras").

``detect_clock_source()`` asks chrony (``chronyc tracking``) and, failing
that, systemd (``timedatectl``) what the system clock follows, and returns a
short label for ``FrameEvent.clock_source`` with the details and chrony's
bound on the clock's error:

- ``chrony+pps``: chrony's reference is a PPS refclock (GNSS pulse per second);
- ``chrony+gnss``: a GNSS refclock without PPS (NMEA/SHM/SOCK from gpsd);
- ``chrony+ntp``: a network server;
- ``chrony-unsynced``: chrony runs but is not synchronised (e.g. after GNSS
  denial it keeps the last frequency: "free-running" from then on);
- ``ntp``: timedatectl says the clock is NTP-synchronised (not chrony);
- ``host``: nothing known about the clock.

``ClockStepDetector`` notices steps of the realtime clock (a clock set by hand
or by ``chronyc makestep``) from its offset to the monotonic clock.
"""

from __future__ import annotations

import math
import re
import subprocess
import time
from dataclasses import dataclass
from typing import Callable

CLOCK_SOURCES = ("chrony+pps", "chrony+gnss", "chrony+ntp", "chrony-unsynced", "ntp", "host")
_GNSS_REFS = ("GPS", "GNS", "NMEA", "SHM", "SOCK", "GPSD", "UBX", "GLO", "GAL")


@dataclass(frozen=True)
class ClockInfo:
    """source: one of ``CLOCK_SOURCES``. detail: what the tool said (reference, stratum, offset).
    max_error_s: chrony's bound on the system clock's error (|offset| + root dispersion + root delay / 2),
    NaN when unknown."""

    source: str
    detail: str = ""
    max_error_s: float = math.nan


Runner = Callable[[list[str]], str]


def _run(argv: list[str]) -> str:
    """stdout of a short command, "" if it is missing, fails or hangs (1 s)."""
    try:
        done = subprocess.run(argv, capture_output=True, text=True, timeout=1.0, check=False)
    except (OSError, subprocess.SubprocessError):
        return ""
    return done.stdout if done.returncode == 0 else ""


def _seconds(text: str) -> float:
    m = re.search(r"([-+]?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?)\s*seconds?(?:\s+(fast|slow))?", text)
    if not m:
        return math.nan
    v = float(m.group(1))
    return -v if m.group(2) == "slow" else v


def parse_chrony_tracking(text: str) -> ClockInfo | None:
    """``chronyc tracking`` output -> ClockInfo (None if it is not that output)."""
    fields = {}
    for line in text.splitlines():
        key, sep, value = line.partition(":")
        if sep:
            fields[key.strip().lower()] = value.strip()
    ref = fields.get("reference id")
    if ref is None:
        return None
    m = re.match(r"([0-9A-Fa-f]+)\s*\((.*)\)", ref)
    ref_hex, ref_name = (m.group(1), m.group(2).strip()) if m else (ref, "")
    leap = fields.get("leap status", "")
    stratum = fields.get("stratum", "?")
    offset = _seconds(fields.get("system time", ""))
    dispersion = _seconds(fields.get("root dispersion", ""))
    delay = _seconds(fields.get("root delay", ""))
    bound = abs(offset) + dispersion + delay / 2.0
    detail = f"chrony reference {ref_name or ref_hex}, stratum {stratum}, leap status {leap or '?'}"
    if math.isfinite(offset):
        detail += f", system time {offset:+.9f} s"
    try:
        no_reference = int(ref_hex, 16) == 0
    except ValueError:
        no_reference = True
    if no_reference or "not synchronised" in leap.lower():
        return ClockInfo("chrony-unsynced", detail, math.nan)
    name = ref_name.upper()
    if "PPS" in name:
        source = "chrony+pps"
    elif name.startswith(_GNSS_REFS):
        source = "chrony+gnss"
    else:
        source = "chrony+ntp"
    return ClockInfo(source, detail, bound if math.isfinite(bound) else math.nan)


def detect_clock_source(run: Runner = _run) -> ClockInfo:
    """What disciplines the host clock (chrony, then timedatectl; ``host`` when neither says)."""
    info = parse_chrony_tracking(run(["chronyc", "-n", "tracking"]))
    if info is not None:
        return info
    synced = run(["timedatectl", "show", "-p", "NTPSynchronized", "--value"]).strip().lower()
    if synced == "yes":
        return ClockInfo("ntp", "timedatectl: NTPSynchronized=yes (not chrony: no error bound)")
    if synced == "no":
        return ClockInfo("host", "timedatectl: NTPSynchronized=no")
    return ClockInfo("host", "neither chronyc nor timedatectl answered: the clock's discipline is unknown")


class ClockStepDetector:
    """``check()`` returns the step (s) of the realtime clock against the monotonic one since the last
    call when it exceeds ``threshold_s``, else 0.0. A slewing clock (chrony's normal correction, at most
    0.05 %) stays below a millisecond between frames; a step does not."""

    def __init__(self, threshold_s: float = 0.001, realtime: Callable[[], int] = time.time_ns,
                 monotonic: Callable[[], int] = time.monotonic_ns):
        self.threshold_ns = int(threshold_s * 1e9)
        self._realtime, self._monotonic = realtime, monotonic
        self._offset: int | None = None

    def check(self) -> float:
        offset = self._realtime() - self._monotonic()
        last, self._offset = self._offset, offset
        if last is None or abs(offset - last) <= self.threshold_ns:
            return 0.0
        return (offset - last) / 1e9


__all__ = ["CLOCK_SOURCES", "ClockInfo", "ClockStepDetector", "detect_clock_source", "parse_chrony_tracking"]
