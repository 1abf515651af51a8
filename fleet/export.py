"""`fleet export ros2bag RUN_DIR -o OUT`: a run directory's recording as a rosbag2 directory.

The run's ``recording.mcap`` (msgpack payloads, read with ``fleet.recorder.read_mcap``) goes
through the ROS 2 bridge's conversions into a bag (``ros2_bridge.bag.write_bag``; MCAP
storage, CDR, docs/ros2.md) with the live bridge's topics plus ``/<name>/cmd_vel`` (the
commands the agents sent).

Bag timestamps are the recording's reception times (wall clock, as ``ros2 bag record``
would have stamped them); header stamps are simulated time and ``/clock`` carries it, so
play the bag *without* ``--clock`` and run viewers with ``use_sim_time``. map ->
<name>/odom comes from the run directory's fleet.toml (each robot's start pose), else from
``robots/<name>/start_pose.json``.
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import sys
from pathlib import Path

from fleetlib.cliargs import parse_args
from fleetlib.errors import ConfigError

log = logging.getLogger("fleet.export")


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="fleet export", description="Export a run directory. Formats: ros2bag "
                                 "(a rosbag2 directory: MCAP storage, CDR messages, for ros2 bag play).")
    ap.add_argument("format", choices=("ros2bag",), help="what to export to")
    ap.add_argument("run_dir", metavar="RUN_DIR", help="a run directory with recording.mcap")
    ap.add_argument("-o", "--output", required=True, metavar="OUT", help="the bag directory to create")
    ap.add_argument("--force", action="store_true", help="replace OUT if it is a bag directory already")
    ap.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    return ap


def start_poses(run_dir: Path) -> tuple[dict[str, list[float]], float]:
    """Robot -> start pose (world frame), and the camera mount height, of a run directory."""
    from fleetlib.config import load

    poses: dict[str, list[float]] = {}
    mount = 0.30
    f = run_dir / "fleet.toml"
    if f.is_file():
        try:
            cfg = load(f)
            poses = {r.name: [float(v) for v in r.pose] for r in cfg.robots}
            mount = cfg.sensors.camera.mount_height_m
        except ConfigError as e:
            log.warning("%s: not usable (%s); start poses from robots/*/start_pose.json", f, str(e).splitlines()[0])
    for p in sorted((run_dir / "robots").glob("*/start_pose.json")):
        name = p.parent.name
        if name not in poses:
            try:
                poses[name] = [float(v) for v in json.loads(p.read_text())["pose"]][:3]
            except (OSError, ValueError, KeyError, TypeError) as e:
                log.warning("%s: not usable (%s)", p, e)
    return poses, mount


def export(run_dir: str | Path, out: str | Path) -> dict:
    """``fleet export ros2bag``: the run directory's recording.mcap as the bag ``out``."""
    from ros2_bridge.bag import write_bag
    from ros2_bridge.convert import Translator

    from .recorder import read_mcap

    run_dir = Path(run_dir)
    poses, mount = start_poses(run_dir)
    records = ((key, log_time, data) for key, _schema, log_time, data in read_mcap(run_dir / "recording.mcap"))
    return write_bag(records, out, Translator(poses, mount_height_m=mount, include_cmd_vel=True))


def main(argv: list[str] | None = None) -> int:
    args = parse_args(_parser(), argv)
    if isinstance(args, int):
        return args
    run_dir, out = Path(args.run_dir), Path(args.output)
    if not (run_dir / "recording.mcap").is_file():
        print(f"fleet export: {run_dir}: no recording.mcap (is it a run directory?)", file=sys.stderr)
        return 2
    if out.exists():
        if not args.force:
            print(f"fleet export: {out} exists (--force replaces a bag directory)", file=sys.stderr)
            return 2
        if not (out / "metadata.yaml").is_file():
            print(f"fleet export: {out} exists and is not a bag directory (no metadata.yaml); not replacing it",
                  file=sys.stderr)
            return 2
        shutil.rmtree(out)
    try:
        import rosbags  # noqa: F401 - the ros2 extra
    except ImportError as e:
        print(f"fleet export: needs the optional ROS 2 packages: pip install 'mrslam[ros2]' ({e})", file=sys.stderr)
        return 1
    try:
        summary = export(run_dir, out)
    except OSError as e:
        print(f"fleet export: {e}", file=sys.stderr)
        return 1
    except Exception as e:  # noqa: BLE001 - a corrupt recording (mcap raises its own errors)
        if out.exists():
            shutil.rmtree(out, ignore_errors=True)
        print(f"fleet export: {run_dir / 'recording.mcap'}: {type(e).__name__}: {e}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"{out}: rosbag2 (MCAP storage, CDR), {summary['messages']} messages from "
              f"{summary['recorded_messages']} recorded")
        for t, d in summary["topics"].items():
            print(f"  {t:<40} {d['type']:<46} {d['count']}")
        for k, n in summary["skipped"].items():
            print(f"  left out: {n} malformed message(s) of {k}")
        print(f"play it: ros2 bag play {out}   (without --clock: the bag has /clock; viewers with use_sim_time)")
    return 0
