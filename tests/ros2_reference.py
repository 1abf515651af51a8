"""An independent reading of the ROS 2 formats, for the bridge's tests.

Written from the format descriptions (REP 2016 for type hashes, the ROS 2 interface
definitions, issue 14's description of rmw_zenoh's keys, attachment and liveliness tokens);
it shares no code with ``ros2_bridge``. No ROS 2 installation exists on the test machines,
so these, ``rosbags``, ``mcap-ros2-support`` and zenoh-ext's serializer are what the
bridge is checked against.
"""

from __future__ import annotations

import hashlib
import json
import struct

# RIHS01 values as published: Twist from issue 14; the others as they appear in rmw_zenoh
# data keys of running ROS 2 Jazzy systems.
PUBLISHED_RIHS01 = {
    "geometry_msgs/msg/Twist": "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a",
    "nav_msgs/msg/Odometry": "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0",
    "tf2_msgs/msg/TFMessage": "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087",
    "sensor_msgs/msg/Image": "RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47",
}
ISSUE_CMD_VEL_KEY = ("0/turtlebot1/cmd_vel/geometry_msgs::msg::dds_::Twist_/"
                     "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a")

# ---------------------------------------------------------------------------------------------
# REP 2016: the RIHS01 hash is SHA-256 of the JSON of the type description (default values
# removed), separators ", " and ": ", referenced types sorted by name.
# ---------------------------------------------------------------------------------------------
_FIELD_TYPE_ID = {"nested": 1, "int8": 2, "uint8": 3, "int16": 4, "uint16": 5, "int32": 6, "uint32": 7,
                  "int64": 8, "uint64": 9, "float32": 10, "float64": 11, "longdouble": 12, "char": 13,
                  "wchar": 14, "bool": 15, "byte": 16, "octet": 16, "string": 17, "wstring": 18}
_ARRAY, _BOUNDED_SEQ, _UNBOUNDED_SEQ = 48, 96, 144


def _field_type(node):
    from rosbags.typesys.store import Nodetype

    kind, arg = node
    if kind == Nodetype.BASE:
        name, bound = arg
        if name in ("string", "wstring") and bound:
            return (21 if name == "string" else 22), 0, bound, ""
        return _FIELD_TYPE_ID[name], 0, 0, ""
    if kind == Nodetype.NAME:
        return 1, 0, 0, arg
    sub, n = arg
    tid, _, sc, nested = _field_type(sub)
    if kind == Nodetype.ARRAY:
        return tid + _ARRAY, n, sc, nested
    return (tid + _BOUNDED_SEQ, n, sc, nested) if n else (tid + _UNBOUNDED_SEQ, 0, sc, nested)


def _description(store, typename: str) -> dict:
    fields = []
    for name, node in store.fielddefs[typename][1]:
        tid, cap, sc, nested = _field_type(node)
        fields.append({"name": name, "type": {"type_id": tid, "capacity": cap, "string_capacity": sc,
                                              "nested_type_name": nested}})
    if not fields:
        fields.append({"name": "structure_needs_at_least_one_member",
                       "type": {"type_id": 3, "capacity": 0, "string_capacity": 0, "nested_type_name": ""}})
    return {"type_name": typename, "fields": fields}


def rihs01(store, typename: str) -> str:
    """REP 2016's hash of ``typename``, from the field definitions of a rosbags typestore."""
    seen: set[str] = set()
    todo = [typename]
    while todo:
        for f in _description(store, todo.pop())["fields"]:
            n = f["type"]["nested_type_name"]
            if n and n not in seen:
                seen.add(n)
                todo.append(n)
    doc = {"type_description": _description(store, typename),
           "referenced_type_descriptions": [_description(store, r) for r in sorted(seen)]}
    text = json.dumps(doc, separators=(", ", ": "), ensure_ascii=True)
    return "RIHS01_" + hashlib.sha256(text.encode("utf-8")).hexdigest()


