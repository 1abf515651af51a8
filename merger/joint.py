"""Joint estimate of every map's frame offset, with its uncertainty, from all maps at once.

Pure core (numpy/scipy, no I/O). Book symbols (Thrun, Burgard & Fox, *Probabilistic
Robotics*, ch. 11-12): ``Omega`` information matrix, ``xi`` information vector, ``mu`` mean;
R is motion noise and Q measurement noise (neither appears here). Frames: ``T_ref_i`` =
``(t_i, alpha_i)`` is the pose of map i's frame in the reference frame, a point maps as
``p_ref = R(alpha_i) p_i + t_i`` (fleetlib.se2).

The problem (a small GraphSLAM-style least squares, PR eq. 11.3-11.4: the negative log
posterior as a sum of quadratic terms), over theta = (T_ref_1 .. T_ref_M) and the positions
m of the landmarks in the reference frame::

    J(theta, m) = sum_i e_i^T (s_i^2 C_i)^-1 e_i + sum_{i in world} theta_i^T (kappa_i^2 P_i)^-1 theta_i
    e_i = p_i - R(alpha_i)^T (m_{L_i} - t_i)             (map i's landmarks, in map i's frame)

* ``p_i`` (2 k_i) are map i's landmark means and ``C_i`` their *joint* marginal covariance
  (``Sigma = Omega^-1`` restricted to those landmarks: the exact marginal of the posterior, the
  robot pose and the other landmarks integrated out). Above ``MAX_JOINT`` landmarks per map
  the caller may give block-diagonal marginals instead (an approximation: it ignores the
  correlation between landmarks of one map).
* Known start poses (maps in the world frame): a prior ``theta_i ~ N(0, kappa_i^2 P_i)`` on
  the residual offset. ``P_i = (G_i^T Omega_i G_i)^-1`` is the posterior's own uncertainty of a
  rigid displacement of its whole state (G_i = d(T (+) state)/dT at T = 0): how well the start
  pose pins the map, the heading drift before the first landmarks included. ``kappa_i^2`` scales
  it to what the data show (variance components, below). Without any prior the gauge is fixed
  by ``theta_ref = 0`` for the first map (``gauge``).
* Gauss-Newton, ``H dx = -g`` with ``H = sum A^T W A``, ``g = sum A^T W e`` and
  ``de/dt_i = R_i^T``, ``de/dalpha_i = R_i^T J (m - t_i)``, ``de/dm = -R_i^T``
  (``J = [[0, -1], [1, 0]]``); the parameter covariance is ``Sigma_x = H^-1`` at the optimum.
* Variance components (Foerstner 1979; Koch, *Parameter Estimation and Hypothesis Testing in
  Linear Models*, sec. 3.6.3): for a group g of terms, ``sigma_g^2 = e_g^T W_g e_g / r_g`` with
  the redundancy ``r_g = n_g - tr(W_g A_g Sigma_x A_g^T)``, iterated to a fixed point. Groups:
  each map's landmark residuals (``s_i^2``: a map more confident about its shape than its
  disagreement with the others allows, e.g. from SEIF sparsification) and each world map's
  prior (``kappa_i^2``: a start pose that pins its map less well than its filter claims).
  Both are floored at 1: the data may show that a map is overconfident, never make it more
  confident than it says.
* A map inconsistent with everybody (a diverged filter): leave-one-out. The others are fitted
  without map i, then map i alone is fitted to their landmarks (its best offset, 3 dof) and
  ``chi2_i = e^T (s_ref^2 C_i + R^T Sigma_m R)^-1 e ~ chi2(2 k_i - 3)`` with ``s_ref^2`` the
  others' median shape factor and ``Sigma_m`` their landmark covariance. The map with the
  smallest p-value below ``P_FAIL`` is excluded, and the test is repeated. A rotated map
  (a start heading error) passes: the test is on shape, the offset is free. With two maps an
  inconsistency cannot be attributed to either one; both are kept (their shape factors absorb
  the disagreement).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
from scipy.stats import chi2 as _chi2

from fleetlib.errors import GeometryError
from fleetlib.se2 import rot, wrap_angle

J2 = np.array([[0.0, -1.0], [1.0, 0.0]])   # dR/dalpha = R J2 = J2 R
P_FAIL = 1.0e-3        # a map whose shape test has p < P_FAIL is excluded
OVERCONFIDENCE_RATIO = 4.0  # a map may be this much more overconfident than the fleet's median one
MAX_LANDMARKS = 200    # landmarks used by the offset estimate (most-shared first): bounded cost
MIN_COMMON = 2         # common landmarks a free map needs (one fixes no rotation)
SCALE_TOL = 1.0e-4
PRIOR_SCALE_MIN = 1.0
PRIOR_NU = 4.0          # Student-t degrees of freedom of the offset priors (Lange et al.'s choice)
EXCESS_MIN = 1e-6
SCALE_PRIOR_SD = 0.02    # prior sd of a map's log-scale (fit_scales; tuned on MR.CLAM Dataset 1 windows)


@dataclass(frozen=True, eq=False)
class MapInput:
    """One map as the estimator sees it: landmark means and marginal covariances, map frame."""

    name: str
    ids: np.ndarray                      # (N,) landmark ids
    means: np.ndarray                    # (N, 2)
    covs: np.ndarray                     # (N, 2, 2) marginal covariance of each landmark
    prior_cov: np.ndarray | None = None  # 3x3 P_i: a prior N(0, P_i) on T_ref_i (world frame); None: free
    frame_cov: np.ndarray | None = None  # 3x3: the map's own frame uncertainty (a free map's offset adds it)
    _pos: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "ids", np.asarray(self.ids, dtype=np.int64).reshape(-1))
        object.__setattr__(self, "means", np.asarray(self.means, dtype=float).reshape(-1, 2))
        object.__setattr__(self, "covs", np.asarray(self.covs, dtype=float).reshape(-1, 2, 2))
        if self.covs.shape[0] != len(self.ids) or self.means.shape[0] != len(self.ids):
            raise ValueError(f"map {self.name!r}: {len(self.ids)} ids, means {self.means.shape}, covs {self.covs.shape}")
        if not (np.all(np.isfinite(self.means)) and np.all(np.isfinite(self.covs))):
            raise GeometryError(f"map {self.name!r}: non-finite landmark mean or covariance")
        self._pos.update({int(j): k for k, j in enumerate(self.ids)})

    def has(self, j: int) -> bool:
        return int(j) in self._pos

    def index(self, j: int) -> int:
        return self._pos[int(j)]


@dataclass
class JointFit:
    names: tuple[str, ...]
    T: np.ndarray                  # (M, 3) T_ref_i
    cov: np.ndarray                # (3M, 3M) joint covariance of the offsets (zero rows for the gauge map)
    gauge: str | None              # map fixed at the identity (no priors), or None
    landmark_ids: np.ndarray       # (L,) landmarks in the fit
    landmarks: np.ndarray          # (L, 2) their least-squares positions, reference frame
    landmark_cov: np.ndarray       # (2L, 2L)
    shape_scale: np.ndarray        # (M,) s_i^2
    prior_scale: np.ndarray        # (M,) kappa_i^2 (1 for free maps)
    chi2: np.ndarray               # (M,) e_i^T C_i^-1 e_i (unscaled)
    redundancy: np.ndarray         # (M,) r_i of each map's landmark group
    n_landmarks: np.ndarray        # (M,) landmarks of each map used
    cov_excess: np.ndarray | None = None  # (3M, 3M) with the priors at (kappa^2 - 1) P_i (module docstring)
    iterations: int = 0
    converged: bool = True

    def index(self, name: str) -> int:
        return self.names.index(name)

    def T_of(self, name: str) -> np.ndarray:
        return self.T[self.index(name)].copy()

    def cov_of(self, name: str) -> np.ndarray:
        i = self.index(name)
        return self.cov[3 * i:3 * i + 3, 3 * i:3 * i + 3].copy()


@dataclass
class Screened:
    fit: JointFit | None
    included: tuple[str, ...]
    excluded: dict[str, str]                       # name -> reason
    tests: dict[str, dict]                         # name -> the last shape test


def rigid_information(Omega, mu: np.ndarray) -> np.ndarray:
    """G^T Omega G: the information a posterior holds about a rigid displacement of its state.

    State ``[x, y, theta, m_1x, m_1y, ...]``; G = d(T (+) state)/dT at T = 0, rows
    ``[1, 0, -y]`` and ``[0, 1, x]`` for every position (pose and landmarks) and ``[0, 0, 1]``
    for the heading. Its inverse is the prior width P_i of the module docstring.
    """
    n = mu.shape[0]
    G = np.zeros((n, 3))
    pos = np.r_[0, np.arange(3, n, 2)]     # x rows of the pose and of every landmark
    G[pos, 0] = 1.0
    G[pos + 1, 1] = 1.0
    G[pos, 2] = -mu[pos + 1]               # J mu = (-y, x)
    G[pos + 1, 2] = mu[pos]
    G[2, 2] = 1.0
    I = G.T @ (Omega @ G)
    return 0.5 * (I + I.T)


def _procrustes(P: np.ndarray, Q: np.ndarray, w: np.ndarray) -> np.ndarray:
    """T minimising sum w |Q - (R P + t)|^2 (closed form, atan2; merger.align 8.1)."""
    pb, qb = w @ P / w.sum(), w @ Q / w.sum()
    A, B = P - pb, Q - qb
    C = float(w @ (A[:, 0] * B[:, 0] + A[:, 1] * B[:, 1]))
    S = float(w @ (A[:, 0] * B[:, 1] - A[:, 1] * B[:, 0]))
    if abs(C) + abs(S) < 1e-300:
        raise GeometryError("degenerate alignment: the common landmarks coincide")
    a = math.atan2(S, C)
    t = qb - rot(a) @ pb
    return np.array([t[0], t[1], a])


def _select_landmarks(maps, extra_ids=()) -> np.ndarray:
    count: dict[int, int] = {}
    for mp in maps:
        for j in mp.ids:
            count[int(j)] = count.get(int(j), 0) + 1
    extra = {int(j) for j in extra_ids}
    cand = [j for j, c in count.items() if c >= 2 or (j in extra and c >= 1)]
    cand.sort(key=lambda j: (-count[j], j))
    return np.array(sorted(cand[:MAX_LANDMARKS]), dtype=np.int64)


def _rt(a: np.ndarray) -> np.ndarray:
    """R(a)^T for an array of angles, (K, 2, 2)."""
    c, s = np.cos(a), np.sin(a)
    return np.stack([np.stack([c, s], -1), np.stack([-s, c], -1)], -2)


class _Problem:
    """The least squares of the module docstring for fixed inputs (block-diagonal marginals).

    Parameters: theta (M, 3) with the gauge map held at 0, m (L, 2); the normal equations are
    reduced to theta by the Schur complement of the (2x2 block diagonal) landmark block."""

    def __init__(self, maps: list[MapInput], L: np.ndarray, gauge: int | None):
        self.M = len(maps)
        self.L = L
        self.nL = len(L)
        lpos = {int(j): k for k, j in enumerate(L)}
        om, ol, p, C = [], [], [], []
        for i, mp in enumerate(maps):
            for k, j in enumerate(mp.ids):
                if int(j) in lpos:
                    om.append(i)
                    ol.append(lpos[int(j)])
                    p.append(mp.means[k])
                    C.append(mp.covs[k])
        self.om = np.array(om, dtype=np.int64)
        self.ol = np.array(ol, dtype=np.int64)
        self.p = np.array(p, dtype=float).reshape(-1, 2)
        self.C = np.array(C, dtype=float).reshape(-1, 2, 2)
        self.Ci = np.linalg.inv(self.C) if len(self.C) else np.zeros((0, 2, 2))
        self.Ci = 0.5 * (self.Ci + np.swapaxes(self.Ci, 1, 2))
        self.gauge = gauge
        self.free = np.array([i for i in range(self.M) if i != gauge], dtype=np.int64)
        self.fidx = (3 * self.free[:, None] + np.arange(3)).reshape(-1)
        self.has_prior = np.array([mp.prior_cov is not None for mp in maps]) & (np.arange(self.M) != (gauge if gauge is not None else -1))
        self.prior_scale_common = 1.0
        self.Pinv = np.array([np.linalg.inv(np.asarray(mp.prior_cov, float)) if mp.prior_cov is not None else np.zeros((3, 3))
                              for mp in maps])
        K = len(self.om)
        # sums over the observations of each map / of each landmark, as sparse one-hot products
        ones = np.ones(K)
        self.Sm = sp.csr_matrix((ones, (self.om, np.arange(K))), shape=(self.M, K))
        self.Sl = sp.csr_matrix((ones, (self.ol, np.arange(K))), shape=(self.nL, K))
        self.hrows = 3 * self.om[:, None] + np.arange(3)          # (K, 3): an observation's theta rows

    # e_k = p_k - R_i^T (m_l - t_i) for observation k = (map i, landmark l)
    def residuals(self, theta, m):
        Rt = _rt(theta[self.om, 2])
        d = m[self.ol] - theta[self.om, :2]
        e = self.p - (Rt @ d[:, :, None])[:, :, 0]
        return e, Rt, d

    def prior_residuals(self, theta):
        ep = theta.copy()
        ep[:, 2] = wrap_angle(ep[:, 2])
        return ep

    def cost(self, theta, m, s2, k2) -> float:
        e, _, _ = self.residuals(theta, m)
        c = float(np.sum(np.sum(e * (self.Ci @ e[:, :, None])[:, :, 0], axis=1) / s2[self.om]))
        ep = self.prior_residuals(theta)
        c += float(np.sum(np.sum(ep * (self.Pinv @ ep[:, :, None])[:, :, 0], axis=1)[self.has_prior]
                          / k2[self.has_prior]))
        return c

    def normal(self, theta, m, s2, k2):
        """Reduced normal equations: (H_red, g_red, pieces for the back substitution)."""
        M, nL = self.M, self.nL
        K = len(self.om)
        e, Rt, d = self.residuals(theta, m)
        W = self.Ci / s2[self.om][:, None, None]
        # de/dt = R^T, de/dalpha = R^T J (m - t), de/dm = -R^T
        Aa = (Rt @ (d @ J2.T)[:, :, None])[:, :, 0]
        Ath = np.concatenate([Rt, Aa[:, :, None]], axis=2)            # (K, 2, 3)
        WAth = W @ Ath
        WAthT = np.swapaxes(WAth, 1, 2)                              # (K, 3, 2)
        Htt = (self.Sm @ (np.swapaxes(Ath, 1, 2) @ WAth).reshape(K, 9)).reshape(M, 3, 3)
        gt = self.Sm @ (WAthT @ e[:, :, None])[:, :, 0]
        # H_theta_m = A_th^T W A_m = -(W A_th)^T R^T ; H_mm = R W R^T ; g_m = -(R W e)
        Htm_k = -(WAthT @ Rt)                                         # (K, 3, 2)
        RW = np.swapaxes(Rt, 1, 2) @ W
        Hmm = (self.Sl @ (RW @ Rt).reshape(K, 4)).reshape(nL, 2, 2)
        gm = -(self.Sl @ (RW @ e[:, :, None])[:, :, 0])
        ep = self.prior_residuals(theta)
        hp = self.has_prior
        Wp = self.Pinv / k2[:, None, None]
        Htt[hp] += Wp[hp]
        gt[hp] += (Wp[hp] @ ep[hp][:, :, None])[:, :, 0]
        Hmm_inv = np.linalg.inv(Hmm)
        Htm = np.zeros((3 * M, nL, 2))
        Htm[self.hrows, self.ol[:, None]] = Htm_k                     # one observation per (map, landmark)
        B = (Htm[:, :, None, :] @ Hmm_inv[None])[:, :, 0, :]          # H_theta_m H_mm^-1
        Hbd = np.zeros((3 * M, 3 * M))
        for i in range(M):
            Hbd[3 * i:3 * i + 3, 3 * i:3 * i + 3] = Htt[i]
        # Schur: H_red = H_tt - H_tm H_mm^-1 H_mt,  g_red = g_t - H_tm H_mm^-1 g_m
        Hred = Hbd - B.reshape(3 * M, -1) @ Htm.reshape(3 * M, -1).T
        gred = gt.reshape(-1) - B.reshape(3 * M, -1) @ gm.reshape(-1)
        f = self.fidx
        return 0.5 * (Hred[np.ix_(f, f)] + Hred[np.ix_(f, f)].T), gred[f], (B, Htm, Hmm_inv, gm, W, Ath, Rt, e)

    def step(self, theta, m, dth, parts, scale=1.0):
        B, Htm, Hmm_inv, gm, *_ = parts
        full = np.zeros(3 * self.M)
        full[self.fidx] = dth
        # dm_l = -H_mm^-1 (g_m + H_mt dtheta)
        rhs = gm + np.einsum("alj,a->lj", Htm, full)
        dm = -np.einsum("lij,lj->li", Hmm_inv, rhs)
        th = theta + scale * full.reshape(-1, 3)
        th[:, 2] = wrap_angle(th[:, 2])
        return th, m + scale * dm, np.concatenate([scale * dth, scale * dm.reshape(-1)])

    def covariance(self, Hred, parts):
        """(Sigma_theta (3M x 3M, gauge rows zero), Sigma_theta_m (3M x 2L), Sigma_mm (2L x 2L))."""
        B, _Htm, Hmm_inv, *_ = parts
        M, nL = self.M, self.nL
        Sf = sla.cho_solve(sla.cho_factor(Hred), np.eye(len(Hred)))
        St = np.zeros((3 * M, 3 * M))
        f = self.fidx
        St[np.ix_(f, f)] = 0.5 * (Sf + Sf.T)
        Bf = B.reshape(3 * M, -1)
        # Sigma_tm = -Sigma_t H_tm H_mm^-1 ; Sigma_mm = H_mm^-1 + (H_mm^-1 H_mt) Sigma_t (H_tm H_mm^-1)
        Stm = -St @ Bf
        Smm = Bf.T @ St @ Bf
        d = 2 * np.arange(nL)
        for a in range(2):
            for b in range(2):
                Smm[d + a, d + b] += Hmm_inv[:, a, b]
        return St, Stm, 0.5 * (Smm + Smm.T)


def _initial(pb: _Problem, maps: list[MapInput]) -> tuple[np.ndarray, np.ndarray]:
    """theta0: 0 for world maps (the prior's mean) and the gauge map; free maps by Procrustes
    against the landmarks of the maps placed so far (canonical order); m0 their mean."""
    M = len(maps)
    theta = np.zeros((M, 3))
    placed = [i for i, mp in enumerate(maps) if mp.prior_cov is not None or i == pb.gauge]
    todo = [i for i in range(M) if i not in placed]
    ids_all = np.unique(np.concatenate([mp.ids for mp in maps])) if M else np.zeros(0, np.int64)
    pos = {int(j): k for k, j in enumerate(ids_all)}

    def consensus_of(which):
        """(sum of placed positions, count) per landmark of ``ids_all``."""
        acc = np.zeros((len(ids_all), 2))
        cnt = np.zeros(len(ids_all))
        for i in which:
            k = np.array([pos[int(j)] for j in maps[i].ids], dtype=np.int64)
            np.add.at(acc, k, maps[i].means @ rot(theta[i, 2]).T + theta[i, :2])
            np.add.at(cnt, k, 1.0)
        return acc, cnt

    acc, cnt = consensus_of(placed)
    while todo:
        for i in todo:
            k = np.array([pos[int(j)] for j in maps[i].ids], dtype=np.int64)
            common = np.nonzero(cnt[k] > 0)[0]
            if len(common) >= MIN_COMMON:
                Q = acc[k[common]] / cnt[k[common], None]
                w = 2.0 / np.maximum(np.trace(maps[i].covs[common], axis1=1, axis2=2), 1e-300)
                theta[i] = _procrustes(maps[i].means[common], Q, w)
                placed.append(i)
                todo.remove(i)
                a2, c2 = consensus_of([i])
                acc, cnt = acc + a2, cnt + c2
                break
        else:
            raise GeometryError(f"map {maps[todo[0]].name!r} shares fewer than {MIN_COMMON} landmarks with the "
                                f"others: its offset is not observable")
    acc, cnt = consensus_of(range(M))
    sel = np.array([pos[int(j)] for j in pb.L], dtype=np.int64)
    m = (acc[sel] / cnt[sel, None]).reshape(-1, 2) if len(sel) else np.zeros((0, 2))
    return theta, m


def _gauss_newton(pb: _Problem, theta, m, s2, k2, max_iter: int = 30):
    cost = pb.cost(theta, m, s2, k2)
    Hred, gred, parts = pb.normal(theta, m, s2, k2)
    for it in range(1, max_iter + 1):
        if len(gred):
            try:
                dth = -sla.cho_solve(sla.cho_factor(Hred), gred)
            except (np.linalg.LinAlgError, sla.LinAlgError):
                raise GeometryError("the offsets are not observable (singular normal equations)") from None
        else:
            dth = np.zeros(0)
        scale = 1.0
        while True:
            th_n, m_n, dx = pb.step(theta, m, dth, parts, scale)
            c_n = pb.cost(th_n, m_n, s2, k2)
            if c_n <= cost * (1.0 + 1e-12) + 1e-300 or scale < 1e-3:
                break
            scale *= 0.5
        theta, m, cost = th_n, m_n, c_n
        Hred, gred, parts = pb.normal(theta, m, s2, k2)
        if float(np.max(np.abs(dx), initial=0.0)) < 1e-10 * (1.0 + float(np.max(np.abs(m), initial=0.0))):
            return theta, m, Hred, parts, it, True
    return theta, m, Hred, parts, max_iter, False


def fit(maps: list[MapInput], *, extra_ids=(), estimate_scales: bool = True, priors: bool = True,
        max_outer: int = 40) -> JointFit:
    """The joint offsets of ``maps`` (module docstring), in the order given: callers pass a
    canonical order (by name), so every robot computes the same fit from the same maps.
    ``priors=False`` ignores the world-frame priors and fixes the gauge on the first map."""
    maps = list(maps)
    if not maps:
        raise ValueError("no maps")
    if not priors:
        maps = [MapInput(mp.name, mp.ids, mp.means, mp.covs, None, mp.frame_cov) for mp in maps]
    names = tuple(mp.name for mp in maps)
    if len(set(names)) != len(names):
        raise ValueError(f"a map given twice: {names}")
    gauge = None if any(mp.prior_cov is not None for mp in maps) else 0
    pb = _Problem(maps, _select_landmarks(maps, extra_ids), gauge)
    theta, m = _initial(pb, maps)
    M = len(maps)
    s2, k2 = np.ones(M), np.ones(M)
    if estimate_scales:
        k2 = _robust_start(pb, theta, m, s2)
    # Gauss-Newton to convergence, then steps interleaved with variance component updates
    # until both the estimate and the scales are stable.
    theta, m, Hred, parts, iters, converged = _gauss_newton(pb, theta, m, s2, k2)
    if estimate_scales:
        for _outer in range(max_outer):
            St, Stm, Smm = pb.covariance(Hred, parts)
            new_s2, new_k2 = _variance_components(pb, theta, m, s2, k2, St, Stm, Smm, parts)
            stable = (np.max(np.abs(new_s2 - s2) / s2) < SCALE_TOL and np.max(np.abs(new_k2 - k2) / k2) < SCALE_TOL)
            s2, k2 = new_s2, new_k2
            theta, m, Hred, parts, it, converged = _gauss_newton(pb, theta, m, s2, k2, max_iter=1 if not stable else 30)
            iters += it
            if stable and converged:
                break
    St, Stm, Smm = pb.covariance(Hred, parts)
    # The offsets' uncertainty beyond what the posteriors carry themselves: a world map's
    # information already holds its anchoring P_i (fused as is, merger.consensus), so the
    # part to propagate is the fit with the priors at their excess width (kappa^2 - 1) P_i.
    if np.any(pb.has_prior):
        H_ex, _g, parts_ex = pb.normal(theta, m, s2, np.maximum(k2 - 1.0, EXCESS_MIN))
        St_ex = pb.covariance(H_ex, parts_ex)[0]
    else:
        St_ex = St
    red = _redundancy(pb, s2, St, Stm, Smm, parts)
    St = _with_frame_uncertainty(St, theta, maps, gauge)
    e, _, _ = pb.residuals(theta, m)
    q = np.einsum("ki,kij,kj->k", e, pb.Ci, e)
    chi2 = np.bincount(pb.om, weights=q, minlength=M)
    nl = np.bincount(pb.om, minlength=M)
    return JointFit(names=names, T=theta, cov=St, gauge=None if gauge is None else names[gauge], landmark_ids=pb.L,
                    landmarks=m, landmark_cov=Smm, shape_scale=s2, prior_scale=k2, chi2=chi2, redundancy=red, cov_excess=St_ex,
                    n_landmarks=nl, iterations=iters, converged=converged)


def _robust_start(pb: _Problem, theta, m, s2) -> np.ndarray:
    """Initial prior weights of the Student-t iteration, from leave-one-out (robust start).

    Started from equal weights, one start pose far off its map pulls the others' offsets off
    their priors too, and the iteration settles with everybody inflated (masking). So each
    world map's prior is first checked against the others': the fit without that prior gives
    theta_i and d_i^2 = theta_i^T (P_i + Sigma_ii)^-1 theta_i, and the iteration starts from
    w_i = (nu + 3) / (nu + d_i^2), i.e. kappa_i^2 = 1 / w_i (the filters' own scale)."""
    k2 = np.ones(pb.M)
    idx = np.nonzero(pb.has_prior)[0]
    if len(idx) < 3:
        return k2
    for i in idx:
        keep = pb.has_prior.copy()
        pb.has_prior = keep.copy()
        pb.has_prior[i] = False
        try:
            th, _m, H, parts, _it, _ok = _gauss_newton(pb, theta, m, s2, np.ones(pb.M), max_iter=10)
            St = pb.covariance(H, parts)[0]
        except GeometryError:
            pb.has_prior = keep
            continue
        pb.has_prior = keep
        e = th[i].copy()
        e[2] = wrap_angle(e[2])
        d2 = float(e @ np.linalg.solve(np.linalg.inv(pb.Pinv[i]) + St[3 * i:3 * i + 3, 3 * i:3 * i + 3], e))
        k2[i] = (PRIOR_NU + d2) / (PRIOR_NU + 3.0)
    return np.maximum(k2, PRIOR_SCALE_MIN)


def _with_frame_uncertainty(St: np.ndarray, theta: np.ndarray, maps: list[MapInput], gauge: int | None) -> np.ndarray:
    """The covariance of the offsets between the maps' *frames*, from that of their landmarks.

    The least squares places the maps' landmarks; a free map's frame (its start frame) sits
    in its map with the posterior's own frame uncertainty F_i (``frame_cov``), a rigid error
    that moves all its landmarks alike and that no comparison of landmarks can see. With
    T_ref_i = T_ref,map_ref (+) T_map_ref,map_i (+) T_map_i,i to first order:
        Sigma_theta_ij += J_ref,i F_ref J_ref,j^T  (the gauge map's own error, common to all)
        Sigma_theta_ii += J_i F_i J_i^T            (J_i = blockdiag(R_i, 1), right composition)
    with J_ref,i = [[1, 0, -y_i], [0, 1, x_i], [0, 0, 1]] (left composition). World maps are
    anchored by their priors instead: nothing is added for them."""
    St = St.copy()
    free = [i for i, mp in enumerate(maps) if mp.prior_cov is None and i != gauge and mp.frame_cov is not None]
    for i in free:
        Ji = np.eye(3)
        Ji[:2, :2] = rot(theta[i, 2])
        St[3 * i:3 * i + 3, 3 * i:3 * i + 3] += Ji @ np.asarray(maps[i].frame_cov, float) @ Ji.T
    if gauge is not None and maps[gauge].frame_cov is not None:
        Fg = np.asarray(maps[gauge].frame_cov, float)
        others = np.array([i for i in range(len(maps)) if i != gauge], dtype=np.int64)
        J = np.tile(np.eye(3), (len(others), 1, 1))
        J[:, 0, 2], J[:, 1, 2] = -theta[others, 1], theta[others, 0]
        Jst = J.reshape(-1, 3)                                   # the J_ref,i stacked
        idx = (3 * others[:, None] + np.arange(3)).reshape(-1)
        St[np.ix_(idx, idx)] += Jst @ Fg @ Jst.T                  # every block J_ref,i F_ref J_ref,j^T
    return 0.5 * (St + St.T)


def _redundancy(pb: _Problem, s2, St, Stm, Smm, parts) -> np.ndarray:
    """r_i = n_i - tr(W_i A_i Sigma_x A_i^T), summed over map i's observations."""
    _B, _Htm, _Hmm_inv, _gm, W, Ath, Rt, _e = parts
    K = len(pb.om)
    if K == 0:
        return np.zeros(pb.M)
    ti = 3 * pb.om[:, None] + np.arange(3)                       # (K, 3) theta columns
    li = 2 * pb.ol[:, None] + np.arange(2)                       # (K, 2) m columns
    Stt = St[ti[:, :, None], ti[:, None, :]]                     # (K, 3, 3)
    Stm = Stm[ti[:, :, None], li[:, None, :]]                    # (K, 3, 2)
    Smm = Smm[li[:, :, None], li[:, None, :]]                    # (K, 2, 2)
    Am = -Rt
    # A Sigma_x A^T = A_t S_tt A_t^T + A_t S_tm A_m^T + (.)^T + A_m S_mm A_m^T
    X = Ath @ Stt @ np.swapaxes(Ath, 1, 2)
    Y = Ath @ Stm @ np.swapaxes(Am, 1, 2)
    X = X + Y + np.swapaxes(Y, 1, 2) + Am @ Smm @ np.swapaxes(Am, 1, 2)
    tr = np.einsum("kij,kji->k", W, X)
    return np.bincount(pb.om, weights=2.0 - tr, minlength=pb.M)


def _variance_components(pb, theta, m, s2, k2, St, Stm, Smm, parts):
    e, _, _ = pb.residuals(theta, m)
    q = np.einsum("ki,kij,kj->k", e, pb.Ci, e)
    chi2 = np.bincount(pb.om, weights=q, minlength=pb.M)
    r = _redundancy(pb, s2, St, Stm, Smm, parts)
    new_s2 = s2.copy()
    ok = r > 0.5
    # s_i^2 = e_i^T C_i^-1 e_i / r_i   (Foerstner's variance component estimate, fixed point)
    new_s2[ok] = np.maximum(1.0, chi2[ok] / r[ok])
    new_k2 = k2.copy()
    ep = pb.prior_residuals(theta)
    idx = np.nonzero(pb.has_prior)[0]
    if len(idx):
        # Priors with a common scale and Student-t tails (EM / iteratively reweighted, Lange,
        # Little & Taylor 1989): kappa_i^2 = kappa^2 / w_i with
        #   w_i = (nu + 3) / (nu + d_i^2 / kappa^2),   d_i^2 = theta_i^T P_i^-1 theta_i,
        #   kappa^2 = sum_i w_i d_i^2 / sum_i r_i      (r_i the prior groups' redundancy)
        # A start pose far off its map (a 0.2 rad heading error) loses weight instead of
        # pulling every map's anchoring; the others keep the weight their filters give them.
        d2 = np.array([float(ep[i] @ pb.Pinv[i] @ ep[i]) for i in idx])
        rp = np.array([3.0 - float(np.sum(pb.Pinv[i] / k2[i] * St[3 * i:3 * i + 3, 3 * i:3 * i + 3])) for i in idx])
        # E-step (weights at the current scale, which starts at the filters' own claim, 1),
        # then M-step (the scale given the weights)
        w = (PRIOR_NU + 3.0) / (PRIOR_NU + d2 / pb.prior_scale_common)
        if rp.sum() > 0.3:
            pb.prior_scale_common = max(PRIOR_SCALE_MIN, float(np.sum(w * d2) / rp.sum()))
        new_k2[idx] = np.maximum(PRIOR_SCALE_MIN, pb.prior_scale_common / w)
    return new_s2, new_k2


def fit_one(mp: MapInput, ref: JointFit, shape_scale: float = 1.0):
    """Map ``mp`` alone against the landmarks of ``ref`` (held fixed, with their covariance).

    Returns a dict (T_ref_map, cov 3x3, chi2, dof, per-landmark chi2) or None with fewer than
    MIN_COMMON common landmarks. Per landmark: e = p - R^T (m - t), S = s^2 C + R^T Sigma_m R
    (Sigma_m the landmark's marginal in ``ref``; recomputed at every step, as in align 8.2).
    """
    pos = {int(j): k for k, j in enumerate(ref.landmark_ids)}
    ks = [k for k, j in enumerate(mp.ids) if int(j) in pos]
    if len(ks) < MIN_COMMON:
        return None
    p, C = mp.means[ks], mp.covs[ks]
    li = np.array([pos[int(mp.ids[k])] for k in ks], dtype=np.int64)
    m = ref.landmarks[li]
    Sm = np.array([ref.landmark_cov[2 * l:2 * l + 2, 2 * l:2 * l + 2] for l in li])
    w = 2.0 / np.maximum(np.trace(C, axis1=1, axis2=2), 1e-300)
    T = _procrustes(p, m, w)

    def terms(T):
        Rt = _rt(np.full(len(ks), T[2]))
        d = m - T[:2]
        e = p - np.einsum("kij,kj->ki", Rt, d)
        S = shape_scale * C + Rt @ Sm @ np.swapaxes(Rt, 1, 2)
        Si = np.linalg.inv(S)
        A = np.concatenate([Rt, np.einsum("kij,kj->ki", Rt, d @ J2.T)[:, :, None]], axis=2)
        return e, A, Si

    for _ in range(50):
        e, A, Si = terms(T)
        H = np.einsum("kia,kij,kjb->ab", A, Si, A)
        g = np.einsum("kia,kij,kj->a", A, Si, e)
        dx = -np.linalg.solve(H, g)
        T = T + dx
        T[2] = wrap_angle(T[2])
        if np.max(np.abs(dx)) < 1e-12 * (1.0 + np.max(np.abs(T[:2]))):
            break
    e, A, Si = terms(T)
    H = np.einsum("kia,kij,kjb->ab", A, Si, A)
    per = np.einsum("ki,kij,kj->k", e, Si, e)
    cov = np.linalg.inv(H)
    return {"T": T, "cov": 0.5 * (cov + cov.T), "chi2": float(per.sum()), "dof": 2 * len(ks) - 3,
            "per_landmark": {int(mp.ids[k]): float(c) for k, c in zip(ks, per)},
            "rms_m": float(np.sqrt(np.mean(np.sum(e ** 2, axis=1))))}


def screen(maps: list[MapInput], p_fail: float = P_FAIL, ratio: float = OVERCONFIDENCE_RATIO,
           final_fit: bool = True) -> Screened:
    """Fit, exclude the map most inconsistent with the others, repeat (module docstring).

    Each round fits the included maps with free offsets (a test of shape: an offset, however
    large, is never held against a map) and tests every map's residual group: under the
    hypothesis that map i is at most ``ratio`` times more overconfident than the fleet's median
    map, ``chi2_i / (ratio s^2) ~ chi2(r_i)`` with ``s^2 = max(1, median_j chi2_j / r_j)`` (a
    robust estimate of the fleet's common overconfidence) and ``r_i`` the redundancy of the
    group (the group test of adjustment theory, Koch sec. 4.4). The map with the smallest
    p-value below ``p_fail`` is excluded. Needs three maps (two cannot say which one is wrong).
    ``final_fit=False``: the included maps are not fitted with their priors at the end (``fit`` is
    None unless the last shape fit is the final one), for a caller that fits them itself.
    """
    included = list(maps)
    excluded: dict[str, str] = {}
    tests: dict[str, dict] = {}
    last = None
    while len(included) >= 3 and _connected(included):
        try:
            f = fit(included, priors=False)
        except GeometryError:
            break
        last = f
        ok = f.redundancy > 0.5
        if np.count_nonzero(ok) < 3:
            break
        factor = np.where(ok, f.chi2 / np.maximum(f.redundancy, 1e-12), np.nan)
        s2 = max(1.0, float(np.median(factor[ok])))
        worst = None
        for i, mp in enumerate(included):
            if not ok[i]:
                continue
            p = float(_chi2.sf(f.chi2[i] / (ratio * s2), f.redundancy[i]))
            tests[mp.name] = {"chi2": float(f.chi2[i]), "redundancy": float(f.redundancy[i]),
                              "factor": float(factor[i]), "fleet_factor": s2, "p": p}
            if p < p_fail and (worst is None or p < worst[0]):
                worst = (p, i)
        if worst is None:
            break
        p, i = worst
        t = tests[included[i].name]
        excluded[included[i].name] = (
            f"map inconsistent with the others: its landmarks' chi2 is {t['chi2']:.1f} for {t['redundancy']:.1f} "
            f"redundant dof after its best offset, {t['factor']:.1f} times its covariance where the fleet's "
            f"median map shows {s2:.1f} (p = {p:.1e} for at most {ratio:g} times)")
        included = [o for k, o in enumerate(included) if k != i]
    if last is not None and last.names == tuple(mp.name for mp in included) and all(mp.prior_cov is None for mp in included):
        f = last            # no priors: the shape fit of the last round is the final fit
    else:
        f = fit(included) if included and final_fit else None
    return Screened(fit=f, included=tuple(mp.name for mp in included), excluded=excluded, tests=tests)


def _connected(maps: list[MapInput]) -> bool:
    """Maps linked through >= MIN_COMMON shared landmarks (pairwise) into one component."""
    if len(maps) <= 1:
        return True
    sets = [set(int(j) for j in mp.ids) for mp in maps]
    seen, todo = {0}, [0]
    while todo:
        a = todo.pop()
        for b in range(len(maps)):
            if b not in seen and len(sets[a] & sets[b]) >= MIN_COMMON:
                seen.add(b)
                todo.append(b)
    return len(seen) == len(maps)


def components(maps: list[MapInput]) -> list[list[MapInput]]:
    """Groups of maps whose offsets are jointly observable, each in canonical (input) order.

    World-frame maps (with a prior) form one group with every free map linked to any of them;
    maps link through >= MIN_COMMON common landmarks (pairwise)."""
    n = len(maps)
    sets = [set(int(j) for j in mp.ids) for mp in maps]
    parent = list(range(n))

    def find(a):
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    def union(a, b):
        ra, rb = find(a), find(b)
        if ra != rb:
            parent[max(ra, rb)] = min(ra, rb)

    world = [i for i, mp in enumerate(maps) if mp.prior_cov is not None]
    for a in world[1:]:
        union(world[0], a)
    for a in range(n):
        for b in range(a + 1, n):
            if len(sets[a] & sets[b]) >= MIN_COMMON:
                union(a, b)
    groups: dict[int, list[MapInput]] = {}
    for i in range(n):
        groups.setdefault(find(i), []).append(maps[i])
    return [groups[k] for k in sorted(groups)]


# --------------------------------------------------------------------------------------
# map scales (similarity offsets)
# --------------------------------------------------------------------------------------
@dataclass
class ScaleFit:
    names: tuple[str, ...]
    log_scale: np.ndarray          # (M,) lambda_i: map i is scaled by exp(lambda_i) about its centre
    log_scale_sd: np.ndarray       # (M,) their standard deviations (the normal equations' inverse)
    log_scale_cov: np.ndarray      # (M, M) their joint covariance
    shape_scale: np.ndarray        # (M,) s_i^2 of the similarity fit (variance components)
    iterations: int = 0


def fit_scales(maps: list[MapInput], centres: np.ndarray, sigma: float, max_outer: int = 8) -> ScaleFit:
    """Each map's scale relative to the others, from their common landmarks, with prior 1.

    The rigid problem of the module docstring with one more unknown per map, a log-scale
    ``lambda_i`` about the map's centre ``c_i`` (its robot's start position: the point its
    odometry drifts away from), and a prior ``lambda_i ~ N(0, sigma^2)``::

        p_ref = R(alpha_i) (c_i + exp(lambda_i) (p_i - c_i)) + t_i
        e_i   = p_i - c_i - exp(-lambda_i) (R_i^T (m_L - t_i) - c_i)

    A filter whose odometry reports 3 % more distance than was driven places its landmarks
    about 3 % too far from its start (docs/mrclam.md measured 1.7-4 % on Dataset 1): maps that
    agree once scaled look inconsistent when aligned rigidly, and the most metric map is then
    the one taken for overconfident. Gauge: the first map's rigid offset is held at its initial
    value (the scales do not depend on it). Gauss-Newton with the landmarks eliminated (Schur
    complement on their 2x2 blocks); each map's residuals are weighted by ``C^-1 / s_i^2`` with
    the variance components re-estimated as in ``fit`` (redundancy shared in proportion to the
    observations). Needs the maps to be connected (``components``).
    """
    maps = [MapInput(mp.name, mp.ids, mp.means, mp.covs, None, mp.frame_cov) for mp in maps]
    M = len(maps)
    names = tuple(mp.name for mp in maps)
    if M < 2:
        return ScaleFit(names, np.zeros(M), np.full(M, float(sigma)), np.full((M, M), float(sigma) ** 2), np.ones(M))
    pb = _Problem(maps, _select_landmarks(maps), 0)
    theta, m = _initial(pb, maps)
    c = np.asarray(centres, dtype=float).reshape(M, 2)
    om, ol, p, Ci = pb.om, pb.ol, pb.p, pb.Ci
    K, nL = len(om), pb.nL
    lam = np.zeros(M)
    s2 = np.ones(M)
    inv_var = 1.0 / float(sigma) ** 2
    free = np.arange(3, 4 * M)                # map 0's t, alpha (the first three): the gauge
    rows = 4 * om[:, None] + np.arange(4)

    def terms(theta, m, lam):
        Rt = _rt(theta[om, 2])
        d = m[ol] - theta[om, :2]
        q = np.einsum("kij,kj->ki", Rt, d) - c[om]
        sc = np.exp(-lam[om])
        e = p - c[om] - sc[:, None] * q
        return e, Rt, d, q, sc

    def cost(theta, m, lam, s2):
        e, *_ = terms(theta, m, lam)
        return float(np.sum(np.einsum("ki,kij,kj->k", e, Ci, e) / s2[om]) + inv_var * float(lam @ lam))

    def normal(theta, m, lam, s2):
        e, Rt, d, q, sc = terms(theta, m, lam)
        W = Ci / s2[om][:, None, None]
        A = np.concatenate([sc[:, None, None] * Rt,
                            (sc[:, None] * np.einsum("kij,kj->ki", Rt, d @ J2.T))[:, :, None],
                            (sc[:, None] * q)[:, :, None]], axis=2)            # (K, 2, 4)
        Am = -sc[:, None, None] * Rt                                           # (K, 2, 2)
        WA = W @ A
        H = np.zeros((4 * M, 4 * M))
        g = np.zeros(4 * M)
        Hk = np.swapaxes(A, 1, 2) @ WA                                         # (K, 4, 4)
        gk = np.einsum("kia,ki->ka", WA, e)
        np.add.at(H, (rows[:, :, None], rows[:, None, :]), Hk)
        np.add.at(g, rows, gk)
        idx = 4 * np.arange(M) + 3
        H[idx, idx] += inv_var
        g[idx] += inv_var * lam
        Htm_k = np.swapaxes(A, 1, 2) @ (W @ Am)                               # (K, 4, 2)
        Hmm = np.zeros((nL, 2, 2))
        np.add.at(Hmm, ol, np.swapaxes(Am, 1, 2) @ W @ Am)
        gm = np.zeros((nL, 2))
        np.add.at(gm, ol, np.einsum("kai,ki->ka", np.swapaxes(Am, 1, 2) @ W, e))
        Hmm_inv = np.linalg.inv(Hmm)
        Htm = np.zeros((4 * M, nL, 2))
        Htm[rows, ol[:, None]] = Htm_k
        B = np.einsum("alj,ljk->alk", Htm, Hmm_inv)                           # H_tm H_mm^-1
        Hred = H - B.reshape(4 * M, -1) @ Htm.reshape(4 * M, -1).T
        gred = g - B.reshape(4 * M, -1) @ gm.reshape(-1)
        Hf = Hred[np.ix_(free, free)]
        return 0.5 * (Hf + Hf.T), gred[free], (Htm, Hmm_inv, gm), e

    def step(theta, m, lam, dth, parts, a):
        Htm, Hmm_inv, gm = parts
        full = np.zeros(4 * M)
        full[free] = dth
        dm = -np.einsum("lij,lj->li", Hmm_inv, gm + np.einsum("alj,a->lj", Htm, full))
        x = full.reshape(M, 4)
        th = theta + a * x[:, :3]
        th[:, 2] = wrap_angle(th[:, 2])
        return th, m + a * dm, lam + a * x[:, 3], a * np.max(np.abs(np.r_[full, dm.reshape(-1)]), initial=0.0)

    iters = 0
    n_obs = np.bincount(om, minlength=M) * 2.0
    redundancy_total = 2.0 * K + M - (len(free) + 2 * nL)
    for _outer in range(max_outer):
        for _ in range(30):
            iters += 1
            Hf, gf, parts, _e = normal(theta, m, lam, s2)
            try:
                dth = -sla.cho_solve(sla.cho_factor(Hf), gf)
            except (np.linalg.LinAlgError, sla.LinAlgError):
                raise GeometryError("the map scales are not observable (singular normal equations)") from None
            c0, a = cost(theta, m, lam, s2), 1.0
            while True:
                th_n, m_n, lam_n, moved = step(theta, m, lam, dth, parts, a)
                if cost(th_n, m_n, lam_n, s2) <= c0 * (1.0 + 1e-12) + 1e-300 or a < 1e-3:
                    break
                a *= 0.5
            theta, m, lam = th_n, m_n, lam_n
            if moved < 1e-10:
                break
        # variance components, the redundancy shared in proportion to each map's observations
        e, *_ = terms(theta, m, lam)
        chi2 = np.bincount(om, weights=np.einsum("ki,kij,kj->k", e, Ci, e), minlength=M)
        r = n_obs * max(redundancy_total, 0.0) / max(float(n_obs.sum()), 1.0)
        new = np.where(r > 0.5, np.maximum(1.0, chi2 / np.maximum(r, 1e-12)), s2)
        done = np.max(np.abs(new - s2) / s2) < 1e-3
        s2 = new
        if done:
            break
    Hf, *_ = normal(theta, m, lam, s2)
    cov = np.zeros((4 * M, 4 * M))
    cov[np.ix_(free, free)] = sla.cho_solve(sla.cho_factor(Hf), np.eye(len(free)))
    li = 4 * np.arange(M) + 3
    Sl = 0.5 * (cov[np.ix_(li, li)] + cov[np.ix_(li, li)].T)
    return ScaleFit(names=names, log_scale=lam, log_scale_sd=np.sqrt(np.maximum(np.diag(Sl), 0.0)), log_scale_cov=Sl,
                    shape_scale=s2, iterations=iters)
