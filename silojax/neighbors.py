"""Neighbour strategies (SPEC brief "Neighbour lists"): all pairs, or a jax-md cell list.

Both give a dense table ``idx [N, K]`` of candidate partners per particle, with N as the
empty-slot sentinel, so one contact kernel serves both and the tangential springs live in
an array ``[N, K]`` aligned with the slots (no per-step scatter).

- ``all-pairs``: K = N − 1, built once; for small scenes (a few hundred discs) it costs
  less than any list maintenance and never rebuilds.
- ``cell-list``: jax-md's ``partition.neighbor_list`` (Dense format, cell list) with cutoff
  2 r_max + skin. jax-md is built with ``dr_threshold = 0`` so that its update always
  rebuilds: silojax decides *when* (any particle moved more than skin/2 since the last
  build), once per batch in batched runs, which avoids the vmap trap of PERF-NOTES.
  Capacity overflow is reported by jax-md's error bits and handled by the runner.

When slots are rebuilt, each contact's spring moves with it: ``remap_history`` looks up
every new (i, j) slot among i's old slots.
"""
from __future__ import annotations

import functools

import jax.numpy as jnp
import numpy as np

STRATEGIES = ("all-pairs", "cell-list", "auto")
ALL_PAIRS_MAX = 64  # "auto" uses all pairs up to this many particles (K = N − 1 slots)


def choose(strategy: str, n: int) -> str:
    if strategy not in STRATEGIES:
        raise ValueError(f"neighbors.strategy = {strategy!r}: allowed {STRATEGIES}")
    if strategy == "auto":
        return "all-pairs" if n <= ALL_PAIRS_MAX else "cell-list"
    return strategy


def all_pairs_idx(n: int) -> np.ndarray:
    """[N, N−1] table of every other particle."""
    j = np.arange(n)[None, :].repeat(n, 0)
    mask = ~np.eye(n, dtype=bool)
    return j[mask].reshape(n, max(n - 1, 0)).astype(np.int32) if n > 1 else np.full((n, 1), n, np.int32)


@functools.lru_cache(maxsize=32)
def jaxmd_neighbor_fn(box: tuple, cutoff: float, capacity_multiplier: float):
    """jax-md neighbour functions for free space in [0, box] (cached: its update_fn is
    static pytree metadata of the list, so the same object must be reused across chunks)."""
    from jax_md import partition, space  # lazy: jax-md is slow to import

    displacement, _ = space.free()
    return partition.neighbor_list(
        displacement,
        np.asarray(box, dtype=np.float64),
        r_cutoff=float(cutoff),
        dr_threshold=0.0,
        capacity_multiplier=float(capacity_multiplier),
        format=partition.NeighborListFormat.Dense,
    )


def overflowed(nbrs) -> bool:
    return bool(nbrs.did_buffer_overflow)


def remap_history(old_idx, old_hist, new_idx, n: int):
    """Carry per-slot springs from ``old_idx`` slots to ``new_idx`` slots (same i, same j)."""
    match = (new_idx[:, :, None] == old_idx[:, None, :]) & (new_idx[:, :, None] < n)
    return jnp.sum(jnp.where(match, old_hist[:, None, :], 0.0), axis=-1)
