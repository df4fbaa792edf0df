"""Discharge from a scene file (``[outlet]``): the bed settles on the closed gate and is
cached, the gate opens at t = 0, mass is accounted for in both modes, a ``[sweep]`` over the
mode shares one bed and equals its single runs, and bad tables are refused by name."""
import numpy as np
import pytest

from silojax import io
from silojax import sweep as sw
from silojax.config import scenefile
from silojax.config.scenefile import SceneError

# a small silo (W = 0.1 m, D = 0.03 m) and 60 discs of the `fast` variant's soybeans
SCENE = """
[scene]
name = "tiny-discharge"
t_end = 0.1
thickness = 0.0075
[contact]
kn = 2.8322e3
kt = 2.5740e3
friction = 0.33
restitution = 0.3
[wall_contact]
kn = 5.6645e3
kt = 4.5314e3
friction = 0.35
restitution = 0.3
[silo]
width = 0.1
height = 0.3
angle = 45.0
outlet = 0.03
[[particle_blocks]]
lower = [0.0, 0.05]
upper = [0.1, 0.12]
radius = [0.003, 0.00375]
fraction = [0.5, 0.5]
density = 1033.0
count = 60
[outlet]
mode = "varied"
settle = 0.4
bed_cache = "{cache}"
[output]
every = 0.025
"""


def _write(tmp, text, name="d.toml"):
    p = tmp / name
    p.write_text(text.replace("{cache}", str(tmp / "beds")))
    return p


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("outlet")
    path = _write(tmp, SCENE + '[sweep]\n"outlet.mode" = ["varied", "constant"]\n', "sweep.toml")
    setups, values = sw.scene_file_cases(path)
    b, until = sw.prepare(setups, values, progress=False, log=None)
    res = sw.run(b, tmp / "sweep", until=until, record_start=True, progress=False, log=None)
    single = scenefile.load_scene(_write(tmp, SCENE), ['outlet.mode="constant"'])
    single.run(out=tmp / "constant.h5", progress=False, log=None)
    return {"tmp": tmp, "setups": setups, "sweep": [io.read_results(c.path) for c in res.cases],
            "single": io.read_results(tmp / "constant.h5"), "single_setup": single}


def test_the_bed_settles_once_on_the_closed_gate(runs):
    beds = list((runs["tmp"] / "beds").glob("*.h5"))
    assert len(beds) == 1  # both modes and the single run share it (the mode does not shape the bed)
    s = runs["single_setup"]
    assert s.bed_report["settled"] and 0.2 <= s.bed_report["t_settle"] <= 0.4
    gate = [w["name"] for w in s.config["walls"]].index("gate")
    assert bool(np.asarray(s.params_closed.wall_on)[gate]) and not bool(np.asarray(s.params.wall_on)[gate])
    varied, constant = runs["sweep"]
    y0 = varied["particles/position"][0][:, 1]
    assert varied["time"][0] == 0.0 and y0.min() > 0.0  # at t = 0 every disc rests above the gate
    np.testing.assert_array_equal(varied["particles/position"][0], constant["particles/position"][0])
    np.testing.assert_array_equal(varied["particles/layer"][0], np.floor(y0 / 0.05).astype(int) % 2)


def test_mass_is_accounted_for_in_both_modes(runs):
    varied, constant = runs["sweep"]
    n0 = 60
    assert np.all(varied["counts/active"] + varied["outlet/removed"] == n0)
    m0 = varied["outlet/mass_in_silo"][0]
    np.testing.assert_allclose(varied["outlet/mass_in_silo"] + varied["outlet/removed_mass"], m0, rtol=1e-12)
    assert varied["outlet/removed"][-1] >= 8  # it flowed through the open gate
    assert np.all(constant["counts/active"] + constant["outlet/waiting"] == n0)
    assert constant["outlet/reentered"][-1] > 0
    assert np.all(constant["outlet/reentered"] == constant["outlet/removed"] - constant["outlet/waiting"])


def test_a_mode_sweep_equals_its_single_run(runs):
    """The constant-mode case of the sweep against its single run: equal to 1e-10 (positions
    and velocities) through 0.05 s, while the open gate lets the bed move. The vmapped
    step's sums differ from the single step's in the last bit from the first step (2.8e-13 m/s
    at 0.025 s, the same in both modes, so not from the batch-wide rebuild), and the flow's
    chaos grows that: measured 8e-12, 7e-10 and 1.3e-7 m/s at 0.05, 0.075 and 0.1 s."""
    d, want = runs["sweep"][1], runs["single"]
    assert np.array_equal(d["time"], want["time"]) and len(d["time"]) == 5
    for key in ("particles/position", "particles/velocity", "walls/pressure", "outlet/removed"):
        np.testing.assert_allclose(d[key][:3], want[key][:3], rtol=0,
                                   atol=1e-10 * max(1.0, np.abs(want[key]).max()), err_msg=key)
    np.testing.assert_allclose(d["particles/position"], want["particles/position"], rtol=0, atol=1e-6)
    assert np.array_equal(d["outlet/removed"], want["outlet/removed"])


def test_the_bundled_discharge_scene_builds():
    s = scenefile.load_scene(scenefile.bundled("silo-discharge"))
    assert s.config["discharge"]["mode"] == "varied" and s.scene.outlet_blocks is not None
    assert s.config["discharge"]["y_cut"] == pytest.approx(-4 * 0.00375)


@pytest.mark.parametrize("edit, match", [
    (("[silo]\nwidth = 0.1\nheight = 0.3\nangle = 45.0\noutlet = 0.03\n", ""), r"\[outlet\] needs a \[silo\]"),
    (("outlet = 0.03\n", "outlet = 0.03\ngate = false\n"), "remove silo.gate = false"),
    (('mode = "varied"', 'mode = "sideways"'), r"outlet.mode = 'sideways': allowed values \['varied', 'constant'\]"),
    (("settle = 0.4", "setle = 0.4"), "did you mean 'outlet.settle'"),
    (("settle = 0.4", "settle = 0.4\nreentry_height = 0.3"), r"outlet.reentry_height = 0.3 m: allowed \(0, silo.height"),
    (("outlet = 0.03\n", "outlet = 0.005\n"), "a discharge needs an outlet wider than the largest particle"),
    (("settle = 0.4", "settle = -1.0"), r"outlet.settle = -1.0 is out of range; allowed \[0.0, inf\]"),
])
def test_bad_outlet_tables_are_named(tmp_path, edit, match):
    text = SCENE.replace(*edit)
    assert text != SCENE
    with pytest.raises(SceneError, match=match):
        scenefile.load_scene(_write(tmp_path, text))


def test_settle_zero_starts_from_the_listed_particles(tmp_path):
    s = scenefile.load_scene(_write(tmp_path, SCENE), ["outlet.settle=0"])
    st = s.make_bed(progress=False, log=None)
    np.testing.assert_array_equal(np.asarray(st.position), np.asarray(s.state.position))
    y = np.asarray(st.position)[:, 1]
    np.testing.assert_array_equal(np.asarray(st.particles.layer), np.floor(y / 0.05).astype(int) % 2)
    assert not (tmp_path / "beds").exists()  # nothing settled, nothing cached
