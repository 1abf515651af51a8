"""`fleet ros2 [FLEET]`: the fleet as ROS 2 topics, and ROS 2 Twists as the robots' cmd_vel.

Two Zenoh sessions, both opened by ``fleetlib.bus`` (multicast scouting off, loopback
unless told otherwise):

- the *fleet* session, a peer beside the fleet: it connects to ``--fleet-connect`` (default:
  the fleet file's ``network.connect``, else its ``network.listen``: where the simulator
  listens) and listens on a free loopback port. In a secure fleet (``[security] mode =
  "mtls"``) it is two sessions: one reads as the ``observer`` identity, one puts cmd_vel as
  the ``operator`` (each identity may do only that);
- the *ROS* session: by default a client of the Zenoh router ROS 2 users run
  (``ros2 run rmw_zenoh_cpp rmw_zenohd``, or zenoh-bridge-ros2dds), at ``--connect``
  (default tcp/127.0.0.1:7447); with ``--listen EP`` a peer listening there instead
  (ROS nodes or a DDS bridge then connect to it). A client session cannot start without its
  router: the bridge retries every second until the router is up.

The two sessions may point at the same router (the fleet may run on it too): nothing is
published on the side it came from, so no sample loops. The fleet and rmw_zenohd both
default to port 7447; `fleet up` moves the simulator to a free port when 7447 is taken and
`fleet up --ros2` passes the endpoints it chose (docs/ros2.md).

Per robot of the fleet file the bridge publishes (``--format rmw_zenoh``, the default) the
topics of ``wire.robot_topics``, ``/tf`` and ``/clock``, each with its liveliness token,
and subscribes ``/<name>/cmd_vel``; a Twist becomes ``robot/<name>/cmd_vel``. A topic
nobody subscribes to on the ROS side is not converted. A malformed sample (bad CDR, no or
bad attachment, non-finite velocity) is counted per key, logged once per sender and dropped.
"""

from __future__ import annotations

import argparse
import logging
import math
import re
import signal
import sys
import threading
import time
from dataclasses import dataclass, field

import msgspec

from fleetlib import keys, msgs
from fleetlib.bus import DropCounter, NetConfig, open_session, payload_bytes, sender_of
from fleetlib.cliargs import parse_args
from fleetlib.config import FleetCfg, load, locate_lines
from fleetlib.errors import BridgeError, ConfigError, MessageError
from fleetlib.security import OBSERVER, OPERATOR, secure_net

log = logging.getLogger("ros2_bridge")

DEFAULT_ROS_ROUTER = "tcp/127.0.0.1:7447"
ROUTER_RETRY_S = 1.0
NO_FLEET_WARN_S = 10.0
STATUS_PERIOD_S = 30.0
_ENDPOINT = re.compile(r"^[a-z0-9]+/.+")       # as fleet files' network endpoints are checked
_HEAD = msgspec.msgpack.Decoder(msgs.Msg)      # schema and stamp only, of any message
FLEET_KEYS = (keys.ALL_ROBOTS_ODOM, keys.ALL_ROBOTS_CAMERA, keys.ALL_ROBOTS_POSE, keys.ALL_ROBOTS_MAP,
              keys.ALL_ROBOTS_MERGED, keys.ALL_TRUTH, keys.SIM_CLOCK)


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="fleet ros2", description="Bridge a fleet to ROS 2 over Zenoh (rmw_zenoh or zenoh-bridge-ros2dds): "
        "odometry, camera, poses, landmark maps and /tf out, cmd_vel in. No ROS installation needed.")
    ap.add_argument("fleet", nargs="?", default="fleet.toml", help="fleet file (default ./fleet.toml)")
    ap.add_argument("--connect", action="append", metavar="ENDPOINT",
                    help=f"the ROS side's Zenoh router (default {DEFAULT_ROS_ROUTER}, rmw_zenohd's)")
    ap.add_argument("--listen", action="append", metavar="ENDPOINT",
                    help="be a peer listening here on the ROS side instead of a router's client")
    ap.add_argument("--fleet-connect", action="append", metavar="ENDPOINT",
                    help="where the fleet is (default: the fleet file's network.connect, else network.listen)")
    ap.add_argument("--domain", type=int, default=0, metavar="N", help="ROS_DOMAIN_ID (rmw_zenoh format; default 0)")
    ap.add_argument("--format", choices=("rmw_zenoh", "ros2dds"), default="rmw_zenoh",
                    help="rmw_zenoh (RMW_IMPLEMENTATION=rmw_zenoh_cpp) or ros2dds (zenoh-bridge-ros2dds)")
    ap.add_argument("--node-name", default="mrslam_bridge", metavar="NAME", help="the bridge's ROS node name")
    ap.add_argument("--stamps", choices=("sim", "wall"), default="sim",
                    help="header stamps: simulated time (with /clock; use_sim_time) or wall clock at reception")
    return ap


