"""A fixed air field in the silo and the drag it puts on DEM particles (``[air]`` in a DEM
scene; issue 6).

One-way coupling: the air field is computed once, without the particles, on a gmsh mesh of
the silo (``kind="stokes"``, or ``"navier-stokes"`` marched to a steady state by backward
Euler), with the inflow through the top and the outlet open, then tabulated on a regular
grid (zero outside the silo) so the DEM step reads it by bilinear interpolation.

The drag on a disc of radius r and out-of-plane thickness t (a short cylinder in cross
flow, projected area 2 r t) at relative velocity w = u_air − v:

    F = ½ ρ_f C_D(Re) (2 r t) |w| w,    Re = ρ_f |w| 2r / μ,
    C_D = 1 + 10 Re^(−2/3)             (White 1991, cylinders in cross flow, 1 ≲ Re ≲ 2e5)

|w| is smoothed (√(w·w + w_ε²), w_ε = 1e-9 m/s) so the force and its gradient are finite
at w = 0. Everything in ``drag`` is jnp on a pytree, so the inflow speed, the viscosity and
the field itself are traced (vmappable, differentiable).
"""
from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from .._pytree import pytree_dataclass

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


def velocity_at(field: AirField, x):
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


def drag_coefficient(re):
    """C_D of a cylinder in cross flow (White 1991): 1 + 10 Re^(−2/3)."""
    return 1.0 + 10.0 * re ** (-2.0 / 3.0)


def drag(field: AirField, x, v, radius, thickness):
    """Drag [N, 2] (N) on discs at x [N, 2] moving at v [N, 2] (see the module docstring)."""
    w = velocity_at(field, x) - v
    speed = jnp.sqrt(jnp.sum(w * w, axis=1) + W_EPS**2)
    # C_D |w| = |w| + 10 |w|^(1/3) (μ / (ρ 2r))^(2/3): the same law, finite as w → 0
    cd_speed = speed + 10.0 * speed ** (1.0 / 3.0) * (field.viscosity / (field.density * 2.0 * radius)) ** (2.0 / 3.0)
    return (0.5 * field.density * 2.0 * radius * thickness * cd_speed)[:, None] * w


def silo_field(width=0.4, height=1.2, angle=45.0, outlet=0.06, *, inflow=0.1092, density=1.184,
               viscosity=1.965e-5, kind="stokes", h=0.02, grid=0.005, steps=40, dt=0.05,
               tol=1e-6) -> tuple[AirField, dict]:
    """The air field of an empty silo on a grid of spacing ``grid``; returns (field, info).
    ``kind="navier-stokes"`` marches backward Euler (Δt = ``dt``) from the Stokes flow for
    up to ``steps`` steps, until the relative change per step is below ``tol``, and warns
    if it does not settle (at the thesis's Re ≈ 2,600 the outlet jet need not be steady)."""
    from . import coupled
    from . import mesh as fmesh

    if kind not in ("stokes", "navier-stokes"):
        raise ValueError(f"air.field = {kind!r}: allowed 'stokes', 'navier-stokes'")
    for name, v in (("inflow", inflow), ("density", density), ("viscosity", viscosity), ("h", h), ("grid", grid)):
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"air.{name} = {v!r}: allowed (0, inf)")
    dom = fmesh.silo(width, height, angle, outlet, h=h)
    prob = coupled.Problem(dom, np.zeros(0), dt=dt, walls=fmesh.WALLS)
    prm = coupled.AirParams(density=density, viscosity=viscosity, inflow=inflow)
    s = coupled.initial_state(prob, prm)
    v, info = s.v, {"kind": kind, "triangles": dom.n_triangles, "steps": 0, "change": 0.0}
    if kind == "navier-stokes":
        nodes, none = jnp.asarray(dom.mesh.nodes), jnp.zeros((0, 2))
        for k in range(steps):
            v_new, _, _ = coupled.fluid_solve(prob, prm, nodes, v, jnp.zeros_like(v), none, dt)
            change = float(jnp.max(jnp.abs(v_new - v)) / jnp.max(jnp.abs(v_new)))
            v = v_new
            info.update(steps=k + 1, change=change)
            if change < tol:
                break
        else:
            import warnings
            re = density * inflow * width / viscosity
            warnings.warn(f"air field: Navier–Stokes did not settle in {steps} steps of {dt} s (last relative "
                          f"change {info['change']:.2g}; silo Re = {re:.0f} may be unsteady): the field is the "
                          f"flow at t = {steps * dt:g} s", stacklevel=2)
    nx = int(math.ceil(width / grid)) + 1
    ny = int(math.ceil(height / grid)) + 1
    gx, gy = np.meshgrid(np.linspace(0, width, nx), np.linspace(0, height, ny))
    pts = np.stack([gx.ravel(), gy.ravel()], 1)
    from matplotlib.path import Path
    inside = Path(dom.outline).contains_points(pts)
    u = np.zeros((len(pts), 2))
    u[inside] = coupled.sample(dom, v, pts[inside])
    scale = inflow if kind == "stokes" else 1.0
    field = AirField(jnp.zeros(2), jnp.array([width / (nx - 1), height / (ny - 1)]),
                     jnp.asarray(u.reshape(ny, nx, 2) / scale), jnp.asarray(scale), jnp.asarray(density),
                     jnp.asarray(viscosity))
    info["grid"] = [nx, ny]
    return field, info
