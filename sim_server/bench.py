"""`fleet bench sim --json`: real-time factor and CPU per robot, 1/5/10/20 robots.

Each case runs the real node loop (sim_server.node.SimNode) as fast as possible
(real-time factor 0) with cameras on, encoding every message and publishing it on
a real Zenoh session listening on a free loopback port (no subscriber attached, so
this measures the simulator's own cost, not a network's). Robots are spread on a
grid in a walled world with landmarks and drive circles of different radii.
CPU time is the process's (all threads, including Zenoh's).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

import msgspec

from fleetlib.bus import NetConfig, open_session
from fleetlib.config import FleetCfg

from .node import SimNode, auto_render_workers
from .sim import Simulator

DEFAULT_COUNTS = (1, 5, 10, 20)


def bench_fleet(n: int, *, width: int = 160, height: int = 120, camera_hz: float = 10.0, odom_hz: float = 50.0,
                physics_hz: float = 200.0, seed: int = 7) -> FleetCfg:
    """n robots on a grid (1 m spacing) in a 10 m x 10 m walled world with 8 landmarks."""
    half = 5.0
    walls = [
        {"from": [-half, -half], "to": [half, -half]}, {"from": [half, -half], "to": [half, half]},
        {"from": [half, half], "to": [-half, half]}, {"from": [-half, half], "to": [-half, -half]},
    ]
    colors = [[1, 0, 0], [0, 0, 1], [1, 1, 0], [0, 1, 0], [1, 0.5, 0], [0.5, 0, 0.5], [0, 0.6, 0.6], [0.6, 0.3, 0]]
    landmarks = [
        {"id": i + 1, "color": c, "position": [4.0 * math.cos(2 * math.pi * i / 8), 4.0 * math.sin(2 * math.pi * i / 8)]}
        for i, c in enumerate(colors)
    ]
    side = math.ceil(math.sqrt(n))
    robots = []
    for k in range(n):
        i, j = divmod(k, side)
        robots.append({"name": f"tb{k + 1}", "pose": [(i - (side - 1) / 2) * 1.2, (j - (side - 1) / 2) * 1.2, 0.3 * k]})
    return msgspec.convert(
        {
            "sim": {"seed": seed, "physics_hz": physics_hz, "real_time_factor": 0.0},
            "world": {"walls": walls, "landmarks": landmarks},
            "robots": robots,
            "sensors": {"camera": {"width": width, "height": height, "rate_hz": camera_hz},
                        "odometry": {"rate_hz": odom_hz}},
        },
        FleetCfg,
    )


def run_case(n: int, sim_seconds: float, *, publish: bool = True, render_workers: int | None = None, **fleet_kw) -> dict:
    cfg = bench_fleet(n, **fleet_kw)
    workers = auto_render_workers(n) if render_workers is None else render_workers
    sim = Simulator(cfg, render_workers=workers, pipelined=True)
    session = open_session(NetConfig(listen=("tcp/127.0.0.1:0",))) if publish else None
    try:
        node = SimNode(sim, session, real_time_factor=0.0) if publish else None
        frames = 0
        pool_cpu0 = sim.pool.cpu_s() if sim.pool else 0.0
        wall0, cpu0 = time.perf_counter(), time.process_time()
        while sim.t < sim_seconds - 1e-9:
            if sim.steps % 20 == 0:     # fresh commands at 10 Hz: circles of different radii
                for k, name in enumerate(sim.robots):
                    sim.command(name, 0.25, 0.3 + 0.1 * (k % 5))
            out = sim.step()
            if sim.t >= sim_seconds - 1e-9:
                late = sim.flush()
                out.frames.extend(late.frames)
            frames += len(out.frames)
            if node is not None:
                node.publish(out)
        wall, cpu_main = time.perf_counter() - wall0, time.process_time() - cpu0
        cpu_workers = (sim.pool.cpu_s() - pool_cpu0) if sim.pool else 0.0
        cpu = cpu_main + cpu_workers
        if node is not None:
            node.close()
    finally:
        if session is not None:
            session.close()
        sim.close()
    return {
        "robots": n,
        "render_workers": workers,
        "sim_s": round(sim.t, 3),
        "wall_s": round(wall, 3),
        "real_time_factor": round(sim.t / wall, 3),
        "cpu_s": round(cpu, 3),
        "cpu_s_main": round(cpu_main, 3),
        "cpu_s_render_workers": round(cpu_workers, 3),
        "cpu_s_per_robot_per_sim_s": round(cpu / (n * sim.t), 4),
        "camera_frames": frames,
        "ms_per_frame_all_in": round(1000.0 * wall / max(frames, 1), 3),
    }


def _loadavg() -> float | None:
    """The machine's 1-minute load average during the run (other work competes for the cores)."""
    try:
        return round(os.getloadavg()[0], 2)
    except OSError:
        return None


def run(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="fleet bench sim")
    ap.add_argument("--robots", default=",".join(map(str, DEFAULT_COUNTS)), help="comma-separated robot counts")
    ap.add_argument("--sim-seconds", type=float, default=5.0, help="simulated seconds per case (default 5)")
    ap.add_argument("--no-publish", action="store_true", help="core only: no encoding, no Zenoh")
    ap.add_argument("--physics-hz", type=float, default=200.0)
    ap.add_argument("--render-workers", type=int, default=None, help="camera render processes (default: auto)")
    ap.add_argument("--compare-single", action="store_true",
                    help="also run the largest case with cameras rendered in the main process")
    ap.add_argument("--json", action="store_true", help="accepted for `fleet bench sim --json`")
    args = ap.parse_args(argv)
    counts = [int(c) for c in args.robots.split(",") if c.strip()]
    cases = []
    for n in counts:
        cases.append(run_case(n, args.sim_seconds, publish=not args.no_publish, render_workers=args.render_workers,
                              physics_hz=args.physics_hz))
        c = cases[-1]
        print(f"[bench sim] {n} robots: rtf {c['real_time_factor']}, cpu/robot/sim-s {c['cpu_s_per_robot_per_sim_s']}",
              file=sys.stderr, flush=True)
    single = None
    if args.compare_single and counts:
        single = run_case(max(counts), args.sim_seconds, publish=not args.no_publish, render_workers=0,
                          physics_hz=args.physics_hz)
    biggest = max(cases, key=lambda c: c["robots"]) if cases else None
    return {
        "bench": "sim",
        "mode": "core only (no encoding, no Zenoh)" if args.no_publish else
                "real node loop: encode every message and publish on a real Zenoh session (loopback, no subscribers)",
        "camera": {"width": 160, "height": 120, "rate_hz": 10.0, "renderer": "pybullet ER_TINY_RENDERER"},
        "odometry_rate_hz": 50.0,
        "physics_hz": args.physics_hz,
        "real_time_factor_setting": 0.0,
        "cases": cases,
        "single_process_reference": single,
        "cpu_note": "cpu_s counts the main process (all threads) plus the render workers",
        "load_average_1min": _loadavg(),
        "target": {"robots": 20, "real_time_factor_min": 1.0},
        "target_met": bool(biggest and biggest["robots"] >= 20 and biggest["real_time_factor"] >= 1.0),
    }


if __name__ == "__main__":
    import json

    print(json.dumps(run()))
