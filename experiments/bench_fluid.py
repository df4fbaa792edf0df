"""Time per ALE air–particle step and per gradient, against mesh size.

    python experiments/bench_fluid.py            # four meshes of the silo, 9 particles
    python experiments/bench_fluid.py --quick    # two small meshes (seconds)

For each mesh (gmsh, the thesis's silo with nine particles; the far-field size h varies):
the compiled time of one ALE step (particles, mesh Laplace, Navier–Stokes solve, drag), of
a 4-step rollout, and of the reverse-mode gradient of a scalar of that rollout (the mean
hopper-wall pressure) with respect to (inflow, viscosity, wall stiffness), each the best of
``--repeat`` calls after a warm-up. The gradient/forward ratio is the figure to compare
across machines (this one is shared and noisy). Writes
``results/bench_fluid/bench_fluid.{json,md}`` and ``bench_fluid.png``.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from silojax.fluid import scene as fscene

ROOT = Path(__file__).resolve().parents[1]


def best(f, *a, repeat=3):
    """Best wall time of ``repeat`` calls after a warm-up; the LU cache is emptied before each
    call, so a repeated call refactorises as a new step would."""
    import jax

    from silojax.fluid import sparse
    jax.block_until_ready(f(*a))
    ts = []
    for _ in range(repeat):
        sparse.clear_cache()
        t0 = time.perf_counter()
        jax.block_until_ready(f(*a))
        ts.append(time.perf_counter() - t0)
    return min(ts)


def bench(h, repeat, n_steps=4):
    import jax
    import jax.numpy as jnp

    from silojax.fluid import coupled

    sc = fscene.AirScene(h=h, h_particle=min(0.002, h / 4))
    prob = sc.problem()
    prm0 = sc.params
    s0 = coupled.initial_state(prob, prm0)

    def roll(theta, n):
        prm = prm0.replace(inflow=theta[0], viscosity=theta[1], stiffness_pw=theta[2])

        def body(s, _):
            s1, _, _ = coupled.step(prob, prm, s)
            return s1, coupled.mean_wall_pressure(prob.domain, s1.nodes, s1.p)

        _, pm = jax.lax.scan(body, s0, None, length=n)
        return jnp.mean(pm)

    theta = jnp.array([float(prm0.inflow), float(prm0.viscosity), float(prm0.stiffness_pw)])
    one = jax.jit(lambda th: roll(th, 1))
    many = jax.jit(lambda th: roll(th, n_steps))
    grad = jax.jit(jax.grad(lambda th: roll(th, n_steps)))
    t1, tn, tg = best(one, theta, repeat=repeat), best(many, theta, repeat=repeat), best(grad, theta, repeat=repeat)
    m = prob.mesh
    return {"h": h, "triangles": prob.domain.n_triangles, "vertices": m.n_vertices, "P2 nodes": len(m.nodes),
            "unknowns": 2 * len(m.nodes) + m.n_vertices, "step s": t1, f"{n_steps}-step rollout s": tn,
            f"gradient of the {n_steps}-step rollout s": tg, "gradient / rollout": tg / tn}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--out", default=str(ROOT / "results" / "bench_fluid"))
    args = ap.parse_args(argv)
    hs = (0.08, 0.05) if args.quick else (0.06, 0.035, 0.025, 0.015)
    out = Path(args.out) / ("quick" if args.quick else "")
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for h in hs:
        r = bench(h, 1 if args.quick else args.repeat)
        rows.append(r)
        print(json.dumps(r, default=float), flush=True)
    (out / "bench_fluid.json").write_text(json.dumps(rows, indent=1))
    keys = list(rows[0])
    md = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    md += ["| " + " | ".join(f"{r[k]:.4g}" if isinstance(r[k], float) else str(r[k]) for k in keys) + " |" for r in rows]
    (out / "bench_fluid.md").write_text("\n".join(md) + "\n")
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(5.5, 4))
    n = [r["unknowns"] for r in rows]
    for k, mk in ((keys[5], "o-"), (keys[6], "s-"), (keys[7], "^-")):
        ax.loglog(n, [r[k] for r in rows], mk, label=k)
    ax.set_xlabel("unknowns (2 × P2 nodes + vertices)")
    ax.set_ylabel("wall time (s)")
    ax.set_title("ALE air–particle step: time against mesh size")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "bench_fluid.png", dpi=130)
    print(f"results in {out}")


if __name__ == "__main__":
    import silojax

    silojax.configure()
    main()
