"""What a robot's camera can see in a fleet file's world: pure 2D geometry, no I/O.

Everything in the world stands on the floor and the camera looks horizontally at the
height of the landmark balls (0.30 m); walls and obstacles (0.6 m) are taller than the
camera, so a plan view is enough: a target is visible when it lies inside the horizontal
field of view, inside the depth range (depth along the optical axis, as an RGB-D camera
measures it) and the straight line from the camera to it crosses no wall (a segment with a
thickness), no obstacle (an axis-aligned box) and no other landmark ball or robot.

``visible`` takes margins so that callers can ask two questions: "surely visible" (a
narrower cone, shorter range, fatter occluders) and "possibly visible" (a wider cone,
longer range, thinner occluders, any part of the ball). The default-world test uses both.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from fleetlib.config import ROBOT_RADIUS_M, FleetCfg

Point = tuple[float, float]


@dataclass(frozen=True)
class Seen:
    """What one camera sees: landmark ids and robot names."""

    landmarks: frozenset[int]
    robots: frozenset[str]


@dataclass(frozen=True)
class _Occluders:
    walls: tuple[tuple[Point, Point, float], ...]           # (a, b, half thickness)
    boxes: tuple[tuple[float, float, float, float], ...]    # (xmin, ymin, xmax, ymax)
    discs: tuple[tuple[object, Point, float], ...]          # (tag, centre, radius): balls, robots


def _seg_seg_dist(p: Point, q: Point, a: Point, b: Point) -> float:
    """Smallest distance between segments pq and ab (0 when they cross)."""
    def orient(o: Point, s: Point, t: Point) -> float:
        return (s[0] - o[0]) * (t[1] - o[1]) - (s[1] - o[1]) * (t[0] - o[0])

    d1, d2 = orient(p, q, a), orient(p, q, b)
    d3, d4 = orient(a, b, p), orient(a, b, q)
    if ((d1 > 0) != (d2 > 0)) and ((d3 > 0) != (d4 > 0)) and d1 != 0 and d2 != 0 and d3 != 0 and d4 != 0:
        return 0.0
    return min(_pt_seg_dist(a, p, q), _pt_seg_dist(b, p, q), _pt_seg_dist(p, a, b), _pt_seg_dist(q, a, b))


def _pt_seg_dist(c: Point, a: Point, b: Point) -> float:
    dx, dy = b[0] - a[0], b[1] - a[1]
    L2 = dx * dx + dy * dy
    t = 0.0 if L2 == 0 else max(0.0, min(1.0, ((c[0] - a[0]) * dx + (c[1] - a[1]) * dy) / L2))
    return math.hypot(c[0] - a[0] - t * dx, c[1] - a[1] - t * dy)


def _seg_hits_box(p: Point, q: Point, box: tuple[float, float, float, float]) -> bool:
    """Liang-Barsky: does segment pq meet the closed box?"""
    x0, y0, x1, y1 = box
    t0, t1 = 0.0, 1.0
    dx, dy = q[0] - p[0], q[1] - p[1]
    for d, lo, hi, s in ((dx, x0, x1, p[0]), (dy, y0, y1, p[1])):
        if abs(d) < 1e-15:
            if s < lo or s > hi:
                return False
            continue
        ta, tb = (lo - s) / d, (hi - s) / d
        if ta > tb:
            ta, tb = tb, ta
        t0, t1 = max(t0, ta), min(t1, tb)
        if t0 > t1:
            return False
    return True


def _occluders(cfg: FleetCfg, pad_m: float, robots: Mapping[str, Sequence[float]]) -> _Occluders:
    walls = tuple((tuple(w.from_), tuple(w.to), max(w.thickness_m / 2 + pad_m, 0.0)) for w in cfg.world.walls)
    boxes = []
    for o in cfg.world.obstacles:
        hx, hy = max(o.size[0] / 2 + pad_m, 0.0), max(o.size[1] / 2 + pad_m, 0.0)
        boxes.append((o.center[0] - hx, o.center[1] - hy, o.center[0] + hx, o.center[1] + hy))
    discs = [(("landmark", lm.id), tuple(lm.position), max(lm.radius_m + pad_m, 0.0)) for lm in cfg.world.landmarks]
    discs += [(("robot", n), (float(p[0]), float(p[1])), max(ROBOT_RADIUS_M + pad_m, 0.0)) for n, p in robots.items()]
    return _Occluders(walls, tuple(boxes), tuple(discs))  # type: ignore[arg-type]


def line_of_sight(occ: _Occluders, p: Point, q: Point, ignore: Sequence[object] = ()) -> bool:
    """True when the segment pq crosses no occluder (discs tagged in ``ignore`` excepted)."""
    for a, b, half in occ.walls:
        if _seg_seg_dist(p, q, a, b) < half:
            return False
    for box in occ.boxes:
        if _seg_hits_box(p, q, box):
            return False
    for tag, c, r in occ.discs:
        if tag not in ignore and _pt_seg_dist(c, p, q) < r:
            return False
    return True


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def visible(
    cfg: FleetCfg,
    pose: Sequence[float],
    robots: Mapping[str, Sequence[float]] | None = None,
    *,
    self_name: str | None = None,
    hfov_deg: float | None = None,
    depth_min_m: float | None = None,
    depth_max_m: float | None = None,
    occluder_pad_m: float = 0.0,
    any_part: bool = False,
) -> Seen:
    """The landmarks and robots the camera of a robot at ``pose`` (x, y, heading) sees.

    ``robots`` maps other robots' names to their poses (they are targets and occluders);
    ``self_name`` is skipped. Camera parameters default to ``cfg.sensors.camera``.
    ``occluder_pad_m`` grows (> 0) or shrinks (< 0) every occluder. With ``any_part`` a
    landmark counts when any part of its ball is in view (edge rays and the cone grown by
    the ball's angular radius), else only its centre counts.
    """
    cam = cfg.sensors.camera
    half_fov = math.radians(cam.hfov_deg if hfov_deg is None else hfov_deg) / 2
    zmin = cam.depth_min_m if depth_min_m is None else depth_min_m
    zmax = cam.depth_max_m if depth_max_m is None else depth_max_m
    others = {n: p for n, p in (robots or {}).items() if n != self_name}
    occ = _occluders(cfg, occluder_pad_m, others)
    x, y, th = float(pose[0]), float(pose[1]), float(pose[2])
    origin = (x, y)

    def sees(target: Point, radius: float, tag: object) -> bool:
        dx, dy = target[0] - x, target[1] - y
        r = math.hypot(dx, dy)
        if r < 1e-9:
            return False
        bearing = _wrap(math.atan2(dy, dx) - th)
        spread = math.asin(min(1.0, radius / r)) if any_part else 0.0
        if abs(bearing) > half_fov + spread:
            return False
        depth = r * math.cos(bearing)
        if any_part:
            if depth + radius < zmin or depth - radius > zmax:
                return False
        elif not (zmin <= depth <= zmax):
            return False
        if not any_part:
            return line_of_sight(occ, origin, target, ignore=(tag,))
        # Rays to points across the visible width of the ball.
        ux, uy = -dy / r, dx / r
        for k in (-0.95, -0.5, 0.0, 0.5, 0.95):
            pt = (target[0] + k * radius * ux, target[1] + k * radius * uy)
            b = _wrap(math.atan2(pt[1] - y, pt[0] - x) - th)
            if abs(b) <= half_fov and line_of_sight(occ, origin, pt, ignore=(tag,)):
                return True
        return False

    lms = frozenset(lm.id for lm in cfg.world.landmarks
                    if sees(tuple(lm.position), lm.radius_m, ("landmark", lm.id)))
    rbs = frozenset(n for n, p in others.items()
                    if sees((float(p[0]), float(p[1])), ROBOT_RADIUS_M, ("robot", n)))
    return Seen(lms, rbs)


def planned_poses(
    robot, step_m: float = 0.05, step_rad: float = math.radians(2.0)
) -> list[tuple[float, float, float, float]]:
    """Samples (t_s, x, y, heading) of a robot's planned motion, the plan the waypoint
    behaviour follows: from the start pose, for each waypoint turn in place (the shorter
    way) to face it, then drive straight to it; stop at the last one (``loop`` ignored).
    ``spin`` turns in place once around. Times use ``max_speed_mps`` and ``max_turn_rps``
    (a lower bound: the real robot accelerates). Other behaviours: the start pose only.
    """
    x, y, th = (float(v) for v in robot.pose)
    t = 0.0
    out = [(t, x, y, th)]
    v, w = float(robot.max_speed_mps), float(robot.max_turn_rps)

    def turn_to(target: float) -> None:
        nonlocal th, t
        d = _wrap(target - th)
        n = max(1, int(math.ceil(abs(d) / step_rad)))
        start = th
        for k in range(1, n + 1):
            th = start + d * k / n
            t += abs(d) / n / w
            out.append((t, x, y, th))
        th = _wrap(th)

    if robot.behavior == "spin":
        turn_to(th + math.pi * 0.999)
        turn_to(th + math.pi * 0.999)
        return out
    if robot.behavior != "waypoints":
        return out
    for wx, wy in robot.waypoints:
        dist = math.hypot(wx - x, wy - y)
        if dist < 1e-9:
            continue
        turn_to(math.atan2(wy - y, wx - x))
        n = max(1, int(math.ceil(dist / step_m)))
        x0, y0 = x, y
        for k in range(1, n + 1):
            x, y = x0 + (wx - x0) * k / n, y0 + (wy - y0) * k / n
            t += dist / n / v
            out.append((t, x, y, th))
    return out


def pose_at(samples: Sequence[tuple[float, float, float, float]], t_s: float) -> tuple[float, float, float]:
    """The planned pose at time ``t_s`` (the last sample before it; the final pose after the end)."""
    last = samples[0]
    for s in samples:
        if s[0] > t_s:
            break
        last = s
    return last[1], last[2], last[3]
