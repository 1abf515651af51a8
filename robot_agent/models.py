"""Motion and measurement models with their Jacobians (pure; no I/O).

Follows Thrun, Burgard & Fox, *Probabilistic Robotics* (2005):
- velocity motion model, Table 5.3 / the EKF-SLAM prediction of Table 10.1, with
  Jacobian ``G_x = d g / d x`` (the EKF sign; docs/seif.md, erratum E1, is
  avoided by using this Jacobian everywhere) and ``V = d g / d u`` for control-space noise;
- range-bearing measurement model, Table 10.1 lines 12-16 (erratum E2: the Jacobian H
  here is the EKF one, checked by central differences in tests/unit/test_models.py).

Notation: **R is motion noise, Q is measurement noise** (the book's, the reverse of
filterpy). The robot state is ``x = (x, y, theta)``; a landmark is ``m = (m_x, m_y)``.
Signatures are used as known correspondences (the landmark id), not estimated.
"""

from __future__ import annotations

import math

import numpy as np

from fleetlib.se2 import wrap_angle

def _sinc(b: float) -> tuple[float, float]:
    """S(b) = sin(b)/b and its derivative S'(b), by series near 0 (no division by ~0)."""
    if abs(b) < 1e-4:
        b2 = b * b
        return 1.0 - b2 / 6.0 + b2 * b2 / 120.0, -b / 3.0 + b * b2 / 30.0
    sb, cb = math.sin(b), math.cos(b)
    return sb / b, (b * cb - sb) / (b * b)


