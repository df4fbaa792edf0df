"""The runner: chunks of ``lax.scan`` steps driven from Python.

Between chunks it
- checks neighbour-list overflow and, if any, grows the capacity and re-runs the chunk
  from its start state (so no contact is ever dropped);
- checks the in-run diagnostics (NaN/inf, overlap, kinetic-energy blow-up, leaving the
  box); on failure it recomputes the last good state, writes what came before, saves a
  checkpoint and raises ``SimulationUnstable`` with time, step, particle and check;
- writes the chunk's samples (``io.ResultWriter``), a checkpoint, and the progress bar;
- with an inlet, says when it throttled during the chunk (or stops, ``inlet.InletBlocked``).
A run resumed from a checkpoint ends with the same result as an uninterrupted one.
"""
from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import time as _time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import NamedTuple, TypeVar

import jax
import jax.numpy as jnp
import numpy as np

from silojax import io
from silojax.dem import engine, inlet, neighbors, sensors, stability
from silojax.dem.model import FAIL_CODES, Params, Scene, State

T = TypeVar("T")  # a pytree: stack(trees) has the same structure with a leading axis

MAX_REGROW = 4  # neighbour-list re-allocations tried on a chunk that failed while overflowing


class SimulationUnstable(RuntimeError):
    """A run stopped by an in-run check; ``state`` is the last good state."""

    def __init__(self, message, *, time, step, particle, check, state):
        super().__init__(message)
        self.time, self.step, self.particle, self.check, self.state = time, step, particle, check, state


@dataclass
class RunResult:
    state: State
    samples: dict = field(default_factory=dict)
    path: str | None = None
    wall_time: float = 0.0
    steps: int = 0
    reallocations: int = 0
    report: dict | None = None
    stopped: str | None = None  # why ``until`` ended the run early
    particle_steps: float = 0.0  # Σ over chunks of steps × active particles (mean of its ends)

    @property
    def particle_steps_per_second(self) -> float:
        ps = self.particle_steps or int(np.sum(np.asarray(self.state.particles.active))) * self.steps
        return ps / self.wall_time if self.wall_time > 0 else float("nan")


# --------------------------------------------------------------------------- guard
def guard_report(scene: Scene, params: Params, state: State) -> dict:
    masses = np.unique(np.round(np.asarray(state.particles.mass), 15))
    return stability.stability_report(scene.integrator, scene.dt, params.pp, params.pw, masses,
                                      has_walls=scene.n_walls > 0, has_pairs=scene.n > 1)


def precision_inputs(scene: Scene, params: Params, state: State) -> tuple[float, float]:
    """(largest |coordinate| of the active particles, walls and bands, m; typical contact
    overlap, m) for ``stability.precision_report``: rounding grows with |x|, so the extent is
    measured from the origin of the coordinates, not the size of the domain."""
    act = np.asarray(state.particles.active)
    pts = [np.asarray(state.position)[act], np.asarray(params.wall_a), np.asarray(params.wall_b)]
    for band in (params.inlet, params.outlet):
        if band is not None:
            pts += [np.asarray(band.lower)[None], np.asarray(band.upper)[None]]
    pts = np.concatenate([p.reshape(-1, 2) for p in pts], 0)
    extent = float(np.max(np.abs(pts))) if pts.size else 0.0
    kn = ([float(params.pp.kn)] if scene.n > 1 else []) + ([float(params.pw.kn)] if scene.n_walls else [])
    speed = float(np.max(np.linalg.norm(np.asarray(state.velocity)[act], axis=1), initial=0.0))
    return extent, stability.typical_overlap(np.asarray(state.particles.mass), np.asarray(params.gravity), kn, speed)


# --------------------------------------------------------------------------- samples
def wall_static(scene: Scene, params: Params) -> dict:
    """Wall end points and the geometry of every sensor bin (for the results file)."""
    a, b = np.asarray(params.wall_a, float), np.asarray(params.wall_b, float)
    bins = list(scene.wall_bins)
    if not bins:
        return {"thickness": np.asarray(scene.thickness)}
    bin_wall = np.repeat(np.arange(len(bins)), bins)
    f0 = np.concatenate([np.arange(k) / k for k in bins])
    f1 = np.concatenate([np.arange(1, k + 1) / k for k in bins])
    bs = a[bin_wall] + f0[:, None] * (b - a)[bin_wall]
    be = a[bin_wall] + f1[:, None] * (b - a)[bin_wall]
    return {"walls/a": a, "walls/b": b, "walls/bins": np.asarray(bins), "walls/bin_wall": bin_wall,
            "walls/bin_start": bs, "walls/bin_end": be,
            "walls/bin_length": np.linalg.norm(be - bs, axis=1), "thickness": np.asarray(scene.thickness)}


