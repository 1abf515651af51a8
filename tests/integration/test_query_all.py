"""fleetlib.bus.query_all, on real Zenoh sessions over loopback: every query is in flight
before any answer is awaited (a merge round pulling many peers waits for the slowest, not for
the sum), and a peer that does not answer costs its own timeout only.

The answering side holds every query until all of them have arrived and only then replies:
a caller that waited for each answer before sending the next query would get one answer
(after the hold timed out), never all of them."""

from __future__ import annotations

import queue
import threading
import time

from testkit import free_port, scaled, wait_for

from fleetlib import bus

KEYS = [f"robot/r{i}/posterior" for i in range(5)]


def _sessions():
    ep = f"tcp/127.0.0.1:{free_port()}"
    server = bus.open_session(bus.NetConfig(listen=(ep,)))
    client = bus.open_session(bus.NetConfig(connect=(ep,)))
    return server, client, ep


def test_all_queries_are_in_flight_together_and_a_silent_peer_costs_only_its_timeout():
    server, client, ep = _sessions()
    arrived: queue.Queue = queue.Queue()
    qs = [server.declare_queryable(k, lambda q: arrived.put(q)) for k in KEYS[:4]]   # r4 never answers
    probe = server.declare_queryable("probe", lambda q: q.reply("probe", b"up"))
    held = []
    try:
        # linked, and the queryables' routes known (a query sent before may find no route)
        wait_for(lambda: bus.linked(client, [ep]), 10, "the client's link to the server")
        wait_for(lambda: any(r.ok is not None for r in client.get("probe", timeout=1.0)), 10, "the probe's answer")

        def answer():
            # hold every query until the four answerable ones have all arrived, then reply
            deadline = time.monotonic() + scaled(4.0)
            while len(held) < 4 and time.monotonic() < deadline:
                try:
                    held.append(arrived.get(timeout=0.05))
                except queue.Empty:
                    pass
            for q in held:
                q.reply(str(q.key_expr), f"answer {q.key_expr}".encode())
                q.drop()

        t = threading.Thread(target=answer, daemon=True)
        t.start()
        t0 = time.monotonic()
        got = bus.query_all(client, KEYS, timeout_s=scaled(6.0))
        took = time.monotonic() - t0
        t.join(5)
    finally:
        for q in qs + [probe]:
            q.undeclare()
        client.close()
        server.close()
    assert [k for k, _ in got] == KEYS
    answers = {k: [r.ok.payload.to_bytes() for r in a if r.ok is not None] for k, a in got}
    assert len(held) == 4, "the queries did not all arrive before the first answer"
    for k in KEYS[:4]:
        assert answers[k] == [f"answer {k}".encode()], (k, answers)
    assert answers[KEYS[4]] == []            # nobody there: no reply, no error
    # one timeout for the silent key, not one per key (nor hold + timeout in sequence)
    assert took < scaled(6.0) + scaled(4.0), took
