"""The hierarchy of the global pass: clusters over polygons, quadtree elements under each polygon.

Everything is a struct of arrays (:class:`Nodes`, :class:`Links`), grown in blocks, never one
Python object per element (the shape of ``../shared/paper/vectorising.md``).

Node kinds
----------
* ``CLUSTER`` — a box of polygons (Smits, Arvo & Greenberg 1994). Built top-down by splitting the
  polygon centroids at the median of the longest axis, until a cluster holds at most
  :data:`LEAF_CLUSTER_SIZE` polygons. Its children are sub-clusters or polygon root elements.
* ``ELEMENT`` — a polygon side or a quadtree child of one (Hanrahan, Salzman & Aupperle 1991).
  Quads split at their edge midpoints into 4 quads, triangles into 4 triangles. Children are
  created lazily, 4 at a time, stored contiguously.
* ``LAMP`` — a point, spot or sun lamp: a primary source with a fixed "radiosity" equal to its
  intensity (W/sr) or irradiance (W/m^2).
* ``SKY`` — one cell of a cube map around the scene: a polygon at infinity, radiosity pi * L.

Sides
-----
A two-sided polygon is modelled as two *sides* (:class:`Sides`): the front and a twin with reversed
winding. Every element belongs to one side; the solver never mixes them.
"""
from __future__ import annotations

import json

import numpy as np

from .geometry import inverse_parametric, polygon_centroids, polygon_normals_areas
from .scene import Scene, SceneError

CLUSTER, ELEMENT, LAMP, SKY = 0, 1, 2, 3
KIND_NAMES = {CLUSTER: "cluster", ELEMENT: "surface", LAMP: "lamp", SKY: "sky"}

#: Link flags.
FULLY_VISIBLE = 1     # shaft culling proved nothing lies between the two nodes
PRIMARY = 2           # the source is a primary light source (emitter, lamp, sky)

LEAF_CLUSTER_SIZE = 4
SOLUTION_FORMAT_VERSION = 5


class Sides:
    """The polygon sides the solver works on (S sides; S >= P).

    Attributes: ``verts`` (S, 4, 3), ``nverts`` (S,), ``normal`` (S, 3), ``area`` (S,),
    ``centroid`` (S, 3), ``rho`` (S, 3), ``emission`` (S, 3), ``polygon`` (S,) index into the
    scene, ``is_back`` (S,) bool, ``front_side`` (P,) and ``back_side`` (P,) side index per
    polygon (-1 where a polygon has no back side).
    """

    def __init__(self, scene: Scene, *, drop_degenerate=True):
        P = scene.n_polygons
        normal, area = polygon_normals_areas(scene.poly_vertices, scene.poly_nverts)
        keep = area > 0 if drop_degenerate else np.ones(P, bool)
        front = np.nonzero(keep)[0]
        back = np.nonzero(keep & scene.poly_two_sided)[0]
        v = scene.poly_vertices
        # Reversed winding keeps vertex 0: quads 0,3,2,1; triangles 0,2,1 (+ padding = slot 1).
        rev = np.where((scene.poly_nverts[back] == 4)[:, None, None],
                       v[back][:, [0, 3, 2, 1]], v[back][:, [0, 2, 1, 1]])
        self.polygon = np.concatenate([front, back]).astype(np.int64)
        self.is_back = np.concatenate([np.zeros(len(front), bool), np.ones(len(back), bool)])
        self.verts = np.concatenate([v[front], rev])
        self.nverts = scene.poly_nverts[self.polygon].astype(np.int8)
        self.normal = np.concatenate([normal[front], -normal[back]])
        self.area = area[self.polygon]
        self.centroid = polygon_centroids(self.verts, self.nverts)
        self.rho = np.clip(scene.poly_reflectance[self.polygon], 0.0, 1.0)
        em = scene.poly_emission[self.polygon].copy()
        em[self.is_back & ~scene.poly_emits_back[self.polygon]] = 0.0
        self.emission = em
        self.front_side = np.full(P, -1, np.int64)
        self.front_side[front] = np.arange(len(front))
        self.back_side = np.full(P, -1, np.int64)
        self.back_side[back] = len(front) + np.arange(len(back))
        self.n_degenerate = int(P - keep.sum())

    def __len__(self):
        return int(self.polygon.shape[0])

    def side_for(self, polygons: np.ndarray, normals: np.ndarray) -> np.ndarray:
        """Side index for points on ``polygons`` whose shading normal is ``normals`` (N, 3).

        The back twin when the normal points against the polygon's front normal and a twin
        exists, else the front side. -1 for polygons that were dropped (degenerate).
        """
        f = self.front_side[polygons]
        b = self.back_side[polygons]
        fn = self.normal[np.maximum(f, 0)]
        use_back = (b >= 0) & (np.einsum("ij,ij->i", fn, normals) < 0)
        return np.where(use_back, b, f)


