"""Benchmark of a sweep: the 6-case fill (α 15, 45, 60° × Q 32, 172 ml/s, ``thesis-fill``,
``fast``) or the 12-case discharge (α 30, 45, 60° × D 0.06, 0.08 m × varied, constant,
``thesis-discharge``, ``fast``) one case after another, as one vmapped batch on one device,
and as that batch split over the machine's CPU devices (``jax.sharding``), in one run of this
script. The discharge's 6 settled beds are made (and cached) first, outside the timings.

Each mode runs in its own subprocess (the CPU device count is fixed when JAX starts) on the
same cases; reported: wall time of the run (compile included) and of the compiled chunks
alone, particle-steps/s, and the ratios one-by-one / batched and batched / sharded. Results:
results/bench/bench_sweep.json and .md.

    python experiments/bench_sweep.py                  # 800 discs, 2 s simulated (the issue's case)
    python experiments/bench_sweep.py --t-end 0.5      # a shorter fill
    python experiments/bench_sweep.py --quick          # 60 discs, 0.1 s (a smoke run)
    python experiments/bench_sweep.py --case discharge --n 600 --t-end 0.4
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

OUT = Path(__file__).resolve().parents[1] / "results" / "bench"
ANGLES, RATES = (15.0, 45.0, 60.0), (32.0, 172.0)
DISCHARGE = {"angle": [30.0, 45.0, 60.0], "outlet": [0.06, 0.08], "mode": ["varied", "constant"]}
BEDS = OUT / "beds"


def sweep_of(case: str, n: int, t_end: float) -> tuple[str, dict, dict]:
    """(preset, axes, fixed options) of the benchmark's sweep."""
    if case == "fill":
        return "thesis-fill", {"angle": list(ANGLES), "rate": list(RATES)}, \
            {"n": n, "t_end": t_end, "variant": "fast", "sample_every": min(0.1, t_end)}
    return "thesis-discharge", dict(DISCHARGE), {"n": n, "t_end": t_end, "variant": "fast",
                                                 "sample_every": min(0.1, t_end), "bed_cache": str(BEDS)}


def one(mode: str, n: int, t_end: float, devices: int, case: str = "fill") -> dict:
    import silojax

    silojax.configure(cpu_devices=devices if mode == "sharded" else None)
    from silojax import sweep

    name, axes, fixed = sweep_of(case, n, t_end)
    with tempfile.TemporaryDirectory() as tmp:
        setups, values = sweep.preset_cases(name, axes, fixed)
        if mode == "beds":  # settle and cache the discharge's beds, untimed
            sweep.prepare(setups, values, progress=False, log=None)
            return {"mode": mode, "beds": len({s.bed_path for s in setups})}
        t0 = time.perf_counter()
        if mode == "one-by-one":
            chunk, ps = 0.0, 0.0
            for s, v in zip(setups, values):
                r = s.run(out=Path(tmp) / f"{sweep.case_name(v)}.h5", progress=False, log=None)
                chunk += r.wall_time
                ps += r.particle_steps
            inserted = None
        else:
            b, until = sweep.prepare(setups, values, progress=False, log=None)
            r = sweep.run(b, tmp, progress=False, log=None, until=until, record_start=until is not None,
                          devices=devices if mode == "sharded" else 1)
            chunk, ps = r.wall_time, r.particle_steps
            inserted = [int(x) for x in r.state.inlet.inserted] if case == "fill" else None
        wall = time.perf_counter() - t0
    import jax

    return {"mode": mode, "devices": devices if mode == "sharded" else 1, "jax_devices": len(jax.devices()),
            "wall_s": wall, "chunks_s": chunk, "particle_steps": ps, "particle_steps_per_s": ps / chunk,
            "inserted": inserted}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=800)
    ap.add_argument("--t-end", type=float, default=2.0)
    ap.add_argument("--devices", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--case", choices=("fill", "discharge"), default="fill")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--one", nargs=5, help=argparse.SUPPRESS)  # internal: mode n t_end devices case
    ap.add_argument("--out", default=str(OUT))
    a = ap.parse_args(argv)
    if a.one:
        print(json.dumps(one(a.one[0], int(a.one[1]), float(a.one[2]), int(a.one[3]), a.one[4])))
        return None
    if a.quick:
        a.n, a.t_end = 60, 0.1
    rows = []
    for mode in (("beds",) if a.case == "discharge" else ()) + ("one-by-one", "batched", "sharded"):
        if mode == "sharded" and a.devices < 2:
            continue
        cmd = [sys.executable, __file__, "--one", mode, str(a.n), str(a.t_end), str(a.devices), a.case]
        done = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if done.returncode:
            raise SystemExit(f"{mode} failed:\n{done.stderr[-3000:]}")
        r = json.loads(done.stdout.strip().splitlines()[-1])
        if mode == "beds":
            print(f"{r['beds']} beds settled or found in {BEDS}")
            continue
        rows.append(r)
        print(f"{mode:10s}: {r['wall_s']:.1f} s wall, {r['chunks_s']:.1f} s in chunks, "
              f"{r['particle_steps_per_s']:.3g} particle-steps/s")
    by = {r["mode"]: r for r in rows}
    ratios = {"one_by_one_over_batched_wall": by["one-by-one"]["wall_s"] / by["batched"]["wall_s"],
              "one_by_one_over_batched_chunks": by["one-by-one"]["chunks_s"] / by["batched"]["chunks_s"]}
    if "sharded" in by:
        ratios.update({"batched_over_sharded_wall": by["batched"]["wall_s"] / by["sharded"]["wall_s"],
                       "batched_over_sharded_chunks": by["batched"]["chunks_s"] / by["sharded"]["chunks_s"],
                       "one_by_one_over_sharded_wall": by["one-by-one"]["wall_s"] / by["sharded"]["wall_s"]})
    from silojax import sweep

    name, axes, _ = sweep_of(a.case, a.n, a.t_end)
    cases = sweep.cases(axes)
    res = {"case": a.case, "preset": name, "cases": cases, "n": a.n, "t_end": a.t_end,
           "variant": "fast", "machine": {"cpus": os.cpu_count(), "platform": platform.platform()},
           "rows": rows, "ratios": ratios}
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    stem = "bench_sweep" if a.case == "fill" else "bench_sweep_discharge"
    (out / f"{stem}.json").write_text(json.dumps(res, indent=1))
    what = " × ".join(f"{k} {tuple(v)}" for k, v in axes.items())
    md = [f"{len(cases)}-case {a.case} sweep ({name} fast, {what}, {a.n} discs, {a.t_end:g} s "
          f"simulated), {os.cpu_count()} CPUs, one run:", "",
          "| mode | devices | wall (s) | in chunks (s) | particle-steps/s |", "|---|---|---|---|---|"]
    md += [f"| {r['mode']} | {r['devices']} | {r['wall_s']:.1f} | {r['chunks_s']:.1f} | {r['particle_steps_per_s']:.3g} |"
           for r in rows]
    md += ["", "ratios: " + ", ".join(f"{k} {v:.2f}" for k, v in ratios.items())]
    (out / f"{stem}.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))
    print(f"wrote {out}/{stem}.json and .md")
    return res


if __name__ == "__main__":
    main()
