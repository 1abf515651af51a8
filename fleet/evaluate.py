"""Errors against ground truth: landmark RMSE and max, ATE, NEES, map size, bytes, the robots'
map disagreement, the centralized batch reference and the spread over runs; ``fleet eval``.

The metrics (top of the module) are pure functions on arrays and dicts. ``main`` is the thin
shell: it reads run directories (docs/run_dir.md), and the truth either from the run directory
(``truth/landmarks.json``, ``robots/<name>/truth.tum``) or, with ``--truth DIR`` naming a
MR.CLAM dataset directory, from the dataset; it prints a table (rich) or, with ``--json``, one
JSON object ``{"robots": {name: {...}}, "merged": {name: {...}}, ...}`` whose entries carry at
least ``landmark_rmse_m``, ``ate_m`` and ``landmarks`` (docs/interfaces.md, ``fleet eval``), and writes
``eval.json`` and figures (matplotlib Agg) into the run directory. With several run
directories: ``{"runs": [...], "spread": {...}}``.

The batch reference (``batch``) is ``fleet.batch``: GTSAM full SLAM over the run's own recorded
odometry and detections (``datasets.batch``); each map's ``ratio_to_batch`` is its landmark RMSE
over the batch's, the batch map anchored as that robot's map is (its own start frame when the
start poses are unknown). Disagreement: the map each robot holds at the end (merged, else own)
in the world frame, the RMS over the common landmarks of every pair.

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
import statistics
import sys

import numpy as np

from fleetlib.se2 import compose, fit_se2, inverse, rot, transform_points, wrap_angle

from .rundir import read_json, read_track

# ----------------------------------------------------------------------------- pure metrics


def umeyama_se2(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """T = (x, y, alpha) minimising sum |dst - (R src + t)|^2 (rigid, no scale, no reflection):
    ``fleetlib.se2.fit_se2`` (one point: a pure translation; none: the identity)."""
    return fit_se2(src, dst)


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
    (best SE(2) fit), ``landmark_max_m`` and ``landmark_max_aligned_m`` (the largest error, same
    two ways), ``nees`` (mean over landmarks with a covariance), ``landmarks`` (count mapped),
    ``matched`` (count with truth), ``per_landmark`` {id: error m}."""
    ids = sorted(int(j) for j in est if int(j) in truth)
    T = np.zeros(3) if T_world_frame is None else np.asarray(T_world_frame, dtype=float)
    out = {"landmarks": len(est), "matched": len(ids)}
    if not ids:
        return {**out, "landmark_rmse_m": None, "landmark_rmse_aligned_m": None, "landmark_max_m": None,
                "landmark_max_aligned_m": None, "nees": None, "per_landmark": {}}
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
    Ea = transform_points(Ta, M) - G
    return {**out, "landmark_rmse_m": rmse(E), "landmark_rmse_aligned_m": rmse(Ea),
            "landmark_max_m": float(np.max(np.hypot(E[:, 0], E[:, 1]))),
            "landmark_max_aligned_m": float(np.max(np.hypot(Ea[:, 0], Ea[:, 1]))),
            "nees": float(np.mean(nees)) if nees else None,
            "per_landmark": {int(j): float(np.hypot(*E[k])) for k, j in enumerate(ids)}}


def disagreement(maps: dict[str, dict[int, np.ndarray]]) -> dict:
    """Pairwise disagreement of maps given in one frame (the world): ``pairs`` {"a|b": RMS over
    the landmarks both hold of |p_a - p_b|, null when they share none}, ``rms_max`` (the largest),
    ``common`` {"a|b": count}, and the same after the best SE(2) fit of b onto a
    (``pairs_aligned``, ``rms_max_aligned``: shape only; null with fewer than 2 common)."""
    names = sorted(maps)
    pairs, aligned, common = {}, {}, {}
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            key = f"{a}|{b}"
            ids = sorted(set(maps[a]) & set(maps[b]))
            common[key] = len(ids)
            if not ids:
                pairs[key] = aligned[key] = None
                continue
            A = np.array([np.asarray(maps[a][j], dtype=float) for j in ids])
            B = np.array([np.asarray(maps[b][j], dtype=float) for j in ids])
            pairs[key] = rmse(A - B)
            aligned[key] = rmse(transform_points(fit_se2(B, A), B) - A) if len(ids) >= 2 else None
    vals = [v for v in pairs.values() if v is not None]
    avals = [v for v in aligned.values() if v is not None]
    return {"pairs": pairs, "rms_max": max(vals) if vals else None, "common": common,
            "pairs_aligned": aligned, "rms_max_aligned": max(avals) if avals else None}


