"""`fleet agent` as a real process: malformed and hostile input is counted and dropped with
the map intact, a hostile peer posterior is rejected, a simulator restart loses nothing,
SIGTERM stops it cleanly (143), and a killed agent restores its map from its checkpoint."""

from __future__ import annotations

import math
import signal
import subprocess
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
from testkit import ROOT, fleet_cmd, fleet_toml, free_port, scaled, wait_for

from fleetlib import bus, keys, msgs

pytestmark = pytest.mark.slow

FLEET = fleet_toml(
    [{"name": "r1", "pose": [0.0, 0.0, 0.0], "behavior": "teleop"},
     {"name": "r2", "pose": [-1.0, -1.0, 0.0], "behavior": "teleop"}],
    [(1, [1.0, 0.0, 0.0], [2.0, 0.5]), (2, [0.0, 1.0, 0.0], [2.0, -0.5]), (3, [0.0, 0.0, 1.0], [3.0, 1.5])],
    tables={"sim": {"seed": 3}, "slam": {"initial_pose": "known"}, "sensors.camera": {"enabled": False}})


class Bench:
    """The test process plays the simulator side: it listens, the agent connects."""

    def __init__(self, tmp_path: Path, fleet: str = FLEET):
        self.port = free_port()
        self.ep = f"tcp/127.0.0.1:{self.port}"
        self.fleet = tmp_path / "fleet.toml"
        self.fleet.write_text(fleet)
        self.state = tmp_path / "state"
        self.log = tmp_path / "agent.log"
        self.session = bus.open_session(bus.NetConfig(listen=(self.ep,)))
        self.stats: list[dict] = []
        self.maps: list[dict] = []
        self.subs = [self.session.declare_subscriber(keys.stats("r1"), lambda s: self.stats.append(msgpack.unpackb(s.payload.to_bytes()))),
                     self.session.declare_subscriber(keys.map_("r1"), lambda s: self.maps.append(msgpack.unpackb(s.payload.to_bytes())))]
        self.t = 0.0
        self.x = 0.0

    def start_agent(self) -> subprocess.Popen:
        self.proc = subprocess.Popen(fleet_cmd("agent", str(self.fleet), "--robot", "r1", "--connect", self.ep,
                                               "--state-dir", str(self.state), "--checkpoint-s", "0.5"),
                                     stdout=open(self.log, "a"), stderr=subprocess.STDOUT)
        return self.proc

    def wait(self, cond, timeout=60.0, what="condition"):
        return wait_for(cond, timeout, f"the agent: {what}", proc=self.proc, poll_s=0.1,
                        detail=lambda: self.log.read_text()[-3000:])

    def drive_step(self, n=1, v=0.1):
        """Publish odometry and detections of r1 moving along x at v m/s (10 Hz)."""
        for _ in range(n):
            self.t += 0.1
            self.x += v * 0.1
            pose = [self.x, 0.0, 0.0]
            self.session.put(keys.odom("r1"), msgs.encode(msgs.Odom(stamp=self.t, pose=pose, twist=[v, 0.0])))
            dets = []
            for lid, (lx, ly) in ((1, (2.0, 0.5)), (2, (2.0, -0.5))):
                dx, dy = lx - self.x, ly
                dets.append(msgs.Detection(id=lid, range=math.hypot(dx, dy), bearing=math.atan2(dy, dx)))
            self.session.put(keys.detections("r1"), msgs.encode(msgs.Detections(stamp=self.t, detections=dets, odom_pose=pose)))
            time.sleep(0.02)

    def last_stats(self):
        return self.stats[-1] if self.stats else None

    def close(self):
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(scaled(10))
        self.session.close()


@pytest.fixture
def bench(tmp_path):
    b = Bench(tmp_path)
    b.start_agent()
    yield b
    b.close()


