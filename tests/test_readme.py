"""The README's code runs as written: its Python block (checked on the numbers it prints)
and its TOML blocks (valid files of the kind they say)."""
import re
import tomllib
from pathlib import Path

import numpy as np
import pytest

README = Path(__file__).resolve().parents[1] / "README.md"


def blocks(lang: str) -> list[str]:
    return re.findall(rf"```{lang}\n(.*?)```", README.read_text(), flags=re.S)


def test_readme_python_api_block(tmp_path, monkeypatch, capsys):
    (code,) = blocks("python")
    monkeypatch.chdir(tmp_path)
    ns: dict = {}
    exec(compile(code, "README.md", "exec"), ns)
    # the floor carries the bed, and the wall friction changes what it carries
    assert float(ns["force"]) > 0 and np.isfinite(float(ns["dforce"])) and float(ns["dforce"]) != 0
    # a batch keeps its batch axis in the accessors
    pair = ns["pair"]
    assert pair.position.shape == (2, 300, 2) and pair.velocity.shape == (2, 300, 2)
    floor = np.asarray(ns["sensors"].wall_force(ns["scene"], pair, 1))
    assert floor.shape == (2, 4) and (floor[:, 0] > 0).all()
    # six silos took discs in, the faster inlet more at every angle
    took = np.asarray(ns["fills"].state.inlet.inserted).reshape(3, 2)
    assert (took > 0).all() and (took[:, 1] > took[:, 0]).all()
    assert [c.status for c in ns["fills"].cases] == ["done"] * 6
    assert (tmp_path / "bin.h5").exists() and (tmp_path / "fills" / "angle=60_rate=172.h5").exists()
    assert "floor" in capsys.readouterr().out


def test_readme_command_lines_parse():
    """Every ``silojax ...`` line of the README's shell blocks is a valid command line (the
    CLI's own parser; nothing is run), and names a bundled scene or a preset where it runs one."""
    import shlex

    from silojax import cli
    from silojax.config.scenefile import bundled
    from silojax.silo import presets

    lines = [ln.split("#")[0].strip() for b in blocks("sh") + blocks("bash") for ln in b.splitlines()]
    lines = [ln for ln in lines if ln.startswith("silojax ")]
    assert len(lines) >= 15, lines
    checked = 0
    for ln in lines:
        if "..." in ln or "[" in ln:  # a pattern, not a command: `silojax plot OUT.h5 [MORE.h5 ...]`
            continue
        argv = shlex.split(ln)[1:]
        if argv[0] in ("--help", "--version"):
            with pytest.raises(SystemExit) as e:
                cli.parser().parse_args(argv)
            assert e.value.code == 0
            continue
        scene = getattr(cli.parser().parse_args(argv), "scene", None)
        if scene and not scene.endswith(".toml"):
            assert scene in presets.PRESETS or bundled(scene) is not None, ln
        checked += 1
    assert checked >= 12


def test_readme_toml_blocks_are_valid():
    """The scene-file block is a valid scene file by the loader's own checks (every key, type
    and range), once with its [inlet] and once with the [outlet] it says is instead of it;
    the [calibrate] block is run as it stands by tests/test_calibrate.py's CLI round trip."""
    import re as _re

    from silojax.config import scenefile

    found = blocks("toml")
    scene = [b for b in found if "[scene]" in b]
    calibrate = [b for b in found if "[calibrate]" in b]
    assert len(scene) == 1 and len(calibrate) == 1 and len(found) == 2
    raw = tomllib.loads(scene[0])
    assert {"scene", "contact", "wall_contact", "walls", "particles", "particle_blocks", "silo", "inlet", "outlet",
            "neighbors", "output"} <= set(raw)
    for without in ("outlet", "inlet"):
        cfg = scenefile.parse({k: v for k, v in raw.items() if k != without})
        assert cfg["scene"]["t_end"] == 0.6 and len(cfg["walls"]) == 1 + 5  # the [[walls]] and the silo's
        assert len(cfg["particles"]) == 1 + 300
    assert "calibrate-bin" in calibrate[0] and _re.search(r'target = "target.h5"', calibrate[0])
