"""The DEM step: contact forces, integration, wall sensors and in-run checks (docs/model.md).

A run is built by ``make_run(discs, laws, dt, walls=...)`` -> (scene, params, state), which
composes ``make_scene`` (static), ``make_params`` (traced) and ``init_state`` (the state at t = 0).

``make_step(scene)`` returns pure functions of (params, state):

    needs_rebuild(state) -> bool      any particle moved more than skin/2 (cell list only)
    rebuild(params, state) -> state   new neighbour table (and walls' list), springs carried
    advance(params, state) -> state   one time step
    step(params, state) -> state      rebuild if needed, advance, then inlet/outlet blocks if due
    steps(params, state, n) -> state  step n times, branching only where something is due

Batched runs vmap ``advance`` and decide ``rebuild`` once for the batch (``runner.batched_step``).
Equations: normal F_n = k_n δ − η_n v_n, tangential laws of ``contact.tangential_force``,
torque τ_i = −R_i F_t (4.20), Newton–Euler m v' = F + m g, I ω' = τ (4.22–4.23). The force
on wall bin b is the sum of −F_{i,w} over particles touching it there (4.19), averaged over
the steps of each sample interval.
"""
from __future__ import annotations

import functools
import math
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from numpy.typing import ArrayLike

from silojax.core import geometry
from silojax.core.pytree import to_device
from silojax.dem import contact, discharge, drag, inlet, integrate, neighbors
from silojax.dem.discharge import OutletParams
from silojax.dem.drag import AirField
from silojax.dem.inlet import InletParams
from silojax.dem.materials import ContactLaw
from silojax.dem.model import (
    Checks,
    Contacts,
    Discs,
    Params,
    Particles,
    Scene,
    Sensors,
    State,
    Walls,
    disc_mass,
    layout,
    real_dtype,
)

_FAR = 1e6  # position of the sentinel "particle" behind empty neighbour slots (m)
# Largest initial overlap δ/min(R_i, R_j) (pairs) or δ/R_i (walls) ``init_state`` accepts.
# An overlap present at t = 0 is a compressed spring: ½ k_n δ² is released within half a
# contact period and throws the two bodies apart at up to v = δ √(k_n/m_eff). For two 3 mm
# soybeans that is 24 m/s at half a radius (Table 4.1's k_n; 7.6 m/s with the "fast" k_n/10)
# and 2.4 m/s (0.76 m/s) at 5 %. The limit sits just above what a settled bed holds, so a
# restart from one passes: the weight of a 1 m column of discs, 150 deep, on one contact is
# 150 m g/k_n ≈ 0.4 % of R (4 % with k_n/10). The presets' lattices start with gaps.
MAX_INITIAL_OVERLAP = 0.05


class InitialOverlapError(ValueError):
    """Particles (or a particle and a wall) overlap at t = 0 by more than
    ``MAX_INITIAL_OVERLAP`` of the smaller radius."""


# --------------------------------------------------------------------------- forces
def _apply_law(scene: Scene, law, delta, vn, vt, eta, hist, touch, nx, ny, R, implicit: bool, axis: int = 1):
    """Contact forces of one law on [N, K] contacts (``axis`` = 1) or [K, N] ones (``axis`` = 0),
    summed per particle over the contact axis.

    Returns the force [N, 2] and torque [N] on each particle, the per-contact normal and
    tangential forces and springs (zero where not touching) and the largest δ/R per particle.
    With an implicit dashpot the normal force here is the spring alone (the dashpot comes
    from the implicit solve), but the Coulomb cap uses spring plus dashpot, −η v_n taken
    with the velocity the last solve returned, i.e. the dashpot force the last step
    applied: the same model as the explicit schemes, reached as Δt → 0.
    """
    if implicit:
        # (A spring-only cap, used earlier, is a different friction law: the error
        # study found a Δt-independent 6 % in the wall pressure of a discharge against
        # velocity Verlet.)
        fn = law.kn * delta
        fn_cap = contact.normal_force(delta, vn, law.kn, eta, False)
    else:
        fn = fn_cap = contact.normal_force(delta, vn, law.kn, eta, scene.limit_damping)
    ft, xi = contact.tangential_force(law.model, hist, vt, fn_cap, law.kt, law.damping_t,
                                      law.mu, scene.dt)
    fn, ft = jnp.where(touch, fn, 0.0), jnp.where(touch, ft, 0.0)
    xi = jnp.where(touch, xi, 0.0)
    F = jnp.stack([jnp.sum(fn * nx - ft * ny, axis), jnp.sum(fn * ny + ft * nx, axis)], 1)
    tau = -R * jnp.sum(ft, axis=axis)
    ratio = jnp.max(jnp.where(touch, delta, 0.0), axis=axis) / R
    return F, tau, fn, ft, xi, ratio


def _gather(st: State, columns):
    """Partner values per slot, [K, N] each (slot-major, see ``_pair_kinematics``), from one
    gather of a [C, N+1] table; ``columns`` are (per-particle array, value behind empty
    slots) pairs."""
    one = jnp.ones((1,), columns[0][0].dtype)
    table = jnp.stack([jnp.concatenate([c, f * one]) for c, f in columns])
    return table[:, st.contacts.idx.T]


def _pair_overlap(st: State, x, y, xj, yj, Rj):
    """Normal (from j to i), distance, overlap and contact mask of every slot.

    Empty slots point at a sentinel far away, and inactive particles wait at parking
    spots 1.5 cutoffs apart outside the domain, so a pair touches only if both are active:
    no mask of the partner is needed.
    """
    nx, ny, dist = contact.frame_xy(x[None, :] - xj, y[None, :] - yj)
    delta = st.particles.radius[None, :] + Rj - dist
    return nx, ny, dist, delta, st.particles.active[None, :] & (delta > 0)


