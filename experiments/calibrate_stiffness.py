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
    _, (obs, diag) = cal.forward_fn(prob)(theta_star)  # the compile the fit and checks share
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
# The memory section only reads the compiled program's buffer plan, which XLA makes before
# LLVM: compiled at LLVM -O0 with the classic emitters, its temporaries equal the default
# compile's to 1e-5 (measured: 15.2211 / 15.2213 MiB, 360.7467 / 360.7470 MiB at 1,000 steps)
# and it compiles about 2.5x quicker (6.6 -> 2.9 s, 7.3 -> 2.4 s). It is never run. Both are
# XLA debug options of the pinned jaxlib (0.10.2); a jaxlib without them refuses the compile.
PLAN_ONLY = {"xla_backend_optimization_level": 0, "xla_cpu_use_fusion_emitters": False}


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
            comp = g.lower(jnp.asarray(p.theta0), p.params, p.state).compile(PLAN_ONLY)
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
            if groups == TIED and np.ndim(s):
                continue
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


def identifiability(make, window, start, factors):
    """The loss over (pair k_n / k*, wall k_n / k*) on the settled bin's window, target at k*."""
    prob = twin(problem(make, SEPARATE, window, start), [math.log(KN_PP), math.log(KN_PW)])
    f = cal.loss_fn(prob)
    L = [[float(f(jnp.asarray([math.log(KN_PP * a), math.log(KN_PW * b)]))) for b in factors] for a in factors]
    return {"factors": list(map(float, factors)), "loss": L}


def identifiability_figure(out: Path, ident):
    from silojax.plot import pyplot

    plt, _, _ = pyplot()
    f = np.asarray(ident["factors"])
    L = np.log10(np.maximum(np.asarray(ident["loss"]), 1e-12))
    fig, ax = plt.subplots(figsize=(5.8, 4.8))
    cs = ax.contourf(f, f, L.T, levels=20, cmap="viridis")
    fig.colorbar(cs, ax=ax, label="log10 loss")
    ax.plot([1], [1], "w*", ms=12)
    ax.set(xscale="log", yscale="log", xlabel="pair k_n / k_n*", ylabel="wall k_n / k_n*",
           title="loss over pair and wall stiffness (settled bin)")
    fig.tight_layout()
    fig.savefig(out / "identifiability.png", dpi=120)
    plt.close(fig)


# --------------------------------------------------------------------------- 4b: a filling silo
def fill_scene(count: int, width: float, height: float, rate: float, t_end: float, every: float) -> dict:
    """A small silo (45° hopper, gate closed) filled through a band at the top (``fast``
    stiffness, e = 0.3), as ``silojax/scenes/silo-fill-small.toml``."""
    law = lambda kn, kt, mu: {"kn": kn, "kt": kt, "friction": mu, "restitution": 0.3}  # noqa: E731
    return {
        "scene": {"name": "calibration-fill", "t_end": t_end, "dt": "auto"},
        "contact": law(KN_PP, 2.5740e3, 0.33), "wall_contact": law(KN_PW, 4.5314e3, 0.35),
        "silo": {"width": width, "height": height, "angle": 45.0, "outlet": 0.2 * width},
        "inlet": {"rate": rate, "lower": [0.0, 0.8 * height], "upper": [width, height], "count": count,
                  "radius": [0.003, 0.00375], "fraction": [0.4667, 0.5333], "density": 1033.0},
        "output": {"every": every},
    }


