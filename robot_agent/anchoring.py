"""How well a robot's start pose pins the heading of its map: a consistent bound (pure).

With a known start pose, a map sits in the world frame up to the heading the robot drifted
before it mapped: every landmark is placed with the robot's heading error at that moment,
and later measurements of the same landmarks keep the map consistent with itself, not with
the world. The filter's own covariance says how well the start pose pins the map, but
EKF-SLAM linearised at the latest estimates gains spurious heading information (Huang,
Mourikis & Roumeliotis, IJRR 2010): on MR.CLAM Dataset 1 the posteriors claimed 0.01-0.03 rad
for maps rotated by up to 0.5 rad (docs/mrclam.md, "Windows of Dataset 1").

This tracker keeps, with no linearisation at all, the heading variance the odometry allows:

- motion adds the motion model's heading variance of the step (R[2, 2], the filter's own R);
- a new landmark is *anchored* at the robot's heading variance when it is first used;
- a measurement of a landmark already in the map re-anchors the robot: its heading can be no
  worse known than that landmark's anchor (``var = min(var, anchor_j)``);
- ``map_var(ids)``: the harmonic mean of the anchors of a map's landmarks, N / sum(1 / v_j):
  the information-weighted average, so that a map whose robot met some landmarks early (and
  re-observed them) is pinned mostly by those. It is a bound, not an estimate: each anchoring
  error is taken as shared by the whole map, not averaged out over its landmarks. The
  harmonic mean was chosen over the plain mean, the median and the geometric mean on windows
  of MR.CLAM Dataset 1 (docs/mrclam.md): it was as good or better on every window.

The merge takes the larger of this and the filter's claim as the width of a world-frame map's
heading prior, as a rotation about the robot's start position (merger.consensus.prepare).
"""

from __future__ import annotations

import math

import numpy as np

VAR_MIN = 1e-12     # rad^2: an anchor at the start pose itself (the harmonic mean needs > 0)


class HeadingAnchor:
    def __init__(self, var0: float = 0.0) -> None:
        if not (math.isfinite(var0) and var0 >= 0.0):
            raise ValueError(f"initial heading variance must be >= 0, got {var0}")
        self.var = float(var0)                  # the robot's heading variance now (rad^2)
        self.landmark: dict[int, float] = {}    # landmark id -> heading variance when anchored

    def motion(self, heading_var: float) -> None:
        """A motion step that added ``heading_var`` (rad^2) of heading noise."""
        if heading_var > 0.0 and math.isfinite(heading_var):
            self.var += float(heading_var)

    def measured(self, known_ids, new_ids) -> None:
        """A filter update with measurements of landmarks already mapped (``known_ids``) and of
        landmarks it initialised (``new_ids``)."""
        anchors = [self.landmark[int(j)] for j in known_ids if int(j) in self.landmark]
        if anchors:
            self.var = min(self.var, min(anchors))
        for j in new_ids:
            self.landmark.setdefault(int(j), self.var)

    def map_var(self, ids) -> float | None:
        """The anchoring heading variance of a map of landmarks ``ids``: the harmonic mean of
        their anchors (module docstring); None when none is anchored."""
        v = np.array([self.landmark[int(j)] for j in ids if int(j) in self.landmark], dtype=float)
        if not len(v):
            return None
        return float(len(v) / np.sum(1.0 / np.maximum(v, VAR_MIN)))

    # checkpoint
    def state(self) -> dict[str, np.ndarray]:
        ids = np.array(sorted(self.landmark), dtype=np.int64)
        return {"anchor.var": np.array([self.var]), "anchor.ids": ids,
                "anchor.vals": np.array([self.landmark[int(j)] for j in ids], dtype=float)}

    @classmethod
    def from_state(cls, d: dict) -> "HeadingAnchor":
        a = cls(float(np.asarray(d["anchor.var"]).reshape(-1)[0]))
        a.landmark = {int(j): float(v) for j, v in zip(np.asarray(d["anchor.ids"]), np.asarray(d["anchor.vals"]))}
        return a
