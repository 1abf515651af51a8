"""Estimate T_self_peer = (x, y, alpha) between two robots' frames, with gating.

Pure core (numpy only, no I/O). Convention (fleetlib.se2): ``T_a_b`` is the pose of frame b
in frame a, so a point maps as ``p_self = R(alpha) p_peer + t`` with ``t = (x, y)``.
Book symbols as in *Probabilistic Robotics* ch. 12: Q is measurement noise (here the 2x2
range-bearing noise of a robot-to-robot sighting), S a residual covariance.

Sources (docs/seif.md, estimating the transform between two frames; book section 12.11):
* 8.1 closed-form weighted 2-D Procrustes, atan2 form (never a reflection);
* 8.2 full-covariance refinement, residual r_a = q_a - R p_a - t with
  S_a = Sigma_q,a + R Sigma_p,a R^T recomputed each step, transform covariance (J^T S^-1 J)^-1;
* 8.3 one common landmark fixes no rotation (Jacobian rank 2): returns None; robot-to-robot
  sightings (range, bearing), alone when mutual (relative heading pi + beta_kj - beta_jk) or
  with one landmark;
* 8.4 RANSAC with 2-point minimal sets (exhaustive up to ``max_hypotheses`` pairs, else a
  seeded random sample), MSAC scoring, chi-square gating chi2_2(0.99) = 9.21, refine on the
  inliers and re-gate until the inlier set is stable; a majority of consistent constraints
  is required and two disjoint, equally supported hypotheses count as ambiguous (None).
  Alternatively (``gating="pcm"``) PCM: the maximum clique of pairwise distance-consistent
  landmark pairs (chi2_1(0.99) = 6.63) seeds the inlier set.

Every constraint, landmark pair or sighting, also yields one point pair (its point in the
peer frame and in the self frame): a sighting of the peer gives the peer's position in both
frames, a sighting of self by the peer gives self's position in both. The closed form and
the RANSAC hypotheses use these point pairs; scoring and refinement use each constraint's own
residual and covariance.

Cross-correlations between constraints from the same posterior (the shared drift offset of
section 8.2) are ignored: each constraint is weighted by its own marginal covariance.
Too little data returns None; degenerate geometry raises GeometryError.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np

from fleetlib.errors import GeometryError
from fleetlib.se2 import rot, wrap_angle

from . import posterior as _post

CHI2_2_99 = 9.21          # chi-square, 2 dof, 99 % (seif.md 8.4)
CHI2_1_99 = 6.63          # chi-square, 1 dof, 99 % (PCM, seif.md 8.4)
CHI2_1_999 = 10.83        # chi-square, 1 dof, 99.9 %: consistency of exactly two constraints
SIGMA_ALPHA_MAX_RAD = 0.1  # rotation observability threshold (seif.md 8.3)
COINCIDENT_M = 1e-6       # points closer than this are the same point
J2 = np.array([[0.0, -1.0], [1.0, 0.0]])  # dR/dalpha = R J


@dataclass(frozen=True)
class LandmarkPair:
    """A landmark seen by both robots: mean and marginal covariance in each frame."""

    id: int
    mean_self: np.ndarray   # q_a, self frame
    cov_self: np.ndarray    # Sigma_q,a
    mean_peer: np.ndarray   # p_a, peer frame
    cov_peer: np.ndarray    # Sigma_p,a


@dataclass(frozen=True)
class Sighting:
    """Observer robot measured (range, bearing) to the observed robot's marker.

    ``observer_pose`` is the observer's pose estimate in its own frame at that instant (3x3
    ``observer_cov``); ``observed_pose`` the observed robot's estimate, same instant, in its
    own frame. ``Q`` is the 2x2 (range, bearing) measurement noise.
    """

    observer: str
    observed: str
    range_m: float
    bearing_rad: float
    Q: np.ndarray
    observer_pose: np.ndarray
    observer_cov: np.ndarray
    observed_pose: np.ndarray
    observed_cov: np.ndarray
    stamp: float = 0.0


@dataclass(frozen=True)
class Alignment:
    T_self_peer: np.ndarray          # (x, y, alpha)
    cov: np.ndarray                  # 3x3, order (x, y, alpha)
    inliers: tuple                   # labels: landmark id (int) or "sighting:<a>-><b>#<i>"
    outliers: tuple
    chi2: dict = field(default_factory=dict)   # label -> r^T S^-1 r at T_self_peer
    n_constraints: int = 0

    @property
    def sigma_alpha(self) -> float:
        return math.sqrt(max(float(self.cov[2, 2]), 0.0))


def relative_heading_from_mutual(beta_kj: float, beta_jk: float) -> float:
    """theta_j - theta_k from mutual bearings (k sees j at beta_kj, j sees k at beta_jk), 8.3."""
    # theta_rel = pi + beta_kj - beta_jk
    return wrap_angle(math.pi + beta_kj - beta_jk)


def range_bearing(obs_pose, target_xy):
    """h = (range, bearing) from pose ``obs_pose`` to point ``target_xy``, with Jacobians.

    Returns (h (2,), H_obs (2x3), H_target (2x2)).
    """
    dx = float(target_xy[0]) - float(obs_pose[0])
    dy = float(target_xy[1]) - float(obs_pose[1])
    q = max(dx * dx + dy * dy, 1e-18)
    rho = math.sqrt(q)
    # h = (sqrt(q), atan2(dy, dx) - theta)   (book eq. for the range-bearing model, Table 12.3)
    h = np.array([rho, wrap_angle(math.atan2(dy, dx) - float(obs_pose[2]))])
    H_target = np.array([[dx / rho, dy / rho], [-dy / q, dx / q]])
    H_obs = np.array([[-dx / rho, -dy / rho, 0.0], [dy / q, -dx / q, -1.0]])
    return h, H_obs, H_target


class _Constraint:
    label: object
    p: np.ndarray      # point in the peer frame (for closed forms)
    q: np.ndarray      # the same point in the self frame
    w: float           # scalar Procrustes weight

    def residual(self, T) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(r, S, J) with J = dr/dT (2x3, T = (x, y, alpha))."""
        raise NotImplementedError


