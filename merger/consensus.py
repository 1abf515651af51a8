"""Consensus merging: every robot fuses the same set of posteriors the same way.

Pure core (numpy/scipy, no I/O). Book symbols (Thrun, Burgard & Fox, *Probabilistic
Robotics*, ch. 12): ``Omega`` information matrix, ``xi`` information vector, ``mu`` mean
(R motion noise and Q measurement noise do not appear). ``T_a_b`` is frame b in frame a.

Given the latest local posterior of every robot it holds (its own included), a robot:

1. prepares each posterior once per version (``Prepared``, cached): its exact mean
   ``mu = Omega^-1 xi``, every landmark's marginal covariance and, for a world-frame map,
   the width ``P_i = (G^T Omega G)^-1`` of the prior on its residual frame offset
   (merger.joint);
2. groups the maps whose offsets are jointly observable (``joint.components``), screens each
   group for a map inconsistent with the others and estimates every included map's offset
   ``T_canon_i`` with the joint covariance ``Sigma_theta`` (``joint.screen``). Maps are taken
   in name order and the canonical frame is ``world`` (known start poses) or the first
   robot's start frame: the result depends on the *set* of posteriors only;
3. fuses the included posteriors in the canonical frame and layout (robot poses in name
   order, landmarks in id order), each transformed by its offset and weighted by its shape
   factor ``1 / s_i^2`` (joint.py's variance components: a map shown overconfident by its
   disagreement with the others counts for less, and its information is deflated):

       Omega_i' = A_i Omega_i A_i^T / s_i^2,  xi_i' = (A_i xi_i + A_i Omega_i A_i^T Tvec_i) / s_i^2
       Omega = sum_i M_i^T Omega_i' M_i,  xi = sum_i M_i^T xi_i',  mu = Omega^-1 xi

   (docs/seif.md, map fusion E8/E9, as merger.fusion); independent posteriors add (the local SEIF
   never absorbs a peer's information). Posteriors whose ``sources`` overlap (each contains
   information of the other's origin: a relayed or fused map, or a filter that used the
   peer's robot-to-robot measurements) cannot be shown independent; each such group is
   combined by covariance intersection, ``Omega_g = sum_{i in g} w_i Omega_i'`` with
   ``sum w_i = 1`` (Julier & Uhlmann 1997; equal weights, consistent for any correlation);
4. propagates the offsets' uncertainty to first order: the fused mean moves with the offsets
   as ``d mu / d theta_i = Omega^-1 M_i^T Omega_i' G_i`` (G_i = d(T_i (+) mu_i)/dT_i: rows
   ``[I, J R mu_xy]`` per position, ``[0, 0, 1]`` for the heading), so with
   ``K = [d mu / d theta_1 ...]``

       Sigma = Omega^-1 + K Sigma_theta K^T

   which is the exact joint-MAP covariance of a linear-Gaussian problem in which the offsets
   are estimated with covariance Sigma_theta (block inverse of the joint information);
5. expresses the result in its own frame (``view``): ``m_a = T_a_canon (+) m`` with the
   first-order covariance ``R_a^T [Sigma_ll + (K_l - E_l) Sigma_theta (K_l - E_l)^T] R_a``,
   ``E_l = [I, J (m_l - t_a)]`` at robot a's offset columns (the gauge moved to its frame).

Every robot connected to the same others therefore holds the same fused estimates up to its
frame, whatever order the posteriors arrived in (tested to 1e-9). A peer is never rejected
because its frame is off: its offset is estimated; only a map whose *shape* is inconsistent
with the others' is excluded, and the reason is reported (``excluded``).

Robot-to-robot measurements are not used (docs/merging.md): every robot must reach the same
result from the same data, and a sighting is held only by the two robots involved, with pose
estimates from posteriors that are fused as well (double counting).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp

from fleetlib.errors import GeometryError, MergeError
from fleetlib.se2 import compose, inverse, rot, wrap_angle

from . import joint
from .fusion import FusedMap, slices_layout, transform_dense, transform_information
from .posterior import DENSE_MAX, LocalPosterior, Solver, check_frame

J2 = joint.J2
SCALE_MIN_MAPS = 3     # map scales are estimated in groups of at least this many maps


@dataclass(frozen=True, eq=False)
class Prepared:
    """A posterior with what merging needs of it, computed once per version."""

    post: LocalPosterior
    mu: np.ndarray                 # exact Omega^-1 xi
    pose_cov: np.ndarray           # 3x3 marginal of the robot pose
    map_input: joint.MapInput
    sources: frozenset
    solver: object = field(default=None, compare=False, repr=False)   # Omega's factorisation (rescaling reuses it)

    @property
    def key(self) -> tuple:
        return post_key(self.post)


def post_key(post: LocalPosterior) -> tuple:
    """What identifies a posterior's content: origin, version, stamp, frame, size."""
    return (post.robot, int(post.version), float(post.stamp), post.frame, int(post.n))


