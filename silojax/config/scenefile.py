"""Scene files in TOML (README "Scene files"): parsing, validation, set-up.

Every key is checked: an unknown key, a wrong type or a value out of range is a
``SceneError`` that names the key, the value and what is allowed.
"""
from __future__ import annotations

import csv
import json
import math
import tomllib
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from silojax.dem import integrate, materials, neighbors
from silojax.dem.model import CG_ITERATIONS, CG_ITERATIONS_RANGE, THICKNESS, Discs, Walls, distinct_masses
from silojax.dem.setup import Setup
from silojax.silo import geometry as silo_geometry


class SceneError(ValueError):
    pass


INF = math.inf
# key: (kind, lo, hi, default). kind: num, int, str:<choices>, bool, vec2, vecN, any
_SCENE = {
    "t_end": ("num", 0.0, INF, None),
    "dt": ("dt", 0.0, INF, "auto"),
    "gravity": ("vec2", -INF, INF, [0.0, -9.81]),
    "thickness": ("num", 0.0, INF, THICKNESS),
    "integrator": ("str", integrate.INTEGRATORS, None, "velocity-verlet"),
    "dtype": ("str", ("float64", "float32"), None, "float64"),
    "max_overlap": ("num", 0.0, 1.0, 0.5),
    "allow_overlap": ("bool", None, None, False),  # start with overlaps > engine.MAX_INITIAL_OVERLAP
    "limit_damping": ("bool", None, None, False),
    "cg_iterations": ("int", *CG_ITERATIONS_RANGE, CG_ITERATIONS),
    "name": ("any", None, None, "scene"),
}
_CONTACT = {
    "model": ("str", materials.TANGENTIAL_MODELS, None, "cundall-strack"),
    "kn": ("num", 0.0, INF, None),
    "kt": ("num0", 0.0, INF, None),
    "friction": ("num0", 0.0, INF, 0.0),
    "damping": ("num0", 0.0, INF, None),
    "damping_ratio": ("num0", 0.0, INF, None),
    "restitution": ("num", 0.0, 1.0, None),
    "damping_t": ("num0", 0.0, INF, 0.0),
}
_WALL = {"start": ("vec2", -INF, INF, None), "end": ("vec2", -INF, INF, None),
         "segments": ("int", 1, 10000, 1), "name": ("any", None, None, "")}
_PARTICLE = {"position": ("vec2", -INF, INF, None), "velocity": ("vec2", -INF, INF, [0.0, 0.0]),
             "angular_velocity": ("num_any", -INF, INF, 0.0), "radius": ("num", 0.0, INF, None),
             "density": ("num", 0.0, INF, None), "species": ("int", 0, 1 << 30, 0),
             "layer": ("int", 0, 1 << 30, 0)}
_NEIGHBORS = {"strategy": ("str", neighbors.STRATEGIES, None, "auto"),
              "skin": ("num", 0.0, INF, 1e-3), "capacity_multiplier": ("num", 1.0, 10.0, 1.5)}
_OUTPUT = {"every": ("num", 0.0, INF, None), "particles": ("bool", None, None, True), "contacts": ("bool", None, None, False),
           "chunk_steps": ("int", 1, 10**9, 4000), "checkpoint": ("path", None, None, None)}
_BLOCK = {"lower": ("vec2", -INF, INF, None), "upper": ("vec2", -INF, INF, None),
          "radius": ("any", None, None, None), "fraction": ("any", None, None, None),
          "density": ("num", 0.0, INF, None), "count": ("int", 1, 10**7, None),
          "velocity": ("vec2", -INF, INF, [0.0, 0.0]), "seed": ("int", 0, 2**31, 0),
          "species": ("int", 0, 1 << 30, None)}
_SILO = {"width": ("num", 0.0, INF, 0.4), "height": ("num", 0.0, INF, 1.2),
         "angle": ("num", 0.0, 90.0, None), "outlet": ("num", 0.0, INF, 0.08),
         "gate": ("bool", None, None, True), "hopper_segments": ("int", 1, 10000, 10),
         "gate_segments": ("int", 1, 10000, 10), "vertical_segments": ("int", 1, 10000, 10)}
