"""`fleet up`: the simulator and one agent per robot as supervised processes, a recorder,
a progress view, and at the end a complete run directory (docs/run_dir.md).

Process model (``fleet.supervisor``): every child is ``sys.executable -m fleet ...``, in its own
session, logging to ``RUN_DIR/logs/<name>.log``.
- an agent that exits is restarted with backoff; it restores its filter from its checkpoint
  in ``RUN_DIR/state/<name>``; the others carry on;
- the simulator ending its duration ends the run (status 0); the simulator dying ends it
  with status 1, and what was recorded is still written;
- Ctrl-C / SIGTERM: agents get SIGINT first, then the simulator, each group a grace period
  (default 10 s) before SIGKILL; a second Ctrl-C kills at once. Status 130 / 143.

Network (``fleet.endpoints``): peer to peer on loopback, no router. The simulator listens on the
fleet's ``network.listen`` (or ``--listen``); when the default port is taken a free loopback
port is chosen and said. The launcher's own session (recorder and progress view) listens on a
free loopback port, the *hub*: agents connect to the simulator and to the hub, the
simulator connects to the hub, so that the network is whole before simulated time starts.
Agents are started first; the simulator once every agent's liveliness token is up (or
after ``--agent-timeout`` s), so no robot misses the start of the run.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import logging
import os
import shutil
import signal
import sys
import threading
import time
from pathlib import Path

from fleetlib.bus import NetConfig, open_session, tls_endpoint
from fleetlib.cliargs import parse_args
from fleetlib.config import FleetCfg, load
from fleetlib.errors import ConfigError, MrslamError
from fleetlib.security import OBSERVER, SIM, secure_net

from . import settle
from .endpoints import choose_listen, free_port
from .progress import Progress
from .recorder import DEFAULT_CAMERA_HZ, RunRecorder, fetch_posteriors
from .rundir import write_json_atomic
from .supervisor import GRACE_S, ChildSpec, Signals, Supervisor, fleet_argv, warm_seif_kernels

log = logging.getLogger("fleet.launcher")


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
    ap.add_argument("--settle", type=float, default=settle.DEFAULT_TIMEOUT_S, metavar="S",
                    help="at the end, wall seconds to wait for every agent's last merge round on the final "
                         f"posteriors (default {settle.DEFAULT_TIMEOUT_S:.0f}; 0: stop at once)")
    ap.add_argument("--agent-timeout", type=float, default=60.0, metavar="S",
                    help="wall seconds to wait for every agent's liveliness before starting the simulator anyway")
    ap.add_argument("--no-report", action="store_true", help="do not build the report at the end")
    ap.add_argument("--viewer", type=int, nargs="?", const=8765, default=None, metavar="PORT",
                    help="serve a live Foxglove WebSocket view on 127.0.0.1:PORT (default 8765; needs foxglove-sdk)")
    ap.add_argument("--agent-arg", action="append", default=[], metavar="ARG",
                    help="extra argument passed to every `fleet agent` (repeatable)")
    ap.add_argument("--ros2", action="store_true",
                    help="also run the ROS 2 bridge (`fleet ros2`, default: a client of rmw_zenohd at tcp/127.0.0.1:7447)")
    ap.add_argument("--ros2-arg", action="append", default=[], metavar="ARG",
                    help="extra argument passed to `fleet ros2`, e.g. --ros2-arg=--connect=tcp/127.0.0.1:7447 (repeatable)")
    return ap


def default_run_dir(fleet_path: str, now: _dt.datetime | None = None) -> Path:
    now = now or _dt.datetime.now()
    return Path("runs") / f"{now.strftime('%Y%m%d-%H%M%S')}-{Path(fleet_path).stem}"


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
        from fleetlib.security import OBSERVER, SIM, check_secrets, with_lines

        try:
            for ep in [*(args.listen or ()), *(args.connect or ())]:
                tls_endpoint(ep)
        except ValueError as e:
            print(f"fleet up: {e}", file=sys.stderr)
            return 2
        problems = check_secrets(cfg, args.fleet, [r.name for r in cfg.robots] + [SIM, OBSERVER])
        if problems:
            print(str(ConfigError(with_lines(args.fleet, problems))), file=sys.stderr)
            return 2
    if args.ros2:
        rc = _ros2_preflight(cfg, args.fleet)
        if rc:
            return rc
    camera_hz = None if args.camera_record_all else (0.0 if args.no_camera_record else args.camera_record_hz)
    return Run(cfg, args, camera_hz, argv=list(sys.argv[2:] if argv is None else argv)).run()


class Run:
    """One `fleet up` run: the run directory, the children, the recorder, the outcome."""

    def __init__(self, cfg: FleetCfg, args, camera_hz: float | None, argv: list[str] | None = None) -> None:
        self.argv = list(argv or [])
        self.cfg = cfg
        self.args = args
        self.camera_hz = camera_hz
        self.names = [r.name for r in cfg.robots]
        self.duration = cfg.sim.duration_s if args.duration is None else args.duration
        self.run_dir = Path(args.run_dir) if args.run_dir else default_run_dir(args.fleet)
        self.sig = Signals()
        self.sup = Supervisor(on_change=self.write_run_json)
        self.meta: dict = {}
        self._json_lock = threading.Lock()
        self.status = 0
        self.reason = "finished"

    # -- run.json --------------------------------------------------------------------------
    def write_run_json(self) -> None:
        if not self.meta:
            return
        with self._json_lock:
            self.meta["processes"] = self.sup.table()
            self.meta["restarts"] = {n: self.sup.children[f"agent-{n}"].restarts
                                     for n in self.names if f"agent-{n}" in self.sup.children}
            write_json_atomic(self.run_dir / "run.json", self.meta)

    def set_status(self, status: str) -> None:
        self.meta["status"] = status
        self.write_run_json()

    # -- the run ---------------------------------------------------------------------------
    def run(self) -> int:
        if not self._make_run_dir():
            return 1
        sim_ep, hub_ep = self._endpoints()
        # the recorder, progress view and viewer only read: the observer identity
        session = open_session(secure_net(self.cfg, self.args.fleet, OBSERVER,
                                          NetConfig(listen=(hub_ep,), connect=(sim_ep, *self.extra))))
        start_poses = {r.name: list(r.pose) for r in self.cfg.robots}
        rec = RunRecorder(self.run_dir, robots=self.names, start_poses=start_poses, camera_hz=self.camera_hz)
        rec.attach(session)
        viewer = start_viewer(session, self.args.viewer, self.names, start_poses) if self.args.viewer is not None else None
        progress = Progress(self.names, self.duration, enabled=not self.args.no_progress)
        self.sig.install()
        try:
            self._add_children(sim_ep, hub_ep)
            self._start_agents_then_sim(rec)
            self._supervise(rec, progress)
            if not self.sig.signum and self.status == 0:
                self._settle(rec)
            if not self.sig.forced:          # posteriors for the sparsity figures, while the agents are up
                fetch_posteriors(session, self.names, self.run_dir)
            self._stop_children()
        finally:
            progress.close()
            self._close(session, rec, viewer)
        if not self.args.no_report and not self.sig.forced:
            self._report()
        return self.status

    def _make_run_dir(self) -> bool:
        rd = self.run_dir
        try:
            rd.mkdir(parents=True, exist_ok=True)
            for sub in ("logs", "state", "robots", "truth"):
                (rd / sub).mkdir(exist_ok=True)
            shutil.copyfile(self.args.fleet, rd / "fleet.toml")
        except OSError as e:
            print(f"fleet up: cannot create the run directory {rd}: {e}", file=sys.stderr)
            return False
        return True

    def _endpoints(self) -> tuple[str, str]:
        """The simulator's and the hub's endpoints; run.json's first version."""
        args, cfg = self.args, self.cfg
        sim_ep, note = choose_listen(cfg, args.listen)
        if note:
            print(f"fleet up: {note}", file=sys.stderr)
        tls = cfg.security.mode == "mtls"
        hub_ep = f"{'tls' if tls else 'tcp'}/127.0.0.1:{free_port()}"
        self.extra = list(args.connect or [])
        if tls:                 # every link TLS (tcp/ endpoints are served as tls/)
            sim_ep, self.extra = tls_endpoint(sim_ep), [tls_endpoint(e) for e in self.extra]
        self.meta = {
            "kind": "sim", "started": _dt.datetime.now().isoformat(timespec="seconds"), "duration_s": self.duration,
            "robots": self.names, "initial_pose": cfg.slam.initial_pose, "command": ["fleet", "up", *self.argv], "seed": cfg.sim.seed, "status": "starting",
            "endpoint": sim_ep, "hub": hub_ep, "pid": os.getpid(), "lockstep": bool(args.lockstep) or cfg.sim.lockstep,
            "rtf": cfg.sim.real_time_factor if args.rtf is None else args.rtf,
            "camera_record_hz": self.camera_hz, "fleet": str(Path(args.fleet).resolve()),
        }
        self.write_run_json()
        return sim_ep, hub_ep

    def _add_children(self, sim_ep: str, hub_ep: str) -> None:
        args, rd = self.args, self.run_dir
        for spec in fleet_children(args.fleet, self.names, rd, sim_ep, hub_ep, self.extra, duration_s=self.duration,
                                   lockstep=bool(args.lockstep), rtf=args.rtf, agent_args=args.agent_arg):
            self.sup.add(spec)
        if getattr(args, "ros2", False):
            self.sup.add(_ros2_bridge(args, sim_ep, hub_ep, self.extra, rd))

    def _start_agents_then_sim(self, rec: RunRecorder) -> None:
        """Agents first (and the ROS 2 bridge: it sees the run from t = 0); the simulator once
        every agent is alive (or after --agent-timeout)."""
        if ROS2_CHILD in self.sup.children:
            self.sup.start(ROS2_CHILD)
        warm_seif_kernels(lambda m: print(f"fleet up: {m}", file=sys.stderr))
        for n in self.names:
            self.sup.start(f"agent-{n}")
        self.set_status("waiting for agents")
        deadline = time.monotonic() + self.args.agent_timeout
        while not self.sig.signum and time.monotonic() < deadline:
            self.sup.poll()
            if set(self.names) <= rec.snapshot()["alive"]:
                break
            self.sig.event.wait(0.1)
        else:
            if not self.sig.signum:
                missing = sorted(set(self.names) - rec.snapshot()["alive"])
                print(f"fleet up: no liveliness from {', '.join(missing)} after {self.args.agent_timeout:.0f} s; "
                      "starting the simulator anyway", file=sys.stderr)
        if not self.sig.signum:
            self.sup.start("sim")
            self.set_status("running")

    def _supervise(self, rec: RunRecorder, progress: Progress) -> None:
        """Until the simulator exits or a signal arrives; sets ``status`` and ``reason``."""
        while not self.sig.signum:
            sim_exit = next((ex for ex in self.sup.poll() if ex.name == "sim"), None)
            if sim_exit is not None:
                if sim_exit.returncode != 0:
                    self.reason = f"simulator exited with status {sim_exit.returncode}"
                    print(f"fleet up: {self.reason}; see {self.run_dir / 'logs' / 'sim.log'}", file=sys.stderr)
                    self.status = 1
                break
            progress.update(rec.snapshot(), self.sup)
            self.sig.event.wait(0.2)
        if self.sig.signum:
            self.reason = f"signal {signal.Signals(self.sig.signum).name}"
            self.status = 128 + self.sig.signum

    def _settle(self, rec: RunRecorder) -> None:
        """The simulator is done: wait for the agents' last merge rounds (fleet.settle)."""
        if self.args.settle <= 0:
            return
        self.set_status("settling")
        res = settle.wait(rec, self.names, self.args.settle, stop=lambda: bool(self.sig.signum))
        self.meta["settle"] = res
        if not res["settled"] and not self.sig.signum:
            print(f"fleet up: after {res['seconds']:.0f} s, still waiting for "
                  + "; ".join(f"{n}: {why}" for n, why in res["pending"].items())
                  + " (the run directory keeps the merged maps of that moment)", file=sys.stderr)

    def _stop_children(self) -> None:
        self.set_status("stopping")
        self.sup.stopping = True
        force = (lambda: self.sig.forced)
        self.sup.stop([f"agent-{n}" for n in self.names] + [c for c in (ROS2_CHILD,) if c in self.sup.children],
                      grace_s=self.args.grace, force=force)
        self.sup.stop(["sim"], grace_s=self.args.grace, force=force)

    def _close(self, session, rec: RunRecorder, viewer) -> None:
        """Whatever happened: no child left, the recording and run.json complete."""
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
        self.meta["status"] = self.reason
        self.meta["exit_status"] = self.status
        self.meta["ended"] = _dt.datetime.now().isoformat(timespec="seconds")
        self.meta["recorded"] = {"messages": rec.messages, "bytes": rec.bytes, "camera_skipped": rec.camera_skipped}
        self.write_run_json()
        self.sig.restore()

    def _report(self) -> None:
        from . import report

        rd = self.run_dir
        try:
            rep = report.build(rd)
            print(report.format_landmark_table(rep))
            print(f"run directory: {rd}  (figures in {rd / 'figures'}, report {rd / 'report.json'})")
        except (MrslamError, OSError, ValueError) as e:
            print(f"fleet up: could not build the report: {e}", file=sys.stderr)
            self.status = self.status or 1


