"""Taylor–Hood P2–P1 Stokes (silojax.fluid, issue 6 first part) against exact solutions."""
import math

import jax
import numpy as np
import pytest

from silojax.fluid import taylor_hood as th

L, H, MU, U = 0.2, 0.05, 1.965e-5, 0.1092  # air (SPEC §6), the thesis's inflow speed


def _poiseuille(mesh, outlet_free: bool, mu=MU):
    x, y = mesh.nodes[:, 0], mesh.nodes[:, 1]
    on = np.isclose(x, 0) | np.isclose(y, 0) | np.isclose(y, H)
    if not outlet_free:
        on |= np.isclose(x, L)
    bd = np.flatnonzero(on)
    u = 6 * U * y * (H - y) / H**2  # mean speed U
    vals = np.stack([u[bd], 0 * bd], 1)
    xv, yv = x[:mesh.n_vertices], y[:mesh.n_vertices]
    fix = None if outlet_free else int(np.flatnonzero(np.isclose(xv, L) & np.isclose(yv, 0))[0])
    v, p = th.solve_stokes(mesh, mu, bd, vals, p_fix_node=fix)
    return v, p, u, xv


@pytest.mark.parametrize("outlet_free", [False, True])
def test_plane_poiseuille_is_exact(outlet_free):
    """u = 6U y(H−y)/H², p = 12 μ U (L − x)/H² lie in P2–P1: reproduced to round-off, with the
    outlet given or traction-free (μ ∂v/∂n − p n = 0, which sets p = 0 there)."""
    mesh = th.rectangle(L, H, 6, 3)
    v, p, u, xv = _poiseuille(mesh, outlet_free)
    assert np.max(np.abs(np.asarray(v[:, 0]) - u)) < 1e-12 * U
    assert np.max(np.abs(np.asarray(v[:, 1]))) < 1e-12 * U
    G = 12 * MU * U / H**2
    np.testing.assert_allclose(np.asarray(p), G * (L - xv), atol=1e-10 * G * L)
    assert float(th.divergence_l2(mesh, v)) < 1e-12 * U


def test_pressure_drop_is_differentiable_in_viscosity():
    """d Δp / dμ through the solve equals 12 U L / H² (Δp is linear in μ)."""
    mesh = th.rectangle(L, H, 4, 2)
    xv, yv = mesh.nodes[:mesh.n_vertices, 0], mesh.nodes[:mesh.n_vertices, 1]
    i0 = int(np.flatnonzero(np.isclose(xv, 0) & np.isclose(yv, 0))[0])
    drop = jax.grad(lambda mu: _poiseuille(mesh, True, mu)[1][i0])
    assert float(drop(MU)) == pytest.approx(12 * U * L / H**2, rel=1e-9)


def _manufactured(n):
    """ψ = sin²(πx) sin²(πy) on the unit square (v = curl ψ, zero on the boundary),
    p = cos(πx) cos(πy), μ = 1: f = −Δv + ∇p."""
    mesh = th.rectangle(1.0, 1.0, n, n)
    x, y = mesh.nodes[:, 0], mesh.nodes[:, 1]
    pi = math.pi
    u = 0.5 * pi * (1 - np.cos(2 * pi * x)) * np.sin(2 * pi * y)
    w = -0.5 * pi * (1 - np.cos(2 * pi * y)) * np.sin(2 * pi * x)
    lap_u = 2 * pi**3 * np.sin(2 * pi * y) * (2 * np.cos(2 * pi * x) - 1)
    lap_w = -2 * pi**3 * np.sin(2 * pi * x) * (2 * np.cos(2 * pi * y) - 1)
    f = np.stack([-lap_u - pi * np.sin(pi * x) * np.cos(pi * y),
                  -lap_w - pi * np.cos(pi * x) * np.sin(pi * y)], 1)
    bd = np.flatnonzero(np.isclose(x, 0) | np.isclose(x, 1) | np.isclose(y, 0) | np.isclose(y, 1))
    v, _ = th.solve_stokes(mesh, 1.0, bd, np.zeros((len(bd), 2)), body_force=f, p_fix_node=0)
    err = np.max(np.hypot(np.asarray(v[:, 0]) - u, np.asarray(v[:, 1]) - w))
    return err, float(th.divergence_l2(mesh, v))


def test_manufactured_solution_converges_at_third_order():
    """Nodal velocity error of a smooth flow falls as h³ (P2), and div v with it."""
    (e1, d1), (e2, d2) = _manufactured(6), _manufactured(12)
    rate = math.log2(e1 / e2)
    assert rate > 2.5, (e1, e2, rate)
    assert d2 < d1