class Nodes:
    """Struct-of-arrays node table with amortised growth. See the module docstring for kinds."""

    FIELDS = {
        "kind": (np.int8, ()), "parent": (np.int64, ()), "child_start": (np.int64, ()),
        "child_count": (np.int32, ()), "level": (np.int16, ()), "side": (np.int64, ()),
        "verts": (np.float64, (4, 3)), "nverts": (np.int8, ()), "area": (np.float64, ()),
        "centroid": (np.float64, (3,)), "normal": (np.float64, (3,)), "lo": (np.float64, (3,)),
        "hi": (np.float64, (3,)), "rho": (np.float64, (3,)), "emission": (np.float64, (3,)),
        "side_start": (np.int64, ()), "side_end": (np.int64, ()),
    }

    def __init__(self, capacity=1024):
        self.n = 0
        self._cap = 0
        for name, (dt, shape) in self.FIELDS.items():
            setattr(self, name, np.zeros((0,) + shape, dt))
        self._grow(capacity)

    def _grow(self, need):
        if need <= self._cap:
            return
        cap = max(need, 2 * self._cap, 1024)
        for name, (dt, shape) in self.FIELDS.items():
            old = getattr(self, name)
            new = np.zeros((cap,) + shape, dt)
            new[: self.n] = old[: self.n]
            setattr(self, name, new)
        self._cap = cap

    def append(self, count: int) -> np.ndarray:
        """Reserve ``count`` new nodes (zeroed, parent -1, no children); return their indices."""
        self._grow(self.n + count)
        idx = np.arange(self.n, self.n + count)
        self.parent[idx] = -1
        self.child_start[idx] = -1
        self.side[idx] = -1
        self.n += count
        return idx

    def view(self, name):
        return getattr(self, name)[: self.n]

    def nbytes(self) -> int:
        return sum(getattr(self, n).nbytes for n in self.FIELDS)