class _LandmarkConstraint(_Constraint):
    def __init__(self, pair: LandmarkPair):
        self.label = int(pair.id)
        self.q = np.asarray(pair.mean_self, dtype=float).reshape(2)
        self.p = np.asarray(pair.mean_peer, dtype=float).reshape(2)
        self.Sq = np.asarray(pair.cov_self, dtype=float).reshape(2, 2)
        self.Sp = np.asarray(pair.cov_peer, dtype=float).reshape(2, 2)
        # w_a = 2 / trace(S_a); trace(S_a) does not depend on alpha   (8.1)
        self.w = 2.0 / max(float(np.trace(self.Sq) + np.trace(self.Sp)), 1e-300)

    def residual(self, T):
        R = rot(float(T[2]))
        # r_a = q_a - R_alpha p_a - t   (8.2)
        r = self.q - R @ self.p - np.asarray(T[:2], dtype=float)
        # S_a = Sigma_q,a + R_alpha Sigma_p,a R_alpha^T   (8.2)
        S = self.Sq + R @ self.Sp @ R.T
        # dr/dt = -I, dr/dalpha = -R J p_a   (8.2)
        J = np.column_stack([-np.eye(2), -(R @ J2 @ self.p)])
        return r, S, J


class _SightingConstraint(_Constraint):
    """A range-bearing sighting between self (frame k) and peer (frame j)."""

    def __init__(self, s: Sighting, self_saw_peer: bool, label: str):
        self.label = label
        self.self_saw_peer = self_saw_peer
        self.z = np.array([float(s.range_m), float(s.bearing_rad)])
        self.Q = np.asarray(s.Q, dtype=float).reshape(2, 2)
        if self_saw_peer:
            self.x_k, self.P_k = np.asarray(s.observer_pose, float), np.asarray(s.observer_cov, float)
            self.x_j, self.P_j = np.asarray(s.observed_pose, float), np.asarray(s.observed_cov, float)
        else:
            self.x_j, self.P_j = np.asarray(s.observer_pose, float), np.asarray(s.observer_cov, float)
            self.x_k, self.P_k = np.asarray(s.observed_pose, float), np.asarray(s.observed_cov, float)
        rho, beta = self.z
        if self_saw_peer:
            # the peer's position, in the self frame from the sighting, in the peer frame from its estimate
            th = self.x_k[2] + beta
            self.q = self.x_k[:2] + rho * np.array([math.cos(th), math.sin(th)])
            self.p = self.x_j[:2].copy()
            tr = np.trace(self.P_k[:2, :2]) + self.Q[0, 0] + rho ** 2 * (self.Q[1, 1] + self.P_k[2, 2])
            tr += np.trace(self.P_j[:2, :2])
        else:
            th = self.x_j[2] + beta
            self.p = self.x_j[:2] + rho * np.array([math.cos(th), math.sin(th)])
            self.q = self.x_k[:2].copy()
            tr = np.trace(self.P_j[:2, :2]) + self.Q[0, 0] + rho ** 2 * (self.Q[1, 1] + self.P_j[2, 2])
            tr += np.trace(self.P_k[:2, :2])
        self.w = 2.0 / max(float(tr), 1e-300)

    def residual(self, T):
        R = rot(float(T[2]))
        t = np.asarray(T[:2], dtype=float)
        dRp = R @ J2 @ self.x_j[:2]
        if self.self_saw_peer:
            # target = peer position in the self frame: R p_j + t
            target = R @ self.x_j[:2] + t
            h, H_obs, H_tgt = range_bearing(self.x_k, target)
            # S = Q + H_obs P_k H_obs^T + H_tgt R P_j,xy R^T H_tgt^T   (first-order propagation)
            G = H_tgt @ R
            S = self.Q + H_obs @ self.P_k @ H_obs.T + G @ self.P_j[:2, :2] @ G.T
            dh_dT = H_tgt @ np.column_stack([np.eye(2), dRp])
        else:
            # observer = peer pose in the self frame: (R p_j + t, theta_j + alpha)
            obs = np.concatenate([R @ self.x_j[:2] + t, [self.x_j[2] + T[2]]])
            h, H_obs, H_tgt = range_bearing(obs, self.x_k[:2])
            A = np.eye(3)
            A[:2, :2] = R
            G = H_obs @ A
            S = self.Q + G @ self.P_j @ G.T + H_tgt @ self.P_k[:2, :2] @ H_tgt.T
            dobs_dT = np.array([[1.0, 0.0, dRp[0]], [0.0, 1.0, dRp[1]], [0.0, 0.0, 1.0]])
            dh_dT = H_obs @ dobs_dT
        # r = z - h(T), bearing wrapped
        r = np.array([self.z[0] - h[0], wrap_angle(self.z[1] - h[1])])
        return r, S, -dh_dT


