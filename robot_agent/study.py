"""Monte-Carlo consistency study of the SLAM filters (pure; used by tests and `fleet bench`).

For each filter variant and seeded run: drive a circle in a ``ring_world``, and record at
every step the robot NEES e^T Sigma_xx^-1 e (3 dof), the map NEES per degree of freedom
(joint landmark covariance), the position errors and the per-step time. NEES uses the
filter's own reported mean (for amortized SEIF: its approximate mu) and Sigma = Omega^-1.
Chi-square bands: for M runs of a d-dof statistic, M * mean NEES ~ chi2(M d) (Bar-Shalom).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

from fleetlib.se2 import wrap_angle

from .ekf import EKF
from .seif import SEIF, SEIFConfig
from .simworld import circle_controls, ring_world

VARIANTS: dict[str, dict] = {
    "ekf": {},
    "seif_exact_dense": {"max_active": None, "recovery": "exact"},
    "seif_sparse_exact": {"recovery": "exact"},
    "seif_block": {"recovery": "block"},
    "seif_block_exact50": {"recovery": "block", "exact_every": 50},
    "seif_gs1": {"recovery": "gauss_seidel", "sweeps": 1},
    "seif_gs5": {"recovery": "gauss_seidel", "sweeps": 5},
    "seif_cg5": {"recovery": "cg", "sweeps": 5},
}


@dataclass
class StudyResult:
    robot_nees: np.ndarray     # (runs, steps)
    map_nees_dof: np.ndarray   # (runs, steps), NaN before the first landmark
    pos_err_m: np.ndarray      # (runs, steps)
    map_rmse_m: np.ndarray     # (runs,), at the end
    step_s: np.ndarray         # (runs, steps)


def make_filter(name: str, world, pose0, P0, max_active: int):
    if name == "ekf":
        return EKF(pose0=pose0, pose_cov0=P0, Q=world.Q, motion_alphas=world.motion_alphas, motion_floor=world.motion_floor)
    opts = dict(VARIANTS[name])
    opts.setdefault("max_active", max_active)
    cfg = SEIFConfig(motion_alphas=world.motion_alphas, motion_floor=world.motion_floor, **opts)
    return SEIF(pose0=pose0, pose_cov0=P0, Q=world.Q, config=cfg)


def run_study(variants, runs: int = 20, steps: int = 300, n_landmarks: int = 30, max_active: int = 6,
              seed: int = 0, dt: float = 0.5) -> dict[str, StudyResult]:
    out = {}
    for name in variants:
        res = StudyResult(np.zeros((runs, steps)), np.full((runs, steps), np.nan), np.zeros((runs, steps)),
                          np.zeros(runs), np.zeros((runs, steps)))
        for run in range(runs):
            rng = np.random.default_rng([seed, run])
            world = ring_world(n_landmarks, rng, radius_m=6.0, spread_m=2.0, range_max_m=4.0,
                               motion_alphas=(0.01, 0.002, 0.005, 0.01), motion_floor=(0.005, 0.005))
            x = np.array([6.0, 0.0, math.pi / 2])
            P0 = np.diag([1e-4, 1e-4, 1e-5])
            f = make_filter(name, world, x.copy(), P0, max_active)
            u = circle_controls(6.0, 0.4)
            for k in range(steps):
                x = world.move(x, u, dt, rng)
                z = world.measure(x, rng)
                t0 = time.perf_counter()
                f.step(u, dt, z)
                res.step_s[run, k] = time.perf_counter() - t0
                mu = f.mean()
                Sigma = f.covariance()
                e = mu[:3] - x
                e[2] = wrap_angle(e[2])
                res.robot_nees[run, k] = e @ np.linalg.solve(Sigma[:3, :3], e)
                res.pos_err_m[run, k] = math.hypot(e[0], e[1])
                ids = f.ids
                if ids:
                    truth = world.landmarks[np.asarray(ids)].ravel()
                    em = mu[3:] - truth
                    res.map_nees_dof[run, k] = em @ np.linalg.solve(Sigma[3:, 3:], em) / len(em)
            mu = f.mean()
            ids = f.ids
            em = mu[3:].reshape(-1, 2) - world.landmarks[np.asarray(ids)]
            res.map_rmse_m[run] = math.sqrt(float(np.mean(np.sum(em**2, axis=1))))
        out[name] = res
    return out


def chi2_band(runs: int, dof: int, p: float = 0.95) -> tuple[float, float]:
    """Two-sided band for the mean over ``runs`` of a chi-square(dof) statistic."""
    a = (1 - p) / 2
    return chi2.ppf(a, runs * dof) / runs, chi2.ppf(1 - a, runs * dof) / runs


def summarize(results: dict[str, StudyResult], burn_in: float = 0.2) -> dict[str, dict]:
    """Per variant: mean robot NEES (expected 3), fraction of steps whose run-averaged NEES
    is inside the 95 % band, map NEES per dof (expected 1), RMSEs, median step time."""
    out = {}
    for name, r in results.items():
        runs, steps = r.robot_nees.shape
        k0 = int(burn_in * steps)
        lo, hi = chi2_band(runs, 3)
        avg = r.robot_nees[:, k0:].mean(axis=0)
        out[name] = {
            "robot_nees": float(avg.mean()),
            "robot_nees_in_band": float(np.mean((avg >= lo) & (avg <= hi))),
            "map_nees_per_dof": float(np.nanmean(r.map_nees_dof[:, k0:])),
            "robot_rmse_m": float(np.sqrt(np.mean(r.pos_err_m[:, k0:] ** 2))),
            "map_rmse_m": float(np.sqrt(np.mean(r.map_rmse_m**2))),
            "step_ms": float(np.median(r.step_s) * 1e3),
            "band_robot": [float(lo), float(hi)],
        }
    return out
