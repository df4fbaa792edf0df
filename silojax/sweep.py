"""Batched sweeps: many cases of one scene in one compiled, vmapped run (``silojax sweep``).

A sweep is a list of cases, each a set of values for the sweep's axes: preset options (the
bottom angle α, the inlet rate Q) or scene-file keys (``contact.kn``, ``silo.angle``). The
cases must build the same static ``Scene`` (particle count, walls and sensor bins,
integrator, Δt, cell-list box): then one compile serves every case, and what differs
(wall end points, contact laws, inlet rate) is a traced array with a leading case axis.

The run is ``runner.run``'s loop over a batch: chunks of ``lax.scan`` over samples of a
vmapped step, whose neighbour rebuild, insertion and removal are decided once for the whole
batch (``rollouts.batched_step``), so each case follows its own single run to round-off.
Between chunks, in Python:

- a case whose in-run check fails (NaN, overlap, energy blow-up, leaving the box) is held
  at its last good state, in the step itself, and takes no further part in the batch's
  decisions; so is a case that ``until`` stops (an emptied silo, an arch) or whose inlet
  blocked with ``inlet.blocked = "stop"``. The other cases go on. The reason goes into the
  summary and into the case's results file (``sweep_status``, ``sweep_reason`` attributes);
- a neighbour list that overflowed in any case is grown for all (they share one shape) and
  the chunk re-run from its start;
- every case appends its samples to ``DIR/<case>.h5`` (the layout of ``silojax run``), and
  the batch is checkpointed (``DIR/sweep.checkpoint.npz``), so ``resume`` continues a
  killed sweep with at most the chunk in flight lost.
"""
from __future__ import annotations

import dataclasses
import functools
import hashlib
import itertools
import json
import math
import re
import time as _time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from silojax import io
from silojax.dem import capacity, checkpoints, engine, fill_prefix, inlet, neighbors, rollouts, runner, sensors, stability
from silojax.dem.model import FAIL_CODES, Params, Scene, State
from silojax.silo import flow, pressure

CHECKPOINT = "sweep.checkpoint.npz"


class SweepError(ValueError):
    """A sweep that cannot be built as one batch (the message names the field and values)."""


# --------------------------------------------------------------------------- cases
def cases(axes: dict, zip_: bool = False) -> list[dict]:
    """The cases of a sweep: every combination of the axes' values (``zip_``: the i-th value
    of each axis together, for lists of one length). ``axes``: name -> non-empty list."""
    if not axes:
        raise SweepError("a sweep needs at least one axis with a list of values")
    for k, v in axes.items():
        if not isinstance(v, (list, tuple)) or not v:
            raise SweepError(f"sweep axis '{k}' = {v!r}: expected a non-empty list of values")
    names = list(axes)
    if zip_:
        lengths = {k: len(v) for k, v in axes.items()}
        if len(set(lengths.values())) != 1:
            raise SweepError(f"zip = true needs lists of one length; got {lengths}")
        combos = list(zip(*axes.values()))
    else:
        combos = list(itertools.product(*axes.values()))
    out = [dict(zip(names, c)) for c in combos]
    if len({case_name(c) for c in out}) != len(out):
        raise SweepError("the sweep repeats a case (the same values twice in one list)")
    return out


def case_name(values: dict) -> str:
    """A file-name-safe label: ``angle=45_rate=32``, ``contact.kn=20000``."""
    def fmt(v):
        return f"{v:g}" if isinstance(v, float) else str(v)

    name = "_".join(f"{k.split('.')[-1] if k.count('.') == 1 and k.startswith(('silo.', 'inlet.')) else k}={fmt(v)}"
                    for k, v in values.items())
    return re.sub(r"[^A-Za-z0-9._=+-]", "-", name)


# --------------------------------------------------------------------------- the batch
class Batch(NamedTuple):
    """The cases of a sweep as one batch: params and states stacked on a leading case axis."""

    scene: Scene
    params: Params
    state: State
    t_end: float
    sample_every: float
    names: tuple
    values: tuple  # the sweep's values of each case (dicts)
    configs: tuple  # each case's scene record (JSON-able), as ``silojax run`` writes it
    counts: tuple | None = None  # each case's own particle slots, where the batch pads them to scene.n


def member(tree: Any, i: int) -> Any:
    """Case ``i`` of a stacked pytree."""
    return jax.tree.map(lambda x: x[i], tree)


def _differs(a, b) -> list[str]:
    return [f.name for f in dataclasses.fields(a) if getattr(a, f.name) != getattr(b, f.name)]


