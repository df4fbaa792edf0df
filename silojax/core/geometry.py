"""Segment geometry shared by the DEM (walls) and the air model (holes, walls): the
closest point of a segment to a point, and the distance of points from segments.

A wall is a segment a→b with rounded ends: its closest point to x is a + s (b − a) with
s = clamp(((x − a)·(b − a)) / |b − a|², 0, 1), which covers the three cases (i)–(iii) of
the thesis's §4.2.2 (a particle beside the wall, or beyond either end) in one expression.
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from numpy.typing import ArrayLike


def closest_point_xy(x: ArrayLike, y: ArrayLike, ax: ArrayLike, ay: ArrayLike, bx: ArrayLike,
                     by: ArrayLike) -> tuple[ArrayLike, ArrayLike, ArrayLike]:
    """Closest point (p_x, p_y) of segments a→b to points (x, y), and its parameter s in [0, 1].

    Clamping s gives the rounded ends of the wall, i.e. the three cases (i)–(iii) of
    thesis §4.2.2 in one expression. Arguments broadcast component-wise.
    """
    # NumPy in, NumPy out (no JAX operation to compile for a set-up check); JAX otherwise
    xp = np if all(isinstance(v, np.ndarray | float | int) for v in (x, y, ax, ay, bx, by)) else jnp
    ex, ey = bx - ax, by - ay
    L2 = ex * ex + ey * ey
    s = xp.clip(((x - ax) * ex + (y - ay) * ey) / xp.where(L2 > 0, L2, 1.0), 0.0, 1.0)
    return ax + s * ex, ay + s * ey, s


def wall_distance(p: ArrayLike, a: ArrayLike, b: ArrayLike) -> np.ndarray:
    """Distance of points p [N, 2] from segments a→b ([W, 2] each, or one [2]): [N, W] or [N], m
    (``closest_point_xy``, the walls' own contact geometry), in NumPy."""
    p, a, b = np.asarray(p, float), np.asarray(a, float), np.asarray(b, float)
    one = a.ndim == 1
    a, b = np.atleast_2d(a), np.atleast_2d(b)
    px, py, _ = closest_point_xy(p[:, 0:1], p[:, 1:2], a[None, :, 0], a[None, :, 1], b[None, :, 0], b[None, :, 1])
    dist = np.hypot(p[:, 0:1] - np.asarray(px), p[:, 1:2] - np.asarray(py))
    return dist[:, 0] if one else dist


def disc_volume(radius: ArrayLike, thickness: ArrayLike) -> ArrayLike:
    """V = π r² t, m³: a disc of radius r (m), t (m) thick out of the plane (``Scene.thickness``);
    the one home of a disc's volume (its mass, the inlet's ml/s budget). NumPy or jnp arrays."""
    return np.pi * radius**2 * thickness


def inside_polygon(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Even–odd test of ``points`` [N, 2] against a closed polygon [M, 2] (NumPy)."""
    x, y = points[:, 0:1], points[:, 1:2]
    x0, y0 = poly[:, 0][None], poly[:, 1][None]
    x1, y1 = np.roll(poly[:, 0], -1)[None], np.roll(poly[:, 1], -1)[None]
    crosses = (y0 > y) != (y1 > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        xc = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
    return np.sum(crosses & (x < xc), axis=1) % 2 == 1
