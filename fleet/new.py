"""``fleet new``: write a fleet file.

``fleet new -n N`` writes a fleet file for N robots (the seed's MATLAB dialogue, section
4.1): names, a layout (grid, circle or line) and a spacing, in the seed's walled world, an
empty one, or a generated field for large fleets (``--world field --landmarks M``,
fleet.worldgen). A layout that would put a robot on a wall, an obstacle or a landmark is
moved (and turned) the least that clears it, and said so (``--exact`` refuses instead). It
refuses layouts whose robots would overlap or leave the world: the file is checked with the
same checks before it is written.
"""

from __future__ import annotations

import argparse
import math
import os
import re
import shlex
import sys
import tomllib

import msgspec

from fleetlib import config
from fleetlib.cliargs import parse_args
from fleetlib.constants import DEFAULT_ENDPOINT
from fleetlib.errors import ConfigError
from fleetlib.keys import is_valid_chunk

from . import worldgen

# The world of the default fleet.toml (the seed's section 3.6.1, Table 3.1), for `fleet new
# --world default`. tests/unit/test_default_world.py checks that it matches fleet.toml.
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
FIELD_CAMERA_HZ = 5.0       # generated fields (large fleets): the detector and filter run at 5 Hz
WORLDS = ("default", "empty", "field")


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


def _vec_toml(v) -> str:
    return "[" + ", ".join(_fmt(x) for x in v) + "]"


def world_toml(world: dict, comment: str) -> str:
    """A generated ``[world]`` table (walls, obstacles, landmarks as dicts) as TOML text."""
    lines = [comment]
    for w in world.get("walls", []):
        lines += ["[[world.walls]]", f"from = {_vec_toml(w['from'])}", f"to = {_vec_toml(w['to'])}", ""]
    for o in world.get("obstacles", []):
        lines += ["[[world.obstacles]]", f"center = {_vec_toml(o['center'])}", f"size = {_vec_toml(o['size'])}"]
        if "color" in o:
            lines.append(f"color = {_vec_toml(o['color'])}")
        lines.append("")
    for lm in world.get("landmarks", []):
        lines += ["[[world.landmarks]]", f"id = {int(lm['id'])}", f"color = {_vec_toml(lm['color'])}",
                  f"position = {_vec_toml(lm['position'])}", ""]
    return "\n".join(lines)


def render(names: list[str], poses: list[tuple[float, float, float]], *, world: str, behavior: str,
           seed: int, duration_s: float, half_extent_m: float, forward_m: float, command: str,
           world_text: str | None = None, marker_colors: list | None = None,
           camera_hz: float | None = None) -> str:
    """The text of a fleet file (comments included). ``world_text``: a generated world's
    TOML (``world_toml``); ``marker_colors``: explicit marker colours, one per robot."""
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
    if camera_hz is not None:
        lines += ["[sensors.camera]", f"rate_hz = {_fmt(camera_hz)}", ""]
    if world_text is not None:
        lines.append(world_text)
    elif world == "default":
        lines.append(SEED_WORLD_TOML)
    else:
        h = _fmt(half_extent_m)
        lines += ["# An empty world: no walls, obstacles or landmarks.",
                  "[world]", f"bounds = [[-{h}, -{h}], [{h}, {h}]]", ""]
    for i, (name, (x, y, th)) in enumerate(zip(names, poses)):
        lines += ["[[robots]]", f'name = "{name}"', f"pose = [{_fmt(x)}, {_fmt(y)}, {_fmt(th)}]",
                  f'behavior = "{behavior}"']
        if marker_colors is not None:
            lines.append(f"marker_color = {_vec_toml(marker_colors[i])}")
        if behavior == "waypoints":
            fx, fy = x + forward_m * math.cos(th), y + forward_m * math.sin(th)
            lines.append(f"waypoints = [[{_fmt(fx)}, {_fmt(fy)}], [{_fmt(x)}, {_fmt(y)}]]   # out and back")
        lines.append("")
    lines += ["[network]", f'listen = ["{DEFAULT_ENDPOINT}"]  # where the simulator listens; agents connect there', ""]
    return "\n".join(lines)


