"""robot_agent.models beyond the Jacobians (tests/unit/test_models.py): the motion-noise formulas
(Probabilistic Robotics, Table 7.2 lines 8-9; the odometry random walk), the stable sin(b)/b
series, and the input checks (each bad input raises ValueError saying what is wrong)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from robot_agent import models

ALPHAS = (0.1, 0.02, 0.05, 0.2)


def _V(u=(0.4, -0.3), dt=0.5, th=0.7):
    return models.motion(np.array([0.0, 0.0, th]), u, dt)[2]


@pytest.mark.parametrize("u", [(0.4, -0.3), (-0.2, 0.5), (0.0, 0.0)])
def test_velocity_motion_noise_is_the_books(u):
    """R = V M V^T, M = diag(a1 v^2 + a2 w^2 + f_v^2, a3 v^2 + a4 w^2 + f_w^2) (+ 1e-10 I)."""
    V = _V(u)
    floor = (0.01, 0.02)
    v, w = u
    M = np.diag([ALPHAS[0] * v * v + ALPHAS[1] * w * w + floor[0] ** 2,
                 ALPHAS[2] * v * v + ALPHAS[3] * w * w + floor[1] ** 2])
    R = models.motion_noise(V, u, ALPHAS, floor=floor)
    np.testing.assert_allclose(R, V @ M @ V.T + 1e-10 * np.eye(3), rtol=1e-12, atol=1e-18)
    np.testing.assert_array_equal(R, R.T)
    assert np.linalg.eigvalsh(R).min() > 0.0               # positive definite even at rest


def test_velocity_motion_noise_default_floor():
    V = _V((0.0, 0.0))
    R = models.motion_noise(V, (0.0, 0.0), ALPHAS)
    np.testing.assert_allclose(R, V @ np.diag([1e-8, 1e-8]) @ V.T + 1e-10 * np.eye(3), rtol=1e-12, atol=1e-20)


@pytest.mark.parametrize("u", [(0.4, -0.3), (-0.3, 0.8)])
def test_odometry_motion_noise_is_a_random_walk_of_the_per_sample_noise(u):
    """Without a floor: M = diag((a1|v| + a2|w|)^2, (a3|v| + a4|w|)^2) / (rate * dt), so the
    variance over a step falls with the number of odometry samples averaged in it."""
    dt, rate = 0.5, 40.0
    V = _V(u, dt)
    v, w = abs(u[0]), abs(u[1])
    n = rate * dt
    M = np.diag([(ALPHAS[0] * v + ALPHAS[1] * w) ** 2 / n, (ALPHAS[2] * v + ALPHAS[3] * w) ** 2 / n])
    R = models.motion_noise(V, u, ALPHAS, floor=(0.0, 0.0), kind="odometry", dt=dt, odom_rate_hz=rate)
    np.testing.assert_allclose(R, V @ M @ V.T + 1e-10 * np.eye(3), rtol=1e-12, atol=1e-18)
    # twice the samples (a faster odometry): half the control-space variance
    R2 = models.motion_noise(V, u, ALPHAS, floor=(0.0, 0.0), kind="odometry", dt=dt, odom_rate_hz=2 * rate)
    np.testing.assert_allclose(R2 - 1e-10 * np.eye(3), 0.5 * (R - 1e-10 * np.eye(3)), rtol=1e-9, atol=1e-20)


def test_odometry_motion_noise_defaults_and_short_steps():
    """Defaults dt = 1 s, 50 Hz; a step shorter than one odometry sample (rate * dt < 1) still
    divides by rate * dt."""
    V, u = _V(), (0.4, -0.3)
    a = models.motion_noise(V, u, ALPHAS, floor=(0.0, 0.0), kind="odometry")
    b = models.motion_noise(V, u, ALPHAS, floor=(0.0, 0.0), kind="odometry", dt=1.0, odom_rate_hz=50.0)
    np.testing.assert_array_equal(a, b)
    v, w = abs(u[0]), abs(u[1])
    n = 50.0 * 0.01
    M = np.diag([(ALPHAS[0] * v + ALPHAS[1] * w) ** 2 / n, (ALPHAS[2] * v + ALPHAS[3] * w) ** 2 / n])
    R = models.motion_noise(V, u, ALPHAS, floor=(0.0, 0.0), kind="odometry", dt=0.01, odom_rate_hz=50.0)
    np.testing.assert_allclose(R, V @ M @ V.T + 1e-10 * np.eye(3), rtol=1e-12, atol=1e-18)


def test_an_odometry_floor_only_adds_variance_in_its_own_channel():
    """Whatever its exact scaling: a floor on v adds variance along the motion, one on w along
    the heading; neither removes any."""
    V, u = _V(), (0.4, -0.3)
    base = models.motion_noise(V, u, ALPHAS, floor=(0.0, 0.0), kind="odometry")
    fv = models.motion_noise(V, u, ALPHAS, floor=(0.05, 0.0), kind="odometry")
    fw = models.motion_noise(V, u, ALPHAS, floor=(0.0, 0.05), kind="odometry")
    for R in (fv, fw):
        assert np.linalg.eigvalsh(R - base).min() > -1e-15 and np.trace(R - base) > 1e-8
    assert fw[2, 2] > base[2, 2] and fv[2, 2] == pytest.approx(base[2, 2], abs=1e-15)


def test_unknown_motion_noise_kind_is_refused():
    with pytest.raises(ValueError, match="unknown motion noise kind 'wheels'"):
        models.motion_noise(_V(), (0.1, 0.0), ALPHAS, kind="wheels")


@pytest.mark.parametrize("b", [1e-6, -3e-5, 6e-5, 9.99e-5, 1.01e-4, -0.3, 1.2])
def test_sinc_and_its_derivative(b):
    """S(b) = sin(b)/b and S'(b) = (b cos b - sin b)/b^2, by the series below 1e-4 (the series
    terms beyond b^2/6 and b/3 are below double precision there: mutants of them are
    equivalent)."""
    S, dS = models._sinc(b)
    # exact references: sin(b)/b is accurate at any b; S' by its series where the closed form cancels
    assert S == pytest.approx(math.sin(b) / b, rel=1e-15, abs=0)
    ref = (-b / 3.0 + b ** 3 / 30.0 - b ** 5 / 840.0) if abs(b) < 1e-2 else (b * math.cos(b) - math.sin(b)) / (b * b)
    # the closed form just above the switch loses ~1e-8 to cancellation; the series is exact
    assert dS == pytest.approx(ref, rel=1e-12 if abs(b) < 1e-4 or abs(b) > 0.1 else 1e-6, abs=1e-18)


def test_sinc_at_zero_and_across_the_switch():
    assert models._sinc(0.0) == (1.0, 0.0)
    lo, hi = models._sinc(1e-4 * (1 - 1e-9)), models._sinc(1e-4 * (1 + 1e-9))
    assert lo[0] == pytest.approx(hi[0], rel=1e-14) and lo[1] == pytest.approx(hi[1], rel=1e-6)


# ------------------------------------------------------------------------------------ input checks

def test_check_control_accepts_and_converts():
    assert models.check_control((0.5, -1), 0) == (0.5, -1.0, 0.0)
    out = models.check_control(np.array([1, 2]), np.float32(0.25))
    assert out == (1.0, 2.0, 0.25) and all(type(x) is float for x in out)


@pytest.mark.parametrize("u,dt,needle", [
    (("a", 1.0), 0.1, "control must be two numbers"),
    (None, 0.1, "shape (2,)"),
    ((1.0, 2.0, 3.0), 0.1, "shape (2,)"),
    ((1.0,), 0.1, "shape (2,)"),
    ((float("nan"), 0.0), 0.1, "finite"),
    ((0.0, float("inf")), 0.1, "finite"),
    ((0.1, 0.0), -0.01, "time step must be finite and >= 0, got -0.01"),
    ((0.1, 0.0), float("nan"), "time step"),
    ((0.1, 0.0), float("inf"), "time step"),
])
def test_check_control_refuses(u, dt, needle):
    with pytest.raises(ValueError) as ei:
        models.check_control(u, dt)
    assert needle in str(ei.value)


def test_check_measurements_accepts_and_converts():
    out = models.check_measurements([(3, 2, 0), (np.int64(5), 1.5, -0.2), (6, 0.3, 0.1)])
    assert out == [(3, 2.0, 0.0), (5, 1.5, -0.2), (6, 0.3, 0.1)]
    assert all(type(j) is int and type(r) is float and type(b) is float for j, r, b in out)
    assert models.check_measurements([]) == []


@pytest.mark.parametrize("z,needle", [
    ([(1, 2.0)], "measurement 0 must be (id, range, bearing)"),
    ([(1, 2.0, 0.1), 5], "measurement 1 must be (id, range, bearing)"),
    ([(True, 2.0, 0.1)], "landmark id must be an int, got bool"),
    ([(1.0, 2.0, 0.1)], "landmark id must be an int, got float"),
    ([("7", 2.0, 0.1)], "landmark id must be an int, got str"),
    ([(1, "far", 0.1)], "measurement 0: range and bearing must be numbers"),
    ([(1, 2.0, None)], "range and bearing must be numbers"),
    ([(1, float("inf"), 0.1)], "must be finite"),
    ([(1, 2.0, float("nan"))], "must be finite"),
    ([(1, 0.0, 0.1)], "range must be > 0, got 0.0"),
    ([(1, -1.0, 0.1)], "range must be > 0"),
    ([(1, 2.0, 0.1), (1, 2.5, 0.2)], "measurement 1: landmark 1 measured twice in one update"),
])
def test_check_measurements_refuses(z, needle):
    with pytest.raises(ValueError) as ei:
        models.check_measurements(z)
    assert needle in str(ei.value)


def test_check_noise_accepts_spd_and_tiny_rounding_asymmetry():
    M = np.array([[0.04, 0.01], [0.01 + 1e-14, 0.02]])
    out = models.check_noise(M, 2, "Q")
    assert out.dtype == float and out.shape == (2, 2)
    ints = models.check_noise([[1, 0], [0, 2]], 2, "Q")
    assert ints.dtype == float
    np.testing.assert_array_equal(ints, [[1.0, 0.0], [0.0, 2.0]])


@pytest.mark.parametrize("scale,asym", [(1.0, 1e-7), (1e-6, 1e-11)])
def test_check_noise_symmetry_is_tight_at_any_scale(scale, asym):
    """Symmetric to 1e-9 relative (and 1e-12 absolute): an asymmetry of 1e-7 on unit entries,
    or of 1e-11 on micro-scale ones, is refused."""
    M = np.array([[2.0, 0.5], [0.5 + asym / scale, 1.0]]) * scale
    with pytest.raises(ValueError, match="symmetric"):
        models.check_noise(M, 2, "Q")


def test_observe_refuses_a_landmark_on_the_robot():
    with pytest.raises(ValueError) as ei:
        models.observe(np.array([1.0, 2.0, 0.3]), np.array([1.0, 2.0 + 1e-7]))
    assert str(ei.value) == "landmark coincides with the robot position: bearing undefined"


@pytest.mark.parametrize("M,n,needle", [
    (np.eye(3), 2, "Q must have shape (2, 2), got (3, 3)"),
    (np.eye(2)[0], 2, "shape (2, 2)"),
    (np.array([[1.0, np.nan], [np.nan, 1.0]]), 2, "Q must be finite"),
    (np.array([[1.0, np.inf], [np.inf, 1.0]]), 2, "Q must be finite"),
    (np.array([[1.0, 0.2], [0.1, 1.0]]), 2, "Q must be symmetric"),
    (np.array([[1.0, 0.0], [0.0, 0.0]]), 2, "Q must be positive definite"),
    (np.array([[1.0, 0.0], [0.0, -1.0]]), 2, "positive definite"),
    (np.array([[1.0, 2.0], [2.0, 1.0]]), 2, "positive definite"),
])
def test_check_noise_refuses(M, n, needle):
    with pytest.raises(ValueError) as ei:
        models.check_noise(M, n, "Q")
    assert needle in str(ei.value)


def test_odometry_floor_adds_in_quadrature_and_a_third_value_is_a_sideways_error():
    """Floor (f_v, f_w) adds f^2 / (rate dt) to each control variance; a third value f_lat adds
    dt^2 f_lat^2 / (rate dt) along the step's lateral direction only (perpendicular to V's
    first column, the forward direction), and nothing when it is 0 or the step has no
    forward direction."""
    dt, rate, u = 0.5, 40.0, (0.4, -0.3)
    V = _V(u, dt)
    v, w = abs(u[0]), abs(u[1])
    n = rate * dt
    M = np.diag([((ALPHAS[0] * v + ALPHAS[1] * w) ** 2 + 0.3 ** 2) / n,
                 ((ALPHAS[2] * v + ALPHAS[3] * w) ** 2 + 0.2 ** 2) / n])
    kw = dict(kind="odometry", dt=dt, odom_rate_hz=rate)
    R2 = models.motion_noise(V, u, ALPHAS, floor=(0.3, 0.2), **kw)
    np.testing.assert_allclose(R2, V @ M @ V.T + 1e-10 * np.eye(3), rtol=1e-12, atol=1e-18)
    R3 = models.motion_noise(V, u, ALPHAS, floor=(0.3, 0.2, 0.05), **kw)
    fwd = np.array([V[0, 0], V[1, 0], 0.0]) / math.hypot(V[0, 0], V[1, 0])
    lat = np.array([-fwd[1], fwd[0], 0.0])
    np.testing.assert_allclose(R3 - R2, np.outer(lat, lat) * dt * dt * 0.05 ** 2 / n, rtol=1e-9, atol=1e-18)
    assert abs(float(fwd @ (R3 - R2) @ fwd)) < 1e-18                          # nothing along the motion
    assert float(lat @ (R3 - R2) @ lat) == pytest.approx(dt * dt * 0.05 ** 2 / n, rel=1e-9)
    np.testing.assert_array_equal(models.motion_noise(V, u, ALPHAS, floor=(0.3, 0.2, 0.0), **kw), R2)
    # the velocity model has no sideways term
    np.testing.assert_array_equal(models.motion_noise(V, u, ALPHAS, floor=(0.3, 0.2, 0.05)),
                                  models.motion_noise(V, u, ALPHAS, floor=(0.3, 0.2)))
    V0 = V.copy()
    V0[:, 0] = 0.0                                                            # no forward direction
    np.testing.assert_array_equal(models.motion_noise(V0, u, ALPHAS, floor=(0.3, 0.2, 0.05), **kw),
                                  models.motion_noise(V0, u, ALPHAS, floor=(0.3, 0.2), **kw))