def motion(pose: np.ndarray, u: tuple[float, float], dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Velocity motion model g(u, x) (PR Table 5.3, Table 10.1 line 3).

    Returns ``(delta, G_x, V)``: the pose increment (theta not wrapped), the Jacobian of
    g with respect to the pose (3x3) and with respect to the control (v, w) (3x2).

    The book's form -(v/w) sin(theta) + (v/w) sin(theta + w dt) is evaluated in the
    algebraically identical, numerically stable form v dt S(w dt / 2) cos(theta + w dt / 2)
    with S(b) = sin(b)/b, so that w -> 0 needs no branch and no 1e-10 added to w.
    """
    v, w = float(u[0]), float(u[1])
    th = float(pose[2])
    b = 0.5 * w * dt
    S, dS = _sinc(b)
    c, s = math.cos(th + b), math.sin(th + b)
    dx, dy = v * dt * S * c, v * dt * S * s
    delta = np.array([dx, dy, w * dt])
    # Table 10.1 line 4 (E1: the EKF sign): d delta_x / d theta = -delta_y, d delta_y / d theta = delta_x
    G_x = np.array([[1.0, 0.0, -dy], [0.0, 1.0, dx], [0.0, 0.0, 1.0]])
    # V = d g / d (v, w)  (PR Table 7.2 line 7, in the stable form)
    hdt = 0.5 * dt
    V = np.array(
        [
            [dt * S * c, v * dt * hdt * (dS * c - S * s)],
            [dt * S * s, v * dt * hdt * (dS * s + S * c)],
            [0.0, dt],
        ]
    )
    return delta, G_x, V


def motion_noise(V: np.ndarray, u: tuple[float, float], alphas, floor: tuple[float, float] = (1e-4, 1e-4),
                 kind: str = "velocity", dt: float = 1.0, odom_rate_hz: float = 50.0) -> np.ndarray:
    """Motion noise R = V M V^T in state space from control-space noise M.

    ``kind="velocity"``: the book's M = diag(a1 v^2 + a2 w^2, a3 v^2 + a4 w^2) (PR Table 7.2
    lines 8-9); ``floor`` adds a minimum control standard deviation per step.
    ``kind="odometry"``: odometry whose every sample (at ``odom_rate_hz``) has independent
    twist noise with standard deviations s_v = a1|v| + a2|w| (+) floor_v,
    s_w = a3|v| + a4|w| (+) floor_w ((+): added in quadrature; a1..a4 the simulator's model,
    the floor a speed-independent error); averaged over a step of ``dt`` s the twist variance
    is s^2 / (odom_rate_hz * dt), so the pose variance grows linearly with time, as for a
    random walk, whatever the step rate: the floor is a random-walk density of
    floor / sqrt(odom_rate_hz) (m/sqrt(s), rad/sqrt(s)). A third floor value is a sideways
    velocity error per sample (m/s; wheel encoders do not see a robot pushed sideways in a
    collision or along a wall): it adds dt^2 floor_lat^2 / n along the step's lateral
    direction (the forward direction is V's first column). A tiny diagonal keeps R positive
    definite.
    """
    v, w = abs(float(u[0])), abs(float(u[1]))
    a1, a2, a3, a4 = (float(a) for a in alphas)
    if kind == "odometry":
        n = max(1e-9, odom_rate_hz * dt)
        M = np.diag([((a1 * v + a2 * w) ** 2 + floor[0] ** 2) / n, ((a3 * v + a4 * w) ** 2 + floor[1] ** 2) / n])
    elif kind == "velocity":
        M = np.diag([a1 * v * v + a2 * w * w + floor[0] ** 2, a3 * v * v + a4 * w * w + floor[1] ** 2])
    else:
        raise ValueError(f"unknown motion noise kind {kind!r}")
    R = V @ M @ V.T
    if kind == "odometry" and len(floor) > 2 and float(floor[2]) > 0.0:
        f = V[:2, 0]
        nf = math.hypot(float(f[0]), float(f[1]))
        lat = np.array([-f[1] / nf, f[0] / nf, 0.0]) if nf > 0.0 else np.zeros(3)
        R = R + np.outer(lat, lat) * (dt * dt * float(floor[2]) ** 2 / max(1e-9, odom_rate_hz * dt))
    return 0.5 * (R + R.T) + np.diag([1e-10, 1e-10, 1e-10])


def observe(pose: np.ndarray, m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Range-bearing measurement h(x, m) (PR Table 10.1 lines 12-16).

    Returns ``(z_hat, H_x, H_m)``: the predicted (range, bearing) with the bearing wrapped,
    and the 2x3 and 2x2 Jacobian blocks (erratum E2: the EKF Jacobian).
    """
    dx = float(m[0]) - float(pose[0])
    dy = float(m[1]) - float(pose[1])
    q = dx * dx + dy * dy
    if q < 1e-12:
        raise ValueError("landmark coincides with the robot position: bearing undefined")
    sq = math.sqrt(q)
    # Table 10.1 line 14: z_hat = (sqrt(q), atan2(dy, dx) - theta)
    z_hat = np.array([sq, wrap_angle(math.atan2(dy, dx) - float(pose[2]))])
    # Table 10.1 line 16: H = (1/q) [[-sq dx, -sq dy, 0, sq dx, sq dy], [dy, -dx, -q, -dy, dx]]
    H_x = np.array([[-dx / sq, -dy / sq, 0.0], [dy / q, -dx / q, -1.0]])
    H_m = np.array([[dx / sq, dy / sq], [-dy / q, dx / q]])
    return z_hat, H_x, H_m


def inverse_observe(pose: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Landmark position from a (range, bearing) measurement (PR Table 10.1 line 9)."""
    r, phi = float(z[0]), float(z[1])
    a = phi + float(pose[2])
    return np.array([float(pose[0]) + r * math.cos(a), float(pose[1]) + r * math.sin(a)])


def check_control(u, dt) -> tuple[float, float, float]:
    """Validate a control (v, w) and time step; raise ValueError with a clear reason."""
    try:
        arr = np.asarray(u, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"control must be two numbers (v m/s, w rad/s), got {u!r}") from None
    if arr.shape != (2,):
        raise ValueError(f"control must have shape (2,), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"control must be finite, got {arr.tolist()}")
    dt = float(dt)
    if not math.isfinite(dt) or dt < 0.0:
        raise ValueError(f"time step must be finite and >= 0, got {dt}")
    return float(arr[0]), float(arr[1]), dt


def check_measurements(z) -> list[tuple[int, float, float]]:
    """Validate measurements [(id, range, bearing), ...]; raise ValueError with a clear reason."""
    out: list[tuple[int, float, float]] = []
    seen: set[int] = set()
    for k, item in enumerate(z):
        try:
            j, r, phi = item
        except (TypeError, ValueError):
            raise ValueError(f"measurement {k} must be (id, range, bearing), got {item!r}") from None
        if isinstance(j, bool) or not isinstance(j, (int, np.integer)):
            raise ValueError(f"measurement {k}: landmark id must be an int, got {type(j).__name__} {j!r}")
        try:
            r, phi = float(r), float(phi)
        except (TypeError, ValueError):
            raise ValueError(f"measurement {k}: range and bearing must be numbers") from None
        if not (math.isfinite(r) and math.isfinite(phi)):
            raise ValueError(f"measurement {k}: range and bearing must be finite, got ({r}, {phi})")
        if r <= 0.0:
            raise ValueError(f"measurement {k}: range must be > 0, got {r}")
        if int(j) in seen:
            raise ValueError(f"measurement {k}: landmark {int(j)} measured twice in one update")
        seen.add(int(j))
        out.append((int(j), r, phi))
    return out


def check_noise(M: np.ndarray, n: int, what: str) -> np.ndarray:
    """Validate a covariance matrix: shape (n, n), finite, symmetric positive definite."""
    M = np.asarray(M, dtype=float)
    if M.shape != (n, n):
        raise ValueError(f"{what} must have shape ({n}, {n}), got {M.shape}")
    if not np.all(np.isfinite(M)):
        raise ValueError(f"{what} must be finite")
    if not np.allclose(M, M.T, rtol=1e-9, atol=1e-12):
        raise ValueError(f"{what} must be symmetric")
    if np.linalg.eigvalsh(M).min() <= 0.0:
        raise ValueError(f"{what} must be positive definite (it is singular or indefinite)")
    return M
