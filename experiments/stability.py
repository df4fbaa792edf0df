"""Stability map: stable, unstable or refused, over k_n × ζ × Δt for every integrator.

The test system is a small packed bed: 60 equal discs (quick: 18) (r = 3.75 mm, soybean density) in a
triangular lattice, touching, in a box (floor and two side walls), under gravity, with a
random velocity and spin kick of 0.5 g/ω₀ (ω₀ = √(k_n/m_eff)) so that every mode, normal,
tangential and rotational, is excited and contacts stay mostly closed. Laws: Cundall–Strack,
k_t = 2/7 k_n, μ = 0.3, walls twice as stiff (as Table 4.1), ζ the same on both. A run of
``--steps`` steps is *unstable* when an in-run check fires (NaN, overlap > r/2, leaving the
box) or its total energy (kinetic + elastic + gravity) ends more than 10 E_s above where it
started, E_s being the kick's kinetic energy plus the work gravity can do compressing the bed
(N m g δ_g, δ_g = m g/k_n): a stable run can only lose energy (dashpots, sliding) or, without
damping, hold it to the integrator's bounded error; an unstable one grows exponentially.

One compile per integrator: the time scaling identity. For t = s τ, the discrete map of
(k, η, g, v₀) at step Δt is exactly that of (k s², η s, g s², v₀ s) at step Δt/s (the
damping ratio ζ and friction μ are unchanged, positions are the same at every step, up to
rounding, which a stick/slip or contact decision can amplify as between any two runs). So
every (k_n, ζ, Δt) point runs at one static Δt_ref, with its own scaled numbers, in one
vmapped batch; ``tests/test_stability_map.py`` checks the identity against a run at the
real Δt.

The Δt ladder of each (integrator, k_n, ζ) is a list of multiples of the guard's own bound
(``stability.stability_report(...)["dt_stable"]``, the bed bound it enforces); the centred
scheme, whose bound is 0 (no stable Δt), takes velocity Verlet's bound as its unit. The guard
must never accept an unstable point, and the empirical limit should be within about 2× of
the bound.

Usage:  python experiments/stability.py [--quick] [--steps N] [--results DIR]
Writes  <results>/stability.json, stability_map.png, stability_ratio.png.
"""
from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from silojax.dem import engine, integrate, materials, rollouts, stability
from silojax.dem.model import Discs, Walls, disc_mass
from silojax.silo.scenes import SOYBEAN_DENSITY

R = 3.75e-3
THICK = 7.5e-3
MASS = disc_mass(SOYBEAN_DENSITY, R, THICK)
G = 9.81
KICK = 0.5          # velocity kick, in units of g/ω₀
GROWTH = 10.0       # energy growth (in E_s) that marks a run unstable
DT_REF = 1e-5       # the one static Δt every point runs at (time scaling)
KN_FULL = [1e3, 1e5, 1e7, 1e9]
ZETA_FULL = [0.0, 0.1, 0.3, 1.0, 3.0, 10.0, 40.0, 50.0]
F_FULL = [0.5, 0.8, 0.9, 0.95, 1.0, 1.05, 1.1, 1.2, 1.4, 1.7, 2.0, 2.5, 3.0, 4.0]
F_CENTRED = [0.01, 0.1, 0.5, 1.0]  # no stable Δt: a few points show it
KN_QUICK, ZETA_QUICK = [1e3, 1e9], [0.0, 1.0, 40.0]
F_QUICK = [0.5, 0.95, 1.05, 2.0, 4.0]


def lattice(cols=6, rows=3, r=R):
    """Touching triangular lattice on the floor; side walls touch the outermost discs."""
    pos = [(r + 2 * r * i + (j % 2) * r, r + j * math.sqrt(3) * r) for j in range(rows) for i in range(cols)]
    width = 2 * r * cols + r
    walls = [((0.0, 0.0), (width, 0.0)), ((width, 0.0), (width, 1.0)), ((0.0, 1.0), (0.0, 0.0))]
    return np.array(pos), walls


def laws(kn, zeta, mu=0.3):
    pp = materials.make_law(kn, 2.0 / 7.0 * kn, mu, damping_ratio=zeta)
    pw = materials.make_law(2 * kn, 2.0 / 7.0 * 2 * kn, mu, damping_ratio=zeta)
    return pp, pw


def guard_bound(integrator, kn, zeta):
    pp, pw = laws(kn, zeta)
    return stability.stability_report(integrator, 1e-9, pp, pw, [MASS])["dt_stable"]


