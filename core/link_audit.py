"""The link audit: a solution's stored transport against a reference gather by rays.

Hierarchical radiosity replaces the integral over a leaf's hemisphere by its *link chain*: the
links received by the leaf and by every ancestor of it (surface elements above it, clusters
above those), each carrying ``F V`` times its source's radiosity. In a correct hierarchy every
surface the leaf sees lies in the source of exactly one link of the chain, and the links' ``F V``
add up to the share of the hemisphere those surfaces cover. This module measures both, for a
sample of leaves, *before* anything rescales a row:

1. From stratified points on each sampled leaf, cosine-distributed rays (the estimator of a form
   factor: the share of such rays that hit a node is the leaf's area-averaged ``F V`` to it).
2. Each hit is located on its polygon side and leaf, and attributed to the chain's links whose
   source contains it (an element and its ancestors contain their leaves; a cluster contains
   its sides). Hits in no link's source are *uncovered*; in two or more, *doubly covered*.
3. Per link kind (element-element, cluster-element, cluster-cluster, lamp, sky) the stored
   ``F V`` that reaches the leaf is compared with the rays' estimate; per leaf the row sum of
   the surface and cluster links with the covered share of the hemisphere. For surface and
   cluster sources the light too (``light_ratio``): the stored ``F V`` times the source node's
   radiosity (mean channel; a cluster's by area, not the projected radiosity it sends) against
   the radiosity of the leaves the rays hit. V is the share of the source's *light* that gets
   through (:mod:`core.refinement`), so where a source is lit unevenly the light agrees when
   ``F V`` alone need not.

Lamps are gathered by shadow rays to the lamp from the same points (the exact irradiance factor
times the share of rays that get through); sky cells by the cosine rays that leave the scene in
the cell's directions.

A link stored on a receiving *cluster* reaches the leaf as the solver applies it
(:func:`core.solver.leaf_transfer`), so the audit measures what the iteration uses.
"""
from __future__ import annotations

import numpy as np

from . import lamps as lamp_mod
from .hierarchy import CLUSTER, ELEMENT, LAMP, SKY, index_ranges
from .sampling import cosine_directions, points_on_polygons_grid, shuffled, stratified_2d
from .sky import cell_of_directions

#: Link kinds the audit reports, in its tables' order.
KINDS = ("element-element", "cluster-element", "cluster-cluster", "lamp", "sky")

#: A (leaf, kind) ratio counts towards the spread and the worst case only where the rays'
#: estimate rests on at least this many hits (a ratio from fewer is mostly the rays' noise).
MIN_HITS = 32


def link_kinds(kind_recv: np.ndarray, kind_src: np.ndarray) -> np.ndarray:
    """Index into :data:`KINDS` per link (M,), -1 for none of them."""
    rc, sc = kind_recv == CLUSTER, kind_src == CLUSTER
    re, se = kind_recv == ELEMENT, kind_src == ELEMENT
    return np.select([re & se, (rc & se) | (re & sc), rc & sc, kind_src == LAMP,
                      kind_src == SKY], [0, 1, 2, 3, 4], -1)


def chain_links(solution, leaves: np.ndarray):
    """The link chain of each leaf: (owner (K,) position in ``leaves``, link (K,) index).

    The links received by the leaf and by all of its ancestors, found level by level up the
    ``parent`` pointers (a few dozen steps for any scene) from the links' CSR by receiver."""
    nd = solution.nodes
    order, start = solution.links_by_receiver()
    owner, link = [], []
    node = np.asarray(leaves, np.int64).copy()
    pos = np.arange(len(node))
    while len(node):
        cnt = start[node + 1] - start[node]
        link.append(order[index_ranges(start[node], start[node + 1])])
        owner.append(np.repeat(pos, cnt))
        up = nd.parent[node]
        keep = up >= 0
        node, pos = up[keep], pos[keep]
    if not owner:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(owner), np.concatenate(link)


def sample_leaves(solution, count: int, rng, weights: np.ndarray | None = None) -> np.ndarray:
    """``count`` distinct leaf elements by systematic sampling of their cumulative weight
    (``weights`` (n_nodes,), default the area): every stratum of equal weight gives one leaf,
    so large and small leaves, or seen and unseen ones, appear as they matter."""
    nd = solution.nodes
    n = nd.n
    leaf = np.nonzero((nd.kind[:n] == ELEMENT) & (nd.child_start[:n] < 0))[0]
    w = nd.area[leaf] if weights is None else np.asarray(weights, np.float64)[leaf]
    w = np.where(np.isfinite(w) & (w > 0), w, 0.0)
    if not len(leaf) or w.sum() <= 0:
        return np.zeros(0, np.int64)
    cum = np.cumsum(w)
    x = (np.arange(count) + rng.random()) / count * cum[-1]
    return np.unique(leaf[np.minimum(np.searchsorted(cum, x, side="right"), len(leaf) - 1)])


