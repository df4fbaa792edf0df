"""Drag of a fixed, tabulated air field on DEM discs (``[air]`` in a DEM scene).

The field is a regular grid of air velocities (``AirField``), zero outside the silo; the
DEM step reads it by bilinear interpolation. ``silojax.fluid.background`` computes it once
by finite elements (the DEM step imports no finite-element code). The record and the law sit
in ``core`` because both the DEM (``dem.forces``) and the air model use them.

The drag on a disc of radius r and out-of-plane thickness t (a short cylinder in cross flow,
projected area 2 r t) at relative velocity w = u_air − v:

    F = ½ ρ_f C_D(Re) (2 r t) |w| w,    Re = ρ_f |w| 2r / μ,
    C_D = 1 + 10 Re^(−2/3)             (White 1991, cylinders in cross flow, 1 ≲ Re ≲ 2e5)

|w| is smoothed (√(w·w + w_ε²), w_ε = 1e-9 m/s) so the force and its gradient are finite
at w = 0. Everything here is jnp on a pytree, so the inflow speed, the viscosity and the
field itself are traced (vmappable, differentiable).
"""
from __future__ import annotations

import jax.numpy as jnp
from numpy.typing import ArrayLike

from silojax.core.pytree import pytree_dataclass

W_EPS = 1e-9


@pytree_dataclass
class AirField:
    origin: jnp.ndarray      # [2] m, grid point (0, 0)
    spacing: jnp.ndarray     # [2] m
    u: jnp.ndarray           # [ny, nx, 2] m/s per unit ``scale``
    scale: jnp.ndarray       # the inflow speed (m/s) for a Stokes field, which is linear in
                             # it (so d/d inflow is exact); 1 for a Navier–Stokes field
    density: jnp.ndarray     # kg/m³
    viscosity: jnp.ndarray   # Pa·s


def velocity_at(field: AirField, x: jnp.ndarray) -> jnp.ndarray:
    """Bilinear interpolation of the field at points x [N, 2] (zero outside the grid)."""
    g = (x - field.origin) / field.spacing
    ny, nx = field.u.shape[:2]
    i0 = jnp.clip(jnp.floor(g[:, 0]).astype(jnp.int32), 0, nx - 2)
    j0 = jnp.clip(jnp.floor(g[:, 1]).astype(jnp.int32), 0, ny - 2)
    fx = jnp.clip(g[:, 0] - i0, 0.0, 1.0)[:, None]
    fy = jnp.clip(g[:, 1] - j0, 0.0, 1.0)[:, None]
    u = field.u
    v = ((1 - fx) * (1 - fy) * u[j0, i0] + fx * (1 - fy) * u[j0, i0 + 1]
         + (1 - fx) * fy * u[j0 + 1, i0] + fx * fy * u[j0 + 1, i0 + 1])
    inside = (g[:, 0] >= 0) & (g[:, 0] <= nx - 1) & (g[:, 1] >= 0) & (g[:, 1] <= ny - 1)
    return field.scale * jnp.where(inside[:, None], v, 0.0)


def drag_coefficient(re: ArrayLike) -> ArrayLike:
    """C_D of a cylinder in cross flow (White 1991): 1 + 10 Re^(−2/3)."""
    return 1.0 + 10.0 * re ** (-2.0 / 3.0)


def drag(field: AirField, x: jnp.ndarray, v: jnp.ndarray, radius: jnp.ndarray, thickness: float) -> jnp.ndarray:
    """Drag [N, 2] (N) on discs at x [N, 2] moving at v [N, 2] (see the module docstring)."""
    w = velocity_at(field, x) - v
    speed = jnp.sqrt(jnp.sum(w * w, axis=1) + W_EPS**2)
    # C_D |w| = |w| + 10 |w|^(1/3) (μ / (ρ 2r))^(2/3): the same law, finite as w → 0
    cd_speed = speed + 10.0 * speed ** (1.0 / 3.0) * (field.viscosity / (field.density * 2.0 * radius)) ** (2.0 / 3.0)
    return (0.5 * field.density * 2.0 * radius * thickness * cd_speed)[:, None] * w
