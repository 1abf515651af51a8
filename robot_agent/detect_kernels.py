"""Compiled kernels for the detector's fits (numba, as ``robot_agent.seif_kernels``).

The colour table lookup of ``detect.segment`` (one pass over the pixels), and the same
Gauss-Newton iterations as the numpy code in ``robot_agent.detect`` (``fit_center``,
``fit_distance_on_ray``, ``fit_center_with_silhouette``), written as loops over the points:
a blob's fit is a few hundred points and up to 16 iterations, where numpy spends its time
in the calls, not in the arithmetic. The normal equations are accumulated point by point and
solved in closed form (Cramer's rule, as ``detect._solve_small``), so the results agree with
the numpy code to rounding (summation order), and a singular system is reported, not solved:
the caller raises ``LinAlgError`` as the numpy code does. tests/unit/test_detect_kernels.py
compares the two on random and rendered blobs.

Without numba, or with ``MRSLAM_NUMBA=0``, ``AVAILABLE`` is False and the detector uses its
numpy code. Compiled code is cached on disk next to this file; ``warm`` compiles it (run by
``python -m robot_agent.seif_kernels``, which the launchers call before they start agents).
"""

from __future__ import annotations

import math

import numpy as np

from .jit import AVAILABLE
from .jit import jit as _jit

__all__ = ["AVAILABLE", "blob_points", "fit_center", "fit_distance_on_ray", "fit_center_with_silhouette", "lookup_labels",
           "percentile", "ring_occlusion", "warm"]


@_jit
def _solve_2_3(A, b, out):
    """out = A^-1 b for 2x2 or 3x3 A (Cramer's rule); False when A is singular."""
    if A.shape[0] == 2:
        det = A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0]
        if det == 0.0 or not math.isfinite(det):
            return False
        out[0] = (A[1, 1] * b[0] - A[0, 1] * b[1]) / det
        out[1] = (A[0, 0] * b[1] - A[1, 0] * b[0]) / det
        return True
    a, b_, c = A[0, 0], A[0, 1], A[0, 2]
    d, e, f = A[1, 0], A[1, 1], A[1, 2]
    g, h, i = A[2, 0], A[2, 1], A[2, 2]
    co0, co1, co2 = e * i - f * h, f * g - d * i, d * h - e * g
    det = a * co0 + b_ * co1 + c * co2
    if det == 0.0 or not math.isfinite(det):
        return False
    out[0] = (co0 * b[0] + (c * h - b_ * i) * b[1] + (b_ * f - c * e) * b[2]) / det
    out[1] = (co1 * b[0] + (a * i - c * g) * b[1] + (c * d - a * f) * b[2]) / det
    out[2] = (co2 * b[0] + (b_ * g - a * h) * b[1] + (a * e - b_ * d) * b[2]) / det
    return True


@_jit
def _residuals(P, c, radius, out):
    n, dim = P.shape
    for i in range(n):
        s = 0.0
        for k in range(dim):
            q = P[i, k] - c[k]
            s += q * q
        out[i] = math.sqrt(s) - radius


@_jit
def _step(c, step):
    """c += step; the step's length (the fits stop below 1e-7 m)."""
    s = 0.0
    for k in range(c.shape[0]):
        c[k] += step[k]
        s += step[k] * step[k]
    return math.sqrt(s)


@_jit
def fit_center(P, radius, c0, iterations):
    """(c, residuals, ok): sum_i (|p_i - c| - radius)^2 minimised over c, in 2 or 3 dimensions."""
    n, dim = P.shape
    c = c0.copy()
    A = np.zeros((dim, dim))
    g = np.zeros(dim)
    step = np.zeros(dim)
    J = np.zeros(dim)
    for _ in range(iterations):
        A[:, :] = 0.0
        g[:] = 0.0
        for i in range(n):
            s = 0.0
            for k in range(dim):
                q = P[i, k] - c[k]
                s += q * q
            nn = max(math.sqrt(s), 1e-9)
            r = nn - radius
            for k in range(dim):
                J[k] = -(P[i, k] - c[k]) / nn
            for k in range(dim):
                g[k] -= r * J[k]
                for m in range(dim):
                    A[k, m] += J[k] * J[m]
        for k in range(dim):
            A[k, k] += 1e-9
        if not _solve_2_3(A, g, step):
            return c, np.zeros(n), False
        if _step(c, step) < 1e-7:
            break
    res = np.empty(n)
    _residuals(P, c, radius, res)
    return c, res, True


