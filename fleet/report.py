"""`fleet report RUN_DIR`: the figures and tables of a run directory (docs/run_dir.md).

Everything is computed from the files the recorder wrote; nothing is hard-coded:

- Table 4.2 (landmark errors per robot, before and after merging): for each true
  landmark, each robot's estimate converted to the world frame with the robot's TRUE start
  pose (``robots/<name>/start_pose.json``; evaluation only) and its error. "Before" is the
  robot's own final map (``map.json``: what it built alone; merging fuses into a separate
  map and never changes it), "after" the last merged map (``merged.json``).
- Table 4.3 (update time per measurement, per landmark): ``stats.json``'s
  ``update_ms_per_measurement`` as the agent measured it.
- Figures 4.5-4.7: per robot, true and estimated trajectory (world frame) with the
  estimated landmarks and their 95 % covariance ellipses, before and after merging.
- Figures 3.13-3.17: the sparsity pattern of the information matrix, from the posterior
  the launcher queried at the end (``posterior.json``) or the agent's checkpoint
  (``state/<name>/checkpoint.npz``).
- Appendix D (effect of sparsification): the robot's recorded odometry and detections
  (``recording.mcap``) given to ``robot_agent.sparsification`` (the same filter, on the
  agent's own schedule, with several ``max_active``): landmark error, non-zeros of the
  information matrix and time per step for each. The report computes nothing of the filter
  itself; the live agent's own map is reported beside it.
- ``robots/<name>/estimate_world.tum``: the estimate in the world frame, so that
  ``evo_ape tum truth.tum estimate_world.tum`` compares like with like; the ATE
  (``fleet.evaluate.ate``: position RMSE against the truth interpolated at the estimate's
  stamps, no alignment) is in report.json.

Figures use matplotlib's Agg backend; report.json holds every table as data.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
from pathlib import Path

import numpy as np

from fleetlib import keys, msgs, se2
from fleetlib.cliargs import parse_args
from fleetlib.errors import MrslamError

from .evaluate import ate
from .recorder import read_mcap
from .rundir import read_json, read_tum, robot_dir, write_json_atomic, write_tum

log = logging.getLogger("fleet.report")

CHI2_2DOF_95 = 5.991464547107979


class ReportError(MrslamError):
    """A run directory lacks what the report needs."""


# ---------------------------------------------------------------------------------------------
# Reading the run directory
# ---------------------------------------------------------------------------------------------


class RobotRun:
    def __init__(self, run_dir: Path, name: str) -> None:
        d = robot_dir(run_dir, name)
        self.name = name
        self.dir = d
        self.frame = (d / "frame.txt").read_text().strip() if (d / "frame.txt").exists() else f"{name}/start"
        sp = read_json(d / "start_pose.json")
        self.start_pose = np.asarray(sp["pose"], dtype=float) if sp else None
        self.estimate = read_tum(d / "estimate.tum")
        self.truth = read_tum(d / "truth.tum")
        self.map = read_json(d / "map.json")
        self.merged = read_json(d / "merged.json")
        # "before merging": the robot's own map, which merging never changes (the agent fuses
        # into a separate merged map); map_before_merge.json is the own map at the first merge
        self.before = self.map
        self.at_first_merge = read_json(d / "map_before_merge.json")
        self.stats = read_json(d / "stats.json")
        self.posterior = read_json(d / "posterior.json")
        self.checkpoint = run_dir / "state" / name / "checkpoint.npz"

    def T_world(self, frame: str) -> np.ndarray | None:
        """T_world_frame for a frame name, or None when it cannot be known."""
        if frame == "world":
            return np.zeros(3)
        if frame == f"{self.name}/start" and self.start_pose is not None:
            return self.start_pose
        return None


def to_world_landmarks(m: dict | None, T_w_f: np.ndarray | None) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """id -> (mean, cov) in the world frame."""
    if m is None or T_w_f is None:
        return {}
    R = se2.rot(float(T_w_f[2]))
    out = {}
    for lm in m.get("landmarks", []):
        mean = se2.transform_points(T_w_f, np.asarray(lm["mean"], dtype=float))
        cov = R @ np.asarray(lm["cov"], dtype=float) @ R.T
        out[int(lm["id"])] = (np.asarray(mean, dtype=float), cov)
    return out


def traj_to_world(traj: np.ndarray, T_w_f: np.ndarray | None) -> np.ndarray:
    if T_w_f is None or len(traj) == 0:
        return np.zeros((0, 4))
    out = np.empty_like(traj)
    out[:, 0] = traj[:, 0]
    for i, r in enumerate(traj):
        out[i, 1:4] = se2.compose(T_w_f, r[1:4])
    return out


def ate_m(est_w: np.ndarray, truth: np.ndarray) -> float | None:
    """Position RMSE of a world-frame (N, 4) estimate against the (M, 4) truth (``fleet.evaluate.ate``)."""
    if len(est_w) == 0 or len(truth) == 0:
        return None
    return ate(est_w[:, 0], est_w[:, 1:4], truth[:, 0], truth[:, 1:4])["ate_m"]


# ---------------------------------------------------------------------------------------------
# Tables
# ---------------------------------------------------------------------------------------------


def landmark_table(truth_lms: list[dict], robots: list[RobotRun]) -> dict:
    """Table 4.2 as data: one row per true landmark, per robot before/after estimates and errors."""
    rows = []
    per_robot = {}
    for r in robots:
        before = to_world_landmarks(r.before, r.T_world(r.before.get("frame", r.frame)) if r.before else None)
        after = to_world_landmarks(r.merged, r.T_world(r.merged.get("frame", r.frame)) if r.merged else None)
        per_robot[r.name] = (before, after)
    summary = {}
    for lm in sorted(truth_lms, key=lambda d: d["id"]):
        lid = int(lm["id"])
        p = np.asarray(lm["position"][:2], dtype=float)
        row = {"id": lid, "true": [round(float(v), 4) for v in p], "robots": {}}
        for name, (before, after) in per_robot.items():
            cell = {}
            for tag, est in (("before", before), ("after", after)):
                if lid in est:
                    mean = est[lid][0]
                    cell[tag] = {"estimate": [round(float(v), 4) for v in mean],
                                 "error_m": round(float(np.linalg.norm(mean - p)), 4)}
                else:
                    cell[tag] = None
            row["robots"][name] = cell
        rows.append(row)
    for name in per_robot:
        s = {}
        for tag in ("before", "after"):
            errs = [row["robots"][name][tag]["error_m"] for row in rows if row["robots"][name][tag]]
            s[tag] = {"landmarks": len(errs), "rmse_m": round(float(np.sqrt(np.mean(np.square(errs)))), 4) if errs else None,
                      "max_m": round(float(max(errs)), 4) if errs else None}
        summary[name] = s
    return {"rows": rows, "summary": summary}


def update_time_table(robots: list[RobotRun]) -> dict:
    """Table 4.3 as data: robot -> landmark id -> mean update time per measurement, ms."""
    out = {}
    for r in robots:
        if r.stats:
            out[r.name] = {str(k): round(float(v), 4) for k, v in sorted(
                r.stats.get("update_ms_per_measurement", {}).items(), key=lambda kv: int(kv[0]))}
    return out


def format_landmark_table(rep: dict) -> str:
    """Plain-text Table 4.2 (what `fleet up` prints at the end)."""
    tab = rep.get("landmark_errors", {})
    rows = tab.get("rows", [])
    names = list(rep.get("robots", {}))
    if not rows or not names:
        return "no landmarks to tabulate"

    def cell(c):
        if not c:
            return f"{'-':>22}"
        e = c["estimate"]
        return f"({e[0]:6.2f},{e[1]:6.2f}) {c['error_m']:5.2f}m"

    head1 = f"{'':>3} {'true':>15} |" + "|".join(f" {n + ' before merge':^22} | {n + ' after merge':^22} " for n in names)
    lines = ["Landmark errors in the world frame (estimate and error, before and after merging):", head1,
             "-" * len(head1)]
    for row in rows:
        t = row["true"]
        parts = [f"{row['id']:>3} ({t[0]:6.2f},{t[1]:6.2f}) |"]
        for n in names:
            c = row["robots"].get(n, {})
            parts.append(f" {cell(c.get('before'))} | {cell(c.get('after'))} ")
        lines.append("|".join([parts[0][:-1] + "|"] + parts[1:]) if False else parts[0] + "|".join(parts[1:]))
    lines.append("-" * len(head1))
    for n in names:
        s = tab.get("summary", {}).get(n, {})
        b, a = s.get("before", {}), s.get("after", {})
        fmt = (lambda v: f"{v:.3f} m" if v is not None else "-")
        lines.append(f"{n}: RMSE before merge {fmt(b.get('rmse_m'))} over {b.get('landmarks', 0)} landmarks, "
                     f"after merge {fmt(a.get('rmse_m'))} over {a.get('landmarks', 0)}")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# Sparsity and sparsification
# ---------------------------------------------------------------------------------------------


def information_matrix(r: RobotRun):
    """(Omega as scipy.sparse, ids, source) from posterior.json or the checkpoint, else None."""
    import scipy.sparse as sp

    if r.posterior:
        om = r.posterior["omega"]
        n = 3 + 2 * len(r.posterior["ids"])
        M = sp.coo_matrix((om["vals"], (om["rows"], om["cols"])), shape=(n, n)).tocsr()
        return M, list(r.posterior["ids"]), "posterior.json"
    if r.checkpoint.exists():
        try:
            from robot_agent import checkpoint as ck

            d = ck.load(r.checkpoint)
        except ImportError:
            d = None
        if d is not None and {"omega_rows", "omega_cols", "omega_vals"} <= set(d):
            n = 3 + 2 * len(d.get("ids", []))
            M = sp.coo_matrix((d["omega_vals"], (d["omega_rows"], d["omega_cols"])), shape=(n, n)).tocsr()
            return M, [int(v) for v in d.get("ids", [])], "checkpoint.npz"
        if d is not None:
            try:
                from robot_agent.seif import SEIF

                sd = {k[len("seif."):]: v for k, v in d.items() if k.startswith("seif.")} or d
                f = SEIF.from_state_dict(sd)
                M, _ = f.information()
                return M.tocsr(), list(f.ids), "checkpoint.npz"
            except (ImportError, KeyError, ValueError, TypeError) as e:
                log.info("checkpoint of %s not readable as a SEIF: %s", r.name, e)
    return None


def _recorded_inputs(run_dir: Path, name: str):
    """The robot's recorded odometry and detections, in recording order."""
    path = run_dir / "recording.mcap"
    if not path.exists():
        return [], []
    odom, dets = [], []
    for topic, _schema, _t, data in read_mcap(path, topics=[keys.odom(name), keys.detections(name)]):
        try:
            if topic.endswith("/odom"):
                odom.append(msgs.decode(data, msgs.Odom))
            else:
                dets.append(msgs.decode(data, msgs.Detections))
        except MrslamError:
            continue
    return odom, dets


