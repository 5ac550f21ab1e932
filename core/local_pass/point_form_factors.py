"""Point form factors FF(x, src) from surface points to link sources, by source kind.

Surface elements take the exact point-to-polygon form factor (Lambert's contour formula, in
float64 relative to x). A source wholly above x's horizon with x strictly in front of it takes
the fast path without clipping (:func:`lambert_unclipped`); one that straddles the horizon with
x strictly in front is clipped edge by edge (:func:`lambert_horizon_clipped`, no degeneracy is
possible there); only points on a source's plane or edge go through
:func:`core.form_factors.point_to_polygon` with clipping and the on-edge limit, nudged into x's
own leaf. Clusters take the bounded estimate of :func:`core.form_factors.cluster_form_factor`,
lamps ``cos / d^2`` (times the spot cone), sky cells Lambert's formula at infinity.
"""
from __future__ import annotations

import numpy as np

from .. import form_factors as ff
from .. import lamps as lamp_mod
from ..hierarchy import CLUSTER, ELEMENT, LAMP, SKY

#: Pairs per vectorised block (keeps temporaries in cache).
BLOCK = 1 << 14
#: A point closer than this fraction of a source's size to the source's plane takes the exact
#: (clipped, on-edge) path rather than the fast unclipped one.
ON_PLANE_REL = 1e-6

_TWO_PI = 2.0 * np.pi


def lambert_unclipped(R, nx, triangles=False):
    """Point-to-polygon form factors from vertices relative to the points, no clipping.

    R (3, 4, m) component-major vertices relative to x (triangles repeat vertex 2), nx (3, m)
    unit normals. Valid when x lies strictly in front of the (one-sided) polygon and every vertex
    is on or above x's horizon; then ``F = -(1/2 pi) sum_i gamma_i n.c_i/|c_i|`` (see
    :mod:`core.form_factors`), clamped to [0, 1]. ``triangles``: every polygon is a padded
    triangle, so its three edges are summed (see :func:`_lambert_sum`).
    """
    S = _lambert_sum([R[:, i] for i in range(4)], (nx[0], nx[1], nx[2]), triangles)
    return np.clip(-S / _TWO_PI, 0.0, 1.0)


def _lambert_sum(R, nn, triangles):
    """Lambert's edge sum over padded polygons R (4 vertices, R[i] a 3-sequence of arrays).
    A padded triangle's edge 2 -> 3 has zero length (its term is exactly 0) and its edge
    3 -> 0 is edge 2 -> 0: with ``triangles`` (all of them are) the sum takes the three real
    edges, the same value in a quarter less work."""
    S = _edge_term(R[0], R[1], nn)
    S += _edge_term(R[1], R[2], nn)
    if triangles:
        S += _edge_term(R[2], R[0], nn)
    else:
        S += _edge_term(R[2], R[3], nn)
        S += _edge_term(R[3], R[0], nn)
    return S


def _edge_term(a, b, n):
    """``gamma n.c / |c|`` of Lambert's formula for edges a -> b (each a tuple of 3 (m,) arrays
    relative to the points), n the unit normals (tuple of 3); 0 for zero-length edges (and
    wherever |c| = 0, where n.c = 0 too: the denominator is floored). In place where it can be:
    this is the innermost kernel of the fits and of exact form factors."""
    c0 = a[1] * b[2]; c0 -= a[2] * b[1]
    c1 = a[2] * b[0]; c1 -= a[0] * b[2]
    c2 = a[0] * b[1]; c2 -= a[1] * b[0]
    nc = c0 * c0; nc += c1 * c1; nc += c2 * c2
    np.sqrt(nc, out=nc)
    g = a[0] * b[0]; g += a[1] * b[1]; g += a[2] * b[2]
    np.arctan2(nc, g, out=g)
    c0 *= n[0]; c1 *= n[1]; c2 *= n[2]
    c0 += c1; c0 += c2
    g *= c0
    np.maximum(nc, 1e-300, out=nc)
    g /= nc
    return g


