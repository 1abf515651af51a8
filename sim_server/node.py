"""`fleet sim FLEET`: the Zenoh shell around the simulator core (sim_server.sim).

Publishes per robot ``robot/<name>/odom`` (FIFO, congestion control BLOCK),
``robot/<name>/camera`` (newest-only: congestion control DROP), ``sim/truth/<name>``,
and ``sim/clock``, ``sim/world`` (also a queryable), ``sim/status`` (drop counters,
lockstep stalls, contact events: robot-robot and robot-world collisions); subscribes ``robot/<name>/cmd_vel`` and, for lockstep,
``robot/<name>/frame_ack`` and the agents' liveliness tokens ``robot/*/alive``.
Declares the liveliness token ``sim/ready`` once it is serving. A ``--connect`` endpoint that
does not answer yet is retried in the background (a client waits for its router), and the
log says so after a few seconds.

A cmd_vel that is not msgpack, not a CmdVel/1, not finite or beyond the Kobuki's
hardware limits (0.7 m/s, 3.14 rad/s) is counted per key, logged once per sender
and dropped; it is never clamped.

Lockstep: after publishing camera frame k of every robot, simulated time does not
advance until each robot whose agent is alive has acknowledged frame k on
``robot/<name>/frame_ack`` (or the stall timeout passes, which is counted). Robots
without a live agent never block. A FrameAck may carry the agent's command
(``linear``, ``angular``): it is applied together with the ack, so that a lockstep run
with the same seed is reproducible (a separate cmd_vel may arrive after the ack and
take effect one step later: Zenoh does not order messages of different keys). In lockstep the agents pace the run (as fast as
they consume frames); only an explicit ``--rtf X`` caps it. Free-running, the speed
follows ``sim.real_time_factor`` (0 = as fast as the machine allows) or ``--rtf``.
"""

from __future__ import annotations

import argparse
import math
import logging
import os
import signal
import sys
import threading
import time

from fleetlib import keys, msgs
from fleetlib.bus import DropCounter, NetConfig, net_from_args, open_session, payload_bytes, sender_of
from fleetlib.security import secure_net
from fleetlib.config import FleetCfg, load
from fleetlib.constants import CONTACT_EVENTS_IN_STATUS
from fleetlib.errors import BusError, MessageError, SimError

from .robot import KOBUKI, within_limits
from .sim import Simulator, StepOutput
from fleetlib.cliargs import parse_args

log = logging.getLogger("sim_server")

STATUS_PERIOD_S = 1.0        # wall seconds between sim/status and sim/world messages
RTF_WINDOW_S = 1.0


def auto_render_workers(n_robots: int) -> int:
    """Render processes by default: up to 2 (one per core) once there are 4 robots or more."""
    return min(2, os.cpu_count() or 1) if n_robots >= 4 else 0


def world_msg(sim: Simulator, stamp: float) -> msgs.World:
    cfg = sim.cfg
    return msgs.World(
        stamp=stamp,
        landmarks=[
            msgs.WorldLandmark(id=lm.id, color=list(lm.color), position=[lm.position[0], lm.position[1]])
            for lm in cfg.world.landmarks
        ],
        robots=[
            msgs.WorldRobot(name=r.name, pose=[float(v) for v in sim.truth(r.name)], marker_color=list(sim.marker_colors[r.name]))
            for r in cfg.robots
        ],
        walls=[[list(w.from_[:2]), list(w.to[:2])] for w in cfg.world.walls],
        obstacles=[{"center": list(o.center[:2]), "size": list(o.size[:2])} for o in cfg.world.obstacles],
    )


