"""Calibration by gradients: fit contact parameters so that simulated wall pressures match
a target curve (a silojax results file, or a measured or digitised CSV).

The fitted parameters are θ = log p, one entry per parameter or per group of tied ones.
The loss is the squared relative L2 misfit of an observable of the wall pressure,

    L(θ) = Σ w (s(θ) − t)² / Σ w t²,       relative error = √L,

with s the simulated observable (averaged over an ensemble of packings when there is one)
and t the target's, w optional weights. The wall pressure on a sensor bin is its mean
normal force over a sample interval divided by the bin's area (length × thickness, Pa).

Observables (all over samples with t0 < t ≤ t1 of the window):

- ``bin-mean``:   time mean per sensor bin (all bins, or ``bins``);
- ``cd-profile``: the same on the bins along C→D (left hopper wall, gate, right hopper wall);
- ``segments``:   pressure against time on ``bins``, a moving average over ``smooth`` s;
- ``walls``:      length-weighted mean pressure of each named wall against time, smoothed.

What moves with a fitted stiffness. With the damping given as a restitution or damping ratio
(the scene's ``restitution =``), ζ is held and η_n = 2 ζ √(k_n m_eff) follows k_n, so the
restitution does not change; with ``damping =`` (η in N·s/m) η is held and the restitution
changes with k_n. Unless ``kt`` is fitted too, k_t follows k_n at the scene's ratio k_t/k_n.

The rollout is the DEM step itself, in ``lax.scan`` over samples; each sample is
``jax.checkpoint``-ed, so reverse mode stores one state per sample and recomputes the steps
inside it (memory ∝ samples, not steps). Neighbour rebuilds, insertions and removals are
decided in the forward pass; the gradient is that of the piecewise-smooth trajectory with
those decisions held (a rebuild changes no force, so it is exact there; an insertion time
does not move with θ). Δt is static: it is chosen stable for the stiffest corner of the
bounds, so no iterate can step an unstable set-up.
"""
from __future__ import annotations

import csv
import dataclasses
import difflib
import math
import time as _time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from numpy.typing import ArrayLike

from silojax.dem import capacity, engine, materials, rollouts, runner, sensors, stability

OBSERVABLES = ("bin-mean", "cd-profile", "segments", "walls")
OPTIMIZERS = ("adam", "lbfgs")
# name -> (Params field of the law, ContactLaw field, positive upper limit or None)
PARAMETERS = {
    "contact.kn": ("pp", "kn", None), "contact.kt": ("pp", "kt", None),
    "contact.friction": ("pp", "mu", None), "contact.restitution": ("pp", "restitution", 1.0),
    "wall_contact.kn": ("pw", "kn", None), "wall_contact.kt": ("pw", "kt", None),
    "wall_contact.friction": ("pw", "mu", None), "wall_contact.restitution": ("pw", "restitution", 1.0),
}
CD_WALLS = ("left hopper", "gate", "right hopper")


class CalibrationError(ValueError):
    """A calibration set-up that cannot run: the message names the field, value and range."""


def _suggest(name, choices) -> str:
    low = {str(c).lower(): c for c in choices}
    close = difflib.get_close_matches(str(name).lower(), list(low), n=1)
    return f" (did you mean '{low[close[0]]}'?)" if close else ""


def check_parameter(name: str) -> None:
    if name not in PARAMETERS:
        raise CalibrationError(f"parameter '{name}' cannot be fitted{_suggest(name, PARAMETERS)}; "
                               f"allowed: {', '.join(PARAMETERS)}")


# --------------------------------------------------------------------------- parameters
def law_value(law: materials.ContactLaw, field_: str) -> jax.Array:
    """The current value of a fittable quantity of a ContactLaw (restitution from ζ)."""
    if field_ == "restitution":
        z = law.damping
        return jnp.where(z >= 1.0, 0.0, jnp.exp(-z * jnp.pi / jnp.sqrt(jnp.maximum(1.0 - z * z, 1e-300))))
    return getattr(law, field_)


def set_parameters(params: Any, values: dict) -> Any:
    """``params`` with the named values (SI) put into its contact laws.

    k_t follows k_n at the law's ratio k_t/k_n unless ``*.kt`` is among ``values``; a
    restitution e sets ζ = −ln e / √(π² + ln² e), and η_n = 2ζ√(k_n m_eff) then follows k_n.
    """
    laws = {"pp": params.pp, "pw": params.pw}
    for which in ("pp", "pw"):
        law = laws[which]
        mine = {PARAMETERS[n][1]: v for n, v in values.items() if PARAMETERS[n][0] == which}
        if not mine:
            continue
        new = {}
        if "kn" in mine:
            new["kn"] = mine["kn"]
            if "kt" not in mine:
                new["kt"] = law.kt * (mine["kn"] / law.kn)
        if "kt" in mine:
            new["kt"] = mine["kt"]
        if "mu" in mine:
            new["mu"] = mine["mu"]
        if "restitution" in mine:
            new["damping"] = materials.zeta_from_restitution(mine["restitution"])
        laws[which] = law.replace(**{k: jnp.asarray(v, law.kn.dtype) for k, v in new.items()})
    return params.replace(pp=laws["pp"], pw=laws["pw"])


# --------------------------------------------------------------------------- observables
@dataclass(frozen=True)
class Observable:
    """A function of the per-sample bin pressures P [T, B] (Pa), for simulation and target.

    ``rows``: the samples inside the window; ``columns``: [B, C] weights turning bins into
    the observable's columns (a selection, or a length-weighted wall mean); ``smooth``:
    samples in the moving average (1: none); ``time_mean``: average over the window.
    """

    kind: str
    rows: tuple
    columns: np.ndarray = field(compare=False)
    labels: tuple
    smooth: int = 1
    time_mean: bool = False

    def __call__(self, P):
        X = P[np.asarray(self.rows)] @ jnp.asarray(self.columns, P.dtype)
        if self.time_mean:
            return jnp.mean(X, 0)
        if self.smooth > 1:
            c = jnp.cumsum(jnp.concatenate([jnp.zeros_like(X[:1]), X]), 0)
            X = (c[self.smooth:] - c[:-self.smooth]) / self.smooth
        return X

    def times(self, sample_times: ArrayLike) -> np.ndarray:
        """Times of the observable's rows (the window's end for a time mean), s."""
        t = np.asarray(sample_times)[np.asarray(self.rows)]
        if self.time_mean:
            return t[-1:]
        w = self.smooth
        return np.convolve(t, np.ones(w) / w, "valid") if w > 1 else t


def wall_table(config: dict, scene: Any) -> tuple[list[str], np.ndarray]:
    """(wall names, bin_wall [B]) of a set-up; unnamed walls are 'wall k'."""
    walls = config.get("walls", [])
    names = [(w.get("name") or f"wall {k}") for k, w in enumerate(walls)]
    if len(names) != scene.n_walls:
        names = [f"wall {k}" for k in range(scene.n_walls)]
    return names, np.repeat(np.arange(scene.n_walls), scene.wall_bins)


