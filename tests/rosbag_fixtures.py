"""rosbag2 bags written by a third-party writer (``rosbags``) from a project flight log.

``write_rosbags_bag(log, out_dir)`` writes the data of a ``FlightLog`` (read
with ``starfusion.flightlog.read_flight_log``) as a rosbag2 directory with
``rosbags.rosbag2.Writer`` (MCAP storage, CDR serialised by rosbags' own
typestore for ROS 2 Humble or Jazzy): the way a real recording looks, not the
way starfusion's writer writes. Options give the shapes real recordings come
in: a REP 105 ``base_link`` (FLU) tf tree with a chained camera mount and a
rotated IMU, image_transport's compressed PNG frames, split bags, Humble's
(version 5) or Jazzy's (version 9) metadata.yaml, recorder latency in the log
times, remapped topics and QoS.

What stays as in the project log whatever the options: sensor stamps (header
stamps), pixel values, camera intrinsics, GNSS, baro, and the truth
(``/truth/state`` and its metadata are in the estimator's FRD body, as the
simulator writes them).
"""

from __future__ import annotations

import io
import math
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import yaml

from starfusion.flightlog import ros2_schemas as msgs
from starfusion.flightlog.types import FRD_R_FLU, FlightLog, quat_wxyz_from_R

NS = 1_000_000_000
TREES = ("project", "base_link_flu")
QOS = ("sensor_data", "reliable")

# base_link (FLU) -> imu_link: 90 deg yaw, so a reader that ignores the IMU mounting gets x and y swapped
BASE_R_IMU_LINK = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
BASE_T_IMU_LINK = np.array([0.05, -0.02, 0.01])
# base_link -> camera_mount: a tilted bracket (not a multiple of 90 deg about any axis)
_RV = np.array([0.3, -0.2, 0.5])


def _rotvec(rv: np.ndarray) -> np.ndarray:
    theta = float(np.linalg.norm(rv))
    k = rv / theta
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(theta) * K + (1 - math.cos(theta)) * K @ K


BASE_R_MOUNT = _rotvec(_RV)
BASE_T_MOUNT = np.array([0.10, 0.0, 0.15])


@dataclass(frozen=True)
class BagWritten:
    """What ``write_rosbags_bag`` wrote: the bag directory, its .mcap parts (in order) and its topics."""

    path: Path
    files: tuple[Path, ...]
    topics: dict[str, str]  # topic -> message type
    message_counts: dict[str, int]  # topic -> messages over all parts


def _typestore(version: int):
    from rosbags.typesys import Stores, get_typestore, get_types_from_msg

    store = get_typestore(Stores.ROS2_HUMBLE if version <= 5 else Stores.ROS2_JAZZY)
    for name in (msgs.NAV_STATE, msgs.EXPOSURE):
        store.register(get_types_from_msg(msgs.DEFINITIONS[name], name))
    return store


def _qos(kind: str):
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    infinite = QosTime(9223372036, 854775807)
    reliability = QosReliability.BEST_EFFORT if kind == "sensor_data" else QosReliability.RELIABLE
    durability = QosDurability.TRANSIENT_LOCAL if kind == "latched" else QosDurability.VOLATILE
    if kind == "latched":
        reliability = QosReliability.RELIABLE
    # what a recorder sees of a publisher's QoS: no history or depth (rosbag2 records them as unknown, 0)
    return [Qos(QosHistory.UNKNOWN, 0, reliability, durability, infinite, infinite, QosLiveliness.AUTOMATIC, infinite, False)]


def _latencies(rng: np.random.Generator, stamps: np.ndarray, latency_ns) -> np.ndarray:
    """Log times = stamps + latency, kept strictly increasing per topic (one subscription delivers in order)."""
    stamps = np.asarray(stamps, dtype=np.int64)
    if isinstance(latency_ns, (tuple, list)):
        lo, hi = int(latency_ns[0]), int(latency_ns[1])
        lat = rng.integers(lo, hi + 1, len(stamps)) if hi > lo else np.full(len(stamps), lo)
    else:
        lat = np.full(len(stamps), int(latency_ns))
    t = stamps + lat.astype(np.int64)
    k = np.arange(len(t), dtype=np.int64)
    return np.maximum.accumulate(t - k) + k if len(t) else t


