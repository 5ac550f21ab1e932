"""Transport over links: what a set of links delivers to its receivers and how it reaches the
leaves, and the hierarchy's push and pull.

The Jacobi iteration of :mod:`core.solver` is, per step, a gather over the links (each link's
``F V`` times its source's radiosity, or projected radiosity for a cluster source, plus the
source's first moment of radiosity for element pairs), a delivery of what each receiver
gathered down to its leaves (an element by the link's slope, a cluster by the orientation of
its sides towards the source) and an area-weighted pull back up (:class:`PullPlan`). The
transposes serve the importance solve and the link audit.
"""
from __future__ import annotations

import numpy as np

from .clusters import ClusterReception, ProjectedRadiosity, directions as cluster_directions
from .hierarchy import CLUSTER, ELEMENT, LAMP, SKY

__all__ = ["Transport", "PullPlan", "link_directions", "cluster_sources"]

class RowSums:
    """Coefficient-weighted sums of rows into target rows, precomputed for repeated use:
    ``out[target[k]] += coef[k] * x[source[k]]`` over entries k, for x (m, C).

    The entries are sorted by target once, so a call is one gather of the rows, one product
    and one contiguous segmented sum (``np.add.reduceat``) per target, in blocks of about
    :data:`ROW_SUMS_BLOCK` entries that never split a target's run: the blocks run on
    ``threads`` threads, and every target's sum is the same bits whatever the block and
    thread counts. ``target`` (K,), ``source`` (K,) int; ``coef`` (K,) or None (1)."""

    def __init__(self, target, source, coef=None, threads=1):
        target = np.asarray(target, np.int64)
        order = np.argsort(target, kind="stable")
        self.source = np.ascontiguousarray(np.asarray(source, np.int64)[order])
        self.coef = None if coef is None else \
            np.ascontiguousarray(np.asarray(coef, np.float64)[order])[:, None]
        self.rows, self.starts = np.unique(target[order], return_index=True)
        self.threads = int(threads)
        # blocks of whole runs: the run starting at or after each multiple of the block size
        cut = np.unique(np.searchsorted(self.starts, np.arange(0, len(order), ROW_SUMS_BLOCK)))
        self._blocks = np.append(cut[cut < len(self.starts)], len(self.starts))

    def __len__(self):
        return len(self.source)

    def sums(self, x):
        """(len(rows), C) per-target sums of ``x`` (m, C)."""
        from .settings import in_order
        out = np.empty((len(self.rows), x.shape[1]))
        K = len(self.source)

        def block(i):
            r0, r1 = self._blocks[i], self._blocks[i + 1]
            e0 = self.starts[r0]
            e1 = self.starts[r1] if r1 < len(self.starts) else K
            g = np.take(x, self.source[e0:e1], axis=0)
            if self.coef is not None:
                g *= self.coef[e0:e1]
            out[r0:r1] = np.add.reduceat(g, self.starts[r0:r1] - e0, axis=0)

        for _ in in_order(block, len(self._blocks) - 1, self.threads):
            pass
        return out

    def add_to(self, out, x):
        """``out`` (n, C) += the sums of ``x`` (m, C) at their targets; returns ``out``."""
        if len(self.source):
            out[self.rows] += self.sums(x)
        return out


#: Entries per block of :class:`RowSums` (a block's gathered rows stay in cache).
ROW_SUMS_BLOCK = 1 << 16


