"""ROS 2 message definitions (``ros2msg``) for the flight-log topics.

The texts are the field lists of the ROS 2 (Humble and later) interface files,
with short comments. ``full_text(name)`` concatenates a type with everything it
depends on exactly the way rosbag2's MCAP storage plugin does (root text first,
then each dependency depth-first behind a line of 80 ``=`` and a
``MSG: pkg/Type`` line), so Foxglove, rosbag2 and ``mcap_ros2`` read them.

``starfusion_msgs/msg/NavState`` and ``starfusion_msgs/msg/Exposure`` are
starfusion's own types; docs/flight_log.md documents them.
"""

from __future__ import annotations

import re

SEPARATOR = "=" * 80

# Field lists match ros2/common_interfaces and ros2/rcl_interfaces; the CDR
# layout follows from the field order alone, so comments may differ.
DEFINITIONS: dict[str, str] = {
    "builtin_interfaces/msg/Time": """\
# Time since the POSIX epoch (UTC), split into seconds and nanoseconds.
int32 sec
uint32 nanosec
""",
    "std_msgs/msg/Header": """\
# Standard metadata for higher-level stamped data types.
builtin_interfaces/Time stamp
string frame_id
""",
    "geometry_msgs/msg/Vector3": """\
float64 x
float64 y
float64 z
""",
    "geometry_msgs/msg/Point": """\
float64 x
float64 y
float64 z
""",
    "geometry_msgs/msg/Quaternion": """\
# Orientation as a quaternion, in x, y, z, w order.
float64 x 0
float64 y 0
float64 z 0
float64 w 1
""",
    "geometry_msgs/msg/Transform": """\
# Pose of a child frame in its parent frame.
Vector3 translation
Quaternion rotation
""",
    "geometry_msgs/msg/TransformStamped": """\
# header.frame_id is the parent frame; child_frame_id the child.
std_msgs/Header header
string child_frame_id
Transform transform
""",
    "tf2_msgs/msg/TFMessage": """\
geometry_msgs/TransformStamped[] transforms
""",
    "geometry_msgs/msg/Pose": """\
# A pose in free space: position and orientation.
Point position
Quaternion orientation
""",
    "geometry_msgs/msg/PoseWithCovariance": """\
# A pose with its uncertainty. Row-major 6x6 covariance of
# (x, y, z, rotation about X axis, rotation about Y axis, rotation about Z axis).
Pose pose
float64[36] covariance
""",
    "geometry_msgs/msg/Twist": """\
# Velocity in free space: linear and angular parts.
Vector3 linear
Vector3 angular
""",
    "geometry_msgs/msg/TwistWithCovariance": """\
# A twist with its uncertainty. Row-major 6x6 covariance of
# (x, y, z, rotation about X axis, rotation about Y axis, rotation about Z axis).
Twist twist
float64[36] covariance
""",
    "nav_msgs/msg/Odometry": """\
# An estimate of a position and velocity in free space.
# The pose is in the frame header.frame_id; the twist in child_frame_id.
std_msgs/Header header
string child_frame_id
geometry_msgs/PoseWithCovariance pose
geometry_msgs/TwistWithCovariance twist
""",
    "sensor_msgs/msg/Imu": """\
# Accelerations in m/s^2 (not g), rotational velocity in rad/s.
# A covariance of all zeros means unknown; element 0 = -1 means no estimate.
std_msgs/Header header

geometry_msgs/Quaternion orientation
float64[9] orientation_covariance # Row major about x, y, z axes

geometry_msgs/Vector3 angular_velocity
float64[9] angular_velocity_covariance # Row major about x, y, z axes

geometry_msgs/Vector3 linear_acceleration
float64[9] linear_acceleration_covariance # Row major x, y z
""",
    "sensor_msgs/msg/Image": """\
# An uncompressed image; (0, 0) is the top-left corner.
std_msgs/Header header # stamp = acquisition time, frame_id = optical frame
uint32 height # number of rows
uint32 width # number of columns
string encoding # e.g. mono8, mono16
uint8 is_bigendian
uint32 step # full row length in bytes
uint8[] data # size is (step * rows)
""",
    "sensor_msgs/msg/CompressedImage": """\
std_msgs/Header header # stamp = acquisition time, frame_id = optical frame
string format # jpeg, png, ...
uint8[] data
""",
    "sensor_msgs/msg/RegionOfInterest": """\
uint32 x_offset
uint32 y_offset
uint32 height
uint32 width
bool do_rectify
""",
    "sensor_msgs/msg/CameraInfo": """\
# Meta information for a camera; K[0] == 0 means uncalibrated.
std_msgs/Header header
uint32 height
uint32 width
string distortion_model # plumb_bob: d = (k1, k2, t1, t2, k3)
float64[] d
float64[9] k # 3x3 row-major matrix
float64[9] r # 3x3 row-major matrix
float64[12] p # 3x4 row-major matrix
uint32 binning_x
uint32 binning_y
RegionOfInterest roi
""",
    "sensor_msgs/msg/NavSatStatus": """\
int8 STATUS_NO_FIX =  -1        # unable to fix position
int8 STATUS_FIX =      0        # unaugmented fix
int8 STATUS_SBAS_FIX = 1        # with satellite-based augmentation
int8 STATUS_GBAS_FIX = 2        # with ground-based augmentation

int8 status

uint16 SERVICE_GPS =     1
uint16 SERVICE_GLONASS = 2
uint16 SERVICE_COMPASS = 4      # includes BeiDou.
uint16 SERVICE_GALILEO = 8

uint16 service
""",
    "sensor_msgs/msg/NavSatFix": """\
# Navigation satellite fix, WGS 84 reference ellipsoid.
std_msgs/Header header
NavSatStatus status
float64 latitude # degrees, positive north
float64 longitude # degrees, positive east
float64 altitude # m above the WGS 84 ellipsoid (NaN if unavailable)
float64[9] position_covariance # m^2, East North Up, row-major

uint8 COVARIANCE_TYPE_UNKNOWN = 0
uint8 COVARIANCE_TYPE_APPROXIMATED = 1
uint8 COVARIANCE_TYPE_DIAGONAL_KNOWN = 2
uint8 COVARIANCE_TYPE_KNOWN = 3

uint8 position_covariance_type
""",
    "sensor_msgs/msg/FluidPressure": """\
# Single pressure reading; for fluid (e.g. air) pressure.
std_msgs/Header header # stamp = time of the reading; frame_id = the sensor's frame
float64 fluid_pressure # absolute pressure reading in Pascals
float64 variance # 0 is interpreted as variance unknown
""",
    "starfusion_msgs/msg/NavState": """\
# Simulator ground truth of the vehicle body state (starfusion docs/flight_log.md).
# ECEF = ITRS with WGS84 axes; body = the IMU axes.
std_msgs/Header header # stamp = sensor time (POSIX UTC); frame_id = "ecef"
geometry_msgs/Point position_ecef_m # body origin in ECEF, m
geometry_msgs/Vector3 velocity_ecef_m_s # body-origin velocity in ECEF, m/s
geometry_msgs/Quaternion ecef_q_body # rotation mapping body vectors to ECEF (x, y, z, w)
geometry_msgs/Vector3 accel_bias_m_s2 # accelerometer bias, body axes, m/s^2
geometry_msgs/Vector3 gyro_bias_rad_s # gyro bias, body axes, rad/s
""",
    "starfusion_msgs/msg/Exposure": """\
# Exposure of one star-camera frame (starfusion docs/flight_log.md).
std_msgs/Header header # stamp = mid-exposure, equal to the frame's stamp
float64 exposure_s # exposure (integration) time, s
""",
}

