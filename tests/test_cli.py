"""The command line a user meets: exit codes and sentences instead of tracebacks, the
overwrite guard, --resume, Ctrl-C, --version/--quiet, bundled names, CSV messages."""
import os
import subprocess
import sys

import jax
import numpy as np
import pytest
from test_scenefile import BASE, write

from silojax import cli
from silojax.config import scenefile
from silojax.config.scenefile import SceneError, load_scene
from silojax.dem import model, runner


def test_help_imports_no_jax():
    code = ("import sys\nfrom silojax import cli\ntry:\n    cli.main(['--help'])\nexcept SystemExit:\n    pass\n"
            "print('jax' in sys.modules, 'numpy' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.stdout.strip().splitlines()[-1] == "False False", r.stdout + r.stderr


def test_version(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["--version"])
    assert e.value.code == 0 and capsys.readouterr().out.startswith("silojax ")


def test_presets_lists_each_option_with_its_default(capsys):
    """The defaults printed are the builders' own (angle 45 and 30, verbatim, D 0.08 and 0.06),
    and the bundled scene files follow."""
    assert cli.main(["presets"]) == 0
    out = capsys.readouterr().out
    fill, dis = out.split("thesis-discharge:")[0], out.split("thesis-discharge:")[1].split("bundled")[0]
    for text, want in ((fill, {"angle": "45.0", "rate": "32.0", "variant": "verbatim", "outlet": "0.08", "n": "7500"}),
                       (dis, {"angle": "30.0", "mode": "varied", "outlet": "0.06", "t-end": "100.0", "every": "0.2"})):
        lines = {ln.split()[0]: ln for ln in text.splitlines() if ln.strip().startswith("--")}
        for k, v in want.items():
            assert lines[f"--{k}"].endswith(f"[default {v}]"), lines[f"--{k}"]
    assert "demo-bin" in out.split("bundled")[1]


def test_plot_of_a_missing_or_wrong_file_is_exit_2(tmp_path, capsys):
    assert cli.main(["plot", str(tmp_path / "nothere.h5")]) == 2
    assert "not found" in capsys.readouterr().err
    p = write(tmp_path, BASE)
    assert cli.main(["plot", str(p)]) == 2
    assert "is not a results file" in capsys.readouterr().err


@pytest.mark.parametrize("cmd", ["run", "info", "air", "plot", "calibrate", "sweep"])
def test_a_name_too_long_for_a_path_is_exit_2(cmd, tmp_path, capsys):
    """The OS refuses a 300-character file name (ENAMETOOLONG); each command says so, and
    none reports an unexpected failure."""
    argv = [cmd, "x" * 300] + (["-o", str(tmp_path / "o")] if cmd in ("run", "air", "calibrate", "sweep") else [])
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "x" * 300 in err and "unexpected" not in err, err


def test_overwrite_guard_resume_and_quiet(tmp_path, capsys):
    p, out = write(tmp_path, BASE), tmp_path / "o.h5"
    assert cli.main(["run", str(p), "-o", str(out), "--resume", "-q"]) == 2
    assert "no checkpoint" in capsys.readouterr().err
    assert cli.main(["run", str(p), "-o", str(out), "-q"]) == 0
    c = capsys.readouterr()
    assert "dt =" not in c.err and "steps in" not in c.out and c.out.startswith("wrote")
    assert cli.main(["run", str(p), "-o", str(out), "-q"]) == 2
    e = capsys.readouterr().err
    assert "already there" in e and "--resume" in e and "--overwrite" in e
    assert cli.main(["run", str(p), "-o", str(out), "-q", "--overwrite"]) == 0
    assert cli.main(["run", str(p), "-o", str(out), "-q", "--resume"]) == 0  # finished: nothing left to do
    capsys.readouterr()
    out.unlink()  # the results gone, their checkpoint kept: a resume cannot go on, and says why
    assert cli.main(["run", str(p), "-o", str(out), "-q", "--resume"]) == 2
    e = capsys.readouterr().err
    assert "resuming needs" in e and str(out) in e and "unexpected" not in e, e
    assert cli.main(["run", str(p), "-o", str(tmp_path / "v.h5"), "--no-progress", "-v"]) == 0
    assert "normal" in capsys.readouterr().err  # the table of contact modes


def test_ctrl_c_says_where_the_results_are(tmp_path, capsys, monkeypatch):
    p, out = write(tmp_path, BASE), tmp_path / "o.h5"

    def interrupted(self, **kw):
        raise KeyboardInterrupt

    monkeypatch.setattr(scenefile.SceneSetup, "run", interrupted)
    assert cli.main(["run", str(p), "-o", str(out), "-q"]) == 130
    e = capsys.readouterr().err
    assert "interrupted at t = " in e and "--resume" in e and "Traceback" not in e
    # the command that continues it repeats a preset's options (without them it would be
    # another scene, which the checkpoint refuses), with --resume for --overwrite
    argv = ["run", "thesis-fill", "--angle", "30", "--variant", "fast", "--n", "60", "-o", str(out), "--overwrite", "-q"]
    assert cli.main(argv) == 130
    e = capsys.readouterr().err
    assert f"continue with: silojax run thesis-fill --angle 30 --variant fast --n 60 -o {out} -q --resume" in e, e


def test_bundled_scene_names_resolve(capsys):
    assert cli.main(["info", "calibrate-bin"]) == 0
    assert cli.main(["info", "no-such-scene"]) == 2
    assert "bundled scenes: " in capsys.readouterr().err


def test_csv_errors_name_line_column_and_value(tmp_path):
    def load(csv_text):
        (tmp_path / "p.csv").write_text(csv_text)
        text = 'particles_file = "p.csv"\n' + BASE.split("[[particles]]")[0] + "[output]\nevery = 0.002\n"
        return load_scene(write(tmp_path, text))

    with pytest.raises(SceneError, match=r"line 3, column y: 'abc' is not a number"):
        load("x,y,radius,density\n0.0,0.005,0.005,1000\n0.0,abc,0.005,1000\n")
    with pytest.raises(SceneError, match=r"line 1: the header .* lacks column x"):
        load("X,y,radius,density\n0.0,0.005,0.005,1000\n")


def test_unknown_key_suggests_the_near_one(tmp_path):
    with pytest.raises(SceneError, match=r"did you mean 'contact.friction'"):
        load_scene(write(tmp_path, BASE.replace("friction = 0.3", "fricton = 0.3")))
    with pytest.raises(SceneError, match=r'or "auto"'):
        load_scene(write(tmp_path, BASE.replace("dt = 1e-5", "dt = 0")))


def test_particle_outside_a_closed_silo_is_refused(tmp_path):
    silo = BASE.split("[[walls]]")[0] + """
[silo]
width = 0.1
height = 0.2
angle = 30.0
outlet = 0.02

[[particles]]
position = [0.15, 0.1]
radius = 0.005
density = 1000.0

[output]
every = 0.002
"""
    with pytest.raises(SceneError, match=r"particle 0 at \(0.15, 0.1\) m is outside the silo, beyond its right vertical"):
        load_scene(write(tmp_path, silo))
    load_scene(write(tmp_path, silo.replace("[0.15, 0.1]", "[0.05, 0.1]")))


WALLS = """
[[walls]]
name = "left"
start = [0.0, 0.1]
end = [0.0, 0.0]
[[walls]]
name = "floor"
start = [0.0, 0.0]
end = [0.1, 0.0]
[[walls]]
name = "right"
start = [0.1, 0.0]
end = [0.1, 0.1]
"""


def test_a_particle_outside_the_walls_is_noted_or_refused(tmp_path):
    """[[walls]] that form an open bin: a particle beside it gets a note naming it and the
    wall; one above the open top does not (it may rain in). A closed box refuses it."""
    head, tail = BASE.split("[[walls]]")[0], "[[particles]]" + BASE.split("[[particles]]", 1)[1].split("[[particles]]")[0]
    one = lambda x, y: head + WALLS + tail.replace("[0.0, 0.0049994]", f"[{x}, {y}]")  # noqa: E731
    assert load_scene(write(tmp_path, one(0.05, 0.05))).notes == []
    assert load_scene(write(tmp_path, one(0.05, 0.15))).notes == []
    notes = load_scene(write(tmp_path, one(0.15, 0.05))).notes
    assert len(notes) == 1 and "particle 0 at (0.15, 0.05) m is outside the walls, beyond 'right'" in notes[0]
    box = WALLS.replace("end = [0.1, 0.1]", "end = [0.1, 0.1]\n[[walls]]\nname = \"lid\"\nstart = [0.1, 0.1]\nend = [0.0, 0.1]")
    with pytest.raises(SceneError, match=r"particle 0 at \(0.05, 0.15\) m is outside the walls, beyond 'lid'"):
        load_scene(write(tmp_path, head + box + tail.replace("[0.0, 0.0049994]", "[0.05, 0.15]")))


def test_last_sample_does_not_pass_t_end_at_an_awkward_dt(tmp_path):
    """t_end = 0.02 s in samples of 0.01 s at Δt = 3e-6 s (3333.3 steps a sample): two samples,
    the last within a step of t_end, not a third at 0.03 s."""
    from conftest import build

    scene, params, st = build([[0.0, 0.1]], 0.005, gravity=(0.0, -9.81), dt=3e-6)
    res = runner.run(scene, params, st, 0.02, sample_every=0.01, progress=False, log=None)
    t = np.asarray(res.samples["time"])
    assert len(t) == 2 and abs(t[-1] - 0.02) <= 3e-6


def test_float64_scene_in_32_bit_mode_is_refused():
    from conftest import build

    scene = build([[0.0, 0.1]], 0.005)[0]
    jax.config.update("jax_enable_x64", False)
    try:
        with pytest.raises(model.PrecisionModeError, match=r"silojax.configure\(\)"):
            model.real_dtype(scene)
    finally:
        jax.config.update("jax_enable_x64", True)


def test_set_overrides_a_scene_key_checked_like_the_file(tmp_path, capsys):
    import h5py

    p, out = write(tmp_path, BASE), tmp_path / "o.h5"
    assert cli.main(["run", str(p), "-o", str(out), "-q", "--set", "scene.t_end=0.004"]) == 0
    with h5py.File(out) as f:
        assert f["time"].shape == (2,)
    assert cli.main(["info", str(p), "--set", "contact.kn=-1"]) == 2
    assert "contact.kn = -1 is out of range" in capsys.readouterr().err
    assert cli.main(["info", str(p), "--set", "kn=5"]) == 2
    assert "SECTION.KEY=VALUE" in capsys.readouterr().err


def test_configure_sets_compile_flag_once_and_leaves_a_users_own():
    """``configure()`` asks XLA for its classic CPU emitters before JAX starts
    (``fast_compile``); a flag the user set for them is kept, after JAX has started the
    request is refused, not ignored, and ``fast_compile=False`` leaves ``XLA_FLAGS`` as it is."""
    code = ("import os, silojax; silojax.configure(); import jax.numpy as jnp; jnp.zeros(1); "
            "print(os.environ.get('XLA_FLAGS', ''));\n"
            "try:\n    import os; os.environ['XLA_FLAGS'] = ''; silojax.configure(fast_compile=True)\n"
            "except RuntimeError as e:\n    print('refused:', e)")
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env).stdout
    assert "--xla_cpu_use_fusion_emitters=false" in out.splitlines()[0]
    assert "refused:" in out and "before JAX makes its first array" in out
    env["XLA_FLAGS"] = "--xla_cpu_use_fusion_emitters=true"
    out = subprocess.run([sys.executable, "-c", code.split(";\n")[0]], capture_output=True, text=True, env=env).stdout
    assert out.strip() == "--xla_cpu_use_fusion_emitters=true"
    # first, since XLA stops reading at a token that is not a --flag; a flag file is left alone
    show = "import os, silojax; silojax.configure(); print(os.environ['XLA_FLAGS'])"
    for given, want in (("--xla_cpu_multi_thread_eigen=false bare=1",
                         "--xla_cpu_use_fusion_emitters=false --xla_cpu_multi_thread_eigen=false bare=1"),
                        ("/some/flags.txt", "/some/flags.txt")):
        env["XLA_FLAGS"] = given
        assert subprocess.run([sys.executable, "-c", show], capture_output=True, text=True, env=env).stdout.strip() == want
    env.pop("XLA_FLAGS")
    plain = "import os, silojax; silojax.configure(fast_compile=False); print(repr(os.environ.get('XLA_FLAGS')))"
    assert subprocess.run([sys.executable, "-c", plain], capture_output=True, text=True, env=env).stdout.strip() == "None"


