"""The posterior as it travels between agents: block-sparse, float32, shuffled and compressed.

Pure core: numpy/scipy/zlib, no I/O. The contract's ``Posterior/1`` (``posterior.to_msg``)
sends Omega as msgpack triplets of float64 with two integer indices each: about 580 bytes
per landmark at the SEIF's density (max_active = 8 leaves about 37 upper-triangle non-zeros
per landmark). Agents ask each other for this form instead (``form=packed``):

- **Blocks, not triplets.** The state is one 3-vector (the pose) and N 2-vectors (the
  landmarks); Omega's non-zeros come in blocks. Only the upper triangle travels: the N + 1
  diagonal blocks as their upper triangles (6 values for the pose, 3 per landmark), then each
  off-diagonal block (row block < column block) dense, row-major (6 values for a pose-landmark
  link, 4 for a landmark-landmark link). The structure is a count of links per block row and
  the block column of each link, rising within its row.
- **float32 values.** Omega loses about 7 significant digits of 16. The information vector is
  not sent: the receiver rebuilds it as xi = Omega_f32 mu from the exact mean ``mu`` (sent in
  float64), so the decoded posterior has exactly the sender's mean, and only its covariance
  moves, by float32 rounding: marginal variances within 0.1 % of the full form on the bench
  maps (``fleet bench merge`` reports the spread). Rounding Omega directly and keeping xi would
  move the mean by centimetres on a 1000-landmark map: its weakest direction (the whole map's
  anchoring) has 2e-6 of the diagonal's information.
- **Shuffle and zlib.** Each array's bytes are regrouped by significance (all first bytes,
  then all second bytes, ...: the "shuffle" filter of HDF5 and Blosc) before zlib, which then
  finds the repeated exponents and index deltas: about 135 bytes per landmark in all.
- **Positive definite by construction.** ``pack`` decodes what it produced and validates it
  (``posterior.validate``: finite, symmetric, positive definite). A map whose float32 form is
  not positive definite travels in float64 (``dtype`` "f8"), with the same layout.

The sender merges with the decoded form of its own posterior (``roundtrip``), so every robot
fuses exactly the same numbers for every origin, its own included: consensus holds bit for bit.
"""

from __future__ import annotations

import zlib

import numpy as np
import scipy.sparse as sp

from fleetlib import msgs
from fleetlib.errors import MergeError

from . import posterior as P
from .posterior import LocalPosterior

DTYPES = {"f4": np.dtype("<f4"), "f8": np.dtype("<f8")}
ZLIB_LEVEL = 6
MAX_LANDMARKS = 1_000_000          # a larger map is refused before anything is allocated
MAX_LINKS_PER_BLOCK = 1_000        # (the SEIF keeps a few tens per landmark)

_UP3 = np.array([(r, c) for r in range(3) for c in range(r, 3)])      # pose diagonal block, upper
_UP2 = np.array([(0, 0), (0, 1), (1, 1)])                             # landmark diagonal block, upper