class SimNode:
    """Serves one Simulator over one Zenoh session."""

    def __init__(
        self, sim: Simulator, session, *, real_time_factor: float, lockstep: bool = False, stall_timeout_s: float = 5.0
    ):
        import zenoh

        self.sim = sim
        self.session = session
        self.rtf = float(real_time_factor)
        self.lockstep = bool(lockstep)
        self.stall_timeout_s = float(stall_timeout_s)
        self.drops = DropCounter()
        self.stalls = 0
        self.measured_rtf = 0.0
        self._lock = threading.Condition()
        self._pending_cmds: dict[str, tuple[float, float]] = {}
        self._acked: dict[str, int] = {n: -1 for n in sim.robots}
        self._alive: set[str] = set()
        self._stop = threading.Event()
        names = list(sim.robots)
        block, drop = zenoh.CongestionControl.BLOCK, zenoh.CongestionControl.DROP
        self.pub_odom = {n: session.declare_publisher(keys.odom(n), congestion_control=block) for n in names}
        self.pub_truth = {n: session.declare_publisher(keys.truth(n), congestion_control=block) for n in names}
        self.pub_cam = {
            n: session.declare_publisher(keys.camera(n), congestion_control=drop, priority=zenoh.Priority.DATA_LOW)
            for n in names
        }
        self.pub_clock = session.declare_publisher(keys.SIM_CLOCK, congestion_control=drop)
        self.pub_world = session.declare_publisher(keys.SIM_WORLD)
        self.pub_status = session.declare_publisher(keys.SIM_STATUS)
        self._subs = [session.declare_subscriber(keys.cmd_vel(n), self._cmd_handler(n)) for n in names]
        self._subs += [session.declare_subscriber(keys.frame_ack(n), self._ack_handler(n)) for n in names]
        self._subs.append(
            session.liveliness().declare_subscriber(keys.ALL_ROBOTS_ALIVE, self._on_alive, history=True)
        )
        self._world_bytes = msgs.encode(world_msg(sim, sim.t))
        self._ack_cmd_stamp: dict[str, float] = {}
        self._queryable = session.declare_queryable(keys.SIM_WORLD, self._on_world_query)
        self._token = None

    # -- Zenoh callbacks (Zenoh threads) -------------------------------------------------------
    def _cmd_handler(self, name: str):
        key = keys.cmd_vel(name)

        def handler(sample) -> None:
            try:
                cmd = msgs.decode(payload_bytes(sample), msgs.CmdVel)
                if not within_limits(cmd.linear, cmd.angular, KOBUKI):
                    raise MessageError(
                        f"cmd_vel ({cmd.linear}, {cmd.angular}) beyond the hardware limits "
                        f"({KOBUKI.max_v_mps} m/s, {KOBUKI.max_w_rps} rad/s)"
                    )
            except MessageError as e:
                self.drops.drop(key, sender_of(sample), str(e))
                return
            with self._lock:
                # a cmd_vel older than a command already applied with a frame_ack is stale
                # (Zenoh keeps no order across keys): ignore it
                if cmd.stamp < self._ack_cmd_stamp.get(name, -math.inf):
                    return
                self._pending_cmds[name] = (cmd.linear, cmd.angular)

        return handler

    def _ack_handler(self, name: str):
        key = keys.frame_ack(name)

        def handler(sample) -> None:
            try:
                ack = msgs.decode(payload_bytes(sample), msgs.FrameAck)
                if (ack.linear is None) != (ack.angular is None):
                    raise MessageError("frame_ack: give both linear and angular, or neither")
                if ack.linear is not None and not within_limits(ack.linear, ack.angular, KOBUKI):
                    raise MessageError(f"frame_ack command ({ack.linear}, {ack.angular}) beyond the hardware limits")
            except MessageError as e:
                self.drops.drop(key, sender_of(sample), str(e))
                return
            with self._lock:
                if ack.linear is not None:          # applied with the ack: before the next step
                    self._pending_cmds[name] = (ack.linear, ack.angular)
                    self._ack_cmd_stamp[name] = ack.stamp
                self._acked[name] = max(self._acked[name], ack.frame)
                self._lock.notify_all()

        return handler

    def _on_alive(self, sample) -> None:
        import zenoh

        name = keys.robot_of(str(sample.key_expr))
        if name not in self.sim.robots:
            return
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                if name not in self._alive:
                    log.info("agent of %s is alive", name)
                    # a newcomer need not acknowledge frames published before it joined
                    self._acked[name] = max(self._acked[name], self.sim.robots[name].frame)
                self._alive.add(name)
            else:
                log.info("agent of %s is gone", name)
                self._alive.discard(name)
            self._lock.notify_all()

    def _on_world_query(self, query) -> None:
        query.reply(keys.SIM_WORLD, self._world_bytes)

    # -- publishing ---------------------------------------------------------------------------
    def publish(self, out: StepOutput) -> None:
        cam = self.sim.camera
        for o in out.odom:
            self.pub_odom[o.name].put(
                msgs.encode(msgs.Odom(stamp=o.stamp, pose=[float(v) for v in o.pose], twist=[float(o.twist[0]), float(o.twist[1])], seq=o.seq))
            )
        for tr in out.truth:
            self.pub_truth[tr.name].put(msgs.encode(msgs.Truth(stamp=tr.stamp, pose=[float(v) for v in tr.pose])))
        if out.odom:
            self.pub_clock.put(
                msgs.encode(msgs.Clock(stamp=self.sim.t, real_time_factor=self.measured_rtf, step=self.sim.steps))
            )
        for f in out.frames:
            self.pub_cam[f.name].put(
                msgs.encode(
                    msgs.Camera(
                        stamp=f.stamp, width=cam.cam.width, height=cam.cam.height, rgb=f.rgb, depth=f.depth.tobytes(),
                        fx=cam.fx, fy=cam.fy, cx=cam.cx, cy=cam.cy, frame=f.frame,
                        odom_pose=[float(v) for v in f.odom_pose],
                    )
                )
            )

    def status_msg(self) -> msgs.SimStatus:
        with self._lock:
            alive = sorted(self._alive)
        with self.drops._lock:                 # written by Zenoh threads
            dropped = dict(self.drops.counts)
        return msgs.SimStatus(
            stamp=self.sim.t, real_time_factor=self.measured_rtf, dropped=dropped,
            robots=list(self.sim.robots), lockstep=self.lockstep, stalls=self.stalls, alive=alive, step=self.sim.steps,
            collisions=dict(self.sim.contacts.counts), collisions_per_robot=dict(self.sim.contacts.per_robot),
            contact_events=[{"t": ev[0], "kind": ev[1], "a": ev[2], "b": ev[3], "robots": st}
                            for ev, st in zip(self.sim.contacts.events[:CONTACT_EVENTS_IN_STATUS],
                                              self.sim.contacts.states)],
        )

    def publish_status(self) -> None:
        self._world_bytes = msgs.encode(world_msg(self.sim, self.sim.t))
        self.pub_world.put(self._world_bytes)
        self.pub_status.put(msgs.encode(self.status_msg()))

    # -- the loop -----------------------------------------------------------------------------
    def stop(self) -> None:
        self._stop.set()
        with self._lock:
            self._lock.notify_all()

    def _apply_commands(self) -> None:
        with self._lock:
            cmds, self._pending_cmds = self._pending_cmds, {}
        for name, (v, w) in cmds.items():
            self.sim.command(name, v, w)

    def _wait_for_acks(self, frames: dict[str, int]) -> None:
        """Lockstep: block until every live agent acked its robot's latest frame (or stall)."""
        deadline = time.monotonic() + self.stall_timeout_s
        next_status = time.monotonic() + STATUS_PERIOD_S
        with self._lock:
            while not self._stop.is_set():
                waiting = [n for n in self._alive if self._acked[n] < frames.get(n, -1)]
                if not waiting:
                    return
                now = time.monotonic()
                if now >= deadline:
                    self.stalls += 1
                    log.warning("lockstep: no frame_ack from %s within %.1f s; proceeding", ",".join(sorted(waiting)), self.stall_timeout_s)
                    return
                if now >= next_status:
                    next_status = now + STATUS_PERIOD_S
                    self._lock.release()
                    try:
                        self.pub_status.put(msgs.encode(self.status_msg()))
                    finally:
                        self._lock.acquire()
                self._lock.wait(timeout=min(0.1, max(deadline - now, 0.0)))

    def serve(self) -> None:
        """Declare readiness (liveliness token ``sim/ready``) and announce the world.

        In lockstep, first ask synchronously which agents are alive, so that agents up
        before the simulator pace it from t = 0 (a reproducible start).
        """
        if self.lockstep:
            import zenoh

            try:
                for reply in self.session.liveliness().get(keys.ALL_ROBOTS_ALIVE, timeout=2.0):
                    if reply.ok is not None:
                        self._on_alive(reply.ok)
            except zenoh.ZError as e:
                log.warning("lockstep: liveliness query failed: %s", e)
            with self._lock:
                log.info("lockstep: agents alive at the start: %s", sorted(self._alive) or "none")
        self._token = self.session.liveliness().declare_token(keys.SIM_READY)
        self.publish_status()

    def run(self, duration_s: float = 0.0) -> None:
        """Step until ``duration_s`` of simulated time (0 = forever) or ``stop()``."""
        sim = self.sim
        wall0, sim0 = time.monotonic(), sim.t
        win_wall, win_sim = wall0, sim.t
        next_status = wall0 + STATUS_PERIOD_S
        while not self._stop.is_set():
            if duration_s > 0 and sim.t >= duration_s - 1e-9:
                break
            self._apply_commands()
            out = sim.step()
            self.publish(out)
            if self.lockstep and out.frames:
                self._wait_for_acks({f.name: f.frame for f in out.frames})
            now = time.monotonic()
            if now - win_wall >= RTF_WINDOW_S:
                self.measured_rtf = (sim.t - win_sim) / (now - win_wall)
                win_wall, win_sim = now, sim.t
            if now >= next_status:
                next_status = now + STATUS_PERIOD_S
                self.publish_status()
            if self.rtf > 0:
                ahead_s = wall0 + (sim.t - sim0) / self.rtf - now
                if ahead_s > 0:
                    time.sleep(ahead_s)
                elif ahead_s < -0.5:      # fell behind (a stall, a slow machine): do not rush
                    wall0, sim0 = now, sim.t
        self.publish(sim.flush())            # frames still being rendered (pipelined)
        self.publish_status()

    def close(self) -> None:
        for ent in [*self._subs, self._queryable, self._token]:
            if ent is not None:
                try:
                    ent.undeclare()
                except Exception as e:  # noqa: BLE001 - best effort at shutdown
                    log.debug("undeclare failed: %s", e)


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="fleet sim", description="Run the pybullet simulator server for a fleet file.")
    ap.add_argument("fleet", nargs="?", default="fleet.toml", help="fleet file (default ./fleet.toml)")
    ap.add_argument("--listen", action="append", metavar="ENDPOINT", help="where the simulator listens (repeatable)")
    ap.add_argument("--connect", action="append", metavar="ENDPOINT", help="endpoint to connect to (repeatable)")
    ap.add_argument("--identity", default="sim", metavar="NAME",
                    help="with [security] mode = \"mtls\": whose certificate the session presents (default sim)")
    ap.add_argument("--duration", type=float, default=None, metavar="S",
                    help="simulated seconds to run (default sim.duration_s; 0 = until interrupted)")
    ap.add_argument("--lockstep", action="store_true", default=None, help="advance only when agents acked frames")
    ap.add_argument("--rtf", type=float, default=None, metavar="X",
                    help="real-time factor (0 = as fast as possible; default sim.real_time_factor, "
                         "or 0 in lockstep)")
    ap.add_argument("--stall-timeout", type=float, default=5.0, metavar="S",
                    help="lockstep: wall seconds to wait for a frame_ack before proceeding (default 5)")
    ap.add_argument("--kinematic", action="store_true",
                    help="no pybullet: odometry and landmark detections only, for swarms (sim_server.kinematic)")
    ap.add_argument("--render-workers", type=int, default=None, metavar="N",
                    help="camera render processes (default: 2 with 4 robots or more, else 0 = in-process)")
    return ap


