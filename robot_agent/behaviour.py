"""Driving behaviours (pure): they map the robot's OWN estimate to a velocity command.

- ``waypoints``: world-frame waypoints converted once into the map frame with the start
  pose from the fleet file (the only use of the start pose); turn in place towards the
  next waypoint, then drive straight to it with heading correction; stop at the last one
  (or loop). This is the motion that ``fleet.visibility.planned_poses`` assumes.
- ``spin``: turn in place. ``wander``: drive forward, turn away from obstacles seen in the
  depth image. ``teleop``: publish nothing.
- Safety, for every behaviour that drives: stop forward motion when the depth image
  shows something closer than ``stop_distance_m`` in the central band, or another robot
  is sighted closer than ``robot_clearance_m`` ahead.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fleetlib.se2 import inverse, transform_points, wrap_angle


@dataclass
class DriveLimits:
    max_speed_mps: float = 0.3
    max_turn_rps: float = 1.5
    stop_distance_m: float = 0.35
    robot_clearance_m: float = 0.75
    reach_m: float = 0.08
    turn_in_place_rad: float = 0.12
    # turning in place at a moderate rate: wheel-odometry heading noise grows with the turn
    # rate (sigma_w proportional to |w| per sample), so a slower turn drifts less per radian
    turn_in_place_rps: float = 0.8


def depth_clearance(depth: np.ndarray, band: float = 0.4) -> tuple[float, float, float]:
    """Nearest valid depth (m) in the left, centre and right thirds of the image's middle rows."""
    h, w = depth.shape
    rows = depth[int(h * 0.35): int(h * 0.75)]
    out = []
    for a, b in ((0, w // 3), (w // 3, 2 * w // 3), (2 * w // 3, w)):
        part = rows[:, a:b]
        valid = part[part > 0]
        out.append(float(valid.min()) if valid.size else math.inf)
    return out[0], out[1], out[2]


class Behaviour:
    drives = True

    def __init__(self, limits: DriveLimits) -> None:
        self.limits = limits
        self.done = False

    def command(self, pose: np.ndarray, clearance=(math.inf, math.inf, math.inf),
                robot_ahead_m: float = math.inf) -> tuple[float, float] | None:
        raise NotImplementedError

    def _safe(self, v: float, w: float, clearance, robot_ahead_m: float) -> tuple[float, float]:
        lim = self.limits
        if v > 0 and (clearance[1] < lim.stop_distance_m or robot_ahead_m < lim.robot_clearance_m):
            v = 0.0
        return float(np.clip(v, -lim.max_speed_mps, lim.max_speed_mps)), float(np.clip(w, -lim.max_turn_rps, lim.max_turn_rps))


class Teleop(Behaviour):
    drives = False

    def command(self, pose, clearance=(math.inf,) * 3, robot_ahead_m=math.inf):
        return None


class Spin(Behaviour):
    def command(self, pose, clearance=(math.inf,) * 3, robot_ahead_m=math.inf):
        return 0.0, 0.6 * self.limits.max_turn_rps


class Wander(Behaviour):
    def __init__(self, limits: DriveLimits, rng: np.random.Generator) -> None:
        super().__init__(limits)
        self.rng = rng
        self.turn = 0.0

    def command(self, pose, clearance=(math.inf,) * 3, robot_ahead_m=math.inf):
        left, centre, right = clearance
        lim = self.limits
        if centre < 2 * lim.stop_distance_m or robot_ahead_m < lim.robot_clearance_m:
            if self.turn == 0.0:
                self.turn = 1.0 if left > right else -1.0
            return self._safe(0.0, self.turn * lim.max_turn_rps * 0.7, clearance, robot_ahead_m)
        self.turn = 0.0
        w = 0.3 * float(self.rng.standard_normal()) + (0.4 if left > right else -0.4) * (min(left, right) < 1.0)
        return self._safe(0.7 * lim.max_speed_mps, w, clearance, robot_ahead_m)


class Waypoints(Behaviour):
    def __init__(self, limits: DriveLimits, waypoints_map: np.ndarray, loop: bool = False) -> None:
        super().__init__(limits)
        self.waypoints = np.asarray(waypoints_map, dtype=float).reshape(-1, 2)
        self.loop = loop
        self.index = 0
        self.turning = True
        self.done = len(self.waypoints) == 0

    @classmethod
    def from_world(cls, limits: DriveLimits, waypoints_world, T_world_map, loop: bool = False) -> "Waypoints":
        """Waypoints given in the world frame, for a robot mapping in frame ``map``."""
        wp = np.asarray(waypoints_world, dtype=float).reshape(-1, 2)
        return cls(limits, transform_points(inverse(T_world_map), wp) if len(wp) else wp, loop)

    def command(self, pose, clearance=(math.inf,) * 3, robot_ahead_m=math.inf):
        lim = self.limits
        if self.done:
            return 0.0, 0.0
        target = self.waypoints[self.index]
        d = target - pose[:2]
        dist = math.hypot(d[0], d[1])
        if dist < lim.reach_m:
            self.index += 1
            self.turning = True
            if self.index >= len(self.waypoints):
                if self.loop:
                    self.index = 0
                else:
                    self.done = True
                    return 0.0, 0.0
            return self.command(pose, clearance, robot_ahead_m)
        err = wrap_angle(math.atan2(d[1], d[0]) - pose[2])
        w_turn = min(lim.max_turn_rps, lim.turn_in_place_rps)
        if self.turning:
            if abs(err) > 0.5 * lim.turn_in_place_rad:
                return self._safe(0.0, float(np.clip(2.5 * err, -w_turn, w_turn)), clearance, robot_ahead_m)
            self.turning = False
        if abs(err) > 4 * lim.turn_in_place_rad and dist > 3 * lim.reach_m:
            self.turning = True
            return self._safe(0.0, float(np.clip(2.5 * err, -w_turn, w_turn)), clearance, robot_ahead_m)
        v = min(lim.max_speed_mps, 0.8 * dist + 0.05)
        return self._safe(v, 2.0 * err, clearance, robot_ahead_m)


def make(behavior: str, limits: DriveLimits, waypoints_world=(), T_world_map=(0.0, 0.0, 0.0), loop=False,
         rng: np.random.Generator | None = None) -> Behaviour:
    if behavior == "waypoints":
        return Waypoints.from_world(limits, waypoints_world, np.asarray(T_world_map, dtype=float), loop)
    if behavior == "spin":
        return Spin(limits)
    if behavior == "wander":
        return Wander(limits, rng or np.random.default_rng(0))
    if behavior == "teleop":
        return Teleop(limits)
    raise ValueError(f"unknown behavior {behavior!r}")
