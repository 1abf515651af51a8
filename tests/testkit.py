"""Helpers every test may use (imported as ``testkit``; tests/conftest.py puts tests/ on the path
and wraps the common ones in fixtures).

- ``free_port``, ``fleet_cmd``, ``wait_for``: loopback ports, ``python -m fleet ...``, bounded waits
  that name what was missing (bounds in quiet-machine seconds: ``Budget``, ``patience``; and
  ``scaled`` for subprocess timeouts, ``wait_exit`` for a process that must end by itself); ``wait_accepting``: until an endpoint accepts connections (also
  inside a network namespace), the one way a test waits for a router or simulator to be up;
  ``wait_line``: until a process prints a line;
- ``num_jac``: central-difference Jacobians;
- ``fleet_toml`` / ``write_fleet``: the one fleet-file builder (robots, landmarks, walls, tables);
- ``DATASET1`` / ``need_data``: the real MR.CLAM Dataset 1, when present;
- ``Experiment``: a running fleet (real ``fleet sim`` and ``fleet agent`` processes on free loopback
  ports) and an observer session that records what they publish; ``table_4_2``.
"""

from __future__ import annotations

import inspect
import json
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from fleetlib import bus, config, keys, msgs, se2

ROOT = Path(__file__).resolve().parents[1]
DATASET1 = os.environ.get("MRCLAM_DATASET1", str(ROOT.parent / "shared" / "data" / "mrclam" / "Dataset1"))
need_data = pytest.mark.skipif(
    not os.path.isdir(DATASET1),
    reason=f"MR.CLAM Dataset 1 not found at {DATASET1}: download and unpack it (README, 'Real data'), then "
           "point MRCLAM_DATASET1 at the directory holding Robot1_Odometry.dat ...")


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing is bound to now, below the ephemeral range
    (fleet.endpoints.free_port: an outgoing connection cannot take it before the bind)."""
    from fleet.endpoints import free_port as _free

    return _free("127.0.0.1")


def fleet_cmd(*args: str) -> list[str]:
    """``python -m fleet ARGS...`` with this interpreter (children run the code under test)."""
    return [sys.executable, "-m", "fleet", *args]


MAX_PATIENCE = 8.0


def patience() -> float:
    """How many times slower than a quiet machine this one is now: its load per core (1-minute
    average), between 1 and MAX_PATIENCE. CI's runner is quiet (1); a shared 2-core machine
    with a swarm of processes of other work on it is not."""
    try:
        load = os.getloadavg()[0] / (os.cpu_count() or 1)
    except OSError:
        return 1.0
    return min(max(load, 1.0), MAX_PATIENCE)


def scaled(seconds: float) -> float:
    """A subprocess's timeout (a guard against a hang, not a measurement) for the load now."""
    return seconds * patience()


class Budget:
    """A wait's bound in quiet-machine seconds: while the machine is loaded its wall time counts
    1/patience() as much, up to MAX_PATIENCE times the bound. A wait still returns as soon as its
    condition holds; a real hang is reported later on a loaded machine, never hidden."""

    def __init__(self, seconds: float) -> None:
        self.seconds = seconds
        self.t0 = self.last = time.monotonic()
        self.used = 0.0

    def left(self) -> bool:
        now = time.monotonic()
        self.used += (now - self.last) / patience()
        self.last = now
        return self.used < self.seconds and now - self.t0 < self.seconds * MAX_PATIENCE

    def __str__(self) -> str:
        wall = time.monotonic() - self.t0
        return f"{self.seconds:g} s" + (f" ({wall:.0f} s of wall time on a loaded machine)" if wall > 1.1 * self.seconds
                                        else "")


