"""Flight logs: MCAP round trips, ROS 2 compatibility, damaged and odd files (docs/flight_log.md)."""

from __future__ import annotations

import io
import math
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from starfusion.camera import CameraModel
from starfusion.errors import InputError
from starfusion.flightlog import (
    LOSS_KINDS,
    CameraInfo,
    FlightLogWriter,
    GnssStream,
    ImuStream,
    IssueKind,
    StaticTransform,
    TruthStream,
    read_flight_log,
    summarize,
)
from starfusion.flightlog import ros2_schemas as msgs
from starfusion.flightlog.types import R_from_quat_wxyz, quat_wxyz_from_R
from starfusion.timeutil import parse_utc_ns

T0 = parse_utc_ns("2026-03-01T02:00:00Z")
MS = 1_000_000
REPO = Path(__file__).resolve().parents[1]


def rot_z(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def unit_quats(rng, n):
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def make_streams(rng, seconds=2.0):
    """Seeded streams: 100 Hz IMU, 1 Hz 64x48 mono16 frames, 5 Hz GNSS, 10 Hz truth."""
    n_imu = int(100 * seconds)
    t_imu = T0 + np.arange(n_imu, dtype=np.int64) * 10 * MS + 123  # odd ns: exactness matters
    imu = ImuStream(t_imu, np.array([0.0, 0.0, -9.81]) + rng.normal(0, 0.02, (n_imu, 3)), rng.normal(0, 1e-3, (n_imu, 3)), "imu")
    n_g = int(5 * seconds)
    t_g = T0 + np.arange(n_g, dtype=np.int64) * 200 * MS + 7
    cov = np.array([np.diag(rng.uniform(1, 4, 3)) + 0.1 for _ in range(n_g)])
    gnss = GnssStream(t_g, 52.0 + rng.normal(0, 1e-5, n_g), 4.3 + rng.normal(0, 1e-5, n_g), 30 + rng.normal(0, 1, n_g), cov,
                      np.array([0, 1, 2, 0, -1] * (n_g // 5), np.int8)[:n_g], np.full(n_g, 3, np.uint8), "gps")
    n_t = int(10 * seconds)
    t_t = T0 + np.arange(n_t, dtype=np.int64) * 100 * MS + 11
    truth = TruthStream(t_t, rng.normal(0, 1, (n_t, 3)) + [3.9e6, 0.3e6, 5.0e6], rng.normal(0, 1, (n_t, 3)), unit_quats(rng, n_t),
                        rng.normal(0, 1e-3, (n_t, 3)), rng.normal(0, 1e-5, (n_t, 3)),
                        {"imu_grade": "tactical", "body_R_cam": rot_z(0.1).tolist(), "clock_offset_s": 0.002, "seed": 20260101})
    n_f = int(seconds)
    frames = [(T0 + k * 1000 * MS + 5 * MS, rng.integers(0, 65535, (48, 64)).astype(np.uint16)) for k in range(n_f)]
    info = CameraInfo(64, 48, [[120.5, 0.0, 31.25], [0.0, 121.0, 23.75], [0.0, 0.0, 1.0]], (0.01, -0.002, 1e-4, -2e-4, 3e-5))
    tfs = [StaticTransform.from_rotation("body", "star_camera", rot_z(30.0) @ np.diag([1.0, -1.0, -1.0]), (0.0, 0.05, 0.2)),
           StaticTransform("body", "imu", np.array([0.1, 0.0, -0.02]), np.array([1.0, 0.0, 0.0, 0.0]))]
    return dict(imu=imu, gnss=gnss, truth=truth, frames=frames, info=info, tfs=tfs)


def write_streams(target, s, **writer_kw):
    with FlightLogWriter(target, metadata={"scenario": "unit-test", "n": 3}, **writer_kw) as w:
        w.write_camera_info(T0, s["info"])
        w.write_static_transforms(T0, s["tfs"])
        w.write_truth_metadata(**s["truth"].metadata)
        events = [(int(t), 0, i) for i, t in enumerate(s["imu"].t_ns)]
        events += [(int(t), 1, i) for i, (t, _) in enumerate(s["frames"])]
        events += [(int(t), 2, i) for i, t in enumerate(s["gnss"].t_ns)]
        events += [(int(t), 3, i) for i, t in enumerate(s["truth"].t_ns)]
        imu, gnss, truth = s["imu"], s["gnss"], s["truth"]
        for t, kind, i in sorted(events):
            if kind == 0:
                w.write_imu(t, imu.accel_body_m_s2[i], imu.gyro_body_rad_s[i])
            elif kind == 1:
                w.write_frame(t, s["frames"][i][1], exposure_s=0.5)
            elif kind == 2:
                w.write_gnss(t, gnss.latitude_deg[i], gnss.longitude_deg[i], gnss.altitude_m[i], gnss.covariance_m2[i],
                             status=int(gnss.status[i]), covariance_type=int(gnss.covariance_type[i]))
            else:
                w.write_truth(t, truth.position_ecef_m[i], truth.velocity_ecef_m_s[i], truth.ecef_quat_wxyz_body[i],
                              truth.accel_bias_m_s2[i], truth.gyro_bias_rad_s[i])
        w.write_fix(T0 + 1005 * MS, 52.00012, 4.30034, math.nan, np.diag([900.0, 900.0, 1e8]))
        for k in range(3):
            w.write_trajectory_state(T0 + k * 500 * MS, 52.0 + k * 1e-5, 4.3, 30.0, np.eye(3) * (k + 1), estimator="online")
        w.write_trajectory_state(T0, 52.0, 4.3, 30.0, np.eye(3), estimator="smoothed")


@pytest.fixture(scope="module")
def streams():
    return make_streams(np.random.default_rng(20260101))


@pytest.fixture(scope="module")
def log_bytes(streams):
    buf = io.BytesIO()
    write_streams(buf, streams)
    return buf.getvalue()


# -- round trip ---------------------------------------------------------------------------


def test_round_trip_every_field(streams, log_bytes):
    log = read_flight_log(io.BytesIO(log_bytes))
    assert log.issues == []
    s = streams
    np.testing.assert_array_equal(log.imu.t_ns, s["imu"].t_ns)
    np.testing.assert_array_equal(log.imu.accel_body_m_s2, s["imu"].accel_body_m_s2)
    np.testing.assert_array_equal(log.imu.gyro_body_rad_s, s["imu"].gyro_body_rad_s)
    assert log.imu.frame_id == "imu"
    for name in ("t_ns", "latitude_deg", "longitude_deg", "altitude_m", "covariance_m2", "status", "covariance_type"):
        np.testing.assert_array_equal(getattr(log.gnss, name), getattr(s["gnss"], name), err_msg=name)
    assert log.gnss.latitude_kind == "geodetic"
    for name in ("t_ns", "position_ecef_m", "velocity_ecef_m_s", "ecef_quat_wxyz_body", "accel_bias_m_s2", "gyro_bias_rad_s"):
        np.testing.assert_array_equal(getattr(log.truth, name), getattr(s["truth"], name), err_msg=name)
    assert log.truth.metadata == s["truth"].metadata
    ci = log.camera_info
    np.testing.assert_array_equal(ci.K, s["info"].K)
    assert ci.D == s["info"].D and (ci.width_px, ci.height_px) == (64, 48) and ci.distortion_model == "plumb_bob"
    assert ci.frame_id == "star_camera"
    for want in s["tfs"]:
        got = log.transform(want.parent, want.child)
        np.testing.assert_array_equal(got.translation_m, want.translation_m)
        np.testing.assert_array_equal(got.parent_quat_wxyz_child, want.parent_quat_wxyz_child)
        assert got.t_ns == T0
    np.testing.assert_allclose(log.transform("body", "star_camera").parent_R_child, rot_z(30.0) @ np.diag([1.0, -1.0, -1.0]), atol=1e-15)
    np.testing.assert_array_equal(log.frame_times_ns, [t for t, _ in s["frames"]])
    frames = list(log.frames())
    for f, (t, img) in zip(frames, s["frames"]):
        assert f.t_ns == t and f.encoding == "mono16" and f.exposure_s == 0.5 and f.frame_id == "star_camera"
        np.testing.assert_array_equal(f.image, img)
    np.testing.assert_array_equal(log.frame(-1).image, s["frames"][-1][1])
    assert log.zenith_fixes.latitude_kind == "astronomical"
    assert log.zenith_fixes.latitude_deg.tolist() == [52.00012] and math.isnan(log.zenith_fixes.altitude_m[0])
    np.testing.assert_array_equal(log.zenith_fixes.covariance_m2[0], np.diag([900.0, 900.0, 1e8]))
    assert sorted(log.trajectories) == ["online", "smoothed"]
    np.testing.assert_array_equal(log.trajectories["online"].covariance_m2[2], np.eye(3) * 3)
    assert log.metadata["starfusion"]["scenario"] == "unit-test" and log.metadata["starfusion"]["n"] == "3"


def test_file_opens_with_plain_mcap_reader(streams, log_bytes):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    reader = make_reader(io.BytesIO(log_bytes), decoder_factories=[DecoderFactory()])
    assert reader.get_header().profile == "ros2"
    summary = reader.get_summary()
    channels = {(c.topic, c.metadata.get("estimator")): c for c in summary.channels.values()}
    types = {topic: summary.schemas[c.schema_id].name for (topic, _), c in channels.items()}
    assert types == {
        "/imu": "sensor_msgs/msg/Imu",
        "/star_camera/image": "sensor_msgs/msg/Image",
        "/star_camera/camera_info": "sensor_msgs/msg/CameraInfo",
        "/star_camera/exposure": "starfusion_msgs/msg/Exposure",
        "/tf_static": "tf2_msgs/msg/TFMessage",
        "/gps/fix": "sensor_msgs/msg/NavSatFix",
        "/truth/state": "starfusion_msgs/msg/NavState",
        "/starfusion/zenith_fix": "sensor_msgs/msg/NavSatFix",
        "/starfusion/trajectory": "sensor_msgs/msg/NavSatFix",
    }
    assert {("/starfusion/trajectory", "online"), ("/starfusion/trajectory", "smoothed")} <= set(channels)
    assert all(c.message_encoding == "cdr" and "offered_qos_profiles" in c.metadata for c in summary.channels.values())
    assert all(s.encoding == "ros2msg" for s in summary.schemas.values())
    imu_schema = summary.schemas[channels[("/imu", None)].schema_id].data.decode()
    assert "\n" + "=" * 80 + "\nMSG: std_msgs/Header\n" in imu_schema and "MSG: geometry_msgs/Vector3" in imu_schema
    n = 0
    truth_q = []
    for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False):
        n += 1
        header = decoded.header if hasattr(decoded, "header") else decoded.transforms[0].header
        assert message.log_time == message.publish_time == header.stamp.sec * 10**9 + header.stamp.nanosec  # = header stamp
        if channel.topic == "/truth/state":
            q = decoded.ecef_q_body  # named fields on the wire: x, y, z, w
            truth_q.append((q.w, q.x, q.y, q.z))
    assert n == sum(summary.statistics.channel_message_counts.values())
    np.testing.assert_array_equal(truth_q, streams["truth"].ecef_quat_wxyz_body)


def test_quaternion_convention_at_the_seam():
    """wxyz in starfusion, xyzw in the ROS message: a 90 deg turn about z has w = z = cos 45."""
    buf = io.BytesIO()
    q = quat_wxyz_from_R(rot_z(90.0))
    with FlightLogWriter(buf) as w:
        w.write_static_transforms(T0, [StaticTransform("body", "star_camera", np.zeros(3), q)])
        w.write_truth(T0, [1.0, 2.0, 3.0], [0.0, 0.0, 0.0], q, [0, 0, 0], [0, 0, 0])
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    for _, ch, _, m in make_reader(io.BytesIO(buf.getvalue()), decoder_factories=[DecoderFactory()]).iter_decoded_messages():
        rq = m.transforms[0].transform.rotation if ch.topic == "/tf_static" else m.ecef_q_body
        assert (rq.x, rq.y) == (0.0, 0.0)
        assert rq.z == pytest.approx(math.sqrt(0.5), abs=1e-15) and rq.w == pytest.approx(math.sqrt(0.5), abs=1e-15)
    log = read_flight_log(io.BytesIO(buf.getvalue()))
    np.testing.assert_allclose(log.transform("body", "star_camera").parent_R_child @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(log.truth.ecef_R_body[0], rot_z(90.0), atol=1e-15)


def test_quaternion_helpers_agree(rng):
    q = unit_quats(rng, 50)
    for qi in q:
        back = quat_wxyz_from_R(R_from_quat_wxyz(qi))
        np.testing.assert_allclose(back, qi if qi[0] >= 0 else -qi, atol=1e-12)
        R = R_from_quat_wxyz(qi)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)


@pytest.mark.parametrize("frame_format,dtype", [("raw", np.uint8), ("png", np.uint16), ("png", np.uint8)])
def test_frame_formats(rng, frame_format, dtype):
    imgs = [rng.integers(0, np.iinfo(dtype).max, (30, 41)).astype(dtype) for _ in range(3)]
    buf = io.BytesIO()
    with FlightLogWriter(buf, frame_format=frame_format) as w:
        for k, img in enumerate(imgs):
            w.write_frame(T0 + k * 10**9, img)
    log = read_flight_log(io.BytesIO(buf.getvalue()))
    enc = "png" if frame_format == "png" else "mono8"
    assert log.frame_encodings == (enc,) * 3 and np.isnan(log.frame_exposures_s).all()
    for f, img in zip(log.frames(), imgs):
        assert f.image.dtype == dtype
        np.testing.assert_array_equal(f.image, img)


def test_camera_info_to_camera_model(streams):
    model = streams["info"].to_camera_model()
    assert (model.fx_px, model.fy_px, model.cx_px, model.cy_px) == (120.5, 121.0, 31.25, 23.75)
    assert model.dist_coeffs == streams["info"].D
    again = CameraInfo.from_camera_model(CameraModel.from_focal(3096, 2080, 6666.7))
    assert again.to_camera_model().cx_px == (3096 - 1) / 2
    with pytest.raises(InputError, match="uncalibrated"):
        CameraInfo(10, 10, np.zeros((3, 3))).to_camera_model()
    with pytest.raises(InputError, match="not supported"):
        CameraInfo(10, 10, np.eye(3), (0.1, 0.0, 0.0, 0.0), distortion_model="equidistant").to_camera_model()


def test_path_source_and_rosbag_directory(tmp_path, streams):
    bag = tmp_path / "rosbag2_2026_03_01"
    bag.mkdir()
    write_streams(bag / "rosbag2_2026_03_01_0.mcap", streams)
    (bag / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
    log = read_flight_log(bag)  # a rosbag2 directory with one .mcap
    assert len(log.imu) == len(streams["imu"]) and log.source.endswith("_0.mcap")
    np.testing.assert_array_equal(next(log.frames(1)).image, streams["frames"][1][1])  # re-opens the file
    write_streams(bag / "rosbag2_2026_03_01_1.mcap", streams)
    with pytest.raises(InputError, match="2 .mcap files"):
        read_flight_log(bag)


def test_write_log_copies_everything(streams, log_bytes):
    log = read_flight_log(io.BytesIO(log_bytes))
    out = io.BytesIO()
    with FlightLogWriter(out) as w:
        w.write_log(log)
    again = read_flight_log(io.BytesIO(out.getvalue()))
    assert again.issues == []
    np.testing.assert_array_equal(again.imu.accel_body_m_s2, log.imu.accel_body_m_s2)
    np.testing.assert_array_equal(again.truth.ecef_quat_wxyz_body, log.truth.ecef_quat_wxyz_body)
    np.testing.assert_array_equal(again.gnss.covariance_m2, log.gnss.covariance_m2)
    assert again.truth.metadata == log.truth.metadata and again.metadata["starfusion"]["scenario"] == "unit-test"
    assert sorted(again.trajectories) == ["online", "smoothed"] and len(again.zenith_fixes) == 1
    for a, b in zip(again.frames(), log.frames()):
        np.testing.assert_array_equal(a.image, b.image)


def test_summarize_names_topics_and_issues(log_bytes):
    log = read_flight_log(io.BytesIO(log_bytes[: len(log_bytes) // 2]))
    text = summarize(log)
    assert "/imu" in text and "sensor_msgs/msg/Imu" in text and "100" in text
    assert "[truncated]" in text and "2026-03-01T02:00:00" in text


# -- writer input checks -------------------------------------------------------------------


def test_writer_refuses_bad_input():
    with FlightLogWriter(io.BytesIO()) as w:
        w.write_imu(T0, [0, 0, -9.8], [0, 0, 0])
        with pytest.raises(InputError, match="strictly increasing"):
            w.write_imu(T0, [0, 0, -9.8], [0, 0, 0])
        with pytest.raises(InputError, match="finite"):
            w.write_imu(T0 + 1, [0, math.nan, -9.8], [0, 0, 0])
        with pytest.raises(InputError, match="integer ns"):
            w.write_imu(float(T0 + 2), [0, 0, -9.8], [0, 0, 0])
        with pytest.raises(InputError, match="2038"):
            w.write_imu(parse_utc_ns("2040-01-01T00:00:00Z"), [0, 0, -9.8], [0, 0, 0])
        with pytest.raises(InputError, match="unit quaternion"):
            w.write_truth(T0, [1, 2, 3], [0, 0, 0], [1, 1, 0, 0], [0, 0, 0], [0, 0, 0])
        with pytest.raises(InputError, match="estimator"):
            w.write_trajectory_state(T0, 1.0, 2.0, 3.0, np.eye(3), estimator="best")
        with pytest.raises(InputError, match="uint8 or uint16"):
            w.write_frame(T0, np.zeros((4, 4), np.float32))
        with pytest.raises(InputError, match="starfusion.truth.where"):
            w.write_truth_metadata(where=Path("/tmp"))
        w.write_truth_metadata(grid=np.eye(2), nested={"a": (1, np.float64(2.5))}, flag=True, nothing=None)
    with pytest.raises(InputError, match="compression"):
        FlightLogWriter(io.BytesIO(), compression="bz2")


# -- files from other writers (rosbag2-style) ---------------------------------------------------


def foreign_file(messages, schema_texts=None):
    """An MCAP written with mcap_ros2's own writer, as other ROS 2 tools do: (topic, type, log_time, msg)."""
    from mcap_ros2.writer import Writer

    from mcap.records import Schema

    buf = io.BytesIO()
    w = Writer(buf)
    schemas = {}
    for topic, type_name, log_time, msg in messages:
        if type_name not in schemas:
            if schema_texts and type_name in schema_texts:
                # the file records this text; messages are encoded with the standard one (same layout)
                sid = w._writer.register_schema(type_name, "ros2msg", schema_texts[type_name].encode())
                schemas[type_name] = Schema(id=sid, name=type_name, encoding="ros2msg", data=msgs.full_text(type_name).encode())
            else:
                schemas[type_name] = w.register_msgdef(type_name, msgs.full_text(type_name))
        w.write_message(topic, schemas[type_name], msg, log_time=log_time, publish_time=log_time)
    w.finish()
    return buf.getvalue()


def stamp(t):
    return {"sec": t // 10**9, "nanosec": t % 10**9}


def imu_msg(t, accel=(0.0, 0.0, -9.81), gyro=(0.0, 0.0, 0.0)):
    return {"header": {"stamp": stamp(t), "frame_id": "imu_link"},
            "orientation": {"w": 1.0}, "orientation_covariance": [-1.0] + [0.0] * 8,
            "angular_velocity": dict(zip("xyz", map(float, gyro))), "angular_velocity_covariance": [0.0] * 9,
            "linear_acceleration": dict(zip("xyz", map(float, accel))), "linear_acceleration_covariance": [0.0] * 9}


def imu_file(stamps, accel=None, gyro=None, log_times=None):
    n = len(stamps)
    accel = np.tile([0.0, 0.0, -9.81], (n, 1)) if accel is None else accel
    gyro = np.zeros((n, 3)) if gyro is None else gyro
    log_times = stamps if log_times is None else log_times
    return foreign_file([("/imu", msgs.IMU, int(lt), imu_msg(int(t), a, g)) for t, lt, a, g in zip(stamps, log_times, accel, gyro)])


def test_rosbag2_style_file(rng):
    """Receive-time log_time, camera_info per frame, big-endian 16UC1 with row padding; png frames."""
    img = rng.integers(0, 65535, (6, 5)).astype(np.uint16)
    padded = np.zeros((6, 12), np.uint8)
    padded[:, :10] = img.astype(">u2").view(np.uint8).reshape(6, 10)
    png = __import__("cv2").imencode(".png", img)[1].tobytes()
    info = {"header": {"stamp": stamp(T0), "frame_id": "star_camera"}, "height": 6, "width": 5, "distortion_model": "plumb_bob",
            "d": [0.0] * 5, "k": [10.0, 0, 2.0, 0, 10.0, 2.5, 0, 0, 1.0], "r": [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], "p": [0.0] * 12}
    messages = []
    for k in range(4):
        t = T0 + k * 10**9
        messages.append(("/imu", msgs.IMU, t + 2 * MS, imu_msg(t)))
        messages.append(("/star_camera/camera_info", msgs.CAMERA_INFO, t + 3 * MS, info))
        messages.append(("/star_camera/image", msgs.IMAGE, t + 4 * MS,
                         {"header": {"stamp": stamp(t), "frame_id": "star_camera"}, "height": 6, "width": 5, "encoding": "16UC1",
                          "is_bigendian": 1, "step": 12, "data": padded.tobytes()}))
    messages.append(("/tf_static", msgs.TF_MESSAGE, T0, {"transforms": [
        {"header": {"stamp": stamp(T0), "frame_id": "body"}, "child_frame_id": "star_camera",
         "transform": {"translation": {}, "rotation": {"x": 0.0, "y": 0.0, "z": 0.7071, "w": 0.7071}}},
        {"header": {"stamp": stamp(T0), "frame_id": "body"}, "child_frame_id": "imu_link", "transform": {"rotation": {"w": 1.0}}}]}))
    log = read_flight_log(io.BytesIO(foreign_file(messages)))
    np.testing.assert_array_equal(log.imu.t_ns, T0 + np.arange(4) * 10**9)  # header stamps, not receive times
    assert not log.issues_of(IssueKind.STAMP_MISMATCH)  # receive delays of 2-4 ms
    assert log.recorder_latency_ms == {"/imu": (2.0, 2.0), "/star_camera/image": (4.0, 4.0)}
    renorm = log.issues_of(IssueKind.BAD_QUATERNION)
    assert len(renorm) == 1 and "renormalised" in renorm[0].message
    np.testing.assert_allclose(np.linalg.norm(log.transform("body", "star_camera").parent_quat_wxyz_child), 1.0, atol=1e-15)
    assert log.frame_encodings == ("mono16",) * 4
    for f in log.frames():
        np.testing.assert_array_equal(f.image, img)
    assert {i.kind for i in log.issues} == {IssueKind.BAD_QUATERNION}
    # image_transport's compressed format string, on the image topic
    pngs = [("/star_camera/image", msgs.COMPRESSED_IMAGE, T0 + k,
             {"header": {"stamp": stamp(T0 + k)}, "format": "mono16; png compressed ", "data": png}) for k in range(2)]
    log = read_flight_log(io.BytesIO(foreign_file(pngs)))
    assert log.frame_encodings == ("png", "png") and not log.issues_of(IssueKind.BAD_IMAGE, "/star_camera/image")
    np.testing.assert_array_equal(log.frame(1).image, img)


def test_unparseable_schema_text_falls_back_to_builtin():
    # a newer ROS distribution's NavSatFix with a default that the vendored parser rejects
    text = msgs.full_text(msgs.NAV_SAT_FIX).replace("uint8 position_covariance_type", "uint8 position_covariance_type = COVARIANCE_TYPE_UNKNOWN")
    fix = {"header": {"stamp": stamp(T0), "frame_id": "gps"}, "status": {"status": 0, "service": 1}, "latitude": 1.5,
           "longitude": 2.5, "altitude": 3.5, "position_covariance": [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], "position_covariance_type": 2}
    log = read_flight_log(io.BytesIO(foreign_file([("/gps/fix", msgs.NAV_SAT_FIX, T0, fix)], {msgs.NAV_SAT_FIX: text})))
    assert log.gnss.latitude_deg.tolist() == [1.5] and log.gnss.covariance_type.tolist() == [2]
    assert log.issues_of(IssueKind.SCHEMA_FALLBACK, "/gps/fix")


# -- hand-made broken files -------------------------------------------------------------------


def one_issue(log, kind, topic="/imu"):
    found = log.issues_of(kind, topic)
    assert len(found) == 1, [str(i) for i in log.issues]
    return found[0]


def test_missing_topics_give_issues_and_empty_streams():
    log = read_flight_log(io.BytesIO(imu_file(T0 + np.arange(5) * 10 * MS)))
    assert {i.topic for i in log.issues_of(IssueKind.MISSING_TOPIC)} == {"/star_camera/image", "/star_camera/camera_info", "/tf_static"}
    assert log.n_frames == 0 and len(log.gnss) == 0 and len(log.truth) == 0 and log.camera_info is None
    assert list(log.frames()) == [] and len(log.imu) == 5


def test_non_monotonic_stamps_are_sorted():
    t = T0 + np.array([0, 10, 20, 15, 30, 40]) * MS
    accel = np.tile([0.0, 0.0, -9.81], (6, 1)) + np.arange(6)[:, None] * 0.01
    log = read_flight_log(io.BytesIO(imu_file(t, accel)))
    issue = one_issue(log, IssueKind.NON_MONOTONIC)
    assert issue.index == 3 and issue.indices == (3,) and "sorted" in issue.message
    np.testing.assert_array_equal(log.imu.t_ns, np.sort(t))
    np.testing.assert_array_equal(log.imu.accel_body_m_s2[:, 0], [0.0, 0.01, 0.03, 0.02, 0.04, 0.05])  # values follow their stamps


def test_duplicate_stamps_keep_the_first():
    t = T0 + np.array([0, 10, 10, 20, 20, 30]) * MS
    accel = np.tile([0.0, 0.0, -9.81], (6, 1)) + np.arange(6)[:, None] * 0.01
    log = read_flight_log(io.BytesIO(imu_file(t, accel)))
    issue = one_issue(log, IssueKind.DUPLICATE_STAMP)
    assert issue.indices == (2, 4) and "dropped" in issue.message
    np.testing.assert_array_equal(log.imu.accel_body_m_s2[:, 0], [0.0, 0.01, 0.03, 0.05])


def test_nan_imu_samples_are_dropped_and_named():
    n = 20
    accel = np.tile([0.0, 0.0, -9.81], (n, 1))
    gyro = np.zeros((n, 3))
    accel[4, 1] = np.nan
    gyro[11, 2] = np.inf
    log = read_flight_log(io.BytesIO(imu_file(T0 + np.arange(n) * 10 * MS, accel, gyro)))
    issue = one_issue(log, IssueKind.NONFINITE)
    assert issue.indices == (4, 11) and issue.index == 4
    assert len(log.imu) == n - 2 and np.isfinite(log.imu.accel_body_m_s2).all()
    # the gap the drops leave is not a sampling gap
    assert not log.issues_of(IssueKind.GAP)


def test_deg_per_s_gyro_is_flagged_not_rescaled():
    n = 50
    gyro = np.zeros((n, 3))
    gyro[:, 2] = 90.0  # a 90 deg/s turn written as if it were rad/s
    log = read_flight_log(io.BytesIO(imu_file(T0 + np.arange(n) * 10 * MS, gyro=gyro)))
    issue = one_issue(log, IssueKind.UNITS_SUSPECT)
    assert "deg/s" in issue.message and issue.index == 0
    assert log.imu.gyro_body_rad_s[:, 2].tolist() == [90.0] * n


def test_accel_in_g_is_flagged():
    n = 50
    accel = np.tile([0.0, 0.0, 1.0], (n, 1))
    log = read_flight_log(io.BytesIO(imu_file(T0 + np.arange(n) * 10 * MS, accel)))
    assert "in g" in one_issue(log, IssueKind.UNITS_SUSPECT).message
    np.testing.assert_array_equal(log.imu.accel_body_m_s2, accel)


def test_stamp_log_time_mismatch_and_zero_stamps_and_boot_clock():
    t = T0 + np.arange(6) * 10 * MS
    # a recorder's receive delay (log_time after the stamp, within 2 s) is noted, not an issue
    log = read_flight_log(io.BytesIO(imu_file(t, log_times=t + np.array([0, 0, 5, 0, 0, 7]) * MS)))
    assert not log.issues_of(IssueKind.STAMP_MISMATCH) and log.recorder_latency_ms == {"/imu": (0.0, 7.0)}
    # log_time before the stamp, or seconds after it: the clocks disagree
    for off_ms in ([0, 0, -5, 0, 0, 7], [0, 0, 5, 0, 0, 2500]):
        log = read_flight_log(io.BytesIO(imu_file(t, log_times=t + np.array(off_ms) * MS)))
        issue = one_issue(log, IssueKind.STAMP_MISMATCH)
        assert issue.indices == (2, 5) and not log.recorder_latency_ms
    np.testing.assert_array_equal(log.imu.t_ns, t)
    stamps = t.copy()
    stamps[1] = 0
    log = read_flight_log(io.BytesIO(imu_file(stamps, log_times=t)))
    assert one_issue(log, IssueKind.STAMP_MISSING).indices == (1,)
    np.testing.assert_array_equal(log.imu.t_ns, t)
    boot = np.arange(1, 7) * 10 * MS + 3600 * 10**9
    assert "boot" in one_issue(read_flight_log(io.BytesIO(imu_file(boot))), IssueKind.TIME_BASE).message


def test_gnss_out_of_range_and_wrong_type():
    fixes = []
    for k, lat in enumerate([45.0, 95.0, math.nan, 46.0]):
        fixes.append(("/gps/fix", msgs.NAV_SAT_FIX, T0 + k, {"header": {"stamp": stamp(T0 + k)}, "latitude": lat, "longitude": 7.0,
                                                              "altitude": math.nan, "position_covariance": [0.0] * 9}))
    fixes.append(("/imu", msgs.NAV_SAT_FIX, T0, fixes[0][3]))  # a NavSatFix on the IMU topic
    log = read_flight_log(io.BytesIO(foreign_file(fixes)))
    assert log.gnss.latitude_deg.tolist() == [45.0, 46.0] and np.isnan(log.gnss.altitude_m).all()
    assert one_issue(log, IssueKind.OUT_OF_RANGE, "/gps/fix").indices == (1,)
    assert one_issue(log, IssueKind.NONFINITE, "/gps/fix").indices == (2,)
    assert "sensor_msgs/msg/NavSatFix" in one_issue(log, IssueKind.WRONG_TYPE).message
    assert "1 messages" in one_issue(log, IssueKind.LOST).message


@pytest.mark.parametrize(
    "content,match",
    [(b"", "empty"), (b"hello, world\n" * 10, "not an MCAP"), (b"\x89PNG\r\n\x1a\n" + bytes(64), "PNG"),
     (b"SQLite format 3\x00" + bytes(64), "ros2 bag convert"), (bytes(range(256)) * 4, "not an MCAP")],
)
def test_garbage_raises_input_error_naming_the_file(tmp_path, content, match):
    p = tmp_path / "flight.mcap"
    p.write_bytes(content)
    with pytest.raises(InputError, match=match) as err:
        read_flight_log(p)
    assert "flight.mcap" in str(err.value)


def test_missing_file_and_unseekable_stream(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        read_flight_log(tmp_path / "nope.mcap")
    r, w = os.pipe()
    os.close(w)
    with open(r, "rb", buffering=0) as pipe:
        with pytest.raises(InputError, match="seekable"):
            read_flight_log(pipe)


# -- truncation, corruption, interruption ------------------------------------------------------


def assert_consistent(log, s):
    """What was read equals what was written, sample for sample; anything missing is reported."""
    lost = [i for i in log.issues if i.kind in LOSS_KINDS]
    pairs = [
        (log.imu.t_ns, s["imu"].t_ns, [(log.imu.accel_body_m_s2, s["imu"].accel_body_m_s2), (log.imu.gyro_body_rad_s, s["imu"].gyro_body_rad_s)]),
        (log.gnss.t_ns, s["gnss"].t_ns, [(log.gnss.latitude_deg, s["gnss"].latitude_deg), (log.gnss.covariance_m2, s["gnss"].covariance_m2)]),
        (log.truth.t_ns, s["truth"].t_ns, [(log.truth.ecef_quat_wxyz_body, s["truth"].ecef_quat_wxyz_body),
                                           (log.truth.position_ecef_m, s["truth"].position_ecef_m)]),
        (log.frame_times_ns, np.array([t for t, _ in s["frames"]]), []),
    ]
    complete = True
    for got_t, want_t, fields in pairs:
        pos = np.searchsorted(want_t, got_t)
        assert np.all(pos < len(want_t)) and np.array_equal(want_t[np.minimum(pos, len(want_t) - 1)], got_t), "a stamp nobody wrote"
        for got, want in fields:
            np.testing.assert_array_equal(got, want[pos])
        complete &= len(got_t) == len(want_t)
    frame_by_t = dict(s["frames"])
    try:
        for f in log.frames():
            np.testing.assert_array_equal(f.image, frame_by_t[f.t_ns])
    except InputError:
        pass  # reported, not silent
    if log.camera_info is not None:
        np.testing.assert_array_equal(log.camera_info.K, s["info"].K)
    else:
        complete = False
    # metadata is either intact or missing (and then reported), never altered
    if log.truth.metadata:
        assert log.truth.metadata == s["truth"].metadata
    run = log.metadata.get("starfusion")
    if run is not None:
        assert run["scenario"] == "unit-test" and run["n"] == "3"
    complete &= log.truth.metadata == s["truth"].metadata and run is not None
    assert set(log.metadata) <= {"starfusion", "starfusion.truth"}, log.metadata
    if not complete:
        assert lost, "data went missing without a loss issue: " + "; ".join(map(str, log.issues))
    return complete


def test_truncated_copies_yield_the_prefix(streams, log_bytes):
    rng = np.random.default_rng(7)
    cuts = sorted(set(rng.integers(9, len(log_bytes), 12).tolist()) | {len(log_bytes) - 1, len(log_bytes) - 37})
    prev = -1
    for n in cuts:
        log = read_flight_log(io.BytesIO(log_bytes[:n]))
        complete = assert_consistent(log, streams)
        if complete:  # cut after the data section: only the summary and footer are gone, nothing is lost
            assert log.issues_of(IssueKind.DAMAGED, "") and not log.data_lost, (n, log.issues)
        else:
            assert log.issues_of(IssueKind.TRUNCATED, "") and log.data_lost, (n, log.issues)
        # a prefix: everything up to the last IMU sample read is there
        k = len(log.imu)
        np.testing.assert_array_equal(log.imu.t_ns, streams["imu"].t_ns[:k])
        assert k >= prev
        prev = k
    assert prev == len(streams["imu"])


def test_fuzzed_files_never_crash_and_never_drop_silently(streams, log_bytes):
    rng = np.random.default_rng(20260101)
    outcomes = {"complete": 0, "partial": 0, "InputError": 0}
    for case in range(50):
        data = bytearray(log_bytes)
        if rng.random() < 0.3:
            data = data[: rng.integers(8, len(data))]
        for _ in range(rng.integers(1, 4)):
            p = int(rng.integers(0, len(data)))
            data[p] ^= 1 << int(rng.integers(0, 8))
        try:
            log = read_flight_log(io.BytesIO(bytes(data)))
        except InputError:
            outcomes["InputError"] += 1
            continue
        outcomes["complete" if assert_consistent(log, streams) else "partial"] += 1
        summarize(log)
    assert outcomes["complete"] > 5 and outcomes["partial"] > 5, outcomes


def chunk_offsets(data: bytes) -> list[int]:
    from mcap.reader import make_reader

    return sorted(ci.chunk_start_offset for ci in make_reader(io.BytesIO(data)).get_summary().chunk_indexes)


def test_damaged_chunk_header_in_the_middle_is_skipped(streams, log_bytes):
    offsets = chunk_offsets(log_bytes)
    data = bytearray(log_bytes)
    bad = offsets[len(offsets) // 2]
    data[bad + 1 : bad + 9] = b"\xff" * 8  # the record length: framing is lost from here
    log = read_flight_log(io.BytesIO(bytes(data)))
    assert any("resumed at the chunk" in i.message for i in log.issues_of(IssueKind.CORRUPT, ""))
    assert log.issues_of(IssueKind.LOST)  # the summary's counts say how many
    assert not assert_consistent(log, streams)
    assert log.imu.t_ns[-1] == streams["imu"].t_ns[-1]  # data after the damage is read
    # without a summary (a truncated file damaged inside) the next chunk is found by searching
    log = read_flight_log(io.BytesIO(bytes(data[:-200])))
    assert log.issues_of(IssueKind.DAMAGED, "")  # the cut took only the summary and footer
    assert any("resumed at the chunk" in i.message for i in log.issues_of(IssueKind.CORRUPT, ""))
    assert not assert_consistent(log, streams)
    assert log.imu.t_ns[-1] == streams["imu"].t_ns[-1]


def test_damaged_chunk_contents_are_reported(streams, log_bytes):
    offsets = chunk_offsets(log_bytes)
    data = bytearray(log_bytes)
    bad = offsets[len(offsets) // 2]
    data[bad + 60] ^= 0x5A  # inside the compressed records
    log = read_flight_log(io.BytesIO(bytes(data)))
    assert any(f"chunk at byte {bad}" in i.message for i in log.issues_of(IssueKind.CORRUPT, ""))
    assert not assert_consistent(log, streams)


WRITER_SCRIPT = textwrap.dedent(
    """
    import sys, numpy as np
    from starfusion.flightlog import FlightLogWriter, CameraInfo
    t0 = int(sys.argv[2])
    rng = np.random.default_rng(3)
    w = FlightLogWriter(sys.argv[1], max_chunk_duration_s=1000.0)
    w.write_camera_info(t0, CameraInfo(64, 48, [[100, 0, 31.5], [0, 100, 23.5], [0, 0, 1]]))
    k = 0
    while True:
        t = t0 + k * 10_000_000
        w.write_imu(t, [0.0, 0.0, -9.81], [0.0, 0.0, k * 1e-6])
        if k % 100 == 0:
            w.write_frame(t, rng.integers(0, 60000, (48, 64)).astype(np.uint16), exposure_s=0.5)
        if k % 50 == 49:
            w.flush()
            print(t, flush=True)
        k += 1
    """
)


def test_killed_writer_leaves_a_readable_prefix(tmp_path):
    path = tmp_path / "killed.mcap"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen([sys.executable, "-c", WRITER_SCRIPT, str(path), str(T0)], stdout=subprocess.PIPE, env=env, text=True)
    flushed = []
    try:
        while len(flushed) < 8:
            line = proc.stdout.readline()
            assert line, "writer died early"
            flushed.append(int(line))
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    log = read_flight_log(path)
    assert log.issues_of(IssueKind.TRUNCATED, "")
    assert log.imu.t_ns[-1] >= flushed[-1]  # everything flushed before the kill is there
    want = T0 + np.arange(len(log.imu)) * 10_000_000
    np.testing.assert_array_equal(log.imu.t_ns, want)  # and it is a prefix
    np.testing.assert_array_equal(log.imu.gyro_body_rad_s[:, 2], np.arange(len(log.imu)) * 1e-6)
    assert log.n_frames >= 4 and all(f.image.shape == (48, 64) for f in log.frames())
    assert log.camera_info is not None
