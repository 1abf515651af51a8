"""merger.packed, the posterior as agents exchange it: exact layout (every value at its place,
rounded to float32 and nothing else), the exact mean, the size target of issue 15, the float64
fallback, and refusal of malformed or hostile packed messages."""

from __future__ import annotations

import zlib

import msgspec
import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given, settings
from hypothesis import strategies as st

from fleetlib import msgs
from fleetlib.errors import MergeError, MessageError
from merger import packed
from merger import posterior as P
from test_posterior import random_posterior


def _f32(A) -> np.ndarray:
    return np.asarray(A.toarray() if sp.issparse(A) else A).astype(np.float32).astype(float)


def _seif_posterior(n: int):
    from robot_agent.bench import two_robot_posteriors

    return two_robot_posteriors(n)[1]


def _check_roundtrip(post, got) -> None:
    assert got.robot == post.robot and got.frame == post.frame
    assert got.version == post.version and got.stamp == post.stamp
    np.testing.assert_array_equal(got.ids, post.ids)
    np.testing.assert_array_equal(got.mu, post.mu)                       # the mean, bit for bit
    # every value of Omega at its place, rounded to float32 and nothing else (both triangles)
    np.testing.assert_array_equal(got.Omega.toarray(), _f32(post.Omega))
    np.testing.assert_allclose(got.xi, got.Omega @ got.mu, rtol=0, atol=1e-12)


@pytest.mark.parametrize("N", [0, 1, 2, 6, 15])
def test_roundtrip_of_random_posteriors_is_float32_rounding_only(N):
    rng = np.random.default_rng(N)
    post = random_posterior(rng, N=N) if N else P.make("tb1", "tb1/start", [], np.eye(3) * 4.0, np.ones(3))
    data, got = packed.pack(post)
    assert msgs.decode(data, msgs.PackedPosterior).dtype == "f4"
    _check_roundtrip(post, got)
    # the receiver decodes the same thing the sender merges with
    again = packed.decode_posterior(data)
    np.testing.assert_array_equal(again.Omega.toarray(), got.Omega.toarray())
    np.testing.assert_array_equal(again.xi, got.xi)


@settings(max_examples=40, deadline=None)
@given(N=st.integers(1, 30), seed=st.integers(0, 2**31 - 1), density=st.floats(0.0, 1.0))
def test_roundtrip_of_any_block_sparsity(N, seed, density):
    """Any block pattern (pose links, landmark links, missing entries inside a block)."""
    rng = np.random.default_rng(seed)
    n = 3 + 2 * N
    A = rng.normal(size=(n, n)) * (rng.random((n, n)) < density)
    Omega = A @ A.T + np.diag(rng.uniform(0.5, 2.0, n))
    Omega[np.abs(Omega) < 0.3] = 0.0                     # holes, some inside blocks
    Omega = 0.5 * (Omega + Omega.T) + n * np.eye(n)      # still symmetric positive definite
    ids = rng.permutation(10 * N)[:N]
    post = P.make("r", "world", ids, Omega, rng.normal(size=n), version=7, stamp=1.5)
    _check_roundtrip(post, packed.roundtrip(post))


def test_seif_map_of_1000_landmarks_fits_150_bytes_per_landmark_and_keeps_its_marginals():
    """Issue 15's wire target on the bench's own map: <= 150 bytes per landmark, against about
    580 for the contract form; the exact mean survives, the covariance moves by rounding only."""
    post = _seif_posterior(1000)
    data, got = packed.pack(post)
    full = msgs.encode(P.to_msg(post))
    assert len(data) / 1000 <= 150.0
    assert len(full) / len(data) > 3.5
    _check_roundtrip(post, got)
    # marginal variances of every state entry within 0.2 % of the full form's (the weakest
    # direction of this Omega has 2e-6 of its diagonal: the mean is sent, never rebuilt)
    S = np.linalg.inv(post.Omega.toarray())
    S2 = np.linalg.inv(got.Omega.toarray())
    ratio = np.diag(S2) / np.diag(S)
    assert 0.998 < ratio.min() and ratio.max() < 1.002
    # the decoded information form carries the sender's mean exactly
    mean = P.Solver(got.Omega).mean(got.xi)
    np.testing.assert_allclose(mean, post.mu, rtol=0, atol=1e-6)


def test_a_map_whose_float32_form_is_singular_travels_in_float64():
    # a landmark pinned only along x + y, and x - y carrying 1e-9 of information: float32
    # rounds the 2x2 block to a singular one
    Omega = np.eye(5)
    Omega[3:, 3:] = [[1.0, 1.0 - 1e-9], [1.0 - 1e-9, 1.0]]
    post = P.make("r", "r/start", [4], Omega, Omega @ np.arange(5.0), mu=np.arange(5.0))
    assert not P.is_positive_definite(sp.csr_matrix(_f32(post.Omega)))[0]
    data, got = packed.pack(post)
    assert msgs.decode(data, msgs.PackedPosterior).dtype == "f8"
    np.testing.assert_array_equal(got.Omega.toarray(), post.Omega.toarray())
    np.testing.assert_array_equal(got.mu, post.mu)


