"""tf trees (REP 105 chains, FLU and FRD bodies) and topic choice for logs of other recorders."""

from __future__ import annotations

import io

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from starfusion.cli import main
from starfusion.errors import InputError
from starfusion.flightlog import IssueKind, StaticTransform, read_flight_log
from starfusion.flightlog import ros2_schemas as msgs
from starfusion.flightlog.tf_tree import TfTree, body_axes_for, body_mounting
from starfusion.flightlog.topic_map import camera_info_siblings, parse_topic_overrides
from starfusion.flightlog.types import FRD_R_FLU

from test_flightlog import T0, foreign_file, imu_msg, stamp

G = 9.80665


def tf(parent: str, child: str, R) -> StaticTransform:
    return StaticTransform.from_rotation(parent, child, R)


def test_chain_rotations_match_scipy_in_every_direction():
    rots = Rotation.random(4, random_state=7)
    a, b, c, d = (r.as_matrix() for r in rots)
    tree = TfTree([tf("base_link", "mount", a), tf("mount", "star_camera", b), tf("base_link", "imu_link", c),
                   tf("world_fixed", "base_link", d)])
    np.testing.assert_allclose(tree.R("base_link", "star_camera"), (rots[0] * rots[1]).as_matrix(), atol=1e-14)
    np.testing.assert_allclose(tree.R("star_camera", "base_link"), (rots[0] * rots[1]).inv().as_matrix(), atol=1e-14)
    np.testing.assert_allclose(tree.R("imu_link", "star_camera"), (rots[2].inv() * rots[0] * rots[1]).as_matrix(), atol=1e-14)
    np.testing.assert_allclose(tree.R("mount", "imu_link"), (rots[0].inv() * rots[2]).as_matrix(), atol=1e-14)
    assert tree.path("imu_link", "star_camera") == ("imu_link", "base_link", "mount", "star_camera")
    assert tree.root("star_camera") == "world_fixed"


def test_trees_that_cannot_place_a_sensor_are_refused_with_the_frames_named():
    with pytest.raises(InputError, match="two parents"):
        TfTree([tf("a", "c", np.eye(3)), tf("b", "c", np.eye(3))])
    with pytest.raises(InputError, match="imu_link.*star_camera.*separate tf trees"):
        body_mounting([tf("base_link", "star_camera", np.eye(3))], "imu_link", "star_camera")
    with pytest.raises(InputError, match="pass --body-frame, one of: base_link, imu_link, star_camera"):
        body_mounting([tf("base_link", "star_camera", np.eye(3)), tf("base_link", "imu_link", np.eye(3))],
                      "imu_link", "star_camera", body_frame="base_footprint")


def test_flu_and_frd_bodies_give_the_same_estimator_body():
    body_R_cam = Rotation.from_euler("xyz", [179.9, 0.1, 90.0], degrees=True).as_matrix()
    imu_tilt = Rotation.from_euler("z", 90.0, degrees=True).as_matrix()
    frd = body_mounting([tf("body", "star_camera", body_R_cam), tf("body", "imu", imu_tilt)], "imu", "star_camera")
    mount = Rotation.from_euler("y", 30.0, degrees=True).as_matrix()
    flu_tree = [tf("base_link", "camera_mount", FRD_R_FLU @ mount), tf("camera_mount", "star_camera", mount.T @ body_R_cam),
                tf("base_link", "imu_link", FRD_R_FLU @ imu_tilt)]
    flu = body_mounting(flu_tree, "imu_link", "star_camera")
    assert (frd.body_frame, frd.body_axes, flu.body_frame, flu.body_axes) == ("body", "frd", "base_link", "flu")
    np.testing.assert_allclose(flu.body_R_cam, frd.body_R_cam, atol=1e-14)
    np.testing.assert_allclose(flu.body_R_imu, frd.body_R_imu, atol=1e-14)
    assert flu.camera_chain == ("base_link", "camera_mount", "star_camera")
    # the axes follow the named frame, whatever the tree's root
    assert body_axes_for("base_link_frd") == "frd" and body_axes_for("base_link") == "flu" and body_axes_for("body") == "frd"
    forced = body_mounting(flu_tree, "imu_link", "star_camera", body_axes="frd")
    np.testing.assert_allclose(forced.body_R_imu, FRD_R_FLU @ frd.body_R_imu, atol=1e-14)
    with pytest.raises(InputError, match="body axes 'ned'"):
        body_mounting(flu_tree, "imu_link", "star_camera", body_axes="ned")


CAMERA_INFO = {"header": {"stamp": stamp(T0), "frame_id": "star_camera"}, "height": 6, "width": 5, "distortion_model": "plumb_bob",
               "d": [0.0] * 5, "k": [10.0, 0, 2.0, 0, 10.0, 2.5, 0, 0, 1.0], "r": [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], "p": [0.0] * 12}


