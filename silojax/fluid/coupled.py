"""The ALE air–particle step and its driver (thesis §5.2–5.3, docs/model.md).

One step n → n+1 of length Δt, staggered (particles, mesh, then air):

1. particles: V ← V + δt (F_v + F_q + m g [− ρ_f π R² g]) / m,  X ← X + δt V   (5.9–5.10),
   in ``substeps`` sub-steps δt = Δt/substeps (the repulsion 5.13–5.14 is stiff: it must
   stop a particle falling at metres per second within its range α), with F_v the air's
   force from the last solve (explicit: the air's added mass is ρ_f/ρ_p ≈ 1e-3 of the
   particle's, far below the 1 where a staggered scheme goes unstable);
2. mesh: Ψ from Laplace's equation with Ψ = ΔX_q/Δt on particle q's boundary (so the hole
   moves exactly with the particle) and 0 on the silo's (5.19, 5.22); x ← x + Δt Ψ
   (5.20–5.21);
3. air on the moved mesh, backward Euler with the ALE convection linearised (Oseen):
       ρ_f (v − v_old)/Δt + ρ_f ((v_old − Ψ)·∇) v + ½ρ_f (div v_old) v − η Δv + ∇p = 0,
       div v = 0,
   v = V_q on particle q (5.22), v = v_0 on the inlet, v = 0 on the walls, and the
   do-nothing condition η ∂v/∂n − p n = 0 on the outlet (the natural condition of the
   gradient form (5.24), which the thesis's weak form uses); v_old are the nodal values
   carried with the nodes (the ALE time derivative), Ψ the mesh velocity;
4. F_v = ∮ σ·n ds on each particle, from the reaction at its boundary nodes (5.11).

No volume force acts on the air (thesis §5.4), so p is the dynamic pressure; the particles'
buoyancy is then an explicit option (``buoyancy``; off, as in docs/model.md: it is ρ_f/ρ_p = 0.1 %).

Before the air is solved, the moved mesh's worst element quality is checked: below
``q_remesh`` the step is not taken (``lax.cond``) and the driver ``run`` remeshes from the
last state, so no element is ever inverted; particles leaving through the outlet are
removed at a remesh.

``step`` and ``rollout`` are pure and traced: differentiable in every number of
``AirParams`` (and the initial state) through the sparse solves' adjoints, as long as the
mesh topology is fixed (a remesh is a new problem; gradients are taken within one).
"""
from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from numpy.typing import ArrayLike

from silojax.core.pytree import pytree_dataclass
from silojax.fluid import ale, particles
from silojax.fluid import mesh as fmesh
from silojax.fluid import taylor_hood as th

G = 9.81


@pytree_dataclass
class AirParams:
    """Traced numbers (vmappable, differentiable); SI units, per unit depth."""
    density: float = 1.184            # ρ_f, kg/m³ (thesis §5.4)
    viscosity: float = 1.965e-5       # η, Pa·s
    inflow: float = 0.1092            # mean inlet speed, m/s, into the domain
    particle_density: float = 1033.0  # ρ_p, kg/m³
    stiffness_pp: float = 1e11        # 1/ε_p of 5.13, N/m⁴: stops a 4 m/s impact within α
    stiffness_pw: float = 1e11        # 1/ε_w of 5.14, N/m⁴
    force_range: float = 4e-3         # α of 5.13–5.14, m (twice the element size at the particles)
    gravity: float = G                # m/s², downward (−y)


@pytree_dataclass
class AirState:
    t: jax.Array
    nodes: jax.Array    # [M, 2] m, current node positions
    v: jax.Array        # [M, 2] m/s
    p: jax.Array        # [P] Pa
    X: jax.Array        # [Q, 2] m, particle centres
    V: jax.Array        # [Q, 2] m/s
    F: jax.Array        # [Q, 2] N/m, the air's force on each particle


