"""The peer-to-peer merge protocol, as pure bookkeeping (the agent's node does the I/O).

Every agent listens to every peer's correspondence list (``robot/*/landmarks``: ids, list
``version`` and, as a contract extension, ``revision``: the version of the posterior the peer
serves now). ``PeerBook.peers_to_pull`` says whose posterior to query now:

- a peer linked to this robot: its list shares at least ``min_common`` landmarks with the own
  list, or with another known peer's list (a chain: robots that share no landmark still merge
  through a common peer); a world-frame peer (known start poses) is linked by one landmark;
- when its announced revision differs from the one held (scheduling driven by version
  changes), never more often than ``min_interval_s``; between the node's refresh rounds
  (``slam.merge_refresh_s``) only when its correspondence list changed too (new landmarks):
  a posterior that only sharpened waits for the next refresh; a peer that announces no revision (an
  older agent) is re-pulled every ``refresh_s``, one whose reply failed after ``retry_s``.

``PeerBook.merge`` runs merger.consensus on the set of latest posteriors held (own included):
each origin counted once (a repeated origin raises), every posterior prepared once per
version (merger.consensus.Merger caches marginals per version and the whole result per set
of versions), the fused map rebuilt from local posteriors only (the local SEIF never absorbs
a peer's information, so nothing is counted twice, and re-merging the same set is a no-op).

Turns (``slam.merge_turns``): every robot that holds the same posteriors computes the same
consensus, so in a group of at least ``MERGE_TURNS_MIN_GROUP`` robots in their own start frames
the rounds are taken in turn. Round k (``floor(stamp / merge_period_s)`` of the shared simulated
clock) is computed by ``turn_of(group, k)``, the member whose hash of (name, k) is smallest, a
different member every round; the others take its consensus when it announces it: in a group
of up to MERGE_VIEWS_MAX_GROUP, each one's own view of it served by that member
(``robot/<it>/merged?for=<viewer>``, merger.consensus ``Merger.view_for``), else its map as
published, re-expressed (merger.fusion.adopt_merged). ``group`` is the agent's own view: the peers
linked to it (as ``peers_to_pull``) that announce revisions and map in their own frames. Views
that differ (a peer just heard) make two members compute, or none; an agent that obtained no
new consensus for ``merge_refresh_s`` computes its own round whatever the turn (a silent turn
holder: crashed, partitioned away). For a period after its view changed (a member joined or
left), an agent also computes the rounds its previous view names it for, since peers that have
not heard of the change yet name that member. At a run's end (the clock stands still) every agent
computes its own.

Robot-to-robot sightings are not used for merging (merger.consensus docstring): every robot
must reach the same result from the same set of posteriors.
"""

from __future__ import annotations

import hashlib
import logging
import math
from dataclasses import dataclass, field

from fleetlib.constants import (
    MERGE_TURNS_MIN_GROUP,
    LANDMARKS_ANNOUNCE_PER_PEER_S,
    LANDMARKS_ANNOUNCE_S,
    QUERY_TIMEOUT_PER_PEER_S,
    QUERY_TIMEOUT_S,
    STATS_PERIOD_PER_PEER_S,
    STATS_PERIOD_S,
)
from fleetlib.errors import GeometryError, MergeError

from . import consensus, fusion, joint
from .posterior import LocalPosterior

log = logging.getLogger(__name__)


def pull_timeout_s(n_queries: int) -> float:
    """How long a merge round waits for the replies to ``n_queries`` pulls sent at once: the
    round waits for the slowest, and N replies come from N peers through the same router links
    (fleetlib.constants.QUERY_TIMEOUT_S, QUERY_TIMEOUT_PER_PEER_S)."""
    return QUERY_TIMEOUT_S + QUERY_TIMEOUT_PER_PEER_S * max(0, int(n_queries))


def announce_period_s(n_peers: int) -> float:
    """How often an agent that hears ``n_peers`` peers repeats its landmark list when it has not
    changed (a changed list goes out at once): every agent hears every peer's, so the period
    grows with the fleet and each agent receives a bounded rate of them."""
    return max(LANDMARKS_ANNOUNCE_S, LANDMARKS_ANNOUNCE_PER_PEER_S * max(0, int(n_peers)))


