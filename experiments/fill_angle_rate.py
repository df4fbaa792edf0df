"""Filling the silo (thesis §4.3.1, Figs 4.7–4.10): bottom angle × inlet rate.

    python experiments/fill_angle_rate.py --quick          # a small silo, seconds (run by the tests)
    python experiments/fill_angle_rate.py --angles 15 45 60 --rates 32 172 --n 7500 --t-end 130
    python experiments/fill_angle_rate.py --angles 45 --rates 172 --n 1000 --t-end 3 \\
        --variants verbatim fast --tag compare               # what the softened variant changes

The cases of each variant run as one batch of the ``thesis-fill`` preset (``silojax.sweep``:
one compile, one vmapped run, as ``silojax sweep thesis-fill --angle .. --rate ..``), written
to ``results/fill/<tag>/<variant>_a<angle>_q<rate>.h5`` with the batch's checkpoint beside
them (``--resume`` continues a killed sweep). Then every results file in the folder is analysed:

- per run: the filling pattern at four times and the pressure figures (``silojax plot``);
- ``fig4_9_<variant>.png``: average normal pressure along C→D, one panel per rate, one
  line per angle, averaged over the whole run as the thesis's appendix script does;
- ``variants_a<angle>_q<rate>.png``: verbatim against fast, where both exist;
- ``summary.json`` and ``summary.md``: base (gate) and hopper pressures, the final static
  force balance (vertical wall forces against the weight), run times, and the thesis's
  findings checked against ours.

``--quick`` uses a 0.1 m wide, 0.15 m high silo (outlet 0.02 m) with 40 particles at 15°
and 45°, 30 and 60 ml/s for 0.7 s, the fast variant for the sweep and one verbatim case (0.4 s) beside it: it
exercises everything in about a minute; its numbers are not the thesis's.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from silojax import plot, sweep
from silojax.dem import inlet
from silojax.dem.model import disc_mass
from silojax.io import read_results
from silojax.silo import presets
from silojax.silo.pressure import cd_bins, cd_profile, walls_named
from silojax.silo.scenes import SOYBEAN_DENSITY

QUICK = dict(outlet=0.02, width=0.1, height=0.15, band_height=0.03)


def run_variant(outdir: Path, variant: str, angles, rates, args, geometry: dict, only=None) -> list:
    """Every (angle, rate) case of one variant as one batch (``silojax.sweep.run_cases``: one
    compile, one vmapped run), written to ``outdir/<variant>_a<angle>_q<rate>.h5``; ``only``:
    the (angle, rate) pairs to run. Cases whose results exist are skipped (``--force``)."""
    axes = {"angle": [float(a) for a in angles], "rate": [float(q) for q in rates]}
    values = [v for v in sweep.cases(axes) if only is None or (v["angle"], v["rate"]) in only]
    # quick: the verbatim case (Δt 5.3e-6 s, implicit) only to 0.4 s, its discs all in by 0.2 s;
    # the comparison with fast is over the last quarter of the shorter run
    t_end = 0.4 if args.quick and variant == "verbatim" else args.t_end
    fixed = dict(variant=variant, n=args.n, t_end=t_end, sample_every=args.every, seed=args.seed, **geometry)
    return sweep.run_cases(lambda v: presets.silo_fill(v["angle"], v["rate"], **fixed), values, outdir,
                           names=[f"{variant}_a{v['angle']:g}_q{v['rate']:g}" for v in values],
                           force=args.force, resume=args.resume, progress=not args.no_progress)


def balance(d: dict) -> dict:
    """Last sample: vertical force of all walls (normal + friction) against the weight."""
    fy = float(d["walls/force"][-1][:, 1].sum())
    act = d["particles/active"][-1]
    R = d["particles/radius"][-1][act]
    w = float(np.sum(disc_mass(SOYBEAN_DENSITY, R, d["thickness"])) * 9.81)
    return {"wall_force_y_N": -fy, "weight_N": w, "relative_error": (-fy - w) / w if w else float("nan"),
            "kinetic_energy_J": float(d["energy/kinetic_translational"][-1])}


def analyse(outdir: Path) -> dict:
    files = sorted(outdir.glob("*_a*_q*.h5"))
    runs = {}
    for f in files:
        variant, a, q = f.stem.split("_")
        d = read_results(f)
        if not len(d["time"]):
            continue
        runs[(variant, float(a[1:]), float(q[1:]))] = d
        plot.plot_results(f, outdir / "figures")
    if not runs:
        raise SystemExit(f"no results in {outdir}")
    plt, _, _ = plot.pyplot()
    figs = []
    summary = {"cases": []}
    for (variant, a, q), d in sorted(runs.items()):
        P = d["walls/pressure"][:, cd_bins(d)]
        t = d["time"]
        w = _wall_slices(d)
        gate, hopper = P[:, w["gate"]], np.concatenate([P[:, w["left hopper"]], P[:, w["right hopper"]]], 1)
        ins = d["inlet/inserted"]
        t_full = float(t[np.argmax(ins >= ins[-1])])
        hm = hopper.mean(1)
        t_first = float(t[np.argmax(hm > 0)]) if (hm > 0).any() else t_full
        early = (t >= t_first) & (t <= 0.5 * (t_first + t_full))
        late = t > t_full
        case = {
            "variant": variant, "angle": a, "rate_ml_s": q, "t_end": float(t[-1]),
            "inserted": int(ins[-1]), "time_all_inserted_s": t_full,
            "refused_ml": float(d["inlet/refused_volume"][-1] / inlet.ML),
            "bed_height_m": float(d["bed/height"][-1]),
            "mean_gate_pressure_Pa": float(gate.mean()), "mean_hopper_pressure_Pa": float(hopper.mean()),
            "final_gate_pressure_Pa": float(gate[-1].mean()), "final_hopper_pressure_Pa": float(hopper[-1].mean()),
            "fluctuation_early": fluctuation(hm[early]), "fluctuation_after_fill": fluctuation(hm[late]),
            "balance_final": balance(d),
            "run": sweep.run_info(outdir / f"{variant}_a{a:g}_q{q:g}.h5") or None,
        }
        summary["cases"].append(case)
    # Fig 4.9: one figure per variant, a panel per rate, a line per angle
    for variant in sorted({k[0] for k in runs}):
        rates = sorted({k[2] for k in runs if k[0] == variant})
        fig, axs = plt.subplots(1, len(rates), figsize=(6 * len(rates), 4.3), squeeze=False)
        for ax, q in zip(axs[0], rates):
            sel = [(f"α = {a:g}°", runs[(variant, a, q)]) for a in sorted({k[1] for k in runs if k[0] == variant and k[2] == q})]
            plot.cd_pressure(ax, sel)
            ax.set_title(f"Q = {q:g} ml/s ({variant}), average over the run")
        figs.append(plot.save(fig, outdir / f"fig4_9_{variant}.png"))
    # verbatim against fast
    for (variant, a, q), d in runs.items():
        if variant == "verbatim" and ("fast", a, q) in runs:
            fig, axs = plt.subplots(1, 2, figsize=(12, 4.3))
            plot.cd_pressure(axs[0], [("verbatim", d), ("fast", runs[("fast", a, q)])])
            axs[0].set_title(f"α = {a:g}°, Q = {q:g} ml/s: average over the run")
            t_end = min(d["time"][-1], runs[("fast", a, q)]["time"][-1])
            t_late = 0.75 * t_end
            plot.cd_pressure(axs[1], [("verbatim", d), ("fast", runs[("fast", a, q)])], t_late, t_end)
            axs[1].set_title(f"t in ({t_late:.3g}, {t_end:.3g}] s")
            figs.append(plot.save(fig, outdir / f"variants_a{a:g}_q{q:g}.png"))
            sv, pv = cd_profile(d, t_late, t_end)
            sf, pf = cd_profile(runs[("fast", a, q)], t_late, t_end)
            parts = lambda p: {k: float(p[sl].mean()) for k, sl in _wall_slices(d).items()}  # noqa: E731
            summary.setdefault("variant_effect", []).append({
                "angle": a, "rate_ml_s": q, "window_s": [t_late, t_end],
                "mean_cd_pressure_verbatim_Pa": float(pv.mean()), "mean_cd_pressure_fast_Pa": float(pf.mean()),
                "relative_difference_of_means": float((pf.mean() - pv.mean()) / pv.mean()),
                "per_wall_verbatim_Pa": parts(pv), "per_wall_fast_Pa": parts(pf),
                "rms_difference_over_mean": float(np.sqrt(np.mean((pf - pv) ** 2)) / pv.mean()),
                # the same measure between a run's left and mirrored right hopper wall: the
                # noise of one realisation, against which the variant effect is judged
                "left_right_rms_over_mean_verbatim": mirror_noise(pv, d),
                "left_right_rms_over_mean_fast": mirror_noise(pf, d)})
    summary["findings"] = findings(summary["cases"])
    (outdir / "summary.json").write_text(json.dumps(summary, indent=1))
    write_markdown(outdir / "summary.md", summary)
    summary["figures"] = [str(f) for f in figs]
    return summary


def _wall_slices(d: dict) -> dict:
    """Each C→D wall's slice of a path-ordered array (``cd_bins``: left hopper, gate, right
    hopper), from the bin counts of the walls looked up by name."""
    names = ("left hopper", "gate", "right hopper")
    counts = [int(d["walls/bins"][w]) for w in walls_named(d, names)]
    ends = np.cumsum([0] + counts)
    return {n: slice(int(a), int(b)) for n, a, b in zip(names, ends[:-1], ends[1:])}


def mirror_noise(p, d) -> float:
    """rms(left hopper − mirrored right hopper) / mean over both, of a C→D profile ``p``."""
    w = _wall_slices(d)
    left, right = p[w["left hopper"]], p[w["right hopper"]][::-1]
    return float(np.sqrt(np.mean((left - right) ** 2)) / np.mean(np.r_[left, right]))


def fluctuation(p) -> float:
    """Sample-to-sample fluctuation of a pressure series relative to its level:
    rms of the second difference / (2 × mean), which ignores a steady rise."""
    p = np.asarray(p, float)
    if len(p) < 4 or p.mean() <= 0:
        return float("nan")
    return float(np.sqrt(np.mean(np.diff(p, 2) ** 2)) / (2 * p.mean()))


def findings(cases: list) -> list:
    """The thesis's three filling findings, checked on the cases at hand."""
    out = []
    by = {(c["variant"], c["angle"], c["rate_ml_s"]): c for c in cases}
    # (finding, the parameter held fixed, the one varied): key positions in ``by``
    for finding, fixed, varied in (("higher Q -> higher base pressure", 1, 2),
                                   ("larger angle -> higher base pressure", 2, 1)):
        for variant, x in sorted({(k[0], k[fixed]) for k in by}):
            keys = sorted((k for k in by if k[0] == variant and k[fixed] == x), key=lambda k: k[varied])
            if len(keys) > 1:
                p = [by[k]["mean_gate_pressure_Pa"] for k in keys]
                out.append({"finding": finding, "variant": variant, ("angle", "rate")[fixed - 1]: x,
                            ("angles", "rates")[varied - 1]: [k[varied] for k in keys],
                            "mean_gate_pressure_Pa": p,
                            "mean_hopper_pressure_Pa": [by[k]["mean_hopper_pressure_Pa"] for k in keys],
                            "holds": bool(np.all(np.diff(p) > 0))})
    for c in cases:
        e, l_ = c["fluctuation_early"], c["fluctuation_after_fill"]
        if np.isfinite(e) and np.isfinite(l_):
            out.append({"finding": "fluctuates early, settles as the bed rises", "variant": c["variant"],
                        "angle": c["angle"], "rate": c["rate_ml_s"], "fluctuation_early": e,
                        "fluctuation_after_fill": l_, "holds": bool(l_ < e)})
    return out