@dataclass(frozen=True, eq=False)
class Problem:
    """What is fixed while one mesh lives: the domain, the particles' radii, Δt and the roles
    of the boundary parts. ``walls``: no-slip tags; ``inlet``: the tag with v = v_0 (its
    ``profile`` "plug" or "parabolic", the mean being ``AirParams.inflow``, directed into the
    domain); tags in neither (the outlet) are traction-free. ``wall_segments`` (a [W, 2],
    b [W, 2]) are the walls of the repulsion 5.14. ``pin_pressure``: fix p at one vertex
    (needed when no boundary is traction-free)."""
    domain: fmesh.Domain
    radius: np.ndarray
    dt: float
    walls: tuple
    inlet: str | None = "inlet"
    profile: str = "plug"
    wall_segments: tuple = (np.zeros((0, 2)), np.zeros((0, 2)))
    buoyancy: bool = False
    q_remesh: float = 0.25
    pin_pressure: bool = False
    substeps: int = 50
    ids: tuple | None = None          # the particles' original indices (after removals)

    def __post_init__(self):
        if not self.dt > 0:
            raise ValueError(f"air.dt = {self.dt!r} s: allowed (0, inf)")
        if not 0.0 < self.q_remesh < 1.0:
            raise ValueError(f"air.q_remesh = {self.q_remesh!r}: allowed (0, 1)")
        if self.profile not in ("plug", "parabolic"):
            raise ValueError(f"air.profile = {self.profile!r}: allowed 'plug', 'parabolic'")
        if self.substeps < 1:
            raise ValueError(f"air.substeps = {self.substeps!r}: allowed 1, 2, ...")
        if self.ids is None:
            object.__setattr__(self, "ids", tuple(range(len(self.radius))))
        if len(self.radius) != len(self.domain.hole_nodes):
            raise ValueError(f"{len(self.radius)} radii for {len(self.domain.hole_nodes)} holes")
        d = self.domain
        wall = d.nodes_of(*self.walls)
        inlet = np.setdiff1d(d.parts[self.inlet], wall) if self.inlet else np.zeros(0, np.int64)
        holes = list(d.hole_nodes)
        object.__setattr__(self, "_wall", wall)
        object.__setattr__(self, "_inlet", inlet)
        object.__setattr__(self, "_dirichlet", np.concatenate([wall, inlet] + holes).astype(np.int64))
        outer = d.nodes_of(*d.tags)
        object.__setattr__(self, "_mesh_fixed", np.concatenate([outer] + holes).astype(np.int64))
        object.__setattr__(self, "_inlet_shape", self._shape(inlet))
        object.__setattr__(self, "_hole_sizes", np.array([len(h) for h in holes], np.int64))
        # a fresh mesh may hold a few elements below q_remesh (a thin gap between a particle
        # and a wall): it may then lose half its own worst quality before the next remesh
        q0 = float(ale.element_quality(d.mesh).min())
        object.__setattr__(self, "q_stop", min(self.q_remesh, 0.5 * q0))

    def _shape(self, inlet):
        """Inlet velocity per unit mean speed [K, 2]: the inward normal times the profile."""
        if not self.inlet:
            return np.zeros((0, 2))
        d = self.domain
        k = d.tags.index(self.inlet)
        a, b = d.outline[k], d.outline[(k + 1) % len(d.outline)]
        t = (b - a) / np.linalg.norm(b - a)
        inward = np.array([-t[1], t[0]])
        if np.dot(inward, d.outline.mean(0) - a) < 0:
            inward = -inward
        s = (d.mesh.nodes[inlet] - a) @ t / np.linalg.norm(b - a)
        shape = np.ones_like(s) if self.profile == "plug" else 6.0 * s * (1.0 - s)
        return shape[:, None] * inward[None, :]

    @property
    def mesh(self) -> th.Mesh:
        return self.domain.mesh

    def _on_holes(self, V):
        """Particle q's velocity V_q at each of its hole's nodes [Σ hole nodes, 2]."""
        return jnp.repeat(jnp.asarray(V), self._hole_sizes, axis=0, total_repeat_length=int(self._hole_sizes.sum()))

    def dirichlet_values(self, params: AirParams, V: ArrayLike) -> jax.Array:
        """Values [K, 2] at ``_dirichlet``: 0 on walls, v_0 on the inlet, V_q on particle q."""
        return jnp.concatenate([jnp.zeros((len(self._wall), 2)),
                                params.inflow * jnp.asarray(self._inlet_shape), self._on_holes(V)], 0)

    def mesh_values(self, V: ArrayLike) -> jax.Array:
        """Values at ``_mesh_fixed``: 0 on the silo's boundary, V_q on particle q."""
        Vn = self._on_holes(V)
        return jnp.concatenate([jnp.zeros((len(self._mesh_fixed) - len(Vn), 2)), Vn], 0)

    def hole_forces(self, residual: jax.Array) -> jax.Array:
        """The air's force [Q, 2] (N/m) on each particle from a solve's residual."""
        if not len(self.radius):
            return jnp.zeros((0, 2))
        return jnp.stack([th.boundary_force(residual, h) for h in self.domain.hole_nodes])

    def replace(self, **kw: Any) -> Problem:
        return dataclasses.replace(self, **kw)


