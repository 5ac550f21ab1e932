"""Form factors: point to polygon (exact), element to element, cheap far-field and cluster forms.

The receiver quadrature rules element to element integrates with are in :mod:`core.quadrature`.

Everything is vectorised over *pairs*: row ``i`` of every argument belongs to pair ``i``. Polygons
follow :mod:`core.scene`: padded ``(N, 4, 3)`` float64 vertices with a vertex count ``(N,)`` of 3 or
4 (a triangle repeats vertex 2 in slot 3); the front side is the side the right-handed winding's
normal points to.

Conventions
-----------
``F`` is always the form factor *receiver <- source* as used in the gather
``B_r = E_r + rho_r * sum_s F_rs B_s``: the fraction of the energy leaving the receiver (point or
element) that would reach the source, equivalently the cosine-weighted solid angle of the source
over pi, averaged over the receiver. Reciprocity: ``A_r F_rs = A_s F_sr``.

The exact point-to-polygon value uses Lambert's contour formula (see ``../shared/paper/local_pass.md``
section 4)::

    F(x -> P) = -(1 / 2 pi) * sum_i gamma_i * (n_x . c_i / |c_i|),
    r_i = v_i - x,  c_i = r_i x r_{i+1},  gamma_i = atan2(|c_i|, r_i . r_{i+1})

(the minus sign because a polygon that faces ``x`` winds clockwise as seen from ``x``), evaluated in
float64 relative to ``x`` on the polygon clipped to ``x``'s hemisphere.

Tolerances are relative: a point is "on" a source's plane when it is within ``EDGE_TOL_REL``
times the source's size (plus a few ulps of the coordinates' magnitude, the resolution of the
input itself); then the side of approach decides the facing test. Such a point is evaluated where
it is (reflected onto the side of approach if it lies just behind), and only points on the plane
to round-off, and vertices or edges within round-off of them, take the analytic limit.
"""
from __future__ import annotations

import numpy as np

from .geometry import polygon_centroids, polygon_normals_areas
from .quadrature import (GRADED, GRADED_MAX_LEVELS, GRADED_ORDER, auto_order, graded_cells,
                         graded_receiver_quadrature, graded_shape, receiver_quadrature,
                         shared_edge, sizes_distance, touching_side)

__all__ = [
    "EDGE_TOL_REL", "CHEAP_ERR_C", "ISOTROPIC_COS", "point_to_polygon", "directions_to_polygon_at_infinity",
    "element_to_element", "element_to_element_cheap", "cheap_error_estimate",
    "element_to_element_auto", "cluster_form_factor", "clamped_cosine_series",
]

#: A point closer than this fraction of the source polygon's size to the source's plane is
#: treated as lying on it for the facing decision (the side of approach, see
#: :func:`point_to_polygon`). 1e-9 is far above float64 round-off of geometry relative to the
#: point (1e-16) and of translated scenes (coordinates at 1e5 m with 1 m elements: 1e-11), and far
#: below anything the solver resolves.
EDGE_TOL_REL = 1e-9

#: Input round-off allowance, in units of float64 epsilon times the largest coordinate magnitude.
_COORD_ULPS = 64.0

#: Pairs per internal chunk of :func:`point_to_polygon`. Memory per chunk is a few dozen
#: temporaries of (3, 8, chunk) float64 at most, ~10 MB at 2**13; chunks of this size keep the
#: temporaries in cache, and larger ones were not faster (bench/bench_form_factors.py).
CHUNK = 1 << 13

_TWO_PI = 2.0 * np.pi
_EPS = np.finfo(np.float64).eps


# --------------------------------------------------------------------------------------- helpers
def _dot(a, b):
    """Dot product of component-major arrays ``(3, ...)`` (broadcasting)."""
    return np.einsum("i...,i...->...", a, b)


def _cross(a, b):
    """Cross product of component-major arrays ``(3, ...)`` (same shapes or broadcasting)."""
    o = np.empty(np.broadcast_shapes(a.shape, b.shape))
    np.multiply(a[1], b[2], out=o[0])
    o[0] -= a[2] * b[1]
    np.multiply(a[2], b[0], out=o[1])
    o[1] -= a[0] * b[2]
    np.multiply(a[0], b[1], out=o[2])
    o[2] -= a[1] * b[0]
    return o


def _norm(a):
    return np.sqrt(_dot(a, a))


def _unit_rows(v):
    """Normalise rows of (N, 3); zero rows stay zero."""
    n = np.linalg.norm(v, axis=1)
    return np.where(n[:, None] > 0, v / np.where(n > 0, n, 1.0)[:, None], 0.0)


def _sutherland_hodgman(R, d):
    """Clip polygons to ``d >= 0`` (one plane), with masks.

    Parameters
    ----------
    R : (3, K, n) float64 component-major vertices (closed cyclically)
    d : (K, n) float64 signed distances of the vertices from the clip plane

    Returns
    -------
    Q : (3, 2K, n) float64 candidate output vertices, in order; valid : (2K, n) bool.
        Every input edge k -> k+1 emits its start vertex when it is inside (slot 2k) and its
        crossing point when it crosses the plane (slot 2k+1): at most K + 1 valid outputs.
    """
    K, n = d.shape
    ins = d >= 0.0
    Rn = np.roll(R, -1, axis=1)
    dn = np.roll(d, -1, axis=0)
    cross = ins != np.roll(ins, -1, axis=0)
    t = np.where(cross, d / np.where(cross, d - dn, 1.0), 0.0)
    Q = np.empty((3, 2 * K, n))
    Q[:, 0::2] = R
    Q[:, 1::2] = R + t[None] * (Rn - R)
    valid = np.empty((2 * K, n), bool)
    valid[0::2] = ins
    valid[1::2] = cross
    return Q, valid


