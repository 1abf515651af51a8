"""Merged maps on windows of a MR.CLAM recording, against the joint batch of each window.

``python -m fleet.window_study DIR [--length 500] [--step 250] [--variants default-seif,default-ekf]``

Only one recording of the release may be at hand, and a merge tuned on it must also hold on
the others. Every window ``[start, start + length)`` of the recording is a recording of its
own (``datasets.mrclam.window``: t0 there, odometry re-integrated, known start poses from the
groundtruth at each robot's first command): different trajectories, different stretches
without landmarks, different heading drift before the first landmarks. For each window and
each filter variant (``fleet.filter_study`` names, ``--set KEY=VALUE`` as there), every robot
runs its filter, the final posteriors are merged by the consensus merge (``datasets.offline
.merge_all``, the agents' code), and the merged map is scored against the groundtruth with no
fit and after an SE(2) fit, next to the joint GTSAM batch of the same window (``--no-batch`` to
skip it; it needs the optional ``[batch]`` extra). The table also gives, per variant, each
map's frame check: how many standard deviations of its own claimed frame uncertainty (the
merge's prior, ``merger.consensus.frame_covariance``) its true heading offset is.

Pure study code: the only I/O is reading the dataset and printing (markdown, or ``--json``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from datasets import mrclam, offline
from fleetlib.se2 import rot
from merger import consensus, joint
from robot_agent.seif import SEIFConfig

from . import evaluate as ev
from . import filter_study as fs


def windows(duration_s: float, length_s: float, step_s: float) -> list[float]:
    """Window starts: every ``step_s`` while a window still holds at least half its length."""
    out, s = [], 0.0
    while duration_s - s >= 0.5 * length_s:
        out.append(s)
        s += step_s
    return out


def frame_z(post, landmarks: dict) -> float | None:
    """The map's true heading offset over the heading sd its posterior claims (None: too few)."""
    prep = consensus.prepare(post)
    mi = prep.map_input
    if mi.prior_cov is None or len(mi.ids) < 2:
        return None
    truth = np.array([landmarks[int(j)] for j in mi.ids])
    T = ev.umeyama_se2(mi.means, truth)
    return float(T[2] / np.sqrt(mi.prior_cov[2, 2]))


def similarity_fit(P: np.ndarray, Q: np.ndarray) -> tuple[float, float]:
    """(scale, RMSE after the best similarity s R P + t onto Q): Umeyama 1991 with scale."""
    Pc, Qc = P - P.mean(0), Q - Q.mean(0)
    U, S, Vt = np.linalg.svd(Pc.T @ Qc)
    d = np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0
    R = Vt.T @ np.diag([1.0, d]) @ U.T
    scale = float((S[0] + d * S[1]) / np.sum(Pc ** 2))
    e = scale * (R @ Pc.T).T - Qc
    return scale, float(np.sqrt(np.mean(np.sum(e ** 2, axis=1))))


def map_diagnostics(runs: dict, landmarks: dict, scale_sigma: float | None = joint.SCALE_PRIOR_SD) -> dict:
    """Per map, against the groundtruth: heading offset, shape after an SE(2) fit, scale and
    shape after a similarity fit, overconfidence (chi2 per dof of the SE(2)-fitted residuals
    in the map's own claimed covariances), and the merge's shape factor s^2 (None: not fused)."""
    preps = {n: consensus.prepare(r.post) for n, r in runs.items()}
    s2, k = {}, {}
    for g in consensus.solve(preps, scale_sigma=scale_sigma):
        s2.update(g.shape_scale)
        k.update(g.scales)
    out = {}
    for n, p in preps.items():
        mi = p.map_input
        if len(mi.ids) < 3:
            continue
        Q = np.array([landmarks[int(j)] for j in mi.ids])
        T = ev.umeyama_se2(mi.means, Q)
        R = rot(float(T[2]))
        e = (R @ mi.means.T).T + T[:2] - Q
        q = sum(float(ei @ np.linalg.solve(R @ C @ R.T, ei)) for ei, C in zip(e, mi.covs))
        scale, sim = similarity_fit(mi.means, Q)
        out[n] = {"heading_offset_rad": float(T[2]), "shape_se2_m": float(np.sqrt(np.mean(np.sum(e ** 2, axis=1)))),
                  "scale": scale, "shape_similarity_m": sim, "chi2_per_dof": q / max(1, 2 * len(Q) - 3),
                  "merge_shape_scale": s2.get(n), "merge_scale": k.get(n)}
    return out