def prepare(post: LocalPosterior, sources=None) -> Prepared:
    """Exact mean, landmark marginals and (world frame) the offset prior of ``post``."""
    check_frame(post.robot, post.frame)
    solver = Solver(post.Omega)
    # mu = Omega^-1 xi   (docs/seif.md, map fusion: one exact sparse solve)
    mu = solver.mean(post.xi)
    N = len(post.ids)
    blocks = solver.marginals([0] + [3 + 2 * k for k in range(N)], [3] + [2] * N)
    covs = np.array(blocks[1:]).reshape(N, 2, 2)
    src = frozenset(sources) if sources else frozenset([post.robot])
    return Prepared(post=post, mu=mu, pose_cov=blocks[0], map_input=_map_input(post, mu, covs, solver),
                    sources=src, solver=solver)


def _map_input(post: LocalPosterior, mu: np.ndarray, covs: np.ndarray, solver) -> joint.MapInput:
    """The map as merger.joint sees it: means, marginals, its frame covariance and (world frame)
    the offset prior, widened by the start pose's anchor."""
    fcov = frame_covariance(solver, mu, covs) if len(post.ids) >= 2 else None
    prior = fcov if post.frame == "world" else None
    if prior is not None and post.anchor is not None:
        prior = anchored_prior(prior, post.anchor)
    return joint.MapInput(post.robot, post.ids, mu[3:].reshape(-1, 2), covs, prior, fcov)


class _ScaledSolver:
    """Solves with Omega' = D^-1 Omega D^-1 on Omega's factorisation: Omega'^-1 B = D Omega^-1 (D B)."""

    def __init__(self, solver, dg: np.ndarray) -> None:
        self.base, self.dg = solver, dg

    def solve(self, B: np.ndarray) -> np.ndarray:
        B = np.asarray(B, dtype=float)
        d = self.dg if B.ndim == 1 else self.dg[:, None]
        return d * self.base.solve(d * B)


def prepare_scaled(p: Prepared, k: float) -> Prepared:
    """``prepare(scaled(p.post, k, scale_centre(p.post)))`` without a new factorisation: the mean
    and the marginals map exactly (mu' = D mu + b, C_l' = k^2 C_l, the pose block D_3 C D_3), and
    the frame covariance takes three solves on the original factorisation (``_ScaledSolver``)."""
    if p.solver is None:
        return prepare(scaled(p.post, k, scale_centre(p.post)), p.sources)
    post = p.post
    dg, b = _scale_map(post.n, k, scale_centre(post))
    mu = dg * p.mu + b
    covs = p.map_input.covs * (k * k)
    solver = _ScaledSolver(p.solver, dg)
    return Prepared(post=scaled(post, k, scale_centre(post)), mu=mu, pose_cov=p.pose_cov * np.outer(dg[:3], dg[:3]),
                    map_input=_map_input(post, mu, covs, solver), sources=p.sources, solver=solver)


def scale_centre(post: LocalPosterior) -> np.ndarray:
    """The point a map's scale error grows from: its robot's start position (``anchor`` of a
    world-frame map; the origin of a map in its own start frame)."""
    if post.frame == "world":
        return np.array(post.anchor[:2], dtype=float) if post.anchor is not None else np.zeros(2)
    return np.zeros(2)


def _scale_map(n: int, k: float, c) -> tuple[np.ndarray, np.ndarray]:
    """(diag D, b) of x' = D x + b, every position of a state of size n scaled by k about c."""
    dg = np.ones(n)
    dg[np.r_[0, 1, np.arange(3, n)]] = k
    b = np.zeros(n)
    cc = np.asarray(c, dtype=float)
    b[0:2] = (1.0 - k) * cc
    b[3::2] = (1.0 - k) * cc[0]
    b[4::2] = (1.0 - k) * cc[1]
    return dg, b


def scaled(post: LocalPosterior, k: float, c) -> LocalPosterior:
    """``post`` with every position scaled by ``k`` about ``c`` (headings unchanged).

    The state maps linearly, x' = D x + b with D = diag(k, k, 1, k, k, ...) and b = (1 - k) c
    in the position rows, so the information form maps exactly:
    Omega' = D^-1 Omega D^-1, xi' = Omega' (D mu + b) = D^-1 (xi + Omega D^-1 b).
    """
    n = post.n
    dg, b = _scale_map(n, k, c)
    dinv = 1.0 / dg
    Om = post.Omega                                       # CSR: scale every entry by dinv[row] dinv[col]
    Omega = sp.csr_matrix((Om.data * dinv[np.repeat(np.arange(n), np.diff(Om.indptr))] * dinv[Om.indices],
                           Om.indices, Om.indptr), shape=Om.shape)
    xi = (post.xi + Om @ (b * dinv)) * dinv
    return LocalPosterior(robot=post.robot, frame=post.frame, ids=post.ids, Omega=Omega, xi=xi,
                          mu=dg * post.mu + b, version=post.version, stamp=post.stamp, anchor=post.anchor)