SUMMARY_KEYS = ("merged_worst_landmark_rmse_m", "merged_worst_landmark_rmse_aligned_m", "merged_worst_landmark_max_m",
                "merged_min_landmarks", "merged_disagreement_rms_max_m", "merged_disagreement_rms_max_aligned_m",
                "own_worst_landmark_rmse_m", "batch_landmark_rmse_m", "batch_landmark_rmse_aligned_m",
                "ratio_to_batch_max", "ratio_to_batch_aligned_max")


def summary(res: dict) -> dict:
    """One run in a few numbers. "merged" is the map each robot holds at the end: its merged map,
    or its own when it never merged (``not_merged`` lists those)."""
    held = {n: res.get("merged", {}).get(n) or e for n, e in res.get("robots", {}).items()}

    def worst(entries, k, f=max):
        vals = [e.get(k) for e in entries if e.get(k) is not None]
        return f(vals) if vals else None

    dis = res.get("merged_disagreement_m") or {}
    b = res.get("batch") or {}
    return {"merged_worst_landmark_rmse_m": worst(held.values(), "landmark_rmse_m"),
            "merged_worst_landmark_rmse_aligned_m": worst(held.values(), "landmark_rmse_aligned_m"),
            "merged_worst_landmark_max_m": worst(held.values(), "landmark_max_m"),
            "merged_min_landmarks": worst(held.values(), "landmarks", min),
            "merged_disagreement_rms_max_m": dis.get("rms_max"),
            "merged_disagreement_rms_max_aligned_m": dis.get("rms_max_aligned"),
            "own_worst_landmark_rmse_m": worst(res.get("robots", {}).values(), "landmark_rmse_m"),
            "batch_landmark_rmse_m": b.get("landmark_rmse_m"),
            "batch_landmark_rmse_aligned_m": b.get("landmark_rmse_aligned_m"),
            "ratio_to_batch_max": worst(held.values(), "ratio_to_batch"),
            "ratio_to_batch_aligned_max": worst(held.values(), "ratio_to_batch_aligned"),
            "not_merged": sorted(n for n in res.get("robots", {}) if n not in res.get("merged", {}))}


def _ratio(a, b):
    return float(a) / float(b) if a is not None and b is not None and b > 0 else None


def min_median_max(vals) -> dict:
    """{"min", "median", "max", "n"} of the non-null values (nulls when there are none)."""
    v = [float(x) for x in vals if x is not None]
    if not v:
        return {"min": None, "median": None, "max": None, "n": 0}
    return {"min": min(v), "median": float(statistics.median(v)), "max": max(v), "n": len(v)}


ROBOT_SPREAD = ("landmark_rmse_m", "landmark_rmse_aligned_m", "landmark_max_m", "landmarks", "ate_m", "ratio_to_batch")


def spread(results: list[dict]) -> dict:
    """Min, median and max over runs: of every ``summary`` figure, and per robot (by name) of
    its own and merged map's figures (``ROBOT_SPREAD``)."""
    out: dict = {"runs": len(results), "summary": {k: min_median_max([r.get("summary", {}).get(k) for r in results])
                                                   for k in SUMMARY_KEYS}}
    for part in ("robots", "merged"):
        names = sorted({n for r in results for n in r.get(part, {})})
        out[part] = {n: {k: min_median_max([r.get(part, {}).get(n, {}).get(k) for r in results]) for k in ROBOT_SPREAD}
                     for n in names}
    return out


# ----------------------------------------------------------------------------- run directory I/O


