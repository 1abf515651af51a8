"""`fleet ros2` as a real process between a real `fleet sim` and a real Zenoh router.

No ROS 2 installation exists here: the router is a Zenoh router opened by the test (what
rmw_zenohd is: zenohd with ROS's configuration), and the "ROS user" is a Zenoh client of it
that speaks the format from its description (tests/ros2_reference.py, no bridge code):
it receives odometry with a valid 33-byte attachment and CDR that mcap-ros2-support
decodes, finds the liveliness tokens, and drives a robot with a Twist that carries an
attachment (the simulator's truth pose moves); a Twist without one is dropped. Then the
ros2dds format (zenoh-bridge-ros2dds's keys), and a bridge that waits for its router.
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

import numpy as np
import pytest
import ros2_reference as ref
from testkit import fleet_cmd, free_port, scaled, wait_for

from fleetlib import keys, msgs
from fleetlib.bus import NetConfig, open_session

pytestmark = pytest.mark.slow

FLEET = """
[sim]
seed = 3
duration_s = 900.0

[sensors.camera]
width = 64
height = 48

[[world.walls]]
from = [-4.0, -3.0]
to = [4.0, -3.0]

[[world.landmarks]]
id = 1
color = [1.0, 0.0, 0.0]
position = [3.0, 0.5]

[[robots]]
name = "turtlebot1"
pose = [-1.0, 0.0, 0.0]
behavior = "teleop"

[[robots]]
name = "turtlebot2"
pose = [1.0, 1.5, 1.5707963267948966]
behavior = "teleop"
"""
NAMES = ("turtlebot1", "turtlebot2")
ODOM_HASH = ref.PUBLISHED_RIHS01["nav_msgs/msg/Odometry"]
IMAGE_HASH = ref.PUBLISHED_RIHS01["sensor_msgs/msg/Image"]
TWIST_HASH = ref.PUBLISHED_RIHS01["geometry_msgs/msg/Twist"]


def zenoh_session(mode: str, listen=(), connect=()):
    """A test-side session: a router standing in for rmw_zenohd, or a ROS user's client."""
    import zenoh

    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    if listen:
        c.insert_json5("listen/endpoints", json.dumps(list(listen)))
    c.insert_json5("connect/endpoints", json.dumps(list(connect)))
    return zenoh.open(c)


class Proc:
    def __init__(self, name: str, tmp: Path, *args: str):
        self.log_path = tmp / f"{name}.log"
        self.log = open(self.log_path, "w")
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        self.proc = subprocess.Popen(fleet_cmd(*args), stdout=self.log, stderr=subprocess.STDOUT, env=env)

    def text(self) -> str:
        self.log.flush()
        return self.log_path.read_text(errors="replace")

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


class Collector:
    """Samples (payload, attachment) per key, from any session."""

    def __init__(self):
        self.lock = threading.Lock()
        self.samples: dict[str, list[tuple[bytes, bytes | None, int]]] = {}

    def __call__(self, sample) -> None:
        att = sample.attachment
        with self.lock:
            self.samples.setdefault(str(sample.key_expr), []).append(
                (sample.payload.to_bytes(), None if att is None else att.to_bytes(), time.time_ns()))

    def get(self, key: str) -> list:
        with self.lock:
            return list(self.samples.get(key, []))


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ros2live")
    fleet = tmp / "fleet.toml"
    fleet.write_text(FLEET)
    router_ep, sim_ep = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    router = zenoh_session("router", listen=[router_ep])
    sim = Proc("sim", tmp, "sim", str(fleet), "--listen", sim_ep)
    bridge = Proc("bridge", tmp, "ros2", str(fleet), "--connect", router_ep, "--fleet-connect", sim_ep)
    ros = zenoh_session("client", connect=[router_ep])            # the ROS user
    fleet_side = open_session(NetConfig(listen=("tcp/127.0.0.1:0",), connect=(sim_ep,)))
    truth: dict[str, list] = {n: [] for n in NAMES}
    fleet_col = Collector()

    def on_truth(sample):
        m = msgs.decode(sample.payload.to_bytes(), msgs.Truth)
        truth[keys.robot_of(str(sample.key_expr))].append((m.stamp, m.pose))

    subs = [fleet_side.declare_subscriber(keys.ALL_TRUTH, on_truth),
            fleet_side.declare_subscriber(keys.odom("turtlebot1"), fleet_col),
            fleet_side.declare_subscriber(keys.camera("turtlebot1"), fleet_col)]
    w = dict(tmp=tmp, fleet=fleet, router_ep=router_ep, sim_ep=sim_ep, router=router, sim=sim, bridge=bridge,
             ros=ros, fleet_side=fleet_side, truth=truth, fleet_col=fleet_col)
    try:
        wait_for(lambda: all(truth[n] for n in NAMES), what="the simulator's truth poses")
        yield w
    finally:
        for s in subs:
            s.undeclare()
        rc = bridge.stop(signal.SIGINT)
        sim.stop()
        for s in (fleet_side, ros, router):
            s.close()
        assert rc == 130, bridge.text()[-3000:]


