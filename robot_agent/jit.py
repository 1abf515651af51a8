"""numba for the compiled kernels (robot_agent.seif_kernels, robot_agent.detect_kernels), or not.

``AVAILABLE`` is False without numba installed or with ``MRSLAM_NUMBA=0`` in the environment;
``jit`` then returns the function unchanged and the callers use their numpy code instead.
Compiled code is cached on disk next to each kernel module (``cache=True``).
"""

from __future__ import annotations

import os

try:  # pragma: no cover - depends on the installation
    if os.environ.get("MRSLAM_NUMBA", "1") == "0":
        raise ImportError("disabled by MRSLAM_NUMBA=0")
    import numba

    AVAILABLE = True
except ImportError:  # pragma: no cover
    numba = None
    AVAILABLE = False


def jit(fn):
    """``numba.njit(cache=True, nogil=True)``, or ``fn`` itself without numba."""
    if numba is None:
        return fn
    return numba.njit(cache=True, nogil=True)(fn)