def pad_particles(scene: Scene, params: Params, st: State, like: State) -> State:
    """``st``, a case with fewer particle slots, with slots up to ``scene.n``: parked,
    inactive discs, as in ``like`` (a state of ``scene``) but at rest on its parking spots,
    which touch nothing, are never inserted (``InletState.end`` stays the case's own count),
    and add only exact zeros to every sum. The neighbour list is made anew for ``scene``
    with every spring carried over."""
    n0, n = int(st.particles.radius.shape[0]), scene.n
    if n0 == n:
        return st
    k = n - n0
    cat = lambda a, b: jnp.concatenate([a, b.astype(a.dtype)])  # noqa: E731
    ps, lp = st.particles, like.particles
    park = lp.park[n0:]
    q = jnp.concatenate([park, jnp.zeros((k, 1), park.dtype)], 1)
    zero3 = jnp.zeros_like(q)
    integ = ps.integ.replace(q=cat(ps.integ.q, q), u=cat(ps.integ.u, zero3), f=cat(ps.integ.f, zero3),
                             q_prev=cat(ps.integ.q_prev, q), u_prev=cat(ps.integ.u_prev, zero3))
    c = st.contacts
    K = c.idx.shape[1]
    contacts = c.replace(idx=cat(jnp.where(c.idx >= n0, n, c.idx), jnp.full((k, K), n)), ref_pos=cat(c.ref_pos, park),
                         hist_pp=cat(c.hist_pp, jnp.zeros((k, K))),
                         hist_pw=cat(c.hist_pw, jnp.zeros((k,) + c.hist_pw.shape[1:])))
    particles = ps.replace(
        integ=integ, radius=cat(ps.radius, lp.radius[n0:]), mass=cat(ps.mass, lp.mass[n0:]),
        inertia=cat(ps.inertia, lp.inertia[n0:]), species=cat(ps.species, lp.species[n0:]),
        layer=cat(ps.layer, jnp.zeros(k, jnp.int32)), active=cat(ps.active, jnp.zeros(k, bool)),
        park=cat(ps.park, park))
    out = st.replace(
        particles=particles, contacts=contacts,
        outlet=None if st.outlet is None else st.outlet.replace(waiting=cat(st.outlet.waiting, jnp.zeros(k, bool))))
    cap = int(like.contacts.nbrs.cell_list_capacity or 0) if like.contacts.nbrs is not None else 0
    return capacity.remade_neighbor_list(scene, params, out, K, cap)


def _padded(setups: list) -> tuple[Scene, list, tuple | None]:
    """(the batch's scene, each case's state on it, each case's particle count or None):
    cases that differ only in their particle count (and so in the parking area's width) are
    padded to the largest (``pad_particles``)."""
    n = [s.scene.n for s in setups]
    if len(set(n)) == 1:
        return setups[0].scene, [s.state for s in setups], None
    big = setups[int(np.argmax(n))]
    for s in setups:
        diff = [f for f in _differs(big.scene, s.scene) if f not in ("n", "box")]
        ok = all(b >= a - 1e-12 for a, b in zip(s.scene.box, big.scene.box))
        if diff or not ok:
            return setups[0].scene, [s.state for s in setups], None  # batch() names what differs
    return big.scene, [pad_particles(big.scene, s.params, s.state, big.state) for s in setups], tuple(n)


def batch(setups: list, values: list[dict], *,
          until: Callable[[State], str | None] | Sequence[Callable[[State], str | None] | None] | None = None) -> Batch:
    """Stack the setups (``presets``/``scenefile`` results, one per case) into a Batch;
    SweepError when they do not share one static scene, end time or output interval.
    Cases that differ only in their particle count are padded to the largest
    (``pad_particles``; ``Batch.counts``): the padding costs its share of every step."""
    if len(setups) != len(values) or not setups:
        raise SweepError("one setup per case is needed")
    names = tuple(case_name(v) for v in values)
    scene, states, counts = _padded(setups)
    s0 = setups[0]
    for s, v in zip(setups[1:], values[1:]):
        diff = [] if counts else _differs(s0.scene, s.scene)
        if diff:
            hint = {"dt": "set the time step explicitly to one that is stable for every case: a scene file's "
                          "scene.dt (--set scene.dt=...); a preset's in Python, its dt keyword",
                    "box": "give the scene a fixed domain that holds every case",
                    "origin": "give the scene a fixed domain that holds every case",
                    "cutoff": "use one size mix in every case",
                    "n": "use one particle count in every case, or cases that differ in nothing else "
                         "(they are then padded to the largest)"}
            detail = "; ".join(f"{f}: {getattr(s0.scene, f)!r} vs {getattr(s.scene, f)!r}"
                               + (f" ({hint[f]})" if f in hint else "") for f in diff)
            raise SweepError(f"cases {names[0]} and {case_name(v)} build different static scenes, so they "
                             f"cannot share one compiled run: {detail}")
        for what in ("t_end", "sample_every"):
            if not math.isclose(getattr(s, what), getattr(s0, what), rel_tol=1e-12):
                raise SweepError(f"cases {names[0]} and {case_name(v)} differ in {what} "
                                 f"({getattr(s0, what)!r} vs {getattr(s, what)!r}): a sweep shares one")
    steps = {int(s.state.step) for s in setups}
    if len(steps) != 1:
        raise SweepError(f"the cases start at different steps {sorted(steps)}: a sweep starts them together")
    states = capacity.common_neighbor_lists(states, scene.n)
    return Batch(scene, rollouts.stack([s.params for s in setups]), rollouts.stack(states), float(s0.t_end),
                 float(s0.sample_every), names, tuple(values), tuple(s.record() for s in setups), counts)