def _tokens(session, prefix: str = "@ros2_lv/0/**") -> list[str]:
    return sorted(str(r.ok.key_expr) for r in session.liveliness().get(prefix, timeout=2.0) if r.ok is not None)


def test_liveliness_tokens_name_every_topic(world):
    want_mp = {f"/{n}/{t}" for n in NAMES for t in ("odom", "camera/image_raw", "camera/depth/image_raw", "pose",
                                                     "landmarks", "merged_landmarks", "ground_truth")} | {"/tf", "/clock"}
    want_ms = {f"/{n}/cmd_vel" for n in NAMES}

    def complete():
        toks = [ref.parse_token(t) for t in _tokens(world["ros"])]
        mp = {t["topic"] for t in toks if t["kind"] == "MP"}
        ms = {t["topic"] for t in toks if t["kind"] == "MS"}
        return toks if want_mp <= mp and want_ms <= ms and any(t["kind"] == "NN" for t in toks) else None

    toks = wait_for(complete, what="the bridge's liveliness tokens", timeout_s=90)
    nodes = [t for t in toks if t["kind"] == "NN"]
    assert len(nodes) == 1 and nodes[0]["node"] == "mrslam_bridge" and nodes[0]["namespace"] == "/"
    zid, nid = nodes[0]["zid"], nodes[0]["nid"]
    assert nodes[0]["eid"] == nid
    ends = [t for t in toks if t["kind"] != "NN"]
    assert all(t["zid"] == zid and t["nid"] == nid and t["node"] == "mrslam_bridge" for t in ends)
    assert len({t["eid"] for t in ends}) == len(ends) == len(want_mp) + 2
    by = {(t["kind"], t["topic"]): t for t in ends}
    assert (by[("MP", "/turtlebot1/odom")]["type"], by[("MP", "/turtlebot1/odom")]["hash"]) == (
        "nav_msgs::msg::dds_::Odometry_", ODOM_HASH)
    assert by[("MP", "/turtlebot2/camera/depth/image_raw")]["hash"] == IMAGE_HASH
    for n in NAMES:
        sub = by[("MS", f"/{n}/cmd_vel")]
        assert (sub["type"], sub["hash"], sub["qos"]) == ("geometry_msgs::msg::dds_::Twist_", TWIST_HASH, "::,10:,:,:,,")


