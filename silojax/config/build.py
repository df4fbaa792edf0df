"""One way to build a run: ``build(spec)`` takes a preset's name, a scene file (its path or a
bundled scene's name) or the scene file's tables as a Python dict, and returns the
``silojax.dem.setup.Setup`` the command line runs (``scene``, ``params``, ``state``,
``t_end``, ``sample_every``, its record and notes; ``Setup.run`` runs it)."""
from __future__ import annotations

from pathlib import Path

from silojax.config import scenefile
from silojax.config.scenefile import SceneError
from silojax.dem.setup import Setup
from silojax.silo import presets


def kind(spec) -> str:
    """What ``spec`` names: "preset", "scene file" or "tables" (a dict); SceneError naming
    the presets and bundled scenes when it is none of them."""
    if isinstance(spec, dict):
        return "tables"
    if isinstance(spec, str) and spec in presets.PRESETS:
        return "preset"
    if Path(spec).exists() or scenefile.bundled(str(spec)) is not None:
        return "scene file"
    names = sorted(f.stem for f in scenefile.BUNDLED.glob("*.toml"))
    raise SceneError(f"'{spec}' is neither a scene file nor a preset; presets: {', '.join(presets.PRESETS)}; "
                     f"bundled scenes: {', '.join(names)}")


def build(spec, options: dict | None = None, overrides=(), base: Path | str = ".") -> Setup:
    """The run ``spec`` describes.

    - A preset's name ("thesis-fill", "thesis-discharge") with ``options``, its keywords
      (``silojax presets`` lists them and their defaults); a bad value is a SceneError
      naming the preset.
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
        try:
            return presets.PRESETS[spec]["build"](**(options or {}))
        except (TypeError, ValueError) as e:
            raise SceneError(f"preset {spec}: {e}") from None
    if options:
        raise SceneError(f"options ({', '.join(options)}) are for presets ({', '.join(presets.PRESETS)}); "
                         f"a scene file sets its keys in its tables, or with overrides 'section.key=value'")
    if what == "tables":
        return scenefile.setup(scenefile.parse(scenefile.override(spec, list(overrides)), base=Path(base)))
    path = Path(spec) if Path(spec).exists() else scenefile.bundled(str(spec))
    return scenefile.load_scene(path, overrides)
