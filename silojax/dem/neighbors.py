"""Neighbour strategies: all pairs, or a jax-md cell list.

Both give a dense table ``idx [N, K]`` of candidate partners per particle, with N as the
empty-slot sentinel, so one contact kernel serves both and the tangential springs live in
an array ``[N, K]`` aligned with the slots (no per-step scatter).

- ``all-pairs``: K = N − 1, built once; for small scenes (a few hundred discs) it costs
  less than any list maintenance and never rebuilds.
- ``cell-list``: jax-md's ``partition.neighbor_list`` (Dense format, cell list) with cutoff
  2 r_max + skin. jax-md is built with ``dr_threshold = 0`` so that its update always
  rebuilds: silojax decides *when* (any particle moved more than skin/2 since the last
  build), once per batch in batched runs: vmapping jax-md's own update would turn its cond
  into a select and rebuild every member every step.
  Capacity overflow is reported by jax-md's error bits and handled by the runner.

When slots are rebuilt, each contact's spring moves with it: ``remap_history`` looks up
every new (i, j) slot among i's old slots.

With a cell list, the walls have a list too: the particles whose centre lies within
R_i + skin of a wall at the last rebuild (``near_walls``), so that the wall terms, the wall
sensors and the implicit dashpot's wall blocks work on those rows alone, not on all N. Between
rebuilds no particle moves more than skin/2, so no other can reach a wall. Its capacity is
fixed by the list's shape and grows on overflow, as the neighbour slots do.
"""
from __future__ import annotations

import dataclasses
import functools
import importlib
import math
from types import ModuleType

import jax.numpy as jnp
import numpy as np
from numpy.typing import ArrayLike

from silojax.core import geometry

STRATEGIES = ("all-pairs", "cell-list", "auto")


def jax_md_partition() -> ModuleType:
    """jax-md's ``partition`` module, imported without running the package's ``__init__``.

    ``import jax_md`` imports every jax-md module, and ``rigid_body`` computes shapes when it
    is imported: about 12 s and 200 small compilations per process, which every silojax
    command, notebook kernel and test worker paid. silojax needs only ``partition`` (and
    the ``space``, ``util`` and ``dataclasses`` it imports). When jax-md is not imported
    yet, its package is registered bare, with its submodules loaded on first access, so a
    later ``import jax_md`` and ``jax_md.energy`` still work.
    """
    import importlib
    import importlib.util
    import sys
    import types

    if "jax_md" not in sys.modules:
        spec = importlib.util.find_spec("jax_md")
        pkg = types.ModuleType("jax_md")
        pkg.__spec__, pkg.__path__, pkg.__file__ = spec, list(spec.submodule_search_locations), spec.origin
        pkg.__getattr__ = lambda name: importlib.import_module(f"jax_md.{name}")
        sys.modules["jax_md"] = pkg
    return importlib.import_module("jax_md.partition")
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
def jaxmd_neighbor_fn(box: tuple, cutoff: float, capacity_multiplier: float) -> object:
    """jax-md neighbour functions for free space in [0, box] (cached: its update_fn is
    static pytree metadata of the list, so the same object must be reused across chunks)."""
    partition = jax_md_partition()
    displacement, _ = importlib.import_module("jax_md.space").free()
    return partition.neighbor_list(
        displacement,
        np.asarray(box, dtype=np.float64),
        r_cutoff=float(cutoff),
        dr_threshold=0.0,
        capacity_multiplier=float(capacity_multiplier),
        format=partition.NeighborListFormat.Dense,
    )


def dense_cell_capacity(cutoff: float, r_min: float) -> int:
    """Cell-list capacity for a dense bed: twice the discs of radius ``r_min`` that fit in a
    cell (side ≈ the cutoff) at hexagonal packing (0.9069)."""
    return max(2, math.ceil(2.0 * 0.9069 * (1.05 * cutoff) ** 2 / (math.pi * r_min**2)))


def allocate(nfn: object, position: ArrayLike, extra_slots: int = 0, min_cell_capacity: int = 0) -> object:
    """``nfn.allocate`` with ``extra_slots`` more neighbour slots per particle (K) but the
    cell capacity the positions need (at least ``min_cell_capacity``).

    jax-md adds ``extra_capacity`` to the cell capacity as well as to K; every candidate
    cell then holds that many more entries, and a rebuild at 7,500 discs went from 32 to
    80 ms with 10 extra slots. The cell capacity is only a buffer size: too small shows as
    an overflow, which the runner handles by re-allocating.
    """
    nb = nfn.allocate(position, extra_capacity=int(extra_slots))
    if nb.cell_list_capacity is None:
        return nb
    # jax-md added extra_slots to the capacity the positions need: take it back off, rather
    # than allocating a second time (op by op, about half a second of a small scene's set-up)
    natural = nb.cell_list_capacity - int(extra_slots)
    # the 9 cells around a particle must offer at least K candidates
    cap = max(natural, int(min_cell_capacity), math.ceil(nb.idx.shape[1] / 9))
    if cap == nb.cell_list_capacity:
        return nb
    return dataclasses.replace(nb, cell_list_capacity=cap)


