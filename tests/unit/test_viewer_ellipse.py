"""fleet.viewer's pure part, without the optional viewer (foxglove-sdk is imported only when a
view starts): the covariance ellipses it draws are the 95 % contours."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from testkit import ROOT

from fleet.viewer import ellipse_points

CHI2_2_95 = 5.991464547107979


@pytest.mark.parametrize("cov", [[[0.04, 0.01], [0.01, 0.02]], [[1e-4, 0.0], [0.0, 9e-4]], [[0.5, -0.49], [-0.49, 0.5]]])
def test_ellipse_points_lie_on_the_95_percent_contour(cov):
    cov = np.array(cov)
    pts = np.array(ellipse_points([1.0, 2.0], cov))
    assert len(pts) >= 16
    d = pts - [1.0, 2.0]
    m = np.einsum("ni,ij,nj->n", d, np.linalg.inv(cov), d)
    np.testing.assert_allclose(m, CHI2_2_95, rtol=1e-9)
    # the whole contour: its points reach both semi-axes (sqrt(chi2 * eigenvalue))
    lo, hi = np.linalg.eigvalsh(cov)
    r2 = np.einsum("ni,ni->n", d, d)
    np.testing.assert_allclose([r2.min(), r2.max()], [CHI2_2_95 * lo, CHI2_2_95 * hi], rtol=1e-9)


def test_the_pure_part_needs_no_foxglove():
    """A fresh interpreter where foxglove cannot be imported still has the ellipses."""
    code = ("import sys; sys.modules['foxglove'] = None\n"
            "from fleet.viewer import ellipse_points\n"
            "assert len(ellipse_points([0.0, 0.0], [[0.01, 0.0], [0.0, 0.01]])) == 24\n")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert p.returncode == 0, p.stderr