def sparsification_study(run_dir: Path, r: RobotRun, cfg, truth_lms: list[dict]) -> dict | None:
    """Appendix D: the robot's recorded inputs given to ``robot_agent.sparsification``."""
    try:
        from robot_agent.sparsification import sparsification_study as study
    except ImportError:
        return None
    odom, dets = _recorded_inputs(run_dir, r.name)
    truth = {int(lm["id"]): np.asarray(lm["position"][:2], dtype=float) for lm in truth_lms}
    return study(r.name, cfg, r.start_pose, odom, dets, truth)


# ---------------------------------------------------------------------------------------------
# Figures
# ---------------------------------------------------------------------------------------------


def _ellipse(ax, mean, cov, color, lw=1.0, scale=1.0):
    from matplotlib.patches import Ellipse

    vals, vecs = np.linalg.eigh(0.5 * (cov + cov.T))
    vals = np.clip(vals, 0, None)
    angle = math.degrees(math.atan2(vecs[1, 1], vecs[0, 1]))
    w, h = 2 * scale * np.sqrt(CHI2_2DOF_95 * vals[::-1])
    ax.add_patch(Ellipse(mean, w, h, angle=angle, fill=False, edgecolor=color, lw=lw))


def ellipse_scale(covs, visible_m: float = 0.4) -> float:
    """A round factor (1, 2, 5, 10, ...) that makes the median 95 % ellipse ~visible_m across;
    figures say when they draw ellipses enlarged."""
    if not covs:
        return 1.0
    major = [2 * math.sqrt(CHI2_2DOF_95 * max(float(np.linalg.eigvalsh(0.5 * (c + c.T))[-1]), 0.0)) for c in covs]
    med = float(np.median(major))
    if med <= 0 or med >= visible_m:
        return 1.0
    need = visible_m / med
    for f in (1, 2, 5, 10, 20, 50, 100, 200, 500, 1000):
        if f >= need:
            return float(f)
    return 1000.0


