import datetime as dt

import numpy as np
import pytest

from starfusion.errors import TimeInputError
from starfusion.timeutil import (
    astropy_time_from_utc_ns,
    format_utc_ns,
    parse_utc_ns,
    utc_ns_from_datetime,
)


def test_parse_zones_agree():
    z = parse_utc_ns("2018-07-10T18:21:13Z")
    assert z == 1531246873 * 10**9
    assert parse_utc_ns("2018-07-10T20:21:13+02:00") == z
    assert parse_utc_ns("2018-07-10T13:21:13-0500") == z
    assert parse_utc_ns("2018-07-10 18:21:13 UTC") == z


def test_fraction_kept_to_the_nanosecond():
    t = parse_utc_ns("2018-07-10T18:21:13.123456789Z")
    assert t % 10**9 == 123456789
    assert format_utc_ns(t) == "2018-07-10T18:21:13.123456789Z"


@pytest.mark.parametrize("text", ["2018-07-10T18:21:13", "2018-07-10 18:21"])
def test_naive_time_refused_with_how_to(text):
    with pytest.raises(TimeInputError, match="no time zone.*2018-07-10T18:21:13Z"):
        parse_utc_ns(text)


@pytest.mark.parametrize("text", ["yesterday", "2018-13-10T18:21:13Z", "2018-07-10T25:00:00Z", "2016-12-31T23:59:60Z"])
def test_malformed_times_refused(text):
    with pytest.raises(TimeInputError):
        parse_utc_ns(text)


def test_naive_datetime_refused():
    with pytest.raises(TimeInputError, match="naive"):
        utc_ns_from_datetime(dt.datetime(2018, 7, 10, 18, 21, 13))
    aware = dt.datetime(2018, 7, 10, 18, 21, 13, 500000, tzinfo=dt.timezone.utc)
    assert utc_ns_from_datetime(aware) == parse_utc_ns("2018-07-10T18:21:13.5Z")


def test_float_times_refused():
    with pytest.raises(TimeInputError, match="integer nanoseconds"):
        astropy_time_from_utc_ns(1.5e18)


def test_astropy_time_exact_on_a_leap_second_day():
    # astropy's "unix" format smears the leap second over the day; ours must not.
    t = astropy_time_from_utc_ns(parse_utc_ns("2016-12-31T21:11:22.25Z"))
    assert t.utc.isot == "2016-12-31T21:11:22.250"
    t = astropy_time_from_utc_ns(np.array([parse_utc_ns("2017-01-01T00:00:00Z")] * 2))
    assert list(t.utc.isot) == ["2017-01-01T00:00:00.000"] * 2
    # elapsed SI seconds across the leap second: 2 s of labels are 3 s of TAI
    a = astropy_time_from_utc_ns(parse_utc_ns("2016-12-31T23:59:59Z"))
    b = astropy_time_from_utc_ns(parse_utc_ns("2017-01-01T00:00:01Z"))
    assert abs((b.tai - a.tai).sec - 3.0) < 1e-6