def prepare(setups: list, values: list[dict], *, progress: bool = True,
            log: Callable[[str], object] | None = print) -> tuple[Batch, list | None]:
    """``batch`` for any setups, and the per-case stop rules: a discharge's settled beds
    are made (or loaded from their cache) one case at a time first (``Setup.make_bed``), and
    each case stops by its own rule (``Setup.until``: a discharge's empty silo or arch).
    Returns (batch, until), until None when no case has a rule."""
    for s, v in zip(setups, values):
        if s.bed_path is not None and log:
            log(f"case {case_name(v)}:")
        s.state = s.make_bed(progress=progress, log=log)
    until = [s.until() for s in setups]
    return batch(setups, values), (until if any(u is not None for u in until) else None)


def padding_waste(b: Batch) -> float:
    """The share of the batch's particle slots that are padding (0 when no case is padded)."""
    if not b.counts:
        return 0.0
    return 1.0 - sum(b.counts) / (b.scene.n * len(b.counts))


# --------------------------------------------------------------------------- compiled chunk
@functools.lru_cache(maxsize=16)
def chunk_function(scene: Scene, steps_per_sample: int, n_samples: int,
                   particles: bool = True) -> Callable[[Params, State, jax.Array], tuple[State, dict]]:
    """jit(params_batch, state_batch, hold [B] bool) -> (state_batch, samples [n_samples, B, ...])."""
    steps = rollouts.batched_steps(scene)  # forward only: a sweep is not differentiated
    record = jax.vmap(lambda p, s: runner.sample_record(scene, p, s, particles))
    clear = jax.vmap(sensors.cleared)

    def one_sample(pb, sb, hold):
        sb = clear(sb)
        sb = steps(pb, sb, steps_per_sample, hold)
        return sb, record(pb, sb)

    def chunk(pb, sb, hold):
        return jax.lax.scan(lambda s, _: one_sample(pb, s, hold), sb, None, length=n_samples)

    return jax.jit(chunk)


# --------------------------------------------------------------------------- run
@dataclass
class CaseResult:
    name: str
    values: dict
    path: str
    status: str = "running"  # done | failed | stopped
    reason: str = ""
    time: float = 0.0  # s, where the case's results end
    notes: list = field(default_factory=list)


@dataclass
class SweepResult:
    cases: list
    state: State  # the batch at the end (a held case: its last good state)
    wall_time: float = 0.0
    steps: int = 0
    particle_steps: float = 0.0
    reallocations: int = 0

    @property
    def particle_steps_per_second(self) -> float:
        return self.particle_steps / self.wall_time if self.wall_time > 0 else float("nan")


def _fail_reason(code: int, step: int, who: int, dt: float) -> str:
    return (f"{FAIL_CODES[code]} at t = {step * dt:.6g} s (step {step}), particle {who}; "
            f"held at its last good state (step {step - 1})")


def _overflowed(st: State) -> bool:
    """Whether the neighbour list or the walls' list of any case overflowed."""
    return (st.contacts.nbrs is not None and neighbors.overflowed(st.contacts.nbrs)) or engine.near_overflowed(st)


def _grow(scene: Scene, pb: Params, sb: State, overflowed: State, size: int) -> State:
    """``sb`` with every case's neighbour list grown in what overflowed in any case of
    ``overflowed`` (the chunk's end): more slots, or a larger cell capacity; the walls'
    lists with the rows the fullest case met."""
    over = np.asarray(overflowed.contacts.nbrs.did_buffer_overflow).reshape(size).astype(bool)
    codes = np.asarray(overflowed.contacts.nbrs.error.code).reshape(size)
    PEC = neighbors.jax_md_partition().PartitionErrorCode

    slots = bool(np.any(codes[over] & PEC.NEIGHBOR_LIST_OVERFLOW))
    cells = bool(np.any(codes[over] & PEC.CELL_LIST_OVERFLOW))
    if sb.contacts.near is not None:
        seen = jnp.full_like(sb.contacts.near_count, np.max(np.asarray(overflowed.contacts.near_count)))
        sb = sb.replace(contacts=sb.contacts.replace(near_count=seen))
    grown = [capacity.grow_neighbor_list(scene, member(pb, i), member(sb, i), slots=bool(np.any(over)) and (slots or not cells),
                                       cells=cells) for i in range(size)]
    return rollouts.stack(capacity.common_neighbor_lists(grown, scene.n))


def _save(path: Path, b: Batch, sb: State, res: list, written: list, pad: int) -> None:
    meta = {"scene": json.loads(json.dumps(dataclasses.asdict(b.scene))), "names": list(b.names), "padding": pad,
            "cases": [{"status": r.status, "reason": r.reason, "time": r.time, "notes": r.notes} for r in res],
            "n_samples_written": written, "time": float(np.max(np.asarray(sb.time)))}
    if sb.contacts.nbrs is not None:
        meta["nbrs"] = {"max_occupancy": int(sb.contacts.nbrs.max_occupancy),
                        "cell_list_capacity": sb.contacts.nbrs.cell_list_capacity}
    io.save_checkpoint(path, checkpoints.state_leaves(sb), meta)


