"""Information-form map fusion: Probabilistic Robotics section 12.11 / seed Figure C.1, corrected.

Pure core (numpy/scipy, no I/O). Book symbols: ``Omega`` information matrix, ``xi``
information vector, ``mu`` mean, ``A`` the block rotation, ``Delta`` the book's shift
(R is motion noise and Q measurement noise in the book; neither appears here).

Corrections applied (docs/seif.md, map fusion: errata E8 and E9):
* E8, conventions. ``T_self_peer = (x, y, alpha)`` maps a peer point as
  ``p_self = R(alpha) p_peer + t`` (rotate, then translate: Kabsch). With
  ``Tvec = (t, alpha, t, t, ...)``: ``mu' = A mu + Tvec``, ``Omega' = A Omega A^T``,
  ``xi' = A xi + Omega' Tvec``. The book's form ``xi' = A (xi + Omega Delta)`` with
  ``Delta = A^T Tvec`` is the same (``transform_posterior_book``, tested). The seed's
  printed line 5, ``A (xi - Omega^{j->k} Delta)``, and its A with ``+sin`` above the
  diagonal (a rotation by -alpha) are not used. The same alpha rotates positions and is
  added to the heading.
* E9, exact collapse. Instead of ``Omega + F^T inf F`` (Figure C.1 lines 9-10), every
  variable of every origin maps to one fused variable through a 0/1 matrix ``T_dup``:
  ``Omega = T_dup^T blockdiag(Omega^i) T_dup``, ``xi = T_dup^T xi_stack``, i.e. the seed's
  equations 2.3 and 2.4 (add the duplicate's rows, columns and entries, drop it).
* Both robots' poses are kept as variables (not marginalised), so the fused map carries
  every peer's pose and covariance.
* One exact sparse solve for ``mu`` (``splu``); marginal covariances by sparse solves on the
  needed columns only.

No double counting: the fused map is always rebuilt from the robots' own local posteriors,
one per origin (a repeated origin raises MergeError), so re-fusing is idempotent. Peers are
stacked in robot-name order and new landmarks in id order, so the result does not depend
on the order of ``peers`` (bitwise). Fusing with no peers returns the own posterior
unchanged (same Omega and xi, same variable order).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from fleetlib import msgs
from fleetlib.errors import MergeError
from fleetlib.se2 import compose, inverse, rot, wrap_angle

from .posterior import LocalPosterior, Solver, check_frame

MAX_ABS_TRANSLATION_M = 1.0e6


def rotation_blocks(n: int, alpha: float) -> sp.csr_matrix:
    """A = blockdiag([R_alpha 0; 0 1], R_alpha, R_alpha, ...) for a state of size n = 3 + 2N."""
    return rotation_matrix(n, alpha, single_layout(n)[0])


def single_layout(n: int) -> tuple[np.ndarray, np.ndarray]:
    """(first index of every position, every heading index) of a local state: pose, landmarks."""
    return np.r_[0, np.arange(3, n, 2)].astype(np.int64), np.array([2], dtype=np.int64)


def slices_layout(slices: dict) -> tuple[np.ndarray, np.ndarray]:
    """The same for a fused state laid out by ``slices`` (("robot", name) / ("landmark", id))."""
    xs = np.array(sorted(s.start for s in slices.values()), dtype=np.int64)
    hs = np.array(sorted(s.start + 2 for k, s in slices.items() if k[0] == "robot"), dtype=np.int64)
    return xs, hs


def rotate_rows(X: np.ndarray, alpha: float, xs: np.ndarray) -> np.ndarray:
    """A X for a dense X (A rotates every position pair (i, i+1), i in ``xs``; headings stay)."""
    c, s = math.cos(alpha), math.sin(alpha)
    out = np.array(X, dtype=float, copy=True)
    out[xs] = c * X[xs] - s * X[xs + 1]
    out[xs + 1] = s * X[xs] + c * X[xs + 1]
    return out


DENSE_TRANSFORM_MAX = 600    # a state up to this size is transformed dense (much faster when small)


def shift_vector(n: int, T) -> np.ndarray:
    """Tvec = (t_x, t_y, alpha, t_x, t_y, t_x, t_y, ...) (seif.md E8)."""
    v = np.empty(n)
    v[0:3] = (float(T[0]), float(T[1]), float(T[2]))
    v[3::2] = float(T[0])
    v[4::2] = float(T[1])
    return v


def transform_mean(mu: np.ndarray, T) -> np.ndarray:
    """mu' = A mu + Tvec (heading not wrapped)."""
    n = mu.shape[0]
    return rotation_blocks(n, float(T[2])) @ mu + shift_vector(n, T)


