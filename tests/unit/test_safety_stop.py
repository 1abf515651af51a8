"""The safety stop (robot_agent.safety): the depth scan, the peer tracker, the arc check,
and a crowd in the real simulator (cameras, detector, behaviour, safety; no processes).

Measured before this module (the old stop: nearest valid depth in the image's central
third, robots sighted within 0.75 m and 0.6 rad): 20 wandering robots in a 10 m field
(`fleet new -n 20 --world field --landmarks 40 --behavior wander`) had 68 robot-robot and
23 robot-world contacts in 60 s (10 Hz camera); with it, none; in the field as generated
now (5 Hz camera) 42 and 23 with the old stop, none with this one. The test below runs a denser,
smaller crowd (10 robots in 6 m x 6 m, 5 Hz camera, 20 s) with the old stop as the control:
9 robot-robot and 2 robot-world contacts measured with the old stop, none with this one.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from fleet import cli
from fleetlib import config
from robot_agent import behaviour, detect, safety

VETO_KNOWS_LATENCY = 1.0
FX = 80.0 / math.tan(math.radians(28.5))
CFG = safety.SafetyConfig(fx=FX, cx=80.0, cy=60.0)


def _floor_depth(h=120, w=160) -> np.ndarray:
    v = np.arange(h) + 0.5
    z = np.where(v > 60, 0.3 * FX / np.maximum(v - 60, 1e-9), 0.0)
    z = np.where((z >= 0.5) & (z <= 5.0), z, 0.0)
    return np.repeat(z[:, None], w, axis=1).astype(np.float32)


def test_scan_floor_wall_and_too_near():
    d = _floor_depth()
    assert len(safety.scan_from_depth(d, CFG)) == 0                 # only floor: nothing in the way
    wall = d.copy()
    wall[60:, :] = np.minimum(np.where(wall[60:, :] > 0, wall[60:, :], 9.0), 1.2)   # a wall 1.2 m ahead
    pts = safety.scan_from_depth(wall, CFG)
    assert len(pts) == 80 and np.allclose(pts[:, 0], 1.2)
    near = d.copy()
    near[40:, 70:90] = 0.0                                          # something nearer than 0.5 m, centre columns
    pts = safety.scan_from_depth(near, CFG)
    assert len(pts) == 10 and np.allclose(pts[:, 0], safety.NEAR_GUESS_M) and np.all(np.abs(pts[:, 1]) < 0.04)


def test_fit_se2_recovers_a_transform():
    rng = np.random.default_rng(1)
    T = np.array([1.5, -0.7, 2.1])
    src = rng.uniform(-3, 3, size=(6, 2))
    c, s = math.cos(T[2]), math.sin(T[2])
    dst = src @ np.array([[c, -s], [s, c]]).T + T[:2]
    est, rms = safety.fit_se2(src, dst)
    assert np.allclose(est, T, atol=1e-9) and rms < 1e-9


def test_tracker_follows_a_peer_seen_only_once_in_a_while():
    """A and B start in unknown frames (B's odometry frame is A's turned and shifted); A sees B
    twice; later B, out of sight, is placed from its own odometry alone."""
    T_ab = np.array([2.0, 1.0, 0.8])            # B's odometry frame in A's
    tr = safety.PeerTracker("a")

    def b_in_a(q):
        return safety._to_odom(T_ab, np.asarray(q, float)[None, :2])[0]

    a_pose = np.array([0.0, 0.0, 0.0])
    for k, qb in enumerate([np.array([0.0, 0.0, 0.3]), np.array([0.5, 0.2, 0.3])]):
        t = 0.1 * k
        rel = b_in_a(qb) - a_pose[:2]
        tr.on_own(t, a_pose, [("b", float(np.hypot(*rel)), float(math.atan2(rel[1], rel[0])))])
        tr.on_peer(t, "b", qb, [])
    tr.on_own(5.0, a_pose, [])
    tr.on_peer(5.0, "b", [1.7, -0.4, 2.0], [])
    (pos, unc), = tr.positions(5.0).values()
    assert np.allclose(pos, b_in_a([1.7, -0.4]), atol=1e-9) and unc == pytest.approx(safety.TRACK_MARGIN_M)
    assert tr.positions(5.0 + safety.TRACK_FRESH_S + 0.01) == {}     # its pose is stale: no longer placed


def test_a_peer_never_sighted_is_placed_from_the_slam_estimates():
    """The contact seen in a 20-robot bench run: two robots converging side-on, each outside
    the other's field of view, that never sighted each other. From the map-from-odometry
    transforms both publish and the merge's frame link, A places B beside it and stops."""
    T_map_odom_a = np.array([0.3, -0.2, 0.4])       # where A's odometry frame sits in A's map
    T_map_odom_b = np.array([-1.0, 2.0, -1.1])      # B's, in B's map
    T_link = np.array([0.5, 0.7, 0.9])              # B's map frame in A's (the merge's T_self_peer)
    from fleetlib.se2 import compose, inverse

    b_true_a_odom = np.array([0.0, 0.5])           # B's centre, in A's odometry frame: 0.5 m to A's left
    a_odom_pose = np.array([0.0, 0.0, 0.0])
    # B's odometry pose that puts it there
    T_aodom_bodom = compose(compose(inverse(T_map_odom_a), T_link), T_map_odom_b)
    b_odom = safety._pt_to_frame(T_aodom_bodom, *b_true_a_odom)
    for links, frames in (({"b": T_link}, ("a/start", "b/start")), ({}, ("world", "world"))):
        link = T_link if links else np.zeros(3)
        T_b = T_map_odom_b if links else compose(compose(inverse(link), T_map_odom_a), T_aodom_bodom)
        tr = safety.PeerTracker("a")
        tr.set_map(frames[0], T_map_odom_a)
        tr.set_links(links)
        tr.on_own(1.0, a_odom_pose, [])
        assert tr.positions(1.0) == {}                                    # nothing heard of B yet
        tr.on_peer(1.0, "b", [*b_odom, 0.0], [], T_b, frames[1])
        (pos, unc), = tr.positions(1.0).values()
        assert np.allclose(pos, b_true_a_odom, atol=1e-9) and unc == pytest.approx(safety.MAP_TRACK_MARGIN_M)
        s = safety.Safety(CFG, tracker=tr)
        s.on_frame(1.0, a_odom_pose, _floor_depth())
        assert s.veto(0.3, 1.5)                                           # arcing left, into B
        assert not s.veto(0.3, -1.5) and not s.veto(0.0, 1.0)              # away from it, or turning in place
    tr = safety.PeerTracker("a")                                          # other frames and no link: not placed
    tr.set_map("a/start", T_map_odom_a)
    tr.on_own(1.0, a_odom_pose, [])
    tr.on_peer(1.0, "b", [*b_odom, 0.0], [], T_map_odom_b, "b/start")
    assert tr.positions(1.0) == {}