def map_landmarks(payload: dict) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    return {int(lm["id"]): (np.asarray(lm["mean"], dtype=float),
                            np.asarray(lm["cov"], dtype=float) if lm.get("cov") is not None else None)
            for lm in payload.get("landmarks", [])}


def _truth_from_dataset(path: str, names: list[str], t0_unix: float | None = None, preprocessing: dict | None = None):
    """Landmark truth, groundtruth tracks and true start poses from a MR.CLAM directory, on the
    run's time base (``t0_unix`` from run.json when given, else the dataset's own t0), cut as the
    run's ``preprocessing`` says (a window of the recording has its own t0 and start poses)."""
    from datasets import mrclam

    subjects = [int(n[5:]) for n in names if n.startswith("robot") and n[5:].isdigit()]
    ds = mrclam.window_of(mrclam.load(path, robots=subjects or None), preprocessing or {})
    shift = 0.0 if t0_unix is None else ds.t0_unix - float(t0_unix)
    lms = {int(j): np.asarray(p, dtype=float) for j, p in ds.landmarks.items()}
    tracks = {n: (r.gt_t + shift, r.gt_pose) for n, r in ds.robots.items()}
    starts = {n: r.start_pose for n, r in ds.robots.items()}
    return lms, tracks, starts


def robot_names(base: str) -> list[str]:
    rdir = os.path.join(base, "robots")
    return sorted(d for d in os.listdir(rdir) if os.path.isdir(os.path.join(rdir, d))) if os.path.isdir(rdir) else []


def load_truth(run_dir: str, truth_dir: str | None, names: list[str]):
    """(landmark truth {id: (2,)}, truth tracks {name: (t, P)}, true start poses {name: (3,)})."""
    lms_truth: dict[int, np.ndarray] = {}
    tracks: dict = {}
    starts: dict = {}
    if truth_dir and os.path.isfile(os.path.join(truth_dir, "Barcodes.dat")):
        pre: dict = {}
        rj = os.path.join(run_dir, "run.json")
        if os.path.exists(rj):
            pre = read_json(rj).get("preprocessing") or {}
        t0 = pre.get("t0_unix")
        if t0 is not None and pre.get("window_start_s") is not None:
            t0 = float(t0) + float(pre["window_start_s"])
        lms_truth, tracks, starts = _truth_from_dataset(truth_dir, names, t0, pre)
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
    return lms_truth, tracks, starts


def frame_to_world(frame: str, starts: dict) -> np.ndarray | None:
    """T_world_frame of "world" or "<name>/start" (via the TRUE start pose), None when unknown."""
    if frame == "world":
        return np.zeros(3)
    owner = frame[:-len("/start")] if frame.endswith("/start") else None
    return None if owner is None or owner not in starts else np.asarray(starts[owner], dtype=float)


def evaluate_dir(run_dir: str, truth_dir: str | None = None, sub: str = "", truth=None) -> dict:
    """Every metric of a run directory (``sub``: a nested layout such as ``baselines/ekf``);
    ``truth``: ``load_truth``'s result when the caller has it already."""
    base = os.path.join(run_dir, sub) if sub else run_dir
    rdir = os.path.join(base, "robots")
    names = robot_names(base)
    lms_truth, tracks, starts = truth if truth is not None else load_truth(run_dir, truth_dir, names)
    out: dict = {"robots": {}, "merged": {}}
    held: dict[str, dict[int, np.ndarray]] = {}   # the map each robot holds at the end, world frame
    held_kind: dict[str, str] = {}
    for n in names:
        d = os.path.join(rdir, n)
        frame = "world"
        if os.path.exists(os.path.join(d, "frame.txt")):
            frame = open(os.path.join(d, "frame.txt")).read().strip() or "world"
        T = np.zeros(3) if frame == "world" else starts.get(n)
        entry: dict = {"frame": frame}
        own = None
        if os.path.exists(os.path.join(d, "map.json")):
            mp = read_json(os.path.join(d, "map.json"))
            frame = mp.get("frame", frame)
            T = np.zeros(3) if frame == "world" else starts.get(n)
            entry["frame"] = frame
            own = map_landmarks(mp)
            entry.update(landmark_errors(own, lms_truth, T))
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
        if own is not None and T is not None:
            held[n] = _in_world(own, T)
            held_kind[n] = "own"
        if os.path.exists(os.path.join(d, "merged.json")):
            mg = read_json(os.path.join(d, "merged.json"))
            mframe = mg.get("frame", frame)
            Tm = np.zeros(3) if mframe == "world" else starts.get(n)
            e2 = {"frame": mframe, "merged_with": mg.get("merged_with", [])}
            for k in ("excluded", "versions"):    # the merger's reasons and posterior versions, when it sends them
                if k in mg:
                    e2[k] = mg[k]
            mlms = map_landmarks(mg)
            e2.update(landmark_errors(mlms, lms_truth, Tm))
            e2["ate_m"] = entry.get("ate_m")  # the merged map carries the same own trajectory
            e2["bytes_exchanged"] = int(mg.get("bytes_exchanged", entry.get("bytes_exchanged", 0)))
            out["merged"][n] = e2
            if Tm is not None:
                held[n] = _in_world(mlms, Tm)
                held_kind[n] = "merged"
    if len(held) >= 2:
        out["merged_disagreement_m"] = {**disagreement(held), "maps": held_kind}
    return out


