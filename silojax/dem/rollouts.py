"""Rollouts for gradients and vmap: ``n`` steps of one run or of a batch as one jitted
loop, behind the stability guard.

``runner.run`` drives long runs in chunks from Python; these are the functional entry
points that ``jax.grad``, ``jax.vmap`` and the calibration go through.
- ``check_stable`` is the guard of every entry point: Δt against the bound of the contact
  laws and masses (``stability``), a batch member by member; ``check_overflow`` raises where
  a neighbour or walls' list overflowed, since a rollout cannot re-run.
- ``rollout`` loops over ``engine.make_step``'s ``step`` (reverse-mode differentiable).
- ``batched_step`` / ``batched_steps`` are the step over states on a leading axis, with one
  rebuild decision for the whole batch (vmapping jax-md's own update would turn its cond
  into a select and rebuild every member every step); ``batched_rollout`` loops over it.
"""
from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import NamedTuple, TypeVar

import jax
import jax.numpy as jnp
import numpy as np

from silojax.dem import engine, neighbors, stability
from silojax.dem.model import Params, Scene, State

T = TypeVar("T")  # a pytree: stack(trees) has the same structure with a leading axis


def guard_report(scene: Scene, params: Params, state: State) -> dict:
    """The stability guard's report (``stability.stability_report``) of the scene's integrator
    and Δt with the contact laws and the distinct masses of ``state``."""
    masses = np.unique(np.round(np.asarray(state.particles.mass), 15))
    return stability.stability_report(scene.integrator, scene.dt, params.pp, params.pw, masses,
                                      has_walls=scene.n_walls > 0, has_pairs=scene.n > 1)


@functools.lru_cache(maxsize=16)
def steps_function(scene: Scene, n_steps: int) -> Callable[[Params, State], State]:
    """jit(params, state) -> state: ``n_steps`` of ``step`` in a ``fori_loop``, which
    reverse-mode differentiates (no guard, no overflow check: ``rollout`` adds both)."""
    step = engine.make_step(scene)[3]
    return jax.jit(lambda params, st: jax.lax.fori_loop(0, n_steps, lambda i, s: step(params, s), st))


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
