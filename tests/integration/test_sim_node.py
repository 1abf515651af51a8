"""`fleet sim` as a real process, talked to over real Zenoh (loopback, free ports).

Drives each of the five robots in turn through its own cmd_vel and checks that exactly
that robot moved; malformed cmd_vel is counted and dropped; the safety timeout; lockstep
with a fake agent's liveliness token; `fleet keys/echo/drive` against the running sim;
exit statuses.
"""

from __future__ import annotations

import json
import math
import signal
import subprocess
import threading
import time
from pathlib import Path

import msgspec
import pytest
from testkit import ROOT, fleet_cmd, fleet_toml, free_port, scaled, wait_accepting, wait_for, write_fleet

from fleetlib import keys, msgs
from fleetlib.bus import NetConfig, open_session

pytestmark = pytest.mark.slow

FIVE = ROOT / "examples" / "five_turtlebots.toml"
NAMES = [f"turtlebot{i}" for i in range(1, 6)]
DEADLINE_S = 60.0
fleet = fleet_cmd


class SimProc:
    def __init__(self, fleet_file: Path, tmp: Path, *extra: str):
        self.ep = f"tcp/127.0.0.1:{free_port()}"
        self.log_path = tmp / f"sim-{self.ep.rsplit(':', 1)[1]}.log"
        self.log = open(self.log_path, "w")
        self.proc = subprocess.Popen(
            fleet("sim", str(fleet_file), "--listen", self.ep, *extra), stdout=self.log, stderr=subprocess.STDOUT
        )

    def wait_up(self) -> "SimProc":
        """Until the simulator's endpoint accepts connections (its session is open)."""
        wait_accepting(self.ep, 90, "the simulator", proc=self.proc, detail=self.output)
        return self

    def stop(self, sig=signal.SIGTERM) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout=scaled(20))
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.log.close()
        return self.proc.returncode

    def output(self) -> str:
        if not self.log.closed:
            self.log.flush()
        return f"rc={self.proc.returncode}\n" + self.log_path.read_text()


class Listener:
    """A test-side Zenoh peer connected to the sim: keeps every decoded message."""

    def __init__(self, ep: str):
        self.session = open_session(NetConfig(listen=("tcp/127.0.0.1:0",), connect=(ep,)))
        self.lock = threading.Lock()
        self.latest: dict[str, msgs.Msg] = {}
        self.history: dict[str, list] = {}
        self.subs = []
        self.pubs = {}

    def follow(self, keyexpr: str, cls, keep: bool = False) -> None:
        def cb(sample):
            m = msgs.decode(sample.payload.to_bytes(), cls)
            k = str(sample.key_expr)
            with self.lock:
                self.latest[k] = m
                if keep:
                    self.history.setdefault(k, []).append(m)

        self.subs.append(self.session.declare_subscriber(keyexpr, cb))

    def get(self, key: str):
        with self.lock:
            return self.latest.get(key)

    def publisher(self, key: str):
        if key not in self.pubs:
            pub = self.session.declare_publisher(key)
            wait_for(lambda: pub.matching_status.matching, what=f"the sim to subscribe {key}")
            self.pubs[key] = pub
        return self.pubs[key]

    def put(self, key: str, payload: bytes) -> None:
        self.publisher(key).put(payload)

    def close(self) -> None:
        self.session.close()


def dist(a, b) -> float:
    return math.hypot(a[0] - b[0], a[1] - b[1])


