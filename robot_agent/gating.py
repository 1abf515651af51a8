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


def mahalanobis_gate_scalar(pose, pose_cov, landmark, landmark_cov, z, Q, threshold: float = CHI2_2_999) -> tuple[bool, float]:
    """``mahalanobis_gate`` without a cross covariance, in closed form on Python floats (the
    agent gates every known landmark at every step: numpy's small-array calls were a quarter
    of a camera-less agent's filter time). Same answers to rounding (tests/unit/test_gating.py).

    With dx, dy from the robot to the landmark, q = dx^2 + dy^2 and G = [[-dx, -dy] / sqrt(q),
    [dy, -dx] / q], the Jacobians are H_x = [G | (0, -1)^T] and H_m = -G, so

        S = G (P_xy + M) G^T + Q + [[0, -g0], [-g0, P_tt - 2 g1]],   g = G P_xt

    (P_xy the pose covariance's position block, P_xt its position-heading column, P_tt its
    heading variance)."""
    if not (threshold > 0.0 and math.isfinite(threshold)):
        raise ValueError(f"threshold must be finite and > 0, got {threshold}")
    x, y, th = (float(v) for v in pose)
    P = pose_cov.tolist() if isinstance(pose_cov, np.ndarray) else pose_cov
    Mc = landmark_cov.tolist() if isinstance(landmark_cov, np.ndarray) else landmark_cov
    Qc = Q.tolist() if isinstance(Q, np.ndarray) else Q
    dx, dy = float(landmark[0]) - x, float(landmark[1]) - y
    q = dx * dx + dy * dy
    if not (q >= 1e-12 and math.isfinite(q) and math.isfinite(th)):
        return False, math.inf
    sq = math.sqrt(q)
    g00, g01, g10, g11 = -dx / sq, -dy / sq, dy / q, -dx / q
    a00 = P[0][0] + Mc[0][0]
    a11 = P[1][1] + Mc[1][1]
    a01 = 0.5 * (P[0][1] + P[1][0] + Mc[0][1] + Mc[1][0])
    # G A G^T (A symmetric)
    s00 = g00 * (g00 * a00 + g01 * a01) + g01 * (g00 * a01 + g01 * a11)
    s01 = g00 * (g10 * a00 + g11 * a01) + g01 * (g10 * a01 + g11 * a11)
    s11 = g10 * (g10 * a00 + g11 * a01) + g11 * (g10 * a01 + g11 * a11)
    px, py = 0.5 * (P[0][2] + P[2][0]), 0.5 * (P[1][2] + P[2][1])
    h0, h1 = g00 * px + g01 * py, g10 * px + g11 * py
    s00 += Qc[0][0]
    s01 += 0.5 * (Qc[0][1] + Qc[1][0]) - h0
    s11 += Qc[1][1] + P[2][2] - 2.0 * h1
    nu0 = float(z[0]) - sq
    nu1 = wrap_angle(float(z[1]) - wrap_angle(math.atan2(dy, dx) - th))
    det = s00 * s11 - s01 * s01
    if not (math.isfinite(det) and det != 0.0):
        return False, math.inf
    d2 = (s11 * nu0 * nu0 - 2.0 * s01 * nu0 * nu1 + s00 * nu1 * nu1) / det
    if not math.isfinite(d2) or d2 < 0.0:
        return False, math.inf
    return d2 <= threshold, d2
