"""Every message schema on the bus, in one place (contract: docs/interfaces.md, "Messages").

Each payload is a msgpack map with ``schema`` ("Name/1") and ``stamp`` (simulation
time, s). Decoding is strict about types (msgspec Structs) and tolerant of extra
fields (the contract may be extended). ``decode`` raises ``MessageError`` for
anything that is not a well-formed, finite message of the expected schema;
receivers count it, log it once per sender and drop it.
"""

from __future__ import annotations

import math
from typing import Any

import msgspec

from .errors import MessageError


class Msg(msgspec.Struct, kw_only=True):
    schema: str = ""
    stamp: float = 0.0

    SCHEMA = ""  # overridden per class

    def __post_init__(self) -> None:
        if not self.schema:
            self.schema = type(self).SCHEMA


class Odom(Msg, kw_only=True):
    SCHEMA = "Odom/1"
    pose: list[float]          # [x, y, theta] in the odometry frame (starts at 0, 0, 0)
    twist: list[float]         # [v m/s, w rad/s]
    seq: int = 0


class Camera(Msg, kw_only=True):
    SCHEMA = "Camera/1"
    width: int
    height: int
    rgb: bytes                 # rgb8, row-major, height*width*3
    depth: bytes               # float32 metres, height*width
    fx: float
    fy: float
    cx: float
    cy: float
    encoding: str = "rgb8"
    depth_dtype: str = "float32"
    frame: int = 0             # frame counter (lockstep)
    odom_pose: list[float] | None = None  # odometry pose at the instant of the image


class CmdVel(Msg, kw_only=True):
    SCHEMA = "CmdVel/1"
    linear: float
    angular: float


class Detection(msgspec.Struct, kw_only=True, omit_defaults=True):
    range: float
    bearing: float
    id: int | None = None      # a landmark id ...
    robot: str | None = None   # ... or a robot's name
    pixels: int | None = None


class Detections(Msg, kw_only=True):
    SCHEMA = "Detections/1"
    detections: list[Detection]
    odom_pose: list[float] | None = None  # odometry pose at the instant of the detections
    # extension: the robot's SLAM frame and map-from-odometry transform (its SLAM pose composed
    # with its odometry pose's inverse, at its last filter step), so that peers can place it
    map_frame: str | None = None
    map_from_odom: list[float] | None = None


class Landmarks(Msg, kw_only=True):
    SCHEMA = "Landmarks/1"
    ids: list[int]
    version: int
    frame: str = ""
    revision: int = -1   # extension: version of the posterior the agent serves now (-1: not announced)
    fused: int = -1      # extension: the sum of the posterior versions its latest merged map fused (-1: none)


class LandmarkEstimate(msgspec.Struct, kw_only=True):
    id: int
    mean: list[float]
    cov: list[list[float]]


class Map(Msg, kw_only=True):
    SCHEMA = "Map/1"
    frame: str
    pose: list[float]
    pose_cov: list[list[float]]
    landmarks: list[LandmarkEstimate]


class PoseEstimate(Msg, kw_only=True):
    """robot/<name>/pose: the agent's estimate after a filter step (extension of the contract)."""

    SCHEMA = "PoseEstimate/1"
    frame: str
    pose: list[float]
    pose_cov: list[list[float]]
    odom_pose: list[float] | None = None