def net_of(cfg: FleetCfg) -> NetConfig:
    n = cfg.network
    return NetConfig(mode=n.mode, listen=tuple(n.listen), connect=tuple(n.connect), multicast=n.multicast)


def main(argv: list[str] | None = None) -> int:
    import zenoh

    if "--kinematic" in (sys.argv[1:] if argv is None else argv):
        from . import kinematic             # odometry and detections without pybullet (swarms)

        return kinematic.main(argv)
    ap = _parser()
    args = parse_args(ap, argv)
    if isinstance(args, int):
        return args
    cfg = load(args.fleet)
    if args.rtf is not None and args.rtf < 0:
        print("fleet sim: --rtf must be >= 0", file=sys.stderr)
        return 2
    lockstep = bool(args.lockstep) or cfg.sim.lockstep
    # free-running: sim.real_time_factor paces; lockstep: the agents pace (as fast as they
    # consume frames), and only an explicit --rtf caps the speed
    rtf = args.rtf if args.rtf is not None else (0.0 if lockstep else cfg.sim.real_time_factor)
    duration = cfg.sim.duration_s if args.duration is None else args.duration
    net = secure_net(cfg, args.fleet, args.identity, net_from_args(net_of(cfg), args.listen, args.connect))

    got = {"signum": 0}
    node_ref: dict[str, SimNode] = {}
    stopping = threading.Event()

    def on_signal(signum, _frame) -> None:
        got["signum"] = signum
        stopping.set()
        if "node" in node_ref:
            node_ref["node"].stop()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    workers = auto_render_workers(len(cfg.robots)) if args.render_workers is None else max(args.render_workers, 0)
    # before the Zenoh session: the pool forks; pipelined rendering except in lockstep
    sim = Simulator(cfg, render_workers=workers, pipelined=not lockstep)
    session = None
    try:
        try:
            session = open_session(net, wait_s=None, stop=stopping, say=lambda text: log.warning("fleet sim: %s", text))
        except BusError as e:
            if got["signum"]:
                return 128 + got["signum"]
            log.error("%s", e)
            return 1
        node = SimNode(sim, session, real_time_factor=rtf, lockstep=lockstep, stall_timeout_s=args.stall_timeout)
        node_ref["node"] = node
        node.serve()
        log.info(
            "simulating %d robots (%s) on %s; rtf %s, lockstep %s, duration %s s, pid %d",
            len(sim.robots), ",".join(sim.robots),
            f"the router(s) {','.join(net.connect)}" if net.mode == "client" else ",".join(net.listen),
            rtf, lockstep, duration or "inf", os.getpid(),
        )
        if not got["signum"]:
            try:
                node.run(duration)
            except SimError as e:
                if not got["signum"]:      # a render worker lost while stopping is no failure
                    log.error("simulation failed: %s", e)
                    return 1
        node.close()
        if node.drops.total:
            log.info("dropped messages: %s", dict(node.drops.counts))
        log.info("contacts: %s (per robot %s)", sim.contacts.counts, sim.contacts.per_robot)
        for ev in sim.contacts.events[:50]:
            log.info("contact at %.3f s: %s %s - %s", *ev)
    finally:
        if session is not None:
            session.close()
        sim.close()
        for s, h in old.items():
            signal.signal(s, h)
    if got["signum"]:
        return 128 + got["signum"]
    return 0


if __name__ == "__main__":
    sys.exit(main())
