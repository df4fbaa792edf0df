"""A fixed air field in the silo and the drag it puts on DEM particles (``[air]`` in a DEM
scene).

One-way coupling: the air field is computed once, without the particles, on a gmsh mesh of
the silo (``kind="stokes"``, or ``"navier-stokes"`` marched to a steady state by backward
Euler), with the inflow through the top and the outlet open, then tabulated on a regular
grid (zero outside the silo) so the DEM step reads it by bilinear interpolation.

The field is a ``silojax.core.drag.AirField``; ``silojax.core.drag`` is the drag law the DEM
step applies. Both live in ``core``, so the air model and the DEM share that record and law
and import nothing of each other.
"""
from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from silojax.core.drag import AirField


def silo_field(width: float = 0.4, height: float = 1.2, angle: float = 45.0, outlet: float = 0.06, *,
               inflow: float = 0.1092, density: float = 1.184, viscosity: float = 1.965e-5, kind: str = "stokes",
               h: float = 0.02, grid: float = 0.005, steps: int = 40, dt: float = 0.05,
               tol: float = 1e-6) -> tuple[AirField, dict]:
    """The air field of an empty silo on a grid of spacing ``grid``; returns (field, info).
    ``kind="navier-stokes"`` marches backward Euler (Δt = ``dt``) from the Stokes flow for
    up to ``steps`` steps, until the relative change per step is below ``tol``, and warns
    if it does not settle (at the thesis's Re ≈ 2,600 the outlet jet need not be steady)."""
    from silojax.fluid import coupled
    from silojax.fluid import mesh as fmesh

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
