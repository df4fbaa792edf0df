"""Benchmark of the pair terms' layout: each pair once (Newton's third law) against jax-md's
full table, how many slots the table carries, and the particles' order in memory.

On one bed (the benchmark's bin of ``--n`` discs, ``--settle`` steps after release from its
lattice; 50,000 is the bed of ``bench_lammps.py``), the pair half of the force (kinematics,
contact law, per-particle sums of F_x, F_y, τ and the largest δ/R) is computed in each layout
from the same contacts and springs, checked to agree, and timed as a loop of ``--loop`` calls
(every layout once per round, ``--rounds`` rounds, the best kept):

- ``full``: ``engine.pair_terms`` on jax-md's Dense table as the run carries it, [N, K], every
  pair in both discs' rows; and that table padded with empty slots, to see the cost per slot;
- ``full, fitted``: the same pairs with the filled slots first, cut to the fullest row
  (and to 1.25 × it, a list's margin);
- ``half``: each pair once, in the row of the disc that sees its partner above it (dy > 0,
  or dy = 0 and dx > 0: LAMMPS's half stencil in 2D). The owner's sums run over its slots as
  in ``full``; the partners' reactions −F and their torques −R_j F_t go to them by one
  ``segment_sum``. Cut to the fullest half row, and with a 1.5 × margin;
- ``pairs``: a list of the P pairs i < j (jax-md's ``OrderedSparse`` format, × 1.25), both
  ends gathered, every sum a ``segment_sum`` to i and to j;
- ``full, shuffled``: ``full`` with the particles in a random order (the gathers' worst
  locality), for what reordering particles by cell could gain;
- with ``--devices 2``: ``full`` with the discs' rows of the table and springs split over 2
  CPU devices (``NamedSharding``; XLA's SPMD partitioner splits the kernel, and each call
  gathers the forces back, as a step would), against the same process's one device, whose
  kernels XLA's threads already spread over both cores.

Results: results/bench/bench_pairs.json and .md.

    python experiments/bench_pairs.py                    # 7,500 discs, the bench_lammps bed
    python experiments/bench_pairs.py --settle 4000      # the settled bed of bench_step.py
    python experiments/bench_pairs.py --devices 2        # and the rows split over 2 CPU devices
    python experiments/bench_pairs.py --quick            # 300 discs (a smoke run: the tests)
"""
from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np

OUT = Path(__file__).resolve().parents[1] / "results" / "bench"


def settled_bed(n: int, settle: int, cache: Path | None):
    """(scene, params, state): ``bench_step.phase_states("static", n, settle)``, the
    benchmark's bin ``settle`` steps after release, loaded from ``cache`` where it is there,
    else settled and saved there."""
    from bench_step import bed_scene, phase_states

    from silojax.dem import checkpoints

    if cache is not None and cache.exists():
        scene, params, st = bed_scene(n)
        return scene, params, checkpoints.load_checkpoint(cache, st)[0]
    scene, params, st = phase_states("static", n, settle)
    if cache is not None:
        cache.parent.mkdir(parents=True, exist_ok=True)
        checkpoints.save_checkpoint(cache, scene, st)
    return scene, params, st


def layouts(idx: np.ndarray, hist: np.ndarray, pos: np.ndarray) -> dict:
    """The pairs of jax-md's table ``idx`` [N, K] (N = empty) in the other layouts, NumPy:
    ``fitted(k)`` (filled slots first, k of them), the half table (idx, springs, its fullest
    row) and the pair list (i, j, springs, P)."""
    n, k = idx.shape
    real = idx < n
    own = np.repeat(np.arange(n)[:, None], k, 1)
    d = pos[np.minimum(idx, n - 1)] - pos[:, None, :]
    above = real & ((d[..., 1] > 0) | ((d[..., 1] == 0) & (d[..., 0] > 0)))
    first = lambda m: np.argsort(~m, axis=1, kind="stable")  # noqa: E731  (filled slots first)

    def cut(table, springs, mask, width):
        o = first(mask)
        t = np.take_along_axis(np.where(mask, table, n), o, 1)
        h = np.take_along_axis(np.where(mask, springs, 0.0), o, 1)
        if width <= t.shape[1]:
            return t[:, :width], h[:, :width]
        pad = width - t.shape[1]
        return np.concatenate([t, np.full((n, pad), n)], 1), np.concatenate([h, np.zeros((n, pad))], 1)

    once = real & (idx > own)
    return {"fitted": lambda width: cut(idx, hist, real, width), "fullest": int(real.sum(1).max()),
            "half": lambda width: cut(idx, hist, above, width), "half_fullest": int(above.sum(1).max()),
            "pairs": (own[once], idx[once], hist[once]), "filled": int(real.sum())}


