"""The centralized batch reference of a run directory: ``datasets.batch`` on what the run recorded.

Inputs (docs/run_dir.md):

- a run with ``recording.mcap`` (``fleet up``, ``fleet replay``, a live ``fleet dataset``):
  every robot's ``robot/<name>/odom`` and ``robot/<name>/detections`` as they travelled. Pose
  nodes (``track_from_messages``): one per detections message, where the agent steps, at its
  ``odom_pose`` (interpolated in the odometry when a message carries none), and one at an
  odometry message whenever ``MAX_STEP_S`` passed without a node (MR.CLAM's scans are sparse).
  Measurements: the landmark detections as the agent takes them (``robot_agent.core``: an
  id, range > 0, the first of an id in a message); robot sightings are not used.
- an offline dataset run (``run.json``: kind "mrclam", offline): the dataset it ran on
  (``run.json`` ``dataset``, else ``--truth``), cropped as the run was, with the offline
  filters' own step instants (``datasets.offline.batch_tracks``).

Noise, stated in the result (``noise``): a MR.CLAM run, live or offline, uses the dataset
path's model (``datasets.offline.NoiseModel``, from which the generated fleet file's slam noise
is derived); any other run its fleet file: Q = diag(slam.range_sigma_m^2,
slam.bearing_sigma_rad^2) and the agents' own motion noise (``robot_agent.models.motion_noise``
with ``robot_agent.core.seif_config``: slam.motion_noise, sensors.odometry or
slam.motion_alphas, the SEIF's floor) at heading 0, the gate ``robot_agent.core.GATE_CHI2``.

Start poses: known (the fleet file's ``slam.initial_pose``, else run.json's) means a prior at
each robot's fleet-file pose (what its agent was given), else ``robots/<name>/start_pose.json``.
"""

from __future__ import annotations

import os

import numpy as np

from datasets import batch as core
from fleetlib import keys, msgs
from fleetlib.errors import MrslamError
from fleetlib.se2 import wrap_angle

from .rundir import read_json

MAX_STEP_S = 1.0     # a pose node at least this often (odometry alone), as the offline filters step


class Unavailable(Exception):
    """No batch for this run directory; the message says why."""


# ----------------------------------------------------------------------------- pure: tracks and noise


def _odom_at(t_odo: np.ndarray, P_odo: np.ndarray, t: float) -> np.ndarray:
    """Odometry pose at ``t`` by linear interpolation (heading unwrapped), clamped at the ends."""
    th = np.unwrap(P_odo[:, 2])
    return np.array([np.interp(t, t_odo, P_odo[:, 0]), np.interp(t, t_odo, P_odo[:, 1]),
                     wrap_angle(float(np.interp(t, t_odo, th)))])


def track_from_messages(name: str, odom: list[msgs.Odom], dets: list[msgs.Detections], start=None,
                        max_step_s: float = MAX_STEP_S) -> core.Track:
    """A robot's pose nodes and landmark measurements from its odometry and detections messages
    (see the module docstring). Nodes at one stamp collapse into one (a detections message wins
    over odometry)."""
    odom = sorted(odom, key=lambda m: m.stamp)
    t_odo = np.array([m.stamp for m in odom], dtype=float)
    P_odo = np.array([m.pose for m in odom], dtype=float).reshape(-1, 3)
    events = []   # (stamp, order, odometry pose, measurements)
    for d in dets:
        if d.odom_pose is not None:
            pose = np.asarray(d.odom_pose, dtype=float)
        elif len(odom):
            pose = _odom_at(t_odo, P_odo, d.stamp)
        else:
            continue
        z, ids = [], set()
        for x in d.detections:
            if x.robot is not None or x.id is None or not x.range > 0 or x.id in ids:
                continue
            ids.add(x.id)
            z.append((int(x.id), float(x.range), float(x.bearing)))
        events.append((float(d.stamp), 0, pose, z))
    events += [(float(m.stamp), 1, np.asarray(m.pose, dtype=float), None) for m in odom]
    events.sort(key=lambda e: (e[0], e[1]))
    stamps: list[float] = []
    poses: list[np.ndarray] = []
    meas: list[tuple[int, int, float, float]] = []
    for t, kind, pose, z in events:
        if kind == 1:    # odometry only fills the gaps between detections
            if not stamps or t - stamps[-1] >= max_step_s:
                stamps.append(t)
                poses.append(pose)
            continue
        if not stamps or t - stamps[-1] > 1e-9:
            stamps.append(t)
            poses.append(pose)
        for j, r, b in z:
            meas.append((len(stamps) - 1, j, r, b))
    if not stamps:
        raise Unavailable(f"{name}: no odometry and no detections recorded")
    return core.Track(name=name, stamps=np.array(stamps), odom=np.array(poses), meas=meas,
                      start=None if start is None else np.asarray(start, dtype=float))