def _lambert(A, nX, dhat=None, tol=None, on=None):
    """Signed Lambert sum ``sum_i gamma_i (n_x . c_i / |c_i|)`` over closed polygons.

    Parameters
    ----------
    A : (3, K, n) float64, component-major vertices relative to the point, closed cyclically
        (repeated vertices give zero-length edges, which contribute exactly 0)
    nX : (3, n) float64, unit receiver normals
    dhat : (3, n) float64 or None, unit direction of the infinitesimal nudge of the point
    tol : (n,) float64 or None, distance below which a vertex is "at" the point and an edge
        "through" it
    on : (n,) bool or None, rows that may be degenerate (points on the source's plane); only these
        get the degeneracy treatment

    Returns
    -------
    S : (n,) float64
    """
    B = np.roll(A, -1, axis=1)
    c = _cross(A, B)
    nc = _norm(c)
    dt = _dot(A, B)
    gamma = np.arctan2(nc, dt)
    proj = _dot(nX[:, None], c)
    pos = nc > 0
    term = np.where(pos, gamma * proj / np.where(pos, nc, 1.0), 0.0)
    if on is not None and on.any():
        # Degenerate configurations exist only for points (numerically) on the source's plane.
        # They are evaluated as the exact limit of the point moved by delta * dhat, delta -> 0+:
        #  * a vertex at the point (|a| <= tol): r = -delta*dhat, i.e. its direction is -dhat;
        #  * an edge through the point (distance <= tol, endpoints on either side): gamma -> pi and
        #    c(delta) = c + delta * (b - a) x dhat  ->  direction (b - a) x dhat.
        r = np.nonzero(on)[0]
        a, b = A[:, :, r], B[:, :, r]
        dh = dhat[:, None, r]
        nxr = nX[:, None, r]
        tl = tol[None, r]
        na, nb = _norm(a), _norm(b)
        za, zb = na <= tl, nb <= tl
        E = b - a
        deg = ~za & ~zb & (nc[:, r] <= tl * _norm(E)) & (dt[:, r] < 0)
        a2 = np.where(za, -dh * nb, a)
        b2 = np.where(zb, -dh * na, b)
        cc = _cross(a2, b2)
        ncc = _norm(cc)
        g = np.arctan2(ncc, _dot(a2, b2))
        ce = _cross(E, dh)
        nce = _norm(ce)
        tv = np.where(ncc > 0, g * _dot(nxr, cc) / np.where(ncc > 0, ncc, 1.0), 0.0)
        te = np.where(nce > 0, np.pi * _dot(nxr, ce) / np.where(nce > 0, nce, 1.0), 0.0)
        term[:, r] = np.where(za | zb, np.where(za & zb, 0.0, tv), np.where(deg, te, term[:, r]))
    return term.sum(axis=0)


def _clip_and_sum(R, nX, dhat=None, tol=None, on=None):
    """Signed Lambert sum over the polygons ``R`` clipped to the hemispheres ``n_x . r >= 0``.

    Parameters
    ----------
    R : (3, K, n) float64, component-major vertices relative to the point (K = 3 or 4, closed
        cyclically; repeated vertices are harmless)
    nX : (3, n) float64, unit receiver normals
    dhat, tol, on : see :func:`_lambert` (None: no degeneracy handling, e.g. directions)

    Returns
    -------
    S : (n,) float64, 0 where the polygon lies entirely below the horizon.

    Rows whose vertices are all above the horizon skip the clipping (K edges instead of 2K).
    """
    n = R.shape[2]
    d = _dot(nX[:, None], R)                                     # (K, n) heights above horizon
    allin = (d >= 0).all(axis=0)
    if allin.all():
        return _lambert(R, nX, dhat, tol, on)
    S = np.zeros(n)
    some = (d > 0).any(axis=0) & ~allin

    def sub(x, m):
        return None if x is None else x[..., m]

    if allin.any():
        S[allin] = _lambert(R[:, :, allin], nX[:, allin], sub(dhat, allin), sub(tol, allin),
                            sub(on, allin))
    if some.any():
        Q, valid = _sutherland_hodgman(R[:, :, some], d[:, some])
        # Compact by forward fill: an invalid slot repeats the previous valid vertex (leading
        # invalid slots repeat the last valid one): the same polygon, plus zero-length edges.
        K2 = Q.shape[1]
        idx = np.where(valid, np.arange(K2)[:, None], -1)
        np.maximum.accumulate(idx, axis=0, out=idx)
        idx = np.where(idx < 0, idx[-1:], idx)
        Q = np.take_along_axis(Q, np.broadcast_to(idx[None], Q.shape), axis=1)
        S[some] = _lambert(Q, nX[:, some], sub(dhat, some), sub(tol, some), sub(on, some))
    return S


# ------------------------------------------------------------------------------ point to polygon
def point_to_polygon(points, normals, poly_verts, poly_nverts, *, poly_normals=None,
                     one_sided=True, nudge=None) -> np.ndarray:
    """Exact differential-area-to-polygon form factor for pairs (row ``i`` with polygon ``i``).

    Lambert's contour formula relative to the point in float64 with ``atan2`` edge angles, on the
    polygon clipped (Sutherland-Hodgman, masks not branches) to the receiver's hemisphere
    ``n . (y - x) >= 0``, clamped to [0, 1].

    Parameters
    ----------
    points : (N, 3) float64, receiving points x
    normals : (N, 3) float64, unit receiver normals n
    poly_verts : (N, 4, 3) float64, padded source polygons (triangles repeat vertex 2 in slot 3)
    poly_nverts : (N,) int, 3 or 4 (only used to compute normals; the padding is self-consistent)
    poly_normals : (N, 3) float64 or None, unit source normals (computed by Newell's method if None)
    one_sided : bool or (N,) bool, True: a source is seen only from its front side
        (``n_s . (x - v_0) > 0``), else 0. False: seen from both sides.
    nudge : (N, 3) float64 or None, direction *into the receiver's own element* at points that may
        lie on a source's edge (see below). Only its component tangent to the receiver plane
        matters and its length is irrelevant. None (or a zero row, or a direction that would not
        leave the source's plane): the tangent projection of the source normal, i.e. the direction
        within the receiver plane towards the source's front side.

    Returns
    -------
    F : (N,) float64 in [0, 1]

    Notes
    -----
    *On-plane points and the on-edge limit.* When x lies on the source's plane, the contour
    formula is singular on the polygon's edges (|c_i| = 0 with ``r_i . r_{i+1} < 0``), at its
    vertices (r_i = 0) and on clipped edges through x, and the true value depends on the side from
    which x is approached. For x on the plane to round-off this function returns the exact limit
    of the value at ``x + delta * d`` as ``delta -> 0+``, with ``d`` the nudge direction projected
    onto the receiver plane: rather than moving x by a size-relative amount (which costs accuracy
    ~delta log delta), the limit is taken analytically per edge (see ``_clip_and_sum``). A point
    within ``EDGE_TOL_REL`` of the plane but resolvably off it takes the side of approach from the
    nudge too, but is evaluated where it is (mirrored through the plane if it lies on the other
    side): near a corner its distances to the vertex and to each wall are comparable, and the
    values of the walls only sum to what the room subtends if each is evaluated at the same point. Hence a point on the shared edge of two perpendicular walls gets 0.5 to
    machine precision, and a point on the base line of a wall standing on a floor sees the floor as
    half its hemisphere. The side of approach decides the one-sided facing test for such points.
    On-plane points whose receiver plane is parallel to the source's (coplanar neighbours) get 0.
    Zero-area sources give 0.
    """
    points = np.asarray(points, np.float64)
    normals = np.asarray(normals, np.float64)
    poly_verts = np.asarray(poly_verts, np.float64)
    poly_nverts = np.asarray(poly_nverts)
    N = points.shape[0]
    if poly_verts.shape != (N, 4, 3):
        raise ValueError(f"poly_verts must be (N, 4, 3), got {poly_verts.shape}")
    one_sided = np.broadcast_to(np.asarray(one_sided, bool), (N,))
    out = np.empty(N)
    for s in range(0, N, CHUNK):
        e = min(N, s + CHUNK)
        out[s:e] = _p2p_chunk(points[s:e], normals[s:e], poly_verts[s:e], poly_nverts[s:e],
                              None if poly_normals is None else np.asarray(poly_normals)[s:e],
                              one_sided[s:e], None if nudge is None else np.asarray(nudge)[s:e])
    return out


