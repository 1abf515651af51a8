"""Map fusion: transform, exact collapse, fused == centralized (Thrun & Liu), properties, chains."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import chi2 as chi2_dist

from fleetlib import msgs
from fleetlib.errors import MergeError
from fleetlib.se2 import between, compose, rot, transform_points, wrap_angle
from merger import align as AL
from merger import fusion as F
from merger import graph as G
from merger import posterior as P

# ------------------------------------------------------------------------------------------------
# A linear-Gaussian world (seif.md 11.2): the robot knows its heading, observes landmarks as
# relative positions in its body frame, z = R(theta)^T (m - x) + v; odometry in the body frame.
# Exact dense information filter over keys ("robot", name) / ("landmark", id).

SIGMA_U = np.diag([0.05 ** 2, 0.02 ** 2])   # odometry noise, body frame (R, position part)
SIGMA_TH = 0.01 ** 2                        # heading increment noise (R, heading part)
Q_BODY = np.diag([0.1 ** 2, 0.06 ** 2])     # measurement noise, body frame (Q)
P0 = np.diag([0.02, 0.01, 0.003])           # start-pose prior (the gauge of each local frame)
RANGE_M = 4.5
RADIUS_M = 2.5
SPEED_M = 0.25


class LinearIF:
    """Exact information filter; robot r's start frame has pose T_F_r in the filter frame F."""

    def __init__(self, starts: dict[str, np.ndarray]):
        self.keys: list[tuple] = []
        self.Omega = np.zeros((0, 0))
        self.xi = np.zeros(0)
        self.starts = starts
        for r, T in starts.items():
            A = np.eye(3)
            A[:2, :2] = rot(T[2])
            self._add(("robot", r), 3)
            s = self.sl(("robot", r))
            Om0 = np.linalg.inv(A @ P0 @ A.T)            # prior cov A P0 A^T in frame F
            self.Omega[s, s] += Om0
            self.xi[s] += Om0 @ np.asarray(T, float)     # prior mean T_F_r (+) 0 = T_F_r

    def sl(self, key):
        i = 0
        for k in self.keys:
            d = 3 if k[0] == "robot" else 2
            if k == key:
                return slice(i, i + d)
            i += d
        raise KeyError(key)

    def _add(self, key, d):
        n = self.Omega.shape[0]
        self.keys.append(key)
        Om = np.zeros((n + d, n + d))
        Om[:n, :n] = self.Omega
        self.Omega = Om
        self.xi = np.concatenate([self.xi, np.zeros(d)])

    def move(self, r, u, th_own):
        th = th_own + self.starts[r][2]                  # known heading in frame F
        Rt = rot(th)
        b = np.array([*(Rt @ u[:2]), u[2]])              # x' = x + B u + w
        Rm = np.zeros((3, 3))
        Rm[:2, :2] = Rt @ SIGMA_U @ Rt.T
        Rm[2, 2] = SIGMA_TH
        W = np.linalg.inv(Rm)
        s = self.sl(("robot", r))
        p = np.arange(s.start, s.stop)
        o = np.setdiff1d(np.arange(len(self.xi)), p)
        # joint over (x_old, rest, x_new), then marginalise x_old (Schur complement)
        Opp = self.Omega[np.ix_(p, p)] + W
        Or = np.zeros((len(self.xi), 3))                 # coupling of (rest, x_new) to x_old
        Or[o] = self.Omega[np.ix_(o, p)]
        Or[p] = -W
        Orr = np.zeros_like(self.Omega)
        Orr[np.ix_(o, o)] = self.Omega[np.ix_(o, o)]
        Orr[np.ix_(p, p)] = W
        xr = np.zeros_like(self.xi)
        xr[o] = self.xi[o]
        xr[p] = W @ b
        xp = self.xi[p] - W @ b
        K = Or @ np.linalg.inv(Opp)
        self.Omega = Orr - K @ Or.T
        self.Omega = 0.5 * (self.Omega + self.Omega.T)
        self.xi = xr - K @ xp

    def measure(self, r, lid, z, th_own):
        key = ("landmark", lid)
        if key not in self.keys:
            self._add(key, 2)
        th = th_own + self.starts[r][2]
        H = np.zeros((2, len(self.xi)))
        sx, sm = self.sl(("robot", r)), self.sl(key)
        H[:, sx.start:sx.start + 2] = -rot(th).T          # z = R^T (m - x)
        H[:, sm] = rot(th).T
        Qi = np.linalg.inv(Q_BODY)
        self.Omega += H.T @ Qi @ H                         # Omega += H^T Q^-1 H
        self.xi += H.T @ Qi @ z                            # xi += H^T Q^-1 z (linear model)

    def posterior(self, robot, frame=None) -> P.LocalPosterior:
        order = [("robot", robot)] + [k for k in self.keys if k[0] == "landmark"]
        idx = np.concatenate([np.arange(self.sl(k).start, self.sl(k).stop) for k in order])
        Om = self.Omega[np.ix_(idx, idx)]
        return P.make(robot, frame or f"{robot}/start", [k[1] for k in order[1:]], sp.csr_matrix(Om),
                      self.xi[idx], version=1)