def _transforms(log: FlightLog, tree: str, imu_frame: str, cam_frame: str) -> tuple[list[tuple[str, str, np.ndarray, np.ndarray]], np.ndarray]:
    """-> ([(parent, child, parent_R_child, translation)], new_imu_R_body) for the chosen tree."""
    tfs = [(t.parent, t.child, t.parent_R_child, np.asarray(t.translation_m, dtype=np.float64)) for t in log.static_transforms]
    if tree == "project":
        return tfs, np.eye(3)
    body = {child: (R, t) for parent, child, R, t in tfs if parent == "body"}
    if imu_frame not in body or cam_frame not in body:
        raise ValueError(f"the log has no body->{imu_frame} and body->{cam_frame} transforms: {sorted(body)}")
    body_R_imu, _ = body[imu_frame]
    body_R_cam, body_t_cam = body[cam_frame]
    base_R_cam = FRD_R_FLU @ body_R_cam
    base_t_cam = FRD_R_FLU @ body_t_cam
    mount_R_cam = BASE_R_MOUNT.T @ base_R_cam
    mount_t_cam = BASE_R_MOUNT.T @ (base_t_cam - BASE_T_MOUNT)
    out = [("base_link", "imu_link", BASE_R_IMU_LINK, BASE_T_IMU_LINK),
           ("base_link", "camera_mount", BASE_R_MOUNT, BASE_T_MOUNT),
           ("camera_mount", cam_frame, mount_R_cam, mount_t_cam)]
    # samples in the log's IMU axes -> imu_link axes: imu_link_R_base_link @ FLU_R_FRD @ body_R_imu
    return out, BASE_R_IMU_LINK.T @ FRD_R_FLU @ body_R_imu


def _mcap_metadata_record(name: str, values: dict[str, str]) -> bytes:
    def s(text: str) -> bytes:
        b = text.encode()
        return len(b).to_bytes(4, "little") + b

    entries = b"".join(s(k) + s(v) for k, v in values.items())
    body = s(name) + len(entries).to_bytes(4, "little") + entries
    return b"\x0c" + len(body).to_bytes(8, "little") + body


def _add_connection_with_metadata(storage, extra: dict[str, str]):
    """rosbags' McapWriter.add_connection, with more channel metadata than offered_qos_profiles."""
    from rosbags.rosbag2 import storage_mcap as sm

    def add_connection(connection, offered_qos_profiles: str) -> None:
        md = io.BytesIO()
        sm.write_string(md, "offered_qos_profiles")
        sm.write_string(md, offered_qos_profiles)
        for k, v in extra.items():
            sm.write_string(md, k)
            sm.write_string(md, v)
        storage.channels.append(sm.Channel(connection.id, connection.msgtype, connection.topic,
                                           connection.ext.serialization_format, md.getvalue()))
        storage.channel_stats[connection.id] = 0
        sm.write_channel(storage.chunk.bio, storage.channels[-1], storage.schemas)

    return add_connection


def _humble_qos(profiles) -> str:
    """QoS profiles as Humble's rosbag2 writes them into metadata.yaml: one YAML string, enums as numbers."""

    def t(q) -> str:
        return f"\n    sec: {q.sec}\n    nsec: {q.nsec}"

    return "\n".join(
        f"- history: {q.history.value}\n  depth: {q.depth}\n  reliability: {q.reliability.value}\n"
        f"  durability: {q.durability.value}\n  deadline:{t(q.deadline)}\n  lifespan:{t(q.lifespan)}\n"
        f"  liveliness: {q.liveliness.value}\n  liveliness_lease_duration:{t(q.liveliness_lease_duration)}\n"
        f"  avoid_ros_namespace_conventions: {str(q.avoid_ros_namespace_conventions).lower()}"
        for q in profiles
    )


