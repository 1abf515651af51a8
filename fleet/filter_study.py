"""Single-robot filter study on a MR.CLAM recording: which noise model, gate and stepping give
the best own maps (known start poses). ``python -m fleet.filter_study DIR [options]``.

Every variant is one filter (EKF, EIF or SEIF, datasets/offline.py ``run_filter``) per robot
with one ``NoiseModel`` and stepping; the table reports, per robot, the own map's landmark
RMSE against the groundtruth with no fit and, in brackets, after the best SE(2) fit, and the
number of gated measurements. Variants are named (``VARIANTS``) and may be modified on the
command line (``--set key=value``, NoiseModel fields, ``max_active``, ``max_step_s``,
``every_odometry``), or swept over a grid (``--grid key=v1,v2,...``, repeatable: the cross
product). Prints a markdown table and, with ``--json``, one JSON object.

Pure study code: the only I/O is reading the dataset and printing.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import sys
import time

import numpy as np

from datasets import mrclam, offline
from robot_agent.seif import SEIFConfig

from . import evaluate as ev

# The plain EKF of issue 11: constant noise densities, 99 % joint gate, steps at every
# odometry stamp (see docs/mrclam.md, "Filter study").
PLAIN = dict(v_rel=0.0, v_abs_mps=0.02, w_rel=0.0, w_abs_rps=0.05, tau_s=1.0, range_sigma_m=0.13,
             bearing_sigma_rad=0.012, gate_chi2=9.21, gate_joint=True, v_gain=1.0)
# The noise model of the project before this study (NoiseModel's former defaults).
PROJECT = dict(v_rel=0.15, v_abs_mps=0.01, w_rel=0.2, w_abs_rps=0.05, tau_s=1.0, range_sigma_m=0.13,
               bearing_sigma_rad=0.011, gate_chi2=13.82, gate_joint=False, range_rel=0.0, cmd_delay_s=0.0,
               v_gain=1.0)


@dataclasses.dataclass(frozen=True)
class Variant:
    name: str
    kind: str = "seif"
    noise: dict = dataclasses.field(default_factory=dict)   # NoiseModel overrides (on its defaults)
    max_active: int | None = 8
    max_step_s: float = 1.0
    every_odometry: bool = False
    note: str = ""


def _v(name, kind="seif", note="", max_active=8, max_step_s=1.0, every_odometry=False, **noise):
    return Variant(name, kind, noise, max_active, max_step_s, every_odometry, note)


VARIANTS: dict[str, Variant] = {v.name: v for v in [
    _v("project-ekf", "ekf", "the project's former model: speed-proportional, tau 1 s, 99.9 % marginal gate", **PROJECT),
    _v("project-seif", "seif", "the same, SEIF", **PROJECT),
    _v("plain-ekf", "ekf", "issue 11's plain EKF: constant densities, 99 % joint gate, odometry-rate steps",
       every_odometry=True, **PLAIN),
    _v("plain-ekf-scans", "ekf", "the plain EKF stepping at scans (and every 1 s) like the dataset path", **PLAIN),
    _v("plain-seif", "seif", "the plain model in the SEIF, stepping at scans", **PLAIN),
    _v("default-ekf", "ekf", "NoiseModel() defaults, EKF"),
    _v("default-seif", "seif", "NoiseModel() defaults, SEIF (the dataset path)"),
    _v("unanchored-seif", "seif", "NoiseModel() defaults, SEIF, posteriors without the start pose's heading "
       "anchor (the merge trusts the filter's own frame covariance)", anchor=False),
    _v("unanchored-ekf", "ekf", "the same, EKF", anchor=False),
    _v("fej-ekf", "ekf", "NoiseModel() defaults, EKF with first-estimates Jacobians (Huang et al. 2008)",
       jacobians="fej"),
    _v("oc-ekf", "ekf", "NoiseModel() defaults, observability-constrained EKF (Huang et al. 2010)", jacobians="oc"),
    _v("calibrated-seif", "seif", "NoiseModel() defaults with the forward odometry calibration 0.97 (docs/mrclam.md)",
       v_gain=0.97),
]}

_INT = {"max_active", "relocalise_after"}
_BOOL = {"every_odometry", "gate_joint", "anchor"}


def _parse_value(key: str, text: str):
    if key in _BOOL:
        if text.lower() not in ("true", "false", "1", "0"):
            raise ValueError(f"{key}: expected true/false, got {text!r}")
        return text.lower() in ("true", "1")
    if key in _INT:
        return None if text.lower() == "none" else int(float(text))
    if key == "jacobians":
        from robot_agent.ekf import JACOBIANS

        if text not in JACOBIANS:
            raise ValueError(f"jacobians: one of {JACOBIANS}, got {text!r}")
        return text
    if key == "kind":
        if text not in offline.KINDS:
            raise ValueError(f"kind: one of {offline.KINDS}, got {text!r}")
        return text
    return float(text)


_NOISE_FIELDS = {f.name for f in dataclasses.fields(offline.NoiseModel)}


def modify(v: Variant, **kw) -> Variant:
    noise = dict(v.noise)
    top = {}
    for k, val in kw.items():
        if k in _NOISE_FIELDS:
            noise[k] = val
        elif k in ("kind", "max_active", "max_step_s", "every_odometry"):
            top[k] = val
        else:
            raise ValueError(f"unknown setting {k!r} (NoiseModel fields, kind, max_active, max_step_s, every_odometry)")
    suffix = ",".join(f"{k}={val}" for k, val in kw.items())
    return dataclasses.replace(v, noise=noise, name=f"{v.name}[{suffix}]" if suffix else v.name, **top)


def window(rec: mrclam.RobotRecord, t_start: float, t_end: float) -> mrclam.RobotRecord:
    """The part of a robot's recording in [t_start, t_end): odometry re-integrated from t_start,
    so the known start pose is the groundtruth there (an independent SLAM problem)."""
    k = (rec.odom_t >= t_start) & (rec.odom_t < t_end)
    t, u = rec.odom_t[k], rec.odom_u[k]
    return mrclam.RobotRecord(name=rec.name, subject=rec.subject, odom_t=t, odom_u=u, odom_pose=mrclam.integrate(t, u),
                              scans=[s for s in rec.scans if t[0] <= s.t < t_end], gt_t=rec.gt_t, gt_pose=rec.gt_pose)


def run_variant(ds: mrclam.Dataset, v: Variant, windows_s: float = 0.0) -> dict:
    """{robot: {landmark_rmse_m, landmark_rmse_aligned_m, landmarks, rejected, accepted, nees, seconds}}."""
    noise = offline.NoiseModel(**v.noise)
    cfg = SEIFConfig(max_active=v.max_active)
    ids = set(ds.landmarks)
    out = {}
    for name, rec in sorted(ds.robots.items(), key=lambda kv: kv[1].subject):
        t0 = time.process_time()
        parts = [rec]
        if windows_s > 0:
            edges = np.arange(rec.t_start, rec.t_end, windows_s)
            parts = [window(rec, a, a + windows_s) for a in edges if rec.t_end - a >= 0.5 * windows_s]
        res = []
        for part in parts:
            run = offline.run_filter(part, v.kind, noise, "known", cfg, v.max_step_s, ids,
                                     every_odometry=v.every_odometry)
            res.append((ev.landmark_errors(run.landmarks, ds.landmarks), run.stats))
        raw = [e["landmark_rmse_m"] for e, _ in res]
        out[name] = {"landmark_rmse_m": float(np.mean(raw)),
                     "landmark_rmse_aligned_m": float(np.mean([e["landmark_rmse_aligned_m"] for e, _ in res])),
                     "landmarks": int(np.mean([e["landmarks"] for e, _ in res])),
                     "nees": float(np.mean([e["nees"] for e, _ in res])),
                     "rejected": int(sum(st["rejected"] for _, st in res)),
                     "accepted": int(sum(st["accepted"] for _, st in res)),
                     "windows": [float(x) for x in raw] if windows_s > 0 else None,
                     "cpu_s": time.process_time() - t0}
    return out


def markdown(rows: list[tuple[Variant, dict]], target: list[float] | None = None) -> str:
    names = sorted({n for _, r in rows for n in r}, key=lambda n: int(n[5:]) if n[5:].isdigit() else n)
    head = "| variant | " + " | ".join(names) + " | max | sum |"
    lines = [head, "|" + "---|" * (len(names) + 3)]
    if target:
        lines.append("| issue 11 plain EKF (target) | " + " | ".join(f"{t:.3f}" for t in target)
                     + f" | {max(target):.3f} | {sum(target):.3f} |")
    for v, r in rows:
        cells = [f"{r[n]['landmark_rmse_m']:.3f} ({r[n]['landmark_rmse_aligned_m']:.3f}) g{r[n]['rejected']}"
                 if n in r else "" for n in names]
        raw = [r[n]["landmark_rmse_m"] for n in names if n in r]
        lines.append(f"| {v.name} | " + " | ".join(cells) + f" | {max(raw):.3f} | {sum(raw):.3f} |")
    return "\n".join(lines)


TARGET = [0.245, 0.124, 0.495, 0.421, 0.363]   # issue 11: robot1..5, plain EKF, Dataset 1


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m fleet.filter_study", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dir", help="a MR.CLAM Dataset directory")
    ap.add_argument("--variants", default="plain-ekf,project-ekf,default-seif",
                    help=f"comma-separated names ({', '.join(VARIANTS)})")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="modify every variant")
    ap.add_argument("--grid", action="append", default=[], metavar="KEY=V1,V2", help="sweep (cross product)")
    ap.add_argument("--robots", default=None, help="robot numbers, e.g. 1,2 (default: all)")
    ap.add_argument("--duration", type=float, default=None, help="only the first S seconds")
    ap.add_argument("--windows", type=float, default=0.0, metavar="S",
                    help="split every recording into S-second windows, each an independent known-start run; "
                         "report the mean over the windows")
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    return ap


def _kv(items: list[str], multi: bool) -> list[tuple[str, list]]:
    out = []
    for it in items:
        if "=" not in it:
            raise ValueError(f"expected KEY=VALUE, got {it!r}")
        k, val = it.split("=", 1)
        k = k.strip()
        vals = [_parse_value(k, x.strip()) for x in (val.split(",") if multi else [val])]
        out.append((k, vals))
    return out


def load_dataset(path: str, robots, prog: str) -> mrclam.Dataset | None:
    """The recording, or None after printing why (the caller exits 2)."""
    try:
        return mrclam.load(path, robots)
    except mrclam.DatasetError as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return None


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        sets = {k: vals[0] for k, vals in _kv(args.set, multi=False)}
        grid = _kv(args.grid, multi=True)
        base = [VARIANTS[n.strip()] for n in args.variants.split(",") if n.strip()]
        robots = [int(s) for s in args.robots.split(",")] if args.robots else None
    except (ValueError, KeyError) as e:
        print(f"filter_study: bad argument: {e}", file=sys.stderr)
        return 2
    ds = load_dataset(args.dir, robots, "filter_study")
    if ds is None:
        return 2
    if args.duration:
        ds = mrclam.crop(ds, args.duration)
    variants = []
    for b in base:
        b = modify(b, **sets) if sets else b
        if grid:
            keys = [k for k, _ in grid]
            for combo in itertools.product(*[vals for _, vals in grid]):
                variants.append(modify(b, **dict(zip(keys, combo))))
        else:
            variants.append(b)
    rows = []
    for v in variants:
        r = run_variant(ds, v, args.windows)
        rows.append((v, r))
        if not args.json:
            raw = [x["landmark_rmse_m"] for x in r.values()]
            print(f"# {v.name}: " + " ".join(f"{x:.3f}" for x in raw), file=sys.stderr, flush=True)
    if args.json:
        print(json.dumps({"dataset": args.dir, "target_plain_ekf": TARGET,
                          "variants": [{"name": v.name, "kind": v.kind, "noise": v.noise, "max_active": v.max_active,
                                        "max_step_s": v.max_step_s, "every_odometry": v.every_odometry,
                                        "robots": r} for v, r in rows]}, default=float))
    else:
        full = robots is None and not args.duration and not args.windows
        print(markdown(rows, TARGET if full else None))
    return 0


if __name__ == "__main__":
    sys.exit(main())