def add_stresses(rec: dict, static: dict, thickness: float) -> dict:
    """Pressure and shear stress (Pa) on each bin: force / (bin length × thickness), docs/model.md."""
    if "walls/normal_force" in rec:
        area = static["walls/bin_length"] * thickness
        rec["walls/pressure"] = rec["walls/normal_force"] / area
        rec["walls/shear_stress"] = rec["walls/tangential_force"] / area
    return rec

def particle_record(st: State) -> dict:
    """The per-particle datasets of a sample (``particles/...``), [..., N, ...]."""
    return {"particles/position": st.position, "particles/velocity": st.velocity,
            "particles/angle": st.angle, "particles/angular_velocity": st.omega,
            "particles/radius": st.particles.radius, "particles/species": st.particles.species,
            "particles/layer": st.particles.layer, "particles/active": st.particles.active}


def contact_capacity(scene: Scene) -> int:
    """Rows of a sample's contact list (``engine.pair_contacts``): 3 N. Discs that barely
    overlap make a planar contact graph, which has at most 3 N − 6 edges, so only deep
    overlaps can fill the list (a jammed 2D packing has about 2 N contacts); ``run`` warns
    when a sample has more."""
    return 3 * scene.n


def sample_record(scene: Scene, params: Params, st: State, particles: bool = True, contacts: int = 0) -> dict:
    """The datasets of one sample; ``contacts`` > 0: also the particle–particle contacts, a
    list of that many rows (``engine.pair_contacts``)."""
    rec = {"time": st.time, "counts/active": jnp.sum(st.particles.active.astype(jnp.int32)),
           "counts/step": st.step, "counts/rebuilds": st.contacts.n_rebuilds}
    if particles:
        rec.update(particle_record(st))
    if contacts and scene.n > 1 and st.contacts.idx.shape[1] > 0:
        rec.update(engine.pair_contacts(scene, params, st, contacts))
    if scene.n_walls:
        mean = st.sensors.acc / jnp.maximum(st.sensors.steps, 1).astype(st.sensors.acc.dtype)
        rec.update({"walls/normal_force": mean[:, 0], "walls/tangential_force": mean[:, 1],
                    "walls/force": mean[:, 2:4]})
    below = jnp.inf
    if scene.inlet_blocks is not None:
        ins, ip = st.inlet, params.inlet
        below = ip.lower[1]
        rec.update({"inlet/inserted": ins.inserted, "inlet/inserted_volume": ins.inserted_volume,
                    "inlet/refused_volume": ins.refused_volume, "inlet/failed_attempts": ins.failed_attempts,
                    "inlet/target_volume": inlet.target_volume(ip, st.time)})
    if scene.outlet_blocks is not None:
        os_, op = st.outlet, params.outlet
        below = jnp.minimum(below, op.lower[1])
        rec.update({"outlet/removed": os_.removed, "outlet/removed_mass": os_.removed_mass,
                    "outlet/removed_volume": os_.removed_volume, "outlet/reentered": os_.reentered,
                    "outlet/waiting": jnp.sum(os_.waiting.astype(jnp.int32)),
                    "outlet/last_exit": os_.last_exit,
                    "outlet/mass_in_silo": jnp.sum(jnp.where(st.particles.active, st.particles.mass, 0.0))})
    rec["bed/height"] = sensors.bed_height(st, below)
    for k, v in engine.energies(scene, params, st).items():
        rec[f"energy/{k}"] = v
    return rec


def even_chunks(n_samples: int, per_chunk: int) -> int:
    """Samples per chunk: the largest divisor of ``n_samples`` up to ``per_chunk`` when it is at
    least half of it, so that every chunk has one length and one compiled program (a shorter
    last chunk is a second compile, 3-8 s); otherwise ``per_chunk`` and a shorter last one."""
    if n_samples <= per_chunk:
        return per_chunk
    d = next(k for k in range(per_chunk, 0, -1) if n_samples % k == 0)
    return d if 2 * d >= per_chunk else per_chunk


@functools.lru_cache(maxsize=64)
def chunk_function(scene: Scene, steps_per_sample: int, n_samples: int, particles: bool = True,
                   contacts: int = 0) -> Callable[[Params, State], tuple[State, dict]]:
    """jit(params, state) -> (state, samples) for ``n_samples`` samples of ``steps_per_sample``."""
    steps = engine.make_step(scene).steps  # forward only: a run is not differentiated

    def one_sample(params, st):
        st = sensors.cleared(st)
        st = steps(params, st, steps_per_sample)
        return st, sample_record(scene, params, st, particles, contacts)

    def chunk(params, st):
        return jax.lax.scan(lambda s, _: one_sample(params, s), st, None, length=n_samples)

    return jax.jit(chunk)


@functools.lru_cache(maxsize=16)
def steps_function(scene: Scene, n_steps: int) -> Callable[[Params, State], State]:
    step = engine.make_step(scene)[3]
    return jax.jit(lambda params, st: jax.lax.fori_loop(0, n_steps, lambda i, s: step(params, s), st))


