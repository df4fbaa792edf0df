"""The practical calibration: fit one parameter of the ``fast`` variant (its restitution,
particle–particle friction, softening, damping ratio or dashpot) so that its wall pressures
match ``verbatim``'s, and keep its speed.

``fast`` softens Table 4.1's stiffness 10× and gives its damping as restitution e = 0.3;
``verbatim`` keeps the table's dashpots, damping ratios ζ ≈ 16–37 (no bounce at all). One
packing of 1,000 discs (45°, 172 ml/s, 3 s) once put fast's hopper walls 12–13 % below
verbatim's and its bed 6 % lower, as if its discs bounced and rearranged after landing. So
the first parameter tried was e, not the stiffness: raising k_n towards verbatim's costs speed
as √k (the speed-up of 10× softening is √10 in Δt), while e leaves Δt alone (the guard's Δt
is (π/ω₀)/50, and velocity Verlet stays stable far beyond ζ(e → 0) < 1). That run found e not
identifiable from these pressures, and fast's bed 4.5 % lower at every e (docs/calibration.md).
The second is the particle–particle friction μ, which sets how loosely discs pack and leaves
Δt alone too (``--parameter friction``, the default). That fit put fast's bed 2–4 % lower at
every μ as well, so the third is the softening itself (``--parameter softening``: Table 4.1's
k_n and k_t over it, e = 0.3 kept, so η follows k): Δt ∝ 1/√k then follows it, each value
runs as a batch of its own, and each has its own speed-up against ``verbatim``. The bed
stayed 3 % low from k/10 to k/3, so the fourth is the damping ratio ζ of both laws
(``--parameter damping_ratio``): ``verbatim``'s dashpots are overdamped (ζ 16–37), and a
dashpot pulls a separating pair back, which no restitution (ζ < 1) can say. The guard keeps
fast's Δt to ζ ≈ 2.6, and beyond that its bound falls as 1/ζ (Δt 5.4e-6 s at ζ = 6, 2.3×
the steps), so the grid stops at 6 and each value is a batch of its own. Under the implicit
dashpot (below) the bed came within about 2 % of ``verbatim``'s at ζ = 4–8 (−1.8 to +2.1 %),
and ζ = 12 left it 13 % higher (loose, at rest by 2.6 s). An overdamped contact relaxes over
τ = η/k = 2ζ/ω₀, and softening k by 10 at a fixed ζ makes τ √10 longer than the table's. So
the fifth is the dashpot itself (``--parameter dashpot``): Table 4.1's η_n over it, which at
10 (the softening) keeps the table's τ, with ζ the table's over √10. That left the bed 10.6 %
loose, and over 20 (ζ 2.5–5.9) it came within 2 %: the packing follows ζ, not τ.

Why not by gradients: through a 3 s fill the gradient of a wall pressure is chaos
(docs/calibration.md: a 0.1 s window already parts from finite differences; a discharge is
1e20 off). So the fit is by batched forward runs, the other thing silojax does in one
compiled program: the grid is one vmapped sweep, the loss is measured on each case, and the
minimum is refined by a parabola (in log e, log softening or log ζ, or in μ). With ``--seeds S`` the target and every
grid case are S packings, and the loss is that of the means over them. The fitted value is
then run again on the same packings as one batch, as the target was: the target's wall time
over its wall time is the speed kept (the same cases on the same cores). Where Δt follows the
parameter and the fitted value is a grid value, that value's batch is already this run.

Above ζ ≈ 2.6 velocity Verlet's Δt falls as 1/ζ; ``--integrator implicit-dashpot`` takes the
normal dashpot implicitly instead (as ``verbatim`` does), so Δt stays the softened contact's,
at the price of ``--cg-iterations`` CG sweeps over the pairs per step (residual in the run's
checks).

    python experiments/calibrate_fast.py --quick      # a twin on a 40-disc silo at 60 ml/s, 0.4 s (the tests')
    python experiments/calibrate_fast.py --seeds 2    # 1,000 discs, 3 s, friction: about an hour here
    python experiments/calibrate_fast.py --parameter restitution --grid 0.01 0.05 0.15 0.3   # the e fit: 40 min
    python experiments/calibrate_fast.py --parameter softening --seeds 2     # k/10, k/7, k/5, k/3: about an hour
    python experiments/calibrate_fast.py --parameter damping_ratio --seeds 2 # ζ 0.358, 1, 2.5, 6: about 40 min
    python experiments/calibrate_fast.py --parameter damping_ratio --seeds 2 --grid 4 6 8 12 \
        --integrator implicit-dashpot --cg-iterations 4                      # overdamped, Δt kept: about 35 min
    python experiments/calibrate_fast.py --parameter dashpot --seeds 2 --grid 10 \
        --integrator implicit-dashpot --cg-iterations 4                      # Table 4.1's η/k kept: about 8 min a value

Loss: the rms of the relative errors of the C→D mean pressure and of each hopper wall's
mean, over the window (0.75 t_end, t_end] when both beds are at rest. Writes summary.json,
summary.md and calibrate_fast.png under results/calibrate_fast/{quick,full}[_<parameter>]/
and prints where.
"""
from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from silojax import plot, sweep
from silojax.dem import integrate
from silojax.dem.materials import zeta_from_restitution
from silojax.dem.model import CG_ITERATIONS
from silojax.io import read_results
from silojax.silo import presets
from silojax.silo.pressure import cd_profile, mean_pressure

