"""SEIF core: exact references, hand-computed step, sparsification invariants, recovery,
constant-time and linear-memory operation counts, bad input."""

import dataclasses
import math

import numpy as np
import pytest

from fleetlib.se2 import compose, transform_points, wrap_angle
from robot_agent.bench import _measurements, corridor, held_bytes
from robot_agent.eif import EIF
from robot_agent.ekf import EKF
from robot_agent.seif import SEIF, SEIFConfig
from robot_agent.simworld import LandmarkWorld, circle_controls, ring_world

ALPHAS = (0.01, 0.002, 0.005, 0.01)
FLOOR = (0.005, 0.005)


def angle_diff(a, b):
    d = np.asarray(a) - np.asarray(b)
    d[2] = wrap_angle(d[2])
    return d


def drive(filters, world, x, steps, rng, u_fn, dt=0.5, max_count=None):
    for k in range(steps):
        u = u_fn(k)
        x = world.move(x, u, dt, rng)
        z = world.measure(x, rng, max_count=max_count)
        for f in filters:
            f.step(u, dt, z)
    return x


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_unsparsified_seif_equals_dense_eif_and_ekf(seed):
    """Without sparsification and with the exact mean: equal to 1e-9 along a nonlinear run
    with heading wraps (seif.md section 12, item 8; moderate priors)."""
    rng = np.random.default_rng(seed)
    world = LandmarkWorld(rng.uniform(-6, 6, (15, 2)), range_max_m=5.0, fov_rad=2.5,
                          range_sigma_m=0.1, bearing_sigma_rad=0.03, motion_alphas=ALPHAS, motion_floor=FLOOR)
    P0 = np.diag([1e-2, 1e-2, 1e-2])
    x0 = np.array([0.5, -0.3, 0.2])
    kw = dict(pose0=x0, pose_cov0=P0, Q=world.Q)
    seif = SEIF(**kw, config=SEIFConfig(max_active=None, recovery="exact", motion_alphas=ALPHAS, motion_floor=FLOOR))
    eif = EIF(**kw, motion_alphas=ALPHAS, motion_floor=FLOOR)
    ekf = EKF(**kw, motion_alphas=ALPHAS, motion_floor=FLOOR)
    wraps = 0
    last = x0[2]
    x = x0.copy()
    for k in range(200):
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
                assert np.abs(angle_diff(seif.mean(), other.mean())).max() < 1e-9
                C, Co = seif.covariance(), other.covariance()
                assert np.abs(C - Co).max() / np.abs(Co).max() < 1e-9
    assert wraps >= 2 and seif.n_landmarks >= 10


