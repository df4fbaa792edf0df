"""Batched sweeps (silojax.sweep, ``silojax sweep``): each case of one compiled, vmapped run
equals its own single run; a failing case is held and the others go on; bad sweeps are
refused with the field and values."""
import dataclasses
import json

import h5py
import numpy as np
import pytest

from silojax import cli, io
from silojax import sweep as sw
from silojax.config import scenefile

BIN = """
[scene]
t_end = 0.05
dt = 2e-5
gravity = [0.0, -9.81]
[contact]
model = "cundall-strack"
kn = 2.8e4
kt = 2.5e4
friction = 0.33
restitution = 0.5
[neighbors]
strategy = "cell-list"
[[walls]]
name = "left"
start = [0.0, 0.2]
end = [0.0, 0.0]
segments = 4
[[walls]]
name = "floor"
start = [0.0, 0.0]
end = [0.05, 0.0]
segments = 4
[[walls]]
name = "right"
start = [0.05, 0.0]
end = [0.05, 0.2]
segments = 4
[[particle_blocks]]
lower = [0.0, 0.004]
upper = [0.05, 0.12]
radius = 0.003
density = 1033.0
count = 30
seed = 1
[output]
every = 0.005
"""


def scene_file(tmp_path, sweep='"contact.kn" = [2e4, 4e4]\n"contact.friction" = [0.2, 0.5]\nzip = true', body=BIN):
    p = tmp_path / "bin.toml"
    p.write_text(body + ("\n[sweep]\n" + sweep if sweep is not None else ""))
    return p


def test_cases_product_and_zip():
    assert sw.cases({"a": [1, 2], "b": [3, 4, 5]}) == [{"a": a, "b": b} for a in (1, 2) for b in (3, 4, 5)]
    assert sw.cases({"a": [1, 2], "b": [3, 4]}, zip_=True) == [{"a": 1, "b": 3}, {"a": 2, "b": 4}]
    with pytest.raises(sw.SweepError, match="one length"):
        sw.cases({"a": [1, 2], "b": [3]}, zip_=True)
    with pytest.raises(sw.SweepError, match="repeats a case"):
        sw.cases({"a": [1, 1]})
    with pytest.raises(sw.SweepError, match="non-empty list"):
        sw.cases({"a": []})
    assert sw.case_name({"silo.angle": 45.0, "inlet.rate": 32.0, "contact.kn": 2e4}) == \
        "angle=45_rate=32_contact.kn=20000"


def test_each_case_equals_its_single_run(tmp_path):
    """Two cases (k_n, μ zipped) with a cell list whose batch-wide rebuild is taken: every
    sample of each case's file equals `silojax run` of that case to 1e-10 (float64)."""
    path = scene_file(tmp_path)
    setups, values = sw.scene_file_cases(path)
    b = sw.batch(setups, values)
    assert b.scene.neighbor == "cell-list"
    res = sw.run(b, tmp_path / "sweep", progress=False, log=None)
    assert [c.status for c in res.cases] == ["done", "done"]
    finals = []
    for c, v in zip(res.cases, values):
        single = scenefile.load_scene(_plain(path), [f"{k}={x}" for k, x in v.items()]).run(
            out=tmp_path / f"{c.name}-single.h5", progress=False, log=None)
        got, want = io.read_results(c.path), io.read_results(single.path)
        assert got["time"].shape == want["time"].shape and len(got["time"]) == 10
        assert int(got["counts/rebuilds"][-1]) > 0  # the rebuild decision was taken in the run
        for key in ("particles/position", "particles/velocity", "walls/pressure", "energy/kinetic_translational"):
            np.testing.assert_allclose(got[key], want[key], rtol=0, atol=1e-10 * max(1.0, np.abs(want[key]).max()),
                                       err_msg=f"{c.name} {key}")
        assert got["scene"]["sweep"]["values"] == v
        with h5py.File(c.path) as f:
            assert f.attrs["sweep_status"] == "done"
        finals.append(got["particles/position"][-1])
    # the cases really differ (the batch carried each case's own k_n and μ)
    assert np.abs(finals[0] - finals[1]).max() > 1e-6


def _plain(path):
    """The scene file without its [sweep] table (a plain `silojax run` input)."""
    text = path.read_text().split("\n[sweep]")[0]
    p = path.with_name("plain.toml")
    p.write_text(text)
    return p


