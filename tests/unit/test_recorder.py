"""The run recorder without Zenoh: samples offered by hand, then the MCAP and the run-dir files."""

from __future__ import annotations

import json
import math

import msgspec
import numpy as np
from mcap.reader import make_reader

from fleet.recorder import RunRecorder, read_mcap
from fleet.rundir import read_tum, tum_line
from fleetlib import keys, msgs


def _camera(stamp: float, frame: int) -> bytes:
    w, h = 4, 3
    return msgs.encode(msgs.Camera(stamp=stamp, width=w, height=h, rgb=bytes(w * h * 3),
                                   depth=np.ones(w * h, np.float32).tobytes(), fx=1.0, fy=1.0, cx=2.0, cy=1.5,
                                   frame=frame))


def _map(stamp: float, n: int, frame: str = "a/start") -> msgs.Map:
    return msgs.Map(stamp=stamp, frame=frame, pose=[0.1 * n, 0.0, 0.0], pose_cov=np.eye(3).tolist(),
                    landmarks=[msgs.LandmarkEstimate(id=i + 1, mean=[float(i), 1.0], cov=[[0.01, 0], [0, 0.01]])
                               for i in range(n)])


def test_recording_and_run_dir_files(tmp_path):
    rec = RunRecorder(tmp_path, robots=["a"], start_poses={"a": [1.0, 2.0, 0.5]}, camera_hz=2.0)
    t = 1_000_000_000
    rec.offer_liveliness(keys.alive("a"), True, t)
    for k in range(20):                           # 10 Hz camera for 2 s: 2 Hz kept -> frames 0, 5, 10, 15
        s = 0.1 * k
        rec.offer(keys.odom("a"), msgs.encode(msgs.Odom(stamp=s, pose=[s, 0.0, 0.0], twist=[1.0, 0.0])), t + k)
        rec.offer(keys.camera("a"), _camera(s, k), t + k)
        rec.offer(keys.truth("a"), msgs.encode(msgs.Truth(stamp=s, pose=[1.0 + s, 2.0, 0.5])), t + k)
        rec.offer(keys.pose("a"), msgs.encode(msgs.PoseEstimate(stamp=s, frame="a/start", pose=[s, 0.0, 0.1 * k],
                                                                pose_cov=np.eye(3).tolist())), t + k)
        rec.offer(keys.SIM_CLOCK, msgs.encode(msgs.Clock(stamp=s, real_time_factor=1.0, step=k)), t + k)
    rec.offer(keys.map_("a"), msgs.encode(_map(0.5, 1)), t + 30)
    rec.offer(keys.map_("a"), msgs.encode(_map(0.9, 2)), t + 31)
    rec.offer(keys.merged("a"), msgs.encode(msgs.Merged(stamp=1.0, frame="a/start", pose=[0, 0, 0],
                                                        pose_cov=np.eye(3).tolist(), landmarks=[], merged_with=["b"],
                                                        T_self_peer={"b": [1.0, 0.0, 0.0]})), t + 32)
    rec.offer(keys.map_("a"), msgs.encode(_map(1.5, 3)), t + 33)
    rec.offer(keys.stats("a"), msgs.encode(msgs.AgentStats(stamp=1.5, robot="a", landmarks=3,
                                                           update_ms_per_measurement={"1": 0.5})), t + 34)
    rec.offer(keys.SIM_WORLD, msgs.encode(msgs.World(stamp=0.0, landmarks=[msgs.WorldLandmark(
        id=1, color=[1, 0, 0], position=[3.0, 4.0])], robots=[msgs.WorldRobot(name="a", pose=[1.0, 2.0, 0.5])])), t + 35)
    rec.offer("robot/a/odom", b"\xc1 not msgpack", t + 36)   # recorded as it came, never crashes the recorder
    rec.offer_liveliness(keys.alive("a"), False, t + 37)
    rec.close()

    d = tmp_path / "robots" / "a"
    assert json.loads((d / "start_pose.json").read_text()) == {"pose": [1.0, 2.0, 0.5]}
    assert json.loads((d / "map.json").read_text())["landmarks"][2]["id"] == 3
    assert len(json.loads((d / "map_before_merge.json").read_text())["landmarks"]) == 2
    assert json.loads((d / "merged.json").read_text())["merged_with"] == ["b"]
    assert json.loads((d / "stats.json").read_text())["landmarks"] == 3
    assert (d / "frame.txt").read_text().strip() == "a/start"
    assert json.loads((tmp_path / "truth" / "landmarks.json").read_text()) == [{"id": 1, "position": [3.0, 4.0]}]
    est = read_tum(d / "estimate.tum")
    assert est.shape == (20, 4)
    np.testing.assert_allclose(est[7], [0.7, 0.7, 0.0, 0.7], atol=1e-6)   # theta survives the quaternion
    assert read_tum(d / "truth.tum").shape == (20, 4)

    with open(tmp_path / "recording.mcap", "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        topics = {ch.topic: ch for ch in summary.channels.values()}
        assert {keys.odom("a"), keys.camera("a"), keys.map_("a"), keys.alive("a"), keys.SIM_CLOCK} <= set(topics)
        assert all(ch.message_encoding == "msgpack" for ch in topics.values())
        names = {s.name: s for s in summary.schemas.values()}
        assert names["Odom/1"].encoding == "jsonschema"
        assert json.loads(names["Odom/1"].data)                       # msgspec's JSON schema of the struct
    cams = [msgspec.msgpack.decode(data)["frame"] for _t, _s, _lt, data in read_mcap(tmp_path / "recording.mcap",
                                                                                      [keys.camera("a")])]
    assert cams == [0, 5, 10, 15]
    alive = [msgspec.msgpack.decode(data)["alive"] for *_x, data in read_mcap(tmp_path / "recording.mcap",
                                                                               [keys.alive("a")])]
    assert alive == [True, False]
    odom = list(read_mcap(tmp_path / "recording.mcap", [keys.odom("a")]))
    assert len(odom) == 21 and odom[-1][3].startswith(b"\xc1")


def test_camera_off_and_all(tmp_path):
    for hz, expect in ((0.0, 0), (None, 6)):
        rd = tmp_path / str(hz)
        rec = RunRecorder(rd, camera_hz=hz)
        for k in range(6):
            rec.offer(keys.camera("a"), _camera(0.1 * k, k))
        rec.close()
        assert len(list(read_mcap(rd / "recording.mcap", [keys.camera("a")]))) == expect


def test_tum_line_quaternion():
    line = tum_line(1.5, [1.0, -2.0, math.pi / 2])
    v = [float(x) for x in line.split()]
    assert v[:4] == [1.5, 1.0, -2.0, 0.0]
    np.testing.assert_allclose(v[4:], [0, 0, math.sin(math.pi / 4), math.cos(math.pi / 4)], atol=1e-9)
