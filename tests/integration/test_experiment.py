"""The seed's experiment as multi-process tests: `fleet sim` plus one `fleet agent` per robot,
real Zenoh on loopback, lockstep (reproducible and as fast as the machine allows)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from testkit import ROOT, Experiment, table_4_2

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


def _check_own_maps_and_waypoints(exp: Experiment) -> None:
    # issue 4: every landmark a robot could see is within 0.10 m of the truth (world frame)
    for r in exp.cfg.robots:
        errs = exp.landmark_errors(exp.obs.maps[r.name], r.name)
        assert errs, f"{r.name} mapped nothing"
        assert max(errs.values()) < 0.10, (r.name, errs)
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
    # after: all six, each within 0.10 m of the truth in the world frame
    for name in ("turtlebot1", "turtlebot2"):
        merged = exp.obs.merged[name]
        errs = exp.landmark_errors(merged, name)
        assert set(errs) == {1, 2, 3, 4, 5, 6}, (name, errs)
        assert max(errs.values()) < 0.10, (name, errs)
        peer = "turtlebot1" if name == "turtlebot2" else "turtlebot2"
        assert merged["merged_with"] == [peer]
        # the estimated transform between the frames is the true one, to a few cm / mrad
        from fleetlib.se2 import between

        T_true = between(exp.T_world_map(name), exp.T_world_map(peer))
        T_est = np.asarray(merged["T_self_peer"][peer])
        assert np.hypot(*(T_est[:2] - T_true[:2])) < 0.08
        assert abs(math.remainder(T_est[2] - T_true[2], 2 * math.pi)) < 0.03
        assert exp.obs.stats[name]["bytes_exchanged"] > 0


def test_seed_experiment_known_initial_poses(tmp_path):
    exp = _run(_with_initial_pose(tmp_path, "known"), tmp_path)
    print("\n" + table_4_2(exp))
    _check_own_maps_and_waypoints(exp)
    for name in ("turtlebot1", "turtlebot2"):
        assert exp.obs.maps[name]["frame"] == "world"
        merged = exp.obs.merged[name]
        errs = exp.landmark_errors(merged, name)
        assert set(errs) == {1, 2, 3, 4, 5, 6} and max(errs.values()) < 0.10, (name, errs)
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
        errs = exp.landmark_errors(merged, n)
        assert set(errs) == union, (n, sorted(errs), sorted(union))
        assert max(errs.values()) < 0.15, (n, errs)
        assert len(merged["landmarks"]) == len(union)  # each landmark once: common ones collapsed