def test_odometry_with_attachment_decodes(world):
    import xxhash

    key = f"0/turtlebot1/odom/nav_msgs::msg::dds_::Odometry_/{ODOM_HASH}"
    col = Collector()
    sub = world["ros"].declare_subscriber(key, col)
    try:
        wait_for(lambda: len(col.get(key)) >= 30, what=f"30 samples on {key}")
    finally:
        sub.undeclare()
    got = col.get(key)
    dec = ref.decoder("nav_msgs/Odometry")
    fleet = {}
    for payload, _, _ in world["fleet_col"].get(keys.odom("turtlebot1")):
        m = msgs.decode(payload, msgs.Odom)
        fleet[round(m.stamp * 1e9)] = m
    seqs, gids, matched = [], set(), 0
    for payload, att, t_rx in got:
        assert att is not None and len(att) == 33, att
        seq, ts = int.from_bytes(att[0:8], "little", signed=True), int.from_bytes(att[8:16], "little", signed=True)
        assert att[16] == 16
        gids.add(att[17:])
        seqs.append(seq)
        assert abs(ts - t_rx) < 5e9, "source timestamp is the publisher's wall clock in ns"
        assert payload[:4] == b"\x00\x01\x00\x00"
        d = dec(payload)
        assert (d.header.frame_id, d.child_frame_id) == ("turtlebot1/odom", "turtlebot1/base_link")
        m = fleet.get(d.header.stamp.sec * 1_000_000_000 + d.header.stamp.nanosec)
        if m is not None:
            matched += 1
            q = d.pose.pose.orientation
            assert (d.pose.pose.position.x, d.pose.pose.position.y) == (m.pose[0], m.pose[1])
            assert math.isclose(2 * math.atan2(q.z, q.w), m.pose[2], abs_tol=1e-12)
    assert matched >= 20, f"only {matched} of {len(got)} ROS odometry samples matched the fleet's by stamp"
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), "sequence numbers count up by one"
    assert len(gids) == 1
    mp = [t for t in _tokens(world["ros"]) if "/MP/" in t and ref.parse_token(t)["topic"] == "/turtlebot1/odom"]
    assert len(mp) == 1
    assert gids.pop() == xxhash.xxh3_128(mp[0].encode()).digest()[::-1], "GID = XXH3-128 of the token (rmw_zenoh)"


def test_camera_images(world):
    base = "0/turtlebot1/camera"
    rgb_key = f"{base}/image_raw/sensor_msgs::msg::dds_::Image_/{IMAGE_HASH}"
    depth_key = f"{base}/depth/image_raw/sensor_msgs::msg::dds_::Image_/{IMAGE_HASH}"
    col = Collector()
    subs = [world["ros"].declare_subscriber(k, col) for k in (rgb_key, depth_key)]
    try:
        wait_for(lambda: len(col.get(rgb_key)) >= 3 and len(col.get(depth_key)) >= 3, what="camera images on the ROS side")
    finally:
        for s in subs:
            s.undeclare()
    dec = ref.decoder("sensor_msgs/Image")
    cams = {}
    for payload, _, _ in world["fleet_col"].get(keys.camera("turtlebot1")):
        m = msgs.decode(payload, msgs.Camera)
        cams[round(m.stamp * 1e9)] = m
    matched = 0
    for (prgb, arg, _), (pd, ad, _) in zip(col.get(rgb_key), col.get(depth_key)):
        assert len(arg) == 33 and len(ad) == 33
        i, d = dec(prgb), dec(pd)
        assert (i.encoding, i.width, i.height, i.step) == ("rgb8", 64, 48, 64 * 3) and len(i.data) == 64 * 48 * 3
        assert (d.encoding, d.step, d.header.frame_id) == ("32FC1", 64 * 4, "turtlebot1/camera_optical")
        m = cams.get(d.header.stamp.sec * 1_000_000_000 + d.header.stamp.nanosec)
        if m is not None:
            matched += 1
            assert np.array_equal(np.frombuffer(bytes(d.data), "<f4"), np.frombuffer(m.depth, np.float32))
            assert bytes(i.data) == m.rgb
    assert matched >= 2


def _drive(world, key: str, vx: float, with_attachment: bool, until, what: str, timeout_s: float = 30.0):
    """Put Twists on ``key`` at 10 Hz until ``until()`` (or the timeout); then a stop."""
    import zenoh

    pub = world["ros"].declare_publisher(key)
    gid = bytes(range(100, 116))
    seq = 0
    try:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            seq += 1
            att = ref.attachment(seq, time.time_ns(), gid) if with_attachment else None
            pub.put(ref.twist_cdr(vx, 0.0), attachment=att)
            if until():
                return True
            time.sleep(0.1)
        raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
    finally:
        for _ in range(3):
            seq += 1
            pub.put(ref.twist_cdr(0.0, 0.0), attachment=ref.attachment(seq, time.time_ns(), gid) if with_attachment
                    else None)
        pub.undeclare()
        del zenoh


