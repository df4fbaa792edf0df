"""The inlet: particles enter through a band at the top at Q ml/s (docs/model.md filling).

Q is *solid* volume per second, each disc counting π r² t (t the out-of-plane thickness),
so a particle of radius r is owed after its volume has accrued:

    owed(t + Δt_b) = owed(t) + Q Δt_b        while t_start ≤ t < t_stop,
    insert slot k when owed ≥ π r_k² t, then owed −= π r_k² t.

Under jit the particle capacity is fixed: the inlet's queue is the slots after the last
initially active one, whose radii (the size mix) are drawn before the run. Every
``scene.inlet_blocks.every`` steps the inlet makes up to ``scene.inlet_blocks.tries``
attempts, each at a uniform random centre in the band (a disc lies wholly inside it); an
attempt succeeds only if the disc touches no active particle and no wall, so the inlet
never creates an overlap. When the band is too crowded to keep up, the volume it is behind
by more than two particles is *refused* (counted in ``refused_volume``) instead of being
inserted later in a burst: the inlet throttles, and the runner says so or stops
(``scene.inlet_blocks.blocked``).

Random numbers come from a key in the state, split once per attempt block, so a run is a
pure function of (params, state) and a vmapped batch equals its members run one by one.
"""
from __future__ import annotations

import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np
from numpy.typing import ArrayLike, DTypeLike

from silojax.core import geometry
from silojax.core.pytree import pytree_dataclass, to_device

BLOCKED_MODES = ("throttle", "stop")
# Random sequential addition of equal discs jams at an area fraction of 0.547; well
# before that almost every attempt fails. The pre-run check refuses a band whose
# steady-state fill would pass this (an estimate: discs falling freely through the band).
MAX_BAND_FRACTION = 0.3


class InletError(ValueError):
    """An inlet that cannot work as asked (band too small or too crowded for Q)."""


class InletBlocked(RuntimeError):
    """The inlet could not keep up and the scene says stop; ``state`` is where it stopped."""

    def __init__(self, message, *, state):
        super().__init__(message)
        self.state = state


@pytree_dataclass
class InletParams:
    """Traced inlet numbers, so a batch may sweep them. Q only sets *when* discs appear (a
    discrete schedule), so gradients with respect to it are zero almost everywhere; the
    gradients of a fill are those through the contacts (stiffness, friction, geometry)."""

    rate: jnp.ndarray  # Q, m³/s of solid (1 ml/s = 1e-6 m³/s)
    lower: jnp.ndarray  # [2] m, lower-left corner of the band
    upper: jnp.ndarray  # [2] m, upper-right corner
    velocity: jnp.ndarray  # [2] m/s given to every inserted particle
    t_start: jnp.ndarray  # s
    t_stop: jnp.ndarray  # s


@pytree_dataclass
class InletState:
    next: jnp.ndarray  # int32, the slot the inlet inserts next (== end when the queue is empty)
    owed: jnp.ndarray  # m³ accrued and not yet inserted
    key: jnp.ndarray  # uint32[2] random key
    inserted: jnp.ndarray  # int32 count
    inserted_volume: jnp.ndarray  # m³
    refused_volume: jnp.ndarray  # m³ the inlet could not place (band crowded)
    failed_attempts: jnp.ndarray  # int32 attempts that hit a particle or a wall
    end: jnp.ndarray  # int32, the slot after the last queued one (N, unless a sweep padded the table)


ML = 1e-6  # m³ in one ml: inlet rates are given in ml/s of solid (the thesis's unit)


def from_ml_s(q_ml_s: ArrayLike) -> ArrayLike:
    """An inlet rate in ml/s of solid as m³/s (1 ml/s = 1e-6 m³/s); arrays pass through."""
    return q_ml_s * ML


