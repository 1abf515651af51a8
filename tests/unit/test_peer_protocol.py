"""The peer protocol at the agent level (merger.exchange.PeerBook, its public API): whom to pull
and when (the min_common rule, chains, sightings, rate limits), what a merge fuses (each origin
exactly once, rebuilt from the latest posteriors, idempotent, independent of the order peers
arrived in), the known-pose handling (world frames: identity transforms, a diverged peer left
out) and the path of each peer's transform.

The posteriors are small linear-Gaussian local maps (a robot at its pose observing landmark
positions relative to it), so the exact fused map is a dense sum of information computed here
independently: Omega = sum_i E_i^T A_i Omega_i A_i^T E_i (Probabilistic Robotics, section
12.11: the information of independent origins adds; E_i places origin i's variables).
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from fleetlib.se2 import between, inverse, transform_points
from merger import fusion
from merger import posterior as P
from merger.exchange import PeerBook

Q_SIGHTING = np.diag([0.04**2, 0.02**2])
SIGMA_Z = 0.03                 # landmark measurement noise (m), relative position
POSE_PRIOR = np.diag([1e-4, 1e-4, 1e-4])

# world landmarks on a line, neighbours overlap
LANDMARKS = {j: np.array([1.0 * j, 0.8 * math.sin(1.7 * j)]) for j in range(1, 15)}
SEES = {"a": [1, 2, 3, 4, 5], "b": [3, 4, 5, 6, 7, 8, 9], "c": [7, 8, 9, 10, 11, 12], "d": [10, 11, 12, 13, 14]}
STARTS = {"a": np.array([0.5, -1.0, 0.3]), "b": np.array([5.0, 1.5, -0.7]),
          "c": np.array([9.0, -1.2, 2.0]), "d": np.array([12.5, 1.0, -2.5])}


def local_posterior(name: str, *, world: bool, seed: int = 0, ids=None, offset=(0.0, 0.0), version: int = 1):
    """Robot ``name`` at its start pose, having observed its landmarks once (relative positions
    in its frame, seeded noise). Frame: ``world`` or ``<name>/start``; ``offset`` shifts the
    whole map (a diverged filter)."""
    rng = np.random.default_rng([seed, ord(name)])
    ids = SEES[name] if ids is None else ids
    T = STARTS[name]
    pose = T.copy() if world else np.zeros(3)
    pose[:2] += offset
    n = 3 + 2 * len(ids)
    Omega = np.zeros((n, n))
    xi = np.zeros(n)
    W0 = np.linalg.inv(POSE_PRIOR)
    Omega[:3, :3] += W0
    xi[:3] += W0 @ pose
    Wz = np.eye(2) / SIGMA_Z**2
    p_frame = T[:2] if world else np.zeros(2)
    for k, j in enumerate(ids):
        m_frame = LANDMARKS[j] if world else transform_points(inverse(T), LANDMARKS[j])
        z = m_frame - p_frame + rng.normal(0.0, SIGMA_Z, 2)              # z = m - p + v (frame axes)
        H = np.zeros((2, n))
        H[:, :2] = -np.eye(2)
        H[:, 3 + 2 * k: 5 + 2 * k] = np.eye(2)
        Omega += H.T @ Wz @ H                                             # Omega += H^T Q^-1 H
        xi += H.T @ Wz @ z                                                # xi += H^T Q^-1 z
    frame = "world" if world else f"{name}/start"
    return P.make(name, frame, ids, Omega, xi, version=version)


def reference(own: P.LocalPosterior, peers: dict[str, tuple[P.LocalPosterior, np.ndarray]]):
    """The exact fused map, computed densely here: every origin once, in the own frame.
    Returns {landmark id: (mean, cov)} and {robot: (pose mean, pose cov)}."""
    keys: list[tuple] = [("robot", own.robot)] + [("landmark", int(j)) for j in own.ids]
    for name in sorted(peers):
        keys.append(("robot", name))
    for j in sorted({int(j) for p, _ in peers.values() for j in p.ids} - {int(j) for j in own.ids}):
        keys.append(("landmark", j))
    at, n = {}, 0
    for k in keys:
        d = 3 if k[0] == "robot" else 2
        at[k] = np.arange(n, n + d)
        n += d
    Omega = np.zeros((n, n))
    xi = np.zeros(n)
    for post, T in [(own, np.zeros(3))] + [peers[nm] for nm in sorted(peers)]:
        Om_t, xi_t = fusion.transform_information(post.Omega, post.xi, T)
        Om_t = Om_t.toarray() if hasattr(Om_t, "toarray") else np.asarray(Om_t)
        idx = np.concatenate([at[("robot", post.robot)]] + [at[("landmark", int(j))] for j in post.ids])
        Omega[np.ix_(idx, idx)] += Om_t
        xi[idx] += xi_t
    S = np.linalg.inv(Omega)
    mu = S @ xi
    lms = {k[1]: (mu[at[k]], S[np.ix_(at[k], at[k])]) for k in keys if k[0] == "landmark"}
    poses = {k[1]: (mu[at[k]], S[np.ix_(at[k], at[k])]) for k in keys if k[0] == "robot"}
    return lms, poses


def assert_matches(fused, ref, tol=1e-9):
    lms, poses = ref
    assert set(fused.landmarks) == set(lms)
    for j, (m, C) in lms.items():
        np.testing.assert_allclose(fused.landmarks[j][0], m, rtol=0, atol=tol, err_msg=f"landmark {j}")
        np.testing.assert_allclose(fused.landmarks[j][1], C, rtol=1e-7, atol=1e-13, err_msg=f"landmark {j} cov")
    np.testing.assert_allclose(fused.pose_cov, poses[fused.robot][1], rtol=1e-7, atol=1e-13)
    for nm, (p, C) in fused.peer_poses.items():
        np.testing.assert_allclose(C, poses[nm][1], rtol=1e-7, atol=1e-13)


def book(name="a", **kw) -> PeerBook:
    return PeerBook(name, Q_sighting=Q_SIGHTING, **kw)


def fed(self_name: str, posts: dict[str, P.LocalPosterior], order=None, now=0.0) -> PeerBook:
    """A PeerBook that heard every peer's landmarks and holds their posteriors (in ``order``)."""
    b = book(self_name)
    for nm in order or sorted(posts):
        if nm == self_name:
            continue
        b.on_landmarks(nm, posts[nm].ids, posts[nm].version, posts[nm].frame)
        b.on_posterior(nm, posts[nm], 1000, now)
    return b


