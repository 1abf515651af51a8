"""Centralized batch SLAM with GTSAM: the reference a decentralized map is measured against.

Pure core: no Zenoh, no files, no clocks but a duration statistic. ``gtsam`` (the optional
``batch`` extra) is imported inside the functions that need it.

Input, per robot, a ``Track``: pose nodes (their stamps and the odometry pose at each), the
landmark measurements taken at the nodes (range, bearing and the landmark id: the agents' own
data association), and, for a known-start run, the pose of node 0 in the world frame. Both
callers build tracks from what a run recorded: ``datasets.offline`` from a MR.CLAM recording,
``fleet.batch`` from a run directory's ``recording.mcap`` (or, for an offline dataset run, from
the dataset it ran on). There is one graph construction and one solver, here.

The factor graph (full SLAM as least squares: Thrun, Burgard & Fox, Probabilistic Robotics,
ch. 11, GraphSLAM, eq. 11.3; Dellaert & Kaess, Factor Graphs for Robot Perception, 2017):

- odometry: ``BetweenFactorPose2(x_{k-1}, x_k, d_k)`` with the odometry increment
  d_k = o_{k-1}^-1 (+) o_k and, as its covariance in node k-1's frame, the run's motion noise
  ``Noise.motion_cov(u_k, dt_k)``, where u_k = (v, w) is the constant command whose arc gives
  d_k (``datasets.mrclam.increment_to_control``), both scaled first by ``Noise.odometry_scale``
  (the odometry's calibration, as the agents apply it); the callers pass R = V M V^T (Probabilistic
  Robotics, Table 5.3 / Table 10.1 line 3) evaluated at heading 0, i.e. in the local frame;
- measurements: ``BearingRangeFactor2D(x_k, l_j, bearing, range)`` with
  Q = diag(bearing_sigma^2, range_sigma^2) (GTSAM orders bearing first);
- gauge: known start poses, a prior on node 0 of every robot (sigmas ``PRIOR_SIGMAS``);
  unknown start poses, on the first robot's node 0 only, at the identity: the result is in
  that robot's start frame, and the other robots' frame offsets are unknowns of the joint
  problem, fixed through the landmarks they share. A robot that shares fewer than two
  landmarks with the robots placed before it cannot be placed and is left out, with a reason.

Solving: Levenberg-Marquardt, first with a Huber kernel (k = ``HUBER_K``) on every
measurement; then the measurements whose whitened error at that solution exceeds the gate
(chi-square, 2 dof, 99.9 %: the agents' gate) are dropped and the inliers are solved plainly,
so the result is the least-squares optimum of the inliers. Landmark marginal covariances come
from ``gtsam.Marginals`` of that last graph.

Initial guess (it only picks the basin; the optimum is the graph's): unless the caller gives
one, each robot alone, incrementally (ISAM2 with QR, updated every ``UPDATE_EVERY`` nodes),
from its node-0 pose, new landmarks placed by their first measurement (Table 10.1 line 9).
Unknown start poses: each robot's map is then placed into the first robot's frame by a rigid
fit (``fleetlib.se2.fit_se2``) of the landmarks it shares with the robots placed so far, the
robot sharing the most first.
"""

from __future__ import annotations

import time
from collections import defaultdict
from dataclasses import dataclass, field
from collections.abc import Callable

import numpy as np

from fleetlib.se2 import between, compose, fit_se2, transform_points, wrap_angle
from robot_agent import gating, models

from .mrclam import increment_to_control

PRIOR_SIGMAS = (1e-3, 1e-3, 1e-4)   # m, m, rad: a known start pose, or the unknown mode's gauge
HUBER_K = 1.345                     # the usual 95 %-efficiency Huber threshold (whitened units)
MIN_DT_S = 1e-3                     # shortest interval the motion noise is evaluated for
UPDATE_EVERY = 25                   # ISAM2 updates of the initial guess: every this many nodes
MIN_COMMON = 2                      # landmarks two maps must share to fix their relative frame
POSE_STRIDE = 10 ** 9               # pose keys: symbol('x', robot index * POSE_STRIDE + node)
SOLVER = "gtsam Levenberg-Marquardt: Huber, then least squares on the chi2-gated inliers"


