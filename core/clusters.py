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
  sum A_i k_i(w)``. A cluster used to send its area-averaged radiosity in every direction: a
  two-sided wall lit on one side sent half its lit side's radiosity into the room, and a box
  lit from above sent its dark underside's share upwards.

Both are what a link whose source is a cluster carries: its form factor has the projected area
in it (:func:`core.form_factors.cluster_form_factor` with ``src_moments``), and the solver and
the local pass multiply it by the projected radiosity towards the receiver instead of the
cluster's mean (``solver._iterate``, ``local_pass.LocalPass._source_radiosity``). The solver's
transposes -- the column balance of closed rooms and the camera's gathered importance -- send a
cluster link's share back to the cluster's sides by their weight in that projected radiosity
(:meth:`ProjectedRadiosity.adjoint`), so closed rooms stay in energy balance.

The quadratic ``q`` is chosen exact face-on and behind and mean-preserving rather than the
truncated Legendre series (see :func:`core.form_factors.clamped_cosine_series`). Receiving
clusters still push what they gather to all their contents alike.
"""
from __future__ import annotations

import numpy as np

from .hierarchy import CLUSTER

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

    def __init__(self, projection: ClusterProjection, clusters: np.ndarray, w: np.ndarray):
        from .form_factors import clamped_cosine_series
        self.projection = projection
        self.clusters = np.asarray(clusters, np.int64)
        # Pairs are kept sorted by cluster (``order``), so that gathering the clusters'
        # moments reads them in order.
        self.order = np.argsort(self.clusters, kind="stable")
        self.unique, first, inv, self.counts = np.unique(
            self.clusters[self.order], return_index=True, return_inverse=True, return_counts=True)
        self.first = first
        self.inverse = inv
        series = clamped_cosine_series(np.asarray(w, np.float64)[self.order])
        G = np.einsum("kj,kj->k", series, projection.range_moments(self.unique)[inv])
        area = projection.h.nodes.area[self.clusters[self.order]]
        self.shows = G >= MIN_PROJECTED * area
        self.q = series / np.where(self.shows, G, 1.0)[:, None]
        self.area_over_projected = area / np.where(self.shows, G, area)

    def adjoint(self, y: np.ndarray, n_nodes: int) -> np.ndarray:
        """The transpose of a call (its linear part), as a deposit per node (n_nodes,) for a
        transpose-pull (``solver._PullPlan.push_pulled``) to spread down by area: each pair's
        ``y`` (k,) goes to the cluster's sides in proportion to their weight in its projected
        radiosity, ``A_i q_k(n_i)`` (summing to 1), deposited at each side's root element;
        pairs whose cluster shows no area towards them fall back to the mean, deposited at the
        cluster node itself."""
        p = self.projection
        nd = p.h.nodes
        y = np.asarray(y, np.float64)[self.order]
        shows = self.shows
        ys = np.where(shows, y, 0.0)
        S = len(p._side_root)
        a, b = nd.side_start[self.unique], nd.side_end[self.unique]
        U = len(self.unique)
        # per cluster the summed series, entered at the start of its side range and taken out
        # at its end: a cumulative sum then gives each side the sum over the clusters it is in
        Y = np.add.reduceat(ys[:, None] * self.q, self.first, axis=0) if U else np.zeros((0, 10))
        D = np.empty((S + 1, 10))
        for j in range(10):
            D[:, j] = np.bincount(a, weights=Y[:, j], minlength=S + 1) \
                - np.bincount(b, weights=Y[:, j], minlength=S + 1)
        per_side = np.einsum("ij,ij->i", p._face, np.cumsum(D[:-1], axis=0))          # (S,)
        root = p._side_root
        out = np.bincount(np.maximum(root, 0), weights=np.where(root >= 0, per_side, 0.0),
                          minlength=n_nodes)
        out += np.bincount(self.clusters[self.order], weights=np.where(shows, 0.0, y),
                           minlength=n_nodes)
        return out

    def __call__(self, B: np.ndarray, cum: np.ndarray | None = None) -> np.ndarray:
        """(k, C) from node radiosities B (n, C) (or their cumulative moments ``cum``, when
        the caller already has them); the cluster's mean radiosity where it shows no area, or
        no power towards w (the cut series can dip below 0 for a dark side)."""
        p = self.projection
        cum = p.radiosity_moments(B) if cum is None else cum
        C = cum.shape[0]
        P = np.empty((len(self.clusters), C))
        for c in range(C):
            mom = p.range_moments(self.unique, cum[c])                              # (U, 10)
            P[:, c] = np.einsum("kj,kj->k", self.q, np.repeat(mom, self.counts, axis=0))
        mean = B[self.clusters[self.order]]
        # A weighted mean with weights in [0, 1] of the area never exceeds the mean over the
        # projected share (sum A_i B_i / sum A_i k_i): the bound keeps a cut series from
        # amplifying a dark cluster's few lit faces.
        P = np.minimum(np.maximum(P, 0.0), mean * self.area_over_projected[:, None])
        out = np.empty_like(P)
        out[self.order] = np.where(self.shows[:, None], P, mean)
        return out


def directions(from_nodes_centre: np.ndarray, to_centre: np.ndarray) -> np.ndarray:
    """Unit directions (k, 3) from centres to centres; (0, 0, 0) where they coincide."""
    w = np.asarray(to_centre, np.float64) - np.asarray(from_nodes_centre, np.float64)
    d = np.linalg.norm(w, axis=1, keepdims=True)
    return np.where(d > 0, w / np.where(d > 0, d, 1.0), 0.0)
