"""Which peers' detections an agent follows, and when it sends its own beacon (pure).

The safety stop needs its peers' detections messages (their odometry poses, their sightings
of this robot; robot_agent.safety.PeerTracker), but only from peers near enough to matter. In
a field of N robots every agent receiving every peer's detections at the camera rate costs the
fleet N^2 messages per frame, and at 20 robots it was the largest part of an agent's CPU
(docs/swarms.md, "Peers' detections: the near ones only"). So:

- every agent publishes, besides its detections, a **beacon** (``robot/<name>/beacon``): the
  same ``Detections/1`` message with its robot sightings only (no landmarks), at most every
  ``period_s`` of simulated time, and at once at a frame that sights a robot it had not
  sighted for ``contact_s`` (a new contact, so that the sighted robot hears of it within
  one message's latency);
- every agent hears every peer's beacons, and subscribes to a peer's full detections only
  while that peer is **near**: sighted by this robot, or reporting a sighting of it, nearer
  than ``near_m`` within the last ``hold_s``, or placed by the tracker within ``near_m`` (its
  uncertainty included).

Between beacons a far peer's disc in the safety stop grows with its age (OTHER_SPEED_MPS, as
for any stale track), so a beacon-only peer is treated more cautiously, never less.
"""
from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

BEACON_PERIOD_S = 1.0      # a beacon at least this often (simulated seconds)
CONTACT_S = 5.0            # a robot not sighted for this long: sighting it again is a new contact
NEAR_M = 1.5               # a tracked peer this near (plus its uncertainty) is followed
HOLD_S = 3.0               # ... and stays followed this long after its last reason


@dataclass
class BeaconSchedule:
    """When to publish a beacon: every ``period_s``, and at a new contact."""

    period_s: float = BEACON_PERIOD_S
    contact_s: float = CONTACT_S
    last: float = -math.inf
    sighted: dict[str, float] = field(default_factory=dict)   # robot -> stamp of our last sighting of it

    def due(self, stamp: float, sighted: Iterable[str]) -> bool:
        """At a frame of ``stamp`` whose detections sight the robots ``sighted``: send a beacon?
        (Records the frame: call once per frame.)"""
        stamp = float(stamp)
        if stamp < self.last:                       # simulated time went back (a restart)
            self.last, self.sighted = -math.inf, {}
        new = False
        for r in sighted:
            prev = self.sighted.get(r)
            if prev is None or stamp - prev > self.contact_s:
                new = True
            self.sighted[r] = stamp
        self.sighted = {r: t for r, t in self.sighted.items() if stamp - t <= self.contact_s}
        if new or stamp - self.last >= self.period_s - 1e-9:
            self.last = stamp
            return True
        return False


def near_reasons(stamp: float, own_sightings: Mapping[str, tuple[float, float]],
                 reports: Mapping[str, tuple[float, float]], positions: Mapping[str, tuple[float, float]],
                 near_m: float = NEAR_M) -> set[str]:
    """The peers with a reason to be followed at ``stamp``: nearer than ``near_m`` by our latest
    sighting of them (``own_sightings``, peer -> (stamp, distance from us now m)) or by their
    latest report of us (``reports``, peer -> (stamp, range m)), either within ``HOLD_S``; or
    tracked within ``near_m`` (``positions``, peer -> (distance m, uncertainty radius m))."""
    out = {p for p, (t, d) in own_sightings.items() if stamp - t <= HOLD_S and d <= near_m}
    out |= {p for p, (t, r) in reports.items() if stamp - t <= HOLD_S and r <= near_m}
    out |= {p for p, (d, unc) in positions.items() if d - unc <= near_m}
    return out


@dataclass
class NearPeers:
    """The set of followed peers, with hysteresis: a peer joins on its first reason and leaves
    ``hold_s`` after its last."""

    hold_s: float = HOLD_S
    until: dict[str, float] = field(default_factory=dict)    # peer -> stamp it is followed until

    def update(self, stamp: float, reasons: Iterable[str]) -> tuple[set[str], set[str]]:
        """The peers to start and to stop following at ``stamp``."""
        stamp = float(stamp)
        before = set(self.until)
        for p in reasons:
            self.until[p] = max(self.until.get(p, -math.inf), stamp + self.hold_s)
        # simulated time that went back (a restart) is no reason to keep a peer longer
        self.until = {p: t for p, t in self.until.items() if stamp <= t <= stamp + self.hold_s + 1e-9}
        now = set(self.until)
        return now - before, before - now

    @property
    def followed(self) -> set[str]:
        return set(self.until)
