"""`fleet replay`: a short `fleet up` recording played into fresh agents gives the maps of the
source run, and twice gives the same maps.

The replay plays the detections the source agents published (one per filter step) and their
odometry, so the replayed filters take the same steps. Measured: replay against the source run
and replay against replay agree to better than 1e-5 m. Not bit for bit by construction: without
a camera the replaying agent also steps on odometry alone when no detections came for 0.15 s
(robot_agent/core.py, IDLE_STEP_S), which a source agent that skipped frames under load did
not; the bounds (5 mm against the source, 1 mm between replays) leave room for that.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
from testkit import ROOT, fleet_cmd, free_port, scaled

from fleet import replay
from fleetlib.config import load, loads

pytestmark = pytest.mark.slow

FLEET = ROOT / "fleet.toml"
NAMES = ["turtlebot1", "turtlebot2"]
REPLAY_VS_SOURCE_M = 0.005
REPLAY_VS_REPLAY_M = 0.001


def fleet(*args: str, cwd: Path, timeout: float = 240) -> subprocess.CompletedProcess:
    return subprocess.run(fleet_cmd(*args), cwd=cwd, capture_output=True, text=True,
                          timeout=scaled(timeout))


def own_maps(rd: Path) -> dict[str, dict[int, np.ndarray]]:
    out = {}
    for n in NAMES:
        m = json.loads((rd / "robots" / n / "map.json").read_text())
        out[n] = {lm["id"]: np.array(lm["mean"]) for lm in m["landmarks"]}
    return out


def test_derived_fleet_round_trips():
    cfg = load(FLEET)
    text = replay.derived_fleet(cfg, camera=False)
    back = loads(text, "derived.toml")
    assert back.sensors.camera.enabled is False
    assert back.robots == cfg.robots and back.world == cfg.world and back.slam == cfg.slam


def test_replay_twice_gives_the_same_maps(tmp_path):
    src = tmp_path / "src"
    r = fleet("up", str(FLEET), "--duration", "10", "--run-dir", str(src), "--listen", f"tcp/127.0.0.1:{free_port()}",
              "--no-progress", "--no-report", cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    maps = []
    for k in (1, 2):
        rd = tmp_path / f"replay{k}"
        r = fleet("replay", str(src / "recording.mcap"), "--speed", "0", "--run-dir", str(rd), "--no-progress",
                  *(["--no-report"] if k == 2 else []), cwd=tmp_path)
        assert r.returncode == 0, r.stderr[-3000:]
        meta = json.loads((rd / "run.json").read_text())
        assert meta["kind"] == "replay" and meta["status"] == "finished" and meta["stalls"] == 0
        assert meta["played"] > 100
        maps.append(own_maps(rd))
        for n in NAMES:
            d = rd / "robots" / n
            assert (d / "estimate.tum").stat().st_size > 0 and (d / "truth.tum").stat().st_size > 0
        assert "camera off" in (rd / "fleet.toml").read_text()
    assert (tmp_path / "replay1" / "report.json").exists()
    source = own_maps(src)
    for n in NAMES:
        assert maps[0][n].keys() == source[n].keys(), (n, sorted(maps[0][n]), sorted(source[n]))
        diff = max(float(np.hypot(*(maps[0][n][j] - source[n][j]))) for j in source[n])
        print(f"{n}: replay vs source run, largest landmark difference {diff:.2e} m")
        for lid in source[n]:
            np.testing.assert_allclose(maps[0][n][lid], source[n][lid], rtol=0, atol=REPLAY_VS_SOURCE_M,
                                       err_msg=f"{n} landmark {lid}: replay vs the source run")
    for n in NAMES:
        assert maps[0][n], f"{n} mapped nothing"
        assert maps[0][n].keys() == maps[1][n].keys()
        for lid in maps[0][n]:
            np.testing.assert_allclose(maps[0][n][lid], maps[1][n][lid], rtol=0, atol=REPLAY_VS_REPLAY_M,
                                       err_msg=f"{n} landmark {lid}")


def test_bad_inputs(tmp_path):
    assert replay.main([str(tmp_path / "none.mcap")]) == 2
    (tmp_path / "recording.mcap").write_bytes(b"")
    assert replay.main([str(tmp_path)]) == 2            # no fleet.toml beside it
    assert replay.main([str(tmp_path), "--fleet", str(FLEET), "--speed", "-1"]) == 2
