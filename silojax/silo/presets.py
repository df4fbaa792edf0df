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
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from silojax.core import geometry
from silojax.dem import engine, inlet, materials, stability
from silojax.dem.model import distinct_masses
from silojax.dem.setup import Setup
from silojax.silo import geometry as silo
from silojax.silo.scenes import SOYBEAN_DENSITY, TABLE_4_1_FRACTIONS, TABLE_4_1_RADII

THESIS_DT = 5.2711e-6
SAMPLE_EVERY = 0.2  # s: the thesis's input file, 5 samples per second
VARIANTS = ("verbatim", "fast")
FAST_SOFTENING = 10.0
FAST_RESTITUTION = 0.3


def contact_laws(variant: str):
    """(particle–particle, particle–wall) laws of a variant (see the module docstring)."""
    if variant == "verbatim":
        return materials.thesis_table_4_1()
    if variant == "fast":
        s = FAST_SOFTENING
        pp = materials.make_law(2.8322e4 / s, 2.5740e4 / s, 0.33, restitution=FAST_RESTITUTION)
        pw = materials.make_law(5.6645e4 / s, 4.5314e4 / s, 0.35, restitution=FAST_RESTITUTION)
        return pp, pw
    raise ValueError(f"variant = {variant!r}: allowed {list(VARIANTS)}")


PresetSetup = Setup  # (the name earlier code used)


def _check_range(name, v, lo, hi, open_lo=True):
    ok = (lo < v if open_lo else lo <= v) and v <= hi
    if not (isinstance(v, (int, float)) and math.isfinite(v) and ok):
        br = "(" if open_lo else "["
        raise ValueError(f"{name} = {v!r}: allowed {br}{lo}, {hi}]")


def time_step(variant, dt, integrator, pp, pw, radii, thickness, sample_every, notes):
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


class SiloBase(NamedTuple):
    """What both silo presets derive from their inputs (``_silo_common``)."""

    radius: np.ndarray  # [n] m, the size mix in slot order
    species: np.ndarray  # [n] int
    notes: list  # sentences for the user (e.g. why the implicit dashpot)
    pp: object  # ContactLaw, particle–particle
    pw: object  # ContactLaw, particle–wall
    integrator: str
    dt: float  # s, snapped to divide sample_every
    report: dict  # the stability guard's report at dt
    wall_a: np.ndarray  # [5, 2] m
    wall_b: np.ndarray  # [5, 2] m
    bins: tuple  # sensor bins per wall
    sample_every: float  # s


def _silo_common(angle, outlet, width, height, n, t_end, sample_every, variant, radii, fractions,
                 seed, headroom, laws, dt, integrator, thickness, wall_segments):
    """What the silo presets share: checked inputs, the size mix, contact laws, integrator
    and Δt, walls and sensor bins. ``headroom``: the band at the top the bed must stay below."""
    _check_range("t_end", t_end, 0.0, 1e7)
    if sample_every is None:
        sample_every = min(SAMPLE_EVERY, t_end)
    _check_range("sample_every", sample_every, 0.0, t_end)
    if not (isinstance(n, int) and n >= 1):
        raise ValueError(f"n = {n!r}: allowed integers >= 1")
    if variant not in VARIANTS:
        raise ValueError(f"variant = {variant!r}: allowed {list(VARIANTS)}")
    R, species = inlet.size_mix(n, radii, fractions, seed)
    try:
        silo.check_geometry(width, height, angle, outlet, max_diameter=2 * max(radii))
        silo.check_capacity(width, height - headroom, angle, outlet, R)
    except silo.GeometryError as e:
        raise ValueError(str(e)) from None
    notes = []
    pp, pw = laws if laws is not None else contact_laws(variant)
    integrator, dt_used, rep = time_step(variant, dt, integrator, pp, pw, radii, thickness,
                                         sample_every, notes)
    a, b = silo.silo_walls(width, height, angle, outlet)
    a, b = np.asarray(a, float), np.asarray(b, float)
    bins = silo.wall_bins(*wall_segments)  # (vertical, hopper, gate)
    return SiloBase(R, species, notes, pp, pw, integrator, dt_used, rep, a, b, bins, sample_every)


