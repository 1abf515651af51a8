"""The fleet file's schema: typed, frozen config structs with their defaults.

A file with only the contract's fields (docs/interfaces.md, "Fleet file") is valid; every
other field has a default here. Defaults that depend on the whole file are functions
(``fleetlib.config.world_bounds``, ``robot_marker_color(s)``): the structs stay frozen.
"""

from __future__ import annotations

import msgspec

from fleetlib.constants import DEFAULT_ENDPOINT

Problem = tuple[str, int, str, str]     # (file, line, path, message)
PathProblem = tuple[str, str]           # (path, message) before line numbers are attached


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
    # "odometry" only: speed-independent odometry errors as random-walk densities [forward
    # m/sqrt(s), heading rad/sqrt(s), sideways m/sqrt(s)]: a velocity-commanded robot's tracking
    # error (MR.CLAM), and the sideways slip wheel encoders cannot see (robots pushed by each
    # other or along walls in a crowd: fleet/crowd_study.py measured 0.004-0.009 in contact)
    motion_density: list[float] = msgspec.field(default_factory=lambda: [0.0, 0.0, 0.005])
    # odometry calibration [forward, turn]: the robot's true motion over what its odometry
    # reports (the agent scales each step's odometry control by it before the motion update;
    # docs/mrclam.md, "Odometry calibration", measures it on MR.CLAM)
    odometry_scale: list[float] = msgspec.field(default_factory=lambda: [1.0, 1.0])
    gate_chi2: float = 13.82            # Mahalanobis gate of known-landmark measurements (chi-square, 2 dof)
    # after this many consecutive steps with every known-landmark measurement gated, the pose is
    # taken as lost (an unseen push) and its covariance inflated by relocalise_sigma [m, rad;
    # small in heading: with one landmark in view a heading inflation is explained by rotation]
    # before gating again (0: never); robot_agent/core.py
    relocalise_after: int = 3
    relocalise_sigma: list[float] = msgspec.field(default_factory=lambda: [0.3, 0.02])
    map_rate_hz: float = 2.0
    # simulated seconds between an agent's merge rounds (pull the peers' new posteriors, fuse);
    # while the simulated clock stands still (a run's end, a paused replay) rounds go on, twice a
    # wall second, as long as something new arrives
    merge_period_s: float = 2.0
    # between refreshes a round pulls only the peers whose landmark lists changed (new
    # landmarks); every merge_refresh_s simulated seconds it pulls every newer posterior
    merge_refresh_s: float = 10.0
    # the share of one CPU core an agent's merge rounds may take (0: no limit): after a round
    # that cost c CPU-seconds the next waits c / merge_cpu_budget wall seconds. Rounds grow with
    # the number of peers (100 maps: ~0.1 s); a robot with its own computer never reaches the
    # default, many agents sharing one machine (fleet bench swarm) set it lower
    merge_cpu_budget: float = 0.1
    # take merge rounds in turn: in a group of three or more robots in their own start frames,
    # round k of merge_period_s is computed by one member (a different one each round) and the
    # others adopt its consensus re-expressed in their frames (merger.exchange, "Turns");
    # false: every robot computes every round
    merge_turns: bool = True
    # prior sd of each map's log-scale when a group of three or more maps is merged: each map's
    # scale about its robot's start is estimated jointly with the offsets (a filter whose odometry
    # misreports distance maps its landmarks too far from, or too near to, its start) and the maps
    # are fused at their common scale, its uncertainty propagated (merger.joint.fit_scales); 0:
    # rigid offsets only
    merge_scale_sd: float = 0.02


class NetworkCfg(_Cfg):
    mode: str = "peer"                  # "peer" | "client"
    listen: list[str] = msgspec.field(default_factory=lambda: [DEFAULT_ENDPOINT])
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

