"""A simulated planar landmark world for filter tests, studies and benchmarks (pure).

The robot executes velocity commands corrupted by exactly the control-space noise the
filters assume (M = diag(a1 v^2 + a2 w^2 + f_v^2, a3 v^2 + a4 w^2 + f_w^2), PR Table 5.3),
and measures range and bearing to the landmarks inside its field of view and range with
Gaussian noise Q. Every random draw comes from the ``rng`` passed in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from fleetlib.se2 import wrap_angle

from . import models


@dataclass
class LandmarkWorld:
    landmarks: np.ndarray                  # (N, 2)
    range_max_m: float = 4.0
    fov_rad: float = math.radians(120.0)   # full field of view
    range_sigma_m: float = 0.05
    bearing_sigma_rad: float = 0.02
    motion_alphas: tuple[float, float, float, float] = (0.1, 0.02, 0.05, 0.1)
    motion_floor: tuple[float, float] = (1e-3, 1e-3)
    ids: np.ndarray = field(default=None)  # landmark ids (default 0..N-1)

    def __post_init__(self) -> None:
        self.landmarks = np.asarray(self.landmarks, dtype=float)
        if self.ids is None:
            self.ids = np.arange(len(self.landmarks))

    @property
    def Q(self) -> np.ndarray:
        return np.diag([self.range_sigma_m**2, self.bearing_sigma_rad**2])

    def move(self, pose: np.ndarray, u, dt: float, rng: np.random.Generator) -> np.ndarray:
        """The true next pose under noisy execution of the command u."""
        v, w = float(u[0]), float(u[1])
        a1, a2, a3, a4 = self.motion_alphas
        sv = math.sqrt(a1 * v * v + a2 * w * w + self.motion_floor[0] ** 2)
        sw = math.sqrt(a3 * v * v + a4 * w * w + self.motion_floor[1] ** 2)
        u_true = (v + sv * rng.standard_normal(), w + sw * rng.standard_normal())
        delta, _, _ = models.motion(pose, u_true, dt)
        out = np.asarray(pose, dtype=float) + delta
        out[2] = wrap_angle(out[2])
        return out

    def visible(self, pose: np.ndarray) -> np.ndarray:
        d = self.landmarks - pose[:2]
        r = np.hypot(d[:, 0], d[:, 1])
        b = wrap_angle(np.arctan2(d[:, 1], d[:, 0]) - pose[2])
        return np.nonzero((r < self.range_max_m) & (r > 0.05) & (np.abs(b) < self.fov_rad / 2))[0]

    def measure(self, pose: np.ndarray, rng: np.random.Generator, max_count: int | None = None) -> list[tuple[int, float, float]]:
        """Noisy (id, range, bearing) of the visible landmarks (nearest first, at most max_count)."""
        idx = self.visible(pose)
        d = self.landmarks[idx] - pose[:2]
        r = np.hypot(d[:, 0], d[:, 1])
        order = np.argsort(r)
        if max_count is not None:
            order = order[:max_count]
        out = []
        for k in order:
            i = idx[k]
            z_hat, _, _ = models.observe(pose, self.landmarks[i])
            r_meas = float(z_hat[0] + self.range_sigma_m * rng.standard_normal())
            b_meas = float(wrap_angle(z_hat[1] + self.bearing_sigma_rad * rng.standard_normal()))
            if r_meas <= 0.0:
                continue  # a sensor reports no return at a non-positive range (noise larger than r)
            out.append((int(self.ids[i]), r_meas, b_meas))
        return out


def ring_world(n_landmarks: int, rng: np.random.Generator, radius_m: float = 8.0, spread_m: float = 2.0, **kw) -> LandmarkWorld:
    """Landmarks scattered around a circle of radius ``radius_m`` (the robot drives the circle)."""
    a = rng.uniform(0, 2 * math.pi, n_landmarks)
    r = radius_m + rng.uniform(-spread_m, spread_m, n_landmarks)
    return LandmarkWorld(np.c_[r * np.cos(a), r * np.sin(a)], **kw)


def circle_controls(radius_m: float, speed_mps: float) -> tuple[float, float]:
    """(v, w) that drives a circle of the given radius counter-clockwise."""
    return speed_mps, speed_mps / radius_m
