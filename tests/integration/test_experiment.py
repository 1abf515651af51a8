"""The seed's experiment as multi-process tests: `fleet sim` plus one `fleet agent` per robot,
real Zenoh on loopback, lockstep (reproducible and as fast as the machine allows), and one
`fleet up` of the default demo in real time (not lockstep: frames may be dropped under load).

The lockstep bounds sit near the measured errors (reproducible run to run: three runs gave the
same table to the millimetre). Measured (lockstep, this commit): the seed's world, unknown
initial poses: own maps worst 0.037 m; merged maps worst 0.027 m, RMSE 0.010 / 0.018 m
(turtlebot1 / turtlebot2); known initial poses: own 0.037 m, merged worst 0.022 m, RMSE
0.010 / 0.013 m; three robots (a chain): merged worst 0.031 m, RMSE <= 0.019 m. The bounds
allow about 1.5 times these (landmark errors are a few centimetres of the sensor noise; a
wrong transform, a double-counted origin or a broken filter gives decimetres).
"""

from __future__ import annotations

import json
import math
import subprocess
from pathlib import Path

import numpy as np
import pytest
from testkit import ROOT, Experiment, fleet_cmd, free_port, table_4_2

pytestmark = pytest.mark.slow


def _with_initial_pose(tmp_path: Path, mode: str) -> Path:
    text = (ROOT / "fleet.toml").read_text()
    text = text.replace('initial_pose = "unknown"', f'initial_pose = "{mode}"')
    assert f'initial_pose = "{mode}"' in text
    p = tmp_path / "fleet.toml"
    p.write_text(text)
    return p


def _run(fleet: Path, tmp_path: Path) -> Experiment:
    exp = Experiment(fleet, tmp_path)
    exp.start()
    try:
        assert exp.wait_sim() == 0, exp.log("sim")[-3000:]
    finally:
        exp.stop()
    return exp


OWN_MAX_M = 0.055       # a robot's own map, every landmark (measured worst 0.037 m)
MERGED_MAX_M = 0.045    # a merged map, every landmark (measured worst 0.031 m)
MERGED_RMSE_M = 0.027   # a merged map's RMSE (measured worst 0.019 m)


def _rmse(errs: dict[int, float]) -> float:
    return float(np.sqrt(np.mean(np.square(list(errs.values())))))


def _check_merged(exp: Experiment, name: str, landmarks: set[int]) -> dict[int, float]:
    errs = exp.landmark_errors(exp.obs.merged[name], name)
    print(f"{name} merged: max {max(errs.values()):.4f} m, RMSE {_rmse(errs):.4f} m")
    assert set(errs) == landmarks, (name, sorted(errs), sorted(landmarks))
    assert max(errs.values()) < MERGED_MAX_M, (name, errs)
    assert _rmse(errs) < MERGED_RMSE_M, (name, errs)
    return errs


def _check_own_maps_and_waypoints(exp: Experiment) -> None:
    for r in exp.cfg.robots:
        errs = exp.landmark_errors(exp.obs.maps[r.name], r.name)
        assert errs, f"{r.name} mapped nothing"
        print(f"{r.name} own map: max {max(errs.values()):.4f} m, RMSE {_rmse(errs):.4f} m")
        assert max(errs.values()) < OWN_MAX_M, (r.name, errs)
        # the robot followed its waypoints (using only its own estimate) to within 0.3 m
        track = np.array([p for _, p in exp.obs.truth[r.name]])
        for wp in r.waypoints:
            d = np.min(np.hypot(track[:, 0] - wp[0], track[:, 1] - wp[1]))
            assert d < 0.3, (r.name, wp, d)
        st = exp.obs.stats[r.name]
        assert st["steps"] > 100 and st["dropped"] == {}


def test_seed_experiment_unknown_initial_poses(tmp_path):
    exp = _run(ROOT / "fleet.toml", tmp_path)
    print("\n" + table_4_2(exp))
    _check_own_maps_and_waypoints(exp)
    for r in exp.cfg.robots:
        assert exp.obs.maps[r.name]["frame"] == f"{r.name}/start"
    # before merging (its own map: the local SEIF never absorbs a peer's information),
    # turtlebot2 knows only the landmarks it saw itself
    own2 = {l["id"] for l in exp.obs.maps["turtlebot2"]["landmarks"]}
    assert own2 == {1, 2, 6}, own2
    # after: all six, near the truth in the world frame
    for name in ("turtlebot1", "turtlebot2"):
        merged = exp.obs.merged[name]
        _check_merged(exp, name, {1, 2, 3, 4, 5, 6})
        peer = "turtlebot1" if name == "turtlebot2" else "turtlebot2"
        assert merged["merged_with"] == [peer]
        # the estimated transform between the frames is the true one, to a few cm / mrad
        from fleetlib.se2 import between

        T_true = between(exp.T_world_map(name), exp.T_world_map(peer))
        T_est = np.asarray(merged["T_self_peer"][peer])
        dt, da = np.hypot(*(T_est[:2] - T_true[:2])), abs(math.remainder(T_est[2] - T_true[2], 2 * math.pi))
        print(f"{name}: T_self_peer off by {dt:.4f} m, {da:.4f} rad")
        assert dt < 0.03 and da < 0.01
        assert exp.obs.stats[name]["bytes_exchanged"] > 0