def wall_joints(a: ArrayLike, b: ArrayLike, tol: float = 1e-9) -> tuple:
    """Where the walls meet: ``((w, end_w, v, end_v), ...)`` for every wall end of w (0 = a,
    1 = b) that coincides with an end of another wall v, in NumPy, for ``Scene.wall_joints``.

    Ends closer than ``tol`` × the walls' extent count as one joint. The joints are static (a
    scene compiles only the ones it has); the walls themselves stay traced, so a batch over
    bottom angles keeps its joints as long as it keeps its topology.
    """
    a, b = np.asarray(a, float).reshape(-1, 2), np.asarray(b, float).reshape(-1, 2)
    if len(a) < 2:
        return ()
    ends = np.stack([a, b], 1)  # [W, 2 ends, 2]
    eps = tol * (float(np.max(np.abs(ends))) + 1.0)
    out = []
    for w in range(len(a)):
        for ew in (0, 1):
            for v in range(len(a)):
                for ev in (0, 1):
                    if v != w and np.max(np.abs(ends[w, ew] - ends[v, ev])) <= eps:
                        out.append((w, ew, v, ev))
    return tuple(out)


def _joint_mask(touch, s, joints: tuple, a, b, x, y):
    """``touch`` with a disc at a joint of walls counted once, [N, W].

    Each wall is a segment with rounded ends, so a disc over the joint of two walls meets
    both. A contact with wall w's end J (s = 0 or 1) is dropped when a wall v meeting w at J
    touches the same disc along its face (0 < s < 1) and w's end adds nothing v does not:
    - v and w are collinear (a wall cut into pieces): the end is v's face (else a disc on the
      joint feels twice the force, and one beside it a sideways push from the end cap);
    - w lies behind v's line as the disc sees it (a convex corner): J is part of v's face
      and the solid behind it is v's.
    At a concave corner (w on the disc's side of v's line: the silo's four corners seen from
    inside) both contacts stay: the disc overlaps w's solid too, and w's end contact grows
    from zero as the disc nears the corner, so the force stays continuous in time. Where
    only end contacts meet at a joint (a disc beyond both ends, at a convex corner or a
    collinear joint), the lower-numbered wall keeps its contact. A wall switched off (an
    open gate) touches nothing, so it covers nothing. ``joints``: ``wall_joints``; x, y [N, 1].
    """
    cross = lambda u, v: u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]  # noqa: E731
    e = b - a
    eu = e / jnp.maximum(jnp.sqrt(jnp.sum(e * e, -1)), 1e-300)[:, None]
    at_end = (touch & (s <= 0), touch & (s >= 1))  # end contacts at a, at b
    inner = touch & (s > 0) & (s < 1)
    drops = [jnp.zeros_like(touch[:, 0]) for _ in range(touch.shape[1])]
    for w, ew, v, ev in joints:
        far = (a, b)[1 - ew][w]  # w's other end, against v's line
        side_far = cross(eu[v], far - a[v])
        side_disc = cross(eu[v][None], jnp.concatenate([x, y], 1) - a[v][None])  # [N]
        collinear = jnp.abs(cross(eu[v], eu[w])) < 1e-6
        behind = collinear | (side_disc * side_far < 0)
        drop = at_end[ew][:, w] & ((inner[:, v] & behind) | (at_end[ev][:, v] if v < w else False))
        drops[w] = drops[w] | drop
    return touch & ~jnp.stack(drops, 1)


def _wall_overlap(params: Params, radius, active, x, y, joints: tuple = ()):
    """Contact parameter s, normal, distance, overlap and mask of every particle–wall pair,
    x and y as [N, 1]; a disc at a joint of walls is counted once (``_joint_mask``)."""
    a, b = params.wall_a, params.wall_b
    px, py, s = geometry.closest_point_xy(x, y, a[None, :, 0], a[None, :, 1], b[None, :, 0], b[None, :, 1])
    nx, ny, dist = contact.frame_xy(x - px, y - py)
    delta = radius[:, None] - dist
    touch = active[:, None] & (delta > 0) & (dist > 0)
    if params.wall_on is not None:  # an open gate takes no part
        touch = touch & params.wall_on[None, :]
    if joints:
        touch = _joint_mask(touch, s, joints, a, b, x, y)
    return s, nx, ny, dist, delta, touch


def wall_contacts(scene: Scene, params: Params, st: State) -> tuple[jax.Array, jax.Array]:
    """Overlap δ (m) and contact mask of every particle–wall pair, [N, W] each, as the force
    counts them (a disc at a joint once)."""
    x = st.position
    *_, delta, touch = _wall_overlap(params, st.particles.radius, st.particles.active, x[:, 0:1], x[:, 1:2], scene.wall_joints)
    return delta, touch


def _pair_kinematics(params: Params, st: State, q, u):
    """Normal, overlap, contact mask, normal and tangential relative speeds and the normal
    dashpot η of every slot, from positions q and velocities u ([N, 3] each).

    Slot-major, [K, N]: the neighbour table is stored [N, K] (jax-md's layout), but with
    K ≈ 6-20 the short minor axis leaves XLA's CPU loops and the per-particle sums over
    slots badly vectorised; over [K, N] each is a loop over N. Measured at 7,500 discs, a
    sum over the slots of a product: 60-73 µs against 127-130 µs."""
    x, y, vx, vy, w = q[:, 0], q[:, 1], u[:, 0], u[:, 1], u[:, 2]
    R, m = st.particles.radius, st.particles.mass
    xj, yj, vxj, vyj, wj, Rj, mj = _gather(
        st, ((x, _FAR), (y, _FAR), (vx, 0.0), (vy, 0.0), (w, 0.0), (R, 0.0), (m, 1.0)))
    nx, ny, dist, delta, touch = _pair_overlap(st, x, y, xj, yj, Rj)
    dvx, dvy = vx[None, :] - vxj, vy[None, :] - vyj
    vn = dvx * nx + dvy * ny
    vt = dvy * nx - dvx * ny - (R[None, :] * w[None, :] + Rj * wj)
    m_eff = m[None, :] * mj / (m[None, :] + mj)
    return nx, ny, delta, touch, vn, vt, params.pp.eta_n(m_eff)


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


