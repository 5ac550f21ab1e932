"""Hidden transfer: the light of the pairs that the global pass found hidden, gathered at points.

Refinement drops a pair (receiver r, source s) whose visibility rays were all blocked
(:meth:`core.refinement.Refiner.refine`). Those rays are a sample: in clutter most such pairs
are a little visible, and the classroom's 3.5 million dropped pairs carry 6 % of what its
camera's leaves receive (measured with 256 rays a pair). The global pass balances that on
average: a pair's fate and its V come from the same rays, so the kept pairs carry on average
what the dropped ones lose. The local pass cannot balance it: E and F measure each kept link's
visibility afresh at the point, unbiased for that link alone, and the dropped pairs' light is
missing from every pixel (the classroom at F64: 15 % too dark without this term, 11 % with
it).

So the solution keeps the dropped pairs (:class:`core.hierarchy.HiddenPairs`), and methods C
to F add, at each point x of leaf e, an unbiased estimate of

    sum over hidden pairs (r, s), r = e or an ancestor of e, of  B_s FF(x, s) V(x, s)

by draws per point, systematic on a CDF per leaf over those pairs by
``lum(B_s) F_rs`` (F_rs what the pair could carry, :class:`core.hierarchy.HiddenPairs`; 0 for
a source wholly behind the leaf's plane, whose form factor is 0 at every point of the leaf;
a pair that could carry light never weighs 0 otherwise), each draw's form factor
exact at the point (:meth:`point_form_factors`), one shadow ray towards the source as E's and
F's (:meth:`shadow_rays`), its radiosity as the links' (:meth:`source_radiosity`), the sum over
the draws divided by their expected number times each draw's probability. Every pair with a
form factor at the point keeps a probability above 0, so the estimate is unbiased whatever
the weights are. The expected number of draws is the point's ray count times the hidden
pairs' share of the chain's uncertainty (Laplace's spread of a stored V over its rays,
:meth:`ray_spread`); a point draws its floor, and one more with the probability of the
fraction, so that points where hidden pairs carry little cost little.
D (light from primary sources only) draws among the hidden pairs whose source the refiner
counted as primary alone (a lamp, a sky cell, an emitter or a cluster holding one: the pairs'
``PRIMARY`` flag, as for links).

The numbers a point draws are keyed by (seed, its leaf, its rank among the call's points of
that leaf), so they do not depend on chunks or threads.
"""
from __future__ import annotations

import numpy as np

from ..hierarchy import PRIMARY
from ..sampling import keyed_rows, pair_keys, row_uniforms
from .allocation import nearest_positive, segment_cumsum, segment_search
from .links import ancestor_entries

#: The stream of :func:`core.sampling.keyed_rows` that hidden-transfer draws take from.
HIDDEN_STREAM = 0x686964


class _HiddenTables:
    """The solution's hidden pairs by receiver, their weights, and per node the chain sums of
    hidden and link uncertainty that set the draws per point."""

    def __init__(self, lp):
        sol = lp.sol
        hp = sol.hidden
        nd = lp.h.nodes
        n = nd.n
        order = np.argsort(hp.recv, kind="stable")
        recv = hp.recv[order]
        self.src = hp.src[order]
        self.start = np.searchsorted(recv, np.arange(n + 1))
        lum = np.maximum(lp.lum, 0.0)
        self.weight = lum[self.src] * np.maximum(hp.F[order], 0.0)
        # primary as the refiner saw it (a cluster holding an emitter is one), as D's links
        self.primary = (hp.flags[order] & PRIMARY) > 0
        spread0 = float(lp.ray_spread(np.zeros(1))[0])
        hidden = np.bincount(recv, weights=self.weight * spread0, minlength=n)
        hidden_primary = np.bincount(recv, weights=np.where(self.primary, self.weight, 0.0)
                                     * spread0, minlength=n)
        lk = sol.links
        a = lum[lk.src] * np.maximum(lk.F, 0.0) * lp.ray_spread(lk.V)
        linked = np.bincount(lk.recv, weights=a, minlength=n)
        linked_primary = np.bincount(lk.recv, weights=np.where((lk.flags & PRIMARY) > 0, a, 0.0),
                                     minlength=n)
        # chain sums: each node's own plus all its ancestors', top level down
        for lv in lp.h.ancestors_levels()[1:]:
            lv = lv[nd.parent[lv] >= 0]
            par = nd.parent[lv]
            for arr in (hidden, hidden_primary, linked, linked_primary):
                arr[lv] += arr[par]
        self.share = np.where(hidden > 0, hidden / np.maximum(hidden + linked, 1e-300), 0.0)
        self.share_primary = np.where(
            hidden_primary > 0, hidden_primary / np.maximum(hidden_primary + linked_primary,
                                                            1e-300), 0.0)


