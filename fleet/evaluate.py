"""Errors against ground truth: landmark RMSE, ATE, NEES, map size, bytes; ``fleet eval``.

The metrics (top of the module) are pure functions on arrays. ``main`` is the thin shell: it
reads a run directory (docs/run_dir.md), and the truth either from the run directory
(``truth/landmarks.json``, ``robots/<name>/truth.tum``) or, with ``--truth DIR`` naming a
MR.CLAM dataset directory, from the dataset; it prints a table (rich) or, with ``--json``, one
JSON object ``{"robots": {name: {...}}, "merged": {name: {...}}, ...}`` whose entries carry at
least ``landmark_rmse_m``, ``ate_m`` and ``landmarks`` (docs/interfaces.md, ``fleet eval``), and writes
``eval.json`` and figures (matplotlib Agg) into the run directory.

Frames. A map or trajectory in ``world`` is compared as is (``landmark_rmse_m``, ``ate_m``)
and also after the best rigid SE(2) alignment (``*_aligned_m``, Umeyama without scale). One in
``<name>/start`` is first mapped into the world by the robot's TRUE start pose
(``robots/<name>/start_pose.json``) for the main figures, and also SE(2)-aligned.
ATE: the estimate's stamps are associated with the truth by linear interpolation of the
truth track (heading unwrapped); stamps outside the truth's span are dropped.
NEES of a landmark: e^T Sigma^-1 e with e = estimate - truth (after the start-pose mapping,
covariance rotated with it); its mean over landmarks is ~2 for a consistent 2-D estimate.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys

import numpy as np

from fleetlib.se2 import compose, rot, transform_points, wrap_angle

from .rundir import read_json, read_track

# ----------------------------------------------------------------------------- pure metrics


def umeyama_se2(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """T = (x, y, alpha) minimising sum |dst - (R src + t)|^2 (rigid, no scale, no reflection).

    None-free: needs >= 2 distinct points; with fewer returns the identity for one point's
    translation (1 point: pure translation).
    """
    src = np.asarray(src, dtype=float).reshape(-1, 2)
    dst = np.asarray(dst, dtype=float).reshape(-1, 2)
    if len(src) == 0:
        return np.zeros(3)
    ms, md = src.mean(axis=0), dst.mean(axis=0)
    if len(src) == 1:
        d = md - ms
        return np.array([d[0], d[1], 0.0])
    A, B = src - ms, dst - md
    # alpha = atan2(sum (a x b), sum (a . b))
    C = float(np.sum(A[:, 0] * B[:, 0] + A[:, 1] * B[:, 1]))
    S = float(np.sum(A[:, 0] * B[:, 1] - A[:, 1] * B[:, 0]))
    alpha = math.atan2(S, C) if abs(C) + abs(S) > 0 else 0.0
    t = md - rot(alpha) @ ms
    return np.array([t[0], t[1], alpha])


def apply_pose(T, poses: np.ndarray) -> np.ndarray:
    """Map (N, 3) poses through T (frame change)."""
    poses = np.asarray(poses, dtype=float).reshape(-1, 3)
    return np.array([compose(T, p) for p in poses]).reshape(-1, 3)


def rmse(err: np.ndarray) -> float:
    err = np.asarray(err, dtype=float)
    return float(math.sqrt(np.mean(np.sum(err.reshape(len(err), -1) ** 2, axis=1)))) if len(err) else float("nan")


def interpolate_track(t_truth: np.ndarray, P_truth: np.ndarray, ts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(mask of ts inside the truth's span, truth poses at ts[mask]) by linear interpolation."""
    t_truth = np.asarray(t_truth, dtype=float)
    order = np.argsort(t_truth, kind="stable")
    t_truth, P_truth = t_truth[order], np.asarray(P_truth, dtype=float)[order]
    ts = np.asarray(ts, dtype=float)
    mask = (ts >= t_truth[0]) & (ts <= t_truth[-1]) if len(t_truth) else np.zeros(len(ts), dtype=bool)
    q = ts[mask]
    th = np.unwrap(P_truth[:, 2])
    out = np.column_stack([np.interp(q, t_truth, P_truth[:, 0]), np.interp(q, t_truth, P_truth[:, 1]),
                           wrap_angle(np.interp(q, t_truth, th))])
    return mask, out


