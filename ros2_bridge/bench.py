"""`fleet bench ros2 --json`: the bridge's conversion cost per sample (no network).

For each kind of fleet sample (odometry with its /tf, one RGB-D camera frame, a map of N
landmarks, a Twist in), the median time of msgpack decode + conversion + CDR encode (or
CDR decode + CmdVel for the Twist), in microseconds, over ``--repeat`` runs after a
warm-up; and the samples per second one core could convert at that cost. A 2-robot fleet
sends 100 odometry samples and 20 camera frames per second (50 Hz, 10 Hz).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from fleetlib import keys, msgs


def _median_us(fn, repeat: int) -> float:
    for _ in range(max(repeat // 10, 5)):
        fn()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e6


def run(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="fleet bench ros2")
    ap.add_argument("--repeat", type=int, default=500)
    ap.add_argument("--width", type=int, default=160)
    ap.add_argument("--height", type=int, default=120)
    ap.add_argument("--landmarks", type=int, default=50)
    args = ap.parse_args(argv or [])
    from . import convert, wire

    tr = convert.Translator({"tb1": [1.0, 2.0, 0.5]})
    rng = np.random.default_rng(1)
    w, h = args.width, args.height
    samples = {
        "odom_and_tf": (keys.odom("tb1"), msgs.encode(msgs.Odom(stamp=1.0, pose=[0.1, 0.2, 0.3], twist=[0.2, 0.1]))),
        "camera_rgbd": (keys.camera("tb1"), msgs.encode(msgs.Camera(
            stamp=1.0, width=w, height=h, rgb=rng.integers(0, 256, w * h * 3, dtype=np.uint8).tobytes(),
            depth=rng.uniform(0.5, 5, w * h).astype(np.float32).tobytes(), fx=100.0, fy=100.0, cx=w / 2, cy=h / 2))),
        "map": (keys.map_("tb1"), msgs.encode(msgs.Map(
            stamp=1.0, frame="tb1/start", pose=[0.0, 0.0, 0.0], pose_cov=np.eye(3).tolist(),
            landmarks=[msgs.LandmarkEstimate(id=i, mean=[float(i), 1.0], cov=[[0.04, 0.01], [0.01, 0.02]])
                       for i in range(args.landmarks)]))),
    }
    cases = {}
    for name, (key, data) in samples.items():
        def once(key=key, data=data):
            for o in tr.translate(key, data):
                wire.cdr_encode(o.msg, o.topic.msgtype)
        us = _median_us(once, args.repeat)
        out_bytes = sum(len(wire.cdr_encode(o.msg, o.topic.msgtype)) for o in tr.translate(key, data))
        cases[name] = {"us_per_sample": us, "samples_per_s_per_core": 1e6 / us, "in_bytes": len(data),
                       "out_bytes": out_bytes}
    twist = wire.cdr_encode(convert.twist_of_cmd(msgs.CmdVel(linear=0.2, angular=0.1)), wire.TWIST)
    att = wire.attachment(1, time.time_ns(), bytes(16))

    def twist_in():
        wire.parse_attachment(att)
        msgs.encode(convert.cmd_of_twist(wire.cdr_decode(twist, wire.TWIST), 1.0))

    us = _median_us(twist_in, args.repeat)
    cases["twist_in"] = {"us_per_sample": us, "samples_per_s_per_core": 1e6 / us, "in_bytes": len(twist),
                         "out_bytes": len(msgs.encode(msgs.CmdVel(linear=0.2, angular=0.1)))}
    return {"cases": cases, "setup": {"repeat": args.repeat, "camera": [w, h], "landmarks": args.landmarks}}