def wait_for(cond: Callable[[], Any], timeout_s: float = 60.0, what: str = "condition", proc=None,
             poll_s: float = 0.02, detail: Callable[[], str] | None = None):
    """``cond()``'s first truthy value within ``timeout_s`` (a ``Budget``: longer in wall time
    on a loaded machine); AssertionError naming ``what`` on timeout, or as soon as ``proc`` (a
    Popen, or a sequence of them) exits. ``detail()`` (e.g. a log's tail) is appended."""
    procs = [] if proc is None else ([proc] if isinstance(proc, subprocess.Popen) else list(proc))
    budget = Budget(timeout_s)
    while budget.left():
        v = cond()
        if v:
            return v
        for p in procs:
            if p.poll() is not None:
                raise AssertionError(f"{_name(p)} exited ({p.returncode}) while waiting for {what}"
                                     + (":\n" + detail() if detail else ""))
        time.sleep(poll_s)
    raise AssertionError(f"timed out after {budget} waiting for {what}" + (":\n" + detail() if detail else ""))


def wait_exit(proc: subprocess.Popen, timeout_s: float, what: str | None = None,
              detail: Callable[[], str] | None = None) -> int:
    """``proc``'s exit status, once it exits by itself within ``timeout_s`` (a ``Budget``)."""
    wait_for(lambda: proc.poll() is not None, timeout_s, what or f"{_name(proc)} to end", poll_s=0.1, detail=detail)
    return proc.returncode


def _name(p: subprocess.Popen) -> str:
    args = [str(a) for a in (p.args if isinstance(p.args, (list, tuple)) else [p.args])]
    if "-m" in args:                                  # python -m fleet CMD ...: "fleet CMD"
        args = args[args.index("-m") + 1:]
    return "the process " + repr(" ".join(args[:3]))


# `bus.tcp_accepting` in a loop, as a program (run inside a network namespace by `ip netns exec`)
_ACCEPTING = """
import sys, time
from fleetlib.bus import tcp_accepting
ep, end = sys.argv[1], time.monotonic() + float(sys.argv[2])
while not tcp_accepting(ep):
    if time.monotonic() > end:
        sys.exit(1)
    time.sleep(0.05)
"""


def wait_accepting(ep: str, timeout_s: float = 60.0, what: str | None = None, proc=None, netns: str | None = None,
                   detail: Callable[[], str] | None = None) -> None:
    """Until something accepts TCP connections at ``ep`` (``tcp/H:P`` or ``tls/H:P``: a router's,
    a simulator's or a session's listener is up), from this process or, with ``netns``, from
    inside that network namespace (``ip netns exec``). ``what`` names it in the failure message;
    ``proc`` (Popen or sequence) fails the wait as soon as it exits."""
    what = f"{what or 'a listener'} accepting at {ep}" + (f" (from network namespace {netns})" if netns else "")
    if netns is None:
        wait_for(lambda: bus.tcp_accepting(ep), timeout_s, what, proc=proc, poll_s=0.05, detail=detail)
        return
    probe = subprocess.Popen(["ip", "netns", "exec", netns, sys.executable, "-c", _ACCEPTING, ep,
                              str(timeout_s * MAX_PATIENCE)], cwd=ROOT, stderr=subprocess.PIPE, text=True)
    try:
        wait_for(lambda: probe.poll() is not None, timeout_s, what, proc=proc, poll_s=0.05, detail=detail)
    finally:
        if probe.poll() is None:
            probe.kill()
            probe.wait()
    if probe.returncode != 0:
        err = probe.stderr.read().strip()
        raise AssertionError(f"the probe ended ({probe.returncode}) before {what}" + (f": {err[-1000:]}" if err else "")
                             + (":\n" + detail() if detail else ""))


def wait_line(proc: subprocess.Popen, text: str, timeout_s: float = 60.0, stream=None) -> str:
    """Read ``proc``'s stdout (or ``stream``, e.g. its stderr) until a line starting with
    ``text`` (bounded); returns what was read after that line."""
    import selectors

    stream = proc.stdout if stream is None else stream
    fd = stream.fileno()
    sel = selectors.DefaultSelector()
    sel.register(fd, selectors.EVENT_READ)
    buf = b""
    budget = Budget(timeout_s)
    while budget.left():
        lines = buf.split(b"\n")
        for i, line in enumerate(lines[:-1]):
            if line.decode(errors="replace").startswith(text):
                return b"\n".join(lines[i + 1:]).decode(errors="replace")
        if sel.select(timeout=0.1):
            chunk = os.read(fd, 65536)
            if not chunk:
                raise AssertionError(f"{_name(proc)} ended ({proc.wait()}) before printing {text!r}:\n"
                                     + buf.decode(errors="replace")[-2000:])
            buf += chunk
    raise AssertionError(f"timed out after {budget} waiting for {text!r} from {_name(proc)}:\n"
                         + buf.decode(errors="replace")[-2000:])


