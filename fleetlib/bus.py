"""The one place that opens Zenoh sessions.

Every session the project creates disables multicast scouting and listens on
loopback only (``tcp/127.0.0.1:0``) unless the fleet file or the command line
says otherwise; peers are found by connecting to explicit endpoints (and Zenoh's
gossip over those connections).

Endpoints that do not answer yet: a peer or router session opens at once and keeps
connecting in the background (every 0.25 s at first, then every second); a client session
needs its router to open, so ``open_session`` retries for ``wait_s`` (default 30 s; None: until
``stop`` is set) and raises ``NotAnswering`` after that. With ``say`` it tells what it still
waits for after a few seconds (``fleetlib.constants.NOTICE_S``), and for peers and routers
when an endpoint answers at last. ``linked``, ``answering``, ``tcp_accepting`` and
``require_linked`` tell who answers.
"""

from __future__ import annotations

import json
import logging
import re
import socket
import threading
import time
from collections import defaultdict
from dataclasses import dataclass, field, replace
from typing import Callable, Sequence

from .constants import CONNECT_RETRY_MS, NOTICE_S, OPEN_WAIT_S
from .errors import BusError, NotAnswering

log = logging.getLogger(__name__)

CLIENT_ATTEMPT_S = 1.0       # a client session's open is tried in attempts this long (signals in between)
REMIND_S = 60.0              # a still-silent endpoint is mentioned again this often

DEFAULT_LISTEN = ("tcp/127.0.0.1:0",)


@dataclass(frozen=True)
class TlsFiles:
    """One identity's mutual-TLS files (PEM): the fleet CA, the identity's certificate and key."""

    ca: str
    cert: str
    key: str


@dataclass(frozen=True)
class NetConfig:
    """Where a session listens and connects. Multicast scouting is off unless asked for.

    With ``tls`` every link is mutual TLS (``tcp/`` endpoints are served as ``tls/``) and
    ``access_control`` (JSON of Zenoh's ``access_control`` section) is enforced on every link;
    ``fleetlib.security.secure_net`` fills both from the fleet file.
    """

    mode: str = "peer"
    listen: tuple[str, ...] = DEFAULT_LISTEN
    connect: tuple[str, ...] = ()
    multicast: bool = False
    tls: TlsFiles | None = None
    access_control: str | None = None


def endpoint_host(ep: str) -> str | None:
    """The host of ``proto/host:port`` ("127.0.0.1", "::1"), else None."""
    _, sep, rest = ep.partition("/")
    if not sep:
        return None
    host = rest.split("#", 1)[0].rpartition(":")[0]
    return host.strip("[]") or None


def tls_endpoint(ep: str) -> str:
    """``ep`` as a TLS endpoint: ``tcp/H:P`` -> ``tls/H:P``; ValueError for other schemes."""
    if ep.startswith("tls/"):
        return ep
    if ep.startswith("tcp/"):
        return "tls/" + ep[4:]
    raise ValueError(f"{ep!r} is not a tcp/ or tls/ endpoint: with mutual TLS every link is tls/...")


def config_entries(net: NetConfig) -> list[tuple[str, object]]:
    """The (path, value) settings a session is opened with (on top of Zenoh's defaults)."""
    fix = tls_endpoint if net.tls is not None else (lambda ep: ep)
    out: list[tuple[str, object]] = [("mode", net.mode), ("scouting/multicast/enabled", bool(net.multicast))]
    if net.mode != "client":
        out.append(("listen/endpoints", [fix(e) for e in net.listen]))
    out.append(("connect/endpoints", [fix(e) for e in net.connect]))
    if net.tls is not None:
        t = net.tls
        out += [
            ("transport/link/tls/root_ca_certificate", t.ca),
            ("transport/link/tls/listen_private_key", t.key),
            ("transport/link/tls/listen_certificate", t.cert),
            ("transport/link/tls/connect_private_key", t.key),
            ("transport/link/tls/connect_certificate", t.cert),
            ("transport/link/tls/enable_mtls", True),
            # identity by the CA-signed certificate's common name, not by the endpoint's host
            # (see fleetlib.security)
            ("transport/link/tls/verify_name_on_connect", False),
        ]
    if net.access_control is not None:
        out.append(("access_control", json.loads(net.access_control)))
    return out


def config_dict(net: NetConfig) -> dict:
    """``config_entries`` as one nested object (what ``fleet secure zenoh-config`` prints)."""
    root: dict = {}
    for path, value in config_entries(net):
        *parents, leaf = path.split("/")
        node = root
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    return root


def connect_entries(net: NetConfig, attempt_s: float = CLIENT_ATTEMPT_S) -> list[tuple[str, object]]:
    """How a session connects (on top of ``config_entries``): retry an endpoint that does not
    answer yet every ``CONNECT_RETRY_MS[0]`` ms, backing off to ``CONNECT_RETRY_MS[1]``; a
    client's open waits ``attempt_s`` for its router (``open_session`` repeats attempts)."""
    first, longest = CONNECT_RETRY_MS
    out: list[tuple[str, object]] = [("connect/retry", {"period_init_ms": first, "period_max_ms": longest,
                                                         "period_increase_factor": 2})]
    if net.mode == "client":
        out += [("connect/timeout_ms", max(int(attempt_s * 1000), 1)), ("connect/exit_on_failure", True)]
    return out