def pair_terms(scene: Scene, params: Params, st: State, q: jax.Array, u: jax.Array, hist_pp: jax.Array,
               implicit: bool) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array, tuple[jax.Array, jax.Array, jax.Array]]:
    """Particle–particle contacts over the neighbour slots (component-wise arrays, [K, N]).

    Returns (force N, torque N·m, tangential springs [N, K] m, δ/R, damping terms [K, N]):
    the pair half of ``DEMDynamics.force``, public so that benchmarks can time it alone. The
    work is slot-major (``_pair_kinematics``); the springs go in and out as stored."""
    nx, ny, delta, touch, vn, vt, eta = _pair_kinematics(params, st, q, u)
    F, tau, fn, ft, xi, ratio = _apply_law(scene, params.pp, delta, vn, vt, eta, hist_pp.T, touch,
                                           nx, ny, st.particles.radius, implicit, axis=0)
    # (each pair sits in both discs' lists, so δ/R_i over i's slots covers δ/min(R_i, R_j))
    damp = (nx, ny, jnp.where(touch, eta, 0.0))
    return F, tau, xi.T, ratio, damp


def _take_rows(a: jax.Array, rows: jax.Array, fill) -> jax.Array:
    """Rows ``rows`` of ``a``; a row past the last (an empty row of the walls' list) is ``fill``."""
    return jnp.take(a, rows, axis=0, mode="fill", fill_value=fill)


def wall_terms(scene: Scene, params: Params, st: State, q: jax.Array, u: jax.Array, hist_pw: jax.Array,
               implicit: bool) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array, dict]:
    """Particle–wall contacts [N, W], or [M, W] over the walls' list; walls are fixed
    segments with rounded ends.

    Returns (force N, torque N·m, tangential springs [N, W] m, δ/R, wall terms): the wall
    half of ``DEMDynamics.force``, public so that benchmarks can time it alone. With the
    walls' list (``Contacts.near``) the contacts are worked out on its M rows only: the
    same arithmetic on the same particles, whose results go back to their rows (the others
    touch no wall, so they get zeros, as before). An empty row is a far, inactive particle
    of unit radius and mass (no contact, and no 0/0 for the gradient to meet). The wall
    terms (``wall``) stay on the rows, with ``rows`` saying which (None: all N)."""
    rows = st.contacts.near
    R, m, act, hist = st.particles.radius, st.particles.mass, st.particles.active, hist_pw
    if rows is not None:
        q, u = _take_rows(q, rows, _FAR), _take_rows(u, rows, 0.0)
        R, m, act, hist = (_take_rows(R, rows, 1.0), _take_rows(m, rows, 1.0), _take_rows(act, rows, False),
                           _take_rows(hist_pw, rows, 0.0))
    x, y, vx, vy, w = q[:, 0:1], q[:, 1:2], u[:, 0:1], u[:, 1:2], u[:, 2:3]
    Rc, mc = R[:, None], m[:, None]
    a, b = params.wall_a, params.wall_b
    s, nx, ny, dist, delta, touch = _wall_overlap(params, R, act, x, y, scene.wall_joints)
    vn = vx * nx + vy * ny
    vt = vy * nx - vx * ny - Rc * w
    eta = params.pw.eta_n(mc)  # [N, 1]: one square root per particle, not per wall
    F, tau, fn, ft, xi, ratio = _apply_law(scene, params.pw, delta, vn, vt, eta, hist, touch,
                                           nx, ny, R, implicit)
    ab = b - a
    L = contact.safe_norm(ab)
    ex, ey = ab[:, 0] / L, ab[:, 1] / L
    ft_along = -ft * (-ny * ex[None] + nx * ey[None])  # force on the wall along a→b
    wall = dict(nx=nx, ny=ny, s=s, fn=fn, ft_along=ft_along, ft=ft,
                eta=jnp.where(touch, eta, 0.0), touch=touch, rows=rows)
    if rows is not None:  # back to the particles' rows (empty rows are dropped)
        n = st.particles.radius.shape[0]
        F = jnp.zeros((n, 2), F.dtype).at[rows].set(F, mode="drop")
        tau = jnp.zeros((n,), tau.dtype).at[rows].set(tau, mode="drop")
        ratio = jnp.zeros((n,), ratio.dtype).at[rows].set(ratio, mode="drop")
        xi = hist_pw.at[rows].set(xi, mode="drop")
    return F, tau, xi, ratio, wall


def _add_rows(a: jax.Array, v: jax.Array, rows: jax.Array | None) -> jax.Array:
    """a + v, with v on the walls' list's rows (``rows``; None: on every row)."""
    return a + v if rows is None else a.at[rows].add(v, mode="drop")


class ForceAux(NamedTuple):
    """What ``DEMDynamics.force`` reports beside the force. ``pair_damp`` (n_x, n_y, η per
    slot, [K, N]) and ``wall`` (the wall terms of ``wall_terms``) are None where the scene has no pairs
    or no walls; ``overlap_ratio`` is each particle's largest δ/R; ``cg_residual`` the implicit
    solve's relative residual ‖r‖/‖b‖, None until ``solve`` returns a copy with it."""
    pair_damp: tuple | None
    wall: dict | None
    overlap_ratio: jax.Array
    cg_residual: jax.Array | None = None


