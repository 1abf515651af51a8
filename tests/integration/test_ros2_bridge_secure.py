"""`fleet up --ros2` in a secure fleet (mutual TLS, access control): the bridge reads the
fleet as the ``observer`` and puts cmd_vel as the ``operator``. A ROS-side client (a Zenoh
router opened by the test stands in for rmw_zenohd) receives odometry and drives a teleop
robot with Twists carrying the rmw_zenoh attachment; the run's recorded truth shows it
moved. The ROS side itself is plain TCP, outside the fleet's security."""

from __future__ import annotations

import collections
import json
import os
import subprocess
import threading
import time

import pytest
import ros2_reference as ref
from testkit import fleet_cmd, free_port, scaled

pytestmark = pytest.mark.slow

FLEET = """
[sim]
seed = 5
duration_s = 6.0

[sensors.camera]
enabled = false

[[world.walls]]
from = [-4.0, -3.0]
to = [4.0, -3.0]

[[world.landmarks]]
id = 1
color = [1.0, 0.0, 0.0]
position = [3.0, 1.5]

[[robots]]
name = "turtlebot1"
pose = [-1.0, 0.0, 0.0]
behavior = "teleop"

[security]
mode = "mtls"
dir = "secrets"
"""
TWIST_KEY = f"0/turtlebot1/cmd_vel/geometry_msgs::msg::dds_::Twist_/{ref.PUBLISHED_RIHS01['geometry_msgs/msg/Twist']}"


def _session(mode: str, listen=(), connect=()):
    import zenoh

    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    if listen:
        c.insert_json5("listen/endpoints", json.dumps(list(listen)))
    c.insert_json5("connect/endpoints", json.dumps(list(connect)))
    return zenoh.open(c)


def test_secure_fleet_is_read_as_observer_and_driven_as_operator(tmp_path):
    f = tmp_path / "fleet.toml"
    f.write_text(FLEET)
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    init = subprocess.run(fleet_cmd("secure", "init", str(f)), capture_output=True, text=True, env=env, timeout=scaled(120))
    assert init.returncode == 0, init.stderr
    router_ep = f"tcp/127.0.0.1:{free_port()}"
    router = _session("router", listen=[router_ep])
    ros = _session("client", connect=[router_ep])
    seen: collections.Counter = collections.Counter()
    sub = ros.declare_subscriber("0/turtlebot1/odom/**", lambda s: seen.update(["odom"]))
    pub = ros.declare_publisher(TWIST_KEY)
    stop = threading.Event()

    def drive():
        seq = 0
        while not stop.is_set():
            seq += 1
            pub.put(ref.twist_cdr(0.3, 0.0), attachment=ref.attachment(seq, time.time_ns(), bytes(range(16))))
            stop.wait(0.1)

    th = threading.Thread(target=drive, daemon=True)
    th.start()
    try:
        p = subprocess.run(fleet_cmd("up", str(f), "--run-dir", str(tmp_path / "run"), "--no-progress", "--no-report",
                                     "--listen", f"tcp/127.0.0.1:{free_port()}", "--ros2",
                                     f"--ros2-arg=--connect={router_ep}"),
                           capture_output=True, text=True, env=env, timeout=scaled(300))
    finally:
        stop.set()
        th.join(timeout=5)
        sub.undeclare()
        pub.undeclare()
        ros.close()
        router.close()
    log = (tmp_path / "run" / "logs" / "ros2.log").read_text()
    assert p.returncode == 0, p.stderr[-3000:] + log[-3000:]
    assert "fleet at tls/127.0.0.1:" in log
    assert seen["odom"] > 100, seen
    rows = [line.split() for line in (tmp_path / "run" / "robots" / "turtlebot1" / "truth.tum").read_text().splitlines()]
    x0, x1 = float(rows[0][1]), float(rows[-1][1])
    assert x1 - x0 > 0.5, (x0, x1, log[-2000:])
    # the bridge's status at shutdown: Twists forwarded, nothing dropped
    status = log[log.rindex("stopping; status "):]
    assert "'dropped': {}" in status and "'cmd_vel': 0," not in status, status