def zenoh_config(net: NetConfig, attempt_s: float = CLIENT_ATTEMPT_S):
    """Build a ``zenoh.Config`` from a NetConfig."""
    import zenoh

    c = zenoh.Config()
    for path, value in config_entries(net) + connect_entries(net, attempt_s):
        c.insert_json5(path, json.dumps(value))
    return c


def connect_endpoints(net: NetConfig) -> list[str]:
    """The endpoints a session of ``net`` connects to, as it uses them (``tls/`` with TLS)."""
    return list(dict(config_entries(net))["connect/endpoints"])


def open_session(net: NetConfig, *, wait_s: float | None = OPEN_WAIT_S, stop: threading.Event | None = None,
                 say: Callable[[str], None] | None = None, notice_s: float = NOTICE_S):
    """Open a Zenoh session with the project's safe defaults.

    Peer and router sessions open at once and keep connecting to endpoints that do not answer
    yet (with ``say``, a thread says which after ``notice_s``, and when they answer). A client
    session needs its router: attempts of ``CLIENT_ATTEMPT_S`` until one answers, for at most
    ``wait_s`` seconds (None: no bound) or until ``stop`` is set, then ``NotAnswering``; with
    ``say`` it says what it waits for after ``notice_s`` and every ``REMIND_S``. Any other
    failure (a port taken, unusable TLS files) raises ``BusError``."""
    import zenoh

    eps = connect_endpoints(net)
    t0 = time.monotonic()
    told = None
    while True:
        attempt = CLIENT_ATTEMPT_S
        if wait_s is not None:
            attempt = max(min(attempt, wait_s - (time.monotonic() - t0)), 0.05)
        try:
            session = zenoh.open(zenoh_config(net, attempt))
            break
        except zenoh.ZError as e:
            text = _zerror_text(e)
            if not (net.mode == "client" and eps and "nable to connect" in text):
                listen = dict(config_entries(net)).get("listen/endpoints", [])
                raise BusError(f"cannot open a Zenoh session (mode {net.mode}, listen {', '.join(listen) or '-'}, "
                               f"connect {', '.join(eps) or '-'}): {text}") from e
            waited = time.monotonic() - t0
            if (wait_s is not None and waited >= wait_s) or (stop is not None and stop.is_set()):
                raise NotAnswering(eps, waited, [ep for ep in eps if tcp_accepting(ep)]) from e
            if say is not None and waited >= notice_s and (told is None or time.monotonic() - told >= REMIND_S):
                say(f"waiting for a router: {NotAnswering(eps, waited, [ep for ep in eps if tcp_accepting(ep)])} "
                    f"yet (after {waited:.0f} s); still trying")
                told = time.monotonic()
    if told is not None and say is not None:
        say(f"connected to the router after {time.monotonic() - t0:.0f} s")
    if say is not None and eps and net.mode != "client":
        watch_connects(session, eps, say, notice_s=notice_s, stop=stop)
    return session


def _zerror_text(e: Exception) -> str:
    """A ZError's message without the Rust source location, on one line."""
    text = " ".join(str(e).split())
    return re.sub(r"\s+at /\S+?\.rs:\d+\.?", "", text)


# ----------------------------------------------------------------------------- who answers

def endpoint_address(ep: str) -> tuple[str, int] | None:
    """("127.0.0.1", 7447) of ``tcp/127.0.0.1:7447`` (and of tls/ and ws/ endpoints, TCP all;
    ``[::1]`` as ``::1``), else None."""
    proto, sep, rest = ep.partition("/")
    if not sep or proto not in ("tcp", "tls", "ws"):
        return None
    rest = rest.split("#", 1)[0].split("?", 1)[0]
    host, _, port = rest.rpartition(":")
    try:
        return host.strip("[]"), int(port)
    except ValueError:
        return None


def _addresses(host: str, port: int) -> set[tuple[str, int]]:
    try:
        return {(ai[4][0], port) for ai in socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)}
    except OSError:
        return {(host, port)}


def tcp_accepting(ep: str, timeout_s: float = 0.5) -> bool:
    """Whether something accepts a TCP connection at ``ep``'s address (a tcp/ or tls/
    endpoint's listener is up), without speaking to it."""
    addr = endpoint_address(ep)
    if addr is None or addr[1] == 0:
        return False
    try:
        with socket.create_connection(addr, timeout=timeout_s):
            return True
    except OSError:
        return False


def linked(session, endpoints: Sequence[str]) -> list[str]:
    """Those of ``endpoints`` this session has a link to (a link whose remote end is there)."""
    try:
        remote = {a for lk in session.info.links() if (a := endpoint_address(str(lk.dst))) is not None}
    except Exception:  # noqa: BLE001 - a closed session links to nothing
        return []
    out = []
    for ep in endpoints:
        addr = endpoint_address(ep)
        if addr is not None and _addresses(*addr) & remote:
            out.append(ep)
    return out


