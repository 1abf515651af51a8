"""A robot's local SEIF posterior as arrays, its wire form, and its validation.

Pure core: numpy/scipy only, no I/O. Book symbols (Thrun, Burgard & Fox, *Probabilistic
Robotics*, ch. 12): ``Omega`` is the information matrix, ``xi`` the information vector,
``mu`` the (approximate) mean, with ``Omega mu ~= xi`` (R is motion noise, Q is measurement
noise; neither appears here).

State order (docs/seif.md, notation; no landmark signatures):
``[x, y, theta, m_1x, m_1y, m_2x, m_2y, ...]``, n = 3 + 2N, landmark k of ``ids`` at
``3 + 2k``.

Wire form (``fleetlib.msgs.Posterior``): ``Omega`` travels as sparse triplets of its upper
triangle (``r <= c``), so the triplet count is the number of structural nonzeros on or above
the diagonal, never n^2. ``from_msg`` also accepts the full (both triangles) form; it then
checks symmetry. Any structurally strict-lower entry means "full form".

Validation (``validate``) rejects, with a ``MergeError`` naming the reason: non-finite
numbers, duplicate or negative ids, inconsistent sizes, a frame that is neither ``world``
nor ``<robot>/start``, asymmetric ``Omega`` (relative tolerance), an ``Omega`` that is not
positive definite, and absurd means (|mu| > 1e6 m). ``mu`` need not equal ``Omega^-1 xi``
(SEIF's amortized mean is approximate). Positive definiteness: for n <= 500 a dense
``eigvalsh`` (smallest eigenvalue > n * eps * largest); above that a sparse LU with
symmetric (diagonal) pivoting, ``splu(..., diag_pivot_thresh=0, SymmetricMode)``: with
P A P^T = L U and no off-diagonal pivots, diag(U) is the pivot sequence of an LDL^T
factorization, all positive iff A is positive definite.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.linalg as sla
import scipy.sparse.linalg as spla

from fleetlib import msgs
from fleetlib.errors import MergeError

MAX_ABS_MEAN_M = 1.0e6
SYMMETRY_RTOL = 1.0e-9
DENSE_PD_MAX_N = 500


@dataclass(frozen=True, eq=False)
class LocalPosterior:
    """One robot's posterior in its own frame (information form plus approximate mean)."""

    robot: str
    frame: str
    ids: np.ndarray
    Omega: sp.csr_matrix
    xi: np.ndarray
    mu: np.ndarray
    version: int = 0
    stamp: float = 0.0
    # world-frame maps: (start x, start y, heading variance) with which the robot's start pose
    # pins the map's heading (robot_agent.anchoring), or None
    anchor: tuple | None = None
    _index: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "ids", np.asarray(self.ids, dtype=np.int64).reshape(-1))
        object.__setattr__(self, "xi", np.asarray(self.xi, dtype=float).reshape(-1))
        object.__setattr__(self, "mu", np.asarray(self.mu, dtype=float).reshape(-1))
        object.__setattr__(self, "Omega", sp.csr_matrix(self.Omega, dtype=float))
        self._index.clear()
        self._index.update({int(j): 3 + 2 * k for k, j in enumerate(self.ids)})

    @property
    def n(self) -> int:
        return 3 + 2 * len(self.ids)

    def landmark_index(self, landmark_id: int) -> int:
        """First state index of landmark ``landmark_id`` (KeyError if absent)."""
        return self._index[int(landmark_id)]

    def has(self, landmark_id: int) -> bool:
        return int(landmark_id) in self._index


def default_frame(robot: str) -> str:
    return f"{robot}/start"


def check_frame(robot: str, frame: str) -> None:
    """A posterior's frame must be ``world`` or ``<robot>/start``."""
    if frame not in ("world", default_frame(robot)):
        raise MergeError(f"posterior of {robot!r}: frame {frame!r} is neither 'world' nor '{robot}/start'")


