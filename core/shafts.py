"""Shaft culling (Haines & Wallace 1991) against the cluster hierarchy, vectorised over links.

The shaft of a link is the convex hull of the bounding boxes of its two ends: their union box plus
the planes through pairs of parallel box edges where the two boxes take turns setting the union's
extent (at most 12, usually <= 8). For a lamp or a sky cell the far "box" is a point, or the
receiver box swept to infinity along the light's directions (see :func:`far_box`).

A link is **fully visible** only when no polygon other than the link's own two lies inside or
across its shaft -- never merely because sampled rays passed (RenderPark's 255 vs 254 rule).
Children of a fully visible link are fully visible without a new test.

Culling runs on a frontier of (shaft, node) pairs starting at (every shaft, root cluster): all
node boxes are tested against their shaft's planes at once, pairs outside are dropped, clusters
are opened into their children, and polygons of leaf clusters are tested by their vertices --
against the box shaft, the ends' own planes, and, where both ends are polygons, the side faces
of the two polygons' convex hull (:func:`hull_outside`), which is where every segment between
them lies. The work is gathering each pair's planes: a shaft's used planes come first and the
tests run in stages (:func:`_plane_stages`), the hull's faces are made once per shaft, and
every test runs only on what the cheaper ones before it left. The box shaft of a tilted
element is loose: on a tessellated sphere it holds the element's neighbours, which rise a
little in front of its plane; the hull does not. With
``all_axes`` (the refiner's second search, for links that no ray found blocked) the hull test
is exact: every separating axis of the hull and the polygon is tried.
"""
from __future__ import annotations

import numpy as np

from typing import NamedTuple

from .hierarchy import CLUSTER, ELEMENT, index_ranges

#: Tolerance of the plane tests, as a fraction of the scene size: a polygon touching a shaft
#: face (a wall meeting the floor element the shaft starts from) is outside, not an occluder.
PLANE_TOLERANCE_REL = 1e-7
#: Frontier pairs processed at once (bounds memory).
FRONTIER_CHUNK = 1 << 20
#: A shaft that still overlaps more than this many hierarchy nodes at one step is not worth
#: proving empty: it is declared "not fully visible" and its link is sampled by rays.
MAX_FRONTIER = 16


def shaft_planes(a_lo, a_hi, b_lo, b_hi):
    """Planes of the shafts between boxes A and B (N each).

    Returns ``normals`` (N, 18, 3) and ``offsets`` (N, 18): a point x is outside the shaft when
    ``normals @ x - offsets > 0`` for any plane. Planes 0-5 are the union box's faces; 6-17 the
    edge planes (zero normals where a plane is not needed). float64, relative to nothing: callers
    pass coordinates already centred on the scene.
    """
    N = len(a_lo)
    lo = np.minimum(a_lo, b_lo)
    hi = np.maximum(a_hi, b_hi)
    normals = np.zeros((N, 18, 3))
    offsets = np.zeros((N, 18))
    eye = np.eye(3)
    for k in range(3):
        normals[:, k, k] = -1.0; offsets[:, k] = -lo[:, k]
        normals[:, 3 + k, k] = 1.0; offsets[:, 3 + k] = hi[:, k]
    p = 6
    ca = 0.5 * (a_lo + a_hi)
    cb = 0.5 * (b_lo + b_hi)
    for i, j in ((0, 1), (0, 2), (1, 2)):
        for si in (0, 1):
            for sj in (0, 1):
                ai = a_hi[:, i] if si else a_lo[:, i]
                aj = a_hi[:, j] if sj else a_lo[:, j]
                bi = b_hi[:, i] if si else b_lo[:, i]
                bj = b_hi[:, j] if sj else b_lo[:, j]
                # Box A sets the union's extent on face (i, si) and B on (j, sj), or vice versa.
                a_sets_i = (ai >= bi) if si else (ai <= bi)
                a_sets_j = (aj >= bj) if sj else (aj <= bj)
                b_sets_i = (bi >= ai) if si else (bi <= ai)
                b_sets_j = (bj >= aj) if sj else (bj <= aj)
                need = (a_sets_i & b_sets_j & ~(a_sets_j & b_sets_i)) | \
                       (b_sets_i & a_sets_j & ~(b_sets_j & a_sets_i))
                # Line through (ai, aj) and (bi, bj) in the (i, j) plane; normal perpendicular.
                di = bi - ai; dj = bj - aj
                n = di[:, None] * eye[j] - dj[:, None] * eye[i]
                norm = np.linalg.norm(n, axis=1)
                need &= norm > 0
                n = n / np.where(norm > 0, norm, 1)[:, None]
                pa = ai[:, None] * eye[i] + aj[:, None] * eye[j]
                d = np.einsum("ij,ij->i", n, pa)
                # Orient so that both box centres are inside (negative side).
                flip = (np.einsum("ij,ij->i", n, ca) - d + np.einsum("ij,ij->i", n, cb) - d) > 0
                n = np.where(flip[:, None], -n, n)
                d = np.where(flip, -d, d)
                normals[:, p] = np.where(need[:, None], n, 0.0)
                offsets[:, p] = np.where(need, d, 0.0)
                p += 1
    return normals, offsets