class BatchError(RuntimeError):
    """The batch could not be solved (an indeterminate or diverging problem)."""


def available() -> bool:
    """True when gtsam is importable (the ``batch`` extra)."""
    try:
        import gtsam  # noqa: F401
    except ImportError:
        return False
    return True


@dataclass
class Track:
    """One robot's recorded inputs as pose nodes."""

    name: str
    stamps: np.ndarray                 # (K,) node instants, non-decreasing
    odom: np.ndarray                   # (K, 3) odometry pose at each node (the odometry frame)
    meas: list[tuple[int, int, float, float]] = field(default_factory=list)  # (node k, id, range m, bearing rad)
    start: np.ndarray | None = None    # known start: node 0's pose in the world frame

    def __post_init__(self) -> None:
        self.stamps = np.asarray(self.stamps, dtype=float).reshape(-1)
        self.odom = np.asarray(self.odom, dtype=float).reshape(-1, 3)
        if len(self.stamps) == 0 or len(self.stamps) != len(self.odom):
            raise ValueError(f"{self.name}: need >= 1 node and one odometry pose per node "
                             f"({len(self.stamps)} stamps, {len(self.odom)} poses)")
        if np.any(np.diff(self.stamps) < 0):
            raise ValueError(f"{self.name}: node stamps must not decrease")
        for k, j, r, _b in self.meas:
            if not 0 <= int(k) < len(self.stamps) or int(j) < 0 or not r > 0:
                raise ValueError(f"{self.name}: bad measurement (node {k}, id {j}, range {r})")
        if self.start is not None:
            self.start = np.asarray(self.start, dtype=float).reshape(3)


@dataclass(frozen=True)
class Noise:
    """The run's noise: measurement sigmas, the motion covariance of an increment, the gate."""

    range_sigma_m: float
    bearing_sigma_rad: float
    motion_cov: Callable[[tuple[float, float], float], np.ndarray]   # (u, dt) -> 3x3, local frame
    gate_chi2: float = gating.CHI2_2_999
    source: str = ""
    motion: dict = field(default_factory=dict)   # the motion model's parameters, for the report
    # the odometry's calibration (forward, turn), as the agents apply it (slam.odometry_scale):
    # each increment's arc control is scaled before it becomes an odometry factor
    odometry_scale: tuple[float, float] = (1.0, 1.0)

    def describe(self) -> dict:
        return {"source": self.source, "range_sigma_m": float(self.range_sigma_m),
                "bearing_sigma_rad": float(self.bearing_sigma_rad), "gate_chi2": float(self.gate_chi2),
                "motion": dict(self.motion)}


@dataclass
class BatchResult:
    frame: str                                           # "world", or "<first robot>/start"
    poses: dict[str, tuple[np.ndarray, np.ndarray]]      # robot -> (stamps (K,), poses (K, 3))
    landmarks: dict[int, tuple[np.ndarray, np.ndarray | None]]   # id -> (mean, 2x2 marginal or None)
    stats: dict = field(default_factory=dict)


def odometry_edges(track: Track, noise: Noise) -> list[tuple[np.ndarray, np.ndarray]]:
    """(d_k, R_k) for k = 1 .. K-1: node k-1 -> k increment and its local-frame covariance."""
    out = []
    for k in range(1, len(track.stamps)):
        d = between(track.odom[k - 1], track.odom[k])
        dt = float(track.stamps[k] - track.stamps[k - 1])
        u = increment_to_control(d, dt) if dt > 0 else (0.0, 0.0)
        sv, sw = noise.odometry_scale
        if dt > 0 and (sv != 1.0 or sw != 1.0):
            u = (u[0] * sv, u[1] * sw)
            d = models.motion(np.zeros(3), u, dt)[0]
        R = np.asarray(noise.motion_cov(u, max(dt, MIN_DT_S)), dtype=float)
        out.append((d, 0.5 * (R + R.T)))
    return out


