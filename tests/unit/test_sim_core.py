"""The simulator core in-process (real pybullet, no Zenoh): drive, odometry, camera."""

from __future__ import annotations

import math

import msgspec
import numpy as np
import pytest

from fleetlib.config import FleetCfg
from fleetlib.se2 import wrap_angle
from sim_server import robot as rb
from sim_server.camera import intrinsics, project
from sim_server.sim import Simulator, odom_frame_truth


def make_cfg(robots, landmarks=(), obstacles=(), walls=None, **sections) -> FleetCfg:
    if walls is None:
        walls = [
            {"from": [-6, -6], "to": [6, -6]}, {"from": [6, -6], "to": [6, 6]},
            {"from": [6, 6], "to": [-6, 6]}, {"from": [-6, 6], "to": [-6, -6]},
        ]
    data = {"world": {"walls": walls, "landmarks": list(landmarks), "obstacles": list(obstacles)}, "robots": list(robots)}
    data.update(sections)
    return msgspec.convert(data, FleetCfg)


@pytest.fixture
def sims():
    made = []

    def make(cfg, **kw):
        s = Simulator(cfg, **kw)
        made.append(s)
        return s

    yield make
    for s in made:
        s.close()


def run(sim, seconds, cmds=None):
    """Step for ``seconds``, re-sending ``cmds`` {name: (v, w)} every step; collect outputs."""
    outs = []
    n = int(round(seconds / sim.dt_s))
    for _ in range(n):
        for name, (v, w) in (cmds or {}).items():
            sim.command(name, v, w)
        outs.append(sim.step())
    return outs


# -- drive -----------------------------------------------------------------------------------
def test_limit_twist_hand_values():
    # one 10 ms step from rest towards 0.5 m/s, 2 rad/s: +1 m/s^2 * 0.01 s, +3 rad/s^2 * 0.01 s
    assert rb.limit_twist(0.5, 2.0, 0.0, 0.0, 0.01) == pytest.approx((0.01, 0.03))
    # the target is clipped to the hardware limits, the step to the acceleration
    assert rb.limit_twist(5.0, -9.0, 0.695, -3.13, 0.01) == pytest.approx((0.7, -3.14))
    assert rb.within_limits(0.7, -3.14) and not rb.within_limits(0.71, 0.0) and not rb.within_limits(math.nan, 0.0)


def test_acceleration_limit_and_safety_timeout(sims):
    cfg = make_cfg([{"name": "a", "pose": [0, 0, 0]}], sim={"cmd_timeout_s": 0.5, "physics_hz": 200.0})
    sim = sims(cfg, cameras=False)
    run(sim, 0.2, {"a": (0.5, 0.0)})
    st = sim.robots["a"]
    assert st.v == pytest.approx(0.2, abs=1e-9)           # 1 m/s^2 for 0.2 s
    # 0.2 m/s^2-limited ramp: x = a t^2 / 2 = 0.02 m (+ one step of discretisation)
    assert sim.truth("a")[0] == pytest.approx(0.02, abs=0.002)
    run(sim, 0.45)                                         # no commands, within the timeout
    assert st.v == pytest.approx(0.5, abs=1e-9)
    run(sim, 0.1 + 0.5)                                    # timed out: decelerates to a stop
    assert st.v == 0.0 and st.w == 0.0
    x_stop = sim.truth("a")[0]
    run(sim, 1.0)
    assert sim.truth("a")[0] == pytest.approx(x_stop, abs=1e-9)


def test_walls_stop_the_robot(sims):
    cfg = make_cfg([{"name": "a", "pose": [4.0, 0.0, 0.0]}])
    sim = sims(cfg, cameras=False)
    run(sim, 6.0, {"a": (0.7, 0.0)})                      # would be at 8 m without the wall at x = 6
    x, y, th = sim.truth("a")
    assert x <= 6.0 - 0.05 - rb.ROBOT_RADIUS_M + 0.02    # wall half thickness 0.05
    assert x > 5.5
    assert abs(y) < 0.05 and abs(th) < 0.05


