"""One way to build a run: ``build(spec)`` takes a preset's name, a scene file (its path or a
bundled scene's name) or the scene file's tables as a Python dict, and returns the
``silojax.dem.setup.Setup`` the command line runs (``scene``, ``params``, ``state``,
``t_end``, ``sample_every``, its record and notes; ``Setup.make_bed`` gives the state a run
starts from, a discharge's settled bed, and ``Setup.run`` runs it)."""
from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from pathlib import Path

from silojax.config import scenefile
from silojax.config.scenefile import SceneError
from silojax.dem.setup import Setup
from silojax.dem.stability import UnstableSetup
from silojax.silo import presets


def _names() -> str:
    return (f"presets: {', '.join(presets.PRESETS)}; "
            f"bundled scenes: {', '.join(sorted(f.stem for f in scenefile.BUNDLED.glob('*.toml')))}")


def kind(spec: str | os.PathLike | dict) -> str:
    """What ``spec`` names: "preset" (a preset's name, a str), "scene file" (an existing
    file, or a bundled scene's name) or "tables" (a dict); SceneError saying what is
    allowed otherwise."""
    if isinstance(spec, dict):
        return "tables"
    if not isinstance(spec, str | os.PathLike):
        raise SceneError(f"a run is built from a preset's name, a scene file or a dict of its tables, "
                         f"not {type(spec).__name__} {spec!r}")
    if isinstance(spec, str) and spec in presets.PRESETS:
        return "preset"
    if _is(spec, Path.is_file) or (isinstance(spec, str) and scenefile.bundled(spec) is not None):
        return "scene file"
    if os.fspath(spec) in presets.PRESETS:
        raise SceneError(f"'{os.fspath(spec)}' is a preset: give its name as a str, not a path")
    if _is(spec, Path.exists):
        raise SceneError(f"'{os.fspath(spec)}' is not a file; a scene file is a .toml file")
    raise SceneError(f"'{os.fspath(spec)}' is neither a scene file nor a preset; {_names()}")


def scene_path(spec: str | os.PathLike) -> Path | None:
    """The file a scene-file ``spec`` names: the path itself, or the bundled scene of that
    name; None for neither (``kind(spec)`` says why)."""
    return Path(spec) if _is(spec, Path.is_file) else scenefile.bundled(str(spec))


def _is(spec: str | os.PathLike, test: Callable[[Path], bool]) -> bool:
    """``test`` of the path ``spec``; False where the OS refuses the name (too long to be a path)."""
    try:
        return test(Path(spec))
    except OSError:
        return False


def build(spec: str | os.PathLike | dict, options: dict | None = None, overrides: Sequence[str] = (),
          base: Path | str = ".") -> Setup:
    """The run ``spec`` describes.

    - A preset's name ("thesis-fill", "thesis-discharge") with ``options``: the names
      ``silojax presets`` lists (``every`` is the output interval, the builders'
      ``sample_every``) and the builders' other keywords. An unknown option or a bad value
      is a SceneError naming the preset; an unstable Δt is ``UnstableSetup``, as for a file.
    - A scene file, by path or as a bundled scene's name ("demo-bin"), with ``overrides``:
      ``"section.key=value"`` strings checked like the file (``silojax run --set``).
    - A dict of a scene file's tables (what ``scenefile.read_toml`` reads), relative paths
      in it taken from ``base``; ``overrides`` apply to it too.

    Options are for presets and overrides for scene files: giving the other is an error.
    """
    what = kind(spec)
    if what == "preset":
        if overrides:
            raise SceneError(f"overrides ({', '.join(overrides)}) are for scene files; preset {spec} takes "
                             f"options: {', '.join(presets.PRESETS[spec]['options'])}")
        fn = presets.PRESETS[spec]["build"]
        kw = dict(options or {})
        if "every" in kw:
            kw["sample_every"] = kw.pop("every")
        unknown = sorted(set(kw) - presets.keywords(spec))
        if unknown:
            raise SceneError(f"preset {spec} takes no option {', '.join(map(repr, unknown))}; its options: "
                             f"{', '.join(presets.PRESETS[spec]['options'])}")
        try:
            return fn(**kw)
        except UnstableSetup:
            raise
        except ValueError as e:
            raise SceneError(f"preset {spec}: {e}") from None
    if options:
        raise SceneError(f"options ({', '.join(options)}) are for presets ({', '.join(presets.PRESETS)}); "
                         f"a scene file sets its keys in its tables, or with overrides 'section.key=value'")
    if what == "tables":
        return scenefile.setup(scenefile.parse(scenefile.override(spec, list(overrides)), base=Path(base)))
    return scenefile.load_scene(scene_path(spec), overrides)