class Transport:
    """What a set of links delivers, and where: the links' ``F V`` (``weight`` (M,)) times a
    per-link factor (their sources' radiosity, or 1 for a row sum) arrives at the receiving
    nodes, pushed down to the leaves.

    * An element receiver hands its irradiance to its children by the link's slope
      (``slope`` (M, 3), ``grad V``: :attr:`core.hierarchy.Links.grad`): a child with centroid
      c takes ``F + grad . (c - c_r)`` of it, to first order what the child's own form factor
      would be (a leaf beside the shared edge of two walls takes more of the other wall than
      one in the middle); the children's shares average to the receiver's by area, so the
      power delivered is the same.
    * A cluster receiver hands its irradiance to its sides by where its rays landed, or by
      orientation (:class:`core.clusters.ClusterReception`); ``reception`` (positions (K,)
      among these links, side (K,), share (K,)) are the rays' entries.

    :meth:`deliver` is that at every node (n, C), :meth:`transpose` its transpose per link
    (the camera's importance). The sums run over :class:`RowSums` made once (on ``threads``
    threads): the Jacobi iteration calls them every step."""

    def __init__(self, h, recv, directions, weight, slope, plan, src=None, source_slope=None,
                 reception=None, threads=1):
        nd = h.nodes
        n = nd.n
        self.n = n
        self.recv = recv
        self.src = src
        weight = np.asarray(weight, np.float64)
        # the links whose source's radiosity varies across it matters (element sources):
        # they take ``source_slope . M1_s`` besides ``F V B_s``
        self.varying = np.zeros(0, np.int64)
        if source_slope is not None:
            sl = np.asarray(source_slope, np.float64)
            self.varying = np.nonzero(np.abs(sl).sum(axis=1) > 0)[0]
            self._ss = sl[self.varying]
            self._ss_src = src[self.varying]
            # source_slope . c_s per link: M1_s's centroid term, constant
            self._ss_c = np.einsum("mk,mk->m", self._ss, nd.centroid[self._ss_src])
        self.weight = weight
        self.plan = plan
        self.to_cluster = np.nonzero(nd.kind[recv] == CLUSTER)[0]
        self.to_element = np.nonzero(nd.kind[recv] != CLUSTER)[0]
        samples = None
        if reception is not None and len(reception[0]):
            at = np.full(len(recv), -1, np.int64)
            at[self.to_cluster] = np.arange(len(self.to_cluster))
            pos = at[np.asarray(reception[0], np.int64)]
            ok = pos >= 0
            samples = (pos[ok], np.asarray(reception[1])[ok], np.asarray(reception[2])[ok])
        self.reception = ClusterReception(h, recv[self.to_cluster], directions[self.to_cluster],
                                          samples)
        rc = self.reception
        # Every link's F V into its element receiver, and into the sides its rays landed on
        # (share times F V): one set of sums over the links' factors.
        self._direct = RowSums(
            np.concatenate([recv[self.to_element], rc.sample_node]),
            np.concatenate([self.to_element, self.to_cluster[rc.sample_pos]]),
            np.concatenate([weight[self.to_element],
                            weight[self.to_cluster[rc.sample_pos]] * rc.sample_share]),
            threads=threads)
        self._varying_sums = RowSums(recv[self.varying], np.arange(len(self.varying)))
        sl = np.asarray(slope, np.float64)[self.to_element]
        moving = np.abs(sl).sum(axis=1) > 0
        self._slope_links = self.to_element[moving]
        self._slope = sl[moving]
        self._slope_recv = recv[self._slope_links]
        self._slope_c = np.einsum("mk,mk->m", self._slope, nd.centroid[self._slope_recv])
        # per slope link: (slope, slope . c_r) (m, 4), summed per receiver with the factor
        self._slope_sums = RowSums(self._slope_recv, np.arange(len(self._slope_links)),
                                   threads=threads)
        self._slope4 = np.concatenate([self._slope, self._slope_c[:, None]], axis=1)
        self._centroid = nd.centroid[:n]
        self._leaf = (nd.kind[:n] == ELEMENT) & (nd.child_start[:n] < 0)
        self._leaves = np.nonzero(self._leaf)[0]
        self._leaf_centroid = np.where(self._leaf[:, None], self._centroid, 0.0)
        self._inner = ~self._leaf & ((nd.kind[:n] == ELEMENT) | (nd.kind[:n] == CLUSTER))
        self._area = nd.area[:n]

    def source_variation(self, B):
        """Per link of :attr:`varying` (m, C): what the variation of its source's radiosity
        across the source adds to the link, ``source_slope . M1_s``, from node radiosities B
        (n, C) (leaves, pulled up): M1_s = sum over the source's leaves of
        ``(A_l / A_s) B_l (c_l - c_s)``. The other links take nothing."""
        C = B.shape[1]
        if not len(self.varying):
            return np.zeros((0, C))
        n = self.n
        Bc = (B[:n, :, None] * self._leaf_centroid[:, None, :]).reshape(n, 3 * C)
        P = self.plan.pull(Bc, self._inner)
        s = self._ss_src
        Ps = P[s].reshape(len(s), C, 3)
        return np.einsum("mck,mk->mc", Ps, self._ss) - B[s] * self._ss_c[:, None]

    def gather(self, factor, extra=None):
        """Irradiance (n, C) gathered at the receiving nodes (before the push) from per-link
        factors (M, C), plus irradiances ``extra`` (m, C) per link of :attr:`varying`
        (:meth:`source_variation`)."""
        factor = np.asarray(factor, np.float64)
        C = factor.shape[1]
        H = np.zeros((self.n, C))
        self._direct.add_to(H, factor)
        if extra is not None and len(self.varying):
            self._varying_sums.add_to(H, extra)
        rc = self.reception
        if len(rc.model_pos):
            m = self.to_cluster[rc.model_pos]
            H += rc.distribute_model(self.weight[m, None] * factor[m], self.n)
        return H

    def deliver(self, factor, extra=None, gathered=None):
        """Irradiance (n, C) at every node, its ancestors' pushed down to it, from per-link
        factors (M, C) (and ``extra``, as :meth:`gather`); at the leaves with the slopes'
        share (see the class). ``gathered``: :meth:`gather` of the same arguments, when the
        caller has it already."""
        factor = np.asarray(factor, np.float64)
        H = self.gather(factor, extra) if gathered is None else gathered
        C = factor.shape[1]
        if not len(self._slope_links):
            H = self.plan.push(H)
        else:
            # per node: G = sum of slope x factor (3 C) and G . c_r (C), summed down the
            # hierarchy with the irradiance; a leaf at c takes G . c - sum (G . c_r)
            f = np.take(factor, self._slope_links, axis=0)
            g = (self._slope4[:, :, None] * f[:, None, :]).reshape(len(f), 4 * C)
            X = np.zeros((self.n, 5 * C))
            X[:, :C] = H
            X[self._slope_sums.rows, C:] = self._slope_sums.sums(g)
            X = self.plan.push(X)
            H = np.ascontiguousarray(X[:, :C])
            lf = self._leaves
            A = X[lf, C:].reshape(len(lf), 4, C)
            H[lf] += np.einsum("lkc,lk->lc", A[:, :3], self._centroid[lf]) - A[:, 3]
        # (the orientation's quadratic dips a little below 0 for sides turned away from a
        # source, and a leaf can take nothing else: no light is less than none)
        np.maximum(H, 0.0, out=H)
        return H

    def transpose(self, y):
        """The transpose of :meth:`deliver` for one channel at the leaves: per link (M,), the
        sum over the leaves below its receiver of ``y`` (n,; leaves only) times the share of
        the link's factor that each receives."""
        y = np.where(self._leaf, np.asarray(y, np.float64), 0.0)
        u = self.plan.pull_sum(y)
        out = np.empty(len(self.recv))
        r = self.recv[self.to_element]
        out[self.to_element] = self.weight[self.to_element] * u[r]
        if len(self._slope_links):
            u1 = np.stack([self.plan.pull_sum(y * self._centroid[:, k]) for k in range(3)], 1)
            r = self.recv[self._slope_links]
            out[self._slope_links] += np.einsum("mk,mk->m", self._slope,
                                                u1[r] - self._centroid[r] * u[r, None])
        if len(self.to_cluster):
            out[self.to_cluster] = self.weight[self.to_cluster] * self.reception.gathered(u)
        return out