def _block_of(i: np.ndarray) -> np.ndarray:
    """Block of each state index: 0 for the pose (0..2), k + 1 for landmark k (3 + 2k, 4 + 2k)."""
    return np.where(i < 3, 0, (i - 3) // 2 + 1)


def _block_start(b: np.ndarray) -> np.ndarray:
    return np.where(b == 0, 0, 3 + 2 * (b - 1))


def _block_size(b: np.ndarray) -> np.ndarray:
    return np.where(b == 0, 3, 2)


def _pack_array(a: np.ndarray, dtype: np.dtype) -> bytes:
    """Little-endian ``dtype`` bytes of ``a``, byte-shuffled, zlib-compressed."""
    b = np.ascontiguousarray(a, dtype=dtype)
    shuffled = b.view(np.uint8).reshape(-1, dtype.itemsize).T.tobytes()
    return zlib.compress(shuffled, ZLIB_LEVEL)


def _unpack_array(data: bytes, dtype: np.dtype, count: int, what: str) -> np.ndarray:
    """Inverse of ``_pack_array``; exactly ``count`` items or MergeError (never decompresses
    more than the declared size: a compression bomb is refused, not expanded)."""
    want = count * dtype.itemsize
    d = zlib.decompressobj()
    try:
        out = d.decompress(data, want + 1)
    except zlib.error as e:
        raise MergeError(f"packed posterior: {what} is not zlib data ({e})") from None
    if len(out) != want or d.unconsumed_tail or d.unused_data or not d.eof:
        raise MergeError(f"packed posterior: {what} holds other than the {count} values declared")
    return np.frombuffer(out, dtype=np.uint8).reshape(dtype.itemsize, count).T.copy().view(dtype).reshape(-1)


def _layout(Omega: sp.spmatrix, nb: int):
    """(counts, link cols, values in layout order as float64) of the upper triangle of Omega."""
    U = sp.triu(Omega, format="coo")
    U.sum_duplicates()
    r, c, v = U.row.astype(np.int64), U.col.astype(np.int64), U.data
    br, bc = _block_of(r), _block_of(c)
    diag = br == bc
    # links: the off-diagonal block pairs present, in row-major order
    keys = np.unique(br[~diag] * nb + bc[~diag])
    lr, lc = keys // nb, keys % nb
    counts = np.bincount(lr, minlength=nb).astype(np.uint32)
    sizes = _block_size(lr) * 2                                 # 3x2 (pose row) or 2x2
    n_diag = 6 + 3 * (nb - 1)
    starts = n_diag + np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
    vals = np.zeros(n_diag + int(sizes.sum()))
    # diagonal blocks: upper-triangle position r*s - r(r-1)/2 + (c - r), local (r, c)
    rd, cd, bd = r[diag], c[diag], br[diag]
    s = _block_size(bd)
    ir, ic = rd - _block_start(bd), cd - _block_start(bd)
    pos = np.where(bd == 0, 0, 6 + 3 * (bd - 1)) + ir * s - ir * (ir - 1) // 2 + (ic - ir)
    vals[pos] = v[diag]
    # off-diagonal blocks: dense, row-major, columns of width 2 (landmark columns only)
    ro, co, bro, bco = r[~diag], c[~diag], br[~diag], bc[~diag]
    o = np.searchsorted(keys, bro * nb + bco)
    vals[starts[o] + (ro - _block_start(bro)) * 2 + (co - _block_start(bco))] = v[~diag]
    return counts, lc.astype(np.uint32), vals


def _omega(nb: int, counts: np.ndarray, cols: np.ndarray, vals: np.ndarray) -> sp.csr_matrix:
    """Symmetric Omega (n = 1 + 2 nb) from the layout (structure already checked)."""
    n = 3 + 2 * (nb - 1)
    # diagonal blocks
    rows = [_UP3[:, 0]]
    colz = [_UP3[:, 1]]
    if nb > 1:
        base = 3 + 2 * np.arange(nb - 1)
        rows.append((base[:, None] + _UP2[None, :, 0]).reshape(-1))
        colz.append((base[:, None] + _UP2[None, :, 1]).reshape(-1))
    lr = np.repeat(np.arange(nb), counts.astype(np.int64))
    lc = cols.astype(np.int64)
    # pose links (row block 0): 3x2 each; landmark links: 2x2 each
    for sel, sr in ((lr == 0, 3), (lr > 0, 2)):
        if not np.any(sel):
            continue
        r0 = _block_start(lr[sel])
        c0 = _block_start(lc[sel])
        ii, jj = np.divmod(np.arange(sr * 2), 2)
        rows.append((r0[:, None] + ii[None, :]).reshape(-1))
        colz.append((c0[:, None] + jj[None, :]).reshape(-1))
    rows_a = np.concatenate(rows)
    cols_a = np.concatenate(colz)
    # vals are in the same order: diagonal blocks, then pose links, then landmark links (a
    # pose link row-sorts before every landmark link)
    strict = rows_a != cols_a
    keep = vals != 0.0
    m_s = keep & strict
    R = np.concatenate([rows_a[keep], cols_a[m_s]])
    C = np.concatenate([cols_a[keep], rows_a[m_s]])
    V = np.concatenate([vals[keep], vals[m_s]])
    return sp.csr_matrix((V, (R, C)), shape=(n, n))


def to_packed(post: LocalPosterior, dtype: str = "f4") -> msgs.PackedPosterior:
    """The packed message of ``post`` in ``dtype`` (no check that it decodes positive
    definite: ``pack`` does that)."""
    dt = DTYPES[dtype]
    nb = len(post.ids) + 1
    counts, cols, vals = _layout(post.Omega, nb)
    return msgs.PackedPosterior(
        stamp=float(post.stamp), frame=post.frame, robot=post.robot, version=int(post.version),
        landmarks=len(post.ids), links=int(cols.size), dtype=dtype,
        ids=_pack_array(post.ids, np.dtype("<i8")), mu=_pack_array(post.mu, np.dtype("<f8")),
        counts=_pack_array(counts, np.dtype("<u4")), cols=_pack_array(cols, np.dtype("<u4")),
        vals=_pack_array(vals, dt), anchor=None if post.anchor is None else [float(x) for x in post.anchor])


def from_packed(msg: msgs.PackedPosterior) -> LocalPosterior:
    """Decode and validate a packed posterior; MergeError with a reason on anything wrong."""
    who = f"packed posterior of {msg.robot!r}"
    N, M = int(msg.landmarks), int(msg.links)
    if msg.dtype not in DTYPES:
        raise MergeError(f"{who}: dtype {msg.dtype!r} is neither 'f4' nor 'f8'")
    if not 0 <= N <= MAX_LANDMARKS:
        raise MergeError(f"{who}: {N} landmarks (0 to {MAX_LANDMARKS} accepted)")
    nb = N + 1
    if not 0 <= M <= min(nb * (nb - 1) // 2, MAX_LINKS_PER_BLOCK * nb):
        raise MergeError(f"{who}: {M} links is impossible for {N} landmarks")
    ids = _unpack_array(msg.ids, np.dtype("<i8"), N, "ids").astype(np.int64)
    mu = _unpack_array(msg.mu, np.dtype("<f8"), 3 + 2 * N, "mu").astype(float)
    counts = _unpack_array(msg.counts, np.dtype("<u4"), nb, "counts").astype(np.int64)
    cols = _unpack_array(msg.cols, np.dtype("<u4"), M, "cols").astype(np.int64)
    if int(counts.sum()) != M:
        raise MergeError(f"{who}: link counts add up to {int(counts.sum())}, not the {M} declared")
    lr = np.repeat(np.arange(nb), counts)
    if M and (np.any(cols <= lr) or np.any(cols >= nb)):
        raise MergeError(f"{who}: a link's block column is not right of its row or is out of range")
    if M > 1 and np.any((lr[1:] == lr[:-1]) & (cols[1:] <= cols[:-1])):
        raise MergeError(f"{who}: link columns do not rise within a row (a duplicate link)")
    n_vals = 6 + 3 * N + 6 * int(counts[0]) + 4 * (M - int(counts[0]))
    vals = _unpack_array(msg.vals, DTYPES[msg.dtype], n_vals, "vals").astype(float)
    if not (np.all(np.isfinite(vals)) and np.all(np.isfinite(mu))):
        raise MergeError(f"{who}: non-finite number (NaN or inf) in Omega or mu")
    Omega = _omega(nb, counts, cols, vals)
    # xi = Omega mu: the decoded posterior has exactly the sender's mean
    post = LocalPosterior(robot=msg.robot, frame=msg.frame, ids=ids, Omega=Omega, xi=Omega @ mu, mu=mu,
                          version=int(msg.version), stamp=float(msg.stamp),
                          anchor=None if msg.anchor is None else tuple(float(x) for x in msg.anchor))
    return P.validate(post)


def pack(post: LocalPosterior) -> tuple[bytes, LocalPosterior]:
    """(wire bytes, the posterior a receiver decodes from them): float32 values when that
    form is a valid posterior (positive definite), float64 otherwise."""
    data = msgs.encode(to_packed(post, "f4"))
    try:
        return data, from_packed(msgs.decode(data, msgs.PackedPosterior))
    except MergeError:
        data = msgs.encode(to_packed(post, "f8"))
        return data, from_packed(msgs.decode(data, msgs.PackedPosterior))


def decode_posterior(data: bytes) -> LocalPosterior:
    """A posterior query's reply in either form: ``PackedPosterior/1`` (agents) or the
    contract's ``Posterior/1`` (an implementation that ignores the ``form`` parameter).
    MessageError or MergeError with a reason on anything wrong."""
    if msgs.schema_of(data) == msgs.Posterior.SCHEMA:
        return P.from_msg(msgs.decode(data, msgs.Posterior))
    return from_packed(msgs.decode(data, msgs.PackedPosterior))


def roundtrip(post: LocalPosterior) -> LocalPosterior:
    """``post`` as every receiver sees it after the packed wire form (see ``pack``)."""
    return pack(post)[1]
