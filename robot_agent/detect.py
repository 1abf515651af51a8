"""Landmark and robot-marker perception from one RGB-D frame (pure: numpy + OpenCV, no I/O).

What it does, per target (a landmark ball or another robot's coloured band):

1. Colour segmentation in HSV. Each colour is a point in the hue-saturation disk,
   saturation * (cos hue, sin hue) (``chroma``): brightness does not move it (pybullet's
   TinyRenderer shades with a light, so brightness varies; hue and saturation do not) and
   red's hue wrap at 0/360 deg is continuous. Every chromatic pixel (saturation >=
   ``min_saturation``, value >= ``min_value``) goes to the nearest target in that disk if it
   lies within the target's tolerance (``chroma_tol``, narrowed to half the distance to the
   nearest other target and to the grey centre). So two markers of one hue but different
   saturation (the fleet's default marker colours include such pairs) are told apart.
   Achromatic targets (white, grey, black: saturation < 0.35) and targets that differ only
   in brightness cannot be detected by colour: ``check_targets`` raises ``DetectError``.
2. Connected components (``cv2.connectedComponentsWithStats``, 8-connected); the largest
   blob of each target is kept. It is rejected when it has fewer than ``min_pixels`` pixels,
   when its bounding box comes within ``border_margin_px`` of the image border (clipped: the
   visible part is not the whole object), when too few of its interior pixels have a valid
   depth, when its fitted centre lies outside the sensor's depth range, when the fit leaves
   large residuals, when it is too occluded to pin its centre down, or when the blob is much
   larger than the target's known size at the fitted range (something else of that colour).
   ``detect_all`` also returns these rejections with their reasons.
3. Geometry. The blob mask is eroded (edge pixels mix foreground and background depth on
   real sensors) and the valid interior depths are back-projected with the intrinsics
   (``backproject``). The target's centre is then fitted with its radius known:
   - a ball whose outline borders nothing nearer (not occluded): the silhouette of a sphere
     is a circular cone about the ray to its centre, so the direction is the solid-angle
     weighted mean of the blob's pixel rays (``silhouette_axis``, sub-pixel), and only the
     distance along it is fitted to the surface points (``fit_distance_on_ray``);
   - a partly occluded ball (a nearer depth just outside the blob, or a silhouette that
     disagrees with the depth-only centre: an occluder nearer than depth_min_m has no depth):
     the centre is fitted to the visible surface points and to the free part of the outline
     (rays tangent to the sphere) by weighted Gauss-Newton (``fit_center_with_silhouette``);
     if the fitted centre is still uncertain (> ``max_center_sigma_m``) the blob is
     rejected ("occluded") rather than given a wrong range;
   - a robot's band: a circle of the body radius (0.177 m) in the ground plane through the
     band's points (``fit_center``, 2-D); rejected ("occluded") when the visible arc spans
     less than ``min_band_arc_deg`` of the circle.
   Outliers (beyond 3 robust sigmas of the residual) are dropped and the fit repeated. The
   visible surface being nearer than the centre is thus accounted for exactly.
4. Output: ``range_m`` is the horizontal (ground-plane) distance from the camera/robot
   centre to the target's centre (the vertical offset between camera and ball height is
   removed: the SEIF measurement model is planar), ``bearing_rad`` its azimuth in the robot
   frame (CCW positive, 0 straight ahead).

Camera conventions: fx = fy = (W/2)/tan(hfov/2), cx = W/2, cy = H/2, pixel column i has its
centre at u = i + 0.5; a robot-frame point (forward x, left y, up z relative to the camera)
projects to u = cx - fx*y/x, v = cy - fy*z/x. ``depth`` is Z-depth (along the optical axis)
in metres, 0.0 where invalid.

Measured error (tests/unit/test_detect.py, on images rendered by the simulator's own camera,
sim_server.camera.RgbdCamera, at 160x120, hfov 57 deg, depth noise sigma 0.005 m * z^2 / 4 m^2,
all seeded):

    balls (radius 0.10 m), 240 in 60 frames, ranges 0.8-4.5 m, bearings across the FOV:
      range   bias +0.0046 m, sigma 0.0027 m, max |error| 0.016 m
      bearing bias +0.0000 rad, sigma 0.0006 rad, max |error| 0.0017 rad
      beyond 3.5 m: range sigma 0.004 m, bearing sigma 0.0008 rad
    balls and robot bands partly hidden by a board (80 random layouts each, some boards
    nearer than depth_min_m): every detection within 0.016 m and 0.005 rad; the rest rejected
    robot bands (body radius 0.177 m), 80 positions 0.8-4.5 m:
      range   bias +0.0022 m, sigma 0.0028 m, max |error| 0.014 m
      bearing bias -0.0000 rad, sigma 0.0009 rad, max |error| 0.0038 rad
    in the simulator (tests/unit/test_sim_perception.py, five robots spinning, 348 detections):
      range max |error| 0.018 m, bearing max |error| 0.0048 rad, bearing bias below 0.0002 rad

The +5 mm range bias is the renderer's: pybullet tessellates a sphere so that its surface
lies about 5 % of the radius inside the true sphere (measured: +2.4 mm for r = 0.05 m,
+16 mm for r = 0.3 m at 2 m). Recommended SEIF measurement noise Q (covers the worst case
above with margin, and the renderer bias): range_sigma_m = 0.02, bearing_sigma_rad = 0.01;
the schema defaults (0.05 m, 0.02 rad) are safe but pessimistic.

Renderer quirk: TinyRenderer samples column i at u = i and row j at v = j + 1, half a pixel
off the convention; sim_server.camera shifts its projection matrix to correct this. An
image rendered without the correction gives bearings biased by -0.5 / fx = -0.0034 rad at
160x120 (measured through sim_server.camera as of this commit: bias -0.0032 rad).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Iterable, Sequence

import cv2
import numpy as np

from fleetlib import msgs
from fleetlib.constants import ROBOT_RADIUS_M
from fleetlib.errors import AgentError

from . import detect_kernels as _k

ROBOT_BODY_RADIUS_M = ROBOT_RADIUS_M
MIN_TARGET_SATURATION = 0.35
MIN_CHROMA_SEPARATION = 0.1         # targets closer than this in the hue-saturation disk are ambiguous


class DetectError(AgentError, ValueError):
    """Bad input to the detector (image shapes, unsupported or ambiguous target colours)."""


@dataclass(frozen=True)
class DetectorConfig:
    min_pixels: int = 12               # smaller blobs are rejected (too far or too occluded)
    border_margin_px: int = 1          # blobs whose bounding box comes this close to the border are clipped
    depth_min_m: float = 0.5           # the sensor's depth range (CameraCfg.depth_min_m / depth_max_m)
    depth_max_m: float = 5.0
    chroma_tol: float = 0.25           # max hue-saturation disk distance of a pixel to its target
                                       # (0.25: ~14 deg of hue at full saturation, or 0.25 of saturation)
    min_saturation: float = 0.25       # pixels below are achromatic (walls, ground, sky)
    min_value: float = 0.08            # pixels darker than this have no reliable hue
    erode_px: int = 1                  # erosion radius of the blob mask before ranging
    min_depth_pixels: int = 4          # valid interior depths needed for a fit
    min_valid_fraction: float = 0.5    # ... and as a fraction of the interior pixels
    max_fit_rms_m: float = 0.05        # reject fits whose RMS surface residual exceeds this
    max_size_ratio: float = 1.6        # reject blobs this much larger than the target at its range
    fit_iterations: int = 8
    occlusion_ring_px: int = 2         # pixels around a blob searched for a nearer occluder ...
    occlusion_margin_m: float = 0.05   # ... nearer than the blob's near surface by this much
    depth_noise_m: float = 0.005       # per-pixel depth sigma at 2 m (scaled by z^2 / 4 m^2), as CameraCfg
    depth_floor_m: float = 0.003       # ... never below this (renderer and quantisation error)
    edge_sigma_px: float = 0.5         # silhouette position sigma (pixel quantisation)
    max_center_sigma_m: float = 0.03   # occluded balls whose fitted centre is this uncertain are rejected
    min_band_arc_deg: float = 90.0     # robot bands must show this much of their circle (180+ when whole)

    @classmethod
    def from_camera(cls, camera: object, **overrides: object) -> "DetectorConfig":
        """A config with the depth range of a camera config (``fleetlib.config.CameraCfg``)."""
        kw: dict[str, object] = {"depth_min_m": float(camera.depth_min_m),  # type: ignore[attr-defined]
                                 "depth_max_m": float(camera.depth_max_m),  # type: ignore[attr-defined]
                                 "depth_noise_m": float(camera.depth_noise_m)}  # type: ignore[attr-defined]
        kw.update(overrides)
        return cls(**kw)  # type: ignore[arg-type]


@dataclass(frozen=True)
class Target:
    """Something to look for: a landmark ball (``id``) or a robot's band (``robot``)."""

    color: tuple[float, float, float]  # RGB in [0, 1]
    id: int | None = None
    robot: str | None = None
    radius_m: float = 0.10             # ball radius, or the robot body radius for a band
    shape: str = "sphere"              # "sphere" (ball) | "cylinder" (vertical, a robot's band)

    @staticmethod
    def landmark(id: int, color: Sequence[float], radius_m: float = 0.10) -> "Target":
        return Target(color=_rgb3(color), id=int(id), radius_m=float(radius_m), shape="sphere")

    @staticmethod
    def robot_band(name: str, color: Sequence[float],
                   body_radius_m: float = ROBOT_BODY_RADIUS_M) -> "Target":
        return Target(color=_rgb3(color), robot=str(name), radius_m=float(body_radius_m),
                      shape="cylinder")

    @property
    def key(self) -> str:
        return f"robot:{self.robot}" if self.robot is not None else f"id:{self.id}"