# ------------------------------------------------------------------------------------ whom to pull

def test_a_peer_is_pulled_only_with_at_least_min_common_shared_landmarks():
    b = book()
    b.on_landmarks("b", [5, 6, 7], 1)                     # one in common with own [1..5]
    assert b.peers_to_pull([1, 2, 3, 4, 5], now=10.0) == []
    b.on_landmarks("b", [4, 5, 6], 2)                     # two in common
    assert b.peers_to_pull([1, 2, 3, 4, 5], now=10.0) == ["b"]
    strict = book(min_common=3)
    strict.on_landmarks("b", [4, 5, 6], 2)
    assert strict.peers_to_pull([1, 2, 3, 4, 5], now=10.0) == []
    strict.on_landmarks("b", [3, 4, 5, 6], 3)
    assert strict.peers_to_pull([1, 2, 3, 4, 5], now=10.0) == ["b"]


def test_a_peer_that_announced_nothing_is_not_pulled():
    b = book()
    b.on_pose("b", 1.0, [0, 0, 0], np.eye(3) * 1e-3)     # known by its pose only
    assert b.peers_to_pull([1, 2, 3], now=10.0) == []
    b.on_landmarks("b", [], 1)
    assert b.peers_to_pull([1, 2, 3], now=10.0) == []


def test_the_own_announcements_are_ignored():
    b = book("a")
    b.on_landmarks("a", [1, 2, 3], 5)
    assert "a" not in b.peers and b.peers_to_pull([1, 2, 3], now=10.0) == []