def ate(t_est, P_est, t_truth, P_truth, T_world_frame=None) -> dict:
    """Trajectory errors: ``ate_m`` (after T_world_frame, identity if None), ``ate_aligned_m``
    (after the best SE(2) alignment of positions), ``heading_rmse_rad``, ``n``."""
    P_est = np.asarray(P_est, dtype=float).reshape(-1, 3)
    mask, G = interpolate_track(t_truth, P_truth, t_est)
    E = P_est[mask]
    if len(E) == 0:
        return {"ate_m": None, "ate_aligned_m": None, "heading_rmse_rad": None, "n": 0}
    W = apply_pose(np.zeros(3) if T_world_frame is None else T_world_frame, E)
    T = umeyama_se2(E[:, :2], G[:, :2])
    A = apply_pose(T, E)
    return {"ate_m": rmse(W[:, :2] - G[:, :2]), "ate_aligned_m": rmse(A[:, :2] - G[:, :2]),
            "heading_rmse_rad": float(np.sqrt(np.mean(wrap_angle(W[:, 2] - G[:, 2]) ** 2))),
            "n": int(len(E)), "T_align": T.tolist()}


def landmark_errors(est: dict[int, tuple], truth: dict[int, np.ndarray], T_world_frame=None) -> dict:
    """Map errors. ``est``: {id: (mean (2,), cov (2, 2) or None)} in the map's frame; ``truth``:
    {id: (2,)} world. Returns ``landmark_rmse_m`` (after T_world_frame), ``landmark_rmse_aligned_m``
    (best SE(2) fit), ``nees`` (mean over landmarks with a covariance), ``landmarks`` (count
    mapped), ``matched`` (count with truth), ``per_landmark`` {id: error m}."""
    ids = sorted(int(j) for j in est if int(j) in truth)
    T = np.zeros(3) if T_world_frame is None else np.asarray(T_world_frame, dtype=float)
    out = {"landmarks": len(est), "matched": len(ids)}
    if not ids:
        return {**out, "landmark_rmse_m": None, "landmark_rmse_aligned_m": None, "nees": None, "per_landmark": {}}
    M = np.array([np.asarray(est[j][0], dtype=float) for j in ids])
    G = np.array([np.asarray(truth[j], dtype=float) for j in ids])
    W = transform_points(T, M)
    E = W - G
    Ta = umeyama_se2(M, G)
    nees = []
    Rw = rot(float(T[2]))
    for k, j in enumerate(ids):
        C = est[j][1]
        if C is None:
            continue
        C = Rw @ np.asarray(C, dtype=float).reshape(2, 2) @ Rw.T
        try:
            nees.append(float(E[k] @ np.linalg.solve(C, E[k])))
        except np.linalg.LinAlgError:
            continue
    return {**out, "landmark_rmse_m": rmse(E), "landmark_rmse_aligned_m": rmse(transform_points(Ta, M) - G),
            "nees": float(np.mean(nees)) if nees else None,
            "per_landmark": {int(j): float(np.hypot(*E[k])) for k, j in enumerate(ids)}}


# ----------------------------------------------------------------------------- run directory I/O


def map_landmarks(payload: dict) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    return {int(lm["id"]): (np.asarray(lm["mean"], dtype=float),
                            np.asarray(lm["cov"], dtype=float) if lm.get("cov") is not None else None)
            for lm in payload.get("landmarks", [])}


