"""In-run sensors beyond the wall bins (docs/model.md): the bed height, and the mean force
on a wall over a sample interval. They are jnp functions of the state, recorded at every
sample by the runner or differentiated through a rollout. What is read back from a results
file (the pressure along C→D, per named wall) is ``silojax.silo.pressure``.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from silojax.dem.model import Scene, Sensors, State

V_REST = 0.1  # m/s: a disc slower than this counts as part of the bed


BED_RANK = 5  # the bed top is the 5th-highest resting disc: one at the apex of a bounce is not the bed


def bed_height(st: State, below: ArrayLike = jnp.inf, v_rest: float = V_REST, rank: int = BED_RANK) -> jax.Array:
    """Top of the bed, m: the ``rank``-th highest y + r among active discs slower than
    ``v_rest`` and lower than ``below`` (the inlet band, where new discs start at rest);
    0 with fewer such discs."""
    y = st.position[:, 1]
    speed2 = jnp.sum(st.velocity**2, -1)
    sel = st.particles.active & (speed2 < v_rest**2) & (y < below)
    top = jnp.where(sel, y + st.particles.radius, 0.0)
    k = min(rank, top.shape[0])
    return jax.lax.top_k(top, k)[0][k - 1]


def cleared(st: State) -> State:
    """``st`` with its wall-bin accumulators at zero: the start of a sample interval."""
    return st.replace(sensors=Sensors(jnp.zeros_like(st.sensors.acc), jnp.zeros_like(st.sensors.steps)))


def wall_force(scene: Scene, st: State, wall: int) -> jax.Array:
    """Mean force on wall ``wall`` (an index into the scene's walls) over the steps in the
    state's accumulators since they were last cleared: (F_n, F_t along a→b, F_x, F_y), N.

    F = Σ_bins Σ_steps F_bin / steps, the sum over the wall's sensor bins (``State.sensors.acc``
    holds all walls' bins end to end). A batch of states ([B, ...]) gives [B, 4].
    """
    bins = scene.wall_bins
    if not 0 <= wall < len(bins):
        raise ValueError(f"wall = {wall}: allowed 0..{len(bins) - 1} (the scene has {len(bins)} walls)")
    start = sum(bins[:wall])
    acc = st.sensors.acc[..., start:start + bins[wall], :].sum(-2)
    steps = jnp.maximum(st.sensors.steps, 1).astype(acc.dtype)
    return acc / steps[..., None]