class DEMDynamics:
    """The ``Dynamics`` of ``silojax.dem.integrate`` for a DEM state (built inside a trace)."""

    def __init__(self, scene: Scene, params: Params, st: State):
        self.scene, self.params, self.st = scene, params, st
        self.implicit = integrate.implicit_damping(scene.integrator)
        act = st.particles.active
        m3 = jnp.stack([st.particles.mass, st.particles.mass, st.particles.inertia], axis=1)
        self.mass = jnp.where(act[:, None], m3, 1.0)
        self.inv_mass = jnp.where(act[:, None], 1.0 / self.mass, 0.0)

    def force(self, q: jax.Array, u: jax.Array,
              carry: tuple[jax.Array, jax.Array]) -> tuple[jax.Array, tuple[jax.Array, jax.Array], ForceAux]:
        scene, params, st = self.scene, self.params, self.st
        hist_pp, hist_pw = carry
        F = jnp.zeros_like(q[:, :2])
        tau = jnp.zeros_like(q[:, 2])
        ratio = jnp.zeros_like(q[:, 2])
        damp = wall = None
        if st.contacts.idx.shape[1] > 0 and scene.n > 1:
            Fp, tp, hist_pp, rp, damp = pair_terms(scene, params, st, q, u, hist_pp, self.implicit)
            F, tau, ratio = F + Fp, tau + tp, jnp.maximum(ratio, rp)
        if scene.n_walls:
            Fw, tw, hist_pw, rw, wall = wall_terms(scene, params, st, q, u, hist_pw, self.implicit)
            F, tau, ratio = F + Fw, tau + tw, jnp.maximum(ratio, rw)
        F = F + st.particles.mass[:, None] * params.gravity[None, :]
        if scene.air:
            F = F + drag.drag(params.air, q[:, :2], u[:, :2], st.particles.radius, scene.thickness)
        f = jnp.concatenate([F, tau[:, None]], axis=1) * st.particles.active[:, None]
        return f, (hist_pp, hist_pw), ForceAux(damp, wall, ratio)

    # --- implicit normal dashpot: (M + Δt C) u = rhs, C = Σ η n nᵀ over contacts -------
    def _damping_apply(self, aux, v):
        vx, vy = v[:, 0], v[:, 1]
        ox = jnp.zeros_like(vx)
        oy = jnp.zeros_like(vy)
        if aux.pair_damp is not None:
            nx, ny, eta = aux.pair_damp
            z = jnp.zeros((1,), v.dtype)
            idx = self.st.contacts.idx.T  # slot-major, as pair_terms' damping terms
            vxj = jnp.concatenate([vx, z])[idx]
            vyj = jnp.concatenate([vy, z])[idx]
            c = eta * ((vx[None, :] - vxj) * nx + (vy[None, :] - vyj) * ny)
            ox, oy = ox + jnp.sum(c * nx, 0), oy + jnp.sum(c * ny, 0)
        if aux.wall is not None:
            wl, rows = aux.wall, aux.wall["rows"]
            vxw, vyw = (vx, vy) if rows is None else (_take_rows(vx, rows, 0.0), _take_rows(vy, rows, 0.0))
            c = wl["eta"] * (vxw[:, None] * wl["nx"] + vyw[:, None] * wl["ny"])
            ox, oy = _add_rows(ox, jnp.sum(c * wl["nx"], 1), rows), _add_rows(oy, jnp.sum(c * wl["ny"], 1), rows)
        return jnp.stack([ox, oy], 1)

    def _block_diag(self, aux):
        """Per-particle 2×2 blocks of (M + Δt C) (the Jacobi preconditioner): (a, b, d)."""
        m = self.mass[:, 0]
        a, b, d = m, jnp.zeros_like(m), m
        dt = self.scene.dt
        wall = None if aux.wall is None else (aux.wall["nx"], aux.wall["ny"], aux.wall["eta"])
        rows = None if aux.wall is None else aux.wall["rows"]
        for terms, ax, at in ((aux.pair_damp, 0, None), (wall, 1, rows)):  # pairs [K, N], walls [N or M, W]
            if terms is not None:
                nx, ny, eta = terms
                a = _add_rows(a, dt * jnp.sum(eta * nx * nx, ax), at)
                b = _add_rows(b, dt * jnp.sum(eta * nx * ny, ax), at)
                d = _add_rows(d, dt * jnp.sum(eta * ny * ny, ax), at)
        return a, b, d

    def solve(self, aux: ForceAux, rhs: jax.Array, dt: float) -> tuple[jax.Array, ForceAux]:
        """(u, aux): the implicit dashpot's velocity from (M + Δt C) u = rhs by Jacobi-
        preconditioned CG, and ``aux`` with the solve's relative residual."""
        act = self.st.particles.active[:, None]
        b = jnp.where(act, rhs[:, :2], 0.0)
        m = self.mass[:, 0:1]
        A = lambda v: m * v + dt * self._damping_apply(aux, v)  # noqa: E731
        ba, bb, bd = self._block_diag(aux)
        det = ba * bd - bb * bb
        ia, ib, id_ = bd / det, -bb / det, ba / det
        P = lambda r: jnp.stack([ia * r[:, 0] + ib * r[:, 1], ib * r[:, 0] + id_ * r[:, 1]], 1)  # noqa: E731
        v = P(b)
        r = b - A(v)
        z = P(r)
        p = z
        rz = jnp.sum(r * z)
        # Iterations stop updating once the residual is at round-off: dividing by vanishing
        # p·Ap and r·z would otherwise give NaN gradients through the loop.
        tol = (64 * jnp.finfo(b.dtype).eps) ** 2 * jnp.maximum(rz, jnp.finfo(b.dtype).tiny)

        def body(_: jax.Array,
                 c: tuple[jax.Array, jax.Array, jax.Array, jax.Array]) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
            v, r, p, rz = c
            live = rz > tol
            Ap = A(p)
            pAp = jnp.sum(p * Ap)
            live = live & (pAp > 0)
            alpha = jnp.where(live, rz / jnp.where(live, pAp, 1.0), 0.0)
            v = v + alpha * p
            r = r - alpha * Ap
            z = P(r)
            rz_new = jnp.sum(r * z)
            beta = jnp.where(live, rz_new / jnp.where(live, rz, 1.0), 0.0)
            return v, r, jnp.where(live, z + beta * p, p), jnp.where(live, rz_new, rz)

        v, r, _, _ = jax.lax.fori_loop(0, self.scene.cg_iterations, body, (v, r, p, rz))
        rs, bs = jax.lax.stop_gradient(r), jax.lax.stop_gradient(b)
        res = contact.safe_norm(rs.ravel()) / jnp.maximum(contact.safe_norm(bs.ravel()), 1e-300)
        w = rhs[:, 2:3] * self.inv_mass[:, 2:3]
        return jnp.concatenate([v, w], axis=1), aux._replace(cg_residual=res)


