"""Generated worlds for large fleets, and start layouts kept clear of the world (pure, no I/O).

``fleet new --world field`` uses this module; ``fleet bench fleet`` too.

Signatures. The agent's detector (robot_agent/detect.py) tells its targets (landmark balls
and the other robots' marker bands) apart by colour alone: each colour is a point in the
hue-saturation disk, saturation * (cos hue, sin hue); brightness is not used (the renderer
shades). Two targets must be at least 0.1 apart there (``MIN_CHROMA_SEPARATION`` in the
detector) and saturated (saturation >= 0.35). Measured on frames rendered by the simulator's
camera (tests/unit/test_worldgen_field.py): a colour whose largest channel is at most 0.85
renders within 0.009 of its nominal point (the lit side of a ball is never clipped at 255);
a colour with a channel at 1.0 can move by up to 0.08 on a ball's highlight, as channels clip.

So the palette here has value ``PALETTE_VALUE`` = 0.85 and its points are ``PALETTE_SPACING``
= 0.15 apart (a pixel is matched within half that, 0.075: eight times the measured error).
Robot markers take the hues 0-110 deg (reds to greens), landmarks the rest of the circle, so
that every marker also stays ``config.MARKER_COLOR_MIN_DIST`` from every landmark colour
(``config.marker_distance``, the check `fleet check` makes). Packed ring by ring (saturation
1.0 down to 0.4, hue ascending, first fit) that gives ``len(marker_palette())`` = 23 robot
markers and ``len(landmark_palette())`` = 48 landmark signatures; together 71 targets, each
robot's detector looking for up to 48 + 22.

A field world (``field_world``): a square of four walls, sized for the fleet (about 4 m^2
per robot and 2.5 m^2 per landmark, at least 6 m across, and large enough for the robots'
start layout), landmarks on a jittered hexagonal lattice that avoids the walls and the
robots' start positions (spacing about 1.6 m for 40 landmarks in 10 m x 10 m: from anywhere,
several lie within the camera's 57 deg and 5 m), optional grey boxes as obstacles.

Layouts (``clear_layout``): a start layout keeps its shape and spacing; when a robot would
touch a wall, an obstacle or a landmark, the whole layout is moved (and turned) the least
that clears every robot by ``START_CLEARANCE_M``.
"""

from __future__ import annotations

import colorsys
import math
from collections.abc import Sequence
from functools import lru_cache

import numpy as np

from fleetlib.config import (LANDMARK_COLOR_MIN_DIST, MARKER_COLOR_MIN_DIST, MARKER_MARKER_MIN_DIST, ROBOT_RADIUS_M,
                     WorldCfg, color_distance, marker_distance)

PALETTE_VALUE = 0.85            # largest channel of every palette colour (no clipping on highlights)
PALETTE_SPACING = 0.15          # hue-saturation disk distance between any two palette colours
PALETTE_MIN_SATURATION = 0.4
MARKER_HUES_DEG = (0.0, 110.0)  # robot markers; landmarks take the rest of the hue circle
START_CLEARANCE_M = 0.10        # free space around every start disc (robot radius + this)
WALL_MARGIN_M = 0.6             # landmarks stay this far inside the walls
LANDMARK_ROBOT_GAP_M = 0.6      # ... and this far from every robot's start position
MIN_LANDMARK_SPACING_M = 1.0    # lattice spacing: room for a robot to pass between two landmarks
AREA_PER_ROBOT_M2 = 4.0
AREA_PER_LANDMARK_M2 = 2.5
MIN_FIELD_SIDE_M = 6.0

Pose = tuple[float, float, float]


# ---------------------------------------------------------------------------
# Colours
# ---------------------------------------------------------------------------

def chroma(rgb: Sequence[float]) -> tuple[float, float]:
    """The colour's point in the hue-saturation disk, as the detector computes it."""
    h, s, _ = colorsys.rgb_to_hsv(*(float(c) for c in rgb))
    return s * math.cos(2 * math.pi * h), s * math.sin(2 * math.pi * h)