class AgentStats(Msg, kw_only=True):
    """robot/<name>/stats: counters and timings of an agent (extension of the contract)."""

    SCHEMA = "AgentStats/1"
    robot: str
    steps: int = 0
    landmarks: int = 0
    detections: int = 0
    gated: int = 0                      # measurements rejected by the Mahalanobis gate
    odom_resets: int = 0
    out_of_order: int = 0               # detections older than the odometry already used
    dropped: dict[str, int] = {}
    update_ms_per_measurement: dict[str, float] = {}  # landmark id -> mean update time (Table 4.3)
    step_ms_median: float = 0.0
    merges: int = 0
    merge_rejections: int = 0
    bytes_exchanged: int = 0
    restored_from_checkpoint: bool = False
    # the end of a run waits until every agent's merge has caught up (fleet.settle):
    revision: int = -1                  # the revision of the posterior this agent serves now
    posterior_current: bool = False     # that posterior includes the latest step
    merge_rounds: int = -1              # merge rounds completed (-1: merging is off)
    merge_seen: dict[str, int] = {}     # last round: the revision each robot announced (own included)
    merge_held: dict[str, int] = {}     # last round: the revision of each posterior it merged (own included)
    merge_due: list[str] = []           # last round: linked peers whose announced revision it does not hold
    merge_cpu_s: float = 0.0            # CPU seconds spent in merge rounds so far (slam.merge_cpu_budget)
    adoptions: int = 0                  # peers' fresher consensus maps taken instead of a round (merger.fusion.adopt_merged)
    turns_left: int = 0                 # merge rounds left to the member whose turn it was (slam.merge_turns)
    views_adopted: int = 0              # adoptions that were the computing member's view of this robot (exact)
    backlog_s: float = 0.0              # the newest input received minus the filter's last step, simulated seconds
    peers_followed: int = 0             # peers whose detections it follows now (near ones; robot_agent.peer_feed)
    beacons_sent: int = 0               # beacons published (robot/<name>/beacon)


class PeerPose(msgspec.Struct, kw_only=True):
    name: str
    pose: list[float]


class Merged(Msg, kw_only=True):
    SCHEMA = "Merged/1"
    frame: str
    pose: list[float]
    pose_cov: list[list[float]]
    landmarks: list[LandmarkEstimate]
    merged_with: list[str]
    T_self_peer: dict[str, list[float]]
    peer_poses: dict[str, list[float]] = {}
    bytes_exchanged: int = 0
    # extensions (defaults keep old decoders and old senders working):
    excluded: dict[str, str] = {}      # robots whose posterior is held but not fused -> reason
    versions: dict[str, int] = {}      # posterior version of every fused origin (self included)
    links: list[list[str]] = []        # [a, b]: fused maps sharing >= 2 landmarks (a chain merges the rest)
    links_complete: bool = True        # False: `links` is a spanning forest of those pairs (a large group)
    adopted_from: str = ""             # the peer whose consensus this is, re-expressed (merger.fusion.adopt_merged)
    scales: dict[str, float] = {}      # fused map -> the scale it was fused at (slam.merge_scale_sd); {}: rigid


class SparseMatrix(msgspec.Struct, kw_only=True):
    rows: list[int]
    cols: list[int]
    vals: list[float]
    shape: list[int] | None = None


class Posterior(Msg, kw_only=True):
    SCHEMA = "Posterior/1"
    frame: str
    ids: list[int]
    omega: SparseMatrix
    xi: list[float]
    mu: list[float]
    robot: str = ""
    version: int = 0
    # extension: world-frame maps, [start x, start y, heading variance]: how well the robot's
    # start pose pins the map's heading (robot_agent.anchoring); null when not known
    anchor: list[float] | None = None


class PackedPosterior(Msg, kw_only=True):
    """The posterior as agents exchange it (``robot/<name>/posterior?form=packed``, a contract
    extension; merger.packed has the layout): Omega's upper triangle as 2x2 / 3x2 blocks,
    values in ``dtype`` ("f4" or "f8"), the exact mean ``mu`` in float64; xi is Omega mu.
    Every array is little-endian, byte-shuffled and zlib-compressed."""

    SCHEMA = "PackedPosterior/1"
    frame: str
    robot: str = ""
    version: int = 0
    landmarks: int                     # N: the state is 3 + 2N
    links: int                         # off-diagonal blocks of the upper triangle
    dtype: str = "f4"
    ids: bytes                         # int64 x N
    mu: bytes                          # float64 x (3 + 2N)
    counts: bytes                      # uint32 x (N + 1): links of each block row
    cols: bytes                        # uint32 x links: block column of each link, rising per row
    vals: bytes                        # dtype x (6 + 3N + 6 per pose link + 4 per landmark link)
    anchor: list[float] | None = None  # as Posterior.anchor