def num_jac(f: Callable[[np.ndarray], np.ndarray], x, eps: float = 1e-6) -> np.ndarray:
    """The Jacobian of ``f`` at ``x`` by central differences (columns: d f / d x_i)."""
    x = np.asarray(x, dtype=float)
    cols = []
    for i in range(len(x)):
        d = np.zeros_like(x)
        d[i] = eps
        cols.append((np.asarray(f(x + d)) - np.asarray(f(x - d))) / (2 * eps))
    return np.column_stack(cols)


# ----------------------------------------------------------------------------- fleet files

def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"no TOML form for {v!r}")


def _entry(header: str, fields: Mapping[str, Any]) -> list[str]:
    return [header, *(f"{k} = {_toml_value(v)}" for k, v in fields.items() if v is not None)]


def fleet_toml(robots: Sequence[Mapping[str, Any] | tuple] = (), landmarks: Sequence[Mapping[str, Any] | tuple] = (),
               *, walls: Sequence[Mapping[str, Any] | tuple] = (), obstacles: Sequence[Mapping[str, Any] | tuple] = (),
               tables: Mapping[str, Mapping[str, Any]] | None = None, blank_lines: bool = False) -> str:
    """A fleet file's text. ``robots``: ``(name, pose)`` or tables (``{"name": .., "pose": ..,
    "behavior": ..}``); ``landmarks``: ``(id, color, position)`` or tables; ``walls``:
    ``(from, to)`` or tables; ``obstacles``: ``(center, size)`` or tables; ``tables``: plain
    tables by dotted name (``{"sim": {"duration_s": 600.0}, "sensors.camera": {"enabled": False}}``),
    written first. ``blank_lines`` puts an empty line after every table."""
    sep = [""] if blank_lines else []
    out: list[str] = []
    for name, fields in (tables or {}).items():
        out += _entry(f"[{name}]", fields) + sep
    for w in walls:
        out += _entry("[[world.walls]]", w if isinstance(w, Mapping) else {"from": w[0], "to": w[1]}) + sep
    for o in obstacles:
        out += _entry("[[world.obstacles]]", o if isinstance(o, Mapping) else {"center": o[0], "size": o[1]}) + sep
    for lm in landmarks:
        lm = lm if isinstance(lm, Mapping) else {"id": lm[0], "color": lm[1], "position": lm[2]}
        out += _entry("[[world.landmarks]]", lm) + sep
    for r in robots:
        out += _entry("[[robots]]", r if isinstance(r, Mapping) else {"name": r[0], "pose": r[1]}) + sep
    return "\n".join(out).rstrip("\n") + "\n"


def write_fleet(path: Path, *args, **kwargs) -> Path:
    """``fleet_toml(*args, **kwargs)`` written to ``path``; returns the path."""
    path = Path(path)
    path.write_text(fleet_toml(*args, **kwargs))
    return path


# ----------------------------------------------------------------------------- running fleets

