"""Benchmark of a fill on its active prefix: the thesis-size fill (``thesis-fill``, ``fast``,
7,500 discs queued, 45°, 172 ml/s) is run to ``--t-end`` with ``runner.run``'s prefix, and at
a few times along it the same chunk of steps is timed on the prefix and on the whole slot
table, back to back (best of ``--repeats``, after a compile). Results:
results/bench/bench_fill.json and .md.

    python experiments/bench_fill.py                  # 7,500 queued, to 3 s (about 6 minutes)
    python experiments/bench_fill.py --quick          # 1,200 queued, to 0.3 s (a smoke run)
    python experiments/bench_fill.py --skins 0.75e-3 1.5e-3 3e-3 --t-end 1.5
                                                      # the skin against the rebuild rate

With ``--skins`` the same fill is run to ``--t-end`` once per skin (one after another, in one
process), and each run reports its neighbour slots K, its rebuilds per 1,000 steps, its wall
time and a prefix chunk timed at the end (results/bench/bench_fill_skin.json and .md): a
larger skin rebuilds less often but carries more slots and bigger cells.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

OUT = Path(__file__).resolve().parents[1] / "results" / "bench"


def timed(runner, s, st, steps: int, prefix: bool, repeats: int) -> float:
    """Seconds per step of a ``steps``-step chunk from ``st`` (best of ``repeats``, compiled first)."""
    best = float("inf")
    for _ in range(repeats + 1):  # the first call compiles
        r = runner.run(s.scene, s.params, st, float(st.time) + steps * s.scene.dt, sample_every=steps * s.scene.dt,
                       chunk_steps=steps, progress=False, prefix=prefix, log=None, guard=False)
        best = min(best, r.wall_time / r.steps)
    return best


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=7500)
    ap.add_argument("--rate", type=float, default=172.0)
    ap.add_argument("--t-end", type=float, default=3.0)
    ap.add_argument("--points", type=int, default=4, help="times along the fill at which both are timed")
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--skins", type=float, nargs="+", default=None, help="m: the fill once per skin")
    ap.add_argument("--out", default=str(OUT))
    a = ap.parse_args(argv)
    if a.quick:
        a.n, a.t_end, a.points, a.steps, a.repeats = 1200, 0.3, 2, 500, 1
    import silojax

    silojax.configure()
    from silojax.dem import fill_prefix, runner
    from silojax.silo import presets

    if a.skins:
        return skins(a, runner, presets)

    s = presets.silo_fill(45.0, a.rate, variant="fast", n=a.n, t_end=a.t_end, sample_every=a.t_end / a.points)
    st, rows = s.state, []
    t_run = 0.0
    for k in range(1, a.points + 1):
        t0 = time.perf_counter()
        r = runner.run(s.scene, s.params, st, k * a.t_end / a.points, sample_every=a.t_end / a.points,
                       chunk_steps=2000, progress=False, log=None)
        t_run += time.perf_counter() - t0
        st = r.state
        p = fill_prefix.prefix_slots(s.scene, s.params, st, a.steps)
        on, off = timed(runner, s, st, a.steps, True, a.repeats), timed(runner, s, st, a.steps, False, a.repeats)
        act = int(st.particles.active.sum())
        rows.append({"t_s": float(st.time), "active": act, "prefix_slots": p or a.n, "ms_per_step_prefix": on * 1e3,
                     "ms_per_step_full": off * 1e3, "speedup": off / on, "particle_steps_per_s_prefix": act / on,
                     "particle_steps_per_s_full": act / off})
        print(json.dumps(rows[-1]), flush=True)
    res = {"preset": "thesis-fill", "variant": "fast", "angle": 45.0, "rate_ml_s": a.rate, "n": a.n,
           "dt": s.scene.dt, "t_end": a.t_end, "run_wall_s": t_run, "steps_timed": a.steps,
           "machine": {"cpus": os.cpu_count(), "platform": platform.platform()}, "rows": rows}
    md = [f"thesis-fill fast, 45°, {a.rate:g} ml/s, {a.n} discs queued, dt = {s.scene.dt:.4g} s; a {a.steps}-step "
          f"chunk timed at each point on the active prefix and on the whole table, back to back "
          f"(best of {a.repeats}); the run to {a.t_end:g} s took {t_run:.0f} s:", "",
          "| t (s) | active | prefix slots | ms/step, prefix | ms/step, whole table | speed-up | particle-steps/s, prefix |",
          "|---|---|---|---|---|---|---|"]
    md += [f"| {r['t_s']:.3g} | {r['active']} | {r['prefix_slots']} | {r['ms_per_step_prefix']:.3g} | "
           f"{r['ms_per_step_full']:.3g} | {r['speedup']:.2f}× | {r['particle_steps_per_s_prefix']:.3g} |" for r in rows]
    return write(Path(a.out), "bench_fill", res, md)


def write(out: Path, stem: str, res: dict, md: list) -> dict:
    """``res`` as ``out/stem.json`` and the table ``md`` as ``out/stem.md``, printed; ``res``."""
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{stem}.json").write_text(json.dumps(res, indent=1))
    (out / f"{stem}.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))
    print(f"wrote {out}/{stem}.json and .md")
    return res


def skins(a, runner, presets) -> dict:
    """The fill to ``a.t_end`` once per skin in ``a.skins``: K, rebuilds, wall time, and a
    chunk of ``a.steps`` steps timed at the end on the prefix and on the whole table."""
    rows = []
    for skin in a.skins:
        s = presets.silo_fill(45.0, a.rate, variant="fast", n=a.n, t_end=a.t_end, sample_every=a.t_end, skin=skin)
        t0 = time.perf_counter()
        r = runner.run(s.scene, s.params, s.state, a.t_end, sample_every=a.t_end, chunk_steps=2000, progress=False,
                       log=None)
        wall = time.perf_counter() - t0
        st = r.state
        on, off = timed(runner, s, st, a.steps, True, a.repeats), timed(runner, s, st, a.steps, False, a.repeats)
        rebuilds = int(st.contacts.n_rebuilds) - int(s.state.contacts.n_rebuilds)
        rows.append({"skin_m": skin, "K": int(st.contacts.idx.shape[1]),
                     "cell_capacity": int(st.contacts.nbrs.cell_list_capacity),
                     "steps": r.steps, "rebuilds": rebuilds, "rebuilds_per_1000_steps": 1000 * rebuilds / r.steps,
                     "run_wall_s": wall, "active": int(st.particles.active.sum()), "ms_per_step_prefix_end": on * 1e3,
                     "particle_steps_per_s_prefix_end": int(st.particles.active.sum()) / on, "ms_per_step_full_end": off * 1e3})
        print(json.dumps(rows[-1]), flush=True)
    res = {"preset": "thesis-fill", "variant": "fast", "angle": 45.0, "rate_ml_s": a.rate, "n": a.n,
           "t_end": a.t_end, "steps_timed": a.steps, "machine": {"cpus": os.cpu_count(), "platform": platform.platform()},
           "rows": rows}
    md = [f"thesis-fill fast, 45°, {a.rate:g} ml/s, {a.n} discs queued, run to {a.t_end:g} s once per skin, one "
          f"after another; a {a.steps}-step chunk timed at the end on the prefix and on the whole table "
          f"(best of {a.repeats}):", "",
          "| skin (mm) | K | cell capacity | rebuilds per 1,000 steps | run wall (s) | active at the end | "
          "ms/step at the end | particle-steps/s at the end | ms/step, whole table |", "|---|---|---|---|---|---|---|---|---|"]
    md += [f"| {r['skin_m'] * 1e3:g} | {r['K']} | {r['cell_capacity']} | {r['rebuilds_per_1000_steps']:.1f} | "
           f"{r['run_wall_s']:.0f} | {r['active']} | {r['ms_per_step_prefix_end']:.3g} | "
           f"{r['particle_steps_per_s_prefix_end']:.3g} | {r['ms_per_step_full_end']:.3g} |" for r in rows]
    return write(Path(a.out), "bench_fill_skin", res, md)


if __name__ == "__main__":
    main()