def stats_period_s(n_peers: int) -> float:
    """How often an agent with ``n_peers`` peers publishes its statistics."""
    return max(STATS_PERIOD_S, STATS_PERIOD_PER_PEER_S * max(0, int(n_peers)))


def turn_of(group, round_index: int) -> str:
    """The member of ``group`` (robot names) whose turn it is to compute merge round
    ``round_index``: the smallest 64-bit BLAKE2b digest of ``name NUL round_index``, so every
    agent with the same view names the same member, and the turn moves to a member drawn afresh
    each round (each computes about one round in len(group))."""
    members = sorted(set(group))
    if not members:
        raise ValueError("an empty group has no turn")
    return min(members, key=lambda nm: hashlib.blake2b(f"{nm}\0{int(round_index)}".encode(), digest_size=8).digest())


def my_turn(group, round_idx: int, self_name: str, stamp: float, since: float, refresh_s: float,
            previous=(), changed_at: float = -math.inf, period_s: float = 0.0) -> bool:
    """Whether ``self_name`` computes round ``round_idx`` itself: no turns (an empty group); its
    turn in its view of the group; its turn in its ``previous`` view, when the view changed within
    the last period (``changed_at``: a member joined or left, and the peers that have not heard
    of it yet still name the previous view's member); or no new consensus since ``since`` (its
    last new merged map, or when it first had a group) for ``refresh_s`` simulated seconds (the
    member whose turn it was is silent)."""
    if not group or turn_of(group, round_idx) == self_name or stamp - since >= refresh_s:
        return True
    return bool(previous) and stamp - changed_at < period_s and turn_of(previous, round_idx) == self_name