@pytest.fixture(scope="module")
def five(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("sim5")
    sim = SimProc(FIVE, tmp, "--duration", "0", "--rtf", "2").wait_up()
    bus = Listener(sim.ep)
    try:
        for n in NAMES:
            bus.follow(keys.odom(n), msgs.Odom)
            bus.follow(keys.truth(n), msgs.Truth)
            bus.follow(keys.camera(n), msgs.Camera)
        bus.follow(keys.SIM_CLOCK, msgs.Clock)
        bus.follow(keys.SIM_STATUS, msgs.SimStatus)
        wait_for(lambda: all(bus.get(keys.odom(n)) and bus.get(keys.truth(n)) for n in NAMES), what="every robot's odom")
        yield sim, bus
    finally:
        bus.close()
        rc = sim.stop(signal.SIGTERM)
        assert rc == 143, sim.output()


def snapshot(bus):
    return {n: (list(bus.get(keys.truth(n)).pose), list(bus.get(keys.odom(n)).pose)) for n in NAMES}


def wait_stopped(bus, name: str) -> None:
    """Until the robot's measured twist is exactly zero on two odom samples in a row (noise ~ |v|)."""
    t0 = bus.get(keys.odom(name)).stamp

    def still():
        o = bus.get(keys.odom(name))
        return o.stamp > t0 + 0.1 and o.twist == [0.0, 0.0]

    wait_for(still, what=f"{name} to stop")
    t1 = bus.get(keys.odom(name)).stamp
    wait_for(lambda: bus.get(keys.odom(name)).stamp > t1 + 0.05, what="more odometry")
    assert bus.get(keys.odom(name)).twist == [0.0, 0.0]


def drive_until_moved(bus, name: str, v: float, min_move_m: float = 0.15) -> None:
    start = list(bus.get(keys.truth(name)).pose)
    cmd = msgs.encode(msgs.CmdVel(linear=v, angular=0.0))

    def moved():
        bus.put(keys.cmd_vel(name), cmd)
        return dist(bus.get(keys.truth(name)).pose, start) > min_move_m

    wait_for(moved, poll_s=0.05, what=f"{name} to move")
    stop = msgs.encode(msgs.CmdVel(linear=0.0, angular=0.0))
    for _ in range(3):
        bus.put(keys.cmd_vel(name), stop)
    wait_stopped(bus, name)


def test_every_robot_has_a_camera_with_the_documented_intrinsics(five):
    sim, bus = five
    wait_for(lambda: all(bus.get(keys.camera(n)) for n in NAMES), what="every robot's camera")
    for n in NAMES:
        cam = bus.get(keys.camera(n))
        assert (cam.width, cam.height, cam.cx, cam.cy) == (160, 120, 80.0, 60.0)
        assert cam.fx == cam.fy == pytest.approx(80.0 / math.tan(math.radians(57.0) / 2))
        assert cam.frame >= 1 and len(cam.odom_pose) == 3 and cam.encoding == "rgb8"


def test_each_robot_obeys_only_its_own_cmd_vel(five):
    sim, bus = five
    for name in NAMES:
        before = snapshot(bus)
        drive_until_moved(bus, name, 0.3)
        after = snapshot(bus)
        for n in NAMES:
            moved_truth = dist(after[n][0], before[n][0])
            moved_odom = dist(after[n][1], before[n][1])
            if n == name:
                assert moved_truth > 0.1 and moved_odom > 0.1, (n, moved_truth, moved_odom)
                # odometry agrees with the truth to well within its noise over 0.2 m
                assert abs(moved_odom - moved_truth) < 0.02
            else:
                assert moved_truth < 1e-6 and moved_odom < 1e-6, (name, n, moved_truth, moved_odom)


def test_malformed_cmd_vel_is_counted_and_dropped(five):
    sim, bus = five
    name = "turtlebot3"
    key = keys.cmd_vel(name)
    wait_for(lambda: bus.get(keys.SIM_STATUS), what="sim/status")
    base = bus.get(keys.SIM_STATUS).dropped.get(key, 0)
    before = list(bus.get(keys.truth(name)).pose)
    bad = [
        b"\xc1 not msgpack",
        msgspec.msgpack.encode([1, 2, 3]),                                                 # not a map
        msgs.encode(msgs.Odom(pose=[0, 0, 0], twist=[0, 0])),                              # wrong schema
        msgspec.msgpack.encode({"schema": "CmdVel/1", "stamp": 0.0, "linear": "fast", "angular": 0.0}),  # wrong type
        msgspec.msgpack.encode({"schema": "CmdVel/1", "stamp": 0.0, "linear": float("nan"), "angular": 0.0}),
        msgspec.msgpack.encode({"schema": "CmdVel/1", "stamp": 0.0, "linear": 0.1, "angular": float("inf")}),
        msgs.encode(msgs.CmdVel(linear=1e9, angular=0.0)),                                 # huge
        msgs.encode(msgs.CmdVel(linear=0.0, angular=4.0)),                                 # beyond 3.14 rad/s
    ]
    for payload in bad:
        bus.put(key, payload)
    wait_for(lambda: bus.get(keys.SIM_STATUS).dropped.get(key, 0) >= base + len(bad), what="the drop counter")
    assert bus.get(keys.SIM_STATUS).dropped[key] == base + len(bad)
    assert dist(bus.get(keys.truth(name)).pose, before) < 1e-6
    assert sim.proc.poll() is None
    # still alive and obeying a valid command
    drive_until_moved(bus, name, -0.3, min_move_m=0.1)
    # a frame_ack carrying a command is checked the same way
    ack_key = keys.frame_ack(name)
    bus.put(ack_key, msgs.encode(msgs.FrameAck(frame=1, linear=5.0, angular=0.0)))
    bus.put(ack_key, msgs.encode(msgs.FrameAck(frame=1, linear=0.1)))
    wait_for(lambda: bus.get(keys.SIM_STATUS).dropped.get(ack_key, 0) >= 2, what="the frame_ack drop counter")
    # logged once per sender (all of these came from this test's one session)
    assert sim.output().count("dropped malformed message on robot/turtlebot3/cmd_vel") == 1


def test_world_is_published_and_queryable(five):
    sim, bus = five
    replies = list(bus.session.get(keys.SIM_WORLD, timeout=10.0))
    worlds = [msgs.decode(r.ok.payload.to_bytes(), msgs.World) for r in replies if r.ok is not None]
    assert len(worlds) == 1
    w = worlds[0]
    assert [r.name for r in w.robots] == NAMES
    assert len(w.landmarks) >= 1 and all(len(lm.position) == 2 for lm in w.landmarks)
    assert all(r.marker_color is not None and len(r.pose) == 3 for r in w.robots)
    assert len(w.walls) == 4


def test_safety_timeout_stops_the_robot(five):
    sim, bus = five
    name = "turtlebot5"
    start = list(bus.get(keys.truth(name)).pose)
    bus.put(keys.cmd_vel(name), msgs.encode(msgs.CmdVel(linear=0.4, angular=0.0)))   # one command only
    wait_for(lambda: bus.get(keys.odom(name)).twist[0] > 0.05, what=f"{name} to start")
    wait_stopped(bus, name)
    moved = dist(bus.get(keys.truth(name)).pose, start)
    # 0.5 s timeout: accelerates for 0.4 s to 0.4 m/s, cruises, brakes at 1 m/s^2: well under 0.5 m
    assert 0.05 < moved < 0.5


def test_inspection_commands_against_a_running_sim(five, tmp_path):
    sim, bus = five
    out = subprocess.run(fleet("keys", "--connect", sim.ep, "--seconds", "2", "--json", "--wait", "30"),
                         capture_output=True, text=True, timeout=scaled(60))
    assert out.returncode == 0, out.stderr
    table = json.loads(out.stdout)
    found = {r["key"]: r for r in table["keys"]}
    for n in NAMES:
        for k in (keys.odom(n), keys.camera(n), keys.truth(n)):
            assert k in found, k
        assert found[keys.odom(n)]["rate_hz"] > 5 and found[keys.camera(n)]["mean_bytes"] > 160 * 120 * 7
    assert keys.SIM_CLOCK in found and keys.SIM_STATUS in found
    assert keys.SIM_READY in table["liveliness"]
    # the human form too
    out = subprocess.run(fleet("keys", "--connect", sim.ep, "--seconds", "1", "--wait", "30"), capture_output=True,
                         text=True, timeout=scaled(60))
    assert out.returncode == 0 and "robot/turtlebot1/odom" in out.stdout

    out = subprocess.run(fleet("echo", keys.odom("turtlebot2"), "--count", "2", "--connect", sim.ep, "--wait", "30"),
                         capture_output=True, text=True, timeout=scaled(60))
    assert out.returncode == 0, out.stderr
    lines = [ln for ln in out.stdout.splitlines() if ln.startswith("robot/turtlebot2/odom: ")]
    assert len(lines) == 2
    msg = json.loads(lines[0].split(": ", 1)[1])
    assert msg["schema"] == "Odom/1" and len(msg["pose"]) == 3 and len(msg["twist"]) == 2
    out = subprocess.run(fleet("echo", keys.camera("turtlebot2"), "--count", "1", "--connect", sim.ep, "--wait", "30"),
                         capture_output=True, text=True, timeout=scaled(60))
    assert out.returncode == 0 and "<57600 bytes>" in out.stdout and "<76800 bytes>" in out.stdout

    # without --connect: the endpoint comes from ./fleet.toml's network.listen
    write_fleet(tmp_path / "fleet.toml", [("x", [0.0, 0.0, 0.0])], tables={"network": {"listen": [sim.ep]}})
    out = subprocess.run(fleet("echo", keys.SIM_CLOCK, "--count", "1", "--wait", "30"), capture_output=True, text=True,
                         timeout=scaled(60),
                         cwd=tmp_path)
    assert out.returncode == 0 and '"schema": "Clock/1"' in out.stdout, out.stderr

    name = "turtlebot4"
    before = list(bus.get(keys.truth(name)).pose)
    out = subprocess.run(fleet("drive", name, "0.3", "0", "--seconds", "1.5", "--connect", sim.ep, "--wait", "30"),
                         capture_output=True, text=True, timeout=scaled(60))
    assert out.returncode == 0, out.stderr
    wait_stopped(bus, name)
    assert dist(bus.get(keys.truth(name)).pose, before) > 0.1


# -- lockstep and exit statuses (a two-robot world) ---------------------------------------------
TWO_TEXT = fleet_toml([("a", [0.0, 0.0, 0.0]), ("b", [0.0, 1.5, 0.0])], [(1, [1.0, 0.0, 0.0], [2.0, 0.0])],
                      tables={"sim": {"seed": 11}})


@pytest.fixture
def two_file(tmp_path):
    p = tmp_path / "two.toml"
    p.write_text(TWO_TEXT)
    return p


def test_lockstep_waits_for_the_live_agents_frame_acks(two_file, tmp_path):
    sim = SimProc(two_file, tmp_path, "--lockstep", "--rtf", "0", "--duration", "0", "--stall-timeout", "120").wait_up()
    bus = Listener(sim.ep)
    try:
        bus.follow(keys.SIM_CLOCK, msgs.Clock)
        bus.follow(keys.camera("a"), msgs.Camera, keep=True)
        bus.follow(keys.SIM_STATUS, msgs.SimStatus)
        # nobody alive: lockstep does not block
        wait_for(lambda: bus.get(keys.SIM_CLOCK) and bus.get(keys.SIM_CLOCK).stamp > 1.0, what="a free-running clock")
        token = bus.session.liveliness().declare_token(keys.alive("a"))
        ack_pub = bus.publisher(keys.frame_ack("a"))
        wait_for(lambda: bus.get(keys.SIM_STATUS) and "a" in bus.get(keys.SIM_STATUS).alive, what="the sim to see a's agent")

        def stuck_frame():
            """The frame the sim waits on: the clock sits at its stamp for 1 s of wall time."""
            cam = bus.get(keys.camera("a"))
            clock = bus.get(keys.SIM_CLOCK)
            if cam is None or clock is None or clock.stamp > cam.stamp + 1e-9:
                return None
            time.sleep(1.0)
            cam2, clock2 = bus.get(keys.camera("a")), bus.get(keys.SIM_CLOCK)
            if cam2.frame == cam.frame and clock2.stamp <= cam.stamp + 1e-9:
                return cam
            return None

        for _ in range(2):
            held = wait_for(stuck_frame, what="lockstep to hold a frame", poll_s=0.05)
            ack_pub.put(msgs.encode(msgs.FrameAck(frame=held.frame)))
            wait_for(lambda: bus.get(keys.SIM_CLOCK).stamp > held.stamp + 0.05, what="the clock to advance after the ack")
            nxt = wait_for(lambda: bus.get(keys.camera("a")).frame > held.frame and bus.get(keys.camera("a")),
                           what="the next frame")
            assert nxt.frame == held.frame + 1
            assert nxt.stamp == pytest.approx(held.stamp + 0.1, abs=1e-6)
        assert bus.get(keys.SIM_STATUS).stalls == 0
        # the agent goes away: the sim runs freely again
        token.undeclare()
        t = bus.get(keys.SIM_CLOCK).stamp
        wait_for(lambda: bus.get(keys.SIM_CLOCK).stamp > t + 2.0, what="a free-running clock again")
    finally:
        bus.close()
        rc = sim.stop(signal.SIGINT)
    assert rc == 130, sim.output()


def test_lockstep_stall_timeout_proceeds_and_counts(two_file, tmp_path):
    sim = SimProc(two_file, tmp_path, "--lockstep", "--rtf", "0", "--duration", "0", "--stall-timeout", "0.3").wait_up()
    bus = Listener(sim.ep)
    try:
        bus.follow(keys.SIM_STATUS, msgs.SimStatus)
        bus.follow(keys.SIM_CLOCK, msgs.Clock)
        wait_for(lambda: bus.get(keys.SIM_CLOCK), what="the clock")
        token = bus.session.liveliness().declare_token(keys.alive("b"))   # alive, never acks
        wait_for(lambda: bus.get(keys.SIM_STATUS) and bus.get(keys.SIM_STATUS).stalls >= 2, what="stalls")
        t = bus.get(keys.SIM_CLOCK).stamp
        wait_for(lambda: bus.get(keys.SIM_CLOCK).stamp > t + 0.15, what="progress despite the silent agent")
        token.undeclare()
    finally:
        bus.close()
        sim.stop(signal.SIGTERM)


def test_duration_ends_with_status_0(two_file):
    ep = f"tcp/127.0.0.1:{free_port()}"
    out = subprocess.run(fleet("sim", str(two_file), "--listen", ep, "--duration", "1.0", "--rtf", "0"),
                         capture_output=True, text=True, timeout=scaled(120))
    assert out.returncode == 0, out.stderr


def test_bad_fleet_file_is_status_2(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[[robots]]\nname = "a b"\npose = [0, 0]\n')
    out = subprocess.run(fleet("sim", str(bad), "--duration", "1"), capture_output=True, text=True, timeout=scaled(60))
    assert out.returncode == 2
    assert "bad.toml:" in out.stderr


def _lockstep_run(two_file, tmp_path, n_frames: int) -> list[tuple[float, tuple]]:
    """One lockstep run with a fake agent on robot a that, per frame, commands then acks.

    The agent is up before the simulator (as `fleet up` does it): its session listens on a
    free port, the simulator connects there, and its token exists from t = 0.
    """
    agent_ep = f"tcp/127.0.0.1:{free_port()}"
    session = open_session(NetConfig(listen=(agent_ep,)))
    lock = threading.Lock()
    hist: list[tuple[float, tuple]] = []
    done = threading.Event()
    sim = None
    try:
        ack_pub = session.declare_publisher(keys.frame_ack("a"))

        def on_truth(sample):
            m = msgs.decode(sample.payload.to_bytes(), msgs.Truth)
            with lock:
                hist.append((m.stamp, tuple(m.pose)))

        def on_frame(sample):
            cam = msgs.decode(sample.payload.to_bytes(), msgs.Camera)
            if cam.frame > n_frames:
                done.set()
                return
            # a reaction that depends on the frame (and so on time): drive and turn; the command
            # travels in the ack (a separate cmd_vel could arrive after the ack: a step late)
            w = 0.8 * math.sin(0.3 * cam.frame)
            ack_pub.put(msgs.encode(msgs.FrameAck(frame=cam.frame, linear=0.25, angular=w)))

        subs = [session.declare_subscriber(keys.truth("a"), on_truth),
                session.declare_subscriber(keys.camera("a"), on_frame)]
        token = session.liveliness().declare_token(keys.alive("a"))
        sim = SimProc(two_file, tmp_path, "--lockstep", "--duration", "0", "--stall-timeout", "120",
                      "--connect", agent_ep)
        wait_for(done.is_set, what=f"{n_frames} lockstep frames")
        token.undeclare()
        for s in subs:
            s.undeclare()
        with lock:
            return list(hist)
    finally:
        session.close()
        if sim is not None:
            sim.stop(signal.SIGINT)


def test_lockstep_runs_with_the_same_seed_are_identical(two_file, tmp_path):
    n = 25
    a = _lockstep_run(two_file, tmp_path, n)
    b = _lockstep_run(two_file, tmp_path, n)
    t_end = 0.1 * (n - 1)                     # up to the last frame both answered
    sa = {round(t, 6): p for t, p in a if t <= t_end}
    sb = {round(t, 6): p for t, p in b if t <= t_end}
    assert sorted(sa) == sorted(sb) and len(sa) == round(t_end * 50)   # every 50 Hz truth sample, from t = 0
    assert max(abs(p[0]) for p in sa.values()) > 0.1, "robot a never moved"
    diff = [t for t in sorted(sa) if sa[t] != sb[t]]
    assert not diff, (diff[0], sa[diff[0]], sb[diff[0]], len(diff))
