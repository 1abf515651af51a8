"""UTIAS MR.CLAM (Leung et al., IJRR 2011): parsing and preprocessing. Pure core.

No Zenoh, no clocks; the only I/O is reading the dataset's text files in ``load``. Generic over
Datasets 1-9 of the release: every number here comes from the files (``Barcodes.dat``,
``Landmark_Groundtruth*.dat``, ``RobotN_{Odometry,Measurement,Groundtruth*}.dat``).

Files are whitespace columns with ``#`` comment headers (4 lines in the original files, 5 in
the derived 50 Hz groundtruth: comments are skipped, not counted). Times are absolute UNIX
seconds; every stamp here is in seconds since ``t0``, the earliest odometry or measurement
stamp of any robot (groundtruth may start earlier: its stamps can be negative).

Preprocessing, each step counted in ``Dataset.stats``:

- barcode -> subject through ``Barcodes.dat`` (the measurement files' second column holds the
  barcode, despite its header); barcodes in no table are skipped and counted;
- subjects 1..N_robots are robots: robot-to-robot measurements are kept apart
  (``Scan.robots``); the others are landmarks (``Scan.landmarks``), ids = subject numbers;
- landmark groundtruth: ``*_11-17-swapped*`` (or any ``*swapped*``) file when present (the
  original Dataset 1 file has landmarks 11 and 17 exchanged), else ``Landmark_Groundtruth.dat``;
- odometry (the robots' velocity COMMANDS, ~100 Hz): sorted by time (stable), duplicate
  stamps collapse to the last command, gaps (dt > ``GAP_S``) counted; each command is held
  until the next one (the command semantics) and integrated exactly along its arc into the
  odometry pose track (starts at 0, 0, 0 at the first odometry stamp): the pose of
  ``robot/<name>/odom``;
- measurements: sorted by time, grouped by identical stamp (1 ms resolution of the files);
  a subject measured twice at one stamp keeps its first row (counted);
- groundtruth tracks (t, x, y, heading), heading interpolated on the unwrapped angle.
"""

from __future__ import annotations

import glob
import math
import os
from dataclasses import dataclass, field

import numpy as np

from fleetlib.errors import MrslamError
from fleetlib.se2 import wrap_angle

GAP_S = 0.5            # odometry intervals longer than this are counted as gaps (command still held)
STAMP_RES_S = 1e-3     # the files' stamp resolution: measurements closer than this are one scan


class DatasetError(MrslamError):
    """A MR.CLAM directory is missing files or holds malformed data."""


@dataclass(frozen=True)
class Scan:
    """The measurements one robot took at one instant (seconds since t0)."""

    t: float
    landmarks: tuple[tuple[int, float, float], ...]   # (subject, range m, bearing rad)
    robots: tuple[tuple[int, float, float], ...]      # robot subjects (1..N_robots)


@dataclass
class RobotRecord:
    name: str                      # "robotN"
    subject: int                   # N
    odom_t: np.ndarray             # (K,) seconds since t0, strictly increasing
    odom_u: np.ndarray             # (K, 2) commanded (v m/s, w rad/s), held until the next stamp
    odom_pose: np.ndarray          # (K, 3) integrated odometry pose at odom_t (starts at 0, 0, 0)
    scans: list[Scan]
    gt_t: np.ndarray               # (M,) seconds since t0
    gt_pose: np.ndarray            # (M, 3) x, y, heading (world frame)
    _gt_unwrapped: np.ndarray = field(default=None, repr=False)

    def __post_init__(self) -> None:
        self._gt_unwrapped = np.unwrap(self.gt_pose[:, 2]) if len(self.gt_pose) else np.zeros(0)

    @property
    def t_start(self) -> float:
        return float(self.odom_t[0])

    @property
    def t_end(self) -> float:
        return float(max(self.odom_t[-1], self.scans[-1].t if self.scans else -np.inf))

    def odom_pose_at(self, t: float) -> np.ndarray:
        """Odometry pose at time t: the last integrated pose plus the held command's arc."""
        k = int(np.searchsorted(self.odom_t, t, side="right")) - 1
        if k < 0:
            return np.zeros(3)  # before the first command the robot has not moved
        return arc(self.odom_pose[k], self.odom_u[k], float(t) - float(self.odom_t[k]))

    def odom_poses_at(self, ts) -> np.ndarray:
        return np.array([self.odom_pose_at(t) for t in ts]).reshape(-1, 3)

    def truth_at(self, ts) -> np.ndarray:
        """Groundtruth poses (N, 3) at times ts, linear interpolation (heading unwrapped)."""
        ts = np.atleast_1d(np.asarray(ts, dtype=float))
        x = np.interp(ts, self.gt_t, self.gt_pose[:, 0])
        y = np.interp(ts, self.gt_t, self.gt_pose[:, 1])
        th = wrap_angle(np.interp(ts, self.gt_t, self._gt_unwrapped))
        return np.column_stack([x, y, th])

    @property
    def start_pose(self) -> np.ndarray:
        """True world pose at the first odometry stamp (the robot's start frame)."""
        return self.truth_at([self.t_start])[0]