def _in_world(lms: dict, T) -> dict[int, np.ndarray]:
    return {j: transform_points(T, m) for j, (m, _C) in lms.items()}


def _batch_entry(run_dir: str, truth_dir: str | None, names: list[str], truth) -> dict:
    """The joint batch's figures (``fleet.batch``); raises ``fleet.batch.Unavailable``."""
    from . import batch as fbatch

    lms_truth, tracks, starts = truth
    b, info = fbatch.run_batch(run_dir, names, truth_dir)
    T = frame_to_world(b.frame, starts)
    e = landmark_errors(b.landmarks, lms_truth, T) if T is not None else {
        **landmark_errors(b.landmarks, lms_truth), "landmark_rmse_m": None, "landmark_max_m": None}
    st = b.stats
    entry = {"frame": b.frame, **e, "solver": st["solver"], "factors": st["factors"], "measurements": st["measurements"],
             "rejected": st["rejected"], "poses": st["poses"], "iterations": st["iterations"],
             "chi2_per_dof": st["chi2_per_dof"], "robots_used": st["robots"], "excluded": st["excluded"],
             "seconds": st["seconds"], **info, "robots": {}}
    for n, (ts, P) in b.poses.items():
        # the batch's map as robot n holds it: in its start frame (the batch's own estimate of
        # that frame), put in the world with n's true start pose; in the known mode, the world map
        Tn = T if b.frame == "world" or n not in starts else compose(starts[n], inverse(P[0]))
        en = landmark_errors(b.landmarks, lms_truth, Tn) if Tn is not None else {}
        r = {"landmark_rmse_m": en.get("landmark_rmse_m"), "landmark_max_m": en.get("landmark_max_m")}
        if n in tracks and Tn is not None:
            a = ate(ts, P, tracks[n][0], tracks[n][1], T if T is not None else np.zeros(3))
            r.update({k: v for k, v in a.items() if k != "T_align"})
        else:
            r["ate_m"] = None
        entry["robots"][n] = r
    return entry


def add_ratios(res: dict) -> None:
    """``ratio_to_batch`` and ``ratio_to_batch_aligned`` on every own and merged entry: its
    landmark RMSE over the batch's, the batch's map taken as that robot holds it (``batch.robots``:
    in the unknown mode, anchored at the robot's own start, as the robot's map is)."""
    b = res.get("batch")
    if not b:
        return
    for part in ("robots", "merged"):
        for n, e in res.get(part, {}).items():
            ref = (b.get("robots", {}).get(n) or {}).get("landmark_rmse_m", b.get("landmark_rmse_m"))
            e["ratio_to_batch"] = _ratio(e.get("landmark_rmse_m"), ref)
            e["ratio_to_batch_aligned"] = _ratio(e.get("landmark_rmse_aligned_m"), b.get("landmark_rmse_aligned_m"))


