"""Helpers of the security tests: a secure fleet file with its secrets (made by the real
`fleet secure init`), sessions as one identity. Ports, commands and bounded waits are
testkit's (``free_port``, ``fleet_cmd``, ``wait_for``, ``wait_accepting``, ``wait_line``)."""

from __future__ import annotations

import subprocess
from pathlib import Path

from testkit import ROOT, fleet_cmd, scaled

from fleetlib import bus, config, security

PROBE = Path(__file__).resolve().parent / "security_probe.py"

TWO_TELEOP = """\
[sim]
seed = 7
real_time_factor = 1.0

[sensors.camera]
enabled = false

[[robots]]
name = "robot1"
pose = [0.0, 0.0, 0.0]
behavior = "teleop"

[[robots]]
name = "robot2"
pose = [1.5, 1.5, 0.0]
behavior = "teleop"

[network]
listen = ["tls/127.0.0.1:7447"]

[security]
mode = "mtls"
"""


def secure_fleet(tmp: Path, text: str = TWO_TELEOP, name: str = "fleet.toml") -> Path:
    """A fleet file in ``tmp`` and its secrets, made by `fleet secure init`."""
    fleet = tmp / name
    fleet.write_text(text)
    r = subprocess.run(fleet_cmd("secure", "init", str(fleet)), capture_output=True, text=True, timeout=scaled(60), cwd=ROOT)
    assert r.returncode == 0, r.stderr
    return fleet


def session_as(fleet: Path, identity: str, *, mode: str = "peer", connect: tuple[str, ...] = (),
               listen: tuple[str, ...] = ("tls/127.0.0.1:0",)):
    """A Zenoh session of the fleet as ``identity`` (its certificate, the fleet's access control)."""
    net = security.secure_net(config.load(fleet), fleet, identity,
                              bus.NetConfig(mode=mode, listen=listen, connect=connect))
    return bus.open_session(net)


def stop(procs) -> None:
    for p in procs:
        if p.poll() is None:
            p.send_signal(2)
    for p in procs:
        try:
            p.wait(timeout=scaled(15))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
