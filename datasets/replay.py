"""The live MR.CLAM replay: a Zenoh publisher shell plus one ``fleet agent`` per robot.

Publishes, in recorded-time order and scaled by ``--speed`` (recorded seconds since t0):
- ``robot/robotN/odom``: msgs.Odom with the integrated odometry pose (datasets/mrclam.py) and
  the commanded twist, at every recorded odometry stamp;
- ``robot/robotN/detections``: msgs.Detections per scan, landmarks as ``id`` (subject number),
  robots as ``robot: "robotK"``, with ``odom_pose`` = the odometry pose at the scan instant;
- ``sim/clock`` (msgs.Clock, 10 Hz recorded), ``sim/truth/robotN`` (10 Hz, evaluation only) and
  ``sim/world`` (landmark truth and the robots' true start poses, once a second).
It starts the agents as subprocesses (``python -m fleetlib.cli agent FLEET --robot robotN
--connect EP``), waits for their liveliness tokens, replays, waits for each agent's map to
catch up with the last scan, stops them (SIGINT, then SIGKILL after a grace period) and writes
the run directory from what it received on robot/*/pose, map, merged and stats.
"""

from __future__ import annotations

import heapq
import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np

from fleetlib import keys, msgs
from fleetlib.bus import NetConfig, open_session
from fleetlib.evaluate import tum_lines

from . import mrclam

log = logging.getLogger("datasets.replay")

CLOCK_HZ = 10.0
TRUTH_HZ = 10.0
GRACE_S = 5.0


def events(ds: mrclam.Dataset):
    """(t, order, kind, robot, payload-args) in recorded-time order (a heap merge per robot)."""
    def robot_events(r: mrclam.RobotRecord):
        sc = iter(r.scans)
        nxt = next(sc, None)
        for k in range(len(r.odom_t)):
            t = float(r.odom_t[k])
            while nxt is not None and nxt.t < t:
                yield (nxt.t, 1, "scan", r.name, nxt)
                nxt = next(sc, None)
            yield (t, 0, "odom", r.name, k)
        while nxt is not None:
            yield (nxt.t, 1, "scan", r.name, nxt)
            nxt = next(sc, None)

    t_end = ds.duration_s

    def ticks(hz, kind):
        n = 0
        while n / hz <= t_end:
            yield (n / hz, -1, kind, "", None)
            n += 1

    return heapq.merge(*(robot_events(r) for r in ds.robots.values()), ticks(CLOCK_HZ, "clock"),
                       ticks(TRUTH_HZ, "truth"), ticks(1.0, "world"), key=lambda e: (e[0], e[1]))


def detections_msg(ds: mrclam.Dataset, r: mrclam.RobotRecord, sc: mrclam.Scan) -> msgs.Detections:
    dets = [msgs.Detection(id=int(j), range=float(rg), bearing=float(b)) for j, rg, b in sc.landmarks]
    dets += [msgs.Detection(robot=ds.robot_name(j), range=float(rg), bearing=float(b)) for j, rg, b in sc.robots]
    return msgs.Detections(stamp=float(sc.t), detections=dets, odom_pose=[float(v) for v in r.odom_pose_at(sc.t)])


def world_msg(ds: mrclam.Dataset, t: float) -> msgs.World:
    return msgs.World(stamp=float(t), landmarks=[msgs.WorldLandmark(id=int(j), color=[0.5, 0.5, 0.5],
                                                                    position=[float(p[0]), float(p[1])])
                                                 for j, p in sorted(ds.landmarks.items())],
                      robots=[msgs.WorldRobot(name=n, pose=[float(v) for v in r.start_pose])
                              for n, r in sorted(ds.robots.items())])


class Collector:
    """What the agents publish: every pose, the last map/merged/stats, the map before the first merge."""

    def __init__(self, names):
        self.names = set(names)
        self.lock = threading.Lock()
        self.poses: dict[str, list] = {n: [] for n in names}
        self.frames: dict[str, str] = {}
        self.last: dict[tuple[str, str], dict] = {}
        self.before_merge: dict[str, dict] = {}
        self.alive: set[str] = set()
        self.dropped = 0

    def on_sample(self, sample) -> None:
        key = str(sample.key_expr)
        name = keys.robot_of(key)
        if name not in self.names:
            return
        topic = key.split("/")[-1]
        try:
            obj = msgs.decode_any(sample.payload.to_bytes())
        except Exception:  # noqa: BLE001 - a malformed sample is counted and dropped, never fatal
            self.dropped += 1
            return
        with self.lock:
            if topic == "pose":
                p = obj.get("pose")
                if isinstance(p, list) and len(p) == 3:
                    self.poses[name].append((float(obj.get("stamp", 0.0)), p))
                    self.frames[name] = str(obj.get("frame", self.frames.get(name, "world")))
            elif topic in ("map", "merged", "stats"):
                self.last[(name, topic)] = obj
                if topic == "map" and (name, "merged") not in self.last:
                    self.before_merge[name] = obj

    def on_alive(self, sample) -> None:
        name = keys.robot_of(str(sample.key_expr))
        if name in self.names:
            with self.lock:
                if str(sample.kind).endswith("PUT"):
                    self.alive.add(name)
                else:
                    self.alive.discard(name)


def _wait(cond, timeout_s: float, poll_s: float = 0.05) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(poll_s)
    return cond()


