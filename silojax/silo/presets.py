"""Ready-made thesis scenes (``silojax presets``; ``silojax run thesis-fill --angle 45 ...``).

``thesis-fill`` (thesis §4.3.1, docs/model.md): the thesis's silo (W = 0.4 m, H = 1.2 m, gate
closed, D = 0.08 m) filled from empty through a band across the top at Q ml/s with
Table 4.1's 3,500 + 4,000 soybeans, wall pressure on 10 segments per hopper wall and gate.

Two contact variants:

- ``verbatim``: Table 4.1 as printed, Δt = 5.2711e-6 s. Its normal dashpots (η = 130 and
  140 N·s/m) are damping ratios ζ ≈ 30–50, which no explicit scheme runs at that Δt (the
  guard's bound is ≈ 1e-7 s); the preset says so and takes the dashpot implicitly
  (``implicit-dashpot``), which is stable there.
- ``fast``: stiffness softened 10× (k_n, k_t), damping given as restitution e = 0.3,
  velocity Verlet at the guard's automatic Δt (≈ 3× the thesis's). Its effect on the
  pressure curves is measured against ``verbatim`` in ``experiments/fill_angle_rate.py``.
"""
from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np
from numpy.typing import ArrayLike

from silojax.core import geometry
from silojax.dem import capacity, engine, inlet, materials, stability
from silojax.dem.model import CG_ITERATIONS, THICKNESS, Discs, InletBlocks, OutletBlocks, Walls, distinct_masses
from silojax.dem.setup import Setup
from silojax.silo import geometry as silo
from silojax.silo.scenes import SOYBEAN_DENSITY, TABLE_4_1_FRACTIONS, TABLE_4_1_RADII

THESIS_DT = 5.2711e-6
SAMPLE_EVERY = 0.2  # s: the thesis's input file, 5 samples per second
VARIANTS = ("verbatim", "fast")
FAST_SOFTENING = 10.0
FAST_RESTITUTION = 0.3


def contact_laws(variant: str) -> tuple[materials.ContactLaw, materials.ContactLaw]:
    """(particle–particle, particle–wall) laws of a variant (see the module docstring)."""
    if variant == "verbatim":
        return materials.thesis_table_4_1()
    if variant == "fast":
        return fast_laws()
    raise ValueError(f"variant = {variant!r}: allowed {list(VARIANTS)}")


def fast_laws(restitution: float = FAST_RESTITUTION, friction: float | None = None, softening: float = FAST_SOFTENING,
              damping_ratio: float | None = None,
              dashpot: float | None = None) -> tuple[materials.ContactLaw, materials.ContactLaw]:
    """The ``fast`` variant's (particle–particle, particle–wall) laws: Table 4.1's k_n and k_t
    over ``softening`` (a pure number; 10 by default), its friction, and one of three normal dampings:

    - restitution e (ζ from e, η_n = 2ζ √(k_n m_eff), so η follows k at fixed e), the default;
    - ``damping_ratio``: that ζ itself (beyond 1, where no e describes it: ``verbatim``'s ζ
      are 16–37);
    - ``dashpot``: Table 4.1's dashpot η_n (N·s/m) over this pure number. At ``dashpot`` =
      ``softening`` the contact's relaxation time τ = η_n / k_n is the table's (4.6 ms between
      discs, 2.5 ms on a wall): an overdamped contact creeps as ``verbatim``'s does, and ζ is
      the table's over √softening.

    A restitution other than 0.3, a particle–particle friction μ other than the table's,
    another softening, a damping ratio or a dashpot is what experiments/calibrate_fast.py fits
    against ``verbatim``; the guard's Δt ∝ 1/√k_n then follows the softening."""
    s = softening
    table = materials.thesis_table_4_1()
    mus = (table[0].mu if friction is None else friction, table[1].mu)
    if damping_ratio is not None and dashpot is not None:
        raise ValueError("fast_laws: give damping_ratio or dashpot, not both")
    if dashpot is not None:
        damping = tuple({"damping": float(law.damping) / dashpot} for law in table)
    elif damping_ratio is not None:
        damping = ({"damping_ratio": damping_ratio},) * 2
    else:
        damping = ({"restitution": restitution},) * 2
    pp, pw = (materials.make_law(float(law.kn) / s, float(law.kt) / s, float(mu), **d)
              for law, mu, d in zip(table, mus, damping))
    return pp, pw


