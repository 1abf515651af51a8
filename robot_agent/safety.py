"""The safety stop (pure: numpy only): what is in the way, from depth, from sightings, and
from what peers say they see.

The camera sees 57 deg; a robot's path is 0.354 m wide, so the front corners of its path
(nearer than 0.42 m, to the sides) are outside the image, and depth returns nearer than
``depth_min_m`` (0.5 m) are invalid. This module therefore keeps:

- a scan from the depth image (``scan_from_depth``): per image column, the nearest thing
  standing on the floor. Below the horizon every pixel would show the floor at a known depth,
  z = h fy / (v - cy) for a camera at height h; a pixel nearer than its floor depth is an
  obstacle, and an invalid pixel where the floor would be in range is something nearer than
  ``depth_min_m`` (placed at ``NEAR_GUESS_M``, conservatively near);
- a short memory (``MEMORY_S``) of those points and of sighted robots, in the odometry frame,
  for what has left the image while the robot turned (the points the image shows now replace
  the remembered ones inside its field of view); landmarks stand still, so where each was
  last detected counts for ``LANDMARK_MEMORY_S`` (a bar passed at the side of the robot,
  seen only from afar, is still known);
- peers' sightings of this robot: a peer that sees us nearer than ``PEER_NEAR_M`` while we
  do not see it is beside or behind us, where the camera cannot look: no forward motion;
- peers tracked out of sight (``PeerTracker``): every sighting between this robot and a peer
  (ours of it, or its of us, matched by stamp with the odometry pose each side publishes
  with its detections) is a point seen in both odometry frames; a least-squares rigid fit
  of the recent ones (``TRACK_WINDOW_S``) gives the transform between the two frames, and
  with it the peer's position now, from the odometry pose it publishes with every frame.
  Two robots side by side, converging, see nothing of each other: this is what stops them.
- peers placed from the SLAM estimates (``PeerTracker.set_map``, ``set_links``), for peers
  never sighted either way: every detections message carries its robot's map-from-odometry
  transform (its SLAM pose composed with the inverse of its odometry pose), and the merge
  gives the transform between the two robots' map frames (identity when both map in the world
  frame); with our own map-from-odometry transform that places the peer in our odometry frame,
  its disc grown by ``MAP_TRACK_MARGIN_M`` for the estimates' errors. Two robots converging
  side-on that never saw each other are stopped by this.

``clearance()`` gives the behaviours' inputs (nearest obstacle in the left side, in the
robot's straight path, in the right side, and the nearest robot in the path); ``veto(v, w)``
checks the arc the command would drive for the next ``horizon`` seconds (the latency of the
next command, at most the simulator's command timeout) and stops forward motion when the
robot's disc, grown by a margin, would touch an obstacle point or a sighted robot's disc.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

ROBOT_RADIUS_M = 0.177
NEAR_GUESS_M = 0.30            # where an invalid (too near) return is placed along its ray
MEMORY_S = 3.0                 # remembered obstacle points and robots
MEMORY_RANGE_M = 1.2           # only points this near are remembered (the blind corners are near)
LANDMARK_MEMORY_S = 60.0       # landmarks stand still: where each was last seen counts this long
LANDMARK_MARGIN_M = 0.06       # ... as a point grown by its bar's radius and odometry drift
PEER_NEAR_M = 0.75             # a peer this near (centre to centre) that we do not see blocks us
PEER_FRESH_S = 1.0             # ... if its report is this recent
SIGHTING_FRESH_S = 1.0         # our own sighting of a robot counts this long (an overloaded agent skips frames),
OTHER_SPEED_MPS = 0.3          # ... its disc grown by how far the robot may have moved since
TRACK_WINDOW_S = 30.0          # correspondences kept for a peer's frame transform
TRACK_MIN_SPREAD_M = 0.3       # ... which needs points this far apart (else no transform)
TRACK_MARGIN_M = 0.10          # a tracked peer's disc is grown by this (plus the fit residual)
TRACK_FRESH_S = 1.5            # a tracked peer's odometry pose counts this long (grown as sightings are)
MAP_TRACK_MARGIN_M = 0.15     # a peer placed from the SLAM estimates and the merge's frame link: its disc grown by this
FLOOR_TOL_M = 0.05             # a return this much nearer than the floor (plus 3 sigma of noise) is an obstacle


@dataclass
class SafetyConfig:
    fx: float
    cx: float
    cy: float
    mount_height_m: float = 0.30
    depth_min_m: float = 0.5
    depth_max_m: float = 5.0
    depth_noise_m: float = 0.005
    hfov_rad: float = math.radians(57.0)
    path_margin_m: float = 0.06          # the straight path: robot radius plus this, each side
    point_margin_m: float = 0.05         # the arc check: obstacle points this far from the robot's disc
    robot_margin_m: float = 0.12         # ... and sighted robots' discs (they move too)
    horizon_s: float = 0.6               # the arc check looks this far ahead in time
    column_step: int = 2                 # every n-th image column in the scan


def scan_from_depth(depth: np.ndarray, cfg: SafetyConfig) -> np.ndarray:
    """(K, 2) obstacle points (x forward, y left, metres, robot frame): per column the nearest
    return that is not the floor, below the horizon where the floor is within the depth range."""
    h, w = depth.shape
    v = np.arange(h, dtype=np.float64) + 0.5
    below = v - cfg.cy
    with np.errstate(divide="ignore"):
        floor_z = np.where(below > 0, cfg.mount_height_m * cfg.fx / np.where(below > 0, below, 1.0), np.inf)
    rows = np.nonzero(floor_z <= 0.9 * cfg.depth_max_m)[0]
    if rows.size == 0:
        return np.zeros((0, 2))
    cols = np.arange(0, w, max(int(cfg.column_step), 1))
    z = np.asarray(depth, dtype=np.float64)[np.ix_(rows, cols)]
    fz = floor_z[rows][:, None]
    tol = FLOOR_TOL_M + 3.0 * cfg.depth_noise_m * fz**2 / 4.0
    invalid = z <= 0.0
    obstacle = (~invalid & (z < fz - tol)) | invalid
    zz = np.where(invalid, NEAR_GUESS_M, z)
    zz = np.where(obstacle, zz, np.inf)
    x = zz.min(axis=0)
    keep = np.isfinite(x)
    u = cols[keep] + 0.5
    x = x[keep]
    y = -(u - cfg.cx) * x / cfg.fx
    return np.column_stack([x, y])


def _to_frame(pose: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Odometry-frame points -> the frame of a robot at ``pose`` (x, y, theta)."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    d = pts - pose[:2]
    return np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]])


def _to_odom(pose: np.ndarray, pts: np.ndarray) -> np.ndarray:
    c, s = math.cos(pose[2]), math.sin(pose[2])
    return np.column_stack([pose[0] + c * pts[:, 0] - s * pts[:, 1], pose[1] + s * pts[:, 0] + c * pts[:, 1]])


# One point at a time (sightings, tracked peers): the same arithmetic in the same order as
# _to_frame / _to_odom, in Python floats (IEEE doubles, as numpy's), so the same bits, without
# numpy's per-call cost on 1x2 arrays (a 20-robot agent made thousands of such calls a second).

def _pt_to_frame(pose, x: float, y: float) -> np.ndarray:
    c, s = math.cos(pose[2]), math.sin(pose[2])
    dx, dy = x - float(pose[0]), y - float(pose[1])
    return np.array([c * dx + s * dy, -s * dx + c * dy])


def _pt_to_odom(pose, x: float, y: float) -> np.ndarray:
    c, s = math.cos(pose[2]), math.sin(pose[2])
    return np.array([float(pose[0]) + c * x - s * y, float(pose[1]) + s * x + c * y])


def _polar_to_odom(pose, r: float, b: float) -> np.ndarray:
    """A sighting (range, bearing) from ``pose`` in the odometry frame."""
    return _pt_to_odom(pose, r * math.cos(b), r * math.sin(b))


def fit_se2(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares rigid transform T (x, y, theta) with dst ~ T(src) (Arun/Umeyama, 2-D,
    no scale), and the RMS residual."""
    ms, md = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - ms, dst - md
    # the rotation that maximises sum b_i . R a_i: theta = atan2(sum a x b, sum a . b)
    th = math.atan2(float(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])), float(np.sum(a * b)))
    c, s_ = math.cos(th), math.sin(th)
    R = np.array([[c, -s_], [s_, c]])
    t = md - R @ ms
    res = dst - (src @ R.T + t)
    return np.array([t[0], t[1], th]), float(np.sqrt(np.mean(np.sum(res**2, axis=1))))


