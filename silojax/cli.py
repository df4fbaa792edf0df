"""Command line: ``silojax run | sweep | calibrate | air | info | plot | presets`` (no module imports this one).

``silojax run`` takes a TOML scene file or a preset name (``silojax presets`` lists them),
e.g. ``silojax run thesis-fill --angle 45 --rate 32 -o fill.h5``.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

PRESET_OPTIONS = ("angle", "rate", "mode", "variant", "outlet", "n", "t_end", "every", "dtype", "seed")
COMMON_OPTIONS = ("dtype", "seed")


def _check_preset_options(name, given: dict, args) -> None:
    """SceneError unless ``given`` (option -> value) are options of preset ``name``, and
    no --set was given (that is for scene files)."""
    from silojax.config.scenefile import SceneError
    from silojax.silo import presets

    allowed = set(presets.PRESETS[name]["options"]) | set(COMMON_OPTIONS)
    options = ", ".join("--" + k.replace("_", "-") for k in sorted(allowed))
    wrong = [k for k in given if k not in allowed]
    if wrong:
        raise SceneError(f"preset {name} takes no {', '.join('--' + k.replace('_', '-') for k in wrong)}; "
                         f"its options: {options}")
    if getattr(args, "set", None):
        raise SceneError(f"--set is for scene files; preset {name} takes options: {options}")


def _scene_path(name) -> Path:
    """A scene file's path, or the bundled scene called ``name``; SceneError naming the
    presets and bundled scenes otherwise (``config.build.kind``)."""
    from silojax.config.build import kind, scene_path
    from silojax.config.scenefile import SceneError

    if kind(name) != "scene file":
        raise SceneError(f"'{name}' is a preset, not a scene file")
    return scene_path(name)


def _load(path, args=None):
    """The Setup of ``silojax run/info PATH``: ``config.build`` with the command line's preset
    options (``--angle`` ...) or ``--set`` overrides, each refused where it does not belong."""
    from silojax.config.build import build
    from silojax.config.scenefile import SceneError
    from silojax.silo import presets

    given = {k: getattr(args, k) for k in PRESET_OPTIONS if args is not None and getattr(args, k, None) is not None}
    if path in presets.PRESETS:
        _check_preset_options(path, given, args)
        return build(path, given)
    if given:
        raise SceneError(f"options {', '.join('--' + k.replace('_', '-') for k in given)} belong to presets "
                         f"({', '.join(presets.PRESETS)}); '{path}' is a scene file — set them in it, "
                         "or with --set SECTION.KEY=VALUE")
    return build(path, overrides=getattr(args, "set", None) or ())


def cmd_presets(args: argparse.Namespace) -> int:
    from silojax.config.scenefile import BUNDLED
    from silojax.silo.presets import describe

    print(describe())
    print("\nbundled scene files (silojax run NAME, silojax info NAME; silojax air for air-*):")
    for f in sorted(BUNDLED.glob("*.toml")):
        first = next((ln[1:].strip() for ln in f.read_text().splitlines() if ln.startswith("#")), "")
        print(f"  {f.stem:16s} {first}")
    return 0


def cmd_info(args: argparse.Namespace) -> int:
    import numpy as np

    from silojax.dem.stability import format_report

    s = _load(args.scene, args)
    st = s.state
    R = np.asarray(st.particles.radius)
    m = np.asarray(st.particles.mass)
    print(f"scene {args.scene}: {s.scene.n} particles, {s.scene.n_walls} walls "
          f"({s.scene.n_bins} sensor bins), neighbours: {s.scene.neighbor}, integrator: {s.scene.integrator}")
    for r in np.unique(R):
        sel = R == r
        print(f"  radius {r:.5g} m: {sel.sum()} particles, mass {m[sel][0]:.4e} kg, "
              f"inertia {np.asarray(st.particles.inertia)[sel][0]:.4e} kg m^2")
    print(f"  t_end = {s.t_end} s, output every {s.sample_every} s, thickness {s.scene.thickness} m")
    dc = s.config.get("discharge")
    if dc:
        from pathlib import Path as _P

        cached = "cached" if _P(s.bed_path).exists() else "made and cached on the first run"
        print(f"  discharge: {dc['mode']} mass-flow through D = {s.config['silo']['outlet']} m; a disc has left "
              f"below y = {dc['y_cut']:.3g} m; initial bed {s.bed_path} ({cached})")
    ic = s.config.get("inlet")
    if ic:
        print(f"  inlet: Q = {ic['rate']:g} ml/s through {ic['lower']} .. {ic['upper']} m, {ic['count']} particles, "
              f"band fill fraction ~{ic['estimate']['fill_fraction']:.3g}"
              + (f", all in after {ic['time_to_insert_all']:.3g} s" if "time_to_insert_all" in ic else ""))
    print(format_report(s.report))
    for note in s.notes:
        print("note: " + note)
    if not s.report["stable"]:
        from silojax.dem.stability import refuse_message

        print("\nREFUSED: " + refuse_message(s.report).splitlines()[0])
        print("  " + refuse_message(s.report).splitlines()[1])
        return 2
    print(f"\nstable: dt = {s.report['dt']:.4g} s <= bound {s.report['dt_stable']:.4g} s")
    return 0


def _run_files(out: Path, ck: str, resume: bool, overwrite: bool) -> None:
    """Refuse to overwrite a run's files by accident, and to resume one that is not there."""
    from silojax.config.scenefile import SceneError

    chunks = out.with_name(out.name + ".d")
    if resume:
        if not Path(ck).exists():
            raise SceneError(f"--resume: no checkpoint at {ck} (a run writes one after every chunk); "
                             "run without --resume to start from t = 0")
        return
    there = [str(p) for p in (out, chunks, Path(ck)) if p.exists()]
    if there and not overwrite:
        raise SceneError(f"{', '.join(there)} already there (from an earlier run, perhaps a stopped one): "
                         "continue it with --resume, or start again with --overwrite")