def _check_range(name, v, lo, hi, open_lo=True):
    ok = (lo < v if open_lo else lo <= v) and v <= hi
    if not (isinstance(v, (int, float)) and math.isfinite(v) and ok):
        br = "(" if open_lo else "["
        raise ValueError(f"{name} = {v!r}: allowed {br}{lo}, {hi}]")


def time_step(variant: str, dt: float | str, integrator: str | None, pp: materials.ContactLaw, pw: materials.ContactLaw,
              radii: ArrayLike, thickness: float, sample_every: float, notes: list[str]) -> tuple[str, float, dict]:
    """(integrator, Δt, stability report) of a preset: the guard's Δt for velocity Verlet,
    or for ``verbatim`` the thesis's Δt with the implicit dashpot when velocity Verlet is
    unstable there (said in ``notes``); Δt snapped to divide ``sample_every``."""
    masses = distinct_masses(SOYBEAN_DENSITY, radii, thickness)
    if integrator is None:
        integrator = "velocity-verlet"
        if variant == "verbatim":
            dt = THESIS_DT if dt == "auto" else dt
            explicit = stability.stability_report("velocity-verlet", dt, pp, pw, masses)
            if not explicit["stable"]:
                integrator = "implicit-dashpot"
                z = max(r.get("zeta", 0) for r in explicit["modes"])
                notes.append(
                    f"Table 4.1's dashpots are damping ratios up to zeta = {z:.3g}: velocity Verlet is "
                    f"stable only below dt = {explicit['dt_stable']:.3g} s, not at the thesis's "
                    f"{dt:.5g} s, so this preset takes the normal dashpot implicitly "
                    "(integrator = implicit-dashpot), which is stable there.")
    rep = stability.stability_report(integrator, dt, pp, pw, masses)
    dt_used = stability.snap_dt(rep["dt"], sample_every)
    rep = stability.stability_report(integrator, dt_used, pp, pw, masses)
    stability.check(rep)
    return integrator, dt_used, rep


@dataclass(frozen=True)
class SiloSpec:
    """The silo and the discs that go into it (both silo presets). The defaults are the
    fill's; ``DISCHARGE`` holds the discharge's (30°, D = 0.06 m)."""

    angle: float = 45.0  # degrees, the bottom's angle from the horizontal
    outlet: float = 0.08  # m, the outlet (gate) width D
    width: float = 0.4  # m
    height: float = 1.2  # m
    n: int = 7500  # discs (a fill: the inlet's queue; a discharge: the bed)
    radii: tuple = TABLE_4_1_RADII  # m, the size mix ...
    fractions: tuple = TABLE_4_1_FRACTIONS  # ... and its number fractions
    thickness: float = THICKNESS  # m, the disc (and silo) thickness
    seed: int = 0  # the size mix's and the inlet's random seed
    variant: str = "verbatim"  # contact laws: see the module docstring
    laws: tuple | None = None  # (particle-particle, particle-wall) ContactLaws instead of the variant's
    wall_segments: tuple = (10, 10, 10)  # sensor bins per wall (vertical, hopper, gate)


@dataclass(frozen=True)
class RunOptions:
    """How the run is stepped and recorded (defaults: the fill's; ``DISCHARGE``: 100 s)."""

    t_end: float = 130.0  # s
    dt: float | str = "auto"  # s, or "auto" (see time_step)
    integrator: str | None = None  # None: the variant's (see time_step)
    cg_iterations: int = CG_ITERATIONS  # the implicit dashpot's CG iterations per step
    sample_every: float | None = None  # s; None: SAMPLE_EVERY, or t_end if shorter
    dtype: str = "float64"
    skin: float = 1.5e-3  # m, the neighbour list's skin
    neighbor: str = "auto"


@dataclass(frozen=True)
class InletBand:
    """A fill's inlet: Q = ``rate`` ml/s of solid into a band ``band_height`` below the top,
    ``band_width`` wide (None: the whole silo) and centred; see ``silojax.dem.inlet``. As
    keywords of ``silo_fill`` the last four are ``inlet_velocity`` ... ``inlet_tries``."""

    rate: float = 32.0  # ml/s
    band_height: float = 0.05  # m
    band_width: float | None = None  # m
    blocked: str = "throttle"  # what a crowded band does (inlet.BLOCKED_MODES)
    velocity: tuple = (0.0, 0.0)  # m/s, of an inserted disc
    stop: float = math.inf  # s, the inlet stops then (or when its queue is empty)
    interval: float = 1e-4  # s between attempt blocks
    tries: int = 8  # insertions per block at most