def particle_forces(prob: Problem, params: AirParams, X: ArrayLike, F_air: jax.Array) -> jax.Array:
    """Total force [Q, 2] (N/m) on the particles: air + repulsion + weight (− buoyancy)."""
    r = jnp.asarray(prob.radius)
    a, b = (jnp.asarray(s) for s in prob.wall_segments)
    F = F_air + particles.repulsion(X, r, a, b, params.stiffness_pp, params.stiffness_pw, params.force_range)
    rho = params.particle_density - (params.density if prob.buoyancy else 0.0)
    return F.at[:, 1].add(-particles.mass(r, rho) * params.gravity)


def fluid_solve(prob: Problem, params: AirParams, nodes: ArrayLike, v_old: jax.Array, psi: jax.Array, V: ArrayLike,
                dt: float) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Step 3–4: (v, p, F_air [Q, 2]) on the mesh at ``nodes``."""
    v, p, R = th.solve_momentum(
        prob.mesh, nodes, mu=params.viscosity, rho=params.density, w=v_old - psi, temam=v_old,
        dt=dt, v_old=v_old, dirichlet_nodes=prob._dirichlet, dirichlet_values=prob.dirichlet_values(params, V),
        p_fix_node=0 if prob.pin_pressure else None)
    return v, p, prob.hole_forces(R)


def step(prob: Problem, params: AirParams, s: AirState) -> tuple[AirState, jax.Array, jax.Array]:
    """One ALE step; returns (new state, taken?, worst quality of the new mesh). A step whose
    moved mesh would fall below ``q_stop`` (``q_remesh``, or half the fresh mesh's worst
    quality if that is lower) is not taken: the state comes back unchanged."""
    dt = prob.dt
    m = particles.mass(prob.radius, params.particle_density)[:, None]
    dts = dt / prob.substeps

    def sub(c, _):
        X, V = c
        V = V + dts * particle_forces(prob, params, X, s.F) / m
        return (X + dts * V, V), None

    (X, V), _ = jax.lax.scan(sub, (s.X, s.V), None, length=prob.substeps)
    psi = ale.mesh_velocity(prob.mesh, prob._mesh_fixed, prob.mesh_values((X - s.X) / dt), nodes=s.nodes)
    nodes = s.nodes + dt * psi
    q = jnp.min(ale.quality(nodes, prob.mesh.tri))
    ok = q > prob.q_stop

    def take(_):
        v, p, F = fluid_solve(prob, params, nodes, s.v, psi, V, dt)
        return AirState(s.t + dt, nodes, v, p, X, V, F)

    return jax.lax.cond(ok, take, lambda _: s, None), ok, q


def initial_state(prob: Problem, params: AirParams, X: ArrayLike | None = None, V: ArrayLike | None = None,
                  steady: str = "stokes") -> AirState:
    """Particles at rest at the holes' centres (5.9–5.10: V_q(0) = 0) and the air in the
    steady Stokes flow of the inflow (``steady="stokes"``), a divergence-free start that
    meets every boundary condition; ``steady="rest"`` starts from v = 0."""
    d = prob.domain
    X = jnp.asarray(d.holes[:, :2] if X is None else X)
    V = jnp.zeros_like(X) if V is None else jnp.asarray(V)
    nodes = jnp.asarray(d.mesh.nodes)
    M, P = len(d.mesh.nodes), d.mesh.n_vertices
    if steady == "stokes":
        v, p, R = th.solve_momentum(d.mesh, nodes, mu=params.viscosity, dirichlet_nodes=prob._dirichlet,
                                    dirichlet_values=prob.dirichlet_values(params, V),
                                    p_fix_node=0 if prob.pin_pressure else None)
        F = prob.hole_forces(R)
    else:
        v, p, F = jnp.zeros((M, 2)), jnp.zeros(P), jnp.zeros_like(X)
    return AirState(jnp.asarray(0.0), nodes, v, p, X, V, F)


def rollout(prob: Problem, params: AirParams, s: AirState, n: int) -> tuple[AirState, dict[str, jax.Array]]:
    """``n`` steps by ``lax.scan``; returns (last state, per-step records: X, V, F, p, ok,
    quality). Steps after one not taken leave the state unchanged (their ``ok`` is False)."""
    def body(s, _):
        s1, ok, q = step(prob, params, s)
        return s1, dict(t=s1.t, X=s1.X, V=s1.V, F=s1.F, p=s1.p, ok=ok, quality=q)
    return jax.lax.scan(body, s, None, length=n)


_ROLLOUTS: dict = {}


def _compiled_rollout(prob: Problem, n: int):
    key = (id(prob), n)
    if key not in _ROLLOUTS:
        if len(_ROLLOUTS) > 8:
            _ROLLOUTS.clear()
        _ROLLOUTS[key] = (prob, jax.jit(lambda params, s: rollout(prob, params, s, n)))
    return _ROLLOUTS[key][1]


# --- sampling -------------------------------------------------------------------------------

def wall_profile(domain: fmesh.Domain, p: ArrayLike, tags: Iterable[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pressure along boundary parts ``tags`` in order: (arc length s [K] m, positions
    [K, 2], p [K] Pa) at the vertices (P1 pressure)."""
    xs, ps, ss, s0 = [], [], [], 0.0
    nodes = np.asarray(domain.mesh.nodes)
    p = np.asarray(p)
    for tag in tags:
        e = domain.edges[tag]
        v = np.concatenate([e[:, 0], e[-1:, 1]])
        seg = np.linalg.norm(np.diff(nodes[v], axis=0), axis=1)
        ss.append(s0 + np.concatenate([[0.0], np.cumsum(seg)]))
        s0 = ss[-1][-1]
        xs.append(nodes[v])
        ps.append(p[v])
    return np.concatenate(ss), np.concatenate(xs), np.concatenate(ps)


