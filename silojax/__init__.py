"""silojax: a differentiable granular-flow (DEM) simulator for silos, in JAX.

Importing silojax changes nothing in JAX. Call ``silojax.configure()`` once, before any
array is made, for the settings silojax is tested with: float64 (the default dtype of every
scene), synchronous CPU dispatch (which the air model's host-callback solves need) and
XLA's classic CPU emitters, which compile a scene in about 35 % less time. The
command line, the tests and the notebooks call it; a scene that asks for float64 while
JAX is in 32-bit mode is refused with a message saying so.

Heavy modules (jax, jax-md, matplotlib) are imported lazily, so ``silojax --help`` is quick.
"""
from __future__ import annotations

__version__ = "0.1.0"

_LAZY = {
    "Scene": "silojax.dem.model",
    "Params": "silojax.dem.model",
    "State": "silojax.dem.model",
    "Discs": "silojax.dem.model",
    "Walls": "silojax.dem.model",
    "ContactLaw": "silojax.dem.materials",
    "make_run": "silojax.dem.engine",
    "init_state": "silojax.dem.engine",
    "make_step": "silojax.dem.engine",
    "run": "silojax.dem.runner",
    "RunResult": "silojax.dem.runner",
    "SimulationUnstable": "silojax.dem.runner",
    "load_scene": "silojax.config.scenefile",
    "stability_report": "silojax.dem.stability",
}


_CLASSIC_EMITTERS = "--xla_cpu_use_fusion_emitters=false"


def default_compile_cache():
    """Where the command line keeps its persistent XLA compilation cache, or None for none.

    ``SILOJAX_COMPILE_CACHE`` names the folder (``0``, ``off`` or empty: no cache); without
    it, ``$XDG_CACHE_HOME/silojax/xla`` (``~/.cache/silojax/xla``; a relative
    ``XDG_CACHE_HOME`` is ignored, as the XDG rules say). None as well when
    ``JAX_COMPILATION_CACHE_DIR`` is set (JAX then uses that folder itself), and when the
    folder cannot be made or written (a read-only home): a run then compiles as without a
    cache, with no warning per compile. The folder is not pruned: it grows by a few MB per
    distinct scene; delete it, or turn it off, to reclaim the space.
    """
    import os
    from pathlib import Path

    if "JAX_COMPILATION_CACHE_DIR" in os.environ:
        return None
    v = os.environ.get("SILOJAX_COMPILE_CACHE")
    try:
        if v is not None:
            if v.strip().lower() in ("", "0", "off", "no", "false"):
                return None
            path = Path(v).expanduser()
        else:
            xdg = os.environ.get("XDG_CACHE_HOME", "")
            base = Path(xdg) if xdg and os.path.isabs(xdg) else Path.home() / ".cache"
            path = base / "silojax" / "xla"
        path.mkdir(parents=True, exist_ok=True)
    except (OSError, RuntimeError):  # no home directory, a ~user that does not exist, no permission
        return None
    return path if os.access(path, os.W_OK) else None


def configure(*, x64: bool = True, async_dispatch: bool | None = False, cpu_devices: int | None = None,
              fast_compile: bool = True, compile_cache=None) -> None:
    """Set JAX's process-wide options for silojax; call before any array exists.

    ``x64``: 64-bit floats (``jax_enable_x64``), which scenes use unless they ask for
    float32. ``async_dispatch``: JAX's asynchronous CPU dispatch. silojax.fluid's sparse
    solves are host callbacks that need the GIL; with asynchronous dispatch an eager
    operation issued while such a computation runs can wait for it holding the GIL (a
    deadlock, seen on one core), so the default turns it off. The DEM's long compiled
    chunks run at the same speed either way (README, Performance). ``None`` leaves JAX's
    setting alone. The dispatch mode is fixed once JAX has made its CPU client: changing it
    later raises RuntimeError rather than being silently ignored. ``cpu_devices``: how many
    CPU devices JAX makes (``jax_num_cpu_devices``), over which a sweep can split its cases
    (``silojax sweep --devices N``); also fixed once JAX has started. ``fast_compile``
    (default): XLA's CPU backend emits its fused kernels with the classic LLVM IR emitters
    (``--xla_cpu_use_fusion_emitters=false`` in ``XLA_FLAGS``, unless ``XLA_FLAGS`` already
    names that flag), which compile a DEM step in about 35 % less time at the same step speed
    (docs/performance.md, Start-up). The last bits of the arithmetic differ from XLA's
    fusion emitters, so a chaotic bed packs differently; the tests run with this setting
    (the two that held only for the other rounding were made to hold for both).
    ``False`` leaves ``XLA_FLAGS`` alone, as does an ``XLA_FLAGS`` that names a flag file
    (a value not starting with ``-``). Read when JAX makes its CPU client, so also fixed then.
    ``compile_cache``: a folder for JAX's persistent compilation cache, so that a program
    compiled once (a chunk of a scene, its gradient) is read back in a later process instead
    of compiled again; every compile is kept, the small eager ones of a scene's set-up too. The command line passes
    ``default_compile_cache()``; None leaves JAX's setting alone.
    """
    import os

    import jax
    from jax._src import xla_bridge  # (no public way to ask whether the CPU client exists)

    flags = os.environ.get("XLA_FLAGS", "")
    is_file = bool(flags.strip()) and not flags.lstrip().startswith("-")  # XLA reads flags from that file
    if fast_compile and not is_file and "xla_cpu_use_fusion_emitters" not in flags:  # a flag the user set wins
        if xla_bridge.backends_are_initialized():
            raise RuntimeError("silojax.configure(fast_compile=...) must come before JAX makes its first "
                               "array: call it at the start of the program")
        # first: XLA stops reading XLA_FLAGS at a token that is not a --flag, so a flag
        # appended after one (such as "intra_op_parallelism_threads=1") would be ignored
        os.environ["XLA_FLAGS"] = (_CLASSIC_EMITTERS + " " + flags).strip()

    jax.config.update("jax_enable_x64", bool(x64))
    if compile_cache is not None:
        jax.config.update("jax_compilation_cache_dir", str(compile_cache))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    if cpu_devices is not None:
        if xla_bridge.backends_are_initialized():
            if len(jax.devices("cpu")) != int(cpu_devices):
                raise RuntimeError(f"silojax.configure(cpu_devices={cpu_devices}) must come before JAX makes its "
                                   f"first array (it has {len(jax.devices('cpu'))} CPU devices)")
        else:
            jax.config.update("jax_num_cpu_devices", int(cpu_devices))
    if async_dispatch is None:
        return
    if xla_bridge.backends_are_initialized():
        if bool(jax.config.read("jax_cpu_enable_async_dispatch")) != bool(async_dispatch):
            raise RuntimeError("silojax.configure(async_dispatch=...) must come before JAX makes its first "
                               "array: call it at the start of the program")
        return
    jax.config.update("jax_cpu_enable_async_dispatch", bool(async_dispatch))


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(name)
