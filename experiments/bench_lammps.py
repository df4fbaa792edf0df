"""Speed side by side with LAMMPS, in one run: the same frictional bed in both codes.

silojax builds the benchmark's bin (bench_step.py: Table 4.1 mix, k_n, k_t, μ of Table 4.1,
restitution e = 0.5, Cundall–Strack friction with history, float64), runs it from its
lattice for 50,000 steps (0.2 s; ``--quick``: 4,000) and times chunks from there. At 0.2 s the
lattice has given way and the bed is collapsing into a packing (its centre of mass sinks
about 0.5 m/s), so it is a dense bed in full contact that still moves. That bed (positions,
velocities, radii, masses), its walls, Δt and skin then go to LAMMPS, which runs as many
steps right after, on the same machine state:

- ``pair granular`` with ``hooke k_n e tangential linear_history k_t 0 μ damping tsuji``:
  the same physics. Tsuji's damping is η_n = α √(m_eff k_n) with α(e) a polynomial fit; the
  e given to LAMMPS is the root of α(e) = 2 ζ, ζ = silojax's damping ratio, so both codes
  damp each pair alike (for e = 0.5: 0.41140). Walls are ``fix wall/gran`` planes with the
  wall law.
- ``gran/hooke/history``: LAMMPS's fastest granular path. It takes one γ_n for all pairs
  (η_n = γ_n m_eff), set here from the mean disc's m_eff, so its damping is close, not equal.

Masses are equal: LAMMPS makes a particle's mass from a sphere's volume, so each disc's
density is given as m / (4/3 π r³), m = silojax's disc mass (ρ π r² × thickness); the moment
of inertia is a disc's, ½ m r², in both (``fix nve/sphere disc``). Both codes start from the
same bed; LAMMPS's contact springs start at zero. That
both run the same bed is checked: the total mass LAMMPS read, and how far the bed's centre
of mass sinks over the timed steps in each code (within 10 %).

Cores: silojax on one core (its process pinned to core 0) and on both (XLA's CPU threads);
LAMMPS on 1 and 2 MPI ranks (``mpirun --bind-to core``), its domain split across the bin's
width (``processors * 1 1``), where the bed is uniform. The table gives particle-steps/s
(N × steps / time, best of the rounds) and silojax/LAMMPS at equal cores. Rounds alternate
the codes, since this machine's speed drifts by up to 2× over minutes.

LAMMPS: Debian's package (``apt-get install -y lammps``, 29 Sep 2021, with GRANULAR, with
MPI, without OpenMP). Without ``lmp`` on the PATH the script says so and exits 0.

    python experiments/bench_lammps.py              # 7,500 discs, 2 rounds (about 8 minutes)
    python experiments/bench_lammps.py --quick      # 300 discs, 1 round (a smoke run)

Results: results/bench/bench_lammps.json and .md.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
OUT = HERE.parent / "results" / "bench"
INSTALL = "apt-get install -y lammps   (Debian's LAMMPS, with the GRANULAR package and MPI)"


def tsuji_alpha(e: float) -> float:
    """LAMMPS's tsuji damping factor α(e) (pair granular docs): η_n = α √(m_eff k_n) (N·s/m,
    m_eff in kg, k_n in N/m)."""
    c = (1.2728, -4.2783, 11.087, -22.348, 27.467, -18.022, 4.8218)
    return sum(ci * e**i for i, ci in enumerate(c))


def tsuji_restitution(zeta: float) -> float:
    """The e to give LAMMPS's tsuji damping so that η_n = 2 ζ √(m_eff k_n), silojax's."""
    from scipy.optimize import brentq

    lo, hi = tsuji_alpha(1.0) / 2.0, tsuji_alpha(1e-3) / 2.0  # α falls from e = 0.001 to e = 1
    if not lo < zeta < hi:
        raise ValueError(f"damping ratio ζ = {zeta:g}: LAMMPS's tsuji damping represents {lo:.3g} < ζ < {hi:.3g}")
    return brentq(lambda e: tsuji_alpha(e) - 2.0 * zeta, 1e-3, 1.0)


def lammps_files(bed: dict, folder: Path, style: str) -> Path:
    """Write the bed as a LAMMPS data file and the input script for ``style`` (``granular``
    or ``gran/hooke/history``); returns the input script's path. Steps: ``-var steps S``."""
    x, v, w, r, m = (bed[k] for k in ("position", "velocity", "omega", "radius", "mass"))
    wa, wb = bed["wall_a"], bed["wall_b"]
    pts = np.concatenate([wa, wb])
    xlo, xhi = float(pts[:, 0].min()), float(pts[:, 0].max())
    ylo, yhi = float(pts[:, 1].min()), float(pts[:, 1].max())
    vertical, flat = np.isclose(wa[:, 0], wb[:, 0]), np.isclose(wa[:, 1], wb[:, 1])
    at = lambda c, v: np.isclose(c, v, rtol=0, atol=1e-12)  # noqa: E731
    if not (len(wa) == 3 and vertical.sum() == 2 and flat.sum() == 1 and at(wa[vertical, 0], xlo).sum() == 1
            and at(wa[vertical, 0], xhi).sum() == 1 and at(wa[flat, 1], ylo).all()):
        raise ValueError("bench_lammps: the walls must be the benchmark bin's: a left wall at the lowest x, a right "
                         "wall at the highest x and a floor at the lowest y (LAMMPS gets them as planes)")
    for name, c in (("pp", json.loads(str(bed["pp"]))), ("pw", json.loads(str(bed["pw"])))):
        if not c["damping_is_ratio"] or c["damping_t"] != 0 or c["model"] != "cundall-strack":
            raise ValueError(f"bench_lammps: the {name} law must be Cundall–Strack with its damping as a ratio and "
                             f"no tangential dashpot, as LAMMPS's tsuji/linear_history runs it; got {c}")
    rho = m / (4.0 / 3.0 * np.pi * r**3)  # LAMMPS: mass = density × sphere volume
    n = len(r)
    with open(folder / "bed.data", "w") as f:
        f.write(f"silojax benchmark bed\n\n{n} atoms\n1 atom types\n{xlo} {xhi} xlo xhi\n"
                f"{ylo} {yhi + 0.5 * (yhi - ylo)} ylo yhi\n-0.5 0.5 zlo zhi\n\nAtoms # sphere\n\n")
        for i in range(n):
            f.write(f"{i + 1} 1 {2 * r[i]:.17g} {rho[i]:.17g} {x[i, 0]:.17g} {x[i, 1]:.17g} 0\n")
        f.write("\nVelocities\n\n")
        for i in range(n):
            f.write(f"{i + 1} {v[i, 0]:.17g} {v[i, 1]:.17g} 0 0 0 {w[i]:.17g}\n")
    pp, pw = json.loads(str(bed["pp"])), json.loads(str(bed["pw"]))
    if style == "granular":
        law = lambda c: (f"hooke {c['kn']:.17g} {tsuji_restitution(c['damping']):.10g} "  # noqa: E731
                         f"tangential linear_history {c['kt']:.17g} 0.0 {c['mu']:.17g} damping tsuji")
        pair = f"pair_style granular\npair_coeff * * {law(pp)}"
        wall = f"granular {law(pw)}"
    elif style == "gran/hooke/history":
        m_pair = float(np.mean(m)) / 2.0  # m_eff of two mean discs; a wall's m_eff is m
        # γ_n = 2 ζ √(k_n / m_eff) (1/s), so that η_n = γ_n m_eff (N·s/m)
        gn = lambda c, me: 2.0 * c["damping"] * np.sqrt(c["kn"] / me)  # noqa: E731
        pair = (f"pair_style gran/hooke/history {pp['kn']:.17g} {pp['kt']:.17g} {gn(pp, m_pair):.17g} 0.0 "
                f"{pp['mu']:.17g} 0\npair_coeff * *")
        wall = f"hooke/history {pw['kn']:.17g} {pw['kt']:.17g} {gn(pw, 2 * m_pair):.17g} 0.0 {pw['mu']:.17g} 0"
    else:
        raise ValueError(f"style = {style!r}: allowed granular, gran/hooke/history")
    g = np.asarray(bed["gravity"], float)
    script = f"""# silojax's benchmark bed in LAMMPS ({style}); made by experiments/bench_lammps.py
units si
dimension 2
atom_style sphere
atom_modify map array
boundary f f p
processors * 1 1
comm_modify vel yes
newton off
read_data bed.data
{pair}
fix wx all wall/gran {wall} xplane {xlo:.17g} {xhi:.17g}
fix wy all wall/gran {wall} yplane {ylo:.17g} NULL
fix g all gravity {np.hypot(*g):.17g} vector {g[0] / np.hypot(*g):.17g} {g[1] / np.hypot(*g):.17g} 0
fix i all nve/sphere disc
fix e all enforce2d
neighbor {float(bed['skin']):.17g} bin
neigh_modify delay 0 every 1 check yes
timestep {float(bed['dt']):.17g}
variable m equal mass(all)
variable yc equal xcm(all,y)
print "MASS ${{m}}"
thermo_style custom step ke v_yc
thermo ${{steps}}
run ${{steps}}
print "YCM ${{yc}}"
"""
    path = folder / ("in." + style.replace("/", "_"))
    path.write_text(script)
    return path


