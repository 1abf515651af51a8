"""The ROS 2 wire format over Zenoh, as pure functions (no I/O, no zenoh import).

Two formats (docs/ros2.md):

``rmw_zenoh`` (rmw_zenoh_cpp, Jazzy 0.2.4 and later, Kilted, Rolling)
    data key ``<domain>/<topic without leading slash>/<pkg>::msg::dds_::<Type>_/RIHS01_<hex>``;
    payload CDR little-endian with the encapsulation header ``00 01 00 00``; every sample
    carries a 33-byte attachment (int64 LE sequence number, int64 LE source timestamp in ns
    since the epoch, the byte 16, the publisher's 16-byte GID); graph discovery by
    liveliness tokens ``@ros2_lv/<domain>/<zid>/<nid>/<eid>/<kind>/<enclave>/<namespace>/
    <node>[/<topic>/<type>/<hash>/<qos>]`` with ``/`` inside a field written ``%``.

``ros2dds`` (zenoh-bridge-ros2dds, for ROS users on a DDS middleware)
    data key = the ROS name without the leading slash, the same CDR payload, no attachment,
    no type hash; the bridge's own route tokens ``@/<zid>/@ros2_lv/MP/<key>/<type>/<qos>``
    with ``/`` written ``§``.

Types, CDR (de)serialisation and RIHS01 type hashes (REP 2016) come from ``rosbags``'
typestore for ROS 2 Jazzy; the hashes of every type used here are the same in its
Kilted and Lyrical stores (a test checks).
"""

from __future__ import annotations

import re
import struct
from dataclasses import dataclass
from functools import lru_cache

from fleetlib.errors import BridgeError

FORMATS = ("rmw_zenoh", "ros2dds")
CDR_LE_HEADER = b"\x00\x01\x00\x00"          # CDR, little-endian, options 0
ATTACHMENT_SIZE = 33
GID_SIZE = 16
ADMIN_SPACE = "@ros2_lv"
SLASH_REPLACEMENT = "%"                       # rmw_zenoh's mangling of '/' inside a token field
DDS_BRIDGE_SLASH = "\u00a7"                   # zenoh-bridge-ros2dds writes '/' as '§'
MAX_DOMAIN_ID = 232                           # DDS's largest usable domain id; rmw_zenoh accepts the same

# Entity kinds of a liveliness token.
NODE, PUBLISHER, SUBSCRIPTION, SERVICE, CLIENT = "NN", "MP", "MS", "SS", "SC"

# rmw's QoS enums (rmw/types.h), as rmw_zenoh writes them into tokens.
RELIABLE, BEST_EFFORT = 1, 2
TRANSIENT_LOCAL, VOLATILE = 1, 2
KEEP_LAST, KEEP_ALL = 1, 2
# rmw_zenoh's defaults (its qos.cpp): a field equal to its default is written empty.
_ZENOH_DEFAULT = {"reliability": RELIABLE, "durability": VOLATILE, "history": KEEP_LAST, "depth": 42}
# DDS's enums (as zenoh-bridge-ros2dds writes them).
_DDS_RELIABILITY = {BEST_EFFORT: 0, RELIABLE: 1}
_DDS_DURABILITY = {VOLATILE: 0, TRANSIENT_LOCAL: 1}
_DDS_HISTORY = {KEEP_LAST: 0, KEEP_ALL: 1}

# ROS message types used by the bridge.
ODOMETRY = "nav_msgs/msg/Odometry"
IMAGE = "sensor_msgs/msg/Image"
POSE_COV = "geometry_msgs/msg/PoseWithCovarianceStamped"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
MARKER_ARRAY = "visualization_msgs/msg/MarkerArray"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
TWIST = "geometry_msgs/msg/Twist"
CLOCK = "rosgraph_msgs/msg/Clock"
TYPES = (ODOMETRY, IMAGE, POSE_COV, POSE_STAMPED, MARKER_ARRAY, TF_MESSAGE, TWIST, CLOCK)

_ROS_TOKEN = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


@dataclass(frozen=True)
class Qos:
    """The QoS a token advertises (deadline, lifespan and liveliness lease are infinite,
    liveliness automatic: rmw_zenoh's defaults)."""

    reliability: int = RELIABLE
    durability: int = VOLATILE
    history: int = KEEP_LAST
    depth: int = 10


DEFAULT_QOS = Qos()
TF_QOS = Qos(depth=100)            # tf2's TransformBroadcaster


@dataclass(frozen=True)
class Topic:
    """One ROS topic of the bridge: its name, type and QoS."""

    name: str                      # fully qualified, e.g. "/turtlebot1/odom"
    msgtype: str                   # e.g. "nav_msgs/msg/Odometry"
    qos: Qos = DEFAULT_QOS


# ---------------------------------------------------------------------------------------------
# Topic and frame names
# ---------------------------------------------------------------------------------------------

