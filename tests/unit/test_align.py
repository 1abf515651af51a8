"""Frame alignment: closed form, refinement, sightings, observability and outlier gating."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import chi2 as chi2_dist
from testkit import num_jac

from fleetlib.errors import GeometryError
from fleetlib.se2 import compose, rot, transform_points, wrap_angle
from merger import align as A


def pairs_from(p_peer, T, cov_self=None, cov_peer=None, ids=None):
    q = transform_points(T, p_peer)
    out = []
    for k in range(len(p_peer)):
        Cs = np.eye(2) * 1e-4 if cov_self is None else cov_self[k]
        Cp = np.eye(2) * 1e-4 if cov_peer is None else cov_peer[k]
        out.append(A.LandmarkPair(id=k if ids is None else ids[k], mean_self=q[k], cov_self=Cs,
                                  mean_peer=np.asarray(p_peer[k], float), cov_peer=Cp))
    return out


def assert_T_close(T_est, T_true, atol):
    assert abs(T_est[0] - T_true[0]) < atol and abs(T_est[1] - T_true[1]) < atol
    assert abs(wrap_angle(T_est[2] - T_true[2])) < atol


# ---------------------------------------------------------------- Jacobians (central differences)

def test_range_bearing_jacobians():
    rng = np.random.default_rng(0)
    for _ in range(20):
        obs = np.array([*rng.uniform(-5, 5, 2), rng.uniform(-3, 3)])
        tgt = rng.uniform(-5, 5, 2)
        _, H_obs, H_tgt = A.range_bearing(obs, tgt)
        np.testing.assert_allclose(H_obs, num_jac(lambda o: A.range_bearing(o, tgt)[0], obs), atol=1e-7)
        np.testing.assert_allclose(H_tgt, num_jac(lambda g: A.range_bearing(obs, g)[0], tgt), atol=1e-7)


def _sighting(observer, observed, x_obs, x_tgt_in_obs_frame_pos, x_obs_own, x_tgt_own, sigma=1e-3):
    z, _, _ = A.range_bearing(x_obs, x_tgt_in_obs_frame_pos)
    return A.Sighting(observer=observer, observed=observed, range_m=z[0], bearing_rad=z[1],
                      Q=np.diag([sigma ** 2, sigma ** 2]), observer_pose=x_obs_own, observer_cov=np.eye(3) * 1e-6,
                      observed_pose=x_tgt_own, observed_cov=np.eye(3) * 1e-6)


def scene(rng):
    """True T_self_peer, self pose in self frame, peer pose in peer frame."""
    T = np.array([*rng.uniform(-6, 6, 2), rng.uniform(-math.pi, math.pi)])
    x_k = np.array([*rng.uniform(-3, 3, 2), rng.uniform(-math.pi, math.pi)])
    x_j = np.array([*rng.uniform(-3, 3, 2), rng.uniform(-math.pi, math.pi)])
    return T, x_k, x_j


def self_saw_peer(T, x_k, x_j, **kw):
    x_j_in_k = compose(T, x_j)
    return _sighting("self", "peer", x_k, x_j_in_k[:2], x_k, x_j, **kw)


def peer_saw_self(T, x_k, x_j, **kw):
    from fleetlib.se2 import inverse
    x_k_in_j = compose(inverse(T), x_k)
    return _sighting("peer", "self", x_j, x_k_in_j[:2], x_j, x_k, **kw)


@pytest.mark.parametrize("maker", [self_saw_peer, peer_saw_self])
def test_residual_jacobians(maker):
    rng = np.random.default_rng(1)
    for _ in range(10):
        T, x_k, x_j = scene(rng)
        c = A._constraints([], [maker(T, x_k, x_j)], "self", "peer")[0]
        T0 = T + rng.normal(0, 0.1, 3)
        _, _, J = c.residual(T0)
        np.testing.assert_allclose(J, num_jac(lambda t: c.residual(t)[0], T0), atol=1e-6)
        pair = A.LandmarkPair(0, rng.normal(size=2), np.eye(2), rng.normal(size=2), np.eye(2))
        cl = A._constraints([pair], [], "self", "peer")[0]
        _, _, J = cl.residual(T0)
        np.testing.assert_allclose(J, num_jac(lambda t: cl.residual(t)[0], T0), atol=1e-7)


# ---------------------------------------------------------------- landmarks only

@settings(max_examples=60, deadline=None, derandomize=True)
@given(alpha=st.one_of(st.floats(-math.pi, math.pi), st.sampled_from([math.pi, -math.pi, 0.0])),
       tx=st.floats(-50, 50), ty=st.floats(-50, 50), n=st.integers(2, 8), seed=st.integers(0, 2 ** 31))
def test_recovers_random_transform_noise_free(alpha, tx, ty, n, seed):
    rng = np.random.default_rng(seed)
    T = np.array([tx, ty, alpha])
    p = rng.uniform(-10, 10, (n, 2))
    p[1] = p[0] + rng.uniform(1.0, 3.0) * np.array([1.0, 0.0])  # a baseline of at least 1 m
    al = A.align(pairs_from(p, T))
    assert al is not None
    assert_T_close(al.T_self_peer, T, 1e-9)
    assert -math.pi <= al.T_self_peer[2] < math.pi
    assert al.outliers == () and al.n_constraints == n


def test_closed_form_is_never_a_reflection():
    rng = np.random.default_rng(2)
    p = rng.uniform(-10, 10, (6, 2))
    q_reflected = p * np.array([1.0, -1.0])  # a mirror image: no rotation maps p onto it
    pairs = [A.LandmarkPair(k, q_reflected[k], np.eye(2) * 1e-4, p[k], np.eye(2) * 1e-4) for k in range(6)]
    T = A._procrustes(A._constraints(pairs, [], "self", "peer"))
    # the best rotation and translation leave metres of residual: a mirror image is not explained
    res = np.hypot(*(transform_points(T, p) - q_reflected).T)
    assert np.sqrt(np.mean(res ** 2)) > 1.0
    # whereas the same points rotated (not mirrored) are fitted exactly
    T_true = np.array([0.4, -1.2, 0.7])
    pairs_ok = [A.LandmarkPair(k, transform_points(T_true, p[k]), np.eye(2) * 1e-4, p[k], np.eye(2) * 1e-4) for k in range(6)]
    np.testing.assert_allclose(A._procrustes(A._constraints(pairs_ok, [], "self", "peer")), T_true, atol=1e-9)
    # a reflection cannot be explained: no majority of consistent pairs, no merge
    assert A.align(pairs) is None


def test_one_landmark_returns_none():
    p = np.array([[1.0, 2.0]])
    assert A.align(pairs_from(p, np.array([1.0, 2.0, 0.3]))) is None
    assert A.align([]) is None


def test_coincident_landmarks_raise():
    p = np.array([[1.0, 2.0], [1.0, 2.0]])
    with pytest.raises(GeometryError, match="the common points coincide"):
        A.align(pairs_from(p, np.array([1.0, 2.0, 0.3])))
    p3 = np.array([[1.0, 2.0]] * 3)
    with pytest.raises(GeometryError, match="the common points coincide"):
        A.align(pairs_from(p3, np.array([1.0, 2.0, 0.3])))


def test_duplicate_landmark_id_raises():
    p = np.array([[1.0, 2.0], [4.0, 2.0]])
    with pytest.raises(GeometryError):
        A.align(pairs_from(p, np.zeros(3), ids=[7, 7]))


def test_short_baseline_does_not_fix_rotation():
    p = np.array([[1.0, 2.0], [1.05, 2.0]])  # 5 cm apart, 10 cm sigma per estimate
    C = [np.eye(2) * 0.01] * 2
    assert A.align(pairs_from(p, np.array([1.0, 2.0, 0.3]), C, C)) is None
    p = np.array([[1.0, 2.0], [9.0, 2.0]])  # 8 m apart
    assert A.align(pairs_from(p, np.array([1.0, 2.0, 0.3]), C, C)) is not None


def noisy_pairs(rng, T, n, sigma_max=0.08):
    p_true = rng.uniform(-10, 10, (n, 2))
    q_true = transform_points(T, p_true)
    pairs = []
    for k in range(n):
        L1 = rng.normal(0, sigma_max, (2, 2))
        L2 = rng.normal(0, sigma_max, (2, 2))
        Cq = L1 @ L1.T + 1e-4 * np.eye(2)
        Cp = L2 @ L2.T + 1e-4 * np.eye(2)
        q = rng.multivariate_normal(q_true[k], Cq)
        p = rng.multivariate_normal(p_true[k], Cp)
        pairs.append(A.LandmarkPair(k, q, Cq, p, Cp))
    return pairs


def test_noisy_error_consistent_with_covariance_nees():
    rng = np.random.default_rng(3)
    M = 300
    nees = []
    for _ in range(M):
        T = np.array([*rng.uniform(-5, 5, 2), rng.uniform(-math.pi, math.pi)])
        al = A.align(noisy_pairs(rng, T, 6))
        e = al.T_self_peer - T
        e[2] = wrap_angle(e[2])
        nees.append(e @ np.linalg.solve(al.cov, e))
    lo, hi = chi2_dist.ppf(0.025, 3 * M) / M, chi2_dist.ppf(0.975, 3 * M) / M
    assert lo < np.mean(nees) < hi, (np.mean(nees), lo, hi)


# ---------------------------------------------------------------- sightings

@pytest.mark.parametrize("maker", [self_saw_peer, peer_saw_self])
def test_sighting_plus_one_landmark_recovers(maker):
    rng = np.random.default_rng(4)
    for _ in range(20):
        T, x_k, x_j = scene(rng)
        pair = pairs_from(rng.uniform(-10, 10, (1, 2)), T)
        s = maker(T, x_k, x_j)
        assert A.align(pair, [], self_robot="self", peer_robot="peer") is None
        assert A.align([], [s], self_robot="self", peer_robot="peer") is None  # one sighting: 2 of 3 dof
        al = A.align(pair, [s], self_robot="self", peer_robot="peer")
        assert al is not None
        assert_T_close(al.T_self_peer, T, 1e-9)


def test_two_mutual_sightings_recover():
    rng = np.random.default_rng(5)
    for _ in range(20):
        T, x_k, x_j = scene(rng)
        s1, s2 = self_saw_peer(T, x_k, x_j), peer_saw_self(T, x_k, x_j)
        al = A.align([], [s1, s2], self_robot="self", peer_robot="peer")
        assert al is not None and al.n_constraints == 2
        assert_T_close(al.T_self_peer, T, 1e-9)
        # relative heading of j seen from k: theta_rel = pi + beta_kj - beta_jk (seif.md 8.3)
        theta_rel = A.relative_heading_from_mutual(s1.bearing_rad, s2.bearing_rad)
        assert abs(wrap_angle(theta_rel - (compose(T, x_j)[2] - x_k[2]))) < 1e-9


def test_sightings_between_other_robots_are_ignored():
    rng = np.random.default_rng(6)
    T, x_k, x_j = scene(rng)
    s = self_saw_peer(T, x_k, x_j)
    other = A.Sighting("c", "d", s.range_m, s.bearing_rad, s.Q, s.observer_pose, s.observer_cov,
                       s.observed_pose, s.observed_cov)
    pair = pairs_from(rng.uniform(-10, 10, (1, 2)), T)
    assert A.align(pair, [other], self_robot="self", peer_robot="peer") is None


def test_all_sources_in_one_estimate_and_wrong_sighting_gated():
    rng = np.random.default_rng(7)
    T, x_k, x_j = scene(rng)
    pairs = pairs_from(rng.uniform(-10, 10, (3, 2)), T)
    good = self_saw_peer(T, x_k, x_j)
    wrong = A.Sighting("peer", "self", 4.0, 1.0, np.diag([1e-6, 1e-6]), x_j, np.eye(3) * 1e-6,
                       x_k, np.eye(3) * 1e-6)
    al = A.align(pairs, [good, wrong], self_robot="self", peer_robot="peer")
    assert al is not None and al.n_constraints == 5
    assert al.outliers == ("sighting:peer->self#1",)
    assert_T_close(al.T_self_peer, T, 1e-6)


# ---------------------------------------------------------------- gating

def test_one_wrong_correspondence_is_gated_out():
    rng = np.random.default_rng(8)
    for trial in range(10):
        T = np.array([*rng.uniform(-5, 5, 2), rng.uniform(-math.pi, math.pi)])
        pairs = noisy_pairs(rng, T, 5, sigma_max=0.03)
        bad = pairs[2]
        pairs[2] = A.LandmarkPair(bad.id, bad.mean_self + np.array([1.5, -1.0]), bad.cov_self,
                                  bad.mean_peer, bad.cov_peer)
        al = A.align(pairs)
        assert al is not None
        assert al.outliers == (2,), (trial, al.outliers, al.chi2)
        clean = A.align([pp for k, pp in enumerate(pairs) if k != 2])
        assert_T_close(al.T_self_peer, clean.T_self_peer, 1e-9)
        e = al.T_self_peer - T
        e[2] = wrap_angle(e[2])
        assert e @ np.linalg.solve(al.cov, e) < chi2_dist.ppf(0.999, 3)


@pytest.mark.parametrize("frac_wrong", [0.3, 0.4])
def test_ransac_with_many_wrong_pairs(frac_wrong):
    rng = np.random.default_rng(9)
    T = np.array([3.0, -2.0, 2.2])
    n = 20
    pairs = noisy_pairs(rng, T, n, sigma_max=0.03)
    plain = A._procrustes(A._constraints(noisy_pairs(np.random.default_rng(9), T, n, 0.03), [], "s", "p"))
    wrong = rng.choice(n, size=int(frac_wrong * n), replace=False)
    for k in wrong:  # a wrong correspondence: a different, random landmark of the peer map
        pp = pairs[k]
        pairs[k] = A.LandmarkPair(pp.id, pp.mean_self, pp.cov_self, rng.uniform(-10, 10, 2), pp.cov_peer)
    naive = A._procrustes(A._constraints(pairs, [], "s", "p"))
    al = A.align(pairs, rng=np.random.default_rng(0))
    assert al is not None
    assert set(al.outliers) == set(int(k) for k in wrong)
    assert_T_close(al.T_self_peer, T, 0.1)
    assert abs(wrap_angle(al.T_self_peer[2] - T[2])) < 0.02
    assert abs(wrap_angle(naive[2] - T[2])) > 5 * abs(wrap_angle(al.T_self_peer[2] - T[2]))
    assert abs(wrap_angle(plain[2] - T[2])) < 0.02


def test_symmetric_ambiguous_layout_is_not_merged():
    # two disjoint pairs each self-consistent with a different transform, equal support
    p = np.array([[0.0, 0.0], [4.0, 0.0], [0.0, 7.0], [5.0, 7.0]])
    Ta, Tb = np.array([1.0, 2.0, 0.5]), np.array([-3.0, 1.0, -2.0])
    q = np.vstack([transform_points(Ta, p[:2]), transform_points(Tb, p[2:])])
    pairs = [A.LandmarkPair(k, q[k], np.eye(2) * 1e-4, p[k], np.eye(2) * 1e-4) for k in range(4)]
    assert A.align(pairs) is None


def test_rotation_helper_matches_se2():
    np.testing.assert_allclose(rot(0.4) @ A.J2, num_jac(lambda a: rot(a[0]).ravel(), [0.4]).reshape(2, 2),
                               atol=1e-8)


@pytest.mark.parametrize("frac_wrong", [0.3, 0.4])
def test_pcm_clique_excludes_injected_outliers(frac_wrong):
    rng = np.random.default_rng(12)
    T = np.array([-1.0, 4.0, -2.7])
    n = 15
    pairs = noisy_pairs(rng, T, n, sigma_max=0.03)
    wrong = set(int(k) for k in rng.choice(n, size=int(frac_wrong * n), replace=False))
    for k in wrong:
        pp = pairs[k]
        pairs[k] = A.LandmarkPair(pp.id, pp.mean_self, pp.cov_self, rng.uniform(-10, 10, 2), pp.cov_peer)
    clique = A.pcm_consistent_set(pairs)
    assert not set(clique) & wrong and len(clique) >= n - len(wrong) - 1
    al = A.align(pairs, gating="pcm")
    al_r = A.align(pairs, rng=np.random.default_rng(0))
    assert set(al.outliers) == wrong == set(al_r.outliers)
    assert_T_close(al.T_self_peer, al_r.T_self_peer, 1e-9)


def test_two_contradicting_landmarks_return_none():
    p = np.array([[0.0, 0.0], [5.0, 0.0]])
    T = np.array([1.0, 2.0, 0.4])
    pairs = pairs_from(p, T)
    assert A.align(pairs) is not None
    bad = A.LandmarkPair(1, pairs[1].mean_self + np.array([0.8, 0.0]) @ rot(0.4).T, pairs[1].cov_self,
                         pairs[1].mean_peer, pairs[1].cov_peer)  # distance 5.8 m in one frame, 5 in the other
    assert A.align([pairs[0], bad]) is None


def test_chi2_of_every_constraint_is_reported_at_the_estimate():
    rng = np.random.default_rng(21)
    T = np.array([0.5, -1.0, 0.8])
    pairs = noisy_pairs(rng, T, 8, sigma_max=0.03)
    pairs[3] = A.LandmarkPair(pairs[3].id, pairs[3].mean_self + 2.0, pairs[3].cov_self, pairs[3].mean_peer,
                              pairs[3].cov_peer)                             # one wrong correspondence
    al = A.align(pairs)
    assert set(al.chi2) == {p.id for p in pairs} and al.outliers == (pairs[3].id,)
    for p in pairs:                                                          # r^T (S_q + R S_p R^T)^-1 r
        R = rot(al.T_self_peer[2])
        r = p.mean_self - (R @ p.mean_peer + al.T_self_peer[:2])
        S = p.cov_self + R @ p.cov_peer @ R.T
        assert al.chi2[p.id] == pytest.approx(float(r @ np.linalg.solve(S, r)), rel=1e-9)
    assert max(al.chi2[i] for i in al.inliers) < A.CHI2_2_99 < al.chi2[pairs[3].id]


def _posterior_of(robot, pts, pose, sigma=0.02):
    """A posterior with independent landmarks ``pts`` (id -> xy) and a robot pose, in robot's frame."""
    from merger import posterior as post_mod
    ids = sorted(pts)
    mu = np.concatenate([pose, *[pts[i] for i in ids]])
    covs = [np.diag([1e-4, 1e-4, 1e-4])] + [np.diag([sigma ** 2, (1.5 * sigma) ** 2]) for _ in ids]
    Omega = np.zeros((mu.size, mu.size))
    at = 0
    for C in covs:
        k = C.shape[0]
        Omega[at:at + k, at:at + k] = np.linalg.inv(C)
        at += k
    return post_mod.make(robot, f"{robot}/start", ids, Omega, Omega @ mu, mu=mu)


