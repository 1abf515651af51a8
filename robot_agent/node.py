"""`fleet agent FLEET --robot NAME`: one robot's agent process (the thin Zenoh shell).

It reads only its own robot's sensor keys (``robot/<name>/odom``, ``/camera``, or
``/detections`` when the robot has no camera, e.g. a dataset replay) and its peers' agent
keys (``robot/*/landmarks``, ``/posterior``); never
``sim/truth`` or ``sim/world``. It publishes ``robot/<name>/detections`` (its perception),
``/pose`` (every step), ``/map`` (``slam.map_rate_hz``), ``/landmarks`` (when the
correspondence list changes, and every 2 s for late joiners), ``/merged``, ``/stats``,
``/cmd_vel`` (its behaviour), ``/frame_ack`` (lockstep), holds the liveliness token
``/alive`` and serves ``/posterior`` and ``/merged`` (its latest merged map, for a viewer or
an observer that missed a put) as queryables.

Merging (merger.exchange, merger.consensus): the posterior served carries a content
revision (``version``, bumped whenever the filter has stepped since the last one) that the
``/landmarks`` message announces (``revision``); peers pull a posterior when its revision
changes, and the merge thread recomputes the consensus map only when the set of revisions
held changes. ``/merged`` is published when it changes (and every 2 s for late joiners), with
``versions`` (the set fused) and ``excluded`` (peers held but not fused, with the reason).

The math lives in ``robot_agent.core`` (SEIF steps), ``robot_agent.detect`` (OpenCV),
``robot_agent.behaviour`` (driving) and ``merger`` (alignment, fusion, the peer protocol).
State a user would hate to lose, the filter, is checkpointed atomically to ``--state-dir``
every ``--checkpoint-s`` and restored on start. Malformed messages are counted, logged once
per sender and dropped. SIGINT/SIGTERM stop it cleanly (exit 130/143).

Started before its simulator (or its router), it waits, and says so: a client session keeps
trying its router (logging what it waits for), a peer session keeps connecting; until the
first sensor message arrives the agent logs that it waits for the simulator, on which key and
whether anything answers at its endpoints (after a few seconds, then every minute).
"""

from __future__ import annotations

import os

# One agent is one process: a multi-threaded BLAS in every agent oversubscribes the cores
# (measured on 2 loaded cores: a 230x230 Cholesky 0.35 ms single-threaded, 5.8 ms threaded).
# Set before numpy is first imported (``python -m fleet agent`` imports no numpy before).
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import logging
import math
import queue
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np

from fleetlib import config as fconfig
from fleetlib import bus, keys, msgs
from fleetlib.bus import (REMIND_S, DropCounter, NetConfig, answering, connect_endpoints, net_from_args, open_session,
                          payload_bytes, sender_of)
from fleetlib.constants import (ADOPT_CHECK_S, ADOPT_MIN_WAIT_S, IDLE_WALL_S, LOOP_WAIT_S, MERGE_VIEWS_MAX_GROUP,
                                NOTICE_S)
from fleetlib.errors import BusError, ConfigError, MergeError, MessageError
from fleetlib.security import secure_net

from merger import packed
from merger.exchange import announce_period_s, my_turn, pull_timeout_s, round_index, stats_period_s, turn_of
from merger.posterior import LocalPosterior
from merger.posterior import to_msg as posterior_msg

from . import behaviour, checkpoint, detect, peer_feed, safety
from .core import IDLE_STEP_S, AgentCore, seif_config

log = logging.getLogger("robot_agent")

# OpenCV's thread pool too, like BLAS's above: its idle workers spin (sched_yield) between the
# detector's calls, which cost an agent of twenty 0.007 cores; the detector's images are small
detect.cv2.setNumThreads(1)

PEER_FIFO = 4000     # peers' beacons and detections queued in Zenoh between two reads of the camera loop


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="fleet agent", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("fleet", nargs="?", default="fleet.toml")
    ap.add_argument("--robot", required=True, help="the robot's name in the fleet file")
    ap.add_argument("--listen", action="append", help="Zenoh endpoint to listen on (default tcp/127.0.0.1:0)")
    ap.add_argument("--connect", action="append", help="Zenoh endpoint to connect to (default: the simulator's)")
    ap.add_argument("--identity", default=None, metavar="NAME",
                    help="with [security] mode = \"mtls\": whose certificate the session presents (default: the robot)")
    ap.add_argument("--state-dir", default=None, help="where checkpoints live (default: none kept)")
    ap.add_argument("--checkpoint-s", type=float, default=2.0,
                    help="seconds between checkpoints (at least this much wall and simulated time)")
    ap.add_argument("--no-merge", action="store_true", help="map alone, do not merge with peers")
    return ap


def agent_net(cfg: fconfig.FleetCfg) -> NetConfig:
    """Agents listen on an ephemeral loopback port and connect to where the simulator listens."""
    n = cfg.network
    connect = tuple(n.connect) or tuple(n.listen)
    return NetConfig(mode=n.mode, listen=("tcp/127.0.0.1:0",), connect=connect, multicast=n.multicast)