def test_a_failing_case_is_held_and_the_others_go_on(tmp_path):
    """One case's disc is top disc is shot out of the domain at 10 m/s: that case stops with its reason
    (in the summary and its file), held at its last good state; the other case's results
    equal a batch without it."""

    path = scene_file(tmp_path)
    setups, values = sw.scene_file_cases(path)
    st = setups[1].state
    top = int(np.argmax(np.asarray(st.position[:, 1])))
    p = st.particles
    setups[1] = dataclasses.replace(setups[1], state=st.replace(particles=p.replace(
        integ=p.integ.replace(u=p.integ.u.at[top, 1].set(10.0)))))
    res = sw.run(sw.batch(setups, values), tmp_path / "sweep", progress=False, log=None, guard=False)
    good, failed = res.cases
    assert good.status == "done" and failed.status == "failed"
    assert "left the domain" in failed.reason or "blow-up" in failed.reason
    dg, df = io.read_results(good.path), io.read_results(failed.path)
    assert len(dg["time"]) == 10 and 0 < len(df["time"]) < 10
    assert np.isfinite(df["particles/position"]).all()
    with h5py.File(failed.path) as f:
        assert f.attrs["sweep_status"] == "failed" and f"particle {top}" in f.attrs["sweep_reason"]
    # held: its state did not move after the failure, and the step it failed at is recorded
    held = sw.member(res.state, 1)
    assert int(held.checks.fail_code) != 0 and int(held.step) == int(held.checks.fail_step) - 1
    alone = sw.run(sw.batch(setups[:1], values[:1]), tmp_path / "alone", progress=False, log=None)
    np.testing.assert_allclose(dg["particles/position"], io.read_results(alone.cases[0].path)["particles/position"],
                               rtol=0, atol=1e-10)
    rows = [sw.case_row(c) for c in res.cases]
    csv, md = sw.write_summary(tmp_path / "sweep", rows)
    text = csv.read_text()
    assert "failed" in text and "p_floor_Pa" in text
    assert np.isfinite(rows[0]["p_floor_Pa"]) and rows[0]["p_floor_Pa"] > 0


def test_sweep_table_errors(tmp_path):
    with pytest.raises(sw.SweepError, match=r"no \[sweep\] table"):
        sw.scene_file_cases(scene_file(tmp_path, sweep=None))
    with pytest.raises(sw.SweepError, match="SECTION.KEY"):
        sw.scene_file_cases(scene_file(tmp_path, sweep='"kn" = [1, 2]'))
    with pytest.raises(sw.SweepError, match="non-empty list"):
        sw.scene_file_cases(scene_file(tmp_path, sweep='"contact.kn" = 2e4'))
    with pytest.raises(sw.SweepError, match="zip"):
        sw.scene_file_cases(scene_file(tmp_path, sweep='"contact.kn" = [2e4]\nzip = "yes"'))
    # a case's value is checked like the file: the field, the value and the range
    with pytest.raises(sw.SweepError, match=r"case contact.kn=-1.*kn"):
        sw.scene_file_cases(scene_file(tmp_path, sweep='"contact.kn" = [2e4, -1.0]'))
    # with dt = "auto" a stiffness sweep changes dt, a static field: refused, with the remedy
    body = BIN.replace("dt = 2e-5", 'dt = "auto"')
    setups, values = sw.scene_file_cases(scene_file(tmp_path, sweep='"contact.kn" = [2e4, 4e4]', body=body))
    with pytest.raises(sw.SweepError, match=r"different static scenes.*dt: .*set the time step explicitly"):
        sw.batch(setups, values)


def test_sweep_refuses_an_unstable_case_before_it_starts(tmp_path):
    from silojax.dem import stability

    setups, values = sw.scene_file_cases(scene_file(tmp_path, sweep='"contact.kn" = [2e4, 4e7]'))
    with pytest.raises(stability.UnstableSetup, match="case contact.kn=4e"):
        sw.run(sw.batch(setups, values), tmp_path / "s", progress=False, log=None)


