"""Compiled kernels for the SEIF's default step (numba, a dependency of the package).

The same computations as the numpy code in ``robot_agent.seif`` (gather of the local block,
Tables 12.2 to 12.5 on it, write-back with new links, passive recovery), as loops compiled
by numba: a step of the default "block" recovery then costs a few dozen microseconds, most
of it the calls from Python. Equations, layout and storage are those documented in
``robot_agent.seif``; the numpy code stays the reference (tests compare the two).

Without numba installed, or with ``MRSLAM_NUMBA=0`` in the environment, ``AVAILABLE`` is
False and the SEIF uses its numpy code. Compiled code is cached on disk (``cache=True``):
the first use on a machine compiles for about 20 s (``python -m robot_agent.seif_kernels``
does it ahead of time, and the launchers run it before they start agents:
``fleet.supervisor.warm_seif_kernels``).
"""

from __future__ import annotations

import math
import sys

import numpy as np

from .jit import AVAILABLE, numba  # noqa: F401 - AVAILABLE is this module's API (robot_agent.seif)
from .jit import jit as _jit

TWO_PI = 2.0 * math.pi


@_jit
def _wrap(a):
    return (a + math.pi) % TWO_PI - math.pi


@_jit
def gather(sl, adj, adjb, deg, pool, diag, lnk, xi_m, mu_m, Oxx, xi_x, mu_x, posmap):
    """Dense (Omega, xi, mu) over {x} + slots ``sl``; outside = Omega[sl, out] mu_out; known[p, q]
    = pool index of the stored link between positions p and q (-1: none); n_out links leave."""
    s = sl.shape[0]
    n = 3 + 2 * s
    Om = np.zeros((n, n))
    xi = np.empty(n)
    mu = np.empty(n)
    outside = np.zeros(2 * s)
    known = np.full((s, s), -1, np.int64)
    for i in range(3):
        xi[i] = xi_x[i]
        mu[i] = mu_x[i]
        for j in range(3):
            Om[i, j] = Oxx[i, j]
    for p in range(s):
        posmap[sl[p]] = p
    n_out = 0
    for p in range(s):
        t = sl[p]
        a = 3 + 2 * p
        xi[a] = xi_m[t, 0]
        xi[a + 1] = xi_m[t, 1]
        mu[a] = mu_m[t, 0]
        mu[a + 1] = mu_m[t, 1]
        for i in range(2):
            for j in range(2):
                Om[a + i, a + j] = diag[t, i, j]
        for i in range(3):
            for j in range(2):
                Om[i, a + j] = lnk[t, i, j]
                Om[a + j, i] = lnk[t, i, j]
        for d in range(deg[t]):
            o = adj[t, d]
            b = adjb[t, d]
            q = posmap[o]
            if q >= 0:
                known[p, q] = b
                c = 3 + 2 * q
                if t < o:
                    for i in range(2):
                        for j in range(2):
                            Om[a + i, c + j] = pool[b, i, j]
                else:
                    for i in range(2):
                        for j in range(2):
                            Om[a + i, c + j] = pool[b, j, i]
            else:
                n_out += 1
                m0 = mu_m[o, 0]
                m1 = mu_m[o, 1]
                if t < o:
                    outside[2 * p] += pool[b, 0, 0] * m0 + pool[b, 0, 1] * m1
                    outside[2 * p + 1] += pool[b, 1, 0] * m0 + pool[b, 1, 1] * m1
                else:
                    outside[2 * p] += pool[b, 0, 0] * m0 + pool[b, 1, 0] * m1
                    outside[2 * p + 1] += pool[b, 0, 1] * m0 + pool[b, 1, 1] * m1
    for p in range(s):
        posmap[sl[p]] = -1
    return Om, xi, mu, outside, known, n_out


@_jit
def _symmetrise(A):
    n = A.shape[0]
    for i in range(n):
        for j in range(i + 1, n):
            v = 0.5 * (A[i, j] + A[j, i])
            A[i, j] = v
            A[j, i] = v


