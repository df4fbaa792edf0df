"""The inlet (docs/model.md filling): rate, no overlaps, throttling, mass accounting, and a
vmapped sweep over bottom angles and inlet rates equal to the runs done one by one."""
import dataclasses
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from silojax.core import geometry
from silojax.dem import engine, fill_prefix, inlet, rollouts, runner, sensors
from silojax.dem.model import Discs, InletBlocks
from silojax.silo import geometry as silo
from silojax.silo import presets

SMALL = dict(outlet=0.02, width=0.1, height=0.2, variant="fast", band_height=0.04)


def _pair_gaps(st):
    act = np.asarray(st.particles.active)
    x = np.asarray(st.position)[act]
    R = np.asarray(st.particles.radius)[act]
    d = np.linalg.norm(x[:, None] - x[None], axis=-1) - (R[:, None] + R[None])
    return d[np.triu_indices(len(x), 1)]


def test_size_mix_is_exact():
    R, sp = inlet.size_mix(7500, (0.003, 0.00375), (3500 / 7500, 4000 / 7500), seed=3)
    assert (sp == 0).sum() == 3500 and (sp == 1).sum() == 4000
    assert set(np.unique(R)) == {0.003, 0.00375}
    assert 0.3 < np.mean(sp[:100]) < 0.7  # shuffled, not sorted


def test_the_inlet_is_one_sub_record_in_scene_params_and_state_and_none_in_all_three_without_it():
    """The schedule (static), the numbers (traced) and the counters (state) come and go
    together; a scene and parameters that disagree, or a schedule out of range, are refused
    with the field named; a scene without an inlet compiles no block (``inlet_due`` is a
    constant False)."""
    laws = presets.contact_laws("fast")
    queue = Discs(np.array([[0.05, 0.05], [0.05, 0.15]]), 0.003, active=np.array([True, False]))
    ip, sched = inlet.make_params(10.0, (0.0, 0.1), (0.1, 0.2)), InletBlocks(10, 8, "throttle")
    scene, params, st = engine.make_run(queue, laws, 1e-5, inlet=ip, inlet_blocks=sched)
    assert scene.inlet_blocks == sched and params.inlet is not None and int(st.inlet.next) == 1
    plain = engine.make_run(Discs(queue.position[:1], 0.003), laws, 1e-5)
    assert plain[0].inlet_blocks is None and plain[1].inlet is None and plain[2].inlet is None
    assert not bool(engine.make_step(plain[0]).inlet_due(plain[2]))
    assert bool(engine.make_step(scene).inlet_due(st))  # step 0 is a block while the queue holds a disc
    for kw in (dict(inlet=ip), dict(inlet_blocks=sched)):
        with pytest.raises(ValueError, match="inlet parameters are needed exactly when the scene has an inlet"):
            engine.make_run(queue, laws, 1e-5, **kw)
    with pytest.raises(ValueError, match=r"scene.inlet_blocks.every = 0: allowed integers >= 1"):
        InletBlocks(0, 8, "throttle")
    with pytest.raises(ValueError, match=r"scene.inlet_blocks.blocked = 'wait': allowed \['throttle', 'stop'\]"):
        InletBlocks(10, 8, "wait")