# ---------------------------------------------------------------------------------------------
# The bridge
# ---------------------------------------------------------------------------------------------


@dataclass
class _RosPub:
    topic: object
    pub: object
    gid: bytes = b""
    token: object = None
    seq: int = 0
    sent: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)


class Bridge:
    """Serves one fleet on one ROS graph (see the module docstring)."""

    def __init__(self, cfg: FleetCfg, fleet_session, ros_session, *, cmd_session=None, fmt: str = "rmw_zenoh",
                 domain: int = 0, node_name: str = "mrslam_bridge", stamps: str = "sim") -> None:
        from . import convert, wire

        self.wire, self.convert = wire, convert
        self.cfg, self.fmt, self.stamps = cfg, fmt, stamps
        self.fleet_session, self.ros_session = fleet_session, ros_session
        self.names = [r.name for r in cfg.robots]
        self.tr = convert.Translator({r.name: list(r.pose) for r in cfg.robots},
                                     mount_height_m=cfg.sensors.camera.mount_height_m)
        self.drops = DropCounter()
        self.sim_time = 0.0
        self.fleet_samples = 0
        self.cmds = 0
        self._time_lock = threading.Lock()
        self.node = wire.NodeId(zid=str(ros_session.info.zid()), domain=domain, name=node_name)
        self._eid = 0
        self.tokens: list = []
        self.pubs: dict[str, _RosPub] = {}
        self.subs: list = []
        live = ros_session.liveliness()
        if fmt == "rmw_zenoh":
            self.tokens.append(live.declare_token(wire.node_token(self.node)))
        for n in self.names:
            for t in self.tr.topics(n).values():
                self._publisher(t)
        self._publisher(wire.TF_TOPIC)
        self._publisher(wire.CLOCK_TOPIC)
        cmd_session = fleet_session if cmd_session is None else cmd_session
        self.cmd_pubs = {n: cmd_session.declare_publisher(keys.cmd_vel(n)) for n in self.names}
        for n in self.names:
            t = wire.cmd_vel_topic(n)
            self.subs.append(ros_session.declare_subscriber(wire.data_key(fmt, t, domain), self._cmd_handler(n)))
            self.tokens.append(live.declare_token(self._token(wire.SUBSCRIPTION, t)))
        self.subs += [fleet_session.declare_subscriber(k, self._on_fleet) for k in FLEET_KEYS]

    def _token(self, kind: str, topic) -> str:
        self._eid += 1
        if self.fmt == "rmw_zenoh":
            return self.wire.endpoint_token(self.node, self._eid, kind, topic)
        return self.wire.dds_bridge_token(self.node.zid, kind, topic)

    def _publisher(self, topic) -> None:
        token = self._token(self.wire.PUBLISHER, topic)
        p = _RosPub(topic, self.ros_session.declare_publisher(self.wire.data_key(self.fmt, topic, self.node.domain)),
                    gid=self.wire.gid(token))
        p.token = self.ros_session.liveliness().declare_token(token)
        self.pubs[topic.name] = p

    def _wanted(self, topic) -> bool:
        p = self.pubs.get(topic.name)
        return p is not None and p.pub.matching_status.matching

    # -- fleet -> ROS (Zenoh threads) ---------------------------------------------------------
    def _on_fleet(self, sample) -> None:
        key = str(sample.key_expr)
        self.fleet_samples += 1
        name = keys.robot_of(key)
        if name is not None and name not in self.tr.start_poses:
            return                                   # not a robot of this fleet file
        data = payload_bytes(sample)
        stamp = time.time() if self.stamps == "wall" else None
        try:
            outs = self.tr.translate(key, data, stamp=stamp, wanted=self._wanted)
        except (MessageError, BridgeError) as e:
            self.drops.drop(key, sender_of(sample), str(e))
            return
        if key == keys.SIM_CLOCK or key.endswith("/odom"):
            self._advance_time(data)
        for o in outs:
            self._put(self.pubs[o.topic.name], self.wire.cdr_encode(o.msg, o.topic.msgtype))

    def _advance_time(self, data: bytes) -> None:
        """The latest simulated time seen: the stamp of the Twists turned into CmdVel (the
        simulator ignores a cmd_vel older than a command it already applied)."""
        try:
            s = float(_HEAD.decode(data).stamp)
        except (msgspec.DecodeError, msgspec.ValidationError, TypeError, ValueError):
            return
        if math.isfinite(s):
            with self._time_lock:
                self.sim_time = max(self.sim_time, s)

    def _put(self, p: _RosPub, payload: bytes) -> None:
        with p.lock:
            p.seq += 1
            if self.fmt == "rmw_zenoh":
                p.pub.put(payload, attachment=self.wire.attachment(p.seq, time.time_ns(), p.gid))
            else:
                p.pub.put(payload)
            p.sent += 1

    # -- ROS -> fleet -------------------------------------------------------------------------
    def _cmd_handler(self, name: str):
        def handler(sample) -> None:
            try:
                if self.fmt == "rmw_zenoh":
                    att = sample.attachment
                    self.wire.parse_attachment(None if att is None else att.to_bytes())
                twist = self.wire.cdr_decode(payload_bytes(sample), self.wire.TWIST)
                with self._time_lock:
                    stamp = self.sim_time
                cmd = self.convert.cmd_of_twist(twist, stamp)
            except BridgeError as e:
                self.drops.drop(str(sample.key_expr), sender_of(sample), str(e))
                return
            self.cmd_pubs[name].put(msgs.encode(cmd))
            self.cmds += 1

        return handler

    # -- status and shutdown -------------------------------------------------------------------
    def status(self) -> dict:
        return {"fleet_samples": self.fleet_samples, "cmd_vel": self.cmds, "dropped": dict(self.drops.counts),
                "published": {n: p.sent for n, p in sorted(self.pubs.items()) if p.sent},
                "subscribed": sorted(n for n, p in self.pubs.items() if p.pub.matching_status.matching)}

    def close(self) -> None:
        for x in [*self.subs, *self.tokens, *(p.token for p in self.pubs.values()), *(p.pub for p in self.pubs.values()),
                  *self.cmd_pubs.values()]:
            try:
                x.undeclare()
            except Exception as e:  # noqa: BLE001 - the session may be closing
                log.debug("undeclare: %s", e)