class FrameAck(Msg, kw_only=True):
    """Lockstep: an agent has consumed camera frame ``frame`` of its robot."""

    SCHEMA = "FrameAck/1"
    frame: int
    # Optional: the command to apply from this frame on. The simulator applies it together
    # with the ack, so that a lockstep run is reproducible (a separate cmd_vel may arrive
    # after the ack, one step late: Zenoh does not order different keys).
    linear: float | None = None
    angular: float | None = None


class Clock(Msg, kw_only=True):
    SCHEMA = "Clock/1"
    real_time_factor: float = 0.0
    step: int = 0


class SimStatus(Msg, kw_only=True):
    """The simulator's health (``sim/status``, ~1 Hz): drop counters, lockstep stalls."""

    SCHEMA = "SimStatus/1"
    real_time_factor: float = 0.0
    dropped: dict[str, int] = {}       # key expression -> malformed/hostile messages dropped
    robots: list[str] = []
    lockstep: bool = False
    stalls: int = 0                    # lockstep waits that hit the stall timeout
    alive: list[str] = []              # robots with a live agent (liveliness token)
    step: int = 0
    # contact events the physics saw (debounced): {"robot_robot": n, "robot_world": m}, and
    # per robot; a robot pushed along a wall is one event
    collisions: dict[str, int] = {}
    collisions_per_robot: dict[str, int] = {}
    # the first CONTACT_EVENTS_IN_STATUS contact events: {"t", "kind", "a", "b", "robots":
    # {name: [x, y, theta, v, w]}} (true pose and driven twist of each robot as it began)
    contact_events: list[dict] = []


class Truth(Msg, kw_only=True):
    SCHEMA = "Truth/1"
    pose: list[float]


class WorldLandmark(msgspec.Struct, kw_only=True):
    id: int
    color: list[float]
    position: list[float]


class WorldRobot(msgspec.Struct, kw_only=True):
    name: str
    pose: list[float]
    marker_color: list[float] | None = None


class World(Msg, kw_only=True):
    SCHEMA = "World/1"
    landmarks: list[WorldLandmark]
    robots: list[WorldRobot]
    walls: list[list[list[float]]] = []
    obstacles: list[dict[str, list[float]]] = []


_ENCODER = msgspec.msgpack.Encoder()
_DECODERS: dict[type, msgspec.msgpack.Decoder] = {}


def encode(msg: Msg) -> bytes:
    """Encode a message to msgpack bytes."""
    return _ENCODER.encode(msg)


_PLAIN = (int, str, bytes, bool, type(None))


def _non_finite(obj: Any) -> tuple[str, float] | None:
    """(path, value) of the first non-finite number in ``obj``, None when all are finite. The
    path is built only on the way back from a failure, not for every element checked."""
    if isinstance(obj, float):
        return None if math.isfinite(obj) else ("", obj)
    if isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            tv = type(v)
            if tv is float:
                if not math.isfinite(v):
                    return f"[{i}]", v
            elif tv not in _PLAIN and (bad := _non_finite(v)) is not None:
                return f"[{i}]{bad[0]}", bad[1]
    elif isinstance(obj, dict):
        for k, v in obj.items():
            if (bad := _non_finite(v)) is not None:
                return f".{k}{bad[0]}", bad[1]
    elif isinstance(obj, msgspec.Struct):
        for f in obj.__struct_fields__:
            if (bad := _non_finite(getattr(obj, f))) is not None:
                return f".{f}{bad[0]}", bad[1]
    return None


def _check_len(values: list | None, n: int, what: str) -> None:
    if values is not None and len(values) != n:
        raise MessageError(f"{what}: expected {n} numbers, got {len(values)}")


