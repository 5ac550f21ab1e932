"""Receiver quadrature for area-averaged form factors: where on a receiver the point-to-source
value is evaluated, and how finely.

:func:`core.form_factors.element_to_element` integrates the exact point-to-polygon value over
the receiver with one of these rules. Tensor Gauss-Legendre rules on the bilinear parameter
square (:func:`receiver_quadrature`; a triangle is the square collapsed onto vertex 2) serve
pairs apart; the order follows the gap between the two elements relative to the receiver's
size (:func:`auto_order`). Next to a source that touches the receiver along an edge the value
has a log-type singularity there, and a composite rule graded towards that edge
(:func:`graded_receiver_quadrature`) takes its place.
"""
from __future__ import annotations

import numpy as np

from .geometry import polygon_centroids

__all__ = ["GRADED", "GRADED_ORDER", "GRADED_LEVELS", "GRADED_MAX_LEVELS", "receiver_quadrature",
           "graded_receiver_quadrature", "graded_cells", "graded_shape", "shared_edge",
           "touching_side", "sizes_distance", "auto_order"]

_GAUSS_CACHE: dict = {}


def _gauss01(q):
    """Gauss-Legendre nodes and weights on [0, 1] (cached)."""
    if q not in _GAUSS_CACHE:
        x, w = np.polynomial.legendre.leggauss(q)
        _GAUSS_CACHE[q] = (0.5 * (x + 1.0), 0.5 * w)
    return _GAUSS_CACHE[q]


def _bilinear_rule(verts, nverts, S, T, W):
    """Points (N, K, 3) and weights (N, K) of the parametric rule (S, T, W) (K,) on polygons:
    the bilinear map of the square (a triangle is the quad with vertex 3 = vertex 2, Duffy's
    collapsed square), weights times the map's Jacobian, so they sum to the area."""
    verts = np.asarray(verts, np.float64)
    v = verts.copy()
    v[:, 3] = np.where((np.asarray(nverts) == 3)[:, None], verts[:, 2], verts[:, 3])
    s = np.asarray(S, np.float64)[None, :, None]
    t = np.asarray(T, np.float64)[None, :, None]
    v0, v1, v2, v3 = (v[:, k][:, None, :] for k in range(4))
    p = (1 - s) * (1 - t) * v0 + s * (1 - t) * v1 + s * t * v2 + (1 - s) * t * v3
    ds = (1 - t) * (v1 - v0) + t * (v2 - v3)
    dt = (1 - s) * (v3 - v0) + s * (v2 - v1)
    jac = np.linalg.norm(np.cross(ds, dt), axis=2)
    return p, jac * np.asarray(W, np.float64)[None]


def receiver_quadrature(verts, nverts, order):
    """Quadrature points and weights on polygons: ``order x order`` Gauss points.

    Quads use the bilinear map of the parametric square (:func:`core.geometry.polygon_point`);
    a triangle is the quad with vertex 3 = vertex 2 (the collapsed square, Duffy's map), so one
    rule serves both. Weights include the Jacobian, so they sum to the polygon's area (exactly,
    for planar polygons).

    Parameters
    ----------
    verts : (N, 4, 3) float64 padded polygons; nverts : (N,) 3 | 4; order : int >= 1

    Returns
    -------
    points : (N, order**2, 3) float64, weights : (N, order**2) float64
    """
    g, w = _gauss01(order)
    return _bilinear_rule(verts, nverts, np.repeat(g, order), np.tile(g, order),
                          np.outer(w, w).ravel())


#: Gauss points per direction in each cell of :func:`graded_receiver_quadrature`, the fewest
#: halvings towards the touching edge, and the most.
GRADED_ORDER = 6
GRADED_LEVELS = 3
GRADED_MAX_LEVELS = 5
_GRADED_CACHE: dict = {}