@dataclass(frozen=True)
class Detection:
    range_m: float                     # horizontal distance, camera/robot centre -> target centre
    bearing_rad: float                 # azimuth in the robot frame, CCW positive
    pixels: int                        # blob size (before erosion)
    id: int | None = None
    robot: str | None = None
    u: float = 0.0                     # blob centroid (pixel coordinates, u right, v down)
    v: float = 0.0
    depth_pixels: int = 0              # interior pixels used by the fit
    fit_rms_m: float = 0.0             # RMS residual of the surface points to the fitted shape
    center_m: tuple[float, float, float] = (0.0, 0.0, 0.0)  # fitted centre, robot frame (x fwd, y left, z up)
    occluded: bool = False             # something nearer borders the blob (ranged from the visible surface only)

    def to_msg(self) -> msgs.Detection:
        return msgs.Detection(range=float(self.range_m), bearing=float(self.bearing_rad),
                              id=self.id, robot=self.robot, pixels=int(self.pixels))


@dataclass(frozen=True)
class Rejection:
    key: str                           # Target.key
    reason: str                        # "too_small" | "clipped" | "no_depth" | "occluded" | "bad_fit" | "out_of_range" | "too_large"
    pixels: int


@dataclass
class DetectResult:
    detections: list[Detection] = field(default_factory=list)
    rejections: list[Rejection] = field(default_factory=list)


# --------------------------------------------------------------------------------------
# helpers (pure)
# --------------------------------------------------------------------------------------
def _rgb3(color: Sequence[float]) -> tuple[float, float, float]:
    c = tuple(float(x) for x in color)
    if len(c) != 3 or not all(0.0 <= x <= 1.0 for x in c):
        raise DetectError(f"colour must be 3 values in [0, 1], got {list(color)}")
    return c  # type: ignore[return-value]


