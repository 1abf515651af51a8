"""The fleet file: strict decoding, every problem at once with FILE:LINE: path, `fleet check`
and `fleet new`, and the default marker colours.

Each bad-file case marks the offending line with ``# HERE``; the test checks that
`fleet check` exits 2 and prints ``FILE:LINE: path: ...`` for exactly that line and path.
"""

from __future__ import annotations

import itertools
import math
import re
import subprocess
import sys

import msgspec
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from testkit import ROOT, fleet_toml

from fleet import cli
from fleetlib import config
from fleetlib.config import (
    MARKER_COLOR_MIN_DIST,
    MARKER_MARKER_MIN_DIST,
    FleetCfg,
    LandmarkCfg,
    RobotCfg,
    WorldCfg,
    marker_distance,
)
from fleetlib.errors import ConfigError

# Only the fields of the contract (docs/interfaces.md, "Fleet file"), with a second landmark and robot.
BASE = fleet_toml(
    [{"name": "turtlebot1", "pose": [-1.0, 0.0, 0.0], "behavior": "waypoints", "waypoints": [[0.0, 1.5], [-2.0, 1.5]]},
     {"name": "turtlebot2", "pose": [2.0, -1.0, 0.0], "behavior": "spin"}],
    [(1, [1.0, 0.0, 0.0], [3.5, 0.2]), (2, [0.0, 1.0, 0.0], [1.8, 3.0])],
    walls=[([-4.0, -3.5], [4.0, -3.5])], obstacles=[([0.5, 1.2], [0.6, 0.6])],
    tables={"sim": {"seed": 7, "duration_s": 120.0}, "slam": {"initial_pose": "unknown"},
            "network": {"listen": ["tcp/127.0.0.1:7447"]}},
    blank_lines=True)

BOUNDS = '[world]\nbounds = [[-4.0, -4.0], [4.0, 4.0]]\n\n[[world.walls]]'


def edit(old: str, new: str, count: int = 1, text: str = BASE) -> str:
    assert old in text, old
    return text.replace(old, new, count)


def marked_line(text: str) -> int:
    (line,) = [i + 1 for i, ln in enumerate(text.splitlines()) if "# HERE" in ln]
    return line


def run_check(tmp_path, text: str, capsys, name: str = "fleet.toml") -> tuple[int, str, str]:
    path = tmp_path / name
    path.write_text(text)
    rc = cli.main(["check", str(path)])
    out = capsys.readouterr()
    return rc, out.out, out.err


