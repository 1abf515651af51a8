"""docker/: the compose files validate with `docker-compose config` and match the fleet files; the
Dockerfile builds with either builder on any base; docker/local_base.py reads apt's mirror and
this machine's pip configuration correctly. (The real build and run: tests/integration/
test_docker_compose.py.)"""

from __future__ import annotations

import shutil
import subprocess
import sys
import threading
import urllib.error
import urllib.request
from pathlib import Path

import pytest
from testkit import ROOT

DOCKER = ROOT / "docker"
sys.path.insert(0, str(DOCKER))

import compose_from_fleet  # noqa: E402
import local_base  # noqa: E402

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
    for pkg in ("fleetlib", "sim_server", "robot_agent", "merger", "datasets", "examples"):
        assert f"COPY {pkg} " in text and f"!{pkg}" in ignore


def test_apt_mirror_from_one_line_and_deb822_sources(tmp_path):
    etc = tmp_path / "apt"
    (etc / "sources.list.d").mkdir(parents=True)
    (etc / "sources.list").write_text("# nothing here\ndeb-src http://src.example/debian bookworm main\n")
    (etc / "sources.list.d" / "a.sources").write_text(
        "Types: deb\nURIs: http://other.example/debian\nSuites: trixie\nComponents: main\n\n"
        "Enabled: no\nTypes: deb\nURIs: http://off.example/debian\nSuites: bookworm\nComponents: main\n\n"
        "Types: deb deb-src\nURIs: http://mirror.example/debian\nSuites: bookworm bookworm-updates\n"
        "Components: main contrib\n")
    assert local_base.apt_mirror("bookworm", etc) == "http://mirror.example/debian"
    (etc / "sources.list").write_text("deb [signed-by=/k.gpg] http://line.example/debian bookworm main\n")
    assert local_base.apt_mirror("bookworm", etc) == "http://line.example/debian"
    with pytest.raises(local_base.BuildError, match="no apt source"):
        local_base.apt_mirror("sid", etc)


def test_pip_config_files_are_copied_and_local_indexes_served(tmp_path):
    (tmp_path / "idx" / "simple").mkdir(parents=True)
    (tmp_path / "wheels").mkdir()
    ca = tmp_path / "ca.pem"
    ca.write_text("x")
    conf = {"global": {"cert": str(ca), "extra-index-url": f"file://{tmp_path}/idx/simple https://pkgs.example/simple",
                       "find-links": str(tmp_path / "wheels"), "timeout": "60"},
            "install": {"no-binary": ":none:"}}
    text, copies, serve = local_base.rewrite_pip_config(conf, "http://127.0.0.1:9", "/etc/x")
    assert copies == {"/etc/x/0-ca.pem": str(ca)}
    assert serve == sorted([str(tmp_path / "idx"), str(tmp_path / "wheels")])
    assert f"extra-index-url = http://127.0.0.1:9{tmp_path}/idx/simple/ https://pkgs.example/simple" in text
    assert f"find-links = http://127.0.0.1:9{tmp_path}/wheels/" in text
    assert "cert = /etc/x/0-ca.pem" in text and "timeout = 60" in text and "[install]\nno-binary = :none:" in text


def test_loopback_file_server_serves_only_the_named_folders(tmp_path):
    (tmp_path / "served").mkdir()
    (tmp_path / "served" / "a.whl").write_bytes(b"wheel")
    (tmp_path / "secret.txt").write_text("no")
    srv = local_base._LoopbackFiles(("127.0.0.1", 0), local_base._handler([str(tmp_path / "served")]))
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    base = f"http://127.0.0.1:{srv.server_address[1]}"
    try:
        assert urllib.request.urlopen(f"{base}{tmp_path}/served/a.whl", timeout=10).read() == b"wheel"
        for path in (f"{tmp_path}/secret.txt", f"{tmp_path}/served/../secret.txt", "/etc/hostname"):
            with pytest.raises(urllib.error.HTTPError) as e:
                urllib.request.urlopen(base + path, timeout=10)
            assert e.value.code == 404
    finally:
        srv.shutdown()
        srv.server_close()


def test_base_tag_names_the_recipe():
    tag = local_base.base_tag()
    assert tag.startswith("mrslam-local-base:bookworm-") and len(tag.rsplit("-", 1)[1]) == 12
    assert tag == local_base.base_tag()