def _truth_from_dataset(path: str, names: list[str], t0_unix: float | None = None):
    """Landmark truth, groundtruth tracks and true start poses from a MR.CLAM directory, on the
    run's time base (``t0_unix`` from run.json when given, else the dataset's own t0)."""
    from datasets import mrclam

    subjects = [int(n[5:]) for n in names if n.startswith("robot") and n[5:].isdigit()]
    ds = mrclam.load(path, robots=subjects or None)
    shift = 0.0 if t0_unix is None else ds.t0_unix - float(t0_unix)
    lms = {int(j): np.asarray(p, dtype=float) for j, p in ds.landmarks.items()}
    tracks = {n: (r.gt_t + shift, r.gt_pose) for n, r in ds.robots.items()}
    starts = {n: r.start_pose for n, r in ds.robots.items()}
    return lms, tracks, starts


def evaluate_dir(run_dir: str, truth_dir: str | None = None, sub: str = "") -> dict:
    """Every metric of a run directory (``sub``: a nested layout such as ``baselines/ekf``)."""
    base = os.path.join(run_dir, sub) if sub else run_dir
    rdir = os.path.join(base, "robots")
    names = sorted(d for d in os.listdir(rdir) if os.path.isdir(os.path.join(rdir, d))) if os.path.isdir(rdir) else []
    lms_truth: dict[int, np.ndarray] = {}
    tracks: dict = {}
    starts: dict = {}
    if truth_dir and os.path.isfile(os.path.join(truth_dir, "Barcodes.dat")):
        t0 = None
        rj = os.path.join(run_dir, "run.json")
        if os.path.exists(rj):
            t0 = (read_json(rj).get("preprocessing") or {}).get("t0_unix")
        lms_truth, tracks, starts = _truth_from_dataset(truth_dir, names, t0)
    else:
        tdir = truth_dir or os.path.join(run_dir, "truth")
        p = os.path.join(tdir, "landmarks.json")
        if os.path.exists(p):
            lms_truth = {int(d["id"]): np.asarray(d["position"], dtype=float) for d in read_json(p)}
        for n in names:
            tp = os.path.join(run_dir, "robots", n, "truth.tum")
            if os.path.exists(tp):
                tracks[n] = read_track(tp)
    for n in names:
        sp = os.path.join(run_dir, "robots", n, "start_pose.json")
        if n not in starts and os.path.exists(sp):
            starts[n] = np.asarray(read_json(sp)["pose"], dtype=float)
    out: dict = {"robots": {}, "merged": {}}
    for n in names:
        d = os.path.join(rdir, n)
        frame = "world"
        if os.path.exists(os.path.join(d, "frame.txt")):
            frame = open(os.path.join(d, "frame.txt")).read().strip() or "world"
        T = np.zeros(3) if frame == "world" else starts.get(n)
        entry: dict = {"frame": frame}
        if os.path.exists(os.path.join(d, "map.json")):
            mp = read_json(os.path.join(d, "map.json"))
            frame = mp.get("frame", frame)
            T = np.zeros(3) if frame == "world" else starts.get(n)
            entry["frame"] = frame
            entry.update(landmark_errors(map_landmarks(mp), lms_truth, T))
        else:
            entry.update({"landmark_rmse_m": None, "landmarks": 0})
        if os.path.exists(os.path.join(d, "estimate.tum")) and n in tracks:
            ts, P = read_track(os.path.join(d, "estimate.tum"))
            a = ate(ts, P, tracks[n][0], tracks[n][1], T)
            entry.update({k: v for k, v in a.items() if k != "T_align"})
        else:
            entry["ate_m"] = None
        if os.path.exists(os.path.join(d, "stats.json")):
            st = read_json(os.path.join(d, "stats.json"))
            entry["bytes_exchanged"] = int(st.get("bytes_exchanged", 0))
            for k in ("merges", "merge_rejections", "steps", "detections"):
                if k in st:
                    entry[k] = st[k]
        out["robots"][n] = entry
        if os.path.exists(os.path.join(d, "merged.json")):
            mg = read_json(os.path.join(d, "merged.json"))
            mframe = mg.get("frame", frame)
            Tm = np.zeros(3) if mframe == "world" else starts.get(n)
            e2 = {"frame": mframe, "merged_with": mg.get("merged_with", [])}
            e2.update(landmark_errors(map_landmarks(mg), lms_truth, Tm))
            e2["ate_m"] = entry.get("ate_m")  # the merged map carries the same own trajectory
            e2["bytes_exchanged"] = int(mg.get("bytes_exchanged", entry.get("bytes_exchanged", 0)))
            out["merged"][n] = e2
    return out


