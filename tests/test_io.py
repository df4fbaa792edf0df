"""Runner output: HDF5 layout, XDMF, checkpoint/resume equality, kill safety, diagnosis."""
import dataclasses

import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import build

from silojax import io
from silojax.dem import checkpoints, materials, rollouts, runner, sensors
from silojax.silo import scenes


@pytest.fixture(scope="module")
def small_bin():
    return scenes.vertical_bin(60, width=0.05, neighbor="cell-list", wall_bins=4)


def test_hdf5_layout_and_xdmf(tmp_path, small_bin):
    scene, params, st = small_bin
    out = tmp_path / "r.h5"
    res = runner.run(scene, params, st, 0.02, sample_every=0.005, out=out, progress=False)
    with h5py.File(out) as f:
        T, N, B = 4, scene.n, scene.n_bins
        assert f["time"].shape == (T,)
        np.testing.assert_allclose(f["time"][...], [0.005, 0.01, 0.015, 0.02], rtol=2e-3)
        for k, shape in {"particles/position": (T, N, 2), "particles/velocity": (T, N, 2),
                         "particles/angular_velocity": (T, N), "particles/angle": (T, N),
                         "particles/radius": (T, N), "particles/species": (T, N),
                         "particles/layer": (T, N), "particles/active": (T, N),
                         "walls/normal_force": (T, B), "walls/tangential_force": (T, B),
                         "walls/force": (T, B, 2), "walls/pressure": (T, B), "walls/shear_stress": (T, B),
                         "walls/bin_length": (B,), "walls/a": (3, 2),
                         "energy/kinetic_translational": (T,), "energy/elastic": (T,),
                         "counts/active": (T,)}.items():
            assert f[k].shape == shape, k
            assert not f[k].is_virtual
        assert "json" in f["scene"].attrs
        np.testing.assert_allclose(f["walls/pressure"][...],
                                   f["walls/normal_force"][...] / (f["walls/bin_length"][...] * scene.thickness))
        np.testing.assert_allclose(f["particles/position"][-1], np.asarray(res.state.position))
    assert not (tmp_path / "r.h5.d").exists()
    # the XDMF: per sample, the particles (velocity one 3-vector) and the walls' B bins as
    # line cells carrying that sample's pressure row
    import xml.etree.ElementTree as ET

    root = ET.fromstring((tmp_path / "r.xdmf").read_text())
    steps = root.find("Domain/Grid").findall("Grid")
    assert len(steps) == 4 and [float(g.find("Time").get("Value")) for g in steps] == pytest.approx(
        [0.005, 0.01, 0.015, 0.02], rel=2e-3)
    parts, walls = steps[2].findall("Grid")
    vel = next(a for a in parts.findall("Attribute") if a.get("Name") == "velocity")
    assert vel.get("AttributeType") == "Vector" and vel.find("DataItem").get("Dimensions") == f"{N} 3"
    topo = walls.find("Topology")
    assert topo.get("TopologyType") == "Polyline" and int(topo.get("NumberOfElements")) == B
    xy = np.array(walls.find("Geometry/DataItem").text.split(), float).reshape(2 * B, 2)
    with h5py.File(out) as f:
        np.testing.assert_allclose(xy, np.concatenate([f["walls/bin_start"][...], f["walls/bin_end"][...]]))
    p = next(a for a in walls.findall("Attribute") if a.get("Name") == "wall pressure")
    assert p.get("Center") == "Cell" and p.find("DataItem/DataItem").text.split()[0] == "2"  # the sample's row


def test_wall_force_is_mean_over_sample_interval(small_bin):
    """The recorded wall force is the mean of the per-step forces of the interval."""
    scene, params, st = small_bin
    res = runner.run(scene, params, st, 0.004, sample_every=0.004, progress=False)
    s = sensors.cleared(st)
    n = int(round(0.004 / scene.dt))
    per_step = []
    for _ in range(n):
        s2 = rollouts.rollout(scene, params, s, 1)
        per_step.append(np.asarray(s2.sensors.acc - s.sensors.acc)[:, 0])
        s = s2
    np.testing.assert_allclose(res.samples["walls/normal_force"][0], np.mean(per_step, 0), rtol=1e-9, atol=1e-12)