def shard(b: Batch, devices: int) -> tuple[Params, State, int, Callable[[Any], Any]]:
    """(params, states, padding, place): the batch padded with held copies of case 0 to a
    multiple of ``devices`` and a function that puts a stacked pytree on the devices, its
    case axis split over them (``NamedSharding`` over a one-axis mesh ``case``)."""
    size = len(b.names)
    have = jax.local_devices()  # (with jax.distributed, jax.devices() holds every process's)
    if devices > len(have):
        raise SweepError(f"devices = {devices}: JAX sees {len(have)} ({have[0].platform}); on CPU, "
                         "silojax.configure(cpu_devices=N) (silojax sweep --devices N) before JAX starts")
    pad = (-size) % devices
    pb, sb = b.params, b.state
    if pad:
        extend = lambda t: jax.tree.map(lambda x: jnp.concatenate([x, jnp.repeat(x[:1], pad, 0)]), t)  # noqa: E731
        pb, sb = extend(pb), extend(sb)
    if devices == 1:
        return pb, sb, pad, lambda t: t
    from jax.sharding import NamedSharding, PartitionSpec

    mesh = jax.sharding.Mesh(np.asarray(have[:devices]), ("case",))
    where = NamedSharding(mesh, PartitionSpec("case"))
    return pb, sb, pad, lambda t: jax.device_put(t, where)