def pair_functions(scene, params, st):
    """The pair terms in each layout, (full, half, pairs): functions of (q, u, state with that
    layout's table and springs), ``pairs`` of (q, u, i, j, springs), each returning (F [N, 2],
    τ [N], the new springs in its layout, δ/R [N])."""
    import jax
    import jax.numpy as jnp

    from silojax.dem import contact, engine, forces

    R, m, active = st.particles.radius, st.particles.mass, st.particles.active
    n, law = R.shape[0], params.pp

    def full(q, u, s):
        F, tau, h, ratio, _ = engine.pair_terms(scene, params, s, q, u, s.contacts.hist_pp, False)
        return F, tau, h, ratio

    def half(q, u, s):
        # the owner's side exactly as ``full`` computes it, on the half table
        nx, ny, delta, touch, vn, vt, eta = forces._pair_kinematics(params, s, q, u)
        F, tau, fn, ft, xi, ratio = forces._apply_law(scene, law, delta, vn, vt, eta, s.contacts.hist_pp.T, touch,
                                                      nx, ny, R, False, axis=0)
        # the partners' side: −F, and τ_j = −R_j F_t (n and t turn round, F_t does not)
        j = s.contacts.idx.T.reshape(-1)
        Rj = jnp.concatenate([R, jnp.zeros((1,), R.dtype)])[j]
        react = jnp.stack([-(fn * nx - ft * ny).reshape(-1), -(fn * ny + ft * nx).reshape(-1), -Rj * ft.reshape(-1)], 1)
        r = jax.ops.segment_sum(react, j, n + 1)[:n]
        dmax = jax.ops.segment_max(jnp.where(touch, delta, 0.0).reshape(-1), j, n + 1)[:n]
        return F + r[:, :2], tau + r[:, 2], xi.T, jnp.maximum(ratio, dmax / R)

    def pairs(q, u, pi, pj, h):
        ext = lambda a, f: jnp.concatenate([a, jnp.full((1,), f, a.dtype)])  # noqa: E731
        tab = jnp.stack([ext(q[:, 0], forces._FAR), ext(q[:, 1], forces._FAR), ext(u[:, 0], 0.0), ext(u[:, 1], 0.0),
                         ext(u[:, 2], 0.0), ext(R, 0.0), ext(m, 1.0)])
        (xi_, yi_, *gi), (xj, yj, *gj) = tab[:, pi], tab[:, pj]
        nx, ny, dist = contact.frame_xy(xi_ - xj, yi_ - yj)
        delta = gi[3] + gj[3] - dist
        touch = ext(active, False)[pi] & (pj < n) & (delta > 0)
        vn, vt, eta = forces.pair_motion(law, nx, ny, *gi, *gj)
        col = lambda a: a[:, None]  # noqa: E731  (one contact per row: the law's sum over a length-1 axis)
        F, _, fn, ft, xi, _ = forces._apply_law(scene, law, col(delta), col(vn), col(vt), col(eta), col(h), col(touch),
                                                col(nx), col(ny), gi[3], False, axis=1)
        seg = jnp.concatenate([pi, pj])
        vals = jnp.stack([jnp.concatenate([F[:, 0], -F[:, 0]]), jnp.concatenate([F[:, 1], -F[:, 1]]),
                          jnp.concatenate([-gi[3] * ft[:, 0], -gj[3] * ft[:, 0]])], 1)
        r = jax.ops.segment_sum(vals, seg, n + 1)[:n]
        d = jnp.where(touch, delta, 0.0)
        dmax = jax.ops.segment_max(jnp.concatenate([d, d]), seg, n + 1)[:n]
        return r[:, :2], r[:, 2], xi[:, 0], jnp.maximum(dmax, 0.0) / R

    return full, half, pairs


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=7500)
    ap.add_argument("--settle", type=int, default=50000, help="steps from the lattice to the timed bed")
    ap.add_argument("--loop", type=int, default=200, help="calls per timing")
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--devices", type=int, default=1, help="also the rows split over this many CPU devices")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default=str(OUT))
    a = ap.parse_args(argv)
    if a.quick:
        a.n, a.settle, a.loop, a.rounds = 300, 3000, 20, 1
    if a.devices < 1 or a.n % a.devices:
        ap.error(f"--devices {a.devices}: allowed a whole number >= 1 that divides the {a.n} discs")
    import silojax

    silojax.configure(cpu_devices=a.devices if a.devices > 1 else None)
    import jax
    import jax.numpy as jnp

    out = Path(a.out)
    scene, params, st = settled_bed(a.n, a.settle, out / "beds" / f"pairs_bed_{a.n}_{a.settle}.npz")
    n, k = st.contacts.idx.shape
    q, u = st.particles.integ.q, st.particles.integ.u
    idx, hist = np.asarray(st.contacts.idx), np.asarray(st.contacts.hist_pp)
    lay = layouts(idx, hist, np.asarray(q[:, :2]))
    full, half, pairs = pair_functions(scene, params, st)
    with_table = lambda t, h: st.replace(contacts=st.contacts.replace(  # noqa: E731
        idx=jnp.asarray(t, st.contacts.idx.dtype), hist_pp=jnp.asarray(h, hist.dtype)))

    kf, kh = lay["fullest"], lay["half_fullest"]
    pi, pj, ph = lay["pairs"]
    cap = int(np.ceil(1.25 * len(pi)))
    pad = lambda a, f: np.concatenate([a, np.full(cap - len(a), f, a.dtype)])  # noqa: E731
    pair_args = (jnp.asarray(pad(pi, n)), jnp.asarray(pad(pj, n)), jnp.asarray(pad(ph, 0.0)))
    perm = np.random.default_rng(0).permutation(n)
    inv = np.empty(n + 1, np.int64)
    inv[perm], inv[n] = np.arange(n), n
    p = st.particles
    shuffled = st.replace(particles=p.replace(radius=p.radius[perm], mass=p.mass[perm], active=p.active[perm]),
                          contacts=st.contacts.replace(idx=jnp.asarray(inv[idx[perm]], st.contacts.idx.dtype),
                                                       hist_pp=st.contacts.hist_pp[perm]))
    # name -> (function of (q, u, state), q, u, state, slots per disc, order back to the bed's)
    run_pairs = lambda q, u, lists: pairs(q, u, *lists)  # noqa: E731  (the lists passed in, as the tables are)
    cases = {f"full, K = {k} (as carried)": (full, q, u, st, k, None),
             f"full, K = {k + 6} (6 empty slots more)": (full, q, u, with_table(*lay["fitted"](k + 6)), k + 6, None)}
    for w in sorted({kf, int(np.ceil(1.25 * kf))} - {k}):
        cases[f"full, fitted, K = {w}"] = (full, q, u, with_table(*lay["fitted"](w)), w, None)
    for w in sorted({kh, int(np.ceil(1.5 * kh))}):
        cases[f"half, K = {w}"] = (half, q, u, with_table(*lay["half"](w)), w, None)
    cases[f"pairs, P = {cap}"] = (run_pairs, q, u, pair_args, cap / n, None)
    cases[f"full, K = {k}, shuffled"] = (full, q[perm], u[perm], shuffled, k, inv[:n])
    if a.devices > 1:
        from jax.sharding import Mesh, NamedSharding, PartitionSpec

        mesh = Mesh(np.asarray(jax.devices("cpu")[:a.devices]), ("disc",))
        by_row = NamedSharding(mesh, PartitionSpec("disc", None))
        rep = jax.device_put(st, NamedSharding(mesh, PartitionSpec()))
        split = rep.replace(contacts=rep.contacts.replace(idx=jax.device_put(st.contacts.idx, by_row),
                                                          hist_pp=jax.device_put(st.contacts.hist_pp, by_row)))
        cases[f"full, K = {k}, rows over {a.devices} devices"] = (full, q, u, split, k, None)

    ref = jax.jit(full)(q, u, st)
    scale = [max(float(jnp.max(jnp.abs(r))), 1e-300) for r in (ref[0], ref[1], ref[3])]
    rows = []
    for name, (f, q0, u0, s0, slots, back) in cases.items():
        F, tau, _, ratio = jax.jit(f)(q0, u0, s0)
        if back is not None:
            F, tau, ratio = F[back], tau[back], ratio[back]
        err = max(float(jnp.max(jnp.abs(x - r))) / s for x, r, s in zip((F, tau, ratio), (ref[0], ref[1], ref[3]), scale))
        rows.append({"layout": name, "slots_per_disc": float(slots), "max_relative_difference": err})

    def looped(f):
        # the positions move by a hair each call, so that XLA cannot lift the work out of the loop
        def run(q0, u0, s0):
            def body(i, c):
                qq, acc = c
                F, tau, h, ratio = f(qq, u0, s0)
                return qq + 1e-300 * jnp.concatenate([F, tau[:, None]], 1), acc + jnp.sum(h) + jnp.sum(ratio)
            return jax.lax.fori_loop(0, a.loop, body, (q0, jnp.zeros((), q0.dtype)))
        return jax.jit(run)

    timed = [(looped(f), (q0, u0, s0)) for f, q0, u0, s0, _, _ in cases.values()]
    for g, args in timed:
        jax.block_until_ready(g(*args))
    best = [float("inf")] * len(timed)
    for _ in range(a.rounds):
        for i, (g, args) in enumerate(timed):
            t0 = time.perf_counter()
            jax.block_until_ready(g(*args))
            best[i] = min(best[i], (time.perf_counter() - t0) / a.loop)
    for r, b in zip(rows, best):
        r["ms_per_call"] = 1e3 * b
        r["relative_to_as_carried"] = best[0] / b
    meta = {"machine": platform.platform(), "date": time.strftime("%Y-%m-%d %H:%M"), "n": n, "settle_steps": a.settle,
            "neighbor_slots": k, "filled_slots_per_disc": lay["filled"] / n, "fullest_row": kf,
            "fullest_half_row": kh, "pairs": len(pi), "loop": a.loop, "rounds": a.rounds,
            "threads": "as XLA chooses (both cores here)", "cpu_devices": len(jax.devices("cpu"))}
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench_pairs.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    md = [f"# Pair terms by layout: {n} discs, {a.settle} steps after release, float64",
          "", f"{meta['date']}, {meta['machine']}; jax-md's table K = {k}, {meta['filled_slots_per_disc']:.2f} filled "
          f"slots per disc, fullest row {kf}, fullest half row {kh}, {len(pi)} pairs. Best of {a.rounds} rounds of "
          f"{a.loop} calls.", "",
          "| layout | slots per disc | ms per call | speed-up over the table as carried | max relative difference |",
          "|---|---|---|---|---|"]
    md += [f"| {r['layout']} | {r['slots_per_disc']:.2f} | {r['ms_per_call']:.3f} | {r['relative_to_as_carried']:.2f}× | "
           f"{r['max_relative_difference']:.1e} |" for r in rows]
    (out / "bench_pairs.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))
    print(f"wrote {out / 'bench_pairs.md'} and .json")
    return rows


if __name__ == "__main__":
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    main()
