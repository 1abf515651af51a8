"""The default fleet.toml is the seed's world and its robots see what the seed says.

Each robot's planned path (``fleet.visibility.planned_poses``: start pose, turn in place
to face each waypoint, straight lines between them) is sampled, and at every sample:
- "surely visible": the centre of the target inside a cone 6 deg narrower than the
  camera's, 0.6 .. 4.7 m deep, with every occluder grown by 5 cm (other robots included,
  at their planned positions at that time);
- "possibly visible": any part of the ball inside a cone 8 deg wider, at any distance up to
  50 m (the RGB image shows a ball beyond the depth range), occluders shrunk by 5 cm, from
  the pose and from poses shifted by +-0.15 m and +-3 deg (the robot drifts from its plan).
Required sightings must be sure, forbidden ones impossible.
"""

from __future__ import annotations

import itertools
import math
import tomllib

import msgspec
import pytest
from testkit import ROOT

from fleet import cli
from fleet.new import SEED_WORLD_TOML
from fleet.visibility import Seen, planned_poses, pose_at, visible
from fleetlib import config

FLEET = ROOT / "fleet.toml"
EXAMPLES = [ROOT / "examples" / "five_turtlebots.toml", ROOT / "examples" / "three_turtlebots.toml"]

SURE = dict(hfov_deg=57.0 - 6.0, depth_min_m=0.6, depth_max_m=4.7, occluder_pad_m=0.05)
LOOSE = dict(hfov_deg=57.0 + 8.0, depth_min_m=0.3, depth_max_m=50.0, occluder_pad_m=-0.05, any_part=True)
SHIFTS = list(itertools.product((-0.15, 0.0, 0.15), (-0.15, 0.0, 0.15), (-math.radians(3), 0.0, math.radians(3))))


def _plans(cfg):
    return {r.name: planned_poses(r) for r in cfg.robots}


def sure_sightings(cfg) -> dict[str, dict[object, float]]:
    """robot -> {landmark id or robot name: first time it is surely visible}."""
    plans = _plans(cfg)
    out: dict[str, dict[object, float]] = {}
    for name, plan in plans.items():
        first: dict[object, float] = {}
        for t, x, y, th in plan:
            others = {n: pose_at(p, t) for n, p in plans.items() if n != name}
            seen = visible(cfg, (x, y, th), others, **SURE)
            for k in (*seen.landmarks, *seen.robots):
                first.setdefault(k, t)
        out[name] = first
    return out


def possible_landmarks(cfg, name: str, shifts=SHIFTS) -> dict[int, float]:
    """landmark id -> first time any part of it could be in view of robot ``name``."""
    (robot,) = [r for r in cfg.robots if r.name == name]
    first: dict[int, float] = {}
    for t, x, y, th in planned_poses(robot):
        for dx, dy, dth in shifts:
            for k in visible(cfg, (x + dx, y + dy, th + dth), **LOOSE).landmarks:
                first.setdefault(k, t)
    return first


@pytest.fixture(scope="module")
def cfg():
    return config.load(FLEET)


@pytest.fixture(scope="module")
def sure(cfg):
    return sure_sightings(cfg)


def test_default_fleet_passes_check(capsys):
    assert cli.main(["check", str(FLEET)]) == 0, capsys.readouterr().err


def test_seed_world(cfg):
    """Section 3.6.1: four grey walls, two obstacles, Table 3.1's six landmarks."""
    assert len(cfg.world.walls) == 4 and all(w.color == [0.5, 0.5, 0.5] for w in cfg.world.walls)
    assert len(cfg.world.obstacles) == 2
    table_3_1 = {1: ([1, 0, 0], [3.5, 0.2]), 2: ([0, 1, 0], [1.8, 3.0]), 3: ([0, 0, 1], [-1.4, 3.0]),
                 4: ([1, 1, 0], [-3.1, 0.2]), 5: ([0, 1, 1], [-1.4, -2.6]), 6: ([1, 0, 1], [1.8, -2.6])}
    assert {lm.id: (lm.color, lm.position) for lm in cfg.world.landmarks} == table_3_1
    assert all(lm.radius_m == 0.10 and lm.height_m == 0.30 for lm in cfg.world.landmarks)
    assert [r.name for r in cfg.robots] == ["turtlebot1", "turtlebot2"]
    assert cfg.slam.initial_pose == "unknown"
    cam = cfg.sensors.camera
    assert (cam.hfov_deg, cam.depth_min_m, cam.depth_max_m, cam.mount_height_m) == (57.0, 0.5, 5.0, 0.30)
    assert all(w.height_m > cam.mount_height_m for w in cfg.world.walls)
    assert all(o.height_m > cam.mount_height_m for o in cfg.world.obstacles)