def chroma_distance(a: Sequence[float], b: Sequence[float]) -> float:
    return math.dist(chroma(a), chroma(b))


def _hsv(hue_deg: float, sat: float) -> tuple[float, float, float]:
    r, g, b = colorsys.hsv_to_rgb((float(hue_deg) % 360.0) / 360.0, float(sat), PALETTE_VALUE)
    return round(float(r), 4), round(float(g), 4), round(float(b), 4)


def _rings() -> list[float]:
    # rings of a hexagonal packing: sqrt(3)/2 of the spacing apart, from the rim inwards
    out, s = [], 1.0
    while s >= PALETTE_MIN_SATURATION - 1e-9:
        out.append(round(s, 4))
        s -= PALETTE_SPACING * math.sqrt(3) / 2
    return out


def _first_fit(cands: list[tuple[float, float, float]], taken: list[tuple[float, float, float]], ok) -> list:
    out: list[tuple[float, float, float]] = []
    pts = [chroma(c) for c in taken]
    for c in cands:
        p = chroma(c)
        if all(math.dist(p, q) >= PALETTE_SPACING - 1e-9 for q in pts) and ok(c, out):
            out.append(c)
            pts.append(p)
    return out


@lru_cache(maxsize=1)
def _palettes() -> tuple[tuple[tuple[float, float, float], ...], tuple[tuple[float, float, float], ...]]:
    lo, hi = MARKER_HUES_DEG
    rings = _rings()
    mk_cands = [_hsv(h, s) for s in rings for h in np.arange(lo, hi + 1e-9, 1.0)]
    lm_cands = [_hsv(h, s) for s in rings for h in np.arange(hi, 360.0 - 1e-9, 1.0)]
    markers = _first_fit(mk_cands, [], lambda c, out: all(marker_distance(c, o) >= MARKER_MARKER_MIN_DIST
                                                            for o in out))
    landmarks = _first_fit(lm_cands, markers, lambda c, out: (
        all(marker_distance(m, c) >= MARKER_COLOR_MIN_DIST for m in markers)
        and all(color_distance(c, o) >= LANDMARK_COLOR_MIN_DIST for o in out)))
    return tuple(markers), tuple(landmarks)


def marker_palette() -> tuple[tuple[float, float, float], ...]:
    """Robot marker colours of generated worlds (in order of use)."""
    return _palettes()[0]


def landmark_palette() -> tuple[tuple[float, float, float], ...]:
    """Landmark colours (signatures) of generated worlds (in order of use)."""
    return _palettes()[1]


# ---------------------------------------------------------------------------
# Clearance (vectorised over points)
# ---------------------------------------------------------------------------

def _clearance(points: np.ndarray, world: WorldCfg, bounds: tuple[tuple[float, float], tuple[float, float]],
               disc_radius_m: float) -> np.ndarray:
    """Per point (K, 2): free distance left for a disc of ``disc_radius_m`` around it (< 0: it
    touches or leaves something): walls (with thickness), obstacles, landmark balls, bounds."""
    P = np.asarray(points, dtype=float).reshape(-1, 2)
    (x0, y0), (x1, y1) = bounds
    free = np.minimum.reduce([P[:, 0] - x0, x1 - P[:, 0], P[:, 1] - y0, y1 - P[:, 1]])
    for w in world.walls:
        a, b = np.asarray(w.from_[:2], float), np.asarray(w.to[:2], float)
        d = b - a
        t = np.clip(((P - a) @ d) / max(float(d @ d), 1e-12), 0.0, 1.0)
        free = np.minimum(free, np.linalg.norm(P - (a + t[:, None] * d), axis=1) - w.thickness_m / 2)
    for o in world.obstacles:
        c, half = np.asarray(o.center[:2], float), np.asarray(o.size[:2], float) / 2
        q = np.abs(P - c) - half
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
        inside = np.minimum(np.max(q, axis=1), 0.0)
        free = np.minimum(free, outside + inside)
    for lm in world.landmarks:
        free = np.minimum(free, np.linalg.norm(P - np.asarray(lm.position[:2], float), axis=1) - lm.radius_m)
    return free - disc_radius_m


