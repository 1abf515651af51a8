"""The fast SEIF step: the default block step against the exact references, and the compiled
kernels (robot_agent.seif_kernels) against the numpy code they replace. Without numba the
kernels run as plain Python (slowly, same code), so their logic is tested either way."""

import math

import numpy as np
import pytest

from fleetlib.se2 import wrap_angle
from robot_agent.bench import _measurements, corridor
from robot_agent.eif import EIF
from robot_agent.ekf import EKF
import robot_agent.seif as seif_mod
from robot_agent import seif_kernels
from robot_agent.seif import SEIF, SEIFConfig, kernels_available
from robot_agent.simworld import LandmarkWorld, circle_controls, ring_world

ALPHAS = (0.01, 0.002, 0.005, 0.01)
FLOOR = (0.005, 0.005)
PATHS = ["numpy", "kernels"]


@pytest.fixture(autouse=True)
def kernels(monkeypatch):
    """The kernels module for the "kernels" path: compiled with numba, else interpreted."""
    if not kernels_available():
        monkeypatch.setattr(seif_mod, "_K", seif_kernels)


def _seif(path, **kw):
    f = SEIF(**kw)
    f._compiled = path == "kernels"
    return f


@pytest.mark.parametrize("path", PATHS)
@pytest.mark.parametrize("seed", [0, 1])
def test_block_step_without_sparsification_equals_eif_and_ekf(path, seed):
    """max_active=None: every landmark is active, so the block recovery is the exact mean and the
    default step must equal the dense EIF and the EKF to 1e-9 (heading wraps included)."""
    rng = np.random.default_rng(seed)
    world = LandmarkWorld(rng.uniform(-6, 6, (15, 2)), range_max_m=5.0, fov_rad=2.5,
                          range_sigma_m=0.1, bearing_sigma_rad=0.03, motion_alphas=ALPHAS, motion_floor=FLOOR)
    kw = dict(pose0=np.array([0.5, -0.3, 0.2]), pose_cov0=np.diag([1e-2, 1e-2, 1e-2]), Q=world.Q)
    seif = _seif(path, **kw, config=SEIFConfig(max_active=None, recovery="block", motion_alphas=ALPHAS,
                                               motion_floor=FLOOR))
    eif = EIF(**kw, motion_alphas=ALPHAS, motion_floor=FLOOR)
    ekf = EKF(**kw, motion_alphas=ALPHAS, motion_floor=FLOOR)
    x = kw["pose0"].copy()
    wraps, last = 0, x[2]
    for k in range(160):
        u = (0.4, 0.6 + 0.3 * math.sin(k / 7))
        x = world.move(x, u, 0.5, rng)
        wraps += abs(x[2] - last) > math.pi
        last = x[2]
        z = world.measure(x, rng)
        for f in (seif, eif, ekf):
            f.step(u, 0.5, z)
        if k % 20 == 19:
            assert seif.ids == eif.ids == ekf.ids
            for other in (eif, ekf):
                d = seif.mean() - other.mean()
                d[2] = wrap_angle(d[2])
                assert np.abs(d).max() < 1e-9
                C, Co = seif.covariance(), other.covariance()
                assert np.abs(C - Co).max() / np.abs(Co).max() < 1e-9
    assert wraps >= 2 and seif.n_landmarks >= 10


def _corridor_pair(n, steps):
    landmarks, R = corridor(n)
    rng = np.random.default_rng(3)
    # a moderate prior keeps the first steps well conditioned (a 1e-6 pose variance amplifies
    # rounding differences by ~1e6 there, in either code)
    fs = [_seif(p, pose0=(R, 0.0, math.pi / 2), pose_cov0=np.diag([1e-2, 1e-2, 1e-3]), config=SEIFConfig(max_active=8))
          for p in ("numpy", "kernels")]
    u = (1.0, 1.0 / R)
    for k in range(steps):
        a = (k + 1) / R
        pos = np.array([R * math.cos(a), R * math.sin(a), a + math.pi / 2])
        z = _measurements(pos, R, k + 1, landmarks, 4, rng, 0.05, 0.02)
        for f in fs:
            f.step(u, 1.0, z)
    return fs


def test_kernels_equal_the_numpy_step():
    """Same storage layout exactly (slots, links, pool indices, degrees, active set), same
    numbers to rounding, over a sparsified run that grows the pool and the adjacency table."""
    a, b = _corridor_pair(300, 150)
    assert a._npool == b._npool and a._D == b._D and a._act == b._act and a._rr == b._rr
    n = a._n
    assert n == b._n == 298 and a._D >= 16
    for name in ("_ids", "_deg", "_adj", "_adjb", "_seen"):
        assert np.array_equal(getattr(a, name)[:n], getattr(b, name)[:n]), name
    Oa, xa = a.information()
    Ob, xb = b.information()
    # rounding only: measured 4e-12 (Omega), 2e-10 m (mean) after 150 steps
    assert abs(Oa - Ob).max() < 4e-11 * abs(Oa).max()
    assert np.abs(xa - xb).max() < 4e-11 * np.abs(xa).max()
    assert np.abs(a.mean() - b.mean()).max() < 2e-9
    assert a.last_step_touched == b.last_step_touched


def test_kernel_step_refuses_a_landmark_on_the_robot_and_leaves_the_state_unchanged():
    rng = np.random.default_rng(2)
    world = ring_world(20, rng, radius_m=5.0, spread_m=1.0, range_max_m=4.0, motion_alphas=ALPHAS, motion_floor=FLOOR)
    x = np.array([5.0, 0.0, math.pi / 2])
    f = _seif("kernels", pose0=x, Q=world.Q, config=SEIFConfig(max_active=3, motion_alphas=ALPHAS,
                                                                 motion_floor=FLOOR))
    for _ in range(20):
        x = world.move(x, circle_controls(5.0, 0.4), 0.5, rng)
        f.step(circle_controls(5.0, 0.4), 0.5, world.measure(x, rng))
    before = f.state_dict()
    lid = f.ids[0]
    f._mu_m[0] = f._mu_x[:2]  # the landmark's estimate sits on the robot: bearing undefined
    before["_mu_m"] = f._mu_m[: f._n].copy()
    with pytest.raises(ValueError, match="coincides"):
        f.step((0.0, 0.0), 0.0, [(lid, 1.0, 0.1), (999, 2.0, 0.0)])
    after = f.state_dict()
    assert before.keys() == after.keys()
    for k in before:
        assert np.array_equal(before[k], after[k]), k
