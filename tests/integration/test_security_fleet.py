"""The seed experiment as `fleet up` runs it, with ``[security] mode = "mtls"``: the
simulator at ``--listen tls/127.0.0.1:PORT``, each child with its own identity, the agents
still map and merge; an outside Zenoh program joins with `fleet secure zenoh-config`'s
output. `fleet up` refuses to start without its secrets."""

from __future__ import annotations

import json
import subprocess
import threading

import pytest
import zenoh

from security_util import secure_fleet
from testkit import ROOT, fleet_cmd, free_port, scaled, wait_accepting, wait_exit, wait_for

pytestmark = pytest.mark.slow

ROBOTS = ("turtlebot1", "turtlebot2")


def _seed_text() -> str:
    text = (ROOT / "fleet.toml").read_text()
    assert "[security]" not in text
    return text + '\n[security]\nmode = "mtls"\n'


def test_fleet_up_refuses_to_start_without_secrets(tmp_path):
    fleet = tmp_path / "fleet.toml"
    fleet.write_text(_seed_text())
    r = subprocess.run(fleet_cmd("up", str(fleet), "--duration", "5", "--no-progress", "--run-dir", str(tmp_path / "rd")),
                       cwd=ROOT, capture_output=True, text=True, timeout=scaled(60))
    assert r.returncode == 2, r.stderr[-2000:]
    line = fleet.read_text().splitlines().index("[security]") + 1
    assert f"{fleet}:{line}: security.dir: {tmp_path / 'secrets'}: no such directory" in r.stderr
    assert not (tmp_path / "rd").exists()


def test_seed_experiment_runs_and_merges_under_mtls(tmp_path):
    fleet = secure_fleet(tmp_path, _seed_text())
    port = free_port()
    rd = tmp_path / "run"
    # 35 s: with unknown start poses a merge needs two landmarks in common, and the seed run's
    # second one comes at about 25 s (turtlebot1 first sees landmark 6 at 24.9 s): a 25-s run
    # merged or not by a tenth of a second
    up = subprocess.Popen(fleet_cmd("up", str(fleet), "--duration", "35", "--listen", f"tls/127.0.0.1:{port}",
                                    "--no-progress", "--no-report", "--run-dir", str(rd)),
                          cwd=ROOT, stdout=open(tmp_path / "up.log", "w"), stderr=subprocess.STDOUT)
    session = None
    try:
        def running():
            try:
                return json.loads((rd / "run.json").read_text()).get("status") == "running"
            except (OSError, json.JSONDecodeError):
                return False

        wait_for(running, 90, "the run to start", [up])
        wait_accepting(f"tls/127.0.0.1:{port}", 90, "the simulator", proc=up)
        # an outside Zenoh program, configured by `fleet secure zenoh-config` alone
        cfg_text = subprocess.run(fleet_cmd("secure", "zenoh-config", str(fleet), "--identity", "observer",
                                            "--connect", f"tls/127.0.0.1:{port}"),
                                  cwd=ROOT, capture_output=True, text=True, timeout=scaled(60), check=True).stdout
        session = zenoh.open(zenoh.Config.from_json5(cfg_text))
        seen: set[str] = set()
        lock = threading.Lock()

        def on(sample):
            with lock:
                seen.add(str(sample.key_expr))

        session.declare_subscriber("robot/*/odom", on)
        wait_for(lambda: {f"robot/{n}/odom" for n in ROBOTS} <= seen, 30, "odometry at the outside program", [up])
        session.close()
        session = None
        rc = wait_exit(up, 120, "fleet up to end the run", detail=lambda: (tmp_path / "up.log").read_text()[-3000:])
    finally:
        if session is not None:
            session.close()
        if up.poll() is None:
            up.kill()
            up.wait()
    log = (tmp_path / "up.log").read_text()
    assert rc == 0, log[-3000:]
    run = json.loads((rd / "run.json").read_text())
    assert run["endpoint"] == f"tls/127.0.0.1:{port}" and run["hub"].startswith("tls/127.0.0.1:")
    for name in ROBOTS:
        argv = run["processes"][f"agent-{name}"]["argv"]
        assert argv[argv.index("--identity") + 1] == name
        assert run["restarts"][name] == 0
    sim_argv = run["processes"]["sim"]["argv"]
    assert sim_argv[sim_argv.index("--identity") + 1] == "sim"
    for name in ROBOTS:
        other = [n for n in ROBOTS if n != name]
        merged = json.loads((rd / "robots" / name / "merged.json").read_text())
        assert merged["merged_with"] == other, merged["merged_with"]
        assert len(merged["landmarks"]) >= 5, len(merged["landmarks"])
        own = json.loads((rd / "robots" / name / "map.json").read_text())
        assert len(own["landmarks"]) >= 3
        assert (rd / "robots" / name / "posterior.json").exists()      # the observer's query was answered
    for f in (rd / "logs").iterdir():
        assert "Traceback" not in f.read_text(), f