_INLET = {"rate": ("num0", 0.0, INF, None), "lower": ("vec2", -INF, INF, None),
          "upper": ("vec2", -INF, INF, None), "velocity": ("vec2", -INF, INF, [0.0, 0.0]),
          "t_start": ("num0", 0.0, INF, 0.0), "t_stop": ("num", 0.0, INF, INF),
          "count": ("int", 1, 10**7, None), "radius": ("any", None, None, None),
          "fraction": ("any", None, None, None), "density": ("num", 0.0, INF, None),
          "seed": ("int", 0, 2**31, 0), "blocked": ("str", ("throttle", "stop"), None, "throttle"),
          "interval": ("num", 0.0, INF, 1e-4), "tries": ("int", 1, 1000, 8)}
_OUTLET = {"mode": ("str", ("varied", "constant"), None, "varied"),
           "depth": ("num", 0.0, INF, None), "reentry_height": ("num", 0.0, INF, 0.05),
           "settle": ("num0", 0.0, INF, 3.0), "bands": ("num0", 0.0, INF, silo_geometry.BAND),
           "arch_window": ("num0", 0.0, INF, 1.0), "interval": ("num", 0.0, INF, 1e-4),
           "tries": ("int", 1, 1000, 4), "bed_cache": ("path", None, None, "results/beds")}
_AIR = {"inflow": ("num", 0.0, INF, 0.1092), "density": ("num", 0.0, INF, 1.184),
        "viscosity": ("num", 0.0, INF, 1.965e-5), "field": ("str", ("stokes", "navier-stokes"), None, "stokes"),
        "h": ("num", 0.0, INF, 0.02), "grid": ("num", 0.0, INF, 0.005)}
_TOP = {"scene", "contact", "wall_contact", "walls", "silo", "particles", "particles_file", "particle_blocks",
        "neighbors", "output", "inlet", "outlet", "air"}


def size_mix_config(key: str, c: dict) -> tuple[list[float], list[float]]:
    """``radius`` (a number or a list) and ``fraction`` (one weight per radius, default
    equal) of a particle block or an inlet, validated: (radii, fractions)."""
    num = lambda v: isinstance(v, (int, float)) and not isinstance(v, bool)  # noqa: E731
    radii = c["radius"] if isinstance(c["radius"], list) else [c["radius"]]
    if not radii or not all(num(r) and r > 0 for r in radii):
        raise SceneError(f"{key}.radius = {c['radius']!r}: must be a positive number or a list of them")
    frac = c["fraction"] if c["fraction"] is not None else [1.0 / len(radii)] * len(radii)
    if (not isinstance(frac, list) or len(frac) != len(radii)
            or not all(num(f) and f >= 0 for f in frac) or sum(frac) <= 0):
        raise SceneError(f"{key}.fraction = {c['fraction']!r}: must be {len(radii)} non-negative numbers")
    return radii, frac


def block_particles(i: int, c: dict) -> list[dict]:
    """``[[particle_blocks]]``: ``count`` discs on a square lattice in the box lower..upper,
    filled row by row from the bottom, radii drawn from ``radius`` (a number or a list)
    with probabilities ``fraction``; lattice pitch 2·r_max·1.02 so none overlap."""
    key = f"particle_blocks[{i}]"
    for k in ("lower", "upper", "radius", "density", "count"):
        if c[k] is None:
            raise SceneError(f"{key}.{k} is missing")
    lo, hi = c["lower"], c["upper"]
    if not (lo[0] < hi[0] and lo[1] < hi[1]):
        raise SceneError(f"{key}: lower = {lo} must be below and left of upper = {hi}")
    radii, frac = size_mix_config(key, c)
    from silojax.silo.scenes import lattice_discs

    try:
        pos, R, kind, layer = lattice_discs(c["count"], c["lower"], c["upper"], radii, frac, c["seed"])
    except ValueError as e:
        raise SceneError(f"{key}: {e}") from None
    return [{"position": [float(pos[j, 0]), float(pos[j, 1])], "velocity": c["velocity"],
             "angular_velocity": 0.0, "radius": float(R[j]), "density": c["density"],
             "species": int(kind[j] if c["species"] is None else c["species"]), "layer": int(layer[j])}
            for j in range(c["count"])]


