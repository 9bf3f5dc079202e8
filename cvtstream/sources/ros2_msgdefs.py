"""ROS 2 message definitions, concatenated the way rosbag2 stores them in MCAP schemas.

Writers need the full text (main definition, then one ``MSG: pkg/Type`` block per dependency) so
that any ROS 2 tool can decode the logs we write without the message packages installed.
Comments are left out; the field lists, constants and defaults are those of ROS 2 Humble.
"""

from __future__ import annotations

_SEP = "=" * 80 + "\n"


def _join(main: str, *deps: tuple[str, str]) -> str:
    """Main definition followed by ``MSG:`` blocks, as rosbag2's ``msgdef`` concatenation."""
    parts = [main]
    for name, text in deps:
        parts.append(f"{_SEP}MSG: {name}\n{text}")
    return "".join(parts)


_TIME = "int32 sec\nuint32 nanosec\n"
_HEADER = "builtin_interfaces/Time stamp\nstring frame_id\n"
_POINT = "float64 x\nfloat64 y\nfloat64 z\n"
_VECTOR3 = "float64 x\nfloat64 y\nfloat64 z\n"
_QUATERNION = "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n"
_POSE = "geometry_msgs/Point position\ngeometry_msgs/Quaternion orientation\n"
_TRANSFORM = "geometry_msgs/Vector3 translation\ngeometry_msgs/Quaternion rotation\n"
_TWIST = "geometry_msgs/Vector3 linear\ngeometry_msgs/Vector3 angular\n"
_POINT_FIELD = (
    "uint8 INT8    = 1\n"
    "uint8 UINT8   = 2\n"
    "uint8 INT16   = 3\n"
    "uint8 UINT16  = 4\n"
    "uint8 INT32   = 5\n"
    "uint8 UINT32  = 6\n"
    "uint8 FLOAT32 = 7\n"
    "uint8 FLOAT64 = 8\n"
    "string name\n"
    "uint32 offset\n"
    "uint8  datatype\n"
    "uint32 count\n"
)
_NAV_SAT_STATUS = (
    "int8 STATUS_NO_FIX =  -1\n"
    "int8 STATUS_FIX =      0\n"
    "int8 STATUS_SBAS_FIX = 1\n"
    "int8 STATUS_GBAS_FIX = 2\n"
    "int8 status\n"
    "uint16 SERVICE_GPS =     1\n"
    "uint16 SERVICE_GLONASS = 2\n"
    "uint16 SERVICE_COMPASS = 4\n"
    "uint16 SERVICE_GALILEO = 8\n"
    "uint16 service\n"
)

_D_TIME = ("builtin_interfaces/Time", _TIME)
_D_HEADER = ("std_msgs/Header", _HEADER)

POINTCLOUD2 = _join(
    "std_msgs/Header header\n"
    "uint32 height\n"
    "uint32 width\n"
    "sensor_msgs/PointField[] fields\n"
    "bool is_bigendian\n"
    "uint32 point_step\n"
    "uint32 row_step\n"
    "uint8[] data\n"
    "bool is_dense\n",
    _D_HEADER,
    _D_TIME,
    ("sensor_msgs/PointField", _POINT_FIELD),
)

POSE_STAMPED = _join(
    "std_msgs/Header header\ngeometry_msgs/Pose pose\n",
    _D_HEADER,
    _D_TIME,
    ("geometry_msgs/Pose", _POSE),
    ("geometry_msgs/Point", _POINT),
    ("geometry_msgs/Quaternion", _QUATERNION),
)

TF_MESSAGE = _join(
    "geometry_msgs/TransformStamped[] transforms\n",
    (
        "geometry_msgs/TransformStamped",
        "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/Transform transform\n",
    ),
    _D_HEADER,
    _D_TIME,
    ("geometry_msgs/Transform", _TRANSFORM),
    ("geometry_msgs/Vector3", _VECTOR3),
    ("geometry_msgs/Quaternion", _QUATERNION),
)

ODOMETRY = _join(
    "std_msgs/Header header\n"
    "string child_frame_id\n"
    "geometry_msgs/PoseWithCovariance pose\n"
    "geometry_msgs/TwistWithCovariance twist\n",
    _D_HEADER,
    _D_TIME,
    ("geometry_msgs/PoseWithCovariance", "geometry_msgs/Pose pose\nfloat64[36] covariance\n"),
    ("geometry_msgs/Pose", _POSE),
    ("geometry_msgs/Point", _POINT),
    ("geometry_msgs/Quaternion", _QUATERNION),
    ("geometry_msgs/TwistWithCovariance", "geometry_msgs/Twist twist\nfloat64[36] covariance\n"),
    ("geometry_msgs/Twist", _TWIST),
    ("geometry_msgs/Vector3", _VECTOR3),
)

NAV_SAT_FIX = _join(
    "std_msgs/Header header\n"
    "sensor_msgs/NavSatStatus status\n"
    "float64 latitude\n"
    "float64 longitude\n"
    "float64 altitude\n"
    "float64[9] position_covariance\n"
    "uint8 COVARIANCE_TYPE_UNKNOWN = 0\n"
    "uint8 COVARIANCE_TYPE_APPROXIMATED = 1\n"
    "uint8 COVARIANCE_TYPE_DIAGONAL_KNOWN = 2\n"
    "uint8 COVARIANCE_TYPE_KNOWN = 3\n"
    "uint8 position_covariance_type\n",
    _D_HEADER,
    _D_TIME,
    ("sensor_msgs/NavSatStatus", _NAV_SAT_STATUS),
)

MSGDEFS: dict[str, str] = {
    "sensor_msgs/msg/PointCloud2": POINTCLOUD2,
    "geometry_msgs/msg/PoseStamped": POSE_STAMPED,
    "tf2_msgs/msg/TFMessage": TF_MESSAGE,
    "nav_msgs/msg/Odometry": ODOMETRY,
    "sensor_msgs/msg/NavSatFix": NAV_SAT_FIX,
}
"""Schema name (as written in MCAP ``Schema.name``) -> concatenated definition text."""
