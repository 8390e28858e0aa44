"""Outputs a ROS user can use: nav_msgs/Odometry in a map frame, NavSatFix status, rosbag2 folders (docs/flight_log.md)."""

from __future__ import annotations

import types

import numpy as np
import pytest
import yaml

from starfusion import earth
from starfusion.cli import main
from starfusion.flightlog import CameraInfo, FlightLogWriter, StaticTransform, read_flight_log
from starfusion.flightlog.rosbag2_out import BagTopic, bag_metadata, metadata_yaml
from starfusion.flightlog.types import FRD_R_FLU, BodyMounting
from starfusion.flightlog.writer import ODOMETRY_TOPIC, UNKNOWN_VARIANCE, MapFrame
from starfusion.fusion.flightlog_fusion import write_fusion_output
from starfusion.fusion.types import FusionResult, Trajectory
from starfusion.strapdown import matrix_from_quat_wxyz, so3_exp, so3_log
from starfusion.timeutil import parse_utc_ns

T0 = parse_utc_ns("2026-03-01T02:00:00Z")
NS = 1_000_000_000
START = (47.3, 8.5, 3000.0)  # lat, lon, ellipsoidal height of the first state


def trajectory(estimator: str, n: int = 30, seed: int = 5) -> Trajectory:
    """A 100 m/s flight heading north-east over ~3 km, level-ish attitudes, random covariances."""
    rng = np.random.default_rng(seed)
    lat0, lon0, h0 = START
    E = earth.ecef_R_enu(lat0, lon0)
    v_enu = np.array([70.0, 70.0, 1.0])
    p0 = earth.ecef_from_geodetic(lat0, lon0, h0)
    t = T0 + np.arange(n, dtype=np.int64) * NS
    p = p0 + (np.arange(n)[:, None] * v_enu) @ E.T + rng.normal(0, 0.3, (n, 3))
    v = np.tile(E @ v_enu, (n, 1))
    ned_R_body = np.array([so3_exp(rng.normal(0, 0.1, 3)) @ so3_exp([0, 0, np.radians(45.0)]) for _ in range(n)])
    enu_R_ned = np.array([[0.0, 1, 0], [1, 0, 0], [0, 0, -1]])
    R = np.array([E @ enu_R_ned @ r for r in ned_R_body])
    A = rng.normal(0, 3, (n, 3, 3))
    cov = A @ np.transpose(A, (0, 2, 1)) + np.eye(3)
    z = np.zeros((n, 3))
    return Trajectory(estimator, t, p, v, R, z, z, cov, np.ones(n, bool))


def result() -> FusionResult:
    return FusionResult(online=trajectory("online"), smoothed=trajectory("smoothed", seed=6),
                        mount_misalignment_rad=np.zeros(3), baro_offset_m=0.0, warnings=())


def read_ros(path):
    """Every message of an MCAP file or rosbag2 folder through rosbags (the stand-in for ros2 bag)."""
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    out: dict[str, list] = {}
    with Reader(path) as reader:
        topics = {c.topic: c.msgtype for c in reader.connections}
        counts: dict[str, int] = {}
        for c in reader.connections:
            counts[c.topic] = counts.get(c.topic, 0) + c.msgcount
        std = [c for c in reader.connections if c.msgtype in store.types]
        for conn, t, raw in reader.messages(connections=std):
            out.setdefault(conn.topic, []).append((t, store.deserialize_cdr(raw, conn.msgtype)))
    return topics, counts, out


def mcap_channels(path):
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        s = make_reader(f).get_summary()
    return {c.topic + ("#" + c.metadata.get("estimator", "") if "estimator" in c.metadata else ""): dict(c.metadata)
            for c in s.channels.values()}


def quat_R(q) -> np.ndarray:
    return matrix_from_quat_wxyz([q.w, q.x, q.y, q.z])