def test_rate_accounting_and_containment():
    """Inserted volume follows Q t within a few per cent; inserted = active = in the silo;
    nothing passes the closed gate."""
    Q = 30.0
    s = presets.silo_fill(45.0, Q, n=60, t_end=1.0, sample_every=0.05, **SMALL)
    res = s.run(progress=False)
    d = res.samples
    t, vin, target = d["time"], d["inlet/inserted_volume"], d["inlet/target_volume"]
    np.testing.assert_allclose(target, Q * 1e-6 * t, rtol=1e-9)
    late = (t >= 0.15) & (d["inlet/inserted"] < s.scene.n)  # while the queue lasts
    assert late.sum() >= 6
    rel = np.abs(vin[late] - target[late]) / target[late]
    assert rel.max() < 0.03, rel
    vmax = np.pi * 0.00375**2 * s.scene.thickness
    assert np.all(vin <= target + 1e-15) and np.all((target - vin)[late] <= 2 * vmax)  # never ahead, < 2 discs behind
    assert np.all(d["inlet/refused_volume"] == 0)
    np.testing.assert_array_equal(d["inlet/inserted"], d["counts/active"])
    poly = np.concatenate([np.asarray(s.params.wall_a), np.asarray(s.params.wall_b)[-1:]])
    for k in range(len(t)):
        act = d["particles/active"][k]
        inside = geometry.inside_polygon(d["particles/position"][k][act], poly)
        assert inside.all(), f"sample {k}: {np.sum(~inside)} particles outside the silo"
    # sum of inserted volumes equals the volumes of the active particles
    act = np.asarray(res.state.particles.active)
    vol = np.pi * np.asarray(res.state.particles.radius)[act] ** 2 * s.scene.thickness
    assert vol.sum() == pytest.approx(vin[-1], rel=1e-12)
    assert np.all(_pair_gaps(res.state) > -0.2 * 0.003)  # a bed, not a blow-up
    # the filled bed at rest: vertical wall forces (normal + friction) carry its weight to 1 %
    weight = float(np.sum(np.asarray(res.state.particles.mass)[act])) * 9.81
    carried = -float(d["walls/force"][-1][:, 1].sum())
    assert carried == pytest.approx(weight, rel=0.01)
    assert d["energy/kinetic_translational"][-1] < 1e-6 * weight * 0.1
    # the queue is in: no more attempt blocks, which would only turn the random key
    st, f, every = res.state, engine.make_step(s.scene), s.scene.inlet_blocks.every
    assert int(st.inlet.next) == s.scene.n and not bool(f.inlet_due(st.replace(step=st.step - st.step % every)))
    later = jax.jit(lambda p, x: f.steps(p, x, 3 * every))(s.params, st)
    assert int(later.step) == int(st.step) + 3 * every
    np.testing.assert_array_equal(later.inlet.key, st.inlet.key)


def test_never_inserts_overlapping_and_throttles():
    """A band two discs high and an absurd rate: the inlet refuses what it cannot place,
    every inserted disc is clear of the others and of the walls at insertion."""
    with pytest.warns(UserWarning, match="will throttle"):
        s = presets.silo_fill(45.0, 5000.0, n=64, t_end=0.05, sample_every=0.01, band_height=0.008,
                              outlet=0.02, width=0.1, height=0.2, variant="fast", inlet_tries=40)
    scene, params, st = s.scene, s.params, s.state
    fns = engine.make_step(scene)
    ins = jax.jit(fns.insert)
    for _ in range(20):  # attempt blocks with no motion in between: the band only fills
        st = ins(params, st)
        gaps = _pair_gaps(st)
        assert gaps.size == 0 or gaps.min() > 0
    act = np.asarray(st.particles.active)
    x, R = np.asarray(st.position)[act], np.asarray(st.particles.radius)[act]
    a, b = np.asarray(params.wall_a), np.asarray(params.wall_b)
    for w in range(len(a)):
        e = b[w] - a[w]
        sw = np.clip(((x - a[w]) @ e) / (e @ e), 0, 1)
        dist = np.linalg.norm(x - (a[w] + sw[:, None] * e), axis=1)
        assert np.all(dist > R)
    assert 0 < act.sum() < 64
    assert float(st.inlet.refused_volume) > 0 and int(st.inlet.failed_attempts) > 0
    assert np.all(np.asarray(st.position)[act][:, 1] >= 0.2 - 0.008)


def test_crowded_band_refused_or_warned():
    kw = dict(n=50, t_end=0.1, sample_every=0.05, band_height=0.01, outlet=0.02, width=0.1,
              height=0.2, variant="fast")
    with pytest.raises(inlet.InletError, match="area fraction"):
        presets.silo_fill(45.0, 400.0, blocked="stop", **kw)
    with pytest.warns(UserWarning, match="throttle"):
        presets.silo_fill(45.0, 400.0, blocked="throttle", **kw)
    with pytest.raises(inlet.InletError, match="smaller than the largest particle"):
        presets.silo_fill(45.0, 10.0, **dict(kw, band_height=0.005))
    with pytest.raises(inlet.InletError, match="attempts"):
        presets.silo_fill(45.0, 100.0, inlet_tries=1, inlet_interval=0.01, **dict(kw, band_height=0.05))


