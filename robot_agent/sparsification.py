"""The effect of sparsification on a robot's recorded inputs (the seed's Appendix D; pure).

The robot's recorded odometry and detections are run through ``AgentCore`` again, on the
agent's own schedule (``core.run_recorded``), with several ``max_active``: landmark error,
non-zeros of the information matrix and time per step for each. It is a re-run of the same
filter on the same inputs, not the live agent (whose map can differ where it raced its
inputs). ``fleet report`` calls it with the inputs of ``recording.mcap``.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence

import numpy as np

from fleetlib import msgs, se2

from .core import AgentCore, run_recorded, seif_config, uses_motion_only_steps

MAX_ACTIVES = (1, 2, 4, 6, None)


def sparsification_study(name: str, cfg, start_pose, odom: Sequence[msgs.Odom], dets: Sequence[msgs.Detections],
                         truth: Mapping[int, np.ndarray], max_actives=MAX_ACTIVES) -> dict | None:
    """One run per ``max_active`` (None: no sparsification) of robot ``name``'s recorded
    inputs with the fleet file ``cfg``; ``truth``: landmark id -> world position. None when
    there are fewer than 5 detections messages with an odometry pose."""
    dets = [d for d in dets if d.odom_pose is not None]
    if len(dets) < 5 or start_pose is None:
        return None
    slam = cfg.slam
    Q = np.diag([slam.range_sigma_m ** 2, slam.bearing_sigma_rad ** 2])
    known = slam.initial_pose == "known"
    frame = "world" if known else f"{name}/start"
    T_w_f = np.zeros(3) if known else np.asarray(start_pose, dtype=float)
    out = {"source": "offline re-run of the recorded odometry and detections (robot_agent.core.AgentCore)",
           "runs": []}
    motion_only = uses_motion_only_steps(cfg)
    for ma in max_actives:
        core = AgentCore(name, frame, start_pose if known else np.zeros(3), Q, seif_config(cfg, max_active=ma))
        t0 = time.perf_counter()
        run_recorded(core, list(odom), dets, motion_only)
        elapsed = time.perf_counter() - t0
        f = core.seif
        errs = []
        for lid in f.ids:
            if lid in truth:
                p = se2.transform_points(T_w_f, np.asarray(f.landmark_mean(lid), dtype=float))
                errs.append(float(np.linalg.norm(p - truth[lid])))
        M, _ = f.information()
        out["runs"].append({
            "max_active": ma, "landmarks": f.n_landmarks,
            "landmark_rmse_m": round(float(np.sqrt(np.mean(np.square(errs)))), 4) if errs else None,
            "omega_nnz": int(M.nnz), "omega_size": int(M.shape[0]),
            "ms_per_step": round(1e3 * elapsed / len(dets), 4), "steps": len(dets),
        })
    return out
