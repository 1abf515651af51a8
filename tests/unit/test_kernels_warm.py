"""fleet.supervisor.warm_seif_kernels: launchers compile the SEIF's kernels once, in a child,
before they start agents; at most once per process; never when MRSLAM_NUMBA=0; a failure is
reported and loses nothing (no process is started here: subprocess.run is replaced)."""

from __future__ import annotations

import subprocess
import sys

import pytest

from fleet import supervisor


@pytest.fixture
def runs(monkeypatch):
    calls = []
    result = {"rc": 0}

    def fake_run(argv, **kw):
        calls.append(argv)
        return subprocess.CompletedProcess(argv, result["rc"], "", "boom" if result["rc"] else "")

    monkeypatch.setattr(supervisor, "_KERNELS_WARM", False)
    monkeypatch.setattr(supervisor.subprocess, "run", fake_run)
    monkeypatch.delenv("MRSLAM_NUMBA", raising=False)
    return calls, result


def test_compiles_once_in_a_child_of_this_interpreter(runs):
    calls, _ = runs
    assert supervisor.warm_seif_kernels() is True
    assert supervisor.warm_seif_kernels() is True
    assert calls == [[sys.executable, "-m", "robot_agent.seif_kernels"]]


def test_mrslam_numba_0_runs_nothing(runs, monkeypatch):
    calls, _ = runs
    monkeypatch.setenv("MRSLAM_NUMBA", "0")
    assert supervisor.warm_seif_kernels() is True
    assert calls == []


def test_a_failed_compile_is_reported_and_tried_again_next_time(runs, caplog):
    calls, result = runs
    result["rc"] = 1
    assert supervisor.warm_seif_kernels() is False
    assert "could not be prepared" in caplog.text and "boom" in caplog.text
    result["rc"] = 0
    assert supervisor.warm_seif_kernels() is True
    assert len(calls) == 2


def test_says_before_a_cold_compile(runs, monkeypatch):
    said = []
    monkeypatch.setattr(supervisor, "_kernels_cached", lambda: False)
    supervisor.warm_seif_kernels(said.append)
    assert said and "compiling the SEIF kernels" in said[0]
    said.clear()
    monkeypatch.setattr(supervisor, "_KERNELS_WARM", False)
    monkeypatch.setattr(supervisor, "_kernels_cached", lambda: True)
    supervisor.warm_seif_kernels(said.append)
    assert said == []                       # a warm cache loads in about a second: nothing to say