def test_align_posteriors_uses_the_common_landmarks_marginals_and_the_sightings():
    rng = np.random.default_rng(22)
    T, x_k, x_j = scene(rng)
    world_in_peer = {i: rng.uniform(-5, 5, 2) for i in range(10, 16)}
    peer = _posterior_of("p7", world_in_peer, x_j)
    mine = {i: transform_points(T, world_in_peer[i][None])[0] for i in (10, 11, 12, 13)}
    mine[40] = np.array([9.0, 9.0])                                          # not common
    me = _posterior_of("self", mine, x_k)
    pairs = A.landmark_pairs(me, peer)
    assert [p.id for p in pairs] == [10, 11, 12, 13]
    for p in pairs:
        np.testing.assert_allclose(p.mean_self, mine[p.id], atol=1e-12)
        np.testing.assert_allclose(p.mean_peer, world_in_peer[p.id], atol=1e-12)
        np.testing.assert_allclose(p.cov_self, np.diag([0.02 ** 2, 0.03 ** 2]), rtol=1e-9)
        np.testing.assert_allclose(p.cov_peer, np.diag([0.02 ** 2, 0.03 ** 2]), rtol=1e-9)
    assert [p.id for p in A.landmark_pairs(me, peer, ids=[12, 10, 99])] == [10, 12]
    al = A.align_posteriors(me, peer)
    assert_T_close(al.T_self_peer, T, 1e-9)
    # one common landmark: a sighting between the two robots (named as the posteriors are) completes it
    one = _posterior_of("self", {10: mine[10]}, x_k)
    assert A.align_posteriors(one, peer) is None
    seen = _sighting("self", "p7", x_k, compose(T, x_j)[:2], x_k, x_j)     # named as the posteriors
    assert A.align_posteriors(one, peer, [self_saw_peer(T, x_k, x_j)]) is None   # a sighting of "peer": not p7
    al = A.align_posteriors(one, peer, [seen])
    assert al is not None and al.n_constraints == 2
    assert_T_close(al.T_self_peer, T, 1e-6)


