"""The implicit normal dashpot's linear solve (docs/model.md; ``integrate``'s
``implicit-dashpot`` scheme calls it through ``forces.DEMDynamics.solve``).

Each step solves (M + Δt C) u = rhs for the translational velocities u (m/s), with the
masses M (kg) and C = Σ η n nᵀ (N s/m) the normal dashpots of the contacts, so that
M + Δt C is symmetric positive definite. ``pcg`` runs conjugate gradients for a fixed
number of iterations (``Scene.cg_iterations``: one traced shape, and ``jax.grad`` goes
through it), preconditioned by the 2×2 per-particle blocks of M + Δt C (``block_jacobi``).
Nothing here knows of contacts: ``DEMDynamics`` gives the operator and its blocks.
"""
from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

from silojax.dem import contact


def block_jacobi(ba: jax.Array, bb: jax.Array, bd: jax.Array) -> Callable[[jax.Array], jax.Array]:
    """The block-Jacobi preconditioner: r [N, 2] -> the inverse of each particle's 2×2 block
    ((a, b), (b, d)) of M + Δt C applied to its row of r."""
    det = ba * bd - bb * bb
    ia, ib, id_ = bd / det, -bb / det, ba / det
    P = lambda r: jnp.stack([ia * r[:, 0] + ib * r[:, 1], ib * r[:, 0] + id_ * r[:, 1]], 1)  # noqa: E731
    return P


def pcg(A: Callable[[jax.Array], jax.Array], P: Callable[[jax.Array], jax.Array], b: jax.Array,
        iterations: int) -> tuple[jax.Array, jax.Array]:
    """(v, residual): A v = b by ``iterations`` steps of CG preconditioned by P, from
    v = P b, and the relative residual ‖r‖/‖b‖ (out of the gradient)."""
    v = P(b)
    r = b - A(v)
    z = P(r)
    p = z
    rz = jnp.sum(r * z)
    # Iterations stop updating once the residual is at round-off: dividing by vanishing
    # p·Ap and r·z would otherwise give NaN gradients through the loop.
    tol = (64 * jnp.finfo(b.dtype).eps) ** 2 * jnp.maximum(rz, jnp.finfo(b.dtype).tiny)

    def body(_: jax.Array,
             c: tuple[jax.Array, jax.Array, jax.Array, jax.Array]) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
        v, r, p, rz = c
        live = rz > tol
        Ap = A(p)
        pAp = jnp.sum(p * Ap)
        live = live & (pAp > 0)
        alpha = jnp.where(live, rz / jnp.where(live, pAp, 1.0), 0.0)
        v = v + alpha * p
        r = r - alpha * Ap
        z = P(r)
        rz_new = jnp.sum(r * z)
        beta = jnp.where(live, rz_new / jnp.where(live, rz, 1.0), 0.0)
        return v, r, jnp.where(live, z + beta * p, p), jnp.where(live, rz_new, rz)

    v, r, _, _ = jax.lax.fori_loop(0, iterations, body, (v, r, p, rz))
    rs, bs = jax.lax.stop_gradient(r), jax.lax.stop_gradient(b)
    res = contact.safe_norm(rs.ravel()) / jnp.maximum(contact.safe_norm(bs.ravel()), 1e-300)
    return v, res