def _floats(text: str, n: int, what: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{what} must be {n} comma-separated numbers, got {text!r}") from None
    if len(vals) != n or not all(math.isfinite(v) for v in vals):
        raise argparse.ArgumentTypeError(f"{what} must be {n} comma-separated numbers, got {text!r}")
    return vals


_NUMBERS = re.compile(r"^-[0-9.]+(,-?[0-9.]*)*$|^-?[0-9.]+(,-[0-9.]*)+$")
_VALUE_OPTIONS = ("--center",)


def _join_negative_values(argv: list[str]) -> list[str]:
    """``--center -2,0`` as ``--center=-2,0``: argparse takes ``-2,0`` for an option otherwise."""
    out, i = [], 0
    while i < len(argv):
        a = argv[i]
        if a in _VALUE_OPTIONS and i + 1 < len(argv) and _NUMBERS.match(argv[i + 1]):
            out.append(f"{a}={argv[i + 1]}")
            i += 2
            continue
        out.append(a)
        i += 1
    return out


def _seed_world() -> config.WorldCfg:
    return msgspec.convert(tomllib.loads(SEED_WORLD_TOML)["world"], config.WorldCfg)


def new_main(argv: list[str]) -> int:
    """``fleet new -n N [--names a,b] [--layout grid|circle|line] [--spacing M] [--world
    default|empty|field [--landmarks M]] [-o FILE]``."""
    p = argparse.ArgumentParser(prog="fleet new", description="Write a fleet file for N robots. It is checked like "
                "`fleet check` before it is written; layouts that overlap or leave the world are refused, "
                "layouts that would put a robot on a wall, an obstacle or a landmark are moved clear "
                "(unless --exact).",
                epilog="Negative numbers: --center=-2,0 (or --center -2,0). "
                "Large fleets: fleet new -n 20 --world field --landmarks 40 --behavior wander.")
    p.add_argument("-n", "--count", type=int, help="number of robots (default: the number of --names)")
    p.add_argument("--names", help="comma-separated robot names (default: turtlebot1..turtlebotN)")
    p.add_argument("--layout", choices=LAYOUTS, default="grid", help="start positions (default: grid)")
    p.add_argument("--spacing", type=float, default=1.0, metavar="M",
                   help="distance between neighbouring robots in metres (default: 1.0)")
    p.add_argument("--center", type=lambda s: _floats(s, 2, "--center"), default=(0.0, 0.0), metavar="X,Y",
                   help="centre of the layout (default: 0,0); negative values: --center=-2,0")
    p.add_argument("--exact", action="store_true",
                   help="keep the layout exactly where --center puts it: refuse rather than move it clear")
    p.add_argument("--world", choices=WORLDS, default="default",
                   help="default: the seed's walled world with six landmarks; empty: nothing but bounds; "
                        "field: a walled square sized for the fleet with --landmarks landmarks")
    p.add_argument("--landmarks", type=int, default=None, metavar="M",
                   help=f"field: number of landmarks (default: 2 per robot, at least 6; at most "
                        f"{len(worldgen.landmark_palette())} distinct signatures)")
    p.add_argument("--obstacles", type=int, default=0, metavar="K", help="field: grey boxes (default: 0)")
    p.add_argument("--camera-hz", type=float, default=None, metavar="HZ",
                   help=f"camera frames per second (default: {FIELD_CAMERA_HZ:g} in a field, where large fleets "
                        f"run, halving every agent's perception cost; else the schema's "
                        f"{config.CameraCfg().rate_hz:g})")
    p.add_argument("--half-extent", type=float, default=None, metavar="M",
                   help="half the side of the empty world's square bounds (default: 5) or of the field's "
                        "walls (default: sized for the fleet)")
    p.add_argument("--behavior", choices=config.BEHAVIORS, default="spin",
                   help="every robot's behaviour (default: spin); waypoints: 0.5 m forward and back")
    p.add_argument("--forward", type=float, default=0.5, metavar="M", help="waypoints: how far forward (default: 0.5)")
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--duration", type=float, default=120.0, metavar="S", help="simulated seconds (default: 120)")
    p.add_argument("-o", "--output", default="fleet.toml", help="output file, '-' for stdout (default: ./fleet.toml)")
    p.add_argument("--force", action="store_true", help="overwrite an existing output file")
    ns = parse_args(p, _join_negative_values(list(argv)))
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
    if ns.half_extent is not None and not (math.isfinite(ns.half_extent) and ns.half_extent > 0):
        return fail(f"--half-extent must be a positive number of metres, got {ns.half_extent}")
    diameter = 2 * config.ROBOT_RADIUS_M
    if n > 1 and ns.spacing < diameter:
        return fail(f"--spacing {ns.spacing:g} m is less than a robot's diameter ({diameter:.3f} m): "
                    "the robots would overlap")
    if ns.camera_hz is not None and not (math.isfinite(ns.camera_hz) and ns.camera_hz > 0):
        return fail(f"--camera-hz must be a positive rate, got {ns.camera_hz}")
    if ns.world != "field" and (ns.landmarks is not None or ns.obstacles):
        return fail("--landmarks and --obstacles are for --world field")
    if ns.output != "-" and os.path.exists(ns.output) and not ns.force:
        return fail(f"{ns.output} exists; not overwriting it (use --force, or -o another file)")

    poses = layout_poses(n, ns.layout, ns.spacing, ns.center)

    def ahead(ps):       # the waypoints behaviour's forward points, moved with the layout
        if ns.behavior != "waypoints":
            return []
        return [(x + ns.forward * math.cos(th), y + ns.forward * math.sin(th)) for x, y, th in ps]

    world_text, markers = None, None
    if ns.world == "field":
        mk = worldgen.marker_palette()
        if n > len(mk):
            return fail(f"a field world has {len(mk)} distinct robot markers (colours the detector tells apart "
                        f"from each other and from the landmarks), asked for {n} robots")
        m = ns.landmarks if ns.landmarks is not None else min(max(6, 2 * n), len(worldgen.landmark_palette()))
        if m < 0 or ns.obstacles < 0:
            return fail("--landmarks and --obstacles must be >= 0")
        half = ns.half_extent or worldgen.field_half_extent(n, m, poses)
        try:
            world = worldgen.field_world(m, [p[:2] for p in poses] + ahead(poses), half, seed=ns.seed,
                                         n_obstacles=ns.obstacles)
        except ValueError as e:
            return fail(str(e))
        world_text = world_toml(world, f"# A field for {n} robots: {2 * half:g} m x {2 * half:g} m inside four "
                                       f"walls, {m} landmarks, {ns.obstacles} obstacles (fleet.worldgen).")
        markers = list(mk[:n])
    elif ns.world == "default" and not ns.exact:
        seed_world = _seed_world()
        bounds = config.world_bounds(config.FleetCfg(world=seed_world))
        if not worldgen.layout_is_clear(poses, seed_world, bounds, ahead(poses)):
            moved = worldgen.clear_layout(poses, seed_world, bounds, center=ns.center, extra_points=ahead(poses))
            if moved is not None:
                poses, (dx, dy), rot = moved
                print(f"fleet new: moved the {ns.layout} layout by ({dx:+.2f}, {dy:+.2f}) m and turned it by "
                      f"{math.degrees(rot):+.0f} deg to keep every robot clear of the walls, obstacles and "
                      "landmarks (--exact: refuse instead)", file=sys.stderr)

    command = "fleet new " + " ".join(shlex.quote(a) for a in argv)
    he = ns.half_extent if ns.half_extent is not None else config.DEFAULT_HALF_EXTENT_M
    text = render(names, poses, world=ns.world, behavior=ns.behavior, seed=ns.seed, duration_s=ns.duration,
                  half_extent_m=he, forward_m=ns.forward, command=command, world_text=world_text,
                  marker_colors=markers,
                  camera_hz=ns.camera_hz if ns.camera_hz is not None else (FIELD_CAMERA_HZ if ns.world == "field" else None))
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