class Hierarchy:
    """Clusters + elements + primary source nodes for one scene.

    ``root`` is the root cluster. ``side_order`` lists side indices in cluster order, so every
    cluster covers the contiguous range ``side_order[side_start:side_end]`` (used to sample
    points on a cluster and to shaft-cull its polygons).
    """

    def __init__(self, scene: Scene, sides: Sides):
        self.scene = scene
        self.sides = sides
        self.nodes = Nodes(4 * len(sides) + 64)
        lo, hi = scene.bounds()
        self.center = 0.5 * (lo + hi)
        self.size = scene.size
        self.side_root = np.full(len(sides), -1, np.int64)
        self._build_clusters()
        self.lamp_nodes = np.zeros(0, np.int64)
        self.sky_nodes = np.zeros(0, np.int64)

    # ------------------------------------------------------------------ clusters
    def _build_clusters(self):
        """Top-down median split of side centroids, level by level, vectorised over clusters."""
        nd = self.nodes
        S = len(self.sides)
        cen = self.sides.centroid
        order = np.arange(S)
        # Each pending cluster is a contiguous range [start, end) of `order`.
        root = nd.append(1)[0]
        self.root = root
        starts = np.array([0]); ends = np.array([S]); ids = np.array([root])
        nd.level[root] = 0
        level = 0
        leaf_ranges = []
        while len(ids):
            size = ends - starts
            split = size > LEAF_CLUSTER_SIZE
            leaf_ranges.append((ids[~split], starts[~split], ends[~split]))
            if not split.any():
                break
            ids, starts, ends = ids[split], starts[split], ends[split]
            # Longest axis of each cluster's centroid bounds.
            seg = np.repeat(np.arange(len(ids)), ends - starts)
            members = order[index_ranges(starts, ends)]
            lo = np.full((len(ids), 3), np.inf); hi = np.full((len(ids), 3), -np.inf)
            np.minimum.at(lo, seg, cen[members]); np.maximum.at(hi, seg, cen[members])
            # Extents and keys are quantised relative to the scene size so that ties (a cube
            # room has three equal extents) break the same way at any scale or position; the
            # side index is the last key.
            q = 1e-9 * self.size
            ext = np.round((hi - lo) / q)
            axis = np.argmax(ext, axis=1)
            key = np.round((cen[members, axis[seg]] - self.center[axis[seg]]) / q)
            perm = np.lexsort((members, key, seg))
            order[index_ranges(starts, ends)] = members[perm]
            mid = (starts + ends) // 2
            kids = nd.append(2 * len(ids))
            left, right = kids[0::2], kids[1::2]
            nd.parent[left] = ids; nd.parent[right] = ids
            nd.child_start[ids] = left; nd.child_count[ids] = 2
            level += 1
            nd.level[kids] = level
            ids = kids
            starts = np.stack([starts, mid], 1).ravel()
            ends = np.stack([mid, ends], 1).ravel()
        self.side_order = order
        # Root elements: one per side, in cluster order, children of their leaf cluster.
        leaf_ids = np.concatenate([r[0] for r in leaf_ranges])
        leaf_s = np.concatenate([r[1] for r in leaf_ranges])
        leaf_e = np.concatenate([r[2] for r in leaf_ranges])
        elems = nd.append(S)
        side_of_elem = order
        nd.kind[elems] = ELEMENT
        nd.side[elems] = side_of_elem
        self.side_root[side_of_elem] = elems
        owner = np.empty(S, np.int64)
        owner[index_ranges(leaf_s, leaf_e)] = np.repeat(leaf_ids, leaf_e - leaf_s)
        nd.parent[elems] = owner
        nd.level[elems] = nd.level[owner] + 1
        nd.child_start[leaf_ids] = elems[0] + leaf_s
        nd.child_count[leaf_ids] = leaf_e - leaf_s
        sd = self.sides
        nd.verts[elems] = sd.verts[side_of_elem]
        nd.nverts[elems] = sd.nverts[side_of_elem]
        nd.area[elems] = sd.area[side_of_elem]
        nd.centroid[elems] = sd.centroid[side_of_elem]
        nd.normal[elems] = sd.normal[side_of_elem]
        nd.lo[elems] = sd.verts[side_of_elem].min(axis=1)
        nd.hi[elems] = sd.verts[side_of_elem].max(axis=1)
        nd.rho[elems] = sd.rho[side_of_elem]
        nd.emission[elems] = sd.emission[side_of_elem]
        nd.side_start[elems] = np.arange(S)
        nd.side_end[elems] = np.arange(S) + 1
        # Cluster ranges and aggregates, bottom-up by level.
        nd.side_start[leaf_ids] = leaf_s
        nd.side_end[leaf_ids] = leaf_e
        self._aggregate_clusters()

    def _aggregate_clusters(self):
        """Area, bounds, mean emission/reflectance and side ranges of clusters from children."""
        nd = self.nodes
        n = nd.n
        kind = nd.kind[:n]
        lv = nd.level[:n]
        cl = np.nonzero(kind == CLUSTER)[0]
        nd.area[cl] = 0; nd.rho[cl] = 0; nd.emission[cl] = 0
        nd.lo[cl] = np.inf; nd.hi[cl] = -np.inf
        internal = cl[nd.kind[np.maximum(nd.child_start[cl], 0)] == CLUSTER]
        nd.side_start[internal] = np.iinfo(np.int64).max
        nd.side_end[internal] = -1
        for L in range(int(lv[cl].max()) if len(cl) else 0, -1, -1):
            par = cl[lv[cl] == L]
            if not len(par):
                continue
            ch = index_ranges(nd.child_start[par], nd.child_start[par] + nd.child_count[par])
            owner = np.repeat(par, nd.child_count[par])
            a = nd.area[ch]
            np.add.at(nd.area, owner, a)
            np.add.at(nd.rho, owner, nd.rho[ch] * a[:, None])
            np.add.at(nd.emission, owner, nd.emission[ch] * a[:, None])
            np.minimum.at(nd.lo, owner, nd.lo[ch])
            np.maximum.at(nd.hi, owner, nd.hi[ch])
            internal = nd.kind[ch] == CLUSTER
            np.minimum.at(nd.side_start, owner[internal], nd.side_start[ch[internal]])
            np.maximum.at(nd.side_end, owner[internal], nd.side_end[ch[internal]])
            with np.errstate(invalid="ignore", divide="ignore"):
                w = np.where(nd.area[par] > 0, 1.0 / nd.area[par], 0.0)
            nd.rho[par] *= w[:, None]
            nd.emission[par] *= w[:, None]
        nd.centroid[cl] = 0.5 * (nd.lo[cl] + nd.hi[cl])

    @property
    def projection(self):
        """The nodes' normal moments and the clusters' projected radiosity
        (:class:`core.clusters.ClusterProjection`), built on first use."""
        p = getattr(self, "_projection", None)
        if p is None:
            from .clusters import ClusterProjection
            p = self._projection = ClusterProjection(self)
        return p

    def mean_normals(self, nodes: np.ndarray) -> np.ndarray:
        """Area-weighted mean normal (k, 3) of each node's sides (length <= 1; a unit normal
        for an element, shorter for a cluster whose sides face several ways)."""
        return self.projection.moments(nodes)[:, 1:4]

    def normal_moments(self, nodes: np.ndarray) -> np.ndarray:
        """Area-normalised normal moments (k, 10) ``[1, mean n, mean n n^T]`` of each node's
        sides (see :mod:`core.clusters`)."""
        return self.projection.moments(nodes)

    # ------------------------------------------------------------------ elements
    def split_elements(self, elems: np.ndarray) -> None:
        """Create the 4 quadtree children of each element in ``elems`` that has none yet."""
        nd = self.nodes
        elems = np.unique(elems)
        elems = elems[(nd.kind[elems] == ELEMENT) & (nd.child_start[elems] < 0)]
        if not len(elems):
            return
        E = len(elems)
        kids = nd.append(4 * E).reshape(E, 4)
        v = nd.verts[elems]
        quad = nd.nverts[elems] == 4
        m01 = 0.5 * (v[:, 0] + v[:, 1]); m12 = 0.5 * (v[:, 1] + v[:, 2])
        m23 = 0.5 * (v[:, 2] + v[:, 3]); m30 = 0.5 * (v[:, 3] + v[:, 0])
        m20 = 0.5 * (v[:, 2] + v[:, 0])
        c = 0.25 * (v[:, 0] + v[:, 1] + v[:, 2] + v[:, 3])
        # Quads: children in (s, t) order (0,0) (1,0) (1,1) (0,1) of the bilinear square.
        q = np.stack([np.stack([v[:, 0], m01, c, m30], 1), np.stack([m01, v[:, 1], m12, c], 1),
                      np.stack([c, m12, v[:, 2], m23], 1), np.stack([m30, c, m23, v[:, 3]], 1)], 1)
        # Triangles: corners 0, 1, 2 then the inverted centre (m12, m20, m01) -- see locate().
        t = np.stack([np.stack([v[:, 0], m01, m20, m20], 1), np.stack([m01, v[:, 1], m12, m12], 1),
                      np.stack([m20, m12, v[:, 2], v[:, 2]], 1), np.stack([m12, m20, m01, m01], 1)], 1)
        cv = np.where(quad[:, None, None, None], q, t)          # (E, 4, 4, 3)
        flat = kids.ravel()
        nd.kind[flat] = ELEMENT
        nd.parent[flat] = np.repeat(elems, 4)
        nd.level[flat] = np.repeat(nd.level[elems] + 1, 4)
        nd.side[flat] = np.repeat(nd.side[elems], 4)
        nd.verts[flat] = cv.reshape(-1, 4, 3)
        nd.nverts[flat] = np.repeat(nd.nverts[elems], 4)
        nd.normal[flat] = np.repeat(nd.normal[elems], 4, axis=0)
        nd.rho[flat] = np.repeat(nd.rho[elems], 4, axis=0)
        nd.emission[flat] = np.repeat(nd.emission[elems], 4, axis=0)
        cvf = cv.reshape(-1, 4, 3)
        _, area = polygon_normals_areas(cvf, nd.nverts[flat])
        nd.area[flat] = area
        nd.centroid[flat] = polygon_centroids(cvf, nd.nverts[flat])
        nd.lo[flat] = cvf.min(axis=1)
        nd.hi[flat] = cvf.max(axis=1)
        nd.side_start[flat] = np.repeat(nd.side_start[elems], 4)
        nd.side_end[flat] = np.repeat(nd.side_end[elems], 4)
        nd.child_start[elems] = kids[:, 0]
        nd.child_count[elems] = 4

    def add_source_nodes(self, kind: int, count: int) -> np.ndarray:
        idx = self.nodes.append(count)
        self.nodes.kind[idx] = kind
        self.nodes.level[idx] = 0
        return idx

    def children(self, nodes: np.ndarray):
        """All children of ``nodes``: (child indices, owning position in ``nodes``)."""
        nd = self.nodes
        cnt = np.where(nd.child_start[nodes] >= 0, nd.child_count[nodes], 0)
        return index_ranges(nd.child_start[nodes], nd.child_start[nodes] + cnt), \
            np.repeat(np.arange(len(nodes)), cnt)

    # ------------------------------------------------------------------ point location
    def leaves_at(self, sides: np.ndarray, points: np.ndarray) -> np.ndarray:
        """Leaf element (N,) holding each point (N, 3) that lies on side ``sides[i]``: its
        parametric coordinates on the side (:func:`core.geometry.inverse_parametric`), then
        :meth:`locate`."""
        sd = self.sides
        s, t = inverse_parametric(sd.verts[sides], sd.nverts[sides], points)
        return self.locate(sides, s, t)

    def locate(self, sides: np.ndarray, s: np.ndarray, t: np.ndarray, max_level=None):
        """Leaf element containing parametric (s, t) on each side: (N,) node indices.

        (s, t) are bilinear parameters for quads and barycentric weights of vertices 1 and 2 for
        triangles, relative to the *side's* vertex order. Descends all points level by level.
        """
        nd = self.nodes
        node = self.side_root[sides]
        s = np.clip(np.asarray(s, np.float64).copy(), 0, 1)
        t = np.clip(np.asarray(t, np.float64).copy(), 0, 1)
        live = np.nonzero(node >= 0)[0]
        while len(live):
            n = node[live]
            has = nd.child_start[n] >= 0
            live = live[has]
            if not len(live):
                break
            n = node[live]
            ss, tt = s[live], t[live]
            quad = nd.nverts[n] == 4
            # Quad children: (0,0) (1,0) (1,1) (0,1).
            qs = ss >= 0.5; qt = tt >= 0.5
            qchild = np.where(qt, np.where(qs, 2, 3), np.where(qs, 1, 0))
            qs2 = np.where(qs, 2 * ss - 1, 2 * ss); qt2 = np.where(qt, 2 * tt - 1, 2 * tt)
            # Triangle children: 0 (b1,b2 < .5, b1+b2 < .5), 1 (b1 >= .5), 2 (b2 >= .5), 3 centre.
            tchild = np.where(ss >= 0.5, 1, np.where(tt >= 0.5, 2, np.where(ss + tt < 0.5, 0, 3)))
            ts2 = np.select([tchild == 0, tchild == 1, tchild == 2], [2 * ss, 2 * ss - 1, 2 * ss],
                            1 - 2 * ss)
            tt2 = np.select([tchild == 0, tchild == 1, tchild == 2], [2 * tt, 2 * tt, 2 * tt - 1],
                            1 - 2 * tt)
            # Centre child (m12, m20, m01): its vertex 1 is m20 = (0, .5), vertex 2 is m01 = (.5, 0)
            # in the parent's (b1, b2); point = m12 + c1 (m20 - m12) + c2 (m01 - m12)
            # => b1 = .5 - .5 c1, b2 = .5 - .5 c2 ... handled above as 1 - 2 b.
            child = np.where(quad, qchild, tchild)
            node[live] = nd.child_start[n] + child
            s[live] = np.clip(np.where(quad, qs2, ts2), 0, 1)
            t[live] = np.clip(np.where(quad, qt2, tt2), 0, 1)
        return node

    def ancestors_levels(self):
        """Node indices grouped by level: list over levels of arrays (for push / pull)."""
        lv = self.nodes.level[: self.nodes.n]
        order = np.argsort(lv, kind="stable")
        bounds = np.searchsorted(lv[order], np.arange(lv.max() + 2))
        return [order[bounds[i]:bounds[i + 1]] for i in range(len(bounds) - 1)]


