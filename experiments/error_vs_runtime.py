"""Error against run time: integrator × Δt × float32/float64 on three scenes.

Scenes
- ``collision``: one disc (r = 3.75 mm, soybean) hits a wall at 0.5 m/s, no gravity, the
  ``fast`` variant's wall law (k_n = 5,664.5 N/m, e = 0.3), frictionless. Reference: the
  linear spring–dashpot solution, δ(τ) = (v₀/ω_d) e^{−ζω₀τ} sin(ω_d τ) for 0 ≤ τ ≤ π/ω_d, then
  flight at e v₀ (docs/model.md). Errors: the disc's position at the end, and the wall-force curve
  (the force averaged over each output interval, exactly m Δv/Δt of the analytic motion).
- ``column``: 100 discs of the Table 4.1 mix dropped in a 5 cm wide column for 0.02 s (floor and two
  walls, 5 sensor bins each), k_n of the ``fast`` variant, e = 0.3, frictionless. Reference:
  diffrax (Dopri8, rtol = atol-scaled 1e-10) on the very same force code
  (``engine.DEMDynamics.force``), with the wall impulses per bin integrated alongside so the
  reference pressure curve is the same interval average the sensors report. diffrax can
  follow this scene because a frictionless spring–dashpot is an ODE in (q, u): the force is
  piecewise smooth in the state (its kinks and the dashpot's jump at contact onset cost
  rejected steps, not accuracy). The finest Δt is compared with it too.
- ``discharge``: the first 0.02 s (``--horizon``) of a discharge of the quick silo (150 discs, α = 45°,
  D = 0.03 m, the 0.1 m × 0.3 m silo of ``_discharge_common.QUICK``), ``fast`` variant with
  Cundall–Strack friction, from a cached settled bed (springs reset, the same start for every
  run). Reference: the finest Δt with float64 and velocity Verlet. diffrax cannot follow
  this one: the tangential springs are state that resets when a contact opens and is capped
  by Coulomb's law, and particles leave through the outlet, which are events outside an ODE.
  Errors: positions of the discs still in the silo in both runs, and the wall pressure curve
  (every sensor bin, every output interval).
Both many-body scenes are chaotic: over 0.1 s every Δt, and float32 against float64, ends
about a millimetre (a third of a radius) from the reference, with a 10–50 % different
pressure curve, because a rounding-size difference flips a contact or stick/slip decision
and grows from there. So they are compared over 0.02 s, before that happens; longer runs
are for statistics (rates, mean pressures), not trajectories.
Positions are compared at the end time, as the rms distance over discs (m); pressure curves
as the relative L2 distance over bins × intervals. The run time is the wall-clock time of
the compiled run (compilation timed apart), min of ``--repeats`` for short runs.

Each (scene, integrator, Δt) is first put to the stability guard: refused points are listed
(the centred scheme is refused at every Δt). The table gives, per scene and accuracy level,
the cheapest choice that reaches it.

Usage:  python experiments/error_vs_runtime.py [--quick] [--scenes ...] [--results DIR]
Writes  <results>/error_vs_runtime.json, error_vs_runtime.png, error_vs_runtime.md.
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

from silojax.dem import engine, materials, runner, stability
from silojax.dem.model import Discs, Walls, disc_mass, distinct_masses
from silojax.silo import presets, scenes

INTEGRATORS = ("velocity-verlet", "leapfrog", "centred", "implicit-dashpot")
DTYPES = ("float64", "float32")


def fast_kn() -> tuple[float, float]:
    """k_n of the ``fast`` variant's pair and wall laws, N/m (built when asked, not at import:
    a law is a JAX array, and the script configures JAX first)."""
    pp, pw = presets.contact_laws("fast")
    return float(pp.kn), float(pw.kn)


R = 3.75e-3
THICK = 7.5e-3


class Refused(Exception):
    pass


def _guard(integ, dt, pp, pw, masses, has_pairs=True, has_walls=True):
    rep = stability.stability_report(integ, dt, pp, pw, masses, has_walls=has_walls, has_pairs=has_pairs)
    if not rep["stable"]:
        raise Refused(f"guard bound {rep['dt_stable']:.3g} s")
    return rep


# --------------------------------------------------------------------------- scene (a)
class Collision:
    name = "collision"
    v0, gap = 0.5, 1e-4

    def __init__(self, quick):
        self.law = materials.make_law(fast_kn()[1], model="frictionless", restitution=0.3)
        self.m = disc_mass(scenes.SOYBEAN_DENSITY, R, THICK)
        d = materials.describe(self.law, self.m)
        self.zeta, self.w0, self.tc = d["zeta"], d["omega0"], d["collision_time"]
        self.wd = self.w0 * math.sqrt(1 - self.zeta**2)
        self.e = d["restitution"]
        self.sample = self.tc / 8
        self.t0 = self.gap / self.v0
        self.n_samples = int(math.ceil((self.t0 + self.tc) / self.sample)) + 4
        self.T = self.n_samples * self.sample
        ks = [2, 4, 8, 16, 32, 64, 128, 256, 512, 1024] if not quick else [8, 64]
        self.ladder = [self.sample / k for k in ks]

    def build(self, integ, dt, dtype):
        _guard(integ, dt, self.law, self.law, [self.m], has_pairs=False)
        disc = Discs([[0.0, R + self.gap]], R, scenes.SOYBEAN_DENSITY, velocity=[[0.0, -self.v0]])
        floor = Walls(np.array([[-1.0, 0.0]]), np.array([[1.0, 0.0]]))
        scene, params, st = engine.make_run(disc, (self.law, self.law), dt, walls=floor, gravity=(0.0, 0.0),
                                            integrator=integ, dtype=dtype, thickness=THICK)
        return scene, params, st, int(round(self.sample / dt)), self.n_samples

    def _v(self, t):
        """Upward velocity of the disc at time t (analytic)."""
        tau = t - self.t0
        if tau <= 0:
            return -self.v0
        if tau >= self.tc:
            return self.e * self.v0
        a = self.zeta * self.w0
        ddot = self.v0 / self.wd * math.exp(-a * tau) * (self.wd * math.cos(self.wd * tau) - a * math.sin(self.wd * tau))
        return -ddot

    def reference(self):
        ts = np.arange(self.n_samples + 1) * self.sample
        v = np.array([self._v(t) for t in ts])
        force = self.m * np.diff(v) / self.sample  # on the disc = normal force on the wall
        y_end = R + self.e * self.v0 * (self.T - self.t0 - self.tc)
        return {"position": np.array([[0.0, y_end]]), "active": np.array([True]),
                "wall_force": force[:, None], "how": "analytic"}


# --------------------------------------------------------------------------- scene (b)
class Column:
    name = "column"

    def __init__(self, quick, horizon=0.02):
        self.n = 40 if quick else 100
        self.width = 0.05
        kn_p, kn_w = fast_kn()
        pp = materials.make_law(kn_p, model="frictionless", restitution=0.3)
        pw = materials.make_law(kn_w, model="frictionless", restitution=0.3)
        self.pp, self.pw = pp, pw
        pos, radius, species, _ = scenes.lattice_discs(self.n, (0.0, 0.0), (self.width, 1.0), seed=1, jitter=0.008)
        pos[:, 1] *= 1.3  # gaps between rows: the column falls, collides and compacts
        self.pos, self.radius = pos, radius
        rng = np.random.default_rng(2)
        self.vel = rng.normal(0, 0.05, (self.n, 2))
        self.n_samples = 5 if quick else 10
        self.sample = horizon / self.n_samples
        self.T = horizon
        ks = [20, 80] if quick else [20, 40, 80, 160, 320, 640, 1280]
        ks = [int(round(k * self.sample / 0.002)) for k in ks]  # Δt from 1e-4 s down
        self.ladder = [self.sample / k for k in ks]
        self.walls = Walls(np.array([[0.0, 0.0], [self.width, 0.0], [0.0, 0.3]]),
                           np.array([[self.width, 0.0], [self.width, 0.3], [0.0, 0.0]]), bins=(5, 5, 5))
        self.masses = list(distinct_masses(scenes.SOYBEAN_DENSITY, radius, THICK))

    def build(self, integ, dt, dtype):
        _guard(integ, dt, self.pp, self.pw, self.masses)
        discs = Discs(self.pos, self.radius, scenes.SOYBEAN_DENSITY, velocity=self.vel)
        scene, params, st = engine.make_run(discs, (self.pp, self.pw), dt, walls=self.walls,
                                            gravity=(0.0, -9.81), neighbor="all-pairs", integrator=integ, dtype=dtype,
                                            thickness=THICK)
        return scene, params, st, int(round(self.sample / dt)), self.n_samples

    def reference(self, rtol=1e-10):
        """diffrax Dopri8 on the engine's own force, with ∫F_n dt per bin alongside."""
        import diffrax

        scene, params, st, _, _ = self.build("velocity-verlet", self.ladder[0], "float64")
        dyn = engine.DEMDynamics(scene, params, st)
        carry = (st.contacts.hist_pp, st.contacts.hist_pw)

        # in scaled variables (q/R, u in m/s, J in mN·s) so that one atol = rtol suits all
        def rhs(t, y, args):
            qs, u, _ = y
            f, _, aux = dyn.force(qs * R, u, carry)
            fn = engine.wall_sums(scene, aux, u, False)[:, 0]
            return (u / R, f * dyn.inv_mass, 1e3 * fn)

        y0 = (st.particles.integ.q / R, st.particles.integ.u, jnp.zeros(scene.n_bins))
        ts = jnp.arange(self.n_samples + 1) * self.sample
        ctrl = diffrax.PIDController(rtol=rtol, atol=rtol)
        t0 = time.perf_counter()
        sol = diffrax.diffeqsolve(diffrax.ODETerm(rhs), diffrax.Dopri8(), 0.0, float(ts[-1]), 1e-6, y0,
                                  stepsize_controller=ctrl, saveat=diffrax.SaveAt(ts=ts),
                                  max_steps=10_000_000)
        jax.block_until_ready(sol.ys)
        wall = time.perf_counter() - t0
        qs, _, J = sol.ys
        q, J = qs * R, J * 1e-3
        force = np.asarray(jnp.diff(J, axis=0)) / self.sample
        stats = {k: int(v) for k, v in sol.stats.items() if np.ndim(v) == 0}
        return {"position": np.asarray(q[-1, :, :2]), "active": np.ones(self.n, bool), "wall_force": force,
                "how": "diffrax Dopri8, rtol 1e-10", "wall_time_s": wall, "stats": stats}


