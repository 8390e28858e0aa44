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


# -- shared simulated flights (session-wide: each is simulated once per test run) -----------------------------

NS = 1_000_000_000
FLIGHT_DURATION_S = 240.0


def modelled_flight(path, seed: int, imu_grade: str = "tactical", duration_s: float = FLIGHT_DURATION_S, **kw):
    """A fixed-wing flight with modelled frames every second: (log, stamps, observations).

    Frames are modelled from the truth (starfusion.fusion.plate_model) so that a flight of a
    few minutes runs in seconds; tests/test_fusion_cli.py runs the rendered-frame path.
    """
    from starfusion.flightlog import read_flight_log
    from starfusion.fusion.plate_model import modelled_observations
    from starfusion.sim.simulate import SimulationConfig, simulate_flight

    simulate_flight(SimulationConfig(profile="fixed_wing", duration_s=duration_s, frame_rate_hz=0, imu_grade=imu_grade,
                                     truth_rate_hz=50, seed=seed, **kw), path, progress=None)
    log = read_flight_log(path)
    rng = np.random.default_rng(seed)
    t0 = int(log.imu.t_ns[0])
    t_true = np.arange(t0 + NS // 2, int(log.imu.t_ns[-1]) - NS // 2, NS, dtype=np.int64)
    return log, t_true, modelled_observations(log, t_true, rng)


@pytest.fixture(scope="session")
def fusion_flight(tmp_path_factory):
    """4 minutes of tactical-grade fixed-wing flight (seed 31): (log, stamps, observations)."""
    return modelled_flight(tmp_path_factory.mktemp("fusion") / "flight.mcap", 31)


@pytest.fixture(scope="session")
def fusion_clean(fusion_flight):
    """The default configuration's result on ``fusion_flight`` (online and smoothed)."""
    import warnings

    from starfusion.fusion import FusionConfig, run_fusion
    from starfusion.fusion.flightlog_fusion import baro_heights
    from starfusion.sim.imu import NOMINAL_BODY_R_CAM

    log, t, obs = fusion_flight
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return run_fusion(log.imu, t, lambda i, up: obs[i], NOMINAL_BODY_R_CAM, FusionConfig(), baro=baro_heights(log))
