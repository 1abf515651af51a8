"""Generated worlds for large fleets (fleet.worldgen, `fleet new --world field`) and start
layouts kept clear of the world by themselves.

The colour limits are measured here on frames rendered by the simulator's own camera
(pybullet ER_TINY_RENDERER, the simulator's light): every palette colour stays within 0.02
of its nominal point in the hue-saturation disk (measured: 0.010 on balls, 0.009 on bands),
and the detector confuses no target for another over 100 frames of a 20-robot,
40-landmark field with robots at random poses (326 detections when measured).
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from fleet import cli, worldgen
from fleetlib import config
from fleet.visibility import visible
from robot_agent import detect

SURE = dict(hfov_deg=57.0 - 6.0, depth_min_m=0.6, depth_max_m=4.7, occluder_pad_m=0.05)


def _new(tmp_path, capsys, *args: str, name: str = "f.toml"):
    out = tmp_path / name
    rc = cli.main(["new", *args, "-o", str(out), "--force"])
    err = capsys.readouterr().err
    return rc, out, err


# ---------------------------------------------------------------------------------------------
# the palette: how many targets the detector can tell apart
# ---------------------------------------------------------------------------------------------

def test_palette_sizes_and_separation():
    mk, lm = worldgen.marker_palette(), worldgen.landmark_palette()
    assert (len(mk), len(lm)) == (23, 48)
    allc = list(mk) + list(lm)
    for a, b in itertools.combinations(allc, 2):
        assert worldgen.chroma_distance(a, b) >= worldgen.PALETTE_SPACING - 1e-9
    for c in allc:
        assert max(c) == pytest.approx(worldgen.PALETTE_VALUE)
        h, s, _ = detect.color_hsv(c)                  # the detector's own colour conversion
        assert np.allclose(detect.chroma(h, s), worldgen.chroma(c), atol=1e-5)
        assert s >= detect.MIN_TARGET_SATURATION
    # the config's rules for markers (vs landmarks and each other) and landmarks
    for m in mk:
        assert all(config.marker_distance(m, x) >= config.MARKER_COLOR_MIN_DIST for x in lm)
    for a, b in itertools.combinations(mk, 2):
        assert config.marker_distance(a, b) >= config.MARKER_MARKER_MIN_DIST
    for a, b in itertools.combinations(lm, 2):
        assert config.color_distance(a, b) >= config.LANDMARK_COLOR_MIN_DIST
    # and the detector accepts the whole set at once (each agent looks for 48 + 22)
    detect.check_targets([detect.Target.landmark(i + 1, c) for i, c in enumerate(lm)]
                         + [detect.Target.robot_band(f"r{i}", c) for i, c in enumerate(mk)])


# ---------------------------------------------------------------------------------------------
# fleet new --world field
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("n,m", [(3, 6), (5, 10), (10, 20), (20, 40)])
def test_field_world_round_trips_and_every_robot_sees_several(tmp_path, capsys, n, m):
    rc, out, err = _new(tmp_path, capsys, "-n", str(n), "--world", "field", "--landmarks", str(m),
                        "--behavior", "wander")
    assert rc == 0, err
    assert cli.main(["check", str(out)]) == 0, capsys.readouterr().err
    cfg = config.load(out)
    assert len(cfg.world.landmarks) == m and len(cfg.world.walls) == 4
    assert cfg.sensors.camera.rate_hz == 5.0                 # large fleets: perception at 5 Hz
    assert len({tuple(lm.color) for lm in cfg.world.landmarks}) == m
    markers = config.robot_marker_colors(cfg)
    assert [tuple(c) for c in markers] == list(worldgen.marker_palette()[:n])
    (x0, y0), (x1, y1) = config.world_bounds(cfg)
    side = x1 - x0
    assert side == pytest.approx(y1 - y0)
    assert side**2 >= max(4.0 * n, 2.5 * m, 36.0) and side <= max(math.sqrt(4.0 * n), math.sqrt(2.5 * m), 6.0) + 0.5
    for r in cfg.robots:
        detect.check_targets(detect.targets_from_fleet(cfg, r.name))
    robots = {r.name: r.pose for r in cfg.robots}
    for r in cfg.robots:       # a full turn at the start shows at least five landmarks
        seen = set()
        for k in range(16):
            seen |= visible(cfg, (r.pose[0], r.pose[1], 2 * math.pi * k / 16), robots, self_name=r.name,
                            **SURE).landmarks
        assert len(seen) >= 5, (r.name, seen)
    worst = min(  # ... and from anywhere in the field (away from a ball) at least two
        len(set().union(*(visible(cfg, (x, y, 2 * math.pi * k / 16), {}, **SURE).landmarks for k in range(16))))
        for x in np.arange(x0 + 0.3, x1 - 0.29, 0.5) for y in np.arange(y0 + 0.3, y1 - 0.29, 0.5)
        if min(math.dist((x, y), lm.position) for lm in cfg.world.landmarks) >= 0.3)
    assert worst >= 2


def test_camera_rate(tmp_path, capsys):
    assert config.load(_new(tmp_path, capsys, "-n", "2", "--world", "field", "--camera-hz", "10")[1]).sensors.camera.rate_hz == 10.0
    assert config.load(_new(tmp_path, capsys, "-n", "2")[1]).sensors.camera.rate_hz == config.CameraCfg().rate_hz
    assert _new(tmp_path, capsys, "-n", "2", "--camera-hz", "0")[0] == 2


def test_field_world_is_seeded(tmp_path, capsys):
    a = _new(tmp_path, capsys, "-n", "6", "--world", "field", "--seed", "3", name="a.toml")[1].read_text()
    b = _new(tmp_path, capsys, "-n", "6", "--world", "field", "--seed", "3", name="b.toml")[1].read_text()
    c = _new(tmp_path, capsys, "-n", "6", "--world", "field", "--seed", "4", name="c.toml")[1].read_text()
    assert a.split("\n", 1)[1] == b.split("\n", 1)[1] and a.split("\n", 1)[1] != c.split("\n", 1)[1]


def test_field_world_with_obstacles_and_a_wide_layout(tmp_path, capsys):
    rc, out, err = _new(tmp_path, capsys, "-n", "8", "--world", "field", "--obstacles", "4", "--layout", "line",
                        "--spacing", "1.5", "--behavior", "waypoints")
    assert rc == 0, err
    cfg = config.load(out)
    assert len(cfg.world.obstacles) == 4 and all(o.color == [0.5, 0.5, 0.5] for o in cfg.world.obstacles)
    (x0, _), (x1, _) = config.world_bounds(cfg)
    assert x1 - x0 > 7 * 1.5 + 2 * config.ROBOT_RADIUS_M      # the field grew to hold the line


@pytest.mark.parametrize("args,needle", [
    (["-n", "24", "--world", "field"], "23 distinct robot markers"),
    (["-n", "4", "--world", "field", "--landmarks", "49"], "at most 48 landmarks"),
    (["-n", "4", "--landmarks", "10"], "--world field"),
    (["-n", "4", "--world", "field", "--half-extent", "1"], "do not fit"),
])
def test_field_world_refuses(tmp_path, capsys, args, needle):
    rc, out, err = _new(tmp_path, capsys, *args)
    assert rc == 2 and needle in err and not out.exists()


# ---------------------------------------------------------------------------------------------
# layouts placed clear of the world; negative numbers
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("layout", ["grid", "circle", "line"])
def test_ten_robots_every_layout_in_the_default_world(tmp_path, capsys, layout):
    rc, out, err = _new(tmp_path, capsys, "-n", "10", "--layout", layout)
    assert rc == 0, err
    assert f"moved the {layout} layout" in err
    assert cli.main(["check", str(out)]) == 0, capsys.readouterr().err
    cfg = config.load(out)
    ps = [r.pose for r in cfg.robots]
    assert min(math.dist(a[:2], b[:2]) for a, b in itertools.combinations(ps, 2)) == pytest.approx(1.0, abs=1e-3)
    assert worldgen.layout_is_clear(ps, cfg.world, config.world_bounds(cfg))
    rc, _, err = _new(tmp_path, capsys, "-n", "10", "--layout", layout, "--exact", name="exact.toml")
    assert rc == 2 and "refusing" in err


def test_clear_layout_is_kept_where_it_is(tmp_path, capsys):
    rc, out, err = _new(tmp_path, capsys, "-n", "2", "--center", "-2,0")
    assert rc == 0 and "moved" not in err
    assert [r.pose[:2] for r in config.load(out).robots] == [[-2.5, 0.0], [-1.5, 0.0]]


@pytest.mark.parametrize("spelling", [["--center", "-2,-1"], ["--center=-2,-1"], ["--center", "-2.0,-1.0"]])
def test_negative_center(tmp_path, capsys, spelling):
    rc, out, err = _new(tmp_path, capsys, "-n", "2", "--world", "empty", *spelling)
    assert rc == 0, err
    xs = [r.pose[0] for r in config.load(out).robots]
    assert sum(xs) / 2 == pytest.approx(-2.0) and all(r.pose[1] == -1.0 for r in config.load(out).robots)


def test_help_says_how_to_write_negative_numbers(capsys):
    assert cli.main(["new", "--help"]) == 0
    assert "--center=-2,0" in capsys.readouterr().out


# ---------------------------------------------------------------------------------------------
# measured on rendered frames: colour error and the detector's confusion
# ---------------------------------------------------------------------------------------------

def test_detector_tells_twenty_robots_and_forty_landmarks_apart(tmp_path, capsys):
    import pybullet as p

    from sim_server import world as W
    from sim_server.camera import NEAR_M, _LIGHT, finish_depth, linearize_depth, view_matrix
    from sim_server.sim import Simulator

    rc, out, err = _new(tmp_path, capsys, "-n", "20", "--world", "field", "--landmarks", "40")
    assert rc == 0, err
    cfg = config.load(out)
    sim = Simulator(cfg, cameras=True)
    try:
        c, cam = sim.client, sim.camera
        rng = np.random.default_rng(3)
        (x0, y0), (x1, y1) = config.world_bounds(cfg)
        names = [r.name for r in cfg.robots]
        lm_pos = {lm.id: lm.position for lm in cfg.world.landmarks}
        targets = {n: detect.targets_from_fleet(cfg, n) for n in names}
        dcfg = detect.DetectorConfig.from_camera(cfg.sensors.camera)
        nominal = {sim.scene.landmarks[lm.id]: lm.color for lm in cfg.world.landmarks}
        nominal.update({sim.scene.robots[r.name]: m for r, m in zip(cfg.robots, config.robot_marker_colors(cfg))})
        worst, detections, confusions = 0.0, 0, []
        for _ in range(5):
            poses: dict[str, tuple[float, float, float]] = {}
            while len(poses) < len(names):
                q = (rng.uniform(x0 + 0.4, x1 - 0.4), rng.uniform(y0 + 0.4, y1 - 0.4), rng.uniform(-math.pi, math.pi))
                if all(math.dist(q[:2], o[:2]) > 0.45 for o in poses.values()) and \
                        all(math.dist(q[:2], lm) > 0.35 for lm in lm_pos.values()):
                    poses[names[len(poses)]] = q
            for n, q in poses.items():
                p.resetBasePositionAndOrientation(sim.scene.robots[n], [q[0], q[1], sim.z0], W._yaw_quat(q[2]),
                                                  physicsClientId=c)
            for n, q in poses.items():
                view = view_matrix(p, c, q[0], q[1], q[2], cfg.sensors.camera.mount_height_m)
                _, _, rgba, dbuf, seg = p.getCameraImage(160, 120, view, cam.proj, renderer=p.ER_TINY_RENDERER,
                                                         physicsClientId=c, **_LIGHT)
                rgb = np.asarray(rgba, np.uint8).reshape(120, 160, 4)[:, :, :3].copy()
                seg = np.asarray(seg).reshape(120, 160)
                dbuf = np.asarray(dbuf, np.float32).reshape(120, 160)
                z = linearize_depth(dbuf, NEAR_M, cam.far)
                miss = (dbuf >= 1.0) & cam.below            # the simulator's floor, as it composites it
                rgb[miss] = cam.floor_rgb
                z[miss] = cam.floor_z[miss]
                depth = finish_depth(z, cfg.sensors.camera, rng)
                hsv = detect.rgb_to_hsv(rgb)
                ch = detect.chroma(hsv[..., 0], hsv[..., 1])
                for body, col in nominal.items():
                    mask = (seg == body) & (hsv[..., 1] > 0.2)    # a robot's band, not its dark body
                    if mask.any():
                        h, s, _ = detect.color_hsv(col)
                        worst = max(worst, float(np.linalg.norm(ch[mask] - detect.chroma(h, s), axis=1).max()))
                for d in detect.detect(rgb, depth, cam.fx, cam.fy, cam.cx, cam.cy, targets[n], dcfg):
                    detections += 1
                    tx, ty = lm_pos[d.id] if d.id is not None else poses[d.robot][:2]
                    rr = math.hypot(tx - q[0], ty - q[1])
                    bb = (math.atan2(ty - q[1], tx - q[0]) - q[2] + math.pi) % (2 * math.pi) - math.pi
                    if abs(rr - d.range_m) > 0.1 or abs(bb - d.bearing_rad) > 0.05:
                        confusions.append((n, d))
    finally:
        sim.close()
    assert worst <= 0.02                       # measured 0.010; the match tolerance is 0.075
    assert detections >= 250                   # measured 326 (100 frames)
    assert confusions == []
