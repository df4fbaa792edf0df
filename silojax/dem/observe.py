"""What the DEM reports of a step or a state beside its motion (docs/model.md): the wall
sensors' force sums, the energies and a sample's list of contacts.

- ``wall_sums``: the force on wall bin b, the sum of −F_{i,w} over the particles touching
  it there (4.19): (F_n, F_t along a→b, F_x, F_y), N. ``make_step`` adds it to
  ``Sensors.acc`` every step, so that a sample reads it averaged over the steps of its
  interval (``Sensors.steps``; ``sensors.mean_wall_force``).
- ``energies``: kinetic ½ m v² + ½ I ω², gravitational −Σ m g·x and elastic
  ½ k_n δ² + ½ k_t ξ² over the contacts, J.
- ``pair_contacts``: each touching pair once with its F_n and F_t (N), for force chains.

They read the contacts as the force counts them (``forces``), with the force's own code.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

# the force's own private helpers, on purpose: a sample's contacts are counted by the same code
from silojax.dem.forces import _FAR, ForceAux, _apply_law, _gather, _pair_kinematics, _pair_overlap, _take_rows, wall_contacts
from silojax.dem.model import Params, Scene, State


def wall_sums(scene: Scene, aux: ForceAux, u_new: jax.Array, implicit: bool) -> jax.Array:
    """(F_n, F_t along a→b, F_x, F_y) exerted on each wall bin by the particles, N."""
    wl = aux.wall
    fn = wl["fn"]
    nx, ny, ft = wl["nx"], wl["ny"], wl["ft"]
    if implicit:  # the dashpot force of the implicit solve, with the new velocity
        uw = u_new if wl["rows"] is None else _take_rows(u_new, wl["rows"], 0.0)
        fn = fn - wl["eta"] * (uw[:, 0:1] * nx + uw[:, 1:2] * ny)
    fx, fy = -(fn * nx - ft * ny), -(fn * ny + ft * nx)  # on the wall
    vals = jnp.stack([fn, wl["ft_along"], fx, fy], -1)
    vals = jnp.where(wl["touch"][..., None], vals, 0.0)
    # bin b of wall w holds the contact points a + s (b − a) with floor(s n_w) = b; the bins
    # of all walls in one row (wall 0's first), summed by a scatter-add over the [N, W]
    # contacts. Measured at N = 7,500 (XLA's classic CPU emitters): 0.13 ms against 0.16 ms
    # for a one-hot contraction with three 10-bin walls, 0.19 against 0.68 ms with a silo's
    # 30/14/4/14/30 bins, where the one-hot grows with walls × the most bins of any wall.
    # A wall with no bins is not sensed: its contacts go to a segment past the last, which
    # the scatter drops (not into the previous wall's last bin).
    bins = np.asarray(scene.wall_bins)
    total = int(bins.sum())
    k = jnp.clip(jnp.floor(wl["s"] * bins.astype(wl["s"].dtype)), 0, np.maximum(bins, 1) - 1).astype(jnp.int32)
    first = np.concatenate([[0], np.cumsum(bins)[:-1]]).astype(np.int32)
    first = np.where(bins > 0, first, total)  # (k is 0 there)
    return jax.ops.segment_sum(vals.reshape(-1, 4), (k + first).ravel(), num_segments=total)



def pair_contacts(scene: Scene, params: Params, st: State, capacity: int) -> dict:
    """The particle–particle contacts of ``st``, each pair once, for drawing force chains:
    ``contacts/pair`` [capacity, 2] (i, j), ``contacts/normal_force`` and
    ``contacts/tangential_force`` [capacity] (N), ``contacts/count`` (the touching pairs;
    more than ``capacity`` means the list is cut short). Unused rows are the pair (0, 0)
    with zero force.

    The forces are the contact law's at the state, as the next step applies them:
    F_n = k_n δ − η_n v_n (spring and dashpot, capped at zero with ``limit_damping``) and
    F_t from the tangential law and the contact's spring (``_apply_law``, the force's own
    code). A pair sits in both discs' slot lists; the row of i < j is kept.
    """
    nx, ny, delta, touch, vn, vt, eta = _pair_kinematics(params, st, st.particles.integ.q, st.particles.integ.u)
    _, _, fn, ft, _, _ = _apply_law(scene, params.pp, delta, vn, vt, eta, st.contacts.hist_pp.T, touch, nx, ny,
                                    st.particles.radius, False, axis=0)
    fn, ft, touch = fn.T, ft.T, touch.T  # [N, K], as the table
    n, k = st.contacts.idx.shape
    once = touch & (st.contacts.idx > jnp.arange(n, dtype=st.contacts.idx.dtype)[:, None])
    count = jnp.sum(once.astype(jnp.int32))
    (slot,) = jnp.nonzero(once.ravel(), size=capacity, fill_value=0)
    used = jnp.arange(capacity) < count
    i = jnp.where(used, slot // k, 0).astype(jnp.int32)
    j = jnp.where(used, st.contacts.idx.ravel()[slot], 0).astype(jnp.int32)
    return {"contacts/pair": jnp.stack([i, j], 1), "contacts/count": count,
            "contacts/normal_force": jnp.where(used, fn.ravel()[slot], 0.0),
            "contacts/tangential_force": jnp.where(used, ft.ravel()[slot], 0.0)}



def energies(scene: Scene, params: Params, st: State) -> dict:
    """Kinetic (translational, rotational), gravitational and elastic energies, J.

    Elastic = ½ k_n δ² per contact (pairs and walls) + ½ k_t ξ² of the tangential springs;
    gravitational = −Σ m g·x (zero at the origin).
    """
    x, u = st.position, st.particles.integ.u
    act = st.particles.active
    ke_t = jnp.sum(jnp.where(act, 0.5 * st.particles.mass * jnp.sum(u[:, :2] ** 2, -1), 0.0))
    ke_r = jnp.sum(jnp.where(act, 0.5 * st.particles.inertia * u[:, 2] ** 2, 0.0))
    pe_g = -jnp.sum(jnp.where(act, st.particles.mass * (x @ params.gravity), 0.0))
    el = jnp.zeros((), x.dtype)
    if scene.n > 1 and st.contacts.idx.shape[1] > 0:
        xj, yj, Rj = _gather(st, ((x[:, 0], _FAR), (x[:, 1], _FAR), (st.particles.radius, 0.0)))
        *_, delta, touch = _pair_overlap(st, x[:, 0], x[:, 1], xj, yj, Rj)
        e = 0.5 * params.pp.kn * delta**2 + 0.5 * params.pp.kt * st.contacts.hist_pp.T**2  # [K, N]
        el = el + 0.5 * jnp.sum(jnp.where(touch, e, 0.0))  # each pair sits in two slots
    if scene.n_walls:
        delta, touch = wall_contacts(scene, params, st)
        e = 0.5 * params.pw.kn * delta**2 + 0.5 * params.pw.kt * st.contacts.hist_pw**2
        el = el + jnp.sum(jnp.where(touch, e, 0.0))
    return {"kinetic_translational": ke_t, "kinetic_rotational": ke_r,
            "potential_gravity": pe_g, "elastic": el}