def run_window(ds: mrclam.Dataset, variants: list[fs.Variant], batch: bool,
               scale_sigma: float | None = joint.SCALE_PRIOR_SD) -> dict:
    """{variant name: {merged_rmse_m, merged_rmse_aligned_m, landmarks, excluded, frame_z}, batch: ...}."""
    out: dict = {"variants": {}}
    names = sorted(ds.robots, key=lambda n: ds.robots[n].subject)
    ids = set(ds.landmarks)
    ekf_runs = None
    for v in variants:
        noise = offline.NoiseModel(**v.noise)
        cfg = SEIFConfig(max_active=v.max_active)
        runs = {n: offline.run_filter(ds.robots[n], v.kind, noise, "known", cfg, v.max_step_s, ids,
                                      every_odometry=v.every_odometry) for n in names}
        if v.kind == "ekf" and v.max_step_s == 1.0 and not v.every_odometry and ekf_runs is None:
            ekf_runs = runs
        merged = offline.merge_all(runs, scale_sigma=scale_sigma)
        worst = None
        for n, m in merged.items():
            e = ev.landmark_errors(m.fused.landmarks, ds.landmarks)
            if e["landmark_rmse_m"] is not None and (worst is None or e["landmark_rmse_m"] > worst["landmark_rmse_m"]):
                worst = e
        excluded = sorted({x for m in merged.values() for x in m.excluded})
        own = {n: ev.landmark_errors(r.landmarks, ds.landmarks)["landmark_rmse_m"] for n, r in runs.items()}
        out["variants"][v.name] = {
            "merged_rmse_m": None if worst is None else worst["landmark_rmse_m"],
            "merged_rmse_aligned_m": None if worst is None else worst["landmark_rmse_aligned_m"],
            "landmarks": None if worst is None else worst["landmarks"],
            "excluded": excluded, "own_rmse_m": own,
            "frame_z": {n: frame_z(r.post, ds.landmarks) for n, r in runs.items()},
            "maps": map_diagnostics(runs, ds.landmarks, scale_sigma)}
    if batch and offline.gtsam_available() and len(names) > 1:
        if ekf_runs is None:
            ekf_runs = {n: offline.run_filter(ds.robots[n], "ekf", offline.NoiseModel(), "known", None, 1.0, ids)
                        for n in names}
        b = offline.run_gtsam(ds, names, ekf_runs, initial_pose="known")
        e = ev.landmark_errors(b.landmarks, ds.landmarks)
        out["batch"] = {"merged_rmse_m": e["landmark_rmse_m"], "merged_rmse_aligned_m": e["landmark_rmse_aligned_m"],
                        "landmarks": e["landmarks"]}
    return out


