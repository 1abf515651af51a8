"""Run SEIF, dense EIF and EKF over a MR.CLAM dataset offline, merge the maps, and (when
``gtsam`` is importable) the batch reference. Pure core: no Zenoh, no files.

Filter loop per robot (the same SEIF as the agent, robot_agent/seif.py):
- the filter steps at every scan instant (the robot's measurement stamps) and at least every
  ``max_step_s`` without one; the control of a step is the constant (v, w) whose arc gives the
  odometry increment between the two instants (``mrclam.increment_to_control``), so the filter
  integrates exactly the published odometry pose track;
- measurements of known landmarks are gated (robot_agent/gating.py, chi-square 99.9 % with the
  robot and landmark marginal covariances after the motion update); never-seen landmarks are
  initialised from their first measurement; robot-to-robot measurements are not used by the
  filters (see docs/mrclam.md: a moving robot is no static landmark, and using them would
  correlate the robots' posteriors, which the information-form fusion assumes independent);
- known initial pose: the filter starts at the groundtruth pose at the robot's first odometry
  stamp, in the world frame; unknown: at (0, 0, 0) in "<name>/start".

Noise (``NoiseModel``; Probabilistic Robotics notation: **R is motion noise, Q is measurement
noise**): Q = diag(range_sigma^2, bearing_sigma^2) from the dataset's documented accuracy;
R = V M V^T (Table 5.3 with the control Jacobian V) where M is the variance of the step's
mean control error. The odometry is the commanded velocity, tracked by the robot's speed loop
with a relative error and an absolute (lag, slip) error, correlated over ``tau_s``: the step's
mean error has variance sigma^2 tau / dt (for dt << tau this is the random-walk limit), so the
pose covariance grows like sigma^2 tau T whatever the step rate.

Merging: each robot's final posterior becomes a merger.posterior.LocalPosterior; all of them
are merged once by merger.consensus (joint frame offsets, screening, fusion with the offsets'
uncertainty) and the result expressed in every robot's frame (``merge_all``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import scipy.sparse.linalg as spla

from fleetlib.se2 import between, inverse
from merger import consensus, fusion, packed, posterior
from robot_agent import gating, models
from robot_agent.anchoring import HeadingAnchor
from robot_agent.core import relocalisation_R
from robot_agent.eif import EIF
from robot_agent.ekf import EKF
from robot_agent.seif import SEIF, SEIFConfig

from . import batch as _batch
from .mrclam import Dataset, RobotRecord, increment_to_control

KINDS = ("seif", "eif", "ekf")


@dataclass(frozen=True)
class NoiseModel:
    """Noise for MR.CLAM-like data: camera range-bearing (Q) and velocity-command odometry (R)."""

    # Defaults: the filter study on Dataset 1 (docs/mrclam.md, "Filter study"; fleet/filter_study.py)
    range_sigma_m: float = 0.13        # documented 0.12-0.13 m: the upper end
    bearing_sigma_rad: float = 0.012   # documented 0.008-0.011 rad, measured 0.010-0.029 against Vicon
    v_rel: float = 0.0                 # speed tracking error of the velocity loop, relative
    v_abs_mps: float = 0.01            # absolute speed error (acceleration lag, slip)
    w_rel: float = 0.0                 # turn rate tracking error, relative
    w_abs_rps: float = 0.05            # absolute turn rate error (lag, differential slip)
    tau_s: float = 1.0                 # correlation time of the command-tracking error
    floor_var_per_s: float = 1e-6      # isotropic random walk (m^2/s, rad^2/s) keeping R definite
    gate_chi2: float = gating.CHI2_2_99
    gate_joint: bool = False           # gate with the robot-landmark cross covariance too
    range_rel: float = 0.0             # range sigma grows by this fraction of the range
    cmd_delay_s: float = 0.0           # the robot moves as commanded this long after the stamp
    # the robot's speed / the commanded speed: an odometry calibration, the live agent's
    # slam.odometry_scale[0], applied to the batch's odometry too. 1: docs/mrclam.md, "Odometry
    # calibration" (0.97 puts every own map of Dataset 1 below the plain EKF but the merged maps worse)
    v_gain: float = 1.0
    w_gain: float = 1.0                # the robot's turn rate / the commanded turn rate
    # a new landmark is initialised only while the robot's heading sigma is below this (rad;
    # inf: always): after a long stretch of dead reckoning the robot first re-localises on
    # known landmarks, so that landmarks are not mapped in a frame rotated by the drift
    init_max_heading_sigma: float = math.inf
    # re-localise after this many consecutive scans with every known landmark gated (0: never):
    # robot_agent.core.AgentCore, the same rule as the live agent (fleet file slam.relocalise_*)
    relocalise_after: int = 0
    relocalise_sigma: tuple[float, float] = (0.3, 0.02)
    # where the EKF evaluates its Jacobians (robot_agent.ekf.JACOBIANS: standard, fej, oc); a
    # study of consistency (docs/mrclam.md, "Windows of Dataset 1"), EKF only
    jacobians: str = "standard"
    # known start poses: the posterior carries the heading variance with which the start pose
    # pins the map (robot_agent.anchoring), which widens the merge's prior on the map's frame
    anchor: bool = True

    @property
    def Q(self) -> np.ndarray:
        return np.diag([self.range_sigma_m ** 2, self.bearing_sigma_rad ** 2])

    def Q_at(self, r: float) -> np.ndarray:
        """Q for a measurement at range r (range sigma range_sigma_m + range_rel r)."""
        sr = self.range_sigma_m + self.range_rel * float(r)
        return np.diag([sr * sr, self.bearing_sigma_rad ** 2])

    def M(self, u, dt: float) -> np.ndarray:
        """Variance of the mean control error over a step of length dt (see module docstring)."""
        v, w = abs(float(u[0])), abs(float(u[1]))
        sv = self.v_rel * v + self.v_abs_mps
        sw = self.w_rel * w + self.w_abs_rps
        return np.diag([sv * sv, sw * sw]) * (self.tau_s / max(dt, 1e-6))

    def R(self, pose, u, dt: float) -> np.ndarray:
        """3x3 motion noise R = V M V^T for the step (u, dt) from ``pose`` (world frame)."""
        _, _, V = models.motion(np.asarray(pose, dtype=float), u, dt)
        R = V @ self.M(u, dt) @ V.T
        # V M V^T has rank 2 (two controls): a small isotropic random walk keeps R positive
        # definite (lateral slip, unmodelled vibration): floor_var_per_s * dt
        return 0.5 * (R + R.T) + np.eye(3) * (self.floor_var_per_s * max(dt, 1e-6))

    def motion_alphas(self, max_speed_mps: float = 0.1) -> tuple[float, float, float, float]:
        """Table 5.3 alphas (variance a1 v^2 + a2 w^2, a3 v^2 + a4 w^2) closest to this model for
        a step of length tau_s (``slam.motion_noise = "velocity"``): the absolute terms are
        folded in at ``max_speed_mps``."""
        vmax = max(float(max_speed_mps), 1e-3)
        return (self.v_rel ** 2 + (self.v_abs_mps / vmax) ** 2, 0.0, (self.w_abs_rps / vmax) ** 2, self.w_rel ** 2)

    def odometry_alphas(self, rate_hz: float) -> tuple[float, float, float, float]:
        """The speed-proportional part of the agent's ``motion_noise = "odometry"`` model
        (robot_agent.models.motion_noise: per-sample s_v = a1|v| + a2|w|, s_w = a3|v| + a4|w|,
        step variance s^2 / (rate dt)) that equals this one (variance sigma^2 tau / dt):
        s = sigma sqrt(rate tau). The speed-independent part is ``motion_density``."""
        k = math.sqrt(max(rate_hz, 1e-6) * self.tau_s)
        return (k * self.v_rel, 0.0, 0.0, k * self.w_rel)

    @property
    def motion_density(self) -> tuple[float, float, float]:
        """The speed-independent terms as random-walk densities (m/sqrt(s), rad/sqrt(s), no sideways term):
        ``slam.motion_density`` of the fleet file. The agent's model adds the two in quadrature
        where this one adds the standard deviations (the same where one term dominates)."""
        k = math.sqrt(self.tau_s)
        return (self.v_abs_mps * k, self.w_abs_rps * k, 0.0)


@dataclass
class FilterRun:
    robot: str
    kind: str
    frame: str
    stamps: np.ndarray                     # (K,) seconds since t0
    poses: np.ndarray                      # (K, 3) in ``frame``
    pose_cov: np.ndarray                   # final 3x3
    landmarks: dict[int, tuple[np.ndarray, np.ndarray]]   # id -> (mean, 2x2 marginal cov)
    post: posterior.LocalPosterior
    stats: dict = field(default_factory=dict)


@dataclass
class MergedRun:
    robot: str
    kind: str
    frame: str
    fused: fusion.FusedMap
    T_self_peer: dict[str, np.ndarray]
    bytes_exchanged: int
    failed: list[str] = field(default_factory=list)
    excluded: dict[str, str] = field(default_factory=dict)   # name -> reason (self included)


def step_times(rec: RobotRecord, max_step_s: float, every_odometry: bool = False) -> tuple[np.ndarray, list]:
    """Filter step instants (the start, scan stamps, fill-ins every ``max_step_s``) and their scans.

    ``every_odometry``: also step at every odometry stamp (the ~100 Hz command rate)."""
    if every_odometry:
        ts, scans = step_times(rec, max_step_s)
        extra = rec.odom_t[(rec.odom_t > ts[0]) & ~np.isin(rec.odom_t, ts)]
        allt = np.concatenate([ts, extra])
        alls = list(scans) + [None] * len(extra)
        order = np.argsort(allt, kind="stable")
        return allt[order], [alls[i] for i in order]
    t_prev = rec.t_start
    out_t: list[float] = [t_prev]   # the start instant: the filter's pose0, the batch's anchored pose
    out_s: list = [None]
    for sc in rec.scans:
        if sc.t < t_prev:
            t = t_prev  # a scan before the first odometry stamp: the robot has not moved yet
        else:
            t = sc.t
        while t - t_prev > max_step_s:
            t_prev += max_step_s
            out_t.append(t_prev)
            out_s.append(None)
        out_t.append(t)
        out_s.append(sc)
        t_prev = t
    while rec.t_end - t_prev > max_step_s:
        t_prev += max_step_s
        out_t.append(t_prev)
        out_s.append(None)
    return np.array(out_t), out_s


def _make_filter(kind: str, pose0, noise: NoiseModel, seif_config: SEIFConfig | None):
    P0 = np.diag([1e-6, 1e-6, 1e-8])
    R0 = np.eye(3) * 1e-6
    if noise.jacobians != "standard" and kind != "ekf":
        raise ValueError(f"jacobians={noise.jacobians!r} is implemented by the EKF only, not the {kind}")
    if kind == "seif":
        return SEIF(pose0=pose0, pose_cov0=P0, Q=noise.Q, config=seif_config or SEIFConfig(), R=R0)
    if kind == "eif":
        return EIF(pose0=pose0, pose_cov0=P0, Q=noise.Q, R=R0)
    if kind == "ekf":
        return EKF(pose0=pose0, pose_cov0=P0, Q=noise.Q, R=R0, jacobians=noise.jacobians)
    raise ValueError(f"unknown filter kind {kind!r} (one of {KINDS})")


def _marginals(f, kind: str, ids) -> tuple[np.ndarray, np.ndarray, dict[int, tuple[np.ndarray, np.ndarray]]]:
    """(pose mean, pose cov, {id: (mean, cov)}) for the landmarks ``ids`` the filter holds."""
    mu = f.mean()
    index = {int(j): 3 + 2 * k for k, j in enumerate(f.ids)}
    ids = [int(j) for j in ids if int(j) in index]
    if kind == "seif":
        Sxx, covs = f.marginals(ids)
        return mu[:3], Sxx, {j: (mu[index[j]:index[j] + 2], covs[j]) for j in ids}
    Sigma = f.covariance()
    return mu[:3], Sigma[:3, :3], {j: (mu[index[j]:index[j] + 2], Sigma[index[j]:index[j] + 2, index[j]:index[j] + 2])
                                   for j in ids}


def _cross_covs(f, kind: str, ids) -> dict[int, np.ndarray]:
    """{id: Sigma[x, m_id] (3x2)}: the robot-landmark cross covariances (for a joint gate)."""
    index = {int(j): 3 + 2 * k for k, j in enumerate(f.ids)}
    if kind == "seif":
        Omega, _ = f.information()
        E = np.zeros((Omega.shape[0], 3))
        E[[0, 1, 2], [0, 1, 2]] = 1.0
        X = spla.splu(Omega.tocsc()).solve(E)       # Sigma[:, x]
        return {int(j): X[index[int(j)]:index[int(j)] + 2, :].T.copy() for j in ids}
    Sigma = f.covariance()
    return {int(j): Sigma[:3, index[int(j)]:index[int(j)] + 2].copy() for j in ids}


def _set_Q(f, kind: str, Q: np.ndarray) -> None:
    """Measurement noise of the next update (a range-dependent Q: one measurement per update)."""
    f.Q = Q      # the SEIF's setter refreshes its cached inverse


def _posterior(f, kind: str, robot: str, frame: str, stamp: float, anchor=None) -> posterior.LocalPosterior:
    """The final posterior as a live agent's peers receive it: the exact mean Omega^-1 xi (the
    agent serves ``exact_mean``), through the packed wire form (merger.packed.roundtrip)."""
    if kind == "seif":
        Omega, xi = f.information()
        post = posterior.make(robot, frame, f.ids, Omega, xi, stamp=stamp, anchor=anchor)
    elif kind == "eif":
        post = posterior.make(robot, frame, f.ids, f.Omega, f.xi, stamp=stamp, anchor=anchor)
    else:
        Sigma = f.covariance()
        Omega = np.linalg.inv(Sigma)
        Omega = 0.5 * (Omega + Omega.T)
        post = posterior.make(robot, frame, f.ids, Omega, Omega @ f.mean(), stamp=stamp, anchor=anchor)
    return packed.roundtrip(post)


def run_filter(rec: RobotRecord, kind: str = "seif", noise: NoiseModel | None = None, initial_pose: str = "known",
               seif_config: SEIFConfig | None = None, max_step_s: float = 1.0, landmark_ids: set[int] | None = None,
               progress: Callable[[float], None] | None = None, every_odometry: bool = False) -> FilterRun:
    """One filter over one robot's data (see the module docstring)."""
    noise = noise or NoiseModel()
    if initial_pose not in ("known", "unknown"):
        raise ValueError("initial_pose must be 'known' or 'unknown'")
    pose0 = rec.start_pose if initial_pose == "known" else np.zeros(3)
    frame = "world" if initial_pose == "known" else f"{rec.name}/start"
    f = _make_filter(kind, pose0, noise, seif_config)
    ts, scans = step_times(rec, max_step_s, every_odometry)
    # the robot executes a command cmd_delay_s after its stamp: the pose at t is odometry's at t - delay
    odo = rec.odom_poses_at(ts - noise.cmd_delay_s)
    t_prev, o_prev = rec.t_start, odo[0]
    stamps, poses = [], []
    accepted = rejected = new = skipped_unknown = deferred = relocalised = lockout = 0
    d2_all: list[float] = []
    rejected_at: list[tuple[float, int]] = []
    anchor = HeadingAnchor(1e-8)
    for k, (t, sc) in enumerate(zip(ts, scans)):
        dt = float(t - t_prev)
        if dt > 0.0:
            u = increment_to_control(between(o_prev, odo[k]), dt)
            u = (u[0] * noise.v_gain, u[1] * noise.w_gain)
            f.R_fixed = noise.R(f.mean()[:3], u, dt)
            f.step(u, dt, [])
            anchor.motion(float(f.R_fixed[2, 2]))
        t_prev, o_prev = t, odo[k]
        if sc is not None and sc.landmarks:
            z_all = [(j, r, b) for j, r, b in sc.landmarks if landmark_ids is None or j in landmark_ids]
            skipped_unknown += len(sc.landmarks) - len(z_all)
            known = [j for j, _, _ in z_all if j in set(f.ids)]
            z = []
            lms: dict = {}
            cross: dict = {}
            Pxx = None
            if known or (math.isfinite(noise.init_max_heading_sigma) and f.ids):
                mx, Pxx, lms = _marginals(f, kind, known)
                if noise.gate_joint and known:
                    cross = _cross_covs(f, kind, known)
            for j, r, b in z_all:
                if j not in lms:
                    if Pxx is not None and not known and Pxx[2, 2] > noise.init_max_heading_sigma ** 2:
                        deferred += 1   # lost in heading: re-localise on known landmarks first
                        continue
                    z.append((j, r, b))
                    new += 1
                    continue
                ok, d2 = gating.mahalanobis_gate(mx, Pxx, lms[j][0], lms[j][1], (r, b), noise.Q_at(r),
                                                 noise.gate_chi2, cross.get(j))
                d2_all.append(d2)
                if ok:
                    z.append((j, r, b))
                    accepted += 1
                else:
                    rejected += 1
                    rejected_at.append((float(sc.t), int(j)))
            gated_here = [zz for zz in z_all if zz[0] in lms and zz not in z]
            if any(zz[0] in lms for zz in z):
                lockout = 0
            elif gated_here:
                lockout += 1
            if gated_here and noise.relocalise_after > 0 and lockout >= noise.relocalise_after:
                f.R_fixed = relocalisation_R(*noise.relocalise_sigma)
                f.step((0.0, 0.0), 1.0, [])
                anchor.motion(float(f.R_fixed[2, 2]))
                relocalised += 1
                lockout = 0
                mx, Pxx, lms = _marginals(f, kind, known)
                cross = _cross_covs(f, kind, known) if noise.gate_joint else {}
                for j, r, b in gated_here:
                    ok, d2 = gating.mahalanobis_gate(mx, Pxx, lms[j][0], lms[j][1], (r, b), noise.Q_at(r),
                                                     noise.gate_chi2, cross.get(j))
                    if ok:
                        z.append((j, r, b))
                        accepted += 1
                        rejected -= 1
                        rejected_at.remove((float(sc.t), int(j)))
            before = set(f.ids)
            anchor_known = [j for j, _, _ in z if j in before]
            anchor_new = [j for j, _, _ in z if j not in before]
            if z and noise.range_rel > 0.0:
                for zj in z:      # a range-dependent Q: one measurement per update
                    _set_Q(f, kind, noise.Q_at(zj[1]))
                    f.step((0.0, 0.0), 0.0, [zj])
            elif z:
                f.step((0.0, 0.0), 0.0, z)
            anchor.measured(anchor_known, anchor_new)
        stamps.append(float(t))
        poses.append(f.mean()[:3].copy())
        if progress is not None and k % 500 == 0:
            progress(k / max(len(ts), 1))
    _mx, Pxx, lms = _marginals(f, kind, f.ids)
    v = anchor.map_var(f.ids) if (initial_pose == "known" and noise.anchor) else None
    post = _posterior(f, kind, rec.name, frame, float(ts[-1]) if len(ts) else 0.0,
                      None if v is None else (float(pose0[0]), float(pose0[1]), v))
    d2a = np.array(d2_all) if d2_all else np.zeros(0)
    stats = {"steps": len(ts), "accepted": accepted, "rejected": rejected, "initialised": new, "deferred": deferred,
             "relocalised": relocalised, "rejected_at": rejected_at,
             "unknown_landmark_measurements": skipped_unknown,
             "median_d2": float(np.median(d2a)) if len(d2a) else None,
             "mean_d2_accepted": float(d2a[d2a <= noise.gate_chi2].mean()) if len(d2a) else None}
    return FilterRun(robot=rec.name, kind=kind, frame=frame, stamps=np.array(stamps), poses=np.array(poses),
                     pose_cov=Pxx, landmarks=lms, post=post, stats=stats)


