"""`fleet report` on a hand-made run directory: hand-computed frame conversions and errors."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from testkit import fleet_toml

from fleet import report
from fleet.rundir import read_tum, tum_line

FLEET = fleet_toml([("a", [1.0, 2.0, 1.5707963267948966])],
                   [(1, [1.0, 0.0, 0.0], [1.0, 3.1]), (2, [0.0, 1.0, 0.0], [-2.0, 0.0])],
                   walls=[([-4.0, -4.0], [4.0, -4.0])])


def _lm(i, mean, var=0.01):
    return {"id": i, "mean": mean, "cov": [[var, 0.0], [0.0, 4 * var]]}


def make_run(rd):
    (rd / "robots" / "a").mkdir(parents=True)
    (rd / "truth").mkdir()
    (rd / "fleet.toml").write_text(FLEET)
    (rd / "run.json").write_text(json.dumps({"kind": "sim", "robots": ["a"], "seed": 7, "restarts": {"a": 1}}))
    (rd / "truth" / "landmarks.json").write_text(json.dumps([{"id": 1, "position": [1.0, 3.1]},
                                                             {"id": 2, "position": [-2.0, 0.0]}]))
    d = rd / "robots" / "a"
    (d / "start_pose.json").write_text(json.dumps({"pose": [1.0, 2.0, math.pi / 2]}))
    (d / "frame.txt").write_text("a/start\n")
    (d / "estimate.tum").write_text(tum_line(0.0, [0, 0, 0]) + "\n" + tum_line(1.0, [1.0, 0, 0]) + "\n")
    (d / "truth.tum").write_text(tum_line(0.0, [1.0, 2.0, math.pi / 2]) + "\n"
                                 + tum_line(1.0, [1.0, 3.2, math.pi / 2]) + "\n")
    base = {"frame": "a/start", "pose": [1.0, 0.0, 0.0], "pose_cov": np.eye(3).tolist()}
    (d / "map.json").write_text(json.dumps({**base, "schema": "Map/1", "landmarks": [_lm(1, [1.0, 0.0])]}))
    (d / "merged.json").write_text(json.dumps({**base, "schema": "Merged/1", "merged_with": ["b"],
                                               "landmarks": [_lm(1, [1.05, 0.0]), _lm(2, [2.0, 3.0])]}))
    (d / "stats.json").write_text(json.dumps({"landmarks": 1, "merges": 2, "bytes_exchanged": 10,
                                              "update_ms_per_measurement": {"1": 0.25},
                                              "restored_from_checkpoint": True}))


def test_tables_by_hand(tmp_path):
    make_run(tmp_path)
    rep = report.build(tmp_path, sparsification=False)
    rows = {r["id"]: r for r in rep["landmark_errors"]["rows"]}
    # start (1, 2, pi/2): start-frame (1, 0) is world (1, 3); truth (1, 3.1)
    a1 = rows[1]["robots"]["a"]
    assert a1["before"]["estimate"] == pytest.approx([1.0, 3.0], abs=1e-9)
    assert a1["before"]["error_m"] == pytest.approx(0.1, abs=1e-4)
    assert a1["after"]["error_m"] == pytest.approx(0.05, abs=1e-4)
    # start-frame (2, 3) is world (1 - 3, 2 + 2) = (-2, 4): 4 m from landmark 2
    assert rows[2]["robots"]["a"]["before"] is None
    assert rows[2]["robots"]["a"]["after"]["error_m"] == pytest.approx(4.0, abs=1e-4)
    s = rep["landmark_errors"]["summary"]["a"]
    assert s["before"]["landmarks"] == 1 and s["after"]["landmarks"] == 2
    assert s["after"]["rmse_m"] == pytest.approx(math.sqrt((0.05 ** 2 + 16) / 2), abs=1e-4)
    # estimate (0,0),(1,0) in the start frame = world (1,2),(1,3); truth (1,2),(1,3.2)
    assert rep["robots"]["a"]["ate_m"] == pytest.approx(math.sqrt(0.04 / 2), abs=1e-4)
    assert rep["robots"]["a"]["restarts"] == 1 and rep["robots"]["a"]["restored_from_checkpoint"] is True
    assert rep["update_ms_per_measurement"] == {"a": {"1": 0.25}}
    w = read_tum(tmp_path / "robots" / "a" / "estimate_world.tum")
    np.testing.assert_allclose(w[:, 1:3], [[1.0, 2.0], [1.0, 3.0]], atol=1e-6)
    assert set(rep["figures"]) >= {"map_a.png", "fleet.png", "update_time.png"}
    for f in rep["figures"]:
        assert (tmp_path / "figures" / f).stat().st_size > 1000
    assert json.loads((tmp_path / "report.json").read_text())["landmark_errors"] == rep["landmark_errors"]
    text = report.format_landmark_table(rep)
    assert "a before merge" in text and "0.10m" in text and "4.00m" in text


def test_covariance_rotates_with_the_frame():
    got = report.to_world_landmarks({"landmarks": [_lm(1, [1.0, 0.0])]}, np.array([0.0, 0.0, math.pi / 2]))
    mean, cov = got[1]
    np.testing.assert_allclose(mean, [0.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(cov, [[0.04, 0.0], [0.0, 0.01]], atol=1e-12)


def test_main_exit_codes(tmp_path, capsys):
    assert report.main([str(tmp_path / "nope")]) == 2
    make_run(tmp_path)
    assert report.main([str(tmp_path), "--no-sparsification", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["robots"]["a"]["frame"] == "a/start"
