"""`fleet bench swarm --agents 100 --hosts 4 [--partition CUT_S:HEAL_S] --json`: real agents on
network-namespace hosts, one Zenoh router per host, and a partition that heals.

Topology (needs root and iproute2; namespaces ``mrs-sw-<run>-h<i>``, addresses in
10.201.0.0/16, all removed at the end, also on failure):

    h0 ---- h1 ---- h2 ---- h3         a chain of veth links, link k: 10.201.k.1 <-> 10.201.k.2
    |       |       |       |
    router  router  router  router      `fleet router`: listens on 127.0.0.1:7447 inside its
    |       |       |       |           host and on its link addresses; connects to the
    agents  agents  agents  agents      router on its left; agents are Zenoh clients of it

Each host also runs a kinematic source (`fleet sim --kinematic --robots ...`: odometry and
landmark detections, no cameras) for its own robots, all on one clock (``--t0``), and an
observer process (``python -m fleet.bench_swarm_netns observe``) that reports what its host sees
once a second. The agents are the real `fleet agent` processes (cameras off, as a dataset
replay runs them), supervised by the launcher's Supervisor (restarted on exit, counted).
Host i simulates the robots of the i-th vertical strip of the field, so robots that share
landmarks mostly share a host.

``--partition CUT_S:HEAL_S`` takes every inter-host link down (``ip link set down``, both
ends) at simulated time CUT_S and up again at HEAL_S: each host keeps mapping and merging on
its own, the routers re-link by themselves after the heal.

Output (one JSON object): ``agents``, ``hosts``, ``consensus_time_s`` (first simulated time
at which every agent's merged map holds every landmark in anyone's own map, from host 0's
observer), ``bus_bytes_per_agent_per_s`` (published by the agents and pulled between them,
per agent and second), ``router_bytes_per_s`` (bytes through the routers: every host's
loopback, clients to router, plus the inter-host links), ``merged_rmse_m_max``,
``merge_cpu_s_per_agent_per_s`` (what the merge rounds took, ``slam.merge_cpu_budget``),
``cpu_s_per_s`` {``router``, ``source``, ``observer``} (CPU of the bench's other processes),
``agent_restarts``, ``lost_maps`` (agents whose own map ever shrank), ``agent_lag_s``
{``median``, ``max``} (how many seconds the agents' filters were behind the sources when
they stopped, from their last checkpoints), and with a partition
``partition`` {``cut_s``, ``heal_s``, ``reconsensus_s`` (seconds after the heal until every
agent's merged map again holds every landmark anyone mapped), ``relinked_s`` (seconds after
the heal until host 0 sees every agent's liveliness token again), ``merges_during_cut``}.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from fleetlib import config, keys, msgs
from fleetlib.errors import MessageError

from . import new as fleet_new
from . import worldgen
from .bench_fleet import proc_cpu_s
from .supervisor import ChildSpec, Supervisor, warm_seif_kernels

NS_PREFIX = "mrs-sw"
PORT = 7447
MERGE_CORES = 0.4           # what all agents' merge rounds may take together (slam.merge_cpu_budget)
ODOM_HZ = 10.0              # the kinematic source's odometry rate (sensors.odometry.rate_hz) ...
DETECTIONS_HZ = 5.0         # ... and its detections' (sensors.camera.rate_hz)


def _progress(msg: str) -> None:
    print(f"[bench swarm] {msg}", file=sys.stderr, flush=True)


# ---------------------------------------------------------------------------------------------
# the fleet file
# ---------------------------------------------------------------------------------------------

def swarm_fleet(n_agents: int, hosts: int, n_landmarks: int, *, seed: int = 7, duration_s: float = 120.0,
                spacing_m: float = 1.2, merge_cores: float = MERGE_CORES, odom_hz: float = ODOM_HZ,
                detections_hz: float = DETECTIONS_HZ, merge_turns: bool = True) -> tuple[str, dict[str, int]]:
    """A field for ``n_agents`` camera-less robots (Zenoh clients) and each robot's host."""
    poses = fleet_new.layout_poses(n_agents, "grid", spacing_m)
    half = worldgen.field_half_extent(n_agents, n_landmarks, poses)
    world = worldgen.field_world(n_landmarks, [p[:2] for p in poses], half, seed=seed)
    names = [f"r{k + 1:03d}" for k in range(n_agents)]
    order = sorted(range(n_agents), key=lambda k: (poses[k][0], poses[k][1]))     # strips along x
    host_of = {names[k]: min(hosts - 1, rank * hosts // n_agents) for rank, k in enumerate(order)}
    text = fleet_new.render(names, poses, world="field", behavior="teleop", seed=seed, duration_s=duration_s,
                             half_extent_m=half, forward_m=0.5, command=f"fleet bench swarm --agents {n_agents}",
                             world_text=fleet_new.world_toml(world, f"# A swarm field: {n_agents} robots, "
                                                                     f"{n_landmarks} landmarks."))
    text = text.replace('[network]\nlisten = ["tcp/127.0.0.1:7447"]  # where the simulator listens; agents connect there',
                        '[network]\nmode = "client"                  # every process is a client of its host\'s router\n'
                        f'connect = ["tcp/127.0.0.1:{PORT}"]')
    text += ("\n[sensors.camera]\nenabled = false                  # odometry and detections from the kinematic source\n"
             f"rate_hz = {detections_hz:g}\n\n[sensors.odometry]\nrate_hz = {odom_hz:g}\n")
    # merge rounds grow with the peers held (about 0.1 CPU-s for 100 maps): the agents share
    # merge_cores of this machine's cores for merging, the rest is theirs and the routers'
    budget = min(0.1, merge_cores / n_agents)
    text = text.replace("[slam]\n", f"[slam]\nmerge_cpu_budget = {budget:.4g}        # {n_agents} agents share "
                                    f"{merge_cores:g} of a core for merging\n", 1)
    if not merge_turns:
        text = text.replace("[slam]\n", "[slam]\nmerge_turns = false              # every robot computes every round\n", 1)
    config.loads(text)
    return text, host_of


# ---------------------------------------------------------------------------------------------
# hosts: network namespaces
# ---------------------------------------------------------------------------------------------

def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check)


class Hosts:
    """``n`` network namespaces in a chain of veth links (see the module docstring)."""

    def __init__(self, n: int, tag: str) -> None:
        self.n = n
        self.names = [f"{NS_PREFIX}-{tag}-h{i}" for i in range(n)]
        self.links = [(f"sw{tag}l{k}a", f"sw{tag}l{k}b") for k in range(n - 1)]   # (on h_k, on h_k+1)
        self.up = False

    def __enter__(self) -> "Hosts":
        try:
            for ns in self.names:
                _ip("netns", "add", ns)
                _ip("-n", ns, "link", "set", "lo", "up")
            for k, (a, b) in enumerate(self.links):
                _ip("link", "add", a, "type", "veth", "peer", "name", b)
                _ip("link", "set", a, "netns", self.names[k])
                _ip("link", "set", b, "netns", self.names[k + 1])
                _ip("-n", self.names[k], "addr", "add", f"10.201.{k}.1/24", "dev", a)
                _ip("-n", self.names[k + 1], "addr", "add", f"10.201.{k}.2/24", "dev", b)
                _ip("-n", self.names[k], "link", "set", a, "up")
                _ip("-n", self.names[k + 1], "link", "set", b, "up")
        except (subprocess.CalledProcessError, OSError) as e:
            self.close()
            err = getattr(e, "stderr", "") or str(e)
            raise RuntimeError(f"cannot create the network namespaces (needs root and iproute2): {err.strip()}") from None
        self.up = True
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        for ns in self.names:
            _ip("netns", "del", ns, check=False)          # removes its veth ends too

    def exec(self, i: int, argv: list[str]) -> list[str]:
        return ["ip", "netns", "exec", self.names[i], *argv]

    def router_argv(self, i: int) -> list[str]:
        listen = [f"tcp/127.0.0.1:{PORT}"]
        if i < self.n - 1:
            listen.append(f"tcp/10.201.{i}.1:{PORT}")
        connect = [f"tcp/10.201.{i - 1}.1:{PORT}"] if i > 0 else []
        return [a for ep in listen for a in ("--listen", ep)] + [a for ep in connect for a in ("--connect", ep)]

    def set_links(self, up: bool) -> None:
        state = "up" if up else "down"
        for k, (a, b) in enumerate(self.links):
            _ip("-n", self.names[k], "link", "set", a, state)
            _ip("-n", self.names[k + 1], "link", "set", b, state)

    def bytes(self) -> dict[str, int]:
        """{"loopback": tx bytes on every host's lo, "links": tx bytes on every inter-host link end}."""
        out = {"loopback": 0, "links": 0}
        for ns in self.names:
            p = _ip("-n", ns, "-s", "-j", "link", "show", check=False)
            try:
                for dev in json.loads(p.stdout or "[]"):
                    tx = int(dev.get("stats64", {}).get("tx", {}).get("bytes", 0))
                    out["loopback" if dev.get("ifname") == "lo" else "links"] += tx
            except (ValueError, TypeError):
                pass
        return out


# ---------------------------------------------------------------------------------------------
# the observer (a process inside one host)
# ---------------------------------------------------------------------------------------------

def observe_main(argv: list[str]) -> int:
    """One JSON line a second on stdout: what this host sees of the swarm."""
    import zenoh

    from fleetlib.bus import NetConfig, open_session

    ap = argparse.ArgumentParser(prog="swarm observer")
    ap.add_argument("--connect", required=True)
    ap.add_argument("--mine", default="", help="agents on this host (their bytes are counted here)")
    ap.add_argument("--all", action="store_true", help="also every other host's maps and stats (host 0)")
    args = ap.parse_args(argv)
    mine = set(filter(None, args.mine.split(",")))
    lock = threading.Lock()
    st = {"clock": 0.0, "own": {}, "merged": {}, "merged_stamp": {}, "stats": {}, "bytes": {n: 0 for n in mine},
          "alive": set(), "errors": 0}

    def dec(data, cls):
        try:
            return msgs.decode(data, cls)
        except MessageError:
            st["errors"] += 1
            return None

    # host 0 pulls a merged map it missed: a put lost on a congested link between routers
    # would otherwise leave an agent without a merged map here until its next merge, minutes
    # later with a hundred agents. Stats tell the merges an agent made (they are small and
    # arrive); an agent whose count is ahead of the map held is asked for its latest
    # (``robot/<name>/merged`` as a queryable), a few at a time, each at most every 5 s.
    recv_at: dict[str, float] = {}          # wall time the last merged map of a robot arrived
    held_merges: dict[str, int] = {}        # the merge count the merged map held is from
    pulled_at: dict[str, float] = {}
    in_flight: set[str] = set()
    st["merged_pulls"] = st["merged_pulled"] = 0

    def _hold_merged(n, m):
        if m.stamp < st["merged_stamp"].get(n, -1e18):
            return False
        st["merged"][n] = {"ids": sorted({lm.id for lm in m.landmarks}), "frame": m.frame,
                           "lms": {lm.id: lm.mean for lm in m.landmarks}}
        st["merged_stamp"][n] = m.stamp
        return True

    def pull_merged(n, merges):
        def on_reply(reply):
            if reply.ok is None:
                return
            m = dec(reply.ok.payload.to_bytes(), msgs.Merged)
            if m is not None:
                with lock:
                    if _hold_merged(n, m):
                        st["merged_pulled"] += 1
                    held_merges[n] = max(held_merges.get(n, 0), merges)

        def on_done():
            with lock:
                in_flight.discard(n)

        in_flight.add(n)
        pulled_at[n] = time.monotonic()
        st["merged_pulls"] += 1
        try:
            s.get(keys.merged(n), zenoh.handlers.Callback(on_reply, on_done), timeout=5.0,
                  congestion_control=zenoh.CongestionControl.DROP)
        except Exception:  # noqa: BLE001 - a failed pull is retried
            in_flight.discard(n)

    def pull_missed() -> None:
        now = time.monotonic()
        with lock:
            behind = [n for n, v in st["stats"].items()
                      if v["merges"] + v["adoptions"] > held_merges.get(n, 0) and n not in in_flight
                      and now - recv_at.get(n, -1e9) >= 3.0 and now - pulled_at.get(n, -1e9) >= 5.0]
            behind = sorted(behind, key=lambda n: pulled_at.get(n, -1e9))[:max(0, 8 - len(in_flight))]
            for n in behind:
                pull_merged(n, st["stats"][n]["merges"] + st["stats"][n]["adoptions"])

    def on_agent(sample):
        key = str(sample.key_expr)
        n, topic = keys.robot_of(key), key.rsplit("/", 1)[1]
        data = sample.payload.to_bytes()
        with lock:
            if n in mine:
                st["bytes"][n] += len(data)
        if topic == "landmarks":
            # a robot's own map's landmark ids: its correspondence list (announced when it
            # changes and every 2 s), not its map at 2 Hz, so that host 0's observer, which
            # hears every agent, decodes half as many messages (a hundred agents)
            m = dec(data, msgs.Landmarks)
            if m is not None:
                with lock:
                    st["own"][n] = sorted(set(m.ids))
        elif topic == "merged":
            m = dec(data, msgs.Merged)
            if m is not None:
                with lock:
                    _hold_merged(n, m)
                    recv_at[n] = time.monotonic()
        elif topic == "stats":
            m = dec(data, msgs.AgentStats)
            if m is not None:
                with lock:
                    if time.monotonic() - recv_at.get(n, -1e9) < 3.0:
                        held_merges[n] = m.merges + m.adoptions   # the merged map just received is this one's
                    st["stats"][n] = {"merges": m.merges, "adoptions": m.adoptions, "turns_left": m.turns_left,
                                      "views_adopted": m.views_adopted,
                                      "bytes_exchanged": m.bytes_exchanged,
                                      "landmarks": m.landmarks, "steps": m.steps, "merge_cpu_s": m.merge_cpu_s}

    def on_clock(sample):
        m = dec(sample.payload.to_bytes(), msgs.Clock)
        if m is not None:
            with lock:
                st["clock"] = max(st["clock"], m.stamp)

    def on_alive(sample):
        n = keys.robot_of(str(sample.key_expr))
        with lock:
            (st["alive"].add if sample.kind == zenoh.SampleKind.PUT else st["alive"].discard)(n)

    s = open_session(NetConfig(mode="client", connect=(args.connect,)))
    # every robot's maps and stats with --all (host 0 judges consensus); otherwise, and for the
    # topics only counted, this host's robots alone: an observer must not pull traffic across
    # the inter-host links that no agent asked for
    topics = {"map": keys.map_, "merged": keys.merged, "stats": keys.stats, "detections": keys.detections,
              "pose": keys.pose, "landmarks": keys.landmarks, "cmd_vel": keys.cmd_vel}
    subs = []
    for t, key_of in topics.items():
        if args.all and t in ("landmarks", "merged", "stats"):
            subs.append(s.declare_subscriber(keys.all_robots(t), on_agent))
        else:
            subs += [s.declare_subscriber(key_of(n), on_agent) for n in sorted(mine)]
    subs.append(s.declare_subscriber(keys.SIM_CLOCK, on_clock))
    subs.append(s.liveliness().declare_subscriber(keys.ALL_ROBOTS_ALIVE, on_alive, history=True))
    try:
        while True:
            time.sleep(1.0)
            if args.all:
                pull_missed()
            with lock:
                line = json.dumps({**st, "alive": sorted(st["alive"]), "wall": time.time()})
            print(line, flush=True)
    except (KeyboardInterrupt, BrokenPipeError):
        pass
    finally:
        s.close()
    return 0


class ObserverReader:
    """Reads an observer process's JSON lines (a thread); keeps the history of what it saw."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.proc = proc
        self.lines: list[dict] = []
        self.lock = threading.Lock()
        self.thread = threading.Thread(target=self._read, daemon=True)
        self.thread.start()

    def _read(self) -> None:
        for raw in self.proc.stdout:
            try:
                d = json.loads(raw)
            except ValueError:
                continue
            with self.lock:
                self.lines.append(d)

    @property
    def last(self) -> dict | None:
        with self.lock:
            return self.lines[-1] if self.lines else None


def _lag_summary(state_dir: Path, names: list[str], t_end: float | None) -> dict:
    """{median, max}: how many simulated seconds the agents' filters were behind the sources
    when they stopped, from the agents' last checkpoints (the stamp of each filter's last
    step). An agent short of CPU steps on old input, and its map is an old map. Neither the
    agents' stats nor host 0's observer can tell: on a saturated machine the input waits in
    Zenoh before it reaches an agent, and the observer hears everything late by as much."""
    from robot_agent import checkpoint

    lags = []
    for n in names:
        d = checkpoint.load(state_dir / n / "checkpoint.npz") or {}
        last = d.get("core.last_stamp")
        if t_end is not None and last is not None and np.isfinite(float(np.asarray(last).ravel()[0])):
            lags.append(round(max(0.0, t_end - float(np.asarray(last).ravel()[0])), 1))
    if not lags:
        return {"median": None, "max": None}
    lags.sort()
    return {"median": lags[len(lags) // 2], "max": lags[-1]}


def _consensus(line: dict, names: list[str]) -> tuple[bool, int]:
    holding, union_n = _holding(line, names)
    return bool(union_n) and holding == len(names), union_n


def _holding(line: dict, names: list[str]) -> tuple[int, int]:
    """How many agents' merged maps hold every landmark in anyone's own map; that many landmarks."""
    union = set()
    for ids in line["own"].values():
        union |= set(ids)
    if not union:
        return 0, 0
    return sum(union <= set(line["merged"].get(n, {}).get("ids", [])) for n in names), len(union)


# ---------------------------------------------------------------------------------------------
# the run
# ---------------------------------------------------------------------------------------------

def run(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="fleet bench swarm", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--agents", type=int, default=100)
    ap.add_argument("--hosts", type=int, default=4)
    ap.add_argument("--landmarks", type=int, default=None, metavar="M", help="default: 2 per host-strip robot row, 12..48")
    ap.add_argument("--duration", type=float, default=90.0, metavar="S", help="simulated seconds (default 90)")
    ap.add_argument("--partition", default=None, metavar="CUT_S:HEAL_S", help="links down at CUT_S, up at HEAL_S")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--merge-cores", type=float, default=MERGE_CORES, metavar="C",
                    help=f"cores all agents' merge rounds may take together (slam.merge_cpu_budget = C / agents, "
                         f"at most 0.1 each; default {MERGE_CORES:g})")
    ap.add_argument("--merge-turns", choices=("on", "off"), default="on",
                    help="slam.merge_turns (default on; off: every agent computes every merge round)")
    ap.add_argument("--odom-hz", type=float, default=ODOM_HZ, metavar="HZ",
                    help=f"each robot's odometry rate (default {ODOM_HZ:g})")
    ap.add_argument("--detections-hz", type=float, default=DETECTIONS_HZ, metavar="HZ",
                    help=f"each robot's detections rate (default {DETECTIONS_HZ:g})")
    ap.add_argument("--keep", default=None, metavar="DIR", help="keep the fleet file and logs in DIR")
    ap.add_argument("--json", action="store_true", help="accepted for `fleet bench swarm --json`")
    args = ap.parse_args(argv)
    if args.agents < 2 or args.hosts < 1 or args.agents < args.hosts:
        ap.error("--agents must be at least 2 and at least --hosts")
    cut = heal = None
    if args.partition:
        try:
            cut, heal = (float(x) for x in args.partition.split(":"))
        except ValueError:
            ap.error(f"--partition must be CUT_S:HEAL_S, got {args.partition!r}")
        if not 0 < cut < heal < args.duration or args.hosts < 2:
            ap.error("--partition needs 0 < CUT_S < HEAL_S < --duration and at least 2 hosts")
    m = args.landmarks or max(12, min(48, args.agents // 2))
    with tempfile.TemporaryDirectory(prefix="mrslam-bench-swarm-") as tmp:
        work = Path(args.keep) if args.keep else Path(tmp)
        if (work / "run").exists():
            shutil.rmtree(work / "run")
        work.mkdir(parents=True, exist_ok=True)
        return _run(args, work, m, cut, heal)


def _run(args, work: Path, n_landmarks: int, cut: float | None, heal: float | None) -> dict:
    text, host_of = swarm_fleet(args.agents, args.hosts, n_landmarks, seed=args.seed, duration_s=args.duration,
                                  merge_cores=args.merge_cores, odom_hz=args.odom_hz,
                                  detections_hz=args.detections_hz, merge_turns=args.merge_turns == "on")
    fleet = work / "swarm.toml"
    fleet.write_text(text)
    cfg = config.load(fleet)
    names = [r.name for r in cfg.robots]
    per_host = [[n for n in names if host_of[n] == i] for i in range(args.hosts)]
    rd = work / "run"
    py = [sys.executable, "-m", "fleet"]
    env = {"PYTHONPATH": os.environ.get("PYTHONPATH", "")} if os.environ.get("PYTHONPATH") else None
    tag = f"{os.getpid() % 100000}"
    sup = Supervisor()
    t0: float | None = None            # the sources' clock origin (Unix time), once they start
    observers: list[ObserverReader] = []
    obs_procs: list[subprocess.Popen] = []
    with Hosts(args.hosts, tag) as hosts:
        try:
            for i in range(args.hosts):
                sup.add(ChildSpec(f"router-{i}", hosts.exec(i, [*py, "router", str(fleet), *hosts.router_argv(i)]),
                                  rd / "logs" / f"router-{i}.log", env=env))
                sup.start(f"router-{i}")
            time.sleep(0.5)       # the routers bind their ports (a client that comes first just retries)
            for i, group in enumerate(per_host):
                p = subprocess.Popen(hosts.exec(i, [sys.executable, "-m", "fleet.bench_swarm_netns", "observe",
                                                    "--connect", f"tcp/127.0.0.1:{PORT}", "--mine", ",".join(group),
                                                    *(["--all"] if i == 0 else [])]),
                                     stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                                     env={**os.environ, **(env or {})}, start_new_session=True)
                obs_procs.append(p)
                observers.append(ObserverReader(p))
            warm_seif_kernels(_progress)
            for i, group in enumerate(per_host):
                for n in group:
                    sup.add(ChildSpec(f"agent-{n}", hosts.exec(i, [*py, "agent", str(fleet), "--robot", n,
                                                                   "--connect", f"tcp/127.0.0.1:{PORT}",
                                                                   "--state-dir", str(rd / "state" / n)]),
                                      rd / "logs" / f"agent-{n}.log", restart=True, env=env))
                    sup.start(f"agent-{n}")
            _progress(f"{args.agents} agents on {args.hosts} hosts ({', '.join(str(len(g)) for g in per_host)}), "
                      f"{n_landmarks} landmarks; waiting for every agent")
            t_wait = time.monotonic()
            while True:
                sup.poll()
                lines = [o.last for o in observers]
                if all(ln is not None for ln in lines) and set(names) <= set(lines[0]["alive"]):
                    break
                if time.monotonic() - t_wait > 60 + 3.0 * args.agents:
                    seen = set(lines[0]["alive"]) if lines[0] else set()
                    raise RuntimeError(f"agents not alive after {time.monotonic() - t_wait:.0f} s: "
                                       f"{sorted(set(names) - seen)[:10]}")
                time.sleep(0.5)
            _progress(f"all {args.agents} agents alive after {time.monotonic() - t_wait:.0f} s; starting the sources")
            t0 = time.time() + 1.0
            for i, group in enumerate(per_host):
                sup.add(ChildSpec(f"source-{i}", hosts.exec(i, [*py, "sim", str(fleet), "--kinematic", "--robots",
                                                                ",".join(group), "--t0", repr(t0),
                                                                "--duration", str(args.duration + 60)]),
                                  rd / "logs" / f"source-{i}.log", env=env))
                sup.start(f"source-{i}")
            pids = {n: sup.children[f"agent-{n}"].pid for n in names}
            cpu0 = {n: proc_cpu_s(p) for n, p in pids.items()}
            others = {c: sup.children[c].pid for c in sup.children if c.startswith(("router", "source"))}
            others.update({f"observer-{i}": p.pid for i, p in enumerate(obs_procs)})
            ocpu0 = {c: proc_cpu_s(p) for c, p in others.items()}
            b0, w0 = hosts.bytes(), time.monotonic()
            consensus_s = reconsensus_s = relinked_s = None
            union_n = 0
            shrunk: set[str] = set()
            last_lm: dict[str, int] = {}
            merges_at_cut: dict[str, int] = {}
            merges_during_cut = None
            state = "before"
            next_note = time.monotonic() + 10
            while True:
                now_s = time.time() - t0
                if now_s >= args.duration:
                    break
                for ex in sup.poll():
                    if ex.name.startswith(("router", "source")):
                        raise RuntimeError(f"{ex.name} exited with status {ex.returncode}")
                if cut is not None and state == "before" and now_s >= cut:
                    hosts.set_links(False)
                    state = "cut"
                    merges_at_cut = _merges(observers)
                    _progress(f"t={now_s:.1f} s: links between hosts down")
                if heal is not None and state == "cut" and now_s >= heal:
                    merges_during_cut = sum(_merges(observers).get(n, 0) - merges_at_cut.get(n, 0) for n in names)
                    hosts.set_links(True)
                    state = "healed"
                    _progress(f"t={now_s:.1f} s: links up again")
                for i, o in enumerate(observers):   # every agent's own map size, from its host's observer
                    ln = o.last
                    if ln is None:
                        continue
                    for n, s in ln["stats"].items():
                        if host_of.get(n) != i:
                            continue
                        if s["landmarks"] < last_lm.get(n, 0):
                            shrunk.add(n)
                        last_lm[n] = max(last_lm.get(n, 0), s["landmarks"])
                ln = observers[0].last
                if ln is not None and state != "cut":
                    ok, k = _consensus(ln, names)
                    if ok and consensus_s is None:
                        consensus_s, union_n = ln["clock"], k
                    if (state == "healed" and relinked_s is None and ln["clock"] >= heal
                            and set(names) <= set(ln["alive"])):
                        relinked_s = ln["clock"] - heal
                        _progress(f"host 0 sees every agent alive again {relinked_s:.1f} s after the heal")
                    # a report stamped before the heal (the observer's last line) does not count
                    if ok and state == "healed" and reconsensus_s is None and ln["clock"] >= heal:
                        reconsensus_s = ln["clock"] - heal
                        _progress(f"consensus again {reconsensus_s:.1f} s after the heal ({k} landmarks)")
                if time.monotonic() >= next_note:
                    next_note = time.monotonic() + 10
                    alive = len(ln["alive"]) if ln else 0
                    k, u = _holding(ln, names) if ln else (0, 0)
                    _progress(f"t={now_s:.1f} s, {state}, host 0 sees {alive} agents alive; {k} merged maps "
                              f"hold all {u} landmarks mapped"
                              + (f" ({ln.get('merged_pulled', 0)} pulled after a lost put)" if ln else ""))
                time.sleep(0.25)
            wall = time.monotonic() - w0
            b1 = hosts.bytes()
            cpu1 = {n: proc_cpu_s(p) for n, p in pids.items()}
            ocpu1 = {c: proc_cpu_s(p) for c, p in others.items()}
            final = observers[0].last or {"stats": {}, "merged": {}}
            restarts = sum(sup.children[f"agent-{n}"].restarts for n in names)
        finally:
            sup.stopping = True
            t_end = time.time() - t0 if t0 is not None else None    # the sources' clock as they stop
            sup.stop([c for c in sup.children if c.startswith("source")], grace_s=5.0)
            sup.stop([c for c in sup.children if c.startswith("agent")], grace_s=10.0)
            sup.stop([c for c in sup.children if c.startswith("router")], grace_s=5.0)
            sup.kill_all()
            sup.close_logs()
            for p in obs_procs:
                p.terminate()
                try:
                    p.wait(timeout=5)
                except subprocess.TimeoutExpired:
                    p.kill()
    pub = 0
    for o in observers:
        ln = o.last or {"bytes": {}}
        pub += sum(ln["bytes"].values())
    pulled = sum(s.get("bytes_exchanged", 0) for s in final["stats"].values()) / 2.0
    sim_s = args.duration
    out = {
        "bench": "swarm",
        "agents": args.agents,
        "hosts": args.hosts,
        "landmarks": n_landmarks,
        "odom_hz": args.odom_hz,
        "detections_hz": args.detections_hz,
        "duration_s": args.duration,
        "consensus_time_s": None if consensus_s is None else round(consensus_s, 2),
        "consensus_landmarks": union_n,
        "bus_bytes_per_agent_per_s": round((pub + pulled) / args.agents / sim_s, 1),
        "router_bytes_per_s": round(((b1["loopback"] - b0["loopback"]) + (b1["links"] - b0["links"])) / wall, 1),
        "inter_host_bytes_per_s": round((b1["links"] - b0["links"]) / wall, 1),
        "merged_rmse_m_max": _rmse_max(cfg, final["merged"]),
        "merged_maps": len(final["merged"]),
        # merged maps host 0 pulled from an agent's queryable after missing its put, and pulls sent
        "merged_maps_pulled": final.get("merged_pulled", 0),
        "merged_pulls": final.get("merged_pulls", 0),
        # the agents host 0 never received a merged map from, with what their stats said
        "without_merged_map": {n: {k: final["stats"].get(n, {}).get(k) for k in ("merges", "landmarks")}
                               for n in names if n not in final["merged"]},
        "merges_per_agent": round(sum(s.get("merges", 0) for s in final["stats"].values()) / args.agents, 2),
        # peers' fresher consensus maps taken, re-expressed, while a round waited for the budget
        "adoptions_per_agent": round(sum(s.get("adoptions", 0) for s in final["stats"].values()) / args.agents, 2),
        # merge rounds left to the member whose turn it was (slam.merge_turns)
        "turns_left_per_agent": round(sum(s.get("turns_left", 0) for s in final["stats"].values()) / args.agents, 2),
        # of the adoptions, the computing member's exact view of the agent (the rest re-expressed)
        "views_adopted_per_agent": round(sum(s.get("views_adopted", 0) for s in final["stats"].values()) / args.agents, 2),
        "merge_turns": args.merge_turns == "on",
        "agent_lag_s": _lag_summary(rd / "state", names, t_end),
        "cpu_s_per_agent_per_s": round(sum(cpu1[n] - cpu0[n] for n in names) / args.agents / wall, 4),
        "merge_cpu_s_per_agent_per_s": round(sum(s.get("merge_cpu_s", 0.0) for s in final["stats"].values())
                                             / max(1, len(final["stats"])) / sim_s, 4),
        "cpu_s_per_s": {role: round(sum(ocpu1[c] - ocpu0[c] for c in others if c.startswith(role)) / wall, 3)
                        for role in ("router", "source", "observer")},
        "agent_restarts": restarts,
        "lost_maps": len(shrunk),
    }
    if cut is not None:
        out["partition"] = {"cut_s": cut, "heal_s": heal,
                            "reconsensus_s": None if reconsensus_s is None else round(reconsensus_s, 2),
                            "relinked_s": None if relinked_s is None else round(relinked_s, 2),
                            "merges_during_cut": merges_during_cut}
    try:
        out["load_average_1min"] = round(os.getloadavg()[0], 2)
    except OSError:
        pass
    return out


def _merges(observers: list[ObserverReader]) -> dict[str, int]:
    out: dict[str, int] = {}
    for o in observers:
        ln = o.last
        if ln:
            for n, s in ln["stats"].items():
                out[n] = max(out.get(n, 0), s["merges"])
    return out


def _rmse_max(cfg: config.FleetCfg, merged: dict) -> float | None:
    import numpy as np

    from .evaluate import landmark_errors

    truth = {lm.id: np.asarray(lm.position[:2], dtype=float) for lm in cfg.world.landmarks}
    out = []
    for r in cfg.robots:
        m = merged.get(r.name)
        if not m:
            continue
        est = {int(j): (np.asarray(mu, dtype=float), None) for j, mu in m["lms"].items()}
        T = None if m["frame"] == "world" else np.asarray(r.pose, dtype=float)
        e = landmark_errors(est, truth, T)
        if e["landmark_rmse_m"] is not None:
            out.append(e["landmark_rmse_m"])
    return round(max(out), 4) if out else None


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "observe":
        sys.exit(observe_main(sys.argv[2:]))
    print("usage: fleet bench swarm ... (python -m fleet.bench_swarm_netns observe is the observer process)",
          file=sys.stderr)
    sys.exit(2)