def evaluate_run(run_dir: str, truth_dir: str | None = None) -> dict:
    """The main figures plus those of every baseline under ``RUN_DIR/baselines/<kind>``."""
    res = evaluate_dir(run_dir, truth_dir)
    bdir = os.path.join(run_dir, "baselines")
    if os.path.isdir(bdir):
        res["baselines"] = {k: evaluate_dir(run_dir, truth_dir, sub=os.path.join("baselines", k))
                            for k in sorted(os.listdir(bdir)) if os.path.isdir(os.path.join(bdir, k, "robots"))}
    rj = os.path.join(run_dir, "run.json")
    if os.path.exists(rj):
        res["run"] = {k: v for k, v in read_json(rj).items() if k in ("kind", "robots", "initial_pose", "duration_s")}
    return res


def _fmt(v, nd=3) -> str:
    return "-" if v is None else (f"{v:.{nd}f}" if isinstance(v, float) else str(v))


def _table(res: dict):
    from rich.table import Table

    t = Table(title="errors against ground truth")
    for c in ("filter", "robot", "map", "landmarks", "lm RMSE m", "lm RMSE aligned m", "NEES", "ATE m",
              "ATE aligned m", "bytes"):
        t.add_column(c)
    groups = [("seif", res)] + [(k, v) for k, v in res.get("baselines", {}).items()]
    for kind, r in groups:
        for part in ("robots", "merged"):
            for n, e in r.get(part, {}).items():
                t.add_row(kind, n, "own" if part == "robots" else "merged", _fmt(e.get("landmarks")),
                          _fmt(e.get("landmark_rmse_m")), _fmt(e.get("landmark_rmse_aligned_m")),
                          _fmt(e.get("nees"), 2), _fmt(e.get("ate_m")), _fmt(e.get("ate_aligned_m")),
                          _fmt(e.get("bytes_exchanged")))
    return t