ZETA_FAST = float(f"{zeta_from_restitution(presets.FAST_RESTITUTION):.3g}")  # 0.358
QUICK = dict(outlet=0.02, width=0.1, height=0.15, band_height=0.03)
GEOMETRY = {True: QUICK, False: {}}  # by --quick
PARAMETERS = {  # name: (the variant's value, --quick's twin target, default grid, allowed range, log scale)
    "restitution": (presets.FAST_RESTITUTION, 0.1, [0.01, 0.05, 0.15, 0.3], (0.0, 1.0), True),
    "friction": (0.33, 0.5, [0.2, 0.33, 0.45, 0.6], (0.0, 2.0), False),
    "softening": (presets.FAST_SOFTENING, 4.0, [10.0, 7.0, 5.0, 3.0], (0.0, 1e3), True),
    # ζ of e = 0.3 to three figures (so the grid holds the variant), then overdamped contacts
    "damping_ratio": (ZETA_FAST, 2.0, [ZETA_FAST, 1.0, 2.5, 6.0], (0.0, 1e3), True),
    # Table 4.1's dashpots over this number (at the softening, 10: the table's relaxation time η/k)
    "dashpot": (presets.FAST_SOFTENING, 20.0, [5.0, 10.0, 20.0], (0.0, 1e3), True),
}
OWN_DT = {"softening", "damping_ratio", "dashpot"}  # Δt follows the parameter: each grid value runs as a batch of its own
WALLS = ("left hopper", "right hopper", "gate")
FITTED = ("C→D mean", "left hopper", "right hopper")  # what the loss and the goal cover
GOAL = 0.05  # the goal: each of FITTED within 5 % of the target's
MEASURES = ("C→D mean", *WALLS, "bed height (m)")


def setup(variant: str, parameter: str, value: float | None, seed: int, a: argparse.Namespace, geometry: dict):
    """The ``thesis-fill`` case (45°, ``--rate`` ml/s) of ``variant``; ``fast`` with ``parameter`` = value."""
    fast = {"laws": presets.fast_laws(**{parameter: value}), "integrator": a.integrator,
            "cg_iterations": a.cg_iterations} if variant == "fast" else {}
    return presets.silo_fill(45.0, a.rate, variant=variant, n=a.n, t_end=a.t_end, sample_every=a.every,
                             seed=seed, **fast, **geometry)