# -- nav_msgs/Odometry ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("axes", ["frd", "flu"])
def test_odometry_pose_and_twist_in_the_map_frame(tmp_path, axes):
    res = result()
    body, F = ("body", np.eye(3)) if axes == "frd" else ("base_link", FRD_R_FLU)
    path = tmp_path / "fused.mcap"
    write_fusion_output(path, res, body_frame=body, frame_R_body=F)
    topics, counts, msgs = read_ros(path)
    assert topics[f"{ODOMETRY_TOPIC}/online"] == topics[f"{ODOMETRY_TOPIC}/smoothed"] == "nav_msgs/msg/Odometry"
    assert counts[f"{ODOMETRY_TOPIC}/online"] == counts[f"{ODOMETRY_TOPIC}/smoothed"] == 30
    assert counts["/starfusion/trajectory"] == 60 and counts["/tf_static"] == 1

    # earth -> map: the first state, ENU axes there (REP 105)
    (_, tf), = msgs["/tf_static"]
    (st,) = tf.transforms
    assert (st.header.frame_id, st.child_frame_id) == ("earth", "map")
    origin = np.array([st.transform.translation.x, st.transform.translation.y, st.transform.translation.z])
    np.testing.assert_allclose(origin, res.online.position_ecef_m[0], atol=1e-6)
    lat, lon, _ = earth.geodetic_from_ecef(res.online.position_ecef_m[0])
    ecef_R_map = earth.ecef_R_enu(float(lat), float(lon))
    np.testing.assert_allclose(quat_R(st.transform.rotation), ecef_R_map, atol=1e-12)
    meta = mcap_channels(path)[f"{ODOMETRY_TOPIC}/online#online"]
    assert meta["map_frame"] == "map" and meta["child_frame_id"] == body and meta["map_axes"] == "enu"
    np.testing.assert_allclose([float(x) for x in meta["map_origin_ecef_m"].split(",")], origin, rtol=0, atol=1e-9)

    log = read_flight_log(path)
    for name in ("online", "smoothed"):
        traj, fix = getattr(res, name), log.trajectories[name]
        odo = [m for _, m in msgs[f"{ODOMETRY_TOPIC}/{name}"]]
        assert all(m.header.frame_id == "map" and m.child_frame_id == body for m in odo)
        np.testing.assert_array_equal([m.header.stamp.sec * NS + m.header.stamp.nanosec for m in odo], traj.t_ns)
        # position: the NavSatFix trajectory's point in map (ENU at the origin) coordinates, to a millimetre
        pos = np.array([[m.pose.pose.position.x, m.pose.pose.position.y, m.pose.pose.position.z] for m in odo])
        p_fix = earth.ecef_from_geodetic(fix.latitude_deg, fix.longitude_deg, fix.altitude_m)
        np.testing.assert_allclose(pos, (p_fix - origin) @ ecef_R_map, atol=1e-3)
        for i, m in enumerate(odo):
            R = quat_R(m.pose.pose.orientation)
            np.testing.assert_allclose(R, ecef_R_map.T @ traj.ecef_R_body[i] @ F.T, atol=1e-9)
            C = np.asarray(m.pose.covariance).reshape(6, 6)
            np.testing.assert_allclose(C[:3, :3], ecef_R_map.T @ traj.cov_position_ecef_m2[i] @ ecef_R_map, rtol=1e-9, atol=1e-9)
            np.testing.assert_array_equal(np.diag(C)[3:], UNKNOWN_VARIANCE)
            assert not C[:3, 3:].any() and not C[3:, :3].any()
            v = np.array([m.twist.twist.linear.x, m.twist.twist.linear.y, m.twist.twist.linear.z])
            np.testing.assert_allclose(v, F @ traj.ecef_R_body[i].T @ traj.velocity_ecef_m_s[i], atol=1e-9)
            np.testing.assert_array_equal(np.diag(np.asarray(m.twist.covariance).reshape(6, 6)), UNKNOWN_VARIANCE)
    if axes == "flu":  # FLU base_link: x forward, y left, z up; the vehicle flies about level, so z is up in the map
        z_up = [quat_R(m.pose.pose.orientation)[2, 2] for _, m in msgs[f"{ODOMETRY_TOPIC}/online"]]
        assert min(z_up) > 0.9
        v = msgs[f"{ODOMETRY_TOPIC}/online"][0][1].twist.twist.linear
        assert v.x > 90 and abs(v.y) < 25  # forward along the heading