def cmd_run(args: argparse.Namespace) -> int:
    from silojax.dem.inlet import InletBlocked
    from silojax.dem.runner import SimulationUnstable
    from silojax.dem.stability import format_report

    s = _load(args.scene, args)
    say = (lambda *a: None) if args.quiet else (lambda m: print(m, file=sys.stderr))  # noqa: E731
    if args.verbose:
        say(format_report(s.report))
    else:
        r = s.report
        say(f"dt = {r['dt']:.4g} s, stable up to {r['dt_stable']:.4g} s ({r['integrator']}; "
            "silojax info or --verbose shows every contact mode)")
    for note in s.notes:
        say("note: " + note)
    out = Path(args.output)
    opts = s.options
    ck = args.checkpoint or opts.get("checkpoint") or str(out.with_suffix(".checkpoint.npz"))
    _run_files(out, ck, args.resume, args.overwrite)
    try:
        res = s.run(out=out, checkpoint=ck, resume=args.resume, progress=not (args.no_progress or args.quiet),
                    **({"log": None} if args.quiet else {}))
    except (SimulationUnstable, InletBlocked) as e:
        print(f"error: {e}", file=sys.stderr)
        return 3
    except KeyboardInterrupt:
        import json

        import numpy as np

        t = "t = 0 s (no chunk finished)"
        if Path(ck).exists():
            with np.load(ck, allow_pickle=False) as z:
                t = f"t = {json.loads(str(z['__meta__'])).get('time', float('nan')):.6g} s"
        print(f"\ninterrupted at {t}; results kept in {out.with_name(out.name + '.d')} and {ck}; "
              f"continue with: {_resume_command(args)}", file=sys.stderr)
        return 130
    if res.stopped:
        print(f"ended early: {res.stopped}")
    if s.bed_path and not args.quiet:
        print(f"initial bed: {s.bed_path}")
    print(f"wrote {out} and {out.with_suffix('.xdmf')} (open the .xdmf in ParaView); "
          f"checkpoint {ck}")
    if not args.quiet:
        print(f"{res.steps} steps in {res.wall_time:.1f} s: {res.particle_steps_per_second:.3g} particle-steps/s")
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    from silojax.plot import compare_cd, plot_results

    paths = []
    for r in args.results:
        paths += plot_results(r, args.output)
    if len(args.results) > 1:  # several silo runs: their C→D profiles side by side (Fig 4.9)
        out = Path(args.output or Path(args.results[0]).parent) / "compare_cd.png"
        paths.append(compare_cd(args.results, out))
    for p in paths:
        print(f"wrote {p}")
    return 0


