"""Form-factor fits: one quadratic per (virtual link, receiving node) in the receiver's plane.

:meth:`FormFactorFits.prepare` fits, per virtual link, a quadratic in the plane of its receiver
to the exact values at the receiver's nodes (:meth:`FormFactorFits.fit_entries`), accepted only
if it matches them and 3-4 check points within :data:`INTERP_TOLERANCE` of the link's largest
value (or :data:`INTERP_ABS` of the receiver's irradiance). Where a fit fails (near field) or the
receiver is a cluster, the link is pushed down to the receiver's children -- the same link, for
the points below each -- and fitted there, down to the leaves; where it fails at a leaf, or fewer
points than the 13 evaluations of a fit lie below, its pairs are exact. Fits are kept per
solution. A chunk sums all fitted links of a leaf's chain into one quadratic per leaf
(re-expressed in the leaf's frame), so a point costs 18 multiply-adds plus its exact pairs and
its rays, however many links reach it.
"""
from __future__ import annotations

import numpy as np

from ..geometry import polygon_point
from ..hierarchy import CLUSTER, ELEMENT, index_ranges
from ..settings import check_cancel, in_order
from .point_form_factors import BLOCK

#: Fits are accepted when within this fraction of the link's largest node value at the nodes
#: and check points; None disables the fits (every pair exact, slow).
INTERP_TOLERANCE = 1e-3
#: ... or within this fraction of the receiver's irradiance scale (over the source's radiosity).
INTERP_ABS = 1e-4
#: Fewest points below a node (with no children to share it) worth a fit: a fit costs 13
#: evaluations, the points below take exact values otherwise.
FIT_MIN_POINTS = 13
#: Fewest missing fits worth a part of their own on a thread (:meth:`FormFactorFits._stored_fits`).
FIT_PART = 4096


#: Parametric nodes (9 fit nodes, then 4 check points) of a quad leaf and of a triangle leaf.
_NODES_QUAD = np.array([[0, 0], [.5, 0], [1, 0], [0, .5], [.5, .5], [1, .5], [0, 1], [.5, 1], [1, 1],
                        [.25, .25], [.75, .25], [.25, .75], [.75, .75]], float)
_NODES_TRI = np.array([[0, 0], [1, 0], [0, 1], [.5, 0], [.5, .5], [0, .5], [1 / 3, 1 / 3],
                       [1 / 3, 1 / 3], [1 / 3, 1 / 3],
                       [1 / 6, 1 / 6], [2 / 3, 1 / 6], [1 / 6, 2 / 3], [1 / 3, 1 / 3]], float)
#: Triangles without repeats: 7 fit nodes, then the 3 check points.
_NODES_TRI10 = np.array([[0, 0], [1, 0], [0, 1], [.5, 0], [.5, .5], [0, .5], [1 / 3, 1 / 3],
                         [1 / 6, 1 / 6], [2 / 3, 1 / 6], [1 / 6, 2 / 3]], float)


def monomials(p, leaf_pos, cen, e1, e2, sc):
    """``1, a, b, a^2, ab, b^2`` (N, 6) of points in their leaf's frame (a, b in leaf sizes)."""
    r = p - cen[leaf_pos]
    a = np.einsum("ij,ij->i", r, e1[leaf_pos]) / sc[leaf_pos]
    b = np.einsum("ij,ij->i", r, e2[leaf_pos]) / sc[leaf_pos]
    return np.stack([np.ones_like(a), a, b, a * a, a * b, b * b], axis=1)


def _merged(old, new, at):
    """Rows of ``old`` and ``new`` interleaved: ``new`` where the bool mask ``at`` is set."""
    out = np.empty((len(at),) + old.shape[1:], old.dtype)
    out[at] = new
    out[~at] = old
    return out