def test_resume_equals_uninterrupted(tmp_path, small_bin):
    scene, params, st = small_bin
    full = runner.run(scene, params, st, 0.03, sample_every=0.005, out=tmp_path / "full.h5",
                      chunk_steps=1, progress=False)
    ck = tmp_path / "ck.npz"
    runner.run(scene, params, st, 0.015, sample_every=0.005, out=tmp_path / "part.h5",
               checkpoint=ck, chunk_steps=1, progress=False)
    resumed = runner.run(scene, params, st, 0.03, sample_every=0.005, out=tmp_path / "part.h5",
                         checkpoint=ck, resume=True, chunk_steps=1, progress=False)
    for a, b in zip(np.asarray(full.state.particles.integ.q), np.asarray(resumed.state.particles.integ.q)):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(np.asarray(full.state.contacts.hist_pp), np.asarray(resumed.state.contacts.hist_pp))
    fa, fb = io.read_results(tmp_path / "full.h5"), io.read_results(tmp_path / "part.h5")
    np.testing.assert_array_equal(fa["time"], fb["time"])
    np.testing.assert_array_equal(fa["particles/position"], fb["particles/position"])
    np.testing.assert_array_equal(fa["walls/normal_force"], fb["walls/normal_force"])


def test_a_checkpoint_written_before_state_checks_still_loads(tmp_path, small_bin):
    """The in-run checks', the wall sensors', the contacts' and the particles' fields were
    State's own before ``State.checks``, ``State.sensors``, ``State.contacts`` and
    ``State.particles``: a checkpoint with the old keys (``.fail_code``, ``.sensor_acc``,
    ``.nbr_idx``, ``.hist_pp``, the jax-md list under ``.nbrs.``, ``.radius``, the
    integrator's levels under ``.integ.``) loads into the new structure with its values."""
    scene, params, st = small_bin
    end = runner.run(scene, params, st, 0.005, sample_every=0.005, progress=False).state
    # springs, a build count and list positions unlike the template's, so that each must come from the file
    c, rng = end.contacts, np.random.default_rng(0)
    nb = dataclasses.replace(c.nbrs, reference_position=c.nbrs.reference_position + 1e-4)
    end = end.replace(contacts=c.replace(hist_pp=jnp.asarray(rng.normal(size=c.hist_pp.shape)), nbrs=nb,
                                         hist_pw=jnp.asarray(rng.normal(size=c.hist_pw.shape)),
                                         ref_pos=end.position, n_rebuilds=c.n_rebuilds + 7))
    leaves = checkpoints.state_leaves(end)
    was = {".sensors.acc": ".sensor_acc", ".sensors.steps": ".sensor_steps", ".contacts.idx": ".nbr_idx"}

    def old_key(k):
        for sub in (".checks.", ".contacts.", ".particles."):
            if k.startswith(sub):
                return was.get(k, "." + k[len(sub):])
        return was.get(k, k)

    old = {old_key(k): v for k, v in leaves.items()}
    assert ".fail_step" in old and ".sensor_acc" in old and ".checks.fail_step" not in old
    assert ".nbr_idx" in old and ".hist_pp" in old and ".nbrs.idx" in old and ".contacts.nbrs.idx" not in old
    assert ".radius" in old and ".park" in old and ".integ.q" in old and ".particles.integ.q" not in old
    io.save_checkpoint(tmp_path / "old.npz", old, checkpoints.checkpoint_meta(scene, end, 1))
    back, _ = checkpoints.load_checkpoint(tmp_path / "old.npz", st)
    assert int(back.checks.fail_step) == int(end.checks.fail_step) == 0 and int(back.step) == int(end.step) > 0
    assert float(back.checks.max_overlap_seen) == float(end.checks.max_overlap_seen) > 0
    assert float(back.checks.ke_limit) == float(end.checks.ke_limit)
    np.testing.assert_array_equal(np.asarray(back.sensors.acc), np.asarray(end.sensors.acc))
    assert int(back.sensors.steps) == int(end.sensors.steps) > 0 and np.abs(np.asarray(end.sensors.acc)).sum() > 0
    for a, b in zip(jax.tree.leaves(back.contacts), jax.tree.leaves(end.contacts)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    for a, b in zip(jax.tree.leaves(back.particles), jax.tree.leaves(end.particles)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert not np.array_equal(np.asarray(back.particles.integ.q), np.asarray(st.particles.integ.q))
    assert int(back.contacts.n_rebuilds) == int(st.contacts.n_rebuilds) + 7
    assert not np.array_equal(np.asarray(back.contacts.nbrs.reference_position),
                              np.asarray(st.contacts.nbrs.reference_position))


def test_a_checkpoint_of_another_kind_of_state_is_refused_by_name(tmp_path, small_bin):
    """A checkpoint (or a cached bed) without the template's jax-md list, e.g. written by the
    same scene with all-pairs contacts, is a ResultsError naming the missing leaf, not a KeyError."""
    scene, params, st = small_bin
    leaves = {k: v for k, v in checkpoints.state_leaves(st).items() if not k.startswith(".contacts.nbrs.")}
    io.save_checkpoint(tmp_path / "dense.npz", leaves, checkpoints.checkpoint_meta(scene, st, 1))
    with pytest.raises(io.ResultsError, match=r"another kind of state: it has no \.contacts\.nbrs\."):
        checkpoints.load_checkpoint(tmp_path / "dense.npz", st)


def test_killed_run_leaves_valid_file(tmp_path, small_bin):
    """Between chunks OUT.h5 is complete (virtual datasets over finished chunks; re-made
    after every chunk with ``index_every=0``)."""
    scene, params, st = small_bin
    w = io.ResultWriter(tmp_path / "k.h5", "{}", runner.wall_static(scene, params), index_every=0.0)
    res = runner.run(scene, params, st, 0.01, sample_every=0.005, progress=False)
    w.append({k: v[:1] for k, v in res.samples.items()})
    w.append({k: v[1:] for k, v in res.samples.items()})
    # no finalize(): as if the process were killed here, mid-way through the next chunk
    (w.dir / "chunk_00002.h5.tmp").write_bytes(b"half-written garbage")
    d = io.read_results(tmp_path / "k.h5")
    np.testing.assert_array_equal(d["particles/position"], res.samples["particles/position"])
    assert d["time"].shape == (2,)


def test_resume_takes_chunks_the_index_does_not_hold_yet(tmp_path, small_bin):
    """The index lags the chunk folder by up to ``index_every`` s; a resumed writer counts
    every finished chunk in the folder, not only those the index holds."""
    scene, params, st = small_bin
    res = runner.run(scene, params, st, 0.015, sample_every=0.005, progress=False)
    w = io.ResultWriter(tmp_path / "k.h5", "{}", runner.wall_static(scene, params), index_every=1e9)
    for i in range(3):
        w.append({k: v[i:i + 1] for k, v in res.samples.items()})
    assert io.read_results(tmp_path / "k.h5")["time"].shape == (1,)  # indexed after the first only
    w2 = io.ResultWriter(tmp_path / "k.h5", "{}", runner.wall_static(scene, params), keep_samples=3)
    assert w2.n_samples == 3
    w2.finalize()
    np.testing.assert_array_equal(io.read_results(tmp_path / "k.h5")["particles/position"],
                                  res.samples["particles/position"])


def test_unstable_run_stops_with_diagnosis(tmp_path):
    """dt far beyond the bound (guard switched off): the run stops, names the step and the
    particle, and keeps the last good state."""
    law = materials.make_law(1e4, model="frictionless", damping=0.0)
    pos = [[0.0, 0.0], [0.0099, 0.0]]
    scene, params, st = build(pos, 0.005, pp=law, dt=2e-3)
    ck = tmp_path / "ck.npz"
    with pytest.raises(runner.SimulationUnstable) as ei:
        runner.run(scene, params, st, 1.0, sample_every=2e-3, checkpoint=ck, guard=False,
                   progress=False)
    e = ei.value
    assert e.step >= 1 and e.particle in (0, 1)
    assert "step" in str(e) and "particle" in str(e) and e.check in str(e)
    assert bool(jnp.all(jnp.isfinite(e.state.particles.integ.q)))
    assert int(e.state.step) == e.step - 1
    restored, _ = checkpoints.load_checkpoint(ck, st)
    np.testing.assert_array_equal(np.asarray(restored.particles.integ.q), np.asarray(e.state.particles.integ.q))


def test_blow_up_with_cell_list_is_reported_not_reallocated(tmp_path):
    """A blown-up chunk also overflows the cell list; the runner reports the failure."""
    scene, params, st = scenes.vertical_bin(60, width=0.05, neighbor="cell-list", dt=2e-4)
    with pytest.raises(runner.SimulationUnstable):
        runner.run(scene, params, st, 0.2, sample_every=0.01, guard=False, progress=False, log=None)


def test_resume_refuses_another_scene(tmp_path, small_bin):
    scene, params, st = small_bin
    ck = tmp_path / "ck.npz"
    runner.run(scene, params, st, 0.005, sample_every=0.005, checkpoint=ck, progress=False)
    other = scene.replace(max_overlap=0.4)
    with pytest.raises(ValueError, match="another scene"):
        runner.run(other, params, st, 0.01, sample_every=0.005, checkpoint=ck, resume=True, progress=False)


def test_float32_cell_list_rebuilds_and_keeps_time(small_bin):
    scene, params, st = scenes.vertical_bin(60, width=0.05, neighbor="cell-list", dtype="float32", skin=2e-4)
    assert st.particles.integ.q.dtype == jnp.float32
    end = rollouts.rollout(scene, params, st, 3000)
    assert int(end.contacts.n_rebuilds) > 0 and int(end.checks.fail_code) == 0
    assert end.particles.integ.q.dtype == jnp.float32
    assert float(end.time) == pytest.approx(3000 * scene.dt, rel=1e-6)


def test_guard_refuses_before_running():
    law = materials.make_law(1e4, model="frictionless", damping=0.0)
    scene, params, st = build([[0.0, 0.0], [0.0099, 0.0]], 0.005, pp=law, dt=2e-3)
    from silojax.dem.stability import UnstableSetup

    with pytest.raises(UnstableSetup, match="exceeds the stable bound"):
        runner.run(scene, params, st, 1.0, progress=False)


def test_results_dir_finds_the_project_root(tmp_path, monkeypatch):
    """Notebooks write under the project's results/, from any folder below it; the variable wins."""
    (tmp_path / "proj" / "notebooks").mkdir(parents=True)
    (tmp_path / "proj" / "pyproject.toml").write_text("")
    monkeypatch.delenv("SILOJAX_RESULTS", raising=False)
    monkeypatch.chdir(tmp_path / "proj" / "notebooks")
    assert io.results_dir("notebooks/02") == (tmp_path / "proj" / "results" / "notebooks" / "02").resolve()
    assert (tmp_path / "proj" / "results" / "notebooks" / "02").is_dir()
    monkeypatch.setenv("SILOJAX_RESULTS", str(tmp_path / "elsewhere"))
    assert io.results_dir("x") == tmp_path / "elsewhere" / "x"


def test_chunks_have_one_length_where_a_divisor_allows():
    """One chunk length, so one compiled chunk program, where a divisor of the sample count is
    at least half the wanted length; otherwise the wanted length and a shorter last chunk."""
    assert runner.even_chunks(35, 2) == 1 and runner.even_chunks(34, 2) == 2
    assert runner.even_chunks(36, 10) == 9 and runner.even_chunks(37, 12) == 12
    assert runner.even_chunks(3, 10) == 10  # one chunk anyway
