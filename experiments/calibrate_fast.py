"""The practical calibration: fit the ``fast`` variant's restitution so that its wall
pressures match ``verbatim``'s, and keep its speed.

``fast`` softens Table 4.1's stiffness 10× and gives its damping as restitution e = 0.3;
``verbatim`` keeps the table's dashpots, damping ratios ζ ≈ 16–37 (no bounce at all). One
packing of 1,000 discs (45°, 172 ml/s, 3 s) once put fast's hopper walls 12–13 % below
verbatim's and its bed 6 % lower, as if its discs bounced and rearranged after landing. So
the parameter tried is e, not the stiffness: raising k_n towards verbatim's costs speed as
√k (the speed-up of 10× softening is √10 in Δt), while e leaves Δt alone (the guard's Δt is
(π/ω₀)/50, and velocity Verlet stays stable far beyond ζ(e → 0) < 1). What the full run
found (docs/calibration.md): e is not identifiable from these pressures, and the lower bed
is there at every e.

Why not by gradients: through a 3 s fill the gradient of a wall pressure is chaos
(docs/calibration.md: a 0.1 s window already parts from finite differences; a discharge is
1e20 off). So the fit is by batched forward runs, the other thing silojax does in one
compiled program: the e grid is one vmapped sweep, the loss is measured on each case, and
the minimum is refined by a parabola in log e. The fitted e is then run again (its own
run, its own wall time) and on a second packing (seed 1), with e = 0.3 beside it, to show
what one realisation's noise is.

    python experiments/calibrate_fast.py --quick      # a twin on a 40-disc silo at 60 ml/s, 0.4 s (the tests')
    python experiments/calibrate_fast.py              # 1,000 discs, 3 s: about 40 min here

Loss: the rms of the relative errors of the C→D mean pressure and of each hopper wall's
mean, over the window (0.75 t_end, t_end] when both beds are at rest. Writes summary.json,
summary.md and calibrate_fast.png under results/calibrate_fast/{quick,full}/ and prints where.
"""
from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from silojax import plot, sweep
from silojax.io import read_results
from silojax.silo import presets
from silojax.silo.pressure import cd_profile, mean_pressure

QUICK = dict(outlet=0.02, width=0.1, height=0.15, band_height=0.03)
GEOMETRY = {True: QUICK, False: {}}  # by --quick
QUICK_E = 0.1  # --quick's target: fast at this restitution
WALLS = ("left hopper", "right hopper", "gate")
FITTED = ("C→D mean", "left hopper", "right hopper")  # what the loss and the goal (< 5 %) cover


def setup(variant: str, restitution: float | None, seed: int, a: argparse.Namespace, geometry: dict):
    """The ``thesis-fill`` case (45°, ``--rate`` ml/s) of ``variant``; ``fast`` with restitution e."""
    laws = presets.fast_laws(restitution) if variant == "fast" else None
    return presets.silo_fill(45.0, a.rate, variant=variant, n=a.n, t_end=a.t_end, sample_every=a.every,
                             seed=seed, laws=laws, **geometry)


def run_cases(outdir: Path, tag: str, cases: list, a: argparse.Namespace) -> list:
    """The ``cases`` ((variant, restitution, seed) each) as one batch (``silojax.sweep.run_cases``)
    into ``<tag>_<case>.h5``, skipped where those exist: [(results, run report)] in their order."""
    values = [{"variant": v, "restitution": e, "seed": s} if v == "fast" else {"variant": v, "seed": s}
              for v, e, s in cases]
    names = [f"{tag}_{sweep.case_name(v)}" for v in values]
    sweep.run_cases(lambda v: setup(v["variant"], v.get("restitution"), v["seed"], a, GEOMETRY[a.quick]), values,
                    outdir, names=names, force=a.force, resume=a.resume, progress=not a.no_progress)
    paths = [outdir / f"{n}.h5" for n in names]
    return [(read_results(p), sweep.run_info(p)) for p in paths]


def measures(d: dict, window: tuple) -> dict:
    """Mean pressure (Pa) of each hopper wall and the gate, and of the C→D profile, over the window."""
    out = {w: mean_pressure(d, (w,), *window) for w in WALLS}
    out["C→D mean"] = float(cd_profile(d, *window)[1].mean())
    out["bed height (m)"] = float(d["bed/height"][-1])
    return out


def errors(m: dict, target: dict) -> dict:
    """Relative error of each mean pressure (the C→D mean and each wall's) against ``target``'s."""
    return {k: (m[k] - target[k]) / target[k] for k in ("C→D mean", *WALLS)}