def run_cases(outdir: Path, tag: str, cases: list, a: argparse.Namespace) -> list:
    """The ``cases`` ((variant, value, seed) each) as one batch (``silojax.sweep.run_cases``)
    into ``<tag>_<case>.h5``, skipped where those exist: [(results, run report)] in their order."""
    values = [{"variant": v, a.parameter: x, "seed": s} if v == "fast" else {"variant": v, "seed": s}
              for v, x, s in cases]
    names = [f"{tag}_{sweep.case_name(v)}" for v in values]
    sweep.run_cases(lambda v: setup(v["variant"], a.parameter, v.get(a.parameter), v["seed"], a, GEOMETRY[a.quick]),
                    values, outdir, names=names, force=a.force, resume=a.resume, progress=not a.no_progress)
    paths = [outdir / f"{n}.h5" for n in names]
    return [(read_results(p), sweep.run_info(p)) for p in paths]


def per_case_wall(cases: list) -> float:
    """The mean wall time per case (s) of ``cases`` ([(results, run report)]): each batch's
    time over its cases (``wall_time_s``), so that packings added later in batches of
    another size (``--seeds`` raised over results that exist) weigh by their own batch."""
    return float(np.mean([info["wall_time_s"] for _, info in cases]))


def measures(d: dict, window: tuple) -> dict:
    """Mean pressure (Pa) of each hopper wall and the gate, and of the C→D profile, over the
    window, and the bed's final height (m)."""
    out = {w: mean_pressure(d, (w,), *window) for w in WALLS}
    out["C→D mean"] = float(cd_profile(d, *window)[1].mean())
    out["bed height (m)"] = float(d["bed/height"][-1])
    return out


def mean_measures(ms: list) -> dict:
    """Each measure's mean over packings."""
    return {k: float(np.mean([m[k] for m in ms])) for k in MEASURES}


def errors(m: dict, target: dict) -> dict:
    """Relative error of each mean pressure (the C→D mean and each wall's) and of the bed
    height against ``target``'s."""
    return {k: (m[k] - target[k]) / target[k] for k in MEASURES}


def loss(err: dict) -> float:
    """rms of the relative errors the fit covers (``FITTED``)."""
    return float(np.sqrt(np.mean([err[k] ** 2 for k in FITTED])))


def refine(x: np.ndarray, J: np.ndarray, log: bool = True) -> float:
    """The value of least loss: the grid's best point, refined to the vertex of the parabola
    (in log x, or in x) through it and its two neighbours when it is inside the grid (the
    middle of three points being the lowest, the parabola opens upwards and its vertex lies
    between the neighbours); the best point itself at an end of the grid."""
    order = np.argsort(x)
    x, J = np.asarray(x, float)[order], np.asarray(J, float)[order]
    i = int(np.argmin(J))
    if i == 0 or i == len(x) - 1:
        return float(x[i])
    f, g = (np.log, np.exp) if log else (lambda v: v, lambda v: v)
    u, y = f(x[i - 1:i + 2]), J[i - 1:i + 2]
    c2, c1, _ = np.polyfit(u, y, 2)
    return float(g(np.clip(-c1 / (2 * c2), u[0], u[2])))


def spread(groups: list) -> tuple[dict, int]:
    """The packing-to-packing spread of each measure: its relative standard deviation pooled
    over ``groups`` (each the per-packing measures of one value, S ≥ 2 packings),

        σ² = Σ_g Σ_i (x_gi / x̄_g − 1)² / Σ_g (S_g − 1),

    and the degrees of freedom Σ_g (S_g − 1); ({}, 0) where no group has two packings. Pooling
    takes the spread as the same at every value of the grid."""
    groups = [g for g in groups if len(g) > 1]
    dof = sum(len(g) - 1 for g in groups)
    if not dof:
        return {}, 0
    sig = {k: float(np.sqrt(sum(np.sum((np.array([m[k] for m in g]) / np.mean([m[k] for m in g]) - 1) ** 2)
                                for g in groups) / dof)) for k in MEASURES}
    return sig, dof


