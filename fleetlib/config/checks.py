"""The cross-field checks of a fleet file: pure functions over a (possibly partially decoded)
config, one per kind. Each returns [(path, message)]; values that did not decode are None
and skipped. ``check`` runs them all (``CHECKS``)."""

from __future__ import annotations

import difflib
import math
import re
from collections.abc import Callable, Iterable, Sequence
from typing import Any

import msgspec

from fleetlib.constants import (
    BEHAVIORS,
    INITIAL_POSES,
    MOTION_NOISE_MODELS,
    NETWORK_MODES,
    RECOVERY_STRATEGIES,
    ROBOT_RADIUS_M,
    SECURITY_MODES,
    SERVICE_IDENTITIES,
)
from fleetlib.keys import is_valid_chunk

from .colors import (
    LANDMARK_COLOR_MIN_DIST,
    MARKER_COLOR_MIN_DIST,
    MARKER_MARKER_MIN_DIST,
    color_distance,
    marker_distance,
    robot_marker_colors,
)
from .decode import join_path
from .geometry import box_point_dist, num, seg_point_dist, vec, world_bounds
from .schema import (
    CameraCfg,
    FleetCfg,
    LandmarkCfg,
    ObstacleCfg,
    OdometryCfg,
    PathProblem,
    RobotCfg,
    SimCfg,
    SlamCfg,
    WallCfg,
    WorldCfg,
)

def _pos(v): return v > 0, "must be > 0"
def _nonneg(v): return v >= 0, "must be >= 0"
def _fov(v): return 0 < v < 180, "must be in (0, 180) degrees"
def _count(v): return v >= 1, "must be >= 1"
def _budget(v): return 0 <= v <= 1, "must be in [0, 1] (a share of one core; 0: no limit)"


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
    (SlamCfg, "map_rate_hz"): _pos, (SlamCfg, "merge_period_s"): _nonneg, (SlamCfg, "merge_refresh_s"): _nonneg, (SlamCfg, "merge_cpu_budget"): _budget, (SlamCfg, "merge_scale_sd"): _nonneg, (SlamCfg, "gate_chi2"): _pos, (SlamCfg, "relocalise_after"): _nonneg,
}

# (class, field) -> (length, element rule or None, what it is)
_VECTOR_RULES: dict[tuple[type, str], tuple[int, Any, str]] = {
    (WallCfg, "from_"): (2, None, "a position [x, y]"), (WallCfg, "to"): (2, None, "a position [x, y]"),
    (ObstacleCfg, "center"): (2, None, "a position [x, y]"), (ObstacleCfg, "size"): (2, _pos, "a size [sx, sy]"),
    (LandmarkCfg, "position"): (2, None, "a position [x, y]"),
    (RobotCfg, "pose"): (3, None, "a pose [x, y, heading]"),
    (OdometryCfg, "alphas"): (4, _nonneg, "4 noise alphas"), (SlamCfg, "motion_alphas"): (4, _nonneg, "4 noise alphas"),
    (SlamCfg, "motion_density"): (3, _nonneg, "3 noise densities [m/sqrt(s), rad/sqrt(s), m/sqrt(s)]"),
    (SlamCfg, "relocalise_sigma"): (2, _pos, "[sigma_xy m, sigma_theta rad]"),
    (SlamCfg, "odometry_scale"): (2, _pos, "[forward, turn] odometry scale factors"),
}
_COLOR_FIELDS = {(WallCfg, "color"), (ObstacleCfg, "color"), (LandmarkCfg, "color"), (RobotCfg, "marker_color")}