def transform_posterior(post: LocalPosterior, T_self_peer) -> tuple[sp.csr_matrix, np.ndarray]:
    """(Omega', xi') of ``post`` expressed in the frame where ``post.frame`` has pose T_self_peer."""
    return transform_information(post.Omega, post.xi, T_self_peer)


def transform_information(Omega: sp.spmatrix, xi: np.ndarray, T, layout=None) -> tuple[sp.csr_matrix, np.ndarray]:
    """(Omega', xi') of a state moved by T: every position p -> R p + t, every heading + alpha.
    ``layout``: (position starts, heading indices), default a local state's (single_layout)."""
    n = Omega.shape[0]
    xs, hs = single_layout(n) if layout is None else layout
    a = float(T[2])
    # Tvec = (t_x, t_y) at every position, alpha at every heading (seif.md E8)
    tvec = np.zeros(n)
    tvec[xs], tvec[xs + 1], tvec[hs] = float(T[0]), float(T[1]), a
    if n <= DENSE_TRANSFORM_MAX:
        Od, xi_t = transform_dense(Omega, xi, T, (xs, hs))
        return sp.csr_matrix(Od), xi_t
    A = rotation_matrix(n, a, xs)
    # Omega^{j->k} = A Omega^j A^T   (Figure C.1 line 4; seif.md section 7)
    Omega_t = sp.csr_matrix(A @ Omega @ A.T)
    xi_t = A @ xi + Omega_t @ tvec
    return Omega_t, xi_t


def transform_dense(Omega, xi: np.ndarray, T, layout=None) -> tuple[np.ndarray, np.ndarray]:
    """transform_information with a dense Omega' (the fast form for small states)."""
    n = Omega.shape[0]
    xs, hs = single_layout(n) if layout is None else layout
    a = float(T[2])
    tvec = np.zeros(n)
    tvec[xs], tvec[xs + 1], tvec[hs] = float(T[0]), float(T[1]), a
    # Omega^{j->k} = A Omega^j A^T: A applied to the rows, then to the columns
    Od = Omega.toarray() if sp.issparse(Omega) else np.asarray(Omega, dtype=float)
    Od = rotate_rows(rotate_rows(Od, a, xs).T, a, xs).T
    Od = 0.5 * (Od + Od.T)
    # xi^{j->k} = A xi^j + Omega^{j->k} Tvec   (seif.md E8, Kabsch form of Figure C.1 line 5)
    return Od, rotate_rows(np.asarray(xi, dtype=float), a, xs) + Od @ tvec


def rotation_matrix(n: int, alpha: float, xs: np.ndarray) -> sp.csr_matrix:
    """A of ``rotate_rows``, sparse: R_alpha on every position pair, 1 elsewhere."""
    c, s = math.cos(alpha), math.sin(alpha)
    other = np.setdiff1d(np.arange(n), np.concatenate([xs, xs + 1]))
    rows = np.concatenate([np.stack([xs, xs, xs + 1, xs + 1], axis=1).reshape(-1), other])
    cols = np.concatenate([np.stack([xs, xs + 1, xs, xs + 1], axis=1).reshape(-1), other])
    vals = np.concatenate([np.tile([c, -s, s, c], len(xs)), np.ones(len(other))])
    return sp.csr_matrix((vals, (rows, cols)), shape=(n, n))


def transform_posterior_book(post: LocalPosterior, T_self_peer) -> tuple[sp.csr_matrix, np.ndarray]:
    """The book's form: Delta = A^T Tvec, xi' = A (xi + Omega Delta). Same result (tested)."""
    n = post.n
    A = rotation_blocks(n, float(T_self_peer[2]))
    # Delta = A^T Tvec   (seif.md E8)
    Delta = A.T @ shift_vector(n, T_self_peer)
    # Omega^{j->k} = A Omega^j A^T
    Omega_t = sp.csr_matrix(A @ post.Omega @ A.T)
    # xi^{j->k} = A (xi^j + Omega^j Delta)   (book 12.11, translate then rotate)
    xi_t = A @ (post.xi + post.Omega @ Delta)
    return Omega_t, xi_t