@dataclass(frozen=True)
class OutletSpec:
    """A discharge's outlet and bed (see ``silojax.dem.discharge``, ``silojax.silo.bed``):
    ``mode`` varied (what leaves is gone) or constant (it re-enters through a band
    ``reentry_height`` m high at the top); the bed is settled for at most ``settle_time`` s,
    colour-banded every ``band`` m and cached under ``bed_cache`` (None: results/beds); the
    run ends after ``arch_window`` s without outflow. As keywords of ``silo_discharge``
    ``interval`` and ``tries`` are ``outlet_interval`` and ``outlet_tries``."""

    mode: str = "varied"
    band: float = silo.BAND  # m
    reentry_height: float = 0.05  # m
    settle_time: float = 3.0  # s
    arch_window: float = 1.0  # s
    bed_cache: str | Path | None = None
    interval: float = 1e-4  # s between re-entry blocks
    tries: int = 4  # re-entries per block at most


# Each preset's records with its own defaults: the one home of every default that
# ``silojax presets`` prints and of every keyword ``silo_fill``/``silo_discharge`` take.
FILL = (SiloSpec(), InletBand(), RunOptions())
DISCHARGE = (SiloSpec(angle=30.0, outlet=0.06), OutletSpec(), RunOptions(t_end=100.0))
# the fields whose keyword carries a prefix (silo_fill's inlet_tries is InletBand.tries)
_PREFIXED = {InletBand: ("inlet_", ("velocity", "stop", "interval", "tries")),
             OutletSpec: ("outlet_", ("interval", "tries"))}


def _keyword_fields(records) -> dict:
    """keyword -> (record index, field name) for a preset's records."""
    out = {}
    for i, r in enumerate(records):
        prefix, named = _PREFIXED.get(type(r), ("", ()))
        for f in fields(r):
            out[prefix + f.name if f.name in named else f.name] = (i, f.name)
    return out


def split(records: tuple, kw: dict) -> tuple:
    """``records`` with the keywords ``kw`` replaced (``silo_fill(angle=30, n=500)`` →
    ``SiloSpec(angle=30, n=500), InletBand(), RunOptions()``); TypeError naming an unknown one."""
    where = _keyword_fields(records)
    unknown = sorted(set(kw) - set(where))
    if unknown:
        raise TypeError(f"unknown keyword(s) {', '.join(map(repr, unknown))}; allowed: {', '.join(sorted(where))}")
    changes = [{} for _ in records]
    for k, v in kw.items():
        i, name = where[k]
        changes[i][name] = v
    return tuple(replace(r, **c) for r, c in zip(records, changes))


class SiloBase(NamedTuple):
    """What both silo presets derive from their records (``_silo_common``)."""

    radius: np.ndarray  # [n] m, the size mix in slot order
    species: np.ndarray  # [n] int
    notes: list  # sentences for the user (e.g. why the implicit dashpot)
    pp: object  # ContactLaw, particle–particle
    pw: object  # ContactLaw, particle–wall
    integrator: str
    dt: float  # s, snapped to divide sample_every
    report: dict  # the stability guard's report at dt
    walls: Walls  # the silo's five walls (a, b: [5, 2] m) and their sensor bins
    sample_every: float  # s


def _silo_common(g: SiloSpec, run: RunOptions, headroom: float) -> SiloBase:
    """What the silo presets share: checked inputs, the size mix, contact laws, integrator
    and Δt, walls and sensor bins. ``headroom``: the band at the top the bed must stay below."""
    _check_range("t_end", run.t_end, 0.0, 1e7)
    sample_every = min(SAMPLE_EVERY, run.t_end) if run.sample_every is None else run.sample_every
    _check_range("sample_every", sample_every, 0.0, run.t_end)
    if not (isinstance(g.n, int) and g.n >= 1):
        raise ValueError(f"n = {g.n!r}: allowed integers >= 1")
    if g.variant not in VARIANTS:
        raise ValueError(f"variant = {g.variant!r}: allowed {list(VARIANTS)}")
    R, species = inlet.size_mix(g.n, g.radii, g.fractions, g.seed)
    try:
        silo.check_geometry(g.width, g.height, g.angle, g.outlet, max_diameter=2 * max(g.radii))
        silo.check_capacity(g.width, g.height - headroom, g.angle, g.outlet, R)
    except silo.GeometryError as e:
        raise ValueError(str(e)) from None
    notes = []
    pp, pw = g.laws if g.laws is not None else contact_laws(g.variant)
    integrator, dt_used, rep = time_step(g.variant, run.dt, run.integrator, pp, pw, g.radii, g.thickness,
                                         sample_every, notes)
    a, b = silo.silo_walls(g.width, g.height, g.angle, g.outlet)
    a, b = np.asarray(a, float), np.asarray(b, float)
    bins = silo.wall_bins(*g.wall_segments)  # (vertical, hopper, gate)
    return SiloBase(R, species, notes, pp, pw, integrator, dt_used, rep, Walls(a, b, bins), sample_every)