def test_odometry_orientation_frd_against_flu_differs_by_frame_R_body(tmp_path):
    res = result()
    a, b = tmp_path / "frd.mcap", tmp_path / "flu.mcap"
    write_fusion_output(a, res, estimators=("online",))
    write_fusion_output(b, res, estimators=("online",), source_log=types.SimpleNamespace(
        mounting=BodyMounting("base_link", "flu", FRD_R_FLU, FRD_R_FLU), issues=[], data_lost=False))
    qa = [quat_R(m.pose.pose.orientation) for _, m in read_ros(a)[2][f"{ODOMETRY_TOPIC}/online"]]
    mb = [m for _, m in read_ros(b)[2][f"{ODOMETRY_TOPIC}/online"]]
    assert all(m.child_frame_id == "base_link" for m in mb)
    for Ra, m in zip(qa, mb):  # map_R_flu = map_R_frd @ frd_R_flu
        np.testing.assert_allclose(quat_R(m.pose.pose.orientation), Ra @ FRD_R_FLU, atol=1e-9)
    assert read_flight_log(b).trajectories["online"].frame_id == "base_link"


def test_online_states_streamed_by_the_estimator_carry_attitude_and_velocity(tmp_path):
    """run_fusion's on_state feeds FusionOutput: 30 s of modelled flight, the Odometry against the truth."""
    import warnings

    from conftest import modelled_flight
    from starfusion.fusion import FusionConfig, run_fusion
    from starfusion.fusion.flightlog_fusion import FusionOutput, baro_heights
    from starfusion.sim.imu import NOMINAL_BODY_R_CAM

    log, t, obs = modelled_flight(tmp_path / "flight.mcap", 31, duration_s=30.0)
    path = tmp_path / "fused.mcap"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with FusionOutput(path, estimators=("online",)) as out:
            res = run_fusion(log.imu, t, lambda i, up: obs[i], NOMINAL_BODY_R_CAM, FusionConfig(), baro=baro_heights(log),
                             smooth=False, on_state=out.online_state)
            out.finish(res)
    odo = [m for _, m in read_ros(path)[2][f"{ODOMETRY_TOPIC}/online"]]
    assert len(odo) == len(res.online) >= 25
    ecef_R_map = MapFrame.at("map", res.online.position_ecef_m[0]).ecef_R_map
    truth = log.truth
    for m, t_ns, R, v in zip(odo, res.online.t_ns, res.online.ecef_R_body, res.online.velocity_ecef_m_s):
        R_map = quat_R(m.pose.pose.orientation)
        np.testing.assert_allclose(R_map, ecef_R_map.T @ R, atol=1e-9)
        j = int(np.argmin(np.abs(truth.t_ns - t_ns)))
        R_true = ecef_R_map.T @ matrix_from_quat_wxyz(truth.ecef_quat_wxyz_body[j])
        angle = np.degrees(np.arccos(np.clip((np.trace(R_true.T @ R_map) - 1) / 2, -1, 1)))
        assert angle < 0.5, angle  # the star camera holds the attitude to arcseconds; heading included
        # the attitude block is the estimator's marginal: the error, about the map axes, is inside it
        cov = np.asarray(m.pose.covariance).reshape(6, 6)
        err = so3_log(R_map @ R_true.T)
        assert np.all(np.linalg.eigvalsh(cov) > 0) and err @ np.linalg.solve(cov[3:, 3:], err) < 30.0  # chi2(3) 1e-6
        # the estimate's velocity in the body frame (from an unknown start it is far from the truth's in 30 s:
        # hence its unknown covariance)
        np.testing.assert_allclose([m.twist.twist.linear.x, m.twist.twist.linear.y, m.twist.twist.linear.z], R.T @ v,
                                   atol=1e-9)


def test_map_origin_and_frame_name_given(tmp_path):
    res = result()
    path = tmp_path / "fused.mcap"
    write_fusion_output(path, res, map_frame="odom_enu", map_origin=START)
    _, _, msgs = read_ros(path)
    st = msgs["/tf_static"][0][1].transforms[0]
    assert st.child_frame_id == "odom_enu"
    origin = earth.ecef_from_geodetic(*START)
    assert np.hypot(st.transform.translation.x - origin[0], st.transform.translation.y - origin[1]) < 1e-6
    first = msgs[f"{ODOMETRY_TOPIC}/online"][0][1]
    E = earth.ecef_R_enu(*START[:2])
    np.testing.assert_allclose([first.pose.pose.position.x, first.pose.pose.position.y, first.pose.pose.position.z],
                               E.T @ (res.online.position_ecef_m[0] - origin), atol=1e-6)
    assert first.header.frame_id == "odom_enu"


