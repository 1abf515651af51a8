"""Commands that say what they wait for, and processes that wait for what they need (issue 16).

Real processes on loopback, free ports:
- `fleet echo`, `fleet keys`, `fleet drive` at a mistyped port: one line on stderr naming the
  endpoint, exit 1, after their ``--wait`` and not much later; a session that cannot open (a
  port taken) is one line and exit 1 too, never a traceback;
- `fleet keys` where nothing is live (a bare `fleet router`) says so and exits 1; `fleet echo`
  there says that no message has come yet and keeps waiting;
- an agent started before its simulator logs that it waits, for what and that nothing answers
  at its endpoint, then maps once the simulator comes up; the simulator says that its
  ``--connect`` endpoint does not answer yet, then that it does;
- a router started after its clients (``network.mode = "client"``): the simulator and the
  agent wait for it by themselves, say so, and work once it is up;
- `fleet router --connect` another router not up yet: it says so, then that it answers.

The bounds on wall time are loose on purpose (the time to start Python and import Zenoh on a
loaded machine is several seconds); the tight figure is the wait each command reports itself.
"""

from __future__ import annotations

import json
import re
import signal
import subprocess
import threading
import time
from pathlib import Path

import msgpack
import pytest
from testkit import ROOT, fleet_cmd, free_port, scaled, wait_accepting, wait_for

from fleetlib import bus, keys

pytestmark = pytest.mark.slow

STARTUP_SLACK_S = 30.0       # Python, numpy and Zenoh imports and the session on a loaded 2-core machine


def _stop(procs) -> None:
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
    for p in procs:
        try:
            p.wait(timeout=scaled(20))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def _one_line_error(stderr: str) -> str:
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    assert "Traceback" not in stderr, stderr
    assert len(lines) == 1, stderr
    return lines[0]


def test_a_mistyped_port_is_one_line_and_exit_1_within_the_wait(tmp_path):
    port = free_port()                     # nothing listens there
    ep = f"tcp/127.0.0.1:{port}"
    runs = {   # command -> its wait (echo: the default)
        "echo": (["echo", "robot/**", "--connect", ep], 5.0),
        "keys": (["keys", "--connect", ep, "--wait", "2"], 2.0),
        "drive": (["drive", "turtlebot1", "0.1", "0", "--connect", ep, "--wait", "1.5"], 1.5),
    }
    t0 = time.monotonic()
    procs = {name: subprocess.Popen(fleet_cmd(*argv), cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                    text=True) for name, (argv, _) in runs.items()}
    try:
        for name, p in procs.items():
            out, err = p.communicate(timeout=runs[name][1] + STARTUP_SLACK_S + 30)
            elapsed = time.monotonic() - t0
            wait = runs[name][1]
            assert p.returncode == 1, (name, err)
            line = _one_line_error(err)
            assert line == (f"fleet {name}: nothing is answering at {ep} (waited {wait:g} s): is the fleet running? "
                            "(fleet up listens on tcp/127.0.0.1:7447 by default; --connect ENDPOINT)"), line
            assert out == ""
            assert wait <= elapsed < wait + scaled(STARTUP_SLACK_S), (name, elapsed)
    finally:
        _stop(procs.values())


def test_a_session_that_cannot_open_is_one_line_and_exit_1(tmp_path):
    taken = f"tcp/127.0.0.1:{free_port()}"
    holder = bus.open_session(bus.NetConfig(listen=(taken,)))
    try:
        for argv in (["echo", "robot/**", "--listen", taken, "--connect", taken],
                     ["agent", str(ROOT / "fleet.toml"), "--robot", "turtlebot1", "--listen", taken],
                     ["sim", str(ROOT / "fleet.toml"), "--listen", taken, "--duration", "1"]):
            r = subprocess.run(fleet_cmd(*argv), cwd=tmp_path, capture_output=True, text=True, timeout=scaled(120))
            assert r.returncode == 1, (argv[0], r.stderr)
            assert "Traceback" not in r.stderr, r.stderr
            errors = [ln for ln in r.stderr.splitlines() if "cannot open a Zenoh session" in ln]
            assert len(errors) == 1 and "Address already in use" in errors[0], (argv[0], r.stderr)
    finally:
        holder.close()


