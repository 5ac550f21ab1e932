"""Clusters seen from a direction: projected area and projected radiosity, to second order.

A cluster link replaces the exact sum over the cluster's faces by a few numbers of the whole
cluster (Smits, Arvo & Greenberg 1994; Sillion 1995). What a face i (area ``A_i``, unit normal
``n_i``, radiosity ``B_i``) shows towards a unit direction ``w`` is its projected area
``A_i max(n_i . w, 0)`` and, towards a receiver there, the power ``A_i B_i max(n_i . w, 0)``.
A quadratic in ``n_i`` stands in for the clamped cosine::

    max(n . w, 0) ~ q(n . w) = 1/8 + (n . w) / 2 + (3/8) (n . w)^2 = c(w) . [1, n, n n^T]

(exact face-on and behind, and with the clamped cosine's mean over the sphere, 1/4), so sums
over the faces need only the area-weighted *moments* of the normals -- ``A``, ``sum A_i n_i``,
``sum A_i n_i n_i^T`` (10 numbers) -- and, weighted by radiosity too, the same 10 per colour
channel. Per unit area these give

* the cluster's **projected area** per unit area towards w (:func:`core.form_factors.
  clamped_cosine_series` dotted with the moments): ``1/4`` for isotropic contents, exact for
  a flat one-sided patch face-on and from behind (the first order alone gives 0.75 and 0),
  half the two-sided area for a two-sided one face-on (whose mean normal is 0, so that the
  first order saw a quarter of its area whatever its orientation);
* its **projected radiosity** towards w: power over projected area, ``sum A_i B_i k_i(w) /
  sum A_i k_i(w)``, not its area-averaged radiosity: a two-sided wall lit on one side sends
  its lit side's radiosity towards the lit side's half-space only, and a box lit from above
  sends its dark underside's share downwards, not up.

Both are what a link whose source is a cluster carries: its form factor has the projected area
in it (:func:`core.form_factors.cluster_form_factor` with ``src_moments``), and the solver and
the local pass multiply it by the projected radiosity towards the receiver instead of the
cluster's mean (``solver._iterate``, ``local_pass.LocalPass.source_radiosity``).

The quadratic ``q`` is chosen exact face-on and behind and mean-preserving rather than the
truncated Legendre series (see :func:`core.form_factors.clamped_cosine_series`). A receiving
cluster hands what it gathers to its sides where the link's rays found it arriving, or by their
orientation towards the source where a link has no rays (:class:`ClusterReception`), so a
two-sided object received as a cluster lights the side that faces the light.
"""
from __future__ import annotations

import numpy as np

from .hierarchy import CLUSTER, index_ranges

#: A cluster that shows less than this share of its area towards a direction (an edge-on face
#: shows 1/8 in the quadratic model) sends its mean radiosity there: power over a small
#: projected area is ill-conditioned (the quadratic is slightly negative for faces turned
#: away), and the form factor is small anyway.
MIN_PROJECTED = 1.0 / 8.0


def normal_moments(normals: np.ndarray) -> np.ndarray:
    """(N, 10) ``[1, n, n n^T]`` of unit normals (N, 3), the symmetric product as
    (xx, yy, zz, xy, xz, yz): one face's moments per unit area."""
    n = np.asarray(normals, np.float64)
    return np.concatenate([np.ones((len(n), 1)), n,
                           n * n, n[:, [0]] * n[:, [1]], n[:, [0]] * n[:, [2]],
                           n[:, [1]] * n[:, [2]]], axis=1)


