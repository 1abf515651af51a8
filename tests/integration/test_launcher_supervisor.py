"""The supervisor of `fleet up` with small real Python child processes.

Backoff schedules are checked against an injected clock (no wall-clock assertions);
stopping is checked with children that exit on SIGINT and children that ignore it.
"""

from __future__ import annotations

import signal
import socket
import sys

from testkit import wait_for

from fleet.endpoints import choose_listen, port_taken, split_tcp
from fleet.launcher import up_main
from fleet.supervisor import ChildSpec, Supervisor
from fleetlib import config

PY = sys.executable
EXIT3 = [PY, "-c", "import sys; sys.exit(3)"]
# SIGINT handled explicitly, as every fleet process does (robot_agent.node, sim_server.node, ...):
# a child inherits an ignored SIGINT from a parent started in the background of a script
# (`cmd &` without job control), and Python then installs no KeyboardInterrupt handler of its own
SLEEPER = [PY, "-c", "import signal, time, sys\nsignal.signal(signal.SIGINT, signal.default_int_handler)\n"
                     "print('up', flush=True)\ntime.sleep(60)"]
STUBBORN = [PY, "-c", "import signal, time\nsignal.signal(signal.SIGINT, signal.SIG_IGN)\n"
                      "signal.signal(signal.SIGTERM, signal.SIG_IGN)\nprint('up', flush=True)\ntime.sleep(60)"]


class FakeClock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def test_crashing_child_is_restarted_with_doubling_backoff(tmp_path):
    clock = FakeClock()
    sup = Supervisor(backoff_initial_s=0.5, backoff_max_s=2.0, stable_s=10.0, clock=clock)
    sup.add(ChildSpec("agent-a", EXIT3, tmp_path / "a.log", restart=True))
    sup.start("agent-a")
    delays = []
    for _ in range(5):
        c = sup.children["agent-a"]
        c.proc.wait()
        exits = sup.poll()
        assert [e.name for e in exits] == ["agent-a"] and exits[0].returncode == 3
        delays.append(exits[0].restart_in_s)
        # not yet due: nothing starts
        clock.t += exits[0].restart_in_s * 0.5
        assert sup.poll() == [] and not c.running and c.restart_at is not None
        clock.t += exits[0].restart_in_s * 0.5
        sup.poll()
        assert c.proc is not None and c.restart_at is None
    assert delays == [0.5, 1.0, 2.0, 2.0, 2.0]
    assert sup.children["agent-a"].restarts == 5
    assert len(set(sup.children["agent-a"].pids)) == 6
    sup.stop(grace_s=5)
    sup.close_logs()
    assert (tmp_path / "a.log").read_text().count("----- restart") == 5


def test_backoff_resets_after_a_stable_run(tmp_path):
    clock = FakeClock()
    sup = Supervisor(backoff_initial_s=0.5, backoff_max_s=10.0, stable_s=10.0, clock=clock)
    sup.add(ChildSpec("agent-a", EXIT3, None, restart=True))
    sup.start("agent-a")
    c = sup.children["agent-a"]
    seen = []
    for uptime in (0.1, 0.1, 0.1, 30.0, 0.1):
        c.proc.wait()
        clock.t += uptime          # how long the child "ran" by the supervisor's clock
        (ex,) = sup.poll()
        seen.append(ex.restart_in_s)
        clock.t += ex.restart_in_s
        sup.poll()
    assert seen == [0.5, 1.0, 2.0, 0.5, 1.0]
    sup.stop(grace_s=5)


def test_a_child_without_restart_is_reported_once(tmp_path):
    sup = Supervisor()
    sup.add(ChildSpec("sim", EXIT3, None, restart=False))
    sup.add(ChildSpec("agent-b", SLEEPER, tmp_path / "b.log", restart=True))
    sup.start("sim")
    sup.start("agent-b")
    exits = wait_for(lambda: sup.poll(), what="the sim's exit")
    # SIGINT only once the child runs its own code: one that arrives while the interpreter is
    # still starting can be swallowed by the import machinery (measured: 2 of 300 children
    # SIGINTed within 60 ms of their start slept on), and the supervisor then rightly SIGKILLs
    wait_for(lambda: "up" in (tmp_path / "b.log").read_text(), what="agent-b to start")
    assert [(e.name, e.returncode, e.restart_in_s) for e in exits] == [("sim", 3, None)]
    assert sup.poll() == []
    assert sup.children["agent-b"].running        # the others carry on
    rc = sup.stop(["agent-b"], grace_s=10)
    assert rc["agent-b"] == -signal.SIGINT or rc["agent-b"] == 1  # KeyboardInterrupt in the child


