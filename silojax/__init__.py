"""silojax: a differentiable granular-flow (DEM) simulator for silos, in JAX.

float64 is the default (SPEC brief: "float64 is the default on CPU"): importing silojax
enables ``jax_enable_x64``; a scene may still ask for float32 (``[scene] dtype``).
Heavy modules (jax-md, matplotlib) are imported lazily so that ``silojax --help`` is quick.
"""
import os as _os

import jax as _jax

if _os.environ.get("SILOJAX_X64", "1") != "0":
    _jax.config.update("jax_enable_x64", True)

# silojax.fluid's sparse solves are host callbacks that need the GIL; with asynchronous CPU
# dispatch an eager operation issued while such a computation runs waits for it holding the
# GIL (a deadlock, seen on one core). Synchronous dispatch, set before any array exists,
# rules that out; the DEM's long compiled chunks do not notice it (README, Performance).
# SILOJAX_ASYNC_DISPATCH=1 keeps JAX's default, for DEM-only work.
if _os.environ.get("SILOJAX_ASYNC_DISPATCH", "0") != "1":
    _jax.config.update("jax_cpu_enable_async_dispatch", False)

__version__ = "0.1.0"

_LAZY = {
    "Scene": "silojax.model",
    "Params": "silojax.model",
    "State": "silojax.model",
    "ContactLaw": "silojax.materials",
    "init_state": "silojax.engine",
    "make_step": "silojax.engine",
    "run": "silojax.runner",
    "RunResult": "silojax.runner",
    "SimulationUnstable": "silojax.runner",
    "load_scene": "silojax.scenefile",
    "stability_report": "silojax.stability",
}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(name)