def _scene_options(g: SiloSpec, run: RunOptions, base: SiloBase) -> dict:
    """The ``engine.make_run`` scene keywords both silo presets take from their records."""
    return dict(neighbor=run.neighbor, skin=run.skin, integrator=base.integrator, cg_iterations=run.cg_iterations,
                dtype=run.dtype, thickness=g.thickness)


def _integrator_record(run: RunOptions, base: SiloBase) -> dict:
    """The record's integrator keys: the CG iterations only where the implicit dashpot uses them."""
    cg = {"cg_iterations": run.cg_iterations} if base.integrator == "implicit-dashpot" else {}
    return {"integrator": base.integrator, **cg}


def _walls_record(base: SiloBase) -> list:
    w = base.walls
    return [{"start": w.a[i].tolist(), "end": w.b[i].tolist(), "segments": w.bins[i],
             "name": silo.WALL_NAMES[i]} for i in range(5)]


def fill(g: SiloSpec, q: InletBand, run: RunOptions) -> Setup:
    """A silo filled from empty through the band ``q`` (see the module docstring).

    The inlet inserts ``g.n`` discs (its queue) in the size mix ``g.radii``/``g.fractions``;
    it stops when they are all in or at ``q.stop`` (s). ``run.dt`` "auto" takes the guard's
    Δt (velocity Verlet) or the thesis's Δt (verbatim), snapped to divide the output interval.
    """
    _check_range("rate", q.rate, 0.0, 1e6)
    base = _silo_common(g, run, q.band_height)
    dt_used = base.dt
    bw = g.width if q.band_width is None else q.band_width
    _check_range("band_width", bw, 0.0, g.width)
    _check_range("band_height", q.band_height, 0.0, g.height)
    lower = (0.5 * (g.width - bw), g.height - q.band_height)
    upper = (0.5 * (g.width + bw), g.height)
    every = stability.steps_per(q.interval, dt_used)
    band = inlet.check_band(q.rate, lower, upper, q.velocity, (0.0, -9.81), base.radius, g.thickness,
                            mode=q.blocked, interval=every * dt_used, tries=q.tries)
    centre = np.tile([[0.5 * g.width, g.height - 0.5 * q.band_height]], (g.n, 1))
    # (made in float64, the inlet's numbers are cast to the scene's float type by make_run)
    ip = inlet.make_params(q.rate, lower, upper, q.velocity, t_stop=q.stop)
    queue = Discs(centre, base.radius, SOYBEAN_DENSITY, active=np.zeros(g.n, bool), species=base.species)
    scene, params, state = engine.make_run(
        queue, (base.pp, base.pw), dt_used, walls=base.walls, inlet=ip, seed=g.seed, neighbor_slots=10,
        domain=((0.0, 0.0), (g.width, g.height)), inlet_blocks=InletBlocks(every, q.tries, q.blocked),
        **_scene_options(g, run, base))
    fill_time = (g.n * float(np.mean(geometry.disc_volume(base.radius, g.thickness))) / inlet.from_ml_s(q.rate)
                 if q.rate > 0 else math.inf)
    config = {
        "preset": "silo-fill", "variant": g.variant,
        "silo": {"width": g.width, "height": g.height, "angle": g.angle, "outlet": g.outlet, "gate": True},
        "inlet": {"rate": q.rate, "lower": list(lower), "upper": list(upper),  # the scene file's [inlet] keys
                  "velocity": list(q.velocity), "count": g.n, "t_stop": q.stop, "seed": g.seed,
                  "blocked": q.blocked, "estimate": band, "time_to_insert_all": fill_time},
        "scene": {"t_end": run.t_end, "dt_used": dt_used, **_integrator_record(run, base), "dtype": run.dtype,
                  "thickness": g.thickness},
        "contact": materials.scene_table(base.pp), "wall_contact": materials.scene_table(base.pw),
        "walls": _walls_record(base),
        "output": {"every": base.sample_every},
        "notes": base.notes,
    }
    return Setup(scene, params, state, run.t_end, base.sample_every, config, base.report, base.notes)