def lambert_horizon_clipped(R, nx, d):
    """Point-to-polygon form factors of convex polygons that cross the points' horizons.

    R (3, 4, m) component-major vertices relative to x (triangles repeat vertex 2), nx (3, m)
    unit normals, d (4, m) the vertices' heights ``nx . r`` above the horizon. Valid when x lies
    strictly in front of the polygon's plane (then no clipped vertex coincides with x). The
    polygon is clipped to ``d >= 0`` edge by edge: an edge keeps its inside part (from or to its
    crossing point), and the clipped polygon closes along the horizon from the exit crossing to
    the entry one (a convex polygon crosses a plane at most twice). Lambert's sum over those at
    most 5 edges, ``F = -(1/2 pi) sum``, clamped to [0, 1]; a polygon wholly below gives 0.
    Agrees with :func:`core.form_factors.point_to_polygon` to round-off
    (tests/core/test_local_pass.py)."""
    m = R.shape[2]
    nn = (nx[0], nx[1], nx[2])
    S = np.zeros(m)
    ex = [np.zeros(m), np.zeros(m), np.zeros(m)]
    en = [np.zeros(m), np.zeros(m), np.zeros(m)]
    for i in range(4):
        j = (i + 1) % 4
        da, db = d[i], d[j]
        ina, inb = da >= 0, db >= 0
        cross = ina != inb
        t = np.where(cross, da / np.where(cross, da - db, 1.0), 0.0)
        a2, b2 = [], []
        for c in range(3):
            a, b = R[c, i], R[c, j]
            pc = a + t * (b - a)
            a2.append(np.where(ina, a, pc))
            b2.append(np.where(inb, b, pc))
            ex[c] = np.where(ina & ~inb, pc, ex[c])
            en[c] = np.where(~ina & inb, pc, en[c])
        S += np.where(ina | inb, _edge_term(a2, b2, nn), 0.0)
    S += _edge_term(ex, en, nn)
    return np.clip(-S / _TWO_PI, 0.0, 1.0)