def test_robots_do_not_pass_through_each_other(sims):
    cfg = make_cfg([{"name": "a", "pose": [-1.0, 0.0, 0.0]}, {"name": "b", "pose": [1.0, 0.0, math.pi]}])
    sim = sims(cfg, cameras=False)
    run(sim, 3.0, {"a": (0.5, 0.0), "b": (0.5, 0.0)})
    xa, xb = sim.truth("a")[0], sim.truth("b")[0]
    assert xb - xa >= 2 * rb.ROBOT_RADIUS_M - 0.02


# -- odometry --------------------------------------------------------------------------------
def test_noise_free_odometry_is_the_truth_in_the_odometry_frame(sims):
    cfg = make_cfg([{"name": "a", "pose": [1.0, -0.5, 0.7]}], sensors={"odometry": {"alphas": [0, 0, 0, 0]}})
    sim = sims(cfg, cameras=False)
    outs = run(sim, 4.0, {"a": (0.4, 0.8)})
    odom = [o for out in outs for o in out.odom]
    truth = [t for out in outs for t in out.truth]
    assert len(odom) == 200                                # 50 Hz
    for o, t in zip(odom, truth):
        expect = odom_frame_truth(sim.robots["a"].start, t.pose)
        # pybullet moves in straight sub-steps, not exact arcs: agreement to a few um
        assert np.allclose(o.pose[:2], expect[:2], atol=1e-5)
        assert abs(wrap_angle(o.pose[2] - expect[2])) < 1e-6


def _straight_drive_twists(sims, seconds=14.0, v=0.5):
    cfg = make_cfg([{"name": "a", "pose": [-5.0, 0.0, 0.0]}])
    sim = sims(cfg, cameras=False)
    outs = run(sim, seconds, {"a": (v, 0.0)})
    truth = [np.zeros(3)] + [odom_frame_truth(sim.robots["a"].start, t.pose) for out in outs for t in out.truth]
    dt = sim.odom_period_s
    twists = [rb.twist_between(truth[k], truth[k + 1], dt) for k in range(len(truth) - 1)]
    odom = [o.pose for out in outs for o in out.odom]
    return sim, cfg, twists, truth[1:], odom, dt


def test_sim_odometry_is_the_noise_model_applied_to_the_true_motion(sims):
    sim, cfg, twists, truth, odom, dt = _straight_drive_twists(sims, seconds=3.0)
    # the sim draws robot 0's odometry noise from child 0 of SeedSequence(sim.seed)
    seed = np.random.SeedSequence(cfg.sim.seed).spawn(2)[0]
    model = rb.WheelOdometry(cfg.sensors.odometry.alphas, np.random.default_rng(seed))
    for (v, w), pose in zip(twists, odom):
        assert np.allclose(model.step(v, w, dt)[0], pose, atol=1e-12)
    assert not np.allclose(odom[-1], truth[-1], atol=1e-6)       # and it is noisy