def markdown(res: dict) -> str:
    """The results as a Markdown table: one row per robot and map, one column group per filter."""
    groups = [("SEIF", res)] + [(k.upper() if k != "gtsam" else "GTSAM", v) for k, v in res.get("baselines", {}).items()]
    head = "| robot | map | " + " | ".join(f"{g} lm RMSE m (aligned) | {g} ATE m (aligned)" for g, _ in groups) + " |"
    sep = "|" + "---|" * (2 + 2 * len(groups))
    rows = [head, sep]

    def cell(e, a, b):
        if not e or e.get(a) is None:
            return "-"
        return f"{e[a]:.3f} ({e[b]:.3f})" if e.get(b) is not None else f"{e[a]:.3f}"

    names = sorted(res.get("robots", {}))
    for part, label in (("robots", "own"), ("merged", "merged")):
        for n in names:
            cells = []
            for _g, r in groups:
                e = r.get(part, {}).get(n)
                cells.append(cell(e, "landmark_rmse_m", "landmark_rmse_aligned_m"))
                if part == "robots":
                    cells.append(cell(e, "ate_m", "ate_aligned_m"))
                else:
                    cells.append("with " + ",".join(x.replace("robot", "") for x in e.get("merged_with", [])) if e else "-")
            rows.append(f"| {n} | {label} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def _plots(run_dir: str, res: dict, truth_dir: str | None) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figdir = os.path.join(run_dir, "figures")
    os.makedirs(figdir, exist_ok=True)
    written = []
    groups = [("seif", res)] + [(k, v) for k, v in res.get("baselines", {}).items()]
    fig, ax = plt.subplots(figsize=(7, 4))
    width = 0.8 / max(len(groups), 1)
    names = sorted(res.get("robots", {}))
    for g, (kind, r) in enumerate(groups):
        vals = [r.get("robots", {}).get(n, {}).get("landmark_rmse_m") or 0.0 for n in names]
        mv = [r.get("merged", {}).get(n, {}).get("landmark_rmse_m") or 0.0 for n in names]
        x = np.arange(len(names))
        ax.bar(x + g * width, vals, width, label=f"{kind} own")
        ax.scatter(x + g * width, mv, marker="_", s=200, color="k")
    ax.set_xticks(np.arange(len(names)) + 0.4 - width / 2)
    ax.set_xticklabels(names)
    ax.set_ylabel("landmark RMSE (m); black: merged")
    ax.legend(fontsize=7)
    fig.tight_layout()
    p = os.path.join(figdir, "landmark_rmse.png")
    fig.savefig(p, dpi=110)
    plt.close(fig)
    written.append(p)
    # trajectories: estimate (in world via its start pose) vs truth
    fig, ax = plt.subplots(figsize=(6, 6))
    for n in names:
        d = os.path.join(run_dir, "robots", n)
        if os.path.exists(os.path.join(d, "truth.tum")):
            _t, G = read_track(os.path.join(d, "truth.tum"))
            ax.plot(G[:, 0], G[:, 1], lw=0.5, color="0.6")
        if os.path.exists(os.path.join(d, "estimate.tum")):
            ts, P = read_track(os.path.join(d, "estimate.tum"))
            frame = res["robots"][n].get("frame", "world")
            T = np.zeros(3)
            sp = os.path.join(d, "start_pose.json")
            if frame != "world" and os.path.exists(sp):
                T = np.asarray(read_json(sp)["pose"], dtype=float)
            W = apply_pose(T, P)
            ax.plot(W[:, 0], W[:, 1], lw=0.8, label=n)
    tl = os.path.join(run_dir, "truth", "landmarks.json")
    if os.path.exists(tl):
        L = np.array([d["position"] for d in read_json(tl)]).reshape(-1, 2)
        ax.scatter(L[:, 0], L[:, 1], marker="*", color="k", s=60, label="landmarks (truth)")
    ax.set_aspect("equal")
    ax.legend(fontsize=7)
    ax.set_title("SEIF trajectories (world via true start pose) vs truth (grey)")
    fig.tight_layout()
    p = os.path.join(figdir, "trajectories.png")
    fig.savefig(p, dpi=110)
    plt.close(fig)
    written.append(p)
    return written


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="fleet eval", description="errors of a run directory against ground truth")
    ap.add_argument("run_dir")
    ap.add_argument("--truth", default=None, help="a MR.CLAM dataset directory, or a truth directory "
                    "with landmarks.json (default: RUN_DIR/truth and robots/*/truth.tum)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--no-plots", action="store_true")
    ap.add_argument("--markdown", action="store_true", help="print the results as a Markdown table")
    args = ap.parse_args(argv)
    if not os.path.isdir(os.path.join(args.run_dir, "robots")):
        print(f"fleet eval: {args.run_dir}: not a run directory (no robots/)", file=sys.stderr)
        return 2
    if args.truth is not None and not os.path.isdir(args.truth):
        print(f"fleet eval: --truth {args.truth}: not a directory", file=sys.stderr)
        return 2
    res = evaluate_run(args.run_dir, args.truth)
    with open(os.path.join(args.run_dir, "eval.json"), "w") as fh:
        json.dump(res, fh, indent=1)
    if not args.no_plots:
        res_plots = _plots(args.run_dir, res, args.truth)
        res.setdefault("figures", res_plots)
    if args.json:
        print(json.dumps(res))
    elif args.markdown:
        print(markdown(res))
    else:
        from rich.console import Console

        Console(width=max(Console().width, 150)).print(_table(res))
    return 0