# --------------------------------------------------------------------------- sensors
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


# --------------------------------------------------------------------------- step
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
    ``neighbors`` overflow) for the caller to read; ``runner.rollout`` and ``runner.run``
    check Δt first (``runner.check_stable``) and raise on both."""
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
        return inlet.due(scene, st) if scene.has_inlet else jnp.asarray(False)

    def insert(params: Params, st: State) -> State:
        return inlet.insert(scene, params, st) if scene.has_inlet else st

    def outlet_due(st: State) -> jax.Array:
        return discharge.due(scene, st) if scene.has_outlet else jnp.asarray(False)

    def outlet(params: Params, st: State) -> State:
        return discharge.block(scene, params, st) if scene.has_outlet else st

    def step(params: Params, st: State) -> State:
        st = jax.lax.cond(needs_rebuild(st), lambda s: rebuild(params, s), lambda s: s, st)
        # (inserted discs leave their parking spots, so the next step rebuilds the list)
        return blocks(params, advance(params, st))

    def blocks(params: Params, st: State) -> State:
        """What ``step`` does after ``advance``: the inlet's and the outlet's blocks, where due."""
        if scene.has_inlet:
            st = jax.lax.cond(inlet_due(st), lambda s: insert(params, s), lambda s: s, st)
        if scene.has_outlet:
            st = jax.lax.cond(outlet_due(st), lambda s: outlet(params, s), lambda s: s, st)
        return st

    def blocks_or_rebuild_due(st: State) -> jax.Array:
        due = needs_rebuild(st)
        if scene.has_inlet:
            due = due | inlet_due(st)
        if scene.has_outlet:
            due = due | outlet_due(st)
        return due

    def steps(params: Params, st: State, n: int | jax.Array) -> State:
        """``step`` ``n`` times: the same operations in the same order, so the same numbers.

        Each ``lax.cond`` of ``step`` costs about 0.1-0.2 ms at 7,500 discs even when its
        branch is not taken (its state is passed through a branch), i.e. 10 % of a settled
        bed's step; here the steps run as an inner loop of ``advance`` alone while nothing is
        due, and the branches run only where the inner loop stops: before a step that needs
        a rebuild, and after a step with an inlet or outlet block (every ``inlet_every`` /
        ``outlet_every`` steps). A ``while_loop``: forward only (``jax.jvp`` goes through it,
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


# --------------------------------------------------------------------------- set-up
def initial_overlaps(params: Params, position: ArrayLike, radius: ArrayLike, mass: ArrayLike, active: ArrayLike) -> dict:
    """The largest overlaps among active particles at t = 0 (NumPy, before any step).

    Pairs come from a k-d tree over the active centres (``scipy.spatial.cKDTree``, pairs
    closer than 2 R_max): memory grows with the number of close pairs, not N², so a
    10,000-disc bed costs milliseconds. Walls are segments with rounded ends, as in the
    step (``geometry.wall_distance``), only those switched on (``params.wall_on``).

    Returns ``ratio`` (largest δ/min(R_i, R_j) or δ/R_i), ``kind`` ("pair" / "wall" / None),
    ``i``, ``j`` (particle, partner particle or wall), ``delta`` (m), ``k_n`` (N/m),
    ``m_eff`` (kg), ``launch_speed`` δ √(k_n/m_eff) (m/s), ``n_beyond`` (contacts over
    ``MAX_INITIAL_OVERLAP``) and ``elastic`` = Σ ½ k_n δ² over all overlaps (J).
    """
    from scipy.spatial import cKDTree

    act = np.flatnonzero(np.asarray(active, bool))
    out = dict(ratio=0.0, kind=None, i=-1, j=-1, delta=0.0, k_n=0.0, m_eff=0.0, launch_speed=0.0,
               n_beyond=0, elastic=0.0)
    if act.size == 0:
        return out
    x = np.asarray(position, np.float64)[act]
    R = np.asarray(radius, np.float64)[act]
    m = np.asarray(mass, np.float64)[act]
    cands = []  # (ratio, delta, i, j, kind, k, m_eff) arrays per kind
    if act.size > 1:
        pairs = cKDTree(x).query_pairs(2.0 * float(R.max()), output_type="ndarray")
        if len(pairs):
            a, b = pairs[:, 0], pairs[:, 1]
            d = R[a] + R[b] - np.linalg.norm(x[a] - x[b], axis=1)
            k = float(params.pp.kn)
            sel = d > 0
            a, b, d = a[sel], b[sel], d[sel]
            cands.append((d / np.minimum(R[a], R[b]), d, act[a], act[b], "pair", k, m[a] * m[b] / (m[a] + m[b])))
    wa, wb = np.asarray(params.wall_a, np.float64), np.asarray(params.wall_b, np.float64)
    if len(wa):
        d = R[:, None] - geometry.wall_distance(x, wa, wb)
        if params.wall_on is not None:
            d = np.where(np.asarray(params.wall_on, bool)[None, :], d, 0.0)
        p, w = np.nonzero(d > 0)
        k = float(params.pw.kn)
        cands.append((d[p, w] / R[p], d[p, w], act[p], w, "wall", k, m[p]))
    for ratio, d, i, j, kind, k, m_eff in cands:
        out["elastic"] += float(np.sum(0.5 * k * d**2))
        out["n_beyond"] += int(np.sum(ratio > MAX_INITIAL_OVERLAP))
        if ratio.size and ratio.max() > out["ratio"]:
            t = int(np.argmax(ratio))
            out.update(ratio=float(ratio[t]), kind=kind, i=int(i[t]), j=int(j[t]), delta=float(d[t]),
                       k_n=k, m_eff=float(m_eff[t]), launch_speed=float(d[t] * math.sqrt(k / m_eff[t])))
    return out


def check_initial_overlaps(rep: dict, limit: float = MAX_INITIAL_OVERLAP) -> None:
    """``InitialOverlapError`` naming the worst contact of ``initial_overlaps`` when its
    δ/R exceeds ``limit``."""
    if rep["ratio"] <= limit:
        return
    who = (f"particles {rep['i']} and {rep['j']} overlap" if rep["kind"] == "pair"
           else f"particle {rep['i']} overlaps wall {rep['j']}")
    radius = "the smaller radius" if rep["kind"] == "pair" else "its radius"
    more = rep["n_beyond"] - 1
    raise InitialOverlapError(
        f"initial overlap: {who} by {rep['delta']:.4g} m = {rep['ratio']:.3g} of {radius}; allowed "
        f"at most {limit:g} of it (engine.MAX_INITIAL_OVERLAP)"
        + (f"; {more} more contact{'s' if more > 1 else ''} beyond the limit" if more > 0 else "")
        + f". Released at the first step, the spring energy ½ k_n δ² throws them apart at up to "
        f"v = δ √(k_n/m_eff) = {rep['launch_speed']:.3g} m/s (k_n = {rep['k_n']:.4g} N/m, "
        f"m_eff = {rep['m_eff']:.4g} kg). Fix: move them apart (start from a lattice with a gap), "
        "let them settle first with softer contacts, or, if the overlap is meant, pass "
        "allow_overlap=True to engine.make_run or init_state (scene files: [scene] allow_overlap = true)")


def init_state(
    scene: Scene,
    params: Params,
    position: ArrayLike,
    velocity: ArrayLike | None = None,
    omega: ArrayLike | None = None,
    radius: ArrayLike | None = None,
    density: ArrayLike = 1000.0,
    active: ArrayLike | None = None,
    species: ArrayLike | None = None,
    layer: ArrayLike | None = None,
    angle: ArrayLike | None = None,
    park: ArrayLike | None = None,
    ke_limit: float | None = None,
    inlet_seed: int = 0,
    neighbor_slots: int = 0,
    allow_overlap: bool = False,
) -> State:
    """Initial state for ``scene``: masses from ρ π r² t, first force, neighbour table.

    Arrays are per particle (capacity ``scene.n``); ``active`` defaults to all True.
    ``park`` (the parking spots of inactive particles) comes from ``model.layout``.
    With an inlet, the inactive slots after the last active one are its queue.
    ``neighbor_slots``: neighbour slots to allocate beyond what the initial positions need,
    with a cell capacity for a dense bed (a silo filled from empty starts with no contacts,
    and would otherwise grow by overflow).
    Active particles may not start overlapping each other or a wall by more than
    ``MAX_INITIAL_OVERLAP`` of the smaller radius (``InitialOverlapError``) unless
    ``allow_overlap``; parked (inactive) particles are ignored.
    """
    dt_ = real_dtype(scene)
    # The per-particle arrays are made in NumPy and moved to JAX once: op by op in JAX each
    # operation would be compiled for its shapes (about 25 per scene, 10-50 ms each even
    # from the persistent cache), and the arithmetic is the same IEEE operations.
    f_ = np.dtype(dt_)
    n = scene.n
    pos = np.asarray(position, f_).reshape(n, 2)
    vel = np.zeros((n, 2), f_) if velocity is None else np.asarray(velocity, f_).reshape(n, 2)
    om = np.zeros((n,), f_) if omega is None else np.asarray(omega, f_).reshape(n)
    ang = np.zeros((n,), f_) if angle is None else np.asarray(angle, f_).reshape(n)
    R = np.broadcast_to(np.asarray(radius, f_), (n,)).copy()
    rho = np.broadcast_to(np.asarray(density, f_), (n,))
    act = np.ones((n,), bool) if active is None else np.asarray(active, bool).reshape(n)
    mass = disc_mass(rho, R, f_.type(scene.thickness))
    inertia = f_.type(0.5) * mass * R**2
    if park is None:
        park = np.full((n, 2), _FAR / 10, f_) + np.arange(n, dtype=f_)[:, None]
    park = np.asarray(park, f_)
    pos = np.where(act[:, None], pos, park)
    vel = np.where(act[:, None], vel, f_.type(0.0))
    overlaps = initial_overlaps(params, pos, R, mass, act)
    if not allow_overlap:
        check_initial_overlaps(overlaps)
    sp = np.zeros((n,), np.int32) if species is None else np.asarray(species, np.int32)
    ly = np.zeros((n,), np.int32) if layer is None else np.asarray(layer, np.int32)
    if scene.neighbor == "cell-list":
        nfn = neighbors.jaxmd_neighbor_fn(scene.box, scene.cutoff, scene.capacity_multiplier)
        dense = neighbors.dense_cell_capacity(scene.cutoff, float(np.min(R))) if neighbor_slots else 0
        nbrs = neighbors.allocate(nfn, to_device(pos - np.asarray(scene.origin, f_)), neighbor_slots, dense)
        idx = nbrs.idx
    else:
        nbrs = None
        idx = jnp.asarray(neighbors.all_pairs_idx(n))
    q = np.concatenate([pos, ang[:, None]], 1)
    u = np.concatenate([vel, om[:, None]], 1)
    if ke_limit is None:
        # Far more than gravity (and the springs of any allowed initial overlap) can ever
        # supply across the domain: blow-up, not physics. Without the elastic term a scene
        # at rest in zero gravity, started overlapping, would read as a blow-up.
        g = float(np.linalg.norm(np.asarray(params.gravity)))
        span = float(np.linalg.norm(np.asarray(scene.box)))
        m64 = mass.astype(np.float64)
        ke0 = float(np.sum(0.5 * m64 * np.sum(vel.astype(np.float64) ** 2, -1) + 0.5 * inertia * om.astype(np.float64) ** 2))
        m_total = float(np.sum(m64))
        # air drag can bring a particle up to the air's fastest speed
        u_air = float(np.max(np.abs(np.asarray(params.air.u))) * abs(float(params.air.scale))) if scene.air else 0.0
        ke_limit = 10.0 * (ke0 + overlaps["elastic"] + m_total * g * span + m_total * 2.0 * u_air**2) + 1e-12
    j = to_device
    zero = j(0.0, f_)
    step0 = j(0, np.int64 if f_ == np.float64 else np.int32)
    i0 = j(0, np.int32)
    st = State(
        particles=Particles(integ=integrate.IntegratorState(j(q), j(u), j(np.zeros_like(q)), j(q), j(u)),
                            radius=j(R), mass=j(mass), inertia=j(inertia), species=j(sp), layer=j(ly),
                            active=j(act), park=j(park)),
        contacts=Contacts(idx=idx, nbrs=nbrs, ref_pos=j(pos), hist_pp=j(np.zeros(idx.shape, f_)),
                          hist_pw=j(np.zeros((n, scene.n_walls), f_)), n_rebuilds=i0),
        sensors=Sensors(j(np.zeros((scene.n_bins, 4), f_)), i0),
        time=zero, step=step0,
        checks=Checks(ke_limit=j(ke_limit, f_), max_overlap_seen=zero, cg_residual=zero,
                      fail_code=i0, fail_step=step0, fail_particle=i0),
        inlet=inlet.init_state(act, inlet_seed, dt_) if scene.has_inlet else None,
        outlet=discharge.init_state(n, inlet_seed, dt_) if scene.has_outlet else None,
    )
    st = with_near_walls(scene, params, st)
    return st.replace(particles=st.particles.replace(integ=_first_force(scene, params, st)))


def with_near_walls(scene: Scene, params: Params, st: State) -> State:
    """``st`` with the walls' list made at its positions (``Contacts.near``), in NumPy: for
    cell-list scenes with walls, where the rows it needs (``neighbors.near_wall_capacity``,
    never fewer than it has, so growing after an overflow) are at most
    ``neighbors.NEAR_WALL_MAX_SHARE`` of the particles; else without one (the wall terms
    over every particle: the same forces). Whoever resets ``ref_pos`` to the positions
    (a new neighbour list) calls this, since the next rebuild is due by moves from there."""
    c = st.contacts
    if scene.neighbor != "cell-list" or not scene.n_walls:
        return st
    pos, R, act = (np.asarray(v) for v in (st.position, st.particles.radius, st.particles.active))
    a, b = np.asarray(params.wall_a), np.asarray(params.wall_b)
    mask = np.asarray(neighbors.near_wall_mask(pos, R, act, a, b, scene.skin))
    count = int(mask.sum())
    seen = max(count, int(c.near_count) if c.near_count is not None else 0)
    cap = max(neighbors.near_wall_capacity(seen, a, b, float(np.min(R)), scene.n),
              0 if c.near is None else int(c.near.shape[0]))
    if cap > neighbors.NEAR_WALL_MAX_SHARE * scene.n:
        return st.replace(contacts=c.replace(near=None, near_count=None))
    rows = np.full(cap, scene.n, np.int32)
    found = np.flatnonzero(mask)[:cap]
    rows[:len(found)] = found
    return st.replace(contacts=c.replace(near=to_device(rows), near_count=to_device(np.int32(count))))


def near_overflowed(st: State) -> bool:
    """Whether the walls' list (of any member of a batch) missed particles at a rebuild."""
    c = st.contacts
    return c.near is not None and bool(np.any(np.asarray(c.near_count) > c.near.shape[-1]))


@functools.partial(jax.jit, static_argnums=0)
def _first_force(scene: Scene, params: Params, st: State):
    """The integrator state with the first force, compiled once per scene: evaluated op by op,
    the contact law's few hundred operations each compiled on their own (seconds per scene).
    It does not count as a step of tangential history: its springs are dropped."""
    dyn = DEMDynamics(scene, params, st)
    c, i = st.contacts, st.particles.integ
    integ, _, _ = integrate.init(scene.integrator, i.q, i.u, dyn, (c.hist_pp, c.hist_pw), scene.dt)
    return integ


def make_scene(
    n: int,
    dt: float,
    *,
    radius: ArrayLike,
    positions: ArrayLike,
    wall_a: ArrayLike | None = None,
    wall_b: ArrayLike | None = None,
    wall_bins: tuple[int, ...] | None = None,
    neighbor: str = "auto",
    skin: float = 1e-3,
    domain: tuple | None = None,
    **kw: Any,
) -> tuple[Scene, np.ndarray]:
    """A Scene plus the parking spots for it, from plain arrays (positions [N, 2] m)."""
    strategy = neighbors.choose(neighbor, n)
    wa = np.zeros((0, 2)) if wall_a is None else np.asarray(wall_a, float).reshape(-1, 2)
    wb = np.zeros((0, 2)) if wall_b is None else np.asarray(wall_b, float).reshape(-1, 2)
    if wall_bins is None:
        wall_bins = (1,) * len(wa)
    R = np.broadcast_to(np.asarray(radius, float), (n,))
    cutoff, park, origin, box = layout(n, R, np.asarray(positions, float).reshape(n, 2), wa, wb,
                                       skin, domain)
    scene = Scene(n=n, dt=float(dt), wall_bins=tuple(int(b) for b in wall_bins), wall_joints=wall_joints(wa, wb),
                  neighbor=strategy,
                  skin=float(skin), cutoff=cutoff, origin=origin, box=box, **kw)
    return scene, park


def make_params(scene: Scene, pp: ContactLaw, pw: ContactLaw, gravity: ArrayLike = (0.0, -9.81),
                wall_a: ArrayLike | None = None, wall_b: ArrayLike | None = None,
                inlet_params: InletParams | None = None, outlet_params: OutletParams | None = None,
                wall_on: ArrayLike | None = None, air_field: AirField | None = None) -> Params:
    """Traced parameters; ``inlet_params`` (``silojax.dem.inlet.make_params``) when the scene
    has an inlet, ``outlet_params`` (``silojax.dem.discharge.make_params``) when it has an open
    outlet; ``wall_on`` [W] bool marks the walls that take part (default all);
    ``air_field`` (``silojax.dem.drag.AirField``, built by ``silojax.fluid.background``) when the scene has air drag."""
    dt_ = real_dtype(scene)
    if scene.has_inlet != (inlet_params is not None):
        raise ValueError("inlet parameters are needed exactly when the scene has an inlet "
                         f"(scene.inlet_every = {scene.inlet_every})")
    wa = jnp.zeros((0, 2), dt_) if wall_a is None else jnp.asarray(wall_a, dt_).reshape(-1, 2)
    wb = jnp.zeros((0, 2), dt_) if wall_b is None else jnp.asarray(wall_b, dt_).reshape(-1, 2)
    cast = lambda law: jax.tree.map(lambda a: jnp.asarray(a, dt_), law)  # noqa: E731
    if scene.has_outlet != (outlet_params is not None):
        raise ValueError("outlet parameters are needed exactly when the scene has an open outlet "
                         f"(scene.outlet_every = {scene.outlet_every})")
    ip = None if inlet_params is None else jax.tree.map(lambda a: jnp.asarray(a, dt_), inlet_params)
    op = None if outlet_params is None else outlet_params.replace(
        y_cut=jnp.asarray(outlet_params.y_cut, dt_), lower=jnp.asarray(outlet_params.lower, dt_),
        upper=jnp.asarray(outlet_params.upper, dt_), velocity=jnp.asarray(outlet_params.velocity, dt_))
    on = None
    if wall_on is not None:
        on = jnp.asarray(wall_on, bool).reshape(-1)
        if on.shape[0] != wa.shape[0]:
            raise ValueError(f"wall_on has {on.shape[0]} entries for {wa.shape[0]} walls")
    if scene.air != (air_field is not None):
        raise ValueError(f"an air field is needed exactly when the scene has air drag (scene.air = {scene.air})")
    air = None if air_field is None else jax.tree.map(lambda a: jnp.asarray(a, dt_), air_field)
    return Params(cast(pp), cast(pw), jnp.asarray(gravity, dt_), wa, wb, ip, op, on, air)


def make_run(
    discs: Discs,
    laws: tuple[ContactLaw, ContactLaw],
    dt: float,
    *,
    walls: Walls | None = None,
    gravity: ArrayLike = (0.0, -9.81),
    inlet: InletParams | None = None,
    outlet: OutletParams | None = None,
    air: AirField | None = None,
    seed: int = 0,
    neighbor_slots: int = 0,
    allow_overlap: bool = False,
    ke_limit: float | None = None,
    **scene_options: Any,
) -> tuple[Scene, Params, State]:
    """``(scene, params, state)`` of a run of ``discs`` inside ``walls`` (None: no walls), with
    the contact laws ``laws`` = (particle–particle, particle–wall), time step ``dt`` (s) and
    ``gravity`` (m/s²): ``make_scene``, then ``make_params``, then ``init_state``.

    ``inlet``, ``outlet`` and ``air`` are the parameters of the blocks the scene has
    (``inlet.make_params``, ``discharge.make_params``, ``drag.AirField``), at any float type:
    they are cast to the scene's. The scene compiles air drag exactly when ``air`` is given
    (``Scene.air``); its inlet and outlet blocks are its keywords. ``seed`` seeds the inlet's and the outlet's random draws;
    ``neighbor_slots``, ``allow_overlap`` and ``ke_limit`` are ``init_state``'s. Every other
    keyword is the scene's (``make_scene``: ``neighbor``, ``skin``, ``domain``, and the
    ``Scene`` fields such as ``integrator``, ``dtype``, ``thickness``, ``inlet_every``).
    """
    d, w = discs, walls if walls is not None else Walls(None, None)
    pp, pw = laws
    scene, park = make_scene(d.n, dt, radius=d.radius, positions=d.position, wall_a=w.a, wall_b=w.b,
                             wall_bins=w.bins, air=air is not None, **scene_options)
    params = make_params(scene, pp, pw, gravity, w.a, w.b, inlet, outlet, wall_on=w.on, air_field=air)
    state = init_state(scene, params, d.position, d.velocity, d.omega, d.radius, d.density, active=d.active,
                       species=d.species, layer=d.layer, angle=d.angle, park=park, ke_limit=ke_limit,
                       inlet_seed=seed, neighbor_slots=neighbor_slots, allow_overlap=allow_overlap)
    return scene, params, state


# --------------------------------------------------------------------------- energies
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
