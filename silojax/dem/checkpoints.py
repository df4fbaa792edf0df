"""Checkpoints and saved states: every leaf of a ``State`` keyed by its pytree path, with the
scene and the neighbour list's static sizes beside it (``io`` writes the file). A checkpoint
written before a leaf moved or was added still loads (``MOVED_LEAVES``, ``ADDED_LEAVES``,
``REMADE_LEAVES``).
"""
from __future__ import annotations

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np

from silojax import io
from silojax.dem.model import Scene, State


def state_leaves(st: State) -> dict:
    """Every leaf of ``st`` as a NumPy array, keyed by its pytree path (checkpoints, beds)."""
    flat, _ = jax.tree_util.tree_flatten_with_path(st)
    return {jax.tree_util.keystr(p): np.asarray(v) for p, v in flat}


def checkpoint_meta(scene: Scene, st: State, n_samples: int) -> dict:
    meta = {"scene": dataclasses.asdict(scene), "n_samples_written": n_samples, "time": float(st.time)}
    if st.contacts.nbrs is not None:
        meta["nbrs"] = {"max_occupancy": int(st.contacts.nbrs.max_occupancy),
                        "cell_list_capacity": int(st.contacts.nbrs.cell_list_capacity)
                        if st.contacts.nbrs.cell_list_capacity is not None else None}
    return meta


def save_checkpoint(path: str | os.PathLike, scene: Scene, st: State, n_samples: int = 0) -> None:
    io.save_checkpoint(path, state_leaves(st), checkpoint_meta(scene, st, n_samples))


def load_checkpoint(path: str | os.PathLike, template: State) -> tuple[State, dict]:
    """Restore a State saved by ``save_checkpoint``; ``template`` gives its structure."""
    leaves, meta = io.load_checkpoint(path)
    if template.contacts.nbrs is not None and "nbrs" in meta:
        nb = dataclasses.replace(template.contacts.nbrs, max_occupancy=meta["nbrs"]["max_occupancy"],
                                 cell_list_capacity=meta["nbrs"]["cell_list_capacity"])
        template = template.replace(contacts=template.contacts.replace(nbrs=nb))
    flat, treedef = jax.tree_util.tree_flatten_with_path(template)
    keys = [jax.tree_util.keystr(p) for p, _ in flat]
    leaves = {_moved(k): v for k, v in leaves.items()}
    missing = [k for k in keys if k not in leaves and k not in ADDED_LEAVES and k not in REMADE_LEAVES]
    if missing:
        raise io.ResultsError(f"checkpoint '{path}' is of another kind of state: it has no {', '.join(missing[:3])}"
                              f"{' ...' if len(missing) > 3 else ''} (written by a scene with another neighbour "
                              "strategy, walls or inlet?)")
    vals = [jnp.asarray(leaves[k]) if k in leaves else v for k, (_, v) in zip(keys, flat)]
    st = jax.tree_util.tree_unflatten(treedef, vals)
    if any(k in REMADE_LEAVES and k not in leaves for k in keys):
        # the template's walls' list is for its own positions: the first step rebuilds both lists
        st = st.replace(contacts=st.contacts.replace(ref_pos=jnp.full_like(st.contacts.ref_pos, jnp.inf)))
    return st, meta


# leaves a checkpoint written before them lacks; the template's value is what they held then
ADDED_LEAVES = {".inlet.end"}
# leaves a checkpoint written before them lacks, made anew at the first step's rebuild (the
# walls' list, since 2026-12-18)
REMADE_LEAVES = {".contacts.near", ".contacts.near_count"}
# leaves that moved, by their key in a checkpoint written before (the in-run checks' and the
# wall sensors' fields, once State's own, are State.checks and State.sensors since 2026-12-18;
# the neighbour table's and the springs' are State.contacts since 2026-12-18; the particles'
# own, the integrator's levels included, are State.particles since 2026-12-22)
MOVED_LEAVES = {**{f".{k}": f".checks.{k}" for k in
                   ("ke_limit", "max_overlap_seen", "cg_residual", "fail_code", "fail_step", "fail_particle")},
                ".sensor_acc": ".sensors.acc", ".sensor_steps": ".sensors.steps",
                **{f".{k}": f".contacts.{k}" for k in ("nbrs", "ref_pos", "hist_pp", "hist_pw", "n_rebuilds")},
                ".nbr_idx": ".contacts.idx",
                **{f".{k}": f".particles.{k}" for k in
                   ("integ", "radius", "mass", "inertia", "species", "layer", "active", "park")}}


def _moved(key: str) -> str:
    """A checkpoint's leaf key as it is now: a moved leaf, or a leaf under a moved sub-tree
    (``.nbrs.idx`` → ``.contacts.nbrs.idx``)."""
    head, dot, rest = key.partition(".")[2].partition(".")
    old = f".{head}"
    if key in MOVED_LEAVES:
        return MOVED_LEAVES[key]
    return MOVED_LEAVES[old] + dot + rest if dot and old in MOVED_LEAVES else key
