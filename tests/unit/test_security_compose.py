"""docker/compose_from_fleet.py for a fleet with ``[security] mode = "mtls"``: `fleet router` in
the middle, every endpoint tls/, each container mounting only the CA certificate and its own
identity's files, the CA key nowhere; validated by `docker-compose config` when installed."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from fleetlib import config, security

ROOT = Path(__file__).resolve().parents[2]
DOCKER = ROOT / "docker"
sys.path.insert(0, str(DOCKER))

import compose_from_fleet  # noqa: E402


@pytest.fixture()
def secure_fleet(tmp_path: Path) -> Path:
    fleet = tmp_path / "fleet.toml"
    fleet.write_text((ROOT / "fleet.toml").read_text() + '\n[security]\nmode = "mtls"\n')
    security.init_secrets(config.load(fleet), tmp_path / "secrets")
    return fleet


def _services(text: str) -> dict[str, str]:
    body = text.split("\nservices:\n", 1)[1].split("\nvolumes:\n", 1)[0]
    return {m.group(1): m.group(2) for m in re.finditer(r"^  ([\w-]+):\n(.*?)(?=^  [\w-]+:\n|\Z)", body, re.M | re.S)}


def test_secure_compose_mounts_one_identity_per_container(secure_fleet: Path):
    text = compose_from_fleet.compose_text(str(secure_fleet), str(secure_fleet))
    services = _services(text)
    assert sorted(services) == ["agent-turtlebot1", "agent-turtlebot2", "sim", "zenoh-router"]
    identity = {"zenoh-router": "router", "sim": "sim", "agent-turtlebot1": "turtlebot1", "agent-turtlebot2": "turtlebot2"}
    for name, body in services.items():
        mounted = re.findall(r"secrets/([\w.-]+):/fleet/secrets/\1:ro", body)
        assert sorted(mounted) == sorted(["ca.pem", f"{identity[name]}.pem", f"{identity[name]}.key"]), (name, mounted)
    assert '["router", "/fleet/fleet.toml", "--listen", "tls/0.0.0.0:7447"]' in services["zenoh-router"]
    assert "ca.key" not in text and "eclipse/zenoh" not in text
    assert "tcp/" not in text.replace("# ", "")
    assert '"--identity", "turtlebot2"' in services["agent-turtlebot2"]


@pytest.mark.skipif(shutil.which("docker-compose") is None, reason="the docker-compose binary is not installed")
def test_secure_compose_validates(secure_fleet: Path):
    out = DOCKER / "compose.test-secure.yaml"      # inside docker/ so the build context resolves
    try:
        out.write_text(compose_from_fleet.compose_text(str(secure_fleet), str(secure_fleet)))
        r = subprocess.run(["docker-compose", "-f", str(out), "config", "--services"], cwd=DOCKER,
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr
        assert sorted(r.stdout.split()) == ["agent-turtlebot1", "agent-turtlebot2", "sim", "zenoh-router"]
    finally:
        out.unlink(missing_ok=True)