def _check(section: str, table: dict, schema: dict) -> dict:
    if not isinstance(table, dict):
        raise SceneError(f"[{section}] must be a table, got {table!r}")
    for k in table:
        if k not in schema:
            import difflib

            near = difflib.get_close_matches(k, list(schema), n=1)
            hint = f" — did you mean '{section}.{near[0]}'?" if near else ""
            raise SceneError(f"unknown key '{section}.{k}' (= {table[k]!r}){hint}; allowed keys: "
                             f"{', '.join(sorted(schema))}")
    out = {}
    for k, (kind, lo, hi, default) in schema.items():
        key = f"{section}.{k}"
        if k not in table:
            out[k] = default
            continue
        v = table[k]
        if kind in ("num", "num0", "num_any", "dt"):
            if kind == "dt" and v == "auto":
                out[k] = v
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise SceneError(f"{key} = {v!r}: must be a finite number"
                                 + (' or "auto"' if kind == "dt" else ""))
            ok = (lo <= v <= hi) if kind in ("num0", "num_any") else (lo < v <= hi)
            if kind == "num" and k == "restitution":
                ok = 0.0 < v <= 1.0
            if not ok:
                rng = f"[{lo}, {hi}]" if kind in ("num0", "num_any") else f"({lo}, {hi}]"
                raise SceneError(f"{key} = {v!r} is out of range; allowed {rng}"
                                 + (' or "auto" (the stability guard picks it)' if kind == "dt" else ""))
            out[k] = float(v)
        elif kind == "int":
            if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
                raise SceneError(f"{key} = {v!r}: must be an integer in [{lo}, {hi}]")
            out[k] = v
        elif kind == "bool":
            if not isinstance(v, bool):
                raise SceneError(f"{key} = {v!r}: must be true or false")
            out[k] = v
        elif kind == "str":
            if v not in lo:
                raise SceneError(f"{key} = {v!r}: allowed values {list(lo)}")
            out[k] = v
        elif kind == "vec2":
            if (not isinstance(v, list) or len(v) != 2
                    or not all(isinstance(c, (int, float)) and not isinstance(c, bool) and math.isfinite(c)
                               for c in v)):
                raise SceneError(f"{key} = {v!r}: must be a list of two finite numbers [x, y]")
            out[k] = [float(c) for c in v]
        elif kind == "path":
            if not isinstance(v, str) or not v:
                raise SceneError(f"{key} = {v!r}: must be a file path (a string)")
            out[k] = v
        else:
            out[k] = v
    return out


_DAMPING_KEYS = ("damping", "damping_ratio", "restitution")


def _law(section: str, raw: dict | None, *, required: bool, base: dict | None = None) -> dict:
    """A contact law's table, checked. With ``base`` (``[wall_contact]`` over ``[contact]``),
    a key the table leaves out is ``base``'s; the damping is one choice, so a table that gives
    any of damping | damping_ratio | restitution takes none of ``base``'s."""
    if raw is None:
        if required:
            raise SceneError(f"[{section}] is missing; it needs at least kn")
        return None
    c = _check(section, raw, _CONTACT)
    if base is not None:
        own_damping = any(k in raw for k in _DAMPING_KEYS)
        c = {k: (v if k in raw or (k in _DAMPING_KEYS and own_damping) else base[k]) for k, v in c.items()}
    if c["kn"] is None:
        raise SceneError(f"{section}.kn is missing: normal stiffness in N/m, allowed (0, inf)")
    given = [k for k in _DAMPING_KEYS if c[k] is not None]
    if len(given) > 1:
        raise SceneError(f"[{section}] gives {given}: give only one of damping | damping_ratio | restitution")
    return c


def _make_law(c: dict):
    return materials.make_law(c["kn"], c["kt"], c["friction"], damping=c["damping"],
                              damping_ratio=c["damping_ratio"], restitution=c["restitution"],
                              damping_t=c["damping_t"], model=c["model"])


