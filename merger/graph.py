"""Chains of aligned robots: T_self_X for every robot reachable through aligned pairs.

Pure core (numpy only). With three or more robots a robot merges robots it shares no
landmark with: from pairwise alignments (self-peer and peer-peer, the latter computed from
the peers' posteriors, which every agent can pull) it composes, along the most certain
chain, ``T_self_X = T_self_A (+) T_A_B (+) ... (+) T_W_X``.

Chain choice: Dijkstra from self with edge cost ``trace(Sigma_t) + L^2 sigma_alpha^2``
(``L = lever_arm_m``, the typical distance over which a rotation error acts), a first-order
additive stand-in for the growth of the chain's covariance. The covariance is propagated
exactly to first order along the chosen chain:
  inverse:  T_b_a = (-R^T t, -alpha),  J_inv = [[-R^T, -R^T J t], [0, -1]]
  compose:  T_a_c = T_a_b (+) T_b_c,   J_1 = [[I, R J t_bc], [0, 1]], J_2 = blockdiag(R, 1)
  Sigma_a_c = J_1 Sigma_a_b J_1^T + J_2 Sigma_b_c J_2^T   (edges treated as independent)
Each robot appears once in the result, so fusing along it counts each origin once.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass

import numpy as np

from fleetlib.errors import GeometryError
from fleetlib.se2 import compose, inverse, rot

from .align import J2, Alignment, Sighting, align_posteriors
from .posterior import LocalPosterior

LEVER_ARM_M = 10.0


@dataclass(frozen=True)
class Chain:
    T_self_x: np.ndarray      # (x, y, alpha)
    cov: np.ndarray           # 3x3, first order
    path: tuple[str, ...]     # self, ..., x


def invert_with_cov(T, cov):
    """(T_b_a, Sigma) from (T_a_b, Sigma)."""
    R = rot(float(T[2]))
    t = np.asarray(T[:2], dtype=float)
    Jinv = np.zeros((3, 3))
    Jinv[:2, :2] = -R.T
    Jinv[:2, 2] = -(R.T @ J2.T @ t)  # d(-R^T t)/dalpha = -(dR/dalpha)^T t = -(R J)^T t
    Jinv[2, 2] = -1.0
    return inverse(T), Jinv @ cov @ Jinv.T


def compose_with_cov(T_ab, C_ab, T_bc, C_bc):
    """(T_a_c, Sigma_a_c) = T_a_b (+) T_b_c with first-order covariance."""
    R = rot(float(T_ab[2]))
    J1 = np.eye(3)
    J1[:2, 2] = R @ J2 @ np.asarray(T_bc[:2], dtype=float)
    Jb = np.eye(3)
    Jb[:2, :2] = R
    return compose(T_ab, T_bc), J1 @ C_ab @ J1.T + Jb @ C_bc @ Jb.T


def pairwise_alignments(posteriors: dict[str, LocalPosterior], sightings: list[Sighting] = (),
                        failures: dict | None = None, **kw) -> dict[tuple[str, str], Alignment]:
    """{(a, b): Alignment giving T_a_b} for every pair a < b (by name) that aligns.

    Pairs whose geometry is degenerate are left out; their reason goes into ``failures``.
    """
    names = sorted(posteriors)
    out: dict[tuple[str, str], Alignment] = {}
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            try:
                al = align_posteriors(posteriors[a], posteriors[b], sightings, **kw)
            except GeometryError as e:
                if failures is not None:
                    failures[(a, b)] = str(e)
                continue
            if al is not None:
                out[(a, b)] = al
            elif failures is not None:
                failures[(a, b)] = "too little data to fix the transform"
    return out


def chain_transforms(self_robot: str, alignments: dict[tuple[str, str], Alignment],
                     lever_arm_m: float = LEVER_ARM_M) -> dict[str, Chain]:
    """{robot: Chain} for every robot reachable from ``self_robot`` (self excluded)."""
    adj: dict[str, list[tuple[str, np.ndarray, np.ndarray]]] = {}
    for (a, b), al in alignments.items():
        T, C = np.asarray(al.T_self_peer, float), np.asarray(al.cov, float)
        Ti, Ci = invert_with_cov(T, C)
        adj.setdefault(a, []).append((b, T, C))   # T_a_b
        adj.setdefault(b, []).append((a, Ti, Ci))  # T_b_a

    def edge_cost(C):
        return float(C[0, 0] + C[1, 1] + lever_arm_m ** 2 * C[2, 2])

    best: dict[str, float] = {self_robot: 0.0}
    chains: dict[str, Chain] = {self_robot: Chain(np.zeros(3), np.zeros((3, 3)), (self_robot,))}
    heap = [(0.0, self_robot)]
    done: set[str] = set()
    while heap:
        d, u = heapq.heappop(heap)
        if u in done:
            continue
        done.add(u)
        for v, T, C in sorted(adj.get(u, []), key=lambda e: e[0]):
            nd = d + edge_cost(C)
            if v not in done and nd < best.get(v, np.inf):
                best[v] = nd
                cu = chains[u]
                T_sv, C_sv = compose_with_cov(cu.T_self_x, cu.cov, T, C)
                chains[v] = Chain(T_sv, C_sv, cu.path + (v,))
                heapq.heappush(heap, (nd, v))
    chains.pop(self_robot)
    return chains