class ClusterProjection:
    """Normal moments of a hierarchy's nodes, and projected radiosity of its clusters.

    A cluster covers the contiguous range ``side_order[side_start:side_end]`` of the sides, so
    its moments are differences of cumulative sums over that order.
    """

    def __init__(self, hierarchy):
        self.h = hierarchy
        sd = hierarchy.sides
        order = hierarchy.side_order
        self._side_root = hierarchy.side_root[order]
        self._face = normal_moments(sd.normal[order]) * sd.area[order, None]      # (S, 10)
        self._cum = np.concatenate([np.zeros((1, 10)), np.cumsum(self._face, axis=0)])
        # Every cluster's area-normalised moments, once: the clusters are all built with the
        # hierarchy (refinement only adds elements), and refinement and the local pass read
        # them per candidate pair, per fit node and per point.
        nd = hierarchy.nodes
        c = np.nonzero(nd.kind[:nd.n] == CLUSTER)[0]
        self._cluster_row = np.full(nd.n, -1, np.int64)
        self._cluster_row[c] = np.arange(len(c))
        a = nd.area[c]
        v = self.range_moments(c)
        self._cluster_moments = np.where(a[:, None] > 0,
                                         v / np.where(a > 0, a, 1.0)[:, None], 0.0)

    def moments(self, nodes: np.ndarray) -> np.ndarray:
        """Area-normalised moments (k, 10) of nodes: an element's own normal's, a cluster's
        area-weighted means over its sides (the mean normal is columns 1-3)."""
        nd = self.h.nodes
        nodes = np.asarray(nodes, np.int64)
        cl = nd.kind[nodes] == CLUSTER
        if cl.all():
            return self._cluster_moments[self._cluster_row[nodes]]
        out = normal_moments(nd.normal[nodes])
        if cl.any():
            out[cl] = self._cluster_moments[self._cluster_row[nodes[cl]]]
        return out

    def radiosity_moments(self, B: np.ndarray) -> np.ndarray:
        """Cumulative radiosity-weighted moments (C, S + 1, 10) over the side order, from node
        radiosities B (n, C) (each side's at its root element, the area mean of its leaves)."""
        root = self._side_root
        Bs = np.where((root >= 0)[:, None], B[np.maximum(root, 0)], 0.0)        # (S, C)
        C = B.shape[1]
        # channel-major (C, S + 1, 10): each channel's table is one contiguous cumulative sum
        out = np.empty((C, len(root) + 1, 10))
        out[:, 0] = 0.0
        for c in range(C):
            np.multiply(self._face, Bs[:, c, None], out=out[c, 1:])
            np.cumsum(out[c, 1:], axis=0, out=out[c, 1:])
        return out

    def range_moments(self, clusters: np.ndarray, cum: np.ndarray | None = None) -> np.ndarray:
        """Summed moments of clusters' sides (k, 10), or of one channel's radiosity-weighted
        cumulative table ``cum`` ((S + 1, 10), a slice of :meth:`radiosity_moments`)."""
        nd = self.h.nodes
        cum = self._cum if cum is None else cum
        return cum[nd.side_end[clusters]] - cum[nd.side_start[clusters]]