def evaluate_run(run_dir: str, truth_dir: str | None = None, batch: str = "auto") -> dict:
    """The main figures plus those of every baseline under ``RUN_DIR/baselines/<kind>``, the
    joint batch reference (``batch``: "auto" when it can be computed, "on" to require it
    (``fleet.batch.Unavailable`` otherwise), "off") and the run's ``summary``."""
    names = robot_names(run_dir)
    truth = load_truth(run_dir, truth_dir, names)
    res = evaluate_dir(run_dir, truth_dir, truth=truth)
    bdir = os.path.join(run_dir, "baselines")
    if os.path.isdir(bdir):
        res["baselines"] = {k: evaluate_dir(run_dir, truth_dir, sub=os.path.join("baselines", k), truth=truth)
                            for k in sorted(os.listdir(bdir)) if os.path.isdir(os.path.join(bdir, k, "robots"))}
    rj = os.path.join(run_dir, "run.json")
    if os.path.exists(rj):
        res["run"] = {k: v for k, v in read_json(rj).items() if k in ("kind", "robots", "initial_pose", "duration_s")}
    if batch != "off":
        from . import batch as fbatch

        try:
            res["batch"] = _batch_entry(run_dir, truth_dir, names, truth)
        except fbatch.Unavailable as e:
            if batch == "on":
                raise
            res["batch_skipped"] = str(e)
        add_ratios(res)
    res["summary"] = summary(res)
    return res


def _fmt(v, nd=3) -> str:
    return "-" if v is None else (f"{v:.{nd}f}" if isinstance(v, float) else str(v))


def _table(res: dict, title: str = "errors against ground truth"):
    from rich.table import Table

    t = Table(title=title)
    for c in ("filter", "robot", "map", "landmarks", "lm RMSE m", "lm RMSE aligned m", "lm max m", "x batch",
              "x batch aligned", "NEES", "ATE m", "ATE aligned m", "bytes", "merged with"):
        t.add_column(c)
    groups = [("seif", res)] + [(k, v) for k, v in res.get("baselines", {}).items()]
    for kind, r in groups:
        for part in ("robots", "merged"):
            for n, e in r.get(part, {}).items():
                with_ = ""
                if part == "merged":
                    with_ = ",".join(e.get("merged_with", []))
                    if e.get("excluded"):
                        with_ += " (excluded " + ",".join(sorted(e["excluded"])) + ")"
                t.add_row(kind, n, "own" if part == "robots" else "merged", _fmt(e.get("landmarks")),
                          _fmt(e.get("landmark_rmse_m")), _fmt(e.get("landmark_rmse_aligned_m")),
                          _fmt(e.get("landmark_max_m")), _fmt(e.get("ratio_to_batch"), 2),
                          _fmt(e.get("ratio_to_batch_aligned"), 2), _fmt(e.get("nees"), 2), _fmt(e.get("ate_m")),
                          _fmt(e.get("ate_aligned_m")), _fmt(e.get("bytes_exchanged")), with_)
    b = res.get("batch")
    if b:
        ates = [v.get("ate_m") for v in b.get("robots", {}).values() if v.get("ate_m") is not None]
        t.add_row("batch", "joint" + (f" (without {','.join(sorted(b['excluded']))})" if b.get("excluded") else ""),
                  b.get("frame", ""), _fmt(b.get("landmarks")), _fmt(b.get("landmark_rmse_m")),
                  _fmt(b.get("landmark_rmse_aligned_m")), _fmt(b.get("landmark_max_m")), "1.00", "1.00",
                  _fmt(b.get("nees"), 2), _fmt(max(ates)) if ates else "-", "-", "0", ",".join(b.get("robots_used", [])))
    notes = []
    dis = res.get("merged_disagreement_m")
    if dis:
        pairs = ", ".join(f"{k} {_fmt(v)}" for k, v in dis["pairs"].items())
        notes.append(f"merged maps' disagreement (world frame, RMS over common landmarks): max {_fmt(dis['rms_max'])} m, "
                     f"after a fit {_fmt(dis['rms_max_aligned'])} m; pairs: {pairs}")
    if b:
        nz = b.get("noise", {})
        notes.append(f"batch: {b.get('solver')}; {b.get('factors')} factors, {b.get('measurements')} measurements "
                     f"({b.get('rejected')} gated out), chi2/dof {_fmt(b.get('chi2_per_dof'), 2)}; noise from "
                     f"{nz.get('source')}: range {nz.get('range_sigma_m')} m, bearing {nz.get('bearing_sigma_rad')} rad; "
                     f"inputs: {b.get('source')}; batch ATE column: the worst robot")
    elif res.get("batch_skipped"):
        notes.append(f"no batch reference: {res['batch_skipped']}")
    if notes:
        t.caption = "\n".join(notes)
    return t


