"""A disc on an inclined wall (docs/model.md): rolling without slipping, a = ⅔ g sin θ, when
μ ≥ tan θ / 3; sliding, a = g (sin θ − μ cos θ), when not — for `cundall-strack`.
The `thesis` law is a viscous force k_t Δt v_t: the disc then creeps at a slip speed
v_s = m g sin θ / (3 k_t Δt) that depends on Δt (the dependence docs/model.md flags)."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import build

from silojax.dem import engine, materials

R, RHO, G = 0.005, 1000.0, 9.81
M = RHO * math.pi * R**2 * 7.5e-3
KN = 1e4


def incline_run(theta_deg, mu, model="cundall-strack", dt=1e-6, t_end=0.3):
    th = math.radians(theta_deg)
    e = np.array([math.cos(th), -math.sin(th)])
    nrm = np.array([math.sin(th), math.cos(th)])
    kt = 2 / 7 * KN
    eta_t = 2 * 0.5 * math.sqrt(kt * M / 3) if model == "cundall-strack" else 0.0
    law = materials.make_law(KN, kt, mu, restitution=0.3, damping_t=eta_t, model=model)
    delta0 = M * G * math.cos(th) / KN
    x0 = 0.1 * e + nrm * (R - delta0)
    scene, params, st = build([x0], R, density=RHO, pw=law, walls=[((0.0, 0.0), tuple(3 * e))],
                              gravity=(0.0, -G), dt=dt)
    step = engine.make_step(scene)[3]
    every = 1000
    n_out = int(t_end / dt) // every

    @jax.jit
    def roll(st):
        def outer(s, _):
            s = jax.lax.fori_loop(0, every, lambda i, q: step(params, q), s)
            return s, (s.time, s.velocity[0] @ jnp.asarray(e), s.omega[0])
        return jax.lax.scan(outer, st, None, length=n_out)

    _, (t, v, w) = roll(st)
    t, v, w = map(np.asarray, (t, v, w))
    late = t > 0.1 * t_end
    a = np.polyfit(t[late], v[late], 1)[0]
    slip = v + R * w
    return a, slip, v


def test_rolling_without_slipping():
    a, slip, v = incline_run(20.0, 0.5)
    assert a == pytest.approx(2 / 3 * G * math.sin(math.radians(20)), rel=5e-3)
    assert np.max(np.abs(slip[len(slip) // 2:])) < 1e-3 * np.max(np.abs(v))


def test_sliding():
    th, mu = 30.0, 0.1
    assert mu < math.tan(math.radians(th)) / 3
    a, slip, v = incline_run(th, mu)
    assert a == pytest.approx(G * (math.sin(math.radians(th)) - mu * math.cos(math.radians(th))), rel=5e-3)
    assert slip[-1] > 0.3 * v[-1]  # the disc slides


def test_thesis_law_depends_on_dt():
    th = 20.0
    kt = 2 / 7 * KN
    slips = {}
    for dt in (2e-6, 8e-7):
        a, slip, v = incline_run(th, 0.5, model="thesis", dt=dt, t_end=0.4)
        slips[dt] = slip[-1]
        v_s = M * G * math.sin(math.radians(th)) / (3 * kt * dt)
        assert slip[-1] == pytest.approx(v_s, rel=0.03)
        assert 2 / 3 * G * math.sin(math.radians(th)) < a < G * math.sin(math.radians(th))
    assert slips[8e-7] / slips[2e-6] == pytest.approx(2.5, rel=0.03)
