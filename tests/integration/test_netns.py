"""The multi-host shape for real: simulator, each agent and an observer in their own network
namespaces, joined by veth links, Zenoh across them (docker/README.md).

Topology: the compose file's shape (docker/compose.yaml), a Zenoh router in the middle.
A star around the router's namespace; every address is in 10.200.0.0/16 and exists only
inside the namespaces this test creates, on veths it creates:

    ns leaf-k  veth 10.200.k.2/30  <->  10.200.k.1/30 veth  ns router
    (k = 1, 2: the agents; 3: the observer; 4: the simulator)

The router (`fleet router`) listens on its four veth addresses; the simulator, the agents
and the observer are Zenoh clients of the router (the fleet file's ``network.mode = "client"``). The leaves have no route to
each other, so all traffic, the sensors and the agents' merging (landmark lists,
posterior queries), crosses the router. (Peers behind a router that cannot reach each
other are not brokered by the router in Zenoh's default peer-to-peer routing: client mode
is the shape for hosts without a route to each other.) The observer checks that each agent received
odometry and camera frames (its stats count detections and steps), published maps, and
merged with the other. Nothing races: the clients start once every leaf reaches the router's
endpoint (``wait_accepting`` from inside each leaf's namespace).

Skips (with the reason) unless root with a working ``ip netns``; the namespaces are always
deleted in a ``finally``.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from testkit import ROOT, scaled, wait_accepting, wait_line

pytestmark = pytest.mark.slow

FLEET = ROOT / "fleet.toml"
ROBOTS = ["turtlebot1", "turtlebot2"]
PORT = 7447

OBSERVER = r"""
import json, sys, threading, time
import msgspec
from fleetlib import keys, msgs
from fleetlib.bus import NetConfig, open_session

listen, connect, robots, timeout_s = sys.argv[1], sys.argv[2], sys.argv[3].split(","), float(sys.argv[4])
s = open_session(NetConfig(mode="client", listen=(listen,), connect=(connect,)))
lock = threading.Lock()
seen = {}
stats = {}
maps = {}
merged = {}

def cb(sample):
    k = str(sample.key_expr)
    data = sample.payload.to_bytes()
    with lock:
        seen[k] = seen.get(k, 0) + 1
    name = keys.robot_of(k)
    try:
        if k.endswith("/stats"):
            stats[name] = msgspec.to_builtins(msgs.decode(data, msgs.AgentStats))
        elif k.endswith("/map"):
            maps[name] = len(msgs.decode(data, msgs.Map).landmarks)
        elif k.endswith("/merged"):
            merged[name] = msgs.decode(data, msgs.Merged).merged_with
    except msgs.MessageError:
        pass

sub = s.declare_subscriber("**", cb)
end = time.monotonic() + timeout_s

def done():
    return all(stats.get(r, {}).get("detections", 0) > 0 and maps.get(r, 0) > 0 and r in merged for r in robots)

while time.monotonic() < end and not done():
    time.sleep(0.1)
with lock:
    out = {"seen": dict(seen), "stats": stats, "maps": maps, "merged": merged, "done": done()}
