"""Mahalanobis gating of range-bearing measurements of known landmarks. Pure core.

The innovation of a measurement z = (r, phi) of landmark m from the robot pose x is
(Probabilistic Robotics Table 10.1 lines 14-17, ch. 12 notation: **Q is measurement noise**,
R is motion noise and does not appear here):

    nu  = z - h(mu_x, mu_m)                        (bearing wrapped)
    S   = H_x Sigma_xx H_x^T + H_m Sigma_mm H_m^T + H_x Sigma_xm H_m^T + H_m Sigma_xm^T H_x^T + Q
    d2  = nu^T S^-1 nu

and the measurement is accepted when d2 <= threshold (chi-square with 2 degrees of freedom:
``CHI2_2_999`` = 13.82 is the 99.9 % quantile, so a correct measurement is rejected once in a
thousand). The agent uses marginal covariances (SEIF ``marginals()``); the robot-landmark
cross covariance Sigma_xm is optional (zero when unknown, as from SEIF marginals).

Never-seen landmarks are not gated here: there is no prior to test against.
"""

from __future__ import annotations

import math

import numpy as np

from fleetlib.se2 import wrap_angle

from . import models

CHI2_2_99 = 9.21
CHI2_2_999 = 13.82


def innovation(pose, pose_cov, landmark, landmark_cov, z, Q, cross_cov=None) -> tuple[np.ndarray, np.ndarray]:
    """(nu, S): the range-bearing innovation and its covariance (see the module docstring)."""
    pose = np.asarray(pose, dtype=float).reshape(3)
    m = np.asarray(landmark, dtype=float).reshape(2)
    P = np.asarray(pose_cov, dtype=float).reshape(3, 3)
    M = np.asarray(landmark_cov, dtype=float).reshape(2, 2)
    Q = np.asarray(Q, dtype=float).reshape(2, 2)
    z_hat, H_x, H_m = models.observe(pose, m)
    # nu = z - z_hat, bearing wrapped
    nu = np.array([float(z[0]) - z_hat[0], wrap_angle(float(z[1]) - z_hat[1])])
    # S = H_x P H_x^T + H_m M H_m^T + Q (+ cross terms)
    S = H_x @ P @ H_x.T + H_m @ M @ H_m.T + Q
    if cross_cov is not None:
        C = np.asarray(cross_cov, dtype=float).reshape(3, 2)
        X = H_x @ C @ H_m.T
        S = S + X + X.T
    return nu, 0.5 * (S + S.T)


def mahalanobis_gate(pose, pose_cov, landmark, landmark_cov, z, Q, threshold: float = CHI2_2_999,
                     cross_cov=None) -> tuple[bool, float]:
    """(accept, d2) for the measurement z = (range, bearing) of a known landmark.

    ``pose`` (x, y, theta) with 3x3 ``pose_cov``; ``landmark`` (x, y) with 2x2 ``landmark_cov``;
    ``Q`` the 2x2 measurement noise; accept when d2 = nu^T S^-1 nu <= ``threshold``. A non-finite
    input or a landmark at the robot's position gives (False, inf).
    """
    if not (threshold > 0.0 and math.isfinite(threshold)):
        raise ValueError(f"threshold must be finite and > 0, got {threshold}")
    try:
        nu, S = innovation(pose, pose_cov, landmark, landmark_cov, z, Q, cross_cov)
        d2 = float(nu @ np.linalg.solve(S, nu))
    except (ValueError, np.linalg.LinAlgError):
        return False, math.inf
    if not math.isfinite(d2) or d2 < 0.0:
        return False, math.inf
    return d2 <= threshold, d2
