"""Monte-Carlo consistency (NEES) of the filters in a simulated landmark world.

The EKF and the unsparsified SEIF (exact mean) must be consistent: the run-averaged robot
NEES, averaged over time, inside the 95 % chi-square band for M runs of a 3-dof statistic
(Bar-Shalom), and the map NEES per degree of freedom near 1. Sparsification and amortized
recovery make SEIF overconfident (Eustice, Walter & Leonard 2005; docs/seif.md,
consistency study); this test reports by how much and bounds it, so that a regression shows. The full
study with every recovery strategy is `fleet bench consistency --json` (README).
"""

import pytest

from robot_agent.study import chi2_band, run_study, summarize

pytestmark = pytest.mark.slow
RUNS, STEPS = 10, 160


@pytest.fixture(scope="module")
def summary():
    res = run_study(["ekf", "seif_exact_dense", "seif_sparse_exact", "seif_block", "seif_gs1"],
                    runs=RUNS, steps=STEPS, max_active=8, seed=0)
    s = summarize(res)
    print("\nvariant              robot NEES  in-band  map NEES/dof  robot RMSE  map RMSE")
    for k, v in s.items():
        print(f"{k:<20} {v['robot_nees']:10.2f} {v['robot_nees_in_band']:8.2f} {v['map_nees_per_dof']:12.2f}"
              f" {v['robot_rmse_m']:11.3f} {v['map_rmse_m']:9.3f}")
    return s


def test_ekf_and_unsparsified_seif_are_consistent(summary):
    lo, hi = chi2_band(RUNS, 3)
    for name in ("ekf", "seif_exact_dense"):
        v = summary[name]
        assert lo <= v["robot_nees"] <= hi, (name, v["robot_nees"], (lo, hi))
        assert v["robot_nees_in_band"] > 0.8, name
        assert 0.7 <= v["map_nees_per_dof"] <= 1.4, (name, v["map_nees_per_dof"])
    # the two are the same filter on the same linearisation points
    assert abs(summary["ekf"]["robot_nees"] - summary["seif_exact_dense"]["robot_nees"]) < 1e-6


def test_sparsification_and_amortized_recovery_overconfidence_is_bounded(summary):
    ekf = summary["ekf"]["robot_nees"]
    sparse = summary["seif_sparse_exact"]["robot_nees"]
    block = summary["seif_block"]["robot_nees"]
    gs1 = summary["seif_gs1"]["robot_nees"]
    # sparsification alone: overconfident, but within a small factor of the EKF (k = 8)
    assert ekf <= sparse * 1.2 and sparse < 3.0 * ekf
    # the default recovery (block) stays close to exact recovery; the book's single
    # Gauss-Seidel sweep is the larger effect (seif.md 11.3 finds the same)
    assert block < 3.0 * ekf
    assert gs1 > block
    # errors stay comparable to the EKF's
    assert summary["seif_block"]["robot_rmse_m"] < 1.5 * summary["ekf"]["robot_rmse_m"]
