"""``fleet check`` and ``fleet new``: the fleet file's command-line shell.

``fleet check [FLEET]`` loads a fleet file (``fleetlib.config.load``) and prints every
problem as ``FILE:LINE: path.to.field: message`` (exit 2), or a one-line summary (exit 0).
``fleet new -n N`` writes a fleet file for N robots (the seed's MATLAB dialogue, section
4.1): names, a layout (grid, circle or line) and a spacing, in the seed's walled world or
an empty one. It refuses layouts whose robots would overlap or leave the world: the file is
checked with the same checks before it is written.
"""

from __future__ import annotations

import argparse
import math
import os
import shlex
import sys

from . import config
from .errors import ConfigError
from .keys import is_valid_chunk

# The world of the default fleet.toml (the seed's section 3.6.1, Table 3.1), for `fleet new
# --world default`. tests/test_default_world.py checks that it matches fleet.toml.
SEED_WORLD_TOML = """\
# The seed's world (section 3.6.1, Table 3.1): four grey walls, two boxes, six landmarks.
[[world.walls]]
from = [-4.2, -3.5]
to = [4.2, -3.5]

[[world.walls]]
from = [4.2, -3.5]
to = [4.2, 3.8]

[[world.walls]]
from = [4.2, 3.8]
to = [-4.2, 3.8]

[[world.walls]]
from = [-4.2, 3.8]
to = [-4.2, -3.5]

[[world.obstacles]]
center = [0.55, 1.35]
size = [0.6, 0.6]

[[world.obstacles]]
center = [-0.8, -2.3]
size = [0.5, 0.5]

[[world.landmarks]]
id = 1
color = [1.0, 0.0, 0.0]
position = [3.5, 0.2]

[[world.landmarks]]
id = 2
color = [0.0, 1.0, 0.0]
position = [1.8, 3.0]

[[world.landmarks]]
id = 3
color = [0.0, 0.0, 1.0]
position = [-1.4, 3.0]

[[world.landmarks]]
id = 4
color = [1.0, 1.0, 0.0]
position = [-3.1, 0.2]

[[world.landmarks]]
id = 5
color = [0.0, 1.0, 1.0]
position = [-1.4, -2.6]

[[world.landmarks]]
id = 6
color = [1.0, 0.0, 1.0]
position = [1.8, -2.6]
"""

LAYOUTS = ("grid", "circle", "line")
WORLDS = ("default", "empty")


