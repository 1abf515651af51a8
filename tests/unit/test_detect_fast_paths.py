"""The detector's fast paths give the same answers as the plain computation.

``segment`` classifies each distinct colour once and keeps it in a table; ``detect_all``
finds each target's components on the crop of its pixels and measures a blob on a crop
around it. Here both are checked against the straightforward version (every pixel
classified, components and measurement on the whole image) on rendered frames: a field of
20 robots and 40 landmarks, and a scene where one colour shows as several blobs.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from robot_agent import detect
from render_util import Scene, field_frames


def _reference(rgb, depth, fx, fy, cx, cy, targets, cfg) -> detect.DetectResult:
    """detect_all without tables or crops."""
    a = np.asarray(rgb, dtype=np.uint8)
    codes = ((a[..., 0].astype(np.uint32) << 16) | (a[..., 1].astype(np.uint32) << 8) | a[..., 2]).ravel()
    t_pts, tols = detect._target_table(tuple(targets), cfg)
    labels = detect._classify(codes, t_pts, tols, cfg).reshape(a.shape[:2])
    h, w = labels.shape
    z_all = np.nan_to_num(depth.astype(np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (2 * cfg.erode_px + 1, 2 * cfg.erode_px + 1))
    out = detect.DetectResult()
    for k, t in enumerate(targets):
        mask = (labels == k).astype(np.uint8)
        if not mask.any():
            continue
        n, comp, stats, cents = cv2.connectedComponentsWithStats(mask, connectivity=8)
        j = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
        x0, y0, bw, bh, area = (int(q) for q in stats[j])
        det = detect._measure(t, comp == j, area, (x0, y0, bw, bh), cents[j], z_all, (h, w), fx, fy, cx, cy,
                              kernel, cfg)
        (out.rejections.append(detect.Rejection(t.key, det, area)) if isinstance(det, str)
         else out.detections.append(det))
    return out


def _same(a: detect.DetectResult, b: detect.DetectResult) -> None:
    key = lambda d: d.id if d.id is not None else d.robot  # noqa: E731
    da, db = sorted(a.detections, key=lambda d: str(key(d))), sorted(b.detections, key=lambda d: str(key(d)))
    assert [key(d) for d in da] == [key(d) for d in db]
    for x, y in zip(da, db):
        assert (x.pixels, x.depth_pixels, x.occluded) == (y.pixels, y.depth_pixels, y.occluded)
        assert math.isclose(x.range_m, y.range_m, abs_tol=1e-9) and math.isclose(x.bearing_rad, y.bearing_rad, abs_tol=1e-9)
        assert math.isclose(x.u, y.u, abs_tol=1e-9) and math.isclose(x.v, y.v, abs_tol=1e-9)
    assert sorted((r.key, r.reason, r.pixels) for r in a.rejections) == sorted((r.key, r.reason, r.pixels) for r in b.rejections)


def test_field_frames_match_the_plain_computation(tmp_path, capsys):
    cfg, frames, (fx, fy, cx, cy) = field_frames(tmp_path, 60)
    dcfg = detect.DetectorConfig.from_camera(cfg.sensors.camera)
    seen = 0
    for f in frames:
        targets = detect.targets_from_fleet(cfg, f.name)
        rgb = np.frombuffer(f.rgb, np.uint8).reshape(120, 160, 3)
        fast = detect.detect_all(rgb, f.depth, fx, fy, cx, cy, targets, dcfg)
        _same(fast, _reference(rgb, f.depth, fx, fy, cx, cy, targets, dcfg))
        seen += len(fast.detections)
    assert seen >= 100


def test_one_colour_in_several_blobs():
    red = (0.85, 0.0, 0.0)
    targets = [detect.Target.landmark(1, red), detect.Target.landmark(2, (0.0, 0.0, 0.85))]
    cfg = detect.DetectorConfig()
    with Scene() as s:
        s.add_ball((2.0, 0.6), red)          # the same colour three times: the largest blob counts
        s.add_ball((1.2, -0.3), red)
        s.add_ball((4.0, -0.3), red)
        s.add_ball((2.5, 0.1), (0.0, 0.0, 0.85))
        rgb, depth, K = s.render(rng=np.random.default_rng(2))
    labels = detect.segment(rgb, targets, cfg)
    n, *_ = cv2.connectedComponentsWithStats((labels == 0).astype(np.uint8), connectivity=8)
    assert n - 1 == 3
    fast = detect.detect_all(rgb, depth, K.fx, K.fy, K.cx, K.cy, targets, cfg)
    _same(fast, _reference(rgb, depth, K.fx, K.fy, K.cx, K.cy, targets, cfg))
    (ball,) = [d for d in fast.detections if d.id == 1]
    assert math.isclose(ball.range_m, math.hypot(1.2, -0.3), abs_tol=0.03)
