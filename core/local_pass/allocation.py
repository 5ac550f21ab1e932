"""Ray allocation: how many draws a point gets, and the sampling arithmetic of its draws.

Under ``ray_allocation='uncertainty'`` the points of one call (a render's pixels, a lightmap's
texels, a mesh's vertices) share its budget (:meth:`RayAllocation.point_draws`): a point gets N
proportional to D_leaf (rounded, at least 1, at most :data:`MAX_DRAW_SHARE` x ``rays``, scaled so
that the points with D > 0 average ``rays``), D_leaf the sum over its leaf's sampled entries of
``lum(B_src) F sqrt(V' (1 - V'))``: Neyman's allocation over points, since a point's variance
with its best link allocation goes as D^2 / N. Each point's estimate stays unbiased for any
N >= 1. Points may carry ``weights`` w in [0, 1], their share of the value they are averaged into
(an edge pixel's coverage shares); then N is proportional to w D and the budget is
``rays`` x sum w.

The helpers below draw those samples: stratified (u1, u2) per (point, link) pair
(:func:`stratified_pairs`), and per-segment prefix sums and searches of the CDFs
(:func:`segment_cumsum`, :func:`segment_search`), each segment summed on its own so that its
bits do not depend on the segments around it.
"""
from __future__ import annotations

import numpy as np

from ..hierarchy import FULLY_VISIBLE
from ..sampling import R2_SEQUENCE

#: Most draws a point gets under the uncertainty allocation, as a multiple of ``rays``.
MAX_DRAW_SHARE = 8


