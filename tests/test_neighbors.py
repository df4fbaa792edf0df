"""Neighbour lists: overflow is caught and the chunk re-run; tangential springs survive
rebuilds — a cell-list run with tiny capacity and skin matches an all-pairs run."""
import jax.numpy as jnp
import numpy as np
from conftest import build

from silojax.dem import capacity, materials, rollouts, runner
from silojax.dem.neighbors import all_pairs_idx, remap_history
from silojax.silo import scenes


def falling_heap(neighbor, **kw):
    pos, R, species, _ = scenes.lattice_discs(40, (0.0, 0.0), (0.06, 0.2), seed=2)
    pos = pos * [1.0, 1.6]  # spread out: the first neighbour table is nearly empty
    pp = materials.make_law(2e4, 1.6e4, 0.4, restitution=0.5)
    pw = materials.make_law(4e4, 3e4, 0.4, restitution=0.5)
    walls = [((0.0, 0.3), (0.0, 0.0)), ((0.0, 0.0), (0.062, 0.0)), ((0.062, 0.0), (0.062, 0.3))]
    return build(pos, R, density=1033.0, pp=pp, pw=pw, walls=walls, gravity=(0, -9.81),
                 dt=5e-6, neighbor=neighbor, **kw)


def test_overflow_and_history_match_all_pairs():
    sa, pa, st_a = falling_heap("all-pairs")
    sc, pc, st_c = falling_heap("cell-list", skin=2e-4, capacity_multiplier=1.0)
    k0 = st_c.contacts.idx.shape[1]
    ref = runner.run(sa, pa, st_a, 0.12, sample_every=0.01, progress=False, log=None)
    got = runner.run(sc, pc, st_c, 0.12, sample_every=0.01, progress=False, log=None)
    assert got.reallocations >= 1 and got.state.contacts.idx.shape[1] > k0   # it did overflow
    assert int(got.state.contacts.n_rebuilds) > 20                                 # and rebuild often
    assert int(ref.state.contacts.n_rebuilds) == 0
    # friction springs were in use when the lists were rebuilt
    assert float(jnp.max(jnp.abs(got.state.contacts.hist_pp))) > 0
    # Slot order differs between the tables, so sums round differently; stick–slip switches
    # amplify that in the angles (7e-8 rad with ample capacity and few rebuilds, measured).
    # A spring lost at a rebuild would show as ~1e-2 rad.
    q_got, q_ref = np.asarray(got.state.particles.integ.q), np.asarray(ref.state.particles.integ.q)
    np.testing.assert_allclose(q_got[:, :2], q_ref[:, :2], rtol=0, atol=1e-9)
    np.testing.assert_allclose(q_got[:, 2], q_ref[:, 2], rtol=0, atol=1e-6)
    np.testing.assert_allclose(got.samples["walls/normal_force"], ref.samples["walls/normal_force"],
                               rtol=1e-6, atol=1e-9)


def test_remap_history_follows_partners():
    old_idx = jnp.array([[1, 2, 3], [0, 3, 3]])
    old_hist = jnp.array([[0.1, 0.2, 0.0], [-0.1, 0.0, 0.0]])
    new_idx = jnp.array([[2, 1, 3, 3], [3, 3, 0, 3]])  # 3 = empty slot (n = 3)
    got = remap_history(old_idx, old_hist, new_idx, 3)
    np.testing.assert_array_equal(np.asarray(got), [[0.2, 0.1, 0.0, 0.0], [0.0, 0.0, -0.1, 0.0]])


def test_all_pairs_table():
    idx = all_pairs_idx(4)
    assert idx.shape == (4, 3)
    for i in range(4):
        assert sorted(idx[i]) == [j for j in range(4) if j != i]


def test_fitting_the_slots_keeps_the_springs_and_the_trajectory():
    """A settled bed that carries more slots than it needs (as a silo's bed does, given 10
    extra for its filling) runs with the slots fitted to its positions: fewer slots, every
    spring carried, and over 1,000 steps the same trajectory to 1e-12 m."""
    scene, params, st = scenes.vertical_bin(120, width=0.05, neighbor="cell-list")
    st = runner.run(scene, params, st, 0.08, sample_every=0.02, progress=False,
                    particles=False, log=None).state
    wide = capacity.grow_neighbor_list(scene, params, capacity.grow_neighbor_list(scene, params, st))
    fit = capacity.fit_neighbor_list(scene, params, wide)
    k_wide, k_fit = wide.contacts.idx.shape[1], fit.contacts.idx.shape[1]
    assert k_fit <= 2 / 3 * k_wide
    assert capacity.fit_neighbor_list(scene, params, fit) is fit  # nothing to gain: left as it is
    # the same springs: per particle, as many, and the same sum of their magnitudes
    hf, hw = np.asarray(fit.contacts.hist_pp), np.asarray(wide.contacts.hist_pp)
    np.testing.assert_array_equal((hf != 0).sum(1), (hw != 0).sum(1))
    np.testing.assert_allclose(np.abs(hf).sum(1), np.abs(hw).sum(1), rtol=1e-12, atol=0)
    assert (hw != 0).sum() > 50
    a, b = rollouts.rollout(scene, params, wide, 1000), rollouts.rollout(scene, params, fit, 1000)
    assert float(jnp.max(jnp.abs(a.velocity))) > 1e-3  # the bed still moves: the check means something
    np.testing.assert_allclose(np.asarray(b.position), np.asarray(a.position), rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(b.velocity), np.asarray(a.velocity), rtol=0, atol=1e-9)


def test_extra_slots_widen_the_table_but_not_the_cells():
    """``neighbors.allocate`` with extra slots: K grows by them, the cell capacity is what the
    positions need (jax-md's allocation less the extra it added, checked here against an
    allocation without extra), raised to the 9 cells' share of K where K needs it."""
    import math

    from jax_md import partition, space

    from silojax.dem import neighbors

    x = np.random.default_rng(0).uniform(0.0, 0.3, (400, 2))
    nfn = partition.neighbor_list(space.free()[0], 0.36, 0.012, format=partition.Dense)
    plain = nfn.allocate(x)
    for extra in (0, 3, 10, 40):
        nb = neighbors.allocate(nfn, x, extra_slots=extra)
        assert nb.idx.shape[1] == plain.idx.shape[1] + extra
        assert nb.cell_list_capacity == max(plain.cell_list_capacity, math.ceil(nb.idx.shape[1] / 9))
        np.testing.assert_array_equal(np.sort(np.asarray(nb.idx)[:, :plain.idx.shape[1]], 1),
                                      np.sort(np.asarray(plain.idx), 1))