def _procrustes(cs: list[_Constraint]) -> np.ndarray:
    """Closed-form weighted 2-D Procrustes on the constraints' point pairs (8.1)."""
    w = np.array([c.w for c in cs])
    P = np.array([c.p for c in cs])
    Qm = np.array([c.q for c in cs])
    # p_bar = sum w p / sum w,  q_bar = sum w q / sum w
    p_bar = w @ P / w.sum()
    q_bar = w @ Qm / w.sum()
    Pc, Qc = P - p_bar, Qm - q_bar
    if np.max(np.hypot(*Pc.T)) < COINCIDENT_M or np.max(np.hypot(*Qc.T)) < COINCIDENT_M:
        raise GeometryError("degenerate alignment: the common points coincide (no baseline to fix rotation)")
    # C = sum w (P_x Q_x + P_y Q_y),  S = sum w (P_x Q_y - P_y Q_x)
    C = float(w @ (Pc[:, 0] * Qc[:, 0] + Pc[:, 1] * Qc[:, 1]))
    S = float(w @ (Pc[:, 0] * Qc[:, 1] - Pc[:, 1] * Qc[:, 0]))
    if abs(C) + abs(S) < 1e-300:
        raise GeometryError("degenerate alignment: rotation undefined (C = S = 0)")
    # alpha = atan2(S, C),  t = q_bar - R_alpha p_bar
    alpha = math.atan2(S, C)
    t = q_bar - rot(alpha) @ p_bar
    return np.array([t[0], t[1], alpha])


