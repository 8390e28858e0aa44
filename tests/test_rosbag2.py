"""rosbag2 recordings written by a third-party writer (rosbags): split bags, metadata versions, log-info.

The bags are the simulator's flight rewritten by ``tests/rosbag_fixtures.py``
(rosbags' Writer and typestore, not starfusion's writer).
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))

from rosbag_fixtures import write_rosbags_bag  # noqa: E402

from starfusion.errors import InputError  # noqa: E402
from starfusion.flightlog import IssueKind, read_flight_log, summarize  # noqa: E402
from starfusion.flightlog import rosbag2_dir  # noqa: E402


@pytest.fixture(scope="module")
def src(tmp_path_factory):
    """A 5 s small-drone flight with 5 binned frames (about 6 s to simulate), read back."""
    from starfusion.sim.simulate import SimulationConfig, simulate_flight

    path = tmp_path_factory.mktemp("rosbag2_src") / "flight.mcap"
    simulate_flight(SimulationConfig(profile="small_drone", duration_s=5.0, binning=2, seed=41, workers=1), path, progress=None)
    return read_flight_log(path)


@pytest.fixture(scope="module")
def split_bag(src, tmp_path_factory):
    """Jazzy (version 9) bag split in two parts, with a recorder's latency."""
    return write_rosbags_bag(src, tmp_path_factory.mktemp("split") / "rosbag2_2025_11_24-20_00_00", parts=2,
                             latency_ns=(5_000_000, 40_000_000))


def issue_keys(log):
    return {(i.kind, i.topic) for i in log.issues}


def assert_no_new_issues(log, src):
    assert issue_keys(log) <= issue_keys(src), [str(i) for i in log.issues]


def assert_same_streams(log, src, frames=True):
    np.testing.assert_array_equal(log.imu.t_ns, src.imu.t_ns)
    np.testing.assert_array_equal(log.imu.accel_body_m_s2, src.imu.accel_body_m_s2)
    np.testing.assert_array_equal(log.imu.gyro_body_rad_s, src.imu.gyro_body_rad_s)
    for name in ("gnss", "baro", "truth"):
        np.testing.assert_array_equal(getattr(log, name).t_ns, getattr(src, name).t_ns)
    np.testing.assert_array_equal(log.gnss.latitude_deg, src.gnss.latitude_deg)
    np.testing.assert_array_equal(log.baro.pressure_pa, src.baro.pressure_pa)
    np.testing.assert_array_equal(log.truth.ecef_quat_wxyz_body, src.truth.ecef_quat_wxyz_body)
    assert log.truth.metadata == src.truth.metadata
    assert log.camera_info.same_as(src.camera_info) and log.camera_info.line_time_s == src.camera_info.line_time_s
    np.testing.assert_array_equal(log.frame_times_ns, src.frame_times_ns)
    np.testing.assert_array_equal(log.frame_exposures_s, src.frame_exposures_s)
    if frames:
        n = 0
        for a, b in zip(log.frames(), src.frames(), strict=True):
            np.testing.assert_array_equal(a.image, b.image)
            n += 1
        assert n == src.n_frames


# -- the fixture itself ----------------------------------------------------------------------------------


def test_fixture_writes_what_rosbags_reads(src, split_bag):
    from rosbags.rosbag2 import Reader

    name = split_bag.path.name
    assert [p.name for p in split_bag.files] == [f"{name}_0.mcap", f"{name}_1.mcap"]
    with Reader(split_bag.path) as reader:
        assert reader.message_count == sum(split_bag.message_counts.values())
        assert {c.topic for c in reader.connections} == set(split_bag.topics)
        n_imu = sum(1 for c, _, _ in reader.messages() if c.topic == "/imu")
    assert n_imu == len(src.imu)
    # transient-local topics are recorded once, in the first part
    first, second = (read_flight_log(p) for p in split_bag.files)
    assert "/tf_static" in first.topics and "/star_camera/camera_info" in first.topics
    assert "/tf_static" not in second.topics and "/star_camera/camera_info" not in second.topics
    assert len(first.imu) + len(second.imu) == len(src.imu) and first.n_frames and second.n_frames


# -- split bags ------------------------------------------------------------------------------------------


