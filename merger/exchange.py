"""The peer-to-peer merge protocol, as pure bookkeeping (the agent's node does the I/O).

Every agent listens to every peer's correspondence list (``robot/*/landmarks``), pose
estimates (``robot/*/pose``) and detections (``robot/*/detections``: the peer's sightings
of other robots). ``PeerBook.peers_to_pull`` says whose posterior to query now:

- a peer whose list shares at least ``min_common`` landmarks with the own list, or with
  another known peer's list (a chain: robots that share no landmark still merge through an
  aligned peer), or that has been sighted by or has sighted this robot;
- again when its list version changes, and otherwise every ``refresh_s`` (estimates
  improve), never more often than ``min_interval_s``.

``PeerBook.merge`` rebuilds the fused map from scratch every time: the own local posterior
plus the latest local posterior of each peer, each origin counted exactly once (the local
SEIF never absorbs a peer's information, so nothing is ever counted twice). Transforms come
from ``merger.graph``: pairwise alignments of all known posteriors (common landmarks and
robot-to-robot sightings, gated), chained outward from this robot.
"""

from __future__ import annotations

import bisect
import logging
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from fleetlib.errors import GeometryError, MergeError

from . import align as _align
from . import fusion, graph
from .posterior import LocalPosterior

log = logging.getLogger(__name__)

WORLD_CONSISTENCY_M = 1.0     # known initial poses: a peer's map this far off the own is not fused
WORLD_CONSISTENCY_RAD = 0.35


@dataclass
class PoseHistory:
    """Recent (stamp, pose, cov) of one robot, for looking up its pose at a sighting's instant."""

    maxlen: int = 600
    stamps: deque = field(default_factory=deque)
    poses: deque = field(default_factory=deque)

    def add(self, stamp: float, pose, cov) -> None:
        if self.stamps and stamp < self.stamps[-1]:
            self.stamps.clear()
            self.poses.clear()  # time went backwards (a restart): start over
        self.stamps.append(float(stamp))
        self.poses.append((np.asarray(pose, dtype=float), np.asarray(cov, dtype=float)))
        while len(self.stamps) > self.maxlen:
            self.stamps.popleft()
            self.poses.popleft()

    def at(self, stamp: float, tolerance_s: float = 0.12):
        if not self.stamps:
            return None
        st = list(self.stamps)
        i = bisect.bisect_left(st, stamp)
        best = None
        for k in (i - 1, i):
            if 0 <= k < len(st) and (best is None or abs(st[k] - stamp) < abs(st[best] - stamp)):
                best = k
        if best is None or abs(st[best] - stamp) > tolerance_s:
            return None
        return self.poses[best]


@dataclass
class RawSighting:
    stamp: float
    observer: str
    observed: str
    range_m: float
    bearing_rad: float


@dataclass
class PeerState:
    ids: set = field(default_factory=set)
    version: int = -1
    frame: str = ""
    pulled_version: int = -2
    pulled_at: float = -1e9
    posterior: LocalPosterior | None = None
    poses: PoseHistory = field(default_factory=PoseHistory)
    rejected: str = ""