def run(b: Batch, out_dir: Path | str, *, chunk_steps: int = 2000, particles: bool = True, progress: bool = True,
        until: Callable[[State], str | None] | Sequence[Callable[[State], str | None] | None] | None = None,
        resume: bool = False, checkpoint: Path | str | None = None, devices: int = 1, record_start: bool = False,
        guard: bool = True, prefix: bool = True, log: Callable[[str], object] | None = print) -> SweepResult:
    """Run every case of ``b`` to ``b.t_end`` and write ``out_dir/<case>.h5`` for each.

    ``until`` (state of one case -> reason or None, or a list of one per case) is asked of
    every running case after each chunk; a reason stops that case. ``devices`` > 1 splits
    the case axis over that many devices (``shard``; padding cases are held throughout).
    ``record_start``: the start state is each case's first sample (as a discharge's
    ``silojax run`` writes it). ``resume`` continues from
    ``out_dir/sweep.checkpoint.npz``. The guard refuses the whole sweep before it starts
    when any case's Δt is above its stable bound (the message names the case). ``prefix``:
    fills run each chunk on the slots any case can reach (``fill_prefix.prefix_slots``).
    """
    scene, pb, sb = b.scene, b.params, b.state
    size = len(b.names)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if guard:
        try:
            rollouts.check_stable(scene, pb, sb, batched=True)
        except stability.UnstableSetup as e:
            i = int(re.search(r"batch member (\d+)", str(e)).group(1))
            raise stability.UnstableSetup(str(e).replace(f"batch member {i} of {size}", f"case {b.names[i]}")) from None
    dt = scene.dt
    sps = stability.steps_per(b.sample_every, dt)
    res = [CaseResult(n, v, str(out_dir / f"{n}.h5")) for n, v in zip(b.names, b.values)]
    pb, sb, pad, place = shard(b, devices)
    if pad and log:
        log(f"{size} cases over {devices} devices: {pad} padding case(s), {pad / (size + pad):.0%} of the work wasted")
    counts = b.counts or (scene.n,) * size
    if b.counts and log:
        log(f"particle counts {sorted(set(counts))} padded to {scene.n} slots: "
            f"{padding_waste(b):.0%} of the batch's particle slots are padding")
    trim = lambda rec, i: {k: v[:, :counts[i]] if k.startswith("particles/") else v  # noqa: E731
                           for k, v in rec.items()}
    written = [0] * size
    ck = Path(checkpoint) if checkpoint is not None else out_dir / CHECKPOINT
    if resume:
        if not ck.exists():
            raise SweepError(f"resume: no sweep checkpoint at {ck}")
        meta = io.load_checkpoint(ck)[1]
        if meta["names"] != list(b.names):
            raise SweepError(f"{ck} belongs to another sweep (cases {meta['names']})")
        if meta.get("padding", 0) != pad:
            raise SweepError(f"{ck} was written with {meta.get('padding', 0)} padding case(s), this run pads "
                             f"{pad}: resume with the --devices it was started with")
        sb, meta = checkpoints.load_checkpoint(ck, sb)
        for r, c in zip(res, meta["cases"]):
            r.status, r.reason, r.time, r.notes = c["status"], c["reason"], c["time"], c["notes"]
        written = list(meta["n_samples_written"])
    hold = np.array([r.status != "running" for r in res])
    statics = [runner.wall_static(scene, member(pb, i)) for i in range(size)]
    writers = [io.ResultWriter(r.path, json.dumps(dict(c, sweep={"case": r.name, "values": r.values})),
                               statics[i], keep_samples=written[i] if resume else None)
               for i, (r, c) in enumerate(zip(res, b.configs))]
    t0_step = int(np.max(np.asarray(sb.step)[:size][~hold])) if (~hold).any() else 0
    n_samples = runner.samples_to(int(round(b.t_end / dt)) - t0_step, sps)
    per_chunk = runner.even_chunks(n_samples, max(1, chunk_steps // sps))
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=float(b.t_end), initial=t0_step * dt, unit="s", desc=f"{size} cases",
                   bar_format="{l_bar}{bar}| {n:.4g}/{total:.4g} s [{elapsed}<{remaining}{postfix}]")
        if log is print:
            log = tqdm.write
    out = SweepResult(res, sb)
    if record_start and not resume:
        rec0 = jax.jit(jax.vmap(lambda p, st: runner.sample_record(scene, p, st, particles)))(pb, sb)
        for i in range(size):
            part = runner.add_stresses(trim({k: np.asarray(v)[i][None] for k, v in rec0.items()}, i), statics[i],
                                       scene.thickness)
            writers[i].append(part)
            written[i] += 1
    pb, sb = place(pb), place(sb)
    done = 0
    try:
        while done < n_samples and not hold.all():
            ns = min(per_chunk, n_samples - done)
            start = sb
            for _ in range(runner.MAX_REGROW + 1):
                t0 = _time.perf_counter()
                hold_all = np.concatenate([hold, np.ones(pad, bool)])
                held = place(jnp.asarray(hold_all))
                p = fill_prefix.prefix_slots(scene, pb, start, ns * sps, hold_all) if prefix else None
                if p is None:
                    new, rec = chunk_function(scene, sps, ns, particles)(pb, start, held)
                else:  # fills: only the first p slots of any case can be active in this chunk
                    new, rec = fill_prefix.chunk_on_prefix(
                        lambda sc, st: chunk_function(sc, sps, ns, particles)(pb, st, held), scene, start, p, hold_all)
                jax.block_until_ready(new)
                out.wall_time += _time.perf_counter() - t0
                if not _overflowed(new):
                    break
                start = place(_grow(scene, pb, start, new, size + pad))
                out.reallocations += 1
                if log:
                    rows = "none" if start.contacts.near is None else start.contacts.near.shape[-1]
                    log(f"neighbour list or walls' list overflowed: slots -> {start.contacts.idx.shape[-1]}, cell "
                        f"capacity -> {start.contacts.nbrs.cell_list_capacity}, walls' rows -> {rows} (every case), "
                        "chunk re-run from its start")
            else:
                raise RuntimeError("the neighbour list kept overflowing after "
                                   f"{runner.MAX_REGROW} re-allocations (particles piled up or out of the box)")
            rec = {k: np.asarray(v) for k, v in rec.items()}
            if p is not None:
                rec = runner.pad_record(rec, start, p, True)
            step0 = int(np.max(np.asarray(start.step)[:size][~hold]))
            grid = step0 + sps * np.arange(1, ns + 1)
            # the per-case scalars from one host copy: slicing each device array per case is
            # an eager dispatch per leaf (seconds a chunk in a sweep of small scenes)
            fails = jax.device_get((new.checks.fail_code, new.checks.fail_step, new.checks.fail_particle))
            times = np.asarray(new.time)
            refused = jax.device_get((start.inlet.refused_volume, new.inlet.refused_volume)) if start.inlet is not None else None
            for i, r in enumerate(res):
                if hold[i]:
                    continue
                keep = rec["counts/step"][:, i] == grid  # a held case's samples stop at its last full one
                part = runner.add_stresses(trim({k: v[keep, i] for k, v in rec.items()}, i), statics[i],
                                           scene.thickness)
                if keep.any():
                    writers[i].append(part)
                    written[i] += int(keep.sum())
                    r.time = float(part["time"][-1])
                if int(fails[0][i]):
                    r.status, r.reason = "failed", _fail_reason(*(int(f[i]) for f in fails), dt)
                elif refused is not None and float(refused[1][i]) > float(refused[0][i]):
                    msg = (f"inlet throttled by t = {float(times[i]):.4g} s: "
                           f"{float(refused[1][i]) / inlet.ML:.4g} ml not inserted (band crowded)")
                    if scene.inlet_blocks.blocked == "stop":
                        r.status, r.reason = "stopped", msg
                    elif not r.notes or not r.notes[-1].startswith("inlet throttled"):
                        r.notes.append(msg)
                    else:
                        r.notes[-1] = msg
                stop = until[i] if isinstance(until, (list, tuple)) else until
                if r.status == "running" and stop is not None:
                    why = stop(member(new, i))
                    if why:
                        r.status, r.reason = "stopped", why
                if r.status != "running" and log:
                    log(f"case {r.name}: {r.status}: {r.reason}")
            live = ~hold  # as runner.run counts: steps × the mean of the chunk's end counts
            act = 0.5 * (np.asarray(start.particles.active)[:size].sum(-1) + np.asarray(new.particles.active)[:size].sum(-1))
            out.particle_steps += float(np.sum(act[live])) * ns * sps
            out.steps += ns * sps
            hold = np.array([r.status != "running" for r in res])
            sb = new
            done += ns
            _save(ck, b, sb, res, written, pad)
            if bar is not None:
                bar.update(float(grid[-1] * dt) - bar.n)
                counts = {s: sum(r.status == s for r in res) for s in ("running", "failed", "stopped")}
                bar.set_postfix_str(f"{counts['running']} running, {counts['failed']} failed, "
                                    f"{counts['stopped']} stopped, {out.steps / max(out.wall_time, 1e-9):.3g} steps/s")
    finally:
        if bar is not None:
            bar.close()
        for w in writers:
            w.finalize()
    for r in res:
        if r.status == "running":
            r.status = "done"
        io.set_attrs(r.path, sweep_status=r.status, sweep_reason=r.reason)
    _save(ck, b, sb, res, written, pad)
    out.state = jax.tree.map(lambda x: x[:size], sb) if pad else sb
    return out


# --------------------------------------------------------------------------- processes
def join(coordinator: str, processes: int, process_id: int, *, timeout: float = 300.0) -> None:
    """Join a sweep run by ``processes`` processes (``jax.distributed.initialize``); call
    before JAX makes its first array. Every process waits here until all have joined (up to
    ``timeout`` s), so the output folder is checked by each before any writes to it. The
    processes exchange no arrays: each runs its own cases (``process_cases``) on its own
    devices, and ``jax.distributed.shutdown`` at the end waits for all of them."""
    if not isinstance(coordinator, str) or not re.fullmatch(r"[^:\s]+:\d+", coordinator):
        raise SweepError(f"coordinator = {coordinator!r}: expected HOST:PORT, e.g. localhost:8476 (the host "
                         "of process 0, where the coordinator listens)")
    if not (isinstance(processes, int) and processes >= 2):
        raise SweepError(f"processes = {processes!r}: allowed integers >= 2 (1 needs no coordinator)")
    if not (isinstance(process_id, int) and 0 <= process_id < processes):
        raise SweepError(f"process_id = {process_id!r}: allowed 0 .. {processes - 1} for {processes} processes")
    # a process that finishes its cases early waits for the others in shutdown; a sweep's
    # slices may differ by hours, so that wait is not bounded here
    try:
        jax.distributed.initialize(coordinator, processes, process_id, initialization_timeout=int(timeout),
                                   shutdown_timeout_seconds=30 * 24 * 3600)
    except Exception as e:  # (jaxlib raises its own runtime error types)
        raise SweepError(f"process {process_id} of {processes} could not join the sweep at {coordinator} within "
                         f"{timeout:g} s ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}); start "
                         "every process with the same --processes and --coordinator, process 0 on that host") from None


def process_cases(n_cases: int, processes: int, process_id: int) -> list[int]:
    """The cases (indices) process ``process_id`` of ``processes`` runs: contiguous blocks
    whose sizes differ by at most one, the first ``n_cases % processes`` one larger."""
    if processes > n_cases:
        raise SweepError(f"{processes} processes for {n_cases} cases: at most one process per case")
    q, r = divmod(n_cases, processes)
    start = process_id * q + min(process_id, r)
    return list(range(start, start + q + (process_id < r)))


def process_checkpoint(process_id: int, processes: int) -> str:
    return CHECKPOINT if processes == 1 else f"sweep.checkpoint.p{process_id}of{processes}.npz"


def _report_path(out_dir, process_id: int, processes: int) -> Path:
    return Path(out_dir) / f"process-{process_id}of{processes}.json"


def write_process_report(out_dir: Path | str, process_id: int, processes: int, res: SweepResult) -> Path:
    """What one process of a multi-process sweep ran: its cases' outcomes and its counts."""
    path = _report_path(out_dir, process_id, processes)
    rep = {"cases": [dataclasses.asdict(c) for c in res.cases], "wall_time": res.wall_time, "steps": res.steps,
           "particle_steps": res.particle_steps, "devices": len(jax.local_devices())}
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(rep))
    tmp.replace(path)
    return path