@dataclass(frozen=True, eq=False)
class FusedMap:
    """A fused map in the own frame; every origin's pose kept as a variable."""

    robot: str
    frame: str
    pose: np.ndarray                                   # own pose (x, y, theta), theta wrapped
    pose_cov: np.ndarray                               # 3x3
    peer_poses: dict[str, tuple[np.ndarray, np.ndarray]]
    landmarks: dict[int, tuple[np.ndarray, np.ndarray]]
    merged_with: tuple[str, ...]
    T_self_peer: dict[str, np.ndarray]
    Omega: sp.csr_matrix
    xi: np.ndarray
    mu: np.ndarray                                     # exact Omega^-1 xi (headings unwrapped)
    slices: dict[tuple, slice] = field(default_factory=dict)  # ("robot", name) / ("landmark", id)
    versions: dict[str, int] = field(default_factory=dict)    # version of each origin used
    excluded: dict[str, str] = field(default_factory=dict)    # origin held but not fused -> reason
    links: tuple = ()                                          # (a, b): fused maps sharing >= 2 landmarks
    links_complete: bool = True                                # False: a spanning forest of them (large groups)
    scales: dict[str, float] = field(default_factory=dict)     # the scale each map was fused at (map scales)

    @property
    def n(self) -> int:
        return self.Omega.shape[0]


def _check_transform(name: str, T) -> np.ndarray:
    T = np.asarray(T, dtype=float).reshape(-1)
    if T.shape != (3,) or not np.all(np.isfinite(T)):
        raise MergeError(f"T_self_peer for {name!r}: need 3 finite numbers, got {T.tolist()}")
    if np.hypot(T[0], T[1]) > MAX_ABS_TRANSLATION_M:
        raise MergeError(f"T_self_peer for {name!r}: absurd translation {np.hypot(T[0], T[1]):.3g} m")
    return T


def fuse(self_post: LocalPosterior, peers=(), *, marginals: bool = True) -> FusedMap:
    """Fuse the own posterior with peers' posteriors, each given with its T_self_peer.

    ``peers``: iterable of ``(LocalPosterior, T_self_peer)``. Raises MergeError for a
    repeated origin, a peer named like self, a wrong frame or an absurd transform.
    """
    check_frame(self_post.robot, self_post.frame)
    peer_list: list[tuple[LocalPosterior, np.ndarray]] = []
    seen = {self_post.robot}
    for post, T in peers:
        if post.robot in seen:
            raise MergeError(f"origin {post.robot!r} given twice: each origin is counted exactly once")
        seen.add(post.robot)
        check_frame(post.robot, post.frame)
        T = _check_transform(post.robot, T)
        if post.frame == self_post.frame == "world" and (np.hypot(T[0], T[1]) > 1e-9 or abs(wrap_angle(T[2])) > 1e-9):
            raise MergeError(f"{post.robot!r} and {self_post.robot!r} are both in the world frame: "
                             f"T_self_peer must be the identity, got {T.tolist()}")
        peer_list.append((post, T))
    peer_list.sort(key=lambda pt: pt[0].robot)  # order-independent (commutative) stacking

    # Layout: own pose, own landmarks (own order), peer poses (name order), new landmarks (id order).
    slices: dict[tuple, slice] = {("robot", self_post.robot): slice(0, 3)}
    for k, j in enumerate(self_post.ids):
        slices[("landmark", int(j))] = slice(3 + 2 * k, 5 + 2 * k)
    n = self_post.n
    for post, _T in peer_list:
        slices[("robot", post.robot)] = slice(n, n + 3)
        n += 3
    new_ids = sorted({int(j) for post, _ in peer_list for j in post.ids} - {int(j) for j in self_post.ids})
    for j in new_ids:
        slices[("landmark", j)] = slice(n, n + 2)
        n += 2

    def selector(post: LocalPosterior) -> sp.csr_matrix:
        """M (n_i x n): row r of the origin's state -> its fused variable (a block of T_dup)."""
        target = [slices[("robot", post.robot)].start + r for r in range(3)]
        for j in post.ids:
            s = slices[("landmark", int(j))].start
            target += [s, s + 1]
        return sp.csr_matrix((np.ones(post.n), (np.arange(post.n), np.array(target))), shape=(post.n, n))

    # Omega = T_dup^T blockdiag(Omega^k, Omega^{j->k}, ...) T_dup = sum_i M_i^T Omega^i M_i
    # xi    = T_dup^T (xi^k; xi^{j->k}; ...)                    = sum_i M_i^T xi^i
    # (seif.md E9; seed equations 2.3 and 2.4; exact limit of Figure C.1 lines 9-10)
    if not peer_list:
        Omega = sp.csr_matrix(self_post.Omega, copy=True)
        xi = self_post.xi.copy()
    else:
        M = selector(self_post)
        Omega = M.T @ self_post.Omega @ M
        xi = M.T @ self_post.xi
        for post, T in peer_list:
            Omega_t, xi_t = transform_posterior(post, T)
            M = selector(post)
            Omega = Omega + M.T @ Omega_t @ M
            xi = xi + M.T @ xi_t
        Omega = sp.csr_matrix(Omega)
        Omega = sp.csr_matrix(0.5 * (Omega + Omega.T))  # exact symmetry after rounding

    solver = Solver(Omega)
    # mu = Omega^-1 xi   (one exact sparse solve, seif.md section 7)
    mu = solver.mean(xi)
    keys = list(slices)
    if marginals:
        covs = solver.marginals([slices[k].start for k in keys], [slices[k].stop - slices[k].start for k in keys])
    else:
        covs = [np.full((slices[k].stop - slices[k].start,) * 2, np.nan) for k in keys]
    cov_of = dict(zip(keys, covs))

    def pose_of(name):
        s = slices[("robot", name)]
        p = mu[s].copy()
        p[2] = wrap_angle(p[2])
        return p, cov_of[("robot", name)]

    pose, pose_cov = pose_of(self_post.robot)
    landmarks = {k[1]: (mu[slices[k]].copy(), cov_of[k]) for k in keys if k[0] == "landmark"}
    names = tuple(post.robot for post, _ in peer_list)
    versions = {self_post.robot: int(self_post.version)}
    versions.update({post.robot: int(post.version) for post, _ in peer_list})
    return FusedMap(robot=self_post.robot, frame=self_post.frame, pose=pose, pose_cov=pose_cov,
                    peer_poses={nm: pose_of(nm) for nm in names}, landmarks=landmarks, merged_with=names,
                    T_self_peer={post.robot: T.copy() for post, T in peer_list}, Omega=Omega, xi=xi, mu=mu,
                    slices=slices, versions=versions)