def read_particles_file(path: Path) -> list[dict]:
    """CSV with header x,y[,vx,vy,omega],radius,density[,species,layer], or HDF5 with
    datasets position [N,2], radius [N], density [N] (optional velocity, angular_velocity)."""
    if not path.exists():
        raise SceneError(f"particles_file = '{path}': file not found")
    if path.suffix in (".h5", ".hdf5"):
        import h5py

        with h5py.File(path, "r") as f:
            for k in ("position", "radius", "density"):
                if k not in f:
                    raise SceneError(f"particles_file '{path}': dataset '{k}' missing "
                                     "(needs position [N,2], radius [N], density [N])")
            pos = f["position"][...]
            n = len(pos)
            for k in ("radius", "density", "velocity", "angular_velocity", "species", "layer"):
                if k in f and len(f[k]) != n:
                    raise SceneError(f"particles_file '{path}': dataset '{k}' has {len(f[k])} rows, "
                                     f"position has {n}")
            get = lambda k, d: f[k][...] if k in f else np.broadcast_to(d, (n,) + np.shape(d))  # noqa: E731
            vel, om = get("velocity", [0.0, 0.0]), get("angular_velocity", 0.0)
            rad, rho = get("radius", np.nan), get("density", np.nan)
            sp, ly = get("species", 0), get("layer", 0)
        return [{"position": list(map(float, pos[i])), "velocity": list(map(float, vel[i])),
                 "angular_velocity": float(om[i]), "radius": float(rad[i]), "density": float(rho[i]),
                 "species": int(sp[i]), "layer": int(ly[i])} for i in range(n)]
    columns = "x,y[,vx,vy,omega],radius,density[,species,layer]"
    rows = []
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        header = [h.strip() for h in (reader.fieldnames or [])]
        missing = [k for k in ("x", "y", "radius", "density") if k not in header]
        if missing:
            raise SceneError(f"particles_file '{path}', line 1: the header {','.join(header) or '(empty)'} "
                             f"lacks column{'s' if len(missing) > 1 else ''} {', '.join(missing)}; "
                             f"the header names the columns {columns}")
        unknown = [k for k in header if k not in ("x", "y", "vx", "vy", "omega", "radius", "density",
                                                   "species", "layer")]
        if unknown:
            raise SceneError(f"particles_file '{path}', line 1: unknown column{'s' if len(unknown) > 1 else ''} "
                             f"{', '.join(unknown)}; allowed {columns}")
        reader.fieldnames = header
        for r in reader:
            line = reader.line_num

            def num(key, kind=float, default=None):
                v = (r.get(key) or "").strip()
                if not v:
                    if default is None:
                        raise SceneError(f"particles_file '{path}', line {line}: column {key} is empty")
                    return default
                try:
                    return kind(v)
                except ValueError:
                    raise SceneError(f"particles_file '{path}', line {line}, column {key}: '{v}' is not "
                                     f"{'an integer' if kind is int else 'a number'}") from None

            rows.append({"position": [num("x"), num("y")], "velocity": [num("vx", default=0.0), num("vy", default=0.0)],
                         "angular_velocity": num("omega", default=0.0), "radius": num("radius"),
                         "density": num("density"), "species": num("species", int, 0), "layer": num("layer", int, 0)})
    return rows


def silo_walls_config(c: dict) -> dict:
    """``[silo]``: the walls of the thesis's silo (``silojax.silo.geometry.silo_walls``), appended to ``[[walls]]``."""
    from silojax.silo import geometry as silo

    if c["angle"] is None:
        raise SceneError("silo.angle is missing: bottom angle from the horizontal in degrees, allowed (0, 90)")
    try:
        silo.check_geometry(c["width"], c["height"], c["angle"], c["outlet"])
    except silo.GeometryError as e:
        raise SceneError(str(e)) from None
    a, b = silo.silo_walls(c["width"], c["height"], c["angle"], c["outlet"])
    bins = silo.wall_bins(c["vertical_segments"], c["hopper_segments"], c["gate_segments"])
    walls = [{"start": [float(v) for v in a[k]], "end": [float(v) for v in b[k]], "segments": bins[k],
              "name": silo.WALL_NAMES[k]} for k in range(5) if c["gate"] or k != 2]
    return dict(c, walls=walls)


SceneSetup = Setup  # (the name earlier code used)


