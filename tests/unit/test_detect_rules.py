"""Each rejection rule of the detector by name, on rendered frames with the rule's threshold
moved so that exactly that rule decides; and the detector's small numeric helpers against
the library functions they replace (median, percentile, the 2x2/3x3 solves)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_detect import ALL_TARGETS, COLORS, ORANGE, _run, ru

from robot_agent import detect
from robot_agent.detect import DetectError, DetectorConfig, Target


def _reasons(res):
    return [(j.key, j.reason) for j in res.rejections]


@pytest.fixture()
def ball():
    sc = ru.Scene()
    sc.add_ball((2.0, 0.1), COLORS[2])
    return sc


def test_a_ball_is_detected_with_the_defaults(ball):
    res = _run(ball)
    assert _reasons(res) == [] and [d.id for d in res.detections] == [2]


def test_out_of_range_the_fitted_surface_nearer_than_depth_min(ball):
    # the near surface is at 1.9 m: with depth_min 1.92 only the silhouette's rim has depth, the
    # fit still finds the centre at 2.0 m, and its surface lies outside the configured range
    res = _run(ball, cfg=DetectorConfig(depth_min_m=1.92, min_valid_fraction=0.0))
    assert _reasons(res) == [("id:2", "out_of_range")] and res.detections == []


def test_too_large_balls_and_bands(ball):
    assert _reasons(_run(ball, cfg=DetectorConfig(max_size_ratio=0.5))) == [("id:2", "too_large")]
    sc = ru.Scene()
    sc.add_robot((2.0, 0.0), ORANGE)
    assert [d.robot for d in _run(sc).detections] == ["tb2"]
    assert _reasons(_run(sc, cfg=DetectorConfig(max_size_ratio=0.5))) == [("robot:tb2", "too_large")]


def test_no_depth_when_most_of_the_blob_has_no_valid_depth(ball):
    rgb, depth, K = ball.render((0.0, 0.0, 0.0), rng=np.random.default_rng(1))
    on_ball = np.argwhere((depth > 1.85) & (depth < 2.1))
    rng = np.random.default_rng(0)
    for frac, want in ((0.3, []), (0.6, [("id:2", "no_depth")])):
        d = depth.copy()
        holes = on_ball[rng.random(len(on_ball)) < frac]
        d[holes[:, 0], holes[:, 1]] = 0.0                       # invalid returns on the ball
        res = detect.detect_all(rgb, d, K.fx, K.fy, K.cx, K.cy, ALL_TARGETS)
        assert _reasons(res) == want


def test_duplicate_targets_are_named():
    t = Target.landmark(1, (1.0, 0.0, 0.0))
    with pytest.raises(DetectError, match=r"duplicate targets: \['id:1', 'id:1'\]"):
        detect.check_targets([t, t, Target.landmark(2, (0.0, 1.0, 0.0))])


def test_a_pale_target_s_tolerance_is_half_its_distance_to_grey():
    pale = Target.landmark(1, (1.0, 0.6, 0.6))                    # saturation 0.4, hue 0
    vivid = Target.landmark(2, (0.0, 0.0, 1.0))
    pts = detect._target_table((pale, vivid), DetectorConfig())[0]
    tols = detect._chroma_tolerances(pts, DetectorConfig())           # (uncached)
    assert tols[0] == pytest.approx(0.5 * math.hypot(*pts[0]), rel=1e-6) == pytest.approx(0.2, rel=1e-3)
    assert tols[1] == DetectorConfig().chroma_tol


def test_occlusion_ring_nearer_farther_and_unknown():
    blob = np.zeros((12, 12), bool)
    blob[4:8, 4:8] = True
    z_blob = np.full(16, 2.0)
    cfg = DetectorConfig()
    for ring_z, want in ((2.03, (False, False)), (1.96, (False, False)), (1.94, (True, False)), (0.0, (False, True))):
        z = np.full((12, 12), 4.0)
        z[blob] = 2.0
        z[3, 5] = ring_z                                           # one pixel just above the blob
        assert detect._occlusion(blob, z, z_blob, cfg) == want, ring_z


def test_free_edges_exclude_occluders_one_pixel_beyond_a_gap():
    h = w = 16
    blob = np.zeros((h, w), bool)
    blob[6:10, 6:10] = True
    z = np.full((h, w), 4.0)                                       # background farther
    z[blob] = 2.0
    fx = fy = 100.0
    cx = cy = 8.0
    cfg = DetectorConfig()
    free = detect._free_edge_rays(blob, z, z[blob], fx, fy, cx, cy, cfg)
    assert len(free) == 16                                         # 4 sides x 4 pixels
    z2 = z.copy()
    z2[6:10, 4] = 1.0                                              # an occluder left of a 1-px gap
    left = detect._free_edge_rays(blob, z2, z[blob], fx, fy, cx, cy, cfg)
    assert len(left) == 12
    assert np.all(left[:, 1] <= detect.backproject(np.array([6.5]), np.array([8.0]), np.ones(1), fx, fy, cx, cy)[0, 1])
    z3 = z.copy()
    z3[6:10, 4] = 0.0                                              # no depth beyond the gap
    assert len(detect._free_edge_rays(blob, z3, z[blob], fx, fy, cx, cy, cfg)) == 16
    assert len(detect._free_edge_rays(blob, z3, z[blob], fx, fy, cx, cy, cfg, invalid_occludes=True)) == 12
    edge = np.zeros((h, w), bool)
    edge[6:10, 11:14] = True                                       # a blob near the right border ...
    ze = np.full((h, w), 4.0)
    ze[edge] = 2.0
    assert len(detect._free_edge_rays(edge, ze, ze[edge], fx, fy, cx, cy, cfg)) == 14
    ze[6:10, 15] = 1.0                                             # ... an occluder in the last column
    assert len(detect._free_edge_rays(edge, ze, ze[edge], fx, fy, cx, cy, cfg)) == 10


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5, 10, 11, 100, 101])
def test_median_and_percentile_are_numpy_s_to_the_bit(n):
    rng = np.random.default_rng(n)
    for _ in range(30):
        a = rng.normal(size=n) * rng.uniform(0.01, 10.0)
        assert detect.median(a) == float(np.median(a))
        for q in (0.0, 10.0, 37.5, 50.0, 90.0, 95.0, 99.0, 100.0):
            assert detect.percentile(a, q) == float(np.percentile(a, q)), (n, q)
    assert math.isnan(detect.median(np.zeros(0))) and math.isnan(detect.percentile(np.zeros(0), 10.0))


def test_small_solves_match_lapack_and_refuse_singular_systems():
    rng = np.random.default_rng(7)
    for n in (2, 3):
        for _ in range(50):
            M = rng.normal(size=(n, n))
            A = M @ M.T + 0.01 * np.eye(n)
            b = rng.normal(size=n)
            np.testing.assert_allclose(detect._solve_small(A, b), np.linalg.solve(A, b), rtol=1e-9, atol=1e-12)
        with pytest.raises(np.linalg.LinAlgError):
            detect._solve_small(np.ones((n, n)), np.ones(n))
    A4 = np.eye(4) * 2.0
    np.testing.assert_allclose(detect._solve_small(A4, np.ones(4)), np.full(4, 0.5))


def test_silhouette_fit_covariance_is_the_inverse_normal_matrix():
    """At the solution, cov = (J^T J)^-1 with the surface rows scaled by 1/sigma_d and the edge
    rows by 1/(|c| sigma_edge): a ball 0.8 m away (|c| < 1 m)."""
    c_true = np.array([0.8, 0.1, -0.05])
    r = 0.1
    rng = np.random.default_rng(3)
    u = rng.normal(size=(40, 3))
    u = u[u @ (-c_true) > 0.3 * np.linalg.norm(u, axis=1) * np.linalg.norm(c_true)]   # the visible cap
    P = c_true + r * u / np.linalg.norm(u, axis=1)[:, None]
    a = c_true / np.linalg.norm(c_true)
    e1 = np.cross(a, [0.0, 0.0, 1.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(a, e1)
    ang = math.asin(r / np.linalg.norm(c_true))
    E = np.array([math.cos(ang) * a + math.sin(ang) * (math.cos(t) * e1 + math.sin(t) * e2)
                  for t in np.linspace(0, math.pi, 6)])
    sd = np.full(len(P), 0.003)
    se = 0.5 / 100.0
    c, res, cov = detect.fit_center_with_silhouette(P, sd, E, se, r, c_true + [0.03, -0.02, 0.01], 30)
    np.testing.assert_allclose(c, c_true, atol=1e-9)
    assert np.abs(res).max() < 1e-9
    d = P - c
    J_d = -d / np.linalg.norm(d, axis=1)[:, None] / sd[:, None]
    q = c[None, :] - (E @ c)[:, None] * E
    J_e = q / np.linalg.norm(q, axis=1)[:, None] / (np.linalg.norm(c) * se)
    J = np.vstack([J_d, J_e])
    np.testing.assert_allclose(cov, np.linalg.inv(J.T @ J), rtol=1e-4)   # (A of the last iterate)
