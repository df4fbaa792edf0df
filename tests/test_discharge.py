"""Discharge (thesis §4.3.2): mass accounting in both modes, the arch detector, the measured
rate against the counted removals, the settled bed and its cache, and the Beverloo fit.

One small silo (W = 0.1 m, 150 discs of 6 mm) serves every case: narrow (D = 0.01 m, under
two diameters) and wide (D = 0.04 m) outlets and both modes share one compiled scene, since
the outlet width is a wall position and the mode a traced flag.
"""
import numpy as np
import pytest

from silojax import io
from silojax.dem import discharge
from silojax.silo import bed, flow, presets
from silojax.silo import geometry as silo

SMALL = dict(width=0.1, height=0.3, n=150, variant="fast", radii=(0.003,), fractions=(1.0,),
             sample_every=0.05, settle_time=1.0, arch_window=0.3)


def _setup(tmp, outlet, mode="varied", t_end=1.0):
    return presets.silo_discharge(45.0, mode, outlet=outlet, t_end=t_end, bed_cache=tmp / "beds", **SMALL)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("discharge")
    out = {}
    for name, D, mode, t_end in [("narrow", 0.01, "varied", 1.0), ("wide", 0.04, "varied", 1.0),
                                 ("constant", 0.04, "constant", 0.5)]:
        s = _setup(tmp, D, mode, t_end)
        r = s.run(out=tmp / f"{name}.h5", progress=False, log=None)
        out[name] = (s, r, io.read_results(tmp / f"{name}.h5"))
    out["tmp"] = tmp
    return out


def test_scenes_are_shared(runs):
    scenes = {runs[k][0].scene for k in ("narrow", "wide", "constant")}
    assert len(scenes) == 1  # one compile for both outlets and both modes


def test_mass_accounting_varied(runs):
    s, r, d = runs["wide"]
    n0 = SMALL["n"]
    assert np.all(d["counts/active"] + d["outlet/removed"] == n0)
    m0 = d["outlet/mass_in_silo"][0] + d["outlet/removed_mass"][0]
    np.testing.assert_allclose(d["outlet/mass_in_silo"] + d["outlet/removed_mass"], m0, rtol=1e-12)
    assert d["time"][0] == 0.0 and d["outlet/removed"][0] == 0  # the bed at t = 0 is the first sample
    assert r.stopped == "the silo is empty" and d["outlet/removed"][-1] == n0


def test_constant_mode_keeps_the_count(runs):
    s, r, d = runs["constant"]
    n0 = SMALL["n"]
    assert np.all(d["counts/active"] + d["outlet/waiting"] == n0)
    assert np.all(d["outlet/reentered"] == d["outlet/removed"] - d["outlet/waiting"])
    assert d["outlet/removed"][-1] > 60  # it flowed
    # re-entered discs take their own colour and keep it (a disc may come round more than once)
    back = d["particles/layer"] == discharge.REENTERED
    assert 0 < back[-1].sum() <= d["outlet/reentered"][-1]
    assert np.all(back[1:] >= back[:-1])
    assert r.stopped is None


def test_removals_match_the_state(runs):
    """The counter against the particles themselves: the discs that went from active to
    parked between two samples are exactly the new removals."""
    _, _, d = runs["wide"]
    act = d["particles/active"]
    left = np.sum(act[:-1] & ~act[1:], axis=1)
    np.testing.assert_array_equal(left, np.diff(d["outlet/removed"]))
    assert np.all(d["particles/position"][1:][~act[1:]][:, 0] > 0.1)  # parked outside the silo


def test_rate_equals_counted_removals(runs):
    _, _, d = runs["wide"]
    sr = flow.steady_rate(d)
    t0, t1 = sr["window_s"]
    i0, i1 = np.searchsorted(d["time"], [t0, t1])
    counted = (d["outlet/removed"][i1] - d["outlet/removed"][i0]) / (d["time"][i1] - d["time"][i0])
    assert sr["rate_particles_s"] == pytest.approx(counted, rel=0.15)
    m = d["outlet/removed_mass"]
    mass_each = np.pi * 0.003**2 * 7.5e-3 * 1033.0
    np.testing.assert_allclose(m, d["outlet/removed"] * mass_each, rtol=1e-12)
    assert sr["rate_kg_s"] == pytest.approx(sr["rate_particles_s"] * mass_each, rel=1e-9)


