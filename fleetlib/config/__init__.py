"""The fleet file: schema, line locator, strict decoder, checks and loader.

- ``load(path)`` / ``loads(text, filename)`` -> ``FleetCfg`` (``loader``): tomllib, then a strict
  walk over the schema (``decode``: unknown keys rejected with a near-spelling suggestion,
  types checked field by field so that every problem is found), then the cross-field checks
  (``checks.CHECKS``, one pure function per kind). Problems are ``(file, line, path, message)``
  with 0-based paths (``robots[1].name``); the line is found in the TOML text (``locator``).
  Any problem raises ``ConfigError(problems)``.
- ``schema``: the frozen structs and their defaults (docs/interfaces.md, "Fleet file").
- Defaults that depend on the whole file are functions, the configs stay frozen:
  ``world_bounds`` (``geometry``), ``robot_marker_color(s)``, ``robot_index`` (``colors``).
- No I/O but ``load`` reading its file.
"""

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

from .checks import (
    CHECKS,
    check,
    check_enums,
    check_inside_world,
    check_landmark_colors,
    check_landmark_ids,
    check_marker_colors,
    check_ranges,
    check_robot_names,
    check_robot_overlap,
    check_security,
)
from .colors import (
    LANDMARK_COLOR_MIN_DIST,
    MARKER_COLOR_MIN_DIST,
    MARKER_MARKER_MIN_DIST,
    MARKER_PREFERRED_DIST,
    color_distance,
    marker_distance,
    robot_index,
    robot_marker_color,
    robot_marker_colors,
)
from .geometry import DEFAULT_HALF_EXTENT_M, box_point_dist, seg_point_dist, world_bounds
from .loader import load, loads
from .locator import locate_lines
from .schema import (
    CameraCfg,
    FleetCfg,
    LandmarkCfg,
    NetworkCfg,
    ObstacleCfg,
    OdometryCfg,
    PathProblem,
    Problem,
    RobotCfg,
    SecurityCfg,
    SensorsCfg,
    SimCfg,
    SlamCfg,
    WallCfg,
    WorldCfg,
)

__all__ = [
    "BEHAVIORS", "CHECKS", "DEFAULT_HALF_EXTENT_M", "INITIAL_POSES", "LANDMARK_COLOR_MIN_DIST",
    "MARKER_COLOR_MIN_DIST", "MARKER_MARKER_MIN_DIST", "MARKER_PREFERRED_DIST", "MOTION_NOISE_MODELS",
    "NETWORK_MODES", "RECOVERY_STRATEGIES", "ROBOT_RADIUS_M", "SECURITY_MODES", "SERVICE_IDENTITIES",
    "CameraCfg", "FleetCfg", "LandmarkCfg", "NetworkCfg", "ObstacleCfg", "OdometryCfg", "PathProblem", "Problem",
    "RobotCfg", "SecurityCfg", "SensorsCfg", "SimCfg", "SlamCfg", "WallCfg", "WorldCfg",
    "box_point_dist", "check", "check_enums", "check_inside_world", "check_landmark_colors", "check_landmark_ids",
    "check_marker_colors", "check_ranges", "check_robot_names", "check_robot_overlap", "check_security", "color_distance",
    "load", "loads", "locate_lines", "marker_distance", "robot_index", "robot_marker_color", "robot_marker_colors",
    "seg_point_dist", "world_bounds",
]