# (case id, edited text, path reported). The expected line is the one marked `# HERE`.
BAD_CASES = [
    ("wrong-type", edit('pose = [2.0, -1.0, 0.0]', 'pose = [2.0, -1.0, "east"]  # HERE'), "robots[1].pose[2]"),
    ("wrong-type-table", "slam = 3  # HERE\n" + edit('[slam]\ninitial_pose = "unknown"', ''), "slam"),
    ("sigma-not-positive", edit('initial_pose = "unknown"', 'initial_pose = "unknown"\nrange_sigma_m = 0.0  # HERE'),
     "slam.range_sigma_m"),
    ("rate-not-positive", BASE + "\n[sensors.camera]\nrate_hz = -10.0  # HERE\n", "sensors.camera.rate_hz"),
    ("size-not-positive", edit("size = [0.6, 0.6]", "size = [0.6, 0.0]  # HERE"), "world.obstacles[0].size[1]"),
    ("nan", edit("duration_s = 120.0", "duration_s = nan  # HERE"), "sim.duration_s"),
    ("colour-out-of-range", edit("color = [0.0, 1.0, 0.0]", "color = [0.0, 1.5, 0.0]  # HERE"),
     "world.landmarks[1].color"),
    ("colour-length", edit("color = [0.0, 1.0, 0.0]", "color = [0.0, 1.0]  # HERE"), "world.landmarks[1].color"),
    ("pose-length", edit("pose = [2.0, -1.0, 0.0]", "pose = [2.0, -1.0]  # HERE"), "robots[1].pose"),
    ("position-length", edit("position = [1.8, 3.0]", "position = [1.8, 3.0, 0.3]  # HERE"),
     "world.landmarks[1].position"),
    ("waypoint-length", edit("waypoints = [[0.0, 1.5], [-2.0, 1.5]]", "waypoints = [\n  [0.0, 1.5],\n  [-2.0],  # HERE\n]"),
     "robots[0].waypoints[1]"),
    ("bounds-invalid", edit("[[world.walls]]", '[world]\nbounds = [[4.0, -4.0], [-4.0, 4.0]]  # HERE\n\n[[world.walls]]'),
     "world.bounds"),
    ("unknown-key", edit('behavior = "spin"', 'behaviour = "spin"  # HERE'), "robots[1].behaviour"),
    ("unknown-section", BASE + "\n[sensor]  # HERE\nrate_hz = 3.0\n", "sensor"),
    ("behavior", edit('behavior = "spin"', 'behavior = "dance"  # HERE'), "robots[1].behavior"),
    ("initial-pose", edit('initial_pose = "unknown"', 'initial_pose = "guess"  # HERE'), "slam.initial_pose"),
    ("network-mode", edit('[network]', '[network]\nmode = "router"  # HERE'), "network.mode"),
    ("duplicate-robot-name", edit('name = "turtlebot2"', 'name = "turtlebot1"  # HERE'), "robots[1].name"),
    ("name-not-a-chunk", edit('name = "turtlebot2"', 'name = "turtle/bot2"  # HERE'), "robots[1].name"),
    ("name-with-space", edit('name = "turtlebot2"', 'name = "turtle bot"  # HERE'), "robots[1].name"),
    ("same-start", edit("pose = [2.0, -1.0, 0.0]", "pose = [-1.0, 0.0, 1.0]  # HERE"), "robots[1].pose"),
    ("overlapping-start", edit("pose = [2.0, -1.0, 0.0]", "pose = [-0.7, 0.1, 0.0]  # HERE"), "robots[1].pose"),
    ("robot-in-wall", edit("pose = [2.0, -1.0, 0.0]", "pose = [2.0, -3.4, 0.0]  # HERE"), "robots[1].pose"),
    ("robot-in-obstacle", edit("pose = [2.0, -1.0, 0.0]", "pose = [0.5, 0.9, 0.0]  # HERE"), "robots[1].pose"),
    ("robot-outside-default-bounds", edit("pose = [2.0, -1.0, 0.0]", "pose = [6.0, -1.0, 0.0]  # HERE"), "robots[1].pose"),
    ("robot-outside-bounds", edit("pose = [2.0, -1.0, 0.0]", "pose = [3.9, -1.0, 0.0]  # HERE",
                                  text=edit("[[world.walls]]", BOUNDS)), "robots[1].pose"),
    ("robot-on-landmark", edit("pose = [2.0, -1.0, 0.0]", "pose = [3.3, 0.3, 0.0]  # HERE"), "robots[1].pose"),
    ("waypoint-in-obstacle", edit("waypoints = [[0.0, 1.5], [-2.0, 1.5]]", "waypoints = [[0.0, 1.5], [0.7, 1.0]]  # HERE"),
     "robots[0].waypoints[1]"),
    ("waypoint-outside", edit("waypoints = [[0.0, 1.5], [-2.0, 1.5]]", "waypoints = [[0.0, 1.5],\n  [-9.0, 1.5]]  # HERE"),
     "robots[0].waypoints[1]"),
    ("landmark-in-obstacle", edit("position = [1.8, 3.0]", "position = [0.75, 1.0]  # HERE"), "world.landmarks[1].position"),
    ("landmark-in-wall", edit("position = [1.8, 3.0]", "position = [1.8, -3.42]  # HERE"), "world.landmarks[1].position"),
    ("landmark-outside", edit("position = [1.8, 3.0]", "position = [1.8, 3.95]  # HERE", text=edit("[[world.walls]]", BOUNDS)),
     "world.landmarks[1].position"),
    ("duplicate-landmark-id", edit("id = 2", "id = 1  # HERE"), "world.landmarks[1].id"),
    ("duplicate-landmark-colour", edit("color = [0.0, 1.0, 0.0]", "color = [1.0, 0.05, 0.0]  # HERE"),
     "world.landmarks[1].color"),
    ("duplicate-marker-colour", edit('behavior = "spin"', 'behavior = "spin"\nmarker_color = [1.0, 0.5, 0.0]  # HERE',
                                     text=edit('behavior = "waypoints"', 'behavior = "waypoints"\nmarker_color = [1.0, 0.5, 0.0]')),
     "robots[1].marker_color"),
    ("marker-like-landmark", edit('behavior = "spin"', 'behavior = "spin"\nmarker_color = [0.6, 0.0, 0.0]  # HERE'),
     "robots[1].marker_color"),
    ("toml-syntax", edit("seed = 7", "seed = = 7  # HERE"), "toml"),
    ("missing-required", edit('name = "turtlebot2"\n', ""), "robots[1]"),
]