def silo_fill(
    angle: float = 45.0,
    rate: float = 32.0,
    *,
    outlet: float = 0.08,
    width: float = 0.4,
    height: float = 1.2,
    n: int = 7500,
    t_end: float = 130.0,
    variant: str = "verbatim",
    dt="auto",
    integrator: str | None = None,
    band_height: float = 0.05,
    band_width: float | None = None,
    inlet_velocity=(0.0, 0.0),
    inlet_stop: float = math.inf,
    sample_every: float | None = None,  # default SAMPLE_EVERY, or t_end if shorter
    radii=TABLE_4_1_RADII,
    fractions=TABLE_4_1_FRACTIONS,
    thickness: float = 7.5e-3,
    dtype: str = "float64",
    seed: int = 0,
    skin: float = 1.5e-3,
    inlet_interval: float = 1e-4,
    inlet_tries: int = 8,
    blocked: str = "throttle",
    wall_segments: tuple = (10, 10, 10),  # (vertical, hopper, gate)
    neighbor: str = "auto",
    laws=None,
) -> Setup:
    """A silo filled from empty at Q = ``rate`` ml/s (see the module docstring).

    ``n`` is the number of particles the inlet inserts (its queue), in the size mix
    ``radii``/``fractions``; it stops when they are all in or at ``inlet_stop`` (s). The band spans
    ``band_width`` (default: the whole silo width)
    centred, ``band_height`` below the top. ``dt`` "auto" takes the guard's Δt (velocity
    Verlet) or the thesis's Δt (verbatim), snapped to divide ``sample_every``.
    """
    _check_range("rate", rate, 0.0, 1e6)
    R, species, notes, pp, pw, integrator, dt_used, rep, a, b, bins, sample_every = _silo_common(
        angle, outlet, width, height, n, t_end, sample_every, variant, radii, fractions, seed,
        band_height, laws, dt, integrator, thickness, wall_segments)
    bw = width if band_width is None else band_width
    _check_range("band_width", bw, 0.0, width)
    _check_range("band_height", band_height, 0.0, height)
    lower = (0.5 * (width - bw), height - band_height)
    upper = (0.5 * (width + bw), height)
    every = stability.steps_per(inlet_interval, dt_used)
    band = inlet.check_band(rate, lower, upper, inlet_velocity, (0.0, -9.81), R, thickness,
                            mode=blocked, interval=every * dt_used, tries=inlet_tries)
    centre = np.tile([[0.5 * width, height - 0.5 * band_height]], (n, 1))
    scene, park = engine.make_scene(
        n, dt_used, radius=R, positions=centre, wall_a=a, wall_b=b, wall_bins=bins,
        neighbor=neighbor, skin=skin, domain=((0.0, 0.0), (width, height)), integrator=integrator,
        dtype=dtype, thickness=thickness, inlet_every=every, inlet_tries=inlet_tries,
        inlet_blocked=blocked)
    from silojax.dem.model import real_dtype

    ip = inlet.make_params(rate, lower, upper, inlet_velocity, t_stop=inlet_stop, dtype=real_dtype(scene))
    params = engine.make_params(scene, pp, pw, (0.0, -9.81), a, b, ip)
    state = engine.init_state(scene, params, centre, radius=R, density=SOYBEAN_DENSITY,
                              active=np.zeros(n, bool), species=species, park=park,
                              inlet_seed=seed, neighbor_slots=10)
    fill_time = n * float(np.mean(geometry.disc_volume(R, thickness))) / inlet.from_ml_s(rate) if rate > 0 else math.inf
    config = {
        "preset": "silo-fill", "variant": variant,
        "silo": {"width": width, "height": height, "angle": angle, "outlet": outlet, "gate": True},
        "inlet": {"rate": rate, "lower": list(lower), "upper": list(upper),  # the scene file's [inlet] keys
                  "velocity": list(inlet_velocity), "count": n, "t_stop": inlet_stop, "seed": seed, "blocked": blocked,
                  "estimate": band, "time_to_insert_all": fill_time},
        "scene": {"t_end": t_end, "dt_used": dt_used, "integrator": integrator, "dtype": dtype,
                  "thickness": thickness},
        "contact": materials.scene_table(pp), "wall_contact": materials.scene_table(pw),
        "walls": [{"start": a[i].tolist(), "end": b[i].tolist(), "segments": bins[i],
                   "name": silo.WALL_NAMES[i]} for i in range(5)],
        "output": {"every": sample_every},
        "notes": notes,
    }
    return Setup(scene, params, state, t_end, sample_every, config, rep, notes)