def parse(raw: dict, base: Path = Path(".")) -> dict:
    """Validate a scene dict (from TOML) and fill defaults; returns the normalised config."""
    for k in raw:
        if k not in _TOP:
            raise SceneError(f"unknown top-level key '{k}'; allowed: {', '.join(sorted(_TOP))}")
    cfg = {"scene": _check("scene", raw.get("scene", {}), _SCENE)}
    if cfg["scene"]["t_end"] is None:
        raise SceneError("scene.t_end is missing: end time in s, allowed (0, inf)")
    cfg["contact"] = _law("contact", raw.get("contact"), required=True)
    cfg["wall_contact"] = _law("wall_contact", raw.get("wall_contact"), required=False,
                               base=cfg["contact"]) or cfg["contact"]
    walls = raw.get("walls", [])
    if not isinstance(walls, list):
        raise SceneError("walls must be an array of tables: [[walls]] start = [x, y], end = [x, y]")
    cfg["walls"] = []
    for i, w in enumerate(walls):
        c = _check(f"walls[{i}]", w, _WALL)
        if c["start"] is None or c["end"] is None:
            raise SceneError(f"walls[{i}] needs start = [x, y] and end = [x, y]")
        if c["start"] == c["end"]:
            raise SceneError(f"walls[{i}]: start = end = {c['start']}: a wall needs length > 0")
        cfg["walls"].append(c)
    if "silo" in raw:
        cfg["silo"] = silo_walls_config(_check("silo", raw["silo"], _SILO))
        cfg["walls"] += cfg["silo"]["walls"]
    if "outlet" in raw:
        cfg["outlet"] = _outlet_config(_check("outlet", raw["outlet"], _OUTLET), cfg.get("silo"), "inlet" in raw)
    if "air" in raw:
        if "silo" not in raw:
            raise SceneError("[air] needs a [silo]: the air field is computed in the silo's geometry")
        cfg["air"] = _check("air", raw["air"], _AIR)
    parts = raw.get("particles", [])
    if "particles_file" in raw:
        if not isinstance(raw["particles_file"], str):
            raise SceneError(f"particles_file = {raw['particles_file']!r}: must be a file path (a string)")
        if parts:
            raise SceneError("give either [[particles]] or particles_file, not both")
        pf = Path(raw["particles_file"])
        parts = read_particles_file(pf if pf.is_absolute() else base / pf)
    blocks = raw.get("particle_blocks", [])
    if not isinstance(blocks, list):
        raise SceneError("particle_blocks must be an array of tables: [[particle_blocks]]")
    parts = list(parts)
    for i, b in enumerate(blocks):
        parts += block_particles(i, _check(f"particle_blocks[{i}]", b, _BLOCK))
    if "inlet" in raw:
        cfg["inlet"] = _inlet_config(_check("inlet", raw["inlet"], _INLET))
    if not isinstance(parts, list) or (not parts and "inlet" not in cfg):
        raise SceneError("no particles: give [[particles]] tables, particles_file or an [inlet]")
    cfg["particles"] = []
    for i, p in enumerate(parts):
        c = _check(f"particles[{i}]", p, _PARTICLE)
        for k in ("position", "radius", "density"):
            if c[k] is None or (isinstance(c[k], float) and math.isnan(c[k])):
                raise SceneError(f"particles[{i}].{k} is missing")
        cfg["particles"].append(c)
    cfg["neighbors"] = _check("neighbors", raw.get("neighbors", {}), _NEIGHBORS)
    cfg["output"] = _check("output", raw.get("output", {}), _OUTPUT)
    t_end = cfg["scene"]["t_end"]
    if cfg["output"]["every"] is None:
        cfg["output"]["every"] = t_end / 100
    if cfg["output"]["every"] > t_end:
        raise SceneError(f"output.every = {cfg['output']['every']} is longer than scene.t_end = {t_end}; "
                         f"allowed (0, {t_end}]")
    if cfg["output"]["contacts"] and not cfg["output"]["particles"]:
        raise SceneError("output.contacts = true with output.particles = false: a contact is a line between "
                         "two particles' positions, so it needs particles = true")
    return cfg


def _inlet_config(c: dict) -> dict:
    """``[inlet]``: Q ml/s through the band lower..upper; ``count`` discs of ``radius`` (a
    number or a list, with ``fraction``) queued after the listed particles."""
    for k in ("rate", "lower", "upper", "count", "radius", "density"):
        if c[k] is None:
            raise SceneError(f"inlet.{k} is missing")
    if not (c["lower"][0] < c["upper"][0] and c["lower"][1] < c["upper"][1]):
        raise SceneError(f"inlet: lower = {c['lower']} must be below and left of upper = {c['upper']}")
    if not c["t_stop"] > c["t_start"]:
        raise SceneError(f"inlet.t_stop = {c['t_stop']} must be after inlet.t_start = {c['t_start']}")
    radii, frac = size_mix_config("inlet", c)
    return dict(c, radius=[float(r) for r in radii], fraction=[float(f) for f in frac])


def _outlet_config(c: dict, silo_cfg: dict | None, has_inlet: bool) -> dict:
    """``[outlet]``: a discharge of the ``[silo]``. The bed (the listed particles) settles
    with the gate closed for up to ``settle`` s (0: it starts as given), is coloured in
    horizontal bands ``bands`` m high (0: the particles' own layers) and cached in
    ``bed_cache``; at t = 0 the gate opens. A disc whose centre falls ``depth`` m below the
    outlet (default two largest diameters) has left; in ``constant`` mode it re-enters
    through a band ``reentry_height`` m high across the top of the silo."""
    if silo_cfg is None:
        raise SceneError("[outlet] needs a [silo]: the outlet is the gap the silo's gate closes")
    if not silo_cfg["gate"]:
        raise SceneError("[outlet] opens the silo's gate at t = 0, after the bed has settled on it: "
                         "remove silo.gate = false")
    if has_inlet:
        raise SceneError("a scene with both an [inlet] and an [outlet] is not supported: fill with [inlet], "
                         "or discharge a bed with [outlet]")
    if not c["reentry_height"] < silo_cfg["height"]:
        raise SceneError(f"outlet.reentry_height = {c['reentry_height']!r} m: allowed (0, silo.height = "
                         f"{silo_cfg['height']:g})")
    return c