# --------------------------------------------------------------------------- scene (c)
class Discharge:
    name = "discharge"

    def __init__(self, quick, results, horizon=0.02):
        from _discharge_common import QUICK

        g = QUICK
        self.n = 60 if quick else g["n"]
        self.geometry = dict(width=g["width"], height=g["height"], settle_time=g["settle_time"])
        self.angle, self.outlet = 45.0, 0.03
        self.n_samples = 10 if not quick else 2
        self.sample = horizon / self.n_samples
        self.T = horizon
        ks = [20, 40, 80, 160, 320, 640, 1280] if not quick else [200]
        ks = [int(round(k * self.sample / 0.002)) for k in ks]  # Δt from 1e-4 s down
        self.ladder = [self.sample / k for k in ks]
        self.ref_dt = self.sample / (ks[-1] * 4)
        self.bed_cache = Path(results) / "beds"
        self._bed = None

    def setup(self, integ, dt, dtype):
        return presets.silo_discharge(self.angle, "varied", outlet=self.outlet, n=self.n, t_end=self.T,
                                      variant="fast", dt=dt, integrator=integ, dtype=dtype,
                                      sample_every=self.sample, bed_cache=self.bed_cache, **self.geometry)

    def bed(self):
        if self._bed is None:
            s = self.setup(None, "auto", "float64")
            self._bed = s.make_bed(progress=False)
        return self._bed

    def build(self, integ, dt, dtype):
        try:
            s = self.setup(integ, dt, dtype)
        except stability.UnstableSetup as e:
            raise Refused(str(e).splitlines()[0]) from None
        b = self.bed()
        f = lambda a: np.asarray(a)  # noqa: E731
        st = engine.init_state(s.scene, s.params, f(b.position), f(b.velocity), f(b.omega), f(b.particles.radius),
                               scenes.SOYBEAN_DENSITY, active=f(b.particles.active), species=f(b.particles.species),
                               layer=f(b.particles.layer), angle=f(b.angle), park=s.state.particles.park, neighbor_slots=10)
        return s.scene, s.params, st, int(round(self.sample / s.scene.dt)), self.n_samples

    def reference(self):
        res = run_one(self, "velocity-verlet", self.ref_dt, "float64", repeats=1)
        res["how"] = f"finest dt = {self.ref_dt:.3g} s, velocity Verlet, float64"
        return res


