"""The detector's compiled kernels (robot_agent.detect_kernels) give the numpy code's answers.

Each fit is run both ways on the same random blobs (surface points of spheres and circles with
noise, silhouette rays, starting points off the centre), and whole rendered frames of a
20-robot field are detected both ways: the same detections and rejections, ranges and
bearings to 1e-9. The numpy code stays the reference, and what runs without numba.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from robot_agent import detect
from robot_agent import detect_kernels as K
from render_util import field_frames

pytestmark = pytest.mark.skipif(not K.AVAILABLE, reason="numba not installed (or MRSLAM_NUMBA=0)")


@pytest.fixture
def numpy_only(monkeypatch):
    """A function running ``f(*args)`` with the kernels switched off."""
    def run(f, *args):
        with monkeypatch.context() as m:
            m.setattr(K, "AVAILABLE", False)
            return f(*args)
    return run


def _cap(rng, c, radius, n, noise):
    towards = -c / np.linalg.norm(c)
    pts = []
    while len(pts) < n:
        d = rng.normal(size=len(c))
        d /= np.linalg.norm(d)
        if d @ towards > 0.3:
            pts.append(c + radius * d)
    return np.asarray(pts) + rng.normal(0.0, noise, (n, len(c)))


@pytest.mark.parametrize("dim", [2, 3])
def test_fit_center(dim, numpy_only):
    rng = np.random.default_rng(dim)
    for _ in range(40):
        c = np.array([rng.uniform(0.8, 4.5), rng.uniform(-1, 1), rng.uniform(-0.2, 0.2)][:dim])
        r = rng.uniform(0.05, 0.3)
        pts = _cap(rng, c, r, int(rng.integers(5, 300)), 0.003)
        c0 = c * rng.uniform(1.0, 1.2)
        it = int(rng.integers(1, 20))
        got, res = detect.fit_center(pts, r, c0, it)
        want, res_w = numpy_only(detect.fit_center, pts, r, c0, it)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)
        np.testing.assert_allclose(res, res_w, rtol=0, atol=1e-9)


def test_fit_distance_on_ray(numpy_only):
    rng = np.random.default_rng(3)
    for _ in range(40):
        c = np.array([rng.uniform(0.8, 4.5), rng.uniform(-1, 1), rng.uniform(-0.2, 0.2)])
        r = rng.uniform(0.05, 0.3)
        pts = _cap(rng, c, r, int(rng.integers(5, 300)), 0.003)
        a = c / np.linalg.norm(c) + rng.normal(0, 0.002, 3)
        a /= np.linalg.norm(a)
        s0 = float(np.linalg.norm(c)) * rng.uniform(0.9, 1.1)
        s, res = detect.fit_distance_on_ray(pts, r, a, s0, 8)
        s_w, res_w = numpy_only(detect.fit_distance_on_ray, pts, r, a, s0, 8)
        assert isinstance(s, float) and math.isclose(s, s_w, abs_tol=1e-9)
        np.testing.assert_allclose(res, res_w, rtol=0, atol=1e-9)


def test_fit_center_with_silhouette(numpy_only):
    rng = np.random.default_rng(4)
    for k in range(40):
        c = np.array([rng.uniform(0.8, 4.5), rng.uniform(-1, 1), rng.uniform(-0.2, 0.2)])
        r = rng.uniform(0.05, 0.3)
        pts = _cap(rng, c, r, int(rng.integers(5, 200)), 0.003)
        sd = np.maximum(0.005 * pts[:, 0] ** 2 / 4.0, 0.003)
        # rays tangent to the sphere (half of the outline, or none: the depth-only fit)
        e = []
        if k % 3:
            axis = c / np.linalg.norm(c)
            half = math.asin(r / np.linalg.norm(c))
            side = np.cross(axis, [0.0, 0.0, 1.0])
            side /= np.linalg.norm(side)
            up = np.cross(side, axis)
            for phi in np.linspace(0, math.pi, 12):
                d = math.cos(half) * axis + math.sin(half) * (math.cos(phi) * side + math.sin(phi) * up)
                e.append(d / np.linalg.norm(d))
        E = np.asarray(e).reshape(-1, 3)
        c0 = c * rng.uniform(1.0, 1.1)
        got = detect.fit_center_with_silhouette(pts, sd, E, 0.5 / 147.3, r, c0, 16)
        want = numpy_only(detect.fit_center_with_silhouette, pts, sd, E, 0.5 / 147.3, r, c0, 16)
        for g, w in zip(got, want):
            np.testing.assert_allclose(g, w, rtol=1e-9, atol=1e-12)


def test_unsolvable_systems_raise_as_the_numpy_code_does(numpy_only):
    bad = np.array([[2.0, 0.0, 0.0], [2.1, np.nan, 0.0], [2.0, 0.1, 0.05]])    # a NaN: no finite system
    c0 = np.array([2.2, 0.0, 0.0])
    for f, args in ((detect.fit_center, (bad, 0.1, c0, 4)),
                    (detect.fit_center, (np.ascontiguousarray(bad[:, :2]), 0.1, c0[:2], 4)),
                    (detect.fit_center_with_silhouette, (bad, np.ones(3), np.zeros((0, 3)), 1.0, 0.1, c0, 4))):
        with pytest.raises(np.linalg.LinAlgError):
            numpy_only(f, *args)
        with pytest.raises(np.linalg.LinAlgError):
            f(*args)


def test_rendered_field_frames_detect_the_same(tmp_path, numpy_only):
    cfg, frames, (fx, fy, cx, cy) = field_frames(tmp_path, 80)
    dcfg = detect.DetectorConfig.from_camera(cfg.sensors.camera)
    seen = occluded = 0
    for f in frames:
        targets = detect.targets_from_fleet(cfg, f.name)
        rgb = np.frombuffer(f.rgb, np.uint8).reshape(120, 160, 3)
        a = detect.detect_all(rgb, f.depth, fx, fy, cx, cy, targets, dcfg)
        b = numpy_only(detect.detect_all, rgb, f.depth, fx, fy, cx, cy, targets, dcfg)
        assert [(d.id, d.robot, d.pixels, d.depth_pixels, d.occluded) for d in a.detections] == \
               [(d.id, d.robot, d.pixels, d.depth_pixels, d.occluded) for d in b.detections]
        for x, y in zip(a.detections, b.detections):
            assert math.isclose(x.range_m, y.range_m, abs_tol=1e-9) and math.isclose(x.bearing_rad, y.bearing_rad, abs_tol=1e-9)
        assert [(r.key, r.reason, r.pixels) for r in a.rejections] == [(r.key, r.reason, r.pixels) for r in b.rejections]
        seen += len(a.detections)
        occluded += sum(d.occluded for d in a.detections)
    assert seen >= 100 and occluded >= 5       # both fits of a ball and the band fit were exercised


def _random_blob(rng, h=14, w=17):
    """A blob (an ellipse, sometimes a thin one) on a crop with NaN, inf and out-of-range depths."""
    rr, cc = np.mgrid[0:h, 0:w]
    a, b = rng.uniform(1.0, 6.0), rng.uniform(0.6, 6.0)
    r0, c0 = rng.uniform(0, h), rng.uniform(0, w)
    blob = ((rr - r0) / a) ** 2 + ((cc - c0) / b) ** 2 <= 1.0
    z = rng.uniform(0.3, 5.5, (h, w))
    bad = rng.random((h, w))
    z[bad < 0.05] = np.nan
    z[(bad >= 0.05) & (bad < 0.08)] = np.inf
    return blob, z


def test_blob_points_ring_and_percentile_match_the_numpy_steps():
    rng = np.random.default_rng(4)
    cfg = detect.DetectorConfig()
    fx = fy = 138.6
    kernel = np.ones((2 * cfg.erode_px + 1,) * 2, np.uint8)
    tested = 0
    for _ in range(300):
        blob, z = _random_blob(rng)
        if not blob.any():
            continue
        cx, cy = rng.uniform(-40, 40), rng.uniform(-30, 30)
        pts, zv, n_in, axis = K.blob_points(blob, z, cfg.erode_px, cfg.depth_min_m, cfg.depth_max_m,
                                            cfg.min_depth_pixels, fx, fy, cx, cy)
        interior = detect.cv2.erode(blob.astype(np.uint8), kernel).astype(bool)
        if int(interior.sum()) < cfg.min_depth_pixels:
            interior = blob
        zi = z[interior]
        valid = (zi >= cfg.depth_min_m) & (zi <= cfg.depth_max_m)
        rows, cols = np.nonzero(interior)
        ref = detect.backproject(cols[valid] + 0.5, rows[valid] + 0.5, zi[valid], fx, fy, cx, cy)
        assert n_in == int(interior.sum())
        assert np.array_equal(zv, zi[valid])
        assert np.allclose(pts, ref, rtol=1e-12, atol=1e-12)
        ra, ca = np.nonzero(blob)
        assert np.allclose(axis, detect.silhouette_axis(ca + 0.5, ra + 0.5, fx, fy, cx, cy), atol=1e-12)
        if len(zv):
            assert K.percentile(zv, 10.0) == pytest.approx(detect.percentile(zv, 10.0), abs=1e-12)
            assert K.percentile(zv, 10.0) == pytest.approx(np.percentile(zv, 10.0), abs=1e-12)
            near = detect.percentile(zv, 10.0) - cfg.occlusion_margin_m
            got = K.ring_occlusion(blob, z, cfg.occlusion_ring_px, cfg.depth_min_m, cfg.depth_max_m, near)
            assert got == detect._occlusion(blob, np.nan_to_num(z, nan=0.0, posinf=0.0, neginf=0.0), zv, cfg)
            tested += 1
    assert tested > 200
