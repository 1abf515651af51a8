"""robot_agent.checkpoint and the agent core's state_dict: a checkpoint restores the filter
exactly (every array to the bit, so the map, the information form and the steps after it
are the same), a torn or foreign file is refused (None, a new map), and a failed save leaves
the old checkpoint in place with no temporary file behind."""

from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np
import pytest

from fleetlib import msgs
from robot_agent import checkpoint
from robot_agent.core import AgentCore
from robot_agent.seif import SEIFConfig

LANDMARKS = {1: (2.0, 0.5), 2: (2.0, -0.5), 3: (3.0, 1.5), 4: (-1.0, 2.0)}


def _core() -> AgentCore:
    return AgentCore("r1", "world", np.zeros(3), np.diag([0.05**2, 0.02**2]), SEIFConfig(max_active=2))


def _drive(core: AgentCore, k0: int, k1: int) -> None:
    """Steps k0..k1-1 of a robot on a circle (0.2 m/s, 0.1 rad/s) seeing the landmarks within 3 m."""
    rng = np.random.default_rng(k0)
    for k in range(k0, k1):
        t = 0.1 * (k + 1)
        th = 0.1 * t
        pose = np.array([2.0 * math.sin(th), 2.0 * (1 - math.cos(th)), th])
        dets = []
        for j, (lx, ly) in LANDMARKS.items():
            dx, dy = lx - pose[0], ly - pose[1]
            r = math.hypot(dx, dy)
            if r < 3.0:
                b = math.atan2(math.sin(math.atan2(dy, dx) - th), math.cos(math.atan2(dy, dx) - th))
                dets.append(msgs.Detection(id=j, range=r + 0.01 * rng.standard_normal(), bearing=b + 0.005 * rng.standard_normal()))
        core.on_detections(t, pose.tolist(), dets)


def _assert_same(a: dict, b: dict) -> None:
    assert set(a) == set(b)
    for k in a:
        assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape, k
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_a_checkpoint_restores_the_filter_exactly_and_it_continues_identically(tmp_path):
    core = _core()
    _drive(core, 0, 40)
    assert core.seif.n_landmarks >= 3
    path = tmp_path / "state" / "checkpoint.npz"   # the directory does not exist yet
    checkpoint.save(path, core.state_dict())
    assert [p.name for p in path.parent.iterdir()] == ["checkpoint.npz"]  # no temporary file left
    d = checkpoint.load(path)
    _assert_same(d, core.state_dict())

    back = _core()
    back.load_state_dict(d)
    _assert_same({k: v for k, v in back.state_dict().items() if k != "core.version"},
                 {k: v for k, v in core.state_dict().items() if k != "core.version"})
    assert back.version == core.version + 1   # a restored map announces itself as new
    # the start pose's heading anchor (robot_agent.anchoring) survives too
    assert core.posterior_anchor() is not None and back.posterior_anchor() == core.posterior_anchor()
    old = {k: v for k, v in d.items() if not k.startswith("core.anchor.")}
    older = _core()
    older.load_state_dict(old)        # a checkpoint from before the anchor: loads, no bound claimed
    assert older.anchor.landmark == {}
    m0, m1 = core.map_msg(4.0), back.map_msg(4.0)
    assert [l.id for l in m1.landmarks] == [l.id for l in m0.landmarks]
    for a, b in zip(m0.landmarks, m1.landmarks):
        np.testing.assert_array_equal(a.mean, b.mean)
    O0, xi0 = core.seif.information()
    O1, xi1 = back.seif.information()
    np.testing.assert_array_equal(O0.toarray(), O1.toarray())
    np.testing.assert_array_equal(xi0, xi1)
    # the same inputs after the restore give the same filter, bit for bit
    _drive(core, 40, 60)
    _drive(back, 40, 60)
    _assert_same({k: v for k, v in back.state_dict().items() if k != "core.version"},
                 {k: v for k, v in core.state_dict().items() if k != "core.version"})


def test_save_creates_missing_directories(tmp_path):
    path = tmp_path / "a" / "b" / "c" / "checkpoint.npz"
    checkpoint.save(path, {"a": np.arange(3)})
    np.testing.assert_array_equal(checkpoint.load(path)["a"], np.arange(3))


