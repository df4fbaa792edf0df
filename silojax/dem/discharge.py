"""The open outlet: particles that fall out of the silo leave it, and in the constant
mass-flow silo come back in at the top (thesis §4.3.2, docs/model.md discharge).

The gate is opened by switching its wall off (``Params.wall_on``), so a bed settled with
the gate closed and its discharge are one scene, compiled once. Every ``scene.outlet_blocks.every``
steps an *outlet block* runs:

- **removal**: every active particle whose centre is below ``y_cut`` (a little below the
  outlet, where nothing can push it back) leaves: it is parked, and its count, mass and
  solid volume π r² t join the running totals ``removed``, ``removed_mass``,
  ``removed_volume``. The discharge rate is the slope of ``removed_mass`` against time.
- **re-entry** (``reenter`` true, the constant mass-flow silo): a removed particle waits
  until the block places it at a random spot in the band across the top of the silo where it
  touches nothing (up to ``scene.outlet_blocks.tries`` tries per block), and falls onto the free
  surface from rest. ``in silo + waiting = initial`` at every step; ``waiting`` is almost
  always 0 (the band is far above the bed).

  A re-entered particle takes the colour ``REENTERED`` (``State.particles.layer``), not its old band's:
  recirculated material sits on top of the bands, and a third colour keeps the bands'
  interfaces readable and shows where the recirculated grains go.

``mode`` (varied / constant) is a traced number, so both modes share one compiled scene and
can be vmapped together. Random numbers come from a key in the state, as in the inlet.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from numpy.typing import ArrayLike, DTypeLike

from silojax.core.pytree import pytree_dataclass, to_device
from silojax.dem import inlet

MODES = ("varied", "constant")
REENTERED = -1  # State.particles.layer of a particle that came back in at the top


@pytree_dataclass
class OutletParams:
    y_cut: jnp.ndarray  # m: a particle whose centre falls below this has left the silo
    reenter: jnp.ndarray  # bool: constant mass-flow (re-enter at the top) or varied (leave)
    lower: jnp.ndarray  # [2] m, lower-left corner of the re-entry band
    upper: jnp.ndarray  # [2] m, upper-right corner
    velocity: jnp.ndarray  # [2] m/s of a re-entered particle


@pytree_dataclass
class OutletState:
    removed: jnp.ndarray  # int32, particles that have left through the outlet
    removed_mass: jnp.ndarray  # kg
    removed_volume: jnp.ndarray  # m³ of solid (π r² t each)
    reentered: jnp.ndarray  # int32, particles put back at the top
    waiting: jnp.ndarray  # [N] bool, left and not yet put back (constant mode)
    last_exit: jnp.ndarray  # s, time of the latest exit (−1 before the first)
    key: jnp.ndarray  # uint32[2]
    failed_attempts: jnp.ndarray  # int32 re-entry tries that found the spot taken


def default_y_cut(r_max: float) -> float:
    """Where a disc has left the silo: its centre two largest diameters (4 r_max) below the
    outlet (y = 0), m."""
    return -4.0 * float(r_max)


def record(mode: str, y_cut: float, lower: ArrayLike, upper: ArrayLike, count: int, arch_window: float) -> dict:
    """The ``discharge`` entry of a results file's scene record."""
    return {"mode": mode, "y_cut": float(y_cut), "reentry_lower": [float(v) for v in lower],
            "reentry_upper": [float(v) for v in upper], "count": int(count), "arch_window": arch_window,
            "reentered_colour": REENTERED}


def make_params(mode: str, y_cut: float, lower: ArrayLike, upper: ArrayLike, velocity: ArrayLike = (0.0, 0.0),
                dtype: DTypeLike = jnp.float64) -> OutletParams:
    if mode not in MODES:
        raise ValueError(f"discharge.mode = {mode!r}: allowed {list(MODES)}")
    a = lambda v: jnp.asarray(v, dtype)  # noqa: E731
    if not (lower[0] < upper[0] and lower[1] < upper[1]):
        raise ValueError(f"discharge re-entry band {list(lower)}..{list(upper)}: lower must be below "
                         "and left of upper (m)")
    return OutletParams(a(y_cut), jnp.asarray(mode == "constant"), a(lower), a(upper), a(velocity))