print(json.dumps(out), flush=True)
sub.undeclare()
s.close()
"""


def _run(*cmd: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(list(cmd), capture_output=True, text=True, check=check, timeout=scaled(30))


def _netns_available() -> str | None:
    if os.geteuid() != 0:
        return "needs root (ip netns add)"
    if shutil.which("ip") is None:
        return "iproute2's ip is not installed"
    probe = f"mrs-probe-{os.getpid()}"
    r = _run("ip", "netns", "add", probe, check=False)
    if r.returncode != 0:
        return f"ip netns add does not work here: {r.stderr.strip()}"
    _run("ip", "netns", "del", probe, check=False)
    return None


def test_sim_and_agents_in_separate_network_namespaces(tmp_path):
    why = _netns_available()
    if why:
        pytest.skip(why)
    tag = f"mrs{os.getpid() % 100000}"
    router_ns = f"{tag}-rt"
    leaf_ns = {k: f"{tag}-n{k}" for k in (1, 2, 3, 4)}   # 1, 2: agents; 3: the observer; 4: the simulator
    created: list[str] = []
    procs: list[subprocess.Popen] = []
    logs = []
    try:
        for ns in (router_ns, *leaf_ns.values()):
            _run("ip", "netns", "add", ns)
            created.append(ns)
            _run("ip", "-n", ns, "link", "set", "lo", "up")
        for k, ns in leaf_ns.items():
            a, b = f"s{k}-{tag}"[:15], f"l{k}-{tag}"[:15]
            # both ends are created directly inside the test's namespaces: no host interface is touched
            _run("ip", "link", "add", "name", a, "netns", router_ns, "type", "veth", "peer", "name", b, "netns", ns)
            _run("ip", "-n", router_ns, "addr", "add", f"10.200.{k}.1/30", "dev", a)
            _run("ip", "-n", ns, "addr", "add", f"10.200.{k}.2/30", "dev", b)
            _run("ip", "-n", router_ns, "link", "set", a, "up")
            _run("ip", "-n", ns, "link", "set", b, "up")

        fleet = tmp_path / "fleet.toml"
        text = FLEET.read_text()
        assert text.count("[network]\n") == 1
        fleet.write_text(text.replace("[network]\n", '[network]\nmode = "client"\n'))

        def start(ns: str, name: str, *argv: str, stderr=None) -> subprocess.Popen:
            log = open(tmp_path / f"{name}.log", "w")
            logs.append(log)
            p = subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, *argv], stdout=log,
                                 stderr=stderr or subprocess.STDOUT, cwd=ROOT)
            procs.append(p)
            return p

        router = start(router_ns, "router", "-m", "fleet", "router", str(fleet),
                       *[a for k in leaf_ns for a in ("--listen", f"tcp/10.200.{k}.1:{PORT}")], stderr=subprocess.PIPE)
        wait_line(router, "fleet router: listening", 30, stream=router.stderr)
        for k, ns in leaf_ns.items():          # each leaf reaches the router across its veth
            wait_accepting(f"tcp/10.200.{k}.1:{PORT}", 30, "the router", proc=router, netns=ns)
        start(leaf_ns[4], "sim", "-m", "fleet", "sim", str(fleet), "--listen", f"tcp/10.200.4.2:{PORT}",
              "--connect", f"tcp/10.200.4.1:{PORT}", "--duration", "0")
        for k, name in zip((1, 2), ROBOTS):
            start(leaf_ns[k], f"agent-{name}", "-m", "fleet", "agent", str(fleet), "--robot", name,
                  "--listen", f"tcp/10.200.{k}.2:0", "--connect", f"tcp/10.200.{k}.1:{PORT}")
        obs = subprocess.run(
            ["ip", "netns", "exec", leaf_ns[3], sys.executable, "-c", OBSERVER, "tcp/10.200.3.2:0",
             f"tcp/10.200.3.1:{PORT}", ",".join(ROBOTS), "90"],
            capture_output=True, text=True, timeout=scaled(150), cwd=ROOT,
        )
        assert obs.returncode == 0, obs.stderr[-3000:]
        got = json.loads(obs.stdout.strip().splitlines()[-1])
        for name in ROBOTS:
            assert got["seen"].get(f"robot/{name}/odom", 0) > 0, got["seen"]
            assert got["seen"].get(f"robot/{name}/camera", 0) > 0, got["seen"]
            st = got["stats"].get(name)
            assert st and st["detections"] > 0 and st["steps"] > 0, (name, st)  # the agent got odom and camera
            assert got["maps"].get(name, 0) > 0, got["maps"]                      # ... and published its map
            # agent-to-agent traffic, across namespaces through the router
            assert got["merged"].get(name), (got["merged"], _tail(tmp_path))
        for p in procs:
            assert p.poll() is None, _tail(tmp_path)                             # nobody crashed
    finally:
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p in procs:
            try:
                p.wait(timeout=scaled(15))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        for log in logs:
            log.close()
        for ns in created:
            _run("ip", "netns", "del", ns, check=False)
    left = _run("ip", "netns", "list").stdout
    assert tag not in left


def _tail(tmp_path: Path) -> str:
    return "\n".join(f"--- {p.name}\n{p.read_text()[-1500:]}" for p in sorted(tmp_path.glob("*.log")))