def is_positive_definite(Omega: sp.spmatrix) -> tuple[bool, str]:
    """(is PD, method used). Omega must already be symmetric."""
    n = Omega.shape[0]
    if n <= DENSE_PD_MAX_N:
        ev = np.linalg.eigvalsh(Omega.toarray())
        ok = bool(ev[0] > n * np.finfo(float).eps * max(abs(ev[-1]), 1e-300) and ev[0] > 0.0)
        return ok, "dense eigvalsh"
    try:
        lu = spla.splu(sp.csc_matrix(Omega), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                       options={"SymmetricMode": True})
    except RuntimeError:  # exactly singular
        return False, "sparse LU (symmetric pivoting)"
    if not np.array_equal(lu.perm_r, lu.perm_c):
        # An off-diagonal pivot was taken: an SPD matrix never needs one.
        return False, "sparse LU (symmetric pivoting)"
    d = lu.U.diagonal()
    return bool(np.all(d > 0.0)), "sparse LU (symmetric pivoting)"


def validate(post: LocalPosterior) -> LocalPosterior:
    """Raise MergeError with a reason if ``post`` is not a usable posterior; return it."""
    who = f"posterior of {post.robot!r}"
    if not post.robot:
        raise MergeError("posterior: empty robot name")
    check_frame(post.robot, post.frame)
    ids = post.ids
    if np.any(ids < 0):
        raise MergeError(f"{who}: negative landmark id")
    if len(np.unique(ids)) != len(ids):
        dup = sorted({int(i) for i in ids if np.count_nonzero(ids == i) > 1})
        raise MergeError(f"{who}: duplicate landmark ids {dup}")
    n = post.n
    if post.Omega.shape != (n, n):
        raise MergeError(f"{who}: Omega is {post.Omega.shape}, expected {(n, n)} for {len(ids)} landmarks")
    if post.xi.shape != (n,) or post.mu.shape != (n,):
        raise MergeError(f"{who}: xi/mu have {post.xi.size}/{post.mu.size} entries, expected {n}")
    if not (np.all(np.isfinite(post.Omega.data)) and np.all(np.isfinite(post.xi))
            and np.all(np.isfinite(post.mu))):
        raise MergeError(f"{who}: non-finite number (NaN or inf) in Omega, xi or mu")
    if not math.isfinite(post.stamp):
        raise MergeError(f"{who}: non-finite stamp")
    if post.anchor is not None:
        a = post.anchor
        if (len(a) != 3 or not all(math.isfinite(float(x)) for x in a) or float(a[2]) < 0.0
                or max(abs(float(a[0])), abs(float(a[1]))) > MAX_ABS_MEAN_M):
            raise MergeError(f"{who}: anchor must be (x, y, heading variance >= 0), finite, got {list(a)}")
        if post.frame != "world":
            raise MergeError(f"{who}: an anchor is for a world-frame map, this one is in {post.frame!r}")
    if np.max(np.abs(post.mu), initial=0.0) > MAX_ABS_MEAN_M:
        raise MergeError(f"{who}: absurd mean, |mu| = {np.max(np.abs(post.mu)):.3g} > {MAX_ABS_MEAN_M:g} m")
    scale = np.max(np.abs(post.Omega.data), initial=0.0)
    if scale == 0.0:
        raise MergeError(f"{who}: Omega is zero (not positive definite)")
    asym = np.max(np.abs((post.Omega - post.Omega.T).data), initial=0.0)
    if asym > SYMMETRY_RTOL * scale:
        raise MergeError(f"{who}: Omega is asymmetric (max |Omega - Omega^T| = {asym:.3g}, "
                         f"{asym / scale:.3g} relative > {SYMMETRY_RTOL:g})")
    ok, method = is_positive_definite(post.Omega)
    if not ok:
        raise MergeError(f"{who}: Omega is not positive definite ({method})")
    return post


