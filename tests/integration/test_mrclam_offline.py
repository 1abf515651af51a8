"""datasets.offline on the first 300 s of MR.CLAM Dataset 1 (robots 1 and 2), and the
``fleet dataset mrclam --offline`` -> ``fleet eval --json`` pipeline.

Bounds are relative to the EKF on the same data (same noise, same gate, same linearisation
points): the SEIF with sparsification (the default max_active, 8) and block recovery is an
approximation of the same posterior, so it may be somewhat worse than the EKF, but not much:
per robot within 25 % (+2 cm / +5 cm slack for the few-landmark case), the merged map within
10 % (+1 cm). The absolute sanity bound (EKF merged map, after the SE(2) fit, under 0.15 m)
is the documented range noise (0.12-0.13 m): a map averaging dozens of sightings per
landmark must beat a single measurement.
"""

import dataclasses
import json
import os
import subprocess

import numpy as np
import pytest
from testkit import DATASET1, fleet_cmd, need_data, scaled

from datasets import mrclam, offline
from fleet import evaluate as ev
from fleetlib.se2 import between, wrap_angle

pytestmark = [need_data, pytest.mark.slow]


@pytest.fixture(scope="module")
def ds300():
    return mrclam.crop(mrclam.load(DATASET1, robots=[1, 2]), 300.0)


@pytest.fixture(scope="module")
def known(ds300):
    return offline.run_dataset(ds300, ("seif", "ekf"), "known")


def _lm(ds, lms, T=None):
    return ev.landmark_errors(lms, ds.landmarks, T)


def _ate(ds, run):
    r = ds.robots[run.robot]
    return ev.ate(run.stamps, run.poses, r.gt_t, r.gt_pose)


def test_seif_within_bounds_of_ekf_per_robot(ds300, known):
    for name in ("robot1", "robot2"):
        s, e = known["seif"]["runs"][name], known["ekf"]["runs"][name]
        ls, le = _lm(ds300, s.landmarks), _lm(ds300, e.landmarks)
        assert ls["landmarks"] == le["landmarks"] >= 12
        assert ls["landmark_rmse_aligned_m"] <= 1.25 * le["landmark_rmse_aligned_m"] + 0.02, (name, ls, le)
        assert ls["landmark_rmse_m"] <= 1.25 * le["landmark_rmse_m"] + 0.05, (name, ls, le)
        a_s, a_e = _ate(ds300, s), _ate(ds300, e)
        assert a_s["ate_m"] <= 1.25 * a_e["ate_m"] + 0.05, (name, a_s, a_e)
        # the gate removes outliers, not the data
        st = s.stats
        assert st["rejected"] < 0.05 * (st["accepted"] + st["rejected"])


def test_seif_merged_within_10_percent_of_ekf(ds300, known):
    ms, me = known["seif"]["merged"]["robot1"], known["ekf"]["merged"]["robot1"]
    assert ms.fused.merged_with == ("robot2",) and ms.frame == "world"
    ls, le = _lm(ds300, ms.fused.landmarks), _lm(ds300, me.fused.landmarks)
    assert ls["landmarks"] == 15
    assert le["landmark_rmse_aligned_m"] < 0.15
    assert ls["landmark_rmse_aligned_m"] <= 1.10 * le["landmark_rmse_aligned_m"] + 0.01, (ls, le)
    assert ls["landmark_rmse_m"] <= 1.25 * le["landmark_rmse_m"] + 0.05, (ls, le)
    assert ms.bytes_exchanged > 0


def test_unknown_initial_pose_alignment_recovers_the_start_transform(ds300):
    res = offline.run_dataset(ds300, ("seif", "ekf"), "unknown")
    r1, r2 = ds300.robots["robot1"], ds300.robots["robot2"]
    T_true = between(r1.start_pose, r2.start_pose)
    err = {}
    for kind in ("seif", "ekf"):
        m = res[kind]["merged"]["robot1"]
        assert m.frame == "robot1/start" and "robot2" in m.T_self_peer
        T = m.T_self_peer["robot2"]
        err[kind] = (np.hypot(*(T[:2] - T_true[:2])), abs(wrap_angle(T[2] - T_true[2])))
        lm = _lm(ds300, m.fused.landmarks, r1.start_pose)
        assert lm["landmarks"] == 15 and lm["landmark_rmse_aligned_m"] < 0.15
    # Each robot's own map is rotated in its start frame by the heading drift before the map
    # closed (0.1-0.2 rad here, the batch optimum too): the transform is as good as the EKF's.
    assert err["ekf"][0] < 1.0 and err["ekf"][1] < 0.3
    assert err["seif"][0] <= 1.25 * err["ekf"][0] + 0.1 and err["seif"][1] <= 1.25 * err["ekf"][1] + 0.03, err