_JAZZY_ORDER = ("version", "storage_identifier", "duration", "starting_time", "message_count", "topics_with_message_count",
                "compression_format", "compression_mode", "relative_file_paths", "files", "custom_data", "ros_distro")


def _humble_metadata(info: dict[str, Any]) -> dict[str, Any]:
    """Jazzy-style (version 9) bagfile information -> Humble's (version 5): QoS as a YAML string, fewer keys."""
    from rosbags.rosbag2.metadata import parse_qos

    topics = []
    for t in info["topics_with_message_count"]:
        m = t["topic_metadata"]
        topics.append({"topic_metadata": {"name": m["name"], "type": m["type"], "serialization_format": m["serialization_format"],
                                          "offered_qos_profiles": _humble_qos(parse_qos(m["offered_qos_profiles"]))},
                       "message_count": t["message_count"]})
    return {
        "version": 5,
        "storage_identifier": info["storage_identifier"],
        "duration": info["duration"],
        "starting_time": info["starting_time"],
        "message_count": info["message_count"],
        "topics_with_message_count": topics,
        "compression_format": info["compression_format"],
        "compression_mode": info["compression_mode"],
        "relative_file_paths": info["relative_file_paths"],
        "files": info["files"],
    }


def _merge_metadata(infos: list[dict[str, Any]]) -> dict[str, Any]:
    first = dict(infos[0])
    start = min(i["starting_time"]["nanoseconds_since_epoch"] for i in infos)
    end = max(i["starting_time"]["nanoseconds_since_epoch"] + i["duration"]["nanoseconds"] for i in infos)
    counts: dict[str, int] = {}
    topics: dict[str, dict] = {}
    for i in infos:
        for t in i["topics_with_message_count"]:
            name = t["topic_metadata"]["name"]
            topics.setdefault(name, t["topic_metadata"])
            counts[name] = counts.get(name, 0) + int(t["message_count"])
    first.update({
        "starting_time": {"nanoseconds_since_epoch": start},
        "duration": {"nanoseconds": end - start},
        "message_count": sum(int(i["message_count"]) for i in infos),
        "topics_with_message_count": [{"topic_metadata": topics[n], "message_count": counts[n]} for n in topics],
        "relative_file_paths": [p for i in infos for p in i["relative_file_paths"]],
        "files": [f for i in infos for f in i["files"]],
    })
    return first


