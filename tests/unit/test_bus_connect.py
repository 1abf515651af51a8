"""fleetlib.bus's connecting rules, without processes: the settings every session gets (checked
against the installed Zenoh's own config parser), endpoint addresses, the TCP probe, and the
one-line message of an endpoint nothing answers at."""

from __future__ import annotations

import json
import socket

import pytest
import zenoh
from testkit import scaled

from fleetlib import bus
from fleetlib.constants import CONNECT_RETRY_MS
from fleetlib.errors import BusError, NotAnswering


def test_every_session_retries_and_a_client_waits_in_bounded_attempts():
    peer = dict(bus.connect_entries(bus.NetConfig(connect=("tcp/127.0.0.1:7447",))))
    assert peer == {"connect/retry": {"period_init_ms": CONNECT_RETRY_MS[0], "period_max_ms": CONNECT_RETRY_MS[1],
                                      "period_increase_factor": 2}}
    client = dict(bus.connect_entries(bus.NetConfig(mode="client", connect=("tcp/127.0.0.1:7447",)), attempt_s=0.4))
    assert client["connect/timeout_ms"] == 400 and client["connect/exit_on_failure"] is True
    # the installed Zenoh accepts every setting, as given
    c = bus.zenoh_config(bus.NetConfig(mode="client", connect=("tcp/127.0.0.1:7447",)), attempt_s=0.4)
    got = json.loads(c.get_json("connect"))
    assert got["timeout_ms"] == 400 and got["exit_on_failure"] is True
    assert got["retry"]["period_init_ms"] == CONNECT_RETRY_MS[0] and got["retry"]["period_max_ms"] == CONNECT_RETRY_MS[1]
    # `fleet secure zenoh-config` prints config_entries only: unchanged by the connecting rules
    assert "connect/retry" not in dict(bus.config_entries(bus.NetConfig(mode="client", connect=("tcp/127.0.0.1:1",))))


@pytest.mark.parametrize("ep, addr", [
    ("tcp/127.0.0.1:7447", ("127.0.0.1", 7447)),
    ("tls/[::1]:7448", ("::1", 7448)),
    ("tcp/localhost:1#iface=lo", ("localhost", 1)),
    ("udp/127.0.0.1:7447", None),
    ("tcp/127.0.0.1", None),
    ("nonsense", None),
])
def test_endpoint_address(ep, addr):
    assert bus.endpoint_address(ep) == addr


def test_tcp_accepting_sees_a_listener_and_nothing_else():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        assert bus.tcp_accepting(f"tcp/127.0.0.1:{port}") and bus.tcp_accepting(f"tls/127.0.0.1:{port}")
    assert not bus.tcp_accepting(f"tcp/127.0.0.1:{port}")       # closed
    assert not bus.tcp_accepting("udp/127.0.0.1:7447") and not bus.tcp_accepting("tcp/127.0.0.1:0")


def test_not_answering_names_the_endpoints():
    assert str(NotAnswering(["tcp/127.0.0.1:1"], 5.0)) == "nothing is answering at tcp/127.0.0.1:1"
    e = NotAnswering(["tcp/127.0.0.1:1", "tls/127.0.0.1:2"], 5.0, accepting=["tls/127.0.0.1:2"])
    assert str(e) == ("nothing is answering at tcp/127.0.0.1:1; tls/127.0.0.1:2 accepts connections, but no Zenoh "
                      "session could be set up with it (not a Zenoh endpoint, or TLS/certificates refused)")
    assert isinstance(e, BusError) and e.waited_s == 5.0


def test_a_client_without_its_router_raises_not_answering_within_the_wait():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]          # bound, not listening: nothing answers
        said: list[str] = []
        with pytest.raises(NotAnswering) as ei:
            bus.open_session(bus.NetConfig(mode="client", connect=(f"tcp/127.0.0.1:{port}",)), wait_s=1.5,
                             say=said.append, notice_s=0.2)
    assert ei.value.endpoints == [f"tcp/127.0.0.1:{port}"] and 1.5 <= ei.value.waited_s < scaled(6.0)
    assert said and said[0].startswith(f"waiting for a router: nothing is answering at tcp/127.0.0.1:{port} yet")


def test_a_session_that_cannot_listen_is_a_bus_error():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        with pytest.raises(BusError, match=r"cannot open a Zenoh session .*Address already in use") as ei:
            bus.open_session(bus.NetConfig(listen=(f"tcp/127.0.0.1:{port}",)))
    assert not isinstance(ei.value, NotAnswering)
    assert isinstance(ei.value.__cause__, zenoh.ZError) and " at /" not in str(ei.value)


def test_free_ports_are_drawn_below_the_ephemeral_range():
    """A listener's port cannot be taken by an outgoing connection's local end (or by a
    connection retried to it that connects to itself) before it binds: fleet.endpoints.free_port
    draws it outside net.ipv4.ip_local_port_range."""
    from fleet import endpoints

    lo, hi = endpoints._ephemeral_range()
    ports = {endpoints.free_port() for _ in range(50)}
    assert all(not lo <= p <= hi for p in ports) and len(ports) > 40
    for p in list(ports)[:5]:
        with socket.socket() as s:
            s.bind(("127.0.0.1", p))          # free when handed out
