"""SE(2) helpers: one ``wrap_angle``, poses as (x, y, theta) and 3x3 matrices.

Frames in names: ``T_a_b`` is the pose of frame b in frame a, so that
``p_a = T_a_b @ p_b`` (GTSAM's ``aTb``).
"""

from __future__ import annotations

import math

import numpy as np


def wrap_angle(a):
    """Wrap an angle (a float, or an array elementwise) to [-pi, pi)."""
    if np.ndim(a) == 0:
        return (float(a) + math.pi) % (2.0 * math.pi) - math.pi
    return (np.asarray(a, dtype=float) + np.pi) % (2.0 * np.pi) - np.pi


def rot(theta: float) -> np.ndarray:
    """2x2 rotation matrix R(theta)."""
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


def to_matrix(pose) -> np.ndarray:
    """(x, y, theta) -> 3x3 homogeneous matrix."""
    x, y, th = (float(v) for v in pose)
    c, s = math.cos(th), math.sin(th)
    return np.array([[c, -s, x], [s, c, y], [0.0, 0.0, 1.0]])


def from_matrix(T: np.ndarray) -> np.ndarray:
    """3x3 homogeneous matrix -> (x, y, theta)."""
    return np.array([T[0, 2], T[1, 2], math.atan2(T[1, 0], T[0, 0])])


def compose(T_a_b, T_b_c) -> np.ndarray:
    """Pose composition T_a_c = T_a_b (+) T_b_c, all as (x, y, theta)."""
    x, y, th = (float(v) for v in T_a_b)
    c, s = math.cos(th), math.sin(th)
    u, v, ph = (float(w) for w in T_b_c)
    return np.array([x + c * u - s * v, y + s * u + c * v, wrap_angle(th + ph)])


def inverse(T_a_b) -> np.ndarray:
    """T_b_a from T_a_b, as (x, y, theta)."""
    x, y, th = (float(v) for v in T_a_b)
    c, s = math.cos(th), math.sin(th)
    return np.array([-c * x - s * y, s * x - c * y, wrap_angle(-th)])


def between(T_w_a, T_w_b) -> np.ndarray:
    """T_a_b = inverse(T_w_a) (+) T_w_b."""
    return compose(inverse(T_w_a), T_w_b)


def transform_points(T_a_b, p_b: np.ndarray) -> np.ndarray:
    """Map points (N, 2) or (2,) from frame b into frame a."""
    p = np.asarray(p_b, dtype=float)
    R = rot(float(T_a_b[2]))
    return p @ R.T + np.asarray(T_a_b[:2], dtype=float)


def fit_se2(src, dst) -> np.ndarray:
    """T = (x, y, alpha) minimising sum |dst - (R(alpha) src + t)|^2 over point pairs (N, 2):
    the rigid 2-D Procrustes / Umeyama fit without scale or reflection,
    alpha = atan2(sum a x b, sum a . b) on the centred points a, b, t = mean(dst) - R mean(src).
    With no pair: the identity; one pair (or coincident points): a pure translation."""
    src = np.asarray(src, dtype=float).reshape(-1, 2)
    dst = np.asarray(dst, dtype=float).reshape(-1, 2)
    if len(src) == 0:
        return np.zeros(3)
    ms, md = src.mean(axis=0), dst.mean(axis=0)
    A, B = src - ms, dst - md
    C = float(np.sum(A[:, 0] * B[:, 0] + A[:, 1] * B[:, 1]))
    S = float(np.sum(A[:, 0] * B[:, 1] - A[:, 1] * B[:, 0]))
    alpha = math.atan2(S, C) if abs(C) + abs(S) > 1e-300 else 0.0
    t = md - rot(alpha) @ ms
    return np.array([t[0], t[1], alpha])