def _p2p_chunk(X, nX, V, nv, nS, one_sided, m):
    Xc = X.T                                                     # (3, n)
    R = V.transpose(2, 1, 0) - Xc[:, None]                       # (3, 4, n) relative to the point
    if nS is None:
        # Newell's normal relative to vertex 0 (triangles: slot 3 = slot 2 drops out).
        e1, e2, e3 = R[:, 1] - R[:, 0], R[:, 2] - R[:, 0], R[:, 3] - R[:, 0]
        nSc = _cross(e1, e2) + (np.asarray(nv) == 4) * _cross(e2, e3)
    else:
        nSc = np.asarray(nS, np.float64).T
    ln = _norm(nSc)
    good = ln > 0
    nSc = nSc / np.where(good, ln, 1.0)
    nXc = np.asarray(nX, np.float64).T
    lx = _norm(nXc)
    nXc = nXc / np.where(lx > 0, lx, 1.0)
    lo = np.minimum(np.minimum(R[:, 0], R[:, 1]), np.minimum(R[:, 2], R[:, 3]))
    hi = np.maximum(np.maximum(R[:, 0], R[:, 1]), np.maximum(R[:, 2], R[:, 3]))
    size = _norm(hi - lo)
    ax = np.abs(Xc)
    mag = np.maximum(np.maximum(ax[0], ax[1]), ax[2]) + size
    tol = EDGE_TOL_REL * size + _COORD_ULPS * _EPS * mag
    h = -0.25 * _dot(nSc, R[:, 0] + R[:, 1] + R[:, 2] + R[:, 3])  # height of x in front of P

    # Nudge direction: tangent to the receiver plane.
    t = nSc - _dot(nSc, nXc) * nXc
    tn = _norm(t)
    dhat = t / np.where(tn > 0, tn, 1.0)
    s_on = tn                                                    # = dhat . n_s >= 0 (sin angle)
    side_on = np.ones(X.shape[0])
    if m is not None:
        m = np.asarray(m, np.float64).T
        tm = m - _dot(m, nXc) * nXc
        tmn = _norm(tm)
        dm = tm / np.where(tmn > 0, tmn, 1.0)
        sm = _dot(dm, nSc)
        use = (tmn > 0) & (np.abs(sm) > 1e-9)
        dhat = np.where(use, dm, dhat)
        side_on = np.where(use, np.sign(sm), 1.0)
        s_on = np.where(use, np.abs(sm), s_on)

    on = np.abs(h) <= tol
    side = np.where(on, side_on, np.sign(h))
    keep = good & (side != 0) & ~(on & (s_on <= 1e-9)) & (~one_sided | (side > 0))
    # Within the on-plane band, a point whose height is resolvable (above round-off) is evaluated
    # where it is -- reflected through the plane onto the side of approach when it lies on the
    # other one -- with the plain formula: near a corner its distance to the vertex and to each
    # wall are comparable, and snapping it onto the plane would replace its true direction to
    # the vertex by the nudge (a point 1e-10 from two walls saw 1/4 instead of 3/8 of each:
    # tests/core/test_hard_cases.py). Only points on the plane to round-off take the limit, and
    # only vertices and edges within round-off of them are degenerate.
    rtol = _COORD_ULPS * _EPS * mag
    flip = on & (np.abs(h) > rtol) & (h * side < 0)
    if flip.any():
        R = R + np.where(flip, 2.0 * h, 0.0)[None, None] * nSc[:, None]
    on = on & (np.abs(h) <= rtol)
    nkeep = np.count_nonzero(keep)
    F = np.zeros(X.shape[0])
    if nkeep >= 0.9 * len(keep):
        F = -side * _clip_and_sum(R, nXc, dhat, rtol, on)
    elif nkeep:
        S = _clip_and_sum(R[:, :, keep], nXc[:, keep], dhat[:, keep], rtol[keep], on[keep])
        F[keep] = -side[keep] * S
    F = np.clip(F / _TWO_PI, 0.0, 1.0)
    return np.where(keep, F, 0.0)