def _world_extent(ax, world: dict | None, truth_lms: list[dict]):
    if world:
        for w in world.get("walls", []):
            ax.plot([w[0][0], w[1][0]], [w[0][1], w[1][1]], color="0.4", lw=2)
        from matplotlib.patches import Rectangle

        for o in world.get("obstacles", []):
            c, s = o["center"], o["size"]
            ax.add_patch(Rectangle((c[0] - s[0] / 2, c[1] - s[1] / 2), s[0], s[1], color="0.75"))
    for lm in truth_lms:
        ax.plot(*lm["position"][:2], marker="+", color="k", ms=10, mew=1.5)
        ax.annotate(str(lm["id"]), lm["position"][:2], textcoords="offset points", xytext=(5, 5), fontsize=8)


def _panel(ax, title, r: RobotRun, m: dict | None, world, truth_lms, colors, scale=1.0):
    _world_extent(ax, world, truth_lms)
    T = r.T_world(m.get("frame", r.frame)) if m else r.T_world(r.frame)
    if len(r.truth):
        ax.plot(r.truth[:, 1], r.truth[:, 2], color="k", lw=1.2, label="true trajectory")
    est = traj_to_world(r.estimate, r.T_world(r.frame))
    if len(est):
        ax.plot(est[:, 1], est[:, 2], color=colors[0], lw=1.2, ls="--", label="estimated trajectory")
    lms = to_world_landmarks(m, T)
    for i, (lid, (mean, cov)) in enumerate(sorted(lms.items())):
        enlarged = f", drawn x{scale:g}" if scale != 1 else ""
        ax.plot(*mean, marker="o", color=colors[1], ms=4,
                label=f"estimated landmarks (95% ellipses{enlarged})" if i == 0 else None)
        _ellipse(ax, mean, cov, colors[1], scale=scale)
    if m and m.get("pose") is not None and T is not None:
        p = se2.compose(T, m["pose"])
        ax.plot(p[0], p[1], marker=(3, 0, math.degrees(p[2]) - 90), color=colors[0], ms=10)
    ax.set_title(title, fontsize=10)
    ax.set_aspect("equal")
    ax.grid(True, alpha=0.3)
    ax.set_xlabel("x [m] (world)")
    ax.set_ylabel("y [m] (world)")