def make_params(rate_ml_s: float, lower: ArrayLike, upper: ArrayLike, velocity: ArrayLike = (0.0, 0.0),
                t_start: float = 0.0, t_stop: float = math.inf, dtype: DTypeLike = jnp.float64) -> InletParams:
    """Inlet parameters from Q in ml/s and the band corners (m)."""
    lo, hi = np.asarray(lower, float), np.asarray(upper, float)
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and lo[0] < hi[0] and lo[1] < hi[1]):
        raise InletError(f"inlet.lower = {lo.tolist()}, inlet.upper = {hi.tolist()}: lower must be "
                         "below and left of upper (a band of positive width and height, m)")
    if not (np.isfinite(rate_ml_s) and rate_ml_s >= 0):
        raise InletError(f"inlet.rate = {rate_ml_s!r} ml/s: allowed [0, inf)")
    if not t_stop > t_start:
        raise InletError(f"inlet.t_stop = {t_stop!r} s must be after inlet.t_start = {t_start!r} s")
    a = lambda v: jnp.asarray(v, dtype)  # noqa: E731
    return InletParams(a(from_ml_s(rate_ml_s)), a(lo), a(hi), a(velocity), a(t_start),
                       a(min(t_stop, 1e30)))


def init_state(active: ArrayLike, seed: int = 0, dtype: DTypeLike = jnp.float64) -> InletState:
    """Inlet state for a particle table whose first slots are active and the rest queued."""
    act = np.asarray(active, bool)
    nxt = int(np.argmin(act)) if not act.all() else len(act)
    if act[nxt:].any():
        raise InletError("the inlet queue must be the slots after the last active particle: "
                         f"slot {nxt} is inactive but slot {nxt + int(np.argmax(act[nxt:]))} is active")
    z, i0 = to_device(0.0, dtype), to_device(0, np.int32)  # transfers, no compile (engine.init_state)
    return InletState(to_device(nxt, np.int32), z, jax.random.PRNGKey(seed), i0, z, z, i0,
                      to_device(len(act), np.int32))


def due(scene: object, st: object) -> jax.Array:
    """Whether this step is an attempt block: every ``scene.inlet_blocks.every`` steps (the
    same step for every member of a batch) while the queue has discs left. Once it is empty
    a block would change only the inlet's random key (nothing is owed, tried, refused or
    inserted), so a fill that has inserted its queue takes no more blocks (at 7,500 slots
    and one block every 8 steps they cost about 0.2 ms per step: 3.29 against 3.09 ms,
    docs/performance.md)."""
    return ((st.step % scene.inlet_blocks.every) == 0) & (st.inlet.next < st.inlet.end)


def particle_volume(scene: object, radius: ArrayLike) -> ArrayLike:
    """π r² t, m³ (docs/model.md)."""
    return geometry.disc_volume(radius, scene.thickness)


def target_volume(params: InletParams, t: ArrayLike) -> jax.Array:
    """Q × (time the inlet has been open by t), m³: what an unthrottled inlet would insert."""
    return params.rate * jnp.clip(t - params.t_start, 0.0, params.t_stop - params.t_start)


def band_point(lower: jax.Array, upper: jax.Array, r: ArrayLike, u01: jax.Array) -> jax.Array:
    """A centre in the band [lower, upper] for a disc of radius r lying wholly inside it,
    from two uniform numbers ``u01``."""
    lo, hi = lower + r, upper - r
    return lo + u01 * jnp.maximum(hi - lo, 0.0)


def is_free(params: object, pos: jax.Array, active: jax.Array, radius: jax.Array, cand: jax.Array,
            r: ArrayLike) -> jax.Array:
    """Whether a disc of radius r at ``cand`` touches no active particle and no wall (an
    insertion there creates no overlap)."""
    d2 = jnp.sum((pos - cand) ** 2, -1)
    free = jnp.all(~active | (d2 > (r + radius) ** 2))
    a, b = params.wall_a, params.wall_b
    if a.shape[0]:
        px, py, _ = geometry.closest_point_xy(cand[0], cand[1], a[:, 0], a[:, 1], b[:, 0], b[:, 1])
        clear = (cand[0] - px) ** 2 + (cand[1] - py) ** 2 > r**2
        if params.wall_on is not None:
            clear = clear | ~params.wall_on
        free = free & jnp.all(clear)
    return free


