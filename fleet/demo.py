"""`fleet demo`: SEIF against EKF on a simulated landmark world (no simulator needed).

Drives one robot around a ring of landmarks, runs SEIF (sparse, amortized recovery)
and EKF-SLAM side by side on the same measurements, prints a table of errors and
timings, and writes figures (trajectories, maps with 95 % covariance ellipses, the
information matrix sparsity pattern) to a run directory.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np


def _ellipse(ax, mean, cov, color, **kw):
    from matplotlib.patches import Ellipse

    vals, vecs = np.linalg.eigh(cov)
    k = math.sqrt(5.991)  # 95 % for 2 dof
    ang = math.degrees(math.atan2(vecs[1, 1], vecs[0, 1]))
    ax.add_patch(Ellipse(mean, 2 * k * math.sqrt(max(vals[1], 0)), 2 * k * math.sqrt(max(vals[0], 0)),
                         angle=ang, fill=False, color=color, **kw))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="fleet demo", description=__doc__)
    ap.add_argument("--landmarks", type=int, default=40)
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--run-dir", default=None)
    args = ap.parse_args(argv)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from rich.console import Console
    from rich.table import Table

    from robot_agent.ekf import EKF
    from robot_agent.seif import SEIF, SEIFConfig
    from robot_agent.simworld import circle_controls, ring_world

    console = Console()
    rng = np.random.default_rng(args.seed)
    alphas, floor = (0.01, 0.002, 0.005, 0.01), (0.005, 0.005)
    world = ring_world(args.landmarks, rng, radius_m=6.0, spread_m=2.0, range_max_m=4.0, motion_alphas=alphas, motion_floor=floor)
    x = np.array([6.0, 0.0, math.pi / 2])
    P0 = np.diag([1e-4, 1e-4, 1e-5])
    seif = SEIF(pose0=x, pose_cov0=P0, Q=world.Q, config=SEIFConfig(motion_alphas=alphas, motion_floor=floor))
    ekf = EKF(pose0=x, pose_cov0=P0, Q=world.Q, motion_alphas=alphas, motion_floor=floor)
    u = circle_controls(6.0, 0.4)
    truth, est_s, est_e = [x.copy()], [x.copy()], [x.copy()]
    t_s, t_e = [], []
    with console.status("driving the ring") as status:
        for k in range(args.steps):
            x = world.move(x, u, 0.5, rng)
            z = world.measure(x, rng)
            t0 = time.perf_counter()
            seif.step(u, 0.5, z)
            t1 = time.perf_counter()
            ekf.step(u, 0.5, z)
            t2 = time.perf_counter()
            t_s.append(t1 - t0)
            t_e.append(t2 - t1)
            truth.append(x.copy())
            est_s.append(seif.pose)
            est_e.append(ekf.mean()[:3])
            if k % 50 == 0:
                status.update(f"step {k}/{args.steps}: {seif.n_landmarks} landmarks")
    truth, est_s, est_e = map(np.array, (truth, est_s, est_e))
    mu_s = seif.exact_mean()
    _, marg = seif.marginals()
    S_e = ekf.covariance()
    rows = {}
    for name, ids, mu in (("SEIF", seif.ids, mu_s), ("EKF", ekf.ids, ekf.mean())):
        err = mu[3:].reshape(-1, 2) - world.landmarks[np.asarray(ids)]
        traj = est_s if name == "SEIF" else est_e
        rows[name] = {
            "landmarks": len(ids),
            "landmark_rmse_m": float(np.sqrt(np.mean(np.sum(err**2, axis=1)))),
            "trajectory_rmse_m": float(np.sqrt(np.mean(np.sum((traj[:, :2] - truth[:, :2]) ** 2, axis=1)))),
            "step_ms_median": float(np.median(t_s if name == "SEIF" else t_e) * 1e3),
        }
    run_dir = Path(args.run_dir or f"runs/demo-{time.strftime('%Y%m%d-%H%M%S')}")
    (run_dir / "figures").mkdir(parents=True, exist_ok=True)

    fig, axes = plt.subplots(1, 2, figsize=(13, 6))
    for ax, name, traj, ids, mu, cov_of in (
        (axes[0], "SEIF", est_s, seif.ids, mu_s, lambda i, k: marg[i]),
        (axes[1], "EKF", est_e, ekf.ids, ekf.mean(), lambda i, k: S_e[3 + 2 * k : 5 + 2 * k, 3 + 2 * k : 5 + 2 * k]),
    ):
        ax.plot(truth[:, 0], truth[:, 1], color="0.5", lw=1.5, label="true trajectory")
        ax.plot(traj[:, 0], traj[:, 1], color="tab:red", lw=1, label="estimate")
        ax.scatter(world.landmarks[:, 0], world.landmarks[:, 1], marker="*", s=60, color="k", label="true landmarks")
        m = mu[3:].reshape(-1, 2)
        ax.scatter(m[:, 0], m[:, 1], s=12, color="tab:blue", label="estimated landmarks")
        for k, i in enumerate(ids):
            _ellipse(ax, m[k], cov_of(i, k), "tab:blue", lw=0.8)
        ax.set_title(f"{name}: landmark RMSE {rows[name]['landmark_rmse_m']:.3f} m")
        ax.set_aspect("equal")
        ax.legend(loc="upper right", fontsize=8)
    fig.suptitle("SEIF vs EKF on a simulated ring of landmarks (95 % ellipses)")
    fig.savefig(run_dir / "figures" / "maps.png", dpi=110)
    plt.close(fig)
    Om = seif.information()[0]
    fig, ax = plt.subplots(figsize=(6, 6))
    ax.spy(Om, markersize=1.5)
    ax.set_title(f"SEIF information matrix: {Om.nnz} of {Om.shape[0] ** 2} entries nonzero")
    fig.savefig(run_dir / "figures" / "omega_sparsity.png", dpi=110)
    plt.close(fig)
    (run_dir / "report.json").write_text(json.dumps(rows, indent=2))
    t = Table(title="SEIF vs EKF")
    t.add_column("filter")
    for c in next(iter(rows.values())):
        t.add_column(c, justify="right")
    for name, r in rows.items():
        t.add_row(name, *[f"{v:.4g}" if isinstance(v, float) else str(v) for v in r.values()])
    console.print(t)
    console.print(f"figures in {run_dir}/figures")
    return 0
