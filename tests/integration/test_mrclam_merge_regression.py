"""Dataset 1 regression of consensus merging (issue 11), offline: the whole recording, five
robots, known start poses, the agent's SEIF per robot, then merger.consensus.

The issue's target for every robot's merged map (robot5 included): at least 14 landmarks and
a landmark RMSE of at most 0.105 m with no fit (1.25 times the joint batch's 0.084 m); the
robots' merged maps agree within 0.05 m RMS (offline, with one set of posteriors, exactly).
Measured when written: 0.084 m (0.061 m after the fit) for every robot, robot5 excluded
(chi2 557 for 27 redundant dof, 21 times its covariance against the fleet's 1.6).
"""

import math

import numpy as np
import pytest
from testkit import DATASET1, need_data

from datasets import mrclam, offline
from fleet import evaluate as ev

pytestmark = [need_data, pytest.mark.slow]


def test_every_merged_map_meets_the_issue_target_and_they_agree():
    ds = mrclam.load(DATASET1)
    res = offline.run_dataset(ds, ("seif",), "known")["seif"]
    merged = res["merged"]
    assert sorted(merged) == sorted(ds.robots)
    maps = {}
    for n, m in merged.items():
        e = ev.landmark_errors(m.fused.landmarks, ds.landmarks)
        assert e["landmarks"] >= 14, (n, e["landmarks"])
        assert e["landmark_rmse_m"] <= 0.105, (n, e["landmark_rmse_m"], m.excluded)
        assert e["landmark_rmse_aligned_m"] <= 0.08, (n, e["landmark_rmse_aligned_m"])
        maps[n] = {j: mean for j, (mean, _C) in m.fused.landmarks.items()}
        # every exclusion says why; a robot excluded still holds the others' consensus
        for who, why in m.excluded.items():
            assert "inconsistent" in why or "no common" in why, (n, who, why)
    names = sorted(maps)
    worst = max(math.sqrt(np.mean([np.sum((maps[a][j] - maps[b][j]) ** 2) for j in maps[a]]))
                for a in names for b in names if a < b)
    assert worst < 1e-9
    # a robot is never left alone: everyone merged with at least three others
    assert all(len(m.fused.merged_with) >= 3 for m in merged.values())


def test_start_pose_anchors_the_merge_where_the_filters_claim_too_much():
    """The last 491 s of Dataset 1 as a recording of its own (mrclam.window): four of five
    robots drift 0.15-0.5 rad in heading before they map, while their posteriors claim
    0.01-0.03 rad for their frames. With the start pose's heading anchor
    (robot_agent.anchoring) the merged map is 0.074 m against the window's joint batch of
    0.060 m; merged on the filters' own claims it is 0.114 m (measured when written)."""
    ds = mrclam.window(mrclam.load(DATASET1), 1000.0, 500.0)
    worst = {}
    for anchor in (True, False):
        res = offline.run_dataset(ds, ("seif",), "known", offline.NoiseModel(anchor=anchor))["seif"]
        errs = [ev.landmark_errors(m.fused.landmarks, ds.landmarks) for m in res["merged"].values()]
        assert all(e["landmarks"] >= 14 for e in errs)
        worst[anchor] = max(e["landmark_rmse_m"] for e in errs)
        posts = [r.post for r in res["runs"].values()]
        assert all((p.anchor is not None) == anchor for p in posts)
    assert worst[True] <= 0.090, worst
    assert worst[False] >= worst[True] + 0.02, worst
