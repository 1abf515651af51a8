"""The agent's odometry motion model: speed-independent densities and sideways slip
(robot_agent.models.motion_noise, kind "odometry"; robot_agent.core.seif_config)."""

import math

import numpy as np
import pytest

from fleetlib import config as fconfig
from fleetlib.errors import ConfigError
from robot_agent import models
from robot_agent.core import seif_config


def _R(theta, u, dt, floor, rate=50.0, alphas=(0.0, 0.0, 0.0, 0.0)):
    _, _, V = models.motion(np.array([0.0, 0.0, theta]), u, dt)
    return models.motion_noise(V, u, alphas, floor, "odometry", dt, rate)


@pytest.mark.parametrize("theta", [0.0, 0.7, -2.4])
def test_sideways_floor_adds_variance_across_the_heading_only(theta):
    dt, rate, lat = 0.1, 50.0, 0.02 * math.sqrt(50.0)   # density 0.02 m/sqrt(s)
    R0 = _R(theta, (0.3, 0.0), dt, (0.0, 0.0), rate)
    R1 = _R(theta, (0.3, 0.0), dt, (0.0, 0.0, lat), rate)
    n = np.array([-math.sin(theta), math.cos(theta), 0.0])
    f = np.array([math.cos(theta), math.sin(theta), 0.0])
    # variance across the heading: density^2 * dt; along it and in heading: unchanged
    assert n @ (R1 - R0) @ n == pytest.approx(0.02 ** 2 * dt, rel=1e-6)
    assert f @ (R1 - R0) @ f == pytest.approx(0.0, abs=1e-12)
    assert (R1 - R0)[2, 2] == pytest.approx(0.0, abs=1e-12)


def test_densities_are_step_rate_independent():
    """Ten steps of 0.01 s and one of 0.1 s: the same pose variance (to first order)."""
    floor = (0.01 * math.sqrt(100.0), 0.05 * math.sqrt(100.0), 0.005 * math.sqrt(100.0))
    one = _R(0.3, (0.2, 0.0), 0.1, floor, 100.0)
    ten = sum(_R(0.3, (0.2, 0.0), 0.01, floor, 100.0) for _ in range(10))
    assert np.diag(ten)[2] == pytest.approx(np.diag(one)[2], rel=1e-4)     # heading: 0.05^2 * 0.1
    assert np.diag(one)[2] == pytest.approx(0.05 ** 2 * 0.1, rel=1e-3)
    assert np.trace(ten[:2, :2]) == pytest.approx(np.trace(one[:2, :2]), rel=0.05)


ROBOT = '[[robots]]\nname = "r1"\npose = [0.0, 0.0, 0.0]\n'


def test_fleet_density_becomes_the_per_sample_floor():
    cfg = fconfig.loads('[slam]\nmotion_density = [0.01, 0.05, 0.002]\n[sensors.odometry]\nrate_hz = 100.0\n' + ROBOT,
                        "x.toml")
    c = seif_config(cfg)
    assert c.motion_floor == pytest.approx((0.1, 0.5, 0.02))
    default = seif_config(fconfig.loads(ROBOT, "y.toml"))
    assert default.motion_floor[2] == pytest.approx(0.005 * math.sqrt(50.0))


def test_bad_density_is_bad_input():
    with pytest.raises(ConfigError):
        fconfig.loads("[slam]\nmotion_density = [0.01, -0.05, 0.0]\n" + ROBOT, "z.toml")
