"""Sensors beyond the wall bins (docs/model.md): bed height, particle counts, and the
average pressure along the path C→D of thesis Fig. 4.5.

In-run sensors (``bed_height``) are jnp functions of the state, recorded at every sample
by the runner. ``cd_profile`` and ``segment_series`` post-process a results file
(``silojax.io.read_results``), as the thesis's appendix MATLAB scripts do: the time average
of each segment's pressure, the left hopper wall, gate and right hopper wall laid end to end.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

V_REST = 0.1  # m/s: a disc slower than this counts as part of the bed


BED_RANK = 5  # the bed top is the 5th-highest resting disc: one at the apex of a bounce is not the bed


def bed_height(st, below=jnp.inf, v_rest: float = V_REST, rank: int = BED_RANK):
    """Top of the bed, m: the ``rank``-th highest y + r among active discs slower than
    ``v_rest`` and lower than ``below`` (the inlet band, where new discs start at rest);
    0 with fewer such discs."""
    y = st.position[:, 1]
    speed2 = jnp.sum(st.velocity**2, -1)
    sel = st.active & (speed2 < v_rest**2) & (y < below)
    top = jnp.where(sel, y + st.radius, 0.0)
    k = min(rank, top.shape[0])
    return jax.lax.top_k(top, k)[0][k - 1]


def cleared(st):
    """``st`` with its wall-bin accumulators at zero: the start of a sample interval."""
    return st.replace(sensor_acc=jnp.zeros_like(st.sensor_acc), sensor_steps=jnp.zeros_like(st.sensor_steps))


def wall_force(scene, st, wall: int):
    """Mean force on wall ``wall`` (an index into the scene's walls) over the steps in the
    state's accumulators since they were last cleared: (F_n, F_t along a→b, F_x, F_y), N.

    F = Σ_bins Σ_steps F_bin / steps, the sum over the wall's sensor bins (``State.sensor_acc``
    holds all walls' bins end to end). A batch of states ([B, ...]) gives [B, 4].
    """
    bins = scene.wall_bins
    if not 0 <= wall < len(bins):
        raise ValueError(f"wall = {wall}: allowed 0..{len(bins) - 1} (the scene has {len(bins)} walls)")
    start = sum(bins[:wall])
    acc = st.sensor_acc[..., start:start + bins[wall], :].sum(-2)
    steps = jnp.maximum(st.sensor_steps, 1).astype(acc.dtype)
    return acc / steps[..., None]


def inside_polygon(points, poly) -> np.ndarray:
    """Even–odd test of ``points`` [N, 2] against a closed polygon [M, 2] (NumPy)."""
    x, y = points[:, 0:1], points[:, 1:2]
    x0, y0 = poly[:, 0][None], poly[:, 1][None]
    x1, y1 = np.roll(poly[:, 0], -1)[None], np.roll(poly[:, 1], -1)[None]
    crosses = (y0 > y) != (y1 > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        xc = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
    return np.sum(crosses & (x < xc), axis=1) % 2 == 1


def silo_polygon(d: dict) -> np.ndarray:
    """The silo's outline from a results file's five walls (open at the top)."""
    a, b = d["walls/a"], d["walls/b"]
    return np.concatenate([a, b[-1:]], 0)


def _cd_walls(d: dict):
    names = [w.get("name", "") for w in d["scene"].get("walls", [])]
    want = ("left hopper", "gate", "right hopper")
    if all(w in names for w in want):
        return [names.index(w) for w in want]
    if len(d["walls/bins"]) == 5:  # silojax.silo order
        return [1, 2, 3]
    raise ValueError("results file has no silo hopper walls ('left hopper', 'gate', 'right hopper')")


def wall_names(d: dict) -> list[str]:
    """The names of a results file's walls ("" where unnamed; ``silojax.silo``'s names for a
    five-wall silo file without names)."""
    have = [w.get("name", "") for w in d["scene"].get("walls", [])]
    if not any(have) and len(d.get("walls/bins", ())) == 5:
        from .silo import WALL_NAMES

        have = list(WALL_NAMES)
    return have + [""] * (len(d.get("walls/bins", ())) - len(have))


def walls_named(d: dict, names) -> list[int]:
    """Indices of the walls called ``names`` in a results file (``silojax.silo`` order for a
    five-wall silo file without names); ValueError naming what is there otherwise."""
    have = wall_names(d)
    missing = [n for n in names if n not in have]
    if missing:
        raise ValueError(f"results file has no wall named {', '.join(map(repr, missing))}; its walls: {have}")
    return [have.index(n) for n in names]


def mean_pressure(d: dict, walls=("left hopper", "right hopper"), t0: float = 0.0, t1: float = np.inf) -> float:
    """Mean normal pressure (Pa) over the sensor bins of the named ``walls`` and the samples
    with t0 < t ≤ t1 of a results file (default: the two hopper walls)."""
    sel = (d["time"] > t0) & (d["time"] <= t1)
    if not sel.any():
        raise ValueError(f"no samples with {t0} < t <= {t1} s")
    bw = d["walls/bin_wall"]
    idx = np.concatenate([np.flatnonzero(bw == w) for w in walls_named(d, walls)])
    return float(d["walls/pressure"][sel][:, idx].mean())


def cd_bins(d: dict) -> np.ndarray:
    """Indices of the sensor bins along C→D, in path order."""
    bw = d["walls/bin_wall"]
    return np.concatenate([np.flatnonzero(bw == w) for w in _cd_walls(d)])


def cd_profile(d: dict, t0: float = 0.0, t1: float = np.inf):
    """Average normal pressure (Pa) along C→D over samples with t0 < t ≤ t1.

    Returns (s, p): s the normalised distance of each bin's centre along C→D (0 at C, 1 at
    D; the thesis's script plots bin ends), p the time-averaged pressure of each bin.
    """
    t = d["time"]
    sel = (t > t0) & (t <= t1)
    if not sel.any():
        raise ValueError(f"no samples with {t0} < t <= {t1} s (the file covers {t[0]:.4g}..{t[-1]:.4g} s)")
    idx = cd_bins(d)
    L = d["walls/bin_length"][idx]
    s = (np.cumsum(L) - 0.5 * L) / np.sum(L)
    return s, d["walls/pressure"][sel][:, idx].mean(0)


def segment_series(d: dict, segments) -> dict:
    """Pressure against time of C→D segments numbered 1.. along the path (the thesis's
    Fig. 4.10 numbers: 1–10 left hopper wall, 11–20 gate, 21–30 right hopper wall)."""
    idx = cd_bins(d)
    out = {}
    for k in segments:
        if not 1 <= k <= len(idx):
            raise ValueError(f"segment {k}: allowed 1..{len(idx)} along C→D")
        out[k] = d["walls/pressure"][:, idx[k - 1]]
    return out
