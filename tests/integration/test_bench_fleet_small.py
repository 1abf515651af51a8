"""`fleet bench fleet` end to end, small: three robots in a generated field, real processes
(simulator and agents as `fleet up` starts them), one JSON object with sane figures."""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]

KEYS = {"robots", "real_time_factor", "cpu_s_per_agent_per_sim_s", "cpu_s_sim_per_sim_s", "bus_bytes_per_agent_per_s",
        "merges_per_agent", "adoptions_per_agent", "turns_left_per_agent", "merge_cpu_s_per_agent_per_sim_s",
        "consensus_time_s", "merged_rmse_m_max", "collisions"}


@pytest.mark.slow
def test_bench_fleet_three_robots(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    p = subprocess.run([sys.executable, "-m", "fleet", "bench", "fleet", "--robots", "3", "--duration", "30",
                        "--json", "--keep", str(tmp_path)], cwd=ROOT, env=env, capture_output=True, text=True,
                       timeout=400)
    assert p.returncode == 0, p.stderr[-3000:]
    assert "[bench fleet] 3 robots" in p.stderr                 # progress goes to stderr ...
    out = json.loads(p.stdout)                                   # ... one JSON object to stdout
    (case,) = out["cases"]
    assert KEYS <= set(case)
    assert case["robots"] == 3 and case["landmarks"] == 6 and case["mode"] == "paced"
    # the window opens at the first clock reading the bench sees at or after the warm-up (it polls
    # every 50 ms: on a loaded machine the reading comes later, 2.06 s was seen); the rates are
    # computed over the window reported, wherever it opened
    assert 2.0 <= case["sim_window_s"][0] < 3.0 and case["sim_window_s"][1] >= 30.0
    # paced at 1x: under a loaded machine the factor and the frames processed fall; a broken pacing gives >> 1
    # (frames processed: steps per camera frame between two of the agent's stats messages; a
    # motion-only step while a frame is late counts too, so a little over 1 is possible)
    assert 0.3 < case["real_time_factor"] < 1.1 and 0.3 < case["frames_processed_min"] <= 1.05
    assert 0.005 < case["cpu_s_per_agent_per_sim_s"] < 1.0 and 0.01 < case["cpu_s_sim_per_sim_s"] < 1.0
    # each agent publishes at least its pose and detections at the 10 Hz camera rate
    assert 1000 < case["bus_bytes_per_agent_per_s"] < 200_000
    # three robots take merge turns (slam.merge_turns): each computes some rounds and adopts the others'
    assert case["merge_turns"] is True and case["merged_maps"] == 3
    assert case["merges_per_agent"] >= 1 and case["adoptions_per_agent"] >= 1 and case["turns_left_per_agent"] >= 1
    assert case["merges_per_agent"] + case["adoptions_per_agent"] >= 3
    assert case["views_adopted_per_agent"] >= 1          # the computing member's exact view of the robot
    assert 0.0 < case["merge_cpu_s_per_agent_per_sim_s"] < case["cpu_s_per_agent_per_sim_s"]
    # the split by thread: the main (camera) loop and Zenoh's runtime measured, the Python
    # threads the rest; each a real share of the whole
    split = case["cpu_s_per_agent_per_sim_s_by_thread"]
    assert set(split) == {"main", "python", "native"}
    assert split["main"] > 0.2 * case["cpu_s_per_agent_per_sim_s"] and split["native"] > 0.0
    assert split["python"] > 0.0
    assert sum(split.values()) == pytest.approx(case["cpu_s_per_agent_per_sim_s"], abs=2e-4)
    assert case["consensus_landmarks"] >= 4 and case["consensus_time_s"] is not None
    assert 2.0 < case["consensus_time_s"] <= 30.5
    assert case["merged_rmse_m_max"] < 0.2
    assert case["collisions"]["robot_robot"] == 0 and case["agent_restarts"] == 0
    # every contact listed (up to 20), each with the state of its robots as it began
    coll = case["collisions"]
    assert len(coll["events"]) == min(20, coll["robot_robot"] + coll["robot_world"])
    for ev in coll["events"]:
        assert ev["kind"] in ("robot_robot", "robot_world") and ev["robots"]
        assert all(len(state) == 5 for state in ev["robots"].values())
    assert (tmp_path / "field3.toml").exists() and (tmp_path / "run3" / "logs" / "sim.log").exists()