@_jit
def motion(Om, xi, mu, delta, R):
    """Table 12.2 on the block (see seif._motion_local): returns (Omega_bar, xi_bar, mu_bar)."""
    n = mu.shape[0]
    dx = delta[0]
    dy = delta[1]
    g = np.empty(n)
    for i in range(n):
        g[i] = Om[i, 0] * dy - Om[i, 1] * dx
    c = dy * g[0] - dx * g[1]
    Phi = Om.copy()
    for i in range(n):
        Phi[i, 2] += g[i]
        Phi[2, i] += g[i]
    Phi[2, 2] += c
    Px = np.ascontiguousarray(Phi[:, :3])
    A3 = np.eye(3) + Px[:3] @ R
    RK = R @ np.linalg.solve(A3, np.eye(3))
    K = Px @ RK
    Om_bar = Phi - K @ Px.T
    _symmetrise(Om_bar)
    lam_mu = g * mu[2]
    lam_mu[2] += np.dot(g, mu) + c * mu[2]
    xi_bar = xi + lam_mu - K @ (Px.T @ mu) + np.ascontiguousarray(Om_bar[:, :3]) @ delta
    mu_bar = mu.copy()
    for i in range(3):
        mu_bar[i] += delta[i]
    th = _wrap(mu_bar[2])
    if th != mu_bar[2]:
        for i in range(n):
            xi_bar[i] += Om_bar[i, 2] * (th - mu_bar[2])
        mu_bar[2] = th
    return Om_bar, xi_bar, mu_bar


@_jit
def measure(Om, xi, mu, r, phi, q, Qinv):
    """Table 12.3 on the block (see seif._measure_local), in place on copies; returns (Omega, xi, ok)."""
    n = mu.shape[0]
    Om = Om.copy()
    xi = xi.copy()
    m = q.shape[0]
    Hx = np.zeros((2, 3))
    Hm = np.zeros((2, 2))
    QHx = np.zeros((2, 3))
    QHm = np.zeros((2, 2))
    for k in range(m):
        a = 3 + 2 * q[k]
        dx = mu[a] - mu[0]
        dy = mu[a + 1] - mu[1]
        qq = dx * dx + dy * dy
        if qq < 1e-12:
            return Om, xi, False
        sq = math.sqrt(qq)
        Hx[0, 0] = -dx / sq
        Hx[0, 1] = -dy / sq
        Hx[1, 0] = dy / qq
        Hx[1, 1] = -dx / qq
        Hx[1, 2] = -1.0
        for i in range(2):
            for j in range(2):
                Hm[i, j] = -Hx[i, j]
        nu0 = r[k] - sq
        nu1 = _wrap(phi[k] - _wrap(math.atan2(dy, dx) - mu[2]))
        y0 = nu0 + Hx[0, 0] * mu[0] + Hx[0, 1] * mu[1] + Hx[0, 2] * mu[2] + Hm[0, 0] * mu[a] + Hm[0, 1] * mu[a + 1]
        y1 = nu1 + Hx[1, 0] * mu[0] + Hx[1, 1] * mu[1] + Hx[1, 2] * mu[2] + Hm[1, 0] * mu[a] + Hm[1, 1] * mu[a + 1]
        e0 = Qinv[0, 0] * y0 + Qinv[0, 1] * y1
        e1 = Qinv[1, 0] * y0 + Qinv[1, 1] * y1
        for j in range(3):
            xi[j] += Hx[0, j] * e0 + Hx[1, j] * e1
        for j in range(2):
            xi[a + j] += Hm[0, j] * e0 + Hm[1, j] * e1
        for i in range(2):
            for j in range(3):
                QHx[i, j] = Qinv[i, 0] * Hx[0, j] + Qinv[i, 1] * Hx[1, j]
            for j in range(2):
                QHm[i, j] = Qinv[i, 0] * Hm[0, j] + Qinv[i, 1] * Hm[1, j]
        for i in range(3):
            for j in range(3):
                Om[i, j] += Hx[0, i] * QHx[0, j] + Hx[1, i] * QHx[1, j]
            for j in range(2):
                Om[i, a + j] += Hx[0, i] * QHm[0, j] + Hx[1, i] * QHm[1, j]
        for i in range(2):
            for j in range(3):
                Om[a + i, j] += Hm[0, i] * QHx[0, j] + Hm[1, i] * QHx[1, j]
            for j in range(2):
                Om[a + i, a + j] += Hm[0, i] * QHm[0, j] + Hm[1, i] * QHm[1, j]
    _symmetrise(Om)
    return Om, xi, True