@pytest.mark.parametrize("text,path", [c[1:] for c in BAD_CASES], ids=[c[0] for c in BAD_CASES])
def test_bad_file_reports_file_line_and_path(tmp_path, capsys, text, path):
    rc, out, err = run_check(tmp_path, text, capsys)
    assert rc == 2
    file = str(tmp_path / "fleet.toml")
    line = marked_line(text) if "# HERE" in text else None
    prefix = f"{file}:{line}: {path}: " if line else f"{file}:"
    hits = [ln for ln in err.splitlines() if ln.startswith(prefix) and f": {path}: " in ln]
    assert hits, f"expected a line starting {prefix!r} for {path}; got:\n{err}"
    assert out == ""


def test_missing_required_key_names_the_robot_table(tmp_path, capsys):
    text = edit('name = "turtlebot2"\n', "")
    rc, _, err = run_check(tmp_path, text, capsys)
    header = [i + 1 for i, ln in enumerate(text.splitlines()) if ln == "[[robots]]"][1]
    assert rc == 2
    assert f"fleet.toml:{header}: robots[1]: missing required key 'name'" in err


def test_contract_fields_only_is_valid(tmp_path, capsys):
    rc, out, err = run_check(tmp_path, BASE, capsys)
    assert rc == 0, err
    assert "OK" in out and "2 robots" in out
    cfg = config.loads(BASE)
    # Every other field has its default.
    assert cfg.sensors.camera.hfov_deg == 57.0 and cfg.robots[1].behavior == "spin"
    assert cfg.robots[0].waypoints == [[0.0, 1.5], [-2.0, 1.5]]
    assert cfg.world.walls[0].from_ == [-4.0, -3.5]


def test_minimal_file_is_valid():
    cfg = config.loads('[[robots]]\nname = "a"\npose = [0, 0, 0]\n')
    assert config.world_bounds(cfg) == ((-5.0, -5.0), (5.0, 5.0))
    assert config.robot_index(cfg, "a") == 0


def test_no_robots_is_an_error():
    with pytest.raises(ConfigError) as e:
        config.loads("[sim]\nseed = 1\n")
    assert [p[2] for p in e.value.problems] == ["robots"]


def test_every_problem_at_once(tmp_path, capsys):
    text = BASE
    text = edit("duration_s = 120.0", "duration_s = -1.0", text=text)
    text = edit("seed = 7", "seeed = 7", text=text)
    text = edit("id = 2", "id = 1", text=text)
    text = edit('name = "turtlebot2"', 'name = "turtlebot1"', text=text)
    text = edit('behavior = "spin"', 'behavior = "spinn"', text=text)
    text = edit('pose = [2.0, -1.0, 0.0]', 'pose = [0.5, 1.2, "x"]', text=text)
    text = edit('initial_pose = "unknown"', 'initial_pose = "unkown"', text=text)
    rc, _, err = run_check(tmp_path, text, capsys)
    assert rc == 2
    paths = {ln.split(": ")[1] for ln in err.splitlines() if ln.startswith(str(tmp_path))}
    assert {"sim.duration_s", "sim.seeed", "world.landmarks[1].id", "robots[1].name", "robots[1].behavior",
            "robots[1].pose[2]", "slam.initial_pose"} <= paths
    assert "7 problems" in err
    # ... and in line order
    lines = [int(ln.split(":")[1]) for ln in err.splitlines() if ln.startswith(str(tmp_path))]
    assert lines == sorted(lines)