def test_split_bag_reads_as_one_log(src, split_bag):
    log = read_flight_log(split_bag.path)
    assert log.source == str(split_bag.path)
    assert_no_new_issues(log, src)
    assert_same_streams(log, src)  # frames decode from both parts
    assert {(t.parent, t.child) for t in log.static_transforms} == {(t.parent, t.child) for t in src.static_transforms}
    for t in src.static_transforms:
        np.testing.assert_allclose(log.transform(t.parent, t.child).parent_R_child, t.parent_R_child, atol=1e-15)
    assert log.bag.files == tuple(p.name for p in split_bag.files) and log.bag.topic_counts == split_bag.message_counts
    assert {ti.topic: ti.message_count for ti in log.topics.values()} == split_bag.message_counts
    # frames come from both parts, found again by (part, channel) and location
    parts = {ref.channel_id >> 16 for ref in log.frame_source._refs}
    assert parts == {0, 1}
    np.testing.assert_array_equal(log.frame(src.n_frames - 1).image, src.frame(src.n_frames - 1).image)


def test_split_bag_without_metadata_is_read_in_name_order(src, split_bag, tmp_path):
    bag = tmp_path / split_bag.path.name
    shutil.copytree(split_bag.path, bag)
    (bag / "metadata.yaml").unlink()
    log = read_flight_log(bag)
    assert_same_streams(log, src, frames=False)
    (issue,) = [i for i in log.issues if i.kind == IssueKind.BAG_METADATA]
    assert "no metadata.yaml" in issue.message and "_0.mcap, " in issue.message
    assert log.bag is None and not log.data_lost
    assert rosbag2_dir.name_order(["b_10.mcap", "b_2.mcap", "b_0.mcap", "b_1.mcap"]) == ["b_0.mcap", "b_1.mcap", "b_2.mcap", "b_10.mcap"]


