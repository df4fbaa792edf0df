"""The DEM step (docs/model.md): ``make_step(scene)`` and the in-run checks.

``make_step(scene)`` returns pure functions of (params, state):

    needs_rebuild(state) -> bool      any particle moved more than skin/2 (cell list only)
    rebuild(params, state) -> state   new neighbour table (and walls' list), springs carried
    advance(params, state) -> state   one time step
    step(params, state) -> state      rebuild if needed, advance, then inlet/outlet blocks if due
    steps(params, state, n) -> state  step n times, branching only where something is due

Batched runs vmap ``advance`` and decide ``rebuild`` once for the batch (``rollouts.batched_step``).
``advance`` steps Newton–Euler m v' = F + m g, I ω' = τ (4.22–4.23) by the scene's integrator
with the forces of ``forces.DEMDynamics``, adds the step's wall sums (``observe.wall_sums``,
N) to the sensors, and runs the in-run checks, recording the first failure in
``State.checks`` (``fail_code``): 1 a position or velocity not finite, 2 an overlap δ/R over
``Scene.max_overlap``, 3 a kinetic energy Σ ½ m v² + ½ I ω² (J) over ``Checks.ke_limit``,
4 an active particle leaving the domain or nearing the parking area.
"""
from __future__ import annotations

import functools
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from silojax.dem import discharge, inlet, integrate, neighbors
from silojax.dem.forces import DEMDynamics
from silojax.dem.model import Params, Scene, Sensors, State, real_dtype
from silojax.dem.observe import wall_sums


def kinetic_energy_per_particle(st: State, u: jax.Array | None = None) -> jax.Array:
    u = st.particles.integ.u if u is None else u
    ke = 0.5 * st.particles.mass * jnp.sum(u[:, :2] ** 2, -1) + 0.5 * st.particles.inertia * u[:, 2] ** 2
    return jnp.where(st.particles.active, ke, 0.0)


class StepFunctions(NamedTuple):
    needs_rebuild: Callable
    rebuild: Callable
    advance: Callable
    step: Callable
    inlet_due: Callable  # state -> bool (False without an inlet)
    insert: Callable  # (params, state) -> state (identity without an inlet)
    outlet_due: Callable  # state -> bool (False without an open outlet)
    outlet: Callable  # (params, state) -> state: removal / re-entry (identity without)
    steps: Callable  # (params, state, n) -> state: ``step`` n times, branching only where needed


