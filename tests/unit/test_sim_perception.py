"""The simulator's camera and the agents' detector agree on the conventions.

Renders every robot's frames in the five-robot world (real pybullet, in-process) while
the robots spin, runs robot_agent.detect on them, and compares each detection with the
range and bearing the ground truth says.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from testkit import ROOT

from fleetlib.config import load
from fleetlib.se2 import wrap_angle
from sim_server.sim import Simulator

detect = pytest.importorskip("robot_agent.detect")

FIVE = ROOT / "examples" / "five_turtlebots.toml"


@pytest.mark.skipif(not FIVE.exists(), reason="examples/five_turtlebots.toml not there")
def test_detections_on_sim_frames_match_the_truth():
    cfg = load(FIVE)
    sim = Simulator(cfg)
    cam = cfg.sensors.camera
    lm_pos = {lm.id: lm.position for lm in cfg.world.landmarks}
    dcfg = detect.DetectorConfig.from_camera(cam)
    targets = {r.name: detect.targets_from_fleet(cfg, r.name) for r in cfg.robots}
    seen_lm, seen_robot = set(), set()
    range_err, bearing_err = [], []
    try:
        for _ in range(int(6.0 / sim.dt_s)):                 # 6 s spinning in place: 60 frames per robot
            for name in sim.robots:
                sim.command(name, 0.0, 1.2)
            out = sim.step()
            for f in out.frames:
                pose = sim.truth(f.name)                    # the frame's instant (synchronous rendering)
                rgb = np.frombuffer(f.rgb, np.uint8).reshape(cam.height, cam.width, 3)
                depth = f.depth.reshape(cam.height, cam.width)
                fx, fy, cx, cy = sim.camera.fx, sim.camera.fy, sim.camera.cx, sim.camera.cy
                for d in detect.detect(rgb, depth, fx, fy, cx, cy, targets[f.name], dcfg):
                    if d.id is not None:
                        p = lm_pos[d.id]
                        seen_lm.add((f.name, d.id))
                    else:
                        p = sim.truth(d.robot)[:2]
                        seen_robot.add((f.name, d.robot))
                    dx, dy = p[0] - pose[0], p[1] - pose[1]
                    range_err.append(d.range_m - math.hypot(dx, dy))
                    bearing_err.append(wrap_angle(d.bearing_rad - (math.atan2(dy, dx) - pose[2])))
    finally:
        sim.close()
    assert len(seen_lm) >= 10 and len(seen_robot) >= 4
    assert np.max(np.abs(range_err)) < 0.06
    print(f"{len(range_err)} detections: range err max {np.max(np.abs(range_err)):.4f} m, "
          f"bearing err max {np.max(np.abs(bearing_err)):.4f} rad; {sorted(seen_lm)} {sorted(seen_robot)}")
    assert np.max(np.abs(bearing_err)) < 0.03
    assert abs(np.mean(bearing_err)) < 0.01