def merge_all(runs: dict[str, FilterRun], **solve_kw) -> dict[str, MergedRun]:
    """For every robot, the consensus merge of all robots' final posteriors (merger.consensus).

    The same set of posteriors is merged once, in a canonical frame (``world`` with known
    start poses, the first robot's start frame otherwise), and expressed in each robot's own
    frame: every robot of a connected group holds the same fused map up to its frame. Each
    map's residual frame offset is estimated jointly from the common landmarks (known start
    poses: anchored by every robot's start pose as a prior, merger.joint); a map whose shape
    is inconsistent with the others' (a diverged filter) is left out, with the reason, in
    ``excluded`` (and its name in ``failed``).
    """
    out: dict[str, MergedRun] = {}
    names = sorted(runs)
    preps = {n: consensus.prepare(runs[n].post) for n in names}
    groups = consensus.solve(preps, **solve_kw)
    for me in names:
        g = next((g for g in groups if me in g.members and (me in g.T or g.frame == "world")), None)
        if g is None:
            continue
        fused = consensus.view(g, me, preps[me])
        for n in names:
            if n not in g.members:
                fused.excluded.setdefault(n, "no common landmarks with this robot's group")
        nbytes = sum(posterior.encoded_size(runs[n].post) for n in g.members if n != me)
        out[me] = MergedRun(robot=me, kind=runs[me].kind, frame=fused.frame, fused=fused,
                            T_self_peer=dict(fused.T_self_peer), bytes_exchanged=nbytes,
                            failed=sorted(n for n in fused.excluded if n != me), excluded=dict(fused.excluded))
    return out