# --------------------------------------------------------------------------- runs
def run_one(sc, integ, dt, dtype, repeats=3):
    scene, params, st, sps, ns = sc.build(integ, dt, dtype)
    fn = runner.chunk_function(scene, sps, ns, True)
    t0 = time.perf_counter()
    compiled = fn.lower(params, st).compile()
    t_compile = time.perf_counter() - t0
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        end, rec = compiled(params, st)
        jax.block_until_ready(end)
        best = min(best, time.perf_counter() - t0)
        if best > 0.5:
            break
    overflow = bool(end.contacts.nbrs.did_buffer_overflow) if end.contacts.nbrs is not None else False
    return {"position": np.asarray(end.position, float), "active": np.asarray(end.particles.active),
            "wall_force": np.asarray(rec["walls/normal_force"], float), "wall_time_s": best,
            "compile_s": t_compile, "steps": sps * ns, "dt": float(scene.dt),
            "fail_code": int(end.checks.fail_code), "overflow": overflow,
            "particle_steps": int(np.sum(np.asarray(st.particles.active))) * sps * ns}


def errors(res, ref):
    both = res["active"] & ref["active"]
    d = res["position"][both] - ref["position"][both]
    pos = float(np.sqrt(np.mean(np.sum(d * d, 1)))) if both.any() else math.nan
    wf, wr = res["wall_force"], ref["wall_force"]
    press = float(np.linalg.norm(wf - wr) / max(np.linalg.norm(wr), 1e-300))
    return pos, press