def make_observable(kind: str, sample_times: ArrayLike, window: Sequence[float], *, wall_names: list[str],
                    bin_wall: np.ndarray, bin_length: np.ndarray, bins: Iterable[int] | None = None,
                    walls: Iterable[str] | None = None, smooth: float = 0.0) -> Observable:
    """Build an observable on the sample grid ``sample_times`` (s); raises CalibrationError."""
    if kind not in OBSERVABLES:
        raise CalibrationError(f"observable = '{kind}'{_suggest(kind, OBSERVABLES)}: allowed {', '.join(OBSERVABLES)}")
    t = np.asarray(sample_times)
    t0, t1 = (float(v) for v in window)
    if not t1 > t0:
        raise CalibrationError(f"window = [{t0}, {t1}]: the end must be after the start")
    eps = 1e-9 * max(1.0, abs(t1))
    rows = np.flatnonzero((t > t0 + eps) & (t <= t1 + eps))
    if not len(rows):
        raise CalibrationError(f"window = [{t0}, {t1}] s holds no sample of the run "
                               f"(samples every {t[1] - t[0] if len(t) > 1 else float('nan'):.4g} s "
                               f"from {t[0]:.4g} to {t[-1]:.4g} s)")
    B = len(bin_wall)
    if kind in ("bin-mean", "segments", "cd-profile"):
        if kind == "cd-profile":
            if not all(w in wall_names for w in CD_WALLS):
                raise CalibrationError(f"observable = 'cd-profile' needs the silo walls {list(CD_WALLS)}; "
                                       f"the scene's walls: {wall_names}")
            sel = np.concatenate([np.flatnonzero(bin_wall == wall_names.index(w)) for w in CD_WALLS])
        elif bins is None:
            if kind == "segments":
                raise CalibrationError("observable = 'segments' needs bins = [i, ...] (sensor bins, 0-based, "
                                       f"allowed 0..{B - 1})")
            sel = np.arange(B)
        else:
            sel = np.asarray([int(b) for b in bins])
            bad = [int(b) for b in sel if not 0 <= b < B]
            if bad:
                raise CalibrationError(f"bins = {bad}: the scene has sensor bins 0..{B - 1}")
        cols = np.zeros((B, len(sel)))
        cols[sel, np.arange(len(sel))] = 1.0
        labels = tuple(f"bin {b}" for b in sel)
    else:  # walls
        names = list(walls) if walls is not None else list(wall_names)
        cols = np.zeros((B, len(names)))
        for c, nm in enumerate(names):
            if nm not in wall_names:
                raise CalibrationError(f"walls: '{nm}' is not a wall of the scene{_suggest(nm, wall_names)}; "
                                       f"its walls: {wall_names}")
            k = np.flatnonzero(bin_wall == wall_names.index(nm))
            cols[k, c] = bin_length[k] / np.sum(bin_length[k])
        labels = tuple(names)
    dt_s = float(t[1] - t[0]) if len(t) > 1 else 1.0
    w = max(1, int(round(float(smooth) / dt_s))) if kind in ("segments", "walls") else 1
    if w > len(rows):
        raise CalibrationError(f"smooth = {smooth} s is longer than the window ({len(rows)} samples of {dt_s:.4g} s)")
    return Observable(kind, tuple(int(r) for r in rows), cols, labels, w, kind in ("bin-mean", "cd-profile"))


