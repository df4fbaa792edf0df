"""Air flow by finite elements, air–particle flow on a moving (ALE) mesh (issue 6, thesis
chapter V, SPEC §6).

- ``taylor_hood``: Taylor–Hood P2–P1 triangles: Stokes, Oseen/backward-Euler steps, steady
  Navier–Stokes, boundary forces by reaction;
- ``sparse``: differentiable sparse LU solves (SuperLU behind ``custom_linear_solve``);
- ``mesh``: gmsh meshes of the silo (or a channel) with circular particle holes;
- ``ale``: the mesh velocity (Laplace), element quality, field transfer after a remesh;
- ``particles``: particle mass and the thesis's repulsion 5.13–5.14;
- ``coupled``: the ALE air–particle step, rollouts and the remeshing driver;
- ``background``: a fixed air field and the drag it puts on DEM particles (``[air]``).
"""
# ``silojax/__init__`` turns off asynchronous CPU dispatch, which the host-callback solves
# need (see there).
