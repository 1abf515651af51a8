"""docker/: the compose files validate with `docker-compose config` and match the fleet files; the
Dockerfile builds with either builder on any base and copies every package. (The real build and
run: test_docker_compose.py; docker/local_base.py's pieces: tests/unit/test_docker_local_base.py.)"""

from __future__ import annotations

import shutil
import subprocess
import sys
import tomllib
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
    # users' default: every service from the project's image, built on python:3.11-slim
    assert full.count("image: mrslam:latest") == 4 and "BASE: python:3.11-slim" in full
    assert "- router" in full and "eclipse/zenoh" not in full and "network_mode" not in full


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


@needs_compose
def test_host_network_compose_keeps_every_endpoint_on_loopback(tmp_path):
    host = compose_from_fleet.HostPorts(router=17001, sim=17002, agents={"turtlebot1": 17003, "turtlebot2": 17004})
    out = tmp_path / "compose.yaml"
    out.write_text(compose_from_fleet.compose_text(str(ROOT / "fleet.toml"), str(ROOT / "fleet.toml"),
                                                   context=str(ROOT), host=host))
    full = config(out)
    assert full.count("network_mode: host") == 4 and "network: host" in full and "ports:" not in full
    eps = [w for w in full.split() if w.startswith("tcp/")]
    assert len(eps) == 7 and all(e.startswith("tcp/127.0.0.1:170") for e in eps), eps
    assert "tcp/127.0.0.1:17003" in eps and eps.count("tcp/127.0.0.1:17001") == 4
    with pytest.raises(ValueError):
        compose_from_fleet.compose_text(str(ROOT / "fleet.toml"), "x", host=compose_from_fleet.HostPorts(1, 2, {"a": 3}))


@needs_compose
def test_zenoh_image_router_compose_validates(tmp_path):
    out = tmp_path / "compose.yaml"
    out.write_text(compose_from_fleet.compose_text(str(ROOT / "fleet.toml"), str(ROOT / "fleet.toml"),
                                                   context=str(ROOT), zenoh_image=True))
    full = config(out)
    assert "image: eclipse/zenoh:1.10.2" in full and "--no-multicast-scouting" in full


def test_dockerfile_installs_the_project_on_any_base():
    text = (DOCKER / "Dockerfile").read_text()
    assert text.startswith("#") and "ARG BASE=python:3.11-slim\nFROM ${BASE}" in text
    assert "pip install ." in text and 'ENTRYPOINT ["fleet"]' in text
    assert "--mount" not in text and "# syntax" not in text, "the classic builder must build it too"
    ignore = (ROOT / ".dockerignore").read_text().split()
    packages = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]
    top = {p.split(".")[0] for p in packages} | {"examples"}
    for pkg in sorted(top):
        assert f"COPY {pkg} ./{pkg}\n" in text, f"docker/Dockerfile does not copy {pkg}"
        assert f"!{pkg}" in ignore, f".dockerignore leaves {pkg} out of the build context"