def base_setup(integrator, dt=DT_REF, seed=0, cols=6, rows=3):
    """Scene, template params and the unit kick (velocities, spins) of the test bed."""
    pos, walls = lattice(cols, rows)
    n = len(pos)
    scene, params, st = engine.make_run(Discs(pos, R, SOYBEAN_DENSITY), laws(1e4, 0.1), dt,
                                        walls=Walls.from_segments(walls), gravity=(0.0, -G), ke_limit=np.inf,
                                        neighbor="all-pairs", integrator=integrator, thickness=THICK)
    rng = np.random.default_rng(seed)
    kick_v = rng.normal(0, 1, (n, 2))
    kick_w = rng.normal(0, 1, n) / R
    return scene, params, st, kick_v, kick_w


def kick_speed(kn, g=G):
    """The kick's velocity scale KICK · g/ω₀ (m/s), ω₀ = √(k_n/m_eff) of two discs."""
    return KICK * g / math.sqrt(kn / (MASS / 2))


def physical_state(scene, params, st, kick_v, kick_w, kn, zeta, dt, g=G, mu=0.3):
    """(params, state) that run (k_n, ζ, Δt, g) exactly at ``scene.dt`` (time scaling s = Δt/Δt_ref)."""
    s = dt / scene.dt
    pp, pw = laws(kn * s * s, zeta, mu)
    params = params.replace(pp=pp, pw=pw, gravity=jnp.asarray([0.0, -g * s * s]))
    v = kick_speed(kn, g) * s
    vel = jnp.asarray(kick_v) * v
    om = jnp.asarray(kick_w) * v
    u = st.particles.integ.u.at[:, 0:2].set(vel).at[:, 2].set(om)
    q = st.particles.integ.q
    f = jnp.zeros_like(q).at[:, 1].set(st.particles.mass * params.gravity[1])  # touching: gravity only
    minv = 1.0 / jnp.stack([st.particles.mass, st.particles.mass, st.particles.inertia], 1)
    if scene.integrator == "centred":
        integ = integrate.IntegratorState(q, u, f, q - scene.dt * u, u - scene.dt * f * minv)
    else:
        integ = integrate.IntegratorState(q, u, f, q, u)
    return params, st.replace(particles=st.particles.replace(integ=integ))


def energy_scale(st, kn, s, kick_v, kick_w, g=G):
    """E_s in the scaled units of a run with time scaling ``s`` (s² times the physical one)."""
    v = kick_speed(kn, g)
    m = np.asarray(st.particles.mass)
    inertia = np.asarray(st.particles.inertia)
    ke = 0.5 * np.sum(m * np.sum((kick_v * v) ** 2, 1) + inertia * (kick_w * v) ** 2)
    grav = len(m) * MASS * g * (MASS * g / kn)
    return (ke + grav) * s * s


def classify(scene, params_b, st0_b, end_b, escale):
    efn = jax.vmap(lambda p, s: sum(engine.energies(scene, p, s).values()))
    e0, e1 = np.asarray(efn(params_b, st0_b)), np.asarray(efn(params_b, end_b))
    fail = np.asarray(end_b.checks.fail_code)
    finite = np.isfinite(e1) & np.all(np.isfinite(np.asarray(end_b.position)), axis=(1, 2))
    growth = (e1 - e0) / escale
    unstable = (fail != 0) | ~finite | (growth > GROWTH)
    return unstable, np.where(finite, growth, np.inf), fail


def run_map(integrators, kns, zetas, fs, steps, cols=6, bed_rows=3, mu=0.3, log=print):
    rows = []
    for integ in integrators:
        t0 = time.perf_counter()
        scene, params, st, kv, kw = base_setup(integ, cols=cols, rows=bed_rows)
        ref_integ = "velocity-verlet" if integ == "centred" else integ
        pts, plist, slist, escales = [], [], [], []
        for kn in kns:
            for z in zetas:
                bound = guard_bound(integ, kn, z)
                unit = guard_bound(ref_integ, kn, z) if integ == "centred" else bound
                for f in (F_CENTRED if integ == "centred" and len(fs) > len(F_CENTRED) else fs):
                    dt = f * unit
                    p, s = physical_state(scene, params, st, kv, kw, kn, z, dt, mu=mu)
                    plist.append(p)
                    slist.append(s)
                    escales.append(energy_scale(st, kn, dt / scene.dt, kv, kw))
                    pts.append(dict(integrator=integ, kn=kn, zeta=z, f=f, dt=dt, dt_guard=bound,
                                    accepted=bool(dt <= bound)))
        pb, sb = rollouts.stack(plist), rollouts.stack(slist)
        # the map runs Δt on both sides of the bound (and each member stands for another Δt
        # at the compiled one): the guard would refuse it by design
        end = rollouts.batched_rollout(scene, pb, sb, steps, guard=False)
        unstable, growth, fail = classify(scene, pb, sb, end, np.array(escales))
        for p, u, g_, fc in zip(pts, unstable, growth, fail):
            p.update(unstable=bool(u), growth=float(g_), fail_code=int(fc))
        rows += pts
        bad = [p for p in pts if p["accepted"] and p["unstable"]]
        log(f"{integ:17s} {len(pts)} points in {time.perf_counter() - t0:.1f} s; "
            f"unstable {sum(p['unstable'] for p in pts)}, accepted-but-unstable {len(bad)}")
    return rows