def _box_outside(planes, lo, hi, tol):
    """True where box (lo, hi) (M, 3) lies entirely on the positive side of some plane, planes
    (M, P, 7) as rows ``(n, |n|, offset)`` (:func:`_box_planes`). A plane with offset +inf (an
    unused slot) never has a box outside it."""
    # Nearest point of the box to each plane: n.c - |n|.h - offset, with centre c and half
    # extent h: one product with (c, -h, -1).
    x = np.empty((len(lo), 7, 1))
    x[:, :3, 0] = 0.5 * (lo + hi)
    x[:, 3:6, 0] = -0.5 * (hi - lo)
    x[:, 6] = -1.0
    return np.any(np.matmul(planes, x)[:, :, 0] > tol[:, None], axis=1)


def _box_planes(normals, offsets):
    """Planes (N, P, 3), (N, P) as the rows (N, P, 7) :func:`_box_outside` takes."""
    return np.concatenate([normals, np.abs(normals), offsets[:, :, None]], axis=2)


def _poly_outside(normals, offsets, verts, tol):
    """True where all 4 (padded) vertices of a polygon are beyond one plane (offset +inf: an
    unused slot, never)."""
    s = np.matmul(normals, verts.transpose(0, 2, 1)).min(axis=2) - offsets   # (m, P)
    return np.any(s > -tol[:, None], axis=1)


class _Stage(NamedTuple):
    """Planes of one stage per shaft: normals (N, P, 3), offsets (N, P), the rows (N, P, 7)
    :func:`_box_outside` takes, and which shafts have a plane in it (N,)."""
    normals: np.ndarray
    offsets: np.ndarray
    rows: np.ndarray
    has: np.ndarray


def _stage(normals, offsets, has):
    return _Stage(normals, offsets, _box_planes(normals, offsets), has)


def _plane_stages(normals, offsets):
    """Each shaft's planes (N, Q, 3), (N, Q) with the used ones (nonzero normal) first, as
    :class:`_Stage`: the first as many slots as the median shaft
    uses, then the rest (``has`` (N,): the shafts with a plane there; the others skip it).
    Unused slots get offset +inf (never "outside"). Fewer slots, less to gather per pair: the
    edge planes of box shafts use 6 of their 12 slots on average, a few up to 10."""
    need = np.abs(normals).sum(axis=2) > 0
    count = need.sum(axis=1)
    K = int(count.max(initial=0))
    if K == 0:
        return []
    order = np.argsort(~need, axis=1, kind="stable")[:, :K]
    n = np.take_along_axis(normals, order[:, :, None], axis=1)
    o = np.take_along_axis(offsets, order, axis=1)
    used = np.take_along_axis(need, order, axis=1)
    n = np.where(used[:, :, None], n, 0.0)
    o = np.where(used, o, np.inf)
    cut = max(int(np.median(count)), 1)
    out = []
    for a, b in ((0, cut), (cut, K)):
        if b > a:
            out.append(_stage(np.ascontiguousarray(n[:, a:b]), np.ascontiguousarray(o[:, a:b]),
                              count > a))
    return out