def silo_twin(label: str, make, obs: dict, window, check_windows, starts, steps, landscape=None,
              rel_steps=(1e-2, 1e-5)) -> dict:
    """Tied k_n on a silo's walls (``obs``: observable keywords): the gradient against central
    differences on ``check_windows`` (name -> (window, start)), the loss along k_n at
    ``landscape`` × k* (optional), and twin fits from ``starts`` × k* on ``window``, truncated
    at its start."""
    rows, fits, twins_ = [], [], {}
    bounds = {"contact.kn": [KN_PP / 20, KN_PP * 5]}

    def twin_on(win, start):  # a check window that is also the fit's: one prepared bed, one target
        key = (tuple(win), start)
        if key not in twins_:
            p = cal.build_problem(make, groups=TIED, window=win, start=start, bounds=bounds, **obs)
            twins_[key] = twin(p, [math.log(KN_PP)])
        return twins_[key]
    for name, (win, start) in check_windows.items():
        t0 = time.perf_counter()
        prob = twin_on(win, start).replace(theta0=np.asarray([math.log(0.7 * KN_PP)]))
        for r in cal.gradient_check(prob, rel_steps=rel_steps):
            rows.append(dict(r, case=name, horizon=win[1] - (start or 0.0), seeds=1))
        print(f"  {label} honesty {name}: {time.perf_counter() - t0:.1f} s "
              + ", ".join(f"h={r['h']:g} {r['rel_error']:.2e}" for r in rows[-len(rel_steps):]))
    prob = twin_on(window, window[0])
    out = {"honesty": rows, "fits": fits, "window": list(window)}
    if landscape is not None:
        f = cal.loss_fn(prob)
        out["landscape"] = {float(a): float(f(jnp.asarray([math.log(a * KN_PP)]))) for a in landscape}
    for st in starts:
        res = cal.fit(prob.replace(theta0=np.asarray([math.log(st * KN_PP)])), steps=steps, progress=False)
        e = res.values["contact.kn"] / KN_PP - 1
        fits.append({"start": st, "fitted": res.values, "error": e, "iterations": len(res.history) - 1,
                     "start_loss": res.history[0]["loss"],
                     "wall_time_s": res.wall_time_s, "loss": res.loss, "reason": res.reason})
        print(f"  {label} twin from {st}×: k_n {res.values['contact.kn']:.5g} ({100 * e:+.2f} %), "
              f"{len(res.history) - 1} iterations, {res.wall_time_s:.1f} s")
    return out


def fill_twin(raw: dict, window, starts, steps, check_windows, rel_steps=(1e-2, 1e-5)):
    """Hopper walls and gate (``cd-profile``) of a filling silo: the gradient through the whole
    fill and through a truncated window, and twin fits (``silo_twin``)."""
    make = cal.scene_factory(raw, Path("."), source="calibration fill")
    out = silo_twin("fill", make, {"observable": "cd-profile"}, window, check_windows, starts, steps,
                    rel_steps=rel_steps)
    return dict(out, count=raw["inlet"]["count"])


# --------------------------------------------------------------------------- 4c: a discharge
def discharge_twin(n: int, window, checks, starts, steps):
    """Hopper-wall pressure of a discharge (``thesis-discharge``, ``fast``, 45°, varied, the
    bed settled with k*): the gradient through the discharge from the gate's opening and
    through truncated windows against central differences, and twin fits on ``window``."""
    opts = {"angle": 45.0, "mode": "varied", "outlet": 0.06, "n": n, "variant": "fast",
            "t_end": window[1] + 0.05, "bed_cache": "results/calibrate_stiffness/beds"}
    make = cal.preset_factory("thesis-discharge", opts, every=0.01)
    obs = {"observable": "walls", "walls": ["left hopper", "right hopper"]}
    out = silo_twin("discharge", make, obs, window, checks, starts, steps, landscape=np.geomspace(1 / 3, 3, 7))
    return dict(out, n=n)