def round_index(stamp: float, period_s: float) -> int:
    """The merge round a simulated instant falls in: rounds are the periods of the shared clock."""
    return int(stamp // period_s) if period_s > 0 else int(stamp * 1e6)


@dataclass
class PeerState:
    ids: set = field(default_factory=set)
    version: int = -1           # correspondence list version
    revision: int = -1          # announced posterior version (-1: not announced)
    fused: int = -1             # announced sum of the versions its merged map fused (-1: none)
    heard_at: float = -1e9      # when its last announcement arrived (the caller's clock)
    frame: str = ""
    pulled_revision: int = -2
    pulled_version: int = -2
    pulled_at: float = -1e9
    failed_at: float = -1e9
    posterior: LocalPosterior | None = None
    rejected: str = ""


def _news(st: PeerState) -> bool:
    """The peer announced a posterior revision (or, without revisions, a list version) newer
    than the one held."""
    return st.revision != st.pulled_revision if st.revision >= 0 else st.version != st.pulled_version


class PeerBook:
    def __init__(self, self_name: str, min_common: int = 2, min_interval_s: float = 1.0, refresh_s: float = 10.0,
                 retry_s: float = 2.0, scale_sd: float = joint.SCALE_PRIOR_SD, **_ignored) -> None:
        self.self_name = self_name
        self.min_common = min_common
        self.min_interval_s = min_interval_s
        self.refresh_s = refresh_s
        self.retry_s = retry_s
        self.peers: dict[str, PeerState] = {}
        self.merger = consensus.Merger(self_name, scale_sd=scale_sd)
        self.bytes_received = 0
        self.merges = 0          # merges computed (a new set of versions)
        self.rejections = 0
        self.pulls = 0
        self.last_failures: dict = {}

    def peer(self, name: str) -> PeerState:
        return self.peers.setdefault(name, PeerState())

    # ------------------------------------------------------------------ inputs
    def on_landmarks(self, peer: str, ids, version: int, frame: str = "", revision: int | None = None,
                     fused: int = -1, now: float = 0.0) -> None:
        if peer == self.self_name:
            return
        st = self.peer(peer)
        st.heard_at = float(now)
        st.ids, st.version, st.frame = {int(i) for i in ids}, int(version), frame
        st.revision = -1 if revision is None else int(revision)
        st.fused = int(fused)

    def on_posterior(self, peer: str, post: LocalPosterior, nbytes: int, now: float) -> None:
        st = self.peer(peer)
        st.posterior, st.pulled_at = post, now
        st.pulled_revision, st.pulled_version = int(post.version), st.version
        st.rejected = ""
        self.bytes_received += int(nbytes)
        self.pulls += 1

    def on_rejected(self, peer: str, reason: str, now: float) -> None:
        st = self.peer(peer)
        st.pulled_at, st.failed_at, st.rejected = now, now, reason
        st.pulled_revision, st.pulled_version = st.revision, st.version
        self.rejections += 1

    def on_failed(self, peer: str, now: float) -> None:
        """The query got no usable reply (timeout, no posterior yet): retry after retry_s."""
        self.peer(peer).failed_at = now

    # --------------------------------------------------------------- decisions
    def _linked(self, name: str, st: PeerState, own: set, own_frame: str) -> bool:
        need = 1 if (own_frame == "world" and st.frame == "world") else self.min_common
        if len(own & st.ids) >= need:
            return True
        return any(len(st.ids & o.ids) >= self.min_common for n, o in self.peers.items() if n != name)

    def peers_to_pull(self, own_ids, now: float, own_frame: str = "", refresh: bool = True) -> list[str]:
        """``refresh`` False: only peers whose correspondence list changed since their posterior
        was pulled (new landmarks), or never pulled; True: every peer with a newer revision."""
        own = {int(i) for i in own_ids}
        out = []
        for name, st in sorted(self.peers.items()):
            if not st.ids or not self._linked(name, st, own, own_frame):
                continue
            if now - st.pulled_at < self.min_interval_s or now - st.failed_at < self.retry_s:
                continue
            due = _news(st)
            if st.revision >= 0:
                if due and not refresh:
                    due = st.posterior is None or st.version != st.pulled_version
            else:  # an agent that does not announce revisions: its list version, or a refresh
                due = due or now - st.pulled_at >= self.refresh_s
            if due:
                out.append(name)
        return out

    def group(self, own_ids, own_frame: str, now: float) -> list[str]:
        """The robots this agent takes merge turns with, itself included, sorted: the peers
        linked to it (``peers_to_pull``'s rule) that announce revisions, map in their own start
        frames like it, and were heard within three announcement periods (a crashed peer, or one
        behind a cut link, leaves the turns). Empty when turns do not apply: a world-frame agent
        (known start poses: every robot computes its own, merger.fusion.adopt_merged), or fewer
        than MERGE_TURNS_MIN_GROUP members."""
        if own_frame == "world":
            return []
        own = {int(i) for i in own_ids}
        heard = now - 3.0 * announce_period_s(len(self.peers))
        out = [self.self_name]
        for name, st in sorted(self.peers.items()):
            if (st.ids and st.revision >= 0 and st.frame != "world" and st.heard_at >= heard
                    and self._linked(name, st, own, own_frame)):
                out.append(name)
        return sorted(out) if len(out) >= MERGE_TURNS_MIN_GROUP else []

    def outstanding(self, own_ids, own_frame: str = "") -> tuple[dict[str, int], list[str]]:
        """(the posterior revision each peer announced, the linked peers whose announced
        revision is not held yet), rate limits aside: the merge has caught up with what it
        knows when the second is empty (the run's end waits for that: fleet.settle)."""
        own = {int(i) for i in own_ids}
        seen, due = {}, []
        for name, st in sorted(self.peers.items()):
            seen[name] = st.revision
            if not st.ids or not self._linked(name, st, own, own_frame):
                continue
            if _news(st):
                due.append(name)
        return seen, due

    def posteriors(self) -> dict[str, LocalPosterior]:
        return {n: st.posterior for n, st in sorted(self.peers.items()) if st.posterior is not None}

    def merge(self, own: LocalPosterior, peers: dict[str, LocalPosterior] | None = None
              ) -> tuple[fusion.FusedMap | None, bool]:
        """(the consensus map in the own frame, or None; whether it changed since the last call).

        ``peers``: a snapshot of ``posteriors()`` taken under the caller's lock (the node merges
        outside it, while its callbacks keep updating the book); default: taken now."""
        peers = dict(self.posteriors() if peers is None else peers)
        peers.pop(own.robot, None)
        if not peers:
            return None, False
        try:
            fused, changed = self.merger.merge(own, peers)
        except (MergeError, GeometryError, ValueError, ArithmeticError) as e:
            self.rejections += 1
            self.last_failures = {"merge": str(e)}
            log.warning("merge failed: %s", e)
            return None, False
        if changed:
            self.merges += 1
            self.last_failures = dict(fused.excluded) if fused is not None else {"merge": "no peer in this robot's group"}
        return fused, changed