def study(sc, integrators, dtypes, log=print):
    ref = sc.reference()
    log(f"{sc.name}: reference = {ref['how']}" + (f" ({ref['wall_time_s']:.1f} s)" if "wall_time_s" in ref else ""))
    rows = []
    for integ in integrators:
        for dtype in dtypes:
            for dt in sc.ladder:
                row = {"scene": sc.name, "integrator": integ, "dtype": dtype, "dt": dt}
                try:
                    res = run_one(sc, integ, dt, dtype)
                except Refused as e:
                    row.update(status="refused", why=str(e))
                    rows.append(row)
                    continue
                pos, press = errors(res, ref)
                ok = res["fail_code"] == 0 and math.isfinite(pos) and not res["overflow"]
                row.update(status="ok" if ok else f"failed (code {res['fail_code']}, overflow {res['overflow']})",
                           position_error=pos, pressure_error=press,
                           **{k: res[k] for k in ("wall_time_s", "compile_s", "steps", "dt", "particle_steps")})
                rows.append(row)
                log(f"  {integ:16s} {dtype} dt={res['dt']:.3g}: pos {pos:.3g} m, pressure {press:.3g}, "
                    f"{res['wall_time_s']:.3g} s ({res['steps']} steps)")
    finest = [r for r in rows if r["status"] == "ok" and r["integrator"] == "velocity-verlet" and r["dtype"] == "float64"]
    meta = {k: v for k, v in ref.items() if k not in ("position", "active", "wall_force")}
    if finest:
        f = min(finest, key=lambda r: r["dt"])
        meta["finest_dt_vs_reference"] = {"dt": f["dt"], "position_error": f["position_error"],
                                          "pressure_error": f["pressure_error"]}
    return rows, meta


