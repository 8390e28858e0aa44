"""Time at the interfaces: integer nanoseconds of POSIX/UTC time (docs/conventions.md).

Parsing is strict: an ISO 8601 string must carry a zone, a datetime must be
aware. Conversion to astropy ``Time`` happens only inside the astronomy code
(``starfusion.reduction``), via ``astropy_time_from_utc_ns``.
"""

from __future__ import annotations

import calendar
import datetime as _dt
import re
import warnings

import numpy as np

from starfusion.errors import TimeInputError

NS_PER_S = 1_000_000_000

_ISO = re.compile(
    r"^\s*(?P<date>\d{4}-\d{2}-\d{2})[T ](?P<h>\d{2}):(?P<m>\d{2})(?::(?P<s>\d{2})(?P<frac>[.,]\d{1,9})?)?"
    r"\s*(?P<zone>Z|z|UTC|[+-]\d{2}(?::?\d{2})?)?\s*$"
)

_HOW = "write it with a zone, e.g. 2018-07-10T18:21:13Z or 2018-07-10T20:21:13+02:00"


def parse_utc_ns(text: str) -> int:
    """ISO 8601 time with a zone -> integer ns since the POSIX epoch (UTC).

    Sub-second digits are kept to the nanosecond. A naive time is refused.
    """
    if not isinstance(text, str):
        raise TimeInputError(f"time {text!r}: pass an ISO 8601 string; {_HOW}")
    m = _ISO.match(text)
    if not m:
        raise TimeInputError(f"time {text!r} is not ISO 8601; {_HOW}")
    if m.group("zone") is None:
        raise TimeInputError(f"time {text!r} has no time zone, so its instant is ambiguous; {_HOW}")
    try:
        date = _dt.date.fromisoformat(m.group("date"))
    except ValueError as exc:
        raise TimeInputError(f"time {text!r}: invalid date ({exc})") from exc
    h, mi = int(m.group("h")), int(m.group("m"))
    s = int(m.group("s") or 0)
    if h > 23 or mi > 59:
        raise TimeInputError(f"time {text!r}: hour or minute out of range")
    if s == 60:
        raise TimeInputError(
            f"time {text!r} falls in a leap second, which POSIX time cannot represent; pass 23:59:59.999999999Z or the next second"
        )
    if s > 59:
        raise TimeInputError(f"time {text!r}: seconds out of range")
    frac = m.group("frac")
    frac_ns = int((frac[1:] + "000000000")[:9]) if frac else 0
    zone = m.group("zone")
    offset_s = 0
    if zone not in ("Z", "z", "UTC"):
        sign = 1 if zone[0] == "+" else -1
        digits = zone[1:].replace(":", "")
        zh, zm = int(digits[:2]), int(digits[2:4] or 0)
        if zh > 23 or zm > 59:
            raise TimeInputError(f"time {text!r}: zone offset {zone} out of range")
        offset_s = sign * (zh * 3600 + zm * 60)
    seconds = calendar.timegm((date.year, date.month, date.day, h, mi, s, 0, 0, 0)) - offset_s
    return seconds * NS_PER_S + frac_ns


def utc_ns_from_datetime(value: _dt.datetime) -> int:
    """Aware datetime -> ns since the POSIX epoch. Naive datetimes are refused."""
    if value.tzinfo is None or value.utcoffset() is None:
        raise TimeInputError(f"datetime {value!r} is naive; attach a zone, e.g. datetime(..., tzinfo=timezone.utc)")
    delta = value - _dt.datetime(1970, 1, 1, tzinfo=_dt.timezone.utc)
    return (delta.days * 86400 + delta.seconds) * NS_PER_S + delta.microseconds * 1000


def format_utc_ns(t_utc_ns: int) -> str:
    """ns since the POSIX epoch -> ISO 8601 UTC with nanoseconds and a Z."""
    t = int(t_utc_ns)
    sec, ns = divmod(t, NS_PER_S)
    d = _dt.datetime(1970, 1, 1, tzinfo=_dt.timezone.utc) + _dt.timedelta(seconds=sec)
    return d.strftime("%Y-%m-%dT%H:%M:%S") + f".{ns:09d}Z"


def as_utc_ns_array(t_utc_ns) -> np.ndarray:
    """Validate integer ns times (scalar or array) -> int64 array."""
    arr = np.asarray(t_utc_ns)
    if arr.dtype.kind not in "iu":
        raise TimeInputError(
            f"times must be integer nanoseconds since the POSIX epoch (UTC), got dtype {arr.dtype}; "
            "use starfusion.timeutil.parse_utc_ns('2018-07-10T18:21:13Z')"
        )
    return arr.astype(np.int64)


def astropy_time_from_utc_ns(t_utc_ns):
    """int ns (scalar or array) -> astropy Time in UTC, exact to the nanosecond.

    Goes through calendar fields rather than astropy's "unix" format, which
    spreads a leap second over the whole day (0.5 s off at noon of such a day).
    """
    import erfa
    from astropy.time import Time

    arr = as_utc_ns_array(t_utc_ns)
    days, ns_of_day = np.divmod(arr, 86400 * NS_PER_S)
    iy, im, iday, _ = erfa.jd2cal(2440587.5 + days.astype(np.float64), 0.0)
    sec_of_day, ns = np.divmod(ns_of_day, NS_PER_S)
    hour, rem = np.divmod(sec_of_day, 3600)
    minute, sec = np.divmod(rem, 60)
    seconds = sec.astype(np.float64) + ns.astype(np.float64) / NS_PER_S
    with warnings.catch_warnings():
        # "dubious year" = past ERFA's leap-second table; starfusion.iers warns
        # about and bounds that case (UT1-UTC unknown) where it matters.
        warnings.filterwarnings("ignore", category=erfa.ErfaWarning)
        jd1, jd2 = erfa.dtf2d("UTC", iy, im, iday, hour.astype(np.int32), minute.astype(np.int32), seconds)
    return Time(jd1, jd2, format="jd", scale="utc")