def _walk(obj: Any, path: str) -> Iterable[tuple[type, str, str, Any]]:
    """(class, field name, path, value) for every field of every Struct under ``obj``."""
    if isinstance(obj, msgspec.Struct):
        for f in msgspec.structs.fields(type(obj)):
            v = getattr(obj, f.name)
            sub = join_path(path, f.encode_name)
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
            if vec(v, n) is None:
                out.append((path, f"must be {what} ({n} finite numbers), got {v}"))
            elif elem_rule is not None:
                for i, x in enumerate(v):
                    ok, msg = elem_rule(x)
                    if not ok:
                        out.append((f"{path}[{i}]", f"{msg}, got {x}"))
        if (cls, name) in _COLOR_FIELDS:
            c = vec(v, 3)
            if c is None or not all(0.0 <= x <= 1.0 for x in c):
                out.append((path, f"must be an RGB colour [r, g, b] with each channel in [0, 1], got {v}"))
        if (cls, name) == (RobotCfg, "waypoints"):
            for i, w in enumerate(v):
                if vec(w, 2) is None:
                    out.append((f"{path}[{i}]", f"must be a position [x, y] (2 finite numbers), got {w}"))
        if (cls, name) == (WorldCfg, "bounds"):
            ok = isinstance(v, list) and len(v) == 2 and vec(v[0], 2) and vec(v[1], 2)
            if not ok:
                out.append((path, f"must be [[xmin, ymin], [xmax, ymax]], got {v}"))
            elif not (v[0][0] < v[1][0] and v[0][1] < v[1][1]):
                out.append((path, f"must have xmin < xmax and ymin < ymax, got {v}"))
    cam = cfg.sensors.camera
    lo, hi = num(cam.depth_min_m), num(cam.depth_max_m)
    if lo is not None and hi is not None and lo > 0 and hi <= lo:
        out.append(("sensors.camera.depth_max_m", f"must be > depth_min_m ({lo}), got {hi}"))
    for i, w in enumerate(cfg.world.walls):
        if w is not None and vec(w.from_, 2) and vec(w.from_, 2) == vec(w.to, 2):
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
        p = vec(r.pose, 3) if r is not None else None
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
            (i, _ri, pi), (j, rj, pj) = poses[a], poses[b]
            d = math.hypot(pi[0] - pj[0], pi[1] - pj[1])
            if d < d_min:
                what = "same start position as" if d < 1e-9 else f"overlaps (centres {d:.3f} m apart, < {d_min:.3f} m)"
                out.append((f"robots[{i}].pose", f"{what} robots[{j}] ({rj.name!r})"))
    return out


def _blocked(cfg: FleetCfg, p: tuple[float, float], inflate_m: float) -> str | None:
    """What ``p`` (a disc of radius ``inflate_m``) is inside, or None."""
    for k, w in enumerate(cfg.world.walls):
        a, b, t = (vec(w.from_, 2), vec(w.to, 2), num(w.thickness_m)) if w is not None else (None, None, None)
        if a and b and t is not None and seg_point_dist(p, a, b) < t / 2 + inflate_m:
            return f"world.walls[{k}]"
    for k, o in enumerate(cfg.world.obstacles):
        c, s = (vec(o.center, 2), vec(o.size, 2)) if o is not None else (None, None)
        if c and s and min(s) > 0:
            d = box_point_dist(p, c, s)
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
        p = vec(lm.position, 2) if lm is not None else None
        rad = num(lm.radius_m) if lm is not None else None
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
        pose = vec(r.pose, 3)
        if pose is not None:
            robot_disc(f"robots[{i}].pose", pose[:2], "start position")
        for j, w in enumerate(r.waypoints or []):
            q = vec(w, 2)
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
        c = vec(lm.color, 3) if lm is not None else None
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
    (>= ``MARKER_MARKER_MIN_DIST`` from every other marker), when the robots have cameras."""
    out: list[PathProblem] = []
    if any(r is None for r in cfg.robots) or cfg.sensors.camera.enabled is False:
        return out                      # without cameras nobody looks at the markers
    markers = robot_marker_colors(cfg)
    lms = [(k, vec(lm.color, 3)) for k, lm in enumerate(cfg.world.landmarks) if lm is not None]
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
