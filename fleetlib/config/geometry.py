"""Small pure helpers on (possibly partially decoded) config values: numbers, vectors,
distances to walls and boxes, and the world bounds."""

from __future__ import annotations

import math
from typing import Any

from .schema import FleetCfg

DEFAULT_HALF_EXTENT_M = 5.0             # world bounds without walls or explicit bounds: +-5 m


def num(v: Any) -> float | None:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        return None
    return float(v)


def vec(v: Any, n: int) -> tuple[float, ...] | None:
    """``v`` as a tuple of ``n`` finite floats, else None."""
    if not isinstance(v, (list, tuple)) or len(v) != n:
        return None
    out = tuple(num(x) for x in v)
    return None if any(x is None for x in out) else out  # type: ignore[return-value]


def seg_point_dist(p: tuple[float, float], a: tuple[float, float], b: tuple[float, float]) -> float:
    ax, ay = a
    dx, dy = b[0] - ax, b[1] - ay
    L2 = dx * dx + dy * dy
    t = 0.0 if L2 == 0 else max(0.0, min(1.0, ((p[0] - ax) * dx + (p[1] - ay) * dy) / L2))
    return math.hypot(p[0] - (ax + t * dx), p[1] - (ay + t * dy))


def box_point_dist(p: tuple[float, float], center: tuple[float, float], size: tuple[float, float]) -> float:
    """Distance from ``p`` to an axis-aligned box (0 inside)."""
    qx = max(abs(p[0] - center[0]) - size[0] / 2, 0.0)
    qy = max(abs(p[1] - center[1]) - size[1] / 2, 0.0)
    return math.hypot(qx, qy)



def world_bounds(cfg: FleetCfg) -> tuple[tuple[float, float], tuple[float, float]]:
    """((xmin, ymin), (xmax, ymax)): the explicit bounds, else the walls' bounding box
    (including their thickness), else +-5 m (also when the walls span less than 1 m in x
    or y, e.g. a single straight wall: then +-5 m grown to hold the walls)."""
    b = cfg.world.bounds
    if b is not None and isinstance(b, list) and len(b) == 2 and vec(b[0], 2) and vec(b[1], 2):
        return (float(b[0][0]), float(b[0][1])), (float(b[1][0]), float(b[1][1]))
    pts = []
    for w in cfg.world.walls:
        if w is None:
            continue
        a, c = vec(w.from_, 2), vec(w.to, 2)
        t = (num(w.thickness_m) or 0.0) / 2
        for p in (a, c):
            if p is not None:
                pts.append((p[0] - t, p[1] - t))
                pts.append((p[0] + t, p[1] + t))
    h = DEFAULT_HALF_EXTENT_M
    if pts:
        xs, ys = [p[0] for p in pts], [p[1] for p in pts]
        if max(xs) - min(xs) >= 1.0 and max(ys) - min(ys) >= 1.0:
            return (min(xs), min(ys)), (max(xs), max(ys))
        # Walls that enclose nothing (one straight wall): the default square, grown to hold them.
        return (min(-h, *xs), min(-h, *ys)), (max(h, *xs), max(h, *ys))
    return (-h, -h), (h, h)
