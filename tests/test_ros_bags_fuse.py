"""Real-recorder shapes of one flight fuse to the same trajectory as the project's own file.

The bags are written with the third-party ``rosbags`` writer (tests/rosbag_fixtures.py): a REP 105
tree (FLU ``base_link``, IMU in a yawed ``imu_link``, the camera through a bracket) with
image_transport's compressed frames and recorder latency, as a plain ROS 2 recorder writes it; and a
split Humble bag with remapped topics read through ``--topic``.
"""

from __future__ import annotations

import numpy as np
import pytest

from starfusion.cli import main
from starfusion.flightlog import IssueKind, read_flight_log
from starfusion.flightlog.topic_map import parse_topic_overrides

from rosbag_fixtures import write_rosbags_bag

pytestmark = pytest.mark.slow  # renders a flight and smooths it three times (~3 min)


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    d = tmp_path_factory.mktemp("ros_bags_fuse")
    path = d / "flight.mcap"
    # a global shutter: CameraInfo has no field for the line time, so a plain ROS bag cannot carry it
    assert main(["simulate", "-o", str(path), "--profile", "small_drone", "--duration-s", "20", "--binning", "2",
                 "--seed", "43", "--workers", "2", "--readout-ms", "0"]) == 0
    out = d / "own.mcap"
    assert main(["smooth", str(path), "-o", str(out)]) == 0
    return d, path, read_flight_log(out)


@pytest.mark.parametrize("layout", ["rep105_compressed_latency", "split_humble_remapped"])
def test_a_real_recorders_bag_fuses_as_the_projects_file(flight, layout, capsys):
    d, path, own = flight
    src = read_flight_log(path)
    bag = d / layout
    if layout == "rep105_compressed_latency":
        write_rosbags_bag(src, bag, version=9, tree="base_link_flu", image_topic="/star_camera/image/compressed",
                          compressed=True, latency_ns=(2_000_000, 40_000_000), starfusion_extras=False)
        extra = []
    else:
        write_rosbags_bag(src, bag, version=5, parts=2, imu_topic="/vehicle/imu_raw", latency_ns=5_000_000)
        extra = ["--topic", "imu=/vehicle/imu_raw"]
    log = read_flight_log(bag, topics=parse_topic_overrides(extra[1:]))
    assert not log.data_lost and not log.issues_of(IssueKind.MISSING_TRANSFORM) and not log.issues_of(IssueKind.STAMP_MISMATCH)
    assert [str(i) for i in log.issues] == [str(i) for i in src.issues]  # nothing the project's file does not have
    np.testing.assert_allclose(log.imu_body.accel_body_m_s2, src.imu.accel_body_m_s2, atol=1e-12)
    np.testing.assert_allclose(log.require_mounting().body_R_cam, src.require_mounting().body_R_cam, atol=1e-12)
    assert main(["log-info", str(bag), *extra]) == 0
    capsys.readouterr()
    out = d / f"{layout}.mcap"
    assert main(["smooth", str(bag), "-o", str(out), *extra]) == 0
    got = read_flight_log(out)
    for est in ("online", "smoothed"):
        a, b = got.trajectories[est], own.trajectories[est]
        np.testing.assert_array_equal(a.t_ns, b.t_ns)
        # same frames, same stamps, IMU samples equal to 1e-15 relative: the same estimate to well under a millimetre
        np.testing.assert_allclose(np.radians(a.latitude_deg) * 6.4e6, np.radians(b.latitude_deg) * 6.4e6, atol=1e-3)
        np.testing.assert_allclose(np.radians(a.longitude_deg) * 6.4e6, np.radians(b.longitude_deg) * 6.4e6, atol=1e-3)
        np.testing.assert_allclose(a.altitude_m, b.altitude_m, atol=1e-3)
        # iSAM2's relinearisation thresholds see the 1e-15 differences: covariances agree to 1e-6 of their scale
        np.testing.assert_allclose(a.covariance_m2, b.covariance_m2, atol=1e-6 * float(np.max(b.covariance_m2)))
