"""docker/: the compose files validate with `docker-compose config` and match the fleet files."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from testkit import ROOT

DOCKER = ROOT / "docker"
sys.path.insert(0, str(DOCKER))

import compose_from_fleet  # noqa: E402

COMPOSE = shutil.which("docker-compose")
needs_compose = pytest.mark.skipif(COMPOSE is None, reason="the docker-compose binary is not installed "
                                   "(Debian package docker-compose; CI installs it)")


def config(path: Path, *extra: str) -> str:
    r = subprocess.run([COMPOSE, "-f", str(path), "config", *extra], cwd=path.parent, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    return r.stdout


def test_compose_yaml_is_generated_from_fleet_toml():
    want = compose_from_fleet.compose_text(str(ROOT / "fleet.toml"), "../fleet.toml")
    assert (DOCKER / "compose.yaml").read_text() == want, \
        "docker/compose.yaml is stale: python docker/compose_from_fleet.py fleet.toml -o docker/compose.yaml"


@needs_compose
def test_committed_compose_validates():
    services = config(DOCKER / "compose.yaml", "--services").split()
    assert sorted(services) == ["agent-turtlebot1", "agent-turtlebot2", "sim", "zenoh-router"]
    full = config(DOCKER / "compose.yaml")
    assert "tcp/zenoh-router:7447" in full and "/state/turtlebot2" in full
    assert "127.0.0.1:7447" in full.replace(" ", "") or "host_ip: 127.0.0.1" in full


@needs_compose
def test_generated_three_robot_compose_validates(tmp_path):
    out = DOCKER / "compose.test-three.yaml"      # inside docker/ so the build context resolves
    try:
        text = compose_from_fleet.compose_text(str(ROOT / "examples" / "three_turtlebots.toml"),
                                               "../examples/three_turtlebots.toml")
        out.write_text(text)
        services = config(out, "--services").split()
        assert sorted(services) == ["agent-turtlebot1", "agent-turtlebot2", "agent-turtlebot3", "sim", "zenoh-router"]
    finally:
        out.unlink(missing_ok=True)


def test_dockerfile_installs_the_project():
    text = (DOCKER / "Dockerfile").read_text()
    assert text.startswith("#") and "FROM python:3.11-slim" in text
    assert "pip install ." in text and 'ENTRYPOINT ["fleet"]' in text
    for pkg in ("fleetlib", "sim_server", "robot_agent", "merger", "datasets"):
        assert f"COPY {pkg} " in text