def error_noise(sig: dict, seeds: int) -> dict:
    """The standard error (1σ) of each relative error of two means over ``seeds`` packings each,
    fast's and the target's, both with spread ``sig``: σ √(2 / S)."""
    return {k: v * math.sqrt(2.0 / seeds) for k, v in sig.items()}


def verdict(err: dict, se: dict, goal: float = GOAL) -> str:
    """The goal |error| < ``goal`` on each of ``FITTED``, judged against the noise ``se`` (1σ):
    "met" when every |error| + 2σ is under it, "missed" when some |error| − 2σ is over it,
    and "within the noise" between the two (or "met"/"missed" alone without ``se``)."""
    if not se:
        return "met" if all(abs(err[k]) < goal for k in FITTED) else "missed"
    if all(abs(err[k]) + 2 * se[k] < goal for k in FITTED):
        return "met"
    if any(abs(err[k]) - 2 * se[k] > goal for k in FITTED):
        return "missed"
    return "within the noise"


def packings_needed(err: dict, sig: dict, goal: float = GOAL) -> float | None:
    """How many packings each (fast's and the target's) would make the goal "met" at these
    errors: the least S with |error| + 2σ√(2/S) < ``goal`` on each of ``FITTED``; inf where an
    |error| is at the goal or over it, None without a spread."""
    if not sig:
        return None
    if any(abs(err[k]) >= goal for k in FITTED):
        return math.inf
    bound = max(2 * (2 * sig[k] / (goal - abs(err[k]))) ** 2 for k in FITTED)  # S must exceed it
    S = max(1, math.floor(bound))
    while verdict(err, error_noise(sig, S), goal) != "met":  # the verdict's own test, not round-off's
        S += 1
    return float(S)


def evaluate(value: float, done: list, target: dict, window: tuple) -> dict:
    """One value's packings (``done``: [(results, report)] of seeds 0, 1, ...) against the
    target's means over its packings: per packing and for the means over them."""
    per = [measures(d, window) for d, _ in done]
    m = mean_measures(per)
    err = errors(m, target)
    return {"value": float(value), "measures": m, "error": err, "loss": loss(err),
            "per_seed": [{"measures": p, "error": errors(p, target), "loss": loss(errors(p, target))} for p in per]}


def figure(out: Path, s: dict, runs: dict, log: bool) -> Path:
    plt, _, _ = plot.pyplot()
    fig, axs = plt.subplots(1, 2, figsize=(12, 5.2))
    grid, fit = s["grid"], s["fitted"]
    x = np.array([g["value"] for g in grid])
    S = len(grid[0]["per_seed"])
    for k, mark in zip(("C→D mean", *WALLS, "bed height (m)"), "osv^D"):
        lab = "bed height" if k.startswith("bed") else k
        line, = axs[0].plot(x, [100 * g["error"][k] for g in grid], marker=mark,
                            label=f"{lab} (mean of {S} packings)" if S > 1 else lab)
        if S > 1:  # each packing: one realisation's spread
            for j in range(S):
                axs[0].plot(x, [100 * g["per_seed"][j]["error"][k] for g in grid], ls="none", marker=mark, mfc="none",
                            color=line.get_color(), alpha=0.6)
        axs[0].plot([fit["value"]], [100 * fit["error"][k]], marker=mark, ms=9, mfc="none", mew=2, ls="none",
                    color=line.get_color())
    axs[0].axhspan(-5, 5, color="0.9", zorder=0, label="±5 %")
    axs[0].axvline(fit["value"], color="k", ls="--", lw=1, label=f"fitted {s['parameter']} = {fit['value']:.3g} (ringed)")
    axs[0].axhline(0, color="k", lw=0.5)
    if log:  # the grid's values as the ticks: a log axis's own minor labels run into each other
        axs[0].set_xscale("log")
        axs[0].set_xticks(x, [f"{v:g}" for v in x])
        axs[0].minorticks_off()
    what = {"friction": " (particle–particle μ)", "softening": " (Table 4.1's k_n, k_t over it)",
            "damping_ratio": " (ζ, both laws)", "dashpot": " (Table 4.1's η_n over it)"}.get(s["parameter"], "")
    axs[0].set_xlabel(f"{s['parameter']} of the fast variant{what}")
    axs[0].set_ylabel(f"fast − {s['target_run']} (% of it)")
    axs[0].set_title(f"mean wall pressure at rest and bed height, against {s['target_run']}" + (
        "" if S == 1 else f"\n(open marks: each of {S} packings)"), fontsize=10)
    axs[0].legend(fontsize=7, ncol=3, loc="upper center", bbox_to_anchor=(0.5, -0.16))  # (below: off the data)
    plot.cd_pressure(axs[1], list(runs.items()), *s["window"])
    axs[1].legend(fontsize=8, loc="upper left")
    axs[1].set_title(f"pressure along C→D (packing 0), t in ({s['window'][0]:.3g}, {s['window'][1]:.3g}] s", fontsize=10)
    return plot.save(fig, out / "calibrate_fast.png")


