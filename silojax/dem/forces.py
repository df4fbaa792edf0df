"""Contact forces of the DEM (docs/model.md): the contact laws applied to every
particle–particle and particle–wall contact, and ``DEMDynamics``, the ``Dynamics`` of
``silojax.dem.integrate`` for a DEM state.

Pairs are the neighbour table's slots, worked slot-major ([K, N], ``_pair_kinematics``);
walls are fixed segments with rounded ends, a disc at a joint of walls counted once
(``wall_joints``, ``_joint_mask``), worked over the walls' list's rows where the scene has
one (``wall_terms``). Equations: normal F_n = k_n δ − η_n v_n (N), with the overlap δ (m),
the normal relative speed v_n (m/s) and the dashpot η_n (N s/m, ``ContactLaw.eta_n``:
2 ζ √(k_n m_eff) per contact for a damping ratio ζ); the tangential laws of
``contact.tangential_force``; torque τ_i = −R_i F_t (4.20, N·m). The
generalised force per particle (F_x, F_y, τ), with gravity m g and air drag added, is what
the integrators step by Newton–Euler m v' = F + m g, I ω' = τ (4.22–4.23). Under the
implicit dashpot F_n here is the spring alone, and ``DEMDynamics.solve`` takes the dashpot
by backward Euler: (M + Δt C) u = rhs with C = Σ η n nᵀ over the contacts (``implicit``).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from numpy.typing import ArrayLike

from silojax.core import drag, geometry
from silojax.dem import contact, integrate
from silojax.dem.implicit import block_jacobi, pcg
from silojax.dem.model import Params, Scene, State

_FAR = 1e6  # position of the sentinel "particle" behind empty neighbour slots (m)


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
    own = (a[None, :] for a in (vx, vy, w, R, m))
    vn, vt, eta = pair_motion(params.pp, nx, ny, *own, vxj, vyj, wj, Rj, mj)
    return nx, ny, delta, touch, vn, vt, eta


def pair_motion(law, nx, ny, vx, vy, w, R, m, vxj, vyj, wj, Rj, mj):
    """Normal and tangential relative speeds of contacts i–j (m/s) and their dashpot η_n
    (N s/m), given the normal n from j to i: v_n = (v_i − v_j)·n and
    v_t = (v_i − v_j)·t − (R_i ω_i + R_j ω_j) with t = (−n_y, n_x) (4.8), η_n from
    m_eff = m_i m_j / (m_i + m_j). Elementwise over any shapes that broadcast: the
    neighbour table's slots, or a list of pairs."""
    dvx, dvy = vx - vxj, vy - vyj
    vn = dvx * nx + dvy * ny
    vt = dvy * nx - dvx * ny - (R * w + Rj * wj)
    m_eff = m * mj / (m + mj)
    return vn, vt, law.eta_n(m_eff)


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
        if params.air is not None:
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
        preconditioned CG (``implicit.pcg``), and ``aux`` with the solve's relative residual."""
        act = self.st.particles.active[:, None]
        b = jnp.where(act, rhs[:, :2], 0.0)
        m = self.mass[:, 0:1]
        A = lambda v: m * v + dt * self._damping_apply(aux, v)  # noqa: E731
        v, res = pcg(A, block_jacobi(*self._block_diag(aux)), b, self.scene.cg_iterations)
        w = rhs[:, 2:3] * self.inv_mass[:, 2:3]
        return jnp.concatenate([v, w], axis=1), aux._replace(cg_residual=res)
