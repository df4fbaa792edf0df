"""The walls' list (``Contacts.near``): the wall terms on the particles near a wall only.

It is the same arithmetic on the same particles, so a run with it equals a run with the
wall terms over every particle (``near = None``) to round-off; an overflow grows it and
re-runs the chunk; a checkpoint written before it remakes it at its first step."""
import numpy as np
import pytest

from silojax.core import geometry
from silojax.dem import assemble, capacity, checkpoints, engine, neighbors, rollouts, runner
from silojax.silo import scenes


def dense(st):
    """``st`` with the wall terms over every particle (no walls' list)."""
    return st.replace(contacts=st.contacts.replace(near=None, near_count=None))


@pytest.fixture(scope="module")
def bed():
    """400 discs in a 0.1 m cell-list bin, 0.1 s after release: resting on the floor."""
    scene, params, st = scenes.vertical_bin(400, width=0.1, neighbor="cell-list")
    assert st.contacts.near is not None
    st = runner.run(scene, params, st, 0.1, sample_every=0.05, progress=False, particles=False, log=None).state
    return scene, params, st


def test_the_list_holds_every_particle_that_can_reach_a_wall(bed):
    scene, params, st = bed
    rows, count = neighbors.near_walls(st.position, st.particles.radius, st.particles.active, params.wall_a, params.wall_b,
                                       scene.skin, st.contacts.near.shape[0])
    rows, count = np.asarray(rows), int(count)
    n = scene.n
    delta, touch = (np.asarray(v) for v in engine.wall_contacts(scene, params, st))
    touching = np.flatnonzero(touch.any(1))
    assert len(touching) > 10  # the floor and the walls carry the bed
    assert set(touching) <= set(rows[rows < n])
    assert count == np.sum(rows < n) < st.contacts.near.shape[0] < 0.5 * n  # the list is short, and not full
    assert np.all(np.diff(rows[:count]) > 0) and np.all(rows[count:] == n)
    # the rows are the particles within R + skin of a wall
    d = np.asarray(geometry.wall_distance(np.asarray(st.position), np.asarray(params.wall_a),
                                                 np.asarray(params.wall_b))).min(1)
    want = np.flatnonzero(np.asarray(st.particles.active) & (d < np.asarray(st.particles.radius) + scene.skin))
    np.testing.assert_array_equal(rows[:count], want)


@pytest.mark.parametrize("integrator", ["velocity-verlet", "implicit-dashpot"])
def test_a_run_with_the_list_equals_one_over_every_particle(bed, integrator):
    """1,000 steps of a bed on its floor, through rebuilds: positions, springs and wall sums
    as with the wall terms over every particle, to 1e-12 (explicit and implicit dashpot)."""
    scene, params, st = bed
    if integrator != scene.integrator:
        import dataclasses

        scene = dataclasses.replace(scene, integrator=integrator)
        st = st.replace(particles=st.particles.replace(integ=assemble._first_force(scene, params, st)))
    p = st.particles
    st = st.replace(particles=p.replace(integ=p.integ.replace(u=p.integ.u.at[:, 0].add(0.05))))  # sliding along the floor too
    a = rollouts.rollout(scene, params, st, 1000)
    b = rollouts.rollout(scene, params, dense(st), 1000)
    assert int(a.contacts.n_rebuilds) > int(st.contacts.n_rebuilds)  # the list was remade on the way
    assert np.count_nonzero(np.asarray(a.contacts.hist_pw)) > 10
    np.testing.assert_allclose(np.asarray(a.position), np.asarray(b.position), rtol=0, atol=1e-12)
    # (implicit: the solve's velocities part in the last bit at the first step, 1e-17 m/s, where
    # the dense sums fuse a multiply-add that a scatter-add does not; the sliding contacts grow
    # that to 1e-9 rad/s in ω by 1,000 steps, with the positions 2e-15 m apart)
    tol = 1e-10 if integrator == "velocity-verlet" else 1e-8
    np.testing.assert_allclose(np.asarray(a.particles.integ.u), np.asarray(b.particles.integ.u), rtol=0, atol=tol)
    np.testing.assert_allclose(np.asarray(a.contacts.hist_pw), np.asarray(b.contacts.hist_pw), rtol=0, atol=1e-14)
    acc_a, acc_b = np.asarray(a.sensors.acc), np.asarray(b.sensors.acc)
    assert np.abs(acc_b).max() > 0
    np.testing.assert_allclose(acc_a, acc_b, rtol=1e-12, atol=1e-12 * np.abs(acc_b).max())


