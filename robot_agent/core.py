"""The robot agent's pure core: odometry deltas and detections in, SEIF steps, maps out.

No Zenoh, no clocks, no files: ``robot_agent.node`` is the shell around it.

- A filter step runs at every detections message (one per camera frame, possibly empty),
  with the control recovered from the odometry increment since the previous step
  (``odom_to_control``: the exact inverse of the velocity model for an arc), so motion and
  measurements are aligned at the image instant. Between detections, odometry alone
  advances the estimate (motion-only steps) so that driving stays responsive.
- Frames: known initial pose -> the world frame, starting at the fleet file's pose;
  unknown -> the robot's own start frame ``<name>/start`` (origin at the start, X along the
  initial heading: seed section 3.6.4).
- Gross outliers are gated with a Mahalanobis test on the innovation, using the robot and
  landmark marginal covariances cached at the map publishing rate (cross-covariances
  ignored, which makes the gate lenient rather than strict).
- Robot-to-robot detections are kept as sightings (with the own pose estimate at that
  instant) for the merger.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from fleetlib import msgs
from fleetlib.se2 import inverse, compose

from . import gating, models
from .anchoring import HeadingAnchor
from .seif import SEIF, SEIFConfig

GATE_CHI2 = gating.CHI2_2_999  # chi-square 2 dof, 99.9 %
RESTART_JUMP_S = 2.0           # time going back further than this means a simulator restart
MARGINAL_EVERY = 10            # filter steps between refreshes of the cached marginals
IDLE_STEP_S = 0.15             # without measurements, odometry alone steps the filter after this long


def odom_to_control(p0, p1, dt: float) -> tuple[float, float]:
    """(v, w) of the arc that takes odometry pose p0 to p1 in dt (velocity model inverse).

    The increment in p0's frame is a chord of length d at angle dtheta/2 for an arc;
    v = d/dt * (dtheta/2) / sin(dtheta/2), w = dtheta/dt; backwards motion gives v < 0.
    """
    if dt <= 0:
        return 0.0, 0.0
    rel = compose(inverse(p0), p1)
    dth = float(rel[2])
    d = math.hypot(rel[0], rel[1])
    half = 0.5 * dth
    S = 1.0 - half * half / 6.0 if abs(half) < 1e-4 else math.sin(half) / half
    v = d / dt / S
    # direction: forward if the chord points ahead of the mid-heading
    if rel[0] * math.cos(half) + rel[1] * math.sin(half) < 0:
        v = -v
    return v, dth / dt


def seif_config(cfg, **overrides) -> SEIFConfig:
    """The SEIF configuration an agent uses for a fleet file (``fleetlib.config.FleetCfg``).

    ``slam.motion_noise = "odometry"`` takes the motion noise from the robot's own wheel
    odometry model (``sensors.odometry`` alphas and rate) plus the speed-independent
    ``slam.motion_density`` (random-walk densities; per odometry sample that is a standard
    deviation of density * sqrt(rate), models.motion_noise); "velocity" uses ``slam.motion_alphas``.
    """
    slam, odo = cfg.slam, cfg.sensors.odometry
    kw = dict(max_active=slam.max_active, recovery=slam.recovery)
    if slam.motion_noise == "odometry":
        kw.update(motion_noise="odometry", motion_alphas=tuple(odo.alphas), odom_rate_hz=odo.rate_hz)
        density = tuple(float(d) for d in getattr(slam, "motion_density", (0.0, 0.0, 0.0)))
        if any(d > 0.0 for d in density):
            k = math.sqrt(float(odo.rate_hz))
            kw.update(motion_floor=tuple(d * k for d in density))
    else:
        kw.update(motion_alphas=tuple(slam.motion_alphas))
    kw.update(overrides)
    return SEIFConfig(**kw)


def uses_motion_only_steps(cfg) -> bool:
    """With a camera every frame is a filter step; without one (a dataset replay) odometry
    alone also advances the estimate between detections."""
    return not cfg.sensors.camera.enabled


def run_recorded(core: "AgentCore", odom: list[msgs.Odom], dets: list[msgs.Detections], motion_only_steps: bool) -> int:
    """Feed recorded odometry and detections to ``core`` on the agent's own schedule (as
    ``robot_agent.node`` and ``fleet replay`` step it): in stamp order, one filter step per
    detections message, and, with ``motion_only_steps``, one on odometry alone once
    ``IDLE_STEP_S`` passed without a step. Returns the number of detections steps."""
    events = sorted([(o.stamp, 0, o) for o in odom] + [(d.stamp, 1, d) for d in dets], key=lambda e: (e[0], e[1]))
    last_step = -math.inf
    n = 0
    for stamp, kind, m in events:
        if kind == 1:
            core.on_detections(m.stamp, m.odom_pose, m.detections)
            last_step = stamp
            n += 1
        elif motion_only_steps and stamp - last_step >= IDLE_STEP_S - 1e-9:
            core.motion_only(m.stamp, m.pose)
            last_step = stamp
    return n


@dataclass
class Sighting:
    """This robot saw another robot's marker."""

    stamp: float
    robot: str
    range_m: float
    bearing_rad: float
    own_pose: np.ndarray
    own_cov: np.ndarray