def test_arch_over_a_narrow_outlet(runs):
    s, r, d = runs["narrow"]
    assert r.stopped is not None and r.stopped.startswith("flow stopped")
    rep = flow.arch_report(d)
    assert rep["arched"] and rep["remaining"] > 0
    c = np.asarray(rep["chain_positions"])
    a, b = d["walls/a"], d["walls/b"]
    R = 0.003
    # the chain's ends touch the two hopper walls and it spans the outlet
    assert flow.wall_distance(c[:1], a[1], b[1])[0] < 1.05 * R
    assert flow.wall_distance(c[-1:], a[3], b[3])[0] < 1.05 * R
    assert c[0, 0] < b[1][0] and c[-1, 0] > a[3][0]
    assert np.all(np.linalg.norm(np.diff(c, axis=0), axis=1) < 2 * R * 1.05)


def test_no_arch_over_a_wide_outlet(runs):
    _, r, d = runs["wide"]
    assert not flow.arch_report(d)["arched"]
    # mid-discharge, chains across the outlet form and break in the flowing bed, but the
    # flow has not stopped: no arch
    i = int(np.argmin(np.abs(d["counts/active"] - SMALL["n"] // 2)))
    assert not flow.arch_report(d, sample=i)["arched"]


def test_bed_is_cached_and_banded(runs):
    s, _, d = runs["wide"]
    tmp = runs["tmp"]
    again = _setup(tmp, 0.04)
    st = again.make_bed(progress=False, log=None)  # from the cache: no settling
    np.testing.assert_array_equal(np.asarray(st.position), d["particles/position"][0])
    layer, y = d["particles/layer"][0], d["particles/position"][0][:, 1]
    np.testing.assert_array_equal(layer, np.floor(y / silo.BAND).astype(int) % 2)
    assert s.bed_report["settled"] and s.bed_report["rms_speed"] < bed.V_SETTLE


def test_a_discharge_sweep_equals_its_single_runs(runs):
    """Both modes of the wide outlet as one batch (``silojax.sweep``, the bed loaded from the
    cache both single runs used): over the first 0.1 s, while 24 discs leave (and, constant,
    come back at the top, so the cases differ and the batch-wide rebuild is taken for both),
    each case equals its single run to round-off grown by the flow's chaos. The batched
    program sums the contact forces in another order than the single one (a vmapped
    reduction over the slots), and a rebuild taken for the other case reorders the slots, so
    the two part in the last bits and the parting grows: measured at 0.05 s 1.1e-13 m in the
    positions, 6e-11 m/s in the velocities and 1.1e-8 Pa (of 2,400) in the pressures; at
    0.1 s 8.3e-10 m, 2.5e-7 m/s and 1.7e-4 Pa, a growth of about 7,000 in 0.05 s. Inside a
    contact a position error δx is a velocity error ω δx (ω = √(k/m) ≈ 3e3 /s here), so
    velocities part sooner. The tolerances are about 10× those, per sample: tight at
    0.05 s, where a different law or a wrong case would show at once, and the grown ones at
    0.1 s; the discharged counts are equal throughout."""
    from silojax import sweep

    tmp = runs["tmp"]
    setups = [_setup(tmp, 0.04, mode, t_end=0.1) for mode in ("varied", "constant")]
    b, until = sweep.prepare(setups, [{"mode": "varied"}, {"mode": "constant"}], progress=False, log=None)
    res = sweep.run(b, tmp / "sweep", until=until, record_start=True, progress=False, log=None)
    got = [io.read_results(c.path) for c in res.cases]
    for d, name in zip(got, ("wide", "constant")):
        want = runs[name][2]
        k = len(d["time"])
        assert k == 3 and np.array_equal(d["time"], want["time"][:k])
        # (per sample: t = 0, 0.05, 0.1 s; the pressures relative to their largest)
        for key, tols in (("particles/position", (0, 1e-12, 1e-8)), ("particles/velocity", (0, 1e-9, 3e-6)),
                          ("walls/pressure", (0, 5e-11, 1e-6)), ("outlet/removed", (0, 0, 0))):
            scale = np.abs(want[key]).max() if key == "walls/pressure" else 1.0
            for i, tol in enumerate(tols):
                np.testing.assert_allclose(d[key][i], want[key][i], rtol=0, atol=tol * scale,
                                           err_msg=f"{name} {key} at t = {d['time'][i]:.3g} s")
    assert got[0]["outlet/removed"][-1] > 0 and got[1]["outlet/reentered"][-1] > 0
    assert np.abs(got[0]["particles/position"][-1] - got[1]["particles/position"][-1]).max() > 1e-3


def test_bad_input_is_named(tmp):
    with pytest.raises(ValueError, match="mode = 'sideways'"):
        presets.silo_discharge(30.0, "sideways", bed_cache=tmp)
    with pytest.raises(ValueError, match="outlet"):
        presets.silo_discharge(30.0, outlet=0.5, bed_cache=tmp)
    with pytest.raises(ValueError, match="too small|do not fit"):
        presets.silo_discharge(30.0, n=40000, width=0.4, height=3.0, bed_cache=tmp, variant="fast")


def test_beverloo_fit_recovers_c_and_k():
    rho_b, d, t = 850.0, 6.75e-3, 7.5e-3
    D = np.array([0.03, 0.04, 0.06, 0.08, 0.1])
    W = 0.9 * rho_b * np.sqrt(9.81) * (D - 1.4 * d) ** 1.5 * t
    f = flow.beverloo_fit(D, W, bulk_density=rho_b, diameter=d, thickness=t)
    assert f["C"] == pytest.approx(0.9, rel=1e-9) and f["k"] == pytest.approx(1.4, rel=1e-9)
    assert f["r2_linearised"] == pytest.approx(1.0) and f["rel_rms_error"] < 1e-9
    with pytest.raises(ValueError, match="at least 3 outlets"):
        flow.beverloo_fit(D[:2], W[:2], bulk_density=rho_b, diameter=d, thickness=t)


def test_zone_rule_on_a_made_up_field():
    y, x = np.mgrid[0:4, 0:3].astype(float)
    u = np.zeros_like(x)
    v = -np.full_like(x, 0.01)  # plug: the upper rows move down at 1 cm/s
    v[0, 1] = -0.05  # pipe over the outlet
    u[1, 0], v[1, 0] = 0.008, -0.004  # sliding sideways into it
    v[0, 0] = v[0, 2] = -0.001  # dead corners
    z = flow.classify_zones({"x": x, "y": y, "u": u, "v": v})
    assert z["plug_speed"] == pytest.approx(0.01)
    assert z["zone"][0, 1] == flow.PIPE and z["zone"][1, 0] == flow.PIPE_FEED
    assert z["zone"][0, 0] == flow.STAGNANT and z["zone"][3, 2] == flow.PLUG


def test_cli_knows_the_discharge_preset(capsys, tmp, monkeypatch):
    from silojax import cli

    monkeypatch.chdir(tmp)
    rc = cli.main(["info", "thesis-discharge", "--angle", "30", "--mode", "constant", "--variant", "fast",
                   "-n", "500"])
    out = capsys.readouterr().out
    assert rc == 0 and "discharge: constant mass-flow through D = 0.06 m" in out
    assert cli.main(["info", "thesis-discharge", "--rate", "32"]) == 2
    assert "takes no --rate" in capsys.readouterr().err
    assert cli.main(["info", "thesis-discharge", "--mode", "sideways", "-n", "500"]) == 2
    assert "mode = 'sideways'" in capsys.readouterr().err


def test_v_depth_of_a_band_that_sags_in_the_middle():
    """``flow.v_depth``: the band that started at mid-height, once 30 % of the mass has left,
    its discs near the walls 2 cm above those near the centre line (a V), gives 0.02 m at
    that sample's time; before that fraction has left, nothing."""
    W, band = 0.1, 0.05
    x = np.array([0.005, 0.015, 0.095, 0.085, 0.045, 0.055, 0.05, 0.03])
    y0 = np.array([0.07, 0.08, 0.07, 0.08, 0.07, 0.08, 0.02, 0.12])  # six in band 1 (the median one)
    y1 = y0 - np.array([0.01, 0.01, 0.01, 0.01, 0.03, 0.03, 0.0, 0.0])
    d = {"scene": {"silo": {"width": W}}, "time": np.array([0.0, 0.5, 1.0]),
         "particles/active": np.ones((3, 8), bool), "particles/position": np.stack([np.stack([x, y], 1)
                                                                                   for y in (y0, y0, y1)]),
         "outlet/removed_mass": np.array([0.0, 0.1, 0.4]), "outlet/mass_in_silo": np.array([1.0, 0.9, 0.6])}
    depth, t = flow.v_depth(d, 0.3, band)
    assert depth == pytest.approx(0.02) and t == 1.0
    assert np.isnan(flow.v_depth(d, 0.5, band)[0])