@dataclass
class Dataset:
    path: str
    t0_unix: float
    robots: dict[str, RobotRecord]
    landmarks: dict[int, np.ndarray]           # subject -> (x, y), world frame
    landmark_file: str
    barcodes: dict[int, int]                   # barcode -> subject
    stats: dict = field(default_factory=dict)

    @property
    def duration_s(self) -> float:
        return max(r.t_end for r in self.robots.values())

    def robot_name(self, subject: int) -> str:
        return f"robot{int(subject)}"


def arc(pose, u, dt: float) -> np.ndarray:
    """Exact integration of a constant command (v, w) over dt from pose (chord form)."""
    v, w = float(u[0]), float(u[1])
    x, y, th = (float(p) for p in pose)
    b = 0.5 * w * dt
    S = 1.0 - b * b / 6.0 if abs(b) < 1e-6 else math.sin(b) / b
    # chord = v dt sin(w dt / 2) / (w dt / 2), along theta + w dt / 2
    d = v * dt * S
    return np.array([x + d * math.cos(th + b), y + d * math.sin(th + b), wrap_angle(th + w * dt)])


def increment_to_control(delta_local, dt: float) -> tuple[float, float]:
    """The constant (v, w) whose arc over dt produces the increment ``delta_local`` (in the
    frame of the start pose). Exact for an arc; the chord's direction error is second order."""
    dx, dy, dth = (float(a) for a in delta_local)
    if dt <= 0.0:
        return 0.0, 0.0
    w = dth / dt
    b = 0.5 * dth
    S = 1.0 - b * b / 6.0 if abs(b) < 1e-6 else math.sin(b) / b
    chord = math.hypot(dx, dy)
    sign = 1.0 if dx * math.cos(b) + dy * math.sin(b) >= 0.0 else -1.0
    return sign * chord / (dt * S), w


