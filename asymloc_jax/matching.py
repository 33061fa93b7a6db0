"""Mutual nearest-neighbour matching (parameter-free, as AsymLoc matches student and teacher).

`match_mnn` is jittable, written for one pair, and computes the similarity in row blocks
with `lax.scan` so memory stays O(block * M): N = M = 20000 never holds the 400M-entry
matrix. Within a block, nearest neighbours are found with max reductions, an equality
mask and a small matmul against [index, 1] (XLA's CPU argmax is a slow variadic reduce);
an exact tie for the maximum is ambiguous and left unmatched.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

DEFAULT_BLOCK = 512


def _block_size(n, block):
    return max(1, min(block, n))


def match_mnn(desc0, desc1, mask0=None, mask1=None, min_similarity=None, *,
              block_size=DEFAULT_BLOCK, return_scores=False):
    """Mutual nearest neighbours by dot-product similarity.

    Args:
      desc0: [N, D]; desc1: [M, D] (L2-normalised for cosine similarity).
      mask0: [N] bool or None; mask1: [M] bool or None (False entries never match).
      min_similarity: optional scalar; matches with a lower similarity become -1.
      block_size: rows per block (static).
      return_scores: also return the similarity of each match.
    Returns:
      matches0 [N] int32, index into desc1 or -1 (and scores0 [N] if asked).
    """
    n, m = desc0.shape[0], desc1.shape[0]
    if n == 0 or m == 0:
        out = jnp.full((n,), -1, jnp.int32)
        return (out, jnp.zeros((n,), jnp.float32)) if return_scores else out
    mask0 = jnp.ones((n,), bool) if mask0 is None else jnp.asarray(mask0, bool)
    mask1 = jnp.ones((m,), bool) if mask1 is None else jnp.asarray(mask1, bool)
    # NaN descriptors never match.
    mask0 = mask0 & jnp.all(jnp.isfinite(desc0), axis=-1)
    mask1 = mask1 & jnp.all(jnp.isfinite(desc1), axis=-1)
    d0 = jnp.where(mask0[:, None], desc0, 0.0)
    d1 = jnp.where(mask1[:, None], desc1, 0.0)
    b = _block_size(n, block_size)
    nb = -(-n // b)
    pad = nb * b - n
    d0p = jnp.pad(d0, ((0, pad), (0, 0))).reshape(nb, b, -1)
    m0p = jnp.pad(mask0, (0, pad)).reshape(nb, b)
    neg = jnp.asarray(-jnp.inf, jnp.float32)

    w_cols = jnp.stack([jnp.arange(m, dtype=jnp.float32), jnp.ones((m,), jnp.float32)], 1)
    w_rows = jnp.stack([jnp.arange(b, dtype=jnp.float32), jnp.ones((b,), jnp.float32)], 0)

    def unique_arg(hit, weights, axis):
        """Index of the single True along `axis` of hit, -1 when none or several."""
        if axis == 1:
            r = hit.astype(jnp.float32) @ weights  # [b, 2] (index sum, count)
            idx, cnt = r[:, 0], r[:, 1]
        else:
            r = weights @ hit.astype(jnp.float32)  # [2, m]
            idx, cnt = r[0], r[1]
        return jnp.where(cnt == 1, idx.astype(jnp.int32), -1)

    def body(carry, xs):
        col_max, col_arg = carry
        blk, bmask, start = xs
        sim = jnp.dot(blk, d1.T, preferred_element_type=jnp.float32)
        sim = jnp.where(bmask[:, None] & mask1[None, :], sim, neg)
        row_max = jnp.max(sim, axis=1)
        row_arg = unique_arg(sim == row_max[:, None], w_cols, 1)
        bcol_max = jnp.max(sim, axis=0)
        bcol_arg = unique_arg(sim == bcol_max[None, :], w_rows, 0)
        better = bcol_max > col_max
        tie = (bcol_max == col_max) & jnp.isfinite(bcol_max)
        col_arg = jnp.where(better, jnp.where(bcol_arg >= 0, bcol_arg + start, -1),
                            jnp.where(tie, -1, col_arg))
        col_max = jnp.where(better, bcol_max, col_max)
        return (col_max, col_arg), (row_arg, row_max)

    starts = jnp.arange(nb, dtype=jnp.int32) * b
    init = (jnp.full((m,), -jnp.inf, jnp.float32), jnp.full((m,), -1, jnp.int32))
    (_, col_arg), (row_arg, row_max) = jax.lax.scan(body, init, (d0p, m0p, starts))
    row_arg, row_max = row_arg.reshape(-1)[:n], row_max.reshape(-1)[:n]
    mutual = (row_arg >= 0) & (col_arg[jnp.clip(row_arg, 0)] == jnp.arange(n, dtype=jnp.int32))
    ok = mutual & mask0 & (row_max > neg)
    if min_similarity is not None:
        ok = ok & (row_max >= min_similarity)
    matches0 = jnp.where(ok, row_arg, -1).astype(jnp.int32)
    if return_scores:
        return matches0, jnp.where(ok, row_max, 0.0)
    return matches0


@functools.partial(jax.jit, static_argnames=("block_size",))
def _jit_match(desc0, desc1, mask0, mask1, min_similarity, block_size):
    return match_mnn(desc0, desc1, mask0, mask1, min_similarity=min_similarity,
                     block_size=block_size, return_scores=True)


HOST_MIN_ROWS = 256


def padded_rows(n, minimum=HOST_MIN_ROWS):
    """Row bucket of the host helper: the smallest minimum * 2^k or 1.5 * minimum * 2^k
    that holds n rows. Keypoint counts vary from image to image, and each new (N, M)
    would compile (and keep) another program; with the buckets 19 sizes per side cover
    everything up to 131,072 rows, for at most 1.5x the rows."""
    p = minimum
    while True:
        if n <= p:
            return p
        if n <= p * 3 // 2:
            return p * 3 // 2
        p *= 2


def _pad_rows(x, rows):
    out = np.zeros((rows, x.shape[1]), np.float32)
    out[:len(x)] = x
    return out, np.arange(rows) < len(x)


def matches_to_pairs(matches0):
    """matches0 [N] (-1 unmatched) -> [K, 2] int64 (i, j) pairs (host)."""
    matches0 = np.asarray(matches0)
    i = np.nonzero(matches0 >= 0)[0]
    return np.stack([i, matches0[i]], axis=-1).astype(np.int64)


def match_mnn_numpy(desc0, desc1, min_similarity=None, block_size=DEFAULT_BLOCK,
                    return_scores=False):
    """Host helper: NumPy [N, D], [M, D] -> [K, 2] int64 index pairs (and [K] scores).

    Descriptors holding NaN or Inf are refused with a ValueError naming the side and the
    row count (a broken model or file, never silently unmatched).

    Both sides are zero-padded to `padded_rows` buckets with masks (padded rows never
    match), so matching many images with different keypoint counts reuses a bounded set
    of compiled programs."""
    desc0 = np.asarray(desc0, np.float32)
    desc1 = np.asarray(desc1, np.float32)
    for name, d in (("desc0", desc0), ("desc1", desc1)):
        if d.ndim != 2:
            raise ValueError(f"{name} must be [N, D], got shape {d.shape}")
    if desc0.shape[1] != desc1.shape[1]:
        raise ValueError(f"descriptor dimensions differ: {desc0.shape[1]} vs "
                         f"{desc1.shape[1]} (a student must emit its teacher's D)")
    for name, d in (("desc0", desc0), ("desc1", desc1)):
        bad = ~np.all(np.isfinite(d), axis=1)
        if bad.any():  # refused, not silently unmatched: NaN rows mean a broken model
            raise ValueError(f"{name} has {int(bad.sum())} of {len(d)} descriptor rows "
                             f"with NaN or Inf (first: row {int(np.argmax(bad))})")
    if len(desc0) == 0 or len(desc1) == 0:
        pairs = np.zeros((0, 2), np.int64)
        return (pairs, np.zeros((0,), np.float32)) if return_scores else pairs
    ms = -np.inf if min_similarity is None else float(min_similarity)
    (d0, mask0), (d1, mask1) = (_pad_rows(d, padded_rows(len(d))) for d in (desc0, desc1))
    m0, s0 = jax.device_get(_jit_match(d0, d1, mask0, mask1, ms, block_size))
    pairs = matches_to_pairs(m0[:len(desc0)])
    return (pairs, s0[pairs[:, 0]]) if return_scores else pairs