def _transform(poses: np.ndarray, center: np.ndarray, shift: np.ndarray, rot: float) -> np.ndarray:
    c, s = math.cos(rot), math.sin(rot)
    R = np.array([[c, -s], [s, c]])
    out = poses.copy()
    out[:, :2] = (poses[:, :2] - center) @ R.T + center + shift
    out[:, 2] = (poses[:, 2] + rot + math.pi) % (2 * math.pi) - math.pi
    return out


def clear_layout(poses: Sequence[Pose], world: WorldCfg, bounds, *, center: Sequence[float] = (0.0, 0.0),
                 extra_points: Sequence[Sequence[float]] = (), step_m: float = 0.1,
                 rotations_deg: Sequence[float] = (0, 15, -15, 30, -30, 45, -45, 60, -60, 75, -75, 90, -90, 120,
                                                   -120, 150, -150, 180),
                 ) -> tuple[list[Pose], tuple[float, float], float] | None:
    """The layout moved the least (the smallest shift without turning, else turned about
    ``center`` by the smallest angle that allows a shift) so that every robot
    (and every ``extra_points`` entry, e.g. waypoints, moved along) is clear of the world by
    ``START_CLEARANCE_M``: (poses, shift (dx, dy), turn rad), or None when nothing fits."""
    P = np.asarray(poses, dtype=float).reshape(-1, 3)
    E = np.asarray(extra_points, dtype=float).reshape(-1, 2)
    allp = np.vstack([P, np.column_stack([E, np.zeros(len(E))])]) if len(E) else P
    ctr = np.asarray(center, dtype=float)
    (x0, y0), (x1, y1) = bounds
    reach = math.hypot(x1 - x0, y1 - y0)
    need = ROBOT_RADIUS_M + START_CLEARANCE_M
    for rot in (math.radians(r) for r in rotations_deg):
        base = _transform(allp, ctr, np.zeros(2), rot)
        for k in range(int(reach / step_m) + 1):
            r = k * step_m
            n = max(1, int(math.ceil(2 * math.pi * r / step_m))) if r > 0 else 1
            angles = np.arange(n) * 2 * math.pi / n
            shifts = np.column_stack([r * np.cos(angles), r * np.sin(angles)])
            # every shift of this ring at once: (n_shifts * n_points, 2)
            pts = (base[None, :, :2] + shifts[:, None, :]).reshape(-1, 2)
            ok = (_clearance(pts, world, bounds, need) >= 0).reshape(len(shifts), -1).all(axis=1)
            if ok.any():
                j = int(np.argmax(ok))
                moved = _transform(P, ctr, shifts[j], rot)
                return ([(float(a), float(b), float(c)) for a, b, c in moved],
                        (float(shifts[j][0]), float(shifts[j][1])), rot)
    return None


def layout_is_clear(poses: Sequence[Pose], world: WorldCfg, bounds,
                    extra_points: Sequence[Sequence[float]] = ()) -> bool:
    pts = [p[:2] for p in poses] + [tuple(e) for e in extra_points]
    return bool((_clearance(np.asarray(pts, float), world, bounds, ROBOT_RADIUS_M + START_CLEARANCE_M) >= 0).all())


# ---------------------------------------------------------------------------
# The field world
# ---------------------------------------------------------------------------

def field_half_extent(n_robots: int, n_landmarks: int, poses: Sequence[Pose] = ()) -> float:
    """Half the side of a square field for the fleet: its area, and room for the layout."""
    area = max(AREA_PER_ROBOT_M2 * n_robots, AREA_PER_LANDMARK_M2 * n_landmarks, MIN_FIELD_SIDE_M ** 2)
    half = math.sqrt(area) / 2
    if poses:
        span = max(max(abs(p[0]), abs(p[1])) for p in poses)
        half = max(half, span + ROBOT_RADIUS_M + START_CLEARANCE_M + 0.3)
    return round(half * 10) / 10 + (0.1 if round(half * 10) / 10 < half else 0.0)