def integrate(t: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Odometry poses at the stamps t, each command u[k] held over [t[k], t[k+1]) (vectorised ``arc``)."""
    t = np.asarray(t, dtype=float)
    u = np.asarray(u, dtype=float).reshape(-1, 2)
    poses = np.zeros((len(t), 3))
    if len(t) < 2:
        return poses
    dt = np.diff(t)
    v, w = u[:-1, 0], u[:-1, 1]
    b = 0.5 * w * dt
    small = np.abs(b) < 1e-6
    S = np.where(small, 1.0 - b * b / 6.0, np.sin(b) / np.where(small, 1.0, b))
    th = np.concatenate([[0.0], np.cumsum(w * dt)])      # heading before each interval (unwrapped)
    d = v * dt * S                                       # chord length along th + b
    poses[1:, 0] = np.cumsum(d * np.cos(th[:-1] + b))
    poses[1:, 1] = np.cumsum(d * np.sin(th[:-1] + b))
    poses[:, 2] = wrap_angle(th)
    return poses


def _read(path: str, ncols: int) -> np.ndarray:
    try:
        a = np.loadtxt(path, comments="#", ndmin=2)
    except (OSError, ValueError) as e:
        raise DatasetError(f"{path}: {e}") from None
    if a.size == 0:
        return np.zeros((0, ncols))
    if a.shape[1] < ncols:
        raise DatasetError(f"{path}: expected {ncols} columns, got {a.shape[1]}")
    if not np.all(np.isfinite(a[:, :ncols])):
        raise DatasetError(f"{path}: non-finite values")
    return a[:, :ncols]


def landmark_file(path: str) -> str:
    """The landmark groundtruth file to use: a '*swapped*' correction when present."""
    swapped = sorted(glob.glob(os.path.join(path, "Landmark_Groundtruth*swapped*.dat")))
    if swapped:
        return swapped[0]
    plain = os.path.join(path, "Landmark_Groundtruth.dat")
    if not os.path.exists(plain):
        raise DatasetError(f"{path}: no Landmark_Groundtruth*.dat")
    return plain


def clean_odometry(raw: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict]:
    """Sort (stable), collapse duplicate stamps to the last command, count gaps."""
    order = np.argsort(raw[:, 0], kind="stable")
    nonmono = int(np.count_nonzero(np.diff(raw[:, 0]) < 0))
    a = raw[order]
    t = a[:, 0]
    last = np.ones(len(t), dtype=bool)
    last[:-1] = np.diff(t) > 0.0  # keep the last row of each run of equal stamps
    dup = int(np.count_nonzero(~last))
    a = a[last]
    dt = np.diff(a[:, 0])
    info = {"odometry_rows": int(len(raw)), "odometry_non_monotonic": nonmono, "odometry_duplicate_stamps": dup,
            "odometry_gaps": int(np.count_nonzero(dt > GAP_S)), "odometry_max_gap_s": float(dt.max()) if len(dt) else 0.0}
    return a[:, 0], a[:, 1:3], info


def group_scans(t: np.ndarray, subj: np.ndarray, r: np.ndarray, b: np.ndarray, robot_subjects: set[int]
                ) -> tuple[list[Scan], dict]:
    """Group measurements by stamp; keep the first row of a subject repeated in one scan."""
    order = np.argsort(t, kind="stable")
    t, subj, r, b = t[order], subj[order], r[order], b[order]
    scans: list[Scan] = []
    repeated = 0
    bad = 0
    i = 0
    n = len(t)
    while i < n:
        j = i + 1
        while j < n and t[j] - t[i] < STAMP_RES_S * 0.5:
            j += 1
        lms, rbs, seen = [], [], set()
        for k in range(i, j):
            s = int(subj[k])
            if not (r[k] > 0.0 and math.isfinite(r[k]) and abs(b[k]) <= 2 * math.pi):
                bad += 1
                continue
            if s in seen:
                repeated += 1
                continue
            seen.add(s)
            bk = float(b[k])
            bk = bk if -math.pi <= bk < math.pi else float(wrap_angle(bk))
            (rbs if s in robot_subjects else lms).append((s, float(r[k]), bk))
        if lms or rbs:
            scans.append(Scan(t=float(t[i]), landmarks=tuple(lms), robots=tuple(rbs)))
        i = j
    return scans, {"repeated_in_scan": repeated, "invalid_rows": bad}


def load(path: str, robots: list[int] | None = None) -> Dataset:
    """Read a MR.CLAM Dataset directory (any of Datasets 1-9). ``robots``: subjects to load."""
    path = os.fspath(path)
    if not os.path.isdir(path):
        raise DatasetError(f"{path}: not a directory")
    bc = _read(os.path.join(path, "Barcodes.dat"), 2)
    barcodes = {int(b): int(s) for s, b in bc}
    odo_files = sorted(glob.glob(os.path.join(path, "Robot*_Odometry.dat")))
    all_subjects = sorted(int(os.path.basename(f)[5:].split("_")[0]) for f in odo_files)
    if not all_subjects:
        raise DatasetError(f"{path}: no Robot*_Odometry.dat")
    robot_subjects = set(all_subjects)
    wanted = all_subjects if robots is None else [int(s) for s in robots]
    for s in wanted:
        if s not in robot_subjects:
            raise DatasetError(f"{path}: no robot {s} (robots: {all_subjects})")
    lf = landmark_file(path)
    lm = _read(lf, 3)
    landmarks = {int(s): np.array([x, y]) for s, x, y in lm if int(s) not in robot_subjects}

    raw = {}
    for s in wanted:
        odo = _read(os.path.join(path, f"Robot{s}_Odometry.dat"), 3)
        mea = _read(os.path.join(path, f"Robot{s}_Measurement.dat"), 4)
        gts = sorted(glob.glob(os.path.join(path, f"Robot{s}_Groundtruth*.dat")))
        gt = _read(gts[0], 4) if gts else np.zeros((0, 4))
        if len(odo) < 2:
            raise DatasetError(f"Robot{s}_Odometry.dat: fewer than 2 rows")
        raw[s] = (odo, mea, gt)
    t0 = min(min(o[:, 0].min(), m[:, 0].min() if len(m) else np.inf) for o, m, _ in raw.values())

    stats: dict = {"landmark_file": os.path.basename(lf), "swapped_landmark_file": "swapped" in os.path.basename(lf),
                   "t0_unix": float(t0), "robots": {}}
    recs: dict[str, RobotRecord] = {}
    for s, (odo, mea, gt) in raw.items():
        odo = odo.copy()
        odo[:, 0] -= t0
        t, u, oinfo = clean_odometry(odo)
        known = np.array([int(c) in barcodes for c in mea[:, 1]], dtype=bool)
        unknown = sorted({int(c) for c in mea[~known, 1]})
        m = mea[known]
        subj = np.array([barcodes[int(c)] for c in m[:, 1]], dtype=int)
        self_seen = subj == s
        m, subj = m[~self_seen], subj[~self_seen]
        scans, sinfo = group_scans(m[:, 0] - t0, subj, m[:, 2], m[:, 3], robot_subjects)
        order = np.argsort(gt[:, 0], kind="stable")
        gt = gt[order]
        rec = RobotRecord(name=f"robot{s}", subject=s, odom_t=t, odom_u=u, odom_pose=integrate(t, u), scans=scans,
                          gt_t=gt[:, 0] - t0, gt_pose=gt[:, 1:4].copy())
        recs[rec.name] = rec
        n_lm = sum(len(sc.landmarks) for sc in scans)
        n_rb = sum(len(sc.robots) for sc in scans)
        stats["robots"][rec.name] = {
            **oinfo, **sinfo, "measurement_rows": int(len(mea)), "unknown_barcode_rows": int(np.count_nonzero(~known)),
            "unknown_barcodes": unknown, "self_measurements": int(np.count_nonzero(self_seen)),
            "landmark_measurements": n_lm, "robot_measurements": n_rb, "scans": len(scans),
            "landmark_measurements_unknown_subject": int(sum(1 for sc in scans for j, _, _ in sc.landmarks
                                                             if j not in landmarks)),
        }
    stats["unknown_barcode_rows"] = sum(v["unknown_barcode_rows"] for v in stats["robots"].values())
    return Dataset(path=path, t0_unix=float(t0), robots=recs, landmarks=landmarks, landmark_file=lf,
                   barcodes=barcodes, stats=stats)


def crop(ds: Dataset, duration_s: float) -> Dataset:
    """The first ``duration_s`` seconds (since t0) of a dataset (odometry, scans; truth kept)."""
    out = {}
    for name, r in ds.robots.items():
        k = max(int(np.searchsorted(r.odom_t, duration_s, side="right")), 2)
        out[name] = RobotRecord(name=r.name, subject=r.subject, odom_t=r.odom_t[:k], odom_u=r.odom_u[:k],
                                odom_pose=r.odom_pose[:k], scans=[s for s in r.scans if s.t <= duration_s],
                                gt_t=r.gt_t, gt_pose=r.gt_pose)
    return Dataset(path=ds.path, t0_unix=ds.t0_unix, robots=out, landmarks=ds.landmarks,
                   landmark_file=ds.landmark_file, barcodes=ds.barcodes, stats={**ds.stats, "cropped_s": duration_s})


def window(ds: Dataset, start_s: float, duration_s: float | None = None) -> Dataset:
    """The part of a recording from ``start_s`` seconds after t0 on (``duration_s`` long, or to
    the end), as a recording of its own: t0 moves to ``start_s`` (every stamp, the groundtruth
    included, is shifted by it), each robot's odometry is re-integrated from its first command
    in the window, so its start pose is the groundtruth there: an independent SLAM problem with
    the same robots, landmarks and sensors. ``window(ds, 0, D)`` is ``crop(ds, D)``."""
    start_s = float(start_s)
    if start_s == 0.0:
        return ds if duration_s is None else crop(ds, float(duration_s))
    if not (start_s > 0.0 and math.isfinite(start_s)):
        raise DatasetError(f"a window's start must be a number of seconds >= 0, got {start_s}")
    end_s = math.inf if duration_s is None else start_s + float(duration_s)
    out = {}
    for name, r in ds.robots.items():
        k = (r.odom_t >= start_s) & (r.odom_t <= end_s)
        if int(k.sum()) < 2:
            raise DatasetError(f"{name} has fewer than 2 odometry stamps from {start_s:.1f} s on "
                               f"(its recording ends at {r.t_end:.1f} s)")
        t = r.odom_t[k] - start_s
        u = r.odom_u[k]
        scans = [Scan(t=s.t - start_s, landmarks=s.landmarks, robots=s.robots) for s in r.scans
                 if t[0] + start_s <= s.t <= end_s]
        out[name] = RobotRecord(name=r.name, subject=r.subject, odom_t=t, odom_u=u, odom_pose=integrate(t, u),
                                scans=scans, gt_t=r.gt_t - start_s, gt_pose=r.gt_pose)
    stats = {**ds.stats, "window_start_s": start_s}
    if duration_s is not None:
        stats["window_duration_s"] = float(duration_s)
    return Dataset(path=ds.path, t0_unix=ds.t0_unix + start_s, robots=out, landmarks=ds.landmarks,
                   landmark_file=ds.landmark_file, barcodes=ds.barcodes, stats=stats)


def window_of(ds: Dataset, stats: dict) -> Dataset:
    """``ds`` cut as a run's recorded preprocessing says (``window_start_s``, ``window_duration_s``,
    or the older ``cropped_s``): how a tool re-loads the data a run used."""
    stats = stats or {}
    if stats.get("window_start_s") is not None:
        d = stats.get("window_duration_s")
        return window(ds, float(stats["window_start_s"]), None if d is None else float(d))
    if stats.get("cropped_s") is not None:
        return crop(ds, float(stats["cropped_s"]))
    return ds
