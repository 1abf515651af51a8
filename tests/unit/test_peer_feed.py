"""robot_agent.peer_feed: when an agent sends its beacon, and which peers' detections it follows."""

from __future__ import annotations

import math

import numpy as np

from robot_agent import peer_feed, safety
from robot_agent.peer_feed import BeaconSchedule, NearPeers, near_reasons


def test_a_beacon_every_period_and_at_once_at_a_new_contact():
    b = BeaconSchedule(period_s=1.0, contact_s=5.0)
    frames = np.round(np.arange(0.0, 4.0, 0.2), 6)
    sent = [t for t in frames if b.due(t, ())]
    assert sent == [0.0, 1.0, 2.0, 3.0]
    # r2 comes into view at 4.2 (a new contact: at once), stays in view (no more), leaves at
    # 5.0 and is back at 5.4 (not new: sighted 0.6 s ago); gone for more than 5 s, then new again
    b = BeaconSchedule(period_s=1.0, contact_s=5.0)
    seen = {4.2: {"r2"}, 4.4: {"r2"}, 4.6: {"r2"}, 4.8: {"r2"}, 5.4: {"r2"}, 10.6: {"r2"}}
    sent = [t for t in np.round(np.arange(4.0, 11.0, 0.2), 6) if b.due(t, seen.get(t, ()))]
    assert sent == [4.0, 4.2, 5.2, 6.2, 7.2, 8.2, 9.2, 10.2, 10.6]
    # simulated time that goes back (a restarted simulator) starts the schedule again
    assert b.due(0.4, ())


def test_reasons_need_a_near_and_recent_sighting_or_a_near_track():
    t = 10.0
    own = {"a": (9.0, 1.2), "b": (9.0, 3.0), "c": (6.0, 0.5)}        # c: sighted near, but 4 s ago
    reports = {"d": (9.5, 1.0), "e": (9.5, 4.0)}
    tracks = {"f": (1.8, 0.4), "g": (3.0, 0.4)}                          # f within 1.5 m once its uncertainty counts
    assert near_reasons(t, own, reports, tracks, near_m=1.5) == {"a", "d", "f"}


def test_a_followed_peer_leaves_hold_s_after_its_last_reason():
    n = NearPeers(hold_s=3.0)
    assert n.update(0.0, {"a"}) == ({"a"}, set())
    assert n.update(1.0, {"a", "b"}) == ({"b"}, set())
    assert n.update(2.0, {"b"}) == (set(), set())
    assert n.update(3.9, set()) == (set(), set())
    assert n.update(4.1, set()) == (set(), {"a"})          # a's last reason at 1.0, + 3 s
    assert n.followed == {"b"}
    assert n.update(5.1, set()) == (set(), {"b"})
    # a restart (time back): nothing is held beyond hold_s from the new time
    n.update(100.0, {"a"})
    assert n.update(1.0, set()) == (set(), {"a"})


def test_the_safety_stop_says_when_and_how_near_it_saw_its_peers():
    cfg = safety.SafetyConfig(fx=80.0, cx=80.0, cy=60.0, mount_height_m=0.3, depth_min_m=0.5, depth_max_m=5.0,
                              depth_noise_m=0.005, hfov_rad=math.radians(57.0))
    s = safety.Safety(cfg)
    depth = np.full((120, 160), np.nan, dtype=np.float32)
    s.on_frame(1.0, [0.0, 0.0, 0.0], depth, sightings=[("r2", 1.0, 0.0)])
    # the robot drove 0.5 m towards r2: it is 0.5 m away now
    s.on_frame(1.2, [0.5, 0.0, 0.0], depth)
    (t, d), = s.sighted_at().values()
    assert t == 1.0 and abs(d - 0.5) < 1e-9
    s.on_peer_sighting(1.1, "r3", 0.9)
    assert s.reported_at() == {"r3": (1.1, 0.9)}
    assert peer_feed.near_reasons(1.2, s.sighted_at(), s.reported_at(), s.tracked_distances()) == {"r2", "r3"}


def test_the_boundaries_are_inclusive():
    # a frame at the same stamp again is no restart, and no second beacon
    b = BeaconSchedule(period_s=1.0, contact_s=5.0)
    assert b.due(2.0, ()) and not b.due(2.0, ())
    assert b.due(3.0, ())                                   # exactly one period later
    b = BeaconSchedule(period_s=10.0, contact_s=5.0)
    b.due(0.0, {"r2"})
    assert not b.due(5.0, {"r2"})                           # 5.0 s ago: still the same contact
    assert b.due(10.01 + 5.0, {"r2"})                       # more than 5 s unseen: new
    # reasons at exactly HOLD_S old and exactly near_m away count
    t = 10.0
    assert near_reasons(t, {"a": (t - peer_feed.HOLD_S, 1.5)}, {"b": (t - peer_feed.HOLD_S, 1.5)},
                        {"c": (1.9, 0.4)}, near_m=1.5) == {"a", "b", "c"}
    # a peer is held until exactly hold_s after its last reason, and its later reason extends the hold
    n = NearPeers(hold_s=3.0)
    n.update(0.0, {"a"})
    assert n.update(3.0, set()) == (set(), set())
    n.update(3.0, {"a"})
    assert n.update(5.9, set()) == (set(), set()) and n.until["a"] == 6.0