def thesis_fill(angle: float = 45.0, rate: float = 32.0, variant: str = "verbatim", **kw) -> Setup:
    """Thesis §4.3.1: α ∈ {15, 45, 60}°, Q ∈ {32, 172} ml/s, D = 0.08 m, 7,500 particles,
    0–130 s (other values are allowed; the thesis's are the defaults of the sweep)."""
    return silo_fill(angle, rate, variant=variant, **kw)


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
    bed_report: dict | None = None

    def make_bed(self, progress: bool = True, log=print):
        """The settled, colour-banded bed at t = 0 (from the cache when it is there)."""
        if self.bed_state is not None:
            return self.bed_state
        from silojax.dem import runner
        from silojax.silo import bed

        path = Path(self.bed_path)
        band = self.bed_config["band"]

        def banded(st):  # (band 0: a scene file's own layers)
            return st.replace(layer=jnp.asarray(bed.colour_bands(st.position, st.active, band))) if band > 0 else st

        if self.settle_time == 0:  # a scene file's bed as given (e.g. read from a settled run)
            st = banded(self.state)
            self.bed_report = {"t_settle": 0.0, "rms_speed": bed.rms_speed(st), "settled": False,
                               "wall_time_s": 0.0, "steps": 0}
        elif path.exists():
            st, meta = bed.load(path, self.state)
            self.bed_report = meta["bed"]["settle"]
            if log:
                log(f"bed: {path} (settled in {self.bed_report['t_settle']:.3g} s simulated)")
        else:
            if log:
                log(f"bed: settling {int(np.sum(np.asarray(self.state.active)))} discs in the closed silo "
                    f"(at most {self.settle_time:g} s), to be cached in {path}")
            st, rep = bed.settle(self.scene, self.params_closed, self.state, t_max=self.settle_time,
                                 progress=progress, log=log, sample_every=self.sample_every)
            st = banded(st)
            top = float(np.max(np.where(np.asarray(st.active), np.asarray(st.position[:, 1] + st.radius), -np.inf)))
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
        self.bed_state = bed.restart(runner.fit_neighbor_list(self.scene, st))
        return self.bed_state

    def until(self):
        """Ends a discharge when the silo is empty or nothing has left for ``arch_window``
        seconds while discs remain in the hopper (an arch, or dead zones: ``flow.find_arch``
        tells which)."""
        h = float(self.config["silo"]["hopper_height"])
        window = self.arch_window

        def stop(st):
            act = np.asarray(st.active)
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


