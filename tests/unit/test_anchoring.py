"""robot_agent.anchoring and its use by the merge (merger.consensus.anchored_prior).

The tracker bounds how well a start pose pins a map's heading, with no linearisation: motion
adds the step's heading variance, a new landmark is anchored at the robot's variance, a
measurement of a mapped landmark re-anchors the robot. The merge widens a world map's prior by
what the bound exceeds the filter's claim, as a rotation about the start position."""

import math

import numpy as np
import pytest

from fleetlib.errors import MergeError
from fleetlib.se2 import rot
from merger import consensus, packed
from merger import posterior as P
from robot_agent.anchoring import HeadingAnchor


def test_motion_anchoring_and_reanchoring():
    a = HeadingAnchor(0.0)
    a.measured([], [7, 8])                       # at the start: anchored exactly
    for _ in range(10):
        a.motion(0.01)                           # 10 steps of 0.01 rad^2
    assert a.var == pytest.approx(0.1)
    a.measured([], [9])                          # a landmark met after the drift
    assert a.landmark == {7: 0.0, 8: 0.0, 9: pytest.approx(0.1)}
    a.motion(0.05)
    a.measured([9], [])                          # re-anchored on 9: no better than 9's anchor
    assert a.var == pytest.approx(0.1)
    a.measured([8], [10])                        # back at the start's landmarks: pinned again
    assert a.var == 0.0 and a.landmark[10] == 0.0
    a.measured([8], [10])
    assert a.landmark[10] == 0.0                 # an anchor is set once
    assert a.map_var([9]) == pytest.approx(0.1) and a.map_var([99]) is None
    assert a.map_var([7, 8, 9, 10]) < 1e-11          # landmarks anchored at the start pin the map
    c = HeadingAnchor(0.0)
    c.landmark = {1: 0.01, 2: 0.04}
    assert c.map_var([1, 2]) == pytest.approx(2 / (1 / 0.01 + 1 / 0.04))   # the harmonic mean: 0.016
    a.motion(float("nan"))
    a.motion(-1.0)
    assert a.var == 0.0                          # no negative or non-finite noise
    b = HeadingAnchor.from_state(a.state())
    assert b.var == a.var and b.landmark == a.landmark
    with pytest.raises(ValueError):
        HeadingAnchor(-1.0)


def test_anchored_prior_is_a_rotation_about_the_start_position():
    P0 = np.diag([0.01**2, 0.02**2, 0.01**2])
    c = np.array([2.0, -1.5])
    v = 0.2**2
    Pw = consensus.anchored_prior(P0, (c[0], c[1], v))
    assert Pw[2, 2] == pytest.approx(v)
    # the added part is the covariance of a small rotation about c: T = (c - R(a) c, a)
    a = 1e-6
    T = np.r_[c - rot(a) @ c, a] / a
    extra = Pw - P0
    assert np.allclose(extra, (v - P0[2, 2]) * np.outer(T, T), rtol=1e-5, atol=1e-12)
    assert np.allclose(np.linalg.eigvalsh(extra)[:2], 0.0, atol=1e-12)      # rank one
    assert consensus.anchored_prior(P0, (c[0], c[1], 1e-6)) is P0            # no wider than claimed: as is


def _post(frame="world", anchor=(1.0, 2.0, 0.01)):
    rng = np.random.default_rng(0)
    n = 3 + 2 * 3
    A = rng.standard_normal((n, n))
    Omega = A @ A.T + n * np.eye(n)
    mu = rng.standard_normal(n)
    return P.make("robot1", frame, [4, 5, 6], Omega, Omega @ mu, anchor=anchor)


def test_anchor_travels_in_both_wire_forms_and_is_validated():
    post = _post()
    assert P.from_msg(P.to_msg(post)).anchor == pytest.approx((1.0, 2.0, 0.01))
    assert packed.roundtrip(post).anchor == pytest.approx((1.0, 2.0, 0.01))
    assert P.from_msg(P.to_msg(_post(anchor=None))).anchor is None
    for bad in ((1.0, 2.0, -0.1), (1.0, math.nan, 0.1), (1.0, 2.0)):
        with pytest.raises(MergeError, match="anchor"):
            _post(anchor=bad)
    with pytest.raises(MergeError, match="world-frame"):
        _post(frame="robot1/start")


def test_prepare_widens_only_world_maps_with_an_anchor():
    wide = consensus.prepare(_post(anchor=(1.0, 2.0, 0.5)))
    plain = consensus.prepare(_post(anchor=None))
    assert wide.map_input.prior_cov[2, 2] == pytest.approx(0.5)
    assert plain.map_input.prior_cov[2, 2] < 0.5
    assert np.allclose(wide.map_input.frame_cov, plain.map_input.frame_cov)   # the map's own frame: unchanged