def test_cross_checks_run_beside_type_errors():
    """A robot whose pose failed to decode is skipped, the others are still checked."""
    text = edit('pose = [2.0, -1.0, 0.0]', 'pose = "here"')
    text = edit("id = 2", "id = 1", text=text)
    with pytest.raises(ConfigError) as e:
        config.loads(text)
    assert {p[2] for p in e.value.problems} == {"robots[1].pose", "world.landmarks[1].id"}


def test_unknown_key_suggests_near_spelling():
    with pytest.raises(ConfigError) as e:
        config.loads(BASE + "\n[sensors.camera]\nhfov_dg = 60.0\n")
    (p,) = e.value.problems
    assert p[2] == "sensors.camera.hfov_dg" and "did you mean 'hfov_deg'?" in p[3]
    with pytest.raises(ConfigError) as e:
        config.loads(edit("[[world.walls]]\nfrom", "[[world.walls]]\nfrm"))
    msgs = {pr[2]: pr[3] for pr in e.value.problems}
    assert "did you mean 'from'?" in msgs["world.walls[0].frm"]
    assert "missing required key 'from'" in msgs["world.walls[0]"]


def test_enum_suggests_near_spelling():
    with pytest.raises(ConfigError) as e:
        config.loads(edit('behavior = "spin"', 'behavior = "wayponts"'))
    assert "did you mean 'waypoints'?" in e.value.problems[0][3]