def test_malformed_and_hostile_input_is_dropped_and_the_map_survives(bench):
    bench.wait(lambda: bench.proc.poll() is None and bench.stats, 30, "first stats")
    bench.drive_step(20)
    st = bench.wait(lambda: (s := bench.last_stats()) and s["landmarks"] == 2 and s, 30, "two landmarks")
    steps_before = st["steps"]
    assert st["dropped"] == {}
    s = bench.session
    garbage = [b"\x00\xff not msgpack",                                                    # not msgpack
               msgpack.packb([1, 2, 3]),                                                   # not a map
               msgpack.packb({"schema": "Odom/1", "pose": "x"}),                           # wrong types
               msgs.encode(msgs.Odom(stamp=1.0, pose=[float("nan"), 0.0, 0.0], twist=[0.0, 0.0])),  # NaN
               msgpack.packb({"schema": "Odom/1", "stamp": 1.0, "pose": [0, 0], "twist": [0, 0]})]  # short pose
    for g in garbage:           # each is malformed on every key (an Odom is the wrong schema elsewhere)
        s.put(keys.odom("r1"), g)
        s.put(keys.detections("r1"), g)
        s.put(keys.landmarks("r2"), g)
        s.put(keys.pose("r2"), g)
    s.put(keys.detections("r1"), msgpack.packb({"schema": "Detections/1", "stamp": 3.0,
                                                "detections": [{"id": 1, "range": -1.0, "bearing": 0.0}]}))
    # peers' poses and detections are not subscribed to (robot-to-robot sightings are not used):
    # the garbage on pose("r2") never reaches the agent and is not counted
    expected = {keys.odom("r1"): 5, keys.detections("r1"): 6, keys.landmarks("r2"): 5}
    bench.drive_step(10)
    st = bench.wait(lambda: (s := bench.last_stats()) and sum(s["dropped"].values()) >= 16 and s["steps"] > steps_before + 5 and s,
                    30, "16 drops counted and steps continuing")
    assert st["dropped"] == expected          # every one dropped, each counted once, nothing else
    assert st["landmarks"] == 2
    m = bench.wait(lambda: bench.maps and bench.maps[-1]["stamp"] >= bench.t - 0.5 and bench.maps[-1], 20, "a fresh map")
    for l in m["landmarks"]:
        truth = {1: (2.0, 0.5), 2: (2.0, -0.5)}[l["id"]]
        assert math.dist(l["mean"], truth) < 0.02
    # logged once per sender and key (all of them came from this test's one session)
    log = bench.log.read_text()
    for k in expected:
        assert log.count(f"dropped malformed message on {k} from") == 1, (k, log[-3000:])

    # a hostile peer: shares both landmarks, answers the posterior query with NaN
    def hostile(query):
        bad = msgs.Posterior(stamp=1.0, frame="world", robot="r2", ids=[1, 2],
                             omega=msgs.SparseMatrix(rows=[0], cols=[0], vals=[1.0], shape=[7, 7]),
                             xi=[float("nan")] * 7, mu=[0.0] * 7)
        query.reply(keys.posterior("r2"), msgs.encode(bad))

    q = s.declare_queryable(keys.posterior("r2"), hostile)
    s.put(keys.landmarks("r2"), msgs.encode(msgs.Landmarks(stamp=1.0, ids=[1, 2], version=1, frame="world")))
    bench.drive_step(5)
    post_key = keys.posterior("r2")
    st = bench.wait(lambda: (x := bench.last_stats()) and x["merge_rejections"] >= 2
                    and x["dropped"].get(post_key) == x["merge_rejections"] and x, 30,
                    "the hostile posterior rejected twice, each rejection a drop")
    assert st["merges"] == 0 and st["landmarks"] == 2
    assert {k: v for k, v in st["dropped"].items() if k != post_key} == expected
    assert bench.log.read_text().count(f"dropped malformed message on {post_key} from") == 1
    q.undeclare()
    # still alive and mapping; SIGTERM ends it cleanly with 143
    assert bench.proc.poll() is None
    bench.proc.send_signal(signal.SIGTERM)
    assert bench.proc.wait(scaled(20)) == 143


