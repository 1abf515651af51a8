"""`fleet bench WHAT --json`: benchmarks. One JSON object on stdout; progress on stderr.

- ``seif``: per-step time of SEIF and EKF against map size (robot_agent.bench).
- ``consistency``: Monte-Carlo NEES, error and time of the filter variants (robot_agent.study).
- ``merge``: one pairwise merge of two SEIF posteriors against map size, half the landmarks
  in common: wire size, encode, decode, align and fuse times (merger.bench).
- ``sim``: simulator real-time factor and CPU per robot (sim_server.bench).
- ``ros2``: the ROS 2 bridge's conversion cost per sample (ros2_bridge.bench).
- ``merge-study``: one agent's merge cycle CPU, before and after consensus merging, and the NEES of
  merged maps over seeded runs (robot_agent.merge_study).
- ``fleet``: whole fleets as `fleet up` runs them, 5/10/20 robots (fleet.bench_fleet).
- ``swarm``: real agents on network-namespace hosts with Zenoh routers, partitions (fleet.bench_swarm_netns).
"""

from __future__ import annotations

import argparse
import json
import sys


def _progress(msg: str) -> None:
    print(f"[bench] {msg}", file=sys.stderr, flush=True)


def _print(result: dict, as_json: bool) -> None:
    if as_json:
        print(json.dumps(result, indent=None, sort_keys=False))
        return
    from rich.console import Console
    from rich.table import Table

    console = Console()
    for section, rows in result.items():
        if not isinstance(rows, dict) or not rows or not all(isinstance(v, dict) for v in rows.values()):
            console.print(f"[bold]{section}[/]: {rows}")
            continue
        cols = sorted({c for v in rows.values() for c in v})
        t = Table(title=section)
        t.add_column("")
        for c in cols:
            t.add_column(c, justify="right")
        for name, v in rows.items():
            t.add_row(name, *[f"{v[c]:.4g}" if isinstance(v.get(c), float) else str(v.get(c, "")) for c in cols])
        console.print(t)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="fleet bench", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("what", choices=["seif", "consistency", "merge", "merge-study", "sim", "ros2", "fleet", "swarm"])
    ap.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    ap.add_argument("--counts", default=None,
                    help="seif: landmark counts, default 10,100,1000,2000,10000 (the EKF runs up to --ekf-max); "
                         "merge: landmarks per robot, default 100,1000,10000")
    ap.add_argument("--repeats", type=int, default=3, help="merge: timed repeats per figure (median)")
    ap.add_argument("--ekf-max", type=int, default=2000, help="seif: largest map for the EKF")
    ap.add_argument("--max-active", type=int, default=None, help="SEIF active landmarks (default: the filter's)")
    ap.add_argument("--runs", type=int, default=20, help="consistency: Monte-Carlo runs")
    ap.add_argument("--steps", type=int, default=300, help="consistency: steps per run")
    args, rest = ap.parse_known_args(argv)
    if args.what == "seif":
        from robot_agent import bench as seif_bench
        from robot_agent.seif import SEIFConfig

        k = args.max_active or SEIFConfig().max_active
        counts = tuple(int(c) for c in (args.counts or "10,100,1000,2000,10000").split(","))
        result = seif_bench.run(counts=counts, ekf_max=args.ekf_max, max_active=k, progress=_progress)
    elif args.what == "merge":
        from merger import bench as merge_bench
        from robot_agent import bench as seif_bench
        from robot_agent.seif import SEIFConfig

        k = args.max_active or SEIFConfig().max_active
        cases = []
        for n in (int(c) for c in (args.counts or "100,1000,10000").split(",")):
            _progress(f"merge N={n}: building two SEIF posteriors")
            a, b, T = seif_bench.two_robot_posteriors(n, max_active=k)
            _progress(f"merge N={n}: timing")
            cases.append(merge_bench.time_case(a, b, T, repeats=args.repeats))
        result = {"cases": cases, "setup": {"max_active": k, "repeats": args.repeats,
                                            "world": "two robots on one corridor, half of each map in common"}}
    elif args.what == "consistency":
        from robot_agent import study
        from robot_agent.seif import SEIFConfig

        k = args.max_active or SEIFConfig().max_active
        _progress(f"{args.runs} runs x {args.steps} steps, {len(study.VARIANTS)} variants, max_active={k}")
        res = study.run_study(list(study.VARIANTS), runs=args.runs, steps=args.steps, max_active=k)
        result = {"variants": study.summarize(res), "setup": {"runs": args.runs, "steps": args.steps, "max_active": k,
                                                             "expected_robot_nees": 3, "expected_map_nees_per_dof": 1}}
    elif args.what == "swarm":
        from . import bench_swarm_netns as swarm_bench

        try:
            result = swarm_bench.run([*rest, *(["--json"] if args.json else [])])
        except RuntimeError as e:
            print(f"fleet bench swarm: {e}", file=sys.stderr)
            return 1
        rest = []
    elif args.what == "ros2":
        from ros2_bridge import bench as ros2_bench

        result = ros2_bench.run(rest)
        rest = []
    elif args.what == "merge-study":
        from robot_agent import merge_study

        _progress("merge cases (two posteriors, 10-200 landmarks)")
        cases = merge_study.bench_cases()
        cycle = []
        for n in (3, 5, 10, 20):
            _progress(f"one agent's merge cycle, {n} robots")
            cycle.append(merge_study.bench_merge(robots=n, cycles=6, progress=_progress))
        nees = {}
        for filt in ("ekf", "seif"):
            _progress(f"merged-map NEES, {filt}, {args.runs} runs")
            nees[filt] = merge_study.run_study(runs=args.runs, filt=filt)
            nees[filt + "_heading_error_0.2"] = merge_study.run_study(runs=args.runs, filt=filt,
                                                                      heading_error_rad={"r1": 0.2})
        result = {"cases": cases, "agent_cycle": cycle, "nees": nees}
    elif args.what == "fleet":
        from . import bench_fleet

        result = bench_fleet.run([*rest, *(["--json"] if args.json else [])])
        rest = []
    else:
        from sim_server import bench as sim_bench

        result = sim_bench.run(rest)
        rest = []
    if rest:
        print(f"fleet bench: unknown arguments {rest}", file=sys.stderr)
        return 2
    _print(result, args.json)
    return 0