def test_a_peer_sharing_landmarks_only_with_another_peer_is_pulled_a_chain():
    b = book()
    b.on_landmarks("c", [7, 8, 9], 1)                     # nothing in common with own [1..5]
    assert b.peers_to_pull([1, 2, 3, 4, 5], now=10.0) == []
    b.on_landmarks("b", [4, 5, 7, 8], 1)                  # b links a (4, 5) and c (7, 8)
    assert b.peers_to_pull([1, 2, 3, 4, 5], now=10.0) == ["b", "c"]


def test_a_sighted_peer_is_pulled_without_common_landmarks_and_others_sightings_do_not_count():
    b = book()
    b.on_landmarks("b", [20, 21], 1)
    b.on_landmarks("c", [30, 31], 1)
    b.on_sighting(1.0, "b", "c", 2.0, 0.1)                # involves neither a: ignored
    b.on_sighting(1.0, "c", "c", 2.0, 0.1)
    assert b.peers_to_pull([1, 2], now=10.0) == []
    b.on_sighting(1.0, "a", "b", 2.0, 0.1)                # a saw b
    assert b.peers_to_pull([1, 2], now=10.0) == ["b"]
    b.on_sighting(1.2, "c", "a", 1.5, -0.2)               # c saw a
    assert b.peers_to_pull([1, 2], now=10.0) == ["b", "c"]


def test_rate_limits_pull_again_on_a_new_version_after_min_interval_and_otherwise_every_refresh():
    b = book(min_interval_s=1.0, refresh_s=2.0)
    own = [1, 2, 3, 4, 5]
    post = local_posterior("b", world=True)
    b.on_landmarks("b", post.ids, 1)
    assert b.peers_to_pull(own, now=100.0) == ["b"]
    b.on_posterior("b", post, 500, now=100.0)
    assert b.peers_to_pull(own, now=100.5) == []          # same version, fresh
    b.on_landmarks("b", post.ids, 2)                      # a new version ...
    assert b.peers_to_pull(own, now=100.9) == []          # ... but not before min_interval_s
    assert b.peers_to_pull(own, now=101.0) == ["b"]
    b.on_posterior("b", post, 500, now=101.0)
    assert b.peers_to_pull(own, now=102.9) == []          # same version: wait for refresh_s
    assert b.peers_to_pull(own, now=103.0) == ["b"]
    assert b.bytes_received == 1000


def test_a_rejected_posterior_is_counted_and_not_retried_before_min_interval():
    b = book(min_interval_s=1.0, refresh_s=2.0)
    b.on_landmarks("b", [1, 2, 3], 1)
    assert b.peers_to_pull([1, 2, 3], now=50.0) == ["b"]
    b.on_rejected("b", "NaN in xi", now=50.0)
    assert b.rejections == 1
    assert b.peers_to_pull([1, 2, 3], now=50.5) == []
    assert b.peers_to_pull([1, 2, 3], now=52.0) == ["b"]  # tried again (it may have recovered)
    assert b.merge(local_posterior("a", world=True)) is None   # nothing usable was received


# ------------------------------------------------------------------------------------ what a merge fuses

def test_no_peer_posterior_no_merge():
    b = book()
    b.on_landmarks("b", SEES["b"], 1)
    assert b.merge(local_posterior("a", world=True)) is None
    assert b.merges == 0


def test_world_frames_fuse_with_identity_transforms_each_origin_once():
    posts = {n: local_posterior(n, world=True) for n in "abcd"}
    b = fed("a", posts)
    fused = b.merge(posts["a"])
    assert fused is not None and b.merges == 1
    assert sorted(fused.merged_with) == ["b", "c", "d"]
    for nm in "bcd":
        np.testing.assert_array_equal(fused.T_self_peer[nm], np.zeros(3))
    assert_matches(fused, reference(posts["a"], {n: (posts[n], np.zeros(3)) for n in "bcd"}))
    assert b.paths == {"b": [], "c": [], "d": []}