def _posterior(bench) -> msgs.Posterior | None:
    """The agent's posterior (its full information form) from its queryable, or None."""
    for r in bench.session.get(keys.posterior("r1"), timeout=5.0):
        if r.ok is not None:
            return msgs.decode(r.ok.payload.to_bytes(), msgs.Posterior)
    return None


def _dense(om: msgs.SparseMatrix) -> np.ndarray:
    """Omega from its wire form (the upper triangle, r <= c), mirrored."""
    U = np.zeros(tuple(om.shape))
    np.add.at(U, (np.asarray(om.rows), np.asarray(om.cols)), np.asarray(om.vals))
    return U + np.triu(U, 1).T


def test_killed_agent_restores_its_map_from_the_checkpoint(bench):
    """SIGKILL after a checkpoint of a frozen state (no input after the last step): the
    restarted agent's map (means, pose) and its posterior (Omega, xi, mu) equal the ones
    before the kill to 1e-9, and its covariances are the marginals of that Omega."""
    bench.wait(lambda: bench.stats, 30, "first stats")
    bench.drive_step(20)
    bench.wait(lambda: (s := bench.last_stats()) and s["landmarks"] == 2, 30, "two landmarks")
    # every input consumed: a map at the last stamp driven; then a checkpoint written after it
    bench.wait(lambda: bench.maps and abs(bench.maps[-1]["stamp"] - bench.t) < 1e-9, 30, "a map at the last stamp")
    n_maps = len(bench.maps)
    ck = bench.state / "checkpoint.npz"

    def checkpointed_last_step():
        try:
            with np.load(ck) as d:
                return abs(float(d["core.last_stamp"][0]) - bench.t) < 1e-9
        except (OSError, KeyError, ValueError):
            return False

    bench.wait(checkpointed_last_step, 30, "a checkpoint of the last step")
    bench.wait(lambda: len(bench.maps) > n_maps, 30, "a map after that checkpoint")
    before_map = bench.maps[-1]
    before_post = bench.wait(lambda: _posterior(bench), 30, "the posterior before the kill")
    bench.proc.kill()
    bench.proc.wait(scaled(10))
    bench.stats.clear()
    bench.maps.clear()
    bench.start_agent()
    st = bench.wait(lambda: (s := bench.last_stats()) and s, 30, "stats after restart")
    assert st["restored_from_checkpoint"] is True and st["landmarks"] == 2
    after_map = bench.wait(lambda: bench.maps and bench.maps[-1], 30, "a map after restart")
    after_post = bench.wait(lambda: _posterior(bench), 30, "the posterior after restart")

    # the full information form, bit for bit up to 1e-9
    assert after_post.ids == before_post.ids
    np.testing.assert_allclose(_dense(after_post.omega), _dense(before_post.omega), rtol=0, atol=1e-9)
    np.testing.assert_allclose(after_post.xi, before_post.xi, rtol=0, atol=1e-9)
    np.testing.assert_allclose(after_post.mu, before_post.mu, rtol=0, atol=1e-9)
    # the map: the same pose and landmark means; covariances = blocks of the restored Omega^-1
    np.testing.assert_allclose(after_map["pose"], before_map["pose"], rtol=0, atol=1e-9)
    before = {l["id"]: l for l in before_map["landmarks"]}
    after = {l["id"]: l for l in after_map["landmarks"]}
    assert set(after) == set(before) == {1, 2}
    Sigma = np.linalg.inv(_dense(before_post.omega))
    np.testing.assert_allclose(after_map["pose_cov"], Sigma[:3, :3], rtol=1e-9, atol=1e-12)
    for k, j in enumerate(before_post.ids):
        np.testing.assert_allclose(after[j]["mean"], before[j]["mean"], rtol=0, atol=1e-9)
        s = slice(3 + 2 * k, 5 + 2 * k)
        np.testing.assert_allclose(after[j]["cov"], Sigma[s, s], rtol=1e-9, atol=1e-12)

    bench.drive_step(5)
    st = bench.wait(lambda: (s := bench.last_stats()) and s["steps"] > 0 and s, 30, "steps after restart")
    assert st["landmarks"] == 2