def test_odometry_drift_grows_as_the_noise_model_says(sims):
    """Monte-Carlo over seeds on the simulator's true motion vs the linearised model.

    Along-track variance grows linearly with distance (sigma_v = a1 |v| per sample);
    the total mean squared position error matches trace(P_xy) within the statistical
    tolerance of N runs (relative sd of a variance estimate ~ sqrt(2/N)).
    """
    sim, cfg, twists, truth, _, dt = _straight_drive_twists(sims, seconds=14.0, v=0.5)
    alphas = cfg.sensors.odometry.alphas
    P = rb.predicted_covariance(twists, dt, alphas)
    dist = np.cumsum([v * dt for v, _ in twists])
    checkpoints = [int(np.searchsorted(dist, d)) for d in (1.5, 3.0, 6.0)]
    assert dist[-1] > 6.0
    N = 400
    rng_root = np.random.SeedSequence(12345)
    err = np.zeros((N, len(checkpoints), 3))
    for i, child in enumerate(rng_root.spawn(N)):
        odo = rb.WheelOdometry(alphas, np.random.default_rng(child))
        k_out = 0
        for k, (v, w) in enumerate(twists):
            pose, _ = odo.step(v, w, dt)
            if k == checkpoints[k_out]:
                err[i, k_out] = pose - truth[k]
                k_out += 1
                if k_out == len(checkpoints):
                    break
    tol = 4 * math.sqrt(2.0 / N)                       # ~28 %: four standard errors
    along = []
    for j, k in enumerate(checkpoints):
        mse = float(np.mean(err[:, j, 0] ** 2 + err[:, j, 1] ** 2))
        predicted = float(P[k][0, 0] + P[k][1, 1])
        print(f"{dist[k]:.2f} m: mse {mse:.3e} predicted {predicted:.3e}")
        assert mse == pytest.approx(predicted, rel=tol), (dist[k], mse, predicted)
        var_along = float(np.var(err[:, j, 0]))
        assert var_along == pytest.approx(P[k][0, 0], rel=tol)
        heading_var = float(np.var(err[:, j, 2]))
        assert heading_var == pytest.approx(P[k][2, 2], rel=tol)
        along.append(var_along / dist[k])
    # linear growth of the along-track variance: the same variance per metre at every distance
    assert max(along) / min(along) < 1 + 2 * tol
    # predicted along-track variance per metre = a1^2 * v * dt (independent of distance)
    assert P[checkpoints[-1]][0, 0] / dist[checkpoints[-1]] == pytest.approx(alphas[0] ** 2 * 0.5 * dt, rel=0.05)


# -- camera ----------------------------------------------------------------------------------
LANDMARKS = [
    {"id": 1, "color": [1.0, 0.0, 0.0], "position": [2.5, 0.4], "height_m": 0.30},
    {"id": 2, "color": [0.0, 0.0, 1.0], "position": [3.2, -0.9], "height_m": 0.45},   # above the axis
    {"id": 3, "color": [0.0, 1.0, 0.0], "position": [1.6, -0.2], "height_m": 0.18},   # below the axis
    {"id": 4, "color": [1.0, 1.0, 0.0], "position": [4.0, 1.6], "height_m": 0.30},    # left, far
]


def _robot_frame(pose, p_world, z_world, h):
    dx, dy = p_world[0] - pose[0], p_world[1] - pose[1]
    c, s = math.cos(pose[2]), math.sin(pose[2])
    return c * dx + s * dy, -s * dx + c * dy, z_world - h


def _dominant(rgb_px, color):
    """The landmark's colour dominates the pixel: bright where it is 1, dark where it is 0."""
    rgb_px = np.asarray(rgb_px, dtype=float) / 255.0
    on = [rgb_px[i] for i in range(3) if color[i] > 0.5]
    off = [rgb_px[i] for i in range(3) if color[i] <= 0.5]
    return min(on) > 0.45 and (not off or max(off) < 0.15)


