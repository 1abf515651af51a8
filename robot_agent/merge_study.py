"""Monte-Carlo consistency of merged maps (pure; used by tests and `fleet bench merge-study`).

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


def bench_merge(robots: int = 10, cycles: int = 10, seed: int = 0, steps: int = 120, progress=None) -> dict:
    """CPU of one agent's merge cycle, before and after (``fleet bench merge-study``).

    ``before``: what the agent did on every merge until issue 11: align every pair of held
    posteriors from scratch (merger.graph.pairwise_alignments: marginals and RANSAC per pair),
    chain the transforms from itself and fuse (merger.fusion.fuse). ``after``: merger.consensus
    through ``Merger.merge`` when one peer's posterior changed since the last cycle (the usual
    case: peers' revisions arrive one at a time), when all of them changed (the worst case),
    and when nothing changed (cached). Process CPU time (time.process_time, BLAS threads
    included), median over cycles; run it with ``OPENBLAS_NUM_THREADS=1`` as the agent does.
    """
    import time

    from merger import graph

    fr = simulate(seed, 0, robots=robots, steps=steps, filt="seif",
                  landmarks=max(40, 10 * robots))
    # unknown start poses (each map in its start frame, the seed's default): the old merge
    # aligned every pair there; the data are the same, only the frames are relabelled
    posts = {n: mpost.LocalPosterior(robot=p.robot, frame=f"{p.robot}/start", ids=p.ids, Omega=p.Omega, xi=p.xi,
                                     mu=p.mu, version=1, stamp=p.stamp) for n, p in fr.posts.items()}
    names = sorted(posts)
    own = posts[names[0]]
    peers = [posts[n] for n in names[1:]]
    nlm = len({int(j) for p in posts.values() for j in p.ids})

    def bumped(p, v):
        return mpost.LocalPosterior(robot=p.robot, frame=p.frame, ids=p.ids, Omega=p.Omega, xi=p.xi, mu=p.mu,
                                    version=v, stamp=p.stamp)

    def cpu(fn) -> float:
        t0 = time.process_time()
        fn()
        return time.process_time() - t0

    before = []
    for c in range(max(2, cycles // 3)):
        if progress:
            progress(f"merge bench: before, cycle {c}")
        def old():
            held = {p.robot: p for p in [own] + peers}
            als = graph.pairwise_alignments(held, rng=np.random.default_rng(0))
            chains = graph.chain_transforms(own.robot, als)
            fusion.fuse(own, [(held[n], ch.T_self_x) for n, ch in sorted(chains.items())])
        before.append(cpu(old))
    m = consensus.Merger(own.robot)
    m.merge(own, peers)
    one, allc, cached = [], [], []
    v = 1
    for c in range(cycles):
        if progress:
            progress(f"merge bench: after, cycle {c}")
        v += 1
        k = c % len(peers)
        peers[k] = bumped(peers[k], v)
        one.append(cpu(lambda: m.merge(own, peers)))
        cached.append(cpu(lambda: m.merge(own, peers)))
    for c in range(max(2, cycles // 3)):
        v += 1
        peers = [bumped(p, v) for p in peers]
        allc.append(cpu(lambda: m.merge(own, peers)))
    return {"robots": robots, "landmarks": nlm, "cycles": cycles,
            "before_ms": 1e3 * float(np.median(before)),
            "after_one_changed_ms": 1e3 * float(np.median(one)),
            "after_all_changed_ms": 1e3 * float(np.median(allc)),
            "after_unchanged_ms": 1e3 * float(np.median(cached)),
            "prepared": m.stats["prepared"], "solved": m.stats["solved"], "cached": m.stats["cached"]}


def bench_cases(counts=(10, 50, 200), seed: int = 0, repeat: int = 3) -> list[dict]:
    """The contract's ``fleet bench merge`` cases: two robots' SEIF posteriors with about
    ``N`` landmarks in total; ``align_ms`` = preparing both (marginals, frame covariance) and
    the joint offset estimate with screening, ``fuse_ms`` = the fusion with the offsets'
    uncertainty, ``wire_bytes_per_landmark`` of the posterior message, msgpack encode and
    decode (with validation) times. Process CPU time, best of ``repeat``."""
    import time

    from fleetlib import msgs as _msgs
    from merger import joint

    out = []
    for n in counts:
        fr = simulate(seed, 0, robots=2, landmarks=int(n), steps=100, filt="seif")
        posts = {k: mpost.LocalPosterior(robot=p.robot, frame=f"{p.robot}/start", ids=p.ids, Omega=p.Omega,
                                         xi=p.xi, mu=p.mu, version=1, stamp=p.stamp) for k, p in fr.posts.items()}
        a = posts[sorted(posts)[0]]
        best = {"align": 1e9, "fuse": 1e9, "enc": 1e9, "dec": 1e9}
        for _ in range(repeat):
            t0 = time.process_time()
            preps = {k: consensus.prepare(p) for k, p in posts.items()}
            t1 = time.process_time()
            joint.screen([preps[k].map_input for k in sorted(preps)])
            t2 = time.process_time()
            consensus.solve(preps)
            t3 = time.process_time()
            best["align"] = min(best["align"], t2 - t0)
            # solve() screens again, then fuses: the fusion is the rest
            best["fuse"] = min(best["fuse"], (t3 - t2) - (t2 - t1))
            t0 = time.process_time()
            data = _msgs.encode(mpost.to_msg(a))
            t1 = time.process_time()
            mpost.from_msg(_msgs.decode(data, _msgs.Posterior))
            t2 = time.process_time()
            best["enc"], best["dec"] = min(best["enc"], t1 - t0), min(best["dec"], t2 - t1)
        nl = len({int(j) for p in posts.values() for j in p.ids})
        out.append({"landmarks": nl, "align_ms": 1e3 * best["align"], "fuse_ms": 1e3 * max(best["fuse"], 0.0),
                    "wire_bytes_per_landmark": len(data) / max(len(a.ids), 1),
                    "encode_ms": 1e3 * best["enc"], "decode_ms": 1e3 * best["dec"]})
    return out
