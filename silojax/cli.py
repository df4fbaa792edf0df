"""Command line: ``silojax run | info | plot`` (no module imports this one)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _load(path):
    from .scenefile import load_scene

    return load_scene(path)


def cmd_info(args) -> int:
    import numpy as np

    from .stability import format_report

    s = _load(args.scene)
    st = s.state
    R = np.asarray(st.radius)
    m = np.asarray(st.mass)
    print(f"scene {args.scene}: {s.scene.n} particles, {s.scene.n_walls} walls "
          f"({s.scene.n_bins} sensor bins), neighbours: {s.scene.neighbor}, integrator: {s.scene.integrator}")
    for r in np.unique(R):
        sel = R == r
        print(f"  radius {r:.5g} m: {sel.sum()} particles, mass {m[sel][0]:.4e} kg, "
              f"inertia {np.asarray(st.inertia)[sel][0]:.4e} kg m^2")
    print(f"  t_end = {s.t_end} s, output every {s.sample_every} s, thickness {s.scene.thickness} m")
    print(format_report(s.report))
    if not s.report["stable"]:
        from .stability import refuse_message

        print("\nREFUSED: " + refuse_message(s.report).splitlines()[0])
        print("  " + refuse_message(s.report).splitlines()[1])
        return 2
    print(f"\nstable: dt = {s.report['dt']:.4g} s <= bound {s.report['dt_stable']:.4g} s")
    return 0


def cmd_run(args) -> int:
    from .runner import SimulationUnstable
    from .stability import format_report

    s = _load(args.scene)
    print(format_report(s.report), file=sys.stderr)
    out = Path(args.output)
    ck = args.checkpoint or s.options.get("checkpoint") or str(out.with_suffix(".checkpoint.npz"))
    try:
        res = s.run(out=out, checkpoint=ck, resume=args.resume, progress=not args.no_progress)
    except SimulationUnstable as e:
        print(f"error: {e}", file=sys.stderr)
        return 3
    print(f"wrote {out} and {out.with_suffix('.xdmf')} (open the .xdmf in ParaView); "
          f"checkpoint {ck}")
    print(f"{res.steps} steps in {res.wall_time:.1f} s: {res.particle_steps_per_second:.3g} particle-steps/s")
    return 0


def cmd_plot(args) -> int:
    from .plot import plot_results

    paths = plot_results(args.results, args.output)
    for p in paths:
        print(f"wrote {p}")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="silojax", description="Differentiable DEM for silos (JAX).")
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("run", help="run a scene file and write HDF5 results")
    p.add_argument("scene", help="scene TOML file")
    p.add_argument("-o", "--output", required=True, help="results file (.h5)")
    p.add_argument("--checkpoint", help="checkpoint file (default OUT.checkpoint.npz)")
    p.add_argument("--resume", action="store_true", help="continue from the checkpoint")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(fn=cmd_run)
    p = sub.add_parser("info", help="masses, collision time, damping and stable dt of a scene")
    p.add_argument("scene")
    p.set_defaults(fn=cmd_info)
    p = sub.add_parser("plot", help="figures from a results file")
    p.add_argument("results")
    p.add_argument("-o", "--output", default=None, help="folder for the PNGs (default: beside the file)")
    p.set_defaults(fn=cmd_plot)
    args = ap.parse_args(argv)
    from .scenefile import SceneError
    from .stability import UnstableSetup

    try:
        return args.fn(args)
    except (SceneError, UnstableSetup) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