class Agent:
    def __init__(self, cfg: fconfig.FleetCfg, name: str, net: NetConfig, state_dir: str | None,
                 checkpoint_s: float = 2.0, merge: bool = True) -> None:
        robots = {r.name: r for r in cfg.robots}
        if name not in robots:
            raise ConfigError([("<args>", 1, "--robot", f"no robot named {name!r} in the fleet file "
                                                        f"(robots: {', '.join(robots)})")])
        self.cfg, self.name, self.rcfg = cfg, name, robots[name]
        slam = cfg.slam
        self.known = slam.initial_pose == "known"
        self.frame = "world" if self.known else f"{name}/start"
        start = np.asarray(self.rcfg.pose, dtype=float)
        Q = np.diag([slam.range_sigma_m**2, slam.bearing_sigma_rad**2])
        seif_cfg = seif_config(cfg)
        self.core = AgentCore(name, self.frame, start if self.known else np.zeros(3), Q, seif_cfg,
                              gate_chi2=slam.gate_chi2, relocalise_after=slam.relocalise_after,
                              relocalise_sigma=tuple(slam.relocalise_sigma),
                              odometry_scale=tuple(slam.odometry_scale))
        self.camera_on = cfg.sensors.camera.enabled
        self.targets = detect.targets_from_fleet(cfg, name)
        if self.camera_on:
            detect.check_targets(self.targets)  # a bad colour fails now, not mid-run
        self.det_cfg = detect.DetectorConfig.from_camera(cfg.sensors.camera)
        limits = behaviour.DriveLimits(max_speed_mps=self.rcfg.max_speed_mps, max_turn_rps=self.rcfg.max_turn_rps)
        T_world_map = np.zeros(3) if self.known else start
        self.behaviour = behaviour.make(self.rcfg.behavior, limits, self.rcfg.waypoints, T_world_map,
                                        self.rcfg.loop, np.random.default_rng([cfg.sim.seed, fconfig.robot_index(cfg, name)]))
        self.net = net
        self.state_dir = Path(state_dir) if state_dir else None
        self.checkpoint_s = checkpoint_s
        self.merge_enabled = merge
        self.turns = merge and bool(slam.merge_turns) and not self.known   # merger.exchange, "Turns"
        self.restored = False
        self.drops = DropCounter()
        self.lock = threading.RLock()
        self.stop_event = threading.Event()
        # without a camera, odometry and detections share one queue, in arrival order (the
        # publisher's order), so that the filter's schedule does not depend on wall-clock timing
        self.det_q: queue.Queue = queue.Queue(maxsize=20000)
        self.camera_slot: msgs.Camera | None = None
        self.camera_event = threading.Event()
        self.clearance = (math.inf, math.inf, math.inf)
        self.robot_ahead_m = math.inf
        self.safety: safety.Safety | None = None      # the safety stop (made at the first frame)
        self.tracker = safety.PeerTracker(name)
        # peers' detections only from the near ones, beacons from all (robot_agent.peer_feed)
        self.beacons = peer_feed.BeaconSchedule()
        self.near = peer_feed.NearPeers()
        self._peer_det_subs: dict = {}                # peer -> its detections subscriber (a FIFO)
        self._beacon_sub = None
        self._odom_sub = None                         # with a camera: the newest odometry only (a ring)
        self.beacons_sent = 0
        self.last_odom: msgs.Odom | None = None
        self.first_input_at: float | None = None     # monotonic time of the first sensor message
        self.last_input_at = -math.inf               # and of the latest
        self.newest_input_stamp = -math.inf          # the stamp of the newest odometry or detections received
        self.last_step_stamp = -math.inf
        self.stamp = 0.0
        self.posterior_cache: bytes | None = None     # PackedPosterior/1 of the revision built
        self._contract_cache: bytes | None = None     # Posterior/1 of it, encoded when asked for
        self._full_post = None                        # the SEIF's posterior, before packing
        self.published_version = -1
        from merger.exchange import PeerBook

        self.peers = PeerBook(name, scale_sd=float(cfg.slam.merge_scale_sd))
        self.post_revision = 0
        self._post_steps = -1
        self.bytes_sent = 0
        self.merged_with: list[str] = []
        self.merge_cpu_s = 0.0                        # CPU time of the merge rounds (slam.merge_cpu_budget)
        # the last merge round, for the run's end (fleet.settle): rounds, seen, held, due
        self.merge_round: tuple[int, dict, dict, list] = (0 if merge else -1, {}, {}, [])
        # the Zenoh side, set by start()
        self.session = None
        self.subs: list = []
        self.queryable = None
        self.merged_queryable = None
        self._merged_bytes: bytes | None = None       # the last merged map published, served on query
        self._merged_versions: dict[str, int] = {}    # the posterior versions it fused (computed or adopted)
        self._merged_at = -math.inf                   # wall time of the last new merged map (computed or adopted)
        self._merged_adopted = False                  # the latest merged map is a peer's consensus
        self._merged_stamp = -math.inf                # simulated time of the last new merged map (turns' fallback)
        self._merged_meta = (0.0, 0)                  # (stamp, bytes_exchanged) of the last computed one
        self._views: dict[str, bytes] = {}            # views of it served to other members, by viewer
        self.views_adopted = 0                        # adoptions that were the computing member's view of this robot
        self._announce_now = False                    # a computed consensus: announce its `fused` at once
        self._group_since: float | None = None        # simulated time the agent first had a group to take turns in
        self._group_view: list[str] = []              # that group as last seen, the one before, and when it changed
        self._group_prev: list[str] = []
        self._group_changed_at = -math.inf
        self._adopt_tried: tuple[int, str] | None = None   # the last (fused, peer) announcement queried
        self.adoptions = 0
        self.turns_left = 0
        self.pub: dict = {}
        self.token = None
        # bookkeeping of the publishing and merging loops
        self._last_frame = -1
        self._lm_at = 0.0
        self._own_post = None
        self._built_revision = 0                    # the revision _own_post / posterior_cache hold
        self._last_why: dict | None = None
        self._last_excluded: set | None = None
        if self.state_dir is not None:
            self._restore()

    # ------------------------------------------------------------- checkpoint
    def _restore(self) -> None:
        d = checkpoint.load(self.state_dir / "checkpoint.npz")
        if d is None:
            return
        try:
            self.core.load_state_dict(d)
        except (ValueError, KeyError) as e:
            log.error("checkpoint in %s not usable (%s): starting a new map", self.state_dir, e)
            return
        if isinstance(self.behaviour, behaviour.Waypoints) and "behaviour.index" in d:
            self.behaviour.index = int(np.asarray(d["behaviour.index"])[0])
            self.behaviour.done = self.behaviour.index >= len(self.behaviour.waypoints)
            self.behaviour.turning = True
        self.restored = True
        log.info("restored %d landmarks from %s", self.core.seif.n_landmarks, self.state_dir)

    def save_checkpoint(self) -> None:
        if self.state_dir is None:
            return
        with self.lock:
            d = self.core.state_dict()
            if isinstance(self.behaviour, behaviour.Waypoints):
                d["behaviour.index"] = np.array([self.behaviour.index], dtype=np.int64)
        checkpoint.save(self.state_dir / "checkpoint.npz", d)

    # ------------------------------------------------------------------ bus
    def _decoder(self, cls, key_of_sample=True):
        def decode(sample):
            key = str(sample.key_expr)
            try:
                return key, msgs.decode(payload_bytes(sample), cls)
            except MessageError as e:
                self.drops.drop(key, sender_of(sample), str(e))
                return key, None
        return decode

    def _open(self) -> None:
        import zenoh

        s = self.session = open_session(self.net, wait_s=None, stop=self.stop_event,
                                        say=lambda text: log.warning("agent %s: %s", self.name, text))
        n = self.name
        dec_odom, dec_cam, dec_det = self._decoder(msgs.Odom), self._decoder(msgs.Camera), self._decoder(msgs.Detections)
        dec_lm = self._decoder(msgs.Landmarks)

        self._dec_odom = dec_odom

        def on_odom(sample):
            _, m = dec_odom(sample)
            if m is not None:
                self.first_input_at = self.first_input_at or time.monotonic()
                self.last_input_at = time.monotonic()
                self.newest_input_stamp = max(self.newest_input_stamp, m.stamp)
                try:
                    self.det_q.put_nowait(m)
                except queue.Full:
                    self.drops.drop(keys.odom(n), "self", "odometry queue full")

        def on_camera(sample):
            _, m = dec_cam(sample)
            if m is not None:
                self.first_input_at = self.first_input_at or time.monotonic()
                self.last_input_at = time.monotonic()
                self.camera_slot = m  # newest only
                self.camera_event.set()

        def on_own_detections(sample):
            _, m = dec_det(sample)
            if m is not None:
                self.first_input_at = self.first_input_at or time.monotonic()
                self.last_input_at = time.monotonic()
                self.newest_input_stamp = max(self.newest_input_stamp, m.stamp)
                try:
                    self.det_q.put_nowait(m)
                except queue.Full:
                    self.drops.drop(keys.detections(n), "self", "detections queue full")

        def from_peer(decoder, apply):
            """A callback for a peer's agent key: decode, then apply(peer, msg) under the lock."""
            def callback(sample):
                key, m = decoder(sample)
                peer = keys.robot_of(key)
                if m is not None and peer and peer != n:
                    with self.lock:
                        apply(peer, m)
            return callback

        def sightings_of_self(peer, m):
            # peers' detections feed only the safety stop (a peer that sees this robot, where
            # the peers are): merging uses landmarks alone, no robot-to-robot sightings
            for d in m.detections:
                if d.robot == n and self.safety is not None:
                    self.safety.on_peer_sighting(m.stamp, peer, d.range)
            self.tracker.on_peer(m.stamp, peer, m.odom_pose,
                                 [(d.robot, d.range, d.bearing) for d in m.detections if d.robot is not None],
                                 m.map_from_odom, m.map_frame)

        on_peer_landmarks = from_peer(dec_lm, lambda peer, m: self.peers.on_landmarks(
            peer, m.ids, m.version, m.frame, m.revision, m.fused, now=time.monotonic()))
        self._dec_det = dec_det
        self._sightings_of_self = sightings_of_self

        def on_query(query):
            packed_form = query.parameters.get(keys.POSTERIOR_FORM_PARAM) == keys.POSTERIOR_PACKED
            with self.lock:
                data = self._served_posterior(packed_form)[1]
            if data is None:
                query.reply_err(b"no posterior yet")
                return
            # droppable, as the queries are: a lost reply is a failed pull, retried by the peer
            query.reply(keys.posterior(n), data, congestion_control=zenoh.CongestionControl.DROP)
            with self.lock:
                self.bytes_sent += len(data)

        self.subs = [s.declare_subscriber(keys.ALL_ROBOTS_LANDMARKS, on_peer_landmarks)]
        if self.camera_on:
            # odometry only for how far simulated time ran past a frame (the frame carries its
            # own odometry pose): the newest sample, kept by Zenoh, read by the camera loop.
            # Peers' beacons and the near peers' detections feed the safety stop, queued in
            # Zenoh and read by the camera loop too (peer_feed): a callback per message on its
            # own thread cost an agent of twenty a third of its CPU
            self._odom_sub = s.declare_subscriber(keys.odom(n), zenoh.handlers.RingChannel(1))
            self.subs.append(s.declare_subscriber(keys.camera(n), on_camera))
            self._beacon_sub = s.declare_subscriber(keys.ALL_ROBOTS_BEACON, zenoh.handlers.FifoChannel(PEER_FIFO))
        else:
            # odometry and detections through one subscriber: one callback thread, so they
            # reach the queue in their publisher's order (the filter's schedule follows it)
            own_topics = {keys.odom(n): on_odom, keys.detections(n): on_own_detections}

            def on_own_input(sample):
                cb = own_topics.get(str(sample.key_expr))
                if cb is not None:
                    cb(sample)

            self.subs.append(s.declare_subscriber(keys.robot_any(n), on_own_input,
                                                  allowed_origin=zenoh.Locality.REMOTE))
        self.queryable = s.declare_queryable(keys.posterior(n), on_query)

        def on_merged_query(query):
            # the latest merged map: a put lost on a congested link (a hundred agents across
            # routers) leaves a subscriber without it until the next merge, minutes later; asked
            # for another member's view (`?for=<name>`, merge turns), that member's own fused map
            # of the consensus this agent computed, when it computed the one it serves
            data = self._merged_bytes
            if data is None:
                query.reply_err(b"no merged map yet")
                return
            viewer = query.parameters.get(keys.MERGED_VIEWER_PARAM)
            if viewer and viewer != n:
                data = self._view_bytes(str(viewer)) or data
            query.reply(keys.merged(n), data, congestion_control=zenoh.CongestionControl.DROP)

        self.merged_queryable = s.declare_queryable(keys.merged(n), on_merged_query)
        block = zenoh.CongestionControl.BLOCK
        self.pub = {
            "cmd": s.declare_publisher(keys.cmd_vel(n), congestion_control=block),
            "det": s.declare_publisher(keys.detections(n)),
            "beacon": s.declare_publisher(keys.beacon(n)),
            "pose": s.declare_publisher(keys.pose(n)),
            "map": s.declare_publisher(keys.map_(n)),
            "merged": s.declare_publisher(keys.merged(n)),
            "landmarks": s.declare_publisher(keys.landmarks(n)),
            "stats": s.declare_publisher(keys.stats(n)),
            "ack": s.declare_publisher(keys.frame_ack(n), congestion_control=block),
        }
        self.token = s.liveliness().declare_token(keys.alive(n))

    # ------------------------------------------------------------------ loop
    def _drive(self) -> tuple[float, float] | None:
        """The behaviour's command from the own estimate; published on cmd_vel."""
        if not self.behaviour.drives:
            return None
        with self.lock:
            pose = self.core.seif.pose
        cmd = self.behaviour.command(pose, self.clearance, self.robot_ahead_m)
        if cmd is not None and self.safety is not None:
            # how far simulated time has run past this step's frame (the robot drives on meanwhile)
            self._drain_odom()
            lag = max(0.0, self.last_odom.stamp - self.stamp) if self.last_odom is not None else 0.0
            with self.lock:
                if self.safety.veto(cmd[0], cmd[1], lag):   # the arc ahead is not free: turn only
                    cmd = (0.0, cmd[1])
        if cmd is not None:
            self.pub["cmd"].put(msgs.encode(msgs.CmdVel(stamp=self.stamp, linear=cmd[0], angular=cmd[1])))
        return cmd

    def _after_step(self, stamp: float) -> tuple[float, float] | None:
        self.stamp = stamp
        self.last_step_stamp = stamp
        with self.lock:
            pose_msg = self.core.pose_msg(stamp)
        self.pub["pose"].put(msgs.encode(pose_msg))
        return self._drive()

    def _process_camera(self, cam: msgs.Camera) -> None:
        if cam.frame < self._last_frame:
            with self.lock:  # frame numbers went back: the simulator restarted
                self.core.reset_odometry()
            log.info("camera frames restarted (%d after %d): simulator restart, odometry re-anchored",
                     cam.frame, self._last_frame)
        self._last_frame = cam.frame
        rgb = np.frombuffer(cam.rgb, dtype=np.uint8).reshape(cam.height, cam.width, 3)
        depth = np.frombuffer(cam.depth, dtype=np.float32).reshape(cam.height, cam.width)
        dets = detect.detect(rgb, depth, cam.fx, cam.fy, cam.cx, cam.cy, self.targets, self.det_cfg)
        odom_pose = cam.odom_pose or (self.last_odom.pose if self.last_odom else [0.0, 0.0, 0.0])
        sights = [(d.robot, d.range_m, d.bearing_rad) for d in dets if d.robot is not None]
        with self.lock:
            if self.safety is None:
                c = self.cfg.sensors.camera
                self.safety = safety.Safety(safety.SafetyConfig(
                    fx=cam.fx, cx=cam.cx, cy=cam.cy, mount_height_m=c.mount_height_m, depth_min_m=c.depth_min_m,
                    depth_max_m=c.depth_max_m, depth_noise_m=c.depth_noise_m, hfov_rad=math.radians(c.hfov_deg)),
                    tracker=self.tracker)
            self.safety.on_frame(cam.stamp, odom_pose, depth, sights,
                                 [(d.id, d.range_m, d.bearing_rad) for d in dets if d.id is not None])
            map_from_odom = self.core.map_from_odom()
            self.tracker.set_map(self.core.frame, map_from_odom)
            self.tracker.on_own(cam.stamp, odom_pose, sights)
            self.clearance, self.robot_ahead_m = self.safety.clearance()
        det_msg = msgs.Detections(stamp=cam.stamp, detections=[d.to_msg() for d in dets], odom_pose=list(odom_pose),
                                  map_frame=self.core.frame, map_from_odom=map_from_odom)
        self.pub["det"].put(msgs.encode(det_msg))
        if self.beacons.due(cam.stamp, {r for r, _, _ in sights}):
            beacon = msgs.Detections(stamp=cam.stamp, detections=[d.to_msg() for d in dets if d.robot is not None],
                                     odom_pose=list(odom_pose), map_frame=self.core.frame, map_from_odom=map_from_odom)
            self.pub["beacon"].put(msgs.encode(beacon))
            self.beacons_sent += 1
        self._follow_near_peers(cam.stamp)
        cmd = self._process_detections(det_msg)
        # the command travels with the ack too: in lockstep the simulator applies it before
        # its next step, which makes a seeded run reproducible (cmd_vel alone may arrive late)
        ack = msgs.FrameAck(stamp=cam.stamp, frame=cam.frame)
        if cmd is not None:
            ack.linear, ack.angular = float(cmd[0]), float(cmd[1])
        self.pub["ack"].put(msgs.encode(ack))

    def _process_detections(self, m: msgs.Detections) -> tuple[float, float] | None:
        odom_pose = m.odom_pose or (self.last_odom.pose if self.last_odom else None)
        if odom_pose is None:
            return None
        with self.lock:
            self.core.on_detections(m.stamp, odom_pose, m.detections)
            self.core.sightings.clear()   # robot-to-robot sightings are not used (merger.consensus)
        return self._after_step(m.stamp)

    def _drain_odom(self) -> None:
        """The newest odometry sample (with a camera), from Zenoh's ring of one."""
        sub = self._odom_sub
        sample = sub.try_recv() if sub is not None else None
        if sample is None:
            return
        _, m = self._dec_odom(sample)
        if m is not None:
            self.last_odom = m
            self.first_input_at = self.first_input_at or time.monotonic()
            self.last_input_at = time.monotonic()
            self.newest_input_stamp = max(self.newest_input_stamp, m.stamp)

    def _drain_peers(self) -> None:
        """Apply the peers' beacons and the followed peers' detections queued since the last
        call (a followed peer's beacons repeat its detections: skipped)."""
        got = []
        for peer, sub in [("", self._beacon_sub), *self._peer_det_subs.items()]:
            while sub is not None:
                sample = sub.try_recv()
                if sample is None:
                    break
                key, m = self._dec_det(sample)
                src = keys.robot_of(key)
                if m is None or not src or src == self.name or (not peer and src in self._peer_det_subs):
                    continue
                got.append((src, m))
        if got:
            with self.lock:
                for src, m in got:
                    self._sightings_of_self(src, m)

    def _follow_near_peers(self, stamp: float) -> None:
        """Subscribe to the detections of the peers near enough to matter, drop the others."""
        import zenoh

        sf = self.safety
        with self.lock:
            reasons = peer_feed.near_reasons(stamp, sf.sighted_at(), sf.reported_at(), sf.tracked_distances())
        start, stop = self.near.update(stamp, reasons)
        for p in sorted(stop):
            sub = self._peer_det_subs.pop(p, None)
            if sub is not None:
                try:
                    sub.undeclare()
                except Exception as e:  # noqa: BLE001 - a closing session
                    log.debug("undeclaring %s's detections: %s", p, e)
        for p in sorted(start):
            if p != self.name and p not in self._peer_det_subs and keys.is_valid_chunk(p):
                try:
                    self._peer_det_subs[p] = self.session.declare_subscriber(
                        keys.detections(p), zenoh.handlers.FifoChannel(PEER_FIFO))
                except Exception as e:  # noqa: BLE001 - a closing session: the next frame tries again
                    self.near.until.pop(p, None)
                    log.debug("subscribing to %s's detections: %s", p, e)

    def _motion_only_if_stale(self) -> None:
        m = self.last_odom
        if m is None or m.stamp - self.last_step_stamp < IDLE_STEP_S:
            return
        if self.core.last_stamp is not None and m.stamp <= self.core.last_stamp:
            return
        with self.lock:
            self.core.motion_only(m.stamp, m.pose)
        self._after_step(m.stamp)

    def _publish_map(self) -> None:
        with self.lock:
            stamp = self.stamp
            map_msg = self.core.map_msg(stamp)
            lm_msg = self.core.landmarks_msg(stamp)
            if self.core.stats.steps != self._post_steps or self.post_revision == 0:
                # a new posterior content: a new revision (peers pull on revision changes); the
                # posterior itself is built when asked for (a peer's query, a merge round)
                self._post_steps = self.core.stats.steps
                self.post_revision += 1
            lm_msg.revision = self.post_revision
            lm_msg.fused = sum(self._merged_versions.values()) if self._merged_versions else -1
        self.pub["map"].put(msgs.encode(map_msg))
        # a new landmark list is announced at once (peers pull on it); a new revision alone,
        # and the heartbeat, every announce_period_s: peers re-pull a revision only at their
        # refresh rounds (slam.merge_refresh_s), and every agent hears every peer's list, so in
        # a swarm these messages are the traffic that grows with the fleet (N agents: N-1 each);
        # the period grows with the peers heard, so each agent receives a bounded rate of them
        period = announce_period_s(len(self.peers.peers))
        # (and a consensus this agent computed, at once: in turns, its peers adopt it on hearing it)
        if lm_msg.version != self.published_version or self._announce_now or time.monotonic() - self._lm_at >= period:
            self._announce_now = False
            self.pub["landmarks"].put(msgs.encode(lm_msg))
            self.published_version = lm_msg.version
            self._lm_at = time.monotonic()

    def _served_posterior(self, packed_form: bool = True):
        """(the posterior as peers decode it, its encoded message) of the current revision,
        built on first demand (call under the lock); (None, None) before the first map
        publish. ``packed_form``: the ``PackedPosterior/1`` agents exchange (merger.packed),
        else the contract's full ``Posterior/1``."""
        if self.post_revision == 0:
            return None, None
        if self._built_revision != self.post_revision:
            self._full_post = self._posterior(self.stamp)
            # the agent merges with the decoded packed form of its own posterior, as its peers
            # do: every robot fuses the same numbers for every origin
            self.posterior_cache, self._own_post = packed.pack(self._full_post)
            self._contract_cache = None
            self._built_revision = self.post_revision
        if packed_form:
            return self._own_post, self.posterior_cache
        if self._contract_cache is None:
            self._contract_cache = msgs.encode(posterior_msg(self._full_post))
        return self._own_post, self._contract_cache

    def _posterior(self, stamp: float):
        Omega, xi = self.core.seif.information()
        mu = self.core.seif.exact_mean()
        return LocalPosterior(robot=self.name, frame=self.frame, ids=np.asarray(self.core.seif.ids, dtype=np.int64),
                              Omega=Omega, xi=xi, mu=mu, version=self.post_revision, stamp=stamp,
                              anchor=self.core.posterior_anchor())

    def _publish_stats(self) -> None:
        with self.lock:
            st = self.core.stats
            steps = list(st.step_s)
            msg = msgs.AgentStats(
                stamp=self.stamp, robot=self.name, steps=st.steps, landmarks=self.core.seif.n_landmarks,
                detections=st.detections, gated=st.gated, odom_resets=st.odom_resets, out_of_order=st.out_of_order, dropped=dict(self.drops.counts),
                update_ms_per_measurement=self.core.update_ms_per_measurement(),
                step_ms_median=float(np.median(steps) * 1e3) if steps else 0.0,
                merges=self.peers.merges, merge_rejections=self.peers.rejections,
                bytes_exchanged=self.peers.bytes_received + self.bytes_sent,
                restored_from_checkpoint=self.restored, revision=self.post_revision,
                posterior_current=self.post_revision > 0 and self._post_steps == st.steps,
                merge_rounds=self.merge_round[0], merge_seen=dict(self.merge_round[1]),
                merge_held=dict(self.merge_round[2]), merge_due=list(self.merge_round[3]),
                merge_cpu_s=round(self.merge_cpu_s, 4), adoptions=self.adoptions, turns_left=self.turns_left,
                views_adopted=self.views_adopted,
                backlog_s=round(max(0.0, self.newest_input_stamp - self.stamp), 3)
                if self.newest_input_stamp > -math.inf and self.stamp > 0 else 0.0,
                peers_followed=len(self._peer_det_subs), beacons_sent=self.beacons_sent)
        self.pub["stats"].put(msgs.encode(msg))

    # ----------------------------------------------------------------- merge
    def _merge_loop(self) -> None:
        last_pub = -1e9
        period, refresh_s = float(self.cfg.slam.merge_period_s), float(self.cfg.slam.merge_refresh_s)
        budget = float(self.cfg.slam.merge_cpu_budget)
        last_k: int | None = None
        last_refresh = -math.inf
        not_before = -math.inf       # wall time: the CPU budget's wait after the last round
        while not self.stop_event.wait(0.5):
            # a round in every period of merge_period_s of simulated time (round k: stamps in
            # [k, k + 1) periods, the same rounds for every agent on the shared clock), pulling
            # the peers whose maps grew; every merge_refresh_s, and at every wait while the clock
            # stands still, all news
            stamp_now = self.stamp
            # the clock stands still: no sensor message for IDLE_WALL_S (a run's end, a pause)
            idle = time.monotonic() - self.last_input_at >= IDLE_WALL_S
            group = self._turn_group() if self.turns and not idle else []
            if group:
                if self._group_since is None:
                    self._group_since = stamp_now     # the fallback's wait counts from here too
                if group != self._group_view:
                    self._group_prev, self._group_view, self._group_changed_at = self._group_view, group, stamp_now
                k_now = round_index(stamp_now, period)
                self._follow({turn_of(group, k_now), turn_of(group, k_now - 1)}, views=len(group) <= MERGE_VIEWS_MAX_GROUP)
            k = round_index(stamp_now, period)
            if not idle and last_k is not None and k <= last_k:
                continue
            if time.monotonic() < not_before:
                continue
            last_k = k
            if group:
                if not my_turn(group, k, self.name, stamp_now, max(self._merged_stamp, self._group_since), refresh_s,
                               self._group_prev, self._group_changed_at, period):
                    self.turns_left += 1     # another member's turn: its consensus is adopted (_follow)
                    if time.monotonic() - last_pub >= 2.0 and self._merged_bytes is not None:
                        self.pub["merged"].put(self._merged_bytes)   # again, as a round does
                        last_pub = time.monotonic()
                    continue
                refresh = True               # this agent's turn (or no new consensus for refresh_s): all news
            else:
                refresh = idle or stamp_now - last_refresh >= refresh_s
            if refresh:
                last_refresh = stamp_now
            cpu0, started = time.thread_time(), time.monotonic()
            last_pub = self._merge_round(refresh, last_pub)
            if last_pub is None:
                return
            cost = time.thread_time() - cpu0
            self.merge_cpu_s += cost
            if budget > 0:
                # a round's cost grows with the peers held (decoding, the joint fit): the next
                # starts late enough that merging takes at most `budget` of a core, counted from
                # this round's start (counted from its end, a round that took long on a loaded
                # machine added its wall time to the wait: a hundred agents on two cores used a
                # third of their budget, and each made one round after the heal)
                not_before = started + cost / budget

    def _merge_round(self, refresh: bool, last_pub: float) -> float | None:
        """One merge round: pull what is due, fuse, publish; the new last_pub (None: stopping)."""
        now = time.monotonic()
        with self.lock:
            own = self._served_posterior()[0]
            todo = (self.peers.peers_to_pull(self.core.seif.ids, now, self.frame, refresh=refresh)
                    if own is not None else [])
        # every query is sent before any reply is awaited (fleetlib.bus.query_all): a round
        # waits for the slowest peer, not for the sum of them (a hundred peers on a loaded
        # machine, each up to the timeout, made a round last minutes)
        # (droppable: a pull lost to congestion is retried, it must not hold up a router's link)
        answers = bus.query_all(self.session, [keys.posterior_packed(p) for p in todo], pull_timeout_s(len(todo)),
                                droppable=True)
        pulled_at = time.monotonic()
        failed = 0
        for peer, replies in zip(todo, (a for _, a in answers)):
            if isinstance(replies, Exception):
                log.warning("query of %s failed: %s", peer, replies)
                failed += 1
                with self.lock:
                    self.peers.on_failed(peer, now)
                continue
            got = False
            for r in replies:
                if r.ok is None:
                    continue
                data = r.ok.payload.to_bytes()
                got = True
                try:
                    post = packed.decode_posterior(data)
                    if post.robot != peer:
                        raise MergeError(f"posterior from {peer!r} claims to be {post.robot!r}")
                except (MessageError, MergeError) as e:
                    with self.lock:
                        self.peers.on_rejected(peer, str(e), now)
                    self.drops.drop(keys.posterior(peer), peer, f"rejected: {e}")
                    continue
                with self.lock:
                    self.peers.on_posterior(peer, post, len(data), now)
            if not got:
                failed += 1
                with self.lock:
                    self.peers.on_failed(peer, now)
        with self.lock:
            own = self._own_post
            held = self.peers.posteriors()
            stamp = self.stamp
            nbytes = self.peers.bytes_received + self.bytes_sent
        if own is None:
            return last_pub
        seen, due = self._round_inputs(own)
        # the consensus is computed outside the lock (the filter keeps stepping meanwhile),
        # on the snapshot taken under it; it is recomputed only when the set of posterior
        # versions held has changed
        cpu0 = time.thread_time()
        fused, changed = self.peers.merge(own, held)
        # what a round did and what it waited for (logging at DEBUG: how docs/swarms.md found
        # a hundred agents' pulls across routers missing a flat 2 s timeout)
        log.debug("merge round at %.1f s: %d pulls (%d failed, %.2f s), %d posteriors held, fused in %.3f CPU-s "
                  "(%s), %.2f s in all", stamp, len(todo), failed, pulled_at - now, len(held),
                  time.thread_time() - cpu0, "new" if changed else "unchanged", time.monotonic() - now)
        try:
            last_pub = self._publish_merged(fused, changed, stamp, nbytes, now, last_pub)
        except Exception as e:  # noqa: BLE001 - a Zenoh error must not stop the merge thread
            if self.stop_event.is_set():
                return None          # the session closed under a last round: the agent is stopping
            log.warning("publishing the merged map failed: %s", e)
        self._end_round(own, held, seen, due)    # after the merged map it produced
        return last_pub

    def _publish_merged(self, fused, changed: bool, stamp: float, nbytes: int, now: float, last_pub: float) -> float:
        """Publish the round's merged map (when it changed, and every 2 s); the new last_pub."""
        from merger.fusion import to_merged_msg

        if fused is None:
            why = dict(self.peers.last_failures)
            if why and why != self._last_why:
                log.info("no merge this round: %s", "; ".join(f"{k}: {v}" for k, v in why.items()))
                self._last_why = why
            return last_pub
        self._last_why = None
        if changed and set(fused.excluded) != self._last_excluded:
            if fused.excluded:   # logged when the set changes (the reasons' figures change every merge)
                log.info("not fused: %s", "; ".join(f"{k}: {v}" for k, v in sorted(fused.excluded.items())))
            self._last_excluded = set(fused.excluded)
        if changed:
            from merger.fusion import fresher

            with self.lock:
                keep = self._merged_adopted and fresher(self._merged_versions, dict(fused.versions))
            if keep:
                log.debug("keeping the adopted consensus: fresher than this round's")
            else:
                self.merged_with = list(fused.merged_with)
                data = msgs.encode(to_merged_msg(fused, stamp=stamp, bytes_exchanged=nbytes))
                with self.lock:
                    self.tracker.set_links(fused.T_self_peer)
                    self._merged_bytes, self._merged_versions = data, dict(fused.versions)
                    self._merged_at, self._merged_adopted = time.monotonic(), False
                    self._merged_stamp, self._announce_now = stamp, True
                    self._merged_meta, self._views = (stamp, nbytes), {}
                self.pub["merged"].put(data)
                return now
        if now - last_pub >= 2.0 and self._merged_bytes is not None:
            self.pub["merged"].put(self._merged_bytes)   # again, the latest (computed or adopted)
            return now
        return last_pub

    def _view_bytes(self, viewer: str) -> bytes | None:
        """The consensus this agent computed and serves, in ``viewer``'s frame (``Merged/1``,
        ``adopted_from`` this robot), or None when its served map is adopted or not the last one
        its merger computed (the viewer then gets the map as published, and re-expresses it)."""
        from merger.fusion import to_merged_msg

        with self.lock:
            if self._merged_adopted or self._merged_bytes is None or self.frame == "world":
                return None
            if viewer in self._views:
                return self._views[viewer]
            versions, (stamp, nbytes) = dict(self._merged_versions), self._merged_meta
        fm = self.peers.merger.view_for(viewer)          # outside the lock: a few ms of linear algebra
        if fm is None or dict(fm.versions) != versions:
            return None
        msg = to_merged_msg(fm, stamp=stamp, bytes_exchanged=nbytes)
        msg.adopted_from = self.name
        data = msgs.encode(msg)
        with self.lock:
            if dict(self._merged_versions) == versions and not self._merged_adopted:
                self._views[viewer] = data
        return data

    def _turn_group(self) -> list[str]:
        with self.lock:
            return self.peers.group(self.core.seif.ids, self.frame, time.monotonic()) if self.post_revision > 0 else []

    def _follow(self, computing=(), views: bool = True) -> None:
        """In turns: take the consensus a peer announces if it is fresher than this agent's
        merged map (a member computed its turn), querying each announcement once, and of peers
        announcing the same, one of ``computing`` (the members whose turn the last rounds were:
        the one that computed it serves this robot's exact view)."""
        mine = sum(self._merged_versions.values()) if self._merged_versions else -1
        with self.lock:
            best = max(((st.fused, nm in computing, nm) for nm, st in self.peers.peers.items() if st.fused > mine),
                       default=None)
        if best is None or best == self._adopt_tried:
            return
        self._adopt_tried = best
        try:
            self._adopt_fresher(prefer=computing, views=views)
        except Exception as e:  # noqa: BLE001 - a Zenoh error must not stop the merge thread
            if not self.stop_event.is_set():
                log.debug("adopting a peer's consensus failed: %s", e)

    def _adopt_loop(self) -> None:
        """A large fleet's rounds are far apart (each fuses every posterior, within the CPU
        budget; on a loaded machine one takes a minute): when no merged map was published for
        ADOPT_MIN_WAIT_S, a peer's fresher consensus is taken instead, the same map re-expressed
        (merger.fusion.adopt_merged). A small fleet publishes every round, every few seconds,
        and never gets here."""
        while not self.stop_event.wait(ADOPT_CHECK_S):
            if self._merged_versions and time.monotonic() - self._merged_at >= ADOPT_MIN_WAIT_S:
                try:
                    self._adopt_fresher()
                except Exception as e:  # noqa: BLE001 - a Zenoh error must not stop the thread
                    if self.stop_event.is_set():
                        return
                    log.debug("adopting a peer's consensus failed: %s", e)

    def _adopt_fresher(self, prefer=(), views: bool = False) -> bool:
        """Take the freshest consensus a peer announces (of equals, one in ``prefer``), if it
        fused every origin this agent's merged map did, with more versions in all
        (merger.fusion.fresher); publish it in the own frame. The peer that computed it answers
        with this robot's own view of it (exact); any other with its map as published, which is
        re-expressed here (merger.fusion.adopt_merged). Whether it did."""
        from merger.fusion import adopt_merged, checked_view, fresher

        mine = dict(self._merged_versions)
        with self.lock:
            cands = sorted(((st.fused, nm in prefer, nm) for nm, st in self.peers.peers.items()
                            if st.fused > (sum(mine.values()) if mine else -1)), reverse=True)
            pose = self.core.pose_msg(self.stamp)
        if not cands:
            return False
        peer = cands[0][2]
        # ``views``: ask for this robot's own view of it (a group of at most MERGE_VIEWS_MAX_GROUP)
        key = keys.merged_for(peer, self.name) if views else keys.merged(peer)
        answers = bus.query_all(self.session, [key], pull_timeout_s(1), droppable=True)[0][1]
        if isinstance(answers, Exception):
            return False
        for r in answers:
            if r.ok is None:
                continue
            data = r.ok.payload.to_bytes()
            try:
                m = msgs.decode(data, msgs.Merged)
                if not fresher(m.versions, mine):
                    log.debug("not adopting %s's merged map: not fresher than this one's", peer)
                    return False
                # this robot's own view of the consensus the peer computed, or its map to re-express
                exact = m.adopted_from == peer and m.frame == self.frame != "world"
                got = (checked_view(m, peer, self.name, self.frame) if exact
                       else adopt_merged(m, peer, self.name, self.frame, pose.pose, pose.pose_cov))
            except (MessageError, MergeError) as e:
                log.debug("not adopting %s's merged map: %s", peer, e)
                return False
            out = msgs.encode(got)
            with self.lock:
                if not fresher(got.versions, self._merged_versions):     # a round published meanwhile
                    return False
                self._merged_bytes, self._merged_versions = out, dict(got.versions)
                self._merged_at, self._merged_adopted = time.monotonic(), True
                self._merged_stamp, self._views = self.stamp, {}
                self.views_adopted += int(exact)
                self.merged_with = list(got.merged_with)
                self.tracker.set_links({nm: np.asarray(T, dtype=float) for nm, T in got.T_self_peer.items()})
                self.adoptions += 1
            self.pub["merged"].put(out)
            log.debug("adopted %s's consensus of %d posteriors (%d landmarks)", peer, len(got.versions),
                      len(got.landmarks))
            return True
        return False

    def _round_inputs(self, own) -> tuple[dict, list]:
        with self.lock:
            seen, due = self.peers.outstanding(own.ids, own.frame)
        seen[self.name] = self.post_revision
        return seen, due

    def _end_round(self, own, held: dict, seen: dict, due: list) -> None:
        """Record the round; a new state of the inputs is told at once (the run's end waits on it)."""
        held_v = {self.name: int(own.version), **{p: int(q.version) for p, q in held.items() if p != self.name}}
        with self.lock:
            new = (seen, held_v, due) != self.merge_round[1:]
            self.merge_round = (self.merge_round[0] + 1, seen, held_v, due)
        if new:
            try:
                self._publish_stats()
            except Exception as e:  # noqa: BLE001 - a Zenoh error must not stop the merge thread
                log.debug("stats after a merge round: %s", e)

    def _say_what_it_waits_for(self, t0: float) -> None:
        """Until the first sensor message: after NOTICE_S (then every REMIND_S) log that the
        agent waits for its simulator, on which key, and whether anything answers at its
        endpoints; once it arrives, say when."""
        told = None
        key = keys.odom(self.name)
        while not self.stop_event.wait(0.2):
            if self.first_input_at is not None:
                if told is not None:
                    log.info("agent %s: first sensor message after %.0f s; mapping", self.name, self.first_input_at - t0)
                return
            waited = time.monotonic() - t0
            if waited >= NOTICE_S and (told is None or time.monotonic() - told >= REMIND_S):
                eps = connect_endpoints(self.net)
                silent = [ep for ep in eps if not answering(self.session, ep)]
                where = (f"nothing is answering at {', '.join(silent)}" if silent
                         else f"{', '.join(eps) or 'its listen endpoint'} answer{'s' if len(eps) == 1 else ''}")
                log.warning("agent %s: waiting for the simulator: no message on %s yet after %.0f s (%s); still waiting",
                            self.name, key, waited, where)
                told = time.monotonic()

    def run(self, duration_s: float = 0.0) -> None:
        self._open()
        threading.Thread(target=self._say_what_it_waits_for, args=(time.monotonic(),), name="waiting",
                         daemon=True).start()
        if self.merge_enabled:
            threading.Thread(target=self._merge_loop, name="merge", daemon=True).start()
            threading.Thread(target=self._adopt_loop, name="adopt", daemon=True).start()
        t_map = t_stats = t_ckpt = time.monotonic()
        ckpt_stamp, ckpt_steps = -math.inf, -1
        start = time.monotonic()
        map_period = 1.0 / max(0.5, self.cfg.slam.map_rate_hz)
        log.info("agent %s up: frame %s, camera %s, behaviour %s", self.name, self.frame,
                 "on" if self.camera_on else "off", self.rcfg.behavior)
        while not self.stop_event.is_set():
            if duration_s and time.monotonic() - start > duration_s:
                break
            if self.camera_on:
                self._drain_odom()
                self._drain_peers()
                if self.camera_event.wait(LOOP_WAIT_S):
                    self.camera_event.clear()
                    cam, self.camera_slot = self.camera_slot, None
                    if cam is not None:
                        self._drain_odom()
                        self._drain_peers()
                        self._process_camera(cam)
            else:
                # no camera (a dataset replay): odometry and detections in arrival order, the
                # schedule of core.run_recorded: a step per detections message, and odometry
                # alone advances the estimate once IDLE_STEP_S passed without a step. With a
                # camera every frame is a step, so steps (and commands) happen at frame
                # instants only, as lockstep reproducibility needs.
                try:
                    m = self.det_q.get(timeout=LOOP_WAIT_S)
                except queue.Empty:
                    m = None
                if isinstance(m, msgs.Odom):
                    self.last_odom = m
                    self._motion_only_if_stale()
                elif m is not None:
                    self._process_detections(m)
            now = time.monotonic()
            if now - t_map >= map_period:
                self._publish_map()
                t_map = now
            if now - t_stats >= stats_period_s(len(self.peers.peers)):
                self._publish_stats()
                t_stats = now
            # every checkpoint_s of wall time and of simulated time (a slow run writes no more
            # often than its state changes), and once when the inputs stop (a frozen state)
            if now - t_ckpt >= self.checkpoint_s and self.core.stats.steps != ckpt_steps and (
                    self.stamp - ckpt_stamp >= self.checkpoint_s or now - self.last_input_at >= IDLE_WALL_S):
                ckpt_steps = self.core.stats.steps
                self.save_checkpoint()
                t_ckpt, ckpt_stamp = now, self.stamp

    def close(self) -> None:
        self.stop_event.set()
        try:
            if self.behaviour.drives and self.pub:
                self.pub["cmd"].put(msgs.encode(msgs.CmdVel(stamp=self.stamp, linear=0.0, angular=0.0)))
            if self.pub:
                self._publish_map()
                self._publish_stats()
        except Exception as e:  # noqa: BLE001 - best effort while closing
            log.debug("final publish failed: %s", e)
        self.save_checkpoint()
        if self.session is not None:
            try:
                if self.token is not None:
                    self.token.undeclare()
                self.session.close()
            except Exception as e:  # noqa: BLE001
                log.debug("close: %s", e)