def test_gate_rejects_injected_gross_outliers(ds300):
    rec = ds300.robots["robot1"]
    rng = np.random.default_rng(5)
    scans, injected = [], []
    for k, sc in enumerate(rec.scans):
        if k > 50 and k % 10 == 0 and sc.landmarks:
            j, r, b = sc.landmarks[0]
            bad = (j, r + rng.uniform(1.5, 3.0), b) if k % 20 else (j, r, wrap_angle(b + rng.uniform(0.3, 1.0)))
            sc = dataclasses.replace(sc, landmarks=(bad,) + sc.landmarks[1:])
            injected.append((float(sc.t), int(j), "range" if k % 20 else "bearing"))
        scans.append(sc)
    dirty = dataclasses.replace(rec, scans=scans)
    clean = offline.run_filter(rec, "ekf", initial_pose="known")
    gated = offline.run_filter(dirty, "ekf", initial_pose="known")
    assert len(injected) > 50
    rejected = set(gated.stats["rejected_at"])
    hit = [x for x in injected if x[:2] in rejected]
    # every +1.5-3 m range outlier; a +0.3-1 rad bearing outlier passes while the heading is
    # that uncertain (4 of 36 here, measured): >= 90 % of all (measured 67 of 71)
    assert all(x[:2] in rejected for x in injected if x[2] == "range")
    assert len(hit) >= 0.9 * len(injected), (len(hit), len(injected))
    lc, lg = _lm(ds300, clean.landmarks), _lm(ds300, gated.landmarks)
    assert lg["landmark_rmse_aligned_m"] <= lc["landmark_rmse_aligned_m"] + 0.02
    ungated = offline.run_filter(dirty, "ekf", offline.NoiseModel(gate_chi2=1e12), initial_pose="known")
    assert _lm(ds300, ungated.landmarks)["landmark_rmse_aligned_m"] > lg["landmark_rmse_aligned_m"]


def test_cli_offline_then_eval_json_contract(tmp_path):
    run = tmp_path / "run"
    env = dict(os.environ)
    cmd = fleet_cmd("dataset", "mrclam", DATASET1, "--offline", "--robots", "1,2",
           "--duration", "60", "--filters", "seif,ekf", "--no-batch", "--initial-pose", "unknown",
           "--run-dir", str(run))
    p = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=scaled(300))
    assert p.returncode == 0, p.stderr
    for f in ("fleet.toml", "run.json", "truth/landmarks.json", "robots/robot1/estimate.tum",
              "robots/robot1/map.json", "robots/robot1/merged.json", "robots/robot1/start_pose.json",
              "robots/robot2/truth.tum", "baselines/ekf/robots/robot2/map.json"):
        assert (run / f).exists(), f
    from fleetlib import config

    cfg = config.load(str(run / "fleet.toml"))
    assert [r.name for r in cfg.robots] == ["robot1", "robot2"] and cfg.sensors.camera.enabled is False
    assert {lm.id for lm in cfg.world.landmarks} == set(range(6, 21))
    assert json.loads((run / "run.json").read_text())["kind"] == "mrclam"
    p = subprocess.run(fleet_cmd("eval", str(run), "--truth", DATASET1, "--json"),
                       capture_output=True, text=True, timeout=scaled(300))
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    for part in ("robots", "merged"):
        assert set(out[part]) == {"robot1", "robot2"}
        for e in out[part].values():
            assert {"landmark_rmse_m", "ate_m", "landmarks"} <= set(e)
            assert isinstance(e["landmarks"], int) and e["landmarks"] > 0
            assert e["landmark_rmse_m"] is None or e["landmark_rmse_m"] >= 0.0
    assert out["robots"]["robot1"]["ate_m"] > 0.0 and "ekf" in out["baselines"]
    assert (run / "eval.json").exists()