def run_dataset(ds: Dataset, kinds=KINDS, initial_pose: str = "known", noise: NoiseModel | None = None,
                seif_config: SEIFConfig | None = None, max_step_s: float = 1.0,
                progress: Callable[[str], None] | None = None) -> dict:
    """{kind: {"runs": {name: FilterRun}, "merged": {name: MergedRun}}} for every robot of ``ds``."""
    noise = noise or NoiseModel()
    out: dict = {}
    ids = set(ds.landmarks) if ds.landmarks else None
    for kind in kinds:
        runs = {}
        for name, rec in ds.robots.items():
            if progress:
                progress(f"{kind} {name}")
            runs[name] = run_filter(rec, kind, noise, initial_pose, seif_config, max_step_s, ids)
        merged = merge_all(runs) if len(runs) > 1 else {}
        out[kind] = {"runs": runs, "merged": merged}
    return out


# ------------------------------------------------------------------------------------------------
# Batch reference (optional): full SLAM with GTSAM over every filter step instant (datasets.batch).


def gtsam_available() -> bool:
    return _batch.available()


BatchResult = _batch.BatchResult


def batch_noise(noise: NoiseModel | None = None) -> _batch.Noise:
    """The batch's noise for MR.CLAM: Q from the sigmas, the odometry factor's covariance
    V M V^T at heading 0 (``NoiseModel.R``: the same model the offline filters use)."""
    noise = noise or NoiseModel()
    return _batch.Noise(range_sigma_m=noise.range_sigma_m, bearing_sigma_rad=noise.bearing_sigma_rad,
                        motion_cov=lambda u, dt: noise.R(np.zeros(3), u, dt), gate_chi2=noise.gate_chi2,
                        odometry_scale=(noise.v_gain, noise.w_gain),
                        source="datasets.offline.NoiseModel (MR.CLAM: correlated command-tracking error)",
                        motion={k: getattr(noise, k) for k in ("v_rel", "v_abs_mps", "w_rel", "w_abs_rps", "tau_s",
                                                               "floor_var_per_s", "v_gain", "w_gain")})


