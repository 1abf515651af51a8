"""fleet.window_study on Dataset 1: windows of the recording, merged maps and the frame check."""

import json
import subprocess
import sys

from testkit import DATASET1, ROOT, need_data, scaled

from fleet import window_study


def test_similarity_fit_recovers_a_stretch():
    import numpy as np
    rng = np.random.default_rng(2)
    Q = rng.uniform(-4, 4, (12, 2))
    a, s = 0.4, 1.03
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    P = (R.T @ (Q - [0.5, -1.0]).T).T / s              # a map stretched by 1/s, rotated, shifted
    scale, rmse = window_study.similarity_fit(P, Q)
    assert abs(scale - s) < 1e-12 and rmse < 1e-12
    scale, rmse = window_study.similarity_fit(P + rng.normal(0, 0.01, P.shape), Q)
    assert abs(scale - s) < 0.01 and 0.0 < rmse < 0.03


def test_window_starts():
    assert window_study.windows(1490.0, 500.0, 250.0) == [0.0, 250.0, 500.0, 750.0, 1000.0]
    assert window_study.windows(100.0, 500.0, 250.0) == []


@need_data
def test_window_study_json_on_two_windows():
    p = subprocess.run([sys.executable, "-m", "fleet.window_study", DATASET1, "--robots", "1,2,3", "--length", "150",
                        "--step", "600", "--variants", "default-seif,oc-ekf", "--no-batch", "--json"],
                       capture_output=True, text=True, timeout=scaled(600), cwd=ROOT)
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    assert [w["start_s"] for w in out["windows"]] == [0.0, 600.0, 1200.0]
    for w in out["windows"]:
        assert 100.0 < w["end_s"] - w["start_s"] <= 150.0
        for name in ("default-seif", "oc-ekf"):
            v = w["variants"][name]
            assert v["landmarks"] >= 3 and 0.0 < v["merged_rmse_m"] < 1.5, (w["start_s"], name, v)
            assert set(v["frame_z"]) == {"robot1", "robot2", "robot3"}
            for n, d in v["maps"].items():      # every map against the truth, and the merge's view of it
                assert 0.8 < d["scale"] < 1.2 and 0.0 <= d["shape_similarity_m"] <= d["shape_se2_m"] + 1e-12, (n, d)
                assert d["merge_shape_scale"] is None or d["merge_shape_scale"] >= 1.0
    bad = subprocess.run([sys.executable, "-m", "fleet.window_study", DATASET1, "--variants", "nope"],
                         capture_output=True, text=True, timeout=scaled(60), cwd=ROOT)
    assert bad.returncode == 2 and "bad argument" in bad.stderr
