import numpy as np
import pytest

from starfusion.timeutil import parse_utc_ns

T_2000_NS = parse_utc_ns("2000-01-01T00:00:00Z")
T_2030_NS = parse_utc_ns("2030-01-01T00:00:00Z")
T_TABLE_END_NS = parse_utc_ns("2027-06-01T00:00:00Z")  # safely inside the bundled IERS table


@pytest.fixture
def rng():
    return np.random.default_rng(20260101)


def random_sites(rng, n, t_lo_ns=T_2000_NS, t_hi_ns=T_TABLE_END_NS):
    """Sites uniform on the sphere and instants uniform in [t_lo, t_hi)."""
    lat = np.degrees(np.arcsin(rng.uniform(-1.0, 1.0, n)))
    lon = rng.uniform(-180.0, 180.0, n)
    t = rng.integers(t_lo_ns, t_hi_ns, n)
    return lat, lon, t