def _keys():
    import gtsam

    def X(ri: int, k: int) -> int:
        return gtsam.symbol("x", ri * POSE_STRIDE + k)

    def L(j: int) -> int:
        return gtsam.symbol("l", int(j))

    return X, L


def _pose(p) -> np.ndarray:
    return np.array([p.x(), p.y(), p.theta()])


def _noise_models(noise: Noise):
    import gtsam

    base = gtsam.noiseModel.Diagonal.Sigmas(np.array([noise.bearing_sigma_rad, noise.range_sigma_m]))
    robust = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(HUBER_K), base)
    prior = gtsam.noiseModel.Diagonal.Sigmas(np.array(PRIOR_SIGMAS))
    return base, robust, prior


def incremental_guess(track: Track, noise: Noise, pose0, edges=None, ri: int = 0) -> tuple[np.ndarray, dict[int, np.ndarray]]:
    """One robot alone, incrementally (ISAM2): (poses (K, 3), {id: position}) in the frame of ``pose0``."""
    import gtsam

    X, L = _keys()
    edges = odometry_edges(track, noise) if edges is None else edges
    _base, robust, prior = _noise_models(noise)
    params = gtsam.ISAM2Params()
    params.setFactorization("QR")   # Cholesky flags the stiff near-zero-dt odometry factors as indeterminate
    isam = gtsam.ISAM2(params)
    g, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
    cur = np.asarray(pose0, dtype=float)
    g.add(gtsam.PriorFactorPose2(X(ri, 0), gtsam.Pose2(*cur), prior))
    v.insert(X(ri, 0), gtsam.Pose2(*cur))
    by_node = defaultdict(list)
    for k, j, r, b in track.meas:
        by_node[int(k)].append((int(j), float(r), float(b)))
    seen: set[int] = set()
    K = len(track.stamps)
    for k in range(K):
        if k > 0:
            d, R = edges[k - 1]
            g.add(gtsam.BetweenFactorPose2(X(ri, k - 1), X(ri, k), gtsam.Pose2(*d),
                                           gtsam.noiseModel.Gaussian.Covariance(R)))
            cur = compose(cur, d)
            v.insert(X(ri, k), gtsam.Pose2(*cur))
        for j, r, b in by_node.get(k, ()):
            g.add(gtsam.BearingRangeFactor2D(X(ri, k), L(j), gtsam.Rot2.fromAngle(b), r, robust))
            if j not in seen:
                seen.add(j)
                v.insert(L(j), gtsam.Point2(*models.inverse_observe(cur, (r, b))))
        if k % UPDATE_EVERY == 0 or k == K - 1:
            isam.update(g, v)
            g, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
            cur = _pose(isam.calculateEstimatePose2(X(ri, k)))
    est = isam.calculateEstimate()
    poses = np.array([_pose(est.atPose2(X(ri, k))) for k in range(K)]).reshape(-1, 3)
    return poses, {j: np.asarray(est.atPoint2(L(j)), dtype=float) for j in sorted(seen)}