def test_keys_with_nothing_live_says_so_and_echo_says_it_waits(tmp_path):
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = subprocess.Popen(fleet_cmd("router", "--listen", ep), cwd=tmp_path, stdout=subprocess.DEVNULL,
                              stderr=open(tmp_path / "router.log", "w"))
    try:
        wait_accepting(ep, 60, "the router", proc=router)
        r = subprocess.run(fleet_cmd("keys", "--connect", ep, "--seconds", "1", "--wait", "30"), cwd=tmp_path,
                           capture_output=True, text=True, timeout=scaled(120))
        assert r.returncode == 1, r.stderr
        assert r.stdout == ""                                      # no empty table
        line = _one_line_error(r.stderr)
        assert re.fullmatch(r"fleet keys: nothing live: no message and no liveliness token in 1\.\d s "
                            rf"\(connected to {re.escape(ep)}; is the simulator running\?\)", line), line
        r = subprocess.run(fleet_cmd("keys", "--connect", ep, "--seconds", "1", "--wait", "30", "--json"), cwd=tmp_path,
                           capture_output=True, text=True, timeout=scaled(120))
        assert r.returncode == 1 and "nothing live" in r.stderr, r.stderr
        got = json.loads(r.stdout)
        assert got["keys"] == [] and got["liveliness"] == []

        r = subprocess.run(fleet_cmd("echo", "robot/x/odom", "--connect", ep, "--seconds", "5", "--wait", "30"),
                           cwd=tmp_path, capture_output=True, text=True, timeout=scaled(120))
        assert r.returncode == 0, r.stderr                         # --seconds ended it; no --count to miss
        assert _one_line_error(r.stderr) == (f"fleet echo: connected to {ep}; no message on robot/x/odom yet, "
                                             "still waiting (up to 5 s)")
        assert router.poll() is None
    finally:
        _stop([router])


class _Stats:
    """The agents' stats, from a session of the test."""

    def __init__(self, session):
        self.lock = threading.Lock()
        self.last: dict[str, dict] = {}
        self.sub = session.declare_subscriber(keys.all_robots("stats"), self._on)

    def _on(self, sample) -> None:
        d = msgpack.unpackb(sample.payload.to_bytes())
        with self.lock:
            self.last[keys.robot_of(str(sample.key_expr))] = d

    def get(self, name: str) -> dict | None:
        with self.lock:
            return self.last.get(name)


def _log(path: Path) -> str:
    return path.read_text(errors="replace") if path.exists() else ""


def test_an_agent_started_before_its_simulator_says_it_waits_then_maps(tmp_path):
    ep = f"tcp/127.0.0.1:{free_port()}"        # the simulator's, not up yet
    hub = f"tcp/127.0.0.1:{free_port()}"       # the test's session, not up yet either
    alog, slog = tmp_path / "agent.log", tmp_path / "sim.log"
    agent = subprocess.Popen(fleet_cmd("agent", str(ROOT / "fleet.toml"), "--robot", "turtlebot1", "--connect", ep),
                             stdout=open(alog, "w"), stderr=subprocess.STDOUT)
    procs = [agent]
    session = None
    try:
        waiting = re.compile(r"agent turtlebot1: waiting for the simulator: no message on robot/turtlebot1/odom yet "
                             rf"after \d+ s \(nothing is answering at {re.escape(ep)}\); still waiting")
        wait_for(lambda: waiting.search(_log(alog)), 90, "the agent to log that it waits", proc=agent,
                 detail=lambda: _log(alog)[-2000:])
        assert re.search(rf"agent turtlebot1: nothing is answering at {re.escape(ep)} yet \(after \d+ s\); still trying",
                         _log(alog)), _log(alog)[-2000:]
        sim = subprocess.Popen(fleet_cmd("sim", str(ROOT / "fleet.toml"), "--listen", ep, "--connect", hub,
                                         "--duration", "0"), stdout=open(slog, "w"), stderr=subprocess.STDOUT)
        procs.append(sim)
        wait_for(lambda: f"fleet sim: nothing is answering at {hub} yet" in _log(slog), 90,
                 "the simulator to say that its --connect endpoint does not answer", proc=sim,
                 detail=lambda: _log(slog)[-2000:])
        session = bus.open_session(bus.NetConfig(listen=(hub,), connect=(ep,)))
        stats = _Stats(session)
        wait_for(lambda: f"fleet sim: {hub} answers now" in _log(slog), 30, "the simulator to say the hub answers",
                 proc=sim, detail=lambda: _log(slog)[-2000:])
        st = wait_for(lambda: (s := stats.get("turtlebot1")) and s["steps"] > 20 and s, 90, "the agent to map",
                      proc=procs, poll_s=0.1, detail=lambda: _log(alog)[-2000:])
        assert st["detections"] > 0
        log = _log(alog)
        assert re.search(r"agent turtlebot1: first sensor message after \d+ s; mapping", log), log[-2000:]
        assert "Traceback" not in log + _log(slog)
    finally:
        _stop(procs)
        if session is not None:
            session.close()
    assert agent.returncode == 130 and sim.returncode == 130


