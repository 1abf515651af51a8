"""Timing of one pairwise merge against map size, for `fleet bench merge` (pure; no I/O).

Calls only merger's public functions, so a change of their signatures is easy to follow:
``packed.to_packed``, ``packed.decode_posterior``, ``fleetlib.msgs.encode`` / ``decode``
(the wire form agents exchange), ``posterior.to_msg`` (the contract form, for its size),
``align.align_posteriors`` (T_self_peer from the common landmarks) and ``fusion.fuse`` (the
fused map).

Every figure is the median over ``repeats`` calls, each after a ``gc.collect()`` and with the
collector disabled during the call (as ``fleet bench seif`` times a step).
"""

from __future__ import annotations

import gc
import time

import numpy as np
import scipy.sparse as sp

from fleetlib import msgs

from . import align, fusion, packed, posterior


def median_ms(fn, repeats: int) -> tuple[float, object]:
    """(median wall time in ms of ``fn()`` over ``repeats`` calls, the last result)."""
    times = []
    out = None
    for _ in range(max(1, repeats)):
        gc.collect()
        gc.disable()
        try:
            t0 = time.perf_counter()
            out = fn()
            times.append(time.perf_counter() - t0)
        finally:
            gc.enable()
    return float(np.median(times) * 1e3), out


def time_case(self_post: posterior.LocalPosterior, peer_post: posterior.LocalPosterior, T_true=None,
              repeats: int = 5, marginals_max: int = 100, variance_max: int = 1000) -> dict:
    """Figures of one case: wire form of ``peer_post`` (the packed form agents exchange:
    encode, size, decode with validation; the contract form's size; the packed form's
    marginal variances over the full form's, up to ``variance_max`` landmarks),
    alignment of the two posteriors, fusion (information form and exact mean; with the
    marginal covariances too up to ``marginals_max`` landmarks per robot). ``T_true`` (the
    true T_self_peer, optional) reports how far the estimated transform is from it, and is
    the transform fused at when the alignment finds none ("aligned": false)."""
    n = len(peer_post.ids)
    # the form agents exchange (merger.packed); the contract's Posterior/1 alongside
    encode_ms, wire = median_ms(lambda: msgs.encode(packed.to_packed(peer_post)), repeats)
    decode_ms, got = median_ms(lambda: packed.decode_posterior(wire), repeats)
    contract = msgs.encode(posterior.to_msg(peer_post))
    align_ms, al = median_ms(lambda: align.align_posteriors(self_post, got), repeats)
    if al is None and T_true is None:
        raise RuntimeError(f"alignment found no transform at {n} landmarks and no true one was given")
    # fusion costs the same for any transform: without an alignment, fuse at the true one
    T = al.T_self_peer if al is not None else np.asarray(T_true, dtype=float)
    fuse_ms, fused = median_ms(lambda: fusion.fuse(self_post, [(got, T)], marginals=False), repeats)
    out = {
        "landmarks": n,
        "aligned": al is not None,
        "common": int(len(np.intersect1d(self_post.ids, peer_post.ids))),
        "fused_landmarks": len(fused.landmarks),
        "align_ms": align_ms,
        "fuse_ms": fuse_ms,
        "wire_bytes_per_landmark": len(wire) / n,
        "wire_bytes": len(wire),
        "wire_dtype": msgs.decode(wire, msgs.PackedPosterior).dtype,
        "contract_wire_bytes_per_landmark": len(contract) / n,
        "encode_ms": encode_ms,
        "decode_ms": decode_ms,
        "omega_nonzeros_per_landmark": float(sp.triu(peer_post.Omega).nnz / n),  # upper triangle
    }
    if T_true is not None and al is not None:
        out["align_translation_error_m"] = float(np.hypot(T[0] - T_true[0], T[1] - T_true[1]))
    if n <= variance_max:
        # what float32 did to the covariance: every marginal variance, packed over full
        ratio = np.diag(np.linalg.inv(got.Omega.toarray())) / np.diag(np.linalg.inv(peer_post.Omega.toarray()))
        out["packed_variance_ratio_min"] = float(ratio.min())
        out["packed_variance_ratio_max"] = float(ratio.max())
    if n <= marginals_max:
        out["fuse_with_marginals_ms"], _ = median_ms(lambda: fusion.fuse(self_post, [(got, T)]), max(1, repeats // 2))
    return out