def _hex_lattice(half: float, spacing: float) -> np.ndarray:
    lim = half - WALL_MARGIN_M
    ys = np.arange(-lim, lim + 1e-9, spacing * math.sqrt(3) / 2)
    pts = []
    for i, y in enumerate(ys):
        off = 0.0 if i % 2 == 0 else spacing / 2
        xs = np.arange(-lim + off, lim + 1e-9, spacing)
        pts += [(x, y) for x in xs]
    P = np.asarray(pts, dtype=float).reshape(-1, 2)
    return P - (P.max(axis=0) + P.min(axis=0)) / 2 if len(P) else P   # centred in the field


def _spread(points: np.ndarray, k: int) -> np.ndarray:
    """``k`` of ``points`` spread out (farthest-point order from the most central point)."""
    if len(points) <= k:
        return points
    chosen = [int(np.argmin(np.linalg.norm(points, axis=1)))]
    d = np.linalg.norm(points - points[chosen[0]], axis=1)
    while len(chosen) < k:
        j = int(np.argmax(d))
        chosen.append(j)
        d = np.minimum(d, np.linalg.norm(points - points[j], axis=1))
    return points[sorted(chosen)]


def field_world(n_landmarks: int, robot_positions: Sequence[Sequence[float]], half_extent_m: float, *,
                seed: int = 7, n_obstacles: int = 0) -> dict:
    """A walled square field as the fleet file's ``[world]`` table (a dict): walls, optional
    grey box obstacles and ``n_landmarks`` landmarks with palette colours, clear of
    ``robot_positions``. Raises ValueError when they do not fit."""
    lms = landmark_palette()
    if n_landmarks > len(lms):
        raise ValueError(f"at most {len(lms)} landmarks have distinct signatures (colours the detector tells "
                         f"apart), asked for {n_landmarks}")
    h = float(half_extent_m)
    walls = [{"from": [-h, -h], "to": [h, -h]}, {"from": [h, -h], "to": [h, h]},
             {"from": [h, h], "to": [-h, h]}, {"from": [-h, h], "to": [-h, -h]}]
    R = np.asarray(robot_positions, dtype=float).reshape(-1, 2)
    rng = np.random.default_rng([int(seed), 12])
    k = n_landmarks + n_obstacles
    spacing = math.sqrt(max((2 * (h - WALL_MARGIN_M)) ** 2, 1.0) * 2 / (math.sqrt(3) * max(k, 1)))
    for _ in range(200):
        P = _hex_lattice(h, spacing)
        if len(R) and len(P):
            P = P[np.min(np.linalg.norm(P[:, None, :] - R[None, :, :], axis=2), axis=1) >= LANDMARK_ROBOT_GAP_M + spacing * 0.15]
        if len(P) >= k:
            break
        spacing *= 0.95
        if spacing < MIN_LANDMARK_SPACING_M:
            spacing = 0.0
            break
    if spacing <= 0.0 or len(P) < k:
        raise ValueError(f"{k} landmarks and obstacles do not fit in a {2 * h:g} m field around {len(R)} robots")
    P = _spread(P, k) + rng.uniform(-0.15, 0.15, size=(k, 2)) * spacing
    order = rng.permutation(k)
    obstacles = [{"center": [round(float(x), 3), round(float(y), 3)], "size": [0.4, 0.4], "color": [0.5, 0.5, 0.5]}
                 for x, y in P[order[:n_obstacles]]]
    landmarks = [{"id": i + 1, "color": list(lms[i]), "position": [round(float(x), 3), round(float(y), 3)]}
                 for i, (x, y) in enumerate(P[np.sort(order[n_obstacles:])])]
    return {"walls": walls, "obstacles": obstacles, "landmarks": landmarks}
