"""Perception core (robot_agent/detect.py): pure helpers, and the detector on images rendered
by the simulator's own camera (sim_server.camera.RgbdCamera through pybullet's TinyRenderer, in
the small scenes of tests/render_util.py)."""

from __future__ import annotations

import math
import os
import subprocess
import sys

import numpy as np
import pytest
import render_util as ru  # noqa: E402
from testkit import ROOT

from fleetlib import msgs  # noqa: E402
from robot_agent.detect import (  # noqa: E402
    DetectError,
    DetectorConfig,
    Target,
    backproject,
    check_targets,
    color_hsv,
    detect,
    detect_all,
    fit_center,
    hue_distance_deg,
    pixel_bearing,
    segment,
    targets_from_fleet,
)

HALF_FOV_RAD = math.radians(57.0) / 2.0
COLORS = {1: (1.0, 0.0, 0.0), 2: (0.0, 1.0, 0.0), 3: (0.0, 0.0, 1.0),
          4: (1.0, 1.0, 0.0), 5: (0.0, 1.0, 1.0), 6: (1.0, 0.0, 1.0)}
ORANGE = (1.0, 0.5, 0.0)
PURPLE = (0.5, 0.0, 1.0)
LANDMARKS = [Target.landmark(i, c) for i, c in COLORS.items()]
ALL_TARGETS = LANDMARKS + [Target.robot_band("tb2", ORANGE), Target.robot_band("tb3", PURPLE)]

# Stated bounds per detection: the measured worst cases over the seeded runs below (occluded
# balls and robot bands included), rendered by the simulator's own camera: 0.0156 m and
# 0.0050 rad, with a margin of ~1.4. (Without the camera's half-pixel correction every bearing
# is off by -0.0032 rad: test_error_statistics' bias bound fails.)
RANGE_TOL_M = 0.022
BEARING_TOL_RAD = 0.007


@pytest.fixture
def scene():
    s = ru.Scene()
    yield s
    s.close()


def _run(scene, pose=(0.0, 0.0, 0.0), targets=ALL_TARGETS, cfg=DetectorConfig(), rng=None, **kw):
    rgb, depth, K = scene.render(pose, rng=rng if rng is not None else np.random.default_rng(1), **kw)
    return detect_all(rgb, depth, K.fx, K.fy, K.cx, K.cy, targets, cfg)


def _polar(r, b, pose=(0.0, 0.0, 0.0)):
    a = pose[2] + b
    return (pose[0] + r * math.cos(a), pose[1] + r * math.sin(a))


# --------------------------------------------------------------------------------------
# pure helpers
# --------------------------------------------------------------------------------------
def test_hue_distance_wraps_and_is_symmetric():
    assert hue_distance_deg(359.0, 1.0) == pytest.approx(2.0)
    assert hue_distance_deg(1.0, 359.0) == pytest.approx(2.0)
    assert hue_distance_deg(0.0, 180.0) == pytest.approx(180.0)
    assert hue_distance_deg(10.0, 350.0) == pytest.approx(20.0)
    assert hue_distance_deg(720.0 + 30.0, 30.0) == pytest.approx(0.0)


def test_color_hsv_of_primaries():
    assert color_hsv((1, 0, 0))[0] == pytest.approx(0.0)
    assert color_hsv((0, 1, 0))[0] == pytest.approx(120.0)
    assert color_hsv((0, 0, 1))[0] == pytest.approx(240.0)
    assert color_hsv((1, 0, 1))[0] == pytest.approx(300.0)
    assert color_hsv((0.5, 0.5, 0.5))[1] == pytest.approx(0.0)


def test_backproject_inverts_the_projection():
    rng = np.random.default_rng(3)
    K = ru.intrinsics(160, 120, 57.0)
    P = np.column_stack([rng.uniform(0.5, 5, 50), rng.uniform(-2, 2, 50), rng.uniform(-1, 1, 50)])
    # u = cx + fx*(-y/x), v = cy + fy*(-z/x)
    u = K.cx - K.fx * P[:, 1] / P[:, 0]
    v = K.cy - K.fy * P[:, 2] / P[:, 0]
    np.testing.assert_allclose(backproject(u, v, P[:, 0], K.fx, K.fy, K.cx, K.cy), P, atol=1e-12)