def write_rosbags_bag(
    log: FlightLog,
    out_dir,
    *,
    version: int = 9,
    tree: str = "project",
    image_topic: str = "/star_camera/image",
    compressed: bool = False,
    parts: int = 1,
    latency_ns: int | tuple[int, int] = 0,
    imu_topic: str = "/imu",
    camera_info_topic: str = "/star_camera/camera_info",
    exposure_topic: str = "/star_camera/exposure",
    qos: str = "sensor_data",
    starfusion_extras: bool = True,
    seed: int = 0,
) -> BagWritten:
    """Write ``log``'s data as a rosbag2 directory ``out_dir`` (must not exist) with rosbags; -> BagWritten.

    version: 5 (Humble's metadata.yaml: QoS as a YAML string, no
    type_description_hash, custom_data or ros_distro; Humble typestore) or 9
    (Jazzy's, as rosbags writes it, ``ros_distro: jazzy``; Jazzy typestore).
    tree: "project" (/tf_static as in the log: body->star_camera, body->imu,
    IMU samples as in the log) or "base_link_flu" (REP 105: ``base_link`` FLU,
    ``base_link->imu_link`` a 90 deg yaw with the IMU samples rotated into
    imu_link axes, the camera through ``base_link->camera_mount->star_camera``;
    base_link_R_x = FRD_R_FLU @ body_R_x for each sensor).
    compressed: frames as sensor_msgs/CompressedImage PNG (format
    ``"mono16; png compressed "`` / ``"mono8; ..."``, as image_transport's
    compressed transport writes them) instead of sensor_msgs/Image.
    parts: split the recording into this many .mcap files at equal spans of
    log time (``<dir>_0.mcap``, ``<dir>_1.mcap``, ...; one metadata.yaml lists
    them all, counts summed); camera_info and /tf_static are recorded once,
    in the first part. Even ``parts=1`` names its file ``<dir>_0.mcap``, as
    ``ros2 bag record`` does.
    latency_ns: recorder latency added to each header stamp to make the MCAP
    log time: a constant, or a (min, max) range drawn per message (seeded),
    each topic's log times kept strictly increasing.
    qos: offered QoS of the sensor topics, "sensor_data" (best effort) or
    "reliable"; camera_info and /tf_static are reliable, transient local.
    starfusion_extras: also write what only starfusion's writer adds: the
    rolling shutter in the camera_info channel's metadata, and the log's MCAP
    metadata records (``starfusion``, ``starfusion.truth``) in the first
    part. False: a bag as a ROS 2 recorder writes it.
    """
    from rosbags.rosbag2 import StoragePlugin, Writer

    if version not in (5, 9):
        raise ValueError(f"version {version}: pass 5 (Humble) or 9 (Jazzy)")
    if tree not in TREES:
        raise ValueError(f"tree {tree!r}: pass one of {TREES}")
    if qos not in QOS:
        raise ValueError(f"qos {qos!r}: pass one of {QOS}")
    if parts < 1:
        raise ValueError("parts must be >= 1")
    out_dir = Path(out_dir)
    if out_dir.exists():
        raise FileExistsError(f"{out_dir} exists")
    store = _typestore(version)
    T = store.types
    rng = np.random.default_rng(seed)

    def stamp(t_ns: int):
        sec, nanosec = divmod(int(t_ns), NS)
        return T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)

    def header(t_ns: int, frame_id: str):
        return T["std_msgs/msg/Header"](stamp=stamp(t_ns), frame_id=frame_id)

    def vec3(v):
        return T["geometry_msgs/msg/Vector3"](x=float(v[0]), y=float(v[1]), z=float(v[2]))

    def quat(q_wxyz):
        return T["geometry_msgs/msg/Quaternion"](x=float(q_wxyz[1]), y=float(q_wxyz[2]), z=float(q_wxyz[3]), w=float(q_wxyz[0]))

    firsts = [ti.first_t_ns for ti in log.topics.values() if ti.first_t_ns is not None]
    t0 = int(min(firsts)) if firsts else int(log.imu.t_ns[0])

    # (topic, type, qos, channel metadata) and per topic the stamps and a message builder by index
    topics: dict[str, tuple[str, str, dict[str, str]]] = {}
    series: dict[str, tuple[np.ndarray, Callable[[int], Any]]] = {}

    def add(topic: str, msgtype: str, qos_kind: str, stamps, build: Callable[[int], Any], channel_md: dict | None = None) -> None:
        if len(stamps) == 0:
            return
        topics[topic] = (msgtype, qos_kind, channel_md or {})
        series[topic] = (np.asarray(stamps, dtype=np.int64), build)

    # -- /tf_static
    imu_frame = log.imu.frame_id
    ci = log.camera_info
    cam_frame = ci.frame_id if ci is not None else "star_camera"
    tfs, new_imu_R_imu = _transforms(log, tree, imu_frame, cam_frame)
    imu_frame_out = "imu_link" if tree == "base_link_flu" else imu_frame

    def tf_message(_k: int):
        out = []
        for parent, child, R, t in tfs:
            tr = T["geometry_msgs/msg/Transform"](translation=vec3(t), rotation=quat(quat_wxyz_from_R(R)))
            out.append(T["geometry_msgs/msg/TransformStamped"](header=header(t0, parent), child_frame_id=child, transform=tr))
        return T["tf2_msgs/msg/TFMessage"](transforms=out)

    if tfs:
        add("/tf_static", msgs.TF_MESSAGE, "latched", [t0], tf_message)

    # -- camera_info
    if ci is not None:
        K = np.asarray(ci.K, dtype=np.float64)

        def info_message(_k: int):
            return T["sensor_msgs/msg/CameraInfo"](
                header=header(t0, ci.frame_id), height=ci.height_px, width=ci.width_px, distortion_model=ci.distortion_model,
                d=np.asarray(ci.D, dtype=np.float64), k=K.ravel().copy(), r=np.eye(3).ravel(),
                p=np.hstack([K, np.zeros((3, 1))]).ravel(), binning_x=0, binning_y=0,
                roi=T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))

        add(camera_info_topic, msgs.CAMERA_INFO, "latched", [t0], info_message,
            ci.channel_metadata() if starfusion_extras else None)

    # -- IMU
    imu = log.imu
    accel = np.asarray(imu.accel_body_m_s2) @ new_imu_R_imu.T
    gyro = np.asarray(imu.gyro_body_rad_s) @ new_imu_R_imu.T
    zeros9 = np.zeros(9)

    def imu_message(k: int):
        return T["sensor_msgs/msg/Imu"](
            header=header(int(imu.t_ns[k]), imu_frame_out), orientation=quat((1.0, 0.0, 0.0, 0.0)),
            orientation_covariance=np.array([-1.0] + [0.0] * 8), angular_velocity=vec3(gyro[k]),
            angular_velocity_covariance=zeros9, linear_acceleration=vec3(accel[k]), linear_acceleration_covariance=zeros9)

    add(imu_topic, msgs.IMU, qos, imu.t_ns, imu_message)

    # -- frames (decoded in order, one at a time) and exposures
    frame_iter = iter(log.frames()) if log.n_frames else iter(())

    def frame_message(k: int):
        f = next(frame_iter)
        assert f.index == k and f.t_ns == int(log.frame_times_ns[k])
        img = np.ascontiguousarray(f.image)
        enc = "mono16" if img.dtype == np.uint16 else "mono8"
        if compressed:
            import cv2

            ok, png = cv2.imencode(".png", img)
            assert ok
            return T["sensor_msgs/msg/CompressedImage"](header=header(f.t_ns, f.frame_id), format=f"{enc}; png compressed ",
                                                        data=png.ravel())
        h, w = img.shape
        return T["sensor_msgs/msg/Image"](header=header(f.t_ns, f.frame_id), height=h, width=w, encoding=enc, is_bigendian=0,
                                          step=w * img.itemsize, data=img.astype(img.dtype.newbyteorder("<")).view(np.uint8).ravel())

    add(image_topic, msgs.COMPRESSED_IMAGE if compressed else msgs.IMAGE, qos, log.frame_times_ns, frame_message)
    exp_ok = np.flatnonzero(np.isfinite(log.frame_exposures_s))
    add(exposure_topic, msgs.EXPOSURE, qos, log.frame_times_ns[exp_ok],
        lambda k: T[msgs.EXPOSURE](header=header(int(log.frame_times_ns[exp_ok[k]]), cam_frame),
                                   exposure_s=float(log.frame_exposures_s[exp_ok[k]])))

    # -- GNSS, baro, truth
    g = log.gnss

    def gnss_message(k: int):
        status = T["sensor_msgs/msg/NavSatStatus"](status=int(g.status[k]), service=1)
        return T["sensor_msgs/msg/NavSatFix"](header=header(int(g.t_ns[k]), g.frame_id), status=status,
                                              latitude=float(g.latitude_deg[k]), longitude=float(g.longitude_deg[k]),
                                              altitude=float(g.altitude_m[k]),
                                              position_covariance=np.asarray(g.covariance_m2[k], dtype=np.float64).ravel().copy(),
                                              position_covariance_type=int(g.covariance_type[k]))

    add("/gps/fix", msgs.NAV_SAT_FIX, qos, g.t_ns, gnss_message)
    b = log.baro
    add("/baro", msgs.FLUID_PRESSURE, qos, b.t_ns,
        lambda k: T[msgs.FLUID_PRESSURE](header=header(int(b.t_ns[k]), b.frame_id), fluid_pressure=float(b.pressure_pa[k]),
                                         variance=float(b.variance_pa2[k])))
    tr = log.truth

    def truth_message(k: int):
        p = tr.position_ecef_m[k]
        return T[msgs.NAV_STATE](header=header(int(tr.t_ns[k]), "ecef"),
                                 position_ecef_m=T["geometry_msgs/msg/Point"](x=float(p[0]), y=float(p[1]), z=float(p[2])),
                                 velocity_ecef_m_s=vec3(tr.velocity_ecef_m_s[k]), ecef_q_body=quat(tr.ecef_quat_wxyz_body[k]),
                                 accel_bias_m_s2=vec3(tr.accel_bias_m_s2[k]), gyro_bias_rad_s=vec3(tr.gyro_bias_rad_s[k]))

    add("/truth/state", msgs.NAV_STATE, "reliable", tr.t_ns, truth_message)

    # -- every message by log time (the order a recorder writes them)
    order = list(topics)
    events = []
    for rank, topic in enumerate(order):
        stamps, _ = series[topic]
        for k, lt in enumerate(_latencies(rng, stamps, latency_ns)):
            events.append((int(lt), rank, k))
    events.sort()
    lo, hi = events[0][0], events[-1][0]
    bounds = [lo + (hi - lo) * (p + 1) // parts for p in range(parts - 1)]
    groups: list[list] = [[] for _ in range(parts)]
    for ev in events:
        groups[sum(ev[0] >= x for x in bounds)].append(ev)

    name = out_dir.name
    out_dir.mkdir(parents=True)
    staging = out_dir / ".staging"
    infos, files = [], []
    counts = {t: 0 for t in order}
    for p, group in enumerate(groups):
        part = staging / f"{name}_{p}"
        w = Writer(part, version=9, storage_plugin=StoragePlugin.MCAP)
        w.open()
        if p == 0 and starfusion_extras:
            for md_name, values in log.metadata.items():
                w.storage.bio.write(_mcap_metadata_record(md_name, dict(values)))
        conns = {}
        for topic in order:  # every part declares every topic, as rosbag2 does after a split
            msgtype, qos_kind, channel_md = topics[topic]
            plain = w.storage.add_connection
            if channel_md:
                w.storage.add_connection = _add_connection_with_metadata(w.storage, channel_md)
            try:
                conns[topic] = w.add_connection(topic, msgtype, typestore=store, offered_qos_profiles=_qos(qos_kind))
            finally:
                w.storage.add_connection = plain
        for lt, rank, k in group:
            topic = order[rank]
            msg = series[topic][1](k)
            w.write(conns[topic], lt, store.serialize_cdr(msg, topics[topic][0]))
            counts[topic] += 1
        w.close()
        info = yaml.safe_load((part / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        infos.append(info)
        target = out_dir / f"{name}_{p}.mcap"
        shutil.move(str(part / f"{name}_{p}.mcap"), target)
        files.append(target)
    shutil.rmtree(staging)

    info = _merge_metadata(infos)
    if version == 5:
        info = _humble_metadata(info)
    else:
        info["ros_distro"] = "jazzy"
        info["custom_data"] = None
        info = {k: info[k] for k in _JAZZY_ORDER}
        for t in info["topics_with_message_count"]:
            m = t["topic_metadata"]
            t["topic_metadata"] = {k: m[k] for k in ("name", "type", "serialization_format", "offered_qos_profiles",
                                                     "type_description_hash")}
    (out_dir / "metadata.yaml").write_text(yaml.safe_dump({"rosbag2_bagfile_information": info}, sort_keys=False))
    return BagWritten(out_dir, tuple(files), {t: topics[t][0] for t in order}, counts)

