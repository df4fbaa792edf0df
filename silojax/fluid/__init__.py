"""Air flow by finite elements, air–particle flow on a moving (ALE) mesh (thesis
chapter V, docs/model.md).

- ``taylor_hood``: Taylor–Hood P2–P1 triangles: Stokes, Oseen/backward-Euler steps, steady
  Navier–Stokes, boundary forces by reaction;
- ``sparse``: differentiable sparse LU solves (SuperLU behind ``custom_linear_solve``);
- ``mesh``: gmsh meshes of the silo (or a channel) with circular particle holes;
- ``ale``: the mesh velocity (Laplace), element quality, field transfer after a remesh;
- ``particles``: particle mass and the thesis's repulsion 5.13–5.14;
- ``coupled``: the ALE air–particle step, rollouts and the remeshing driver;
- ``background``: a fixed air field and the drag it puts on DEM particles (``[air]``).
"""
import warnings as _warnings


def _sync_dispatch():
    """The air model's sparse solves are host callbacks that need the GIL; JAX's asynchronous
    CPU dispatch can deadlock them (``silojax.configure``). Importing silojax.fluid turns it
    off when JAX has not started yet, and warns when it has started with it on."""
    import jax
    from jax._src import xla_bridge

    if not xla_bridge.backends_are_initialized():
        jax.config.update("jax_cpu_enable_async_dispatch", False)
    elif jax.config.read("jax_cpu_enable_async_dispatch"):
        _warnings.warn("silojax.fluid: JAX runs with asynchronous CPU dispatch, under which the air model's "
                       "host-callback solves can deadlock; call silojax.configure() before making any array",
                       RuntimeWarning, stacklevel=3)


_sync_dispatch()