def rgb_to_hsv(rgb: np.ndarray) -> np.ndarray:
    """HSV of uint8 RGB (..., 3): hue in degrees [0, 360), saturation and value in [0, 1]."""
    a = np.asarray(rgb)
    flat = a.reshape(-1, 1, 3).astype(np.float32) / 255.0
    return cv2.cvtColor(flat, cv2.COLOR_RGB2HSV).reshape(a.shape)


def color_hsv(color: Sequence[float]) -> tuple[float, float, float]:
    """HSV of one RGB colour in [0, 1]: (hue deg, saturation, value)."""
    c = np.asarray(_rgb3(color), dtype=np.float32).reshape(1, 1, 3)
    h, s, v = cv2.cvtColor(c, cv2.COLOR_RGB2HSV).reshape(3)
    return float(h) % 360.0, float(s), float(v)


def hue_distance_deg(h1: np.ndarray | float, h2: np.ndarray | float) -> np.ndarray:
    """Circular distance between hues in degrees, in [0, 180] (359 and 1 are 2 apart)."""
    d = np.abs(np.asarray(h1, dtype=np.float64) - np.asarray(h2, dtype=np.float64)) % 360.0
    return np.minimum(d, 360.0 - d)


def median(a: np.ndarray) -> float:
    """``np.median`` of an array (the same value), by one partition: the detector takes
    several medians of a few hundred values per blob, where np.median's overhead dominates."""
    a = np.asarray(a, dtype=np.float64).reshape(-1)
    n = a.size
    if n == 0:
        return math.nan
    k = n // 2
    if n % 2:
        return float(np.partition(a, k)[k])
    p = np.partition(a, (k - 1, k))
    return float((p[k - 1] + p[k]) / 2.0)


def percentile(a: np.ndarray, q: float) -> float:
    """``np.percentile(a, q)`` (linear interpolation, the same value) by one partition."""
    a = np.asarray(a, dtype=np.float64).reshape(-1)
    n = a.size
    if n == 0:
        return math.nan
    virtual = (q / 100.0) * (n - 1)
    lo = min(max(int(math.floor(virtual)), 0), n - 1)
    hi = min(lo + 1, n - 1)
    p = np.partition(a, (lo, hi)) if hi != lo else np.partition(a, lo)
    x0, x1, t = float(p[lo]), float(p[hi]), virtual - lo
    d = x1 - x0
    return x1 - d * (1.0 - t) if t >= 0.5 else x0 + d * t


def _row_norms(d: np.ndarray) -> np.ndarray:
    return np.sqrt(np.einsum("ij,ij->i", d, d))


