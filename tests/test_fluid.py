"""Taylor–Hood P2–P1 Stokes (silojax.fluid) against exact solutions."""
import math

import jax
import numpy as np
import pytest

from silojax.fluid import taylor_hood as th

L, H, MU, U = 0.2, 0.05, 1.965e-5, 0.1092  # air (docs/model.md), the thesis's inflow speed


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


def _kovasznay(n, Re=40.0):
    """Kovasznay's exact steady Navier–Stokes flow (1948) on [−0.5, 1] × [−0.5, 1.5], ρ = 1,
    μ = 1/Re: u = 1 − e^{λx} cos 2πy, v = λ/(2π) e^{λx} sin 2πy, λ = Re/2 − √(Re²/4 + 4π²)."""
    lam = Re / 2 - math.sqrt(Re**2 / 4 + 4 * math.pi**2)
    mesh = th.rectangle(1.5, 2.0, n, n)
    X, Y = mesh.nodes[:, 0], mesh.nodes[:, 1]
    x, y = X - 0.5, Y - 0.5
    u = 1 - np.exp(lam * x) * np.cos(2 * math.pi * y)
    v = lam / (2 * math.pi) * np.exp(lam * x) * np.sin(2 * math.pi * y)
    bd = np.flatnonzero(np.isclose(X, 0) | np.isclose(X, 1.5) | np.isclose(Y, 0) | np.isclose(Y, 2.0))
    vel, _, it, change = th.steady_navier_stokes(mesh, 1.0 / Re, 1.0, bd, np.stack([u[bd], v[bd]], 1), p_fix_node=0)
    assert change < 1e-10, (it, change)
    return np.max(np.hypot(np.asarray(vel[:, 0]) - u, np.asarray(vel[:, 1]) - v))


def test_kovasznay_flow_converges():
    """Steady Navier–Stokes (Picard) at Re = 40 against Kovasznay's solution: the nodal error
    falls at about third order (measured 0.166, 0.022, 0.0019 at 4, 8, 16 cells a side)."""
    e4, e8 = _kovasznay(4), _kovasznay(8)
    assert math.log2(e4 / e8) > 2.5 and e8 < 0.03, (e4, e8)


def test_channel_start_up_reaches_poiseuille():
    """Backward-Euler Oseen steps from rest with a parabolic inflow and a traction-free outlet:
    the flow settles on Poiseuille's profile and pressure gradient (convection vanishes there)."""
    rho = 1.184
    mesh = th.rectangle(L, H, 6, 3)
    x, y = mesh.nodes[:, 0], mesh.nodes[:, 1]
    bd = np.flatnonzero(np.isclose(x, 0) | np.isclose(y, 0) | np.isclose(y, H))
    u_ex = 6 * U * y * (H - y) / H**2
    vals = np.stack([u_ex[bd], 0 * bd], 1)
    v = np.zeros((len(x), 2))
    t_visc = rho * H**2 / MU  # viscous time of the channel, ≈ 150 s
    dt = t_visc / 20
    for _ in range(120):
        v, p = th.solve_oseen(mesh, MU, rho, v, bd, vals, dt=dt, v_old=v)
    assert np.max(np.abs(np.asarray(v[:, 0]) - u_ex)) < 1e-6 * U
    G = 12 * MU * U / H**2
    np.testing.assert_allclose(np.asarray(p), G * (L - x[:mesh.n_vertices]), atol=1e-5 * G * L)


def test_mesh_velocity_extends_rigid_and_linear_motion_exactly():
    """ALE mesh velocity (Laplace, P2): a translation of the whole boundary moves every node
    alike, and a linear boundary field (a stretch) is reproduced inside."""
    from silojax.fluid import ale

    mesh = th.rectangle(L, H, 6, 3)
    x, y = mesh.nodes[:, 0], mesh.nodes[:, 1]
    bd = np.flatnonzero(np.isclose(x, 0) | np.isclose(x, L) | np.isclose(y, 0) | np.isclose(y, H))
    psi = np.asarray(ale.mesh_velocity(mesh, bd, np.tile([0.3, -0.1], (len(bd), 1))))
    np.testing.assert_allclose(psi, np.tile([0.3, -0.1], (len(x), 1)), atol=1e-13)
    stretch = np.stack([0.2 * x, -0.5 * y], 1)
    psi = np.asarray(ale.mesh_velocity(mesh, bd, stretch[bd]))
    np.testing.assert_allclose(psi, stretch, atol=1e-13)


def test_moving_a_wall_keeps_elements_valid():
    """Push the middle of the top wall down by a third of the channel: the harmonic mesh
    velocity keeps every element positive, and element_quality shows the distortion."""
    from silojax.fluid import ale

    mesh = th.rectangle(L, H, 8, 4)
    x, y = mesh.nodes[:, 0], mesh.nodes[:, 1]
    bd = np.flatnonzero(np.isclose(x, 0) | np.isclose(x, L) | np.isclose(y, 0) | np.isclose(y, H))
    v_b = np.zeros((len(bd), 2))
    top = np.isclose(y[bd], H)
    v_b[top, 1] = -(H / 3) * np.sin(np.pi * x[bd][top] / L)  # over one second
    q0 = ale.element_quality(mesh)
    moved = ale.move(mesh, ale.mesh_velocity(mesh, bd, v_b), 1.0)
    q1 = ale.element_quality(moved)
    assert np.all(q1 > 0) and q1.min() < q0.min()
    assert np.isclose(moved.nodes[np.argmin(np.abs(x - L / 2) + np.abs(y - H)), 1], 2 * H / 3)