# ---------------------------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------------------------


def fleet_net(cfg: FleetCfg, fleet_connect) -> NetConfig:
    """The fleet session: a peer on a free loopback port, connected where the fleet is."""
    n = cfg.network
    connect = tuple(fleet_connect) if fleet_connect else (tuple(n.connect) or tuple(ep for ep in n.listen
                                                                                     if not ep.endswith(":0")))
    return NetConfig(mode="peer", listen=("tcp/127.0.0.1:0",), connect=connect, multicast=n.multicast)


def ros_net(connect, listen) -> NetConfig:
    """The ROS session: a client of the router, or a peer listening on ``listen``."""
    if listen:
        return NetConfig(mode="peer", listen=tuple(listen), connect=tuple(connect or ()))
    return NetConfig(mode="client", connect=tuple(connect or (DEFAULT_ROS_ROUTER,)))


def check_names(cfg: FleetCfg, fleet_path: str) -> list[tuple[str, int, str, str]]:
    """Every robot name that is not a valid ROS name, as (file, line, path, message)."""
    from . import wire

    try:
        with open(fleet_path, encoding="utf-8") as f:
            lines = locate_lines(f.read())
    except OSError:
        lines = {}
    out = []
    for i, r in enumerate(cfg.robots):
        try:
            wire.check_ros_name(r.name)
        except BridgeError as e:
            path = f"robots[{i}].name"
            out.append((str(fleet_path), lines.get(path, lines.get(f"robots[{i}]", 0)), path, f"{e} (the ROS 2 bridge)"))
    return out


class _Stop:
    def __init__(self) -> None:
        self.event = threading.Event()
        self.signum = 0
        self._old = {}

    def install(self) -> None:
        for s in (signal.SIGINT, signal.SIGTERM):
            self._old[s] = signal.signal(s, self._on)

    def _on(self, signum, _frame) -> None:
        self.signum = self.signum or signum
        self.event.set()

    def restore(self) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)


