"""`fleet sim FLEET --kinematic [--robots a,b]`: a lightweight source of odometry and
detections, for swarms of agents without cameras (no pybullet, no rendering).

Each robot wanders in the world's bounds (forward at ``SPEED_MPS`` or its max speed, a
smoothed random turn rate, turning back from the bounds); its odometry is the simulator's
wheel-odometry model (sim_server.robot.WheelOdometry, the fleet file's alphas); its
detections are every landmark inside the camera's field of view and depth range (no
occlusion), as range and bearing with Gaussian noise of the fleet's ``slam.range_sigma_m``
and ``slam.bearing_sigma_rad``. No robot sightings. Everything is seeded (``sim.seed`` and
the robot's index in the fleet file), so each robot's motion does not depend on which
process simulates it.

Publishes ``robot/<name>/odom`` (``sensors.odometry.rate_hz``), ``robot/<name>/detections``
(``sensors.camera.rate_hz``, with the odometry pose of the instant), ``sim/truth/<name>``
and ``sim/clock``. Simulated time is wall time since ``--t0`` (a Unix time; default: the
start), so several sources on several hosts share one clock. Runs in real time for
``--duration`` simulated seconds (0: until SIGINT / SIGTERM, exit 130 / 143).
"""

from __future__ import annotations

import argparse
import logging
import math
import signal
import sys
import time

import numpy as np

from fleetlib import keys, msgs
from fleetlib.bus import NetConfig, net_from_args, open_session
from fleetlib.cliargs import parse_args
from fleetlib.config import FleetCfg, load, robot_index, world_bounds
from fleetlib.se2 import wrap_angle

from .robot import WheelOdometry, integrate

log = logging.getLogger("sim_server.kinematic")

SPEED_MPS = 0.2
TURN_SIGMA_RPS = 0.6
WALL_MARGIN_M = 0.6


