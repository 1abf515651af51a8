"""Colours: distances between RGB colours, and the robots' default marker colours
(unique in the fleet and far from every landmark colour)."""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import numpy as np

from fleetlib.errors import ConfigError

from .geometry import vec
from .schema import FleetCfg

LANDMARK_COLOR_MIN_DIST = 0.1           # two landmark colours closer than this (RGB) are duplicates
MARKER_COLOR_MIN_DIST = 0.3             # marker vs landmark colour, see marker_distance
MARKER_MARKER_MIN_DIST = 0.15           # marker vs marker (room for 20+ robots)
MARKER_PREFERRED_DIST = 0.45            # default markers stay pure hues while this far from the rest


def color_distance(a: Sequence[float], b: Sequence[float]) -> float:
    """Euclidean distance of two RGB colours in [0, 1]^3 (0 .. sqrt(3))."""
    return math.dist(a, b)


def _chroma(c: Sequence[float]) -> tuple[float, ...]:
    """The colour at full brightness (divided by its largest channel): shade-invariant."""
    m = max(c)
    return tuple(c) if m <= 1e-6 else tuple(x / m for x in c)


def marker_distance(a: Sequence[float], b: Sequence[float]) -> float:
    """How distinct a robot marker is from another colour: the smaller of the RGB distance
    and the distance at full brightness, so that a dark red counts as close to a red (a
    hue-based detector could not tell them apart)."""
    return min(color_distance(a, b), color_distance(_chroma(a), _chroma(b)))



def _marker_candidates() -> np.ndarray:
    """Vivid colours (largest channel 1, not washed out), the primaries and secondaries first."""
    first = [(1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 0), (0, 1, 1), (1, 0, 1),
             (1, 0.5, 0), (0.5, 0, 1), (0, 1, 0.5), (1, 0, 0.5), (0.5, 1, 0), (0, 0.5, 1)]
    grid = np.linspace(0.0, 1.0, 21)
    rest = []
    for r in grid:
        for g in grid:
            for b in grid:
                c = (float(r), float(g), float(b))
                if max(c) == 1.0 and min(c) <= 0.5:
                    rest.append(c)
    return np.array(first + rest, dtype=float)


_CANDIDATES = _marker_candidates()
_CANDIDATES_CHROMA = _CANDIDATES / _CANDIDATES.max(axis=1, keepdims=True)
_SATURATED = _CANDIDATES.min(axis=1) == 0.0


def _marker_dists(colors: Iterable[Sequence[float]]) -> np.ndarray:
    """For each candidate, its smallest ``marker_distance`` to ``colors`` (inf if none)."""
    best = np.full(len(_CANDIDATES), np.inf)
    for c in colors:
        c = np.asarray(c, dtype=float)
        m = c.max()
        ch = c / m if m > 1e-6 else c
        d = np.minimum(np.linalg.norm(_CANDIDATES - c, axis=1), np.linalg.norm(_CANDIDATES_CHROMA - ch, axis=1))
        best = np.minimum(best, d)
    return best


def _landmark_colors(cfg: FleetCfg) -> list[tuple[float, float, float]]:
    out = []
    for lm in cfg.world.landmarks:
        c = vec(getattr(lm, "color", None), 3) if lm is not None else None
        if c is not None:
            out.append(c)
    return out


def robot_marker_colors(cfg: FleetCfg) -> list[tuple[float, float, float]]:
    """Every robot's marker colour, in ``cfg.robots`` order (see ``robot_marker_color``)."""
    fixed = [(vec(r.marker_color, 3) if r is not None and r.marker_color is not None else None)
             for r in cfg.robots]
    d_lm = _marker_dists(_landmark_colors(cfg))          # per candidate: nearest landmark colour
    d_mk = _marker_dists([c for c in fixed if c is not None])  # ... nearest marker so far
    out = []
    for c in fixed:
        if c is None:
            # Greedy maximin over the candidates: the one farthest from every landmark colour
            # and every marker chosen so far (ties: the earlier candidate), among those at least
            # MARKER_COLOR_MIN_DIST from every landmark and MARKER_MARKER_MIN_DIST from every
            # marker. Fully saturated colours (pure hues, which any detector separates) are
            # preferred while one of them is MARKER_PREFERRED_DIST away. When no candidate is
            # feasible, the least bad one (``fleet check`` then reports it).
            score = np.minimum(d_lm, d_mk)
            feasible = (d_lm >= MARKER_COLOR_MIN_DIST) & (d_mk >= MARKER_MARKER_MIN_DIST)
            sat = np.where(_SATURATED & feasible, score, -np.inf)
            if sat.max() >= MARKER_PREFERRED_DIST:
                i = int(np.argmax(sat))
            elif feasible.any():
                i = int(np.argmax(np.where(feasible, score, -np.inf)))
            else:
                i = int(np.argmax(np.minimum(d_lm / MARKER_COLOR_MIN_DIST, d_mk / MARKER_MARKER_MIN_DIST)))
            c = tuple(float(x) for x in _CANDIDATES[i])
        d_mk = np.minimum(d_mk, _marker_dists([c]))
        out.append(c)
    return out


def robot_index(cfg: FleetCfg, name: str) -> int:
    """The index of robot ``name`` in ``cfg.robots``; ConfigError if there is none."""
    for i, r in enumerate(cfg.robots):
        if r is not None and r.name == name:
            return i
    names = ", ".join(r.name for r in cfg.robots if r is not None)
    raise ConfigError([("<fleet>", 1, "robots", f"no robot named {name!r} (robots: {names})")])


def robot_marker_color(cfg: FleetCfg, name: str) -> tuple[float, float, float]:
    """Robot ``name``'s marker colour: its ``marker_color``, else a default unique in the
    fleet and as far as possible (``marker_distance``) from every landmark colour and every
    other marker. Deterministic; ``fleet check`` reports when no default is at least
    ``MARKER_COLOR_MIN_DIST`` from the landmarks and ``MARKER_MARKER_MIN_DIST`` from the
    other markers."""
    return robot_marker_colors(cfg)[robot_index(cfg, name)]