def noise_from_fleet(cfg) -> core.Noise:
    """The agents' noise for a fleet file (``fleetlib.config.FleetCfg``)."""
    from robot_agent import models
    from robot_agent.core import GATE_CHI2, seif_config

    sc = seif_config(cfg)

    def motion_cov(u, dt):
        _, _, V = models.motion(np.zeros(3), u, dt)
        return models.motion_noise(V, u, sc.motion_alphas, sc.motion_floor, sc.motion_noise, dt, sc.odom_rate_hz)

    return core.Noise(range_sigma_m=cfg.slam.range_sigma_m, bearing_sigma_rad=cfg.slam.bearing_sigma_rad,
                      motion_cov=motion_cov, gate_chi2=GATE_CHI2, source="the run's fleet file (the agents' noise)",
                      odometry_scale=tuple(float(x) for x in cfg.slam.odometry_scale),
                      motion={"model": sc.motion_noise, "alphas": list(sc.motion_alphas), "floor": list(sc.motion_floor),
                              "odom_rate_hz": sc.odom_rate_hz})


# ----------------------------------------------------------------------------- run directory


def recorded_inputs(path: str, names: list[str]) -> dict[str, tuple[list[msgs.Odom], list[msgs.Detections]]]:
    """Every robot's decoded odometry and detections from a recording (malformed ones counted, dropped)."""
    from .recorder import read_mcap

    out: dict[str, tuple[list, list]] = {n: ([], []) for n in names}
    topics = {}
    for n in names:
        topics[keys.odom(n)] = (n, 0, msgs.Odom)
        topics[keys.detections(n)] = (n, 1, msgs.Detections)
    for topic, _schema, _t, data in read_mcap(path, list(topics)):
        n, i, cls = topics[topic]
        try:
            out[n][i].append(msgs.decode(data, cls))
        except MrslamError:
            continue
    return out


def _fleet(run_dir: str):
    from fleetlib import config as fconfig

    p = os.path.join(run_dir, "fleet.toml")
    if not os.path.exists(p):
        return None
    try:
        return fconfig.load(p)
    except MrslamError:
        return None


def _dataset_dir(run: dict, truth_dir: str | None) -> str | None:
    for d in (run.get("dataset"), truth_dir):
        if d and os.path.isfile(os.path.join(d, "Barcodes.dat")):
            return d
    return None


def run_batch(run_dir: str, names: list[str], truth_dir: str | None = None) -> tuple[core.BatchResult, dict]:
    """The joint batch of a run directory's robots ``names`` and what it was built from
    (``{"source", "noise", "initial_pose"}``). Raises ``Unavailable`` with the reason."""
    run = read_json(os.path.join(run_dir, "run.json")) or {}
    cfg = _fleet(run_dir)
    mode = (cfg.slam.initial_pose if cfg is not None else None) or run.get("initial_pose") or "unknown"
    known = mode == "known"
    is_mrclam = run.get("kind") == "mrclam"
    if not names:
        raise Unavailable("no robots in the run directory")
    mcap = os.path.join(run_dir, "recording.mcap")
    if is_mrclam and not os.path.exists(mcap):
        from datasets import mrclam, offline

        ddir = _dataset_dir(run, truth_dir)
        if ddir is None:
            raise Unavailable("an offline dataset run: its dataset directory (run.json 'dataset' or --truth) is missing")
        subjects = [int(n[5:]) for n in names if n.startswith("robot") and n[5:].isdigit()]
        ds = mrclam.load(ddir, robots=subjects or None)
        ds = mrclam.window_of(ds, run.get("preprocessing") or {})
        order = [n for n in names if n in ds.robots]
        tracks = offline.batch_tracks(ds, order, known, MAX_STEP_S)
        noise = offline.batch_noise()
        source = f"the dataset the offline run used ({os.path.abspath(ddir)}), at the offline filters' step instants"
    else:
        if not os.path.exists(mcap):
            raise Unavailable("no recording.mcap (odometry and detections) in the run directory")
        if is_mrclam:
            from datasets import offline

            noise = offline.batch_noise()
        elif cfg is not None:
            noise = noise_from_fleet(cfg)
        else:
            raise Unavailable("no readable fleet.toml for the run's noise")
        starts = {}
        if known:
            fleet_poses = {r.name: r.pose for r in cfg.robots} if cfg is not None else {}
            for n in names:
                sp = read_json(os.path.join(run_dir, "robots", n, "start_pose.json"))
                p = fleet_poses.get(n) or (sp or {}).get("pose")
                if p is None:
                    raise Unavailable(f"known start poses, but none for {n}")
                starts[n] = np.asarray(p, dtype=float)
        inputs = recorded_inputs(mcap, names)
        tracks = []
        for n in names:
            odom, dets = inputs[n]
            if not odom and not dets:
                continue
            tracks.append(track_from_messages(n, odom, dets, starts.get(n)))
        if not tracks:
            raise Unavailable("the recording holds no odometry or detections of the robots")
        source = "recording.mcap: robot/<name>/odom and robot/<name>/detections"
    # the inputs first: a run that lacks them says so whether or not gtsam is installed
    if not core.available():
        raise Unavailable("gtsam is not importable (install the batch extra: pip install 'mrslam[batch]')")
    try:
        res = core.solve(tracks, noise, known)
    except core.BatchError as e:
        raise Unavailable(str(e)) from None
    return res, {"source": source, "noise": noise.describe(), "initial_pose": "known" if known else "unknown",
                 "max_step_s": MAX_STEP_S}