def tf_msg(*edges):
    out = []
    for parent, child, R in edges:
        x, y, z, w = Rotation.from_matrix(R).as_quat()
        out.append({"header": {"stamp": stamp(T0), "frame_id": parent}, "child_frame_id": child,
                    "transform": {"translation": {}, "rotation": {"x": x, "y": y, "z": z, "w": w}}})
    return {"transforms": out}


def rep105_messages(accel_body_frd, *, imu_topic="/imu", info_topic="/star_camera/camera_info", dynamic_tf=False):
    """A REP 105 tree: base_link (FLU) -> imu_link (yawed 90 deg) and base_link -> camera_mount -> star_camera."""
    imu_yaw = Rotation.from_euler("z", 90.0, degrees=True).as_matrix()
    body_R_cam = np.diag([1.0, -1.0, -1.0]) @ Rotation.from_euler("z", 90.0, degrees=True).as_matrix()
    mount = Rotation.from_euler("x", 20.0, degrees=True).as_matrix()
    base_R_imu = imu_yaw  # an FLU IMU (REP 103: +g along its z at rest), yawed on the airframe
    static = tf_msg(("base_link", "camera_mount", FRD_R_FLU @ mount), ("camera_mount", "star_camera", mount.T @ body_R_cam))
    imu_edge = ("base_link", "imu_link", base_R_imu)
    if not dynamic_tf:
        static["transforms"] += tf_msg(imu_edge)["transforms"]
    messages = [("/tf_static", msgs.TF_MESSAGE, T0, static), (info_topic, msgs.CAMERA_INFO, T0, CAMERA_INFO)]
    f_imu = ((FRD_R_FLU @ base_R_imu).T @ np.asarray(accel_body_frd)).tolist()  # what the IMU in imu_link reads
    for k in range(5):
        t = T0 + k * 10**7
        messages.append((imu_topic, msgs.IMU, t, {**imu_msg(t, f_imu), "header": {"stamp": stamp(t), "frame_id": "imu_link"}}))
        if dynamic_tf:
            odom = Rotation.from_euler("z", 3.0 * k, degrees=True).as_matrix()  # the vehicle moving: not a mounting
            messages.append(("/tf", msgs.TF_MESSAGE, t, tf_msg(("odom", "base_link", odom), imu_edge)))
    return messages, body_R_cam


@pytest.mark.parametrize("dynamic_tf", [False, True], ids=["tf_static", "imu_on_tf"])
def test_rep105_base_link_tree_is_read_into_the_frd_body(dynamic_tf):
    accel = np.array([0.3, -0.2, -G])  # FRD: gravity's reaction points up, along -z
    messages, body_R_cam = rep105_messages(accel, dynamic_tf=dynamic_tf)
    log = read_flight_log(io.BytesIO(foreign_file(messages)))
    m = log.mounting
    assert (m.body_frame, m.body_axes) == ("base_link", "flu")
    assert m.imu_chain == ("base_link", "imu_link") and m.camera_chain == ("base_link", "camera_mount", "star_camera")
    np.testing.assert_allclose(m.body_R_cam, body_R_cam, atol=1e-6)  # float32-free, but quaternions were typed via xyzw
    np.testing.assert_allclose(log.imu_body.accel_body_m_s2, np.tile(accel, (5, 1)), atol=1e-6)
    assert log.imu.accel_body_m_s2[0, 2] > 9.0  # the raw samples stay as recorded (REP 103: +g along z at rest)
    assert not [i for i in log.issues if i.kind in (IssueKind.MISSING_TRANSFORM, IssueKind.UNITS_SUSPECT)]


def test_a_body_taken_with_the_wrong_axes_is_flagged_not_flipped():
    messages, _ = rep105_messages([0.0, 0.0, -G])
    log = read_flight_log(io.BytesIO(foreign_file(messages)), body_axes="frd")
    assert log.mounting.body_axes == "frd"
    (issue,) = log.issues_of(IssueKind.UNITS_SUSPECT)
    assert "pass --body-axes flu" in issue.message
    assert log.imu_body.accel_body_m_s2[0, 2] > 9.0  # as told: the check does not override the user


def test_a_sensor_outside_the_tree_is_an_issue_and_the_fusion_says_why():
    messages, _ = rep105_messages([0.0, 0.0, -G])
    messages[0] = ("/tf_static", msgs.TF_MESSAGE, T0, tf_msg(("base_link", "star_camera", np.eye(3))))
    log = read_flight_log(io.BytesIO(foreign_file(messages)))
    assert log.mounting is None
    (issue,) = log.issues_of(IssueKind.MISSING_TRANSFORM)
    assert "imu_link" in issue.message and "star_camera" in issue.message
    with pytest.raises(InputError, match="mounting is unknown.*imu_link"):
        log.require_mounting()


