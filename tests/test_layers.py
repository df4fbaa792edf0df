"""The package's layers: every import inside silojax points down the layer order that the
README's Layout lists (a module may import its own layer and those below it, never one
above), so the DEM step never pulls in the air model, the scene-file parser or plotting."""
import ast
from pathlib import Path

import silojax

LAYERS = ["core", "io", "dem", "silo", "fluid", "config", "app", "plot", "cli"]
APPS = {"sweep": "app", "calibrate": "app"}
ROOT = Path(silojax.__file__).parent


def layer_of(module: str) -> str | None:
    """The layer of a dotted module name inside silojax (None for silojax itself)."""
    parts = module.split(".")
    if parts[0] != "silojax" or len(parts) == 1:
        return None
    return APPS.get(parts[1], parts[1])


def imports(path: Path):
    """(line, imported silojax module) of every import in ``path``, function-level ones included."""
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("silojax"):
            if node.level:
                raise AssertionError(f"{path}:{node.lineno}: a relative import (silojax imports absolutely)")
            yield node.lineno, node.module
            for a in node.names:  # `from silojax import io` names a module
                yield node.lineno, f"{node.module}.{a.name}"
        elif isinstance(node, ast.Import):
            yield from ((node.lineno, a.name) for a in node.names if a.name.startswith("silojax"))


def test_imports_point_down_the_layers():
    files = sorted(ROOT.rglob("*.py"))
    assert len(files) > 30
    up = []
    for f in files:
        rel = f.relative_to(ROOT.parent).with_suffix("")
        own = layer_of(".".join(rel.parts).removesuffix(".__init__"))
        if own is None:  # silojax/__init__.py: configure() and lazy names only
            continue
        for line, mod in imports(f):
            other = layer_of(mod)
            if other in LAYERS and LAYERS.index(other) > LAYERS.index(own):
                up.append(f"{rel}.py:{line} ({own}) imports {mod} ({other})")
    assert not up, "\n".join(up)


def test_the_dem_step_imports_no_air_model_parser_or_plotting():
    import subprocess
    import sys

    code = ("import sys, silojax.dem.runner, silojax.dem.engine; "
            "print(sorted(m for m in sys.modules if m.startswith(('silojax.fluid', 'silojax.config', 'silojax.plot', "
            "'silojax.silo', 'matplotlib', 'gmsh'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]", out


def test_the_air_model_and_the_dem_share_only_core():
    """``fluid`` sits above ``dem`` in the order but imports none of it: the drag law and the
    tabulated field both use live in ``core.drag``, and the silo's outline in ``silo.geometry``,
    which imports nothing of the DEM either."""
    files = sorted((ROOT / "fluid").glob("*.py")) + [ROOT / "silo" / "geometry.py"]
    assert len(files) > 5
    into_dem = [f"{f.relative_to(ROOT.parent)}:{line} imports {mod}" for f in files for line, mod in imports(f)
                if layer_of(mod) == "dem"]
    assert not into_dem, "\n".join(into_dem)


def graph_lines() -> list[str]:
    """Each module's line of the import graph: its layer, its name, the silojax modules it imports."""
    mods = {}
    for f in sorted(ROOT.rglob("*.py")):
        if f.name == "__init__.py":
            continue
        name = ".".join(f.relative_to(ROOT.parent).with_suffix("").parts)
        deps = set()
        for _, m in imports(f):
            parts = m.split(".")
            for k in range(len(parts), 1, -1):  # the module a name belongs to
                p = ".".join(parts[:k])
                if (ROOT.parent / (p.replace(".", "/") + ".py")).exists():
                    deps |= {p} - {name}
                    break
        mods[name] = sorted(deps)
    short = lambda x: x.removeprefix("silojax.")  # noqa: E731
    order = sorted(mods, key=lambda m: (LAYERS.index(layer_of(m)), m))
    return [f"{layer_of(m):7s} {short(m):22s} <- " + ", ".join(map(short, mods[m])) for m in order]


def test_the_documented_import_graph_is_the_code_s():
    """docs/architecture.md draws the graph these imports make (regenerate it with
    ``graph_lines()`` when a module's imports change)."""
    doc = (ROOT.parent / "docs" / "architecture.md").read_text()
    block = doc.split("## The import graph")[1].split("```")[1].strip().splitlines()
    assert [ln.rstrip() for ln in block] == [ln.rstrip() for ln in graph_lines()]
