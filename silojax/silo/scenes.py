"""Ready-made scenes built from plain numbers (docs/model.md materials).

- ``lattice_discs``: non-overlapping discs on a square lattice in a box, radii drawn from a
  size mix (used by ``[[particle_blocks]]`` in scene files too);
- ``vertical_bin``: a flat-bottomed bin of width W (no hopper) with sensor bins on its
  walls, filled with such discs: the Janssen test, the demo and the step benchmark.
"""
from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from silojax.dem import engine, materials
from silojax.dem.model import THICKNESS, Discs, Walls, distinct_masses

TABLE_4_1_RADII = (0.003, 0.00375)
TABLE_4_1_FRACTIONS = (3500 / 7500, 4000 / 7500)
SOYBEAN_DENSITY = 1033.0


def lattice_discs(count: int, lower: ArrayLike, upper: ArrayLike, radii: ArrayLike = TABLE_4_1_RADII,
                  fractions: ArrayLike | None = None, seed: int = 0,
                  jitter: float = 0.01) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Positions [count, 2], radii, species and layer (row) of discs on a lattice.

    The lattice pitch is 2·r_max·1.02 so no two discs overlap; rows fill from the bottom.
    Raises ValueError naming the room available when ``count`` does not fit.
    """
    radii = list(radii)
    fractions = list(fractions) if fractions is not None else [1.0 / len(radii)] * len(radii)
    lo, hi = np.asarray(lower, float), np.asarray(upper, float)
    pitch = 2.0 * max(radii) * 1.02
    nx, ny = int((hi[0] - lo[0]) // pitch), int((hi[1] - lo[1]) // pitch)
    if nx * ny < count:
        raise ValueError(f"count = {count} discs do not fit in {list(lower)}..{list(upper)} "
                         f"(room for {max(nx * ny, 0)} at pitch {pitch:.4g} m)")
    rng = np.random.default_rng(seed)
    p = np.asarray(fractions, float) / np.sum(fractions)
    species = rng.choice(len(radii), size=count, p=p)
    k = np.arange(count)
    x0 = lo[0] + (hi[0] - lo[0] - nx * pitch) / 2
    xs = x0 + (k % nx + 0.5) * pitch + rng.uniform(-jitter, jitter, count) * pitch
    ys = lo[1] + (k // nx + 0.5) * pitch
    return np.stack([xs, ys], 1), np.asarray(radii)[species], species, k // nx


def vertical_bin(
    n: int,
    width: float = 0.1,
    height: float | None = None,
    *,
    pp: materials.ContactLaw | None = None,
    pw: materials.ContactLaw | None = None,
    dt: float | str = "auto",
    integrator: str = "velocity-verlet",
    neighbor: str = "auto",
    wall_bins: int = 10,
    seed: int = 0,
    skin: float = 1e-3,
    dtype: str = "float64",
    capacity_multiplier: float = 1.5,
    thickness: float = THICKNESS,
) -> tuple[object, object, object]:
    """A bin [0, width] × [0, height] with left, floor and right walls.

    Defaults: Table 4.1 stiffness and friction with damping given as restitution 0.5 (the
    verbatim η is stiff, docs/model.md). Returns (scene, params, state).
    """
    from silojax.dem.stability import stability_report

    table = (materials.make_law(float(t.kn), float(t.kt), float(t.mu), restitution=0.5)
             for t in materials.thesis_table_4_1())
    pp, pw = (given or law for given, law in zip((pp, pw), table))
    pitch = 2.0 * max(TABLE_4_1_RADII) * 1.02
    rows = int(np.ceil(n / int(width // pitch)))
    fill_h = rows * pitch
    height = height or 1.3 * fill_h
    pos, R, species, layer = lattice_discs(n, (0.0, 0.0), (width, fill_h + pitch), seed=seed,
                                           fractions=TABLE_4_1_FRACTIONS)
    walls = Walls.from_segments([((0.0, height), (0.0, 0.0)), ((0.0, 0.0), (width, 0.0)), ((width, 0.0), (width, height))],
                                bins=(wall_bins,) * 3)
    if dt == "auto":
        masses = distinct_masses(SOYBEAN_DENSITY, R, thickness)
        dt = stability_report(integrator, "auto", pp, pw, masses)["dt"]
    return engine.make_run(Discs(pos, R, SOYBEAN_DENSITY, species=species, layer=layer), (pp, pw), dt, walls=walls,
                           neighbor=neighbor, skin=skin, integrator=integrator, dtype=dtype,
                           capacity_multiplier=capacity_multiplier, thickness=thickness)
