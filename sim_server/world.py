"""The pybullet scene from a fleet file: ground, walls, obstacles, landmarks, robots.

Every call passes the simulation's own ``client`` id (no global pybullet state).
Static geometry has mass 0; robots are dynamic cylinders driven kinematically
(sim_server.sim), with gravity off and the base floating 1 mm above the floor
(z = 0, drawn by the cameras), so only walls, obstacles, landmark bars and other
robots touch them.
Shapes are primitives (boxes, cylinders, spheres): cheap to collide and to render.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from fleetlib.config import FleetCfg

from .robot import ROBOT_HEIGHT_M, ROBOT_RADIUS_M

GROUND_RGBA = (0.78, 0.76, 0.70, 1.0)
ROBOT_BODY_RGBA = (0.15, 0.15, 0.15, 1.0)
BAR_RGBA = (0.55, 0.55, 0.55, 1.0)
BAR_RADIUS_M = 0.015
BAND_HEIGHT_M = 0.12         # the marker band, centred on the camera height
ROBOT_MASS_KG = 2.4
FLOAT_M = 0.001              # robots float this high above the ground


def _rgba(color) -> list[float]:
    return [float(color[0]), float(color[1]), float(color[2]), 1.0]


def _yaw_quat(yaw: float) -> tuple[float, float, float, float]:
    return (0.0, 0.0, math.sin(0.5 * yaw), math.cos(0.5 * yaw))


def default_bounds(cfg: FleetCfg) -> tuple[float, float, float, float]:
    """(xmin, ymin, xmax, ymax): world.bounds, else the walls' bounding box, else +-5 m."""
    w = cfg.world
    if w.bounds is not None:
        return (w.bounds[0][0], w.bounds[0][1], w.bounds[1][0], w.bounds[1][1])
    try:  # the loader's helper, when present
        from fleetlib.config import world_bounds

        b = world_bounds(cfg)
        return (b[0][0], b[0][1], b[1][0], b[1][1])
    except (ImportError, TypeError, IndexError):
        pass
    if w.walls:
        xs = [c for wall in w.walls for c in (wall.from_[0], wall.to[0])]
        ys = [c for wall in w.walls for c in (wall.from_[1], wall.to[1])]
        return (min(xs), min(ys), max(xs), max(ys))
    return (-5.0, -5.0, 5.0, 5.0)


def marker_color(cfg: FleetCfg, name: str) -> tuple[float, float, float]:
    """The robot's marker band colour (fleetlib.config.robot_marker_color)."""
    from fleetlib.config import robot_marker_color

    return tuple(float(c) for c in robot_marker_color(cfg, name))


@dataclass
class Scene:
    """Body ids of what was built."""

    ground: int = -1
    walls: list[int] = field(default_factory=list)
    obstacles: list[int] = field(default_factory=list)
    landmarks: dict[int, int] = field(default_factory=dict)   # landmark id -> ball body
    robots: dict[str, int] = field(default_factory=dict)      # robot name -> body


def _static_box(p, client, center, half, yaw, rgba) -> int:
    col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=client)
    vis = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=rgba, physicsClientId=client)
    return p.createMultiBody(0.0, col, vis, center, _yaw_quat(yaw), physicsClientId=client)


