"""A robot pushed sideways (the odometry does not see it) must not be locked out of its own
map by the gate: robot_agent.core.AgentCore re-localises after ``relocalise_after`` steps in
which every known landmark failed the gate (the crowd failure of issue 11)."""

import math

import numpy as np

from fleetlib import msgs
from robot_agent import models
from robot_agent.core import AgentCore
from robot_agent.seif import SEIFConfig

LANDMARKS = {1: np.array([3.0, 1.0]), 2: np.array([3.0, -1.0]), 3: np.array([2.0, 2.5])}
Q = np.diag([0.01 ** 2, 0.004 ** 2])


def _dets(pose):
    out = []
    for j, m in LANDMARKS.items():
        z, _, _ = models.observe(pose, m)
        out.append(msgs.Detection(range=float(z[0]), bearing=float(z[1]), id=j))
    return out


def _run(relocalise_after):
    cfg = SEIFConfig(motion_noise="odometry", motion_alphas=(0.05, 0.01, 0.02, 0.05), odom_rate_hz=50.0)
    core = AgentCore("r1", "world", np.zeros(3), Q, cfg, relocalise_after=relocalise_after)
    truth = np.zeros(3)
    t = 0.0
    for _ in range(20):            # at rest: the map is learnt
        t += 0.1
        core.on_detections(t, np.zeros(3), _dets(truth))
    truth = np.array([0.0, 0.3, 0.0])  # shoved 0.3 m sideways; odometry still reads (0, 0, 0)
    for _ in range(20):
        t += 0.1
        core.on_detections(t, np.zeros(3), _dets(truth))
    return core, truth


def test_lockout_without_relocalisation():
    core, truth = _run(0)
    assert core.stats.gated >= 3 * 19           # every measurement after the push rejected
    assert math.hypot(*(core.seif.pose[:2] - truth[:2])) > 0.25


def test_relocalised_after_the_push():
    core, truth = _run(3)
    assert core.stats.relocalised == 1
    assert core.stats.gated <= 3 * 3
    assert math.hypot(*(core.seif.pose[:2] - truth[:2])) < 0.02
    for j, m in LANDMARKS.items():              # the map was not dragged along
        assert math.hypot(*(core.seif.landmark_mean(j) - m)) < 0.02