def mean_wall_pressure(domain: fmesh.Domain, nodes: jax.Array, p: jax.Array,
                       tags: Iterable[str] = ("left hopper", "right hopper")) -> jax.Array:
    """∫ p ds / ∫ ds over the boundary parts ``tags`` (Pa), P1 pressure along the edges, at
    node positions ``nodes``: jnp, differentiable (the hopper-wall output of the gradients)."""
    e = np.concatenate([domain.edges[t] for t in tags])
    L = jnp.linalg.norm(nodes[e[:, 1]] - nodes[e[:, 0]], axis=1)
    return jnp.sum(L * 0.5 * (p[e[:, 0]] + p[e[:, 1]])) / jnp.sum(L)


def crossing_time(t: jax.Array, y: jax.Array, level: float | jax.Array) -> jax.Array:
    """The first time the series y(t) [S] falls below ``level``, interpolated linearly
    between samples (jnp, differentiable in y; y[0] must be above the level)."""
    k = jnp.argmax(y < level)
    return t[k - 1] + (y[k - 1] - level) / (y[k - 1] - y[k]) * (t[k] - t[k - 1])


def sample(domain: fmesh.Domain, field: ArrayLike, points: ArrayLike, nodes: ArrayLike | None = None) -> np.ndarray:
    """A P2 field [M, k] (or the P1 pressure [P]) at points [N, 2] (NumPy)."""
    mesh = domain.mesh if nodes is None else th.Mesh(np.asarray(nodes), domain.mesh.tri, domain.mesh.n_vertices)
    f = np.asarray(field)
    if f.ndim == 1:
        f = np.asarray(ale.midpoints_from_vertices(mesh, jnp.asarray(f)[:, None]))[:, 0] \
            if len(f) == mesh.n_vertices else f
    return ale.transfer(mesh, f, points)


# --- driver with remeshing ------------------------------------------------------------------

@dataclass
class RunLog:
    """What ``run`` did: remeshes (time, why, triangles), particles removed at the outlet
    (time, original index, position), Δt changes (time, new Δt), the particles' trace
    (per chunk: original ids and t, X, V, F at every step),
    the worst quality met, (t, ∫div v, ‖div v‖/‖∇v‖) at each save, wall time."""
    remeshes: list = dataclasses.field(default_factory=list)
    removed: list = dataclasses.field(default_factory=list)
    min_quality: float = 1.0
    divergence: list = dataclasses.field(default_factory=list)
    dt_changes: list = dataclasses.field(default_factory=list)
    trace: list = dataclasses.field(default_factory=list)
    steps: int = 0
    wall_s: float = 0.0


