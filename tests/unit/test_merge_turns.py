"""Merge turns (merger.exchange, "Turns"): who computes a round, and with whom an agent takes turns."""

from __future__ import annotations

import collections

import pytest

from fleetlib.constants import MERGE_TURNS_MIN_GROUP
from merger.exchange import PeerBook, my_turn, round_index, turn_of

NAMES = [f"r{k:02d}" for k in range(20)]


def test_every_view_of_the_same_group_names_the_same_member():
    for k in range(200):
        who = turn_of(NAMES, k)
        assert who in NAMES
        assert turn_of(list(reversed(NAMES)), k) == who == turn_of(NAMES + NAMES[:3], k)


def test_turns_move_and_are_shared_about_evenly():
    n_rounds = 4000
    count = collections.Counter(turn_of(NAMES, k) for k in range(n_rounds))
    assert set(count) == set(NAMES)
    mean = n_rounds / len(NAMES)
    # a multinomial draw: each member's count within 5 sd of n p (sd = sqrt(n p (1 - p)) = 9.7)
    assert all(abs(c - mean) < 5 * (mean * (1 - 1 / len(NAMES))) ** 0.5 for c in count.values()), count
    repeats = sum(turn_of(NAMES, k) == turn_of(NAMES, k + 1) for k in range(n_rounds))
    assert repeats < 3 * n_rounds / len(NAMES)          # about 1 in 20 by chance, not every round


def test_a_member_leaving_moves_only_its_own_turns():
    rest = [n for n in NAMES if n != "r07"]
    for k in range(500):
        if turn_of(NAMES, k) != "r07":
            assert turn_of(rest, k) == turn_of(NAMES, k)


def test_rounds_are_periods_of_the_shared_clock():
    assert [round_index(t, 2.0) for t in (0.0, 1.999, 2.0, 3.5, 41.0)] == [0, 0, 1, 1, 20]
    with pytest.raises(ValueError):
        turn_of([], 3)


def _book(now: float = 100.0) -> PeerBook:
    b = PeerBook("me")
    b.on_landmarks("a", [1, 2, 3], 1, "a/start", revision=4, now=now)
    b.on_landmarks("b", [2, 3], 1, "b/start", revision=2, now=now)
    b.on_landmarks("c", [3, 9, 10], 1, "c/start", revision=1, now=now)        # one landmark with me...
    b.on_landmarks("d", [9, 10, 11], 1, "d/start", revision=1, now=now)       # ... and c chains d
    b.on_landmarks("far", [50, 51], 1, "far/start", revision=1, now=now)      # linked to nobody
    b.on_landmarks("old", [1, 2], 1, "old/start", now=now)                    # announces no revision
    b.on_landmarks("w", [1, 2, 3], 1, "world", revision=1, now=now)           # a world-frame map
    return b


def test_group_is_the_linked_peers_in_their_own_frames_that_announce_revisions():
    b = _book()
    assert b.group([1, 2, 3], "me/start", 101.0) == ["a", "b", "c", "d", "me"]
    assert b.group([1, 2, 3], "world", 101.0) == []          # known start poses: no turns


def test_a_peer_not_heard_for_three_announcement_periods_leaves_the_group():
    b = _book(now=100.0)
    b.on_landmarks("a", [1, 2, 3], 1, "a/start", revision=5, now=105.0)
    assert b.group([1, 2, 3], "me/start", 105.9) == ["a", "b", "c", "d", "me"]
    assert b.group([1, 2, 3], "me/start", 106.1) == []        # a and me: fewer than three
    b.on_landmarks("b", [2, 3], 1, "b/start", revision=3, now=106.0)
    assert b.group([1, 2, 3], "me/start", 106.1) == ["a", "b", "me"]


def test_turns_need_a_group_of_three():
    assert MERGE_TURNS_MIN_GROUP == 3
    b = PeerBook("me")
    b.on_landmarks("a", [1, 2], 1, "a/start", revision=1, now=0.0)
    assert b.group([1, 2], "me/start", 0.0) == []             # two robots: both compute every round
    b.on_landmarks("b", [1, 2], 1, "b/start", revision=1, now=0.0)
    assert b.group([1, 2], "me/start", 0.0) == ["a", "b", "me"]


def test_an_agent_computes_its_own_turns_and_after_a_silent_turn_holder():
    group = ["a", "b", "c"]
    mine = [k for k in range(60) if turn_of(group, k) == "a"]
    assert 5 < len(mine) < 40
    for k in range(60):
        t = 2.0 * k
        # a new consensus 1 s ago: a computes exactly its own turns
        assert my_turn(group, k, "a", t, t - 1.0, 10.0) == (k in mine)
        # none for merge_refresh_s (the member whose turn it was is silent): every round
        assert my_turn(group, k, "a", t, t - 10.0, 10.0)
        assert my_turn([], k, "a", t, t, 10.0)                  # no turns: every round
        # for a period after the view changed (d joined), also the turns the previous view gave it
        new = group + ["d"]
        before = turn_of(group, k) == "a"
        now = turn_of(new, k) == "a"
        assert my_turn(new, k, "a", t, t - 1.0, 10.0, group, changed_at=t - 1.9, period_s=2.0) == (before or now)
        assert my_turn(new, k, "a", t, t - 1.0, 10.0, group, changed_at=t - 2.0, period_s=2.0) == now
    # whichever of the two views a peer holds, the member it names computes
    for k in range(200):
        computing = {m for m in group + ["d"]
                     if my_turn(group + ["d"] if m != "c" else group, k, m, 0.0, -1.0, 10.0,
                                group if m != "c" else [], changed_at=-0.5, period_s=2.0)}
        assert turn_of(group, k) in computing or turn_of(group + ["d"], k) in computing
        assert len(computing) <= 2
