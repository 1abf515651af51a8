"""An aligned RGB-D camera per robot, rendered with pybullet's tiny renderer (no GUI).

Conventions (robot_agent's perception relies on them exactly):
- a pinhole camera at the robot centre (x, y of the base) at height
  ``sensors.camera.mount_height_m``, optical axis along the robot heading, horizontal
  field of view ``hfov_deg``;
- fx = fy = (width / 2) / tan(hfov / 2), cx = width / 2, cy = height / 2; pixel column i
  has its centre at u = i + 0.5 (u right, v down, row 0 is the top);
- a point at robot-frame (forward x_r, left y_r, up z_r relative to the camera height)
  projects to u = cx + fx * (-y_r / x_r), v = cy + fy * (-z_r / x_r);
- ``rgb`` is rgb8, row-major, top row first; ``depth`` is float32 Z-depth in metres
  (distance along the optical axis), 0.0 where the return lies outside
  [depth_min_m, depth_max_m]; valid depths carry Gaussian noise of sigma
  depth_noise_m * z^2 / (4 m^2) (Kinect-like growth with range).
- The near plane (0.19 m) lies beyond the robot's own body (radius 0.177 m, band 0.181 m), so a
  camera never sees its own robot.

The floor (the plane z = 0) is not a pybullet body: the tiny renderer spends most
of a frame shading it (about 240 ns per covered pixel). It is composited exactly
instead: every pixel below the horizon whose ray hit nothing gets the floor's
colour (as the tiny renderer shades it, probed once in a scratch client) and its
analytic Z-depth, z = h * fy / (v - cy) for a camera at height h.
"""

from __future__ import annotations

import math

import numpy as np

from fleetlib.config import CameraCfg

NEAR_M = 0.19                # beyond the own body (0.177 m) and band (0.181 m)
LIGHT_DIRECTION = (0.4, 0.3, 1.0)