def _solve_small(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """A^-1 b for the 2x2 and 3x3 normal equations of the fits (Cramer's rule: np.linalg.solve
    costs tens of microseconds per call at this size); LinAlgError when A is singular."""
    if A.shape == (2, 2):
        a, c, d, e = float(A[0, 0]), float(A[0, 1]), float(A[1, 0]), float(A[1, 1])
        det = a * e - c * d
        if det == 0.0 or not math.isfinite(det):
            raise np.linalg.LinAlgError("singular 2x2 system")
        b0, b1 = float(b[0]), float(b[1])
        return np.array([(e * b0 - c * b1) / det, (a * b1 - d * b0) / det])
    if A.shape == (3, 3):
        (a, b_, c), (d, e, f), (g, h, i) = A.tolist()
        co = (e * i - f * h, f * g - d * i, d * h - e * g)
        det = a * co[0] + b_ * co[1] + c * co[2]
        if det == 0.0 or not math.isfinite(det):
            raise np.linalg.LinAlgError("singular 3x3 system")
        inv = np.array([[co[0], c * h - b_ * i, b_ * f - c * e],
                        [co[1], a * i - c * g, c * d - a * f],
                        [co[2], b_ * g - a * h, a * e - b_ * d]]) / det
        return inv @ b
    return np.linalg.solve(A, b)


def backproject(u: np.ndarray, v: np.ndarray, z: np.ndarray,
                fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """Pixel coordinates (u, v) with Z-depth z -> (N, 3) robot-frame points (x fwd, y left, z up).

    Inverse of u = cx - fx*y/x, v = cy - fy*z/x with x = z-depth.
    """
    z = np.asarray(z, dtype=np.float64)
    x = z
    y = -(np.asarray(u, dtype=np.float64) - cx) * z / fx
    up = -(np.asarray(v, dtype=np.float64) - cy) * z / fy
    return np.stack([x, y, up], axis=-1)


def pixel_bearing(u: float, fx: float, cx: float) -> float:
    """Bearing (CCW positive) of the ray through image column coordinate u."""
    return math.atan2(-(u - cx), fx)


def fit_center(points: np.ndarray, radius: float, c0: np.ndarray,
               iterations: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Centre c of a sphere/circle of known radius through surface points (Gauss-Newton).

    Minimises sum_i (|p_i - c| - radius)^2 over c (any dimension); returns (c, residuals).
    Compiled (robot_agent.detect_kernels) in 2 and 3 dimensions when numba is available.
    """
    P = np.asarray(points, dtype=np.float64)
    c = np.asarray(c0, dtype=np.float64).copy()
    if _k.AVAILABLE and P.ndim == 2 and P.shape[1] in (2, 3) and c.shape == (P.shape[1],):
        c, res, ok = _k.fit_center(np.ascontiguousarray(P), float(radius), c, int(iterations))
        if not ok:
            raise np.linalg.LinAlgError(f"singular {len(c)}x{len(c)} system")
        return c, res
    damp = 1e-9 * np.eye(len(c))
    for _ in range(iterations):
        d = P - c
        n = np.maximum(_row_norms(d), 1e-9)
        res = n - radius                      # r_i = |p_i - c| - radius
        J = -d / n[:, None]                   # dr_i/dc = -(p_i - c)/|p_i - c|
        step = _solve_small(J.T @ J + damp, -(res @ J))
        c = c + step
        if math.sqrt(float(step @ step)) < 1e-7:
            break
    res = _row_norms(P - c) - radius
    return c, res


def fit_distance_on_ray(points: np.ndarray, radius: float, a: np.ndarray, s0: float,
                        iterations: int = 8) -> tuple[float, np.ndarray]:
    """Distance s of a sphere's centre c = s * a along the known unit direction a (Gauss-Newton).

    Minimises sum_i (|p_i - s a| - radius)^2 over s; returns (s, residuals).
    """
    P = np.asarray(points, dtype=np.float64)
    a = np.asarray(a, dtype=np.float64)
    s = float(s0)
    if _k.AVAILABLE and P.ndim == 2 and a.shape == (P.shape[1],):
        s, res = _k.fit_distance_on_ray(np.ascontiguousarray(P), float(radius), np.ascontiguousarray(a), s,
                                        int(iterations))
        return float(s), res
    for _ in range(iterations):
        d = P - s * a
        n = np.maximum(_row_norms(d), 1e-9)
        res = n - radius                      # r_i = |p_i - s a| - radius
        J = -(d @ a) / n                      # dr_i/ds = -(p_i - s a) . a / |p_i - s a|
        step = -float(J @ res) / max(float(J @ J), 1e-12)
        s += step
        if abs(step) < 1e-7:
            break
    return s, _row_norms(P - s * a) - radius


def silhouette_axis(u: np.ndarray, v: np.ndarray, fx: float, fy: float, cx: float,
                    cy: float) -> np.ndarray:
    """Unit direction (robot frame) of the axis of the viewing cone through pixels (u, v).

    A sphere's silhouette is a circular cone about the ray to its centre, so the mean of its
    pixels' unit rays, each weighted by the pixel's solid angle (proportional to cos^3 of its
    angle to the optical axis), points at the centre (sub-pixel, no perspective bias).
    """
    rays = backproject(u, v, np.ones(np.shape(u)), fx, fy, cx, cy)     # (1, y, z) per pixel
    norm = _row_norms(rays)
    w = 1.0 / norm ** 3                       # solid angle of a pixel ~ cos^3(theta)
    m = (rays / norm[:, None] * w[:, None]).sum(axis=0)
    return m / np.linalg.norm(m)


def fit_center_with_silhouette(points: np.ndarray, sigma_d: np.ndarray, edge_rays: np.ndarray,
                               sigma_edge_rad: float, radius: float, c0: np.ndarray,
                               iterations: int = 16) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centre c of a sphere of known radius from surface points and silhouette rays.

    Weighted Gauss-Newton on two kinds of residual:
      surface point p_i:  (|p_i - c| - radius) / sigma_d_i
      silhouette ray e_j (unit, tangent to the sphere):  (|c - (c.e_j) e_j| - radius) / (|c| sigma_edge_rad)
    Returns (c, surface residuals in metres, 3x3 covariance of c).
    """
    P = np.asarray(points, dtype=np.float64)
    E = np.asarray(edge_rays, dtype=np.float64).reshape(-1, 3)
    wd = 1.0 / np.asarray(sigma_d, dtype=np.float64)
    c = np.asarray(c0, dtype=np.float64).copy()
    if _k.AVAILABLE and P.ndim == 2 and P.shape[1] == 3:
        c, res, A, ok = _k.fit_center_with_silhouette(np.ascontiguousarray(P), np.ascontiguousarray(wd),
                                                      np.ascontiguousarray(E), float(sigma_edge_rad),
                                                      float(radius), c, int(iterations))
        if not ok:
            raise np.linalg.LinAlgError("singular 3x3 system")
        try:
            cov = np.linalg.inv(A)
        except np.linalg.LinAlgError:
            cov = np.full((3, 3), np.inf)
        return c, res, cov
    A = np.eye(3)
    damp = 1e-12 * np.eye(3)
    for _ in range(iterations):
        d = P - c
        n = np.maximum(_row_norms(d), 1e-9)
        r_d = (n - radius) * wd
        J = -d * (wd / n)[:, None]                      # d|p - c|/dc = -(p - c)/|p - c|
        res = r_d
        if len(E):
            q = c[None, :] - (E @ c)[:, None] * E       # perpendicular from each ray to c
            dq = np.maximum(_row_norms(q), 1e-9)
            we = 1.0 / (max(math.sqrt(float(c @ c)), 1e-6) * sigma_edge_rad)
            J = np.vstack([J, q / dq[:, None] * we])    # d|q|/dc = q/|q| (q is normal to e)
            res = np.concatenate([r_d, (dq - radius) * we])
        A = J.T @ J + damp
        step = _solve_small(A, -(res @ J))
        c = c + step
        if math.sqrt(float(step @ step)) < 1e-7:
            break
    try:
        cov = np.linalg.inv(A)
    except np.linalg.LinAlgError:
        cov = np.full((3, 3), np.inf)
    return c, _row_norms(P - c) - radius, cov


def _free_edge_rays(blob: np.ndarray, z_all: np.ndarray, z_blob: np.ndarray, fx: float, fy: float,
                    cx: float, cy: float, cfg: DetectorConfig,
                    invalid_occludes: bool = False) -> np.ndarray:
    """Unit rays through the blob's outline where it borders something farther (not an occluder).

    With ``invalid_occludes``, neighbours without a valid depth (too near or too far) count as
    possible occluders too.

    Each ray passes through the midpoint between a blob pixel and its outside 4-neighbour, so
    it lies on the silhouette to within half a pixel.
    """
    h, w = blob.shape
    near = percentile(z_blob, 10.0) - cfg.occlusion_margin_m
    us, vs = [], []
    rows, cols = np.nonzero(blob)
    for dr, dc in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        r2, c2 = rows + dr, cols + dc
        inside = (r2 >= 0) & (r2 < h) & (c2 >= 0) & (c2 < w)
        r2, c2, r1, c1 = r2[inside], c2[inside], rows[inside], cols[inside]
        out = ~blob[r2, c2]
        zn = z_all[r2[out], c2[out]]
        occluder = _occludes(zn, near, cfg, invalid_occludes)
        # Pixels 2 away as well: an occluder behind a one-pixel gap still hides the edge.
        r3, c3 = np.clip(r2[out] + dr, 0, h - 1), np.clip(c2[out] + dc, 0, w - 1)
        z3 = z_all[r3, c3]
        occluder |= _occludes(z3, near, cfg, invalid_occludes)
        free = ~occluder
        us.append((c1[out][free] + c2[out][free]) / 2.0 + 0.5)
        vs.append((r1[out][free] + r2[out][free]) / 2.0 + 0.5)
    u = np.concatenate(us)
    v = np.concatenate(vs)
    rays = backproject(u, v, np.ones(u.shape), fx, fy, cx, cy)
    return rays / np.linalg.norm(rays, axis=1, keepdims=True)


def _occludes(z: np.ndarray, near: float, cfg: DetectorConfig, invalid_occludes: bool) -> np.ndarray:
    valid = (z >= cfg.depth_min_m) & (z <= cfg.depth_max_m)
    return (valid & (z < near)) | (~valid if invalid_occludes else False)


def _inliers(res: np.ndarray) -> np.ndarray:
    """Residuals within 3 robust sigmas (and at least 1 cm) of their median."""
    med = median(res)
    mad = 1.4826 * median(np.abs(res - med))
    return np.abs(res - med) <= max(3.0 * mad, 0.01)


def _occlusion(blob: np.ndarray, z_all: np.ndarray, z_blob: np.ndarray,
               cfg: DetectorConfig) -> tuple[bool, bool]:
    """(a pixel just outside the blob is nearer than the blob: something hides part of it,
    some pixel just outside has no valid depth: something nearer than depth_min_m may hide
    part of it unseen)."""
    k = 2 * cfg.occlusion_ring_px + 1
    ring = cv2.dilate(blob.astype(np.uint8), np.ones((k, k), np.uint8)).astype(bool) & ~blob
    zr = z_all[ring]
    ok = (zr >= cfg.depth_min_m) & (zr <= cfg.depth_max_m)
    unknown = not bool(ok.all())
    zr = zr[ok]
    if zr.size == 0:
        return False, unknown
    near = percentile(z_blob, 10.0) - cfg.occlusion_margin_m
    return bool((zr < near).any()), unknown


def chroma(hue_deg: np.ndarray | float, saturation: np.ndarray | float) -> np.ndarray:
    """A colour's point in the hue-saturation disk: saturation * (cos hue, sin hue), shape (..., 2).

    Brightness (shading) does not move it; red's hue wrap (359 deg next to 1 deg) is continuous.
    """
    h = np.radians(np.asarray(hue_deg, dtype=np.float64))
    s = np.asarray(saturation, dtype=np.float64)
    return np.stack([s * np.cos(h), s * np.sin(h)], axis=-1)


def _chroma_tolerances(points: np.ndarray, cfg: DetectorConfig) -> np.ndarray:
    """Per target: ``chroma_tol``, narrowed to half the gap to the nearest other target and to
    the achromatic centre (so grey never matches a pale target)."""
    tols = []
    for i in range(len(points)):
        gaps = [float(np.linalg.norm(points[i] - points[j])) for j in range(len(points)) if j != i]
        gaps.append(float(np.linalg.norm(points[i])))
        tols.append(min(cfg.chroma_tol, 0.5 * min(gaps)))
    return np.asarray(tols)


def check_targets(targets: Iterable[Target]) -> None:
    """Raise ``DetectError`` for targets this detector cannot tell apart by colour."""
    ts = list(targets)
    keys = [t.key for t in ts]
    if len(set(keys)) != len(keys):
        raise DetectError(f"duplicate targets: {sorted(k for k in keys if keys.count(k) > 1)}")
    hsv = [color_hsv(t.color) for t in ts]
    for t, (_, s, v) in zip(ts, hsv):
        if s < MIN_TARGET_SATURATION or v < 0.2:
            raise DetectError(f"{t.key}: colour {list(t.color)} is achromatic (saturation {s:.2f}, "
                              f"value {v:.2f}); only saturated colours can be detected")
        if t.shape not in ("sphere", "cylinder") or not t.radius_m > 0:
            raise DetectError(f"{t.key}: bad shape {t.shape!r} or radius {t.radius_m}")
    pts = [chroma(h, s_) for h, s_, _ in hsv]
    for i in range(len(ts)):
        for j in range(i + 1, len(ts)):
            if float(np.linalg.norm(pts[i] - pts[j])) < MIN_CHROMA_SEPARATION:
                raise DetectError(f"{ts[i].key} and {ts[j].key} have indistinguishable colours "
                                  f"{list(ts[i].color)} and {list(ts[j].color)} (same hue and "
                                  f"saturation; brightness is not used)")


@functools.lru_cache(maxsize=64)
def _target_table(targets: tuple[Target, ...], cfg: DetectorConfig) -> tuple[np.ndarray, np.ndarray]:
    """Per target set (cached: an agent looks for the same targets in every frame): each
    target's point in the hue-saturation disk and its tolerance."""
    t_pts = np.asarray([chroma(h, s) for h, s, _ in (color_hsv(t.color) for t in targets)]).reshape(-1, 2)
    return t_pts, _chroma_tolerances(t_pts, cfg)


@functools.lru_cache(maxsize=64)
def _checked(targets: tuple[Target, ...]) -> bool:
    check_targets(targets)          # raises for a bad set (not cached then)
    return True


def _classify(codes: np.ndarray, t_pts: np.ndarray, tols: np.ndarray, cfg: DetectorConfig) -> np.ndarray:
    """Label (index of the target, or -1) of each packed 0xRRGGBB colour."""
    u_rgb = np.stack([(codes >> 16) & 255, (codes >> 8) & 255, codes & 255], axis=-1).astype(np.uint8)
    hsv = rgb_to_hsv(u_rgb.reshape(-1, 1, 3)).reshape(-1, 3)
    H, S, V = hsv[:, 0], hsv[:, 1], hsv[:, 2]
    out = np.full(len(codes), -1, dtype=np.int32)
    chromatic = (S >= cfg.min_saturation) & (V >= cfg.min_value)
    if chromatic.any():
        p_pts = chroma(H[chromatic], S[chromatic])                               # (n_colours, 2)
        dist = np.linalg.norm(p_pts[None, :, :] - t_pts[:, None, :], axis=2)   # (n_targets, n_colours)
        best = np.argmin(dist, axis=0)
        ok = dist[best, np.arange(best.size)] <= tols[best]
        out[chromatic] = np.where(ok, best, -1).astype(np.int32)
    return out


@functools.lru_cache(maxsize=4)
def _colour_table(targets: tuple[Target, ...], cfg: DetectorConfig) -> np.ndarray:
    """A lazily filled table over every 24-bit colour: 0 = not classified yet, 1 = no target,
    k + 2 = target k. Allocated zeroed (the pages a frame's colours never touch cost nothing)."""
    return np.zeros(1 << 24, dtype=np.int8 if len(targets) < 126 else np.int16)


_LAST_SET: list = [None, None, (), None]     # [targets object, cfg object, its tuple, its colour table]


def _target_set(targets: Sequence[Target], cfg: DetectorConfig) -> tuple[tuple[Target, ...], np.ndarray]:
    """(the targets as a tuple, checked; their colour table), remembered for the caller's last
    target list: an agent passes the same list and config with every frame, and hashing some
    sixty targets and the config for the caches took a tenth of a frame's detection time."""
    last = _LAST_SET
    if targets is last[0] and cfg is last[1] and len(targets) == len(last[2]) \
            and all(a is b for a, b in zip(targets, last[2])):
        return last[2], last[3]
    key = tuple(targets)
    _checked(key)
    table = _colour_table(key, cfg)
    _LAST_SET[:] = [targets, cfg, key, table]
    return key, table


def segment(rgb: np.ndarray, targets: Sequence[Target], cfg: DetectorConfig) -> np.ndarray:
    """Per-pixel label: index into ``targets`` of the colour it matches, or -1.

    Each distinct colour is classified once and remembered (``_colour_table``: an agent
    looks for the same targets in every frame, and rendered frames reuse their colours), so
    a frame costs one table lookup per pixel: the same result as classifying each pixel.
    """
    a = np.ascontiguousarray(np.asarray(rgb, dtype=np.uint8))
    if not targets:
        return np.full(a.shape[:2], -1, dtype=np.int32)
    key, table = _target_set(targets, cfg)
    if _k.AVAILABLE and a.ndim == 3 and a.shape[2] == 3:
        out = np.empty(a.shape[:2], dtype=np.int32)
        if _k.lookup_labels(a, table, out):      # every colour known: one compiled pass
            return out
    codes = ((a[..., 0].astype(np.uint32) << 16) | (a[..., 1].astype(np.uint32) << 8) | a[..., 2]).ravel()
    lab = table[codes]
    unknown = lab == 0
    if unknown.any():
        new = np.unique(codes[unknown])
        t_pts, tols = _target_table(key, cfg)
        table[new] = _classify(new, t_pts, tols, cfg) + 2
        lab = table[codes]
    return (lab.astype(np.int32) - 2).reshape(a.shape[:2])


# --------------------------------------------------------------------------------------
# the detector
# --------------------------------------------------------------------------------------
def detect(rgb: np.ndarray, depth: np.ndarray, fx: float, fy: float, cx: float, cy: float,
           targets: Sequence[Target], cfg: DetectorConfig = DetectorConfig()) -> list[Detection]:
    """Detections of ``targets`` in one RGB-D frame (see the module docstring)."""
    return detect_all(rgb, depth, fx, fy, cx, cy, targets, cfg).detections


def detect_all(rgb: np.ndarray, depth: np.ndarray, fx: float, fy: float, cx: float, cy: float,
               targets: Sequence[Target], cfg: DetectorConfig = DetectorConfig()) -> DetectResult:
    """Like ``detect``, and also says why each seen-but-rejected blob was rejected."""
    rgb = np.asarray(rgb)
    depth = np.asarray(depth)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise DetectError(f"rgb must be uint8 (H, W, 3), got {rgb.dtype} {rgb.shape}")
    if depth.shape != rgb.shape[:2]:
        raise DetectError(f"depth shape {depth.shape} does not match rgb {rgb.shape[:2]}")
    if not all(math.isfinite(q) for q in (fx, fy, cx, cy)) or fx <= 0 or fy <= 0:
        raise DetectError(f"bad intrinsics fx={fx} fy={fy} cx={cx} cy={cy}")
    if not isinstance(targets, (list, tuple)):
        targets = list(targets)
    _target_set(targets, cfg)                 # checked (raises DetectError for a bad set)
    out = DetectResult()
    labels = segment(rgb, targets, cfg)
    h, w = labels.shape
    kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (2 * cfg.erode_px + 1, 2 * cfg.erode_px + 1))
    # each present target's pixels and their bounding box: components are found on that crop
    rows, cols = np.nonzero(labels >= 0)
    lab = labels[rows, cols]
    pad = max(cfg.occlusion_ring_px, 2) + cfg.erode_px + 2     # later steps look this far beyond a blob
    for k in np.unique(lab):
        t = targets[int(k)]
        sel = lab == k
        ry, rx = rows[sel], cols[sel]
        ty0, tx0 = int(ry.min()), int(rx.min())
        mask = (labels[ty0:int(ry.max()) + 1, tx0:int(rx.max()) + 1] == k).astype(np.uint8)
        n, comp, stats, cents = cv2.connectedComponentsWithStats(mask, connectivity=8)
        if n <= 1:
            continue
        j = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
        x0, y0, bw, bh, area = (int(q) for q in stats[j])
        x0, y0 = x0 + tx0, y0 + ty0
        area = int(area)
        early = _too_small_or_clipped(area, (x0, y0, bw, bh), (h, w), cfg)
        if early is not None:                 # decided by the blob's box alone: no crop needed
            out.rejections.append(Rejection(t.key, early, area))
            continue
        # the blob and the depth on a crop of its bounding box (the same numbers as on the
        # whole image, at a fraction of the cost)
        ya, xa = max(y0 - pad, 0), max(x0 - pad, 0)
        yb, xb = min(y0 + bh + pad, h), min(x0 + bw + pad, w)
        blob = np.zeros((yb - ya, xb - xa), dtype=bool)
        blob[y0 - ya:y0 - ya + bh, x0 - xa:x0 - xa + bw] = comp[y0 - ty0:y0 - ty0 + bh, x0 - tx0:x0 - tx0 + bw] == j
        # (a depth that is not finite fails every validity test, as a 0 does: no nan_to_num)
        z_crop = depth[ya:yb, xa:xb].astype(np.float64)
        centroid = (float(cents[j][0]) + tx0, float(cents[j][1]) + ty0)
        det = _measure(t, blob, area, (x0, y0, bw, bh), centroid, z_crop, (h, w),
                       fx, fy, cx, cy, kernel, cfg, origin=(xa, ya))
        if isinstance(det, str):
            out.rejections.append(Rejection(t.key, det, area))
        else:
            out.detections.append(det)
    return out


def _too_small_or_clipped(area: int, bbox: tuple[int, int, int, int], shape: tuple[int, int],
                          cfg: DetectorConfig) -> str | None:
    """"too_small", "clipped" (the blob's box touches the image border) or None."""
    h, w = shape
    x0, y0, bw, bh = bbox
    if area < cfg.min_pixels:
        return "too_small"
    m = cfg.border_margin_px
    if x0 < m or y0 < m or x0 + bw > w - m or y0 + bh > h - m:
        return "clipped"
    return None


def _measure(t: Target, blob: np.ndarray, area: int, bbox: tuple[int, int, int, int],
             centroid: np.ndarray, z_all: np.ndarray, shape: tuple[int, int],
             fx: float, fy: float, cx: float, cy: float, kernel: np.ndarray,
             cfg: DetectorConfig, origin: tuple[int, int] = (0, 0)) -> Detection | str:
    """One blob -> a Detection, or the reason it was rejected. ``blob`` and ``z_all`` may be a
    crop of the image whose top-left pixel is ``origin`` (u, v); ``bbox`` and ``shape`` are the
    whole image's."""
    h, w = shape
    x0, y0, bw, bh = bbox
    early = _too_small_or_clipped(area, bbox, shape, cfg)
    if early is not None:
        return early
    # the crop's pixel coordinates: the principal point moves with the origin
    x0, cx, cy = x0 - origin[0], cx - origin[0], cy - origin[1]
    axis = None
    if _k.AVAILABLE:
        # the same steps as below in one compiled pass (robot_agent.detect_kernels)
        pts, z_valid, n_interior, axis = _k.blob_points(blob, z_all, cfg.erode_px, cfg.depth_min_m, cfg.depth_max_m,
                                                        cfg.min_depth_pixels, fx, fy, cx, cy)
        n_valid = len(z_valid)
        if n_valid < cfg.min_depth_pixels or n_valid < cfg.min_valid_fraction * n_interior:
            return "no_depth"
        near = _k.percentile(z_valid, 10.0) - cfg.occlusion_margin_m
        occluded, ring_unknown = _k.ring_occlusion(blob, z_all, cfg.occlusion_ring_px, cfg.depth_min_m,
                                                   cfg.depth_max_m, near)
    else:
        interior = cv2.erode(blob.astype(np.uint8), kernel).astype(bool) if cfg.erode_px > 0 else blob
        if int(interior.sum()) < cfg.min_depth_pixels:
            interior = blob                       # too thin to erode (a far ball): use every pixel
        n_interior = int(interior.sum())
        z = z_all[interior]
        valid = (z >= cfg.depth_min_m) & (z <= cfg.depth_max_m)
        n_valid = int(valid.sum())
        if n_valid < cfg.min_depth_pixels or n_valid < cfg.min_valid_fraction * n_interior:
            return "no_depth"
        rows, cols = np.nonzero(interior)
        pts = backproject(cols[valid] + 0.5, rows[valid] + 0.5, z[valid], fx, fy, cx, cy)
        z_valid = z[valid]
        occluded, ring_unknown = _occlusion(blob, z_all, z_valid, cfg)
    r = t.radius_m
    if t.shape == "cylinder":
        pts = pts[:, :2]                      # a vertical cylinder: a circle in the ground plane
    surface = np.linalg.norm(pts, axis=1)
    strict_edges = False
    if t.shape == "sphere" and not occluded:
        # Whole silhouette visible: its cone's axis is the direction to the centre; fit only
        # the distance along it (one well-conditioned unknown).
        if axis is None:
            rows_all, cols_all = np.nonzero(blob)
            axis = silhouette_axis(cols_all + 0.5, rows_all + 0.5, fx, fy, cx, cy)
        a = axis
        s0 = median(surface) + r
        s_fit, res = fit_distance_on_ray(pts, r, a, s0, cfg.fit_iterations)
        keep = _inliers(res)
        if int(keep.sum()) >= cfg.min_depth_pixels and not keep.all():
            s_fit, res = fit_distance_on_ray(pts[keep], r, a, s_fit, cfg.fit_iterations)
        c = a * s_fit
        # Cross-check with the centre from depth alone: an occluder nearer than depth_min_m
        # has no depth and is not seen by _occlusion, but it shifts the silhouette. Such an
        # occluder borders the blob with pixels of no valid depth: where every pixel around
        # the blob has a valid depth there is none, and the check is skipped.
        if ring_unknown:
            sigma_d = np.maximum(cfg.depth_noise_m * pts[:, 0] ** 2 / 4.0, cfg.depth_floor_m)
            c_d, _, cov_d = fit_center_with_silhouette(pts, sigma_d, np.zeros((0, 3)), 1.0, r, c,
                                                       2 * cfg.fit_iterations)
            # 4 sigmas: at 3, depth noise alone flagged ~1 in 500 whole far balls (> 4 m, ~12
            # depth pixels) as occluded, and the occluded fit then ranged them 3-6 cm off (seeded
            # renders of tests/unit/test_detect.py); no occluder test detects one more wrong
            # range at 4.
            gap = float(np.hypot(*(c_d[:2] - c[:2])))
            if np.all(np.isfinite(cov_d)) and gap > 4.0 * math.sqrt(max(cov_d[0, 0] + cov_d[1, 1], 0.0)) + 0.01:
                occluded = strict_edges = True
    if t.shape == "sphere" and occluded:
        # Partly hidden: fit the centre to the visible surface points (depth) and to the free
        # part of the silhouette (its rays are tangent to the ball), each by its own noise.
        edges = _free_edge_rays(blob, z_all, z_valid, fx, fy, cx, cy, cfg, strict_edges)
        dirs = pts / surface[:, None]
        ray = dirs.mean(axis=0)
        ray /= np.linalg.norm(ray)
        c0 = ray * (median(surface) + r)
        sigma_d = np.maximum(cfg.depth_noise_m * pts[:, 0] ** 2 / 4.0, cfg.depth_floor_m)
        c, res, cov = fit_center_with_silhouette(pts, sigma_d, edges, cfg.edge_sigma_px / fx, r,
                                                 c0, 2 * cfg.fit_iterations)
        keep = _inliers(res)
        if int(keep.sum()) >= cfg.min_depth_pixels and not keep.all():
            c, res, cov = fit_center_with_silhouette(pts[keep], sigma_d[keep], edges,
                                                     cfg.edge_sigma_px / fx, r, c,
                                                     2 * cfg.fit_iterations)
        # Too little of the ball left to pin its centre down: reject rather than guess.
        if not np.all(np.isfinite(cov)) or math.sqrt(max(cov[0, 0] + cov[1, 1], 0.0)) > cfg.max_center_sigma_m:
            return "occluded"
    elif t.shape == "cylinder":
        # A robot's band: a circle of the body radius in the ground plane through its points.
        # Initial guess: the mean viewing ray, at the median surface distance plus the radius.
        dirs = pts / surface[:, None]
        ray = dirs.mean(axis=0)
        ray /= np.linalg.norm(ray)
        c0 = ray * (median(surface) + r)
        c, res = fit_center(pts, r, c0, cfg.fit_iterations)
        keep = _inliers(res)
        if int(keep.sum()) >= cfg.min_depth_pixels and not keep.all():
            c, res = fit_center(pts[keep], r, c, cfg.fit_iterations)
            pts = pts[keep]
        # A short visible arc (a band mostly hidden) leaves the centre uncertain: reject.
        # The arc comes from the blob's outer columns (noise-free): a ray at angle delta from
        # the centre's direction meets the circle at angle asin(D sin(delta) / R) + delta about
        # the centre, measured from the direction back to the camera (+-90 deg + asin(R/D) at
        # the silhouette).
        dist_c = float(np.hypot(c[0], c[1]))
        beta = math.atan2(c[1], c[0])
        phis = []
        for u_edge in (x0, x0 + bw):
            delta = pixel_bearing(float(u_edge), fx, cx) - beta
            sv = max(-1.0, min(1.0, dist_c * math.sin(delta) / r))
            phis.append(math.asin(sv) + delta)
        if math.degrees(phis[0] - phis[1]) < cfg.min_band_arc_deg:
            return "occluded"
    rms = float(np.sqrt(np.mean(res * res)))
    if not np.all(np.isfinite(c)) or rms > cfg.max_fit_rms_m:
        return "bad_fit"
    dist = float(np.linalg.norm(c))
    # The fitted centre must lie behind the visible surface.
    if not dist > median(surface):
        return "bad_fit"
    if not (cfg.depth_min_m <= dist - r <= cfg.depth_max_m):
        return "out_of_range"
    # Size check: the blob must not be much larger than the target at this range.
    if t.shape == "sphere":
        ang = math.asin(min(r / dist, 1.0))
        expected = math.pi * (fx * math.tan(ang)) ** 2
        if area > cfg.max_size_ratio * expected + 4.0:
            return "too_large"
    else:
        expected_w = 2.0 * fx * math.tan(math.asin(min(r / dist, 1.0)))
        if bw > cfg.max_size_ratio * expected_w + 2.0:
            return "too_large"
    range_m = float(math.hypot(c[0], c[1]))
    bearing = float(math.atan2(c[1], c[0]))
    cz = float(c[2]) if c.shape[0] == 3 else 0.0
    return Detection(range_m=range_m, bearing_rad=bearing, pixels=area, id=t.id, robot=t.robot,
                     u=float(centroid[0]), v=float(centroid[1]), depth_pixels=int(len(res)),
                     fit_rms_m=rms, center_m=(float(c[0]), float(c[1]), cz), occluded=occluded)


def targets_from_fleet(fleet: object, self_name: str | None = None) -> list[Target]:
    """Targets for robot ``self_name`` from a fleet config (``fleetlib.config.FleetCfg``):
    every landmark, and every other robot's band in its marker colour (its ``marker_color``
    or the fleet's default, ``fleetlib.config.robot_marker_colors``)."""
    from fleetlib.config import robot_marker_colors

    out = [Target.landmark(lm.id, lm.color, lm.radius_m)  # type: ignore[attr-defined]
           for lm in fleet.world.landmarks]  # type: ignore[attr-defined]
    for rb, color in zip(fleet.robots, robot_marker_colors(fleet)):  # type: ignore[attr-defined, arg-type]
        if rb.name != self_name:
            out.append(Target.robot_band(rb.name, color))
    return out