def make(robot: str, frame: str, ids, Omega, xi, mu=None, version: int = 0,
         stamp: float = 0.0, check: bool = True, anchor=None) -> LocalPosterior:
    """Build (and by default validate) a posterior; ``mu`` defaults to the exact Omega^-1 xi."""
    Omega = sp.csr_matrix(Omega, dtype=float)
    Omega = sp.csr_matrix(0.5 * (Omega + Omega.T))  # symmetrize
    xi = np.asarray(xi, dtype=float)
    if mu is None:
        mu = spla.splu(sp.csc_matrix(Omega)).solve(xi)  # mu = Omega^-1 xi
    post = LocalPosterior(robot=robot, frame=frame, ids=np.asarray(ids, dtype=np.int64), Omega=Omega,
                          xi=xi, mu=np.asarray(mu, dtype=float), version=int(version), stamp=float(stamp),
                          anchor=None if anchor is None else tuple(float(x) for x in anchor))
    return validate(post) if check else post


def to_msg(post: LocalPosterior) -> msgs.Posterior:
    """Wire form: Omega as upper-triangle sparse triplets (r <= c) with its shape."""
    U = sp.triu(post.Omega, format="coo")
    U.sum_duplicates()
    keep = U.data != 0.0
    omega = msgs.SparseMatrix(rows=U.row[keep].tolist(), cols=U.col[keep].tolist(),
                              vals=U.data[keep].tolist(), shape=[post.n, post.n])
    return msgs.Posterior(stamp=float(post.stamp), frame=post.frame, ids=[int(i) for i in post.ids],
                          omega=omega, xi=post.xi.tolist(), mu=post.mu.tolist(), robot=post.robot,
                          version=int(post.version),
                          anchor=None if post.anchor is None else [float(x) for x in post.anchor])


def from_msg(msg: msgs.Posterior) -> LocalPosterior:
    """Decode and validate a peer's posterior; MergeError with a reason on anything wrong."""
    who = f"posterior of {msg.robot!r}"
    n = 3 + 2 * len(msg.ids)
    o = msg.omega
    if o.shape is not None and list(o.shape) != [n, n]:
        raise MergeError(f"{who}: omega shape {o.shape} does not match {n}x{n} for {len(msg.ids)} landmarks")
    if not (len(o.rows) == len(o.cols) == len(o.vals)):
        raise MergeError(f"{who}: omega rows, cols and vals differ in length")
    if len(msg.xi) != n or len(msg.mu) != n:
        raise MergeError(f"{who}: xi/mu have {len(msg.xi)}/{len(msg.mu)} entries, expected {n}")
    rows = np.asarray(o.rows, dtype=np.int64)
    cols = np.asarray(o.cols, dtype=np.int64)
    vals = np.asarray(o.vals, dtype=float)
    if rows.size and (rows.min() < 0 or cols.min() < 0 or rows.max() >= n or cols.max() >= n):
        raise MergeError(f"{who}: omega index out of range for n = {n}")
    if not np.all(np.isfinite(vals)):
        raise MergeError(f"{who}: non-finite number (NaN or inf) in Omega")
    key = rows * n + cols
    if len(np.unique(key)) != len(key):
        raise MergeError(f"{who}: omega has duplicate triplets")
    if np.any(rows > cols):  # full form: both triangles given
        Omega = sp.csr_matrix((vals, (rows, cols)), shape=(n, n))
    else:  # upper form: mirror the strict upper triangle
        strict = rows < cols
        Omega = sp.csr_matrix((np.concatenate([vals, vals[strict]]),
                               (np.concatenate([rows, cols[strict]]), np.concatenate([cols, rows[strict]]))),
                              shape=(n, n))
    post = LocalPosterior(robot=msg.robot, frame=msg.frame, ids=np.asarray(msg.ids, dtype=np.int64),
                          Omega=Omega, xi=np.asarray(msg.xi, dtype=float), mu=np.asarray(msg.mu, dtype=float),
                          version=int(msg.version), stamp=float(msg.stamp),
                          anchor=None if msg.anchor is None else tuple(float(x) for x in msg.anchor))
    validate(post)
    if np.any(rows > cols):
        # Symmetric within tolerance: store the exact symmetric part.
        post = LocalPosterior(robot=post.robot, frame=post.frame, ids=post.ids,
                              Omega=sp.csr_matrix(0.5 * (Omega + Omega.T)), xi=post.xi, mu=post.mu,
                              version=post.version, stamp=post.stamp, anchor=post.anchor)
    return post