def anchored_prior(P: np.ndarray, anchor) -> np.ndarray:
    """A world map's offset prior P widened to the heading variance its start pose allows.

    ``anchor`` = (c_x, c_y, v): the robot's start position and the variance with which its
    start pose pins the map's heading (robot_agent.anchoring, a bound that the filter's own
    covariance, linearised at the latest estimates, can undercut by orders of magnitude). The
    map's frame error is then, beyond P, a rotation by alpha ~ N(0, v - P_aa) about c:
    p -> R(alpha) (p - c) + c, i.e. T = (c - R(alpha) c, alpha) ~ alpha g with
    g = (c_y, -c_x, 1) to first order, so P' = P + (v - P_aa) g g^T when v > P_aa.
    """
    cx, cy, v = (float(x) for x in anchor)
    extra = v - float(P[2, 2])
    if extra <= 0.0:
        return P
    g = np.array([cy, -cx, 1.0])
    return P + extra * np.outer(g, g)


def frame_covariance(solver: Solver, mu: np.ndarray, covs: np.ndarray) -> np.ndarray | None:
    """P_i = W Sigma W^T: the covariance of the map's frame as merger.joint fits it.

    joint.py fits a map's offset by weighting its landmarks with their marginal information
    D = blockdiag(C_l^-1); the linearised fit of a rigid displacement is
    dT = W dm with W = (G^T D G)^-1 G^T D (G rows [1, 0, -y], [0, 1, x] per landmark), so the
    uncertainty of the frame the fit sees, given the posterior's joint covariance Sigma =
    Omega^-1 (shape errors that bend the map included), is W Sigma W^T: three sparse solves.
    """
    n = mu.shape[0]
    N = covs.shape[0]
    m = mu[3:].reshape(-1, 2)
    G = np.zeros((N, 2, 3))
    G[:, 0, 0] = 1.0
    G[:, 1, 1] = 1.0
    G[:, 0, 2] = -m[:, 1]
    G[:, 1, 2] = m[:, 0]
    D = np.linalg.inv(covs)
    DG = D @ G                                            # (N, 2, 3)
    GDG = np.einsum("kia,kib->ab", G, DG)
    try:
        Winv = np.linalg.inv(GDG)
    except np.linalg.LinAlgError:
        return None
    Wf = np.zeros((3, n))
    Wf[:, 3:] = (Winv @ np.swapaxes(DG, 1, 2).transpose(1, 0, 2).reshape(3, -1))  # W = (G^T D G)^-1 G^T D
    X = solver.solve(Wf.T)                             # Sigma W^T
    P = Wf @ X
    P = 0.5 * (P + P.T)
    try:
        np.linalg.cholesky(P)
    except np.linalg.LinAlgError:
        return None
    return P


@dataclass
class Consensus:
    """The fused map of one group of robots, in the group's canonical frame."""

    frame: str                               # "world" or "<first robot>/start"
    members: tuple[str, ...]                 # every map of the group, name order
    included: tuple[str, ...]                # fused
    excluded: dict[str, str]                 # name -> reason
    T: dict[str, np.ndarray]                 # T_canon_i for every member with an estimate
    T_cov: dict[str, np.ndarray]
    Sigma_theta: np.ndarray                  # (3M, 3M), order ``included``
    shape_scale: dict[str, float]
    prior_scale: dict[str, float]
    Omega: sp.csr_matrix
    xi: np.ndarray
    mu: np.ndarray
    slices: dict[tuple, slice]
    base_cov: dict[tuple, np.ndarray]        # diagonal blocks of Omega^-1
    K: np.ndarray                            # (n, 3M) d mu / d theta
    versions: dict[str, int]
    fit: joint.JointFit | None = None
    posts: dict[str, LocalPosterior] = field(default_factory=dict)
    ci_groups: list = field(default_factory=list)
    scales: dict = field(default_factory=dict)   # name -> the scale its map was fused at (fit_scales)
    links: tuple = ()                        # pairs of fused maps sharing >= joint.MIN_COMMON landmarks
    links_complete: bool = True              # False: `links` is a spanning forest of them (_links)

    def theta_cols(self, name: str) -> slice:
        i = self.included.index(name)
        return slice(3 * i, 3 * i + 3)

    def covariance(self, key: tuple) -> np.ndarray:
        """Sigma_ll = (Omega^-1)_ll + K_l Sigma_theta K_l^T for a variable of the fused map."""
        s = self.slices[key]
        Kl = self.K[s]
        return self.base_cov[key] + Kl @ self.Sigma_theta @ Kl.T