def test_each_origin_counts_once_not_twice():
    posts = {n: local_posterior(n, world=True) for n in "ab"}
    fused = fed("a", posts).merge(posts["a"])
    for j in (6, 7, 8):                                   # b only: a little better than b alone
        C_b = P.landmark_marginals(posts["b"], [j])[j][1]  # (a refines b's pose), never worse
        assert np.all(np.linalg.eigvalsh(C_b - fused.landmarks[j][1]) >= -1e-15)
        assert np.trace(fused.landmarks[j][1]) > 0.9 * np.trace(C_b)
    for j in (3, 4, 5):                                   # both: the fused covariance is below each
        C_a = P.landmark_marginals(posts["a"], [j])[j][1]
        C_b = P.landmark_marginals(posts["b"], [j])[j][1]
        C = fused.landmarks[j][1]
        assert np.all(np.linalg.eigvalsh(C_a - C) > 0) and np.all(np.linalg.eigvalsh(C_b - C) > 0)
    # ... and is the single-count reference; counting b twice would be visibly different
    assert_matches(fused, reference(posts["a"], {"b": (posts["b"], np.zeros(3))}))
    twice = reference(posts["a"], {"b": (posts["b"], np.zeros(3)), "b2": (P.make("b2", "world", posts["b"].ids,
                                                                                  posts["b"].Omega, posts["b"].xi), np.zeros(3))})
    for j in (3, 4, 5):
        assert np.trace(twice[0][j][1]) < 0.8 * np.trace(fused.landmarks[j][1])


def test_fusing_the_same_posterior_again_does_not_change_the_map():
    posts = {n: local_posterior(n, world=True) for n in "abc"}
    b = fed("a", posts)
    first = b.merge(posts["a"])
    for t in (5.0, 10.0):                                 # the same posterior pulled again, twice
        b.on_posterior("b", posts["b"], 1000, now=t)
        again = b.merge(posts["a"])
        assert again is not None
        np.testing.assert_array_equal(again.Omega.toarray(), first.Omega.toarray())
        np.testing.assert_array_equal(again.xi, first.xi)
        for j in first.landmarks:
            np.testing.assert_array_equal(again.landmarks[j][0], first.landmarks[j][0])
            np.testing.assert_array_equal(again.landmarks[j][1], first.landmarks[j][1])
    assert b.merges == 3


def test_a_merge_is_rebuilt_from_the_latest_posteriors_only():
    """A peer's newer posterior replaces its older one (no sum of the two), and a newer own
    posterior replaces the own: the result equals a fresh merge of the latest ones."""
    posts = {n: local_posterior(n, world=True) for n in "abc"}
    b = fed("a", posts)
    b.merge(posts["a"])
    newer_b = local_posterior("b", world=True, seed=1, ids=SEES["b"] + [10], version=2)
    newer_a = local_posterior("a", world=True, seed=2, version=2)
    b.on_landmarks("b", newer_b.ids, 2)
    b.on_posterior("b", newer_b, 1200, now=3.0)
    rebuilt = b.merge(newer_a)
    latest = {"a": newer_a, "b": newer_b, "c": posts["c"]}
    fresh = fed("a", latest).merge(newer_a)
    np.testing.assert_allclose(rebuilt.Omega.toarray(), fresh.Omega.toarray(), rtol=0, atol=1e-12)
    assert_matches(rebuilt, reference(newer_a, {n: (latest[n], np.zeros(3)) for n in "bc"}))


@pytest.mark.parametrize("order", list(itertools.permutations("bcd")))
def test_the_merge_does_not_depend_on_the_order_peers_arrived_in(order):
    posts = {n: local_posterior(n, world=True) for n in "abcd"}
    base = fed("a", posts, order=["b", "c", "d"]).merge(posts["a"])
    fused = fed("a", posts, order=list(order)).merge(posts["a"])
    np.testing.assert_allclose(fused.Omega.toarray(), base.Omega.toarray(), rtol=0, atol=1e-12)
    np.testing.assert_allclose(fused.xi, base.xi, rtol=0, atol=1e-9)
    assert fused.merged_with == base.merged_with
    for j in base.landmarks:
        np.testing.assert_allclose(fused.landmarks[j][0], base.landmarks[j][0], rtol=0, atol=1e-12)