def test_topics_are_found_by_common_name_type_and_sibling_and_named_ones_win():
    messages, _ = rep105_messages([0.0, 0.0, -G], imu_topic="/mavros/imu/data_raw", info_topic="/cam/camera_info")
    png = __import__("cv2").imencode(".png", np.zeros((6, 5), np.uint16))[1].tobytes()
    messages += [("/cam/image_raw/compressed", msgs.COMPRESSED_IMAGE, T0 + k * 10**7,
                  {"header": {"stamp": stamp(T0 + k * 10**7), "frame_id": "star_camera"}, "format": "png", "data": png})
                 for k in range(2)]
    messages.append(("/other/camera_info", msgs.CAMERA_INFO, T0, {**CAMERA_INFO, "width": 7}))
    log = read_flight_log(io.BytesIO(foreign_file(messages)))
    got = {r: (c.topic, c.reason) for r, c in log.topic_choices.items() if c.topic}
    assert got["imu"] == ("/mavros/imu/data_raw", "a common name")
    assert got["image"] == ("/cam/image_raw/compressed", "the only sensor_msgs/msg/CompressedImage topic")
    assert got["camera_info"] == ("/cam/camera_info", "beside the image topic")
    assert log.n_frames == 2 and len(log.imu) == 5 and log.camera_info.width_px == 5
    assert not log.issues_of(IssueKind.MISSING_TOPIC, "/star_camera/image")
    # a second IMU topic: no guess
    messages.append(("/imu2", msgs.IMU, T0, imu_msg(T0)))
    messages = [m if m[0] != "/mavros/imu/data_raw" else ("/imu1",) + m[1:] for m in messages]
    log = read_flight_log(io.BytesIO(foreign_file(messages)))
    assert len(log.imu) == 0
    assert "several candidates (/imu1, /imu2): pass --topic imu=NAME" in log.issues_of(IssueKind.MISSING_TOPIC, "/imu")[0].message
    log = read_flight_log(io.BytesIO(foreign_file(messages)), topics=parse_topic_overrides(["imu=/imu1"]))
    assert len(log.imu) == 5 and log.topic_choices["imu"].reason == "as named"
    log = read_flight_log(io.BytesIO(foreign_file(messages)), topics=parse_topic_overrides(["imu=/imu3"]))
    assert len(log.imu) == 0 and log.topic_choices["imu"].reason == "/imu3 (as named) is absent"


def test_topic_overrides_from_the_command_line_and_a_file(tmp_path):
    f = tmp_path / "topics.yaml"
    f.write_text("topics:\n  imu: /mavros/imu/data_raw\n  gnss: /mavros/global_position/raw/fix\n")
    t = parse_topic_overrides(["gnss=/fix"], str(f))
    assert (t.imu, t.gnss, t.image) == ("/mavros/imu/data_raw", "/fix", "/star_camera/image")
    (tmp_path / "t.json").write_text('{"baro": "/pressure"}')
    assert parse_topic_overrides(file=str(tmp_path / "t.json")).baro == "/pressure"
    for items, match in ((["imu"], "pass ROLE=TOPIC"), (["gyro=/x"], "pass one of imu, image"), (["imu=imu"], "absolute")):
        with pytest.raises(InputError, match=match):
            parse_topic_overrides(items)
    (tmp_path / "bad.yaml").write_text("- a\n- b\n")
    with pytest.raises(InputError, match="mapping of role to topic"):
        parse_topic_overrides(file=str(tmp_path / "bad.yaml"))
    assert camera_info_siblings("/cam/image_raw/compressed") == ("/cam/camera_info", "/cam/image_raw/camera_info")


def test_log_info_names_the_topics_used_and_the_mounting(tmp_path, capsys):
    messages, _ = rep105_messages([0.0, 0.0, -G], imu_topic="/vehicle/imu")
    path = tmp_path / "rep105.mcap"
    path.write_bytes(foreign_file(messages))
    main(["log-info", str(path), "--topic", "imu=/vehicle/imu"])
    out = capsys.readouterr().out
    assert "stream imu <- /vehicle/imu: as named" in out
    assert "body frame base_link (FLU): IMU via base_link -> imu_link\n    camera via base_link -> camera_mount -> star_camera" in out
    assert main(["log-info", str(path), "--topic", "imu"]) == 2
    assert "pass ROLE=TOPIC" in capsys.readouterr().err