def test_agent_survives_a_simulator_restart(tmp_path):
    """Real `fleet sim` killed and started again on the same port: the agent reconnects, keeps
    its map, re-anchors its odometry (the new simulator's time starts at 0) and maps on."""
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    log = open(tmp_path / "agent.log", "w")
    agent = subprocess.Popen(fleet_cmd("agent", str(ROOT / "fleet.toml"), "--robot", "turtlebot2", "--connect", ep),
                             stdout=log, stderr=subprocess.STDOUT)
    obs = bus.open_session(bus.NetConfig(connect=(ep,)))
    stats: list[dict] = []
    _sub = obs.declare_subscriber(keys.stats("turtlebot2"), lambda s: stats.append(msgpack.unpackb(s.payload.to_bytes())))
    sims = []

    def start_sim():
        p = subprocess.Popen(fleet_cmd("sim", str(ROOT / "fleet.toml"), "--listen", ep, "--duration", "0"),
                             stdout=open(tmp_path / f"sim{len(sims)}.log", "w"), stderr=subprocess.STDOUT)
        sims.append(p)
        return p

    def wait(cond, timeout, what):
        return wait_for(cond, timeout, f"the agent: {what}", proc=agent, poll_s=0.2,
                        detail=lambda: (tmp_path / "agent.log").read_text()[-3000:])

    try:
        start_sim()
        st = wait(lambda: stats and stats[-1]["landmarks"] >= 2 and stats[-1]["steps"] > 40 and stats[-1], 60,
                  "landmarks before the restart")
        n_before, steps_before = st["landmarks"], st["steps"]
        sims[0].kill()
        sims[0].wait(scaled(10))
        wait_for(lambda: not bus.tcp_accepting(ep), 30, f"the killed simulator's endpoint {ep} to close")
        start_sim()
        st = wait(lambda: stats and stats[-1]["odom_resets"] >= 1 and stats[-1]["steps"] > steps_before + 20 and stats[-1],
                  60, "steps after the restart")
        assert st["landmarks"] >= n_before
        assert agent.poll() is None
    finally:
        for p in sims:
            if p.poll() is None:
                p.terminate()
                p.wait(scaled(10))
        agent.terminate()
        agent.wait(scaled(15))
        obs.close()


