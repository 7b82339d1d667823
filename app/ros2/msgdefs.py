"""The ROS 2 message definitions this project writes into MCAP files and reads back, as ROS 2
stores them in a bag's schema records (`ros2msg`: the type's .msg text, then each type it uses
after a line of 80 '=' and `MSG: pkg/Type`). Written out here, not read from an installed ROS,
so that the lab writes and reads ROS 2 bags without the `ros` extra (mcap-ros2-support is pure
Python). The texts are those of ROS 2's common_interfaces, comments dropped."""

from __future__ import annotations

POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
ODOMETRY = "nav_msgs/msg/Odometry"
TWIST = "geometry_msgs/msg/Twist"
DIAGNOSTIC_ARRAY = "diagnostic_msgs/msg/DiagnosticArray"

_SEP = "=" * 80

_TEXTS = {
    "builtin_interfaces/Time": "int32 sec\nuint32 nanosec\n",
    "std_msgs/Header": "builtin_interfaces/Time stamp\nstring frame_id\n",
    "geometry_msgs/Point": "float64 x\nfloat64 y\nfloat64 z\n",
    "geometry_msgs/Quaternion": "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n",
    "geometry_msgs/Vector3": "float64 x\nfloat64 y\nfloat64 z\n",
    "geometry_msgs/Pose": "geometry_msgs/Point position\ngeometry_msgs/Quaternion orientation\n",
    "geometry_msgs/Twist": "geometry_msgs/Vector3 linear\ngeometry_msgs/Vector3 angular\n",
    "geometry_msgs/PoseStamped": "std_msgs/Header header\ngeometry_msgs/Pose pose\n",
    "geometry_msgs/PoseWithCovariance": "geometry_msgs/Pose pose\nfloat64[36] covariance\n",
    "geometry_msgs/TwistWithCovariance": "geometry_msgs/Twist twist\nfloat64[36] covariance\n",
    "nav_msgs/Odometry": (
        "std_msgs/Header header\nstring child_frame_id\n"
        "geometry_msgs/PoseWithCovariance pose\ngeometry_msgs/TwistWithCovariance twist\n"
    ),
    "diagnostic_msgs/KeyValue": "string key\nstring value\n",
    "diagnostic_msgs/DiagnosticStatus": (
        "byte OK=0\nbyte WARN=1\nbyte ERROR=2\nbyte STALE=3\n"
        "byte level\nstring name\nstring message\nstring hardware_id\n"
        "diagnostic_msgs/KeyValue[] values\n"
    ),
    "diagnostic_msgs/DiagnosticArray": (
        "std_msgs/Header header\ndiagnostic_msgs/DiagnosticStatus[] status\n"
    ),
}

_USES = {
    "geometry_msgs/PoseStamped": (
        "std_msgs/Header", "builtin_interfaces/Time", "geometry_msgs/Pose",
        "geometry_msgs/Point", "geometry_msgs/Quaternion",
    ),
    "geometry_msgs/Twist": ("geometry_msgs/Vector3",),
    "nav_msgs/Odometry": (
        "std_msgs/Header", "builtin_interfaces/Time", "geometry_msgs/PoseWithCovariance",
        "geometry_msgs/Pose", "geometry_msgs/Point", "geometry_msgs/Quaternion",
        "geometry_msgs/TwistWithCovariance", "geometry_msgs/Twist", "geometry_msgs/Vector3",
    ),
    "diagnostic_msgs/DiagnosticArray": (
        "std_msgs/Header", "builtin_interfaces/Time", "diagnostic_msgs/DiagnosticStatus",
        "diagnostic_msgs/KeyValue",
    ),
}  # fmt: skip


def definition(datatype: str) -> str:
    """The schema text of `pkg/msg/Type` as a ROS 2 bag stores it."""
    short = datatype.replace("/msg/", "/")
    parts = [_TEXTS[short]]
    for used in _USES[short]:
        parts.append(f"{_SEP}\nMSG: {used}\n{_TEXTS[used]}")
    return "".join(parts)