def test_twist_with_attachment_drives_the_robot(world):
    key = f"0/turtlebot1/cmd_vel/geometry_msgs::msg::dds_::Twist_/{TWIST_HASH}"
    truth = world["truth"]["turtlebot1"]
    x0, y0, _ = truth[-1][1]
    # without an attachment: dropped (as a ROS subscriber drops it), the robot stays
    _drive(world, key, 0.3, False, lambda: "no attachment" in world["bridge"].text(),
           "the bridge to report a Twist without attachment as dropped")
    stamp_after = truth[-1][0]
    wait_for(lambda: truth[-1][0] > stamp_after + 1.0, what="1 s more of simulated time")
    x1, y1, _ = truth[-1][1]
    assert math.hypot(x1 - x0, y1 - y0) < 0.005, (x0, y0, x1, y1)
    # with the attachment: it drives forward (heading 0: +x)
    _drive(world, key, 0.3, True, lambda: truth[-1][1][0] - x1 > 0.2, "turtlebot1's truth pose to move 0.2 m along x")
    x2, y2, th2 = truth[-1][1]
    assert abs(y2 - y1) < 0.03 and abs(th2) < 0.1
    other = world["truth"]["turtlebot2"]
    assert math.hypot(other[-1][1][0] - 1.0, other[-1][1][1] - 1.5) < 0.005, "only turtlebot1 moved"


def test_ros2dds_format(world):
    """zenoh-bridge-ros2dds's keys: the ROS name without the leading slash, CDR, no attachment."""
    br = Proc("bridge-dds", world["tmp"], "ros2", str(world["fleet"]), "--format", "ros2dds",
              "--connect", world["router_ep"], "--fleet-connect", world["sim_ep"])
    col = Collector()
    sub = world["ros"].declare_subscriber("turtlebot2/odom", col)
    try:
        wait_for(lambda: len(col.get("turtlebot2/odom")) >= 5, what="odometry on turtlebot2/odom", timeout_s=90)
        dec = ref.decoder("nav_msgs/Odometry")
        for payload, att, _ in col.get("turtlebot2/odom"):
            assert att is None
            d = dec(payload)
            assert d.header.frame_id == "turtlebot2/odom"
        toks = _tokens(world["ros"], "@/*/@ros2_lv/**")
        assert any(t.endswith(f"/@ros2_lv/MP/turtlebot2\u00a7odom/nav_msgs\u00a7msg\u00a7Odometry/"
                              f":1:0:0,10:typehash={ODOM_HASH};") for t in toks), toks
        truth = world["truth"]["turtlebot2"]
        y0 = truth[-1][1][1]
        # turtlebot2 faces +y; a Twist without attachment (the DDS bridge sends none) drives it
        _drive(world, "turtlebot2/cmd_vel", 0.3, False, lambda: truth[-1][1][1] - y0 > 0.2,
               "turtlebot2's truth pose to move 0.2 m along y")
    finally:
        sub.undeclare()
        rc = br.stop(signal.SIGTERM)
    assert rc == 143, br.text()[-3000:]


def test_waits_for_its_router(world):
    ep = f"tcp/127.0.0.1:{free_port()}"
    br = Proc("bridge-late", world["tmp"], "ros2", str(world["fleet"]), "--connect", ep,
              "--fleet-connect", world["sim_ep"], "--node-name", "late_bridge", "--domain", "5")
    router = client = None
    try:
        wait_for(lambda: "waiting for a Zenoh router" in br.text(), what="the bridge to say it waits for its router",
                 timeout_s=90)
        assert br.proc.poll() is None
        router = zenoh_session("router", listen=[ep])
        client = zenoh_session("client", connect=[ep])
        node = wait_for(lambda: [t for t in _tokens(client, "@ros2_lv/5/**") if "/NN/" in t],
                        what="the late bridge's node token on domain 5")
        assert ref.parse_token(node[0])["node"] == "late_bridge"
    finally:
        rc = br.stop(signal.SIGTERM)
        for s in (client, router):
            if s is not None:
                s.close()
    assert rc == 143, br.text()[-3000:]
