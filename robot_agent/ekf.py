"""EKF SLAM with known correspondences: the covariance-form reference and speed baseline.

Probabilistic Robotics Table 10.1 (EKF_SLAM_known_correspondences), with two choices
that make it comparable to the SEIF on the same linearisation points:

- all of a step's measurements are stacked and linearised at the same mu_bar (a batch
  update: K = Sigma H^T (H Sigma H^T + Q)^-1), not re-linearised one by one;
- an unseen landmark is initialised by the inverse measurement model with its exact
  linearised covariance (Sigma_mm = J_x Sigma_xx J_x^T + J_z Q J_z^T, Sigma_m. = J_x Sigma_x.),
  which equals the information filter's zero-information start followed by that
  measurement; its other measurements in the step (none: one per landmark) and the
  remaining ones then enter the batch update.

Prediction costs O(N) (only the robot rows change), the update O(N^2): the quadratic
cost that SEIF avoids. Notation: **R is motion noise, Q is measurement noise**.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from fleetlib.se2 import wrap_angle

from . import models


class EKF:
    def __init__(self, pose0=(0.0, 0.0, 0.0), pose_cov0=None, Q=None, R=None,
                 motion_alphas=(0.1, 0.02, 0.05, 0.1), motion_floor=(1e-3, 1e-3), capacity: int = 16) -> None:
        P0 = np.diag([1e-6] * 3) if pose_cov0 is None else models.check_noise(pose_cov0, 3, "pose_cov0")
        self.Q = models.check_noise(np.diag([0.05**2, 0.02**2]) if Q is None else Q, 2, "Q")
        self.R_fixed = None if R is None else models.check_noise(R, 3, "R")
        self.motion_alphas, self.motion_floor = motion_alphas, motion_floor
        cap = 3 + 2 * max(int(capacity), 1)
        self._mu = np.zeros(cap)
        self._Sigma = np.zeros((cap, cap))
        self._n = 3
        self._mu[:3] = pose0
        self._mu[2] = wrap_angle(self._mu[2])
        self._Sigma[:3, :3] = P0
        self.ids: list[int] = []
        self._index: dict[int, int] = {}

    @property
    def n_landmarks(self) -> int:
        return len(self.ids)

    @property
    def mu(self) -> np.ndarray:
        return self._mu[: self._n]

    @property
    def Sigma(self) -> np.ndarray:
        return self._Sigma[: self._n, : self._n]

    def mean(self) -> np.ndarray:
        return self.mu.copy()

    def covariance(self) -> np.ndarray:
        return self.Sigma.copy()

    def step(self, u, dt, z=()) -> None:
        z = models.check_measurements(z)
        self.motion_update(u, dt)
        self.measurement_update(z)

    def motion_update(self, u, dt) -> None:
        v, w, dt = models.check_control(u, dt)
        if dt == 0.0:
            return
        n = self._n
        mu, S = self._mu, self._Sigma
        delta, G_x, V = models.motion(mu[:3], (v, w), dt)
        R = self.R_fixed if self.R_fixed is not None else models.motion_noise(V, (v, w), self.motion_alphas, self.motion_floor)
        # Table 10.1 lines 3-5: mu_bar = mu + F_x^T delta; Sigma_bar = G Sigma G^T + F_x^T R F_x
        mu[:3] += delta
        mu[2] = wrap_angle(mu[2])
        S[:3, 3:n] = G_x @ S[:3, 3:n]
        S[3:n, :3] = S[:3, 3:n].T
        S[:3, :3] = G_x @ S[:3, :3] @ G_x.T + R
        S[:3, :3] = 0.5 * (S[:3, :3] + S[:3, :3].T)

    def _grow(self, n_new: int) -> None:
        cap = len(self._mu)
        if n_new <= cap:
            return
        cap2 = max(n_new, 2 * cap)
        mu = np.zeros(cap2)
        mu[: self._n] = self._mu[: self._n]
        S = np.zeros((cap2, cap2))
        S[: self._n, : self._n] = self._Sigma[: self._n, : self._n]
        self._mu, self._Sigma = mu, S

    def _init_landmark(self, j: int, r: float, phi: float) -> None:
        n = self._n
        self._grow(n + 2)
        mu, S = self._mu, self._Sigma
        x, y, th = mu[:3]
        a = th + phi
        c, s = math.cos(a), math.sin(a)
        mu[n : n + 2] = (x + r * c, y + r * s)
        # Jacobians of the inverse model m = g(x, z)
        J_x = np.array([[1.0, 0.0, -r * s], [0.0, 1.0, r * c]])
        J_z = np.array([[c, -r * s], [s, r * c]])
        S_xn = S[:3, :n]
        S[n : n + 2, :n] = J_x @ S_xn
        S[:n, n : n + 2] = S[n : n + 2, :n].T
        Smm = J_x @ S[:3, :3] @ J_x.T + J_z @ self.Q @ J_z.T
        S[n : n + 2, n : n + 2] = 0.5 * (Smm + Smm.T)
        self._index[j] = n
        self.ids.append(j)
        self._n = n + 2

    def measurement_update(self, z: Sequence[tuple[int, float, float]]) -> None:
        z = models.check_measurements(z)
        if not z:
            return
        rest = []
        for j, r, phi in z:
            if j in self._index:
                rest.append((j, r, phi))
            else:
                self._init_landmark(j, r, phi)
        if not rest:
            return
        n = self._n
        mu, S = self._mu[:n], self._Sigma[:n, :n]
        m = len(rest)
        nu = np.zeros(2 * m)
        # Sigma H^T, built from the nonzero columns of H (2 x 5 per measurement)
        SHt = np.zeros((n, 2 * m))
        HSHt = np.zeros((2 * m, 2 * m))
        Hs = []
        for k, (j, r, phi) in enumerate(rest):
            a = self._index[j]
            z_hat, H_x, H_m = models.observe(mu[:3], mu[a : a + 2])
            nu[2 * k : 2 * k + 2] = (r - z_hat[0], wrap_angle(phi - z_hat[1]))
            idx = np.r_[0:3, a : a + 2]
            Hk = np.hstack([H_x, H_m])
            Hs.append((idx, Hk))
            SHt[:, 2 * k : 2 * k + 2] = S[:, idx] @ Hk.T
        for k, (idx, Hk) in enumerate(Hs):
            HSHt[2 * k : 2 * k + 2, :] = Hk @ SHt[idx, :]
        # Table 10.1 lines 17-20 (stacked): K = Sigma H^T (H Sigma H^T + Q)^-1
        Sk = HSHt + np.kron(np.eye(m), self.Q)
        Sk = 0.5 * (Sk + Sk.T)
        K = np.linalg.solve(Sk, SHt.T).T
        mu += K @ nu
        mu[2] = wrap_angle(mu[2])
        # Sigma = (I - K H) Sigma = Sigma - K S K^T
        S -= K @ SHt.T
        S += S.T
        S *= 0.5
