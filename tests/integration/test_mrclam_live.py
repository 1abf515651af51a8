"""A live replay of Dataset 1 through real agent processes (``fleet dataset mrclam``).

Two robots, the first 180 s, ten times faster than real time, over Zenoh on loopback; the
agents (``fleet agent``, robot_agent/node.py) run the same SEIF and merge code as in the
simulation with perception bypassed. Errors are bounded relative to the EKF run offline on
the same data (datasets/offline.py): the live agent steps at every odometry message and
every scan, gates with marginals cached at the map rate and may merge with an older peer
posterior, so the bound is looser than the offline SEIF's 25 %: within 50 % of the EKF plus
10 cm (landmarks, after the SE(2) fit) and 15 cm (trajectory, after the SE(2) fit). The
unaligned trajectory error is dominated by the rigid rotation the estimate inherits from the
heading drift before the first landmarks closed it (docs/mrclam.md); in the agent that early
phase depends on when odometry and detections are processed, which varies with the machine's
load, so its bound is wider: twice the EKF's plus 30 cm (observed: 0.3-0.8 m vs the EKF's 0.42 m).
"""

import importlib.util
import json
import subprocess

import numpy as np
import pytest
from testkit import DATASET1, fleet_cmd, need_data, scaled

from datasets import mrclam, offline
from fleet import evaluate as ev

pytestmark = [
    need_data,
    pytest.mark.slow,
    pytest.mark.skipif(importlib.util.find_spec("robot_agent.node") is None, reason="the live agent is missing"),
]

DURATION_S = 180.0


def test_live_replay_two_robots_within_bounds_of_ekf(tmp_path):
    run = tmp_path / "run"
    cmd = fleet_cmd("dataset", "mrclam", DATASET1, "--robots", "1,2",
           "--duration", str(DURATION_S), "--speed", "10", "--initial-pose", "known", "--run-dir", str(run))
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=scaled(900))
    assert p.returncode == 0, p.stderr[-3000:]
    for n in ("robot1", "robot2"):
        for f in ("estimate.tum", "map.json", "stats.json", "truth.tum", "start_pose.json"):
            assert (run / "robots" / n / f).exists(), (n, f)
    from fleet.recorder import read_mcap

    topics = {t for t, _s, _lt, _d in read_mcap(run / "recording.mcap")}
    assert {"robot/robot1/odom", "robot/robot2/detections", "robot/robot1/map", "sim/truth/robot2"} <= topics
    p = subprocess.run(fleet_cmd("eval", str(run), "--json"),
                       capture_output=True, text=True, timeout=scaled(300))
    assert p.returncode == 0, p.stderr
    live = json.loads(p.stdout)

    ds = mrclam.crop(mrclam.load(DATASET1, robots=[1, 2]), DURATION_S)
    ekf = offline.run_dataset(ds, ("ekf",), "known")["ekf"]
    for n in ("robot1", "robot2"):
        e_run = ekf["runs"][n]
        r = ds.robots[n]
        e_lm = ev.landmark_errors(e_run.landmarks, ds.landmarks)
        e_ate = ev.ate(e_run.stamps, e_run.poses, r.gt_t, r.gt_pose)
        got = live["robots"][n]
        assert got["landmarks"] >= e_lm["landmarks"] - 1
        assert got["landmark_rmse_aligned_m"] <= 1.5 * e_lm["landmark_rmse_aligned_m"] + 0.10, (n, got, e_lm)
        assert got["ate_aligned_m"] <= 1.5 * e_ate["ate_aligned_m"] + 0.15, (n, got, e_ate)
        # unaligned: see the module docstring (the inherited start rotation varies with timing)
        assert got["ate_m"] <= 2.0 * e_ate["ate_m"] + 0.3, (n, got, e_ate)
    merged = [live["merged"][n] for n in ("robot1", "robot2") if n in live["merged"]]
    assert merged, "no agent published a merged map"
    e_m = ev.landmark_errors(ekf["merged"]["robot1"].fused.landmarks, ds.landmarks)
    for m in merged:
        assert m["landmarks"] >= e_m["landmarks"] - 1
        assert m["landmark_rmse_aligned_m"] <= 1.5 * e_m["landmark_rmse_aligned_m"] + 0.10, (m, e_m)
        assert m["bytes_exchanged"] > 0
    # consensus (issue 11): the replay ends once both agents fused the same posterior versions;
    # then their merged maps (known start poses: both in the world frame) are the same numbers
    mj = {n: json.loads((run / "robots" / n / "merged.json").read_text()) for n in ("robot1", "robot2")}
    assert mj["robot1"]["versions"] == mj["robot2"]["versions"], {n: m["versions"] for n, m in mj.items()}
    assert set(mj["robot1"]["versions"]) == {"robot1", "robot2"} and mj["robot1"]["excluded"] == {}
    lm = {n: {l["id"]: np.asarray(l["mean"]) for l in m["landmarks"]} for n, m in mj.items()}
    assert set(lm["robot1"]) == set(lm["robot2"])
    assert max(np.max(np.abs(lm["robot1"][j] - lm["robot2"][j])) for j in lm["robot1"]) < 1e-9