def silo_fill(angle: float = FILL[0].angle, rate: float = FILL[1].rate, **kw: Any) -> Setup:
    """``fill`` with the records' fields as keywords (``silojax run thesis-fill``): thesis
    §4.3.1 by default (α ∈ {15, 45, 60}°, Q ∈ {32, 172} ml/s, D = 0.08 m, 7,500 particles,
    0–130 s), e.g. ``silo_fill(45, 172, variant="fast", n=500, t_end=2.0)``."""
    return fill(*split(FILL, dict(kw, angle=angle, rate=rate)))


@dataclass
class DischargeSetup(Setup):
    """A discharge: the scene, its parameters with the gate open (``params``) and closed
    (``params_closed``, for settling the bed), and where the settled bed is cached.
    ``run`` makes or loads the bed, then discharges it."""

    params_closed: object = None
    bed_config: dict | None = None
    settle_time: float = 3.0
    arch_window: float = 1.0
    bed_state: object = None

    def _cached_bed(self, path: Path, log: Callable[[str], object] | None) -> tuple | None:
        """(state, settle report) of the cached bed, or None where that file holds another kind
        of state than this scene's (one written by an older silojax): then it is settled anew."""
        from silojax.io import ResultsError
        from silojax.silo import bed

        try:
            st, meta = bed.load(path, self.state)
        except ResultsError as e:
            if log:
                log(f"bed: {e}; settling it anew")
            return None
        if log:
            log(f"bed: {path} (settled in {meta['bed']['settle']['t_settle']:.3g} s simulated)")
        return st, meta["bed"]["settle"]

    def make_bed(self, progress: bool = True, log: Callable[[str], object] | None = print) -> object:
        """The settled, colour-banded bed at t = 0 (from the cache when it is there)."""
        if self.bed_state is not None:
            return self.bed_state
        from silojax.silo import bed

        path = Path(self.bed_path)
        band = self.bed_config["band"]

        def banded(st: object) -> object:  # (band 0: a scene file's own layers)
            if band <= 0:
                return st
            layer = jnp.asarray(bed.colour_bands(st.position, st.particles.active, band))
            return st.replace(particles=st.particles.replace(layer=layer))

        if self.settle_time == 0:  # a scene file's bed as given (e.g. read from a settled run)
            st = banded(self.state)
            self.bed_report = {"t_settle": 0.0, "rms_speed": bed.rms_speed(st), "settled": False,
                               "wall_time_s": 0.0, "steps": 0}
        elif path.exists() and (cached := self._cached_bed(path, log)) is not None:
            st, self.bed_report = cached
        else:
            if log:
                log(f"bed: settling {int(np.sum(np.asarray(self.state.particles.active)))} discs in the closed silo "
                    f"(at most {self.settle_time:g} s), to be cached in {path}")
            st, rep = bed.settle(self.scene, self.params_closed, self.state, t_max=self.settle_time,
                                 progress=progress, log=log, sample_every=self.sample_every)
            st = banded(st)
            top = float(np.max(np.where(np.asarray(st.particles.active), np.asarray(st.position[:, 1] + st.particles.radius),
                                        -np.inf)))
            rep["bed_top"] = top
            band_low = float(self.params.outlet.lower[1])
            if top > band_low:
                raise ValueError(f"the settled bed reaches y = {top:.3g} m, into the re-entry band (from "
                                 f"{band_low:.3g} m): fewer particles or a taller silo")
            bed.save(path, self.scene, st, {"config": self.bed_config, "settle": rep})
            self.bed_report = rep
            if log:
                log(f"bed: settled in {rep['t_settle']:.3g} s simulated ({rep['wall_time_s']:.0f} s), "
                    f"top at {top:.3g} m; saved {path}")
        # the slots given for settling from a lattice are more than the settled bed needs
        self.bed_state = bed.restart(capacity.fit_neighbor_list(self.scene, self.params, st))
        return self.bed_state

    def until(self) -> Callable[[object], str | None]:
        """Ends a discharge when the silo is empty or nothing has left for ``arch_window``
        seconds while discs remain in the hopper (an arch, or dead zones: ``flow.find_arch``
        tells which)."""
        h = float(self.config["silo"]["hopper_height"])
        window = self.arch_window

        def stop(st: object) -> str | None:
            act = np.asarray(st.particles.active)
            if not act.any():
                return "the silo is empty"
            in_hopper = int(np.sum(act & (np.asarray(st.position[:, 1]) < h)))
            quiet = float(st.time) - max(float(st.outlet.last_exit), 0.0)
            if window > 0 and in_hopper and quiet >= window:
                return (f"flow stopped: nothing left the silo for {quiet:.3g} s with {in_hopper} discs "
                        "in the hopper")
            return None

        return stop

    def record(self) -> dict:
        """The scene record a results file carries: the config and the bed it started from."""
        return dict(self.config, bed=dict(self.bed_config, path=str(self.bed_path), settle=self.bed_report))