def test_veto_arc_points_robots_and_blind_peers():
    s = safety.Safety(CFG)
    s.on_frame(0.0, [0, 0, 0], _floor_depth())
    assert not s.veto(0.2, 0.0)
    s._obstacles = np.array([[0.40, 0.0]])                            # straight ahead, 0.22 m from the disc
    assert s.veto(0.3, 0.0) and s.clearance()[0][1] == 0.0        # vetoed: the path reads blocked
    assert not s.veto(0.3, 2.5)                                    # a tight left arc misses it
    assert not s.veto(0.0, 1.0)                                    # turning in place is always allowed
    s._obstacles = np.array([[-0.2, 0.0]])                           # touching behind: driving away is fine
    assert not s.veto(0.2, 0.0)
    s._obstacles = np.zeros((0, 2))
    s.on_peer_sighting(0.0, "b", 0.5)                               # b sees us 0.5 m away, we do not see it
    assert s.blind_peer() == "b" and s.clearance()[1] == 0.0 and s.veto(0.2, 0.0)
    s.on_frame(0.1, [0, 0, 0], _floor_depth(), [("b", 0.5, 2.5)])  # now we see it (behind-left)
    assert s.blind_peer() is None and not s.veto(0.2, 0.0)


def test_a_landmark_seen_from_afar_is_remembered_beside_the_robot():
    s = safety.Safety(CFG)
    s.on_frame(0.0, [0, 0, 0], _floor_depth(), landmarks=[(7, 2.0, 0.2)])   # seen 2 m ahead
    # 30 s later the robot stands beside its bar (out of the image), about to turn into it
    pose = [2.0 * math.cos(0.2) - 0.05, 2.0 * math.sin(0.2) - 0.26, 0.0]
    s.on_frame(30.0, pose, _floor_depth())
    assert s.veto(0.2, 1.0) and not s.veto(0.2, 0.0) and not s.veto(0.2, -1.0)   # only turning left hits it
    s.on_frame(30.0 + safety.LANDMARK_MEMORY_S, pose, _floor_depth())
    assert not s.veto(0.2, 1.0)                                    # forgotten after a minute


