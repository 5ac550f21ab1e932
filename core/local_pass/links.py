"""Link chains and virtual links: which sources reach a leaf, and with which radiosity.

A point on leaf e gathers over the links of e and of every ancestor of e. A link's source
radiosity is an area average; the exact point form factor only pays off if the radiosity under
the source is uniform. So each link (receiver r, source s) is replaced by links to s's children,
recursively, while ``F V Delta_s > OPEN_TOLERANCE * Hbar_r`` (Delta_s: the area-weighted
deviation of the leaf radiosities below s from s's, accumulated down its subtree; clusters count
their whole radiosity, their form factor being an isotropic estimate; Hbar_r: the mean stored
irradiance of the leaves below r). Children inherit V and the flags (the children of a fully
visible link are fully visible). These *virtual links* are built once per solution.
"""
from __future__ import annotations

import numpy as np

from ..clusters import ProjectedRadiosity, directions as cluster_directions
from ..hierarchy import CLUSTER, ELEMENT, index_ranges

#: Source opening: a link's source is replaced by its children when
#: ``F V Delta_src > OPEN_TOLERANCE * Hbar_recv`` (see the module docstring). None disables it.
OPEN_TOLERANCE = 2e-3
#: Floor of Hbar in that test, as a fraction of the mean leaf irradiance (dark leaves).
OPEN_FLOOR = 1e-2


def ancestor_entries(parent, start, leaves):
    """CSR entries ``start[n]:start[n+1]`` of every leaf and of all its ancestors, walking all
    leaves up one level per step: (owner position (M,), entry index (M,)), sorted by owner."""
    cur = np.asarray(leaves).copy()
    pos = np.arange(len(cur))
    owners, ids = [], []
    while len(cur):
        a, b = start[cur], start[cur + 1]
        owners.append(np.repeat(pos, b - a))
        ids.append(index_ranges(a, b))
        par = parent[cur]
        keep = par >= 0
        cur, pos = par[keep], pos[keep]
    if not owners:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    o = np.concatenate(owners)
    v = np.concatenate(ids)
    srt = np.argsort(o, kind="stable")
    return o[srt], v[srt]


class LinkChains:
    """Virtual links, link chains and source radiosity (a mixin of
    :class:`core.local_pass.LocalPass`)."""

    def irradiance_scale(self):
        """Per node: the area-weighted mean stored irradiance of the leaves below it (channel
        mean), floored at OPEN_FLOOR x the mean over all leaves (dark corners): the scale that
        opening and fit tolerances are relative to."""
        nd = self.h.nodes
        n = nd.n
        leaf = (self.kind == ELEMENT) & (nd.child_start[:n] < 0)
        leaf_irradiance = self.sol.H_down[:n].mean(axis=1)
        acc = np.where(leaf, leaf_irradiance * nd.area[:n], 0.0)
        area = np.where(leaf, nd.area[:n], 0.0)
        for lv in reversed(self.h.ancestors_levels()[1:]):
            lv = lv[nd.parent[lv] >= 0]
            np.add.at(acc, nd.parent[lv], acc[lv])
            np.add.at(area, nd.parent[lv], area[lv])
        scale = np.where(area > 0, acc / np.where(area > 0, area, 1.0), 0.0)
        floor = OPEN_FLOOR * (float(leaf_irradiance[leaf].mean()) if leaf.any() else 0.0)
        return np.maximum(scale, floor)

    def virtual_links(self):
        """The links with their sources opened for their receiver (:mod:`core.local_pass.links`):
        a dict of arrays ``recv, src, V, flags, F`` sorted by receiver and the CSR ``start``."""
        if self._virtual is not None:
            return self._virtual
        links = self.sol.links
        nd = self.h.nodes
        recv, src, V, fl, F = links.recv, links.src, links.V, links.flags, links.F
        parts = []
        if self.open_tolerance is not None and len(recv):
            limit = self.open_tolerance * self.open_scale
            for _ in range(64):
                err = F * V * self.variation[src]
                op = (err > limit[recv]) & (nd.child_start[src] >= 0) \
                    & ((self.kind[src] == ELEMENT) | (self.kind[src] == CLUSTER))
                if not op.any():
                    break
                parts.append((recv[~op], src[~op], V[~op], fl[~op], F[~op]))
                kids, ow = self.h.children(src[op])
                i = np.nonzero(op)[0][ow]
                F = F[i] * nd.area[kids] / np.where(nd.area[src[i]] > 0, nd.area[src[i]], 1.0)
                recv, src, V, fl = recv[i], kids, V[i], fl[i]
        parts.append((recv, src, V, fl, F))
        r = np.concatenate([p[0] for p in parts])
        srt = np.argsort(r, kind="stable")
        vl = {k: np.concatenate([p[j] for p in parts])[srt]
              for j, k in enumerate(("recv", "src", "V", "flags", "F"))}
        vl["start"] = np.searchsorted(vl["recv"], np.arange(nd.n + 1))
        self._virtual = vl
        return vl

    def subtree_variation(self):
        """Per node, how far the radiosity of the leaves below it may be from the node's own
        (area-weighted mean absolute deviation, channel mean, accumulated down the subtree):
        ``Delta = sum_c (A_c / A) (|B_c - B| + Delta_c)``, 0 at leaves. Clusters get their whole
        radiosity: their form factor is an isotropic estimate, as uncertain as that."""
        nd = self.h.nodes
        n = nd.n
        lum = self.lum
        delta = np.zeros(n)
        for lv in reversed(self.h.ancestors_levels()[1:]):
            lv = lv[nd.parent[lv] >= 0]
            par = nd.parent[lv]
            m = (self.kind[lv] == ELEMENT) & (self.kind[par] == ELEMENT)
            lv, par = lv[m], par[m]
            if not len(lv):
                continue
            w = nd.area[lv] / np.where(nd.area[par] > 0, nd.area[par], 1.0)
            np.add.at(delta, par, w * (np.abs(lum[lv] - lum[par]) + delta[lv]))
        cl = self.kind == CLUSTER
        delta[cl] = lum[cl]
        return delta

    def chain_walk(self, leaves):
        """Entries of the prepared walk (:meth:`prepare`) reaching each leaf from its ancestors
        and itself: (owner position (M,), walk index (M,)), sorted by owner."""
        return ancestor_entries(self.h.nodes.parent, self._walk["start"], leaves)

    def chain_links(self, leaves):
        """Links received by each leaf and its ancestors: (owner position (M,), link (M,)),
        sorted by owner. Walks all leaves up the hierarchy one level per step."""
        o, idx = ancestor_entries(self.h.nodes.parent, self.start, leaves)
        return o, self.order[idx]

    def source_radiosity(self, src, leaves):
        """Radiosity (M, 3) that sources ``src`` (M,) send to ``leaves`` (M,): the stored
        one, or for a cluster its projected radiosity towards the leaf (:mod:`core.clusters`)."""
        B = self.sol.B[src]
        cm = np.nonzero(self.kind[src] == CLUSTER)[0]
        if len(cm):
            s = src[cm]
            w = cluster_directions(self._box_centre[s], self.h.nodes.centroid[leaves[cm]])
            B[cm] = ProjectedRadiosity(self.h.projection, s, w)(self.sol.B,
                                                                self._radiosity_moments)
        return B
