"""merger.posterior's public API in detail (written from its surviving mutants): what a
LocalPosterior normalises, what make() defaults to and computes, every rejection with the
peer's name and the reason, the full and upper wire forms, and both positive-definiteness
paths (dense eigenvalues up to 500 variables, sparse LDL^T pivots above)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from fleetlib import msgs
from fleetlib.errors import MergeError
from merger import posterior as P


def spd(n: int, rng, scale: float = 1.0, density: float = 0.0) -> np.ndarray:
    """A well-conditioned SPD matrix (a chain plus optional random couplings)."""
    A = np.eye(n) * 4.0
    for i in range(n - 1):
        A[i, i + 1] = A[i + 1, i] = -1.0
    if density:
        for _ in range(int(density * n)):
            i, j = rng.integers(0, n, 2)
            if i != j:
                A[i, j] = A[j, i] = A[i, j] + 0.2
                A[i, i] += 0.2
                A[j, j] += 0.2
    return A * scale


def post_of(n_lm=2, robot="r2", frame=None, rng=None, **kw):
    rng = rng or np.random.default_rng(0)
    n = 3 + 2 * n_lm
    Omega = spd(n, rng)
    mu = rng.normal(0, 2, n)
    return P.make(robot, frame or f"{robot}/start", list(range(10, 10 + n_lm)), Omega, Omega @ mu, mu=mu, **kw)


# ------------------------------------------------------------------------------ LocalPosterior

def test_a_local_posterior_normalises_its_arrays():
    Omega = np.eye(7, dtype=np.int64) * 2
    post = P.LocalPosterior(robot="r", frame="r/start", ids=[[4.0], [9.0]], Omega=Omega,
                            xi=np.ones((7, 1), dtype=np.int64), mu=[[0]] * 7)
    assert post.ids.dtype == np.int64 and post.ids.shape == (2,) and post.ids.tolist() == [4, 9]
    assert isinstance(post.xi, np.ndarray) and post.xi.dtype == float and post.xi.shape == (7,)
    assert isinstance(post.mu, np.ndarray) and post.mu.dtype == float and post.mu.shape == (7,)
    assert sp.isspmatrix_csr(post.Omega) and post.Omega.dtype == float
    assert post.n == 7 and post.landmark_index(9) == 5 and post.landmark_index(np.int64(4)) == 3
    assert post.has(4) and post.has(np.int32(9)) and not post.has(5)
    with pytest.raises(KeyError):
        post.landmark_index(5)


# ------------------------------------------------------------------------------ make

def test_make_defaults_and_the_exact_mean():
    rng = np.random.default_rng(1)
    Omega = spd(7, rng)
    xi = rng.normal(size=7)
    post = P.make("r", "r/start", [1, 2], Omega, xi)
    assert post.version == 0 and post.stamp == 0.0
    np.testing.assert_allclose(post.mu, np.linalg.solve(Omega, xi), rtol=1e-12)   # mu = Omega^-1 xi
    np.testing.assert_array_equal(post.Omega.toarray(), Omega)                      # symmetric: kept as is
    given = rng.normal(size=7)
    kept = P.make("r", "r/start", [1, 2], Omega.astype(np.int64), xi.tolist(), mu=given, version=4, stamp=2.5)
    np.testing.assert_array_equal(kept.mu, given)                                   # a given mean is kept
    assert kept.version == 4 and kept.stamp == 2.5 and kept.xi.dtype == float


def test_make_symmetrises_and_validates_unless_told_not_to():
    Omega = spd(5, np.random.default_rng(2))
    skew = Omega.copy()
    skew[0, 1] += 0.4                                                               # asymmetric input
    post = P.make("r", "world", [3], skew, np.zeros(5))
    np.testing.assert_allclose(post.Omega.toarray(), 0.5 * (skew + skew.T), rtol=0, atol=1e-15)
    bad_xi = np.zeros(5)
    bad_xi[2] = np.nan
    with pytest.raises(MergeError, match="non-finite"):
        P.make("r", "world", [3], Omega, bad_xi)
    unchecked = P.make("r", "world", [3], Omega, bad_xi, mu=np.zeros(5), check=False)
    assert np.isnan(unchecked.xi[2])


# ------------------------------------------------------------------------------ validate

def _rejects(post_or_msg, *needles):
    with pytest.raises(MergeError) as ei:
        if isinstance(post_or_msg, msgs.Posterior):
            P.from_msg(post_or_msg)
        else:
            P.validate(post_or_msg)
    text = str(ei.value)
    for needle in needles:
        assert needle in text, (needle, text)
    return text


def _raw(robot="r2", frame=None, ids=(10, 11), Omega=None, xi=None, mu=None, stamp=0.0):
    n = 3 + 2 * len(ids)
    Omega = spd(n, np.random.default_rng(3)) if Omega is None else Omega
    return P.LocalPosterior(robot=robot, frame=frame or f"{robot}/start", ids=list(ids), Omega=sp.csr_matrix(Omega),
                            xi=np.zeros(n) if xi is None else xi, mu=np.zeros(n) if mu is None else mu, stamp=stamp)


def test_every_rejection_names_the_peer_and_the_reason():
    assert _rejects(_raw(robot=""), "posterior: empty robot name") == "posterior: empty robot name"
    _rejects(_raw(ids=(3, 5, 3, 7)), "posterior of 'r2': duplicate landmark ids [3]")
    _rejects(_raw(ids=(3, 5, 3, 5, 3)), "duplicate landmark ids [3, 5]")
    _rejects(_raw(ids=(10, 11), Omega=spd(5, None)), "posterior of 'r2': Omega is (5, 5), expected (7, 7) for 2 landmarks")
    _rejects(_raw(mu=np.zeros(6)), "posterior of 'r2': xi/mu have 7/6 entries, expected 7")
    _rejects(_raw(xi=np.zeros(8)), "xi/mu have 8/7 entries")
    _rejects(_raw(stamp=float("nan")), "posterior of 'r2': non-finite stamp")
    _rejects(_raw(Omega=sp.csr_matrix((7, 7))), "posterior of 'r2': Omega is zero")
    _rejects(_raw(Omega=np.zeros((7, 7))), "Omega is zero")
    _rejects(_raw(frame="r3/start"), "frame 'r3/start'")


def test_absurd_means_start_beyond_a_million_metres():
    ok = np.zeros(7)
    ok[3] = P.MAX_ABS_MEAN_M
    P.validate(_raw(mu=ok))
    ok[3] = -np.nextafter(P.MAX_ABS_MEAN_M, np.inf)
    _rejects(_raw(mu=ok), "absurd mean")


def test_asymmetry_is_relative_to_the_matrix_scale():
    big = spd(7, None, scale=1e4)
    near = big.copy()
    near[0, 1] += 1e-7                                                             # 1e-11 relative: accepted
    P.validate(_raw(Omega=near))
    small = spd(7, None, scale=10.0)
    small[0, 1] += 0.5                                                              # 0.5 / 40 = 0.0125 relative
    text = _rejects(_raw(Omega=small), "asymmetric")
    assert "0.5 relative" not in text and "0.0125 relative" in text, text


# ------------------------------------------------------------------------------ wire forms

def test_entries_equal_to_one_and_explicit_zeros_on_the_wire():
    Omega = np.eye(7)                                                               # every value exactly 1.0
    Omega[0, 3] = Omega[3, 0] = 0.25
    A = sp.csr_matrix(Omega)
    A[1, 2] = 0.0                                                                   # an explicitly stored zero
    A[2, 1] = 0.0
    post = P.make("r", "world", [1, 2], A, np.arange(7.0))
    msg = P.to_msg(post)
    assert (1, 2) not in zip(msg.omega.rows, msg.omega.cols)                       # zeros do not travel
    assert len(msg.omega.rows) == 8                                                # 7 diagonal ones + (0, 3)
    back = P.from_msg(msgs.decode(msgs.encode(msg), msgs.Posterior))
    np.testing.assert_array_equal(back.Omega.toarray(), Omega)


def test_the_full_form_keeps_every_field_and_is_stored_exactly_symmetric():
    post = post_of(3, version=7, stamp=4.25)
    msg = P.to_msg(post)
    D = post.Omega.toarray()
    D[0, 1] *= 1 + 1e-12                                                            # within the tolerance
    C = sp.coo_matrix(D)
    msg.omega = msgs.SparseMatrix(rows=C.row.tolist(), cols=C.col.tolist(), vals=C.data.tolist(), shape=[post.n, post.n])
    back = P.from_msg(msg)
    assert (back.Omega != back.Omega.T).nnz == 0                                  # the symmetric part is stored
    np.testing.assert_allclose(back.Omega.toarray(), 0.5 * (D + D.T), rtol=0, atol=0)
    assert back.robot == post.robot and back.frame == post.frame and back.version == 7 and back.stamp == 4.25
    np.testing.assert_array_equal(back.xi, post.xi)
    np.testing.assert_array_equal(back.mu, post.mu)
    np.testing.assert_array_equal(back.ids, post.ids)


@pytest.mark.parametrize("where", ["row", "col"])
def test_indices_at_n_or_negative_are_out_of_range(where):
    for bad in (None, -1):
        msg = P.to_msg(post_of(2))
        n = 7
        k = msg.omega.rows.index(0)
        if where == "row":
            msg.omega.rows[k] = n if bad is None else -1
        else:
            msg.omega.cols[k] = n if bad is None else -1
        _rejects(msg, "posterior of 'r2': omega index out of range for n = 7")


def test_a_variable_without_any_entry_is_rejected_as_singular_not_misshapen():
    post = post_of(2)
    D = post.Omega.toarray()
    D[6, :] = D[:, 6] = 0.0                                                         # the last variable: nothing
    msg = P.to_msg(P.make("r2", "r2/start", post.ids, D, post.xi, mu=post.mu, check=False))
    _rejects(msg, "posterior of 'r2'", "not positive definite")


def test_from_msg_rejections_name_the_peer():
    msg = P.to_msg(post_of(2))
    msg.omega.vals = msg.omega.vals[:-1]
    _rejects(msg, "posterior of 'r2': omega rows, cols and vals differ in length")
    msg = P.to_msg(post_of(2))
    msg.mu = msg.mu[:-1]
    _rejects(msg, "posterior of 'r2'", "entries")


# ------------------------------------------------------------------------------ positive definiteness

def test_dense_check_is_relative_to_the_largest_eigenvalue():
    assert P.is_positive_definite(sp.csr_matrix(np.diag([1e-14, 1.0, 1e6]))) == (False, "dense eigvalsh")
    tiny = sp.csr_matrix(np.diag([1e-17, 1e-3, 2e-3]))                              # tiny units, well conditioned
    assert P.is_positive_definite(tiny) == (True, "dense eigvalsh")
    assert P.is_positive_definite(sp.csr_matrix(np.diag([1.0, -1e-9, 2.0])))[0] is False


SPARSE = "sparse LU (symmetric pivoting)"


def _big(rng, scale=1.0):
    n = P.DENSE_PD_MAX_N + 3
    return sp.csr_matrix(spd(n, rng, scale=scale, density=0.5))


def test_sparse_check_accepts_spd_matrices_of_any_scale():
    rng = np.random.default_rng(4)
    for scale in (1.0, 1e-3, 1e5):
        assert P.is_positive_definite(_big(rng, scale)) == (True, SPARSE)


def test_sparse_check_rejects_indefinite_singular_and_pivoting_matrices():
    rng = np.random.default_rng(5)
    A = _big(rng).tolil()
    A[7, 7] = -3.0
    assert P.is_positive_definite(sp.csr_matrix(A)) == (False, SPARSE)              # a negative pivot
    S = _big(rng).tolil()
    S[9, :] = 0.0
    S[:, 9] = 0.0
    assert P.is_positive_definite(sp.csr_matrix(S)) == (False, SPARSE)              # exactly singular
    n = P.DENSE_PD_MAX_N + 3
    Z = sp.lil_matrix((n, n))
    for i in range(0, n - 1, 2):                                                    # [[0, 1], [1, 0]] blocks:
        Z[i, i + 1] = Z[i + 1, i] = 1.0                                             # symmetric, indefinite,
    Z[n - 1, n - 1] = 1.0                                                           # zero diagonal
    assert P.is_positive_definite(sp.csr_matrix(Z)) == (False, SPARSE)


# ------------------------------------------------------------------------------ solves

def test_marginals_of_some_landmarks_only_and_in_chunks():
    post = post_of(5)
    Sigma = np.linalg.inv(post.Omega.toarray())
    some = P.landmark_marginals(post, [12, 10])
    assert list(some) == [12, 10]
    for j, (_m, C) in some.items():
        s = post.landmark_index(j)
        np.testing.assert_allclose(C, Sigma[s:s + 2, s:s + 2], rtol=1e-10)
    solver = P.Solver(post.Omega)
    a = solver.marginals([0, 3, 7], [3, 2, 2])
    b = solver.marginals([0, 3, 7], [3, 2, 2], chunk_cols=1)
    for x, y in zip(a, b):
        np.testing.assert_allclose(x, y, rtol=1e-12)


def test_a_singular_information_matrix_is_a_merge_error():
    with pytest.raises(MergeError, match="information matrix is singular"):
        P.Solver(sp.csr_matrix(np.diag([1.0, 0.0, 2.0])))


def test_a_variable_without_any_entry_in_the_full_form_is_rejected_as_singular():
    """The same in the full form (both triangles on the wire): the matrix keeps its n x n shape
    even when the last variable has no entry at all."""
    post = post_of(2)
    D = post.Omega.toarray()
    D[6, :] = D[:, 6] = 0.0
    C = sp.coo_matrix(D)
    assert np.any(C.row > C.col)
    msg = msgs.Posterior(stamp=0.0, frame="r2/start", ids=[int(i) for i in post.ids], robot="r2",
                         omega=msgs.SparseMatrix(rows=C.row.tolist(), cols=C.col.tolist(), vals=C.data.tolist()),
                         xi=post.xi.tolist(), mu=post.mu.tolist())
    _rejects(msg, "posterior of 'r2'", "not positive definite")


def test_the_solver_takes_a_dense_array_or_a_sparse_matrix():
    post = post_of(3)
    D = post.Omega.toarray()
    for Omega in (D, post.Omega):
        s = P.Solver(Omega)
        np.testing.assert_allclose(s.mean(post.xi), np.linalg.solve(D, post.xi), rtol=1e-12)