@_jit
def fit_distance_on_ray(P, radius, a, s0, iterations):
    """(s, residuals): sum_i (|p_i - s a| - radius)^2 minimised over s (a: a unit direction)."""
    n, dim = P.shape
    s = s0
    for _ in range(iterations):
        jr = 0.0
        jj = 0.0
        for i in range(n):
            nn2 = 0.0
            da = 0.0
            for k in range(dim):
                q = P[i, k] - s * a[k]
                nn2 += q * q
                da += q * a[k]
            nn = max(math.sqrt(nn2), 1e-9)
            J = -da / nn
            jr += J * (nn - radius)
            jj += J * J
        step = -jr / max(jj, 1e-12)
        s += step
        if abs(step) < 1e-7:
            break
    res = np.empty(n)
    c = np.empty(dim)
    for k in range(dim):
        c[k] = s * a[k]
    _residuals(P, c, radius, res)
    return s, res


@_jit
def fit_center_with_silhouette(P, wd, E, sigma_edge_rad, radius, c0, iterations):
    """(c, surface residuals, A, ok): weighted Gauss-Newton on surface points (|p_i - c| -
    radius) * wd_i and on silhouette rays e_j (|c - (c.e_j) e_j| - radius) / (|c| sigma_edge);
    A is the last normal matrix (J^T J + 1e-12 I, the identity without iterations)."""
    n = P.shape[0]
    ne = E.shape[0]
    c = c0.copy()
    A = np.eye(3)
    g = np.zeros(3)
    step = np.zeros(3)
    J = np.zeros(3)
    q = np.zeros(3)
    for _ in range(iterations):
        A[:, :] = 0.0
        g[:] = 0.0
        for i in range(n):
            s = 0.0
            for k in range(3):
                d = P[i, k] - c[k]
                s += d * d
            nn = max(math.sqrt(s), 1e-9)
            r = (nn - radius) * wd[i]
            for k in range(3):
                J[k] = -(P[i, k] - c[k]) * (wd[i] / nn)
            for k in range(3):
                g[k] -= r * J[k]
                for m in range(3):
                    A[k, m] += J[k] * J[m]
        if ne:
            cc = math.sqrt(c[0] * c[0] + c[1] * c[1] + c[2] * c[2])
            we = 1.0 / (max(cc, 1e-6) * sigma_edge_rad)
            for j in range(ne):
                ec = E[j, 0] * c[0] + E[j, 1] * c[1] + E[j, 2] * c[2]
                s = 0.0
                for k in range(3):
                    q[k] = c[k] - ec * E[j, k]
                    s += q[k] * q[k]
                dq = max(math.sqrt(s), 1e-9)
                r = (dq - radius) * we
                for k in range(3):
                    J[k] = q[k] / dq * we
                for k in range(3):
                    g[k] -= r * J[k]
                    for m in range(3):
                        A[k, m] += J[k] * J[m]
        for k in range(3):
            A[k, k] += 1e-12
        if not _solve_2_3(A, g, step):
            return c, np.zeros(n), A, False
        if _step(c, step) < 1e-7:
            break
    res = np.empty(n)
    _residuals(P, c, radius, res)
    return c, res, A, True


@_jit
def _square_has(blob, r, c, px, value):
    """Whether a pixel of the (2 px + 1)^2 square about (r, c), within the image, is ``value``."""
    h, w = blob.shape
    for rr in range(max(r - px, 0), min(r + px + 1, h)):
        for cc in range(max(c - px, 0), min(c + px + 1, w)):
            if blob[rr, cc] == value:
                return True
    return False


@_jit
def blob_points(blob, z, erode_px, depth_min, depth_max, min_depth_pixels, fx, fy, cx, cy):
    """One pass over a blob's crop, as ``detect._measure`` does it in numpy:

    - the interior: the blob eroded by a (2 erode_px + 1)^2 square (pixels beyond the crop count
      as set, as cv2.erode's default border), or the whole blob when fewer than
      ``min_depth_pixels`` pixels survive;
    - its pixels with a valid depth, back-projected (``detect.backproject``, pixel centres), in
      row-major order: ``pts`` (N, 3) and their depths ``zv``;
    - the silhouette axis of the whole blob (``detect.silhouette_axis``).
    Returns (pts, zv, n_interior, axis)."""
    h, w = blob.shape
    inner = np.zeros((h, w), np.bool_)
    n_in = 0
    if erode_px > 0:
        for r in range(h):
            for c in range(w):
                if not blob[r, c]:
                    continue
                if not _square_has(blob, r, c, erode_px, False):
                    inner[r, c] = True
                    n_in += 1
    if erode_px <= 0 or n_in < min_depth_pixels:
        n_in = 0
        for r in range(h):
            for c in range(w):
                inner[r, c] = blob[r, c]
                if blob[r, c]:
                    n_in += 1
    nv = 0
    for r in range(h):
        for c in range(w):
            if inner[r, c] and z[r, c] >= depth_min and z[r, c] <= depth_max:
                nv += 1
    pts = np.empty((nv, 3))
    zv = np.empty(nv)
    k = 0
    m0 = 0.0
    m1 = 0.0
    m2 = 0.0
    for r in range(h):
        for c in range(w):
            if blob[r, c]:
                y = -((c + 0.5) - cx) / fx
                up = -((r + 0.5) - cy) / fy
                nn = math.sqrt(1.0 + y * y + up * up)
                wgt = 1.0 / (nn * nn * nn * nn)          # (ray / |ray|) / |ray|^3
                m0 += wgt
                m1 += y * wgt
                m2 += up * wgt
            if inner[r, c]:
                zz = z[r, c]
                if zz >= depth_min and zz <= depth_max:
                    pts[k, 0] = zz
                    pts[k, 1] = -((c + 0.5) - cx) * zz / fx
                    pts[k, 2] = -((r + 0.5) - cy) * zz / fy
                    zv[k] = zz
                    k += 1
    axis = np.empty(3)
    mn = math.sqrt(m0 * m0 + m1 * m1 + m2 * m2)
    axis[0] = m0 / mn if mn > 0 else 1.0
    axis[1] = m1 / mn if mn > 0 else 0.0
    axis[2] = m2 / mn if mn > 0 else 0.0
    return pts, zv, n_in, axis


