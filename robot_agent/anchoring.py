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
- ``map_var(ids)``: the mean anchor of a map's landmarks, the variance of the map's rotation
  as a rigid fit with equal landmark weights sees it (each landmark's anchoring error, taken
  as fully shared by the map: a bound, not an estimate).

The merge takes the larger of this and the filter's claim as the width of a world-frame map's
heading prior, as a rotation about the robot's start position (merger.consensus.prepare).
"""

from __future__ import annotations

import math

import numpy as np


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
        """The anchoring heading variance of a map of landmarks ``ids`` (None: none anchored)."""
        v = [self.landmark[int(j)] for j in ids if int(j) in self.landmark]
        return float(np.mean(v)) if v else None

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