def test_stop_sends_sigint_then_sigkill_after_the_grace_period(tmp_path):
    sup = Supervisor()
    sup.add(ChildSpec("nice", [PY, "-c", "import signal, sys, time\n"
                                        "signal.signal(signal.SIGINT, lambda *a: sys.exit(130))\n"
                                        "print('up', flush=True)\ntime.sleep(60)"], tmp_path / "n.log"))
    sup.add(ChildSpec("stubborn", STUBBORN, tmp_path / "s.log"))
    sup.start("nice")
    sup.start("stubborn")
    for n in ("n", "s"):
        wait_for(lambda: "up" in (tmp_path / f"{n}.log").read_text(), what=f"{n} to start")
    rc = sup.stop(grace_s=1.0)
    assert rc == {"nice": 130, "stubborn": -signal.SIGKILL}
    assert not any(c.running for c in sup.children.values())
    assert sup.poll() == []                       # stopped children are neither reported nor restarted


def test_force_kills_at_once(tmp_path):
    sup = Supervisor()
    sup.add(ChildSpec("stubborn", STUBBORN, tmp_path / "s.log"))
    sup.start("stubborn")
    wait_for(lambda: "up" in (tmp_path / "s.log").read_text(), what="start")
    rc = sup.stop(grace_s=600.0, force=lambda: True)
    assert rc == {"stubborn": -signal.SIGKILL}


def test_split_and_choose_listen(tmp_path):
    assert split_tcp("tcp/127.0.0.1:7447") == ("127.0.0.1", 7447)
    assert split_tcp("udp/1.2.3.4:1") is None
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        assert port_taken("127.0.0.1", port)
        cfg = config.loads(f'[network]\nlisten = ["tcp/127.0.0.1:{port}"]\n[[robots]]\nname = "a"\npose = [0, 0, 0]\n')
        ep, note = choose_listen(cfg, None)
        assert ep != f"tcp/127.0.0.1:{port}" and ep.startswith("tcp/127.0.0.1:")
        assert note and str(port) in note
        # an explicit --listen is used as given
        assert choose_listen(cfg, [f"tcp/127.0.0.1:{port}"]) == (f"tcp/127.0.0.1:{port}", None)


def test_bad_fleet_file_exits_2_before_starting_anything(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('[[robots]]\nname = "a b"\npose = [0, 0]\n')
    rd = tmp_path / "run"
    assert up_main([str(bad), "--run-dir", str(rd)]) == 2
    assert not rd.exists()
    err = capsys.readouterr().err
    assert "bad.toml:" in err and "robots[0]" in err
    assert up_main([str(tmp_path / "missing.toml"), "--run-dir", str(rd)]) == 2
    assert up_main(["--rtf", "-1", str(bad)]) == 2


def test_progress_view_renders_on_a_terminal_and_as_lines():
    import io

    from fleet.progress import Progress

    class Tty(io.StringIO):
        def isatty(self):
            return True

    sup = Supervisor()
    sup.add(ChildSpec("agent-a", EXIT3, None, restart=True))
    snap = {"stamp": 12.5, "rtf": 0.98, "status": None, "messages": 10, "bytes": 12345, "alive": {"a"},
            "stats": {"a": {"landmarks": 4, "merges": 2, "bytes_exchanged": 2048}}}
    tty = Tty()
    p = Progress(["a", "b"], 75.0, stream=tty)
    p.update(snap, sup)
    p.close()
    out = tty.getvalue()
    assert "12.5" in out and "0.98" in out and "alive" in out and "2.0 kB" in out
    plain = io.StringIO()
    p = Progress(["a", "b"], 75.0, stream=plain)
    p.update(snap, sup)
    p.update(snap, sup)          # within the period: one line only
    assert plain.getvalue().count("\n") == 1
    assert "t=12.5s rtf=0.98" in plain.getvalue() and "a: lm=4 merges=2 bytes=2048" in plain.getvalue()
    quiet = io.StringIO()
    Progress(["a"], 0.0, enabled=False, stream=quiet).update(snap, sup)
    assert quiet.getvalue() == ""