@_jit
def percentile(a, q):
    """``detect.percentile`` (np.percentile, linear interpolation) of a 1-d float array."""
    n = a.shape[0]
    if n == 0:
        return math.nan
    s = np.sort(a)
    virtual = (q / 100.0) * (n - 1)
    lo = min(max(int(math.floor(virtual)), 0), n - 1)
    hi = min(lo + 1, n - 1)
    x0 = s[lo]
    x1 = s[hi]
    t = virtual - lo
    d = x1 - x0
    return x1 - d * (1.0 - t) if t >= 0.5 else x0 + d * t


@_jit
def ring_occlusion(blob, z, ring_px, depth_min, depth_max, near):
    """``detect._occlusion``: over the pixels within ``ring_px`` (a square) of the blob and not in
    it, (some valid depth is nearer than ``near``, some depth is not valid)."""
    h, w = blob.shape
    occluded = False
    unknown = False
    for r in range(h):
        for c in range(w):
            if blob[r, c]:
                continue
            if not _square_has(blob, r, c, ring_px, True):
                continue
            zz = z[r, c]
            if zz >= depth_min and zz <= depth_max:
                if zz < near:
                    occluded = True
            else:
                unknown = True
    return occluded, unknown


@_jit
def lookup_labels(rgb, table, out):
    """out[r, c] = table[colour of pixel (r, c)] - 2 (the target index, or -1); False as soon as
    a colour is not in the table yet (0: not classified), out then incomplete."""
    h, w = out.shape
    for r in range(h):
        for c in range(w):
            code = (np.int64(rgb[r, c, 0]) << 16) | (np.int64(rgb[r, c, 1]) << 8) | np.int64(rgb[r, c, 2])
            t = table[code]
            if t == 0:
                return False
            out[r, c] = np.int32(t) - 2
    return True


def warm() -> None:
    """Compile (or load from the cache) every kernel once, on the argument types the detector uses."""
    rng = np.random.default_rng(0)
    P3 = rng.normal(size=(20, 3)) * 0.01 + np.array([2.0, 0.1, 0.0])
    fit_center(P3, 0.1, np.array([2.1, 0.1, 0.0]), 4)
    fit_center(np.ascontiguousarray(P3[:, :2]), 0.177, np.array([2.1, 0.1]), 4)
    fit_distance_on_ray(P3, 0.1, np.array([1.0, 0.0, 0.0]), 2.1, 4)
    fit_center_with_silhouette(P3, np.full(20, 100.0), np.zeros((0, 3)), 1.0, 0.1, np.array([2.1, 0.1, 0.0]), 4)
    fit_center_with_silhouette(P3, np.full(20, 100.0), np.array([[1.0, 0.0, 0.0]]), 0.003, 0.1,
                               np.array([2.1, 0.1, 0.0]), 4)
    blob = np.ones((4, 4), np.bool_)
    z = np.full((4, 4), 2.0)
    _pts, zv, _n, _a = blob_points(blob, z, 1, 0.5, 5.0, 4, 100.0, 100.0, 2.0, 2.0)
    ring_occlusion(blob, z, 2, 0.5, 5.0, percentile(zv, 10.0) - 0.05)
    rgb = np.zeros((2, 2, 3), np.uint8)
    for dtype in (np.int8, np.int16):         # the colour table's two widths (detect._colour_table)
        table = np.zeros(1, dtype)
        table[0] = 1
        lookup_labels(rgb, table, np.empty((2, 2), np.int32))
