"""The DEM step and how a run is built (docs/model.md), by the names callers use.

engine.py holds no code of its own: each concept lives in a module named for what it
models, and engine gives their public names one place to be imported from.

- ``forces``: the contact laws applied to pairs and walls, the wall joints, ``ForceAux``
  and ``DEMDynamics`` (force, and the implicit dashpot's solve);
- ``implicit``: that solve, (M + Δt C) u = rhs by block-Jacobi-preconditioned CG;
- ``observe``: the wall bins' force sums (``wall_sums``), ``energies``, ``pair_contacts``;
- ``step``: ``make_step`` and the in-run checks;
- ``assemble``: ``make_run`` and its parts, the initial-overlap check.

A run is built by ``make_run(discs, laws, dt, walls=...)`` -> (scene, params, state)
(``assemble``), and stepped by the pure functions ``make_step(scene)`` returns (``step``, whose
docstring lists them with the equations they step).
"""
from __future__ import annotations

from silojax.dem.assemble import (
    MAX_INITIAL_OVERLAP,
    InitialOverlapError,
    check_initial_overlaps,
    init_state,
    initial_overlaps,
    make_params,
    make_run,
    make_scene,
    near_overflowed,
    with_near_walls,
)
from silojax.dem.forces import (
    DEMDynamics,
    ForceAux,
    pair_terms,
    wall_contacts,
    wall_joints,
    wall_terms,
)
from silojax.dem.observe import energies, pair_contacts, wall_sums
from silojax.dem.step import StepFunctions, kinetic_energy_per_particle, make_step

__all__ = [
    "MAX_INITIAL_OVERLAP", "DEMDynamics", "ForceAux", "InitialOverlapError", "StepFunctions",
    "check_initial_overlaps", "energies", "init_state", "initial_overlaps", "kinetic_energy_per_particle",
    "make_params", "make_run", "make_scene", "make_step", "near_overflowed", "pair_contacts", "pair_terms",
    "wall_contacts", "wall_joints", "wall_sums", "wall_terms", "with_near_walls",
]
