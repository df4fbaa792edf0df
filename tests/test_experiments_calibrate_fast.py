"""The practical calibration (experiments/calibrate_fast.py): a parameter of the fast variant
(its friction, its restitution, its softening or its damping ratio) fitted against verbatim's wall pressures by a batched grid,
on the quick 40-disc silo."""
import json

import numpy as np
import pytest
from conftest import load_experiment


def test_refine_finds_the_vertex_of_a_parabola_in_log_e():
    mod = load_experiment("calibrate_fast")
    e = np.array([0.3, 0.01, 0.15, 0.05])  # any order
    J = (np.log(e) - np.log(0.07)) ** 2 + 0.01
    assert mod.refine(e, J) == pytest.approx(0.07, rel=1e-9)
    assert mod.refine(e, -J) == 0.01  # best at an end of the grid: the end itself
    # a kink at 0.05 (losses 0.3, 0.1, 0.2 around it): the vertex between its neighbours
    J3 = np.array([0.3, 0.1, 0.2])
    x = np.log([0.01, 0.05, 0.15])
    c2, c1, _ = np.polyfit(x, J3, 2)
    assert mod.refine(np.array([0.01, 0.05, 0.15]), J3) == pytest.approx(np.exp(-c1 / (2 * c2)))
    assert 0.01 < mod.refine(np.array([0.01, 0.05, 0.15]), J3) < 0.15
    # in x itself (the friction's grid): the vertex of a parabola in μ
    mu = np.array([0.6, 0.2, 0.45, 0.33])
    assert mod.refine(mu, (mu - 0.4) ** 2, log=False) == pytest.approx(0.4, rel=1e-9)


def test_means_over_packings_and_their_errors():
    mod = load_experiment("calibrate_fast")
    a = dict.fromkeys(mod.MEASURES, 1.0)
    b = dict.fromkeys(mod.MEASURES, 3.0)
    m = mod.mean_measures([a, b])
    assert m == dict.fromkeys(mod.MEASURES, 2.0)
    err = mod.errors(m, a)
    assert err == dict.fromkeys(mod.MEASURES, 1.0) and mod.loss(err) == pytest.approx(1.0)

@pytest.mark.parametrize("parameter", ["friction", "restitution", "softening", "damping_ratio"])
def test_calibrate_fast_quick(tmp_path, parameter):
    """The quick run is a twin (the target made by fast at the twin's value): the grid finds
    that value, its batch member reproduces the single target run, and the fitted run repeats it."""
    mod = load_experiment("calibrate_fast")
    s = mod.main(["--quick", "--parameter", parameter, "--out", str(tmp_path), "--no-progress"])
    for f in ("summary.json", "summary.md", "calibrate_fast.png"):
        assert (tmp_path / f).stat().st_size > 0, f
    assert json.loads((tmp_path / "summary.json").read_text())["fitted"]["value"] == s["fitted"]["value"]
    assert all(s["target"]["measures"][w] > 0 for w in mod.WALLS)  # the bed rests on the hopper and gate
    default, twin = mod.PARAMETERS[parameter][:2]
    grid = {g["value"]: g for g in s["grid"]}
    assert set(grid) == {twin, default}
    for g in grid.values():
        assert g["loss"] == pytest.approx(np.sqrt(np.mean([g["error"][k] ** 2 for k in mod.FITTED])))
    # a case of a vmapped batch follows its own run (to round-off), so the twin's value has no
    # misfit and the variant's has one; the fit is the twin's value, and its own run is the target's
    assert grid[twin]["loss"] < 1e-8 < 1e-3 < grid[default]["loss"]
    assert s["fitted"]["value"] == twin
    assert s["fitted"]["loss"] < 1e-12 and s["goal_met"]
    assert s["target_dt"] == s["fast_dt"] and s["target_steps"] == s["fast_steps"]
    if parameter == "softening":  # each value its own batch at its own Δt ∝ √(softening / k_n)
        assert s["grid_batches"] == 2
        assert grid[twin]["dt"] / grid[default]["dt"] == pytest.approx(np.sqrt(twin / default), rel=0.05)
        for g in grid.values():  # no timing asserted: the speed-up is the ratio of the recorded wall times
            assert g["speedup"] == pytest.approx(s["target_wall_time_s"] / g["wall_time_s"], rel=1e-12)


