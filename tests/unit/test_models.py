"""Central-difference checks of every Jacobian (GTSAM's EXPECT_CORRECT_FACTOR_JACOBIANS idea)."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from testkit import num_jac

from fleetlib.se2 import wrap_angle
from robot_agent import models

finite = st.floats(-5, 5, allow_nan=False)
angle = st.floats(-math.pi, math.pi, allow_nan=False)


def g(pose, u, dt):
    delta, _, _ = models.motion(pose, u, dt)
    return np.asarray(pose) + delta


@settings(max_examples=200, deadline=None)
@given(x=finite, y=finite, th=angle, v=st.floats(-1, 1), w=st.one_of(st.floats(-2, 2), st.just(0.0), st.floats(-1e-11, 1e-11)))
def test_motion_jacobians(x, y, th, v, w):
    pose = np.array([x, y, th])
    dt = 0.5
    _, G_x, V = models.motion(pose, (v, w), dt)
    np.testing.assert_allclose(G_x, num_jac(lambda p: g(p, (v, w), dt), pose), atol=1e-6)
    # V by differences in the control; near w = 0 step across the branch on a smooth model
    Vn = num_jac(lambda uu: g(pose, uu, dt), np.array([v, w]), eps=1e-5)
    np.testing.assert_allclose(V, Vn, atol=1e-4)


def test_motion_straight_limit_is_continuous():
    pose = np.array([0.3, -0.2, 0.7])
    d0, G0, V0 = models.motion(pose, (0.8, 0.0), 0.5)
    d1, G1, V1 = models.motion(pose, (0.8, 1e-6), 0.5)
    np.testing.assert_allclose(d0, d1, atol=1e-6)
    np.testing.assert_allclose(G0, G1, atol=1e-6)
    np.testing.assert_allclose(V0, V1, atol=1e-5)


def h(pose, m):
    z, _, _ = models.observe(pose, m)
    return z


@settings(max_examples=300, deadline=None)
@given(x=finite, y=finite, th=angle, mx=finite, my=finite)
def test_measurement_jacobians(x, y, th, mx, my):
    pose, m = np.array([x, y, th]), np.array([mx, my])
    if np.hypot(mx - x, my - y) < 0.2:
        return
    z, H_x, H_m = models.observe(pose, m)

    def hw(f):
        # wrap bearing differences so that bearings near +-pi difference correctly
        def inner(v):
            return f(v)
        return inner

    z0 = z.copy()

    def rel(zz):
        out = zz - z0
        out[1] = wrap_angle(out[1])
        return out + z0

    np.testing.assert_allclose(H_x, num_jac(lambda p: rel(h(p, m)), pose), atol=1e-6)
    np.testing.assert_allclose(H_m, num_jac(lambda q: rel(h(pose, q)), m), atol=1e-6)


def test_measurement_bearing_near_pi_wrapped():
    z, _, _ = models.observe(np.array([0.0, 0.0, 0.0]), np.array([-2.0, 1e-9]))
    assert -math.pi <= z[1] < math.pi and abs(abs(z[1]) - math.pi) < 1e-6


def test_inverse_model_inverts_the_measurement():
    rng = np.random.default_rng(0)
    for _ in range(100):
        pose = rng.uniform(-3, 3, 3)
        m = rng.uniform(-5, 5, 2)
        z, _, _ = models.observe(pose, m)
        np.testing.assert_allclose(models.inverse_observe(pose, z), m, atol=1e-12)


def test_observe_coincident_raises():
    with pytest.raises(ValueError):
        models.observe(np.zeros(3), np.zeros(2))
