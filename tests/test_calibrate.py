"""Calibration by gradients (silojax.calibrate, `silojax calibrate`).

The scene is the bundled 40-disc bin (soft contacts), settled by t = 0.15 s; the rollout the
gradient goes through starts there (``start``). Targets are made by silojax at known k*."""
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from silojax import calibrate as cal
from silojax.cli import main

KN_PP, KN_PW = 2.8322e3, 5.6645e3  # calibrate-bin.toml
TIED = (("contact.kn", "wall_contact.kn"),)


@pytest.fixture(scope="module")
def make():
    return cal.setup_factory({"scene": "calibrate-bin"}, Path("."))


def twin(problem, theta_star):
    """The problem with its target made by the same rollout at θ*."""
    _, (obs, diag) = cal.forward_fn(problem)(theta_star)
    assert int(diag["fail_code"]) == 0
    return cal.with_target(problem, obs)


@pytest.fixture(scope="module")
def settled(make):
    """Tied k_n, wall pressures over 4 ms of the settled bed, target at k*, start at 0.7 k*."""
    prob = cal.build_problem(make, groups=TIED, observable="walls", window=(0.15, 0.154), start=0.15)
    prob = twin(prob, prob.theta0)
    return prob.replace(theta0=prob.theta0 + np.log(0.7))


def test_ties_keep_the_scene_ratio_and_kt_follows_kn(settled):
    v = settled.values(settled.theta0)
    assert v["contact.kn"] == pytest.approx(0.7 * KN_PP, rel=1e-12)
    assert v["wall_contact.kn"] == pytest.approx(0.7 * KN_PW, rel=1e-12)
    p = cal.set_parameters(settled.params, {"contact.kn": 2 * KN_PP})
    assert float(p.pp.kt / p.pp.kn) == pytest.approx(2.5740e3 / KN_PP, rel=1e-12)
    # ζ held, so e is unchanged and η_n = 2ζ√(k m) grows as √k
    assert float(cal.law_value(p.pp, "restitution")) == pytest.approx(0.5, rel=1e-12)
    m = jnp.asarray(1e-4)
    assert float(p.pp.eta_n(m) / settled.params.pp.eta_n(m)) == pytest.approx(2**0.5, rel=1e-12)
    assert float(p.pw.kn) == pytest.approx(KN_PW)  # the other law untouched


def test_loss_gradient_matches_central_differences(settled):
    """Tight where the difference resolves the local derivative (h = 1e-5 in log k), and
    within 2 % at h = 1e-2 on this short window (the landscape is still smooth there)."""
    rows = {r["h"]: r for r in cal.gradient_check(settled, rel_steps=(1e-2, 1e-5))}
    assert abs(rows[1e-5]["autodiff"]) > 1e-3  # the loss does depend on k here
    assert rows[1e-5]["rel_error"] < 1e-6, rows
    assert rows[1e-2]["rel_error"] < 2e-2, rows


def test_separate_pair_and_wall_gradients(make):
    prob = cal.build_problem(make, groups=(("contact.kn",), ("wall_contact.kn",)), observable="walls",
                             window=(0.15, 0.154), start=0.15)
    prob = twin(prob, prob.theta0).replace(theta0=prob.theta0 + np.log([0.7, 1.4]))
    rows = cal.gradient_check(prob, rel_steps=(1e-5,))
    for r in rows:
        assert abs(r["autodiff"]) > 1e-4 and r["rel_error"] < 1e-5, rows


def test_twin_recovers_tied_stiffness_from_three_times_too_stiff(make):
    prob = cal.build_problem(make, groups=TIED, observable="walls", window=(0.15, 0.16), start=0.15,
                             bounds={"contact.kn": [2e2, 2e4]})
    prob = twin(prob, prob.theta0).replace(theta0=prob.theta0 + np.log(3.0))
    res = cal.fit(prob, steps=30, learning_rate=0.1, progress=False)
    assert res.values["contact.kn"] == pytest.approx(KN_PP, rel=0.05)
    assert res.values["wall_contact.kn"] == pytest.approx(KN_PW, rel=0.05)
    assert res.loss[0] > 1e-3 and min(res.loss) < 1e-3 * res.loss[0]
    assert len(res.history) >= 3 and all("gradient" in h and "wall_time_s" in h for h in res.history)