def least_squares_operator(A):
    """The least-squares operator (L, 6, K) of design matrices A (L, K, 6) of full column rank,
    ``(A^T A)^-1 A^T``: batched normal equations, eliminated in numpy across all L at once.

    The monomials are in each element's own frame and size, so ``A^T A`` is symmetric positive
    definite and well conditioned, and Gauss-Jordan needs no pivoting. numpy's own batched
    solvers call LAPACK once per matrix: ``pinv`` (an SVD each) is several times slower, and
    ``linalg.solve`` serialises across threads (measured: 4x slower on two threads than on
    one). Where a pivot vanishes (a degenerate element) the pseudo-inverse is used instead."""
    # component-major (6, 6, L) and (6, K, L): every step works on contiguous rows
    G = np.einsum("lki,lkj->ijl", A, A)
    X = np.ascontiguousarray(A.transpose(2, 1, 0))
    n = G.shape[0]
    scale = np.maximum(np.einsum("iil->l", G), 1e-300)
    bad = np.zeros(G.shape[2], bool)
    for i in range(n):
        piv = G[i, i].copy()
        bad |= ~(piv > 1e-12 * scale)
        piv[bad] = 1.0
        G[i] /= piv
        X[i] /= piv
        f = G[:, i].copy()
        f[i] = 0.0
        G -= f[:, None] * G[i][None]
        X -= f[:, None] * X[i][None]
    X = X.transpose(2, 0, 1)
    if bad.any():
        X[bad] = np.linalg.pinv(A[bad])
    return X


