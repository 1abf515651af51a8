"""The live MR.CLAM replay: a Zenoh publisher shell plus one ``fleet agent`` per robot.

Publishes, in recorded-time order and scaled by ``--speed`` (recorded seconds since t0):
- ``robot/robotN/odom``: msgs.Odom with the integrated odometry pose (datasets/mrclam.py) and
  the commanded twist, at every recorded odometry stamp;
- ``robot/robotN/detections``: msgs.Detections per scan, landmarks as ``id`` (subject number),
  robots as ``robot: "robotK"``, with ``odom_pose`` = the odometry pose at the scan instant;
- ``sim/clock`` (msgs.Clock, 10 Hz recorded), ``sim/truth/robotN`` (10 Hz, evaluation only) and
  ``sim/world`` (landmark truth and the robots' true start poses, once a second).
It starts the agents as subprocesses (``python -m fleet agent FLEET --robot robotN
--connect EP``), waits for their liveliness tokens, replays, waits for each agent's map to
catch up with the last scan and for their merged maps to settle on one set of posteriors
(the same ``versions``), stops them (SIGINT, then SIGKILL after a grace period). The run
directory (recording.mcap of every key expression, and robot/*/pose, map, merged, stats as
files) is written by fleet.recorder.RunRecorder, as for ``fleet up``; truth.tum is then
rewritten from the dataset's full-rate groundtruth.
"""

from __future__ import annotations

import heapq
import logging
import os
import signal
import subprocess
import sys
import time

from datasets import mrclam
from fleetlib import keys, msgs
from fleetlib.bus import NetConfig, open_session

from . import settle
from .dataset_files import write_truth
from .supervisor import fleet_argv, warm_seif_kernels

log = logging.getLogger("fleet.dataset_replay")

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
    from .recorder import RunRecorder

    fleet = os.path.join(run_dir, "fleet.toml")
    names = sorted(ds.robots, key=lambda n: ds.robots[n].subject)
    session = open_session(NetConfig(listen=tuple(listen), connect=tuple(connect)))
    rec = RunRecorder(run_dir, robots=names, start_poses={n: list(ds.robots[n].start_pose) for n in names},
                      camera_hz=0, record_mcap=not getattr(args, "no_mcap", False))
    rec.attach(session)
    pubs: dict[str, object] = {}

    def pub(key):
        if key not in pubs:
            pubs[key] = session.declare_publisher(key)
        return pubs[key]

    procs: dict[str, subprocess.Popen] = {}
    logs = []
    rc = 0
    try:
        warm_seif_kernels(lambda m: print(f"fleet dataset: {m}", file=sys.stderr))
        for n in names:
            lf = open(os.path.join(run_dir, "logs", f"agent-{n}.log"), "w")
            logs.append(lf)
            cmd = fleet_argv("agent", fleet, "--robot", n)
            for ep in listen:
                cmd += ["--connect", ep]
            procs[n] = subprocess.Popen(cmd, stdout=lf, stderr=subprocess.STDOUT)
        if not _wait(lambda: rec.alive >= set(names) or any(p.poll() is not None for p in procs.values()),
                     args.agent_timeout):
            log.warning("agents alive after %.0f s: %s", args.agent_timeout, sorted(rec.alive))
        dead = [n for n, p in procs.items() if p.poll() is not None]
        if dead:
            print(f"fleet dataset: agent(s) {dead} exited early (see {run_dir}/logs)", file=sys.stderr)
            return 1
        # their sensor subscriptions known here too, else the first messages reach nobody
        sensor_keys = [k for n in names for k in (keys.odom(n), keys.detections(n))]
        if not _wait(lambda: all(pub(k).matching_status.matching for k in sensor_keys), args.agent_timeout):
            log.warning("no subscriber of %s after %.0f s; replaying anyway",
                        ", ".join(k for k in sensor_keys if not pub(k).matching_status.matching), args.agent_timeout)
        wall0 = time.monotonic()
        n_pub = 0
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

        # the agents' last maps and merge rounds on the final posteriors (fleet.settle)
        res = settle.wait(rec, names, 30.0)
        if not res["settled"]:
            log.warning("after %.0f s, still waiting for %s", res["seconds"],
                        "; ".join(f"{n}: {why}" for n, why in res["pending"].items()))
        _wait(lambda: all(rec.robots[n].stats is not None for n in names if n in rec.robots), 3.0)
    except KeyboardInterrupt:
        rc = 130
    finally:
        _stop(procs)
        rec.flush_queue()
        rec.close()
        session.close()
        for lf in logs:
            lf.close()
    write_truth(run_dir, ds, ds.duration_s)  # the full-rate groundtruth, not the 10 Hz sim/truth
    if rc == 0:
        print(run_dir)
    return rc