class Links:
    """Struct-of-arrays link table: ``recv``, ``src``, ``F`` (H_recv += F V B_src), ``V``,
    ``flags``, ``grad`` (M, 3): the slope of the form factor over an element receiver, in its
    plane (:func:`core.form_factors.element_to_element`'s ``G``; 0 where not measured), so
    that a part of the receiver with centroid c takes ``F + grad . (c - centroid)``; and
    ``sgrad`` (M, 3): the slope over an element source
    (:meth:`core.refinement.Refiner.source_slopes`). ``V`` is the share of the source's light
    that reaches the receiver; ``Vg`` the share of its unoccluded form factor (its area, as the
    receiver sees it), which the rows are compared with the hemisphere's covered share by."""

    FIELDS = ("recv", "src", "F", "V", "Vg", "flags", "grad", "sgrad")

    def __init__(self):
        self.recv = np.zeros(0, np.int64)
        self.src = np.zeros(0, np.int64)
        self.F = np.zeros(0)
        self.V = np.zeros(0)
        self.Vg = np.zeros(0)
        self.flags = np.zeros(0, np.uint8)
        self.grad = np.zeros((0, 3))
        self.sgrad = np.zeros((0, 3))

    def __len__(self):
        return int(self.recv.shape[0])

    def extend(self, recv, src, F, V, flags, grad=None, sgrad=None, Vg=None):
        self.recv = np.concatenate([self.recv, recv])
        self.src = np.concatenate([self.src, src])
        self.F = np.concatenate([self.F, F])
        self.V = np.concatenate([self.V, V])
        self.Vg = np.concatenate([self.Vg, V if Vg is None else Vg])
        self.flags = np.concatenate([self.flags, flags.astype(np.uint8)])
        self.grad = np.concatenate([self.grad, np.zeros((len(recv), 3)) if grad is None else grad])
        self.sgrad = np.concatenate([self.sgrad,
                                     np.zeros((len(recv), 3)) if sgrad is None else sgrad])

    def geometric_factor(self, idx=slice(None)) -> np.ndarray:
        """``Vg / V`` of links ``idx`` (1 where V is 0): the factor that turns the light a
        link delivers (F V) into its geometric share of the receiver's hemisphere (F Vg)."""
        V = self.V[idx]
        # (a V below the smallest normal float carries nothing, and Vg / V would overflow)
        ok = V > np.finfo(np.float64).tiny
        return np.where(ok, self.Vg[idx] / np.where(ok, V, 1.0), 1.0)

    def keep(self, mask):
        for n in self.FIELDS:
            setattr(self, n, getattr(self, n)[mask])

    def nbytes(self):
        return sum(getattr(self, n).nbytes for n in self.FIELDS)

    def by_receiver(self, n_nodes: int):
        """CSR view: (order, start (n_nodes + 1,)) so that links of node i are
        ``order[start[i]:start[i+1]]``."""
        order = np.argsort(self.recv, kind="stable")
        start = np.searchsorted(self.recv[order], np.arange(n_nodes + 1))
        return order, start