def _eval(cs: list[_Constraint], T):
    """Stacked residuals: list of (r, S, J) and the chi2 of each constraint."""
    out = [c.residual(T) for c in cs]
    chi2 = np.array([float(r @ np.linalg.solve(S, r)) for r, S, _ in out])
    return out, chi2


def _refine(cs: list[_Constraint], T0, max_iter: int = 100) -> np.ndarray:
    """Gauss-Newton (Levenberg-Marquardt damped) on sum r^T S^-1 r over T = (x, y, alpha).

    S is recomputed at each linearisation point and held fixed within the step (8.2), so the
    iteration converges to the fixed point J^T S(T)^-1 r(T) = 0 from any nearby start.
    """
    T = np.array(T0, dtype=float)
    lam = 1e-9
    for _ in range(max_iter):
        out = [c.residual(T) for c in cs]
        Sinv = [np.linalg.inv(S) for _r, S, _J in out]
        H = np.zeros((3, 3))
        g = np.zeros(3)
        cost = 0.0
        for (r, _S, J), Si in zip(out, Sinv):
            # H = sum J^T S^-1 J,  g = sum J^T S^-1 r   (Gauss-Newton normal equations, 8.2)
            H += J.T @ Si @ J
            g += J.T @ Si @ r
            cost += float(r @ Si @ r)
        accepted = False
        for _ in range(30):
            try:
                # (H + lam diag(H)) dT = -g
                dT = np.linalg.solve(H + lam * np.diag(np.diag(H) + 1e-12), -g)
            except np.linalg.LinAlgError:
                lam *= 10.0
                continue
            Tn = T + dT
            Tn[2] = wrap_angle(Tn[2])
            rn = [c.residual(Tn)[0] for c in cs]
            cost_n = sum(float(r @ Si @ r) for r, Si in zip(rn, Sinv))
            if cost_n <= cost:
                T = Tn
                accepted = True
                lam = max(lam / 10.0, 1e-12)
                break
            lam *= 10.0
        if not accepted or np.max(np.abs(dT)) < 1e-14 * (1.0 + np.max(np.abs(T[:2]))):
            break
    return T


def _information(cs: list[_Constraint], T):
    """J^T S^-1 J at T and the singular values of the whitened stacked Jacobian."""
    out, _ = _eval(cs, T)
    rows = []
    for _r, S, J in out:
        L = np.linalg.cholesky(S)
        rows.append(np.linalg.solve(L, J))  # whitened Jacobian S^-1/2 J
    Jw = np.vstack(rows)
    return Jw.T @ Jw, np.linalg.svd(Jw, compute_uv=False)