def discharge(g: SiloSpec, o: OutletSpec, run: RunOptions) -> DischargeSetup:
    """Discharge of a settled bed of ``g.n`` discs through the outlet D = ``g.outlet`` (thesis
    §4.3.2; see ``OutletSpec``). A particle has left when its centre is two largest diameters
    below the outlet."""
    from silojax.dem import discharge as outflow
    from silojax.silo import bed

    _check_range("band", o.band, 0.0, g.height)
    if o.mode not in outflow.MODES:
        raise ValueError(f"mode = {o.mode!r}: allowed {list(outflow.MODES)}")
    _check_range("reentry_height", o.reentry_height, 0.0, g.height)
    if 0.0 < g.outlet < g.width:  # (outside that, check_geometry names the range)
        try:
            silo.check_discharge_outlet(g.width, g.outlet, 2 * max(g.radii))
        except silo.GeometryError as e:
            raise ValueError(str(e)) from None
    base = _silo_common(g, run, o.reentry_height)
    dt_used = base.dt
    top = 1.5 * g.height
    pos = bed.lattice_in_silo(base.radius, g.width, g.height, g.angle, g.outlet, base.walls.a, base.walls.b, top=top)
    y_cut = outflow.default_y_cut(max(g.radii))
    every = stability.steps_per(o.interval, dt_used)
    lower, upper = (0.0, g.height - o.reentry_height), (g.width, g.height)
    op = outflow.make_params(o.mode, y_cut, lower, upper)  # cast to the scene's float type by make_run
    # the run starts with the gate (wall 2) open; the bed settles with it closed (params_closed)
    scene, params, state = engine.make_run(
        Discs(pos, base.radius, SOYBEAN_DENSITY, species=base.species), (base.pp, base.pw), dt_used,
        walls=replace(base.walls, on=[True, True, False, True, True]), outlet=op, seed=g.seed, neighbor_slots=10,
        domain=((0.0, y_cut - 4 * max(g.radii)), (g.width, top)), outlet_blocks=OutletBlocks(every, o.tries),
        **_scene_options(g, run, base))
    closed = params.replace(wall_on=jnp.ones(5, bool))
    h = silo.hopper_height(g.width, g.angle, g.outlet)
    # (numbers as floats: the hash of 30 and of 30.0 must be the same bed)
    bed_config = {"n": g.n, "seed": g.seed, "silo": [float(v) for v in (g.width, g.height, g.angle, g.outlet)],
                  "radii": list(g.radii), "fractions": list(g.fractions), "thickness": g.thickness,
                  "variant": g.variant, "contact": materials.scene_table(base.pp),
                  "wall_contact": materials.scene_table(base.pw), "dt": dt_used, "integrator": base.integrator,
                  "dtype": run.dtype, "band": o.band, "v_settle": bed.V_SETTLE, "lattice_gap": bed.LATTICE_GAP,
                  "skin": run.skin}
    cache = Path(o.bed_cache) if o.bed_cache is not None else Path("results") / "beds"
    # (the neighbour strategy too: a bed with a cell list and one with all pairs are other states)
    key = bed.key(dict(bed_config, neighbor=scene.neighbor))
    bed_path = cache / f"bed_a{g.angle:g}_D{g.outlet:g}_n{g.n}_{g.variant}_{key}.h5"
    config = {
        "preset": "silo-discharge", "variant": g.variant, "mode": o.mode,
        "silo": {"width": g.width, "height": g.height, "angle": g.angle, "outlet": g.outlet, "gate": False,
                 "hopper_height": h},
        "discharge": outflow.record(o.mode, y_cut, lower, upper, g.n, o.arch_window),
        "scene": {"t_end": run.t_end, "dt_used": dt_used, **_integrator_record(run, base), "dtype": run.dtype,
                  "thickness": g.thickness, "density": SOYBEAN_DENSITY},
        "contact": materials.scene_table(base.pp), "wall_contact": materials.scene_table(base.pw),
        "walls": _walls_record(base),
        "output": {"every": base.sample_every},
        "notes": base.notes,
    }
    return DischargeSetup(scene, params, state, run.t_end, base.sample_every, config, base.report, base.notes,
                          params_closed=closed, bed_path=str(bed_path), bed_config=bed_config,
                          settle_time=o.settle_time, arch_window=o.arch_window)