class PointFormFactors:
    """Point form factors of the local pass (a mixin of
    :class:`core.local_pass.LocalPass`, whose node tables it reads)."""

    def point_form_factors(self, x, n, pp, src, nudge=None):
        """FF(x[pp], src) (M,) for (point, link source) pairs, by source kind; and the number of
        pairs that took the fast unclipped path. ``nudge`` (N, 3): directions into each point's
        own element (for points on a source's edge)."""
        sol = self.sol
        nd = self.h.nodes
        kind = self.kind[src]
        M = len(src)
        F = np.zeros(M)
        nfast = 0
        m = np.nonzero(kind == ELEMENT)[0]
        xT, nT = np.ascontiguousarray(x.T), np.ascontiguousarray(n.T)
        for s in range(0, len(m), BLOCK):
            b = m[s:s + BLOCK]
            F[b], k = self.element_form_factors(x, n, pp[b], src[b], nudge, xT, nT)
            nfast += k
        m = kind == CLUSTER
        if m.any():
            s = src[m]
            k = int(m.sum())
            f, _ = ff.cluster_form_factor(x[pp[m]], n[pp[m]], np.zeros(k), np.zeros(k, bool),
                                          nd.centroid[s], nd.normal[s], nd.area[s],
                                          np.ones(k, bool), src_radius=0.5 * self.size[s],
                                          recv_radius=np.zeros(k),
                                          src_moments=self.h.normal_moments(s))
            F[m] = f
        m = kind == LAMP
        if m.any():
            F[m] = lamp_mod.irradiance_factor(sol.scene.lamps, sol.lamp_index[src[m]], x[pp[m]],
                                              n[pp[m]], self.h.size)
        m = kind == SKY
        if m.any():
            F[m] = ff.directions_to_polygon_at_infinity(n[pp[m]],
                                                        sol.sky_corners[sol.sky_index[src[m]]])
        return F, nfast

    def element_form_factors_at_nodes(self, P, Nl, lo, s, nudge):
        """FF (e, K) from the K nodes P[lo[i]] (L, K, 3) of receiving elements (normals Nl
        (L, K, 3)) to element sources s (e,): the fast unclipped formula where it applies, the
        exact clipped one at the other nodes. The source's vertices are gathered once per
        entry, not per node."""
        nd = self.h.nodes
        L, K, _ = P.shape
        e = len(s)
        Pc = P[lo].transpose(2, 0, 1)                           # (3, e, K)
        Vc = nd.verts[s].transpose(2, 0, 1)                     # (3, e, 4)
        nx = Nl[lo].transpose(2, 0, 1)                          # (3, e, K)
        ns = nd.normal[s].T[:, :, None]
        R = [[Vc[c, :, i, None] - Pc[c] for c in range(3)] for i in range(4)]   # 4 x 3 x (e, K)
        n0, n1, n2 = nx[0], nx[1], nx[2]
        d = [n0 * r[0] + n1 * r[1] + n2 * r[2] for r in R]     # heights above the horizon
        h = -(ns[0] * R[0][0] + ns[1] * R[0][1] + ns[2] * R[0][2])   # x in front of the source
        tol = ON_PLANE_REL * self.size[s][:, None]
        above = (d[0] >= 0) & (d[1] >= 0) & (d[2] >= 0) & (d[3] >= 0)
        fast = above & (h > tol)
        S = _lambert_sum(R, (n0, n1, n2), bool(self._triangle[s].all()))
        out = np.clip(-S / _TWO_PI, 0.0, 1.0)
        some = (d[0] > 0) | (d[1] > 0) | (d[2] > 0) | (d[3] > 0)
        slow = ~fast & (h > -tol) & some
        out[~fast & ~slow] = 0.0
        front = slow & (h > tol)
        if front.any():
            # In front of the source's plane, crossed by the horizon: clipped cheaply.
            ei, ki = np.nonzero(front)
            Rf = np.stack([np.stack([R[i][c][ei, ki] for i in range(4)]) for c in range(3)])
            df = np.stack([d[i][ei, ki] for i in range(4)])
            nf = np.stack([nx[c][ei, ki] for c in range(3)])
            out[ei, ki] = lambert_horizon_clipped(Rf, nf, df)
            slow &= ~front
        if slow.any():
            ei, ki = np.nonzero(slow)
            x = P[lo[ei], ki]
            out[ei, ki] = ff.point_to_polygon(
                x, Nl[lo[ei], ki], nd.verts[s[ei]], nd.nverts[s[ei]],
                poly_normals=nd.normal[s[ei]], nudge=nudge[lo[ei] * K + ki])
        return out

    def element_form_factors(self, x, n, p, s, nudge, xT=None, nT=None):
        """FF(x[p], s) (m,) to element sources s, and how many took the unclipped path.
        ``xT``, ``nT``: x.T and n.T, contiguous (the caller's, shared by its blocks)."""
        nd = self.h.nodes
        if xT is None:
            xT, nT = np.ascontiguousarray(x.T), np.ascontiguousarray(n.T)
        vT, nsT = self._verts_cm, self._normal_cm
        R = np.take(vT, s, axis=2)                              # (3, 4, m)
        R -= np.take(xT, p, axis=1)[:, None]                    # relative to the point
        nx = np.take(nT, p, axis=1)                             # (3, m)
        d = nx[0] * R[0] + nx[1] * R[1] + nx[2] * R[2]          # (4, m) heights above x's horizon
        ns = np.take(nsT, s, axis=1)
        h = -(ns[0] * R[0, 0] + ns[1] * R[1, 0] + ns[2] * R[2, 0])  # height of x in front of src
        tol = ON_PLANE_REL * self.size[s]
        fast = (d >= 0).all(axis=0) & (h > tol)
        out = np.zeros(len(s))
        tri = bool(self._triangle[s].all())
        if fast.all():
            return lambert_unclipped(R, nx, tri), len(s)
        if fast.any():
            out[fast] = lambert_unclipped(R[:, :, fast], nx[:, fast], tri)
        some = ~fast & (d > 0).any(axis=0)
        # In front of the source's plane: the horizon crosses it (clipped here, cheaply).
        front = np.nonzero(some & (h > tol))[0]
        if len(front):
            out[front] = lambert_horizon_clipped(R[:, :, front], nx[:, front], d[:, front])
        # On its plane (within round-off): the general routine takes the on-edge limit.
        rest = np.nonzero(some & (np.abs(h) <= tol))[0]
        if len(rest):
            out[rest] = ff.point_to_polygon(
                x[p[rest]], n[p[rest]], nd.verts[s[rest]], nd.nverts[s[rest]],
                poly_normals=nd.normal[s[rest]],
                nudge=None if nudge is None else nudge[p[rest]])
        return out, int(fast.sum())
