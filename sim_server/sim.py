"""The simulator core: pybullet world stepping, drive, odometry and cameras (no Zenoh).

pybullet runs in DIRECT mode with its own client and a fixed time step of
1 / sim.physics_hz. Every random draw comes from one seeded numpy Generator tree
(``np.random.SeedSequence(sim.seed)``: one child stream per robot for odometry,
one per robot for depth noise), so a run with the same seed and the same commands
is identical. All times are simulated seconds; the safety timeout too, so a run
paused by lockstep never times out its robots.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from fleetlib.config import FleetCfg
from fleetlib.errors import SimError
from fleetlib.se2 import wrap_angle

from . import world as world_mod
from .camera import RgbdCamera, finish_depth
from .robot import KOBUKI, ROBOT_HEIGHT_M, DriveLimits, WheelOdometry, integrate, limit_twist, twist_between

_EPS_S = 1e-9
CONTACT_DEBOUNCE_S = 0.25      # a pair apart for less than this is still the same contact event
CONTACT_DISTANCE_M = 1e-3      # pybullet contact points closer than this count as touching


@dataclass
class OdomSample:
    name: str
    stamp: float
    pose: np.ndarray
    twist: tuple[float, float]
    seq: int


@dataclass
class TruthSample:
    name: str
    stamp: float
    pose: np.ndarray


@dataclass
class CameraFrame:
    name: str
    stamp: float
    rgb: bytes
    depth: np.ndarray
    frame: int
    odom_pose: np.ndarray


@dataclass
class StepOutput:
    odom: list[OdomSample] = field(default_factory=list)
    truth: list[TruthSample] = field(default_factory=list)
    frames: list[CameraFrame] = field(default_factory=list)


@dataclass
class RobotState:
    name: str
    body: int
    start: np.ndarray                       # T_world_odom: the start pose
    odometry: WheelOdometry
    depth_rng: np.random.Generator
    cmd: tuple[float, float] = (0.0, 0.0)
    cmd_stamp: float = -math.inf
    v: float = 0.0                          # the motors' current body twist
    w: float = 0.0
    last_odom_truth: np.ndarray | None = None
    last_odom_t: float = 0.0
    seq: int = 0
    frame: int = 0
    pose: tuple[float, float, float] = (0.0, 0.0, 0.0)   # true pose after the last step (cached)


class ContactCounter:
    """Contact events from pybullet's contact points, debounced (pure bookkeeping).

    A pair of bodies (two robots, or a robot and a piece of the world: a wall, an obstacle,
    a landmark's bar) that starts touching is one event; it stays the same event while the
    pair is apart for less than ``debounce_s`` (contacts chatter while a robot pushes along a
    wall). Counts are kept per kind (``robot_robot``, ``robot_world``) and per robot.
    """

    def __init__(self, robot_names: list[str], debounce_s: float = CONTACT_DEBOUNCE_S) -> None:
        self.debounce_s = float(debounce_s)
        self.counts = {"robot_robot": 0, "robot_world": 0}
        self.per_robot = {n: 0 for n in robot_names}
        self.events: list[tuple[float, str, str, str]] = []     # (stamp, kind, a, b), first 1000
        # per event, the state of each robot in it as the contact began: {name: [x, y, theta,
        # v, w]} (true pose, twist driven), what a user needs to see how it came about
        self.states: list[dict[str, list[float]]] = []
        self._last_seen: dict[tuple[str, str], float] = {}

    def update(self, t: float, pairs: set[tuple[str, str]], robots: set[str],
               state: Callable[[str], list[float]] | None = None) -> None:
        """``pairs``: the (a, b) name pairs touching at time ``t`` (a world body is named by its id);
        ``state(name)``: a robot's [x, y, theta, v, w] now, kept with each new event."""
        for a, b in pairs:
            key = (a, b) if a <= b else (b, a)
            if key not in self._last_seen:
                kind = "robot_robot" if (a in robots and b in robots) else "robot_world"
                self.counts[kind] += 1
                for n in key:
                    if n in self.per_robot:
                        self.per_robot[n] += 1
                if len(self.events) < 1000:
                    self.events.append((round(t, 4), kind, key[0], key[1]))
                    self.states.append({n: [round(float(q), 4) for q in state(n)] for n in key
                                        if n in robots} if state is not None else {})
            self._last_seen[key] = t
        for key, seen in list(self._last_seen.items()):
            if t - seen > self.debounce_s + _EPS_S:
                del self._last_seen[key]

    @property
    def touching(self) -> int:
        """Pairs in contact (or apart for less than the debounce time) right now."""
        return len(self._last_seen)


def _yaw_of(q) -> float:
    x, y, z, w = q
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


class Simulator:
    """One pybullet world with every robot of a fleet file."""

    def __init__(
        self, cfg: FleetCfg, *, cameras: bool = True, limits: DriveLimits = KOBUKI, render_workers: int = 0,
        pipelined: bool = False,
    ):
        """``render_workers`` > 0 renders the cameras in that many processes (RenderPool).

        ``pipelined`` (with workers): physics keeps stepping while the workers render a
        tick's frames; the frames (stamped and posed at their own instant, identical to
        the synchronous ones) come out of a later ``step``. Not for lockstep, where time
        must not pass a frame before it is published.
        """
        import pybullet as p

        self.p = p
        self.cfg = cfg
        self.limits = limits
        self.dt_s = 1.0 / cfg.sim.physics_hz
        self.client = p.connect(p.DIRECT)
        if self.client < 0:
            raise SimError("pybullet could not connect in DIRECT mode")
        try:
            p.resetSimulation(physicsClientId=self.client)
            p.setTimeStep(self.dt_s, physicsClientId=self.client)
            p.setGravity(0, 0, 0, physicsClientId=self.client)
            self.scene = world_mod.build_world(p, self.client, cfg)
        except Exception:
            p.disconnect(self.client)
            raise
        self.z0 = 0.5 * ROBOT_HEIGHT_M + world_mod.FLOAT_M
        self.marker_colors = world_mod.marker_colors(cfg)
        self.t = 0.0
        self.steps = 0
        seeds = np.random.SeedSequence(cfg.sim.seed).spawn(2 * max(len(cfg.robots), 1))
        self.robots: dict[str, RobotState] = {}
        for i, r in enumerate(cfg.robots):
            self.robots[r.name] = RobotState(
                name=r.name,
                body=self.scene.robots[r.name],
                start=np.array(r.pose, dtype=float),
                odometry=WheelOdometry(cfg.sensors.odometry.alphas, np.random.default_rng(seeds[2 * i])),
                depth_rng=np.random.default_rng(seeds[2 * i + 1]),
            )
        self._settle()                          # reads every pose into the cache
        self.contacts = ContactCounter(list(self.robots))
        self._body_robot = {st.body: st.name for st in self.robots.values()}
        for st in self.robots.values():
            st.last_odom_truth = self.truth(st.name)
        cam = cfg.sensors.camera
        self.cameras_on = bool(cameras and cam.enabled and cam.rate_hz > 0)
        self.camera = RgbdCamera(p, self.client, cam, world_mod.GROUND_RGBA) if self.cameras_on else None
        self.pool = None
        self.pipelined = bool(pipelined)
        self._inflight: list[tuple] = []
        if self.cameras_on and render_workers > 0 and self.robots:
            from .render_pool import RenderPool

            try:
                self.pool = RenderPool(cfg, render_workers)
            except Exception:
                p.disconnect(self.client)
                raise
        self.odom_period_s = 1.0 / cfg.sensors.odometry.rate_hz
        self.cam_period_s = 1.0 / cam.rate_hz if self.cameras_on else math.inf
        self.next_odom_t = self.odom_period_s
        self.next_cam_t = 0.0 if self.cameras_on else math.inf   # a first frame at t = 0

    # -- inputs ---------------------------------------------------------------------------
    def command(self, name: str, linear_mps: float, angular_rps: float) -> None:
        """A cmd_vel for robot ``name``, received now (simulated time)."""
        st = self.robots[name]
        st.cmd = (float(linear_mps), float(angular_rps))
        st.cmd_stamp = self.t

    # -- state ----------------------------------------------------------------------------
    def truth(self, name: str) -> np.ndarray:
        """The true pose (x, y, theta), world frame, at the current time."""
        return np.array(self.robots[name].pose)

    def next_frame_time(self) -> float:
        return self.next_cam_t

    # -- stepping -------------------------------------------------------------------------
    def _drive(self) -> None:
        p, c = self.p, self.client
        timeout = self.cfg.sim.cmd_timeout_s
        for st in self.robots.values():
            fresh = (self.t - st.cmd_stamp) <= timeout + _EPS_S
            v_cmd, w_cmd = st.cmd if fresh else (0.0, 0.0)
            st.v, st.w = limit_twist(v_cmd, w_cmd, st.v, st.w, self.dt_s, self.limits)
            # move along the heading at mid-step: each step is a chord of the arc
            yaw = st.pose[2] + 0.5 * st.w * self.dt_s
            p.resetBaseVelocity(
                st.body, [st.v * math.cos(yaw), st.v * math.sin(yaw), 0.0], [0.0, 0.0, st.w], physicsClientId=c
            )

    def _settle(self) -> None:
        """Read every pose; keep the bases planar (contacts may tilt or lift a body)."""
        p, c = self.p, self.client
        for st in self.robots.values():
            pos, q = p.getBasePositionAndOrientation(st.body, physicsClientId=c)
            yaw = _yaw_of(q)
            if abs(pos[2] - self.z0) > 1e-6 or abs(q[0]) > 1e-9 or abs(q[1]) > 1e-9:
                p.resetBasePositionAndOrientation(
                    st.body, [pos[0], pos[1], self.z0], (0.0, 0.0, math.sin(0.5 * yaw), math.cos(0.5 * yaw)),
                    physicsClientId=c,
                )
            st.pose = (pos[0], pos[1], yaw)

    def _count_contacts(self) -> None:
        """Robot-robot and robot-world contacts of the last physics step (ContactCounter)."""
        pairs = set()
        for cp in self.p.getContactPoints(physicsClientId=self.client):
            if cp[8] > CONTACT_DISTANCE_M:              # contactDistance: not touching yet
                continue
            a, b = self._body_robot.get(cp[1]), self._body_robot.get(cp[2])
            if a is None and b is None:
                continue
            pairs.add((a if a is not None else f"body{cp[1]}", b if b is not None else f"body{cp[2]}"))
        if pairs or self.contacts.touching:
            self.contacts.update(self.t, pairs, set(self.robots), self._contact_state)

    def _contact_state(self, name: str) -> list[float]:
        st = self.robots[name]
        return [*self.truth(name), st.v, st.w]

    def _odom_pose_now(self, st: RobotState, truth: np.ndarray) -> np.ndarray:
        """Odometry pose at this instant: last sample plus the (noise-free) motion since."""
        if self.t - st.last_odom_t < _EPS_S:
            return st.odometry.pose.copy()
        v, w = twist_between(st.last_odom_truth, truth, self.t - st.last_odom_t)
        return integrate(st.odometry.pose, v, w, self.t - st.last_odom_t)

    def step(self) -> StepOutput:
        """Advance one physics step; return the sensor samples due at the new time."""
        out = StepOutput()
        if self.steps == 0 and self.t == 0.0 and self.next_cam_t == 0.0:
            self._render_all(out)
        self._drive()
        self.p.stepSimulation(physicsClientId=self.client)
        self._settle()
        self.steps += 1
        self.t = self.steps * self.dt_s
        self._count_contacts()
        if self.t >= self.next_odom_t - _EPS_S:
            self.next_odom_t += self.odom_period_s
            for st in self.robots.values():
                truth = self.truth(st.name)
                dt = self.t - st.last_odom_t
                v, w = twist_between(st.last_odom_truth, truth, dt)
                pose, twist = st.odometry.step(v, w, dt)
                st.last_odom_truth, st.last_odom_t = truth, self.t
                st.seq += 1
                out.odom.append(OdomSample(st.name, self.t, pose.copy(), twist, st.seq))
                out.truth.append(TruthSample(st.name, self.t, truth))
        if self._inflight and self.pool.ready():
            self._collect(out)
        if self.t >= self.next_cam_t - _EPS_S:
            self._render_all(out)
        return out

    def _render_all(self, out: StepOutput) -> None:
        self.next_cam_t += self.cam_period_s
        truths = {name: self.truth(name) for name in self.robots}
        names = list(self.robots)
        odom_poses = {n: self._odom_pose_now(self.robots[n], truths[n]) for n in names}
        meta = (self.t, names, odom_poses)
        if self.pool is not None:
            if self._inflight:                      # the previous tick first, in order
                self._collect(out)
            self.pool.submit({n: (float(t[0]), float(t[1]), float(t[2])) for n, t in truths.items()}, names)
            self._inflight.append(meta)
            if not self.pipelined:
                self._collect(out)
        else:
            self._finish(out, meta, [self.camera.render_clean(*truths[n]) for n in names])

    def _collect(self, out: StepOutput) -> None:
        meta = self._inflight.pop(0)
        self._finish(out, meta, self.pool.collect())

    def _finish(self, out: StepOutput, meta, clean) -> None:
        stamp, names, odom_poses = meta
        for name, (rgb, z) in zip(names, clean):
            st = self.robots[name]
            depth = finish_depth(z, self.cfg.sensors.camera, st.depth_rng)
            st.frame += 1
            out.frames.append(CameraFrame(name, stamp, rgb, depth, st.frame, odom_poses[name]))

    def flush(self) -> StepOutput:
        """Frames still being rendered (pipelined mode), now."""
        out = StepOutput()
        while self._inflight:
            self._collect(out)
        return out

    def close(self) -> None:
        if self.pool is not None:
            self.pool.close()
            self.pool = None
        if self.client >= 0:
            try:
                self.p.disconnect(physicsClientId=self.client)
            except self.p.error:
                pass
            self.client = -1


def odom_frame_truth(start: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """The true pose expressed in the odometry frame (T_start^-1 * T_world_robot)."""
    dx, dy = truth[0] - start[0], truth[1] - start[1]
    c, s = math.cos(start[2]), math.sin(start[2])
    return np.array([c * dx + s * dy, -s * dx + c * dy, wrap_angle(truth[2] - start[2])])
