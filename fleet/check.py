"""``fleet check [FLEET]``: validate a fleet file.

It loads the file (``fleetlib.config.load``) and prints every problem as
``FILE:LINE: path.to.field: message`` (exit 2), or a one-line summary (exit 0).
"""

from __future__ import annotations

import argparse
import os
import sys

from fleetlib import config
from fleetlib.cliargs import parse_args
from fleetlib.errors import ConfigError

def summary(cfg: config.FleetCfg) -> str:
    """One line about a valid fleet: robots, world, duration."""
    (x0, y0), (x1, y1) = config.world_bounds(cfg)
    names = ", ".join(r.name for r in cfg.robots)
    return (f"{len(cfg.robots)} robot{'s' if len(cfg.robots) != 1 else ''} ({names}); "
            f"{len(cfg.world.landmarks)} landmarks, {len(cfg.world.walls)} walls, "
            f"{len(cfg.world.obstacles)} obstacles in [{x0:g}, {x1:g}] x [{y0:g}, {y1:g}] m; "
            f"{cfg.sim.duration_s:g} s simulated, initial_pose {cfg.slam.initial_pose}"
            + ("; mutual TLS" if cfg.security.mode == "mtls" else ""))


def check_main(argv: list[str]) -> int:
    """``fleet check [FLEET]``: exit 0 with a summary, or 2 with every problem on stderr."""
    p = argparse.ArgumentParser(prog="fleet check", description="Validate a fleet file; print every problem as "
                "FILE:LINE: path.to.field: message.")
    p.add_argument("fleet", nargs="?", default="fleet.toml", help="the fleet file (default: ./fleet.toml)")
    p.add_argument("-q", "--quiet", action="store_true", help="print nothing when the file is valid")
    p.add_argument("--identity", action="append", default=None, metavar="NAME",
                   help="with [security] mode = \"mtls\": check only these identities' secrets (a host holding "
                        "one identity); default: every identity")
    ns = parse_args(p, argv)
    if isinstance(ns, int):
        return ns
    if not os.path.exists(ns.fleet):
        hint = " (FLEET defaults to ./fleet.toml; `fleet new -n N` writes one)" if ns.fleet == "fleet.toml" else ""
        print(f"fleet check: no such fleet file: {ns.fleet}{hint}", file=sys.stderr)
        return 2
    try:
        cfg = config.load(ns.fleet)
        if cfg.security.mode == "mtls":   # the secrets exist, parse, match and are private
            from fleetlib import security

            found = security.check_secrets(cfg, ns.fleet, ns.identity)
            unknown = sorted(set(ns.identity or ()) - set(security.identities(cfg)))
            found += [("security", f"--identity {u}: no such identity in the fleet") for u in unknown]
            if found:
                raise ConfigError(security.with_lines(ns.fleet, found))
    except ConfigError as e:
        for f, line, path, msg in e.problems:
            print(f"{f}:{line}: {path}: {msg}", file=sys.stderr)
        n = len(e.problems)
        print(f"fleet check: {n} problem{'s' if n != 1 else ''} in {ns.fleet}", file=sys.stderr)
        return 2
    if not ns.quiet:
        print(f"{ns.fleet}: OK: {summary(cfg)}")
    return 0
