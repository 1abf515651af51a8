"""Loopback endpoints for `fleet up` and `fleet replay`: free ports, taken ports, the
simulator's listen endpoint."""

from __future__ import annotations

import socket
from collections.abc import Sequence

from fleetlib.config import FleetCfg
from fleetlib.constants import DEFAULT_ENDPOINT


def free_port(host: str = "127.0.0.1") -> int:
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
