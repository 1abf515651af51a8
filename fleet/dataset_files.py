"""The run directory of a dataset run (docs/run_dir.md): the dataset's truth, and the maps,
trajectories and statistics of the offline filters. ``fleet dataset`` (offline) and the live
replay (``fleet.dataset_replay``) both write through these."""

from __future__ import annotations

import datetime as _dt
import json
import os

import numpy as np

from datasets import mrclam
from fleetlib.se2 import compose, inverse, rot, transform_points

from .rundir import tum_text, write_text


def write_json(path: str, obj) -> None:
    """JSON with indent 1 (the layout these files always had)."""
    write_text(path, json.dumps(obj, indent=1))


def write_truth(run_dir: str, ds: mrclam.Dataset, t_end: float) -> None:
    write_json(os.path.join(run_dir, "truth", "landmarks.json"),
           [{"id": int(j), "position": [float(p[0]), float(p[1])]} for j, p in sorted(ds.landmarks.items())])
    for name, r in ds.robots.items():
        d = os.path.join(run_dir, "robots", name)
        keep = (r.gt_t >= r.t_start - 1.0) & (r.gt_t <= t_end + 1.0)
        write_text(os.path.join(d, "truth.tum"), tum_text(r.gt_t[keep], r.gt_pose[keep]))
        write_json(os.path.join(d, "start_pose.json"), {"pose": [float(v) for v in r.start_pose],
                                                     "stamp": r.t_start})


def lm_json(landmarks: dict) -> list[dict]:
    return [{"id": int(j), "mean": [float(v) for v in m], "cov": np.asarray(C, dtype=float).tolist()}
            for j, (m, C) in sorted(landmarks.items())]


def map_payload(frame: str, pose, pose_cov, landmarks: dict, stamp: float) -> dict:
    """The JSON form of a robot/<name>/map payload (msgs.Map)."""
    return {"schema": "Map/1", "stamp": float(stamp), "frame": frame, "pose": [float(v) for v in pose],
            "pose_cov": np.asarray(pose_cov, dtype=float).tolist(), "landmarks": lm_json(landmarks)}


def merged_payload(frame: str, pose, pose_cov, landmarks: dict, stamp: float, merged_with, T_self_peer: dict,
                   bytes_exchanged: int, excluded: dict | None = None, versions: dict | None = None) -> dict:
    p = map_payload(frame, pose, pose_cov, landmarks, stamp)
    p.update({"schema": "Merged/1", "merged_with": sorted(merged_with),
              "T_self_peer": {k: [float(v) for v in T] for k, T in T_self_peer.items()},
              "bytes_exchanged": int(bytes_exchanged), "excluded": dict(excluded or {}),
              "versions": {k: int(v) for k, v in (versions or {}).items()}})
    return p


def write_offline(run_dir: str, ds: mrclam.Dataset, results: dict, batch: dict | None) -> None:
    """robots/<name>/... for the SEIF, baselines/<kind>/robots/<name>/... for the others."""
    for kind, r in results.items():
        base = run_dir if kind == "seif" else os.path.join(run_dir, "baselines", kind)
        for name, run in r["runs"].items():
            d = os.path.join(base, "robots", name)
            write_text(os.path.join(d, "estimate.tum"), tum_text(run.stamps, run.poses))
            write_text(os.path.join(d, "frame.txt"), run.frame + "\n")
            mp = map_payload(run.frame, run.poses[-1], run.pose_cov, run.landmarks, run.stamps[-1])
            write_json(os.path.join(d, "map.json"), mp)
            write_json(os.path.join(d, "map_before_merge.json"), mp)
            m = r["merged"].get(name)
            nbytes = 0
            if m is not None:
                f = m.fused
                nbytes = m.bytes_exchanged
                write_json(os.path.join(d, "merged.json"),
                       merged_payload(f.frame, f.pose, f.pose_cov, f.landmarks, run.stamps[-1], f.merged_with,
                                      f.T_self_peer, nbytes, m.excluded, f.versions))
            write_json(os.path.join(d, "stats.json"), {
                "schema": "AgentStats/1", "stamp": float(run.stamps[-1]), "robot": name, "steps": run.stats["steps"],
                "landmarks": len(run.landmarks), "detections": run.stats["accepted"] + run.stats["rejected"]
                + run.stats["initialised"], "dropped": {"gated": run.stats["rejected"]},
                "merges": len(m.fused.merged_with) if m is not None else 0,
                "merge_rejections": len(m.failed) if m is not None else 0, "bytes_exchanged": nbytes,
                "filter": kind, "gate": run.stats})
    if batch:
        base = os.path.join(run_dir, "baselines", "gtsam")
        joint = batch.get("joint")
        for name, b in batch["robots"].items():
            d = os.path.join(base, "robots", name)
            ts, P = b.poses[name]
            write_text(os.path.join(d, "estimate.tum"), tum_text(ts, P))
            write_text(os.path.join(d, "frame.txt"), b.frame + "\n")
            write_json(os.path.join(d, "map.json"), map_payload(b.frame, P[-1], np.eye(3) * np.nan, b.landmarks, ts[-1]))
            write_json(os.path.join(d, "stats.json"), {"schema": "AgentStats/1", "robot": name, "bytes_exchanged": 0,
                                                   "batch": b.stats})
            if joint is not None and name in joint.poses:
                jts, JP = joint.poses[name]
                if joint.frame == "world":
                    frame, lms, T = "world", joint.landmarks, np.zeros(3)
                else:  # the joint map is in the first robot's start frame: re-express it in this robot's
                    frame = f"{name}/start"
                    T = inverse(JP[0])  # T_name_ref
                    R = rot(float(T[2]))
                    lms = {j: (transform_points(T, m), R @ C @ R.T) for j, (m, C) in joint.landmarks.items()}
                write_json(os.path.join(d, "merged.json"),
                       merged_payload(frame, compose(T, JP[-1]), np.eye(3) * np.nan, lms, jts[-1],
                                      [n for n in joint.poses if n != name], {}, 0))


def write_run_json(run_dir: str, ds: mrclam.Dataset, args, duration_s: float, argv: list[str]) -> None:
    write_json(os.path.join(run_dir, "run.json"), {
        "kind": "mrclam", "started": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "duration_s": float(duration_s), "robots": sorted(ds.robots, key=lambda n: ds.robots[n].subject),
        "initial_pose": args.initial_pose, "command": ["fleet", "dataset"] + list(argv), "seed": 0,
        "dataset": os.path.abspath(ds.path), "offline": bool(args.offline), "speed": args.speed,
        "preprocessing": ds.stats})


# ------------------------------------------------------------------------------ main
