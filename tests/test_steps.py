"""The run loop ``make_step(scene).steps`` and ``rollouts.batched_steps``: the same operations in
the same order as a loop over ``step`` (``batched_step``), so the same numbers, bit for bit,
through rebuilds, insertions and re-entries, for chunk lengths that start and end on and
off an inlet block."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from silojax import sweep
from silojax.dem import engine, rollouts
from silojax.silo import presets

GEO = dict(width=0.1, height=0.15, outlet=0.02, band_height=0.03, neighbor="cell-list")


def _leaves_equal(a, b, skip=()):
    fa, _ = jax.tree_util.tree_flatten_with_path(a)
    fb = jax.tree.leaves(b)
    for (path, x), y in zip(fa, fb):
        key = jax.tree_util.keystr(path)
        if not any(key.startswith(s) for s in skip):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=key)


def _looped(step):  # n x step, n traced: one compile for every n
    return jax.jit(lambda p, s, n: jax.lax.fori_loop(0, n, lambda i, x: step(p, x), s))


@pytest.fixture(scope="module")
def fill():
    s = presets.silo_fill(45.0, 60.0, variant="fast", n=60, t_end=0.3, sample_every=0.05, **GEO)
    return s.scene, s.params, s.state


def test_steps_equal_step_looped_through_a_fill(fill):
    scene, params, st = fill
    fns = engine.make_step(scene)
    looped, steps = _looped(fns.step), jax.jit(fns.steps)
    every = scene.inlet_blocks.every
    st = looped(params, st, 3)  # a chunk that starts off an inlet block
    for n in (0, 1, every - 3, every - 2, every - 1, 2 * every + 1):
        _leaves_equal(steps(params, st, n), looped(params, st, n))
    a, b = steps(params, st, 2500), looped(params, st, 2500)
    _leaves_equal(a, b)
    assert int(a.contacts.n_rebuilds) > int(st.contacts.n_rebuilds) + 5
    assert int(a.particles.active.sum()) > int(st.particles.active.sum()) + 3


def test_steps_equal_step_looped_through_a_discharge(tmp_path):
    s = presets.silo_discharge(45.0, "constant", variant="fast", n=40, t_end=0.1, sample_every=0.05,
                               width=0.1, height=0.3, settle_time=0.2, bed_cache=tmp_path, neighbor="cell-list")
    st = s.make_bed(progress=False, log=None)
    fns = engine.make_step(s.scene)
    a, b = jax.jit(fns.steps)(s.params, st, 10000), _looped(fns.step)(s.params, st, 10000)
    _leaves_equal(a, b)
    assert int(a.outlet.removed) > 0 and int(a.contacts.n_rebuilds) > int(st.contacts.n_rebuilds)


def test_batched_steps_equal_batched_step_looped_with_held_and_failing_members(fill):
    scene = fill[0]
    ss = [presets.silo_fill(45.0, q, variant="fast", n=60, t_end=0.3, sample_every=0.05, **GEO) for q in (30.0, 60.0)]
    b = sweep.batch(ss, [{"rate": 30.0}, {"rate": 60.0}])
    assert b.scene == scene
    step, steps = rollouts.batched_step(scene), jax.jit(rollouts.batched_steps(scene))
    looped = jax.jit(lambda p, s, n, h: jax.lax.fori_loop(0, n, lambda i, x: step(p, x, h), s))
    pb, sb = b.params, b.state
    h = jnp.asarray([False, True])  # as a sweep calls it: member 1 held throughout
    _leaves_equal(steps(pb, sb, 1500, h), looped(pb, sb, 1500, h))
    # member 1 fails mid-chunk (a disc shot at 50 m/s): member 0 and the failure record are the
    # same; member 1 is held at its state before the failing advance, which may be after that
    # step's rebuild (batched_steps' docstring), so its contacts are left out
    mid = steps(pb, sb, 2000, jnp.asarray([False, False]))
    i = int(np.flatnonzero(np.asarray(mid.particles.active[1]))[0])
    p = mid.particles
    mid = mid.replace(particles=p.replace(integ=p.integ.replace(u=p.integ.u.at[1, i, 0].set(50.0))))
    h = jnp.asarray([False, False])
    a, c = steps(pb, mid, 1500, h), looped(pb, mid, 1500, h)
    assert int(a.checks.fail_code[1]) != 0 and int(a.checks.fail_code[0]) == 0
    _leaves_equal(sweep.member(a, 0), sweep.member(c, 0))
    _leaves_equal(sweep.member(a, 1), sweep.member(c, 1), skip=(".contacts",))
