"""Map scales in the merge (issue 11): each map's scale about its start, estimated jointly with
the offsets (merger.joint.fit_scales), the posterior rescaled exactly (merger.consensus.scaled),
and the maps fused at their common scale with the scales' uncertainty propagated.

Synthetic posteriors as in test_merge_consensus: a landmark field seen by several maps, each in
its own frame, some of them scaled about their start (the origin of their frame) by a known
factor, as a filter whose odometry misreports distance would map it.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.sparse as sp

from fleetlib.se2 import rot
from merger import consensus as CS
from merger import joint as JT
from merger import posterior as P
from test_merge_consensus import field_of, synth


def _scaled_truth(truth: dict, k: float, c=(0.0, 0.0)) -> dict:
    c = np.asarray(c, float)
    return {j: c + k * (np.asarray(p, float) - c) for j, p in truth.items()}


def test_scaled_posterior_is_the_exact_linear_map_of_the_state():
    rng = np.random.default_rng(3)
    truth = field_of(rng, n=10)
    post = synth(rng, "r0", truth, sorted(truth), frame="world")
    post = P.make("r0", "world", post.ids, post.Omega, post.xi, mu=post.mu, anchor=(1.5, -2.0, 0.01))
    k, c = 1.037, CS.scale_centre(post)
    assert np.allclose(c, [1.5, -2.0])
    s = CS.scaled(post, k, c)
    n = post.n
    D = np.ones(n)
    D[np.r_[0, 1, np.arange(3, n)]] = k
    b = np.zeros(n)
    b[0:2] = (1 - k) * c
    b[3::2], b[4::2] = (1 - k) * c[0], (1 - k) * c[1]
    mu = np.linalg.solve(post.Omega.toarray(), post.xi)
    mu_s = np.linalg.solve(s.Omega.toarray(), s.xi)
    assert np.allclose(mu_s, D * mu + b, atol=1e-10)
    S, S_s = np.linalg.inv(post.Omega.toarray()), np.linalg.inv(s.Omega.toarray())
    assert np.allclose(S_s, np.outer(D, D) * S, rtol=1e-9, atol=1e-14)
    assert np.allclose(s.mu, D * post.mu + b)
    assert s.anchor == post.anchor and s.version == post.version and s.frame == "world"
    # a map in its own start frame scales about the origin (its start)
    own = synth(rng, "r1", truth, sorted(truth))
    assert np.allclose(CS.scale_centre(own), 0.0)


@pytest.mark.parametrize("scales", [(1.0, 1.03, 0.97, 1.0), (1.02, 1.02, 1.02, 1.02), (0.95, 1.0, 1.05, 1.01)])
def test_fit_scales_recovers_the_relative_scales(scales):
    """Noise-free maps of one field, each scaled about its own start and in its own frame: every
    scale fitted restores the common scale exactly (k_i * s_i equal for every map), and with
    equal priors and data the common scale is their geometric mean."""
    rng = np.random.default_rng(11)
    truth = field_of(rng, n=16)
    maps, centres = [], []
    for i, s in enumerate(scales):
        c = rng.uniform(-3, 3, 2)
        a = rng.uniform(-0.5, 0.5)
        pts = _scaled_truth(truth, s, c)
        # the map's frame: rotated by a, shifted so that its start c sits at its origin
        R = rot(a)
        local = {j: R.T @ (p - c) for j, p in pts.items()}
        ids = sorted(local)
        means = np.array([local[j] for j in ids])
        covs = np.tile(np.eye(2) * 0.05 ** 2, (len(ids), 1, 1))
        maps.append(JT.MapInput(f"r{i}", ids, means, covs))
        centres.append(np.zeros(2))
    # a weak prior only fixes the common scale (at the geometric mean: equal priors); the
    # relative scales are the data's, exactly
    sf = JT.fit_scales(maps, np.array(centres), sigma=100.0)
    restored = np.exp(sf.log_scale) * np.asarray(scales)
    assert np.allclose(restored, restored[0], rtol=1e-8), restored
    assert restored[0] == pytest.approx(math.exp(np.mean(np.log(scales))), rel=1e-8)
    assert np.allclose(sf.shape_scale, 1.0)
    # the default prior (scales near 1) pulls a little: within 0.3 % here
    sf = JT.fit_scales(maps, np.array(centres), sigma=0.02)
    restored = np.exp(sf.log_scale) * np.asarray(scales)
    assert np.allclose(restored, restored[0], rtol=3e-3), restored
    assert np.all(sf.log_scale_sd > 0) and np.all(sf.log_scale_sd <= 0.02 + 1e-12)
    assert sf.log_scale_cov.shape == (4, 4)


def _stretched_fleet(rng, stretch: dict, noise=True):
    """Four world-frame maps over overlapping strips of one field; map i scaled about its start
    by stretch[i] (its start pose is known: the anchor)."""
    truth = field_of(rng, n=24)
    strips = [(-6.5, 1.0), (-3.0, 3.5), (-1.0, 6.5), (-6.5, 6.5)]
    posts = {}
    for i, (lo, hi) in enumerate(strips):
        name = f"r{i}"
        start = np.array([0.5 * (lo + hi), rng.uniform(-2, 2)])
        ids = sorted(j for j, p in truth.items() if lo <= p[0] <= hi)
        pts = _scaled_truth({j: truth[j] for j in ids}, stretch.get(name, 1.0), start)
        p = synth(rng, name, pts, ids, frame="world", noise=noise, frame_sigma=(0.01, 0.01, 0.003))
        posts[name] = P.make(name, "world", p.ids, p.Omega, p.xi, mu=p.mu, anchor=(start[0], start[1], 1e-4))
    return truth, posts


def _rmse(fm, truth) -> float:
    e = [np.asarray(fm.landmarks[j][0]) - truth[j] for j in fm.landmarks]
    return float(np.sqrt(np.mean(np.sum(np.square(e), axis=1))))


def _errors(fm, truth) -> tuple[float, float]:
    """(RMSE with no fit, RMSE after the best similarity fit) of a fused map against the truth."""
    from fleet.window_study import similarity_fit

    ids = sorted(fm.landmarks)
    P_ = np.array([fm.landmarks[j][0] for j in ids])
    Q = np.array([truth[j] for j in ids])
    return _rmse(fm, truth), similarity_fit(P_, Q)[1]


def test_a_stretched_map_is_fused_at_the_common_scale_and_keeps_its_weight():
    """One map of four stretched by 3 % about its start. The rigid merge takes it for
    overconfident (shape factor 3-4: its information divided by that); the scaled merge finds its
    scale relative to the others, keeps its weight (shape factor ~1) and the fused map's shape is
    better. The common scale is the prior-weighted mean of the maps' scales, so with three metric
    maps and one stretched the fused map is ~0.75 % large: its raw error is a few per cent above
    the rigid merge's here (docs/merging.md, "Map scales": on Dataset 1 it is the other way)."""
    for seed in range(3):
        rng = np.random.default_rng(seed)
        truth, posts = _stretched_fleet(rng, {"r2": 1.03})
        preps = {n: CS.prepare(p) for n, p in posts.items()}
        rigid = CS.solve(preps, scale_sigma=None)[0]
        scaled = CS.solve(preps, scale_sigma=0.02)[0]
        assert rigid.scales == {} and set(scaled.scales) == set(posts)
        k = scaled.scales
        metric = np.mean([k[n] for n in ("r0", "r1", "r3")])
        for n in ("r0", "r1", "r3"):
            assert k[n] == pytest.approx(metric, rel=0.01)       # the maps' noise: 5 cm over 7 m
        assert k["r2"] * 1.03 == pytest.approx(metric, rel=0.012)   # a 3 % stretch, found to 1 %
        assert abs(metric - 1.0) < 0.012
        assert rigid.shape_scale["r2"] > 3 * scaled.shape_scale["r2"]
        assert scaled.shape_scale["r2"] < 1.5
        raw_r, shape_r = _errors(CS.view(rigid, "r0", preps["r0"]), truth)
        raw_s, shape_s = _errors(CS.view(scaled, "r0", preps["r0"]), truth)
        assert shape_s < 0.97 * shape_r
        assert raw_s < 1.2 * raw_r and raw_s < 0.06