def _crowd(cfg, seconds: float, guarded: bool, keep: float = 1.0, latency_s: float = 0.0) -> dict:
    """Every robot wanders as its agent drives it (detector, behaviour, safety), in-process.
    ``keep`` < 1: an overloaded agent, which takes only that fraction of its frames (seeded);
    its robot keeps the last command until the next one or the simulator's command timeout.
    ``latency_s``: a command (and what the agent publishes) takes effect that much simulated
    time after its frame, as with a busy agent and bus."""
    drop_rng = np.random.default_rng(11)
    from sim_server.sim import Simulator

    sim = Simulator(cfg, cameras=True)
    cam, cc = sim.camera, cfg.sensors.camera
    targets = {r.name: detect.targets_from_fleet(cfg, r.name) for r in cfg.robots}
    dcfg = detect.DetectorConfig.from_camera(cc)
    beh = {r.name: behaviour.make("wander", behaviour.DriveLimits(), rng=np.random.default_rng([7, i]))
           for i, r in enumerate(cfg.robots)}
    scfg = safety.SafetyConfig(fx=cam.fx, cx=cam.cx, cy=cam.cy, mount_height_m=cc.mount_height_m,
                               depth_min_m=cc.depth_min_m, depth_max_m=cc.depth_max_m,
                               depth_noise_m=cc.depth_noise_m, hfov_rad=math.radians(cc.hfov_deg))
    saf = {r.name: safety.Safety(scfg, tracker=safety.PeerTracker(r.name)) for r in cfg.robots}
    travelled = {r.name: 0.0 for r in cfg.robots}
    delayed: list[tuple[float, str, float, float]] = []          # (when, robot, v, w)
    delayed_msgs: list[tuple[float, list]] = []
    last = {n: sim.truth(n) for n in travelled}
    try:
        while sim.t < seconds - 1e-9:
            out = sim.step()
            published = []
            for f in out.frames:
                if keep < 1.0 and drop_rng.random() > keep:
                    continue
                rgb = np.frombuffer(f.rgb, np.uint8).reshape(cc.height, cc.width, 3)
                dets = detect.detect(rgb, f.depth, cam.fx, cam.fy, cam.cx, cam.cy, targets[f.name], dcfg)
                s = saf[f.name]
                if guarded:
                    sights = [(d.robot, d.range_m, d.bearing_rad) for d in dets if d.robot]
                    s.on_frame(f.stamp, f.odom_pose, f.depth, sights,
                               [(d.id, d.range_m, d.bearing_rad) for d in dets if d.id is not None])
                    s.tracker.on_own(f.stamp, f.odom_pose, sights)
                    published.append((f.stamp, f.name, f.odom_pose, sights))
                    clr, ahead = s.clearance()
                else:           # the stop as it was: nearest depth in the central third, robots ahead
                    clr = behaviour.depth_clearance(f.depth)
                    near = [d.range_m for d in dets if d.robot is not None and abs(d.bearing_rad) < 0.6]
                    ahead = min(near) if near else math.inf
                v, w = beh[f.name].command(np.zeros(3), clr, ahead)
                if guarded and s.veto(v, w, latency_s * VETO_KNOWS_LATENCY):
                    v = 0.0
                delayed.append((f.stamp + latency_s, f.name, v, w))
            delayed_msgs.append((sim.t + latency_s, published))
            for when, n, v, w in [d for d in delayed if d[0] <= sim.t + 1e-9]:
                sim.command(n, v, w)
            delayed = [d for d in delayed if d[0] > sim.t + 1e-9]
            due = [p for when, p in delayed_msgs if when <= sim.t + 1e-9]
            delayed_msgs = [(when, p) for when, p in delayed_msgs if when > sim.t + 1e-9]
            published = [m for p in due for m in p]
            for t, n, pose, sights in published:        # each agent's detections reach the others
                for m, other in saf.items():
                    if m != n:
                        other.tracker.on_peer(t, n, pose, sights)
                        for robot, r, _ in sights:
                            if robot == m:
                                other.on_peer_sighting(t, n, r)
            for n in travelled:
                p = sim.truth(n)
                travelled[n] += math.dist(p[:2], last[n][:2])
                last[n] = p
        return {**sim.contacts.counts, "travelled_min_m": min(travelled.values())}
    finally:
        sim.close()


@pytest.mark.slow
def test_a_crowd_wanders_without_touching(tmp_path, capsys):
    out = tmp_path / "crowd.toml"
    assert cli.main(["new", "-n", "10", "--world", "field", "--landmarks", "8", "--half-extent", "3.0",
                     "--behavior", "wander", "--seed", "5", "-o", str(out)]) == 0, capsys.readouterr().err
    cfg = config.load(out)
    assert cfg.sensors.camera.rate_hz == 5.0                 # a field's camera rate: 0.2 s between commands
    control = _crowd(cfg, 20.0, guarded=False)
    assert control["robot_robot"] >= 5                       # the crowd is dense enough to collide (measured 9)
    res = _crowd(cfg, 20.0, guarded=True)
    assert res["robot_robot"] == 0 and res["robot_world"] == 0, res
    assert res["travelled_min_m"] > 2.0                      # ... and the robots still move (measured 2.58 m)