def test_camera_shows_landmarks_where_the_geometry_says(sims):
    pose = [0.3, 0.1, 0.15]
    cfg = make_cfg([{"name": "a", "pose": pose}], landmarks=LANDMARKS)
    sim = sims(cfg)
    frame = sim.step().frames[0]
    cam = cfg.sensors.camera
    W, H = cam.width, cam.height
    rgb = np.frombuffer(frame.rgb, np.uint8).reshape(H, W, 3)
    depth = frame.depth.reshape(H, W)
    assert depth.dtype == np.float32
    fx, fy, cx, cy = intrinsics(cam)
    assert fx == pytest.approx((W / 2) / math.tan(math.radians(cam.hfov_deg) / 2)) and (cx, cy) == (W / 2, H / 2)
    for lm in LANDMARKS:
        x_r, y_r, z_r = _robot_frame(pose, lm["position"], lm["height_m"], cam.mount_height_m)
        u, v = project(cam, x_r, y_r, z_r)
        i, j = int(math.floor(u)), int(math.floor(v))
        assert 0 <= i < W and 0 <= j < H
        assert _dominant(rgb[j, i], lm["color"]), (lm["id"], u, v, rgb[j, i])
        # Z-depth of the ball's front surface on the ray through its centre
        r = 0.10
        norm = math.sqrt(x_r * x_r + y_r * y_r + z_r * z_r)
        z_expected = x_r * (norm - r) / norm
        assert depth[j, i] == pytest.approx(z_expected, abs=0.03), lm["id"]
    # sign conventions: left landmark 4 has u < cx, landmark 2 (above) v < cy, 3 (below) v > cy
    assert project(cam, *_robot_frame(pose, LANDMARKS[3]["position"], 0.3, 0.3))[0] < cx
    assert project(cam, *_robot_frame(pose, LANDMARKS[1]["position"], 0.45, 0.3))[1] < cy
    assert project(cam, *_robot_frame(pose, LANDMARKS[2]["position"], 0.18, 0.3))[1] > cy
    # the floor: below the horizon, Z-depth = h fy / (v - cy) (pixel centre v = j + 0.5)
    j = H - 1
    assert depth[j, 2] == pytest.approx(cam.mount_height_m * fy / (j + 0.5 - cy), abs=0.02)
    assert np.all(depth[: H // 2 - 2][depth[: H // 2 - 2] > 0] > 0)   # valid depths are positive


def test_depth_range_gates_and_walls_occlude(sims):
    landmarks = [
        {"id": 1, "color": [1.0, 0.0, 0.0], "position": [5.5, 0.0]},     # beyond depth_max (5 m)
        {"id": 2, "color": [0.0, 0.0, 1.0], "position": [3.0, 1.0]},     # hidden behind the box
    ]
    obstacles = [{"center": [1.5, 0.5], "size": [0.3, 0.3], "color": [0.35, 0.25, 0.2]}]
    cfg = make_cfg([{"name": "a", "pose": [0, 0, 0]}], landmarks=landmarks, obstacles=obstacles)
    sim = sims(cfg)
    cam = cfg.sensors.camera
    frame = sim.step().frames[0]
    rgb = np.frombuffer(frame.rgb, np.uint8).reshape(cam.height, cam.width, 3)
    depth = frame.depth.reshape(cam.height, cam.width)
    u, v = project(cam, 5.5, 0.0, 0.0)
    i, j = int(u), int(v)
    assert _dominant(rgb[j, i], [1, 0, 0]) and depth[j, i] == 0.0     # seen, but no valid depth
    u, v = project(cam, 3.0, 1.0, 0.0)
    i, j = int(u), int(v)
    assert not _dominant(rgb[j, i], [0, 0, 1])
    # the box face at x = 1.35 m is what the ray hits
    assert depth[j, i] == pytest.approx(1.35, abs=0.03)


def test_camera_sees_other_robots_band_but_never_its_own_body(sims):
    cfg = make_cfg([{"name": "a", "pose": [0, 0, 0]}, {"name": "b", "pose": [1.8, 0.3, 2.0]}])
    sim = sims(cfg)
    cam = cfg.sensors.camera
    frames = {f.name: f for f in sim.step().frames}
    rgb_a = np.frombuffer(frames["a"].rgb, np.uint8).reshape(cam.height, cam.width, 3)
    # b's band at camera height, at b's centre bearing (front surface nearer by a radius)
    u, v = project(cam, 1.8, 0.3, 0.0)
    band = np.array(sim.marker_colors["b"])
    px = rgb_a[int(v), int(u)] / 255.0
    assert np.argmax(px) == np.argmax(band) and np.linalg.norm(px / max(px.max(), 1e-6) - band / band.max()) < 0.35
    assert frames["a"].depth.reshape(cam.height, cam.width)[int(v), int(u)] == pytest.approx(1.8 - 0.18, abs=0.05)
    # a robot alone in the world sees only sky, floor and walls: none of its own dark body
    cfg1 = make_cfg([{"name": "a", "pose": [0, 0, 1.0]}])
    sim1 = sims(cfg1)
    rgb = np.frombuffer(sim1.step().frames[0].rgb, np.uint8).reshape(cam.height, cam.width, 3).astype(int)
    own_band = np.array(sim1.marker_colors["a"]) * 255
    assert rgb.min() > 60                                  # the body is ~(38, 38, 38)
    assert np.min(np.linalg.norm(rgb - own_band * 0.7, axis=2)) > 60


def test_same_seed_same_run(sims):
    cfg = make_cfg([{"name": "a", "pose": [0, 0, 0]}, {"name": "b", "pose": [1.0, 1.0, 0.0]}], landmarks=LANDMARKS)
    a, b = sims(cfg), sims(cfg)
    outs_a = run(a, 0.5, {"a": (0.3, 0.5), "b": (0.2, -0.4)})
    outs_b = run(b, 0.5, {"a": (0.3, 0.5), "b": (0.2, -0.4)})
    for oa, ob in zip(outs_a, outs_b):
        assert [o.pose.tolist() for o in oa.odom] == [o.pose.tolist() for o in ob.odom]
        assert [f.rgb for f in oa.frames] == [f.rgb for f in ob.frames]
        assert all(np.array_equal(fa.depth, fb.depth) for fa, fb in zip(oa.frames, ob.frames))


def test_render_workers_give_identical_frames(sims):
    cfg = make_cfg([{"name": f"r{k}", "pose": [k - 2.0, 0.5 * k, 0.4 * k]} for k in range(4)], landmarks=LANDMARKS)
    a, b, c = sims(cfg), sims(cfg, render_workers=2), sims(cfg, render_workers=2, pipelined=True)
    cmds = {f"r{k}": (0.3, 0.4 - 0.2 * k) for k in range(4)}
    oa, ob, oc = run(a, 0.35, cmds), run(b, 0.35, cmds), run(c, 0.35, cmds)
    for x, y in zip(oa, ob):                   # synchronous workers: the same frames in the same steps
        assert len(x.frames) == len(y.frames)
        for fa, fb in zip(x.frames, y.frames):
            assert fa.rgb == fb.rgb and np.array_equal(fa.depth, fb.depth) and fa.frame == fb.frame
    fa_all = [f for o in oa for f in o.frames]
    fc_all = [f for o in oc for f in o.frames] + c.flush().frames     # pipelined: the same frames, later
    assert len(fa_all) == len(fc_all) == 4 * 4
    for fa, fc in zip(fa_all, fc_all):
        assert (fa.name, fa.frame, fa.stamp) == (fc.name, fc.frame, fc.stamp)
        assert fa.rgb == fc.rgb and np.array_equal(fa.depth, fc.depth)
        assert np.array_equal(fa.odom_pose, fc.odom_pose)


def test_core_modules_import_without_zenoh():
    import subprocess
    import sys

    code = (
        "import sys; sys.modules['zenoh'] = None\n"
        "import sim_server.robot, sim_server.world, sim_server.camera, sim_server.sim, sim_server.render_pool\n"
        "assert 'pybullet' not in sys.modules, 'robot/world/camera import pybullet lazily'\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr


def test_closing_with_frames_in_flight_stops_the_workers(sims):
    cfg = make_cfg([{"name": f"r{k}", "pose": [k - 2.0, 0.0, 0.0]} for k in range(4)], landmarks=LANDMARKS)
    sim = sims(cfg, render_workers=2, pipelined=True)
    sim.step()                                   # the t = 0 frames are being rendered
    procs = list(sim.pool.procs)
    assert sim._inflight
    sim.close()
    assert all(not p.is_alive() for p in procs)
