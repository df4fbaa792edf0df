"""Taylor–Hood P2–P1 finite elements for incompressible flow (SPEC §6; issue 6, first part).

Steady Stokes, Oseen (backward-Euler) steps and steady Navier–Stokes by Picard iterations;
see ``solve_oseen``.

Why Taylor–Hood: quadratic velocity with linear pressure is inf-sup stable without any
stabilisation term (so no tuning parameter enters the gradients), and it reproduces
quadratic velocity / linear pressure fields exactly — plane Poiseuille flow is in its space.

Steady Stokes in Ω (velocity v in m/s, pressure p in Pa, viscosity μ in Pa·s):
    −μ Δv + ∇p = f,   div v = 0,
weak form (gradient form of the viscous term): find (v, p) with
    μ ∫ ∇v : ∇w − ∫ p div w = ∫ f · w,    ∫ q div v = 0     for all (w, q),
v given on the Dirichlet boundary, and on the rest μ ∂v/∂n − p n = 0 (natural).
With velocity given everywhere, p is fixed at one node (it is defined up to a constant).

Meshes are arrays: ``nodes`` [M, 2] (m) holding the vertices first and then the edge
midpoints, ``tri`` [T, 6] node indices (three vertices counter-clockwise, then the midpoints
of edges 0–1, 1–2, 2–0), ``n_vertices`` (the pressure nodes are nodes[:n_vertices]).
Everything is jnp, so the solution is differentiable in μ, f and the boundary values.
"""
from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np

# Strang–Fix / Dunavant 6-point rule, exact for degree 4 on the reference triangle (area ½)
_QA, _QB = 0.445948490915965, 0.091576213509771
QUAD_POINTS = np.array([[_QA, _QA], [1 - 2 * _QA, _QA], [_QA, 1 - 2 * _QA],
                        [_QB, _QB], [1 - 2 * _QB, _QB], [_QB, 1 - 2 * _QB]])
QUAD_WEIGHTS = 0.5 * np.array([0.223381589678011] * 3 + [0.109951743655322] * 3)


def p2_basis(xi, eta):
    """P2 shape functions [6] and their reference gradients [6, 2] at (ξ, η)."""
    l1, l2, l3 = 1.0 - xi - eta, xi, eta
    phi = np.array([l1 * (2 * l1 - 1), l2 * (2 * l2 - 1), l3 * (2 * l3 - 1),
                    4 * l1 * l2, 4 * l2 * l3, 4 * l3 * l1])
    dl = np.array([[-1.0, -1.0], [1.0, 0.0], [0.0, 1.0]])  # ∇λ_i in (ξ, η)
    g = np.array([(4 * l1 - 1) * dl[0], (4 * l2 - 1) * dl[1], (4 * l3 - 1) * dl[2],
                  4 * (l1 * dl[1] + l2 * dl[0]), 4 * (l2 * dl[2] + l3 * dl[1]),
                  4 * (l3 * dl[0] + l1 * dl[2])])
    return phi, g


def p1_basis(xi, eta):
    return np.array([1.0 - xi - eta, xi, eta])


_P2 = [p2_basis(*q) for q in QUAD_POINTS]
PHI2 = np.array([b[0] for b in _P2])      # [Q, 6]
DPHI2 = np.array([b[1] for b in _P2])     # [Q, 6, 2]
PHI1 = np.array([p1_basis(*q) for q in QUAD_POINTS])  # [Q, 3]


@dataclass(frozen=True)
class Mesh:
    nodes: np.ndarray   # [M, 2] m: vertices, then edge midpoints
    tri: np.ndarray     # [T, 6]
    n_vertices: int