SPREAD_LABELS = {"merged_worst_landmark_rmse_m": "worst merged lm RMSE m",
                 "merged_worst_landmark_rmse_aligned_m": "worst merged lm RMSE aligned m",
                 "merged_worst_landmark_max_m": "worst merged lm max m", "merged_min_landmarks": "fewest merged landmarks",
                 "merged_disagreement_rms_max_m": "disagreement m", "merged_disagreement_rms_max_aligned_m":
                 "disagreement aligned m", "own_worst_landmark_rmse_m": "worst own lm RMSE m",
                 "batch_landmark_rmse_m": "batch lm RMSE m", "batch_landmark_rmse_aligned_m": "batch lm RMSE aligned m",
                 "ratio_to_batch_max": "worst x batch", "ratio_to_batch_aligned_max": "worst x batch aligned"}


def _runs_tables(out: dict):
    """Per-run rows (one per run and robot's held map) and the spread over runs."""
    from rich.table import Table

    t = Table(title="runs: each robot's merged map (its own if it never merged) and the batch")
    for c in ("run", "robot", "map", "landmarks", "lm RMSE m", "lm RMSE aligned m", "lm max m", "x batch",
              "disagreement m", "batch lm RMSE m", "batch aligned m"):
        t.add_column(c)
    for r in out["runs"]:
        sm, b = r["summary"], r.get("batch") or {}
        for n, e in r.get("robots", {}).items():
            m = r.get("merged", {}).get(n)
            h = m or e
            t.add_row(os.path.basename(os.path.normpath(r["run_dir"])), n, "merged" if m else "own",
                      _fmt(h.get("landmarks")), _fmt(h.get("landmark_rmse_m")), _fmt(h.get("landmark_rmse_aligned_m")),
                      _fmt(h.get("landmark_max_m")), _fmt(h.get("ratio_to_batch"), 2),
                      _fmt(sm.get("merged_disagreement_rms_max_m")), _fmt(b.get("landmark_rmse_m")),
                      _fmt(b.get("landmark_rmse_aligned_m")))
    s = Table(title=f"spread over {out['spread']['runs']} runs")
    for c in ("figure", "min", "median", "max", "runs"):
        s.add_column(c)
    for k, v in out["spread"]["summary"].items():
        nd = 2 if k.startswith("ratio") else 3
        s.add_row(SPREAD_LABELS.get(k, k), _fmt(v["min"], nd), _fmt(v["median"], nd), _fmt(v["max"], nd), str(v["n"]))
    for n, d in out["spread"]["merged"].items():
        v = d["landmark_rmse_m"]
        s.add_row(f"{n} merged lm RMSE m", _fmt(v["min"]), _fmt(v["median"]), _fmt(v["max"]), str(v["n"]))
    return t, s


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
    if res.get("batch") and res["batch"].get("landmark_rmse_m") is not None:
        ax.axhline(res["batch"]["landmark_rmse_m"], color="k", ls="--", lw=0.8, label="joint batch")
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


