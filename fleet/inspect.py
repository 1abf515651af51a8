"""Inspection tools (the seed's ``rostopic list/echo/pub`` view): keys, echo, drive.

``fleet keys [--seconds S]``     live key expressions with message rate (Hz) and mean size
``fleet echo KEYEXPR [--count N]`` decoded messages, big byte fields as ``<N bytes>``
``fleet drive NAME V W [--seconds S]`` cmd_vel at 10 Hz for S seconds, then a stop

Each opens one Zenoh session (fleetlib.bus) that connects to ``--connect`` (default:
the first ``network.listen`` of the fleet file, ``--fleet`` or ./fleet.toml when that file
exists, else tcp/127.0.0.1:7447) and listens on ``--listen`` (default tcp/127.0.0.1:0).
With the fleet file's ``[security] mode = "mtls"`` the session presents ``--identity``'s
certificate: ``operator`` for drive, ``observer`` for keys and echo by default.

None of them waits silently: when nothing answers at the endpoint within ``--wait`` seconds
(default 5) they say so on stderr and exit 1; `fleet keys` with nothing live says so and exits
1; `fleet echo` says when no message has come yet (and keeps waiting: that is its job).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import threading
import time
from collections import defaultdict

from fleetlib import keys, msgs
from fleetlib.bus import NetConfig, connect_endpoints, open_session, payload_bytes, require_linked
from fleetlib.errors import BusError, ConfigError, MessageError, NotAnswering
from fleetlib.cliargs import parse_args
from fleetlib.constants import DEFAULT_ENDPOINT, INSPECT_WAIT_S, NOTICE_S

log = logging.getLogger(__name__)

FALLBACK_CONNECT = DEFAULT_ENDPOINT
BYTES_SHOWN = 32             # byte fields longer than this print as <N bytes>


def default_connect(fleet: str = "fleet.toml") -> list[str]:
    """The sim's endpoint: the fleet file's network.listen, else tcp/127.0.0.1:7447."""
    if os.path.exists(fleet):
        try:
            from fleetlib.config import load

            listen = [ep for ep in load(fleet).network.listen if not ep.endswith(":0")]
            if listen:
                return listen[:1]
        except ConfigError as e:
            log.warning("%s is invalid (%s); connecting to %s", fleet, str(e).splitlines()[0], FALLBACK_CONNECT)
    return [FALLBACK_CONNECT]


def _net_args(ap: argparse.ArgumentParser, identity: str = "observer", wait: bool = True) -> None:
    if wait:
        ap.add_argument("--wait", type=float, default=INSPECT_WAIT_S, metavar="S",
                        help=f"seconds to wait for something to answer at the endpoint (default {INSPECT_WAIT_S:g}); then exit 1")
    ap.add_argument("--connect", action="append", metavar="ENDPOINT", help="endpoint to connect to (default: the sim's)")
    ap.add_argument("--listen", action="append", metavar="ENDPOINT", help="where this tool listens (default tcp/127.0.0.1:0)")
    ap.add_argument("--fleet", default=None, metavar="FILE",
                    help="fleet file for the default endpoint and [security] (default ./fleet.toml, if it exists)")
    ap.add_argument("--identity", default=identity, metavar="NAME",
                    help=f"with [security] mode = \"mtls\": whose certificate to present (default {identity})")


def _net(args) -> NetConfig:
    from fleetlib.config import load
    from fleetlib.security import secure_net

    fleet = args.fleet or "fleet.toml"
    net = NetConfig(
        mode="peer",
        listen=tuple(args.listen) if args.listen else ("tcp/127.0.0.1:0",),
        connect=tuple(args.connect) if args.connect else tuple(default_connect(fleet)),
    )
    if args.fleet is not None:          # named: it must load
        net = secure_net(load(args.fleet), args.fleet, args.identity, net)
    elif os.path.exists(fleet):         # ./fleet.toml: its [security], when it loads
        try:
            cfg = load(fleet)
        except ConfigError:
            cfg = None                  # default_connect warned
        if cfg is not None:
            net = secure_net(cfg, fleet, args.identity, net)
    return net


def _connect(prog: str, args, intr: "_Interrupt"):
    """``(session, endpoints)``: the session, linked to an endpoint within ``--wait``; else
    ``(None, endpoints)`` after saying why on stderr (nothing answers there, or the session
    could not open)."""
    net = _net(args)
    eps = connect_endpoints(net)
    t0 = time.monotonic()
    session = None
    try:
        session = open_session(net, wait_s=args.wait, stop=intr.event)
        require_linked(session, eps, args.wait, stop=intr.event, since=t0)
        return session, eps
    except NotAnswering as e:
        if not intr.signum:
            hint = ("is the fleet running? (fleet up listens on " f"{DEFAULT_ENDPOINT} by default; --connect ENDPOINT)"
                    if not e.accepting else "a secure fleet? (--fleet FILE with its [security] and its secrets)")
            print(f"{prog}: {e} (waited {args.wait:g} s): {hint}", file=sys.stderr)
    except BusError as e:
        print(f"{prog}: {e}", file=sys.stderr)
    if session is not None:
        session.close()
    return None, eps


def _parse(ap: argparse.ArgumentParser, argv):
    args = parse_args(ap, argv)
    return (None, args) if isinstance(args, int) else (args, 0)


class _Interrupt:
    """SIGINT/SIGTERM set an event; the command exits 130/143."""

    def __init__(self):
        self.event = threading.Event()
        self.signum = 0
        self._old = {}

    def __enter__(self):
        for s in (signal.SIGINT, signal.SIGTERM):
            self._old[s] = signal.signal(s, self._handle)
        return self

    def _handle(self, signum, _frame):
        self.signum = signum
        self.event.set()

    def __exit__(self, *exc):
        for s, h in self._old.items():
            signal.signal(s, h)
        return False

    def status(self, ok: int = 0) -> int:
        return 128 + self.signum if self.signum else ok


def summarize(obj, limit: int = BYTES_SHOWN):
    """Replace big byte strings by '<N bytes>' (recursively) for printing."""
    if isinstance(obj, (bytes, bytearray, memoryview)):
        return f"<{len(obj)} bytes>" if len(obj) > limit else bytes(obj).hex()
    if isinstance(obj, dict):
        return {str(k): summarize(v, limit) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [summarize(v, limit) for v in obj]
    return obj


# -- fleet keys -----------------------------------------------------------------------------
def keys_main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="fleet keys", description="List live key expressions with rate and size.")
    ap.add_argument("--seconds", type=float, default=3.0, help="how long to listen (default 3)")
    ap.add_argument("--json", action="store_true", help="one JSON object instead of a table")
    _net_args(ap)
    args, rc = _parse(ap, argv)
    if args is None:
        return rc
    stats: dict[str, list] = defaultdict(lambda: [0, 0, None, None])   # count, bytes, first, last
    lock = threading.Lock()

    def on_sample(sample) -> None:
        now = time.monotonic()
        n = len(payload_bytes(sample))
        with lock:
            s = stats[str(sample.key_expr)]
            s[0] += 1
            s[1] += n
            s[2] = now if s[2] is None else s[2]
            s[3] = now

    with _Interrupt() as intr:
        session, eps = _connect("fleet keys", args, intr)
        if session is None:
            return intr.status(1)
        try:
            sub = session.declare_subscriber(keys.EVERYTHING, on_sample)
            t0 = time.monotonic()
            intr.event.wait(max(args.seconds, 0.0))
            elapsed = time.monotonic() - t0
            tokens = []
            try:
                for reply in session.liveliness().get(keys.EVERYTHING, timeout=1.0):
                    if reply.ok is not None:
                        tokens.append(str(reply.ok.key_expr))
            except Exception as e:  # noqa: BLE001 - liveliness listing is best effort
                log.debug("liveliness query failed: %s", e)
            sub.undeclare()
        finally:
            session.close()
        with lock:
            rows = []
            for key in sorted(stats):
                count, nbytes, first, last = stats[key]
                span = (last - first) if count > 1 else 0.0
                rate = (count - 1) / span if span > 0 else count / max(elapsed, 1e-9)
                rows.append({"key": key, "rate_hz": rate, "mean_bytes": nbytes / count, "messages": count})
        tokens = sorted(set(tokens))
        if args.json:
            print(json.dumps({"keys": rows, "liveliness": tokens, "seconds": elapsed}))
        elif rows or tokens:
            _print_table(rows, tokens, elapsed)
        if not rows and not tokens and not intr.signum:
            print(f"fleet keys: nothing live: no message and no liveliness token in {elapsed:.1f} s "
                  f"(connected to {', '.join(eps)}; is the simulator running?)", file=sys.stderr)
            return 1
        return intr.status(0)


def _print_table(rows, tokens, elapsed: float) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"live key expressions ({elapsed:.1f} s)")
    table.add_column("key expression")
    table.add_column("rate Hz", justify="right")
    table.add_column("mean size B", justify="right")
    table.add_column("messages", justify="right")
    for r in rows:
        table.add_row(r["key"], f"{r['rate_hz']:.1f}", f"{r['mean_bytes']:.0f}", str(r["messages"]))
    for t in tokens:
        table.add_row(t, "token", "", "")
    Console(width=max(100, 0)).print(table)


# -- fleet echo -----------------------------------------------------------------------------
def echo_main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="fleet echo", description="Print decoded messages of a key expression.")
    ap.add_argument("keyexpr", help="key expression, e.g. robot/turtlebot1/odom or 'robot/*/odom'")
    ap.add_argument("--count", type=int, default=0, help="stop after N messages (default: until interrupted)")
    ap.add_argument("--seconds", type=float, default=0.0, help="stop after S seconds (default: no limit)")
    _net_args(ap)
    args, rc = _parse(ap, argv)
    if args is None:
        return rc
    done = threading.Event()
    lock = threading.Lock()
    printed = [0]

    def on_sample(sample) -> None:
        data = payload_bytes(sample)
        try:
            obj = summarize(msgs.decode_any(data))
        except MessageError as e:
            obj = {"undecodable": f"<{len(data)} bytes>", "error": str(e)}
        with lock:
            if done.is_set():
                return
            print(f"{sample.key_expr}: {json.dumps(obj, default=str)}", flush=True)
            printed[0] += 1
            if args.count and printed[0] >= args.count:
                done.set()

    with _Interrupt() as intr:
        session, eps = _connect("fleet echo", args, intr)
        if session is None:
            return intr.status(1)
        try:
            sub = session.declare_subscriber(args.keyexpr, on_sample)
            t0 = time.monotonic()
            deadline = t0 + args.seconds if args.seconds > 0 else None
            told = False
            while not done.is_set() and not intr.event.is_set():
                if deadline is not None and time.monotonic() >= deadline:
                    break
                if not told and not printed[0] and time.monotonic() - t0 >= NOTICE_S:
                    told = True
                    print(f"fleet echo: connected to {', '.join(eps)}; no message on "
                          f"{args.keyexpr} yet, still waiting" + (f" (up to {args.seconds:g} s)" if deadline else ""),
                          file=sys.stderr, flush=True)
                done.wait(0.1)
            done.set()
            sub.undeclare()
        finally:
            session.close()
        if args.count and printed[0] < args.count and not intr.signum:
            return 1
        return intr.status(0)


# -- fleet drive ----------------------------------------------------------------------------
def drive_main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="fleet drive", description="Drive one robot: cmd_vel at 10 Hz, then a stop.")
    ap.add_argument("name", help="robot name")
    ap.add_argument("v", type=float, help="linear velocity m/s")
    ap.add_argument("w", type=float, help="angular velocity rad/s")
    ap.add_argument("--seconds", type=float, default=2.0, help="how long to drive (default 2)")
    ap.add_argument("--rate", type=float, default=10.0, help="command rate Hz (default 10)")
    ap.add_argument("--wait", type=float, default=INSPECT_WAIT_S, metavar="S",
                    help=f"seconds to wait for something to answer at the endpoint, then for the simulator's "
                         f"subscriber (default {INSPECT_WAIT_S:g} each); then exit 1")
    _net_args(ap, identity="operator", wait=False)
    args, rc = _parse(ap, argv)
    if args is None:
        return rc
    if not keys.is_valid_chunk(args.name):
        print(f"fleet drive: {args.name!r} is not a valid robot name", file=sys.stderr)
        return 2
    with _Interrupt() as intr:
        session, eps = _connect("fleet drive", args, intr)
        if session is None:
            return intr.status(1)
        try:
            pub = session.declare_publisher(keys.cmd_vel(args.name))
            deadline = time.monotonic() + args.wait
            while not pub.matching_status.matching and time.monotonic() < deadline and not intr.event.is_set():
                time.sleep(0.02)
            if not pub.matching_status.matching:
                if not intr.signum:
                    print(f"fleet drive: nobody subscribes to {keys.cmd_vel(args.name)} (waited {args.wait:g} s); "
                          "is the simulator running, with a robot of that name?", file=sys.stderr)
                return intr.status(1)
            period = 1.0 / max(args.rate, 0.1)
            end = time.monotonic() + args.seconds
            nxt = time.monotonic()
            while time.monotonic() < end and not intr.event.is_set():
                pub.put(msgs.encode(msgs.CmdVel(linear=args.v, angular=args.w)))
                nxt += period
                intr.event.wait(max(nxt - time.monotonic(), 0.0))
            for _ in range(3):
                pub.put(msgs.encode(msgs.CmdVel(linear=0.0, angular=0.0)))
                time.sleep(0.02)
            pub.undeclare()
            print(f"fleet drive: {args.name} at {args.v} m/s, {args.w} rad/s for {args.seconds} s, then stop",
                  file=sys.stderr)
        finally:
            session.close()
        return intr.status(0)
