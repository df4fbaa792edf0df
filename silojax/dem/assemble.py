"""How a DEM run is built (docs/architecture.md, "How a run is built").

``make_run(discs, laws, dt, walls=...)`` -> (scene, params, state) composes ``make_scene``
(the static ``Scene`` and the parking spots of inactive particles), ``make_params`` (the
traced ``Params``, cast to the scene's float type) and ``init_state`` (the state at t = 0:
masses m = ρ π R² t (kg) and inertias I = ½ m R² (kg m²), the neighbour table, the walls'
list, the first force). ``init_state`` alone makes a new state on a scene that exists.

Active particles may not start overlapping by more than ``MAX_INITIAL_OVERLAP`` of the
smaller radius (``initial_overlaps``, ``InitialOverlapError``): released at the first step,
the spring energy ½ k_n δ² (J) throws them apart at up to v = δ √(k_n/m_eff) (m/s).
"""
from __future__ import annotations

import functools
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from numpy.typing import ArrayLike

from silojax.core import geometry
from silojax.core.drag import AirField
from silojax.core.pytree import to_device
from silojax.dem import discharge, inlet, integrate, neighbors
from silojax.dem.discharge import OutletParams
from silojax.dem.forces import _FAR, DEMDynamics, wall_joints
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
        u_air = float(np.max(np.abs(np.asarray(params.air.u))) * abs(float(params.air.scale))) if params.air is not None else 0.0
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
        inlet=inlet.init_state(act, inlet_seed, dt_) if scene.inlet_blocks is not None else None,
        outlet=discharge.init_state(n, inlet_seed, dt_) if scene.outlet_blocks is not None else None,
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
    ``air_field`` (``silojax.core.drag.AirField``, built by ``silojax.fluid.background``) when the scene has air drag."""
    dt_ = real_dtype(scene)
    if (scene.inlet_blocks is None) != (inlet_params is None):
        raise ValueError("inlet parameters are needed exactly when the scene has an inlet "
                         f"(scene.inlet_blocks = {scene.inlet_blocks})")
    wa = jnp.zeros((0, 2), dt_) if wall_a is None else jnp.asarray(wall_a, dt_).reshape(-1, 2)
    wb = jnp.zeros((0, 2), dt_) if wall_b is None else jnp.asarray(wall_b, dt_).reshape(-1, 2)
    cast = lambda law: jax.tree.map(lambda a: jnp.asarray(a, dt_), law)  # noqa: E731
    if (scene.outlet_blocks is None) != (outlet_params is None):
        raise ValueError("outlet parameters are needed exactly when the scene has an open outlet "
                         f"(scene.outlet_blocks = {scene.outlet_blocks})")
    ip = None if inlet_params is None else jax.tree.map(lambda a: jnp.asarray(a, dt_), inlet_params)
    op = None if outlet_params is None else outlet_params.replace(
        y_cut=jnp.asarray(outlet_params.y_cut, dt_), lower=jnp.asarray(outlet_params.lower, dt_),
        upper=jnp.asarray(outlet_params.upper, dt_), velocity=jnp.asarray(outlet_params.velocity, dt_))
    on = None
    if wall_on is not None:
        on = jnp.asarray(wall_on, bool).reshape(-1)
        if on.shape[0] != wa.shape[0]:
            raise ValueError(f"wall_on has {on.shape[0]} entries for {wa.shape[0]} walls")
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
    they are cast to the scene's. The scene compiles air drag exactly when ``air`` is given;
    the inlet's and the outlet's schedules are its keywords ``inlet_blocks`` and
    ``outlet_blocks`` (``model.InletBlocks``, ``model.OutletBlocks``), given with ``inlet`` /
    ``outlet``. ``seed`` seeds the inlet's and the outlet's random draws; ``neighbor_slots``,
    ``allow_overlap`` and ``ke_limit`` are ``init_state``'s. Every other keyword is the
    scene's (``make_scene``: ``neighbor``, ``skin``, ``domain``, and the ``Scene`` fields such
    as ``integrator``, ``dtype``, ``thickness``, ``inlet_blocks``).
    """
    d, w = discs, walls if walls is not None else Walls(None, None)
    pp, pw = laws
    scene, park = make_scene(d.n, dt, radius=d.radius, positions=d.position, wall_a=w.a, wall_b=w.b,
                             wall_bins=w.bins, **scene_options)
    params = make_params(scene, pp, pw, gravity, w.a, w.b, inlet, outlet, wall_on=w.on, air_field=air)
    state = init_state(scene, params, d.position, d.velocity, d.omega, d.radius, d.density, active=d.active,
                       species=d.species, layer=d.layer, angle=d.angle, park=park, ke_limit=ke_limit,
                       inlet_seed=seed, neighbor_slots=neighbor_slots, allow_overlap=allow_overlap)
    return scene, params, state
