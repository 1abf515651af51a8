"""Our messages (``fleetlib.msgs``) as ROS 2 messages, and a ROS Twist as our CmdVel (pure).

Frames (docs/ros2.md): ``map`` is the simulator's world frame; each robot has
``<name>/odom`` (its odometry frame: origin and axes at its start pose, where odometry reads
(0, 0, 0)), ``<name>/base_link`` and ``<name>/camera_optical`` (z forward, x right, y down,
at the camera's mount height). ``/tf`` carries map -> <name>/odom (the start pose from the
fleet file), <name>/odom -> <name>/base_link (odometry) and <name>/base_link ->
<name>/camera_optical. An agent's map frame is "world" (known initial pose), shown in
``map``, or "<name>/start", which is the same rigid frame as ``<name>/odom``.

Stamps are simulated time (``/clock`` carries it: run ROS tools with ``use_sim_time``),
unless the caller passes a stamp (the bridge's ``--stamps wall``).

Landmark covariance ellipses: the 95 % region of a 2-D Gaussian N(mu, Sigma) is
(x - mu)^T Sigma^-1 (x - mu) <= chi2_2(0.95) = -2 ln 0.05 = 5.991; with the eigen-
decomposition Sigma = V diag(l1, l2) V^T its semi-axes are sqrt(5.991 l_i) along the
eigenvectors (Thrun, Burgard & Fox, Probabilistic Robotics, section 3.2 on the Gaussian;
the chi-square quantile of a 2-D Gaussian's Mahalanobis distance). A ``CYLINDER`` marker
of diameters 2 sqrt(5.991 l_i), yawed along the major eigenvector, draws it exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Callable, Iterable

import numpy as np

from fleetlib import keys, msgs
from fleetlib.errors import BridgeError

from . import wire

CHI2_2_95 = -2.0 * math.log(0.05)             # 5.991: chi-square quantile, 2 DOF, 95 %
ELLIPSE_HEIGHT_M = 0.01
MEAN_DIAMETER_M = 0.05
LABEL_HEIGHT_M = 0.12
LABEL_Z_M = 0.15
# Marker colours (r, g, b, a): a robot's own map, a merged map.
OWN_COLOR = (1.0, 0.55, 0.0, 0.45)
MERGED_COLOR = (0.1, 0.8, 0.2, 0.45)
# base_link -> camera_optical rotation (roll -90 deg, yaw -90 deg): quaternion x, y, z, w
OPTICAL_Q = (-0.5, 0.5, -0.5, 0.5)


# ---------------------------------------------------------------------------------------------
# Building rosbags message objects with defaults
# ---------------------------------------------------------------------------------------------

_NUMPY = {"bool": np.bool_, "byte": np.uint8, "octet": np.uint8, "char": np.uint8, "int8": np.int8,
          "uint8": np.uint8, "int16": np.int16, "uint16": np.uint16, "int32": np.int32, "uint32": np.uint32,
          "int64": np.int64, "uint64": np.uint64, "float32": np.float32, "float64": np.float64}


def _factory(node) -> Callable[[], object]:
    """A zero-argument callable giving a field's default value."""
    from rosbags.typesys.store import Nodetype

    kind, arg = node
    if kind == Nodetype.BASE:
        name = arg[0]
        v = "" if name in ("string", "wstring") else (False if name == "bool" else (0.0 if name.startswith("float") else 0))
        return lambda: v
    if kind == Nodetype.NAME:
        return lambda: _shared_default(arg)
    sub, n = arg
    if sub[0] == Nodetype.BASE and sub[1][0] in _NUMPY:
        dtype, size = _NUMPY[sub[1][0]], (n if kind == Nodetype.ARRAY else 0)
        return lambda: np.zeros(size, dtype=dtype)
    item = _factory(sub)
    return (lambda: [item() for _ in range(n)]) if kind == Nodetype.ARRAY else list


@lru_cache(maxsize=None)
def _plan(msgtype: str):
    ts = wire.typestore()
    _, defs = ts.fielddefs[msgtype]
    return ts.types[msgtype], tuple((name, _factory(node)) for name, node in defs)