def validate(msg: Msg) -> Msg:
    """Semantic checks beyond types: finiteness, lengths, sizes. Raises MessageError."""
    bad = _non_finite(msg)
    if bad is not None:
        raise MessageError(f"{bad[0].lstrip('.')}: non-finite number {bad[1]!r}")
    if isinstance(msg, Odom):
        _check_len(msg.pose, 3, "pose")
        _check_len(msg.twist, 2, "twist")
    elif isinstance(msg, Camera):
        if not (0 < msg.width <= 8192 and 0 < msg.height <= 8192):
            raise MessageError(f"camera size {msg.width}x{msg.height} out of range")
        if len(msg.rgb) != msg.width * msg.height * 3:
            raise MessageError("rgb: size does not match width*height*3")
        if len(msg.depth) != msg.width * msg.height * 4:
            raise MessageError("depth: size does not match width*height float32")
        if msg.fx <= 0 or msg.fy <= 0:
            raise MessageError("camera focal lengths must be > 0")
        _check_len(msg.odom_pose, 3, "odom_pose")
    elif isinstance(msg, Detections):
        for i, d in enumerate(msg.detections):
            if (d.id is None) == (d.robot is None):
                raise MessageError(f"detections[{i}]: exactly one of id or robot is required")
            if d.range < 0:
                raise MessageError(f"detections[{i}].range: negative range {d.range}")
            if abs(d.bearing) > 2 * math.pi:
                raise MessageError(f"detections[{i}].bearing: {d.bearing} is not an angle in radians")
        _check_len(msg.odom_pose, 3, "odom_pose")
    elif isinstance(msg, (Map, Merged)):
        _check_len(msg.pose, 3, "pose")
    elif isinstance(msg, Posterior):
        n = 3 + 2 * len(msg.ids)
        if len(msg.xi) != n or len(msg.mu) != n:
            raise MessageError(f"posterior: xi/mu must have {n} entries for {len(msg.ids)} landmarks")
        o = msg.omega
        if not (len(o.rows) == len(o.cols) == len(o.vals)):
            raise MessageError("posterior.omega: rows, cols and vals differ in length")
        if any((r < 0 or r >= n) for r in o.rows) or any((c < 0 or c >= n) for c in o.cols):
            raise MessageError("posterior.omega: index out of range")
    elif isinstance(msg, Truth):
        _check_len(msg.pose, 3, "pose")
    return msg


def decode(data: bytes, cls: type[Msg]) -> Msg:
    """Decode and validate bytes as ``cls``; raise MessageError on anything wrong."""
    dec = _DECODERS.get(cls)
    if dec is None:
        dec = _DECODERS[cls] = msgspec.msgpack.Decoder(cls)
    try:
        msg = dec.decode(data)
    except (msgspec.DecodeError, msgspec.ValidationError, TypeError, ValueError) as e:
        raise MessageError(f"{cls.SCHEMA}: {e}") from None
    if msg.schema != cls.SCHEMA:
        raise MessageError(f"schema {msg.schema!r} where {cls.SCHEMA!r} was expected")
    return validate(msg)


class _SchemaOnly(msgspec.Struct):
    schema: str = ""


_SCHEMA_DECODER = msgspec.msgpack.Decoder(_SchemaOnly)


def schema_of(data: bytes) -> str:
    """The ``schema`` field of a payload ("" when it has none or is not a msgpack map)."""
    try:
        return _SCHEMA_DECODER.decode(data).schema
    except (msgspec.DecodeError, msgspec.ValidationError, TypeError, ValueError):
        return ""


def decode_any(data: bytes) -> dict:
    """Decode any msgpack map, for inspection tools (fleet echo). Raises MessageError."""
    try:
        obj = msgspec.msgpack.decode(data)
    except (msgspec.DecodeError, ValueError) as e:
        raise MessageError(str(e)) from None
    if not isinstance(obj, dict):
        raise MessageError("payload is not a msgpack map")
    return obj