def directions_to_polygon_at_infinity(normals, corner_dirs) -> np.ndarray:
    """Form factor from points to spherical polygons at infinity (sky patches, cube-map cells).

    The patch is the spherical polygon whose corners are the directions ``corner_dirs`` and whose
    edges are great-circle arcs; its value is the cosine-weighted solid angle over pi of the part
    above the receiver's horizon, i.e. Lambert's formula with ``r_i = direction_i``, clipped to the
    hemisphere (the linear chord between two directions projects onto their great circle, so
    clipping the chords is exact). Patches are seen from either winding (a sky has no back side).

    Parameters
    ----------
    normals : (N, 3) float64, unit receiver normals
    corner_dirs : (N, K, 3) float64, K = 3 or 4 corner directions (any length, not zero), each
        patch convex and smaller than a hemisphere

    Returns
    -------
    F : (N,) float64 in [0, 1]; the six faces of a cube around the point sum to 1.
    """
    normals = np.asarray(normals, np.float64)
    D = np.asarray(corner_dirs, np.float64)
    N = normals.shape[0]
    out = np.empty(N)
    for s in range(0, N, CHUNK):
        e = min(N, s + CHUNK)
        d = D[s:e]
        d = d / np.linalg.norm(d, axis=2, keepdims=True)
        R = np.ascontiguousarray(d.transpose(2, 1, 0))
        S = _clip_and_sum(R, _unit_rows(normals[s:e]).T, None, None)
        out[s:e] = np.clip(np.abs(S) / _TWO_PI, 0.0, 1.0)
    return out


# ------------------------------------------------------------------------- element to element
#: Receiver-quadrature points per internal chunk of :func:`element_to_element`.
E2E_CHUNK_POINTS = 1 << 15