def test_a_short_fill_needs_no_sample_interval():
    """t_end below the thesis's 0.2 s interval: one sample at t_end, not an error."""
    s = presets.silo_fill(45.0, 30.0, n=20, t_end=0.05, outlet=0.02, width=0.1, height=0.2, variant="fast")
    assert s.sample_every == pytest.approx(0.05) and s.t_end == 0.05
    assert presets.silo_fill(45.0, 30.0, n=20, t_end=1.0, outlet=0.02, width=0.1, height=0.2,
                             variant="fast").sample_every == presets.SAMPLE_EVERY


def test_runner_stops_when_asked():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        s = presets.silo_fill(45.0, 3000.0, n=64, t_end=0.2, sample_every=0.02, band_height=0.008,
                              outlet=0.02, width=0.1, height=0.2, variant="fast", inlet_tries=30,
                              blocked="throttle")
    scene = s.scene.replace(inlet_blocks=dataclasses.replace(s.scene.inlet_blocks, blocked="stop"))
    with pytest.raises(inlet.InletBlocked, match="ml not inserted") as e:
        runner.run(scene, s.params, s.state, s.t_end, sample_every=s.sample_every, progress=False, log=None)
    assert float(e.value.state.inlet.refused_volume) > 0


def test_bad_inlet_input():
    with pytest.raises(inlet.InletError, match="inlet.lower"):
        inlet.make_params(10.0, (0.1, 0.1), (0.0, 0.2))
    with pytest.raises(inlet.InletError, match="inlet.rate"):
        inlet.make_params(-1.0, (0.0, 0.1), (0.1, 0.2))
    with pytest.raises(ValueError, match="angle"):
        presets.silo_fill(95.0, 10.0)
    with pytest.raises(ValueError, match="variant"):
        presets.silo_fill(45.0, 10.0, variant="soft")


def test_vmap_over_angles_and_rates_equals_single_runs():
    """jax.vmap of a short fill over 2 bottom angles × 2 inlet rates = the 4 runs one by one
    (float64, 1e-10): the batched sweeps rest on this (the README's sweep is 3 × 2)."""
    angles, rates = (15.0, 60.0), (60.0, 150.0)
    base = presets.silo_fill(45.0, 60.0, n=40, t_end=1.0, outlet=0.02, width=0.1, height=0.15,
                             variant="fast", band_height=0.03, sample_every=0.5)
    scene, p0, st0 = base.scene, base.params, base.state
    assert scene.neighbor == "all-pairs"
    n_steps = int(round(0.16 / scene.dt))

    def params_for(al, q):
        a, b = silo.silo_walls(0.1, 0.15, al, 0.02)
        return p0.replace(wall_a=a, wall_b=b, inlet=p0.inlet.replace(rate=jnp.asarray(q * 1e-6)))

    plist = [params_for(al, q) for al in angles for q in rates]
    pb = rollouts.stack(plist)
    sb = rollouts.stack([st0] * len(plist))
    fn = rollouts.steps_function(scene, n_steps)
    batched = jax.jit(jax.vmap(fn))(pb, sb)
    counts = []
    for i, p in enumerate(plist):
        one = fn(p, st0)
        bi = jax.tree.map(lambda x: x[i], batched)
        np.testing.assert_array_equal(np.asarray(bi.particles.active), np.asarray(one.particles.active))
        np.testing.assert_allclose(np.asarray(bi.particles.integ.q), np.asarray(one.particles.integ.q), rtol=0, atol=1e-10)
        np.testing.assert_allclose(np.asarray(bi.sensors.acc), np.asarray(one.sensors.acc), rtol=1e-10, atol=1e-10)
        counts.append(int(one.inlet.inserted))
        assert int(one.checks.fail_code) == 0
    # the sweep did something: the higher rate inserted more, and discs reached the hopper
    assert all(counts[2 * k + 1] > counts[2 * k] for k in range(len(angles))), counts
    assert float(jnp.abs(batched.sensors.acc[:, :, 0]).sum()) > 0
    # the batched runner (one rebuild/insert decision per batch) agrees too
    rb = rollouts.batched_rollout(scene, pb, sb, n_steps)
    np.testing.assert_allclose(np.asarray(rb.particles.integ.q), np.asarray(batched.particles.integ.q), rtol=0, atol=1e-10)


