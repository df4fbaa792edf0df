"""Discharge patterns (thesis §4.3.2, Figs 4.11–4.18, 4.24–4.25): bottom angle,
arching, flow zones, velocity and rotation fields.

    python experiments/discharge_patterns.py --quick      # a small silo, about a minute (the tests)
    python experiments/discharge_patterns.py --angles 15 30 45 60 --n 7500 --t-end 100
    python experiments/discharge_patterns.py --angles 30 --constant-angles 30 --n 7500 --t-end 3

Cases (each one ``thesis-discharge`` run, ``results/discharge/<tag>/<mode>_a<angle>_D<outlet>.h5``,
the settled bed of each silo cached in ``results/discharge/beds``):

- varied mass-flow at each of ``--angles`` through D = ``--outlet`` (0.06 m, as the thesis);
- the arch case, α = 15°, D = ``--arch-outlet`` (0.04 m), unless ``--no-arch``;
- constant mass-flow at each of ``--constant-angles`` (the thesis's fields are at 30°).

Then, over every results file in the folder:

- per run (``figures/``): band pattern at four times, discharge and pressure, velocity /
  rotation / flow-zone maps, the arch if one formed (``silojax plot``);
- ``fig4_15.png``: the varied runs side by side when the same fraction (``--at``, 30 %) of
  the bed has left; the thesis compares them at the same time (100 s), but our discharges
  differ in length from the thesis's (experiments/README.md);
- ``summary.json`` / ``summary.md``: steady rate, how V-shaped the bands are (``v_depth``),
  zone fractions, arch report, run times; the thesis's findings checked against ours.

``--quick`` runs a 0.1 m wide, 0.3 m high silo of 150 discs for 0.25 s at 30° and 60°
(D = 0.03 m), its arch case at 15° with D = 0.01 m (under two diameters) and constant
mass-flow at 30° and 60° (so ``discharge_pressure --quick`` runs nothing new); its numbers
are not the thesis's.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import _discharge_common as C
import numpy as np

from silojax import plot, sweep
from silojax.io import read_results
from silojax.silo import flow


def analyse(outdir: Path, at: float) -> dict:
    figs = outdir / "figures"
    figs.mkdir(exist_ok=True)
    cases = []
    data = {}
    for f in sorted(outdir.glob("*_a*_D*.h5")):
        key = C.parse_name(f.stem)
        d = read_results(f)
        data[f.stem] = d
        plot.plot_discharge(d, figs, f.stem)
        sr = flow.steady_rate_or_none(d)
        arch = flow.arch_report(d)
        depth, t_depth = flow.v_depth(d, at)
        c = dict(key, file=f.name, t_end=float(d["time"][-1]), removed=int(d["outlet/removed"][-1]),
                 in_silo=int(d["counts/active"][-1]), steady_rate=sr, v_depth_m=depth, v_depth_time_s=t_depth,
                 arched=arch["arched"], t_arch_s=arch["t_arch"], arch_discs=len(arch["chain"]) if arch["arched"] else 0,
                 run=sweep.run_info(f))
        if "particles/position" in d and len(d["time"]) > 2:
            t0, t1 = flow.fields_window(d, sr)
            z = flow.classify_zones(flow.grid_fields(d, t0, t1, cell=plot.field_cell(d)))
            c["zones"] = {"plug_speed_m_s": z["plug_speed"], "fractions": z["fractions"], "window_s": [t0, t1]}
        cases.append(c)
    varied = sorted([c for c in cases if c["mode"] == "varied" and c["outlet"] == _main_outlet(cases)],
                    key=lambda c: c["angle"])
    if varied:
        fig4_15(outdir, [data[Path(c["file"]).stem] for c in varied], at)
    s = {"cases": cases, "findings": findings(cases, varied), "compare_at_fraction": at}
    (outdir / "summary.json").write_text(json.dumps(s, indent=1, default=float))
    write_markdown(outdir / "summary.md", s)
    return s


def _main_outlet(cases):
    """The outlet most varied runs share (the angle sweep's)."""
    ds = [c["outlet"] for c in cases if c["mode"] == "varied"]
    return max(set(ds), key=ds.count) if ds else None


def fig4_15(outdir: Path, runs: list, at: float):
    plt, _, _ = plot.pyplot()
    walls = (runs[0]["walls/a"], runs[0]["walls/b"])
    span = np.ptp(np.concatenate(walls), axis=0)
    fig, axs = plt.subplots(1, len(runs), figsize=(3 * len(runs), 3.0 * span[1] / span[0] + 1.2), squeeze=False)
    for ax, d in zip(axs[0], runs):
        m = d["outlet/removed_mass"]
        k = np.flatnonzero(m >= at * (m[0] + d["outlet/mass_in_silo"][0]))
        i = int(k[0]) if len(k) else len(m) - 1
        w = (d["walls/a"], d["walls/b"])
        plot.draw_layers(ax, d["particles/position"][i], d["particles/radius"][i], d["particles/active"][i],
                         d["particles/layer"][i], w)
        plot.silo_limits(ax, w)
        ax.set_title(f"α = {d['scene']['silo']['angle']:g}°, t = {d['time'][i]:.3g} s", fontsize=9)
    fig.suptitle(f"discharge patterns when {at:.0%} of the bed has left (cf. thesis Fig 4.15)")
    plot.save(fig, outdir / "fig4_15.png")


def findings(cases, varied) -> list:
    out = []
    rated = [c for c in varied if c["steady_rate"]]
    if len(rated) >= 2:
        r = [c["steady_rate"]["rate_kg_s"] for c in rated]
        out.append({"finding": "steeper angle -> faster discharge", "angles": [c["angle"] for c in rated],
                    "rates_kg_s": r, "holds": bool(np.all(np.diff(r) > 0))})
    dep = [c for c in varied if np.isfinite(c["v_depth_m"])]
    if len(dep) >= 2:
        v = [c["v_depth_m"] for c in dep]
        out.append({"finding": "steeper angle -> V-shaped interfaces", "angles": [c["angle"] for c in dep],
                    "v_depth_m": v, "holds": bool(np.all(np.diff(v) > 0))})
    for c in cases:
        if c["mode"] == "varied" and c["angle"] == 15.0 and c not in varied:
            out.append({"finding": "stable arch at 15 deg, D = 0.04 m (thesis: flow stops at t = 19 s)",
                        "outlet": c["outlet"], "arched": c["arched"], "t_arch_s": c["t_arch_s"],
                        "t_end": c["t_end"], "holds": bool(c["arched"])})
    return out


def write_markdown(path: Path, s: dict):
    L = ["| mode | α (°) | D (m) | t_end (s) | left | in silo | steady rate (kg/s) | (discs/s) | V-depth (mm) "
         "| arch | pipe / feed / plug / stagnant | wall time (s) |", "|" + "---|" * 12]
    for c in s["cases"]:
        sr = c["steady_rate"]
        z = c.get("zones", {}).get("fractions", {})
        L.append(f"| {c['mode']} | {c['angle']:g} | {c['outlet']:g} | {c['t_end']:.3g} | {c['removed']} | {c['in_silo']} "
                 f"| {sr['rate_kg_s']:.3g} | {sr['rate_particles_s']:.0f} | " if sr else
                 f"| {c['mode']} | {c['angle']:g} | {c['outlet']:g} | {c['t_end']:.3g} | {c['removed']} "
                 f"| {c['in_silo']} | – | – | ")
        L[-1] += (f"{c['v_depth_m'] * 1e3:.3g} | " + (f"yes, t = {c['t_arch_s']:.3g} s, {c['arch_discs']} discs"
                  if c["arched"] else "no") + " | "
                  + " / ".join(f"{z.get(k, float('nan')):.0%}" for k in ("pipe", "pipe-feed", "plug", "stagnant"))
                  + f" | {c['run'].get('wall_time_s', float('nan')):.0f} |")
    L += ["", f"V-depth: band that started at mid-height, mean height near the walls less near the centre, when "
          f"{s['compare_at_fraction']:.0%} of the bed has left. Zones: the rule of silojax.silo.flow.", "",
          "| thesis finding | ours | holds |", "|---|---|---|"]
    for f in s["findings"]:
        ours = ", ".join(f"{k} = {v}" for k, v in f.items() if k not in ("finding", "holds"))
        L.append(f"| {f['finding']} | {ours} | {'yes' if f['holds'] else 'no'} |")
    path.write_text("\n".join(L) + "\n")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    C.add_options(ap, t_end=100.0)
    ap.add_argument("--angles", type=float, nargs="*", default=[15.0, 30.0, 45.0, 60.0], help="varied mass-flow")
    ap.add_argument("--constant-angles", type=float, nargs="*", default=[30.0])
    ap.add_argument("--outlet", type=float, default=0.06)
    ap.add_argument("--arch-outlet", type=float, default=0.04)
    ap.add_argument("--no-arch", action="store_true")
    ap.add_argument("--at", type=float, default=0.3, help="fraction discharged at which to compare (fig4_15)")
    args = ap.parse_args(argv)
    geometry, outdir = C.setup_args(args)
    if args.quick:
        # constant mass-flow at both angles: discharge_pressure's quick cases, which it then reuses
        args.angles, args.constant_angles, args.outlet, args.arch_outlet = [30.0, 60.0], [30.0, 60.0], 0.03, 0.01
    if not args.analyse_only:
        cases = [("varied", a, args.outlet) for a in args.angles]
        cases += [] if args.no_arch else [("varied", 15.0, args.arch_outlet)]
        cases += [("constant", a, args.outlet) for a in args.constant_angles]
        C.run_cases(outdir, args, geometry, cases)
    s = analyse(outdir, args.at)
    print(f"results, figures and summary in {outdir}/ (summary.md, summary.json, figures/, fig4_15.png)")
    return s


if __name__ == "__main__":
    import silojax

    silojax.configure()
    main()
