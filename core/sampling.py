"""Sample points: stratified numbers, uniform points on polygons and on clusters of polygons, and
sampling sequences that stratify neighbouring points against one another."""
from __future__ import annotations

import numpy as np

from .geometry import (dot_cm, polygon_point, polygon_point_grid, triangle_solid_angle_cm,
                       unit_cm)


def stratified_2d(rng, n_sets: int, k: int):
    """k*k jittered grid samples in [0,1)^2 for each of n_sets: (n_sets, k*k) u and v."""
    ju = rng.random((n_sets, k * k))
    return stratify_2d(ju, rng.random((n_sets, k * k)), k)


def stratify_2d(ju, jv, k: int):
    """The k*k jittered grid samples of :func:`stratified_2d` from given uniform jitters ju, jv
    (n_sets, k*k): cell g of each row is ``((g % k + ju) / k, (g // k + jv) / k)``."""
    g = np.arange(k * k)
    return (g % k + ju) / k, (g // k + jv) / k


def shuffled(rng, u, v):
    """The same strata in an independent random order per row (pairs receiver and source strata)."""
    return shuffle_rows(rng.random(u.shape), u, v)


def shuffle_rows(keys, u, v):
    """u, v (n, m) with each row reordered by the order of its uniform ``keys`` (n, m): the
    permutation of :func:`shuffled`, from given numbers."""
    perm = np.argsort(keys, axis=1)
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


def cosine_directions(normals, a, b):
    """Cosine-distributed unit directions (N, 3) about unit ``normals`` (N, 3) from uniform
    numbers a, b (N,) in [0, 1) (Malley's method: uniform on the disc, projected up): the share
    of such rays that hit a surface estimates the form factor to it."""
    r = np.sqrt(a)
    phi = 2 * np.pi * b
    helper = np.where(np.abs(normals[:, :1]) > 0.9, np.array([[0.0, 1, 0]]), np.array([[1.0, 0, 0]]))
    t1 = np.cross(normals, helper)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(normals, t1)
    z = np.sqrt(np.maximum(1 - r * r, 0))
    return (r * np.cos(phi))[:, None] * t1 + (r * np.sin(phi))[:, None] * t2 + z[:, None] * normals


def _unit(v):
    n = np.sqrt(np.einsum("...k,...k->...", v, v))
    return v / np.where(n > 0, n, 1.0)[..., None]


def _spherical_triangle_c(a, b, c, u, v):
    """:func:`spherical_triangle_directions` on component-major unit corners (3, N)."""
    cb, cc = dot_cm(a, c), dot_cm(a, b)

    def corner(p, q, r):
        # the angle at p between the great circles through q and through r
        return np.arccos(np.clip(dot_cm(unit_cm(q - dot_cm(q, p) * p),
                                        unit_cm(r - dot_cm(r, p) * p)), -1.0, 1.0))
    alpha, beta, gamma = corner(a, b, c), corner(b, c, a), corner(c, a, b)
    area = np.maximum(alpha + beta + gamma - np.pi, 0.0)
    part = u * area
    s, t = np.sin(part - alpha), np.cos(part - alpha)
    sin_a, cos_a = np.sin(alpha), np.cos(alpha)
    uu = t - cos_a
    vv = s + sin_a * cc
    den = (vv * s + uu * t) * sin_a
    ok = np.abs(den) > 0
    q = np.where(ok, ((vv * t - uu * s) * cos_a - vv) / np.where(ok, den, 1.0), 1.0)
    q = np.clip(q, -1.0, 1.0)
    c_hat = q * a + np.sqrt(np.maximum(1 - q * q, 0.0)) * unit_cm(c - cb * a)
    cos_b = dot_cm(c_hat, b)
    z = np.clip(1.0 - v * (1.0 - cos_b), -1.0, 1.0)
    d = z * b + np.sqrt(np.maximum(1 - z * z, 0.0)) * unit_cm(c_hat - cos_b * b)
    return unit_cm(d)


def spherical_triangle_directions(a, b, c, u, v):
    """Unit directions (..., 3) distributed uniformly in solid angle over the spherical triangles
    with unit corners a, b, c (..., 3), from uniform numbers u, v (...) in [0, 1) (Arvo,
    "Stratified sampling of spherical triangles", SIGGRAPH 1995: u picks the sub-triangle of
    area u * omega, v the point along its far edge; stratified u, v give stratified directions).

    Seen from a point next to a polygon, a direction uniform in the polygon's solid angle and
    weighted by the receiving cosine has a bounded weight however close the two are, where a
    point uniform on the polygon's area has the unbounded kernel cos cos / r^2. Triangles must be
    proper (solid angle > 0, each side < pi); callers give the tiny ones area samples."""
    shape = np.shape(u)
    a, b, c = (np.ascontiguousarray(np.moveaxis(np.asarray(x, np.float64), -1, 0)).reshape(3, -1)
               for x in (a, b, c))
    d = _spherical_triangle_c(a, b, c, np.ravel(u), np.ravel(v))
    return np.moveaxis(d.reshape((3,) + shape), 0, -1)


#: Below this solid angle (sr) a polygon is sampled by area: its directions are then uniform in
#: solid angle to within its angular size, and Arvo's formulas lose digits.
SMALL_SOLID_ANGLE = 1e-4


def polygon_solid_angle_samples(x, normals, verts, nverts, poly_normals, u, v):
    """Points on polygons seen from points ``x``, uniform in the polygon's solid angle, and the
    weight of each as a sample of the form factor.

    Parameters
    ----------
    x : (N, 3) receiving points, normals : (N, 3) their unit normals
    verts : (N, 4, 3) padded source polygons, nverts : (N,), poly_normals : (N, 3) their unit
        normals (a polygon radiates from its front only)
    u, v : (N,) uniform numbers in [0, 1) (u chooses between a quad's two triangles by their
        solid angles and is then reused)

    Returns
    -------
    y : (N, 3) points on the polygons
    w : (N,) ``omega * max(n_x . dir, 0)``, 0 where x is not in front of the polygon: the
        mean of ``w / pi`` over directions uniform in the solid angle omega is the point's form
        factor to the polygon, and ``sum w V / sum w`` the share of it that the rays find open.
    """
    xc = np.ascontiguousarray(np.asarray(x, np.float64).T)                 # (3, N)
    r = np.asarray(verts, np.float64).transpose(1, 2, 0) - xc[None]        # (4, 3, N)
    quad = np.asarray(nverts) == 4
    om1 = triangle_solid_angle_cm(r[0], r[1], r[2])
    om2 = np.where(quad, triangle_solid_angle_cm(r[0], r[2], r[3]), 0.0)
    om = om1 + om2
    first = u * np.where(om > 0, om, 1.0) < om1
    uu = np.where(first, u * om / np.where(om1 > 0, om1, 1.0),
                  (u * om - om1) / np.where(om2 > 0, om2, 1.0))
    uu = np.clip(uu, 0.0, 1.0 - 1e-12)
    b = np.where(first, r[1], r[2])
    c = np.where(first, r[2], r[3])
    d = _spherical_triangle_c(unit_cm(r[0]), unit_cm(b), unit_cm(c), uu, np.asarray(v))
    pn = np.ascontiguousarray(np.asarray(poly_normals, np.float64).T)
    height = -dot_cm(r[0], pn)                                            # x in front of the plane
    along = -dot_cm(d, pn)
    y = xc + d * (height / np.where(along > 0, along, 1.0))
    small = om < SMALL_SOLID_ANGLE
    if small.any():
        ys = points_on_polygons(verts[small], np.asarray(nverts)[small], u[small], v[small]).T
        y[:, small] = ys
        d[:, small] = unit_cm(ys - xc[:, small])
    w = om * np.maximum(dot_cm(np.ascontiguousarray(np.asarray(normals, np.float64).T), d), 0.0)
    return (np.ascontiguousarray(y.T),
            np.where(((height > 0) & (along > 0)) | (small & (height > 0)), w, 0.0))


def pick_by_area(rng, cum_area, starts, ends, count):
    """For each range [starts[i], ends[i]) of a cumulative-area array, ``count`` random indices
    chosen with probability proportional to area. Returns (len(starts), count) int64."""
    return pick_by_area_at(rng.random((len(starts), count)), cum_area, starts, ends)


def pick_by_area_at(x, cum_area, starts, ends):
    """The indices of :func:`pick_by_area` for given uniform numbers x (len(starts), count):
    the entry of range i whose share of the range's cumulative area holds x[i, j]."""
    base = np.where(starts > 0, cum_area[np.maximum(starts - 1, 0)], 0.0)
    top = cum_area[ends - 1]
    x = base[:, None] + x * (top - base)[:, None]
    idx = np.searchsorted(cum_area, x, side="right")
    return np.clip(idx, starts[:, None], (ends - 1)[:, None])


#: Additive recurrences that spread consecutive indices over [0, 1) and [0, 1)^2 (the golden
#: ratio's and the plastic number's; Roberts' R2 sequence), and offsets that decorrelate the
#: entries of one leaf.
GOLDEN = 0.6180339887498949
R2_SEQUENCE = (0.7548776662466927, 0.5698402909980532)
ENTRY_OFFSET = (0.41421356237309503, 0.7320508075688772)


def sequence_offsets(origin, sequence, entries=None):
    """Offsets (m, d) in [0, 1) for points at indices ``sequence`` (m,) of a sampling sequence:
    ``frac(origin + sequence * step + entries * ENTRY_OFFSET)``, step :data:`GOLDEN` (d = 1)
    or :data:`R2_SEQUENCE` (d = 2), ``origin`` (d,) uniform random (one per render).

    Each offset is uniform because the origin is, so every estimate stays unbiased point by
    point; but consecutive indices get offsets spread evenly rather than independently (a
    Cranley-Patterson rotated lattice). The local pass counts the indices along neighbouring
    points on the film (Z order; per leaf for the CDF offset, per source for the rays'
    targets, :func:`rank_among_equal`), so their errors cancel in any block of neighbouring
    points instead of adding up. ``entries`` (m,): the source nodes, so that different links'
    patterns differ."""
    origin = np.asarray(origin, np.float64)
    d = len(origin)
    step = (GOLDEN,) if d == 1 else R2_SEQUENCE
    s = np.asarray(sequence, np.float64)
    e = None if entries is None else np.asarray(entries, np.float64)
    # One contiguous row per dimension (a (m, d) array's columns are strided: 5x slower),
    # returned transposed as (m, d).
    out = np.empty((d, len(s)))
    tmp = np.empty(len(s))
    for k in range(d):
        c = out[k]
        np.multiply(s, step[k], out=c)
        c += origin[k]
        if e is not None:
            c += np.multiply(e, ENTRY_OFFSET[k], out=tmp)
        c -= np.floor(c, out=tmp)
    return out.T


def rank_among_equal(keys, n_keys, groups=None):
    """Each entry's rank (m,) among the entries of ``keys`` (m,) equal to its own, in the
    order given: ``[2, 0, 2, 2, 0] -> [0, 0, 1, 2, 1]``. ``keys`` are labels in
    ``[0, n_keys)``; below 2^16 labels the sort is numpy's radix sort (linear). The local pass
    numbers the rays to one source this way, in the order of the points' sampling sequence, so
    that the rays of neighbouring points to that source take consecutive indices of
    :func:`sequence_offsets`.

    ``groups`` (m,), non-decreasing: the rank counts only the entries of the entry's own group
    (the count restarts at 0 in each), ``groups=[0, 0, 0, 1, 1]`` above giving
    ``[0, 0, 1, 0, 0]``."""
    keys = np.asarray(keys)
    if n_keys <= 1 << 16:
        keys = keys.astype(np.uint16)
    m = len(keys)
    order = np.argsort(keys, kind="stable")
    ks = keys[order]
    # runs of equal labels in sorted order (each in the order given), split where the group
    # changes: a rank is the position in its run
    start = np.ones(m, bool)
    if m > 1:
        start[1:] = ks[1:] != ks[:-1]
        if groups is not None:
            gs = np.asarray(groups)[order]
            start[1:] |= gs[1:] != gs[:-1]
    pos = np.arange(m)
    first = np.maximum.accumulate(np.where(start, pos, 0)) if m else pos
    rank = np.empty(m, np.int64)
    rank[order] = pos - first
    return rank


#: Multipliers of :func:`keyed_uniform` (splitmix64's increment and finaliser).
_MIX_STEP = np.uint64(0x9E3779B97F4A7C15)
_MIX_A = np.uint64(0xBF58476D1CE4E5B9)
_MIX_B = np.uint64(0x94D049BB133111EB)


def _mix64(z):
    """splitmix64's finaliser on uint64 arrays (wrapping arithmetic): a bijection whose outputs
    for consecutive inputs are statistically independent."""
    z = (z ^ (z >> np.uint64(30))) * _MIX_A
    z = (z ^ (z >> np.uint64(27))) * _MIX_B
    return z ^ (z >> np.uint64(31))


def keyed_uniform(seed, stream, index):
    """Uniform numbers in [0, 1) (float64, 53 bits) that are a function of (``seed``,
    ``stream``, ``index``) alone: ``index`` (any shape) non-negative integers, ``seed`` and
    ``stream`` integers. Unlike a generator's stream, the number of an index does not depend
    on which other indices are asked for, or in what batches: the renderer keys its camera
    samples by (pixel, sample, coordinate) this way, so an image does not depend on how its
    pixels are cut into blocks or spread over threads. (The unit number of
    :func:`keyed_rows`' state for the index.)"""
    return _unit_float(keyed_rows(seed, stream, index))


def _unit_float(z):
    """uint64 states to uniform float64 in [0, 1): their top 53 bits."""
    return (z >> np.uint64(11)).astype(np.float64) * (1.0 / 9007199254740992.0)


def _stream_state(seed, stream):
    """The uint64 state (1,) a keyed stream starts from: :func:`keyed_uniform`'s hash of seed
    and stream, with each further part of a tuple ``stream`` mixed in after the first."""
    parts = tuple(stream) if isinstance(stream, (tuple, list)) else (stream,)
    z = _mix64(np.array([(int(seed) & 0xFFFFFFFF) << 32 | (int(parts[0]) & 0xFFFFFFFF)],
                        np.uint64))
    with np.errstate(over="ignore"):
        for p in parts[1:]:
            z = _mix64(z + np.uint64((int(p) + 1) & 0xFFFFFFFFFFFFFFFF) * _MIX_STEP)
    return z


def keyed_rows(seed, stream, keys):
    """Row states (m,) uint64, one per key: a hash of (``seed``, ``stream``, ``keys[i]``),
    ``keys`` (m,) non-negative integers below 2^64, ``stream`` an integer or a tuple of
    integers (e.g. what is sampled, the pass and the round). :func:`row_uniforms` draws a
    row's numbers from its state, so each row's numbers are a function of its key alone,
    whichever rows are drawn together, in whatever batches or threads."""
    base = _stream_state(seed, stream)
    k = np.atleast_1d(np.asarray(keys)).astype(np.uint64)
    with np.errstate(over="ignore"):
        return _mix64(base + (k + np.uint64(1)) * _MIX_STEP)


def row_uniforms(rows, first, count):
    """Uniform numbers (m, count) in [0, 1) (float64, 53 bits): entry (i, j) is number
    ``first + j`` of the row whose state is ``rows[i]`` (:func:`keyed_rows`). Callers give
    each use of a row (a jitter, a shuffle, a choice) its own range of numbers."""
    j = np.arange(int(first), int(first) + int(count), dtype=np.uint64) + np.uint64(1)
    with np.errstate(over="ignore"):
        z = _mix64(np.asarray(rows, np.uint64)[:, None] + j[None, :] * _MIX_STEP)
    return _unit_float(z)


def keyed_strata(rows, k: int):
    """The visibility rays' numbers of keyed rows (m,) (:func:`keyed_rows`), k*k rays a row:
    jittered grid samples (u, v) for one end, and the other end's jittered grid in an
    independent order per row (a, b), each (m, k*k): numbers 0 to 5 k^2 of each row, as
    :func:`stratified_2d` and :func:`shuffled` draw them from a generator."""
    R = k * k
    u, v = stratify_2d(row_uniforms(rows, 0, R), row_uniforms(rows, R, R), k)
    a, b = shuffle_rows(row_uniforms(rows, 4 * R, R),
                        *stratify_2d(row_uniforms(rows, 2 * R, R), row_uniforms(rows, 3 * R, R),
                                     k))
    return u, v, a, b


def pair_keys(recv, src):
    """One integer key (m,) uint64 per pair of node indices (both below 2^32): ``recv``'s in
    the high half, ``src``'s in the low."""
    return (np.asarray(recv).astype(np.uint64) << np.uint64(32)) | np.asarray(src).astype(np.uint64)


def z_order(x, y):
    """Morton code (n,) int64 of pixel coordinates x, y (n,) < 2^31: their bits interleaved,
    so that pixels close on the film are mostly close in the code's order."""
    def spread(v):
        v = np.asarray(v, np.int64) & 0x7FFFFFFF
        v = (v | (v << 16)) & 0x0000FFFF0000FFFF
        v = (v | (v << 8)) & 0x00FF00FF00FF00FF
        v = (v | (v << 4)) & 0x0F0F0F0F0F0F0F0F
        v = (v | (v << 2)) & 0x3333333333333333
        return (v | (v << 1)) & 0x5555555555555555
    return spread(x) | (spread(y) << 1)


def z_order_ranks(x, y):
    """Each pixel's (or texel's) rank (n,) in Z order of its coordinates x, y (n,); equal
    coordinates keep their order. The sequence index to give :func:`sequence_offsets`."""
    rank = np.empty(len(x), np.int64)
    rank[np.argsort(z_order(x, y), kind="stable")] = np.arange(len(x))
    return rank
