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

``jacobians`` chooses where the Jacobians are evaluated (a study of EKF-SLAM consistency,
docs/mrclam.md "Windows of Dataset 1"): ``"standard"`` at the latest estimates (Table 10.1);
``"fej"``, first-estimates Jacobians (Huang, Mourikis & Roumeliotis, "A First-Estimates
Jacobian EKF for Improving SLAM Consistency", ISER 2008): the propagation Jacobian from the
robot's predicted positions, ``G = [[1, 0, -(y_{k+1|k} - y_{k|k-1})], [0, 1, x_{k+1|k} -
x_{k|k-1}], [0, 0, 1]]``, and the measurement Jacobian at the robot's predicted pose and the
landmark's first estimate; ``"oc"``, observability-constrained (Huang, Mourikis & Roumeliotis,
"Observability-based Rules for Designing Consistent EKF SLAM Estimators", IJRR 29(5), 2010):
the same propagation Jacobian, and the measurement Jacobian at the latest estimates projected
to the nearest H with H N = 0, N = [[I2, J p_x], [0, 1], [I2, J p_m,first]] the directions
(translation, rotation) that stay unobservable with these propagation Jacobians. The innovation
is always z - h(latest estimate).
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from fleetlib.se2 import wrap_angle

from . import models

JACOBIANS = ("standard", "fej", "oc")
_J2 = np.array([[0.0, -1.0], [1.0, 0.0]])


class EKF:
    def __init__(self, pose0=(0.0, 0.0, 0.0), pose_cov0=None, Q=None, R=None,
                 motion_alphas=(0.1, 0.02, 0.05, 0.1), motion_floor=(1e-3, 1e-3), capacity: int = 16,
                 jacobians: str = "standard") -> None:
        if jacobians not in JACOBIANS:
            raise ValueError(f"jacobians must be one of {JACOBIANS}, got {jacobians!r}")
        self.jacobians = jacobians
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
        self._pred = self._mu[:3].copy()        # x_{k|k-1}: the robot pose as last predicted
        self._first: dict[int, np.ndarray] = {}  # a landmark's first estimate (fej, oc)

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
        if self.jacobians != "standard":
            # first estimates: the displacement between the predicted positions of x_k and x_{k+1}
            d = mu[:2] + delta[:2] - self._pred[:2]
            G_x = np.array([[1.0, 0.0, -d[1]], [0.0, 1.0, d[0]], [0.0, 0.0, 1.0]])
        # Table 10.1 lines 3-5: mu_bar = mu + F_x^T delta; Sigma_bar = G Sigma G^T + F_x^T R F_x
        mu[:3] += delta
        mu[2] = wrap_angle(mu[2])
        self._pred = mu[:3].copy()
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
        self._first[j] = mu[n : n + 2].copy()
        self._n = n + 2

    def _jacobian(self, j: int, H_x: np.ndarray, H_m: np.ndarray) -> np.ndarray:
        """The 2x5 measurement Jacobian of landmark j on (x, m_j), per ``jacobians``."""
        if self.jacobians == "fej":
            _z, H_x, H_m = models.observe(self._pred, self._first[j])
            return np.hstack([H_x, H_m])
        H = np.hstack([H_x, H_m])
        if self.jacobians == "oc":
            N = np.zeros((5, 3))
            N[0:2, 0:2] = np.eye(2)
            N[3:5, 0:2] = np.eye(2)
            N[0:2, 2] = _J2 @ self._pred[:2]
            N[2, 2] = 1.0
            N[3:5, 2] = _J2 @ self._first[j]
            H = H - (H @ N) @ np.linalg.solve(N.T @ N, N.T)
        return H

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
            Hk = self._jacobian(j, H_x, H_m)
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