def simulate(rng, robots: dict[str, np.ndarray], landmarks: dict[int, np.ndarray], steps=120):
    """Data per robot: list of (u, th_own, [(id, z)]); each robot drives a circle of RADIUS_M."""
    data = {}
    for r, S in robots.items():
        x = np.array(S, float)
        log = []
        for _ in range(steps):
            th_own = x[2] - S[2]
            seen = []
            for lid, m in landmarks.items():
                d = m - x[:2]
                if np.hypot(*d) < RANGE_M:
                    z = rot(x[2]).T @ d + rng.multivariate_normal(np.zeros(2), Q_BODY)
                    seen.append((lid, z))
            u_true = np.array([SPEED_M, 0.0, SPEED_M / RADIUS_M])
            u = u_true + np.array([*rng.multivariate_normal(np.zeros(2), SIGMA_U), rng.normal(0, math.sqrt(SIGMA_TH))])
            log.append((u, th_own, seen))
            x = np.array([*(x[:2] + rot(x[2]) @ u_true[:2]), x[2] + u_true[2]])
        data[r] = log
    return data


def run(filt: LinearIF, data: dict, robots):
    steps = len(next(iter(data.values())))
    for t in range(steps):
        for r in robots:
            u, th_own, seen = data[r][t]
            for lid, z in seen:
                filt.measure(r, lid, z, th_own)
            filt.move(r, u, th_own)


def world(rng, names=("k", "j")):
    """Circle centres on a line; landmarks spread along it so neighbours overlap, ends do not."""
    if len(names) == 2:
        centres, xs = {"k": -3.5, "j": 3.5}, np.linspace(-9.0, 9.0, 24)
    else:
        centres, xs = {"k": -5.0, "j": 3.0, "c": 11.0}, np.linspace(-10.0, 16.0, 34)
    headings = {"k": 0.3, "j": 2.4, "c": -2.0}
    robots = {}
    for r in names:
        th = headings[r]
        c = np.array([centres[r], 0.0])
        robots[r] = np.array([*(c - RADIUS_M * np.array([-math.sin(th), math.cos(th)])), th])
    lms = {100 + i: np.array([x, rng.uniform(-3.0, 3.0)]) for i, x in enumerate(xs)}
    return robots, lms


def local_and_central(rng, names=("k", "j")):
    robots, lms = world(rng, names)
    data = simulate(rng, robots, lms)
    locals_ = {}
    for r in names:
        f = LinearIF({r: np.zeros(3)})
        run(f, {r: data[r]}, [r])
        locals_[r] = f.posterior(r)
    self_name = names[0]
    T_true = {r: between(robots[self_name], robots[r]) for r in names}  # T_self_r
    central = LinearIF({r: T_true[r] for r in names})
    run(central, data, list(names))
    return locals_, central, T_true, robots, lms