def answering(session, ep: str) -> bool:
    """Something answers at ``ep``: a link there, or (the other end may have linked to us first,
    then our own link to ``ep`` is not needed) a listener accepting there."""
    return bool(linked(session, [ep])) or tcp_accepting(ep)


def require_linked(session, endpoints: Sequence[str], timeout_s: float, stop: threading.Event | None = None,
                   since: float | None = None) -> list[str]:
    """Until the session links to at least one of ``endpoints`` (at most ``timeout_s`` after
    ``since``, default now); the linked ones, or ``NotAnswering``. An empty list links at once."""
    t0 = time.monotonic() if since is None else since
    while True:
        got = linked(session, endpoints)
        if got or not endpoints:
            return got
        waited = time.monotonic() - t0
        if waited >= timeout_s or (stop is not None and stop.is_set()):
            raise NotAnswering(endpoints, waited, [ep for ep in endpoints if tcp_accepting(ep)])
        time.sleep(0.02)


def watch_connects(session, endpoints: Sequence[str], say: Callable[[str], None], *, notice_s: float = NOTICE_S,
                   stop: threading.Event | None = None) -> threading.Thread:
    """A daemon thread: ``say``s which of ``endpoints`` nothing answers at after ``notice_s``
    (again every ``REMIND_S``), and when such an endpoint answers at last; it ends once every
    endpoint answered, when ``stop`` is set or when the session is closed."""
    ev = stop if stop is not None else threading.Event()

    def run() -> None:
        t0 = time.monotonic()
        if ev.wait(notice_s):
            return
        pending, told = list(endpoints), {}
        while pending and not ev.is_set():
            try:
                session.info.zid()          # raises once the session is closed
            except Exception:  # noqa: BLE001
                return
            for ep in list(pending):
                waited = time.monotonic() - t0
                if answering(session, ep):
                    pending.remove(ep)
                    if ep in told:
                        say(f"{ep} answers now (after {waited:.0f} s)")
                elif ep not in told or time.monotonic() - told[ep] >= REMIND_S:
                    say(f"nothing is answering at {ep} yet (after {waited:.0f} s); still trying")
                    told[ep] = time.monotonic()
            ev.wait(0.5)

    t = threading.Thread(target=run, name="connect-watch", daemon=True)
    t.start()
    return t


def net_from_args(base: NetConfig, listen: Sequence[str] | None, connect: Sequence[str] | None) -> NetConfig:
    """Apply ``--listen``/``--connect`` command-line overrides to a NetConfig."""
    return replace(base, listen=tuple(listen) if listen else base.listen,
                   connect=tuple(connect) if connect else base.connect)


@dataclass
class DropCounter:
    """Counts malformed messages per key and sender, and logs the first of each sender once."""

    counts: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    _logged: set = field(default_factory=set)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def drop(self, key: str, sender: str, reason: str) -> None:
        with self._lock:
            self.counts[key] += 1
            if (key, sender) not in self._logged:
                self._logged.add((key, sender))
                log.warning("dropped malformed message on %s from %s: %s", key, sender, reason)

    @property
    def total(self) -> int:
        return sum(self.counts.values())


def sender_of(sample) -> str:
    """A printable id of a sample's sender (its Zenoh id), or 'unknown'."""
    try:
        si = sample.source_info
        if si is not None and si.source_id is not None:
            return str(si.source_id.zid)
    except AttributeError:
        pass
    return "unknown"


def payload_bytes(sample) -> bytes:
    return sample.payload.to_bytes()



def query_all(session, key_exprs: Sequence[str], timeout_s: float, *,
              droppable: bool = False) -> list[tuple[str, list | Exception]]:
    """Query every key at once, then collect: ``[(key, replies or the error)]`` in the given
    order. All queries are in flight together, so the whole takes about as long as the slowest
    answer instead of the sum of them (a merge round pulling a hundred peers' posteriors).
    ``droppable``: the queries may be dropped on a congested link (they then time out), rather
    than block it: a Zenoh router that cannot push a non-droppable message for a few seconds
    closes the link (what a hundred agents pulling each other's posteriors across routers did)."""
    import zenoh

    extra = {"congestion_control": zenoh.CongestionControl.DROP} if droppable else {}
    pending: list[tuple[str, object]] = []
    for k in key_exprs:
        try:
            pending.append((k, session.get(k, timeout=timeout_s, **extra)))
        except Exception as e:  # noqa: BLE001 - a Zenoh error is the caller's to report
            pending.append((k, e))
    out: list[tuple[str, list | Exception]] = []
    for k, h in pending:
        if isinstance(h, Exception):
            out.append((k, h))
            continue
        try:
            out.append((k, list(h)))
        except Exception as e:  # noqa: BLE001
            out.append((k, e))
    return out
