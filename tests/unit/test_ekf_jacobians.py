"""robot_agent.ekf ``jacobians``: first-estimates (fej) and observability-constrained (oc) EKF.

The property both are built for (Huang, Mourikis & Roumeliotis 2008, 2010): the directions a
range-bearing SLAM problem cannot observe (a translation and a rotation of the robot and the
whole map together) stay unobservable in the linearised filter. With N_k the 3 directions at
step k, propagation must carry them on, Phi_k N_k = N_{k+1}, and every measurement must be
blind to them, H_k N_k = 0. The standard EKF breaks the first (its Phi uses the updated
estimate) and so gains spurious heading information; these tests check the two rules and
that the Jacobians are where the variants say."""

import numpy as np
import pytest

from robot_agent import models
from robot_agent.ekf import EKF, JACOBIANS

J2 = np.array([[0.0, -1.0], [1.0, 0.0]])
Q = np.diag([0.05**2, 0.02**2])


def _nullspace(p_robot, landmarks):
    """(3 + 2L) x 3: translation x, y and rotation about the origin of robot and landmarks."""
    n = 3 + 2 * len(landmarks)
    N = np.zeros((n, 3))
    N[0:2, 0:2] = np.eye(2)
    N[0:2, 2] = J2 @ p_robot
    N[2, 2] = 1.0
    for k, m in enumerate(landmarks):
        a = 3 + 2 * k
        N[a:a + 2, 0:2] = np.eye(2)
        N[a:a + 2, 2] = J2 @ m
    return N


def _drive(f, steps, rng):
    """Steps of motion and measurements of two landmarks, with noisy (inconsistent) data."""
    for k in range(steps):
        f.motion_update((0.3, 0.2), 0.5)
        z = [(1, 2.0 + 0.05 * rng.standard_normal(), 0.3 + 0.02 * rng.standard_normal()),
             (2, 2.5 + 0.05 * rng.standard_normal(), -0.4 + 0.02 * rng.standard_normal())]
        f.measurement_update(z)


def test_unknown_variant_is_refused():
    assert JACOBIANS == ("standard", "fej", "oc")
    with pytest.raises(ValueError, match="jacobians"):
        EKF(jacobians="best")


@pytest.mark.parametrize("kind", ["fej", "oc"])
def test_propagation_carries_the_unobservable_directions(kind):
    """Phi N_k = N_{k+1} with the robot rows at the predicted positions (landmarks static)."""
    rng = np.random.default_rng(3)
    f = EKF(pose0=(0.5, -0.2, 0.3), Q=Q, R=np.eye(3) * 1e-4, jacobians=kind)
    _drive(f, 5, rng)
    pred_k = f._pred.copy()
    mu = f.mu.copy()
    delta, _, _ = models.motion(mu[:3], (0.3, 0.2), 0.5)
    d = mu[:2] + delta[:2] - pred_k[:2]
    Phi = np.array([[1.0, 0.0, -d[1]], [0.0, 1.0, d[0]], [0.0, 0.0, 1.0]])
    n_k = np.r_[J2 @ pred_k[:2], 1.0]
    cross = f.Sigma[:3, 3:].copy()
    f.motion_update((0.3, 0.2), 0.5)
    assert np.allclose(Phi @ n_k, np.r_[J2 @ f._pred[:2], 1.0], atol=1e-12)
    # the filter propagated its covariance with exactly that Phi (the robot-map cross block is
    # Phi times the old one: R does not touch it), not with the standard G at the updated mean
    assert np.allclose(f.Sigma[:3, 3:], Phi @ cross, atol=1e-14)
    _d, G_std, _V = models.motion(mu[:3], (0.3, 0.2), 0.5)
    assert not np.allclose(f.Sigma[:3, 3:], G_std @ cross, atol=1e-6)


@pytest.mark.parametrize("kind", ["standard", "fej", "oc"])
def test_measurement_jacobians(kind):
    rng = np.random.default_rng(7)
    f = EKF(pose0=(0.5, -0.2, 0.3), Q=Q, R=np.eye(3) * 1e-4, jacobians=kind)
    _drive(f, 6, rng)
    f.motion_update((0.3, 0.2), 0.5)
    mu = f.mu
    a = f._index[1]
    _z, Hx, Hm = models.observe(mu[:3], mu[a:a + 2])
    H = f._jacobian(1, Hx, Hm)
    first = f._first[1]
    assert not np.allclose(first, mu[a:a + 2], atol=1e-3)      # the estimate moved since
    N = _nullspace(f._pred[:2], [first])
    if kind == "standard":
        assert np.allclose(H, np.hstack([Hx, Hm]))
        # blind to the directions at the latest estimates, not at the first ones
        assert np.allclose(np.hstack([Hx, Hm]) @ _nullspace(mu[:2], [mu[a:a + 2]]), 0.0, atol=1e-12)
        assert not np.allclose(H @ N, 0.0, atol=1e-6)
    else:
        assert np.allclose(H @ N, 0.0, atol=1e-12)
    if kind == "fej":
        _z, Hx1, Hm1 = models.observe(f._pred, first)
        assert np.allclose(H, np.hstack([Hx1, Hm1]))
    if kind == "oc":
        # the nearest constrained Jacobian: the projection changes the standard one only a little
        assert np.linalg.norm(H - np.hstack([Hx, Hm])) < 0.2 * np.linalg.norm(np.hstack([Hx, Hm]))


def test_first_estimates_filters_gain_less_heading_information():
    """With a large heading error and noisy data, the standard EKF's heading variance falls below
    that of the first-estimates filters (the spurious information they are built to avoid)."""
    out = {}
    for kind in JACOBIANS:
        rng = np.random.default_rng(11)
        f = EKF(pose0=(0.0, 0.0, 0.0), Q=Q, R=np.diag([1e-4, 1e-4, 4e-3]), jacobians=kind)
        _drive(f, 40, rng)
        out[kind] = float(f.Sigma[2, 2])
    assert out["standard"] < out["fej"] and out["standard"] < out["oc"], out