def place(scene: object, mass: jax.Array, gravity: jax.Array, integ: object, k: jax.Array, cand: jax.Array,
          velocity: jax.Array, ok: jax.Array) -> object:
    """Integrator state with slot k put at ``cand`` moving at ``velocity`` where ``ok``; its
    force is its weight alone (it touches nothing) and its previous levels are consistent."""
    z = jnp.zeros((1,), cand.dtype)
    q_new = jnp.concatenate([cand, z])
    u_new = jnp.concatenate([velocity, z])
    f_new = jnp.concatenate([mass[k] * gravity, z])

    def put(x: jax.Array, v: jax.Array) -> jax.Array:
        return x.at[k].set(jnp.where(ok, v, x[k]))

    return integ.replace(q=put(integ.q, q_new), u=put(integ.u, u_new), f=put(integ.f, f_new),
                         q_prev=put(integ.q_prev, q_new - scene.dt * u_new),
                         u_prev=put(integ.u_prev, u_new - scene.dt * f_new / mass[k]))


def insert(scene: object, params: object, st: object) -> object:
    """One attempt block: accrue Q Δt_b, then up to ``scene.inlet_blocks.tries`` insertions."""
    ip, ins = params.inlet, st.inlet
    n = scene.n
    dtb = scene.inlet_blocks.every * scene.dt
    t = st.time
    open_ = (t >= ip.t_start) & (t < ip.t_stop) & (ins.next < ins.end)
    owed = ins.owed + jnp.where(open_, ip.rate * dtb, 0.0)
    key, sub = jax.random.split(ins.key)
    draws = jax.random.uniform(sub, (scene.inlet_blocks.tries, 2), dtype=st.particles.radius.dtype)
    R = st.particles.radius
    vol_all = particle_volume(scene, R)
    g = params.gravity

    def attempt(j: jax.Array, c: tuple) -> tuple:
        integ, active, owed, nxt, count, vol_in, failed = c
        k = jnp.minimum(nxt, n - 1)
        r = R[k]
        want = (nxt < ins.end) & (owed >= vol_all[k])
        cand = band_point(ip.lower, ip.upper, r, draws[j])
        ok = want & is_free(params, integ.q[:, :2], active, R, cand, r)
        integ = place(scene, st.particles.mass, g, integ, k, cand, ip.velocity, ok)
        active = active.at[k].set(active[k] | ok)
        v = jnp.where(ok, vol_all[k], 0.0)
        return (integ, active, owed - v, nxt + ok, count + ok, vol_in + v, failed + (want & ~ok))

    c0 = (st.particles.integ, st.particles.active, owed, ins.next, ins.inserted, ins.inserted_volume, ins.failed_attempts)
    integ, active, owed, nxt, count, vol_in, failed = jax.lax.fori_loop(0, scene.inlet_blocks.tries, attempt, c0)
    # Throttle: never more than two particles behind (no catch-up bursts).
    cap = 2.0 * jnp.max(vol_all)
    refused = jnp.maximum(owed - cap, 0.0)
    owed = jnp.minimum(owed, cap)
    ins = InletState(nxt.astype(jnp.int32), owed, key, count.astype(jnp.int32), vol_in,
                     ins.refused_volume + refused, failed.astype(jnp.int32), ins.end)
    return st.replace(particles=st.particles.replace(integ=integ, active=active), inlet=ins)


def fall_time(height: float, v_down: float, g: float) -> float:
    """Time to fall ``height`` from a downward speed ``v_down`` under g, s."""
    if g <= 0:
        return height / max(v_down, 1e-12)
    return (-v_down + math.sqrt(v_down**2 + 2 * g * height)) / g