ROS2_CHILD = "ros2"


def fleet_children(fleet: str, names, run_dir: Path, sim_ep: str, hub_ep: str, extra=(), *, duration_s: float,
                   lockstep: bool = False, rtf: float | None = None, agent_args=()) -> list[ChildSpec]:
    """The processes of a fleet as `fleet up` starts them: one ``agent-<name>`` per robot
    (restarted on exit, its identity its name, state in ``run_dir/state/<name>``), then ``sim``;
    logs in ``run_dir/logs``. Agents connect to the simulator and the hub (and ``extra``)."""
    rd = Path(run_dir)
    conn = [a for e in extra for a in ("--connect", e)]
    out = []
    for n in names:
        argv = fleet_argv("agent", fleet, "--robot", n, "--identity", n, "--connect", sim_ep, "--connect", hub_ep,
                          "--state-dir", str(rd / "state" / n), *conn, *agent_args)
        out.append(ChildSpec(f"agent-{n}", argv, rd / "logs" / f"agent-{n}.log", restart=True))
    sim_argv = fleet_argv("sim", fleet, "--identity", SIM, "--listen", sim_ep, "--connect", hub_ep, *conn,
                          "--duration", str(duration_s))
    if lockstep:
        sim_argv.append("--lockstep")
    if rtf is not None:
        sim_argv += ["--rtf", str(rtf)]
    out.append(ChildSpec("sim", sim_argv, rd / "logs" / "sim.log", restart=False))
    return out


