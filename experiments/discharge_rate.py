"""Discharge rate against outlet width: the 2D Beverloo law (not in the thesis).

    python experiments/discharge_rate.py --quick          # a small silo (the tests)
    python experiments/discharge_rate.py --outlets 0.04 0.05 0.06 0.08 --angle 45 --n 1500

One varied mass-flow run per outlet width D (``results/discharge/rate/varied_a<angle>_D<D>.h5``),
each ended once ``--stop-at`` (65 %) of the bed has left. The steady rate W (kg/s) of each is
the slope of the discharged mass over 10–60 % discharged (``silojax.silo.flow.steady_rate``);
then W/t = C ρ_b √g (D − k d)^{3/2} is fitted (``silojax.silo.flow.beverloo_fit``) with ρ_b the
settled bed's bulk density and d the mean diameter. The rate of a silo does not depend on
the height of its fill once that is a few outlet widths (the Janssen screening the
Beverloo law rests on), so a bed of 1,500 discs (about 0.3 m above a 45° hopper) gives the
rate of the thesis's 7,500 at a fifth of the cost; ``--n 7500`` checks that.

Writes ``beverloo.png`` (W against D with the fit; (W/t)^{2/3} against D, which the law makes
a straight line), ``rate_summary.json`` and ``rate_summary.md``.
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


def until_fraction(frac: float):
    """The preset's stop (empty, or an arch) or once ``frac`` of the bed has left."""
    def make(setup):
        base = setup.until()
        n0 = setup.config["discharge"]["count"]

        def stop(st):
            r = base(st)
            if r:
                return r
            return f"{frac:.0%} of the bed has left" if int(st.outlet.removed) >= frac * n0 else None

        return stop

    return make


def analyse(outdir: Path, angle: float) -> dict:
    rows = []
    for f in sorted(outdir.glob(f"varied_a{angle:g}_D*.h5"), key=lambda p: C.parse_name(p.stem)["outlet"]):
        d = read_results(f)
        sr = flow.steady_rate_or_none(d)
        act = d["particles/active"][0]
        rows.append({"outlet": C.parse_name(f.stem)["outlet"], "file": f.name, "steady_rate": sr,
                     "bulk_density": flow.bulk_density(d),
                     "mean_diameter": float(2 * np.mean(d["particles/radius"][0][act])),
                     "thickness": float(d["thickness"]), "arched": flow.arch_report(d)["arched"],
                     "run": sweep.run_info(f)})
    ok = [r for r in rows if r["steady_rate"] and not r["arched"]]
    s = {"angle": angle, "cases": rows, "fit": None}
    if len(ok) >= 3:
        rho_b = float(np.mean([r["bulk_density"] for r in ok]))
        dm = float(np.mean([r["mean_diameter"] for r in ok]))
        fit = flow.beverloo_fit([r["outlet"] for r in ok], [r["steady_rate"]["rate_kg_s"] for r in ok],
                                bulk_density=rho_b, diameter=dm, thickness=ok[0]["thickness"])
        s["fit"] = fit
        figure(outdir, fit)
    (outdir / "rate_summary.json").write_text(json.dumps(s, indent=1, default=float))
    write_markdown(outdir / "rate_summary.md", s)
    return s


def figure(outdir: Path, fit: dict):
    plt, _, _ = plot.pyplot()
    D, W = np.asarray(fit["outlets_m"]), np.asarray(fit["rates_kg_s"])
    Dd = np.linspace(max(fit["k"] * fit["diameter"], 0) + 1e-6, D.max() * 1.1, 200)
    Wd = fit["C"] * fit["bulk_density"] * np.sqrt(flow.G) * (Dd - fit["k"] * fit["diameter"]) ** 1.5 * fit["thickness"]
    fig, axs = plt.subplots(1, 2, figsize=(11, 4))
    axs[0].plot(D * 100, W, "ko", label="simulated (steady rate)")
    axs[0].plot(Dd * 100, Wd, "r-", label=f"Beverloo: C = {fit['C']:.3g}, k = {fit['k']:.3g}")
    axs[0].set_xlabel("outlet width D (cm)")
    axs[0].set_ylabel("mass flow rate W (kg/s)")
    axs[0].legend()
    axs[1].plot(D * 100, (W / fit["thickness"]) ** (2 / 3), "ko")
    axs[1].plot(Dd * 100, (Wd / fit["thickness"]) ** (2 / 3), "r-")
    axs[1].set_xlabel("outlet width D (cm)")
    axs[1].set_ylabel("(W/t)^(2/3)  (kg/(m s))^(2/3)")
    axs[1].set_title(f"linearised: R² = {fit['r2_linearised']:.4f}; rms error of W {fit['rel_rms_error']:.1%}",
                     fontsize=9)
    fig.suptitle(f"2D Beverloo fit, ρ_b = {fit['bulk_density']:.0f} kg/m³, d = {fit['diameter'] * 1e3:.2f} mm")
    plot.save(fig, outdir / "beverloo.png")


def write_markdown(path: Path, s: dict):
    L = [f"Discharge rate against outlet width, α = {s['angle']:g}°", "",
         "| D (m) | steady rate (kg/s) | (discs/s) | fit window (s) | ρ_b (kg/m³) | arch | wall time (s) |",
         "|---|---|---|---|---|---|---|"]
    for r in s["cases"]:
        sr = r["steady_rate"]
        L.append(f"| {r['outlet']:g} | " + (f"{sr['rate_kg_s']:.4g} | {sr['rate_particles_s']:.0f} | "
                 f"{sr['window_s'][0]:.3g}–{sr['window_s'][1]:.3g}" if sr else "– | – | –")
                 + f" | {r['bulk_density']:.0f} | {'yes' if r['arched'] else 'no'} | "
                 f"{r['run'].get('wall_time_s', float('nan')):.0f} |")
    f = s["fit"]
    if f:
        L += ["", f"Fit W/t = C ρ_b √g (D − k d)^(3/2): **C = {f['C']:.3g}, k = {f['k']:.3g}** "
              f"(ρ_b = {f['bulk_density']:.0f} kg/m³, d = {f['diameter'] * 1e3:.3g} mm); R² of the linearised fit "
              f"{f['r2_linearised']:.4f}, rms relative error of W {f['rel_rms_error']:.1%}."]
    path.write_text("\n".join(L) + "\n")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    C.add_options(ap, t_end=30.0)
    ap.set_defaults(n=1500, tag=None, every=0.05)  # a fine grid for the steady-rate fit
    ap.add_argument("--angle", type=float, default=45.0)
    ap.add_argument("--outlets", type=float, nargs="+", default=[0.04, 0.05, 0.06, 0.08])
    ap.add_argument("--stop-at", type=float, default=0.65, help="end a run once this fraction has left")
    args = ap.parse_args(argv)
    if args.tag is None:
        args.tag = "quick_rate" if args.quick else "rate"
    geometry, outdir = C.setup_args(args)
    if args.quick:  # at 30° the first bed is discharge_patterns' quick one (cached)
        args.angle, args.outlets = 30.0, [0.03, 0.04, 0.05]
    if not args.analyse_only:
        C.run_cases(outdir, args, geometry, [("varied", args.angle, D) for D in args.outlets],
                    until=until_fraction(args.stop_at))
    s = analyse(outdir, args.angle)
    print(f"results, figures and summary in {outdir}/ (rate_summary.md, rate_summary.json, beverloo.png)")
    return s


if __name__ == "__main__":
    import silojax

    silojax.configure()
    main()
