"""`fleet bench fleet --robots 5,10,20 --duration S --json`: whole fleets, as `fleet up` runs them.

Per case (N robots): ``fleet new -n N --world field --behavior wander`` writes a field sized
for N (fleet.worldgen: 2 landmarks per robot, camera at 5 Hz); then the launcher's own process set
(``launcher.fleet_children``: one ``fleet agent`` per robot, cameras on, and ``fleet sim``)
is started under its ``Supervisor``, agents first and the simulator once every agent's
liveliness token is up, exactly as `fleet up` does, and watched from an observer session
(the launcher's hub). No recorder: the observer subscribes to the agents' keys only, not
to the cameras.

By default the fleet runs as plain `fleet up` does: the simulator paced at the fleet file's
real-time factor (1.0), each agent taking the newest camera frame when it is ready (a busy
agent skips frames: ``frames_processed_min`` is the smallest fraction of its camera frames an
agent processed). ``--lockstep`` runs ``fleet up --lockstep --rtf 0``: the simulator waits
for every agent's acknowledgement of each frame, as fast as the slowest agent allows, so
``real_time_factor`` is the whole fleet's throughput (note: agents that schedule work on
the wall clock, as merging does today, then cost more per simulated second).

Measured over the simulated window [``--warmup``, ``--duration``] (CPU from /proc: user +
system time of each process and, for the simulator, of its render workers):

- ``real_time_factor``: simulated seconds per wall second;
- ``cpu_s_per_agent_per_sim_s`` (mean over agents; ``..._max`` the busiest; ``..._by_thread``:
  the mean split into ``main`` (camera, detection, filter), ``python`` (merge and adopt loops,
  Zenoh's callback threads) and ``native`` (Zenoh's runtime), ``thread_cpu_s``),
  ``cpu_s_sim_per_sim_s``;
- ``bus_bytes_per_agent_per_s``: bytes the agents put on the bus per agent and simulated
  second: everything published on their keys (detections, pose, map, merged, landmarks,
  stats, cmd_vel, frame_ack) plus the posteriors they pulled from each other (AgentStats
  bytes_exchanged counts each transfer at both ends: halved);
- ``merges_per_agent``: AgentStats.merges at the end, mean over agents (consensus maps the agent
  computed); ``adoptions_per_agent`` and ``turns_left_per_agent``: the peers' consensus maps it
  took instead (``views_adopted_per_agent``: of those, the computing member's exact view of the
  robot), and the rounds it left to the member whose turn it was (``slam.merge_turns``);
  ``merge_cpu_s_per_agent_per_sim_s``: the CPU its merge rounds took (AgentStats.merge_cpu_s),
  part of ``cpu_s_per_agent_per_sim_s``;
- ``peers_followed_mean``: how many peers' detections an agent followed (robot_agent.peer_feed:
  the near ones), mean over the stats messages of the window and over agents;
  ``beacons_per_agent_per_sim_s``: the beacons each agent sent to all the others;
- ``consensus_time_s``: the first simulated time at which every robot's merged map holds
  every landmark mapped by anyone (``consensus_landmarks``: the landmarks in any robot's
  own map by the end of the window); None when some robot's merged map never does;
- ``merged_rmse_m_max``: the largest landmark RMSE of the robots' final merged maps against
  the truth, each map put in the world by its robot's true start pose (no fitting);
- ``collisions``: the simulator's contact events (robot_robot, robot_world) over the run, and
  ``events``: the first 20, each {t, kind, a, b, robots: {name: [x, y, theta, v, w]}} (the
  true pose and driven twist of each robot in it as the contact began).
"""

from __future__ import annotations

import argparse
import math
import os
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path

from fleetlib import config, keys, msgs
from fleetlib.bus import NetConfig, open_session
from fleetlib.errors import MessageError

from . import new as fleet_new
from .endpoints import free_port
from .launcher import fleet_children
from .supervisor import Supervisor, warm_seif_kernels