def test_silo_too_small_and_stop_time():
    with pytest.raises(ValueError, match="too small for 400 particles"):
        presets.silo_fill(45.0, 10.0, n=400, **SMALL)
    with pytest.raises(ValueError, match="silo.width"):
        presets.silo_fill(45.0, 10.0, n=2, outlet=0.005, width=0.012, height=0.2, variant="fast",
                          band_height=0.03)
    s = presets.silo_fill(45.0, 60.0, n=60, t_end=0.3, sample_every=0.05, inlet_stop=0.1, **SMALL)
    d = s.run(progress=False, log=None).samples
    after = d["time"] > 0.1 + 1e-4 * 2
    assert np.all(d["inlet/inserted"][after] == d["inlet/inserted"][after][0])
    assert d["inlet/target_volume"][-1] == pytest.approx(60e-6 * 0.1, rel=1e-9)
    assert abs(d["inlet/inserted_volume"][-1] - 60e-6 * 0.1) < 2 * np.pi * 0.00375**2 * 7.5e-3


def test_resume_mid_fill_equals_uninterrupted(tmp_path):
    """A fill stopped and resumed from its checkpoint (inlet queue, owed volume and random
    key included) ends exactly where the uninterrupted run does."""
    kw = dict(n=40, sample_every=0.02, **SMALL)
    full = presets.silo_fill(45.0, 60.0, t_end=0.16, **kw).run(progress=False, log=None)
    ck = tmp_path / "fill.npz"
    presets.silo_fill(45.0, 60.0, t_end=0.08, **kw).run(out=tmp_path / "a.h5", checkpoint=ck,
                                                       progress=False, log=None)
    rest = presets.silo_fill(45.0, 60.0, t_end=0.16, **kw).run(out=tmp_path / "a.h5", checkpoint=ck,
                                                              resume=True, progress=False, log=None)
    assert int(rest.state.inlet.inserted) == int(full.state.inlet.inserted) > 0
    np.testing.assert_array_equal(np.asarray(rest.state.particles.integ.q), np.asarray(full.state.particles.integ.q))
    np.testing.assert_array_equal(np.asarray(rest.state.inlet.key), np.asarray(full.state.inlet.key))
    from silojax.io import read_results

    d = read_results(tmp_path / "a.h5")
    np.testing.assert_allclose(d["inlet/inserted_volume"], full.samples["inlet/inserted_volume"], rtol=0, atol=0)


def test_bed_height_ignores_a_lone_bouncer():
    from conftest import build

    xs = np.arange(10) * 0.0061 + 0.003
    pos = np.concatenate([np.stack([xs, np.full(10, 0.003)], 1), [[0.03, 0.1]]])
    _, _, st = build(pos, 0.003)
    assert float(sensors.bed_height(st)) == pytest.approx(0.006, rel=1e-12)
    assert float(sensors.bed_height(st, below=0.002)) == 0.0
    p = st.particles
    moving = st.replace(particles=p.replace(integ=p.integ.replace(u=p.integ.u.at[:5, 1].set(-1.0))))
    assert float(sensors.bed_height(moving)) == pytest.approx(0.006)  # 5 at rest + the lone one


