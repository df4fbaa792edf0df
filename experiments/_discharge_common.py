"""What the discharge experiments share: running cases of the ``thesis-discharge`` preset as
one batch (``silojax.sweep``) into ``<results>/<tag>/<mode>_a<angle>_D<outlet>.h5`` (the
batch's checkpoint beside them, the beds cached in ``<results>/beds``), the quick geometry,
and the command-line options."""
from __future__ import annotations

from pathlib import Path

from silojax import sweep
from silojax.silo import presets

# A 0.1 m wide silo with 150 discs of the Table 4.1 mix: every quick case (any angle, outlet
# or mode) is one compiled scene, since those are traced numbers.
QUICK = dict(width=0.1, height=0.3, n=150, sample_every=0.02, settle_time=1.0, arch_window=0.2)
QUICK_T_END = 0.25


def case_name(mode: str, angle: float, outlet: float) -> str:
    return f"{mode}_a{angle:g}_D{outlet:g}"


def parse_name(stem: str) -> dict:
    mode, a, D = stem.split("_")
    return {"mode": mode, "angle": float(a[1:]), "outlet": float(D[1:])}


def add_options(ap, t_end: float):
    ap.add_argument("--quick", action="store_true", help="small silo, short runs (for the tests)")
    ap.add_argument("--variant", default="fast", choices=presets.VARIANTS,
                    help="contact variant (fast: see experiments/README.md for what it changes)")
    ap.add_argument("--n", type=int, default=7500, help="discs in the bed")
    ap.add_argument("--t-end", type=float, default=t_end, help="end time, s (a varied run ends when empty)")
    ap.add_argument("--every", type=float, default=0.2, help="output interval, s")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--tag", default=None, help="results sub-folder (default: quick | full)")
    ap.add_argument("--results", default="results/discharge")
    ap.add_argument("--resume", action="store_true", help="continue killed runs from their checkpoints")
    ap.add_argument("--force", action="store_true", help="re-run cases whose results exist")
    ap.add_argument("--analyse-only", action="store_true")
    ap.add_argument("--no-progress", action="store_true")


def setup_args(args):
    """Geometry and the output folder; quick mode fixes the small silo."""
    geometry = {}
    if args.quick:
        geometry = dict(QUICK)
        args.n, args.every = geometry.pop("n"), geometry.pop("sample_every")
        args.t_end = min(args.t_end, QUICK_T_END)
    outdir = Path(args.results) / (args.tag or ("quick" if args.quick else "full"))
    outdir.mkdir(parents=True, exist_ok=True)
    return geometry, outdir


def build(args, geometry, mode, angle, outlet, **kw):
    return presets.silo_discharge(angle, mode, outlet=outlet, variant=args.variant, n=args.n, t_end=args.t_end,
                                  sample_every=args.every, seed=args.seed,
                                  bed_cache=Path(args.results) / "beds", **geometry, **kw)


def run_cases(outdir: Path, args, geometry: dict, cases, until=None, **kw) -> list:
    """Run the (mode, angle, outlet) ``cases`` as one batch into ``<mode>_a<angle>_D<outlet>.h5``
    (``silojax.sweep.run_cases``: one compiled, vmapped run, each case stopped by its own rule
    and held while the others go on; the beds made or loaded one by one first). Cases whose
    results exist are skipped (``--force`` re-runs them, ``--resume`` continues a killed batch)."""
    return sweep.run_cases(lambda v: build(args, geometry, v["mode"], v["angle"], v["outlet"], **kw),
                           [{"mode": m, "angle": a, "outlet": D} for m, a, D in cases], outdir,
                           names=[case_name(*c) for c in cases], force=args.force, resume=args.resume,
                           until=until, record_start=True, progress=not args.no_progress)