def read_process_reports(out_dir: Path | str, processes: int) -> SweepResult:
    """Every process's cases, in the sweep's order, as one SweepResult (state None; wall
    time the longest process's, steps and particle-steps summed); SweepError naming the
    processes whose report is missing."""
    reps, missing = [], []
    for i in range(processes):
        p = _report_path(out_dir, i, processes)
        if not p.exists():
            missing.append(i)
        else:
            reps.append(json.loads(p.read_text()))
    if missing:
        raise SweepError(f"no report from process(es) {missing} in {out_dir}: they did not finish "
                         "(their case files hold what they ran; --resume continues them)")
    out = SweepResult([CaseResult(**c) for r in reps for c in r["cases"]], None)
    out.wall_time = max(r["wall_time"] for r in reps)
    out.steps = max(r["steps"] for r in reps)
    out.particle_steps = sum(r["particle_steps"] for r in reps)
    return out


# --------------------------------------------------------------------------- summary
SUMMARY_FIELDS = ("status", "t_end_s", "particles", "p_cd_mean_Pa", "steady_rate_kg_s", "arched", "t_arch_s",
                  "reason")  # and p_<wall>_Pa for every wall, after the case's values


def case_row(r: CaseResult) -> dict:
    """One summary row: the case's values, its status, and at its last output interval
    (wall forces are averaged over each interval) the mean normal pressure on each wall
    (``p_<wall name>_Pa``) and, for a silo, along C→D; for a discharge, its steady rate (``flow.steady_rate``,
    empty when it never discharged 10–60 % of its bed) and whether it ended on an arch
    (``flow.arch_report``)."""
    row = dict(r.values, status=r.status, reason="; ".join(([r.reason] if r.reason else []) + r.notes))
    try:
        d = io.read_results(r.path)
    except (io.ResultsError, OSError) as e:
        row["reason"] = (row["reason"] + "; " if row["reason"] else "") + f"results unreadable: {e}"
        return row
    if "time" not in d or not len(d["time"]):
        return row
    t = d["time"]
    row["t_end_s"] = float(t[-1])
    row["particles"] = int(d["counts/active"][-1])
    last = (float(t[-2]) if len(t) > 1 else -np.inf, float(t[-1]))  # the last sample only
    if "walls/pressure" in d:
        for w, name in enumerate(pressure.wall_names(d)):
            name = name or f"wall {w}"
            row[f"p_{re.sub(r'[^A-Za-z0-9]+', '_', name)}_Pa"] = float(
                d["walls/pressure"][-1][d["walls/bin_wall"] == w].mean())
        try:
            row["p_cd_mean_Pa"] = float(np.mean(pressure.cd_profile(d, *last)[1]))
        except ValueError:  # not a silo
            pass
    if "outlet/removed_mass" in d:
        rate = flow.steady_rate_or_none(d)
        row["steady_rate_kg_s"] = rate["rate_kg_s"] if rate else ""
        if "particles/position" in d:
            arch = flow.arch_report(d)
            row["arched"] = arch["arched"]
            if arch["arched"]:
                row["t_arch_s"] = arch["t_arch"]
    return row


