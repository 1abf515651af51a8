"""The simulator's camera and the agents' detector agree on the conventions.

1. The camera alone (sim_server.camera.RgbdCamera through pybullet): a ball's image is centred
   where ``sim_server.camera.project`` says (pixel centres at i + 0.5: the half-pixel
   correction of the projection matrix), and its Z-depth is the distance to its front surface.
2. Camera and detector together: every robot's frames in the five-robot world (real pybullet,
   in-process) while the robots spin, robot_agent.detect on them, each detection against the
   range and bearing the ground truth says. Deterministic (seeded depth noise, synchronous
   rendering), so the bounds sit close to the measured errors.
"""

from __future__ import annotations

import math

import numpy as np
import pybullet as p
from testkit import ROOT

from fleetlib.config import CameraCfg, load
from fleetlib.se2 import wrap_angle
from robot_agent import detect
from sim_server import camera as simcam
from sim_server.sim import Simulator

FIVE = ROOT / "examples" / "five_turtlebots.toml"

# (forward, left, up) of a 0.1 m ball in the robot frame; up is the ball centre's height
BALLS = [(1.5, 0.0, 0.3), (2.0, 0.0, 0.3), (2.0, 0.4, 0.3), (2.0, -0.5, 0.45), (3.0, 0.8, 0.15),
         (1.2, -0.3, 0.2), (2.5, 0.013, 0.31)]


def test_a_ball_is_imaged_where_the_camera_model_projects_it():
    """Measured: mean offset (+0.01, +0.03) px, worst 0.21 px (a large ball near the edge,
    shading); without the half-pixel correction (+0.52, -0.49) px. Depth at the centre pixel:
    the front surface + 5-6 mm (pybullet's sphere tessellation lies inside the sphere)."""
    cam = CameraCfg()
    c = p.connect(p.DIRECT)
    try:
        vis = p.createVisualShape(p.GEOM_SPHERE, radius=0.1, rgbaColor=[1, 0, 0, 1], physicsClientId=c)
        ball = p.createMultiBody(0, -1, vis, [2, 0, 0.3], physicsClientId=c)
        camera = simcam.RgbdCamera(p, c, cam)
        assert (camera.fx, camera.fy, camera.cx, camera.cy) == simcam.intrinsics(cam) == (camera.fx, camera.fx, 80.0, 60.0)
        offsets, depth_err = [], []
        for x, y, z in BALLS:
            p.resetBasePositionAndOrientation(ball, [x, y, z], [0, 0, 0, 1], physicsClientId=c)
            rgb, depth = camera.render_clean(0.0, 0.0, 0.0)      # the robot at the origin, heading +x
            rgb = np.frombuffer(rgb, np.uint8).reshape(cam.height, cam.width, 3).astype(int)
            rows, cols = np.nonzero((rgb[..., 0] > 60) & (rgb[..., 1] < 40) & (rgb[..., 2] < 40))
            assert rows.size > 50, (x, y, z)
            pu, pv = simcam.project(cam, x, y, z - cam.mount_height_m)
            offsets.append((cols.mean() + 0.5 - pu, rows.mean() + 0.5 - pv))
            depth_err.append(float(depth[int(pv), int(pu)]) - (x - 0.1))
    finally:
        p.disconnect(c)
    off = np.asarray(offsets)
    assert np.all(np.abs(off.mean(axis=0)) < 0.1), off
    assert np.abs(off).max() < 0.3, off
    assert all(0.0 < e < 0.009 for e in depth_err), depth_err


def _errors_on_sim_frames():
    cfg = load(FIVE)
    sim = Simulator(cfg)
    cam = cfg.sensors.camera
    lm_pos = {lm.id: lm.position for lm in cfg.world.landmarks}
    dcfg = detect.DetectorConfig.from_camera(cam)
    targets = {r.name: detect.targets_from_fleet(cfg, r.name) for r in cfg.robots}
    seen = {"landmark": set(), "robot": set()}
    errors = {"landmark": [], "robot": []}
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
                    kind = "landmark" if d.id is not None else "robot"
                    q = lm_pos[d.id] if d.id is not None else sim.truth(d.robot)[:2]
                    seen[kind].add((f.name, d.id if d.id is not None else d.robot))
                    dx, dy = q[0] - pose[0], q[1] - pose[1]
                    errors[kind].append((d.range_m - math.hypot(dx, dy),
                                         wrap_angle(d.bearing_rad - (math.atan2(dy, dx) - pose[2]))))
    finally:
        sim.close()
    return seen, {k: np.asarray(v) for k, v in errors.items()}


def test_detections_on_sim_frames_match_the_truth():
    """Measured (examples/five_turtlebots.toml, seed 7, 60 frames per robot):
    landmarks (214): range bias +0.0042 m, sigma 0.0042 m, max 0.0175 m; bearing bias +0.00013 rad,
    sigma 0.00068 rad, max 0.0030 rad. Robot bands (134): range bias -0.0031 m, sigma 0.0032 m,
    max 0.0176 m; bearing bias -0.00000 rad, sigma 0.0013 rad, max 0.0048 rad.
    Without the camera's half-pixel correction the bearing bias is -0.0031 rad (both kinds).
    Bounds: a margin of ~1.4 on the maxima and sigmas, the biases within 0.001 rad / 0.007 m."""
    seen, e = _errors_on_sim_frames()
    print({k: (len(v), np.round(v.mean(axis=0), 5), np.round(v.std(axis=0), 5), np.round(np.abs(v).max(axis=0), 5))
           for k, v in e.items()})
    assert len(seen["landmark"]) >= 10 and len(seen["robot"]) >= 4
    assert len(e["landmark"]) >= 180 and len(e["robot"]) >= 110
    both = np.vstack([e["landmark"], e["robot"]])
    assert np.abs(both[:, 0]).max() < 0.025
    assert np.abs(both[:, 1]).max() < 0.0068
    for kind, v, sr, sb in (("landmark", e["landmark"], 0.006, 0.001), ("robot", e["robot"], 0.0045, 0.0019)):
        assert abs(v[:, 0].mean()) < 0.007, kind
        assert abs(v[:, 1].mean()) < 0.001, kind            # a half-pixel error is -0.0032 rad
        assert v[:, 0].std() < sr and v[:, 1].std() < sb, kind