def _load_kernels(camera: bool) -> None:
    """Load the compiled SEIF (and, with a camera, detector) kernels before the session opens:
    from numba's cache that takes about 0.5 s of CPU per process, which the first filter step
    would otherwise pay with its input queued behind it (a hundred agents starting together
    spent their first 25 s of data on it). The launchers compile the cache once beforehand
    (fleet.supervisor.warm_seif_kernels); a failure here only moves the cost to the first step."""
    from . import seif_kernels

    if not seif_kernels.AVAILABLE:
        return
    try:
        seif_kernels.warm()
        if camera:
            from . import detect_kernels

            detect_kernels.warm()
    except Exception as e:  # noqa: BLE001 - the kernels compile again at the first step
        log.debug("loading the kernels ahead failed: %s", e)


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    cfg = fconfig.load(args.fleet)
    net = secure_net(cfg, args.fleet, args.identity or args.robot, net_from_args(agent_net(cfg), args.listen, args.connect))
    agent = Agent(cfg, args.robot, net, args.state_dir, args.checkpoint_s, merge=not args.no_merge)
    _load_kernels(agent.camera_on)
    got: list[int] = []

    def on_signal(signum, _frame) -> None:
        got.append(signum)
        agent.stop_event.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    try:
        agent.run()
    except BusError as e:            # the session could not open (or no router answered before a signal)
        if not got:
            print(f"fleet agent: {e}", file=sys.stderr)
            return 1
    finally:
        agent.close()
    if got:
        return 130 if got[0] == signal.SIGINT else 143
    return 0


if __name__ == "__main__":
    sys.exit(main())