def test_cli_sweep(tmp_path, capsys):
    path = scene_file(tmp_path)
    out = tmp_path / "out"
    assert cli.main(["sweep", str(path), "-o", str(out), "-q"]) == 0
    rows = (out / "summary.csv").read_text().splitlines()
    assert rows[0].startswith("contact.kn,contact.friction,status") and len(rows) == 3
    assert (out / "pressure.png").stat().st_size > 0
    assert sorted(p.name for p in out.glob("*.h5")) == ["contact.kn=20000_contact.friction=0.2.h5",
                                                         "contact.kn=40000_contact.friction=0.5.h5"]
    # the folder is not overwritten by accident; --resume of a finished sweep adds nothing
    assert cli.main(["sweep", str(path), "-o", str(out), "-q"]) == 2
    assert "--resume" in capsys.readouterr().err
    assert cli.main(["sweep", str(path), "-o", str(out), "-q", "--resume"]) == 0
    assert len(io.read_results(out / "contact.kn=20000_contact.friction=0.2.h5")["time"]) == 10
    # presets: a sweep needs an option with several values; options are checked per case
    assert cli.main(["sweep", "thesis-fill", "--angle", "45", "-o", str(tmp_path / "p")]) == 2
    assert "more than one value" in capsys.readouterr().err
    assert cli.main(["sweep", "thesis-fill", "--angle", "45", "95", "-n", "10", "-o", str(tmp_path / "p")]) == 2
    err = capsys.readouterr().err
    assert "case angle=95" in err and "angle" in err
    assert cli.main(["sweep", str(path), "--angle", "30", "45", "-o", str(tmp_path / "q")]) == 2
    assert "[sweep] table" in capsys.readouterr().err


def test_resume_continues_a_killed_sweep(tmp_path):
    """A sweep killed in its second chunk and resumed ends with the files of an
    uninterrupted one: the chunk in flight is run again, nothing else."""
    path = scene_file(tmp_path)
    setups, values = sw.scene_file_cases(path)
    whole = sw.run(sw.batch(setups, values), tmp_path / "whole", progress=False, log=None, chunk_steps=500)
    calls = []

    def kill(st):  # asked of each case after each chunk: the second chunk dies
        calls.append(1)
        if len(calls) > len(values):
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        sw.run(sw.batch(setups, values), tmp_path / "cut", progress=False, log=None, chunk_steps=500, until=kill)
    resumed = sw.run(sw.batch(setups, values), tmp_path / "cut", progress=False, log=None, chunk_steps=500,
                     resume=True)
    for a, b in zip(whole.cases, resumed.cases):
        da, db = io.read_results(a.path), io.read_results(b.path)
        np.testing.assert_allclose(db["time"], da["time"], rtol=0, atol=1e-12)
        np.testing.assert_allclose(db["particles/position"], da["particles/position"], rtol=0, atol=1e-10)


SHARDED = """
import sys, json
import numpy as np
import silojax
silojax.configure(cpu_devices=2)
import jax
from silojax import io, sweep as sw
setups, values = sw.scene_file_cases(sys.argv[1], ["scene.t_end=0.035"])
out = {}
for d in (1, 2):
    res = sw.run(sw.batch(setups, values), sys.argv[2] + f"/d{d}", progress=False, log=None, devices=d)
    out[d] = [io.read_results(c.path)["particles/position"] for c in res.cases]
print(json.dumps({"devices": len(jax.devices()), "cases": len(values),
                  "max_diff": max(float(np.abs(a - b).max()) for a, b in zip(out[1], out[2])),
                  "spread": float(np.abs(out[1][0] - out[1][-1]).max())}))
"""