def samples_to(steps: int, steps_per_sample: int) -> int:
    """Samples of ``steps_per_sample`` steps that cover ``steps``: the run reaches t_end,
    and passes it only when t_end is not a whole number of sample intervals. When the
    interval is not a whole number of steps (``sps`` rounded), t_end / interval lands a
    fraction of a step past a whole number; up to 1 % of an interval counts as reaching it
    (not as one more sample).
    """
    return max(0, math.ceil(steps / steps_per_sample - 0.01))


def _concrete(*trees) -> bool:
    return not any(isinstance(x, jax.core.Tracer) for t in trees for x in jax.tree.leaves(t))


def check_stable(scene: Scene, params: Params, state: State, batched: bool = False) -> None:
    """The stability guard of ``run`` for any entry point: raises ``stability.UnstableSetup``
    when Δt is above the bound of the contact laws and masses. A batch (params and states on
    a leading axis) is checked member by member, and the message names the first unstable
    one. Under a trace (``jax.grad`` or ``jax.vmap`` around a rollout) the numbers are not
    known and nothing is checked: check the stiffest parameters outside, as ``calibrate``
    does over its bounds."""
    if not _concrete(params.pp, params.pw, state.particles.mass):
        return
    if not batched:
        _check_once(scene, params, state)
        return
    size = int(np.shape(params.pp.kn)[0]) if np.ndim(params.pp.kn) else 1
    for i in range(size):
        member = jax.tree.map(lambda x: x[i] if np.ndim(x) else x, (params.pp, params.pw, state.particles.mass))
        try:
            _check_once(scene, params.replace(pp=member[0], pw=member[1]),
                        state.replace(particles=state.particles.replace(mass=member[2])))
        except stability.UnstableSetup as e:
            raise stability.UnstableSetup(f"batch member {i} of {size}: {e}") from None


_CHECKED: dict = {}  # guard verdicts by their inputs: a loop of short rollouts asks once


def _check_once(scene: Scene, params: Params, state: State) -> None:
    """``stability.check(guard_report(...))``, remembered by the numbers it depends on (the
    report costs ~0.5 s; a loop of one-step rollouts would pay it every step)."""
    masses = tuple(np.unique(np.round(np.asarray(state.particles.mass), 15)).tolist())
    laws = tuple((jax.tree.structure(law), tuple(np.asarray(x).tolist() for x in jax.tree.leaves(law)))
                 for law in (params.pp, params.pw))
    key = (scene.integrator, scene.dt, scene.n_walls > 0, scene.n > 1, masses, laws)
    if key not in _CHECKED:
        if len(_CHECKED) > 1024:
            _CHECKED.clear()
        try:
            stability.check(guard_report(scene, params, state))
            _CHECKED[key] = None
        except stability.UnstableSetup as e:
            _CHECKED[key] = str(e)
    if _CHECKED[key] is not None:
        raise stability.UnstableSetup(_CHECKED[key])


def check_overflow(st: State, where: str) -> State:
    """Raise when a neighbour list overflowed during a rollout (contacts were dropped);
    ``run`` grows the list and re-runs instead. Not checked under a trace."""
    if st.contacts.nbrs is not None and _concrete(st.contacts.nbrs) and neighbors.overflowed(st.contacts.nbrs):
        raise RuntimeError(f"{where}: the neighbour list overflowed, so contacts were dropped; "
                           "allocate more slots (engine.make_run(..., neighbor_slots=...)) or use runner.run, "
                           "which grows the list and re-runs")
    if _concrete(st.contacts) and engine.near_overflowed(st):
        raise RuntimeError(f"{where}: more particles came near the walls than the walls' list holds "
                           f"({int(np.max(np.asarray(st.contacts.near_count)))} > {st.contacts.near.shape[-1]}), "
                           "so wall contacts were dropped; use runner.run, which grows the list and re-runs, "
                           "or start from a state with more particles near the walls")
    return st


def rollout(scene: Scene, params: Params, st: State, n_steps: int, *, guard: bool = True) -> State:
    """``n_steps`` steps as one jitted loop, for short runs and gradients.

    The stability guard runs first (``check_stable``; ``guard=False`` skips it). There is no
    overflow *handling*: a neighbour list that overflowed raises (``check_overflow``) when
    the result is concrete; under ``jax.grad`` it cannot be seen, so size the list for the run.
    """
    if guard:
        check_stable(scene, params, st)
    return check_overflow(steps_function(scene, n_steps)(params, st), "rollout")