def test_the_noise_of_an_error_is_the_packings_spread():
    """The pooled spread is the sample standard deviation of x / x̄ (one group: numpy's, ddof 1);
    the error of two means over S packings carries σ√(2/S); the goal's verdict weighs the error
    against 2σ, and the packings that would decide it follow from the same bound."""
    mod = load_experiment("calibrate_fast")
    xs = [0.9, 1.0, 1.2]
    group = [dict.fromkeys(mod.MEASURES, x) for x in xs]
    sig, dof = mod.spread([group, group[:1]])  # a one-packing group adds nothing
    r = np.array(xs) / np.mean(xs)
    assert dof == 2 and sig["left hopper"] == pytest.approx(np.std(r, ddof=1), rel=1e-12)
    two = [dict.fromkeys(mod.MEASURES, 1.0), dict.fromkeys(mod.MEASURES, 1.1)]
    sig2, dof2 = mod.spread([group, two])  # pooled: the squared deviations over the dof
    d2 = np.sum((np.array([1.0, 1.1]) / 1.05 - 1) ** 2)
    assert dof2 == 3 and sig2["gate"] == pytest.approx(np.sqrt((np.sum((r - 1) ** 2) + d2) / 3), rel=1e-12)
    assert mod.spread([group[:1]]) == ({}, 0)
    se = mod.error_noise(dict.fromkeys(mod.MEASURES, 0.06), 2)
    assert se["C→D mean"] == pytest.approx(0.06)
    err = dict.fromkeys(mod.MEASURES, 0.0)
    assert mod.verdict(err, dict.fromkeys(mod.MEASURES, 0.02)) == "met"  # 0 + 2·2 % < 5 %
    assert mod.verdict(err, se) == "within the noise"  # 2·6 % > 5 %
    assert mod.verdict(dict.fromkeys(mod.MEASURES, 0.2), se) == "missed"  # 20 % − 12 % > 5 %
    assert mod.verdict(err, {}) == "met" and mod.verdict(dict.fromkeys(mod.MEASURES, 0.06), {}) == "missed"
    # |e| = 1 %, σ = 5 %: 2σ√(2/S) < 4 % needs S > 2·(10/4)² = 12.5
    e1, s5 = dict.fromkeys(mod.MEASURES, 0.01), dict.fromkeys(mod.MEASURES, 0.05)
    assert mod.packings_needed(e1, s5) == 13
    assert mod.verdict(e1, mod.error_noise(s5, 13)) == "met" and mod.verdict(e1, mod.error_noise(s5, 12)) != "met"
    assert mod.packings_needed(dict.fromkeys(mod.MEASURES, 0.05), sig) == float("inf")
    assert mod.packings_needed(err, {}) is None


def test_packings_added_in_another_batch_weigh_by_their_own_batch():
    """Raising --seeds over results that exist runs the new packings as a batch of their own:
    each case's time is its batch's over its cases, so a target of 2 + 4 packings (batches of
    1,349 s and 2,400 s) costs their mean per packing, not the first batch over 6."""
    mod = load_experiment("calibrate_fast")
    two, four = 1349.0 / 2, 2400.0 / 4
    cases = [(None, {"wall_time_s": two, "batch_wall_time_s": 1349.0})] * 2 + \
        [(None, {"wall_time_s": four, "batch_wall_time_s": 2400.0})] * 4
    assert mod.per_case_wall(cases) == pytest.approx((2 * two + 4 * four) / 6, rel=1e-12)
    assert mod.per_case_wall(cases[:2]) == pytest.approx(1349.0 / 2, rel=1e-12)