def overflowed(nbrs: object) -> bool:
    """Whether the list (or any member of a batch of lists) overflowed."""
    return bool(np.any(np.asarray(nbrs.did_buffer_overflow)))


def overflow_kind(nbrs: object) -> tuple[bool, bool]:
    """(neighbour slots K overflowed, cell list overflowed) from jax-md's error bits."""
    PEC = jax_md_partition().PartitionErrorCode

    code = int(nbrs.error.code)
    return bool(code & PEC.NEIGHBOR_LIST_OVERFLOW), bool(code & PEC.CELL_LIST_OVERFLOW)


def remap_history(old_idx: jnp.ndarray, old_hist: jnp.ndarray, new_idx: jnp.ndarray, n: int) -> jnp.ndarray:
    """Carry per-slot springs from ``old_idx`` slots to ``new_idx`` slots (same i, same j)."""
    match = (new_idx[:, :, None] == old_idx[:, None, :]) & (new_idx[:, :, None] < n)
    return jnp.sum(jnp.where(match, old_hist[:, None, :], 0.0), axis=-1)


# --------------------------------------------------------------------------- the walls' list
NEAR_WALL_MULTIPLIER = 1.5  # capacity over the particles near the walls now (as jax-md's)
NEAR_WALL_MAX_SHARE = 0.5  # of the particles: above that the dense wall terms cost less


def near_wall_mask(position: ArrayLike, radius: ArrayLike, active: ArrayLike, wall_a: ArrayLike,
                   wall_b: ArrayLike, skin: float) -> jnp.ndarray:
    """[N] bool: active particles whose centre is within R_i + skin of any wall (m); NumPy
    in, NumPy out (the host's list), JAX otherwise (a rebuild's)."""
    xp = np if all(isinstance(v, np.ndarray) for v in (position, radius, active, wall_a, wall_b)) else jnp
    x, y = position[:, 0:1], position[:, 1:2]
    a, b = wall_a, wall_b
    px, py, _ = geometry.closest_point_xy(x, y, a[None, :, 0], a[None, :, 1], b[None, :, 0], b[None, :, 1])
    d2 = (x - px) ** 2 + (y - py) ** 2
    reach = radius[:, None] + skin
    return active & xp.any(d2 < reach * reach, 1)


def near_walls(position: ArrayLike, radius: ArrayLike, active: ArrayLike, wall_a: ArrayLike, wall_b: ArrayLike,
               skin: float, capacity: int) -> tuple[jnp.ndarray, jnp.ndarray]:
    """(rows [capacity] int32, count): the particles of ``near_wall_mask`` in ascending order,
    the rest of the rows N (past the last particle: gathers fill, scatters drop them), and
    how many there are; more than ``capacity`` is an overflow (the rows then miss some)."""
    mask = near_wall_mask(position, radius, active, wall_a, wall_b, skin)
    n = mask.shape[0]
    (rows,) = jnp.nonzero(mask, size=capacity, fill_value=n)
    return rows.astype(jnp.int32), jnp.sum(mask, dtype=jnp.int32)


def near_wall_capacity(count: int, wall_a: ArrayLike, wall_b: ArrayLike, r_min: float, n: int) -> int:
    """Rows for the walls' list: ``NEAR_WALL_MULTIPLIER`` × the particles near the walls now,
    and at least a row of the smallest discs along every wall (Σ L_w / 2 r_min, × 1.25 for a
    loose row), so that a silo filled from empty does not grow it by overflow; in multiples
    of 64, at most n. ``count``: ``near_walls``' count at the positions it starts from."""
    a, b = np.asarray(wall_a, float).reshape(-1, 2), np.asarray(wall_b, float).reshape(-1, 2)
    row = 1.25 * float(np.sum(np.hypot(*(b - a).T))) / (2.0 * r_min)
    need = max(NEAR_WALL_MULTIPLIER * count, row, 1.0)
    return int(min(n, 64 * math.ceil(need / 64)))
