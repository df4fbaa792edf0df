"""A fill's active prefix: during a fill only the slots below the inlet's next are active,
so a chunk runs on the first P slots (``prefix_slots``), taken from the whole table and put
back after (``take_prefix``, ``put_prefix``, ``chunk_on_prefix``): the same trajectory, to
round-off, for less work.
"""
from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from silojax.dem import inlet
from silojax.dem.model import Params, Scene, State

PREFIX_MIN = 256  # slots: the smallest prefix a fill's chunk runs on
PREFIX_MAX_SHARE = 0.8  # of the table: above that a prefix saves too little for its compile


def prefix_slots(scene: Scene, params: Params, st: State, steps: int, hold=None) -> int | None:
    """The particle slots a fill's chunk of ``steps`` steps needs, or None for all of them.

    An inlet inserts its queue in slot order, so during a fill only slots below
    ``inlet.next`` are active and every slot above is parked, touching nothing. A chunk can
    insert at most (owed + Q Δt_b × blocks) / v_min discs (each takes its volume from what is
    owed, and owed starts below twice the largest disc's), so it runs on the first P slots,
    P above ``next`` plus that bound: a power of two (at least ``PREFIX_MIN``) up to 1,024,
    then a multiple of 1,024, so that a fill compiles its chunk a few times. The slots are
    independent, so the prefix's trajectory is the full table's to round-off (XLA's
    arithmetic on a shorter table may differ in the last bit). A cell-list scene only (an
    all-pairs table lists every slot in every row), and only while P is at most
    ``PREFIX_MAX_SHARE`` of the table. For a batch (a leading case axis), the largest P over
    the cases not ``hold``.
    """
    if (scene.inlet_blocks is None or scene.outlet_blocks is not None or scene.neighbor != "cell-list"
            or scene.n < 2 * PREFIX_MIN):  # (an outlet parks discs anywhere in the table)
        return None
    ins, ip = st.inlet, params.inlet
    nxt, end, owed, rate, R = (np.atleast_1d(np.asarray(a)) for a in
                               jax.device_get((ins.next, ins.end, ins.owed, ip.rate, st.particles.radius)))
    R = R.reshape(-1, scene.n)
    rate = np.broadcast_to(rate, nxt.shape)
    need = 0
    for i in range(len(nxt)):
        if hold is not None and hold[i]:
            continue
        k, e = int(nxt[i]), int(end[i])
        if k < e:
            vmin = float(np.min(inlet.particle_volume(scene, R[i, k:e])))
            blocks = -(-steps // scene.inlet_blocks.every) + 1
            accrued = float(owed[i]) + float(rate[i]) * blocks * scene.inlet_blocks.every * scene.dt
            k = min(e, k + int(math.ceil(accrued / vmin)) + 1)
        need = max(need, k)
    # few sizes, since each compiles its chunk: powers of two, then multiples of 1,024
    p = max(PREFIX_MIN, 1 << max(0, need - 1).bit_length()) if need <= 1024 else -(-need // 1024) * 1024
    return p if p <= PREFIX_MAX_SHARE * scene.n else None


# (every leaf of State.particles is per slot: [N, ...])
_PER_PARTICLE_CONTACTS = ("ref_pos", "hist_pp", "hist_pw")


def _take(st: State, p: int) -> State:
    c, nb = st.contacts, st.contacts.nbrs
    nb = dataclasses.replace(nb, idx=jnp.minimum(nb.idx[:p], p), reference_position=nb.reference_position[:p])
    contacts = c.replace(idx=jnp.minimum(c.idx[:p], p), nbrs=nb, **{k: getattr(c, k)[:p] for k in _PER_PARTICLE_CONTACTS})
    if c.near is not None:  # (every row near a wall is active, so below p)
        contacts = contacts.replace(near=jnp.minimum(c.near, p))
    return st.replace(particles=jax.tree.map(lambda a: a[:p], st.particles), contacts=contacts,
                      inlet=st.inlet.replace(end=jnp.minimum(st.inlet.end, p)))


def _put(full: State, part: State) -> State:
    p, n = part.particles.radius.shape[0], full.particles.radius.shape[0]
    cat = lambda a, b: jnp.concatenate([b, a[p:]])  # noqa: E731
    back = lambda i: jnp.where(i >= p, n, i)  # noqa: E731
    fc, pc = full.contacts, part.contacts
    nb = dataclasses.replace(pc.nbrs, idx=cat(fc.nbrs.idx, back(pc.nbrs.idx)),
                             reference_position=cat(fc.nbrs.reference_position, pc.nbrs.reference_position))
    contacts = pc.replace(idx=cat(fc.idx, back(pc.idx)), nbrs=nb,
                          **{k: cat(getattr(fc, k), getattr(pc, k)) for k in _PER_PARTICLE_CONTACTS})
    if pc.near is not None:
        contacts = contacts.replace(near=back(pc.near))
    return part.replace(particles=jax.tree.map(cat, full.particles, part.particles), contacts=contacts,
                        inlet=part.inlet.replace(end=full.inlet.end))


@functools.partial(jax.jit, static_argnums=(1, 2))
def take_prefix(st: State, p: int, batched: bool = False) -> State:
    """The first ``p`` slots of ``st`` (``prefix_slots``; of each case with ``batched``),
    empty neighbour slots marked ``p``."""
    return jax.vmap(_take, (0, None))(st, p) if batched else _take(st, p)


@functools.partial(jax.jit, static_argnums=2)
def put_prefix(full: State, part: State, batched: bool = False) -> State:
    """``full`` with its first slots and every scalar from ``part`` (``take_prefix``'s, run on)."""
    return jax.vmap(_put)(full, part) if batched else _put(full, part)


def chunk_on_prefix(chunk, scene: Scene, start: State, p: int, hold=None):
    """(state, samples) of ``chunk(scene', state')`` run on the first ``p`` slots of
    ``start`` (``take_prefix``), put back into the whole table (``put_prefix``); with
    ``hold`` (a [B] mask) ``start`` is a batch. RuntimeError when a running fill reached the
    end of its prefix: ``prefix_slots``' bound would then be wrong. The samples' particle
    datasets hold the ``p`` slots (``pad_record`` appends the rest)."""
    batched = hold is not None
    part, rec = chunk(dataclasses.replace(scene, n=p), take_prefix(start, p, batched))
    nxt, end = (np.atleast_1d(np.asarray(a)) for a in jax.device_get((part.inlet.next, start.inlet.end)))
    live = np.ones(nxt.shape, bool) if hold is None else ~np.asarray(hold, bool)
    if np.any(live & (nxt >= p) & (end > p)):
        raise RuntimeError(f"a fill's chunk reached the end of its {p}-slot prefix (prefix_slots' bound "
                           "is wrong); run with prefix=False")
    return put_prefix(start, part, batched), rec


