"""The discrete element method, for any scene of discs and wall segments.

From the records up:

- ``model``: ``Scene`` (static choices: sizes, integrator, neighbour strategy; compiled
  in), ``Params`` (traced numbers: contact laws, gravity, walls) and ``State`` (its
  ``Particles`` and everything else a step carries forward), and the records a run is built
  from: ``Discs`` (the discs at t = 0) and ``Walls`` (segments, sensor bins, which take part);
- ``materials`` (``ContactLaw``: k, η from a restitution, μ), ``contact`` (pair and wall
  force laws), ``neighbors`` (jax-md's neighbour lists, the tangential springs' remap),
  ``integrate`` (velocity Verlet, the implicit dashpot's scheme); air drag is
  ``silojax.core.drag``'s, shared with the air model;
- ``inlet`` and ``discharge``: the inlet that inserts discs and the outlet that removes
  them, as blocks of the step;
- ``forces`` (the contact laws applied to pairs and walls; ``DEMDynamics``, what the
  integrators step), ``implicit`` (the implicit dashpot's CG solve), ``observe`` (the wall
  bins' force sums, energies, contact lists), ``step`` (``make_step`` and the in-run
  checks) and ``assemble`` (``make_run``: discs, walls and contact laws in; scene, params and
  state out, composed of ``make_scene``, ``make_params`` and ``init_state``);
- ``engine``: the public names of those five in one place (``engine.make_run``,
  ``engine.make_step``, ...);
- ``stability``: the guard that refuses an unstable Δt before a run starts;
- ``rollouts``: ``rollout`` and ``batched_rollout`` (pure, differentiable, vmappable),
  the batch's step, and the guard every entry point calls;
- ``capacity`` (the lists' sizes between chunks), ``fill_prefix`` (a fill's chunk on its
  active slots) and ``checkpoints`` (a state saved and loaded);
- ``runner``: ``run`` (``lax.scan`` chunks driven from Python: samples, checkpoints,
  overflow), which uses those three;
- ``sensors``: in-run observables (bed height, the mean force on a wall);
- ``setup``: ``Setup``, a built run (scene, params, state and its record) as the command
  line runs it.

It imports ``silojax.core`` and ``silojax.io`` only.
"""