def cmd_air(args: argparse.Namespace) -> int:
    """The air–particle ALE model (thesis chapter V) on an air scene file."""
    import json

    from silojax.config.build import scene_path
    from silojax.fluid import scene as fscene

    path = scene_path(args.scene)  # a file, or a bundled scene's name, as for run and info
    if path is None:
        print(f"error: air scene '{args.scene}' not found (bundled: air-silo, air-quick)", file=sys.stderr)
        return 2
    try:
        sc = fscene.load(path)
    except ValueError as e:  # the scene's own checks name the field, value and range
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.t_end is not None:
        sc.t_end = args.t_end
    for k, v in sc.reynolds().items():
        print(f"{k}: {v:.4g}")
    try:
        summary, _ = fscene.run_scene(sc, args.output, progress=not args.no_progress, quiet=args.no_progress)
    except RuntimeError as e:  # the coupled run cannot go on (its message says why and where)
        print(f"error: {e}", file=sys.stderr)
        return 3
    print(json.dumps({k: summary[k] for k in ("triangles at t = 0", "steps", "remeshes", "particles left",
                                              "min element quality", "wall time s")}, default=float))
    print(f"wrote {args.output}")
    return 0


def cmd_calibrate(args: argparse.Namespace) -> int:
    """Fit contact parameters to a target wall-pressure curve: OUTDIR/result.json, calibration.png."""
    import json
    import time

    from silojax import calibrate as cal
    from silojax.plot import calibration_figure

    cfg_path = Path(args.config)
    c = cal.load_config(cfg_path)
    if args.steps is not None:
        c["steps"] = args.steps
        cal.check_config(c)
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    prob = cal.problem_from_config(c, cfg_path.parent)
    print(f"calibrating {', '.join(prob.names)} on '{prob.observable.kind}' ({prob.target.size} values), "
          f"{prob.n_samples} samples of {prob.steps_per_sample} steps (dt = {prob.scene.dt:.4g} s, stable up to "
          f"{prob.report['dt_stable']:.4g} s at the stiffest bounds)"
          + (f", ensemble of {prob.ensemble}" if prob.ensemble else ""),
          file=sys.stderr)
    spc = cal.steps_per_collision(prob)
    if spc < 20:
        print(f"warning: at the stiffest bounds a collision lasts only {spc:.3g} steps (stable, but coarse); "
              "a lower upper bound on the stiffness or a smaller [scene] dt resolves it better", file=sys.stderr)
    prepared = cal.ready(prob)  # the first rollout (neighbour list grown if it overflows)
    prob, vg = prepared[0], prepared[1]
    check = cal.gradient_check(prob, rel_steps=tuple(c.get("check_steps", (1e-2, 1e-5))), vg=vg)
    for r in check:
        print(f"gradient check {r['parameter']}: autodiff {r['autodiff']:.6g}, central difference "
              f"(h = {r['h']:g} in log p) {r['central']:.6g}, relative error {r['rel_error']:.2e}", file=sys.stderr)
    res = cal.fit(prob, optimizer=c.get("optimizer", "adam"), learning_rate=c.get("learning_rate", 0.1),
                  steps=c.get("steps", 40), ftol=c.get("ftol", 1e-4), gtol=c.get("gtol", 1e-6),
                  progress=not args.no_progress, prepared=prepared)
    d = cal.result_dict(res, check)
    d["wall_time_s"] = time.perf_counter() - t0
    d["config"] = c
    (out / "result.json").write_text(json.dumps(d, indent=1))
    fig = calibration_figure(d, out / "calibration.png")
    for n, v in res.values.items():
        print(f"{n}: {res.initial[n]:.6g} -> {v:.6g}")
    print(f"loss {d['loss'][0]:.3g} -> {min(d['loss']):.3g} in {d['iterations']} iterations "
          f"({'converged: ' if res.converged else 'not converged: '}{res.reason}), {d['wall_time_s']:.1f} s")
    print(f"wrote {out / 'result.json'} and {fig}")
    return 0