class PeerBook:
    def __init__(self, self_name: str, Q_sighting: np.ndarray, min_common: int = 2,
                 min_interval_s: float = 1.0, refresh_s: float = 2.0, max_sightings: int = 400) -> None:
        self.self_name = self_name
        self.Q_sighting = np.asarray(Q_sighting, dtype=float)
        self.min_common = min_common
        self.min_interval_s = min_interval_s
        self.refresh_s = refresh_s
        self.peers: dict[str, PeerState] = {}
        self.own_poses = PoseHistory()
        self.sightings: deque[RawSighting] = deque(maxlen=max_sightings)
        self.bytes_received = 0
        self.merges = 0
        self.rejections = 0
        self.last_failures: dict = {}

    def peer(self, name: str) -> PeerState:
        return self.peers.setdefault(name, PeerState())

    # ------------------------------------------------------------------ inputs
    def on_landmarks(self, peer: str, ids, version: int, frame: str = "") -> None:
        if peer == self.self_name:
            return
        st = self.peer(peer)
        st.ids, st.version, st.frame = {int(i) for i in ids}, int(version), frame

    def on_pose(self, robot: str, stamp: float, pose, cov) -> None:
        (self.own_poses if robot == self.self_name else self.peer(robot).poses).add(stamp, pose, cov)

    def on_sighting(self, stamp: float, observer: str, observed: str, range_m: float, bearing_rad: float) -> None:
        if self.self_name not in (observer, observed) or observer == observed:
            return  # only sightings that involve this robot are used
        self.sightings.append(RawSighting(float(stamp), observer, observed, float(range_m), float(bearing_rad)))

    def on_posterior(self, peer: str, post: LocalPosterior, nbytes: int, now: float) -> None:
        st = self.peer(peer)
        st.posterior, st.pulled_at, st.pulled_version = post, now, st.version
        st.rejected = ""
        self.bytes_received += int(nbytes)

    def on_rejected(self, peer: str, reason: str, now: float) -> None:
        st = self.peer(peer)
        st.pulled_at, st.pulled_version, st.rejected = now, st.version, reason
        self.rejections += 1

    # --------------------------------------------------------------- decisions
    def _sighted(self, peer: str) -> bool:
        return any(peer in (s.observer, s.observed) for s in self.sightings)

    def peers_to_pull(self, own_ids, now: float) -> list[str]:
        own = {int(i) for i in own_ids}
        out = []
        for name, st in sorted(self.peers.items()):
            if not st.ids and not self._sighted(name):
                continue
            linked = len(own & st.ids) >= self.min_common or self._sighted(name) or any(
                len(st.ids & o.ids) >= self.min_common for n, o in self.peers.items() if n != name)
            if not linked:
                continue
            if now - st.pulled_at < self.min_interval_s:
                continue
            if st.version != st.pulled_version or now - st.pulled_at >= self.refresh_s:
                out.append(name)
        return out

    def _align_sightings(self) -> list[_align.Sighting]:
        out = []
        for s in self.sightings:
            a = self.own_poses.at(s.stamp) if s.observer == self.self_name else self.peer(s.observer).poses.at(s.stamp)
            b = self.own_poses.at(s.stamp) if s.observed == self.self_name else self.peer(s.observed).poses.at(s.stamp)
            if a is None or b is None:
                continue
            out.append(_align.Sighting(observer=s.observer, observed=s.observed, range_m=s.range_m,
                                       bearing_rad=s.bearing_rad, Q=self.Q_sighting, observer_pose=a[0],
                                       observer_cov=a[1], observed_pose=b[0], observed_cov=b[1], stamp=s.stamp))
        return out

    @staticmethod
    def _thin(sights: list[_align.Sighting], per_pair: int = 6, min_move_m: float = 0.15) -> list[_align.Sighting]:
        """The newest sightings per ordered pair, one per distinct configuration: repeated
        sightings of robots parked in place add no geometry, only correlated copies of the
        same error (and coincident points)."""
        out: list[_align.Sighting] = []
        by_pair: dict = {}
        for s in reversed(sights):
            kept = by_pair.setdefault((s.observer, s.observed), [])
            if len(kept) >= per_pair:
                continue
            if any(np.hypot(*(s.observer_pose[:2] - k.observer_pose[:2])) < min_move_m
                   and np.hypot(*(s.observed_pose[:2] - k.observed_pose[:2])) < min_move_m for k in kept):
                continue
            kept.append(s)
            out.append(s)
        return out

    def merge(self, own: LocalPosterior) -> fusion.FusedMap | None:
        """The fused map of the own posterior and every peer reachable through aligned pairs."""
        posts = {own.robot: own}
        for name, st in self.peers.items():
            if st.posterior is not None:
                posts[name] = st.posterior
        if len(posts) < 2:
            return None
        failures: dict = {}
        sights = self._thin(self._align_sightings())
        world = [n for n, p in posts.items() if p.frame == "world"]
        if own.frame == "world":
            # known initial poses: frames already agree, no estimate needed. A peer whose map
            # is nonetheless far off the own one (a diverged filter) is left out: check with an
            # alignment where the data allow one (WORLD_CONSISTENCY_M / _RAD).
            peers = []
            for n in world:
                if n == own.robot:
                    continue
                try:
                    al = _align.align_posteriors(own, posts[n], sights, rng=np.random.default_rng(0))
                except (GeometryError, ValueError, np.linalg.LinAlgError):
                    al = None
                if al is not None and (np.hypot(*al.T_self_peer[:2]) > WORLD_CONSISTENCY_M
                                       or abs(al.T_self_peer[2]) > WORLD_CONSISTENCY_RAD):
                    failures[(own.robot, n)] = (f"world-frame map of {n} is off by "
                                                f"{np.round(al.T_self_peer, 3).tolist()}: not fused")
                    continue
                peers.append((posts[n], np.zeros(3)))
        else:
            try:
                als = graph.pairwise_alignments(posts, sights, failures=failures,
                                                rng=np.random.default_rng(0))
            except (GeometryError, MergeError, ValueError, np.linalg.LinAlgError) as e:
                failures["alignment"] = str(e)
                als = {}
            chains = graph.chain_transforms(own.robot, als)
            peers = [(posts[n], ch.T_self_x) for n, ch in sorted(chains.items())]
        self.last_failures = failures
        if not peers:
            return None
        try:
            fused = fusion.fuse(own, peers)
        except (MergeError, ValueError, np.linalg.LinAlgError) as e:
            self.rejections += 1
            log.warning("merge rejected: %s", e)
            return None
        self.merges += 1
        return fused
