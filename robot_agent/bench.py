"""`fleet bench seif`: per-step time of SEIF and EKF against map size, side by side.

World: N landmarks along a circular corridor (spacing 0.5 m, alternately 1 m left and
right of the path); the robot drives the corridor 1 m per step and measures the
``obs_per_step`` nearest landmarks ahead (a fixed number per step, 2 of them new). The map
grows to N landmarks over one lap; the timed steps are the last ``timed_steps`` of the
lap, when the map holds (almost) N landmarks. A step is motion + measurement +
sparsification + amortized recovery (``SEIF.step``; for the EKF, prediction + update).
Memory: tracemalloc's count of what the filter holds after the lap, divided by N.
"""

from __future__ import annotations

import copy
import gc
import math
import time
import tracemalloc

import numpy as np

from .ekf import EKF
from .seif import SEIF, SEIFConfig, kernels_available

SPACING_M = 0.5
STEP_M = 1.0
DT_S = 1.0
LATERAL_M = 1.0


def corridor(n: int) -> tuple[np.ndarray, float]:
    """Landmark positions (n, 2) and the radius of the circular corridor."""
    circumference = max(n * SPACING_M, 40.0)
    R = circumference / (2 * math.pi)
    s = (np.arange(n) + 0.5) * SPACING_M
    a = s / R
    off = np.where(np.arange(n) % 2 == 0, LATERAL_M, -LATERAL_M)
    return np.c_[(R + off) * np.cos(a), (R + off) * np.sin(a)], R


def _measurements(pos, R, k, landmarks, obs, rng, range_sigma, bearing_sigma):
    """The obs nearest landmarks ahead of arc position k*STEP_M (ids = index)."""
    first = int(k * STEP_M / SPACING_M)
    ids = [i for i in range(first, first + obs) if i < len(landmarks)]
    out = []
    for i in ids:
        d = landmarks[i] - pos[:2]
        r = math.hypot(d[0], d[1])
        b = math.atan2(d[1], d[0]) - pos[2]
        b = (b + math.pi) % (2 * math.pi) - math.pi
        out.append((i, r + range_sigma * rng.standard_normal(), b + bearing_sigma * rng.standard_normal()))
    return out


def run_one(kind: str, n: int, obs_per_step: int = 4, timed_steps: int = 200, max_active: int = 8, seed: int = 0) -> dict:
    rng = np.random.default_rng([seed, n])
    landmarks, R = corridor(n)
    steps = int(math.ceil(n * SPACING_M / STEP_M))
    Q = np.diag([0.05**2, 0.02**2])
    pose0 = (R, 0.0, math.pi / 2)
    gc.collect()
    tracemalloc.start()
    base = tracemalloc.get_traced_memory()[0]
    if kind == "seif":
        f = SEIF(pose0=pose0, Q=Q, config=SEIFConfig(max_active=max_active))
    else:
        f = EKF(pose0=pose0, Q=Q)
    tracemalloc.stop()  # tracing slows every allocation: measure the size after the run
    u = (STEP_M / DT_S, (STEP_M / DT_S) / R)
    times = []
    t_first = max(0, steps - timed_steps)
    for k in range(steps):
        # the robot drives the corridor exactly (the filter's own noise model is exercised
        # by the consistency study); measurements are noisy
        a = (k + 1) * STEP_M / R
        pos = np.array([R * math.cos(a), R * math.sin(a), a + math.pi / 2])
        z = _measurements(pos, R, k + 1, landmarks, obs_per_step, rng, 0.05, 0.02)
        t0 = time.perf_counter()
        f.step(u, DT_S, z)
        if k >= t_first:
            times.append(time.perf_counter() - t0)
    out = {
        "step_ms": float(np.median(times) * 1e3),
        "step_ms_p90": float(np.percentile(times, 90) * 1e3),
        "landmarks": int(f.n_landmarks),
        "timed_steps": len(times),
    }
    # memory held by the filter: what a deep copy of it allocates, under tracemalloc
    size = held_bytes(f)
    del base
    out["bytes_per_landmark"] = float(size / max(1, f.n_landmarks))
    # the fixed part (an empty filter: Python objects, config, noise matrices) and the slope
    fixed = held_bytes(SEIF(pose0=pose0, Q=Q, config=SEIFConfig(max_active=max_active)) if kind == "seif"
                       else EKF(pose0=pose0, Q=Q))
    out["fixed_bytes"] = int(fixed)
    out["bytes_per_landmark_marginal"] = float((size - fixed) / max(1, f.n_landmarks))
    if kind == "seif":
        out["stored_blocks"] = int(f.nnz_blocks())
        out["active"] = len(f.active_ids)
    return out


def held_bytes(obj) -> int:
    """The bytes ``obj`` holds: what tracemalloc counts while a deep copy of it is made (the
    figure ``fleet bench seif`` and the README report; tests/unit/test_seif.py checks it)."""
    gc.collect()
    tracemalloc.start()
    try:
        s0 = tracemalloc.get_traced_memory()[0]
        clone = copy.deepcopy(obj)
        size = tracemalloc.get_traced_memory()[0] - s0
    finally:
        tracemalloc.stop()
    del clone
    return int(size)