class FormFactorFits:
    """Form-factor fits and the walk of (link, node) entries the chunks use (a mixin of
    :class:`core.local_pass.LocalPass`)."""

    def prepare(self, leaves, cancel=None, counts=None, threads=1):
        """Form-factor fits for every virtual link reaching ``leaves`` (unique leaf ids), the
        missing ones computed on up to ``threads`` threads (each fit is its link's and node's
        alone, whichever thread computes it).

        A link is fitted over its receiver; where the fit fails (near field) or the receiver is
        a cluster, the link is pushed down to the receiver's children on the way to the leaves
        -- a link at a node is the same link at each of its children for the points below --
        and fitted there, down to the leaves, where a failed fit means exact evaluation per
        point. Fits are kept per (virtual link, node) for the solution; this call builds the
        list of (link, node, fitted) the chunks walk, as a CSR over nodes (``self._walk``)."""
        vl = self.virtual_links()
        nd = self.h.nodes
        n = nd.n
        need = np.zeros(n, bool)
        below = np.zeros(n)                       # points under each node
        leaves = np.asarray(leaves)
        np.add.at(below, leaves, 1.0 if counts is None else counts)
        cur = np.unique(leaves)
        while len(cur):
            need[cur] = True
            cur = nd.parent[cur]
            cur = np.unique(cur[(cur >= 0)])
            cur = cur[~need[cur]]
        for lv in reversed(self.h.ancestors_levels()[1:]):
            lv = lv[(nd.parent[lv] >= 0) & need[lv]]
            np.add.at(below, nd.parent[lv], below[lv])
        if counts is None:
            below[:] = np.inf
        st = vl["start"]
        recv = np.nonzero(need[:n] & (st[1:n + 1] > st[:n]))[0]
        fv = index_ranges(st[recv], st[recv + 1])                      # virtual links
        fa = vl["recv"][fv]                                       # at their receivers
        out_v, out_a, out_f = [], [], []
        while len(fv):
            check_cancel(cancel)
            # A fit costs 13 evaluations: not worth it for fewer points than that below a node
            # that has no children to share it with (the points take exact values instead).
            few = below[fa] < FIT_MIN_POINTS
            el = (self.kind[fa] == ELEMENT) & ~few
            ok = np.zeros(len(fv), bool)
            if el.any() and INTERP_TOLERANCE is not None:
                ok[el] = self._stored_fits(fv[el], fa[el], threads)
            leafn = nd.child_start[fa] < 0
            done = ok | leafn | few | ~((self.kind[fa] == ELEMENT) | (self.kind[fa] == CLUSTER))
            out_v.append(fv[done]); out_a.append(fa[done]); out_f.append(ok[done])
            pv, pa = fv[~done], fa[~done]
            kids, ow = self.h.children(pa)
            keep = need[kids]
            fv, fa = pv[ow][keep], kids[keep]
        wv = np.concatenate(out_v) if out_v else np.zeros(0, np.int64)
        wa = np.concatenate(out_a) if out_a else np.zeros(0, np.int64)
        wf = np.concatenate(out_f) if out_f else np.zeros(0, bool)
        srt = np.argsort(wa, kind="stable")
        wv, wa, wf = wv[srt], wa[srt], wf[srt]
        coef = np.zeros((len(wv), 6))
        if wf.any():
            key = wv[wf] * np.int64(n) + wa[wf]
            coef[wf] = self._fit_coef[np.searchsorted(self._fit_keys, key)]
        self._walk = {"v": wv, "node": wa, "fitted": wf, "coef": coef,
                      "start": np.searchsorted(wa, np.arange(n + 1))}
        return self._walk

    def _stored_fits(self, v, a, threads=1):
        """Accepted (bool per pair) fits of virtual links v over element nodes a; computes and
        stores the missing ones (in parts on up to ``threads`` threads)."""
        n = self.h.nodes.n
        key = v * np.int64(n) + a
        keys = self._fit_keys
        pos = np.searchsorted(keys, key)
        have = (pos < len(keys)) & (keys[np.minimum(pos, len(keys) - 1)] == key) if len(keys) \
            else np.zeros(len(key), bool)
        miss = np.nonzero(~have)[0]
        if len(miss):
            uk, first = np.unique(key[miss], return_index=True)
            mv, ma = v[miss][first], a[miss][first]
            coef = np.zeros((len(uk), 6)); okk = np.zeros(len(uk), bool)
            ua, lo = np.unique(ma, return_inverse=True)
            vl = self.virtual_links()
            # Parts on the threads (numpy releases the GIL in the heavy parts).
            parts = np.array_split(np.arange(len(uk)),
                                   max(1, min(int(threads), len(uk) // FIT_PART)))

            def fit(i):
                ix = parts[i]
                c, g, _, _ = self.fit_entries(ua, lo[ix], vl["src"][mv[ix]])
                return ix, c, g

            for ix, c, g in in_order(fit, len(parts), len(parts)):
                coef[ix] = c; okk[ix] = g
            # Merge the new (sorted, absent) keys into the sorted table: O(n), no sort.
            new = np.zeros(len(keys) + len(uk), bool)
            new[np.searchsorted(keys, uk) + np.arange(len(uk))] = True
            self._fit_keys = _merged(keys, uk, new)
            self._fit_coef = _merged(self._fit_coef, coef, new)
            self._fit_ok = _merged(self._fit_ok, okk, new)
            keys = self._fit_keys
            pos = np.searchsorted(keys, key)
        return self._fit_ok[pos]

    def leaf_fit_nodes(self, ul):
        """The 9 fit nodes (L, 9, 3) of elements ``ul`` and the pseudo-inverse (L, 6, 9) of
        their quadratic design matrix in each element's own frame."""
        nd = self.h.nodes
        V = nd.verts[ul]
        nv = nd.nverts[ul]
        quad = nv == 4
        S = np.where(quad[:, None], _NODES_QUAD[None, :9, 0], _NODES_TRI[None, :9, 0])
        T = np.where(quad[:, None], _NODES_QUAD[None, :9, 1], _NODES_TRI[None, :9, 1])
        P = polygon_point(np.repeat(V, 9, axis=0), np.repeat(nv, 9), S.ravel(), T.ravel())
        A = monomials(P, np.repeat(ul, 9), *self.frames).reshape(len(ul), 9, 6)
        return P.reshape(len(ul), 9, 3), least_squares_operator(A)

    def fit_entries(self, ul, lo, src):
        """Quadratic fits of FF(x, src) over receiving elements ``ul[lo]`` (entries (E,)).

        FF is evaluated exactly at the element's nodes -- quads: the 9 of a 3 x 3 grid (corners,
        edge midpoints, centre); triangles: 3 corners, 3 edge midpoints and the centroid -- and
        fitted by least squares with ``1, a, b, a^2, ab, b^2`` in the element's own frame; the fit
        is *accepted* only if it matches the exact values at those nodes and at check points
        (quads: the 4 quarter points; triangles: the centroids of the 3 corner sub-triangles)
        within ``INTERP_TOLERANCE`` of the entry's largest node value, or within ``INTERP_ABS``
        of the element's irradiance scale in radiosity terms. Any source kind (surface, cluster,
        lamp, sky cell). Returns coefficients (E, 6), accepted (E,), the frames (as
        :func:`monomials` takes them) and the node values' maximum (E,)."""
        nd = self.h.nodes
        E = len(lo)
        coef = np.zeros((E, 6)); ok = np.zeros(E, bool); fmx = np.zeros(E)
        quad = nd.nverts[ul] == 4
        for is_quad, nodes, nfit in ((True, _NODES_QUAD, 9), (False, _NODES_TRI10, 7)):
            sel = np.nonzero(quad[lo] == is_quad)[0]
            if not len(sel):
                continue
            lv, lo2 = np.unique(ul[lo[sel]], return_inverse=True)
            c, g, m = self._fit_group(lv, lo2, src[sel], nodes, nfit)
            coef[sel], ok[sel], fmx[sel] = c, g, m
        return coef, ok, self.frames, fmx

    def _fit_group(self, lv, lo, src, nodes, nfit):
        nd = self.h.nodes
        V = nd.verts[lv]
        nv = nd.nverts[lv]
        K = len(nodes)
        P = polygon_point(np.repeat(V, K, axis=0), np.repeat(nv, K),
                           np.tile(nodes[:, 0], len(lv)), np.tile(nodes[:, 1], len(lv)))
        A = monomials(P, np.repeat(lv, K), *self.frames).reshape(len(lv), K, 6)
        pinv = least_squares_operator(A[:, :nfit])            # (L, 6, nfit)
        E = len(lo)
        # the normal at each node: the element's, or the smooth-shading field's
        Nn = self.field_normals(np.repeat(nd.side[lv], K), P)
        nudge = np.repeat(nd.centroid[lv], K, axis=0) - P
        Fn = np.zeros((E, K))
        Nl = Nn.reshape(len(lv), K, 3)
        el = np.nonzero(self.kind[src] == ELEMENT)[0]
        step = max(BLOCK // K, 1)
        for a in range(0, len(el), step):
            b = el[a:a + step]
            Fn[b] = self.element_form_factors_at_nodes(P.reshape(len(lv), K, 3), Nl, lo[b], src[b],
                                                       nudge)
        other = np.nonzero(self.kind[src] != ELEMENT)[0]
        if len(other):
            ix = (lo[other][:, None] * K + np.arange(K)[None]).ravel()
            f, _ = self.point_form_factors(P, Nn, ix, np.repeat(src[other], K), nudge)
            Fn[other] = f.reshape(-1, K)
        coef = np.einsum("ekn,en->ek", pinv[lo], Fn[:, :nfit])
        fit = np.einsum("enk,ek->en", A[lo], coef)
        err = np.abs(fit - Fn).max(axis=1)
        lum = np.maximum(self.lum[src], 1e-300)
        fmx = Fn.max(axis=1)
        tol = np.maximum(INTERP_TOLERANCE * fmx, INTERP_ABS * self.open_scale[lv[lo]] / lum)
        return coef, err <= tol, fmx