# --------------------------------------------------------------------------- 5: ALE
def air_twin(n_steps: int, starts=(0.7, 1.4), steps: int = 20):
    """Twin fits through the ALE air–particle step: the mean hopper-wall air pressure after each
    of ``n_steps`` steps (one mesh, no remesh), target at the default inflow speed and wall-
    repulsion stiffness; fit each from ``starts`` × its true value, the other held. A disc
    starts inside the left hopper wall's repulsion range, so the stiffness acts at once."""
    from silojax.fluid import coupled
    from silojax.fluid.scene import near_wall

    prob, prm0, s0 = near_wall()
    dom = prob.domain
    true = {"inflow": prm0.inflow, "stiffness_pw": prm0.stiffness_pw}

    def curve(name, theta):
        prm = prm0.replace(**{name: jnp.exp(theta[0])})
        s = s0.replace(v=s0.v * jnp.exp(theta[0]) / prm0.inflow) if name == "inflow" else s0

        def body(s, _):
            s1, ok, q = coupled.step(prob, prm, s)
            return s1, (coupled.mean_wall_pressure(prob.domain, s1.nodes, s1.p), ok)
        _, (pm, ok) = jax.lax.scan(body, s, None, length=n_steps)
        return pm, jnp.all(ok)

    rows = []
    for name in ("inflow", "stiffness_pw"):
        th_star = jnp.asarray([math.log(true[name])])
        target, ok = jax.jit(lambda th: curve(name, th))(th_star)
        assert bool(ok), "a step was refused (remesh needed): shorten the window"

        def lossf(th, name=name, target=target):
            pm, ok = curve(name, th)
            return jnp.sum((pm - target) ** 2) / jnp.sum(target ** 2), pm
        vg = jax.jit(jax.value_and_grad(lossf, has_aux=True))
        f = jax.jit(lambda th: lossf(th)[0])
        g_ad = float(vg(th_star + math.log(0.8))[1][0])
        h = 1e-2
        g_fd = (float(f(th_star + math.log(0.8) + h)) - float(f(th_star + math.log(0.8) - h))) / (2 * h)
        t0 = time.perf_counter()
        jax.block_until_ready(f(th_star))
        t_fwd = time.perf_counter() - t0
        for st in starts:
            out = cal.minimise(vg, th_star + math.log(st), th_star + math.log(0.1), th_star + math.log(10.0),
                               values=lambda th, name=name: {name: float(np.exp(th[0]))}, steps=steps,
                               learning_rate=0.1, progress=False)
            fitted = out["values"][name]
            it_time = out["wall_time_s"] / max(len(out["history"]), 1)
            rows.append({"parameter": name, "true": true[name], "start": st * true[name], "fitted": fitted,
                         "error": fitted / true[name] - 1, "iterations": len(out["history"]) - 1,
                         "loss": [h_["loss"] for h_ in out["history"]], "wall_time_s": out["wall_time_s"],
                         "cost_per_iteration_over_forward": it_time / t_fwd, "gradient_autodiff": g_ad,
                         "gradient_central": g_fd, "gradient_rel_error": abs(g_ad - g_fd) / max(abs(g_fd), 1e-300),
                         "steps": n_steps, "triangles": int(len(dom.triangles)) if hasattr(dom, "triangles") else None})
            print(f"  air twin {name} from {st}×: {fitted:.5g} (true {true[name]:.5g}, {100 * rows[-1]['error']:+.2f} %), "
                  f"{rows[-1]['iterations']} iterations, {out['wall_time_s']:.1f} s; gradient {g_ad:.4g} vs "
                  f"central {g_fd:.4g}")
    return rows