def silo_discharge(
    angle: float = 30.0,
    mode: str = "varied",
    *,
    outlet: float = 0.06,
    width: float = 0.4,
    height: float = 1.2,
    n: int = 7500,
    t_end: float = 100.0,
    variant: str = "verbatim",
    dt="auto",
    integrator: str | None = None,
    sample_every: float | None = None,
    radii=TABLE_4_1_RADII,
    fractions=TABLE_4_1_FRACTIONS,
    thickness: float = 7.5e-3,
    dtype: str = "float64",
    seed: int = 0,
    skin: float = 1.5e-3,
    band: float = silo.BAND,
    reentry_height: float = 0.05,
    outlet_interval: float = 1e-4,
    outlet_tries: int = 4,
    settle_time: float = 3.0,
    arch_window: float = 1.0,
    wall_segments: tuple = (10, 10, 10),
    bed_cache=None,
    neighbor: str = "auto",
    laws=None,
) -> DischargeSetup:
    """Discharge of a settled bed of ``n`` discs through the outlet D = ``outlet`` (thesis
    §4.3.2; see ``silojax.dem.discharge`` and ``silojax.silo.bed``). ``mode`` varied: what leaves is
    gone; constant: it re-enters through a band ``reentry_height`` high at the top. A
    particle has left when its centre is two largest diameters below the outlet. The bed is
    cached under ``bed_cache`` (default ``results/beds``)."""
    from silojax.dem import discharge
    from silojax.silo import bed

    _check_range("band", band, 0.0, height)
    if mode not in discharge.MODES:
        raise ValueError(f"mode = {mode!r}: allowed {list(discharge.MODES)}")
    _check_range("reentry_height", reentry_height, 0.0, height)
    if 0.0 < outlet < width:  # (outside that, check_geometry names the range)
        try:
            silo.check_discharge_outlet(width, outlet, 2 * max(radii))
        except silo.GeometryError as e:
            raise ValueError(str(e)) from None
    R, species, notes, pp, pw, integrator, dt_used, rep, a, b, bins, sample_every = _silo_common(
        angle, outlet, width, height, n, t_end, sample_every, variant, radii, fractions, seed,
        reentry_height, laws, dt, integrator, thickness, wall_segments)
    top = 1.5 * height
    pos = bed.lattice_in_silo(R, width, height, angle, outlet, a, b, top=top)
    y_cut = discharge.default_y_cut(max(radii))
    every = stability.steps_per(outlet_interval, dt_used)
    scene, park = engine.make_scene(
        n, dt_used, radius=R, positions=pos, wall_a=a, wall_b=b, wall_bins=bins, neighbor=neighbor,
        skin=skin, domain=((0.0, y_cut - 4 * max(radii)), (width, top)), integrator=integrator,
        dtype=dtype, thickness=thickness, outlet_every=every, outlet_tries=outlet_tries)
    from silojax.dem.model import real_dtype

    lower, upper = (0.0, height - reentry_height), (width, height)
    op = discharge.make_params(mode, y_cut, lower, upper, dtype=real_dtype(scene))
    closed = engine.make_params(scene, pp, pw, (0.0, -9.81), a, b, outlet_params=op, wall_on=[True] * 5)
    params = closed.replace(wall_on=jnp.asarray([True, True, False, True, True]))
    state = engine.init_state(scene, params, pos, radius=R, density=SOYBEAN_DENSITY, species=species,
                              park=park, inlet_seed=seed, neighbor_slots=10)
    h = silo.hopper_height(width, angle, outlet)
    # (numbers as floats: the hash of 30 and of 30.0 must be the same bed)
    bed_config = {"n": n, "seed": seed, "silo": [float(v) for v in (width, height, angle, outlet)],
                  "radii": list(radii),
                  "fractions": list(fractions), "thickness": thickness, "variant": variant,
                  "contact": materials.scene_table(pp), "wall_contact": materials.scene_table(pw), "dt": dt_used,
                  "integrator": integrator, "dtype": dtype, "band": band, "v_settle": bed.V_SETTLE,
                  "lattice_gap": bed.LATTICE_GAP, "skin": skin}
    cache = Path(bed_cache) if bed_cache is not None else Path("results") / "beds"
    bed_path = cache / f"bed_a{angle:g}_D{outlet:g}_n{n}_{variant}_{bed.key(bed_config)}.h5"
    config = {
        "preset": "silo-discharge", "variant": variant, "mode": mode,
        "silo": {"width": width, "height": height, "angle": angle, "outlet": outlet, "gate": False,
                 "hopper_height": h},
        "discharge": discharge.record(mode, y_cut, lower, upper, n, arch_window),
        "scene": {"t_end": t_end, "dt_used": dt_used, "integrator": integrator, "dtype": dtype,
                  "thickness": thickness, "density": SOYBEAN_DENSITY},
        "contact": materials.scene_table(pp), "wall_contact": materials.scene_table(pw),
        "walls": [{"start": a[i].tolist(), "end": b[i].tolist(), "segments": bins[i],
                   "name": silo.WALL_NAMES[i]} for i in range(5)],
        "output": {"every": sample_every},
        "notes": notes,
    }
    return DischargeSetup(scene, params, state, t_end, sample_every, config, rep, notes,
                          params_closed=closed, bed_path=str(bed_path), bed_config=bed_config,
                          settle_time=settle_time, arch_window=arch_window)


def thesis_discharge(angle: float = 30.0, mode: str = "varied", outlet: float = 0.06,
                     variant: str = "verbatim", **kw) -> DischargeSetup:
    """Thesis §4.3.2: α ∈ {15, 30, 45, 60}° (varied) and {30, 45, 60}° (constant), D = 0.06 m
    (0.04 m at 15° for the arch), 7,500 particles, 0–100 s."""
    return silo_discharge(angle, mode, outlet=outlet, variant=variant, **kw)


PRESETS = {
    "thesis-fill": {
        "build": thesis_fill,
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
        "build": thesis_discharge,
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


def _builders(name: str) -> tuple:
    """The silo builder preset ``name`` passes its keywords on to, and its own build function."""
    return (silo_fill if name == "thesis-fill" else silo_discharge, PRESETS[name]["build"])


def keywords(name: str) -> set[str]:
    """The keywords preset ``name``'s build function takes (its own and those it passes on)."""
    import inspect

    return {k for fn in _builders(name) for k, p in inspect.signature(fn).parameters.items()
            if p.kind is not inspect.Parameter.VAR_KEYWORD}


def defaults(name: str) -> dict:
    """Each command-line option's default for preset ``name``, read from the signatures of its
    build function and of the silo builder it calls (``every`` is ``sample_every``)."""
    import inspect

    out = {}
    for fn in _builders(name):  # the preset's own defaults win
        for k, p in inspect.signature(fn).parameters.items():
            if p.default is not inspect.Parameter.empty:
                out[k] = p.default
    out["every"] = out.pop("sample_every", None)
    if out["every"] is None:
        out["every"] = SAMPLE_EVERY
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