def hull_outside(A, B, V, tol, all_axes=True):
    """True where polygon V lies outside the convex hull of polygons A and B.

    A, B, V : (m, 4, 3) padded convex polygons (a padding vertex repeats a real one); tol (m,).
    Every segment from a point of A to a point of B lies in hull(A u B), so a polygon outside it
    cannot block any of them. The test looks for a separating axis between the hull and V
    (touching, within ``tol``, counts as outside, as for the box shaft's faces):

    1. the hull's side faces: planes through an edge of one polygon and a vertex of the other
       that have all eight vertices on one side;
    2. V's own plane, with all of A and B on one side of it (a block's top face above both ends
       of a link between two of its neighbours);
    3. the cross products of the hull's edges (edges of A, of B, and segments from a vertex of A
       to a vertex of B) with V's edges, where the hull and V project onto disjoint intervals.

    With A's and B's planes (which :func:`cull` tests as the ends' planes), these are all the
    axes the separating axis theorem needs for two convex polytopes, so False means that V
    meets the hull. ``all_axes=False`` tries step 1 only (32 planes instead of 129 axes), a
    cheaper but one-way test: False then only means no separating side face was found.

    Step 1 is far tighter than the boxes' shaft next to a curved mesh, whose neighbouring
    triangles rise a little in front of an element's plane (cornell_sphere: 1e-6 to 2e-5 of
    the scene size) and sit inside the box shaft, though only rays grazing the element's plane
    could touch them. Steps 2 and 3 prove what step 1 cannot next to a box standing in a room
    (cornell_box: half of the links that no ray found blocked).
    """
    m = len(V)
    out = np.zeros(m, bool)
    if m == 0:
        return out
    return _outside_hull(*_hull_faces(A, B, tol), A, B, V, tol, all_axes)


def _outside_hull(hn, ho, A, B, V, tol, all_axes):
    """:func:`hull_outside` with the hull's side faces (hn, ho) of :func:`_hull_faces` given."""
    out = _poly_outside(hn, ho, V, tol)
    rest = np.nonzero(~out)[0] if all_axes else []
    if len(rest):
        X = np.concatenate([A[rest], B[rest]], axis=1)
        out[rest] = _separated(X, V[rest], tol[rest], _hull_scale(X))
    return out


def _staged_outside(stages, shaft, test):
    """Pairs (their shafts ``shaft``) that some plane stage of :func:`_plane_stages` puts
    outside: each stage runs on the pairs of shafts that have planes there and that the stages
    before it left; ``test(stage, rows, their shafts)`` -> bool (len(rows),)."""
    gone = np.zeros(len(shaft), bool)
    for st in stages:
        q = np.nonzero(st.has[shaft] & ~gone)[0]
        if len(q):
            gone[q] = test(st, q, shaft[q])
    return gone


def _hull_scale(X):
    """Size of each point set X (m, k, 3): the largest coordinate offset from its first point."""
    return np.maximum(np.abs(X - X[:, :1]).max(axis=(1, 2)), 1e-300)


