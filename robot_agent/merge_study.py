"""Monte-Carlo consistency of merged maps (pure; used by tests and `fleet bench merge`).

Several robots drive circles over one landmark field (robot_agent.simworld), each runs its
own filter (the agent's SEIF, or the EKF) with its start pose known, and the maps are merged
with merger.consensus. For every seeded run the merged map's error against the truth gives

* the joint NEES  e^T Sigma_LL^-1 e  over all L landmarks (2L dof; Sigma_LL the fused joint
  landmark covariance, offsets' uncertainty included: ``merger.consensus.joint_landmark_cov``),
* the mean per-landmark NEES  e_l^T Sigma_l^-1 e_l  (2 dof each),

and, for comparison, the same figures for the fusion that treats the frames as exact
(merger.fusion.fuse with identity transforms, the previous known-mode merge). For M runs of
a d-dof statistic, M * mean NEES ~ chi2(M d) (Bar-Shalom, Li & Kirubarajan, sec. 5.4):
``robot_agent.study.chi2_band`` gives the two-sided 95 % band of the mean.

Each robot drives blind (no measurement) for its first ``blind_steps`` steps, so its map is
anchored by a start pose it has already drifted from (the case of MR.CLAM's robots: heading
drift before the first landmark), and optionally starts with a heading error its filter
does not know about (``heading_error_rad``: a map rotated by that much, which the merge must
correct, not reject). Every random draw comes from ``np.random.default_rng([seed, run])``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fleetlib.se2 import wrap_angle
from merger import consensus, fusion
from merger import posterior as mpost

from .ekf import EKF
from .seif import SEIF, SEIFConfig
from .simworld import LandmarkWorld
from .study import chi2_band

ALPHAS = (0.01, 0.002, 0.005, 0.01)
FLOOR = (0.005, 0.005)


@dataclass
class FleetRun:
    posts: dict[str, mpost.LocalPosterior]
    truth: dict[int, np.ndarray]
    starts: dict[str, np.ndarray]


def simulate(seed: int, run: int = 0, robots: int = 4, landmarks: int = 40, steps: int = 150, dt: float = 0.5,
             filt: str = "seif", blind_steps: int = 16, heading_error_rad: dict | None = None,
             max_active: int | None = 8) -> FleetRun:
    """One fleet: ``robots`` circles of radius 3 m, centres 4 m apart along x, over a field."""
    rng = np.random.default_rng([seed, run])
    span = 4.0 * (robots - 1) / 2.0 + 5.0
    lms = np.c_[rng.uniform(-span, span, landmarks), rng.uniform(-5.0, 5.0, landmarks)]
    world = LandmarkWorld(lms, range_max_m=4.0, motion_alphas=ALPHAS, motion_floor=FLOOR,
                          ids=np.arange(landmarks) + 100)
    posts, starts = {}, {}
    for r in range(robots):
        name = f"r{r}"
        cx = -4.0 * (robots - 1) / 2.0 + 4.0 * r
        th0 = rng.uniform(-math.pi, math.pi)
        radius = 3.0
        # start on the circle centred at (cx, 0), heading tangent (counter-clockwise)
        x = np.array([cx + radius * math.cos(th0 - math.pi / 2), radius * math.sin(th0 - math.pi / 2), th0])
        starts[name] = x.copy()
        err = (heading_error_rad or {}).get(name, 0.0)
        pose0 = x.copy()
        pose0[2] = wrap_angle(pose0[2] + err)
        P0 = np.diag([1e-6, 1e-6, 1e-6])
        if filt == "seif":
            f = SEIF(pose0=pose0, pose_cov0=P0, Q=world.Q,
                     config=SEIFConfig(motion_alphas=ALPHAS, motion_floor=FLOOR, max_active=max_active))
        elif filt == "ekf":
            f = EKF(pose0=pose0, pose_cov0=P0, Q=world.Q, motion_alphas=ALPHAS, motion_floor=FLOOR)
        else:
            raise ValueError(f"filter must be 'seif' or 'ekf', not {filt!r}")
        u = (0.4, 0.4 / radius)
        for k in range(steps):
            x = world.move(x, u, dt, rng)
            z = [m for m in world.measure(x, rng) if m[1] > 0.3] if k >= blind_steps else []
            f.step(u, dt, z)
        if filt == "seif":
            Omega, xi = f.information()
            posts[name] = mpost.make(name, "world", f.ids, Omega, xi, mu=f.mean(), version=1)
        else:
            Sigma = f.covariance()
            Omega = np.linalg.inv(Sigma)
            posts[name] = mpost.make(name, "world", f.ids, 0.5 * (Omega + Omega.T), np.linalg.solve(Sigma, f.mean()),
                                     mu=f.mean(), version=1)
    truth = {int(j): world.landmarks[k] for k, j in enumerate(world.ids)}
    return FleetRun(posts=posts, truth=truth, starts=starts)


def nees(landmarks: dict[int, tuple[np.ndarray, np.ndarray]], truth: dict[int, np.ndarray],
         joint_cov: np.ndarray | None = None, ids=None) -> dict:
    """Per-landmark mean NEES (2 dof each) and, given the joint covariance of ``ids`` (in that
    order), the joint NEES e^T Sigma^-1 e with its dof (2L)."""
    ids = sorted(landmarks) if ids is None else list(ids)
    e = np.concatenate([np.asarray(landmarks[j][0], float) - truth[j] for j in ids])
    per = [float(e[2 * k:2 * k + 2] @ np.linalg.solve(landmarks[j][1], e[2 * k:2 * k + 2])) for k, j in enumerate(ids)]
    out = {"per_landmark": float(np.mean(per)), "rmse_m": float(np.sqrt(np.mean(e.reshape(-1, 2) ** 2) * 2)),
           "landmarks": len(ids)}
    if joint_cov is not None:
        out["joint"] = float(e @ np.linalg.solve(joint_cov, e))
        out["dof"] = 2 * len(ids)
    return out


def run_study(runs: int = 10, seed: int = 0, filt: str = "seif", robots: int = 4, steps: int = 150,
              heading_error_rad: dict | None = None, max_active: int | None = 8) -> dict:
    """Joint and per-landmark NEES of the consensus merge and of the exact-frame fusion."""
    rows = []
    for run in range(runs):
        fr = simulate(seed, run, robots=robots, steps=steps, filt=filt, heading_error_rad=heading_error_rad,
                      max_active=max_active)
        names = sorted(fr.posts)
        preps = {n: consensus.prepare(p) for n, p in fr.posts.items()}
        groups = consensus.solve(preps)
        g = next(g for g in groups if names[0] in g.members)
        fm = consensus.view(g, names[0], preps[names[0]])
        ids = sorted(j for j in fm.landmarks if j in fr.truth)
        ours = nees(fm.landmarks, fr.truth, consensus.joint_landmark_cov(g, ids), ids)
        naive_f = fusion.fuse(fr.posts[names[0]], [(fr.posts[n], np.zeros(3)) for n in names[1:]])
        ids_n = sorted(naive_f.landmarks)
        naive = nees(naive_f.landmarks, fr.truth, _joint_cov_of(naive_f, ids_n), ids_n)
        own = []
        for n in names:
            lm = mpost.landmark_marginals(fr.posts[n])
            ids_o = sorted(lm)
            p = fr.posts[n]
            idx = np.concatenate([[p.landmark_index(j), p.landmark_index(j) + 1] for j in ids_o])
            S = np.linalg.inv(p.Omega.toarray())[np.ix_(idx, idx)]
            own.append(nees(lm, fr.truth, S, ids_o))
        rows.append({"ours": ours, "naive": naive, "own": own, "excluded": sorted(g.excluded),
                     "shape_scale": g.shape_scale, "prior_scale": g.prior_scale})
    return summarize(rows, runs)


def _joint_cov_of(fm: fusion.FusedMap, ids) -> np.ndarray:
    idx = np.concatenate([np.arange(fm.slices[("landmark", j)].start, fm.slices[("landmark", j)].stop) for j in ids])
    Sigma = np.linalg.inv(fm.Omega.toarray())
    return Sigma[np.ix_(idx, idx)]


def summarize(rows: list[dict], runs: int) -> dict:
    out = {"runs": runs}
    for kind in ("ours", "naive"):
        joint = np.array([r[kind]["joint"] / r[kind]["dof"] for r in rows])
        dof = int(np.mean([r[kind]["dof"] for r in rows]))
        lo, hi = chi2_band(runs, dof)
        plo, phi = chi2_band(runs * int(np.mean([r[kind]["landmarks"] for r in rows])), 2)
        out[kind] = {
            "joint_nees_per_dof": float(joint.mean()),
            "joint_band_per_dof": [float(lo / dof), float(hi / dof)],
            "per_landmark_nees": float(np.mean([r[kind]["per_landmark"] for r in rows])),
            "per_landmark_band_if_independent": [float(plo), float(phi)],
            "rmse_m": float(np.sqrt(np.mean([r[kind]["rmse_m"] ** 2 for r in rows]))),
        }
    own = [o for r in rows for o in r["own"]]
    out["own"] = {"joint_nees_per_dof": float(np.mean([o["joint"] / o["dof"] for o in own])),
                  "per_landmark_nees": float(np.mean([o["per_landmark"] for o in own])),
                  "rmse_m": float(np.sqrt(np.mean([o["rmse_m"] ** 2 for o in own])))}
    out["excluded_runs"] = int(sum(1 for r in rows if r["excluded"]))
    out["shape_scale_median"] = float(np.median([v for r in rows for v in r["shape_scale"].values()]))
    out["prior_scale_median"] = float(np.median([v for r in rows for v in r["prior_scale"].values()]))
    return out
