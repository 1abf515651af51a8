"""LocalPosterior: wire form (sparse triplets), round trip, and rejection of hostile input."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import scipy.sparse as sp

from testkit import ROOT

from fleetlib import msgs
from fleetlib.errors import MergeError
from merger import posterior as P


def random_posterior(rng, robot="tb1", N=6, frame=None, active=3):
    """A SEIF-like sparse SPD posterior: a chain of landmarks, the robot linked to a few."""
    n = 3 + 2 * N
    rows = []
    for k in range(N):  # each landmark: an anchor-ish factor to the next landmark
        i = 3 + 2 * k
        j = 3 + 2 * ((k + 1) % N) if N > 1 else 0
        for d in range(2):
            r = np.zeros(n)
            r[i + d] = 1.0
            r[j + d] -= 0.7
            rows.append(r)
    for k in range(min(active, N)):  # robot - active landmark links
        i = 3 + 2 * k
        for d in range(2):
            r = np.zeros(n)
            r[i + d] = 1.0
            r[d] = -1.0
            r[2] = rng.normal()
            rows.append(r)
    B = np.array(rows) * rng.uniform(1.0, 3.0, size=(len(rows), 1))
    Omega = B.T @ B + np.diag(rng.uniform(0.1, 0.5, n))
    Omega[np.abs(Omega) < 1e-15] = 0.0
    mu = rng.normal(0, 5, n)
    ids = rng.choice(1000, size=N, replace=False)
    return P.make(robot, frame or f"{robot}/start", ids, sp.csr_matrix(Omega), Omega @ mu, mu=mu,
                  version=3, stamp=12.5)


def test_core_imports_no_zenoh():
    """The pure cores of the merger and the agent import with zenoh unavailable (a fresh
    interpreter, so that nothing imported earlier by the test session hides an import)."""
    code = ("import sys; sys.modules['zenoh'] = None\n"
            "import merger.align, merger.fusion, merger.graph, merger.posterior, merger.exchange\n"
            "import robot_agent.seif, robot_agent.core, robot_agent.sparsification, robot_agent.checkpoint\n"
            "import robot_agent.models, robot_agent.gating, robot_agent.eif, robot_agent.ekf, robot_agent.detect\n"
            "import robot_agent.behaviour, robot_agent.simworld\n"
            "import fleetlib.config, fleetlib.keys, fleetlib.msgs, fleetlib.se2, fleetlib.constants\n")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert p.returncode == 0, p.stderr


def test_round_trip_exact():
    rng = np.random.default_rng(0)
    post = random_posterior(rng)
    back = P.from_msg(msgs.decode(msgs.encode(P.to_msg(post)), msgs.Posterior))
    assert back.robot == post.robot and back.frame == post.frame
    assert back.version == post.version and back.stamp == post.stamp
    assert np.array_equal(back.ids, post.ids)
    assert np.array_equal(back.xi, post.xi) and np.array_equal(back.mu, post.mu)
    assert (back.Omega != post.Omega).nnz == 0


def test_omega_travels_as_sparse_triplets():
    rng = np.random.default_rng(1)
    post = random_posterior(rng, N=150, active=4)
    msg = P.to_msg(post)
    nnz = post.Omega.nnz
    n = post.n
    # upper triangle only: (nnz + n) / 2 triplets, far below n^2
    assert len(msg.omega.rows) == (nnz + np.count_nonzero(post.Omega.diagonal())) // 2
    assert len(msg.omega.rows) < 0.05 * n * n
    assert all(r <= c for r, c in zip(msg.omega.rows, msg.omega.cols))
    assert msg.omega.shape == [n, n]
    size = P.encoded_size(post)
    assert size == len(msgs.encode(msg))
    assert size < 9 * 3 * n * n / 20  # much smaller than a dense float64 matrix would be


def test_full_form_accepted_and_checked():
    rng = np.random.default_rng(2)
    post = random_posterior(rng)
    msg = P.to_msg(post)
    C = post.Omega.tocoo()
    msg.omega = msgs.SparseMatrix(rows=C.row.tolist(), cols=C.col.tolist(), vals=C.data.tolist(),
                                  shape=[post.n, post.n])
    back = P.from_msg(msg)
    assert abs(back.Omega - post.Omega).max() == 0.0


def test_large_posterior_uses_sparse_pd_check():
    rng = np.random.default_rng(3)
    post = random_posterior(rng, N=300)
    assert post.n > P.DENSE_PD_MAX_N
    ok, method = P.is_positive_definite(post.Omega)
    assert ok and "sparse" in method
    bad = post.Omega.tolil()
    bad[5, 5] = -50.0
    ok, method = P.is_positive_definite(sp.csr_matrix(bad))
    assert not ok


def _full(msg, Omega):
    C = sp.coo_matrix(Omega)
    msg.omega = msgs.SparseMatrix(rows=C.row.tolist(), cols=C.col.tolist(), vals=C.data.tolist(),
                                  shape=list(Omega.shape))
    return msg


def hostile(kind, rng):
    post = random_posterior(rng)
    msg = P.to_msg(post)
    n = post.n
    D = post.Omega.toarray()
    if kind == "nan_xi":
        msg.xi[4] = float("nan")
    elif kind == "inf_mu":
        msg.mu[0] = float("inf")
    elif kind == "nan_omega":
        msg.omega.vals[2] = float("nan")
    elif kind == "duplicate_ids":
        msg.ids[1] = msg.ids[0]
    elif kind == "negative_id":
        msg.ids[0] = -3
    elif kind == "short_xi":
        msg.xi = msg.xi[:-1]
    elif kind == "wrong_shape":
        msg.omega.shape = [n + 2, n + 2]
    elif kind == "ids_vs_omega":
        msg.ids = msg.ids[:-1]
        msg.omega.shape = None
    elif kind == "index_out_of_range":
        msg.omega.rows[0] = n + 5
    elif kind == "duplicate_triplet":
        msg.omega.rows.append(msg.omega.rows[0])
        msg.omega.cols.append(msg.omega.cols[0])
        msg.omega.vals.append(1.0)
    elif kind == "asymmetric":
        D[0, 5] += 0.5
        _full(msg, D)
    elif kind == "indefinite":
        D[3, 3] = -D[3, 3]
        _full(msg, D)
    elif kind == "singular":
        D[:, 4] = 0.0
        D[4, :] = 0.0
        _full(msg, D)
    elif kind == "absurd_mean":
        msg.mu[3] = 5e6
    elif kind == "wrong_frame":
        msg.frame = "tb9/start"
    elif kind == "empty_robot":
        msg.robot = ""
    else:
        raise AssertionError(kind)
    return msg


KINDS = {
    "nan_xi": "non-finite", "inf_mu": "non-finite", "nan_omega": "non-finite",
    "duplicate_ids": "duplicate landmark ids", "negative_id": "negative", "short_xi": "entries",
    "wrong_shape": "shape", "ids_vs_omega": "entries", "index_out_of_range": "out of range",
    "duplicate_triplet": "duplicate triplets", "asymmetric": "asymmetric",
    "indefinite": "not positive definite", "singular": "not positive definite",
    "absurd_mean": "absurd", "wrong_frame": "frame", "empty_robot": "empty robot name",
}


@pytest.mark.parametrize("kind", sorted(KINDS))
def test_hostile_posterior_rejected_with_reason(kind):
    msg = hostile(kind, np.random.default_rng(10))
    with pytest.raises(MergeError) as ei:
        P.from_msg(msg)
    assert KINDS[kind] in str(ei.value)


def test_hostile_bytes_rejected_by_decode_or_merge():
    """Through the wire: either msgs.decode (MessageError) or from_msg (MergeError) rejects."""
    from fleetlib.errors import MrslamError
    for kind in sorted(KINDS):
        data = msgs.encode(hostile(kind, np.random.default_rng(11)))
        with pytest.raises(MrslamError):
            P.from_msg(msgs.decode(data, msgs.Posterior))


def test_world_frame_accepted_and_mu_may_be_approximate():
    rng = np.random.default_rng(4)
    post = random_posterior(rng, frame="world")
    msg = P.to_msg(post)
    msg.mu = [v + 0.3 for v in msg.mu]  # SEIF's amortized mean is approximate: allowed
    back = P.from_msg(msg)
    assert back.frame == "world"


def test_marginals_match_dense_inverse():
    rng = np.random.default_rng(5)
    post = random_posterior(rng, N=8)
    Sigma = np.linalg.inv(post.Omega.toarray())
    mu = Sigma @ post.xi
    lm = P.landmark_marginals(post)
    for j, (m, C) in lm.items():
        s = post.landmark_index(j)
        np.testing.assert_allclose(m, mu[s:s + 2], rtol=0, atol=1e-10)
        np.testing.assert_allclose(C, Sigma[s:s + 2, s:s + 2], rtol=1e-10, atol=1e-12)
    pm, pc = P.pose_marginal(post)
    np.testing.assert_allclose(pc, Sigma[:3, :3], rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(pm, mu[:3], atol=1e-10)


@pytest.mark.parametrize("dense_max", [0, 10_000])
def test_solver_dense_and_sparse_paths_agree(dense_max, monkeypatch):
    """Below posterior.DENSE_MAX the Solver factors dense (Cholesky), above it sparse (LU):
    one mean and one set of marginals either way; a matrix that is not positive definite
    falls back to the sparse LU instead of failing."""
    monkeypatch.setattr(P, "DENSE_MAX", dense_max)
    rng = np.random.default_rng(8)
    post = random_posterior(rng, N=30)
    Sigma = np.linalg.inv(post.Omega.toarray())
    s = P.Solver(post.Omega)
    assert (s.cho is not None) == (dense_max > 0)
    np.testing.assert_allclose(s.mean(post.xi), Sigma @ post.xi, rtol=0, atol=1e-9)
    starts = [0] + [post.landmark_index(j) for j in post.ids[::3]]
    for few in (starts[:2], starts):            # a few blocks (column solves) and many (the inverse)
        sizes = [3 if k == 0 else 2 for k in few]
        for (k, n), C in zip(zip(few, sizes), s.marginals(few, sizes)):
            np.testing.assert_allclose(C, Sigma[k:k + n, k:k + n], rtol=1e-9, atol=1e-12)
    indefinite = sp.csr_matrix(np.diag([1.0, -1.0, 2.0]))
    s = P.Solver(indefinite)
    assert s.cho is None and np.allclose(s.solve(np.ones(3)), [1.0, -1.0, 0.5])