def _hull_faces(A, B, tol):
    """Step 1 of :func:`hull_outside` for polygon pairs A, B (m, 4, 3): the 32 candidate side
    faces (an edge of one polygon and a vertex of the other) as planes ``n . y - o`` (m, 32, 3),
    (m, 32) oriented with the hull on their negative side; a candidate that is degenerate or
    not a supporting plane (vertices of A and B on both sides) gets n = 0 and o = +inf, so that
    nothing is ever outside it. They depend on the link only: :func:`cull` makes them once per
    shaft and tests every candidate occluder against them with :func:`_poly_outside`."""
    m = len(A)
    X = np.concatenate([A, B], axis=1)                                   # (m, 8, 3)
    scale = _hull_scale(X)
    hn = np.zeros((m, 32, 3))
    ho = np.full((m, 32), np.inf)
    k = 0
    for P, Q in ((A, B), (B, A)):
        for i in range(4):
            e = P[:, (i + 1) % 4] - P[:, i]
            for j in range(4):
                f = Q[:, j] - P[:, i]
                n = np.stack([e[:, 1] * f[:, 2] - e[:, 2] * f[:, 1],      # e x f (np.cross is
                              e[:, 2] * f[:, 0] - e[:, 0] * f[:, 2],      # slow on (m, 3))
                              e[:, 0] * f[:, 1] - e[:, 1] * f[:, 0]], axis=1)
                ln = np.sqrt(np.einsum("mi,mi->m", n, n))
                ok = ln > 1e-9 * scale * scale                       # degenerate: no plane
                n = n / np.where(ok, ln, 1.0)[:, None]
                off = np.einsum("mi,mi->m", n, P[:, i])
                sx = np.einsum("mki,mi->mk", X, n) - off[:, None]
                below = (sx <= tol[:, None]).all(axis=1)
                above = (sx >= -tol[:, None]).all(axis=1)
                ok &= below | above                                   # a supporting plane
                sign = np.where(below, 1.0, -1.0)                    # hull on the negative side
                hn[:, k] = np.where(ok[:, None], sign[:, None] * n, 0.0)
                ho[:, k] = np.where(ok, sign * off, np.inf)
                k += 1
    return hn, ho


def _separated(X, V, tol, scale):
    """Steps 2 and 3 of :func:`hull_outside`: X (m, 8, 3) the vertices of A and B, V (m, 4, 3)."""
    m = len(V)
    out = np.zeros(m, bool)
    ev = np.stack([V[:, (i + 1) % 4] - V[:, i] for i in range(4)], axis=1)      # (m, 4, 3)
    lv = np.linalg.norm(ev, axis=2)
    ok_v = lv > 1e-9 * scale[:, None]                                 # padding: no edge

    def gap(n, ok):
        """Separation of the hull's and V's projections on unit axes n (m, k, 3)."""
        nt = n.transpose(0, 2, 1)
        px = np.matmul(X, nt)                     # (m, 8, k); matmul: 3x einsum's speed here
        pv = np.matmul(V, nt)
        g = np.maximum(pv.min(axis=1) - px.max(axis=1), px.min(axis=1) - pv.max(axis=1))
        return (ok & (g > -tol[:, None])).any(axis=1)

    # V's plane: the largest cross product of two of its edges (robust for padded triangles)
    cands = [np.cross(ev[:, 0], ev[:, 1]), np.cross(ev[:, 1], ev[:, 2]), np.cross(ev[:, 0], ev[:, 2])]
    cn = np.stack(cands, axis=1)
    best = np.linalg.norm(cn, axis=2).argmax(axis=1)
    nv = cn[np.arange(m), best]
    ln = np.linalg.norm(nv, axis=1)
    ok = ln > 1e-9 * scale * scale
    out |= gap((nv / np.where(ok, ln, 1.0)[:, None])[:, None], ok[:, None])
    A, B = X[:, :4], X[:, 4:]
    edges = [A[:, (i + 1) % 4] - A[:, i] for i in range(4)] \
        + [B[:, (i + 1) % 4] - B[:, i] for i in range(4)] \
        + [B[:, j] - A[:, i] for i in range(4) for j in range(4)]
    for e in edges:
        if out.all():
            break
        n = np.cross(e[:, None, :], ev)                                # (m, 4, 3)
        ln = np.linalg.norm(n, axis=2)
        ok = ok_v & (ln > 1e-9 * scale[:, None] * scale[:, None])
        out |= gap(n / np.where(ok, ln, 1.0)[:, :, None], ok)
    return out