def index_ranges(starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """Concatenation of ``arange(s, e)`` for each pair, vectorised."""
    starts = np.asarray(starts, np.int64)
    lens = np.maximum(np.asarray(ends, np.int64) - starts, 0)
    total = int(lens.sum())
    if total == 0:
        return np.zeros(0, np.int64)
    offs = np.repeat(starts - np.concatenate([[0], np.cumsum(lens)[:-1]]), lens)
    return np.arange(total, dtype=np.int64) + offs


class HiddenPairs:
    """Pairs (receiver, source) that refinement dropped because all their visibility rays were
    blocked, with ``F`` (M,) the larger of their unoccluded form factor's estimate and its
    uncertainty (what the pair could carry: a cluster pair whose rays all weighed 0 has an
    estimate of 0 and may still exchange light) and ``flags`` (M,) :data:`PRIMARY` where the
    source is a primary one (a lamp, a sky cell, an emitter or a cluster holding one, as for
    links): not links (the solver's transport never reads them), but what the local pass
    gathers the rest of the light from (:mod:`core.local_pass.hidden`). Node indices as int32
    and F, which only weighs how often a pair is drawn, as float32: a large interior has
    millions of them."""

    FIELDS = ("recv", "src", "F", "flags")

    def __init__(self, recv=(), src=(), F=(), flags=None):
        self.recv = np.asarray(recv, np.int32)
        self.src = np.asarray(src, np.int32)
        self.F = np.asarray(F, np.float32)
        self.flags = np.zeros(len(self.recv), np.uint8) if flags is None \
            else np.asarray(flags, np.uint8)

    def __len__(self):
        return len(self.recv)


class ReceptionSamples:
    """Where the light of the links received by clusters lands, by their own rays
    (:meth:`core.refinement.Refiner.reception_samples`): entries (link, side, share), one per
    link and side its open rays started from, sorted by link. The side's irradiance from the
    link is ``share`` times the cluster's ``F V B_s``. Links without entries hand their light
    out by orientation (:class:`core.clusters.ClusterReception`). Indices int32 and shares
    float32: a large interior has tens of millions of entries."""

    FIELDS = ("link", "side", "share")

    def __init__(self, link=(), side=(), share=()):
        self.link = np.asarray(link, np.int32)
        self.side = np.asarray(side, np.int32)
        self.share = np.asarray(share, np.float32)

    def __len__(self):
        return len(self.link)

    def lookup(self, links: np.ndarray, sides: np.ndarray):
        """For pairs (link, side) (m,): whether the link has samples (m,) and the share it
        hands that side (m,; 0 where none of its rays started there)."""
        links = np.asarray(links, np.int64)
        sides = np.asarray(sides, np.int64)
        if not len(self.link):
            return np.zeros(len(links), bool), np.zeros(len(links))
        sampled = np.searchsorted(self.link, links, side="right") \
            > np.searchsorted(self.link, links, side="left")
        key = self.link.astype(np.int64) << 31 | self.side
        want = links << 31 | sides
        at = np.minimum(np.searchsorted(key, want), len(key) - 1)
        found = sampled & (key[at] == want)
        return sampled, np.where(found, self.share[at].astype(np.float64), 0.0)


class Solution:
    """A solved global pass: hierarchy, links and radiosity, reusable for any view.

    Attributes
    ----------
    scene : the :class:`~core.scene.Scene` it was solved for
    hierarchy : :class:`Hierarchy`
    links : :class:`Links`
    B : (n_nodes, 3) radiosity of every node (lamps: intensity, sky cells: pi * L)
    H : (n_nodes, 3) irradiance gathered at each node through its own links (before push)
    H_down : (n_nodes, 3) irradiance pushed down to each node (its own + its ancestors')
    stats : dict (json-able)
    settings_json : the :class:`~core.settings.SolverSettings` used, as JSON
    lamp_index, sky_index : (n_nodes,) lamp / sky-cell number of LAMP / SKY nodes, else -1
    sky_corners : (K, 4, 3) corner directions of the sky cells
    hidden : :class:`HiddenPairs`, the pairs refinement found hidden
    reception : :class:`ReceptionSamples`, where the light of links to clusters lands
    """

    def __init__(self, scene, hierarchy, links, B, H, H_down, stats, settings_json,
                 lamp_index, sky_index, sky_corners, hidden=None, reception=None):
        self.scene = scene
        self.hierarchy = hierarchy
        self.links = links
        self.B = B
        self.H = H
        self.H_down = H_down
        self.stats = stats
        self.settings_json = settings_json
        self.lamp_index = lamp_index
        self.sky_index = sky_index
        self.sky_corners = sky_corners
        self.hidden = HiddenPairs() if hidden is None else hidden
        self.reception = ReceptionSamples() if reception is None else reception
        self._csr = None

    @property
    def nodes(self):
        return self.hierarchy.nodes

    def links_by_receiver(self):
        """Cached CSR view of the links by receiver (see :meth:`Links.by_receiver`)."""
        if self._csr is None:
            self._csr = self.links.by_receiver(self.nodes.n)
        return self._csr

    def leaf_radiosity(self, nodes):
        return self.B[nodes]

    # ------------------------------------------------------------------ persistence
    def save(self, path) -> None:
        """Write the solution to one compressed ``.npz`` (format
        :data:`SOLUTION_FORMAT_VERSION`), every array as it is in memory: a file read back gives
        the same pixels. Links' slopes are mostly zeros and the nodes' bounds repeat their
        vertices, so deflate stores a large interior's solution in about a quarter of its
        in-memory size (the classroom's 314 MB in 76 MB, written in 7 s, read in 1.3 s)."""
        nd = self.nodes
        arrays = {"node_" + k: nd.view(k) for k in Nodes.FIELDS}
        for k in Links.FIELDS:
            arrays["link_" + k] = getattr(self.links, k)
        for k in HiddenPairs.FIELDS:
            arrays["hidden_" + k] = getattr(self.hidden, k)
        for k in ReceptionSamples.FIELDS:
            arrays["reception_" + k] = getattr(self.reception, k)
        arrays.update(B=self.B, H=self.H, H_down=self.H_down, lamp_index=self.lamp_index,
                      sky_index=self.sky_index, sky_corners=self.sky_corners,
                      side_order=self.hierarchy.side_order, side_root=self.hierarchy.side_root)
        meta = {"format": "radiosity-solution", "version": SOLUTION_FORMAT_VERSION,
                "scene_hash": self.scene.content_hash(), "settings": self.settings_json,
                "stats": self.stats, "root": int(self.hierarchy.root)}
        arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
        np.savez_compressed(path, **arrays)

    @staticmethod
    def load(path, scene: Scene) -> "Solution":
        """Read a solution; raises :class:`SceneError` if it was made for another scene."""
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(bytes(z["meta"]).decode())
            if meta.get("format") != "radiosity-solution":
                raise SceneError(f"{path} is not a radiosity solution file")
            if meta.get("version") != SOLUTION_FORMAT_VERSION:
                raise SceneError(f"{path}: solution format {meta.get('version')}, this version "
                                 f"reads {SOLUTION_FORMAT_VERSION}")
            if meta["scene_hash"] != scene.content_hash():
                raise SceneError(f"{path} was solved for a different scene (geometry, materials or "
                                 f"lights changed); solve again")
            sides = Sides(scene)
            h = Hierarchy.__new__(Hierarchy)
            h.scene, h.sides = scene, sides
            lo, hi = scene.bounds()
            h.center, h.size = 0.5 * (lo + hi), scene.size
            nd = Nodes(0)
            n = len(z["node_kind"])
            nd._grow(n)
            nd.n = n
            for k in Nodes.FIELDS:
                getattr(nd, k)[:n] = z["node_" + k]
            h.nodes = nd
            h.root = meta["root"]
            h.side_order = z["side_order"]
            h.side_root = z["side_root"]
            h.lamp_nodes = np.nonzero(nd.kind[:n] == LAMP)[0]
            h.sky_nodes = np.nonzero(nd.kind[:n] == SKY)[0]
            links = Links()
            for k in Links.FIELDS:
                setattr(links, k, z["link_" + k])
            hidden = HiddenPairs(*(z["hidden_" + k] for k in HiddenPairs.FIELDS))
            reception = ReceptionSamples(*(z["reception_" + k]
                                           for k in ReceptionSamples.FIELDS))
            return Solution(scene, h, links, z["B"], z["H"], z["H_down"], meta["stats"],
                            meta["settings"], z["lamp_index"], z["sky_index"], z["sky_corners"],
                            hidden, reception)
