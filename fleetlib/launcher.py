"""`fleet up`: the simulator and one agent per robot as supervised processes, a recorder,
a progress view, and at the end a complete run directory (docs/run_dir.md).

Process model (honcho/uvicorn style, plus restarts):
- every child is ``sys.executable -m fleetlib.cli ...`` started without a shell, in its own
  session (so a terminal Ctrl-C reaches only the launcher, which then stops the children
  in order), stdout and stderr to ``RUN_DIR/logs/<name>.log``;
- an agent that exits (non-zero status or a signal) is restarted after an exponential
  backoff (0.5 s doubling to 10 s, reset after it ran 10 s stably); it restores its filter
  from its checkpoint in ``RUN_DIR/state/<name>``; the others carry on;
- the simulator ending its duration ends the run (status 0); the simulator dying ends it
  with status 1, and what was recorded is still written;
- Ctrl-C / SIGTERM: agents get SIGINT first, then the simulator, each group a grace period
  (default 10 s) before SIGKILL; a second Ctrl-C kills at once. Status 130 / 143.

Network: peer to peer on loopback, no router. The simulator listens on the fleet's
``network.listen`` (or ``--listen``); when the default port is taken a free loopback port
is chosen and said. The launcher's own session (recorder and progress view) listens on a
free loopback port, the *hub*: agents connect to the simulator and to the hub, the
simulator connects to the hub, so that the network is whole before simulated time starts.
Agents are started first; the simulator once every agent's liveliness token is up (or
after ``--agent-timeout`` s), so no robot misses the start of the run.
With ``[security] mode = "mtls"`` every link is mutual TLS (``tls/`` endpoints) and each
child presents its own identity (``--identity``: the robot for an agent, ``sim``); the
launcher's session (recorder, progress view, viewer) is the ``observer``. The secrets are
checked before anything starts.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import logging
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

from .bus import NetConfig, open_session, tls_endpoint
from .config import FleetCfg, load
from .errors import ConfigError, MrslamError
from .recorder import DEFAULT_CAMERA_HZ, RunRecorder, write_json_atomic
from .cli import parse_args

log = logging.getLogger("fleetlib.launcher")

BACKOFF_INITIAL_S = 0.5
BACKOFF_MAX_S = 10.0
STABLE_S = 10.0
GRACE_S = 10.0


# ---------------------------------------------------------------------------------------------
# Supervision
# ---------------------------------------------------------------------------------------------


@dataclass
class ChildSpec:
    """One supervised process: ``argv`` without a shell; ``restart`` on exit (agents)."""

    name: str
    argv: list[str]
    log_path: Path | None = None
    restart: bool = False
    env: dict[str, str] | None = None


@dataclass
class Exit:
    name: str
    returncode: int
    uptime_s: float
    restart_in_s: float | None     # None: not restarted


@dataclass
class Child:
    spec: ChildSpec
    proc: subprocess.Popen | None = None
    started_at: float = 0.0
    starts: int = 0
    restarts: int = 0
    backoff_s: float = BACKOFF_INITIAL_S
    restart_at: float | None = None
    exits: list[dict] = field(default_factory=list)
    pids: list[int] = field(default_factory=list)
    stopping: bool = False
    reaped: bool = False
    _log = None

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc is not None else None

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None


class Supervisor:
    """Starts, watches, restarts with backoff and stops child processes.

    ``poll()`` reaps exits and (re)starts what is due; it returns the exits it saw. Exits of
    children without ``restart`` are returned for the caller to act on.
    """

    def __init__(
        self,
        *,
        backoff_initial_s: float = BACKOFF_INITIAL_S,
        backoff_max_s: float = BACKOFF_MAX_S,
        stable_s: float = STABLE_S,
        on_change: Callable[[], None] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.backoff_initial_s = backoff_initial_s
        self.backoff_max_s = backoff_max_s
        self.stable_s = stable_s
        self.children: dict[str, Child] = {}
        self.on_change = on_change
        self.clock = clock
        self.stopping = False

    def add(self, spec: ChildSpec) -> Child:
        c = self.children[spec.name] = Child(spec=spec, backoff_s=self.backoff_initial_s)
        return c

    def start(self, name: str) -> Child:
        c = self.children[name]
        spec = c.spec
        if c._log is None and spec.log_path is not None:
            spec.log_path.parent.mkdir(parents=True, exist_ok=True)
            c._log = open(spec.log_path, "ab", buffering=0)
        out = c._log if c._log is not None else subprocess.DEVNULL
        if c.starts and c._log is not None:
            c._log.write(f"\n----- restart {c.restarts} of {name} -----\n".encode())
        env = None if spec.env is None else {**os.environ, **spec.env}
        c.proc = subprocess.Popen(
            spec.argv, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env, start_new_session=True,
        )
        c.started_at = self.clock()
        c.starts += 1
        c.restart_at = None
        c.reaped = False
        c.pids.append(c.proc.pid)
        log.info("started %s (pid %d)", name, c.proc.pid)
        self._changed()
        return c

    def _changed(self) -> None:
        if self.on_change is not None:
            self.on_change()

    def poll(self) -> list[Exit]:
        now = self.clock()
        exits: list[Exit] = []
        for name, c in self.children.items():
            if c.proc is not None and c.restart_at is None and not c.reaped and not c.stopping:
                rc = c.proc.poll()
                if rc is not None:
                    uptime = now - c.started_at
                    c.exits.append({"returncode": rc, "uptime_s": round(uptime, 3),
                                    "at": _dt.datetime.now().isoformat(timespec="seconds")})
                    restart_in = None
                    if c.spec.restart and not self.stopping:
                        if uptime >= self.stable_s:
                            c.backoff_s = self.backoff_initial_s
                        restart_in = c.backoff_s
                        c.restart_at = now + restart_in
                        c.backoff_s = min(c.backoff_s * 2.0, self.backoff_max_s)
                        log.warning("%s exited with status %d after %.1f s; restarting in %.1f s",
                                    name, rc, uptime, restart_in)
                    else:
                        c.reaped = True
                    exits.append(Exit(name, rc, uptime, restart_in))
                    self._changed()
            if c.restart_at is not None and now >= c.restart_at and not self.stopping:
                c.restarts += 1
                self.start(name)
        return exits

    def stop(self, names: Sequence[str] | None = None, *, grace_s: float = GRACE_S,
             sig: int = signal.SIGINT, force: Callable[[], bool] | None = None) -> dict[str, int]:
        """SIGINT (``sig``) to each running child of ``names``, SIGKILL after ``grace_s``.

        ``force()`` returning True (a second Ctrl-C) kills at once. Returns name -> status.
        """
        names = list(self.children) if names is None else list(names)
        todo = []
        for n in names:
            c = self.children[n]
            c.stopping = True
            c.restart_at = None
            if c.running:
                try:
                    c.proc.send_signal(sig)
                except ProcessLookupError:
                    pass
                todo.append(c)
        deadline = self.clock() + grace_s
        while any(c.running for c in todo):
            if self.clock() >= deadline or (force is not None and force()):
                for c in todo:
                    if c.running:
                        log.warning("%s did not stop within %.1f s: SIGKILL", c.spec.name, grace_s)
                        c.proc.kill()
                break
            time.sleep(0.05)
        out = {}
        for c in todo:
            rc = c.proc.wait()
            c.exits.append({"returncode": rc, "uptime_s": round(self.clock() - c.started_at, 3), "stopped": True,
                            "at": _dt.datetime.now().isoformat(timespec="seconds")})
            out[c.spec.name] = rc
        self._changed()
        return out

    def kill_all(self) -> None:
        for c in self.children.values():
            c.stopping = True
            c.restart_at = None
            if c.running:
                c.proc.kill()
        for c in self.children.values():
            if c.proc is not None:
                c.proc.wait()

    def close_logs(self) -> None:
        for c in self.children.values():
            if c._log is not None:
                c._log.close()
                c._log = None

    def table(self) -> dict[str, dict]:
        return {
            n: {"pid": c.pid, "pids": list(c.pids), "argv": c.spec.argv,
                "log": str(c.spec.log_path) if c.spec.log_path else None, "restarts": c.restarts,
                "running": c.running, "exits": list(c.exits)}
            for n, c in self.children.items()
        }


# ---------------------------------------------------------------------------------------------
# Endpoints
# ---------------------------------------------------------------------------------------------


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def port_taken(host: str, port: int) -> bool:
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            return True
    return False


def split_tcp(ep: str) -> tuple[str, int] | None:
    """("127.0.0.1", 7447) for "tcp/127.0.0.1:7447" (or tls/...), else None."""
    if not ep.startswith(("tcp/", "tls/")):
        return None
    host, _, port = ep[4:].rpartition(":")
    try:
        return host.strip("[]"), int(port)
    except ValueError:
        return None


def choose_listen(cfg: FleetCfg, listen: Sequence[str] | None) -> tuple[str, str | None]:
    """The simulator's endpoint, and a note when the fleet file's default port was taken."""
    if listen:
        return listen[0], None
    ep = cfg.network.listen[0] if cfg.network.listen else "tcp/127.0.0.1:7447"
    hp = split_tcp(ep)
    if hp is not None and hp[0] in ("127.0.0.1", "localhost") and (hp[1] == 0 or port_taken("127.0.0.1", hp[1])):
        new = f"{ep[:3]}/127.0.0.1:{free_port()}"
        note = f"port {hp[1]} is taken; the simulator listens on {new} instead" if hp[1] else None
        return new, note
    return ep, None


# ---------------------------------------------------------------------------------------------
# Progress
# ---------------------------------------------------------------------------------------------


def _fmt_bytes(n: float) -> str:
    for unit in ("B", "kB", "MB", "GB"):
        if abs(n) < 1000 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000.0
    return str(n)


class Progress:
    """A rich live table on a terminal; plain lines every ``period_s`` otherwise."""

    def __init__(self, robots: list[str], duration_s: float, *, enabled: bool = True, period_s: float = 5.0,
                 stream=None) -> None:
        self.robots = robots
        self.duration_s = duration_s
        self.stream = stream or sys.stdout
        self.enabled = enabled
        self.tty = enabled and self.stream.isatty()
        self.period_s = period_s
        self._next = 0.0
        self._live = None

    def _table(self, snap: dict, sup: Supervisor):
        from rich.table import Table

        dur = f" / {self.duration_s:.0f} s" if self.duration_s else ""
        t = Table(title=f"sim time {snap['stamp']:.1f} s{dur}   real-time factor {snap['rtf']:.2f}   "
                        f"recorded {snap['messages']} msgs, {_fmt_bytes(snap['bytes'])}")
        for col in ("robot", "agent", "landmarks", "merges", "bytes exchanged", "restarts"):
            t.add_column(col, justify="left" if col in ("robot", "agent") else "right")
        for n in self.robots:
            st = snap["stats"].get(n, {})
            c = sup.children.get(f"agent-{n}")
            state = "alive" if n in snap["alive"] else ("starting" if c is not None and c.running else "down")
            t.add_row(n, state, str(st.get("landmarks", "-")), str(st.get("merges", "-")),
                      _fmt_bytes(st.get("bytes_exchanged", 0)), str(c.restarts if c else 0))
        return t

    def line(self, snap: dict, sup: Supervisor) -> str:
        parts = [f"t={snap['stamp']:.1f}s rtf={snap['rtf']:.2f}"]
        for n in self.robots:
            st = snap["stats"].get(n, {})
            c = sup.children.get(f"agent-{n}")
            parts.append(f"{n}: lm={st.get('landmarks', '-')} merges={st.get('merges', '-')} "
                         f"bytes={st.get('bytes_exchanged', 0)} restarts={c.restarts if c else 0}")
        return " | ".join(parts)

    def update(self, snap: dict, sup: Supervisor) -> None:
        if not self.enabled:
            return
        if self.tty:
            from rich.console import Console
            from rich.live import Live

            if self._live is None:
                self._live = Live(self._table(snap, sup), console=Console(file=self.stream), refresh_per_second=4,
                                  transient=False)
                self._live.start()
            else:
                self._live.update(self._table(snap, sup))
            return
        now = time.monotonic()
        if now >= self._next:
            self._next = now + self.period_s
            print(self.line(snap, sup), file=self.stream, flush=True)

    def close(self) -> None:
        if self._live is not None:
            self._live.stop()
            self._live = None


# ---------------------------------------------------------------------------------------------
# fleet up
# ---------------------------------------------------------------------------------------------


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="fleet up", description="Start the simulator and one agent per robot; "
                                 "write the run directory with a recording, figures and tables.")
    ap.add_argument("fleet", nargs="?", default="fleet.toml", help="fleet file (default ./fleet.toml)")
    ap.add_argument("--duration", type=float, default=None, metavar="S", help="simulated seconds (default sim.duration_s)")
    ap.add_argument("--run-dir", default=None, metavar="DIR", help="run directory (default runs/<timestamp>-<fleet>)")
    ap.add_argument("--listen", action="append", metavar="ENDPOINT", help="where the simulator listens")
    ap.add_argument("--connect", action="append", metavar="ENDPOINT",
                    help="extra endpoint (e.g. a Zenoh router) every process connects to")
    ap.add_argument("--no-progress", action="store_true", help="no live progress view")
    ap.add_argument("--lockstep", action="store_true", default=None, help="the simulator waits for the agents' frames")
    ap.add_argument("--rtf", type=float, default=None, metavar="X", help="real-time factor (0 = as fast as possible)")
    cam = ap.add_mutually_exclusive_group()
    cam.add_argument("--camera-record-hz", type=float, default=DEFAULT_CAMERA_HZ, metavar="HZ",
                     help=f"camera frames recorded per robot and second (default {DEFAULT_CAMERA_HZ})")
    cam.add_argument("--camera-record-all", action="store_true", help="record every camera frame")
    cam.add_argument("--no-camera-record", action="store_true", help="record no camera frames")
    ap.add_argument("--grace", type=float, default=GRACE_S, metavar="S", help="seconds before SIGKILL at shutdown")
    ap.add_argument("--agent-timeout", type=float, default=60.0, metavar="S",
                    help="wall seconds to wait for every agent's liveliness before starting the simulator anyway")
    ap.add_argument("--no-report", action="store_true", help="do not build the report at the end")
    ap.add_argument("--viewer", type=int, nargs="?", const=8765, default=None, metavar="PORT",
                    help="serve a live Foxglove WebSocket view on 127.0.0.1:PORT (default 8765; needs foxglove-sdk)")
    ap.add_argument("--agent-arg", action="append", default=[], metavar="ARG",
                    help="extra argument passed to every `fleet agent` (repeatable)")
    return ap


def default_run_dir(fleet_path: str, now: _dt.datetime | None = None) -> Path:
    now = now or _dt.datetime.now()
    return Path("runs") / f"{now.strftime('%Y%m%d-%H%M%S')}-{Path(fleet_path).stem}"


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "fleetlib.cli", *args]


class _Signals:
    """First SIGINT/SIGTERM asks to stop; a second forces."""

    def __init__(self) -> None:
        self.signum = 0
        self.count = 0
        self.event = threading.Event()
        self._old = {}

    def install(self) -> None:
        for s in (signal.SIGINT, signal.SIGTERM):
            self._old[s] = signal.signal(s, self._on)

    def _on(self, signum, _frame) -> None:
        self.count += 1
        if not self.signum:
            self.signum = signum
        if self.count == 1:
            print("\nfleet up: stopping (Ctrl-C again to force)", file=sys.stderr, flush=True)
        self.event.set()

    @property
    def forced(self) -> bool:
        return self.count >= 2

    def restore(self) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)


def up_main(argv: list[str] | None = None) -> int:
    ap = _parser()
    args = parse_args(ap, argv)
    if isinstance(args, int):
        return args
    try:
        cfg = load(args.fleet)
    except ConfigError as e:
        print(str(e), file=sys.stderr)
        return 2
    except OSError as e:
        print(f"fleet up: cannot read {args.fleet}: {e}", file=sys.stderr)
        return 2
    if not cfg.robots:
        print(f"fleet up: {args.fleet} declares no robots", file=sys.stderr)
        return 2
    if args.rtf is not None and args.rtf < 0:
        print("fleet up: --rtf must be >= 0", file=sys.stderr)
        return 2
    tls = cfg.security.mode == "mtls"
    if any(ep.startswith("tls/") for ep in args.listen or ()) and not tls:
        print(f"fleet up: a tls/ endpoint needs [security] mode = \"mtls\" in {args.fleet} "
              "(and `fleet secure init`)", file=sys.stderr)
        return 2
    if tls:
        from .security import OBSERVER, SIM, check_secrets, with_lines

        try:
            for ep in [*(args.listen or ()), *(args.connect or ())]:
                tls_endpoint(ep)
        except ValueError as e:
            print(f"fleet up: {e}", file=sys.stderr)
            return 2
        problems = check_secrets(cfg, args.fleet, [r.name for r in cfg.robots] + [SIM, OBSERVER])
        if problems:
            raise ConfigError(with_lines(args.fleet, problems))
    camera_hz = None if args.camera_record_all else (0.0 if args.no_camera_record else args.camera_record_hz)
    return Run(cfg, args, camera_hz, argv=list(sys.argv[2:] if argv is None else argv)).run()


class Run:
    """One `fleet up` run (kept as an object so that replay can reuse its parts)."""

    def __init__(self, cfg: FleetCfg, args, camera_hz: float | None, argv: list[str] | None = None) -> None:
        self.argv = list(argv or [])
        self.cfg = cfg
        self.args = args
        self.camera_hz = camera_hz
        self.names = [r.name for r in cfg.robots]
        self.duration = cfg.sim.duration_s if args.duration is None else args.duration
        self.run_dir = Path(args.run_dir) if args.run_dir else default_run_dir(args.fleet)
        self.sig = _Signals()
        self.sup = Supervisor(on_change=self.write_run_json)
        self.meta: dict = {}
        self._json_lock = threading.Lock()

    # -- run.json --------------------------------------------------------------------------
    def write_run_json(self) -> None:
        if not self.meta:
            return
        with self._json_lock:
            self.meta["processes"] = self.sup.table()
            self.meta["restarts"] = {n: self.sup.children[f"agent-{n}"].restarts
                                     for n in self.names if f"agent-{n}" in self.sup.children}
            write_json_atomic(self.run_dir / "run.json", self.meta)

    # -- the run ---------------------------------------------------------------------------
    def run(self) -> int:
        args, cfg = self.args, self.cfg
        rd = self.run_dir
        try:
            rd.mkdir(parents=True, exist_ok=True)
            for sub in ("logs", "state", "robots", "truth"):
                (rd / sub).mkdir(exist_ok=True)
            shutil.copyfile(args.fleet, rd / "fleet.toml")
        except OSError as e:
            print(f"fleet up: cannot create the run directory {rd}: {e}", file=sys.stderr)
            return 1
        sim_ep, note = choose_listen(cfg, args.listen)
        if note:
            print(f"fleet up: {note}", file=sys.stderr)
        tls = cfg.security.mode == "mtls"
        hub_ep = f"{'tls' if tls else 'tcp'}/127.0.0.1:{free_port()}"
        extra = list(args.connect or [])
        if tls:                 # every link TLS (tcp/ endpoints are served as tls/)
            sim_ep, extra = tls_endpoint(sim_ep), [tls_endpoint(e) for e in extra]
        self.meta = {
            "kind": "sim", "started": _dt.datetime.now().isoformat(timespec="seconds"), "duration_s": self.duration,
            "robots": self.names, "initial_pose": cfg.slam.initial_pose, "command": ["fleet", "up", *self.argv], "seed": cfg.sim.seed, "status": "starting",
            "endpoint": sim_ep, "hub": hub_ep, "pid": os.getpid(), "lockstep": bool(args.lockstep) or cfg.sim.lockstep,
            "rtf": cfg.sim.real_time_factor if args.rtf is None else args.rtf,
            "camera_record_hz": self.camera_hz, "fleet": str(Path(args.fleet).resolve()),
        }
        self.write_run_json()

        from .security import OBSERVER, SIM, secure_net

        # the recorder, progress view and viewer only read: the observer identity
        session = open_session(secure_net(cfg, args.fleet, OBSERVER, NetConfig(listen=(hub_ep,),
                                                                               connect=(sim_ep, *extra))))
        start_poses = {r.name: list(r.pose) for r in cfg.robots}
        rec = RunRecorder(rd, robots=self.names, start_poses=start_poses, camera_hz=self.camera_hz)
        rec.attach(session)
        viewer = None
        if args.viewer is not None:
            viewer = _start_viewer(session, args.viewer, self.names, start_poses)
        progress = Progress(self.names, self.duration, enabled=not args.no_progress)
        self.sig.install()
        status = 0
        reason = "finished"
        try:
            for n in self.names:
                argv = _cli("agent", args.fleet, "--robot", n, "--identity", n, "--connect", sim_ep, "--connect", hub_ep,
                            "--state-dir", str(rd / "state" / n), *[a for e in extra for a in ("--connect", e)],
                            *args.agent_arg)
                self.sup.add(ChildSpec(f"agent-{n}", argv, rd / "logs" / f"agent-{n}.log", restart=True))
            sim_argv = _cli("sim", args.fleet, "--identity", SIM, "--listen", sim_ep, "--connect", hub_ep,
                            *[a for e in extra for a in ("--connect", e)], "--duration", str(self.duration))
            if args.lockstep:
                sim_argv.append("--lockstep")
            if args.rtf is not None:
                sim_argv += ["--rtf", str(args.rtf)]
            self.sup.add(ChildSpec("sim", sim_argv, rd / "logs" / "sim.log", restart=False))
            for n in self.names:
                self.sup.start(f"agent-{n}")
            self.meta["status"] = "waiting for agents"
            self.write_run_json()
            deadline = time.monotonic() + args.agent_timeout
            while not self.sig.signum and time.monotonic() < deadline:
                self.sup.poll()
                if set(self.names) <= rec.snapshot()["alive"]:
                    break
                self.sig.event.wait(0.1)
            else:
                if not self.sig.signum:
                    missing = sorted(set(self.names) - rec.snapshot()["alive"])
                    print(f"fleet up: no liveliness from {', '.join(missing)} after {args.agent_timeout:.0f} s; "
                          "starting the simulator anyway", file=sys.stderr)
            if not self.sig.signum:
                self.sup.start("sim")
                self.meta["status"] = "running"
                self.write_run_json()
            while not self.sig.signum:
                for ex in self.sup.poll():
                    if ex.name == "sim":
                        if ex.returncode == 0:
                            reason = "finished"
                        else:
                            reason = f"simulator exited with status {ex.returncode}"
                            print(f"fleet up: {reason}; see {rd / 'logs' / 'sim.log'}", file=sys.stderr)
                            status = 1
                        break
                else:
                    progress.update(rec.snapshot(), self.sup)
                    self.sig.event.wait(0.2)
                    continue
                break
            if self.sig.signum:
                reason = f"signal {signal.Signals(self.sig.signum).name}"
                status = 128 + self.sig.signum
            # posteriors for the sparsity figures, while the agents are still up
            if not self.sig.forced:
                _fetch_posteriors(session, self.names, rd)
            self.meta["status"] = "stopping"
            self.write_run_json()
            self.sup.stopping = True
            force = (lambda: self.sig.forced)
            self.sup.stop([f"agent-{n}" for n in self.names], grace_s=args.grace, force=force)
            self.sup.stop(["sim"], grace_s=args.grace, force=force)
        finally:
            progress.close()
            self.sup.kill_all()
            self.sup.close_logs()
            if viewer is not None:
                viewer.stop()
            rec.flush_queue(timeout_s=0.5 if self.sig.forced else 10.0)
            rec.close()
            try:
                session.close()
            except Exception as e:  # noqa: BLE001 - shutting down
                log.debug("session close: %s", e)
            self.meta["status"] = reason
            self.meta["exit_status"] = status
            self.meta["ended"] = _dt.datetime.now().isoformat(timespec="seconds")
            self.meta["recorded"] = {"messages": rec.messages, "bytes": rec.bytes, "camera_skipped": rec.camera_skipped}
            self.write_run_json()
            self.sig.restore()
        if not self.args.no_report and not self.sig.forced:
            try:
                from . import report

                rep = report.build(rd)
                print(report.format_landmark_table(rep))
                print(f"run directory: {rd}  (figures in {rd / 'figures'}, report {rd / 'report.json'})")
            except (MrslamError, OSError, ValueError) as e:
                print(f"fleet up: could not build the report: {e}", file=sys.stderr)
                status = status or 1
        return status


def _fetch_posteriors(session, names: list[str], rd: Path, timeout_s: float = 3.0) -> None:
    """Ask each agent's queryable ``robot/<name>/posterior`` and keep it in the run dir."""
    from . import keys, msgs

    for n in names:
        try:
            replies = session.get(keys.posterior(n), timeout=timeout_s)
            for reply in replies:
                ok = getattr(reply, "ok", None)
                if ok is None:
                    continue
                m = msgs.decode(ok.payload.to_bytes(), msgs.Posterior)
                import msgspec

                write_json_atomic(rd / "robots" / n / "posterior.json", msgspec.to_builtins(m))
                break
        except Exception as e:  # noqa: BLE001 - optional: the report falls back to the checkpoint
            log.info("no posterior from %s: %s", n, e)


def _start_viewer(session, port: int, names: list[str], start_poses: dict):
    try:
        from .viewer import LiveViewer
    except ImportError as e:
        print(f"fleet up: the live viewer needs foxglove-sdk ({e})", file=sys.stderr)
        return None
    try:
        v = LiveViewer(session, names, port=port, start_poses=start_poses)
        print(f"fleet up: live view on ws://127.0.0.1:{v.port} (Foxglove: open connection, Foxglove WebSocket)",
              file=sys.stderr)
        return v
    except Exception as e:  # noqa: BLE001 - the viewer is optional
        print(f"fleet up: could not start the live viewer: {e}", file=sys.stderr)
        return None