def _state_jacobian(mu_t: np.ndarray, t: np.ndarray) -> np.ndarray:
    """G = d(T (+) state)/dT at the transformed mean mu_t: [I, J (mu_xy - t)] per position."""
    n = mu_t.shape[0]
    G = np.zeros((n, 3))
    pos = np.r_[0, np.arange(3, n, 2)]
    G[pos, 0] = 1.0
    G[pos + 1, 1] = 1.0
    # d(R p + t)/dalpha = J R p = J (p' - t)
    G[pos, 2] = -(mu_t[pos + 1] - t[1])
    G[pos + 1, 2] = mu_t[pos] - t[0]
    G[2, 2] = 1.0
    return G


def _ci_groups(preps: list[Prepared]) -> list[list[int]]:
    """Groups of posteriors linked by overlapping sources (connected components)."""
    n = len(preps)
    parent = list(range(n))

    def find(a):
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for a in range(n):
        for b in range(a + 1, n):
            if preps[a].sources & preps[b].sources:
                ra, rb = find(a), find(b)
                parent[max(ra, rb)] = min(ra, rb)
    groups: dict[int, list[int]] = {}
    for i in range(n):
        groups.setdefault(find(i), []).append(i)
    return [groups[k] for k in sorted(groups)]


def _fuse(preps: list[Prepared], T: dict, s2: dict, Sigma_theta: np.ndarray, frame: str, members, excluded,
          T_all, T_cov_all, fit, k2, Sigma_lambda: np.ndarray | None = None) -> Consensus:
    names = tuple(p.post.robot for p in preps)
    slices: dict[tuple, slice] = {}
    n = 0
    for nm in names:
        slices[("robot", nm)] = slice(n, n + 3)
        n += 3
    for j in sorted({int(j) for p in preps for j in p.post.ids}):
        slices[("landmark", j)] = slice(n, n + 2)
        n += 2
    groups = _ci_groups(preps)
    weight = {}
    for g in groups:
        for i in g:
            # covariance intersection with equal weights inside a group of dependent posteriors
            weight[i] = 1.0 / len(g)
    links, complete = _links(preps)
    dense = n <= DENSE_MAX
    rows, cols, vals = [], [], []
    Od = np.zeros((n, n)) if dense else None
    xi = np.zeros(n)
    M = len(preps)
    lam = Sigma_lambda is not None
    # the offsets' columns, then (maps fused at estimated scales) one column per map's log-scale
    B = np.zeros((n, 3 * M + (M if lam else 0)))
    for i, p in enumerate(preps):
        post = p.post
        Ti = np.asarray(T[post.robot], dtype=float)
        # Omega_i' = A Omega A^T,  xi_i' = A xi + Omega_i' Tvec   (fusion.transform_information, E8)
        if dense:
            Om_t, xi_t = transform_dense(post.Omega, post.xi, Ti)
        else:
            Om_t, xi_t = transform_information(post.Omega, post.xi, Ti)
        w = weight[i] / s2[post.robot]
        target = [slices[("robot", post.robot)].start + r for r in range(3)]
        for j in post.ids:
            s = slices[("landmark", int(j))].start
            target += [s, s + 1]
        target = np.asarray(target, dtype=np.int64)
        # Omega = sum_i M_i^T Omega_i' M_i,  xi = sum_i M_i^T xi_i'   (E9, exact collapse; M_i maps the
        # origin's variables to the fused ones, so M_i^T X M_i is X with rows and columns renamed)
        if dense:
            Od[np.ix_(target, target)] += w * Om_t       # the targets of one origin are distinct
        else:
            C = Om_t.tocoo()
            rows.append(target[C.row])
            cols.append(target[C.col])
            vals.append(w * C.data)
        xi[target] += w * xi_t
        mu_t = rotation_apply(np.asarray(p.mu, dtype=float), Ti)
        G = _state_jacobian(mu_t, Ti[:2])
        # B_i = M_i^T Omega_i' G_i  (so that d mu / d theta_i = Omega^-1 B_i)
        B[target, 3 * i:3 * i + 3] += w * (Om_t @ G)
        if lam:
            # d x_fused / d lambda_i = R_i (x_i' - c_i) for every position, 0 for the headings
            c_t = rot(float(Ti[2])) @ scale_centre(post) + Ti[:2]
            g = np.zeros(len(mu_t))
            pos = np.r_[0, np.arange(3, len(mu_t), 2)]
            g[pos] = mu_t[pos] - c_t[0]
            g[pos + 1] = mu_t[pos + 1] - c_t[1]
            B[target, 3 * M + i] += w * (Om_t @ g)
    if dense:
        Od = 0.5 * (Od + Od.T)
        Omega = sp.csr_matrix(Od)
        solver = Solver(Od)
    else:
        Omega = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))
        Omega = sp.csr_matrix(0.5 * (Omega + Omega.T))
        solver = Solver(Omega)
    # mu = Omega^-1 xi
    mu = solver.mean(xi)
    # K = Omega^-1 B  (3M sparse solves)
    K = solver.solve(B) if B.shape[1] else np.zeros((n, 0))
    keys = list(slices)
    covs = solver.marginals([slices[k].start for k in keys], [slices[k].stop - slices[k].start for k in keys])
    if lam:
        # Sigma = Omega^-1 + K blockdiag(Sigma_theta, Sigma_lambda) K^T (the scales' uncertainty
        # propagated like the offsets'; their correlation with the offsets is neglected)
        Sigma_theta = sla.block_diag(Sigma_theta, Sigma_lambda)
    return Consensus(frame=frame, members=members, included=names, excluded=excluded, T=T_all, T_cov=T_cov_all,
                     Sigma_theta=Sigma_theta, shape_scale=dict(s2), prior_scale=dict(k2), Omega=Omega, xi=xi, mu=mu,
                     slices=slices, base_cov=dict(zip(keys, covs)), K=K,
                     versions={p.post.robot: int(p.post.version) for p in preps}, fit=fit,
                     posts={p.post.robot: p.post for p in preps},
                     ci_groups=[[names[i] for i in g] for g in groups if len(g) > 1],
                     links=links, links_complete=complete)


