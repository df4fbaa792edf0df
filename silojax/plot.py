"""Figures from a results file (matplotlib, Agg): snapshots, wall pressure, energies."""
from __future__ import annotations

from pathlib import Path

import numpy as np


def _mpl():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import PatchCollection
    from matplotlib.patches import Circle

    return plt, PatchCollection, Circle


def draw_particles(ax, pos, rad, active, colour, walls=None, cmap="tab10"):
    plt, PatchCollection, Circle = _mpl()
    sel = np.asarray(active, bool)
    pc = PatchCollection([Circle(p, r) for p, r in zip(pos[sel], rad[sel])], cmap=cmap, lw=0)
    pc.set_array(np.asarray(colour)[sel].astype(float))
    pc.set_clim(0, 9)
    ax.add_collection(pc)
    if walls is not None:
        for a, b in zip(*walls):
            ax.plot([a[0], b[0]], [a[1], b[1]], "k-", lw=1.5)
    ax.set_aspect("equal")
    ax.autoscale_view()
    return pc


def _save(fig, path: Path) -> Path:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_results(path, outdir=None) -> list[Path]:
    from .io import read_results

    plt, _, _ = _mpl()
    d = read_results(path)
    outdir = Path(outdir) if outdir else Path(path).parent
    outdir.mkdir(parents=True, exist_ok=True)
    stem = Path(path).stem
    t = d["time"]
    walls = (d["walls/a"], d["walls/b"]) if "walls/a" in d else None
    written = []
    if "particles/position" in d and len(t):
        idx = np.unique(np.linspace(0, len(t) - 1, 4).round().astype(int))
        fig, axs = plt.subplots(1, len(idx), figsize=(3 * len(idx), 5), squeeze=False)
        for ax, i in zip(axs[0], idx):
            draw_particles(ax, d["particles/position"][i], d["particles/radius"][i],
                           d["particles/active"][i], d["particles/species"][i], walls)
            ax.set_title(f"t = {t[i]:.3g} s")
            ax.set_xlabel("x (m)")
        axs[0, 0].set_ylabel("y (m)")
        fig.suptitle("particles coloured by species")
        written.append(_save(fig, outdir / f"{stem}_snapshots.png"))
    if "walls/pressure" in d and len(t):
        P = d["walls/pressure"]
        half = slice(len(t) // 2, None)
        bw, bins = d["walls/bin_wall"], d["walls/bins"]
        fig, axs = plt.subplots(1, 2, figsize=(11, 4))
        names = d["scene"].get("walls", [])
        for w in range(len(bins)):
            sel = bw == w
            s = (np.arange(bins[w]) + 0.5) / bins[w]
            label = names[w].get("name") if w < len(names) and names[w].get("name") else f"wall {w}"
            axs[0].plot(s, P[half][:, sel].mean(0), "o-", label=label)
        axs[0].set_xlabel("normalised distance along the wall (start → end)")
        axs[0].set_ylabel("mean normal pressure, second half of run (Pa)")
        axs[0].legend()
        for b in range(P.shape[1]):
            axs[1].plot(t, P[:, b], lw=0.7)
        axs[1].set_xlabel("t (s)")
        axs[1].set_ylabel("pressure on each bin (Pa)")
        written.append(_save(fig, outdir / f"{stem}_wall_pressure.png"))
    if "energy/kinetic_translational" in d and len(t):
        fig, ax = plt.subplots(figsize=(6, 4))
        for k in ("kinetic_translational", "kinetic_rotational", "elastic"):
            ax.semilogy(t, np.maximum(d[f"energy/{k}"], 1e-16), label=k.replace("_", " "))
        ax.set_xlabel("t (s)")
        ax.set_ylabel("energy (J)")
        ax.legend()
        written.append(_save(fig, outdir / f"{stem}_energy.png"))
    return written
