"""TurtleBot2-like differential drive and noisy wheel odometry (pure: numpy only).

The base is driven kinematically: the commanded body twist (v, w) is slew-rate
limited by the Kobuki's acceleration limits and clipped to its hard speed limits;
the simulator sets that twist on the pybullet body each physics step and pybullet
resolves collisions.

Wheel odometry follows Probabilistic Robotics (Thrun, Burgard & Fox) ch. 5: the
*measured* twist is the true achieved twist plus zero-mean Gaussian noise whose
standard deviation grows with the motion (the alphas of ``sensors.odometry``),
drawn independently for every odometry sample of length dt:

    sigma_v = alpha1*|v| + alpha2*|w|        sigma_w = alpha3*|v| + alpha4*|w|

and the pose in the odometry frame (which starts at 0, 0, 0) is integrated with the
midpoint rule. ``predicted_covariance`` propagates the same model linearised
(P <- F P F^T + G M G^T, M = diag(sigma_v^2, sigma_w^2)), so tests can check that
the simulated drift matches the model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fleetlib.constants import ROBOT_RADIUS_M  # noqa: F401 - the Kobuki base radius, re-exported
from fleetlib.se2 import wrap_angle

ROBOT_HEIGHT_M = 0.40        # base plus plates, TurtleBot2-like stack


@dataclass(frozen=True)
class DriveLimits:
    """Kobuki hardware limits (hard speed limits, acceleration limits)."""

    max_v_mps: float = 0.7
    max_w_rps: float = 3.14
    accel_v_mps2: float = 1.0
    accel_w_rps2: float = 3.0


KOBUKI = DriveLimits()


def within_limits(v_mps: float, w_rps: float, limits: DriveLimits = KOBUKI) -> bool:
    """True when a command is finite and inside the hardware limits."""
    return (
        math.isfinite(v_mps)
        and math.isfinite(w_rps)
        and abs(v_mps) <= limits.max_v_mps
        and abs(w_rps) <= limits.max_w_rps
    )


def _slew(now: float, target: float, max_step: float) -> float:
    return now + min(max(target - now, -max_step), max_step)


def limit_twist(
    v_cmd: float, w_cmd: float, v_now: float, w_now: float, dt_s: float, limits: DriveLimits = KOBUKI
) -> tuple[float, float]:
    """The body twist after one step of length dt towards (v_cmd, w_cmd) under the limits."""
    v_target = min(max(v_cmd, -limits.max_v_mps), limits.max_v_mps)
    w_target = min(max(w_cmd, -limits.max_w_rps), limits.max_w_rps)
    return (
        _slew(v_now, v_target, limits.accel_v_mps2 * dt_s),
        _slew(w_now, w_target, limits.accel_w_rps2 * dt_s),
    )


def twist_between(pose_a: np.ndarray, pose_b: np.ndarray, dt_s: float) -> tuple[float, float]:
    """The body twist (v, w) that carries pose_a to pose_b in dt along a circular arc.

    v is the chord projected on the mid heading, so integrating it with the midpoint
    rule (``integrate``) reproduces pose_b exactly for arcs; sideways slip (a robot
    pushed along a wall) is not seen, as wheel encoders would not see it.
    """
    dtheta = wrap_angle(pose_b[2] - pose_a[2])
    mid = pose_a[2] + 0.5 * dtheta
    dx, dy = pose_b[0] - pose_a[0], pose_b[1] - pose_a[1]
    v = (dx * math.cos(mid) + dy * math.sin(mid)) / dt_s
    return v, dtheta / dt_s


def integrate(pose: np.ndarray, v: float, w: float, dt_s: float) -> np.ndarray:
    """Midpoint integration of a body twist: x' = x + v dt cos(theta + w dt / 2), ..."""
    mid = pose[2] + 0.5 * w * dt_s
    return np.array(
        [pose[0] + v * dt_s * math.cos(mid), pose[1] + v * dt_s * math.sin(mid), wrap_angle(pose[2] + w * dt_s)]
    )


def odometry_sigmas(v: float, w: float, alphas) -> tuple[float, float]:
    """sigma_v = a1|v| + a2|w|, sigma_w = a3|v| + a4|w| (per odometry sample)."""
    a = alphas
    return a[0] * abs(v) + a[1] * abs(w), a[2] * abs(v) + a[3] * abs(w)


class WheelOdometry:
    """Integrates the true achieved twist with noise; pose in the odometry frame."""

    def __init__(self, alphas, rng: np.random.Generator):
        if len(alphas) != 4:
            raise ValueError("odometry needs four alphas")
        self.alphas = [float(a) for a in alphas]
        self.rng = rng
        self.pose = np.zeros(3)
        self.twist = (0.0, 0.0)

    def step(self, v_true: float, w_true: float, dt_s: float) -> tuple[np.ndarray, tuple[float, float]]:
        """One odometry sample: returns (pose, measured twist)."""
        sigma_v, sigma_w = odometry_sigmas(v_true, w_true, self.alphas)
        n = self.rng.standard_normal(2)
        v = v_true + sigma_v * n[0]
        w = w_true + sigma_w * n[1]
        self.pose = integrate(self.pose, v, w, dt_s)
        self.twist = (v, w)
        return self.pose, self.twist


def predicted_covariance(twists, dt_s: float, alphas) -> list[np.ndarray]:
    """Linearised covariance of the odometry pose error after each sample.

    twists: the true (v, w) of each sample. The error is propagated along the noise-free
    trajectory (start at 0, 0, 0):  P_k = F P_{k-1} F^T + G M G^T  with
    F = d integrate / d pose and G = d integrate / d (v, w).
    """
    P = np.zeros((3, 3))
    pose = np.zeros(3)
    out = []
    for v, w in twists:
        sigma_v, sigma_w = odometry_sigmas(v, w, alphas)
        mid = pose[2] + 0.5 * w * dt_s
        c, s = math.cos(mid), math.sin(mid)
        F = np.array([[1.0, 0.0, -v * dt_s * s], [0.0, 1.0, v * dt_s * c], [0.0, 0.0, 1.0]])
        G = np.array([[dt_s * c, -0.5 * v * dt_s**2 * s], [dt_s * s, 0.5 * v * dt_s**2 * c], [0.0, dt_s]])
        M = np.diag([sigma_v**2, sigma_w**2])
        # P = F P F^T + G M G^T
        P = F @ P @ F.T + G @ M @ G.T
        pose = integrate(pose, v, w, dt_s)
        out.append(P.copy())
    return out