class PeerTracker:
    """Peers' positions in this robot's odometry frame, from sightings either way (pure).

    Inputs, each with the simulation stamp of a camera frame (every robot's frames share
    their instants): our own odometry pose and sightings (``on_own``), a peer's odometry
    pose and sightings from its detections message (``on_peer``). A correspondence is a
    point known in both frames: our sighting of the peer (where we saw it, in our frame; its
    own position, in its frame) or its sighting of us.
    """

    def __init__(self, self_name: str) -> None:
        self.name = self_name
        self.own: dict[float, np.ndarray] = {}                     # stamp -> our odometry pose
        self.peer_pose: dict[str, dict[float, np.ndarray]] = {}     # peer -> stamp -> its odometry pose
        self.latest: dict[str, tuple[float, np.ndarray]] = {}       # peer -> (stamp, odometry pose)
        self._pending: list[tuple[float, str, str, float, float]] = []   # (stamp, observer, observed, r, b)
        self.pairs: dict[str, list[tuple[float, np.ndarray, np.ndarray]]] = {}   # peer -> [(stamp, ours, theirs)]
        self.T: dict[str, tuple[np.ndarray, float, float]] = {}     # peer -> (T_ours_theirs, rms, stamp)
        self.map_frame: str | None = None                           # our SLAM frame
        self.own_map: np.ndarray | None = None                      # our T_map_odom (SLAM pose (+) odometry pose^-1)
        self.peer_map: dict[str, tuple[np.ndarray, str]] = {}       # peer -> (its T_map_odom, its map frame)
        self.links: dict[str, np.ndarray] = {}                      # peer -> T_ourmap_theirmap (the merge's)
        self.rev = 0                                                # bumps on every input (Safety caches on it)

    def set_map(self, frame: str, map_from_odom) -> None:
        """Our SLAM frame and map-from-odometry transform (after a filter step)."""
        self.map_frame = str(frame)
        self.own_map = None if map_from_odom is None else np.asarray(map_from_odom, dtype=float)
        self.rev += 1

    def set_links(self, links: dict) -> None:
        """The merge's transforms from each peer's map frame into ours (``T_self_peer``)."""
        self.links = {str(k): np.asarray(v, dtype=float) for k, v in links.items()}
        self.rev += 1

    def on_own(self, stamp: float, odom_pose, sightings=()) -> None:
        self.rev += 1
        self.own[float(stamp)] = np.asarray(odom_pose, dtype=float)
        for robot, r, b in sightings:
            self._pending.append((float(stamp), self.name, robot, float(r), float(b)))
        self._match(float(stamp))
        self._prune(float(stamp))

    def on_peer(self, stamp: float, peer: str, odom_pose, sightings=(), map_from_odom=None,
                map_frame: str | None = None) -> None:
        if peer == self.name or odom_pose is None:
            return
        self.rev += 1
        pose = np.asarray(odom_pose, dtype=float)
        if map_from_odom is not None and map_frame:
            self.peer_map[peer] = (np.asarray(map_from_odom, dtype=float), str(map_frame))
        self.peer_pose.setdefault(peer, {})[float(stamp)] = pose
        if peer not in self.latest or stamp >= self.latest[peer][0]:
            self.latest[peer] = (float(stamp), pose)
        for robot, r, b in sightings:
            if robot == self.name:
                self._pending.append((float(stamp), peer, self.name, float(r), float(b)))
        if self._pending:
            self._match(float(stamp))

    def _match(self, now: float) -> None:
        keep = []
        fits: dict[str, float] = {}          # peer -> stamp of its last new pair
        for t, observer, observed, r, b in self._pending:
            peer = observed if observer == self.name else observer
            mine, theirs = self.own.get(t), self.peer_pose.get(peer, {}).get(t)
            if mine is None or theirs is None:
                if now - t < 2.0:
                    keep.append((t, observer, observed, r, b))
                continue
            if observer == self.name:        # where we saw it (ours) <-> where it was (its frame)
                pair = (t, _polar_to_odom(mine, r, b), theirs[:2].copy())
            else:                            # where we were (ours) <-> where it saw us (its frame)
                pair = (t, mine[:2].copy(), _polar_to_odom(theirs, r, b))
            lst = self.pairs.setdefault(peer, [])
            lst.append(pair)
            while lst and t - lst[0][0] > TRACK_WINDOW_S:
                lst.pop(0)
            fits[peer] = t
        # one fit per peer over all its pairs, once every new pair of this call is in (it was
        # one fit per new pair: the last of them saw the same pairs)
        for peer, t in fits.items():
            self._fit(peer, t)
        self._pending = keep

    def _prune(self, now: float) -> None:
        """Forget poses older than any match still pending (at our own frames only: cheap)."""
        for d in [self.own, *self.peer_pose.values()]:
            for old in [k for k in d if now - k > 3.0]:
                del d[old]

    def _fit(self, peer: str, t: float) -> None:
        lst = self.pairs[peer]
        ours = np.array([p[1] for p in lst])
        theirs = np.array([p[2] for p in lst])
        spread = float(np.max(np.linalg.norm(theirs - theirs.mean(axis=0), axis=1))) if len(lst) > 1 else 0.0
        if len(lst) < 2 or spread < TRACK_MIN_SPREAD_M / 2:
            return
        T, rms = fit_se2(theirs, ours)
        self.T[peer] = (T, rms, t)

    def positions(self, stamp: float) -> dict[str, tuple[np.ndarray, float]]:
        """Tracked peers: name -> (position in our odometry frame, uncertainty radius m)."""
        out = {}
        for peer, (T, rms, _) in self.T.items():
            lt = self.latest.get(peer)
            if lt is None or stamp - lt[0] > TRACK_FRESH_S:
                continue
            age = max(stamp - lt[0], 0.0)
            out[peer] = (_pt_to_odom(T, float(lt[1][0]), float(lt[1][1])), TRACK_MARGIN_M + 3.0 * rms + OTHER_SPEED_MPS * age)
        if self.own_map is None:
            return out
        for peer, (t, pose) in self.latest.items():
            if peer in out or stamp - t > TRACK_FRESH_S or peer not in self.peer_map:
                continue
            T_pm, frame = self.peer_map[peer]
            link = self.links.get(peer)
            if link is None and frame == self.map_frame == "world":
                link = np.zeros(3)                  # both map in the world frame (known start poses)
            if link is None:
                continue
            # its odometry frame -> its map -> our map -> our odometry frame
            c = _pt_to_odom(T_pm, float(pose[0]), float(pose[1]))
            c = _pt_to_odom(link, float(c[0]), float(c[1]))
            c = _pt_to_frame(self.own_map, float(c[0]), float(c[1]))
            out[peer] = (c, MAP_TRACK_MARGIN_M + OTHER_SPEED_MPS * max(stamp - t, 0.0))
        return out