def particle_trace(log: RunLog, n_particles: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The trace as arrays over all steps: t [S], X, V, F [S, n_particles, 2] (NaN once a
    particle has left)."""
    t = np.concatenate([c["t"] for c in log.trace]) if log.trace else np.zeros(0)
    out = {k: np.full((len(t), n_particles, 2), np.nan) for k in ("X", "V", "F")}
    i = 0
    for c in log.trace:
        n = len(c["t"])
        for k in out:
            out[k][i:i + n, list(c["ids"])] = c[k]
        i += n
    return t, out["X"], out["V"], out["F"]


def remesh(prob: Problem, s: AirState, mesher: Callable, keep: ArrayLike | None = None) -> tuple[Problem, AirState]:
    """A new problem meshed around the particles' current positions (``keep``: indices of the
    particles that stay) and the state carried over: velocity interpolated (``ale.transfer``)
    onto the new nodes, then the boundary values set; the pressure is recomputed at the next
    step (it has no time derivative)."""
    X, V, F = (np.asarray(a) for a in (s.X, s.V, s.F))
    keep = np.arange(len(X)) if keep is None else np.asarray(keep, int)
    r = np.asarray(prob.radius)[keep]
    dom = mesher(np.concatenate([X[keep], r[:, None]], 1))
    new = prob.replace(domain=dom, radius=r, ids=tuple(np.asarray(prob.ids)[keep].tolist()))
    old_mesh = th.Mesh(np.asarray(s.nodes), prob.mesh.tri, prob.mesh.n_vertices)
    v = ale.transfer(old_mesh, s.v, dom.mesh.nodes)
    return new, AirState(s.t, jnp.asarray(dom.mesh.nodes), jnp.asarray(v),
                         jnp.zeros(dom.mesh.n_vertices), jnp.asarray(X[keep]), jnp.asarray(V[keep]),
                         jnp.asarray(F[keep]))


def run(prob: Problem, params: AirParams, s: AirState, t_end: float, mesher: Callable, *, chunk: int = 20,
        save_every: float | None = None, on_save: Callable | None = None, exit_gap: float | None = None,
        outlet_tag: str = "outlet", progress: bool = False,
        min_dt_fraction: float = 1 / 64) -> tuple[Problem, AirState, RunLog]:
    """Advance to ``t_end`` in compiled chunks of ``chunk`` steps.

    - A step whose moved mesh falls below ``q_remesh`` is refused and the domain remeshed
      (``mesher(holes)`` → Domain) at the last good state.
    - If even a fresh mesh refuses the first step (a particle closing on a wall faster than
      the elements between can shrink), Δt is halved, down to ``min_dt_fraction`` of the
      given Δt, and doubled back after two clean chunks.
    - A particle whose gap to the outlet is below ``exit_gap`` (default the force range α)
      leaves the domain: it is removed at a remesh.
    - ``on_save(prob, state)`` runs at t = 0 and every ``save_every`` seconds.

    Returns (problem, state, RunLog). A run that cannot go on raises with ``.log``,
    ``.problem`` and ``.state`` attached (the last good state and what was done)."""
    log = RunLog()
    t0 = time.perf_counter()
    exit_gap = float(params.force_range) if exit_gap is None else exit_gap
    dt0 = prob.dt
    next_save = 0.0
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=round(t_end - float(s.t), 6), unit="s", desc="air",
                   bar_format="{l_bar}{bar}| {n:.4f}/{total} s [{elapsed}<{remaining}]")

    def maybe_save(prob, s):
        nonlocal next_save
        if save_every is not None and float(s.t) >= next_save - 1e-9 * save_every:
            log.divergence.append((float(s.t), float(th.divergence_integral(prob.mesh, s.v, s.nodes)),
                                   float(th.divergence_l2(prob.mesh, s.v, s.nodes)
                                         / th.gradient_l2(prob.mesh, s.v, s.nodes))))
            if on_save is not None:
                on_save(prob, s)
            while next_save <= float(s.t) + 1e-9 * save_every:
                next_save += save_every

    maybe_save(prob, s)
    try:
        prob, s = _advance(prob, params, s, t_end, mesher, chunk, save_every, exit_gap, outlet_tag, log, bar,
                           dt0, min_dt_fraction, maybe_save, lambda: next_save)
    except (RuntimeError, FloatingPointError) as e:
        e.log = log                                # what was done, for the caller to keep
        raise
    finally:
        if bar is not None:
            bar.close()
        log.wall_s = time.perf_counter() - t0
    return prob, s, log


def _advance(prob, params, s, t_end, mesher, chunk, save_every, exit_gap, outlet_tag, log, bar, dt0,
             min_dt_fraction, maybe_save, next_save_of):
    state = [prob, s]
    try:
        return _loop(state, params, t_end, mesher, chunk, save_every, exit_gap, outlet_tag, log, bar, dt0,
                     min_dt_fraction, maybe_save, next_save_of)
    except (RuntimeError, FloatingPointError) as e:
        e.problem, e.state = state                 # the last good state
        raise


def _loop(state, params, t_end, mesher, chunk, save_every, exit_gap, outlet_tag, log, bar, dt0,
          min_dt_fraction, maybe_save, next_save_of):
    prob, s = state
    fresh, clean = False, 0
    while float(s.t) < t_end - 0.5 * prob.dt:
        state[:] = prob, s
        prob, s, removed = _remove_exited(prob, s, mesher, exit_gap, outlet_tag, log)
        fresh = fresh or removed
        n = max(1, min(chunk, int(round((t_end - float(s.t)) / prob.dt))))
        if save_every is not None:
            n = max(1, min(n, int(round((next_save_of() - float(s.t)) / prob.dt))))
        t_before = float(s.t)
        s1, rec = _compiled_rollout(prob, n)(params, s)
        if not np.isfinite(np.asarray(s1.v)).all():
            raise FloatingPointError(f"air: between t = {t_before:.6g} s and {float(s1.t):.6g} s: the air "
                                     "velocity became non-finite; the state before that is kept")
        s = s1
        state[:] = prob, s
        ok = np.asarray(rec["ok"])
        taken = n if ok.all() else int(np.argmin(ok))
        if taken:
            log.min_quality = min(log.min_quality, float(np.asarray(rec["quality"])[:taken].min()))
        log.steps += taken
        if taken:
            log.trace.append({"ids": prob.ids, **{k: np.asarray(rec[k])[:taken] for k in ("t", "X", "V", "F")}})
        if bar is not None:
            bar.update(round(float(s.t) - t_before, 9))
        if ok.all():
            fresh, clean = False, clean + 1
            if prob.dt < dt0 and clean >= 2:
                prob, clean = prob.replace(dt=min(2 * prob.dt, dt0)), 0
                log.dt_changes.append((float(s.t), prob.dt))
        elif taken == 0 and fresh:
            if prob.dt / 2 < min_dt_fraction * dt0:
                raise RuntimeError(f"air: t = {float(s.t):.6g} s: a fresh mesh cannot take one step of "
                                   f"Δt = {prob.dt:g} s without an element falling below quality "
                                   f"{prob.q_stop:.3g}; lower air.dt or stiffen the repulsion")
            prob, clean = prob.replace(dt=prob.dt / 2), 0
            log.dt_changes.append((float(s.t), prob.dt))
        else:
            prob, s = remesh(prob, s, mesher)
            state[:] = prob, s
            fresh, clean = True, 0
            log.remeshes.append((float(s.t), "quality", prob.domain.n_triangles))
        maybe_save(prob, s)
    return prob, s


def _remove_exited(prob, s, mesher, exit_gap, outlet_tag, log):
    if len(prob.radius) == 0 or outlet_tag not in prob.domain.tags:
        return prob, s, False
    d = prob.domain
    k = d.tags.index(outlet_tag)
    a, b = d.outline[k], d.outline[(k + 1) % len(d.outline)]
    X = np.asarray(s.X)
    from silojax.core.geometry import wall_distance
    gap = wall_distance(X, a, b) - np.asarray(prob.radius)
    out = gap < exit_gap
    if not out.any():
        return prob, s, False
    for q in np.flatnonzero(out):
        log.removed.append((float(s.t), int(prob.ids[q]), X[q].tolist()))
    prob, s = remesh(prob, s, mesher, keep=np.flatnonzero(~out))
    log.remeshes.append((float(s.t), "particle left", prob.domain.n_triangles))
    return prob, s, True