def test_seed_experiment_known_initial_poses(tmp_path):
    exp = _run(_with_initial_pose(tmp_path, "known"), tmp_path)
    print("\n" + table_4_2(exp))
    _check_own_maps_and_waypoints(exp)
    for name in ("turtlebot1", "turtlebot2"):
        assert exp.obs.maps[name]["frame"] == "world"
        merged = exp.obs.merged[name]
        _check_merged(exp, name, {1, 2, 3, 4, 5, 6})
        # frames agree up to the residual offset of the maps, estimated (not assumed zero):
        # a few cm / mrad here, where both robots see landmarks from their start
        peer = next(iter(merged["T_self_peer"]))
        T = np.asarray(merged["T_self_peer"][peer])
        assert np.hypot(*T[:2]) < 0.05 and abs(T[2]) < 0.02, T
        assert merged["excluded"] == {} and set(merged["versions"]) == {"turtlebot1", "turtlebot2"}


def test_three_robots_every_merged_map_covers_the_union(tmp_path):
    """turtlebot2 and turtlebot3 share one landmark only: they merge through turtlebot1 (a chain),
    and every merged map holds the union of all robots' landmarks, each origin counted once."""
    exp = Experiment(ROOT / "examples" / "three_turtlebots.toml", tmp_path, sim_args=["--duration", "40"])
    exp.start()
    try:
        assert exp.wait_sim() == 0, exp.log("sim")[-3000:]
    finally:
        exp.stop()
    print("\n" + table_4_2(exp))
    names = [r.name for r in exp.cfg.robots]
    union = set().union(*({l["id"] for l in exp.obs.maps[n]["landmarks"]} for n in names))
    assert len(union) >= 7
    for n in names:
        merged = exp.obs.merged[n]
        assert sorted(merged["merged_with"]) == sorted(set(names) - {n}), (n, merged["merged_with"])
        _check_merged(exp, n, union)
        assert len(merged["landmarks"]) == len(union)  # each landmark once: common ones collapsed
        # the chain: turtlebot2 and turtlebot3 are linked through turtlebot1 only
        links = {tuple(p) for p in merged["links"]}
        assert {("turtlebot1", "turtlebot2"), ("turtlebot1", "turtlebot3")} <= links, (n, links)
        assert ("turtlebot2", "turtlebot3") not in links, (n, links)


# Real time (not lockstep): under load an agent may skip frames and the merge rounds come at
# other instants, so the table varies run to run. Measured (this machine, load 50-250, two
# runs): own maps worst 0.019 m, merged worst 0.036 m, merged RMSE worst 0.024 m (README:
# 0.010-0.016 m RMSE). The bounds (about 3x) hold under load and still tell a working pipeline
# (centimetres) from a broken one (decimetres).
UP_OWN_MAX_M = 0.10
UP_MERGED_MAX_M = 0.10
UP_MERGED_RMSE_M = 0.05


def test_fleet_up_default_demo_table_is_bounded(tmp_path):
    """`fleet up` on the default fleet.toml (the README's demo table), real time."""
    rd = tmp_path / "run"
    out = tmp_path / "up.out"
    with open(out, "w") as f:
        proc = subprocess.run(fleet_cmd("up", str(ROOT / "fleet.toml"), "--run-dir", str(rd), "--listen",
                                        f"tcp/127.0.0.1:{free_port()}", "--no-progress", "--no-camera-record"),
                              stdout=f, stderr=subprocess.STDOUT, cwd=tmp_path, timeout=400)
    text = out.read_text()
    assert proc.returncode == 0, text[-3000:]
    assert "Landmark errors in the world frame" in text
    print("\n" + text[text.index("Landmark errors in the world frame"):][:2000])
    rep = json.loads((rd / "report.json").read_text())
    summary = rep["landmark_errors"]["summary"]
    for name, seen in (("turtlebot1", 5), ("turtlebot2", 3)):
        s = summary[name]
        print(name, s)
        assert s["before"]["landmarks"] >= seen - 1 and s["before"]["max_m"] < UP_OWN_MAX_M, (name, s)
        assert s["after"]["landmarks"] == 6, (name, s)
        assert s["after"]["max_m"] < UP_MERGED_MAX_M and s["after"]["rmse_m"] < UP_MERGED_RMSE_M, (name, s)
