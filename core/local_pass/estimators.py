"""Estimators: the irradiance at one chunk's points, methods B to F (paper eq. 5 for E and F).

For a point x on leaf e, ``H(x) = sum over the links of e and of its ancestors of
B_src FF(x, src) V(x, src)``. Every method starts from the stored visibility (F: fully visible
links count 1) and the point form factors; C, D, E and F then correct the visibility by rays.

C and D
    ``rays`` shadow rays per contributing (point, link) pair (D: only links to primary
    sources); V = the weighted fraction of unblocked rays.

E and F
    As in the paper the distribution belongs to the node -- here the receiving leaf, shared by
    all its points (of one sampling group). Over the leaf's sampled entries S (E: every entry
    whose form factor is > 0 somewhere on the leaf; F: those not flagged fully visible) the
    contributions ``c_i = lum(B_src,i) FFbar_i V_i`` (FFbar the entry's mean form factor over the
    leaf) define ``p_i = (1 - u) c_i / sum_S c + u / |S|`` (u = ``uniform_share``); with
    ``ray_allocation='uncertainty'`` the stored visibility in c_i is replaced by a ray's
    standard deviation (:meth:`core.local_pass.allocation.RayAllocation.ray_spread`). The CDF's
    denominator is the sum of the c_i, so it ends at exactly 1. A point's N draws are systematic
    on the CDF: draw j lands at (j + phi) / N, one offset phi per point. Each draw casts one ray,
    except a draw on a link whose source faces away from that particular point (its form
    factor is 0 there): it needs no ray (``draws_without_ray``). With n_i the draws of link i and
    v-bar_i the fraction of them that passed, the link's visibility is

    * ``v-bar_i`` when ``N p_i >= 1`` (:data:`CERTAIN_DRAWS`): such a link draws at least one ray
      whatever phi -- the paper's "fraction of unblocked rays", unbiased;
    * ``V_i + (n_i / (N p_i)) (v-bar_i - V_i)`` otherwise: a link that draws no ray keeps its
      stored visibility (the paper's figure 2), and the weighted correction makes the
      expectation V_true whatever V_i, since E[n_i] = N p_i.

    So E and F are unbiased estimates of C's expectation. The correction can make a point's sum
    negative in rare cases; H is clamped at 0.

Sampling sequence
    The random offsets -- phi, and each ray's target on its source -- are ``frac(origin + k *
    step)`` (:func:`core.sampling.sequence_offsets`, one random origin per call) with k counted
    along what the offset serves (:func:`core.sampling.rank_among_equal`): for phi, the point's
    rank among the points of its leaf, whose CDF they share, so neighbouring points draw
    complementary links; for targets, the ray's rank among its sampling group's rays to the same
    source, so the rays of neighbouring points to one source spread over it together. Each
    group adds an offset of its own. Every offset is uniform, so every estimate stays unbiased,
    and the errors of neighbouring points partly cancel.
"""
from __future__ import annotations

import time

import numpy as np

from ..hierarchy import FULLY_VISIBLE, PRIMARY, index_ranges
from ..sampling import rank_among_equal, sequence_offsets
from .allocation import nearest_positive, segment_cumsum, segment_search, stratified_pairs
from .fits import monomials

#: E and F: a link with ``rays * p_i`` at least this spans one draw spacing of the
#: systematic draws (with a margin for the prefix sums' rounding): it always draws a ray.
CERTAIN_DRAWS = 1.0 + 1e-6


class PairFormFactors:
    """Form factors of a chunk's (point, entry) pairs: a fitted entry's from its quadratic in the
    point's leaf frame, any other entry's from the exact value computed for that pair."""

    def __init__(self, fitted, leaf_coef, point_monomials, exact_ff, point_exact_start,
                 exact_rank):
        self.fitted = fitted                        # (entries,) bool
        self.leaf_coef = leaf_coef                  # (fitted entries, 6) in the leaf's frame
        self.fit_row = np.full(len(fitted), -1, np.int64)
        self.fit_row[np.nonzero(fitted)[0]] = np.arange(int(fitted.sum()))
        self.point_monomials = point_monomials      # (n, 6) or None when nothing is fitted
        self.exact_ff = exact_ff                    # (exact pairs,)
        self.point_exact_start = point_exact_start  # (n + 1,) first exact pair of each point
        self.exact_rank = exact_rank                # (entries,) rank among its key's exact ones

    def _fitted_at(self, point, entry):
        return np.clip(np.einsum("mk,mk->m", self.point_monomials[point],
                                 self.leaf_coef[self.fit_row[entry]]), 0.0, 1.0)

    def at(self, point, entry):
        """FF of entries ``entry`` at points ``point`` (arrays of equal length)."""
        f = self.fitted[entry]
        if len(entry) and f.all():                  # the common case: no masks
            return self._fitted_at(point, entry)
        out = np.zeros(len(entry))
        if f.any():
            out[f] = self._fitted_at(point[f], entry[f])
        exact = ~self.fitted[entry]
        if exact.any():
            out[exact] = self.exact_ff[self.point_exact_start[point[exact]]
                                       + self.exact_rank[entry[exact]]]
        return out