def limits(rows):
    """Per (integrator, k_n, ζ): the guard's bound and the empirical limit (the largest Δt
    of the ladder below which every point ran stably), as a multiple of the bound."""
    out = []
    keys = sorted({(r["integrator"], r["kn"], r["zeta"]) for r in rows}, key=str)
    for key in keys:
        pts = sorted([r for r in rows if (r["integrator"], r["kn"], r["zeta"]) == key], key=lambda r: r["f"])
        f_lim = 0.0
        for r in pts:
            if r["unstable"]:
                break
            f_lim = r["f"]
        first_bad = next((r["f"] for r in pts if r["unstable"]), math.inf)
        out.append(dict(integrator=key[0], kn=key[1], zeta=key[2], dt_guard=pts[0]["dt_guard"],
                        f_stable=f_lim, f_first_unstable=first_bad,
                        violations=sum(r["accepted"] and r["unstable"] for r in pts)))
    return out


def plot(rows, lims, out, zetas_shown=(0.0, 1.0, 10.0, 40.0)):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    integs = list(dict.fromkeys(r["integrator"] for r in rows))
    zs = [z for z in zetas_shown if any(r["zeta"] == z for r in rows)] or sorted({r["zeta"] for r in rows})[:4]
    fig, axes = plt.subplots(len(integs), len(zs), figsize=(3.2 * len(zs), 2.6 * len(integs)),
                             sharex=True, squeeze=False)
    style = {("ok", False): ("o", "tab:green", "stable, accepted"),
             ("ok", True): ("^", "tab:orange", "stable, refused"),
             ("bad", True): ("x", "tab:red", "unstable, refused"),
             ("bad", False): ("X", "black", "UNSTABLE, ACCEPTED")}
    for i, integ in enumerate(integs):
        for j, z in enumerate(zs):
            ax = axes[i, j]
            sel = [r for r in rows if r["integrator"] == integ and r["zeta"] == z]
            for (st, refused), (mk, col, lab) in style.items():
                pts = [r for r in sel if ("bad" if r["unstable"] else "ok") == st and (not r["accepted"]) == refused]
                if pts:
                    ax.scatter([r["kn"] for r in pts], [r["dt"] for r in pts], marker=mk, c=col, s=16,
                               label=lab if (i, j) == (0, 0) or st == "bad" and not refused else None)
            kk = sorted({r["kn"] for r in sel})
            gb = [next(r["dt_guard"] for r in sel if r["kn"] == k) for k in kk]
            if any(b > 0 for b in gb):
                ax.plot(kk, gb, "k-", lw=1, label="guard bound" if (i, j) == (0, 0) else None)
                ax.plot(kk, [b * stability.AUTO_SAFETY for b in gb], "k:", lw=1,
                        label="dt = auto (at most)" if (i, j) == (0, 0) else None)
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_title(f"{integ}, ζ = {z:g}", fontsize=9)
            if j == 0:
                ax.set_ylabel("Δt (s)")
            if i == len(integs) - 1:
                ax.set_xlabel("k_n (N/m)")
    fig.legend(*axes[0, 0].get_legend_handles_labels(), loc="upper center", ncol=5, fontsize=8)
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    p1 = out / "stability_map.png"
    fig.savefig(p1, dpi=130)
    plt.close(fig)

    fig, axes = plt.subplots(1, len(integs), figsize=(3.4 * len(integs), 3.0), squeeze=False)
    for ax, integ in zip(axes[0], integs):
        for kn in sorted({r["kn"] for r in lims}):
            sel = sorted([r for r in lims if r["integrator"] == integ and r["kn"] == kn], key=lambda r: r["zeta"])
            zz = [max(r["zeta"], 0.03) for r in sel]
            if integ == "centred":
                ax.plot(zz, [r["f_first_unstable"] for r in sel], ".-", lw=0.8, label=f"k_n={kn:.0e}")
            else:
                ax.plot(zz, [r["f_stable"] for r in sel], ".-", lw=0.8, label=f"k_n={kn:.0e}")
        ax.axhspan(1.0, 2.0, color="tab:green", alpha=0.12)
        ax.axhline(1.0, color="k", lw=0.8)
        ax.set_xscale("log")
        ax.set_yscale("log")
        if integ != "centred":
            ax.set_ylim(0.7, 5.0)
        ax.set_xlabel("ζ (0 drawn at 0.03)")
        ax.set_title(integ if integ != "centred" else "centred: first unstable\n(unit: Verlet's bound)", fontsize=9)
    axes[0, 0].set_ylabel("empirical limit / guard bound\n(green: within 2×)")
    axes[0, -1].legend(fontsize=6)
    fig.tight_layout()
    p2 = out / "stability_ratio.png"
    fig.savefig(p2, dpi=130)
    plt.close(fig)
    return p1, p2


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="2 stiffnesses × 3 damping ratios, short runs")
    ap.add_argument("--steps", type=int, default=None, help="steps per run (default 2000; quick 1000)")
    ap.add_argument("--cols", type=int, default=None, help="discs per lattice row (default 10; quick 6)")
    ap.add_argument("--rows", type=int, default=None, help="lattice rows (default 6; quick 3)")
    ap.add_argument("--mu", type=float, default=0.3, help="friction coefficient (particles and walls)")
    ap.add_argument("--integrators", nargs="*", default=list(integrate.INTEGRATORS))
    ap.add_argument("--results", default="results/stability")
    ap.add_argument("--tag", default=None, help="results sub-folder (default: quick | full)")
    ap.add_argument("--plot-only", action="store_true", help="redraw the figures from stability.json")
    args = ap.parse_args(argv)
    out = Path(args.results) / (args.tag or ("quick" if args.quick else "full"))
    out.mkdir(parents=True, exist_ok=True)
    if args.plot_only:
        d = json.loads((out / "stability.json").read_text())
        print("figures:", *plot(d["points"], d["limits"], out))
        return d["summary"]
    kns, zetas, fs = (KN_QUICK, ZETA_QUICK, F_QUICK) if args.quick else (KN_FULL, ZETA_FULL, F_FULL)
    args.cols = args.cols or (6 if args.quick else 10)
    args.rows = args.rows or (3 if args.quick else 6)
    steps = args.steps or (1000 if args.quick else 2000)
    if args.quick and args.integrators == list(integrate.INTEGRATORS):
        # leapfrog's stability is Verlet's; the centred scheme's is tested in test_integrators
        args.integrators = ["velocity-verlet", "implicit-dashpot"]
    rows = run_map(args.integrators, kns, zetas, fs, steps, args.cols, args.rows, args.mu)
    lims = limits(rows)
    p1, p2 = plot(rows, lims, out)
    summary = {}
    for integ in args.integrators:
        sel = [r for r in lims if r["integrator"] == integ]
        fin = [r["f_stable"] for r in sel]
        summary[integ] = dict(violations=int(sum(r["violations"] for r in sel)),
                              f_stable_min=min(fin), f_stable_max=max(fin),
                              points=sum(r["integrator"] == integ for r in rows))
    meta = dict(steps=steps, cols=args.cols, rows=args.rows, mu=args.mu, dt_ref=DT_REF, kick=KICK, growth=GROWTH,
                mass=MASS, radius=R,
                bed_factor=[stability.BED_FACTOR_NORMAL, stability.BED_FACTOR_TANGENTIAL], ladder=fs)
    (out / "stability.json").write_text(json.dumps(dict(meta=meta, summary=summary, limits=lims,
                                                        points=rows), indent=1))
    for integ, s in summary.items():
        print(f"{integ:17s} violations {s['violations']}, empirical limit / bound in "
              f"[{s['f_stable_min']:.3g}, {s['f_stable_max']:.3g}] over {s['points']} runs")
    print(f"results: {out}/stability.json, {p1}, {p2}")
    return summary


if __name__ == "__main__":
    import silojax

    silojax.configure()
    main()
