"""Sparse Extended Information Filter for landmark SLAM with known correspondences.

Thrun, Burgard & Fox, *Probabilistic Robotics* (2005), chapter 12, with the corrections
of docs/seif.md (errata E1 to E6):

- Table 12.2 ``SEIF_motion_update`` with Psi_x = G_x^-1 - I computed from the EKF
  Jacobian (erratum E1: the printed Delta has the wrong sign); kappa in the Woodbury form
  Phi F_x^T R (I + Phi_xx R)^-1 F_x Phi, which equals the book's
  Phi F_x^T (R^-1 + F_x Phi F_x^T)^-1 F_x Phi and stays valid for a singular R = V M V^T;
  Omega symmetrised every step; xi follows the heading wrap.
- Table 12.3 ``SEIF_measurement_update`` with the EKF Jacobian H (E2) and
  xi += H^T Q^-1 (z - z_hat + H mu) (E3: "+ H mu"); all of a step's measurements are
  linearised at the same mu; an unseen landmark starts with zero information.
- Table 12.4 ``SEIF_sparsification`` (E4: xi~ = xi + (Omega~ - Omega) mu; E5: Omega^0 is
  Omega restricted to {x, m+, m0}); robot links of the least recently observed active
  landmarks are removed so that at most ``max_active`` stay active.
- Table 12.5 ``SEIF_update_state_estimate`` (amortized recovery): block Gauss-Seidel on
  Omega mu = xi (E6: the objective is 1/2 mu^T Omega mu - xi^T mu). Strategies: "block"
  (exact conditional solve of {x} + active landmarks given the rest, plus a few passive
  landmarks round robin), "gauss_seidel" (the book's per-variable sweeps), "cg" (warm
  started conjugate gradient on the whole map; O(N) per step), "exact" (sparse solve).

Deviation on purpose: the recovery step runs after the measurement update and before
sparsification (Table 12.1 runs it between motion and measurement). Every step still
does one recovery; this order makes sparsification use a mean that includes the new
measurements (sparsification is only mean preserving when mu = Omega^-1 xi) and keeps
the published estimate current. The measurement update linearises at
mu_bar = mu + F_x^T delta, the motion-updated mean, as in the book.

Notation: **R is motion noise, Q is measurement noise**. The state is
y = (x, y, theta, m_1x, m_1y, ..., m_Nx, m_Ny); Omega = Sigma^-1, xi = Omega mu.

Storage is genuinely sparse and O(N): the robot block, the robot-landmark links in one
(N, 3, 2) array (nonzero for the at most max_active active landmarks), the landmark diagonal
blocks in one (N, 2, 2) array, and every landmark-landmark link as one 2x2 block in a pool
with an adjacency table. One step touches only the robot, the active landmarks, the
landmarks observed and, for recovery, their neighbours: its cost does not grow with N.

Speed: a default step gathers its local block with one pass over the block's adjacency
rows (the links inside the block and the product Omega[B, outside] mu_outside together),
runs Tables 12.2 to 12.5 on it with few, whole-block numpy operations (Psi_x and lambda in
closed form, the measurements stacked into one update, the block laid out [x, m0, m+] so
that sparsification's sub-blocks are slices, LAPACK called directly), and writes it back
with the new links created in one vectorised pass. With numba (a dependency of the
package) the same computations run as compiled loops (``robot_agent.seif_kernels``), and a
step costs tens of microseconds, less than an EKF step on ten landmarks.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import math
import os
from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.linalg.lapack import dgesv as _dgesv

from fleetlib.constants import MOTION_NOISE_MODELS, RECOVERY_STRATEGIES
from fleetlib.se2 import wrap_angle

from . import models

_K = None  # robot_agent.seif_kernels once loaded (compiled kernels), see kernels_available()


def kernels_available() -> bool:
    """True if the compiled kernels (numba, a dependency) are usable; loads them once.

    ``MRSLAM_NUMBA=0`` in the environment disables them (the numpy code runs instead)."""
    global _K
    if _K is None:
        if os.environ.get("MRSLAM_NUMBA", "1") == "0" or importlib.util.find_spec("numba") is None:
            _K = False
        else:
            from . import seif_kernels

            _K = seif_kernels if seif_kernels.AVAILABLE else False
    return _K is not False


_EYE3 = np.eye(3)


@dataclass(frozen=True)
class SEIFConfig:
    """Tuning of the filter. ``max_active=None`` disables sparsification."""

    max_active: int | None = 8
    recovery: str = "block"
    sweeps: int = 1                # Gauss-Seidel sweeps (gauss_seidel) or CG iterations (cg)
    passive_per_step: int = 4      # passive landmarks refreshed per step (one block, round robin)
    exact_every: int = 0           # also run an exact sparse solve every N steps (0: never)
    motion_alphas: tuple[float, float, float, float] = (0.1, 0.02, 0.05, 0.1)
    motion_floor: tuple[float, float] = (1e-3, 1e-3)
    motion_noise: str = "velocity"    # "velocity" (PR Table 7.2) or "odometry" (see models.motion_noise)
    odom_rate_hz: float = 50.0

    def __post_init__(self) -> None:
        if self.max_active is not None and (not isinstance(self.max_active, int) or self.max_active < 1):
            raise ValueError(f"max_active must be a positive int or None, got {self.max_active!r}")
        if self.recovery not in RECOVERY_STRATEGIES:
            raise ValueError(f"recovery must be one of {RECOVERY_STRATEGIES}, got {self.recovery!r}")
        if self.sweeps < 1 or self.passive_per_step < 0 or self.exact_every < 0:
            raise ValueError("sweeps must be >= 1, passive_per_step and exact_every >= 0")
        if len(self.motion_alphas) != 4 or any((not math.isfinite(a)) or a < 0 for a in self.motion_alphas):
            raise ValueError("motion_alphas must be four finite numbers >= 0")
        if self.motion_noise not in MOTION_NOISE_MODELS or not self.odom_rate_hz > 0:
            raise ValueError("motion_noise must be 'velocity' or 'odometry', odom_rate_hz > 0")


class SEIF:
    """SEIF SLAM with known correspondences (see the module docstring for the tables)."""

    def __init__(
        self,
        pose0: Sequence[float] = (0.0, 0.0, 0.0),
        pose_cov0: np.ndarray | None = None,
        Q: np.ndarray | None = None,
        config: SEIFConfig | None = None,
        R: np.ndarray | None = None,
        capacity: int = 16,
    ) -> None:
        """Start at ``pose0`` with covariance ``pose_cov0`` (default: tiny, i.e. the frame's origin).

        ``Q`` is the 2x2 range-bearing measurement noise. Motion noise is R = V M V^T from
        ``config.motion_alphas`` unless a fixed 3x3 ``R`` is given.
        """
        self.config = config or SEIFConfig()
        pose0 = np.asarray(pose0, dtype=float)
        if pose0.shape != (3,) or not np.all(np.isfinite(pose0)):
            raise ValueError(f"pose0 must be three finite numbers, got {pose0!r}")
        P0 = np.diag([1e-6, 1e-6, 1e-6]) if pose_cov0 is None else models.check_noise(pose_cov0, 3, "pose_cov0")
        self.Q = np.diag([0.05**2, 0.02**2]) if Q is None else Q
        self.R_fixed = None if R is None else models.check_noise(R, 3, "R")
        mu_x = pose0.copy()
        mu_x[2] = wrap_angle(mu_x[2])
        # robot block
        self._Oxx = np.linalg.inv(P0)
        self._Oxx = 0.5 * (self._Oxx + self._Oxx.T)
        self._mu_x = mu_x
        self._xi_x = self._Oxx @ mu_x
        # landmarks (slot order = order of first observation)
        cap = max(int(capacity), 4)
        self._ids = np.zeros(cap, dtype=np.int64)
        self._slot: dict[int, int] = {}
        self._n = 0
        self._diag = np.zeros((cap, 2, 2))
        self._xi_m = np.zeros((cap, 2))
        self._mu_m = np.zeros((cap, 2))
        self._seen = np.zeros(cap, dtype=np.int32)  # step of the last observation
        # robot-landmark links Omega[x, m_slot] (3x2 per slot, zero unless active) and the active set
        self._lnk = np.zeros((cap, 3, 2))
        self._act: set[int] = set()
        # landmark-landmark links: 2x2 blocks Omega[i, j] with i < j in a pool; adjacency table
        self._pool = np.zeros((2 * cap, 2, 2))
        self._npool = 0
        self._free: list[int] = []
        self._D = 8
        self._adj = np.full((cap, self._D), -1, dtype=np.int32)   # neighbour slot
        self._adjb = np.full((cap, self._D), -1, dtype=np.int32)  # pool index of the block
        self._deg = np.zeros(cap, dtype=np.int32)
        self._posmap = np.full(cap + 1, -1, dtype=np.int64)       # slot -> position in a local block
        self._compiled = kernels_available()  # default step on the compiled kernels (same results)
        self.step_count = 0
        self.last_step_touched = (3, 0)
        self._rr = 0  # round-robin cursor over passive landmarks
        self.last_motion = (0.0, 0.0, 0.0)
        self.last_R: np.ndarray | None = None   # the motion noise of the last motion update (not saved)

    # ------------------------------------------------------------- persistence
    _ARRAYS = ("_ids", "_diag", "_xi_m", "_mu_m", "_seen", "_pool", "_adj", "_adjb", "_deg")

    @property
    def Q(self) -> np.ndarray:
        """The 2x2 range-bearing measurement noise of the next update."""
        return self._Q

    @Q.setter
    def Q(self, Q) -> None:
        # Q^-1 and its transpose are cached for the update: setting Q refreshes both, so a
        # range-dependent Q (datasets/offline.py) cannot leave a stale copy behind
        self._Q = models.check_noise(Q, 2, "Q")
        self._Qinv = np.linalg.inv(self._Q)
        self._QinvT = np.ascontiguousarray(self._Qinv.T)

    def state_dict(self) -> dict[str, np.ndarray]:
        """Everything needed to rebuild this filter exactly (for checkpoints)."""
        n, npool = self._n, self._npool
        d = {name: getattr(self, name) for name in self._ARRAYS}
        out = {k: (v[:npool] if k == "_pool" else v[:n]).copy() for k, v in d.items()}
        links = sorted(self._act)
        out.update(
            Oxx=self._Oxx.copy(), xi_x=self._xi_x.copy(), mu_x=self._mu_x.copy(), Q=self.Q.copy(),
            R_fixed=np.zeros((0, 0)) if self.R_fixed is None else self.R_fixed.copy(),
            link_slots=np.asarray(links, dtype=np.int64),
            link_blocks=self._lnk[np.asarray(links, dtype=np.int64)].reshape(-1, 3, 2).copy(),
            free=np.asarray(self._free, dtype=np.int64),
            scalars=np.array([self._n, self._npool, self._D, self.step_count, self._rr], dtype=np.int64),
            config=np.frombuffer(repr(dataclasses.asdict(self.config)).encode(), dtype=np.uint8),
        )
        return out

    @classmethod
    def from_state_dict(cls, d: dict[str, np.ndarray]) -> "SEIF":
        """Rebuild a filter saved by ``state_dict`` (bit-identical state)."""
        import ast

        cfg = ast.literal_eval(bytes(np.asarray(d["config"], dtype=np.uint8)).decode())
        cfg = {k: (tuple(v) if isinstance(v, list) else v) for k, v in cfg.items()}
        R = np.asarray(d["R_fixed"])
        f = cls(pose0=np.asarray(d["mu_x"]), Q=np.asarray(d["Q"]), config=SEIFConfig(**cfg),
                R=None if R.size == 0 else R)
        n, npool, D, steps, rr = (int(v) for v in d["scalars"])
        cap = max(16, n + n // 2 + 1)
        pcap = max(64, npool + npool // 2 + 1)
        for name in cls._ARRAYS:
            a = np.asarray(d[name])
            if name in ("_adj", "_adjb"):
                full = np.full((cap, D), -1, dtype=np.int32)
                full[:n, : a.shape[1]] = a
            elif name == "_pool":
                full = np.zeros((pcap, 2, 2))
                full[:npool] = a
            else:
                full = np.zeros((cap,) + a.shape[1:], dtype=a.dtype)
                full[:n] = a
            setattr(f, name, full)
        f._n, f._npool, f._D, f.step_count, f._rr = n, npool, D, steps, rr
        f._slot = {int(i): k for k, i in enumerate(f._ids[:n])}
        slots = np.asarray(d["link_slots"], dtype=np.int64)
        f._lnk = np.zeros((cap, 3, 2))
        f._lnk[slots] = np.asarray(d["link_blocks"], dtype=float).reshape(-1, 3, 2)
        f._act = {int(t) for t in slots}
        f._posmap = np.full(cap + 1, -1, dtype=np.int64)
        f._free = [int(v) for v in d["free"]]
        f._Oxx = np.asarray(d["Oxx"], dtype=float).copy()
        f._xi_x = np.asarray(d["xi_x"], dtype=float).copy()
        f._mu_x = np.asarray(d["mu_x"], dtype=float).copy()
        return f

    # ------------------------------------------------------------------ queries
    @property
    def n_landmarks(self) -> int:
        return self._n

    @property
    def ids(self) -> list[int]:
        return self._ids[: self._n].tolist()

    @property
    def active_ids(self) -> list[int]:
        return sorted(int(self._ids[s]) for s in self._act)

    @property
    def _Oxm(self) -> dict[int, np.ndarray]:
        """The robot-landmark links of the active set: {slot: Omega[x, m_slot] (3x2 view)}."""
        return {t: self._lnk[t] for t in sorted(self._act)}

    @property
    def pose(self) -> np.ndarray:
        return self._mu_x.copy()

    def has(self, landmark_id: int) -> bool:
        return int(landmark_id) in self._slot

    def mean(self) -> np.ndarray:
        """The current (approximate) mean mu, full state vector (3 + 2N)."""
        return np.concatenate([self._mu_x, self._mu_m[: self._n].ravel()])

    def landmark_mean(self, landmark_id: int) -> np.ndarray:
        return self._mu_m[self._slot[int(landmark_id)]].copy()

    def information(self) -> tuple[sp.csr_matrix, np.ndarray]:
        """(Omega, xi) over the full state, Omega as a scipy.sparse CSR matrix."""
        return self._assemble(), np.concatenate([self._xi_x, self._xi_m[: self._n].ravel()])

    def exact_mean(self) -> np.ndarray:
        """mu = Omega^-1 xi by a sparse LU solve (SuperLU with COLAMD ordering)."""
        Omega, xi = self.information()
        return spla.splu(Omega.tocsc()).solve(xi)

    def covariance(self) -> np.ndarray:
        """Dense Sigma = Omega^-1 (for tests and small maps)."""
        return np.linalg.inv(self._assemble().toarray())

    def marginals(self, landmark_ids: Iterable[int] | None = None) -> tuple[np.ndarray, dict[int, np.ndarray]]:
        """Marginal covariances of the robot (3x3) and of the given (default: all) landmarks (2x2).

        Sparse solves with the needed unit columns; cost grows with the map, so callers
        run it at the map publishing rate, not per step.
        """
        ids = self.ids if landmark_ids is None else [int(i) for i in landmark_ids]
        Omega, _ = self.information()
        lu = spla.splu(Omega.tocsc())
        n = Omega.shape[0]
        cols = [0, 1, 2]
        for i in ids:
            s = self._slot[i]
            cols += [3 + 2 * s, 4 + 2 * s]
        E = np.zeros((n, len(cols)))
        E[cols, np.arange(len(cols))] = 1.0
        X = lu.solve(E)
        Sxx = X[[0, 1, 2]][:, [0, 1, 2]]
        out = {}
        for k, i in enumerate(ids):
            r = [cols[3 + 2 * k], cols[4 + 2 * k]]
            c = [3 + 2 * k, 4 + 2 * k]
            out[i] = 0.5 * (X[np.ix_(r, c)] + X[np.ix_(r, c)].T)
        return 0.5 * (Sxx + Sxx.T), out

    def nnz_blocks(self) -> int:
        """Number of stored nonzero blocks (robot, robot links, diagonals, landmark links)."""
        return 1 + len(self._act) + self._n + (self._npool - len(self._free))

    def state_bytes(self) -> int:
        """Bytes held by the filter's arrays (what grows with the map)."""
        arrays = [self._ids, self._diag, self._xi_m, self._mu_m, self._seen, self._pool, self._adj, self._adjb,
                  self._deg, self._lnk, self._posmap]
        return int(sum(a.nbytes for a in arrays) + len(self._slot) * 100)

    # ----------------------------------------------------------- public updates
    def step(self, u: Sequence[float], dt: float, z: Sequence[tuple[int, float, float]] = ()) -> None:
        """One filter cycle (Table 12.1): motion, measurement, state recovery, sparsification.

        With the default "block" recovery the whole cycle runs on one dense local block
        over {x} + active + observed landmarks, gathered once and written back once: the
        motion update leaves rows without a robot link unchanged, so running it on that
        superset of {x} + active is exactly Table 12.2. The block is laid out as
        [x, m0, the other landmarks], m0 being the landmarks that sparsification will
        deactivate (known before the step: the least recently observed, never one observed
        now unless more than ``max_active`` are), so every sub-block is a slice.
        On any error the state is unchanged.
        """
        z = models.check_measurements(z)
        v, w, dt = models.check_control(u, dt)
        cfg = self.config
        periodic = bool(cfg.exact_every) and (self.step_count + 1) % cfg.exact_every == 0
        if cfg.recovery != "block" or periodic:
            self.motion_update((v, w), dt)
            self.measurement_update(z)
            self.recover()
            self.sparsify()
            self.step_count += 1
            return
        n_before = self._n
        slot = self._slot
        try:
            for j, _, _ in z:
                if j not in slot:
                    self._add_landmark(j)  # mean set after the motion update
            obs = [slot[j] for j, _, _ in z]
            A = self._act.union(obs)
            m0 = self._choose_m0(A, obs)
            order = m0 + sorted(A.difference(m0)) if m0 else sorted(A)
            if self._compiled and not self._free:
                return self._step_compiled(z, obs, order, m0, v, w, dt, n_before)
            Om, xi, mu, nbh = self._gather(order)
            if dt > 0.0:
                delta, _, V = models.motion(self._mu_x, (v, w), dt)
                Om, xi, mu = _motion_local(Om, xi, mu, delta, self._R(V, (v, w), dt))
            if z:
                where = {t: q for q, t in enumerate(order)}
                q = np.array([where[t] for t in obs], dtype=np.int64)
                r = np.array([zz[1] for zz in z])
                phi = np.array([zz[2] for zz in z])
                if len(slot) > n_before:  # new: inverse model at the motion-updated pose (zero information so far)
                    x, y, th = mu[:3].tolist()
                    for (_, rk, pk), t in zip(z, obs):
                        if t >= n_before:
                            a = 3 + 2 * where[t]
                            mu[a] = x + rk * math.cos(pk + th)
                            mu[a + 1] = y + rk * math.sin(pk + th)
                Om, xi = _measure_local(Om, xi, mu, r, phi, q, self._Qinv, self._QinvT)
            # operation count of this step: the local block's variables and the links leaving it
            self.last_step_touched = (len(Om), nbh[6])
            # Table 12.5 (block form): mu_B = Omega_BB^-1 (xi_B - Omega_B,out mu_out)
            rhs = xi.copy()
            rhs[3:] -= nbh[5]
            mu = _solve(Om, rhs)
            if m0:
                Om, xi = _sparsify_local(Om, xi, mu, len(m0))
        except Exception:
            self._rollback(n_before)
            raise
        if obs:
            self._seen[obs] = self.step_count + 1
        self._act.update(obs)
        self._act.difference_update(m0)
        self._scatter(Om, xi, nbh, len(m0))
        self._mu_x = mu[:3].copy()
        if order:
            self._mu_m[nbh[0]] = mu[3:].reshape(-1, 2)
        self.last_motion = (v, w, dt)
        self._recover_passive(cfg.passive_per_step)
        self.step_count += 1

    def _step_compiled(self, z, obs, order, m0, v, w, dt, n_before) -> None:
        """The rest of ``step`` with the compiled kernels (robot_agent.seif_kernels): the same
        computations, in the same order, as the numpy code above (tests compare the two)."""
        try:
            sl = np.array(order, dtype=np.int64)
            Om, xi, mu, outside, known, n_out = _K.gather(
                sl, self._adj, self._adjb, self._deg, self._pool, self._diag, self._lnk, self._xi_m, self._mu_m,
                self._Oxx, self._xi_x, self._mu_x, self._posmap)
            if dt > 0.0:
                delta, _, V = models.motion(self._mu_x, (v, w), dt)
                Om, xi, mu = _K.motion(Om, xi, mu, delta, self._R(V, (v, w), dt))
            if z:
                where = {t: q for q, t in enumerate(order)}
                if len(self._slot) > n_before:  # new: inverse model at the motion-updated pose
                    x, y, th = mu[:3].tolist()
                    for (_, rk, pk), t in zip(z, obs):
                        if t >= n_before:
                            a = 3 + 2 * where[t]
                            mu[a] = x + rk * math.cos(pk + th)
                            mu[a + 1] = y + rk * math.sin(pk + th)
                q = np.array([where[t] for t in obs], dtype=np.int64)
                r = np.array([zz[1] for zz in z])
                phi = np.array([zz[2] for zz in z])
                Om, xi, ok = _K.measure(Om, xi, mu, r, phi, q, self._Qinv)
                if not ok:
                    raise ValueError("landmark coincides with the robot position: bearing undefined")
            self.last_step_touched = (len(Om), n_out)
            mu = _K.recover(Om, xi, outside)
            if m0:
                Om, xi = _K.sparsify(Om, xi, mu, len(m0))
        except Exception:
            self._rollback(n_before)
            raise
        if obs:
            self._seen[obs] = self.step_count + 1
        self._act.update(obs)
        self._act.difference_update(m0)
        n_new, deg_max = _K.count_new_links(sl, Om, known, self._deg)
        self._reserve_links(n_new, deg_max)
        self._npool = _K.scatter(sl, Om, xi, known, len(m0), self._Oxx, self._xi_x, self._diag, self._xi_m,
                                 self._lnk, self._pool, self._npool, self._adj, self._adjb, self._deg)
        self._mu_x = mu[:3].copy()
        if order:
            self._mu_m[sl] = mu[3:].reshape(-1, 2)
        self.last_motion = (v, w, dt)
        self._recover_passive(self.config.passive_per_step)
        self.step_count += 1

    def motion_update(self, u: Sequence[float], dt: float) -> None:
        """Table 12.2 (corrected): constant time, touches only {x} and the active landmarks."""
        v, w, dt = models.check_control(u, dt)
        if dt == 0.0:
            return
        Om, xi, mu, nbh = self._gather(sorted(self._act))
        delta, _, V = models.motion(self._mu_x, (v, w), dt)
        Om, xi, mu = _motion_local(Om, xi, mu, delta, self._R(V, (v, w), dt))
        self._scatter(Om, xi, nbh)
        self._mu_x = mu[:3].copy()
        self.last_motion = (v, w, dt)

    def measurement_update(self, z: Sequence[tuple[int, float, float]]) -> None:
        """Table 12.3 (corrected): range-bearing measurements of known landmarks, batch-linearised."""
        z = models.check_measurements(z)
        if not z:
            return
        n_before = self._n
        for j, r, phi in z:
            if j not in self._slot:
                # a new landmark: inverse model, zero information (seif.md section 3)
                self._add_landmark(j, models.inverse_observe(self._mu_x, (r, phi)))
        obs = [self._slot[j] for j, _, _ in z]
        A = sorted(self._act.union(obs))
        try:
            Om, xi, mu, nbh = self._gather(A)
            where = {t: q for q, t in enumerate(A)}
            q = np.array([where[t] for t in obs], dtype=np.int64)
            r = np.array([zz[1] for zz in z])
            phi = np.array([zz[2] for zz in z])
            Om, xi = _measure_local(Om, xi, mu, r, phi, q, self._Qinv, self._QinvT)
        except Exception:
            self._rollback(n_before)
            raise
        self._seen[obs] = self.step_count + 1  # observed now: the most recent
        self._act.update(obs)  # observed landmarks become active
        self._scatter(Om, xi, nbh)

    def sparsify(self) -> None:
        """Table 12.4 (corrected): keep at most ``max_active`` landmarks linked to the robot."""
        m0 = self._choose_m0(self._act, ())
        if not m0:
            return
        order = m0 + sorted(self._act.difference(m0))
        Om, xi, mu, nbh = self._gather(order)
        Om, xi = _sparsify_local(Om, xi, mu, len(m0))
        self._act.difference_update(m0)
        self._scatter(Om, xi, nbh, len(m0))

    def recover(self) -> None:
        """Table 12.5, amortized state recovery, with the configured strategy."""
        cfg = self.config
        if cfg.recovery == "exact" or (cfg.exact_every and (self.step_count + 1) % cfg.exact_every == 0):
            self._set_mean(self.exact_mean())
            return
        if self._n == 0:
            self._recover_robot()
            return
        active = sorted(self._act)
        if cfg.recovery == "block":
            self._recover_block(active)
            self._recover_passive(cfg.passive_per_step)
        elif cfg.recovery == "gauss_seidel":
            for _ in range(cfg.sweeps):
                for t in active:
                    self._recover_landmark(t)
                self._recover_passive(cfg.passive_per_step)
                self._recover_robot()
        elif cfg.recovery == "cg":
            Omega, xi = self.information()
            x, _ = spla.cg(Omega, xi, x0=self.mean(), maxiter=cfg.sweeps, rtol=1e-12)
            self._set_mean(x)

    # ------------------------------------------------------------- internals
    def _R(self, V: np.ndarray, u, dt) -> np.ndarray:
        """Motion noise R = V M V^T (or the fixed R); ``V`` from models.motion at the current pose."""
        if self.R_fixed is not None:
            self.last_R = self.R_fixed
            return self.R_fixed
        c = self.config
        self.last_R = models.motion_noise(V, u, c.motion_alphas, c.motion_floor, c.motion_noise, dt, c.odom_rate_hz)
        return self.last_R

    def _choose_m0(self, active, keep) -> list[int]:
        """The landmarks to deactivate: the least recently observed beyond max_active."""
        k = self.config.max_active
        if k is None or len(active) <= k:
            return []
        keep = set(keep)
        seen = self._seen.item
        order = sorted(active, key=lambda t: (t in keep, seen(t), t))
        return order[: len(active) - k]

    def _rollback(self, n_before: int) -> None:
        for t in range(n_before, self._n):
            self._slot.pop(int(self._ids[t]), None)
            self._act.discard(t)
        self._n = n_before

    def _set_mean(self, mu: np.ndarray) -> None:
        self._mu_x = np.array(mu[:3], dtype=float)
        self._mu_m[: self._n] = np.asarray(mu[3:], dtype=float).reshape(-1, 2)

    def _row_times_mu(self, s: int) -> np.ndarray:
        """sum_{j != s} Omega[s, j] mu_j over landmark neighbours j."""
        d = self._deg[s]
        if d == 0:
            return np.zeros(2)
        nb = self._adj[s, :d]
        blk = self._pool[self._adjb[s, :d]]
        # blocks are stored as Omega[min, max]; transpose where s is the larger slot
        blk = np.where((nb < s)[:, None, None], blk.transpose(0, 2, 1), blk)
        return np.einsum("kab,kb->a", blk, self._mu_m[nb])

    def _recover_landmark(self, s: int) -> None:
        # mu_i = Omega_ii^-1 (xi_i - sum_{j != i} Omega_ij mu_j)   (Table 12.5 line 4, E6)
        r = self._row_times_mu(s)
        if s in self._act:
            r = r + self._lnk[s].T @ self._mu_x
        self._mu_m[s] = np.linalg.solve(self._diag[s], self._xi_m[s] - r)

    def _recover_robot(self) -> None:
        act = np.array(sorted(self._act), dtype=np.int64)
        r = np.einsum("kab,kb->a", self._lnk[act], self._mu_m[act]) if len(act) else np.zeros(3)
        self._mu_x = np.linalg.solve(self._Oxx, self._xi_x - r)

    def _recover_passive(self, count: int) -> None:
        """Refresh ``count`` passive landmarks, consecutive in round-robin slot order, by one
        exact block solve given all other variables (block Gauss-Seidel). Slots are in order
        of first sight, so a chunk is a stretch of map: chains converge far faster than with
        single-landmark updates. Passive landmarks have no robot link: the block is theirs alone."""
        n = self._n
        if count <= 0 or n == 0:
            return
        act = self._act
        chunk: list[int] = []
        rr = self._rr
        for _ in range(n):
            if len(chunk) >= count:
                break
            t = rr % n
            rr += 1
            if t not in act:
                chunk.append(t)
        self._rr = rr
        if not chunk:
            return
        chunk.sort()
        if self._compiled:
            _K.recover_passive(np.array(chunk, dtype=np.int64), self._adj, self._adjb, self._deg, self._pool,
                               self._diag, self._xi_m, self._mu_m, self._posmap)
            return
        c = len(chunk)
        sl, k, kk, blocks, _, outside, _ = self._neighbourhood(np.array(chunk, dtype=np.int64))
        M = np.zeros((2 * c, 2 * c))
        B = M.reshape(c, 2, c, 2).swapaxes(1, 2)   # view: B[p, q] = Omega[chunk p, chunk q]
        ar = np.arange(c)
        B[ar, ar] = self._diag[sl]
        B[k, kk] = blocks
        rhs = self._xi_m[sl].ravel() - outside
        self._mu_m[sl] = _solve(M, rhs).reshape(c, 2)

    def _recover_block(self, active: list[int]) -> None:
        """Exact solve of {x} + active given the other landmarks at their current estimates."""
        Om, xi, _, nbh = self._gather(active)
        rhs = xi.copy()
        rhs[3:] -= nbh[5]
        mu_B = _solve(Om, rhs)
        self._mu_x = mu_B[:3].copy()
        if active:
            self._mu_m[nbh[0]] = mu_B[3:].reshape(-1, 2)

    # ------------------------------------------------------------ sparse storage
    def _add_landmark(self, landmark_id: int, m=(0.0, 0.0)) -> None:
        if self._n + 1 >= len(self._ids):  # the last row stays free: zero sentinel for padding reads
            self._grow_landmarks()
        s = self._n
        self._n += 1
        self._ids[s] = landmark_id
        self._slot[int(landmark_id)] = s
        self._diag[s] = 0.0
        self._xi_m[s] = 0.0
        self._mu_m[s] = m
        self._seen[s] = 0
        self._deg[s] = 0
        self._lnk[s] = 0.0

    def _grow_landmarks(self) -> None:
        cap = len(self._ids) + len(self._ids) // 2  # 1.5x: bounded slack per landmark

        def grow(a, fill=0):
            b = np.full((cap,) + a.shape[1:], fill, dtype=a.dtype)
            b[: len(a)] = a
            return b

        self._ids, self._diag, self._xi_m = grow(self._ids), grow(self._diag), grow(self._xi_m)
        self._mu_m, self._seen, self._deg = grow(self._mu_m), grow(self._seen), grow(self._deg)
        self._adj, self._adjb = grow(self._adj, -1), grow(self._adjb, -1)
        self._lnk = grow(self._lnk)
        self._posmap = np.full(cap + 1, -1, dtype=np.int64)

    def _reserve_links(self, fresh: int, degree: int) -> None:
        """Room for ``fresh`` more pool blocks and a degree of ``degree`` in the adjacency table."""
        if self._npool + fresh > len(self._pool):
            pool = np.zeros((max(len(self._pool) + len(self._pool) // 2, self._npool + fresh), 2, 2))
            pool[: self._npool] = self._pool[: self._npool]
            self._pool = pool
        if degree > self._D:
            D = 8 * ((degree + 7) // 8)  # the table is as wide as the largest degree: grow it gently
            for name in ("_adj", "_adjb"):
                old = getattr(self, name)
                new = np.full((old.shape[0], D), -1, dtype=np.int32)
                new[:, : old.shape[1]] = old
                setattr(self, name, new)
            self._D = D

    def _new_blocks(self, blocks: np.ndarray) -> np.ndarray:
        """Pool indices for new link blocks (free ones first), the blocks stored there."""
        m = len(blocks)
        take = min(m, len(self._free))
        b = np.empty(m, dtype=np.int64)
        for k in range(take):  # (the free list is only ever filled by a checkpoint's "free")
            b[k] = self._free.pop()
        fresh = m - take
        self._reserve_links(fresh, 0)
        b[take:] = np.arange(self._npool, self._npool + fresh)
        self._npool += fresh
        self._pool[b] = blocks
        return b

    def _link_pattern(self, sl: np.ndarray, p: np.ndarray, q: np.ndarray, b: np.ndarray) -> None:
        """Adjacency entries for new links between block positions p and q (pool indices b):
        each slot's new neighbours go to its next free columns, in position order."""
        s = len(sl)
        C = np.zeros((s, s), dtype=bool)
        C[p, q] = True
        C[q, p] = True
        Bm = np.zeros((s, s), dtype=np.int32)
        Bm[p, q] = b
        Bm[q, p] = b
        add = C.sum(axis=1)
        rank = np.cumsum(C, axis=1) - 1
        rr, cc = np.nonzero(C)                  # row-major: each row's entries in column order
        ends = sl[rr]
        col = self._deg[ends] + rank[rr, cc]
        self._reserve_links(0, int((self._deg[sl] + add).max()))
        self._adj[ends, col] = sl[cc]
        self._adjb[ends, col] = Bm[rr, cc]
        self._deg[sl] += add.astype(np.int32)

    def _neighbourhood(self, sl: np.ndarray):
        """The landmark links of the slots ``sl`` (distinct), split at the block's boundary.

        Returns (sl, k, kk, blocks, b, outside, n_out): every stored link between two slots
        of ``sl`` once per direction, as positions k, kk in ``sl`` with blocks[i] =
        Omega[sl[k[i]], sl[kk[i]]] and b[i] its pool index; outside = Omega[sl, out] mu_out
        (flattened, 2 per slot) over the links leaving the block, n_out their number.
        """
        pm = self._posmap
        pm[sl] = np.arange(len(sl))
        nb = self._adj[sl]                         # (s, D) neighbour slots, -1 padded
        kk = pm[nb]                                # their positions in sl; -1 outside or padding
        pm[sl] = -1                                # (index -1 reads the last entry, always -1)
        bidx = self._adjb[sl]
        P = self._pool[bidx]                       # (s, D, 2, 2) stored as Omega[min, max]
        flip = nb < sl[:, None]                    # Omega[sl, nb] is the stored block transposed
        inside = kk >= 0
        mu_nb = self._mu_m[nb]                     # padding reads the last row: a zero sentinel
        mu_nb[inside] = 0.0
        # outside = sum over links leaving the block of Omega[sl, nb] mu_nb, elementwise on (s, D)
        m0, m1 = mu_nb[:, :, 0], mu_nb[:, :, 1]
        p01, p10 = P[:, :, 0, 1], P[:, :, 1, 0]
        outside = np.empty((len(sl), 2))
        outside[:, 0] = (P[:, :, 0, 0] * m0 + np.where(flip, p10, p01) * m1).sum(axis=1)
        outside[:, 1] = (np.where(flip, p01, p10) * m0 + P[:, :, 1, 1] * m1).sum(axis=1)
        k = np.nonzero(inside)[0]
        blocks = P[inside]
        f = flip[inside]
        blocks[f] = blocks[f].swapaxes(1, 2)
        return sl, k, kk[inside], blocks, bidx[inside], outside.ravel(), int(self._deg[sl].sum()) - len(k)

    def _gather(self, slots: list[int]):
        """Dense (Omega, xi, mu) over {x} + ``slots`` (in that order), and the slots' neighbourhood."""
        s = len(slots)
        n = 3 + 2 * s
        Om = np.zeros((n, n))
        xi = np.empty(n)
        mu = np.empty(n)
        Om[:3, :3] = self._Oxx
        xi[:3] = self._xi_x
        mu[:3] = self._mu_x
        if not s:
            e = np.zeros(0, dtype=np.int64)
            return Om, xi, mu, (e, e, e, np.zeros((0, 2, 2)), e, np.zeros(0), 0)
        nbh = self._neighbourhood(np.array(slots, dtype=np.int64))
        sl, k, kk, blocks = nbh[:4]
        xi[3:] = self._xi_m[sl].ravel()
        mu[3:] = self._mu_m[sl].ravel()
        B = Om[3:, 3:].reshape(s, 2, s, 2).swapaxes(1, 2)  # view: B[p, q] = Omega[slot p, slot q]
        ar = np.arange(s)
        B[ar, ar] = self._diag[sl]
        B[k, kk] = blocks
        Om[:3, 3:] = self._lnk[sl].transpose(1, 0, 2).reshape(3, 2 * s)
        Om[3:, :3] = Om[:3, 3:].T
        return Om, xi, mu, nbh

    def _scatter(self, Om: np.ndarray, xi: np.ndarray, nbh, unlink: int = 0) -> None:
        """Write a local dense (Omega, xi) back over the block ``_gather`` returned with ``nbh``.

        The robot links of the first ``unlink`` landmarks are dropped (exactly zero after
        sparsification); new nonzero landmark links are stored."""
        self._Oxx = Om[:3, :3].copy()
        self._xi_x = xi[:3].copy()
        sl, k, kk, _, b, _, _ = nbh
        s = len(sl)
        if not s:
            return
        B = Om[3:, 3:].reshape(s, 2, s, 2).swapaxes(1, 2)
        ar = np.arange(s)
        self._diag[sl] = B[ar, ar]
        self._xi_m[sl] = xi[3:].reshape(s, 2)
        lnk = Om[:3, 3:].reshape(3, s, 2).transpose(1, 0, 2)
        self._lnk[sl] = lnk
        if unlink:
            self._lnk[sl[:unlink]] = 0.0
        # stored links: Omega[min, max], written from the entry whose row is the smaller slot
        own = sl[k] < sl[kk]
        self._pool[b[own]] = B[k[own], kk[own]]
        # new links: nonzero blocks between slots not linked yet, one per pair (row = smaller slot)
        cand = (B != 0.0).any(axis=(2, 3))
        cand[k, kk] = False
        cand &= sl[:, None] < sl[None, :]
        p, q = np.nonzero(cand)
        if len(p):
            self._link_pattern(sl, p, q, self._new_blocks(B[p, q]))

    def _assemble(self) -> sp.csr_matrix:
        n = 3 + 2 * self._n
        N = self._n
        rows: list[np.ndarray] = []
        cols: list[np.ndarray] = []
        vals: list[np.ndarray] = []
        r3, c3 = np.meshgrid(np.arange(3), np.arange(3), indexing="ij")
        rows.append(r3.ravel())
        cols.append(c3.ravel())
        vals.append(self._Oxx.ravel())
        r2, c2 = np.meshgrid(np.arange(2), np.arange(2), indexing="ij")
        r2, c2 = r2.ravel(), c2.ravel()
        if N:
            base = 3 + 2 * np.arange(N)
            rows.append((base[:, None] + r2[None, :]).ravel())
            cols.append((base[:, None] + c2[None, :]).ravel())
            vals.append(self._diag[:N].reshape(-1, 4).ravel())
        act = np.array(sorted(self._act), dtype=np.int64)
        if len(act):
            rx, cx = np.meshgrid(np.arange(3), np.arange(2), indexing="ij")
            a = 3 + 2 * act
            lr = np.broadcast_to(rx.ravel(), (len(act), 6)).ravel()
            lc = (a[:, None] + cx.ravel()[None, :]).ravel()
            lv = self._lnk[act].reshape(-1)
            rows += [lr, lc]
            cols += [lc, lr]
            vals += [lv, lv]
        # each landmark link once, from the smaller slot's adjacency row
        if N:
            nb = self._adj[:N]
            s_of, c_of = np.nonzero(nb > np.arange(N)[:, None])
            if len(s_of):
                blk = self._pool[self._adjb[:N][s_of, c_of]].reshape(-1, 4)  # Omega[s, nb]
                a = 3 + 2 * s_of
                c = 3 + 2 * nb[s_of, c_of].astype(np.int64)
                ra = (a[:, None] + r2[None, :]).ravel()
                cc = (c[:, None] + c2[None, :]).ravel()
                rows += [ra, cc]
                cols += [cc, ra]
                vals += [blk.ravel(), blk.ravel()]
        M = sp.coo_matrix(
            (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)
        ).tocsr()
        return M


# ---------------------------------------------------------------------------------------
# The tables on a dense local block (robot first, then 2 entries per landmark). Pure.


def _solve(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """A^-1 b for a small dense A by LAPACK gesv (the LU that np.linalg.solve uses, called directly)."""
    lu, piv, x, info = _dgesv(A, b)
    if info != 0:
        raise np.linalg.LinAlgError("singular matrix in a local SEIF block")
    return x


def _motion_local(Om: np.ndarray, xi: np.ndarray, mu: np.ndarray, delta: np.ndarray, R: np.ndarray):
    """Table 12.2 on the local block {x} + (landmarks); returns (Omega_bar, xi_bar, mu_bar).

    ``delta`` is the pose increment of the velocity model, R the motion noise."""
    dx, dy = float(delta[0]), float(delta[1])
    # lines 5-6 (E1): Psi_x = G_x^-1 - I. G_x = I + [[0,0,-dy],[0,0,dx],[0,0,0]] is unit upper
    # triangular, so G_x^-1 - I = [[0,0,dy],[0,0,-dx],[0,0,0]] = p e_theta^T exactly, p = (dy, -dx, 0).
    # Omega Psi has one nonzero column (theta): g = Omega p.
    g = Om[:, 0] * dy - Om[:, 1] * dx
    # line 7: lambda = Psi^T Omega + Omega Psi + Psi^T Omega Psi
    #                = e_th g^T + g e_th^T + (p^T Omega p) e_th e_th^T,  p^T Omega p = p . g
    c = dy * float(g[0]) - dx * float(g[1])
    # line 8: Phi = Omega + lambda (only row and column theta change)
    Phi = Om.copy()
    Phi[:, 2] += g
    Phi[2, :] += g
    Phi[2, 2] += c
    # line 9: kappa = Phi F_x^T (R^-1 + F_x Phi F_x^T)^-1 F_x Phi, Woodbury form for singular R:
    #         kappa = Phi_x R (I + Phi_xx R)^-1 Phi_x^T
    Phi_x = Phi[:, :3]
    K = Phi_x @ (R @ _solve(_EYE3 + Phi_x[:3] @ R, _EYE3))   # (n, 3): Phi_x R (I + Phi_xx R)^-1
    kappa = K @ Phi_x.T
    # line 10: Omega_bar = Phi - kappa, symmetrised (seif.md section 2)
    Om_bar = Phi - kappa
    Om_bar += Om_bar.T
    Om_bar *= 0.5
    # line 11: xi_bar = xi + (lambda - kappa) mu + Omega_bar F_x^T delta
    lam_mu = g * mu[2]
    lam_mu[2] += g @ mu + c * mu[2]
    xi_bar = xi + lam_mu - K @ (Phi_x.T @ mu) + Om_bar[:, :3] @ delta
    # line 12: mu_bar = mu + F_x^T delta; a heading wrap moves xi along Omega_bar[:, theta]
    mu_bar = mu.copy()
    mu_bar[:3] += delta
    th = wrap_angle(mu_bar[2])
    if th != mu_bar[2]:
        xi_bar += Om_bar[:, 2] * (th - mu_bar[2])
        mu_bar[2] = th
    return Om_bar, xi_bar, mu_bar


def _measure_local(Om: np.ndarray, xi: np.ndarray, mu: np.ndarray, r: np.ndarray, phi: np.ndarray,
                   q: np.ndarray, Qinv: np.ndarray, QinvT: np.ndarray):
    """Table 12.3 on the local block: the measurements (r, phi) of the landmarks at block
    positions ``q`` (distinct), all linearised at the same mu, stacked into one update."""
    m = len(q)
    n = len(mu)
    s = (n - 3) // 2
    M = mu[3:].reshape(s, 2)[q]
    dx = M[:, 0] - mu[0]
    dy = M[:, 1] - mu[1]
    qq = dx * dx + dy * dy
    if (qq < 1e-12).any():
        raise ValueError("landmark coincides with the robot position: bearing undefined")
    sq = np.sqrt(qq)
    # Table 10.1 lines 14-16 (E2): z_hat = (sqrt(q), atan2(dy, dx) - theta),
    # H_x = [[-dx/sq, -dy/sq, 0], [dy/q, -dx/q, -1]], H_m = [[dx/sq, dy/sq], [-dy/q, dx/q]] = -H_x[:, :2]
    H = np.zeros((m, 2, n))
    H[:, 0, 0] = -dx / sq
    H[:, 0, 1] = -dy / sq
    H[:, 1, 0] = dy / qq
    H[:, 1, 1] = -dx / qq
    H[:, 1, 2] = -1.0
    H[:, :, 3:].reshape(m, 2, s, 2)[np.arange(m), :, q, :] = -H[:, :, :2]
    # innovation, bearing wrapped to [-pi, pi)
    nu = np.empty((m, 2))
    nu[:, 0] = r - sq
    nu[:, 1] = wrap_angle(phi - wrap_angle(np.arctan2(dy, dx) - mu[2]))
    Hf = H.reshape(2 * m, n)
    # line 15: xi += H^T Q^-1 (z - z_hat + H mu)   (E3: "+ H mu")
    e = (nu + (Hf @ mu).reshape(m, 2)) @ QinvT
    xi = xi + Hf.T @ e.ravel()
    # line 16: Omega += H^T Q^-1 H (on the (x, m_j) blocks, through the zeros of H)
    Om = Om + Hf.T @ (Qinv @ H).reshape(2 * m, n)
    Om += Om.T
    Om *= 0.5
    return Om, xi


def _schur(A: np.ndarray, a: int, b: int) -> np.ndarray:
    """M_S(A) = A[:, S] A[S, S]^-1 A[S, :] for the contiguous S = a:b (seif.md section 0)."""
    return A[:, a:b] @ _solve(A[a:b, a:b], A[a:b, :])


def _sparsify_local(Om: np.ndarray, xi: np.ndarray, mu: np.ndarray, k0: int):
    """Table 12.4 on the local block {x, m0, m+}, laid out with m0 (``k0`` landmarks) right
    after x. Returns (Omega~, xi~)."""
    e = 3 + 2 * k0
    # Omega^0 = Omega restricted to {x, m+, m0} (E5): the local block itself, so
    # Omega~ = Omega - M_{m0}(Omega^0) + M_{x,m0}(Omega^0) - M_x(Omega)
    Om_t = Om - _schur(Om, 3, e) + _schur(Om, 0, e) - _schur(Om, 0, 3)
    Om_t[:3, 3:e] = 0.0  # exactly zero in exact arithmetic (seif.md section 4)
    Om_t[3:e, :3] = 0.0
    Om_t += Om_t.T
    Om_t *= 0.5
    # xi~ = xi + (Omega~ - Omega) mu   (E4)
    return Om_t, xi + (Om_t - Om) @ mu