def cmd_sweep(args: argparse.Namespace) -> int:
    """Many cases of one scene in one compiled, vmapped run: DIR/<case>.h5, summary.csv/.md,
    compare_cd.png and pressure.png."""
    import shutil

    from silojax import sweep as sw
    from silojax.config.scenefile import SceneError
    from silojax.silo import presets

    out = Path(args.output)
    K, me = args.processes, args.process_id
    if K < 1 or not 0 <= me < K:
        raise SceneError(f"--processes {K} --process-id {me}: allowed --processes >= 1 and --process-id in "
                         f"0 .. {max(K, 1) - 1}")
    if (K > 1) != (args.coordinator is not None):
        raise SceneError("--processes N (N >= 2) and --coordinator HOST:PORT go together: every process is "
                         "given both, and its own --process-id")
    who = f"process {me} of {K}: " if K > 1 else ""
    say = (lambda *a: None) if args.quiet else (lambda m: print(who + m, file=sys.stderr))  # noqa: E731
    given = {k: getattr(args, k) for k in PRESET_OPTIONS if getattr(args, k, None) is not None}
    ck = out / sw.process_checkpoint(me, K)
    if args.resume:
        if not ck.exists():
            raise SceneError(f"--resume: no sweep checkpoint at {ck}; run without --resume to start from t = 0")
    elif out.exists() and any(out.iterdir()) and not args.overwrite:  # before any bed is settled
        raise SceneError(f"{out} is not empty (an earlier sweep, perhaps a stopped one): continue it with "
                         "--resume, or start again with --overwrite")
    if K > 1:
        if not args.resume and out.exists() and me == 0:
            shutil.rmtree(out)  # --overwrite (checked above), before any process writes
        sw.join(args.coordinator, K, me)  # every process has checked the folder once this returns
    if args.scene in presets.PRESETS:
        _check_preset_options(args.scene, given, args)
        # (the options by their command-line names: config.build takes --every as every)
        axes = {k: v for k, v in given.items() if len(v) > 1}
        fixed = {k: v[0] for k, v in given.items() if len(v) == 1}
        if not axes:
            raise SceneError(f"give at least one option of {args.scene} more than one value, e.g. --angle 15 45 60")
        setups, values = sw.preset_cases(args.scene, axes, fixed, args.zip)
    else:
        if given:
            raise SceneError(f"options {', '.join('--' + k.replace('_', '-') for k in given)} belong to presets; "
                             f"a scene file sweeps the keys of its [sweep] table")
        path = _scene_path(args.scene)
        if args.zip:
            raise SceneError("--zip is for preset options; a scene file sets zip = true in its [sweep] table")
        setups, values = sw.scene_file_cases(path, args.set or ())
    mine = sw.process_cases(len(values), K, me)
    b, until = sw.prepare([setups[i] for i in mine], [values[i] for i in mine],
                          progress=not (args.no_progress or args.quiet), log=say)
    if K == 1 and not args.resume and out.exists():
        shutil.rmtree(out)  # --overwrite (checked above)
    if setups[0].options.get("contacts"):
        say("note: a sweep writes no contact lists ([output] contacts); run a case alone with silojax run for them")
    r = setups[mine[0]].report
    say(f"{len(mine)} cases of {b.scene.n} particles in one batch" + (f" ({len(values)} in the sweep)" if K > 1 else "")
        + f"; dt = {r['dt']:.4g} s (stable up to {r['dt_stable']:.4g} s for case {b.names[0]}; every case is checked)")
    try:
        res = sw.run(b, out, chunk_steps=setups[0].options.get("chunk_steps", 2000),
                     progress=not (args.no_progress or args.quiet), until=until, resume=args.resume,
                     devices=args.devices or 1, record_start=until is not None, log=say, checkpoint=ck)
        if K > 1:
            import jax

            sw.write_process_report(out, me, K, res)
            say("done; waiting for the other processes")
            jax.distributed.shutdown()  # returns once every process has written its report
            if me != 0:
                for c in res.cases:
                    print(f"{c.name}: {c.status}" + (f" ({c.reason})" if c.reason else ""))
                return 3 if any(c.status == "failed" for c in res.cases) else 0
            res = sw.read_process_reports(out, K)
    except KeyboardInterrupt:
        print(f"\ninterrupted; the cases' results so far are in {out}; continue with: {_resume_command(args)}",
              file=sys.stderr)
        return 130
    rows = [sw.case_row(c) for c in res.cases]
    csv_path, md_path = sw.write_summary(out, rows)
    paths = [c.path for c in res.cases]
    figures = []
    from silojax.plot import compare_cd, sweep_pressure

    try:
        figures.append(compare_cd(paths, out / "compare_cd.png"))
    except ValueError as e:  # not a silo, or a case without samples
        say(f"note: no compare_cd.png ({e})")
    figures.append(sweep_pressure(paths, out / "pressure.png", labels=[c.name for c in res.cases]))
    failed = [c for c in res.cases if c.status == "failed"]
    for c in res.cases:
        print(f"{c.name}: {c.status}" + (f" ({c.reason})" if c.reason else ""))
    print(f"wrote {len(paths)} case files, {csv_path}, {md_path}, " + ", ".join(map(str, figures)))
    if not args.quiet:
        print(f"{res.steps} steps of {len(paths)} cases in {res.wall_time:.1f} s: "
              f"{res.particle_steps_per_second:.3g} particle-steps/s")
    return 3 if failed else 0