class _Vmapped(NamedTuple):
    """``engine.make_step(scene)``'s functions over a batch (states on a leading axis, params
    on ``params_axis`` or shared), and the blocks' decisions, one for the whole batch."""
    scene: Scene
    needs_rebuild: Callable
    rebuild: Callable
    advance: Callable
    inlet_due: Callable
    insert: Callable
    outlet_due: Callable
    outlet: Callable

    def blocks_due(self, sb: State, live: jax.Array) -> jax.Array:
        """Whether any member ``live`` [B] is due an inlet or an outlet block."""
        due = jnp.asarray(False)
        if self.scene.inlet_blocks is not None:
            due = due | jnp.any(live & self.inlet_due(sb))
        if self.scene.outlet_blocks is not None:
            due = due | jnp.any(live & self.outlet_due(sb))
        return due

    def blocks(self, pb: Params, sb: State, live: jax.Array) -> State:
        """The inlet's and the outlet's blocks for every member, each where a ``live`` member is due."""
        if self.scene.inlet_blocks is not None:
            sb = jax.lax.cond(jnp.any(live & self.inlet_due(sb)), lambda s: self.insert(pb, s), lambda s: s, sb)
        if self.scene.outlet_blocks is not None:
            sb = jax.lax.cond(jnp.any(live & self.outlet_due(sb)), lambda s: self.outlet(pb, s), lambda s: s, sb)
        return sb


def _vmapped(scene: Scene, params_axis: int | None) -> _Vmapped:
    fns = engine.make_step(scene)
    by_params = lambda f: jax.vmap(f, in_axes=(params_axis, 0))  # noqa: E731
    return _Vmapped(scene, jax.vmap(fns.needs_rebuild), by_params(fns.rebuild), by_params(fns.advance),
                    jax.vmap(fns.inlet_due), by_params(fns.insert), jax.vmap(fns.outlet_due), by_params(fns.outlet))


def _live(sb: State, hold: jax.Array | None) -> jax.Array:
    """[B] the members that take part in a batch's decisions: all, or those neither ``hold``
    nor failed."""
    return jnp.ones_like(sb.step, bool) if hold is None else ~(hold | (sb.checks.fail_code != 0))


def batched_step(scene: Scene, params_axis: int | None = 0) -> Callable[..., State]:
    """step(params, state_batch, hold=None) -> state_batch for states stacked on a leading
    axis; params batched too (``params_axis=0``) or shared (``None``). A raw step, like
    ``engine.make_step``: no stability guard, and overflow is only recorded; check the batch
    with ``check_stable(..., batched=True)`` first, or use ``batched_rollout``.

    The rebuild is decided once for the whole batch (rebuild every member when any needs
    it), so it stays a real ``lax.cond``: vmapping jax-md's own update would turn its cond
    into a select and rebuild every member every step (the "vmap trap").

    ``hold`` [B] bool marks members that stay as they are (a sweep's stopped cases): they
    take no part in the batch's decisions. With ``hold`` given, a member whose in-run check
    fails in this step is held too, at its state before the step (its last good state),
    with the failure recorded in its ``fail_*`` fields.
    """
    v = _vmapped(scene, params_axis)

    def step(pb, sb, hold=None):
        before, live = sb, _live(sb, hold)
        sb = jax.lax.cond(jnp.any(live & v.needs_rebuild(sb)), lambda s: v.rebuild(pb, s), lambda s: s, sb)
        sb = v.blocks(pb, v.advance(pb, sb), live)  # members share the step count, so they share the decision
        return sb if hold is None else _hold(before, sb, ~live)

    return step


def _hold(before: State, sb: State, held: jax.Array) -> State:
    """``sb`` with the members ``held`` [B] and those whose in-run check failed in ``sb`` back
    at ``before``; their failure fields: a held member's old ones, a newly failed one's new."""
    stay = held | (sb.checks.fail_code != 0)
    keep = jax.tree.map(lambda a, b: jnp.where(stay.reshape(stay.shape + (1,) * (a.ndim - 1)), a, b), before, sb)
    pick = lambda a, b: jnp.where(held, a, b)  # noqa: E731
    was, now = before.checks, sb.checks
    return keep.replace(checks=keep.checks.replace(fail_code=pick(was.fail_code, now.fail_code),
                                                   fail_step=pick(was.fail_step, now.fail_step),
                                                   fail_particle=pick(was.fail_particle, now.fail_particle)))