# ---------------------------------------------------------------------------------------------
# Message definitions (ROS 2 interface files, comments and defaults left out) for
# mcap-ros2-support's decoder.
# ---------------------------------------------------------------------------------------------
MSG = {
    "builtin_interfaces/Time": "int32 sec\nuint32 nanosec",
    "std_msgs/Header": "builtin_interfaces/Time stamp\nstring frame_id",
    "geometry_msgs/Vector3": "float64 x\nfloat64 y\nfloat64 z",
    "geometry_msgs/Point": "float64 x\nfloat64 y\nfloat64 z",
    "geometry_msgs/Quaternion": "float64 x\nfloat64 y\nfloat64 z\nfloat64 w",
    "geometry_msgs/Pose": "geometry_msgs/Point position\ngeometry_msgs/Quaternion orientation",
    "geometry_msgs/Twist": "geometry_msgs/Vector3 linear\ngeometry_msgs/Vector3 angular",
    "geometry_msgs/PoseWithCovariance": "geometry_msgs/Pose pose\nfloat64[36] covariance",
    "geometry_msgs/TwistWithCovariance": "geometry_msgs/Twist twist\nfloat64[36] covariance",
    "nav_msgs/Odometry": ("std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/PoseWithCovariance pose\n"
                          "geometry_msgs/TwistWithCovariance twist"),
    "sensor_msgs/Image": ("std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\n"
                          "uint32 step\nuint8[] data"),
}
_DEPENDS = {
    "geometry_msgs/Twist": ["geometry_msgs/Vector3"],
    "nav_msgs/Odometry": ["std_msgs/Header", "builtin_interfaces/Time", "geometry_msgs/PoseWithCovariance",
                          "geometry_msgs/Pose", "geometry_msgs/Point", "geometry_msgs/Quaternion",
                          "geometry_msgs/TwistWithCovariance", "geometry_msgs/Twist", "geometry_msgs/Vector3"],
    "sensor_msgs/Image": ["std_msgs/Header", "builtin_interfaces/Time"],
}


def schema_text(name: str) -> str:
    """The concatenated ``ros2msg`` schema text of ``name`` (e.g. "nav_msgs/Odometry")."""
    sep = "\n" + "=" * 80 + "\n"
    return MSG[name] + "".join(f"{sep}MSG: {d}\n{MSG[d]}" for d in _DEPENDS.get(name, []))


def decoder(name: str):
    """mcap-ros2-support's CDR decoder of ``name``."""
    from mcap_ros2._dynamic import generate_dynamic

    return generate_dynamic(name, schema_text(name))[name]


def twist_cdr(vx: float, wz: float) -> bytes:
    """A Twist in CDR by hand: the header 00 01 00 00, then six float64 little-endian."""
    return b"\x00\x01\x00\x00" + struct.pack("<6d", vx, 0.0, 0.0, 0.0, 0.0, wz)


# ---------------------------------------------------------------------------------------------
# rmw_zenoh: attachment and liveliness tokens
# ---------------------------------------------------------------------------------------------


def attachment(seq: int, stamp_ns: int, gid: bytes) -> bytes:
    """33 bytes: int64 LE sequence number, int64 LE timestamp (ns), the byte 16, the GID."""
    return struct.pack("<q", seq) + struct.pack("<q", stamp_ns) + bytes([16]) + gid


def parse_token(token: str) -> dict:
    """Fields of ``@ros2_lv/<domain>/<zid>/<nid>/<eid>/<kind>/<enclave>/<namespace>/<node>
    [/<topic>/<type>/<hash>/<qos>]``, '%' read back as '/'."""
    parts = token.split("/")
    assert parts[0] == "@ros2_lv", token
    names = ["domain", "zid", "nid", "eid", "kind", "enclave", "namespace", "node", "topic", "type", "hash", "qos"]
    d = dict(zip(names, parts[1:]))
    for f in ("enclave", "namespace", "node", "topic"):
        if f in d:
            d[f] = d[f].replace("%", "/")
    assert len(parts) in (9, 13), token
    return d
