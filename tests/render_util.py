"""Test helper: tiny pybullet scenes rendered by the simulator's own camera (sim_server.camera).

Used by tests/unit/test_detect.py to check the detector on images rendered exactly as the
simulator renders them (its RgbdCamera through pybullet's ER_TINY_RENDERER, its floor, its depth
model), not on hand-painted arrays nor through a copy of the projection: a change to the
simulator's camera shows up in the detector's error statistics.

Camera conventions (sim_server/camera.py's): a pinhole camera at the robot centre,
``mount_height_m`` above the ground, optical axis along the robot heading, horizontal field
of view ``hfov_deg``; fx = fy = (width / 2) / tan(hfov / 2), cx = width / 2, cy = height / 2,
pixel column i has its centre at u = i + 0.5. ``rgb`` is uint8 (H, W, 3), top row first;
``depth`` is float32 (H, W) Z-depth in metres, 0.0 outside [depth_min_m, depth_max_m], with
seeded Gaussian noise of sigma ``depth_noise_m * z**2 / 4`` (the fleet file's depth model).

Each ``Scene`` owns its own pybullet DIRECT client (disconnect with ``close()``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import msgspec
import numpy as np
import pybullet as p

from fleetlib.config import CameraCfg
from sim_server import camera as simcam
from sim_server.world import GROUND_RGBA

GREY = (0.5, 0.5, 0.5)
BROWN = (0.35, 0.25, 0.2)
ROBOT_BODY_RADIUS_M = 0.177


@dataclass(frozen=True)
class Intrinsics:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float


def intrinsics(width: int = 160, height: int = 120, hfov_deg: float = 57.0) -> Intrinsics:
    """The simulator's pinhole intrinsics (sim_server.camera.intrinsics) for ``width`` x ``height``."""
    fx, fy, cx, cy = simcam.intrinsics(CameraCfg(width=width, height=height, hfov_deg=hfov_deg))
    return Intrinsics(width, height, fx, fy, cx, cy)