def loss(err: dict) -> float:
    """rms of the relative errors the fit covers (``FITTED``)."""
    return float(np.sqrt(np.mean([err[k] ** 2 for k in FITTED])))


def refine(e: np.ndarray, J: np.ndarray) -> float:
    """The restitution of least loss: the grid's best point, refined to the vertex of the
    parabola in log e through it and its two neighbours when it is inside the grid (the
    middle of three points being the lowest, the parabola opens upwards and its vertex lies
    between the neighbours); the best point itself at an end of the grid."""
    order = np.argsort(e)
    e, J = np.asarray(e, float)[order], np.asarray(J, float)[order]
    i = int(np.argmin(J))
    if i == 0 or i == len(e) - 1:
        return float(e[i])
    x, y = np.log(e[i - 1:i + 2]), J[i - 1:i + 2]
    c2, c1, _ = np.polyfit(x, y, 2)
    return float(np.exp(np.clip(-c1 / (2 * c2), x[0], x[2])))


def figure(out: Path, grid: list, checks: list, runs: dict, window: tuple, e_fit: float, target: str) -> Path:
    plt, _, _ = plot.pyplot()
    fig, axs = plt.subplots(1, 2, figsize=(12, 4.3))
    e = np.array([g["restitution"] for g in grid])
    for k, mark in zip(("C→D mean", *WALLS), "osv^"):
        line, = axs[0].plot(e, [100 * g["error"][k] for g in grid], marker=mark, label=f"{k} (grid, seed 0)")
        other = [c for c in checks if c["seed"] != 0]  # another packing: one realisation's spread
        axs[0].plot([c["restitution"] for c in other], [100 * c["error"][k] for c in other], ls="none", marker=mark,
                    mfc="none", color=line.get_color(), label=f"{k} (seed 1)" if other else None)
    axs[0].axhspan(-5, 5, color="0.9", zorder=0, label="±5 %")
    axs[0].axvline(e_fit, color="k", ls="--", lw=1, label=f"fitted e = {e_fit:.3g}")
    axs[0].axhline(0, color="k", lw=0.5)
    axs[0].set_xscale("log")
    axs[0].set_xlabel("restitution e of the fast variant")
    axs[0].set_ylabel(f"fast − {target} (% of {target})")
    axs[0].set_title(f"mean wall pressure at rest, against the {target} run")
    axs[0].legend(fontsize=7, ncol=2)
    plot.cd_pressure(axs[1], list(runs.items()), *window)
    axs[1].set_title(f"pressure along C→D, t in ({window[0]:.3g}, {window[1]:.3g}] s")
    return plot.save(fig, out / "calibrate_fast.png")


