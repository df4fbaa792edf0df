"""The runner: chunks of ``lax.scan`` steps driven from Python.

Between chunks it
- checks neighbour-list overflow and, if any, grows the capacity and re-runs the chunk
  from its start state (so no contact is ever dropped);
- checks the in-run diagnostics (NaN/inf, overlap, kinetic-energy blow-up, leaving the
  box); on failure it recomputes the last good state, writes what came before, saves a
  checkpoint and raises ``SimulationUnstable`` with time, step, particle and check;
- writes the chunk's samples (``io.ResultWriter``), a checkpoint, and the progress bar;
- with an inlet, says when it throttled during the chunk (or stops, ``inlet.InletBlocked``).
A run resumed from a checkpoint ends with the same result as an uninterrupted one.

The list sizes it grows are ``capacity``'s, a fill's chunk on its active slots
``fill_prefix``'s, the checkpoints ``checkpoints``'; the guard and the short loops for
gradients and vmap are ``rollouts``.
"""
from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import time as _time
from collections.abc import Callable
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from silojax import io
from silojax.dem import capacity, checkpoints, engine, fill_prefix, inlet, neighbors, rollouts, sensors, stability
from silojax.dem.model import FAIL_CODES, Params, Scene, State

MAX_REGROW = 4  # neighbour-list re-allocations tried on a chunk that failed while overflowing


class SimulationUnstable(RuntimeError):
    """A run stopped by an in-run check; ``state`` is the last good state."""

    def __init__(self, message, *, time, step, particle, check, state):
        super().__init__(message)
        self.time, self.step, self.particle, self.check, self.state = time, step, particle, check, state


@dataclass
class RunResult:
    state: State
    samples: dict = field(default_factory=dict)
    path: str | None = None
    wall_time: float = 0.0
    steps: int = 0
    reallocations: int = 0
    report: dict | None = None
    stopped: str | None = None  # why ``until`` ended the run early
    particle_steps: float = 0.0  # Σ over chunks of steps × active particles (mean of its ends)

    @property
    def particle_steps_per_second(self) -> float:
        ps = self.particle_steps or int(np.sum(np.asarray(self.state.particles.active))) * self.steps
        return ps / self.wall_time if self.wall_time > 0 else float("nan")


# --------------------------------------------------------------------------- guard
def precision_inputs(scene: Scene, params: Params, state: State) -> tuple[float, float]:
    """(largest |coordinate| of the active particles, walls and bands, m; typical contact
    overlap, m) for ``stability.precision_report``: rounding grows with |x|, so the extent is
    measured from the origin of the coordinates, not the size of the domain."""
    act = np.asarray(state.particles.active)
    pts = [np.asarray(state.position)[act], np.asarray(params.wall_a), np.asarray(params.wall_b)]
    for band in (params.inlet, params.outlet):
        if band is not None:
            pts += [np.asarray(band.lower)[None], np.asarray(band.upper)[None]]
    pts = np.concatenate([p.reshape(-1, 2) for p in pts], 0)
    extent = float(np.max(np.abs(pts))) if pts.size else 0.0
    kn = ([float(params.pp.kn)] if scene.n > 1 else []) + ([float(params.pw.kn)] if scene.n_walls else [])
    speed = float(np.max(np.linalg.norm(np.asarray(state.velocity)[act], axis=1), initial=0.0))
    return extent, stability.typical_overlap(np.asarray(state.particles.mass), np.asarray(params.gravity), kn, speed)


# --------------------------------------------------------------------------- samples
def wall_static(scene: Scene, params: Params) -> dict:
    """Wall end points and the geometry of every sensor bin (for the results file)."""
    a, b = np.asarray(params.wall_a, float), np.asarray(params.wall_b, float)
    bins = list(scene.wall_bins)
    if not bins:
        return {"thickness": np.asarray(scene.thickness)}
    bin_wall = np.repeat(np.arange(len(bins)), bins)
    f0 = np.concatenate([np.arange(k) / k for k in bins])
    f1 = np.concatenate([np.arange(1, k + 1) / k for k in bins])
    bs = a[bin_wall] + f0[:, None] * (b - a)[bin_wall]
    be = a[bin_wall] + f1[:, None] * (b - a)[bin_wall]
    return {"walls/a": a, "walls/b": b, "walls/bins": np.asarray(bins), "walls/bin_wall": bin_wall,
            "walls/bin_start": bs, "walls/bin_end": be,
            "walls/bin_length": np.linalg.norm(be - bs, axis=1), "thickness": np.asarray(scene.thickness)}


