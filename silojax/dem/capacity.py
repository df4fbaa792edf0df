"""The neighbour list's and the walls' list's capacities between chunks: grown where a
chunk overflowed (``grow_neighbor_list``), fitted to a settled bed (``fit_neighbor_list``),
made anew for another scene (``remade_neighbor_list``), and given one shape across the
members of a batch (``common_neighbor_lists``). Each carries every tangential spring to its
new slot (``neighbors.remap_history``) and makes the walls' list at the same positions.
"""
from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from silojax.dem import engine, neighbors
from silojax.dem.model import Params, Scene, State


def common_neighbor_lists(states, n: int) -> list:
    """States whose jax-md neighbour lists share one slot count and cell capacity (static
    metadata of the list), so that they stack into one batch: extra slots are empty (index
    n) with zero springs, which changes no force."""
    if states[0].contacts.nbrs is None:
        return states
    states = _common_near_lists(states, n)
    K = max(int(s.contacts.nbrs.max_occupancy) for s in states)
    C = max(int(s.contacts.nbrs.cell_list_capacity or 0) for s in states) or None
    out = []
    for s in states:
        pad = K - s.contacts.idx.shape[1]
        idx = jnp.pad(s.contacts.idx, ((0, 0), (0, pad)), constant_values=n)
        hist = jnp.pad(s.contacts.hist_pp, ((0, 0), (0, pad)))
        # every allocate makes new cell-list closures over the same box and cell size
        nb = dataclasses.replace(s.contacts.nbrs, idx=idx, max_occupancy=K, cell_list_capacity=C,
                                 cell_list_fn=states[0].contacts.nbrs.cell_list_fn)
        out.append(s.replace(contacts=s.contacts.replace(nbrs=nb, idx=idx, hist_pp=hist)))
    return out


def _common_near_lists(states, n: int) -> list:
    """States whose walls' lists have one number of rows (empty rows N), or none where any
    state has none (the wall terms over every particle: the same forces)."""
    if all(s.contacts.near is None for s in states):
        return states
    if any(s.contacts.near is None for s in states):
        return [s.replace(contacts=s.contacts.replace(near=None, near_count=None)) for s in states]
    M = max(s.contacts.near.shape[0] for s in states)
    return [s.replace(contacts=s.contacts.replace(
        near=jnp.pad(s.contacts.near, (0, M - s.contacts.near.shape[0]), constant_values=n))) for s in states]


def grow_neighbor_list(scene: Scene, params: Params, st: State, slots: bool = True, cells: bool = False) -> State:
    """Re-allocate the cell list at ``st``'s positions with more neighbour slots (``slots``)
    and/or a larger cell capacity (``cells``), carrying the springs to the new slots; the
    walls' list is made anew, with the rows its overflow asked for (neither flag: only that)."""
    nfn, pos = _list_at(scene, st)
    k_old = st.contacts.idx.shape[1]
    cap_old = st.contacts.nbrs.cell_list_capacity or 0
    cap = cap_old + max(1, cap_old // 2) if cells else cap_old
    extra = max(2, k_old // 2) if slots else max(0, k_old - int(nfn.allocate(pos).idx.shape[1]))
    while True:
        nb = neighbors.allocate(nfn, pos, extra, cap)
        if not slots or nb.idx.shape[1] > k_old or nb.idx.shape[1] >= scene.n - 1:
            break
        extra *= 2
    return _with_list(scene, params, st, nb)


def _list_at(scene: Scene, st: State):
    """(jax-md neighbour functions of ``scene``, ``st``'s positions in the list's frame)."""
    nfn = neighbors.jaxmd_neighbor_fn(scene.box, scene.cutoff, scene.capacity_multiplier)
    return nfn, st.position - jnp.asarray(scene.origin, st.position.dtype)


def _with_list(scene: Scene, params: Params, st: State, nb) -> State:
    """``st`` with the neighbour list ``nb`` built at its positions, the springs carried to its
    slots, and the walls' list made there too."""
    hist = neighbors.remap_history(st.contacts.idx, st.contacts.hist_pp, nb.idx, scene.n)
    st = st.replace(contacts=st.contacts.replace(nbrs=nb, idx=nb.idx, hist_pp=hist, ref_pos=st.position))
    return engine.with_near_walls(scene, params, st)


def remade_neighbor_list(scene: Scene, params: Params, st: State, slots: int = 0, cell_capacity: int = 0) -> State:
    """``st`` with a neighbour list made anew for ``scene`` at its positions, with at least
    ``slots`` slots (and cell capacity), every spring carried to its new slot. ``st.contacts.idx``
    must mark empty slots with ``scene.n``."""
    if scene.neighbor != "cell-list":
        idx = jnp.asarray(neighbors.all_pairs_idx(scene.n))
        hist = neighbors.remap_history(st.contacts.idx, st.contacts.hist_pp, idx, scene.n)
        return st.replace(contacts=st.contacts.replace(nbrs=None, idx=idx, ref_pos=st.position, hist_pp=hist))
    nfn, pos = _list_at(scene, st)
    nb = neighbors.allocate(nfn, pos, 0, cell_capacity)
    if nb.idx.shape[1] < slots:
        nb = neighbors.allocate(nfn, pos, slots - nb.idx.shape[1], cell_capacity)
    return _with_list(scene, params, st, nb)


def fit_neighbor_list(scene: Scene, params: Params, st: State, shrink_below: float = 2 / 3) -> State:
    """``st`` with its cell list re-allocated at its positions with the slots they need now
    (jax-md's allocate: the fullest row × ``capacity_multiplier``), the springs carried to
    the new slots, where that is at most ``shrink_below`` of the slots it has; else ``st``.

    Every slot costs in every step (the pair terms are O(N K), the history remap O(N K²)),
    and the runner only ever grows K. A settled bed keeps the slots that were given for its
    settling from a lattice (``init_state(..., neighbor_slots=10)``): a discharge's 7,500-disc
    bed came with K = 19 where no disc had more than 6 neighbours and an allocate gave 10. A
    later overflow grows the list again as usual (a recompile).
    The forces are the same (every pair within the cutoff is in either list); only the order
    of the zero-padded sums over slots changes, in the last bits.
    """
    if st.contacts.nbrs is None:
        return st
    nfn, pos = _list_at(scene, st)
    nb = neighbors.allocate(nfn, pos, 0, st.contacts.nbrs.cell_list_capacity or 0)
    if nb.idx.shape[1] > shrink_below * st.contacts.idx.shape[1]:
        return st
    return _with_list(scene, params, st, nb)