LINKS_MAX = 256    # above this many linked pairs, a group's `links` is its strongest spanning forest


def _links(preps: list[Prepared]) -> tuple[tuple[tuple[str, str], ...], bool]:
    """(the pairs of maps (name order) that share at least joint.MIN_COMMON landmarks, whether
    that is every such pair): the graph through which every fused map's offset is tied to the
    others. A robot merged with one it has no link to is merged through a chain of links.

    The pairs grow with the square of the group (3 151 of them, 75 % of a 46 KB merged
    message, for 100 maps of a swarm): above LINKS_MAX pairs only a maximum spanning forest is
    given (most common landmarks first, then names; Kruskal), which still shows every chain."""
    ids = [(p.post.robot, {int(j) for j in p.post.ids}) for p in preps]
    pairs = [(len(sa & sb), a, b) for k, (a, sa) in enumerate(ids) for b, sb in ids[k + 1:]]
    pairs = [(c, a, b) for c, a, b in pairs if c >= joint.MIN_COMMON]
    if len(pairs) <= LINKS_MAX:
        return tuple((a, b) for _c, a, b in pairs), True
    parent = {nm: nm for nm, _ in ids}

    def find(x):
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    tree = []
    for _c, a, b in sorted(pairs, key=lambda t: (-t[0], t[1], t[2])):
        ra, rb = find(a), find(b)
        if ra != rb:
            parent[max(ra, rb)] = min(ra, rb)
            tree.append((a, b))
    return tuple(sorted(tree)), False


def rotation_apply(mu: np.ndarray, T) -> np.ndarray:
    """T (+) state: positions rotated and shifted, the heading rotated (mu' = A mu + Tvec)."""
    out = mu.copy()
    R = rot(float(T[2]))
    pos = np.r_[0, np.arange(3, mu.shape[0], 2)]
    P = np.stack([mu[pos], mu[pos + 1]], axis=1) @ R.T + np.asarray(T[:2], dtype=float)
    out[pos], out[pos + 1] = P[:, 0], P[:, 1]
    out[2] = mu[2] + float(T[2])
    return out