def test_pixel_bearing_signs():
    K = ru.intrinsics()
    assert pixel_bearing(K.cx, K.fx, K.cx) == 0.0
    assert pixel_bearing(0.0, K.fx, K.cx) == pytest.approx(HALF_FOV_RAD)      # left edge: +
    assert pixel_bearing(160.0, K.fx, K.cx) == pytest.approx(-HALF_FOV_RAD)   # right edge: -


@pytest.mark.parametrize("dim", [2, 3])
def test_fit_center_recovers_a_known_centre_from_a_noisy_cap(dim):
    rng = np.random.default_rng(dim)
    c = np.array([3.0, -0.4, 0.1][:dim])
    radius = 0.15
    # Surface points on the cap facing the origin (within 60 deg of the direction to it).
    towards = -c / np.linalg.norm(c)
    pts = []
    while len(pts) < 80:
        n = rng.normal(size=dim)
        n /= np.linalg.norm(n)
        if n @ towards > 0.5:
            pts.append(c + radius * n)
    pts = np.asarray(pts) + rng.normal(0, 0.002, (80, dim))
    c0 = c * 1.1          # behind the visible surface, as the detector starts it
    got, res = fit_center(pts, radius, c0, iterations=20)
    np.testing.assert_allclose(got, c, atol=0.01)
    assert np.sqrt(np.mean(res ** 2)) < 0.004


def test_check_targets_rejects_achromatic_and_ambiguous_colours():
    for grey in [(0.5, 0.5, 0.5), (1, 1, 1), (0, 0, 0), (0.9, 0.8, 0.8)]:
        with pytest.raises(DetectError, match="achromatic"):
            check_targets([Target.landmark(1, grey)])
    with pytest.raises(DetectError, match="indistinguishable"):
        check_targets([Target.landmark(1, (1, 0, 0)), Target.landmark(2, (0.6, 0, 0))])
    with pytest.raises(DetectError, match="duplicate"):
        check_targets([Target.landmark(1, (1, 0, 0)), Target.landmark(1, (0, 1, 0))])
    with pytest.raises(DetectError):
        Target.landmark(1, (2.0, 0, 0))
    check_targets(ALL_TARGETS)
    # Same hue, different saturation: distinguishable (the fleet's default markers do this).
    check_targets([Target.robot_band("a", (0.0, 0.5, 1.0)), Target.robot_band("b", (0.5, 0.75, 1.0))])


def test_targets_of_the_example_fleets_are_detectable():
    from fleetlib import config
    root = str(ROOT)
    for name in ("fleet.toml", "examples/three_turtlebots.toml", "examples/five_turtlebots.toml"):
        fleet = config.load(os.path.join(root, name))        # they ship with the repository
        assert fleet.robots
        for rb in fleet.robots:
            check_targets(targets_from_fleet(fleet, rb.name))


def test_segment_handles_red_hue_wrap():
    # Two reds on either side of hue 0 (350 and 8 deg) and a shaded (dark) red: all red.
    rgb = np.array([[[255, 0, 43], [255, 34, 0], [90, 0, 0], [128, 128, 128], [0, 200, 0]]],
                   dtype=np.uint8)
    labels = segment(rgb, LANDMARKS, DetectorConfig())
    assert labels.tolist() == [[0, 0, 0, -1, 1]]


def test_detect_rejects_bad_inputs():
    K = ru.intrinsics()
    rgb = np.zeros((120, 160, 3), np.uint8)
    with pytest.raises(DetectError):
        detect(rgb, np.zeros((120, 159), np.float32), K.fx, K.fy, K.cx, K.cy, LANDMARKS)
    with pytest.raises(DetectError):
        detect(rgb.astype(np.float32), np.zeros((120, 160), np.float32), K.fx, K.fy, K.cx, K.cy,
               LANDMARKS)
    with pytest.raises(DetectError):
        detect(rgb, np.zeros((120, 160), np.float32), -1.0, K.fy, K.cx, K.cy, LANDMARKS)
    assert detect(rgb, np.zeros((120, 160), np.float32), K.fx, K.fy, K.cx, K.cy, LANDMARKS) == []


def test_core_imports_no_zenoh_or_pybullet():
    code = ("import sys; sys.modules['zenoh'] = None; sys.modules['pybullet'] = None; "
            "import robot_agent.detect")
    subprocess.run([sys.executable, "-c", code], check=True,
                   cwd=ROOT)