def test_lbfgs_recovers_tied_stiffness(make):
    prob = cal.build_problem(make, groups=TIED, observable="walls", window=(0.15, 0.16), start=0.15,
                             bounds={"contact.kn": [2e2, 2e4]})
    prob = twin(prob, prob.theta0).replace(theta0=prob.theta0 + np.log(0.4))
    res = cal.fit(prob, optimizer="lbfgs", steps=12, progress=False)
    assert res.values["contact.kn"] == pytest.approx(KN_PP, rel=0.01)
    assert res.converged and len(res.history) <= 13


def test_cd_profile_on_a_filling_silo():
    """The silo's hopper walls and gate (30 bins along C→D) through an inlet fill."""
    make = cal.setup_factory({"scene": "silo-fill-small"}, Path("."))
    prob = cal.build_problem(make, groups=TIED, observable="cd-profile", window=(0.3, 0.34))
    assert len(prob.observable.labels) == 30 and prob.scene.inlet_blocks is not None
    obs, P, diag = jax.jit(lambda th: cal.simulate(prob, th))(jnp.asarray(prob.theta0))
    assert int(diag["fail_code"]) == 0 and obs.shape == (30,)
    assert float(jnp.max(obs)) > 0  # discs have reached the hopper by 0.3 s


def test_a_fill_preset_calibrates_on_its_hopper_walls():
    make = cal.setup_factory({"preset": "thesis-fill", "options": {"n": 40, "variant": "fast", "t_end": 0.5,
                                                                  "rate": 172.0}, "every": 0.01}, Path("."))
    prob = cal.build_problem(make, groups=TIED, observable="walls", walls=["gate"], window=(0.0, 0.02))
    assert prob.scene.inlet_blocks is not None and prob.observable.labels == ("gate",) and prob.steps_per_sample > 1
    assert prob.values(prob.theta0)["contact.kn"] == pytest.approx(KN_PP, rel=1e-4)  # `fast`: Table 4.1 / 10
    with pytest.raises(cal.CalibrationError, match="allowed thesis-fill, thesis-discharge"):
        cal.setup_factory({"preset": "thesis-fil"}, Path("."))


def test_csv_time_series_target_unsorted_and_per_bin_coverage(make, tmp_path):
    f = tmp_path / "t.csv"
    times = 0.15 + 0.002 * np.arange(0, 6)
    rows = [f"{t:.3f},{b},{100 + b + 1000 * (t - 0.15):.6f}" for t in times[::-1] for b in range(8)]
    f.write_text("time,bin,pressure\n" + "\n".join(rows) + "\n")
    prob = cal.build_problem(make, groups=TIED, observable="segments", bins=[0, 5], window=(0.15, 0.16),
                             target=cal.read_target(f, 8), start=0.15)
    np.testing.assert_allclose(prob.target[:, 1], 105 + 1000 * (prob.sample_times[:5] - 0.15), rtol=1e-9)
    f.write_text("time,bin,pressure\n" + "\n".join(r for r in rows if not r.startswith("0.160,5")) + "\n")
    with pytest.raises(cal.CalibrationError, match="on sensor bin 5, not the window"):
        cal.build_problem(make, groups=TIED, observable="segments", bins=[0, 5], window=(0.15, 0.16),
                          target=cal.read_target(f, 8), start=0.15)


