"""Shared fixtures. tests/unit/ starts no processes; tests/integration/ starts real ones
(`fleet sim`, `fleet agent`, `fleet up`, Zenoh sessions, docker-compose, network namespaces).

The helpers themselves live in tests/testkit.py (this directory is on sys.path because this
conftest lives here): ``from testkit import free_port, wait_for, num_jac, fleet_toml, ...``.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import testkit


@pytest.fixture
def fleet_file(tmp_path: Path):
    """A factory: ``fleet_file(robots, landmarks, *, walls=..., tables=..., name="fleet.toml")``
    writes ``testkit.fleet_toml(...)`` into the test's tmp_path and returns the path."""

    def make(*args, name: str = "fleet.toml", **kwargs) -> Path:
        return testkit.write_fleet(tmp_path / name, *args, **kwargs)

    return make


@pytest.fixture
def experiment(tmp_path: Path):
    """A factory for running fleets: ``experiment(fleet_path, **kw)`` -> a started
    ``testkit.Experiment`` (agents alive, then the simulator); every one is stopped at teardown."""
    started: list[testkit.Experiment] = []

    def start(fleet: Path, workdir: Path | None = None, **kwargs) -> testkit.Experiment:
        exp = testkit.Experiment(fleet, workdir or tmp_path, **kwargs)
        started.append(exp)
        exp.start()
        return exp

    yield start
    for exp in started:
        exp.stop()


def pytest_sessionstart(session):
    """Compile the SEIF's kernels once before any test starts agents (on a fresh clone, about
    20 s; agents started together would otherwise each compile them at once)."""
    from fleet.supervisor import warm_seif_kernels

    warm_seif_kernels()