def _stop(procs: dict[str, subprocess.Popen]) -> None:
    for p in procs.values():
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
    end = time.monotonic() + GRACE_S
    for p in procs.values():
        try:
            p.wait(timeout=max(end - time.monotonic(), 0.1))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def run_live(run_dir: str, ds: mrclam.Dataset, args, listen: list[str], connect: list[str]) -> int:
    try:
        import robot_agent.node  # noqa: F401
    except ImportError as e:
        print(f"fleet dataset: the live agent is not available ({e}); use --offline", file=sys.stderr)
        return 1
    fleet = os.path.join(run_dir, "fleet.toml")
    names = sorted(ds.robots, key=lambda n: ds.robots[n].subject)
    col = Collector(names)
    session = open_session(NetConfig(listen=tuple(listen), connect=tuple(connect)))
    subs = [session.declare_subscriber(f"{keys.ROBOT_PREFIX}/*/{t}", col.on_sample) for t in ("pose", "map", "merged", "stats")]
    subs.append(session.liveliness().declare_subscriber(keys.ALL_ROBOTS_ALIVE, col.on_alive, history=True))
    pubs: dict[str, object] = {}

    def pub(key):
        if key not in pubs:
            pubs[key] = session.declare_publisher(key)
        return pubs[key]

    procs: dict[str, subprocess.Popen] = {}
    logs = []
    rc = 0
    try:
        for n in names:
            lf = open(os.path.join(run_dir, "logs", f"agent-{n}.log"), "w")
            logs.append(lf)
            cmd = [sys.executable, "-m", "fleetlib.cli", "agent", fleet, "--robot", n]
            for ep in listen:
                cmd += ["--connect", ep]
            procs[n] = subprocess.Popen(cmd, stdout=lf, stderr=subprocess.STDOUT)
        if not _wait(lambda: col.alive >= set(names) or any(p.poll() is not None for p in procs.values()),
                     args.agent_timeout):
            log.warning("agents alive after %.0f s: %s", args.agent_timeout, sorted(col.alive))
        dead = [n for n, p in procs.items() if p.poll() is not None]
        if dead:
            print(f"fleet dataset: agent(s) {dead} exited early (see {run_dir}/logs)", file=sys.stderr)
            return 1
        wall0 = time.monotonic()
        n_pub = 0
        last_scan = {n: 0.0 for n in names}
        for t, _o, kind, name, arg in events(ds):
            delay = wall0 + t / args.speed - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            if kind == "odom":
                r = ds.robots[name]
                k = arg
                m = msgs.Odom(stamp=t, pose=[float(v) for v in r.odom_pose[k]],
                              twist=[float(v) for v in r.odom_u[k]], seq=int(k))
                pub(keys.odom(name)).put(msgs.encode(m))
            elif kind == "scan":
                pub(keys.detections(name)).put(msgs.encode(detections_msg(ds, ds.robots[name], arg)))
                last_scan[name] = t
            elif kind == "clock":
                pub(keys.SIM_CLOCK).put(msgs.encode(msgs.Clock(stamp=t, real_time_factor=float(args.speed),
                                                               step=int(round(t * CLOCK_HZ)))))
            elif kind == "truth":
                for n, r in ds.robots.items():
                    if r.gt_t[0] <= t <= r.gt_t[-1]:
                        p = r.truth_at([t])[0]
                        pub(keys.truth(n)).put(msgs.encode(msgs.Truth(stamp=t, pose=[float(v) for v in p])))
            elif kind == "world":
                pub(keys.SIM_WORLD).put(msgs.encode(world_msg(ds, t)))
            n_pub += 1
        log.info("replayed %d events in %.1f s", n_pub, time.monotonic() - wall0)

        def caught_up():
            with col.lock:
                return all((n, "map") in col.last and float(col.last[(n, "map")].get("stamp", 0.0)) >= last_scan[n] - 1.0
                           for n in names)

        if not _wait(caught_up, 30.0):
            log.warning("not every agent published a final map")
        _wait(lambda: all((n, "stats") in col.last for n in names), 3.0)
    except KeyboardInterrupt:
        rc = 130
    finally:
        _stop(procs)
        for s in subs:
            s.undeclare()
        session.close()
        for lf in logs:
            lf.close()
    write_live(run_dir, col)
    if rc == 0:
        print(run_dir)
    return rc


def write_live(run_dir: str, col: Collector) -> None:
    for n in col.names:
        d = os.path.join(run_dir, "robots", n)
        os.makedirs(d, exist_ok=True)
        with col.lock:
            poses = sorted(col.poses[n], key=lambda p: p[0])
            if poses:
                with open(os.path.join(d, "estimate.tum"), "w") as fh:
                    fh.write(tum_lines([p[0] for p in poses], np.array([p[1] for p in poses])))
            frame = col.frames.get(n) or (col.last.get((n, "map")) or {}).get("frame")
            if frame:
                with open(os.path.join(d, "frame.txt"), "w") as fh:
                    fh.write(frame + "\n")
            for topic, fname in (("map", "map.json"), ("merged", "merged.json"), ("stats", "stats.json")):
                if (n, topic) in col.last:
                    with open(os.path.join(d, fname), "w") as fh:
                        json.dump(_jsonable(col.last[(n, topic)]), fh, indent=1)
            if n in col.before_merge:
                with open(os.path.join(d, "map_before_merge.json"), "w") as fh:
                    json.dump(_jsonable(col.before_merge[n]), fh, indent=1)


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, bytes):
        return {"bytes": len(obj)}
    return obj