def place_maps(names: list[str], maps: dict[str, dict[int, np.ndarray]]) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """Frame offsets T_first_name of every map that can be placed into the first map's frame
    (greedy: the map sharing the most landmarks with those placed so far first; it needs
    ``MIN_COMMON``), and the reasons of those that cannot."""
    ref = names[0]
    placed = {ref: np.zeros(3)}
    pts = {j: np.asarray(p, dtype=float) for j, p in maps.get(ref, {}).items()}
    left = [n for n in names[1:]]
    while left:
        common = {n: sorted(set(maps.get(n, {})) & set(pts)) for n in left}
        best = max(left, key=lambda n: (len(common[n]), -left.index(n)))
        if len(common[best]) < MIN_COMMON:
            break
        ids = common[best]
        T = fit_se2(np.array([maps[best][j] for j in ids]), np.array([pts[j] for j in ids]))
        placed[best] = T
        for j, p in maps[best].items():
            pts.setdefault(j, transform_points(T, p))
        left.remove(best)
    excluded = {}
    for n in left:
        c = len(set(maps.get(n, {})) & set(pts))
        excluded[n] = (f"shares {c} landmark(s) with the robots placed in {ref}'s frame "
                       f"(needs {MIN_COMMON} to fix its frame offset)")
    return placed, excluded