def add_stresses(rec: dict, static: dict, thickness: float) -> dict:
    """Pressure and shear stress (Pa) on each bin: force / (bin length × thickness), docs/model.md."""
    if "walls/normal_force" in rec:
        area = static["walls/bin_length"] * thickness
        rec["walls/pressure"] = rec["walls/normal_force"] / area
        rec["walls/shear_stress"] = rec["walls/tangential_force"] / area
    return rec

def particle_record(st: State) -> dict:
    """The per-particle datasets of a sample (``particles/...``), [..., N, ...]."""
    return {"particles/position": st.position, "particles/velocity": st.velocity,
            "particles/angle": st.angle, "particles/angular_velocity": st.omega,
            "particles/radius": st.particles.radius, "particles/species": st.particles.species,
            "particles/layer": st.particles.layer, "particles/active": st.particles.active}


def contact_capacity(scene: Scene) -> int:
    """Rows of a sample's contact list (``engine.pair_contacts``): 3 N. Discs that barely
    overlap make a planar contact graph, which has at most 3 N − 6 edges, so only deep
    overlaps can fill the list (a jammed 2D packing has about 2 N contacts); ``run`` warns
    when a sample has more."""
    return 3 * scene.n


def sample_record(scene: Scene, params: Params, st: State, particles: bool = True, contacts: int = 0) -> dict:
    """The datasets of one sample; ``contacts`` > 0: also the particle–particle contacts, a
    list of that many rows (``engine.pair_contacts``)."""
    rec = {"time": st.time, "counts/active": jnp.sum(st.particles.active.astype(jnp.int32)),
           "counts/step": st.step, "counts/rebuilds": st.contacts.n_rebuilds}
    if particles:
        rec.update(particle_record(st))
    if contacts and scene.n > 1 and st.contacts.idx.shape[1] > 0:
        rec.update(engine.pair_contacts(scene, params, st, contacts))
    if scene.n_walls:
        mean = st.sensors.acc / jnp.maximum(st.sensors.steps, 1).astype(st.sensors.acc.dtype)
        rec.update({"walls/normal_force": mean[:, 0], "walls/tangential_force": mean[:, 1],
                    "walls/force": mean[:, 2:4]})
    below = jnp.inf
    if scene.inlet_blocks is not None:
        ins, ip = st.inlet, params.inlet
        below = ip.lower[1]
        rec.update({"inlet/inserted": ins.inserted, "inlet/inserted_volume": ins.inserted_volume,
                    "inlet/refused_volume": ins.refused_volume, "inlet/failed_attempts": ins.failed_attempts,
                    "inlet/target_volume": inlet.target_volume(ip, st.time)})
    if scene.outlet_blocks is not None:
        os_, op = st.outlet, params.outlet
        below = jnp.minimum(below, op.lower[1])
        rec.update({"outlet/removed": os_.removed, "outlet/removed_mass": os_.removed_mass,
                    "outlet/removed_volume": os_.removed_volume, "outlet/reentered": os_.reentered,
                    "outlet/waiting": jnp.sum(os_.waiting.astype(jnp.int32)),
                    "outlet/last_exit": os_.last_exit,
                    "outlet/mass_in_silo": jnp.sum(jnp.where(st.particles.active, st.particles.mass, 0.0))})
    rec["bed/height"] = sensors.bed_height(st, below)
    for k, v in engine.energies(scene, params, st).items():
        rec[f"energy/{k}"] = v
    return rec


def even_chunks(n_samples: int, per_chunk: int) -> int:
    """Samples per chunk: the largest divisor of ``n_samples`` up to ``per_chunk`` when it is at
    least half of it, so that every chunk has one length and one compiled program (a shorter
    last chunk is a second compile, 3-8 s); otherwise ``per_chunk`` and a shorter last one."""
    if n_samples <= per_chunk:
        return per_chunk
    d = next(k for k in range(per_chunk, 0, -1) if n_samples % k == 0)
    return d if 2 * d >= per_chunk else per_chunk


