"""``fleet eval``'s batch reference end to end: a real fleet (``fleet up``: simulator and agent
processes, the recorder) and an offline MR.CLAM run, each evaluated by ``python -m fleet eval``.

- The seed fleet (``fleet.toml``: two robots, six landmarks, unknown start poses), 30 s in
  lockstep, as fast as the machine goes: the batch solves the recorded odometry and detections
  of both robots jointly, in turtlebot1's start frame. A seeded lockstep run is reproducible;
  measured: batch 0.009 m (0.006 m after a fit) over 6 landmarks, 545 measurements.
- Dataset 1, robots 1 and 2, the first 120 s, known start poses, offline: the batch ``fleet eval``
  computes from the dataset (its own incremental initial guess) is the optimum the offline path
  found from the EKF's estimate (``baselines/gtsam``): one graph, one solver, one optimum.
"""

from __future__ import annotations

import json
import subprocess

import pytest
from testkit import DATASET1, ROOT, fleet_cmd, free_port, need_data, scaled

from datasets import batch as core

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(not core.available(), reason="gtsam (the batch extra) is not installed")]


def test_seed_fleet_then_eval_json_with_the_batch(tmp_path):
    run = tmp_path / "run"
    p = subprocess.run(fleet_cmd("up", str(ROOT / "fleet.toml"), "--duration", "30", "--lockstep", "--rtf", "0",
                                 "--no-progress", "--no-report", "--no-camera-record", "--listen",
                                 f"tcp/127.0.0.1:{free_port()}", "--run-dir", str(run)),
                       capture_output=True, text=True, timeout=scaled(300))
    assert p.returncode == 0, p.stderr[-3000:]
    # the run ends once both agents merged both final posteriors (fleet.settle), however fast
    # the 30 simulated seconds went by
    assert json.loads((run / "run.json").read_text())["settle"]["settled"] is True
    for n in ("turtlebot1", "turtlebot2"):
        mg = json.loads((run / "robots" / n / "merged.json").read_text())
        st = json.loads((run / "robots" / n / "stats.json").read_text())
        assert mg["versions"] == st["merge_held"] and st["merge_due"] == []
    p = subprocess.run(fleet_cmd("eval", str(run), "--json", "--no-plots", "--batch"),
                       capture_output=True, text=True, timeout=scaled(300))
    assert p.returncode == 0, p.stderr[-3000:]
    out = json.loads(p.stdout)
    b = out["batch"]
    assert b["frame"] == "turtlebot1/start" and b["robots_used"] == ["turtlebot1", "turtlebot2"]
    assert b["landmarks"] == 6 and b["measurements"] > 400 and b["excluded"] == {}
    assert b["landmark_rmse_m"] < 0.02 and b["landmark_rmse_aligned_m"] < 0.012, b
    assert b["noise"]["range_sigma_m"] > 0 and b["initial_pose"] == "unknown"
    for n in ("turtlebot1", "turtlebot2"):
        assert b["robots"][n]["ate_m"] < 0.03
        for part in ("robots", "merged"):
            e = out[part][n]
            assert {"landmark_rmse_m", "ate_m", "landmarks"} <= set(e)
            assert e["ratio_to_batch"] == pytest.approx(e["landmark_rmse_m"] / b["robots"][n]["landmark_rmse_m"])
    dis = out["merged_disagreement_m"]
    assert set(dis["pairs"]) == {"turtlebot1|turtlebot2"} and dis["rms_max"] is not None
    assert out["summary"]["batch_landmark_rmse_m"] == b["landmark_rmse_m"]


@need_data
def test_offline_dataset_eval_batch_is_the_offline_optimum(tmp_path):
    run = tmp_path / "run"
    p = subprocess.run(fleet_cmd("dataset", "mrclam", DATASET1, "--offline", "--robots", "1,2", "--duration", "120",
                                 "--filters", "seif,ekf", "--initial-pose", "known", "--run-dir", str(run)),
                       capture_output=True, text=True, timeout=scaled(600))
    assert p.returncode == 0, p.stderr[-3000:]
    p = subprocess.run(fleet_cmd("eval", str(run), "--truth", DATASET1, "--json", "--no-plots", "--batch"),
                       capture_output=True, text=True, timeout=scaled(600))
    assert p.returncode == 0, p.stderr[-3000:]
    out = json.loads(p.stdout)
    b = out["batch"]
    ref = out["baselines"]["gtsam"]["merged"]["robot1"]       # the offline joint batch, EKF-initialised
    assert b["frame"] == "world" and b["landmarks"] == ref["landmarks"] >= 10
    assert b["landmark_rmse_m"] == pytest.approx(ref["landmark_rmse_m"], abs=1e-4)
    assert b["landmark_rmse_aligned_m"] == pytest.approx(ref["landmark_rmse_aligned_m"], abs=1e-4)
    assert b["noise"]["source"].startswith("datasets.offline.NoiseModel")
    assert b["noise"]["range_sigma_m"] == 0.13 and "offline" in b["source"]
    for n in ("robot1", "robot2"):
        assert out["merged"][n]["ratio_to_batch"] == pytest.approx(out["merged"][n]["landmark_rmse_m"]
                                                                   / b["landmark_rmse_m"])