def silo_discharge(angle: float = DISCHARGE[0].angle, mode: str = DISCHARGE[1].mode, **kw: Any) -> DischargeSetup:
    """``discharge`` with the records' fields as keywords (``silojax run thesis-discharge``):
    thesis §4.3.2 by default (α ∈ {15, 30, 45, 60}° varied and {30, 45, 60}° constant,
    D = 0.06 m, 0.04 m at 15° for the arch, 7,500 particles, 0–100 s)."""
    return discharge(*split(DISCHARGE, dict(kw, angle=angle, mode=mode)))


PRESETS = {
    "thesis-fill": {
        "build": silo_fill,
        "summary": "thesis §4.3.1: fill the 0.4 m x 1.2 m silo (gate closed, D = 0.08 m) with 7,500 "
                   "soybeans at Q ml/s; wall pressure on 10 segments per hopper wall and gate",
        "options": {"angle": "bottom angle from the horizontal, degrees (thesis: 15, 45, 60)",
                    "rate": "inlet rate Q, ml/s of solid (thesis: 32, 172)",
                    "variant": "verbatim (Table 4.1 as printed, implicit dashpot, dt 5.27e-6 s) | "
                               "fast (k/10, restitution 0.3, velocity Verlet)",
                    "outlet": "outlet (gate) width D, m",
                    "n": "particles to insert", "t_end": "end time, s",
                    "every": "output interval, s (the thesis's)", "dtype": "float64 | float32",
                    "seed": "random seed of the size mix and the inlet positions"},
    },
    "thesis-discharge": {
        "build": silo_discharge,
        "summary": "thesis §4.3.2: discharge a settled bed of 7,500 soybeans (made and cached on first "
                   "use) through the outlet; varied or constant mass-flow; colour bands, wall pressure, "
                   "discharge rate, arch detection",
        "options": {"angle": "bottom angle from the horizontal, degrees (thesis: 15, 30, 45, 60)",
                    "mode": "varied (what leaves is gone) | constant (it re-enters at the top)",
                    "outlet": "outlet width D, m (thesis: 0.06; 0.04 at 15 degrees for the arch)",
                    "variant": "verbatim | fast (as thesis-fill)",
                    "n": "particles in the bed", "t_end": "end time, s",
                    "every": "output interval, s", "dtype": "float64 | float32",
                    "seed": "random seed of the size mix"},
    },
}


def _records(name: str) -> tuple:
    return FILL if name == "thesis-fill" else DISCHARGE


def keywords(name: str) -> set[str]:
    """The keywords preset ``name``'s build function takes: its records' fields."""
    return set(_keyword_fields(_records(name)))


def defaults(name: str) -> dict:
    """Each command-line option's default for preset ``name``, from its records (``every``
    is ``sample_every``)."""
    recs = _records(name)
    out = {k: getattr(recs[i], f) for k, (i, f) in _keyword_fields(recs).items()}
    out["every"] = out.pop("sample_every") or SAMPLE_EVERY
    return {k: out[k] for k in PRESETS[name]["options"] if k in out}


def describe() -> str:
    """The presets, their options and each option's default (``silojax presets``)."""
    lines = []
    for name, p in PRESETS.items():
        lines.append(f"{name}: {p['summary']}")
        dflt = defaults(name)
        for k, v in p["options"].items():
            lines.append(f"    --{k.replace('_', '-'):10s} {v}" + (f" [default {dflt[k]}]" if k in dflt else ""))
    return "\n".join(lines)