def test_cli_window_of_a_recording_scores_on_its_own_time_base(tmp_path):
    """``--start``: a window of the recording is a run of its own. Scored against the run
    directory's truth and against the dataset directory (``--truth``), the trajectory errors
    are the same and small: a time base off by the window's start would put the groundtruth
    600 s away and the ATE metres off."""
    run = tmp_path / "win"
    p = subprocess.run(fleet_cmd("dataset", "mrclam", DATASET1, "--offline", "--robots", "1,2", "--start", "600",
                                 "--duration", "60", "--filters", "seif", "--no-batch", "--initial-pose", "known",
                                 "--run-dir", str(run)), capture_output=True, text=True, timeout=scaled(300))
    assert p.returncode == 0, p.stderr
    pre = json.loads((run / "run.json").read_text())["preprocessing"]
    assert pre["window_start_s"] == 600.0 and pre["window_duration_s"] == 60.0
    outs = []
    for extra in ([], ["--truth", DATASET1]):
        q = subprocess.run(fleet_cmd("eval", str(run), "--json", "--no-plots", *extra),
                           capture_output=True, text=True, timeout=scaled(300))
        assert q.returncode == 0, q.stderr
        outs.append(json.loads(q.stdout))
    for name in ("robot1", "robot2"):
        a, b = outs[0]["robots"][name]["ate_m"], outs[1]["robots"][name]["ate_m"]
        assert a == pytest.approx(b, abs=0.01) and a < 0.5, (name, a, b)
    bad = subprocess.run(fleet_cmd("dataset", "mrclam", DATASET1, "--offline", "--start", "9000", "--no-batch",
                                   "--run-dir", str(tmp_path / "bad")), capture_output=True, text=True,
                         timeout=scaled(300))
    assert bad.returncode == 2 and "fewer than 2 odometry stamps" in bad.stderr


@pytest.mark.skipif(not offline.gtsam_available(),
                    reason="gtsam is not installed: the batch reference is optional (pip install 'mrslam[batch]')")
def test_gtsam_batch_reference_is_the_better_estimate(ds300, known):
    """The batch full-SLAM reference that docs/mrclam.md quotes (datasets.offline.run_gtsam, as
    `fleet dataset mrclam --offline` runs it): on the same data, noise and gate, the optimum over
    the whole trajectory maps at least as well as the filters, per robot and jointly."""
    runs = known["seif"]["runs"]
    for name in ("robot1", "robot2"):
        b = offline.run_gtsam(ds300, [name], runs, initial_pose="known")
        assert b.frame == "world" and set(b.poses) == {name}
        stamps, poses = b.poses[name]
        np.testing.assert_allclose(stamps, runs[name].stamps)       # poses at the filter's step instants
        lb = _lm(ds300, b.landmarks)
        ls, le = _lm(ds300, runs[name].landmarks), _lm(ds300, known["ekf"]["runs"][name].landmarks)
        print(name, "batch", lb, "seif", ls, "ekf", le)
        assert lb["landmarks"] == ls["landmarks"]
        # the batch is the likelihood optimum: its map's SHAPE is at least as good as the filters'; its
        # anchoring (error with no fit) depends on the heading drift before the first landmarks,
        # where a filter can be luckier (robot2 here: filter 0.11 m, batch 0.15 m with no fit)
        assert lb["landmark_rmse_aligned_m"] <= min(ls["landmark_rmse_aligned_m"], le["landmark_rmse_aligned_m"]) + 0.01, \
            (name, lb, ls, le)
        assert lb["landmark_rmse_m"] <= max(ls["landmark_rmse_m"], le["landmark_rmse_m"]) + 0.05, (name, lb, ls, le)
        for C in (c for _m, c in b.landmarks.values()):
            assert np.all(np.linalg.eigvalsh(C) > 0)
    joint = offline.run_gtsam(ds300, ["robot1", "robot2"], runs, initial_pose="known")
    lj = _lm(ds300, joint.landmarks)
    lm_seif = _lm(ds300, known["seif"]["merged"]["robot1"].fused.landmarks)
    print("joint batch", lj, "seif merged", lm_seif)
    assert lj["landmarks"] == 15
    # shape (after a fit) at least as good as the fused SEIF map; anchoring within 0.1 m of it
    assert lj["landmark_rmse_aligned_m"] <= lm_seif["landmark_rmse_aligned_m"] + 0.01, (lj, lm_seif)
    assert lj["landmark_rmse_m"] <= lm_seif["landmark_rmse_m"] + 0.10, (lj, lm_seif)