def test_without_a_camera_the_schedule_follows_the_stream_not_the_wall_clock(bench):
    """Odometry at 50 Hz and detections at 5 Hz with a 1.2 s gap, published as fast as the bus
    takes them (a burst the agent cannot step in real time): the agent's posterior equals
    core.run_recorded on the same messages to 1e-9 (a step per detections message, odometry
    alone after IDLE_STEP_S without a step), as at any pace. Before, the agent stepped on
    whichever odometry message was the newest when it looked: the result depended on timing."""
    from fleetlib import config as fconfig
    from robot_agent.core import AgentCore, run_recorded, seif_config

    bench.wait(lambda: bench.stats, 30, "first stats")
    odom, dets = [], []
    v, w = 0.15, 0.1
    for k in range(1, 301):                                   # 6 s of odometry at 50 Hz
        t = 0.02 * k
        th = w * t
        x, y = v / w * math.sin(th), v / w * (1.0 - math.cos(th))
        pose = [x, y, th]
        odom.append(msgs.Odom(stamp=t, pose=pose, twist=[v, w], seq=k))
        if k % 10 == 0 and not 2.0 < t < 3.2:                 # detections at 5 Hz, a 1.2 s gap
            ds = []
            for lid, (lx, ly) in ((1, (2.0, 0.5)), (2, (2.0, -0.5)), (3, (3.0, 1.5))):
                dx, dy = lx - x, ly - y
                ds.append(msgs.Detection(id=lid, range=math.hypot(dx, dy),
                                         bearing=math.atan2(dy, dx) - th + 0.001 * math.sin(7 * t + lid)))
            dets.append(msgs.Detections(stamp=t, detections=ds, odom_pose=pose))
    stream = sorted([(o.stamp, 0, o) for o in odom] + [(d.stamp, 1, d) for d in dets], key=lambda e: (e[0], e[1]))
    for _t, kind, m in stream:                                # one publisher, in stamp order, no pacing
        bench.session.put(keys.detections("r1") if kind else keys.odom("r1"), msgs.encode(m))
    cfg = fconfig.load(str(bench.fleet))
    slam = cfg.slam
    core = AgentCore("r1", "world", np.zeros(3), np.diag([slam.range_sigma_m ** 2, slam.bearing_sigma_rad ** 2]),
                     seif_config(cfg), gate_chi2=slam.gate_chi2, relocalise_after=slam.relocalise_after,
                     relocalise_sigma=tuple(slam.relocalise_sigma))
    run_recorded(core, odom, dets, motion_only_steps=True)
    want_steps = core.stats.steps
    assert want_steps > len(dets)                              # the gap made motion-only steps
    bench.wait(lambda: (s := bench.last_stats()) and s["steps"] == want_steps
               and abs(s["stamp"] - odom[-1].stamp) < 1e-9 or (s or {}).get("steps", 0) > want_steps,
               scaled(60), f"{want_steps} steps")
    assert bench.last_stats()["steps"] == want_steps
    got = bench.wait(lambda: (p := _posterior(bench)) and abs(p.stamp - odom[-1].stamp) < 1e-9 and p, 30,
                     "the posterior of the last step")
    Om, xi = core.seif.information()
    assert list(got.ids) == [int(j) for j in core.seif.ids]
    np.testing.assert_allclose(_dense(got.omega), Om.toarray(), rtol=0, atol=1e-9)
    np.testing.assert_allclose(got.xi, xi, rtol=0, atol=1e-9)
    # the packed form the agents exchange (form=packed), asked of the same revision: the
    # same ids and exact mean, Omega the contract's rounded to float32, xi = Omega mu
    from merger.packed import decode_posterior
    replies = [r.ok.payload.to_bytes() for r in bench.session.get(keys.posterior_packed("r1"), timeout=5.0)
               if r.ok is not None]
    assert len(replies) == 1
    assert msgs.schema_of(replies[0]) == "PackedPosterior/1"
    pk = decode_posterior(replies[0])
    assert pk.stamp == got.stamp and list(pk.ids) == list(got.ids) and pk.robot == "r1"
    np.testing.assert_array_equal(pk.mu, np.asarray(got.mu))
    np.testing.assert_array_equal(pk.Omega.toarray(), _dense(got.omega).astype(np.float32).astype(float))
    np.testing.assert_allclose(pk.xi, pk.Omega @ pk.mu, rtol=0, atol=1e-12)


def test_a_landmark_list_is_announced_when_it_changes_and_a_new_revision_only_every_2_s(bench):
    """Every agent hears every peer's robot/<name>/landmarks, so what one agent announces is
    multiplied by the fleet size. A new list goes out at the next map publish; a posterior that
    only sharpened (a new revision, same list) at most every LANDMARKS_ANNOUNCE_S. At the map
    rate (2 Hz) it was 2 messages a second from every agent to every agent."""
    from fleetlib.constants import LANDMARKS_ANNOUNCE_S

    got: list[tuple[float, dict]] = []
    sub = bench.session.declare_subscriber(keys.landmarks("r1"), lambda s: got.append(
        (time.monotonic(), msgpack.unpackb(s.payload.to_bytes()))))
    try:
        bench.wait(lambda: bench.stats, 30, "first stats")
        bench.drive_step(10)
        bench.wait(lambda: any(len(m["ids"]) == 2 for _, m in got), 20, "the list of both landmarks announced")
        t0, n0 = time.monotonic(), len(got)
        while time.monotonic() - t0 < 6.0:          # steps go on: a new revision at every map publish
            bench.drive_step(5)
        window = [m for t, m in got[n0:] if t >= t0]
        assert {m["version"] for m in window} == {got[n0 - 1][1]["version"]}       # the same list
        assert len({m["revision"] for m in window}) >= 2                            # newer posteriors
        assert len(window) <= 6.0 / LANDMARKS_ANNOUNCE_S + 1, [m["revision"] for m in window]
    finally:
        sub.undeclare()