@_jit
def _schur(A, a, b):
    S = np.ascontiguousarray(A[a:b, a:b])
    return np.ascontiguousarray(A[:, a:b]) @ np.linalg.solve(S, np.ascontiguousarray(A[a:b, :]))


@_jit
def sparsify(Om, xi, mu, k0):
    """Table 12.4 on the block laid out [x, m0, m+] (see seif._sparsify_local)."""
    e = 3 + 2 * k0
    Om_t = Om - _schur(Om, 3, e) + _schur(Om, 0, e) - _schur(Om, 0, 3)
    for i in range(3):
        for j in range(3, e):
            Om_t[i, j] = 0.0
            Om_t[j, i] = 0.0
    _symmetrise(Om_t)
    return Om_t, xi + (Om_t - Om) @ mu


@_jit
def recover(Om, xi, outside):
    """Table 12.5 (block): mu_B = Omega_BB^-1 (xi_B - Omega_B,out mu_out)."""
    rhs = xi.copy()
    for i in range(outside.shape[0]):
        rhs[3 + i] -= outside[i]
    return np.linalg.solve(Om, rhs)


@_jit
def count_new_links(sl, Om, known, deg):
    """(number of new links, largest degree after adding them) for the write-back of a block."""
    s = sl.shape[0]
    n_new = 0
    add = np.zeros(s, np.int64)
    for p in range(s):
        for q in range(s):
            if p != q and known[p, q] < 0 and sl[p] < sl[q]:
                a = 3 + 2 * p
                c = 3 + 2 * q
                if Om[a, c] != 0.0 or Om[a, c + 1] != 0.0 or Om[a + 1, c] != 0.0 or Om[a + 1, c + 1] != 0.0:
                    n_new += 1
                    add[p] += 1
                    add[q] += 1
    mx = 0
    for p in range(s):
        v = deg[sl[p]] + add[p]
        if v > mx:
            mx = v
    return n_new, mx


@_jit
def scatter(sl, Om, xi, known, unlink, Oxx, xi_x, diag, xi_m, lnk, pool, npool, adj, adjb, deg):
    """Write the block back (see seif.SEIF._scatter), new links in the numpy code's order; returns npool."""
    s = sl.shape[0]
    for i in range(3):
        xi_x[i] = xi[i]
        for j in range(3):
            Oxx[i, j] = Om[i, j]
    for p in range(s):
        t = sl[p]
        a = 3 + 2 * p
        xi_m[t, 0] = xi[a]
        xi_m[t, 1] = xi[a + 1]
        for i in range(2):
            for j in range(2):
                diag[t, i, j] = Om[a + i, a + j]
        for i in range(3):
            for j in range(2):
                lnk[t, i, j] = 0.0 if p < unlink else Om[i, a + j]
    # stored links, from the entry whose row is the smaller slot; then new ones (row-major over
    # (p, q) with sl[p] < sl[q]), each slot's new neighbours appended in position order
    newb = np.full((s, s), -1, np.int64)
    for p in range(s):
        for q in range(s):
            if p == q or sl[p] >= sl[q]:
                continue
            a = 3 + 2 * p
            c = 3 + 2 * q
            b = known[p, q]
            if b < 0:
                if Om[a, c] == 0.0 and Om[a, c + 1] == 0.0 and Om[a + 1, c] == 0.0 and Om[a + 1, c + 1] == 0.0:
                    continue
                b = npool
                npool += 1
                newb[p, q] = b
                newb[q, p] = b
            for i in range(2):
                for j in range(2):
                    pool[b, i, j] = Om[a + i, c + j]
    for p in range(s):
        t = sl[p]
        for q in range(s):
            b = newb[p, q]
            if b >= 0:
                adj[t, deg[t]] = sl[q]
                adjb[t, deg[t]] = b
                deg[t] += 1
    return npool


