"""A secure simulator (`fleet sim` with ``[security] mode = "mtls"``, real TLS) and who may
move its robots, checked on the simulator's own truth (``sim/truth/<name>``).

- Sessions without a certificate, with plain TCP, or with a certificate of another CA
  (trusting the right CA or not) cannot connect; the fleet's observer certificate can.
- robot1's identity puts ``robot/robot2/cmd_vel``, ``robot/*/cmd_vel`` and ``robot/**`` and
  the observer puts ``robot/robot2/cmd_vel`` and ``robot/*/cmd_vel``, continuously, while
  robot1 drives itself through ``robot/robot1/cmd_vel`` (the positive control, same session):
  robot1 moves, robot2 never does.
- The operator (`fleet drive`, its default identity) drives every robot.
"""

from __future__ import annotations

import json
import math
import subprocess
import threading

import pytest
import zenoh

from fleetlib import bus, config, keys, msgs, security

from security_util import secure_fleet, session_as, stop
from testkit import ROOT, fleet_cmd, free_port, scaled, wait_accepting, wait_for

pytestmark = pytest.mark.slow


class Truth:
    def __init__(self, session):
        self.lock = threading.Lock()
        self.poses: dict[str, list[list[float]]] = {}
        self.sub = session.declare_subscriber(keys.ALL_TRUTH, self._on)

    def _on(self, sample) -> None:
        m = msgs.decode(sample.payload.to_bytes(), msgs.Truth)
        with self.lock:
            self.poses.setdefault(keys.robot_of(str(sample.key_expr)), []).append(list(m.pose))

    def last(self, name: str):
        with self.lock:
            p = self.poses.get(name)
            return list(p[-1]) if p else None

    def moved(self, name: str, since: list[float]) -> float:
        """Metres from ``since`` (position only)."""
        p = self.last(name)
        return math.hypot(p[0] - since[0], p[1] - since[1])

    def max_moved(self, name: str, since: list[float], start: int) -> float:
        with self.lock:
            ps = self.poses[name][start:]
        return max((math.hypot(p[0] - since[0], p[1] - since[1]) + abs(p[2] - since[2]) for p in ps), default=0.0)


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("securesim")
    fleet = secure_fleet(tmp)
    ep = f"tls/127.0.0.1:{free_port()}"
    log = open(tmp / "sim.log", "w")
    p = subprocess.Popen(fleet_cmd("sim", str(fleet), "--listen", ep, "--duration", "0"), cwd=ROOT, stdout=log,
                         stderr=subprocess.STDOUT)
    watcher = None
    try:
        wait_accepting(ep, 90, "the simulator", proc=p, detail=lambda: (tmp / "sim.log").read_text()[-2000:])
        watcher = session_as(fleet, "observer", connect=(ep,))
        truth = Truth(watcher)
        wait_for(lambda: truth.last("robot1") and truth.last("robot2"), 60, "the simulator's truth", [p])
        yield fleet, ep, truth, tmp
    finally:
        if watcher is not None:
            watcher.close()
        stop([p])
        log.close()


def _client(entries) -> None:
    c = zenoh.Config()
    for k, v in entries:
        c.insert_json5(k, json.dumps(v))
    zenoh.open(c).close()


def test_no_certificate_or_another_ca_cannot_connect(sim):
    fleet, ep, _, tmp = sim
    d = security.secrets_dir(config.load(fleet), fleet)
    other = security.init_secrets(config.load(fleet), tmp / "other-ca").directory
    base = [("mode", "client"), ("scouting/multicast/enabled", False), ("connect/endpoints", [ep])]
    tls = "transport/link/tls/"
    attempts = {
        "no certificate": base + [(tls + "root_ca_certificate", str(d / "ca.pem")), (tls + "verify_name_on_connect", False)],
        "plain tcp": [*base[:2], ("connect/endpoints", ["tcp/" + ep[4:]])],
        "another CA's robot1, trusting the fleet CA": base + [
            (tls + "root_ca_certificate", str(d / "ca.pem")), (tls + "enable_mtls", True),
            (tls + "connect_certificate", str(other / "robot1.pem")), (tls + "connect_private_key", str(other / "robot1.key")),
            (tls + "verify_name_on_connect", False)],
        "another CA altogether": bus.config_entries(bus.NetConfig(
            mode="client", connect=(ep,), tls=security.tls_files(other, "observer"))),
    }
    for what, entries in attempts.items():
        with pytest.raises(zenoh.ZError):
            _client(entries)
            pytest.fail(f"{what}: connected")
    # the same client with the fleet's observer certificate connects
    _client(bus.config_entries(bus.NetConfig(mode="client", connect=(ep,), tls=security.tls_files(d, "observer"))))


def test_robot1_and_the_observer_never_move_robot2(sim):
    fleet, ep, truth, _ = sim
    robot1 = session_as(fleet, "robot1", connect=(ep,))
    observer = session_as(fleet, "observer", connect=(ep,))
    try:
        wait_for(lambda: list(robot1.info.peers_zid()) and list(observer.info.peers_zid()), 20, "the attackers' links")
        start1, start2 = truth.last("robot1"), truth.last("robot2")
        n0 = len(truth.poses["robot2"])
        go = msgs.encode(msgs.CmdVel(linear=0.3, angular=0.5))
        stop_ev = threading.Event()

        def attack() -> None:
            while not stop_ev.is_set():
                for k in ("robot/robot2/cmd_vel", "robot/*/cmd_vel", "robot/**"):
                    robot1.put(k, go)
                for k in ("robot/robot2/cmd_vel", "robot/*/cmd_vel"):
                    observer.put(k, go)
                robot1.put(keys.cmd_vel("robot1"), go)      # allowed: robot1 drives itself
                stop_ev.wait(0.05)

        t = threading.Thread(target=attack, daemon=True)
        t.start()
        try:
            # >= 1 s of attack: 0.3 m at 0.3 m/s
            wait_for(lambda: truth.moved("robot1", start1) > 0.3, 30, "robot1 driving itself")
        finally:
            stop_ev.set()
            t.join(5)
        robot1.put(keys.cmd_vel("robot1"), msgs.encode(msgs.CmdVel(linear=0.0, angular=0.0)))
        assert len(truth.poses["robot2"]) - n0 >= 20, "too few truth samples of robot2 during the attack"
        assert truth.max_moved("robot2", start2, n0) < 1e-6, truth.poses["robot2"][-1]
    finally:
        robot1.close()
        observer.close()


def test_the_operator_drives_every_robot(sim):
    fleet, ep, truth, _ = sim
    for name in ("robot1", "robot2"):
        before = truth.last(name)
        r = subprocess.run(fleet_cmd("drive", name, "0.3", "0.0", "--seconds", "1", "--fleet", str(fleet),
                                     "--connect", ep, "--wait", "30"), cwd=ROOT, capture_output=True, text=True,
                           timeout=scaled(120))
        assert r.returncode == 0, r.stderr[-2000:]
        wait_for(lambda n=name, b=before: truth.moved(n, b) > 0.1, 15, f"{name} driven by the operator")