class _Parser(argparse.ArgumentParser):
    """argparse that returns status 2 instead of exiting (the caller prints and returns)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.print_usage(sys.stderr)
        raise ConfigError([("<command line>", 0, self.prog, message)])


def _parse(parser: argparse.ArgumentParser, argv: list[str]) -> argparse.Namespace | int:
    try:
        return parser.parse_args(argv)
    except SystemExit as e:   # --help
        return int(e.code or 0)
    except ConfigError as e:
        print(f"{parser.prog}: error: {e.problems[0][3]}", file=sys.stderr)
        return 2


# ---------------------------------------------------------------------------
# fleet check
# ---------------------------------------------------------------------------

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
    p = _Parser(prog="fleet check", description="Validate a fleet file; print every problem as "
                "FILE:LINE: path.to.field: message.")
    p.add_argument("fleet", nargs="?", default="fleet.toml", help="the fleet file (default: ./fleet.toml)")
    p.add_argument("-q", "--quiet", action="store_true", help="print nothing when the file is valid")
    p.add_argument("--identity", action="append", default=None, metavar="NAME",
                   help="with [security] mode = \"mtls\": check only these identities' secrets (a host holding "
                        "one identity); default: every identity")
    ns = _parse(p, argv)
    if isinstance(ns, int):
        return ns
    if not os.path.exists(ns.fleet):
        hint = " (FLEET defaults to ./fleet.toml; `fleet new -n N` writes one)" if ns.fleet == "fleet.toml" else ""
        print(f"fleet check: no such fleet file: {ns.fleet}{hint}", file=sys.stderr)
        return 2
    try:
        cfg = config.load(ns.fleet)
        if cfg.security.mode == "mtls":   # the secrets exist, parse, match and are private
            from . import security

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


# ---------------------------------------------------------------------------
# fleet new
# ---------------------------------------------------------------------------

def layout_poses(n: int, layout: str, spacing_m: float, center: tuple[float, float] = (0.0, 0.0)
                 ) -> list[tuple[float, float, float]]:
    """Start poses (x, y, heading) for ``n`` robots, neighbours ``spacing_m`` apart.

    grid: rows of ceil(sqrt(n)) robots facing +x; circle: on a circle whose neighbouring
    robots are ``spacing_m`` apart (a chord), facing outwards; line: along x, facing +y.
    All centred on ``center``.
    """
    cx, cy = center
    if layout == "grid":
        cols = max(1, math.ceil(math.sqrt(n)))
        rows = math.ceil(n / cols)
        out = []
        for k in range(n):
            r, c = divmod(k, cols)
            out.append((cx + (c - (cols - 1) / 2) * spacing_m, cy + ((rows - 1) / 2 - r) * spacing_m, 0.0))
        return out
    if layout == "circle":
        if n == 1:
            return [(cx, cy, 0.0)]
        radius = spacing_m / (2 * math.sin(math.pi / n))
        out = []
        for k in range(n):
            a = 2 * math.pi * k / n
            out.append((cx + radius * math.cos(a), cy + radius * math.sin(a), math.atan2(math.sin(a), math.cos(a))))
        return out
    if layout == "line":
        return [(cx + (k - (n - 1) / 2) * spacing_m, cy, math.pi / 2) for k in range(n)]
    raise ValueError(f"unknown layout {layout!r}")


def _fmt(v: float) -> str:
    r = round(float(v), 4)
    return repr(0.0 if r == 0 else r)


def render(names: list[str], poses: list[tuple[float, float, float]], *, world: str, behavior: str,
           seed: int, duration_s: float, half_extent_m: float, forward_m: float, command: str) -> str:
    """The text of a fleet file (comments included)."""
    lines = [
        f"# Written by `{command}`.",
        "# Check it with `fleet check`; run it with `fleet up`.",
        "",
        "[sim]",
        f"seed = {seed}",
        f"duration_s = {_fmt(duration_s)}",
        "",
        "[slam]",
        'initial_pose = "unknown"        # each robot maps in its own start frame',
        "",
    ]
    if world == "default":
        lines.append(SEED_WORLD_TOML)
    else:
        h = _fmt(half_extent_m)
        lines += ["# An empty world: no walls, obstacles or landmarks.",
                  "[world]", f"bounds = [[-{h}, -{h}], [{h}, {h}]]", ""]
    for name, (x, y, th) in zip(names, poses):
        lines += ["[[robots]]", f'name = "{name}"', f"pose = [{_fmt(x)}, {_fmt(y)}, {_fmt(th)}]",
                  f'behavior = "{behavior}"']
        if behavior == "waypoints":
            fx, fy = x + forward_m * math.cos(th), y + forward_m * math.sin(th)
            lines.append(f"waypoints = [[{_fmt(fx)}, {_fmt(fy)}], [{_fmt(x)}, {_fmt(y)}]]   # out and back")
        lines.append("")
    lines += ["[network]", 'listen = ["tcp/127.0.0.1:7447"]  # where the simulator listens; agents connect there', ""]
    return "\n".join(lines)


def _floats(text: str, n: int, what: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{what} must be {n} comma-separated numbers, got {text!r}") from None
    if len(vals) != n or not all(math.isfinite(v) for v in vals):
        raise argparse.ArgumentTypeError(f"{what} must be {n} comma-separated numbers, got {text!r}")
    return vals


def new_main(argv: list[str]) -> int:
    """``fleet new -n N [--names a,b] [--layout grid|circle|line] [--spacing M] [-o FILE]``."""
    p = _Parser(prog="fleet new", description="Write a fleet file for N robots. It is checked like "
                "`fleet check` before it is written; layouts that overlap or leave the world are refused.")
    p.add_argument("-n", "--count", type=int, help="number of robots (default: the number of --names)")
    p.add_argument("--names", help="comma-separated robot names (default: turtlebot1..turtlebotN)")
    p.add_argument("--layout", choices=LAYOUTS, default="grid", help="start positions (default: grid)")
    p.add_argument("--spacing", type=float, default=1.0, metavar="M",
                   help="distance between neighbouring robots in metres (default: 1.0)")
    p.add_argument("--center", type=lambda s: _floats(s, 2, "--center"), default=(0.0, 0.0), metavar="X,Y",
                   help="centre of the layout (default: 0,0)")
    p.add_argument("--world", choices=WORLDS, default="default",
                   help="default: the seed's walled world with six landmarks; empty: nothing but bounds")
    p.add_argument("--half-extent", type=float, default=5.0, metavar="M",
                   help="half the side of the empty world's square bounds (default: 5)")
    p.add_argument("--behavior", choices=config.BEHAVIORS, default="spin",
                   help="every robot's behaviour (default: spin); waypoints: 0.5 m forward and back")
    p.add_argument("--forward", type=float, default=0.5, metavar="M", help="waypoints: how far forward (default: 0.5)")
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--duration", type=float, default=120.0, metavar="S", help="simulated seconds (default: 120)")
    p.add_argument("-o", "--output", default="fleet.toml", help="output file, '-' for stdout (default: ./fleet.toml)")
    p.add_argument("--force", action="store_true", help="overwrite an existing output file")
    ns = _parse(p, argv)
    if isinstance(ns, int):
        return ns

    def fail(msg: str) -> int:
        print(f"fleet new: {msg}", file=sys.stderr)
        return 2

    names = [s.strip() for s in ns.names.split(",")] if ns.names else None
    n = ns.count if ns.count is not None else (len(names) if names else None)
    if n is None:
        return fail("say how many robots: -n N (or --names a,b,...)")
    if n < 1:
        return fail(f"-n must be at least 1, got {n}")
    if names is None:
        names = [f"turtlebot{k + 1}" for k in range(n)]
    elif len(names) != n:
        return fail(f"-n {n} but --names lists {len(names)} names")
    bad = [nm for nm in names if not is_valid_chunk(nm)]
    if bad:
        return fail(f"robot names must be single key chunks (letters, digits, '_' or '-'): {', '.join(map(repr, bad))}")
    dup = sorted({nm for nm in names if names.count(nm) > 1})
    if dup:
        return fail(f"duplicate robot names: {', '.join(map(repr, dup))}")
    if not (math.isfinite(ns.spacing) and ns.spacing > 0):
        return fail(f"--spacing must be a positive number of metres, got {ns.spacing}")
    diameter = 2 * config.ROBOT_RADIUS_M
    if n > 1 and ns.spacing < diameter:
        return fail(f"--spacing {ns.spacing:g} m is less than a robot's diameter ({diameter:.3f} m): "
                    "the robots would overlap")
    if ns.output != "-" and os.path.exists(ns.output) and not ns.force:
        return fail(f"{ns.output} exists; not overwriting it (use --force, or -o another file)")

    poses = layout_poses(n, ns.layout, ns.spacing, ns.center)
    command = "fleet new " + " ".join(shlex.quote(a) for a in argv)
    text = render(names, poses, world=ns.world, behavior=ns.behavior, seed=ns.seed, duration_s=ns.duration,
                  half_extent_m=ns.half_extent, forward_m=ns.forward, command=command)
    try:
        config.loads(text, filename=ns.output if ns.output != "-" else "<stdout>")
    except ConfigError as e:
        print(f"fleet new: refusing to write {ns.output if ns.output != '-' else 'the fleet file'}: it would not "
              f"pass `fleet check` ({ns.layout} layout of {n} robots {ns.spacing:g} m apart, {ns.world} world):",
              file=sys.stderr)
        for _, _, path, msg in e.problems:
            print(f"  {path}: {msg}", file=sys.stderr)
        return 2
    if ns.output == "-":
        sys.stdout.write(text)
    else:
        with open(ns.output, "w", encoding="utf-8") as f:
            f.write(text)
        print(f"fleet new: wrote {ns.output} ({n} robots, {ns.layout} layout, {ns.spacing:g} m spacing, "
              f"{ns.world} world)", file=sys.stderr)
    return 0