def run(counts=(10, 100, 1000, 2000, 10000), ekf_max: int = 2000, obs_per_step: int = 4, timed_steps: int = 200,
        max_active: int = 8, seed: int = 0, progress=None) -> dict:
    """The benchmark JSON: {"seif": {N: {...}}, "ekf": {N: {...}}, "ratios": {...}, "setup": {...}}."""
    if kernels_available():
        from .seif_kernels import warm

        warm()  # compile (or load) the kernels before anything is timed
    result: dict = {"seif": {}, "ekf": {}}
    for n in counts:
        for kind in ("seif", "ekf"):
            if kind == "ekf" and n > ekf_max:
                continue
            if progress:
                progress(f"{kind} N={n}")
            result[kind][str(n)] = run_one(kind, n, obs_per_step, timed_steps if kind == "seif" else min(timed_steps, 30),
                                          max_active, seed)
    s, e = result["seif"], result["ekf"]
    ratios = {}
    if "100" in s and str(max(counts)) in s:
        ratios[f"seif_step_{max(counts)}_over_100"] = s[str(max(counts))]["step_ms"] / s["100"]["step_ms"]
    for n in e:
        if n in s:
            ratios[f"ekf_over_seif_at_{n}"] = e[n]["step_ms"] / s[n]["step_ms"]
    if "10" in e and str(max(counts)) in s:
        # the constant-time claim at its sharpest: the largest SEIF map against the smallest EKF map
        ratios[f"ekf10_over_seif{max(counts)}"] = e["10"]["step_ms"] / s[str(max(counts))]["step_ms"]
    result["ratios"] = ratios
    result["setup"] = {
        "obs_per_step": obs_per_step, "new_per_step": int(STEP_M / SPACING_M), "max_active": max_active,
        "recovery": SEIFConfig().recovery, "timed_steps_seif": timed_steps, "timed_steps_ekf": min(timed_steps, 30),
        "seif_kernels": "compiled (numba)" if kernels_available() else "numpy",
        "world": "circular corridor, landmarks every 0.5 m, robot 1 m per step",
    }
    return result


# ---------------------------------------------------------------------------------------
# Two robots' posteriors for `fleet bench merge` (built by running the SEIF, as agents do)


def two_robot_posteriors(n: int, max_active: int = 8, obs_per_step: int = 4, seed: int = 0):
    """(posterior of "a", posterior of "b", true T_a_b): two SEIF maps of ``n`` landmarks each,
    half of them common, each in its robot's start frame.

    World: the corridor of ``1.5 n`` landmarks. Robot a drives past landmarks 0 .. n-1, robot
    b starts where a's stretch is half done and drives past n/2 .. 3n/2 - 1; each measures the
    ``obs_per_step`` landmarks of its own stretch from beside it on, 1 m per step, noisy range
    and bearing, exact motion. Each SEIF starts at (0, 0, 0) of its own start frame, and the
    posterior is what an agent publishes: (Omega, xi) with the exact mean mu = Omega^-1 xi.
    """
    from fleetlib.se2 import between
    from merger.posterior import LocalPosterior, default_frame

    total = n + n // 2
    landmarks, R = corridor(total)
    rng = np.random.default_rng([seed, n, 7])
    Q = np.diag([0.05**2, 0.02**2])
    out = []
    starts = []
    for name, lo in (("a", 0), ("b", n // 2)):
        hi = lo + n
        s0 = lo * SPACING_M
        a0 = s0 / R
        start = np.array([R * math.cos(a0), R * math.sin(a0), a0 + math.pi / 2])
        starts.append(start)
        f = SEIF(pose0=(0.0, 0.0, 0.0), Q=Q, config=SEIFConfig(max_active=max_active))
        u = (STEP_M / DT_S, (STEP_M / DT_S) / R)
        steps = int(math.ceil(n * SPACING_M / STEP_M))
        for k in range(steps):
            s = s0 + (k + 1) * STEP_M
            a = s / R
            pos = np.array([R * math.cos(a), R * math.sin(a), a + math.pi / 2])
            first = int(round((s - STEP_M) / SPACING_M))  # from the landmarks beside the robot on
            z = []
            for i in range(first, min(first + obs_per_step, hi)):
                d = landmarks[i] - pos[:2]
                b = (math.atan2(d[1], d[0]) - pos[2] + math.pi) % (2 * math.pi) - math.pi
                z.append((i, math.hypot(d[0], d[1]) + 0.05 * rng.standard_normal(), b + 0.02 * rng.standard_normal()))
            f.step(u, DT_S, z)
        Omega, xi = f.information()
        out.append(LocalPosterior(robot=name, frame=default_frame(name), ids=np.asarray(f.ids, dtype=np.int64),
                                  Omega=Omega, xi=xi, mu=f.exact_mean(), version=steps, stamp=float(steps)))
    return out[0], out[1], between(starts[0], starts[1])