def test_the_temporary_file_lives_beside_the_checkpoint(tmp_path, monkeypatch):
    """Written next to the target (same file system: the rename is atomic), named after it."""
    seen = []
    real = checkpoint.os.replace

    def replace(src, dst):
        seen.append((Path(src), Path(dst)))
        real(src, dst)

    monkeypatch.setattr(checkpoint.os, "replace", replace)
    path = tmp_path / "state" / "checkpoint.npz"
    checkpoint.save(path, {"a": np.arange(3)})
    [(src, dst)] = seen
    assert dst == path and src.parent == path.parent
    assert src.name.startswith("checkpoint.npz.") and src.name.endswith(".tmp") and src.name != path.name


def test_an_interrupt_right_after_the_rename_propagates_unchanged(tmp_path, monkeypatch):
    """A signal between the rename and the return: the new checkpoint stands, the interrupt
    propagates (cleaning up the already renamed temporary file must not mask it)."""
    real = checkpoint.os.replace

    def replace(src, dst):
        real(src, dst)
        raise KeyboardInterrupt

    monkeypatch.setattr(checkpoint.os, "replace", replace)
    path = tmp_path / "checkpoint.npz"
    with pytest.raises(KeyboardInterrupt):
        checkpoint.save(path, {"a": np.arange(7)})
    np.testing.assert_array_equal(checkpoint.load(path)["a"], np.arange(7))
    assert [p.name for p in tmp_path.iterdir()] == ["checkpoint.npz"]


def test_saving_again_replaces_the_checkpoint(tmp_path):
    path = tmp_path / "checkpoint.npz"
    checkpoint.save(path, {"a": np.arange(3)})
    checkpoint.save(path, {"a": np.arange(5), "b": np.ones(2)})
    d = checkpoint.load(path)
    assert sorted(d) == ["a", "b"]
    np.testing.assert_array_equal(d["a"], np.arange(5))
    assert [p.name for p in tmp_path.iterdir()] == ["checkpoint.npz"]


def test_a_failed_save_keeps_the_old_checkpoint_and_leaves_no_temporary_file(tmp_path):
    path = tmp_path / "checkpoint.npz"
    checkpoint.save(path, {"a": np.arange(3)})

    class Boom:
        def __array__(self, *args, **kwargs):
            raise RuntimeError("disk on fire")

    with pytest.raises(RuntimeError, match="disk on fire"):
        checkpoint.save(path, {"a": np.arange(4), "b": Boom()})
    assert [p.name for p in tmp_path.iterdir()] == ["checkpoint.npz"]
    np.testing.assert_array_equal(checkpoint.load(path)["a"], np.arange(3))


def test_no_checkpoint_is_none(tmp_path):
    assert checkpoint.load(tmp_path / "none.npz") is None


@pytest.mark.parametrize("content", [b"", b"not a zip file at all", b"PK\x03\x04 torn"])
def test_a_torn_checkpoint_is_refused_and_logged(tmp_path, caplog, content):
    path = tmp_path / "checkpoint.npz"
    path.write_bytes(content)
    with caplog.at_level(logging.ERROR, logger="robot_agent.checkpoint"):
        assert checkpoint.load(path) is None
    [msg] = [r.getMessage() for r in caplog.records]
    head = f"checkpoint {path} unreadable: "
    assert msg.startswith(head) and msg[len(head):] not in ("", "None"), msg   # says why


def test_a_checkpoint_holding_pickled_objects_is_refused(tmp_path):
    """Loading never unpickles (a checkpoint is data, not code)."""
    path = tmp_path / "checkpoint.npz"
    np.savez(path, a=np.array([{"x": 1}], dtype=object))
    assert checkpoint.load(path) is None


def test_a_checkpoint_of_another_frame_is_refused_by_the_core(tmp_path):
    core = _core()
    _drive(core, 0, 10)
    checkpoint.save(tmp_path / "c.npz", core.state_dict())
    other = AgentCore("r1", "r1/start", np.zeros(3), np.diag([0.05**2, 0.02**2]), SEIFConfig(max_active=2))
    with pytest.raises(ValueError, match="frame"):
        other.load_state_dict(checkpoint.load(tmp_path / "c.npz"))
