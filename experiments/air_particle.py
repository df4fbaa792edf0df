"""Air–particle flow in the silo on a moving mesh (thesis chapter V, Figs 5.1–5.4).

    python experiments/air_particle.py --quick     # coarse mesh, 3 particles, 0.03 s (tests)
    python experiments/air_particle.py             # the thesis scene: ≈3,000 triangles, 0.6 s
    python experiments/air_particle.py --plot-only # redraw from the HDF5 already written

Runs ``silojax/scenes/air-silo.toml`` (``air-quick.toml`` with ``--quick``) through
``silojax.fluid.scene.run_scene`` and writes to ``results/air_particle/<quick|full>/``:

- ``air.h5``: snapshots (mesh, v, p, particles) at every save, the particles' trace, the log;
- ``fig5_1_mesh.png``: the mesh at t = 0 with a close-up of the particles;
- ``fig5_2_velocity.png``: air speed and direction at several instants;
- ``fig5_3_hopper_pressure.png``: air pressure along the hopper wall C → D;
- ``fig5_4_flow_path.png``: air pressure along the flow path (the axis, inlet to outlet);
- ``particles.png``: the particles' height and speed against time, against free fall;
- ``summary.json``: Reynolds numbers, mesh, remeshes, worst quality, ∫div v, run time, and
  (full run, or ``--grad``) the gradient check: jax.grad against central differences.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from silojax.fluid import scene as fscene

ROOT = Path(__file__).resolve().parents[1]


def before_exits(snaps):
    """The snapshots before the first particle left (a removal is an impulsive change of the
    domain, whose pressure pulse would swamp the curves; those instants are in the HDF5)."""
    return [s for s in snaps if len(s["X"]) == len(snaps[0]["X"])] or snaps[:1]


def pick(snaps, n):
    idx = np.unique(np.linspace(0, len(snaps) - 1, min(n, len(snaps))).round().astype(int))
    return [snaps[i] for i in idx]


def _circles(ax, X, r, **kw):
    import matplotlib.patches as mp
    for x in X:
        ax.add_patch(mp.Circle(x, r, **({"fc": "k", "ec": "none"} | kw)))


def plot_mesh(snaps, sc, out):
    import matplotlib.pyplot as plt
    s = snaps[0]
    nv = s["n_vertices"]
    x = s["nodes"][:nv]
    fig, axes = plt.subplots(1, 2, figsize=(9, 8), gridspec_kw={"width_ratios": [1, 1.3]})
    for ax in axes:
        ax.triplot(x[:, 0], x[:, 1], s["tri"][:, :3], lw=0.3, color="0.25")
        ax.set_aspect("equal")
    X = s["X"]
    r = sc["diameter"] / 2
    pad = 0.03
    axes[1].set_xlim(X[:, 0].min() - pad, X[:, 0].max() + pad)
    axes[1].set_ylim(X[:, 1].min() - pad, X[:, 1].max() + pad)
    _circles(axes[1], X, r, fc="tab:orange")
    axes[0].set_title(f"silo mesh: {len(s['tri'])} triangles, {nv} vertices\n({len(s['nodes'])} P2 velocity nodes)")
    axes[1].set_title(f"around the particles (d = {sc['diameter'] * 1e3:g} mm)")
    for ax in axes:
        ax.set_xlabel("x (m)")
    axes[0].set_ylabel("y (m)")
    fig.tight_layout()
    fig.savefig(out, dpi=130)
    plt.close(fig)


def plot_velocity(snaps, sc, out, n=6):
    import matplotlib.pyplot as plt
    import matplotlib.tri as mtri
    chosen = pick(snaps, n)
    # colour scale: the 99.5th percentile (a few nodes at the particles overshoot, see README)
    vmax = max(np.percentile(np.linalg.norm(s["v"], axis=1), 99.5) for s in chosen)
    fig, axes = plt.subplots(1, len(chosen), figsize=(2.3 * len(chosen) + 1, 6.4), sharey=True)
    axes = np.atleast_1d(axes)
    for ax, s in zip(axes, chosen):
        nv = s["n_vertices"]
        x = s["nodes"][:nv]
        speed = np.linalg.norm(s["v"][:nv], axis=1)
        tri = mtri.Triangulation(x[:, 0], x[:, 1], s["tri"][:, :3])
        im = ax.tripcolor(tri, speed, shading="gouraud", cmap="viridis", vmin=0, vmax=vmax)
        # arrows on a coarse grid
        gx, gy = np.meshgrid(np.linspace(0.02, sc["width"] - 0.02, 7), np.linspace(0.05, sc["height"] - 0.03, 20))
        interp = [mtri.LinearTriInterpolator(tri, s["v"][:nv, k]) for k in range(2)]
        u, w = (np.ma.filled(f(gx, gy), np.nan) for f in interp)
        ax.quiver(gx, gy, u, w, color="w", scale=vmax * 12, width=0.006)
        _circles(ax, s["X"], sc["diameter"] / 2 * 2.5, fc="tab:red")
        ax.set_aspect("equal")
        ax.set_title(f"t = {s['t']:.2f} s", fontsize=9)
        ax.set_xticks([0, sc["width"]])
    axes[0].set_ylabel("y (m)")
    fig.colorbar(im, ax=list(axes), shrink=0.7, label="air speed |v| (m/s)")
    fig.suptitle("Air velocity (particles drawn 2.5× enlarged, red)", fontsize=10)
    fig.savefig(out, dpi=130)
    plt.close(fig)


def plot_hopper(snaps, out, n=6):
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6.5, 4))
    cmap = plt.get_cmap("viridis")
    chosen = pick(before_exits(snaps), n)
    for i, s in enumerate(chosen):
        ax.plot(s["hopper_s"], s["hopper_p"], color=cmap(i / max(len(chosen) - 1, 1)), label=f"t = {s['t']:.2f} s")
    ax.set_xlabel("normalised distance along the hopper wall C → D (left wall, outlet, right wall)")
    ax.set_ylabel("air pressure p (Pa, 0 = outlet's do-nothing level)")
    ax.axhline(0, color="0.7", lw=0.5)
    ax.legend(fontsize=8)
    ax.set_title("Air pressure along the hopper wall (cf. thesis Fig. 5.3)\nbefore the first particle leaves", fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=130)
    plt.close(fig)


def plot_flow_path(snaps, out, n=6):
    import matplotlib.pyplot as plt
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4))
    cmap = plt.get_cmap("viridis")
    chosen = pick(before_exits(snaps), n)
    for i, s in enumerate(chosen):
        c = cmap(i / max(len(chosen) - 1, 1))
        a1.plot(s["centreline_distance"], s["centreline_p"], color=c, label=f"t = {s['t']:.2f} s")
        a2.plot(s["centreline_distance"], -s["centreline_v"][:, 1], color=c)
    a1.set_xlabel("distance from the inlet along the axis (m)")
    a1.set_ylabel("air pressure p (Pa)")
    a1.set_title("Pressure along the flow path (cf. thesis Fig. 5.4)")
    a1.legend(fontsize=8)
    a2.set_xlabel("distance from the inlet along the axis (m)")
    a2.set_ylabel("downward air velocity (m/s)")
    a2.set_title("Air velocity along the flow path")
    fig.tight_layout()
    fig.savefig(out, dpi=130)
    plt.close(fig)


def plot_particles(trace, sc, out):
    import matplotlib.pyplot as plt
    t, X, V = trace["t"], trace["X"], trace["V"]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4))
    g = sc["params"]["gravity"]
    for q in range(X.shape[1]):
        a1.plot(t, X[:, q, 1], lw=1)
        a2.plot(t, np.linalg.norm(V[:, q], axis=1), lw=1)
    y0 = np.asarray(sc["centres"])[:, 1]
    for y in np.unique(y0):
        a1.plot(t, y - 0.5 * g * t**2, "k:", lw=0.8)
    a2.plot(t, g * t, "k:", lw=0.8, label="free fall")
    a1.set_xlabel("t (s)")
    a1.set_ylabel("particle height y (m)")
    a2.set_xlabel("t (s)")
    a2.set_ylabel("particle speed (m/s)")
    a2.legend()
    a1.set_title("Particles (dotted: free fall)")
    fig.tight_layout()
    fig.savefig(out, dpi=130)
    plt.close(fig)


def gradient_check(scene, n_steps=4, rel_step=1e-2):
    """jax.grad of (mean hopper-wall pressure over the window, fall time of particle 0 through
    a 10 µm drop) with respect to (inflow, viscosity, wall stiffness), through ``n_steps``
    ALE steps of this scene's mesh, against central differences; relative errors."""
    import jax
    import jax.numpy as jnp

    from silojax.fluid import coupled

    prob = scene.problem()
    prm0 = scene.params
    s0 = coupled.initial_state(prob, prm0)
    y_target = float(s0.X[0, 1]) - 1e-5

    def outputs(theta):
        prm = prm0.replace(inflow=theta[0], viscosity=theta[1], stiffness_pw=theta[2])
        s = s0.replace(v=s0.v * theta[0] / prm0.inflow)

        def body(s, _):
            s1, _, _ = coupled.step(prob, prm, s)
            return s1, (coupled.mean_wall_pressure(prob.domain, s1.nodes, s1.p), s1.X[0, 1], s1.t)

        _, (pm, y, t) = jax.lax.scan(body, s, None, length=n_steps)
        fall = coupled.crossing_time(jnp.concatenate([jnp.zeros(1), t]), jnp.concatenate([s0.X[0, 1:2], y]),
                                     y_target)
        return jnp.stack([jnp.mean(pm), fall])

    theta = jnp.array([float(prm0.inflow), float(prm0.viscosity), float(prm0.stiffness_pw)])
    f = jax.jit(outputs)
    f(theta)
    t0 = time.perf_counter()
    val = np.asarray(f(theta))
    t_fwd = time.perf_counter() - t0
    g = jax.jit(jax.jacrev(outputs))
    g(theta)
    t0 = time.perf_counter()
    J = np.asarray(g(theta))
    t_grad = time.perf_counter() - t0
    names_in = ["inflow", "viscosity", "stiffness_pw"]
    names_out = ["mean hopper pressure (Pa)", "fall time of particle 0 (s)"]
    rows = []
    for i, ni in enumerate(names_in):
        h = rel_step * float(theta[i])
        e = jnp.zeros(3).at[i].set(h)
        fd = (np.asarray(f(theta + e)) - np.asarray(f(theta - e))) / (2 * h)
        for o, no in enumerate(names_out):
            rows.append({"output": no, "wrt": ni, "grad": float(J[o, i]), "central difference": float(fd[o]),
                         "relative error": float(abs(J[o, i] - fd[o]) / max(abs(fd[o]), 1e-300))})
    return {"steps": n_steps, "relative step": rel_step, "values": val.tolist(), "rows": rows,
            "forward s": t_fwd, "jacobian (reverse, 2 outputs) s": t_grad}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--scene", help="an air scene TOML (default: the thesis's, or the quick one)")
    ap.add_argument("--out", help="results folder")
    ap.add_argument("--plot-only", action="store_true")
    ap.add_argument("--grad", dest="grad", action="store_true", default=None, help="run the gradient check")
    ap.add_argument("--no-grad", dest="grad", action="store_false")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    tag = "quick" if args.quick else "full"
    path = Path(args.scene) if args.scene else ROOT / "silojax" / "scenes" / ("air-quick.toml" if args.quick else "air-silo.toml")
    out = Path(args.out) if args.out else ROOT / "results" / "air_particle" / tag
    out.mkdir(parents=True, exist_ok=True)
    h5 = out / "air.h5"
    scene = fscene.load(path)
    if not args.plot_only:
        print(f"air–particle run: {path.name} → {h5}")
        for k, v in scene.reynolds().items():
            print(f"  {k}: {v:.4g}")
        try:
            summary, _ = fscene.run_scene(scene, h5, progress=not args.no_progress)
        except (RuntimeError, FloatingPointError) as e:  # figures from what was written
            print(f"run stopped: {e}")
            summary = fscene.read_run(h5)[2]
        if args.grad if args.grad is not None else not args.quick:
            print("gradient check …", flush=True)
            summary["gradient check"] = gradient_check(scene)
            for r in summary["gradient check"]["rows"]:
                print(f"  d[{r['output']}]/d[{r['wrt']}] = {r['grad']:.6g} (central difference "
                      f"{r['central difference']:.6g}, relative error {r['relative error']:.1e})")
        (out / "summary.json").write_text(json.dumps(summary, indent=1, default=float))
    snaps, trace, _, sc = fscene.read_run(h5)
    plot_mesh(snaps, sc, out / "fig5_1_mesh.png")
    plot_velocity(snaps, sc, out / "fig5_2_velocity.png")
    plot_hopper(snaps, out / "fig5_3_hopper_pressure.png")
    plot_flow_path(snaps, out / "fig5_4_flow_path.png")
    if trace is not None and len(trace["t"]):
        plot_particles(trace, sc, out / "particles.png")
    print(f"results in {out}")
    return out


if __name__ == "__main__":
    import silojax

    silojax.configure()
    main()