def _constraints(pairs, sightings, self_robot, peer_robot) -> list[_Constraint]:
    cs: list[_Constraint] = []
    seen: set[int] = set()
    for pair in pairs:
        if int(pair.id) in seen:
            raise GeometryError(f"landmark {pair.id} appears twice among the common landmarks")
        seen.add(int(pair.id))
        c = _LandmarkConstraint(pair)
        for a in (c.p, c.q, c.Sp, c.Sq):
            if not np.all(np.isfinite(a)):
                raise GeometryError(f"landmark {pair.id}: non-finite mean or covariance")
        cs.append(c)
    for i, s in enumerate(sightings):
        if (s.observer, s.observed) == (self_robot, peer_robot):
            ssp = True
        elif (s.observer, s.observed) == (peer_robot, self_robot):
            ssp = False
        else:
            continue  # a sighting between other robots says nothing about this pair
        if not (np.isfinite(s.range_m) and np.isfinite(s.bearing_rad)) or s.range_m <= 0.0:
            raise GeometryError(f"sighting {i}: range must be finite and > 0")
        cs.append(_SightingConstraint(s, ssp, f"sighting:{s.observer}->{s.observed}#{i}"))
    return cs


def align(pairs: list[LandmarkPair] = (), sightings: list[Sighting] = (), *, self_robot: str = "self",
          peer_robot: str = "peer", gate_chi2: float = CHI2_2_99,
          sigma_alpha_max_rad: float = SIGMA_ALPHA_MAX_RAD, max_hypotheses: int = 400,
          rng: np.random.Generator | None = None, gating: str = "ransac") -> Alignment | None:
    """Estimate T_self_peer from common landmarks and robot-to-robot sightings.

    Returns None when the data cannot fix the transform (one landmark alone, a single
    sighting alone, rank-deficient or ill-conditioned Jacobian, sigma_alpha above
    ``sigma_alpha_max_rad``, or no majority of mutually consistent constraints). Raises
    GeometryError for coincident points or duplicate landmark ids. With three or more
    constraints, outliers are gated (RANSAC over 2-point minimal sets, then chi-square
    gating on the refined solution, iterated); ``gating="pcm"`` seeds the inlier set with the
    maximum pairwise-consistent clique of the landmark pairs instead of RANSAC.
    """
    if gating not in ("ransac", "pcm"):
        raise ValueError(f"gating must be 'ransac' or 'pcm', not {gating!r}")
    cs = _constraints(list(pairs), list(sightings), self_robot, peer_robot)
    m = len(cs)
    if m < 2:
        return None  # one landmark (or one sighting) fixes no rotation (8.3)
    labels = [c.label for c in cs]
    if m == 2:
        inl = [0, 1]
        T = _refine(cs, _procrustes(cs))
        # 4 scalar equations, 3 unknowns: 1 redundant dof to test the pair's consistency
        if float(_eval(cs, T)[1].sum()) > CHI2_1_999:
            return None  # the two constraints contradict each other (e.g. a wrong correspondence)
    else:
        if gating == "pcm":
            inl, T = _pcm_seed(cs, list(pairs), gate_chi2)
        else:
            inl, T = _ransac(cs, gate_chi2, max_hypotheses, rng)
        if inl is None:
            return None
        for _ in range(10):
            # refine on the inliers, re-gate everything on the refined solution
            T = _refine([cs[i] for i in inl], T)
            _, chi2 = _eval(cs, T)
            new = [i for i in range(m) if chi2[i] < gate_chi2]
            if len(new) < 2:
                return None  # nothing consistent survives the gate
            if new == inl:
                break
            inl = new
        if len(inl) < 2 or 2 * len(inl) <= m:
            return None  # no majority of consistent constraints: do not merge
    sub = [cs[i] for i in inl]
    info, sv = _information(sub, T)
    if sv[-1] <= 1e-9 * sv[0] or sv[-1] == 0.0:
        return None  # rank < 3: the constraints do not fix (x, y, alpha)
    cov = np.linalg.inv(info)
    # cov = (J^T S^-1 J)^-1   (8.2)
    cov = 0.5 * (cov + cov.T)
    if math.sqrt(max(cov[2, 2], 0.0)) > sigma_alpha_max_rad:
        return None  # baseline too short for the uncertainty: rotation not observable (8.3)
    _, chi2 = _eval(cs, T)
    T = np.array([T[0], T[1], wrap_angle(T[2])])
    return Alignment(T_self_peer=T, cov=cov, inliers=tuple(labels[i] for i in inl),
                     outliers=tuple(labels[i] for i in range(m) if i not in inl),
                     chi2={labels[i]: float(chi2[i]) for i in range(m)}, n_constraints=m)