class KinematicRobot:
    """One robot: true pose, noisy odometry, noisy landmark detections (pure, seeded)."""

    def __init__(self, cfg: FleetCfg, name: str) -> None:
        i = robot_index(cfg, name)
        rc = cfg.robots[i]
        self.name = name
        self.pose = np.asarray(rc.pose, dtype=float)
        self.v = min(SPEED_MPS, rc.max_speed_mps)
        self.w = 0.0
        self.max_w = rc.max_turn_rps
        seeds = np.random.SeedSequence([cfg.sim.seed, i, 77]).spawn(3)
        self.rng_motion = np.random.default_rng(seeds[0])
        self.rng_det = np.random.default_rng(seeds[1])
        self.odometry = WheelOdometry(cfg.sensors.odometry.alphas, np.random.default_rng(seeds[2]))
        (self.x0, self.y0), (self.x1, self.y1) = world_bounds(cfg)
        cam = cfg.sensors.camera
        self.half_fov = math.radians(cam.hfov_deg) / 2
        self.zmin, self.zmax = cam.depth_min_m, cam.depth_max_m
        self.sr, self.sb = cfg.slam.range_sigma_m, cfg.slam.bearing_sigma_rad
        self.lm_ids = np.array([lm.id for lm in cfg.world.landmarks], dtype=np.int64)
        self.lm_xy = np.array([lm.position[:2] for lm in cfg.world.landmarks], dtype=float).reshape(-1, 2)

    def _near_bounds(self) -> bool:
        x, y, th = self.pose
        ax, ay = x + 0.8 * math.cos(th), y + 0.8 * math.sin(th)
        m = WALL_MARGIN_M
        return not (self.x0 + m < ax < self.x1 - m and self.y0 + m < ay < self.y1 - m)

    def step(self, dt: float) -> tuple[np.ndarray, tuple[float, float]]:
        """Move for ``dt`` seconds; return the odometry pose and measured twist."""
        if self._near_bounds():
            v, self.w = 0.0, self.max_w * 0.5           # turn in place until the way is clear
        else:
            v = self.v
            self.w += -self.w * min(dt, 1.0) + TURN_SIGMA_RPS * math.sqrt(dt) * float(self.rng_motion.standard_normal())
            self.w = max(-self.max_w, min(self.max_w, self.w))
        self.pose = integrate(self.pose, v, self.w, dt)
        return self.odometry.step(v, self.w, dt)

    def detections(self) -> list[msgs.Detection]:
        x, y, th = self.pose
        d = self.lm_xy - (x, y)
        r = np.hypot(d[:, 0], d[:, 1])
        b = wrap_angle(np.arctan2(d[:, 1], d[:, 0]) - th)
        z = r * np.cos(b)
        ok = (np.abs(b) <= self.half_fov) & (z >= self.zmin) & (z <= self.zmax)
        out = []
        for j in np.nonzero(ok)[0]:
            rr = float(r[j] + self.sr * self.rng_det.standard_normal())
            bb = float(wrap_angle(b[j] + self.sb * self.rng_det.standard_normal()))
            out.append(msgs.Detection(range=max(rr, 0.0), bearing=bb, id=int(self.lm_ids[j])))
        return out


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="fleet sim --kinematic", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("fleet", nargs="?", default="fleet.toml")
    ap.add_argument("--kinematic", action="store_true", help="(this source)")
    ap.add_argument("--robots", default=None, help="comma-separated robots to simulate (default: all)")
    ap.add_argument("--listen", action="append", metavar="ENDPOINT")
    ap.add_argument("--connect", action="append", metavar="ENDPOINT")
    ap.add_argument("--duration", type=float, default=None, metavar="S", help="simulated seconds (default sim.duration_s; 0 = forever)")
    ap.add_argument("--t0", type=float, default=None, metavar="UNIX_S", help="the Unix time of simulated time 0")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = parse_args(_parser(), argv)
    if isinstance(args, int):
        return args
    cfg = load(args.fleet)
    names = [s.strip() for s in args.robots.split(",")] if args.robots else [r.name for r in cfg.robots]
    robots = [KinematicRobot(cfg, n) for n in names]     # ConfigError for an unknown name: exit 2
    duration = cfg.sim.duration_s if args.duration is None else args.duration
    t0 = time.time() if args.t0 is None else float(args.t0)
    odom_dt = 1.0 / cfg.sensors.odometry.rate_hz
    det_dt = 1.0 / cfg.sensors.camera.rate_hz
    got: list[int] = []

    def on_signal(signum, _frame) -> None:
        got.append(signum)

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    n = cfg.network
    net = NetConfig(mode=n.mode, listen=tuple(n.listen), connect=tuple(n.connect), multicast=n.multicast)
    session = open_session(net_from_args(net, args.listen, args.connect))
    try:
        pub = {r.name: (session.declare_publisher(keys.odom(r.name)), session.declare_publisher(keys.detections(r.name)),
                        session.declare_publisher(keys.truth(r.name))) for r in robots}
        clock = session.declare_publisher(keys.SIM_CLOCK)
        log.info("kinematic source: %d robots (%s), odometry %.0f Hz, detections %.0f Hz, t0 %.3f",
                 len(robots), ",".join(names), 1 / odom_dt, 1 / det_dt, t0)
        t = max(0.0, time.time() - t0)
        k_odom = int(t / odom_dt)
        next_det = (int(t / det_dt) + 1) * det_dt
        seq = 0
        while not got and (duration <= 0 or t < duration):
            k_odom += 1
            t_next = k_odom * odom_dt
            wait = t0 + t_next - time.time()
            if wait > 0:
                time.sleep(wait)
            dt = t_next - t if t > 0 else odom_dt
            t = t_next
            seq += 1
            det_now = t >= next_det - 1e-9
            if det_now:
                next_det += det_dt
            for r in robots:
                pose, twist = r.step(dt)
                po, pd, pt = pub[r.name]
                # an instant's detections before its odometry: the detections carry the odometry
                # pose and make the filter step; odometry first would make an agent that has not
                # stepped for IDLE_STEP_S (robot_agent.core) step on odometry alone and then again
                # on the detections, at the same instant: twice the filter's work for nothing
                if det_now:
                    pd.put(msgs.encode(msgs.Detections(stamp=t, detections=r.detections(),
                                                       odom_pose=[float(v) for v in pose])))
                po.put(msgs.encode(msgs.Odom(stamp=t, pose=[float(v) for v in pose],
                                             twist=[float(twist[0]), float(twist[1])], seq=seq)))
                pt.put(msgs.encode(msgs.Truth(stamp=t, pose=[float(v) for v in r.pose])))
            clock.put(msgs.encode(msgs.Clock(stamp=t, real_time_factor=1.0, step=seq)))
    finally:
        session.close()
        for s, h in old.items():
            signal.signal(s, h)
    return 128 + got[0] if got else 0


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO)
    sys.exit(main())
