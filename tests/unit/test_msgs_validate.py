"""fleetlib.msgs.decode rejects a non-finite number anywhere in a message and names where."""

from __future__ import annotations

import math
import re

import pytest

from fleetlib import msgs
from fleetlib.errors import MessageError


def _dets(bearing=0.1, pose=(0.1, 0.2, 0.3), stamp=1.0):
    return msgs.Detections(stamp=stamp, detections=[msgs.Detection(range=1.0, bearing=0.2, id=1, pixels=9),
                                                    msgs.Detection(range=2.0, bearing=bearing, robot="r2", pixels=9)],
                           odom_pose=list(pose))


@pytest.mark.parametrize("bad", [math.inf, -math.inf, math.nan])
def test_non_finite_numbers_are_named_by_their_path(bad):
    assert msgs.decode(msgs.encode(_dets()), msgs.Detections) == _dets()
    for m, where in ((_dets(bearing=bad), "detections[1].bearing"), (_dets(pose=(0.0, bad, 0.0)), "odom_pose[1]"),
                     (_dets(stamp=bad), "stamp")):
        with pytest.raises(MessageError, match="^" + re.escape(where) + ": non-finite number"):
            msgs.decode(msgs.encode(m), msgs.Detections)
    lm = msgs.Map(stamp=0.0, frame="r/start", pose=[0.0, 0.0, 0.0], pose_cov=[[1.0, 0.0, 0.0]] * 3,
                  landmarks=[msgs.LandmarkEstimate(id=3, mean=[1.0, 2.0], cov=[[1.0, 0.0], [0.0, bad]])])
    with pytest.raises(MessageError, match=r"^landmarks\[0\]\.cov\[1\]\[1\]: non-finite number"):
        msgs.decode(msgs.encode(lm), msgs.Map)
