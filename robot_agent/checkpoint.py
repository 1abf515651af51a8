"""Atomic checkpoints of an agent's state (the filter a user would hate to lose).

Format: one ``.npz`` of named arrays (``SEIF.state_dict`` plus the agent's bookkeeping),
written to a temporary file in the same directory, fsynced, then renamed over the old
checkpoint (``os.replace`` is atomic on POSIX): a kill at any instant leaves either the
old or the new checkpoint, never a torn one.
"""

from __future__ import annotations

import logging
import os
import tempfile
import zipfile
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)


def save(path: Path | str, arrays: dict[str, np.ndarray]) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def load(path: Path | str) -> dict[str, np.ndarray] | None:
    """The arrays of a checkpoint, or None if there is none or it cannot be read."""
    path = Path(path)
    if not path.exists():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (OSError, EOFError, ValueError, zipfile.BadZipFile) as e:
        log.error("checkpoint %s unreadable: %s", path, e)
        return None
