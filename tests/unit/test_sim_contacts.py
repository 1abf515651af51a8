"""The simulator counts contacts: robot-robot and robot-world, debounced into events."""

from __future__ import annotations

import msgspec
import pytest

from fleetlib.config import FleetCfg
from sim_server.sim import ContactCounter, Simulator

WALLS = [{"from": [-3, -3], "to": [3, -3]}, {"from": [3, -3], "to": [3, 3]},
         {"from": [3, 3], "to": [-3, 3]}, {"from": [-3, 3], "to": [-3, -3]}]


def _sim(robots, landmarks=()) -> Simulator:
    cfg = msgspec.convert({"world": {"walls": WALLS, "landmarks": list(landmarks)}, "robots": robots}, FleetCfg)
    return Simulator(cfg, cameras=False)


def _drive(sim: Simulator, seconds: float, cmds: dict[str, tuple[float, float]]) -> None:
    while sim.t < seconds - 1e-9:
        for n, (v, w) in cmds.items():
            sim.command(n, v, w)
        sim.step()


def test_head_on_robots_and_a_wall():
    sim = _sim([{"name": "a", "pose": [-1.0, 0.0, 0.0]}, {"name": "b", "pose": [1.0, 0.0, 3.14159265]},
                {"name": "c", "pose": [0.0, 2.0, 1.5707963]}])
    try:
        _drive(sim, 1.0, {"a": (0.0, 0.0), "b": (0.0, 0.0), "c": (0.0, 0.0)})
        assert sim.contacts.counts == {"robot_robot": 0, "robot_world": 0}      # standing still: nothing
        _drive(sim, 8.0, {"a": (0.4, 0.0), "b": (0.4, 0.0), "c": (0.4, 0.0)})   # a, b meet; c hits the wall
        assert sim.contacts.counts == {"robot_robot": 1, "robot_world": 1}      # pushing on: still one event each
        assert sim.contacts.per_robot == {"a": 1, "b": 1, "c": 1}
        (t_wall, kind_w, _, who), (t_meet, kind_r, a, b) = sim.contacts.events
        assert (kind_w, who, kind_r, a, b) == ("robot_world", "c", "robot_robot", "a", "b")
        # each at 0.4 m/s after a 0.4 s ramp (1 m/s^2, 0.08 m): c covers 0.773 m to the wall's face,
        # a and b 0.823 m each (2 m less two radii, halved), from t = 1 s
        assert t_wall == pytest.approx(1.0 + 0.4 + (0.773 - 0.08) / 0.4, abs=0.02)
        assert t_meet == pytest.approx(1.0 + 0.4 + (0.823 - 0.08) / 0.4, abs=0.02)
        # with each event, the robots' true poses and driven twists as it began: a and b face
        # each other 2 radii apart at 0.4 m/s, c at the wall; no state for the wall
        s_wall, s_meet = sim.contacts.states
        assert set(s_wall) == {"c"} and set(s_meet) == {"a", "b"}
        xa, ya, tha, va, wa = s_meet["a"]
        xb, yb, thb, vb, wb = s_meet["b"]
        assert xb - xa == pytest.approx(2 * 0.177, abs=0.02) and abs(ya) < 1e-3 and abs(yb) < 1e-3
        assert va == pytest.approx(0.4) and vb == pytest.approx(0.4) and wa == wb == 0.0
        assert abs(tha) < 1e-3 and abs(abs(thb) - 3.14159265) < 1e-3
        assert s_wall["c"][3] == pytest.approx(0.4) and s_wall["c"][1] > 2.0
    finally:
        sim.close()


def test_landmark_bar_is_world():
    sim = _sim([{"name": "a", "pose": [0.0, 0.0, 0.0]}],
               [{"id": 1, "color": [1, 0, 0], "position": [1.0, 0.0]}])
    try:
        _drive(sim, 4.0, {"a": (0.3, 0.0)})
        assert sim.contacts.counts == {"robot_robot": 0, "robot_world": 1}
    finally:
        sim.close()


def test_counter_debounce():
    c = ContactCounter(["a", "b"], debounce_s=0.25)
    c.update(0.0, {("a", "b")}, {"a", "b"})
    c.update(0.1, set(), {"a", "b"})
    c.update(0.2, {("b", "a")}, {"a", "b"})            # the same pair, either order, within 0.25 s
    assert c.counts["robot_robot"] == 1
    c.update(0.3, set(), {"a", "b"})
    c.update(0.5, set(), {"a", "b"})                   # apart for 0.3 s > 0.25 s: the event ended
    assert c.touching == 0
    c.update(0.6, {("a", "b")}, {"a", "b"})
    c.update(0.6, {("a", "body7")}, {"a", "b"})
    assert c.counts == {"robot_robot": 2, "robot_world": 1} and c.per_robot == {"a": 3, "b": 2}


@pytest.mark.parametrize("gap_m", [0.02])
def test_near_is_not_touching(gap_m):
    sim = _sim([{"name": "a", "pose": [0.0, 0.0, 0.0]}, {"name": "b", "pose": [0.354 + gap_m, 0.0, 0.0]}])
    try:
        _drive(sim, 1.0, {})
        assert sim.contacts.counts == {"robot_robot": 0, "robot_world": 0}
    finally:
        sim.close()