@functools.lru_cache(maxsize=64)
def chunk_function(scene: Scene, steps_per_sample: int, n_samples: int, particles: bool = True,
                   contacts: int = 0) -> Callable[[Params, State], tuple[State, dict]]:
    """jit(params, state) -> (state, samples) for ``n_samples`` samples of ``steps_per_sample``."""
    steps = engine.make_step(scene).steps  # forward only: a run is not differentiated

    def one_sample(params, st):
        st = sensors.cleared(st)
        st = steps(params, st, steps_per_sample)
        return st, sample_record(scene, params, st, particles, contacts)

    def chunk(params, st):
        return jax.lax.scan(lambda s, _: one_sample(params, s), st, None, length=n_samples)

    return jax.jit(chunk)


def samples_to(steps: int, steps_per_sample: int) -> int:
    """Samples of ``steps_per_sample`` steps that cover ``steps``: the run reaches t_end,
    and passes it only when t_end is not a whole number of sample intervals. When the
    interval is not a whole number of steps (``sps`` rounded), t_end / interval lands a
    fraction of a step past a whole number; up to 1 % of an interval counts as reaching it
    (not as one more sample).
    """
    return max(0, math.ceil(steps / steps_per_sample - 0.01))


def pad_record(rec: dict, full: State, p: int, batched: bool = False) -> dict:
    """A prefix chunk's samples ([samples, (case,) p, ...]) with the parked slots ``p``.. of
    ``full`` appended: as the whole table's would be."""
    ax = 2 if batched else 1
    for k, v in particle_record(full).items():
        if k in rec:
            t = np.asarray(v)[:, p:] if batched else np.asarray(v)[p:]
            rec[k] = np.concatenate([rec[k], np.broadcast_to(t, (len(rec[k]),) + t.shape)], ax)
    return rec