TF_TOPIC = Topic("/tf", TF_MESSAGE, TF_QOS)
CLOCK_TOPIC = Topic("/clock", CLOCK, Qos(depth=1))


def check_ros_name(name: str) -> str:
    """``name`` when it is a valid ROS name token (a letter or '_' first, then letters, digits
    or '_'); else BridgeError. Robot names become namespaces: '-' is a valid Zenoh chunk
    but not a ROS name."""
    if not isinstance(name, str) or not _ROS_TOKEN.match(name):
        raise BridgeError(f"{name!r} is not a valid ROS name (a letter or '_' first, then letters, digits or '_')")
    return name


def robot_topics(name: str) -> dict[str, Topic]:
    """The topics the bridge publishes for robot ``name`` (role -> Topic)."""
    n = check_ros_name(name)
    return {
        "odom": Topic(f"/{n}/odom", ODOMETRY),
        "image": Topic(f"/{n}/camera/image_raw", IMAGE),
        "depth": Topic(f"/{n}/camera/depth/image_raw", IMAGE),
        "pose": Topic(f"/{n}/pose", POSE_COV),
        "landmarks": Topic(f"/{n}/landmarks", MARKER_ARRAY),
        "merged_landmarks": Topic(f"/{n}/merged_landmarks", MARKER_ARRAY),
        "ground_truth": Topic(f"/{n}/ground_truth", POSE_STAMPED),
    }


def cmd_vel_topic(name: str) -> Topic:
    return Topic(f"/{check_ros_name(name)}/cmd_vel", TWIST)


MAP_FRAME = "map"


def odom_frame(name: str) -> str:
    return f"{name}/odom"


def base_frame(name: str) -> str:
    return f"{name}/base_link"


def camera_frame(name: str) -> str:
    return f"{name}/camera_optical"


def ros_frame(frame: str) -> str:
    """The TF frame of one of our map frames: "world" is ``map``; a robot's "<name>/start"
    frame is its odometry frame ``<name>/odom`` (both are anchored at the robot's start
    pose: odometry starts at (0, 0, 0) there, and so does the agent's map)."""
    if frame == "world":
        return MAP_FRAME
    if frame.endswith("/start"):
        return odom_frame(frame[: -len("/start")])
    return frame


# ---------------------------------------------------------------------------------------------
# Types, hashes, keys
# ---------------------------------------------------------------------------------------------


@lru_cache(maxsize=1)
def typestore():
    """rosbags' typestore for ROS 2 Jazzy (types, CDR, RIHS01)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


@lru_cache(maxsize=None)
def type_hash(msgtype: str) -> str:
    """The RIHS01 type hash (REP 2016) of ``msgtype``, e.g. ``RIHS01_9c45bf16...``."""
    return typestore().hash_rihs01(msgtype)


def dds_type_name(msgtype: str) -> str:
    """``nav_msgs/msg/Odometry`` -> ``nav_msgs::msg::dds_::Odometry_`` (the rmw type name)."""
    parts = msgtype.split("/")
    if len(parts) != 3 or not all(parts):
        raise BridgeError(f"{msgtype!r} is not a ROS type name like 'pkg/msg/Type'")
    pkg, kind, typ = parts
    return f"{pkg}::{kind}::dds_::{typ}_"


def check_domain(domain: int) -> int:
    if not isinstance(domain, int) or isinstance(domain, bool) or not 0 <= domain <= MAX_DOMAIN_ID:
        raise BridgeError(f"ROS domain id {domain!r} is out of range 0..{MAX_DOMAIN_ID}")
    return domain


def data_key(fmt: str, topic: Topic, domain: int = 0) -> str:
    """The Zenoh key expression of ``topic``'s samples in format ``fmt``."""
    name = topic.name.strip("/")
    if fmt == "rmw_zenoh":
        return f"{check_domain(domain)}/{name}/{dds_type_name(topic.msgtype)}/{type_hash(topic.msgtype)}"
    if fmt == "ros2dds":
        return name
    raise BridgeError(f"unknown format {fmt!r} (one of {', '.join(FORMATS)})")


# ---------------------------------------------------------------------------------------------
# Liveliness tokens
# ---------------------------------------------------------------------------------------------


def mangle(field: str) -> str:
    """A token field: every '/' written as '%', and an empty field as '%'."""
    return field.replace("/", SLASH_REPLACEMENT) if field else SLASH_REPLACEMENT


def qos_string(qos: Qos) -> str:
    """rmw_zenoh's QoS field ``rel:dur:hist,depth:dl_s,dl_ns:ls_s,ls_ns:liv,s,ns``, each
    value equal to rmw_zenoh's default left empty (deadline, lifespan, lease: infinite)."""

    def v(key: str, value: int) -> str:
        return "" if value == _ZENOH_DEFAULT[key] else str(value)

    return (f"{v('reliability', qos.reliability)}:{v('durability', qos.durability)}:"
            f"{v('history', qos.history)},{v('depth', qos.depth)}:,:,:,,")