def short_list(st, rows: int = 8):
    """``st`` with a walls' list of only ``rows`` rows (far fewer than the bed needs)."""
    c = st.contacts
    return st.replace(contacts=c.replace(near=c.near[:rows], near_count=np.int32(min(int(c.near_count), rows))))


def test_an_overflow_grows_the_list_and_reruns_the_chunk(bed):
    scene, params, st = bed
    logs = []
    r = runner.run(scene, params, short_list(st), st.time + 0.005, sample_every=0.005, progress=False,
                   particles=False, log=logs.append)
    full = runner.run(scene, params, st, st.time + 0.005, sample_every=0.005, progress=False, particles=False, log=None)
    assert any("walls' list overflowed" in m for m in logs), logs
    assert r.state.contacts.near.shape[0] > 8 and not engine.near_overflowed(r.state)
    np.testing.assert_allclose(np.asarray(r.state.position), np.asarray(full.state.position), rtol=0, atol=1e-12)
    with pytest.raises(RuntimeError, match="walls' list"):  # a rollout cannot grow it: it says so
        rollouts.rollout(scene, params, short_list(st), 200)


def test_a_checkpoint_without_the_list_remakes_it(bed, tmp_path):
    scene, params, st = bed
    from silojax import io

    leaves = {k: v for k, v in checkpoints.state_leaves(st).items() if ".near" not in k}
    io.save_checkpoint(tmp_path / "old.npz", leaves, checkpoints.checkpoint_meta(scene, st, 0))
    back, _ = checkpoints.load_checkpoint(tmp_path / "old.npz", st)
    assert bool(engine.make_step(scene).needs_rebuild(back))  # the first step makes both lists anew
    a, b = rollouts.rollout(scene, params, back, 300), rollouts.rollout(scene, params, st, 300)
    np.testing.assert_array_equal(np.asarray(a.contacts.near), np.asarray(b.contacts.near))
    np.testing.assert_allclose(np.asarray(a.position), np.asarray(b.position), rtol=0, atol=1e-12)


def test_a_batch_pads_the_lists_to_one_length(bed):
    scene, params, st = bed
    wide = st.replace(contacts=st.contacts.replace(
        near=np.concatenate([np.asarray(st.contacts.near), np.full(64, scene.n, np.int32)])))
    a, b = capacity.common_neighbor_lists([st, wide], scene.n)
    assert a.contacts.near.shape == b.contacts.near.shape == wide.contacts.near.shape
    np.testing.assert_array_equal(np.asarray(a.contacts.near), np.asarray(wide.contacts.near))
    c, d = capacity.common_neighbor_lists([st, dense(st)], scene.n)  # one without: none has one
    assert c.contacts.near is None and d.contacts.near is None


def test_the_capacity_covers_a_row_along_the_walls():
    a, b = np.array([[0.0, 0.0], [0.0, 0.0]]), np.array([[1.0, 0.0], [0.0, 1.0]])
    # 2 m of wall, discs of 5 mm radius: 200 in a row, × 1.25, in multiples of 64
    assert neighbors.near_wall_capacity(0, a, b, 0.005, 10_000) == 256
    assert neighbors.near_wall_capacity(400, a, b, 0.005, 10_000) == 640  # 1.5 × what is near now
    assert neighbors.near_wall_capacity(400, a, b, 0.005, 500) == 500  # never more than N