def write_markdown(path: Path, s: dict):
    L = ["| variant | α (°) | Q (ml/s) | t_end (s) | inserted | all in at (s) | bed (m) | mean gate p (Pa) "
         "| mean hopper p (Pa) | final hopper p (Pa) | balance err | wall time (s) |", "|" + "---|" * 12]
    for c in s["cases"]:
        r = c["run"] or {}
        L.append(f"| {c['variant']} | {c['angle']:g} | {c['rate_ml_s']:g} | {c['t_end']:.3g} | {c['inserted']} "
                 f"| {c['time_all_inserted_s']:.3g} | {c['bed_height_m']:.3g} | {c['mean_gate_pressure_Pa']:.4g} "
                 f"| {c['mean_hopper_pressure_Pa']:.4g} | {c['final_hopper_pressure_Pa']:.4g} "
                 f"| {c['balance_final']['relative_error']:+.2%} | {r.get('wall_time_s', float('nan')):.0f} |")
    L += ["", "| thesis finding | case | ours | holds |", "|---|---|---|---|"]
    for f in s["findings"]:
        case = ", ".join(f"{k} {f[k]:g}" for k in ("angle", "rate") if k in f) + f" ({f['variant']})"
        if "rates" in f or "angles" in f:
            label, xs = ("Q", f["rates"]) if "rates" in f else ("α", f["angles"])
            ours = (f"for {label} = " + ", ".join(f"{x:g}" for x in xs) + ": gate p "
                    + ", ".join(f"{p:.4g}" for p in f["mean_gate_pressure_Pa"]) + " Pa, hopper p "
                    + ", ".join(f"{p:.4g}" for p in f["mean_hopper_pressure_Pa"]) + " Pa")
        else:
            ours = f"fluctuation {f['fluctuation_early']:.3g} while filling, {f['fluctuation_after_fill']:.3g} after"
        L.append(f"| {f['finding']} | {case} | {ours} | {'yes' if f['holds'] else 'no'} |")
    for v in s.get("variant_effect", []):
        L.append(f"\nfast vs verbatim at α = {v['angle']:g}°, Q = {v['rate_ml_s']:g} ml/s over t in "
                 f"{v['window_s'][0]:.3g}..{v['window_s'][1]:.3g} s: mean C→D pressure {v['mean_cd_pressure_fast_Pa']:.4g} "
                 f"vs {v['mean_cd_pressure_verbatim_Pa']:.4g} Pa ({v['relative_difference_of_means']:+.1%}), "
                 f"rms difference bin by bin {v['rms_difference_over_mean']:.1%} of the mean (left against "
                 f"mirrored right hopper wall within one run: {v['left_right_rms_over_mean_verbatim']:.1%} verbatim, "
                 f"{v['left_right_rms_over_mean_fast']:.1%} fast); per wall, verbatim → fast: "
                 + ", ".join(f"{k} {v['per_wall_verbatim_Pa'][k]:.4g} → {v['per_wall_fast_Pa'][k]:.4g} Pa"
                             for k in v["per_wall_verbatim_Pa"]))
    path.write_text("\n".join(L) + "\n")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="small silo, short run (for the tests)")
    ap.add_argument("--angles", type=float, nargs="+", default=[15.0, 45.0, 60.0])
    ap.add_argument("--rates", type=float, nargs="+", default=[32.0, 172.0], help="ml/s")
    ap.add_argument("--variants", nargs="+", default=["fast"], choices=presets.VARIANTS)
    ap.add_argument("--n", type=int, default=7500)
    ap.add_argument("--t-end", type=float, default=130.0)
    ap.add_argument("--every", type=float, default=0.2, help="output interval, s")
    ap.add_argument("--seed", type=int, default=0,
                    help="random seed of the size mix and the inlet (another realisation of the same case)")
    ap.add_argument("--tag", default=None, help="results sub-folder (default: quick | full)")
    ap.add_argument("--results", default="results/fill")
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--force", action="store_true", help="re-run cases whose results exist")
    ap.add_argument("--analyse-only", action="store_true")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    geometry = {}
    if args.quick:
        geometry = QUICK
        args.n, args.t_end, args.every = 40, 0.7, 0.02
        args.rates = [30.0, 60.0]
        args.angles = [15.0, 45.0]  # two angles suffice to check the trend (the suite's time)
        args.variants = ["verbatim", "fast"]
        args.force = True
    outdir = Path(args.results) / (args.tag or ("quick" if args.quick else "full"))
    outdir.mkdir(parents=True, exist_ok=True)
    if not args.analyse_only:
        for variant in args.variants:
            # one verbatim case in quick mode: the comparison, not the sweep
            only = [(45.0, args.rates[-1])] if args.quick and variant == "verbatim" else None
            run_variant(outdir, variant, args.angles, args.rates, args, geometry, only)
    s = analyse(outdir)
    print(f"results, figures and summary in {outdir}/ (summary.md, summary.json, figures/, fig4_9_*.png)")
    return s


if __name__ == "__main__":
    import silojax

    silojax.configure()
    main()
