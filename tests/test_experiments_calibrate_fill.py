"""The calibration experiment's quick mode, its filling-silo and ALE parts (a file of their
own so that a parallel worker takes them beside the bin part)."""
import json

from conftest import load_experiment


def test_calibrate_stiffness_quick_fill_and_air(tmp_path):
    mod = load_experiment("calibrate_stiffness")
    mod.main(["--quick", "--out", str(tmp_path), "--parts", "fill,air"])
    s = json.loads((tmp_path / "summary.json").read_text())
    # a filling silo: the gradient through the whole fill is useless (chaos: orders of
    # magnitude off at every step), through a 20 ms window from a fixed state it is the
    # local derivative, and a fit on that window recovers k_n
    fill = {r["case"]: r for r in s["fill"]["honesty"] if r["h"] == 1e-5}
    whole = next(v for k, v in fill.items() if "whole" in k)
    assert whole["rel_error"] > 10
    assert fill["fill, truncated 20 ms"]["rel_error"] < 1e-2
    assert all(abs(r["error"]) < 0.05 for r in s["fill"]["fits"]), s["fill"]["fits"]
    # through the ALE air step: the gradient matches central differences, and the inflow
    # speed and the wall-repulsion stiffness are each recovered from the hopper-wall pressure
    for r in s["air"]:
        assert r["gradient_rel_error"] < 1e-3, r
        assert abs(r["error"]) < 0.05, r
