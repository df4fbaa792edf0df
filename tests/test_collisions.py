"""Binary collisions against the linear spring–dashpot solution (docs/model.md).

δ(t) = (v₀/ω_d) e^{−ζω₀t} sin(ω_d t): restitution e = exp(−ζπ/√(1−ζ²)), contact time
t_c = π/ω_d, maximum overlap at tan(ω_d t*) = ω_d/(ζω₀).
"""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import build

from silojax.dem import engine, materials

R, RHO, T = 0.005, 1000.0, 7.5e-3
KN = 1e4


def analytic(k, m_eff, zeta, v0):
    w0 = math.sqrt(k / m_eff)
    wd = w0 * math.sqrt(1 - zeta**2)
    ts = math.atan2(wd, zeta * w0) / wd
    dmax = v0 / wd * math.exp(-zeta * w0 * ts) * math.sin(wd * ts)
    return math.exp(-zeta * math.pi / math.sqrt(1 - zeta**2)), math.pi / wd, dmax


def run_collision(scene, params, st, n_steps, overlap_fn):
    step = engine.make_step(scene)[3]

    @jax.jit
    def roll(params, st):
        def body(s, _):
            s = step(params, s)
            return s, overlap_fn(s)
        return jax.lax.scan(body, st, None, length=n_steps)

    return roll(params, st)


@pytest.mark.parametrize("where", ["pair", "wall"])
def test_restitution_duration_overlap(where):
    m = RHO * math.pi * R**2 * T
    m_eff = m / 2 if where == "pair" else m
    v0 = 0.2  # approach speed (relative)
    es = [0.3, 0.6, 0.9]
    tc_max = max(analytic(KN, m_eff, materials.zeta_from_restitution(e), v0)[1] for e in es)
    dt = tc_max / 4000
    law = materials.make_law(KN, model="frictionless", restitution=0.5)
    if where == "pair":
        pos = [[0.0, 0.0], [2 * R + 1e-5, 0.0]]
        vel = [[v0 / 2, 0.0], [-v0 / 2, 0.0]]
        scene, params, st = build(pos, R, density=RHO, velocity=vel, pp=law, dt=dt)
        ov = lambda s: 2 * R - jnp.linalg.norm(s.position[0] - s.position[1])  # noqa: E731
        vrel = lambda s: float(s.velocity[1, 0] - s.velocity[0, 0])  # noqa: E731
    else:
        pos = [[0.0, R + 1e-5]]
        vel = [[0.0, -v0]]
        scene, params, st = build(pos, R, density=RHO, velocity=vel, pw=law,
                                  walls=[((-1, 0), (1, 0))], dt=dt)
        ov = lambda s: R - s.position[0, 1]  # noqa: E731
        vrel = lambda s: float(s.velocity[0, 1])  # noqa: E731
    n_steps = int(1.3 * tc_max / dt)
    for e in es:
        zeta = materials.zeta_from_restitution(e)
        law_e = law.replace(damping=jnp.asarray(zeta))
        p = params.replace(pp=law_e) if where == "pair" else params.replace(pw=law_e)
        st_e = engine.init_state(scene, p, pos, vel, radius=R, density=RHO, park=st.particles.park)
        end, delta = run_collision(scene, p, st_e, n_steps, ov)
        delta = np.asarray(delta)
        e_ref, tc_ref, dmax_ref = analytic(KN, m_eff, zeta, v0)
        e_sim = vrel(end) / v0
        t_contact = np.sum(delta > 0) * dt
        assert e_sim == pytest.approx(e_ref, rel=2e-3), (e, e_sim, e_ref)
        assert t_contact == pytest.approx(tc_ref, rel=2e-3)
        assert delta.max() == pytest.approx(dmax_ref, rel=1e-3)


def test_damping_conventions_agree():
    """η, ζ and e describe the same contact: converted values give identical runs."""
    m = RHO * math.pi * R**2 * T
    m_eff = m / 2
    e = 0.5
    zeta = materials.zeta_from_restitution(e)
    eta = 2 * zeta * math.sqrt(KN * m_eff)
    d = materials.describe(materials.make_law(KN, model="frictionless", damping=eta), m_eff)
    assert d["zeta"] == pytest.approx(zeta, rel=1e-12)
    assert d["restitution"] == pytest.approx(e, rel=1e-12)
    pos = [[0.0, 0.0], [2 * R + 1e-5, 0.0]]
    vel = [[0.1, 0.0], [-0.1, 0.0]]
    outs = []
    for law in (materials.make_law(KN, model="frictionless", damping=eta),
                materials.make_law(KN, model="frictionless", damping_ratio=zeta),
                materials.make_law(KN, model="frictionless", restitution=e)):
        scene, params, st = build(pos, R, velocity=vel, pp=law, dt=2e-6)
        end, _ = run_collision(scene, params, st, 600, lambda s: s.position[0, 0])
        outs.append(np.asarray(end.velocity))
    np.testing.assert_allclose(outs[0], outs[1], rtol=1e-12)
    np.testing.assert_allclose(outs[0], outs[2], rtol=1e-12)


def test_limit_damping_never_pulls():
    """With limit_damping the normal force is never attractive: restitution is higher."""
    pos = [[0.0, 0.0], [2 * R + 1e-5, 0.0]]
    vel = [[0.1, 0.0], [-0.1, 0.0]]
    law = materials.make_law(KN, model="frictionless", restitution=0.3)
    res = {}
    for lim in (False, True):
        scene, params, st = build(pos, R, velocity=vel, pp=law, dt=1e-6, limit_damping=lim)
        end, _ = run_collision(scene, params, st, 2000, lambda s: s.position[0, 0])
        res[lim] = float(end.velocity[1, 0] - end.velocity[0, 0]) / 0.2
    assert res[False] == pytest.approx(0.3, rel=5e-3)
    assert res[True] > res[False] + 0.05