AGENT_TOPICS = ("detections", "pose", "map", "merged", "landmarks", "stats", "cmd_vel", "frame_ack")
CLOCK_TICK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def _progress(msg: str) -> None:
    print(f"[bench fleet] {msg}", file=sys.stderr, flush=True)


def proc_cpu_s(pid: int, children: bool = False) -> float:
    """User + system CPU seconds of a live process (and of its live children), from /proc."""
    def one(p: int) -> float:
        try:
            with open(f"/proc/{p}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
            return (int(fields[11]) + int(fields[12])) / CLOCK_TICK
        except (OSError, IndexError, ValueError):
            return 0.0

    total = one(pid)
    if children:
        for d in os.listdir("/proc"):
            if d.isdigit():
                try:
                    with open(f"/proc/{d}/stat") as f:
                        ppid = int(f.read().rsplit(")", 1)[1].split()[1])
                except (OSError, IndexError, ValueError):
                    continue
                if ppid == pid:
                    total += one(int(d))
    return total


def thread_cpu_s(pid: int) -> dict[str, float]:
    """User + system CPU seconds of a live process's threads by kind, from /proc/PID/task:
    ``main`` (the main thread: an agent's camera and filter loop), ``native`` (threads the
    process's libraries named, Zenoh's runtime among them: rx-N, tx-N, net-N, acc-N, app-N) and
    ``python`` (the other threads, which carry the process's own name: the merge and adopt
    loops, and the Python threads Zenoh runs callbacks on). Threads that ended are not in it."""
    out = {"main": 0.0, "native": 0.0, "python": 0.0}
    try:
        comm = open(f"/proc/{pid}/comm").read().strip()
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return out
    for t in tids:
        try:
            with open(f"/proc/{pid}/task/{t}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
            name = open(f"/proc/{pid}/task/{t}/comm").read().strip()
        except OSError:
            continue
        kind = "main" if t == str(pid) else ("python" if name == comm else "native")
        out[kind] += (int(fields[11]) + int(fields[12])) / CLOCK_TICK
    return out


class Observer:
    """What the bench needs from the bus: clock, status, per-agent bytes, stats, maps."""

    def __init__(self, session, names: list[str]) -> None:
        import zenoh

        self.names = list(names)
        self.lock = threading.Lock()
        self.clock = -math.inf
        self.clock_at = time.monotonic()
        self.status: msgs.SimStatus | None = None
        self.alive: set[str] = set()
        self.bytes = {n: 0 for n in names}
        self.stats: dict[str, msgs.AgentStats] = {}
        self.followed: dict[str, list[int]] = {n: [0, 0] for n in names}   # robot -> [sum, count] of peers_followed
        self.own_ids: dict[str, set[int]] = {n: set() for n in names}
        self.first_merged: dict[str, dict[int, float]] = {n: {} for n in names}   # robot -> id -> first stamp
        self.merged: dict[str, msgs.Merged] = {}
        self.decode_errors = 0
        self._subs = [session.declare_subscriber(keys.SIM_CLOCK, self._on_clock),
                      session.declare_subscriber(keys.SIM_STATUS, self._on_status),
                      session.liveliness().declare_subscriber(keys.ALL_ROBOTS_ALIVE, self._on_alive, history=True)]
        self._subs += [session.declare_subscriber(keys.all_robots(t), self._on_agent) for t in AGENT_TOPICS]
        self._zenoh = zenoh

    def _decode(self, data: bytes, cls):
        try:
            return msgs.decode(data, cls)
        except MessageError:
            self.decode_errors += 1
            return None

    def _on_clock(self, sample) -> None:
        m = self._decode(sample.payload.to_bytes(), msgs.Clock)
        if m is not None:
            with self.lock:
                self.clock, self.clock_at = m.stamp, time.monotonic()

    def _on_status(self, sample) -> None:
        m = self._decode(sample.payload.to_bytes(), msgs.SimStatus)
        if m is not None:
            with self.lock:
                self.status = m

    def _on_alive(self, sample) -> None:
        n = keys.robot_of(str(sample.key_expr))
        with self.lock:
            if sample.kind == self._zenoh.SampleKind.PUT:
                self.alive.add(n)
            else:
                self.alive.discard(n)

    def _on_agent(self, sample) -> None:
        key = str(sample.key_expr)
        n = keys.robot_of(key)
        if n not in self.bytes:
            return
        data = sample.payload.to_bytes()
        topic = key.rsplit("/", 1)[1]
        with self.lock:
            self.bytes[n] += len(data)
        if topic == "stats":
            m = self._decode(data, msgs.AgentStats)
            if m is not None:
                with self.lock:
                    self.stats[n] = m
                    f = self.followed.setdefault(n, [0, 0])
                    f[0], f[1] = f[0] + m.peers_followed, f[1] + 1
        elif topic == "map":
            m = self._decode(data, msgs.Map)
            if m is not None:
                with self.lock:
                    self.own_ids[n] |= {lm.id for lm in m.landmarks}
        elif topic == "merged":
            m = self._decode(data, msgs.Merged)
            if m is not None:
                with self.lock:
                    self.merged[n] = m
                    first = self.first_merged[n]
                    for lm in m.landmarks:
                        first.setdefault(lm.id, float(m.stamp))

    def consensus(self) -> tuple[float | None, int]:
        """(simulated time at which every robot's merged map first held every landmark in
        anyone's own map, or None; how many landmarks that is)."""
        with self.lock:
            union = set().union(*self.own_ids.values())
            if not union:
                return None, 0
            times = [max(self.first_merged[n].get(i, math.inf) for i in union) for n in self.names]
        t = max(times)
        return (None if math.isinf(t) else t), len(union)

    def snapshot(self) -> dict:
        with self.lock:
            return {"clock": self.clock, "bytes": dict(self.bytes), "alive": set(self.alive),
                    "exchanged": {n: s.bytes_exchanged for n, s in self.stats.items()},
                    "steps": {n: s.steps for n, s in self.stats.items()},
                    "steps_stamp": {n: s.stamp for n, s in self.stats.items()},
                    "merges": {n: s.merges for n, s in self.stats.items()},
                    "merge_cpu": {n: s.merge_cpu_s for n, s in self.stats.items()},
                    "adoptions": {n: s.adoptions for n, s in self.stats.items()},
                    "turns_left": {n: s.turns_left for n, s in self.stats.items()},
                    "views_adopted": {n: s.views_adopted for n, s in self.stats.items()},
                    "beacons": {n: s.beacons_sent for n, s in self.stats.items()},
                    "followed": {n: list(v) for n, v in self.followed.items()}}

    def close(self) -> None:
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:  # noqa: BLE001 - the session may be closing
                pass


def _wait(pred, timeout_s: float, what: str, sup: Supervisor | None = None) -> None:
    end = time.monotonic() + timeout_s
    while not pred():
        if sup is not None:
            for ex in sup.poll():
                if ex.name == "sim":
                    raise RuntimeError(f"the simulator exited with status {ex.returncode} while waiting for {what}")
        if time.monotonic() > end:
            raise RuntimeError(f"timed out after {timeout_s:.0f} s waiting for {what}")
        time.sleep(0.05)


def _followed_mean(f0: dict, f1: dict, names) -> float | None:
    """The mean of the agents' ``peers_followed`` over the stats messages between two snapshots."""
    total = sum(f1.get(n, [0, 0])[0] - f0.get(n, [0, 0])[0] for n in names)
    count = sum(f1.get(n, [0, 0])[1] - f0.get(n, [0, 0])[1] for n in names)
    return round(total / count, 2) if count else None


def _rmse_max(cfg: config.FleetCfg, merged: dict[str, msgs.Merged]) -> float | None:
    import msgspec
    import numpy as np

    from .evaluate import landmark_errors, map_landmarks

    truth = {lm.id: np.asarray(lm.position[:2], dtype=float) for lm in cfg.world.landmarks}
    out = []
    for r in cfg.robots:
        m = merged.get(r.name)
        if m is None:
            continue
        T = None if m.frame == "world" else np.asarray(r.pose, dtype=float)
        e = landmark_errors(map_landmarks(msgspec.to_builtins(m)), truth, T)
        if e["landmark_rmse_m"] is not None:
            out.append(e["landmark_rmse_m"])
    return round(max(out), 4) if out else None


def run_case(n: int, *, duration_s: float, warmup_s: float, workdir: Path, lockstep: bool = False,
             landmarks: int | None = None, seed: int = 7, agent_timeout_s: float = 120.0,
             agent_args: tuple[str, ...] = (), camera_hz: float | None = None, merge_turns: bool = True) -> dict:
    fleet = workdir / f"field{n}.toml"
    new_args = ["-n", str(n), "--world", "field", "--behavior", "wander", "--seed", str(seed),
                "--duration", str(duration_s), "-o", str(fleet), "--force"]
    if landmarks is not None:
        new_args += ["--landmarks", str(landmarks)]
    if camera_hz is not None:
        new_args += ["--camera-hz", str(camera_hz)]
    if fleet_new.new_main(new_args) != 0:
        raise RuntimeError(f"fleet new {' '.join(new_args)} failed")
    if not merge_turns:
        text = fleet.read_text()
        if "[slam]\n" not in text:
            raise RuntimeError(f"{fleet}: fleet new wrote no [slam] table")
        fleet.write_text(text.replace("[slam]\n", "[slam]\nmerge_turns = false              # fleet bench fleet "
                                                   "--merge-turns off: every robot computes every round\n", 1))
    cfg = config.load(fleet)
    names = [r.name for r in cfg.robots]
    rd = workdir / f"run{n}"
    if rd.exists():
        shutil.rmtree(rd)              # no checkpoints of an earlier run: every case starts with empty maps
    sim_ep, hub_ep = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    session = open_session(NetConfig(listen=(hub_ep,), connect=(sim_ep,)))
    obs = Observer(session, names)
    sup = Supervisor()
    # the simulator runs past the window (it is stopped once the window is measured)
    for spec in fleet_children(str(fleet), names, rd, sim_ep, hub_ep, duration_s=duration_s + 30.0,
                               lockstep=lockstep, rtf=0.0 if lockstep else None, agent_args=agent_args):
        sup.add(spec)
    try:
        warm_seif_kernels(_progress)
        t_start = time.monotonic()
        for nm in names:
            sup.start(f"agent-{nm}")
        _wait(lambda: set(names) <= obs.snapshot()["alive"], agent_timeout_s, "every agent's liveliness token")
        _progress(f"{n} robots: {len(names)} agents alive after {time.monotonic() - t_start:.1f} s; starting the simulator")
        sup.start("sim")
        pids = {nm: sup.children[f"agent-{nm}"].pid for nm in names}
        sim_pid = sup.children["sim"].pid
        _wait(lambda: obs.snapshot()["clock"] >= warmup_s, 120.0, f"simulated time {warmup_s} s", sup)

        def sample():
            snap = obs.snapshot()
            return (time.monotonic(), snap, {nm: proc_cpu_s(p) for nm, p in pids.items()},
                    proc_cpu_s(sim_pid, children=True), {nm: thread_cpu_s(p) for nm, p in pids.items()})

        w0, s0, a0, c0, t0 = sample()
        next_note = w0 + 10.0
        while True:
            snap = obs.snapshot()
            if snap["clock"] >= duration_s:
                break
            for ex in sup.poll():
                if ex.name == "sim":
                    raise RuntimeError(f"the simulator exited with status {ex.returncode}")
            now = time.monotonic()
            if now >= next_note:
                next_note = now + 10.0
                _progress(f"{n} robots: sim time {snap['clock']:.1f} / {duration_s:g} s, "
                          f"rtf {(snap['clock'] - s0['clock']) / (now - w0):.2f}")
            if now - obs.clock_at > 60.0:
                raise RuntimeError("no sim/clock for 60 s")
            time.sleep(0.05)
        w1, s1, a1, c1, t1 = sample()
        restarts = sum(sup.children[f"agent-{nm}"].restarts for nm in names)
    finally:
        sup.stopping = True            # agents first, then the simulator (SIGINT, then SIGKILL), as fleet up
        sup.stop([f"agent-{nm}" for nm in names], grace_s=10.0)
        sup.stop(["sim"], grace_s=10.0)
        sup.kill_all()
        sup.close_logs()
        obs.close()
        session.close()
    sim_s = s1["clock"] - s0["clock"]
    cpu_agents = {nm: (a1[nm] - a0[nm]) / sim_s for nm in names}
    # by thread kind: main and native as measured, python the rest of the process's total (so
    # threads that ended within the window count there)
    split = {"main": 0.0, "native": 0.0}
    for nm in names:
        for kind in split:
            split[kind] += (t1[nm][kind] - t0[nm][kind]) / sim_s / n
    split["python"] = sum(cpu_agents.values()) / n - split["main"] - split["native"]
    pub = sum(s1["bytes"][nm] - s0["bytes"][nm] for nm in names)
    pulled = sum(s1["exchanged"].get(nm, 0) - s0["exchanged"].get(nm, 0) for nm in names) / 2.0
    rate = cfg.sensors.camera.rate_hz
    # steps over the simulated time between the two stats messages counted (stats come once a
    # second: against the observer's clock, the window ends could be off by up to 5 frames)
    frames = []
    for nm in names:
        span = s1["steps_stamp"].get(nm, 0.0) - s0["steps_stamp"].get(nm, 0.0)
        frames.append((s1["steps"].get(nm, 0) - s0["steps"].get(nm, 0)) / ((span if span > 0 else sim_s) * rate))
    st = obs.status
    coll = dict(st.collisions) if st is not None else {}
    consensus_s, consensus_n = obs.consensus()
    return {
        "robots": n,
        "landmarks": len(cfg.world.landmarks),
        "field_m": round(config.world_bounds(cfg)[1][0] - config.world_bounds(cfg)[0][0], 2),
        "mode": "lockstep" if lockstep else "paced",
        "camera_hz": cfg.sensors.camera.rate_hz,
        "agent_args": list(agent_args),
        "sim_window_s": [round(s0["clock"], 3), round(s1["clock"], 3)],
        "wall_s": round(w1 - w0, 3),
        "real_time_factor": round(sim_s / (w1 - w0), 3),
        "cpu_s_per_agent_per_sim_s": round(sum(cpu_agents.values()) / n, 4),
        "cpu_s_per_agent_per_sim_s_max": round(max(cpu_agents.values()), 4),
        "cpu_s_per_agent_per_sim_s_by_thread": {k: round(v, 4) for k, v in split.items()},
        "cpu_s_sim_per_sim_s": round((c1 - c0) / sim_s, 4),
        "frames_processed_min": round(min(frames), 3),
        "bus_bytes_per_agent_per_s": round((pub + pulled) / n / sim_s, 1),
        "posterior_bytes_per_agent_per_s": round(pulled / n / sim_s, 1),
        "merges_per_agent": round(sum(s1["merges"].get(nm, 0) for nm in names) / n, 2),
        "adoptions_per_agent": round(sum(s1["adoptions"].get(nm, 0) for nm in names) / n, 2),
        "turns_left_per_agent": round(sum(s1["turns_left"].get(nm, 0) for nm in names) / n, 2),
        "views_adopted_per_agent": round(sum(s1["views_adopted"].get(nm, 0) for nm in names) / n, 2),
        "merge_turns": merge_turns,
        "peers_followed_mean": _followed_mean(s0["followed"], s1["followed"], names),
        "beacons_per_agent_per_sim_s": round(sum(s1["beacons"].get(nm, 0) - s0["beacons"].get(nm, 0)
                                                 for nm in names) / n / sim_s, 3),
        "merge_cpu_s_per_agent_per_sim_s": round(sum(s1["merge_cpu"].get(nm, 0.0) - s0["merge_cpu"].get(nm, 0.0)
                                                     for nm in names) / n / sim_s, 4),
        "consensus_time_s": None if consensus_s is None else round(consensus_s, 2),
        "consensus_landmarks": consensus_n,
        "merged_rmse_m_max": _rmse_max(cfg, obs.merged),
        "merged_maps": len(obs.merged),
        "collisions": {"robot_robot": int(coll.get("robot_robot", 0)), "robot_world": int(coll.get("robot_world", 0)),
                       "events": list(st.contact_events) if st is not None else []},
        "lockstep_stalls": st.stalls if st is not None else None,
        "agent_restarts": restarts,
    }


def run(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="fleet bench fleet", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--robots", default="5,10,20", help="comma-separated fleet sizes (default 5,10,20)")
    ap.add_argument("--duration", type=float, default=60.0, metavar="S", help="simulated seconds per case (default 60)")
    ap.add_argument("--warmup", type=float, default=2.0, metavar="S",
                    help="simulated seconds before the measured window starts (default 2)")
    ap.add_argument("--landmarks", type=int, default=None, metavar="M", help="landmarks (default: 2 per robot)")
    ap.add_argument("--lockstep", action="store_true",
                    help="fleet up --lockstep --rtf 0: the simulator waits for every agent (throughput)")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--camera-hz", type=float, default=None, metavar="HZ",
                    help="camera rate (default: a field's, 5 Hz; see fleet new --camera-hz)")
    ap.add_argument("--agent-arg", action="append", default=[], metavar="ARG",
                    help="extra argument for every `fleet agent` (repeatable), e.g. --agent-arg=--no-merge")
    ap.add_argument("--merge-turns", choices=("on", "off"), default="on",
                    help="slam.merge_turns of the generated fleets (default on; off: every robot computes every "
                         "merge round, for a side-by-side comparison)")
    ap.add_argument("--keep", default=None, metavar="DIR", help="keep the fleet files and logs in DIR")
    ap.add_argument("--json", action="store_true", help="accepted for `fleet bench fleet --json`")
    args = ap.parse_args(argv)
    counts = [int(c) for c in args.robots.split(",") if c.strip()]
    if not counts or min(counts) < 1 or not args.duration > args.warmup >= 0:
        ap.error("--robots must list positive counts and --duration must exceed --warmup")
    cases = []
    with tempfile.TemporaryDirectory(prefix="mrslam-bench-fleet-") as tmp:
        work = Path(args.keep) if args.keep else Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        for n in counts:
            _progress(f"{n} robots, {args.duration:g} s simulated ({'lockstep' if args.lockstep else 'paced'})")
            c = run_case(n, duration_s=args.duration, warmup_s=args.warmup, workdir=work, lockstep=args.lockstep,
                         landmarks=args.landmarks, seed=args.seed, agent_args=tuple(args.agent_arg),
                         camera_hz=args.camera_hz, merge_turns=args.merge_turns == "on")
            _progress(f"{n} robots: rtf {c['real_time_factor']}, cpu/agent/sim-s {c['cpu_s_per_agent_per_sim_s']}, "
                      f"collisions {({k: v for k, v in c['collisions'].items() if k != 'events'})}, consensus {c['consensus_time_s']} s")
            cases.append(c)
    try:
        load = round(os.getloadavg()[0], 2)
    except OSError:
        load = None
    return {"bench": "fleet", "cases": cases, "load_average_1min": load, "cpu_count": os.cpu_count(),
            "target": {"robots": 20, "real_time_factor_min": 1.0, "cpu_s_per_agent_per_sim_s_max": 0.04}}