@pytest.mark.parametrize("order", list(itertools.permutations("bcd")))
def test_fusion_is_order_free_with_three_peers_every_order(order):
    """merger.fusion.fuse directly: any order of three peers gives the same map, which is the
    dense single-count reference."""
    posts = {n: local_posterior(n, world=False) for n in "abcd"}
    T = {n: between(STARTS["a"], STARTS[n]) for n in "bcd"}
    fused = fusion.fuse(posts["a"], [(posts[n], T[n]) for n in order])
    assert_matches(fused, reference(posts["a"], {n: (posts[n], T[n]) for n in "bcd"}))
    base = fusion.fuse(posts["a"], [(posts[n], T[n]) for n in "bcd"])
    np.testing.assert_allclose(fused.Omega.toarray(), base.Omega.toarray(), rtol=0, atol=1e-12)
    np.testing.assert_allclose(fused.mu, base.mu, rtol=0, atol=1e-12)


# ------------------------------------------------------------------------------------ known poses

def test_known_poses_a_diverged_world_frame_peer_is_left_out_with_a_reason():
    posts = {n: local_posterior(n, world=True) for n in "abc"}
    posts["b"] = local_posterior("b", world=True, offset=(3.0, -2.0))   # its map 3.6 m off
    b = fed("a", posts)
    fused = b.merge(posts["a"])
    assert fused is not None and list(fused.merged_with) == ["c"]
    reasons = " ".join(str(v) for v in b.last_failures.values())
    assert "b" in reasons and "not fused" in reasons, b.last_failures
    assert "b" not in b.paths
    assert_matches(fused, reference(posts["a"], {"c": (posts["c"], np.zeros(3))}))


def test_known_poses_a_consistent_peer_is_fused():
    posts = {n: local_posterior(n, world=True) for n in "ab"}
    b = fed("a", posts)
    fused = b.merge(posts["a"])
    assert list(fused.merged_with) == ["b"] and b.last_failures == {}


# ------------------------------------------------------------------------------------ start frames, chains

def test_start_frames_align_and_reach_a_peer_through_a_chain_with_its_path():
    """a-b share 3 landmarks, b-c 3, c-d 3; a shares none with c or d: c and d are merged
    through b (and c), and the paths say so."""
    posts = {n: local_posterior(n, world=False) for n in "abcd"}
    b = fed("a", posts)
    assert b.peers_to_pull(posts["a"].ids, now=10.0) == ["b", "c", "d"]
    fused = b.merge(posts["a"])
    assert fused is not None and sorted(fused.merged_with) == ["b", "c", "d"]
    assert b.paths == {"b": [], "c": ["b"], "d": ["b", "c"]}
    for n in "bcd":
        T_true = between(STARTS["a"], STARTS[n])
        T = fused.T_self_peer[n]
        assert np.hypot(*(T[:2] - T_true[:2])) < 0.12 and abs(math.remainder(T[2] - T_true[2], math.tau)) < 0.05, (n, T, T_true)
    # every landmark once, near the truth in a's frame (a chain's heading error grows with the
    # lever arm: 1 cm per metre)
    assert set(fused.landmarks) == set(range(1, 15))
    for j, (m, _C) in fused.landmarks.items():
        truth = transform_points(inverse(STARTS["a"]), LANDMARKS[j])
        assert np.hypot(*(m - truth)) < 0.05 + 0.01 * np.hypot(*truth), (j, m, truth)
    # the same posteriors from b's point of view: a and c directly, d through c
    pb = fed("b", posts)
    pb.merge(posts["b"])
    assert pb.paths == {"a": [], "c": [], "d": ["c"]}


def test_a_merged_message_carries_the_paths_field_with_a_default():
    from fleetlib import msgs

    posts = {n: local_posterior(n, world=True) for n in "ab"}
    fused = fed("a", posts).merge(posts["a"])
    m = fusion.to_merged_msg(fused)
    assert m.paths == {}                                   # the default: older senders omit it
    m.paths = {"b": []}
    back = msgs.decode(msgs.encode(m), msgs.Merged)
    assert back.paths == {"b": []}