def stratified_pairs(rng, count, R, shift=None):
    """(u1, u2) for ``count`` sets of R samples: a jittered k x k grid when R = k^2, else u1
    stratified in 1D and u2 in [0, 1); shape (count * R,).

    ``shift`` (count, 2) in [0, 1): the sets' offsets, by default random (from ``rng``, which
    is not used when they are given). Given, sample j of a
    set takes its jitter in its cell from ``frac(shift + j * R2_SEQUENCE)``: each sample is still
    uniform in its cell when the shift is, and sets with well-spread shifts (see
    :func:`core.sampling.sequence_offsets`) are stratified against one another too."""
    k = int(round(np.sqrt(R)))
    if R == 1 and shift is not None:
        return shift[:, 0].copy(), shift[:, 1].copy()     # (j + frac(shift)) / R with j = 0
    j = np.tile(np.arange(R), count)
    if shift is None:
        a, b = rng.random(count * R), rng.random(count * R)
    else:
        a = np.repeat(shift[:, 0], R) + j * R2_SEQUENCE[0]
        b = np.repeat(shift[:, 1], R) + j * R2_SEQUENCE[1]
        a -= np.floor(a)
        b -= np.floor(b)
    if k * k == R:
        return (j % k + a) / k, (j // k + b) / k
    return (j + a) / R, b


def nearest_positive(p, k, lo, hi):
    """For draws that landed on a zero-probability pair, the nearest positive pair of the block."""
    out = k.copy()
    for step in range(1, 256):
        bad = p[out] <= 0
        if not bad.any():
            break
        dn = np.maximum(k - step, lo); up = np.minimum(k + step, hi - 1)
        out = np.where(bad & (p[dn] > 0), dn, np.where(bad & (p[up] > 0), up, out))
    return out


def segment_cumsum(values, start, count):
    """Cumulative sums of ``values`` (M,) restarting at each segment ``[start, start + count)``
    (segments cover ``values`` in order): each segment's sums are those of its values alone,
    the same bits wherever it lies and whatever other segments there are (a cumulative sum
    through all of them would carry the rounding of every segment before). Segments are summed
    as rows of 2D blocks, one per power-of-two class of length: at most twice the memory."""
    out = np.zeros(len(values))
    count = np.asarray(count, np.int64)
    live = np.nonzero(count > 0)[0]
    if not len(live):
        return out
    cls = np.ceil(np.log2(count[live])).astype(np.int64)
    for c in np.unique(cls):
        rows = live[cls == c]
        width = int(count[rows].max())
        col = np.arange(width)
        at = start[rows][:, None] + col[None]
        inside = col[None] < count[rows][:, None]
        block = np.where(inside, values[np.where(inside, at, 0)], 0.0)
        np.cumsum(block, axis=1, out=block)
        out[at[inside]] = block[inside]
    return out


def segment_search(cdf, lo, hi, r):
    """For each query, the first index i in [lo, hi) with ``cdf[i] > r`` (hi if none): the
    ``searchsorted(side='right')`` of each query within its own segment of ``cdf`` (sorted
    within each segment), by bisection over all queries at once."""
    lo = np.array(lo, np.int64)
    hi = np.array(hi, np.int64)
    last = max(len(cdf) - 1, 0)
    while True:
        act = lo < hi
        if not act.any():
            return lo
        mid = (lo + hi) >> 1
        go = act & (cdf[np.minimum(mid, last)] <= r)
        lo = np.where(go, mid + 1, lo)
        hi = np.where(act & ~go, mid, hi)


class RayAllocation:
    """E's and F's draws per point (a mixin of :class:`core.local_pass.LocalPass`)."""

    def point_draws(self, leaves, ul, counts, settings, method, chain=None, weights=None):
        """E's and F's draws per point (n,) for points on ``leaves`` (n,) (unique ``ul`` with
        ``counts`` points each; the walk prepared for them, :meth:`prepare`; ``chain``: its
        :meth:`chain_walk` of ``ul`` if the caller has it): ``rays`` each,
        or with ``ray_allocation='uncertainty'`` the call's budget shared over the points in
        proportion to their leaf's D, the sum over its sampled entries of lum(B_src) F
        :meth:`ray_spread` (the links' weight, here with the link's receiver-averaged form factor
        F): Neyman's allocation over points, as the entries' weights are over links.

        The budget is ``rays`` x the points with D > 0 (points with D = 0 have nothing to
        sample and get 1 draw outside it). A point gets ``rint(s D)`` clamped to [1,
        ``MAX_DRAW_SHARE`` x ``rays``], the scale s chosen so that the clamped shares average
        ``rays``; the counts depend on the solution only, never on a ray's answer, so each
        point stays unbiased (every sampled link keeps a probability > 0).

        ``weights`` (n,) in [0, 1], optional: each point's share of the value it is averaged
        into (an edge pixel's coverage share); a point then gets ``rint(s w D)`` and the budget
        is ``rays`` x the sum of the weights of the points with w D > 0 (see the module
        docstring): a point of weight 0 draws once. The bisection runs over classes of points
        with equal draws: leaves, or with weights (leaf, weight) pairs.
        """
        Nr = int(settings.rays)
        if str(settings.ray_allocation) != "uncertainty" or not len(ul):
            return np.full(len(leaves), Nr, np.int64)
        vl = self.virtual_links()
        lo, wi = self.chain_walk(ul) if chain is None else chain
        ev = self._walk["v"][wi]
        a = self.lum[vl["src"][ev]] * vl["F"][ev] * self.ray_spread(vl["V"][ev])
        if method == "F":                               # fully visible links draw no ray
            a = np.where((vl["flags"][ev] & FULLY_VISIBLE) > 0, 0.0, a)
        D = np.bincount(lo, weights=np.maximum(a, 0.0), minlength=len(ul))
        pos = np.searchsorted(ul, leaves)
        if weights is None:                             # classes: the leaves
            inv, cw, cn, cD = pos, np.ones(len(ul)), np.asarray(counts, np.float64), D
        else:                                           # classes: (leaf, weight) pairs
            w = np.asarray(weights, np.float64)
            order = np.lexsort((w, pos))
            ps, ws = pos[order], w[order]
            brk = np.ones(len(ps), bool)
            brk[1:] = (ps[1:] != ps[:-1]) | (ws[1:] != ws[:-1])
            inv = np.empty(len(ps), np.int64)
            inv[order] = np.cumsum(brk) - 1
            first = np.flatnonzero(brk)
            cw = ws[first]
            cn = np.diff(np.append(first, len(ps))).astype(np.float64)
            with np.errstate(invalid="ignore"):          # an infinite D at weight 0
                cD = D[ps[first]] * cw
        can = np.isfinite(cD) & (cD > 0)
        n_can = float((cw[can] * cn[can]).sum())
        if n_can == 0:
            return np.where(cw[inv] > 0, Nr, 1).astype(np.int64)
        Dc, nc = cD[can], cn[can]

        def mean_draws(s):
            return float((np.clip(s * Dc, 1, MAX_DRAW_SHARE * Nr) * nc).sum()) / n_can

        # the clamps move the mean: bisect for the scale whose clamped shares average rays
        # (the mean grows with s; below 1 it cannot go, so rays = 1 gives 1 everywhere; with
        # weights <= 1 the largest shares reach it)
        lo_s, hi_s = 0.0, Nr * n_can / float((Dc * nc).sum())
        while mean_draws(hi_s) < Nr and hi_s < 1e300:
            hi_s *= 2.0
        for _ in range(60):
            mid = 0.5 * (lo_s + hi_s)
            lo_s, hi_s = (mid, hi_s) if mean_draws(mid) < Nr else (lo_s, mid)
        s = lo_s
        per_class = np.ones(len(cD), np.int64)
        per_class[can] = np.clip(np.rint(s * Dc), 1, MAX_DRAW_SHARE * Nr).astype(np.int64)
        return per_class[inv]

    def ray_spread(self, V):
        """A shadow ray's standard deviation sqrt(V' (1 - V')) for links of stored visibility V,
        V' = (R V + 1) / (R + 2) by Laplace's rule over the R rays that measured V in the global
        pass: the weight of ``ray_allocation='uncertainty'``."""
        Vl = (V * self.visibility_rays + 1.0) / (self.visibility_rays + 2.0)
        return np.sqrt(Vl * (1.0 - Vl))