class _Batch:
    """Vectorised chi2 of every constraint at many hypotheses (landmark pairs in numpy)."""

    def __init__(self, cs: list[_Constraint]):
        self.cs = cs
        self.lm = [i for i, c in enumerate(cs) if isinstance(c, _LandmarkConstraint)]
        self.other = [i for i, c in enumerate(cs) if not isinstance(c, _LandmarkConstraint)]
        self.P = np.array([cs[i].p for i in self.lm]).reshape(-1, 2)
        self.Qm = np.array([cs[i].q for i in self.lm]).reshape(-1, 2)
        self.Sp = np.array([cs[i].Sp for i in self.lm]).reshape(-1, 2, 2)
        self.Sq = np.array([cs[i].Sq for i in self.lm]).reshape(-1, 2, 2)

    def chi2(self, T) -> np.ndarray:
        out = np.empty(len(self.cs))
        if self.lm:
            R = rot(float(T[2]))
            # r_a = q_a - R p_a - t,  S_a = Sigma_q,a + R Sigma_p,a R^T   (8.2)
            r = self.Qm - self.P @ R.T - np.asarray(T[:2], dtype=float)
            S = self.Sq + R @ self.Sp @ R.T
            out[self.lm] = np.einsum("ki,ki->k", r, np.linalg.solve(S, r[:, :, None])[:, :, 0])
        for i in self.other:
            r, S, _J = self.cs[i].residual(T)
            out[i] = float(r @ np.linalg.solve(S, r))
        return out


def _pcm_seed(cs, pairs, gate):
    """Initial inliers and T from the PCM clique of the landmark pairs (plus consistent sightings)."""
    clique = set(pcm_consistent_set(pairs))
    seed = [i for i, c in enumerate(cs) if isinstance(c, _LandmarkConstraint) and c.label in clique]
    if len(seed) < 2:
        return None, None
    T = _refine([cs[i] for i in seed], _procrustes([cs[i] for i in seed]))
    chi2 = _Batch(cs).chi2(T)
    return sorted(set(seed) | {i for i in range(len(cs)) if chi2[i] < gate}), T


def _ransac(cs, gate, max_hypotheses, rng):
    """Best 2-point hypothesis (MSAC score); None if inconsistent or ambiguous."""
    m = len(cs)
    all_pairs = list(itertools.combinations(range(m), 2))
    if len(all_pairs) > max_hypotheses:
        rng = rng if rng is not None else np.random.default_rng(0)
        pick = rng.choice(len(all_pairs), size=max_hypotheses, replace=False)
        all_pairs = [all_pairs[k] for k in sorted(pick)]
    hyps = []
    try:
        hyps.append(_procrustes(cs))
    except GeometryError:
        if all(isinstance(c, _LandmarkConstraint) for c in cs):
            raise
    for i, j in all_pairs:
        a, b = cs[i], cs[j]
        if np.hypot(*(a.p - b.p)) < COINCIDENT_M or np.hypot(*(a.q - b.q)) < COINCIDENT_M:
            continue
        hyps.append(_procrustes([a, b]))
    if not hyps:
        raise GeometryError("degenerate alignment: the common points coincide")
    scored = []
    batch = _Batch(cs)
    for T in hyps:
        chi2 = batch.chi2(T)
        inl = [k for k in range(m) if chi2[k] < gate]
        score = (len(inl), -float(np.minimum(chi2, gate).sum()))
        scored.append((score, inl, T))
    scored.sort(key=lambda s: s[0], reverse=True)
    (best_score, best_inl, best_T) = scored[0]
    if len(best_inl) < 2:
        return None, None
    for score, inl, _T in scored[1:]:
        if score[0] < best_score[0]:
            break
        if len(set(inl) & set(best_inl)) <= 1:
            return None, None  # two disjoint, equally supported hypotheses: ambiguous
    return best_inl, best_T