def graded_cells(q, levels, aspect=0):
    """The parametric rule (S, T, W) graded towards the side s = 0: strips [1/2, 1],
    [1/4, 1/2], ..., [0, 2^-levels] across it, each cut along it into cells about as long as
    wide for a receiver ``2^aspect`` times as long along the edge as across it, each cell with
    q x q Gauss points (cached)."""
    key = (q, levels, aspect)
    if key not in _GRADED_CACHE:
        g, w = _gauss01(q)
        S, T, W = [], [], []
        edges = [1.0 / 2 ** k for k in range(levels + 1)] + [0.0]
        for a, b in zip(edges[1:], edges[:-1]):
            nt = int(np.clip(round(2.0 ** aspect / (b - a)), 1, 2 ** GRADED_MAX_LEVELS))
            for j in range(nt):
                t0, t1 = j / nt, (j + 1) / nt
                ss, tt = np.meshgrid(a + (b - a) * g, t0 + (t1 - t0) * g, indexing="ij")
                S.append(ss.ravel()); T.append(tt.ravel())
                W.append(np.outer(w * (b - a), w * (t1 - t0)).ravel())
        _GRADED_CACHE[key] = (np.concatenate(S), np.concatenate(T), np.concatenate(W))
    return _GRADED_CACHE[key]


def graded_shape(recv_verts, side, src_verts):
    """Per pair, the levels and aspect class of :func:`graded_cells`: halvings until the
    finest strip is below the source's extent (the length the value varies on next to the
    edge), and the receiver's length along the edge over its width across it, as a power of 2
    (-2 ... 2)."""
    rv = np.asarray(recv_verts, np.float64)
    mids = 0.5 * np.stack([rv[:, 3] + rv[:, 0], rv[:, 1] + rv[:, 2], rv[:, 0] + rv[:, 1],
                           rv[:, 2] + rv[:, 3]], axis=1)                        # (N, 4, 3)
    ends = np.stack([rv[:, [3, 0]], rv[:, [1, 2]], rv[:, [0, 1]], rv[:, [2, 3]]], axis=1)
    i = np.arange(len(rv))
    opposite = np.array([1, 0, 3, 2])[side]
    width = np.linalg.norm(mids[i, opposite] - mids[i, side], axis=1)
    e = ends[i, side]
    length = np.linalg.norm(e[:, 1] - e[:, 0], axis=1)
    sv = np.asarray(src_verts, np.float64)
    extent = np.linalg.norm(sv.max(axis=1) - sv.min(axis=1), axis=1)
    ratio = width / np.maximum(np.minimum(extent, np.maximum(length, 1e-300)), 1e-300)
    # (a margin keeps round-off at powers of 2 from choosing: scaled and translated copies of
    # a pair take the same rule)
    levels = np.clip(np.ceil(np.log2(np.maximum(ratio, 1.0)) - 1e-6) + GRADED_LEVELS,
                     GRADED_LEVELS, GRADED_MAX_LEVELS).astype(int)
    aspect = np.clip(np.floor(np.log2(np.maximum(length, 1e-300) /
                                      np.maximum(width, 1e-300)) + 0.5 + 1e-6), -2, 2).astype(int)
    return levels, aspect