@dataclass
class Safety:
    cfg: SafetyConfig
    stamp: float = -math.inf
    pose: np.ndarray = field(default_factory=lambda: np.zeros(3))   # odometry pose at the last frame
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))   # current frame, robot frame
    robots: dict = field(default_factory=dict)    # name -> (stamp, centre in the odometry frame)
    _mem_pts: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))   # remembered, odometry frame
    _mem_t: np.ndarray = field(default_factory=lambda: np.zeros(0))           # ... their stamps
    _obstacles: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # this frame's, robot frame
    landmarks: dict = field(default_factory=dict)  # id -> (stamp, position in the odometry frame)
    _landmarks_here: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))   # robot frame
    _peer_reports: dict = field(default_factory=dict)   # peer -> (stamp, range to us)
    tracker: PeerTracker | None = None
    vetoes: int = 0
    _vetoed: bool = False
    _frames: int = 0                                   # frames seen (the tracked peers' cache key, with the tracker's rev)
    _tracked: tuple = (-1, -1, [])

    # -- inputs -------------------------------------------------------------------------------
    def on_frame(self, stamp: float, odom_pose, depth: np.ndarray,
                 sightings: list[tuple[str, float, float]] = (),
                 landmarks: list[tuple[int, float, float]] = ()) -> None:
        """A depth frame at ``stamp`` taken at ``odom_pose``, with our sightings (robot, range,
        bearing) and landmark detections (id, range, bearing)."""
        self.stamp, self.pose = float(stamp), np.asarray(odom_pose, dtype=float)
        self._frames += 1
        self.points = scan_from_depth(depth, self.cfg)
        # remembered points outside the field of view now (inside it, this frame shows what is there)
        keep = self.stamp - self._mem_t <= MEMORY_S
        mem, mem_t = self._mem_pts[keep], self._mem_t[keep]
        q = _to_frame(self.pose, mem) if len(mem) else mem
        outside = np.abs(np.arctan2(q[:, 1], q[:, 0])) > self.cfg.hfov_rad / 2 - math.radians(2.0)
        self._obstacles = np.vstack([self.points, q[outside]])
        near = self.points[np.hypot(self.points[:, 0], self.points[:, 1]) < MEMORY_RANGE_M]
        self._mem_pts = np.vstack([mem, _to_odom(self.pose, near)]) if len(near) else mem
        self._mem_t = np.concatenate([mem_t, np.full(len(near), self.stamp)])
        for name, r, b in sightings:
            self.robots[name] = (self.stamp, _polar_to_odom(self.pose, r, b))
        self.robots = {n: v for n, v in self.robots.items() if self.stamp - v[0] <= MEMORY_S}
        for j, r, b in landmarks:
            self.landmarks[j] = (self.stamp, _polar_to_odom(self.pose, r, b))
        self.landmarks = {j: v for j, v in self.landmarks.items() if self.stamp - v[0] <= LANDMARK_MEMORY_S}
        lm = np.array([c for _, c in self.landmarks.values()]).reshape(-1, 2)
        self._landmarks_here = _to_frame(self.pose, lm) if len(lm) else lm

    def on_peer_sighting(self, stamp: float, peer: str, range_m: float) -> None:
        """A peer saw this robot at ``range_m`` (centre to centre) at ``stamp``."""
        self._peer_reports[peer] = (float(stamp), float(range_m))

    # -- what is in the way -----------------------------------------------------------------
    def obstacle_points(self) -> np.ndarray:
        """This frame's scan points and the remembered ones now outside the field of view, in
        the robot's frame at the last frame."""
        return self._obstacles

    def robot_centres(self, pose=None) -> list[tuple[str, np.ndarray, float]]:
        """Sighted robots (name, centre in the robot frame, age s), fresh or remembered."""
        pose = self.pose if pose is None else np.asarray(pose, dtype=float)
        return [(n, _pt_to_frame(pose, float(c[0]), float(c[1])), self.stamp - t) for n, (t, c) in self.robots.items()]

    def tracked(self) -> list[tuple[str, np.ndarray, float]]:
        """Peers out of sight, tracked (``PeerTracker``): (name, centre in the robot frame, extra radius).
        Computed once per frame and tracker state (the stop asks for it three times a frame)."""
        if self.tracker is None:
            return []
        if self._tracked[:2] == (self._frames, self.tracker.rev):
            return self._tracked[2]
        out = []
        for n, (c, unc) in self.tracker.positions(self.stamp).items():
            seen = self.robots.get(n)
            if seen is not None and self.stamp - seen[0] <= SIGHTING_FRESH_S:
                continue                                   # in sight: the sighting is better
            out.append((n, _pt_to_frame(self.pose, float(c[0]), float(c[1])), unc))
        self._tracked = (self._frames, self.tracker.rev, out)
        return out

    def sighted_at(self) -> dict[str, tuple[float, float]]:
        """Robots we sighted (remembered): name -> (stamp of our latest sighting, its distance
        from where we are now m)."""
        x, y = float(self.pose[0]), float(self.pose[1])
        return {n: (t, math.hypot(float(c[0]) - x, float(c[1]) - y)) for n, (t, c) in self.robots.items()}

    def reported_at(self) -> dict[str, tuple[float, float]]:
        """Peers that reported a sighting of us: name -> (stamp of the latest, its range m)."""
        return dict(self._peer_reports)

    def tracked_distances(self) -> dict[str, tuple[float, float]]:
        """Peers the tracker places now: name -> (distance from us m, uncertainty radius m)."""
        return {n: (float(math.hypot(q[0], q[1])), float(unc)) for n, q, unc in self.tracked()}

    def blind_peer(self) -> str | None:
        """A peer that saw us near, recently, that we do not see ourselves (None if none)."""
        for peer, (t, r) in sorted(self._peer_reports.items()):
            if self.stamp - t <= PEER_FRESH_S and r < PEER_NEAR_M:
                seen = self.robots.get(peer)
                if seen is None or self.stamp - seen[0] > SIGHTING_FRESH_S:
                    return peer
        return None

    def clearance(self) -> tuple[tuple[float, float, float], float]:
        """((left, path, right), robot_ahead_m): the nearest obstacle point left of the robot's
        straight path (ahead of its centre), in the path, right of it; and the nearest robot in
        the path (0 when a peer we cannot see is near). The arc check vetoed the last command:
        the path reads 0, so that a behaviour turns."""
        pts = np.vstack([self.obstacle_points(), self._landmarks_here])
        half_w = ROBOT_RADIUS_M + self.cfg.path_margin_m
        ahead = pts[:, 0] > 0
        dist = np.hypot(pts[:, 0], pts[:, 1])
        path = ahead & (np.abs(pts[:, 1]) < half_w)
        left = ahead & (pts[:, 1] >= half_w)
        right = ahead & (pts[:, 1] <= -half_w)
        c = float(pts[path, 0].min()) if path.any() else math.inf
        lft = float(dist[left].min()) if left.any() else math.inf
        rgt = float(dist[right].min()) if right.any() else math.inf
        if self._vetoed:
            c = 0.0
        robot_ahead = math.inf
        for _, q, age in self.robot_centres():
            grow = OTHER_SPEED_MPS * age
            if age <= SIGHTING_FRESH_S and q[0] > -grow and abs(q[1]) < 2 * ROBOT_RADIUS_M + self.cfg.path_margin_m + grow:
                robot_ahead = min(robot_ahead, max(float(math.hypot(q[0], q[1])) - grow, 0.0))
        for _, q, unc in self.tracked():
            if q[0] > 0 and abs(q[1]) < 2 * ROBOT_RADIUS_M + self.cfg.path_margin_m + unc:
                robot_ahead = min(robot_ahead, max(float(math.hypot(q[0], q[1])) - unc, 0.0))
        if self.blind_peer() is not None:
            robot_ahead = 0.0
        return (lft, c, rgt), robot_ahead

    def veto(self, v: float, w: float, latency_s: float = 0.0) -> bool:
        """True when driving (v, w) for ``horizon_s`` would bring the robot's disc within the
        margins of an obstacle point or a sighted robot (or a near peer we cannot see).
        ``latency_s``: how much later (simulated time) than the frame the command takes effect;
        the arc is checked that much further (the robot still drives meanwhile)."""
        self._vetoed = False
        if v <= 0:
            return False
        if self.blind_peer() is not None:
            self._vetoed = True
            self.vetoes += 1
            return True
        length = v * (self.cfg.horizon_s + 2.0 * max(latency_s, 0.0)) + 0.03
        pts = self.obstacle_points()
        pts = pts[np.hypot(pts[:, 0], pts[:, 1]) < length + ROBOT_RADIUS_M + self.cfg.point_margin_m]
        disc = [(q, 2 * ROBOT_RADIUS_M + self.cfg.robot_margin_m + OTHER_SPEED_MPS * age)
                for _, q, age in self.robot_centres() if age <= SIGHTING_FRESH_S]
        lm = self._landmarks_here
        lm = lm[np.hypot(lm[:, 0], lm[:, 1]) < length + ROBOT_RADIUS_M + LANDMARK_MARGIN_M + 0.1]
        disc += [(q, ROBOT_RADIUS_M + LANDMARK_MARGIN_M) for q in lm]
        disc += [(q, 2 * ROBOT_RADIUS_M + self.cfg.robot_margin_m + unc) for _, q, unc in self.tracked()]
        robots = np.array([q for q, _ in disc]).reshape(-1, 2)
        radii = np.array([r for _, r in disc])
        n = max(2, int(math.ceil(length / 0.02)) + 1)
        s = np.linspace(0.0, length, n)
        k = w / v if v > 1e-6 else 0.0                     # curvature of the arc
        if abs(k) < 1e-6:
            xs, ys = s, np.zeros_like(s)
        else:
            xs, ys = np.sin(k * s) / k, (1.0 - np.cos(k * s)) / k
        path = np.column_stack([xs, ys])
        hit = False
        if len(pts):
            # only where the robot gets nearer to a point (it may drive away from one it touches)
            d = np.linalg.norm(pts[None, :, :] - path[:, None, :], axis=2)
            now = np.linalg.norm(pts, axis=1)
            hit = bool(((d < ROBOT_RADIUS_M + self.cfg.point_margin_m) & (d < now[None, :] - 1e-9)).any())
        if not hit and len(robots):
            d = np.linalg.norm(robots[None, :, :] - path[:, None, :], axis=2)
            now = np.linalg.norm(robots, axis=1)
            hit = bool(((d < radii[None, :]) & (d < now[None, :] - 1e-9)).any())
        if hit:
            self._vetoed = True
            self.vetoes += 1
        return hit