def test_fleet_new_world_is_the_default_world():
    world = tomllib.loads(SEED_WORLD_TOML)["world"]
    assert world == tomllib.loads(FLEET.read_text())["world"]


def test_turtlebot1_sees_1_3_4_5_then_6(cfg, sure):
    seen = sure["turtlebot1"]
    assert {k for k in seen if isinstance(k, int)} == {1, 3, 4, 5, 6}
    possible = possible_landmarks(cfg, "turtlebot1")
    assert set(possible) == {1, 3, 4, 5, 6}, "turtlebot1 must never see landmark 2"
    # "Sharing only landmark 1 at first": landmark 6 comes into view after 1, 3, 4 and 5.
    assert possible[6] > max(seen[k] for k in (1, 3, 4, 5))


def test_turtlebot2_sees_1_2_6_never_3_4_5(cfg, sure):
    seen = sure["turtlebot2"]
    assert {k for k in seen if isinstance(k, int)} == {1, 2, 6}
    assert set(possible_landmarks(cfg, "turtlebot2")) == {1, 2, 6}


def test_robots_see_each_other(cfg, sure):
    """Robot-to-robot sightings, robust to timing: at t = 0 turtlebot1 sees turtlebot2, and
    from their parking spots on, both see each other."""
    assert sure["turtlebot1"]["turtlebot2"] == 0.0
    final = {r.name: planned_poses(r)[-1][1:] for r in cfg.robots}
    for name, pose in final.items():
        seen = visible(cfg, pose, final, self_name=name, **SURE)
        assert seen.robots == frozenset(final) - {name}
    # at t = 0, before anybody moved
    start = {r.name: tuple(r.pose) for r in cfg.robots}
    assert "turtlebot2" in visible(cfg, start["turtlebot1"], start, self_name="turtlebot1", **SURE).robots


def test_obstacles_do_occlusion_work(cfg):
    """Without O1 turtlebot1 would see landmark 2; without O2 turtlebot2 would see landmark 5."""
    def without(k):
        obstacles = [o for i, o in enumerate(cfg.world.obstacles) if i != k]
        return msgspec.structs.replace(cfg, world=msgspec.structs.replace(cfg.world, obstacles=obstacles))

    assert 2 in possible_landmarks(without(0), "turtlebot1", shifts=[(0.0, 0.0, 0.0)])
    assert 5 in possible_landmarks(without(1), "turtlebot2", shifts=[(0.0, 0.0, 0.0)])


def _clearance(cfg, robot) -> float:
    """Smallest gap between the robot's body and a wall, obstacle or landmark ball along its plan."""
    gap = math.inf
    for _, x, y, _ in planned_poses(robot):
        for w in cfg.world.walls:
            gap = min(gap, config.seg_point_dist((x, y), tuple(w.from_), tuple(w.to)) - w.thickness_m / 2)
        for o in cfg.world.obstacles:
            gap = min(gap, config.box_point_dist((x, y), tuple(o.center), tuple(o.size)))
        for lm in cfg.world.landmarks:
            gap = min(gap, math.dist((x, y), lm.position) - lm.radius_m)
    return gap - config.ROBOT_RADIUS_M


@pytest.mark.parametrize("path", [FLEET, *EXAMPLES], ids=lambda p: p.name)
def test_paths_are_safe_and_short(path):
    cfg = config.load(path)
    plans = _plans(cfg)
    for r in cfg.robots:
        assert _clearance(cfg, r) >= 0.3, r.name
        assert plans[r.name][-1][0] < cfg.sim.duration_s / 2, r.name   # time to accelerate, settle
    # No two robots come close along their timed plans.
    times = sorted({t for p in plans.values() for t, *_ in p})
    for a, b in itertools.combinations(plans, 2):
        d = min(math.dist(pose_at(plans[a], t)[:2], pose_at(plans[b], t)[:2]) for t in times)
        assert d >= 2 * config.ROBOT_RADIUS_M + 0.5, (a, b, d)


def test_demo_duration(cfg):
    assert 60.0 <= cfg.sim.duration_s <= 90.0


# What the examples' header comments say each robot sees.
EXAMPLE_SIGHTINGS = {
    "five_turtlebots.toml": {"turtlebot1": {1, 3, 4, 6, 7, 8}, "turtlebot2": {1, 2, 3, 7, 8},
                             "turtlebot3": {2, 3, 4, 5, 8}, "turtlebot4": {3, 4, 5}, "turtlebot5": {1, 6, 7}},
    "three_turtlebots.toml": {"turtlebot1": {1, 3, 4, 6, 7, 8}, "turtlebot2": {1, 2, 6, 7},
                              "turtlebot3": {2, 3, 4, 5, 8}},
}