def test_ensemble_observable_is_the_mean_of_its_members(make):
    kw = dict(groups=TIED, observable="bin-mean", window=(0.0, 0.04))
    ens = cal.build_problem(make, seeds=2, **kw)
    assert ens.ensemble == 2
    one = [cal.problem_from_setups([make(s, None)], **kw) for s in (0, 1)]
    th = jnp.asarray(ens.theta0)
    o_ens = jax.jit(lambda t: cal.simulate(ens, t)[0])(th)
    o_each = [jax.jit(lambda t, p=p: cal.simulate(p, t)[0])(th) for p in one]
    assert float(jnp.max(jnp.abs(o_each[0] - o_each[1]))) > 1e-3  # the packings differ
    np.testing.assert_allclose(np.asarray(o_ens), 0.5 * np.asarray(o_each[0] + o_each[1]), rtol=1e-10)


def test_ensemble_with_cell_lists_stacks_and_equals_its_members():
    """100 discs use jax-md's cell list: the members' lists are brought to one slot count
    and cell capacity, and the batch-wide rebuild gives each member's own result."""
    from conftest import load_experiment

    raw = load_experiment("calibrate_stiffness").scene(100, 0.06, 0.0005, 0.1)
    make100 = cal.scene_factory(raw)
    kw = dict(groups=TIED, observable="bin-mean", window=(0.004, 0.01))
    ens = cal.build_problem(make100, seeds=2, **kw)
    assert ens.scene.neighbor == "cell-list" and ens.state.contacts.idx.ndim == 3
    th = jnp.asarray(ens.theta0)
    o_ens = jax.jit(lambda t: cal.simulate(ens, t)[0])(th)
    o_each = [jax.jit(lambda t, p=p: cal.simulate(p, t)[0])(th)
              for p in (cal.problem_from_setups([make100(s, None)], **kw) for s in (0, 1))]
    assert float(jnp.max(jnp.abs(o_each[0] - o_each[1]))) > 1.0
    np.testing.assert_allclose(np.asarray(o_ens), 0.5 * np.asarray(o_each[0] + o_each[1]), rtol=1e-10, atol=1e-9)


def test_stiff_bounds_get_a_stable_time_step(make):
    """An upper bound the scene's Δt cannot step is met with a smaller Δt, not an unstable run."""
    s = make(0, None)
    prob = cal.build_problem(make, groups=TIED, observable="bin-mean", window=(0.0, 0.01),
                             bounds={"contact.kn": [1e2, 1e7]})
    assert prob.scene.dt < s.scene.dt
    assert prob.report["stable"] and prob.report["dt"] <= prob.report["dt_stable"]
    assert prob.steps_per_sample * prob.scene.dt == pytest.approx(s.sample_every, rel=1e-12)


def test_csv_target_reads_and_errors_name_line_and_column(tmp_path):
    f = tmp_path / "t.csv"
    f.write_text("time,bin,pressure\n0.1,0,10.5\n0.1,2,3\n0.2,0,11\n")
    t, P = cal.read_target(f, n_bins=4)
    assert t.tolist() == [0.1, 0.2] and P.shape == (2, 4)
    assert P[0, 0] == 10.5 and P[0, 2] == 3 and np.isnan(P[1, 2]) and np.isnan(P[0, 3])
    f.write_text("time,bin,pressure\n0.1,0,10\n0.2,x,11\n")
    with pytest.raises(cal.CalibrationError, match=r"line 3, column 'bin': 'x' is not a whole number"):
        cal.read_target(f)
    f.write_text("t,bin,p\n0.1,0,1\n")
    with pytest.raises(cal.CalibrationError, match=r"line 1: .*lacks \['time', 'pressure'\]"):
        cal.read_target(f)
    f.write_text("time,bin,pressure\n0.1,9,1\n")
    with pytest.raises(cal.CalibrationError, match=r"bins up to 9; the scene has sensor bins 0..7"):
        cal.read_target(f, n_bins=8)