# --------------------------------------------------------------------------- targets
def read_target(path: Path | str, n_bins: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(time [T] s, pressure [T, B] Pa, NaN where a bin has no value) of a target.

    A ``.h5`` is a silojax results file (``time``, ``walls/pressure``). Anything else is a
    CSV with a header line ``time,bin,pressure``: one row per (time in s, sensor bin
    0-based in the results file's order, pressure in Pa), as a digitised curve would be.
    """
    path = Path(path)
    if not path.exists():
        raise CalibrationError(f"target = '{path}': file not found")
    if path.suffix in (".h5", ".hdf5"):
        from silojax import io

        try:
            d = io.read_results(path)
        except (OSError, KeyError) as e:
            raise CalibrationError(f"target = '{path}': not a silojax results file ({e})") from None
        if "time" not in d or "walls/pressure" not in d:
            raise CalibrationError(f"target = '{path}' has no time or walls/pressure (a run without walls?)")
        t, P = np.asarray(d["time"], float), np.asarray(d["walls/pressure"], float)
    else:
        t, P = _read_csv(path)
    if n_bins is not None and P.shape[1] > n_bins:
        raise CalibrationError(f"target = '{path}' has bins up to {P.shape[1] - 1}; the scene has "
                               f"sensor bins 0..{n_bins - 1}")
    if n_bins is not None and P.shape[1] < n_bins:
        P = np.concatenate([P, np.full((len(t), n_bins - P.shape[1]), np.nan)], 1)
    return t, P


def _read_csv(path: Path):
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows:
        raise CalibrationError(f"{path}: empty; expected a header line time,bin,pressure")
    head = [h.strip().lower() for h in rows[0]]
    missing = [c for c in ("time", "bin", "pressure") if c not in head]
    if missing:
        raise CalibrationError(f"{path} line 1: header {rows[0]} lacks {missing}; expected time,bin,pressure")
    col = {c: head.index(c) for c in ("time", "bin", "pressure")}
    recs = []
    for ln, r in enumerate(rows[1:], start=2):
        if not any(x.strip() for x in r):
            continue
        vals = {}
        for c, k in col.items():
            raw = r[k].strip() if k < len(r) else ""
            try:
                vals[c] = int(raw) if c == "bin" else float(raw)
            except ValueError:
                kind = "a whole number (0-based sensor bin)" if c == "bin" else "a number"
                raise CalibrationError(f"{path} line {ln}, column '{c}': '{raw}' is not {kind}") from None
            if c == "bin" and vals[c] < 0:
                raise CalibrationError(f"{path} line {ln}, column 'bin': {vals[c]} is negative; bins are 0-based")
            if c != "bin" and not math.isfinite(vals[c]):
                raise CalibrationError(f"{path} line {ln}, column '{c}': {raw} is not finite")
        recs.append((vals["time"], vals["bin"], vals["pressure"]))
    if not recs:
        raise CalibrationError(f"{path}: no data rows after the header")
    times = np.unique([r[0] for r in recs])
    P = np.full((len(times), max(r[1] for r in recs) + 1), np.nan)
    for tt, b, p in recs:
        P[np.searchsorted(times, tt), b] = p
    return times, P


def target_observable(obs: Observable, sample_times: ArrayLike, t_target: np.ndarray, P_target: np.ndarray,
                      source: str = "target") -> np.ndarray:
    """The target's value of ``obs``: its samples in the window averaged (time means) or its
    curve interpolated onto the simulation's samples (time series)."""
    t = np.asarray(sample_times)
    need = np.flatnonzero(np.any(obs.columns != 0, 1))
    lacking = [int(b) for b in need if np.all(np.isnan(P_target[:, b]))]
    if lacking:
        raise CalibrationError(f"{source} has no values for sensor bins {lacking}, which observable "
                               f"'{obs.kind}' uses")
    rows_t = t[np.asarray(obs.rows)]
    if obs.time_mean:
        lo, hi = rows_t[0] - (t[1] - t[0] if len(t) > 1 else 0.0), rows_t[-1]
        eps = 1e-9 * max(1.0, abs(hi))
        sel = (t_target > lo + eps) & (t_target <= hi + eps)
        if not sel.any():
            raise CalibrationError(f"{source} has no samples in the window ({lo:.4g}, {hi:.4g}] s "
                                   f"(it covers {t_target[0]:.4g}..{t_target[-1]:.4g} s)")
        empty = [int(b) for b in need if np.all(np.isnan(P_target[sel, b]))]
        if empty:
            raise CalibrationError(f"{source} has no values in the window ({lo:.4g}, {hi:.4g}] s for sensor "
                                   f"bins {empty}, which observable '{obs.kind}' uses")
        Pm = np.nanmean(P_target[sel][:, need], 0)
        full = np.zeros(P_target.shape[1])
        full[need] = Pm
        return full @ obs.columns
    eps = 1e-9 * max(1.0, abs(rows_t[-1]))
    Pi = np.zeros((len(t), P_target.shape[1]))
    for b in need:
        ok = ~np.isnan(P_target[:, b])
        tb = t_target[ok]
        if tb[0] > rows_t[0] + eps or tb[-1] < rows_t[-1] - eps:
            raise CalibrationError(f"{source} covers {tb[0]:.4g}..{tb[-1]:.4g} s on sensor bin {int(b)}, not the "
                                   f"window's samples {rows_t[0]:.4g}..{rows_t[-1]:.4g} s")
        Pi[:, b] = np.interp(t, tb, P_target[ok, b])
    return np.asarray(obs(jnp.asarray(Pi)))


# --------------------------------------------------------------------------- problem
@dataclass
class Problem:
    """Everything the loss needs. ``state`` has a leading ensemble axis when ``ensemble``."""

    scene: object
    params: object
    state: object
    groups: tuple  # tuple of tuples of parameter names, one per entry of θ
    theta0: np.ndarray
    lower: np.ndarray  # log bounds
    upper: np.ndarray
    steps_per_sample: int
    n_samples: int
    sample_times: np.ndarray
    area: np.ndarray  # [B] m², bin length × thickness
    observable: Observable
    target: np.ndarray
    weights: np.ndarray
    ensemble: int = 0
    checkpoint: bool = True
    report: dict | None = None
    ratios: tuple = ()  # per group: each name's value / the group's first (tied names keep their ratio)

    @property
    def names(self) -> list[str]:
        return ["=".join(g) for g in self.groups]

    def _ratios(self):
        return self.ratios or tuple((1.0,) * len(g) for g in self.groups)

    def values(self, theta: ArrayLike) -> dict:
        """name -> value (SI) for every fitted name: θ is log of each group's first name;
        the others in a tie keep their ratio to it."""
        return {n: float(np.exp(th)) * r for g, rs, th in zip(self.groups, self._ratios(), np.asarray(theta))
                for n, r in zip(g, rs)}

    def replace(self, **kw: Any) -> Problem:
        return dataclasses.replace(self, **kw)


def pressure_series(problem: Problem, params: Any, state: Any) -> tuple[jax.Array, Any]:
    """(P [n_samples, B] Pa, final state): the mean bin pressure over each sample interval."""
    scene, sps = problem.scene, problem.steps_per_sample
    fns = engine.make_step(scene)
    if problem.ensemble:
        step = rollouts.batched_step(scene, params_axis=None)
    else:
        step = fns.step
    area = jnp.asarray(problem.area, state.particles.integ.q.dtype)

    def one_sample(st, _):
        st = sensors.cleared(st)
        st = jax.lax.fori_loop(0, sps, lambda i, s: step(params, s), st)
        fn = st.sensors.acc[..., 0] / sps
        return st, fn / area

    if problem.checkpoint:
        one_sample = jax.checkpoint(one_sample)
    st, P = jax.lax.scan(one_sample, state, None, length=problem.n_samples)
    if problem.ensemble:
        P = jnp.swapaxes(P, 0, 1)  # [E, T, B]
    return P, st


def _diagnostics(scene, st) -> dict:
    over = near = jnp.asarray(False)
    if st.contacts.nbrs is not None:
        over = jnp.any(st.contacts.nbrs.did_buffer_overflow)
    if st.contacts.near is not None:  # the walls' list: the most particles it met
        near = jnp.max(st.contacts.near_count)
        over = over | (near > st.contacts.near.shape[-1])
    return {"fail_code": jnp.max(st.checks.fail_code), "overflow": over, "near_count": near,
            "max_overlap": jnp.max(st.checks.max_overlap_seen)}


def simulate(problem: Problem, theta: ArrayLike, params: Any = None,
             state: Any = None) -> tuple[jax.Array, jax.Array, dict[str, jax.Array]]:
    """(observable of the simulation [ensemble mean], P [T, B] or [E, T, B], diagnostics)."""
    vals = {n: jnp.exp(th) * r for g, rs, th in zip(problem.groups, problem._ratios(), theta)
            for n, r in zip(g, rs)}
    params = set_parameters(problem.params if params is None else params, vals)
    P, st = pressure_series(problem, params, problem.state if state is None else state)
    obs = jax.vmap(problem.observable)(P).mean(0) if problem.ensemble else problem.observable(P)
    return obs, P, _diagnostics(problem.scene, st)


def misfit(problem: Problem, obs: jax.Array) -> jax.Array:
    w = jnp.asarray(problem.weights, obs.dtype)
    t = jnp.asarray(problem.target, obs.dtype)
    return jnp.sum(w * (obs - t) ** 2) / jnp.sum(w * t**2)


def loss(problem: Problem, theta: ArrayLike, params: Any = None,
         state: Any = None) -> tuple[jax.Array, tuple[jax.Array, dict[str, jax.Array]]]:
    """L(θ) and (observable, diagnostics) as aux."""
    obs, _, diag = simulate(problem, theta, params, state)
    return misfit(problem, obs), (obs, diag)


def _program(problem: Problem) -> tuple:
    """What decides a problem's compiled program, hashable: the scene, the fitted groups and
    ratios, the rollout's length and the observable's structure. Problems that differ only
    in arrays (parameters, start state, target, weights, bin areas, observable columns)
    share it, so a twin's target rollout, its gradient check and the fit that follows
    compile once, not once each."""
    o = problem.observable
    return (problem.scene, problem.groups, problem._ratios(), problem.steps_per_sample, problem.n_samples,
            o.kind, o.rows, o.labels, o.smooth, o.time_mean, problem.ensemble, problem.checkpoint)


def _arrays(problem: Problem) -> tuple:
    return (problem.params, problem.state, problem.target, problem.weights, problem.area,
            problem.observable.columns)


_COMPILED: dict = {}  # (program, kind) -> jitted function of (θ, *arrays), as engine.make_step caches


def _compiled(problem: Problem, kind: str):
    """``kind`` "loss": θ -> (L, (observable, diagnostics)); "grad": its value_and_grad. One
    jit per program: the arrays are arguments, not constants folded into it."""
    key = (_program(problem), kind)
    if key not in _COMPILED:
        # keep no arrays of the first problem alive in the cache
        template = problem.replace(params=None, state=None, target=None, weights=None, area=None,
                                   theta0=None, lower=None, upper=None, sample_times=None, report=None)

        def fwd(theta, params, state, target, weights, area, columns):
            p = template.replace(params=params, state=state, target=target, weights=weights, area=area,
                                 observable=dataclasses.replace(template.observable, columns=columns))
            return loss(p, theta)
        _COMPILED[key] = jax.jit(fwd if kind == "loss" else jax.value_and_grad(fwd, has_aux=True))
    jf, arrays = _COMPILED[key], _arrays(problem)
    return lambda theta: jf(jnp.asarray(theta), *arrays)


def forward_fn(problem: Problem) -> Callable[[ArrayLike], tuple[jax.Array, tuple[jax.Array, dict[str, jax.Array]]]]:
    """θ -> (L, (observable, diagnostics)), compiled once per program (``_program``); the
    observable at θ* is a twin's target (``with_target``)."""
    return _compiled(problem, "loss")


def value_and_grad_fn(problem: Problem) -> Callable[
        [ArrayLike], tuple[tuple[jax.Array, tuple[jax.Array, dict[str, jax.Array]]], jax.Array]]:
    """θ -> ((L, (observable, diagnostics)), dL/dθ), compiled once per program."""
    return _compiled(problem, "grad")


def loss_fn(problem: Problem) -> Callable[[ArrayLike], jax.Array]:
    """θ -> L, compiled once per program (the forward of ``forward_fn``)."""
    f = forward_fn(problem)
    return lambda theta: f(theta)[0]


def _check_diag(diag, theta, problem):
    # dropped contacts are what usually makes a run fail, so an overflow is looked at first
    if bool(diag["overflow"]):
        raise NeighborOverflow(int(diag["near_count"]))
    code = int(diag["fail_code"])
    if code:
        from silojax.dem.model import FAIL_CODES

        raise CalibrationError(f"the simulation failed at {problem.values(theta)}: {FAIL_CODES[code]}; "
                               "narrow the bounds or check the scene with `silojax run`")


class NeighborOverflow(RuntimeError):
    """The rollout's neighbour list (or walls' list) overflowed: grow it and evaluate again.
    ``args[0]``: the most particles the walls' list met (0 without one)."""


def grow(problem: Problem, near_count: int = 0) -> Problem:
    """More neighbour slots in the initial state(s) (an overflow in the rollout), and rows
    for ``near_count`` particles in the walls' list."""
    if problem.ensemble:
        raise CalibrationError("the neighbour list of an ensemble member overflowed; give the scene's "
                               "[neighbors] a larger capacity_multiplier")
    st = problem.state
    if st.contacts.near is not None:
        seen = max(near_count, int(st.contacts.near_count))
        st = st.replace(contacts=st.contacts.replace(near_count=jnp.asarray(seen, jnp.int32)))
    st = capacity.grow_neighbor_list(problem.scene, problem.params, st, slots=True, cells=True)
    return problem.replace(state=st)


def gradient_check(problem: Problem, theta: ArrayLike | None = None, rel_steps: Sequence[float] = (1e-2, 1e-3, 1e-4),
                   vg: Callable[[jax.Array], tuple] | None = None) -> list[dict]:
    """jax.grad of L against central differences (L(θ+h) − L(θ−h)) / 2h in log space, per
    entry of θ and step h. Returns rows {parameter, h, autodiff, central, rel_error}."""
    theta = np.asarray(problem.theta0 if theta is None else theta, float)
    vg = vg or value_and_grad_fn(problem)
    (_, _), g = vg(jnp.asarray(theta))
    f = loss_fn(problem)
    rows = []
    for i, name in enumerate(problem.names):
        for h in rel_steps:
            e = np.zeros_like(theta)
            e[i] = h
            fd = (float(f(jnp.asarray(theta + e))) - float(f(jnp.asarray(theta - e)))) / (2 * h)
            ad = float(g[i])
            rows.append({"parameter": name, "h": h, "autodiff": ad, "central": fd,
                         "rel_error": abs(ad - fd) / max(abs(fd), 1e-300)})
    return rows


# --------------------------------------------------------------------------- fit
@dataclass
class FitResult:
    theta: np.ndarray
    values: dict
    initial: dict
    history: list  # one dict per iteration: loss, values, gradient, wall_time_s
    converged: bool
    reason: str
    wall_time_s: float
    observable_initial: np.ndarray
    observable_final: np.ndarray  # at the best iterate (``theta``)
    problem: Problem

    @property
    def loss(self) -> list[float]:
        return [h["loss"] for h in self.history]


def minimise(value_and_grad: Callable[[jax.Array], tuple], theta0: ArrayLike, lower: ArrayLike, upper: ArrayLike, *,
             value_fn: Callable[..., jax.Array] | None = None, args: tuple = (),
             values: Callable[[jax.Array], dict] | None = None, check: Callable[[Any, jax.Array], object] | None = None,
             optimizer: str = "adam", learning_rate: float = 0.1, steps: int = 40, ftol: float = 1e-4,
             gtol: float = 1e-6, loss_tol: float = 1e-8, patience: int = 3, progress: bool = True,
             log: Callable[[dict], object] | None = None, first: tuple | None = None) -> dict:
    """Minimise L(θ) with optax, θ projected onto [lower, upper] after every update.

    ``value_and_grad(θ) -> ((L, aux), dL/dθ)``; ``value_fn(θ, *args) -> L`` (traceable; the
    L-BFGS line search calls it); ``values(θ) -> {name: value}`` for the log; ``check(aux, θ)``
    may raise. Adam's step decays (cosine) to 1 % over ``steps``: at a constant rate its
    momentum overshoots a minimum and circles it (measured on the twin fits). L-BFGS uses
    optax's zoom line search (``learning_rate`` unused), whose every trial is a value and a
    gradient, so an iteration costs one to a few gradients.
    Stops (converged) when L < ``loss_tol``, when the largest projected |dL/dθ| < ``gtol``,
    or when L changed by less than ``ftol`` relative for ``patience`` iterations; else after
    ``steps``. Returns history (loss, values, θ, gradient, wall time per iteration), the best
    θ and its aux, the first aux, converged and reason.
    """
    import optax

    if optimizer not in OPTIMIZERS:
        raise CalibrationError(f"optimizer = '{optimizer}'{_suggest(optimizer, OPTIMIZERS)}: allowed {', '.join(OPTIMIZERS)}")
    values = values or (lambda th: {f"theta[{i}]": float(np.exp(v)) for i, v in enumerate(np.asarray(th))})
    lo, hi = jnp.asarray(lower, float), jnp.asarray(upper, float)
    theta = jnp.clip(jnp.asarray(theta0, float), lo, hi)
    if optimizer == "adam":
        opt = optax.adam(optax.cosine_decay_schedule(learning_rate, max(steps, 1), alpha=0.01))

        @jax.jit
        def update(theta, opt_state, g, L, *a):
            upd, opt_state = opt.update(g, opt_state, theta)
            return jnp.clip(optax.apply_updates(theta, upd), lo, hi), opt_state
    else:
        if value_fn is None:
            raise CalibrationError("optimizer = 'lbfgs' needs a traceable value_fn for its line search")
        opt = optax.lbfgs()

        @jax.jit
        def update(theta, opt_state, g, L, *a):
            # the line search's trial points are kept inside the bounds, where Δt is stable
            upd, opt_state = opt.update(g, opt_state, theta, value=L, grad=g,
                                        value_fn=lambda th: value_fn(jnp.clip(th, lo, hi), *a))
            return jnp.clip(optax.apply_updates(theta, upd), lo, hi), opt_state
    opt_state = opt.init(theta)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=steps, desc="calibrate", unit="it")
    history, t_start = [], _time.perf_counter()
    converged, reason, stall = False, f"stopped after steps = {steps}", 0
    aux0 = aux_best = None
    try:
        for it in range(steps + 1):
            if it or first is None:
                (L, aux), g = value_and_grad(theta)
                if check:
                    check(aux, theta)
            else:
                (L, aux), g = first
            if not np.isfinite(float(L)):
                raise CalibrationError(f"the loss is {float(L)} at {values(theta)} (a target of zeros, or a "
                                       "simulation that went wrong)")
            aux0 = aux if it == 0 else aux0
            rec = {"iteration": it, "loss": float(L), "values": values(theta),
                   "theta": [float(v) for v in theta], "gradient": [float(v) for v in g],
                   "wall_time_s": _time.perf_counter() - t_start}
            history.append(rec)
            if float(L) <= min(h["loss"] for h in history):
                aux_best = aux
            if log:
                log(rec)
            if bar is not None:
                bar.set_postfix_str(f"loss {float(L):.3g}, " + ", ".join(f"{n} {v:.4g}" for n, v in rec["values"].items()))
                if it:
                    bar.update(1)
            if len(history) > 1:
                prev = history[-2]["loss"]
                stall = stall + 1 if abs(prev - float(L)) <= ftol * max(prev, 1e-300) else 0
            # the projected gradient: a component pushing out of an active bound does not count
            gp, th = np.asarray(g), np.asarray(theta)
            gp = np.where(((th <= np.asarray(lo)) & (gp > 0)) | ((th >= np.asarray(hi)) & (gp < 0)), 0.0, gp)
            if float(L) < loss_tol:
                converged, reason = True, f"loss {float(L):.3g} < loss_tol {loss_tol:g}"
            elif np.max(np.abs(gp)) < gtol:
                converged, reason = True, f"|gradient| {np.max(np.abs(gp)):.3g} < gtol {gtol:g}"
            elif stall >= patience:
                converged, reason = True, f"loss changed < ftol {ftol:g} for {patience} iterations"
            if converged or it == steps:
                break
            theta, opt_state = update(theta, opt_state, g, L, *args)
    finally:
        if bar is not None:
            bar.close()
    best = min(history, key=lambda h: h["loss"])
    return {"history": history, "theta": np.asarray(best["theta"]), "values": best["values"], "aux0": aux0,
            "aux_best": aux_best, "converged": converged, "reason": reason,
            "wall_time_s": _time.perf_counter() - t_start}


def ready(problem: Problem) -> tuple[Problem, Callable[[ArrayLike], tuple], tuple]:
    """(problem, value_and_grad, its value at θ0): the first rollout, with the initial
    neighbour list grown (and compiled again) while it overflows; a failed rollout raises."""
    theta = jnp.clip(jnp.asarray(problem.theta0, float), problem.lower, problem.upper)
    for _ in range(runner.MAX_REGROW + 1):
        vg = value_and_grad_fn(problem)
        try:
            first = vg(theta)
            _check_diag(first[0][1][1], theta, problem)
            return problem, vg, first
        except NeighborOverflow as e:
            problem = grow(problem, *e.args)
    raise CalibrationError("the neighbour list kept overflowing; raise [neighbors] capacity_multiplier")


def fit(problem: Problem, optimizer: str = "adam", learning_rate: float = 0.1, steps: int = 40,
        ftol: float = 1e-4, gtol: float = 1e-6, loss_tol: float = 1e-8, patience: int = 3,
        progress: bool = True, log: Callable[[dict], object] | None = None,
        prepared: tuple[Problem, Callable[[ArrayLike], tuple], tuple] | None = None) -> FitResult:
    """Fit the problem's parameters (``minimise``) from ``ready(problem)`` (or ``prepared``,
    its result); a failed rollout stops the fit with the parameters it was run at."""
    problem, vg, first = prepared or ready(problem)
    theta = jnp.clip(jnp.asarray(problem.theta0, float), problem.lower, problem.upper)
    try:
        out = minimise(vg, theta, problem.lower, problem.upper,
                       value_fn=lambda th, p, s: loss(problem, th, p, s)[0], args=(problem.params, problem.state),
                       values=problem.values, check=lambda aux, th: _check_diag(aux[1], th, problem),
                       optimizer=optimizer, learning_rate=learning_rate, steps=steps, ftol=ftol, gtol=gtol,
                       loss_tol=loss_tol, patience=patience, progress=progress, log=log, first=first)
    except NeighborOverflow:
        raise CalibrationError("the neighbour list overflowed during the fit (the bed packed more densely than "
                               "at the start); raise [neighbors] capacity_multiplier") from None
    return FitResult(theta=out["theta"], values=out["values"], initial=problem.values(problem.theta0),
                     history=out["history"], converged=out["converged"], reason=out["reason"],
                     wall_time_s=out["wall_time_s"], observable_initial=np.asarray(out["aux0"][0]),
                     observable_final=np.asarray(out["aux_best"][0]), problem=problem)


# --------------------------------------------------------------------------- set-up
def stiffest_laws(params: Any, groups: Iterable[Iterable[str]], lower: Iterable[float], upper: Iterable[float],
                  ratios: Sequence[Sequence[float]] | None = None) -> tuple[materials.ContactLaw, materials.ContactLaw]:
    """The laws at the corner of the bounds that needs the smallest Δt: largest k, smallest e."""
    vals = {}
    for gi, (g, lo, hi) in enumerate(zip(groups, lower, upper)):
        for j, n in enumerate(g):
            r = ratios[gi][j] if ratios else 1.0
            vals[n] = r * (math.exp(lo) if PARAMETERS[n][1] == "restitution" else math.exp(hi))
    p = set_parameters(params, vals)
    return p.pp, p.pw


def time_step_for_bounds(setup: Any, groups: Iterable[Iterable[str]], lower: Iterable[float], upper: Iterable[float],
                         ratios: Sequence[Sequence[float]] | None = None) -> tuple[float, dict]:
    """(Δt the calibration needs, the guard's report at the stiffest corner).

    Δt is the set-up's own where it is stable at the stiffest corner; otherwise the guard's
    automatic Δt there, snapped to divide the sample interval."""
    scene, state = setup.scene, setup.state
    pp, pw = stiffest_laws(setup.params, groups, lower, upper, ratios)
    masses = np.unique(np.round(np.asarray(state.particles.mass).reshape(-1), 15))
    rep = stability.stability_report(scene.integrator, scene.dt, pp, pw, masses,
                                     has_walls=scene.n_walls > 0, has_pairs=scene.n > 1)
    if rep["stable"]:
        return scene.dt, rep
    every = setup.sample_every
    dt = stability.snap_dt(rep["dt_auto"], every)
    rep = stability.stability_report(scene.integrator, dt, pp, pw, masses,
                                     has_walls=scene.n_walls > 0, has_pairs=scene.n > 1)
    stability.check(rep)
    return dt, rep


def parse_groups(parameters: Sequence[str], tie: Sequence[Sequence[str]] = ()) -> tuple:
    """Entries of θ: each tie group as one, the other parameters alone, in the given order."""
    if not parameters:
        raise CalibrationError("parameters = []: name at least one, e.g. [\"contact.kn\"]")
    for n in parameters:
        check_parameter(n)
    if len(set(parameters)) != len(parameters):
        raise CalibrationError(f"parameters = {list(parameters)}: a name is given twice")
    seen, groups = set(), []
    for g in tie:
        for n in g:
            if n not in parameters:
                raise CalibrationError(f"tie: '{n}' is not in parameters = {list(parameters)}")
            if n in seen:
                raise CalibrationError(f"tie: '{n}' is in two groups")
            seen.add(n)
    ties = {n: tuple(g) for g in tie for n in g}
    for n in parameters:
        if n in ties:
            if ties[n] not in groups:
                groups.append(ties[n])
        else:
            groups.append((n,))
    return tuple(groups)


def current_value(params: Any, name: str) -> float:
    which, fld, _ = PARAMETERS[name]
    law = getattr(params, which)
    if fld == "restitution" and not law.damping_is_ratio:
        raise CalibrationError(f"{name} can be fitted only when the scene gives that law's damping as "
                               "restitution or damping_ratio (it gives damping = η in N·s/m)")
    return float(law_value(law, fld))


def prepare(setup: Any, start: float) -> Any:
    """``setup`` advanced to t = ``start`` s with its own parameters (``runner.run``: guard,
    overflow handling): the fixed starting state of a truncated calibration window."""
    if not (isinstance(start, (int, float)) and 0 <= start < setup.t_end):
        raise CalibrationError(f"start = {start!r}: allowed [0, {setup.t_end:g}) s (scene.t_end)")
    if start <= float(setup.state.time):
        return setup
    every = setup.sample_every
    k = round(start / every)
    if abs(k * every - start) > 1e-9 * max(start, every):
        raise CalibrationError(f"start = {start}: allowed a multiple of the sample interval {every:g} s "
                               f"(e.g. {k * every:g})")
    from silojax.dem.inlet import InletBlocked

    # one sample over the whole way (nothing is kept, and the window's rollout clears the wall
    # sensors at each of its samples): one compile, where sample-sized chunks end in a
    # shorter last chunk that compiles again; the steps are the same either way
    try:
        res = runner.run(setup.scene, setup.params, setup.state, k * every, sample_every=k * every - float(setup.state.time),
                         progress=False, keep_samples=False, log=None)
    except (runner.SimulationUnstable, InletBlocked) as e:
        raise CalibrationError(f"the run up to start = {start} s did not go through: {e}") from None
    return dataclasses.replace(setup, state=res.state)


def problem_from_setups(setups: Sequence[Any], groups: tuple[tuple[str, ...], ...], *,
                        initial: dict[str, float] | None = None, bounds: dict[str, Sequence[float]] | None = None,
                        observable: str = "bin-mean", window: Sequence[float] | None = None,
                        target: tuple[np.ndarray, np.ndarray] | None = None, bins: Iterable[int] | None = None,
                        walls: Iterable[str] | None = None, smooth: float = 0.0, weights: ArrayLike | None = None,
                        start: float | None = None, checkpoint: bool = True, target_name: str = "target") -> Problem:
    """A Problem from one set-up per ensemble member (same scene), e.g. ``scenefile.setup``.

    ``initial``/``bounds``: name -> value / [lo, hi] in SI (default: the scene's value and
    [value/10, value × 10], restitution ≤ 1); ``target``: (time, pressure [T, B]), or None
    for a target of zeros (to be set with ``with_target``). ``start`` (s): the rollout that
    the gradient goes through begins there, from the state the scene's own parameters reach
    (``prepare``); no gradient flows into that state.
    """
    s0 = setups[0]
    initial, bounds = dict(initial or {}), dict(bounds or {})
    for key, d in (("initial", initial), ("bounds", bounds)):
        for n in d:
            check_parameter(n)
            if not any(n in g for g in groups):
                raise CalibrationError(f"{key}: '{n}' is not among the fitted parameters {[x for g in groups for x in g]}")
    th0, lo, hi, ratios = [], [], [], []
    for g in groups:
        scene_v = [current_value(s0.params, n) for n in g]
        # a tie keeps the scene's ratios unless initial values are given for its members
        for n in g:
            if n in initial and not (isinstance(initial[n], (int, float)) and not isinstance(initial[n], bool)
                                     and math.isfinite(initial[n]) and initial[n] > 0):
                raise CalibrationError(f"initial.{n} = {initial[n]!r}: allowed a number > 0")
        v0 = float(initial[g[0]]) if g[0] in initial else scene_v[0]
        ratios.append(tuple((float(initial[n]) / v0 if n in initial else sv / scene_v[0]) for n, sv in zip(g, scene_v)))
        if any(n in bounds for n in g[1:]):
            raise CalibrationError(f"bounds: give the bounds of tie {list(g)} on its first name, '{g[0]}' "
                                   "(the others keep their ratio to it)")
        b = bounds.get(g[0])
        caps = [PARAMETERS[n][2] / r for n, r in zip(g, ratios[-1]) if PARAMETERS[n][2] is not None]
        cap = min(caps) if caps else None  # a tied restitution keeps every member ≤ 1
        if b is None:
            b = [v0 / 10.0, v0 * 10.0 if cap is None else min(cap, v0 * 10.0)]
        if (not isinstance(b, (list, tuple)) or len(b) != 2
                or not all(isinstance(x, (int, float)) and math.isfinite(x) and x > 0 for x in b) or not b[0] < b[1]):
            raise CalibrationError(f"bounds.{g[0]} = {b!r}: allowed [lower, upper] with 0 < lower < upper")
        if cap is not None and b[1] > cap:
            raise CalibrationError(f"bounds.{g[0]} = {list(b)}: allowed upper <= {cap}")
        if not (v0 > 0 and math.isfinite(v0)):
            raise CalibrationError(f"initial.{g[0]} = {v0!r}: allowed > 0 (θ is log p)")
        if not b[0] <= v0 <= b[1]:
            raise CalibrationError(f"initial.{g[0]} = {v0:.6g} is outside bounds [{b[0]:.6g}, {b[1]:.6g}]")
        th0.append(math.log(v0))
        lo.append(math.log(b[0]))
        hi.append(math.log(b[1]))
    th0, lo, hi = (np.asarray(v) for v in (th0, lo, hi))
    dt, rep = time_step_for_bounds(s0, groups, lo, hi, ratios)
    if dt != s0.scene.dt:
        raise _NeedDt(dt)
    if start is not None:
        setups = [prepare(s, start) for s in setups]
        s0 = setups[0]
    scene = s0.scene
    for s in setups[1:]:
        if s.scene != scene:
            raise CalibrationError("ensemble members differ in their scene (their packings change the layout); "
                                   "use seeds = 1 or a scene whose walls bound the particles")
    every = s0.sample_every
    sps = stability.steps_per(every, scene.dt)
    t_start = float(s0.state.time)
    t_end = float(s0.t_end)
    if window is None:
        window = (t_start, t_end)
    t0, t1 = float(window[0]), float(window[1])
    if t0 < t_start - 1e-12 or t1 > t_end * (1 + 1e-9):
        raise CalibrationError(f"window = [{t0}, {t1}] s is outside the run [{t_start:.4g}, {t_end:.4g}] s"
                               + (" (it starts at start =)" if start is not None else ""))
    n_samples = math.ceil((t1 - t_start) / (sps * scene.dt) - 1e-9)
    times = t_start + sps * scene.dt * np.arange(1, n_samples + 1)
    names, bin_wall = wall_table(s0.config, scene)
    static = runner.wall_static(scene, s0.params)
    if scene.n_bins == 0:
        raise CalibrationError("the scene has no walls, so no wall pressure to fit")
    obs = make_observable(observable, times, (t0, t1), wall_names=names, bin_wall=bin_wall,
                          bin_length=static["walls/bin_length"], bins=bins, walls=walls, smooth=smooth)
    if target is None:
        tgt = np.zeros(obs.columns.shape[1]) if obs.time_mean else np.zeros((len(obs.times(times)), obs.columns.shape[1]))
    else:
        tgt = target_observable(obs, times, target[0], target[1], target_name)
    if weights is None:
        w = np.ones_like(tgt)
    else:
        w = np.asarray(weights, float)
        if w.shape != (tgt.shape[-1],) or np.any(w < 0) or not np.any(w > 0):
            raise CalibrationError(f"weights = {list(np.ravel(w))}: allowed {tgt.shape[-1]} non-negative numbers "
                                   f"(one per {('bin' if obs.kind != 'walls' else 'wall')}: {list(obs.labels)})")
        w = np.broadcast_to(w, tgt.shape).copy()
    ens = len(setups) if len(setups) > 1 else 0
    state = rollouts.stack(capacity.common_neighbor_lists([s.state for s in setups], scene.n)) if ens else s0.state
    return Problem(scene=scene, params=s0.params, state=state, groups=groups, theta0=th0, lower=lo, upper=hi,
                   steps_per_sample=sps, n_samples=n_samples, sample_times=times,
                   area=static["walls/bin_length"] * scene.thickness, observable=obs, target=tgt, weights=w,
                   ensemble=ens, checkpoint=checkpoint, report=rep, ratios=tuple(ratios))


class _NeedDt(Exception):
    """The set-up's Δt is unstable somewhere inside the bounds: build again with ``dt``."""

    def __init__(self, dt):
        super().__init__(dt)
        self.dt = dt


def build_problem(make_setup: Callable[[int, float | None], Any], seeds: int = 1, **kw: Any) -> Problem:
    """``problem_from_setups`` over ``make_setup(seed_offset, dt)`` (dt None: the scene's),
    built again with the Δt the bounds need when the scene's is not stable at their corner."""
    if not (isinstance(seeds, int) and seeds >= 1):
        raise CalibrationError(f"seeds = {seeds!r}: allowed integers >= 1")
    dt = None
    for _ in range(2):
        setups = [make_setup(s, dt) for s in range(seeds)]
        try:
            return problem_from_setups(setups, **kw)
        except _NeedDt as e:
            dt = e.dt
    raise CalibrationError("could not find a stable Δt for the bounds")


def steps_per_collision(problem: Problem) -> float:
    """Steps per shortest contact t_c at the stiffest corner of the bounds: Δt is chosen only
    for stability there, so a wide upper bound can leave few steps per collision."""
    return float(problem.report["collision_time_min"] / problem.scene.dt) if problem.report else math.nan


def with_target(problem: Problem, obs: ArrayLike) -> Problem:
    return problem.replace(target=np.asarray(obs), weights=np.ones_like(np.asarray(obs)))


def result_dict(res: FitResult, check: list | None = None) -> dict:
    p = res.problem
    return {"parameters": res.values, "initial": res.initial, "loss": res.loss,
            "relative_error": [math.sqrt(max(v, 0.0)) for v in res.loss],
            "gradient_check": check or [], "converged": res.converged, "reason": res.reason,
            "wall_time_s": res.wall_time_s, "iterations": len(res.history) - 1,
            "observable": p.observable.kind, "labels": list(p.observable.labels),
            "dt": p.scene.dt, "steps_per_sample": p.steps_per_sample, "samples": p.n_samples,
            "ensemble": max(p.ensemble, 1),
            "steps_per_collision_at_stiffest": steps_per_collision(p),
            "history": [{k: h[k] for k in ("iteration", "loss", "values", "gradient", "wall_time_s")}
                        for h in res.history],
            "curves": {"time": p.observable.times(p.sample_times).tolist(),
                       "target": np.asarray(p.target).tolist(),
                       "initial": np.asarray(res.observable_initial).tolist(),
                       "fitted": np.asarray(res.observable_final).tolist()}}


# --------------------------------------------------------------------------- config
# key: kind of value, checked by ``check_config``
CONFIG_KEYS = {
    "scene": "str", "preset": "str", "options": "table", "target": "str", "observable": "str",
    "window": "pair", "parameters": "strlist", "tie": "ties", "initial": "table", "bounds": "table",
    "optimizer": "str", "learning_rate": "num", "steps": "int", "seeds": "int", "bins": "intlist",
    "walls": "strlist", "smooth": "num", "weights": "numlist", "every": "num", "ftol": "num",
    "gtol": "num", "check_steps": "numlist", "start": "num",
}


def check_config(c: dict) -> None:
    for k, v in c.items():
        if k not in CONFIG_KEYS:
            raise CalibrationError(f"calibrate.{k}: unknown key{_suggest(k, CONFIG_KEYS)}; "
                                   f"allowed: {', '.join(CONFIG_KEYS)}")
        kind = CONFIG_KEYS[k]
        num = lambda x: isinstance(x, (int, float)) and not isinstance(x, bool)  # noqa: E731
        ok = {"str": isinstance(v, str), "table": isinstance(v, dict), "num": num(v),
              "int": isinstance(v, int) and not isinstance(v, bool),
              "pair": isinstance(v, list) and len(v) == 2 and all(num(x) for x in v),
              "strlist": isinstance(v, list) and all(isinstance(x, str) for x in v),
              "intlist": isinstance(v, list) and all(isinstance(x, int) for x in v),
              "numlist": isinstance(v, list) and all(num(x) for x in v),
              "ties": isinstance(v, list) and all(isinstance(g, list) and all(isinstance(x, str) for x in g) for g in v),
              }[kind]
        if not ok:
            what = {"str": "a string", "table": "a table", "num": "a number", "int": "an integer",
                    "pair": "[start, end] in s", "strlist": "a list of strings", "intlist": "a list of integers",
                    "numlist": "a list of numbers", "ties": "a list of lists of parameter names"}[kind]
            raise CalibrationError(f"calibrate.{k} = {v!r}: must be {what}")
    for k, lo, hi in (("learning_rate", 0.0, math.inf), ("smooth", -1e-300, math.inf), ("every", 0.0, math.inf),
                      ("ftol", -1e-300, 1.0), ("gtol", -1e-300, math.inf)):
        if k in c and not (lo < c[k] < hi):
            raise CalibrationError(f"calibrate.{k} = {c[k]!r}: allowed ({max(lo, 0):g}, {hi:g})")
    if "steps" in c and not 0 <= c["steps"] <= 100000:
        raise CalibrationError(f"calibrate.steps = {c['steps']}: allowed 0..100000")
    for k, choices in (("optimizer", OPTIMIZERS), ("observable", OBSERVABLES)):
        if k in c and c[k] not in choices:
            raise CalibrationError(f"calibrate.{k} = '{c[k]}'{_suggest(c[k], choices)}: allowed {', '.join(choices)}")
    if "check_steps" in c and not all(0 < h < 1 for h in c["check_steps"]):
        raise CalibrationError(f"calibrate.check_steps = {c['check_steps']}: allowed steps in (0, 1) (in log p)")


def scene_factory(raw0: dict, base: Path = Path("."), every: float | None = None,
                  source: str = "scene") -> Callable[[int, float | None], Any]:
    """make_setup(seed_offset, dt) for a scene given as a dict (a parsed TOML scene file):
    the particle blocks' and inlet's seeds shifted by ``seed_offset``, Δt and the output
    interval ``every`` set where given."""
    from silojax.config import scenefile
    from silojax.config.build import build

    def make(seed, dt):
        if seed and not raw0.get("particle_blocks") and "inlet" not in raw0:
            raise CalibrationError(f"seeds > 1: {source} has no [[particle_blocks]] or [inlet], whose seeds make "
                                   "the ensemble's packings; use seeds = 1")
        raw = {k: (dict(v) if isinstance(v, dict) else v) for k, v in raw0.items()}
        raw["particle_blocks"] = [dict(b, seed=b.get("seed", 0) + seed) for b in raw0.get("particle_blocks", [])]
        if not raw["particle_blocks"]:
            raw.pop("particle_blocks")
        if "inlet" in raw:
            raw["inlet"]["seed"] = raw0["inlet"].get("seed", 0) + seed
        raw.setdefault("scene", {})
        raw.setdefault("output", {})
        if every is not None:
            raw["output"]["every"] = every
        if dt is not None:
            raw["scene"]["dt"] = dt
        try:
            return build(raw, base=base)
        except scenefile.SceneError as e:
            raise CalibrationError(f"{source}: {e}") from None
    return make


def setup_factory(c: dict, base: Path) -> Callable[[int, float | None], Any]:
    """make_setup(seed_offset, dt) for a [calibrate] table's scene file or preset."""
    if ("scene" in c) == ("preset" in c):
        raise CalibrationError("calibrate: give scene = \"FILE.toml\" or preset = \"NAME\" (one of them)")
    every = c.get("every")
    if "scene" in c:
        from silojax.config import scenefile

        path = Path(c["scene"])
        if not path.is_absolute():
            path = base / path
        if not path.exists():
            path = scenefile.bundled(c["scene"])
            if path is None:
                raise CalibrationError(f"calibrate.scene = '{c['scene']}': file not found")
        return scene_factory(scenefile.read_toml(path), path.parent, every, source=str(path))

    from silojax.silo import presets

    name = c["preset"]
    if name not in presets.PRESETS:
        raise CalibrationError(f"calibrate.preset = '{name}'{_suggest(name, presets.PRESETS)}: "
                               f"allowed {', '.join(presets.PRESETS)}")
    opts = dict(c.get("options", {}))
    return preset_factory(name, opts, every)


def preset_factory(name: str, opts: dict, every: float | None = None) -> Callable[[int, float | None], Any]:
    """make_setup(seed_offset, dt) for a preset; a discharge starts from its settled bed
    (made once with the preset's own parameters, cached as ``silojax run`` caches it)."""
    from silojax.config.build import build
    from silojax.config.scenefile import SceneError

    def make(seed, dt):
        kw = dict(opts)
        kw["seed"] = kw.get("seed", 0) + seed
        if every is not None:
            kw["sample_every"] = every
        if dt is not None:
            kw["dt"] = dt
        try:
            s = build(name, kw)  # its messages name the preset
        except (SceneError, ValueError) as e:
            raise CalibrationError(str(e)) from None
        try:
            return dataclasses.replace(s, state=s.make_bed(progress=False, log=None))
        except ValueError as e:
            raise CalibrationError(f"preset {name}: {e}") from None
    return make


def load_config(path: Path | str) -> dict:
    """The ``[calibrate]`` table of a TOML file, checked."""
    from silojax.config.scenefile import read_toml

    path = Path(path)
    raw = read_toml(path, "calibration file")
    if "calibrate" not in raw:
        raise CalibrationError(f"{path} has no [calibrate] table")
    extra = [k for k in raw if k != "calibrate"]
    if extra:
        raise CalibrationError(f"{path}: unknown top-level {extra}; a calibration file holds one [calibrate] table")
    c = raw["calibrate"]
    check_config(c)
    if "target" not in c:
        raise CalibrationError("calibrate.target is missing: a silojax results file (.h5) or a CSV time,bin,pressure")
    if "parameters" not in c:
        raise CalibrationError("calibrate.parameters is missing, e.g. [\"contact.kn\", \"wall_contact.kn\"]")
    return c


def problem_from_config(c: dict, base: Path = Path(".")) -> Problem:
    """A Problem from a checked ``[calibrate]`` table (``load_config``); paths relative to ``base``."""
    groups = parse_groups(c["parameters"], c.get("tie", []))
    make = setup_factory(c, base)
    tpath = Path(c["target"])
    tpath = tpath if tpath.is_absolute() else base / tpath
    probe = make(0, None)
    target = read_target(tpath, probe.scene.n_bins)
    return build_problem(make, seeds=c.get("seeds", 1), groups=groups, initial=c.get("initial"),
                         bounds=c.get("bounds"), observable=c.get("observable", "bin-mean"),
                         window=c.get("window"), target=target, bins=c.get("bins"), walls=c.get("walls"),
                         smooth=c.get("smooth", 0.0), weights=c.get("weights"), start=c.get("start"),
                         target_name=f"target {tpath}")