def test_forward_derivative_through_a_fill():
    """d(mean wall load over a 0.1 s fill)/d(wall k_n) by jax.jvp — through the inlet's
    insertions, impacts and friction — equals a central difference (h = 1e-5 k_n). (With
    h = 1e-3 k_n the impacts' sensitivity already makes the difference quotient unreliable.)"""
    s = presets.silo_fill(45.0, 60.0, n=30, t_end=1.0, outlet=0.02, width=0.1, height=0.08,
                          variant="fast", band_height=0.03, sample_every=0.5)
    scene, p0, st0 = s.scene, s.params, s.state
    fn = rollouts.steps_function(scene, int(round(0.1 / scene.dt)))

    def load(kn):
        out = fn(p0.replace(pw=p0.pw.replace(kn=kn)), st0)
        return jnp.sum(out.sensors.acc[:, 0]) / out.sensors.steps

    k0 = p0.pw.kn
    v, dv = jax.jvp(load, (k0,), (jnp.ones_like(k0),))
    h = 1e-5 * float(k0)
    fd = (load(k0 + h) - load(k0 - h)) / (2 * h)
    assert float(v) > 0 and np.isfinite(float(dv)) and float(dv) != 0
    assert float(dv) == pytest.approx(float(fd), rel=1e-4)


FILL_OVER = ["silo.width=0.2", "silo.height=0.3", "inlet.lower=[0.0, 0.24]", "inlet.upper=[0.2, 0.3]",
             "inlet.rate=200.0", "inlet.count=300", 'neighbors.strategy="cell-list"', "scene.t_end=0.25",
             "output.every=0.05", "output.chunk_steps=2000"]


def test_a_fill_on_its_active_prefix_equals_the_full_fill(tmp_path, monkeypatch):
    """300 discs queued, about 180 inserted in 0.25 s: the chunks run on the first 128
    slots (``fill_prefix.prefix_slots``, its smallest size lowered for the test), then on all.
    The discrete events (insertions, rebuilds) are the same at every sample, and the
    trajectory equals the full table's to round-off: XLA's arithmetic on a shorter table
    differs in the last bit (1e-16 m/s from 0.07 s), and the collisions in the band and on
    the hopper grow it (measured on 1,200 slots, 256 and 512 of them on the prefix:
    |Δx| = 0, 5e-16, 6e-13, 3.6e-12, 8.4e-12, 8.9e-10 m at 0.15 … 0.4 s)."""
    from silojax import io
    from silojax.config import scenefile

    monkeypatch.setattr(fill_prefix, "PREFIX_MIN", 128)  # (a small table, so that a test is quick)
    s = scenefile.load_scene(scenefile.bundled("silo-fill-small"), FILL_OVER)
    assert fill_prefix.prefix_slots(s.scene, s.params, s.state, 2000) == 128
    got = {}
    for prefix in (True, False):
        r = runner.run(s.scene, s.params, s.state, s.t_end, sample_every=s.sample_every, chunk_steps=2000,
                       out=tmp_path / f"p{prefix}.h5", progress=False, prefix=prefix, log=None)
        got[prefix] = (r, io.read_results(r.path))
    (ra, a), (_, b) = got[True], got[False]
    assert int(ra.state.inlet.inserted) > 128  # 128 slots, then the whole table
    assert fill_prefix.prefix_slots(s.scene, s.params, ra.state, 2000) is None
    assert a["particles/position"].shape == b["particles/position"].shape == (5, 300, 2)
    for k in ("particles/active", "counts/rebuilds", "counts/active", "inlet/inserted", "inlet/refused_volume"):
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    np.testing.assert_allclose(a["particles/position"][:4], b["particles/position"][:4], rtol=0, atol=1e-10)
    np.testing.assert_allclose(a["particles/velocity"][:4], b["particles/velocity"][:4], rtol=0, atol=1e-9)
    np.testing.assert_allclose(a["particles/position"], b["particles/position"], rtol=0, atol=1e-8)
    for k in ("walls/pressure", "energy/kinetic_translational", "energy/potential_gravity"):
        np.testing.assert_allclose(a[k][:4], b[k][:4], rtol=1e-8, atol=1e-8 * np.abs(b[k]).max(), err_msg=k)
    assert np.abs(b["walls/pressure"][-1]).max() > 0  # discs reached the hopper