def cull(hierarchy, a_lo, a_hi, b_lo, b_hi, exclude_a, exclude_b, *, max_frontier=None,
         a_plane=None, b_plane=None, a_poly=None, b_poly=None, all_axes=False, cancel=None):
    """Which shafts contain no candidate occluder.

    Parameters
    ----------
    hierarchy : :class:`core.hierarchy.Hierarchy`
    a_lo, a_hi, b_lo, b_hi : (N, 3) boxes of the two ends of each link
    exclude_a, exclude_b : (N,) side index of each end's own polygon side (-1 for none); those
        polygons (and their twins) never count as occluders
    max_frontier : (N,) int or None, per shaft: give up (not empty) when more nodes than this
        overlap it at one step (default :data:`MAX_FRONTIER`)
    a_plane, b_plane : None or ((N, 3) unit normals, (N, 3) points): the planes of one-sided
        planar ends (zero normal: none). Light only travels in front of both ends, so every
        segment that carries it lies in ``n . (y - p) >= 0`` of each: anything wholly behind an
        end's plane cannot occlude and is outside the shaft. Without these planes the box
        shaft of an element of a curved mesh contains its neighbours (which share its vertices
        and lie behind it on a convex surface), and no such link was ever proven fully visible
        (cornell_sphere: 0.8 % of surface links flagged, 97.5 % seen unblocked by every ray).
    a_poly, b_poly : None or (N, 4, 3) padded polygons of the ends and (N,) bool, which ends are
        polygons: where both are, a polygon left inside the box shaft is tested against the
        side faces of the two polygons' convex hull too (:func:`hull_outside`), and with
        ``all_axes`` against every separating axis of the hull and the polygon (exact, about
        three times the work for a polygon that does meet the hull).

    Returns
    -------
    empty : (N,) bool, True where the shaft is empty (the link is fully visible)
    """
    N = len(a_lo)
    empty = np.ones(N, bool)
    if N == 0:
        return empty
    h = hierarchy
    nd = h.nodes
    center = h.center
    tol_abs = PLANE_TOLERANCE_REL * h.size
    sides = h.sides
    polygon_of_side = sides.polygon
    ex_a = np.where(exclude_a >= 0, polygon_of_side[np.maximum(exclude_a, 0)], -1)
    ex_b = np.where(exclude_b >= 0, polygon_of_side[np.maximum(exclude_b, 0)], -1)
    normals, offsets = shaft_planes(a_lo - center, a_hi - center, b_lo - center, b_hi - center)
    # Edge planes only (faces 0-5 are the union box, tested by comparisons), each shaft's used
    # ones first (see _plane_stages); the ends' planes join the first stage.
    edge_stages = _plane_stages(normals[:, 6:], offsets[:, 6:])
    extra_n, extra_o = [], []
    for plane in (a_plane, b_plane):
        if plane is not None:
            pn = np.asarray(plane[0], np.float64)
            pp = np.asarray(plane[1], np.float64) - center
            # outside = strictly behind: (-n) . y - (-n . p) > 0
            extra_n.append(-pn[:, None]); extra_o.append(-np.einsum("ij,ij->i", pn, pp)[:, None])
    stages = list(edge_stages)
    if extra_n:
        # (a stage of their own would gather more than it saves: they drop 15 % of the pairs)
        pn_, po_ = np.concatenate(extra_n, axis=1), np.concatenate(extra_o, axis=1)
        po_ = np.where(np.abs(pn_).sum(axis=2) > 0, po_, np.inf)
        if stages:
            first = stages[0]
            stages[0] = _stage(np.concatenate([pn_, first.normals], axis=1),
                               np.concatenate([po_, first.offsets], axis=1), np.ones(N, bool))
        else:
            stages = [_stage(pn_, po_, np.ones(N, bool))]
    use_hull = False
    hull_n = hull_o = hull_done = None
    if a_poly is not None and b_poly is not None:
        hull_ok = np.asarray(a_poly[1], bool) & np.asarray(b_poly[1], bool)
        if hull_ok.any():
            use_hull = True
            hull_a = np.asarray(a_poly[0], np.float64) - center
            hull_b = np.asarray(b_poly[0], np.float64) - center
    u_lo = np.minimum(a_lo, b_lo) - center - tol_abs
    u_hi = np.maximum(a_hi, b_hi) - center + tol_abs
    # every node's box relative to the centre, once (not per frontier pair)
    lo_c, hi_c = nd.lo - center, nd.hi - center
    tol = np.full(N, tol_abs)
    limit = np.full(N, MAX_FRONTIER) if max_frontier is None else np.asarray(max_frontier)
    # Occluders are front sides only (a twin is the same geometry) that cast shadows.
    casts = h.scene.poly_casts_shadow
    shaft = np.arange(N)
    node = np.full(N, h.root)
    while len(shaft):
        if len(shaft) > FRONTIER_CHUNK:
            # Process the frontier depth-first in chunks to bound memory.
            rest_s, rest_n = shaft[FRONTIER_CHUNK:], node[FRONTIER_CHUNK:]
            shaft, node = shaft[:FRONTIER_CHUNK], node[:FRONTIER_CHUNK]
        else:
            rest_s = rest_n = None
        live = empty[shaft]
        shaft, node = shaft[live], node[live]
        # Union box first (cheap comparisons), then the edge planes for the survivors.
        nlo = lo_c[node]
        nhi = hi_c[node]
        inbox = np.all((nlo <= u_hi[shaft]) & (nhi >= u_lo[shaft]), axis=1)
        shaft, node, nlo, nhi = shaft[inbox], node[inbox], nlo[inbox], nhi[inbox]
        gone = _staged_outside(stages, shaft, lambda st, q, s_: _box_outside(
            st.rows[s_], nlo[q], nhi[q], tol[s_]))
        if gone.any():
            shaft, node = shaft[~gone], node[~gone]
        # A shaft whose frontier grows past MAX_FRONTIER nodes is given up: not proven empty
        # (conservative: its link is sampled by rays instead).
        per = np.bincount(shaft, minlength=N)
        crowded = per > limit
        if crowded.any():
            empty[crowded] = False
            keep = ~crowded[shaft]
            shaft, node = shaft[keep], node[keep]
        is_cl = nd.kind[node] == CLUSTER
        # Leaf clusters hold root elements: test their polygons directly.
        kids, owner = h.children(node[is_cl])
        ks = shaft[is_cl][owner]
        kid_is_elem = nd.kind[kids] == ELEMENT
        el_s = np.concatenate([shaft[~is_cl], ks[kid_is_elem]])
        el_n = np.concatenate([node[~is_cl], kids[kid_is_elem]])
        if len(el_n):
            side = nd.side[el_n]
            poly = polygon_of_side[side]
            cand = (~sides.is_back[side]) & casts[poly] & (poly != ex_a[el_s]) & (poly != ex_b[el_s])
            el_s, el_n = el_s[cand], el_n[cand]
            # Box faces: all vertices beyond one face of the union box -> outside. The
            # element's bounds are its vertices' (so this is the vertex test, on 2 x 3
            # numbers instead of 4 x 3).
            keep = ~(np.any(hi_c[el_n] <= u_lo[el_s] + 2 * tol_abs, axis=1)
                     | np.any(lo_c[el_n] >= u_hi[el_s] - 2 * tol_abs, axis=1))
            el_s, el_n = el_s[keep], el_n[keep]
            if len(el_n):
                v = nd.verts[el_n] - center
                gone = _staged_outside(stages, el_s, lambda st, q, s_: _poly_outside(
                    st.normals[s_], st.offsets[s_], v[q], tol[s_]))
                if gone.any():
                    el_s, v = el_s[~gone], v[~gone]
                if use_hull and len(el_s):
                    q = np.nonzero(hull_ok[el_s])[0]
                    if len(q):
                        sq = el_s[q]
                        # the hull's side faces, made once per shaft (np.zeros commits memory
                        # only where written)
                        if hull_n is None:
                            hull_n, hull_o = np.zeros((N, 32, 3)), np.zeros((N, 32))
                            hull_done = np.zeros(N, bool)
                        new = np.unique(sq[~hull_done[sq]])
                        if len(new):
                            hull_n[new], hull_o[new] = _hull_faces(hull_a[new], hull_b[new],
                                                                   tol[new])
                            hull_done[new] = True
                        out = _outside_hull(hull_n[sq], hull_o[sq], hull_a[sq], hull_b[sq],
                                            v[q], tol[sq], all_axes)
                        keep = np.ones(len(el_s), bool)
                        keep[q[out]] = False
                        el_s = el_s[keep]
                empty[el_s] = False
        shaft = ks[~kid_is_elem]
        node = kids[~kid_is_elem]
        if rest_s is not None:
            shaft = np.concatenate([shaft, rest_s])
            node = np.concatenate([node, rest_n])
    return empty
