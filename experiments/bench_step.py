"""Benchmark of the DEM step: particle-steps per second on settled beds.

For beds of 1,000 and 7,500 discs (Table 4.1 mix in a flat-bottomed bin; float64 and
float32; frictionless and Cundall–Strack friction with history) it measures compile time,
steady-state particle-steps/s (best of several timed chunks, after a settling run) and the
peak resident memory of the process. Each configuration runs in its own subprocess so
memory and compile caches do not mix. Results: results/bench/bench_step.json and .md.

    python experiments/bench_step.py            # the full table (about 5 minutes)
    python experiments/bench_step.py --quick    # 300 discs only (a smoke run)
    python experiments/bench_step.py --phases static fill --n 7500   # where a step's time goes
    python experiments/bench_step.py --phases static --settle 50000  # ... on bench_lammps.py's bed
    python experiments/bench_step.py --walls-ab static discharge     # the walls' list, A/B

``--phases`` times each piece of a step alone (``phases``) on a settled bed, a filling silo
and a discharge, and writes results/bench/bench_phases.json and .md (docs/performance.md).
``--walls-ab`` times the runner's chunk with the walls' list against the wall terms over
every particle, alternated on the same states (``walls_ab``): results/bench/bench_walls.md.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

OUT = Path(__file__).resolve().parents[1] / "results" / "bench"


def bed_scene(n: int, dtype: str = "float64", friction: bool = True):
    """The benchmark's bin of ``n`` discs on a lattice (Table 4.1 stiffness, e = 0.5, with
    or without Cundall–Strack friction), jax-md cell list: (scene, params, state)."""
    from silojax.dem import materials
    from silojax.silo import scenes

    model = "cundall-strack" if friction else "frictionless"
    pp = materials.make_law(2.8322e4, 2.5740e4 if friction else 0.0, 0.33, restitution=0.5, model=model)
    pw = materials.make_law(5.6645e4, 4.5314e4 if friction else 0.0, 0.35, restitution=0.5, model=model)
    width = 0.4 if n > 2000 else 0.1 * max(1, round((n / 300) ** 0.5))
    return scenes.vertical_bin(n, width=width, pp=pp, pw=pw, neighbor="cell-list", dtype=dtype)


def one(n: int, dtype: str, friction: bool, steps: int, repeats: int, dump: str | None = None,
        settle_steps: int = 4000, state_file: str | None = None) -> dict:
    """Compile time and best particle-steps/s of ``steps``-step chunks on the bed of ``n``
    discs after ``settle_steps`` steps from its lattice. ``state_file``: that bed's whole
    state, loaded from there when the file exists, else saved there after settling (so
    several processes time one bed, settled once). ``dump`` saves the bed (arrays, walls,
    laws, Δt, skin) to an .npz for another code to run it (bench_lammps.py)."""
    import jax
    import numpy as np

    import silojax

    silojax.configure(x64=dtype == "float64")

    from silojax.dem import capacity, checkpoints, engine, runner

    scene, params, st = bed_scene(n, dtype, friction)
    fn = runner.chunk_function(scene, steps, 1, False)
    t0 = time.perf_counter()
    compiled = fn.lower(params, st).compile()
    t_compile = time.perf_counter() - t0
    if state_file and Path(state_file).exists():
        st, _ = checkpoints.load_checkpoint(state_file, st)
    else:  # settle (lattice -> bed); overflow handled by the runner
        res = runner.run(scene, params, st, settle_steps * scene.dt, sample_every=min(1000, settle_steps) * scene.dt,
                         progress=False, particles=False, log=None)
        st = res.state
        if state_file:
            checkpoints.save_checkpoint(state_file, scene, st)
    if dump:
        law = lambda c: dict({k: float(getattr(c, k)) for k in ("kn", "kt", "damping", "damping_t", "mu")},  # noqa: E731
                             damping_is_ratio=bool(c.damping_is_ratio), model=c.model)
        np.savez(dump, position=np.asarray(st.position), velocity=np.asarray(st.velocity),
                 omega=np.asarray(st.omega), radius=np.asarray(st.particles.radius), mass=np.asarray(st.particles.mass),
                 wall_a=np.asarray(params.wall_a), wall_b=np.asarray(params.wall_b), gravity=np.asarray(params.gravity),
                 dt=scene.dt, skin=scene.skin, thickness=scene.thickness,
                 pp=json.dumps(law(params.pp)), pw=json.dumps(law(params.pw)))
    fn = runner.chunk_function(scene, steps, 1, False)
    compiled = fn.lower(params, st).compile()
    times, advanced = [], 0
    for _ in range(repeats):
        t0 = time.perf_counter()
        st2, _ = compiled(params, st)
        jax.block_until_ready(st2)
        times.append(time.perf_counter() - t0)
        if (st2.contacts.nbrs is not None and bool(st2.contacts.nbrs.did_buffer_overflow)) or engine.near_overflowed(st2):
            st = capacity.grow_neighbor_list(scene, params, st.replace(contacts=st.contacts.replace(
                near_count=st2.contacts.near_count)))
            compiled = runner.chunk_function(scene, steps, 1, False).lower(params, st).compile()
            times.pop()  # that chunk was run again with more slots: neither its time nor its steps count
            continue
        st = st2
        advanced += steps
    best = min(times)
    m = np.asarray(st.particles.mass)
    return {
        "n": n, "dtype": dtype, "friction": friction, "steps_per_chunk": steps,
        "compile_s": t_compile, "best_chunk_s": best, "median_chunk_s": sorted(times)[len(times) // 2],
        "particle_steps_per_s": n * steps / best,
        "particle_steps_per_s_median": n * steps / sorted(times)[len(times) // 2],
        "steps_advanced": advanced, "neighbor_slots": int(st.contacts.idx.shape[1]), "rebuilds": int(st.contacts.n_rebuilds),
        "y_centre_of_mass": float(np.sum(m * np.asarray(st.position)[:, 1]) / np.sum(m)),
        "dt": scene.dt,
        "peak_rss_MiB": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


def phases(scene, params, st, steps: int = 200, reps: int = 3, out_dir=None) -> dict:
    """Per-phase cost of a step at state ``st`` (ms per call), with how often each runs per
    step. Each piece is jitted alone; the per-step pieces are timed as loops of ``steps``
    calls. On a shared machine the speed drifts by up to 2× over seconds, so every piece is
    timed once per round, ``reps`` rounds, and the best of each is kept.

    The pieces: the whole step; ``advance`` (force, integration, in-run checks, wall sums);
    the force kernel and its pair and wall terms; the wall sums; the rebuild test; jax-md's
    update; the history remap; the inlet and outlet blocks; a sample record; a chunk as the
    runner compiles it (samples in a scan); and, from a ``runner.run`` of a few chunks, the
    host's time between chunks (results to NumPy, checks, a checkpoint) and an HDF5 append.
    """
    import jax
    import jax.numpy as jnp
    import numpy as np

    from silojax import io
    from silojax.dem import engine, integrate, neighbors, rollouts, runner, sensors

    fns = engine.make_step(scene)
    implicit = integrate.implicit_damping(scene.integrator)
    loop = lambda f: jax.jit(lambda p, s: jax.lax.fori_loop(0, steps, lambda i, x: f(p, x), s))  # noqa: E731
    nudge = lambda s, v: s.replace(particles=s.particles.replace(  # noqa: E731
        integ=s.particles.integ.replace(u=s.particles.integ.u + 1e-300 * v)))

    # every output a step uses is kept (forces, new springs, overlap ratios), so that XLA
    # cannot drop part of the work as unused
    def force(p, s):
        i = s.particles.integ
        f, (hp, hw), aux = engine.DEMDynamics(scene, p, s).force(i.q, i.u, (s.contacts.hist_pp, s.contacts.hist_pw))
        return nudge(s, f).replace(contacts=s.contacts.replace(hist_pp=hp, hist_pw=hw),
                                   checks=s.checks.replace(max_overlap_seen=jnp.max(aux.overlap_ratio)))

    def pairs(p, s):
        i = s.particles.integ
        F, tau, hp, ratio, _ = engine.pair_terms(scene, p, s, i.q, i.u, s.contacts.hist_pp, implicit)
        return nudge(s, jnp.concatenate([F, tau[:, None]], 1)).replace(
            contacts=s.contacts.replace(hist_pp=hp), checks=s.checks.replace(max_overlap_seen=jnp.max(ratio)))

    def walls(p, s):
        i = s.particles.integ
        F, tau, hw, ratio, _ = engine.wall_terms(scene, p, s, i.q, i.u, s.contacts.hist_pw, implicit)
        return nudge(s, jnp.concatenate([F, tau[:, None]], 1)).replace(
            contacts=s.contacts.replace(hist_pw=hw), checks=s.checks.replace(max_overlap_seen=jnp.max(ratio)))

    def force_and_sums(p, s):
        i = s.particles.integ
        f, (hp, hw), aux = engine.DEMDynamics(scene, p, s).force(i.q, i.u, (s.contacts.hist_pp, s.contacts.hist_pw))
        acc = s.sensors.acc + engine.wall_sums(scene, aux, i.u, implicit)
        return nudge(s, f).replace(contacts=s.contacts.replace(hist_pp=hp, hist_pw=hw),
                                   checks=s.checks.replace(max_overlap_seen=jnp.max(aux.overlap_ratio)),
                                   sensors=s.sensors.replace(acc=acc))

    # name -> (function, arguments, calls per timing)
    pieces = {"step": (loop(fns.step), (params, st), steps), "advance": (loop(fns.advance), (params, st), steps),
              "force": (loop(force), (params, st), steps)}
    if scene.n > 1:
        pieces["pair_terms"] = (loop(pairs), (params, st), steps)
    if scene.n_walls:
        pieces["wall_terms"] = (loop(walls), (params, st), steps)
        pieces["force_and_wall_sums"] = (loop(force_and_sums), (params, st), steps)
    pieces["needs_rebuild"] = (loop(lambda p, s: nudge(s, fns.needs_rebuild(s).astype(s.particles.integ.u.dtype))),
                               (params, st), steps)
    if scene.neighbor == "cell-list":
        origin = jnp.asarray(scene.origin, st.position.dtype)
        upd = jax.jit(lambda s: s.contacts.nbrs.update(s.position - origin))
        pieces["jaxmd_update"] = (upd, (st,), 1)
        remap = jax.jit(lambda s, idx: neighbors.remap_history(s.contacts.idx, s.contacts.hist_pp, idx, scene.n))
        pieces["history_remap"] = (remap, (st, upd(st).idx), 1)
    if scene.inlet_blocks is not None:
        pieces["inlet_block"] = (jax.jit(fns.insert), (params, st), 1)
    if scene.outlet_blocks is not None:
        pieces["outlet_block"] = (jax.jit(fns.outlet), (params, st), 1)
    pieces["sample_record"] = (jax.jit(lambda p, s: runner.sample_record(scene, p, sensors.cleared(s))), (params, st), 1)
    pieces["chunk"] = (runner.chunk_function(scene, steps, 1, True), (params, st), steps)
    best = {k: float("inf") for k in pieces}
    for f, args, _ in pieces.values():
        jax.block_until_ready(f(*args))
    for _ in range(reps):
        for k, (f, args, calls) in pieces.items():
            t0 = time.perf_counter()
            jax.block_until_ready(f(*args))
            best[k] = min(best[k], (time.perf_counter() - t0) / calls)
    row = {"n": scene.n, "active": int(np.sum(np.asarray(st.particles.active))), "K": int(st.contacts.idx.shape[1])}
    row.update({f"{k}_ms": 1e3 * v for k, v in best.items()})
    if scene.n_walls:
        row["wall_sums_ms"] = row.pop("force_and_wall_sums_ms") - row["force_ms"]
    # the rest of advance: the integrator's arithmetic, parking and the in-run checks
    row["integration_and_checks_ms"] = row["advance_ms"] - row["force_ms"] - row.get("wall_sums_ms", 0.0)
    row["chunk_ms_per_step"] = row.pop("chunk_ms")
    end = rollouts.steps_function(scene, steps)(params, st)
    row["rebuilds_per_step"] = (int(end.contacts.n_rebuilds) - int(st.contacts.n_rebuilds)) / steps
    if scene.inlet_blocks is not None:
        row["inlet_blocks_per_step"] = 1.0 / scene.inlet_blocks.every
    if scene.outlet_blocks is not None:
        row["outlet_blocks_per_step"] = 1.0 / scene.outlet_blocks.every
    if out_dir is not None:
        # the runner's own loop: 3 chunks of one sample; what is not compute is the host's
        ck = Path(out_dir) / "phase.checkpoint.npz"
        t_end = float(st.time) + 3 * steps * scene.dt
        kw = dict(sample_every=steps * scene.dt, chunk_steps=steps, progress=False, log=None, guard=False)
        runner.run(scene, params, st, t_end, checkpoint=ck, **kw)  # compiled and warm
        t0 = time.perf_counter()
        res = runner.run(scene, params, st, t_end, checkpoint=ck, **kw)
        row["between_chunks_ms"] = 1e3 * (time.perf_counter() - t0 - res.wall_time) / 3
        w = io.ResultWriter(Path(out_dir) / "phase.h5", "{}", runner.wall_static(scene, params), index_every=0.0)
        recs = {k: v[:1] for k, v in res.samples.items()}
        t0 = time.perf_counter()
        for _ in range(reps):
            w.append(recs)
        row["hdf5_append_ms"] = 1e3 * (time.perf_counter() - t0) / reps
        w.finalize()
    return row


def phase_states(which: str, n: int, settle: int = 4000):
    """(scene, params, state) of a phase profile: ``static`` the frictional bed of the table,
    ``settle`` steps after release from its lattice (50,000: the bed of bench_lammps.py);
    ``fill`` the thesis fill (``fast``, 45°, 172 ml/s) 0.2 s in, discs raining into the empty
    silo; ``discharge`` the thesis discharge (``fast``, 45°, varied) 0.1 s after the gate
    opened (its bed is settled once and cached under results/beds)."""
    from silojax.dem import runner
    from silojax.silo import presets

    if which == "static":
        scene, params, st = bed_scene(n)
        res = runner.run(scene, params, st, settle * scene.dt, sample_every=min(1000, settle) * scene.dt,
                         progress=False, particles=False, log=None)
        return scene, params, res.state
    if which == "fill":
        s = presets.silo_fill(45.0, 172.0, variant="fast", n=n, t_end=0.2, sample_every=0.05)
        res = s.run(progress=False, log=None, particles=False, keep_samples=False)
        return s.scene, s.params, res.state
    if which == "discharge":
        s = presets.silo_discharge(45.0, "varied", variant="fast", n=n, t_end=0.1, sample_every=0.05)
        res = s.run(progress=False, log=None, particles=False, keep_samples=False, until=None)
        return s.scene, s.params, res.state
    raise ValueError(f"phase state {which!r}: allowed static, fill, discharge")


def walls_ab(scene, params, st, steps: int, rounds: int) -> dict:
    """The walls' list (``Contacts.near``) against the wall terms over every particle on one
    state: each variant's runner chunk of ``steps`` steps compiled once, the two timed in
    turn ``rounds`` times (each carrying its own state on), best and median ms per step."""
    import jax
    import numpy as np

    from silojax.dem import runner

    if st.contacts.near is None:
        raise SystemExit("this state has no walls' list (all pairs, or most particles near a wall)")
    states = {"list": st, "dense": st.replace(contacts=st.contacts.replace(near=None, near_count=None))}
    fns = {k: runner.chunk_function(scene, steps, 1, False).lower(params, s).compile() for k, s in states.items()}
    times = {k: [] for k in states}
    for _ in range(rounds):
        for k in states:
            t0 = time.perf_counter()
            new, _ = fns[k](params, states[k])
            jax.block_until_ready(new)
            times[k].append(1e3 * (time.perf_counter() - t0) / steps)
            states[k] = new
    c = st.contacts
    out = {"n": scene.n, "active": int(np.sum(np.asarray(st.particles.active))), "walls": scene.n_walls,
           "rows": int(c.near.shape[0]), "near_now": int(c.near_count), "K": int(c.idx.shape[1]),
           "steps_per_chunk": steps, "rounds": rounds}
    for k, t in times.items():
        out[f"{k}_ms_best"], out[f"{k}_ms_median"] = min(t), float(np.median(t))
    out["speedup_best"] = out["dense_ms_best"] / out["list_ms_best"]
    out["speedup_median"] = out["dense_ms_median"] / out["list_ms_median"]
    out["max_position_difference_m"] = float(np.abs(np.asarray(states["list"].position)
                                                    - np.asarray(states["dense"].position)).max())
    return out


def phase_table(rows: list) -> str:
    """Markdown: one row per quantity, one column per case (blank where a case lacks it)."""
    keys = list(dict.fromkeys(k for r in rows for k in r if k != "case"))
    lines = ["| quantity | " + " | ".join(r["case"] for r in rows) + " |", "|---|" + "---|" * len(rows)]
    for k in keys:
        lines.append(f"| {k} | " + " | ".join(f"{r[k]:.3g}" if isinstance(r.get(k), float) else str(r.get(k, ""))
                                            for r in rows) + " |")
    return "\n".join(lines) + "\n"


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--one", nargs=3, metavar=("N", "DTYPE", "FRICTION"))
    ap.add_argument("--dump", default=None, help="with --one: save the bed to this .npz (for bench_lammps.py)")
    ap.add_argument("--settle", type=int, default=4000,
                    help="with --one or --phases static: steps from the lattice before timing")
    ap.add_argument("--state", default=None, help="with --one: the settled state, loaded if there, else saved")
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default=str(OUT))
    ap.add_argument("--phases", nargs="*", metavar="CASE", default=None, choices=("static", "fill", "discharge"),
                    help="per-phase profile instead of the table: any of static, fill, discharge (default all)")
    ap.add_argument("--n", type=int, default=7500, help="particles of the phase profile")
    ap.add_argument("--walls-ab", nargs="*", metavar="CASE", default=None, choices=("static", "fill", "discharge"),
                    help="the walls' list against wall terms over every particle, alternated on the phase states")
    a = ap.parse_args()
    if a.phases is not None:
        out = Path(a.out)
        out.mkdir(parents=True, exist_ok=True)
        rows = []
        for case in a.phases or ["static", "fill", "discharge"]:
            print(f"phases: {case}, {a.n} discs", flush=True)
            scene, params, st = phase_states(case, a.n, a.settle)
            r = dict(case=case, **phases(scene, params, st, steps=a.steps // 2 or 1, reps=a.repeats, out_dir=out))
            rows.append(r)
            print(json.dumps(r), flush=True)
        (out / "bench_phases.json").write_text(json.dumps(rows, indent=1))
        (out / "bench_phases.md").write_text(phase_table(rows))
        print(phase_table(rows))
        print(f"wrote {out / 'bench_phases.json'} and {out / 'bench_phases.md'}")
        return
    if a.walls_ab is not None:
        out = Path(a.out)
        out.mkdir(parents=True, exist_ok=True)
        rows = []
        for case in a.walls_ab or ["static", "discharge"]:
            print(f"walls' list A/B: {case}, {a.n} discs", flush=True)
            scene, params, st = phase_states(case, a.n, a.settle)
            rows.append(dict(case=case, **walls_ab(scene, params, st, a.steps, a.repeats)))
            print(json.dumps(rows[-1]), flush=True)
        (out / "bench_walls.json").write_text(json.dumps(rows, indent=1))
        (out / "bench_walls.md").write_text(phase_table(rows))
        print(phase_table(rows))
        print(f"wrote {out / 'bench_walls.json'} and {out / 'bench_walls.md'}")
        return
    if a.one:
        r = one(int(a.one[0]), a.one[1], a.one[2] == "1", a.steps, a.repeats, a.dump, a.settle, a.state)
        print("RESULT " + json.dumps(r))
        return
    configs = [(300, "float64", 1)] if a.quick else [
        (n, d, f) for n in (1000, 7500) for d in ("float64", "float32") for f in (1, 0)]
    rows = []
    for n, d, f in configs:
        cmd = [sys.executable, __file__, "--one", str(n), d, str(f), "--steps", str(a.steps),
               "--repeats", str(a.repeats)]
        p = subprocess.run(cmd, capture_output=True, text=True)
        line = [ln for ln in p.stdout.splitlines() if ln.startswith("RESULT ")]
        if not line:
            print(p.stderr[-3000:], file=sys.stderr)
            raise SystemExit(f"benchmark {n} {d} friction={f} failed")
        r = json.loads(line[0][7:])
        rows.append(r)
        print(f"N={n:5d} {d} friction={'yes' if f else 'no '}: {r['particle_steps_per_s']:.3g} "
              f"particle-steps/s (median {r['particle_steps_per_s_median']:.3g}), compile {r['compile_s']:.1f} s, "
              f"peak {r['peak_rss_MiB']:.0f} MiB, K={r['neighbor_slots']}", flush=True)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    meta = {"machine": platform.platform(), "cpus": os.cpu_count(), "python": platform.python_version(),
            "date": time.strftime("%Y-%m-%d %H:%M"),
            "note": "best of repeated chunks on a shared machine; compare ratios within one run"}
    (out / "bench_step.json").write_text(json.dumps({"meta": meta, "results": rows}, indent=2))
    lines = ["| N | dtype | friction | particle-steps/s (best) | median | compile (s) | peak RSS (MiB) | K |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['n']} | {r['dtype']} | {'history' if r['friction'] else 'none'} | "
                     f"{r['particle_steps_per_s']:.3g} | {r['particle_steps_per_s_median']:.3g} | "
                     f"{r['compile_s']:.1f} | {r['peak_rss_MiB']:.0f} | {r['neighbor_slots']} |")
    (out / "bench_step.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {out / 'bench_step.json'} and {out / 'bench_step.md'}")


if __name__ == "__main__":
    import silojax

    silojax.configure()
    main()