def init_state(n: int, seed: int = 0, dtype: DTypeLike = jnp.float64) -> OutletState:
    z, i0 = to_device(0.0, dtype), to_device(0, np.int32)  # transfers, no compile (engine.init_state)
    return OutletState(i0, z, z, i0, to_device(np.zeros((n,), bool)), to_device(-1.0, dtype),
                       jax.random.PRNGKey(seed + 7919), i0)


def due(scene: object, st: object) -> jax.Array:
    return (st.step % scene.outlet_blocks.every) == 0


def block(scene: object, params: object, st: object) -> object:
    """One outlet block: remove what has fallen out, then (constant mode) put particles back."""
    op, os_ = params.outlet, st.outlet
    q = st.particles.integ.q
    out = st.particles.active & (q[:, 1] < op.y_cut)
    vol = inlet.particle_volume(scene, st.particles.radius)
    n_out = jnp.sum(out.astype(jnp.int32))
    park = jnp.concatenate([st.particles.park, q[:, 2:]], 1)
    integ = st.particles.integ.replace(q=jnp.where(out[:, None], park, q),
                                       u=jnp.where(out[:, None], 0.0, st.particles.integ.u))
    active = st.particles.active & ~out
    waiting = os_.waiting | (out & op.reenter)
    key, sub = jax.random.split(os_.key)
    draws = jax.random.uniform(sub, (scene.outlet_blocks.tries, 2), dtype=st.particles.radius.dtype)
    R, layer = st.particles.radius, st.particles.layer

    def attempt(j: jax.Array, c: tuple) -> tuple:
        integ, active, waiting, layer, back, failed = c
        k = jnp.argmax(waiting)
        want = waiting[k]
        cand = inlet.band_point(op.lower, op.upper, R[k], draws[j])
        ok = want & inlet.is_free(params, integ.q[:, :2], active, R, cand, R[k])
        integ = inlet.place(scene, st.particles.mass, params.gravity, integ, k, cand, op.velocity, ok)
        return (integ, active.at[k].set(active[k] | ok), waiting.at[k].set(waiting[k] & ~ok),
                layer.at[k].set(jnp.where(ok, REENTERED, layer[k])), back + ok, failed + (want & ~ok))

    c0 = (integ, active, waiting, layer, os_.reentered, os_.failed_attempts)
    integ, active, waiting, layer, back, failed = jax.lax.cond(
        jnp.any(waiting), lambda c: jax.lax.fori_loop(0, scene.outlet_blocks.tries, attempt, c), lambda c: c, c0)
    new = OutletState(
        removed=(os_.removed + n_out).astype(jnp.int32),
        removed_mass=os_.removed_mass + jnp.sum(jnp.where(out, st.particles.mass, 0.0)),
        removed_volume=os_.removed_volume + jnp.sum(jnp.where(out, vol, 0.0)),
        reentered=back.astype(jnp.int32), waiting=waiting,
        last_exit=jnp.where(n_out > 0, st.time, os_.last_exit), key=key,
        failed_attempts=failed.astype(jnp.int32))
    # A parked disc needs no new neighbour list (it touches nothing where it waits, and
    # stale slots pointing at it see it far away): its reference position moves with it, so
    # a removal does not force a rebuild. A re-entered disc keeps the parking spot as its
    # reference, so its jump into the band does.
    ref = jnp.where(out[:, None], st.particles.park, st.contacts.ref_pos)
    contacts = st.contacts.replace(ref_pos=ref, hist_pw=jnp.where(out[:, None], 0.0, st.contacts.hist_pw))
    return st.replace(particles=st.particles.replace(integ=integ, active=active, layer=layer), outlet=new,
                      contacts=contacts)
