"""The calibration experiment's quick mode, its filling-silo and ALE parts (a file of their
own so that a parallel worker takes them beside the bin part)."""
import json

import numpy as np
from conftest import load_experiment


def test_calibrate_stiffness_quick_fill_and_air(tmp_path):
    mod = load_experiment("calibrate_stiffness")
    mod.main(["--quick", "--out", str(tmp_path), "--parts", "fill,air"])
    s = json.loads((tmp_path / "summary.json").read_text())
    # a filling silo: the gradient through the whole fill is useless (chaos: orders of
    # magnitude off at every step), through a 20 ms window from a fixed state it is the
    # local derivative (measured 9.2e-4 and, with the pair sums in another order, 2.2e-4).
    # A fit on that window is only checked to end nearer k_n than it started: at 30 discs
    # whether it recovers k_n depends on the packing's last bits (from 2x: -0.3 % with one
    # order of the pair sums, +41 % with the other; experiments/calibrate_stiffness.py says
    # more), so the claim of recovery is the full run's.
    fill = {r["case"]: r for r in s["fill"]["honesty"] if r["h"] == 1e-5}
    whole = next(v for k, v in fill.items() if "whole" in k)
    assert whole["rel_error"] > 10
    assert fill["fill, truncated 20 ms"]["rel_error"] < 1e-2
    for r in s["fill"]["fits"]:
        assert np.isfinite(r["error"]) and abs(r["error"]) < abs(r["start"] - 1), r
    # through the ALE air step: the gradient matches central differences, and the inflow
    # speed and the wall-repulsion stiffness are each recovered from the hopper-wall pressure
    for r in s["air"]:
        assert r["gradient_rel_error"] < 1e-3, r
        assert abs(r["error"]) < 0.05, r
