"""The numerical studies (experiments/stability.py, experiments/error_vs_runtime.py):
the identity the stability map rests on, and their quick runs end to end."""
import json
import math

import numpy as np
from conftest import load_experiment

from silojax.dem import rollouts


def test_time_scaling_identity(integrator="velocity-verlet"):
    """(k, η, g, v₀) at Δt and (k s², η s, g s², v₀ s) at Δt/s are the same discrete map:
    the stability map runs every Δt at one compiled Δt_ref on this identity."""
    m = load_experiment("stability")
    kn, zeta, dt = 1e5, 0.5, 3.7e-5  # s = 3.7
    ends = []
    for scene_dt in (dt, m.DT_REF):
        scene, params, st, kv, kw = m.base_setup(integrator, dt=scene_dt)
        p, s = m.physical_state(scene, params, st, kv, kw, kn, zeta, dt)
        # (over 200 steps: later, a rounding-level difference flips a stick/slip or contact
        # decision somewhere, which any two runs that round differently share)
        ends.append(rollouts.rollout(scene, p, s, 200, guard=False))  # p stands for another Δt
    a, b = (np.asarray(e.position) for e in ends)
    assert np.max(np.abs(a - b)) < 1e-14
    moved = np.max(np.abs(a - np.asarray(st.position)))
    assert moved > 1e-7  # the kick and gravity did move the bed
    s_ = dt / m.DT_REF
    np.testing.assert_allclose(np.asarray(ends[1].velocity), s_ * np.asarray(ends[0].velocity),
                               rtol=1e-8, atol=1e-12)


def test_stability_map_quick(tmp_path):
    """The guard never accepts an unstable point, and its bound is within ~2× of the real limit."""
    m = load_experiment("stability")
    summary = m.main(["--quick", "--results", str(tmp_path)])
    out = tmp_path / "quick"
    for f in ("stability.json", "stability_map.png", "stability_ratio.png"):
        assert (out / f).stat().st_size > 0
    for integ, s in summary.items():
        assert s["violations"] == 0, integ
    d = json.loads((out / "stability.json").read_text())
    assert {p["integrator"] for p in d["points"]} == {"velocity-verlet", "implicit-dashpot"}
    for lim in d["limits"]:
        if lim["integrator"] != "centred":
            # stable at the bound, and the bound within a factor of ~2 of the real limit
            assert 1.0 <= lim["f_stable"] and lim["f_first_unstable"] <= 4.0, lim


def test_error_vs_runtime_quick(tmp_path):
    m = load_experiment("error_vs_runtime")
    rows, refs = m.main(["--quick", "--results", str(tmp_path)])
    out = tmp_path / "quick"
    for f in ("error_vs_runtime.json", "error_vs_runtime.md", "error_vs_runtime.png"):
        assert (out / f).stat().st_size > 0
    ok = [r for r in rows if r["status"] == "ok"]
    assert all(r["status"] == "refused" for r in rows if r["integrator"] == "centred")
    # collision: errors fall with Δt at first order (the dashpot's jump at contact onset), for
    # both schemes; measured over the quick ladder's two steps (8x apart): 1.12 velocity
    # Verlet, 0.86 implicit dashpot. The band tells first order from second (the schemes'
    # order on a smooth force, test_integrators) and from half.
    for integ in ("velocity-verlet", "implicit-dashpot"):
        c = sorted([r for r in ok if r["scene"] == "collision" and r["integrator"] == integ
                    and r["dtype"] == "float64"], key=lambda r: r["dt"])
        order = math.log(c[1]["position_error"] / c[0]["position_error"]) / math.log(c[1]["dt"] / c[0]["dt"])
        assert 0.7 < order < 1.4, (integ, order)
        assert c[0]["pressure_error"] < c[1]["pressure_error"] < 0.1
    # column: the finest Δt is near diffrax's solution, and closer than the coarsest
    col = sorted([r for r in ok if r["scene"] == "column" and r["dtype"] == "float64"], key=lambda r: r["dt"])
    assert col[0]["position_error"] < col[-1]["position_error"] < 1e-3
    assert refs["column"]["how"].startswith("diffrax")
    # discharge: the implicit scheme converges to the explicit schemes' model
    imp = [r for r in ok if r["scene"] == "discharge" and r["integrator"] == "implicit-dashpot"]
    assert imp and min(r["pressure_error"] for r in imp) < 0.01
