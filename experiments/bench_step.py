"""Benchmark of the DEM step: particle-steps per second on settled beds.

For beds of 1,000 and 7,500 discs (Table 4.1 mix in a flat-bottomed bin; float64 and
float32; frictionless and Cundall–Strack friction with history) it measures compile time,
steady-state particle-steps/s (best of several timed chunks, after a settling run) and the
peak resident memory of the process. Each configuration runs in its own subprocess so
memory and compile caches do not mix. Results: results/bench/bench_step.json and .md.

    python experiments/bench_step.py            # the full table (about 5 minutes)
    python experiments/bench_step.py --quick    # 300 discs only (a smoke run)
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


def one(n: int, dtype: str, friction: bool, steps: int, repeats: int) -> dict:
    import jax

    import silojax

    silojax.configure(x64=dtype == "float64")

    from silojax import materials, runner, scenes

    model = "cundall-strack" if friction else "frictionless"
    pp = materials.make_law(2.8322e4, 2.5740e4 if friction else 0.0, 0.33, restitution=0.5, model=model)
    pw = materials.make_law(5.6645e4, 4.5314e4 if friction else 0.0, 0.35, restitution=0.5, model=model)
    width = 0.4 if n > 2000 else 0.1 * max(1, round((n / 300) ** 0.5))
    scene, params, st = scenes.vertical_bin(n, width=width, pp=pp, pw=pw, neighbor="cell-list",
                                            dtype=dtype)
    fn = runner.chunk_function(scene, steps, 1, False)
    t0 = time.perf_counter()
    compiled = fn.lower(params, st).compile()
    t_compile = time.perf_counter() - t0
    # settle (lattice -> bed); overflow handled by the runner
    res = runner.run(scene, params, st, 4000 * scene.dt, sample_every=1000 * scene.dt, progress=False,
                     particles=False, log=None)
    st = res.state
    fn = runner.chunk_function(scene, steps, 1, False)
    compiled = fn.lower(params, st).compile()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        st2, _ = compiled(params, st)
        jax.block_until_ready(st2)
        times.append(time.perf_counter() - t0)
        if st2.nbrs is not None and bool(st2.nbrs.did_buffer_overflow):
            st = runner.grow_neighbor_list(scene, st)
            compiled = runner.chunk_function(scene, steps, 1, False).lower(params, st).compile()
            continue
        st = st2
    best = min(times)
    return {
        "n": n, "dtype": dtype, "friction": friction, "steps_per_chunk": steps,
        "compile_s": t_compile, "best_chunk_s": best, "median_chunk_s": sorted(times)[len(times) // 2],
        "particle_steps_per_s": n * steps / best,
        "particle_steps_per_s_median": n * steps / sorted(times)[len(times) // 2],
        "neighbor_slots": int(st.nbr_idx.shape[1]), "rebuilds": int(st.n_rebuilds),
        "dt": scene.dt,
        "peak_rss_MiB": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--one", nargs=3, metavar=("N", "DTYPE", "FRICTION"))
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default=str(OUT))
    a = ap.parse_args()
    if a.one:
        r = one(int(a.one[0]), a.one[1], a.one[2] == "1", a.steps, a.repeats)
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
