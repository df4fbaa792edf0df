"""The stability guard and the overflow check at every entry point, not only runner.run."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import build

from silojax.dem import materials, rollouts, stability

R = 5e-3


def _scene(kn=1e4, dt=1e-5):
    law = materials.make_law(kn, model="frictionless", damping_ratio=0.1)
    return build([[0.0, R]], R, pw=law, walls=[((-1, 0), (1, 0))], gravity=(0, -9.81), dt=dt)


def test_rollout_refuses_an_unstable_step():
    scene, params, st = _scene()
    bound = stability.stability_report(scene.integrator, scene.dt, params.pp, params.pw,
                                       [float(st.particles.mass[0])], has_pairs=False)["dt_stable"]
    assert scene.dt < bound  # this one runs
    rollouts.rollout(scene, params, st, 5)
    stiff = params.replace(pw=params.pw.replace(kn=jnp.asarray(1e4 * (4 * bound / scene.dt) ** 2)))
    with pytest.raises(stability.UnstableSetup, match="dt"):
        rollouts.rollout(scene, stiff, st, 5)
    rollouts.rollout(scene, stiff, st, 5, guard=False)  # asked for: it runs


def test_batched_rollout_checks_every_member():
    scene, params, st = _scene()
    stiff = params.replace(pw=params.pw.replace(kn=jnp.asarray(1e12)))
    with pytest.raises(stability.UnstableSetup, match="batch member 1 of 3"):
        rollouts.batched_rollout(scene, rollouts.stack([params, stiff, params]), rollouts.stack([st] * 3), 5)
    out = rollouts.batched_rollout(scene, rollouts.stack([params, params]), rollouts.stack([st] * 2), 5)
    assert out.position.shape == (2, scene.n, 2) and out.angle.shape == (2, scene.n)


def test_rollout_under_grad_is_not_checked_but_runs():
    scene, params, st = _scene()

    def height(kn):
        return rollouts.rollout(scene, params.replace(pw=params.pw.replace(kn=kn)), st, 50).position[0, 1]

    g = jax.grad(height)(params.pw.kn)
    assert jnp.isfinite(g) and g != 0  # a stiffer floor holds the disc higher


def test_rollout_raises_when_the_neighbour_list_overflows():
    """Nine discs allocated apart (no neighbour slots) converge and collide: the raw batched
    step only records the overflow, rollout and batched_rollout raise, naming the fix."""
    x = np.stack([np.linspace(-0.1, 0.1, 9), np.zeros(9)], 1)
    law = materials.make_law(1e3, model="frictionless", damping_ratio=0.5)
    scene, params, st = build(x, R, pp=law, velocity=np.stack([-10 * x[:, 0], np.zeros(9)], 1),
                              neighbor="cell-list", dt=1e-5)
    assert st.contacts.idx.shape[1] == 0
    rollouts.rollout(scene, params, st, 2000)  # still apart at 20 ms: nothing dropped, no raise
    with pytest.raises(RuntimeError, match="neighbour list overflowed.*neighbor_slots"):
        rollouts.rollout(scene, params, st, 9000)  # all meet at x = 0 at 0.1 s
    with pytest.raises(RuntimeError, match="neighbour list overflowed"):
        rollouts.batched_rollout(scene, rollouts.stack([params] * 2), rollouts.stack([st] * 2), 9000)