def compare_to_central(fused: F.FusedMap, central: LinearIF, tol=1e-9):
    keys = [k for k in central.keys]
    assert set(keys) == set(fused.slices), (set(keys) ^ set(fused.slices))
    idx_f = np.concatenate([np.arange(fused.slices[k].start, fused.slices[k].stop) for k in keys])
    idx_c = np.concatenate([np.arange(central.sl(k).start, central.sl(k).stop) for k in keys])
    Of = fused.Omega.toarray()[np.ix_(idx_f, idx_f)]
    Oc = central.Omega[np.ix_(idx_c, idx_c)]
    scale = np.abs(Oc).max()
    assert np.abs(Of - Oc).max() / scale < tol
    assert np.abs(fused.xi[idx_f] - central.xi[idx_c]).max() / np.abs(central.xi).max() < tol
    mu_c = np.linalg.solve(central.Omega, central.xi)
    assert np.abs(fused.mu[idx_f] - mu_c[idx_c]).max() < tol * 10
    Sc = np.linalg.inv(central.Omega)
    for k in keys:
        s = central.sl(k)
        C = fused.landmarks[k[1]][1] if k[0] == "landmark" else (
            fused.pose_cov if k[1] == fused.robot else fused.peer_poses[k[1]][1])
        np.testing.assert_allclose(C, Sc[s, s], rtol=1e-8, atol=1e-12)


@pytest.fixture(scope="module")
def two_robot():
    return local_and_central(np.random.default_rng(42))


@pytest.fixture(scope="module")
def three_robot():
    return local_and_central(np.random.default_rng(43), names=("k", "j", "c"))


# ------------------------------------------------------------------------------------------------
# transform

def test_transform_round_trip_and_conventions(two_robot):
    locals_, *_ = two_robot
    post = locals_["j"]
    T = np.array([3.0, -2.0, 0.9])
    Om1, xi1 = F.transform_posterior(post, T)
    Omb, xib = F.transform_posterior_book(post, T)
    assert abs(Om1 - Omb).max() / abs(Om1).max() < 1e-14
    assert np.abs(xi1 - xib).max() / np.abs(xi1).max() < 1e-13
    # round trip T then T^-1 (unwrapped inverse so the heading returns exactly)
    Tinv = np.array([*(-rot(T[2]).T @ T[:2]), -T[2]])
    Om2, xi2 = F.transform_information(Om1, xi1, Tinv)
    assert abs(Om2 - post.Omega).max() / abs(post.Omega).max() < 1e-12
    assert np.abs(xi2 - post.xi).max() / np.abs(post.xi).max() < 1e-12
    # the transformed mean is A mu + Tvec: positions map by se2, headings gain alpha
    mu = np.linalg.solve(post.Omega.toarray(), post.xi)
    mu_t = np.linalg.solve(Om1.toarray(), xi1)
    np.testing.assert_allclose(mu_t, F.transform_mean(mu, T), atol=1e-9)
    np.testing.assert_allclose(mu_t[3:].reshape(-1, 2), transform_points(T, mu[3:].reshape(-1, 2)), atol=1e-9)
    np.testing.assert_allclose(mu_t[:2], transform_points(T, mu[:2]), atol=1e-9)
    assert abs(mu_t[2] - (mu[2] + T[2])) < 1e-9


def test_disjoint_maps_block_diagonal(two_robot):
    locals_, *_ = two_robot
    k, j = locals_["k"], locals_["j"]
    keep = [i for i in j.ids if not k.has(i)]
    idx = [0, 1, 2] + [x for i in keep for x in (j.landmark_index(i), j.landmark_index(i) + 1)]
    jd = P.make("j", "j/start", keep, j.Omega[idx][:, idx], j.xi[idx])
    fused = F.fuse(k, [(jd, np.array([1.0, 2.0, 0.5]))])
    own = np.arange(k.n)
    other = np.arange(k.n, fused.n)
    assert abs(fused.Omega[own][:, other]).max() == 0.0


# ------------------------------------------------------------------------------------------------
# Thrun & Liu: split one map in two, fuse with the exact transform == one joint filter

def test_fused_equals_centralized_two_robots(two_robot):
    locals_, central, T_true, _robots, _lms = two_robot
    common = set(locals_["k"].ids) & set(locals_["j"].ids)
    only_j = set(locals_["j"].ids) - set(locals_["k"].ids)
    assert len(common) >= 3 and len(only_j) >= 3  # a real split with an overlap
    fused = F.fuse(locals_["k"], [(locals_["j"], T_true["j"])])
    compare_to_central(fused, central)
    assert set(fused.landmarks) == set(locals_["k"].ids) | set(locals_["j"].ids)
    assert fused.merged_with == ("j",)
    np.testing.assert_allclose(fused.T_self_peer["j"], T_true["j"])