def figures(run_dir: Path, robots: list[RobotRun], world, truth_lms, rep: dict) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figdir = run_dir / "figures"
    figdir.mkdir(exist_ok=True)
    made = []
    palette = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, r in enumerate(robots):
        fig, axes = plt.subplots(1, 2, figsize=(12, 5.5))
        c = (palette[(2 * i) % len(palette)], palette[(2 * i + 1) % len(palette)])
        merged_with = ", ".join(r.merged.get("merged_with", [])) if r.merged else ""
        covs = [cv for mm in (r.before, r.merged) for _m, cv in to_world_landmarks(mm, np.zeros(3)).values()]
        scale = ellipse_scale(covs)
        _panel(axes[0], f"{r.name}: own map, before merging ({len(to_world_landmarks(r.before, np.zeros(3)))} landmarks)",
               r, r.before, world, truth_lms, c, scale)
        _panel(axes[1], f"{r.name}: after merging with {merged_with}" if r.merged else f"{r.name}: never merged",
               r, r.merged, world, truth_lms, c, scale)
        for ax in axes:
            if ax.get_legend_handles_labels()[0]:
                ax.legend(loc="lower left", fontsize=7)
        fig.suptitle("True and estimated trajectory and landmarks, world frame (estimate placed with the true start pose)",
                     fontsize=10)
        fig.tight_layout()
        p = figdir / f"map_{r.name}.png"
        fig.savefig(p, dpi=110, bbox_inches="tight")
        plt.close(fig)
        made.append(p.name)
    # all robots after merging
    fig, ax = plt.subplots(figsize=(7, 6))
    _world_extent(ax, world, truth_lms)
    fleet_scale = ellipse_scale([cv for r in robots for _m, cv in to_world_landmarks(r.merged or r.map, np.zeros(3)).values()])
    for i, r in enumerate(robots):
        col = palette[i % len(palette)]
        if len(r.truth):
            ax.plot(r.truth[:, 1], r.truth[:, 2], color=col, lw=1, alpha=0.5)
        est = traj_to_world(r.estimate, r.T_world(r.frame))
        if len(est):
            ax.plot(est[:, 1], est[:, 2], color=col, ls="--", lw=1, label=f"{r.name} estimate")
        m = r.merged or r.map
        for mean, cov in to_world_landmarks(m, r.T_world(m.get("frame", r.frame)) if m else None).values():
            ax.plot(*mean, "o", color=col, ms=3)
            _ellipse(ax, mean, cov, col, lw=0.8, scale=fleet_scale)
    ax.set_aspect("equal")
    ax.grid(True, alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7, loc="lower left")
    ax.set_title("All robots: true (solid) and estimated (dashed) trajectories, merged maps"
                 + (f"\n(95% ellipses drawn x{fleet_scale:g})" if fleet_scale != 1 else ""), fontsize=10)
    fig.tight_layout()
    fig.savefig(figdir / "fleet.png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    made.append("fleet.png")
    # sparsity patterns
    mats = [(r, information_matrix(r)) for r in robots]
    mats = [(r, m) for r, m in mats if m is not None]
    if mats:
        fig, axes = plt.subplots(1, len(mats), figsize=(4.5 * len(mats), 4.8), squeeze=False)
        for ax, (r, (M, ids, src)) in zip(axes[0], mats):
            A = np.abs(M.toarray())
            A = np.maximum(A, A.T)   # a posterior may carry only one triangle of the symmetric Omega
            n = A.shape[0]
            shade = np.where(A > 0, np.log10(np.where(A > 0, A, 1.0)), np.nan)
            im = ax.imshow(shade, cmap="viridis", interpolation="nearest")
            fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04, label="log10 |Omega_ij| (white: zero)")
            edges = [2.5] + [2.5 + 2 * (k + 1) for k in range(len(ids) - 1)]
            for e in edges:
                ax.axhline(e, color="0.6", lw=0.5)
                ax.axvline(e, color="0.6", lw=0.5)
            centres = [1.0] + [3.5 + 2 * k for k in range(len(ids))]
            labels = ["robot"] + [f"m{v}" for v in ids]
            ax.set_xticks(centres)
            ax.set_xticklabels(labels, fontsize=7, rotation=90)
            ax.set_yticks(centres)
            ax.set_yticklabels(labels, fontsize=7)
            ax.set_title(f"{r.name}: information matrix\n{int((A > 0).sum())} of {n * n} entries non-zero (from {src})",
                         fontsize=9)
        fig.tight_layout()
        fig.savefig(figdir / "sparsity.png", dpi=110, bbox_inches="tight")
        plt.close(fig)
        made.append("sparsity.png")
    # update time per measurement (Table 4.3)
    ut = rep.get("update_ms_per_measurement", {})
    if any(ut.values()):
        fig, ax = plt.subplots(figsize=(7, 4))
        ids = sorted({int(k) for v in ut.values() for k in v})
        width = 0.8 / max(len(ut), 1)
        for j, (name, d) in enumerate(ut.items()):
            xs = [k + (j - (len(ut) - 1) / 2) * width for k in ids]
            ax.bar(xs, [d.get(str(k), 0.0) for k in ids], width=width, label=name)
        ax.set_xticks(ids)
        ax.set_xlabel("landmark id")
        ax.set_ylabel("mean update time per measurement [ms]")
        ax.set_title("Update time per measurement (Table 4.3)", fontsize=10)
        ax.legend(fontsize=8)
        ax.grid(True, axis="y", alpha=0.3)
        fig.tight_layout()
        fig.savefig(figdir / "update_time.png", dpi=110, bbox_inches="tight")
        plt.close(fig)
        made.append("update_time.png")
    # sparsification (Appendix D)
    sp_ = {n: s for n, s in rep.get("sparsification", {}).items() if s}
    if sp_:
        fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
        for name, s in sp_.items():
            runs = s["runs"]
            labels = [str(r_["max_active"]) if r_["max_active"] is not None else "none" for r_ in runs]
            xs = np.arange(len(runs))
            line, = axes[0].plot(xs, [r_["landmark_rmse_m"] or np.nan for r_ in runs], "o-", label=f"{name} (offline)")
            live = s.get("live") or {}
            if live.get("landmark_rmse_m") is not None and live.get("max_active") in [r_["max_active"] for r_ in runs]:
                i = [r_["max_active"] for r_ in runs].index(live["max_active"])
                axes[0].plot([xs[i]], [live["landmark_rmse_m"]], "*", ms=12, color=line.get_color(),
                             label=f"{name}: the live agent's own map")
            axes[1].plot(xs, [r_["omega_nnz"] for r_ in runs], "o-", label=name)
            axes[2].plot(xs, [r_["ms_per_step"] for r_ in runs], "o-", label=name)
            for ax in axes:
                ax.set_xticks(xs)
                ax.set_xticklabels(labels)
                ax.set_xlabel("max active landmarks (none = no sparsification)")
        axes[0].set_ylabel("landmark RMSE [m]")
        axes[1].set_ylabel("non-zeros of the information matrix")
        axes[2].set_ylabel("time per filter step [ms]")
        for ax in axes:
            ax.grid(True, alpha=0.3)
        axes[0].legend(fontsize=8)
        fig.suptitle("Effect of sparsification: the recorded detections re-run offline (Appendix D)", fontsize=10)
        fig.tight_layout()
        fig.savefig(figdir / "sparsification.png", dpi=110, bbox_inches="tight")
        plt.close(fig)
        made.append("sparsification.png")
    return made


