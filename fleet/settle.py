"""The end of a run: wait until every agent's merge has caught up with the fleet's final state.

When the simulator (or a replay) stops, the agents still hold posteriors their peers have not
pulled, and merge rounds run on wall-clock time (every 0.5 s, a peer pulled at most once a
second). Stopping the agents at once would record merged maps of some earlier instant, or none
when a robot's first merge was due in the last second. ``wait`` watches the agents' stats
(``robot/<name>/stats``, AgentStats: ``revision``, ``posterior_current`` and the last merge
round's ``merge_seen``, ``merge_held``, ``merge_due``) and returns once ``pending`` finds
nothing left, or after ``timeout_s``.

An agent is settled when
- its last step is the last pose it published, and the posterior it serves includes it;
- merging is off (``merge_rounds`` = -1), or its last merge round saw every robot's final
  revision (its own included), held the final revision of every posterior it merged, and had no
  linked peer left to pull (``merge_due`` empty): its merged map is the one it would keep.

Pure: ``pending`` reads plain dicts; ``wait`` polls a recorder (``fleet.recorder``).
"""

from __future__ import annotations

import time
from collections.abc import Callable

DEFAULT_TIMEOUT_S = 15.0


def pending(stats: dict[str, dict | None], last_pose: dict[str, float]) -> dict[str, str]:
    """{robot: what it still waits for} over the robots in ``stats`` (AgentStats as dicts, None
    when none arrived); ``last_pose``: the stamp of each robot's last published pose."""
    out: dict[str, str] = {}
    final = {n: st.get("revision", -1) for n, st in stats.items()
             if st is not None and st.get("posterior_current")
             and st.get("stamp", 0.0) >= last_pose.get(n, float("-inf")) - 1e-9}
    for n, st in sorted(stats.items()):
        if st is None:
            out[n] = "no stats yet"
        elif n not in final:
            out[n] = "its posterior of the last step"
        elif st.get("merge_rounds", -1) < 0:
            continue
        elif st.get("merge_due"):
            out[n] = "the posteriors of " + ", ".join(sorted(st["merge_due"]))
        else:
            seen, held = st.get("merge_seen") or {}, st.get("merge_held") or {}
            stale = sorted(p for p, rev in final.items() if p in seen and seen[p] != rev)
            stale += sorted(p for p, rev in held.items() if p in final and final[p] != rev and p not in stale)
            if stale:
                out[n] = "a merge round with the final posteriors of " + ", ".join(stale)
    return out


def wait(rec, names: list[str], timeout_s: float = DEFAULT_TIMEOUT_S,
         stop: Callable[[], bool] = lambda: False, poll_s: float = 0.1) -> dict:
    """Poll ``rec`` (a RunRecorder) until ``pending`` is empty, ``stop()`` or ``timeout_s``.
    Returns {"settled": bool, "seconds": s, "pending": {robot: reason}} for run.json."""
    t0 = time.monotonic()
    left: dict[str, str] = {}
    while True:
        robots = {n: rec.robots.get(n) for n in names}
        left = pending({n: (r.stats if r is not None else None) for n, r in robots.items()},
                       {n: r.last_pose_stamp for n, r in robots.items() if r is not None})
        if not left or stop() or time.monotonic() - t0 >= timeout_s:
            break
        time.sleep(poll_s)
    return {"settled": not left, "seconds": round(time.monotonic() - t0, 2), "pending": left}