def solve(preps: dict[str, Prepared], scale_sigma: float | None = joint.SCALE_PRIOR_SD) -> list[Consensus]:
    """Every group's consensus from the prepared posteriors (keyed by robot name)."""
    names = sorted(preps)
    maps = [preps[nm].map_input for nm in names]
    out: list[Consensus] = []
    queue = [g for g in joint.components(maps)]
    excluded_all: dict[str, str] = {}
    while queue:
        group = queue.pop(0)
        gnames = tuple(mp.name for mp in group)
        if len(group) < 2:
            continue
        # with map scales the included maps are fitted after rescaling (_rescaled): the screen's
        # own final fit of them would be thrown away
        scaling = scale_sigma is not None and len(group) >= SCALE_MIN_MAPS
        try:
            sc = joint.screen(group, final_fit=not scaling)
        except GeometryError as e:
            for nm in gnames:
                excluded_all[nm] = f"offsets not observable: {e}"
            continue
        if sc.excluded:
            excluded_all.update(sc.excluded)
            inc = [mp for mp in group if mp.name in sc.included]
            sub = joint.components(inc)
            if len(sub) > 1:
                queue = sub + queue
                continue
        f = sc.fit
        if len(sc.included) < 2:
            continue
        fused_preps = {nm: preps[nm] for nm in sc.included}
        scales, S_lam = {}, None
        if scaling and len(sc.included) >= SCALE_MIN_MAPS:
            fused_preps, scales, S_lam, f = _rescaled(fused_preps, sc.included, scale_sigma, f)
        if f is None:
            try:        # the rigid fit of the included maps (no scales: too few left, or not estimable)
                f = joint.fit([preps[nm].map_input for nm in sc.included])
            except GeometryError as e:
                for nm in gnames:
                    excluded_all[nm] = f"offsets not observable: {e}"
                continue
        frame = "world" if any(preps[nm].post.frame == "world" for nm in sc.included) else f"{sc.included[0]}/start"
        T = {nm: f.T_of(nm) for nm in f.names}
        T_cov = {nm: f.cov_of(nm) for nm in f.names}
        s2 = {nm: float(f.shape_scale[i]) for i, nm in enumerate(f.names)}
        k2 = {nm: float(f.prior_scale[i]) for i, nm in enumerate(f.names)}
        T_all, Tc_all = dict(T), dict(T_cov)
        for nm in gnames:
            if nm in T:
                continue
            one = joint.fit_one(preps[nm].map_input, f, 1.0)
            if one is not None:
                T_all[nm], Tc_all[nm] = one["T"], one["cov"]
        exc = {nm: excluded_all[nm] for nm in gnames if nm in excluded_all}
        cons = _fuse([fused_preps[nm] for nm in f.names], T, s2, f.cov_excess, frame, gnames, exc, T_all, Tc_all, f, k2,
                     S_lam)
        cons.scales = scales
        out.append(cons)
    return out


def _rescaled(preps: dict[str, Prepared], names, sigma: float, f: joint.JointFit):
    """The included maps scaled to their common scale (joint.fit_scales), and their joint fit."""
    names = list(names)
    try:
        sf = joint.fit_scales([preps[nm].map_input for nm in names],
                              np.array([scale_centre(preps[nm].post) for nm in names]), sigma)
    except GeometryError:
        return preps, {}, None, f
    out, scales = {}, {}
    for nm, lam in zip(names, sf.log_scale):
        k = float(np.exp(lam))
        scales[nm] = k
        p = preps[nm]
        out[nm] = p if abs(k - 1.0) < 1e-12 else prepare_scaled(p, k)
    try:
        f2 = joint.fit([out[nm].map_input for nm in names])
    except GeometryError:
        return preps, {}, None, f
    return out, scales, sf.log_scale_cov, f2


