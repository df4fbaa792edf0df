"""Wall pressure while the silo discharges (thesis §4.3.2, Figs 4.19, 4.20, 4.26, 4.27): varied
against constant mass-flow, bottom angle.

    python experiments/discharge_pressure.py --quick     # a small silo (the tests)
    python experiments/discharge_pressure.py --angles 30 45 60 --n 7500 --t-end 100

Cases: varied and constant mass-flow at each of ``--angles`` through D = ``--outlet``
(0.06 m), one ``thesis-discharge`` run each, in the same folder and with the same names
as ``discharge_patterns.py`` (a run either experiment made is reused). Then:

- ``fig4_20.png``: average normal pressure along C→D over the first 90 s (or the whole run
  when shorter), varied mass-flow, one line per angle;
- ``fig4_27.png``: the same over the first 100 s, varied against constant, one panel per angle;
- ``fig4_19_26.png``: pressure against time on the thesis's hopper segments, varied and
  constant at the first angle;
- ``summary.json`` / ``summary.md``: the mean hopper-wall pressure (both hopper walls, the
  gate left out: it is open) of each case, the thesis's 3.3 kPa (30°) and 2.5 kPa (60°)
  beside ours, and the findings checked.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import _discharge_common as C
import numpy as np

from silojax import plot, sweep
from silojax.io import read_results
from silojax.silo import pressure

THESIS_MEAN_HOPPER_KPA = {30.0: 3.3, 60.0: 2.5}  # Fig 4.20, first 90 s, varied mass-flow
HORIZON = {"varied": 90.0, "constant": 100.0}  # Figs 4.20 and 4.27


def analyse(outdir: Path, angles, outlet: float) -> dict:
    runs = {}
    for f in sorted(outdir.glob("*_a*_D*.h5")):
        k = C.parse_name(f.stem)
        if k["outlet"] == outlet and k["angle"] in angles:
            runs[(k["mode"], k["angle"])] = (f, read_results(f))
    cases = []
    for (mode, a), (f, d) in sorted(runs.items(), key=lambda x: (x[0][0], x[0][1])):
        t1 = min(HORIZON[mode], float(d["time"][-1]))
        cases.append({"mode": mode, "angle": a, "outlet": outlet, "file": f.name, "t_end": float(d["time"][-1]),
                      "averaged_over_s": [0.0, t1], "mean_hopper_pressure_Pa": pressure.mean_pressure(d, t1=t1),
                      "thesis_mean_hopper_kPa": THESIS_MEAN_HOPPER_KPA.get(a) if mode == "varied" else None,
                      "removed": int(d["outlet/removed"][-1]), "run": sweep.run_info(f)})
    plt, _, _ = plot.pyplot()
    varied = [(f"α = {a:g}°", runs[("varied", a)][1]) for a in angles if ("varied", a) in runs]
    if varied:
        fig, ax = plt.subplots(figsize=(7, 4.3))
        plot.cd_pressure(ax, varied, 0.0, HORIZON["varied"], styles=(":", "-.", "--", "-"))
        ax.set_title("varied mass-flow, first 90 s or the whole run (cf. Fig 4.20)")
        plot.save(fig, outdir / "fig4_20.png")
    both = [a for a in angles if ("varied", a) in runs and ("constant", a) in runs]
    if both:
        fig, axs = plt.subplots(1, len(both), figsize=(6 * len(both), 4.3), squeeze=False)
        for ax, a in zip(axs[0], both):
            plot.cd_pressure(ax, [("varied", runs[("varied", a)][1]), ("constant", runs[("constant", a)][1])],
                             0.0, HORIZON["constant"], styles=("--", "-"))
            ax.set_title(f"α = {a:g}°, first 100 s or the whole run (cf. Fig 4.27)", fontsize=9)
        plot.save(fig, outdir / "fig4_27.png")
        a = both[0]
        fig, axs = plt.subplots(1, 2, figsize=(12, 4), sharey=True)
        for ax, mode in zip(axs, ("varied", "constant")):
            d = runs[(mode, a)][1]
            from silojax.silo.pressure import cd_bins

            plot.segment_pressure(ax, d, [k for k in plot.THESIS_SEGMENTS if k <= len(cd_bins(d))])
            ax.set_title(f"{mode} mass-flow, α = {a:g}° (cf. Fig {'4.19' if mode == 'varied' else '4.26'})")
        plot.save(fig, outdir / "fig4_19_26.png")
    s = {"cases": cases, "findings": findings(cases)}
    (outdir / "pressure_summary.json").write_text(json.dumps(s, indent=1, default=float))
    write_markdown(outdir / "pressure_summary.md", s)
    return s


def findings(cases) -> list:
    out = []
    v = sorted([c for c in cases if c["mode"] == "varied"], key=lambda c: c["angle"])
    if len(v) >= 2:
        p = [c["mean_hopper_pressure_Pa"] for c in v]
        out.append({"finding": "steeper angle -> lower mean hopper pressure (thesis: 3.3 kPa at 30, 2.5 kPa at 60)",
                    "angles": [c["angle"] for c in v], "mean_hopper_pressure_Pa": p, "holds": bool(p[-1] < p[0])})
    for c in v:
        k = [x for x in cases if x["mode"] == "constant" and x["angle"] == c["angle"]]
        if k:
            out.append({"finding": "constant mass-flow -> higher mean hopper pressure than varied",
                        "angle": c["angle"], "varied_Pa": c["mean_hopper_pressure_Pa"],
                        "constant_Pa": k[0]["mean_hopper_pressure_Pa"],
                        "holds": bool(k[0]["mean_hopper_pressure_Pa"] > c["mean_hopper_pressure_Pa"])})
    return out


def write_markdown(path: Path, s: dict):
    L = ["| mode | α (°) | D (m) | run (s) | averaged over (s) | mean hopper p (Pa) | thesis (Pa) | discs left "
         "| wall time (s) |", "|" + "---|" * 9]
    for c in s["cases"]:
        th = c["thesis_mean_hopper_kPa"]
        L.append(f"| {c['mode']} | {c['angle']:g} | {c['outlet']:g} | {c['t_end']:.3g} | "
                 f"{c['averaged_over_s'][0]:g}–{c['averaged_over_s'][1]:.3g} | {c['mean_hopper_pressure_Pa']:.4g} | "
                 f"{th * 1e3 if th else '–'} | {c['removed']} | {c['run'].get('wall_time_s', float('nan')):.0f} |")
    L += ["", "| thesis finding | ours | holds |", "|---|---|---|"]
    for f in s["findings"]:
        rounded = lambda v: np.round(v, 1).tolist() if isinstance(v, list) else (round(v, 1) if isinstance(v, float) else v)  # noqa: E731
        ours = ", ".join(f"{k} = {rounded(v)}"
                         for k, v in f.items() if k not in ("finding", "holds"))
        L.append(f"| {f['finding']} | {ours} | {'yes' if f['holds'] else 'no'} |")
    path.write_text("\n".join(L) + "\n")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    C.add_options(ap, t_end=100.0)
    ap.add_argument("--angles", type=float, nargs="+", default=[30.0, 45.0, 60.0])
    ap.add_argument("--outlet", type=float, default=0.06)
    args = ap.parse_args(argv)
    geometry, outdir = C.setup_args(args)
    if args.quick:
        args.angles, args.outlet = [30.0, 60.0], 0.03
    if not args.analyse_only:
        C.run_cases(outdir, args, geometry, [(mode, a, args.outlet) for a in args.angles
                                             for mode in ("varied", "constant")])
    s = analyse(outdir, args.angles, args.outlet)
    print(f"results, figures and summary in {outdir}/ (pressure_summary.md, pressure_summary.json, fig4_*.png)")
    return s


if __name__ == "__main__":
    import silojax

    silojax.configure()
    main()