# --------------------------------------------------------------------------- report
def figures(out: Path, hon, land, factors, tw):
    from silojax.plot import pyplot

    plt, _, _ = pyplot()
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
               title="gradient of the loss against central differences, "
               + ("one packing" if sd == 1 else f"mean of {sd} packings"))
        ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(out / "honesty.png", dpi=120)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    f = np.asarray(factors)
    away = np.abs(np.log(f)) > 1e-9  # k* itself is the target: its loss is 0 to round-off
    for name, L in land.items():
        ax.loglog(f[away], np.asarray(L)[away], ".-", label=name)
    ax.axvline(1.0, color="k", lw=0.8)
    ax.set(xlabel="k_n / k_n* (pair and wall tied)", ylabel="loss",
           title="loss along log k_n (target at k_n*, where it is 0)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "landscape.png", dpi=120)
    plt.close(fig)
    fig, axs = plt.subplots(1, 2, figsize=(12, 4.2))
    for r in tw:
        lab = f"{r['groups']} from {'/'.join(f'{s:g}' for s in r['start'])} k*"
        axs[0].semilogy(np.maximum(r["loss"], 1e-30), ".-", label=lab)
    axs[0].set(xlabel="iteration", ylabel="loss", title="twin fits: loss")
    if tw:
        axs[0].legend(fontsize=7)
    else:  # the bin part alone (the tests' quick run): say so rather than draw empty axes
        for ax in axs:
            ax.text(0.5, 0.5, "no twin fits in this run (--parts twins)", ha="center", va="center",
                    transform=ax.transAxes)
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
    c = summary["cost"] or {"steps": 0, "forward_s": math.nan, "gradient_s": math.nan, "ratio": math.nan,
                            "gradient_no_checkpoint_s": math.nan, "ratio_no_checkpoint": math.nan}
    lines += ["", f"Cost over {c['steps']} steps: forward {c['forward_s']:.3g} s; value and gradient "
              f"{c['gradient_s']:.3g} s ({c['ratio']:.2f}× a forward run) with a checkpoint per sample, "
              f"{c['gradient_no_checkpoint_s']:.3g} s ({c['ratio_no_checkpoint']:.2f}×) without.", "", "## Twin fits", "",
              "| k_n | start (× k*) | pair k_n | wall k_n | error pair | error wall | iterations | wall time (s) |",
              "|---|---|---|---|---|---|---|---|"]
    for r in summary.get("twins", []):
        lines.append(f"| {r['groups']} | {'/'.join(f'{s:g}' for s in r['start'])} | {r['fitted']['contact.kn']:.5g} | "
                     f"{r['fitted']['wall_contact.kn']:.5g} | {100 * r['error']['contact.kn']:+.2f} % | "
                     f"{100 * r['error']['wall_contact.kn']:+.2f} % | {r['iterations']} | {r['wall_time_s']:.1f} |")
    fl = summary.get("fill")
    if fl:
        lines += ["", f"## A filling silo ({fl['count']} discs, hopper walls and gate, cd-profile)", "",
                  "| case | h (log k) | autodiff | central | rel. error |", "|---|---|---|---|---|"]
        lines += [f"| {r['case']} | {r['h']:g} | {r['autodiff']:.5g} | {r['central']:.5g} | {r['rel_error']:.2e} |"
                  for r in fl["honesty"]]
        lines += ["", f"Twin fits, window {fl['window']} s (truncated at its start):", "",
                  "| start (× k*) | fitted k_n | error | iterations | wall time (s) |", "|---|---|---|---|---|"]
        lines += [f"| {r['start']:g} | {r['fitted']['contact.kn']:.5g} | {100 * r['error']:+.2f} % | "
                  f"{r['iterations']} | {r['wall_time_s']:.1f} |" for r in fl["fits"]]
    dc = summary.get("discharge")
    if dc:
        lines += ["", f"## A discharge ({dc['n']} discs, 45°, fast, varied; hopper walls)", "",
                  "| case | h (log k) | autodiff | central | rel. error |", "|---|---|---|---|---|"]
        lines += [f"| {r['case']} | {r['h']:g} | {r['autodiff']:.5g} | {r['central']:.5g} | {r['rel_error']:.2e} |"
                  for r in dc["honesty"]]
        lines += ["", "Loss along k_n / k* on the window: " + ", ".join(f"{k:.2f}: {v:.3g}" for k, v in
                                                                      dc["landscape"].items()), "",
                  f"Twin fits, window {dc['window']} s (truncated at its start):", "",
                  "| start (× k*) | fitted k_n | error | iterations | wall time (s) |", "|---|---|---|---|---|"]
        lines += [f"| {r['start']:g} | {r['fitted']['contact.kn']:.5g} | {100 * r['error']:+.2f} % | "
                  f"{r['iterations']} | {r['wall_time_s']:.1f} |" for r in dc["fits"]]
    lines += ["", "## Twin fits through the ALE air step (mean hopper-wall air pressure per step)", "",
              "| parameter | true | start | fitted | error | iterations | s per iteration / forward | "
              "gradient (autodiff / central, h = 1e-2) |", "|---|---|---|---|---|---|---|---|"]
    for r in summary.get("air", []):
        lines.append(f"| {r['parameter']} | {r['true']:.5g} | {r['start']:.5g} | {r['fitted']:.5g} | "
                     f"{100 * r['error']:+.2f} % | {r['iterations']} | {r['cost_per_iteration_over_forward']:.2f} | "
                     f"{r['gradient_autodiff']:.4g} / {r['gradient_central']:.4g} |")
    return "\n".join(lines) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a 40-disc bin, few windows (about a minute)")
    ap.add_argument("--out", default=None)
    ap.add_argument("--parts", default="bin,twins,ident,fill,air",
                    help="comma list of bin (sections 1-3 on the bin: honesty, landscape, memory and cost), "
                         "twins (section 4: twin fits on the bin), ident (the loss over pair and wall k_n), "
                         "fill (a filling silo), discharge (full-size silo, few discs), air (the ALE step); "
                         "parts not run keep their results from an earlier summary.json")
    a = ap.parse_args(argv)
    parts = set(a.parts.split(","))
    mode = "quick" if a.quick else "full"
    out = Path(a.out or f"results/calibrate_stiffness/{mode}")
    out.mkdir(parents=True, exist_ok=True)
    old = json.loads((out / "summary.json").read_text()) if (out / "summary.json").exists() else {}
    t_all = time.perf_counter()
    touch = 0.004  # s: the lowest discs reach the floor (the release windows start there)
    if a.quick:
        count, width, every, settle, t_end = 40, 0.04, 0.0005, 0.15, 0.3
        # the release window's rollout starts at touch: no disc touches anything before, so that
        # state does not depend on k, and its program (60 samples) is the settled 30 ms one's
        cases = {"release 30 ms": ((touch, touch + 0.03), touch, (1,)),
                 "settled 3 ms": ((settle, settle + 0.003), settle, (1,)),
                 "settled 30 ms": ((settle, settle + 0.03), settle, (1, 2))}
        steps, factors = (1e-2, 1e-5), np.geomspace(1 / 3, 3, 3)
        lengths, twin_starts, fit_steps = (1000, 10000), (3.0,), 30
        # at 0.3 s, 20 discs are still raining in and a 20 ms window already holds too many
        # contact events for its gradient (measured: 100 % off, a fit 44 % off); by 0.5 s
        # 30 discs have landed. How fragile this is: a build whose arithmetic differed only in
        # the last bit (an extra, all-false mask in the wall contact) gave 0.72 here, and at
        # 0.9 s, with the bed at rest, the gradient held (2.7e-8) but the fit from 2x went to
        # +242 % in this build; chaos moves contact events into or out of the window. Again on
        # 2026-12-18, when the pair sums changed order (slot-major): the gradient through a
        # 20 ms window from 0.48 / 0.50 / 0.52 / 0.56 s was 2.2e-4 / 1e-3 / 1.0e-2 / - off
        # before and 9.2e-4 / 1.30 / 9.4e-5 / 3.1e-5 after, and the fit from 2x came to
        # -0.3 % / +0.3 % / +94 % / - before and +41 % / +121 % / +159 % / +217 % after. At 30
        # discs the loss along k_n over one window is a chaotic landscape; the quick run
        # checks the gradient at 0.48 s and reports its fit (the full run's fits are the claim).
        fill = fill_scene(30, 0.1, 0.2, 30.0, 0.6, 0.01)
        fill_win, fill_checks = (0.48, 0.5), {"fill, whole 0.50 s": ((0.48, 0.5), None),
                                              "fill, truncated 20 ms": ((0.48, 0.5), 0.48)}
    else:
        count, width, every, settle, t_end = 300, 0.1, 0.0005, 0.3, 0.6
        H = (0.001, 0.003, 0.01, 0.03, 0.1)
        ens = lambda h: (1, 4) if h in (0.01, 0.1) else (1,)  # noqa: E731
        cases = {**{f"release {1e3 * h:g} ms": ((touch, touch + h), None, ens(h)) for h in H},
                 **{f"settled {1e3 * h:g} ms": ((settle, settle + h), settle, ens(h)) for h in H}}
        steps, factors = (1e-1, 1e-2, 1e-3, 1e-4, 1e-5), np.geomspace(1 / 3, 3, 13)
        lengths, twin_starts, fit_steps = (1000, 10000, 100000), (0.3, 3.0), 30
        fill = fill_scene(300, 0.2, 0.4, 100.0, 2.0, 0.01)
        fill_win, fill_checks = (1.5, 1.52), {"fill, whole 1.52 s": ((1.5, 1.52), None),
                                              "fill, truncated 20 ms": ((1.5, 1.52), 1.5),
                                              "fill, truncated 100 ms": ((1.5, 1.6), 1.5)}
    summary = dict(old, mode=mode, count=count, every=every)
    if "bin" in parts:
        make = cal.scene_factory(scene(count, width, every, t_end), Path("."), source="calibration bin")
        print(f"{mode}: {count} discs; gradient honesty")
        hon = honesty(make, cases, steps)
        print("landscape")
        lcases = {k: v for k, v in cases.items() if k.endswith(("30 ms", "100 ms", " 3 ms"))}
        land = landscape(make, lcases, factors)
        print("memory and cost")
        mem = memory(make, settle, lengths)
        win_fit = (settle, settle + 0.01)
        cst = None
        if not a.quick:  # timings are for the full run; the quick one is for the tests
            cst = cost(problem(make, TIED, win_fit, settle))
            print(f"  forward {cst['forward_s']:.3g} s, gradient {cst['gradient_s']:.3g} s ({cst['ratio']:.2f}×), "
                  f"without checkpoint {cst['gradient_no_checkpoint_s']:.3g} s ({cst['ratio_no_checkpoint']:.2f}×)")
        summary.update(dt=problem(make, TIED, win_fit, settle).scene.dt, honesty=hon,
                       landscape={"factors": list(map(float, factors)), "loss": land}, memory=mem, cost=cst)
    if "twins" in parts:
        print("twin fits on the settled bin")
        make = cal.scene_factory(scene(count, width, every, t_end), Path("."), source="calibration bin")
        starts = list(twin_starts) + ([(0.3, 3.0), (3.0, 0.3)] if not a.quick else [])
        summary["twins"] = twins(make, (settle, settle + 0.01), settle, starts, fit_steps, 0.1)
    if "ident" in parts:
        print("identifiability of pair and wall k_n")
        make = cal.scene_factory(scene(count, width, every, t_end), Path("."), source="calibration bin")
        summary["identifiability"] = identifiability(make, (settle, settle + 0.01), settle,
                                                     np.geomspace(1 / 3, 3, 5 if a.quick else 11))
        identifiability_figure(out, summary["identifiability"])
    if "fill" in parts:
        print("a filling silo")
        # quick: the small step only (the test's; the larger one costs two more 0.5 s fills)
        summary["fill"] = fill_twin(fill, fill_win, (0.5, 2.0) if not a.quick else (2.0,), 20, fill_checks,
                                    rel_steps=(1e-2, 1e-5) if not a.quick else (1e-5,))
    if "discharge" in parts:
        print("a discharge")
        dn, dwin = (150, (0.2, 0.24)) if a.quick else (600, (0.4, 0.44))
        summary["discharge"] = discharge_twin(
            dn, dwin, {f"discharge, whole {dwin[1]:g} s": (dwin, None),
                       f"discharge, truncated {1e3 * (dwin[1] - dwin[0]):g} ms": (dwin, dwin[0])},
            (0.5, 2.0), 20)
    if "air" in parts:
        print("twin fits through the ALE air step")
        summary["air"] = air_twin(4 if a.quick else 8, starts=(0.7,) if a.quick else (0.5, 2.0),
                                  steps=15 if a.quick else 25)
    summary["wall_time_s"] = time.perf_counter() - t_all
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    if "honesty" in summary:
        (out / "summary.md").write_text(markdown(summary))
        figures(out, summary["honesty"], summary["landscape"]["loss"], summary["landscape"]["factors"],
                summary.get("twins", []))
    print(f"wrote {out}/summary.json, summary.md, honesty.png, landscape.png, twin.png "
          f"({summary['wall_time_s']:.0f} s)")
    return summary


if __name__ == "__main__":
    import silojax

    silojax.configure()
    main()