def pcm_consistent_set(pairs: list[LandmarkPair], chi2_1: float = CHI2_1_99) -> list[int]:
    """Largest pairwise-consistent set of landmark pairs (PCM, seif.md 8.4); ids in input order.

    Pairs a, b are consistent when the rigid distance invariant holds:
    (|p_a - p_b| - |q_a - q_b|)^2 / sigma_ab^2 < chi2_1(0.99) = 6.63, with
    sigma_ab^2 = u^T (Sigma_p,a + Sigma_p,b) u + v^T (Sigma_q,a + Sigma_q,b) v. The maximum
    clique of the consistency graph is found exactly (Bron-Kerbosch with pivoting); ties go
    to the clique with the smaller summed inconsistency.
    """
    m = len(pairs)
    p = [np.asarray(x.mean_peer, float) for x in pairs]
    q = [np.asarray(x.mean_self, float) for x in pairs]
    adj = [set() for _ in range(m)]
    cost = np.zeros((m, m))
    for a in range(m):
        for b in range(a + 1, m):
            dp, dq = p[a] - p[b], q[a] - q[b]
            lp, lq = float(np.hypot(*dp)), float(np.hypot(*dq))
            if lp < COINCIDENT_M or lq < COINCIDENT_M:
                continue
            u, v = dp / lp, dq / lq
            # sigma_ab^2 = u^T (Sp_a + Sp_b) u + v^T (Sq_a + Sq_b) v
            s2 = float(u @ (pairs[a].cov_peer + pairs[b].cov_peer) @ u + v @ (pairs[a].cov_self + pairs[b].cov_self) @ v)
            # (|p_a - p_b| - |q_a - q_b|)^2 / sigma_ab^2
            d2 = (lp - lq) ** 2 / max(s2, 1e-300)
            cost[a, b] = cost[b, a] = d2
            if d2 < chi2_1:
                adj[a].add(b)
                adj[b].add(a)
    best: list[list[int]] = [[]]

    def score(c):
        return (len(c), -sum(cost[i, j] for i in c for j in c if i < j))

    def bron_kerbosch(R, Pset, X):
        if not Pset and not X:
            if score(R) > score(best[0]):
                best[0] = sorted(R)
            return
        if len(R) + len(Pset) < len(best[0]):
            return  # cannot beat the best clique
        pivot = max(Pset | X, key=lambda w: len(adj[w] & Pset))
        for w in sorted(Pset - adj[pivot]):
            bron_kerbosch(R | {w}, Pset & adj[w], X & adj[w])
            Pset = Pset - {w}
            X = X | {w}

    bron_kerbosch(set(), set(range(m)), set())
    return [int(pairs[i].id) for i in best[0]]


def landmark_pairs(self_post: _post.LocalPosterior, peer_post: _post.LocalPosterior,
                   ids=None) -> list[LandmarkPair]:
    """Common landmarks of two posteriors with exact means and marginal covariances."""
    common = sorted(set(int(i) for i in self_post.ids) & set(int(i) for i in peer_post.ids))
    if ids is not None:
        common = [i for i in common if i in {int(k) for k in ids}]
    if not common:
        return []
    ms = _post.landmark_marginals(self_post, common)
    mp = _post.landmark_marginals(peer_post, common)
    return [LandmarkPair(id=i, mean_self=ms[i][0], cov_self=ms[i][1], mean_peer=mp[i][0], cov_peer=mp[i][1])
            for i in common]


def align_posteriors(self_post: _post.LocalPosterior, peer_post: _post.LocalPosterior,
                     sightings: list[Sighting] = (), **kw) -> Alignment | None:
    """align() on the common landmarks of two posteriors plus any sightings between them."""
    return align(landmark_pairs(self_post, peer_post), sightings, self_robot=self_post.robot,
                 peer_robot=peer_post.robot, **kw)
