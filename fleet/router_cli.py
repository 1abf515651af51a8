"""``fleet router [FLEET] [--listen EP]``: a Zenoh router for fleets whose processes are
clients (``network.mode = "client"``), e.g. hosts without routes to each other.

A Zenoh session in router mode, multicast scouting off, listening on ``--listen`` (default
``tcp/127.0.0.1:7447``; ``tls/`` with ``security.mode = "mtls"``). With mutual TLS it
presents the ``router`` identity (``--identity``) and enforces the fleet's access control on
every client's link, so a client can send only what its identity allows. Runs until
SIGINT/SIGTERM (status 130/143). With ``--connect``, another router that does not answer yet
is retried in the background, and stderr says so after a few seconds (and when it answers).
Zenoh's own log (links opened and closed, routing) goes to stderr at the level in ``RUST_LOG``
(e.g. ``RUST_LOG=zenoh=info``); without it, nothing.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading

from fleetlib import security
from fleetlib.bus import NetConfig, config_entries, open_session
from fleetlib.errors import BusError
from fleetlib.cliargs import parse_args
from fleetlib.config import load

log = logging.getLogger("fleetlib.router")

DEFAULT_ROUTER_LISTEN = "tcp/127.0.0.1:7447"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="fleet router", description="A Zenoh router for client-mode fleets.")
    ap.add_argument("fleet", nargs="?", default=None,
                    help="fleet file for [security] (default ./fleet.toml when it exists)")
    ap.add_argument("--listen", action="append", metavar="EP", help=f"where to listen (default {DEFAULT_ROUTER_LISTEN})")
    ap.add_argument("--connect", action="append", metavar="EP", help="other routers to connect to")
    ap.add_argument("--identity", default=security.ROUTER, metavar="NAME", help="with mtls: the identity (default router)")
    args = parse_args(ap, argv)
    if isinstance(args, int):
        return args
    fleet = args.fleet or ("fleet.toml" if os.path.exists("fleet.toml") else None)
    net = NetConfig(mode="router", listen=tuple(args.listen or (DEFAULT_ROUTER_LISTEN,)),
                    connect=tuple(args.connect or ()))
    if fleet is not None:
        net = security.secure_net(load(fleet), fleet, args.identity, net)
    listen = dict(config_entries(net))["listen/endpoints"]
    stop = threading.Event()
    got: list[int] = []

    def on_signal(signum, _frame) -> None:
        got.append(signum)
        stop.set()

    if os.environ.get("RUST_LOG"):
        import zenoh
        zenoh.try_init_log_from_env()
    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        try:
            session = open_session(net, stop=stop,
                                   say=lambda text: print(f"fleet router: {text}", file=sys.stderr, flush=True))
        except BusError as e:
            print(f"fleet router: {e}", file=sys.stderr)
            return 1
        print(f"fleet router: listening on {', '.join(listen)}"
              f"{' (mutual TLS, access control on)' if net.tls else ''}, pid {os.getpid()}", file=sys.stderr, flush=True)
        try:
            while not stop.wait(0.5):
                pass
        finally:
            session.close()
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    return 128 + got[0] if got else 0


if __name__ == "__main__":
    sys.exit(main())
