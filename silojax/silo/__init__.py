"""Silos on top of the DEM: the vertical-sided silo with a hopper bottom of the thesis.

- ``geometry``: its five walls (``silo_walls``, ``hopper_height``, ``WALL_NAMES``) and the
  checks of a silo's shape (NumPy, and jnp for the walls so that an angle can be
  traced); it imports no other silojax module, and the air model's mesh uses it too;
- ``scenes``: the Table 4.1 soybeans, lattices of discs, a vertical bin;
- ``presets``: the thesis's fill and discharge as built runs (``thesis-fill``,
  ``thesis-discharge``);
- ``bed``: the settled bed a discharge starts from, and its cache;
- ``pressure`` and ``flow``: analyses of a results file: wall pressure by named wall and
  along C→D; discharge rate, flow zones, arches, Beverloo's law.

It imports ``silojax.core``, ``silojax.io`` and ``silojax.dem``.
"""