def markdown(s: dict) -> str:
    L = [f"Target: {s['target_run']}, {s['n']} discs, 45°, {s['rate']:g} ml/s, {s['t_end']:g} s; means over t in "
         f"({s['window'][0]:.3g}, {s['window'][1]:.3g}] s. Loss: rms relative error of {', '.join(FITTED)}.", "",
         "| run | " + " | ".join(f"{k} (Pa)" for k in ("C→D mean", *WALLS)) + " | bed height (m) | loss | wall time (s) |",
         "|---|" + "---|" * (len(WALLS) + 4)]

    def row(label, m, err, wall):
        cells = [f"{m[k]:.4g} ({100 * err[k]:+.1f} %)" if err else f"{m[k]:.4g}" for k in ("C→D mean", *WALLS)]
        h = f"{m['bed height (m)']:.3g}"
        return f"| {label} | " + " | ".join(cells) + f" | {h} | {loss(err):.3f} | {wall} |" if err else \
            f"| {label} | " + " | ".join(cells) + f" | {h} | | {wall} |"

    L.append(row(f"{s['target_run']} (target)", s["target"], None, f"{s['target_wall_time_s']:.0f}"))
    for g in s["grid"]:
        L.append(row(f"fast, e = {g['restitution']:g} (grid, one batch)", g["measures"], g["error"], ""))
    for v in s["checks"]:
        wall = f"{v['wall_time_s']:.0f}" if v.get("wall_time_s") else ""
        L.append(row(f"fast, e = {v['restitution']:.3g}, seed {v['seed']}", v["measures"], v["error"], wall))
    L += ["", f"Fitted e = {s['fitted_restitution']:.4g}; the grid's batch took {s['grid_wall_time_s']:.0f} s for "
          f"{len(s['grid'])} cases. Speed-up kept (verbatim's wall time over the fitted run's, one case each): "
          f"{s['speedup']:.2f}×."]
    return "\n".join(L) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true",
                    help="a 40-disc silo, 0.4 s, the target made by fast at e = 0.1 (for the tests)")
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--t-end", type=float, default=3.0)
    ap.add_argument("--every", type=float, default=0.05)
    ap.add_argument("--rate", type=float, default=172.0, help="inlet rate, ml/s")
    ap.add_argument("--grid", type=float, nargs="+", default=[0.01, 0.05, 0.15, 0.3], help="restitutions tried")
    ap.add_argument("--out", default=None)
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--force", action="store_true", help="re-run cases whose results exist")
    ap.add_argument("--no-progress", action="store_true")
    a = ap.parse_args(argv)
    if a.quick:
        a.n, a.t_end, a.every, a.rate, a.grid, a.force = 40, 0.4, 0.02, 60.0, [QUICK_E, 0.3], True
    if any(not (0 < e < 1) for e in a.grid):
        raise SystemExit(f"--grid {a.grid}: restitutions are allowed in (0, 1)")
    out = Path(a.out or f"results/calibrate_fast/{'quick' if a.quick else 'full'}")
    out.mkdir(parents=True, exist_ok=True)
    window = (0.75 * a.t_end, a.t_end)

    # quick: a twin, the target made by fast at e = QUICK_E (no implicit-dashpot compile: the
    # tests' time), so the fit must find that e and the fitted run must repeat the target
    (d_v, r_v), = run_cases(out, "target", [("fast", QUICK_E, 0) if a.quick else ("verbatim", None, 0)], a)
    target = measures(d_v, window)
    grid = []
    done = run_cases(out, "grid", [("fast", float(e), 0) for e in a.grid], a)
    for e, (d, _) in zip(a.grid, done):
        m = measures(d, window)
        err = errors(m, target)
        grid.append({"restitution": float(e), "measures": m, "error": err, "loss": loss(err)})
    e_fit = float(f"{refine(np.array([g['restitution'] for g in grid]), np.array([g['loss'] for g in grid])):.3g}")
    print(f"fitted restitution e = {e_fit:.4g} (grid losses: "
          + ", ".join(f"{g['restitution']:g}: {g['loss']:.3f}" for g in grid) + ")")
    label = "target" if a.quick else "verbatim"
    runs = {label: d_v} | {f"fast, e = {e:g}": d for e, (d, _) in zip(a.grid, done)
                                if math.isclose(e, presets.FAST_RESTITUTION)}

    # the fitted e in a run of its own (its wall time is the speed kept), then a second
    # packing of e = 0.3 and of the fitted e (the noise of one realisation); quick: the first
    seed1 = [] if a.quick else sorted({presets.FAST_RESTITUTION, e_fit})  # one case where the fit is 0.3
    checks = [{"restitution": e_fit, "seed": 0}] + [{"restitution": e, "seed": 1} for e in seed1]
    ran = run_cases(out, "fitted", [("fast", e_fit, 0)], a)
    if len(checks) > 1:
        ran += run_cases(out, "seed1", [("fast", c["restitution"], c["seed"]) for c in checks[1:]], a)
    for c, (d, _) in zip(checks, ran):
        c["measures"] = measures(d, window)
        c["error"] = errors(c["measures"], target)
        c["loss"] = loss(c["error"])
    checks[0]["wall_time_s"] = ran[0][1]["batch_wall_time_s"]
    runs[f"fast, e = {e_fit:.3g}"] = ran[0][0]

    v_wall = r_v["batch_wall_time_s"]
    s = {"target_run": f"fast at e = {QUICK_E:g} (a twin)" if a.quick else "verbatim", "n": a.n, "rate": a.rate,
         "t_end": a.t_end, "window": list(window), "target": target, "target_wall_time_s": v_wall,
         "target_steps": r_v["steps"], "target_dt": r_v["dt"], "fast_steps": ran[0][1]["steps"],
         "fast_dt": ran[0][1]["dt"], "grid": grid, "grid_wall_time_s": done[0][1]["batch_wall_time_s"],
         "fitted_restitution": e_fit, "checks": checks, "speedup": v_wall / checks[0]["wall_time_s"],
         "goal_met": bool(all(abs(checks[0]["error"][k]) < 0.05 for k in FITTED))}
    s["figure"] = str(figure(out, grid, checks, runs, window, e_fit, label))
    (out / "summary.json").write_text(json.dumps(s, indent=1))
    (out / "summary.md").write_text(markdown(s))
    print(markdown(s))
    print(f"summary, figure and results in {out}/ (summary.md, summary.json, calibrate_fast.png)")
    return s


if __name__ == "__main__":
    import silojax

    silojax.configure()
    main()
