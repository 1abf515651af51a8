"""Helpers of the security tests: a secure fleet file with its secrets (made by the real
`fleet secure init`), free ports, bounded waits, sessions as one identity."""

from __future__ import annotations

import subprocess
import time
from pathlib import Path

from fleetlib import bus, config, security
from testkit import fleet_cmd, free_port  # noqa: F401  (re-exported for the security tests)

ROOT = Path(__file__).resolve().parents[2]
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
    r = subprocess.run(fleet_cmd("secure", "init", str(fleet)), capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    return fleet


def session_as(fleet: Path, identity: str, *, mode: str = "peer", connect: tuple[str, ...] = (),
               listen: tuple[str, ...] = ("tls/127.0.0.1:0",)):
    """A Zenoh session of the fleet as ``identity`` (its certificate, the fleet's access control)."""
    net = security.secure_net(config.load(fleet), fleet, identity,
                              bus.NetConfig(mode=mode, listen=listen, connect=connect))
    return bus.open_session(net)


def wait_for(cond, timeout_s: float, what: str, procs=()):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        v = cond()
        if v:
            return v
        for p in procs:
            if p.poll() is not None:
                raise AssertionError(f"{p.args[:5]} exited ({p.returncode}) while waiting for {what}")
        time.sleep(0.02)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def wait_line(proc: subprocess.Popen, text: str, timeout_s: float, stream=None) -> str:
    """Read ``proc``'s stdout (or ``stream``) until a line starting with ``text`` (bounded);
    returns what was read after that line."""
    import os
    import selectors

    stream = proc.stdout if stream is None else stream
    fd = stream.fileno()
    sel = selectors.DefaultSelector()
    sel.register(fd, selectors.EVENT_READ)
    buf = b""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        lines = buf.split(b"\n")
        for i, line in enumerate(lines[:-1]):
            if line.decode(errors="replace").startswith(text):
                return b"\n".join(lines[i + 1:]).decode(errors="replace")
        if sel.select(timeout=0.1):
            chunk = os.read(fd, 65536)
            if not chunk:
                raise AssertionError(f"{proc.args[:5]} ended ({proc.wait()}) before printing {text!r}")
            buf += chunk
    raise AssertionError(f"timed out after {timeout_s} s waiting for {text!r} from {proc.args[:5]}")


def stop(procs) -> None:
    for p in procs:
        if p.poll() is None:
            p.send_signal(2)
    for p in procs:
        try:
            p.wait(timeout=15)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