def build_static(p, client, cfg: FleetCfg, ground: bool = False) -> Scene:
    """Walls, obstacles and landmarks (ball on a bar); a visual ground quad if asked.

    The cameras composite the floor analytically (sim_server.camera), so by default
    no ground body exists: nothing collides with it (robots float, gravity is off).
    """
    scene = Scene()
    if ground:
        xmin, ymin, xmax, ymax = default_bounds(cfg)
        x0, y0, x1, y1 = xmin - 2.0, ymin - 2.0, xmax + 2.0, ymax + 2.0
        verts = [[x0, y0, 0.0], [x1, y0, 0.0], [x1, y1, 0.0], [x0, y1, 0.0]]
        vis = p.createVisualShape(
            p.GEOM_MESH, vertices=verts, indices=[0, 1, 2, 0, 2, 3], rgbaColor=GROUND_RGBA, physicsClientId=client
        )
        scene.ground = p.createMultiBody(0.0, -1, vis, [0, 0, 0], physicsClientId=client)
    for wall in cfg.world.walls:
        (ax, ay), (bx, by) = wall.from_[:2], wall.to[:2]
        length = math.hypot(bx - ax, by - ay)
        half = [0.5 * length + 0.5 * wall.thickness_m, 0.5 * wall.thickness_m, 0.5 * wall.height_m]
        center = [0.5 * (ax + bx), 0.5 * (ay + by), 0.5 * wall.height_m]
        scene.walls.append(_static_box(p, client, center, half, math.atan2(by - ay, bx - ax), _rgba(wall.color)))
    for ob in cfg.world.obstacles:
        half = [0.5 * ob.size[0], 0.5 * ob.size[1], 0.5 * ob.height_m]
        center = [ob.center[0], ob.center[1], 0.5 * ob.height_m]
        scene.obstacles.append(_static_box(p, client, center, half, 0.0, _rgba(ob.color)))
    for lm in cfg.world.landmarks:
        bar_len = max(lm.height_m - lm.radius_m, 0.01)
        col = p.createCollisionShape(p.GEOM_CYLINDER, radius=BAR_RADIUS_M, height=bar_len, physicsClientId=client)
        vis = p.createVisualShape(
            p.GEOM_CYLINDER, radius=BAR_RADIUS_M, length=bar_len, rgbaColor=BAR_RGBA, physicsClientId=client
        )
        p.createMultiBody(0.0, col, vis, [lm.position[0], lm.position[1], 0.5 * bar_len], physicsClientId=client)
        vis = p.createVisualShape(p.GEOM_SPHERE, radius=lm.radius_m, rgbaColor=_rgba(lm.color), physicsClientId=client)
        scene.landmarks[lm.id] = p.createMultiBody(
            0.0, -1, vis, [lm.position[0], lm.position[1], lm.height_m], physicsClientId=client
        )
    return scene


def robot_visual(p, client, band_rgb, band_center_z_m: float) -> int:
    """A TurtleBot2-like stack (dark cylinder) with a colour band at camera height."""
    band_z = min(max(band_center_z_m, 0.5 * BAND_HEIGHT_M), ROBOT_HEIGHT_M - 0.5 * BAND_HEIGHT_M)
    return p.createVisualShapeArray(
        shapeTypes=[p.GEOM_CYLINDER, p.GEOM_CYLINDER],
        radii=[ROBOT_RADIUS_M, ROBOT_RADIUS_M + 0.004],
        lengths=[ROBOT_HEIGHT_M, BAND_HEIGHT_M],
        visualFramePositions=[[0, 0, 0], [0, 0, band_z - 0.5 * ROBOT_HEIGHT_M]],
        rgbaColors=[list(ROBOT_BODY_RGBA), _rgba(band_rgb)],
        physicsClientId=client,
    )


def add_robot(p, client, pose, band_rgb, band_center_z_m: float, dynamic: bool = True) -> int:
    """A robot body at pose (x, y, theta); its origin is the base centre at half height."""
    vis = robot_visual(p, client, band_rgb, band_center_z_m)
    z = 0.5 * ROBOT_HEIGHT_M + FLOAT_M
    if not dynamic:
        return p.createMultiBody(0.0, -1, vis, [pose[0], pose[1], z], _yaw_quat(pose[2]), physicsClientId=client)
    col = p.createCollisionShape(p.GEOM_CYLINDER, radius=ROBOT_RADIUS_M, height=ROBOT_HEIGHT_M, physicsClientId=client)
    body = p.createMultiBody(ROBOT_MASS_KG, col, vis, [pose[0], pose[1], z], _yaw_quat(pose[2]), physicsClientId=client)
    p.changeDynamics(
        body, -1, lateralFriction=0.0, spinningFriction=0.0, rollingFriction=0.0,
        linearDamping=0.0, angularDamping=0.0, physicsClientId=client,
    )
    return body


def marker_colors(cfg: FleetCfg) -> dict[str, tuple[float, float, float]]:
    """Every robot's marker colour, computed once."""
    from fleetlib.config import robot_marker_colors

    return {r.name: tuple(float(c) for c in col) for r, col in zip(cfg.robots, robot_marker_colors(cfg))}


def build_world(p, client, cfg: FleetCfg) -> Scene:
    """The whole scene: static geometry and every robot of the fleet."""
    scene = build_static(p, client, cfg)
    h = cfg.sensors.camera.mount_height_m
    colors = marker_colors(cfg)
    for r in cfg.robots:
        scene.robots[r.name] = add_robot(p, client, r.pose, colors[r.name], h)
    return scene