def encoded_size(post: LocalPosterior) -> int:
    """Bytes of the msgpack wire form of ``post``."""
    return len(msgs.encode(to_msg(post)))


# ---------------------------------------------------------------------------------------------
# Exact mean and marginals (sparse solves), shared by align and fusion.

DENSE_MAX = 1500    # a state of at most this size is factored dense (faster than sparse below it)


class Solver:
    """Cholesky (dense, up to DENSE_MAX) or sparse LU of a symmetric positive definite Omega,
    for the exact mean and block marginals. A dense factorisation that finds Omega not
    positive definite falls back to the sparse LU, so both paths accept the same matrices."""

    def __init__(self, Omega):
        self.n = Omega.shape[0]
        self.cho = None
        self._inv = None
        if self.n <= DENSE_MAX:
            A = Omega.toarray() if sp.issparse(Omega) else np.asarray(Omega, dtype=float)
            try:
                self.cho = sla.cho_factor(A, lower=True, check_finite=False)
                return
            except (np.linalg.LinAlgError, ValueError):
                self.cho = None
        try:
            self.lu = spla.splu(sp.csc_matrix(Omega))
        except RuntimeError as e:
            raise MergeError(f"information matrix is singular: {e}") from None

    def solve(self, B: np.ndarray) -> np.ndarray:
        """Omega^-1 B for a vector or a matrix of right-hand sides."""
        B = np.asarray(B, dtype=float)
        if self.cho is not None:
            return sla.cho_solve(self.cho, B, check_finite=False)
        return self.lu.solve(B)

    def mean(self, xi: np.ndarray) -> np.ndarray:
        # mu = Omega^-1 xi   (seif.md section 7: one exact sparse solve for mu)
        return self.solve(xi)

    def inverse(self) -> np.ndarray:
        """Sigma = Omega^-1, dense (dense factorisations only; computed once)."""
        if self._inv is None:
            S = self.solve(np.eye(self.n))
            self._inv = 0.5 * (S + S.T)
        return self._inv

    def marginals(self, starts: list[int], sizes: list[int], chunk_cols: int = 256) -> list[np.ndarray]:
        """Diagonal blocks Sigma[s:s+k, s:s+k] of Sigma = Omega^-1, solving only their columns."""
        if self.cho is not None and 4 * sum(sizes) >= self.n:
            S = self.inverse()
            return [S[s:s + k, s:s + k].copy() for s, k in zip(starts, sizes)]
        out: list[np.ndarray] = []
        cols: list[int] = []
        spans: list[tuple[int, int]] = []
        for s, k in zip(starts, sizes):
            spans.append((len(cols), k))
            cols.extend(range(s, s + k))
        blocks: dict[int, np.ndarray] = {}
        for c0 in range(0, len(cols), chunk_cols):
            cc = cols[c0:c0 + chunk_cols]
            E = np.zeros((self.n, len(cc)))
            E[cc, np.arange(len(cc))] = 1.0
            # Sigma[:, cc] = Omega^-1 E
            X = self.solve(E)
            for j, c in enumerate(cc):
                blocks[c0 + j] = X[:, j]
        for (o, k), s in zip(spans, starts):
            B = np.column_stack([blocks[o + j] for j in range(k)])[s:s + k, :]
            out.append(0.5 * (B + B.T))
        return out


def landmark_marginals(post: LocalPosterior, ids=None) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """{id: (exact mean (2,), marginal cov (2, 2))} for ``ids`` (default all) of ``post``."""
    ids = [int(i) for i in (post.ids if ids is None else ids)]
    solver = Solver(post.Omega)
    mu = solver.mean(post.xi)
    starts = [post.landmark_index(i) for i in ids]
    covs = solver.marginals(starts, [2] * len(ids))
    return {i: (mu[s:s + 2].copy(), C) for i, s, C in zip(ids, starts, covs)}


def pose_marginal(post: LocalPosterior) -> tuple[np.ndarray, np.ndarray]:
    """(exact mean (3,), marginal cov (3, 3)) of the robot pose of ``post``."""
    solver = Solver(post.Omega)
    mu = solver.mean(post.xi)
    return mu[:3].copy(), solver.marginals([0], [3])[0]