def rectangle(length: float, height: float, nx: int, ny: int) -> Mesh:
    """Structured P2 mesh of [0, L] × [0, H]: nx × ny squares, two triangles each."""
    if nx < 1 or ny < 1 or not (length > 0 and height > 0):
        raise ValueError(f"rectangle: length = {length}, height = {height} (> 0), nx = {nx}, ny = {ny} (>= 1)")
    fx, fy = 2 * nx + 1, 2 * ny + 1  # the fine grid holds vertices and midpoints

    def fine(i, j):
        return j * fx + i

    verts = [fine(2 * i, 2 * j) for j in range(ny + 1) for i in range(nx + 1)]
    order = {f: k for k, f in enumerate(verts)}
    for f in range(fx * fy):
        if f not in order:
            order[f] = len(order)
    tri = []
    for j in range(ny):
        for i in range(nx):
            a, b, c, d = (2 * i, 2 * j), (2 * i + 2, 2 * j), (2 * i + 2, 2 * j + 2), (2 * i, 2 * j + 2)
            for v0, v1, v2 in ((a, b, c), (a, c, d)):
                mids = [((p[0] + q[0]) // 2, (p[1] + q[1]) // 2) for p, q in ((v0, v1), (v1, v2), (v2, v0))]
                tri.append([order[fine(*v)] for v in (v0, v1, v2, *mids)])
    xy = np.zeros((fx * fy, 2))
    for f, k in order.items():
        i, j = f % fx, f // fx
        xy[k] = (length * i / (fx - 1), height * j / (fy - 1))
    return Mesh(xy, np.array(tri, dtype=np.int32), len(verts))


def _geometry(nodes, tri):
    """Jacobians: inverse transposes [T, 2, 2] and |det J| [T] of the affine element maps."""
    x = nodes[tri[:, :3]]                      # [T, 3, 2]
    J = jnp.stack([x[:, 1] - x[:, 0], x[:, 2] - x[:, 0]], axis=2)  # columns ∂x/∂ξ, ∂x/∂η
    det = J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0]
    inv = jnp.stack([jnp.stack([J[:, 1, 1], -J[:, 0, 1]], 1),
                     jnp.stack([-J[:, 1, 0], J[:, 0, 0]], 1)], 1) / det[:, None, None]
    return inv, jnp.abs(det)


def _quadrature(mesh: Mesh):
    """Physical P2 gradients at the quadrature points [T, Q, 6, 2] and the quadrature
    weights times |det J| [T, Q] (m²)."""
    inv, det = _geometry(jnp.asarray(mesh.nodes), np.asarray(mesh.tri))
    return jnp.einsum("qnk,tkd->tqnd", DPHI2, inv), det[:, None] * QUAD_WEIGHTS[None, :]


def _assemble(mesh: Mesh, Ke):
    """Global [M, M] matrix from element matrices Ke [T, 6, 6] over the P2 nodes."""
    tri = np.asarray(mesh.tri)
    M = len(mesh.nodes)
    return jnp.zeros((M, M)).at[tri[:, :, None], tri[:, None, :]].add(Ke)


def viscous_matrix(mesh: Mesh, mu):
    """K_ij = μ ∫ ∇φ_i · ∇φ_j [M, M], for one velocity component (N·s/m)."""
    grad, w = _quadrature(mesh)
    return _assemble(mesh, mu * jnp.einsum("tq,tqnd,tqmd->tnm", w, grad, grad))


def divergence_matrix(mesh: Mesh):
    """B_qj = −∫ q div φ_j [n_vertices, 2M] (u_x dofs, then u_y) (m)."""
    grad, w = _quadrature(mesh)
    tri = np.asarray(mesh.tri)
    M = len(mesh.nodes)
    D = -jnp.einsum("tq,qa,tqnd->tadn", w, PHI1, grad)          # [T, 3, 2, 6]
    B = jnp.zeros((mesh.n_vertices, 2 * M))
    for d in range(2):
        B = B.at[tri[:, :3, None], tri[:, None, :] + d * M].add(D[:, :, d, :])
    return B


def mass_matrix(mesh: Mesh):
    """M_ij = ∫ φ_i φ_j [M, M] (m²)."""
    _, w = _quadrature(mesh)
    return _assemble(mesh, jnp.einsum("tq,qn,qm->tnm", w, PHI2, PHI2))


def convection_matrix(mesh: Mesh, rho, w):
    """C_ij = ∫ ρ (w·∇φ_j) φ_i for a P2 advecting field w [M, 2] (kg/s)."""
    grad, wt = _quadrature(mesh)
    wq = jnp.einsum("qn,tnd->tqd", PHI2, jnp.asarray(w)[np.asarray(mesh.tri)])  # w at the quadrature points
    return _assemble(mesh, rho * jnp.einsum("tq,qi,tqd,tqjd->tij", wt, PHI2, wq, grad))


def eliminate(S, rhs, dofs, values):
    """Impose u[dofs] = values on S u = rhs, keeping S symmetric where it was: the known
    columns move to the right-hand side, their rows and columns become the identity."""
    rhs = rhs - S[:, dofs] @ values
    S = S.at[dofs, :].set(0.0).at[:, dofs].set(0.0).at[dofs, dofs].set(1.0)
    return S, rhs.at[dofs].set(values)


def _static_matrices(mesh: Mesh, mu):
    """What no velocity changes: (viscous K, divergence B, mass)."""
    return viscous_matrix(mesh, mu), divergence_matrix(mesh), mass_matrix(mesh)


def _solve(mesh: Mesh, static, rho, w, dirichlet_nodes, dirichlet_values, dt, v_old, body_force, p_fix_node):
    M, P = len(mesh.nodes), mesh.n_vertices
    K, B, Mass = static
    f = jnp.zeros((M, 2)) if body_force is None else Mass @ jnp.asarray(body_force)
    if w is not None:
        K = K + convection_matrix(mesh, rho, w)
    if dt is not None:
        K = K + (rho / dt) * Mass
        f = f + (rho / dt) * (Mass @ jnp.asarray(v_old))
    Z = jnp.zeros((M, M))
    S = jnp.block([[K, Z, B[:, :M].T], [Z, K, B[:, M:].T], [B, jnp.zeros((P, P))]])
    rhs = jnp.concatenate([f[:, 0], f[:, 1], jnp.zeros(P)])
    dn = np.asarray(dirichlet_nodes)
    dv = jnp.asarray(dirichlet_values)
    S, rhs = eliminate(S, rhs, np.concatenate([dn, dn + M]), jnp.concatenate([dv[:, 0], dv[:, 1]]))
    if p_fix_node is not None:
        S, rhs = eliminate(S, rhs, np.array([2 * M + int(p_fix_node)]), jnp.zeros(1))
    sol = jnp.linalg.solve(S, rhs)
    return jnp.stack([sol[:M], sol[M:2 * M]], 1), sol[2 * M:]


def solve_stokes(mesh: Mesh, mu, dirichlet_nodes, dirichlet_values, body_force=None, p_fix_node=None):
    """Steady Stokes: velocity [M, 2] (m/s) and vertex pressure [n_vertices] (Pa).

    ``dirichlet_nodes`` [K] with ``dirichlet_values`` [K, 2]; the other boundary nodes are
    traction-free (μ ∂v/∂n − p n = 0). ``p_fix_node``: a vertex where p = 0, needed when the
    velocity is given on the whole boundary. ``body_force`` [M, 2] N/m³ at the nodes
    (interpolated in P2)."""
    return _solve(mesh, _static_matrices(mesh, mu), 0.0, None, dirichlet_nodes, dirichlet_values,
                  None, None, body_force, p_fix_node)


def solve_oseen(mesh: Mesh, mu, rho, w, dirichlet_nodes, dirichlet_values, *, dt=None, v_old=None,
                body_force=None, p_fix_node=None):
    """One linear solve of
        ρ (v − v_old)/Δt + ρ (w·∇) v − μ Δv + ∇p = f,  div v = 0
    (the Δt term only when ``dt`` is given; the convection only when ``w`` is given): a
    backward-Euler step with the convecting velocity w taken from the last step (Oseen), or
    one Picard iteration of steady Navier–Stokes. Returns (v [M, 2], p [n_vertices])."""
    return _solve(mesh, _static_matrices(mesh, mu), rho, w, dirichlet_nodes, dirichlet_values,
                  dt, v_old, body_force, p_fix_node)


def steady_navier_stokes(mesh: Mesh, mu, rho, dirichlet_nodes, dirichlet_values, *, iterations=30,
                         tol=1e-10, p_fix_node=None, body_force=None):
    """Steady Navier–Stokes by Picard (Oseen) iterations from the Stokes solution; returns
    (v, p, iterations used, last relative change). Only the convection is re-assembled."""
    static = _static_matrices(mesh, mu)
    bc = (dirichlet_nodes, dirichlet_values)
    v, p = _solve(mesh, static, rho, None, *bc, None, None, body_force, p_fix_node)
    change = np.inf
    for k in range(1, iterations + 1):
        v_new, p = _solve(mesh, static, rho, v, *bc, None, None, body_force, p_fix_node)
        change = float(jnp.max(jnp.abs(v_new - v)) / jnp.maximum(jnp.max(jnp.abs(v_new)), 1e-300))
        v = v_new
        if change < tol:
            return v, p, k, change
    return v, p, iterations, change


def divergence_l2(mesh: Mesh, v):
    """‖div v‖ in L² over the mesh (1/s · m), from the P2 field v [M, 2]."""
    grad, w = _quadrature(mesh)
    div = jnp.einsum("tqnd,tnd->tq", grad, v[np.asarray(mesh.tri)])
    return jnp.sqrt(jnp.sum(w * div**2))