def test_the_command_line_keeps_compiles_for_the_next_run(tmp_path, monkeypatch):
    """The CLI keeps XLA's compiles in a persistent cache (``SILOJAX_COMPILE_CACHE``, default
    ``~/.cache/silojax/xla``): a second ``silojax info`` reads what the first compiled, and
    gives the same report. ``SILOJAX_COMPILE_CACHE=0`` and a ``JAX_COMPILATION_CACHE_DIR`` of
    the user's own turn it off."""
    import silojax

    cache = tmp_path / "xla"
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    env["SILOJAX_COMPILE_CACHE"] = str(cache)
    info = [sys.executable, "-m", "silojax.cli", "info", "demo-bin"]
    first = subprocess.run(info, capture_output=True, text=True, env=env)
    assert first.returncode == 0, first.stderr
    entries = sorted(p.name for p in cache.iterdir())
    assert len(entries) > 10  # init_state's eager operations and its first force
    second = subprocess.run(info, capture_output=True, text=True, env=env)
    assert second.stdout == first.stdout and sorted(p.name for p in cache.iterdir()) == entries

    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "home-cache"))
    monkeypatch.delenv("SILOJAX_COMPILE_CACHE", raising=False)
    assert silojax.default_compile_cache() == tmp_path / "home-cache" / "silojax" / "xla"
    for off in ("0", "off", ""):
        monkeypatch.setenv("SILOJAX_COMPILE_CACHE", off)
        assert silojax.default_compile_cache() is None
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.setenv("SILOJAX_COMPILE_CACHE", "~/x")
    assert silojax.default_compile_cache() == tmp_path / "home" / "x"
    monkeypatch.delenv("SILOJAX_COMPILE_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", "relative/cache")  # ignored: ~/.cache
    assert silojax.default_compile_cache() == tmp_path / "home" / ".cache" / "silojax" / "xla"
    (tmp_path / "file").write_text("")
    monkeypatch.setenv("SILOJAX_COMPILE_CACHE", str(tmp_path / "file" / "xla"))  # cannot be made: no cache
    assert silojax.default_compile_cache() is None
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "users"))
    assert silojax.default_compile_cache() is None
