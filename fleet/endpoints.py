"""Loopback endpoints for `fleet up` and `fleet replay`: free ports, taken ports, the
simulator's listen endpoint."""

from __future__ import annotations

import random
import socket
from collections.abc import Sequence

from fleetlib.config import FleetCfg
from fleetlib.constants import DEFAULT_ENDPOINT


# A listener's port is drawn below the kernel's ephemeral range (net.ipv4.ip_local_port_range,
# 32768-60999 by default). A port from that range may be taken between the choice and the bind
# by any outgoing connection's local end, and a session that keeps retrying a connection to a
# port nobody listens on yet can connect to itself there (TCP simultaneous open on loopback):
# the listener then finds its port "already in use". Measured once in a full test run.
LISTEN_PORTS = (20000, 32000)


def _ephemeral_range() -> tuple[int, int]:
    try:
        with open("/proc/sys/net/ipv4/ip_local_port_range") as f:
            lo, hi = (int(v) for v in f.read().split()[:2])
        return lo, hi
    except (OSError, ValueError):
        return 32768, 60999


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port on ``host`` that nothing is bound to now, outside the ephemeral range when
    one is free there (LISTEN_PORTS), else any free port."""
    e_lo, e_hi = _ephemeral_range()
    rng = random.SystemRandom()
    for _ in range(200):
        port = rng.randrange(*LISTEN_PORTS)
        if e_lo <= port <= e_hi:
            continue
        with socket.socket() as s:
            try:
                s.bind((host, port))
            except OSError:
                continue
            return port
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def port_taken(host: str, port: int) -> bool:
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            return True
    return False


def split_tcp(ep: str) -> tuple[str, int] | None:
    """("127.0.0.1", 7447) for "tcp/127.0.0.1:7447" (or tls/...), else None."""
    if not ep.startswith(("tcp/", "tls/")):
        return None
    host, _, port = ep[4:].rpartition(":")
    try:
        return host.strip("[]"), int(port)
    except ValueError:
        return None


def choose_listen(cfg: FleetCfg, listen: Sequence[str] | None) -> tuple[str, str | None]:
    """The simulator's endpoint, and a note when the fleet file's default port was taken."""
    if listen:
        return listen[0], None
    ep = cfg.network.listen[0] if cfg.network.listen else DEFAULT_ENDPOINT
    hp = split_tcp(ep)
    if hp is not None and hp[0] in ("127.0.0.1", "localhost") and (hp[1] == 0 or port_taken("127.0.0.1", hp[1])):
        new = f"{ep[:3]}/127.0.0.1:{free_port()}"
        note = f"port {hp[1]} is taken; the simulator listens on {new} instead" if hp[1] else None
        return new, note
    return ep, None
