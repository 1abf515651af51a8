"""Why a robot's own map degrades in a crowd: an analysis of a simulation run directory.

``python -m fleet.crowd_study RUN_DIR [--json]`` reads ``recording.mcap`` (the robots'
own detections and odometry, and, for evaluation only, ``sim/truth/*`` and ``sim/world``) and
sorts every error source the issue names by what it costs:

- **landmark detections**: the error of each landmark detection against the truth (range
  and bearing from the observing robot's TRUE pose at the detection stamp to the landmark's
  true position), split by what lay in front of the landmark: "clear", "robot near the line
  of sight" (another robot's body within ``OCCLUSION_MARGIN_M`` of the segment camera ->
  landmark, nearer than the landmark: partial occlusion), and gross errors (beyond
  ``GROSS_SIGMA`` times the fleet file's measurement sigmas) counted separately with, for each,
  whether a robot stood within 0.5 m of where the detection put the landmark (colour
  confusion of a robot's marker or body for the landmark);
- **odometry**: the error of each odometry increment (consecutive ``robot/<name>/odom``
  poses) against the truth increment over the same interval, in the robot frame
  (forward, lateral, heading), split by whether another robot was within ``CONTACT_M``
  (centre distance: touching is 2 x 0.177 m) or a wall/obstacle was near (unknown here:
  reported as "alone" when no robot is near);
- **robots seen as landmarks**: robot detections (``robot``) are never used as landmarks by
  the agent; counted for completeness.

Pure analysis: reads files, prints a table or one JSON object.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from collections import defaultdict

import msgspec
import numpy as np

from fleetlib import config as fconfig
from fleetlib import msgs
from fleetlib.se2 import between, wrap_angle

ROBOT_RADIUS_M = fconfig.ROBOT_RADIUS_M
OCCLUSION_MARGIN_M = 0.15     # a robot body this close to the line of sight may hide part of the ball
CONTACT_M = 2 * ROBOT_RADIUS_M + 0.05
GROSS_SIGMA = 5.0


def _truth_tracks(path: str) -> tuple[dict[str, tuple[np.ndarray, np.ndarray]], dict[int, np.ndarray]]:
    from .recorder import read_mcap

    tr: dict[str, list] = defaultdict(list)
    world: dict[int, np.ndarray] = {}
    for topic, _schema, _t, data in read_mcap(path):
        if topic.startswith("sim/truth/"):
            d = msgspec.msgpack.decode(data)
            tr[topic[len("sim/truth/"):]].append((float(d["stamp"]), d["pose"]))
        elif topic == "sim/world" and not world:
            d = msgspec.msgpack.decode(data)
            for lm in d.get("landmarks", []):
                world[int(lm["id"])] = np.asarray(lm["position"][:2], dtype=float)
    out = {}
    for n, rows in tr.items():
        rows.sort(key=lambda r: r[0])
        t = np.array([r[0] for r in rows])
        P = np.array([r[1][:3] for r in rows], dtype=float)
        out[n] = (t, P)
    return out, world


def _at(track, t: float) -> np.ndarray:
    ts, P = track
    th = np.unwrap(P[:, 2])
    return np.array([np.interp(t, ts, P[:, 0]), np.interp(t, ts, P[:, 1]), wrap_angle(np.interp(t, ts, th))])


def _seg_dist(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """(distance of p from segment a-b, position along it in [0, 1])."""
    ab = b - a
    s = float(np.clip(np.dot(p - a, ab) / max(float(ab @ ab), 1e-12), 0.0, 1.0))
    return float(np.linalg.norm(p - (a + s * ab))), s


def analyse(run_dir: str) -> dict:
    from .recorder import read_mcap

    cfg = fconfig.load(os.path.join(run_dir, "fleet.toml"))
    sr, sb = cfg.slam.range_sigma_m, cfg.slam.bearing_sigma_rad
    rec = os.path.join(run_dir, "recording.mcap")
    truth, world = _truth_tracks(rec)
    if not world:
        world = {lm.id: np.asarray(lm.position, dtype=float) for lm in cfg.world.landmarks}
    names = sorted(truth)
    det = defaultdict(lambda: defaultdict(list))      # robot -> class -> [(dr, db)]
    gross = defaultdict(list)                         # robot -> [dict]
    robot_dets = defaultdict(int)
    odo_prev: dict[str, tuple[float, np.ndarray]] = {}
    odo_err = defaultdict(lambda: defaultdict(list))  # robot -> "contact"/"alone" -> [(fwd, lat, dth, dt)]
    for topic, _schema, _t, data in read_mcap(rec):
        parts = topic.split("/")
        if len(parts) != 3 or parts[0] != "robot" or parts[2] not in ("detections", "odom"):
            continue
        me = parts[1]
        if me not in truth:
            continue
        if parts[2] == "odom":
            m = msgspec.msgpack.decode(data, type=msgs.Odom)
            p = np.asarray(m.pose, dtype=float)
            if me in odo_prev:
                t0, p0 = odo_prev[me]
                if m.stamp > t0:
                    g0, g1 = _at(truth[me], t0), _at(truth[me], m.stamp)
                    do, dg = between(p0, p), between(g0, g1)
                    e = np.array([do[0] - dg[0], do[1] - dg[1], wrap_angle(do[2] - dg[2])])
                    near = min((np.hypot(*(_at(truth[o], m.stamp)[:2] - g1[:2])) for o in names if o != me),
                               default=math.inf)
                    odo_err[me]["contact" if near < CONTACT_M else "alone"].append((*e, m.stamp - t0))
            odo_prev[me] = (m.stamp, p)
            continue
        m = msgspec.msgpack.decode(data, type=msgs.Detections)
        x = _at(truth[me], m.stamp)
        others = {o: _at(truth[o], m.stamp) for o in names if o != me}
        for d in m.detections:
            if d.robot is not None:
                robot_dets[me] += 1
                continue
            if d.id is None or d.id not in world:
                continue
            L = world[d.id]
            dx, dy = L - x[:2]
            r_true = math.hypot(dx, dy)
            b_true = wrap_angle(math.atan2(dy, dx) - x[2])
            dr, db = d.range - r_true, float(wrap_angle(d.bearing - b_true))
            occl = min((_seg_dist(p[:2], x[:2], L)[0] for p in others.values()
                        if np.hypot(*(p[:2] - x[:2])) < r_true), default=math.inf)
            cls = "robot_near_line_of_sight" if occl < ROBOT_RADIUS_M + OCCLUSION_MARGIN_M else "clear"
            if abs(dr) > GROSS_SIGMA * sr or abs(db) > GROSS_SIGMA * sb:
                a = x[2] + d.bearing
                seen_at = x[:2] + d.range * np.array([math.cos(a), math.sin(a)])
                near_robot = min((float(np.hypot(*(p[:2] - seen_at))) for p in others.values()), default=math.inf)
                gross[me].append({"stamp": m.stamp, "id": d.id, "dr": dr, "db": db, "class": cls,
                                  "robot_at_detection_m": near_robot})
                cls = "gross"
            det[me][cls].append((dr, db))

    def stats(rows):
        a = np.asarray(rows, dtype=float).reshape(-1, 2)
        if not len(a):
            return {"n": 0}
        return {"n": int(len(a)), "range_bias_m": float(a[:, 0].mean()), "range_rms_m": float(np.sqrt((a[:, 0] ** 2).mean())),
                "bearing_bias_rad": float(a[:, 1].mean()), "bearing_rms_rad": float(np.sqrt((a[:, 1] ** 2).mean()))}

    def ostats(rows):
        a = np.asarray(rows, dtype=float).reshape(-1, 4)
        if not len(a):
            return {"n": 0}
        T = float(a[:, 3].sum())
        return {"n": int(len(a)), "seconds": T,
                "forward_rw_m_per_sqrt_s": float(math.sqrt((a[:, 0] ** 2).sum() / max(T, 1e-9))),
                "lateral_rw_m_per_sqrt_s": float(math.sqrt((a[:, 1] ** 2).sum() / max(T, 1e-9))),
                "heading_rw_rad_per_sqrt_s": float(math.sqrt((a[:, 2] ** 2).sum() / max(T, 1e-9))),
                "lateral_total_m": float(np.abs(a[:, 1]).sum()),
                "max_lateral_step_m": float(np.abs(a[:, 1]).max())}

    out = {"robots": {}}
    for n in names:
        out["robots"][n] = {
            "detections": {c: stats(det[n][c]) for c in ("clear", "robot_near_line_of_sight", "gross")},
            "gross": gross[n][:20], "gross_count": len(gross[n]),
            "gross_with_robot_at_detection": sum(1 for g in gross[n] if g["robot_at_detection_m"] < 0.5),
            "robot_detections": robot_dets[n],
            "odometry": {c: ostats(odo_err[n][c]) for c in ("alone", "contact")},
        }
    return out


def _table(res: dict) -> str:
    lines = ["| robot | clear n / range rms / bearing rms | robot near line of sight n / range rms / bearing rms "
             "| gross (robot at detection) | odometry lateral rw alone / in contact (m/sqrt s) | contact s |",
             "|---|---|---|---|---|---|"]
    for n, r in res["robots"].items():
        c, o = r["detections"]["clear"], r["detections"]["robot_near_line_of_sight"]
        oa, oc = r["odometry"]["alone"], r["odometry"]["contact"]

        def f(s):
            return f"{s['n']} / {s['range_rms_m']:.4f} / {s['bearing_rms_rad']:.4f}" if s["n"] else "0"
        lines.append(f"| {n} | {f(c)} | {f(o)} | {r['gross_count']} ({r['gross_with_robot_at_detection']}) | "
                     f"{oa.get('lateral_rw_m_per_sqrt_s', float('nan')):.4f} / {oc.get('lateral_rw_m_per_sqrt_s', float('nan')):.4f} | "
                     f"{oc.get('seconds', 0.0):.1f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m fleet.crowd_study", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run_dir")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if not os.path.exists(os.path.join(args.run_dir, "recording.mcap")):
        print(f"crowd_study: {args.run_dir}: no recording.mcap", file=sys.stderr)
        return 2
    res = analyse(args.run_dir)
    print(json.dumps(res, default=float) if args.json else _table(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
