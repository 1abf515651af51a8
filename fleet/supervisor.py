"""Supervised child processes: start, watch, restart with backoff, stop in order.

- every child is ``sys.executable -m fleet ...`` (``fleet_argv``) started without a shell, in its
  own session (so a terminal Ctrl-C reaches only the parent, which then stops the children in
  order), stdout and stderr to its log file;
- a child with ``restart`` that exits (non-zero status or a signal) is restarted after an
  exponential backoff (0.5 s doubling to 10 s, reset after it ran 10 s stably);
- ``Signals``: the first SIGINT/SIGTERM asks to stop, a second forces.
"""

from __future__ import annotations

import datetime as _dt
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

log = logging.getLogger("fleet.supervisor")

BACKOFF_INITIAL_S = 0.5
BACKOFF_MAX_S = 10.0
STABLE_S = 10.0
GRACE_S = 10.0


_KERNELS_WARM = False
KERNELS_TIMEOUT_S = 300.0


def warm_seif_kernels(say: Callable[[str], None] | None = None) -> bool:
    """Compile (or load from numba's on-disk cache) the SEIF's kernels once, in a child
    (``python -m robot_agent.seif_kernels``), before a launcher starts its agents: the first
    run on a machine compiles for about 20 s, and agents started together would otherwise each
    compile the same code at once. At most once per launcher process; True if it ran cleanly.
    Nothing is lost if it fails: every agent compiles or falls back to the numpy code itself."""
    global _KERNELS_WARM
    if _KERNELS_WARM or os.environ.get("MRSLAM_NUMBA", "1") == "0":
        return True
    if say is not None and not _kernels_cached():
        say("compiling the SEIF kernels once for this machine (about 20 s)")
    t0 = time.monotonic()
    try:
        r = subprocess.run([sys.executable, "-m", "robot_agent.seif_kernels"], capture_output=True, text=True,
                           timeout=KERNELS_TIMEOUT_S)
    except (OSError, subprocess.TimeoutExpired) as e:
        log.warning("the SEIF kernels could not be prepared: %s", e)
        return False
    _KERNELS_WARM = r.returncode == 0
    if not _KERNELS_WARM:
        log.warning("the SEIF kernels could not be prepared: %s", r.stderr.strip()[-500:])
    elif say is not None and time.monotonic() - t0 > 5.0:
        say(f"SEIF kernels ready ({time.monotonic() - t0:.0f} s)")
    return _KERNELS_WARM


def _kernels_cached() -> bool:
    """Whether numba's cache next to robot_agent/seif_kernels.py holds compiled kernels (a
    guess for the progress line only: numba decides, and may still recompile)."""
    import importlib.util

    spec = importlib.util.find_spec("robot_agent")
    for d in (spec.submodule_search_locations or []) if spec is not None else []:
        if any((Path(d) / "__pycache__").glob("seif_kernels.*.nbi")):
            return True
    return False


def fleet_argv(*args: str) -> list[str]:
    """The command line of a ``fleet`` child: this interpreter, ``-m fleet``, ``args``."""
    return [sys.executable, "-m", "fleet", *args]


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


class Signals:
    """First SIGINT/SIGTERM asks to stop; a second forces."""

    def __init__(self, prog: str = "fleet up") -> None:
        self.prog = prog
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
            print(f"\n{self.prog}: stopping (Ctrl-C again to force)", file=sys.stderr, flush=True)
        self.event.set()

    @property
    def forced(self) -> bool:
        return self.count >= 2

    def restore(self) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)