@pytest.mark.parametrize("version", [5, 9])
def test_humble_and_jazzy_metadata_with_recorder_latency(src, tmp_path, version):
    bag = write_rosbags_bag(src, tmp_path / f"bag_v{version}", version=version, latency_ns=(5_000_000, 40_000_000), seed=version)
    info = yaml.safe_load((bag.path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    qos = info["topics_with_message_count"][0]["topic_metadata"]["offered_qos_profiles"]
    if version == 5:
        assert isinstance(qos, str) and "ros_distro" not in info and "custom_data" not in info
        assert "type_description_hash" not in info["topics_with_message_count"][0]["topic_metadata"]
    else:
        assert isinstance(qos, list) and info["ros_distro"] == "jazzy"
    log = read_flight_log(bag.path)  # one .mcap in the directory: the file is the source
    assert log.source == str(bag.files[0])
    assert log.bag.version == version and log.bag.ros_distro == (None if version == 5 else "jazzy")
    assert log.bag.storage == "mcap" and log.bag.duration_ns > 0 and log.bag.message_count == sum(bag.message_counts.values())
    assert_no_new_issues(log, src)
    assert_same_streams(log, src, frames=False)
    lags = log.topics["/imu"].first_t_ns - src.imu.t_ns[0]
    assert 5_000_000 <= lags <= 40_000_000  # log times are receive times; the header stamps are used


def test_base_link_flu_tree_compressed_frames(src, tmp_path):
    bag = write_rosbags_bag(src, tmp_path / "flu", tree="base_link_flu", compressed=True, image_topic="/star_camera/image/compressed",
                            starfusion_extras=False)
    log = read_flight_log(bag.path)
    assert log.mounting is not None and log.mounting.body_frame == "base_link" and log.mounting.body_axes == "flu"
    assert log.mounting.camera_chain == ("base_link", "camera_mount", "star_camera")
    assert log.imu.frame_id == "imu_link"
    assert not np.allclose(log.imu.accel_body_m_s2, src.imu.accel_body_m_s2, atol=1e-3)  # imu_link axes
    np.testing.assert_allclose(log.imu_body.accel_body_m_s2, src.imu.accel_body_m_s2, atol=1e-12)
    np.testing.assert_allclose(log.imu_body.gyro_body_rad_s, src.imu.gyro_body_rad_s, atol=1e-15)
    np.testing.assert_allclose(log.mounting.body_R_cam, src.transform("body", "star_camera").parent_R_child, atol=1e-12)
    assert set(log.frame_encodings) == {"png"}
    for a, b in zip(log.frames(), src.frames(), strict=True):
        np.testing.assert_array_equal(a.image, b.image)
    assert log.camera_info.line_time_s == 0.0 and rosbag2_dir.MCAP_RECORD in log.metadata and "starfusion" not in log.metadata


# -- bad bags --------------------------------------------------------------------------------------------


@pytest.fixture
def bag_copy(split_bag, tmp_path):
    bag = tmp_path / split_bag.path.name
    shutil.copytree(split_bag.path, bag)
    return bag


def edit_metadata(bag: Path, edit) -> None:
    doc = yaml.safe_load((bag / "metadata.yaml").read_text())
    edit(doc["rosbag2_bagfile_information"])
    (bag / "metadata.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))


def test_missing_part_is_lost_data(src, bag_copy):
    second = sorted(bag_copy.glob("*.mcap"))[1]
    second.unlink()
    log = read_flight_log(bag_copy)
    missing = [i for i in log.issues if i.kind == IssueKind.LOST and i.topic == ""]
    assert len(missing) == 1 and second.name in missing[0].message and "part 2 of 2" in missing[0].message
    short = [i for i in log.issues if i.kind == IssueKind.LOST and i.topic == "/imu"]
    assert len(short) == 1 and f"{len(src.imu) - len(log.imu)} lost" in short[0].message
    assert log.data_lost and 0 < len(log.imu) < len(src.imu) and log.camera_info is not None
    for f in bag_copy.glob("*.mcap"):
        f.unlink()
    with pytest.raises(InputError, match="none of them is in"):
        read_flight_log(bag_copy)


def test_old_style_paths_and_unlisted_files(src, bag_copy):
    edit_metadata(bag_copy, lambda i: i.update(relative_file_paths=[f"{bag_copy.name}/{p}" for p in i["relative_file_paths"]]))
    shutil.copy(sorted(bag_copy.glob("*.mcap"))[0], bag_copy / "scratch.mcap")
    log = read_flight_log(bag_copy)  # paths with the bag's directory in front, as rosbag2 before Galactic wrote them
    assert len(log.imu) == len(src.imu) and not log.data_lost
    (note,) = log.issues_of(IssueKind.BAG_METADATA)
    assert "scratch.mcap" in note.message and "not read" in note.message


def test_metadata_counts_compared(src, bag_copy):
    def bump(info):
        for t in info["topics_with_message_count"]:
            if t["topic_metadata"]["name"] == "/imu":
                t["message_count"] += 7
            if t["topic_metadata"]["name"] == "/baro":
                t["message_count"] -= 2

    edit_metadata(bag_copy, bump)
    log = read_flight_log(bag_copy)
    (lost,) = log.issues_of(IssueKind.LOST, "/imu")
    assert "7 lost" in lost.message and "metadata.yaml counts" in lost.message
    (more,) = log.issues_of(IssueKind.BAG_METADATA, "/baro")
    assert f"{len(src.baro)} were read" in more.message
    assert len(log.imu) == len(src.imu)


@pytest.mark.parametrize("edit, match", [
    (lambda i: i.update(storage_identifier="sqlite3", relative_file_paths=["b_0.db3"]), "storage is 'sqlite3'.*ros2 bag convert"),
    (lambda i: i.update(compression_mode="file", compression_format="zstd"), "compressed by rosbag2"),
    (lambda i: i.pop("relative_file_paths"), "lists no files"),
    (lambda i: i.update(version="nine"), "version is 'nine'"),
])
def test_bad_metadata_is_refused_clearly(bag_copy, edit, match):
    edit_metadata(bag_copy, edit)
    with pytest.raises(InputError, match=match):
        read_flight_log(bag_copy)


def test_unparseable_metadata(src, bag_copy):
    (bag_copy / "metadata.yaml").write_text("rosbag2_bagfile_information:\n  version: [5\n")
    with pytest.raises(InputError, match=r"metadata.yaml is not valid YAML .*2 \.mcap files"):
        read_flight_log(bag_copy)
    sorted(bag_copy.glob("*.mcap"))[1].unlink()
    log = read_flight_log(bag_copy)  # one file left: it is read, with a note
    (issue,) = log.issues_of(IssueKind.BAG_METADATA)
    assert "not valid YAML" in issue.message and not log.data_lost and log.bag is None


def test_damaged_part_keeps_the_other(src, split_bag, bag_copy):
    first, second = sorted(bag_copy.glob("*.mcap"))
    data = second.read_bytes()
    second.write_bytes(data[: len(data) * 9 // 10])  # the second part cut short (recorder killed)
    log = read_flight_log(bag_copy)
    (cut,) = log.issues_of(IssueKind.TRUNCATED)
    assert cut.message.startswith(second.name + ": ")
    assert log.issues_of(IssueKind.LOST, "/imu") and log.data_lost
    assert log.camera_info is not None and log.n_frames >= 3
    for a, b in zip(log.frames(), src.frames()):
        np.testing.assert_array_equal(a.image, b.image)
    second.write_bytes(data)
    first.write_bytes(b"not an mcap file at all")
    log = read_flight_log(bag_copy)
    (bad,) = log.issues_of(IssueKind.CORRUPT)
    assert first.name in bad.message and "part 1 of 2" in bad.message and len(log.imu) > 0


def test_rosbag2_metadata_parsing():
    text = """rosbag2_bagfile_information:
  version: 5
  storage_identifier: mcap
  duration: {nanoseconds: 2000}
  starting_time: {nanoseconds_since_epoch: 10}
  message_count: 3
  topics_with_message_count:
    - topic_metadata: {name: /imu, type: sensor_msgs/msg/Imu, serialization_format: cdr, offered_qos_profiles: ""}
      message_count: 3
  compression_format: ""
  compression_mode: ""
  relative_file_paths: [b_0.mcap]
  files:
    - {path: b_0.mcap, starting_time: {nanoseconds_since_epoch: 10}, duration: {nanoseconds: 2000}, message_count: 3}
"""
    m = rosbag2_dir.parse_metadata(text)
    assert (m.version, m.storage, m.files, m.topic_counts, m.file_count("b_0.mcap"), m.ros_distro) == (
        5, "mcap", ("b_0.mcap",), {"/imu": 3}, 3, None)
    inner = yaml.safe_load(text)["rosbag2_bagfile_information"]
    assert rosbag2_dir.parse_metadata(yaml.safe_dump(inner)) == m  # the serialized_metadata form
    for bad, why in [("[1, 2]", "no rosbag2_bagfile_information"), ("a: [", "not valid YAML"),
                     ("rosbag2_bagfile_information: {version: 5}", "no storage_identifier")]:
        with pytest.raises(rosbag2_dir.BagMetadataError, match=why):
            rosbag2_dir.parse_metadata(bad)


# -- log-info --------------------------------------------------------------------------------------------


def test_log_info_is_short_and_aligned(src, tmp_path, capsys):
    from starfusion.cli import main

    image = "/vehicle/payload/star_camera_front/image_raw/compressed"
    imu = "/vehicle/sensors/imu_primary/data_raw"
    bag = write_rosbags_bag(src, tmp_path / "long", parts=2, compressed=True, image_topic=image, imu_topic=imu,
                            camera_info_topic="/vehicle/payload/star_camera_front/camera_info")
    code = main(["log-info", str(bag.path)])
    out = capsys.readouterr().out
    lines = out.splitlines()
    assert code == 0, out
    assert "serialized_metadata" not in out and "topics_with_message_count" not in out
    assert len(lines) < 60
    assert any(line.startswith("  bag (metadata.yaml): rosbag2 version 9, jazzy, mcap, 2 files") for line in lines)
    assert "simulation=" in out and "chars)" in out  # the simulation's JSON, cut short
    head = next(k for k, line in enumerate(lines) if line.lstrip().startswith("topic "))
    end = next(k for k, line in enumerate(lines) if line.startswith("  streams:"))
    header, rows = lines[head], lines[head + 1 : end]
    type_at, count_end = header.index("type"), header.index("messages") + len("messages")
    topics_seen = []
    for k, row in enumerate(rows):
        if len(row) < len(header) and row.strip().startswith("/") and " " not in row.strip():
            topics_seen.append(row.strip())  # a long name on its own line: its row follows
            assert rows[k + 1][:type_at].strip() == ""
            continue
        assert len(row) == len(header) and row[type_at - 1] == " " and row[type_at] != " ", row
        assert row[count_end - 1].isdigit()
        if row[:type_at].strip():
            topics_seen.append(row[:type_at].strip())
    assert set(topics_seen) == set(bag.topics)
    assert max(len(line) for line in lines[head : end]) <= 100
    for line in lines:
        if line.startswith(("  metadata", "    ", "  bag")):
            assert len(line) <= 100, line
    # a single file of the bag: the bag summarised from the file's own metadata record
    capsys.readouterr()
    main(["log-info", str(bag.files[0])])
    out = capsys.readouterr().out
    assert "bag (the file's rosbag2 record): rosbag2 version 9" in out and "serialized_metadata" not in out


def test_summary_of_plain_metadata_values(src):
    text = summarize(src)
    assert "simulation=" in text and "chars)" in text
    assert all(len(line) <= 100 for line in text.splitlines() if line.startswith(("  metadata", "    ")))
