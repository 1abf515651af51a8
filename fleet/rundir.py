"""Reading and writing the run directory's files (docs/run_dir.md): JSON, TUM trajectories,
and the per-robot layout. Every command that writes or reads a run directory uses these.

TUM lines are ``stamp x y z qx qy qz qw`` of a planar pose (x, y, theta): z = 0 and the
rotation about z as a unit quaternion (0, 0, sin(theta/2), cos(theta/2)).
"""

from __future__ import annotations

import json
import logging
import math
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger("fleet.rundir")


# ---------------------------------------------------------------------------------- JSON

def read_json(path: str | os.PathLike) -> Any | None:
    """The file's JSON, or None when it is missing; None with a warning when it is unreadable."""
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        return None
    except (OSError, json.JSONDecodeError) as e:
        log.warning("cannot read %s: %s", path, e)
        return None


def write_json_atomic(path: str | os.PathLike, obj: Any) -> None:
    """Write ``obj`` as JSON next to ``path`` and rename it over ``path`` (readers never see half)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1, sort_keys=False) + "\n")
    os.replace(tmp, path)


def write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path``, creating its directory."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)


# ---------------------------------------------------------------------------------- TUM

def tum_line(stamp: float, pose: Iterable[float]) -> str:
    """One TUM line ``stamp x y z qx qy qz qw`` of a planar pose (x, y, theta)."""
    x, y, th = (float(v) for v in pose)
    return f"{stamp:.6f} {x:.6f} {y:.6f} 0.000000 0.000000 0.000000 {math.sin(th / 2):.9f} {math.cos(th / 2):.9f}"


def tum_text(stamps: Iterable[float], poses) -> str:
    """TUM text (one line per pose, newline-terminated) of planar poses (N, 3)."""
    rows = np.asarray(poses, dtype=float).reshape(-1, 3)
    return "".join(tum_line(float(t), p) + "\n" for t, p in zip(stamps, rows))


def read_tum(path: str | os.PathLike) -> np.ndarray:
    """(N, 4) array of stamp, x, y, theta from a TUM file; (0, 4) when the file is missing.
    Blank lines, ``#`` comments and lines of fewer than 8 numbers are skipped."""
    try:
        text = Path(path).read_text()
    except FileNotFoundError:
        return np.zeros((0, 4))
    rows = []
    for line in text.splitlines():
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        v = s.split()
        if len(v) < 8:
            continue
        t, x, y, _z, qx, qy, qz, qw = (float(a) for a in v[:8])
        rows.append((t, x, y, math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))))
    return np.array(rows, dtype=float).reshape(-1, 4)


def read_track(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """``read_tum`` as (stamps (N,), poses (N, 3))."""
    a = read_tum(path)
    return a[:, 0], a[:, 1:4]


def write_tum(path: str | os.PathLike, traj: np.ndarray) -> None:
    """Write an (N, 4) stamp, x, y, theta array as TUM."""
    traj = np.asarray(traj, dtype=float).reshape(-1, 4)
    write_text(path, tum_text(traj[:, 0], traj[:, 1:4]))


# ---------------------------------------------------------------------------------- layout

def robot_dir(run_dir: str | os.PathLike, name: str) -> Path:
    """``RUN_DIR/robots/<name>``."""
    return Path(run_dir) / "robots" / name
