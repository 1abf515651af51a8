"""robot_agent.gating: the Mahalanobis gate accepts normal measurements, rejects gross outliers."""

import math

import numpy as np
import pytest

from robot_agent import gating, models

Q = np.diag([0.13 ** 2, 0.011 ** 2])
POSE = np.array([1.0, -0.5, 0.3])
P = np.diag([0.01 ** 2, 0.01 ** 2, 0.005 ** 2])
M = np.array([4.0, 1.5])
C = np.diag([0.03 ** 2, 0.02 ** 2])


def test_hand_computed_d2_with_exact_landmark_and_pose():
    z_hat, _, _ = models.observe(POSE, M)
    tiny = np.eye(3) * 1e-12
    ok, d2 = gating.mahalanobis_gate(POSE, tiny, M, np.eye(2) * 1e-12, (z_hat[0] + 0.13, z_hat[1]), Q)
    assert ok and d2 == pytest.approx(1.0, rel=1e-6)  # one sigma in range only
    ok, d2 = gating.mahalanobis_gate(POSE, tiny, M, np.eye(2) * 1e-12, (z_hat[0], z_hat[1] + 2 * 0.011), Q)
    assert ok and d2 == pytest.approx(4.0, rel=1e-6)


def test_accepts_normal_measurements_at_the_chi2_rate():
    rng = np.random.default_rng(3)
    z_hat, H_x, H_m = models.observe(POSE, M)
    S = H_x @ P @ H_x.T + H_m @ C @ H_m.T + Q
    Z = rng.multivariate_normal(z_hat, S, size=4000)
    acc = [gating.mahalanobis_gate(POSE, P, M, C, z, Q)[0] for z in Z]
    assert np.mean(acc) > 0.995  # 99.9 % expected


@pytest.mark.parametrize("dz", [(2.0, 0.0), (-1.0, 0.0), (0.0, 0.3), (0.5, -0.1)])
def test_rejects_gross_outliers(dz):
    z_hat, _, _ = models.observe(POSE, M)
    ok, d2 = gating.mahalanobis_gate(POSE, P, M, C, (z_hat[0] + dz[0], z_hat[1] + dz[1]), Q)
    assert not ok and d2 > gating.CHI2_2_999


def test_bearing_wraps():
    pose = np.array([0.0, 0.0, 0.0])
    m = np.array([-3.0, 1e-3])  # bearing ~ +pi
    ok, d2 = gating.mahalanobis_gate(pose, P, m, C, (3.0, -math.pi + 1e-3), Q)
    assert ok and d2 < 1.0


def test_cross_covariance_enters_S():
    z_hat, H_x, H_m = models.observe(POSE, M)
    X = np.array([[1e-4, 0.0], [0.0, 1e-4], [0.0, 0.0]])
    nu, S = gating.innovation(POSE, P, M, C, z_hat, Q, cross_cov=X)
    S0 = H_x @ P @ H_x.T + H_m @ C @ H_m.T + Q
    assert np.allclose(S, S0 + H_x @ X @ H_m.T + H_m @ X.T @ H_x.T)
    assert np.allclose(nu, 0.0)


def test_degenerate_inputs():
    ok, d2 = gating.mahalanobis_gate(POSE, P, POSE[:2], C, (1.0, 0.0), Q)  # landmark at the robot
    assert not ok and math.isinf(d2)
    ok, d2 = gating.mahalanobis_gate(POSE, P * np.nan, M, C, (1.0, 0.0), Q)
    assert not ok and math.isinf(d2)
    with pytest.raises(ValueError):
        gating.mahalanobis_gate(POSE, P, M, C, (1.0, 0.0), Q, threshold=0.0)


def test_the_closed_form_gate_equals_the_matrix_one():
    rng = np.random.default_rng(7)
    Q = np.diag([0.13**2, 0.012**2])
    for _ in range(2000):
        pose = np.array([*rng.uniform(-5, 5, 2), rng.uniform(-4, 4)])
        A = rng.normal(size=(3, 3)) * rng.uniform(0.001, 0.5)
        B = rng.normal(size=(2, 2)) * rng.uniform(0.001, 0.5)
        P, M = A @ A.T + 1e-9 * np.eye(3), B @ B.T + 1e-9 * np.eye(2)
        m = pose[:2] + rng.uniform(0.3, 5.0) * np.array([math.cos(a := rng.uniform(-4, 4)), math.sin(a)])
        z = np.array([rng.uniform(0.1, 6.0), rng.uniform(-4, 4)])
        ok, d2 = gating.mahalanobis_gate(pose, P, m, M, z, Q, 9.21)
        ok2, d2b = gating.mahalanobis_gate_scalar(pose, P, m, M, z, Q, 9.21)
        assert d2b == pytest.approx(d2, rel=1e-8, abs=1e-10)
        assert ok2 == ok or abs(d2 - 9.21) < 1e-6
    # degenerate: the landmark at the robot, non-finite numbers, a bad threshold
    P, M = np.eye(3) * 0.01, np.eye(2) * 0.01
    assert gating.mahalanobis_gate_scalar([1.0, 1.0, 0.0], P, [1.0, 1.0], M, [1.0, 0.0], Q) == (False, math.inf)
    assert gating.mahalanobis_gate_scalar([np.nan, 0.0, 0.0], P, [1.0, 1.0], M, [1.0, 0.0], Q) == (False, math.inf)
    assert gating.mahalanobis_gate_scalar([0.0, 0.0, 0.0], P, [1.0, 1.0], M, [np.inf, 0.0], Q) == (False, math.inf)
    with pytest.raises(ValueError):
        gating.mahalanobis_gate_scalar([0.0, 0.0, 0.0], P, [1.0, 1.0], M, [1.0, 0.0], Q, threshold=0.0)


def test_the_closed_form_gate_with_correlated_noise_and_a_singular_innovation():
    pose, m, z = np.array([0.2, -0.1, 0.4]), np.array([2.0, 1.0]), np.array([2.2, 0.05])
    P = np.array([[0.02, 0.004, 0.001], [0.004, 0.03, -0.002], [0.001, -0.002, 0.01]])
    M = np.array([[0.05, -0.01], [-0.01, 0.04]])
    Q = np.array([[0.01, 0.0004], [0.0004, 0.0002]])          # range and bearing noise correlated
    ok, d2 = gating.mahalanobis_gate(pose, P, m, M, z, Q)
    assert gating.mahalanobis_gate_scalar(pose, P, m, M, z, Q)[1] == pytest.approx(d2, rel=1e-12)
    # every covariance zero: S is singular, nothing is accepted
    Z3, Z2 = np.zeros((3, 3)), np.zeros((2, 2))
    assert gating.mahalanobis_gate(pose, Z3, m, Z2, z, Z2) == (False, math.inf)
    assert gating.mahalanobis_gate_scalar(pose, Z3, m, Z2, z, Z2) == (False, math.inf)
    # plain lists work as well as arrays; the threshold itself is accepted
    d2l = gating.mahalanobis_gate_scalar(list(pose), P.tolist(), list(m), M.tolist(), list(z), Q.tolist())[1]
    assert d2l == pytest.approx(d2, rel=1e-12)
    assert gating.mahalanobis_gate_scalar(pose, P, m, M, z, Q, threshold=d2l)[0]
    assert gating.mahalanobis_gate(pose, P, m, M, z, Q, threshold=d2)[0]