def test_pcm_keeps_exactly_the_consistent_pairs():
    rng = np.random.default_rng(23)
    T = np.array([2.0, -1.0, 1.1])
    p = rng.uniform(-8, 8, (8, 2))
    pairs = pairs_from(p, T, ids=list(range(20, 28)))
    for k in (2, 5):                                                   # two wrong correspondences
        pp = pairs[k]
        pairs[k] = A.LandmarkPair(pp.id, pp.mean_self + rng.uniform(2.0, 4.0, 2), pp.cov_self, pp.mean_peer, pp.cov_peer)
    assert A.pcm_consistent_set(pairs) == [20, 21, 23, 24, 26, 27]


def _consistent(pa, pb, chi2_1=A.CHI2_1_99):
    """The rigid distance invariant of two landmark pairs (PCM), written out independently."""
    dp, dq = pa.mean_peer - pb.mean_peer, pa.mean_self - pb.mean_self
    lp, lq = math.hypot(*dp), math.hypot(*dq)
    u, v = dp / lp, dq / lq
    s2 = u @ (pa.cov_peer + pb.cov_peer) @ u + v @ (pa.cov_self + pb.cov_self) @ v
    return (lp - lq) ** 2 / s2 < chi2_1


def test_pcm_finds_a_maximum_clique_by_brute_force():

    rng = np.random.default_rng(24)
    for _ in range(150):
        n = int(rng.integers(4, 11))
        T = np.array([*rng.uniform(-3, 3, 2), rng.uniform(-3, 3)])
        pairs = pairs_from(rng.uniform(-8, 8, (n, 2)), T)
        for k in rng.choice(n, size=int(rng.integers(1, n // 2 + 1)), replace=False):
            pp = pairs[k]
            pairs[k] = A.LandmarkPair(pp.id, pp.mean_self + rng.uniform(1, 4, 2), pp.cov_self, pp.mean_peer, pp.cov_peer)
        ok = {(a, b): _consistent(pairs[a], pairs[b]) for a in range(n) for b in range(a + 1, n)}
        best = max(len(c) for r in range(1, n + 1) for c in itertools.combinations(range(n), r)
                   if all(ok[a, b] for a, b in itertools.combinations(c, 2)))
        got = A.pcm_consistent_set(pairs)
        idx = [[p.id for p in pairs].index(i) for i in got]
        assert len(got) == best and all(ok[a, b] for a, b in itertools.combinations(sorted(idx), 2))
