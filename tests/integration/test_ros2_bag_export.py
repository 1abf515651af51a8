"""`fleet up --ros2` for a short run of the default world (real simulator, agents, bridge),
watched live from the ROS side (a test-owned Zenoh router standing in for rmw_zenohd),
then `fleet export ros2bag` of its run directory: the bag reads back with
``rosbags.rosbag2.Reader`` with every topic and message count the recording implies,
and every message decodes with rosbags and with mcap-ros2-support (from the bag's own
``ros2msg`` schemas)."""

from __future__ import annotations

import json
import math
import os
import subprocess
import threading
from collections import Counter
from pathlib import Path

import pytest
import ros2_reference as ref
from testkit import ROOT, fleet_cmd, free_port, scaled

from fleetlib import msgs

pytestmark = pytest.mark.slow

NAMES = ("turtlebot1", "turtlebot2")
DURATION_S = 12.0


def zenoh_session(mode: str, listen=(), connect=()):
    import zenoh

    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    if listen:
        c.insert_json5("listen/endpoints", json.dumps(list(listen)))
    c.insert_json5("connect/endpoints", json.dumps(list(connect)))
    return zenoh.open(c)


def fleet(*args: str, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(fleet_cmd(*args), capture_output=True, text=True,
                          env={**os.environ, "PYTHONUNBUFFERED": "1"}, timeout=scaled(400), **kw)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ros2bag")
    f = tmp / "fleet.toml"
    f.write_text((ROOT / "fleet.toml").read_text())
    router_ep = f"tcp/127.0.0.1:{free_port()}"
    router = zenoh_session("router", listen=[router_ep])
    ros = zenoh_session("client", connect=[router_ep])
    seen: Counter = Counter()
    lock = threading.Lock()

    def on(sample):
        k = str(sample.key_expr)
        with lock:
            seen["/" + "/".join(k.split("/")[1:-2])] += 1
            if sample.attachment is None or len(sample.attachment.to_bytes()) != 33:
                seen["bad attachment"] += 1

    sub = ros.declare_subscriber("0/**", on)
    try:
        p = fleet("up", str(f), "--duration", str(DURATION_S), "--run-dir", str(tmp / "run"), "--no-progress",
                  "--no-report", "--listen", f"tcp/127.0.0.1:{free_port()}", "--ros2", f"--ros2-arg=--connect={router_ep}")
    finally:
        sub.undeclare()
        ros.close()
        router.close()
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-4000:]
    return {"tmp": tmp, "run": tmp / "run", "fleet": f, "seen": dict(seen)}


def recorded_counts(run_dir: Path) -> Counter:
    from mcap.reader import make_reader

    c: Counter = Counter()
    with open(run_dir / "recording.mcap", "rb") as fh:
        for _, channel, _ in make_reader(fh).iter_messages():
            c[channel.topic] += 1
    return c


def expected_topics(rec: Counter) -> dict[str, int]:
    """The bag's topics and counts as the recording implies them (docs/ros2.md)."""
    want = {"/clock": rec["sim/clock"], "/tf": sum(rec[f"robot/{n}/odom"] for n in NAMES)}
    for n in NAMES:
        want |= {f"/{n}/odom": rec[f"robot/{n}/odom"], f"/{n}/camera/image_raw": rec[f"robot/{n}/camera"],
                 f"/{n}/camera/depth/image_raw": rec[f"robot/{n}/camera"], f"/{n}/pose": rec[f"robot/{n}/pose"],
                 f"/{n}/landmarks": rec[f"robot/{n}/map"], f"/{n}/merged_landmarks": rec[f"robot/{n}/merged"],
                 f"/{n}/ground_truth": rec[f"sim/truth/{n}"], f"/{n}/cmd_vel": rec[f"robot/{n}/cmd_vel"]}
    return {t: c for t, c in want.items() if c}


