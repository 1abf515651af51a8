"""fleet.evaluate: metrics on synthetic trajectories and maps with known answers."""

import json

import numpy as np
import pytest

from fleet import evaluate as ev
from fleet.rundir import read_track, tum_text
from fleetlib.se2 import inverse, rot, transform_points


def _track(n=200):
    t = np.linspace(0.0, 20.0, n)
    P = np.column_stack([np.cos(0.3 * t) * 2, np.sin(0.2 * t) * 3, np.unwrap(0.3 * t) % (2 * np.pi) - np.pi])
    return t, P


def test_umeyama_recovers_a_rigid_transform():
    rng = np.random.default_rng(1)
    src = rng.uniform(-5, 5, (10, 2))
    T = np.array([1.5, -2.0, 2.5])
    dst = transform_points(T, src)
    assert np.allclose(ev.umeyama_se2(src, dst), T)
    assert np.allclose(ev.umeyama_se2(src[:1], dst[:1])[2], 0.0)


def test_ate_of_rigidly_transformed_truth():
    t, G = _track()
    T_frame_world = np.array([0.7, -1.1, 1.0])
    E = ev.apply_pose(T_frame_world, G)          # the truth expressed in another frame
    a = ev.ate(t, E, t, G)
    assert a["ate_aligned_m"] == pytest.approx(0.0, abs=1e-9)
    assert a["ate_m"] > 0.5
    a = ev.ate(t, E, t, G, T_world_frame=inverse(T_frame_world))
    assert a["ate_m"] == pytest.approx(0.0, abs=1e-9) and a["heading_rmse_rad"] == pytest.approx(0.0, abs=1e-9)


def test_ate_with_a_known_offset_and_interpolation():
    t, G = _track(2001)
    ts = np.linspace(-1.0, 21.0, 57)             # off the truth grid, some outside its span
    mask, Gi = ev.interpolate_track(t, G, ts)
    assert mask.sum() == np.count_nonzero((ts >= 0) & (ts <= 20))
    E = Gi.copy()
    E[:, 1] += 0.1                                # 10 cm in y: ATE 0.1 m unaligned
    a = ev.ate(ts[mask], E, t, G)
    assert a["ate_m"] == pytest.approx(0.1, abs=2e-3) and a["n"] == mask.sum()
    assert a["ate_aligned_m"] == pytest.approx(0.0, abs=2e-3)


def test_landmark_errors_start_frame_and_nees():
    truth = {6: np.array([1.0, 2.0]), 7: np.array([-3.0, 0.5]), 8: np.array([4.0, -1.0])}
    T_w_s = np.array([2.0, 1.0, 0.8])             # true start pose
    C = np.diag([0.01, 0.04])
    est = {j: (transform_points(inverse(T_w_s), p), rot(-0.8) @ C @ rot(-0.8).T) for j, p in truth.items()}
    e = ev.landmark_errors(est, truth, T_w_s)
    assert e["landmark_rmse_m"] == pytest.approx(0.0, abs=1e-9) and e["landmarks"] == 3
    # shift every estimate by 0.1 m along x of the world: RMSE 0.1, NEES 0.01 / 0.01 = 1
    est2 = {j: (transform_points(inverse(T_w_s), p + [0.1, 0.0]), rot(-0.8) @ C @ rot(-0.8).T) for j, p in truth.items()}
    e = ev.landmark_errors(est2, truth, T_w_s)
    assert e["landmark_rmse_m"] == pytest.approx(0.1) and e["nees"] == pytest.approx(1.0)
    assert e["landmark_rmse_aligned_m"] == pytest.approx(0.0, abs=1e-9)
    e = ev.landmark_errors({99: (np.zeros(2), None)}, truth)
    assert e["landmark_rmse_m"] is None and e["landmarks"] == 1 and e["matched"] == 0


def test_tum_roundtrip(tmp_path):
    t, P = _track(50)
    p = tmp_path / "a.tum"
    p.write_text(tum_text(t, P))
    t2, P2 = read_track(p)
    assert np.allclose(t2, t, atol=1e-6) and np.allclose(P2[:, :2], P[:, :2], atol=1e-6)
    assert np.allclose(np.cos(P2[:, 2] - P[:, 2]), 1.0)


def test_eval_cli_on_a_synthetic_run_dir(tmp_path, capsys):
    run = tmp_path / "run"
    truth = {6: [1.0, 2.0], 7: [-3.0, 0.5], 8: [4.0, -1.0]}
    (run / "truth").mkdir(parents=True)
    (run / "truth" / "landmarks.json").write_text(json.dumps([{"id": j, "position": p} for j, p in truth.items()]))
    t, G = _track()
    T_w_s = G[0]
    d = run / "robots" / "r1"
    d.mkdir(parents=True)
    (d / "truth.tum").write_text(tum_text(t, G))
    (d / "start_pose.json").write_text(json.dumps({"pose": list(T_w_s)}))
    (d / "frame.txt").write_text("r1/start\n")
    (d / "estimate.tum").write_text(tum_text(t, ev.apply_pose(inverse(T_w_s), G)))
    lms = [{"id": j, "mean": list(transform_points(inverse(T_w_s), np.array(p) + [0.0, 0.2])), "cov": [[0.04, 0], [0, 0.04]]}
           for j, p in truth.items()]
    (d / "map.json").write_text(json.dumps({"frame": "r1/start", "landmarks": lms}))
    (d / "merged.json").write_text(json.dumps({"frame": "r1/start", "landmarks": lms, "merged_with": ["r2"],
                                               "bytes_exchanged": 123}))
    (d / "stats.json").write_text(json.dumps({"bytes_exchanged": 123}))
    assert ev.main([str(run), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    r = out["robots"]["r1"]
    assert r["ate_m"] == pytest.approx(0.0, abs=1e-5)
    assert r["landmark_rmse_m"] == pytest.approx(0.2, abs=1e-6) and r["landmarks"] == 3
    assert r["bytes_exchanged"] == 123
    assert out["merged"]["r1"]["landmark_rmse_m"] == pytest.approx(0.2, abs=1e-6)
    assert (run / "eval.json").exists() and (run / "figures" / "trajectories.png").exists()
    assert ev.main([str(tmp_path / "nope")]) == 2