@functools.lru_cache(maxsize=64)
def make_step(scene: Scene) -> StepFunctions:
    """Pure step functions for ``scene`` (cached so jit caches are shared).

    These are the raw steps: they run no stability guard and raise on nothing. A neighbour
    overflow or a failed in-run check is only recorded in the state (``fail_code``,
    ``neighbors`` overflow) for the caller to read; ``rollouts.rollout`` and ``runner.run``
    check Δt first (``rollouts.check_stable``) and raise on both."""
    implicit = integrate.implicit_damping(scene.integrator)
    cell = scene.neighbor == "cell-list"
    # NumPy constants: this function is cached, and a jnp array made while it is first called
    # inside a trace (calibrate's rollouts) would be that trace's tracer, leaked to later ones
    origin = np.asarray(scene.origin, real_dtype(scene))
    box_hi = np.asarray(scene.box, real_dtype(scene))

    def needs_rebuild(st: State) -> jax.Array:
        if not cell:
            return jnp.asarray(False)
        d2 = jnp.sum((st.position - st.contacts.ref_pos) ** 2, -1)
        return jnp.any(d2 > (0.5 * scene.skin) ** 2)

    def rebuild(params: Params, st: State) -> State:
        if not cell:
            return st
        c = st.contacts
        nbrs = c.nbrs.update(st.position - origin)
        hist = neighbors.remap_history(c.idx, c.hist_pp, nbrs.idx, scene.n)
        c = c.replace(nbrs=nbrs, idx=nbrs.idx, hist_pp=hist, ref_pos=st.position, n_rebuilds=c.n_rebuilds + 1)
        if c.near is not None:
            rows, count = neighbors.near_walls(st.position, st.particles.radius, st.particles.active, params.wall_a,
                                               params.wall_b, scene.skin, c.near.shape[0])
            c = c.replace(near=rows, near_count=jnp.maximum(c.near_count, count))
        return st.replace(contacts=c)

    def advance(params: Params, st: State) -> State:
        dyn = DEMDynamics(scene, params, st)
        integ, (hp, hw), aux = integrate.step(scene.integrator, st.particles.integ, dyn,
                                              (st.contacts.hist_pp, st.contacts.hist_pw), scene.dt)
        # keep parked particles exactly where they are
        q = jnp.where(st.particles.active[:, None], integ.q, jnp.concatenate([st.particles.park, integ.q[:, 2:]], 1))
        u = jnp.where(st.particles.active[:, None], integ.u, 0.0)
        integ = integ.replace(q=q, u=u)
        acc = st.sensors.acc
        if scene.n_walls:
            acc = acc + wall_sums(scene, aux, u, implicit)
        # in-run checks: record the first failure (the runner keeps the last good state)
        finite = jnp.all(jnp.isfinite(q), -1) & jnp.all(jnp.isfinite(u), -1)
        bad_nan = st.particles.active & ~finite
        ratio = jnp.where(st.particles.active, aux.overlap_ratio, 0.0)
        bad_ov = ratio > scene.max_overlap
        ke = kinetic_energy_per_particle(st, u)
        bad_ke = jnp.sum(ke) > st.checks.ke_limit
        # Parked particles take no part in contacts only while active ones stay clear of
        # the parking area (to the right of the domain): leaving towards it is a failure.
        bad_box = st.particles.active & (q[:, 0] > jnp.min(st.particles.park[:, 0]) - scene.cutoff)
        if cell:
            rel = q[:, :2] - origin
            bad_box = bad_box | (st.particles.active & jnp.any((rel < 0) | (rel > box_hi), -1))
        code = jnp.where(jnp.any(bad_nan), 1, jnp.where(jnp.any(bad_ov), 2,
                         jnp.where(bad_ke, 3, jnp.where(jnp.any(bad_box), 4, 0))))
        who = jnp.where(code == 1, jnp.argmax(bad_nan), jnp.where(code == 2, jnp.argmax(ratio),
                        jnp.where(code == 3, jnp.argmax(ke), jnp.argmax(bad_box))))
        c = st.checks
        first = (c.fail_code == 0) & (code > 0)
        new_step = st.step + 1
        res = jnp.zeros((), q.dtype) if aux.cg_residual is None else aux.cg_residual
        return st.replace(
            particles=st.particles.replace(integ=integ), contacts=st.contacts.replace(hist_pp=hp, hist_pw=hw),
            sensors=Sensors(acc, st.sensors.steps + 1),
            # time from the step count: summing dt drifts in float32 (dt < 1 ulp past 64 s)
            time=(new_step * scene.dt).astype(st.time.dtype), step=new_step,
            checks=c.replace(
                max_overlap_seen=jnp.maximum(c.max_overlap_seen, jnp.max(ratio)),
                cg_residual=jnp.maximum(c.cg_residual, res),
                fail_code=jnp.where(first, code, c.fail_code).astype(c.fail_code.dtype),
                fail_step=jnp.where(first, new_step, c.fail_step).astype(c.fail_step.dtype),
                fail_particle=jnp.where(first, who, c.fail_particle).astype(c.fail_particle.dtype)),
        )

    def inlet_due(st: State) -> jax.Array:
        return inlet.due(scene, st) if scene.inlet_blocks is not None else jnp.asarray(False)

    def insert(params: Params, st: State) -> State:
        return inlet.insert(scene, params, st) if scene.inlet_blocks is not None else st

    def outlet_due(st: State) -> jax.Array:
        return discharge.due(scene, st) if scene.outlet_blocks is not None else jnp.asarray(False)

    def outlet(params: Params, st: State) -> State:
        return discharge.block(scene, params, st) if scene.outlet_blocks is not None else st

    def step(params: Params, st: State) -> State:
        st = jax.lax.cond(needs_rebuild(st), lambda s: rebuild(params, s), lambda s: s, st)
        # (inserted discs leave their parking spots, so the next step rebuilds the list)
        return blocks(params, advance(params, st))

    def blocks(params: Params, st: State) -> State:
        """What ``step`` does after ``advance``: the inlet's and the outlet's blocks, where due."""
        if scene.inlet_blocks is not None:
            st = jax.lax.cond(inlet_due(st), lambda s: insert(params, s), lambda s: s, st)
        if scene.outlet_blocks is not None:
            st = jax.lax.cond(outlet_due(st), lambda s: outlet(params, s), lambda s: s, st)
        return st

    def blocks_or_rebuild_due(st: State) -> jax.Array:
        due = needs_rebuild(st)
        if scene.inlet_blocks is not None:
            due = due | inlet_due(st)
        if scene.outlet_blocks is not None:
            due = due | outlet_due(st)
        return due

    def steps(params: Params, st: State, n: int | jax.Array) -> State:
        """``step`` ``n`` times: the same operations in the same order, so the same numbers.

        Each ``lax.cond`` of ``step`` costs about 0.1-0.2 ms at 7,500 discs even when its
        branch is not taken (its state is passed through a branch), i.e. 10 % of a settled
        bed's step; here the steps run as an inner loop of ``advance`` alone while nothing is
        due, and the branches run only where the inner loop stops: before a step that needs
        a rebuild, and after a step with an inlet or outlet block (every ``inlet_blocks.every`` /
        ``outlet_blocks.every`` steps). A ``while_loop``: forward only (``jax.jvp`` goes through it,
        ``jax.grad`` does not), so the differentiable rollouts loop over ``step``.
        """
        def inner(c):
            s, i, _ = c
            s = advance(params, s)
            return s, i + 1, blocks_or_rebuild_due(s)

        def outer(c):
            s, i = c
            s = jax.lax.cond(needs_rebuild(s), lambda x: rebuild(params, x), lambda x: x, s)
            s, i, _ = jax.lax.while_loop(lambda c: (c[1] < n) & ~c[2], inner, (s, i, jnp.asarray(False)))
            return blocks(params, s), i  # the last step's blocks, where due

        return jax.lax.while_loop(lambda c: c[1] < n, outer, (st, jnp.asarray(0, jnp.int32)))[0]

    return StepFunctions(needs_rebuild, rebuild, advance, step, inlet_due, insert, outlet_due, outlet, steps)
