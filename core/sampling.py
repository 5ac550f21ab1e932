"""Sample points: stratified numbers, uniform points on polygons and on clusters of polygons."""
from __future__ import annotations

import numpy as np

from .geometry import polygon_point, polygon_point_grid


def stratified_2d(rng, n_sets: int, k: int):
    """k*k jittered grid samples in [0,1)^2 for each of n_sets: (n_sets, k*k) u and v."""
    g = np.arange(k * k)
    u = (g % k + rng.random((n_sets, k * k))) / k
    v = (g // k + rng.random((n_sets, k * k))) / k
    return u, v


def shuffled(rng, u, v):
    """The same strata in an independent random order per row (pairs receiver and source strata)."""
    perm = np.argsort(rng.random(u.shape), axis=1)
    return np.take_along_axis(u, perm, 1), np.take_along_axis(v, perm, 1)


def square_to_polygon_params(nverts, s, t):
    """Map uniform (s, t) in the unit square to uniform parameters on triangles or quads.

    Triangles fold the square onto barycentric coordinates (s + t <= 1); quads are returned as
    they are (bilinear; uniform for parallelograms, close to it for planar convex quads).
    """
    tri = nverts == 3
    fold = tri & (s + t > 1)
    return np.where(fold, 1 - s, s), np.where(fold, 1 - t, t)


def points_on_polygons(verts, nverts, s, t):
    """Points (N, 3) on polygons (N, 4, 3) at uniform square samples (s, t)."""
    ps, pt = square_to_polygon_params(nverts, s, t)
    return polygon_point(verts, nverts, ps, pt)


def points_on_polygons_grid(verts, nverts, s, t):
    """R points per polygon: polygons (M, 4, 3), square samples s, t (M, R) -> (M, R, 3); the
    points of :func:`points_on_polygons` on each polygon repeated R times, without repeating
    the polygons."""
    ps, pt = square_to_polygon_params(np.asarray(nverts)[:, None], s, t)
    return polygon_point_grid(verts, nverts, ps, pt)


def pick_by_area(rng, cum_area, starts, ends, count):
    """For each range [starts[i], ends[i]) of a cumulative-area array, ``count`` random indices
    chosen with probability proportional to area. Returns (len(starts), count) int64."""
    base = np.where(starts > 0, cum_area[np.maximum(starts - 1, 0)], 0.0)
    top = cum_area[ends - 1]
    x = base[:, None] + rng.random((len(starts), count)) * (top - base)[:, None]
    idx = np.searchsorted(cum_area, x, side="right")
    return np.clip(idx, starts[:, None], (ends - 1)[:, None])