def test_the_latest_merged_map_answers_a_query(bench):
    """robot/<name>/merged is also a queryable with the latest merged map: a put lost on a
    congested link (a hundred agents across routers lost a quarter of them) is not lost for
    a viewer or an observer that asks. Before the first merge it answers an error."""
    from merger.posterior import make
    from merger.posterior import to_msg as posterior_msg

    s = bench.session
    puts: list[bytes] = []
    sub = s.declare_subscriber(keys.merged("r1"), lambda x: puts.append(x.payload.to_bytes()))
    bench.wait(lambda: bench.stats, 30, "first stats")
    replies = list(s.get(keys.merged("r1"), timeout=5.0))
    assert replies and all(r.ok is None for r in replies)            # no merged map yet: an error
    # a benign peer in the world frame that mapped both landmarks
    mu = np.array([-1.0, -1.0, 0.0, 2.0, 0.5, 2.0, -0.5])
    Omega = np.diag([100.0] * 3 + [400.0] * 4)
    peer = make("r2", "world", [1, 2], Omega, Omega @ mu, mu, version=1, stamp=1.0)
    q = s.declare_queryable(keys.posterior("r2"), lambda query: query.reply(keys.posterior("r2"),
                                                                            msgs.encode(posterior_msg(peer))))
    try:
        s.put(keys.landmarks("r2"), msgs.encode(msgs.Landmarks(stamp=1.0, ids=[1, 2], version=1, frame="world",
                                                               revision=1)))
        bench.drive_step(20)
        bench.wait(lambda: (x := bench.last_stats()) and x["merges"] >= 1 and puts, 40, "a merge and its put")
        got = None
        for r in s.get(keys.merged("r1"), timeout=5.0):
            if r.ok is not None:
                got = r.ok.payload.to_bytes()
        assert got is not None
        m = msgs.decode(got, msgs.Merged)
        assert "r2" in m.merged_with and {lm.id for lm in m.landmarks} == {1, 2}
        assert got in puts[-3:]                                          # the latest one published
    finally:
        q.undeclare()
        sub.undeclare()