def lammps_rate(script: Path, ranks: int, steps: int, cores: set | None = None) -> dict:
    """Run ``script`` on ``ranks`` MPI ranks: particle-steps/s from LAMMPS's Loop time, the
    total mass it read (kg) and the bed's centre of mass height at the end (m)."""
    cmd = ["lmp", "-in", script.name, "-var", "steps", str(steps), "-log", "none", "-nocite"]
    if ranks > 1:
        cmd = ["mpirun", "--allow-run-as-root", "--bind-to", "core", "-np", str(ranks)] + cmd
    pin = (lambda: os.sched_setaffinity(0, cores)) if cores else None  # as silojax's process is
    p = subprocess.run(cmd, cwd=script.parent, capture_output=True, text=True, preexec_fn=pin)
    loop = re.search(r"Loop time of ([0-9.eE+-]+) on (\d+) procs for (\d+) steps with (\d+) atoms", p.stdout)
    if p.returncode or not loop:
        raise RuntimeError(f"LAMMPS failed ({' '.join(cmd)}):\n{(p.stdout + p.stderr)[-2000:]}")
    t, _, s, n = float(loop[1]), int(loop[2]), int(loop[3]), int(loop[4])
    return {"version": re.search(r"LAMMPS \((.*?)\)", p.stdout)[1], "ranks": ranks, "loop_s": t, "steps": s,
            "atoms": n, "particle_steps_per_s": n * s / t,
            "mass": float(re.search(r"MASS (\S+)", p.stdout)[1]),
            "y_centre_of_mass": float(re.search(r"YCM (\S+)", p.stdout)[1])}