def markdown(s: dict) -> str:
    S = len(s["grid"][0]["per_seed"])
    L = [f"Target: {s['target_run']}, {s['n']} discs, 45°, {s['rate']:g} ml/s, {s['t_end']:g} s, {S} packing(s); means "
         f"over t in ({s['window'][0]:.3g}, {s['window'][1]:.3g}] s. Fitted: the fast variant's {s['parameter']}. "
         f"Loss: rms relative error of {', '.join(FITTED)}" + (f" of the means over the {S} packings." if S > 1 else "."),
         "", "| run | " + " | ".join(f"{k} (Pa)" for k in ("C→D mean", *WALLS))
         + " | bed height (m) | loss | wall time a case (s) |",
         "|---|" + "---|" * (len(WALLS) + 4)]

    def row(label, m, err, wall=""):
        cells = [f"{m[k]:.4g} ({100 * err[k]:+.1f} %)" if err else f"{m[k]:.4g}" for k in MEASURES]
        return f"| {label} | " + " | ".join(cells) + f" | {loss(err):.3f} | {wall} |" if err else \
            f"| {label} | " + " | ".join(cells) + f" | | {wall} |"

    def rows(label, g, wall=""):
        L.append(row(label + (f", mean of {S}" if S > 1 else ""), g["measures"], g.get("error"), wall))
        for j, p in enumerate(g["per_seed"] if S > 1 else []):
            L.append(row(f"  … packing {j}", p["measures"], p.get("error")))

    rows(f"{s['target_run']} (target)", s["target"], f"{s['target_wall_time_s']:.0f}")
    for g in s["grid"]:
        own = f"its own batch, {g['wall_time_s']:.0f} s a case, {g['speedup']:.2f}×" if "speedup" in g else "one batch"
        rows(f"fast, {s['parameter']} = {g['value']:g} (grid, {own})" + (f"; {g['verdict']}" if S > 1 else ""), g)
    again = " (the grid's batch)" if s.get("fitted_from_grid") else ""
    rows(f"fast, fitted {s['parameter']} = {s['fitted']['value']:.3g}{again}" + (f"; {s['goal']}" if S > 1 else ""),
         s["fitted"], f"{s['fitted_wall_time_s']:.0f}")
    L += ["", f"Fitted {s['parameter']} = {s['fitted']['value']:.4g}; the grid's "
          f"{len(s['grid']) * S} cases took {s['grid_wall_time_s']:.0f} s. Speed-up kept (the target's wall time per "
          f"packing over the fitted value's, the same {S} packings in batches of the same seeds on the same cores): "
          f"{s['speedup']:.2f}×. "
          f"Goal (< {100 * GOAL:g} % on {', '.join(FITTED)}): {'met' if s['goal_met'] else 'not met'} by the errors alone."]
    if s.get("spread"):
        sp = ", ".join(f"{k} {100 * v:.1f} %" for k, v in s["spread"].items())
        se = ", ".join(f"{k} ±{100 * s['error_se'][k]:.1f} %" for k in FITTED)
        need = s["packings_needed"]
        L += ["", f"Noise: one packing's spread (relative standard deviation, pooled over the grid's values and the "
              f"target, {s['spread_dof']} degrees of freedom): {sp}. So each error above of means over {S} packings "
              f"carries (1σ) {se}. Against that noise the goal is {s['goal']} at the fitted value"
              + ("." if need is None else " (no number of packings makes it met: an error is at the goal or over)."
                 if math.isinf(need) else f"; {need:.0f} packings each would decide it at these errors.")]
    return "\n".join(L) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true",
                    help="a 40-disc silo, 0.4 s, the target made by fast at the twin's value (for the tests)")
    ap.add_argument("--parameter", choices=sorted(PARAMETERS), default="friction", help="what is fitted")
    ap.add_argument("--seeds", type=int, default=1, help="packings of the target and of each grid case")
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--t-end", type=float, default=3.0)
    ap.add_argument("--every", type=float, default=0.05)
    ap.add_argument("--rate", type=float, default=172.0, help="inlet rate, ml/s")
    ap.add_argument("--grid", type=float, nargs="+", default=None, help="values tried (default: by parameter)")
    ap.add_argument("--integrator", choices=integrate.INTEGRATORS, default=None,
                    help="the fast cases' integrator (default: the guard's, velocity Verlet); implicit-dashpot "
                         "takes the dashpot implicitly, so Δt no longer falls as 1/ζ")
    ap.add_argument("--cg-iterations", type=int, default=CG_ITERATIONS,
                    help="the fast cases' CG iterations per step under implicit-dashpot")
    ap.add_argument("--out", default=None)
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--force", action="store_true", help="re-run cases whose results exist")
    ap.add_argument("--no-progress", action="store_true")
    a = ap.parse_args(argv)
    default, twin, grid0, (lo, hi), log = PARAMETERS[a.parameter]
    a.grid = a.grid or grid0
    if a.quick:
        a.n, a.t_end, a.every, a.rate, a.grid, a.force, a.seeds = 40, 0.4, 0.02, 60.0, [twin, default], True, 1
    if any(not (lo < x < hi) for x in a.grid):
        raise SystemExit(f"--grid {a.grid}: {a.parameter} values are allowed in ({lo:g}, {hi:g})")
    if a.seeds < 1:
        raise SystemExit(f"--seeds {a.seeds}: allowed 1 or more")
    implicit = "" if a.integrator is None else f"_{a.integrator}_cg{a.cg_iterations}"
    out = Path(a.out or f"results/calibrate_fast/{'quick' if a.quick else 'full'}_{a.parameter}{implicit}")
    out.mkdir(parents=True, exist_ok=True)
    window = (0.75 * a.t_end, a.t_end)
    seeds = range(a.seeds)

    # quick: a twin, the target made by fast at the twin's value (no implicit-dashpot compile:
    # the tests' time), so the fit must find that value and the fitted run must repeat the target
    tcases = [("fast", twin, s) if a.quick else ("verbatim", None, s) for s in seeds]
    tdone = run_cases(out, "target", tcases, a)
    target = {"measures": mean_measures([measures(d, window) for d, _ in tdone]),
              "per_seed": [{"measures": measures(d, window)} for d, _ in tdone]}
    # one batch, or one per value where Δt follows it (so each value has its own wall time)
    batches = [[x] for x in a.grid] if a.parameter in OWN_DT else [a.grid]
    done = []
    for xs in batches:
        done += run_cases(out, "grid", [("fast", float(x), s) for x in xs for s in seeds], a)
    grid = [evaluate(x, done[i * a.seeds:(i + 1) * a.seeds], target["measures"], window)
            for i, x in enumerate(a.grid)]
    v_wall = per_case_wall(tdone)
    if a.parameter in OWN_DT:
        for i, g in enumerate(grid):
            cases = done[i * a.seeds:(i + 1) * a.seeds]
            w = per_case_wall(cases)
            g |= {"wall_time_s": w, "speedup": v_wall / w, "dt": cases[0][1]["dt"]}
    # the noise of every error: the packings' spread, pooled over the grid's values and the target's
    sig, dof = spread([[p["measures"] for p in g["per_seed"]] for g in [*grid, target]])
    se = error_noise(sig, a.seeds)
    for g in grid:
        g["verdict"] = verdict(g["error"], se)
    x_fit = float(f"{refine(np.array(a.grid), np.array([g['loss'] for g in grid]), log):.3g}")
    losses = ", ".join(f"{g['value']:g}: {g['loss']:.3f}" for g in grid)
    print(f"fitted {a.parameter} = {x_fit:.4g} (grid losses: {losses})")

    # the fitted value on the same packings as one batch, as the target ran: its wall time
    # against the target's is the speed kept, the same cases on the same cores. A grid value
    # that ran as a batch of its own is that batch already (the same cases in the same
    # program: the same numbers), so it is not run again.
    again = [i for i, x in enumerate(a.grid) if x == x_fit] if a.parameter in OWN_DT else []
    if again:
        ran = done[again[0] * a.seeds:(again[0] + 1) * a.seeds]
    else:
        ran = run_cases(out, "fitted", [("fast", x_fit, s) for s in seeds], a)
    fitted = evaluate(x_fit, ran, target["measures"], window)
    fitted["verdict"] = verdict(fitted["error"], se)
    label = "target" if a.quick else "verbatim"
    runs = {label: tdone[0][0]} | {f"fast, {a.parameter} = {x:g}": done[i * a.seeds][0] for i, x in enumerate(a.grid)
                                   if math.isclose(x, default)} | {f"fast, fitted {a.parameter} = {x_fit:.3g}": ran[0][0]}

    s = {"target_run": f"fast at {a.parameter} = {twin:g} (a twin)" if a.quick else "verbatim", "parameter": a.parameter,
         "n": a.n, "rate": a.rate, "t_end": a.t_end, "window": list(window), "seeds": a.seeds, "target": target,
         "target_wall_time_s": v_wall, "target_steps": tdone[0][1]["steps"], "target_dt": tdone[0][1]["dt"],
         "fast_steps": ran[0][1]["steps"], "fast_dt": ran[0][1]["dt"], "grid": grid,
         "grid_wall_time_s": per_case_wall(done) * len(done), "grid_batches": len(batches), "fitted": fitted,
         "fitted_from_grid": bool(again), "fitted_wall_time_s": per_case_wall(ran),
         "speedup": v_wall / per_case_wall(ran),
         "goal_met": verdict(fitted["error"], {}) == "met",  # by the errors alone
         "spread": sig, "spread_dof": dof, "error_se": se, "goal": fitted["verdict"],
         "packings_needed": packings_needed(fitted["error"], sig)}
    if a.seeds > 1:
        s["target_wall_time_note"] = (f"per packing: each batch's wall time over its cases, averaged over the {a.seeds} "
                                      "packings; the target's and the fast cases' batches hold the same seeds")
    s["figure"] = str(figure(out, s, runs, log))
    (out / "summary.json").write_text(json.dumps(s, indent=1))
    (out / "summary.md").write_text(markdown(s))
    print(markdown(s))
    print(f"summary, figure and results in {out}/ (summary.md, summary.json, calibrate_fast.png)")
    return s


if __name__ == "__main__":
    import silojax

    silojax.configure()
    main()
