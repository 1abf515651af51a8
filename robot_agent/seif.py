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

Storage is genuinely sparse and O(N): the robot block, the robot-landmark links of the
(at most max_active + observed) active landmarks, the landmark diagonal blocks in one
(N, 2, 2) array, and every landmark-landmark link as one 2x2 block in a pool with an
adjacency table. One step touches only the robot, the active landmarks, the landmarks
observed and, for recovery, their neighbours: its cost does not grow with N.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from fleetlib.constants import MOTION_NOISE_MODELS, RECOVERY_STRATEGIES
from fleetlib.se2 import wrap_angle

from . import models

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
        capacity: int = 4,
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
        self.Q = models.check_noise(np.diag([0.05**2, 0.02**2]) if Q is None else Q, 2, "Q")
        self._Qinv = np.linalg.inv(self.Q)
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
        # robot-landmark links: slot -> 3x2 block Omega[x, m_slot] (the active set)
        self._Oxm: dict[int, np.ndarray] = {}
        # landmark-landmark links: 2x2 blocks Omega[i, j] with i < j in a pool; adjacency table
        self._pool = np.zeros((2 * cap, 2, 2))
        self._npool = 0
        self._free: list[int] = []
        self._D = 8
        self._adj = np.full((cap, self._D), -1, dtype=np.int32)   # neighbour slot
        self._adjb = np.full((cap, self._D), -1, dtype=np.int32)  # pool index of the block
        self._deg = np.zeros(cap, dtype=np.int32)
        self.step_count = 0
        self.last_step_touched = (3, 0)
        self._last_outside_links = 0
        self._rr = 0  # round-robin cursor over passive landmarks
        self.last_motion = (0.0, 0.0, 0.0)

    # ------------------------------------------------------------- persistence
    _ARRAYS = ("_ids", "_diag", "_xi_m", "_mu_m", "_seen", "_pool", "_adj", "_adjb", "_deg")

    def state_dict(self) -> dict[str, np.ndarray]:
        """Everything needed to rebuild this filter exactly (for checkpoints)."""
        n, npool = self._n, self._npool
        d = {name: getattr(self, name) for name in self._ARRAYS}
        out = {k: (v[:npool] if k == "_pool" else v[:n]).copy() for k, v in d.items()}
        links = sorted(self._Oxm)
        out.update(
            Oxx=self._Oxx.copy(), xi_x=self._xi_x.copy(), mu_x=self._mu_x.copy(), Q=self.Q.copy(),
            R_fixed=np.zeros((0, 0)) if self.R_fixed is None else self.R_fixed.copy(),
            link_slots=np.asarray(links, dtype=np.int64),
            link_blocks=np.array([self._Oxm[t] for t in links]).reshape(-1, 3, 2),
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
        f._Oxm = {int(t): np.asarray(b, dtype=float).copy() for t, b in zip(d["link_slots"], d["link_blocks"])}
        f._free = [int(v) for v in d["free"]]
        f._Oxx = np.asarray(d["Oxx"], dtype=float).copy()
        f._xi_x = np.asarray(d["xi_x"], dtype=float).copy()
        f._mu_x = np.asarray(d["mu_x"], dtype=float).copy()
        f._posmap = None
        return f

    # ------------------------------------------------------------------ queries
    @property
    def n_landmarks(self) -> int:
        return self._n

    @property
    def ids(self) -> list[int]:
        return [int(i) for i in self._ids[: self._n]]

    @property
    def active_ids(self) -> list[int]:
        return sorted(int(self._ids[s]) for s in self._Oxm)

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
        return 1 + len(self._Oxm) + self._n + (self._npool - len(self._free))

    def state_bytes(self) -> int:
        """Bytes held by the filter's arrays (what grows with the map)."""
        arrays = [self._ids, self._diag, self._xi_m, self._mu_m, self._seen, self._pool, self._adj, self._adjb, self._deg]
        return int(sum(a.nbytes for a in arrays) + len(self._Oxm) * (24 + 48) + len(self._slot) * 100)

    # ----------------------------------------------------------- public updates
    def step(self, u: Sequence[float], dt: float, z: Sequence[tuple[int, float, float]] = ()) -> None:
        """One filter cycle (Table 12.1): motion, measurement, state recovery, sparsification.

        With the default "block" recovery the whole cycle runs on one dense local block
        over {x} + active + observed landmarks, gathered once and written back once: the
        motion update leaves rows without a robot link unchanged, so running it on that
        superset of {x} + active is exactly Table 12.2. On any error the state is unchanged.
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
        try:
            for j, _, _ in z:
                if j not in self._slot:
                    self._add_landmark(j, np.zeros(2))  # mean set after the motion update
            active = self._active_slots()
            obs = [self._slot[j] for j, _, _ in z]
            A = sorted(set(active) | set(obs))
            L = self._local_slots(A)
            Om, xi, mu = self._gather(L)
            pos = {t: 3 + 2 * q for q, t in enumerate(A)}
            if dt > 0.0:
                Om, xi, mu = _motion_local(Om, xi, mu, self._R((v, w), dt), (v, w), dt)
            for (j, r, phi), t in zip(z, obs):
                if t >= n_before:  # new: inverse model at the motion-updated pose
                    mu[pos[t] : pos[t] + 2] = models.inverse_observe(mu[:3], (r, phi))
            Om, xi = _measure_local(Om, xi, mu, z, [pos[t] for t in obs], self._Qinv)
            outside = self._outside_times_mu(A)
            # operation count of this step: the local block's variables and the links leaving it
            self.last_step_touched = (len(Om), self._last_outside_links)
            # Table 12.5 (block form): mu_B = Omega_BB^-1 (xi_B - Omega_B,out mu_out)
            rhs = xi.copy()
            rhs[3:] -= outside
            mu = np.linalg.solve(Om, rhs)
            m0 = self._choose_m0(A, set(obs))
            if m0:
                i0 = np.concatenate([np.arange(pos[t], pos[t] + 2) for t in m0])
                Om, xi = _sparsify_local(Om, xi, mu, i0)
        except Exception:
            self._rollback(n_before)
            raise
        for t in obs:
            self._seen[t] = self.step_count + 1
            self._Oxm.setdefault(t, np.zeros((3, 2)))
        self._scatter(L, Om, xi)
        for t in m0:
            self._Oxm.pop(t, None)
        self._mu_x = mu[:3].copy()
        self._mu_m[np.asarray(A, dtype=np.int64)] = mu[3:].reshape(-1, 2) if A else self._mu_m[:0]
        self.last_motion = (v, w, dt)
        self._recover_passive(self._active_slots(), cfg.passive_per_step)
        self.step_count += 1

    def motion_update(self, u: Sequence[float], dt: float) -> None:
        """Table 12.2 (corrected): constant time, touches only {x} and the active landmarks."""
        v, w, dt = models.check_control(u, dt)
        if dt == 0.0:
            return
        L = self._local_slots(self._active_slots())
        Om, xi, mu = self._gather(L)
        Om, xi, mu = _motion_local(Om, xi, mu, self._R((v, w), dt), (v, w), dt)
        self._scatter(L, Om, xi)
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
        A = sorted(set(self._active_slots()) | set(obs))
        L = self._local_slots(A)
        try:
            Om, xi, mu = self._gather(L)
            pos = {t: 3 + 2 * q for q, t in enumerate(A)}
            Om, xi = _measure_local(Om, xi, mu, z, [pos[t] for t in obs], self._Qinv)
        except Exception:
            self._rollback(n_before)
            raise
        for t in obs:
            self._seen[t] = self.step_count + 1  # observed now: the most recent
            self._Oxm.setdefault(t, np.zeros((3, 2)))  # observed landmarks become active
        self._scatter(L, Om, xi)

    def sparsify(self) -> None:
        """Table 12.4 (corrected): keep at most ``max_active`` landmarks linked to the robot."""
        active = self._active_slots()
        m0 = self._choose_m0(active, set())
        if not m0:
            return
        L = self._local_slots(active)
        Om, xi, mu = self._gather(L)
        pos = {t: 3 + 2 * q for q, t in enumerate(active)}
        i0 = np.concatenate([np.arange(pos[t], pos[t] + 2) for t in m0])
        Om, xi = _sparsify_local(Om, xi, mu, i0)
        self._scatter(L, Om, xi)
        for t in m0:
            self._Oxm.pop(t, None)

    def recover(self) -> None:
        """Table 12.5, amortized state recovery, with the configured strategy."""
        cfg = self.config
        if cfg.recovery == "exact" or (cfg.exact_every and (self.step_count + 1) % cfg.exact_every == 0):
            self._set_mean(self.exact_mean())
            return
        if self._n == 0:
            self._recover_robot()
            return
        active = self._active_slots()
        if cfg.recovery == "block":
            self._recover_block(active)
            self._recover_passive(active, cfg.passive_per_step)
        elif cfg.recovery == "gauss_seidel":
            for _ in range(cfg.sweeps):
                for t in active:
                    self._recover_landmark(t)
                self._recover_passive(active, cfg.passive_per_step)
                self._recover_robot()
        elif cfg.recovery == "cg":
            Omega, xi = self.information()
            x, _ = spla.cg(Omega, xi, x0=self.mean(), maxiter=cfg.sweeps, rtol=1e-12)
            self._set_mean(x)

    # ------------------------------------------------------------- internals
    def _R(self, u, dt) -> np.ndarray:
        if self.R_fixed is not None:
            return self.R_fixed
        _, _, V = models.motion(self._mu_x, u, dt)
        c = self.config
        return models.motion_noise(V, u, c.motion_alphas, c.motion_floor, c.motion_noise, dt, c.odom_rate_hz)

    def _choose_m0(self, active: Sequence[int], keep: set[int]) -> list[int]:
        """The landmarks to deactivate: the least recently observed beyond max_active."""
        k = self.config.max_active
        if k is None or len(active) <= k:
            return []
        order = sorted(active, key=lambda t: (t in keep, self._seen[t], t))
        return order[: len(active) - k]

    def _rollback(self, n_before: int) -> None:
        for t in range(n_before, self._n):
            self._slot.pop(int(self._ids[t]), None)
            self._Oxm.pop(t, None)
        self._n = n_before
        self._gathered = ((), None)

    def _set_mean(self, mu: np.ndarray) -> None:
        self._mu_x = np.array(mu[:3], dtype=float)
        self._mu_m[: self._n] = np.asarray(mu[3:], dtype=float).reshape(-1, 2)

    def _row_times_mu(self, s: int, exclude: set[int] | None = None) -> np.ndarray:
        """sum_{j != s, j not in exclude} Omega[s, j] mu_j over landmark neighbours j."""
        d = self._deg[s]
        if d == 0:
            return np.zeros(2)
        nb = self._adj[s, :d]
        blk = self._pool[self._adjb[s, :d]]
        # blocks are stored as Omega[min, max]; transpose where s is the larger slot
        flip = nb < s
        if flip.any():
            blk = blk.copy()
            blk[flip] = np.transpose(blk[flip], (0, 2, 1))
        if exclude:
            keep = np.array([int(j) not in exclude for j in nb])
            if not keep.any():
                return np.zeros(2)
            nb, blk = nb[keep], blk[keep]
        return np.einsum("kab,kb->a", blk, self._mu_m[nb])

    def _recover_landmark(self, s: int) -> None:
        # mu_i = Omega_ii^-1 (xi_i - sum_{j != i} Omega_ij mu_j)   (Table 12.5 line 4, E6)
        r = self._row_times_mu(s)
        link = self._Oxm.get(s)
        if link is not None:
            r = r + link.T @ self._mu_x
        self._mu_m[s] = np.linalg.solve(self._diag[s], self._xi_m[s] - r)

    def _recover_robot(self) -> None:
        r = np.zeros(3)
        for s, link in self._Oxm.items():
            r += link @ self._mu_m[s]
        self._mu_x = np.linalg.solve(self._Oxx, self._xi_x - r)

    def _recover_passive(self, active: list[int], count: int) -> None:
        """Refresh ``count`` passive landmarks, consecutive in round-robin slot order, by one
        exact block solve given all other variables (block Gauss-Seidel). Slots are in order
        of first sight, so a chunk is a stretch of map: chains converge far faster than with
        single-landmark updates."""
        if count <= 0 or self._n == 0:
            return
        act = set(active)
        chunk: list[int] = []
        for _ in range(self._n):
            if len(chunk) >= count:
                break
            t = self._rr % self._n
            self._rr += 1
            if t not in act:
                chunk.append(t)
        if not chunk:
            return
        chunk.sort()
        Om, xi, _ = self._gather(self._local_slots(chunk))
        self._gathered = ((), None)
        rhs = xi[3:] - self._outside_times_mu(chunk)  # passive landmarks have no robot link
        self._mu_m[np.asarray(chunk, dtype=np.int64)] = np.linalg.solve(Om[3:, 3:], rhs).reshape(-1, 2)

    def _recover_block(self, active: list[int]) -> None:
        """Exact solve of {x} + active given the other landmarks at their current estimates."""
        L = self._local_slots(active)
        Om, xi, _ = self._gather(L)
        self._gathered = ((), None)
        rhs = xi.copy()
        rhs[3:] -= self._outside_times_mu(active)
        mu_B = np.linalg.solve(Om, rhs)
        self._mu_x = mu_B[:3].copy()
        if active:
            self._mu_m[np.asarray(active, dtype=np.int64)] = mu_B[3:].reshape(-1, 2)

    def _outside_times_mu(self, slots: Sequence[int]) -> np.ndarray:
        """Omega[B, outside] mu_outside for the landmarks B = ``slots`` (flattened, 2 per slot)."""
        acc = np.zeros((len(slots), 2))
        self._last_outside_links = 0
        if not len(slots):
            return acc.ravel()
        sl = np.asarray(slots, dtype=np.int64)
        pm = self._posmap_for(sl)
        nb = self._adj[sl]
        out = (nb >= 0) & (pm[nb] < 0)
        self._posmap_clear(sl)
        rows = np.nonzero(out)[0]
        self._last_outside_links = len(rows)
        if len(rows):
            nbo = nb[out]
            blk = self._pool[self._adjb[sl][out]]
            flip = sl[rows] > nbo
            blk = np.where(flip[:, None, None], np.transpose(blk, (0, 2, 1)), blk)  # Omega[s, nb]
            np.add.at(acc, rows, np.einsum("kab,kb->ka", blk, self._mu_m[nbo]))
        return acc.ravel()

    # ------------------------------------------------------------ sparse storage
    def _active_slots(self) -> list[int]:
        return sorted(self._Oxm)

    @staticmethod
    def _local_slots(slots: Iterable[int]) -> list[int]:
        return [-1] + [int(s) for s in slots]

    def _add_landmark(self, landmark_id: int, m: np.ndarray) -> None:
        if self._n == len(self._ids):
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

    def _grow_landmarks(self) -> None:
        cap = len(self._ids) + len(self._ids) // 2  # 1.5x: bounded slack per landmark

        def grow(a, fill=0):
            b = np.full((cap,) + a.shape[1:], fill, dtype=a.dtype)
            b[: len(a)] = a
            return b

        self._ids, self._diag, self._xi_m = grow(self._ids), grow(self._diag), grow(self._xi_m)
        self._mu_m, self._seen, self._deg = grow(self._mu_m), grow(self._seen), grow(self._deg)
        self._adj, self._adjb = grow(self._adj, -1), grow(self._adjb, -1)

    def _find_block(self, i: int, j: int) -> int:
        d = self._deg[i]
        if d == 0:
            return -1
        hit = np.nonzero(self._adj[i, :d] == j)[0]
        return int(self._adjb[i, hit[0]]) if len(hit) else -1

    def _new_block(self, i: int, j: int) -> int:
        if self._free:
            b = self._free.pop()
        else:
            if self._npool == len(self._pool):
                pool = np.zeros((len(self._pool) + len(self._pool) // 2, 2, 2))
                pool[: self._npool] = self._pool
                self._pool = pool
            b = self._npool
            self._npool += 1
        for a, c in ((i, j), (j, i)):
            if self._deg[a] == self._D:
                self._D += 8  # the table is as wide as the largest degree: grow it gently
                for name in ("_adj", "_adjb"):
                    old = getattr(self, name)
                    new = np.full((old.shape[0], self._D), -1, dtype=np.int32)
                    new[:, : old.shape[1]] = old
                    setattr(self, name, new)
            self._adj[a, self._deg[a]] = c
            self._adjb[a, self._deg[a]] = b
            self._deg[a] += 1
        return b

    def _local_links(self, sl: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Landmark links among the slots ``sl``: (k, kk, pool index, flip) with k < kk positions."""
        D = self._adj.shape[1]
        posmap = self._posmap_for(sl)
        nb = self._adj[sl]                     # (s, D) neighbour slots, -1 padded
        kk = posmap[nb]                        # their positions in sl, -1 if outside
        k = np.broadcast_to(np.arange(len(sl))[:, None], (len(sl), D))
        sel = kk > k
        self._posmap_clear(sl)
        b = self._adjb[sl][sel]
        k, kk = k[sel], kk[sel]
        flip = sl[k] > sl[kk]                  # stored as Omega[min, max]
        return k, kk, b, flip

    def _posmap_for(self, sl: np.ndarray) -> np.ndarray:
        pm = getattr(self, "_posmap", None)
        if pm is None or len(pm) < len(self._ids) + 1:
            pm = self._posmap = np.full(len(self._ids) + 1, -1, dtype=np.int64)
        pm[sl] = np.arange(len(sl))
        return pm  # index -1 (padding) reads the last element, which stays -1

    def _posmap_clear(self, sl: np.ndarray) -> None:
        self._posmap[sl] = -1

    def _gather(self, L: list[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Dense (Omega, xi, mu) restricted to the variables L ([-1] is the robot, then slots)."""
        slots = L[1:]
        s = len(slots)
        n = 3 + 2 * s
        Om = np.zeros((n, n))
        xi = np.empty(n)
        mu = np.empty(n)
        Om[:3, :3] = self._Oxx
        xi[:3] = self._xi_x
        mu[:3] = self._mu_x
        self._gathered = (tuple(L), None)
        if not slots:
            return Om, xi, mu
        sl = np.asarray(slots, dtype=np.int64)
        xi[3:] = self._xi_m[sl].ravel()
        mu[3:] = self._mu_m[sl].ravel()
        B = np.zeros((s, s, 2, 2))             # block view of the landmark part
        ar = np.arange(s)
        B[ar, ar] = self._diag[sl]
        k, kk, b, flip = self._local_links(sl)
        blk = self._pool[b]
        blk_t = np.where(flip[:, None, None], np.transpose(blk, (0, 2, 1)), blk)  # Omega[sl[k], sl[kk]]
        B[k, kk] = blk_t
        B[kk, k] = np.transpose(blk_t, (0, 2, 1))
        Om[3:, 3:] = B.transpose(0, 2, 1, 3).reshape(2 * s, 2 * s)
        for q, t in enumerate(slots):
            link = self._Oxm.get(t)
            if link is not None:
                a = 3 + 2 * q
                Om[:3, a : a + 2] = link
                Om[a : a + 2, :3] = link.T
        known = np.full((s, s), -1, dtype=np.int64)
        known[k, kk] = b
        self._gathered = (tuple(L), known)
        return Om, xi, mu

    def _scatter(self, L: list[int], Om: np.ndarray, xi: np.ndarray) -> None:
        """Write a local dense (Omega, xi) back over the variables L (gathered just before)."""
        slots = L[1:]
        s = len(slots)
        gL, known = self._gathered
        if gL != tuple(L):
            raise RuntimeError("_scatter without a matching _gather")
        self._gathered = ((), None)
        self._Oxx = Om[:3, :3].copy()
        self._xi_x = xi[:3].copy()
        if not slots:
            return
        sl = np.asarray(slots, dtype=np.int64)
        B = Om[3:, 3:].reshape(s, 2, s, 2).transpose(0, 2, 1, 3)
        ar = np.arange(s)
        self._diag[sl] = B[ar, ar]
        self._xi_m[sl] = xi[3:].reshape(s, 2)
        for q, t in enumerate(slots):
            if t in self._Oxm:
                a = 3 + 2 * q
                self._Oxm[t] = Om[:3, a : a + 2].copy()
        k, kk = np.triu_indices(s, 1)
        blk = B[k, kk]                                     # Omega[sl[k], sl[kk]]
        flip = sl[k] > sl[kk]
        blk = np.where(flip[:, None, None], np.transpose(blk, (0, 2, 1)), blk)  # as Omega[min, max]
        b = known[k, kk]
        old = b >= 0
        self._pool[b[old]] = blk[old]
        new = (~old) & blk.reshape(len(blk), 4).any(axis=1)
        for q in np.nonzero(new)[0]:
            i, j = int(sl[k[q]]), int(sl[kk[q]])
            i, j = (i, j) if i < j else (j, i)
            nbk = self._new_block(i, j)  # may grow the pool: index it afterwards
            self._pool[nbk] = blk[q]

    def _assemble(self) -> sp.csr_matrix:
        n = 3 + 2 * self._n
        rows: list[np.ndarray] = []
        cols: list[np.ndarray] = []
        vals: list[np.ndarray] = []
        r3, c3 = np.meshgrid(np.arange(3), np.arange(3), indexing="ij")
        rows.append(r3.ravel())
        cols.append(c3.ravel())
        vals.append(self._Oxx.ravel())
        r2, c2 = np.meshgrid(np.arange(2), np.arange(2), indexing="ij")
        r2, c2 = r2.ravel(), c2.ravel()
        if self._n:
            base = 3 + 2 * np.arange(self._n)
            rows.append((base[:, None] + r2[None, :]).ravel())
            cols.append((base[:, None] + c2[None, :]).ravel())
            vals.append(self._diag[: self._n].reshape(-1, 4).ravel())
        rx, cx = np.meshgrid(np.arange(3), np.arange(2), indexing="ij")
        for s, link in self._Oxm.items():
            a = 3 + 2 * s
            rows += [rx.ravel(), (a + cx).ravel()]
            cols += [(a + cx).ravel(), rx.ravel()]
            vals += [link.ravel(), link.ravel()]
        # each landmark link once, from the smaller slot's adjacency row
        if self._n:
            for s in range(self._n):
                d = self._deg[s]
                if not d:
                    continue
                nb = self._adj[s, :d]
                bb = self._adjb[s, :d]
                keep = nb > s
                if not keep.any():
                    continue
                nb, bb = nb[keep], bb[keep]
                blk = self._pool[bb]  # (k, 2, 2) = Omega[s, nb]
                a = 3 + 2 * s
                c = 3 + 2 * nb.astype(np.int64)
                rows += [(a + r2)[None, :].repeat(len(nb), 0).ravel(), (c[:, None] + c2[None, :]).ravel()]
                cols += [(c[:, None] + c2[None, :]).ravel(), (a + r2)[None, :].repeat(len(nb), 0).ravel()]
                vals += [blk.reshape(-1, 4).ravel(), blk.reshape(-1, 4).ravel()]
        M = sp.coo_matrix(
            (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)
        ).tocsr()
        return M


# ---------------------------------------------------------------------------------------
# The tables on a dense local block (robot first, then 2 entries per landmark). Pure.


def _motion_local(Om: np.ndarray, xi: np.ndarray, mu: np.ndarray, R: np.ndarray, u, dt: float):
    """Table 12.2 on the local block {x} + (landmarks); returns (Omega_bar, xi_bar, mu_bar)."""
    delta, G_x, _ = models.motion(mu[:3], u, dt)
    # lines 5-6: Psi = F_x^T [(I + Delta)^-1 - I] F_x = F_x^T (G_x^-1 - I) F_x   (E1)
    Psi_x = np.linalg.inv(G_x) - np.eye(3)
    # line 7: lambda = Psi^T Omega + Omega Psi + Psi^T Omega Psi (Psi nonzero in the x block only)
    OmPsi = Om[:, :3] @ Psi_x                      # the x columns of Omega Psi
    lam = np.zeros_like(Om)
    lam[:, :3] += OmPsi
    lam[:3, :] += OmPsi.T
    lam[:3, :3] += Psi_x.T @ OmPsi[:3]
    # line 8: Phi = Omega + lambda
    Phi = Om + lam
    # line 9: kappa = Phi F_x^T (R^-1 + F_x Phi F_x^T)^-1 F_x Phi, Woodbury form for singular R
    Phi_x = Phi[:, :3]
    kappa = Phi_x @ (R @ np.linalg.solve(np.eye(3) + Phi[:3, :3] @ R, Phi_x.T))
    # line 10: Omega_bar = Phi - kappa, symmetrised (seif.md section 2)
    Om_bar = Phi - kappa
    Om_bar = 0.5 * (Om_bar + Om_bar.T)
    # line 11: xi_bar = xi + (lambda - kappa) mu + Omega_bar F_x^T delta
    xi_bar = xi + (lam - kappa) @ mu + Om_bar[:, :3] @ delta
    # line 12: mu_bar = mu + F_x^T delta; a heading wrap moves xi along Omega_bar[:, theta]
    mu_bar = mu.copy()
    mu_bar[:3] += delta
    th = wrap_angle(mu_bar[2])
    xi_bar += Om_bar[:, 2] * (th - mu_bar[2])
    mu_bar[2] = th
    return Om_bar, xi_bar, mu_bar


def _measure_local(Om: np.ndarray, xi: np.ndarray, mu: np.ndarray, z, positions, Qinv: np.ndarray):
    """Table 12.3 on the local block: every measurement linearised at the same mu."""
    Om = Om.copy()
    xi = xi.copy()
    for (j, r, phi), a in zip(z, positions):
        z_hat, H_x, H_m = models.observe(mu[:3], mu[a : a + 2])
        # innovation, bearing wrapped to [-pi, pi)
        nu = np.array([r - z_hat[0], wrap_angle(phi - z_hat[1])])
        # line 15: xi += H^T Q^-1 (z - z_hat + H mu)   (E3: "+ H mu")
        e = Qinv @ (nu + H_x @ mu[:3] + H_m @ mu[a : a + 2])
        xi[:3] += H_x.T @ e
        xi[a : a + 2] += H_m.T @ e
        # line 16: Omega += H^T Q^-1 H, on the (x, m_j) blocks
        QHx, QHm = Qinv @ H_x, Qinv @ H_m
        Om[:3, :3] += H_x.T @ QHx
        Om[:3, a : a + 2] += H_x.T @ QHm
        Om[a : a + 2, :3] += H_m.T @ QHx
        Om[a : a + 2, a : a + 2] += H_m.T @ QHm
    return 0.5 * (Om + Om.T), xi


def _schur(A: np.ndarray, S: np.ndarray) -> np.ndarray:
    """M_S(A) = A[:, S] A[S, S]^-1 A[S, :] (seif.md section 0)."""
    return A[:, S] @ np.linalg.solve(A[np.ix_(S, S)], A[S, :])


def _sparsify_local(Om: np.ndarray, xi: np.ndarray, mu: np.ndarray, i0: np.ndarray):
    """Table 12.4 on the local block {x, m+, m0}; ``i0`` indexes m0. Returns (Omega~, xi~)."""
    ix = np.arange(3)
    ix0 = np.r_[ix, i0]
    # Omega^0 = Omega restricted to {x, m+, m0} (E5): the local block itself, so
    # Omega~ = Omega - M_{m0}(Omega^0) + M_{x,m0}(Omega^0) - M_x(Omega)
    Om_t = Om - _schur(Om, i0) + _schur(Om, ix0) - _schur(Om, ix)
    Om_t[np.ix_(ix, i0)] = 0.0  # exactly zero in exact arithmetic (seif.md section 4)
    Om_t[np.ix_(i0, ix)] = 0.0
    Om_t = 0.5 * (Om_t + Om_t.T)
    # xi~ = xi + (Omega~ - Omega) mu   (E4)
    return Om_t, xi + (Om_t - Om) @ mu