def test_map_frame_is_a_tangent_plane():
    m = MapFrame("map", 0.0, 0.0, 0.0)
    far = earth.ecef_from_geodetic(0.0, np.degrees(100e3 / earth.WGS84_A_M), 0.0)  # 100 km east on the equator
    e, n, u = m.position_m(far)
    assert 99.9e3 < e < 100e3 and abs(n) < 1e-6 and -790 < u < -780  # the ellipsoid falls away below the plane
    with pytest.raises(Exception, match="frame name"):
        MapFrame("earth", 0.0, 0.0, 0.0)


def test_navsatfix_status_and_service(tmp_path):
    path = tmp_path / "fused.mcap"
    write_fusion_output(path, result())
    _, _, msgs = read_ros(path)
    assert {(m.status.status, m.status.service) for _, m in msgs["/starfusion/trajectory"]} == {(0, 0)}


# -- --format ros2 through the commands ---------------------------------------------------------------------


def small_log(path, axes: str = "frd"):
    """A few IMU samples and the mounting (no frames): enough for the commands to read before fusing."""
    body = "body" if axes == "frd" else "base_link"
    g = -9.81 if axes == "frd" else 9.81  # at rest the specific force is up: -z FRD, +z FLU
    with FlightLogWriter(path) as w:
        w.write_camera_info(T0, CameraInfo(64, 48, np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])))
        w.write_static_transforms(T0, [StaticTransform.from_rotation(body, "imu", np.eye(3)),
                                       StaticTransform.from_rotation(body, "star_camera", np.eye(3))])
        for i in range(50):
            w.write_imu(T0 + i * 10_000_000, [0.0, 0.0, g], [0.0, 0.0, 0.0])
    return path


@pytest.fixture
def fake_fusion(monkeypatch):
    """fuse_flight_log replaced by the synthetic result, its online states streamed as the estimator would."""
    calls = {}

    def fuse(log, cfg, *, smooth, on_state=None, interrupt_after=None, **kw):
        res = result()
        calls["log"] = log
        on = res.online
        for i in range(len(on)):
            if calls.get("interrupt_after") == i:
                raise KeyboardInterrupt
            if "during" in calls:
                calls["during"]()
            on_state(on.t_ns[i], on.position_ecef_m[i], on.cov_position_ecef_m2[i], on.ecef_R_body[i], on.velocity_ecef_m_s[i])
        return (res if smooth else FusionResult(online=on, smoothed=None, mount_misalignment_rad=np.zeros(3),
                                                baro_offset_m=0.0, warnings=())), []

    monkeypatch.setattr("starfusion.fusion.flightlog_fusion.fuse_flight_log", fuse)
    return calls