class ProjectedRadiosity:
    """The radiosity clusters show towards fixed directions, re-evaluated as radiosity changes:
    power over projected area, both to second order (:mod:`core.clusters`).

    ``clusters`` (k,) cluster nodes, ``w`` (k, 3) unit directions the light leaves them in. The
    projected areas are fixed, so each pair keeps the series divided by it; a call costs a
    cumulative sum over the sides and one 10-term dot product per pair and channel.
    """

    def __init__(self, projection: ClusterProjection, clusters: np.ndarray, w: np.ndarray,
                 threads: int = 1):
        from .form_factors import clamped_cosine_series
        self.projection = projection
        self.threads = int(threads)
        self.clusters = np.asarray(clusters, np.int64)
        # Pairs are kept sorted by cluster (``order``), so that gathering the clusters'
        # moments reads them in order.
        self.order = np.argsort(self.clusters, kind="stable")
        self._rank = np.empty_like(self.order)
        self._rank[self.order] = np.arange(len(self.order))
        self._sorted_clusters = self.clusters[self.order]
        self.unique, inv = np.unique(self._sorted_clusters, return_inverse=True)
        self.inverse = inv
        nd = projection.h.nodes
        self._start = nd.side_start[self.unique]
        self._end = nd.side_end[self.unique]
        series = clamped_cosine_series(np.asarray(w, np.float64)[self.order])
        G = np.einsum("kj,kj->k", series, projection.range_moments(self.unique)[inv])
        area = nd.area[self._sorted_clusters]
        self.shows = G >= MIN_PROJECTED * area
        self.q = series / np.where(self.shows, G, 1.0)[:, None]
        self.area_over_projected = area / np.where(self.shows, G, area)

    def __call__(self, B: np.ndarray, cum: np.ndarray | None = None) -> np.ndarray:
        """(k, C) from node radiosities B (n, C) (or their cumulative moments ``cum``, when
        the caller already has them); the cluster's mean radiosity where it shows no area, or
        no power towards w (the cut series can dip below 0 for a dark side)."""
        return np.take(self.sorted_values(B, cum), self._rank, axis=0)

    def sorted_values(self, B: np.ndarray, cum: np.ndarray | None = None) -> np.ndarray:
        """:meth:`__call__`'s values in the pairs' order by cluster (``values[order]``)."""
        from .settings import in_order
        p = self.projection
        cum = p.radiosity_moments(B) if cum is None else cum
        C = cum.shape[0]
        mom = np.empty((len(self.unique), C, 10))                                  # (U, C, 10)
        for c in range(C):
            mom[:, c] = np.take(cum[c], self._end, axis=0) - np.take(cum[c], self._start, axis=0)
        k = len(self.clusters)
        P = np.empty((k, C))

        def block(i):
            # each pair's value from its own cluster's moments: the blocks (and the threads
            # that take them) change no bit of it
            a, b = i * PROJECTED_BLOCK, min((i + 1) * PROJECTED_BLOCK, k)
            g = np.take(mom, self.inverse[a:b], axis=0)                            # (b-a, C, 10)
            P[a:b] = np.einsum("kj,kcj->kc", self.q[a:b], g)

        for _ in in_order(block, -(-k // PROJECTED_BLOCK), self.threads):
            pass
        mean = np.take(B, self._sorted_clusters, axis=0)
        # A weighted mean with weights in [0, 1] of the area never exceeds the mean over the
        # projected share (sum A_i B_i / sum A_i k_i): the bound keeps a cut series from
        # amplifying a dark cluster's few lit faces.
        np.maximum(P, 0.0, out=P)
        np.minimum(P, mean * self.area_over_projected[:, None], out=P)
        return np.where(self.shows[:, None], P, mean)


#: Pairs per block of :class:`ProjectedRadiosity`'s products (a block's gathered moments,
#: 240 bytes a pair, stay in cache).
PROJECTED_BLOCK = 16384


class ClusterReception:
    """How receiving clusters hand what their links gather to their contents.

    A link whose receiver is a cluster carries ``F V B_s``, the irradiance averaged over all the
    cluster's surface (its form factor is the area average over the contents, facing or not).

    * By the link's own rays, where it has them (``samples``,
      :meth:`core.refinement.Refiner.reception_samples`): each side takes the light of the
      open rays that started on it, so a side gets what reaches it -- its orientation, its
      distance from the source and the cluster's own contents in between all count.
    * Otherwise by orientation: a side of normal ``n`` receives, of that average, the share its
      orientation gives it, ``q(n . w) / k_r`` with ``w`` the direction from the receiver to the
      source, ``q`` the clamped cosine's quadratic stand-in and ``k_r`` the cluster's projected
      area per unit area towards ``w`` (:mod:`core.clusters`): the shares average to 1 over the
      contents by area, so the cluster receives the same power, but a wall's room side gets it
      and its outside (a two-sided polygon's back) does not, and a box lit from above gets it
      on its top. A cluster that shows less than :data:`MIN_PROJECTED` of its area towards the
      source spreads the irradiance evenly (the ratio is ill-conditioned there). Orientation
      alone lights every side turned the same way alike: the classroom's seats under the
      desks as much as the desks' tops, which the camera sees.

    ``recv`` (k,) are the links' receiving clusters and ``w`` (k, 3) the unit directions
    towards their sources; ``samples`` (pos (K,) positions in ``recv``, side (K,), share (K,))
    or None. The samples' entries (:attr:`sample_pos`, :attr:`sample_node`,
    :attr:`sample_share`) are summed by the caller with its other links
    (:class:`core.transport.Transport`); :meth:`distribute_model` hands out the light of the
    links without them, and :meth:`gathered` is the transpose of both.
    """

    def __init__(self, hierarchy, recv: np.ndarray, w: np.ndarray, samples=None):
        from .form_factors import clamped_cosine_series
        h = hierarchy
        nd = h.nodes
        self.h = h
        self.recv = np.asarray(recv, np.int64)
        k = len(self.recv)
        series = clamped_cosine_series(np.asarray(w, np.float64).reshape(k, 3))   # (k, 10)
        k_r = np.einsum("kj,kj->k", series, h.normal_moments(self.recv))
        even = np.zeros((k, 10))
        even[:, 0] = 1.0                                  # [1, n, n n^T] -> 1 for every n
        shows = k_r >= MIN_PROJECTED
        self.coef = np.where(shows[:, None], series / np.where(shows, k_r, 1.0)[:, None], even)
        # Links handed out by their rays take no share by orientation.
        self.sampled = np.zeros(k, bool)
        if samples is None:
            samples = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0))
        pos, side, share = (np.asarray(a) for a in samples)
        self.sampled[pos] = True
        self.coef[self.sampled] = 0.0
        node = h.side_root[side] if len(side) else np.zeros(0, np.int64)
        ok = node >= 0
        #: the rays' entries: position among the links (K,), side root element (K,), share (K,)
        self.sample_pos = pos[ok].astype(np.int64)
        self.sample_node = node[ok].astype(np.int64)
        self.sample_share = share[ok].astype(np.float64)
        #: the links handed out by orientation (positions among the links)
        self.model_pos = np.nonzero(~self.sampled)[0]
        self.clusters = np.unique(self.recv)
        sd = h.sides
        order = h.side_order
        self._side_nodes = h.side_root[order]                 # side roots in cluster order
        self._moments = normal_moments(sd.normal[order])       # (S, 10)
        self._start = nd.side_start[self.clusters]
        self._end = nd.side_end[self.clusters]
        # the orientation's links alone, by cluster, term-major: contiguous passes per sum
        mr = self.recv[self.model_pos]
        mo = np.argsort(mr, kind="stable")
        self._m_order = mo
        m_clusters, self._m_first = np.unique(mr[mo], return_index=True)
        self._m_coef_t = np.ascontiguousarray(self.coef[self.model_pos[mo]].T)   # (10, k_m)
        self._m_start = nd.side_start[m_clusters]
        self._m_end = nd.side_end[m_clusters]

    def __len__(self):
        return len(self.recv)

    def distribute_model(self, value: np.ndarray, n_nodes: int) -> np.ndarray:
        """Irradiance (n_nodes, C) at the side root elements from the links handed out by
        orientation (:attr:`model_pos`), from their irradiances ``value`` (len(model_pos),
        C)."""
        value = np.asarray(value, np.float64)
        C = value.shape[1]
        S = len(self._side_nodes)
        out = np.zeros((n_nodes, C))
        if not len(self.model_pos):
            return out
        # per cluster: the sums over its links of coefficient j times the value (U, 10, C)
        v = value[self._m_order]                                                   # (k_m, C)
        G = np.add.reduceat(self._m_coef_t.T[:, :, None] * v[:, None, :], self._m_first,
                            axis=0)
        span = self._m_end - self._m_start
        if span.sum() <= S:
            # few sides under these clusters: each (cluster, side) pair on its own
            sides = index_ranges(self._m_start, self._m_end)
            owner = np.repeat(np.arange(len(span)), span)
            Hs_sides = np.einsum("pj,pjc->pc", self._moments[sides], G[owner])
            node = self._side_nodes[sides]
        else:
            # each side takes the sum over the clusters whose side range holds it (entered at
            # the start of each range, taken out at its end, summed along the side order)
            G = G.reshape(-1, 10 * C)
            D = np.zeros((S + 1, 10 * C))
            np.add.at(D, self._m_start, G)
            np.add.at(D, self._m_end, -G)
            inside = np.cumsum(D[:-1], axis=0).reshape(S, 10, C)
            Hs_sides = np.einsum("sj,sjc->sc", self._moments, inside)
            node = self._side_nodes
        ok = node >= 0
        for c in range(C):
            out[:, c] = np.bincount(node[ok], weights=Hs_sides[ok, c], minlength=n_nodes)
        return out

    def gathered(self, u: np.ndarray) -> np.ndarray:
        """The transpose of handing out the links' light (by the samples' shares and
        :meth:`distribute_model`) for one channel: per link (k,), the sum over the
        receiving cluster's sides of ``u`` at their root elements (``u`` (n_nodes,)) times
        each side's share."""
        S = len(self._side_nodes)
        us = np.where(self._side_nodes >= 0, u[np.maximum(self._side_nodes, 0)], 0.0)
        cum = np.concatenate([np.zeros((1, 10)), np.cumsum(us[:, None] * self._moments, axis=0)])
        per_cluster = cum[self._end] - cum[self._start]                        # (U, 10)
        inv = np.searchsorted(self.clusters, self.recv)
        out = np.einsum("kj,kj->k", self.coef, per_cluster[inv])
        if len(self.sample_pos):
            out += np.bincount(self.sample_pos, weights=u[self.sample_node] * self.sample_share,
                               minlength=len(self.recv))
        return out

    def share(self, links_pos: np.ndarray, sides: np.ndarray) -> np.ndarray:
        """The orientation's share (m,) that link ``links_pos`` (positions in ``recv``) hands
        to a side ``sides`` (m,) inside its cluster (0 for links given ``samples``: their
        shares are :meth:`core.hierarchy.ReceptionSamples.lookup`'s)."""
        n = self.h.sides.normal[np.asarray(sides, np.int64)]
        return np.einsum("mj,mj->m", self.coef[np.asarray(links_pos, np.int64)],
                         normal_moments(n))


def directions(from_nodes_centre: np.ndarray, to_centre: np.ndarray) -> np.ndarray:
    """Unit directions (k, 3) from centres to centres; (0, 0, 0) where they coincide."""
    w = np.asarray(to_centre, np.float64) - np.asarray(from_nodes_centre, np.float64)
    d = np.linalg.norm(w, axis=1, keepdims=True)
    return np.where(d > 0, w / np.where(d > 0, d, 1.0), 0.0)