def _preset_args(p, many: bool = False):
    g = p.add_argument_group("preset options (see `silojax presets`)" + ("; several values sweep them" if many else ""))
    kw = {"nargs": "+"} if many else {}
    g.add_argument("--angle", type=float, help="bottom angle from the horizontal, degrees", **kw)
    g.add_argument("--rate", type=float, help="inlet rate Q, ml/s of solid", **kw)
    g.add_argument("--mode", help="discharge: varied | constant mass-flow", **kw)
    g.add_argument("--variant", help="contact variant: verbatim | fast", **kw)
    g.add_argument("--outlet", type=float, help="outlet width D, m", **kw)
    g.add_argument("-n", "--n", type=int, help="number of particles", **kw)
    g.add_argument("--t-end", dest="t_end", type=float, help="end time, s", **kw)
    g.add_argument("--every", type=float, help="output interval, s", **kw)
    g.add_argument("--dtype", help="float64 | float32", **kw)
    g.add_argument("--seed", type=int, help="random seed (size mix, inlet positions)", **kw)
    p.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE",
                   help="override a key of a scene file, checked like the file (repeatable), "
                        "e.g. --set scene.t_end=0.2 --set contact.kn=2e4")


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("silojax")
    except PackageNotFoundError:
        return "unknown (not installed)"