IMU = "sensor_msgs/msg/Imu"
IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
NAV_SAT_FIX = "sensor_msgs/msg/NavSatFix"
FLUID_PRESSURE = "sensor_msgs/msg/FluidPressure"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
NAV_STATE = "starfusion_msgs/msg/NavState"
EXPOSURE = "starfusion_msgs/msg/Exposure"
ODOMETRY = "nav_msgs/msg/Odometry"

_PRIMITIVES = {
    "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16",
    "uint16", "int32", "uint32", "int64", "uint64", "string", "wstring",
}
# Same rule as rosbag2's message_definition_cache: the first token of a line.
_FIELD_TYPE = re.compile(r"(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+")


def canonical_name(name: str) -> str:
    """``pkg/Type`` or ``pkg/msg/Type`` -> ``pkg/msg/Type``."""
    parts = name.split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    return name


def _dependencies(name: str) -> list[str]:
    package = name.split("/")[0]
    deps = []
    for m in _FIELD_TYPE.finditer(DEFINITIONS[name]):
        t = m.group(1)
        if t in _PRIMITIVES:
            continue
        deps.append(t if "/" in t else f"{package}/{t}")
    # rosbag2 keeps them in a std::set, i.e. sorted
    return sorted(set(deps))


def full_text(name: str) -> str:
    """The concatenated definition of ``name`` and its dependencies, rosbag2 style."""
    name = canonical_name(name)
    if name not in DEFINITIONS:
        raise KeyError(f"no built-in ROS 2 definition for {name}")
    parts: list[str] = []
    seen = {name}

    def append(datatype: str, written_as: str) -> None:
        if parts:
            parts.append(f"\n{SEPARATOR}\nMSG: {written_as}\n")
        parts.append(DEFINITIONS[datatype])
        for dep in _dependencies(datatype):
            if dep not in seen:
                seen.add(dep)
                append(canonical_name(dep), dep)

    append(name, name)
    return "".join(parts)


def qos_profile_yaml(transient_local: bool = False) -> str:
    """``offered_qos_profiles`` channel metadata in the form rosbag2 (Humble) writes.

    reliable, keep-all history and infinite durations; ``/tf_static`` is
    transient-local so late subscribers of ``ros2 bag play`` still get it.
    """
    infinite = "    sec: 9223372036\n    nsec: 854775807\n"
    return (
        "- history: 3\n"
        "  depth: 0\n"
        "  reliability: 1\n"
        f"  durability: {1 if transient_local else 2}\n"
        f"  deadline:\n{infinite}"
        f"  lifespan:\n{infinite}"
        "  liveliness: 1\n"
        f"  liveliness_lease_duration:\n{infinite}"
        "  avoid_ros_namespace_conventions: false"
    )