def check_band(rate_ml_s: float, lower: ArrayLike, upper: ArrayLike, velocity: ArrayLike, gravity: ArrayLike,
               radii: ArrayLike, thickness: float,
               mode: str = "throttle", interval: float | None = None, tries: int | None = None) -> dict:
    """Before a run: can the band take Q without overlaps? Returns the estimate; raises
    ``InletError`` (mode "stop") or warns (mode "throttle") when it cannot.

    Estimate: discs fall freely through the band (height h) from the inlet velocity under
    the downward component of gravity (an error when both are zero: nothing leaves), so at
    steady state the band holds Q/t × t_fall of disc area over its w × h: the fill fraction
    φ = Q t_fall / (t w h). Random insertion stalls well before RSA jamming (0.547).
    """
    if mode not in BLOCKED_MODES:
        raise InletError(f"inlet.blocked = {mode!r}: allowed {list(BLOCKED_MODES)}")
    lo, hi = np.asarray(lower, float), np.asarray(upper, float)
    w, h = hi - lo
    rmax = float(np.max(radii))
    if w < 2 * rmax or h < 2 * rmax:
        raise InletError(f"inlet band {w:.4g} m × {h:.4g} m is smaller than the largest particle "
                         f"(diameter {2 * rmax:.4g} m); allowed: width and height ≥ {2 * rmax:.4g} m")
    # what carries a disc down out of the band: gravity's downward component, or its speed
    g = max(0.0, -float(np.asarray(gravity, float)[1]))
    v_down = max(0.0, -float(np.asarray(velocity, float)[1]))
    if g == 0.0 and v_down == 0.0:
        raise InletError(
            f"inlet: gravity = {np.asarray(gravity, float).tolist()} m/s² does not pull down and inlet.velocity = "
            f"{np.asarray(velocity, float).tolist()} m/s does not point down, so inserted particles never "
            f"leave the band ({w:.4g} m × {h:.4g} m): it takes one band-full and refuses the rest; "
            "give inlet.velocity a downward component (e.g. [0, -0.5]) or gravity = [0, -9.81]")
    tf = fall_time(h, v_down, g)
    phi = from_ml_s(rate_ml_s) * tf / (thickness * w * h)
    per_particle = float(np.mean(geometry.disc_volume(np.asarray(radii, float), thickness)))
    rep = {"fill_fraction": phi, "fall_time": tf, "particles_per_second": from_ml_s(rate_ml_s) / per_particle}
    if interval is not None and tries is not None:
        need = rep["particles_per_second"] * interval
        rep["insertions_per_block"] = need
        if need > tries:
            msg = (f"inlet.rate = {rate_ml_s} ml/s needs {need:.3g} insertions per attempt block of "
                   f"{interval:.3g} s but makes at most {tries} attempts; raise the attempts or shorten "
                   "the interval")
            raise InletError(msg)
    if phi > MAX_BAND_FRACTION:
        msg = (f"inlet.rate = {rate_ml_s} ml/s: the band ({w:.4g} m × {h:.4g} m) would hold an area "
               f"fraction of about {phi:.2f} of falling particles (fall time {tf:.3g} s), beyond the "
               f"{MAX_BAND_FRACTION} at which random insertion without overlap stalls; make the band "
               "wider or taller, give the particles a downward velocity, or lower the rate")
        if mode == "stop":
            raise InletError(msg)
        warnings.warn(msg + "; the inlet will throttle", stacklevel=2)
    return rep


def size_mix(count: int, radii: ArrayLike, fractions: ArrayLike, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Radii and species of ``count`` queued particles: exact counts per size (rounded)
    in random order, e.g. Table 4.1's 3,500 of 3 mm and 4,000 of 3.75 mm."""
    f = np.asarray(fractions, float) / np.sum(fractions)
    counts = np.floor(f * count).astype(int)
    counts[np.argsort(-(f * count - counts))[: count - counts.sum()]] += 1
    species = np.repeat(np.arange(len(radii)), counts)
    np.random.default_rng(seed).shuffle(species)
    return np.asarray(radii, float)[species], species