def graded_receiver_quadrature(verts, nverts, side, order=GRADED_ORDER, levels=None,
                               src_verts=None):
    """A composite rule on polygons graded towards one side of each one's parameter square.

    Next to a source that touches a receiver's edge (the shared edge of two perpendicular
    walls, a box standing on a floor) the point-to-source value has a log-type singularity
    along the edge and at its ends, where a tensor Gauss rule converges only as order**-4
    (order 8: 6e-4 relative for perpendicular rectangles of unequal sides, 5e-2 for acute
    wedges of triangles). Cells that halve towards the edge (at least :data:`GRADED_LEVELS`
    times, more while the finest strip is wider than the source), cut about square along it,
    bring that to below 1e-4 and 1e-3 with order 6 (``tests/core/test_form_factors.py``).

    ``side`` (N,): 0 the side s = 0, 1 s = 1, 2 t = 0, 3 t = 1 of the bilinear square (for a
    triangle, the collapsed square of :func:`receiver_quadrature`: t = 0 is edge v0 v1, s = 0
    edge v0 v2, s = 1 edge v1 v2). ``levels``: a fixed number of halvings for every pair
    (square cells for a square receiver), else from ``src_verts`` (N, 4, 3) per pair.
    Returns points (N, K, 3) and weights (N, K) summing to the area; with per-pair shapes K is
    the largest and the others' weights are padded with zeros."""
    verts = np.asarray(verts, np.float64)
    side = np.asarray(side)
    N = len(side)
    if levels is not None or src_verts is None:
        lv = np.full(N, GRADED_LEVELS if levels is None else int(levels))
        asp = np.zeros(N, int)
    else:
        lv, asp = graded_shape(verts, side, src_verts)
    shapes = sorted(set(zip(lv.tolist(), asp.tolist())))
    rules = {sh: graded_cells(int(order), *sh) for sh in shapes}
    K = max(len(r[0]) for r in rules.values())
    S = np.zeros((N, K)); T = np.zeros((N, K)); W = np.zeros((N, K))
    for sh, (S0, T0, W0) in rules.items():
        m = (lv == sh[0]) & (asp == sh[1])
        k = len(S0)
        for j, (ss, tt) in enumerate(((S0, T0), (1 - S0, T0), (T0, S0), (T0, 1 - S0))):
            mm = m & (side == j)
            S[mm, :k], T[mm, :k] = ss, tt
        W[m, :k] = W0
        S[m, k:], T[m, k:] = 0.5, 0.5
    v = verts.copy()
    v[:, 3] = np.where((np.asarray(nverts) == 3)[:, None], verts[:, 2], verts[:, 3])
    s, t = S[:, :, None], T[:, :, None]
    v0, v1, v2, v3 = (v[:, j][:, None, :] for j in range(4))
    p = (1 - s) * (1 - t) * v0 + s * (1 - t) * v1 + s * t * v2 + (1 - s) * t * v3
    ds = (1 - t) * (v1 - v0) + t * (v2 - v3)
    dt = (1 - s) * (v3 - v0) + s * (v2 - v1)
    return p, np.linalg.norm(np.cross(ds, dt), axis=2) * W


def shared_edge(recv_verts, recv_nverts, src_verts, src_nverts, rel_tol=1e-6):
    """Whether each receiver has an edge along an edge of its source (N,) bool, and which side
    of its parameter square that edge is (as :func:`touching_side` numbers them; -1 for none):
    the receiver edge's ends lie on the source edge's line within ``rel_tol`` of the pair's
    size and the two edges overlap by more than that (adjacent elements of perpendicular walls,
    whatever their levels in the quadtree)."""
    rv = np.asarray(recv_verts, np.float64)
    sv = np.asarray(src_verts, np.float64)
    o = rv[:, :1]
    rv, sv = rv - o, sv - o
    size = np.maximum(np.abs(rv).max(axis=(1, 2)), np.abs(sv).max(axis=(1, 2)))
    tol = rel_tol * np.maximum(size, 1e-300)
    # receiver edges in square-side order: s = 0 v3 v0, s = 1 v1 v2, t = 0 v0 v1, t = 1 v2 v3
    ra = rv[:, [3, 1, 0, 2]]
    rb = rv[:, [0, 2, 1, 3]]
    sa = sv
    sb = np.roll(sv, -1, axis=1)
    e = sb - sa                                                       # (N, 4, 3) source edges
    le = np.linalg.norm(e, axis=2)
    u = e / np.maximum(le, 1e-300)[:, :, None]
    best = np.full(len(rv), -1)
    for i in range(4):
        a, b = ra[:, i][:, None], rb[:, i][:, None]                    # (N, 1, 3)
        ta = np.einsum("njk,njk->nj", a - sa, u)
        tb = np.einsum("njk,njk->nj", b - sa, u)
        da = np.linalg.norm(a - sa - ta[:, :, None] * u, axis=2)
        db = np.linalg.norm(b - sa - tb[:, :, None] * u, axis=2)
        lo = np.maximum(np.minimum(ta, tb), 0.0)
        hi = np.minimum(np.maximum(ta, tb), le)
        t = tol[:, None]
        on = (da <= t) & (db <= t) & (hi - lo > t) & (le > t) \
            & (np.linalg.norm(b - a, axis=2) > t)
        hit = on.any(axis=1) & (best < 0)
        if i == 3:
            hit &= np.asarray(recv_nverts) == 4
        best[hit] = i
    return best >= 0, best


