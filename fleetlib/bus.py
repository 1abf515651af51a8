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
from dataclasses import dataclass, field
from typing import Sequence

log = logging.getLogger(__name__)

DEFAULT_LISTEN = ("tcp/127.0.0.1:0",)


@dataclass(frozen=True)
class NetConfig:
    """Where a session listens and connects. Multicast scouting is off unless asked for."""

    mode: str = "peer"
    listen: tuple[str, ...] = DEFAULT_LISTEN
    connect: tuple[str, ...] = ()
    multicast: bool = False


def zenoh_config(net: NetConfig):
    """Build a ``zenoh.Config`` from a NetConfig."""
    import zenoh

    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(net.mode))
    c.insert_json5("scouting/multicast/enabled", "true" if net.multicast else "false")
    if net.mode != "client":
        c.insert_json5("listen/endpoints", json.dumps(list(net.listen)))
    c.insert_json5("connect/endpoints", json.dumps(list(net.connect)))
    return c


def open_session(net: NetConfig):
    """Open a Zenoh session with the project's safe defaults."""
    import zenoh

    return zenoh.open(zenoh_config(net))


def net_from_args(base: NetConfig, listen: Sequence[str] | None, connect: Sequence[str] | None) -> NetConfig:
    """Apply ``--listen``/``--connect`` command-line overrides to a NetConfig."""
    return NetConfig(
        mode=base.mode,
        listen=tuple(listen) if listen else base.listen,
        connect=tuple(connect) if connect else base.connect,
        multicast=base.multicast,
    )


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

