"""Integrators and the stability guard (docs/model.md)."""
import math

import jax.numpy as jnp
import numpy as np
import pytest
from conftest import build

from silojax.dem import engine, materials, rollouts, sensors, stability

R, RHO, KN = 0.005, 1000.0, 1e4
M = RHO * math.pi * R**2 * 7.5e-3


def total_energy(scene, params, st):
    e = engine.energies(scene, params, st)
    return float(sum(e.values()))


def test_energy_conserved_undamped_frictionless():
    """A box of bouncing discs, e = 1: total energy (kinetic + gravity + elastic) is constant."""
    rng = np.random.default_rng(0)
    pos = np.array([[0.015 + 0.025 * (i % 4), 0.015 + 0.025 * (i // 4)] for i in range(12)])
    vel = rng.normal(0, 0.3, (12, 2))
    walls = [((0, 0), (0.1, 0)), ((0.1, 0), (0.1, 0.1)), ((0.1, 0.1), (0, 0.1)), ((0, 0.1), (0, 0))]
    law = materials.make_law(KN, model="frictionless", damping=0.0)
    dt = 2e-6
    scene, params, st = build(pos, R, velocity=vel, pp=law, walls=walls, gravity=(0, -9.81), dt=dt)
    e0 = total_energy(scene, params, st)
    es = []
    s = st
    for _ in range(10):
        s = rollouts.rollout(scene, params, s, 5000)
        es.append(total_energy(scene, params, s))
    assert int(s.checks.fail_code) == 0
    drift = np.max(np.abs(np.array(es) - e0)) / e0
    assert drift < 2e-4, drift


def _bounce_error(dt, T, integrator="velocity-verlet"):
    """A disc resting on a floor, started off its equilibrium: contact never opens, so
    y(t) = y_eq − A cos(ω t) exactly (ω² = k/m); error of y(T)."""
    g = 1000.0  # a strong press keeps the contact closed at a well-resolved amplitude
    d_eq = M * g / KN
    A = 0.5 * d_eq
    y0 = R - d_eq - A
    law = materials.make_law(KN, model="frictionless", damping=0.0)
    scene, params, st = build([[0.0, y0]], R, pw=law, walls=[((-1, 0), (1, 0))], gravity=(0, -g),
                              dt=dt, integrator=integrator)
    end = rollouts.rollout(scene, params, st, int(round(T / dt)))
    w = math.sqrt(KN / M)
    return abs(float(end.position[0, 1]) - (R - d_eq - A * math.cos(w * T)))


@pytest.mark.parametrize("integrator,order", [("velocity-verlet", 2), ("implicit-dashpot", 1)])
def test_convergence_order(integrator, order):
    w = math.sqrt(KN / M)
    T = 3.25 * 2 * math.pi / w  # a zero crossing: the error is the phase error itself
    dts = [T / n for n in (600, 1200, 2400, 4800)]
    errs = [_bounce_error(d, T, integrator) for d in dts]
    measured = np.polyfit(np.log(dts), np.log(errs), 1)[0]
    assert measured == pytest.approx(order, abs=0.1), (measured, errs)


def test_momentum_conserved_isolated_cluster():
    """An isolated, overlapping, frictional, damped cluster: Σ m v constant to round-off."""
    rng = np.random.default_rng(3)
    pos = rng.uniform(0, 0.04, (25, 2))
    vel = rng.normal(0, 0.2, (25, 2))
    om = rng.normal(0, 5, 25)
    law = materials.make_law(KN, 0.8 * KN, 0.4, restitution=0.5, damping_t=0.05)
    radius = rng.uniform(0.004, 0.006, 25)
    scene, params, st = build(pos, radius, velocity=vel, omega=om, pp=law, dt=1e-6, max_overlap=1.0,
                              allow_overlap=True)
    p0 = np.sum(np.asarray(st.particles.mass)[:, None] * np.asarray(st.velocity), 0)
    end = rollouts.rollout(scene, params, st, 3000)
    p1 = np.sum(np.asarray(end.particles.mass)[:, None] * np.asarray(end.velocity), 0)
    scale = np.sum(np.asarray(st.particles.mass) * np.linalg.norm(np.asarray(st.velocity), axis=1))
    assert np.max(np.abs(p1 - p0)) < 1e-12 * scale
    assert float(jnp.max(jnp.abs(end.velocity - st.velocity))) > 1e-3  # contacts did act


@pytest.mark.parametrize("integrator", ["velocity-verlet", "leapfrog", "implicit-dashpot"])
def test_guard_bound_is_sharp(integrator):
    """A disc resting on a wall: stable just below the guard's pair bound, unstable above."""
    law = materials.make_law(KN, model="frictionless", damping_ratio=0.3)
    rep = stability.stability_report(integrator, 1e-6, law, law, [M], has_pairs=False)
    bound = rep["modes"][0]["dt_pair"]
    w, z = math.sqrt(KN / M), 0.3
    expected = {"implicit-dashpot": 2 * z + 2 * math.sqrt(z * z + 1)}.get(integrator, 2 * (math.sqrt(z * z + 1) - z))
    assert bound * w == pytest.approx(expected, rel=1e-6)
    results = {}
    g = 1000.0
    y0 = R - M * g / KN
    A = 1e-6
    for f in (0.97, 1.03):
        scene, params, st = build([[0.0, y0 - A]], R, pw=law, walls=[((-1, 0), (1, 0))],
                                  gravity=(0, -g), dt=f * bound, integrator=integrator,
                                  max_overlap=10.0)
        end = rollouts.rollout(scene, params, st, 3000, guard=False)  # 1.03× the bound: on purpose
        y = float(end.position[0, 1])
        results[f] = math.isfinite(y) and abs(y - y0) < 10 * A
    assert results[0.97] and not results[1.03], (bound, results)


def test_bed_bound_within_factor_two_of_pair_bound():
    pp, pw = materials.thesis_table_4_1()
    masses = [1033 * math.pi * r**2 * 7.5e-3 for r in (0.003, 0.00375)]
    rep = stability.stability_report("velocity-verlet", 1e-7, pp, pw, masses)
    for m in rep["modes"]:
        # ω and the damping rate scale by √λ and λ: never more than λ× stricter
        lam = stability.BED_FACTOR_NORMAL if "normal" in m["mode"] else stability.BED_FACTOR_TANGENTIAL
        assert m["dt_pair"] / lam * (1 - 1e-6) <= m["dt_bed"] <= m["dt_pair"]


@pytest.mark.parametrize("kt_ratio", [0.0, 2.0 / 7.0, 0.9])
def test_bed_factors_are_the_triangular_lattice_highest_mode(kt_ratio):
    """Highest eigenvalue of M⁻¹K of a periodic triangular lattice of discs (x, y, θ each;
    normal springs k, tangential springs k_t acting on the contact-point slip
    (u_i − u_j)·t − r(θ_i + θ_j)) is max(3 k, 12 k_t)/m_eff: the guard's bed factors."""
    L, r, m, k = 8, 1.0, 1.0, 1.0
    kt = kt_ratio * k
    n_dof = 3 * L * L
    K = np.zeros((n_dof, n_dof))
    idx = lambda i, j: (i % L) * L + (j % L)  # noqa: E731
    for i in range(L):
        for j in range(L):
            for di, dj, n in ((1, 0, (1.0, 0.0)), (0, 1, (0.5, math.sqrt(3) / 2)), (-1, 1, (-0.5, math.sqrt(3) / 2))):
                a, b = idx(i, j), idx(i + di, j + dj)
                an, at = np.zeros(n_dof), np.zeros(n_dof)
                an[3 * a:3 * a + 2], an[3 * b:3 * b + 2] = n, (-n[0], -n[1])
                at[3 * a:3 * a + 2], at[3 * b:3 * b + 2] = (-n[1], n[0]), (n[1], -n[0])
                at[3 * a + 2] = at[3 * b + 2] = -r
                K += k * np.outer(an, an) + kt * np.outer(at, at)
    s = np.sqrt(np.tile([1 / m, 1 / m, 2 / (m * r * r)], L * L))
    lam = np.linalg.eigvalsh(s[:, None] * K * s[None, :]).max()
    m_eff = m / 2
    expected = max(stability.BED_FACTOR_NORMAL * k, stability.BED_FACTOR_TANGENTIAL * 3 * kt) / m_eff
    assert lam == pytest.approx(expected, rel=1e-9)


def test_thesis_table_refused_with_velocity_verlet():
    """Table 4.1 at Δt = 5.2711e-6 with velocity Verlet: the guard's diagnosis (docs/model.md)."""
    pp, pw = materials.thesis_table_4_1()
    masses = [1033 * math.pi * r**2 * 7.5e-3 for r in (0.003, 0.00375)]
    rep = stability.stability_report("velocity-verlet", 5.2711e-6, pp, pw, masses)
    assert not rep["stable"]
    zetas = [m["zeta"] for m in rep["modes"] if "zeta" in m]
    assert max(zetas) == pytest.approx(37.0, rel=0.02)   # docs/model.md: ζ ≈ 30–50
    assert 5e-7 < rep["dt_stable"] < 1.5e-6                # docs/model.md: explicit needs ≈ 1–3 µs or less
    with pytest.raises(stability.UnstableSetup) as ei:
        stability.check(rep)
    msg = str(ei.value)
    assert "5.271e-06" in msg and "implicit-dashpot" in msg and "restitution" in msg
    assert f"{rep['dt_stable']:.4g}" in msg
    ok = stability.stability_report("implicit-dashpot", 5.2711e-6, pp, pw, masses)
    assert ok["stable"]


def test_thesis_damping_runs_stably_with_implicit_dashpot():
    """ζ ≈ 37 at the thesis's Δt: the IMEX scheme settles a small heap without blowing up."""
    pp, pw = materials.thesis_table_4_1()
    pos = np.array([[0.01 + 0.0076 * (i % 6), 0.004 + 0.0076 * (i // 6)] for i in range(24)])
    walls = [((0, 0), (0.06, 0)), ((0.06, 0), (0.06, 0.1)), ((0, 0.1), (0, 0))]
    scene, params, st = build(pos, 0.00375, density=1033.0, pp=pp, pw=pw, walls=walls,
                              gravity=(0, -9.81), dt=5.2711e-6, integrator="implicit-dashpot")
    rep = rollouts.guard_report(scene, params, st)
    assert rep["stable"]
    end = rollouts.rollout(scene, params, st, 20000)
    assert int(end.checks.fail_code) == 0
    assert float(jnp.max(jnp.abs(end.velocity))) < 0.05
    assert float(end.checks.cg_residual) < 1e-6
    # the bed rests on the floor: its weight is carried by the walls
    scene2, params2, st2 = scene, params, end
    W = float(jnp.sum(st2.particles.mass)) * 9.81
    fy = float(jnp.sum(rollouts.rollout(scene2, params2, sensors.cleared(st2), 200).sensors.acc[:, 3])) / 200
    assert -fy == pytest.approx(W, rel=0.02)


def test_centred_scheme_refused_and_blows_up():
    """Thesis (4.26)–(4.27) as printed: no stable Δt, damped or not; a run blows up."""
    for law in (materials.make_law(KN, model="frictionless", damping_ratio=0.1),
                materials.make_law(KN, model="frictionless", damping=0.0)):
        rep = stability.stability_report("centred", 1e-7, law, law, [M], has_pairs=False)
        assert rep["dt_stable"] == 0.0 and not rep["stable"]
    law = materials.make_law(KN, model="frictionless", damping=0.0)
    w = math.sqrt(KN / M)
    g = 1000.0
    y0 = R - M * g / KN
    dev = {}
    for integ in ("centred", "velocity-verlet"):
        scene, params, st = build([[0.0, y0 - 1e-8]], R, pw=law, walls=[((-1, 0), (1, 0))],
                                  gravity=(0, -g), dt=0.01 / w, integrator=integ, max_overlap=10.0)
        end = rollouts.rollout(scene, params, st, 2000, guard=False)  # 20/ω s: the parasitic mode grows ~e^20
        dev[integ] = abs(float(end.position[0, 1]) - y0)
    assert dev["velocity-verlet"] < 2e-8
    assert dev["centred"] > 100 * 1e-8


def test_implicit_scheme_keeps_tangential_damping_explicit_in_the_guard():
    """Only the normal dashpot is implicit: the thesis friction law (viscous k_t Δt v_t)
    and a tangential dashpot keep their explicit bounds under implicit-dashpot."""
    for model, kw in (("thesis", {}), ("cundall-strack", {"damping_t": 5.0})):
        law = materials.make_law(KN, 0.8 * KN, 0.3, damping_ratio=2.0, model=model, **kw)
        imex = stability.stability_report("implicit-dashpot", 1e-6, law, law, [M])
        vv = stability.stability_report("velocity-verlet", 1e-6, law, law, [M])
        t_imex = [r["dt_bed"] for r in imex["modes"] if "tangential" in r["mode"]]
        t_vv = [r["dt_bed"] for r in vv["modes"] if "tangential" in r["mode"]]
        assert all(math.isfinite(t) for t in t_imex)
        # symplectic Euler and velocity Verlet share the explicit damping bound
        np.testing.assert_allclose(t_imex, t_vv, rtol=1e-6)