def write_summary(out_dir: Path | str, rows: list[dict]) -> tuple[Path, Path]:
    """``summary.csv`` and ``summary.md``: one row per case, its values first."""
    import csv

    out_dir = Path(out_dir)
    keys = [k for k in rows[0] if k not in SUMMARY_FIELDS and not k.startswith("p_")] if rows else []
    walls = list(dict.fromkeys(k for r in rows for k in r if k.startswith("p_") and k != "p_cd_mean_Pa"))
    order = [f for f in SUMMARY_FIELDS if f != "reason"] + walls + ["reason"]
    cols = keys + [f for f in order if any(f in r for r in rows)]
    with open(out_dir / "summary.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k, "") for k in cols})

    def cell(v):
        return f"{v:.4g}" if isinstance(v, float) else str(v)

    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(cell(r.get(k, "")) for k in cols) + " |" for r in rows]
    (out_dir / "summary.md").write_text("\n".join(lines) + "\n")
    return out_dir / "summary.csv", out_dir / "summary.md"


# --------------------------------------------------------------------------- a study's step
def run_cases(make: Callable[[dict], Any], values: Sequence[dict], out_dir: Path | str, *,
              names: Sequence[str] | None = None, force: bool = False, resume: bool = False,
              until: Callable[[Any], Callable[[State], str | None] | None] | None = None,
              record_start: bool = False, progress: bool = True,
              log: Callable[[str], object] | None = print) -> list[dict]:
    """The cases ``values`` as one batch into ``out_dir/<name>.h5``, skipping those already
    there: the re-runnable step of a study (the experiments' fills, discharges and fits).

    - ``make(v)`` builds case v's Setup; it is called only for the cases that run.
    - ``names``: the results files' stems (default ``case_name`` of each value).
    - A case whose results file and run report exist is skipped, and analysed as it is,
      unless ``force``.
    - ``resume`` continues a killed batch from its checkpoint,
      ``batch_checkpoint(out_dir, names)``: the checkpoint belongs to the
      cases that run, so a study with several batches keeps one per batch. It is removed
      when the batch has ended and its reports are written, so a checkpoint left there is a
      batch that was stopped: SweepError unless ``resume`` (go on) or ``force`` (start again).
    - Discharges' settled beds are made (or loaded from their cache) first (``prepare``), and
      each case stops by its own rule (``Setup.until``), or by ``until(setup)`` where given.

    Returns the run report of each case that ran ([] when none did), also written to
    ``<name>.run.json`` (``run_info``): the batch, its wall time and the per-case share
    (compiles included; beds apart), steps, Δt, integrator, status, why it stopped, the
    bed's report and the batch's particle-steps/s.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    names = [case_name(v) for v in values] if names is None else list(names)
    if len(names) != len(values):
        raise SweepError(f"{len(names)} names for {len(values)} cases")
    if len(set(names)) != len(names):
        twice = sorted({n for n in names if names.count(n) > 1})
        raise SweepError(f"cases share a results file: {', '.join(twice)} (give each case its own name)")

    def done(n):  # its results, and the report written once its batch ended
        return (out_dir / f"{n}.h5").exists() and (out_dir / f"{n}.run.json").exists()

    todo = [i for i, n in enumerate(names) if force or not done(n)]
    if log:
        for n in (n for i, n in enumerate(names) if i not in todo):
            log(f"{out_dir / n}.h5 exists: analysed as it is (force to re-run)")
    if not todo:
        return []
    values, names = [values[i] for i in todo], [names[i] for i in todo]
    ck = batch_checkpoint(out_dir, names)
    if ck.exists() and not (resume or force):
        raise SweepError(f"the batch of {', '.join(names)} was stopped before its end (its checkpoint {ck} is "
                         "there): resume continues it, force starts it again")
    resume = resume and ck.exists()
    setups = [make(v) for v in values]
    if log:
        for note in setups[0].notes:
            log(f"note: {note}")
    t0 = _time.perf_counter()
    b, stops = prepare(setups, values, progress=progress, log=log)
    b = b._replace(names=tuple(names))
    t_beds = _time.perf_counter() - t0
    if until is not None:
        stops = [until(s) for s in setups]
    res = run(b, out_dir, checkpoint=ck, resume=resume, progress=progress, until=stops, record_start=record_start,
              log=log)
    wall = _time.perf_counter() - t0 - t_beds
    infos = []
    for c, s in zip(res.cases, setups):
        info = {"file": Path(c.path).name, "batch": names, "batch_wall_time_s": wall, "wall_time_s": wall / len(names),
                "beds_wall_time_s": t_beds, "steps": res.steps, "dt": s.scene.dt, "integrator": s.scene.integrator,
                "status": c.status, "stopped": c.reason or None, "bed": s.bed_report, "bed_path": s.bed_path,
                "t_end_reached": c.time, "batch_particle_steps_per_s": res.particle_steps_per_second}
        Path(c.path).with_suffix(".run.json").write_text(json.dumps(info, indent=1, default=str))
        infos.append(info)
        if log:
            log(f"{c.path}: {c.status}" + (f"; {c.reason}" if c.reason else ""))
    ck.unlink(missing_ok=True)  # the batch ended and its reports say so
    if log:
        log(f"{len(names)} case(s), {res.steps} steps in {wall:.1f} s "
            f"({res.particle_steps_per_second:.3g} particle-steps/s over the batch)")
    return infos


def batch_checkpoint(out_dir: Path | str, names: Sequence[str]) -> Path:
    """``out_dir/sweep_<hash of the names>.checkpoint.npz``: the checkpoint of ``run_cases``'
    batch of the cases ``names``."""
    return Path(out_dir) / ("sweep_" + hashlib.sha1("+".join(names).encode()).hexdigest()[:10] + ".checkpoint.npz")


def run_info(path: Path | str) -> dict:
    """The run report ``run_cases`` wrote beside the results file ``path`` ({} where none)."""
    p = Path(path).with_suffix(".run.json")
    return json.loads(p.read_text()) if p.exists() else {}


# --------------------------------------------------------------------------- building cases
def preset_cases(name: str, axes: dict, fixed: dict, zip_: bool = False) -> tuple[list, list]:
    """(setups, values) for a preset swept over ``axes`` (option -> values), with the
    options in ``fixed`` the same for every case (``config.build``). A SweepError names the
    case where the preset refuses an option or a value."""
    from silojax.config.build import build, kind
    from silojax.config.scenefile import SceneError

    if kind(name) != "preset":
        raise SweepError(f"'{name}' is not a preset (a scene file sweeps the keys of its [sweep] table)")
    overlap = sorted(set(axes) & set(fixed))
    if overlap:
        raise SweepError(f"{', '.join(overlap)}: given both as a swept axis and as a fixed option")

    values = cases(axes, zip_)
    setups = []
    for v in values:
        try:
            setups.append(build(name, {**fixed, **v}))
        except SceneError as e:
            raise SweepError(f"case {case_name(v)}: {str(e).removeprefix(f'preset {name}: ')}") from None
    return setups, values


def read_sweep_table(raw: dict) -> tuple[dict, bool]:
    """The ``[sweep]`` table of a scene file: ``"section.key" = [values]`` for each axis and
    an optional ``zip = true``; SweepError naming the key otherwise."""
    table = raw.get("sweep")
    if not isinstance(table, dict) or not table:
        raise SweepError('the scene file has no [sweep] table; add one, e.g. [sweep] "contact.kn" = [2e4, 3e4]')
    table = dict(table)
    zip_ = table.pop("zip", False)
    if not isinstance(zip_, bool):
        raise SweepError(f"sweep.zip = {zip_!r}: allowed true or false")
    axes = {}
    for key, v in table.items():
        section, dot, name = key.partition(".")
        if not dot or not section or not name or "." in name:
            raise SweepError(f'sweep key {key!r}: expected "SECTION.KEY" (quoted), e.g. "contact.kn" or "silo.angle"')
        if isinstance(v, dict) and section == key:
            raise SweepError(f'sweep key {key!r}: write dotted keys in quotes, e.g. "{key}.kn" = [..]')
        if not isinstance(v, list) or not v:
            raise SweepError(f"sweep key {key!r} = {v!r}: expected a non-empty list of values")
        axes[key] = v
    return axes, zip_


def scene_file_cases(path: Path | str, overrides: Iterable[str] = ()) -> tuple[list, list]:
    """(setups, values) for a scene file with a ``[sweep]`` table: each case is the file
    with that case's values set (as ``--set`` would), checked like the file itself."""
    from silojax.config import scenefile
    from silojax.config.build import build

    path = Path(path)
    raw = scenefile.read_toml(path)
    axes, zip_ = read_sweep_table(raw)
    base = {k: v for k, v in raw.items() if k != "sweep"}
    values = cases(axes, zip_)
    setups = []
    for v in values:
        assigned = [f"{k}={json.dumps(x)}" for k, x in v.items()]
        try:
            setups.append(build(base, overrides=list(overrides) + assigned, base=path.parent))
        except scenefile.SceneError as e:
            raise SweepError(f"case {case_name(v)}: {e}") from None
    return setups, values
