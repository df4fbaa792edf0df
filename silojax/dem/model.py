"""Scene (static), Params (traced) and State (changing) — docs/model.md.

- ``Scene`` is a frozen, hashable description of what exists and how it is stepped:
  particle capacity, number of walls and their sensor bins, integrator, Δt, neighbour
  strategy. Changing it recompiles; it selects code at trace time.
- ``Params`` holds every number one may vmap over or differentiate: contact laws,
  gravity, wall end points.
- An optional feature is a sub-record, None where the scene lacks it: the inlet is
  ``Scene.inlet_blocks`` (its schedule), ``Params.inlet`` and ``State.inlet``; the open outlet
  likewise; air drag is ``Params.air`` alone.
- ``State`` holds sub-records: ``particles`` (``Particles``: the integrator levels and each
  disc's own arrays, fixed capacity with an ``active`` mask), ``contacts`` (neighbour table
  and per-slot tangential springs), ``sensors`` (wall sensor accumulators), ``checks`` (the
  first failure seen by the in-run checks), the inlet's and outlet's states, and the clock.

Inactive particles sit at fixed parking spots outside the domain with zero inverse mass, so
insertion and removal under jit are a change of mask and position (``Particles``).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import jax.numpy as jnp
import numpy as np
from numpy.typing import ArrayLike

from silojax.core.drag import AirField
from silojax.core.pytree import pytree_dataclass
from silojax.dem import integrate
from silojax.dem.materials import ContactLaw

if TYPE_CHECKING:  # annotations only: these modules sit beside this one, not below it
    from silojax.dem.discharge import OutletParams
    from silojax.dem.inlet import InletParams

THICKNESS = 7.5e-3  # m: the thesis's disc (and silo) thickness out of the plane, every scene's default
# the implicit dashpot's CG iterations per step (``implicit-dashpot`` only): the default, and
# the range a scene file or a preset accepts; the residual each run reached is in its checks
CG_ITERATIONS = 12
CG_ITERATIONS_RANGE = (1, 200)

# in-run check codes (State.checks.fail_code)
FAIL_CODES = {
    0: "ok",
    1: "non-finite position or velocity (NaN/inf)",
    2: "overlap beyond the allowed fraction of the radius",
    3: "kinetic energy blow-up",
    4: "particle left the domain (neighbour-list box or towards the parking area)",
}


def _check_blocks(name: str, every: Any, tries: Any) -> None:
    for field, v in (("every", every), ("tries", tries)):
        if not (isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= 1):
            raise ValueError(f"scene.{name}.{field} = {v!r}: allowed integers >= 1")


@dataclass(frozen=True)
class InletBlocks:
    """The inlet's static schedule (``silojax.dem.inlet``): an attempt block every ``every``
    steps, at most ``tries`` insertions in a block, and what a band too crowded to take the
    owed volume does: ``"throttle"`` (insert what fits, carry the rest, say so) or
    ``"stop"`` (stop the run)."""

    every: int
    tries: int
    blocked: str

    def __post_init__(self):
        _check_blocks("inlet_blocks", self.every, self.tries)
        from silojax.dem.inlet import BLOCKED_MODES

        if self.blocked not in BLOCKED_MODES:
            raise ValueError(f"scene.inlet_blocks.blocked = {self.blocked!r}: allowed {list(BLOCKED_MODES)}")


@dataclass(frozen=True)
class OutletBlocks:
    """The open outlet's static schedule (``silojax.dem.discharge``): a removal and re-entry
    block every ``every`` steps, at most ``tries`` re-entries in a block."""

    every: int
    tries: int

    def __post_init__(self):
        _check_blocks("outlet_blocks", self.every, self.tries)


@dataclass(frozen=True)
class Scene:
    """Static description. ``box``/``origin`` bound the cell list (incl. parking area)."""

    n: int
    dt: float
    integrator: str = "velocity-verlet"
    wall_bins: tuple = ()
    # (w, end_w, v, end_v) where wall w's end meets wall v's (engine.wall_joints): the contact
    # compiles a disc-at-a-joint rule for each, and nothing for a scene whose walls do not meet
    wall_joints: tuple = ()
    neighbor: str = "all-pairs"
    skin: float = 1e-3
    cutoff: float = 0.0
    capacity_multiplier: float = 1.5
    origin: tuple = (0.0, 0.0)
    box: tuple = (1.0, 1.0)
    limit_damping: bool = False
    cg_iterations: int = CG_ITERATIONS
    max_overlap: float = 0.5
    thickness: float = THICKNESS
    dtype: str = "float64"
    # the inlet's and the open outlet's block schedules; None compiles no inlet / outlet. Their
    # numbers are ``Params.inlet`` / ``Params.outlet`` and their counters ``State.inlet`` /
    # ``State.outlet``, None with them. (Air drag has no static part: ``Params.air``.)
    inlet_blocks: InletBlocks | None = None
    outlet_blocks: OutletBlocks | None = None

    @property
    def n_walls(self) -> int:
        return len(self.wall_bins)

    @property
    def n_bins(self) -> int:
        return int(sum(self.wall_bins))

    def __post_init__(self):
        lo, hi = CG_ITERATIONS_RANGE
        if not (isinstance(self.cg_iterations, int) and lo <= self.cg_iterations <= hi):
            raise ValueError(f"scene.cg_iterations = {self.cg_iterations!r}: allowed integers in [{lo}, {hi}]")
        if self.limit_damping and self.integrator == "implicit-dashpot":
            raise ValueError("scene.limit_damping = true is not available with integrator = "
                             "'implicit-dashpot' (the implicit dashpot may pull); use one or the other")

    def replace(self, **kw: Any) -> Scene:
        return dataclasses.replace(self, **kw)


@pytree_dataclass
class Params:
    pp: ContactLaw
    pw: ContactLaw
    gravity: jnp.ndarray  # [2] m/s²
    wall_a: jnp.ndarray  # [W, 2] m
    wall_b: jnp.ndarray  # [W, 2] m
    inlet: InletParams | None = None  # exactly when scene.inlet_blocks is set
    outlet: OutletParams | None = None  # exactly when scene.outlet_blocks is set
    wall_on: jnp.ndarray | None = None  # [W] bool: walls that take part (an open gate is off); None: all
    air: AirField | None = None  # air drag: its presence (the tree's structure, static) compiles the drag


# The inputs ``engine.make_run`` builds a run from. Plain records of arrays as given (NumPy,
# lists or jnp): the builder's parts (``make_scene``, ``make_params``, ``init_state``) convert
# them, each to what it keeps. (eq=False: records of arrays compare and hash by identity.)
@dataclass(frozen=True, eq=False)
class Walls:
    """Wall segments from ``a`` to ``b`` and their sensor bins.

    ``a``, ``b``: [W, 2] end points, m; ``bins``: sensor bins per wall (None: one each);
    ``on``: [W] bool, the walls that take part (an open gate is off; None: all).
    """

    a: ArrayLike
    b: ArrayLike
    bins: tuple | None = None
    on: ArrayLike | None = None

    @classmethod
    def from_segments(cls, segments, bins: tuple | None = None, on: ArrayLike | None = None) -> Walls:
        """Walls from ``[((ax, ay), (bx, by)), ...]`` (m); an empty list gives none."""
        a = np.array([s[0] for s in segments], float).reshape(-1, 2)
        b = np.array([s[1] for s in segments], float).reshape(-1, 2)
        return cls(a, b, bins, on)


@dataclass(frozen=True, eq=False)
class Discs:
    """The discs a run starts with, one row per slot (the scene's capacity N = len(position)).

    ``position`` [N, 2] m; ``radius`` [N] or one value, m; ``density`` [N] or one value,
    kg/m³; ``velocity`` [N, 2] m/s and ``omega`` [N] rad/s (None: at rest); ``active`` [N]
    bool (None: all; inactive slots wait parked, an inlet's queue after the last active one);
    ``species``, ``layer`` [N] int (None: 0); ``angle`` [N] rad (None: 0).
    """

    position: ArrayLike
    radius: ArrayLike
    density: ArrayLike = 1000.0
    velocity: ArrayLike | None = None
    omega: ArrayLike | None = None
    active: ArrayLike | None = None
    species: ArrayLike | None = None
    layer: ArrayLike | None = None
    angle: ArrayLike | None = None

    @property
    def n(self) -> int:
        return len(np.asarray(self.position).reshape(-1, 2))


@pytree_dataclass
class Contacts:
    """The neighbour table and the tangential springs that live on it: what a neighbour
    rebuild changes (``engine.make_step``, ``neighbors``) and a contact force reads.

    A spring is the tangential displacement ξ of Cundall and Strack's model (m), kept per
    neighbour slot for particle pairs and per wall for particle-wall contacts; a rebuild
    carries each pair's spring to its new slot (``neighbors.remap_history``).

    ``near`` is the walls' list (``neighbors.near_walls``): the rows of the particles that
    can touch a wall before the next rebuild, N past the last; None where the wall terms
    run over every particle (all-pairs scenes, scenes without walls, or walls with most
    particles near them). ``near_count`` is the most particles near the walls at any
    rebuild since the list was made: more than its rows is an overflow."""

    idx: jnp.ndarray  # [N, K] int32 neighbour of each slot, N = empty slot
    nbrs: object  # jax-md NeighborList (cell-list scenes) or None (dense)
    ref_pos: jnp.ndarray  # [N, 2] m, positions at the last neighbour build
    hist_pp: jnp.ndarray  # [N, K] m, the pair springs, aligned with idx
    hist_pw: jnp.ndarray  # [N, W] m, the wall springs
    n_rebuilds: jnp.ndarray  # neighbour builds so far
    near: jnp.ndarray | None = None  # [M] int32 rows near the walls, N = empty row
    near_count: jnp.ndarray | None = None  # int32


@pytree_dataclass
class Sensors:
    """The wall sensors' sums since they were last cleared (``silojax.dem.sensors``)."""

    acc: jnp.ndarray  # [B, 4] sums over ``steps`` steps of (F_n, F_t, F_x, F_y) on each wall bin, N
    steps: jnp.ndarray  # steps summed in acc


@pytree_dataclass
class Checks:
    """What the in-run checks carry (``engine.make_step``): the kinetic-energy bound they test
    against, the largest overlap and implicit-solve residual seen so far, and the first failure
    (``fail_code`` 0: none; else ``FAIL_CODES``), its step and its particle."""

    ke_limit: jnp.ndarray  # J
    max_overlap_seen: jnp.ndarray  # largest δ/R so far
    cg_residual: jnp.ndarray  # largest relative residual of the implicit solve
    fail_code: jnp.ndarray
    fail_step: jnp.ndarray
    fail_particle: jnp.ndarray


@pytree_dataclass
class Particles:
    """The discs: the integrator's levels of their generalised coordinates (x, y, angle) and
    each disc's own constants, one row per slot of a fixed capacity N.

    Mass m = ρ π r² t (kg) and inertia I = m r²/2 (kg m²), of a disc of radius r (m) and
    density ρ (kg/m³), t (m) thick out of the plane (``Scene.thickness``, docs/model.md).
    An inactive slot (``active`` False) sits at its parking spot ``park`` outside the domain
    with zero inverse mass, so insertion and removal under jit are a change of mask and
    position."""

    integ: integrate.IntegratorState  # q, u, f, q_prev, u_prev : [N, 3]
    radius: jnp.ndarray  # [N] m
    mass: jnp.ndarray  # [N] kg
    inertia: jnp.ndarray  # [N] kg m²
    species: jnp.ndarray  # [N] int32
    layer: jnp.ndarray  # [N] int32 (colouring)
    active: jnp.ndarray  # [N] bool
    park: jnp.ndarray  # [N, 2] m, where an inactive particle waits

    # Views of the integrator's generalised coordinates; ``...`` keeps a batch axis (a
    # ``batched_rollout``'s states are [B, N, ...]).
    @property
    def position(self) -> jnp.ndarray:
        """[..., N, 2] m."""
        return self.integ.q[..., :2]

    @property
    def velocity(self) -> jnp.ndarray:
        """[..., N, 2] m/s."""
        return self.integ.u[..., :2]

    @property
    def angle(self) -> jnp.ndarray:
        """[..., N] rad."""
        return self.integ.q[..., 2]

    @property
    def omega(self) -> jnp.ndarray:
        """[..., N] rad/s."""
        return self.integ.u[..., 2]


@pytree_dataclass
class State:
    """Everything that changes in a run: the particles (``Particles``), the contacts, the wall
    sensors, the clock, the in-run checks, and the inlet's and outlet's states (``None`` in a
    scene without one). Each particle field is read and replaced through ``particles``
    (``st.particles.radius``, ``st.replace(particles=st.particles.replace(active=...))``)."""

    particles: Particles
    contacts: Contacts
    sensors: Sensors
    time: jnp.ndarray
    step: jnp.ndarray
    checks: Checks
    inlet: object = None  # silojax.dem.inlet.InletState when the scene has an inlet
    outlet: object = None  # silojax.dem.discharge.OutletState when the scene has an open outlet

    # Particles' views, the fields read most (``st.position``); no other particle field has an alias here.
    @property
    def position(self) -> jnp.ndarray:
        """[..., N, 2] m."""
        return self.particles.position

    @property
    def velocity(self) -> jnp.ndarray:
        """[..., N, 2] m/s."""
        return self.particles.velocity

    @property
    def angle(self) -> jnp.ndarray:
        """[..., N] rad."""
        return self.particles.angle

    @property
    def omega(self) -> jnp.ndarray:
        """[..., N] rad/s."""
        return self.particles.omega


class PrecisionModeError(RuntimeError):
    """A float64 scene while JAX computes in 32 bits (it would silently run in float32)."""


def real_dtype(scene: Scene) -> type:
    """The scene's float type; a float64 scene needs JAX's 64-bit mode (``silojax.configure``)."""
    if scene.dtype != "float64":
        return jnp.float32
    import jax

    if not jax.config.jax_enable_x64:
        raise PrecisionModeError(
            "scene.dtype = 'float64' but JAX is in 32-bit mode, so every array would be float32: "
            "call silojax.configure() at the start of the program (or give the scene dtype = 'float32')")
    return jnp.float64


def disc_mass(density: ArrayLike, radius: ArrayLike, thickness: ArrayLike) -> ArrayLike:
    """m = ρ π r² t, kg: a disc of radius r (m) and density ρ (kg/m³), t (m) thick out of the
    plane (``Scene.thickness``). NumPy or jnp arrays, or numbers."""
    # ρ·π·r²·t from the left, not ρ·disc_volume: the same bits as the stored regression runs
    return density * np.pi * radius**2 * thickness


def distinct_masses(density: ArrayLike, radius: ArrayLike, thickness: float) -> np.ndarray:
    """The distinct disc masses of a size mix (kg, rounded at 1e-15 kg), as the stability
    guard takes them."""
    return np.unique(np.round(np.asarray(disc_mass(np.asarray(density, float), np.asarray(radius, float),
                                                   thickness)), 15))


def park_positions(n: int, x0: float, y0: float, spacing: float, rows: int) -> np.ndarray:
    """A grid of parking spots, ``rows`` high, starting at (x0, y0), one per particle."""
    i = np.arange(n)
    return np.stack([x0 + (i // rows) * spacing, y0 + (i % rows) * spacing], axis=1)


def layout(
    n: int,
    radius: np.ndarray,
    positions: np.ndarray,
    wall_a: np.ndarray,
    wall_b: np.ndarray,
    skin: float,
    domain: tuple | None = None,
) -> tuple[float, np.ndarray, tuple[float, ...], tuple[float, ...]]:
    """Neighbour cutoff, parking spots and the cell-list box for a scene.

    The domain is the bounding box of walls and particles (or ``domain`` =
    ((xmin, ymin), (xmax, ymax))) grown by a margin; parking spots are a grid to its right,
    one cutoff and a half apart so parked particles never meet.
    """
    cutoff = 2.0 * float(np.max(radius)) + skin
    pts = [p for p in (positions, wall_a, wall_b) if p is not None and len(p)]
    allp = np.concatenate(pts, axis=0)
    lo, hi = allp.min(0), allp.max(0)
    if domain is not None:
        lo, hi = np.minimum(lo, domain[0]), np.maximum(hi, domain[1])
    margin = max(4 * cutoff, 0.05 * float(np.max(hi - lo)))
    lo, hi = lo - margin, hi + margin
    spacing = 1.5 * cutoff
    rows = max(1, int((hi[1] - lo[1]) / spacing) - 1)
    x0 = hi[0] + 2 * cutoff
    park = park_positions(n, x0, lo[1] + spacing / 2, spacing, rows)
    cols = math.ceil(n / rows)
    box_hi = np.array([x0 + cols * spacing + cutoff, hi[1]])
    origin = tuple(float(v) for v in lo)
    box = tuple(float(v) for v in (box_hi - lo))
    return cutoff, park, origin, box