# quick mode (the tests): what each scene runs, to keep the suite's time
QUICK_PLAN = {"collision": (("velocity-verlet", "centred", "implicit-dashpot"), ("float64",)),
              "column": (("velocity-verlet",), ("float64",)),
              "discharge": (("implicit-dashpot",), ("float64",))}

LEVELS = {"position_error": [1e-3, 1e-4, 1e-5, 1e-6, 1e-7], "pressure_error": [1e-1, 1e-2, 1e-3, 1e-4]}


def cheapest(rows):
    """Per scene, error kind and level: the fastest ok run whose error is below the level."""
    table = []
    for scene in dict.fromkeys(r["scene"] for r in rows):
        ok = [r for r in rows if r["scene"] == scene and r["status"] == "ok"]
        for kind, levels in LEVELS.items():
            for lev in levels:
                good = [r for r in ok if r[kind] <= lev]
                best = min(good, key=lambda r: r["wall_time_s"]) if good else None
                table.append({"scene": scene, "error": kind, "level": lev,
                              "choice": None if best is None else
                              {k: best[k] for k in ("integrator", "dtype", "dt", "wall_time_s", kind)}})
    return table


def markdown(rows, table, metas):
    lines = ["# Error against run time", "", "References:"]
    for name, m in metas.items():
        s = f"- {name}: {m.get('how')}"
        if "finest_dt_vs_reference" in m and m.get("how", "").startswith("diffrax"):
            f = m["finest_dt_vs_reference"]
            s += (f"; the finest Δt ({f['dt']:.3g} s, Verlet, f64) is {f['position_error']:.2g} m and "
                  f"{f['pressure_error']:.2g} (pressure) from it")
        if "wall_time_s" in m:
            s += f"; {m['wall_time_s']:.1f} s"
        lines.append(s)
    lines += ["", "Cheapest choice per accuracy level (wall-clock time of the compiled run on this machine):", "",
              "| scene | error | level | integrator | dtype | Δt (s) | run time (s) | error |",
              "|---|---|---|---|---|---|---|---|"]
    for t in table:
        c = t["choice"]
        kind = "position (m, rms)" if t["error"] == "position_error" else "pressure (rel. L2)"
        if c is None:
            lines.append(f"| {t['scene']} | {kind} | {t['level']:g} | none reached | | | | |")
        else:
            lines.append(f"| {t['scene']} | {kind} | {t['level']:g} | {c['integrator']} | {c['dtype']} | "
                         f"{c['dt']:.3g} | {c['wall_time_s']:.3g} | {c[t['error']]:.2g} |")
    refused = sorted({(r["scene"], r["integrator"], r["dtype"]) for r in rows if r["status"] == "refused"})
    if refused:
        lines += ["", "Refused by the guard (some or all Δt of the ladder): " +
                  "; ".join(f"{s}/{i}/{d}" for s, i, d in refused)]
    return "\n".join(lines) + "\n"