def test_a_router_started_after_its_clients(tmp_path):
    """Client-mode simulator and agent first: each waits for the router by itself and says so;
    the router comes up; the agent maps on the simulator's sensors through it."""
    text = (ROOT / "fleet.toml").read_text()
    assert text.count("[network]\n") == 1
    fleet = tmp_path / "fleet.toml"
    fleet.write_text(text.replace("[network]\n", '[network]\nmode = "client"\n'))
    ep = f"tcp/127.0.0.1:{free_port()}"
    alog, slog = tmp_path / "agent.log", tmp_path / "sim.log"
    sim = subprocess.Popen(fleet_cmd("sim", str(fleet), "--connect", ep, "--duration", "0"), stdout=open(slog, "w"),
                           stderr=subprocess.STDOUT)
    agent = subprocess.Popen(fleet_cmd("agent", str(fleet), "--robot", "turtlebot2", "--connect", ep),
                             stdout=open(alog, "w"), stderr=subprocess.STDOUT)
    procs = [sim, agent]
    session = None
    try:
        for who, path, p in (("fleet sim", slog, sim), ("agent turtlebot2", alog, agent)):
            line = f"{who}: waiting for a router: nothing is answering at {ep} yet"
            wait_for(lambda: line in _log(path), 120, f"{who} to say that it waits for the router", proc=p,
                     detail=lambda: _log(path)[-2000:])
        router = subprocess.Popen(fleet_cmd("router", str(fleet), "--listen", ep), cwd=tmp_path,
                                  stdout=subprocess.DEVNULL, stderr=open(tmp_path / "router.log", "w"))
        procs.append(router)
        wait_accepting(ep, 60, "the router", proc=router)
        session = bus.open_session(bus.NetConfig(mode="client", connect=(ep,)))
        stats = _Stats(session)
        st = wait_for(lambda: (s := stats.get("turtlebot2")) and s["steps"] > 20 and s, 120,
                      "the agent to map through the router", proc=procs, poll_s=0.1,
                      detail=lambda: _log(alog)[-1500:] + "\n---\n" + _log(slog)[-1500:])
        assert st["detections"] > 0
        for who, path in (("fleet sim", slog), ("agent turtlebot2", alog)):
            assert re.search(rf"{who}: connected to the router after \d+ s", _log(path)), _log(path)[-2000:]
            assert "Traceback" not in _log(path)
    finally:
        _stop(procs)
        if session is not None:
            session.close()
    assert sim.returncode == 130 and agent.returncode == 130


def test_a_router_says_its_connect_endpoint_does_not_answer_then_links(tmp_path):
    """`fleet router --connect` another router that is not up yet: it says so, keeps trying, and
    says when the other router answers."""
    a_ep, b_ep = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    alog = tmp_path / "a.log"
    a = subprocess.Popen(fleet_cmd("router", "--listen", a_ep, "--connect", b_ep), cwd=tmp_path,
                         stdout=subprocess.DEVNULL, stderr=open(alog, "w"))
    procs = [a]
    try:
        wait_for(lambda: re.search(rf"fleet router: nothing is answering at {re.escape(b_ep)} yet \(after \d+ s\); "
                                   r"still trying", _log(alog)), 60, "router A to say that B does not answer", proc=a,
                 detail=lambda: _log(alog))
        b = subprocess.Popen(fleet_cmd("router", "--listen", b_ep), cwd=tmp_path, stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL)
        procs.append(b)
        wait_for(lambda: f"fleet router: {b_ep} answers now" in _log(alog), 60, "router A to say that B answers",
                 proc=procs, detail=lambda: _log(alog))
    finally:
        _stop(procs)
    assert a.returncode == 130 and "Traceback" not in _log(alog)