@_jit
def recover_passive(chunk, adj, adjb, deg, pool, diag, xi_m, mu_m, posmap):
    """Exact block solve of the passive landmarks ``chunk`` given all others (see seif)."""
    c = chunk.shape[0]
    M = np.zeros((2 * c, 2 * c))
    rhs = np.empty(2 * c)
    for p in range(c):
        posmap[chunk[p]] = p
    for p in range(c):
        t = chunk[p]
        a = 2 * p
        rhs[a] = xi_m[t, 0]
        rhs[a + 1] = xi_m[t, 1]
        for i in range(2):
            for j in range(2):
                M[a + i, a + j] = diag[t, i, j]
        for d in range(deg[t]):
            o = adj[t, d]
            b = adjb[t, d]
            q = posmap[o]
            if q >= 0:
                cc = 2 * q
                if t < o:
                    for i in range(2):
                        for j in range(2):
                            M[a + i, cc + j] = pool[b, i, j]
                else:
                    for i in range(2):
                        for j in range(2):
                            M[a + i, cc + j] = pool[b, j, i]
            else:
                m0 = mu_m[o, 0]
                m1 = mu_m[o, 1]
                if t < o:
                    rhs[a] -= pool[b, 0, 0] * m0 + pool[b, 0, 1] * m1
                    rhs[a + 1] -= pool[b, 1, 0] * m0 + pool[b, 1, 1] * m1
                else:
                    rhs[a] -= pool[b, 0, 0] * m0 + pool[b, 1, 0] * m1
                    rhs[a + 1] -= pool[b, 0, 1] * m0 + pool[b, 1, 1] * m1
    for p in range(c):
        posmap[chunk[p]] = -1
    x = np.linalg.solve(M, rhs)
    for p in range(c):
        mu_m[chunk[p], 0] = x[2 * p]
        mu_m[chunk[p], 1] = x[2 * p + 1]


def warm() -> None:
    """Compile (or load from the cache) every kernel once, on a tiny block of the storage's types."""
    cap, D = 6, 8
    adj = np.full((cap, D), -1, np.int32)
    adjb = np.full((cap, D), -1, np.int32)
    deg = np.zeros(cap, np.int32)
    adj[0, 0], adjb[0, 0], adj[2, 0], adjb[2, 0] = 2, 0, 0, 0  # one stored link: slots 0 and 2
    deg[0] = deg[2] = 1
    pool = np.zeros((8, 2, 2))
    pool[0] = [[-1.0, 0.2], [0.1, -1.0]]
    diag = np.tile(np.eye(2) * 10.0, (cap, 1, 1))
    lnk = np.zeros((cap, 3, 2))
    lnk[1] = [[-1.0, 0.0], [0.0, -1.0], [0.5, 0.5]]
    xi_m = np.ones((cap, 2))
    mu_m = np.array([[2.0, 1.0], [3.0, -1.0], [4.0, 0.5], [5.0, 2.0], [0.0, 0.0], [0.0, 0.0]])
    Oxx, xi_x, mu_x = np.eye(3) * 100.0, np.zeros(3), np.zeros(3)
    posmap = np.full(cap + 1, -1, np.int64)
    sl = np.array([1, 0], np.int64)
    Om, xi, mu, outside, known, _ = gather(sl, adj, adjb, deg, pool, diag, lnk, xi_m, mu_m, Oxx, xi_x, mu_x, posmap)
    Om, xi, mu = motion(Om, xi, mu, np.array([0.5, 0.1, 0.05]), np.diag([1e-2, 1e-2, 1e-3]))
    Om, xi, _ = measure(Om, xi, mu, np.array([2.0, 3.0]), np.array([0.4, -0.3]), np.array([0, 1], np.int64),
                        np.diag([400.0, 2500.0]))
    mu = recover(Om, xi, outside)
    Om, xi = sparsify(Om, xi, mu, 1)
    count_new_links(sl, Om, known, deg)
    scatter(sl, Om, xi, known, 1, Oxx, xi_x, diag, xi_m, lnk, pool, 1, adj, adjb, deg)
    recover_passive(np.array([2, 3], np.int64), adj, adjb, deg, pool, diag, xi_m, mu_m, posmap)


def main(argv=None) -> int:
    """``python -m robot_agent.seif_kernels``: compile and cache the kernels now (the SEIF's
    and the detector's, robot_agent.detect_kernels)."""
    if not AVAILABLE:
        print("numba is not installed (or MRSLAM_NUMBA=0): the SEIF uses its numpy code", file=sys.stderr)
        return 0
    warm()
    from . import detect_kernels     # the detector's fits and colour lookup, cached the same way

    detect_kernels.warm()
    print("SEIF and detector kernels compiled and cached", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
