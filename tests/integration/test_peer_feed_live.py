"""`fleet agent` with a camera follows the detections of near peers only (robot_agent.peer_feed).

The test process plays the simulator for r1 (odometry and blank camera frames at 5 Hz) and
two peers, r2 and r3, which publish beacons (every simulated second) and detections (every
frame). Known start poses: r1 places its peers from their beacons alone. The agent must send
its own beacon about once per simulated second, subscribe to the detections of the peer 1 m
away and not to those of the peer 4 m away (Zenoh's matching status on the test's publishers
says whether anyone subscribes), and swap them when the peers swap places, three seconds
(HOLD_S) after the near one left.
"""

from __future__ import annotations

import math
import subprocess
import threading
import time

import numpy as np
import pytest
from testkit import fleet_cmd, fleet_toml, free_port, scaled, wait_for

from fleetlib import bus, keys, msgs
from robot_agent import peer_feed

pytestmark = pytest.mark.slow

FLEET = fleet_toml(
    [{"name": "r1", "pose": [0.0, 0.0, 0.0], "behavior": "teleop"},
     {"name": "r2", "pose": [1.0, 0.0, math.pi], "behavior": "teleop"},
     {"name": "r3", "pose": [4.0, 0.0, 0.0], "behavior": "teleop"}],
    [(1, [1.0, 0.0, 0.0], [2.0, 2.0]), (2, [0.0, 1.0, 0.0], [2.0, -2.0])],
    tables={"sim": {"seed": 3}, "slam": {"initial_pose": "known"},
            "sensors.camera": {"enabled": True, "rate_hz": 5.0}})

W, H, HFOV = 160, 120, math.radians(57.0)


def test_an_agent_follows_the_near_peer_and_beacons_once_a_second(tmp_path):
    ep = f"tcp/127.0.0.1:{free_port()}"
    fleet = tmp_path / "fleet.toml"
    fleet.write_text(FLEET)
    log = tmp_path / "agent.log"
    session = bus.open_session(bus.NetConfig(listen=(ep,)))
    beacons, stats = [], []
    lock = threading.Lock()

    def on_beacon(s):
        with lock:
            beacons.append(msgs.decode(s.payload.to_bytes(), msgs.Detections).stamp)

    def on_stats(s):
        with lock:
            stats.append(msgs.decode(s.payload.to_bytes(), msgs.AgentStats))

    subs = [session.declare_subscriber(keys.beacon("r1"), on_beacon),
            session.declare_subscriber(keys.stats("r1"), on_stats)]
    det_pub = {p: session.declare_publisher(keys.detections(p)) for p in ("r2", "r3")}
    where = {"r2": [1.0, 0.0, math.pi], "r3": [4.0, 0.0, 0.0]}   # each peer's map-from-odometry (its odometry stands still)
    proc = subprocess.Popen(fleet_cmd("agent", str(fleet), "--robot", "r1", "--connect", ep),
                            stdout=open(log, "w"), stderr=subprocess.STDOUT)
    fx = W / 2 / math.tan(HFOV / 2)
    rgb = bytes(W * H * 3)
    depth = np.full((H, W), np.nan, dtype=np.float32).tobytes()
    clock = {"t": 0.0, "frame": 0}
    stop = threading.Event()

    def play():
        """Frames at 5 Hz of simulated time, 4x faster than the wall clock."""
        while not stop.is_set():
            t = round(clock["t"], 6)
            session.put(keys.odom("r1"), msgs.encode(msgs.Odom(stamp=t, pose=[0.0, 0.0, 0.0], twist=[0.0, 0.0])))
            session.put(keys.camera("r1"), msgs.encode(msgs.Camera(
                stamp=t, width=W, height=H, rgb=rgb, depth=depth, fx=fx, fy=fx, cx=W / 2, cy=H / 2,
                frame=clock["frame"], odom_pose=[0.0, 0.0, 0.0])))
            for p in ("r2", "r3"):
                m = msgs.encode(msgs.Detections(stamp=t, detections=[], odom_pose=[0.0, 0.0, 0.0],
                                                map_frame="world", map_from_odom=list(where[p])))
                det_pub[p].put(m)
                if clock["frame"] % 5 == 0:
                    session.put(keys.beacon(p), m)
            clock["t"] += 0.2
            clock["frame"] += 1
            time.sleep(0.05)

    player = threading.Thread(target=play, daemon=True)

    def follows(p: str) -> bool:
        return det_pub[p].matching_status.matching

    def detail():
        return log.read_text()[-3000:]

    try:
        player.start()
        wait_for(lambda: follows("r2") and stats and stats[-1].peers_followed == 1, scaled(60),
                 "r1 follows r2's detections", proc=proc, detail=detail)
        assert not follows("r3")
        # its own beacons: one per simulated second (periodic; it sights nobody)
        with lock:
            n0, t0 = len(beacons), clock["t"]
        time.sleep(2.5)
        with lock:
            got, span = len(beacons) - n0, clock["t"] - t0
        assert abs(got - span / peer_feed.BEACON_PERIOD_S) <= 1.5, (got, span)
        # the peers swap places: r3 is followed at once, r2 is let go HOLD_S later
        where["r2"], where["r3"] = [4.0, 3.0, 0.0], [0.8, 0.6, 0.0]
        swapped_at = clock["t"]
        wait_for(lambda: follows("r3") and not follows("r2"), scaled(60), "r1 follows r3 instead", proc=proc,
                 detail=detail)
        assert clock["t"] - swapped_at >= peer_feed.HOLD_S - 1.0
        assert proc.poll() is None
    finally:
        stop.set()
        player.join(5)
        proc.kill()
        proc.wait(scaled(10))
        for s in subs:
            s.undeclare()
        session.close()
