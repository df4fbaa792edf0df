"""Mesh motion for the ALE formulation (SPEC §6, thesis 5.19–5.22; issue 6, in progress).

The mesh velocity Ψ (m/s) solves Laplace's equation, ΔΨ = 0 component by component, with
Ψ given on the boundary: the fluid velocity on particle boundaries (Ψ = v = V_q there), zero
on the fixed walls. It is solved on the same P2 space as the velocity, so rigid motions and
any linear boundary field are extended exactly. ``element_quality`` is the measure a remesh
is triggered on.
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from . import taylor_hood as th


def mesh_velocity(mesh: th.Mesh, boundary_nodes, boundary_velocity):
    """Ψ [M, 2] (m/s): the harmonic extension of ``boundary_velocity`` [K, 2] given at
    ``boundary_nodes`` [K]."""
    K, rhs = th.eliminate(th.viscous_matrix(mesh, 1.0), jnp.zeros((len(mesh.nodes), 2)),
                          np.asarray(boundary_nodes), jnp.asarray(boundary_velocity))
    return jnp.linalg.solve(K, rhs)


def move(mesh: th.Mesh, psi, dt: float) -> th.Mesh:
    """The mesh with every node moved by Ψ Δt (midpoints too: elements stay straight-sided
    only if Ψ is linear on each, which the tests check where it matters)."""
    return th.Mesh(np.asarray(mesh.nodes) + dt * np.asarray(psi), mesh.tri, mesh.n_vertices)


def element_quality(mesh: th.Mesh) -> np.ndarray:
    """q = 4√3 A / (a² + b² + c²) per triangle (vertices only): 1 for equilateral, 0 for
    degenerate, negative for an inverted element."""
    x = np.asarray(mesh.nodes)[np.asarray(mesh.tri)[:, :3]]
    e0, e1, e2 = x[:, 1] - x[:, 0], x[:, 2] - x[:, 1], x[:, 0] - x[:, 2]
    area = 0.5 * (e0[:, 0] * (-e2[:, 1]) - e0[:, 1] * (-e2[:, 0]))
    return 4 * np.sqrt(3) * area / (np.sum(e0**2, 1) + np.sum(e1**2, 1) + np.sum(e2**2, 1))
