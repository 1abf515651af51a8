"""`fleet up` end to end: three robots, one agent SIGKILLed mid-run, the run directory checked.

Real processes (simulator, three agents, the launcher with its recorder) over real Zenoh on
loopback. The test follows the run through its own Zenoh session connected to the
simulator's endpoint, waits on conditions (never on wall-clock times), kills turtlebot2's
agent once a checkpoint newer than a known landmark count exists, and checks that the
agent came back with its map (restored_from_checkpoint, landmarks >= before) and that the
report is complete.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import threading
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader
from testkit import ROOT, fleet_cmd, fleet_toml, free_port, scaled, wait_accepting, wait_exit, wait_for

from fleetlib import keys, msgs
from fleetlib.bus import NetConfig, open_session

pytestmark = pytest.mark.slow

THREE = ROOT / "examples" / "three_turtlebots.toml"
VICTIM = "turtlebot2"


def run_json(rd: Path) -> dict:
    try:
        return json.loads((rd / "run.json").read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return {}


class StatsFollower:
    def __init__(self, ep: str):
        self.session = open_session(NetConfig(listen=("tcp/127.0.0.1:0",), connect=(ep,)))
        self.lock = threading.Lock()
        self.stats: dict[str, list[msgs.AgentStats]] = {}
        self.maps: dict[str, list[msgs.Map]] = {}

        def on_map(sample):
            try:
                m = msgs.decode(sample.payload.to_bytes(), msgs.Map)
            except msgs.MessageError:
                return
            with self.lock:
                self.maps.setdefault(keys.robot_of(str(sample.key_expr)), []).append(m)

        def cb(sample):
            try:
                m = msgs.decode(sample.payload.to_bytes(), msgs.AgentStats)
            except msgs.MessageError:
                return
            with self.lock:
                self.stats.setdefault(keys.robot_of(str(sample.key_expr)), []).append(m)

        self.sub = self.session.declare_subscriber(keys.all_robots("stats"), cb)
        self.map_sub = self.session.declare_subscriber(keys.ALL_ROBOTS_MAP, on_map)

    def n_maps(self, name: str) -> int:
        with self.lock:
            return len(self.maps.get(name, []))

    def map_at(self, name: str, i: int):
        with self.lock:
            m = self.maps.get(name, [])
            return m[i] if -len(m) <= i < len(m) else None

    def latest(self, name: str):
        with self.lock:
            s = self.stats.get(name)
            return s[-1] if s else None

    def close(self):
        self.map_sub.undeclare()
        self.sub.undeclare()
        self.session.close()


def test_fleet_up_three_robots_survives_a_killed_agent(tmp_path):
    rd = tmp_path / "run"
    ep = f"tcp/127.0.0.1:{free_port()}"
    out = open(tmp_path / "up.out", "w")
    proc = subprocess.Popen(
        fleet_cmd("up", str(THREE), "--duration", "40", "--run-dir", str(rd),
         "--listen", ep, "--no-progress", "--grace", "15"),
        stdout=out, stderr=subprocess.STDOUT, cwd=tmp_path,
    )
    follower = None
    try:
        wait_for(lambda: run_json(rd).get("status") == "running", 90, "the run to start", proc)
        wait_accepting(ep, 90, "the simulator", proc=proc)
        follower = StatsFollower(ep)
        # a landmark count known to the agent, then a checkpoint written after it
        st = wait_for(lambda: (s := follower.latest(VICTIM)) is not None and s.landmarks >= 2 and s,
                      90, f"{VICTIM} to map two landmarks", proc)
        n_before, seen_at = st.landmarks, time.time()
        ck = rd / "state" / VICTIM / "checkpoint.npz"
        wait_for(lambda: ck.exists() and ck.stat().st_mtime > seen_at + 0.1, 30, "a newer checkpoint", proc)
        info = run_json(rd)["processes"][f"agent-{VICTIM}"]
        pid = info["pid"]
        os.kill(pid, signal.SIGKILL)
        before_kill = follower.map_at(VICTIM, -1)
        n_maps_at_kill = follower.n_maps(VICTIM)
        # it comes back, restored from its checkpoint, with at least the map it had
        wait_for(lambda: run_json(rd).get("restarts", {}).get(VICTIM) == 1, 60, "the restart", proc)
        new_pid = run_json(rd)["processes"][f"agent-{VICTIM}"]["pid"]
        assert new_pid != pid
        back = wait_for(lambda: (s := follower.latest(VICTIM)) is not None and s.restored_from_checkpoint and s,
                        60, "stats of the restarted agent", proc)
        assert back.landmarks >= n_before
        # the restored map is the one before the kill (the robot drove on for at most a
        # checkpoint period and a restart since: centimetres, not a wrong map)
        after = wait_for(lambda: follower.n_maps(VICTIM) > n_maps_at_kill and follower.map_at(VICTIM, n_maps_at_kill),
                         60, "a map of the restarted agent", proc)
        old = {l.id: l.mean for l in before_kill.landmarks}
        new = {l.id: l.mean for l in after.landmarks}
        assert set(old) <= set(new)
        moved = {j: math.dist(old[j], new[j]) for j in old}
        assert max(moved.values()) < 0.05, moved
        # the others carried on
        assert run_json(rd)["restarts"].get("turtlebot1") == 0 and run_json(rd)["restarts"].get("turtlebot3") == 0
        rc = wait_exit(proc, 240, "fleet up to end the run", detail=lambda: (tmp_path / "up.out").read_text()[-3000:])
    finally:
        if follower is not None:
            follower.close()
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=scaled(30))
            except subprocess.TimeoutExpired:
                proc.kill()
        out.close()
        for info in run_json(rd).get("processes", {}).values():   # never leave a child behind
            for p in info.get("pids", []):
                try:
                    os.kill(p, signal.SIGKILL)
                except (ProcessLookupError, PermissionError):
                    pass
    text = (tmp_path / "up.out").read_text()
    assert rc == 0, text[-3000:]
    assert "Landmark errors in the world frame" in text

    meta = run_json(rd)
    assert meta["status"] == "finished" and meta["exit_status"] == 0
    assert meta["restarts"] == {"turtlebot1": 0, VICTIM: 1, "turtlebot3": 0}
    exits = meta["processes"][f"agent-{VICTIM}"]["exits"]
    assert exits[0]["returncode"] == -signal.SIGKILL
    for name in ("sim", "agent-turtlebot1", f"agent-{VICTIM}", "agent-turtlebot3"):
        assert (rd / "logs" / f"{name}.log").stat().st_size > 0

    rep = json.loads((rd / "report.json").read_text())
    assert rep["restarts"][VICTIM] == 1
    assert rep["robots"][VICTIM]["restored_from_checkpoint"] is True
    assert rep["robots"][VICTIM]["landmarks"] >= n_before
    assert {r["id"] for r in rep["landmark_errors"]["rows"]} == set(range(1, 9))
    for name in ("turtlebot1", VICTIM, "turtlebot3"):
        d = rd / "robots" / name
        for f in ("estimate.tum", "estimate_world.tum", "truth.tum", "map.json", "stats.json", "start_pose.json"):
            assert (d / f).stat().st_size > 0, f"{name}/{f}"
        assert rep["robots"][name]["ate_m"] is not None
        assert rep["landmark_errors"]["summary"][name]["before"]["landmarks"] >= 1
        assert rep["update_ms_per_measurement"][name]
    for fig in ("map_turtlebot1.png", f"map_{VICTIM}.png", "map_turtlebot3.png", "fleet.png", "update_time.png"):
        assert (rd / "figures" / fig).stat().st_size > 1000, fig
    with open(rd / "recording.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    topics = {ch.topic for ch in summary.channels.values()}
    for name in ("turtlebot1", VICTIM, "turtlebot3"):
        assert {keys.odom(name), keys.camera(name), keys.map_(name), keys.pose(name), keys.alive(name),
                keys.truth(name)} <= topics
    assert summary.statistics.message_count > 1000


ONE = fleet_toml([{"name": "solo", "pose": [0.0, 0.0, 0.0], "behavior": "spin"}], [(1, [1.0, 0.0, 0.0], [2.0, 0.0])],
                 tables={"sim": {"duration_s": 600.0}})


def _start_up(tmp_path: Path, name: str):
    fleet_file = tmp_path / "one.toml"
    fleet_file.write_text(ONE)
    rd = tmp_path / name
    out = open(tmp_path / f"{name}.out", "w")
    proc = subprocess.Popen(
        fleet_cmd("up", str(fleet_file), "--run-dir", str(rd), "--listen",
         f"tcp/127.0.0.1:{free_port()}", "--no-progress", "--grace", "10"),
        stdout=out, stderr=subprocess.STDOUT, cwd=tmp_path)
    return proc, rd, out


def _children_gone(rd: Path) -> None:
    for name, info in run_json(rd).get("processes", {}).items():
        for p in info.get("pids", []):
            try:
                os.kill(p, 0)
            except ProcessLookupError:
                continue
            os.kill(p, signal.SIGKILL)
            raise AssertionError(f"{name} (pid {p}) outlived fleet up")


def test_simulator_death_ends_the_run_with_status_1_and_keeps_the_recording(tmp_path):
    proc, rd, out = _start_up(tmp_path, "simdeath")
    try:
        wait_for(lambda: run_json(rd).get("status") == "running" and (rd / "recording.mcap").stat().st_size > 10_000,
                 90, "the run to record", proc)
        os.kill(run_json(rd)["processes"]["sim"]["pid"], signal.SIGKILL)
        rc = wait_exit(proc, 120, "fleet up to end after the simulator's death")
    finally:
        if proc.poll() is None:
            proc.kill()
        out.close()
    assert rc == 1, (tmp_path / "simdeath.out").read_text()[-2000:]
    meta = run_json(rd)
    assert "simulator exited" in meta["status"] and meta["exit_status"] == 1
    _children_gone(rd)
    with open(rd / "recording.mcap", "rb") as f:
        assert make_reader(f).get_summary().statistics.message_count > 0
    assert (rd / "report.json").exists() and (rd / "robots" / "solo" / "truth.tum").stat().st_size > 0


def test_sigint_stops_agents_then_sim_and_exits_130(tmp_path):
    proc, rd, out = _start_up(tmp_path, "sigint")
    try:
        wait_for(lambda: run_json(rd).get("status") == "running", 90, "the run to start", proc)
        proc.send_signal(signal.SIGINT)
        rc = wait_exit(proc, 120, "fleet up to stop after SIGINT")
    finally:
        if proc.poll() is None:
            proc.kill()
        out.close()
    assert rc == 130
    meta = run_json(rd)
    assert meta["status"] == "signal SIGINT"
    _children_gone(rd)
    # every child was stopped by the launcher, none restarted
    assert meta["restarts"] == {"solo": 0}
    for name in ("sim", "agent-solo"):
        assert meta["processes"][name]["exits"][-1].get("stopped") is True
    assert (rd / "report.json").exists()
