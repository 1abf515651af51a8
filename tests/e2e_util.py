"""Helpers for multi-process end-to-end tests: real `fleet sim` and `fleet agent` processes
on a free loopback port, and an observer session that records what they publish."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fleetlib import bus, config, keys, msgs, se2


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def fleet_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "fleet", *args]


@dataclass
class Observed:
    maps: dict = field(default_factory=dict)            # robot -> last map payload
    before_merge: dict = field(default_factory=dict)    # robot -> last map before its first merged
    merged: dict = field(default_factory=dict)
    stats: dict = field(default_factory=dict)
    truth: dict = field(default_factory=dict)           # robot -> list of (stamp, pose)
    clock: float = 0.0
    lock: threading.Lock = field(default_factory=threading.Lock)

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
                if r not in self.merged:
                    self.before_merge[r] = d
            elif k.endswith("/merged"):
                self.merged[r] = d
            elif k.endswith("/stats"):
                self.stats[r] = d
            elif k.startswith("sim/truth/"):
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
                     for k in ("robot/*/map", "robot/*/merged", "robot/*/stats", "sim/truth/*", keys.SIM_CLOCK)]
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
        end = time.time() + timeout_s
        while time.time() < end:
            alive = {keys.robot_of(str(r.ok.key_expr)) for r in self.session.liveliness().get(keys.ALL_ROBOTS_ALIVE, timeout=1.0)
                     if r.ok is not None}
            if names <= alive:
                return
            for n in names:
                assert self.procs[n].poll() is None, self.log(n)[-3000:]
            time.sleep(0.2)
        raise AssertionError(f"agents not alive after {timeout_s} s: {names}")

    def wait_sim(self, timeout_s: float = 400.0) -> int:
        rc = self.procs["sim"].wait(timeout=timeout_s)
        time.sleep(5.0)  # the agents' last map and merge rounds, on the final posteriors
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