def solve(tracks: list[Track], noise: Noise, known: bool,
          init: dict[str, tuple[np.ndarray, dict[int, np.ndarray]]] | None = None,
          T_ref: dict[str, np.ndarray] | None = None, marginals: bool = True,
          max_iterations: int = 100) -> BatchResult:
    """The joint batch over ``tracks`` (see the module docstring).

    ``init``: {name: (poses (K, 3), {id: position})} as a starting point, each in its own
    robot's frame in the unknown mode (then placed by ``T_ref`` {name: T_first_name} when
    given, else by ``place_maps``), in the world frame in the known mode; default: each robot
    alone, incrementally (``incremental_guess``).
    """
    import gtsam

    if not tracks:
        raise ValueError("no tracks")
    if known and any(t.start is None for t in tracks):
        raise ValueError("known start poses: every track needs its start pose")
    t_begin = time.monotonic()
    X, L = _keys()
    base, robust, prior = _noise_models(noise)
    names = [t.name for t in tracks]
    ref = names[0]
    edges = {t.name: odometry_edges(t, noise) for t in tracks}
    if init is None:
        init = {t.name: incremental_guess(t, noise, t.start if known else np.zeros(3), edges[t.name], ri)
                for ri, t in enumerate(tracks)}
    if known:
        placed, excluded = {n: np.zeros(3) for n in names}, {}
    elif T_ref is not None:
        placed = {n: (np.zeros(3) if n == ref else np.asarray(T_ref[n], dtype=float)) for n in names if n == ref or n in T_ref}
        excluded = {n: "no frame offset given" for n in names if n not in placed}
    else:
        placed, excluded = place_maps(names, {n: init[n][1] for n in names})
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    meas = []            # (robot index, node, id, bearing, range)
    lm_init: dict[int, np.ndarray] = {}
    for ri, t in enumerate(tracks):
        if t.name not in placed:
            continue
        T = placed[t.name]
        P0, lms0 = init[t.name]
        P0 = np.asarray(P0, dtype=float).reshape(-1, 3)
        if len(P0) != len(t.stamps):
            raise ValueError(f"{t.name}: the initial guess has {len(P0)} poses for {len(t.stamps)} nodes")
        P = np.array([compose(T, p) for p in P0]).reshape(-1, 3)
        for k in range(len(P)):
            values.insert(X(ri, k), gtsam.Pose2(*P[k]))
        if known:
            graph.add(gtsam.PriorFactorPose2(X(ri, 0), gtsam.Pose2(*t.start), prior))
        elif t.name == ref:
            graph.add(gtsam.PriorFactorPose2(X(ri, 0), gtsam.Pose2(0.0, 0.0, 0.0), prior))
        for k, (d, R) in enumerate(edges[t.name], start=1):
            graph.add(gtsam.BetweenFactorPose2(X(ri, k - 1), X(ri, k), gtsam.Pose2(*d),
                                               gtsam.noiseModel.Gaussian.Covariance(R)))
        for j, m in lms0.items():
            lm_init.setdefault(int(j), transform_points(T, m))
        for k, j, r, b in t.meas:
            j = int(j)
            if j not in lm_init:   # an initial guess without this landmark: its first measurement
                lm_init[j] = models.inverse_observe(P[int(k)], (r, b))
            meas.append((ri, int(k), j, float(b), float(r)))
    seen = {j for _ri, _k, j, _b, _r in meas}
    for j in sorted(seen):
        values.insert(L(j), gtsam.Point2(*lm_init[j]))

    def with_meas(keep, nm):
        g = gtsam.NonlinearFactorGraph(graph)
        for i, (ri, k, j, b, r) in enumerate(meas):
            if keep[i]:
                g.add(gtsam.BearingRangeFactor2D(X(ri, k), L(j), gtsam.Rot2.fromAngle(b), r, nm))
        return g

    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iterations)
    try:
        g1 = with_meas(np.ones(len(meas), dtype=bool), robust)
        opt = gtsam.LevenbergMarquardtOptimizer(g1, values, params)
        est = opt.optimize()
        iterations = opt.iterations()
        keep = np.ones(len(meas), dtype=bool)
        for i, (ri, k, j, b, r) in enumerate(meas):
            zh, _, _ = models.observe(_pose(est.atPose2(X(ri, k))), np.asarray(est.atPoint2(L(j))))
            e = np.array([(r - zh[0]) / noise.range_sigma_m, wrap_angle(b - zh[1]) / noise.bearing_sigma_rad])
            keep[i] = float(e @ e) <= noise.gate_chi2
        kept_ids = {meas[i][2] for i in np.flatnonzero(keep)}
        v2 = gtsam.Values()
        for ri, t in enumerate(tracks):
            if t.name in placed:
                for k in range(len(t.stamps)):
                    v2.insert(X(ri, k), est.atPose2(X(ri, k)))
        for j in sorted(kept_ids):
            v2.insert(L(j), est.atPoint2(L(j)))
        g2 = with_meas(keep, base)
        opt2 = gtsam.LevenbergMarquardtOptimizer(g2, v2, params)
        est = opt2.optimize()
        iterations += opt2.iterations()
    except RuntimeError as e:   # gtsam's IndeterminantLinearSystemException and friends
        raise BatchError(f"the batch could not be solved: {str(e).strip().splitlines()[0] if str(e).strip() else e}") from e
    covs: dict[int, np.ndarray | None] = {j: None for j in kept_ids}
    if marginals and kept_ids:
        try:
            marg = gtsam.Marginals(g2, est)
            covs = {j: np.asarray(marg.marginalCovariance(L(j)), dtype=float) for j in kept_ids}
        except RuntimeError:
            pass
    lms = {j: (np.asarray(est.atPoint2(L(j)), dtype=float), covs[j]) for j in sorted(kept_ids)}
    poses = {}
    for ri, t in enumerate(tracks):
        if t.name in placed:
            poses[t.name] = (t.stamps.copy(), np.array([_pose(est.atPose2(X(ri, k))) for k in range(len(t.stamps))]))
    n_used = int(np.count_nonzero(keep))
    n_poses = sum(len(t.stamps) for t in tracks if t.name in placed)
    # residual dimensions (measurements, odometry, priors) minus unknowns (poses, landmarks)
    dof = 2 * n_used + 3 * (n_poses - len(placed)) + 3 * (len(placed) if known else 1) - 3 * n_poses - 2 * len(kept_ids)
    err = float(g2.error(est))
    return BatchResult(
        frame="world" if known else f"{ref}/start", poses=poses, landmarks=lms,
        stats={"solver": SOLVER, "factors": int(g2.size()), "measurements": len(meas), "rejected": int(len(meas) - n_used),
               "poses": int(n_poses), "landmarks": len(kept_ids),
               "robots": [n for n in names if n in placed], "excluded": excluded, "iterations": int(iterations),
               "error": err, "chi2_per_dof": (2.0 * err / dof) if dof > 0 else None,
               "seconds": time.monotonic() - t_begin})

