"""``fleet eval``'s gap figures on synthetic run directories with known truth: the centralized
batch reference (``datasets.batch`` through ``fleet.batch``), the robots' map disagreement, the
spread over runs and the ``--json`` contract.

The run directories are written by the project's own recorder (``fleet.recorder.RunRecorder``:
``recording.mcap`` and the per-robot files) from a simulated drive: two robots on arcs at a
constant command (v, w), every landmark measured at every 0.1 s step. Odometry is the command
with a control error drawn from the fleet file's velocity motion model (M = diag(a1 v^2 + a2 w^2
+ f^2, a3 v^2 + a4 w^2 + f^2), Probabilistic Robotics Table 5.3, f = the SEIF's floor), the
measurements have the fleet file's range and bearing sigmas: exactly the model the batch
assumes, so without noise it must recover the truth and with noise its error must match its
own marginal covariances (mean NEES ~2 in 2-D).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from testkit import write_fleet

from datasets import batch as core
from datasets.mrclam import arc
from fleet import batch as fbatch
from fleet import evaluate as ev
from fleet.recorder import RunRecorder
from fleetlib import keys, msgs
from fleetlib.se2 import compose, inverse, rot, transform_points, wrap_angle
from robot_agent.seif import SEIFConfig

needs_gtsam = pytest.mark.skipif(not core.available(), reason="gtsam (the batch extra) is not installed")

LANDMARKS = {1: (2.0, 2.5), 2: (-2.0, 2.4), 3: (-2.6, -1.8), 4: (2.4, -2.2), 5: (0.2, 3.2), 6: (0.0, -3.0),
             7: (3.2, 0.3), 8: (-3.3, 0.4)}
COLORS = [[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [0, 1, 1], [1, 0, 1], [1, 0.5, 0], [0.5, 0, 1]]
ROBOTS = {"r1": (-1.0, -0.5, 0.0), "r2": (1.0, 0.8, 2.0)}
ALPHAS = (0.02, 0.0, 0.0, 0.02)
RANGE_SIGMA, BEARING_SIGMA = 0.05, 0.01
DT, STEPS, U = 0.1, 150, (0.3, 0.25)


def _fleet(path, known: bool, robots=ROBOTS):
    return write_fleet(path / "fleet.toml", robots=[(n, list(p)) for n, p in robots.items()],
                       landmarks=[(j, COLORS[k], list(p)) for k, (j, p) in enumerate(sorted(LANDMARKS.items()))],
                       tables={"sim": {"duration_s": STEPS * DT},
                               "slam": {"initial_pose": "known" if known else "unknown", "motion_noise": "velocity",
                                        "motion_alphas": list(ALPHAS), "range_sigma_m": RANGE_SIGMA,
                                        "bearing_sigma_rad": BEARING_SIGMA}})


def _control_sigmas(u) -> np.ndarray:
    f = SEIFConfig().motion_floor
    v, w = abs(u[0]), abs(u[1])
    a1, a2, a3, a4 = ALPHAS
    return np.sqrt([a1 * v * v + a2 * w * w + f[0] ** 2, a3 * v * v + a4 * w * w + f[1] ** 2])


def make_run(path, seed: int = 0, known: bool = True, noisy: bool = True, map_offset=(0.0, 0.0),
             robots=ROBOTS, landmarks_of=None) -> dict[str, np.ndarray]:
    """A run directory at ``path``; returns the true start poses. Each robot's own and merged
    map (hand-made) are the true landmarks shifted by ``map_offset`` (world frame)."""
    rng = np.random.default_rng(seed)
    path.mkdir(parents=True, exist_ok=True)
    _fleet(path, known, robots)
    (path / "run.json").write_text(json.dumps({"kind": "sim", "initial_pose": "known" if known else "unknown",
                                               "robots": sorted(robots), "duration_s": STEPS * DT}))
    rec = RunRecorder(path, robots=list(robots), start_poses={n: list(p) for n, p in robots.items()}, camera_hz=0)
    tick = [10 ** 18]

    def put(key, m):
        tick[0] += 1
        rec.offer(key, msgs.encode(m), tick[0])

    put(keys.SIM_WORLD, msgs.World(stamp=0.0, landmarks=[msgs.WorldLandmark(id=j, color=COLORS[k], position=list(p))
                                                         for k, (j, p) in enumerate(sorted(LANDMARKS.items()))],
                                   robots=[msgs.WorldRobot(name=n, pose=list(p)) for n, p in robots.items()]))
    for name, start in robots.items():
        seen = LANDMARKS if landmarks_of is None else {j: LANDMARKS[j] for j in landmarks_of[name]}
        x, o = np.array(start, dtype=float), np.zeros(3)
        for k in range(STEPS + 1):
            un = np.array(U, dtype=float)
            if k > 0:
                x = compose(x, arc(np.zeros(3), U, DT))
                if noisy:
                    un = un + rng.normal(0.0, 1.0, 2) * _control_sigmas(U)
                o = compose(o, arc(np.zeros(3), un, DT))
            dets = []
            for j, p in seen.items():
                d = np.asarray(p) - x[:2]
                r, b = math.hypot(*d), wrap_angle(math.atan2(d[1], d[0]) - x[2])
                if noisy:
                    r, b = r + rng.normal(0.0, RANGE_SIGMA), wrap_angle(b + rng.normal(0.0, BEARING_SIGMA))
                dets.append(msgs.Detection(id=j, range=r, bearing=b))
            dets.append(msgs.Detection(robot="other", range=1.0, bearing=0.0))   # a sighting: not a landmark
            t = k * DT
            put(keys.odom(name), msgs.Odom(stamp=t, pose=o.tolist(), twist=un.tolist(), seq=k))
            put(keys.detections(name), msgs.Detections(stamp=t, detections=dets, odom_pose=o.tolist()))
            put(keys.truth(name), msgs.Truth(stamp=t, pose=x.tolist()))
        frame = "world" if known else f"{name}/start"
        T = np.zeros(3) if known else inverse(np.asarray(start))
        lms = [msgs.LandmarkEstimate(id=j, mean=transform_points(T, np.asarray(p) + map_offset).tolist(),
                                     cov=(np.eye(2) * 0.01).tolist()) for j, p in seen.items()]
        put(keys.map_(name), msgs.Map(stamp=STEPS * DT, frame=frame, pose=[0.0, 0.0, 0.0],
                                      pose_cov=np.eye(3).tolist(), landmarks=lms))
        put(keys.merged(name), msgs.Merged(stamp=STEPS * DT, frame=frame, pose=[0.0, 0.0, 0.0],
                                           pose_cov=np.eye(3).tolist(), landmarks=lms,
                                           merged_with=[n for n in robots if n != name],
                                           T_self_peer={n: [0.0, 0.0, 0.0] for n in robots if n != name}))
    rec.close()
    return {n: np.asarray(p, dtype=float) for n, p in robots.items()}


def _batch_errors(run, known: bool):
    names = sorted(ROBOTS)
    b, info = fbatch.run_batch(str(run), names)
    truth = {j: np.asarray(p) for j, p in LANDMARKS.items()}
    T = np.zeros(3) if known else np.asarray(ROBOTS["r1"])
    return b, info, ev.landmark_errors(b.landmarks, truth, T)


# ----------------------------------------------------------------------------- the batch


@needs_gtsam
@pytest.mark.parametrize("known", [True, False])
def test_batch_recovers_the_truth_from_exact_data(tmp_path, known):
    make_run(tmp_path / "run", noisy=False, known=known)
    b, info, e = _batch_errors(tmp_path / "run", known)
    assert b.frame == ("world" if known else "r1/start")
    assert e["matched"] == len(LANDMARKS) and b.stats["robots"] == ["r1", "r2"] and b.stats["excluded"] == {}
    # no fit: the unknown mode's frame is r1's start, which the gauge prior fixes exactly
    assert e["landmark_rmse_m"] < 1e-6 and e["landmark_max_m"] < 1e-6
    # every detections message is a node (151 per robot), every landmark detection a factor, the sighting none
    assert b.stats["poses"] == 2 * (STEPS + 1) and b.stats["measurements"] == 2 * (STEPS + 1) * len(LANDMARKS)
    assert b.stats["rejected"] == 0
    np.testing.assert_allclose(b.poses["r2"][1][0], ROBOTS["r2"] if known else
                               compose(inverse(ROBOTS["r1"]), ROBOTS["r2"]), atol=1e-6)
    assert info["noise"]["range_sigma_m"] == RANGE_SIGMA and info["noise"]["motion"]["model"] == "velocity"


@needs_gtsam
def test_batch_error_matches_its_covariance_with_model_noise(tmp_path):
    """Twelve seeds, noise drawn from the very model the batch assumes: the solution's chi-square
    per degree of freedom is 1 (about 4 400 dof: +-0.02; measured 0.972-1.020), the realised
    landmark errors agree with the batch's own marginals (mean NEES 2 in 2-D, measured 2.05;
    the landmarks of one run share the trajectory's error, so the mean over 96 is loose) and the
    RMSE is the one the marginals predict, sqrt(mean trace Sigma) = 7.0 mm (measured ratio 0.99)."""
    nees, sq, pred = [], [], []
    for seed in range(12):
        run = tmp_path / f"run{seed}"
        make_run(run, seed=seed, known=True)
        b, _info, _e = _batch_errors(run, True)
        assert 0.94 < b.stats["chi2_per_dof"] < 1.06, (seed, b.stats)
        assert b.stats["rejected"] <= 8                  # the 99.9 % gate: ~2.4 of 2 416 expected
        for j, (m, C) in b.landmarks.items():
            err = m - np.asarray(LANDMARKS[j])
            nees.append(float(err @ np.linalg.solve(C, err)))
            sq.append(float(err @ err))
            pred.append(float(np.trace(C)))
    assert 1.5 < float(np.mean(nees)) < 2.6, np.mean(nees)
    assert 0.85 < math.sqrt(np.mean(sq) / np.mean(pred)) < 1.15
    assert 0.006 < math.sqrt(np.mean(pred)) < 0.008


@needs_gtsam
def test_batch_leaves_out_a_robot_it_cannot_place(tmp_path):
    robots = {**ROBOTS, "r3": (0.5, -2.0, 1.0)}
    make_run(tmp_path / "run", noisy=False, known=False, robots=robots,
             landmarks_of={"r1": list(LANDMARKS), "r2": [1, 2, 5, 7], "r3": [6]})
    b, _info = fbatch.run_batch(str(tmp_path / "run"), sorted(robots))
    assert b.stats["robots"] == ["r1", "r2"] and set(b.stats["excluded"]) == {"r3"}
    assert "shares 1 landmark" in b.stats["excluded"]["r3"]
    truth = {j: np.asarray(p) for j, p in LANDMARKS.items()}
    assert ev.landmark_errors(b.landmarks, truth, np.asarray(ROBOTS["r1"]))["landmark_rmse_m"] < 1e-6


def test_track_nodes_from_messages():
    odom = [msgs.Odom(stamp=0.01 * k, pose=[0.01 * k, 0.0, 0.0], twist=[1.0, 0.0]) for k in range(301)]
    dets = [msgs.Detections(stamp=0.5, odom_pose=[0.5, 0.0, 0.0],
                            detections=[msgs.Detection(id=3, range=1.0, bearing=0.1),
                                        msgs.Detection(id=3, range=2.0, bearing=0.2),     # a second of one id: dropped
                                        msgs.Detection(robot="b", range=1.0, bearing=0.0),
                                        msgs.Detection(id=4, range=0.0, bearing=0.0)]),   # no range: dropped
            msgs.Detections(stamp=2.345, odom_pose=None, detections=[msgs.Detection(id=5, range=1.5, bearing=-0.3)])]
    t = fbatch.track_from_messages("a", odom, dets, start=[1.0, 2.0, 0.5], max_step_s=1.0)
    # nodes: the first odometry (0), the detections (0.5), odometry once 1 s passed without a node
    # (1.5), the detections (2.345); no more odometry node: 3.0 is only 0.655 s after the last
    np.testing.assert_allclose(t.stamps, [0.0, 0.5, 1.5, 2.345])
    np.testing.assert_allclose(t.odom[3], [2.345, 0.0, 0.0], atol=1e-9)   # interpolated in the odometry
    assert t.meas == [(1, 3, 1.0, 0.1), (3, 5, 1.5, -0.3)]
    np.testing.assert_allclose(t.start, [1.0, 2.0, 0.5])


# ----------------------------------------------------------------------------- disagreement


def test_disagreement_on_hand_made_maps():
    a = {1: np.array([0.0, 0.0]), 2: np.array([2.0, 0.0]), 3: np.array([0.0, 3.0])}
    b = {j: p + [0.3, 0.4] for j, p in a.items()}                      # 0.5 m off everywhere, same shape
    c = {1: a[1] + [0.1, 0.0], 9: np.array([5.0, 5.0])}                 # one landmark in common with a and b
    d = {9: np.array([5.0, 5.0])}                                        # none with a
    out = ev.disagreement({"a": a, "b": b, "c": c, "d": d})
    assert out["pairs"]["a|b"] == pytest.approx(0.5)
    assert out["pairs_aligned"]["a|b"] == pytest.approx(0.0, abs=1e-12)
    assert out["pairs"]["a|c"] == pytest.approx(0.1) and out["pairs_aligned"]["a|c"] is None
    assert out["pairs"]["b|c"] == pytest.approx(math.hypot(0.2, 0.4))
    assert out["pairs"]["a|d"] is None and out["common"]["a|d"] == 0 and out["pairs"]["c|d"] == 0.0
    assert out["rms_max"] == pytest.approx(0.5) and out["common"]["a|b"] == 3
    # a rotation of 0.1 rad about landmark 1: RMS of |p - R p| over the three = 2 sin(0.05) * rms(|p|)
    r = {j: rot(0.1) @ p for j, p in a.items()}
    out = ev.disagreement({"a": a, "r": r})
    assert out["pairs"]["a|r"] == pytest.approx(2 * math.sin(0.05) * math.sqrt((0 + 4 + 9) / 3))
    assert out["rms_max_aligned"] == pytest.approx(0.0, abs=1e-12)


def test_disagreement_of_a_run_dir_in_the_world_frame(tmp_path):
    """Maps in each robot's start frame are compared in the world (true start poses): a map that
    is right in its own frame but 0.3 m off in the world disagrees by 0.3 m."""
    run = tmp_path / "run"
    make_run(run, noisy=False, known=False)
    d = run / "robots" / "r2"
    mg = json.loads((d / "merged.json").read_text())
    T = inverse(np.asarray(ROBOTS["r2"]))
    for lm in mg["landmarks"]:
        lm["mean"] = transform_points(T, np.asarray(LANDMARKS[lm["id"]]) + [0.0, 0.3]).tolist()
    (d / "merged.json").write_text(json.dumps(mg))
    res = ev.evaluate_run(str(run), batch="off")
    dis = res["merged_disagreement_m"]
    assert dis["pairs"]["r1|r2"] == pytest.approx(0.3) and dis["rms_max"] == pytest.approx(0.3)
    assert dis["rms_max_aligned"] == pytest.approx(0.0, abs=1e-9) and dis["maps"] == {"r1": "merged", "r2": "merged"}
    assert res["merged"]["r2"]["landmark_rmse_m"] == pytest.approx(0.3)
    assert res["merged"]["r2"]["landmark_max_m"] == pytest.approx(0.3)
    # a robot without a merged map holds its own
    (d / "merged.json").unlink()
    dis = ev.evaluate_run(str(run), batch="off")["merged_disagreement_m"]
    assert dis["pairs"]["r1|r2"] == pytest.approx(0.0, abs=1e-9) and dis["maps"]["r2"] == "own"


# ----------------------------------------------------------------------------- spread and --json


def test_spread_over_two_run_dirs(tmp_path, capsys):
    runs = []
    for k, off in enumerate([(0.1, 0.0), (0.0, 0.3)]):
        run = tmp_path / f"run{k}"
        make_run(run, seed=k, noisy=True, map_offset=off)
        runs.append(str(run))
    assert ev.main(runs + ["--json", "--no-plots", "--no-batch"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert [r["run_dir"] for r in out["runs"]] == runs
    s = out["spread"]
    assert s["runs"] == 2
    w = s["summary"]["merged_worst_landmark_rmse_m"]
    assert (w["min"], w["median"], w["max"], w["n"]) == (pytest.approx(0.1), pytest.approx(0.2), pytest.approx(0.3), 2)
    m = s["merged"]["r2"]["landmark_rmse_m"]
    assert (m["min"], m["max"]) == (pytest.approx(0.1), pytest.approx(0.3))
    assert s["merged"]["r1"]["landmarks"]["median"] == len(LANDMARKS)
    assert s["summary"]["batch_landmark_rmse_m"]["n"] == 0           # --no-batch
    assert s["summary"]["merged_disagreement_rms_max_m"]["max"] == pytest.approx(0.0, abs=1e-9)
    for r in out["runs"]:
        assert {"robots", "merged", "summary"} <= set(r) and "batch" not in r
    # the table and Markdown forms of several runs
    assert ev.main(runs + ["--no-plots", "--no-batch"]) == 0
    text = capsys.readouterr().out
    assert "spread over 2 runs" in text and "run0" in text and "run1" in text
    assert ev.main(runs + ["--markdown", "--no-plots", "--no-batch"]) == 0
    assert "| worst merged lm RMSE m | 0.100 | 0.200 | 0.300 | 2 |" in capsys.readouterr().out


@needs_gtsam
def test_json_contract_with_the_batch(tmp_path, capsys):
    run = tmp_path / "run"
    make_run(run, seed=3, noisy=True, map_offset=(0.05, 0.0))
    assert ev.main([str(run), "--json", "--no-plots", "--batch"]) == 0
    out = json.loads(capsys.readouterr().out)
    for part in ("robots", "merged"):                    # the original contract, unchanged
        assert set(out[part]) == {"r1", "r2"}
        for e in out[part].values():
            assert {"landmark_rmse_m", "ate_m", "landmarks"} <= set(e)
            assert {"landmark_rmse_aligned_m", "landmark_max_m", "ratio_to_batch", "ratio_to_batch_aligned"} <= set(e)
    b = out["batch"]
    assert {"landmark_rmse_m", "landmark_rmse_aligned_m", "landmarks", "solver", "factors"} <= set(b)
    # measurements (less the gated ones), odometry, two start priors
    assert b["landmarks"] == len(LANDMARKS) and b["rejected"] < 10
    assert b["factors"] == 2 * (STEPS + 1) * len(LANDMARKS) - b["rejected"] + 2 * STEPS + 2
    assert b["noise"]["source"].startswith("the run's fleet file") and b["initial_pose"] == "known"
    m = out["merged"]["r1"]
    assert m["landmark_rmse_m"] == pytest.approx(0.05)
    assert m["ratio_to_batch"] == pytest.approx(0.05 / b["landmark_rmse_m"])
    assert b["robots"]["r1"]["ate_m"] < 0.05
    dis = out["merged_disagreement_m"]
    assert set(dis["pairs"]) == {"r1|r2"} and dis["rms_max"] == pytest.approx(0.0, abs=1e-9)
    sm = out["summary"]
    assert sm["batch_landmark_rmse_m"] == b["landmark_rmse_m"] and sm["ratio_to_batch_max"] == pytest.approx(
        max(e["ratio_to_batch"] for e in out["merged"].values()))
    assert json.loads((run / "eval.json").read_text())["batch"]["factors"] == b["factors"]
    # the table names the batch and its noise
    assert ev.main([str(run), "--no-plots"]) == 0
    text = capsys.readouterr().out
    assert "batch" in text and "joint" in text and "noise from" in text


def test_batch_unavailable_and_bad_input(tmp_path, capsys):
    run = tmp_path / "run"
    make_run(run, noisy=False)
    (run / "recording.mcap").unlink()
    assert ev.main([str(run), "--json", "--no-plots"]) == 0           # auto: the reason, no batch
    out = json.loads(capsys.readouterr().out)
    assert "batch" not in out and "recording.mcap" in out["batch_skipped"]
    assert ev.main([str(run), "--json", "--no-plots", "--batch"]) == 1   # required: a failure
    assert "no batch reference" in capsys.readouterr().err
    assert ev.main([str(run), str(tmp_path / "nope"), "--no-plots"]) == 2
    with pytest.raises(SystemExit) as e:
        ev.main([str(run), "--batch", "--no-batch"])
    assert e.value.code == 2