def plot(rows, metas, out, preset_dt=None):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(dict.fromkeys(r["scene"] for r in rows))
    fig, axes = plt.subplots(2, len(names), figsize=(4.2 * len(names), 7.0), squeeze=False)
    colours = {"velocity-verlet": "tab:blue", "leapfrog": "tab:green", "implicit-dashpot": "tab:red",
               "centred": "tab:purple"}
    for j, name in enumerate(names):
        for i, kind in enumerate(("position_error", "pressure_error")):
            ax = axes[i, j]
            for integ in INTEGRATORS:
                for dtype, ls, mk in (("float64", "-", "o"), ("float32", "--", "s")):
                    sel = sorted([r for r in rows if r["scene"] == name and r["integrator"] == integ
                                  and r["dtype"] == dtype and r["status"] == "ok"], key=lambda r: r["dt"])
                    if not sel:
                        continue
                    x = [r["wall_time_s"] for r in sel]
                    y = [max(r[kind], 1e-17) for r in sel]
                    ax.plot(x, y, ls, marker=mk, ms=4, color=colours[integ], lw=1,
                            mfc="none" if dtype == "float32" else colours[integ],
                            label=f"{integ} {dtype[-2:]}" if i == 0 else None)
            if preset_dt and name in preset_dt:
                sel = [r for r in rows if r["scene"] == name and r["status"] == "ok" and r["integrator"] == "velocity-verlet"
                       and r["dtype"] == "float64" and abs(r["dt"] - preset_dt[name]) / preset_dt[name] < 0.05]
                for r in sel:
                    ax.plot(r["wall_time_s"], max(r[kind], 1e-17), "*", color="gold", ms=14, mec="k",
                            label="preset default" if i == 0 else None)
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.grid(True, which="both", alpha=0.2)
            ax.set_xlabel("run time (s)")
            ax.set_ylabel("position error, rms (m)" if i == 0 else "wall-force curve error (rel. L2)")
            if i == 0:
                ax.set_title(f"({'abc'[j]}) {name}\nref: {metas[name]['how']}", fontsize=8)
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    p = out / "error_vs_runtime.png"
    fig.savefig(p, dpi=130)
    plt.close(fig)
    return p


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="two Δt per integrator, tiny scenes")
    ap.add_argument("--scenes", nargs="*", default=["collision", "column", "discharge"])
    ap.add_argument("--integrators", nargs="*", default=list(INTEGRATORS))
    ap.add_argument("--dtypes", nargs="*", default=list(DTYPES))
    ap.add_argument("--horizon", type=float, default=None,
                    help="simulated time of the column and the discharge, s (default 0.02; quick 0.01): "
                         "both are chaotic, and beyond a few hundredths of a second trajectories of any "
                         "two Δt part by about a radius (see experiments/README.md)")
    ap.add_argument("--tag", default=None, help="results sub-folder (default: quick | full)")
    ap.add_argument("--results", default="results/numerics")
    args = ap.parse_args(argv)
    args.horizon = args.horizon or (0.01 if args.quick else 0.02)
    out = Path(args.results) / (args.tag or ("quick" if args.quick else "full"))
    out.mkdir(parents=True, exist_ok=True)
    all_rows, metas, preset_dt = [], {}, {}
    for name in args.scenes:
        sc = {"collision": lambda: Collision(args.quick), "column": lambda: Column(args.quick, args.horizon),
              "discharge": lambda: Discharge(args.quick, out, args.horizon)}[name]()
        integs, dtypes = args.integrators, args.dtypes
        if args.quick:
            integs = [i for i in integs if i in QUICK_PLAN[name][0]]
            dtypes = [d for d in dtypes if d in QUICK_PLAN[name][1]]
        rows, meta = study(sc, integs, dtypes)
        all_rows += rows
        metas[name] = meta
        if name == "discharge":
            preset_dt[name] = sc.setup(None, "auto", "float64").scene.dt
        (out / "error_vs_runtime.json").write_text(json.dumps({"rows": all_rows, "references": metas}, indent=1,
                                                              default=float))
    table = cheapest(all_rows)
    (out / "error_vs_runtime.md").write_text(markdown(all_rows, table, metas))
    p = plot(all_rows, metas, out, preset_dt)
    (out / "error_vs_runtime.json").write_text(json.dumps({"rows": all_rows, "references": metas, "cheapest": table},
                                                          indent=1, default=float))
    print(f"results: {out}/error_vs_runtime.json, {out}/error_vs_runtime.md, {p}")
    return all_rows, metas


if __name__ == "__main__":
    import silojax

    silojax.configure()
    main()