def test_detection_to_msg_roundtrips():
    from robot_agent.detect import Detection
    d = Detection(range_m=2.0, bearing_rad=0.1, pixels=40, id=3)
    r = Detection(range_m=1.5, bearing_rad=-0.2, pixels=90, robot="tb2")
    wire = msgs.encode(msgs.Detections(stamp=1.0, detections=[d.to_msg(), r.to_msg()]))
    back = msgs.decode(wire, msgs.Detections)
    assert back.detections[0].id == 3 and back.detections[0].robot is None
    assert back.detections[1].robot == "tb2" and back.detections[1].range == 1.5


def test_config_from_camera():
    from fleetlib.config import CameraCfg
    cfg = DetectorConfig.from_camera(CameraCfg(depth_min_m=0.4, depth_max_m=4.0), min_pixels=20)
    assert (cfg.depth_min_m, cfg.depth_max_m, cfg.depth_noise_m, cfg.min_pixels) == (0.4, 4.0, 0.005, 20)


def test_targets_from_fleet():
    from fleetlib.config import FleetCfg, LandmarkCfg, RobotCfg, WorldCfg
    fleet = FleetCfg(
        world=WorldCfg(landmarks=[LandmarkCfg(id=7, color=[1, 0, 0], position=[1, 1])]),
        robots=[RobotCfg(name="a", pose=[0, 0, 0], marker_color=[1, 0.5, 0]),
                RobotCfg(name="b", pose=[1, 0, 0], marker_color=[0.5, 0, 1]),
                RobotCfg(name="c", pose=[2, 0, 0])])
    ts = targets_from_fleet(fleet, "a")
    assert [t.key for t in ts] == ["id:7", "robot:b", "robot:c"]   # c: the fleet's default colour
    assert ts[1].shape == "cylinder" and ts[1].radius_m == pytest.approx(0.177)
    assert ts[1].color == (0.5, 0.0, 1.0)
    check_targets(ts)