def test_sharded_over_two_cpu_devices_equals_one_batch(tmp_path):
    """Three cases split over 2 CPU devices (jax.sharding, one padding case) give each
    case's single-device batch result to 1e-10 (a subprocess: the device count is fixed
    when JAX starts)."""
    import subprocess
    import sys

    path = scene_file(tmp_path, sweep='"contact.kn" = [2e4, 3e4, 4e4]')
    done = subprocess.run([sys.executable, "-c", SHARDED, str(path), str(tmp_path)], capture_output=True,
                          text=True, check=False)
    assert done.returncode == 0, done.stderr[-3000:]
    r = json.loads(done.stdout.strip().splitlines()[-1])
    assert r["devices"] == 2 and r["cases"] == 3
    assert r["max_diff"] < 1e-10 and r["spread"] > 1e-6, r


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def test_two_processes_with_jax_distributed(tmp_path):
    """`silojax sweep --processes 2` on localhost (jax.distributed, CPU): each process runs
    one of the two cases and writes its file; process 0 writes the summary once both are
    done. Every case equals its own one-process run to 1e-10."""
    import subprocess
    import sys

    path = scene_file(tmp_path)
    setups, values = sw.scene_file_cases(path)
    # each case as a batch of one, as each process runs it: one compile, which the processes
    # then read from the persistent compilation cache
    one = [sw.run(sw.batch([s], [v]), tmp_path / f"one{i}", progress=False, log=None).cases[0]
           for i, (s, v) in enumerate(zip(setups, values))]
    out, port = tmp_path / "two", _free_port()
    cmd = [sys.executable, "-m", "silojax.cli", "sweep", str(path), "-o", str(out), "--no-progress",
           "--processes", "2", "--coordinator", f"localhost:{port}", "--process-id"]
    procs = [subprocess.Popen(cmd + [str(i)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for i in (0, 1)]
    done = [p.communicate(timeout=300) for p in procs]
    for p, (_o, e) in zip(procs, done):
        assert p.returncode == 0, e[-3000:]
    assert "process 1 of 2: 1 cases" in done[1][1] and "(2 in the sweep)" in done[1][1]
    assert "wrote 2 case files" in done[0][0]  # process 0 summarises every process's cases
    rows = (out / "summary.csv").read_text().splitlines()
    assert len(rows) == 3 and all(",done," in r for r in rows[1:])
    assert sorted(p.name for p in out.glob("process-*.json")) == ["process-0of2.json", "process-1of2.json"]
    for c in one:
        got, want = io.read_results(out / f"{c.name}.h5"), io.read_results(c.path)
        assert len(got["time"]) == 10
        for key in ("particles/position", "particles/velocity", "walls/pressure"):
            np.testing.assert_allclose(got[key], want[key], rtol=0, atol=1e-10 * max(1.0, np.abs(want[key]).max()),
                                       err_msg=f"{c.name} {key}")


def test_process_cases_and_bad_process_options(tmp_path, capsys):
    assert [sw.process_cases(5, 2, i) for i in (0, 1)] == [[0, 1, 2], [3, 4]]
    assert [sw.process_cases(4, 3, i) for i in range(3)] == [[0, 1], [2], [3]]
    with pytest.raises(sw.SweepError, match="3 processes for 2 cases"):
        sw.process_cases(2, 3, 0)
    with pytest.raises(sw.SweepError, match="expected HOST:PORT"):
        sw.join("localhost", 2, 0)
    path = scene_file(tmp_path)
    for extra, match in [(["--processes", "2"], "go together"), (["--coordinator", "localhost:1"], "go together"),
                         (["--processes", "2", "--process-id", "2", "--coordinator", "localhost:1"], "--process-id in 0 .. 1")]:
        assert cli.main(["sweep", str(path), "-o", str(tmp_path / "x"), "-q"] + extra) == 2
        assert match in capsys.readouterr().err


def test_cases_of_different_particle_counts_are_padded(tmp_path, monkeypatch):
    """A fill swept over its inlet's count (15 and 25 discs, a cell list): one batch of 25
    slots, the smaller case padded with parked discs its inlet never inserts (20 % of the
    slots, said in the log). Its file has its own 15 particles, and equals its single run to
    1e-10. The batch runs its first chunks on the active prefix (16 slots here)."""
    from silojax.dem import fill_prefix

    monkeypatch.setattr(fill_prefix, "PREFIX_MIN", 8)  # (so that 25 slots have a prefix)
    text = scenefile.bundled("silo-fill-small").read_text()
    path = tmp_path / "fill.toml"
    path.write_text(text + '\n[sweep]\n"inlet.count" = [15, 25]\n')
    over = ["scene.t_end=0.3", "inlet.rate=60.0", "output.every=0.05", 'neighbors.strategy="cell-list"']
    setups, values = sw.scene_file_cases(path, over)
    b = sw.batch(setups, values)
    assert b.scene.n == 25 and b.counts == (15, 25) and sw.padding_waste(b) == pytest.approx(0.2)
    assert fill_prefix.prefix_slots(b.scene, b.params, b.state, round(0.05 / b.scene.dt)) == 16  # a sample a chunk
    said = []
    res = sw.run(b, tmp_path / "sweep", progress=False, log=said.append)
    assert any("padded to 25 slots: 20% of the batch's particle slots are padding" in m for m in said)
    assert [int(x) for x in res.state.inlet.inserted] == [15, 25]  # the padding is never inserted
    got = io.read_results(res.cases[0].path)
    assert got["particles/position"].shape == (6, 15, 2) and got["counts/active"][-1] == 15
    single = scenefile.load_scene(_plain(path), over + ["inlet.count=15"]).run(
        out=tmp_path / "single.h5", progress=False, log=None)
    want = io.read_results(single.path)
    for key in ("particles/position", "particles/velocity", "walls/pressure", "energy/kinetic_translational"):
        np.testing.assert_allclose(got[key], want[key], rtol=0, atol=1e-10 * max(1.0, np.abs(want[key]).max()),
                                   err_msg=key)
    assert np.abs(want["walls/pressure"][-1]).max() > 0  # the discs reached the hopper walls
    # a count that differs together with something else is still refused, naming both
    setups[0].scene = dataclasses.replace(setups[0].scene, dt=setups[0].scene.dt / 2)
    with pytest.raises(sw.SweepError, match=r"n: 15 vs 25 .*; dt: "):
        sw.batch(setups, values)


def test_run_cases_runs_only_the_cases_without_results(tmp_path):
    """A study's re-runnable step: the first call runs both cases as one batch and reports
    each; a second call builds and runs nothing; with one results file gone, only that case
    runs (its own batch, its own checkpoint name)."""
    from silojax.config.build import build

    base = scenefile.read_toml(scene_file(tmp_path, sweep=None))
    built = []

    def make(v):
        built.append(v)
        return build(base, overrides=[f"contact.kn={v['contact.kn']}"], base=tmp_path)

    values = [{"contact.kn": 2e4}, {"contact.kn": 4e4}]
    out = tmp_path / "study"
    infos = sw.run_cases(make, values, out, progress=False, log=None)
    names = [sw.case_name(v) for v in values]
    assert [i["file"] for i in infos] == [f"{n}.h5" for n in names] and len(built) == 2
    for n in names:
        info = sw.run_info(out / f"{n}.h5")
        assert info["batch"] == names and info["status"] == "done" and info["steps"] == 2500
        assert info["wall_time_s"] == pytest.approx(info["batch_wall_time_s"] / 2)
    assert not sw.batch_checkpoint(out, names).exists()  # the batch ended: nothing to resume
    assert sw.run_cases(make, values, out, progress=False, log=None) == [] and len(built) == 2
    (out / f"{names[1]}.h5").unlink()
    again = sw.run_cases(make, values, out, progress=False, log=None)
    assert [i["file"] for i in again] == [f"{names[1]}.h5"] and built[2:] == [values[1]]
    assert sw.run_info(out / f"{names[1]}.h5")["batch"] == [names[1]]
    assert sw.run_info(out / "nothere.h5") == {}
    # a batch stopped before its end (results written, no report, its checkpoint there) is
    # neither taken as finished nor started again unasked
    (out / f"{names[1]}.run.json").unlink()
    sw.batch_checkpoint(out, [names[1]]).write_bytes(b"")
    with pytest.raises(sw.SweepError, match=r"was stopped before its end .* resume continues it, force starts it again"):
        sw.run_cases(make, values, out, progress=False, log=None)
    assert len(built) == 3
    assert [i["file"] for i in sw.run_cases(make, values[1:], out, names=names[1:], force=True, progress=False,
                                            log=None)] == [f"{names[1]}.h5"]
    assert not sw.batch_checkpoint(out, [names[1]]).exists() and sw.run_info(out / f"{names[1]}.h5")["steps"] == 2500
    with pytest.raises(sw.SweepError, match="1 names for 2 cases"):
        sw.run_cases(make, values, out, names=["a"], log=None)
    with pytest.raises(sw.SweepError, match="cases share a results file: a "):
        sw.run_cases(make, values, out, names=["a", "a"], log=None)