def batch_tracks(ds: Dataset, names: list[str], known: bool, max_step_s: float = 1.0) -> list[_batch.Track]:
    """One ``datasets.batch.Track`` per robot: nodes at the filters' step instants
    (``step_times``), the odometry pose there, the landmark measurements of each scan."""
    out = []
    for name in names:
        rec = ds.robots[name]
        ts, scans = step_times(rec, max_step_s)
        meas = [(k, int(j), float(r), float(b)) for k, sc in enumerate(scans) if sc is not None
                for j, r, b in sc.landmarks if j in ds.landmarks and r > 0]
        out.append(_batch.Track(name=name, stamps=ts, odom=rec.odom_poses_at(ts), meas=meas,
                                start=rec.start_pose if known else None))
    return out


def run_gtsam(ds: Dataset, names: list[str], init: dict[str, FilterRun] | None = None,
              T_ref: dict[str, np.ndarray] | None = None, initial_pose: str = "known",
              noise: NoiseModel | None = None, max_step_s: float = 1.0) -> BatchResult:
    """Full SLAM (poses at the filters' step instants, landmarks) for the robots ``names``,
    jointly: ``datasets.batch.solve`` on ``batch_tracks``. The initial guess is ``init`` (a
    filter run per robot, in its own frame; in the unknown mode placed into the first robot's
    frame by ``T_ref[name]`` = T_first_name) or, without it, the batch's own incremental one.
    """
    known = initial_pose == "known"
    tracks = batch_tracks(ds, names, known, max_step_s)
    guess = None
    if init is not None:
        guess = {}
        for t in tracks:
            run = init[t.name]
            if len(run.stamps) != len(t.stamps) or not np.allclose(run.stamps, t.stamps):
                raise ValueError(f"initial run of {t.name} does not match its step instants")
            guess[t.name] = (run.poses, {j: m for j, (m, _C) in run.landmarks.items()})
    return _batch.solve(tracks, batch_noise(noise), known, init=guess,
                        T_ref=None if known or T_ref is None else T_ref)


def frame_pose_of(T_self_peer: np.ndarray) -> np.ndarray:
    """T_peer_self from T_self_peer."""
    return inverse(T_self_peer)
