"""Calibration by gradients: when can a gradient of wall pressure be trusted, and does a fit
recover a known stiffness? (``silojax.calibrate``)

1. Gradient honesty. jax.grad of the loss against central differences of the same loss at
   steps h = 1e-1 … 1e-5 in log k, for windows of growing length on a bin of discs released
   from a lattice onto its floor ("release", the bed forming) and on the same bin once
   settled ("settled"), on one packing and as the mean over an ensemble of packings.
2. The loss landscape along log k for those windows.
3. Memory of the reverse pass against rollout length, with and without ``jax.checkpoint``
   per sample (XLA's compiled temporary buffers), and the cost of a gradient against a
   forward run.
4. Twin experiments: targets made by silojax at k*, fits started from 0.3 k* and 3 k*: k_n
   tied (pair and wall together, at the scene's ratio) and pair and wall separately.

    python experiments/calibrate_stiffness.py [--quick] [--out DIR]

Writes summary.json, summary.md, honesty.png, landscape.png and twin.png under
results/calibrate_stiffness/{quick,full}/ and prints where.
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

from silojax import calibrate as cal

KN_PP, KN_PW = 2.8322e3, 5.6645e3  # Table 4.1 softened 10× (the `fast` variant's stiffness)
TIED = (("contact.kn", "wall_contact.kn"),)
SEPARATE = (("contact.kn",), ("wall_contact.kn",))


def scene(count: int, width: float, every: float, t_end: float) -> dict:
    """A bin of ``count`` discs (Table 4.1's two sizes) on a lattice resting just above the floor."""
    h = 3.0 * count * (0.0075 * 1.02) ** 2 / width + 0.05
    law = lambda kn, kt, mu: {"kn": kn, "kt": kt, "friction": mu, "restitution": 0.5}  # noqa: E731
    return {
        "scene": {"name": "calibration-bin", "t_end": t_end, "dt": "auto", "thickness": 0.0075},
        "contact": law(KN_PP, 2.5740e3, 0.33), "wall_contact": law(KN_PW, 4.5314e3, 0.35),
        "walls": [{"name": "left", "start": [0.0, h], "end": [0.0, 0.0], "segments": 2},
                  {"name": "floor", "start": [0.0, 0.0], "end": [width, 0.0], "segments": 4},
                  {"name": "right", "start": [width, 0.0], "end": [width, h], "segments": 2}],
        "particle_blocks": [{"lower": [0.0, 0.0], "upper": [width, h], "radius": [0.003, 0.00375],
                             "fraction": [0.4667, 0.5333], "density": 1033.0, "count": count, "seed": 1}],
        "output": {"every": every},
    }


def cached(make, start=None):
    """``make`` with its set-ups kept (and advanced to ``start`` once, by ``cal.prepare``)."""
    memo = {}

    def get(seed, dt):
        if (seed, dt) not in memo:
            s = make(seed, dt)
            memo[seed, dt] = cal.prepare(s, start) if start is not None else s
        return memo[seed, dt]
    return get


def problem(make, groups, window, start, seeds=1, observable="walls"):
    """``start``: a ``cached(make, start)`` factory stands for the prepared bed (None here)."""
    if start is not None:
        make = _PREPARED.setdefault((id(make), start), cached(make, start))
    return cal.build_problem(make, seeds=seeds, groups=groups, observable=observable, window=window,
                             bounds={"contact.kn": [KN_PP / 20, KN_PP * 5]} if groups == TIED else
                             {"contact.kn": [KN_PP / 20, KN_PP * 5], "wall_contact.kn": [KN_PW / 20, KN_PW * 5]})


_PREPARED: dict = {}


def twin(prob, theta_star):
    obs, _, diag = jax.jit(lambda th: cal.simulate(prob, th))(jnp.asarray(theta_star))
    assert int(diag["fail_code"]) == 0
    return cal.with_target(prob, obs)


# --------------------------------------------------------------------------- 1, 2
def honesty(make, cases, steps, at=0.7):
    """``cases``: name -> (window, start, [packings, ...])."""
    rows = []
    for name, (window, start, seeds_list) in cases.items():
        for seeds in seeds_list:
            t0 = time.perf_counter()
            prob = twin(problem(make, TIED, window, start, seeds), [math.log(KN_PP)])
            prob = prob.replace(theta0=prob.theta0 + math.log(at))
            for r in cal.gradient_check(prob, rel_steps=steps):
                rows.append(dict(r, case=name, horizon=window[1] - window[0], seeds=seeds))
            print(f"  honesty {name} seeds={seeds}: {time.perf_counter() - t0:.1f} s")
    return rows


def landscape(make, cases, factors, seeds=1):
    out = {}
    for name, (window, start, _) in cases.items():
        prob = twin(problem(make, TIED, window, start, seeds), [math.log(KN_PP)])
        f = cal.loss_fn(prob)
        out[name] = [float(f(jnp.asarray([math.log(KN_PP * a)]))) for a in factors]
    return out


# --------------------------------------------------------------------------- 3
def memory(make, window_start, lengths):
    """Compiled temporary bytes of value_and_grad for rollouts of ``lengths`` steps."""
    rows = []
    base = problem(make, TIED, (window_start, window_start + 0.002), window_start)
    dt = base.scene.dt
    for n in lengths:
        sps = base.steps_per_sample
        n_samples = max(1, round(n / sps))
        times = float(base.sample_times[0] - sps * dt) + sps * dt * np.arange(1, n_samples + 1)
        obs = cal.Observable("bin-mean", tuple(range(n_samples)), np.eye(base.scene.n_bins),
                             tuple(str(i) for i in range(base.scene.n_bins)), 1, True)
        for ck in (True, False):
            p = base.replace(n_samples=n_samples, sample_times=times, observable=obs,
                             target=np.ones(base.scene.n_bins), weights=np.ones(base.scene.n_bins), checkpoint=ck)
            g = jax.jit(jax.value_and_grad(lambda th, pr, st, p=p: cal.loss(p, th, pr, st)[0]))
            comp = g.lower(jnp.asarray(p.theta0), p.params, p.state).compile()
            mem = comp.memory_analysis()
            rows.append({"steps": n_samples * sps, "checkpoint": ck,
                         "temp_MiB": mem.temp_size_in_bytes / 2**20})
            print(f"  memory {n_samples * sps} steps, checkpoint={ck}: {rows[-1]['temp_MiB']:.1f} MiB")
    return rows


def cost(prob, repeats=3):
    """Wall time of a forward loss and of value_and_grad with and without checkpointing
    (best of ``repeats``), s."""
    f = cal.loss_fn(prob)
    th = jnp.asarray(prob.theta0)
    jax.block_until_ready(f(th))
    tf = min(_timed(lambda: f(th)) for _ in range(repeats))
    out = {"forward_s": tf, "steps": prob.n_samples * prob.steps_per_sample}
    for ck in (True, False):
        vg = cal.value_and_grad_fn(prob.replace(checkpoint=ck))
        jax.block_until_ready(vg(th))
        tg = min(_timed(lambda: vg(th)) for _ in range(repeats))
        key = "gradient_s" if ck else "gradient_no_checkpoint_s"
        out[key], out["ratio" if ck else "ratio_no_checkpoint"] = tg, tg / tf
    return out


def _timed(fn):
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    return time.perf_counter() - t0


# --------------------------------------------------------------------------- 4
def twins(make, window, start, starts, steps, lr):
    rows = []
    for groups, label in ((TIED, "tied"), (SEPARATE, "separate")):
        for s in starts:
            prob = problem(make, groups, window, start)
            star = prob.theta0.copy()
            prob = twin(prob, star)
            prob = prob.replace(theta0=star + np.log(np.broadcast_to(s, star.shape)))
            res = cal.fit(prob, steps=steps, learning_rate=lr, progress=False)
            truth = {"contact.kn": KN_PP, "wall_contact.kn": KN_PW}
            err = {n: res.values[n] / truth[n] - 1 for n in truth}
            rows.append({"groups": label, "start": list(np.broadcast_to(s, star.shape).astype(float)),
                         "initial": res.initial, "fitted": res.values, "error": err,
                         "iterations": len(res.history) - 1, "converged": res.converged, "reason": res.reason,
                         "wall_time_s": res.wall_time_s, "loss": res.loss})
            print(f"  twin {label} from {s}: {res.values} ({len(res.history) - 1} iterations, "
                  f"{res.wall_time_s:.1f} s), errors " + ", ".join(f"{n} {100 * e:+.2f} %" for n, e in err.items()))
    return rows


# --------------------------------------------------------------------------- report
def figures(out: Path, hon, land, factors, tw):
    from silojax.plot import _mpl

    plt, _, _ = _mpl()
    cases = sorted({r["case"] for r in hon}, key=lambda c: [r["case"] for r in hon].index(c))
    seeds = sorted({r["seeds"] for r in hon})
    hs = sorted({r["h"] for r in hon}, reverse=True)
    fig, axs = plt.subplots(1, len(seeds), figsize=(6.5 * len(seeds), 4.5), squeeze=False)
    for ax, sd in zip(axs[0], seeds):
        for kind, mk in (("release", "o-"), ("settled", "s--")):
            for h, c in zip(hs, plt.cm.viridis(np.linspace(0, 0.9, len(hs)))):
                sel = [r for r in hon if r["seeds"] == sd and r["h"] == h and r["case"].startswith(kind)]
                if sel:
                    ax.loglog([r["horizon"] for r in sel], [max(r["rel_error"], 1e-16) for r in sel], mk, color=c,
                              label=f"{kind}, h = {h:g}")
        ax.axhline(0.05, color="grey", lw=0.8, ls=":")
        ax.set(xlabel="window length (s)", ylabel="|autodiff − central| / |central|",
               title=f"gradient of the loss against central differences, {'one packing' if sd == 1 else f'mean of {sd} packings'}")
        ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(out / "honesty.png", dpi=120)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    for name, L in land.items():
        ax.loglog(factors, np.maximum(L, 1e-30), ".-", label=name)
    ax.axvline(1.0, color="k", lw=0.8)
    ax.set(xlabel="k_n / k_n* (pair and wall tied)", ylabel="loss", title="loss along log k_n (target at k_n*)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "landscape.png", dpi=120)
    plt.close(fig)
    fig, axs = plt.subplots(1, 2, figsize=(12, 4.2))
    for r in tw:
        lab = f"{r['groups']} from {'/'.join(f'{s:g}' for s in r['start'])} k*"
        axs[0].semilogy(np.maximum(r["loss"], 1e-30), ".-", label=lab)
    axs[0].set(xlabel="iteration", ylabel="loss", title="twin fits: loss")
    axs[0].legend(fontsize=7)
    names = ["contact.kn", "wall_contact.kn"]
    x = np.arange(len(tw))
    for j, n in enumerate(names):
        axs[1].bar(x + 0.2 * (2 * j - 1), [100 * r["error"][n] for r in tw], 0.4, label=n)
    axs[1].axhline(5, color="grey", ls=":")
    axs[1].axhline(-5, color="grey", ls=":")
    axs[1].set_xticks(x, [f"{r['groups']}\n{'/'.join(f'{s:g}' for s in r['start'])}" for r in tw], fontsize=7)
    axs[1].set(ylabel="fitted / true − 1 (%)", title="twin fits: error of the recovered k_n")
    axs[1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "twin.png", dpi=120)
    plt.close(fig)


def markdown(summary) -> str:
    lines = [f"# Calibration by gradients ({summary['mode']})", "",
             f"Bin of {summary['count']} discs, k_n* = {KN_PP:g} / {KN_PW:g} N/m (pair / wall), "
             f"e = 0.5, dt = {summary['dt']:.4g} s, samples every {summary['every']:g} s; "
             f"gradients at 0.7 k_n*.", "", "## Gradient against central differences", "",
             "| case | window (s) | packings | h (log k) | autodiff | central | rel. error |", "|---|---|---|---|---|---|---|"]
    for r in summary["honesty"]:
        lines.append(f"| {r['case']} | {r['horizon']:.4g} | {r['seeds']} | {r['h']:g} | {r['autodiff']:.5g} | "
                     f"{r['central']:.5g} | {r['rel_error']:.2e} |")
    lines += ["", "## Memory of the reverse pass", "", "| steps | checkpoint per sample | temporaries (MiB) |",
              "|---|---|---|"]
    lines += [f"| {r['steps']} | {r['checkpoint']} | {r['temp_MiB']:.1f} |" for r in summary["memory"]]
    c = summary["cost"]
    lines += ["", f"Cost over {c['steps']} steps: forward {c['forward_s']:.3g} s; value and gradient "
              f"{c['gradient_s']:.3g} s ({c['ratio']:.2f}× a forward run) with a checkpoint per sample, "
              f"{c['gradient_no_checkpoint_s']:.3g} s ({c['ratio_no_checkpoint']:.2f}×) without.", "", "## Twin fits", "",
              "| k_n | start (× k*) | pair k_n | wall k_n | error pair | error wall | iterations | wall time (s) |",
              "|---|---|---|---|---|---|---|---|"]
    for r in summary["twins"]:
        lines.append(f"| {r['groups']} | {'/'.join(f'{s:g}' for s in r['start'])} | {r['fitted']['contact.kn']:.5g} | "
                     f"{r['fitted']['wall_contact.kn']:.5g} | {100 * r['error']['contact.kn']:+.2f} % | "
                     f"{100 * r['error']['wall_contact.kn']:+.2f} % | {r['iterations']} | {r['wall_time_s']:.1f} |")
    return "\n".join(lines) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a 40-disc bin, few windows (about a minute)")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    mode = "quick" if a.quick else "full"
    out = Path(a.out or f"results/calibrate_stiffness/{mode}")
    out.mkdir(parents=True, exist_ok=True)
    t_all = time.perf_counter()
    touch = 0.004  # s: the lowest discs reach the floor (the release windows start there)
    if a.quick:
        count, width, every, settle, t_end = 40, 0.04, 0.0005, 0.15, 0.3
        cases = {"release 30 ms": ((touch, touch + 0.03), None, (1,)),
                 "settled 3 ms": ((settle, settle + 0.003), settle, (1,)),
                 "settled 30 ms": ((settle, settle + 0.03), settle, (1, 2))}
        steps, factors = (1e-2, 1e-5), np.geomspace(1 / 3, 3, 5)
        lengths, twin_starts, fit_steps = (1000, 10000), (3.0,), 30
    else:
        count, width, every, settle, t_end = 300, 0.1, 0.0005, 0.3, 0.6
        H = (0.001, 0.003, 0.01, 0.03, 0.1)
        ens = lambda h: (1, 4) if h in (0.01, 0.1) else (1,)  # noqa: E731
        cases = {**{f"release {1e3 * h:g} ms": ((touch, touch + h), None, ens(h)) for h in H},
                 **{f"settled {1e3 * h:g} ms": ((settle, settle + h), settle, ens(h)) for h in H}}
        steps, factors = (1e-1, 1e-2, 1e-3, 1e-4, 1e-5), np.geomspace(1 / 3, 3, 13)
        lengths, twin_starts, fit_steps = (1000, 10000, 100000), (0.3, 3.0), 30
    make = cal.scene_factory(scene(count, width, every, t_end), Path("."), source="calibration bin")
    print(f"{mode}: {count} discs; gradient honesty")
    hon = honesty(make, cases, steps)
    print("landscape")
    lcases = {k: v for k, v in cases.items() if k.endswith(("30 ms", "100 ms", " 3 ms"))}
    land = landscape(make, lcases, factors)
    print("memory and cost")
    mem = memory(make, settle, lengths)
    win_fit = (settle, settle + 0.01)
    cst = cost(problem(make, TIED, win_fit, settle))
    print(f"  forward {cst['forward_s']:.3g} s, gradient {cst['gradient_s']:.3g} s ({cst['ratio']:.2f}×), "
          f"without checkpoint {cst['gradient_no_checkpoint_s']:.3g} s ({cst['ratio_no_checkpoint']:.2f}×)")
    print("twin fits on the settled bin")
    starts = list(twin_starts) + ([(0.3, 3.0), (3.0, 0.3)] if not a.quick else [])
    tw = twins(make, win_fit, settle, starts, fit_steps, 0.1)
    dt = problem(make, TIED, win_fit, settle).scene.dt
    summary = {"mode": mode, "count": count, "every": every, "dt": dt, "honesty": hon,
               "landscape": {"factors": list(map(float, factors)), "loss": land}, "memory": mem, "cost": cst,
               "twins": tw, "wall_time_s": time.perf_counter() - t_all}
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    (out / "summary.md").write_text(markdown(summary))
    figures(out, hon, land, factors, tw)
    print(f"wrote {out}/summary.json, summary.md, honesty.png, landscape.png, twin.png "
          f"({summary['wall_time_s']:.0f} s)")
    return summary


if __name__ == "__main__":
    main()