def test_missing_file_is_exit_2(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert cli.main(["check"]) == 2
    err = capsys.readouterr().err
    assert "no such fleet file: fleet.toml" in err
    assert cli.main(["check", str(tmp_path / "nope.toml")]) == 2
    with pytest.raises(ConfigError):
        config.load(tmp_path / "nope.toml")


def test_check_defaults_to_fleet_toml(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "fleet.toml").write_text(BASE)
    assert cli.main(["check"]) == 0
    assert "fleet.toml: OK" in capsys.readouterr().out


def test_line_locator_paths():
    text = """\
[sim]
seed = 1
[[robots]]
name = "a"
[[robots]]
name = "b"   # a comment with = and [brackets]
pose = [
  1.0,
  2.0,
]
waypoints = [[0, 0],
  [1, 1]]
[robots.extra]
x = 1
[[world.landmarks]]
id = 1
[[world.landmarks]]
id = 2
color = [1, 0, 0]
note = \"\"\"multi
[[robots]]
line\"\"\"
inline = { a = 1, b = [2, 3] }
"""
    lines = config.locate_lines(text)
    assert lines["sim.seed"] == 2
    assert lines["robots[0]"] == 3 and lines["robots[0].name"] == 4
    assert lines["robots[1]"] == 5 and lines["robots[1].name"] == 6
    assert lines["robots[1].pose"] == 7 and lines["robots[1].pose[1]"] == 9
    assert lines["robots[1].waypoints[1]"] == 12
    assert lines["robots[1].extra.x"] == 14
    assert lines["world.landmarks[1].id"] == 18 and lines["world.landmarks[1].color"] == 19
    assert "robots[2]" not in lines           # inside a multi-line string
    assert lines["world.landmarks[1].inline.b[1]"] == 23


def test_frozen_and_typed():
    cfg = config.loads(BASE)
    with pytest.raises(AttributeError):
        cfg.sim = None  # type: ignore[misc]
    assert isinstance(cfg.sim.duration_s, float)


# ---------------------------------------------------------------------------
# fleet new
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("layout", ["grid", "circle", "line"])
@pytest.mark.parametrize("world", ["default", "empty"])
@pytest.mark.parametrize("n", [1, 2, 5])
def test_new_round_trips_through_check(tmp_path, capsys, layout, world, n):
    out = tmp_path / f"{layout}.toml"
    args = ["new", "-n", str(n), "--layout", layout, "--world", world, "-o", str(out)]
    assert cli.main(args) == 0, capsys.readouterr().err
    assert cli.main(["check", str(out)]) == 0, capsys.readouterr().err
    cfg = config.load(out)
    assert [r.name for r in cfg.robots] == [f"turtlebot{k + 1}" for k in range(n)]
    if n > 1:
        d = min(math.dist(a.pose[:2], b.pose[:2]) for a, b in itertools.combinations(cfg.robots, 2))
        assert d == pytest.approx(1.0, abs=1e-3)


def test_new_names_behavior_and_stdout(capsys):
    assert cli.main(["new", "--names", "alpha,beta,gamma", "--behavior", "waypoints", "-o", "-"]) == 0
    text = capsys.readouterr().out
    cfg = config.loads(text)
    assert [r.name for r in cfg.robots] == ["alpha", "beta", "gamma"]
    assert all(r.behavior == "waypoints" and len(r.waypoints) == 2 for r in cfg.robots)


@pytest.mark.parametrize("args,needle", [
    (["-n", "4", "--spacing", "0.3"], "diameter"),                             # overlap
    (["-n", "3", "--layout", "line", "--spacing", "5"], "walls"),               # leaves the walled world
    (["-n", "36", "--spacing", "2", "--world", "empty"], "outside the world"),  # leaves the empty world
    (["-n", "2", "--center", "0.5,1.2", "--exact"], "obstacles[0]"),            # inside an obstacle, kept there
    (["-n", "2", "--names", "a,b,c"], "3 names"),
    (["-n", "2", "--names", "a,a"], "duplicate"),
    (["-n", "2", "--names", "a b,c"], "key chunk"),
    (["-n", "0"], "at least 1"),
    (["--layout", "spiral", "-n", "2"], "invalid choice"),
])
def test_new_refuses(tmp_path, capsys, args, needle):
    out = tmp_path / "f.toml"
    assert cli.main(["new", *args, "-o", str(out)]) == 2
    assert needle in capsys.readouterr().err
    assert not out.exists()


def test_new_never_overwrites_silently(tmp_path, capsys):
    out = tmp_path / "fleet.toml"
    out.write_text("# mine\n")
    assert cli.main(["new", "-n", "2", "-o", str(out)]) == 2
    assert "exists" in capsys.readouterr().err and out.read_text() == "# mine\n"
    assert cli.main(["new", "-n", "2", "-o", str(out), "--force"]) == 0
    assert config.load(out).robots[1].name == "turtlebot2"


def test_new_twenty_robots(tmp_path, capsys):
    out = tmp_path / "twenty.toml"
    assert cli.main(["new", "-n", "20", "--world", "empty", "-o", str(out)]) == 0
    cfg = config.load(out)
    assert len({config.robot_marker_color(cfg, r.name) for r in cfg.robots}) == 20
    _assert_distinct(cfg)


def test_new_default_output_is_fleet_toml(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert cli.main(["new", "-n", "3"]) == 0
    assert cli.main(["check"]) == 0


# ---------------------------------------------------------------------------
# Defaults that depend on the whole file
# ---------------------------------------------------------------------------

def test_world_bounds():
    cfg = config.loads(BASE)
    assert config.world_bounds(cfg) == ((-5.0, -5.0), (5.0, 5.0))     # one wall: +-5 grown to hold it
    square = config.load(ROOT / "fleet.toml")
    (x0, y0), (x1, y1) = config.world_bounds(square)
    assert (x0, x1) == pytest.approx((-4.25, 4.25)) and (y0, y1) == pytest.approx((-3.55, 3.85))
    explicit = config.loads(edit("[[world.walls]]", BOUNDS))
    assert config.world_bounds(explicit) == ((-4.0, -4.0), (4.0, 4.0))


def test_default_markers_seed_world():
    cfg = config.load(ROOT / "fleet.toml")
    colors = [config.robot_marker_color(cfg, r.name) for r in cfg.robots]
    assert len(set(colors)) == 2
    for c in colors:
        assert min(c) == 0.0 and max(c) == 1.0    # pure hues
        for lm in cfg.world.landmarks:
            assert marker_distance(c, lm.color) >= 0.45
    # deterministic
    assert colors == [config.robot_marker_color(config.load(ROOT / "fleet.toml"), r.name) for r in cfg.robots]


def test_explicit_marker_kept_and_avoided():
    text = edit('behavior = "waypoints"', 'behavior = "waypoints"\nmarker_color = [1.0, 0.5, 0.0]')
    cfg = config.loads(text)
    assert config.robot_marker_color(cfg, "turtlebot1") == (1.0, 0.5, 0.0)
    assert marker_distance(config.robot_marker_color(cfg, "turtlebot2"), (1.0, 0.5, 0.0)) >= MARKER_COLOR_MIN_DIST


def test_robot_index_unknown_name():
    with pytest.raises(ConfigError, match="no robot named 'nobody'"):
        config.robot_index(config.loads(BASE), "nobody")


def _fleet(landmark_colors, n_robots) -> FleetCfg:
    lms = [LandmarkCfg(id=i + 1, color=list(c), position=[0.5 * i, 2.0]) for i, c in enumerate(landmark_colors)]
    robots = [RobotCfg(name=f"r{i}", pose=[float(i), 0.0, 0.0]) for i in range(n_robots)]
    return FleetCfg(world=WorldCfg(landmarks=lms), robots=robots)


def _assert_distinct(cfg: FleetCfg) -> None:
    markers = [config.robot_marker_color(cfg, r.name) for r in cfg.robots]
    for m in markers:
        assert all(0.0 <= x <= 1.0 for x in m)
        for lm in cfg.world.landmarks:
            assert marker_distance(m, lm.color) >= MARKER_COLOR_MIN_DIST, (m, lm.color)
    for a, b in itertools.combinations(markers, 2):
        assert marker_distance(a, b) >= MARKER_MARKER_MIN_DIST, (a, b)


unit = st.floats(0.0, 1.0, allow_nan=False)
colors = st.tuples(unit, unit, unit)


@settings(max_examples=150, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(colors, max_size=8), st.integers(1, 5))
def test_default_markers_distinct_from_any_landmarks(landmark_colors, n_robots):
    _assert_distinct(_fleet(landmark_colors, n_robots))


@settings(max_examples=60, deadline=None, derandomize=True)
@given(st.lists(colors, max_size=40), st.integers(1, 8))
def test_check_reports_whenever_a_default_marker_is_too_close(landmark_colors, n_robots):
    """Whatever the file holds: a config that passes the marker check has clearly distinct markers."""
    cfg = _fleet(landmark_colors, n_robots)
    problems = config.check_marker_colors(cfg)
    if not problems:
        _assert_distinct(cfg)
        return
    # every report is a real clash: that robot's marker is too close to a landmark or to an
    # earlier robot's marker
    markers = [config.robot_marker_color(cfg, r.name) for r in cfg.robots]
    for path, _why in problems:
        i = int(re.fullmatch(r"robots\[(\d+)\](\.marker_color)?", path).group(1))
        m = markers[i]
        assert (any(marker_distance(m, lm.color) < MARKER_COLOR_MIN_DIST for lm in cfg.world.landmarks)
                or any(marker_distance(m, markers[j]) < MARKER_MARKER_MIN_DIST for j in range(i))), (path, _why)


@pytest.mark.parametrize("adversary", [
    [(1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 0), (0, 1, 1), (1, 0, 1)],                # Table 3.1
    [(h / 12, 0, 0) for h in range(12)] + [(1, 0.5, 0), (0.5, 0, 1), (0, 1, 0.5)],   # shades of red, more hues
    [tuple(c) for c in itertools.product((0.0, 0.5, 1.0), repeat=3)][:14],           # a coarse grid
    [(1, 1, 1), (0, 0, 0), (0.5, 0.5, 0.5), (1, 0.5, 0), (0.5, 1, 0), (0, 1, 0.5), (0, 0.5, 1), (0.5, 0, 1),
     (1, 0, 0.5)],                                                                     # the tertiary hues
])
def test_default_markers_adversarial(adversary):
    _assert_distinct(_fleet(adversary, 3))


def test_dark_landmark_counts_as_its_hue():
    """A dark red landmark blocks red markers: detectors see shaded balls."""
    assert marker_distance((0.4, 0.0, 0.0), (1.0, 0.0, 0.0)) == pytest.approx(0.0)
    cfg = _fleet([(0.4, 0.0, 0.0)], 1)
    assert marker_distance(config.robot_marker_color(cfg, "r0"), (1, 0, 0)) >= 0.45


def test_checks_are_pure_functions_on_structs():
    cfg = msgspec.convert(
        {"robots": [{"name": "a", "pose": [0, 0, 0]}, {"name": "a", "pose": [0.1, 0, 0]}]}, FleetCfg)
    assert [p for p, _ in config.check_robot_names(cfg)] == ["robots[1].name"]
    assert [p for p, _ in config.check_robot_overlap(cfg)] == ["robots[1].pose"]
    assert config.check_landmark_ids(cfg) == config.check_landmark_colors(cfg) == [] and config.check_inside_world(cfg) == []


def test_config_modules_are_pure():
    code = ("import sys; sys.modules['zenoh'] = None; sys.modules['pybullet'] = None; "
            "import fleetlib.config, fleet.visibility, fleet.new, fleet.check")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT)


# Each cross-field rule's exact message, as `fleet check` prints it (file:line: field: message):
# users read these, so a changed word is a changed contract.
MTLS = '\n[security]\nmode = "mtls"\n'
MESSAGES = [
    (edit('initial_pose = "unknown"', 'initial_pose = "unknown"\nmax_active = 0'),
     'f.toml:7: slam.max_active: must be >= 1, got 0'),
    (edit('listen = ["tcp/127.0.0.1:7447"]', 'listen = ["127.0.0.1:7447"]'),
     "f.toml:9: network.listen[0]: must be a Zenoh endpoint like 'tcp/127.0.0.1:7447', got '127.0.0.1:7447'"),
    (edit('listen = ["tcp/127.0.0.1:7447"]', 'listen = ["tcp/127.0.0.1:7447"]\nconnect = ["localhost:7447"]'),
     "f.toml:10: network.connect[0]: must be a Zenoh endpoint like 'tcp/127.0.0.1:7447', got 'localhost:7447'"),
    (edit('waypoints = [[0.0, 1.5], [-2.0, 1.5]]', 'waypoints = [[0.0, 1.5], [-20.0, 1.5]]'),
     'f.toml:33: robots[0].waypoints[1]: waypoint [-20.0, 1.5] is outside the world bounds [-5, 5] x [-5, 5] '
     '(robot radius 0.177 m)'),
    (BASE + "\n[sensors.camera]\ndepth_min_m = 3.0\ndepth_max_m = 2.0\n",
     'f.toml:42: sensors.camera.depth_max_m: must be > depth_min_m (3.0), got 2.0'),
    (BASE.split("[[robots]]")[0],
     'f.toml:1: robots: the fleet has no robots (add a [[robots]] table with name and pose)'),
    (edit("[[world.walls]]", '[world]\nbounds = [[-4.0, -4.0], [-4.0, 4.0]]\n\n[[world.walls]]'),
     'f.toml:12: world.bounds: must have xmin < xmax and ymin < ymax, got [[-4.0, -4.0], [-4.0, 4.0]]'),
    (edit('pose = [2.0, -1.0, 0.0]', 'pose = [-1.0, 0.2, 1.0]'),
     "f.toml:37: robots[1].pose: overlaps (centres 0.200 m apart, < 0.354 m) robots[0] ('turtlebot1')"),
    (edit('pose = [2.0, -1.0, 0.0]', 'pose = [-1.0, 0.2, 1.0]', text=edit('pose = [-1.0, 0.0, 0.0]', 'pose = [-1.0, 0.0, 0.5]')),
     "f.toml:37: robots[1].pose: overlaps (centres 0.200 m apart, < 0.354 m) robots[0] ('turtlebot1')"),  # headings apart
    (edit('pose = [2.0, -1.0, 0.0]', 'pose = [-1.0, 0.0, 1.0]'),
     "f.toml:37: robots[1].pose: same start position as robots[0] ('turtlebot1')"),
    (BASE + '\n[security]\nmode = "foo"\n', "f.toml:41: security.mode: must be one of 'none', 'mtls', got 'foo'"),
    (BASE + '\n[security]\nmode = "mtl"\n',
     "f.toml:41: security.mode: must be one of 'none', 'mtls', got 'mtl' (did you mean 'mtls'?)"),
    (edit('listen = ["tcp/127.0.0.1:7447"]', 'listen = ["udp/127.0.0.1:7447"]') + MTLS,
     "f.toml:9: network.listen[0]: with security.mode = \"mtls\" every link is TLS: use a tls/ endpoint, "
     "got 'udp/127.0.0.1:7447'"),
    (edit('name = "turtlebot2"', 'name = "sim"') + MTLS,
     "f.toml:36: robots[1].name: 'sim' is an identity of its own with security.mode = \"mtls\" "
     "(sim, operator, observer, router): rename the robot"),
    (edit('behavior = "spin"', 'behavior = "spin"\nmarker_color = [1.0, 0.0, 0.0]'),
     "f.toml:39: robots[1].marker_color: marker_color [1.0, 0.0, 0.0] is too close to world.landmarks[0].color "
     "[1.0, 0.0, 0.0] (distance 0.000 < 0.3)"),
    (edit('behavior = "spin"', 'behavior = "spin"\nmarker_color = [1.0, 0.01234, 0.0]',
          text=edit("color = [1.0, 0.0, 0.0]", "color = [0.98765, 0.0, 0.0]")),
     "marker_color [1.0, 0.012, 0.0] is too close to world.landmarks[0].color [0.98765, 0.0, 0.0] "
     "(distance 0.012 < 0.3)"),
    (edit('behavior = "spin"', 'behavior = "spin"\nmarker_color = [0.0, 0.0, 1.0]',
          text=edit('behavior = "waypoints"', 'behavior = "waypoints"\nmarker_color = [0.0, 0.01234, 0.98765]')),
     "f.toml:40: robots[1].marker_color: marker_color [0.0, 0.0, 1.0] is too close to robots[0]'s marker "
     "[0.0, 0.012, 0.988] (distance 0.012 < 0.15)"),
]


@pytest.mark.parametrize("text,message", MESSAGES, ids=[f"{i}" for i in range(len(MESSAGES))])
def test_each_rule_says_exactly_what_is_wrong(text, message):
    with pytest.raises(ConfigError) as ei:
        config.loads(text, "f.toml")
    assert message in str(ei.value).splitlines() or message in str(ei.value), str(ei.value)
    if message.startswith("f.toml:"):
        assert str(ei.value).splitlines()[0] == message


def test_merge_cpu_budget_is_a_share_of_one_core():
    def with_budget(v):
        return edit('initial_pose = "unknown"', f'initial_pose = "unknown"\nmerge_cpu_budget = {v}')
    assert config.loads(with_budget("0.004")).slam.merge_cpu_budget == 0.004
    assert config.loads(BASE).slam.merge_cpu_budget == 0.1
    for bad in ("1.5", "-0.1"):
        with pytest.raises(ConfigError) as e:
            config.loads(with_budget(bad))
        (p,) = e.value.problems
        assert p[2] == "slam.merge_cpu_budget" and "[0, 1]" in p[3] and p[1] is not None
