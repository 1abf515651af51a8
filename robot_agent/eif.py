"""Dense extended information filter (EIF) for landmark SLAM: the exact reference.

Probabilistic Robotics Table 3.6 (the extended information filter) applied to the
SLAM state of chapter 12, with no sparsification and the exact mean every step:

- motion:      Sigma = Omega^-1; Omega_bar = (G Sigma G^T + F_x^T R F_x)^-1 (Table 3.6 line 4),
               mu_bar = mu + F_x^T delta, xi_bar = Omega_bar mu_bar (line 5)
- measurement: Omega = Omega_bar + H^T Q^-1 H, xi = xi_bar + H^T Q^-1 (z - h(mu_bar) + H mu_bar)
               (lines 6-7), all of a step's measurements at the same mu_bar
- mean:        mu = Omega^-1 xi (dense solve)

It shares only the models (robot_agent.models) with the SEIF, so it is an independent
oracle for the SEIF's constant-time motion update and its sparse bookkeeping.
Notation: **R is motion noise, Q is measurement noise**. O(n^3) per step: small maps only.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from fleetlib.se2 import wrap_angle

from . import models


class EIF:
    """Dense EIF SLAM with known correspondences (no sparsification, exact mean)."""

    def __init__(self, pose0=(0.0, 0.0, 0.0), pose_cov0=None, Q=None, R=None,
                 motion_alphas=(0.1, 0.02, 0.05, 0.1), motion_floor=(1e-3, 1e-3)) -> None:
        P0 = np.diag([1e-6] * 3) if pose_cov0 is None else models.check_noise(pose_cov0, 3, "pose_cov0")
        self.Q = models.check_noise(np.diag([0.05**2, 0.02**2]) if Q is None else Q, 2, "Q")
        self.R_fixed = None if R is None else models.check_noise(R, 3, "R")
        self.motion_alphas, self.motion_floor = motion_alphas, motion_floor
        mu = np.asarray(pose0, dtype=float).copy()
        mu[2] = wrap_angle(mu[2])
        self.Omega = np.linalg.inv(P0)
        self.mu = mu
        self.xi = self.Omega @ mu
        self.ids: list[int] = []

    @property
    def n_landmarks(self) -> int:
        return len(self.ids)

    def mean(self) -> np.ndarray:
        return self.mu.copy()

    def covariance(self) -> np.ndarray:
        return np.linalg.inv(self.Omega)

    def step(self, u, dt, z=()) -> None:
        z = models.check_measurements(z)
        self.motion_update(u, dt)
        self.measurement_update(z)

    def motion_update(self, u, dt) -> None:
        v, w, dt = models.check_control(u, dt)
        if dt == 0.0:
            return
        delta, G_x, V = models.motion(self.mu[:3], (v, w), dt)
        R = self.R_fixed if self.R_fixed is not None else models.motion_noise(V, (v, w), self.motion_alphas, self.motion_floor)
        n = len(self.mu)
        G = np.eye(n)
        G[:3, :3] = G_x
        Sigma = np.linalg.inv(self.Omega)
        Sigma_bar = G @ Sigma @ G.T
        Sigma_bar[:3, :3] += R
        # Table 3.6 line 4: Omega_bar = (G Sigma G^T + R)^-1
        Om = np.linalg.inv(0.5 * (Sigma_bar + Sigma_bar.T))
        self.Omega = 0.5 * (Om + Om.T)
        self.mu = self.mu.copy()
        self.mu[:3] += delta
        self.mu[2] = wrap_angle(self.mu[2])
        # line 5: xi_bar = Omega_bar mu_bar
        self.xi = self.Omega @ self.mu

    def measurement_update(self, z: Sequence[tuple[int, float, float]]) -> None:
        z = models.check_measurements(z)
        if not z:
            return
        mu = self.mu.copy()
        for j, r, phi in z:
            if j not in self.ids:
                # a new landmark: zero information, mean from the inverse model
                self.ids.append(j)
                mu = np.concatenate([mu, models.inverse_observe(mu[:3], (r, phi))])
                n = len(mu)
                Om = np.zeros((n, n))
                Om[: n - 2, : n - 2] = self.Omega
                self.Omega = Om
                self.xi = np.concatenate([self.xi, np.zeros(2)])
        Qinv = np.linalg.inv(self.Q)
        n = len(mu)
        for j, r, phi in z:
            a = 3 + 2 * self.ids.index(j)
            z_hat, H_x, H_m = models.observe(mu[:3], mu[a : a + 2])
            H = np.zeros((2, n))
            H[:, :3], H[:, a : a + 2] = H_x, H_m
            nu = np.array([r - z_hat[0], wrap_angle(phi - z_hat[1])])
            # Table 3.6 lines 6-7
            self.Omega = self.Omega + H.T @ Qinv @ H
            self.xi = self.xi + H.T @ Qinv @ (nu + H @ mu)
        self.Omega = 0.5 * (self.Omega + self.Omega.T)
        self.mu = np.linalg.solve(self.Omega, self.xi)