def _config(tmp_path, **kw):
    c = {"scene": "calibrate-bin", "target": str(tmp_path / "target.csv"), "observable": "bin-mean",
         "window": [0.0, 0.01], "parameters": ["contact.kn"]}
    c.update(kw)
    lines = ["[calibrate]"]
    for k, v in c.items():
        lines.append(f"{k} = {json.dumps(v) if not isinstance(v, dict) else _inline(v)}")
    (tmp_path / "c.toml").write_text("\n".join(lines) + "\n")
    return tmp_path / "c.toml"


def _inline(d):
    return "{ " + ", ".join(f'"{k}" = {json.dumps(v)}' for k, v in d.items()) + " }"


@pytest.mark.parametrize("kw, message", [
    ({"parameters": ["contact.kN"]}, "parameter 'contact.kN' cannot be fitted (did you mean 'contact.kn'?)"),
    ({"window": [0.0, 0.5]}, "window = [0.0, 0.5] s is outside the run [0, 0.25] s"),
    ({"bounds": {"contact.kn": [0.0, 1e4]}}, "bounds.contact.kn = [0.0, 10000.0]: allowed [lower, upper] with 0 < lower < upper"),
    ({"bounds": {"contact.kn": [1e4, 1e5]}}, "initial.contact.kn = 2832.2 is outside bounds"),
    ({"observable": "segments"}, "observable = 'segments' needs bins"),
    ({"optimiser": "adam"}, "calibrate.optimiser: unknown key (did you mean 'optimizer'?)"),
    ({"observable": "cd-profile"}, "needs the silo walls"),
])
def test_bad_configs_exit_2_with_the_field_named(tmp_path, capsys, kw, message):
    (tmp_path / "target.csv").write_text("time,bin,pressure\n" + "".join(
        f"{t:.3f},{b},100\n" for t in (0.002, 0.004, 0.006, 0.008, 0.01) for b in range(8)))
    assert main(["calibrate", str(_config(tmp_path, **kw)), "-o", str(tmp_path / "out"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_target_without_the_scenes_bins(tmp_path, capsys):
    (tmp_path / "target.csv").write_text("time,bin,pressure\n0.004,0,100\n0.008,0,100\n")
    assert main(["calibrate", str(_config(tmp_path)), "-o", str(tmp_path / "out"), "--no-progress"]) == 2
    assert "has no values for sensor bins [1, 2, 3, 4, 5, 6, 7]" in capsys.readouterr().err


def test_cli_round_trip_recovers_kn_from_a_run(tmp_path, capsys):
    """The README's fit.toml, as written: `silojax run` makes its target at k*, and
    `silojax calibrate` from 0.3 k* finds it (within 5 %; the README says 2,832.3 N/m)."""
    import re

    readme = (Path(cal.__file__).parents[1] / "README.md").read_text()
    (block,) = [b for b in re.findall(r"```toml\n(.*?)```", readme, flags=re.S) if "[calibrate]" in b]
    assert main(["run", str(Path(cal.__file__).parent / "scenes" / "calibrate-bin.toml"),
                 "-o", str(tmp_path / "target.h5"), "--no-progress"]) == 0
    cfg = tmp_path / "fit.toml"  # its target = "target.h5" is beside it
    cfg.write_text(block)
    assert main(["calibrate", str(cfg), "-o", str(tmp_path / "out"), "--no-progress"]) == 0
    d = json.loads((tmp_path / "out" / "result.json").read_text())
    assert d["parameters"]["contact.kn"] == pytest.approx(KN_PP, rel=0.05)
    assert d["parameters"]["wall_contact.kn"] == pytest.approx(KN_PW, rel=0.05)
    assert d["initial"]["contact.kn"] == pytest.approx(850.0) == pytest.approx(0.3 * KN_PP, rel=1e-3)
    assert d["loss"][0] > 1e-2 and min(d["loss"]) < 1e-4
    local = [r for r in d["gradient_check"] if r["h"] == 1e-5]
    assert local and all(r["rel_error"] < 1e-4 for r in local), d["gradient_check"]
    assert d["converged"] is True and d["wall_time_s"] > 0
    assert (tmp_path / "out" / "calibration.png").stat().st_size > 10_000
