"""Shared helpers: small scenes built directly from arrays."""
import os
from pathlib import Path

# One persistent XLA compilation cache for the whole run: the pytest-xdist workers and the
# notebook kernels and subprocesses (which inherit this environment) compile many of the
# same scenes, and each would otherwise compile them again. Every compile is kept, not only
# those over JAX's 1 s default: each process also compiles about a thousand small eager
# operations (50 ms each) that the others have already compiled (measured on six modules:
# 1,113 entries, 8 MB, CPU time -5 %). Set before jax is imported.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR",
                      str(Path(__file__).resolve().parents[1] / ".pytest_cache" / "jax-compilation"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
# Eigen single-threaded per process: `make test` runs two pytest-xdist workers on two cores, and
# each would otherwise spread its matrix operations over both, so the two contend (measured with two
# heavy tests side by side: 46.4 -> 38.5 s and 61.0 -> 50.3 s). The arithmetic is unchanged:
# tests/test_regression.py's reference is matched to the bit with and without it.
# (Only --flags: XLA stops reading XLA_FLAGS at a token that is not one, so the bare
# "intra_op_parallelism_threads=1" this line once added was never read, and it hid every flag
# after it, such as the classic emitters silojax.configure() asks for.)
if "xla_cpu_multi_thread_eigen" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_multi_thread_eigen=false").strip()

import importlib.util  # noqa: E402
import sys  # noqa: E402

import pytest  # noqa: E402

import silojax  # noqa: E402
from silojax.dem import engine, materials  # noqa: E402
from silojax.dem.model import Discs, Walls  # noqa: E402

# Explicitly, as every entry point does: float64, synchronous CPU dispatch and XLA's classic CPU
# emitters (silojax.configure).
silojax.configure()


EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"


def load_experiment(name: str):
    """The script ``experiments/<name>.py`` as a module (its ``main(argv)`` runs it); the
    folder goes on sys.path for the helpers the scripts share (``_discharge_common``)."""
    if str(EXPERIMENTS) not in sys.path:
        sys.path.insert(0, str(EXPERIMENTS))
    spec = importlib.util.spec_from_file_location(name, EXPERIMENTS / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def build(positions, radius, *, density=1000.0, velocity=None, omega=None, pp=None, pw=None,
          walls=(), bins=None, gravity=(0.0, 0.0), dt=1e-6, integrator="velocity-verlet",
          neighbor="auto", skin=1e-3, allow_overlap=False, **kw):
    """(scene, params, state) of discs at ``positions`` inside ``walls`` [((ax, ay), (bx, by)), ...];
    ``kw`` are the scene's (``engine.make_scene``). Default law: frictionless, k_n = 1e4 N/m."""
    pp = pp or materials.make_law(1e4, model="frictionless")
    return engine.make_run(Discs(positions, radius, density, velocity, omega), (pp, pw or pp), dt,
                           walls=Walls.from_segments(walls, bins), gravity=gravity, allow_overlap=allow_overlap,
                           neighbor=neighbor, skin=skin, integrator=integrator, **kw)


@pytest.fixture
def tmp(tmp_path):
    return tmp_path


def pytest_collection_modifyitems(config, items):
    """Under ``--dist loadgroup`` (``make test``) the tests of a module that share a
    module-scoped fixture (a settled bed, a compiled fluid scene) run on one worker, so the
    fixture is built once; every other test is a unit of its own, so that the two workers
    take the long ones as they come and finish together (a whole module, such as the five
    notebooks, no longer has to run on one worker)."""
    for item in items:
        info = getattr(item, "_fixtureinfo", None)
        if info and any(d.scope == "module" for defs in info.name2fixturedefs.values() for d in defs):
            item.add_marker(pytest.mark.xdist_group(item.module.__name__))