@lru_cache(maxsize=None)
def _shared_default(msgtype: str):
    """One default instance per nested type, shared by every message that leaves the field
    unset (messages are built once and only serialised, never changed)."""
    return make(msgtype)


def make(msgtype: str, **fields):
    """A rosbags message object of ``msgtype``; fields not given take ROS defaults (0, '', [],
    the identity quaternion). Do not modify the result (defaults are shared)."""
    cls, plan = _plan(msgtype)
    if msgtype == "geometry_msgs/msg/Quaternion":
        fields.setdefault("w", 1.0)                  # the identity (the .msg's default)
    values = {name: (fields.pop(name) if name in fields else factory()) for name, factory in plan}
    if fields:
        raise TypeError(f"{msgtype} has no field(s) {', '.join(fields)}")
    return cls(**values)


def time_msg(t: float):
    """builtin_interfaces/Time of ``t`` seconds (negative stamps clamp to 0)."""
    ns = max(int(round(float(t) * 1e9)), 0)
    return make("builtin_interfaces/msg/Time", sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def header(t: float, frame_id: str):
    return make("std_msgs/msg/Header", stamp=time_msg(t), frame_id=frame_id)


def yaw_quaternion(theta: float):
    return make("geometry_msgs/msg/Quaternion", x=0.0, y=0.0, z=math.sin(theta / 2.0), w=math.cos(theta / 2.0))


def _xyt(pose: Iterable[float]) -> tuple[float, float, float]:
    p = [float(v) for v in pose]
    if len(p) != 3:
        raise BridgeError(f"a planar pose is [x, y, theta], got {len(p)} numbers")
    return p[0], p[1], p[2]


def planar_pose(pose: Iterable[float], z: float = 0.0):
    x, y, th = _xyt(pose)
    return make("geometry_msgs/msg/Pose", position=make("geometry_msgs/msg/Point", x=x, y=y, z=z),
                orientation=yaw_quaternion(th))


def planar_transform(t: float, parent: str, child: str, pose: Iterable[float]):
    x, y, th = _xyt(pose)
    return make("geometry_msgs/msg/TransformStamped", header=header(t, parent), child_frame_id=child,
                transform=make("geometry_msgs/msg/Transform",
                               translation=make("geometry_msgs/msg/Vector3", x=x, y=y, z=0.0),
                               rotation=yaw_quaternion(th)))


def covariance6(cov3) -> np.ndarray:
    """ROS's 6x6 pose covariance (x, y, z, rot x, rot y, rot z; row-major) of a planar
    [x, y, theta] covariance; z, roll and pitch are exactly known (0)."""
    c = np.asarray(cov3, dtype=float)
    if c.shape != (3, 3):
        raise BridgeError(f"pose covariance must be 3x3, got shape {c.shape}")
    out = np.zeros((6, 6))
    idx = (0, 1, 5)
    for i, a in enumerate(idx):
        for j, b in enumerate(idx):
            out[a, b] = c[i, j]
    return out.reshape(36)


# ---------------------------------------------------------------------------------------------
# One message each
# ---------------------------------------------------------------------------------------------


def odometry(name: str, m: msgs.Odom, t: float):
    """nav_msgs/Odometry: pose in <name>/odom, twist (v along x, w about z) in <name>/base_link."""
    twist = make("geometry_msgs/msg/Twist", linear=make("geometry_msgs/msg/Vector3", x=float(m.twist[0])),
                 angular=make("geometry_msgs/msg/Vector3", z=float(m.twist[1])))
    return make(wire.ODOMETRY, header=header(t, wire.odom_frame(name)), child_frame_id=wire.base_frame(name),
                pose=make("geometry_msgs/msg/PoseWithCovariance", pose=planar_pose(m.pose)),
                twist=make("geometry_msgs/msg/TwistWithCovariance", twist=twist))


def tf_of_odom(name: str, m: msgs.Odom, t: float, start_pose: Iterable[float] | None, mount_height_m: float):
    """tf2_msgs/TFMessage: map -> <name>/odom (when the start pose is known),
    <name>/odom -> <name>/base_link, <name>/base_link -> <name>/camera_optical."""
    tfs = []
    if start_pose is not None:
        tfs.append(planar_transform(t, wire.MAP_FRAME, wire.odom_frame(name), start_pose))
    tfs.append(planar_transform(t, wire.odom_frame(name), wire.base_frame(name), m.pose))
    qx, qy, qz, qw = OPTICAL_Q
    tfs.append(make("geometry_msgs/msg/TransformStamped", header=header(t, wire.base_frame(name)),
                    child_frame_id=wire.camera_frame(name),
                    transform=make("geometry_msgs/msg/Transform",
                                   translation=make("geometry_msgs/msg/Vector3", z=float(mount_height_m)),
                                   rotation=make("geometry_msgs/msg/Quaternion", x=qx, y=qy, z=qz, w=qw))))
    return make(wire.TF_MESSAGE, transforms=tfs)


def images(name: str, m: msgs.Camera, t: float):
    """sensor_msgs/Image rgb8 and 32FC1 (float32 metres, little-endian) in <name>/camera_optical."""
    if m.encoding != "rgb8" or m.depth_dtype != "float32":
        raise BridgeError(f"camera encoding {m.encoding!r}/{m.depth_dtype!r}: the bridge knows rgb8/float32")
    h = header(t, wire.camera_frame(name))
    rgb = make(wire.IMAGE, header=h, height=m.height, width=m.width, encoding="rgb8", is_bigendian=0,
               step=m.width * 3, data=np.frombuffer(m.rgb, dtype=np.uint8))
    depth = make(wire.IMAGE, header=h, height=m.height, width=m.width, encoding="32FC1", is_bigendian=0,
                 step=m.width * 4, data=np.frombuffer(m.depth, dtype=np.uint8))
    return rgb, depth


def pose_with_covariance(m: msgs.PoseEstimate, t: float):
    return make(wire.POSE_COV, header=header(t, wire.ros_frame(m.frame)),
                pose=make("geometry_msgs/msg/PoseWithCovariance", pose=planar_pose(m.pose),
                          covariance=covariance6(m.pose_cov)))


def ground_truth(m: msgs.Truth, t: float):
    return make(wire.POSE_STAMPED, header=header(t, wire.MAP_FRAME), pose=planar_pose(m.pose))


def ellipse(cov2) -> tuple[float, float, float]:
    """(major diameter, minor diameter, yaw of the major axis) of the 95 % ellipse of a 2x2
    covariance (module docstring). The eigen-decomposition of [[a, b], [b, c]] in closed form:
    l = (a + c)/2 +- sqrt(((a - c)/2)^2 + b^2), the major axis at 0.5 atan2(2b, a - c)."""
    c = np.asarray(cov2, dtype=float)
    if c.shape != (2, 2):
        raise BridgeError(f"landmark covariance must be 2x2, got shape {c.shape}")
    a, b, d = float(c[0, 0]), 0.5 * float(c[0, 1] + c[1, 0]), float(c[1, 1])
    mid, r = 0.5 * (a + d), math.hypot(0.5 * (a - d), b)
    l1, l2 = max(mid + r, 0.0), max(mid - r, 0.0)
    yaw = 0.5 * math.atan2(2.0 * b, a - d)
    return 2.0 * math.sqrt(CHI2_2_95 * l1), 2.0 * math.sqrt(CHI2_2_95 * l2), yaw


def _color(rgba):
    r, g, b, a = rgba
    return make("std_msgs/msg/ColorRGBA", r=r, g=g, b=b, a=a)


def landmark_markers(frame: str, landmarks: list[msgs.LandmarkEstimate], t: float, color=OWN_COLOR):
    """visualization_msgs/MarkerArray: DELETEALL, then per landmark its 95 % covariance
    ellipse (ns "cov95", CYLINDER), its mean (ns "mean", SPHERE) and its id (ns "id", TEXT)."""
    M = wire.typestore().types["visualization_msgs/msg/Marker"]
    fid = wire.ros_frame(frame)
    h = header(t, fid)
    out = [make("visualization_msgs/msg/Marker", header=h, action=M.DELETEALL)]
    for lm in landmarks:
        if len(lm.mean) != 2:
            raise BridgeError(f"landmark {lm.id}: mean must be [x, y], got {len(lm.mean)} numbers")
        mx, my = float(lm.mean[0]), float(lm.mean[1])
        major, minor, yaw = ellipse(lm.cov)
        out.append(make("visualization_msgs/msg/Marker", header=h, ns="cov95", id=int(lm.id), type=M.CYLINDER,
                        action=M.ADD, pose=planar_pose((mx, my, yaw)),
                        scale=make("geometry_msgs/msg/Vector3", x=major, y=minor, z=ELLIPSE_HEIGHT_M),
                        color=_color(color)))
        out.append(make("visualization_msgs/msg/Marker", header=h, ns="mean", id=int(lm.id), type=M.SPHERE,
                        action=M.ADD, pose=planar_pose((mx, my, 0.0)),
                        scale=make("geometry_msgs/msg/Vector3", x=MEAN_DIAMETER_M, y=MEAN_DIAMETER_M,
                                   z=MEAN_DIAMETER_M),
                        color=_color(color[:3] + (1.0,))))
        out.append(make("visualization_msgs/msg/Marker", header=h, ns="id", id=int(lm.id), type=M.TEXT_VIEW_FACING,
                        action=M.ADD, pose=planar_pose((mx, my, 0.0), z=LABEL_Z_M),
                        scale=make("geometry_msgs/msg/Vector3", z=LABEL_HEIGHT_M),
                        color=_color((1.0, 1.0, 1.0, 1.0)), text=str(int(lm.id))))
    return make(wire.MARKER_ARRAY, markers=out)


def clock(t: float):
    return make(wire.CLOCK, clock=time_msg(t))


def twist_of_cmd(m: msgs.CmdVel):
    return make(wire.TWIST, linear=make("geometry_msgs/msg/Vector3", x=float(m.linear)),
                angular=make("geometry_msgs/msg/Vector3", z=float(m.angular)))


def cmd_of_twist(twist, stamp: float) -> msgs.CmdVel:
    """Our CmdVel of a ROS Twist: linear.x and angular.z (a differential drive ignores the
    other four components). BridgeError for non-finite values; limits are the simulator's
    to enforce (it drops, never clamps)."""
    v, w = float(twist.linear.x), float(twist.angular.z)
    if not (math.isfinite(v) and math.isfinite(w)):
        raise BridgeError(f"Twist with non-finite velocity ({v}, {w})")
    return msgs.CmdVel(stamp=float(stamp), linear=v, angular=w)


# ---------------------------------------------------------------------------------------------
# A key and its payload -> ROS messages
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Out:
    topic: wire.Topic
    msg: object
    stamp: float                     # the header stamp used (s)


class Translator:
    """Which ROS messages a fleet sample becomes (shared by the bridge and the bag export).

    ``start_poses``: robot -> its start pose in the world frame (the fleet file's), for
    map -> <name>/odom; ``include_cmd_vel``: translate robot/<name>/cmd_vel too (the bag
    export; the live bridge receives cmd_vel from ROS instead).
    """

    def __init__(self, start_poses: dict[str, list[float]], *, mount_height_m: float = 0.30,
                 include_cmd_vel: bool = False) -> None:
        self.start_poses = {n: [float(v) for v in p] for n, p in start_poses.items()}
        self.mount_height_m = float(mount_height_m)
        self.include_cmd_vel = include_cmd_vel
        self._topics: dict[str, dict[str, wire.Topic]] = {}
        self._kinds: dict[str, dict[str, str]] = {}

    def topics(self, name: str) -> dict[str, wire.Topic]:
        t = self._topics.get(name)
        if t is None:
            t = self._topics[name] = wire.robot_topics(name)
        return t

    def _kind(self, key: str) -> tuple[str | None, str | None]:
        """(robot, kind) of a fleet key: kind one of odom, camera, pose, map, merged, cmd_vel,
        truth; (None, None) for keys the bridge does not carry."""
        name = keys.robot_of(key)
        if name is None:
            return None, None
        kinds = self._kinds.get(name)
        if kinds is None:
            kinds = self._kinds[name] = {keys.odom(name): "odom", keys.camera(name): "camera", keys.pose(name): "pose",
                                         keys.map_(name): "map", keys.merged(name): "merged",
                                         keys.cmd_vel(name): "cmd_vel", keys.truth(name): "truth"}
        return name, kinds.get(key)

    def roles(self, key: str) -> list[wire.Topic]:
        """The ROS topics ``key``'s samples become ([] for keys the bridge does not carry)."""
        if key == keys.SIM_CLOCK:
            return [wire.CLOCK_TOPIC]
        name, kind = self._kind(key)
        if kind is None:
            return []
        try:
            t = self.topics(name)
        except BridgeError:
            return []
        return {"odom": [t["odom"], wire.TF_TOPIC], "camera": [t["image"], t["depth"]], "pose": [t["pose"]],
                "map": [t["landmarks"]], "merged": [t["merged_landmarks"]], "truth": [t["ground_truth"]],
                "cmd_vel": [wire.cmd_vel_topic(name)] if self.include_cmd_vel else []}[kind]

    def translate(self, key: str, data: bytes, stamp: float | None = None,
                  wanted: Callable[[wire.Topic], bool] | None = None) -> list[Out]:
        """The ROS messages of one sample. MessageError/BridgeError for a malformed payload.
        ``wanted(topic)`` False skips a topic (nobody subscribes); ``stamp`` overrides the
        message's simulated stamp."""
        topics = [t for t in self.roles(key) if wanted is None or wanted(t)]
        if not topics:
            return []
        if key == keys.SIM_CLOCK:
            m = msgs.decode(data, msgs.Clock)
            return [Out(wire.CLOCK_TOPIC, clock(m.stamp), m.stamp)]
        name, kind = self._kind(key)
        t_ = self.topics(name)
        out: list[Out] = []
        if kind == "truth":
            m = msgs.decode(data, msgs.Truth)
            s = m.stamp if stamp is None else stamp
            out.append(Out(t_["ground_truth"], ground_truth(m, s), s))
        elif kind == "odom":
            m = msgs.decode(data, msgs.Odom)
            s = m.stamp if stamp is None else stamp
            for tp in topics:
                if tp is wire.TF_TOPIC:
                    out.append(Out(tp, tf_of_odom(name, m, s, self.start_poses.get(name), self.mount_height_m), s))
                else:
                    out.append(Out(tp, odometry(name, m, s), s))
        elif kind == "camera":
            m = msgs.decode(data, msgs.Camera)
            s = m.stamp if stamp is None else stamp
            rgb, depth = images(name, m, s)
            out += [Out(tp, rgb if tp == t_["image"] else depth, s) for tp in topics]
        elif kind == "pose":
            m = msgs.decode(data, msgs.PoseEstimate)
            s = m.stamp if stamp is None else stamp
            out.append(Out(t_["pose"], pose_with_covariance(m, s), s))
        elif kind == "map":
            m = msgs.decode(data, msgs.Map)
            s = m.stamp if stamp is None else stamp
            out.append(Out(t_["landmarks"], landmark_markers(m.frame, m.landmarks, s, OWN_COLOR), s))
        elif kind == "merged":
            m = msgs.decode(data, msgs.Merged)
            s = m.stamp if stamp is None else stamp
            out.append(Out(t_["merged_landmarks"], landmark_markers(m.frame, m.landmarks, s, MERGED_COLOR), s))
        elif kind == "cmd_vel":
            m = msgs.decode(data, msgs.CmdVel)
            out.append(Out(topics[0], twist_of_cmd(m), m.stamp if stamp is None else stamp))
        return out
