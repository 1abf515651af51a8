"""A live view of a fleet in Foxglove (the Foxglove WebSocket protocol, via ``foxglove-sdk``).

`fleet up --viewer [PORT]` serves it on ``ws://127.0.0.1:PORT`` (loopback only; open it
from Foxglove with "Open connection" -> "Foxglove WebSocket"). Topics, all in the frame
``world``:

- ``/world``: walls, obstacles and the true landmarks (grey boxes, small coloured spheres);
- ``/truth``: every robot's true pose (a cylinder with an arrow);
- ``/robot/<name>/map`` and ``/robot/<name>/merged``: the robot's estimated landmarks with
  their 95 % covariance ellipses and its estimated pose, placed in the world with the
  robot's start pose from the fleet file (for display, as the report does);
- ``/robot/<name>/camera``: the camera's RGB image (``RawImage``, at most 2 Hz).

The optional dependency: ``pip install 'mrslam[viewer]'``.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import defaultdict

import numpy as np

from fleetlib import keys, msgs, se2
from fleetlib.errors import MessageError

log = logging.getLogger("fleet.viewer")

CHI2_2DOF_95 = 5.991464547107979
CAMERA_HZ = 2.0
TRUTH_HZ = 10.0


def ellipse_points(mean, cov, n: int = 24) -> list[tuple[float, float]]:
    """Points of the 95 % ellipse of a 2-D Gaussian."""
    vals, vecs = np.linalg.eigh(0.5 * (np.asarray(cov) + np.asarray(cov).T))
    L = vecs @ np.diag(np.sqrt(np.clip(vals, 0, None) * CHI2_2DOF_95))
    t = np.linspace(0, 2 * math.pi, n, endpoint=False)
    pts = np.asarray(mean)[:, None] + L @ np.vstack([np.cos(t), np.sin(t)])
    return [(float(x), float(y)) for x, y in pts.T]


class LiveViewer:
    """Subscribes to the fleet's keys on ``session`` and serves them to Foxglove."""

    def __init__(self, session, names: list[str], *, port: int = 8765, start_poses: dict | None = None,
                 host: str = "127.0.0.1") -> None:
        import foxglove
        from foxglove import channels as ch

        if host not in ("127.0.0.1", "localhost", "::1"):
            raise ValueError("the live viewer serves on loopback only")
        self._fg = foxglove
        self._m = foxglove.messages
        self.names = list(names)
        self.start_poses = {k: np.asarray(v, dtype=float) for k, v in (start_poses or {}).items()}
        self.server = foxglove.start_server(name="mrslam", host=host, port=port)
        self.port = self.server.port
        self.counts: dict[str, int] = defaultdict(int)
        self._lock = threading.Lock()
        self._last: dict[str, float] = {}
        self.ch_world = ch.SceneUpdateChannel("/world")
        self.ch_truth = ch.SceneUpdateChannel("/truth")
        self.ch_map = {n: ch.SceneUpdateChannel(f"/robot/{n}/map") for n in names}
        self.ch_merged = {n: ch.SceneUpdateChannel(f"/robot/{n}/merged") for n in names}
        self.ch_cam = {n: ch.RawImageChannel(f"/robot/{n}/camera") for n in names}
        self._subs = [
            session.declare_subscriber(keys.SIM_WORLD, self._on_world),
            session.declare_subscriber(keys.ALL_TRUTH, self._on_truth),
            session.declare_subscriber(keys.ALL_ROBOTS_MAP, self._on_map),
            session.declare_subscriber(keys.ALL_ROBOTS_MERGED, self._on_map),
            session.declare_subscriber(keys.ALL_ROBOTS_CAMERA, self._on_camera),
        ]
        self._world_sent = 0.0

    # -- helpers ---------------------------------------------------------------------------
    def _pose(self, x, y, z=0.0, th=0.0):
        m = self._m
        return m.Pose(position=m.Vector3(x=float(x), y=float(y), z=float(z)),
                      orientation=m.Quaternion(x=0.0, y=0.0, z=math.sin(th / 2), w=math.cos(th / 2)))

    def _color(self, rgb, a=1.0):
        return self._m.Color(r=float(rgb[0]), g=float(rgb[1]), b=float(rgb[2]), a=float(a))

    def _due(self, key: str, hz: float) -> bool:
        now = time.monotonic()
        with self._lock:
            if now - self._last.get(key, -math.inf) < 1.0 / hz:
                return False
            self._last[key] = now
        return True

    def _count(self, topic: str) -> None:
        with self._lock:
            self.counts[topic] += 1

    # -- handlers (Zenoh threads) ----------------------------------------------------------
    def _on_world(self, sample) -> None:
        if not self._due("world", 0.5):
            return
        try:
            w = msgs.decode(sample.payload.to_bytes(), msgs.World)
        except MessageError:
            return
        m = self._m
        cubes = []
        for (a, b) in w.walls:
            (x0, y0), (x1, y1) = a[:2], b[:2]
            length = math.hypot(x1 - x0, y1 - y0)
            cubes.append(m.CubePrimitive(pose=self._pose((x0 + x1) / 2, (y0 + y1) / 2, 0.3, math.atan2(y1 - y0, x1 - x0)),
                                         size=m.Vector3(x=length, y=0.1, z=0.6), color=self._color((0.5, 0.5, 0.5))))
        for o in w.obstacles:
            c, s = o["center"], o["size"]
            cubes.append(m.CubePrimitive(pose=self._pose(c[0], c[1], 0.3), size=m.Vector3(x=s[0], y=s[1], z=0.6),
                                         color=self._color((0.35, 0.25, 0.2))))
        spheres = [m.SpherePrimitive(pose=self._pose(lm.position[0], lm.position[1], 0.3),
                                     size=m.Vector3(x=0.2, y=0.2, z=0.2), color=self._color(lm.color))
                   for lm in w.landmarks]
        texts = [m.TextPrimitive(pose=self._pose(lm.position[0], lm.position[1], 0.55), billboard=True, font_size=14.0,
                                 scale_invariant=True, color=self._color((1, 1, 1)), text=str(lm.id))
                 for lm in w.landmarks]
        ent = m.SceneEntity(frame_id="world", id="world", cubes=cubes, spheres=spheres, texts=texts)
        self.ch_world.log(m.SceneUpdate(entities=[ent]))
        self._count("/world")

    def _on_truth(self, sample) -> None:
        name = keys.robot_of(str(sample.key_expr))
        if name is None or not self._due(f"truth/{name}", TRUTH_HZ):
            return
        try:
            t = msgs.decode(sample.payload.to_bytes(), msgs.Truth)
        except MessageError:
            return
        m = self._m
        x, y, th = t.pose
        ent = m.SceneEntity(
            frame_id="world", id=f"truth/{name}",
            cylinders=[m.CylinderPrimitive(pose=self._pose(x, y, 0.1), size=m.Vector3(x=0.354, y=0.354, z=0.2),
                                           bottom_scale=1.0, top_scale=1.0, color=self._color((0.2, 0.2, 0.2), 0.8))],
            arrows=[m.ArrowPrimitive(pose=self._pose(x, y, 0.25, th), shaft_length=0.25, shaft_diameter=0.04,
                                     head_length=0.1, head_diameter=0.08, color=self._color((1, 1, 1)))],
            texts=[m.TextPrimitive(pose=self._pose(x, y, 0.45), billboard=True, font_size=12.0, scale_invariant=True,
                                   color=self._color((1, 1, 1)), text=name)])
        self.ch_truth.log(m.SceneUpdate(entities=[ent]))
        self._count("/truth")

    def _on_map(self, sample) -> None:
        key = str(sample.key_expr)
        name = keys.robot_of(key)
        merged = key.endswith("/merged")
        if name not in self.ch_map:
            return
        try:
            mp = msgs.decode(sample.payload.to_bytes(), msgs.Merged if merged else msgs.Map)
        except MessageError:
            return
        T = np.zeros(3) if mp.frame == "world" else self.start_poses.get(name)
        if T is None:
            return
        m = self._m
        color = (0.1, 0.8, 1.0) if merged else (1.0, 0.6, 0.1)
        R = se2.rot(float(T[2]))
        spheres, lines = [], []
        for lm in mp.landmarks:
            p = se2.transform_points(T, np.asarray(lm.mean, dtype=float))
            cov = R @ np.asarray(lm.cov) @ R.T
            spheres.append(m.SpherePrimitive(pose=self._pose(p[0], p[1], 0.3), size=m.Vector3(x=0.08, y=0.08, z=0.08),
                                             color=self._color(color)))
            pts = [m.Point3(x=px, y=py, z=0.02) for px, py in ellipse_points(p, cov)]
            lines.append(m.LinePrimitive(type=m.LinePrimitiveLineType.LineLoop, thickness=2.0, scale_invariant=True,
                                         points=pts, color=self._color(color)))
        x, y, th = se2.compose(T, mp.pose)
        arrows = [m.ArrowPrimitive(pose=self._pose(x, y, 0.3, th), shaft_length=0.25, shaft_diameter=0.04,
                                   head_length=0.1, head_diameter=0.08, color=self._color(color))]
        ent = m.SceneEntity(frame_id="world", id=f"{'merged' if merged else 'map'}/{name}", spheres=spheres,
                            lines=lines, arrows=arrows)
        (self.ch_merged if merged else self.ch_map)[name].log(m.SceneUpdate(entities=[ent]))
        self._count(f"/robot/{name}/{'merged' if merged else 'map'}")

    def _on_camera(self, sample) -> None:
        name = keys.robot_of(str(sample.key_expr))
        if name not in self.ch_cam or not self._due(f"cam/{name}", CAMERA_HZ):
            return
        try:
            c = msgs.decode(sample.payload.to_bytes(), msgs.Camera)
        except MessageError:
            return
        m = self._m
        sec = int(c.stamp)
        img = m.RawImage(timestamp=m.Timestamp(sec, int((c.stamp - sec) * 1e9)), frame_id=f"{name}/camera",
                         width=c.width, height=c.height, encoding="rgb8", step=3 * c.width, data=c.rgb)
        self.ch_cam[name].log(img)
        self._count(f"/robot/{name}/camera")

    def stop(self) -> None:
        for s in self._subs:
            try:
                s.undeclare()
            except Exception as e:  # noqa: BLE001 - shutting down
                log.debug("undeclare: %s", e)
        self.server.stop()