def to_merged_msg(fused: FusedMap, stamp: float = 0.0, bytes_exchanged: int = 0) -> msgs.Merged:
    """The ``robot/<name>/merged`` payload of a fused map."""
    return msgs.Merged(
        stamp=float(stamp), frame=fused.frame, pose=[float(v) for v in fused.pose],
        pose_cov=fused.pose_cov.tolist(),
        landmarks=[msgs.LandmarkEstimate(id=int(j), mean=m.tolist(), cov=C.tolist())
                   for j, (m, C) in sorted(fused.landmarks.items())],
        merged_with=list(fused.merged_with),
        T_self_peer={nm: [float(v) for v in T] for nm, T in fused.T_self_peer.items()},
        peer_poses={nm: [float(v) for v in p] for nm, (p, _C) in fused.peer_poses.items()},
        bytes_exchanged=int(bytes_exchanged), excluded=dict(fused.excluded),
        versions={nm: int(v) for nm, v in fused.versions.items()},
        links=[[a, b] for a, b in fused.links], links_complete=fused.links_complete,
        scales={nm: float(k) for nm, k in sorted(fused.scales.items())})


def dominates(newer: dict, older: dict) -> bool:
    """Whether a merged map that fused the posterior versions ``newer`` holds at least what one
    that fused ``older`` did: every origin of ``older`` at the same or a later version."""
    return all(int(newer.get(nm, -1)) >= int(v) for nm, v in older.items())


def fresher(newer: dict, older: dict) -> bool:
    """The order in which an agent takes a peer's consensus (``adopt_merged``): ``newer`` fused
    every origin ``older`` did, and more posterior versions in all (a sum of per-robot counters
    that only grow). It is a strict order on the sums, so agents that keep taking the fresher
    one end with the same consensus. (``dominates`` asks more, and in a swarm it never held: an
    agent's own merged map has its own newest version, which no peer had pulled yet.)"""
    return set(older) <= set(newer) and sum(int(v) for v in newer.values()) > sum(int(v) for v in older.values())