@dataclass
class Observed:
    maps: dict = field(default_factory=dict)            # robot -> last map payload
    before_merge: dict = field(default_factory=dict)    # robot -> last map before its first merged
    merged: dict = field(default_factory=dict)
    stats: dict = field(default_factory=dict)
    truth: dict = field(default_factory=dict)           # robot -> list of (stamp, pose)
    clock: float = 0.0
    map_log: dict = field(default_factory=dict)         # robot -> list of (arrival, stamp) of its maps
    merged_at: dict = field(default_factory=dict)       # robot -> arrival of its last merged map
    lock: threading.Lock = field(default_factory=threading.Lock)

    def idle_after(self, names, since: float) -> float | None:
        """When every robot of ``names`` was seen idle after ``since`` (monotonic): two of its maps
        in a row, both received after ``since``, with the same stamp (its input has ended and
        it has mapped all of it); None while one is not."""
        out = since
        with self.lock:
            for n in names:
                log = [(t, s) for t, s in self.map_log.get(n, []) if t > since]
                t_idle = next((b[0] for a, b in zip(log, log[1:]) if a[1] == b[1]), None)
                if t_idle is None:
                    return None
                out = max(out, t_idle)
        return out

    def on_sample(self, sample) -> None:
        k = str(sample.key_expr)
        try:
            d = msgs.decode_any(sample.payload.to_bytes())
        except Exception:  # noqa: BLE001 - the observer records, it does not judge
            return
        r = keys.robot_of(k)
        with self.lock:
            if k.endswith("/map"):
                self.maps[r] = d
                self.map_log.setdefault(r, []).append((time.monotonic(), d["stamp"]))
                if r not in self.merged:
                    self.before_merge[r] = d
            elif k.endswith("/merged"):
                self.merged[r] = d
                self.merged_at[r] = time.monotonic()
            elif k.endswith("/stats"):
                self.stats[r] = d
            elif keys.is_truth(k):
                self.truth.setdefault(r, []).append((d["stamp"], d["pose"]))
            elif k == keys.SIM_CLOCK:
                self.clock = d["stamp"]