def _discharge(cfg: dict, pos, R, n_active: int, dt: float):
    """(scene keywords, the outlet's (mode, y_cut, lower, upper), the gate's wall index) of an ``[outlet]``."""
    from silojax.dem import discharge, stability
    from silojax.dem.model import OutletBlocks
    from silojax.silo import geometry as silo

    oc, g = cfg["outlet"], cfg["silo"]
    rmax = float(np.max(R))
    try:
        silo.check_discharge_outlet(g["width"], g["outlet"], 2 * rmax)
    except silo.GeometryError as e:
        raise SceneError(str(e)) from None
    y_cut = discharge.default_y_cut(rmax) if oc["depth"] is None else -oc["depth"]
    lower, upper = (0.0, g["height"] - oc["reentry_height"]), (g["width"], g["height"])
    top = max(g["height"], float(np.max(pos[:n_active, 1] + R[:n_active])) if n_active else 0.0)
    kw = dict(outlet_blocks=OutletBlocks(stability.steps_per(oc["interval"], dt), oc["tries"]),
              domain=((0.0, y_cut - 4 * rmax), (g["width"], top)))
    gate = [w["name"] for w in cfg["walls"]].index(silo.WALL_NAMES[2])
    return kw, (oc["mode"], y_cut, lower, upper), gate


def setup(cfg: dict) -> Setup:
    """Scene, params and initial state from a normalised config (``parse``)."""
    from silojax.dem import engine, inlet, stability
    from silojax.dem.model import InletBlocks

    sc = cfg["scene"]
    P = list(cfg["particles"])
    ic = cfg.get("inlet")
    n_active = len(P)
    if ic is not None:  # the inlet's queue: parked slots after the listed particles
        Rq, sq = inlet.size_mix(ic["count"], ic["radius"], ic["fraction"], ic["seed"])
        centre = [0.5 * (ic["lower"][0] + ic["upper"][0]), 0.5 * (ic["lower"][1] + ic["upper"][1])]
        P += [{"position": centre, "velocity": [0.0, 0.0], "angular_velocity": 0.0, "radius": float(r),
               "density": ic["density"], "species": int(k), "layer": 0} for r, k in zip(Rq, sq)]
    n = len(P)
    pos = np.array([p["position"] for p in P])
    R = np.array([p["radius"] for p in P])
    rho = np.array([p["density"] for p in P])
    walls = cfg["walls"]
    bounds = Walls(np.array([w["start"] for w in walls]).reshape(-1, 2), np.array([w["end"] for w in walls]).reshape(-1, 2),
                   tuple(w["segments"] for w in walls))
    pp, pw = _make_law(cfg["contact"]), _make_law(cfg["wall_contact"])
    masses = distinct_masses(rho, R, sc["thickness"])
    rep = stability.stability_report(sc["integrator"], sc["dt"], pp, pw, masses,
                                     has_walls=len(walls) > 0, has_pairs=n > 1)
    dt = rep["dt"]
    if sc["dt"] == "auto":  # a whole number of steps per output interval
        every = cfg["output"]["every"]
        dt = stability.snap_dt(dt, every)
        rep["dt"] = dt
    nb = cfg["neighbors"]
    inlet_kw = {}
    if ic is not None:
        every = stability.steps_per(ic["interval"], dt)
        inlet_kw = dict(inlet_blocks=InletBlocks(every, ic["tries"], ic["blocked"]))
        try:
            band = inlet.check_band(ic["rate"], ic["lower"], ic["upper"], ic["velocity"], sc["gravity"],
                                    R[n_active:], sc["thickness"], mode=ic["blocked"],
                                    interval=every * dt, tries=ic["tries"])
        except inlet.InletError as e:
            raise SceneError(str(e)) from None
        cfg["inlet"]["estimate"] = band
    outlet_kw, op, gate = _discharge(cfg, pos, R, n_active, dt) if "outlet" in cfg else ({}, None, None)
    # (the inlet's and the outlet's numbers are made in float64; make_run casts them to the scene's type)
    ip = None
    if ic is not None:
        ip = inlet.make_params(ic["rate"], ic["lower"], ic["upper"], ic["velocity"], ic["t_start"], ic["t_stop"])
    if op is not None:
        from silojax.dem import discharge

        op = discharge.make_params(*op)
    if "silo" in cfg:  # a closed silo: every particle starts inside its walls
        from silojax.silo import geometry as silo

        g = cfg["silo"]
        out = silo.first_outside(g["width"], g["angle"], g["outlet"], pos[:n_active], gate=g["gate"])
        if out is not None:
            i, wall = out
            raise SceneError(f"particle {i} at ({pos[i][0]:.4g}, {pos[i][1]:.4g}) m is outside the silo, beyond "
                             f"its {wall} wall; the silo spans x in [0, {g['width']:g}] m above the hopper "
                             "walls and the gate (move it, or the silo)")
    notes = []
    if "silo" not in cfg and n_active:
        notes += _outside_walls(cfg["walls"], pos[:n_active])
    air_field = None
    if "air" in cfg:
        from silojax.fluid import background

        a, g = cfg["air"], cfg["silo"]
        air_field, info = background.silo_field(g["width"], g["height"], g["angle"], g["outlet"],
                                                inflow=a["inflow"], density=a["density"],
                                                viscosity=a["viscosity"], kind=a["field"], h=a["h"],
                                                grid=a["grid"])
        cfg["air"]["computed"] = info
    discs = Discs(pos, R, rho, velocity=np.array([p["velocity"] for p in P]),
                  omega=np.array([p["angular_velocity"] for p in P]), active=np.arange(n) < n_active,
                  species=np.array([p["species"] for p in P]), layer=np.array([p["layer"] for p in P]))
    scene_kw = dict(neighbor=nb["strategy"], skin=nb["skin"], capacity_multiplier=nb["capacity_multiplier"],
                    integrator=sc["integrator"], limit_damping=sc["limit_damping"], cg_iterations=sc["cg_iterations"],
                    max_overlap=sc["max_overlap"], thickness=sc["thickness"], dtype=sc["dtype"], **inlet_kw,
                    **outlet_kw)
    try:
        scene, params, state = engine.make_run(
            discs, (pp, pw), dt, walls=bounds, gravity=sc["gravity"], inlet=ip, outlet=op, air=air_field,
            seed=ic["seed"] if ic else 0, neighbor_slots=10 if ic else 0, allow_overlap=sc["allow_overlap"], **scene_kw)
    except engine.InitialOverlapError as e:
        raise SceneError(str(e)) from None
    cfg = json.loads(json.dumps(cfg))
    cfg["scene"]["dt_used"] = dt
    if op is not None:
        return _discharge_setup(cfg, scene, params, state, gate, rep)
    return Setup(scene, params, state, sc["t_end"], cfg["output"]["every"], cfg, rep, notes, _run_options(cfg))


