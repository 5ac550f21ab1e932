"""Interpolation on surfaces: parametric coordinates, the smooth-shading normal field, and
method A_SMOOTH's irradiance interpolated between neighbouring leaves."""
from __future__ import annotations

import numpy as np

from ..geometry import inverse_parametric, shading_normals
from ..hierarchy import ELEMENT


def _onto_triangle(s, t, tri):
    """Parametric (s, t) of triangles (where ``tri``) beyond the hypotenuse (s + t > 1) scaled
    back onto it; quads' unchanged."""
    st = s + t
    over = tri & (st > 1)
    scale = np.where(over, st, 1)
    return np.where(over, s / scale, s), np.where(over, t / scale, t)


class Interpolation:
    """Point location, shading-normal field and A_SMOOTH (a mixin of
    :class:`core.local_pass.LocalPass`)."""

    def smooth_sides(self):
        """Per side: whether the scene gives its polygon corner (shading) normals that are not
        its own normal (smooth shading). There the form factors are fitted with the normals of
        that field (:meth:`field_normals`), which the renderer gives its points."""
        sides = self.h.sides
        vn = getattr(self.sol.scene, "poly_vertex_normals", None)
        out = np.zeros(len(sides.nverts), bool)
        if vn is None or not len(out):
            return out
        q = np.asarray(vn, np.float64)[sides.polygon]                 # (S, 4, 3)
        fn = np.where(sides.is_back[:, None], -sides.normal, sides.normal)
        c = np.einsum("skj,sj->sk", q, fn)
        used = np.arange(4)[None] < sides.nverts[:, None]
        return ((c < 1.0 - 1e-9) & used).any(axis=1)

    def field_normals(self, side, p):
        """The normals (N, 3) at points p (N, 3) of sides ``side`` (N,) that the fits use: the
        smooth-shading field (:func:`core.geometry.shading_normals`, turned with a back side)
        on smooth sides, else the side's normal."""
        sides = self.h.sides
        out = sides.normal[side].copy()
        m = self.field_side[side]
        if m.any():
            sc = self.sol.scene
            poly = sides.polygon[side[m]]
            V, nv = sc.poly_vertices[poly], sc.poly_nverts[poly]
            st, tt = inverse_parametric(V, nv, p[m])
            back = sides.is_back[side[m]]
            fn = np.where(back[:, None], -out[m], out[m])
            sm = shading_normals(np.asarray(sc.poly_vertex_normals, np.float64)[poly], nv, st, tt,
                                 fn)
            out[m] = np.where(back[:, None], -sm, sm)
        return out

    def locate(self, points, normals, polygons):
        """Side and leaf element of each point: (side (N,), leaf (N,)). -1 where none."""
        h = self.h
        sides = h.sides
        side = sides.side_for(polygons, normals)
        ok = side >= 0
        leaf = np.full(len(points), -1, np.int64)
        if ok.any():
            leaf[ok] = h.leaves_at(side[ok], points[ok])
        return side, leaf

    def smooth_irradiance(self, x, side, leaf):
        """Method A_SMOOTH: the stored leaf irradiance interpolated between neighbouring leaves.

        Every leaf corner gets the mean of the leaves around it (found by locating 4 points
        around the corner, 1e-6 of the leaf size away, along the side's axes; a leaf covering two
        of the 4 quadrants counts twice); inside a leaf the value is bilinear (quads) or
        barycentric (triangles) in its corners. Continuous across leaves of equal size; where
        sizes change (T-junctions) only nearly so."""
        nd = self.h.nodes
        if getattr(self, "_corner_H", None) is None:
            self._corner_H = self._corner_irradiance()
        corner_irradiance = self._corner_H
        s, t = inverse_parametric(nd.verts[leaf], nd.nverts[leaf], x)
        tri = nd.nverts[leaf] == 3
        s, t = _onto_triangle(s, t, tri)
        c = corner_irradiance[leaf]
        quad = ((1 - s) * (1 - t))[:, None] * c[:, 0] + (s * (1 - t))[:, None] * c[:, 1] \
            + (s * t)[:, None] * c[:, 2] + ((1 - s) * t)[:, None] * c[:, 3]
        bary = (1 - s - t)[:, None] * c[:, 0] + s[:, None] * c[:, 1] + t[:, None] * c[:, 2]
        return np.where(tri[:, None], bary, quad)

    def _corner_irradiance(self):
        """(n_nodes, 4, 3) mean stored irradiance of the leaves around each leaf corner."""
        nd = self.h.nodes
        n = nd.n
        sides = self.h.sides
        leaves = np.nonzero((self.kind == ELEMENT) & (nd.child_start[:n] < 0))[0]
        out = np.zeros((n, 4, 3))
        if not len(leaves):
            return out
        sd = nd.side[leaves]
        v = nd.verts[leaves]                                    # (L, 4, 3)
        sv = sides.verts[sd]
        e1 = sv[:, 1] - sv[:, 0]
        e1 /= np.maximum(np.linalg.norm(e1, axis=1, keepdims=True), 1e-300)
        e2 = np.cross(sides.normal[sd], e1)
        dl = 1e-6 * self.size[leaves]
        acc = np.zeros((len(leaves), 4, 3))
        for a, b in ((-1, -1), (1, -1), (-1, 1), (1, 1)):
            q = v + (dl[:, None] * a)[..., None] * e1[:, None] \
                + (dl[:, None] * b)[..., None] * e2[:, None]
            qq = q.reshape(-1, 3)
            ss = np.repeat(sd, 4)
            ps, pt = inverse_parametric(sides.verts[ss], sides.nverts[ss], qq)
            ps, pt = _onto_triangle(ps, pt, sides.nverts[ss] == 3)
            acc += self.sol.H_down[self.h.locate(ss, ps, pt)].reshape(len(leaves), 4, 3)
        out[leaves] = acc / 4.0
        return out
