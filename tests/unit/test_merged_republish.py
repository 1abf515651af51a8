"""An agent's merged map is put again, unchanged, every MERGED_REPUBLISH_S: in a swarm merge
rounds come a minute apart, and a put dropped on a congested router link left that robot's
merged map unseen until the next one (28 of 100 agents' maps, docs/swarms.md)."""

from __future__ import annotations

from pathlib import Path

from fleetlib import config
from fleetlib.constants import MERGED_REPUBLISH_S
from robot_agent.node import Agent

ROOT = Path(__file__).resolve().parents[2]


class Pub:
    def __init__(self) -> None:
        self.puts: list[bytes] = []

    def put(self, data: bytes) -> None:
        self.puts.append(bytes(data))


def _agent() -> Agent:
    cfg = config.load(ROOT / "fleet.toml")
    a = Agent(cfg, cfg.robots[0].name, net=None, state_dir=None)
    a.pub = {"merged": Pub()}
    return a


def test_nothing_is_put_before_a_first_merged_map():
    a = _agent()
    assert not a._republish_merged(1e6) and a.pub["merged"].puts == []


def test_the_last_merged_map_is_put_again_once_per_period_and_never_an_older_one():
    a = _agent()
    a._merged_last = (b"first", 100.0)
    assert not a._republish_merged(100.0 + 0.5 * MERGED_REPUBLISH_S)
    assert a._republish_merged(100.0 + MERGED_REPUBLISH_S)
    assert not a._republish_merged(100.0 + 1.5 * MERGED_REPUBLISH_S)   # the period restarts at each put
    a._merged_last = (b"second", 100.0 + 1.6 * MERGED_REPUBLISH_S)       # a merge round put a newer one
    assert not a._republish_merged(100.0 + 2.0 * MERGED_REPUBLISH_S)
    assert a._republish_merged(100.0 + 2.7 * MERGED_REPUBLISH_S)
    assert a.pub["merged"].puts == [b"first", b"second"]
