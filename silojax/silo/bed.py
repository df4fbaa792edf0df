"""The initial bed of a discharge (thesis §4.3.2: "an assembly of 7,500 particles rests on the
base of the silo"): made by raining the discs into the closed silo and letting them settle,
coloured in horizontal bands, and cached so every discharge of that silo starts from it.

Making it:

1. ``lattice_in_silo``: the discs start at rest on a triangular lattice filling the silo
   from the gate up (pitch 1.03 × the largest diameter, no disc closer than its radius to a
   wall), the sizes in random order. Above the walls' top the lattice goes on; those discs
   fall in. This is a *rain fill*: all discs fall at once, a few centimetres to tens of
   centimetres, instead of entering through the inlet at Q ml/s, which costs two hours
   here for 7,500 discs (experiments/README.md) and would be needed again for every α and D.
2. ``settle``: the gate closed, the bed is run until its rms speed is below ``v_settle``.
3. ``colour_bands``: ``State.particles.layer`` = alternating 0/1 (grey/green) in horizontal bands of
   ``band`` metres measured up from the outlet, at t = 0 of the discharge.

The cache is one HDF5 file per bed holding the whole settled state (tangential springs
and neighbour table included, so the discharge continues it exactly) and, for reading
without silojax, its particles under ``bed/``. Its name carries a hash of everything
that shapes the bed; a bed made with other numbers is never reused.
"""
from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Callable
from pathlib import Path

import jax.numpy as jnp
import numpy as np
from numpy.typing import ArrayLike

from silojax import io
from silojax.core.geometry import wall_distance
from silojax.silo import geometry as silo

LATTICE_GAP = 1.03  # lattice pitch / largest diameter
V_SETTLE = 5e-3  # m/s, rms speed of a settled bed


def lattice_in_silo(radius: ArrayLike, width: float, height: float, angle: float, outlet: float, wall_a: ArrayLike,
                    wall_b: ArrayLike, top: float | None = None) -> np.ndarray:
    """Centres [n, 2] for discs of radii ``radius`` (in slot order) on a triangular lattice
    inside the silo, lowest rows first; raises ValueError when they do not fit below ``top``
    (default 1.5 × height)."""
    R = np.asarray(radius, float)
    n = len(R)
    rmax = float(R.max())
    pitch = 2 * rmax * LATTICE_GAP
    dy = pitch * math.sqrt(3) / 2
    top = 1.5 * height if top is None else top
    ys = np.arange(rmax * LATTICE_GAP, top, dy)
    pts = []
    for k, y in enumerate(ys):
        xs = np.arange(rmax * LATTICE_GAP + (pitch / 2 if k % 2 else 0.0), width - rmax, pitch)
        pts.append(np.stack([xs, np.full_like(xs, y)], 1))
    p = np.concatenate(pts)
    ok = p[:, 1] > silo.hopper_floor(p[:, 0], width, angle, outlet)
    ok &= np.all(wall_distance(p, wall_a, wall_b) > rmax * LATTICE_GAP, 1)
    ok &= (p[:, 0] > rmax) & (p[:, 0] < width - rmax)
    p = p[ok]
    if len(p) < n:
        raise ValueError(f"n = {n} discs do not fit on the starting lattice of the silo below y = {top:.3g} m "
                         f"(room for {len(p)}); fewer discs, a wider or taller silo")
    order = np.lexsort((p[:, 0], p[:, 1]))
    return p[order[:n]]


def colour_bands(position: ArrayLike, active: ArrayLike, band: float = silo.BAND) -> np.ndarray:
    """Alternating colours 0/1 in horizontal bands of ``band`` m from y = 0 (thesis: grey, green)."""
    y = np.asarray(position)[:, 1]
    return np.where(np.asarray(active), np.floor(y / band).astype(np.int32) % 2, 0).astype(np.int32)


def key(config: dict) -> str:
    return hashlib.sha256(json.dumps(config, sort_keys=True).encode()).hexdigest()[:12]


def rms_speed(st: object) -> float:
    act = np.asarray(st.particles.active)
    v = np.asarray(st.velocity)[act]
    return float(np.sqrt(np.mean(np.sum(v**2, 1)))) if len(v) else 0.0


def settle(scene: object, params: object, state: object, *, t_max: float, v_settle: float = V_SETTLE, t_min: float = 0.2,
           progress: bool = True, log: Callable[[str], object] | None = print, chunk_steps: int = 2000,
           sample_every: float | None = None) -> tuple[object, dict]:
    """Run the closed silo until the rms speed is below ``v_settle`` (after ``t_min``) or
    ``t_max``; returns (state, report). With the discharge's ``sample_every`` and
    ``chunk_steps`` the settling reuses the discharge's compiled chunk."""
    from silojax.dem import runner

    def settled(st: object) -> str | None:
        if float(st.time) < t_min:
            return None
        v = rms_speed(st)
        return f"bed settled (rms speed {v:.3g} m/s < {v_settle:g} m/s)" if v < v_settle else None

    res = runner.run(scene, params, state, t_max, sample_every=sample_every or scene.dt * chunk_steps,
                     progress=progress, keep_samples=False, chunk_steps=chunk_steps, until=settled, log=log)
    rep = {"t_settle": float(res.state.time), "rms_speed": rms_speed(res.state),
           "settled": res.stopped is not None, "wall_time_s": res.wall_time, "steps": res.steps}
    if not rep["settled"] and log:
        log(f"warning: the bed is still moving after {t_max:g} s (rms speed {rep['rms_speed']:.3g} m/s)")
    return res.state, rep


def save(path: str | Path, scene: object, st: object, meta: dict) -> Path:
    """The settled state (all of it) and its particles, in one HDF5 file, atomically."""
    from silojax.dem import checkpoints

    path = Path(path)
    leaves = checkpoints.state_leaves(st)
    full = dict(checkpoints.checkpoint_meta(scene, st, 0), bed=meta)
    act = np.asarray(st.particles.active)
    extra = {"bed/position": np.asarray(st.position), "bed/radius": np.asarray(st.particles.radius),
             "bed/species": np.asarray(st.particles.species), "bed/layer": np.asarray(st.particles.layer), "bed/active": act}
    io.save_state_h5(path, leaves, full, extra)
    return path


def load(path: str | Path, template: object) -> tuple[object, dict]:
    """(state, meta) of a bed saved by ``save``; ``template`` gives the state's structure."""
    from silojax.dem import checkpoints

    return checkpoints.load_checkpoint(path, template)


def restart(st: object) -> object:
    """The settled state as the start of a discharge: clock and checks at zero (the wall
    sensors keep the settled bed's last interval: the pressure at t = 0)."""
    z = jnp.zeros_like(st.time)
    return st.replace(time=z, step=jnp.zeros_like(st.step),
                      checks=st.checks.replace(max_overlap_seen=z, cg_residual=z,
                                               fail_code=jnp.zeros_like(st.checks.fail_code)))