# --------------------------------------------------------------------------- run
def run(
    scene: Scene,
    params: Params,
    state: State,
    t_end: float,
    *,
    sample_every: float | None = None,
    out: str | os.PathLike | None = None,
    checkpoint: str | os.PathLike | None = None,
    resume: bool = False,
    chunk_steps: int = 4000,
    progress: bool = True,
    guard: bool = True,
    particles: bool = True,
    contacts: bool = False,
    keep_samples: bool = True,
    scene_json: str | None = None,
    until: Callable[[State], str | None] | None = None,
    record_start: bool = False,
    prefix: bool = True,
    log: Callable[[str], object] | None = print,
) -> RunResult:
    """Advance ``state`` to time ``t_end`` (s); see the module docstring.

    ``sample_every`` (s) is the output interval (wall forces are averaged over it);
    ``out`` an HDF5 path; ``checkpoint`` a .npz path written after every chunk; with
    ``resume`` the run continues from that checkpoint and appends to ``out``. ``until``
    (state -> reason or None) is asked after every chunk; a reason ends the run early
    (``RunResult.stopped``), e.g. a settled bed or an arch over the outlet. With
    ``record_start`` the start state is the first sample (its wall forces: those the state
    carries from its last interval). ``prefix``: during a fill, run each chunk on the
    slots it can reach (``prefix_slots``; the same trajectory, less work). ``contacts``: each
    sample also lists the particle–particle contacts and their forces (``contacts/...``, up
    to ``contact_capacity`` pairs), for force chains; a warning says when a sample had more.
    """
    rep = rollouts.guard_report(scene, params, state)
    if guard:
        stability.check(rep)
    n_contacts = contact_capacity(scene) if contacts else 0
    # every run starts here: say when the dtype cannot resolve the contacts (float32)
    rep["precision"] = stability.warn_if_imprecise(scene.dtype, *precision_inputs(scene, params, state),
                                                   stacklevel=3)
    dt = scene.dt
    samples_done = None
    if resume:
        if checkpoint is None:
            raise ValueError("resume=True needs checkpoint=PATH")
        state, meta = checkpoints.load_checkpoint(checkpoint, state)
        here = json.loads(json.dumps(dataclasses.asdict(scene)))
        if meta["scene"] != here:
            diff = sorted(k for k in here.keys() | meta["scene"].keys() if here.get(k) != meta["scene"].get(k))
            raise ValueError(f"checkpoint {checkpoint} belongs to another scene: it differs in {diff}")
        samples_done = meta["n_samples_written"]
    sample_every = sample_every or dt * max(1, chunk_steps)
    sps = stability.steps_per(sample_every, dt)
    if abs(sps * dt - sample_every) > 1e-6 * sample_every and log:
        log(f"note: output interval {sample_every:g} s is not a whole number of steps of {dt:g} s; "
            f"sampling every {sps} steps = {sps * dt:g} s")
    steps_left = int(round((t_end - float(state.time)) / dt))
    n_samples = samples_to(steps_left, sps)
    if n_samples <= 0:
        if resume and out is not None:  # nothing left to run: the results must be there all the same
            io.check_resumable(out, samples_done)
        return RunResult(state=state, report=rep)
    per_chunk = even_chunks(n_samples, max(1, chunk_steps // sps))
    writer = None
    static = wall_static(scene, params)
    if out is not None:
        writer = io.ResultWriter(out, scene_json or json.dumps(dataclasses.asdict(scene)),
                                 static, keep_samples=samples_done)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=float(t_end), initial=float(state.time), unit="s", unit_scale=False,
                   desc="simulated", bar_format="{l_bar}{bar}| {n:.4g}/{total:.4g} s [{elapsed}<{remaining}{postfix}]")
        if log is print:  # messages above the bar, not through it
            log = tqdm.write
    collected: dict[str, list] = {}
    reallocs = 0
    stopped = None
    particle_steps = 0.0
    t_wall = 0.0
    steps_done = 0
    done = 0
    if record_start and not resume:
        rec0 = jax.jit(functools.partial(sample_record, scene), static_argnames=("particles", "contacts"))(
            params, state, particles=particles, contacts=n_contacts)
        rec0 = add_stresses({k: np.asarray(v)[None] for k, v in rec0.items()}, static, scene.thickness)
        if writer is not None:
            writer.append(rec0)
        if keep_samples:
            for k, v in rec0.items():
                collected.setdefault(k, []).append(v)
    try:
        while done < n_samples:
            ns = min(per_chunk, n_samples - done)
            start = state
            grown = 0
            while True:
                p = fill_prefix.prefix_slots(scene, params, start, ns * sps) if prefix else None
                t0 = _time.perf_counter()
                if p is None:
                    new, rec = chunk_function(scene, sps, ns, particles, n_contacts)(params, start)
                else:  # a fill: only the first p slots can be active in this chunk
                    new, rec = fill_prefix.chunk_on_prefix(
                        lambda sc, st: chunk_function(sc, sps, ns, particles, n_contacts)(params, st), scene, start, p)
                jax.block_until_ready(new)
                t_wall += _time.perf_counter() - t0
                # An overflow drops contacts, which can itself make the chunk fail: grow and
                # re-run. A run that blew up overflows too, so only a few tries per chunk.
                nb_over = new.contacts.nbrs is not None and neighbors.overflowed(new.contacts.nbrs)
                near_over = engine.near_overflowed(new)
                if (nb_over or near_over) and (int(new.checks.fail_code) == 0 or grown < MAX_REGROW):
                    grown += 1
                    k_before = start.contacts.idx.shape[1]
                    cap_before = start.contacts.nbrs.cell_list_capacity
                    slots, cells = neighbors.overflow_kind(new.contacts.nbrs) if nb_over else (False, False)
                    if near_over:  # the rows the overflow asked for
                        start = start.replace(contacts=start.contacts.replace(near_count=new.contacts.near_count))
                    start = capacity.grow_neighbor_list(scene, params, start, slots=nb_over and (slots or not cells), cells=cells)
                    reallocs += 1
                    if nb_over and (start.contacts.idx.shape[1] <= k_before
                                    and start.contacts.nbrs.cell_list_capacity <= cap_before):
                        raise RuntimeError(
                            f"neighbour list overflowed at capacity {k_before} and cannot grow "
                            f"(N = {scene.n}); the cell list itself overflowed — more particles "
                            "crowd into one cell than it can hold (particles piled up or out of the box)")
                    if log:
                        rows = "none (over every particle)" if start.contacts.near is None else start.contacts.near.shape[0]
                        log((f"neighbour list overflowed: slots -> {start.contacts.idx.shape[1]}, cell capacity -> "
                             f"{start.contacts.nbrs.cell_list_capacity}" if nb_over else
                             f"the walls' list overflowed: rows -> {rows}") + ", chunk re-run from its start")
                    continue
                break
            rec = add_stresses({k: np.asarray(v) for k, v in rec.items()}, static, scene.thickness)
            if n_contacts and log and "contacts/count" in rec and rec["contacts/count"].max() > n_contacts:
                log(f"warning: a sample had {int(rec['contacts/count'].max())} contacts; its contact list "
                    f"holds the first {n_contacts}")
            if p is not None:
                rec = pad_record(rec, start, p, False)
            if int(new.checks.fail_code) != 0:
                _fail(scene, params, start, new, rec, writer, checkpoint, collected, keep_samples)
            if writer is not None:
                writer.append(rec)
            if keep_samples:
                for k, v in rec.items():
                    collected.setdefault(k, []).append(v)
            if scene.inlet_blocks is not None:
                _inlet_check(scene, start, new, writer, checkpoint, log)
            n_act = 0.5 * (int(jnp.sum(start.particles.active)) + int(jnp.sum(new.particles.active)))
            particle_steps += n_act * ns * sps
            state = new
            done += ns
            steps_done += ns * sps
            if checkpoint is not None:
                checkpoints.save_checkpoint(checkpoint, scene, state, writer.n_samples if writer else 0)
            if bar is not None:
                bar.update(float(state.time) - bar.n)
                bar.set_postfix_str(f"{steps_done / max(t_wall, 1e-9):.3g} steps/s, "
                                    f"{int(rec['counts/active'][-1])} particles, "
                                    f"{int(state.contacts.n_rebuilds)} rebuilds")
            if until is not None:
                stopped = until(state)
                if stopped:
                    if log:
                        log(f"run ended at t = {float(state.time):.4g} s: {stopped}")
                    break
    finally:
        if bar is not None:
            bar.close()
        if writer is not None:
            writer.finalize()
    samples = {k: np.concatenate(v) for k, v in collected.items()}
    return RunResult(state=state, samples=samples, path=str(out) if out else None,
                     wall_time=t_wall, steps=steps_done, reallocations=reallocs, report=rep,
                     stopped=stopped, particle_steps=particle_steps)


def _inlet_check(scene, start, new, writer, checkpoint, log):
    """Say when the inlet throttled during the chunk; stop if the scene asks to."""
    refused = float(new.inlet.refused_volume) - float(start.inlet.refused_volume)
    if refused <= 0:
        return
    msg = (f"inlet throttled between t = {float(start.time):.4g} and {float(new.time):.4g} s: "
           f"{refused / inlet.ML:.4g} ml not inserted ({float(new.inlet.refused_volume) / inlet.ML:.4g} ml in all) "
           "because the band was crowded (or the bed reached it); no particle was placed overlapping")
    if scene.inlet_blocks.blocked == "stop":
        if checkpoint is not None:
            checkpoints.save_checkpoint(checkpoint, scene, new, writer.n_samples if writer else 0)
        raise inlet.InletBlocked(msg + ". Stopped (scene.inlet_blocks.blocked = 'stop'); the state at "
                                 f"t = {float(new.time):.4g} s is kept", state=new)
    if log:
        log("warning: " + msg)


def _fail(scene, params, start, new, rec, writer, checkpoint, collected, keep_samples):
    """Write the samples before the failure, checkpoint the last complete sample (so a
    resume stays on the output grid) and raise with the state one step before it."""
    fail_step = int(new.checks.fail_step)
    k = fail_step - int(start.step) - 1
    good = rollouts.rollout(scene, params, start, k, guard=False) if k > 0 else start
    keep = rec["counts/step"] <= fail_step - 1
    if keep.any():
        part = {key: v[keep] for key, v in rec.items()}
        if writer is not None:
            writer.append(part)
        if keep_samples:
            for key, v in part.items():
                collected.setdefault(key, []).append(v)
    if checkpoint is not None:
        last = int(rec["counts/step"][keep][-1]) if keep.any() else int(start.step)
        at_sample = good if last == fail_step - 1 else (
            rollouts.rollout(scene, params, start, last - int(start.step), guard=False) if last > int(start.step) else start)
        checkpoints.save_checkpoint(checkpoint, scene, at_sample, writer.n_samples if writer else 0)
    code = int(new.checks.fail_code)
    who = int(new.checks.fail_particle)
    t = fail_step * scene.dt
    x = np.asarray(good.position[who])
    msg = (f"run stopped at t = {t:.6g} s (step {fail_step}): {FAIL_CODES[code]} "
           f"(particle {who} last at {x[0]:.6g}, {x[1]:.6g} m). "
           f"The last good state (step {fail_step - 1}) is kept"
           + (f" in {checkpoint}" if checkpoint else "") + ". "
           "Likely causes: dt too large for the contact stiffness/damping (see `silojax info`), "
           "particles created overlapping, or walls that let particles escape.")
    raise SimulationUnstable(msg, time=t, step=fail_step, particle=who, check=FAIL_CODES[code],
                             state=good)