def touching_side(recv_verts, recv_nverts, src_verts):
    """Which side of each receiver's parameter square (0: s = 0, 1: s = 1, 2: t = 0, 3: t = 1,
    as :func:`graded_receiver_quadrature` takes it) lies nearest its source (N,): the receiver
    edge whose midpoint is nearest to a source vertex or edge midpoint (a triangle's collapsed
    side t = 1 is never chosen)."""
    rv = np.asarray(recv_verts, np.float64)
    sv = np.asarray(src_verts, np.float64)
    # receiver edges per square side: s = 0 is v3 v0, s = 1 is v1 v2, t = 0 is v0 v1, t = 1 is v2 v3
    mid = 0.5 * np.stack([rv[:, 3] + rv[:, 0], rv[:, 1] + rv[:, 2], rv[:, 0] + rv[:, 1],
                          rv[:, 2] + rv[:, 3]], axis=1)                       # (N, 4, 3)
    probe = np.concatenate([sv, 0.5 * (sv + np.roll(sv, -1, axis=1))], axis=1)  # (N, 8, 3)
    d = np.linalg.norm(mid[:, :, None] - probe[:, None], axis=3).min(axis=2)   # (N, 4)
    d[:, 3] = np.where(np.asarray(recv_nverts) == 3, np.inf, d[:, 3])
    # the first side within round-off of the nearest, so that ties choose alike in scaled and
    # translated copies of a pair
    near = d <= d.min(axis=1, keepdims=True) * (1 + 1e-9) + 1e-300
    return np.argmax(near, axis=1)


#: The ``order`` that asks :func:`element_to_element` for the graded rule of
#: :func:`graded_receiver_quadrature` instead of a tensor Gauss rule.
GRADED = 0



def sizes_distance(recv_verts, recv_nverts, src_verts, src_nverts):
    """Bounding radii about the centroids and the centroid distance, all (N,)."""
    cr = polygon_centroids(recv_verts, recv_nverts)
    cs = polygon_centroids(src_verts, src_nverts)
    rr = np.linalg.norm(recv_verts - cr[:, None], axis=2).max(axis=1)
    rs = np.linalg.norm(src_verts - cs[:, None], axis=2).max(axis=1)
    d = np.linalg.norm(cs - cr, axis=1)
    return cr, cs, rr, rs, d


def auto_order(recv_verts, recv_nverts, src_verts, src_nverts):
    """Receiver Gauss order per pair, from how close the source is relative to the receiver's size.

    The inner integral is exact, so the outer rule only has to follow the variation of the
    point-to-source value over the receiver, whose length scale is the gap between the two
    elements. With ``g = max(d - r_r - r_s, 0) / r_r`` (centroid distance ``d``, bounding radii
    ``r_r``, ``r_s``): order 2 when ``g > 8``, 3 when ``g > 2``, 5 when ``g > 0.5``, 6 when
    ``g > 0.1``, else 8 (touching and overlapping bounding spheres), and :data:`GRADED` for
    pairs that share an edge (:func:`shared_edge`: the rule of
    :func:`graded_receiver_quadrature`, towards that edge). Measured on random facing
    pairs of quads and triangles (``bench/bench_form_factors.py``, reference order 24), the
    relative error's 99th percentile is then 3e-4 / 6e-5 / 1e-5 / 4e-5 / 4e-5 for g in
    [8, 30] / [2, 8] / [0.5, 2] / [0.1, 0.5] / [0, 0.1], and its maximum 2e-3. Worse: nearly
    closed wedges, nearly touching parallel elements (gap << size) and intersecting elements,
    whose large ``dF`` makes the refinement split them anyway. Cost grows as order**2.

    Returns
    -------
    order : (N,) int
    """
    _, _, rr, rs, d = sizes_distance(np.asarray(recv_verts, float), recv_nverts,
                                      np.asarray(src_verts, float), src_nverts)
    g = np.maximum(d - rr - rs, 0.0) / np.where(rr > 0, rr, 1.0)
    order = np.select([g > 8.0, g > 2.0, g > 0.5, g > 0.1], [2, 3, 5, 6], 8)
    near = np.nonzero(order == 8)[0]
    if len(near):
        share, _ = shared_edge(np.asarray(recv_verts, float)[near], np.asarray(recv_nverts)[near],
                               np.asarray(src_verts, float)[near], np.asarray(src_nverts)[near])
        order[near[share]] = GRADED
    return order