class LeafGather:
    """The reference gather of :mod:`core.link_audit` for a set of leaves.

    Attributes (``L`` leaves, ``R`` rays per leaf)
    ----------------------------------------------
    leaves : (L,) node indices
    covered : (L,) share of the rays that hit a side radiating towards the leaf
    ray_fv : (K,) per chain entry (``owner``, ``link``) the rays' estimate of ``F V``
    stored_fv : (K,) the ``F Vg`` the entry's link delivers to the leaf (geometric: the share
        of the source the leaf's link sees, which the rays' hits estimate)
    stored_light, ray_light : (K,) the link's delivered ``F V`` times its source's radiosity
        (mean channel), and the rays' sum of the radiosity of the leaves they hit over R
    kind : (K,) index into :data:`KINDS`
    hits : (K,) number of rays behind ``ray_fv`` (surface links: hits in the source)
    uncovered, doubly : (L,) share of the rays whose hit lies in no link's source / in two or more
    """

    def __init__(self, solution, caster, leaves, rays: int = 1024, rng=None):
        from .solver import leaf_transfer
        rng = np.random.default_rng(0) if rng is None else rng
        h = solution.hierarchy
        nd = h.nodes
        self.leaves = leaves = np.asarray(leaves, np.int64)
        L = len(leaves)
        k = max(int(np.sqrt(rays)), 1)
        R = k * k
        self.rays = R
        owner, link = chain_links(solution, leaves)
        self.owner, self.link = owner, link
        lk = solution.links
        self.kind = link_kinds(nd.kind[lk.recv[link]], nd.kind[lk.src[link]])
        # what the iteration delivers (F V, V the share of the source's light), and its
        # geometric part (F Vg), which the cosine rays' hit counts estimate
        delivered = leaf_transfer(solution, leaves[owner], link)
        self.stored_fv = delivered * lk.geometric_factor(link)
        # Points on the leaves and cosine-distributed directions about their normals.
        u, v = stratified_2d(rng, L, k)
        a, b = shuffled(rng, *stratified_2d(rng, L, k))
        p = points_on_polygons_grid(nd.verts[leaves], nd.nverts[leaves], u, v).reshape(-1, 3)
        nrm = np.repeat(nd.normal[leaves], R, axis=0)
        d = cosine_directions(nrm, a.ravel(), b.ravel())
        o = p + nrm * caster.epsilon
        t, poly, _, _, _ = caster.intersect(o, d)
        ray_leaf = np.repeat(np.arange(L), R)
        sc = h.scene
        sides = h.sides
        pn, _ = sc.poly_normals_areas()
        q = np.maximum(poly, 0)
        hit = poly >= 0
        front = np.einsum("ij,ij->i", pn[q], d) < 0
        # A leaf's own polygon is flat to the solver; a hit on it is a non-planar quad's fold.
        own = q == np.repeat(sides.polygon[nd.side[leaves]], R)
        radiating = hit & (front | sc.poly_two_sided[q]) & ~own
        self.covered = np.bincount(ray_leaf, weights=radiating, minlength=L) / R
        # The side and leaf each radiating hit lies on.
        ri = np.nonzero(radiating)[0]
        side = np.where(front[ri], sides.front_side[q[ri]], sides.back_side[q[ri]])
        ok = side >= 0
        ri, side = ri[ok], side[ok]
        x = o[ri] + t[ri, None] * d[ri]
        hit_leaf = h.leaves_at(side, x)
        # Attribute each hit to the chain entries whose source contains it: the hit leaf and
        # all its ancestors (elements, then clusters) are looked up among the leaf's sources.
        surf = (self.kind >= 0) & (self.kind <= 2)
        n = nd.n
        key = owner[surf] * n + lk.src[link[surf]]
        korder = np.argsort(key, kind="stable")
        skey = key[korder]
        entry = np.nonzero(surf)[0][korder]
        matches = np.zeros(len(ri), np.int64)
        K = len(link)
        hits = np.zeros(K)
        # the radiosity (mean channel) where each hit lands, summed per entry: the light the
        # rays bring, against the stored F V times the source's radiosity
        lum = solution.B.mean(axis=1)
        hit_lum = lum[hit_leaf]
        light = np.zeros(K)
        node = hit_leaf.copy()
        rl = ray_leaf[ri]
        live = np.arange(len(ri))
        while len(live):
            kk = rl[live] * n + node[live]
            lo = np.searchsorted(skey, kk, side="left")
            hi = np.searchsorted(skey, kk, side="right")
            c = hi - lo
            matches[live] += c
            m = c > 0
            if m.any():
                at = entry[index_ranges(lo[m], hi[m])]
                hits += np.bincount(at, minlength=K)
                light += np.bincount(at, weights=np.repeat(hit_lum[live[m]], c[m]), minlength=K)
            up = nd.parent[node[live]]
            node[live] = up
            live = live[up >= 0]
        self.hits = hits
        ray_fv = hits / R
        self.ray_light = light / R
        self.stored_light = delivered * lum[lk.src[link]]
        self.uncovered = np.bincount(rl, weights=matches == 0, minlength=L) / R
        self.doubly = np.bincount(rl, weights=matches >= 2, minlength=L) / R
        # Lamps: the exact irradiance factor at the points times the share of shadow rays that
        # get through, averaged over each leaf's points.
        lm = np.nonzero(self.kind == 3)[0]
        if len(lm):
            ray_fv[lm], self.hits[lm] = self._lamp_gather(solution, caster, p, nrm, R, owner[lm],
                                                         lk.src[link[lm]], rng)
        # Sky: cosine rays that leave the scene through the cell's directions.
        sk = np.nonzero(self.kind == 4)[0]
        if len(sk):
            cell = cell_of_directions(solution.sky_corners, d)
            cells_n = len(solution.sky_corners)
            esc = ~hit
            counts = np.bincount(ray_leaf[esc] * cells_n + cell[esc], minlength=L * cells_n)
            ci = solution.sky_index[lk.src[link[sk]]]
            self.hits[sk] = counts[owner[sk] * cells_n + ci]
            ray_fv[sk] = self.hits[sk] / R
        self.ray_fv = ray_fv

    @staticmethod
    def _lamp_gather(solution, caster, p, nrm, R, owner, src, rng):
        h = solution.hierarchy
        lamps = h.scene.lamps
        li = solution.lamp_index[src]
        # every point of the entry's leaf against the entry's lamp
        pts = p.reshape(-1, R, 3)[owner].reshape(-1, 3)
        nn = nrm.reshape(-1, R, 3)[owner].reshape(-1, 3)
        lr = np.repeat(li, R)
        f = lamp_mod.irradiance_factor(lamps, lr, pts, nn, h.size)
        u1, u2 = rng.random(len(pts)), rng.random(len(pts))
        o = pts + nn * caster.epsilon
        _, dirs, tfar = lamp_mod.shadow_targets(lamps, lr, o, u1, u2, h.size)
        tfar = np.where(np.isfinite(tfar), tfar - 2 * caster.epsilon, 8 * h.size)
        open_ = ~caster.ray_blocked(o, dirs, tfar)
        fv = (f * open_).reshape(-1, R).mean(axis=1)
        return fv, np.full(len(src), float(R))

    # ------------------------------------------------------------------ summaries
    def row_sums(self):
        """(stored (L,), rays (L,)): each leaf's row sum over its surface and cluster links."""
        L = len(self.leaves)
        surf = (self.kind >= 0) & (self.kind <= 2)
        st = np.bincount(self.owner[surf], weights=self.stored_fv[surf], minlength=L)
        ry = np.bincount(self.owner[surf], weights=self.ray_fv[surf], minlength=L)
        return st, ry

    def summary(self) -> dict:
        """The audit's numbers (json-able): per kind the stored / ray ratio of the summed
        transfer (``ratio``), the spread and worst of the per-leaf ratios with at least
        :data:`MIN_HITS` hits behind them, and per leaf the row against the covered share."""
        L = len(self.leaves)
        out = {"leaves": int(L), "rays_per_leaf": int(self.rays), "kinds": {}}
        for i, name in enumerate(KINDS):
            m = self.kind == i
            if not m.any():
                continue
            st = np.bincount(self.owner[m], weights=self.stored_fv[m], minlength=L)
            ry = np.bincount(self.owner[m], weights=self.ray_fv[m], minlength=L)
            nh = np.bincount(self.owner[m], weights=self.hits[m], minlength=L)
            good = nh >= MIN_HITS
            r = st[good] / np.where(ry[good] > 0, ry[good], np.inf)
            lr = np.log(np.where(r > 0, r, 1e-6))
            light_st = float(self.stored_light[m].sum())
            light_ry = float(self.ray_light[m].sum())
            out["kinds"][name] = {
                "links": int(m.sum()),
                "stored": float(st.sum() / L), "rays": float(ry.sum() / L),
                "ratio": float(st.sum() / ry.sum()) if ry.sum() > 0 else None,
                "light_ratio": light_st / light_ry if name in KINDS[:3] and light_ry > 0
                else None,
                "leaves_measured": int(good.sum()),
                "spread": float(np.exp(np.std(lr))) if good.sum() > 1 else None,
                "worst": float(r[np.argmax(np.abs(lr))]) if good.any() else None,
            }
        st, ry = self.row_sums()
        cov = self.covered
        ok = cov > 0
        rr = st[ok] / cov[ok]
        out["row"] = {
            "stored_mean": float(st.mean()), "rays_mean": float(ry.mean()),
            "covered_mean": float(cov.mean()),
            "ratio_mean": float(rr.mean()) if ok.any() else None,
            "ratio_p05": float(np.percentile(rr, 5)) if ok.any() else None,
            "ratio_p95": float(np.percentile(rr, 95)) if ok.any() else None,
            "share_off_5pct": float(np.mean(np.abs(rr - 1) > 0.05)) if ok.any() else None,
            "share_off_25pct": float(np.mean(np.abs(rr - 1) > 0.25)) if ok.any() else None,
        }
        out["uncovered"] = float(self.uncovered.mean())
        out["doubly_covered"] = float(self.doubly.mean())
        return out