class Experiment:
    """Agents first (so that a lockstep simulator paces them from t = 0), then the simulator."""

    def __init__(self, fleet: Path, workdir: Path, lockstep: bool = True, agent_args=(), sim_args=()) -> None:
        self.fleet, self.workdir = Path(fleet), Path(workdir)
        self.cfg = config.load(self.fleet)
        self.ep = f"tcp/127.0.0.1:{free_port()}"    # where the simulator listens
        self.hub = f"tcp/127.0.0.1:{free_port()}"   # where this observer listens (agents connect here too)
        self.lockstep, self.agent_args, self.sim_args = lockstep, list(agent_args), list(sim_args)
        self.obs = Observed()
        self.procs: dict[str, subprocess.Popen] = {}
        self.logs = self.workdir / "logs"
        self.logs.mkdir(parents=True, exist_ok=True)

    def start_agent(self, name: str, state_dir: Path | None = None) -> subprocess.Popen:
        args = ["agent", str(self.fleet), "--robot", name, "--connect", self.ep, "--connect", self.hub, *self.agent_args]
        if state_dir is not None:
            args += ["--state-dir", str(state_dir)]
        p = subprocess.Popen(fleet_cmd(*args), stdout=open(self.logs / f"{name}.log", "a"), stderr=subprocess.STDOUT)
        self.procs[name] = p
        return p

    def start(self) -> None:
        self.session = bus.open_session(bus.NetConfig(listen=(self.hub,), connect=(self.ep,)))
        self.subs = [self.session.declare_subscriber(k, self.obs.on_sample)
                     for k in (keys.ALL_ROBOTS_MAP, keys.ALL_ROBOTS_MERGED, keys.all_robots("stats"), keys.ALL_TRUTH,
                               keys.SIM_CLOCK)]
        for r in self.cfg.robots:
            self.start_agent(r.name, self.workdir / "state" / r.name)
        self.wait_alive({r.name for r in self.cfg.robots})
        sim = ["sim", str(self.fleet), "--listen", self.ep, "--connect", self.hub, *self.sim_args]
        if self.lockstep:
            sim += ["--lockstep", "--rtf", "0"]
        self.procs["sim"] = subprocess.Popen(fleet_cmd(*sim), stdout=open(self.logs / "sim.log", "w"), stderr=subprocess.STDOUT)

    def wait_alive(self, names: set[str], timeout_s: float = 60.0) -> None:
        """Until every agent's liveliness token is up: a lockstep simulator started then paces
        all of them from t = 0, which makes the run reproducible."""
        seen: set[str] = set()

        def alive() -> bool:
            seen.clear()
            seen.update(keys.robot_of(str(r.ok.key_expr))
                        for r in self.session.liveliness().get(keys.ALL_ROBOTS_ALIVE, timeout=1.0) if r.ok is not None)
            return names <= seen

        wait_for(alive, timeout_s, f"the liveliness tokens of agents {sorted(names)}",
                 proc=[self.procs[n] for n in names], poll_s=0.2,
                 detail=lambda: f"alive: {sorted(seen)}\n" + "\n".join(f"--- {n}\n{self.log(n)[-1500:]}" for n in names))

    def wait_sim(self, timeout_s: float = 400.0) -> int:
        """The simulator's exit status, once the agents are done: each idle (its last input
        mapped, see ``Observed.idle_after``), then each agent that merges has published a merged
        map after re-pulling every peer's final posterior (merger.exchange pulls a peer again
        every ``refresh_s``; one merge round, 0.5 s, and 1 s for the query on top)."""
        from merger.exchange import PeerBook

        names = [r.name for r in self.cfg.robots]
        agents = [self.procs[n] for n in names]
        tail = lambda: "\n".join(f"--- {n}\n{self.log(n)[-1500:]}" for n in [*names, "sim"])  # noqa: E731
        rc = wait_exit(self.procs["sim"], timeout_s, "the simulator to end its run", detail=tail)
        ended = time.monotonic()
        idle = wait_for(lambda: self.obs.idle_after(names, ended), 60, "every agent to map the last of its input "
                        "(two maps in a row with the same stamp)", proc=agents, poll_s=0.1, detail=tail)
        final = idle + inspect.signature(PeerBook).parameters["refresh_s"].default + 1.5
        with self.obs.lock:
            merging = set(self.obs.merged_at)
        wait_for(lambda: all(self.obs.merged_at[n] > final for n in merging), 60,
                 f"merged maps of {sorted(merging)} on the peers' final posteriors", proc=agents, poll_s=0.1, detail=tail)
        return rc

    def stop(self) -> None:
        for name, p in self.procs.items():
            if p.poll() is None:
                p.terminate()
        for p in self.procs.values():
            try:
                p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                p.kill()
        try:
            self.session.close()
        except Exception:  # noqa: BLE001
            pass

    def log(self, name: str) -> str:
        return (self.logs / f"{name}.log").read_text(errors="replace")

    # ----------------------------------------------------------------- checks
    def T_world_map(self, name: str) -> np.ndarray:
        r = next(r for r in self.cfg.robots if r.name == name)
        return np.zeros(3) if self.cfg.slam.initial_pose == "known" else np.asarray(r.pose, dtype=float)

    def landmark_errors(self, payload: dict, name: str) -> dict[int, float]:
        truth = {l.id: np.asarray(l.position) for l in self.cfg.world.landmarks}
        T = self.T_world_map(name)
        return {int(l["id"]): float(np.linalg.norm(se2.transform_points(T, np.asarray(l["mean"])) - truth[int(l["id"])]))
                for l in payload["landmarks"]}


def table_4_2(exp: Experiment) -> str:
    """The seed's Table 4.2 as ours: per landmark, each robot's estimate (world frame) and error."""
    truth = {l.id: l.position for l in exp.cfg.world.landmarks}
    names = [r.name for r in exp.cfg.robots]
    lines = ["landmark  true          " + "  ".join(f"{n + ' before':>22} {n + ' merged':>22}" for n in names)]
    for j, p in sorted(truth.items()):
        row = f"{j:>8}  [{p[0]:5.2f},{p[1]:5.2f}]"
        for n in names:
            for payload in (exp.obs.maps.get(n), exp.obs.merged.get(n)):
                est = {int(l["id"]): l["mean"] for l in (payload or {"landmarks": []})["landmarks"]}
                if j in est:
                    w = se2.transform_points(exp.T_world_map(n), np.asarray(est[j]))
                    row += f"  [{w[0]:5.2f},{w[1]:5.2f}] e={np.linalg.norm(w - p):.3f}"
                else:
                    row += f"  {'-':>22}"
        lines.append(row)
    return "\n".join(lines)
