"""The one place that opens Zenoh sessions.

Every session the project creates disables multicast scouting and listens on
loopback only (``tcp/127.0.0.1:0``) unless the fleet file or the command line
says otherwise; peers are found by connecting to explicit endpoints (and Zenoh's
gossip over those connections).
"""

from __future__ import annotations

import json
import logging
import threading
from collections import defaultdict
from dataclasses import dataclass, field, replace
from typing import Sequence

log = logging.getLogger(__name__)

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


def zenoh_config(net: NetConfig):
    """Build a ``zenoh.Config`` from a NetConfig."""
    import zenoh

    c = zenoh.Config()
    for path, value in config_entries(net):
        c.insert_json5(path, json.dumps(value))
    return c


def open_session(net: NetConfig):
    """Open a Zenoh session with the project's safe defaults."""
    import zenoh

    return zenoh.open(zenoh_config(net))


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