def element_to_element(recv_verts, recv_nverts, src_verts, src_nverts, *, recv_normals=None,
                       src_normals=None, order=None, one_sided=True, gradient=False):
    """Area-averaged form factor receiver <- source, with its uncertainty, for pairs.

    ``F = (1 / A_r) * integral over the receiver of point_to_polygon(x -> source) dA_x``, the outer
    integral by ``order x order`` Gauss points on the receiver (:func:`receiver_quadrature`), the
    inner one exact. Because the inner value is bounded by 1 and the weights are positive and
    normalised, F is in [0, 1] and never blows up for adjacent or touching elements. For
    non-overlapping sources the point values sum to at most 1 at every receiving point, so with
    one ``order`` for all of a receiver's sources ``sum_s F_rs <= 1`` holds exactly and a closed
    enclosure's rows sum to 1 to round-off; with per-pair orders (``order=None``) each F carries
    its own quadrature error (see :func:`auto_order`) and the row sum is 1 within those errors
    (7e-9 for a 2x2-split cube).
    A receiver that crosses the source's plane is split there and each side integrated on its
    own (the value has a kink at the plane and is 0 behind a one-sided source). Pairs with the
    source wholly on or below the receiver's plane, or (one-sided) the receiver wholly on or
    behind the source's plane, get exactly 0 without evaluation.

    Everything is evaluated relative to the receiver's vertex 0 (translation invariant in float64).

    Parameters
    ----------
    recv_verts, src_verts : (N, 4, 3) float64 padded polygons
    recv_nverts, src_nverts : (N,) 3 | 4
    recv_normals, src_normals : (N, 3) float64 or None (Newell normals if None)
    order : int, (N,) int or None. Gauss points per parametric direction on the receiver,
        or :data:`GRADED` for the rule of :func:`graded_receiver_quadrature` towards the edge
        nearest the source; None: :func:`auto_order`.
    one_sided : bool or (N,) bool, see :func:`point_to_polygon`

    gradient : also return the gradient of the point-to-source value over the receiver

    Returns
    -------
    F : (N,) float64 in [0, 1]
    dF : (N,) float64 >= 0, ``max_k |F(x_k -> source) - F|`` over the receiver's quadrature points
        (RenderPark's Delta K): the spread the refinement oracle compares against its threshold.
        It is 0 only when the value is the same at every point (e.g. a coplanar pair).
    G : (N, 3) float64, with ``gradient``: the slope in the receiver's plane of the
        least-squares line through the point values (weighted by the rule), so that
        ``F + G . (c - c_r)`` is the value's mean over a part of the receiver with centroid c
        (``c_r`` the receiver's area centroid) to first order: what a receiver's children take
        of the link (:mod:`core.solver`).
    """
    rv = np.asarray(recv_verts, np.float64)
    sv = np.asarray(src_verts, np.float64)
    rn_ = np.asarray(recv_nverts)
    sn_ = np.asarray(src_nverts)
    N = rv.shape[0]
    if recv_normals is None:
        recv_normals, _ = polygon_normals_areas(rv, rn_)
    if src_normals is None:
        src_normals, _ = polygon_normals_areas(sv, sn_)
    recv_normals = np.asarray(recv_normals, np.float64)
    src_normals = np.asarray(src_normals, np.float64)
    one_sided = np.broadcast_to(np.asarray(one_sided, bool), (N,))
    if order is None:
        order = auto_order(rv, rn_, sv, sn_)
    order = np.broadcast_to(np.asarray(order, int), (N,))
    F = np.zeros(N)
    dF = np.zeros(N)
    G = np.zeros((N, 3))
    for q in np.unique(order):
        sel = np.nonzero(order == q)[0]
        per = len(graded_cells(GRADED_ORDER, GRADED_MAX_LEVELS, 3)[0]) if q == GRADED else q * q
        step = max(1, E2E_CHUNK_POINTS // per)
        for s in range(0, len(sel), step):
            ii = sel[s:s + step]
            F[ii], dF[ii], G[ii] = _e2e_chunk(rv[ii], rn_[ii], sv[ii], sn_[ii], recv_normals[ii],
                                              src_normals[ii], int(q), one_sided[ii])
    return (F, dF, G) if gradient else (F, dF)


def _linear_fit(pts, w, ff, F, normals, verts, upper=1.0):
    """Slopes (m, 3) in the receivers' planes (normals (m, 3)) of the weighted least-squares
    lines through values ``ff`` (m, K) at points ``pts`` (m, K, 3) with weights ``w`` (m, K),
    about their weighted means ``F`` (m,) at the weighted centroids; 0 where the points do not
    span the plane. Each slope is limited so that the line stays within [0, ``upper``] over the
    receiver (``verts`` (m, 4, 3), its vertices; a slope limiter: next to a shared edge the value is far from linear, and an
    unlimited line fitted to it would hand a child more than the whole hemisphere, or less than
    nothing)."""
    wsum = np.maximum(w.sum(axis=1), 1e-300)
    c = np.einsum("mk,mkj->mj", w, pts) / wsum[:, None]
    x = pts - c[:, None]
    a = np.where(np.abs(normals[:, :1]) > 0.9, np.array([[0.0, 1, 0]]), np.array([[1.0, 0, 0]]))
    e1 = np.cross(normals, a)
    e1 /= np.maximum(np.linalg.norm(e1, axis=1, keepdims=True), 1e-300)
    e2 = np.cross(normals, e1)
    u = np.einsum("mkj,mj->mk", x, e1)
    v = np.einsum("mkj,mj->mk", x, e2)
    y = ff - F[:, None]
    suu, suv, svv = (w * u * u).sum(1), (w * u * v).sum(1), (w * v * v).sum(1)
    suy, svy = (w * u * y).sum(1), (w * v * y).sum(1)
    det = suu * svv - suv * suv
    ok = det > 1e-12 * (suu + svv) ** 2
    det = np.where(ok, det, 1.0)
    ga = np.where(ok, (svv * suy - suv * svy) / det, 0.0)
    gb = np.where(ok, (suu * svy - suv * suy) / det, 0.0)
    g = ga[:, None] * e1 + gb[:, None] * e2
    reach = np.abs(np.einsum("mkj,mj->mk", np.asarray(verts, np.float64) - c[:, None], g)).max(axis=1)
    room = np.maximum(np.minimum(F, upper - F), 0.0)
    return g * np.minimum(1.0, room / np.maximum(reach, 1e-300))[:, None]


def _e2e_chunk(rv, rn_, sv, sn_, nr, ns, q, one_sided):
    o = rv[:, 0:1, :]
    rv = rv - o                                                  # relative to receiver vertex 0
    sv = sv - o
    n = rv.shape[0]
    _, area = polygon_normals_areas(rv, rn_)
    size = np.maximum(np.linalg.norm(rv.max(1) - rv.min(1), axis=1),
                      np.linalg.norm(sv.max(1) - sv.min(1), axis=1))
    tol = EDGE_TOL_REL * size + _COORD_ULPS * _EPS * (np.abs(o[:, 0]).max(1) + np.abs(sv).max((1, 2)))
    hs = np.einsum("ij,ikj->ik", nr, sv - rv[:, :1])             # source above receiver plane
    hr = np.einsum("ij,ikj->ik", ns, rv - sv[:, :1])             # receiver in front of source
    zero = (hs.max(1) <= tol) | (one_sided & (hr.max(1) <= tol)) | (area <= 0)
    straddle = ~zero & (hr.min(1) < -tol) & (hr.max(1) > tol)
    plain = ~zero & ~straddle
    F = np.zeros(n)
    dF = np.zeros(n)
    G = np.zeros((n, 3))
    if plain.any():
        i = np.nonzero(plain)[0]
        if q == GRADED:
            share, side = shared_edge(rv[i], rn_[i], sv[i], sn_[i])
            side = np.where(share, side, touching_side(rv[i], rn_[i], sv[i]))
            # One rule shape per group: a pair's sums then run over its own points, the same
            # bits whichever pairs share its call (padded to a batch's largest rule, the
            # pairwise sums would group its points differently).
            lv, asp = graded_shape(rv[i], side, sv[i])
            shape = lv * 16 + asp
            groups = []
            for sh in np.unique(shape):
                j = np.nonzero(shape == sh)[0]
                groups.append((i[j], *graded_receiver_quadrature(rv[i[j]], rn_[i[j]], side[j],
                                                                 src_verts=sv[i[j]])))
        else:
            groups = [(i, *receiver_quadrature(_collapse_towards(rv[i], rn_[i], sv[i]), rn_[i], q))]
        for i, pts, w in groups:
            ff = _ff_at(pts, nr[i], sv[i], sn_[i], ns[i], one_sided[i])
            wsum = w.sum(axis=1)
            ok = wsum > 0
            Fi = np.where(ok, (ff * w).sum(axis=1) / np.where(ok, wsum, 1.0), 0.0)
            F[i] = Fi
            # (a graded rule's zero weights are no part of the spread)
            dF[i] = np.where(ok, np.where(w > 0, np.abs(ff - Fi[:, None]), 0.0).max(axis=1), 0.0)
            G[i] = _linear_fit(pts, w, ff, Fi, nr[i], rv[i])
    if straddle.any():
        # The receiver crosses the source's plane: the value has a kink there (and is 0 behind a
        # one-sided source), so each side is integrated on its own, clipped to that side.
        i = np.nonzero(straddle)[0]
        R = np.ascontiguousarray(rv[i].transpose(2, 1, 0))      # (3, 4, m)
        tot = np.zeros(len(i))
        spread_pts = []
        all_pts, all_w = [], []
        for sgn in (1.0, -1.0):
            Q, valid = _sutherland_hodgman(R, sgn * hr[i].T)
            Q = Q.transpose(2, 1, 0)                             # (m, 8, 3)
            valid = valid.T
            order_ = np.argsort(~valid, axis=1, kind="stable")   # valid vertices first, in order
            m = valid.sum(axis=1)
            slot = np.take_along_axis(order_, np.minimum(np.arange(5)[None],
                                                         np.maximum(m - 1, 0)[:, None]), axis=1)
            Q = np.take_along_axis(Q, slot[:, :, None], axis=1)  # (m, 5, 3), last one repeated
            # Pieces: the quad (0, 1, 2, 3) (a triangle when m = 3: slot 3 repeats slot 2) and
            # the triangle (0, 3, 4) (zero area unless m = 5).
            pieces = np.stack([Q[:, [0, 1, 2, 3]], Q[:, [0, 3, 4, 4]]], axis=1)
            pnv = np.stack([np.where(m >= 4, 4, 3), np.full(len(i), 3)], axis=1)
            pieces = _collapse_towards(pieces.reshape(-1, 4, 3), pnv.ravel(),
                                       np.repeat(sv[i], 2, axis=0))
            pts, w = receiver_quadrature(pieces, pnv.ravel(), GRADED_ORDER if q == GRADED else q)
            pts = pts.reshape(len(i), -1, 3)
            w = w.reshape(len(i), -1)
            ff = np.zeros(w.shape)
            # Behind a one-sided source every point sees 0: not evaluated, but part of the spread.
            ev = np.ones(len(i), bool) if sgn > 0 else ~one_sided[i]
            if ev.any():
                j = i[ev]
                ff[ev] = _ff_at(pts[ev], nr[j], sv[j], sn_[j], ns[j], one_sided[j])
            tot += (ff * w).sum(axis=1)
            spread_pts.append(np.where(w > 0, ff, np.nan))
            all_pts.append(pts)
            all_w.append(w)
        Fi = tot / area[i]
        F[i] = Fi
        allff = np.concatenate(spread_pts, axis=1)
        dF[i] = np.nanmax(np.abs(allff - Fi[:, None]), axis=1)
        G[i] = _linear_fit(np.concatenate(all_pts, axis=1), np.concatenate(all_w, axis=1),
                           np.nan_to_num(allff), Fi, nr[i], rv[i])
    return np.clip(F, 0.0, 1.0), dF, G


def _collapse_towards(verts, nverts, src_verts):
    """Rotate triangles so that slot 2, where the collapsed-square rule clusters its points, is
    the vertex nearest to a source vertex: a source corner touching the receiver is where the
    value is least smooth (measured: 1e-7 instead of 2e-4 at order 8 for a triangle touching a
    wall's corner). Quads are returned unchanged; the winding is kept (cyclic rotation).

    verts : (m, 4, 3) padded polygons, nverts : (m,), src_verts : (m, 4, 3) -> (m, 4, 3)
    """
    tri = np.asarray(nverts) == 3
    if not tri.any():
        return verts
    d = np.linalg.norm(verts[:, :3, None, :] - src_verts[:, None, :, :], axis=3).min(axis=2)
    k = np.argmin(d, axis=1)                                     # vertex to put in slot 2
    rot = (np.arange(3)[None] + (k[:, None] + 1)) % 3            # slot j <- vertex (j + k + 1) % 3
    out = verts.copy()
    t = np.nonzero(tri)[0]
    r3 = np.take_along_axis(verts[t, :3], rot[t][:, :, None], axis=1)
    out[t, :3] = r3
    out[t, 3] = r3[:, 2]
    return out


def _ff_at(pts, nr, sv, sn_, ns, one_sided):
    """point_to_polygon for (m, k) points on m receivers against their m sources -> (m, k)."""
    m, k = pts.shape[:2]
    return point_to_polygon(pts.reshape(-1, 3), np.repeat(nr, k, axis=0),
                            np.repeat(sv, k, axis=0), np.repeat(sn_, k),
                            poly_normals=np.repeat(ns, k, axis=0),
                            one_sided=np.repeat(one_sided, k)).reshape(m, k)


# ------------------------------------------------------------------------------ cheap far field
#: Measured constant of the cheap form's error model: ``|F_cheap - F| / F <= CHEAP_ERR_C * e``
#: with ``e`` from :func:`cheap_error_estimate` (see that function and the bench).
CHEAP_ERR_C = 1.0


def _disc(As, cos_r, cos_s, d2):
    """Wallace's bounded disc form ``A_s cos_r cos_s / (pi d^2 + A_s)``, in [0, 1]."""
    den = np.pi * d2 + As
    return np.clip(np.where(den > 0, As * cos_r * cos_s / np.where(den > 0, den, 1.0), 0.0),
                   0.0, 1.0)


def _cheap_terms(rv, rn_, sv, sn_, recv_normals, src_normals, one_sided):
    rv = np.asarray(rv, np.float64)
    sv = np.asarray(sv, np.float64)
    nr, Ar = polygon_normals_areas(rv, np.asarray(rn_))
    ns, As = polygon_normals_areas(sv, np.asarray(sn_))
    if recv_normals is not None:
        nr = _unit_rows(np.asarray(recv_normals, np.float64))
    if src_normals is not None:
        ns = _unit_rows(np.asarray(src_normals, np.float64))
    o = rv[:, 0:1]
    cr, cs, rr, rs, d = sizes_distance(rv - o, rn_, sv - o, sn_)
    w = cs - cr
    u = w / np.where(d > 0, d, 1.0)[:, None]
    cos_r = np.einsum("ij,ij->i", nr, u)
    cos_s = -np.einsum("ij,ij->i", ns, u)
    cos_s = np.where(np.broadcast_to(np.asarray(one_sided, bool), cos_s.shape), cos_s,
                     np.abs(cos_s))
    return As, np.maximum(cos_r, 0.0), np.maximum(cos_s, 0.0), d, rr, rs, cos_r, cos_s


def cheap_error_estimate(recv_verts, recv_nverts, src_verts, src_nverts, *, recv_normals=None,
                         src_normals=None, one_sided=True):
    """The switch criterion of the cheap form: a relative error estimate ``e`` per pair.

    ``e = (r_r^2 + r_s^2) / (d^2 cos_r cos_s)`` (bounding radii about the centroids, centroid
    distance ``d``, cosines at the centroids) when each element's bounding sphere lies wholly in
    front of the other's plane (``r_s < d cos_r`` and ``r_r < d cos_s``: no horizon crossing,
    where the point form is blind to clipping), else ``inf``. The neglected terms of the centroid
    rule are second order in size/distance, each divided by the cosine it perturbs, hence this
    form; :data:`CHEAP_ERR_C` is the measured constant with ``|F_cheap / F - 1| <= C * e``.

    Returns
    -------
    e : (N,) float64 >= 0 (inf where the cheap form must not be used)
    """
    _, _, _, d, rr, rs, cr, cs = _cheap_terms(recv_verts, recv_nverts, src_verts, src_nverts,
                                              recv_normals, src_normals, one_sided)
    ok = (rs < d * cr) & (rr < d * cs) & (d > 0)
    den = d * d * cr * cs
    return np.where(ok, (rr * rr + rs * rs) / np.where(ok, den, 1.0), np.inf)


def element_to_element_cheap(recv_verts, recv_nverts, src_verts, src_nverts, *, recv_normals=None,
                             src_normals=None, one_sided=True):
    """Cheap bounded far-field form factor receiver <- source (centroid-to-centroid disc form).

    ``F = A_s cos_r cos_s / (pi d^2 + A_s)`` (Wallace, Elmquist and Haines 1989), cosines at the
    centroids clamped at 0 (and ``|cos_s|`` if not one-sided). It is in [0, 1] for any input
    (no 1/d^2 blow-up; exact for a point facing a coaxial disc), but it is *accurate* only where
    :func:`cheap_error_estimate` is small: relative error <= ``CHEAP_ERR_C * e``.

    Returns
    -------
    F : (N,) float64 in [0, 1]
    dF : (N,) float64, estimated spread of the point-to-source value over the receiver, first
        order in ``r_r / d``: ``F * (r_r / d) * (2 + 1 / cos_r + 1 / cos_s)`` (capped at 1),
        the counterpart of :func:`element_to_element`'s dF for the refinement oracle.
    """
    As, cr, cs, d, rr, rs, _, _ = _cheap_terms(recv_verts, recv_nverts, src_verts, src_nverts,
                                               recv_normals, src_normals, one_sided)
    F = _disc(As, cr, cs, d * d)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        rel = np.nan_to_num((rr / d) * (2.0 + 1.0 / cr + 1.0 / cs), nan=np.inf, posinf=np.inf)
        dF = np.where(F > 0, np.minimum(F * rel, 1.0), 0.0)
    return F, dF


def element_to_element_auto(recv_verts, recv_nverts, src_verts, src_nverts, *, recv_normals=None,
                            src_normals=None, order=None, one_sided=True, rel_tol=1e-3):
    """Per pair: the cheap form where its estimated relative error is below ``rel_tol``, else exact.

    Returns
    -------
    F : (N,) float64, dF : (N,) float64 (as in the chosen function), cheap : (N,) bool
    """
    e = cheap_error_estimate(recv_verts, recv_nverts, src_verts, src_nverts,
                             recv_normals=recv_normals, src_normals=src_normals,
                             one_sided=one_sided)
    cheap = CHEAP_ERR_C * e <= rel_tol
    N = len(e)
    F = np.zeros(N)
    dF = np.zeros(N)
    rv = np.asarray(recv_verts, np.float64)
    sv = np.asarray(src_verts, np.float64)
    rn_ = np.asarray(recv_nverts)
    sn_ = np.asarray(src_nverts)
    os_ = np.broadcast_to(np.asarray(one_sided, bool), (N,))

    def sub(a, m):
        return None if a is None else np.asarray(a)[m]

    for mask, fn, kw in ((cheap, element_to_element_cheap, {}),
                         (~cheap, element_to_element, {"order": None if order is None else
                                                      np.broadcast_to(order, (N,))[~cheap]})):
        if mask.any():
            F[mask], dF[mask] = fn(rv[mask], rn_[mask], sv[mask], sn_[mask],
                                   recv_normals=sub(recv_normals, mask),
                                   src_normals=sub(src_normals, mask), one_sided=os_[mask], **kw)
    return F, dF, cheap


# ------------------------------------------------------------------------------------ clusters
#: Mean projected area over area of a convex body, or of isotropically oriented one-sided
#: surfaces, over all directions: the cosine of an isotropic cluster end (Sillion 1995).
ISOTROPIC_COS = 0.25


def clamped_cosine_series(w):
    """(N, 10) coefficients ``c(w)`` of a quadratic stand-in for the clamped cosine,
    ``max(n . w, 0) ~ q(n . w) = 1/8 + (n . w)/2 + (3/8)(n . w)^2 = c(w) . [1, n, n n^T]`` for unit
    directions w (N, 3), the symmetric ``n n^T`` as (xx, yy, zz, xy, xz, yz) (see
    :mod:`core.clusters`). Dotted with a cluster's area-weighted normal moments it gives the
    cluster's projected area towards w; with its radiosity-weighted moments, the power it sends
    there.

    ``q`` is the quadratic that is exact face-on (``q(1) = 1``) and behind (``q(-1) = 0``) and
    keeps the clamped cosine's mean over the sphere (1/4, so isotropic contents still show a
    quarter of their area). The truncated Legendre series, ``1/4 + x/2 + (5/32)(3x^2 - 1)``, is
    closer on average but shows 1/16 of a face from behind: a cluster holding only a one-sided
    lamp panel then lit what stood behind the panel with 6 % of its radiosity."""
    w = np.asarray(w, np.float64)
    q = 3.0 / 8.0
    return np.concatenate([np.full((len(w), 1), 1.0 / 8.0), 0.5 * w, q * w * w,
                           2 * q * w[:, [0]] * w[:, [1]], 2 * q * w[:, [0]] * w[:, [2]],
                           2 * q * w[:, [1]] * w[:, [2]]], axis=1)


def cluster_cosine(mean_normal, w, moments=None):
    """A cluster's projected area per unit area towards unit directions ``w`` (N, 3), clipped to
    [0, 1]: to second order when its normal ``moments`` (N, 10) are given
    (:func:`clamped_cosine_series`), else to first order in spherical harmonics,
    ``1/4 + (m . w) / 2``; ``1/4`` (isotropic) when neither is."""
    if moments is not None:
        k = np.einsum("ij,ij->i", clamped_cosine_series(w), np.asarray(moments, np.float64))
        return np.clip(k, 0.0, 1.0)
    if mean_normal is None:
        return ISOTROPIC_COS
    m = np.asarray(mean_normal, np.float64)
    return np.clip(ISOTROPIC_COS + 0.5 * np.einsum("ij,ij->i", m, w), 0.0, 1.0)


def cluster_form_factor(recv_center, recv_normal, recv_area, recv_is_cluster,
                        src_center, src_normal, src_area, src_is_cluster, *, src_radius=None,
                        recv_radius=None, one_sided=True, src_mean_normal=None,
                        recv_mean_normal=None, src_moments=None, recv_moments=None):
    """Bounded estimate and conservative upper bound of F receiver <- source, either end a cluster.

    Rule (isotropic clustering: F. Sillion, "A unified hierarchical algorithm for global
    illumination with scattering volumes and object clusters", IEEE TVCG 1(3), 1995; B. Smits,
    J. Arvo, D. Greenberg, "A clustering algorithm for radiosity in complex environments",
    SIGGRAPH 1994; as in RenderPark's ``formfactor.cpp``): a cluster end replaces its cosine by
    ``ISOTROPIC_COS = 1/4`` (its projected area towards any direction is a quarter of its total
    surface area, as for a convex body or isotropically oriented surfaces), a surface end uses the
    clamped cosine at its centre, and the distance term is Wallace's bounded disc form::

        F = A_s k_r k_s / (pi d^2 + A_s),   k = 1/4 (cluster) or max(cos, 0) (surface)

    which is finite and in [0, 1] for any input, overlapping or coincident ends included.

    Upper bound (geometry only, occlusion ignored; for bounding spheres that do not overlap,
    ``d > r_r + r_s``): every receiving point lies within ``r_r`` of the receiver centre and every
    source point within ``r_s`` of the source centre, so each direction between them is within
    ``beta = asin((r_r + r_s) / d)`` of the centre line, and the source lies in a ball seen from
    any receiving point within a cone of half-angle ``alpha``, ``sin alpha = r_s / (d - r_r)``,
    of solid angle ``2 pi (1 - cos alpha)``. So (max cosine times solid angle over pi, or the
    point-to-point kernel at the smallest distance)::

        F_upper = min(1, 2 (1 - cos alpha) cu_r,  A_s cu_r cu_s / (pi (d - r_r - r_s)^2))

    with ``cu = cos(max(0, theta - beta))`` for a surface (theta: angle between its normal and the
    centre line) and 1 for a cluster. When the spheres overlap, ``F_upper = 1``, which forces the
    refinement oracle to open the pair. ``F`` is capped at ``F_upper``.

    Parameters
    ----------
    recv_center, src_center : (N, 3) float64
    recv_normal, src_normal : (N, 3) float64, unit normals (ignored for clusters)
    recv_area, src_area : (N,) float64, total surface area
    recv_is_cluster, src_is_cluster : (N,) bool
    recv_radius, src_radius : (N,) float64 or None, bounding-sphere radii about the centres.
        None: the most compact shape of that area (``sqrt(A / pi)``: a disc, for a surface;
        ``sqrt(A / (4 pi))``: a sphere, for a cluster); pass the true radii for a guaranteed bound.
    one_sided : bool or (N,) bool, the source surface radiates from its front only
    src_mean_normal : (N, 3) float64 or None, a source cluster's area-weighted mean normal
        ``sum A_i n_i / sum A_i`` (length <= 1). When given, the cluster's cosine is its
        projected area towards the receiver to first order in spherical harmonics,
        ``k_s = clip(1/4 + (m . w) / 2, 0, 1)`` (``w`` the unit direction to the receiver),
        instead of 1/4: the expansion of ``sum A_i max(n_i . w, 0)`` that is exact on average
        over directions and keeps a flat patch of coplanar triangles from looking a quarter
        as bright face-on as it is (measured on the classroom, whose walls are clusters of
        triangles). The upper bound is unchanged (a projected area never exceeds the area).
    recv_mean_normal : (N, 3) float64 or None, the same for a receiving cluster:
        ``k_r = clip(1/4 + (m . w) / 2, 0, 1)`` with ``w`` the unit direction to the source. The
        cluster then receives its projected area's share, spread over all its contents by the
        push (with 1/4, a wall of coplanar elements facing the source received a quarter of
        its light; in closed random rooms at coarse settings this alone took the mean energy
        lost from 22 % to 13 %).
    src_moments, recv_moments : (N, 10) float64 or None, a cluster end's area-normalised normal
        moments ``[1, m, mean of n n^T]`` (:meth:`core.clusters.ClusterProjection.moments`).
        When given they replace the mean normal: the cosine is the projected area to second
        order, ``c(w) . moments`` (:func:`clamped_cosine_series`), which sees a flat one-sided
        patch face-on at its whole area and from behind at none (first order: 0.75 and 0), and
        a two-sided one face-on at half its (two-sided) area (first order: a quarter, whatever
        its orientation). On roomfront the first order
        put cluster sources' form factors 18 % below a ray count of what they cover.

    Returns
    -------
    F : (N,) float64 in [0, 1], F_upper : (N,) float64 in [F, 1]
    """
    cr = np.asarray(recv_center, np.float64)
    cs = np.asarray(src_center, np.float64)
    nr = np.asarray(recv_normal, np.float64)
    ns = np.asarray(src_normal, np.float64)
    Ar = np.asarray(recv_area, np.float64)
    As = np.asarray(src_area, np.float64)
    rc = np.broadcast_to(np.asarray(recv_is_cluster, bool), Ar.shape)
    sc = np.broadcast_to(np.asarray(src_is_cluster, bool), As.shape)
    if recv_radius is None:
        recv_radius = np.sqrt(Ar / np.where(rc, 4 * np.pi, np.pi))
    if src_radius is None:
        src_radius = np.sqrt(As / np.where(sc, 4 * np.pi, np.pi))
    rr = np.asarray(recv_radius, np.float64)
    rs = np.asarray(src_radius, np.float64)

    w = cs - cr
    d = np.linalg.norm(w, axis=1)
    u = w / np.where(d > 0, d, 1.0)[:, None]
    c_r = np.einsum("ij,ij->i", nr, u)
    c_s = -np.einsum("ij,ij->i", ns, u)
    c_s = np.where(np.broadcast_to(np.asarray(one_sided, bool), c_s.shape), c_s, np.abs(c_s))
    # Each end faces the other along +u (receiver) or -u (source).
    k_r = np.where(rc, cluster_cosine(recv_mean_normal, u, recv_moments), np.maximum(c_r, 0.0))
    k_s = np.where(sc, cluster_cosine(src_mean_normal, -u, src_moments), np.maximum(c_s, 0.0))
    F = _disc(As, k_r, k_s, d * d)

    sep = d > rr + rs
    ds = np.where(sep, d, 1.0)
    beta = np.arcsin(np.clip((rr + rs) / ds, 0.0, 1.0))
    cu_r = np.where(rc, 1.0, np.cos(np.maximum(0.0, np.arccos(np.clip(c_r, -1, 1)) - beta)))
    cu_s = np.where(sc, 1.0, np.cos(np.maximum(0.0, np.arccos(np.clip(c_s, -1, 1)) - beta)))
    cu_r = np.maximum(cu_r, 0.0)
    cu_s = np.maximum(cu_s, 0.0)
    g1 = np.where(sep, d - rr, 1.0)
    g2 = np.where(sep, d - rr - rs, 1.0)
    sa2 = np.minimum(1.0, (rs / g1) ** 2)                        # sin^2 alpha
    b_cap = cu_r * 2.0 * sa2 / (1.0 + np.sqrt(1.0 - sa2))        # cu_r * solid angle / pi
    b_pt = As * cu_r * cu_s / (np.pi * g2 * g2)
    Fu = np.where(sep, np.minimum(1.0, np.minimum(b_cap, b_pt)), 1.0)
    Fu = np.where(np.isfinite(Fu), Fu, 1.0)
    F = np.minimum(F, Fu)
    return F, Fu