def intrinsics(cam: CameraCfg) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) of the pinhole model above."""
    fx = (cam.width / 2.0) / math.tan(math.radians(cam.hfov_deg) / 2.0)
    return fx, fx, cam.width / 2.0, cam.height / 2.0


def project(cam: CameraCfg, x_r: float, y_r: float, z_r: float) -> tuple[float, float] | None:
    """Pixel (u, v) of a robot-frame point (z_r relative to the camera height), or None behind."""
    if x_r <= 0:
        return None
    fx, fy, cx, cy = intrinsics(cam)
    return cx + fx * (-y_r / x_r), cy + fy * (-z_r / x_r)


def far_m(cam: CameraCfg) -> float:
    """Far clipping plane: well beyond the depth range so colour shows distant walls."""
    return max(3.0 * cam.depth_max_m, 20.0)


def projection_matrix(p, client, cam: CameraCfg):
    """OpenGL projection for the intrinsics above (square pixels)."""
    vfov_deg = 2.0 * math.degrees(math.atan(math.tan(math.radians(cam.hfov_deg) / 2.0) * cam.height / cam.width))
    proj = list(p.computeProjectionMatrixFOV(vfov_deg, cam.width / cam.height, NEAR_M, far_m(cam), physicsClientId=client))
    # TinyRenderer samples column i at u = i and row j at v = j + 1; the convention puts pixel
    # centres at i + 0.5: shift the image half a pixel left and down (measured on a ball on the
    # optical axis; without this every bearing is biased by -0.5/fx = -0.0032 rad at 160 px).
    proj[8] += 1.0 / cam.width    # column-major index 8 = P02
    proj[9] += 1.0 / cam.height   # index 9 = P12 (v grows down)
    return proj


def view_matrix(p, client, x: float, y: float, yaw: float, height_m: float):
    eye = [x, y, height_m]
    target = [x + math.cos(yaw), y + math.sin(yaw), height_m]
    return p.computeViewMatrix(eye, target, [0.0, 0.0, 1.0], physicsClientId=client)


def linearize_depth(buf: np.ndarray, near: float, far: float) -> np.ndarray:
    """OpenGL depth buffer in [0, 1] -> Z-depth in metres."""
    # z = far * near / (far - (far - near) * d)
    return np.float32(far * near) / (np.float32(far) - np.float32(far - near) * buf)


def finish_depth(z: np.ndarray, cam: CameraCfg, rng: np.random.Generator) -> np.ndarray:
    """Mark out-of-range returns invalid (0.0) and add range-dependent noise to the rest.

    Noise sigma = depth_noise_m * z^2 / (4 m^2), drawn only for the valid pixels.
    """
    z = np.array(z, dtype=np.float32)
    valid = (z >= cam.depth_min_m) & (z <= cam.depth_max_m)
    zv = z[valid]
    if cam.depth_noise_m > 0 and zv.size:
        n = rng.standard_normal(zv.size, dtype=np.float32)
        n *= zv
        n *= zv
        n *= np.float32(cam.depth_noise_m / 4.0)
        zv += n
    out = np.zeros_like(z)
    out[valid] = zv
    return out


_LIGHT = dict(
    lightDirection=LIGHT_DIRECTION, shadow=0, lightAmbientCoeff=0.7, lightDiffuseCoeff=0.4, lightSpecularCoeff=0.0
)


def probe_floor_rgb(p, cam: CameraCfg, floor_rgba) -> np.ndarray:
    """The floor's colour as the tiny renderer shades it (a flat plane shades uniformly)."""
    c = p.connect(p.DIRECT)
    try:
        verts = [[-50.0, -50.0, 0.0], [50.0, -50.0, 0.0], [50.0, 50.0, 0.0], [-50.0, 50.0, 0.0]]
        vis = p.createVisualShape(p.GEOM_MESH, vertices=verts, indices=[0, 1, 2, 0, 2, 3], rgbaColor=list(floor_rgba),
                                  physicsClientId=c)
        p.createMultiBody(0.0, -1, vis, [0, 0, 0], physicsClientId=c)
        view = view_matrix(p, c, 0.0, 0.0, 0.0, cam.mount_height_m)
        _, _, rgba, _, _ = p.getCameraImage(
            cam.width, cam.height, view, projection_matrix(p, c, cam), renderer=p.ER_TINY_RENDERER,
            flags=p.ER_NO_SEGMENTATION_MASK, physicsClientId=c, **_LIGHT,
        )
        rgba = np.asarray(rgba, dtype=np.uint8).reshape(cam.height, cam.width, 4)
        return rgba[-1, cam.width // 2, :3].copy()
    finally:
        p.disconnect(physicsClientId=c)


class RgbdCamera:
    """Renders one robot's RGB-D frame in a pybullet client."""

    def __init__(self, p, client, cam: CameraCfg, floor_rgba=(0.78, 0.76, 0.70, 1.0)):
        self.p = p
        self.client = client
        self.cam = cam
        self.proj = projection_matrix(p, client, cam)
        self.far = far_m(cam)
        self.fx, self.fy, self.cx, self.cy = intrinsics(cam)
        self.floor_rgb = probe_floor_rgb(p, cam, floor_rgba)
        v = np.arange(cam.height, dtype=np.float64) + 0.5
        below = v > self.cy
        # floor Z-depth per row: z = h * fy / (v - cy)
        floor_z = np.where(below, cam.mount_height_m * self.fy / np.where(below, v - self.cy, 1.0), np.inf)
        self.floor_z = np.repeat(floor_z[:, None], cam.width, axis=1).astype(np.float32)
        self.below = np.repeat(below[:, None], cam.width, axis=1)

    def render(self, x: float, y: float, yaw: float, rng: np.random.Generator) -> tuple[bytes, np.ndarray]:
        """(rgb8 bytes, float32 depth HxW, noisy, 0 = invalid) seen from a robot at (x, y, yaw)."""
        rgb, z = self.render_clean(x, y, yaw)
        return rgb, finish_depth(z, self.cam, rng)

    def render_clean(self, x: float, y: float, yaw: float) -> tuple[bytes, np.ndarray]:
        """(rgb8 bytes, noise-free float32 Z-depth HxW, not yet range-gated)."""
        p, cam = self.p, self.cam
        view = view_matrix(p, self.client, x, y, yaw, cam.mount_height_m)
        _, _, rgba, dbuf, _ = p.getCameraImage(
            cam.width, cam.height, view, self.proj, renderer=p.ER_TINY_RENDERER, flags=p.ER_NO_SEGMENTATION_MASK,
            physicsClientId=self.client, **_LIGHT,
        )
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(cam.height, cam.width, 4)[:, :, :3].copy()
        dbuf = np.asarray(dbuf, dtype=np.float32).reshape(cam.height, cam.width)
        z = linearize_depth(dbuf, NEAR_M, self.far)
        # the floor: rays below the horizon that hit nothing
        miss = (dbuf >= 1.0) & self.below
        rgb[miss] = self.floor_rgb
        z[miss] = self.floor_z[miss]
        return rgb.tobytes(), z
