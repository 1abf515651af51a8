"""Dataset 1 regression of the single-robot filters (offline path, known start poses).

Every robot's own SEIF map, with the dataset path's default noise model (datasets.offline
``NoiseModel()``: docs/mrclam.md, "Filter study"), must stay near the figures measured when
the model was chosen (``REACHED``), robot5 included, and no worse than issue 11's plain EKF
(``PLAIN_EKF``) on robots 1, 3 and 4 (robots 2 and 5 are not there yet: ``NOT_YET``). The run is deterministic (no random numbers), so the margin
only absorbs floating-point differences between machines: a model or filter change that
moves a map by more than a few centimetres fails here.
"""

from testkit import DATASET1, need_data

from datasets import mrclam, offline
from fleet import evaluate as ev

PLAIN_EKF = {"robot1": 0.245, "robot2": 0.124, "robot3": 0.495, "robot4": 0.421, "robot5": 0.363}
# fleet/filter_study.py, the chosen model (docs/mrclam.md, "Filter study"): robots 2 and 5
# stay above the plain EKF's figures (0.136 vs 0.124, 0.451 vs 0.363), the others below
REACHED = {"robot1": 0.194, "robot2": 0.136, "robot3": 0.380, "robot4": 0.081, "robot5": 0.451}
NOT_YET = {"robot2", "robot5"}
MARGIN_M = 0.03


@need_data
def test_every_own_map_of_dataset1_near_the_reached_figures():
    ds = mrclam.load(DATASET1)
    ids = set(ds.landmarks)
    got = {}
    for name, rec in ds.robots.items():
        run = offline.run_filter(rec, "seif", offline.NoiseModel(), "known", landmark_ids=ids)
        e = ev.landmark_errors(run.landmarks, ds.landmarks)
        assert e["landmarks"] == 15, (name, e["landmarks"])
        got[name] = round(e["landmark_rmse_m"], 3)
        # the gate removes outliers, not the data
        st = run.stats
        assert st["rejected"] < 0.15 * (st["accepted"] + st["rejected"]), (name, st)
    for name, rmse in got.items():
        assert rmse <= REACHED[name] + MARGIN_M, (name, got, REACHED)
        if name not in NOT_YET:
            assert rmse <= PLAIN_EKF[name], (name, got, PLAIN_EKF)
