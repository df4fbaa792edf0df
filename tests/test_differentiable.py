"""Differentiable and vmappable from the start (docs/model.md).

jax.grad of a wall-force observable through a rollout that rebuilds the neighbour list,
against central finite differences; jax.vmap over params equals separate runs."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import build

from silojax.dem import materials, rollouts

TH = math.radians(30)
E = np.array([math.cos(TH), -math.sin(TH)])
NRM = np.array([math.sin(TH), math.cos(TH)])
R = 0.004


def incline_cluster(neighbor="cell-list"):
    """Three discs in contact sliding down a 30° incline (μ_w = 0.1 < tan θ / 3)."""
    pos = [0.02 * E + NRM * (R - 1e-6), 0.02 * E + NRM * (R - 1e-6) + E * (2 * R - 2e-6),
           0.02 * E + NRM * (R - 1e-6) + E * (R - 1e-6) + NRM * (math.sqrt(3) * R - 2e-6)]
    pp = materials.make_law(2e4, 1.5e4, 0.3, restitution=0.4, damping_t=0.01)
    pw = materials.make_law(4e4, 3e4, 0.1, restitution=0.4, damping_t=0.01)
    return build(pos, R, density=1033.0, pp=pp, pw=pw, walls=[((0.0, 0.0), tuple(0.5 * E))],
                 bins=(1,), gravity=(0, -9.81), dt=5e-6, neighbor=neighbor, skin=2e-5)


def observable(scene, st0, n_steps):
    def f(kn_pp, kn_pw, mu_w):
        params = base.replace(pp=base.pp.replace(kn=kn_pp), pw=base.pw.replace(kn=kn_pw, mu=mu_w))
        st = rollouts.rollout(scene, params, st0, n_steps)
        # mean normal and tangential force on the incline over the rollout
        return jnp.sum(st.sensors.acc[:, 0] + 3.0 * st.sensors.acc[:, 1]) / n_steps
    return f


scene, base, st0 = incline_cluster()


def test_grad_matches_central_differences_through_rebuilds():
    n_steps = 1500
    end = rollouts.rollout(scene, base, st0, n_steps)
    assert int(end.contacts.n_rebuilds) >= 2  # the rollout does rebuild the neighbour list
    assert int(end.checks.fail_code) == 0
    f = observable(scene, st0, n_steps)
    x = (base.pp.kn, base.pw.kn, base.pw.mu)
    g = jax.grad(f, argnums=(0, 1, 2))(*x)
    assert all(bool(jnp.isfinite(gi)) for gi in g)
    for i in range(3):
        h = 1e-5 * float(x[i])
        xp, xm = list(x), list(x)
        xp[i] = x[i] + h
        xm[i] = x[i] - h
        fd = (float(f(*xp)) - float(f(*xm))) / (2 * h)
        assert float(g[i]) == pytest.approx(fd, rel=1e-4, abs=1e-12 * abs(float(f(*x))) / h), (i, g[i], fd)
    assert abs(float(g[2])) > 0  # friction matters for a sliding cluster


def test_vmap_over_params_equals_separate_runs():
    kns = [1.5e4, 2e4, 3e4]
    mus = [0.05, 0.1, 0.2]
    plist = [base.replace(pp=base.pp.replace(kn=jnp.asarray(k)), pw=base.pw.replace(mu=jnp.asarray(m)))
             for k, m in zip(kns, mus)]
    n = 800
    batched = rollouts.batched_rollout(scene, rollouts.stack(plist), rollouts.stack([st0] * 3), n)
    plain_vmap = jax.jit(jax.vmap(lambda p, s: rollouts.rollout(scene, p, s, n)))(
        rollouts.stack(plist), rollouts.stack([st0] * 3))
    for b, p in enumerate(plist):
        one = rollouts.rollout(scene, p, st0, n)
        for got in (batched, plain_vmap):
            np.testing.assert_allclose(np.asarray(got.particles.integ.q[b]), np.asarray(one.particles.integ.q),
                                       rtol=0, atol=1e-12)
            np.testing.assert_allclose(np.asarray(got.sensors.acc[b]), np.asarray(one.sensors.acc),
                                       rtol=1e-10, atol=1e-12)
    # the members differ from each other: the batch really varied the params
    assert float(jnp.max(jnp.abs(batched.particles.integ.q[0] - batched.particles.integ.q[2]))) > 1e-7


def test_grad_through_implicit_dashpot_is_finite_and_right():
    """The CG solve of the implicit dashpot: gradients finite and equal to differences."""
    law = materials.make_law(1e4, 5e3, 0.3, damping_ratio=5.0)
    y0 = 0.005 - 1033.0 * math.pi * 0.005**2 * 7.5e-3 * 9.81 / 1e4
    sc, prm, s0 = build([[0.0, y0 - 2e-6]], 0.005, density=1033.0, pw=law, walls=[((-1, 0), (1, 0))],
                        bins=(1,), gravity=(0, -9.81), dt=2e-5, integrator="implicit-dashpot")

    def f(kn, zeta):
        p = prm.replace(pw=prm.pw.replace(kn=kn, damping=zeta))
        return rollouts.rollout(sc, p, s0, 300).particles.integ.q[0, 1]

    g = jax.grad(f, argnums=(0, 1))(prm.pw.kn, prm.pw.damping)
    assert all(bool(jnp.isfinite(x)) for x in g)
    for i, x in enumerate((prm.pw.kn, prm.pw.damping)):
        h = 1e-4 * float(x)
        args_p = [prm.pw.kn, prm.pw.damping]
        args_m = list(args_p)
        args_p[i] = x + h
        args_m[i] = x - h
        fd = (float(f(*args_p)) - float(f(*args_m))) / (2 * h)
        assert float(g[i]) == pytest.approx(fd, rel=1e-3, abs=1e-15)
