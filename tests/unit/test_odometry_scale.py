"""The odometry calibration ``slam.odometry_scale`` [forward, turn]: the agent scales every
step's odometry control by it (robot_agent.core.AgentCore), the batch reference scales its
odometry factors the same way (datasets.batch.odometry_edges), and the fleet file refuses
bad values with the field's path."""

import math

import numpy as np
import pytest

from datasets import batch as dbatch
from datasets.mrclam import increment_to_control
from fleetlib import config as fconfig
from fleetlib.errors import ConfigError
from fleetlib.se2 import between, compose
from robot_agent import models
from robot_agent.core import AgentCore
from robot_agent.seif import SEIFConfig

Q = np.diag([0.01 ** 2, 0.004 ** 2])


def _core(scale):
    cfg = SEIFConfig(motion_noise="odometry", motion_alphas=(0.05, 0.01, 0.02, 0.05), odom_rate_hz=50.0)
    return AgentCore("r1", "world", np.zeros(3), Q, cfg, odometry_scale=scale)


def _odometry(n=20, dt=0.1, u=(0.3, 0.4)):
    poses, p = [np.zeros(3)], np.zeros(3)
    for _ in range(n):
        p = compose(p, models.motion(np.zeros(3), u, dt)[0])
        poses.append(p.copy())
    return [k * dt for k in range(n + 1)], poses


@pytest.mark.parametrize("scale", [(1.0, 1.0), (0.97, 1.0), (0.9, 1.2)])
def test_the_agent_moves_by_the_scaled_odometry(scale):
    stamps, poses = _odometry()
    core = _core(scale)
    for t, p in zip(stamps, poses):
        core.motion_only(t, p)
    # the same arcs with the scaled command, composed
    want = np.zeros(3)
    for k in range(1, len(poses)):
        v, w = increment_to_control(between(poses[k - 1], poses[k]), 0.1)
        want = compose(want, models.motion(np.zeros(3), (v * scale[0], w * scale[1]), 0.1)[0])
    got = core.seif.pose
    assert np.abs(got[:2] - want[:2]).max() < 1e-9
    assert abs(math.remainder(got[2] - want[2], 2 * math.pi)) < 1e-9
    if scale[0] != 1.0:
        plain = _core((1.0, 1.0))
        for t, p in zip(stamps, poses):
            plain.motion_only(t, p)
        # forward only: the travelled distance scales, the heading does not
        if scale[1] == 1.0:
            assert np.hypot(*got[:2]) == pytest.approx(scale[0] * np.hypot(*plain.seif.pose[:2]), rel=1e-9)
            assert got[2] == pytest.approx(plain.seif.pose[2], abs=1e-12)


@pytest.mark.parametrize("bad", [(0.0, 1.0), (1.0, -1.0), (math.nan, 1.0), (1.0,)])
def test_the_agent_refuses_a_bad_scale(bad):
    with pytest.raises(ValueError):
        _core(bad)


def test_the_batch_scales_its_odometry_factors_like_the_agent():
    stamps, poses = _odometry(n=5, dt=0.5, u=(0.2, -0.3))
    track = dbatch.Track(name="r1", stamps=np.array(stamps), odom=np.array(poses), meas=[])
    noise = dict(range_sigma_m=0.1, bearing_sigma_rad=0.01, motion_cov=lambda u, dt: np.eye(3) * (1e-4 + abs(u[0])))
    plain = dbatch.odometry_edges(track, dbatch.Noise(**noise))
    scaled = dbatch.odometry_edges(track, dbatch.Noise(**noise, odometry_scale=(0.9, 1.1)))
    for (d0, R0), (d1, R1) in zip(plain, scaled):
        want = models.motion(np.zeros(3), (0.2 * 0.9, -0.3 * 1.1), 0.5)[0]
        assert np.abs(d0 - models.motion(np.zeros(3), (0.2, -0.3), 0.5)[0]).max() < 1e-12
        assert np.abs(d1 - want).max() < 1e-12
        # the covariance is the model's at the scaled control
        assert np.allclose(R1, np.eye(3) * (1e-4 + 0.18))


def test_the_fleet_file_refuses_a_bad_scale_with_its_path(tmp_path):
    p = tmp_path / "f.toml"
    p.write_text('[slam]\nodometry_scale = [0.97, 0.0]\n\n[[robots]]\nname = "r1"\npose = [0.0, 0.0, 0.0]\n')
    with pytest.raises(ConfigError) as e:
        fconfig.load(str(p))
    assert "slam.odometry_scale" in str(e.value)
    p.write_text('[slam]\nodometry_scale = [0.97, 1.0]\n\n[[robots]]\nname = "r1"\npose = [0.0, 0.0, 0.0]\n')
    assert fconfig.load(str(p)).slam.odometry_scale == [0.97, 1.0]