def batched_steps(scene: Scene, params_axis: int | None = 0) -> Callable[..., State]:
    """steps(params, state_batch, n, hold=None) -> state_batch: ``batched_step`` ``n`` times,
    its branches taken only where an inner loop of vmapped advances stops, as ``engine``'s
    ``steps`` does for one run (a ``while_loop``: forward only). The decisions are
    ``batched_step``'s, so every member that runs gets the same numbers. A member that fails
    is held at its state before the failing advance, which is after that step's rebuild
    where one was taken: the same positions and springs, but the new table and its overflow
    flag (``batched_step`` keeps the table from before the rebuild), so a rebuild that
    overflowed there grows the batch's list in a sweep rather than passing unseen. The block
    decisions after a step read the members' step counts after the failing ones were put
    back; the members of a sweep share one step count, so that is the same decision wherever
    a member that did not fail takes part."""
    v = _vmapped(scene, params_axis)

    def steps(pb, sb, n, hold=None):
        live = functools.partial(_live, hold=hold)  # the members that take part in the decisions

        def held(before, s):  # where a hold is given, what did not take part stays as it was
            return s if hold is None else _hold(before, s, ~live(before))

        def inner(c):
            s, i, _, _ = c
            lv = live(s)
            before, s = s, v.advance(pb, s)
            s = s if hold is None else _hold(before, s, ~lv)
            return s, i + 1, v.blocks_due(s, lv) | jnp.any(live(s) & v.needs_rebuild(s)), lv

        def outer(c):
            s, i = c
            s = jax.lax.cond(jnp.any(live(s) & v.needs_rebuild(s)), lambda x: held(x, v.rebuild(pb, x)), lambda x: x, s)
            s, i, _, lv = jax.lax.while_loop(lambda c: (c[1] < n) & ~c[2], inner,
                                             (s, i, jnp.asarray(False), live(s)))
            # the last step's blocks, decided by who took part in it
            return held(s, v.blocks(pb, s, lv)), i

        return jax.lax.while_loop(lambda c: c[1] < n, outer, (sb, jnp.asarray(0, jnp.int32)))[0]

    return steps


@functools.lru_cache(maxsize=16)
def batched_steps_function(scene: Scene, n_steps: int) -> Callable[[Params, State], State]:
    """jit(params_batch, state_batch) -> state_batch: ``n_steps`` steps of a vmapped batch
    (``batched_step``: one rebuild decision for the whole batch)."""
    step = batched_step(scene)
    return jax.jit(lambda pb, sb: jax.lax.fori_loop(0, n_steps, lambda i, s: step(pb, s), sb))


def batched_rollout(scene: Scene, params_batch: Params, states_batch: State, n_steps: int, *,
                    guard: bool = True) -> State:
    """``rollout`` for a batch: params and states stacked on a leading axis (``stack``); every
    member is checked by the guard, and an overflow in any member raises."""
    if guard:
        check_stable(scene, params_batch, states_batch, batched=True)
    return check_overflow(batched_steps_function(scene, n_steps)(params_batch, states_batch),
                          "batched_rollout")


def stack(trees: Sequence[T]) -> T:
    """Stack a list of pytrees (params or states of one scene) on a new leading axis."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)


# --------------------------------------------------------------------------- neighbours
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


# --------------------------------------------------------------------------- a fill's active prefix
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


def pad_record(rec: dict, full: State, p: int, batched: bool = False) -> dict:
    """A prefix chunk's samples ([samples, (case,) p, ...]) with the parked slots ``p``.. of
    ``full`` appended: as the whole table's would be."""
    ax = 2 if batched else 1
    for k, v in particle_record(full).items():
        if k in rec:
            t = np.asarray(v)[:, p:] if batched else np.asarray(v)[p:]
            rec[k] = np.concatenate([rec[k], np.broadcast_to(t, (len(rec[k]),) + t.shape)], ax)
    return rec


# --------------------------------------------------------------------------- checkpoints
def state_leaves(st: State) -> dict:
    """Every leaf of ``st`` as a NumPy array, keyed by its pytree path (checkpoints, beds)."""
    flat, _ = jax.tree_util.tree_flatten_with_path(st)
    return {jax.tree_util.keystr(p): np.asarray(v) for p, v in flat}


def checkpoint_meta(scene: Scene, st: State, n_samples: int) -> dict:
    meta = {"scene": dataclasses.asdict(scene), "n_samples_written": n_samples, "time": float(st.time)}
    if st.contacts.nbrs is not None:
        meta["nbrs"] = {"max_occupancy": int(st.contacts.nbrs.max_occupancy),
                        "cell_list_capacity": int(st.contacts.nbrs.cell_list_capacity)
                        if st.contacts.nbrs.cell_list_capacity is not None else None}
    return meta


def save_checkpoint(path: str | os.PathLike, scene: Scene, st: State, n_samples: int = 0) -> None:
    io.save_checkpoint(path, state_leaves(st), checkpoint_meta(scene, st, n_samples))