@dataclass
class CoreStats:
    steps: int = 0
    detections: int = 0
    gated: int = 0
    relocalised: int = 0
    odom_resets: int = 0
    out_of_order: int = 0
    update_s: dict = field(default_factory=dict)  # landmark id -> [total seconds, count]
    step_s: deque = field(default_factory=lambda: deque(maxlen=500))


def relocalisation_R(sigma_xy_m: float, sigma_theta_rad: float) -> np.ndarray:
    """The pose covariance added when the gate has locked the robot out of its own map."""
    return np.diag([sigma_xy_m ** 2, sigma_xy_m ** 2, sigma_theta_rad ** 2])


class AgentCore:
    def __init__(self, name: str, frame: str, pose0, Q: np.ndarray, config: SEIFConfig,
                 gate_chi2: float = GATE_CHI2, relocalise_after: int = 0,
                 relocalise_sigma: tuple[float, float] = (0.3, 0.02),
                 odometry_scale: tuple[float, float] = (1.0, 1.0)) -> None:
        """``relocalise_after``: after this many consecutive steps in which every measurement
        of a known landmark failed the gate (0: never), the robot's pose is assumed lost (a
        push the odometry did not see: robots in a crowd shove each other sideways) and its
        covariance is inflated by ``relocalise_R(*relocalise_sigma)`` before the step's
        measurements are gated again, so that the map re-localises the robot instead of the
        gate locking it out while new landmarks are mapped at the wrong offset.
        ``odometry_scale`` (forward, turn): the odometry's calibration, the true motion over
        what the odometry reports; each step's control (v, w) is multiplied by it."""
        self.name = name
        self.frame = frame
        self.pose0 = np.asarray(pose0, dtype=float)
        self.seif = SEIF(pose0=self.pose0, pose_cov0=np.diag([1e-6, 1e-6, 1e-6]), Q=Q, config=config)
        self.gate_chi2 = gate_chi2
        self.relocalise_after = int(relocalise_after)
        self.relocalise_sigma = tuple(float(x) for x in relocalise_sigma)
        self.odometry_scale = tuple(float(x) for x in odometry_scale)
        if len(self.odometry_scale) != 2 or not all(math.isfinite(x) and x > 0.0 for x in self.odometry_scale):
            raise ValueError(f"odometry_scale must be two positive numbers, got {odometry_scale!r}")
        self._lockout = 0
        self.last_odom: np.ndarray | None = None   # odometry pose at the last filter step
        self.last_stamp: float | None = None
        self.stats = CoreStats()
        self.sightings: deque[Sighting] = deque(maxlen=200)
        self.version = 0                            # bumps when the correspondence list changes
        self._marg_pose: np.ndarray | None = None
        self._marg_lm: dict[int, np.ndarray] = {}
        self.pose_cov = np.diag([1e-6, 1e-6, 1e-6])
        self.anchor = HeadingAnchor(1e-6)           # how well the start pose pins the map's heading

    # ------------------------------------------------------------------ inputs
    def _control(self, stamp: float, odom_pose) -> tuple[float, float, float] | None:
        odom_pose = np.asarray(odom_pose, dtype=float)
        if self.last_odom is None or self.last_stamp is None:
            self.last_odom, self.last_stamp = odom_pose, stamp
            return None
        dt = stamp - self.last_stamp
        if dt < -RESTART_JUMP_S:
            # simulated time jumped back: the simulator (and its odometry) restarted. Re-anchor
            # the odometry; the map is kept, the robot's motion across the restart is lost.
            self.stats.odom_resets += 1
            self.last_odom, self.last_stamp = odom_pose, stamp
            return None
        if dt < 0:
            # out of order by a little (clock jitter, a detection that arrived after newer
            # odometry): no motion for this step, and the anchor stays at the newer pose
            self.stats.out_of_order += 1
            return 0.0, 0.0, 0.0
        v, w = odom_to_control(self.last_odom, odom_pose, dt)
        self.last_odom, self.last_stamp = odom_pose, stamp
        return v * self.odometry_scale[0], w * self.odometry_scale[1], dt

    def reset_odometry(self) -> None:
        """The odometry source restarted (a new simulator): the next step re-anchors, the map stays."""
        self.stats.odom_resets += 1
        self.last_odom, self.last_stamp = None, None

    def motion_only(self, stamp: float, odom_pose) -> None:
        c = self._control(stamp, odom_pose)
        if c is not None and c[2] > 0:
            self.seif.step((c[0], c[1]), c[2], [])
            self._motion_anchor(c[2])
            self.stats.steps += 1

    def _motion_anchor(self, dt: float) -> None:
        if dt > 0 and self.seif.last_R is not None:
            self.anchor.motion(float(self.seif.last_R[2, 2]))

    def on_detections(self, stamp: float, odom_pose, detections: list[msgs.Detection]) -> list[int]:
        """One filter step at the detections' instant. Returns the landmark ids used."""
        c = self._control(stamp, odom_pose)
        u, dt = ((c[0], c[1]), c[2]) if c is not None else ((0.0, 0.0), 0.0)
        z: list[tuple[int, float, float]] = []
        gated: list[tuple[int, float, float]] = []
        seen_robots = []
        known_ok = 0
        predicted = self._predicted(u, dt)
        for d in detections:
            if d.robot is not None:
                seen_robots.append(d)
                continue
            if d.id is None or d.range <= 0:
                continue
            if any(j == d.id for j, _, _ in z) or any(j == d.id for j, _, _ in gated):
                continue
            if self.seif.has(d.id):
                if not self._gate(d.id, d.range, d.bearing, predicted):
                    gated.append((int(d.id), float(d.range), float(d.bearing)))
                    continue
                known_ok += 1
            z.append((int(d.id), float(d.range), float(d.bearing)))
        if known_ok:
            self._lockout = 0
        elif gated:
            self._lockout += 1
        ids_before = set(self.seif.ids)
        t0 = time.perf_counter()
        if gated and self.relocalise_after > 0 and self._lockout >= self.relocalise_after:
            # locked out of the own map: move, inflate the pose covariance, gate again
            self.seif.step(u, dt, [])
            self._motion_anchor(dt)
            self.seif.R_fixed = relocalisation_R(*self.relocalise_sigma)
            try:
                self.seif.step((0.0, 0.0), 1.0, [])
                self._motion_anchor(1.0)
            finally:
                self.seif.R_fixed = None
            self.refresh_marginals()
            self.stats.relocalised += 1
            self._lockout = 0
            u, dt = (0.0, 0.0), 0.0
            predicted = self.seif.pose
            for j, r, b in gated:
                if self._gate(j, r, b, predicted):
                    z.append((j, r, b))
            gated = [g for g in gated if g not in z]
        self.stats.gated += len(gated)
        self.seif.step(u, dt, z)
        self._motion_anchor(dt)
        self.anchor.measured([j for j, _, _ in z if j in ids_before], [j for j, _, _ in z if j not in ids_before])
        elapsed = time.perf_counter() - t0
        self.stats.steps += 1
        self.stats.detections += len(z)
        self.stats.step_s.append(elapsed)
        for j, _, _ in z:
            tot = self.stats.update_s.setdefault(j, [0.0, 0])
            tot[0] += elapsed / max(1, len(z))
            tot[1] += 1
        if set(self.seif.ids) != ids_before:
            self.version += 1
        if self.stats.steps % MARGINAL_EVERY == 0 or set(self.seif.ids) != ids_before:
            self.refresh_marginals()
        for d in seen_robots:
            self.sightings.append(Sighting(stamp, d.robot, float(d.range), float(d.bearing), self.seif.pose, self.pose_cov.copy()))
        return [j for j, _, _ in z]

    def _predicted(self, u, dt: float) -> np.ndarray:
        """The pose the motion (u, dt) predicts from the current estimate (the gate's, once a step)."""
        pose = self.seif.pose
        if dt > 0:
            delta, _, _ = models.motion(pose, u, dt)
            pose = pose + delta
        return pose

    def _gate(self, j: int, r: float, b: float, pose: np.ndarray) -> bool:
        """Mahalanobis gate (robot_agent.gating) at the motion-predicted ``pose``, with the
        marginals cached every ``marginal_every`` steps (deterministic in steps, not time)."""
        Sm = self._marg_lm.get(j)
        if Sm is None or self._marg_pose is None:
            return True
        accept, _ = gating.mahalanobis_gate_scalar(pose, self._marg_pose, self.seif.landmark_mean(j), Sm, (r, b),
                                                   self.seif.Q, self.gate_chi2)
        return accept

    # ----------------------------------------------------------------- outputs
    def refresh_marginals(self) -> None:
        """Marginal covariances (sparse solves; called at the map rate, not per step)."""
        if self.seif.n_landmarks == 0:
            self._marg_pose = None
            return
        Sxx, Sm = self.seif.marginals()
        self._marg_pose, self._marg_lm = Sxx, Sm
        self.pose_cov = Sxx

    def map_msg(self, stamp: float) -> msgs.Map:
        """The map with the marginals of the last refresh (every MARGINAL_EVERY steps)."""
        if set(self._marg_lm) != set(self.seif.ids):
            self.refresh_marginals()
        lms = [msgs.LandmarkEstimate(id=j, mean=self.seif.landmark_mean(j).tolist(), cov=self._marg_lm[j].tolist())
               for j in self.seif.ids]
        return msgs.Map(stamp=stamp, frame=self.frame, pose=self.seif.pose.tolist(),
                        pose_cov=self.pose_cov.tolist(), landmarks=lms)

    def pose_msg(self, stamp: float) -> msgs.PoseEstimate:
        return msgs.PoseEstimate(stamp=stamp, frame=self.frame, pose=self.seif.pose.tolist(),
                                 pose_cov=self.pose_cov.tolist(),
                                 odom_pose=None if self.last_odom is None else self.last_odom.tolist())

    def map_from_odom(self) -> list[float] | None:
        """T_map_odom at the last filter step: the SLAM pose composed with the odometry pose's
        inverse (where the odometry frame sits in the map), None before the first step."""
        if self.last_odom is None:
            return None
        return [float(v) for v in compose(self.seif.pose, inverse(self.last_odom))]

    def posterior_anchor(self) -> tuple[float, float, float] | None:
        """(start x, start y, anchoring heading variance) of the map, world frame only (None
        otherwise, or before any landmark is anchored): merger.consensus widens the map's prior."""
        if self.frame != "world":
            return None
        v = self.anchor.map_var(self.seif.ids)
        return None if v is None else (float(self.pose0[0]), float(self.pose0[1]), v)

    def landmarks_msg(self, stamp: float) -> msgs.Landmarks:
        return msgs.Landmarks(stamp=stamp, ids=self.seif.ids, version=self.version, frame=self.frame)

    def update_ms_per_measurement(self) -> dict[str, float]:
        return {str(j): 1e3 * tot / max(1, n) for j, (tot, n) in sorted(self.stats.update_s.items())}

    # ------------------------------------------------------------- checkpoint
    def state_dict(self) -> dict[str, np.ndarray]:
        d = {f"seif.{k}": v for k, v in self.seif.state_dict().items()}
        d["core.last_odom"] = np.zeros(0) if self.last_odom is None else self.last_odom
        d["core.last_stamp"] = np.array([np.nan if self.last_stamp is None else self.last_stamp])
        d["core.version"] = np.array([self.version], dtype=np.int64)
        d["core.frame"] = np.frombuffer(self.frame.encode(), dtype=np.uint8)
        d.update({f"core.{k}": v for k, v in self.anchor.state().items()})
        return d

    def load_state_dict(self, d: dict[str, np.ndarray]) -> None:
        frame = bytes(np.asarray(d["core.frame"], dtype=np.uint8)).decode()
        if frame != self.frame:
            raise ValueError(f"checkpoint is in frame {frame!r}, this agent maps in {self.frame!r}")
        self.seif = SEIF.from_state_dict({k[5:]: v for k, v in d.items() if k.startswith("seif.")})
        lo = np.asarray(d["core.last_odom"], dtype=float)
        self.last_odom = lo.copy() if lo.size == 3 else None
        ls = float(np.asarray(d["core.last_stamp"])[0])
        self.last_stamp = None if math.isnan(ls) else ls
        self.version = int(np.asarray(d["core.version"])[0]) + 1
        if "core.anchor.var" in d:
            self.anchor = HeadingAnchor.from_state({k[5:]: v for k, v in d.items() if k.startswith("core.anchor.")})
        else:   # a checkpoint from before the anchor: no bound known, the filter's own claim stands
            self.anchor = HeadingAnchor(1e-6)
