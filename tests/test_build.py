"""``silojax.config.build``: one way to build a run from a preset, a scene file (path or
bundled name) or the scene file's tables as a dict, and the errors that say which is which."""
from pathlib import Path

import numpy as np
import pytest
from test_scenefile import BASE

from silojax.config import scenefile
from silojax.config.build import build, kind
from silojax.config.scenefile import SceneError
from silojax.dem.setup import Setup


def test_a_file_its_tables_and_its_bundled_name_build_the_same_run(tmp_path):
    (tmp_path / "s.toml").write_text(BASE)
    by_path = build(tmp_path / "s.toml", overrides=["scene.t_end=0.02"])
    by_dict = build(scenefile.read_toml(tmp_path / "s.toml"), overrides=["scene.t_end=0.02"], base=tmp_path)
    for s in (by_path, by_dict):
        assert isinstance(s, Setup) and s.t_end == 0.02
    assert by_path.scene == by_dict.scene
    np.testing.assert_array_equal(np.asarray(by_path.state.position), np.asarray(by_dict.state.position))
    assert float(by_dict.params.pp.kn) == 1e4
    bundled = build("calibrate-bin")
    assert bundled.scene == build(scenefile.bundled("calibrate-bin")).scene
    assert kind("calibrate-bin") == kind(tmp_path / "s.toml") == "scene file" and kind({}) == "tables"


def test_a_preset_with_its_options_and_the_errors_that_name_what_belongs_where(tmp_path):
    s = build("thesis-fill", {"angle": 30.0, "n": 40, "t_end": 0.05, "variant": "fast"})
    assert s.config["silo"]["angle"] == 30.0 and s.scene.n == 40 and kind("thesis-fill") == "preset"
    with pytest.raises(SceneError, match="preset thesis-fill: .*angle"):
        build("thesis-fill", {"angle": 95.0, "n": 40})
    with pytest.raises(SceneError, match="preset thesis-fill takes no option 'wobble'; its options: angle"):
        build("thesis-fill", {"wobble": 1})
    assert build("thesis-fill", {"n": 40, "t_end": 0.05, "every": 0.01, "variant": "fast"}).sample_every == 0.01
    with pytest.raises(SceneError, match="is a preset: give its name as a str"):
        kind(Path("thesis-fill"))
    with pytest.raises(SceneError, match="is not a file"):
        kind(tmp_path)
    with pytest.raises(SceneError, match="not int 3"):
        kind(3)
    with pytest.raises(SceneError, match="overrides .* are for scene files"):
        build("thesis-fill", overrides=["scene.t_end=1"])
    with pytest.raises(SceneError, match="options .* are for presets"):
        build("demo-bin", {"angle": 30.0})
    with pytest.raises(SceneError, match="neither a scene file nor a preset; presets: thesis-fill"):
        build("no-such-thing")


def test_preset_records_are_the_one_home_of_keywords_and_defaults(tmp_path):
    """``silo_fill``/``silo_discharge`` take the fields of their records as keywords (with the
    inlet_/outlet_ prefixes on the block settings) and build what the records build."""
    from silojax.silo import presets

    g = presets.SiloSpec(angle=30.0, n=40, variant="fast")
    run = presets.RunOptions(t_end=0.05, sample_every=0.01)
    by_records = presets.fill(g, presets.InletBand(rate=100.0, tries=12), run)
    by_keywords = presets.silo_fill(30.0, 100.0, n=40, variant="fast", t_end=0.05, sample_every=0.01, inlet_tries=12)
    assert by_records.scene == by_keywords.scene and by_records.scene.inlet_blocks.tries == 12
    assert by_records.config == by_keywords.config and by_records.config["inlet"]["rate"] == 100.0
    with pytest.raises(TypeError, match="unknown keyword.*'tries'.*allowed: .*inlet_tries"):
        presets.silo_fill(tries=3)
    d = presets.silo_discharge(45.0, n=30, width=0.1, height=0.3, variant="fast", t_end=0.05, outlet=0.03,
                               outlet_tries=2, bed_cache=tmp_path)
    assert d.scene.outlet_blocks.tries == 2 and d.config["mode"] == "varied" and str(tmp_path) in d.bed_path
    assert presets.defaults("thesis-fill")["outlet"] == presets.FILL[0].outlet == 0.08
    assert presets.defaults("thesis-discharge")["outlet"] == presets.DISCHARGE[0].outlet == 0.06
    assert presets.defaults("thesis-discharge")["t_end"] == 100.0 and presets.defaults("thesis-fill")["every"] == 0.2
    assert "outlet_tries" in presets.keywords("thesis-discharge") and "rate" not in presets.keywords("thesis-discharge")


def test_a_preset_sets_the_implicit_dashpots_cg_iterations_and_checks_them(tmp_path):
    """``cg_iterations`` reaches the scene and, under the implicit dashpot, the record (a scene
    file's [scene] key of the same range), and a value outside the range is an error naming it."""
    from silojax.dem.model import CG_ITERATIONS, CG_ITERATIONS_RANGE
    from silojax.silo import presets

    kw = dict(n=40, variant="fast", t_end=0.05, sample_every=0.01, integrator="implicit-dashpot")
    assert presets.silo_fill(30.0, 100.0, **kw).scene.cg_iterations == CG_ITERATIONS
    s = presets.silo_fill(30.0, 100.0, cg_iterations=4, **kw)
    assert s.scene.cg_iterations == 4 and s.config["scene"]["cg_iterations"] == 4
    # velocity Verlet has no CG: its record leaves the number out rather than state one it ignores
    assert "cg_iterations" not in presets.silo_fill(30.0, 100.0, **{**kw, "integrator": "velocity-verlet"}).config["scene"]
    d = presets.silo_discharge(45.0, n=30, width=0.1, height=0.3, variant="fast", t_end=0.05, outlet=0.03,
                               cg_iterations=5, bed_cache=tmp_path)
    assert d.scene.cg_iterations == 5
    for bad in (0, CG_ITERATIONS_RANGE[1] + 1, 2.5):
        with pytest.raises(ValueError, match=rf"cg_iterations = {bad}: allowed integers in \[1, 200\]"):
            presets.silo_fill(30.0, 100.0, cg_iterations=bad, **kw)


def test_fast_laws_soften_the_dashpot_with_the_springs_at_the_tables_relaxation_time():
    """``fast_laws(dashpot=s)``: Table 4.1's η_n over s, so at s = the softening each law's
    relaxation time η_n / k_n is the table's, and its damping ratio the table's over √s."""
    from silojax.dem import materials
    from silojax.silo import presets

    table = materials.thesis_table_4_1()
    laws = presets.fast_laws(dashpot=10.0)
    m = 3e-4  # kg, any mass: ζ = η / (2 √(k m)) for each
    for law, t in zip(laws, table):
        assert not law.damping_is_ratio
        assert float(law.damping) / float(law.kn) == pytest.approx(float(t.damping) / float(t.kn), rel=1e-12)
        zeta = lambda L: float(L.damping) / (2 * np.sqrt(float(L.kn) * m))  # noqa: E731
        assert zeta(law) == pytest.approx(zeta(t) / np.sqrt(10.0), rel=1e-12)
    assert float(presets.fast_laws(dashpot=20.0)[0].damping) == pytest.approx(float(table[0].damping) / 20, rel=1e-12)
    with pytest.raises(ValueError, match="damping_ratio or dashpot, not both"):
        presets.fast_laws(damping_ratio=2.0, dashpot=10.0)
