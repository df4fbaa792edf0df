"""Scene files: the TOML schema of a DEM scene (``scenefile``: tables, keys, allowed ranges,
the errors that name them) and its loader, which builds a ``silojax.dem.setup.Setup``; and
``build.build(spec)``, one way to build a run from a preset, a scene file or its tables.
The bundled examples are in ``silojax/scenes/``. It imports every layer below it (``dem``,
``silo``, and ``fluid`` for a scene's air field)."""
