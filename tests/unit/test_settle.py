"""The end of a run waits for the agents' last merge rounds (fleet.settle.pending) and the
peer book says what a round has not caught up with (merger.exchange.PeerBook.outstanding)."""

from __future__ import annotations

from fleet.settle import pending
from merger.exchange import PeerBook


def stats(name, rev, *, stamp=30.0, current=True, rounds=5, seen=None, held=None, due=()):
    return {"robot": name, "stamp": stamp, "revision": rev, "posterior_current": current, "merge_rounds": rounds,
            "merge_seen": dict(seen or {}), "merge_held": dict(held or {}), "merge_due": list(due)}


LAST = {"a": 30.0, "b": 30.0}


def settled_pair():
    return {"a": stats("a", 9, seen={"a": 9, "b": 4}, held={"a": 9, "b": 4}),
            "b": stats("b", 4, seen={"a": 9, "b": 4}, held={"a": 9, "b": 4})}


def test_both_merged_the_final_posteriors_of_both():
    assert pending(settled_pair(), LAST) == {}


def test_a_round_on_a_peer_s_older_revision_is_not_the_end():
    st = settled_pair()
    st["a"]["merge_held"]["b"] = 3                          # merged b's revision 3, b serves 4
    assert pending(st, LAST) == {"a": "a merge round with the final posteriors of b"}
    st = settled_pair()
    st["b"]["merge_seen"]["a"] = 8                          # b has not heard of a's revision 9
    assert pending(st, LAST) == {"b": "a merge round with the final posteriors of a"}
    st = settled_pair()
    st["a"]["merge_held"]["a"] = 8                          # its own older posterior
    assert list(pending(st, LAST)) == ["a"]


def test_a_peer_due_or_a_posterior_without_the_last_step_waits():
    st = settled_pair()
    st["b"]["merge_due"] = ["a"]
    assert pending(st, LAST) == {"b": "the posteriors of a"}
    st = settled_pair()
    st["a"]["posterior_current"] = False
    out = pending(st, LAST)
    assert out["a"] == "its posterior of the last step"
    st = settled_pair()
    assert list(pending(st, {"a": 30.5, "b": 30.0})) == ["a"]   # a pose after the stats' step
    assert pending({"a": None, **{"b": settled_pair()["b"]}}, LAST)["a"] == "no stats yet"


def test_merging_off_or_no_linked_peer_is_settled_alone():
    assert pending({"a": stats("a", 3, rounds=-1)}, {"a": 30.0}) == {}
    # a robot that links to nobody: its round saw b's final revision and had nothing to pull
    st = {"a": stats("a", 2, seen={"a": 2, "b": 4}, held={"a": 2}), "b": stats("b", 4, seen={"a": 2, "b": 4},
                                                                                held={"b": 4})}
    assert pending(st, LAST) == {}


def test_outstanding_is_what_is_linked_and_not_held():
    book = PeerBook("a", min_common=2)
    book.on_landmarks("b", [1, 2, 3], version=1, revision=4)
    book.on_landmarks("c", [7], version=1, revision=2)      # shares one landmark: not linked
    seen, due = book.outstanding([1, 2, 7], "a/start")
    assert seen == {"b": 4, "c": 2} and due == ["b"]
    book.peer("b").pulled_revision = 4
    assert book.outstanding([1, 2, 7], "a/start")[1] == []
    book.on_landmarks("b", [1, 2, 3], version=2, revision=5)  # a newer posterior announced
    assert book.outstanding([1, 2, 7], "a/start")[1] == ["b"]
    book.on_rejected("b", "forged", now=0.0)                  # a rejected revision is not due again
    assert book.outstanding([1, 2, 7], "a/start")[1] == []
    # an older agent without revisions: due on a new list version
    book.on_landmarks("d", [1, 2], version=3)
    assert book.outstanding([1, 2], "a/start")[1] == ["d"]