def markdown_runs(out: dict) -> str:
    """Several runs as Markdown: the per-run summary rows, then the spread."""
    keys = [k for k in SUMMARY_KEYS if k != "merged_disagreement_rms_max_aligned_m"]
    rows = ["| run | " + " | ".join(SPREAD_LABELS[k] for k in keys) + " |", "|" + "---|" * (1 + len(keys))]
    for r in out["runs"]:
        rows.append(f"| {os.path.basename(os.path.normpath(r['run_dir']))} | "
                    + " | ".join(_fmt(r["summary"].get(k), 2 if k.startswith("ratio") else 3) for k in keys) + " |")
    rows += ["", "| figure | min | median | max | runs |", "|---|---|---|---|---|"]
    for k, v in out["spread"]["summary"].items():
        nd = 2 if k.startswith("ratio") else 3
        rows.append(f"| {SPREAD_LABELS.get(k, k)} | {_fmt(v['min'], nd)} | {_fmt(v['median'], nd)} | {_fmt(v['max'], nd)} | {v['n']} |")
    return "\n".join(rows)


def _markdown_batch(res: dict) -> str:
    lines = []
    b = res.get("batch")
    if b:
        lines.append(f"Joint batch ({b.get('frame')}, {len(b.get('robots_used', []))} robots, noise from "
                     f"{b.get('noise', {}).get('source')}): landmark RMSE {_fmt(b.get('landmark_rmse_m'))} m, after a fit "
                     f"{_fmt(b.get('landmark_rmse_aligned_m'))} m, {b.get('landmarks')} landmarks.")
        ratios = ", ".join(f"{n} {_fmt(e.get('ratio_to_batch'), 2)}" for n, e in res.get("merged", {}).items())
        if ratios:
            lines.append(f"Merged map / batch (no fit): {ratios}.")
    dis = res.get("merged_disagreement_m")
    if dis:
        lines.append(f"The robots' maps disagree by at most {_fmt(dis['rms_max'])} m RMS in the world frame "
                     f"({_fmt(dis['rms_max_aligned'])} m after a fit).")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="fleet eval", description="errors of run directories against ground truth, "
                                 "with a centralized batch reference and, over several runs, their spread")
    ap.add_argument("run_dirs", nargs="+", metavar="RUN_DIR")
    ap.add_argument("--truth", default=None, help="a MR.CLAM dataset directory, or a truth directory "
                    "with landmarks.json (default: RUN_DIR/truth and robots/*/truth.tum)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--no-plots", action="store_true")
    ap.add_argument("--markdown", action="store_true", help="print the results as a Markdown table")
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--batch", dest="batch", action="store_const", const="on",
                   help="require the centralized GTSAM batch reference (exit 1 if it cannot be computed)")
    g.add_argument("--no-batch", dest="batch", action="store_const", const="off", help="skip the batch reference")
    ap.set_defaults(batch="auto")
    args = ap.parse_args(argv)
    for rd in args.run_dirs:
        if not os.path.isdir(os.path.join(rd, "robots")):
            print(f"fleet eval: {rd}: not a run directory (no robots/)", file=sys.stderr)
            return 2
    if args.truth is not None and not os.path.isdir(args.truth):
        print(f"fleet eval: --truth {args.truth}: not a directory", file=sys.stderr)
        return 2
    from .batch import Unavailable

    results = []
    for rd in args.run_dirs:
        try:
            res = evaluate_run(rd, args.truth, batch=args.batch)
        except Unavailable as e:
            print(f"fleet eval: {rd}: no batch reference: {e}", file=sys.stderr)
            return 1
        with open(os.path.join(rd, "eval.json"), "w") as fh:
            json.dump(res, fh, indent=1)
        if not args.no_plots:
            res.setdefault("figures", _plots(rd, res, args.truth))
        res["run_dir"] = rd
        results.append(res)
    if len(results) == 1:
        res = results[0]
        res.pop("run_dir")
        if args.json:
            print(json.dumps(res))
        elif args.markdown:
            print(markdown(res))
            extra = _markdown_batch(res)
            if extra:
                print("\n" + extra)
        else:
            from rich.console import Console

            Console(width=max(Console().width, 190)).print(_table(res))
        return 0
    out = {"runs": results, "spread": spread(results)}
    if args.json:
        print(json.dumps(out))
    elif args.markdown:
        print(markdown_runs(out))
    else:
        from rich.console import Console

        con = Console(width=max(Console().width, 190))
        for t in _runs_tables(out):
            con.print(t)
    return 0
