"""The fleet file schema: typed, frozen config objects with sensible defaults.

A file with only the contract's fields (shared/interfaces.md) is valid; every other
field has a default here. Loading (``load``), line numbers and the cross-field
checks live in this module too; ``fleet check`` reports every problem at once.

- ``load(path)`` / ``loads(text, filename)`` -> ``FleetCfg``: tomllib, then a strict walk over
  the schema (unknown keys rejected with a near-spelling suggestion, types checked field by
  field so that every problem is found), then the cross-field checks (``CHECKS``, one pure
  function per kind). Problems are ``(file, line, path, message)`` with 0-based paths
  (``robots[1].name``); the line is found in the TOML text (``locate_lines``). Any problem
  raises ``ConfigError(problems)``.
- Defaults that depend on the whole file are functions, the configs stay frozen:
  ``world_bounds``, ``robot_marker_color(s)``, ``robot_index``; ``ROBOT_RADIUS_M`` (Kobuki).
- No I/O but ``load`` reading its file.
"""

from __future__ import annotations

import difflib
import math
import os
import re
import tomllib
import typing
from collections.abc import Callable, Iterable, Sequence
from typing import Any

import msgspec
import numpy as np

from .errors import ConfigError
from .keys import is_valid_chunk


class _Cfg(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    pass


class SimCfg(_Cfg):
    seed: int = 7
    duration_s: float = 120.0
    physics_hz: float = 200.0           # fixed pybullet time step = 1 / physics_hz
    real_time_factor: float = 1.0       # 0 = as fast as the machine allows
    lockstep: bool = False              # advance only when every agent consumed its camera frames
    cmd_timeout_s: float = 0.5          # robots stop when cmd_vel stops arriving this long


class CameraCfg(_Cfg):
    enabled: bool = True
    width: int = 160
    height: int = 120
    hfov_deg: float = 57.0              # Kinect-like horizontal field of view
    rate_hz: float = 10.0
    depth_min_m: float = 0.5
    depth_max_m: float = 5.0
    mount_height_m: float = 0.30
    depth_noise_m: float = 0.005        # per-pixel depth noise sigma (scaled by range^2 / 4 m^2)


class OdometryCfg(_Cfg):
    rate_hz: float = 50.0
    # Wheel odometry noise, Probabilistic Robotics-style alphas on the measured twist:
    # sigma_v = alpha[0]*|v| + alpha[1]*|w|, sigma_w = alpha[2]*|v| + alpha[3]*|w| (per sample)
    alphas: list[float] = msgspec.field(default_factory=lambda: [0.05, 0.01, 0.02, 0.05])


class SensorsCfg(_Cfg):
    camera: CameraCfg = msgspec.field(default_factory=CameraCfg)
    odometry: OdometryCfg = msgspec.field(default_factory=OdometryCfg)


class WallCfg(_Cfg, rename={"from_": "from"}):
    from_: list[float]
    to: list[float]
    thickness_m: float = 0.1
    height_m: float = 0.6
    color: list[float] = msgspec.field(default_factory=lambda: [0.5, 0.5, 0.5])


class ObstacleCfg(_Cfg):
    center: list[float]
    size: list[float]
    height_m: float = 0.6
    color: list[float] = msgspec.field(default_factory=lambda: [0.35, 0.25, 0.2])


class LandmarkCfg(_Cfg):
    id: int
    color: list[float]
    position: list[float]
    radius_m: float = 0.10              # the ball
    height_m: float = 0.30              # height of the ball's centre (on a bar)


class WorldCfg(_Cfg):
    # [[xmin, ymin], [xmax, ymax]]; default: the walls' bounding box (or +-5 m without walls)
    bounds: list[list[float]] | None = None
    walls: list[WallCfg] = msgspec.field(default_factory=list)
    obstacles: list[ObstacleCfg] = msgspec.field(default_factory=list)
    landmarks: list[LandmarkCfg] = msgspec.field(default_factory=list)


class RobotCfg(_Cfg):
    name: str
    pose: list[float]                   # x m, y m, heading rad, world frame
    behavior: str = "waypoints"         # "waypoints" | "spin" | "wander" | "teleop"
    waypoints: list[list[float]] = msgspec.field(default_factory=list)
    marker_color: list[float] | None = None   # colour band for robot-to-robot sightings
    max_speed_mps: float = 0.3
    max_turn_rps: float = 1.5
    loop: bool = False                  # repeat the waypoints


class SlamCfg(_Cfg):
    initial_pose: str = "unknown"       # "unknown" | "known"
    max_active: int = 8                 # SEIF active landmarks kept after sparsification (see README: consistency study)
    recovery: str = "block"             # amortized state recovery strategy
    # Measurement noise of the detector: robot_agent/detect.py measured sigma 0.003-0.005 m
    # and 0.0005-0.0013 rad on rendered images (worst unoccluded 0.017 m, 0.0018 rad); these
    # defaults are 2-3x that, for partial occlusions; gross errors are gated.
    range_sigma_m: float = 0.01
    bearing_sigma_rad: float = 0.004
    # Motion noise: "odometry" derives it from sensors.odometry (alphas and rate, the
    # simulator's wheel odometry model); "velocity" uses motion_alphas (PR Table 5.3)
    motion_noise: str = "odometry"
    motion_alphas: list[float] = msgspec.field(default_factory=lambda: [0.1, 0.02, 0.05, 0.1])
    map_rate_hz: float = 2.0


class NetworkCfg(_Cfg):
    mode: str = "peer"                  # "peer" | "client"
    listen: list[str] = msgspec.field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    connect: list[str] = msgspec.field(default_factory=list)
    multicast: bool = False


class SecurityCfg(_Cfg):
    mode: str = "none"                  # "none" | "mtls": every link mutual TLS, identities by certificate
    dir: str = "secrets"                # relative to the fleet file: ca.pem, <identity>.pem, <identity>.key


class FleetCfg(_Cfg):
    sim: SimCfg = msgspec.field(default_factory=SimCfg)
    world: WorldCfg = msgspec.field(default_factory=WorldCfg)
    robots: list[RobotCfg] = msgspec.field(default_factory=list)
    sensors: SensorsCfg = msgspec.field(default_factory=SensorsCfg)
    slam: SlamCfg = msgspec.field(default_factory=SlamCfg)
    network: NetworkCfg = msgspec.field(default_factory=NetworkCfg)
    security: SecurityCfg = msgspec.field(default_factory=SecurityCfg)


# ---------------------------------------------------------------------------
# Constants shared with the simulator and the checks
# ---------------------------------------------------------------------------

ROBOT_RADIUS_M = 0.177                  # Kobuki base radius (TurtleBot2); diameter 0.354 m
DEFAULT_HALF_EXTENT_M = 5.0             # world bounds without walls or explicit bounds: +-5 m
LANDMARK_COLOR_MIN_DIST = 0.1           # two landmark colours closer than this (RGB) are duplicates
MARKER_COLOR_MIN_DIST = 0.3             # marker vs landmark colour, see marker_distance
MARKER_MARKER_MIN_DIST = 0.15           # marker vs marker (room for 20+ robots)
MARKER_PREFERRED_DIST = 0.45            # default markers stay pure hues while this far from the rest

BEHAVIORS = ("waypoints", "spin", "wander", "teleop")
INITIAL_POSES = ("known", "unknown")
NETWORK_MODES = ("peer", "client")
MOTION_NOISE_MODELS = ("odometry", "velocity")
RECOVERY_STRATEGIES = ("block", "gauss_seidel", "cg", "exact")
SECURITY_MODES = ("none", "mtls")
SERVICE_IDENTITIES = ("sim", "operator", "observer", "router")   # identities besides the robots (fleetlib.security)

Problem = tuple[str, int, str, str]     # (file, line, path, message)
PathProblem = tuple[str, str]           # (path, message) before line numbers are attached


# ---------------------------------------------------------------------------
# Line locator: TOML path (0-based indices, ``robots[1].name``) -> line number
# ---------------------------------------------------------------------------

_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")


class _Locator:
    """Maps every table header, key and array element of a TOML text to its line.

    The text has already been parsed by tomllib, so this scanner can be lenient: it only
    needs to know where keys, headers and array elements start.
    """

    def __init__(self, text: str):
        self.text = text
        self.pos = 0
        self.line = 1
        self.lines: dict[str, int] = {}
        self._aot_last: dict[str, int] = {}   # array-of-tables path -> index of its last table
        try:
            self._document()
        except (IndexError, ValueError):  # pragma: no cover - the text was valid TOML
            pass

    # -- lookup ---------------------------------------------------------------
    def line_of(self, path: str) -> int:
        """The line of ``path``, else of its nearest enclosing key or table, else 1."""
        while path:
            if path in self.lines:
                return self.lines[path]
            stripped = re.sub(r"(\.[^.\[\]]+|\[\d+\])$", "", path)
            if stripped == path:
                break
            path = stripped
        return 1

    # -- scanning -------------------------------------------------------------
    def _peek(self, n: int = 1) -> str:
        return self.text[self.pos:self.pos + n]

    def _advance(self, n: int = 1) -> None:
        chunk = self.text[self.pos:self.pos + n]
        self.line += chunk.count("\n")
        self.pos += n

    def _record(self, path: str) -> None:
        self.lines.setdefault(path, self.line)

    def _skip(self, newlines: bool) -> None:
        while self.pos < len(self.text):
            c = self.text[self.pos]
            if c in " \t\r" or (newlines and c == "\n"):
                self._advance()
            elif c == "#":
                end = self.text.find("\n", self.pos)
                self._advance((len(self.text) if end < 0 else end) - self.pos)
            else:
                return

    def _string(self) -> str:
        q = self._peek()
        if self._peek(3) == q * 3:
            end = self.text.find(q * 3, self.pos + 3)
            while end >= 0 and self.text[end + 3:end + 4] == q:   # """a"""" style endings
                end += 1
            body = self.text[self.pos + 3:end]
            self._advance(end + 3 - self.pos)
            return body
        i = self.pos + 1
        while self.text[i] != q:
            i += 2 if (q == '"' and self.text[i] == "\\") else 1
        body = self.text[self.pos + 1:i]
        self._advance(i + 1 - self.pos)
        return body

    def _key(self) -> list[str]:
        parts = []
        while True:
            self._skip(False)
            if self._peek() in ("'", '"'):
                parts.append(self._string())
            else:
                m = _BARE_KEY.match(self.text, self.pos)
                if not m:
                    raise ValueError("bad key")
                parts.append(m.group(0))
                self._advance(m.end() - self.pos)
            self._skip(False)
            if self._peek() != ".":
                return parts
            self._advance()

    def _resolve(self, base: str, parts: list[str]) -> str:
        path = base
        for part in parts:
            path = f"{path}.{part}" if path else part
            self._record(path)
            if path in self._aot_last:
                path = f"{path}[{self._aot_last[path]}]"
        return path

    def _document(self) -> None:
        table = ""
        while True:
            self._skip(True)
            if self.pos >= len(self.text):
                return
            if self._peek(2) == "[[":
                self._advance(2)
                parts = self._key()
                parent = self._resolve("", parts[:-1])
                full = f"{parent}.{parts[-1]}" if parent else parts[-1]
                self._record(full)
                idx = self._aot_last.get(full, -1) + 1
                self._aot_last[full] = idx
                table = f"{full}[{idx}]"
                self._record(table)
                self._advance(2)
            elif self._peek() == "[":
                self._advance()
                table = self._resolve("", self._key())
                self._record(table)
                self._advance()
            else:
                path = self._resolve(table, self._key())
                self._skip(False)
                self._advance()  # '='
                self._value(path)

    def _value(self, path: str) -> None:
        self._skip(False)
        c = self._peek()
        if c == "[":
            self._advance()
            i = 0
            while True:
                self._skip(True)
                if self._peek() == "]":
                    self._advance()
                    return
                self._record(f"{path}[{i}]")
                self._value(f"{path}[{i}]")
                self._skip(True)
                if self._peek() == ",":
                    self._advance()
                    i += 1
        elif c == "{":
            self._advance()
            while True:
                self._skip(False)
                if self._peek() == "}":
                    self._advance()
                    return
                sub = self._resolve(path, self._key())
                self._skip(False)
                self._advance()  # '='
                self._value(sub)
                self._skip(False)
                if self._peek() == ",":
                    self._advance()
        elif c in ("'", '"'):
            self._string()
        else:
            m = re.compile(r"[^,\]\}#\n]*").match(self.text, self.pos)
            self._advance(m.end() - self.pos)


def locate_lines(text: str) -> dict[str, int]:
    """Every TOML path of ``text`` (``robots[1].pose``, ``world.landmarks[2]``) -> its line."""
    return dict(_Locator(text).lines)


# ---------------------------------------------------------------------------
# Decoding: a strict walk over the schema that collects every problem
# ---------------------------------------------------------------------------

_BAD = object()


def _join(base: str, key: str) -> str:
    return f"{base}.{key}" if base else key


def _struct_of_list(tp: Any) -> type | None:
    if typing.get_origin(tp) is list:
        (arg,) = typing.get_args(tp)
        if isinstance(arg, type) and issubclass(arg, msgspec.Struct):
            return arg
    return None


def _type_name(value: Any) -> str:
    return {dict: "table", list: "array", str: "string", bool: "boolean", int: "integer",
            float: "float"}.get(type(value), type(value).__name__)


def _decode(value: Any, tp: Any, path: str, problems: list[PathProblem]) -> Any:
    """Decode ``value`` into ``tp``; on problems append them and return ``_BAD``."""
    if isinstance(tp, type) and issubclass(tp, msgspec.Struct):
        if not isinstance(value, dict):
            problems.append((path, f"expected a table, got {_type_name(value)}"))
            return _BAD
        fields = {f.encode_name: f for f in msgspec.structs.fields(tp)}
        kwargs: dict[str, Any] = {}
        for key, sub in value.items():
            sub_path = _join(path, key)
            field = fields.get(key)
            if field is None:
                near = difflib.get_close_matches(key, list(fields), n=1, cutoff=0.6)
                hint = f" (did you mean {near[0]!r}?)" if near else ""
                allowed = ", ".join(fields)
                problems.append((sub_path, f"unknown key {key!r}{hint}; allowed keys: {allowed}"))
                continue
            decoded = _decode(sub, field.type, sub_path, problems)
            if decoded is not _BAD:
                kwargs[field.name] = decoded
            elif field.required:
                kwargs[field.name] = None       # the cross checks skip what they cannot read
        for key, field in fields.items():
            if field.required and key not in value:
                problems.append((path or key, f"missing required key {key!r}"))
                kwargs[field.name] = None
        return tp(**kwargs)
    elem = _struct_of_list(tp)
    if elem is not None:
        if not isinstance(value, list):
            problems.append((path, f"expected an array of tables, got {_type_name(value)}"))
            return _BAD
        out = [_decode(v, elem, f"{path}[{i}]", problems) for i, v in enumerate(value)]
        return [None if v is _BAD else v for v in out]
    try:
        return msgspec.convert(value, tp)
    except msgspec.ValidationError as e:
        m = re.match(r"^(.*?)(?: - at `\$(.*)`)?$", str(e))
        msg, suffix = (m.group(1), m.group(2) or "") if m else (str(e), "")
        words = {"str": "string", "int": "integer", "bool": "boolean", "float": "number", "array": "array",
                 "object": "table", "null": "nothing"}
        msg = re.sub(r"`([^`]*)`", lambda g: words.get(g.group(1), g.group(1)), msg)
        msg = msg.replace("Expected", "expected", 1).replace(" | nothing", "")
        problems.append((path + suffix, msg))
        return _BAD


# ---------------------------------------------------------------------------
# Small geometry and colour helpers (pure)
# ---------------------------------------------------------------------------

def _num(v: Any) -> float | None:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        return None
    return float(v)


def _vec(v: Any, n: int) -> tuple[float, ...] | None:
    """``v`` as a tuple of ``n`` finite floats, else None."""
    if not isinstance(v, (list, tuple)) or len(v) != n:
        return None
    out = tuple(_num(x) for x in v)
    return None if any(x is None for x in out) else out  # type: ignore[return-value]


def _seg_point_dist(p: tuple[float, float], a: tuple[float, float], b: tuple[float, float]) -> float:
    ax, ay = a
    dx, dy = b[0] - ax, b[1] - ay
    L2 = dx * dx + dy * dy
    t = 0.0 if L2 == 0 else max(0.0, min(1.0, ((p[0] - ax) * dx + (p[1] - ay) * dy) / L2))
    return math.hypot(p[0] - (ax + t * dx), p[1] - (ay + t * dy))


def _box_point_dist(p: tuple[float, float], center: tuple[float, float], size: tuple[float, float]) -> float:
    """Distance from ``p`` to an axis-aligned box (0 inside)."""
    qx = max(abs(p[0] - center[0]) - size[0] / 2, 0.0)
    qy = max(abs(p[1] - center[1]) - size[1] / 2, 0.0)
    return math.hypot(qx, qy)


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


# ---------------------------------------------------------------------------
# Defaults that depend on the whole file
# ---------------------------------------------------------------------------

def world_bounds(cfg: FleetCfg) -> tuple[tuple[float, float], tuple[float, float]]:
    """((xmin, ymin), (xmax, ymax)): the explicit bounds, else the walls' bounding box
    (including their thickness), else +-5 m (also when the walls span less than 1 m in x
    or y, e.g. a single straight wall: then +-5 m grown to hold the walls)."""
    b = cfg.world.bounds
    if b is not None and isinstance(b, list) and len(b) == 2 and _vec(b[0], 2) and _vec(b[1], 2):
        return (float(b[0][0]), float(b[0][1])), (float(b[1][0]), float(b[1][1]))
    pts = []
    for w in cfg.world.walls:
        if w is None:
            continue
        a, c = _vec(w.from_, 2), _vec(w.to, 2)
        t = (_num(w.thickness_m) or 0.0) / 2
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
        c = _vec(getattr(lm, "color", None), 3) if lm is not None else None
        if c is not None:
            out.append(c)
    return out


def robot_marker_colors(cfg: FleetCfg) -> list[tuple[float, float, float]]:
    """Every robot's marker colour, in ``cfg.robots`` order (see ``robot_marker_color``)."""
    fixed = [(_vec(r.marker_color, 3) if r is not None and r.marker_color is not None else None)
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


# ---------------------------------------------------------------------------
# Checks: pure functions over a (possibly partially decoded) config, one per kind.
# Each returns [(path, message)]; values that did not decode are None and skipped.
# ---------------------------------------------------------------------------

def _pos(v): return v > 0, "must be > 0"
def _nonneg(v): return v >= 0, "must be >= 0"
def _fov(v): return 0 < v < 180, "must be in (0, 180) degrees"
def _count(v): return v >= 1, "must be >= 1"


_SCALAR_RULES: dict[tuple[type, str], Callable[[float], tuple[bool, str]]] = {
    (SimCfg, "duration_s"): _pos, (SimCfg, "physics_hz"): _pos, (SimCfg, "real_time_factor"): _nonneg,
    (SimCfg, "cmd_timeout_s"): _pos,
    (CameraCfg, "width"): _count, (CameraCfg, "height"): _count, (CameraCfg, "hfov_deg"): _fov,
    (CameraCfg, "rate_hz"): _pos, (CameraCfg, "depth_min_m"): _pos, (CameraCfg, "depth_max_m"): _pos,
    (CameraCfg, "mount_height_m"): _pos, (CameraCfg, "depth_noise_m"): _nonneg,
    (OdometryCfg, "rate_hz"): _pos,
    (WallCfg, "thickness_m"): _pos, (WallCfg, "height_m"): _pos,
    (ObstacleCfg, "height_m"): _pos,
    (LandmarkCfg, "radius_m"): _pos, (LandmarkCfg, "height_m"): _pos,
    (RobotCfg, "max_speed_mps"): _pos, (RobotCfg, "max_turn_rps"): _pos,
    (SlamCfg, "max_active"): _count, (SlamCfg, "range_sigma_m"): _pos, (SlamCfg, "bearing_sigma_rad"): _pos,
    (SlamCfg, "map_rate_hz"): _pos,
}

# (class, field) -> (length, element rule or None, what it is)
_VECTOR_RULES: dict[tuple[type, str], tuple[int, Any, str]] = {
    (WallCfg, "from_"): (2, None, "a position [x, y]"), (WallCfg, "to"): (2, None, "a position [x, y]"),
    (ObstacleCfg, "center"): (2, None, "a position [x, y]"), (ObstacleCfg, "size"): (2, _pos, "a size [sx, sy]"),
    (LandmarkCfg, "position"): (2, None, "a position [x, y]"),
    (RobotCfg, "pose"): (3, None, "a pose [x, y, heading]"),
    (OdometryCfg, "alphas"): (4, _nonneg, "4 noise alphas"), (SlamCfg, "motion_alphas"): (4, _nonneg, "4 noise alphas"),
}
_COLOR_FIELDS = {(WallCfg, "color"), (ObstacleCfg, "color"), (LandmarkCfg, "color"), (RobotCfg, "marker_color")}


def _walk(obj: Any, path: str) -> Iterable[tuple[type, str, str, Any]]:
    """(class, field name, path, value) for every field of every Struct under ``obj``."""
    if isinstance(obj, msgspec.Struct):
        for f in msgspec.structs.fields(type(obj)):
            v = getattr(obj, f.name)
            sub = _join(path, f.encode_name)
            yield type(obj), f.name, sub, v
            if isinstance(v, (msgspec.Struct, list)):
                yield from _walk(v, sub)
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            if isinstance(v, msgspec.Struct):
                yield from _walk(v, f"{path}[{i}]")


def check_ranges(cfg: FleetCfg) -> list[PathProblem]:
    """Finite numbers, positive sizes/rates/sigmas, vector lengths, colours in [0,1]^3, bounds."""
    out: list[PathProblem] = []
    for cls, name, path, v in _walk(cfg, ""):
        if v is None:
            continue
        if isinstance(v, float) and not math.isfinite(v):
            out.append((path, f"must be a finite number, got {v}"))
            continue
        rule = _SCALAR_RULES.get((cls, name))
        if rule is not None and isinstance(v, (int, float)):
            ok, msg = rule(v)
            if not ok:
                out.append((path, f"{msg}, got {v}"))
        if (cls, name) in _VECTOR_RULES:
            n, elem_rule, what = _VECTOR_RULES[(cls, name)]
            if _vec(v, n) is None:
                out.append((path, f"must be {what} ({n} finite numbers), got {v}"))
            elif elem_rule is not None:
                for i, x in enumerate(v):
                    ok, msg = elem_rule(x)
                    if not ok:
                        out.append((f"{path}[{i}]", f"{msg}, got {x}"))
        if (cls, name) in _COLOR_FIELDS:
            c = _vec(v, 3)
            if c is None or not all(0.0 <= x <= 1.0 for x in c):
                out.append((path, f"must be an RGB colour [r, g, b] with each channel in [0, 1], got {v}"))
        if (cls, name) == (RobotCfg, "waypoints"):
            for i, w in enumerate(v):
                if _vec(w, 2) is None:
                    out.append((f"{path}[{i}]", f"must be a position [x, y] (2 finite numbers), got {w}"))
        if (cls, name) == (WorldCfg, "bounds"):
            ok = isinstance(v, list) and len(v) == 2 and _vec(v[0], 2) and _vec(v[1], 2)
            if not ok:
                out.append((path, f"must be [[xmin, ymin], [xmax, ymax]], got {v}"))
            elif not (v[0][0] < v[1][0] and v[0][1] < v[1][1]):
                out.append((path, f"must have xmin < xmax and ymin < ymax, got {v}"))
    cam = cfg.sensors.camera
    lo, hi = _num(cam.depth_min_m), _num(cam.depth_max_m)
    if lo is not None and hi is not None and lo > 0 and hi <= lo:
        out.append(("sensors.camera.depth_max_m", f"must be > depth_min_m ({lo}), got {hi}"))
    for i, w in enumerate(cfg.world.walls):
        if w is not None and _vec(w.from_, 2) and _vec(w.from_, 2) == _vec(w.to, 2):
            out.append((f"world.walls[{i}].to", "a wall needs two distinct end points"))
    if not cfg.robots:
        out.append(("robots", "the fleet has no robots (add a [[robots]] table with name and pose)"))
    return out


def check_enums(cfg: FleetCfg) -> list[PathProblem]:
    """behavior, slam.initial_pose and network.mode take one of a few words."""
    out: list[PathProblem] = []

    def one(path: str, v: Any, allowed: Sequence[str]) -> None:
        if v is not None and v not in allowed:
            near = difflib.get_close_matches(str(v), allowed, n=1)
            hint = f" (did you mean {near[0]!r}?)" if near else ""
            out.append((path, f"must be one of {', '.join(map(repr, allowed))}, got {v!r}{hint}"))

    for i, r in enumerate(cfg.robots):
        if r is not None:
            one(f"robots[{i}].behavior", r.behavior, BEHAVIORS)
    one("slam.initial_pose", cfg.slam.initial_pose, INITIAL_POSES)
    one("network.mode", cfg.network.mode, NETWORK_MODES)
    one("slam.motion_noise", cfg.slam.motion_noise, MOTION_NOISE_MODELS)
    one("slam.recovery", cfg.slam.recovery, RECOVERY_STRATEGIES)
    for i, ep in enumerate(cfg.network.listen):
        if not re.match(r"^[a-z0-9]+/.+", ep):
            out.append((f"network.listen[{i}]", f"must be a Zenoh endpoint like 'tcp/127.0.0.1:7447', got {ep!r}"))
    for i, ep in enumerate(cfg.network.connect):
        if not re.match(r"^[a-z0-9]+/.+", ep):
            out.append((f"network.connect[{i}]", f"must be a Zenoh endpoint like 'tcp/127.0.0.1:7447', got {ep!r}"))
    return out


def check_robot_names(cfg: FleetCfg) -> list[PathProblem]:
    """Names are single key chunks and unique in the fleet."""
    out: list[PathProblem] = []
    seen: dict[str, int] = {}
    for i, r in enumerate(cfg.robots):
        if r is None or r.name is None:
            continue
        if not is_valid_chunk(r.name):
            out.append((f"robots[{i}].name", f"{r.name!r} is not a single key chunk "
                        "(use only letters, digits, '_' or '-')"))
        if r.name in seen:
            out.append((f"robots[{i}].name", f"duplicate robot name {r.name!r} (also robots[{seen[r.name]}])"))
        else:
            seen[r.name] = i
    return out


def _poses(cfg: FleetCfg) -> list[tuple[int, RobotCfg, tuple[float, ...]]]:
    out = []
    for i, r in enumerate(cfg.robots):
        p = _vec(r.pose, 3) if r is not None else None
        if p is not None:
            out.append((i, r, p))
    return out


def check_robot_overlap(cfg: FleetCfg) -> list[PathProblem]:
    """Start positions at least one robot diameter apart."""
    out: list[PathProblem] = []
    poses = _poses(cfg)
    d_min = 2 * ROBOT_RADIUS_M
    for a in range(len(poses)):
        for b in range(a):
            (i, ri, pi), (j, rj, pj) = poses[a], poses[b]
            d = math.hypot(pi[0] - pj[0], pi[1] - pj[1])
            if d < d_min:
                what = "same start position as" if d < 1e-9 else f"overlaps (centres {d:.3f} m apart, < {d_min:.3f} m)"
                out.append((f"robots[{i}].pose", f"{what} robots[{j}] ({rj.name!r})"))
    return out


def _blocked(cfg: FleetCfg, p: tuple[float, float], inflate_m: float) -> str | None:
    """What ``p`` (a disc of radius ``inflate_m``) is inside, or None."""
    for k, w in enumerate(cfg.world.walls):
        a, b, t = (_vec(w.from_, 2), _vec(w.to, 2), _num(w.thickness_m)) if w is not None else (None, None, None)
        if a and b and t is not None and _seg_point_dist(p, a, b) < t / 2 + inflate_m:
            return f"world.walls[{k}]"
    for k, o in enumerate(cfg.world.obstacles):
        c, s = (_vec(o.center, 2), _vec(o.size, 2)) if o is not None else (None, None)
        if c and s and min(s) > 0:
            d = _box_point_dist(p, c, s)
            if d == 0.0 or d < inflate_m:
                return f"world.obstacles[{k}]"
    return None


def _outside(cfg: FleetCfg, p: tuple[float, float], margin_m: float) -> bool:
    (x0, y0), (x1, y1) = world_bounds(cfg)
    return not (x0 + margin_m <= p[0] <= x1 - margin_m and y0 + margin_m <= p[1] <= y1 - margin_m)


def check_inside_world(cfg: FleetCfg) -> list[PathProblem]:
    """Robots, waypoints (discs of the robot radius) and landmarks (balls) lie inside the
    world bounds and not inside (or touching) a wall, an obstacle or, for robots, a landmark."""
    out: list[PathProblem] = []
    (x0, y0), (x1, y1) = world_bounds(cfg)
    bounds_txt = f"[{x0:g}, {x1:g}] x [{y0:g}, {y1:g}]"
    balls = []
    for k, lm in enumerate(cfg.world.landmarks):
        p = _vec(lm.position, 2) if lm is not None else None
        rad = _num(lm.radius_m) if lm is not None else None
        if p is None or rad is None or rad <= 0:
            continue
        balls.append((k, p, rad))
        if _outside(cfg, p, rad):
            out.append((f"world.landmarks[{k}].position", f"{list(p)} is outside the world bounds {bounds_txt}"))
        elif (hit := _blocked(cfg, p, rad)) is not None:
            out.append((f"world.landmarks[{k}].position", f"{list(p)} is inside {hit} (ball radius {rad:g} m)"))

    def robot_disc(path: str, p: tuple[float, float], what: str) -> None:
        if _outside(cfg, p, ROBOT_RADIUS_M):
            out.append((path, f"{what} {list(p)} is outside the world bounds {bounds_txt} "
                        f"(robot radius {ROBOT_RADIUS_M} m)"))
            return
        hit = _blocked(cfg, p, ROBOT_RADIUS_M)
        if hit is not None:
            out.append((path, f"{what} {list(p)} is inside {hit} (robot radius {ROBOT_RADIUS_M} m)"))
            return
        for k, q, rad in balls:
            if math.dist(p, q) < ROBOT_RADIUS_M + rad:
                out.append((path, f"{what} {list(p)} collides with world.landmarks[{k}]"))
                return

    for i, r in enumerate(cfg.robots):
        if r is None:
            continue
        pose = _vec(r.pose, 3)
        if pose is not None:
            robot_disc(f"robots[{i}].pose", pose[:2], "start position")
        for j, w in enumerate(r.waypoints or []):
            q = _vec(w, 2)
            if q is not None:
                robot_disc(f"robots[{i}].waypoints[{j}]", q, "waypoint")
    return out


def check_landmark_ids(cfg: FleetCfg) -> list[PathProblem]:
    """Landmark ids are unique (the id is the landmark's identity in every map)."""
    out: list[PathProblem] = []
    ids: dict[int, int] = {}
    for k, lm in enumerate(cfg.world.landmarks):
        if lm is None or not isinstance(lm.id, int):
            continue
        if lm.id in ids:
            out.append((f"world.landmarks[{k}].id", f"duplicate landmark id {lm.id} (also world.landmarks[{ids[lm.id]}])"))
        else:
            ids[lm.id] = k
    return out


def check_landmark_colors(cfg: FleetCfg) -> list[PathProblem]:
    """Landmark colours (their signatures) are not near-identical (RGB distance >=
    ``LANDMARK_COLOR_MIN_DIST``)."""
    out: list[PathProblem] = []
    colors: list[tuple[int, tuple[float, ...]]] = []
    for k, lm in enumerate(cfg.world.landmarks):
        c = _vec(lm.color, 3) if lm is not None else None
        if c is None:
            continue
        for k2, c2 in colors:
            d = color_distance(c, c2)
            if d < LANDMARK_COLOR_MIN_DIST:
                out.append((f"world.landmarks[{k}].color", f"colour {list(c)} is the same as world.landmarks[{k2}]'s "
                            f"{list(c2)} (RGB distance {d:.3f} < {LANDMARK_COLOR_MIN_DIST}): colour is the signature"))
                break
        colors.append((k, c))
    return out


def check_marker_colors(cfg: FleetCfg) -> list[PathProblem]:
    """Robot markers (explicit or default) clearly distinct from every landmark colour
    (``marker_distance`` >= ``MARKER_COLOR_MIN_DIST``) and unique in the fleet
    (>= ``MARKER_MARKER_MIN_DIST`` from every other marker)."""
    out: list[PathProblem] = []
    if any(r is None for r in cfg.robots):
        return out
    markers = robot_marker_colors(cfg)
    lms = [(k, _vec(lm.color, 3)) for k, lm in enumerate(cfg.world.landmarks) if lm is not None]
    for i, (r, c) in enumerate(zip(cfg.robots, markers)):
        explicit = r.marker_color is not None
        path = f"robots[{i}].marker_color" if explicit else f"robots[{i}]"
        if c is None:
            continue
        how = "marker_color" if explicit else "default marker colour"
        for k, lc in lms:
            if lc is not None and marker_distance(c, lc) < MARKER_COLOR_MIN_DIST:
                fix = "" if explicit else "; the landmark colours leave no clearly distinct default, set marker_color"
                out.append((path, f"{how} {[round(x, 3) for x in c]} is too close to world.landmarks[{k}].color "
                            f"{list(lc)} (distance {marker_distance(c, lc):.3f} < {MARKER_COLOR_MIN_DIST}){fix}"))
                break
        for j in range(i):
            cj = markers[j]
            if cj is not None and marker_distance(c, cj) < MARKER_MARKER_MIN_DIST:
                out.append((path, f"{how} {[round(x, 3) for x in c]} is too close to robots[{j}]'s marker "
                            f"{[round(x, 3) for x in cj]} (distance {marker_distance(c, cj):.3f} < "
                            f"{MARKER_MARKER_MIN_DIST})"))
                break
    return out


def check_security(cfg: FleetCfg) -> list[PathProblem]:
    """security.mode is a known word; with "mtls" robot names are not the other identities'
    names and the fleet file's endpoints are tcp/ or tls/ (tcp/ ones are served as tls/)."""
    out: list[PathProblem] = []
    sec = cfg.security
    if sec.mode not in SECURITY_MODES:
        near = difflib.get_close_matches(str(sec.mode), SECURITY_MODES, n=1)
        hint = f" (did you mean {near[0]!r}?)" if near else ""
        out.append(("security.mode", f"must be one of {', '.join(map(repr, SECURITY_MODES))}, got {sec.mode!r}{hint}"))
    if not str(sec.dir).strip():
        out.append(("security.dir", "must name a directory (default \"secrets\", relative to the fleet file)"))
    if sec.mode != "mtls":
        return out
    for i, r in enumerate(cfg.robots):
        if r is not None and r.name in SERVICE_IDENTITIES:
            out.append((f"robots[{i}].name", f"{r.name!r} is an identity of its own with security.mode = \"mtls\" "
                        f"({', '.join(SERVICE_IDENTITIES)}): rename the robot"))
    for field_name in ("listen", "connect"):
        for i, ep in enumerate(getattr(cfg.network, field_name)):
            if not (ep.startswith("tls/") or ep.startswith("tcp/")):
                out.append((f"network.{field_name}[{i}]", f"with security.mode = \"mtls\" every link is TLS: "
                            f"use a tls/ endpoint, got {ep!r}"))
    return out


CHECKS: tuple[Callable[[FleetCfg], list[PathProblem]], ...] = (
    check_ranges, check_enums, check_robot_names, check_robot_overlap, check_inside_world,
    check_landmark_ids, check_landmark_colors, check_marker_colors, check_security,
)


def check(cfg: FleetCfg) -> list[PathProblem]:
    """Every cross-field problem of a decoded config, as (path, message)."""
    out: list[PathProblem] = []
    for fn in CHECKS:
        out.extend(fn(cfg))
    return out


# ---------------------------------------------------------------------------
# Loading
# ---------------------------------------------------------------------------

def loads(text: str, filename: str = "<string>") -> FleetCfg:
    """Parse, decode and check a fleet file's text; ConfigError with every problem."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        m = re.search(r"at line (\d+)", str(e))
        line = int(m.group(1)) if m else max(1, text.count("\n") + (0 if text.endswith("\n") else 1))
        msg = re.sub(r"\s*\(at (line \d+, column \d+|end of document)\)", "", str(e))
        raise ConfigError([(filename, line, "toml", f"TOML syntax error: {msg}")]) from None
    found: list[PathProblem] = []
    partial = _decode(data, FleetCfg, "", found)
    if partial is not _BAD:
        found.extend(check(partial))
    if found:
        loc = _Locator(text)
        problems = [(filename, loc.line_of(p), p, m) for p, m in found]
        problems.sort(key=lambda t: t[1])
        raise ConfigError(problems)
    return msgspec.convert(data, FleetCfg)


def load(path: str | os.PathLike[str]) -> FleetCfg:
    """Read, decode and check a fleet file; ConfigError with every problem."""
    name = os.fspath(path)
    try:
        with open(name, "rb") as f:
            raw = f.read()
    except OSError as e:
        raise ConfigError([(name, 1, "file", f"cannot read the fleet file: {e.strerror or e}")]) from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ConfigError([(name, 1, "file", f"not UTF-8 text: {e}")]) from None
    return loads(text, filename=name)