def view(cons: Consensus, self_name: str, own: Prepared | None = None, light: bool = False) -> FusedMap:
    """The consensus expressed in ``self_name``'s own frame (module docstring, step 5).
    ``light``: only what a ``Merged/1`` message carries (landmarks, the own pose, the offsets, the
    peers' pose means): no information form (``Omega``, ``xi``, ``mu`` and ``slices`` empty) and
    no covariance of a peer's pose (NaN), at a fraction of the cost (a member serving its view to
    every other member, merge turns)."""
    own_post = own.post if own is not None else cons.posts.get(self_name)
    own_frame = own_post.frame if own_post is not None else cons.frame
    world = cons.frame == "world" and own_frame == "world"
    if world:
        T_a = np.zeros(3)
        E_cols = None
        Sa = None
    else:
        if self_name not in cons.T:
            raise MergeError(f"{self_name!r} has no offset estimate in this group")
        T_a = np.asarray(cons.T[self_name], dtype=float)
        E_cols = cons.theta_cols(self_name) if self_name in cons.included else None
        Sa = None if E_cols is not None else cons.T_cov[self_name]
    Ra = rot(float(T_a[2]))
    ta = T_a[:2]

    def express(key, mean, is_pose):
        """Mean and covariance of one fused variable in the own frame."""
        s = cons.slices[key]
        Kl = cons.K[s].copy()
        d = len(mean)
        if world:
            C = cons.base_cov[key] + Kl @ cons.Sigma_theta @ Kl.T
            m = mean.copy()
            if is_pose:
                m[2] = wrap_angle(m[2])
            return m, 0.5 * (C + C.T)
        E = np.zeros((d, 3))
        E[0:2, 0:2] = np.eye(2)
        E[0:2, 2] = J2 @ (mean[:2] - ta)
        if is_pose:
            E[2, 2] = 1.0
        # delta m_a = A_a^T (delta m - E delta theta_a),  delta m = delta m0 + K delta theta
        if E_cols is not None:
            Kl[:, E_cols] -= E
            C = cons.base_cov[key] + Kl @ cons.Sigma_theta @ Kl.T
        else:
            C = cons.base_cov[key] + Kl @ cons.Sigma_theta @ Kl.T + E @ Sa @ E.T
        A = np.eye(d)
        A[0:2, 0:2] = Ra.T
        C = A @ C @ A.T
        m = mean.copy()
        m[0:2] = Ra.T @ (mean[0:2] - ta)
        if is_pose:
            m[2] = wrap_angle(mean[2] - T_a[2])
        return m, 0.5 * (C + C.T)

    landmarks = _express_landmarks(cons, world, Ra, ta, E_cols, Sa)
    if light:
        no_cov = np.full((3, 3), np.nan)

        def pose_mean(nm):
            m = cons.mu[cons.slices[("robot", nm)]].copy()
            if not world:
                m[0:2] = Ra.T @ (m[0:2] - ta)
                m[2] = m[2] - T_a[2]
            m[2] = wrap_angle(m[2])
            return m, no_cov
        poses = {nm: (express(("robot", nm), cons.mu[cons.slices[("robot", nm)]], True) if nm == self_name
                      else pose_mean(nm)) for nm in cons.included}
    else:
        poses = {nm: express(("robot", nm), cons.mu[cons.slices[("robot", nm)]], True) for nm in cons.included}
    if self_name in poses:
        pose, pose_cov = poses.pop(self_name)
    elif own is not None:
        pose = own.mu[:3].copy()
        pose[2] = wrap_angle(pose[2])
        pose_cov = own.pose_cov.copy()
    else:
        pose, pose_cov = np.zeros(3), np.full((3, 3), np.nan)
    T_self_canon = inverse(T_a) if not world else np.zeros(3)
    T_self_peer = {}
    for nm, T in cons.T.items():
        if nm == self_name:
            continue
        T_self_peer[nm] = compose(T_self_canon, T) if not world else np.asarray(T, dtype=float).copy()
    if light:
        Omega, xi, mu, slices = sp.csr_matrix((0, 0)), np.zeros(0), np.zeros(0), {}
    elif world:
        Omega, xi, mu, slices = cons.Omega, cons.xi, cons.mu, dict(cons.slices)
    else:
        Omega, xi = transform_information(cons.Omega, cons.xi, T_self_canon, slices_layout(cons.slices))
        mu, slices = rotation_apply_all(cons.mu, cons.slices, T_self_canon), dict(cons.slices)
    frame = own_frame if own_post is not None else cons.frame
    return FusedMap(robot=self_name, frame=frame, pose=pose, pose_cov=pose_cov, peer_poses=poses,
                    landmarks=landmarks, merged_with=tuple(nm for nm in cons.included if nm != self_name),
                    T_self_peer=T_self_peer, Omega=sp.csr_matrix(Omega), xi=np.asarray(xi), mu=mu,
                    slices=slices, versions=dict(cons.versions), excluded=dict(cons.excluded),
                    links=tuple(cons.links), links_complete=cons.links_complete, scales=dict(cons.scales))


def _express_landmarks(cons: Consensus, world: bool, Ra, ta, E_cols, Sa) -> dict:
    """``view``'s ``express`` for every landmark at once (the same formulas, vectorised)."""
    keys = [k for k in cons.slices if k[0] == "landmark"]
    if not keys:
        return {}
    starts = np.array([cons.slices[k].start for k in keys])
    idx = np.stack([starts, starts + 1], axis=1)                        # (L, 2)
    means = cons.mu[idx]                                                # (L, 2)
    Kl = cons.K[idx]                                                    # (L, 2, 3M)
    base = np.stack([cons.base_cov[k] for k in keys])                   # (L, 2, 2)
    if world:
        C = base + Kl @ cons.Sigma_theta @ np.swapaxes(Kl, 1, 2)
        C = 0.5 * (C + np.swapaxes(C, 1, 2))
        return {k[1]: (means[i].copy(), C[i]) for i, k in enumerate(keys)}
    # E = [I, J (m - t_a)] per landmark
    E = np.zeros((len(keys), 2, 3))
    E[:, 0, 0] = E[:, 1, 1] = 1.0
    E[:, :, 2] = (means - ta) @ J2.T
    if E_cols is not None:
        Kl = Kl.copy()
        Kl[:, :, E_cols] -= E
        C = base + Kl @ cons.Sigma_theta @ np.swapaxes(Kl, 1, 2)
    else:
        C = base + Kl @ cons.Sigma_theta @ np.swapaxes(Kl, 1, 2) + E @ Sa @ np.swapaxes(E, 1, 2)
    C = Ra.T @ C @ Ra
    C = 0.5 * (C + np.swapaxes(C, 1, 2))
    m = (means - ta) @ Ra                                               # R_a^T (m - t_a), row-wise
    return {k[1]: (m[i], C[i]) for i, k in enumerate(keys)}


def rotation_apply_all(mu: np.ndarray, slices: dict, T) -> np.ndarray:
    """T (+) every pose and landmark of a fused state laid out by ``slices``."""
    out = mu.copy()
    R = rot(float(T[2]))
    t = np.asarray(T[:2], dtype=float)
    for key, s in slices.items():
        out[s.start:s.start + 2] = R @ mu[s.start:s.start + 2] + t
        if key[0] == "robot":
            out[s.start + 2] = mu[s.start + 2] + float(T[2])
    return out