def parser() -> argparse.ArgumentParser:
    """The command line's parser (``main`` runs what it parses; the README's lines are checked
    against it)."""
    ap = argparse.ArgumentParser(prog="silojax", description="Differentiable DEM for silos (JAX).")
    ap.add_argument("--version", action="version", version=f"silojax {_version()}")
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("run", help="run a scene file or a preset and write HDF5 results")
    p.add_argument("scene", help="scene TOML file, or a preset name (see `silojax presets`)")
    _preset_args(p)
    p.add_argument("-o", "--output", required=True, help="results file (.h5)")
    p.add_argument("--checkpoint", help="checkpoint file (default OUT.checkpoint.npz)")
    p.add_argument("--resume", action="store_true", help="continue from the checkpoint")
    p.add_argument("--overwrite", action="store_true", help="replace the results and checkpoint of an earlier run")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar, report or notes: errors and the last line")
    p.add_argument("-v", "--verbose", action="store_true", help="print the stability table of every contact mode")
    p.set_defaults(fn=cmd_run)
    p = sub.add_parser("sweep", help="many cases of a preset or scene file in one compiled, vmapped run")
    p.add_argument("scene", help="preset name (options with several values are swept), or a scene TOML "
                                 "with a [sweep] table")
    _preset_args(p, many=True)
    p.add_argument("--zip", action="store_true", help="pair the options' i-th values instead of every combination")
    p.add_argument("--devices", type=int, default=None,
                   help="split the cases over N CPU devices (jax.sharding; default 1: one vmapped batch)")
    p.add_argument("--processes", type=int, default=1, metavar="K",
                   help="run the sweep as K processes (jax.distributed; e.g. one per node), each its own share "
                        "of the cases; process 0 writes the summary once all are done")
    p.add_argument("--process-id", dest="process_id", type=int, default=0, metavar="I",
                   help="this process's index, 0 .. K-1")
    p.add_argument("--coordinator", metavar="HOST:PORT", help="where process 0 listens (with --processes)")
    p.add_argument("-o", "--output", required=True, help="output folder: <case>.h5, summary.csv/.md, figures")
    p.add_argument("--resume", action="store_true", help="continue a stopped sweep from its checkpoint")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier sweep in the folder")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar or notes")
    p.set_defaults(fn=cmd_sweep)
    p = sub.add_parser("calibrate", help="fit contact parameters to a target wall-pressure curve by gradients")
    p.add_argument("config", help="TOML file with a [calibrate] table (see README, Calibration)")
    p.add_argument("-o", "--output", required=True, help="output folder: result.json, calibration.png")
    p.add_argument("--steps", type=int, help="optimiser iterations (overrides the file)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(fn=cmd_calibrate)
    p = sub.add_parser("air", help="air–particle flow on a moving mesh (thesis ch. V) from an air scene")
    p.add_argument("scene", help="air scene TOML, or a bundled one: air-silo, air-quick")
    p.add_argument("-o", "--output", required=True, help="results file (.h5)")
    p.add_argument("--t-end", dest="t_end", type=float, help="end time, s (overrides the scene)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(fn=cmd_air)
    p = sub.add_parser("info", help="masses, collision time, damping and stable dt of a scene")
    p.add_argument("scene", help="scene TOML file or preset name")
    _preset_args(p)
    p.set_defaults(fn=cmd_info)
    p = sub.add_parser("plot", help="figures from results files (several silo runs: also compare_cd.png)")
    p.add_argument("results", nargs="+")
    p.add_argument("-o", "--output", default=None, help="folder for the PNGs (default: beside the file)")
    p.set_defaults(fn=cmd_plot)
    p = sub.add_parser("presets", help="list the ready-made thesis scenes and their options")
    p.set_defaults(fn=cmd_presets)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)  # for the command that continues this one
    import silojax
    from silojax.config.scenefile import SceneError
    from silojax.dem.stability import UnstableSetup
    from silojax.io import ResultsError

    # float64, synchronous CPU dispatch for the air model's host-callback solves, and XLA's
    # quicker-compiling classic CPU emitters (silojax.configure); the DEM's compiled chunks
    # run as fast either way.
    devices = getattr(args, "devices", None)
    if devices is not None and devices < 1:
        print(f"error: --devices {devices}: allowed integers >= 1", file=sys.stderr)
        return 2
    silojax.configure(cpu_devices=devices if devices and devices > 1 else None,
                      compile_cache=silojax.default_compile_cache())
    errors = (SceneError, UnstableSetup, ResultsError)
    if args.cmd == "sweep":
        from silojax.sweep import SweepError

        errors += (SweepError,)
    if args.cmd == "calibrate":
        from silojax.calibrate import CalibrationError

        errors += (CalibrationError,)
    try:
        return args.fn(args)
    except errors as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("\ninterrupted", file=sys.stderr)
        return 130
    except OSError as e:
        if e.filename is None:  # not a path the user gave: an unexpected failure, below
            return _unexpected(e)
        print(f"error: '{e.filename}': {e.strerror or e}", file=sys.stderr)  # too long, no permission, disk full
        return 2
    except Exception as e:
        return _unexpected(e)


def _resume_command(args: argparse.Namespace) -> str:
    """The command line that continues an interrupted one: its own arguments (a preset's
    options included), with ``--resume`` and without ``--overwrite``."""
    import shlex

    words = [w for w in args.argv if w != "--overwrite"]
    return "silojax " + shlex.join(words + ([] if "--resume" in words else ["--resume"]))


def _unexpected(e: Exception) -> int:
    """Exit 1 with one line and no traceback for a user; SILOJAX_DEBUG=1 re-raises ``e``."""
    import os

    if os.environ.get("SILOJAX_DEBUG"):
        raise e
    print(f"error: {type(e).__name__}: {e}\n(an unexpected failure: SILOJAX_DEBUG=1 shows where; "
          "please report it)", file=sys.stderr)
    return 1


if __name__ == "__main__":
    sys.exit(main())