def silojax_rate(n: int, cores: set, steps: int, repeats: int, settle: int, state: Path, dump: Path | None) -> dict:
    """bench_step.py --one in a process pinned to ``cores`` (XLA sizes its thread pool from
    the cores it sees at start-up), timing the bed saved in ``state`` (settled there by the
    first call, which also writes ``dump`` for LAMMPS)."""
    cmd = [sys.executable, str(HERE / "bench_step.py"), "--one", str(n), "float64", "1", "--steps", str(steps),
           "--repeats", str(repeats), "--settle", str(settle), "--state", str(state)] + (["--dump", str(dump)] if dump else [])
    p = subprocess.run(cmd, capture_output=True, text=True, preexec_fn=lambda: os.sched_setaffinity(0, cores))
    line = [ln for ln in p.stdout.splitlines() if ln.startswith("RESULT ")]
    if not line:
        raise RuntimeError(f"silojax benchmark failed:\n{p.stderr[-3000:]}")
    return json.loads(line[0][7:])


def table(rows: list) -> str:
    lines = ["| cores | silojax (particle-steps/s) | LAMMPS granular | ratio | LAMMPS gran/hooke/history | ratio |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['cores']} | {r['silojax']:.3g} | {r['granular']:.3g} | {r['silojax'] / r['granular']:.2f}× | "
                     f"{r['gran/hooke/history']:.3g} | {r['silojax'] / r['gran/hooke/history']:.2f}× |")
    return "\n".join(lines) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="300 discs, one round")
    ap.add_argument("--n", type=int, default=None, help="discs (default 7,500; 300 with --quick)")
    ap.add_argument("--steps", type=int, default=500, help="steps per timed silojax chunk")
    ap.add_argument("--repeats", type=int, default=4, help="timed silojax chunks (LAMMPS runs steps × repeats)")
    ap.add_argument("--rounds", type=int, default=None, help="alternations of the codes (default 2; 1 with --quick)")
    ap.add_argument("--settle", type=int, default=None, help="steps from the lattice before timing (default 50,000; "
                    "4,000 with --quick)")
    ap.add_argument("--out", default=str(OUT))
    a = ap.parse_args(argv)
    if shutil.which("lmp") is None:
        print(f"bench_lammps: no `lmp` on the PATH, nothing compared. Install LAMMPS with\n    {INSTALL}")
        return None
    n = a.n if a.n is not None else (300 if a.quick else 7500)
    rounds = a.rounds if a.rounds is not None else (1 if a.quick else 2)
    settle = a.settle if a.settle is not None else (4000 if a.quick else 50000)
    cores = sorted(os.sched_getaffinity(0))
    counts = [1, 2] if len(cores) >= 2 else [1]
    best: dict = {}
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        print(f"silojax: {n} discs, {settle} steps from the lattice (once, all cores)", flush=True)
        silojax_rate(n, set(cores), 1, 1, settle, folder / "state.npz", folder / "bed.npz")
        bed = dict(np.load(folder / "bed.npz"))
        scripts = {st: lammps_files(bed, folder, st) for st in ("granular", "gran/hooke/history")}
        mass = float(bed["mass"].sum())
        y_cm = float((bed["mass"] * bed["position"][:, 1]).sum() / mass)
        r_min = float(bed["radius"].min())
        for k in range(rounds):
            for c in counts:
                print(f"round {k + 1}/{rounds}, {c} core(s): silojax", flush=True)
                s = silojax_rate(n, set(cores[:c]), a.steps, a.repeats, settle, folder / "state.npz", None)
                runs.append(dict(code="silojax", cores=c, **s))
                best[(c, "silojax")] = max(best.get((c, "silojax"), 0.0), s["particle_steps_per_s"])
                for st, script in scripts.items():
                    print(f"round {k + 1}/{rounds}, {c} rank(s): LAMMPS {st}", flush=True)
                    r = lammps_rate(script, c, s["steps_advanced"], set(cores[:c]))
                    runs.append(dict(code="lammps", style=st, cores=c, **r))
                    best[(c, st)] = max(best.get((c, st), 0.0), r["particle_steps_per_s"])
                    # the same bed: LAMMPS read every disc's mass, and its bed sinks as far as
                    # silojax's over the same steps (the bed is still compacting)
                    drop = (y_cm - s["y_centre_of_mass"], y_cm - r["y_centre_of_mass"])
                    print(f"  centre of mass sinks {drop[0]:.5g} m in silojax, {drop[1]:.5g} m in LAMMPS")
                    if not np.isclose(r["mass"], mass, rtol=1e-9) or abs(drop[1] - drop[0]) > 0.1 * abs(drop[0]) + 0.01 * r_min:
                        raise RuntimeError(f"LAMMPS does not run the same bed: mass {r['mass']:.6g} kg against {mass:.6g}, "
                                           f"centre of mass sinks {drop[1]:.4g} m against silojax's {drop[0]:.4g} m")
    rows = [{"cores": c, "silojax": best[(c, "silojax")], "granular": best[(c, "granular")],
             "gran/hooke/history": best[(c, "gran/hooke/history")]} for c in counts]
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    meta = {"machine": platform.platform(), "cpus": len(cores), "date": time.strftime("%Y-%m-%d %H:%M"), "n": n,
            "settle_steps": settle, "silojax_steps": f"{a.repeats} chunks of {a.steps}",
            "lammps_steps": "as many as silojax advanced", "rounds": rounds,
            "lammps": next(r["version"] for r in runs if r["code"] == "lammps"),
            "mass_convention": "equal masses (LAMMPS density = m / (4/3 π r³)); disc inertia in both",
            "note": "best of the rounds on a shared machine; the ratios are the result"}
    (out / "bench_lammps.json").write_text(json.dumps({"meta": meta, "best": rows, "runs": runs}, indent=1))
    md = (f"{n} discs, {settle} steps after release from the lattice, float64, friction with history; best of {rounds} round(s), "
          f"{meta['date']}, LAMMPS {meta['lammps']}\n\n" + table(rows))
    (out / "bench_lammps.md").write_text(md)
    print(md)
    print(f"wrote {out / 'bench_lammps.json'} and {out / 'bench_lammps.md'}")
    return rows


if __name__ == "__main__":
    try:
        main()
    except (RuntimeError, ValueError) as e:  # a sentence, not a traceback, as the other benchmarks do
        raise SystemExit(f"bench_lammps: {e}") from None
