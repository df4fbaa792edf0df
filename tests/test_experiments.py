"""The filling experiment's quick mode runs end to end and writes its figures and numbers
(the discharge experiments are in test_experiments_discharge.py, so that parallel workers
take one file each)."""
import json

import numpy as np
from conftest import load_experiment


def test_fill_angle_rate_quick(tmp_path):
    mod = load_experiment("fill_angle_rate")
    summary = mod.main(["--quick", "--results", str(tmp_path), "--no-progress"])
    out = tmp_path / "quick"
    for f in ("fig4_9_fast.png", "fig4_9_verbatim.png", "variants_a45_q60.png", "summary.md", "summary.json"):
        assert (out / f).stat().st_size > 0, f
    figs = {p.name for p in (out / "figures").glob("*.png")}
    for v, a, q in [("fast", 15, 30), ("fast", 45, 60), ("verbatim", 45, 60)]:
        assert f"{v}_a{a}_q{q}_fill_pattern.png" in figs and f"{v}_a{a}_q{q}_fill_pressure.png" in figs
    s = json.loads((out / "summary.json").read_text())
    assert len(s["cases"]) == 5 and s["variant_effect"]
    for c in s["cases"]:
        assert c["inserted"] == 40 and c["refused_ml"] == 0
        assert c["mean_hopper_pressure_Pa"] > 0 and c["mean_gate_pressure_Pa"] > 0
    # where the bed is at rest by the end, the walls carry its weight; at 30 ml/s the last
    # discs land ~0.3 s before the end and the bed still moves (its force is then not static)
    rest = [c for c in s["cases"] if c["balance_final"]["kinetic_energy_J"] < 1e-9]
    assert len(rest) >= 3, [c["balance_final"] for c in s["cases"]]
    for c in rest:
        assert abs(c["balance_final"]["relative_error"]) < 1e-3, c
    # the thesis's findings that 40 discs can show hold at both angles: a faster inlet presses
    # harder on the gate (measured +12 % at both angles), and the pressure fluctuates early and
    # settles as the bed rises (after/early 0.43 to 0.55)
    by = {}
    for f in s["findings"]:
        by.setdefault(f["finding"], []).append(f)
    assert len(by["higher Q -> higher base pressure"]) == 2 and len(by["fluctuates early, settles as the bed rises"]) >= 2
    for name in ("higher Q -> higher base pressure", "fluctuates early, settles as the bed rises"):
        assert all(f["holds"] for f in by[name]), by[name]
    # "larger angle -> higher base pressure" is beyond the quick scale: with 40 discs it comes
    # out the other way (measured 166 vs 151 Pa at 15 vs 45 degrees, 30 ml/s), within what one
    # packing of so few discs moves; it is computed here and checked by the full run only
    assert len(by["larger angle -> higher base pressure"]) == 2
    assert np.isfinite(summary["variant_effect"][0]["relative_difference_of_means"])