def _outside_walls(walls: list, pos: np.ndarray) -> list:
    """Particles that start outside the region the ``[[walls]]`` enclose, where they form one
    chain in file order (each wall starting where the one before ends). A closed chain: a
    SceneError naming the first such particle and the wall nearest it. An open one (a bin, open
    at the top): closed by the line joining its two free ends, and a note for the particles
    outside it and below that line (beside the bin: they fall past it); particles above the
    line may be meant to rain in. Walls that form no chain are not checked."""
    from silojax.core import geometry
    from silojax.core.geometry import inside_polygon

    if not walls:
        return []
    a = np.array([w["start"] for w in walls], float)
    b = np.array([w["end"] for w in walls], float)
    if len(walls) > 1 and not np.allclose(b[:-1], a[1:], atol=1e-9):
        return []
    poly = np.concatenate([a, b[-1:]])
    closed = np.allclose(b[-1], a[0], atol=1e-9)
    out = ~inside_polygon(pos, poly[:-1] if closed else poly)
    if not closed:
        ends = np.array([a[0], b[-1]])[np.argsort([a[0, 0], b[-1, 0]])]
        out &= pos[:, 1] < np.interp(pos[:, 0], ends[:, 0], ends[:, 1])
    if not out.any():
        return []
    i = int(np.flatnonzero(out)[0])
    k = int(np.argmin(geometry.wall_distance(pos[i][None], a, b)[0]))
    w = walls[k].get("name") or f"wall {k}"
    where = f"particle {i} at ({pos[i][0]:.4g}, {pos[i][1]:.4g}) m is outside the walls, beyond '{w}'"
    if closed:
        raise SceneError(f"{where} (the [[walls]] close around the scene; move it inside)")
    return [f"{where} and below the open side, so it falls past the walls "
            f"({int(out.sum())} such particle{'s' if out.sum() > 1 else ''}); move it inside if that is not meant"]