def markdown(rows: list[tuple[float, float, dict]], variants: list[fs.Variant]) -> str:
    has_batch = any("batch" in r for _, _, r in rows)
    head = ["window s"] + [f"{v.name} merged (fit)" for v in variants]
    if has_batch:
        head += ["joint batch (fit)"] + [f"{v.name} / batch" for v in variants]
    head += [f"{v.name} excluded; max abs frame z" for v in variants]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for a, b, r in rows:
        cells = [f"{a:.0f}-{b:.0f}"]
        vs = r["variants"]
        for v in variants:
            x = vs[v.name]
            cells.append("-" if x["merged_rmse_m"] is None else f"{x['merged_rmse_m']:.3f} ({x['merged_rmse_aligned_m']:.3f})")
        if has_batch:
            bt = r.get("batch")
            cells.append("-" if not bt else f"{bt['merged_rmse_m']:.3f} ({bt['merged_rmse_aligned_m']:.3f})")
            for v in variants:
                x = vs[v.name]
                ok = bt and x["merged_rmse_m"] is not None and bt["merged_rmse_m"]
                cells.append(f"{x['merged_rmse_m'] / bt['merged_rmse_m']:.2f}" if ok else "-")
        for v in variants:
            x = vs[v.name]
            z = [abs(q) for n, q in x["frame_z"].items() if q is not None and n not in x["excluded"]]
            cells.append(f"{','.join(n.replace('robot', 'r') for n in x['excluded']) or 'none'}; "
                         f"{max(z):.1f}" if z else "-")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def per_map_markdown(rows: list[tuple[float, float, dict]], variants: list[fs.Variant]) -> str:
    head = ["window s", "variant", "map", "heading offset rad", "shape after SE(2) fit m", "scale",
            "shape after similarity fit m", "chi2/dof against the truth", "merge's s^2", "merge's scale"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for a, b, r in rows:
        for v in variants:
            for n, d in sorted(r["variants"][v.name]["maps"].items()):
                s2 = d["merge_shape_scale"]
                lines.append(f"| {a:.0f}-{b:.0f} | {v.name} | {n} | {d['heading_offset_rad']:+.3f} | "
                             f"{d['shape_se2_m']:.3f} | {d['scale']:.3f} | {d['shape_similarity_m']:.3f} | "
                             f"{d['chi2_per_dof']:.1f} | {'not fused' if s2 is None else f'{s2:.1f}'} | "
                             f"{'-' if d.get('merge_scale') is None else format(d['merge_scale'], '.4f')} |")
    return "\n".join(lines)


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m fleet.window_study", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dir", help="a MR.CLAM Dataset directory")
    ap.add_argument("--length", type=float, default=500.0, help="window length, s (default 500)")
    ap.add_argument("--step", type=float, default=250.0, help="between window starts, s (default 250)")
    ap.add_argument("--variants", default="default-seif,default-ekf",
                    help=f"comma-separated fleet.filter_study names ({', '.join(fs.VARIANTS)})")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="modify every variant (as in fleet.filter_study)")
    ap.add_argument("--robots", default=None, help="robot numbers, e.g. 1,2 (default: all)")
    ap.add_argument("--no-batch", action="store_true", help="skip the joint GTSAM batch of each window")
    ap.add_argument("--per-map", action="store_true",
                    help="also a table of every map against the truth: heading offset, shape, scale, "
                         "overconfidence, and the merge's shape factor")
    ap.add_argument("--merge-scale-sd", type=float, default=joint.SCALE_PRIOR_SD, metavar="SD",
                    help=f"prior sd of each map's log-scale in the merge (slam.merge_scale_sd; default "
                         f"{joint.SCALE_PRIOR_SD:g}); 0: rigid offsets only")
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        if not (args.length > 0 and args.step > 0):
            raise ValueError("--length and --step must be > 0")
        sets = {k: vals[0] for k, vals in fs._kv(args.set, multi=False)}
        variants = [fs.VARIANTS[n.strip()] for n in args.variants.split(",") if n.strip()]
        variants = [fs.modify(v, **sets) if sets else v for v in variants]
        robots = [int(s) for s in args.robots.split(",")] if args.robots else None
    except (ValueError, KeyError) as e:
        print(f"window_study: bad argument: {e}", file=sys.stderr)
        return 2
    ds = fs.load_dataset(args.dir, robots, "window_study")
    if ds is None:
        return 2
    rows = []
    for a in windows(ds.duration_s, args.length, args.step):
        t0 = time.monotonic()
        w = mrclam.window(ds, a, args.length)
        r = run_window(w, variants, not args.no_batch, args.merge_scale_sd if args.merge_scale_sd > 0 else None)
        b = a + w.duration_s
        rows.append((a, b, r))
        summary = " ".join(f"{n} {x['merged_rmse_m']:.3f}" for n, x in r["variants"].items() if x["merged_rmse_m"] is not None)
        if "batch" in r:
            summary += f" batch {r['batch']['merged_rmse_m']:.3f}"
        print(f"# {a:.0f}-{b:.0f} s: {summary} ({time.monotonic() - t0:.0f} s)", file=sys.stderr, flush=True)
    if args.json:
        print(json.dumps({"dataset": args.dir, "length_s": args.length, "step_s": args.step,
                          "variants": [{"name": v.name, "kind": v.kind, "noise": v.noise} for v in variants],
                          "windows": [{"start_s": a, "end_s": b, **r} for a, b, r in rows]}, default=float))
    else:
        print(markdown(rows, variants))
        if args.per_map:
            print()
            print(per_map_markdown(rows, variants))
    return 0


if __name__ == "__main__":
    sys.exit(main())
