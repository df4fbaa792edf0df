"""The three discharge experiments' quick modes run end to end and write their figures and
numbers."""
import numpy as np
import pytest
from conftest import load_experiment


def test_discharge_experiments_quick(tmp_path):
    """The three discharge experiments in one results folder: the pressure study reuses the
    pattern study's runs and the rate study its cached bed."""
    args = ["--quick", "--results", str(tmp_path), "--no-progress"]
    s = load_experiment("discharge_patterns").main(args)
    out = tmp_path / "quick"
    for f in ("fig4_15.png", "summary.md", "summary.json"):
        assert (out / f).stat().st_size > 0, f
    figs = {p.name for p in (out / "figures").glob("*.png")}
    for case in ("varied_a30_D0.03", "varied_a60_D0.03", "constant_a30_D0.03"):
        for kind in ("pattern", "pressure", "fields"):
            assert f"{case}_{kind}.png" in figs, (case, kind)
    assert "varied_a15_D0.01_arch.png" in figs  # the outlet under two diameters arches
    by = {(c["mode"], c["angle"]): c for c in s["cases"]}
    assert by[("varied", 15.0)]["arched"] and not by[("varied", 30.0)]["arched"]
    for k in (("varied", 30.0), ("varied", 60.0)):
        c = by[k]
        assert c["removed"] + c["in_silo"] == 150 and c["steady_rate"]["rate_kg_s"] > 0
        assert sum(c["zones"]["fractions"].values()) == pytest.approx(1.0)
    assert by[("constant", 30.0)]["in_silo"] == 150
    # the finding the quick silo shows whatever its packing holds: an outlet under two
    # diameters arches. "A steeper hopper discharges faster" is computed here and checked by
    # the full run only: with 150 discs over 0.25 s the steady rate's window is a few tens of
    # discs, and the packing's last bits decide it (60 vs 30 degrees, measured 0.077 vs
    # 0.059 kg/s with one order of the contact sums, 0.056 vs 0.061 kg/s with another)
    found = {f["finding"].split(" (")[0]: f for f in s["findings"]}
    assert found["stable arch at 15 deg, D = 0.04 m"]["holds"], found
    steep = found["steeper angle -> faster discharge"]
    assert steep["angles"] == [30.0, 60.0] and all(r > 0 for r in steep["rates_kg_s"]), steep

    p = load_experiment("discharge_pressure").main(args)
    for f in ("fig4_20.png", "fig4_27.png", "fig4_19_26.png", "pressure_summary.md"):
        assert (out / f).stat().st_size > 0, f
    assert len(p["cases"]) == 4 and all(c["mean_hopper_pressure_Pa"] > 0 for c in p["cases"])
    # the pressure findings are the numbers behind them, compared as the thesis compares them;
    # whether they hold is the full run's question: the quick silo's hopper pressures come from
    # 150 discs over a few tenths of a second, where one force chain moves them by tens of %
    varied = sorted([c for c in p["cases"] if c["mode"] == "varied"], key=lambda c: c["angle"])
    pf = {f["finding"].split(" (")[0]: f for f in p["findings"]}
    steeper = pf["steeper angle -> lower mean hopper pressure"]
    assert steeper["angles"] == [c["angle"] for c in varied] and len(varied) >= 2
    assert steeper["mean_hopper_pressure_Pa"] == [c["mean_hopper_pressure_Pa"] for c in varied]
    assert steeper["holds"] == (steeper["mean_hopper_pressure_Pa"][-1] < steeper["mean_hopper_pressure_Pa"][0])
    constant = [f for f in p["findings"] if f["finding"].startswith("constant mass-flow")]
    assert constant and all(f["holds"] == (f["constant_Pa"] > f["varied_Pa"]) for f in constant)
    for f in constant:
        assert f["constant_Pa"] == next(c["mean_hopper_pressure_Pa"] for c in p["cases"]
                                        if c["mode"] == "constant" and c["angle"] == f["angle"])

    r = load_experiment("discharge_rate").main(args)
    assert (tmp_path / "quick_rate" / "beverloo.png").stat().st_size > 0
    fit = r["fit"]
    assert fit is not None and np.isfinite(fit["C"]) and fit["C"] > 0 and 0 < fit["r2_linearised"] <= 1
    rates = [c["steady_rate"]["rate_kg_s"] for c in r["cases"]]
    assert np.all(np.diff(rates) > 0)  # a wider outlet discharges faster