def test_scale_uncertainty_is_propagated_into_the_fused_covariance():
    """Sigma = Omega^-1 + K blockdiag(Sigma_theta, Sigma_lambda) K^T: the scaled merge's
    landmark covariances are the rigid formula's plus a positive semi-definite term that grows
    with the landmark's distance from the starts."""
    rng = np.random.default_rng(9)
    _truth, posts = _stretched_fleet(rng, {"r1": 1.03}, noise=False)
    preps = {n: CS.prepare(p) for n, p in posts.items()}
    g = CS.solve(preps, scale_sigma=0.02)[0]
    M = len(g.included)
    assert g.K.shape[1] == 4 * M and g.Sigma_theta.shape == (4 * M, 4 * M)
    ids = sorted(int(k[1]) for k in g.slices if k[0] == "landmark")
    full = CS.joint_landmark_cov(g, ids)
    Kr = g.K[:, :3 * M]
    no_scale = {}
    for j in ids:
        s = g.slices[("landmark", j)]
        no_scale[j] = g.base_cov[("landmark", j)] + Kr[s] @ g.Sigma_theta[:3 * M, :3 * M] @ Kr[s].T
    for i, j in enumerate(ids):
        extra = full[2 * i:2 * i + 2, 2 * i:2 * i + 2] - no_scale[j]
        assert np.min(np.linalg.eigvalsh(0.5 * (extra + extra.T))) > -1e-12
    fm = CS.view(g, "r0", preps["r0"])
    assert all(np.all(np.isfinite(c)) for _m, c in fm.landmarks.values())
    # the merged message says at which scale each map was fused, and a light view says the same
    from merger import fusion as F

    msg = F.to_merged_msg(fm)
    assert msg.scales == pytest.approx(g.scales) and set(msg.scales) == set(posts)
    assert F.to_merged_msg(CS.view(g, "r0", preps["r0"], light=True)).scales == msg.scales