def load_checkpoint(path: str | os.PathLike, template: State) -> tuple[State, dict]:
    """Restore a State saved by ``save_checkpoint``; ``template`` gives its structure."""
    leaves, meta = io.load_checkpoint(path)
    if template.contacts.nbrs is not None and "nbrs" in meta:
        nb = dataclasses.replace(template.contacts.nbrs, max_occupancy=meta["nbrs"]["max_occupancy"],
                                 cell_list_capacity=meta["nbrs"]["cell_list_capacity"])
        template = template.replace(contacts=template.contacts.replace(nbrs=nb))
    flat, treedef = jax.tree_util.tree_flatten_with_path(template)
    keys = [jax.tree_util.keystr(p) for p, _ in flat]
    leaves = {_moved(k): v for k, v in leaves.items()}
    missing = [k for k in keys if k not in leaves and k not in ADDED_LEAVES and k not in REMADE_LEAVES]
    if missing:
        raise io.ResultsError(f"checkpoint '{path}' is of another kind of state: it has no {', '.join(missing[:3])}"
                              f"{' ...' if len(missing) > 3 else ''} (written by a scene with another neighbour "
                              "strategy, walls or inlet?)")
    vals = [jnp.asarray(leaves[k]) if k in leaves else v for k, (_, v) in zip(keys, flat)]
    st = jax.tree_util.tree_unflatten(treedef, vals)
    if any(k in REMADE_LEAVES and k not in leaves for k in keys):
        # the template's walls' list is for its own positions: the first step rebuilds both lists
        st = st.replace(contacts=st.contacts.replace(ref_pos=jnp.full_like(st.contacts.ref_pos, jnp.inf)))
    return st, meta


# leaves a checkpoint written before them lacks; the template's value is what they held then
ADDED_LEAVES = {".inlet.end"}
# leaves a checkpoint written before them lacks, made anew at the first step's rebuild (the
# walls' list, since 2026-12-18)
REMADE_LEAVES = {".contacts.near", ".contacts.near_count"}
# leaves that moved, by their key in a checkpoint written before (the in-run checks' and the
# wall sensors' fields, once State's own, are State.checks and State.sensors since 2026-12-18;
# the neighbour table's and the springs' are State.contacts since 2026-12-18; the particles'
# own, the integrator's levels included, are State.particles since 2026-12-22)
MOVED_LEAVES = {**{f".{k}": f".checks.{k}" for k in
                   ("ke_limit", "max_overlap_seen", "cg_residual", "fail_code", "fail_step", "fail_particle")},
                ".sensor_acc": ".sensors.acc", ".sensor_steps": ".sensors.steps",
                **{f".{k}": f".contacts.{k}" for k in ("nbrs", "ref_pos", "hist_pp", "hist_pw", "n_rebuilds")},
                ".nbr_idx": ".contacts.idx",
                **{f".{k}": f".particles.{k}" for k in
                   ("integ", "radius", "mass", "inertia", "species", "layer", "active", "park")}}


def _moved(key: str) -> str:
    """A checkpoint's leaf key as it is now: a moved leaf, or a leaf under a moved sub-tree
    (``.nbrs.idx`` → ``.contacts.nbrs.idx``)."""
    head, dot, rest = key.partition(".")[2].partition(".")
    old = f".{head}"
    if key in MOVED_LEAVES:
        return MOVED_LEAVES[key]
    return MOVED_LEAVES[old] + dot + rest if dot and old in MOVED_LEAVES else key