def _discharge_setup(cfg: dict, scene, params, state, gate: int, rep: dict):
    """A scene file with an ``[outlet]`` as the discharge presets' ``DischargeSetup``: its
    bed settled (gate closed: ``params_closed``) and cached, then discharged (gate open)."""
    import jax.numpy as jnp

    from silojax.dem import discharge
    from silojax.silo import bed
    from silojax.silo import geometry as silo
    from silojax.silo.presets import DischargeSetup

    oc, g = cfg["outlet"], cfg["silo"]
    g["hopper_height"] = float(silo.hopper_height(g["width"], g["angle"], g["outlet"]))
    closed = params.replace(wall_on=jnp.ones(scene.n_walls, bool))
    params = params.replace(wall_on=jnp.arange(scene.n_walls) != gate)
    op = params.outlet
    cfg["discharge"] = discharge.record(oc["mode"], op.y_cut, op.lower, op.upper, np.sum(np.asarray(state.particles.active)),
                                        oc["arch_window"])
    # everything that shapes the settled bed, and nothing that does not (the mode, t_end)
    bed_config = {k: v for k, v in cfg.items() if k not in ("outlet", "discharge", "scene", "output")}
    bed_config.update(scene={k: v for k, v in cfg["scene"].items() if k not in ("t_end", "name")},
                      every=cfg["output"]["every"], settle=oc["settle"], band=oc["bands"],
                      v_settle=bed.V_SETTLE)
    name = cfg["scene"]["name"] if isinstance(cfg["scene"]["name"], str) else "scene"
    path = Path(oc["bed_cache"]) / f"bed_{name}_{bed.key(bed_config)}.h5"
    return DischargeSetup(scene, params, state, cfg["scene"]["t_end"], cfg["output"]["every"], cfg, rep, [],
                          _run_options(cfg), bed_path=str(path), params_closed=closed, bed_config=bed_config,
                          settle_time=oc["settle"], arch_window=oc["arch_window"])


def _run_options(cfg: dict) -> dict:
    """The ``runner.run`` keywords a scene file's ``[output]`` sets."""
    return {k: cfg["output"][k] for k in ("chunk_steps", "particles", "contacts", "checkpoint")}


BUNDLED = Path(__file__).parents[1] / "scenes"


def bundled(name: str) -> Path | None:
    """The bundled scene file ``silojax/scenes/NAME[.toml]``, or None."""
    p = BUNDLED / (name if name.endswith(".toml") else name + ".toml")
    try:
        return p if p.exists() else None
    except OSError:  # a name too long to be a file's
        return None


def read_toml(path: Path | str, what: str = "scene file") -> dict:
    """A TOML file as a dict; SceneError when it is missing or not valid TOML."""
    path = Path(path)
    try:
        found = path.exists()
    except OSError as e:  # a name too long to be a path
        raise SceneError(f"{what} '{path}': {e.strerror}") from None
    if not found:
        raise SceneError(f"{what} '{path}' not found")
    try:
        return tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise SceneError(f"{path}: not valid TOML: {e}") from None


def override(raw: dict, assignments: Iterable[str]) -> dict:
    """``raw`` (a scene dict) with ``section.key=value`` assignments applied, the value read
    as a TOML value (``0.2``, ``"auto"``, ``[0.0, -9.81]``, ``true``; a bare word is a
    string). Checked afterwards like the file itself (``parse``)."""
    raw = {k: (dict(v) if isinstance(v, dict) else v) for k, v in raw.items()}
    for a in assignments:
        key, sep, text = a.partition("=")
        section, dot, name = key.strip().partition(".")
        if not sep or not dot or not section or not name or "." in name:
            raise SceneError(f"--set {a!r}: expected SECTION.KEY=VALUE, e.g. scene.t_end=0.2 or contact.kn=2e4")
        try:
            value = tomllib.loads(f"v = {text.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            value = text.strip()
        table = raw.setdefault(section, {})
        if not isinstance(table, dict):
            raise SceneError(f"--set {a!r}: '{section}' is not a table of the scene file")
        table[name] = value
    return raw


def load_scene(path: Path | str, overrides: Iterable[str] = ()) -> Setup:
    """Read, validate and set up a TOML scene file; ``overrides``: ``section.key=value``
    strings applied first (``override``)."""
    path = Path(path)
    return setup(parse(override(read_toml(path), overrides), base=path.parent))
