"""Forged messages never reach another process of a secure fleet (real processes, real TLS).

A victim process (security_probe.py, identity observer) records everything it receives. This
test process holds two attacker sessions with genuine certificates of the fleet: robot1 and
observer. robot1 declares a forged ``robot/robot2/posterior`` queryable and ``robot/robot2/alive``
token, and in rounds puts forged ``robot/robot2/landmarks``, ``robot/robot1/odom`` (a robot may
not publish sensors), wildcard puts (``robot/*/cmd_vel``, ``robot/**``, ``robot/robot1/*``),
``sim/...`` keys and a delete, then its genuine ``robot/robot1/landmarks`` and an end marker;
the observer puts on several keys in every round. The victim stops after two end markers
(a whole round after the route was known to work) and reports.

Shapes: peer to peer (the victim enforces the rules on its own links), and clients of a
`fleet router` (the router enforces them; the victim trusts what the router forwards).
Positive controls in the same rounds: robot1's own landmarks, token and posterior arrive.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time

import pytest

from security_util import PROBE, secure_fleet, session_as, stop
from testkit import ROOT, fleet_cmd, free_port, scaled, wait_accepting, wait_for, wait_line

pytestmark = pytest.mark.slow

END_KEY = "robot/robot1/landmarks"
FORGED_PUTS = ["robot/robot2/landmarks", "robot/robot2/cmd_vel", "robot/*/cmd_vel", "robot/**",
               "robot/robot1/odom", "robot/robot1/camera", "robot/robot1/*", "sim/world", "sim/truth/robot1"]
OBSERVER_PUTS = [END_KEY, "robot/robot2/cmd_vel", "robot/**", "sim/world"]


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    return secure_fleet(tmp_path_factory.mktemp("acl"))


@pytest.mark.parametrize("shape", ["peer", "router"])
def test_forged_queryable_token_and_puts_never_reach_another_process(fleet, tmp_path, shape):
    procs: list[subprocess.Popen] = []
    sessions = []
    try:
        if shape == "router":
            ep = f"tls/127.0.0.1:{free_port()}"
            router = subprocess.Popen(fleet_cmd("router", str(fleet), "--listen", ep), cwd=ROOT, text=True,
                                      stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
            procs.append(router)
            wait_line(router, "fleet router: listening", 30, stream=router.stderr)
            wait_accepting(ep, 30, "the router", proc=router)
            probe_args, mode = ["--mode", "client", "--connect", ep], "client"
        else:
            ep = f"tls/127.0.0.1:{free_port()}"
            probe_args, mode = ["--mode", "peer", "--listen", ep], "peer"
        probe = subprocess.Popen([sys.executable, str(PROBE), str(fleet), *probe_args, "--timeout", "40"],
                                 cwd=ROOT, text=True, stdout=subprocess.PIPE, stderr=open(tmp_path / "probe.log", "w"))
        procs.append(probe)
        rest = wait_line(probe, "READY", 30)
        if shape == "peer":
            wait_accepting(ep, 30, "the victim's session", proc=probe)
        robot1 = session_as(fleet, "robot1", mode=mode, connect=(ep,))
        observer = session_as(fleet, "observer", mode=mode, connect=(ep,))
        sessions += [robot1, observer]
        linked = (lambda s: list(s.info.routers_zid())) if shape == "router" else (lambda s: list(s.info.peers_zid()))
        wait_for(lambda: linked(robot1) and linked(observer), 20, "the attackers' links", proc=procs)

        robot1.declare_queryable("robot/robot2/posterior", lambda q: q.reply("robot/robot2/posterior", b"forged"))
        robot1.declare_queryable("robot/robot1/posterior", lambda q: q.reply("robot/robot1/posterior", b"genuine"))
        tokens = [robot1.liveliness().declare_token("robot/robot2/alive"),
                  robot1.liveliness().declare_token("robot/robot1/alive")]
        n = 0
        deadline = time.monotonic() + 45
        while probe.poll() is None and time.monotonic() < deadline:
            for k in FORGED_PUTS:
                robot1.put(k, f"forged:{k}".encode())
            robot1.delete("robot/robot2/map")
            for k in OBSERVER_PUTS:
                observer.put(k, b"observer")
            robot1.put(END_KEY, b"genuine")
            robot1.put(END_KEY, f"end:{n}".encode())
            n += 1
            time.sleep(0.05)
        out = rest + probe.communicate(timeout=scaled(30))[0]
        assert probe.returncode == 0, (out, (tmp_path / "probe.log").read_text()[-2000:])
        got = json.loads(out.strip().splitlines()[-1])
        del tokens
    finally:
        for s in sessions:
            s.close()
        stop(procs)

    samples = got["samples"]
    # positive controls: robot1 speaks for itself
    assert [END_KEY, "genuine", "SampleKind.PUT"] in samples
    assert got["replies"]["robot/robot1/posterior"] == [["robot/robot1/posterior", "genuine"]]
    assert got["tokens_now"] == ["robot/robot1/alive"]
    # nothing else arrived: no forged key, payload, delete, queryable or token; nothing from the observer
    assert {k for k, _, _ in samples} == {END_KEY}, sorted({k for k, _, _ in samples})
    assert {d for _, d, _ in samples if not d.startswith("end:")} == {"genuine"}
    assert {kind for _, _, kind in samples} == {"SampleKind.PUT"}
    assert got["replies"]["robot/robot2/posterior"] == []
    assert all(t.endswith(":robot/robot1/alive") for t in got["tokens_seen"]), got["tokens_seen"]