def test_fleet_up_ros2_is_seen_live(run):
    seen = run["seen"]
    assert "bad attachment" not in seen
    for n in NAMES:
        for t in ("odom", "camera/image_raw", "camera/depth/image_raw", "pose", "landmarks", "ground_truth"):
            assert seen.get(f"/{n}/{t}", 0) > 0, (n, t, seen)
    assert seen.get("/tf", 0) > 0 and seen.get("/clock", 0) > 0
    meta = json.loads((run["run"] / "run.json").read_text())
    br = meta["processes"]["ros2"]
    assert br["restarts"] == 0 and br["exits"][-1]["stopped"], br
    assert br["exits"][-1]["returncode"] == 130                      # stopped with SIGINT, as the agents
    assert "bridging turtlebot1, turtlebot2" in (run["run"] / "logs" / "ros2.log").read_text()


def test_export_reads_back_with_every_topic_and_count(run):
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    out = run["tmp"] / "bag"
    p = fleet("export", "ros2bag", str(run["run"]), "-o", str(out), "--json")
    assert p.returncode == 0, p.stderr[-3000:]
    summary = json.loads(p.stdout)
    assert summary["skipped"] == {}
    rec = recorded_counts(run["run"])
    want = expected_topics(rec)
    assert want["/turtlebot1/odom"] > 300 and want["/turtlebot1/camera/image_raw"] > 5
    ts = get_typestore(Stores.ROS2_JAZZY)
    with Reader(out) as reader:
        got = {c.topic: c.msgcount for c in reader.connections}
        assert got == want
        for c in reader.connections:
            assert c.ext.serialization_format == "cdr"
            assert c.digest == ts.hash_rihs01(c.msgtype) == ref.PUBLISHED_RIHS01.get(c.msgtype, c.digest)
        first = {}
        n = 0
        for conn, t_ns, raw in reader.messages():
            m = ts.deserialize_cdr(raw, conn.msgtype)
            n += 1
            first.setdefault(conn.topic, (t_ns, m))
        assert n == sum(want.values()) == summary["messages"]
    meta = (out / "metadata.yaml").read_text()
    assert "storage_identifier: mcap" in meta and "version: 9" in meta
    # the first odometry: the first recorded Odom, at its reception time
    from fleet.recorder import read_mcap

    key, _, log_ns, data = next(r for r in read_mcap(run["run"] / "recording.mcap") if r[0] == "robot/turtlebot1/odom")
    o = msgs.decode(data, msgs.Odom)
    t_ns, m = first["/turtlebot1/odom"]
    assert t_ns == log_ns
    assert (m.pose.pose.position.x, m.pose.pose.position.y) == (o.pose[0], o.pose[1])
    assert m.header.stamp.sec * 10**9 + m.header.stamp.nanosec == round(o.stamp * 1e9)
    # map -> <name>/odom is the robot's start pose in the fleet file
    _, tf = first["/tf"]
    start = {tr.child_frame_id: tr.transform for tr in tf.transforms if tr.header.frame_id == "map"}
    from fleetlib.config import load

    starts = {r.name: r.pose for r in load(run["fleet"]).robots}
    ((child, tr),) = start.items()
    name = child.split("/")[0]
    assert (tr.translation.x, tr.translation.y) == (starts[name][0], starts[name][1])
    assert math.isclose(2 * math.atan2(tr.rotation.z, tr.rotation.w), starts[name][2], abs_tol=1e-12)

    # mcap-ros2-support decodes every message from the bag's own ros2msg schemas
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    (mcap_file,) = out.glob("*.mcap")
    c: Counter = Counter()
    with open(mcap_file, "rb") as fh:
        r = make_reader(fh, decoder_factories=[DecoderFactory()])
        for schema, channel, _, decoded in r.iter_decoded_messages():
            assert schema.encoding == "ros2msg" and channel.message_encoding == "cdr"
            c[channel.topic] += 1
    assert dict(c) == want

    assert fleet("export", "ros2bag", str(run["run"]), "-o", str(out)).returncode == 2       # exists
    assert fleet("export", "ros2bag", str(run["run"]), "-o", str(out), "--force").returncode == 0