@pytest.mark.parametrize("path", EXAMPLES, ids=lambda p: p.name)
def test_examples_share_landmarks_in_a_connected_chain(path, capsys):
    assert cli.main(["check", str(path)]) == 0, capsys.readouterr().err
    cfg = config.load(path)
    sure = sure_sightings(cfg)
    lms = {n: {k for k in s if isinstance(k, int)} for n, s in sure.items()}
    assert lms == EXAMPLE_SIGHTINGS[path.name]
    for n, s in lms.items():
        assert len(s) >= 2, (n, s)
    linked = {(a, b) for a, b in itertools.permutations(lms, 2) if len(lms[a] & lms[b]) >= 2}
    for n in lms:
        assert any(a == n for a, _ in linked), f"{n} shares < 2 landmarks with every other robot"
    # the overlap graph connects every robot
    reached, frontier = {cfg.robots[0].name}, [cfg.robots[0].name]
    while frontier:
        a = frontier.pop()
        for x, b in linked:
            if x == a and b not in reached:
                reached.add(b)
                frontier.append(b)
    assert reached == set(lms)


def test_five_turtlebots_table_4_1():
    cfg = config.load(EXAMPLES[0])
    assert {r.name: tuple(r.pose[:2]) for r in cfg.robots} == {
        "turtlebot1": (0.0, 0.0), "turtlebot2": (2.0, 2.0), "turtlebot3": (-2.0, 2.0),
        "turtlebot4": (-2.0, -2.0), "turtlebot5": (2.0, -2.0)}
    table_3_1 = {lm.id: lm.position for lm in config.load(FLEET).world.landmarks}
    assert {lm.id: lm.position for lm in cfg.world.landmarks if lm.id <= 6} == table_3_1


# ---------------------------------------------------------------------------
# The visibility helper on hand-made scenes
# ---------------------------------------------------------------------------

def _scene(**world):
    return msgspec.convert({"world": world, "robots": [{"name": "a", "pose": [0, 0, 0]}]}, config.FleetCfg)


def test_visible_hand_cases():
    lm = lambda i, x, y: {"id": i, "color": [i / 10, 0, 1], "position": [x, y]}  # noqa: E731
    cfg = _scene(landmarks=[lm(1, 2, 0), lm(2, -2, 0), lm(3, 6, 0), lm(4, 0.35, -0.15), lm(5, 2, 1.15), lm(6, 2, 0.9)])
    # ahead: 1; behind: 2; too far: 3; too near: 4; atan(1.15/2) = 29.9 deg > 28.5: 5; 24 deg: 6
    assert visible(cfg, (0, 0, 0)) == Seen(frozenset({1, 6}), frozenset())
    assert visible(cfg, (0, 0, math.pi)).landmarks == {2}
    assert 5 in visible(cfg, (0, 0, 0), any_part=True).landmarks     # part of the ball is in the cone
    box = _scene(landmarks=[lm(1, 2, 0)], obstacles=[{"center": [1, 0], "size": [0.2, 0.2]}])
    assert visible(box, (0, 0, 0)).landmarks == set()
    assert visible(box, (0, 0.05, 0)).landmarks == set()               # still behind the box
    assert visible(box, (0, 0.5, 0)).landmarks == {1}                  # the ray passes beside it
    assert visible(box, (0, 0.5, 0), occluder_pad_m=0.2).landmarks == set()   # unless the box is fatter
    wall = _scene(landmarks=[lm(1, 2, 0)], walls=[{"from": [1, -1], "to": [1, 1]}])
    assert visible(wall, (0, 0, 0)).landmarks == set()
    robots = {"a": (0, 0, 0), "b": (3, 0, 0), "c": (1.5, 0, 0)}
    cfg2 = _scene(landmarks=[lm(1, 4, 0)])
    seen = visible(cfg2, robots["a"], robots, self_name="a")
    assert seen.robots == {"c"} and seen.landmarks == set()           # c hides b and the landmark


def test_planned_poses_turn_then_drive():
    r = config.RobotCfg(name="a", pose=[0, 0, 0], waypoints=[[0, 1], [1, 1]], max_speed_mps=0.5, max_turn_rps=1.0)
    plan = planned_poses(r)
    assert plan[0] == (0.0, 0.0, 0.0, 0.0)
    t, x, y, th = plan[-1]
    assert (x, y, th) == pytest.approx((1, 1, 0.0), abs=1e-9)
    assert t == pytest.approx(math.pi / 2 * 2 + 2 / 0.5)            # two quarter turns, 2 m
    # the first quarter turn happens in place
    assert all((p[1], p[2]) == (0.0, 0.0) for p in plan if p[0] <= math.pi / 2)
    spin = planned_poses(config.RobotCfg(name="s", pose=[1, 2, 0], behavior="spin"))
    assert {(p[1], p[2]) for p in spin} == {(1.0, 2.0)}
    assert max(p[3] for p in spin) == pytest.approx(2 * math.pi * 0.999)