def _view_of(groups: list[Consensus], name: str, preps: dict[str, Prepared], light: bool = False) -> FusedMap | None:
    """``name``'s fused map from a solved set of groups: its group's view, with every posterior
    held but not fused in it listed under ``excluded``."""
    for g in groups:
        if name in g.members and (name in g.T or g.frame == "world"):
            fused = view(g, name, preps[name], light=light)
            others = {nm: r for gg in groups if gg is not g for nm, r in gg.excluded.items()}
            for nm in sorted(set(preps) - set(g.members)):
                others.setdefault(nm, "no common landmarks with this robot's group "
                                      f"(a free map needs {joint.MIN_COMMON} shared with it)")
            fused.excluded.update(others)
            return fused
    return None


def joint_landmark_cov(cons: Consensus, ids) -> np.ndarray:
    """Sigma_LL = (Omega^-1)_LL + K_L Sigma_theta K_L^T of the landmarks ``ids`` (canonical
    frame, in that order): for NEES over a whole map; dense, small maps only."""
    idx = np.concatenate([np.arange(cons.slices[("landmark", int(j))].start, cons.slices[("landmark", int(j))].stop)
                          for j in ids])
    E = np.zeros((cons.Omega.shape[0], len(idx)))
    E[idx, np.arange(len(idx))] = 1.0
    S = Solver(cons.Omega).solve(E)[idx, :]
    KL = cons.K[idx]
    S = S + KL @ cons.Sigma_theta @ KL.T
    return 0.5 * (S + S.T)


class Merger:
    """A robot's merging state: prepared posteriors and the last consensus, cached by version.

    ``merge(own, peers)`` recomputes only what changed: a posterior is prepared once per
    version (its marginals: the expensive sparse solves), and the offsets and the fused map
    are recomputed only when the set of versions differs from the last call's.
    """

    def __init__(self, name: str, scale_sd: float = joint.SCALE_PRIOR_SD) -> None:
        self.name = name
        self.scale_sd = float(scale_sd)      # 0: rigid offsets only (solve's scale_sigma None)
        self._prep: dict[str, Prepared] = {}
        self._last_key: tuple | None = None
        self._last: tuple[FusedMap | None, list[Consensus]] = (None, [])
        self._last_solved: tuple = (None, [], {})
        self.stats = {"prepared": 0, "solved": 0, "cached": 0}

    def prepared(self, post: LocalPosterior, sources=None) -> Prepared:
        p = self._prep.get(post.robot)
        src = frozenset(sources) if sources else frozenset([post.robot])
        if p is None or p.key != post_key(post) or p.sources != src:
            p = prepare(post, src)
            self._prep[post.robot] = p
            self.stats["prepared"] += 1
        return p

    def merge(self, own: LocalPosterior, peers: dict[str, LocalPosterior] | list,
              sources: dict | None = None) -> tuple[FusedMap | None, bool]:
        """(the fused map in the own frame or None, whether it was recomputed)."""
        sources = sources or {}
        plist = list(peers.values()) if isinstance(peers, dict) else list(peers)
        posts = {own.robot: own}
        for p in plist:
            if p.robot in posts:
                raise MergeError(f"origin {p.robot!r} given twice: each origin is counted exactly once")
            posts[p.robot] = p
        for nm in list(self._prep):
            if nm not in posts:
                del self._prep[nm]
        preps = {nm: self.prepared(p, sources.get(nm)) for nm, p in posts.items()}
        key = tuple(sorted((nm, p.key, tuple(sorted(p.sources))) for nm, p in preps.items()))
        if key == self._last_key:
            self.stats["cached"] += 1
            return self._last[0], False
        groups = solve(preps, scale_sigma=self.scale_sd if self.scale_sd > 0 else None)
        self.stats["solved"] += 1
        fused = _view_of(groups, own.robot, preps)
        self._last_key = key
        self._last = (fused, groups)
        self._last_solved = (fused, groups, preps)    # one assignment: view_for may run in another thread
        return fused, True

    def view_for(self, viewer: str, light: bool = True) -> FusedMap | None:
        """The last consensus computed, in ``viewer``'s frame: exactly the fused map ``viewer``
        computes from the same posteriors (means, covariances and offsets), for a member that
        takes this robot's consensus instead of computing it (slam.merge_turns); ``light``: what
        its ``Merged/1`` message carries (``view``). None when ``viewer`` is not placed in this
        robot's group."""
        fused, groups, preps = self._last_solved
        if viewer not in preps or fused is None:
            return None
        mine = next((g for g in groups if self.name in g.members), None)
        if mine is None or viewer not in mine.members:
            return None
        return _view_of(groups, viewer, preps, light=light)

    @property
    def groups(self) -> list[Consensus]:
        return self._last[1]