def link_directions(h, recv, src, lamp_index, sky_index, sky_corners):
    """Unit directions (M, 3) from each link's receiver (its box centre) towards its source:
    a surface or cluster source's box centre, a lamp's position (a sun's direction), a sky
    cell's centre direction."""
    nd = h.nodes
    c_r = 0.5 * (nd.lo[recv] + nd.hi[recv])
    tgt = 0.5 * (nd.lo[src] + nd.hi[src])
    w = tgt - c_r
    ks = nd.kind[src]
    lamps = h.scene.lamps
    m = np.nonzero(ks == LAMP)[0]
    if len(m):
        li = lamp_index[src[m]]
        sun = lamps.kind[li] == 2
        w[m] = np.where(sun[:, None], -lamps.direction[li], lamps.position[li] - c_r[m])
    m = np.nonzero(ks == SKY)[0]
    if len(m):
        w[m] = sky_corners[sky_index[src[m]]].sum(axis=1)
    return cluster_directions(np.zeros_like(w), w)


def cluster_sources(h, rs, ss, threads=1):
    """Surface links whose source is a cluster (positions (k,)) and the projected radiosity
    (:class:`core.clusters.ProjectedRadiosity`) each sends towards its receiver, from box
    centre to box centre as the form factor was estimated; (empty, None) when there are none."""
    nd = h.nodes
    from_cl = np.nonzero(nd.kind[ss] == CLUSTER)[0]
    if not len(from_cl):
        return from_cl, None
    s, r = ss[from_cl], rs[from_cl]
    c_s = 0.5 * (nd.lo[s] + nd.hi[s])
    c_r = 0.5 * (nd.lo[r] + nd.hi[r])
    return from_cl, ProjectedRadiosity(h.projection, s, cluster_directions(c_s, c_r),
                                      threads)