def test_the_agents_merger_takes_the_fleet_files_scale_sd():
    rng = np.random.default_rng(2)
    _truth, posts = _stretched_fleet(rng, {"r2": 1.05})
    own, peers = posts["r0"], [p for n, p in posts.items() if n != "r0"]
    m0 = CS.Merger("r0", scale_sd=0.0)
    m0.merge(own, peers)
    assert m0.groups[0].scales == {}
    m1 = CS.Merger("r0")
    m1.merge(own, peers)
    assert m1.scale_sd == JT.SCALE_PRIOR_SD and set(m1.groups[0].scales) == set(posts)


def test_prepare_scaled_equals_preparing_the_rescaled_posterior():
    """The rescaled map's mean, marginals and frame prior computed on the original factorisation
    are those of preparing the rescaled posterior from scratch."""
    rng = np.random.default_rng(21)
    _truth, posts = _stretched_fleet(rng, {"r1": 1.04})
    own = synth(rng, "r9", _truth, sorted(_truth))                     # a map in its own start frame
    for post in list(posts.values()) + [own]:
        p = CS.prepare(post)
        for k in (0.97, 1.0, 1.035):
            a = CS.prepare_scaled(p, k)
            b = CS.prepare(CS.scaled(post, k, CS.scale_centre(post)))
            assert np.allclose(a.mu, b.mu, rtol=1e-10, atol=1e-10)
            assert np.allclose(a.pose_cov, b.pose_cov, rtol=1e-8, atol=1e-14)
            assert np.allclose(a.map_input.covs, b.map_input.covs, rtol=1e-8, atol=1e-14)
            assert np.allclose(a.map_input.means, b.map_input.means, rtol=1e-10, atol=1e-10)
            for x, y in ((a.map_input.prior_cov, b.map_input.prior_cov), (a.map_input.frame_cov, b.map_input.frame_cov)):
                assert (x is None) == (y is None)
                if x is not None:
                    assert np.allclose(x, y, rtol=1e-7, atol=1e-14)
            assert np.allclose(a.post.Omega.toarray(), b.post.Omega.toarray()) and a.post.robot == post.robot
