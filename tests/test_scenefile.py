"""Scene files and the CLI: validation messages, a tiny scene end to end, the refusal."""
import subprocess
import sys

import h5py
import numpy as np
import pytest

from silojax import cli
from silojax.config.scenefile import SceneError, load_scene, parse

BASE = """
[scene]
t_end = 0.01
dt = 1e-5
gravity = [0.0, -9.81]
thickness = 0.0075

[contact]
model = "cundall-strack"
kn = 1e4
kt = 5e3
friction = 0.3
restitution = 0.5

[[walls]]
start = [-0.05, 0.0]
end = [0.05, 0.0]
segments = 5

[[particles]]
position = [0.0, 0.0049994]
radius = 0.005
density = 1000.0

[[particles]]
position = [0.0, 0.016]
velocity = [0.0, -0.1]
angular_velocity = 1.0
radius = 0.005
density = 1000.0

[output]
every = 0.002
"""


def write(tmp_path, text, name="s.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def err(tmp_path, text):
    with pytest.raises(SceneError) as ei:
        load_scene(write(tmp_path, text))
    return str(ei.value)


def test_tiny_scene_end_to_end_cli(tmp_path):
    p = write(tmp_path, BASE)
    out = tmp_path / "o.h5"
    assert cli.main(["run", str(p), "-o", str(out), "--no-progress"]) == 0
    with h5py.File(out) as f:
        assert f["time"].shape == (5,)
        assert f["particles/position"].shape == (5, 2, 2)
        assert f["particles/velocity"].shape == (5, 2, 2)
        assert f["particles/angular_velocity"].shape == (5, 2)
        assert f["walls/pressure"].shape == (5, 5)
        assert f["walls/normal_force"][-1].sum() > 0  # the bottom disc rests on the wall
    assert (tmp_path / "o.xdmf").exists()
    assert cli.main(["plot", str(out), "-o", str(tmp_path / "fig")]) == 0
    assert (tmp_path / "fig" / "o_snapshots.png").stat().st_size > 1000
    assert cli.main(["info", str(p)]) == 0


def test_help_is_quick_and_lists_commands():
    r = subprocess.run([sys.executable, "-m", "silojax.cli", "--help"], capture_output=True, text=True)
    assert r.returncode == 0 and "run" in r.stdout and "info" in r.stdout and "plot" in r.stdout


@pytest.mark.parametrize("change,needle", [
    (("[contact]\n", "[contact]\ncolour = 3\n"), "unknown key 'contact.colour'"),
    (("kn = 1e4", "kn = -1.0"), "contact.kn = -1.0 is out of range; allowed (0.0, inf]"),
    (("restitution = 0.5", "restitution = 1.5"), "contact.restitution = 1.5 is out of range"),
    (("restitution = 0.5", "restitution = 0.5\ndamping = 1.0"), "give only one of damping | damping_ratio | restitution"),
    (("dt = 1e-5", 'dt = "fast"'), "scene.dt = 'fast': must be a finite number or \"auto\""),
    (("t_end = 0.01\n", ""), "scene.t_end is missing"),
    (("thickness = 0.0075", 'thickness = 0.0075\nintegrator = "rk4"'), "scene.integrator = 'rk4': allowed values"),
    (("end = [0.05, 0.0]", "end = [-0.05, 0.0]"), "a wall needs length > 0"),
    (("gravity = [0.0, -9.81]", "gravity = [0.0]"), "scene.gravity = [0.0]: must be a list of two finite numbers"),
    (("radius = 0.005\ndensity = 1000.0\n\n[[particles]]", "radius = 0.0\ndensity = 1000.0\n\n[[particles]]"),
     "particles[0].radius = 0.0 is out of range"),
    (("every = 0.002", "every = 1.0"), "output.every = 1.0 is longer than scene.t_end"),
    (("[output]", "[outputs]"), "unknown top-level key 'outputs'"),
    (("position = [0.0, 0.016]", "position = [0.0, nan]"), "particles[1].position = [0.0, nan]: must be a list of two finite"),
    (("every = 0.002", "every = 0.002\ncheckpoint = 5"), "output.checkpoint = 5: must be a file path"),
])
def test_bad_input_names_key_value_range(tmp_path, change, needle):
    text = BASE.replace(*change)
    assert text != BASE
    assert needle in err(tmp_path, text)


def test_thesis_table_with_velocity_verlet_is_refused(tmp_path, capsys):
    text = BASE.replace("""kn = 1e4
kt = 5e3
friction = 0.3
restitution = 0.5""", """kn = 2.8322e4
kt = 2.5740e4
friction = 0.33
damping = 1.3048e2""").replace("dt = 1e-5", "dt = 5.2711e-6").replace("density = 1000.0", "density = 1033.0")
    p = write(tmp_path, text)
    assert cli.main(["run", str(p), "-o", str(tmp_path / "x.h5"), "--no-progress"]) == 2
    e = capsys.readouterr().err
    assert "unstable set-up: dt = 5.271e-06 s exceeds the stable bound" in e
    assert "implicit-dashpot" in e and "restitution" in e
    assert cli.main(["info", str(p)]) == 2
    assert "REFUSED" in capsys.readouterr().out
    ok = write(tmp_path, text.replace("thickness = 0.0075", 'thickness = 0.0075\nintegrator = "implicit-dashpot"'), "ok.toml")
    assert cli.main(["run", str(ok), "-o", str(tmp_path / "y.h5"), "--no-progress"]) == 0


def test_dt_auto_and_particles_file(tmp_path):
    csv = tmp_path / "p.csv"
    csv.write_text("x,y,vx,vy,radius,density\n0.0,0.0049994,0,0,0.005,1000\n0.0,0.016,0,-0.1,0.005,1000\n")
    text = BASE.split("[[particles]]")[0] + 'particles_file = "p.csv"\n' + "[output]\nevery = 0.002\n"
    text = text.replace("dt = 1e-5", 'dt = "auto"')
    # a top-level key must come before the tables in TOML
    text = 'particles_file = "p.csv"\n' + text.replace('particles_file = "p.csv"\n', "")
    s = load_scene(write(tmp_path, text))
    assert s.scene.n == 2
    np.testing.assert_allclose(np.asarray(s.state.velocity)[1], [0.0, -0.1])
    assert s.scene.dt <= s.report["dt_stable"] * 0.5 * (1 + 1e-9)
    steps = 0.002 / s.scene.dt
    assert abs(steps - round(steps)) < 1e-6  # a whole number of steps per output interval
    with pytest.raises(SceneError, match="give either"):
        parse({"scene": {"t_end": 1.0}, "contact": {"kn": 1.0}, "particles_file": "p.csv",
               "particles": [{"position": [0, 0], "radius": 1.0, "density": 1.0}]})


def test_wall_contact_takes_what_it_leaves_out_from_contact():
    """[wall_contact] gives only what differs from [contact]: kn, kt, the model and the damping
    come from [contact], the damping as one choice (a wall table that names any of the three
    takes none of [contact]'s); an absent table is [contact] itself."""
    import tomllib

    raw = tomllib.loads(BASE)
    cfg = parse(raw)
    assert cfg["wall_contact"] == cfg["contact"]
    cfg = parse({**raw, "wall_contact": {"friction": 0.1}})
    w, c = cfg["wall_contact"], cfg["contact"]
    assert w["friction"] == 0.1 and c["friction"] == 0.3
    assert (w["kn"], w["kt"], w["model"], w["restitution"]) == (1e4, 5e3, "cundall-strack", 0.5)
    w = parse({**raw, "wall_contact": {"damping_ratio": 0.2}})["wall_contact"]
    assert w["damping_ratio"] == 0.2 and w["restitution"] is None and w["kn"] == 1e4
    s = parse({**raw, "wall_contact": {"kn": 2e4, "damping": 0.0}})["wall_contact"]
    assert s["kn"] == 2e4 and s["damping"] == 0.0 and s["restitution"] is None
    with pytest.raises(SceneError, match="wall_contact.friction = -0.1 is out of range"):
        parse({**raw, "wall_contact": {"friction": -0.1}})


def test_inlet_section(tmp_path):
    """[inlet] in a scene file: validated, queued after the listed particles, and it fills."""
    import tomllib
    from pathlib import Path

    src = Path(__file__).resolve().parents[1] / "silojax" / "scenes" / "silo-fill-small.toml"
    raw = tomllib.loads(src.read_text())
    bad = dict(raw, inlet=dict(raw["inlet"], rat=3.0))
    with pytest.raises(SceneError, match="unknown key 'inlet.rat'"):
        parse(bad)
    bad = dict(raw, inlet={k: v for k, v in raw["inlet"].items() if k != "rate"})
    with pytest.raises(SceneError, match="inlet.rate is missing"):
        parse(bad)
    bad = dict(raw, inlet=dict(raw["inlet"], fraction=[1.0]))
    with pytest.raises(SceneError, match="inlet.fraction"):
        parse(bad)
    from silojax.config.scenefile import setup

    crowded = dict(raw, inlet=dict(raw["inlet"], rate=400.0, upper=[0.1, 0.17], blocked="stop"))
    with pytest.raises(SceneError, match="area fraction"):
        setup(parse(crowded))
    short = dict(raw, scene=dict(raw["scene"], t_end=0.2), output={"every": 0.05})
    s = setup(parse(short))
    assert s.scene.n == 60 and s.scene.inlet_blocks is not None and not np.asarray(s.state.particles.active).any()
    d = s.run(out=tmp_path / "a.h5", progress=False, log=None).samples
    target = 30e-6 * d["time"]
    assert np.all(np.abs(d["inlet/inserted_volume"] - target) <= 2 * np.pi * 0.00375**2 * 0.0075)
    np.testing.assert_array_equal(d["inlet/inserted"], d["counts/active"])
    # `silojax plot` on silo runs: the fill figures, and with several files their C→D profiles
    import shutil

    shutil.copy(tmp_path / "a.h5", tmp_path / "b.h5")
    assert cli.main(["plot", str(tmp_path / "a.h5"), str(tmp_path / "b.h5"), "-o", str(tmp_path / "fig")]) == 0
    for f in ("a_fill_pattern.png", "a_fill_pressure.png", "b_fill_pattern.png", "compare_cd.png"):
        assert (tmp_path / "fig" / f).stat().st_size > 0