def _open_ros(net: NetConfig, stop: _Stop):
    """Open the ROS session; a client waits (retrying) for its router. None if stopped."""
    said = False
    while not stop.event.is_set():
        try:   # one bounded attempt (fleetlib.bus would otherwise wait its 30 s for a client's router)
            return open_session(net, wait_s=ROUTER_RETRY_S, stop=stop.event)
        except Exception as e:  # noqa: BLE001 - bus.NotAnswering when no router answers
            if net.mode != "client":
                raise
            if not said:
                log.warning("waiting for a Zenoh router at %s (%s); ROS 2 users start it with "
                            "`ros2 run rmw_zenoh_cpp rmw_zenohd`", ", ".join(net.connect), e)
                said = True
            stop.event.wait(ROUTER_RETRY_S)
    return None


def main(argv: list[str] | None = None) -> int:
    args = parse_args(_parser(), argv)
    if isinstance(args, int):
        return args
    try:
        from . import wire

        wire.typestore()
        wire.gid("probe")
    except ImportError as e:
        print(f"fleet ros2: needs the optional ROS 2 packages: pip install 'mrslam[ros2]' ({e})", file=sys.stderr)
        return 1
    try:
        cfg = load(args.fleet)
    except ConfigError as e:
        print(str(e), file=sys.stderr)
        return 2
    except OSError as e:
        print(f"fleet ros2: cannot read {args.fleet}: {e}", file=sys.stderr)
        return 2
    bad = check_names(cfg, args.fleet)
    if bad:
        print(str(ConfigError(bad)), file=sys.stderr)
        return 2
    try:
        wire.check_domain(args.domain)
    except BridgeError as e:
        print(f"fleet ros2: --domain: {e}", file=sys.stderr)
        return 2
    if not cfg.robots:
        print(f"fleet ros2: {args.fleet} declares no robots", file=sys.stderr)
        return 2
    for opt, eps in (("--connect", args.connect), ("--listen", args.listen), ("--fleet-connect", args.fleet_connect)):
        for ep in eps or ():
            if not _ENDPOINT.match(ep):
                print(f"fleet ros2: {opt}: {ep!r} is not a Zenoh endpoint like 'tcp/127.0.0.1:7447'", file=sys.stderr)
                return 2
    fnet = fleet_net(cfg, args.fleet_connect)
    rnet = ros_net(args.connect, args.listen)
    try:
        # a secure fleet ([security] mode = "mtls"): read as the observer, drive as the operator
        read_net = secure_net(cfg, args.fleet, OBSERVER, fnet)
        drive_net = secure_net(cfg, args.fleet, OPERATOR, fnet)
    except ConfigError as e:
        print(str(e), file=sys.stderr)
        return 2
    stop = _Stop()
    stop.install()
    fleet_session = cmd_session = ros_session = bridge = None
    try:
        try:
            fleet_session = open_session(read_net)
            if drive_net != read_net:
                cmd_session = open_session(drive_net)
            ros_session = _open_ros(rnet, stop)
        except Exception as e:  # noqa: BLE001 - zenoh's ZError: a port taken, an endpoint refused
            print(f"fleet ros2: cannot open a Zenoh session: {e}", file=sys.stderr)
            return 1
        if ros_session is None:
            return 128 + stop.signum
        bridge = Bridge(cfg, fleet_session, ros_session, cmd_session=cmd_session, fmt=args.format, domain=args.domain,
                        node_name=args.node_name, stamps=args.stamps)
        ros_side = f"listening on {', '.join(rnet.listen)}" if rnet.mode == "peer" else f"client of {', '.join(rnet.connect)}"
        log.info("bridging %s (fleet at %s) to ROS 2 (%s, domain %d, %s); %d topics, node %s", ", ".join(bridge.names),
                 ", ".join(fnet.connect) or "-", args.format, args.domain, ros_side, len(bridge.pubs), args.node_name)
        started = time.monotonic()
        warned = False
        next_status = started + STATUS_PERIOD_S
        while not stop.event.wait(0.5):
            now = time.monotonic()
            if not warned and bridge.fleet_samples == 0 and now - started > NO_FLEET_WARN_S:
                log.warning("no message from the fleet after %.0f s at %s: is it running there? (fleet up prints "
                            "its endpoint; give it with --fleet-connect)", NO_FLEET_WARN_S, ", ".join(fnet.connect))
                warned = True
            if now >= next_status:
                log.info("status %s", bridge.status())
                next_status = now + STATUS_PERIOD_S
        log.info("stopping; status %s", bridge.status())
        return 128 + stop.signum
    finally:
        if bridge is not None:
            bridge.close()
        for s in (ros_session, cmd_session, fleet_session):
            if s is not None:
                try:
                    s.close()
                except Exception as e:  # noqa: BLE001 - shutting down
                    log.debug("session close: %s", e)
        stop.restore()