def test_fused_close_to_truth_with_estimated_transform(two_robot):
    locals_, central, T_true, robots, lms = two_robot
    al = AL.align_posteriors(locals_["k"], locals_["j"])
    assert al is not None and len(al.inliers) >= 3
    e = al.T_self_peer - T_true["j"]
    e[2] = wrap_angle(e[2])
    assert e @ np.linalg.solve(al.cov, e) < chi2_dist.ppf(0.999, 3)
    fused = F.fuse(locals_["k"], [(locals_["j"], al.T_self_peer)])
    T_w_k = robots["k"]
    for lid, (m, C) in fused.landmarks.items():
        m_world = transform_points(T_w_k, m)
        assert np.hypot(*(m_world - lms[lid])) < 0.5


# ------------------------------------------------------------------------------------------------
# properties

def test_empty_is_identity(two_robot):
    locals_, *_ = two_robot
    k = locals_["k"]
    fused = F.fuse(k, [])
    assert (fused.Omega != k.Omega).nnz == 0 and np.array_equal(fused.xi, k.xi)
    lm = P.landmark_marginals(k)
    for lid, (m, C) in lm.items():
        np.testing.assert_array_equal(fused.landmarks[lid][0], m)
        np.testing.assert_allclose(fused.landmarks[lid][1], C, rtol=1e-12)
    # a peer with an empty map adds its pose and changes nothing else
    empty = P.make("j", "j/start", [], sp.csr_matrix(np.linalg.inv(P0)), np.zeros(3))
    f2 = F.fuse(k, [(empty, np.array([1.0, 2.0, 0.3]))])
    for lid, (m, C) in fused.landmarks.items():
        np.testing.assert_allclose(f2.landmarks[lid][0], m, atol=1e-12)
        np.testing.assert_allclose(f2.landmarks[lid][1], C, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(f2.peer_poses["j"][0], [1.0, 2.0, 0.3], atol=1e-12)


def test_commutative_and_idempotent(three_robot):
    locals_, central, T_true, *_ = three_robot
    peers = [(locals_["j"], T_true["j"]), (locals_["c"], T_true["c"])]
    a = F.fuse(locals_["k"], peers)
    b = F.fuse(locals_["k"], peers[::-1])
    assert (a.Omega != b.Omega).nnz == 0 and np.array_equal(a.xi, b.xi) and np.array_equal(a.mu, b.mu)
    for _ in range(5):  # re-merging the same posteriors changes nothing
        c = F.fuse(locals_["k"], peers)
        assert (c.Omega != a.Omega).nnz == 0 and np.array_equal(c.xi, a.xi)
        assert all(np.array_equal(c.landmarks[i][1], a.landmarks[i][1]) for i in a.landmarks)
    compare_to_central(a, central)


@settings(max_examples=15, deadline=None, derandomize=True)
@given(perm_seed=st.integers(0, 2 ** 31))
def test_commutative_any_order_hypothesis(perm_seed, three_robot):
    locals_, _central, T_true, *_ = three_robot
    peers = [(locals_["j"], T_true["j"]), (locals_["c"], T_true["c"])]
    order = np.random.default_rng(perm_seed).permutation(2)
    a = F.fuse(locals_["k"], peers)
    b = F.fuse(locals_["k"], [peers[i] for i in order])
    assert (a.Omega != b.Omega).nnz == 0 and np.array_equal(a.xi, b.xi)


def test_each_origin_once(two_robot):
    locals_, _c, T_true, *_ = two_robot
    j = (locals_["j"], T_true["j"])
    with pytest.raises(MergeError, match="exactly once"):
        F.fuse(locals_["k"], [j, j])
    with pytest.raises(MergeError, match="exactly once"):
        F.fuse(locals_["k"], [(locals_["k"], np.zeros(3))])


@pytest.mark.parametrize("T", [[1e7, 0.0, 0.0], [float("nan"), 0.0, 0.0], [1.0, 2.0]])
def test_absurd_transform_rejected(two_robot, T):
    locals_, *_ = two_robot
    with pytest.raises(MergeError):
        F.fuse(locals_["k"], [(locals_["j"], T)])


def test_wrong_frame_rejected(two_robot):
    locals_, *_ = two_robot
    bad = P.LocalPosterior(robot="j", frame="k/start", ids=locals_["j"].ids, Omega=locals_["j"].Omega,
                           xi=locals_["j"].xi, mu=locals_["j"].mu)
    with pytest.raises(MergeError, match="frame"):
        F.fuse(locals_["k"], [(bad, np.zeros(3))])


def test_merged_message(two_robot):
    locals_, _c, T_true, *_ = two_robot
    fused = F.fuse(locals_["k"], [(locals_["j"], T_true["j"])])
    msg = F.to_merged_msg(fused, stamp=3.0, bytes_exchanged=P.encoded_size(locals_["j"]))
    back = msgs.decode(msgs.encode(msg), msgs.Merged)
    assert back.merged_with == ["j"] and len(back.landmarks) == len(fused.landmarks)
    assert back.T_self_peer["j"] == pytest.approx(list(T_true["j"]))
    assert back.bytes_exchanged > 0 and set(back.peer_poses) == {"j"}


# ------------------------------------------------------------------------------------------------
# chains: A-B-C, A shares no landmark with C

def exact_alignment(T):
    return AL.Alignment(T_self_peer=np.asarray(T, float), cov=np.eye(3) * 1e-6, inliers=(), outliers=(),
                        chi2={}, n_constraints=3)


def test_chain_reaches_robot_without_common_landmarks(three_robot):
    locals_, central, T_true, robots, lms = three_robot
    assert not set(locals_["k"].ids) & set(locals_["c"].ids)  # k and c share nothing
    assert set(locals_["j"].ids) & set(locals_["c"].ids)
    # exact pairwise transforms -> exact chain -> fused == centralized of all three
    al = {("j", "k"): exact_alignment(between(robots["j"], robots["k"])),
          ("c", "j"): exact_alignment(between(robots["c"], robots["j"]))}
    chains = G.chain_transforms("k", al)
    assert set(chains) == {"j", "c"} and chains["c"].path == ("k", "j", "c")
    for r in ("j", "c"):
        np.testing.assert_allclose(chains[r].T_self_x[:2], T_true[r][:2], atol=1e-12)
        assert abs(wrap_angle(chains[r].T_self_x[2] - T_true[r][2])) < 1e-12
    fused = F.fuse(locals_["k"], [(locals_[r], chains[r].T_self_x) for r in chains])
    assert set(fused.landmarks) >= set(locals_["c"].ids)
    assert sorted(fused.merged_with) == ["c", "j"]
    compare_to_central(fused, central)


def test_chain_from_estimated_pairwise_alignments(three_robot):
    locals_, central, T_true, robots, lms = three_robot
    failures = {}
    al = G.pairwise_alignments(locals_, failures=failures)
    assert ("c", "k") not in al and ("c", "k") in failures
    chains = G.chain_transforms("k", al)
    assert set(chains) == {"j", "c"}
    e = chains["c"].T_self_x - T_true["c"]
    e[2] = wrap_angle(e[2])
    assert e @ np.linalg.solve(chains["c"].cov, e) < chi2_dist.ppf(0.999, 3)
    fused = F.fuse(locals_["k"], [(locals_[r], chains[r].T_self_x) for r in chains])
    for lid, (m, _C) in fused.landmarks.items():
        assert np.hypot(*(transform_points(robots["k"], m) - lms[lid])) < 0.6


def test_chain_covariance_propagation_matches_numeric():
    rng = np.random.default_rng(7)
    T1, T2 = np.array([1.0, 2.0, 0.7]), np.array([-3.0, 0.5, -2.1])
    C1 = np.diag([0.01, 0.02, 0.001])
    C2 = np.diag([0.03, 0.01, 0.002])
    _, C = G.compose_with_cov(T1, C1, T2, C2)
    a = T1 + rng.multivariate_normal(np.zeros(3), C1, size=20000)
    b = T2 + rng.multivariate_normal(np.zeros(3), C2, size=20000)
    ca, sa = np.cos(a[:, 2]), np.sin(a[:, 2])
    # a (+) b, vectorised; checked against se2.compose on the first sample
    s = np.column_stack([a[:, 0] + ca * b[:, 0] - sa * b[:, 1], a[:, 1] + sa * b[:, 0] + ca * b[:, 1],
                         wrap_angle(a[:, 2] + b[:, 2] - compose(T1, T2)[2])])
    np.testing.assert_allclose(s[0, :2], compose(a[0], b[0])[:2], atol=1e-12)
    np.testing.assert_allclose(np.cov(s.T), C, rtol=0.1, atol=2e-4)
    Ti, Ci = G.invert_with_cov(T1, C1)
    back, Cb = G.invert_with_cov(Ti, Ci)
    np.testing.assert_allclose(back, T1, atol=1e-12)
    np.testing.assert_allclose(Cb, C1, atol=1e-12)


def test_finite_infinity_is_only_an_approximation(two_robot):
    """Figure C.1's Omega + F^T C F with a large finite C approaches, but misses, the exact collapse."""
    locals_, central, T_true, *_ = two_robot
    k, j = locals_["k"], locals_["j"]
    exact = F.fuse(k, [(j, T_true["j"])])
    Om_j, xi_j = F.transform_posterior(j, T_true["j"])
    Om = sp.block_diag([k.Omega, Om_j]).toarray()
    xi = np.concatenate([k.xi, xi_j])
    common = [i for i in k.ids if j.has(i)]
    errs = []
    for C in (1e2, 1e4, 1e6):
        Oc = Om.copy()
        for i in common:
            a, b = k.landmark_index(i), k.n + j.landmark_index(i)
            for d in range(2):
                Fr = np.zeros(len(xi))
                Fr[a + d], Fr[b + d] = 1.0, -1.0
                Oc += C * np.abs(Om).max() * np.outer(Fr, Fr)   # Omega + F^T inf F, inf ~ C max|Omega|
        mu = np.linalg.solve(Oc, xi)
        errs.append(max(np.abs(mu[k.landmark_index(i):k.landmark_index(i) + 2] - exact.landmarks[int(i)][0]).max()
                        for i in k.ids))
    assert errs[0] > errs[1] > 1e-12  # converges towards the exact collapse, never reaching it exactly
    compare_to_central(exact, central)


def test_known_initial_pose_mode_world_frames(two_robot):
    """Both posteriors in the world frame: T is the identity, anything else is rejected."""
    locals_, *_ = two_robot
    k, j = locals_["k"], locals_["j"]
    kw = P.make("k", "world", k.ids, k.Omega, k.xi)
    jw = P.make("j", "world", j.ids, j.Omega, j.xi)
    fused = F.fuse(kw, [(jw, np.zeros(3))])
    assert fused.frame == "world" and set(fused.landmarks) == set(k.ids) | set(j.ids)
    with pytest.raises(MergeError, match="identity"):
        F.fuse(kw, [(jw, np.array([1.0, 0.0, 0.0]))])
    with pytest.raises(MergeError, match="identity"):
        F.fuse(kw, [(jw, np.array([0.0, 0.0, 0.01]))])      # a rotation alone is not the identity either


def test_transform_dense_takes_dense_arrays_and_integer_vectors(two_robot):
    locals_, *_ = two_robot
    post = locals_["j"]
    T = np.array([1.5, -0.5, 0.7])
    xi_int = np.round(post.xi).astype(np.int64)
    Od_s, xi_s = F.transform_dense(post.Omega, xi_int.astype(float), T)
    Od_d, xi_d = F.transform_dense(post.Omega.toarray(), xi_int, T)
    np.testing.assert_allclose(Od_d, Od_s, rtol=1e-14, atol=0.0)
    np.testing.assert_allclose(xi_d, xi_s, rtol=1e-14, atol=0.0)
    Om_b, xi_b = F.transform_information(post.Omega, xi_int.astype(float), T)
    np.testing.assert_allclose(Od_d, Om_b.toarray(), rtol=1e-12, atol=1e-9)


def test_fuse_without_marginals_has_the_same_means_and_no_covariances(two_robot):
    locals_, _central, T_true, *_ = two_robot
    full = F.fuse(locals_["k"], [(locals_["j"], T_true["j"])])
    bare = F.fuse(locals_["k"], [(locals_["j"], T_true["j"])], marginals=False)
    assert set(bare.landmarks) == set(full.landmarks)
    for j, (m, C) in bare.landmarks.items():
        np.testing.assert_allclose(m, full.landmarks[j][0], rtol=0, atol=1e-12)
        assert C.shape == (2, 2) and np.isnan(C).all()
    assert bare.pose_cov.shape == (3, 3) and np.isnan(bare.pose_cov).all()