# --------------------------------------------------------------------------- run
def run(
    scene: Scene,
    params: Params,
    state: State,
    t_end: float,
    *,
    sample_every: float | None = None,
    out: str | os.PathLike | None = None,
    checkpoint: str | os.PathLike | None = None,
    resume: bool = False,
    chunk_steps: int = 4000,
    progress: bool = True,
    guard: bool = True,
    particles: bool = True,
    contacts: bool = False,
    keep_samples: bool = True,
    scene_json: str | None = None,
    until: Callable[[State], str | None] | None = None,
    record_start: bool = False,
    prefix: bool = True,
    log: Callable[[str], object] | None = print,
) -> RunResult:
    """Advance ``state`` to time ``t_end`` (s); see the module docstring.

    ``sample_every`` (s) is the output interval (wall forces are averaged over it);
    ``out`` an HDF5 path; ``checkpoint`` a .npz path written after every chunk; with
    ``resume`` the run continues from that checkpoint and appends to ``out``. ``until``
    (state -> reason or None) is asked after every chunk; a reason ends the run early
    (``RunResult.stopped``), e.g. a settled bed or an arch over the outlet. With
    ``record_start`` the start state is the first sample (its wall forces: those the state
    carries from its last interval). ``prefix``: during a fill, run each chunk on the
    slots it can reach (``prefix_slots``; the same trajectory, less work). ``contacts``: each
    sample also lists the particle–particle contacts and their forces (``contacts/...``, up
    to ``contact_capacity`` pairs), for force chains; a warning says when a sample had more.
    """
    rep = guard_report(scene, params, state)
    if guard:
        stability.check(rep)
    n_contacts = contact_capacity(scene) if contacts else 0
    # every run starts here: say when the dtype cannot resolve the contacts (float32)
    rep["precision"] = stability.warn_if_imprecise(scene.dtype, *precision_inputs(scene, params, state),
                                                   stacklevel=3)
    dt = scene.dt
    samples_done = None
    if resume:
        if checkpoint is None:
            raise ValueError("resume=True needs checkpoint=PATH")
        state, meta = load_checkpoint(checkpoint, state)
        here = json.loads(json.dumps(dataclasses.asdict(scene)))
        if meta["scene"] != here:
            diff = sorted(k for k in here if here[k] != meta["scene"].get(k))
            raise ValueError(f"checkpoint {checkpoint} belongs to another scene: it differs in {diff}")
        samples_done = meta["n_samples_written"]
    sample_every = sample_every or dt * max(1, chunk_steps)
    sps = stability.steps_per(sample_every, dt)
    if abs(sps * dt - sample_every) > 1e-6 * sample_every and log:
        log(f"note: output interval {sample_every:g} s is not a whole number of steps of {dt:g} s; "
            f"sampling every {sps} steps = {sps * dt:g} s")
    steps_left = int(round((t_end - float(state.time)) / dt))
    n_samples = samples_to(steps_left, sps)
    if n_samples <= 0:
        if resume and out is not None:  # nothing left to run: the results must be there all the same
            io.check_resumable(out, samples_done)
        return RunResult(state=state, report=rep)
    per_chunk = even_chunks(n_samples, max(1, chunk_steps // sps))
    writer = None
    static = wall_static(scene, params)
    if out is not None:
        writer = io.ResultWriter(out, scene_json or json.dumps(dataclasses.asdict(scene)),
                                 static, keep_samples=samples_done)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=float(t_end), initial=float(state.time), unit="s", unit_scale=False,
                   desc="simulated", bar_format="{l_bar}{bar}| {n:.4g}/{total:.4g} s [{elapsed}<{remaining}{postfix}]")
        if log is print:  # messages above the bar, not through it
            log = tqdm.write
    collected: dict[str, list] = {}
    reallocs = 0
    stopped = None
    particle_steps = 0.0
    t_wall = 0.0
    steps_done = 0
    done = 0
    if record_start and not resume:
        rec0 = jax.jit(functools.partial(sample_record, scene), static_argnames=("particles", "contacts"))(
            params, state, particles=particles, contacts=n_contacts)
        rec0 = add_stresses({k: np.asarray(v)[None] for k, v in rec0.items()}, static, scene.thickness)
        if writer is not None:
            writer.append(rec0)
        if keep_samples:
            for k, v in rec0.items():
                collected.setdefault(k, []).append(v)
    try:
        while done < n_samples:
            ns = min(per_chunk, n_samples - done)
            start = state
            grown = 0
            while True:
                p = prefix_slots(scene, params, start, ns * sps) if prefix else None
                t0 = _time.perf_counter()
                if p is None:
                    new, rec = chunk_function(scene, sps, ns, particles, n_contacts)(params, start)
                else:  # a fill: only the first p slots can be active in this chunk
                    new, rec = chunk_on_prefix(
                        lambda sc, st: chunk_function(sc, sps, ns, particles, n_contacts)(params, st), scene, start, p)
                jax.block_until_ready(new)
                t_wall += _time.perf_counter() - t0
                # An overflow drops contacts, which can itself make the chunk fail: grow and
                # re-run. A run that blew up overflows too, so only a few tries per chunk.
                nb_over = new.contacts.nbrs is not None and neighbors.overflowed(new.contacts.nbrs)
                near_over = engine.near_overflowed(new)
                if (nb_over or near_over) and (int(new.checks.fail_code) == 0 or grown < MAX_REGROW):
                    grown += 1
                    k_before = start.contacts.idx.shape[1]
                    cap_before = start.contacts.nbrs.cell_list_capacity
                    slots, cells = neighbors.overflow_kind(new.contacts.nbrs) if nb_over else (False, False)
                    if near_over:  # the rows the overflow asked for
                        start = start.replace(contacts=start.contacts.replace(near_count=new.contacts.near_count))
                    start = grow_neighbor_list(scene, params, start, slots=nb_over and (slots or not cells), cells=cells)
                    reallocs += 1
                    if nb_over and (start.contacts.idx.shape[1] <= k_before
                                    and start.contacts.nbrs.cell_list_capacity <= cap_before):
                        raise RuntimeError(
                            f"neighbour list overflowed at capacity {k_before} and cannot grow "
                            f"(N = {scene.n}); the cell list itself overflowed — more particles "
                            "crowd into one cell than it can hold (particles piled up or out of the box)")
                    if log:
                        rows = "none (over every particle)" if start.contacts.near is None else start.contacts.near.shape[0]
                        log((f"neighbour list overflowed: slots -> {start.contacts.idx.shape[1]}, cell capacity -> "
                             f"{start.contacts.nbrs.cell_list_capacity}" if nb_over else
                             f"the walls' list overflowed: rows -> {rows}") + ", chunk re-run from its start")
                    continue
                break
            rec = add_stresses({k: np.asarray(v) for k, v in rec.items()}, static, scene.thickness)
            if n_contacts and log and "contacts/count" in rec and rec["contacts/count"].max() > n_contacts:
                log(f"warning: a sample had {int(rec['contacts/count'].max())} contacts; its contact list "
                    f"holds the first {n_contacts}")
            if p is not None:
                rec = pad_record(rec, start, p, False)
            if int(new.checks.fail_code) != 0:
                _fail(scene, params, start, new, rec, writer, checkpoint, collected, keep_samples)
            if writer is not None:
                writer.append(rec)
            if keep_samples:
                for k, v in rec.items():
                    collected.setdefault(k, []).append(v)
            if scene.inlet_blocks is not None:
                _inlet_check(scene, start, new, writer, checkpoint, log)
            n_act = 0.5 * (int(jnp.sum(start.particles.active)) + int(jnp.sum(new.particles.active)))
            particle_steps += n_act * ns * sps
            state = new
            done += ns
            steps_done += ns * sps
            if checkpoint is not None:
                save_checkpoint(checkpoint, scene, state, writer.n_samples if writer else 0)
            if bar is not None:
                bar.update(float(state.time) - bar.n)
                bar.set_postfix_str(f"{steps_done / max(t_wall, 1e-9):.3g} steps/s, "
                                    f"{int(rec['counts/active'][-1])} particles, "
                                    f"{int(state.contacts.n_rebuilds)} rebuilds")
            if until is not None:
                stopped = until(state)
                if stopped:
                    if log:
                        log(f"run ended at t = {float(state.time):.4g} s: {stopped}")
                    break
    finally:
        if bar is not None:
            bar.close()
        if writer is not None:
            writer.finalize()
    samples = {k: np.concatenate(v) for k, v in collected.items()}
    return RunResult(state=state, samples=samples, path=str(out) if out else None,
                     wall_time=t_wall, steps=steps_done, reallocations=reallocs, report=rep,
                     stopped=stopped, particle_steps=particle_steps)


def _inlet_check(scene, start, new, writer, checkpoint, log):
    """Say when the inlet throttled during the chunk; stop if the scene asks to."""
    refused = float(new.inlet.refused_volume) - float(start.inlet.refused_volume)
    if refused <= 0:
        return
    msg = (f"inlet throttled between t = {float(start.time):.4g} and {float(new.time):.4g} s: "
           f"{refused / inlet.ML:.4g} ml not inserted ({float(new.inlet.refused_volume) / inlet.ML:.4g} ml in all) "
           "because the band was crowded (or the bed reached it); no particle was placed overlapping")
    if scene.inlet_blocks.blocked == "stop":
        if checkpoint is not None:
            save_checkpoint(checkpoint, scene, new, writer.n_samples if writer else 0)
        raise inlet.InletBlocked(msg + ". Stopped (scene.inlet_blocks.blocked = 'stop'); the state at "
                                 f"t = {float(new.time):.4g} s is kept", state=new)
    if log:
        log("warning: " + msg)


def _fail(scene, params, start, new, rec, writer, checkpoint, collected, keep_samples):
    """Write the samples before the failure, checkpoint the last complete sample (so a
    resume stays on the output grid) and raise with the state one step before it."""
    fail_step = int(new.checks.fail_step)
    k = fail_step - int(start.step) - 1
    good = rollout(scene, params, start, k, guard=False) if k > 0 else start
    keep = rec["counts/step"] <= fail_step - 1
    if keep.any():
        part = {key: v[keep] for key, v in rec.items()}
        if writer is not None:
            writer.append(part)
        if keep_samples:
            for key, v in part.items():
                collected.setdefault(key, []).append(v)
    if checkpoint is not None:
        last = int(rec["counts/step"][keep][-1]) if keep.any() else int(start.step)
        at_sample = good if last == fail_step - 1 else (
            rollout(scene, params, start, last - int(start.step), guard=False) if last > int(start.step) else start)
        save_checkpoint(checkpoint, scene, at_sample, writer.n_samples if writer else 0)
    code = int(new.checks.fail_code)
    who = int(new.checks.fail_particle)
    t = fail_step * scene.dt
    x = np.asarray(good.position[who])
    msg = (f"run stopped at t = {t:.6g} s (step {fail_step}): {FAIL_CODES[code]} "
           f"(particle {who} last at {x[0]:.6g}, {x[1]:.6g} m). "
           f"The last good state (step {fail_step - 1}) is kept"
           + (f" in {checkpoint}" if checkpoint else "") + ". "
           "Likely causes: dt too large for the contact stiffness/damping (see `silojax info`), "
           "particles created overlapping, or walls that let particles escape.")
    raise SimulationUnstable(msg, time=t, step=fail_step, particle=who, check=FAIL_CODES[code],
                             state=good)