def _ros2_preflight(cfg: FleetCfg, fleet_path: str) -> int:
    """Before `fleet up --ros2` starts anything: robot names the bridge can carry (2), its
    optional packages installed (1)."""
    try:
        from ros2_bridge.node import check_names

        bad = check_names(cfg, fleet_path)
        import rosbags, xxhash  # noqa: F401,E401 - the bridge's optional dependencies
    except ImportError as e:
        print(f"fleet up --ros2: needs the optional ROS 2 packages: pip install 'mrslam[ros2]' ({e})", file=sys.stderr)
        return 1
    if bad:
        print(str(ConfigError(bad)), file=sys.stderr)
        return 2
    if cfg.security.mode == "mtls":     # the bridge reads as the observer and drives as the operator
        from fleetlib.security import OPERATOR, check_secrets, with_lines

        problems = check_secrets(cfg, fleet_path, [OPERATOR])
        if problems:
            print(str(ConfigError(with_lines(fleet_path, problems))), file=sys.stderr)
            return 2
    return 0


def _ros2_bridge(args, sim_ep: str, hub_ep: str, extra: list[str], rd: Path) -> ChildSpec:
    """`fleet up --ros2`: the ROS 2 bridge as one more supervised child (restarted if it dies),
    joined to the fleet at the simulator's and the hub's endpoints (ros2_bridge/node.py)."""
    fleet_eps = [a for e in (sim_ep, hub_ep, *extra) for a in ("--fleet-connect", e)]
    return ChildSpec(ROS2_CHILD, fleet_argv("ros2", args.fleet, *fleet_eps, *args.ros2_arg),
                     rd / "logs" / "ros2.log", restart=True)


def start_viewer(session, port: int, names: list[str], start_poses: dict):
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