def test_hand_computed_one_step():
    """Motion then one measurement from a known pose, against values worked out by hand."""
    p, sr, sb = 0.01, 0.1, 0.05
    R = np.diag([0.02, 0.03, 0.04])
    f = SEIF(pose0=(0, 0, 0), pose_cov0=np.diag([p, p, p]), Q=np.diag([sr**2, sb**2]),
             config=SEIFConfig(max_active=None, recovery="exact"), R=R)
    # straight motion v = 1 m/s for 1 s: delta = (1, 0, 0), G_x = [[1,0,0],[0,1,1],[0,0,1]]
    f.motion_update((1.0, 0.0), 1.0)
    np.testing.assert_allclose(f.pose, [1.0, 0.0, 0.0], atol=1e-15)
    Sigma_bar = np.array([[p, 0, 0], [0, 2 * p, p], [0, p, p]]) + R   # G P0 G^T + R
    np.testing.assert_allclose(np.linalg.inv(f.information()[0].toarray()), Sigma_bar, atol=1e-12)
    # landmark straight ahead at 2 m: z = (2, 0) -> m = (3, 0); q = 4, sqrt(q) = 2
    # H_x = [[-1, 0, 0], [0, -1/2, -1]], H_m = [[1, 0], [0, 1/2]]
    f.measurement_update([(7, 2.0, 0.0)])
    f.recover()
    np.testing.assert_allclose(f.landmark_mean(7), [3.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(f.pose, [1.0, 0.0, 0.0], atol=1e-12)
    Hx = np.array([[-1.0, 0, 0], [0, -0.5, -1.0]])
    Hm_inv = np.diag([1.0, 2.0])
    # Sigma_mm = H_m^-1 (Q + H_x Sigma_bar H_x^T) H_m^-T, Sigma_xm = -Sigma_bar H_x^T H_m^-T
    S_mm = Hm_inv @ (np.diag([sr**2, sb**2]) + Hx @ Sigma_bar @ Hx.T) @ Hm_inv.T
    S_xm = -Sigma_bar @ Hx.T @ Hm_inv.T
    Sigma = f.covariance()
    np.testing.assert_allclose(Sigma[3:, 3:], S_mm, atol=1e-12)
    np.testing.assert_allclose(Sigma[:3, 3:], S_xm, atol=1e-12)
    np.testing.assert_allclose(Sigma[:3, :3], Sigma_bar, atol=1e-12)  # a new landmark tells nothing of x


def _sparse_run(max_active=3, steps=60, seed=5, recovery="exact"):
    rng = np.random.default_rng(seed)
    world = ring_world(25, rng, radius_m=5.0, spread_m=1.5, range_max_m=4.0, motion_alphas=ALPHAS, motion_floor=FLOOR)
    x = np.array([5.0, 0.0, math.pi / 2])
    f = SEIF(pose0=x, pose_cov0=np.diag([1e-4, 1e-4, 1e-5]), Q=world.Q,
             config=SEIFConfig(max_active=max_active, recovery=recovery, motion_alphas=ALPHAS, motion_floor=FLOOR))
    u = circle_controls(5.0, 0.4)
    return f, world, drive([f], world, x, steps, rng, lambda k: u), rng


def test_omega_stays_symmetric_positive_definite():
    f, *_ = _sparse_run(max_active=4, steps=120, recovery="block")
    Om = f.information()[0].toarray()
    assert np.array_equal(Om, Om.T)
    assert np.linalg.eigvalsh(Om).min() > 0
    assert len(f.active_ids) <= 4


def test_sparsification_removes_exactly_the_passive_robot_links():
    f, world, x, rng = _sparse_run(max_active=None, steps=40)
    # take one more measurement so that several landmarks are active, then sparsify to k = 2
    f.motion_update((0.4, 0.08), 0.5)
    f.measurement_update(world.measure(x, rng))
    f.recover()  # exact mean: sparsification must then keep it
    active_before = f.active_ids
    assert len(active_before) >= 4
    Om0, xi0 = f.information()
    Om0 = Om0.toarray()
    mu0 = f.exact_mean()
    f.config = dataclasses.replace(f.config, max_active=2)
    f.sparsify()
    Om1, xi1 = f.information()
    Om1 = Om1.toarray()
    kept = f.active_ids
    assert len(kept) == 2 and set(kept) < set(active_before)
    removed = [i for i in active_before if i not in kept]
    idx = {lid: 3 + 2 * k for k, lid in enumerate(f.ids)}
    for lid in removed:
        a = idx[lid]
        assert np.all(Om1[:3, a : a + 2] == 0.0) and np.all(Om1[a : a + 2, :3] == 0.0)
    for lid in kept:
        a = idx[lid]
        assert np.abs(Om1[:3, a : a + 2]).max() > 0
    # nothing changes outside {x, m+, m0}: bit for bit on the passive landmarks' rows
    touched = [0, 1, 2] + [idx[l] + d for l in active_before for d in (0, 1)]
    untouched = [i for i in range(len(Om0)) if i not in touched]
    assert np.array_equal(Om1[np.ix_(untouched, range(len(Om0)))], Om0[np.ix_(untouched, range(len(Om0)))])
    assert np.array_equal(xi1[untouched], xi0[untouched])
    # the mean is kept (mu was exact), Omega stays SPD
    np.testing.assert_allclose(np.linalg.solve(Om1, xi1), mu0, atol=1e-9)
    assert np.linalg.eigvalsh(Om1).min() > 0


def test_sparsification_with_no_passive_landmarks_keeps_block_marginals():
    f, world, x, rng = _sparse_run(max_active=None, steps=6)
    n_active = len(f.active_ids)
    assert n_active == f.n_landmarks and n_active >= 3  # m- is empty
    S0 = f.covariance()
    f.config = dataclasses.replace(f.config, max_active=n_active - 2)
    f.sparsify()
    S1 = f.covariance()
    np.testing.assert_allclose(S1[:3, :3], S0[:3, :3], atol=1e-10)
    for k in range(f.n_landmarks):
        a = 3 + 2 * k
        np.testing.assert_allclose(S1[a : a + 2, a : a + 2], S0[a : a + 2, a : a + 2], atol=1e-10)


def test_sparsification_with_passive_landmarks_is_overconfident_regression():
    """Conditioning on m- (the SEIF rule) can shrink the robot's marginal (Eustice et al. 2005)."""
    shrunk = 0
    for seed in range(6):
        f, world, x, rng = _sparse_run(max_active=None, steps=40, seed=seed)
        f.config = dataclasses.replace(f.config, max_active=4)
        f.sparsify()  # first create passive landmarks
        f.motion_update((0.4, 0.08), 0.5)
        f.measurement_update(world.measure(x, rng))
        f.recover()
        S0 = f.covariance()[:3, :3]
        f.config = dataclasses.replace(f.config, max_active=1)
        f.sparsify()
        S1 = f.covariance()[:3, :3]
        shrunk += np.linalg.eigvalsh(S1 - S0).min() < -1e-12
    assert shrunk >= 1


def test_max_active_respected_every_step_and_active_links_nonzero():
    rng = np.random.default_rng(11)
    world = ring_world(40, rng, radius_m=6.0, spread_m=2.0, range_max_m=4.0, motion_alphas=ALPHAS, motion_floor=FLOOR)
    x = np.array([6.0, 0.0, math.pi / 2])
    f = SEIF(pose0=x, Q=world.Q, config=SEIFConfig(max_active=5, motion_alphas=ALPHAS, motion_floor=FLOOR))
    u = circle_controls(6.0, 0.4)
    for k in range(150):
        x = world.move(x, u, 0.5, rng)
        f.step(u, 0.5, world.measure(x, rng))
        assert len(f.active_ids) <= 5
        for s, link in f._Oxm.items():
            assert np.abs(link).max() > 0


def test_amortized_recovery_converges_to_the_exact_mean():
    f, *_ = _sparse_run(max_active=4, steps=80, recovery="block")
    exact = f.exact_mean()
    f.config = dataclasses.replace(f.config, passive_per_step=f.n_landmarks)
    err0 = np.abs(f.mean() - exact).max()
    errs = []
    for _ in range(1000):  # block Gauss-Seidel: {x} + active, then all passive landmarks
        f.recover()
        errs.append(np.abs(f.mean() - exact).max())
    assert err0 > 1e-3  # it had something to converge from
    assert errs[-1] < 1e-6 and errs[-1] < 1e-4 * err0
    assert all(b <= a * (1 + 1e-9) + 1e-15 for a, b in zip(errs[::50], errs[50::50]))
    # one Gauss-Seidel sweep over the active set reduces the residual on the rows it touches
    f2, *_ = _sparse_run(max_active=4, steps=80, recovery="gauss_seidel")
    Om, xi = f2.information()
    rows = [0, 1, 2] + [3 + 2 * f2.ids.index(i) + d for i in f2.active_ids for d in (0, 1)]
    f2._set_mean(f2.mean() + 0.05)
    r0 = np.linalg.norm((Om @ f2.mean() - xi)[rows])
    f2.config = dataclasses.replace(f2.config, passive_per_step=0)
    f2.recover()
    assert np.linalg.norm((Om @ f2.mean() - xi)[rows]) < r0


def test_marginals_equal_dense_covariance_blocks():
    f, *_ = _sparse_run(max_active=4, steps=50, recovery="block")
    Sigma = f.covariance()
    Sxx, Sm = f.marginals()
    np.testing.assert_allclose(Sxx, Sigma[:3, :3], rtol=1e-8, atol=1e-12)
    for k, lid in enumerate(f.ids):
        a = 3 + 2 * k
        np.testing.assert_allclose(Sm[lid], Sigma[a : a + 2, a : a + 2], rtol=1e-8, atol=1e-12)


def _corridor_filter(n):
    landmarks, R = corridor(n)
    rng = np.random.default_rng(0)
    f = SEIF(pose0=(R, 0.0, math.pi / 2), config=SEIFConfig(max_active=8))
    u = (1.0, 1.0 / R)
    touched = []
    steps = int(n * 0.5)
    for k in range(steps):
        a = (k + 1) / R
        pos = np.array([R * math.cos(a), R * math.sin(a), a + math.pi / 2])
        f.step(u, 1.0, _measurements(pos, R, k + 1, landmarks, 4, rng, 0.05, 0.02))
        touched.append(f.last_step_touched)
    return f, touched


def test_step_cost_and_storage_do_not_grow_with_the_map():
    """Operation counts, not wall clock: the local block of a step and the links read
    around it are bounded by the active set and the degree, whatever N; storage is linear."""
    small, t_small = _corridor_filter(100)
    large, t_large = _corridor_filter(1000)
    assert max(v for v, _ in t_large) <= 3 + 2 * (8 + 4)
    assert max(v for v, _ in t_large) == max(v for v, _ in t_small)
    assert max(o for _, o in t_large[-100:]) <= max(o for _, o in t_small[-30:]) + 4
    per_lm_small = small.nnz_blocks() / small.n_landmarks
    per_lm_large = large.nnz_blocks() / large.n_landmarks
    assert abs(per_lm_large - per_lm_small) < 1.0
    # storage as the README reports it (robot_agent.bench.held_bytes: tracemalloc on a deep copy,
    # as `fleet bench seif`): under 1 KiB per landmark from 100 landmarks on, and linear. Measured
    # here: 100 landmarks 847 B each, 1000: 715 B each, 700 B per landmark added in between; the
    # fixed part (an empty filter) 5.4 KB.
    b_small, b_large = held_bytes(small), held_bytes(large)
    empty = held_bytes(SEIF(pose0=(10.0, 0.0, math.pi / 2), config=SEIFConfig(max_active=8)))
    print(b_small / small.n_landmarks, b_large / large.n_landmarks, (b_large - b_small) / 900, empty)
    assert b_small / small.n_landmarks < 1024 and b_large / large.n_landmarks < 1024
    assert 500 < (b_large - b_small) / (large.n_landmarks - small.n_landmarks) < 900
    assert 4_000 < empty < 12_000        # 9.4 KB since the step keeps its link arrays preallocated (16 landmarks)


def _snapshot(f):
    Om, xi = f.information()
    return Om.toarray().copy(), xi.copy(), f.mean().copy(), f.ids, f.active_ids, f.step_count


BAD_STEPS = [
    ((np.nan, 0.0), 0.5, []),
    ((0.1, np.inf), 0.5, []),
    ((0.1, 0.0, 0.3), 0.5, []),
    ("fast", 0.5, []),
    ((0.1, 0.0), -1.0, []),
    ((0.1, 0.0), np.nan, []),
    ((0.1, 0.0), 0.5, [(1, -2.0, 0.1)]),
    ((0.1, 0.0), 0.5, [(1, 0.0, 0.1)]),
    ((0.1, 0.0), 0.5, [(1, np.nan, 0.1)]),
    ((0.1, 0.0), 0.5, [(1, 2.0, np.inf)]),
    ((0.1, 0.0), 0.5, [("lm1", 2.0, 0.1)]),
    ((0.1, 0.0), 0.5, [(1.5, 2.0, 0.1)]),
    ((0.1, 0.0), 0.5, [(True, 2.0, 0.1)]),
    ((0.1, 0.0), 0.5, [(1, 2.0)]),
    ((0.1, 0.0), 0.5, [(99, 2.0, 0.1), (99, 2.1, 0.1)]),
    ((0.1, 0.0), 0.5, [(99, 2.0, 0.1), (5, -1.0, 0.1)]),  # a new landmark then a bad one
]


@pytest.mark.parametrize("u,dt,z", BAD_STEPS)
def test_bad_input_raises_value_error_and_leaves_state_unchanged(u, dt, z):
    f, *_ = _sparse_run(max_active=4, steps=20, recovery="block")
    before = _snapshot(f)
    with pytest.raises(ValueError):
        f.step(u, dt, z)
    after = _snapshot(f)
    for a, b in zip(before, after):
        if isinstance(a, np.ndarray):
            assert np.array_equal(a, b)
        else:
            assert a == b
    f.step((0.1, 0.0), 0.5, [])  # and it still works


@pytest.mark.parametrize("Q", [np.zeros((2, 2)), np.diag([1.0, -1.0]), np.ones((3, 3)), np.array([[1.0, 0.5], [0.4, 1.0]]), np.full((2, 2), np.nan)])
def test_singular_or_malformed_noise_is_refused(Q):
    with pytest.raises(ValueError):
        SEIF(Q=Q)


def test_bad_config_and_pose_are_refused():
    for kw in ({"max_active": 0}, {"recovery": "magic"}, {"sweeps": 0}, {"motion_alphas": (0.1, -1, 0, 0)}):
        with pytest.raises(ValueError):
            SEIFConfig(**kw)
    with pytest.raises(ValueError):
        SEIF(pose0=(0.0, np.nan, 0.0))
    with pytest.raises(ValueError):
        SEIF(pose0=(0.0, 0.0))


def test_known_and_unknown_initial_pose_differ_by_the_start_transform():
    """A filter started at the origin of its own start frame (unknown initial pose) and one
    started at the true world pose (known initial pose) give maps related by T_world_start."""
    rng = np.random.default_rng(4)
    world = LandmarkWorld(rng.uniform(-5, 5, (12, 2)), range_max_m=5.0, fov_rad=2.5, motion_alphas=ALPHAS, motion_floor=FLOOR)
    T_w_s = np.array([1.2, -0.7, 2.1])
    P0 = np.diag([1e-4, 1e-4, 1e-5])
    kw = dict(pose_cov0=P0, Q=world.Q, config=SEIFConfig(max_active=4, motion_alphas=ALPHAS, motion_floor=FLOOR))
    known = SEIF(pose0=T_w_s, **kw)
    start = SEIF(pose0=(0.0, 0.0, 0.0), **kw)
    drive([known, start], world, T_w_s.copy(), 120, rng, lambda k: (0.4, 0.35))
    assert known.ids == start.ids and len(known.ids) >= 8
    for lid in known.ids:
        np.testing.assert_allclose(transform_points(T_w_s, start.landmark_mean(lid)), known.landmark_mean(lid), atol=1e-6)
    np.testing.assert_allclose(angle_diff(compose(T_w_s, start.pose), known.pose), 0, atol=1e-6)


def test_state_dict_round_trip_is_exact_and_continues_identically():
    f, world, x, rng = _sparse_run(max_active=4, steps=60, recovery="block")
    g = SEIF.from_state_dict({k: v.copy() for k, v in f.state_dict().items()})
    for a, b in zip(_snapshot(f), _snapshot(g)):
        assert np.array_equal(a, b) if isinstance(a, np.ndarray) else a == b
    rng2 = np.random.default_rng(9)
    for k in range(30):
        x = world.move(x, (0.4, 0.08), 0.5, rng2)
        z = world.measure(x, rng2)
        f.step((0.4, 0.08), 0.5, z)
        g.step((0.4, 0.08), 0.5, z)
    for a, b in zip(_snapshot(f), _snapshot(g)):
        assert np.array_equal(a, b) if isinstance(a, np.ndarray) else a == b


@pytest.mark.parametrize("recovery", ["block", "gauss_seidel"])
def test_exact_every_solves_exactly_on_every_kth_step_only(recovery):
    """exact_every = 4: steps 4, 8 and 12 end with the exact mean Omega^-1 xi (sparsification keeps
    an exact mean exact, E4); the amortized steps in between do not."""
    rng = np.random.default_rng(31)
    world = LandmarkWorld(rng.uniform(-6, 6, (30, 2)), range_max_m=5.0, fov_rad=2.5,
                          range_sigma_m=0.1, bearing_sigma_rad=0.03, motion_alphas=ALPHAS, motion_floor=FLOOR)
    f = SEIF(pose0=np.zeros(3), Q=world.Q, config=SEIFConfig(max_active=2, recovery=recovery, exact_every=4,
                                                               passive_per_step=0, motion_alphas=ALPHAS,
                                                               motion_floor=FLOOR))
    x = np.zeros(3)
    errs = []
    for k in range(1, 13):
        u = (0.5, 0.4)
        x = world.move(x, u, 0.5, rng)
        f.step(u, 0.5, world.measure(x, rng))
        errs.append(float(np.abs(f.mean() - f.exact_mean()).max()))
    exact = [k for k, e in enumerate(errs, start=1) if e < 1e-10]
    assert [k for k in exact if k > 1] == [4, 8, 12], errs     # (step 1: nothing passive yet, exact anyway)


def test_odometry_motion_noise_uses_the_step_length_and_the_odometry_rate():
    cfg = SEIFConfig(motion_noise="odometry", odom_rate_hz=40.0, motion_alphas=ALPHAS, motion_floor=FLOOR)
    f = SEIF(config=cfg)
    from robot_agent import models
    V = models.motion(np.array([0.0, 0.0, 0.3]), (0.4, 0.2), 0.25)[2]
    np.testing.assert_array_equal(f._R(V, (0.4, 0.2), 0.25),
                                  models.motion_noise(V, (0.4, 0.2), ALPHAS, FLOOR, "odometry", 0.25, 40.0))


def test_a_changed_measurement_noise_is_used_whole_and_checked():
    """Setting ``Q`` between steps (a range-dependent Q, datasets/offline.py) updates the
    information and the information vector with the same Q^-1: the SEIF then matches the EIF
    given the same Q, to 1e-9 (a stale cached inverse in one of the two diverged the filter
    by metres on MR.CLAM)."""
    rng = np.random.default_rng(5)
    world = LandmarkWorld(rng.uniform(-6, 6, (12, 2)), range_max_m=5.0, fov_rad=2.5,
                          range_sigma_m=0.1, bearing_sigma_rad=0.03, motion_alphas=ALPHAS, motion_floor=FLOOR)
    kw = dict(pose0=(0.0, 0.0, 0.0), pose_cov0=np.diag([1e-2] * 3), Q=world.Q)
    seif = SEIF(**kw, config=SEIFConfig(max_active=None, recovery="exact", motion_alphas=ALPHAS, motion_floor=FLOOR))
    eif = EIF(**kw, motion_alphas=ALPHAS, motion_floor=FLOOR)
    x = np.zeros(3)
    for k in range(60):
        u = (0.4, 0.5)
        x = world.move(x, u, 0.5, rng)
        Q = np.diag([(0.05 + 0.02 * (k % 5)) ** 2, (0.01 + 0.004 * (k % 3)) ** 2])
        z = world.measure(x, rng)
        for f in (seif, eif):
            f.Q = Q
            f.step(u, 0.5, z)
    assert seif.n_landmarks >= 6
    assert np.abs(angle_diff(seif.mean(), eif.mean())).max() < 1e-9
    assert np.abs(seif.covariance() - eif.covariance()).max() < 1e-9
    assert np.array_equal(seif.Q, Q)
    with pytest.raises(ValueError):
        seif.Q = np.diag([1.0, -1.0])
    assert np.array_equal(seif.Q, Q)
