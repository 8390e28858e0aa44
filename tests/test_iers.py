import numpy as np
import pytest

from starfusion import iers
from starfusion.errors import EarthOrientationWarning
from starfusion.reduction import _utc_jd
from starfusion.timeutil import parse_utc_ns


def _eo(text, **kw):
    return iers.earth_orientation(*_utc_jd(parse_utc_ns(text)), **kw)


def test_final_values_in_range():
    eo = _eo("2018-07-10T18:21:13Z")
    assert str(eo.source) == "final"
    # IERS Bulletin B: UT1-UTC on 2018-07-10 was about +0.072 s
    assert 0.06 < float(eo.dut1_s) < 0.08
    assert float(eo.dut1_sigma_s) < 1e-3
    # polar motion is a few tenths of an arcsecond
    assert 0.0 < np.hypot(eo.xp_rad, eo.yp_rad) / iers.ARCSEC_TO_RAD < 0.7


def test_leap_second_jump_not_interpolated():
    before = _eo("2016-12-31T23:00:00Z")
    after = _eo("2017-01-01T01:00:00Z")
    assert float(before.dut1_s) < -0.3 and float(after.dut1_s) > 0.5


def test_outside_table_warns_and_widens():
    with pytest.warns(EarthOrientationWarning, match="outside the bundled IERS table"):
        eo = _eo("2031-01-01T00:00:00Z")
    assert str(eo.source) == "unknown"
    assert float(eo.dut1_s) == 0.0
    assert float(eo.dut1_sigma_s) == pytest.approx(0.9 / np.sqrt(3.0))
    with pytest.warns(EarthOrientationWarning):
        assert str(_eo("1960-01-01T00:00:00Z").source) == "unknown"
