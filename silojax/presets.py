"""Ready-made thesis scenes (``silojax presets``; ``silojax run thesis-fill --angle 45 ...``).

``thesis-fill`` (thesis §4.3.1, SPEC §5): the SPEC §1 silo (W = 0.4 m, H = 1.2 m, gate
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

import json
import math
from dataclasses import dataclass

import numpy as np

from . import engine, inlet, materials, silo, stability
from .scenes import SOYBEAN_DENSITY, TABLE_4_1_FRACTIONS, TABLE_4_1_RADII

THESIS_DT = 5.2711e-6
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


@dataclass
class PresetSetup:
    """What a preset builds; ``run`` as ``SceneSetup.run``."""

    scene: object
    params: object
    state: object
    t_end: float
    sample_every: float
    config: dict
    report: dict
    notes: list

    def run(self, out=None, **kw):
        from . import runner

        kw.setdefault("chunk_steps", 2000)
        return runner.run(self.scene, self.params, self.state, self.t_end,
                          sample_every=self.sample_every, out=out,
                          scene_json=json.dumps(self.config), **kw)


def _check_range(name, v, lo, hi, open_lo=True):
    ok = (lo < v if open_lo else lo <= v) and v <= hi
    if not (isinstance(v, (int, float)) and math.isfinite(v) and ok):
        br = "(" if open_lo else "["
        raise ValueError(f"{name} = {v!r}: allowed {br}{lo}, {hi}]")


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
    sample_every: float = 0.2,  # the thesis input file: 5 samples per second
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
) -> PresetSetup:
    """A silo filled from empty at Q = ``rate`` ml/s (see the module docstring).

    ``n`` is the number of particles the inlet inserts (its queue), in the size mix
    ``radii``/``fractions``; it stops when they are all in or at ``inlet_stop`` (s). The band spans ``band_width`` (default: the whole silo width)
    centred, ``band_height`` below the top. ``dt`` "auto" takes the guard's Δt (velocity
    Verlet) or the thesis's Δt (verbatim), snapped to divide ``sample_every``.
    """
    _check_range("rate", rate, 0.0, 1e6)
    _check_range("t_end", t_end, 0.0, 1e7)
    _check_range("sample_every", sample_every, 0.0, t_end)
    if not (isinstance(n, int) and n >= 1):
        raise ValueError(f"n = {n!r}: allowed integers >= 1")
    if variant not in VARIANTS:
        raise ValueError(f"variant = {variant!r}: allowed {list(VARIANTS)}")
    R, species = inlet.size_mix(n, radii, fractions, seed)
    try:
        silo.check_geometry(width, height, angle, outlet, max_diameter=2 * max(radii))
        silo.check_capacity(width, height - band_height, angle, outlet, R)
    except silo.GeometryError as e:
        raise ValueError(str(e)) from None
    notes = []
    pp, pw = laws if laws is not None else contact_laws(variant)
    masses = np.unique(np.round(SOYBEAN_DENSITY * np.pi * np.asarray(radii) ** 2 * thickness, 15))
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
    dt_used = rep["dt"]
    k = math.ceil(sample_every / dt_used - 1e-9)
    dt_used = sample_every / k
    rep = stability.stability_report(integrator, dt_used, pp, pw, masses)
    stability.check(rep)
    a, b = silo.silo_walls(width, height, angle, outlet)
    a, b = np.asarray(a, float), np.asarray(b, float)
    bins = silo.wall_bins(*wall_segments)  # (vertical, hopper, gate)
    bw = width if band_width is None else band_width
    _check_range("band_width", bw, 0.0, width)
    _check_range("band_height", band_height, 0.0, height)
    lower = (0.5 * (width - bw), height - band_height)
    upper = (0.5 * (width + bw), height)
    every = max(1, int(round(inlet_interval / dt_used)))
    band = inlet.check_band(rate, lower, upper, inlet_velocity, (0.0, -9.81), R, thickness,
                            mode=blocked, interval=every * dt_used, tries=inlet_tries)
    centre = np.tile([[0.5 * width, height - 0.5 * band_height]], (n, 1))
    scene, park = engine.make_scene(
        n, dt_used, radius=R, positions=centre, wall_a=a, wall_b=b, wall_bins=bins,
        neighbor=neighbor, skin=skin, domain=((0.0, 0.0), (width, height)), integrator=integrator,
        dtype=dtype, thickness=thickness, inlet_every=every, inlet_tries=inlet_tries,
        inlet_blocked=blocked)
    from .model import real_dtype

    ip = inlet.make_params(rate, lower, upper, inlet_velocity, t_stop=inlet_stop, dtype=real_dtype(scene))
    params = engine.make_params(scene, pp, pw, (0.0, -9.81), a, b, ip)
    state = engine.init_state(scene, params, centre, radius=R, density=SOYBEAN_DENSITY,
                              active=np.zeros(n, bool), species=species, park=park,
                              inlet_seed=seed, neighbor_slots=10)
    fill_time = n * float(np.mean(np.pi * R**2 * thickness)) / (rate * 1e-6) if rate > 0 else math.inf
    config = {
        "preset": "silo-fill", "variant": variant,
        "silo": {"width": width, "height": height, "angle": angle, "outlet": outlet, "gate": True},
        "inlet": {"rate_ml_s": rate, "lower": list(lower), "upper": list(upper),
                  "velocity": list(inlet_velocity), "count": n, "t_stop": inlet_stop, "seed": seed, "blocked": blocked,
                  "band_fill_fraction": band["fill_fraction"], "time_to_insert_all": fill_time},
        "scene": {"t_end": t_end, "dt_used": dt_used, "integrator": integrator, "dtype": dtype,
                  "thickness": thickness},
        "contact": _law_dict(pp), "wall_contact": _law_dict(pw),
        "walls": [{"start": a[i].tolist(), "end": b[i].tolist(), "segments": bins[i],
                   "name": silo.WALL_NAMES[i]} for i in range(5)],
        "output": {"every": sample_every},
        "notes": notes,
    }
    return PresetSetup(scene, params, state, t_end, sample_every, config, rep, notes)


def _law_dict(law) -> dict:
    d = {"kn": float(law.kn), "kt": float(law.kt), "friction": float(law.mu), "model": law.model}
    d["damping_ratio" if law.damping_is_ratio else "damping"] = float(law.damping)
    return d


def thesis_fill(angle: float = 45.0, rate: float = 32.0, variant: str = "verbatim", **kw) -> PresetSetup:
    """Thesis §4.3.1: α ∈ {15, 45, 60}°, Q ∈ {32, 172} ml/s, D = 0.08 m, 7,500 particles,
    0–130 s (other values are allowed; the thesis's are the defaults of the sweep)."""
    return silo_fill(angle, rate, variant=variant, **kw)


PRESETS = {
    "thesis-fill": {
        "build": thesis_fill,
        "summary": "thesis §4.3.1: fill the 0.4 m x 1.2 m silo (gate closed, D = 0.08 m) with 7,500 "
                   "soybeans at Q ml/s; wall pressure on 10 segments per hopper wall and gate",
        "options": {"angle": "bottom angle from the horizontal, degrees (thesis: 15, 45, 60)",
                    "rate": "inlet rate Q, ml/s of solid (thesis: 32, 172)",
                    "variant": "verbatim (Table 4.1 as printed, implicit dashpot, dt 5.27e-6 s) | "
                               "fast (k/10, restitution 0.3, velocity Verlet)",
                    "outlet": "outlet (gate) width D, m (0.08)",
                    "n": "particles to insert (7500)", "t_end": "end time, s (130)",
                    "every": "output interval, s (0.2, as the thesis)"},
    },
}


def describe() -> str:
    lines = []
    for name, p in PRESETS.items():
        lines.append(f"{name}: {p['summary']}")
        for k, v in p["options"].items():
            lines.append(f"    --{k.replace('_', '-'):10s} {v}")
    return "\n".join(lines)
