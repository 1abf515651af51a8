"""`fleet replay RECORDING [--speed X]`: a recording's sensor keys played back into fresh
agents, started as `fleet up` starts them; the result is a new run directory.

Two modes:
- ``detections`` (default): ``robot/*/odom`` and ``robot/*/detections`` (the original
  agents' perception) are played into agents whose fleet file has the camera disabled, so
  they filter the very measurements of the original run. Works with any recording (camera
  frames are recorded at a reduced rate by default).
- ``camera`` (``--camera``): ``robot/*/odom`` and ``robot/*/camera`` are played into
  camera agents, which detect again. Needs a recording with every frame
  (``fleet up --camera-record-all``).

``sim/clock`` paces the playback (``--speed``: 1 = the recorded simulated time in real time,
0 = as fast as the agents keep up); ``sim/truth/*`` and ``sim/world`` are played too, for
the new run directory's evaluation files (agents never read them).

Determinism: messages are played in the order of their stamps (the recorder received the
agents' detections after later odometry; an agent stepping on that odometry first would
see its next measurement in the past), and in lockstep with the agents: after each
measurement of a robot (detections, or a camera frame) and after each odometry message on
which an idle agent steps alone (>= 0.15 s since its last step), the playback waits until
that robot's agent has published the pose of that step (``robot/<name>/pose`` with the
stamp; ``frame_ack`` in camera mode), so no agent drops, reorders or races an input,
whatever the machine's load.
The same recording, seed and parameters then give the same maps, to within the agent's
own timing: its measurement gate uses marginals refreshed on a wall-clock timer, which
moves landmarks by ~0.1 mm between replays; the merged maps also depend on when peers
exchanged posteriors.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import logging
import math
import sys
import threading
import time
from pathlib import Path

import msgspec

from fleetlib import keys, msgs
from fleetlib.bus import NetConfig, open_session
from fleetlib.cliargs import parse_args
from fleetlib.config import FleetCfg, load
from fleetlib.constants import NOTICE_S
from fleetlib.errors import ConfigError, MrslamError
from robot_agent.core import IDLE_STEP_S

from . import settle
from .endpoints import free_port
from .progress import Progress
from .recorder import RunRecorder, fetch_posteriors, read_mcap
from .rundir import write_json_atomic
from .supervisor import ChildSpec, Signals, Supervisor, fleet_argv, warm_seif_kernels

log = logging.getLogger("fleet.replay")

STEP_TIMEOUT_S = 10.0
AGENT_WAIT_S = 60.0          # for the agents to be alive and subscribed before playing
ORDER = {"odom": 0, "truth": 1, "camera": 2, "detections": 2}


def _load_stream(path: Path, topics: list[str]) -> list[tuple[float, int, str, bytes]]:
    """The messages of ``topics`` sorted by their stamp (odometry before the measurement of
    the same instant), as the simulator produced them, not as the recorder received them."""
    out = []
    for topic, _schema, _t, data in read_mcap(path, topics):
        try:
            stamp = msgspec.msgpack.decode(data).get("stamp", 0.0)
        except (msgspec.DecodeError, AttributeError):
            continue
        if not isinstance(stamp, (int, float)) or not math.isfinite(stamp):
            continue
        out.append((float(stamp), ORDER.get(topic.rsplit("/", 1)[1], 3), topic, data))
    out.sort(key=lambda m: (m[0], m[1]))
    return out


class ReplayError(MrslamError):
    """A recording cannot be replayed."""


# ---------------------------------------------------------------------------------------------
# A TOML writer for the derived fleet file (the config is plain tables, arrays and scalars)
# ---------------------------------------------------------------------------------------------


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return msgspec.json.encode(v).decode()
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} as a TOML value")


def toml_dumps(d: dict, prefix: str = "") -> str:
    """Tables, arrays of tables (lists of dicts) and scalars; None values are left out."""
    lines, tables, arrays = [], [], []
    for k, v in d.items():
        if v is None:
            continue
        if isinstance(v, dict):
            tables.append((k, v))
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            arrays.append((k, v))
        else:
            lines.append(f"{k} = {_toml_value(v)}")
    out = "\n".join(lines) + ("\n" if lines else "")
    for k, v in tables:
        name = f"{prefix}{k}"
        body = toml_dumps(v, name + ".")
        out += f"\n[{name}]\n" + body
    for k, items in arrays:
        name = f"{prefix}{k}"
        for item in items:
            out += f"\n[[{name}]]\n" + toml_dumps(item, name + ".")
    return out


def derived_fleet(cfg: FleetCfg, camera: bool) -> str:
    d = msgspec.to_builtins(cfg)
    d["sensors"]["camera"]["enabled"] = bool(camera)
    # a replay runs on loopback in one launcher and plays the agents' own detections, which
    # the access control of a secure fleet lets only the agents publish: no TLS here
    d["security"]["mode"] = "none"
    return toml_dumps(d)


# ---------------------------------------------------------------------------------------------
# Playback
# ---------------------------------------------------------------------------------------------


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="fleet replay", description=__doc__.splitlines()[0])
    ap.add_argument("recording", help="recording.mcap, or the run directory holding it")
    ap.add_argument("--speed", type=float, default=1.0, metavar="X",
                    help="playback speed in simulated seconds per second (0 = as fast as the agents keep up)")
    ap.add_argument("--fleet", default=None, help="fleet file (default: the fleet.toml beside the recording)")
    ap.add_argument("--run-dir", default=None, metavar="DIR", help="new run directory (default runs/<ts>-replay-<fleet>)")
    ap.add_argument("--camera", action="store_true", help="play camera frames into camera agents (needs every frame)")
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument("--no-report", action="store_true")
    ap.add_argument("--grace", type=float, default=10.0, metavar="S")
    ap.add_argument("--agent-arg", action="append", default=[], metavar="ARG")
    return ap


class _Waiter:
    """Tracks the newest pose stamp / acked frame per robot (Zenoh callback threads)."""

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.pose: dict[str, float] = {}
        self.ack: dict[str, int] = {}

    def on_pose(self, sample) -> None:
        try:
            m = msgs.decode(sample.payload.to_bytes(), msgs.PoseEstimate)
        except MrslamError:
            return
        n = keys.robot_of(str(sample.key_expr))
        with self.cond:
            self.pose[n] = max(self.pose.get(n, -math.inf), m.stamp)
            self.cond.notify_all()

    def on_ack(self, sample) -> None:
        try:
            m = msgs.decode(sample.payload.to_bytes(), msgs.FrameAck)
        except MrslamError:
            return
        n = keys.robot_of(str(sample.key_expr))
        with self.cond:
            self.ack[n] = max(self.ack.get(n, -1), m.frame)
            self.cond.notify_all()

    def wait(self, pred, timeout_s: float, stop: threading.Event) -> bool:
        end = time.monotonic() + timeout_s
        with self.cond:
            while not pred():
                left = end - time.monotonic()
                if left <= 0 or stop.is_set():
                    return False
                self.cond.wait(min(left, 0.1))
        return True


def main(argv: list[str] | None = None) -> int:
    ap = _parser()
    args = parse_args(ap, argv)
    if isinstance(args, int):
        return args
    rec_path = Path(args.recording)
    if rec_path.is_dir():
        rec_path = rec_path / "recording.mcap"
    if not rec_path.is_file():
        print(f"fleet replay: no recording at {rec_path}", file=sys.stderr)
        return 2
    fleet_path = Path(args.fleet) if args.fleet else rec_path.parent / "fleet.toml"
    try:
        cfg = load(fleet_path)
    except ConfigError as e:
        print(str(e), file=sys.stderr)
        return 2
    except OSError as e:
        print(f"fleet replay: cannot read the fleet file {fleet_path}: {e} (use --fleet)", file=sys.stderr)
        return 2
    if args.speed < 0:
        print("fleet replay: --speed must be >= 0", file=sys.stderr)
        return 2
    names = [r.name for r in cfg.robots]
    rd = Path(args.run_dir) if args.run_dir else Path("runs") / (
        f"{_dt.datetime.now().strftime('%Y%m%d-%H%M%S')}-replay-{fleet_path.stem}")
    for sub in ("logs", "state", "robots", "truth"):
        (rd / sub).mkdir(parents=True, exist_ok=True)
    (rd / "fleet.toml").write_text(
        f"# derived by fleet replay from {fleet_path} (camera {'on' if args.camera else 'off'})\n"
        + derived_fleet(cfg, args.camera))
    sensor = "camera" if args.camera else "detections"
    topics = [keys.SIM_CLOCK, keys.SIM_WORLD] + [k for n in names for k in (
        keys.odom(n), keys.truth(n), keys.camera(n) if args.camera else keys.detections(n))]
    meta = {"kind": "replay", "started": _dt.datetime.now().isoformat(timespec="seconds"), "robots": names,
            "initial_pose": cfg.slam.initial_pose, "seed": cfg.sim.seed, "recording": str(rec_path.resolve()),
            "mode": sensor, "speed": args.speed, "command": ["fleet", "replay", *(argv or sys.argv[2:])],
            "status": "starting"}
    sup = Supervisor()

    def write_meta() -> None:
        meta["processes"] = sup.table()
        meta["restarts"] = {n: sup.children[f"agent-{n}"].restarts for n in names if f"agent-{n}" in sup.children}
        write_json_atomic(rd / "run.json", meta)

    sup.on_change = write_meta
    write_meta()
    hub_ep = f"tcp/127.0.0.1:{free_port()}"
    session = open_session(NetConfig(listen=(hub_ep,), connect=()))
    rec = RunRecorder(rd, robots=names, start_poses={r.name: list(r.pose) for r in cfg.robots}, camera_hz=None)
    rec.attach(session)
    waiter = _Waiter()
    subs = [session.declare_subscriber(keys.ALL_ROBOTS_POSE, waiter.on_pose),
            session.declare_subscriber(keys.ALL_ROBOTS_FRAME_ACK, waiter.on_ack)]
    import zenoh

    pubs: dict[str, object] = {}

    def put(key: str, data: bytes) -> None:
        p = pubs.get(key)
        if p is None:
            p = pubs[key] = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
        p.put(data)

    sig = Signals()
    sig.install()
    stop = sig.event
    progress = Progress(names, 0.0, enabled=not args.no_progress)
    status, reason, played, stalls = 0, "finished", 0, 0
    try:
        warm_seif_kernels(lambda m: print(f"fleet replay: {m}", file=sys.stderr))
        for n in names:
            sup.add(ChildSpec(f"agent-{n}", fleet_argv("agent", str(rd / "fleet.toml"), "--robot", n, "--connect", hub_ep,
                                                 "--state-dir", str(rd / "state" / n), *args.agent_arg),
                              rd / "logs" / f"agent-{n}.log", restart=True))
            sup.start(f"agent-{n}")
        # the agents alive, and their sensor subscriptions known at the hub (else the first
        # messages would reach nobody)
        sensor_keys = [k for n in names for k in (keys.odom(n), keys.camera(n) if args.camera else keys.detections(n))]
        for k in sensor_keys:
            pubs[k] = session.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK)

        def missing() -> list[str]:
            alive = rec.snapshot()["alive"]
            return ([f"{n}'s liveliness" for n in names if n not in alive]
                    + [f"a subscriber of {k}" for k in sensor_keys if not pubs[k].matching_status.matching])

        t0, told = time.monotonic(), False
        while not stop.is_set() and missing() and time.monotonic() - t0 < AGENT_WAIT_S:
            sup.poll()
            if not told and time.monotonic() - t0 >= NOTICE_S:
                told = True
                log.warning("replay: waiting for the agents (%s)", ", ".join(missing()))
            stop.wait(0.05)
        if missing() and not stop.is_set():
            log.warning("replay: still missing after %.0f s: %s; playing anyway", AGENT_WAIT_S, ", ".join(missing()))
        meta["status"] = "running"
        write_meta()
        stream = _load_stream(rec_path, topics)
        wall0 = None
        sim0 = stream[0][0] if stream else 0.0
        last_step: dict[str, float] = {n: -math.inf for n in names}
        for stamp, _order, topic, data in stream:
            if stop.is_set():
                break
            if args.speed > 0:
                now = time.monotonic()
                wall0 = now if wall0 is None else wall0
                ahead = wall0 + (stamp - sim0) / args.speed - now
                if ahead > 0:
                    stop.wait(ahead)
            put(topic, data)
            played += 1
            n = keys.robot_of(topic)
            if n in last_step and not keys.is_sim(topic):
                kind = topic.rsplit("/", 1)[1]
                ok = True
                if kind == "odom" and not args.camera and stamp - last_step[n] >= IDLE_STEP_S - 1e-9:
                    # the agent, idle, steps on odometry alone: wait for that step's pose
                    ok = waiter.wait(lambda: waiter.pose.get(n, -math.inf) >= stamp - 1e-9, STEP_TIMEOUT_S, stop)
                    last_step[n] = stamp
                elif kind == "detections":
                    ok = waiter.wait(lambda: waiter.pose.get(n, -math.inf) >= stamp - 1e-9, STEP_TIMEOUT_S, stop)
                    last_step[n] = stamp
                elif kind == "camera":
                    try:
                        frame = msgs.decode(data, msgs.Camera).frame
                    except MrslamError:
                        continue
                    ok = waiter.wait(lambda: waiter.ack.get(n, -1) >= frame, STEP_TIMEOUT_S, stop)
                if not ok and not stop.is_set():
                    stalls += 1
                    log.warning("replay: %s did not step on its %s of t=%.2f within %.0f s", n, kind, stamp,
                                STEP_TIMEOUT_S)
            if played % 200 == 0:
                sup.poll()
                progress.update(rec.snapshot(), sup)
        if not stop.is_set():
            # the agents' last maps and merge rounds on the final posteriors, then their posteriors
            res = settle.wait(rec, names, settle.DEFAULT_TIMEOUT_S, stop=stop.is_set)
            if not res["settled"] and not stop.is_set():
                log.warning("replay: after %.0f s, still waiting for %s", res["seconds"],
                            "; ".join(f"{n}: {why}" for n, why in res["pending"].items()))
            fetch_posteriors(session, names, rd)
        if sig.signum:
            status, reason = 128 + sig.signum, "interrupted"
        sup.stopping = True
        sup.stop([f"agent-{n}" for n in names], grace_s=args.grace, force=lambda: sig.forced)
    finally:
        progress.close()
        sup.kill_all()
        sup.close_logs()
        for s in subs:
            s.undeclare()
        rec.flush_queue()
        rec.close()
        session.close()
        meta.update(status=reason, exit_status=status, played=played, stalls=stalls,
                    ended=_dt.datetime.now().isoformat(timespec="seconds"))
        write_meta()
        sig.restore()
    if not args.no_report and not sig.forced:
        from . import report

        try:
            rep = report.build(rd)
            print(report.format_landmark_table(rep))
        except (MrslamError, OSError, ValueError) as e:
            print(f"fleet replay: could not build the report: {e}", file=sys.stderr)
            status = status or 1
    print(f"replayed {played} messages from {rec_path} into {rd}")
    return status