# --------------------------------------------------------------------------------------
# rendered scenes
# --------------------------------------------------------------------------------------
def _max_bearing(r, radius=0.10, margin_px=3, width=160):
    K = ru.intrinsics(width, width * 3 // 4)
    return HALF_FOV_RAD - math.asin(radius / r) - margin_px / K.fx


@pytest.mark.parametrize("width", [160, 320])
def test_known_positions_across_ranges_and_bearings(scene, width):
    pose = (0.3, -0.2, 0.4)
    ranges = [0.8, 1.5, 2.5, 3.5, 4.5] if width == 160 else [1.0, 2.5, 4.5]
    balls = scene.add_ball((0, 0), COLORS[1])
    rng = np.random.default_rng(11)
    for r in ranges:
        bmax = _max_bearing(r, width=width)
        for frac in (-1.0, -0.5, 0.0, 0.5, 1.0):
            b = frac * bmax
            x, y = _polar(r, b, pose)
            scene.move(balls[0], (x, y, 0.30))
            scene.move(balls[1], (x, y, 0.10))
            res = _run(scene, pose, LANDMARKS, rng=rng, width=width, height=width * 3 // 4)
            assert [d.id for d in res.detections] == [1], (r, b, res.rejections)
            d = res.detections[0]
            true_r, true_b = ru.robot_frame(pose, (x, y))
            assert abs(d.range_m - true_r) < RANGE_TOL_M, (r, b, d)
            assert abs(math.remainder(d.bearing_rad - true_b, math.tau)) < BEARING_TOL_RAD, (r, b, d)


def _random_layout(rng, n):
    """n (range, bearing) pairs in the FOV, not clipped, no ball hiding another."""
    out = []
    while len(out) < n:
        r = rng.uniform(0.8, 4.5)
        b = rng.uniform(-1, 1) * _max_bearing(r)
        ang = math.asin(0.10 / r)
        if all(abs(b - b2) > ang + math.asin(0.10 / r2) + 0.04 for r2, b2 in out):
            out.append((r, b))
    return out


def measure_errors(seed: int = 2026, frames: int = 60, per_frame: int = 4) -> np.ndarray:
    """(true range, true bearing, range error, bearing error) for every ball of a seeded run."""
    rng = np.random.default_rng(seed)
    rows = []
    with ru.Scene() as s:
        balls = {i: s.add_ball((100.0 + i, 100.0), c) for i, c in COLORS.items()}
        for _ in range(frames):
            pose = (rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-math.pi, math.pi))
            ids = [int(i) for i in rng.choice(list(COLORS), per_frame, replace=False)]
            for i, (bid, bar) in balls.items():
                s.move(bid, (100.0 + i, 100.0, 0.3))
                s.move(bar, (100.0 + i, 100.0, 0.1))
            truth = {}
            for i, (r, b) in zip(ids, _random_layout(rng, per_frame)):
                x, y = _polar(r, b, pose)
                s.move(balls[i][0], (x, y, 0.30))
                s.move(balls[i][1], (x, y, 0.10))
                truth[i] = (r, b)
            rgb, depth, K = s.render(pose, rng=rng)
            got = {d.id: d for d in detect(rgb, depth, K.fx, K.fy, K.cx, K.cy, LANDMARKS)}
            for i, (r, b) in truth.items():
                d = got.get(i)
                if d is None:
                    rows.append((r, b, math.nan, math.nan))
                else:
                    rows.append((r, b, d.range_m - r, math.remainder(d.bearing_rad - b, math.tau)))
    return np.asarray(rows)


def test_error_statistics():
    """The statement in robot_agent/detect.py's docstring, re-measured (seeded)."""
    e = measure_errors()
    assert e.shape == (240, 4)
    assert not np.isnan(e).any(), "every unoccluded, unclipped ball in range is detected"
    dr, db = e[:, 2], e[:, 3]
    # Measured (seed 2026, the simulator's camera): range bias +0.0046 m, sigma 0.0027 m, max
    # 0.0156 m; bearing bias +0.00001 rad, sigma 0.00055 rad, max 0.0017 rad; beyond 3.5 m range
    # sigma 0.0043 m, bearing sigma 0.0008 rad. Bounds: a margin of ~1.4. The bearing bias bound
    # is the camera-convention check: a half-pixel error is -0.0032 rad.
    assert abs(dr.mean()) < 0.0065 and dr.std() < 0.0038 and np.abs(dr).max() < RANGE_TOL_M
    assert abs(db.mean()) < 0.0004 and db.std() < 0.0008 and np.abs(db).max() < 0.0025
    far = e[:, 0] > 3.5                          # the error grows with range
    assert dr[far].std() < 0.006 and db[far].std() < 0.0012


def test_two_balls_of_different_colours_both_detected(scene):
    pose = (0.0, 0.0, 0.0)
    truth = {2: (2.0, 0.25), 3: (3.0, -0.2)}
    for i, (r, b) in truth.items():
        scene.add_ball(_polar(r, b), COLORS[i])
    res = _run(scene, pose)
    got = {d.id: d for d in res.detections}
    assert sorted(got) == [2, 3] and not res.rejections
    for i, (r, b) in truth.items():
        assert abs(got[i].range_m - r) < RANGE_TOL_M
        assert abs(got[i].bearing_rad - b) < BEARING_TOL_RAD
        assert got[i].robot is None


@pytest.mark.parametrize("cover_m", [0.03, 0.06, 0.09, 0.12, 0.15])
def test_partially_occluded_ball_is_ranged_correctly_or_rejected(scene, cover_m):
    # Ball at 2.5 m straight ahead; a grey box at 1.5 m covers its right side (seen from the
    # robot); cover_m is how far the box's edge reaches past the ball's right edge towards its centre.
    r = 2.5
    scene.add_ball((r, 0.0), COLORS[1])
    edge_y = (-0.10 + cover_m) * 1.5 / r        # box edge at 1.5 m hides up to y = -0.10 + cover_m
    scene.add_box((1.5, edge_y - 0.25), (0.05, 0.5), ru.GREY, height_m=0.8)
    res = _run(scene)
    for d in res.detections:
        assert d.id == 1
        assert abs(d.range_m - r) < RANGE_TOL_M, (cover_m, d)
        assert abs(d.bearing_rad) < BEARING_TOL_RAD, (cover_m, d)
    if cover_m <= 0.12:                          # up to ~60 % hidden: still detected
        assert [d.id for d in res.detections] == [1], (cover_m, res.rejections)
        assert res.detections[0].pixels < 140    # really occluded (~170 px unoccluded)


@pytest.mark.parametrize("kind", ["ball", "band"])
def test_random_occluders_never_give_a_wrong_range(kind):
    """A board (some nearer than depth_min_m, so without depth) hides part of a ball or of a
    robot's band at random: each detection is right, or the target is rejected."""
    rng = np.random.default_rng(7)
    radius = 0.10 if kind == "ball" else ru.ROBOT_BODY_RADIUS_M
    detected = 0
    with ru.Scene() as s:
        if kind == "ball":
            parts, heights = s.add_ball((100.0, 100.0), COLORS[1]), (0.30, 0.10)
        else:
            parts, heights = s.add_robot((100.0, 100.0), ORANGE), (0.13, 0.30, 0.37)
        board = s.add_box((100.0, 90.0), (0.05, 0.3), ru.GREY, height_m=0.8)
        for _ in range(80):
            r = rng.uniform(1.0, 4.5)
            b = rng.uniform(-1, 1) * _max_bearing(r, radius=radius)
            x, y = _polar(r, b)
            for body, z in zip(parts, heights):
                s.move(body, (x, y, z))
            f = rng.uniform(0.2, 0.8)                 # the board at f * r: 0.2 * 1 m is too near to range
            off = rng.uniform(-1.2, 1.2) * math.asin(radius / r)
            bo = b + off + math.copysign(0.15 / (f * r), off)
            bx, by = _polar(f * r, bo)
            s.move(board, (bx, by, 0.40))
            res = _run(s, rng=rng)
            for d in res.detections:
                detected += 1
                assert abs(d.range_m - r) < RANGE_TOL_M, (r, b, f, off, d)
                assert abs(d.bearing_rad - b) < BEARING_TOL_RAD, (r, b, f, off, d)
    assert detected >= 60


def test_ball_clipped_by_the_image_border_is_rejected(scene):
    for b in (HALF_FOV_RAD, -HALF_FOV_RAD):           # centre on the edge: half the ball visible
        balls = scene.add_ball(_polar(2.0, b), COLORS[4])
        res = _run(scene)
        assert res.detections == []
        assert [(j.key, j.reason) for j in res.rejections] == [("id:4", "clipped")]
        scene.remove(balls)


def test_ball_beyond_depth_max_is_rejected(scene):
    scene.add_ball((5.6, 0.1), COLORS[2])
    res = _run(scene)
    assert res.detections == []
    assert [(j.key, j.reason) for j in res.rejections] == [("id:2", "no_depth")]
    # ... and with a shorter configured range, a ball at 3 m is out of range as well.
    scene.add_ball((3.0, -0.3), COLORS[3])
    res = _run(scene, cfg=DetectorConfig(depth_max_m=2.5), depth_max_m=5.0)
    assert res.detections == []
    reasons = dict((j.key, j.reason) for j in res.rejections)
    assert reasons["id:2"] == "no_depth" and reasons["id:3"] in ("no_depth", "out_of_range")


def test_tiny_far_blob_is_rejected(scene):
    scene.add_ball((3.0, 0.0), COLORS[6], radius_m=0.03)
    res = _run(scene, targets=[Target.landmark(6, COLORS[6], radius_m=0.03)])
    assert res.detections == []
    assert [j.reason for j in res.rejections] == ["too_small"]


@pytest.mark.parametrize("xy", [(1.2, 0.2), (2.0, -0.5), (3.0, 0.6), (4.0, 0.0)])
def test_robot_band_detected_with_name_and_range_to_centre(scene, xy):
    scene.add_robot(xy, ORANGE)
    scene.add_ball((2.5, -1.0), COLORS[1])
    res = _run(scene)
    got = {(d.id, d.robot): d for d in res.detections}
    assert set(got) == {(None, "tb2"), (1, None)}, res.rejections
    d = got[(None, "tb2")]
    true_r, true_b = ru.robot_frame((0, 0, 0), xy)
    assert abs(d.range_m - true_r) < RANGE_TOL_M, d
    assert abs(d.bearing_rad - true_b) < BEARING_TOL_RAD, d
    assert d.to_msg().robot == "tb2" and d.to_msg().id is None


@pytest.mark.parametrize("cover_m", [0.05, 0.10, 0.20, 0.30])
def test_partly_hidden_robot_band_is_ranged_correctly_or_rejected(scene, cover_m):
    # A robot 2 m ahead; a board at 1.2 m hides its right side up to cover_m past its edge.
    r, f = 2.0, 0.6
    scene.add_robot((r, 0.0), ORANGE)
    edge_y = (-ru.ROBOT_BODY_RADIUS_M + cover_m) * f
    scene.add_box((f * r, edge_y - 0.25), (0.05, 0.5), ru.GREY, height_m=0.8)
    res = _run(scene)
    for d in res.detections:
        assert d.robot == "tb2"
        assert abs(d.range_m - r) < RANGE_TOL_M and abs(d.bearing_rad) < BEARING_TOL_RAD, d
    if cover_m <= 0.10:
        assert [d.robot for d in res.detections] == ["tb2"], res.rejections
    else:
        assert [j.reason for j in res.rejections] == ["occluded"]


def test_robot_band_error_statistics():
    """Measured (seed 5, 80 positions 0.8-4.5 m, the simulator's camera): range bias +0.0022 m,
    sigma 0.0028 m, max 0.014 m; bearing bias -0.00001 rad, sigma 0.0009 rad, max 0.0038 rad."""
    rng = np.random.default_rng(5)
    errs = []
    with ru.Scene() as s:
        parts = s.add_robot((100.0, 100.0), ORANGE)
        for _ in range(80):
            r = rng.uniform(0.8, 4.5)
            b = rng.uniform(-1, 1) * _max_bearing(r, radius=0.177)
            x, y = _polar(r, b)
            for body, z in zip(parts, (0.13, 0.30, 0.37)):
                s.move(body, (x, y, z))
            got = [d for d in _run(s, rng=rng).detections if d.robot == "tb2"]
            assert len(got) == 1, (r, b)
            errs.append((got[0].range_m - r, got[0].bearing_rad - b))
    e = np.asarray(errs)
    assert abs(e[:, 0].mean()) < 0.0035 and e[:, 0].std() < 0.004
    assert abs(e[:, 1].mean()) < 0.0004 and e[:, 1].std() < 0.0013
    assert np.abs(e[:, 0]).max() < RANGE_TOL_M and np.abs(e[:, 1]).max() < BEARING_TOL_RAD


def test_bands_of_one_hue_and_different_saturation_are_told_apart(scene):
    # The five-robot example's default markers for turtlebot4 and turtlebot5.
    deep, pale = (0.0, 0.5, 1.0), (0.5, 0.75, 1.0)
    scene.add_robot((2.0, 0.5), deep)
    scene.add_robot((3.0, -0.6), pale)
    targets = LANDMARKS + [Target.robot_band("tb4", deep), Target.robot_band("tb5", pale)]
    res = _run(scene, targets=targets)
    got = {d.robot: d for d in res.detections}
    assert sorted(got) == ["tb4", "tb5"], res.rejections
    for name, xy in (("tb4", (2.0, 0.5)), ("tb5", (3.0, -0.6))):
        true_r, true_b = ru.robot_frame((0, 0, 0), xy)
        assert abs(got[name].range_m - true_r) < RANGE_TOL_M
        assert abs(got[name].bearing_rad - true_b) < BEARING_TOL_RAD


def test_grey_wall_and_brown_box_give_no_detections(scene):
    scene.add_box((3.0, 0.0), (0.1, 4.0), ru.GREY)           # a wall across the view
    scene.add_box((1.5, 0.4), (0.5, 0.5), ru.BROWN)           # a brown obstacle in front
    scene.add_box((2.0, -0.5), (0.3, 0.3), (0.25, 0.25, 0.25))  # a dark one
    rgb, depth, K = scene.render(rng=np.random.default_rng(5))
    assert (segment(rgb, ALL_TARGETS, DetectorConfig()) == -1).all()
    res = detect_all(rgb, depth, K.fx, K.fy, K.cx, K.cy, ALL_TARGETS)
    assert res.detections == [] and res.rejections == []


def test_large_object_of_a_landmark_colour_is_not_a_landmark(scene):
    scene.add_box((2.0, 0.0), (0.3, 0.6), COLORS[1], height_m=0.6)   # a red crate, 0.6 m wide
    res = _run(scene)
    assert res.detections == []
    assert [(j.key, j.reason) for j in res.rejections] in ([("id:1", "too_large")],
                                                           [("id:1", "bad_fit")])
