"""Camera rendering spread over worker processes (the tiny renderer is single-threaded).

Each worker owns a pybullet DIRECT client with the same static world and a visual-only
copy of every robot. For a camera tick the simulator sends every robot's true pose and
the names this worker must render; the worker moves its robot copies, renders, and
returns the rgb8 bytes and the noise-free Z-depth (floor composited). The simulator adds
the depth noise itself with each robot's own seeded generator, so a run is identical
with or without workers.
"""

from __future__ import annotations

import multiprocessing as mp
import traceback

import msgspec
import numpy as np

from fleetlib.config import FleetCfg
from fleetlib.errors import SimError


def _worker(conn, cfg_builtins: dict) -> None:
    import os
    import signal

    import pybullet as p

    # the parent handles SIGINT/SIGTERM (also sent to the whole process group) and then
    # closes the pipe, which ends this loop; a parent that dies leaves EOF here too
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)

    from . import world as world_mod
    from .camera import RgbdCamera

    cfg = msgspec.convert(cfg_builtins, FleetCfg)
    client = p.connect(p.DIRECT)
    try:
        world_mod.build_static(p, client, cfg)
        h = cfg.sensors.camera.mount_height_m
        colors = world_mod.marker_colors(cfg)
        bodies = {r.name: world_mod.add_robot(p, client, r.pose, colors[r.name], h, dynamic=False) for r in cfg.robots}
        cam = RgbdCamera(p, client, cfg.sensors.camera, world_mod.GROUND_RGBA)
        z0 = 0.5 * world_mod.ROBOT_HEIGHT_M + world_mod.FLOAT_M
        conn.send(("ready", None))
        parent = os.getppid()
        while True:
            # a simulator killed outright (SIGKILL) never closes the pipe: the workers forked
            # after this one hold its other end; so also leave when the parent is gone
            while not conn.poll(1.0):
                if os.getppid() != parent:
                    return
            msg = conn.recv()
            if msg is None:
                break
            poses, names = msg
            for name, (x, y, yaw) in poses.items():
                p.resetBasePositionAndOrientation(bodies[name], [x, y, z0], world_mod._yaw_quat(yaw), physicsClientId=client)
            out = []
            for name in names:
                x, y, yaw = poses[name]
                out.append(cam.render_clean(x, y, yaw))
            conn.send(("ok", out))
    except (EOFError, KeyboardInterrupt):
        pass
    except Exception:  # noqa: BLE001 - reported to the parent, which raises SimError
        try:
            conn.send(("error", traceback.format_exc()))
        except (OSError, EOFError):
            pass
    finally:
        p.disconnect(physicsClientId=client)


class RenderPool:
    """``n`` rendering processes; ``render(poses, names)`` -> [(rgb bytes, z float32)] in order."""

    def __init__(self, cfg: FleetCfg, n: int):
        # fork: the workers only use pybullet and their pipe; the Simulator (and so this pool)
        # is created before any Zenoh session, so no foreign threads are forked
        ctx = mp.get_context("fork")
        builtins = msgspec.to_builtins(cfg)
        self.conns = []
        self.procs = []
        self._shares: list[list[str]] = []
        self._names: list[str] = []
        for _ in range(n):
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=_worker, args=(child, builtins), daemon=True, name="sim-render")
            proc.start()
            child.close()
            self.conns.append(parent)
            self.procs.append(proc)
        for c in self.conns:
            self._expect(c)

    def _expect(self, conn):
        try:
            kind, payload = conn.recv()
        except (EOFError, OSError) as e:
            raise SimError(f"a render worker died: {e}") from None
        if kind == "error":
            raise SimError(f"a render worker failed:\n{payload}")
        return payload

    def submit(self, poses: dict[str, tuple[float, float, float]], names: list[str]) -> None:
        """Start rendering ``names`` (robot i goes to worker i mod n, always the same one)."""
        k = len(self.conns)
        self._shares = [names[i::k] for i in range(k)]
        self._names = list(names)
        for conn, share in zip(self.conns, self._shares):
            if share:
                conn.send((poses, share))

    def ready(self) -> bool:
        """True when every worker of the submitted batch has answered."""
        return all(c.poll() for c, share in zip(self.conns, self._shares) if share)

    def collect(self) -> list[tuple[bytes, np.ndarray]]:
        """The submitted batch's results, in the order of its names (blocks until done)."""
        results: dict[str, tuple[bytes, np.ndarray]] = {}
        for conn, share in zip(self.conns, self._shares):
            if share:
                for name, res in zip(share, self._expect(conn)):
                    results[name] = res
        return [results[n] for n in self._names]

    def render(self, poses: dict[str, tuple[float, float, float]], names: list[str]) -> list[tuple[bytes, np.ndarray]]:
        self.submit(poses, names)
        return self.collect()

    def cpu_s(self) -> float:
        """CPU seconds (user + system) the live workers have used so far (Linux /proc)."""
        import os

        tick = os.sysconf("SC_CLK_TCK")
        total = 0.0
        for proc in self.procs:
            try:
                with open(f"/proc/{proc.pid}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
                total += (int(fields[11]) + int(fields[12])) / tick
            except (OSError, IndexError, ValueError):
                pass
        return total

    def close(self) -> None:
        """Stop the workers: a None asks them to leave; closing our end unblocks a worker
        still sending an uncollected batch; SIGKILL for any that lingers (they ignore
        SIGINT/SIGTERM)."""
        for c in self.conns:
            try:
                c.send(None)
            except (OSError, BrokenPipeError):
                pass
            c.close()
        for proc in self.procs:
            proc.join(timeout=3.0)
            if proc.is_alive():
                proc.kill()
                proc.join(timeout=1.0)
        self.conns, self.procs = [], []