# ---------------------------------------------------------------------------------------------
# build / main
# ---------------------------------------------------------------------------------------------


def build(run_dir: str | os.PathLike, *, sparsification: bool = True, make_figures: bool = True) -> dict:
    """Compute the tables, write report.json, figures/*.png and estimate_world.tum; return the report."""
    rd = Path(run_dir)
    if not rd.is_dir():
        raise ReportError(f"{rd} is not a run directory")
    run = read_json(rd / "run.json") or {}
    truth_lms = read_json(rd / "truth" / "landmarks.json") or []
    names = run.get("robots") or sorted(p.name for p in (rd / "robots").glob("*") if p.is_dir())
    if not names:
        raise ReportError(f"{rd} has no robots (robots/<name>/ or run.json)")
    robots = [RobotRun(rd, n) for n in names]
    cfg = None
    if (rd / "fleet.toml").exists():
        from fleetlib.config import load

        try:
            cfg = load(rd / "fleet.toml")
        except MrslamError as e:
            log.warning("fleet.toml of the run does not load: %s", e)
    world = None
    if cfg is not None:
        world = {"walls": [[list(w.from_[:2]), list(w.to[:2])] for w in cfg.world.walls],
                 "obstacles": [{"center": list(o.center[:2]), "size": list(o.size[:2])} for o in cfg.world.obstacles]}
        if not truth_lms:
            truth_lms = [{"id": lm.id, "position": list(lm.position[:2])} for lm in cfg.world.landmarks]
    rep: dict = {"run_dir": str(rd), "kind": run.get("kind"), "seed": run.get("seed"),
                 "initial_pose": run.get("initial_pose"), "duration_s": run.get("duration_s"),
                 "status": run.get("status"), "restarts": run.get("restarts", {}), "robots": {}}
    for r in robots:
        est_w = traj_to_world(r.estimate, r.T_world(r.frame))
        if len(est_w):
            write_tum(r.dir / "estimate_world.tum", est_w)
        st = r.stats or {}
        rep["robots"][r.name] = {
            "frame": r.frame, "start_pose": None if r.start_pose is None else [float(v) for v in r.start_pose],
            "ate_m": (round(a, 4) if (a := ate_m(est_w, r.truth)) is not None else None),
            "poses": len(r.estimate), "landmarks": st.get("landmarks"), "merges": st.get("merges"),
            "merged_with": (r.merged or {}).get("merged_with", []), "bytes_exchanged": st.get("bytes_exchanged"),
            "restored_from_checkpoint": st.get("restored_from_checkpoint"),
            "restarts": run.get("restarts", {}).get(r.name, 0),
            "tum": {"estimate": "estimate.tum", "estimate_world": "estimate_world.tum", "truth": "truth.tum"},
        }
    rep["landmark_errors"] = landmark_table(truth_lms, robots)
    rep["update_ms_per_measurement"] = update_time_table(robots)
    rep["sparsification"] = {}
    if sparsification and cfg is not None:
        for r in robots:
            try:
                rep["sparsification"][r.name] = sparsification_study(rd, r, cfg, truth_lms)
            except (MrslamError, ValueError, OSError) as e:
                log.warning("sparsification study of %s failed: %s", r.name, e)
                rep["sparsification"][r.name] = None
    for r in robots:   # the live agent's own map beside the offline re-runs, for comparison
        sp_ = rep["sparsification"].get(r.name)
        if sp_ and cfg is not None:
            sp_["live"] = {"max_active": cfg.slam.max_active,
                           "landmark_rmse_m": rep["landmark_errors"]["summary"][r.name]["before"]["rmse_m"]}
    rep["figures"] = figures(rd, robots, world, truth_lms, rep) if make_figures else []
    write_json_atomic(rd / "report.json", rep)
    return rep


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="fleet report", description="Rebuild the figures and tables of a run directory.")
    ap.add_argument("run_dir", help="a run directory written by `fleet up`, `fleet replay` or `fleet dataset`")
    ap.add_argument("--no-sparsification", action="store_true", help="skip the offline sparsification re-runs")
    ap.add_argument("--json", action="store_true", help="print report.json on stdout instead of the table")
    args = parse_args(ap, argv)
    if isinstance(args, int):
        return args
    try:
        rep = build(args.run_dir, sparsification=not args.no_sparsification)
    except ReportError as e:
        print(f"fleet report: {e}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(rep))
    else:
        print(format_landmark_table(rep))
        print(f"figures: {', '.join(rep['figures'])} in {Path(args.run_dir) / 'figures'}")
    return 0