def test_an_agent_without_a_fresh_round_adopts_a_peers_fresher_consensus(tmp_path):
    """A large fleet's rounds are far apart: an agent that has published no merged map for
    ADOPT_MIN_WAIT_S takes the consensus of the peer announcing the most fused versions
    (`Landmarks.fused`), pulled from `robot/<peer>/merged`, when it covers every origin the
    agent's own merged map did, with more versions in all; it publishes it in its own frame
    (`adopted_from`), and a stale or foreign one is refused. Unknown start poses: r1 maps in
    r1/start."""
    from merger.posterior import make
    from merger.posterior import to_msg as posterior_msg

    from fleetlib.se2 import compose, inverse

    b = Bench(tmp_path, FLEET.replace('initial_pose = "known"', 'initial_pose = "unknown"'))
    b.start_agent()
    s = b.session
    puts: list[msgs.Merged] = []
    sub = s.declare_subscriber(keys.merged("r1"), lambda x: puts.append(msgs.decode(x.payload.to_bytes(), msgs.Merged)))
    # r2 in its own start frame, which sits at T_21 in r1's: landmarks 1 and 2 seen from there
    T_12 = np.array([-1.0, -1.0, 0.3])            # r2's frame in r1's (x_r1 = T_12 (+) x_r2)
    T_21 = inverse(T_12)
    l1, l2 = compose(T_21, [2.0, 0.5, 0.0])[:2], compose(T_21, [2.0, -0.5, 0.0])[:2]
    mu = np.array([0.0, 0.0, 0.0, *l1, *l2])
    Omega = np.diag([100.0] * 3 + [400.0] * 4)
    peer = make("r2", "r2/start", [1, 2], Omega, Omega @ mu, mu, version=1, stamp=1.0)
    served: dict[str, bytes] = {}

    def on_query(query):
        k = str(query.key_expr)
        if k in served:
            query.reply(k, served[k])

    q = [s.declare_queryable(keys.posterior("r2"), on_query), s.declare_queryable(keys.merged("r2"), on_query)]
    served[keys.posterior("r2")] = msgs.encode(posterior_msg(peer))
    try:
        b.wait(lambda: b.stats, 30, "first stats")
        s.put(keys.landmarks("r2"), msgs.encode(msgs.Landmarks(stamp=1.0, ids=[1, 2], version=1, frame="r2/start",
                                                               revision=1)))
        b.drive_step(20)
        b.wait(lambda: puts and "r2" in puts[-1].merged_with, 40, "a merged map with r2")
        mine = dict(puts[-1].versions)
        assert set(mine) == {"r1", "r2"} and not puts[-1].adopted_from
        # r2's consensus of r1, r2 and r3 (landmark 3 only r3 mapped), in r2's frame; r1 stops driving
        lm3_r2 = compose(T_21, [3.0, 1.5, 0.0])[:2]
        C3 = np.array([[0.02, 0.005], [0.005, 0.01]])
        theirs = {"r1": mine["r1"], "r2": 1, "r3": 4}

        def consensus(versions, T_for_r1=T_21):
            return msgs.encode(msgs.Merged(
                stamp=2.0, frame="r2/start", pose=[0.1, 0.0, 0.0], pose_cov=np.eye(3).tolist(),
                landmarks=[msgs.LandmarkEstimate(id=1, mean=[float(v) for v in l1], cov=(np.eye(2) * 1e-3).tolist()),
                           msgs.LandmarkEstimate(id=2, mean=[float(v) for v in l2], cov=(np.eye(2) * 1e-3).tolist()),
                           msgs.LandmarkEstimate(id=3, mean=[float(v) for v in lm3_r2], cov=C3.tolist())],
                merged_with=["r1", "r3"], T_self_peer={"r1": [float(v) for v in T_for_r1], "r3": [0.5, 0.5, 0.0]},
                versions=versions))

        # first a consensus that lacks nothing but is not fresher (fewer versions in all): refused
        served[keys.merged("r2")] = consensus({"r1": mine["r1"], "r2": 0})
        s.put(keys.landmarks("r2"), msgs.encode(msgs.Landmarks(stamp=2.0, ids=[1, 2], version=1, frame="r2/start",
                                                               revision=1, fused=10**6)))
        time.sleep(scaled(17.0))
        assert b.last_stats()["adoptions"] == 0 and not any(m.adopted_from for m in puts)
        # then a fresher one: adopted and published in r1's frame
        served[keys.merged("r2")] = consensus(theirs)
        b.wait(lambda: b.last_stats()["adoptions"] >= 1 and puts[-1].adopted_from == "r2", 30, "an adoption")
        got = puts[-1]
        assert got.frame == "r1/start" and got.versions == theirs and set(got.merged_with) == {"r2", "r3"}
        est = {lm.id: lm for lm in got.landmarks}
        assert set(est) == {1, 2, 3}
        np.testing.assert_allclose(est[3].mean, [3.0, 1.5], atol=1e-9)      # T_12 (+) its position in r2's frame
        R = np.array([[np.cos(0.3), -np.sin(0.3)], [np.sin(0.3), np.cos(0.3)]])
        np.testing.assert_allclose(est[3].cov, R @ C3 @ R.T, atol=1e-12)
        np.testing.assert_allclose(got.T_self_peer["r2"], T_12, atol=1e-9)
        np.testing.assert_allclose(got.T_self_peer["r3"], compose(T_12, [0.5, 0.5, 0.0]), atol=1e-9)
        # the merged queryable serves the adopted map
        replies = [r.ok.payload.to_bytes() for r in s.get(keys.merged("r1"), timeout=5.0) if r.ok is not None]
        assert replies and msgs.decode(replies[-1], msgs.Merged).adopted_from == "r2"
    finally:
        for x in q:
            x.undeclare()
        sub.undeclare()
        b.close()