def test_decode_posterior_takes_the_contract_form_too():
    post = random_posterior(np.random.default_rng(3), N=4)
    got = packed.decode_posterior(msgs.encode(P.to_msg(post)))
    np.testing.assert_allclose(got.Omega.toarray(), post.Omega.toarray(), rtol=0, atol=0)
    np.testing.assert_array_equal(got.xi, post.xi)


# ------------------------------------------------------------------ hostile or broken input

def _msg(N=5):
    post = random_posterior(np.random.default_rng(11), N=N)
    return msgs.decode(packed.pack(post)[0], msgs.PackedPosterior)


def _u4(a) -> bytes:
    return packed._pack_array(np.asarray(a), np.dtype("<u4"))


def _refused(m, *words):
    with pytest.raises(MergeError) as e:
        packed.from_packed(m)
    assert all(w in str(e.value) for w in words), str(e.value)


def test_refuses_bad_compressed_arrays():
    m = _msg()
    _refused(msgspec.structs.replace(m, vals=b"not zlib"), "vals", "not zlib")
    # one value short, one value too many
    vals = packed._unpack_array(m.vals, np.dtype("<f4"), _n_vals(m), "vals")
    _refused(msgspec.structs.replace(m, vals=packed._pack_array(vals[:-1], np.dtype("<f4"))), "vals")
    _refused(msgspec.structs.replace(m, vals=packed._pack_array(np.r_[vals, 1.0], np.dtype("<f4"))), "vals")
    # trailing garbage after the zlib stream
    _refused(msgspec.structs.replace(m, mu=m.mu + b"xx"), "mu")


def _n_vals(m) -> int:
    counts = packed._unpack_array(m.counts, np.dtype("<u4"), m.landmarks + 1, "counts")
    return 6 + 3 * m.landmarks + 6 * int(counts[0]) + 4 * (m.links - int(counts[0]))


def test_a_compression_bomb_is_refused_without_expanding_it():
    m = _msg()
    bomb = zlib.compress(b"\0" * (200 * 1024 * 1024))          # 200 MB of zeros in 200 kB
    _refused(msgspec.structs.replace(m, vals=bomb), "vals")
    _refused(msgspec.structs.replace(m, landmarks=10**9), "landmarks")
    _refused(msgspec.structs.replace(m, links=10**9), "links")


def test_refuses_an_impossible_structure():
    m = _msg(N=5)
    nb = m.landmarks + 1
    counts = packed._unpack_array(m.counts, np.dtype("<u4"), nb, "counts").astype(np.int64)
    cols = packed._unpack_array(m.cols, np.dtype("<u4"), m.links, "cols").astype(np.int64)
    assert m.links >= 3
    wrong = counts.copy()
    wrong[0] += 1
    wrong[-2] -= 1 if wrong[-2] else 0
    if wrong.sum() != counts.sum():
        _refused(msgspec.structs.replace(m, counts=_u4(wrong)), "add up")
    row = np.repeat(np.arange(nb), counts)
    left = cols.copy()
    left[-1] = row[-1]                                   # a link on the diagonal block
    _refused(msgspec.structs.replace(m, cols=_u4(left)), "right of its row")
    out = cols.copy()
    out[-1] = nb                                         # beyond the last block
    _refused(msgspec.structs.replace(m, cols=_u4(out)), "out of range")
    k = int(np.flatnonzero(counts >= 2)[0])              # a row with two links: duplicate them
    first = int(counts[:k].sum())
    dup = cols.copy()
    dup[first + 1] = dup[first]
    _refused(msgspec.structs.replace(m, cols=_u4(dup)), "rise")
    _refused(msgspec.structs.replace(m, dtype="f2"), "dtype")


def test_refuses_non_finite_and_indefinite_values():
    m = _msg()
    vals = packed._unpack_array(m.vals, np.dtype("<f4"), _n_vals(m), "vals").copy()
    nan = vals.copy()
    nan[4] = np.nan
    _refused(msgspec.structs.replace(m, vals=packed._pack_array(nan, np.dtype("<f4"))), "non-finite")
    neg = vals.copy()
    neg[6] = -abs(neg[6]) - 1e3                          # a landmark's diagonal made negative
    _refused(msgspec.structs.replace(m, vals=packed._pack_array(neg, np.dtype("<f4"))), "positive definite")
    mu = packed._unpack_array(m.mu, np.dtype("<f8"), 3 + 2 * m.landmarks, "mu").copy()
    mu[0] = np.inf
    _refused(msgspec.structs.replace(m, mu=packed._pack_array(mu, np.dtype("<f8"))), "non-finite")


def test_a_message_of_another_schema_is_a_message_error():
    with pytest.raises(MessageError):
        packed.decode_posterior(msgs.encode(msgs.CmdVel(linear=0.0, angular=0.0)))