class PullPlan:
    """Precomputed level structure for push and pull (built once per solve, reused every
    iteration): per level, the nodes with a parent sorted by parent (each parent's children
    one contiguous run), their parents renumbered compactly."""

    def __init__(self, levels, parent, area):
        self.steps = []
        for lv in levels[1:]:
            lv = lv[parent[lv] >= 0]
            if not len(lv):
                continue
            lv = lv[np.argsort(parent[lv], kind="stable")]
            up, start, inv = np.unique(parent[lv], return_index=True, return_inverse=True)
            self.steps.append((lv, up, inv, area[lv][:, None],
                               1.0 / np.where(area[up] > 0, area[up], 1.0)[:, None], start,
                               parent[lv]))

    def push(self, H):
        """Add every node's value to its descendants' (top-down)."""
        Hd = H.copy()
        for lv, _, _, _, _, _, par in self.steps:
            Hd[lv] += np.take(Hd, par, axis=0)
        return Hd

    def pull_sum(self, X):
        """(n,) values summed into every inner node from its children (bottom-up); leaves
        keep theirs. The transpose of :meth:`push`."""
        X = X.copy()
        for lv, up, inv, _, _, _, _ in reversed(self.steps):
            X[up] = np.bincount(inv, weights=X[lv], minlength=len(up))
        return X

    def push_pulled(self, Q):
        """(n,) ``U = Q + (area / parent area) * U_parent`` top-down: the transpose of
        :meth:`pull`, i.e. ``U_s = sum over s and its ancestors a of Q_a * (the weight of s in
        a's pulled value)``."""
        U = Q.copy()
        for lv, up, inv, a, inv_area, _, _ in self.steps:
            U[lv] += U[up][inv] * a[:, 0] * inv_area[inv, 0]
        return U

    def pull(self, B, inner=None):
        """Area-weighted mean of children into every inner node (bottom-up), in place in B
        (n, C); returns B."""
        for lv, up, _, a, inv_area, start, _ in reversed(self.steps):
            B[up] = np.add.reduceat(np.take(B, lv, axis=0) * a, start, axis=0) * inv_area
        return B