@dataclass(frozen=True)
class NodeId:
    """Who the bridge is on the ROS graph: one node of one Zenoh session."""

    zid: str                       # the ROS-side session's Zenoh id (str(session.info.zid()))
    domain: int = 0
    name: str = "mrslam_bridge"
    namespace: str = "/"
    enclave: str = "/"
    nid: int = 0


def node_token(node: NodeId) -> str:
    check_ros_name(node.name)
    return "/".join((ADMIN_SPACE, str(check_domain(node.domain)), node.zid, str(node.nid), str(node.nid), NODE,
                     mangle(node.enclave), mangle(node.namespace), mangle(node.name)))


def endpoint_token(node: NodeId, eid: int, kind: str, topic: Topic) -> str:
    """The token of one publisher (MP) or subscription (MS) of ``node``."""
    if kind not in (PUBLISHER, SUBSCRIPTION):
        raise BridgeError(f"endpoint kind {kind!r}: the bridge has publishers (MP) and subscriptions (MS)")
    return "/".join((ADMIN_SPACE, str(check_domain(node.domain)), node.zid, str(node.nid), str(eid), kind,
                     mangle(node.enclave), mangle(node.namespace), mangle(node.name), mangle(topic.name),
                     dds_type_name(topic.msgtype), type_hash(topic.msgtype), qos_string(topic.qos)))


def dds_bridge_token(zid: str, kind: str, topic: Topic) -> str:
    """A zenoh-bridge-ros2dds route token ``@/<zid>/@ros2_lv/<MP|MS>/<key>/<type>/<qos>``
    (``/`` written ``§``; QoS ``<keyless>:<rel>:<dur>:<hist>,<depth>:typehash=...;`` with
    DDS's enums, as the bridge's liveliness_mgt.rs writes them)."""
    if kind not in (PUBLISHER, SUBSCRIPTION):
        raise BridgeError(f"endpoint kind {kind!r}: MP or MS")
    q = topic.qos
    qos = (f":{_DDS_RELIABILITY[q.reliability]}:{_DDS_DURABILITY[q.durability]}:"
           f"{_DDS_HISTORY[q.history]},{q.depth}:typehash={type_hash(topic.msgtype)};")
    return "/".join(("@", zid, ADMIN_SPACE, kind, topic.name.strip("/").replace("/", DDS_BRIDGE_SLASH),
                     topic.msgtype.replace("/", DDS_BRIDGE_SLASH), qos))


def gid(token: str) -> bytes:
    """A publisher's 16-byte GID as rmw_zenoh derives it: XXH3-128 of its liveliness token,
    the low 64 bits then the high 64 bits, each little-endian."""
    import xxhash

    return xxhash.xxh3_128_intdigest(token.encode()).to_bytes(16, "little")


# ---------------------------------------------------------------------------------------------
# Attachment and CDR
# ---------------------------------------------------------------------------------------------


def attachment(seq: int, stamp_ns: int, gid_: bytes) -> bytes:
    """The 33-byte rmw_zenoh attachment (zenoh-ext serialisation of (int64, int64, u8[16]))."""
    if len(gid_) != GID_SIZE:
        raise BridgeError(f"a GID has {GID_SIZE} bytes, not {len(gid_)}")
    return struct.pack("<qqB", seq, stamp_ns, GID_SIZE) + bytes(gid_)


def parse_attachment(data: bytes | None) -> tuple[int, int, bytes]:
    """(sequence number, source timestamp ns, GID) of an attachment; BridgeError if malformed."""
    if data is None:
        raise BridgeError("no attachment (rmw_zenoh samples carry a 33-byte attachment)")
    data = bytes(data)
    if len(data) != ATTACHMENT_SIZE:
        raise BridgeError(f"attachment of {len(data)} bytes, expected {ATTACHMENT_SIZE}")
    seq, stamp_ns, n = struct.unpack_from("<qqB", data)
    if n != GID_SIZE:
        raise BridgeError(f"attachment GID length byte {n}, expected {GID_SIZE}")
    return seq, stamp_ns, data[17:]


def cdr_encode(msg, msgtype: str) -> bytes:
    """CDR little-endian bytes (with the 4-byte header) of a rosbags message object."""
    return bytes(typestore().serialize_cdr(msg, msgtype))


def cdr_decode(data: bytes, msgtype: str):
    """A rosbags message object from CDR bytes; BridgeError for anything malformed."""
    data = bytes(data)
    if len(data) < 4 or data[:2] not in (b"\x00\x00", b"\x00\x01"):
        raise BridgeError(f"{msgtype}: not CDR (header {data[:4].hex() or 'missing'})")
    try:
        return typestore().deserialize_cdr(data, msgtype)
    except Exception as e:  # noqa: BLE001 - rosbags raises struct/index/value errors on bad bytes
        raise BridgeError(f"{msgtype}: undecodable CDR ({type(e).__name__}: {e})") from None