class _Chunk:
    """One chunk's points and its entry table: per *key* (sampling group, leaf), the walk
    entries (link, node) reaching the leaf, and per entry its source, visibility and flags."""


class ChunkEstimators:
    """The irradiance of one chunk of points (a mixin of :class:`core.local_pass.LocalPass`)."""

    def chunk_irradiance(self, x, normals, leaves, on_fit, method, settings, origin, draws,
                         group, leaf_rank, group_shift):
        """Irradiance (n, 3) at a chunk's points x (n, 3), in the order of the sampling
        sequence (the estimators: :mod:`core.local_pass.estimators`). ``on_fit`` (n,): the
        points whose normal is the one the fits were made with; ``draws`` (n,): E's and F's
        draws per point (:meth:`point_draws`); ``group`` (n,): each point's sampling group
        (whole groups, non-decreasing); ``leaf_rank`` (n,): each point's rank among the call's
        points of its leaf; ``group_shift`` (G, 2): the groups' offsets of the rays' targets.

        What several points share is shared by the points of one (group, leaf), a *key* here:
        a CDF, the fits' use, the exact form factors' mean. So a point's value depends on its
        group's points alone, never on the other groups in the chunk.

        Work per point: the fitted entries of its leaf enter through the leaf's summed
        polynomial (18 multiply-adds whatever their number); the other entries are evaluated
        exactly per point; rays add per-(point, entry) corrections.

        Returns (irradiance, shadow rays cast, (point, entry) pairs, counts, seconds by phase).
        """
        times = {"links": 0.0, "form_factors": 0.0, "rays": 0.0, "sum": 0.0}
        t = time.perf_counter()
        c = self._chunk_entries(x, normals, leaves, on_fit, group, group_shift)
        irradiance = np.zeros((c.n, 3))
        counts = {"pairs_interpolated": 0, "pairs_fast_ff": 0, "pairs_clipped_ff": 0,
                  "entries": int(c.n_entries), "entries_fitted": 0, "draws": 0,
                  "draws_without_ray": 0}
        times["links"] += time.perf_counter() - t
        if c.n_entries == 0:
            nrays = self._add_hidden(x, normals, leaves, leaf_rank, method, settings,
                                     irradiance, counts, times)
            return irradiance, nrays, 0, counts, times
        n_pairs = int(c.key_entries[c.point_key].sum())       # (point, entry) pairs in all
        c.fully_visible = (c.entry_flags & FULLY_VISIBLE) > 0
        # the stored visibility, with F's fully visible links at 1
        c.visibility = np.where(c.fully_visible, 1.0, c.entry_visibility) if method == "F" \
            else c.entry_visibility
        t = time.perf_counter()
        pair_ff = self._pair_form_factors(c, counts, n_pairs)
        times["form_factors"] += time.perf_counter() - t
        t = time.perf_counter()
        self._stored_visibility_irradiance(c, pair_ff, irradiance)
        times["sum"] += time.perf_counter() - t
        t = time.perf_counter()
        nrays = 0
        if method in "CDEF":
            self._ray_frame(c)
        if method in ("C", "D"):
            nrays = self._rays_per_link(c, pair_ff, method, settings, origin, irradiance)
        elif method in ("E", "F"):
            nrays = self._drawn_rays(c, pair_ff, method, settings, origin, draws, leaf_rank,
                                     irradiance, counts)
        times["rays"] += time.perf_counter() - t
        # The correction of a rarely drawn link can dip below 0; irradiance cannot.
        np.maximum(irradiance, 0.0, out=irradiance)
        nrays += self._add_hidden(x, normals, leaves, leaf_rank, method, settings, irradiance,
                                  counts, times)
        return irradiance, nrays, n_pairs, counts, times

    def _add_hidden(self, x, normals, leaves, leaf_rank, method, settings, irradiance, counts,
                    times):
        """Methods C to F: add the hidden pairs' light (:mod:`core.local_pass.hidden`) to
        ``irradiance`` in place; the shadow rays it cast."""
        if method not in ("C", "D", "E", "F"):
            return 0
        t = time.perf_counter()
        H, nrays = self.hidden_irradiance(x, normals, leaves, leaf_rank, method, settings)
        irradiance += H
        counts["hidden_rays"] = nrays
        times["rays"] += time.perf_counter() - t
        return nrays

    def _chunk_entries(self, x, normals, leaves, on_fit, group, group_shift):
        """The chunk's keys (group, leaf) and the walk entries reaching each key's leaf."""
        nd = self.h.nodes
        c = _Chunk()
        c.x, c.normals, c.leaves, c.on_fit, c.group = x, normals, leaves, on_fit, group
        c.n = n = len(x)
        g0 = int(group[0]) if n else 0
        keys, point_key = np.unique((group - g0) * np.int64(nd.n) + leaves, return_inverse=True)
        c.point_key = point_key.reshape(-1)
        c.key_leaf = keys % nd.n                     # each key's leaf (repeated by groups)
        c.point_shift = group_shift[group]           # each point's targets' offset
        virtual = self.virtual_links()
        walk = self._walk
        c.entry_key, c.walk_entry = self.chain_walk(c.key_leaf)
        link = walk["v"][c.walk_entry]
        c.entry_source = virtual["src"][link]
        c.entry_visibility = virtual["V"][link]
        c.entry_flags = virtual["flags"][link]
        c.entry_node = walk["node"][c.walk_entry]    # the node the entry is fitted over
        c.n_entries = len(c.entry_key)
        c.key_entries = np.bincount(c.entry_key, minlength=len(c.key_leaf))
        c.key_start = np.concatenate([[0], np.cumsum(c.key_entries)])
        return c

    def _pair_form_factors(self, c, counts, n_pairs):
        """The form factors of the chunk's pairs (fitted over the entry's node where prepared,
        else exact per pair), and per entry their mean and maximum over its key's points
        (``c.ff_mean``, ``c.ff_max``)."""
        nd = self.h.nodes
        walk = self._walk
        n_entries, n_keys = c.n_entries, len(c.key_leaf)
        ff_mean = np.zeros(n_entries)
        ff_max = np.zeros(n_entries)
        frames = self.frames
        entry_coef = walk["coef"][c.walk_entry]
        # a key uses the fits only if all its points have the normal they were made with
        key_on_fit = np.ones(n_keys, bool)
        np.logical_and.at(key_on_fit, c.point_key, c.on_fit)
        fitted = walk["fitted"][c.walk_entry] & key_on_fit[c.entry_key]
        counts["entries_fitted"] = int(fitted.sum())
        # exact pairs: (point, entry) for the entries not fitted
        exact_entries = np.nonzero(~fitted)[0]
        key_exact = np.bincount(c.entry_key[exact_entries], minlength=n_keys)
        key_exact_start = np.concatenate([[0], np.cumsum(key_exact)])
        exact_rank = np.full(n_entries, -1, np.int64)
        exact_rank[exact_entries] = (np.arange(len(exact_entries))
                                     - key_exact_start[c.entry_key[exact_entries]])
        point_exact = key_exact[c.point_key]
        point_exact_start = np.concatenate([[0], np.cumsum(point_exact)])
        c.exact_point = np.repeat(np.arange(c.n), point_exact)
        c.exact_entry = exact_entries[index_ranges(key_exact_start[c.point_key],
                                                   key_exact_start[c.point_key] + point_exact)]
        nudge = nd.centroid[c.leaves] - c.x
        exact_ff, nfast = self.point_form_factors(c.x, c.normals, c.exact_point,
                                                  c.entry_source[c.exact_entry], nudge)
        counts["pairs_fast_ff"] = int(nfast)
        counts["pairs_clipped_ff"] = int(len(c.exact_entry) - nfast)
        counts["pairs_interpolated"] = int(n_pairs - len(c.exact_entry))
        if len(c.exact_entry):
            sums = np.bincount(c.exact_entry, weights=exact_ff, minlength=n_entries)
            ff_mean[exact_entries] = (sums / np.maximum(np.bincount(c.exact_entry,
                                                                    minlength=n_entries), 1)
                                      )[exact_entries]
            mx = np.zeros(n_entries)
            np.maximum.at(mx, c.exact_entry, exact_ff)
            ff_max[exact_entries] = mx[exact_entries]
        # Receiver-fitted entries: each quadratic re-expressed in its leaf's own frame (exactly:
        # receiver and leaf lie in one plane, so through the leaf's 9 nodes), once per entry;
        # per point it is then a 6-term dot product with the point's monomials. At the leaf's
        # centre (its frame's origin) it is the constant term: the importance of E and F.
        fitted_entries = np.nonzero(fitted)[0]
        leaf_coef = None
        if len(fitted_entries):
            key = c.entry_key[fitted_entries] * np.int64(nd.n) + c.entry_node[fitted_entries]
            uk, gi = np.unique(key, return_inverse=True)
            gl, ga = uk // nd.n, uk % nd.n
            leaf_nodes, leaf_pinv = self.leaf_fit_nodes(c.key_leaf)
            ma = monomials(leaf_nodes[gl].reshape(-1, 3), np.repeat(ga, 9),
                           *frames).reshape(-1, 9, 6)
            to_leaf = np.einsum("gkn,gnm->gkm", leaf_pinv[gl], ma)             # (g, 6, 6)
            leaf_coef = np.einsum("ekm,em->ek", to_leaf[gi], entry_coef[fitted_entries])
            centre = leaf_coef[:, 0]
            ff_mean[fitted_entries] = np.maximum(centre, 0.0)
            ff_max[fitted_entries] = np.maximum(centre, 0.0) + 1e-300   # possibly > 0
        c.ff_mean, c.ff_max = ff_mean, ff_max
        c.fitted_entries = fitted_entries
        point_monomials = None
        if fitted.any():
            point_monomials = monomials(c.x, c.leaves, *frames)   # in each point's leaf frame
        c.exact_ff = exact_ff
        return PairFormFactors(fitted, leaf_coef, point_monomials, exact_ff, point_exact_start,
                               exact_rank)

    def _stored_visibility_irradiance(self, c, pair_ff, irradiance):
        """Adds to ``irradiance`` the sum with the stored visibility: the fitted entries through
        each key's summed quadratic, the exact pairs one by one. Sets ``c.source_radiosity``."""
        n = c.n
        c.source_radiosity = self.source_radiosity(c.entry_source, c.key_leaf[c.entry_key])
        visible_radiosity = c.visibility[:, None] * c.source_radiosity
        fitted_entries = c.fitted_entries
        if pair_ff.point_monomials is not None:
            key_poly = np.zeros((len(c.key_leaf), 6, 3))
            if len(fitted_entries):
                # per key: sum over its fitted entries of coefficients x weighted radiosity;
                # entries come grouped by key (the walk's CSR order), so one reduceat
                fk = c.entry_key[fitted_entries]
                first = np.flatnonzero(np.concatenate([[True], fk[1:] != fk[:-1]]))
                prod = pair_ff.leaf_coef[:, :, None] * visible_radiosity[fitted_entries, None, :]
                if np.all(fk[1:] >= fk[:-1]):
                    key_poly[fk[first]] = np.add.reduceat(
                        prod.reshape(len(fitted_entries), 18), first, axis=0).reshape(-1, 6, 3)
                else:
                    np.add.at(key_poly, fk, prod)
            irradiance += np.einsum("nk,nkc->nc", pair_ff.point_monomials,
                                    key_poly[c.point_key])
        if len(c.exact_entry):
            w = c.exact_ff * c.visibility[c.exact_entry]
            for ch in range(3):
                irradiance[:, ch] += np.bincount(
                    c.exact_point, weights=w * c.source_radiosity[c.exact_entry, ch],
                    minlength=n)

    def _ray_frame(self, c):
        """The entries' sources numbered (``c.source_label``) for the rays' target offsets, and
        each point's unit tangent into its own leaf (``c.inward``): ray origins step along it
        too, since a point on the edge it shares with a perpendicular wall would otherwise shoot
        along that wall's plane."""
        nd = self.h.nodes
        c.sources, c.source_label = np.unique(c.entry_source, return_inverse=True)
        inward = nd.centroid[c.leaves] - c.x
        inward -= np.einsum("ij,ij->i", inward, c.normals)[:, None] * c.normals
        ln = np.linalg.norm(inward, axis=1, keepdims=True)
        c.inward = np.where(ln > 0, inward / np.where(ln > 0, ln, 1.0), 0.0)

    def _target_offsets(self, c, origin, entry, point):
        """Offsets (m, 2) of rays' targets on their sources: the rays to one source numbered in
        the points' sequence order within their sampling group, plus the group's offset."""
        shift = sequence_offsets(origin[1:], rank_among_equal(c.source_label[entry],
                                                              len(c.sources), c.group[point]),
                                 c.entry_source[entry])
        shift += c.point_shift[point]
        shift -= np.floor(shift)
        return shift

    def _rays_per_link(self, c, pair_ff, method, settings, origin, irradiance):
        """C and D: ``rays`` stratified rays per (point, entry) pair with FF > 0 (D: primary
        sources only); adds the visibility corrections to ``irradiance``; returns the rays."""
        R = int(settings.rays)
        n = c.n
        # (point, entry) pairs that get rays: C every entry, D the primary ones. D draws the
        # same numbers as C and keeps the primary pairs' share, so the two agree exactly
        # where only primary sources carry light.
        point = np.repeat(np.arange(n), c.key_entries[c.point_key])
        entry = index_ranges(c.key_start[c.point_key],
                             c.key_start[c.point_key] + c.key_entries[c.point_key])
        f = pair_ff.at(point, entry)
        live = f > 0
        point, entry, f = point[live], entry[live], f[live]
        shift = self._target_offsets(c, origin, entry, point)
        u1, u2 = stratified_pairs(None, len(entry), R, shift)
        if method == "D":
            keep = (c.entry_flags[entry] & PRIMARY) > 0
            point, entry, f = point[keep], entry[keep], f[keep]
            u1 = u1.reshape(-1, R)[keep].ravel()
            u2 = u2.reshape(-1, R)[keep].ravel()
        if not len(entry):
            return 0
        pair_of_ray = np.repeat(np.arange(len(entry)), R)
        blocked, valid, weight = self.shadow_rays(c.x[point], c.normals[point],
                                                  c.entry_source[entry], u1, u2,
                                                  c.inward[point], rows=pair_of_ray)
        nrays = int(valid.sum())
        wv = np.where(valid, weight, 0.0)
        cast = wv.reshape(-1, R).sum(axis=1)
        unblocked = np.where(blocked, 0.0, wv).reshape(-1, R).sum(axis=1)
        # the (weighted) fraction of unblocked rays
        V = np.where(cast > 0, unblocked / np.where(cast > 0, cast, 1.0), c.visibility[entry])
        d = f * (V - c.visibility[entry])
        for ch in range(3):
            irradiance[:, ch] += np.bincount(point, weights=d * c.source_radiosity[entry, ch],
                                             minlength=n)
        return nrays

    def _link_probabilities(self, c, method, settings):
        """E and F: each key's distribution over its sampled entries (the paper's eq. 5, per
        node): ``(probability (entries,), sampled entries per key)``."""
        sampled = (c.ff_max > 0) if method == "E" else (c.ff_max > 0) & ~c.fully_visible
        if str(settings.ray_allocation) == "uncertainty":
            weight = self.ray_spread(c.visibility)     # a ray's standard deviation
        else:
            weight = c.entry_visibility               # the paper's eq. 5: B F V
        contribution = np.where(sampled, c.source_radiosity.mean(axis=1) * c.ff_mean * weight,
                                0.0)
        n_key = len(c.key_leaf)
        key_sampled = np.bincount(c.entry_key, weights=sampled, minlength=n_key)
        key_total = np.bincount(c.entry_key, weights=contribution, minlength=n_key)
        u = float(settings.uniform_share)
        total, n_sampled = key_total[c.entry_key], key_sampled[c.entry_key]
        with np.errstate(divide="ignore", invalid="ignore"):
            prob = np.where(sampled,
                            np.where(total > 0, (1 - u) * contribution
                                     / np.where(total > 0, total, 1.0)
                                     + u / np.maximum(n_sampled, 1),
                                     1.0 / np.maximum(n_sampled, 1)),
                            0.0)
        return prob, key_sampled

    def _drawn_rays(self, c, pair_ff, method, settings, origin, draws, leaf_rank, irradiance,
                    counts):
        """E and F: each point's draws, systematic on its key's CDF, one ray per draw (none
        where the drawn source faces away from the point); adds the weighted visibility
        corrections to ``irradiance``; returns the rays cast."""
        n = c.n
        prob, key_sampled = self._link_probabilities(c, method, settings)
        drawing = np.nonzero(key_sampled[c.point_key] > 0)[0]
        if not len(drawing):
            return 0
        # each key's CDF on its own (the same bits whatever else the chunk holds)
        cdf = segment_cumsum(prob, c.key_start[:-1], c.key_entries)
        total = np.where(c.key_entries > 0, cdf[np.maximum(c.key_start[1:] - 1, 0)], 0.0)
        n_draws = draws[drawing]                     # each drawing point's draws
        draw_point = np.repeat(drawing, n_draws)
        draw_key = c.point_key[drawing]              # each drawing point's key
        ds = np.concatenate([[0], np.cumsum(n_draws)])
        j = np.arange(ds[-1]) - np.repeat(ds[:-1], n_draws)
        # systematic: one offset per point, consecutive along the points of each leaf in the
        # sequence order (the leaf's CDF is theirs): neighbours draw complementary links
        phi = sequence_offsets(origin[:1], leaf_rank[drawing])[:, 0]
        r = (j + np.repeat(phi, n_draws)) / np.repeat(n_draws, n_draws) \
            * np.repeat(total[draw_key], n_draws)
        k_lo = np.repeat(c.key_start[draw_key], n_draws)
        k_hi = np.repeat(c.key_start[draw_key + 1], n_draws)
        k = segment_search(cdf, k_lo, k_hi, r)            # each draw's entry
        np.clip(k, k_lo, k_hi - 1, out=k)
        bad = prob[k] <= 0
        if bad.any():
            k[bad] = nearest_positive(prob, k[bad], k_lo[bad], k_hi[bad])
        # Draws are sorted by point and, within a point, by CDF position: equal (point, entry)
        # pairs are adjacent, so runs give the pairs drawn without a sort.
        brk = np.empty(len(k), bool)
        brk[0] = True
        np.not_equal(k[1:], k[:-1], out=brk[1:])
        brk[1:] |= draw_point[1:] != draw_point[:-1]
        pair_of_draw = np.cumsum(brk) - 1
        pair_draws = np.bincount(pair_of_draw)
        pair_point = draw_point[brk]
        pair_entry = k[brk]
        pair_f = pair_ff.at(pair_point, pair_entry)    # the form factor, once per pair
        pair_cast = pair_f > 0
        cast = pair_cast[pair_of_draw]
        counts["draws"] = int(len(k))
        counts["draws_without_ray"] = int((~cast).sum())
        v = c.visibility[k]                           # (a new array: fancy indexing)
        nrays = 0
        if cast.any():
            ci = np.nonzero(cast)[0]
            cast_pairs = np.nonzero(pair_cast)[0]
            at = np.cumsum(pair_cast) - 1             # pair -> position among the cast ones
            cast_point = pair_point[cast_pairs]
            # Each ray's target on its source: the rays to one source numbered in the points'
            # sequence order within their sampling group (a point's own draws consecutively),
            # so that neighbouring points' rays to it are spread over it together; each target
            # uniform, so unbiased.
            uv = self._target_offsets(c, origin, k[ci], draw_point[ci])
            blocked, valid, weight = self.shadow_rays(
                c.x[cast_point], c.normals[cast_point], c.entry_source[pair_entry[cast_pairs]],
                uv[:, 0], uv[:, 1], c.inward[cast_point], rows=at[pair_of_draw[ci]])
            nrays = int(valid.sum())
            # 1 - weight x blocked: unbiased, and exactly 1 when nothing blocks
            v[ci] = np.where(valid, 1.0 - np.where(blocked, weight, 0.0), c.visibility[k[ci]])
        passed = np.bincount(pair_of_draw, weights=v, minlength=len(pair_point))
        pk = prob[pair_entry]
        point_draws = draws[pair_point]               # the pair's point's draws
        certain = point_draws * pk >= CERTAIN_DRAWS
        stored = c.visibility[pair_entry]
        d = np.where(certain, pair_f * (passed / pair_draws - stored),
                     pair_f * (passed - pair_draws * stored) / (point_draws * pk))
        for ch in range(3):
            irradiance[:, ch] += np.bincount(pair_point,
                                             weights=d * c.source_radiosity[pair_entry, ch],
                                             minlength=n)
        return nrays