class HiddenTransfer:
    """Light of the hidden pairs at points (a mixin of :class:`core.local_pass.LocalPass`;
    see the module docstring)."""

    def hidden_tables(self):
        """The hidden pairs' tables, built once per solution; None when there are none."""
        if getattr(self, "_hidden", None) is None:
            hp = getattr(self.sol, "hidden", None)
            self._hidden = _HiddenTables(self) if hp is not None and len(hp.recv) else False
        return self._hidden or None

    def hidden_irradiance(self, x, normals, leaves, leaf_rank, method, settings):
        """Irradiance (n, 3) at points x (n, 3) (normals (n, 3), on ``leaves`` (n,), each of
        rank ``leaf_rank`` (n,) among the call's points of its leaf) from the hidden pairs of
        their chains, and the number of shadow rays cast."""
        n = len(x)
        out = np.zeros((n, 3))
        tab = self.hidden_tables()
        if tab is None or not n:
            return out, 0
        nd = self.h.nodes
        primary_only = method == "D"
        ul, inv = np.unique(leaves, return_inverse=True)
        inv = inv.reshape(-1)
        own, ent = ancestor_entries(nd.parent, tab.start, ul)
        if not len(ent):
            return out, 0
        src = tab.src[ent]
        w = tab.weight[ent]
        if primary_only:
            w = np.where(tab.primary[ent], w, 0.0)
        # a source wholly behind the leaf's plane has no form factor anywhere on the leaf
        lf = ul[own]
        nrm = nd.normal[lf]
        centre = 0.5 * (nd.lo[src] + nd.hi[src])
        half = 0.5 * (nd.hi[src] - nd.lo[src])
        reach = np.einsum("ij,ij->i", nrm, centre - nd.centroid[lf]) \
            + np.einsum("ij,ij->i", np.abs(nrm), half)
        w = np.where(reach > self.caster.epsilon, w, 0.0)
        count = np.bincount(own, minlength=len(ul))
        first = np.concatenate([[0], np.cumsum(count)[:-1]])
        cdf = segment_cumsum(w, first, count)
        total = np.where(count > 0, cdf[np.maximum(first + count - 1, 0)], 0.0)
        # draws per point: on average mean_m, its floor and one more with the probability of
        # the fraction (numbers 0 and 1 of the point's row: that choice, then phi)
        share = (tab.share_primary if primary_only else tab.share)[leaves]
        rays = max(int(settings.rays), 1)
        mean_m = np.where(total[inv] > 0, rays * share, 0.0)
        rows = keyed_rows(int(settings.seed), HIDDEN_STREAM, pair_keys(leaves, leaf_rank))
        u0 = row_uniforms(rows, 0, 1)[:, 0]
        m = (np.floor(mean_m) + (u0 < mean_m - np.floor(mean_m))).astype(np.int64)
        if not m.any():
            return out, 0
        m_max = int(m.max())
        u = row_uniforms(rows, 1, 1 + 2 * m_max)                     # phi, then 2 per draw
        pt = np.repeat(np.arange(n), m)
        j = np.arange(len(pt)) - np.repeat(np.cumsum(m) - m, m)
        L = inv[pt]
        r = (j + u[pt, 0]) / m[pt] * total[L]
        k = segment_search(cdf, first[L], first[L] + count[L], r)
        k = np.minimum(k, first[L] + count[L] - 1)
        # (a draw lands on a pair of weight 0 only through rounding at a segment's edge: take
        # the nearest one that has weight)
        k = nearest_positive(w, k, first[L], first[L] + count[L])
        s = src[k]
        p = w[k] / total[L]
        u1, u2 = u[pt, 1 + 2 * j], u[pt, 2 + 2 * j]
        blocked, valid, ray_weight = self.shadow_rays(x[pt], normals[pt], s, u1, u2)
        ff, _ = self.point_form_factors(x, normals, pt, s)
        B = self.source_radiosity(s, leaves[pt])
        # m systematic draws estimate the sum m times over; m is mean_m on average, so the
        # sum over the draws over mean_m estimates it whatever m turned out to be
        value = np.where(valid & ~blocked, ff * ray_weight, 0.0) / (mean_m[pt] * p)
        for c in range(3):
            out[:, c] = np.bincount(pt, weights=value * B[:, c], minlength=n)
        return out, int(valid.sum())