def test_smooth_format_ros2_is_a_rosbag2_folder(tmp_path, fake_fusion, capsys):
    log = small_log(tmp_path / "flight.mcap")
    out = tmp_path / "fused"
    seen = {}
    fake_fusion["during"] = lambda: seen.setdefault("dirs", (out.exists(), (tmp_path / "fused.partial" / "fused_0.mcap").exists()))
    assert main(["smooth", str(log), "-o", str(out), "--format", "ros2", "--map-frame", "map"]) == 0
    assert seen["dirs"] == (False, True)  # written under the partial name, renamed at the end
    assert sorted(p.name for p in out.iterdir()) == ["fused_0.mcap", "metadata.yaml"]
    assert not (tmp_path / "fused.partial").exists()
    info = yaml.safe_load((out / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["version"] in (8, 9) and info["storage_identifier"] == "mcap" and info["relative_file_paths"] == ["fused_0.mcap"]
    assert info["compression_mode"] == "" and info["message_count"] == 30 + 30 + 60 + 1
    assert info["starting_time"]["nanoseconds_since_epoch"] == T0 and info["duration"]["nanoseconds"] == 29 * NS
    topics, counts, msgs = read_ros(out)
    assert topics == {"/starfusion/trajectory": "sensor_msgs/msg/NavSatFix", "/tf_static": "tf2_msgs/msg/TFMessage",
                      f"{ODOMETRY_TOPIC}/online": "nav_msgs/msg/Odometry", f"{ODOMETRY_TOPIC}/smoothed": "nav_msgs/msg/Odometry"}
    assert counts == {"/starfusion/trajectory": 60, "/tf_static": 1, f"{ODOMETRY_TOPIC}/online": 30,
                      f"{ODOMETRY_TOPIC}/smoothed": 30}
    assert len(msgs["/starfusion/trajectory"]) == 60 and len(msgs[f"{ODOMETRY_TOPIC}/smoothed"]) == 30
    qos = {t["topic_metadata"]["name"]: t["topic_metadata"]["offered_qos_profiles"] for t in info["topics_with_message_count"]}
    assert "durability: 1" in qos["/tf_static"] and "durability: 2" in qos["/starfusion/trajectory"]
    # the same MCAP the default format writes: starfusion reads the folder too
    fused = read_flight_log(out)
    assert set(fused.trajectories) == {"online", "smoothed"}
    assert main(["smooth", str(log), "-o", str(tmp_path / "fused.mcap")]) == 0
    assert read_ros(tmp_path / "fused.mcap")[1] == counts


def test_run_format_ros2_names_the_logs_body_frame(tmp_path, fake_fusion):
    log = small_log(tmp_path / "flight.mcap", axes="flu")
    out = tmp_path / "online.bag"
    assert main(["run", str(log), "-o", str(out), "--format", "ros2", "--map-frame", "world_enu",
                 "--map-origin", ",".join(map(str, START))]) == 0
    assert fake_fusion["log"].mounting.body_frame == "base_link"
    assert (out / "online.bag_0.mcap").is_file()
    topics, _, msgs = read_ros(out)
    assert f"{ODOMETRY_TOPIC}/smoothed" not in topics
    m = msgs[f"{ODOMETRY_TOPIC}/online"][0][1]
    assert (m.header.frame_id, m.child_frame_id) == ("world_enu", "base_link")
    assert msgs["/starfusion/trajectory"][0][1].header.frame_id == "base_link"
    # docs/flight_log.md's form for a southern origin (the "=" keeps argparse from taking it for an option)
    south = tmp_path / "south.mcap"
    assert main(["run", str(log), "-o", str(south), "--map-origin=-33.8,151.2,30"]) == 0
    meta = mcap_channels(south)[f"{ODOMETRY_TOPIC}/online#online"]
    assert (float(meta["map_origin_latitude_deg"]), float(meta["map_origin_longitude_deg"])) == (-33.8, 151.2)


def test_fix_log_format_ros2(tmp_path, monkeypatch):
    log = small_log(tmp_path / "flight.mcap")

    def fix_flight_log(log, *, vertical, sigma_up_arcsec, on_fix):
        fixes = []
        for i in range(3):
            f = types.SimpleNamespace(ok=True, t_utc_ns=T0 + i * NS, latitude_deg=47.3, longitude_deg=8.5,
                                      covariance_ne_m2=np.diag([4e6, 9e6]), to_dict=lambda: {}, reason="")
            on_fix(f)
            fixes.append(f)
        return types.SimpleNamespace(fixes=fixes, solved=3, vertical=vertical, sigma_up_arcsec=sigma_up_arcsec)

    monkeypatch.setattr("starfusion.logfix.fix_flight_log", fix_flight_log)
    out = tmp_path / "fixes"
    assert main(["fix-log", str(log), "-o", str(out), "--format", "ros2"]) == 0
    topics, counts, msgs = read_ros(out)
    assert topics == {"/starfusion/zenith_fix": "sensor_msgs/msg/NavSatFix"} and counts == {"/starfusion/zenith_fix": 3}
    fix = msgs["/starfusion/zenith_fix"][0][1]
    assert (fix.status.status, fix.status.service) == (0, 0) and np.isnan(fix.altitude)


def test_format_ros2_output_may_not_be_or_hold_an_input(tmp_path, fake_fusion, capsys):
    log = small_log(tmp_path / "flight.mcap")
    bag = tmp_path / "bag"
    assert main(["smooth", str(log), "-o", str(bag), "--format", "ros2"]) == 0
    before = (bag / "bag_0.mcap").read_bytes()
    capsys.readouterr()
    # the bag folder as input and as output
    assert main(["smooth", str(bag), "-o", str(bag), "--format", "ros2"]) == 2
    assert "would overwrite the input" in capsys.readouterr().err
    # the file inside the input folder as the output file
    assert main(["smooth", str(bag), "-o", str(bag / "bag_0.mcap")]) == 2
    assert "would overwrite the input" in capsys.readouterr().err
    # an input file inside the output folder
    assert main(["fix-log", str(bag / "bag_0.mcap"), "-o", str(bag), "--format", "ros2"]) == 2
    assert "inside the output folder" in capsys.readouterr().err
    assert (bag / "bag_0.mcap").read_bytes() == before
    # a folder holding anything else is not replaced; a file is not a folder
    other = tmp_path / "photos"
    other.mkdir()
    (other / "a.jpg").write_bytes(b"x")
    assert main(["smooth", str(log), "-o", str(other), "--format", "ros2"]) == 2
    assert "holds other files" in capsys.readouterr().err and (other / "a.jpg").exists()
    assert main(["smooth", str(log), "-o", str(log), "--format", "ros2"]) == 2
    capsys.readouterr()
    assert main(["smooth", str(log), "-o", str(tmp_path / "x.mcap"), "--format", "ros2"]) == 0  # a new folder named x.mcap
    assert main(["smooth", str(log), "-o", str(tmp_path / "x.mcap")]) == 2  # ... is no file path for --format mcap
    # an earlier bag of the same name is replaced
    assert main(["run", str(log), "-o", str(bag), "--format", "ros2"]) == 0
    assert f"{ODOMETRY_TOPIC}/smoothed" not in read_ros(bag)[0]
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []


def test_interrupted_format_ros2_keeps_a_readable_partial_bag(tmp_path, fake_fusion, capsys):
    log = small_log(tmp_path / "flight.mcap")
    out = tmp_path / "fused"
    fake_fusion["interrupt_after"] = 5
    assert main(["run", str(log), "-o", str(out), "--format", "ros2"]) == 130
    assert not out.exists()
    partial = tmp_path / "fused.partial"
    assert "interrupted: " + str(partial) in capsys.readouterr().err
    _, counts, _ = read_ros(partial)
    assert counts[f"{ODOMETRY_TOPIC}/online"] == 5
    # the next run starts afresh over the partial folder
    fake_fusion.pop("interrupt_after")
    assert main(["run", str(log), "-o", str(out), "--format", "ros2"]) == 0
    assert not partial.exists() and read_ros(out)[1][f"{ODOMETRY_TOPIC}/online"] == 30


# -- metadata.yaml ------------------------------------------------------------------------------------------


def test_bag_metadata_document():
    doc = bag_metadata("b_0.mcap", [BagTopic("/a", "std_msgs/msg/Header", 3, "- history: 3"), BagTopic("/b", "x/msg/Y", 2)],
                       start_ns=10, end_ns=25)
    info = yaml.safe_load(metadata_yaml(doc))["rosbag2_bagfile_information"]
    assert info["message_count"] == 5 and info["duration"] == {"nanoseconds": 15}
    assert info["starting_time"] == {"nanoseconds_since_epoch": 10}
    assert info["files"] == [{"path": "b_0.mcap", "starting_time": {"nanoseconds_since_epoch": 10},
                              "duration": {"nanoseconds": 15}, "message_count": 5}]
    a = info["topics_with_message_count"][0]
    assert a == {"topic_metadata": {"name": "/a", "type": "std_msgs/msg/Header", "serialization_format": "cdr",
                                    "offered_qos_profiles": "- history: 3", "type_description_hash": ""}, "message_count": 3}
    empty = bag_metadata("b_0.mcap", [], start_ns=10, end_ns=25)["rosbag2_bagfile_information"]
    assert empty["message_count"] == 0 and empty["duration"]["nanoseconds"] == 0


def test_pose_covariance_is_the_estimators_joint_marginal_in_map_axes(tmp_path):
    """With KeyframeState.cov_pose_ecef (position then attitude, ECEF axes), Odometry carries it rotated to the map."""
    import dataclasses

    res = result()
    rng = np.random.default_rng(8)
    A = rng.normal(0, 1, (len(res.online), 6, 6))
    c6 = A @ np.transpose(A, (0, 2, 1)) + np.eye(6)
    online = dataclasses.replace(res.online, cov_pose_ecef=c6)
    path = tmp_path / "fused.mcap"
    write_fusion_output(path, dataclasses.replace(res, online=online), estimators=("online",))
    odo = [m for _, m in read_ros(path)[2][f"{ODOMETRY_TOPIC}/online"]]
    lat, lon, _ = earth.geodetic_from_ecef(online.position_ecef_m[0])
    T = np.kron(np.eye(2), earth.ecef_R_enu(float(lat), float(lon)).T)
    for m, c in zip(odo, c6):
        np.testing.assert_allclose(np.asarray(m.pose.covariance).reshape(6, 6), T @ c @ T.T, rtol=1e-9, atol=1e-9)
