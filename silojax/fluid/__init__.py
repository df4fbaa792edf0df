"""Air flow by finite elements (issue 6, thesis chapter V, SPEC §6) — in progress.

What is here: Taylor–Hood P2–P1 triangles (``taylor_hood``): steady Stokes, backward-Euler
Oseen steps and steady Navier–Stokes (Picard) on a mesh given by arrays, and a structured
rectangle mesher for the tests. Still to come (issue 6): the silo mesh with particle holes
from gmsh, sparse solves, ALE convection with the mesh velocity from a Laplace problem,
particle drag and motion, remeshing.
"""