def checked_view(msg: msgs.Merged, source: str, self_name: str, frame: str) -> msgs.Merged:
    """``msg`` as ``source``'s view of its consensus for ``self_name`` (``robot/<source>/merged?for=``,
    merge turns), taken as it is: the same numbers ``self_name`` computes from the same posteriors.
    MergeError when it is not one (another frame, this robot placed as a peer, a world-frame map,
    non-finite numbers)."""
    if frame == "world" or msg.frame != frame or msg.adopted_from != source or self_name in msg.T_self_peer:
        raise MergeError(f"{source!r}'s reply is not its view for {self_name!r} in {frame!r}")
    for lm in msg.landmarks:
        m, C = np.asarray(lm.mean, float), np.asarray(lm.cov, float)
        if m.shape != (2,) or C.shape != (2, 2) or not (np.all(np.isfinite(m)) and np.all(np.isfinite(C))):
            raise MergeError(f"{source!r}'s landmark {lm.id}: not a finite 2-vector and 2x2 covariance")
    for nm, T in msg.T_self_peer.items():
        _check_transform(nm, T)
    if not (np.all(np.isfinite(np.asarray(msg.pose, float))) and np.asarray(msg.pose, float).shape == (3,)):
        raise MergeError(f"{source!r}'s view: the pose is not 3 finite numbers")
    return msg


def adopt_merged(msg: msgs.Merged, source: str, self_name: str, frame: str, pose, pose_cov) -> msgs.Merged:
    """A peer's merged map (``msg``, from ``source``) re-expressed in ``self_name``'s own frame:
    the same consensus, so the same landmark estimates up to the frame (merger.consensus is
    frame-equivariant: every robot holding the same posteriors computes it, to 1e-9), at the
    cost of a transform instead of a joint fit of every posterior.

    The peer's consensus places this robot's frame at ``T_self_peer[self_name]`` (x_source =
    T (+) x_self); the landmarks are moved by its inverse and their covariances rotated. What the
    copy cannot carry is this robot's own frame uncertainty relative to the source's frame (a
    computed round adds it): the adopted covariances are the source's, rotated.
    ``pose``, ``pose_cov``: this robot's own current estimate (its frame is the merged map's).
    MergeError when the message cannot be adopted (this robot not in its group, a world-frame
    consensus, non-finite numbers)."""
    if frame == "world" or msg.frame == "world":
        raise MergeError("a world-frame consensus is not adopted (every robot computes its own)")
    if self_name == source or self_name not in msg.T_self_peer:
        raise MergeError(f"{source!r}'s consensus does not place {self_name!r}")
    T_s_a = np.asarray(msg.T_self_peer[self_name], dtype=float)
    if T_s_a.shape != (3,) or not np.all(np.isfinite(T_s_a)):
        raise MergeError(f"{source!r}'s T_self_peer for {self_name!r} is not 3 finite numbers")
    T_a_s = inverse(T_s_a)
    R = rot(float(T_a_s[2]))
    lms = []
    for lm in msg.landmarks:
        m, C = np.asarray(lm.mean, float), np.asarray(lm.cov, float)
        if m.shape != (2,) or C.shape != (2, 2) or not (np.all(np.isfinite(m)) and np.all(np.isfinite(C))):
            raise MergeError(f"{source!r}'s landmark {lm.id}: not a finite 2-vector and 2x2 covariance")
        Cn = R @ C @ R.T
        lms.append(msgs.LandmarkEstimate(id=int(lm.id), mean=(R @ m + T_a_s[:2]).tolist(),
                                         cov=(0.5 * (Cn + Cn.T)).tolist()))
    T_self_peer = {source: T_a_s}
    peer_poses = {source: compose(T_a_s, msg.pose)}
    for nm, T in msg.T_self_peer.items():
        if nm != self_name:
            T_self_peer[nm] = compose(T_a_s, T)
    for nm, p in msg.peer_poses.items():
        if nm != self_name:
            peer_poses[nm] = compose(T_a_s, p)
    return msgs.Merged(
        stamp=float(msg.stamp), frame=frame, pose=[float(v) for v in pose],
        pose_cov=np.asarray(pose_cov, float).tolist(), landmarks=lms,
        merged_with=sorted((set(msg.merged_with) | {source}) - {self_name}),
        T_self_peer={nm: [float(v) for v in T] for nm, T in sorted(T_self_peer.items())},
        peer_poses={nm: [float(v) for v in p] for nm, p in sorted(peer_poses.items())},
        bytes_exchanged=int(msg.bytes_exchanged),
        excluded={nm: r for nm, r in msg.excluded.items() if nm != self_name},
        versions=dict(msg.versions), links=[list(x) for x in msg.links], links_complete=msg.links_complete,
        adopted_from=source, scales=dict(msg.scales))
