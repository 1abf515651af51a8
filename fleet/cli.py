"""The ``fleet`` command: one console script, one subcommand per capability.

Each subcommand lives in its own module with ``main(argv) -> int``; this file only
dispatches. Exit status: 0 success, 2 bad input, 1 other failure, 130/143 on
SIGINT/SIGTERM (docs/interfaces.md, "Exit status").
"""

from __future__ import annotations

import importlib
import logging
import os
import sys

from fleetlib.errors import BusError, ConfigError

# name -> (module, summary). Modules are imported lazily so `fleet check` stays fast.
COMMANDS: dict[str, tuple[str, str]] = {
    "check": ("fleet.check:check_main", "validate a fleet file (exit 2 with every error)"),
    "new": ("fleet.new:new_main", "write a fleet file for N robots"),
    "up": ("fleet.launcher:up_main", "start the simulator and one agent per robot; write the run directory"),
    "sim": ("sim_server.node:main", "run the pybullet simulator server for a fleet file"),
    "agent": ("robot_agent.node:main", "run one robot's agent: perception, SEIF, merging"),
    "keys": ("fleet.inspect:keys_main", "list live key expressions with rate and size"),
    "echo": ("fleet.inspect:echo_main", "print decoded messages of a key expression"),
    "drive": ("fleet.inspect:drive_main", "drive one robot: fleet drive NAME V W"),
    "report": ("fleet.report:main", "rebuild the figures and tables of a run directory"),
    "replay": ("fleet.replay:main", "play a recording's sensor keys back into fresh agents"),
    "dataset": ("fleet.dataset:main", "replay a real dataset (mrclam) through the agents"),
    "eval": ("fleet.evaluate:main", "errors against ground truth for a run directory"),
    "bench": ("fleet.bench:main", "benchmarks (seif, consistency, sim, ros2); one JSON object on stdout"),
    "demo": ("fleet.demo:main", "SEIF demo on a simulated landmark world, with figures"),
    "secure": ("fleet.secure_cli:main", "identities: CA and per-identity keys (init), Zenoh configs (zenoh-config)"),
    "router": ("fleet.router_cli:main", "a Zenoh router for client-mode fleets (multicast off)"),
    "ros2": ("ros2_bridge.node:main", "bridge a running fleet to ROS 2 over Zenoh (rmw_zenoh or zenoh-bridge-ros2dds)"),
    "export": ("fleet.export:main", "export a run: fleet export ros2bag RUN_DIR -o OUT (a rosbag2 directory)"),
}


def _usage() -> str:
    lines = ["usage: fleet COMMAND [ARGS...]", "", "commands:"]
    for name, (_, summary) in COMMANDS.items():
        lines.append(f"  {name:<8} {summary}")
    lines.append("")
    lines.append("`fleet COMMAND --help` for a command's options.")
    return "\n".join(lines)


def _resolve(target: str):
    mod_name, func_name = target.split(":")
    return getattr(importlib.import_module(mod_name), func_name)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    # MRSLAM_LOG=DEBUG (or WARNING, ...): every process's log level, e.g. an agent's merge rounds
    level = os.environ.get("MRSLAM_LOG", "INFO").upper()
    if not isinstance(logging.getLevelName(level), int):
        print(f"fleet: MRSLAM_LOG={level!r} is not a log level (DEBUG, INFO, WARNING, ERROR)", file=sys.stderr)
        return 2
    logging.basicConfig(level=level, format="%(asctime)s %(name)s %(levelname)s %(message)s", stream=sys.stderr)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0 if argv else 2
    cmd, rest = argv[0], argv[1:]
    if cmd not in COMMANDS:
        import difflib

        near = difflib.get_close_matches(cmd, list(COMMANDS), n=1)
        hint = f" (did you mean {near[0]!r}?)" if near else ""
        print(f"fleet: unknown command {cmd!r}{hint}\n\n{_usage()}", file=sys.stderr)
        return 2
    try:
        func = _resolve(COMMANDS[cmd][0])
    except ModuleNotFoundError as e:
        print(f"fleet {cmd}: not available in this installation ({e})", file=sys.stderr)
        return 1
    try:
        rc = func(rest)
    except ConfigError as e:
        print(str(e), file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BusError as e:                # a Zenoh session could not open, nothing answered: one line
        print(f"fleet {cmd}: {e}", file=sys.stderr)
        return 1
    except Exception as e:
        zenoh = sys.modules.get("zenoh")
        if zenoh is None or not isinstance(e, zenoh.ZError):
            raise
        print(f"fleet {cmd}: Zenoh error: {' '.join(str(e).split())}", file=sys.stderr)
        return 1
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
