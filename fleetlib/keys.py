"""Every key expression of the project is built here, and nowhere else.

The contract is docs/interfaces.md ("Keys"): ``robot/<name>/<topic>`` per robot and
``sim/...`` for evaluation. Robot names are single key chunks.
"""

from __future__ import annotations

import re

_CHUNK = re.compile(r"^[A-Za-z0-9_-]+$")

ROBOT_PREFIX = "robot"
SIM_CLOCK = "sim/clock"
SIM_WORLD = "sim/world"
SIM_STATUS = "sim/status"
SIM_READY = "sim/ready"


def is_valid_chunk(name: str) -> bool:
    """True when ``name`` is one Zenoh key chunk: letters, digits, '_' or '-'."""
    return isinstance(name, str) and bool(_CHUNK.match(name))


def _robot(name: str, topic: str) -> str:
    if not is_valid_chunk(name):
        raise ValueError(f"robot name {name!r} is not a single key chunk (letters, digits, '_' or '-')")
    return f"{ROBOT_PREFIX}/{name}/{topic}"


def odom(name: str) -> str:
    return _robot(name, "odom")


def robot_any(name: str) -> str:
    """robot/<name>/*: one subscriber for a robot's inputs keeps their publisher's order
    (two subscribers may deliver on two threads, out of order across the keys)."""
    return _robot(name, "*")


def camera(name: str) -> str:
    return _robot(name, "camera")


def cmd_vel(name: str) -> str:
    return _robot(name, "cmd_vel")


def detections(name: str) -> str:
    return _robot(name, "detections")


def beacon(name: str) -> str:
    """A robot's sparse detections for far peers' safety stops (robot_agent.peer_feed)."""
    return _robot(name, "beacon")


def landmarks(name: str) -> str:
    return _robot(name, "landmarks")


def map_(name: str) -> str:
    return _robot(name, "map")


def merged(name: str) -> str:
    return _robot(name, "merged")


def posterior(name: str) -> str:
    return _robot(name, "posterior")


# The query parameter that asks a posterior in the packed form agents exchange
# (``PackedPosterior/1``, merger.packed); without it the reply is the contract's ``Posterior/1``.
POSTERIOR_FORM_PARAM = "form"
POSTERIOR_PACKED = "packed"


def posterior_packed(name: str) -> str:
    """Selector of ``name``'s posterior in the packed form (same key, so the same access rules)."""
    return f"{posterior(name)}?{POSTERIOR_FORM_PARAM}={POSTERIOR_PACKED}"


MERGED_VIEWER_PARAM = "for"


def merged_for(name: str, viewer: str) -> str:
    """Selector of ``name``'s merged map as ``viewer`` would compute it in its own frame (merge
    turns: the member that computed the consensus serves each other member its view); a robot
    that did not compute its map, or an older agent, answers with its merged map as published."""
    return f"{merged(name)}?{MERGED_VIEWER_PARAM}={viewer}"


def alive(name: str) -> str:
    return _robot(name, "alive")


def pose(name: str) -> str:
    """The agent's pose estimate after every filter step (extension): frame, pose, pose_cov."""
    return _robot(name, "pose")


def stats(name: str) -> str:
    """Agent statistics (update times per measurement, drop counters): an extension of the contract."""
    return _robot(name, "stats")


def frame_ack(name: str) -> str:
    """Lockstep: an agent says which camera frame it has consumed (extension)."""
    return _robot(name, "frame_ack")


SIM_PREFIX = "sim"
TRUTH_PREFIX = f"{SIM_PREFIX}/truth"


def truth(name: str) -> str:
    if not is_valid_chunk(name):
        raise ValueError(f"robot name {name!r} is not a single key chunk")
    return f"{TRUTH_PREFIX}/{name}"


def all_robots(topic: str) -> str:
    """``robot/*/<topic>``: the key expression of one topic of every robot."""
    if not is_valid_chunk(topic):
        raise ValueError(f"topic {topic!r} is not a single key chunk")
    return f"{ROBOT_PREFIX}/*/{topic}"


ALL_ROBOTS_LANDMARKS = all_robots("landmarks")
ALL_ROBOTS_ALIVE = all_robots("alive")
ALL_ROBOTS_POSE = all_robots("pose")
ALL_ROBOTS_DETECTIONS = all_robots("detections")
ALL_ROBOTS_BEACON = all_robots("beacon")
ALL_ROBOTS_FRAME_ACK = all_robots("frame_ack")
ALL_ROBOTS_MAP = all_robots("map")
ALL_ROBOTS_MERGED = all_robots("merged")
ALL_ROBOTS_CAMERA = all_robots("camera")
ALL_TRUTH = f"{TRUTH_PREFIX}/*"
EVERYTHING = "**"


def is_truth(key: str) -> bool:
    """True for ``sim/truth/<name>``."""
    return str(key).startswith(f"{TRUTH_PREFIX}/")


def is_sim(key: str) -> bool:
    """True for the simulator's evaluation keys ``sim/...``."""
    return str(key).startswith(f"{SIM_PREFIX}/")


def robot_of(key: str) -> str | None:
    """The robot name in ``robot/<name>/...``, else None."""
    parts = str(key).split("/")
    if len(parts) >= 3 and parts[0] == ROBOT_PREFIX:
        return parts[1]
    if len(parts) == 3 and f"{parts[0]}/{parts[1]}" == TRUTH_PREFIX:
        return parts[2]
    return None

# Patterns of the access-control rules (fleetlib.security)
ALL_ROBOTS = f"{ROBOT_PREFIX}/**"
ALL_ROBOTS_ODOM = f"{ROBOT_PREFIX}/*/odom"
ALL_ROBOTS_CAMERA = f"{ROBOT_PREFIX}/*/camera"
ALL_ROBOTS_CMD_VEL = f"{ROBOT_PREFIX}/*/cmd_vel"
ALL_ROBOTS_FRAME_ACK = f"{ROBOT_PREFIX}/*/frame_ack"
ALL_SIM = "sim/**"