class Scene:
    """A tiny pybullet world: ground plane, balls on bars, boxes, robot bodies with a band."""

    def __init__(self) -> None:
        self.client = p.connect(p.DIRECT)
        self._cameras: dict[tuple, simcam.RgbdCamera] = {}   # the floor is the camera's (as in the simulator)

    def close(self) -> None:
        p.disconnect(self.client)

    def __enter__(self) -> "Scene":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- bodies -----------------------------------------------------------------------
    def _body(self, vis: int, pos: tuple[float, float, float]) -> int:
        return p.createMultiBody(0, -1, vis, basePosition=list(pos), physicsClientId=self.client)

    def add_ball(self, xy: tuple[float, float], color: tuple[float, float, float],
                 radius_m: float = 0.10, height_m: float = 0.30) -> list[int]:
        """A coloured sphere centred at (x, y, height_m) on a thin grey bar; returns body ids."""
        c = self.client
        ball = p.createVisualShape(p.GEOM_SPHERE, radius=radius_m, rgbaColor=[*color, 1],
                                   physicsClientId=c)
        bar_len = max(height_m - radius_m, 0.01)
        bar = p.createVisualShape(p.GEOM_CYLINDER, radius=0.01, length=bar_len,
                                  rgbaColor=[*GREY, 1], physicsClientId=c)
        return [self._body(ball, (xy[0], xy[1], height_m)),
                self._body(bar, (xy[0], xy[1], bar_len / 2.0))]

    def add_box(self, center: tuple[float, float], size: tuple[float, float],
                color: tuple[float, float, float] = GREY, height_m: float = 0.6) -> int:
        """An axis-aligned box standing on the ground (a wall segment or an obstacle)."""
        vis = p.createVisualShape(p.GEOM_BOX, halfExtents=[size[0] / 2, size[1] / 2, height_m / 2],
                                  rgbaColor=[*color, 1], physicsClientId=self.client)
        return self._body(vis, (center[0], center[1], height_m / 2.0))

    def add_robot(self, xy: tuple[float, float], marker_color: tuple[float, float, float],
                  band_height_m: float = 0.30, band_width_m: float = 0.08) -> list[int]:
        """A dark cylinder body (radius 0.177 m, 0.4 m tall) with a coloured band at camera height.

        The band is a section of the body itself (same radius, no z-fighting): dark below,
        coloured from band_height_m -/+ band_width_m / 2, dark above up to 0.4 m.
        """
        c = self.client
        r = ROBOT_BODY_RADIUS_M
        lo, hi = band_height_m - band_width_m / 2.0, band_height_m + band_width_m / 2.0
        ids = []
        for z0, z1, color in ((0.0, lo, (0.2, 0.2, 0.2)), (lo, hi, marker_color),
                              (hi, 0.40, (0.2, 0.2, 0.2))):
            vis = p.createVisualShape(p.GEOM_CYLINDER, radius=r, length=z1 - z0,
                                      rgbaColor=[*color, 1], physicsClientId=c)
            ids.append(self._body(vis, (xy[0], xy[1], (z0 + z1) / 2.0)))
        return ids

    def move(self, body: int, xyz: tuple[float, float, float]) -> None:
        p.resetBasePositionAndOrientation(body, list(xyz), [0, 0, 0, 1],
                                          physicsClientId=self.client)

    def remove(self, bodies: int | list[int]) -> None:
        for b in [bodies] if isinstance(bodies, int) else bodies:
            p.removeBody(b, physicsClientId=self.client)

    # -- camera -----------------------------------------------------------------------
    def render(self, pose: tuple[float, float, float] = (0.0, 0.0, 0.0), *, width: int = 160,
               height: int = 120, hfov_deg: float = 57.0, mount_height_m: float = 0.30,
               depth_min_m: float = 0.5, depth_max_m: float = 5.0, depth_noise_m: float = 0.005,
               rng: np.random.Generator | None = None) -> tuple[np.ndarray, np.ndarray, Intrinsics]:
        """Render (rgb uint8 HxWx3, z-depth float32 HxW, intrinsics) from robot pose (x, y, theta)
        with the simulator's own camera (``sim_server.camera.RgbdCamera``: its projection, its
        half-pixel correction, its floor, its depth linearisation, gating and noise).
        Without ``rng`` the depth is noise-free (still gated to [depth_min_m, depth_max_m])."""
        key = (width, height, hfov_deg, mount_height_m, depth_min_m, depth_max_m)
        cam = self._cameras.get(key)
        if cam is None:
            cfg = CameraCfg(width=width, height=height, hfov_deg=hfov_deg, mount_height_m=mount_height_m,
                            depth_min_m=depth_min_m, depth_max_m=depth_max_m, depth_noise_m=0.0)
            cam = self._cameras[key] = simcam.RgbdCamera(p, self.client, cfg, GROUND_RGBA)
        rgb, z = cam.render_clean(*pose)
        noisy = msgspec.structs.replace(cam.cam, depth_noise_m=depth_noise_m if rng is not None else 0.0)
        depth = simcam.finish_depth(z, noisy, rng)
        rgb = np.frombuffer(rgb, dtype=np.uint8).reshape(height, width, 3)
        fx, fy, cx, cy = cam.fx, cam.fy, cam.cx, cam.cy
        return rgb, depth, Intrinsics(width, height, fx, fy, cx, cy)


def robot_frame(pose: tuple[float, float, float], xy: tuple[float, float]) -> tuple[float, float]:
    """True (range_m, bearing_rad) in the plane from a robot at ``pose`` to world point ``xy``."""
    dx, dy = xy[0] - pose[0], xy[1] - pose[1]
    bearing = math.atan2(dy, dx) - pose[2]
    return math.hypot(dx, dy), math.atan2(math.sin(bearing), math.cos(bearing))


def field_frames(tmp_path, n_frames: int, robots: int = 20, landmarks: int = 40):
    """(fleet config, camera frames, (fx, fy, cx, cy)): at least ``n_frames`` frames of a field
    written by ``fleet new --world field``, rendered by the simulator while every robot arcs
    (0.3 m/s, 0.8 rad/s); each frame has ``name``, ``rgb`` (bytes) and ``depth``."""
    from fleet import cli
    from fleetlib import config
    from sim_server.sim import Simulator

    out = tmp_path / "field.toml"
    assert cli.main(["new", "-n", str(robots), "--world", "field", "--landmarks", str(landmarks), "-o", str(out)]) == 0
    cfg = config.load(out)
    sim = Simulator(cfg, cameras=True)
    try:
        for n in sim.robots:
            sim.command(n, 0.3, 0.8)
        frames = []
        while len(frames) < n_frames:
            frames += sim.step().frames
    finally:
        sim.close()
    return cfg, frames, (sim.camera.fx, sim.camera.fy, sim.camera.cx, sim.camera.cy)
